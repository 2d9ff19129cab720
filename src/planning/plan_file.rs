//! The plan CSV (`x,y,theta`, metres and radians, theta empty = keep heading):
//! writing, and reading with errors that name the file and line.

use nalgebra::Vector2;
use std::path::{Path, PathBuf};

/// One waypoint of a plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// x in `map`, m.
    pub x: f64,
    /// y in `map`, m.
    pub y: f64,
    /// Heading on arrival, rad; `None` keeps the current heading. The follower turns
    /// to it along the segment into the waypoint (mecanum: while translating), and a
    /// waypoint at the previous one's place with a new heading rotates in place.
    pub theta: Option<f64>,
}

impl Waypoint {
    /// The position.
    pub fn pos(&self) -> Vector2<f64> {
        Vector2::new(self.x, self.y)
    }
}

/// A plan as read from a file: the waypoints and the line each came from.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PlanFile {
    /// Waypoints in order.
    pub waypoints: Vec<Waypoint>,
    /// 1-based line number of each waypoint in the source file.
    pub lines: Vec<usize>,
}

/// Errors reading or checking a plan file.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The first line is not the expected header.
    #[error("{path}:1: expected the header `x,y,theta`, got `{found}`")]
    Header {
        /// The file.
        path: PathBuf,
        /// What the first line said.
        found: String,
    },
    /// A field is missing or not a number.
    #[error("{path}:{line}: column `{column}`: expected {expected}, got `{value}`")]
    Field {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// Column name.
        column: &'static str,
        /// The text found.
        value: String,
        /// What was expected.
        expected: &'static str,
    },
    /// A line has the wrong number of fields.
    #[error("{path}:{line}: expected 3 fields `x,y,theta` (theta may be empty), got {count}")]
    FieldCount {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// How many fields were found.
        count: usize,
    },
    /// No waypoints at all.
    #[error("{path}: the plan has no waypoints")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// A waypoint outside the room.
    #[error(
        "{path}:{line}: waypoint ({x}, {y}) is outside the room [0, {width}] x [0, {height}] m"
    )]
    OutsideRoom {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
        /// Room width, m.
        width: f64,
        /// Room height, m.
        height: f64,
    },
    /// A waypoint closer to a wall or obstacle than the safe distance.
    #[error("{path}:{line}: waypoint ({x}, {y}) has clearance {clearance:.3} m, below the safe distance {required:.3} m (robot radius + the smaller of margin and perimeter_margin)")]
    Unsafe {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
        /// Its clearance, m.
        clearance: f64,
        /// The safe distance, m.
        required: f64,
    },
}

/// Header line of every plan file.
pub const HEADER: &str = "x,y,theta";

impl PlanFile {
    /// Read and parse `path`.
    pub fn load(path: &Path) -> Result<PlanFile, PlanError> {
        let text = std::fs::read_to_string(path).map_err(|source| PlanError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parse CSV text; `path` names the source in errors.
    pub fn parse(text: &str, path: &Path) -> Result<PlanFile, PlanError> {
        let p = || path.to_path_buf();
        let mut lines = text.lines().enumerate();
        let header = lines.next().map(|(_, l)| l.trim()).unwrap_or("");
        let header_norm: String = header.chars().filter(|c| !c.is_whitespace()).collect();
        if header_norm.trim_start_matches('\u{feff}') != HEADER {
            return Err(PlanError::Header {
                path: p(),
                found: header.to_string(),
            });
        }
        let mut out = PlanFile::default();
        for (n, raw) in lines {
            let line = n + 1;
            let l = raw.trim();
            if l.is_empty() || l.starts_with('#') {
                continue;
            }
            let fields: Vec<&str> = l.split(',').map(str::trim).collect();
            if fields.len() != 3 {
                return Err(PlanError::FieldCount {
                    path: p(),
                    line,
                    count: fields.len(),
                });
            }
            let num = |column: &'static str, s: &str| -> Result<f64, PlanError> {
                match s.parse::<f64>() {
                    Ok(v) if v.is_finite() => Ok(v),
                    _ => Err(PlanError::Field {
                        path: p(),
                        line,
                        column,
                        value: s.to_string(),
                        expected: "a finite number",
                    }),
                }
            };
            let x = num("x", fields[0])?;
            let y = num("y", fields[1])?;
            let theta = if fields[2].is_empty() {
                None
            } else {
                Some(num("theta", fields[2])?)
            };
            out.waypoints.push(Waypoint { x, y, theta });
            out.lines.push(line);
        }
        if out.waypoints.is_empty() {
            return Err(PlanError::Empty { path: p() });
        }
        Ok(out)
    }

    /// Check every waypoint lies in the room and has at least `required` clearance
    /// according to `clearance(p)`.
    pub fn check(
        &self,
        path: &Path,
        width: f64,
        height: f64,
        required: f64,
        clearance: &dyn Fn(Vector2<f64>) -> f64,
    ) -> Result<(), PlanError> {
        for (w, &line) in self.waypoints.iter().zip(&self.lines) {
            if w.x < 0.0 || w.y < 0.0 || w.x > width || w.y > height {
                return Err(PlanError::OutsideRoom {
                    path: path.to_path_buf(),
                    line,
                    x: w.x,
                    y: w.y,
                    width,
                    height,
                });
            }
            let c = clearance(w.pos());
            // Half a millimetre of slack for values printed with 4 decimals.
            if c + PRINT_SLACK < required {
                return Err(PlanError::Unsafe {
                    path: path.to_path_buf(),
                    line,
                    x: w.x,
                    y: w.y,
                    clearance: c,
                    required,
                });
            }
        }
        Ok(())
    }
}

/// Waypoints are written with 4 decimals (0.1 mm); reading them back may move a point
/// by half of that, which must not turn a safe waypoint into an unsafe one.
pub const PRINT_SLACK: f64 = 5e-4;

/// Write waypoints as CSV to `path` atomically ([`crate::files::write_atomic`]).
pub fn write_plan(path: &Path, waypoints: &[Waypoint]) -> Result<(), PlanError> {
    let io = |source| PlanError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut text = String::with_capacity(32 * (waypoints.len() + 1));
    text.push_str(HEADER);
    text.push('\n');
    for w in waypoints {
        match w.theta {
            Some(t) => text.push_str(&format!("{:.4},{:.4},{:.4}\n", w.x, w.y, t)),
            None => text.push_str(&format!("{:.4},{:.4},\n", w.x, w.y)),
        }
    }
    crate::files::write_atomic(path, text.as_bytes()).map_err(|e| {
        io(std::io::Error::new(
            e.source.kind(),
            format!("{}: {}", e.step, e.source),
        ))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.csv");
        let w = vec![
            Waypoint {
                x: 0.1234,
                y: 1.0,
                theta: Some(-2.5),
            },
            Waypoint {
                x: 2.0,
                y: 0.5,
                theta: None,
            },
        ];
        write_plan(&path, &w).unwrap();
        let back = PlanFile::load(&path).unwrap();
        assert_eq!(back.waypoints, w);
        assert_eq!(back.lines, vec![2, 3]);
    }

    #[test]
    fn errors_name_the_line() {
        let p = Path::new("plan.csv");
        let e = PlanFile::parse("x,y,theta\n0.5,0.5,0\n0.5,nan,0\n", p).unwrap_err();
        assert_eq!(
            e.to_string(),
            "plan.csv:3: column `y`: expected a finite number, got `nan`"
        );
        let e = PlanFile::parse("a,b\n", p).unwrap_err();
        assert!(
            e.to_string().contains("plan.csv:1: expected the header"),
            "{e}"
        );
        let e = PlanFile::parse("x,y,theta\n1,2\n", p).unwrap_err();
        assert!(
            e.to_string().contains("plan.csv:2: expected 3 fields"),
            "{e}"
        );
        let e = PlanFile::parse("x,y,theta\n", p).unwrap_err();
        assert!(e.to_string().contains("no waypoints"), "{e}");
    }
}
