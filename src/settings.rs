//! How every settings file is read and checked (the leaf of the crate's config): a TOML
//! file parses into serde structs with `deny_unknown_fields`, which validate into
//! unit-checked values; errors name the file, the line, the key path and what was
//! expected. `config.toml`, `calib/motors.toml` and `calib/camera.toml` all load
//! through [`load_toml`].

use serde::de::DeserializeOwned;
use std::fmt;
use std::path::{Path, PathBuf};

/// What was wrong with one key, before the file and line are known. `key` is relative
/// to the section being validated; [`FieldError::within`] prefixes the section path.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldError {
    /// Key path, e.g. `obstacles[0].size`.
    pub key: String,
    /// What was expected and what was found, e.g. `must be two positive numbers (m), got [0.4, -1]`.
    pub message: String,
}

impl FieldError {
    /// An error for `key`.
    pub fn new(key: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            key: key.into(),
            message: message.into(),
        }
    }

    /// The same error seen from the enclosing section `prefix`.
    pub fn within(mut self, prefix: &str) -> Self {
        self.key = if self.key.is_empty() {
            prefix.to_string()
        } else if self.key.starts_with('[') {
            format!("{prefix}{}", self.key)
        } else {
            format!("{prefix}.{}", self.key)
        };
        self
    }
}

impl fmt::Display for FieldError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}

/// A config section: the serde form validates into the stage's parameters.
pub trait Section {
    /// The validated, unit-checked parameters the stage is built from.
    type Params;
    /// Check ranges and units; errors carry the key relative to this section.
    fn validate(&self) -> Result<Self::Params, FieldError>;
}

/// Helpers for the range checks every section repeats.
pub mod check {
    use super::FieldError;

    /// A finite number > 0.
    pub fn positive(key: &str, v: f64, unit: &str) -> Result<f64, FieldError> {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(FieldError::new(
                key,
                format!("must be a positive number ({unit}), got {v}"),
            ))
        }
    }

    /// A finite number >= 0.
    pub fn non_negative(key: &str, v: f64, unit: &str) -> Result<f64, FieldError> {
        if v.is_finite() && v >= 0.0 {
            Ok(v)
        } else {
            Err(FieldError::new(
                key,
                format!("must be a non-negative number ({unit}), got {v}"),
            ))
        }
    }

    /// A finite number in `[lo, hi]`.
    pub fn in_range(key: &str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<f64, FieldError> {
        if v.is_finite() && v >= lo && v <= hi {
            Ok(v)
        } else {
            Err(FieldError::new(
                key,
                format!("must be a number in [{lo}, {hi}] ({unit}), got {v}"),
            ))
        }
    }

    /// Any finite number.
    pub fn finite(key: &str, v: f64, unit: &str) -> Result<f64, FieldError> {
        if v.is_finite() {
            Ok(v)
        } else {
            Err(FieldError::new(
                key,
                format!("must be a finite number ({unit}), got {v}"),
            ))
        }
    }

    /// A list of exactly `N` finite numbers.
    pub fn array<const N: usize>(key: &str, v: &[f64], what: &str) -> Result<[f64; N], FieldError> {
        if v.len() == N && v.iter().all(|x| x.is_finite()) {
            let mut out = [0.0; N];
            out.copy_from_slice(v);
            Ok(out)
        } else {
            Err(FieldError::new(key, format!("must be {what}, got {v:?}")))
        }
    }
}

/// Errors loading a settings file (config, motor or camera calibration).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read {what}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the file is, e.g. `config` or `motor calibration`.
        what: &'static str,
        /// Why.
        source: std::io::Error,
    },
    /// TOML syntax, a wrong type, a missing or an unknown key.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// The parser's message, first line.
        message: String,
    },
    /// A value out of range, with its key path.
    #[error("{path}:{line}: {error}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// 1-based line of the key (0 when it could not be located).
        line: usize,
        /// Which key and what was expected.
        error: FieldError,
    },
}

/// Read the file `path` (`what` names it in the error, e.g. `config`).
pub fn read_text(path: &Path, what: &'static str) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_path_buf(),
        what,
        source,
    })
}

/// Deserialize TOML `text` (reported against `path`): syntax, wrong types, missing and
/// unknown keys are errors with the line.
pub fn parse_toml<T: DeserializeOwned>(text: &str, path: &Path) -> Result<T, ConfigError> {
    toml::from_str(text).map_err(|e| ConfigError::Parse {
        path: path.to_path_buf(),
        line: e.span().map(|s| line_of(text, s.start)).unwrap_or(0),
        message: first_line(e.message()),
    })
}

/// A validation error of `text`'s key, with the line the key is written on.
pub fn located(text: &str, path: &Path, error: FieldError) -> ConfigError {
    ConfigError::Invalid {
        path: path.to_path_buf(),
        line: locate(text, &error.key).unwrap_or(0),
        error,
    }
}

/// Parse TOML `text` into its serde form and validate it: the one way every settings
/// file (config, motor and camera calibration) becomes checked values.
pub fn parse_validated<T: DeserializeOwned, P>(
    text: &str,
    path: &Path,
    validate: impl FnOnce(T) -> Result<P, FieldError>,
) -> Result<P, ConfigError> {
    let raw: T = parse_toml(text, path)?;
    validate(raw).map_err(|e| located(text, path, e))
}

/// Read, parse and validate the settings file `path`.
pub fn load_toml<T: DeserializeOwned, P>(
    path: &Path,
    what: &'static str,
    validate: impl FnOnce(T) -> Result<P, FieldError>,
) -> Result<P, ConfigError> {
    let text = read_text(path, what)?;
    parse_validated(&text, path, validate)
}

/// The first line of a parser message, trimmed.
fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or("").trim().to_string()
}

/// 1-based line of byte `offset` in `text`.
pub fn line_of(text: &str, offset: usize) -> usize {
    let end = offset.min(text.len());
    text.as_bytes()[..end]
        .iter()
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

/// One step of a key path: a table key or an array index.
enum Step<'a> {
    Key(&'a str),
    Index(usize),
}

fn steps(path: &str) -> Vec<Step<'_>> {
    let mut out = Vec::new();
    for part in path.split('.') {
        let (name, rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if !name.is_empty() {
            out.push(Step::Key(name));
        }
        for idx in rest.split('[').filter(|s| !s.is_empty()) {
            if let Ok(i) = idx.trim_end_matches(']').parse() {
                out.push(Step::Index(i));
            }
        }
    }
    out
}

/// A position in a parsed TOML document while walking a key path.
#[derive(Clone, Copy)]
enum Node<'a> {
    Item(&'a toml_edit::Item),
    Table(&'a toml_edit::Table),
    Value(&'a toml_edit::Value),
}

impl<'a> Node<'a> {
    /// The child at `step` and the byte offset where it is written, if known.
    fn child(self, step: &Step<'_>) -> Option<(Node<'a>, Option<usize>)> {
        match (self, step) {
            (Node::Item(it), Step::Key(k)) => {
                let (key, child) = it.as_table_like()?.get_key_value(k)?;
                Some((Node::Item(child), key.span().map(|s| s.start)))
            }
            (Node::Table(t), Step::Key(k)) => {
                let (key, child) = t.get_key_value(k)?;
                Some((Node::Item(child), key.span().map(|s| s.start)))
            }
            (Node::Value(v), Step::Key(k)) => {
                let (key, child) = v.as_inline_table()?.get_key_value(k)?;
                Some((Node::Item(child), key.span().map(|s| s.start)))
            }
            (Node::Item(it), Step::Index(i)) => {
                if let Some(aot) = it.as_array_of_tables() {
                    let t = aot.get(*i)?;
                    // A [[table]] has no span of its own; its first key's line is close.
                    let at = t.span().map(|s| s.start).or_else(|| {
                        t.iter()
                            .next()
                            .and_then(|(k, _)| t.key(k))
                            .and_then(|k| k.span())
                            .map(|s| s.start)
                    });
                    Some((Node::Table(t), at))
                } else {
                    Node::Value(it.as_value()?).child(step)
                }
            }
            (Node::Value(v), Step::Index(i)) => {
                let e = v.as_array()?.get(*i)?;
                Some((Node::Value(e), e.span().map(|s| s.start)))
            }
            (Node::Table(_), Step::Index(_)) => None,
        }
    }
}

/// The line where the key path `path` (e.g. `world.obstacles[0].size`) is written in
/// the TOML `text`, or that of the deepest enclosing key that is; `None` if not even
/// the first key is present.
pub fn locate(text: &str, path: &str) -> Option<usize> {
    let doc = toml_edit::ImDocument::parse(text).ok()?;
    let mut node = Node::Item(doc.as_item());
    let mut best = None;
    for step in steps(path) {
        match node.child(&step) {
            Some((child, at)) => {
                if let Some(at) = at {
                    best = Some(line_of(text, at));
                }
                node = child;
            }
            None => break,
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    const SRC: &str = "[world]\nwidth = 2.5\nheight = 2.5\n\n[[world.obstacles]]\ncenter = [1.0, 1.0]\nsize = [0.4, -1]\n\n[[world.obstacles]]\ncenter = [2.0, 2.0]\nsize = [0.1, 0.1]\n";

    #[test]
    fn locates_nested_keys() {
        assert_eq!(locate(SRC, "world.width"), Some(2));
        assert_eq!(locate(SRC, "world.obstacles[0].size"), Some(7));
        assert_eq!(locate(SRC, "world.obstacles[1].center"), Some(10));
        assert_eq!(locate(SRC, "world.obstacles[1].center[1]"), Some(10));
        assert_eq!(locate(SRC, "world.nothing"), Some(1));
        assert_eq!(locate(SRC, "robot.radius"), None);
    }

    #[test]
    fn line_of_counts_newlines() {
        assert_eq!(line_of("a\nb\nc", 0), 1);
        assert_eq!(line_of("a\nb\nc", 2), 2);
        assert_eq!(line_of("a\nb\nc", 100), 3);
    }

    #[test]
    fn field_error_prefix() {
        let e = FieldError::new("size", "bad")
            .within("obstacles[0]")
            .within("world");
        assert_eq!(e.key, "world.obstacles[0].size");
        let e = FieldError::new("[2]", "bad").within("obstacles");
        assert_eq!(e.key, "obstacles[2]");
    }
}
