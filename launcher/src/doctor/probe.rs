//! The wake-up probes of `microhand doctor`: one thread per CPU the pipeline uses, measuring as
//! cyclictest does. Each sleeps with `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` until the
//! next point of a grid with the pipeline's cycle period and records how late it woke
//! (lateness = actual - scheduled) into an HdrHistogram. A wake-up after the next grid point
//! skips the points it missed (counted), so one stall is one late wake-up, as in cyclictest.
//! The time between two consecutive wake-ups is the thread's *silence* (see
//! [`super::verdict`]).
//!
//! Which CPUs, at which priority ([`plan`], pure): `pipeline.chain_cpus` at the chain's top
//! priority ([`shell::chain_top_priority`]), `pipeline.support_cpus` at the support priority
//! ([`shell::support_priority`]); a CPU in both sets at the chain's. An empty set means those
//! processes are not pinned and may run on any online CPU. Each probe pins itself to its CPU and
//! applies the real-time settings through [`shell::try_realtime_on`], with mlockall as
//! `pipeline.lock_memory` says; what the OS refused is recorded and the probe measures anyway
//! (at normal scheduling, or unpinned), as the pipeline's processes would run. All probes then
//! start on one grid, opened by a [`Gate`] once every probe is set up.
//!
//! The measuring loop reads the clock and records; it does not allocate (the histogram and the
//! silence list are allocated before, the list is never grown past its capacity).
//!
//! ```
//! use microhand::doctor::probe::plan;
//! use microhand::doctor::verdict::Role;
//! let mut cfg = microhand_types::config::Config::default_description().unwrap();
//! cfg.pipeline.chain_cpus = vec![0];
//! cfg.pipeline.support_cpus = vec![1];
//! let p = plan(&cfg, &[0, 1]);
//! assert_eq!((p[0].cpu, p[0].role), (0, Role::Chain));
//! assert_eq!((p[1].cpu, p[1].role), (1, Role::Support));
//! assert!(p[0].priority > p[1].priority);
//! ```

use super::verdict::{Bucket, CpuFigures, Role, Silence};
use crate::shell;
use microhand_latency::Histogram;
use microhand_types::config::Config;
use microhand_types::time::{monotonic_ns, sleep_until_ns};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex, MutexGuard, PoisonError};

/// One probe: a CPU, the pipeline's role of it and the SCHED_FIFO priority to measure at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Probe {
    /// The CPU.
    pub cpu: u32,
    /// Chain, support or both.
    pub role: Role,
    /// SCHED_FIFO priority (0 = normal scheduling).
    pub priority: u32,
}

/// The probes for `cfg` on a host with the `online` CPUs, by CPU. Configured CPUs that are not
/// online are probed too (their pinning is refused and reported, as the pipeline's would be).
pub fn plan(cfg: &Config, online: &[u32]) -> Vec<Probe> {
    let p = &cfg.pipeline;
    let set = |cpus: &[u32]| -> BTreeSet<u32> {
        if cpus.is_empty() {
            online.iter().copied().collect()
        } else {
            cpus.iter().copied().collect()
        }
    };
    let chain = set(&p.chain_cpus);
    let support = set(&p.support_cpus);
    chain
        .union(&support)
        .map(|&cpu| {
            let (c, s) = (chain.contains(&cpu), support.contains(&cpu));
            Probe {
                cpu,
                role: match (c, s) {
                    (true, true) => Role::ChainAndSupport,
                    (true, false) => Role::Chain,
                    _ => Role::Support,
                },
                priority: if c {
                    shell::chain_top_priority(cfg)
                } else {
                    shell::support_priority(cfg)
                },
            }
        })
        .collect()
}

/// The time grid shared by every probe, `CLOCK_MONOTONIC` ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    /// The first grid point.
    pub start_ns: u64,
    /// Grid points before this are measured.
    pub end_ns: u64,
}

/// The start line of a measurement: every probe reports ready once it is pinned and real-time,
/// then waits for the shared [`Window`], which the measuring thread opens when all are ready (so
/// that no probe's set-up, mlockall above all, eats into its first cycles), or for an abort.
#[derive(Debug, Default)]
pub struct Gate {
    state: Mutex<GateState>,
    changed: Condvar,
}

#[derive(Debug, Default)]
struct GateState {
    ready: usize,
    window: Option<Window>,
    aborted: bool,
}

impl Gate {
    fn lock(&self) -> MutexGuard<'_, GateState> {
        // A probe cannot panic while holding the lock; a poisoned state is still consistent.
        self.state.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// A probe: ready; waits for the window (None: aborted).
    pub fn ready_and_wait(&self) -> Option<Window> {
        let mut s = self.lock();
        s.ready += 1;
        self.changed.notify_all();
        while s.window.is_none() && !s.aborted {
            s = self.changed.wait(s).unwrap_or_else(PoisonError::into_inner);
        }
        if s.aborted { None } else { s.window }
    }

    /// The measuring thread: waits until `probes` are ready, then opens the window made by
    /// `window` (called then, so that it can start from the current time).
    pub fn open_when_ready(&self, probes: usize, window: impl FnOnce() -> Window) {
        let mut s = self.lock();
        while s.ready < probes && !s.aborted {
            s = self.changed.wait(s).unwrap_or_else(PoisonError::into_inner);
        }
        s.window = Some(window());
        self.changed.notify_all();
    }

    /// Releases every waiting probe without a window.
    pub fn abort(&self) {
        self.lock().aborted = true;
        self.changed.notify_all();
    }
}

/// Silences kept per probe (the counts go on past it).
pub const MAX_SILENCES: usize = 100_000;

/// What one probe measured: its figures (without the host counters, filled in by the caller),
/// its silences of at least the stage timeout, and whether it was stopped early.
#[derive(Debug)]
pub struct Outcome {
    /// The figures.
    pub figures: CpuFigures,
    /// Silences of at least `watchdog.stage_timeout_us`, in order.
    pub silences: Vec<Silence>,
    /// Silences past [`MAX_SILENCES`].
    pub silences_dropped: u64,
    /// Stopped by `stop` before the end of the window.
    pub interrupted: bool,
}

/// Runs one probe on the calling thread: sets it up, waits at `gate` for the window, measures
/// until the window's end or until `stop` is set. `hist` is an empty histogram (allocated by the
/// caller, before the thread turns real-time). Leaves the thread at normal scheduling.
pub fn run(
    cfg: &Config,
    probe: Probe,
    gate: &Gate,
    mut hist: Histogram,
    stop: &AtomicBool,
) -> Outcome {
    let mut silences: Vec<Silence> = Vec::with_capacity(MAX_SILENCES);
    let grant = shell::try_realtime_on(cfg, &[probe.cpu], probe.priority);
    let period = cfg.cycle_ns().max(1);
    let timeout = u64::from(cfg.watchdog.stage_timeout_us) * 1_000;
    let latch = u64::from(cfg.watchdog.latch_after_ms) * 1_000_000;
    // Aborted: an empty window (nothing measured, reported as interrupted).
    let window = gate.ready_and_wait();
    let Window { start_ns, end_ns } = window.unwrap_or(Window {
        start_ns: 0,
        end_ns: 0,
    });

    let mut wakeups = 0u64;
    let mut skipped = 0u64;
    let (mut late_cycle, mut late_timeout, mut late_latch) = (0u64, 0u64, 0u64);
    let (mut sil_timeout, mut sil_latch, mut dropped) = (0u64, 0u64, 0u64);
    let (mut max_late, mut longest) = (0u64, 0u64);
    let mut next = start_ns;
    // A probe that started after its first grid points counts them as skipped.
    let now = monotonic_ns();
    while next <= now && next < end_ns {
        next += period;
        skipped += 1;
    }
    // The silence before the first wake-up is counted from the grid point before it.
    let mut prev = next.saturating_sub(period);
    let mut interrupted = window.is_none();
    while next < end_ns {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        sleep_until_ns(next);
        let now = monotonic_ns();
        if now < next {
            // Woken early by a signal: sleep again (the flags are checked first).
            continue;
        }
        let late = now - next;
        hist.saturating_record(late);
        wakeups += 1;
        max_late = max_late.max(late);
        late_cycle += u64::from(late >= period);
        late_timeout += u64::from(late >= timeout);
        late_latch += u64::from(late >= latch);
        let gap = now - prev;
        longest = longest.max(gap);
        if gap >= timeout {
            sil_timeout += 1;
            sil_latch += u64::from(gap >= latch);
            if silences.len() < silences.capacity() {
                silences.push(Silence {
                    cpu: probe.cpu,
                    from_ns: prev.saturating_sub(start_ns),
                    to_ns: now.saturating_sub(start_ns),
                    late_ns: late,
                });
            } else {
                dropped += 1;
            }
        }
        prev = now;
        next += period;
        while next <= now {
            skipped += u64::from(next < end_ns);
            next += period;
        }
    }
    shell::leave_realtime();

    let cycles = wakeups + skipped;
    let q = |q: f64| {
        if wakeups == 0 {
            0.0
        } else {
            // The histogram's bucket bound may lie above the exact maximum.
            hist.value_at_quantile(q).min(max_late) as f64 / 1e3
        }
    };
    let histogram = if wakeups == 0 {
        Vec::new()
    } else {
        hist.iter_log(1_000, 2.0)
            .map(|v| Bucket {
                up_to_us: v.value_iterated_to() as f64 / 1e3,
                count: v.count_since_last_iteration(),
            })
            .collect()
    };
    let error = |r: &Option<std::io::Result<()>>| match r {
        Some(Err(e)) => Some(e.to_string()),
        _ => None,
    };
    let figures = CpuFigures {
        cpu: probe.cpu,
        role: probe.role,
        priority: probe.priority,
        fifo: matches!(grant.fifo, Some(Ok(()))),
        fifo_error: error(&grant.fifo),
        pinned: matches!(grant.pinning, Some(Ok(()))),
        pin_error: error(&grant.pinning),
        mlock_error: error(&grant.mlock),
        seconds: cycles as f64 * period as f64 / 1e9,
        cycles,
        wakeups,
        skipped_cycles: skipped,
        p50_us: q(0.5),
        p99_us: q(0.99),
        p99_99_us: q(0.9999),
        max_us: max_late as f64 / 1e3,
        late_at_or_above_cycle: late_cycle,
        late_at_or_above_stage_timeout: late_timeout,
        late_at_or_above_latch: late_latch,
        silences_at_or_above_stage_timeout: sil_timeout,
        silences_at_or_above_latch: sil_latch,
        longest_silence_us: longest as f64 / 1e3,
        steal_percent: None,
        device_irqs: Vec::new(),
        histogram,
    };
    Outcome {
        figures,
        silences,
        silences_dropped: dropped,
        interrupted,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(chain: &[u32], support: &[u32]) -> Config {
        let mut c = Config::default_description().unwrap();
        c.pipeline.chain_cpus = chain.to_vec();
        c.pipeline.support_cpus = support.to_vec();
        c
    }

    #[test]
    fn the_default_split_probes_the_chain_above_the_support() {
        let c = cfg(&[0], &[1]);
        let p = plan(&c, &[0, 1]);
        assert_eq!(p.len(), 2);
        // The default: realtime_priority 50, step 1, master at +5.
        assert_eq!(p[0].priority, 55);
        assert_eq!(p[1].priority, 50);
    }

    #[test]
    fn unpinned_sets_cover_every_online_cpu() {
        let c = cfg(&[], &[]);
        let p = plan(&c, &[0, 1, 2, 3]);
        assert_eq!(p.len(), 4);
        assert!(
            p.iter()
                .all(|x| x.role == Role::ChainAndSupport && x.priority == 55)
        );
        // An unpinned support set may share the chain's CPU.
        let p = plan(&cfg(&[0], &[]), &[0, 1]);
        assert_eq!(
            p.iter().map(|x| (x.cpu, x.role)).collect::<Vec<_>>(),
            vec![(0, Role::ChainAndSupport), (1, Role::Support)]
        );
        // An unpinned chain may run on the support CPUs: probed at the chain's priority.
        let p = plan(&cfg(&[], &[1]), &[0, 1]);
        assert_eq!(p[1].role, Role::ChainAndSupport);
        assert_eq!(p[1].priority, 55);
    }

    #[test]
    fn overlapping_and_missing_cpus() {
        let p = plan(&cfg(&[0, 1], &[1, 7]), &[0, 1]);
        assert_eq!(
            p.iter().map(|x| (x.cpu, x.role)).collect::<Vec<_>>(),
            vec![
                (0, Role::Chain),
                (1, Role::ChainAndSupport),
                (7, Role::Support)
            ]
        );
    }

    #[test]
    fn priorities_follow_the_configuration() {
        let mut c = cfg(&[0], &[1]);
        c.pipeline.egress_above_chain = true;
        c.pipeline.chain_priority_step = 2;
        let p = plan(&c, &[0, 1]);
        assert_eq!((p[0].priority, p[1].priority), (62, 50));
        c.pipeline.realtime_priority = 0;
        let p = plan(&c, &[0, 1]);
        assert_eq!((p[0].priority, p[1].priority), (0, 0));
    }

    #[test]
    fn a_short_probe_counts_every_cycle_once() {
        // Normal scheduling, no memory locking: runs anywhere, also without privileges.
        let mut c = cfg(&[], &[]);
        c.pipeline.realtime_priority = 0;
        c.pipeline.lock_memory = false;
        let period = c.cycle_ns();
        let probe = Probe {
            cpu: 0,
            role: Role::Chain,
            priority: 0,
        };
        let measure = |gate: &Gate, stop: &AtomicBool, open: Option<u64>| {
            std::thread::scope(|s| {
                let h = s.spawn(|| {
                    let hist = microhand_latency::new_histogram().unwrap();
                    run(&c, probe, gate, hist, stop)
                });
                match open {
                    Some(cycles) => gate.open_when_ready(1, || {
                        let start_ns = monotonic_ns() + period;
                        Window {
                            start_ns,
                            end_ns: start_ns + cycles * period - period / 2,
                        }
                    }),
                    None => gate.abort(),
                }
                h.join().unwrap()
            })
        };
        let o = measure(&Gate::default(), &AtomicBool::new(false), Some(50));
        let f = &o.figures;
        assert!(!o.interrupted);
        assert_eq!(f.cycles, 50);
        assert_eq!(f.wakeups + f.skipped_cycles, 50);
        assert!(f.wakeups > 0);
        assert!(f.p50_us <= f.p99_us && f.p99_us <= f.p99_99_us && f.p99_99_us <= f.max_us);
        assert!(f.longest_silence_us >= f.max_us);
        assert_eq!(f.histogram.iter().map(|b| b.count).sum::<u64>(), f.wakeups);
        assert_eq!(
            o.silences.len() as u64,
            f.silences_at_or_above_stage_timeout
        );
        assert!(!f.fifo && f.fifo_error.is_none());
        // A stop request ends the probe before its first wake-up.
        let o = measure(&Gate::default(), &AtomicBool::new(true), Some(50));
        assert!(o.interrupted);
        assert_eq!(o.figures.wakeups, 0);
        // So does an abort at the gate.
        let o = measure(&Gate::default(), &AtomicBool::new(false), None);
        assert!(o.interrupted);
        assert_eq!((o.figures.wakeups, o.figures.cycles), (0, 0));
    }
}
