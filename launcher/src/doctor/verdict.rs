//! The verdict of `microhand doctor`: a pure function of the measured figures, the host facts
//! and the configuration ([`assess`]), and the hold estimate it rests on ([`merge_holds`]).
//!
//! The model. A pipeline stage publishes once per cycle, right after its wake-up; the watchdog
//! sees its output age grow until the next one. So a probe thread's *silence*, the time between
//! two consecutive wake-ups (one cycle plus the second wake-up's lateness; before the first one,
//! from the start), is the largest output age a stage on that CPU would show. A silence of `watchdog.stage_timeout_us` or more is a hold;
//! the hold lasts until the silence ends plus `watchdog.resume_after_cycles` cycles, so silences
//! (on any CPU) that fall into one hold count once. A silence of `watchdog.latch_after_ms` or more
//! latches the e-stop, and so do more than `watchdog.max_holds_per_min` holds within a minute.
//! Every comparison is "at or above": a tie counts against the host.
//!
//! ```
//! use microhand::doctor::verdict::{merge_holds, Silence};
//! let s = |from_ns, to_ns| Silence { cpu: 0, from_ns, to_ns, late_ns: 0 };
//! // 3 ms timeout, resume after 3 cycles of 1 ms. Back-to-back silences are one hold ...
//! let h = merge_holds(&[s(0, 4_000_000), s(4_000_000, 8_000_000)], 3_000_000, 3_000_000, 60.0);
//! assert_eq!(h.holds, 1);
//! // ... a silence that starts after motion resumed (at 7 ms) is another.
//! let h = merge_holds(&[s(0, 4_000_000), s(5_000_000, 9_000_000)], 3_000_000, 3_000_000, 60.0);
//! assert_eq!(h.holds, 2);
//! ```

use microhand_types::config::Config;
use serde::Serialize;

/// Which of the pipeline's CPU sets a probed CPU belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Role {
    /// `pipeline.chain_cpus` (or any CPU, when the chain is not pinned).
    #[default]
    Chain,
    /// `pipeline.support_cpus` only.
    Support,
    /// Both sets (probed at the chain's priority, the higher one).
    ChainAndSupport,
}

impl Role {
    /// The word for it in the report.
    pub fn word(self) -> &'static str {
        match self {
            Self::Chain => "chain",
            Self::Support => "support",
            Self::ChainAndSupport => "chain+support",
        }
    }
}

/// Device interrupts handled on one CPU during the measurement.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct IrqCount {
    /// IRQ number.
    pub irq: u32,
    /// Its name in `/proc/interrupts` (the device).
    pub name: String,
    /// Interrupts handled on this CPU during the measurement.
    pub count: u64,
}

/// One bucket of the lateness histogram.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Bucket {
    /// Upper bound of the bucket (the previous bucket's bound is the lower one), µs.
    pub up_to_us: f64,
    /// Wake-ups in the bucket.
    pub count: u64,
}

/// What one probe thread measured on one CPU.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct CpuFigures {
    /// The CPU.
    pub cpu: u32,
    /// Which CPU set it belongs to.
    pub role: Role,
    /// The SCHED_FIFO priority asked for (0 = normal scheduling by configuration).
    pub priority: u32,
    /// SCHED_FIFO was granted (false also when the priority is 0).
    pub fifo: bool,
    /// Why SCHED_FIFO was refused, if it was.
    pub fifo_error: Option<String>,
    /// The probe was not scheduled at its priority when the measurement ended (a task at or
    /// above it held the CPU): it was moved to normal scheduling to end it.
    pub starved: bool,
    /// It did not come back even then: the figures are what it had published (percentiles and
    /// histogram unknown), with the silence still going on when the report was made.
    pub partial: bool,
    /// The thread ran pinned to this CPU.
    pub pinned: bool,
    /// Why pinning was refused, if it was (the thread then ran unpinned).
    pub pin_error: Option<String>,
    /// Why mlockall was refused, if it was asked for and refused.
    pub mlock_error: Option<String>,
    /// Measured time: the cycles of the grid from the start to the end, s.
    pub seconds: f64,
    /// Cycles of the grid in that time (`wakeups + skipped_cycles`).
    pub cycles: u64,
    /// Wake-ups measured.
    pub wakeups: u64,
    /// Cycles skipped because a wake-up came after the next cycle's time (as cyclictest does).
    pub skipped_cycles: u64,
    /// Median wake-up lateness, µs.
    pub p50_us: f64,
    /// 99th percentile lateness, µs.
    pub p99_us: f64,
    /// 99.99th percentile lateness, µs.
    pub p99_99_us: f64,
    /// Largest lateness (exact), µs.
    pub max_us: f64,
    /// Wake-ups at least one cycle late.
    pub late_at_or_above_cycle: u64,
    /// Wake-ups at least `watchdog.stage_timeout_us` late.
    pub late_at_or_above_stage_timeout: u64,
    /// Wake-ups at least `watchdog.latch_after_ms` late.
    pub late_at_or_above_latch: u64,
    /// Silences (time between consecutive wake-ups) of at least `watchdog.stage_timeout_us`.
    pub silences_at_or_above_stage_timeout: u64,
    /// Silences of at least `watchdog.latch_after_ms`.
    pub silences_at_or_above_latch: u64,
    /// The longest silence, µs.
    pub longest_silence_us: f64,
    /// Share of this CPU's time the hypervisor took (steal) during the measurement, %.
    pub steal_percent: Option<f64>,
    /// Device interrupts handled on this CPU during the measurement (those that fired).
    pub device_irqs: Vec<IrqCount>,
    /// Lateness histogram, logarithmic buckets from 1 µs.
    pub histogram: Vec<Bucket>,
}

/// One silence of at least `watchdog.stage_timeout_us` on one CPU: from one wake-up to the
/// next, ns since the start of the measurement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Silence {
    /// The CPU.
    pub cpu: u32,
    /// The wake-up before the silence, ns since the start.
    pub from_ns: u64,
    /// The wake-up that ended it, ns since the start.
    pub to_ns: u64,
    /// Lateness of that wake-up, ns.
    pub late_ns: u64,
}

/// The holds a running pipeline would have had during the measurement.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Holds {
    /// Silences of at least the stage timeout, every CPU.
    pub silences: u64,
    /// Holds: the silences merged where one hold would cover them.
    pub holds: u64,
    /// Holds per minute: `holds` over the measured time.
    pub per_min: f64,
    /// With no hold seen: the rate below which the true one lies with 95 % confidence
    /// (3 / measured time, the rule of three), per minute.
    pub upper_95_per_min: Option<f64>,
    /// The most holds that started within any 60 s of the measurement (None: shorter than 60 s).
    pub worst_minute: Option<u64>,
}

/// A real-time thread of another process during the measurement.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RtTask {
    /// Its process.
    pub pid: u32,
    /// The thread.
    pub tid: u32,
    /// The thread's name.
    pub comm: String,
    /// FIFO, RR or DEADLINE.
    pub policy: String,
    /// Its real-time priority.
    pub priority: u32,
    /// The CPU it last ran on.
    pub cpu: u32,
    /// Share of one CPU it used during the measurement, %.
    pub cpu_percent: f64,
}

/// Everything measured, as the verdict reads it.
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct Figures {
    /// Measured time, s (the longest of the probes).
    pub seconds: f64,
    /// The measurement was stopped early (SIGINT or SIGTERM).
    pub interrupted: bool,
    /// One entry per probed CPU.
    pub cpus: Vec<CpuFigures>,
    /// The hold estimate.
    pub holds: Holds,
    /// The silences of at least the stage timeout, by start (at most the first 100 000).
    pub silences: Vec<Silence>,
    /// Silences not kept in `silences` (counted in `holds.silences` and in the per-CPU counts).
    pub silences_dropped: u64,
    /// Real-time threads of other processes (not kernel threads) during the measurement.
    pub rt_tasks: Vec<RtTask>,
}

/// A device interrupt and where the kernel may deliver it.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize)]
pub struct IrqFact {
    /// IRQ number.
    pub irq: u32,
    /// Device name (`/proc/interrupts`).
    pub name: String,
    /// `/proc/irq/N/smp_affinity_list`.
    pub affinity: Vec<u32>,
    /// `/proc/irq/N/effective_affinity_list` (empty when the kernel does not say).
    pub effective: Vec<u32>,
}

/// Facts about the host, read before the measurement (None = could not be read).
#[derive(Debug, Clone, PartialEq, Default, Serialize)]
pub struct HostFacts {
    /// `uname -r`.
    pub kernel_release: String,
    /// `uname -v`.
    pub kernel_version: String,
    /// A PREEMPT_RT kernel (`/sys/kernel/realtime` = 1, or PREEMPT_RT in `uname -v`).
    pub preempt_rt: bool,
    /// Online CPUs.
    pub online_cpus: Vec<u32>,
    /// `/sys/devices/system/cpu/isolated` (isolcpus).
    pub isolated_cpus: Vec<u32>,
    /// `/sys/devices/system/cpu/nohz_full`.
    pub nohz_full_cpus: Vec<u32>,
    /// The kernel command line's isolation parameters (isolcpus, nohz_full, rcu_nocbs,
    /// irqaffinity).
    pub isolation_params: Vec<String>,
    /// The system's CPU wake-up latency limit before the measurement (`/dev/cpu_dma_latency`),
    /// µs (2 000 000 000 = none).
    pub cpu_dma_latency_before_us: Option<i64>,
    /// The limit during the measurement, µs.
    pub cpu_dma_latency_during_us: Option<i64>,
    /// `pipeline.cpu_wakeup_latency_us` was held for the measurement, as `microhand up` does.
    pub wakeup_latency_held: bool,
    /// `/proc/sys/kernel/sched_rt_runtime_us` (-1 = no real-time throttling).
    pub rt_runtime_us: Option<i64>,
    /// `/proc/sys/kernel/sched_rt_period_us`.
    pub rt_period_us: Option<i64>,
    /// RLIMIT_MEMLOCK soft limit, bytes (None: unlimited).
    pub memlock_limit_bytes: Option<u64>,
    /// RLIMIT_RTPRIO soft limit (None: unlimited).
    pub rtprio_limit: Option<u64>,
    /// The process holds CAP_IPC_LOCK (mlockall beyond RLIMIT_MEMLOCK).
    pub cap_ipc_lock: Option<bool>,
    /// The process holds CAP_SYS_NICE (SCHED_FIFO beyond RLIMIT_RTPRIO).
    pub cap_sys_nice: Option<bool>,
    /// Free space in `/dev/shm`, bytes.
    pub shm_free_bytes: Option<u64>,
    /// iceoryx2 files in `/dev/shm` (every prefix).
    pub shm_iceoryx2_files: u64,
    /// Their size, bytes.
    pub shm_iceoryx2_bytes: u64,
    /// Live iceoryx2 nodes of this prefix.
    pub prefix_nodes_alive: Vec<String>,
    /// Dead iceoryx2 nodes of this prefix (a killed run).
    pub prefix_nodes_dead: Vec<String>,
    /// iceoryx2 services of this prefix.
    pub prefix_services: Vec<String>,
    /// Device interrupts and their affinity.
    pub device_irqs: Vec<IrqFact>,
}

/// How a configuration value fares on this host.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Level {
    /// Fine.
    Ok,
    /// It runs, with a cost or a risk said in the text.
    Warn,
    /// This configuration cannot run here (exit status 1).
    Fail,
}

impl Level {
    /// The word for it in the report.
    pub fn word(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Warn => "warn",
            Self::Fail => "FAIL",
        }
    }
}

/// The verdict on one configuration value or host fact.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Verdict {
    /// Dotted config key (`watchdog.stage_timeout_us`) or `host.*` / `measurement`.
    pub key: String,
    /// The level.
    pub level: Level,
    /// Plain words, starting with the short key and its value.
    pub text: String,
}

/// Holds from the silences of at least `stage_timeout_ns` (any order, any CPU): a hold starts
/// when a stage's output reaches the timeout (`from + stage_timeout`) and ends `resume_ns` after
/// the silence ends; holds that overlap count once. `seconds`: the measured time.
pub fn merge_holds(
    silences: &[Silence],
    stage_timeout_ns: u64,
    resume_ns: u64,
    seconds: f64,
) -> Holds {
    let mut spans: Vec<(u64, u64)> = silences
        .iter()
        .map(|s| {
            (
                s.from_ns.saturating_add(stage_timeout_ns),
                s.to_ns.saturating_add(resume_ns),
            )
        })
        .collect();
    spans.sort_unstable();
    let mut starts: Vec<u64> = Vec::new();
    let mut end = 0u64;
    for (from, to) in spans {
        if starts.is_empty() || from > end {
            starts.push(from);
            end = to;
        } else {
            end = end.max(to);
        }
    }
    let holds = starts.len() as u64;
    let minute_ns = 60_000_000_000u64;
    let worst_minute = (seconds >= 60.0).then(|| {
        let mut worst = 0usize;
        let mut lo = 0usize;
        for hi in 0..starts.len() {
            while starts[hi] - starts[lo] >= minute_ns {
                lo += 1;
            }
            worst = worst.max(hi - lo + 1);
        }
        worst as u64
    });
    let per_min = if seconds > 0.0 {
        holds as f64 * 60.0 / seconds
    } else {
        0.0
    };
    Holds {
        silences: silences.len() as u64,
        holds,
        per_min,
        upper_95_per_min: (holds == 0 && seconds > 0.0).then(|| 3.0 * 60.0 / seconds),
        worst_minute,
    }
}

/// A duration in the report's words: "850 µs", "3 ms", "9.1 ms", "3.2 s".
pub fn duration_words(ns: f64) -> String {
    if ns >= 1e9 {
        seconds_words(ns / 1e9)
    } else if ns >= 1e6 {
        let ms = format!("{:.1}", ns / 1e6);
        format!("{} ms", ms.strip_suffix(".0").unwrap_or(&ms))
    } else {
        format!("{:.0} µs", ns / 1e3)
    }
}

/// A rate in the report's words: "42", "0.5".
fn rate_words(r: f64) -> String {
    if r >= 10.0 || r == 0.0 {
        format!("{r:.0}")
    } else {
        format!("{r:.1}")
    }
}

fn seconds_words(s: f64) -> String {
    let t = format!("{s:.1}");
    format!("{} s", t.strip_suffix(".0").unwrap_or(&t))
}

fn cpu_list(cpus: &[u32]) -> String {
    let v: Vec<String> = cpus.iter().map(u32::to_string).collect();
    format!("[{}]", v.join(", "))
}

/// "4 on CPU 0, 3 on CPU 1" (every probed CPU, zeros included).
fn per_cpu(cpus: &[CpuFigures], count: impl Fn(&CpuFigures) -> u64) -> String {
    let v: Vec<String> = cpus
        .iter()
        .map(|c| format!("{} on CPU {}", count(c), c.cpu))
        .collect();
    v.join(", ")
}

/// The verdicts, in report order, and whether the configuration can run here (no
/// [`Level::Fail`]). Pure: no IO, no clock.
pub fn assess(cfg: &Config, m: &Figures, host: &HostFacts) -> (Vec<Verdict>, bool) {
    let mut v = Vec::new();
    let mut add = |key: &str, level: Level, text: String| {
        v.push(Verdict {
            key: key.to_string(),
            level,
            text,
        })
    };
    let p = &cfg.pipeline;
    let w = &cfg.watchdog;
    let cycle_ns = cfg.cycle_ns() as f64;
    let timeout_ns = f64::from(w.stage_timeout_us) * 1e3;
    let latch_ns = f64::from(w.latch_after_ms) * 1e6;
    let secs = seconds_words(m.seconds);

    let unmeasured: Vec<u32> = m
        .cpus
        .iter()
        .filter(|c| c.wakeups == 0)
        .map(|c| c.cpu)
        .collect();
    if m.cpus.is_empty() || !unmeasured.is_empty() {
        add(
            "measurement",
            Level::Fail,
            format!(
                "no wake-up measured on CPUs {}{}: this host cannot be judged",
                cpu_list(&unmeasured),
                if m.interrupted { " (interrupted)" } else { "" }
            ),
        );
    } else if m.interrupted {
        add(
            "measurement",
            Level::Warn,
            format!("interrupted after {secs}: the figures cover that time only"),
        );
    }
    for c in m.cpus.iter().filter(|c| c.starved) {
        add(
            "measurement",
            Level::Fail,
            format!(
                "the probe on CPU {} ({}) was not scheduled at its priority at the end of the measurement{}: a busy task at or above that priority holds the CPU{}; the pipeline's processes there would stall the same way",
                c.cpu,
                if c.fifo {
                    format!("SCHED_FIFO {}", c.priority)
                } else {
                    "normal scheduling".to_string()
                },
                if c.partial {
                    format!(
                        " and did not come back at normal scheduling either (silent for {})",
                        duration_words(c.longest_silence_us * 1e3)
                    )
                } else {
                    String::new()
                },
                if m.rt_tasks.iter().any(|t| t.cpu_percent >= RT_BUSY_PERCENT) {
                    " (see the real-time threads of other processes)"
                } else {
                    ""
                }
            ),
        );
    }

    // pipeline.cycle_period_us: wake-ups a whole cycle late delay that cycle's frames.
    let late_cycles: u64 = m.cpus.iter().map(|c| c.late_at_or_above_cycle).sum();
    let worst_tail = m.cpus.iter().map(|c| c.p99_99_us).fold(0.0, f64::max);
    let head = format!("cycle_period_us = {}", p.cycle_period_us);
    if late_cycles == 0 {
        add(
            "pipeline.cycle_period_us",
            Level::Ok,
            format!(
                "{head}: every wake-up within one cycle (p99.99 lateness up to {}, {:.0} % of the cycle)",
                duration_words(worst_tail * 1e3),
                worst_tail * 1e3 / cycle_ns * 100.0
            ),
        );
    } else {
        add(
            "pipeline.cycle_period_us",
            Level::Warn,
            format!(
                "{head}: {late_cycles} wake-ups in {secs} were a cycle or more late ({}; about {} a minute: those cycles' frames leave late); p99.99 lateness up to {}",
                per_cpu(&m.cpus, |c| c.late_at_or_above_cycle),
                rate_words(late_cycles as f64 * 60.0 / m.seconds.max(1e-9)),
                duration_words(worst_tail * 1e3)
            ),
        );
    }

    // watchdog.stage_timeout_us: the holds.
    let h = &m.holds;
    let timeout = duration_words(timeout_ns);
    let longest = m
        .cpus
        .iter()
        .max_by(|a, b| a.longest_silence_us.total_cmp(&b.longest_silence_us));
    let longest_words = longest.map_or_else(
        || "none".to_string(),
        |c| {
            format!(
                "{} on CPU {}",
                duration_words(c.longest_silence_us * 1e3),
                c.cpu
            )
        },
    );
    let head = format!("stage_timeout_us = {}", w.stage_timeout_us);
    if h.holds == 0 {
        add(
            "watchdog.stage_timeout_us",
            Level::Ok,
            format!(
                "{head}: no hold expected: no thread was silent for {timeout} in {secs} (longest silence {longest_words}){}",
                h.upper_95_per_min.map_or_else(String::new, |u| format!(
                    ", so fewer than {} holds a minute with 95 % confidence",
                    rate_words(u)
                ))
            ),
        );
    } else {
        add(
            "watchdog.stage_timeout_us",
            Level::Warn,
            format!(
                "{head}: about {} holds a minute on this host ({} in {secs}; silent for {timeout} or more: {}; woken {timeout} or more late: {})",
                rate_words(h.per_min),
                h.holds,
                per_cpu(&m.cpus, |c| c.silences_at_or_above_stage_timeout),
                per_cpu(&m.cpus, |c| c.late_at_or_above_stage_timeout),
            ),
        );
    }

    // watchdog.latch_after_ms: a stall that long latches the e-stop.
    let head = format!("latch_after_ms = {}", w.latch_after_ms);
    let latches: u64 = m.cpus.iter().map(|c| c.silences_at_or_above_latch).sum();
    let max_late = m.cpus.iter().map(|c| c.max_us).fold(0.0, f64::max);
    match longest {
        Some(c) if latches > 0 => add(
            "watchdog.latch_after_ms",
            Level::Fail,
            format!(
                "{head}: reached: a thread on CPU {} was silent for {} ({latches} silences of {} or more in {secs}: {}): the watchdog would latch an e-stop on this host",
                c.cpu,
                duration_words(c.longest_silence_us * 1e3),
                duration_words(latch_ns),
                per_cpu(&m.cpus, |c| c.silences_at_or_above_latch)
            ),
        ),
        Some(c) if c.longest_silence_us * 1e3 * 2.0 >= latch_ns => add(
            "watchdog.latch_after_ms",
            Level::Warn,
            format!(
                "{head}: above every stall seen in {secs}, but by less than a factor of two (longest silence {longest_words}, largest lateness {})",
                duration_words(max_late * 1e3)
            ),
        ),
        Some(_) => add(
            "watchdog.latch_after_ms",
            Level::Ok,
            format!(
                "{head}: above every stall seen in {secs} (longest silence {longest_words}, largest lateness {})",
                duration_words(max_late * 1e3)
            ),
        ),
        None => {}
    }

    // watchdog.max_holds_per_min: the hold budget.
    let head = format!("max_holds_per_min = {}", w.max_holds_per_min);
    let budget = f64::from(w.max_holds_per_min);
    let worst = h.worst_minute.unwrap_or(0);
    if h.per_min > budget || worst > u64::from(w.max_holds_per_min) {
        add(
            "watchdog.max_holds_per_min",
            Level::Fail,
            format!(
                "{head}: exceeded: about {} holds a minute expected on this host ({} in {secs}{}): the watchdog would latch an e-stop after about {} of running",
                rate_words(h.per_min),
                h.holds,
                h.worst_minute
                    .map_or_else(String::new, |w| format!("; worst minute: {w}")),
                seconds_words(budget / h.per_min.max(1e-9) * 60.0)
            ),
        );
    } else if h.holds == 0 {
        match h.upper_95_per_min {
            // Not a risk seen, a limit of a short check (the quick check at start is 1 s).
            Some(u) if u > budget => add(
                "watchdog.max_holds_per_min",
                Level::Ok,
                format!(
                    "{head}: no hold in {secs}, too short to tell: the rate is below {} a minute with 95 % confidence; measure longer (--seconds {:.0} or more)",
                    rate_words(u),
                    (180.0 / budget).ceil()
                ),
            ),
            _ => add(
                "watchdog.max_holds_per_min",
                Level::Ok,
                format!("{head}: no hold expected, within the budget"),
            ),
        }
    } else if h.per_min * 2.0 > budget {
        add(
            "watchdog.max_holds_per_min",
            Level::Warn,
            format!(
                "{head}: about {} holds a minute expected ({} in {secs}): within the budget but close; a worse minute latches an e-stop",
                rate_words(h.per_min),
                h.holds
            ),
        );
    } else {
        add(
            "watchdog.max_holds_per_min",
            Level::Ok,
            format!(
                "{head}: about {} holds a minute expected ({} in {secs}), well within the budget",
                rate_words(h.per_min),
                h.holds
            ),
        );
    }

    // pipeline.realtime_priority.
    let head = format!("realtime_priority = {}", p.realtime_priority);
    let refused: Vec<&CpuFigures> = m.cpus.iter().filter(|c| c.fifo_error.is_some()).collect();
    if p.realtime_priority == 0 {
        add(
            "pipeline.realtime_priority",
            Level::Warn,
            format!(
                "{head}: normal scheduling by configuration: every other process competes with the pipeline"
            ),
        );
    } else if let Some(first) = refused.first() {
        let cpus: Vec<u32> = refused.iter().map(|c| c.cpu).collect();
        add(
            "pipeline.realtime_priority",
            Level::Warn,
            format!(
                "{head}: SCHED_FIFO refused on CPUs {} ({}): measured at normal scheduling, as the pipeline would run (RLIMIT_RTPRIO {}, CAP_SYS_NICE {})",
                cpu_list(&cpus),
                first.fifo_error.as_deref().unwrap_or("refused"),
                host.rtprio_limit
                    .map_or_else(|| "unlimited".to_string(), |l| l.to_string()),
                yes_no(host.cap_sys_nice)
            ),
        );
    } else {
        let v: Vec<String> = m
            .cpus
            .iter()
            .map(|c| format!("{} on CPU {}", c.priority, c.cpu))
            .collect();
        add(
            "pipeline.realtime_priority",
            Level::Ok,
            format!("{head}: SCHED_FIFO granted ({})", v.join(", ")),
        );
    }

    // pipeline.lock_memory.
    let head = format!("lock_memory = {}", p.lock_memory);
    if !p.lock_memory {
        add(
            "pipeline.lock_memory",
            Level::Warn,
            format!("{head}: memory not locked: a page fault may stall a cycle"),
        );
    } else if let Some(e) = m.cpus.iter().find_map(|c| c.mlock_error.as_deref()) {
        add(
            "pipeline.lock_memory",
            Level::Warn,
            format!(
                "{head}: mlockall refused ({e}): a page fault may stall a cycle (RLIMIT_MEMLOCK {}, CAP_IPC_LOCK {})",
                host.memlock_limit_bytes
                    .map_or_else(|| "unlimited".to_string(), bytes_words),
                yes_no(host.cap_ipc_lock)
            ),
        );
    } else {
        add(
            "pipeline.lock_memory",
            Level::Ok,
            format!("{head}: mlockall granted"),
        );
    }

    // pipeline.cpu_wakeup_latency_us.
    let head = format!("cpu_wakeup_latency_us = {}", p.cpu_wakeup_latency_us);
    let before = host
        .cpu_dma_latency_before_us
        .map_or_else(|| "unknown".to_string(), dma_latency_words);
    if p.cpu_wakeup_latency_us < 0 {
        add(
            "pipeline.cpu_wakeup_latency_us",
            Level::Ok,
            format!("{head}: the system's setting is used ({before})"),
        );
    } else if host.wakeup_latency_held {
        add(
            "pipeline.cpu_wakeup_latency_us",
            Level::Ok,
            format!(
                "{head}: held for the measurement as `microhand up` holds it (the system's setting before: {before})"
            ),
        );
    } else {
        add(
            "pipeline.cpu_wakeup_latency_us",
            Level::Warn,
            format!(
                "{head}: /dev/cpu_dma_latency refused: idle CPUs may halt, adding wake-up latency (the system's setting: {before})"
            ),
        );
    }

    // pipeline.chain_cpus: pinning, isolation, interrupts.
    let head = format!("chain_cpus = {}", cpu_list(&p.chain_cpus));
    if p.chain_cpus.is_empty() {
        add(
            "pipeline.chain_cpus",
            Level::Warn,
            format!(
                "{head}: not pinned: the chain's stages may migrate and meet every other process"
            ),
        );
    } else {
        let mut notes = Vec::new();
        let chain: Vec<&CpuFigures> = m
            .cpus
            .iter()
            .filter(|c| p.chain_cpus.contains(&c.cpu))
            .collect();
        for c in &chain {
            if let Some(e) = &c.pin_error {
                notes.push(format!(
                    "pinning to CPU {} refused ({e}): the pipeline would run unpinned",
                    c.cpu
                ));
            }
        }
        let shielded = |c: &u32| host.isolated_cpus.contains(c) || host.nohz_full_cpus.contains(c);
        let open: Vec<u32> = p
            .chain_cpus
            .iter()
            .copied()
            .filter(|c| !shielded(c))
            .collect();
        if !open.is_empty() {
            notes.push(format!(
                "CPUs {} not isolated (isolcpus or nohz_full): other processes and the scheduler tick share them",
                cpu_list(&open)
            ));
        }
        for c in &chain {
            if !c.device_irqs.is_empty() {
                let v: Vec<String> = c
                    .device_irqs
                    .iter()
                    .map(|i| format!("{} {}", i.name, i.count))
                    .collect();
                notes.push(format!(
                    "device interrupts on CPU {} during the measurement: {}",
                    c.cpu,
                    v.join(", ")
                ));
            }
        }
        let movable: Vec<String> = host
            .device_irqs
            .iter()
            .filter(|i| {
                let eff = if i.effective.is_empty() {
                    &i.affinity
                } else {
                    &i.effective
                };
                eff.iter().any(|c| p.chain_cpus.contains(c))
            })
            .map(|i| i.name.clone())
            .collect();
        if !movable.is_empty() {
            notes.push(format!(
                "{} device interrupts may be delivered there ({})",
                movable.len(),
                movable.join(", ")
            ));
        }
        if notes.is_empty() {
            add(
                "pipeline.chain_cpus",
                Level::Ok,
                format!("{head}: pinned, isolated, no device interrupt there"),
            );
        } else {
            add(
                "pipeline.chain_cpus",
                Level::Warn,
                format!("{head}: {}", notes.join("; ")),
            );
        }
    }

    // pipeline.support_cpus: pinning.
    let head = format!("support_cpus = {}", cpu_list(&p.support_cpus));
    let support_refused: Vec<String> = m
        .cpus
        .iter()
        .filter(|c| p.support_cpus.contains(&c.cpu) && !p.chain_cpus.contains(&c.cpu))
        .filter_map(|c| {
            c.pin_error
                .as_ref()
                .map(|e| format!("pinning to CPU {} refused ({e})", c.cpu))
        })
        .collect();
    if !support_refused.is_empty() {
        add(
            "pipeline.support_cpus",
            Level::Warn,
            format!(
                "{head}: {}: the drive simulators and the watchdog would run unpinned",
                support_refused.join("; ")
            ),
        );
    } else if p.support_cpus.is_empty() && !p.chain_cpus.is_empty() {
        add(
            "pipeline.support_cpus",
            Level::Warn,
            format!(
                "{head}: not pinned: the drive simulators and the watchdog may run on the chain's CPUs"
            ),
        );
    } else {
        add(
            "pipeline.support_cpus",
            Level::Ok,
            format!(
                "{head}: {}",
                if p.support_cpus.is_empty() {
                    "not pinned (nor is the chain)"
                } else {
                    "pinned"
                }
            ),
        );
    }

    // pipeline.service_prefix: a running pipeline or leftovers.
    let head = format!("service_prefix = {:?}", p.service_prefix);
    if !host.prefix_nodes_alive.is_empty() {
        add(
            "pipeline.service_prefix",
            Level::Warn,
            format!(
                "{head}: {} live nodes: a pipeline of this prefix is running; it shared the CPUs with this measurement, and `microhand up` with this prefix would meet it",
                host.prefix_nodes_alive.len()
            ),
        );
    } else if !host.prefix_nodes_dead.is_empty() || !host.prefix_services.is_empty() {
        add(
            "pipeline.service_prefix",
            Level::Warn,
            format!(
                "{head}: leftovers of an earlier run: {} dead nodes, {} services in shared memory (`microhand up` removes the dead nodes' resources at start)",
                host.prefix_nodes_dead.len(),
                host.prefix_services.len()
            ),
        );
    } else {
        add(
            "pipeline.service_prefix",
            Level::Ok,
            format!("{head}: no node or service of this prefix in shared memory"),
        );
    }

    // Host facts that no key controls.
    let kernel = format!("kernel {} ({})", host.kernel_release, host.kernel_version);
    if host.preempt_rt {
        add("host.kernel", Level::Ok, format!("{kernel}: PREEMPT_RT"));
    } else {
        add(
            "host.kernel",
            Level::Warn,
            format!(
                "{kernel}: not PREEMPT_RT: stalls of milliseconds are to be expected; a controller needs PREEMPT_RT and isolated CPUs"
            ),
        );
    }
    let busy: Vec<&RtTask> = m
        .rt_tasks
        .iter()
        .filter(|t| t.cpu_percent >= RT_BUSY_PERCENT)
        .collect();
    let lowest = m.cpus.iter().map(|c| c.priority).min().unwrap_or(0);
    if !busy.is_empty() {
        let v: Vec<String> = busy
            .iter()
            .map(|t| {
                format!(
                    "pid {} ({}) {} {} on CPU {}, {:.0} % of a CPU",
                    t.pid, t.comm, t.policy, t.priority, t.cpu, t.cpu_percent
                )
            })
            .collect();
        add(
            "host.rt_tasks",
            Level::Warn,
            format!(
                "real-time threads of other processes competed during the measurement: {}{}",
                v.join("; "),
                if busy
                    .iter()
                    .any(|t| t.priority >= lowest || t.policy == "DEADLINE")
                {
                    ": at or above the pipeline's priorities they delay it, or starve it"
                } else {
                    ""
                }
            ),
        );
    } else if m.rt_tasks.is_empty() {
        add(
            "host.rt_tasks",
            Level::Ok,
            "no real-time thread of another process".to_string(),
        );
    } else {
        add(
            "host.rt_tasks",
            Level::Ok,
            format!(
                "{} real-time threads of other processes, idle during the measurement",
                m.rt_tasks.len()
            ),
        );
    }
    let steal = m
        .cpus
        .iter()
        .filter_map(|c| c.steal_percent.map(|s| (c.cpu, s)))
        .max_by(|a, b| a.1.total_cmp(&b.1));
    // Silences the hypervisor explains: on a CPU whose steal time covers most of the time its
    // silences lasted beyond the cycle, the vCPU was taken away (no setting inside the machine
    // avoids that: a dedicated or pinned vCPU, or bare metal, does).
    for c in &m.cpus {
        if let Some(text) = steal_explains(c, &m.silences, m.seconds, cycle_ns as u64) {
            add("host.steal", Level::Warn, text);
        }
    }
    match steal {
        Some((cpu, s)) if s >= STEAL_WARN_PERCENT => add(
            "host.steal",
            Level::Warn,
            format!(
                "steal time: the hypervisor took {s:.1} % of CPU {cpu} during the measurement (a virtual machine sharing its host)"
            ),
        ),
        Some((cpu, s)) => add(
            "host.steal",
            Level::Ok,
            format!("steal time: {s:.1} % at most (CPU {cpu})"),
        ),
        None => add(
            "host.steal",
            Level::Ok,
            "steal time: not reported by this kernel".to_string(),
        ),
    }
    match host.shm_free_bytes {
        Some(b) if b < SHM_WARN_BYTES => add(
            "host.dev_shm",
            Level::Warn,
            format!(
                "/dev/shm: only {} free: the pipeline's shared memory may not fit",
                bytes_words(b)
            ),
        ),
        Some(b) => add(
            "host.dev_shm",
            Level::Ok,
            format!("/dev/shm: {} free", bytes_words(b)),
        ),
        None => add(
            "host.dev_shm",
            Level::Warn,
            "/dev/shm: cannot be read: iceoryx2 needs it".to_string(),
        ),
    }
    let can_run = v.iter().all(|x| x.level != Level::Fail);
    (v, can_run)
}

/// CPU use from which another process's real-time thread counts as busy, % of a CPU.
pub const RT_BUSY_PERCENT: f64 = 5.0;
/// Steal time from which the report warns, % of a CPU.
pub const STEAL_WARN_PERCENT: f64 = 1.0;
/// Share of a CPU's silence time (beyond the cycle) its steal time must cover for the verdict to
/// blame the hypervisor.
pub const STEAL_EXPLAINS_SHARE: f64 = 0.5;

/// The verdict text when CPU `c`'s steal time covers at least [`STEAL_EXPLAINS_SHARE`] of the time
/// its silences lasted beyond one cycle; None otherwise (or with no silence, or no steal figure).
pub fn steal_explains(
    c: &CpuFigures,
    silences: &[Silence],
    seconds: f64,
    cycle_ns: u64,
) -> Option<String> {
    let mine: Vec<&Silence> = silences.iter().filter(|s| s.cpu == c.cpu).collect();
    let beyond_ns: u64 = mine
        .iter()
        .map(|s| s.to_ns.saturating_sub(s.from_ns).saturating_sub(cycle_ns))
        .sum();
    let steal_ns = c.steal_percent? / 100.0 * seconds * 1e9;
    if mine.is_empty() || beyond_ns == 0 || steal_ns < STEAL_EXPLAINS_SHARE * beyond_ns as f64 {
        return None;
    }
    Some(format!(
        "CPU {}: its {} silences of the stage timeout or more lasted {:.1} ms beyond the cycle, \
         and the hypervisor took {:.1} ms of this CPU (steal time): they are the host taking the \
         virtual CPU away, which no setting inside this machine avoids (a dedicated or pinned \
         vCPU, or bare metal, does)",
        c.cpu,
        mine.len(),
        beyond_ns as f64 / 1e6,
        steal_ns / 1e6,
    ))
}
/// Free `/dev/shm` below which the report warns, bytes (the default pipeline maps about 2.4 MiB).
pub const SHM_WARN_BYTES: u64 = 64 << 20;

fn yes_no(b: Option<bool>) -> &'static str {
    match b {
        Some(true) => "yes",
        Some(false) => "no",
        None => "unknown",
    }
}

/// "8 MiB", "24.0 GiB".
pub fn bytes_words(b: u64) -> String {
    const MIB: f64 = (1u64 << 20) as f64;
    let mib = b as f64 / MIB;
    if mib >= 1024.0 {
        format!("{:.1} GiB", mib / 1024.0)
    } else if mib >= 1.0 {
        format!("{mib:.0} MiB")
    } else {
        format!("{} KiB", b >> 10)
    }
}

/// `/dev/cpu_dma_latency` in words (2 000 000 000 µs is the kernel's "no limit").
pub fn dma_latency_words(us: i64) -> String {
    if us >= 2_000_000_000 {
        "no limit".to_string()
    } else {
        format!("{us} µs")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::default_description().unwrap()
    }

    /// A clean CPU: 10 s at 1 kHz, SCHED_FIFO, nothing late.
    fn cpu(n: u32, role: Role) -> CpuFigures {
        CpuFigures {
            cpu: n,
            role,
            priority: 55,
            fifo: true,
            pinned: true,
            seconds: 10.0,
            cycles: 10_000,
            wakeups: 10_000,
            p50_us: 30.0,
            p99_us: 80.0,
            p99_99_us: 250.0,
            max_us: 400.0,
            longest_silence_us: 1_400.0,
            steal_percent: Some(0.1),
            ..CpuFigures::default()
        }
    }

    fn clean() -> Figures {
        Figures {
            seconds: 10.0,
            cpus: vec![cpu(0, Role::Chain), cpu(1, Role::Support)],
            holds: merge_holds(&[], 3_000_000, 3_000_000, 10.0),
            ..Figures::default()
        }
    }

    fn host() -> HostFacts {
        HostFacts {
            kernel_release: "6.18".into(),
            kernel_version: "#1 SMP PREEMPT_RT".into(),
            preempt_rt: true,
            online_cpus: vec![0, 1],
            isolated_cpus: vec![0],
            wakeup_latency_held: true,
            shm_free_bytes: Some(1 << 30),
            ..HostFacts::default()
        }
    }

    fn find<'a>(v: &'a [Verdict], key: &str) -> &'a Verdict {
        v.iter()
            .find(|x| x.key == key)
            .unwrap_or_else(|| panic!("no verdict {key}: {v:#?}"))
    }

    /// Silences of `len_ns` every `every_ns` on `cpu`, `n` of them.
    fn silences(cpu: u32, n: u64, every_ns: u64, len_ns: u64) -> Vec<Silence> {
        (0..n)
            .map(|k| Silence {
                cpu,
                from_ns: k * every_ns,
                to_ns: k * every_ns + len_ns,
                late_ns: len_ns - 1_000_000,
            })
            .collect()
    }

    #[test]
    fn a_quiet_real_time_host_runs_the_default_configuration() {
        let (v, ok) = assess(&cfg(), &clean(), &host());
        assert!(ok, "{v:#?}");
        assert_eq!(find(&v, "watchdog.stage_timeout_us").level, Level::Ok);
        let t = &find(&v, "watchdog.stage_timeout_us").text;
        assert!(
            t.starts_with("stage_timeout_us = 3000: no hold expected"),
            "{t}"
        );
        // The rule of three over 10 s: fewer than 18 a minute.
        assert!(t.contains("fewer than 18 holds a minute"), "{t}");
        assert_eq!(find(&v, "watchdog.latch_after_ms").level, Level::Ok);
        assert!(
            find(&v, "watchdog.latch_after_ms")
                .text
                .contains("longest silence 1.4 ms on CPU")
        );
        assert_eq!(find(&v, "watchdog.max_holds_per_min").level, Level::Ok);
        assert_eq!(find(&v, "pipeline.cycle_period_us").level, Level::Ok);
        assert_eq!(find(&v, "pipeline.realtime_priority").level, Level::Ok);
        assert_eq!(find(&v, "host.kernel").level, Level::Ok);
    }

    #[test]
    fn holds_within_the_budget_warn_and_still_run() {
        let mut m = clean();
        // 7 separate silences of 3.5 ms in 10 s: 42 a minute, budget 60.
        let s = silences(0, 7, 1_000_000_000, 3_500_000);
        m.holds = merge_holds(&s, 3_000_000, 3_000_000, 10.0);
        m.cpus[0].silences_at_or_above_stage_timeout = 7;
        m.cpus[0].late_at_or_above_stage_timeout = 0;
        m.cpus[0].longest_silence_us = 3_500.0;
        let (v, ok) = assess(&cfg(), &m, &host());
        assert!(ok, "{v:#?}");
        let t = find(&v, "watchdog.stage_timeout_us");
        assert_eq!(t.level, Level::Warn);
        assert!(
            t.text.starts_with(
                "stage_timeout_us = 3000: about 42 holds a minute on this host (7 in 10 s;"
            ),
            "{}",
            t.text
        );
        assert!(t.text.contains("7 on CPU 0, 0 on CPU 1"), "{}", t.text);
        let b = find(&v, "watchdog.max_holds_per_min");
        assert_eq!(b.level, Level::Warn, "{}", b.text);
        assert!(b.text.contains("close"), "{}", b.text);
    }

    #[test]
    fn holds_above_the_budget_fail() {
        let c = cfg().with(|r| r.watchdog.max_holds_per_min = 30).unwrap();
        let mut m = clean();
        let s = silences(1, 7, 1_000_000_000, 3_500_000);
        m.holds = merge_holds(&s, 3_000_000, 3_000_000, 10.0);
        let (v, ok) = assess(&c, &m, &host());
        assert!(!ok);
        let b = find(&v, "watchdog.max_holds_per_min");
        assert_eq!(b.level, Level::Fail);
        // 30 holds at 42 a minute: latched after about 43 s.
        assert!(
            b.text
                .contains("about 42 holds a minute expected on this host (7 in 10 s)"),
            "{}",
            b.text
        );
        assert!(b.text.contains("after about 42.9 s"), "{}", b.text);
        // A hold alone never fails the run: the hold is the safe reaction.
        assert_eq!(find(&v, "watchdog.stage_timeout_us").level, Level::Warn);
    }

    #[test]
    fn a_worst_minute_above_the_budget_fails_even_when_the_mean_is_below() {
        let mut m = clean();
        m.seconds = 120.0;
        // 61 holds in the first minute, none in the second: 30.5 a minute on average.
        let s = silences(0, 61, 900_000_000, 3_500_000);
        m.holds = merge_holds(&s, 3_000_000, 3_000_000, 120.0);
        assert_eq!(m.holds.worst_minute, Some(61));
        let (v, ok) = assess(&cfg(), &m, &host());
        assert!(!ok);
        let b = find(&v, "watchdog.max_holds_per_min");
        assert!(
            b.text.contains("(61 in 120 s; worst minute: 61)"),
            "{}",
            b.text
        );
    }

    #[test]
    fn a_stall_at_the_latch_threshold_fails() {
        let mut m = clean();
        m.cpus[1].longest_silence_us = 30_000.0;
        m.cpus[1].silences_at_or_above_latch = 1;
        m.cpus[1].silences_at_or_above_stage_timeout = 1;
        m.cpus[1].max_us = 29_000.0;
        m.holds = merge_holds(&silences(1, 1, 1, 30_000_000), 3_000_000, 3_000_000, 10.0);
        let (v, ok) = assess(&cfg(), &m, &host());
        assert!(!ok);
        let l = find(&v, "watchdog.latch_after_ms");
        assert_eq!(l.level, Level::Fail);
        assert!(
            l.text.starts_with(
                "latch_after_ms = 30: reached: a thread on CPU 1 was silent for 30 ms"
            ),
            "{}",
            l.text
        );
    }

    #[test]
    fn a_stall_above_half_the_latch_threshold_warns() {
        let mut m = clean();
        m.cpus[0].longest_silence_us = 16_000.0;
        m.cpus[0].max_us = 15_000.0;
        let (v, ok) = assess(&cfg(), &m, &host());
        assert!(ok);
        let l = find(&v, "watchdog.latch_after_ms");
        assert_eq!(l.level, Level::Warn);
        assert!(l.text.contains("less than a factor of two"), "{}", l.text);
        assert!(l.text.contains("16 ms on CPU 0"), "{}", l.text);
    }

    #[test]
    fn fifo_refused_is_said_and_does_not_fail() {
        let mut m = clean();
        for c in &mut m.cpus {
            c.fifo = false;
            c.fifo_error = Some("Operation not permitted (os error 1)".into());
        }
        let mut h = host();
        h.rtprio_limit = Some(0);
        h.cap_sys_nice = Some(false);
        let (v, ok) = assess(&cfg(), &m, &h);
        assert!(ok);
        let r = find(&v, "pipeline.realtime_priority");
        assert_eq!(r.level, Level::Warn);
        assert!(r.text.contains("refused on CPUs [0, 1]"), "{}", r.text);
        assert!(
            r.text.contains("measured at normal scheduling"),
            "{}",
            r.text
        );
        assert!(
            r.text.contains("RLIMIT_RTPRIO 0, CAP_SYS_NICE no"),
            "{}",
            r.text
        );
    }

    #[test]
    fn a_starved_probe_and_a_busy_real_time_thread_fail_and_say_why() {
        let mut m = clean();
        m.cpus[1].starved = true;
        m.cpus[1].partial = true;
        m.cpus[1].priority = 50;
        m.cpus[1].longest_silence_us = 3_200_000.0;
        m.rt_tasks = vec![
            RtTask {
                pid: 7528,
                tid: 7529,
                comm: "spinner".into(),
                policy: "FIFO".into(),
                priority: 50,
                cpu: 1,
                cpu_percent: 97.0,
            },
            RtTask {
                pid: 300,
                tid: 300,
                comm: "idle-rt".into(),
                policy: "RR".into(),
                priority: 10,
                cpu: 0,
                cpu_percent: 0.1,
            },
        ];
        let (v, ok) = assess(&cfg(), &m, &host());
        assert!(!ok);
        let x = v
            .iter()
            .find(|x| x.key == "measurement" && x.level == Level::Fail)
            .unwrap();
        assert!(
            x.text.contains("CPU 1 (SCHED_FIFO 50) was not scheduled"),
            "{}",
            x.text
        );
        assert!(x.text.contains("silent for 3.2 s"), "{}", x.text);
        assert!(x.text.contains("see the real-time threads"), "{}", x.text);
        let r = find(&v, "host.rt_tasks");
        assert_eq!(r.level, Level::Warn);
        assert!(
            r.text
                .contains("pid 7528 (spinner) FIFO 50 on CPU 1, 97 % of a CPU"),
            "{}",
            r.text
        );
        assert!(!r.text.contains("idle-rt"), "{}", r.text);
        assert!(r.text.contains("starve it"), "{}", r.text);
        // Idle real-time threads are only counted.
        m.rt_tasks.remove(0);
        m.cpus[1].starved = false;
        let (v, _) = assess(&cfg(), &m, &host());
        let r = find(&v, "host.rt_tasks");
        assert_eq!(r.level, Level::Ok);
        assert!(r.text.starts_with("1 real-time threads"), "{}", r.text);
    }

    #[test]
    fn no_wake_up_measured_cannot_be_judged() {
        let mut m = clean();
        m.cpus[1].wakeups = 0;
        m.interrupted = true;
        let (v, ok) = assess(&cfg(), &m, &host());
        assert!(!ok);
        let x = find(&v, "measurement");
        assert_eq!(x.level, Level::Fail);
        assert!(x.text.contains("[1] (interrupted)"), "{}", x.text);
        let (v, ok) = assess(&cfg(), &Figures::default(), &host());
        assert!(!ok);
        assert_eq!(find(&v, "measurement").level, Level::Fail);
    }

    #[test]
    fn a_short_measurement_without_holds_says_it_cannot_tell() {
        let mut m = clean();
        m.seconds = 1.0;
        m.holds = merge_holds(&[], 3_000_000, 3_000_000, 1.0);
        let (v, ok) = assess(&cfg(), &m, &host());
        assert!(ok);
        let b = find(&v, "watchdog.max_holds_per_min");
        assert_eq!(b.level, Level::Ok);
        assert!(b.text.contains("too short to tell"), "{}", b.text);
        assert!(b.text.contains("below 180 a minute"), "{}", b.text);
        assert!(b.text.contains("--seconds 3"), "{}", b.text);
    }

    #[test]
    fn late_cycles_and_host_facts_warn() {
        let mut m = clean();
        m.cpus[0].late_at_or_above_cycle = 12;
        m.cpus[0].device_irqs = vec![IrqCount {
            irq: 41,
            name: "virtio3-rx".into(),
            count: 40,
        }];
        m.cpus[1].steal_percent = Some(2.5);
        let mut h = host();
        h.preempt_rt = false;
        h.isolated_cpus.clear();
        h.prefix_nodes_dead = vec!["microhand.teleop".into()];
        h.shm_free_bytes = Some(1 << 20);
        let c = cfg().with(|r| r.pipeline.lock_memory = false).unwrap();
        let (v, ok) = assess(&c, &m, &h);
        assert!(ok, "warnings never fail: {v:#?}");
        let cy = find(&v, "pipeline.cycle_period_us");
        assert_eq!(cy.level, Level::Warn);
        assert!(cy.text.contains("about 72 a minute"), "{}", cy.text);
        let ch = find(&v, "pipeline.chain_cpus");
        assert_eq!(ch.level, Level::Warn);
        assert!(ch.text.contains("not isolated"), "{}", ch.text);
        assert!(ch.text.contains("virtio3-rx 40"), "{}", ch.text);
        for key in [
            "host.kernel",
            "host.steal",
            "host.dev_shm",
            "pipeline.service_prefix",
            "pipeline.lock_memory",
        ] {
            assert_eq!(find(&v, key).level, Level::Warn, "{key}");
        }
    }

    #[test]
    fn silences_matched_by_steal_time_are_blamed_on_the_hypervisor() {
        let mut m = clean();
        // CPU 1: 10 silences of 4 ms (3 ms beyond the 1 ms cycle each: 30 ms) in 10 s.
        m.silences = silences(1, 10, 1_000_000_000, 4_000_000);
        m.cpus[1].silences_at_or_above_stage_timeout = 10;
        let c = cfg();
        // 0.31 % of 10 s = 31 ms of steal: the hypervisor.
        m.cpus[1].steal_percent = Some(0.31);
        let (v, _) = assess(&c, &m, &host());
        let blamed: Vec<&Verdict> = v
            .iter()
            .filter(|x| x.key == "host.steal" && x.text.contains("CPU 1: its 10 silences"))
            .collect();
        assert_eq!(blamed.len(), 1, "{v:#?}");
        assert_eq!(blamed[0].level, Level::Warn);
        assert!(
            blamed[0].text.contains("30.0 ms beyond the cycle"),
            "{}",
            blamed[0].text
        );
        assert!(
            blamed[0].text.contains("31.0 ms of this CPU"),
            "{}",
            blamed[0].text
        );
        // 0.05 % (5 ms) does not explain 30 ms of silence: something inside the machine.
        m.cpus[1].steal_percent = Some(0.05);
        let (v, _) = assess(&c, &m, &host());
        assert!(
            !v.iter().any(|x| x.text.contains("CPU 1: its 10 silences")),
            "{v:#?}"
        );
        // No silence on CPU 0: nothing to explain, whatever its steal.
        m.cpus[0].steal_percent = Some(5.0);
        assert_eq!(
            steal_explains(&m.cpus[0], &m.silences, 10.0, 1_000_000),
            None
        );
    }

    #[test]
    fn holds_merge_where_one_hold_covers_them() {
        let s = |cpu, from_ns, to_ns| Silence {
            cpu,
            from_ns,
            to_ns,
            late_ns: 0,
        };
        // Stage timeout 3 ms, resume after 3 ms: a silence 4..8 ms holds from 7 to 11 ms.
        let t = 3_000_000;
        // The same stall seen on both CPUs: one hold.
        let h = merge_holds(&[s(0, 0, 4_000_000), s(1, 500_000, 4_200_000)], t, t, 10.0);
        assert_eq!((h.silences, h.holds), (2, 1));
        // Starting exactly when the previous hold ends: still one (the hold had not ended).
        let h = merge_holds(
            &[s(0, 0, 4_000_000), s(0, 4_000_000, 8_000_000)],
            t,
            t,
            10.0,
        );
        assert_eq!(h.holds, 1);
        // One nanosecond later: two.
        let h = merge_holds(
            &[s(0, 0, 4_000_000), s(0, 4_000_001, 8_000_000)],
            t,
            t,
            10.0,
        );
        assert_eq!(h.holds, 2);
        assert!((h.per_min - 12.0).abs() < 1e-9);
        assert_eq!(h.upper_95_per_min, None);
        assert_eq!(h.worst_minute, None);
        // Unsorted input is sorted.
        let h = merge_holds(
            &[s(0, 9_000_000_000, 9_004_000_000), s(0, 0, 4_000_000)],
            t,
            t,
            60.0,
        );
        assert_eq!((h.holds, h.worst_minute), (2, Some(2)));
        // Nothing measured: no rate.
        let h = merge_holds(&[], t, t, 0.0);
        assert_eq!((h.holds, h.per_min, h.upper_95_per_min), (0, 0.0, None));
    }

    #[test]
    fn words() {
        assert_eq!(duration_words(3e6), "3 ms");
        assert_eq!(duration_words(9.14e6), "9.1 ms");
        assert_eq!(duration_words(850e3), "850 µs");
        assert_eq!(duration_words(3.2e9), "3.2 s");
        assert_eq!(bytes_words(8 << 20), "8 MiB");
        assert_eq!(bytes_words(24 << 30), "24.0 GiB");
        assert_eq!(dma_latency_words(2_000_000_000), "no limit");
        assert_eq!(rate_words(42.4), "42");
        assert_eq!(rate_words(0.54), "0.5");
    }
}
