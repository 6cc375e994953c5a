//! Code fingerprints for stage keys, computed by a crate's build script.
//!
//! A stage's output depends on the code of its kind *and* on every module and data file that code
//! uses. A hand-bumped `VERSION` cannot be trusted to cover that (it was missed four times), so
//! every crate that defines stage kinds computes, at build time, one fingerprint per module:
//!
//! - **Module graph.** Modules are found from the crate root by their `mod NAME;` declarations
//!   (`#[path]` honoured, `#[cfg(test)]` modules left out: they are not in the binary). A module
//!   *uses* another when it names it in a path (`crate::a::b`, `super::x`, `self::y`, a child
//!   module by its bare name, inside `use` groups too), resolved to the longest module prefix.
//!   A module also uses every module it declares, since it may reach their items by bare name.
//! - **Token hashes.** A module's own hash is blake3 over its tokens (lexed by `proc-macro2`):
//!   comments, doc comments, whitespace and `#[cfg(test)]` items do not count, so a reformat or a
//!   comment edit re-keys nothing. Files named by `include_str!`/`include_bytes!` enter by content.
//! - **Outside the crate.** External crates a module names enter by their locked version and
//!   checksum (and those of their own dependencies, from `Cargo.lock`); path dependencies (the
//!   workspace's own crates) enter by the token hash of all their sources. The compiler's
//!   version and the target enter every fingerprint (`sort_unstable`, float formatting and libm
//!   are theirs).
//!
//! A module's fingerprint is blake3 over all of that for the transitive closure of the modules it
//! uses. Editing `materials.rs` re-keys every kind whose closure reaches it; editing only renderer
//! modules re-keys no capture, merge or calibration.
//!
//! What this cannot see: an `impl` that lives in a module nothing in the closure names (a trait
//! impl for a foreign type placed elsewhere), or files read at run time by a computed path. The
//! golden-output test (`tests/code_keys.rs`) is the net for those.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use proc_macro2::{Delimiter, TokenStream, TokenTree};

/// One module of a crate, as the build script saw it.
#[derive(Debug, Clone)]
pub struct Module {
    /// Path inside the crate, `""` for the root, `a::b` otherwise.
    pub path: String,
    pub file: PathBuf,
    /// blake3 of the module's own tokens and embedded files.
    pub own_hash: String,
    /// Modules it uses (paths inside the crate).
    pub uses: BTreeSet<String>,
    /// External crates it names (first path segments that are dependencies).
    pub crates: BTreeSet<String>,
    /// Files it embeds with `include_str!`/`include_bytes!`, and files it declares.
    pub files_read: Vec<PathBuf>,
}

/// A crate's module graph with everything needed for fingerprints.
#[derive(Debug)]
pub struct CrateGraph {
    pub modules: BTreeMap<String, Module>,
    /// Fingerprints of external crates by the name code uses (`-` as `_`).
    pub externals: BTreeMap<String, String>,
    /// The compiler and target, entering every fingerprint.
    pub toolchain: String,
}

#[derive(Debug)]
pub struct Error(pub String);

impl std::fmt::Display for Error {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for Error {}

fn hex(hasher: blake3::Hasher) -> String {
    hasher.finalize().to_hex().to_string()
}

/// Reads a crate from its root file (`src/lib.rs`, a binary's main file).
pub fn crate_graph(root: &Path, externals: BTreeMap<String, String>, toolchain: String) -> Result<CrateGraph, Error> {
    let mut modules = BTreeMap::new();
    let mut pending = vec![(String::new(), root.to_path_buf(), true)];
    let mut children: BTreeMap<String, Vec<String>> = BTreeMap::new();
    let mut parsed: BTreeMap<String, TokenStream> = BTreeMap::new();
    while let Some((path, file, owns_dir)) = pending.pop() {
        let text = std::fs::read_to_string(&file)
            .map_err(|e| Error(format!("cannot read module `{path}` at {}: {e}", file.display())))?;
        let tokens = TokenStream::from_str(&text).map_err(|e| Error(format!("cannot lex {}: {e}", file.display())))?;
        let tokens = strip_ignored(tokens);
        let dir = module_dir(&file, owns_dir);
        for declared in declared_modules(&tokens) {
            let child_path = if path.is_empty() { declared.name.clone() } else { format!("{path}::{}", declared.name) };
            let (child_file, child_owns_dir) = match &declared.path_attr {
                Some(p) => (file.parent().unwrap_or(Path::new(".")).join(p), true),
                None => locate_module(&dir, &declared.name).ok_or_else(|| {
                    Error(format!("module `{child_path}` declared in {} has no file", file.display()))
                })?,
            };
            children.entry(path.clone()).or_default().push(child_path.clone());
            pending.push((child_path, child_file, child_owns_dir));
        }
        parsed.insert(path.clone(), tokens);
        modules.insert(
            path.clone(),
            Module {
                path,
                file,
                own_hash: String::new(),
                uses: BTreeSet::new(),
                crates: BTreeSet::new(),
                files_read: vec![],
            },
        );
    }
    let module_paths: BTreeSet<String> = modules.keys().cloned().collect();
    for (path, tokens) in &parsed {
        let module = modules.get_mut(path).expect("parsed modules are listed");
        let mut own = blake3::Hasher::new();
        own.update(canonical_tokens(tokens).as_bytes());
        for (macro_name, literal) in embedded_files(tokens) {
            let target = module.file.parent().unwrap_or(Path::new(".")).join(&literal);
            let bytes = std::fs::read(&target).map_err(|e| {
                Error(format!(
                    "{macro_name}!(\"{literal}\") in {}: cannot read {}: {e}",
                    module.file.display(),
                    target.display()
                ))
            })?;
            own.update(literal.as_bytes());
            own.update(blake3::hash(&bytes).as_bytes());
            module.files_read.push(target);
        }
        module.own_hash = hex(own);
        for segments in referenced_paths(tokens) {
            if let Some(used) = resolve(&segments, path, &module_paths) {
                if used != *path {
                    module.uses.insert(used);
                }
            } else if let Some(first) = segments.first() {
                if externals.contains_key(first) {
                    module.crates.insert(first.clone());
                }
            }
        }
        module.uses.extend(children.get(path).into_iter().flatten().cloned());
    }
    Ok(CrateGraph { modules, externals, toolchain })
}

impl CrateGraph {
    /// The modules `path` reaches, itself included.
    pub fn closure(&self, path: &str) -> BTreeSet<String> {
        let mut seen = BTreeSet::new();
        let mut pending = vec![path.to_string()];
        while let Some(p) = pending.pop() {
            if seen.insert(p.clone()) {
                if let Some(m) = self.modules.get(&p) {
                    pending.extend(m.uses.iter().cloned());
                }
            }
        }
        seen
    }

    /// The fingerprint of one module: its closure's token hashes, the external crates they name,
    /// and the toolchain.
    pub fn fingerprint(&self, path: &str) -> String {
        let mut hasher = blake3::Hasher::new();
        hasher.update(b"code-fingerprint 1\0");
        hasher.update(self.toolchain.as_bytes());
        let mut crates = BTreeSet::new();
        for module in self.closure(path) {
            let m = &self.modules[&module];
            hasher.update(b"\0module\0");
            hasher.update(module.as_bytes());
            hasher.update(m.own_hash.as_bytes());
            crates.extend(m.crates.iter().cloned());
        }
        for name in crates {
            hasher.update(b"\0crate\0");
            hasher.update(name.as_bytes());
            hasher.update(self.externals[&name].as_bytes());
        }
        hex(hasher)
    }

    /// Every file whose change must rerun the build script.
    pub fn files(&self) -> Vec<PathBuf> {
        self.modules
            .values()
            .flat_map(|m| std::iter::once(m.file.clone()).chain(m.files_read.iter().cloned()))
            .collect()
    }

    /// Rust source for `$OUT_DIR`: a table of every module's fingerprint, to hand to the stage
    /// registry. `crate_name` is written as `env!("CARGO_CRATE_NAME")` so the table names the crate
    /// that includes it.
    pub fn generated_table(&self, const_name: &str) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "/// Code fingerprints of this crate's modules (generated by `code-fingerprint`).");
        let _ = writeln!(
            out,
            "pub static {const_name}: stage_api::CodeFingerprints = stage_api::CodeFingerprints::new(env!(\"CARGO_CRATE_NAME\"), &["
        );
        for path in self.modules.keys() {
            let _ = writeln!(out, "    ({path:?}, {:?}),", self.fingerprint(path));
        }
        let _ = writeln!(out, "]);");
        out
    }
}

/// A whole crate's token hash (for a path dependency): every module's own hash, and the external
/// crates it names.
pub fn whole_crate_hash(graph: &CrateGraph) -> String {
    graph.fingerprint_all()
}

impl CrateGraph {
    fn fingerprint_all(&self) -> String {
        let mut hasher = blake3::Hasher::new();
        for path in self.modules.keys() {
            hasher.update(self.fingerprint(path).as_bytes());
        }
        hex(hasher)
    }
}

/// Where a module's children live: next to a root or `mod.rs` file, else in a directory named
/// after the file.
fn module_dir(file: &Path, owns_dir: bool) -> PathBuf {
    let parent = file.parent().unwrap_or(Path::new(".")).to_path_buf();
    let stem = file.file_stem().and_then(|s| s.to_str()).unwrap_or_default();
    if owns_dir || stem == "mod" {
        parent
    } else {
        parent.join(stem)
    }
}

fn locate_module(dir: &Path, name: &str) -> Option<(PathBuf, bool)> {
    let flat = dir.join(format!("{name}.rs"));
    if flat.is_file() {
        return Some((flat, false));
    }
    let nested = dir.join(name).join("mod.rs");
    nested.is_file().then_some((nested, true))
}

struct DeclaredModule {
    name: String,
    path_attr: Option<String>,
}

/// `mod NAME;` declarations at the top level of a file (inline `mod x { … }` blocks are part of
/// the file's own tokens).
fn declared_modules(tokens: &TokenStream) -> Vec<DeclaredModule> {
    let trees: Vec<TokenTree> = tokens.clone().into_iter().collect();
    let mut out = vec![];
    let mut path_attr: Option<String> = None;
    let mut i = 0;
    while i < trees.len() {
        if let Some(attribute) = attribute_at(&trees, i) {
            if let Some(p) = path_attribute(&attribute.1) {
                path_attr = Some(p);
            }
            i = attribute.0;
            continue;
        }
        if is_ident(&trees[i], "mod") {
            if let (Some(TokenTree::Ident(name)), Some(TokenTree::Punct(p))) = (trees.get(i + 1), trees.get(i + 2)) {
                if p.as_char() == ';' {
                    out.push(DeclaredModule { name: name.to_string(), path_attr: path_attr.take() });
                    i += 3;
                    continue;
                }
            }
        }
        if matches!(&trees[i], TokenTree::Punct(p) if p.as_char() == ';')
            || matches!(&trees[i], TokenTree::Group(g) if g.delimiter() == Delimiter::Brace)
        {
            path_attr = None;
        }
        i += 1;
    }
    out
}

fn is_ident(tree: &TokenTree, name: &str) -> bool {
    matches!(tree, TokenTree::Ident(i) if i == name)
}

/// An attribute `#[…]` or `#![…]` starting at `i`: (index after it, its bracket contents).
fn attribute_at(trees: &[TokenTree], i: usize) -> Option<(usize, TokenStream)> {
    let TokenTree::Punct(hash) = trees.get(i)? else { return None };
    if hash.as_char() != '#' {
        return None;
    }
    let mut j = i + 1;
    if matches!(trees.get(j), Some(TokenTree::Punct(p)) if p.as_char() == '!') {
        j += 1;
    }
    match trees.get(j)? {
        TokenTree::Group(g) if g.delimiter() == Delimiter::Bracket => Some((j + 1, g.stream())),
        _ => None,
    }
}

fn path_attribute(contents: &TokenStream) -> Option<String> {
    let trees: Vec<TokenTree> = contents.clone().into_iter().collect();
    match trees.as_slice() {
        [TokenTree::Ident(name), TokenTree::Punct(eq), TokenTree::Literal(lit)]
            if name == "path" && eq.as_char() == '=' =>
        {
            string_literal(&lit.to_string())
        }
        _ => None,
    }
}

fn is_doc_attribute(contents: &TokenStream) -> bool {
    matches!(contents.clone().into_iter().next(), Some(TokenTree::Ident(i)) if i == "doc")
}

fn is_cfg_test(contents: &TokenStream) -> bool {
    let text: String = contents.to_string().split_whitespace().collect();
    text == "cfg(test)"
}

/// Drops doc comments and `#[cfg(test)]` items (recursively), so neither changes a hash.
fn strip_ignored(tokens: TokenStream) -> TokenStream {
    let trees: Vec<TokenTree> = tokens.into_iter().collect();
    let mut out: Vec<TokenTree> = Vec::with_capacity(trees.len());
    let mut i = 0;
    while i < trees.len() {
        if let Some((next, contents)) = attribute_at(&trees, i) {
            if is_doc_attribute(&contents) {
                i = next;
                continue;
            }
            if is_cfg_test(&contents) {
                i = skip_item(&trees, next);
                continue;
            }
        }
        match &trees[i] {
            TokenTree::Group(g) => {
                let mut group = proc_macro2::Group::new(g.delimiter(), strip_ignored(g.stream()));
                group.set_span(g.span());
                out.push(TokenTree::Group(group));
            }
            other => out.push(other.clone()),
        }
        i += 1;
    }
    out.into_iter().collect()
}

/// The index after the item starting at `i`: through its first top-level `;` or brace group
/// (attributes of the item are skipped with it).
fn skip_item(trees: &[TokenTree], mut i: usize) -> usize {
    while let Some((next, _)) = attribute_at(trees, i) {
        i = next;
    }
    while i < trees.len() {
        match &trees[i] {
            TokenTree::Punct(p) if p.as_char() == ';' => return i + 1,
            TokenTree::Group(g) if g.delimiter() == Delimiter::Brace => {
                // `struct S { … }`, `mod m { … }`, `fn f() { … }`, `impl X { … }`; a trailing `;`
                // never follows these.
                return i + 1;
            }
            _ => i += 1,
        }
    }
    i
}

/// Tokens in a canonical text form: one token per entry, spacing of punctuation kept (it is
/// significant: `< <` vs `<<` in some positions), everything else dropped.
fn canonical_tokens(tokens: &TokenStream) -> String {
    let mut out = String::new();
    write_tokens(tokens, &mut out);
    out
}

fn write_tokens(tokens: &TokenStream, out: &mut String) {
    for tree in tokens.clone() {
        match tree {
            TokenTree::Group(g) => {
                let (open, close) = match g.delimiter() {
                    Delimiter::Parenthesis => ("(", ")"),
                    Delimiter::Brace => ("{", "}"),
                    Delimiter::Bracket => ("[", "]"),
                    Delimiter::None => ("«", "»"),
                };
                out.push_str(open);
                out.push('\u{1}');
                write_tokens(&g.stream(), out);
                out.push_str(close);
                out.push('\u{1}');
            }
            TokenTree::Punct(p) => {
                out.push(p.as_char());
                out.push(if p.spacing() == proc_macro2::Spacing::Joint { '\u{2}' } else { '\u{1}' });
            }
            TokenTree::Ident(i) => {
                let _ = write!(out, "{i}\u{1}");
            }
            TokenTree::Literal(l) => {
                let _ = write!(out, "{l}\u{1}");
            }
        }
    }
}

fn string_literal(text: &str) -> Option<String> {
    let inner = text.strip_prefix('"')?.strip_suffix('"')?;
    if inner.contains('\\') {
        return None;
    }
    Some(inner.to_string())
}

/// `include_str!("…")` / `include_bytes!("…")` with a literal path, anywhere in the tokens.
fn embedded_files(tokens: &TokenStream) -> Vec<(String, String)> {
    let mut out = vec![];
    let trees: Vec<TokenTree> = tokens.clone().into_iter().collect();
    for (i, tree) in trees.iter().enumerate() {
        if let TokenTree::Group(g) = tree {
            out.extend(embedded_files(&g.stream()));
        }
        let TokenTree::Ident(name) = tree else { continue };
        let name = name.to_string();
        if name != "include_str" && name != "include_bytes" {
            continue;
        }
        let bang = matches!(trees.get(i + 1), Some(TokenTree::Punct(p)) if p.as_char() == '!');
        if let (true, Some(TokenTree::Group(args))) = (bang, trees.get(i + 2)) {
            if let Some(TokenTree::Literal(lit)) = args.stream().into_iter().next() {
                if let Some(path) = string_literal(&lit.to_string()) {
                    out.push((name, path));
                }
            }
        }
    }
    out
}

/// Every path written in the tokens, as its segments; `a::{b, c::d}` gives `a::b` and `a::c::d`.
fn referenced_paths(tokens: &TokenStream) -> Vec<Vec<String>> {
    let mut out = vec![];
    collect_paths(&tokens.clone().into_iter().collect::<Vec<_>>(), &[], &mut out);
    out
}

fn is_path_sep(trees: &[TokenTree], i: usize) -> bool {
    matches!((trees.get(i), trees.get(i + 1)),
        (Some(TokenTree::Punct(a)), Some(TokenTree::Punct(b)))
            if a.as_char() == ':' && b.as_char() == ':' && a.spacing() == proc_macro2::Spacing::Joint)
}

fn collect_paths(trees: &[TokenTree], prefix: &[String], out: &mut Vec<Vec<String>>) {
    let mut i = 0;
    while i < trees.len() {
        match &trees[i] {
            // `pub(crate)`, `pub(super)`, `pub(in crate::a)`: a visibility names who may see an
            // item, not code the item uses (counting it made every `pub(crate)` module use the root,
            // and so the whole crate).
            TokenTree::Ident(ident)
                if ident == "pub"
                    && matches!(trees.get(i + 1), Some(TokenTree::Group(g)) if g.delimiter() == Delimiter::Parenthesis) =>
            {
                i += 2;
            }
            TokenTree::Ident(ident) => {
                let mut segments = prefix.to_vec();
                segments.push(ident.to_string());
                let mut j = i + 1;
                let mut grouped = false;
                loop {
                    if !is_path_sep(trees, j) {
                        break;
                    }
                    match trees.get(j + 2) {
                        Some(TokenTree::Ident(next)) => {
                            segments.push(next.to_string());
                            j += 3;
                        }
                        Some(TokenTree::Group(g)) if g.delimiter() == Delimiter::Brace => {
                            for mut part in split_commas(&g.stream().into_iter().collect::<Vec<_>>()) {
                                // `name as alias`: the alias is no path.
                                if let Some(at) = part.iter().position(|t| is_ident(t, "as")) {
                                    part.truncate(at);
                                }
                                collect_paths(&part, &segments, out);
                            }
                            j += 3;
                            grouped = true;
                            break;
                        }
                        _ => {
                            // `x::<T>` (turbofish) or `x::*`.
                            j += 2;
                            break;
                        }
                    }
                }
                if !grouped {
                    out.push(segments);
                }
                i = j;
            }
            TokenTree::Group(g) => {
                collect_paths(&g.stream().into_iter().collect::<Vec<_>>(), &[], out);
                i += 1;
            }
            _ => i += 1,
        }
    }
}

fn split_commas(trees: &[TokenTree]) -> Vec<Vec<TokenTree>> {
    let mut parts = vec![vec![]];
    for tree in trees {
        match tree {
            TokenTree::Punct(p) if p.as_char() == ',' => parts.push(vec![]),
            other => parts.last_mut().expect("one part at least").push(other.clone()),
        }
    }
    parts
}

/// The module of this crate a path reaches from module `from`, if any: the longest module prefix.
fn resolve(segments: &[String], from: &str, modules: &BTreeSet<String>) -> Option<String> {
    let first = segments.first()?;
    let (mut base, rest): (Vec<String>, &[String]) = match first.as_str() {
        "crate" => (vec![], &segments[1..]),
        "self" => (split(from), &segments[1..]),
        "super" => {
            let mut base = split(from);
            let mut rest = segments;
            while rest.first().map(String::as_str) == Some("super") {
                base.pop();
                rest = &rest[1..];
            }
            (base, rest)
        }
        // A bare name: a child module of `from` (or an item/crate, which resolves to nothing).
        _ => {
            let child = join(&split(from), first);
            if !modules.contains(&child) {
                return None;
            }
            (split(from), segments)
        }
    };
    let mut found = base.join("::");
    for segment in rest {
        base.push(segment.clone());
        let candidate = base.join("::");
        if modules.contains(&candidate) {
            found = candidate;
        } else {
            break;
        }
    }
    Some(found)
}

fn split(path: &str) -> Vec<String> {
    if path.is_empty() {
        vec![]
    } else {
        path.split("::").map(str::to_string).collect()
    }
}

fn join(base: &[String], name: &str) -> String {
    if base.is_empty() {
        name.to_string()
    } else {
        format!("{}::{name}", base.join("::"))
    }
}

/// Fingerprints of a package's dependencies, by the name code uses: registry crates by locked
/// version and checksum with their dependencies' (transitively), path crates by `path_hash`.
pub fn external_fingerprints(
    manifest_dir: &Path,
    lock_file: &Path,
    path_hash: &dyn Fn(&str, &Path) -> Result<String, Error>,
) -> Result<BTreeMap<String, String>, Error> {
    let manifest: toml::Table = read_toml(&manifest_dir.join("Cargo.toml"))?;
    let lock: toml::Table = read_toml(lock_file)?;
    let packages = locked_packages(&lock);
    let mut out = BTreeMap::new();
    let deps = manifest.get("dependencies").and_then(|d| d.as_table()).cloned().unwrap_or_default();
    for (name, spec) in deps {
        let package = spec.get("package").and_then(|p| p.as_str()).unwrap_or(&name).to_string();
        let code_name = name.replace('-', "_");
        let fingerprint = match spec.get("path").and_then(|p| p.as_str()) {
            Some(path) => path_hash(&package, &manifest_dir.join(path))?,
            None => locked_closure(&packages, &package)
                .ok_or_else(|| Error(format!("dependency `{package}` is not in {}", lock_file.display())))?,
        };
        out.insert(code_name, fingerprint);
    }
    Ok(out)
}

fn read_toml(path: &Path) -> Result<toml::Table, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| Error(format!("cannot read {}: {e}", path.display())))?;
    text.parse().map_err(|e| Error(format!("{}: {e}", path.display())))
}

/// name → [(version, checksum, dependency names)] from a lock file.
type LockedPackages = BTreeMap<String, Vec<(String, String, Vec<String>)>>;

fn locked_packages(lock: &toml::Table) -> LockedPackages {
    let mut out: LockedPackages = BTreeMap::new();
    for package in lock.get("package").and_then(|p| p.as_array()).into_iter().flatten() {
        let field = |k: &str| package.get(k).and_then(|v| v.as_str()).unwrap_or_default().to_string();
        let deps = package
            .get("dependencies")
            .and_then(|d| d.as_array())
            .into_iter()
            .flatten()
            .filter_map(|d| d.as_str().map(str::to_string))
            .collect();
        out.entry(field("name")).or_default().push((field("version"), field("checksum"), deps));
    }
    out
}

/// Hash of a registry package and everything it depends on. A dependency written `name version`
/// picks that version; a plain name picks the only one.
fn locked_closure(packages: &LockedPackages, root: &str) -> Option<String> {
    let mut seen = BTreeSet::new();
    let mut pending = vec![root.to_string()];
    let mut hasher = blake3::Hasher::new();
    packages.get(root)?;
    while let Some(spec) = pending.pop() {
        if !seen.insert(spec.clone()) {
            continue;
        }
        let mut words = spec.split_whitespace();
        let name = words.next().unwrap_or_default();
        let version = words.next();
        let Some(candidates) = packages.get(name) else { continue };
        for (v, checksum, deps) in candidates.iter().filter(|(v, _, _)| version.is_none_or(|want| want == v)) {
            hasher.update(format!("{name} {v} {checksum}\0").as_bytes());
            pending.extend(deps.iter().cloned());
        }
    }
    Some(hex(hasher))
}

/// `rustc -vV` and the target: part of every fingerprint.
pub fn toolchain() -> String {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let version = std::process::Command::new(rustc)
        .arg("-vV")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).to_string())
        .unwrap_or_default();
    format!("{version}\ntarget {}", std::env::var("TARGET").unwrap_or_default())
}

/// What a build script calls: writes `$OUT_DIR/{out_name}` with the table `const_name` for the
/// crate rooted at `root`, and tells cargo which files to watch.
pub struct Build {
    manifest_dir: PathBuf,
    lock_file: PathBuf,
    toolchain: String,
}

impl Build {
    pub fn from_env() -> Build {
        let manifest_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").expect("run from a build script"));
        let lock_file = find_lock_file(&manifest_dir);
        println!("cargo:rerun-if-changed={}", lock_file.display());
        Build { manifest_dir, lock_file, toolchain: toolchain() }
    }

    fn path_hash(&self, _package: &str, dir: &Path) -> Result<String, Error> {
        let externals = external_fingerprints(dir, &self.lock_file, &|p, d| self.path_hash(p, d))?;
        let graph = crate_graph(&dir.join("src/lib.rs"), externals, self.toolchain.clone())?;
        println!("cargo:rerun-if-changed={}", dir.join("src").display());
        println!("cargo:rerun-if-changed={}", dir.join("Cargo.toml").display());
        Ok(whole_crate_hash(&graph))
    }

    /// The graph of the crate rooted at `root` (relative to the package).
    pub fn graph(&self, root: &str) -> Result<CrateGraph, Error> {
        let externals = external_fingerprints(&self.manifest_dir, &self.lock_file, &|p, d| self.path_hash(p, d))?;
        let graph = crate_graph(&self.manifest_dir.join(root), externals, self.toolchain.clone())?;
        for file in graph.files() {
            println!("cargo:rerun-if-changed={}", file.display());
        }
        if let Some(dir) = self.manifest_dir.join(root).parent() {
            // New modules appear as new files.
            println!("cargo:rerun-if-changed={}", dir.display());
        }
        println!("cargo:rerun-if-changed={}", self.manifest_dir.join("Cargo.toml").display());
        Ok(graph)
    }

    pub fn write(&self, root: &str, out_name: &str, const_name: &str) {
        let graph = self.graph(root).unwrap_or_else(|e| panic!("code fingerprints of {root}: {e}"));
        let out_dir = PathBuf::from(std::env::var("OUT_DIR").expect("OUT_DIR"));
        std::fs::write(out_dir.join(out_name), graph.generated_table(const_name)).expect("write fingerprint table");
    }
}

fn find_lock_file(manifest_dir: &Path) -> PathBuf {
    let mut dir = Some(manifest_dir);
    while let Some(d) = dir {
        if d.join("Cargo.lock").is_file() {
            return d.join("Cargo.lock");
        }
        dir = d.parent();
    }
    manifest_dir.join("Cargo.lock")
}

#[cfg(test)]
mod tests;
