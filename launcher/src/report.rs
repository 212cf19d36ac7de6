//! `microhand report [RUN_DIR]`: what a person asks after a run, from its run directory
//! ([`crate::rundir`]) alone: how long it ran, the availability, every hold and latch with its
//! cause and time, every process death and restart, the operator's commands, the latency table
//! (p50, p99, p99.99 and max of every stage and end to end, from the histogram files), the
//! drives' final states and the CAN log's statistics (frames, gaps longer than 5 ms with their
//! times). One page of text; `--json` the same as one object; `--html` a self-contained page
//! (inline SVG percentile plots and an event timeline, no external assets).
//!
//! Reading is forgiving: a run killed mid-way has no end event and its killed processes only
//! their last histogram checkpoint; a line that does not parse is counted and skipped. Each
//! role's incarnations (`<role>.hist.json`, `<role>.2.hist.json`, ...) are added: they recorded
//! disjoint stretches of the run.
//!
//! ```
//! use microhand::report::{can_stats, CAN_GAP_US};
//! let log = "(1765000000.000000) can0 080#\n(1765000000.001000) can0 080#\n\
//!            (1765000000.101000) can0 080#\n";
//! let s = can_stats(log, 1_765_000_000_000_000_000);
//! assert_eq!(s.frames, 3);
//! assert_eq!(s.gaps.len(), 1);
//! assert_eq!(s.gaps[0].length_ms, 100.0);
//! assert!(CAN_GAP_US == 5_000);
//! ```

use crate::rundir::{self, RunInfo};
use anyhow::Context;
use microhand_latency::{HistSummary, HistogramSet, NamedHistogram};
use microhand_runtime::events::{self, Event, Record};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// A CAN log gap longer than this is listed, µs (5 cycles of the 1 kHz loop).
pub const CAN_GAP_US: u64 = 5_000;
/// Most gaps listed (the longest; the count says how many there were).
const MAX_GAPS: usize = 30;

/// `microhand report` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct ReportArgs {
    /// The run directory (default: `latest` in the run base).
    pub run_dir: Option<PathBuf>,
    /// The run base whose `latest` is reported when no RUN_DIR is given (default as `up`).
    #[arg(long)]
    pub run_base: Option<PathBuf>,
    /// One JSON object instead of the text.
    #[arg(long, conflicts_with = "html")]
    pub json: bool,
    /// A self-contained HTML page (plots and timeline inline) instead of the text.
    #[arg(long)]
    pub html: bool,
}

/// One process death, and its restart if there was one.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fault {
    /// Seconds since the start of the run.
    pub t_s: f64,
    /// Wall clock, ns.
    pub ts_ns: u64,
    /// Process.
    pub process: String,
    /// Its pid.
    pub pid: u32,
    /// Its incarnation.
    pub incarnation: u32,
    /// Killed by this signal.
    pub signal: Option<i32>,
    /// Or exited with this code.
    pub exit_code: Option<i32>,
    /// Restarted as this incarnation.
    pub restarted_as: Option<u32>,
    /// From the death seen to the new incarnation's start, ms.
    pub restart_ms: Option<f64>,
    /// After the launcher began to stop the run.
    pub during_stop: bool,
}

/// A hold of the watchdog.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Hold {
    /// Seconds since the start.
    pub t_s: f64,
    /// Why.
    pub reasons: Vec<String>,
    /// Stage output ages at the hold, µs.
    pub ages_us: BTreeMap<String, u64>,
    /// How long it lasted, ms (None: not ended in the log).
    pub duration_ms: Option<f64>,
    /// It ended in a latch.
    pub latched: bool,
    /// After the launcher began to stop the run (the master stops first: the slave holds).
    pub during_stop: bool,
}

/// An e-stop latch.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Latch {
    /// Seconds since the start.
    pub t_s: f64,
    /// The stage at fault, if one.
    pub stage: Option<String>,
    /// Why.
    pub reasons: Vec<String>,
    /// Stage output ages at the latch, µs.
    pub ages_us: BTreeMap<String, u64>,
    /// After the launcher began to stop the run (the stop latches, by design).
    pub during_stop: bool,
}

/// An operator command.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Command {
    /// Seconds since the start.
    pub t_s: f64,
    /// Console.
    pub source: u32,
    /// Command.
    pub command: String,
    /// Value.
    pub value: f64,
    /// Accepted.
    pub accepted: bool,
    /// Outcome.
    pub outcome: String,
}

/// Availability from the watchdog's counters (every incarnation's last line, added).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Availability {
    /// 100 x permitted / engaged cycles (None before any engagement).
    pub pct: Option<f64>,
    /// Engaged cycles.
    pub engaged_cycles: u64,
    /// Of them with motion permitted.
    pub engaged_permitted_cycles: u64,
    /// Holds.
    pub holds: u32,
    /// Total time in holds, ms.
    pub hold_total_ms: f64,
    /// Latches.
    pub latches: u32,
}

/// One drive's last state.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Drive {
    /// `left.theta1` ...
    pub name: String,
    /// `enabled`, `fault`, `dead`, `lost` or `disabled`.
    pub state: String,
}

/// The drives' last state in the log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Drives {
    /// Seconds since the start of that state.
    pub t_s: f64,
    /// The egress phase.
    pub phase: String,
    /// Per drive.
    pub drives: Vec<Drive>,
    /// EMCY received (drive, code).
    pub emcy: Vec<(usize, u16)>,
}

/// A gap in the CAN log.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Gap {
    /// Seconds since the start (of the gap's beginning).
    pub t_s: f64,
    /// Length, ms.
    pub length_ms: f64,
}

/// CAN log statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
pub struct CanStats {
    /// Frames.
    pub frames: u64,
    /// Lines that did not parse.
    pub bad_lines: u64,
    /// First to last frame, s.
    pub span_s: f64,
    /// Frames per interface.
    pub per_interface: BTreeMap<String, u64>,
    /// Gaps longer than [`CAN_GAP_US`] (the longest [`MAX_GAPS`], in time order).
    pub gaps: Vec<Gap>,
    /// Gaps longer than [`CAN_GAP_US`] in all.
    pub gaps_total: u64,
    /// The longest gap, ms.
    pub longest_gap_ms: f64,
}

/// Everything the report says.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunReport {
    /// The directory.
    pub run_dir: String,
    /// `run.json` (None: missing or unreadable).
    pub run: Option<RunInfo>,
    /// From the start to the last event, s.
    pub duration_s: f64,
    /// The run ended (a `run_ended` line); false: the launcher was killed, or it is running.
    pub ended: bool,
    /// Why it failed, if it ended with a failure.
    pub failure: Option<String>,
    /// When the launcher began to stop every process, s since the start.
    pub stop_s: Option<f64>,
    /// Availability.
    pub availability: Option<Availability>,
    /// Holds.
    pub holds: Vec<Hold>,
    /// Latches.
    pub latches: Vec<Latch>,
    /// Process deaths and restarts.
    pub faults: Vec<Fault>,
    /// Operator commands.
    pub commands: Vec<Command>,
    /// Engagements (arm engaged) seen.
    pub engagements: u64,
    /// Latency, per histogram with values (µs).
    pub latency: Vec<HistSummary>,
    /// The drives' last state.
    pub drives: Option<Drives>,
    /// CAN log statistics (None: no log).
    pub can: Option<CanStats>,
    /// Event lines, per kind.
    pub event_counts: BTreeMap<String, u64>,
    /// Event lines that did not parse.
    pub bad_event_lines: usize,
    /// Log files and their sizes, bytes.
    pub logs: BTreeMap<String, u64>,
    /// Problems reading the directory (a missing file, a dump that did not decode).
    pub warnings: Vec<String>,
}

/// The run directory of `args` (RUN_DIR, else `latest` of the base), resolved.
pub fn resolve(args: &ReportArgs) -> anyhow::Result<PathBuf> {
    let dir = match &args.run_dir {
        Some(d) => d.clone(),
        None => args
            .run_base
            .clone()
            .unwrap_or_else(rundir::default_base)
            .join(rundir::LATEST),
    };
    std::fs::canonicalize(&dir).with_context(|| format!("run directory {}", dir.display()))
}

/// Runs `microhand report`.
pub fn run(args: &ReportArgs, out: &mut dyn std::io::Write) -> anyhow::Result<u8> {
    let dir = resolve(args)?;
    let (r, sets) = read(&dir)?;
    if args.json {
        writeln!(out, "{}", serde_json::to_string_pretty(&r)?)?;
    } else if args.html {
        out.write_all(html(&r, &sets).as_bytes())?;
    } else {
        out.write_all(text(&r).as_bytes())?;
    }
    Ok(0)
}

/// Each role's histograms (incarnations added) and every role's added into `all`.
pub struct Sets {
    /// Everything added (each hop is recorded by one role).
    pub all: HistogramSet,
}

fn since(start_ns: u64, ts_ns: u64) -> f64 {
    (ts_ns as f64 - start_ns as f64) / 1e9
}

/// The name of global drive index `d` (arm-major, as `can.bus[].drives`).
pub fn drive_name(d: usize) -> String {
    let (a, x) = microhand_types::config::drive_name(d);
    format!("{a}.{x}")
}

/// Statistics of a candump log; times relative to `start_ns`.
pub fn can_stats(text: &str, start_ns: u64) -> CanStats {
    let mut s = CanStats::default();
    let mut t: Vec<u64> = Vec::new();
    for line in text.lines() {
        if line.trim().is_empty() {
            continue;
        }
        match microhand_can::candump::parse_line(line) {
            Ok(r) => {
                s.frames += 1;
                *s.per_interface.entry(r.iface.to_string()).or_default() += 1;
                t.push(r.t_us);
            }
            Err(_) => s.bad_lines += 1,
        }
    }
    // The egress writes in time order; a restarted one appends after its predecessor. Sorted
    // anyway: the gaps are those of the bus, not of the file.
    t.sort_unstable();
    if let (Some(a), Some(b)) = (t.first(), t.last()) {
        s.span_s = (b - a) as f64 / 1e6;
    }
    let mut gaps: Vec<(u64, u64)> = t
        .windows(2)
        .filter(|w| w[1] - w[0] > CAN_GAP_US)
        .map(|w| (w[0], w[1] - w[0]))
        .collect();
    s.gaps_total = gaps.len() as u64;
    s.longest_gap_ms = gaps.iter().map(|g| g.1).max().unwrap_or(0) as f64 / 1000.0;
    gaps.sort_by_key(|g| std::cmp::Reverse(g.1));
    gaps.truncate(MAX_GAPS);
    gaps.sort();
    s.gaps = gaps
        .into_iter()
        .map(|(at, len)| Gap {
            t_s: since(start_ns, at * 1000),
            length_ms: len as f64 / 1000.0,
        })
        .collect();
    s
}

/// What the event log says (everything but latency and CAN), times relative to `start_ns`.
pub fn from_events(records: &[Record], start_ns: u64) -> RunReport {
    let mut r = RunReport {
        run_dir: String::new(),
        run: None,
        duration_s: 0.0,
        ended: false,
        failure: None,
        stop_s: None,
        availability: None,
        holds: Vec::new(),
        latches: Vec::new(),
        faults: Vec::new(),
        commands: Vec::new(),
        engagements: 0,
        latency: Vec::new(),
        drives: None,
        can: None,
        event_counts: BTreeMap::new(),
        bad_event_lines: 0,
        logs: BTreeMap::new(),
        warnings: Vec::new(),
    };
    let mut counters: BTreeMap<u32, (u64, u64, u32, u64, u32)> = BTreeMap::new();
    let mut emcy = Vec::new();
    let mut sorted: Vec<&Record> = records.iter().collect();
    sorted.sort_by_key(|x| x.ts_ns);
    for rec in &sorted {
        *r.event_counts.entry(rec.event.kind()).or_default() += 1;
        let t_s = since(start_ns, rec.ts_ns);
        r.duration_s = r.duration_s.max(t_s);
        let during_stop = r.stop_s.is_some();
        match &rec.event {
            Event::Hold { reasons, ages_us } => r.holds.push(Hold {
                t_s,
                reasons: reasons.clone(),
                ages_us: ages_us.clone(),
                duration_ms: None,
                latched: false,
                during_stop,
            }),
            Event::HoldEnded { hold_us, latched } => {
                if let Some(h) = r.holds.iter_mut().rev().find(|h| h.duration_ms.is_none()) {
                    h.duration_ms = Some(*hold_us as f64 / 1000.0);
                    h.latched = *latched;
                }
            }
            Event::Latch {
                stage,
                reasons,
                ages_us,
                ..
            } => r.latches.push(Latch {
                t_s,
                stage: stage.clone(),
                reasons: reasons.clone(),
                ages_us: ages_us.clone(),
                during_stop,
            }),
            Event::Command {
                source,
                command,
                value,
                accepted,
                outcome,
            } => r.commands.push(Command {
                t_s,
                source: *source,
                command: command.clone(),
                value: *value,
                accepted: *accepted,
                outcome: outcome.clone(),
            }),
            Event::SafetyCounters {
                engaged_cycles,
                engaged_permitted_cycles,
                holds,
                hold_total_us,
                latches,
            } => {
                counters.insert(
                    rec.incarnation,
                    (
                        *engaged_cycles,
                        *engaged_permitted_cycles,
                        *holds,
                        *hold_total_us,
                        *latches,
                    ),
                );
            }
            Event::Engagement { change, .. } if change == "engaged" => r.engagements += 1,
            Event::ProcessDied {
                process,
                pid,
                of_incarnation,
                exit_code,
                signal,
                ..
            } => r.faults.push(Fault {
                t_s,
                ts_ns: rec.ts_ns,
                process: process.clone(),
                pid: *pid,
                incarnation: *of_incarnation,
                signal: *signal,
                exit_code: *exit_code,
                restarted_as: None,
                restart_ms: None,
                during_stop,
            }),
            Event::ProcessRestarted {
                process,
                new_incarnation,
                ..
            } => {
                if let Some(f) = r
                    .faults
                    .iter_mut()
                    .rev()
                    .find(|f| &f.process == process && f.restarted_as.is_none())
                {
                    f.restarted_as = Some(*new_incarnation);
                }
            }
            Event::Started { .. } if rec.incarnation > 1 => {
                if let Some(f) = r.faults.iter_mut().rev().find(|f| {
                    f.process == rec.role
                        && f.restarted_as == Some(rec.incarnation)
                        && f.restart_ms.is_none()
                }) {
                    f.restart_ms = Some((rec.ts_ns.saturating_sub(f.ts_ns)) as f64 / 1e6);
                }
            }
            Event::Drives {
                phase,
                enabled_mask,
                fault_mask,
                lost_mask,
                dead_mask,
            } => {
                let n = microhand_types::sample::DRIVES;
                let drives = (0..n)
                    .map(|d| {
                        let bit = |m: u32| m & (1 << d) != 0;
                        let state = if bit(*fault_mask) {
                            "fault"
                        } else if bit(*dead_mask) {
                            "dead"
                        } else if bit(*lost_mask) {
                            "lost"
                        } else if bit(*enabled_mask) {
                            "enabled"
                        } else {
                            "disabled"
                        };
                        Drive {
                            name: drive_name(d),
                            state: state.into(),
                        }
                    })
                    .collect();
                r.drives = Some(Drives {
                    t_s,
                    phase: phase.clone(),
                    drives,
                    emcy: Vec::new(),
                });
            }
            Event::Emcy {
                drive, error_code, ..
            } => emcy.push((*drive, *error_code)),
            Event::StopBegan { .. } => r.stop_s = Some(t_s),
            Event::RunEnded { failure, .. } => {
                r.ended = true;
                r.failure = failure.clone();
            }
            _ => {}
        }
    }
    if let Some(d) = r.drives.as_mut() {
        d.emcy = emcy;
    }
    if !counters.is_empty() {
        let mut a = Availability {
            pct: None,
            engaged_cycles: 0,
            engaged_permitted_cycles: 0,
            holds: 0,
            hold_total_ms: 0.0,
            latches: 0,
        };
        for (e, p, h, ht, l) in counters.values() {
            a.engaged_cycles += e;
            a.engaged_permitted_cycles += p;
            a.holds += h;
            a.hold_total_ms += *ht as f64 / 1000.0;
            a.latches += l;
        }
        a.pct = crate::availability::pct(a.engaged_permitted_cycles, a.engaged_cycles);
        r.availability = Some(a);
    }
    r
}

/// The order of the latency table: hops along the chain, end to end, then the rest by name.
fn latency_rank(name: &str) -> (u8, usize, String) {
    use microhand_latency::recorder::{ACQUIRE_TO_MASTER, CYCLE_PERIOD, END_TO_END, HOP_NAMES};
    if name == ACQUIRE_TO_MASTER {
        return (0, 0, String::new());
    }
    if let Some(i) = HOP_NAMES.iter().position(|h| *h == name) {
        return (0, i + 1, String::new());
    }
    if name == END_TO_END {
        return (1, 0, String::new());
    }
    if name == CYCLE_PERIOD {
        return (2, 0, String::new());
    }
    (3, 0, name.to_string())
}

/// Reads every `*.hist.json` of `dir` and adds them (module docs); unreadable ones are warnings.
pub fn read_latency(dir: &Path, warnings: &mut Vec<String>) -> HistogramSet {
    let mut sets = Vec::new();
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.ends_with(microhand_latency::report::DUMP_SUFFIX))
                })
                .collect()
        })
        .unwrap_or_default();
    paths.sort();
    for p in &paths {
        match microhand_latency::Dump::read(p).and_then(|d| d.decode(p)) {
            Ok(s) => sets.push(s),
            Err(e) => warnings.push(format!("{e}")),
        }
    }
    match microhand_latency::merge(&sets) {
        Ok(m) => m,
        Err(e) => {
            warnings.push(format!("latency merge: {e}"));
            HistogramSet::default()
        }
    }
}

/// The table's name of histogram `name`: every drive simulator's `step`, `publish` and `wake`
/// under one `<kind>.drive-sim-*` (one page; each bus's own are in the `.hgrm` files).
pub fn table_name(name: &str) -> String {
    for kind in ["step", "publish", "wake"] {
        if let Some(n) = name
            .strip_prefix(kind)
            .and_then(|r| r.strip_prefix(".drive-sim-"))
        {
            if !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) {
                return format!("{kind}.drive-sim-*");
            }
        }
    }
    name.to_string()
}

/// `all`'s histograms with those of the same [`table_name`] added.
fn condense(all: &HistogramSet, warnings: &mut Vec<String>) -> Vec<NamedHistogram> {
    let mut out: Vec<NamedHistogram> = Vec::new();
    for h in &all.histograms {
        let name = table_name(&h.name);
        match out.iter_mut().find(|o| o.name == name) {
            Some(o) => {
                if let Err(e) = o.hist.add(&h.hist) {
                    warnings.push(format!("latency {name}: {e}"));
                }
                o.out_of_range += h.out_of_range;
                o.rejected += h.rejected;
            }
            None => out.push(NamedHistogram { name, ..h.clone() }),
        }
    }
    out
}

/// Reads a run directory into its report and its added histograms.
pub fn read(dir: &Path) -> anyhow::Result<(RunReport, Sets)> {
    if !dir.is_dir() {
        anyhow::bail!("{} is not a run directory", dir.display());
    }
    let mut warnings = Vec::new();
    let run: Option<RunInfo> = match std::fs::read(dir.join(rundir::RUN_JSON)) {
        Ok(b) => match serde_json::from_slice(&b) {
            Ok(r) => Some(r),
            Err(e) => {
                warnings.push(format!("{}: {e}", rundir::RUN_JSON));
                None
            }
        },
        Err(e) => {
            warnings.push(format!("{}: {e}", rundir::RUN_JSON));
            None
        }
    };
    let (records, bad) = match std::fs::read_to_string(dir.join(events::EVENTS_FILE)) {
        Ok(t) => events::parse_log(&t),
        Err(e) => {
            warnings.push(format!("{}: {e}", events::EVENTS_FILE));
            (Vec::new(), Vec::new())
        }
    };
    let start_ns = run
        .as_ref()
        .map(|r| r.start_unix_ns)
        .or_else(|| records.iter().map(|r| r.ts_ns).min())
        .unwrap_or(0);
    let mut r = from_events(&records, start_ns);
    r.run_dir = dir.display().to_string();
    r.bad_event_lines = bad.len();
    let all = read_latency(&dir.join(rundir::LATENCY_DIR), &mut warnings);
    let mut latency = condense(&all, &mut warnings);
    latency.retain(|h| !h.hist.is_empty());
    latency.sort_by_key(|h| latency_rank(&h.name));
    r.latency = latency.iter().map(HistSummary::of).collect();
    let can_path = run
        .as_ref()
        .map(|x| {
            let p = PathBuf::from(&x.can_log);
            if p.is_absolute() { p } else { dir.join(p) }
        })
        .unwrap_or_else(|| dir.join(rundir::CAN_LOG));
    match std::fs::read_to_string(&can_path) {
        Ok(t) => r.can = Some(can_stats(&t, start_ns)),
        Err(e) => warnings.push(format!("CAN log {}: {e}", can_path.display())),
    }
    if let Ok(rd) = std::fs::read_dir(dir.join(rundir::LOGS_DIR)) {
        for e in rd.flatten() {
            let size = e.metadata().map(|m| m.len()).unwrap_or(0);
            r.logs
                .insert(e.file_name().to_string_lossy().into_owned(), size);
        }
    }
    r.run = run;
    r.warnings = warnings;
    Ok((r, Sets { all }))
}

fn signal_name(sig: i32) -> String {
    match sig {
        libc::SIGKILL => "SIGKILL".into(),
        libc::SIGTERM => "SIGTERM".into(),
        libc::SIGSEGV => "SIGSEGV".into(),
        libc::SIGABRT => "SIGABRT".into(),
        libc::SIGINT => "SIGINT".into(),
        libc::SIGBUS => "SIGBUS".into(),
        n => format!("signal {n}"),
    }
}

fn cause(f: &Fault) -> String {
    match (f.signal, f.exit_code) {
        (Some(s), _) => format!("killed by {}", signal_name(s)),
        (None, Some(c)) => format!("exited with code {c}"),
        _ => "ended".into(),
    }
}

fn ages(a: &BTreeMap<String, u64>) -> String {
    a.iter()
        .map(|(k, v)| format!("{k} {:.1}", *v as f64 / 1000.0))
        .collect::<Vec<_>>()
        .join(", ")
}

fn stop_note(during_stop: bool) -> &'static str {
    if during_stop {
        " (during the stop)"
    } else {
        ""
    }
}

/// The report as one page of text.
pub fn text(r: &RunReport) -> String {
    let mut o = String::new();
    let _ = writeln!(o, "Run {}", r.run_dir);
    if let Some(run) = &r.run {
        let _ = writeln!(
            o,
            "  started {} on {} ({} {}), prefix {}, transport {}",
            run.start_utc,
            run.hostname,
            run.version,
            run.git.as_deref().unwrap_or("no git"),
            run.prefix,
            run.transport
        );
        if let Some(h) = &run.host_check {
            let _ = writeln!(o, "  host check: {}", h.summary);
        }
    }
    let end = if r.ended {
        match &r.failure {
            Some(f) => format!("ended with a failure: {f}"),
            None => "ended cleanly".into(),
        }
    } else {
        "no end recorded (launcher killed, or still running)".into()
    };
    let stop = r
        .stop_s
        .map_or(String::new(), |t| format!(", stop began at {t:.3} s"));
    let _ = writeln!(o, "  duration {:.1} s{stop}, {end}", r.duration_s);
    match &r.availability {
        Some(a) => {
            let _ = writeln!(
                o,
                "Availability {} ({} of {} engaged cycles permitted); holds {} (total {:.1} ms); latches {}",
                a.pct.map_or("-".to_string(), |p| format!("{p:.2} %")),
                a.engaged_permitted_cycles,
                a.engaged_cycles,
                a.holds,
                a.hold_total_ms,
                a.latches
            );
        }
        None => {
            let _ = writeln!(o, "Availability: no watchdog counters in the event log");
        }
    }
    let _ = writeln!(o, "\nFaults ({}):", r.faults.len());
    for f in &r.faults {
        let restart = match (f.restarted_as, f.restart_ms) {
            (Some(n), Some(ms)) => format!("restarted as #{n}, running again after {ms:.0} ms"),
            (Some(n), None) => format!("restarted as #{n}"),
            _ => "not restarted".into(),
        };
        let _ = writeln!(
            o,
            "  {:>8.3} s  {} #{} (pid {}) {}; {restart}{}",
            f.t_s,
            f.process,
            f.incarnation,
            f.pid,
            cause(f),
            stop_note(f.during_stop)
        );
    }
    let _ = writeln!(o, "\nLatches ({}):", r.latches.len());
    for l in &r.latches {
        let _ = writeln!(
            o,
            "  {:>8.3} s  {} {}  [ages ms: {}]{}",
            l.t_s,
            l.reasons.join("+"),
            l.stage
                .as_deref()
                .map_or(String::new(), |s| format!("({s})")),
            ages(&l.ages_us),
            stop_note(l.during_stop)
        );
    }
    let _ = writeln!(o, "\nHolds ({}):", r.holds.len());
    for h in r.holds.iter().take(20) {
        let _ = writeln!(
            o,
            "  {:>8.3} s  {}{} for {}{}{}",
            h.t_s,
            h.reasons.join("+"),
            h.ages_us
                .iter()
                .max_by_key(|(_, a)| **a)
                .map_or(String::new(), |(s, a)| format!(
                    " (oldest: {s} {:.1} ms)",
                    *a as f64 / 1000.0
                )),
            h.duration_ms
                .map_or("(not ended)".to_string(), |d| format!("{d:.1} ms")),
            if h.latched { ", then latched" } else { "" },
            stop_note(h.during_stop)
        );
    }
    if r.holds.len() > 20 {
        let _ = writeln!(o, "  ... {} more (--json lists all)", r.holds.len() - 20);
    }
    let _ = writeln!(o, "\nCommands ({}):", r.commands.len());
    for c in r.commands.iter().take(20) {
        let _ = writeln!(
            o,
            "  {:>8.3} s  console {} {} {}: {} {}",
            c.t_s,
            c.source,
            c.command,
            c.value,
            if c.accepted { "accepted" } else { "refused" },
            c.outcome
        );
    }
    if r.commands.len() > 20 {
        let _ = writeln!(o, "  ... {} more (--json lists all)", r.commands.len() - 20);
    }
    let _ = writeln!(o, "  engagements: {}", r.engagements);
    let _ = writeln!(
        o,
        "\nLatency, µs            count      p50      p99   p99.99      max"
    );
    for h in &r.latency {
        let _ = writeln!(
            o,
            "  {:<22} {:>7} {:>8.1} {:>8.1} {:>8.1} {:>8.1}",
            h.name, h.count, h.p50_us, h.p99_us, h.p99_99_us, h.max_us
        );
    }
    match &r.drives {
        Some(d) => {
            let mut by: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
            for x in &d.drives {
                by.entry(x.state.as_str()).or_default().push(&x.name);
            }
            let states: Vec<String> = by
                .iter()
                .map(|(s, v)| {
                    if v.len() == d.drives.len() {
                        format!("all {s}")
                    } else {
                        format!("{s}: {}", v.join(" "))
                    }
                })
                .collect();
            let _ = writeln!(
                o,
                "\nDrives at the end: {} since {:.3} s; {}; EMCY {}",
                d.phase,
                d.t_s,
                states.join("; "),
                d.emcy.len()
            );
        }
        None => {
            let _ = writeln!(o, "\nDrives: no state in the event log");
        }
    }
    match &r.can {
        Some(c) => {
            let _ = writeln!(
                o,
                "CAN log: {} frames over {:.1} s on {} interfaces, {} bad lines; {} gaps > {} ms (longest {:.1} ms)",
                c.frames,
                c.span_s,
                c.per_interface.len(),
                c.bad_lines,
                c.gaps_total,
                CAN_GAP_US / 1000,
                c.longest_gap_ms
            );
            for g in c.gaps.iter().take(10) {
                let _ = writeln!(o, "  {:>8.3} s  gap {:.1} ms", g.t_s, g.length_ms);
            }
        }
        None => {
            let _ = writeln!(o, "CAN log: none");
        }
    }
    let total: u64 = r.event_counts.values().sum();
    let _ = writeln!(
        o,
        "Events: {total} lines ({} unreadable); logs: {} files",
        r.bad_event_lines,
        r.logs.len()
    );
    for w in &r.warnings {
        let _ = writeln!(o, "warning: {w}");
    }
    o
}

fn esc(s: &str) -> String {
    microhand_latency::svg::escape(s)
}

/// The timeline of events as SVG: one row per kind of fault, a mark per event.
fn timeline(r: &RunReport) -> String {
    let w = 900.0;
    let rows: [(&str, &str); 5] = [
        ("deaths", "#d62728"),
        ("restarts", "#ff7f0e"),
        ("latches", "#8c0000"),
        ("holds", "#bcbd22"),
        ("commands", "#1f77b4"),
    ];
    let span = r.duration_s.max(1.0);
    let x = |t: f64| 110.0 + (t.max(0.0) / span) * (w - 130.0);
    let h = 30.0 * rows.len() as f64 + 40.0;
    let mut o = format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">"#
    );
    for (i, (name, colour)) in rows.iter().enumerate() {
        let y = 20.0 + 30.0 * i as f64;
        let _ = write!(
            o,
            r##"<text x="5" y="{}">{name}</text><line x1="110" x2="{}" y1="{y}" y2="{y}" stroke="#ccc"/>"##,
            y + 4.0,
            w - 20.0
        );
        let marks: Vec<(f64, String)> = match *name {
            "deaths" => r
                .faults
                .iter()
                .map(|f| (f.t_s, format!("{} {}", f.process, cause(f))))
                .collect(),
            "restarts" => r
                .faults
                .iter()
                .filter_map(|f| {
                    f.restart_ms
                        .map(|ms| (f.t_s + ms / 1000.0, format!("{} running again", f.process)))
                })
                .collect(),
            "latches" => r
                .latches
                .iter()
                .map(|l| (l.t_s, l.reasons.join("+")))
                .collect(),
            "holds" => r
                .holds
                .iter()
                .map(|l| (l.t_s, l.reasons.join("+")))
                .collect(),
            _ => r
                .commands
                .iter()
                .map(|c| (c.t_s, format!("{} {}", c.command, c.outcome)))
                .collect(),
        };
        for (t, what) in marks {
            let _ = write!(
                o,
                r#"<circle cx="{:.1}" cy="{y}" r="5" fill="{colour}"><title>{:.3} s: {}</title></circle>"#,
                x(t),
                t,
                esc(&what)
            );
        }
    }
    let _ = write!(
        o,
        r#"<text x="110" y="{}">0 s</text><text x="{}" y="{}" text-anchor="end">{:.1} s</text></svg>"#,
        h - 5.0,
        w - 20.0,
        h - 5.0,
        span
    );
    o
}

/// The report as a self-contained HTML page.
pub fn html(r: &RunReport, sets: &Sets) -> String {
    use microhand_latency::svg::{Series, percentile_plot};
    let mut o = String::from(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>MicroHand run report</title>\
         <style>body{font-family:sans-serif;max-width:960px;margin:auto}pre{background:#f6f6f6;padding:8px}\
         table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}</style>\
         </head><body>\n",
    );
    let _ = writeln!(o, "<h1>Run {}</h1>", esc(&r.run_dir));
    let _ = writeln!(o, "<pre>{}</pre>", esc(&text(r)));
    let _ = writeln!(o, "<h2>Timeline</h2>{}", timeline(r));
    let chain: Vec<Series<'_>> = sets
        .all
        .histograms
        .iter()
        .filter(|h| !h.hist.is_empty() && latency_rank(&h.name).0 <= 1)
        .map(|h| Series {
            label: &h.name,
            hist: &h.hist,
        })
        .collect();
    let steps: Vec<Series<'_>> = sets
        .all
        .histograms
        .iter()
        .filter(|h| !h.hist.is_empty() && h.name.starts_with("step."))
        .take(8)
        .map(|h| Series {
            label: &h.name,
            hist: &h.hist,
        })
        .collect();
    if !chain.is_empty() {
        let _ = writeln!(
            o,
            "<h2>Latency: hops and end to end</h2>{}",
            percentile_plot("Hops and end to end", &chain[..chain.len().min(8)])
        );
    }
    if !steps.is_empty() {
        let _ = writeln!(
            o,
            "<h2>Latency: each stage's step</h2>{}",
            percentile_plot("Step of each stage", &steps)
        );
    }
    o.push_str("</body></html>\n");
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rec(ts_s: f64, role: &str, incarnation: u32, event: Event) -> Record {
        Record {
            ts_ns: (1_000.0e9 + ts_s * 1e9) as u64,
            role: role.into(),
            incarnation,
            event,
        }
    }

    fn sample() -> Vec<Record> {
        vec![
            rec(
                0.0,
                "launcher",
                1,
                Event::RunStarted {
                    prefix: "p".into(),
                    transport: "iceoryx2".into(),
                },
            ),
            rec(
                1.0,
                "watchdog",
                1,
                Event::SafetyCounters {
                    engaged_cycles: 1000,
                    engaged_permitted_cycles: 900,
                    holds: 1,
                    hold_total_us: 4000,
                    latches: 1,
                },
            ),
            rec(
                2.0,
                "watchdog",
                1,
                Event::Hold {
                    reasons: vec!["stage_deadline".into()],
                    ages_us: BTreeMap::from([("tendon".to_string(), 5200)]),
                },
            ),
            rec(
                2.004,
                "watchdog",
                1,
                Event::HoldEnded {
                    hold_us: 4000,
                    latched: true,
                },
            ),
            rec(
                2.03,
                "watchdog",
                1,
                Event::Latch {
                    stage: Some("tendon".into()),
                    reasons: vec!["stage_deadline".into()],
                    ages_us: BTreeMap::new(),
                    stalled_us: 0,
                },
            ),
            rec(
                2.001,
                "launcher",
                1,
                Event::ProcessDied {
                    process: "tendon".into(),
                    pid: 42,
                    of_incarnation: 1,
                    exit_code: None,
                    signal: Some(9),
                    restarting: true,
                },
            ),
            rec(
                2.002,
                "launcher",
                1,
                Event::ProcessRestarted {
                    process: "tendon".into(),
                    new_incarnation: 2,
                    pid: 43,
                },
            ),
            rec(
                2.081,
                "tendon",
                2,
                Event::Started {
                    pid: 43,
                    restarted: true,
                },
            ),
            rec(
                3.0,
                "watchdog",
                2,
                Event::SafetyCounters {
                    engaged_cycles: 100,
                    engaged_permitted_cycles: 100,
                    holds: 0,
                    hold_total_us: 0,
                    latches: 0,
                },
            ),
            rec(
                4.0,
                "watchdog",
                1,
                Event::Command {
                    source: 1,
                    command: "reset".into(),
                    value: 0.0,
                    accepted: true,
                    outcome: "reset: the operator must engage again".into(),
                },
            ),
            rec(
                5.0,
                "can-egress",
                1,
                Event::Drives {
                    phase: "Running".into(),
                    enabled_mask: 0b11,
                    fault_mask: 0b100,
                    lost_mask: 0,
                    dead_mask: 0,
                },
            ),
            rec(
                5.5,
                "launcher",
                1,
                Event::StopBegan {
                    reason: "duration reached".into(),
                },
            ),
            rec(
                5.6,
                "watchdog",
                1,
                Event::Latch {
                    stage: Some("master".into()),
                    reasons: vec!["stage_deadline".into()],
                    ages_us: BTreeMap::new(),
                    stalled_us: 0,
                },
            ),
            rec(
                6.0,
                "launcher",
                1,
                Event::RunEnded {
                    failure: None,
                    exit_codes: BTreeMap::new(),
                    log_write_failures: 0,
                    safety: None,
                },
            ),
        ]
    }

    #[test]
    fn the_event_log_becomes_faults_holds_latches_and_availability() {
        let r = from_events(&sample(), 1_000_000_000_000);
        assert!(r.ended && r.failure.is_none());
        assert!((r.duration_s - 6.0).abs() < 1e-6);
        assert_eq!(r.faults.len(), 1);
        let f = &r.faults[0];
        assert_eq!(
            (f.process.as_str(), f.signal, f.restarted_as),
            ("tendon", Some(9), Some(2))
        );
        assert!(
            (f.restart_ms.unwrap() - 80.0).abs() < 0.01,
            "{:?}",
            f.restart_ms
        );
        assert_eq!(r.holds.len(), 1);
        assert_eq!(r.holds[0].duration_ms, Some(4.0));
        assert!(r.holds[0].latched);
        assert_eq!(r.latches[0].stage.as_deref(), Some("tendon"));
        assert!(!r.latches[0].during_stop && r.latches[1].during_stop);
        assert_eq!(r.stop_s, Some(5.5));
        let a = r.availability.as_ref().unwrap();
        assert_eq!((a.engaged_cycles, a.engaged_permitted_cycles), (1100, 1000));
        // 1000 of 1100 = 90.909 %, rounded down.
        assert_eq!(a.pct, Some(90.90));
        let d = r.drives.as_ref().unwrap();
        assert_eq!(d.drives[0].name, "left.theta1");
        assert_eq!(d.drives[0].state, "enabled");
        assert_eq!(d.drives[2].state, "fault");
        assert_eq!(d.drives[3].state, "disabled");
        let t = text(&r);
        assert!(
            t.contains(
                "tendon #1 (pid 42) killed by SIGKILL; restarted as #2, running again after 80 ms"
            ),
            "{t}"
        );
        assert!(t.contains("Availability 90.90 %"), "{t}");
        assert!(t.contains("stage_deadline (tendon)"), "{t}");
        assert!(t.contains("console 1 reset 0: accepted"), "{t}");
        assert!(t.contains("ended cleanly"), "{t}");
    }

    #[test]
    fn drive_simulators_share_one_table_row() {
        assert_eq!(table_name("step.drive-sim-12"), "step.drive-sim-*");
        assert_eq!(table_name("wake.drive-sim-0"), "wake.drive-sim-*");
        assert_eq!(table_name("step.drive-sim-"), "step.drive-sim-");
        assert_eq!(table_name("step.tendon"), "step.tendon");
        let h = |name: &str, v: u64| {
            let mut h = microhand_latency::new_histogram().unwrap();
            h.record(v).unwrap();
            NamedHistogram {
                name: name.into(),
                hist: h,
                out_of_range: 0,
                rejected: 0,
            }
        };
        let set = HistogramSet {
            histograms: vec![
                h("step.drive-sim-0", 1000),
                h("step.drive-sim-1", 9000),
                h("step.tendon", 5),
            ],
            counters: BTreeMap::new(),
        };
        let c = condense(&set, &mut Vec::new());
        assert_eq!(c.len(), 2);
        assert_eq!(c[0].name, "step.drive-sim-*");
        assert_eq!(c[0].hist.len(), 2);
    }

    #[test]
    fn a_killed_launcher_is_a_run_without_an_end() {
        let mut ev = sample();
        ev.pop();
        let r = from_events(&ev, 1_000_000_000_000);
        assert!(!r.ended);
        assert!(text(&r).contains("no end recorded"));
    }

    #[test]
    fn can_gaps_are_found_in_time_order_with_bad_lines_counted() {
        let log = "(1000.000000) can0 080#\n(1000.000900) can1 201#0F00\n\
                   garbage\n(1000.020000) can0 080#\n(1000.030000) can0 080#\n";
        let s = can_stats(log, 1_000_000_000_000);
        assert_eq!(s.frames, 4);
        assert_eq!(s.bad_lines, 1);
        assert_eq!(s.gaps_total, 2);
        assert_eq!(s.gaps[0].length_ms, 19.1);
        assert!((s.gaps[0].t_s - 0.0009).abs() < 1e-9);
        assert_eq!(s.longest_gap_ms, 19.1);
        assert_eq!(s.per_interface["can0"], 3);
    }

    #[test]
    fn the_html_page_is_self_contained() {
        let r = from_events(&sample(), 1_000_000_000_000);
        let mut h = microhand_latency::new_histogram().unwrap();
        for v in [1000, 2000, 50_000] {
            h.record(v).unwrap();
        }
        let sets = Sets {
            all: HistogramSet {
                histograms: vec![NamedHistogram {
                    name: "e2e.acquire_to_egress".into(),
                    hist: h,
                    out_of_range: 0,
                    rejected: 0,
                }],
                counters: BTreeMap::new(),
            },
        };
        let page = html(&r, &sets);
        assert!(page.contains("<svg"));
        assert!(page.contains("e2e.acquire_to_egress"));
        assert!(page.contains("tendon killed by SIGKILL"));
        assert!(
            !page.contains("<script") && !page.contains("src="),
            "no external assets"
        );
        // Well-formed enough for a browser: every svg closed.
        assert_eq!(page.matches("<svg").count(), page.matches("</svg>").count());
    }
}
