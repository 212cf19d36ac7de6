//! CSV export for spreadsheet and numpy users: one file per channel (`/master/left` ->
//! `master_left.csv`), a header row of flattened field names in the message's own field order
//! (`log_time_ns`, `publish_time_ns`, `sequence`, then `header.seq`, `header.t_stage_ns.0`, ...,
//! `arm.q_rad.0`, ...) and one row per message.
//!
//! Arrays are flattened with their index; a field a message lacks (a CAN batch with fewer
//! frames than the longest of its channel) is an empty cell; a `null` (a non-finite number,
//! see [`crate::messages`]) is `nan`, which numpy and pandas read as NaN. Torn recordings are
//! exported up to their last complete chunk, like [`crate::reader`] reads them.
//!
//! Two passes over the file (the first finds each channel's columns), one chunk in memory.
//!
//! ```no_run
//! let report = microhand_recorder::export::export("run.mcap".as_ref(), "csv".as_ref()).unwrap();
//! for f in &report.files {
//!     println!("{} -> {} ({} rows)", f.topic, f.path.display(), f.rows);
//! }
//! ```

use crate::RecorderError;
use crate::reader::{End, Reader};
use serde::de::{DeserializeSeed, MapAccess, SeqAccess, Visitor};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// One written CSV file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CsvFile {
    /// The channel's topic.
    pub topic: String,
    /// The file.
    pub path: PathBuf,
    /// Data rows written.
    pub rows: u64,
    /// Columns, the header row.
    pub columns: Vec<String>,
}

/// What an export wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ExportReport {
    /// One entry per channel, in channel id order.
    pub files: Vec<CsvFile>,
    /// How the recording ended (a torn one is exported up to its last complete chunk).
    pub end: End,
}

/// The leading columns of every file.
pub const TIME_COLUMNS: [&str; 3] = ["log_time_ns", "publish_time_ns", "sequence"];

/// The CSV file name of a topic: without the leading `/`, `/` -> `_`, other characters than
/// letters, digits, `-`, `_`, `.` -> `_`.
pub fn file_name(topic: &str) -> String {
    let mut s: String = topic
        .trim_start_matches('/')
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' || c == '.' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() {
        s.push('_');
    }
    s.push_str(".csv");
    s
}

/// A scalar of a flattened message.
#[derive(Debug, Clone, PartialEq)]
enum Cell {
    Null,
    Bool(bool),
    U(u64),
    I(i64),
    F(f64),
    S(String),
}

impl Cell {
    fn text(&self) -> String {
        match self {
            Cell::Null => "nan".into(),
            Cell::Bool(b) => b.to_string(),
            Cell::U(v) => v.to_string(),
            Cell::I(v) => v.to_string(),
            // Debug: shortest round-trip digits, exponent form for very large or small values.
            Cell::F(v) => format!("{v:?}"),
            Cell::S(s) => s.clone(),
        }
    }
}

/// Flattens one JSON document into (dotted path, scalar) pairs in document order.
struct Flat<'a> {
    path: &'a mut String,
    out: &'a mut Vec<(String, Cell)>,
}

impl Flat<'_> {
    fn push(self, c: Cell) {
        self.out.push((self.path.clone(), c));
    }
    fn child(&mut self, key: &str) -> (Flat<'_>, usize) {
        let len = self.path.len();
        if !self.path.is_empty() {
            self.path.push('.');
        }
        self.path.push_str(key);
        (
            Flat {
                path: self.path,
                out: self.out,
            },
            len,
        )
    }
}

impl<'de> DeserializeSeed<'de> for Flat<'_> {
    type Value = ();
    fn deserialize<D: serde::Deserializer<'de>>(self, d: D) -> Result<(), D::Error> {
        d.deserialize_any(self)
    }
}

impl<'de> Visitor<'de> for Flat<'_> {
    type Value = ();
    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("a JSON value")
    }
    fn visit_bool<E>(self, v: bool) -> Result<(), E> {
        self.push(Cell::Bool(v));
        Ok(())
    }
    fn visit_u64<E>(self, v: u64) -> Result<(), E> {
        self.push(Cell::U(v));
        Ok(())
    }
    fn visit_i64<E>(self, v: i64) -> Result<(), E> {
        self.push(Cell::I(v));
        Ok(())
    }
    fn visit_f64<E>(self, v: f64) -> Result<(), E> {
        self.push(Cell::F(v));
        Ok(())
    }
    fn visit_str<E>(self, v: &str) -> Result<(), E> {
        self.push(Cell::S(v.to_string()));
        Ok(())
    }
    fn visit_unit<E>(self) -> Result<(), E> {
        self.push(Cell::Null);
        Ok(())
    }
    fn visit_none<E>(self) -> Result<(), E> {
        self.push(Cell::Null);
        Ok(())
    }
    fn visit_seq<A: SeqAccess<'de>>(mut self, mut seq: A) -> Result<(), A::Error> {
        let mut i = 0usize;
        loop {
            let (child, len) = self.child(&i.to_string());
            let more = seq.next_element_seed(child)?.is_some();
            self.path.truncate(len);
            if !more {
                return Ok(());
            }
            i += 1;
        }
    }
    fn visit_map<A: MapAccess<'de>>(mut self, mut map: A) -> Result<(), A::Error> {
        while let Some(key) = map.next_key::<String>()? {
            let (child, len) = self.child(&key);
            map.next_value_seed(child)?;
            self.path.truncate(len);
        }
        Ok(())
    }
}

fn flatten(data: &[u8], out: &mut Vec<(String, Cell)>) -> Result<(), RecorderError> {
    out.clear();
    let mut path = String::new();
    let mut de = serde_json::Deserializer::from_slice(data);
    Flat {
        path: &mut path,
        out,
    }
    .deserialize(&mut de)
    .and_then(|()| de.end())
    .map_err(|e| RecorderError::Decode(e.to_string()))
}

#[derive(Default)]
struct Columns {
    names: Vec<String>,
    index: HashMap<String, usize>,
}

impl Columns {
    fn add(&mut self, name: &str) {
        if !self.index.contains_key(name) {
            self.index.insert(name.to_string(), self.names.len());
            self.names.push(name.to_string());
        }
    }
}

/// Exports `file` into `dir` (created when missing; CSV files of the same names are replaced).
pub fn export(file: &Path, dir: &Path) -> Result<ExportReport, RecorderError> {
    // Pass 1: channels and their columns.
    let mut r = Reader::open(file)?;
    let mut columns: BTreeMap<u16, Columns> = BTreeMap::new();
    let mut flat = Vec::new();
    while let Some(m) = r.next_message()? {
        flatten(&m.data, &mut flat)?;
        let cols = columns.entry(m.channel).or_default();
        for (name, _) in &flat {
            cols.add(name);
        }
    }
    let end = r.end().unwrap_or(End::Finished);
    let channels = r.channels().clone();

    let mut names: BTreeMap<String, String> = BTreeMap::new();
    for c in channels.values() {
        let f = file_name(&c.topic);
        if let Some(other) = names.insert(f.clone(), c.topic.clone()) {
            return Err(RecorderError::NameClash {
                a: other,
                b: c.topic.clone(),
                file: f,
            });
        }
    }
    std::fs::create_dir_all(dir).map_err(|e| RecorderError::io(dir, e))?;

    struct Out {
        path: PathBuf,
        w: csv::Writer<std::fs::File>,
        rows: u64,
        columns: Columns,
    }
    let csv_err = |path: &Path, e: csv::Error| RecorderError::Csv {
        path: path.to_path_buf(),
        detail: e.to_string(),
    };
    let mut outs: BTreeMap<u16, Out> = BTreeMap::new();
    for c in channels.values() {
        let path = dir.join(file_name(&c.topic));
        let mut w = csv::Writer::from_path(&path).map_err(|e| csv_err(&path, e))?;
        let cols = columns.remove(&c.id).unwrap_or_default();
        let header = TIME_COLUMNS
            .iter()
            .copied()
            .chain(cols.names.iter().map(String::as_str));
        w.write_record(header).map_err(|e| csv_err(&path, e))?;
        outs.insert(
            c.id,
            Out {
                path,
                w,
                rows: 0,
                columns: cols,
            },
        );
    }

    // Pass 2: the rows.
    let mut r = Reader::open(file)?;
    let mut row: Vec<String> = Vec::new();
    while let Some(m) = r.next_message()? {
        let Some(out) = outs.get_mut(&m.channel) else {
            continue;
        };
        flatten(&m.data, &mut flat)?;
        row.clear();
        row.resize(TIME_COLUMNS.len() + out.columns.names.len(), String::new());
        row[0] = m.log_time.to_string();
        row[1] = m.publish_time.to_string();
        row[2] = m.sequence.to_string();
        for (name, cell) in &flat {
            if let Some(i) = out.columns.index.get(name) {
                row[TIME_COLUMNS.len() + i] = cell.text();
            }
        }
        out.w
            .write_record(&row)
            .map_err(|e| csv_err(&out.path, e))?;
        out.rows += 1;
    }
    let mut files = Vec::with_capacity(outs.len());
    for (id, mut out) in outs {
        out.w.flush().map_err(|e| RecorderError::io(&out.path, e))?;
        files.push(CsvFile {
            topic: channels
                .get(&id)
                .map(|c| c.topic.clone())
                .unwrap_or_default(),
            path: out.path,
            rows: out.rows,
            columns: TIME_COLUMNS
                .iter()
                .map(|s| s.to_string())
                .chain(out.columns.names)
                .collect(),
        });
    }
    Ok(ExportReport { files, end })
}
