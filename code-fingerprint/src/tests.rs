use super::*;

/// A small crate: `shared` is used by `alpha` (through a `use` group) and by `beta::inner`
/// (through `super::super`); `gamma` uses nothing; `data.txt` is embedded by `beta`.
fn fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    std::fs::create_dir_all(src.join("beta")).unwrap();
    let files = [
        ("lib.rs", "pub mod alpha;\npub mod beta;\npub mod gamma;\npub mod shared;\n#[cfg(test)]\nmod tests;\n"),
        ("alpha.rs", "use crate::{gamma as _, shared::{self, Thing}};\npub fn a() -> Thing { shared::make() }\n"),
        ("beta/mod.rs", "pub mod inner;\npub const DATA: &str = include_str!(\"../../data.txt\");\n"),
        ("beta/inner.rs", "pub fn b() -> u32 { super::super::shared::make().0 }\n"),
        ("gamma.rs", "/// Doc.\npub fn g() -> u32 { 1 + 2 }\npub(crate) fn h() {}\npub(in crate::gamma) fn k() {}\n#[cfg(test)]\nmod tests { #[test] fn t() {} }\n"),
        ("shared.rs", "pub struct Thing(pub u32);\npub fn make() -> Thing { Thing(7) }\n"),
        ("tests.rs", "#[test] fn x() {}\n"),
    ];
    for (name, text) in files {
        std::fs::write(src.join(name), text).unwrap();
    }
    std::fs::write(dir.path().join("data.txt"), "table v1").unwrap();
    dir
}

fn fingerprints(dir: &Path) -> BTreeMap<String, String> {
    let graph = crate_graph(&dir.join("src/lib.rs"), BTreeMap::new(), "rustc test".into()).unwrap();
    graph.modules.keys().map(|m| (m.clone(), graph.fingerprint(m))).collect()
}

fn edit(dir: &Path, file: &str, from: &str, to: &str) {
    let path = dir.join("src").join(file);
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains(from), "{file} has no `{from}`");
    std::fs::write(&path, text.replace(from, to)).unwrap();
}

fn changed(before: &BTreeMap<String, String>, after: &BTreeMap<String, String>) -> Vec<String> {
    before.keys().filter(|m| before[*m] != after[*m]).cloned().collect()
}

#[test]
fn uses_are_found_through_groups_super_and_children() {
    let dir = fixture();
    let graph = crate_graph(&dir.path().join("src/lib.rs"), BTreeMap::new(), String::new()).unwrap();
    assert_eq!(graph.closure("alpha"), ["alpha", "gamma", "shared"].map(String::from).into());
    assert_eq!(graph.closure("beta"), ["beta", "beta::inner", "shared"].map(String::from).into());
    assert_eq!(graph.closure("gamma"), ["gamma"].map(String::from).into());
    assert!(!graph.modules.contains_key("tests"), "#[cfg(test)] modules are not part of the binary");
}

#[test]
fn a_shared_module_rekeys_its_users_only() {
    let dir = fixture();
    let before = fingerprints(dir.path());
    edit(dir.path(), "shared.rs", "Thing(7)", "Thing(8)");
    let after = fingerprints(dir.path());
    assert_eq!(changed(&before, &after), ["", "alpha", "beta", "beta::inner", "shared"]);
}

#[test]
fn a_leaf_edit_rekeys_nothing_else() {
    let dir = fixture();
    let before = fingerprints(dir.path());
    edit(dir.path(), "gamma.rs", "1 + 2", "1 + 3");
    assert_eq!(changed(&before, &fingerprints(dir.path())), ["", "alpha", "gamma"]);
}

#[test]
fn comments_docs_formatting_and_tests_do_not_rekey() {
    let dir = fixture();
    let before = fingerprints(dir.path());
    edit(dir.path(), "gamma.rs", "/// Doc.", "/// Another doc.\n// a comment\n/* block */");
    edit(dir.path(), "gamma.rs", "pub fn g() -> u32 { 1 + 2 }", "pub fn g()\n    -> u32 {\n    1 + 2\n}");
    edit(dir.path(), "gamma.rs", "fn t() {}", "fn t() { assert!(false) }");
    edit(dir.path(), "tests.rs", "fn x() {}", "fn x() { panic!() }");
    assert!(changed(&before, &fingerprints(dir.path())).is_empty());
}

#[test]
fn embedded_data_enters_by_content() {
    let dir = fixture();
    let before = fingerprints(dir.path());
    std::fs::write(dir.path().join("data.txt"), "table v2").unwrap();
    assert_eq!(changed(&before, &fingerprints(dir.path())), ["", "beta"]);
}

#[test]
fn a_token_change_that_keeps_the_text_shape_still_rekeys() {
    // `a - -b` and `a--b` differ only in spacing but `--` is not one token in Rust; `<<` vs `< <`
    // in a generic position differ in meaning: punctuation spacing is kept.
    let dir = fixture();
    let before = fingerprints(dir.path());
    edit(dir.path(), "gamma.rs", "1 + 2", "1 +2");
    assert!(changed(&before, &fingerprints(dir.path())).is_empty(), "whitespace around a lone `+` is not a token");
    edit(dir.path(), "gamma.rs", "1 +2", "1 + -2");
    assert!(!changed(&before, &fingerprints(dir.path())).is_empty());
}

#[test]
fn external_crates_enter_by_their_lock_entry() {
    let dir = fixture();
    edit(dir.path(), "gamma.rs", "1 + 2", "serde_json::from_str::<u32>(\"3\").unwrap()");
    let externals = |v: &str| BTreeMap::from([("serde_json".to_string(), v.to_string())]);
    let fp = |v: &str| {
        let graph = crate_graph(&dir.path().join("src/lib.rs"), externals(v), String::new()).unwrap();
        (graph.fingerprint("gamma"), graph.fingerprint("shared"))
    };
    let (gamma1, shared1) = fp("1.0.1");
    let (gamma2, shared2) = fp("1.0.2");
    assert_ne!(gamma1, gamma2);
    assert_eq!(shared1, shared2);
}

#[test]
fn locked_closure_follows_dependencies() {
    let lock: toml::Table = r#"
[[package]]
name = "a"
version = "1.0.0"
checksum = "aa"
dependencies = ["b", "c 2.0.0"]
[[package]]
name = "b"
version = "1.0.0"
checksum = "bb"
[[package]]
name = "c"
version = "1.0.0"
checksum = "c1"
[[package]]
name = "c"
version = "2.0.0"
checksum = "c2"
"#
    .parse()
    .unwrap();
    let packages = locked_packages(&lock);
    let a = locked_closure(&packages, "a").unwrap();
    let mut changed_c1 = packages.clone();
    changed_c1.get_mut("c").unwrap()[0].1 = "c1-new".into();
    assert_eq!(a, locked_closure(&changed_c1, "a").unwrap(), "a uses c 2.0.0, not 1.0.0");
    let mut changed_c2 = packages.clone();
    changed_c2.get_mut("c").unwrap()[1].1 = "c2-new".into();
    assert_ne!(a, locked_closure(&changed_c2, "a").unwrap());
}
