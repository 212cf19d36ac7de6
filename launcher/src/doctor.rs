//! `microhand doctor`: how real-time is this host, and can this configuration run here.
//!
//! Why: on a host that is not real-time (a shared VM, a desktop kernel) a thread at SCHED_FIFO
//! is now and then woken milliseconds late. The pipeline's watchdog answers a stage output older
//! than `watchdog.stage_timeout_us` with a hold, a stage silent for `watchdog.latch_after_ms`
//! or more holds than `watchdog.max_holds_per_min` in a minute with a latched e-stop. Whether a
//! run will pause now and then, or latch within a minute, is a property of the host and the
//! configuration together, and a user needs to know it before the run, not from the run.
//!
//! What it does:
//! * measures wake-up latency as cyclictest does, one thread per CPU the pipeline uses, at the
//!   pipeline's priorities and memory locking, with the CPU wake-up latency limit held as
//!   `microhand up` holds it ([`probe`]);
//! * reads the host facts that explain the figures: PREEMPT_RT, isolated CPUs, interrupts,
//!   limits, steal time, `/dev/shm`, this prefix's iceoryx2 leftovers ([`host`]);
//! * turns figures and configuration into one verdict per configuration value, in plain words,
//!   with a pure function ([`verdict::assess`]).
//!
//! Exit status of the command: 0 = this configuration can run here, 1 = it cannot (a silence
//! at or above the latch threshold, or more holds a minute than the budget), 2 = error.
//! [`quick_check`] and [`summary_paragraph`] are the same check for `microhand up` to run at
//! start (1 s) and warn with.
//!
//! ```
//! use std::time::Duration;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let report = microhand::doctor::quick_check(&cfg, Duration::from_millis(20)).unwrap();
//! assert!(!report.measurement.cpus.is_empty());
//! let words = microhand::doctor::summary_paragraph(&report);
//! assert!(words.contains("stage_timeout_us = 3000"));
//! assert_eq!(report.exit_code() == 0, report.can_run);
//! ```

pub mod host;
pub mod probe;
pub mod verdict;

use anyhow::Context;
use microhand_runtime::process as shell;
use microhand_types::config::{Config, Pipeline, Watchdog};
use microhand_types::time::monotonic_ns;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, mpsc};
use std::time::Duration;
use verdict::{Figures, HostFacts, Level, Verdict};

/// Arguments of `microhand doctor`.
#[derive(clap::Args, Debug, Clone)]
pub struct DoctorArgs {
    /// Measurement time, s (above 0, at most 86400).
    #[arg(long, default_value_t = 10.0)]
    pub seconds: f64,
    /// Configuration file (default: the built-in config/microhand-a.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Service prefix whose iceoryx2 leftovers to look for (default: pipeline.service_prefix).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Also write the whole report as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// Longest measurement, s (a day).
pub const MAX_SECONDS: f64 = 86_400.0;
/// The probes' first grid point is this long after the last of them is ready, ns.
const START_DELAY_NS: u64 = 5_000_000;
/// A probe not ready this long after it was started, or not done this long after the end of the
/// measurement, is starved: moved to normal scheduling.
pub const STARVED_AFTER: Duration = Duration::from_secs(1);
/// A starved probe not done this long after it was moved is given up (reported from its
/// progress, left to end by itself).
pub const GIVE_UP_AFTER: Duration = Duration::from_secs(2);
/// How often the waiting thread looks at the stop flag and the clock.
const WAIT_STEP: Duration = Duration::from_millis(50);

/// Errors of the doctor. None of them leaves anything behind: the probe threads are stopped,
/// the CPU wake-up latency limit is released.
#[derive(Debug, thiserror::Error)]
pub enum DoctorError {
    /// The measurement time is not a number of seconds above 0 and at most [`MAX_SECONDS`].
    /// Nothing is measured.
    #[error("measurement time {0} s: must be a number of seconds above 0 and at most 86400")]
    Duration(f64),
    /// A probe's histogram could not be created. Nothing is measured.
    #[error(transparent)]
    Histogram(#[from] microhand_latency::LatencyError),
    /// A probe thread could not be started. The probes already running are stopped; nothing is
    /// reported.
    #[error("cannot start the probe thread for CPU {cpu}: {source}")]
    Spawn {
        /// The CPU.
        cpu: u32,
        /// The cause.
        source: std::io::Error,
    },
    /// A probe thread ended abnormally. Nothing is reported.
    #[error("the probe thread for CPU {cpu} failed")]
    Probe {
        /// The CPU.
        cpu: u32,
    },
}

/// The measurement time of `seconds`, checked.
pub fn duration_of(seconds: f64) -> Result<Duration, DoctorError> {
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= MAX_SECONDS) {
        return Err(DoctorError::Duration(seconds));
    }
    Duration::try_from_secs_f64(seconds).map_err(|_| DoctorError::Duration(seconds))
}

/// Measures this host for `cfg` during `duration` (stopped early when `stop` is set): the
/// figures of every probe and the host facts. The calling thread only waits; the probes run on
/// their own threads, and the process's memory is unlocked afterwards if it was not locked
/// before.
///
/// Never waits forever: a probe that is not scheduled at its priority (a busy task at or above
/// it holds its CPU) is moved to normal scheduling [`STARVED_AFTER`] after the end and reported
/// as starved; one that does not come back even then within [`GIVE_UP_AFTER`] is left behind
/// (it ends as soon as it runs) and reported from what it had published.
pub fn measure(
    cfg: &Config,
    duration: Duration,
    stop: &AtomicBool,
) -> Result<(Figures, HostFacts), DoctorError> {
    let secs = duration.as_secs_f64();
    if !(secs > 0.0 && secs <= MAX_SECONDS) {
        return Err(DoctorError::Duration(secs));
    }
    let mut host = host::read(&cfg.pipeline.service_prefix);
    let probes = probe::plan(cfg, &host.online_cpus);
    let hists = probes
        .iter()
        .map(|_| microhand_latency::new_histogram())
        .collect::<Result<Vec<_>, _>>()?;
    let locked_before = host::memory_locked();
    let hold = shell::hold_cpu_wakeup_latency(cfg);
    host.wakeup_latency_held = hold.is_some();
    host.cpu_dma_latency_during_us = host::cpu_dma_latency_us();
    let before = host::Counters::read();
    let nanos = u64::try_from(duration.as_nanos()).unwrap_or(u64::MAX);

    let shared_cfg = Arc::new(cfg.clone());
    let gate = Arc::new(probe::Gate::default());
    let halt = Arc::new(AtomicBool::new(false));
    let progress: Vec<Arc<probe::Progress>> = probes.iter().map(|_| Arc::default()).collect();
    let (tx, rx) = mpsc::channel::<(usize, probe::Outcome)>();
    let mut threads = Vec::with_capacity(probes.len());
    let mut failed = None;
    for (i, (p, hist)) in probes.iter().copied().zip(hists).enumerate() {
        let (cfg, gate, halt, prog, tx) = (
            Arc::clone(&shared_cfg),
            Arc::clone(&gate),
            Arc::clone(&halt),
            Arc::clone(&progress[i]),
            tx.clone(),
        );
        let spawned = std::thread::Builder::new()
            .name(format!("doctor-cpu{}", p.cpu))
            .spawn(move || {
                let o = probe::run(&cfg, p, &gate, hist, &halt, &prog);
                let _ = tx.send((i, o));
            });
        match spawned {
            Ok(j) => threads.push(j),
            Err(source) => {
                failed = Some(DoctorError::Spawn { cpu: p.cpu, source });
                break;
            }
        }
    }
    drop(tx);
    let window = if failed.is_some() {
        halt.store(true, Ordering::Relaxed);
        gate.abort();
        probe::Window {
            start_ns: 0,
            end_ns: 0,
        }
    } else {
        gate.open_when_ready(threads.len(), STARVED_AFTER, || {
            let start_ns = monotonic_ns() + START_DELAY_NS;
            probe::Window {
                start_ns,
                end_ns: start_ns.saturating_add(nanos),
            }
        })
    };
    let mut outcomes: Vec<Option<probe::Outcome>> = probes.iter().map(|_| None).collect();
    let starve_ns = window.end_ns.saturating_add(ns(STARVED_AFTER));
    let mut give_up_ns = u64::MAX;
    let mut starved = vec![false; probes.len()];
    while outcomes.iter().any(Option::is_none) {
        if stop.load(Ordering::Relaxed) {
            halt.store(true, Ordering::Relaxed);
        }
        let now = monotonic_ns();
        if now >= give_up_ns {
            break;
        }
        if now >= starve_ns && give_up_ns == u64::MAX {
            halt.store(true, Ordering::Relaxed);
            for (i, o) in outcomes.iter().enumerate() {
                if o.is_none() {
                    starved[i] = true;
                    probe::demote(progress[i].tid.load(Ordering::Relaxed), &host.online_cpus);
                }
            }
            give_up_ns = now.saturating_add(ns(GIVE_UP_AFTER));
        }
        match rx.recv_timeout(WAIT_STEP) {
            Ok((i, o)) => outcomes[i] = Some(o),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
    }
    let after = host::Counters::read();
    drop(hold);
    if cfg.pipeline.lock_memory && !locked_before {
        // SAFETY: munlockall has no preconditions; it undoes the probes' mlockall.
        unsafe {
            libc::munlockall();
        }
    }
    if let Some(e) = failed {
        return Err(e);
    }
    let now = monotonic_ns();
    let mut done = Vec::with_capacity(probes.len());
    for (i, o) in outcomes.into_iter().enumerate() {
        match o {
            Some(mut o) => {
                o.figures.starved = starved[i];
                done.push(o);
            }
            // Its thread ended without an outcome: it failed.
            None if threads[i].is_finished() => {
                return Err(DoctorError::Probe { cpu: probes[i].cpu });
            }
            None => done.push(probe::partial(cfg, probes[i], window, &progress[i], now)),
        }
    }
    // Threads still running are left to end by themselves (`halt` is set).
    drop(threads);

    let interrupted = done.iter().any(|o| o.interrupted);
    let mut silences = Vec::new();
    let mut dropped = 0;
    let mut cpus = Vec::with_capacity(done.len());
    for o in done {
        let mut f = o.figures;
        f.steal_percent = before.steal_percent(&after, f.cpu);
        f.device_irqs = before.device_irqs(&after, f.cpu);
        silences.extend(o.silences);
        dropped += o.silences_dropped;
        cpus.push(f);
    }
    silences.sort_by_key(|s| (s.from_ns, s.cpu));
    let seconds = cpus.iter().map(|c| c.seconds).fold(0.0, f64::max);
    let mut holds = verdict::merge_holds(
        &silences,
        u64::from(cfg.watchdog.stage_timeout_us) * 1_000,
        u64::from(cfg.watchdog.resume_after_cycles) * cfg.cycle_ns(),
        seconds,
    );
    if dropped > 0 {
        // Not kept, so not merged: counted as one hold each (the estimate errs high).
        holds.silences += dropped;
        holds.holds += dropped;
        holds.per_min = holds.holds as f64 * 60.0 / seconds.max(1e-9);
        holds.upper_95_per_min = None;
    }
    Ok((
        Figures {
            seconds,
            interrupted,
            cpus,
            holds,
            silences,
            silences_dropped: dropped,
            rt_tasks: before.rt_tasks(&after),
        },
        host,
    ))
}

fn ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// The whole report: what was asked, the host, the figures, the verdicts (`--json` writes it).
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Version of this program.
    pub version: String,
    /// The configuration file (None: the built-in one).
    pub config_file: Option<String>,
    /// The measurement time asked for, s.
    pub requested_s: f64,
    /// The configuration's `[pipeline]` section (with the prefix in force).
    pub pipeline: Pipeline,
    /// The configuration's `[watchdog]` section.
    pub watchdog: Watchdog,
    /// Host facts.
    pub host: HostFacts,
    /// The figures.
    pub measurement: Figures,
    /// One verdict per configuration value and host fact.
    pub verdicts: Vec<Verdict>,
    /// No verdict is [`Level::Fail`]: this configuration can run here.
    pub can_run: bool,
    /// [`summary_paragraph`].
    pub summary: String,
}

impl Report {
    /// The report of a measurement of `cfg` (read from `config_file`, None = built-in).
    pub fn new(
        cfg: &Config,
        config_file: Option<&Path>,
        requested: Duration,
        measurement: Figures,
        host: HostFacts,
    ) -> Self {
        let (verdicts, can_run) = verdict::assess(cfg, &measurement, &host);
        let mut r = Self {
            version: env!("CARGO_PKG_VERSION").to_string(),
            config_file: config_file.map(|p| p.display().to_string()),
            requested_s: requested.as_secs_f64(),
            pipeline: cfg.pipeline.clone(),
            watchdog: cfg.watchdog.clone(),
            host,
            measurement,
            verdicts,
            can_run,
            summary: String::new(),
        };
        r.summary = summary_paragraph(&r);
        r
    }

    /// The command's exit status: 0 = can run here, 1 = cannot.
    pub fn exit_code(&self) -> u8 {
        if self.can_run { 0 } else { 1 }
    }

    fn headline(&self) -> &'static str {
        if !self.can_run {
            "this configuration cannot run here"
        } else if self.verdicts.iter().any(|v| v.level == Level::Warn) {
            "this configuration can run here, with warnings"
        } else {
            "this configuration can run here"
        }
    }
}

/// The quick check for `microhand up` at start: [`measure`] for `duration` (1 s is enough to
/// catch a host that cannot run the configuration at all; longer says more), no signal
/// handling, and the [`Report`]. The caller warns with [`summary_paragraph`], and may refuse to
/// start when [`Report::can_run`] is false. Returns within `duration` plus [`STARVED_AFTER`]
/// twice (a probe that cannot start, then cannot finish) plus [`GIVE_UP_AFTER`] at worst.
pub fn quick_check(cfg: &Config, duration: Duration) -> Result<Report, DoctorError> {
    let stop = AtomicBool::new(false);
    let (figures, host) = measure(cfg, duration, &stop)?;
    Ok(Report::new(cfg, None, duration, figures, host))
}

/// One paragraph with the same words as the full report: the headline, the three watchdog
/// verdicts, and every other verdict that is not ok.
pub fn summary_paragraph(r: &Report) -> String {
    let always = [
        "measurement",
        "watchdog.stage_timeout_us",
        "watchdog.latch_after_ms",
        "watchdog.max_holds_per_min",
    ];
    let texts: Vec<&str> = r
        .verdicts
        .iter()
        .filter(|v| always.contains(&v.key.as_str()) || v.level != Level::Ok)
        .map(|v| v.text.as_str())
        .collect();
    let cpus: Vec<String> = r
        .measurement
        .cpus
        .iter()
        .map(|c| c.cpu.to_string())
        .collect();
    format!(
        "Host check over {:.1} s on CPUs [{}]{}: {}. {}.",
        r.measurement.seconds,
        cpus.join(", "),
        if r.host.preempt_rt {
            ", PREEMPT_RT"
        } else {
            ", not PREEMPT_RT"
        },
        r.headline(),
        texts.join("; ")
    )
}

fn list(v: &[u32]) -> String {
    let s: Vec<String> = v.iter().map(u32::to_string).collect();
    format!("[{}]", s.join(", "))
}

fn opt<T: ToString>(v: Option<T>, none: &str) -> String {
    v.map_or_else(|| none.to_string(), |x| x.to_string())
}

fn yes_no(b: Option<bool>) -> &'static str {
    match b {
        Some(true) => "yes",
        Some(false) => "no",
        None => "unknown",
    }
}

fn policy(c: &verdict::CpuFigures) -> String {
    if c.fifo {
        format!("FIFO {}", c.priority)
    } else if c.priority == 0 {
        "OTHER".to_string()
    } else {
        format!("OTHER (FIFO {} refused)", c.priority)
    }
}

/// The full report as text.
pub fn write_text(r: &Report, out: &mut dyn Write) -> std::io::Result<()> {
    let h = &r.host;
    let m = &r.measurement;
    let w = &r.watchdog;
    let timeout = verdict::duration_words(f64::from(w.stage_timeout_us) * 1e3);
    let latch = verdict::duration_words(f64::from(w.latch_after_ms) * 1e6);
    writeln!(
        out,
        "microhand doctor {}: {:.1} s at a {} µs cycle, config {}, prefix {:?}",
        r.version,
        m.seconds,
        r.pipeline.cycle_period_us,
        r.config_file.as_deref().unwrap_or("<built-in>"),
        r.pipeline.service_prefix
    )?;
    writeln!(out)?;
    writeln!(out, "host")?;
    writeln!(
        out,
        "  kernel       {} {} ({})",
        h.kernel_release,
        h.kernel_version,
        if h.preempt_rt {
            "PREEMPT_RT"
        } else {
            "not PREEMPT_RT"
        }
    )?;
    writeln!(
        out,
        "  CPUs         online {}, isolated {}, nohz_full {}, kernel parameters: {}",
        list(&h.online_cpus),
        list(&h.isolated_cpus),
        list(&h.nohz_full_cpus),
        if h.isolation_params.is_empty() {
            "none".to_string()
        } else {
            h.isolation_params.join(" ")
        }
    )?;
    writeln!(
        out,
        "  wake-up      /dev/cpu_dma_latency {} before, {} during the measurement ({})",
        h.cpu_dma_latency_before_us
            .map_or_else(|| "unknown".to_string(), verdict::dma_latency_words),
        h.cpu_dma_latency_during_us
            .map_or_else(|| "unknown".to_string(), verdict::dma_latency_words),
        if h.wakeup_latency_held {
            "pipeline.cpu_wakeup_latency_us held"
        } else {
            "not held"
        }
    )?;
    writeln!(
        out,
        "  RT throttle  {} µs of every {} µs",
        opt(h.rt_runtime_us, "unknown"),
        opt(h.rt_period_us, "unknown")
    )?;
    writeln!(
        out,
        "  limits       RLIMIT_MEMLOCK {}, RLIMIT_RTPRIO {}; CAP_IPC_LOCK {}, CAP_SYS_NICE {}",
        h.memlock_limit_bytes
            .map_or_else(|| "unlimited".to_string(), verdict::bytes_words),
        opt(h.rtprio_limit, "unlimited"),
        yes_no(h.cap_ipc_lock),
        yes_no(h.cap_sys_nice)
    )?;
    writeln!(
        out,
        "  /dev/shm     {} free; {} iceoryx2 files ({}, every prefix)",
        h.shm_free_bytes
            .map_or_else(|| "unknown".to_string(), verdict::bytes_words),
        h.shm_iceoryx2_files,
        verdict::bytes_words(h.shm_iceoryx2_bytes)
    )?;
    writeln!(
        out,
        "  prefix       {:?}: {} live nodes, {} dead nodes, {} services",
        r.pipeline.service_prefix,
        h.prefix_nodes_alive.len(),
        h.prefix_nodes_dead.len(),
        h.prefix_services.len()
    )?;
    for c in &h.online_cpus {
        let names: Vec<&str> = h
            .device_irqs
            .iter()
            .filter(|i| {
                if i.effective.is_empty() {
                    i.affinity.contains(c)
                } else {
                    i.effective.contains(c)
                }
            })
            .map(|i| i.name.as_str())
            .collect();
        writeln!(
            out,
            "  IRQs CPU {c:<3} {}",
            if names.is_empty() {
                "none".to_string()
            } else {
                names.join(", ")
            }
        )?;
    }
    writeln!(out)?;
    writeln!(
        out,
        "wake-up lateness (clock_nanosleep TIMER_ABSTIME every {} µs, as cyclictest)",
        r.pipeline.cycle_period_us
    )?;
    let tcol = format!(">={timeout}");
    let lcol = format!(">={latch}");
    let scol = format!("silent>={timeout}");
    writeln!(
        out,
        "{:>4} {:<14} {:<22} {:>9} {:>8} {:>8} {:>9} {:>9} {:>7} {:>7} {:>8} {:>12} {:>10} {:>7}",
        "CPU",
        "role",
        "policy",
        "wake-ups",
        "p50 µs",
        "p99 µs",
        "p99.99 µs",
        "max µs",
        ">=cycle",
        tcol,
        lcol,
        scol,
        "longest ms",
        "steal %"
    )?;
    for c in &m.cpus {
        writeln!(
            out,
            "{:>4} {:<14} {:<22} {:>9} {:>8.1} {:>8.1} {:>9.1} {:>9.1} {:>7} {:>7} {:>8} {:>12} {:>10.2} {:>7}",
            c.cpu,
            format!(
                "{}{}{}",
                c.role.word(),
                if c.pinned { "" } else { " unpinned" },
                if c.starved { " STARVED" } else { "" }
            ),
            policy(c),
            c.wakeups,
            c.p50_us,
            c.p99_us,
            c.p99_99_us,
            c.max_us,
            c.late_at_or_above_cycle,
            c.late_at_or_above_stage_timeout,
            c.late_at_or_above_latch,
            c.silences_at_or_above_stage_timeout,
            c.longest_silence_us / 1e3,
            c.steal_percent
                .map_or_else(|| "-".to_string(), |s| format!("{s:.2}"))
        )?;
    }
    writeln!(
        out,
        "holds: {} silences of {timeout} or more, {} holds in {:.1} s: about {:.1} a minute{}",
        m.holds.silences,
        m.holds.holds,
        m.seconds,
        m.holds.per_min,
        m.holds
            .worst_minute
            .map_or_else(String::new, |w| format!(" (worst minute: {w})"))
    )?;
    writeln!(out)?;
    writeln!(out, "verdict")?;
    for v in &r.verdicts {
        writeln!(out, "  {:<5} {}", v.level.word(), v.text)?;
    }
    writeln!(out)?;
    writeln!(out, "result: {} (exit {})", r.headline(), r.exit_code())?;
    Ok(())
}

/// Runs `microhand doctor`: measures, prints the report, writes `--json`. Returns the exit
/// status (0 can run, 1 cannot; errors are 2, from the caller).
pub fn run(args: &DoctorArgs, cfg: &Config, out: &mut dyn Write) -> anyhow::Result<u8> {
    let duration = duration_of(args.seconds)?;
    let stop = shell::termination_flag()?;
    writeln!(
        out,
        "measuring wake-up latency for {:.1} s (Ctrl-C stops early) ...",
        duration.as_secs_f64()
    )?;
    out.flush()?;
    let (figures, host) = measure(cfg, duration, &stop)?;
    let report = Report::new(cfg, args.config.as_deref(), duration, figures, host);
    write_text(&report, out)?;
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text).with_context(|| format!("write {}", path.display()))?;
    }
    Ok(report.exit_code())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measurement_times_are_checked() {
        assert!(duration_of(10.0).is_ok());
        assert!(duration_of(0.5).is_ok());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 86_401.0] {
            let e = duration_of(bad).unwrap_err();
            assert!(matches!(e, DoctorError::Duration(_)), "{bad}");
            assert!(e.to_string().contains("at most 86400"));
        }
    }

    #[test]
    fn the_paragraph_has_the_verdicts_words() {
        let cfg = Config::default_description().unwrap();
        let cpu = verdict::CpuFigures {
            cpu: 0,
            seconds: 10.0,
            cycles: 10_000,
            wakeups: 10_000,
            longest_silence_us: 1_200.0,
            ..verdict::CpuFigures::default()
        };
        let figures = Figures {
            seconds: 10.0,
            cpus: vec![cpu],
            holds: verdict::merge_holds(&[], 3_000_000, 3_000_000, 10.0),
            ..Figures::default()
        };
        let r = Report::new(
            &cfg,
            None,
            Duration::from_secs(10),
            figures,
            HostFacts::default(),
        );
        let p = summary_paragraph(&r);
        assert!(p.starts_with("Host check over 10.0 s on CPUs [0], not PREEMPT_RT: this configuration can run here, with warnings."), "{p}");
        for v in &r.verdicts {
            if v.key.starts_with("watchdog.") || v.level != Level::Ok {
                assert!(p.contains(&v.text), "{p} lacks {}", v.text);
            }
        }
        let mut text = Vec::new();
        write_text(&r, &mut text).unwrap();
        let text = String::from_utf8(text).unwrap();
        assert!(text.contains("result: this configuration can run here, with warnings (exit 0)"));
        assert_eq!(r.summary, p);
    }
}
