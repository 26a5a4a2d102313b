//! # wavecrab-diag
//!
//! One diagnostics type for every file the stack reads (scenarios, hardware descriptions, the
//! sensor table, the stack's configuration file): `file:line:col: table.key: what is wrong`.
//! Locations come from the toml crate's spans, never from the text of its messages: a
//! deserialisation error is placed at its span and named by the key whose value holds that
//! span.

#![warn(missing_docs)]

use std::fmt;
use std::ops::Range;

use toml::de::{DeTable, DeValue};

pub mod keys;

/// One problem in a file: where it is and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError {
    /// The file as the user named it.
    pub file: String,
    /// 1-based line, 0 when the problem is the file as a whole.
    pub line: usize,
    /// 1-based column, 0 when unknown.
    pub column: usize,
    /// The dotted key, `table.key` (the table alone for a problem with a whole table).
    pub key: String,
    /// What is wrong.
    pub message: String,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.line, self.column) {
            (0, _) => write!(f, "{}: {}: {}", self.file, self.key, self.message),
            (line, 0) => write!(f, "{}:{line}: {}: {}", self.file, self.key, self.message),
            (line, col) => write!(f, "{}:{line}:{col}: {}: {}", self.file, self.key, self.message),
        }
    }
}

impl std::error::Error for ConfigError {}

/// Every problem found in one file, in file order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigErrors(pub Vec<ConfigError>);

impl fmt::Display for ConfigErrors {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, e) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{e}")?;
        }
        Ok(())
    }
}

impl std::error::Error for ConfigErrors {}

impl From<ConfigError> for ConfigErrors {
    fn from(e: ConfigError) -> Self {
        ConfigErrors(vec![e])
    }
}

impl ConfigErrors {
    /// A TOML syntax or type error, located in `src` by its span and named by the key at
    /// that span.
    pub fn from_toml(e: &toml::de::Error, src: &str, file: &str) -> Self {
        let message = e.message().trim().to_owned();
        let key = match e.span() {
            Some(span) => key_at(src, span.start).unwrap_or_else(|| "syntax".to_owned()),
            None => "file".to_owned(),
        };
        ConfigErrors(vec![at(src, file, e.span(), &key, message)])
    }
}

/// A problem at byte range `span` of `src` (none: the file as a whole).
pub fn at(src: &str, file: &str, span: Option<Range<usize>>, key: &str, message: String) -> ConfigError {
    let (line, column) = span.map(|s| line_col(src, s.start)).unwrap_or((0, 0));
    ConfigError { file: file.to_owned(), line, column, key: key.to_owned(), message }
}

/// 1-based line and column of byte offset `at` in `src`.
pub fn line_col(src: &str, at: usize) -> (usize, usize) {
    let at = at.min(src.len());
    let before = &src[..at];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map_or(at, |nl| at - nl - 1) + 1;
    (line, col)
}

/// The dotted key of `src` whose key or value holds byte offset `at`, the innermost one; a
/// table when `at` is in a table but on none of its keys (a missing key). None when `src`
/// does not parse or nothing holds `at`.
pub fn key_at(src: &str, at: usize) -> Option<String> {
    let doc = DeTable::parse(src).ok()?;
    let mut best: Option<(usize, String)> = None;
    find(doc.get_ref(), "", at, &mut best);
    best.map(|(_, k)| k)
}

/// Records in `best` the narrowest span holding `at` (its length, its key).
fn find(table: &DeTable<'_>, path: &str, at: usize, best: &mut Option<(usize, String)>) {
    for (key, value) in table {
        let full = if path.is_empty() { key.get_ref().to_string() } else { format!("{path}.{}", key.get_ref()) };
        let mut consider = |span: Range<usize>| {
            if span.contains(&at) || (span.is_empty() && span.start == at) {
                let len = span.len();
                if best.as_ref().is_none_or(|(l, _)| len < *l) {
                    *best = Some((len, full.clone()));
                }
            }
        };
        consider(key.span());
        consider(value.span());
        match value.get_ref() {
            DeValue::Table(t) => find(t, &full, at, best),
            DeValue::Array(a) => {
                for v in a.iter() {
                    if let DeValue::Table(t) = v.get_ref() {
                        find(t, &full, at, best);
                    }
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Cell {
        leg: u32,
    }

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Gait {
        legs: u32,
    }

    #[derive(Debug, serde::Deserialize)]
    #[allow(dead_code)]
    struct Doc {
        gait: Option<Gait>,
        #[serde(default)]
        cell: Vec<Cell>,
    }

    fn first(src: &str) -> String {
        let e = toml::from_str::<Doc>(src).unwrap_err();
        ConfigErrors::from_toml(&e, src, "f.toml").0[0].to_string()
    }

    #[test]
    fn a_type_error_is_named_by_the_key_that_holds_it() {
        let t = first("[gait]\nlegs = \"four\"\n");
        assert!(t.starts_with("f.toml:2:8: gait.legs: "), "{t}");
        let t = first("[[cell]]\nleg = 1\n[[cell]]\nleg = -2\n");
        assert!(t.starts_with("f.toml:4:7: cell.leg: "), "{t}");
    }

    #[test]
    fn a_syntax_error_is_located() {
        let t = first("[gait]\nlegs = = 4\n");
        assert!(t.starts_with("f.toml:2:"), "{t}");
    }

    #[test]
    fn the_format_is_file_line_column_key_message() {
        let e = at("a\nbc = 1\n", "x.toml", Some(5..6), "t.bc", "too big".into());
        assert_eq!(e.to_string(), "x.toml:2:4: t.bc: too big");
        let e = at("", "x.toml", None, "t", "missing".into());
        assert_eq!(e.to_string(), "x.toml: t: missing");
    }
}
