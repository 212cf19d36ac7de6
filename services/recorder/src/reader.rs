//! Reads a recording from start to end, including one whose writer was killed.
//!
//! What the `mcap` crate's readers do on a truncated file: `MessageStream` and
//! `LinearReader` yield the records before the cut and then an error (`UnexpectedEof`, or a
//! record length beyond the file), which does not say where the valid part ends nor tell a torn
//! tail from a damaged record; the indexed readers need the summary at the end, which a killed
//! writer never wrote. The Go CLI's `mcap recover` is the tool for that. This reader walks the
//! top-level records itself (an opcode byte and a little-endian u64 length before each) and
//! hands every complete record to `mcap::parse_record` and each chunk to
//! `mcap::read::ChunkReader` (decompression, CRC): so every complete chunk's messages are
//! returned, and a record cut by the end of the file ends the reading with [`End::Truncated`],
//! not an error. A complete record that does not parse is [`RecorderError::Corrupt`].
//!
//! Memory: one chunk at a time (the file is streamed, never loaded whole).
//!
//! ```no_run
//! let mut r = microhand_recorder::reader::Reader::open("run.mcap".as_ref()).unwrap();
//! while let Some(m) = r.next_message().unwrap() {
//!     let topic = &r.channel(m.channel).unwrap().topic;
//!     println!("{topic} {} {}", m.log_time, String::from_utf8_lossy(&m.data));
//! }
//! println!("{:?}", r.end());
//! ```

use crate::RecorderError;
use crate::writer::{CONFIG_KEY, METADATA_NAME, OFFSET_KEY};
use mcap::records::{Record, op};
use std::collections::{BTreeMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A schema record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schema {
    /// Id.
    pub id: u16,
    /// Name, e.g. `microhand::MasterArmMessage::v1`.
    pub name: String,
    /// Encoding (`jsonschema`).
    pub encoding: String,
    /// The schema text.
    pub data: Vec<u8>,
}

/// A channel record.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Channel {
    /// Id.
    pub id: u16,
    /// Topic, e.g. `/master/left`.
    pub topic: String,
    /// Message encoding (`json`).
    pub message_encoding: String,
    /// Its schema, `None` for a schemaless channel.
    pub schema: Option<Arc<Schema>>,
}

/// A message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Message {
    /// Channel id.
    pub channel: u16,
    /// The writer's sequence (the sample's seq, low 32 bits).
    pub sequence: u32,
    /// Log time, Unix-epoch ns (the sample's publish stamp).
    pub log_time: u64,
    /// Publish time, Unix-epoch ns (when the recorder received it).
    pub publish_time: u64,
    /// The message (JSON).
    pub data: Vec<u8>,
}

/// One complete chunk that was read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkInfo {
    /// Offset of the chunk record in the file.
    pub offset: u64,
    /// Size of the chunk record (opcode and length included), bytes.
    pub bytes: u64,
    /// Messages in it.
    pub messages: u64,
    /// Smallest and largest publish (receive) time of its messages, Unix-epoch ns.
    pub publish_time: (u64, u64),
    /// Smallest and largest log time of its messages, Unix-epoch ns.
    pub log_time: (u64, u64),
}

/// How the file ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum End {
    /// Footer and closing magic: a finished recording.
    Finished,
    /// The file ends before its footer: a writer that was killed (or a file still being
    /// written). Everything before `offset` was read.
    Truncated {
        /// Offset of the first byte not read (the start of the torn record, or the file's end
        /// when it ends on a record boundary).
        offset: u64,
        /// Bytes from `offset` to the end of the file (0 when it ends on a record boundary).
        torn_bytes: u64,
        /// Whether the data-end record was reached (then only summary records are missing).
        data_end: bool,
    },
}

impl End {
    /// Whether the recording was finished.
    pub fn finished(&self) -> bool {
        matches!(self, End::Finished)
    }
}

/// A streaming reader of a recording.
pub struct Reader<R: Read> {
    r: R,
    path: PathBuf,
    offset: u64,
    schemas: BTreeMap<u16, Arc<Schema>>,
    channels: BTreeMap<u16, Channel>,
    metadata: Vec<(String, BTreeMap<String, String>)>,
    chunks: Vec<ChunkInfo>,
    pending: VecDeque<Message>,
    body: Vec<u8>,
    data_end: bool,
    end: Option<End>,
}

impl Reader<BufReader<File>> {
    /// Opens a file.
    pub fn open(path: &Path) -> Result<Self, RecorderError> {
        let f = File::open(path).map_err(|e| RecorderError::io(path, e))?;
        Self::new(BufReader::with_capacity(1 << 20, f), path)
    }
}

/// Reads until `buf` is full or the end of the input; returns the bytes read.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

impl<R: Read> Reader<R> {
    /// Reads from `r`; `path` names it in errors. Checks the magic (an empty or shorter file is
    /// a truncated recording with nothing in it; other bytes are [`RecorderError::NotMcap`]).
    pub fn new(mut r: R, path: &Path) -> Result<Self, RecorderError> {
        let mut magic = [0u8; 8];
        let n = read_full(&mut r, &mut magic).map_err(|e| RecorderError::io(path, e))?;
        if magic[..n] != mcap::MAGIC[..n] {
            return Err(RecorderError::NotMcap {
                path: path.to_path_buf(),
            });
        }
        let end = (n < magic.len()).then_some(End::Truncated {
            offset: 0,
            torn_bytes: n as u64,
            data_end: false,
        });
        Ok(Self {
            r,
            path: path.to_path_buf(),
            offset: n as u64,
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            metadata: Vec::new(),
            chunks: Vec::new(),
            pending: VecDeque::new(),
            body: Vec::new(),
            data_end: false,
            end,
        })
    }

    /// The next message in file order, `None` at the end (then see [`Reader::end`]).
    pub fn next_message(&mut self) -> Result<Option<Message>, RecorderError> {
        loop {
            if let Some(m) = self.pending.pop_front() {
                return Ok(Some(m));
            }
            if self.end.is_some() {
                return Ok(None);
            }
            self.step()?;
        }
    }

    /// A channel seen so far.
    pub fn channel(&self, id: u16) -> Option<&Channel> {
        self.channels.get(&id)
    }

    /// The channels seen so far, by id.
    pub fn channels(&self) -> &BTreeMap<u16, Channel> {
        &self.channels
    }

    /// The complete chunks read so far.
    pub fn chunks(&self) -> &[ChunkInfo] {
        &self.chunks
    }

    /// The metadata records read so far: (name, pairs).
    pub fn metadata(&self) -> &[(String, BTreeMap<String, String>)] {
        &self.metadata
    }

    /// The recording's clock offset (Unix-epoch ns = `CLOCK_MONOTONIC` ns + offset), from its
    /// metadata record, once read.
    pub fn clock_offset_ns(&self) -> Option<i64> {
        self.metadata
            .iter()
            .find(|(n, _)| n == METADATA_NAME)
            .and_then(|(_, m)| m.get(OFFSET_KEY))
            .and_then(|v| v.parse().ok())
    }

    /// The effective configuration of the recorded pipeline (TOML text), from the metadata
    /// record, once read (None: a recording made without it).
    pub fn config_toml(&self) -> Option<&str> {
        self.metadata
            .iter()
            .find(|(n, _)| n == METADATA_NAME)
            .and_then(|(_, m)| m.get(CONFIG_KEY))
            .map(String::as_str)
    }

    /// How the file ended, once [`Reader::next_message`] returned `None`.
    pub fn end(&self) -> Option<End> {
        self.end
    }

    fn io(&self, e: std::io::Error) -> RecorderError {
        RecorderError::io(&self.path, e)
    }

    fn truncated(&mut self, offset: u64, torn_bytes: u64) {
        self.end = Some(End::Truncated {
            offset,
            torn_bytes,
            data_end: self.data_end,
        });
    }

    /// Reads one top-level record.
    fn step(&mut self) -> Result<(), RecorderError> {
        let start = self.offset;
        let mut head = [0u8; 9];
        let n = read_full(&mut self.r, &mut head).map_err(|e| self.io(e))?;
        if n < head.len() {
            self.truncated(start, n as u64);
            return Ok(());
        }
        let opcode = head[0];
        let mut len_bytes = [0u8; 8];
        len_bytes.copy_from_slice(&head[1..]);
        let len = u64::from_le_bytes(len_bytes);
        if opcode == 0 {
            // Opcode 0 is reserved: a zero-filled (never written) tail, as a file system can
            // leave after a crash. Count it and stop.
            let rest = std::io::copy(&mut self.r, &mut std::io::sink()).map_err(|e| self.io(e))?;
            self.truncated(start, 9 + rest);
            return Ok(());
        }
        let mut body = std::mem::take(&mut self.body);
        body.clear();
        let got = (&mut self.r)
            .take(len)
            .read_to_end(&mut body)
            .map_err(|e| self.io(e))? as u64;
        if got < len {
            self.body = body;
            self.truncated(start, 9 + got);
            return Ok(());
        }
        self.offset = start + 9 + len;
        let r = self.record(opcode, &body, start);
        self.body = body;
        r
    }

    fn record(&mut self, opcode: u8, body: &[u8], start: u64) -> Result<(), RecorderError> {
        let corrupt = |e: mcap::McapError| RecorderError::Corrupt {
            offset: start,
            detail: e.to_string(),
        };
        match opcode {
            op::FOOTER => {
                let mut magic = [0u8; 8];
                let n = read_full(&mut self.r, &mut magic).map_err(|e| self.io(e))?;
                if n == magic.len() && magic[..] == *mcap::MAGIC {
                    self.end = Some(End::Finished);
                } else {
                    let offset = self.offset;
                    self.truncated(offset, n as u64);
                }
                Ok(())
            }
            op::CHUNK => {
                let Record::Chunk { header, data } =
                    mcap::parse_record(opcode, body).map_err(corrupt)?
                else {
                    return Err(RecorderError::Corrupt {
                        offset: start,
                        detail: "not a chunk".into(),
                    });
                };
                let mut info = ChunkInfo {
                    offset: start,
                    bytes: 9 + body.len() as u64,
                    messages: 0,
                    publish_time: (u64::MAX, 0),
                    log_time: (u64::MAX, 0),
                };
                verify_chunk(&header, &data).map_err(|detail| RecorderError::Corrupt {
                    offset: start,
                    detail,
                })?;
                let before = self.pending.len();
                for rec in mcap::read::ChunkReader::new(header, &data).map_err(corrupt)? {
                    let rec = rec.map_err(corrupt)?;
                    if let Record::Message { header, .. } = &rec {
                        info.messages += 1;
                        info.publish_time.0 = info.publish_time.0.min(header.publish_time);
                        info.publish_time.1 = info.publish_time.1.max(header.publish_time);
                        info.log_time.0 = info.log_time.0.min(header.log_time);
                        info.log_time.1 = info.log_time.1.max(header.log_time);
                    }
                    if let Err(e) = self.handle(rec, start) {
                        self.pending.truncate(before);
                        return Err(e);
                    }
                }
                self.chunks.push(info);
                Ok(())
            }
            op::SCHEMA | op::CHANNEL | op::MESSAGE | op::METADATA => {
                let rec = mcap::parse_record(opcode, body).map_err(corrupt)?;
                self.handle(rec, start)
            }
            op::DATA_END => {
                self.data_end = true;
                Ok(())
            }
            // Header, indexes, statistics, attachments, summary offsets: not needed to read
            // the messages.
            _ => Ok(()),
        }
    }

    fn handle(&mut self, rec: Record<'_>, start: u64) -> Result<(), RecorderError> {
        match rec {
            Record::Schema { header, data } => {
                self.schemas.entry(header.id).or_insert_with(|| {
                    Arc::new(Schema {
                        id: header.id,
                        name: header.name,
                        encoding: header.encoding,
                        data: data.into_owned(),
                    })
                });
            }
            Record::Channel(c) => {
                let schema = if c.schema_id == 0 {
                    None
                } else {
                    Some(Arc::clone(self.schemas.get(&c.schema_id).ok_or(
                        RecorderError::UnknownId {
                            offset: start,
                            what: "schema",
                            id: c.schema_id,
                        },
                    )?))
                };
                self.channels.entry(c.id).or_insert(Channel {
                    id: c.id,
                    topic: c.topic,
                    message_encoding: c.message_encoding,
                    schema,
                });
            }
            Record::Message { header, data } => {
                if !self.channels.contains_key(&header.channel_id) {
                    return Err(RecorderError::UnknownId {
                        offset: start,
                        what: "channel",
                        id: header.channel_id,
                    });
                }
                self.pending.push_back(Message {
                    channel: header.channel_id,
                    sequence: header.sequence,
                    log_time: header.log_time,
                    publish_time: header.publish_time,
                    data: data.into_owned(),
                });
            }
            Record::Metadata(m) => self.metadata.push((m.name, m.metadata)),
            _ => {}
        }
        Ok(())
    }
}

/// A whole recording in memory (small files, tests).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recording {
    /// Channels by id.
    pub channels: BTreeMap<u16, Channel>,
    /// Every message, in file order.
    pub messages: Vec<Message>,
    /// The complete chunks.
    pub chunks: Vec<ChunkInfo>,
    /// Metadata records.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// How the file ended.
    pub end: End,
}

impl Recording {
    /// The id of the channel with this topic.
    pub fn channel_id(&self, topic: &str) -> Option<u16> {
        self.channels
            .values()
            .find(|c| c.topic == topic)
            .map(|c| c.id)
    }

    /// The messages of one topic, in file order.
    pub fn on(&self, topic: &str) -> Vec<&Message> {
        match self.channel_id(topic) {
            Some(id) => self.messages.iter().filter(|m| m.channel == id).collect(),
            None => Vec::new(),
        }
    }
}

/// Reads a whole file.
pub fn read_all(path: &Path) -> Result<Recording, RecorderError> {
    let mut r = Reader::open(path)?;
    let mut messages = Vec::new();
    while let Some(m) = r.next_message()? {
        messages.push(m);
    }
    let end = r.end().unwrap_or(End::Truncated {
        offset: r.offset,
        torn_bytes: 0,
        data_end: r.data_end,
    });
    Ok(Recording {
        channels: r.channels.clone(),
        messages,
        chunks: r.chunks.clone(),
        metadata: r.metadata.clone(),
        end,
    })
}

/// Largest chunk accepted, uncompressed, bytes: far above the writer's (about 100 ms of data),
/// far below what a damaged size field can claim.
const MAX_CHUNK_BYTES: u64 = 1 << 30;

/// Checks a chunk whole (size, decompression, CRC) before any record of it is parsed: a damaged
/// record length inside a chunk would otherwise be trusted before the CRC is.
fn verify_chunk(header: &mcap::records::ChunkHeader, data: &[u8]) -> Result<(), String> {
    if header.uncompressed_size > MAX_CHUNK_BYTES {
        return Err(format!(
            "chunk claims {} bytes uncompressed (at most {MAX_CHUNK_BYTES})",
            header.uncompressed_size
        ));
    }
    let size = usize::try_from(header.uncompressed_size).map_err(|e| e.to_string())?;
    let raw = match header.compression.as_str() {
        "" => std::borrow::Cow::Borrowed(data),
        "zstd" => std::borrow::Cow::Owned(
            zstd::bulk::decompress(data, size).map_err(|e| format!("zstd: {e}"))?,
        ),
        // Another compression: left to the mcap crate (it refuses what it cannot read).
        _ => return Ok(()),
    };
    if raw.len() != size {
        return Err(format!(
            "chunk decompressed to {} bytes, its header says {size}",
            raw.len()
        ));
    }
    if header.uncompressed_crc != 0 && crc32fast::hash(&raw) != header.uncompressed_crc {
        return Err("chunk CRC mismatch".into());
    }
    Ok(())
}
