//! Configuration errors: every one names the file, points at the offending text and says what to
//! change. Rendered with source spans by miette.

use miette::{Diagnostic, LabeledSpan, NamedSource};
use std::ops::Range;
use std::sync::Arc;

/// A pipeline file's text as errors show it (the file plus any `--set` overrides, appended as a
/// table the user never wrote: errors there are shown as the `--set` argument itself).
#[derive(Debug, Clone)]
pub struct SourceText {
    pub name: String,
    pub text: Arc<String>,
    /// The `--set` lines appended after the file's own text.
    pub overrides: Arc<Vec<OverrideLine>>,
}

impl SourceText {
    pub fn file(name: String, text: String) -> SourceText {
        SourceText { name, text: Arc::new(text), overrides: Arc::default() }
    }
}

/// Where one `--set STAGE.PARAM=VALUE` stands in the combined text, and how it was typed.
#[derive(Debug, Clone)]
pub struct OverrideLine {
    /// The quoted key `"STAGE.PARAM"` in the combined text.
    pub key: Range<usize>,
    /// Start of VALUE in the combined text; VALUE runs to the end of the line.
    pub value_start: usize,
    pub line_end: usize,
    pub target: String,
    pub value: String,
}

/// Longest stretch of a user's text an error repeats: a 10 MB value is not echoed back whole.
pub const MAX_ECHO: usize = 200;

/// `text` cut to about `MAX_ECHO` characters: its head and its tail (where messages say what was
/// expected), and how much was left out between them.
pub fn capped(text: &str) -> String {
    if text.len() <= MAX_ECHO {
        return text.to_string();
    }
    let mut head = MAX_ECHO * 2 / 3;
    while !text.is_char_boundary(head) {
        head -= 1;
    }
    let mut tail = text.len() - MAX_ECHO / 3;
    while !text.is_char_boundary(tail) {
        tail += 1;
    }
    format!("{}… ({} more bytes not shown) …{}", &text[..head], tail - head, &text[tail..])
}

/// The source and span an error is shown with: a `--set` argument as typed; a line too long to
/// show cut to a window around the span.
fn displayed(source: &SourceText, span: Range<usize>) -> (NamedSource<Arc<String>>, Range<usize>) {
    if let Some(line) = source.overrides.iter().find(|o| span.start >= o.key.start && span.start <= o.line_end) {
        let prefix = "--set ";
        let text = format!("{prefix}{}={}", line.target, line.value);
        let value_at = prefix.len() + line.target.len() + 1;
        let mapped = if span.start >= line.value_start {
            let from = value_at + (span.start - line.value_start);
            from..(from + span.len()).min(text.len())
        } else {
            prefix.len()..prefix.len() + line.target.len()
        };
        return window(NamedSource::new("the command line", Arc::new(text)), mapped, "the command line");
    }
    window(NamedSource::new(source.name.clone(), source.text.clone()).with_language("toml"), span, &source.name)
}

/// A source whose marked line is longer than a screen is cut to the span's neighbourhood.
fn window(
    source: NamedSource<Arc<String>>,
    span: Range<usize>,
    name: &str,
) -> (NamedSource<Arc<String>>, Range<usize>) {
    let text = source.inner().clone();
    let start = span.start.min(text.len());
    let line_start = text[..start].rfind('\n').map_or(0, |i| i + 1);
    let line_end = text[start..].find('\n').map_or(text.len(), |i| start + i);
    if line_end - line_start <= 2 * MAX_ECHO {
        return (source, span);
    }
    let line_number = text[..line_start].matches('\n').count() + 1;
    let mut from = start.saturating_sub(MAX_ECHO / 2).max(line_start);
    while !text.is_char_boundary(from) {
        from -= 1;
    }
    let mut to = (start + MAX_ECHO).min(line_end);
    while !text.is_char_boundary(to) {
        to += 1;
    }
    let shown = format!(
        "…{}… ({} bytes of line {line_number} not shown)",
        &text[from..to],
        (line_end - line_start) - (to - from)
    );
    let mapped_start = 3 + (start - from); // "…" is 3 bytes
    let mapped_end = (mapped_start + span.len()).min(3 + (to - from));
    let named =
        NamedSource::new(format!("{name}, line {line_number} (shortened)"), Arc::new(shown)).with_language("toml");
    (named, mapped_start..mapped_end.max(mapped_start))
}

/// Boxed, so that `Result<_, ConfigError>` stays small on the happy path.
#[derive(Debug, thiserror::Error)]
#[error("{}", .0.message)]
pub struct ConfigError(Box<Details>);

#[derive(Debug)]
pub struct Details {
    pub message: String,
    pub src: Option<NamedSource<Arc<String>>>,
    pub labels: Vec<LabeledSpan>,
    pub help: Option<String>,
}

impl std::ops::Deref for ConfigError {
    type Target = Details;
    fn deref(&self) -> &Details {
        &self.0
    }
}

impl Diagnostic for ConfigError {
    fn code<'a>(&'a self) -> Option<Box<dyn std::fmt::Display + 'a>> {
        Some(Box::new("pipeline::config"))
    }
    fn help<'a>(&'a self) -> Option<Box<dyn std::fmt::Display + 'a>> {
        self.help.as_ref().map(|h| Box::new(h) as Box<dyn std::fmt::Display>)
    }
    fn source_code(&self) -> Option<&dyn miette::SourceCode> {
        self.src.as_ref().map(|s| s as &dyn miette::SourceCode)
    }
    fn labels(&self) -> Option<Box<dyn Iterator<Item = LabeledSpan> + '_>> {
        (!self.labels.is_empty()).then(|| Box::new(self.labels.iter().cloned()) as Box<dyn Iterator<Item = _>>)
    }
}

impl ConfigError {
    /// An error without a place in a file (e.g. the file cannot be read).
    pub fn plain(message: impl Into<String>, help: impl Into<String>) -> ConfigError {
        ConfigError(Box::new(Details {
            message: capped_lines(&message.into()),
            src: None,
            labels: vec![],
            help: Some(capped_lines(&help.into())),
        }))
    }

    pub fn at(
        source: &SourceText,
        span: Range<usize>,
        message: impl Into<String>,
        label: impl Into<String>,
    ) -> ConfigError {
        let (src, span) = displayed(source, span);
        ConfigError(Box::new(Details {
            message: capped_lines(&message.into()),
            src: Some(src),
            labels: vec![LabeledSpan::new_primary_with_span(Some(capped(&label.into())), span)],
            help: None,
        }))
    }

    /// The same error under another message (e.g. with the place that caused it in front).
    pub fn rename(mut self, message: impl Into<String>) -> ConfigError {
        self.0.message = capped_lines(&message.into());
        self
    }

    pub fn help(mut self, help: impl Into<String>) -> ConfigError {
        self.0.help = Some(capped_lines(&help.into()));
        self
    }

    pub fn also(mut self, span: Range<usize>, label: impl Into<String>) -> ConfigError {
        self.0.labels.push(LabeledSpan::new_with_span(Some(label.into()), span));
        self
    }
}

/// Each line of a message capped (messages quote values, names and serde's view of them).
fn capped_lines(text: &str) -> String {
    if text.len() <= 4 * MAX_ECHO {
        return text.to_string();
    }
    text.lines().map(capped).collect::<Vec<_>>().join("\n")
}

/// The closest known name, for "did you mean" hints.
pub fn closest<'a>(wanted: &str, known: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    known
        .into_iter()
        .map(|k| (strsim::damerau_levenshtein(wanted, k), k))
        .filter(|(d, k)| *d <= 3.max(k.len() / 3))
        .min()
        .map(|(_, k)| k)
}

/// "did you mean `x`?" or the list of every valid name.
pub fn suggestion(what: &str, wanted: &str, known: Vec<&str>) -> String {
    match closest(wanted, known.iter().copied()) {
        Some(best) => format!("did you mean `{best}`? Valid {what}: {}", list(&known)),
        None if known.is_empty() => format!("this stage kind has no {what}"),
        None => format!("valid {what}: {}", list(&known)),
    }
}

fn list(names: &[&str]) -> String {
    names.iter().map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
}

/// Renders a diagnostic as the CLI prints it, without colour (for logs and golden tests).
pub fn render_plain(diagnostic: &dyn Diagnostic) -> String {
    let mut out = String::new();
    miette::GraphicalReportHandler::new_themed(miette::GraphicalTheme::unicode_nocolor())
        .with_width(100)
        .render_report(&mut out, diagnostic)
        .expect("rendering to a string cannot fail");
    out
}
