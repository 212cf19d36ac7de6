//! Replay of recorded master readings.
//!
//! Two formats, chosen by the first non-blank character of the file:
//!
//! * CSV with this exact header, one row per arm reading:
//!   `t_s,arm,q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad,grip_rad,clutch`
//!   (`arm` is `left`/`right` or `0`/`1`; `clutch` is `0`/`1` or `true`/`false`), or the same
//!   header with an eleventh column `camera_pedal` (`0`/`1` or `true`/`false`);
//! * JSON Lines: `{"t_s": 0.001, "arm": "right", "q_rad": [6 numbers], "grip_rad": 0.2, "clutch": false}`,
//!   optionally with `"camera_pedal": true` (absent: not pressed).
//!
//! Times are seconds from the start of the replay and must not decrease per arm. The whole file
//! is checked when it is loaded and refused with the line number and reason if anything is
//! malformed, so a bad file never starts. Values outside the master's limits are rejected at run
//! time by [`crate::Acquisition`] (the arm holds). Playback holds each row until the next; before
//! an arm's first row and after the end of the file the arm is stale (held).

use crate::Reading;
use serde::Deserialize;

/// One recorded reading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// Time, s.
    pub t_s: f64,
    /// Arm index.
    pub arm: usize,
    /// The reading.
    pub reading: Reading,
}

/// A replay file that failed to load. Reaction: the master acquisition refuses to start.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReplayError {
    /// Cannot read the file.
    #[error("cannot read it: {0}")]
    Io(String),
    /// The file has no rows.
    #[error("replay file has no readings")]
    Empty,
    /// CSV header is not the documented one.
    #[error("line 1: CSV header must be `{expected}`, optionally with `,camera_pedal` at the end")]
    Header {
        /// The expected header.
        expected: &'static str,
    },
    /// A line does not parse.
    #[error("line {line}: {reason}")]
    Line {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// Time goes backwards.
    #[error("line {line}: time {t_s} s is before the previous reading of that arm ({prev_s} s)")]
    OutOfOrder {
        /// 1-based line number.
        line: usize,
        /// The time.
        t_s: f64,
        /// The previous time.
        prev_s: f64,
    },
}

/// The CSV header.
pub const CSV_HEADER: &str = "t_s,arm,q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad,grip_rad,clutch";

/// The CSV header with the console's camera pedal as an eleventh column.
pub const CSV_HEADER_PEDAL: &str =
    "t_s,arm,q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad,grip_rad,clutch,camera_pedal";

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonRow {
    t_s: f64,
    arm: serde_json::Value,
    q_rad: [f64; 6],
    grip_rad: f64,
    clutch: bool,
    #[serde(default)]
    camera_pedal: bool,
}

fn parse_arm(v: &str) -> Option<usize> {
    match v.trim() {
        "left" | "0" => Some(0),
        "right" | "1" => Some(1),
        _ => None,
    }
}

fn line_err(line: usize, reason: impl Into<String>) -> ReplayError {
    ReplayError::Line {
        line,
        reason: reason.into(),
    }
}

/// A loaded, validated replay.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    rows: [Vec<Row>; 2],
    cursor: [usize; 2],
}

impl Replay {
    /// Parses and validates a whole file's text.
    pub fn parse(text: &str) -> Result<Self, ReplayError> {
        let mut rows: [Vec<Row>; 2] = [Vec::new(), Vec::new()];
        let json = text.trim_start().starts_with('{');
        let mut saw_header = json;
        let mut fields = 10;
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            let l = raw.trim();
            if l.is_empty() {
                continue;
            }
            if !saw_header {
                fields = match l {
                    CSV_HEADER => 10,
                    CSV_HEADER_PEDAL => 11,
                    _ => {
                        return Err(ReplayError::Header {
                            expected: CSV_HEADER,
                        });
                    }
                };
                saw_header = true;
                continue;
            }
            let row = if json {
                let r: JsonRow =
                    serde_json::from_str(l).map_err(|e| line_err(line, e.to_string()))?;
                let arm = match &r.arm {
                    serde_json::Value::String(s) => parse_arm(s),
                    serde_json::Value::Number(n) => {
                        n.as_u64().and_then(|v| parse_arm(&v.to_string()))
                    }
                    _ => None,
                }
                .ok_or_else(|| line_err(line, "arm must be left, right, 0 or 1"))?;
                Row {
                    t_s: r.t_s,
                    arm,
                    reading: Reading {
                        q_rad: r.q_rad,
                        grip_rad: r.grip_rad,
                        clutch: r.clutch,
                        camera_pedal: r.camera_pedal,
                    },
                }
            } else {
                let f: Vec<&str> = l.split(',').map(str::trim).collect();
                if f.len() != fields {
                    return Err(line_err(
                        line,
                        format!("{} fields, expected {fields}", f.len()),
                    ));
                }
                let num = |k: usize| -> Result<f64, ReplayError> {
                    f[k].parse::<f64>().map_err(|_| {
                        line_err(
                            line,
                            format!("field {} ({:?}) is not a number", k + 1, f[k]),
                        )
                    })
                };
                let arm = parse_arm(f[1])
                    .ok_or_else(|| line_err(line, "arm must be left, right, 0 or 1"))?;
                let mut q = [0.0; 6];
                for (j, qj) in q.iter_mut().enumerate() {
                    *qj = num(2 + j)?;
                }
                let flag = |k: usize, name: &str| match f[k] {
                    "1" | "true" => Ok(true),
                    "0" | "false" => Ok(false),
                    other => Err(line_err(
                        line,
                        format!("{name} {other:?} must be 0, 1, true or false"),
                    )),
                };
                let clutch = flag(9, "clutch")?;
                let camera_pedal = fields == 11 && flag(10, "camera_pedal")?;
                Row {
                    t_s: num(0)?,
                    arm,
                    reading: Reading {
                        q_rad: q,
                        grip_rad: num(8)?,
                        clutch,
                        camera_pedal,
                    },
                }
            };
            if !(row.t_s.is_finite() && row.t_s >= 0.0) {
                return Err(line_err(line, "t_s must be a finite time >= 0"));
            }
            if row.reading.q_rad.iter().any(|v| !v.is_finite()) || !row.reading.grip_rad.is_finite()
            {
                return Err(line_err(
                    line,
                    "joint or grip value is not finite (NaN or infinity)",
                ));
            }
            if let Some(prev) = rows[row.arm].last()
                && row.t_s < prev.t_s
            {
                return Err(ReplayError::OutOfOrder {
                    line,
                    t_s: row.t_s,
                    prev_s: prev.t_s,
                });
            }
            rows[row.arm].push(row);
        }
        if rows[0].is_empty() && rows[1].is_empty() {
            return Err(ReplayError::Empty);
        }
        Ok(Self {
            rows,
            cursor: [0, 0],
        })
    }

    /// Reads and parses a file.
    pub fn load(path: &std::path::Path) -> Result<Self, ReplayError> {
        let text = std::fs::read_to_string(path).map_err(|e| ReplayError::Io(e.to_string()))?;
        Self::parse(&text)
    }

    /// The reading of `arm` at `t_s` (non-decreasing between calls), or `None` when stale
    /// (before the arm's first row or after the last row of the whole file).
    pub fn reading(&mut self, arm: usize, t_s: f64) -> Option<Reading> {
        let arm = arm.min(1);
        let rows = &self.rows[arm];
        if t_s > self.end_s() {
            return None;
        }
        let c = &mut self.cursor[arm];
        while *c + 1 < rows.len() && rows[*c + 1].t_s <= t_s {
            *c += 1;
        }
        rows.get(*c).filter(|r| r.t_s <= t_s).map(|r| r.reading)
    }

    /// Time of the last row, s.
    pub fn end_s(&self) -> f64 {
        self.rows
            .iter()
            .filter_map(|r| r.last().map(|x| x.t_s))
            .fold(0.0, f64::max)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_and_json_lines_give_the_same_readings() {
        let csv = format!(
            "{CSV_HEADER}\n0.0,right,0,0,0,0,0,0,0.1,1\n0.5,right,0.1,0,0,0,0,0,0.2,0\n0.2,left,0,0.1,0,0,0,0,0.3,false\n"
        );
        let jsonl = r#"{"t_s": 0.0, "arm": "right", "q_rad": [0,0,0,0,0,0], "grip_rad": 0.1, "clutch": true}
{"t_s": 0.5, "arm": 1, "q_rad": [0.1,0,0,0,0,0], "grip_rad": 0.2, "clutch": false}
{"t_s": 0.2, "arm": "left", "q_rad": [0,0.1,0,0,0,0], "grip_rad": 0.3, "clutch": false}"#;
        let mut a = Replay::parse(&csv).unwrap();
        let mut b = Replay::parse(jsonl).unwrap();
        for t in [0.0, 0.1, 0.3, 0.5] {
            for arm in 0..2 {
                assert_eq!(a.reading(arm, t), b.reading(arm, t), "t {t} arm {arm}");
            }
        }
    }

    #[test]
    fn the_camera_pedal_column_is_read_in_both_formats() {
        let csv = format!(
            "{CSV_HEADER_PEDAL}\n0.0,left,0,0,0,0,0,0,0.1,0,1\n0.5,left,0,0,0,0,0,0,0.1,0,0\n"
        );
        let jsonl = r#"{"t_s": 0.0, "arm": "left", "q_rad": [0,0,0,0,0,0], "grip_rad": 0.1, "clutch": false, "camera_pedal": true}
{"t_s": 0.5, "arm": "left", "q_rad": [0,0,0,0,0,0], "grip_rad": 0.1, "clutch": false}"#;
        for text in [csv.as_str(), jsonl] {
            let mut r = Replay::parse(text).unwrap();
            assert!(r.reading(0, 0.2).unwrap().camera_pedal);
            assert!(!r.reading(0, 0.5).unwrap().camera_pedal);
        }
        // Ten columns under the eleven-column header, a bad pedal value: refused with the line.
        let short = format!("{CSV_HEADER_PEDAL}\n0.0,left,0,0,0,0,0,0,0.1,0\n");
        assert!(matches!(
            Replay::parse(&short),
            Err(ReplayError::Line { line: 2, .. })
        ));
        let bad = format!("{CSV_HEADER_PEDAL}\n0.0,left,0,0,0,0,0,0,0.1,0,2\n");
        let e = Replay::parse(&bad).unwrap_err().to_string();
        assert!(e.contains("camera_pedal"), "{e}");
    }

    #[test]
    fn playback_holds_rows_and_ends_stale() {
        let csv =
            format!("{CSV_HEADER}\n0.0,right,0,0,0,0,0,0,0.1,1\n0.5,right,0.1,0,0,0,0,0,0.2,0\n");
        let mut r = Replay::parse(&csv).unwrap();
        assert_eq!(r.reading(0, 0.1), None, "left never recorded");
        assert!(r.reading(1, 0.2).unwrap().clutch);
        assert!(!r.reading(1, 0.5).unwrap().clutch);
        assert_eq!(r.reading(1, 0.6), None, "after the end the master is stale");
    }

    #[test]
    fn malformed_files_are_refused_with_the_line() {
        let bad = [
            ("t,arm\n", "header"),
            (
                &format!("{CSV_HEADER}\n0.0,right,0,0,0,0,0\n") as &str,
                "line 2",
            ),
            (
                &format!("{CSV_HEADER}\n0.0,middle,0,0,0,0,0,0,0,0\n"),
                "line 2",
            ),
            (
                &format!("{CSV_HEADER}\n0.0,right,NaN,0,0,0,0,0,0,0\n"),
                "not finite",
            ),
            (
                &format!("{CSV_HEADER}\n0.0,right,x,0,0,0,0,0,0,0\n"),
                "not a number",
            ),
            (
                &format!("{CSV_HEADER}\n1.0,right,0,0,0,0,0,0,0,0\n0.5,right,0,0,0,0,0,0,0,0\n"),
                "before the previous",
            ),
            (
                &format!("{CSV_HEADER}\n0.0,right,0,0,0,0,0,0,0,maybe\n"),
                "clutch",
            ),
            (
                r#"{"t_s": 0.0, "arm": "right", "q_rad": [0,0,0], "grip_rad": 0.1, "clutch": true}"#,
                "line 1",
            ),
            (
                r#"{"t_s": 0.0, "arm": "right", "q_rad": [0,0,0,0,0,0], "grip_rad": 0.1, "clutch": true, "extra": 1}"#,
                "extra",
            ),
            ("", "no readings"),
        ];
        for (text, want) in bad {
            let e = Replay::parse(text).unwrap_err().to_string();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }
}
