//! Configuration errors: every one names the file, points at the offending text and says what to
//! change. Rendered with source spans by miette.

use miette::{Diagnostic, LabeledSpan, NamedSource};
use std::ops::Range;
use std::sync::Arc;

/// A pipeline file's text as errors show it (the file plus any `--set` overrides).
#[derive(Debug, Clone)]
pub struct SourceText {
    pub name: String,
    pub text: Arc<String>,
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
        ConfigError(Box::new(Details { message: message.into(), src: None, labels: vec![], help: Some(help.into()) }))
    }

    pub fn at(
        source: &SourceText,
        span: Range<usize>,
        message: impl Into<String>,
        label: impl Into<String>,
    ) -> ConfigError {
        ConfigError(Box::new(Details {
            message: message.into(),
            src: Some(NamedSource::new(source.name.clone(), source.text.clone()).with_language("toml")),
            labels: vec![LabeledSpan::new_primary_with_span(Some(label.into()), span)],
            help: None,
        }))
    }

    /// The same error under another message (e.g. with the place that caused it in front).
    pub fn rename(mut self, message: impl Into<String>) -> ConfigError {
        self.0.message = message.into();
        self
    }

    pub fn help(mut self, help: impl Into<String>) -> ConfigError {
        self.0.help = Some(help.into());
        self
    }

    pub fn also(mut self, span: Range<usize>, label: impl Into<String>) -> ConfigError {
        self.0.labels.push(LabeledSpan::new_with_span(Some(label.into()), span));
        self
    }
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
