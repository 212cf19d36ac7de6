//! The writer: one thread at normal priority that takes [`Entry`]s off the bounded queue,
//! serialises them and writes them with the `mcap` crate into zstd-compressed chunks.
//!
//! **Chunks of about `chunk_duration_ns` of data.** A chunk is closed before the first message
//! received `chunk_duration_ns` or more after the chunk's first message (receive times, so
//! a chunk spans less than `chunk_duration_ns` of data), and when no message came for
//! `chunk_duration_ns` of the writer's own clock since the chunk was opened (so a stopped
//! pipeline's last data is on disk after one period). Each chunk is buffered in memory and
//! written whole (`disable_seeking`), then the file is flushed (and `fdatasync`ed with
//! `sync_every_chunk`): a killed writer leaves every closed chunk readable and at most one
//! partial record at the end, which [`crate::reader`] reports as the torn tail. The `mcap`
//! crate's own size bound (16 MiB uncompressed) only acts if a chunk's period holds more.
//!
//! **Times.** MCAP times are Unix-epoch ns. The pipeline stamps `CLOCK_MONOTONIC`; the offset
//! `CLOCK_REALTIME - CLOCK_MONOTONIC` is measured once at start ([`clock_offset_ns`]) and
//! added to every time, so the recording's times keep the monotonic clock's spacing (an NTP step
//! during the run does not bend them) and read as wall-clock times in Foxglove. The offset is
//! stored in the file's `microhand.recording` metadata record, so the monotonic stamps can be
//! recovered exactly. Log time = the sample's own publish stamp
//! ([`Sample::publish_stamp_ns`]; the receive time when it has none), publish time = the time
//! the recorder took it off its topic.
//!
//! ```
//! use microhand_recorder::writer::ChunkClock;
//! let mut c = ChunkClock::new(100);
//! assert!(!c.must_close_before(0));
//! c.wrote(1_000, 50);          // first message of a chunk: data time 1000, writer clock 50
//! assert!(!c.must_close_before(1_099));
//! assert!(c.must_close_before(1_100));
//! assert_eq!(c.idle_deadline(), Some(150));
//! c.closed();
//! assert_eq!(c.idle_deadline(), None);
//! ```

use crate::RecorderError;
use crate::capture::{Counters, Entry, Producer, Source};
use crate::messages::{self, Kind, MESSAGE_ENCODING, SCHEMA_ENCODING};
use mcap::records::{MessageHeader, Metadata};
use microhand_types::time::{monotonic_ns, realtime_ns};
use std::collections::{BTreeMap, BTreeSet};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::Duration;

/// Name of the metadata record the writer puts at the start of every recording.
pub const METADATA_NAME: &str = "microhand.recording";
/// Key of the clock offset in that record: Unix-epoch ns = `CLOCK_MONOTONIC` ns + this.
pub const OFFSET_KEY: &str = "monotonic_to_unix_offset_ns";
/// Key of the effective configuration of the recorded pipeline (TOML text) in the metadata
/// record: what `microhand replay` builds its stages from.
pub const CONFIG_KEY: &str = "config_toml";
/// Upper bound of a chunk's uncompressed size, bytes (a safety net; the period bounds first).
const CHUNK_SIZE_LIMIT: u64 = 16 * 1024 * 1024;

/// How the writer works (the process fills it from the `[recorder]` config section).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct WriterOptions {
    /// Chunk period, ns (see the module documentation).
    pub chunk_duration_ns: u64,
    /// Queue length between producer and writer, entries.
    pub queue_capacity: usize,
    /// zstd level of the chunks (1..=19).
    pub zstd_level: u32,
    /// `fdatasync` after every chunk (survives a power loss, not only a killed process).
    pub sync_every_chunk: bool,
    /// Unix-epoch ns = `CLOCK_MONOTONIC` ns + this ([`clock_offset_ns`]).
    pub clock_offset_ns: i64,
}

impl Default for WriterOptions {
    /// 100 ms chunks, 16384 entries, zstd 3, no sync, offset 0 (tests and examples; the process
    /// takes every value from the config).
    fn default() -> Self {
        Self {
            chunk_duration_ns: 100_000_000,
            queue_capacity: 16_384,
            zstd_level: 3,
            sync_every_chunk: false,
            clock_offset_ns: 0,
        }
    }
}

/// Measures `CLOCK_REALTIME - CLOCK_MONOTONIC` now, ns: the realtime read bracketed by two
/// monotonic reads, the tightest of five tries, its midpoint (error below the bracket, ~100 ns).
pub fn clock_offset_ns() -> i64 {
    let mut best = (u64::MAX, 0i64);
    for _ in 0..5 {
        let a = monotonic_ns();
        let r = realtime_ns();
        let b = monotonic_ns();
        let width = b.saturating_sub(a);
        if width < best.0 {
            let mid = a + width / 2;
            best = (width, (i128::from(r) - i128::from(mid)) as i64);
        }
    }
    best.1
}

/// `CLOCK_MONOTONIC` ns to Unix-epoch ns with `offset` (saturating at the u64 range).
pub fn to_unix_ns(mono_ns: u64, offset: i64) -> u64 {
    (i128::from(mono_ns) + i128::from(offset)).clamp(0, i128::from(u64::MAX)) as u64
}

/// The chunk-closing rule (pure: the caller passes the times).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChunkClock {
    duration_ns: u64,
    first_data_ns: Option<u64>,
    opened_ns: u64,
}

impl ChunkClock {
    /// A rule closing chunks after `duration_ns`.
    pub fn new(duration_ns: u64) -> Self {
        Self {
            duration_ns,
            first_data_ns: None,
            opened_ns: 0,
        }
    }

    /// Whether the open chunk must be closed before writing a message received at `data_ns`.
    pub fn must_close_before(&self, data_ns: u64) -> bool {
        matches!(self.first_data_ns, Some(f) if data_ns >= f.saturating_add(self.duration_ns))
    }

    /// A message received at `data_ns` was written at writer time `now_ns`.
    pub fn wrote(&mut self, data_ns: u64, now_ns: u64) {
        if self.first_data_ns.is_none() {
            self.first_data_ns = Some(data_ns);
            self.opened_ns = now_ns;
        }
    }

    /// The chunk was closed.
    pub fn closed(&mut self) {
        self.first_data_ns = None;
    }

    /// Whether a chunk is open.
    pub fn is_open(&self) -> bool {
        self.first_data_ns.is_some()
    }

    /// Writer time at which an open chunk that got no more messages is closed.
    pub fn idle_deadline(&self) -> Option<u64> {
        self.first_data_ns
            .map(|_| self.opened_ns.saturating_add(self.duration_ns))
    }
}

/// Progress of the writer thread, readable while it runs.
#[derive(Debug, Default)]
pub struct Progress {
    chunks: AtomicU64,
    messages: AtomicU64,
}

impl Progress {
    /// Chunks closed (flushed to the file) so far.
    pub fn chunks(&self) -> u64 {
        self.chunks.load(Ordering::Acquire)
    }
    /// Messages in those chunks.
    pub fn messages(&self) -> u64 {
        self.messages.load(Ordering::Acquire)
    }
}

/// One source's line of the report.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceReport {
    /// The source's topic.
    pub topic: String,
    /// Its kind.
    pub kind: Kind,
    /// Producer-side counts.
    pub counters: Counters,
    /// Messages written on each of its channels (one per arm for per-arm kinds).
    pub written: Vec<(String, u64)>,
}

/// What a finished recording holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct WriteReport {
    /// The file.
    pub path: PathBuf,
    /// Per source, in source order.
    pub sources: Vec<SourceReport>,
    /// Messages written in all.
    pub messages: u64,
    /// Chunks in the file.
    pub chunks: u64,
    /// Messages that failed to serialise (skipped).
    pub encode_errors: u64,
    /// File size, bytes.
    pub bytes: u64,
    /// CPU time of the writer thread (serialisation, compression, writes), ns.
    pub writer_cpu_ns: u64,
}

impl WriteReport {
    /// Samples dropped (queue full), all sources.
    pub fn dropped(&self) -> u64 {
        self.sources.iter().map(|s| s.counters.dropped).sum()
    }
    /// Samples lost (sequence gaps), all sources.
    pub fn lost(&self) -> u64 {
        self.sources.iter().map(|s| s.counters.lost).sum()
    }
}

impl std::fmt::Display for WriteReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{:<28} {:>10} {:>10} {:>8} {:>8}",
            "channel", "messages", "received", "dropped", "lost"
        )?;
        for s in &self.sources {
            for (topic, n) in &s.written {
                writeln!(
                    f,
                    "{topic:<28} {n:>10} {:>10} {:>8} {:>8}",
                    s.counters.received, s.counters.dropped, s.counters.lost
                )?;
            }
        }
        write!(
            f,
            "{} messages in {} chunks, {} bytes; dropped {} (queue full), lost {} (sequence gaps), encode errors {}; writer CPU {:.3} s",
            self.messages,
            self.chunks,
            self.bytes,
            self.dropped(),
            self.lost(),
            self.encode_errors,
            self.writer_cpu_ns as f64 / 1e9
        )
    }
}

/// The running writer thread.
pub struct WriterHandle {
    thread: std::thread::JoinHandle<Result<ThreadOut, RecorderError>>,
    progress: Arc<Progress>,
    sources: Vec<Source>,
    path: PathBuf,
}

struct ThreadOut {
    written: Vec<[u64; 2]>,
    chunks: u64,
    encode_errors: u64,
    cpu_ns: u64,
}

impl WriterHandle {
    /// The thread's progress.
    pub fn progress(&self) -> &Arc<Progress> {
        &self.progress
    }

    /// Ends the recording: closes the queue (dropping `producer`), lets the thread write what
    /// is queued, the last chunk, the summary and the index, and returns the report. A writer
    /// error is returned here.
    pub fn finish(self, producer: Producer) -> Result<WriteReport, RecorderError> {
        let counters = producer.into_counters();
        let out = self
            .thread
            .join()
            .map_err(|_| RecorderError::WriterStopped)??;
        let bytes = std::fs::metadata(&self.path)
            .map_err(|e| RecorderError::io(&self.path, e))?
            .len();
        let sources = self
            .sources
            .iter()
            .zip(counters)
            .zip(&out.written)
            .map(|((s, c), w)| SourceReport {
                topic: s.topic.clone(),
                kind: s.kind,
                counters: c,
                written: s
                    .channel_topics()
                    .into_iter()
                    .zip(w.iter().copied())
                    .collect(),
            })
            .collect::<Vec<_>>();
        Ok(WriteReport {
            path: self.path,
            messages: out.written.iter().flatten().sum(),
            sources,
            chunks: out.chunks,
            encode_errors: out.encode_errors,
            bytes,
            writer_cpu_ns: out.cpu_ns,
        })
    }
}

/// Creates `path` (an existing file is never overwritten), writes the header, schemas, channels
/// and a metadata record (the clock offset, the chunk period, the library version, and
/// `metadata`'s pairs), and starts the writer thread. Returns the queue's producer end and the
/// thread's handle.
pub fn start(
    path: &Path,
    sources: Vec<Source>,
    opts: &WriterOptions,
    metadata: &[(String, String)],
) -> Result<(Producer, WriterHandle), RecorderError> {
    let mut seen = BTreeSet::new();
    for s in &sources {
        for t in s.channel_topics() {
            if !seen.insert(t.clone()) {
                return Err(RecorderError::DuplicateTopic(t));
            }
        }
    }
    if sources.len() > usize::from(u16::MAX) {
        return Err(RecorderError::WrongSource {
            source_index: sources.len(),
            topic: String::new(),
        });
    }
    let file = File::options()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|e| RecorderError::io(path, e))?;
    let sync = if opts.sync_every_chunk {
        Some(file.try_clone().map_err(|e| RecorderError::io(path, e))?)
    } else {
        None
    };
    let options = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_level(opts.zstd_level)
        .compression_threads(0)
        .chunk_size(Some(CHUNK_SIZE_LIMIT))
        .disable_seeking(true)
        .library(format!("microhand-recorder {}", env!("CARGO_PKG_VERSION")));
    let mcap_err = |e: mcap::McapError| RecorderError::Mcap(e.to_string());
    let mut w = options
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(mcap_err)?;

    let mut schema_ids = BTreeMap::new();
    let mut channel_ids = Vec::with_capacity(sources.len());
    for s in &sources {
        let schema_id = match schema_ids.get(&s.kind.schema_name()) {
            Some(id) => *id,
            None => {
                let data = serde_json::to_vec(&s.kind.schema())
                    .map_err(|e| RecorderError::Encode(e.to_string()))?;
                let id = w
                    .add_schema(s.kind.schema_name(), SCHEMA_ENCODING, &data)
                    .map_err(mcap_err)?;
                schema_ids.insert(s.kind.schema_name(), id);
                id
            }
        };
        let mut ids = [0u16; 2];
        for (i, topic) in s.channel_topics().iter().enumerate() {
            ids[i] = w
                .add_channel(schema_id, topic, MESSAGE_ENCODING, &BTreeMap::new())
                .map_err(mcap_err)?;
        }
        channel_ids.push(ids);
    }
    let mut meta: BTreeMap<String, String> = metadata.iter().cloned().collect();
    meta.insert(OFFSET_KEY.into(), opts.clock_offset_ns.to_string());
    meta.insert(
        "chunk_duration_ns".into(),
        opts.chunk_duration_ns.to_string(),
    );
    meta.insert(
        "recorder_version".into(),
        env!("CARGO_PKG_VERSION").to_string(),
    );
    w.write_metadata(&Metadata {
        name: METADATA_NAME.into(),
        metadata: meta,
    })
    .map_err(mcap_err)?;
    // On disk now: a recording killed before its first chunk still has its channels.
    w.flush().map_err(mcap_err)?;

    let (tx, rx) = std::sync::mpsc::sync_channel(opts.queue_capacity.max(1));
    let producer = Producer::new(tx, &sources);
    let progress = Arc::new(Progress::default());
    let core = Core {
        w: Some(w),
        sync,
        path: path.to_path_buf(),
        kinds: sources.iter().map(|s| s.kind).collect(),
        channel_ids,
        offset: opts.clock_offset_ns,
        chunk: ChunkClock::new(opts.chunk_duration_ns),
        buf: Vec::with_capacity(4096),
        written: vec![[0; 2]; sources.len()],
        in_chunk: 0,
        chunks: 0,
        encode_errors: 0,
        progress: Arc::clone(&progress),
    };
    let thread = std::thread::Builder::new()
        .name("recorder-writer".into())
        .spawn(move || run(core, rx))
        .map_err(|e| RecorderError::io(path, e))?;
    Ok((
        producer,
        WriterHandle {
            thread,
            progress,
            sources,
            path: path.to_path_buf(),
        },
    ))
}

struct Core {
    w: Option<mcap::Writer<BufWriter<File>>>,
    sync: Option<File>,
    path: PathBuf,
    kinds: Vec<Kind>,
    channel_ids: Vec<[u16; 2]>,
    offset: i64,
    chunk: ChunkClock,
    buf: Vec<u8>,
    written: Vec<[u64; 2]>,
    in_chunk: u64,
    chunks: u64,
    encode_errors: u64,
    progress: Arc<Progress>,
}

fn run(mut core: Core, rx: Receiver<Entry>) -> Result<ThreadOut, RecorderError> {
    normal_priority();
    loop {
        let got = match core.chunk.idle_deadline() {
            None => rx.recv().map_err(|_| RecvTimeoutError::Disconnected),
            Some(deadline) => {
                let now = monotonic_ns();
                if now >= deadline {
                    core.close_chunk()?;
                    continue;
                }
                rx.recv_timeout(Duration::from_nanos(deadline - now))
            }
        };
        match got {
            Ok(e) => core.write(&e)?,
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    core.finish()
}

impl Core {
    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>, RecorderError> {
        self.w
            .as_mut()
            .ok_or_else(|| RecorderError::Mcap("writer already finished".into()))
    }

    fn write(&mut self, e: &Entry) -> Result<(), RecorderError> {
        if self.chunk.must_close_before(e.receive_ns) {
            self.close_chunk()?;
        }
        let source = usize::from(e.source);
        let (Some(kind), Some(ids)) = (self.kinds.get(source), self.channel_ids.get(source)) else {
            return Err(RecorderError::WrongSource {
                source_index: source,
                topic: String::new(),
            });
        };
        let (kind, ids) = (*kind, *ids);
        let stamp = e.sample.publish_stamp_ns(kind);
        let log_mono = if stamp == 0 { e.receive_ns } else { stamp };
        let mut header = MessageHeader {
            channel_id: 0,
            sequence: e.sample.seq() as u32,
            log_time: to_unix_ns(log_mono, self.offset),
            publish_time: to_unix_ns(e.receive_ns, self.offset),
        };
        for part in 0..kind.channels() {
            let mut buf = std::mem::take(&mut self.buf);
            if messages::encode(&e.sample, part, &mut buf).is_err() {
                self.encode_errors += 1;
                self.buf = buf;
                continue;
            }
            header.channel_id = ids[part];
            let r = self.writer()?.write_to_known_channel(&header, &buf);
            self.buf = buf;
            r.map_err(|e| RecorderError::Mcap(e.to_string()))?;
            self.written[source][part] += 1;
            self.in_chunk += 1;
        }
        if !self.chunk.is_open() {
            self.chunk.wrote(e.receive_ns, monotonic_ns());
        }
        Ok(())
    }

    fn close_chunk(&mut self) -> Result<(), RecorderError> {
        if !self.chunk.is_open() {
            return Ok(());
        }
        self.writer()?
            .flush()
            .map_err(|e| RecorderError::Mcap(e.to_string()))?;
        if let Some(f) = &self.sync {
            f.sync_data()
                .map_err(|e| RecorderError::io(&self.path, e))?;
        }
        self.chunk.closed();
        self.chunks += 1;
        let total = self.progress.messages() + self.in_chunk;
        self.in_chunk = 0;
        self.progress.messages.store(total, Ordering::Release);
        self.progress.chunks.store(self.chunks, Ordering::Release);
        Ok(())
    }

    fn finish(mut self) -> Result<ThreadOut, RecorderError> {
        self.close_chunk()?;
        let mut w = self
            .w
            .take()
            .ok_or_else(|| RecorderError::Mcap("writer already finished".into()))?;
        let summary = w.finish().map_err(|e| RecorderError::Mcap(e.to_string()))?;
        let file = w
            .into_inner()
            .into_inner()
            .map_err(|e| RecorderError::io(&self.path, e.error()))?;
        file.sync_all()
            .map_err(|e| RecorderError::io(&self.path, e))?;
        let chunks = summary
            .stats
            .map(|s| u64::from(s.chunk_count))
            .unwrap_or(self.chunks);
        Ok(ThreadOut {
            written: std::mem::take(&mut self.written),
            chunks,
            encode_errors: self.encode_errors,
            cpu_ns: thread_cpu_ns(),
        })
    }
}

/// The writer runs at normal priority whatever thread started it (SCHED_OTHER for this
/// thread; where refused it keeps what it inherited).
fn normal_priority() {
    let p = libc::sched_param { sched_priority: 0 };
    // SAFETY: pid 0 = the calling thread; a valid sched_param for SCHED_OTHER.
    let _ = unsafe { libc::sched_setscheduler(0, libc::SCHED_OTHER, &p) };
}

/// CPU time of the calling thread, ns.
fn thread_cpu_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid, writable timespec.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

impl Drop for Core {
    fn drop(&mut self) {
        // An error path: make the file as complete as it can be (mcap's own drop finishes it).
        if let Some(mut w) = self.w.take() {
            let _ = w.finish();
            let _ = w.into_inner().flush();
        }
    }
}
