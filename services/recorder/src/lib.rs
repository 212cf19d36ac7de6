//! The MicroHand flight recorder: every topic of a running pipeline into one MCAP file that
//! Foxglove and the `mcap` tools read, a reader that recovers a file whose writer was killed, and
//! a CSV export.
//!
//! * [`messages`]: channels (per topic, per arm, per CAN bus and direction), JSON Schemas derived
//!   from the sample types, JSON encoding and decoding;
//! * [`capture`]: the producer side: a bounded queue that never blocks, with per-topic counts of
//!   samples dropped (queue full) and lost (sequence gaps);
//! * [`writer`]: the writer thread: zstd-compressed chunks of about `chunk_duration_ms` of data
//!   each, summary and index at the end;
//! * [`reader`]: streams a recording, including a torn one (every complete chunk is read, the
//!   torn tail is reported);
//! * [`export`]: one CSV per channel;
//! * [`synthetic`]: a full pipeline's worth of synthetic samples, for tests and measurements.
//!
//! The recorder is never in the control path: it subscribes without a wake-up listener (the
//! publishers pay nothing for it), runs at normal priority, and none of its errors can stop or
//! slow the pipeline; a recorder fault ends or degrades the recording, and says so.
//!
//! ```
//! use microhand_recorder::{capture::Source, messages::{Kind, Sample}, reader, writer};
//! use microhand_types::sample::SafetySample;
//! let dir = std::env::temp_dir().join(format!("mh-rec-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("doc.mcap");
//! let sources = vec![Source::new(Kind::Safety, "/safety")];
//! let opts = writer::WriterOptions { clock_offset_ns: 1_700_000_000_000_000_000, ..Default::default() };
//! let (mut producer, handle) = writer::start(&path, sources, &opts, &[]).unwrap();
//! for k in 0..10u64 {
//!     let s = SafetySample { seq: k, t_ns: 1_000_000 * k, ..Default::default() };
//!     producer.push(0, 1_000_000 * k + 500, Sample::Safety(s)).unwrap();
//! }
//! let report = handle.finish(producer).unwrap();
//! assert_eq!(report.messages, 10);
//! let rec = reader::read_all(&path).unwrap();
//! assert_eq!(rec.messages.len(), 10);
//! assert!(rec.end.finished());
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

pub mod capture;
pub mod export;
pub mod messages;
pub mod reader;
pub mod synthetic;
pub mod writer;

use std::path::PathBuf;

/// Errors of the recorder. None of them reaches the control pipeline: the recorder only reads
/// its topics, so each reaction concerns the recording alone.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// A file could not be created, read or written (disk full, permission). Reaction: the
    /// recording stops; a file being written keeps every chunk completed before the error.
    #[error("{path}: {detail}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        detail: String,
    },
    /// The `mcap` library refused a write. Reaction: as [`RecorderError::Io`].
    #[error("MCAP write: {0}")]
    Mcap(String),
    /// The file does not start with the MCAP magic. Reaction: the file is refused, nothing read.
    #[error("{path} is not an MCAP file (no MCAP magic at its start)")]
    NotMcap {
        /// The file.
        path: PathBuf,
    },
    /// A complete record that does not parse (bad CRC, bad compression, bad field). A torn
    /// tail is not this: see [`reader::End`]. Reaction: reading stops with this error; what was
    /// read before stays valid.
    #[error("corrupt record at byte {offset}: {detail}")]
    Corrupt {
        /// Offset of the record in the file.
        offset: u64,
        /// What the parser said.
        detail: String,
    },
    /// A message refers to a channel (or a channel to a schema) never defined before it.
    /// Reaction: as [`RecorderError::Corrupt`].
    #[error("record at byte {offset} refers to unknown {what} id {id}")]
    UnknownId {
        /// Offset of the record.
        offset: u64,
        /// "channel" or "schema".
        what: &'static str,
        /// The id.
        id: u16,
    },
    /// A sample could not be serialised. Reaction: the message is skipped and counted in the
    /// writer's report (`encode_errors`).
    #[error("JSON encoding: {0}")]
    Encode(String),
    /// A message's JSON does not decode into the requested type. Reaction: the caller gets the
    /// error for that message; nothing is guessed.
    #[error("JSON decoding: {0}")]
    Decode(String),
    /// A channel part that the sample does not have (an arm of a one-channel sample).
    /// Reaction: the call is refused.
    #[error("no channel part {part} for this sample")]
    NoSuchPart {
        /// The part asked for.
        part: usize,
    },
    /// The two arms' messages given to a join belong to different cycles. Reaction: no sample
    /// is made from them.
    #[error("left and right messages differ (seq {left_seq} / {right_seq}): not one sample")]
    ArmMismatch {
        /// Left message's header seq.
        left_seq: u64,
        /// Right message's header seq.
        right_seq: u64,
    },
    /// A sample pushed for a source of another kind, or a source index out of range: a wiring
    /// bug of the caller. Reaction: the sample is refused, not recorded on a wrong channel.
    #[error("sample does not belong to source {source_index} ({topic})")]
    WrongSource {
        /// The source index given.
        source_index: usize,
        /// The source's topic, empty when out of range.
        topic: String,
    },
    /// Two sources with the same topic. Reaction: the recording does not start.
    #[error("topic {0} is given twice")]
    DuplicateTopic(String),
    /// The writer thread has ended (after an error, reported by `finish`) while samples are
    /// still pushed. Reaction: the caller stops capturing and calls `finish` for the cause.
    #[error("the writer thread has stopped")]
    WriterStopped,
    /// CSV output failed. Reaction: the export stops; files written so far stay.
    #[error("CSV {path}: {detail}")]
    Csv {
        /// The CSV file.
        path: PathBuf,
        /// What failed.
        detail: String,
    },
    /// Two channels whose topics map to the same CSV file name. Reaction: the export is refused
    /// before any file is written.
    #[error("topics {a} and {b} both map to CSV file {file}")]
    NameClash {
        /// One topic.
        a: String,
        /// The other.
        b: String,
        /// The file name.
        file: String,
    },
}

impl RecorderError {
    pub(crate) fn io(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            detail: e.to_string(),
        }
    }
}

#[cfg(test)]
mod tests;
