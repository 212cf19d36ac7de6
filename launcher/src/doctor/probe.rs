//! The wake-up probes of `microhand doctor`: one thread per CPU the pipeline uses, measuring as
//! cyclictest does. Each sleeps with `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` until the
//! next point of a grid with the pipeline's cycle period and records how late it woke
//! (lateness = actual - scheduled) into an HdrHistogram. A wake-up after the next grid point
//! skips the points it missed (counted), so one stall is one late wake-up, as in cyclictest.
//! The time between two consecutive wake-ups is the thread's *silence* (see
//! [`super::verdict`]).
//!
//! Which CPUs, at which priority ([`plan`], pure): `pipeline.chain_cpus` at the chain's top
//! priority ([`chain_top_priority`]), `pipeline.support_cpus` at the support priority
//! (the drive simulators' priority); a CPU in both sets at the chain's. An empty set means those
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
use microhand_latency::Histogram;
use microhand_runtime::process as shell;
use microhand_runtime::role::{CHAIN, Role as ProcessRole};
use microhand_types::config::Config;
use microhand_types::time::{monotonic_ns, sleep_until_ns};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, AtomicI32, AtomicU64, Ordering};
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
                    chain_top_priority(cfg)
                } else {
                    ProcessRole::DriveSim(0).priority(cfg)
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

    /// The measuring thread: waits until `probes` are ready or `timeout` has passed (a probe not
    /// scheduled at its priority never gets ready), then opens the window made by `window`
    /// (called then, so that it can start from the current time). Returns it.
    pub fn open_when_ready(
        &self,
        probes: usize,
        timeout: std::time::Duration,
        window: impl FnOnce() -> Window,
    ) -> Window {
        let s = self.lock();
        let (mut s, _) = self
            .changed
            .wait_timeout_while(s, timeout, |s| s.ready < probes && !s.aborted)
            .unwrap_or_else(PoisonError::into_inner);
        let w = window();
        s.window = Some(w);
        self.changed.notify_all();
        w
    }

    /// Releases every waiting probe without a window.
    pub fn abort(&self) {
        self.lock().aborted = true;
        self.changed.notify_all();
    }
}

/// What a probe has done so far, shared with the measuring thread (written by the probe only,
/// relaxed): its thread id, so that a probe that is not scheduled any more can be moved to
/// normal scheduling ([`demote`]), and what a probe that never comes back had measured.
#[derive(Debug, Default)]
pub struct Progress {
    /// The probe's thread id (0 = not started yet).
    pub tid: AtomicI32,
    /// Its last wake-up, `CLOCK_MONOTONIC` ns (0 = none yet).
    pub last_wake_ns: AtomicU64,
    /// Its wake-ups so far.
    pub wakeups: AtomicU64,
}

/// Moves probe thread `tid` of this process to normal scheduling on every CPU in `cpus`: a probe
/// starved at its SCHED_FIFO priority (a busy task at or above it holds its CPU) gets the share
/// the kernel keeps for normal tasks, wakes, sees the halt and ends. Errors are ignored: the
/// thread may have ended meanwhile.
pub fn demote(tid: i32, cpus: &[u32]) {
    if tid <= 0 {
        return;
    }
    // SAFETY: cpu_set_t is plain data; zeroed is the empty set.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    for c in cpus.iter().filter(|c| **c < 1024) {
        // SAFETY: CPU_SET writes inside `set` (c < CPU_SETSIZE).
        unsafe { libc::CPU_SET(*c as usize, &mut set) };
    }
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: a thread id of this process, a valid cpu_set_t and sched_param.
    unsafe {
        if !cpus.is_empty() {
            libc::sched_setaffinity(tid, core::mem::size_of::<libc::cpu_set_t>(), &set);
        }
        libc::sched_setscheduler(tid, libc::SCHED_OTHER, &param);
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
/// until the window's end or until `stop` is set, publishing its progress in `progress`. `hist`
/// is an empty histogram (allocated by the caller, before the thread turns real-time). Leaves
/// the thread at normal scheduling.
pub fn run(
    cfg: &Config,
    probe: Probe,
    gate: &Gate,
    mut hist: Histogram,
    stop: &AtomicBool,
    progress: &Progress,
) -> Outcome {
    // SAFETY: gettid has no preconditions.
    progress
        .tid
        .store(unsafe { libc::gettid() }, Ordering::Relaxed);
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
    // The silence before the first wake-up is counted from the start (nothing is known before).
    let mut prev = start_ns;
    // A probe that started after its first grid points (not scheduled in time) counts them as
    // skipped, and the time it did not run as a silence.
    let now = monotonic_ns();
    while next <= now && next < end_ns {
        next += period;
        skipped += 1;
    }
    if skipped > 0 && window.is_some() {
        let gap = now - prev;
        longest = gap;
        if gap >= timeout {
            sil_timeout += 1;
            sil_latch += u64::from(gap >= latch);
            silences.push(Silence {
                cpu: probe.cpu,
                from_ns: 0,
                to_ns: now.saturating_sub(start_ns),
                late_ns: now.saturating_sub(start_ns),
            });
        }
        prev = now;
    }
    let mut interrupted = window.is_none();
    while next < end_ns {
        if stop.load(Ordering::Relaxed) {
            interrupted = true;
            break;
        }
        sleep_until_ns(next);
        let now = monotonic_ns();
        if now < next {
            // Woken early by a signal: sleep again (the flag is checked first).
            continue;
        }
        let late = now - next;
        hist.saturating_record(late);
        wakeups += 1;
        progress.last_wake_ns.store(now, Ordering::Relaxed);
        progress.wakeups.store(wakeups, Ordering::Relaxed);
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
        histogram,
        ..CpuFigures::default()
    };
    Outcome {
        figures,
        silences,
        silences_dropped: dropped,
        interrupted,
    }
}

/// The figures of a probe that did not come back even at normal scheduling: what its
/// `progress` says, with the silence since its last wake-up (or since the start) still going
/// on at `now_ns`. Percentiles are unknown (0); `starved` and `partial` are set.
pub fn partial(
    cfg: &Config,
    probe: Probe,
    window: Window,
    progress: &Progress,
    now_ns: u64,
) -> Outcome {
    let period = cfg.cycle_ns().max(1);
    let timeout = u64::from(cfg.watchdog.stage_timeout_us) * 1_000;
    let latch = u64::from(cfg.watchdog.latch_after_ms) * 1_000_000;
    let wakeups = progress.wakeups.load(Ordering::Relaxed);
    let last = match progress.last_wake_ns.load(Ordering::Relaxed) {
        0 => window.start_ns,
        t => t,
    };
    let cycles = window
        .end_ns
        .saturating_sub(window.start_ns)
        .div_ceil(period);
    let silence = now_ns.saturating_sub(last);
    let figures = CpuFigures {
        cpu: probe.cpu,
        role: probe.role,
        priority: probe.priority,
        starved: true,
        partial: true,
        seconds: cycles as f64 * period as f64 / 1e9,
        cycles,
        wakeups,
        skipped_cycles: cycles.saturating_sub(wakeups),
        silences_at_or_above_stage_timeout: u64::from(silence >= timeout),
        silences_at_or_above_latch: u64::from(silence >= latch),
        longest_silence_us: silence as f64 / 1e3,
        ..CpuFigures::default()
    };
    let silences = if silence >= timeout {
        vec![Silence {
            cpu: probe.cpu,
            from_ns: last.saturating_sub(window.start_ns),
            to_ns: now_ns.saturating_sub(window.start_ns),
            late_ns: silence.saturating_sub(period),
        }]
    } else {
        Vec::new()
    };
    Outcome {
        figures,
        silences,
        silences_dropped: 0,
        interrupted: false,
    }
}

/// The highest SCHED_FIFO priority of any chain stage: the priority a process on
/// `pipeline.chain_cpus` may have to wait behind.
pub fn chain_top_priority(cfg: &Config) -> u32 {
    CHAIN.iter().map(|r| r.priority(cfg)).max().unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(chain: &[u32], support: &[u32]) -> Config {
        cfg_with(chain, support, |_| {})
    }

    fn cfg_with(
        chain: &[u32],
        support: &[u32],
        edit: impl FnOnce(&mut microhand_types::config::RawConfig),
    ) -> Config {
        Config::default_description()
            .unwrap()
            .with(|r| {
                r.pipeline.chain_cpus = chain.to_vec();
                r.pipeline.support_cpus = support.to_vec();
                edit(r);
            })
            .unwrap()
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
        let c = cfg_with(&[0], &[1], |r| {
            r.pipeline.egress_above_chain = true;
            r.pipeline.chain_priority_step = 2;
        });
        let p = plan(&c, &[0, 1]);
        assert_eq!((p[0].priority, p[1].priority), (62, 50));
        let c = cfg_with(&[0], &[1], |r| {
            r.pipeline.egress_above_chain = true;
            r.pipeline.chain_priority_step = 2;
            r.pipeline.realtime_priority = 0;
        });
        let p = plan(&c, &[0, 1]);
        assert_eq!((p[0].priority, p[1].priority), (0, 0));
    }

    #[test]
    fn a_short_probe_counts_every_cycle_once() {
        // Normal scheduling, no memory locking: runs anywhere, also without privileges.
        let c = cfg_with(&[], &[], |r| {
            r.pipeline.realtime_priority = 0;
            r.pipeline.lock_memory = false;
        });
        let period = c.cycle_ns();
        let probe = Probe {
            cpu: 0,
            role: Role::Chain,
            priority: 0,
        };
        let measure = |gate: &Gate, stop: &AtomicBool, open: Option<u64>| {
            let progress = Progress::default();
            let o = std::thread::scope(|s| {
                let h = s.spawn(|| {
                    let hist = microhand_latency::new_histogram().unwrap();
                    run(&c, probe, gate, hist, stop, &progress)
                });
                match open {
                    Some(cycles) => {
                        gate.open_when_ready(1, std::time::Duration::from_secs(60), || {
                            let start_ns = monotonic_ns() + period;
                            Window {
                                start_ns,
                                end_ns: start_ns + cycles * period - period / 2,
                            }
                        });
                    }
                    None => gate.abort(),
                }
                h.join().unwrap()
            });
            assert!(progress.tid.load(Ordering::Relaxed) > 0);
            assert_eq!(progress.wakeups.load(Ordering::Relaxed), o.figures.wakeups);
            o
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

    #[test]
    fn a_probe_that_never_came_back_reports_its_ongoing_silence() {
        let c = cfg(&[0], &[1]);
        let ms = 1_000_000;
        let probe = Probe {
            cpu: 1,
            role: Role::Support,
            priority: 50,
        };
        let w = Window {
            start_ns: 1_000 * ms,
            end_ns: 2_000 * ms,
        };
        let p = Progress::default();
        p.wakeups.store(400, Ordering::Relaxed);
        p.last_wake_ns.store(1_400 * ms, Ordering::Relaxed);
        // Reported at 3 s: silent for 1.6 s.
        let o = partial(&c, probe, w, &p, 3_000 * ms);
        let f = &o.figures;
        assert!(f.starved && f.partial);
        assert_eq!((f.cycles, f.wakeups, f.skipped_cycles), (1_000, 400, 600));
        assert_eq!(f.longest_silence_us, 1_600_000.0);
        assert_eq!(
            (
                f.silences_at_or_above_stage_timeout,
                f.silences_at_or_above_latch
            ),
            (1, 1)
        );
        assert_eq!(o.silences.len(), 1);
        assert_eq!(
            (o.silences[0].from_ns, o.silences[0].to_ns),
            (400 * ms, 2_000 * ms)
        );
        // Never woke: silent since the start.
        let o = partial(&c, probe, w, &Progress::default(), 1_004 * ms);
        assert_eq!(o.figures.longest_silence_us, 4_000.0);
        assert_eq!(o.figures.silences_at_or_above_stage_timeout, 1);
        assert_eq!(o.figures.silences_at_or_above_latch, 0);
    }
}
