//! The run's event log, `events.jsonl`: one JSON line per safety-relevant event, from every
//! process of the run (the watchdog's permit changes, holds, latches and operator commands; the
//! teleop's engagement; the CAN egress's drive states and EMCY; every process's start and stop;
//! the launcher's deaths and restarts).
//!
//! Why a file shared by every process: after a run, one file in time order tells what happened
//! (`microhand report`). Each process opens it with `O_APPEND` and writes each line with one
//! `write(2)`: the kernel appends each such write whole at the end of a local file, so the lines
//! of concurrent writers never interleave and a killed writer never leaves half a line (lines are
//! kept below `PIPE_BUF`, 4096 bytes, by design).
//!
//! Why a writer thread: events are decided in the stages (their outputs say what changed) and
//! emitted from the non-real-time side of the loop ([`crate::Stage::after`]); [`emit`] only
//! hands the event to a bounded queue (never blocks; a full queue drops the event and counts it,
//! [`dropped`]), and a thread at normal priority writes it at once. A SIGKILL therefore loses at
//! most the events still queued, those of the process's last cycle. A failed write (full disk)
//! is counted ([`write_failures`]), never fatal.
//!
//! ```
//! use microhand_runtime::events::{Event, Record};
//! let r = Record {
//!     ts_ns: 1_765_000_000_123_456_789,
//!     role: "watchdog".into(),
//!     incarnation: 1,
//!     event: Event::Permit { permitted: false, reasons: vec!["stage_deadline".into()] },
//! };
//! let line = r.to_line();
//! assert!(line.ends_with('\n'));
//! assert!(line.contains(r#""kind":"permit""#));
//! assert_eq!(Record::parse(&line).unwrap(), r);
//! ```

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;

/// File name of the event log in a run directory.
pub const EVENTS_FILE: &str = "events.jsonl";
/// Events one process may have queued for its writer thread; beyond, [`emit`] drops and counts.
pub const QUEUE: usize = 1024;
/// Longest line written (one `write(2)` below `PIPE_BUF`); a longer event is cut to a
/// [`Event::Truncated`] line with its kind.
pub const MAX_LINE: usize = 4000;

/// One safety-relevant event. `kind` in the JSON line is the variant's snake-case name.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Event {
    /// A process started (every process, once per incarnation).
    Started {
        /// Its process id.
        pid: u32,
        /// Started by the launcher after a failure.
        restarted: bool,
    },
    /// A process stopped cleanly (termination requested), with its losses of log and events.
    Stopped {
        /// Log lines suppressed by the rate limit.
        log_suppressed: u64,
        /// Events dropped because the queue was full.
        events_dropped: u64,
    },
    /// Watchdog: motion permission changed.
    Permit {
        /// Permitted now.
        permitted: bool,
        /// Reasons in force (names of `reason::NAMES`).
        reasons: Vec<String>,
    },
    /// Watchdog: a hold began (motion withdrawn, not latched; the drives halt).
    Hold {
        /// Why.
        reasons: Vec<String>,
        /// Each stage's output age at the tick, µs (stages never seen are absent).
        ages_us: BTreeMap<String, u64>,
    },
    /// Watchdog: a hold ended.
    HoldEnded {
        /// How long it lasted, µs.
        hold_us: u64,
        /// Still latched afterwards (the hold turned into a latch).
        latched: bool,
    },
    /// Watchdog: the e-stop latched (quick stop until the operator's reset).
    Latch {
        /// The stage that caused it, if one did.
        stage: Option<String>,
        /// Why.
        reasons: Vec<String>,
        /// Each stage's output age at the tick, µs.
        ages_us: BTreeMap<String, u64>,
        /// Time the watchdog itself was not scheduled, µs.
        stalled_us: u64,
    },
    /// Watchdog: an operator command and its outcome.
    Command {
        /// The console's identity.
        source: u32,
        /// Command name (`estop`, `reset`, `clutch`, `scale`, ...).
        command: String,
        /// Its value.
        value: f64,
        /// Accepted (else refused).
        accepted: bool,
        /// What happened, or why it was refused.
        outcome: String,
    },
    /// Watchdog: its counters (every second and at stop): the report's availability.
    SafetyCounters {
        /// Engaged cycles since this watchdog started.
        engaged_cycles: u64,
        /// Of them, with motion permitted.
        engaged_permitted_cycles: u64,
        /// Holds since it started.
        holds: u32,
        /// Total time in holds, µs.
        hold_total_us: u64,
        /// Latches since it started.
        latches: u32,
    },
    /// Teleop: an arm's engagement changed (clutch, engage, hold, resume).
    Engagement {
        /// Arm index.
        arm: usize,
        /// What happened: `engaged`, `disengaged`, `suspended`, `resumed`, or `state`.
        change: String,
        /// State before.
        from: String,
        /// State after.
        to: String,
    },
    /// Teleop: a run-time parameter request (scale, grip, tremor, orientation) and its outcome.
    Parameter {
        /// Which.
        name: String,
        /// Requested value.
        value: String,
        /// Applied (else refused or deferred).
        accepted: bool,
        /// Why not, when refused.
        reason: Option<String>,
    },
    /// CAN egress: the drives' state changed (phase or a mask).
    Drives {
        /// The egress phase (`Running`, `Halted`, `QuickStop`, ...).
        phase: String,
        /// Bit d: drive d in Operation enabled.
        enabled_mask: u32,
        /// Bit d: drive d faulted.
        fault_mask: u32,
        /// Bit d: drive d silent (halt).
        lost_mask: u32,
        /// Bit d: drive d dead (quick stop).
        dead_mask: u32,
    },
    /// CAN egress: an EMCY from a drive.
    Emcy {
        /// Drive index.
        drive: usize,
        /// Error code.
        error_code: u16,
        /// Error register.
        error_register: u8,
    },
    /// CAN egress: the operator's reset sent a fault reset to the drives.
    FaultReset {},
    /// Launcher: the run started.
    RunStarted {
        /// Service prefix.
        prefix: String,
        /// Transport.
        transport: String,
    },
    /// Launcher: a process died on its own (not asked to stop).
    ProcessDied {
        /// Process name.
        process: String,
        /// Its pid.
        pid: u32,
        /// Its incarnation (1 = first start).
        of_incarnation: u32,
        /// Exit code, if it exited.
        exit_code: Option<i32>,
        /// Signal, if killed by one.
        signal: Option<i32>,
        /// Will be restarted.
        restarting: bool,
    },
    /// Launcher: a process was restarted.
    ProcessRestarted {
        /// Process name.
        process: String,
        /// The new incarnation.
        new_incarnation: u32,
        /// The new pid.
        pid: u32,
    },
    /// Launcher: it begins to stop every process (what follows is the stop, not a fault).
    StopBegan {
        /// Why: termination requested, duration reached, or the failure.
        reason: String,
    },
    /// Launcher: the run ended.
    RunEnded {
        /// Why it failed, if it did.
        failure: Option<String>,
        /// Each process's exit code at the stop (None: killed).
        exit_codes: BTreeMap<String, Option<i32>>,
        /// Log lines the launcher could not write to the run directory (full disk).
        log_write_failures: u64,
        /// The watchdog's safety summary read at the end (availability, holds, latches).
        safety: Option<serde_json::Value>,
    },
    /// A line that would have been longer than [`MAX_LINE`] (its kind only).
    Truncated {
        /// The kind of the event cut.
        of: String,
    },
}

impl Event {
    /// The `kind` of the JSON line.
    pub fn kind(&self) -> String {
        match serde_json::to_value(self) {
            Ok(serde_json::Value::Object(m)) => m
                .get("kind")
                .and_then(|k| k.as_str())
                .unwrap_or("?")
                .to_string(),
            _ => "?".into(),
        }
    }
}

/// One line of `events.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// Wall-clock time (`CLOCK_REALTIME`), ns since the epoch: comparable across processes and
    /// with the CAN log's timestamps.
    pub ts_ns: u64,
    /// The process (role name, `all` for the one-thread pipeline, `launcher`).
    pub role: String,
    /// Its incarnation: 1 at the first start, +1 per restart.
    pub incarnation: u32,
    /// What happened.
    #[serde(flatten)]
    pub event: Event,
}

impl Record {
    /// The JSON line with its newline, at most [`MAX_LINE`] bytes.
    pub fn to_line(&self) -> String {
        let mut s = serde_json::to_string(self).unwrap_or_default();
        if s.len() + 1 > MAX_LINE || s.is_empty() {
            let cut = Record {
                event: Event::Truncated {
                    of: self.event.kind(),
                },
                role: self.role.chars().take(64).collect(),
                ..*self
            };
            s = serde_json::to_string(&cut).unwrap_or_default();
        }
        s.push('\n');
        s
    }

    /// Parses one line (with or without its newline).
    pub fn parse(line: &str) -> Result<Self, serde_json::Error> {
        serde_json::from_str(line.trim_end())
    }
}

/// Lines of an event log that did not parse (the report names them, and goes on).
#[derive(Debug, Clone, PartialEq)]
pub struct BadLine {
    /// 1-based line number.
    pub line: usize,
    /// Why.
    pub error: String,
}

/// Parses every line of an event log; the lines that do not parse are returned apart (a torn
/// last line cannot happen with whole-line writes, but a foreign file may be anything).
pub fn parse_log(text: &str) -> (Vec<Record>, Vec<BadLine>) {
    let mut ok = Vec::new();
    let mut bad = Vec::new();
    for (i, l) in text.lines().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match Record::parse(l) {
            Ok(r) => ok.push(r),
            Err(e) => bad.push(BadLine {
                line: i + 1,
                error: e.to_string(),
            }),
        }
    }
    (ok, bad)
}

enum Msg {
    Event(u64, Event),
    Flush(mpsc::Sender<()>),
}

struct Sink {
    tx: mpsc::SyncSender<Msg>,
}

static SINK: OnceLock<Sink> = OnceLock::new();
static DROPPED: AtomicU64 = AtomicU64::new(0);
static WRITE_FAILURES: AtomicU64 = AtomicU64::new(0);

/// Errors of opening the event log. Safety reaction: none needed (the log is a record, not a
/// control path); the process warns and runs without it.
#[derive(Debug, thiserror::Error)]
pub enum EventsError {
    /// The file could not be opened for appending.
    #[error("event log {path}: {source}")]
    Open {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The writer thread could not be started.
    #[error("event log writer thread: {0}")]
    Thread(std::io::Error),
    /// The process's event log was already opened.
    #[error("the event log is already open")]
    AlreadyOpen,
}

/// Opens `path` for appending and starts this process's writer thread: from now on [`emit`]
/// writes lines of `role` and `incarnation`. Call once, before the process turns real-time (the
/// thread inherits the caller's scheduling).
pub fn init(path: &Path, role: &str, incarnation: u32) -> Result<(), EventsError> {
    if SINK.get().is_some() {
        return Err(EventsError::AlreadyOpen);
    }
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .map_err(|source| EventsError::Open {
            path: path.display().to_string(),
            source,
        })?;
    let (tx, rx) = mpsc::sync_channel::<Msg>(QUEUE);
    let role = role.to_string();
    std::thread::Builder::new()
        .name("mh-events".into())
        .spawn(move || writer(file, rx, role, incarnation))
        .map_err(EventsError::Thread)?;
    SINK.set(Sink { tx }).map_err(|_| EventsError::AlreadyOpen)
}

fn writer(mut file: std::fs::File, rx: mpsc::Receiver<Msg>, role: String, incarnation: u32) {
    use std::io::Write;
    while let Ok(m) = rx.recv() {
        match m {
            Msg::Event(ts_ns, event) => {
                let line = Record {
                    ts_ns,
                    role: role.clone(),
                    incarnation,
                    event,
                }
                .to_line();
                // One write(2) of the whole line (O_APPEND): appended whole, never torn. A short
                // write (full disk) counts as a failure; the rest of the line is not retried, so
                // that no other writer's line can land inside it.
                match file.write(line.as_bytes()) {
                    Ok(n) if n == line.len() => {}
                    _ => {
                        WRITE_FAILURES.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            Msg::Flush(done) => {
                let _ = done.send(());
            }
        }
    }
}

/// Hands `event` to the writer thread, stamped with the wall clock now. Never blocks: when no
/// log is open nothing happens; when the queue is full the event is dropped and counted.
pub fn emit(event: Event) {
    if let Some(s) = SINK.get() {
        let ts = microhand_types::time::realtime_ns();
        if s.tx.try_send(Msg::Event(ts, event)).is_err() {
            DROPPED.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// Whether this process has an event log open (stages skip building events otherwise).
pub fn enabled() -> bool {
    SINK.get().is_some()
}

/// Waits (at most `timeout`) until every event emitted so far is written: at exit.
pub fn flush(timeout: std::time::Duration) {
    if let Some(s) = SINK.get() {
        let (tx, rx) = mpsc::channel();
        if s.tx.send(Msg::Flush(tx)).is_ok() {
            let _ = rx.recv_timeout(timeout);
        }
    }
}

/// Events dropped because the queue was full, since start.
pub fn dropped() -> u64 {
    DROPPED.load(Ordering::Relaxed)
}

/// Event lines that could not be written whole (full disk), since start.
pub fn write_failures() -> u64 {
    WRITE_FAILURES.load(Ordering::Relaxed)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(event: Event) -> Record {
        Record {
            ts_ns: 1_765_000_000_000_000_001,
            role: "can-egress".into(),
            incarnation: 2,
            event,
        }
    }

    #[test]
    fn every_kind_round_trips_through_one_line() {
        let mut ages = BTreeMap::new();
        ages.insert("tendon".to_string(), 5_300);
        let all = [
            Event::Started {
                pid: 7,
                restarted: true,
            },
            Event::Stopped {
                log_suppressed: 1,
                events_dropped: 0,
            },
            Event::Latch {
                stage: Some("tendon".into()),
                reasons: vec!["stage_deadline".into(), "process_dead".into()],
                ages_us: ages.clone(),
                stalled_us: 0,
            },
            Event::Hold {
                reasons: vec!["stage_deadline".into()],
                ages_us: ages,
            },
            Event::Command {
                source: 2,
                command: "scale".into(),
                value: f64::MAX,
                accepted: false,
                outcome: "refused: \"quoted\"\nnewline".into(),
            },
            Event::ProcessDied {
                process: "can-egress".into(),
                pid: 99,
                of_incarnation: 1,
                exit_code: None,
                signal: Some(9),
                restarting: true,
            },
            Event::FaultReset {},
        ];
        for e in all {
            let r = rec(e);
            let line = r.to_line();
            assert_eq!(line.matches('\n').count(), 1, "one line: {line}");
            assert!(line.ends_with('\n'));
            assert_eq!(Record::parse(&line).unwrap(), r, "{line}");
        }
    }

    #[test]
    fn the_line_has_the_documented_fields() {
        let line = rec(Event::Emcy {
            drive: 3,
            error_code: 0x8130,
            error_register: 0x11,
        })
        .to_line();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        assert_eq!(v["kind"], "emcy");
        assert_eq!(v["role"], "can-egress");
        assert_eq!(v["incarnation"], 2);
        assert_eq!(v["ts_ns"], 1_765_000_000_000_000_001u64);
        assert_eq!(v["error_code"], 0x8130);
    }

    #[test]
    fn an_oversized_event_is_cut_to_its_kind_below_pipe_buf() {
        let r = rec(Event::Permit {
            permitted: false,
            reasons: vec!["x".repeat(5000)],
        });
        let line = r.to_line();
        assert!(line.len() <= MAX_LINE, "{}", line.len());
        let back = Record::parse(&line).unwrap();
        assert_eq!(
            back.event,
            Event::Truncated {
                of: "permit".into()
            }
        );
        assert_eq!(back.ts_ns, r.ts_ns);
    }

    #[test]
    fn concurrent_emitters_leave_whole_lines_only() {
        let dir = std::env::temp_dir().join(format!("microhand-events-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(EVENTS_FILE);
        let _ = std::fs::remove_file(&path);
        init(&path, "tendon", 3).unwrap();
        assert!(matches!(init(&path, "x", 1), Err(EventsError::AlreadyOpen)));
        // A second writer of the same file (another process in a run) appends at the same time.
        let mut other = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap();
        let threads: Vec<_> = (0..4)
            .map(|k| {
                std::thread::spawn(move || {
                    for i in 0..200u32 {
                        emit(Event::Started {
                            pid: k * 1000 + i,
                            restarted: false,
                        });
                    }
                })
            })
            .collect();
        for i in 0..200 {
            use std::io::Write;
            let line = rec(Event::Started {
                pid: 90_000 + i,
                restarted: true,
            })
            .to_line();
            assert_eq!(other.write(line.as_bytes()).unwrap(), line.len());
        }
        for t in threads {
            t.join().unwrap();
        }
        flush(std::time::Duration::from_secs(10));
        let (ok, bad) = parse_log(&std::fs::read_to_string(&path).unwrap());
        assert!(bad.is_empty(), "{bad:?}");
        let ours = ok.iter().filter(|r| r.role == "tendon").count() as u64;
        assert_eq!(ours + dropped(), 800);
        assert_eq!(ok.iter().filter(|r| r.role == "can-egress").count(), 200);
        assert!(
            ok.iter()
                .filter(|r| r.role == "tendon")
                .all(|r| r.incarnation == 3)
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_bad_line_is_reported_and_the_rest_kept() {
        let good = rec(Event::FaultReset {}).to_line();
        let text = format!("{good}{{\"kind\":\"nonsense\"}}\n\n{good}");
        let (ok, bad) = parse_log(&text);
        assert_eq!(ok.len(), 2);
        assert_eq!(bad.len(), 1);
        assert_eq!(bad[0].line, 2);
    }
}
