//! What every service process shares: argument parsing, logging, the termination flag, the
//! readiness line the launcher waits for, and the periodic status report. This is the thin
//! shell around each service's pure `step`; nothing here runs the algorithm.

use core::fmt::Debug;
use iceoryx2::prelude::ZeroCopySend;
use microhand_latency::{HistId, PipelineIds, Recorder};
use microhand_types::config::{ChainPlacement, Config, WaitStrategy};
use microhand_types::ipc::{self, Inlet, Outlet, Svc};
use microhand_types::sample::{Header, ProcessStatus};
use microhand_types::time::monotonic_ns;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// The line a service prints on stdout once its ports are open and it is cycling.
pub const READY_LINE: &str = "microhand-ready";

/// Arguments every service binary takes.
#[derive(clap::Args, Debug, Clone)]
pub struct ServiceArgs {
    /// Configuration file (default: the built-in config/microhand-a.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Directory where the process writes its latency histograms at exit.
    #[arg(long)]
    pub latency_dir: Option<PathBuf>,
    /// Set by the launcher when it restarts this process after a failure.
    #[arg(long)]
    pub restarted: bool,
}

impl ServiceArgs {
    /// Loads and validates the configuration.
    pub fn load(&self) -> anyhow::Result<Config> {
        Ok(Config::load(self.config.as_deref())?)
    }
}

/// Sets up `tracing` to stderr (`RUST_LOG` filters, default `info`) and quiets iceoryx2's
/// own logger to errors.
#[must_use = "dropping the guard stops the log writer; keep it until main returns"]
pub fn init_logging(role: &str) -> tracing_appender::non_blocking::WorkerGuard {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // A real-time loop never blocks on its log: lines go through a bounded queue to a writer
    // thread (spawned here, before the process turns real-time, so it runs at normal
    // priority); when the reader of stderr falls behind, lines are dropped, not waited for.
    let (writer, guard) = tracing_appender::non_blocking(std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(writer)
        .with_target(false)
        .try_init();
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    tracing::debug!(role, "logging up");
    guard
}

/// Set by SIGINT or SIGTERM; every loop checks it once per cycle.
pub fn termination_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&flag))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&flag))?;
    Ok(flag)
}

/// True once termination was requested.
pub fn terminating(flag: &AtomicBool) -> bool {
    flag.load(Ordering::Relaxed)
}

/// Which CPU set (`pipeline.chain_cpus` or `pipeline.support_cpus`) a process is pinned to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CpuClass {
    /// The cycle's critical path: master, teleop, slave IK, tendon, CAN egress (and the socket
    /// baseline's stages).
    Chain,
    /// Everything else: drive simulators, watchdog.
    Support,
}

impl CpuClass {
    /// The class of this process, from its executable's name (`microhand-watchdog` and
    /// `microhand-drive-sim` are [`CpuClass::Support`]).
    pub fn of_this_process() -> Self {
        let exe = std::env::args_os().next().unwrap_or_default();
        let name = std::path::Path::new(&exe)
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("");
        if name.starts_with("microhand-watchdog") || name.starts_with("microhand-drive-sim") {
            Self::Support
        } else {
            Self::Chain
        }
    }
}

/// Pins the calling process (all its threads created afterwards) to `cpus`; empty = no change.
/// Where the OS refuses (a CPU that does not exist), the process warns and runs unpinned.
pub fn pin_to(cpus: &[u32]) {
    if let Some(Err(error)) = try_pin_to(cpus) {
        tracing::warn!(?cpus, %error, "CPU pinning refused: running unpinned");
    }
}

/// [`pin_to`] for the calling thread (and the threads it creates afterwards), returning what the
/// OS said instead of warning: None when `cpus` is empty (nothing asked).
pub fn try_pin_to(cpus: &[u32]) -> Option<std::io::Result<()>> {
    if cpus.is_empty() {
        return None;
    }
    // SAFETY: cpu_set_t is plain data; zeroed is the empty set.
    let mut set: libc::cpu_set_t = unsafe { core::mem::zeroed() };
    for c in cpus {
        // SAFETY: CPU_SET writes inside `set`; config validation keeps c < 1024 = CPU_SETSIZE.
        unsafe { libc::CPU_SET(*c as usize, &mut set) };
    }
    // SAFETY: a valid cpu_set_t of the size given, for the calling thread (pid 0).
    let rc = unsafe { libc::sched_setaffinity(0, core::mem::size_of::<libc::cpu_set_t>(), &set) };
    Some(if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    })
}

/// Applies the configured real-time settings: CPU pinning by the class of this executable (see
/// [`CpuClass::of_this_process`]), SCHED_FIFO at `pipeline.realtime_priority` and mlockall.
/// Where the OS refuses (no CAP_SYS_NICE, RLIMIT_MEMLOCK, a missing CPU), the process warns and
/// keeps running on normal scheduling: timing then degrades, safety does not (deadlines still
/// hold).
pub fn apply_realtime(cfg: &Config) {
    apply_realtime_as(cfg, CpuClass::of_this_process());
}

/// [`apply_realtime`] for an explicit [`CpuClass`], at `pipeline.realtime_priority`.
pub fn apply_realtime_as(cfg: &Config, class: CpuClass) {
    set_realtime(cfg, class, cfg.pipeline.realtime_priority);
}

/// [`apply_realtime`] for chain stage `stage` ([`microhand_types::sample::stage`], master = 0
/// .. CAN egress = 4): pinned to `pipeline.chain_cpus`, at [`chain_priority`].
pub fn apply_realtime_chain(cfg: &Config, stage: usize) {
    let p = &cfg.pipeline;
    let one;
    let cpus: &[u32] = match p.chain_placement {
        ChainPlacement::Alternate if !p.chain_cpus.is_empty() => {
            one = [p.chain_cpus[stage % p.chain_cpus.len()]];
            &one
        }
        _ => &p.chain_cpus,
    };
    set_realtime_on(cfg, cpus, chain_priority(cfg, stage));
}

/// The SCHED_FIFO priority of chain stage `stage` (0 = normal scheduling). With
/// `chain_priority_step` = 0, `realtime_priority` for all. Otherwise priorities fall along the
/// chain, so that a stage polling for its input never delays its producer: master
/// `realtime_priority + 5 step`, teleop `+ 4 step`, slave IK `+ 3 step`, tendon `+ 2 step`, CAN
/// egress `+ step` (the last stage), or, with `egress_above_chain`, `+ 6 step` (above the chain,
/// event-driven, so that no chain process can delay its SYNC). A stage doing its bookkeeping after
/// publishing steps down to `realtime_priority`, below every chain stage ([`Waiter::hand_over`];
/// strictly below: Linux puts a thread whose priority is lowered at the front of its new
/// priority's queue).
pub fn chain_priority(cfg: &Config, stage: usize) -> u32 {
    use microhand_types::sample::stage as st;
    let p = &cfg.pipeline;
    if p.realtime_priority == 0 {
        return 0;
    }
    if p.chain_priority_step == 0 {
        return p.realtime_priority;
    }
    let steps = if stage >= st::EGRESS {
        if p.egress_above_chain { 6 } else { 1 }
    } else {
        u32::try_from(5 - stage).unwrap_or(0)
    };
    p.realtime_priority + steps * p.chain_priority_step
}

/// The SCHED_FIFO priority of the support processes on `pipeline.support_cpus` (0 = normal
/// scheduling): `realtime_priority`, as [`apply_realtime_as`] sets for the drive simulators (the
/// watchdog raises itself above the pipeline afterwards, in its own process).
pub fn support_priority(cfg: &Config) -> u32 {
    cfg.pipeline.realtime_priority
}

/// The highest [`chain_priority`] of any chain stage: the priority a process on
/// `pipeline.chain_cpus` may have to wait behind.
pub fn chain_top_priority(cfg: &Config) -> u32 {
    (0..=microhand_types::sample::stage::EGRESS)
        .map(|s| chain_priority(cfg, s))
        .max()
        .unwrap_or(0)
}

fn set_realtime(cfg: &Config, class: CpuClass, prio: u32) {
    set_realtime_on(
        cfg,
        match class {
            CpuClass::Chain => &cfg.pipeline.chain_cpus,
            CpuClass::Support => &cfg.pipeline.support_cpus,
        },
        prio,
    );
}

/// What the OS granted of the real-time settings asked by [`try_realtime_on`]; None = not asked.
#[derive(Debug)]
pub struct RealtimeGrant {
    /// `sched_setaffinity` to the CPUs (None: no CPUs given).
    pub pinning: Option<std::io::Result<()>>,
    /// SCHED_FIFO at the priority (None: priority 0, normal scheduling).
    pub fifo: Option<std::io::Result<()>>,
    /// `mlockall(MCL_CURRENT | MCL_FUTURE)` (None: `pipeline.lock_memory` is false).
    pub mlock: Option<std::io::Result<()>>,
}

/// The real-time settings of one process or thread: pinning to `cpus` (the calling thread and
/// those it creates afterwards), SCHED_FIFO at `prio` (the calling thread; 0 = leave it) and
/// mlockall as `pipeline.lock_memory` says (the whole process). Nothing is logged: the caller
/// decides what a refusal means.
pub fn try_realtime_on(cfg: &Config, cpus: &[u32], prio: u32) -> RealtimeGrant {
    let pinning = try_pin_to(cpus);
    let fifo = (prio > 0).then(|| {
        let param = libc::sched_param {
            sched_priority: prio as libc::c_int,
        };
        // SAFETY: sched_setscheduler on the calling thread with a valid sched_param.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    });
    let mlock = cfg.pipeline.lock_memory.then(|| {
        // SAFETY: mlockall has no memory-safety preconditions.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    });
    RealtimeGrant {
        pinning,
        fifo,
        mlock,
    }
}

fn set_realtime_on(cfg: &Config, cpus: &[u32], prio: u32) {
    let g = try_realtime_on(cfg, cpus, prio);
    if let Some(Err(error)) = g.pinning {
        tracing::warn!(?cpus, %error, "CPU pinning refused: running unpinned");
    }
    if let Some(Err(error)) = g.fifo {
        tracing::warn!(
            priority = prio,
            %error,
            "SCHED_FIFO refused: running on normal scheduling (expect larger latency tails)"
        );
    }
    if let Some(Err(error)) = g.mlock {
        tracing::warn!(%error, "mlockall refused: pages may fault in a cycle");
    }
}

/// Requests `pipeline.cpu_wakeup_latency_us` from the kernel's PM QoS for as long as the
/// returned file is open (the kernel drops the request when it is closed, also when this
/// process dies). None when the setting is -1 or the kernel refused (with a warning).
pub fn hold_cpu_wakeup_latency(cfg: &Config) -> Option<std::fs::File> {
    let us = cfg.pipeline.cpu_wakeup_latency_us;
    if us < 0 {
        return None;
    }
    let open = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .and_then(|mut f| f.write_all(&us.to_ne_bytes()).map(|()| f));
    match open {
        Ok(f) => {
            tracing::info!(
                latency_us = us,
                "CPU wake-up latency limit held for the run (/dev/cpu_dma_latency)"
            );
            Some(f)
        }
        Err(e) => {
            tracing::warn!(latency_us = us, error = %e, "CPU wake-up latency limit refused: idle CPUs may halt (larger wake-up latency)");
            None
        }
    }
}

/// SCHED_FIFO at `prio` for this process (errors ignored: the caller already warned at start).
fn set_fifo(prio: u32) {
    let param = libc::sched_param {
        sched_priority: prio as libc::c_int,
    };
    // SAFETY: sched_setscheduler on this process with a valid sched_param.
    unsafe {
        libc::sched_setscheduler(0, libc::SCHED_FIFO, &param);
    }
}

/// Back to normal scheduling (SCHED_OTHER), e.g. for the work at exit.
pub fn leave_realtime() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler on this process with a valid sched_param.
    unsafe {
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
    }
}

/// Tells the launcher this process is ready.
pub fn announce_ready() {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{READY_LINE}");
    let _ = out.flush();
}

/// Publishes this process's [`ProcessStatus`] every 100 ms (for `microhand status`).
pub struct StatusReporter {
    outlet: Outlet<ProcessStatus>,
    status: ProcessStatus,
    next_ns: u64,
}

/// Report period, ns.
const STATUS_PERIOD_NS: u64 = 100_000_000;

impl StatusReporter {
    /// Opens `status/<role>`.
    pub fn new(
        node: &iceoryx2::prelude::Node<Svc>,
        prefix: &str,
        role: &str,
    ) -> anyhow::Result<Self> {
        let name = ipc::status_name(role);
        let spec = ipc::TopicSpec {
            name: "status",
            max_publishers: 1,
            max_subscribers: 4,
            history: 1,
            buffer: 2,
        };
        Ok(Self {
            outlet: Outlet::open(node, prefix, &spec, Some(&name))?,
            status: ProcessStatus {
                pid: std::process::id(),
                ..ProcessStatus::default()
            },
            next_ns: 0,
        })
    }

    /// Counts one cycle that produced output at `now_ns`; publishes when due.
    pub fn cycle(&mut self, now_ns: u64, errors: u64) {
        self.status.cycles += 1;
        self.status.t_last_output_ns = now_ns;
        self.status.errors = errors;
        self.tick(now_ns);
    }

    /// Publishes when due (call also when idle, so the age shows).
    pub fn tick(&mut self, now_ns: u64) {
        if now_ns >= self.next_ns {
            self.next_ns = now_ns + STATUS_PERIOD_NS;
            self.status.t_ns = now_ns;
            let _ = self.outlet.send(self.status);
        }
    }
}

/// Upward drift of a stage's lag estimate per sample, ns (so 1 µs per 40 cycles).
const LAG_DRIFT_NS: u64 = 25;

/// How a downstream stage waits for its input: `pipeline.wait_strategy` (see its documentation in
/// `config/microhand-a.toml`).
///
/// Poll window: the master paces the pipeline on absolute deadlines, so the next sample's
/// acquisition is predictable: the lower envelope of the acquisition times seen (the master's
/// wake-up is late, never early) plus one period; its arrival here is that plus this stage's
/// lag behind the acquisition (the lower envelope of the lags seen, so that the stages of one
/// chain open their windows one after the other instead of all polling at once). The stage sleeps (`ppoll` on its event, so an
/// early sample still wakes it) until `poll_window_us` before that, then polls the subscriber's shared-memory queue, yielding
/// the CPU between polls (`sched_yield`: the producer, at the same SCHED_FIFO priority on the
/// same CPU, runs as soon as it is runnable), until the sample is there or `poll_budget_us` past
/// the prediction. Then, or when there is no prediction (start, the master stopped), it falls
/// back to the event wait, so a late or missing sample is handled as before: the timeouts are the
/// same. The producers keep notifying (one datagram per listener), so the fallback always works.
/// Nothing here allocates.
#[derive(Debug, Clone)]
pub struct Waiter {
    strategy: WaitStrategy,
    period_ns: u64,
    window_ns: u64,
    budget_ns: u64,
    next_cycle_ns: Option<u64>,
    lag_ns: Option<u64>,
    /// This stage's SCHED_FIFO priority and the one it steps down to after publishing
    /// (`pipeline.chain_priority_step` > 0), or None (one priority for all: yield instead).
    demotion: Option<(u32, u32)>,
    demoted: bool,
    /// Poll in the window (false for the CAN egress above the chain: it waits on its event).
    spin: bool,
    /// The consumer of this stage's output waits on its event (the tendon stage feeding the
    /// CAN egress above the chain): notify before stepping down.
    notify_first: bool,
    /// Waits that found the sample by polling.
    pub polled: u64,
    /// Waits whose poll budget ran out (then waited on the event).
    pub fallbacks: u64,
}

impl Waiter {
    /// A waiter with the configured strategy for chain stage `stage` ([`stage`] index).
    ///
    /// [`stage`]: microhand_types::sample::stage
    pub fn new(cfg: &Config, stage: usize) -> Self {
        let p = &cfg.pipeline;
        let graded = p.realtime_priority > 0 && p.chain_priority_step > 0;
        let demotion = graded.then(|| (chain_priority(cfg, stage), p.realtime_priority));
        let above = graded && p.egress_above_chain;
        let spin = !(above && stage >= microhand_types::sample::stage::EGRESS);
        let notify_first = above && stage == microhand_types::sample::stage::TENDON;
        Self {
            strategy: p.wait_strategy,
            period_ns: cfg.cycle_ns(),
            window_ns: u64::from(p.poll_window_us) * 1000,
            budget_ns: u64::from(p.poll_budget_us) * 1000,
            next_cycle_ns: None,
            lag_ns: None,
            demotion,
            demoted: false,
            spin,
            notify_first,
            polled: 0,
            fallbacks: 0,
        }
    }

    /// The predicted acquisition time of the next master cycle, if any.
    pub fn next_cycle_ns(&self) -> Option<u64> {
        self.next_cycle_ns
    }

    /// Learns the master's cycle phase from the header of a sample just processed (call in
    /// order, for every sample).
    pub fn observe(&mut self, h: &Header) {
        let t = h.t_acquire_ns;
        if t == 0 {
            return;
        }
        // This stage's lag behind the acquisition: the lower envelope of what it saw, rising
        // slowly so that it follows a chain that became slower.
        let lag = monotonic_ns().saturating_sub(t).min(self.period_ns / 2);
        self.lag_ns = Some(match self.lag_ns {
            Some(l) => (l + LAG_DRIFT_NS).min(lag),
            None => lag,
        });
        let tolerance = self.period_ns / 4;
        let scheduled = match self.next_cycle_ns {
            // On the predicted grid, woken late: keep the grid.
            Some(p) if t >= p && t - p < tolerance => p,
            // Earlier than predicted (the previous one was late): the grid moves down.
            Some(p) if t < p && p - t < tolerance => t,
            // First sample, a skipped cycle, a restarted master: re-phase.
            _ => t,
        };
        self.next_cycle_ns = Some(scheduled.saturating_add(self.period_ns));
    }

    /// Waits until `inlet` has a sample or until the absolute time `limit_ns`. Returns true when
    /// a sample may be there (woken or found), false on timeout.
    pub fn wait<T: ZeroCopySend + Debug + Copy + 'static>(
        &mut self,
        inlet: &Inlet<T>,
        limit_ns: u64,
    ) -> bool {
        self.wait_with(inlet, limit_ns, || {}).woke
    }

    /// [`Waiter::wait`], running `prepare` half a cycle before the predicted cycle (when the
    /// chain is idle) if the sample is not there yet: work that does not depend on the sample
    /// (draining side inputs) is then done before it arrives instead of after, and not while
    /// the upstream stages run. `prepare` runs at most once, and only in the poll-window
    /// strategy ([`Wait::prepared`] says whether it ran; if not, the caller does that work
    /// itself).
    pub fn wait_with<T: ZeroCopySend + Debug + Copy + 'static>(
        &mut self,
        inlet: &Inlet<T>,
        limit_ns: u64,
        prepare: impl FnOnce(),
    ) -> Wait {
        let mut prepared = false;
        self.restore_priority();
        if self.strategy == WaitStrategy::PollWindow
            && let Some(cycle) = self.next_cycle_ns
        {
            // The predicted arrival: the next cycle plus this stage's lag.
            let next = cycle + self.lag_ns.unwrap_or(0);
            let start = next.saturating_sub(self.window_ns);
            let stop = next.saturating_add(self.budget_ns).min(limit_ns);
            let prepare_at = cycle.saturating_sub(self.period_ns / 2).min(start);
            if monotonic_ns() < stop {
                sleep_until_or_sample(inlet, prepare_at);
                if !inlet.has_samples() {
                    prepare();
                    prepared = true;
                }
                if !self.spin {
                    // Above the chain (the CAN egress): never polls; the event wait below.
                    return self.event_wait(inlet, limit_ns, prepared);
                }
                sleep_until_or_sample(inlet, start);
                loop {
                    if inlet.has_samples() {
                        self.polled += 1;
                        return Wait {
                            woke: true,
                            prepared,
                        };
                    }
                    if monotonic_ns() >= stop {
                        break;
                    }
                    if self.demotion.is_some() {
                        // Priorities fall along the chain: the producer preempts this poll
                        // when it wakes, and nothing this poll could yield to needs the CPU.
                        core::hint::spin_loop();
                    } else {
                        // One priority: let the producer (queued behind) run.
                        // SAFETY: sched_yield has no preconditions.
                        unsafe {
                            libc::sched_yield();
                        }
                    }
                }
                self.fallbacks += 1;
            }
        }
        self.event_wait(inlet, limit_ns, prepared)
    }

    fn event_wait<T: ZeroCopySend + Debug + Copy + 'static>(
        &self,
        inlet: &Inlet<T>,
        limit_ns: u64,
        prepared: bool,
    ) -> Wait {
        let now = monotonic_ns();
        let woke = if now >= limit_ns {
            inlet.has_samples()
        } else {
            inlet.wait(core::time::Duration::from_nanos(limit_ns - now)) || inlet.has_samples()
        };
        Wait { woke, prepared }
    }

    /// After `outlet.publish(..)`: [`Waiter::hand_over`] and the outlet's notification, in the
    /// order that puts the consumer on the CPU first (a polling consumer needs no notification,
    /// an event-driven one needs it before this process steps down).
    pub fn hand_over_and_notify<T: ZeroCopySend + Debug + Copy + 'static>(
        &mut self,
        outlet: &Outlet<T>,
    ) {
        if self.notify_first {
            let _ = outlet.notify();
            self.hand_over();
        } else {
            self.hand_over();
            let _ = outlet.notify();
        }
    }

    /// Back at this stage's chain priority after [`Waiter::hand_over`] stepped it down (done by
    /// [`Waiter::wait_with`]; the master calls it before its cycle sleep).
    pub fn restore_priority(&mut self) {
        if self.demoted
            && let Some((high, _)) = self.demotion
        {
            set_fifo(high);
            self.demoted = false;
        }
    }

    /// After publishing a sample in the poll-window strategy: gives the CPU to the (polling)
    /// consumer at once, before this process's own bookkeeping and the wake-up notification
    /// (which only a consumer that fell back to the event wait needs). With one priority for
    /// the chain: `sched_yield`. With priorities falling along the chain
    /// (`pipeline.chain_priority_step`): this process steps down below every chain stage
    /// (to `realtime_priority`) until its next wait ([`Waiter::wait_with`] steps it up again),
    /// so the whole rest of the chain runs before its bookkeeping and notification. A no-op for
    /// `event`.
    pub fn hand_over(&mut self) {
        if self.strategy != WaitStrategy::PollWindow {
            return;
        }
        match self.demotion {
            Some((_, low)) => {
                set_fifo(low);
                self.demoted = true;
            }
            // SAFETY: sched_yield has no preconditions.
            None => unsafe {
                libc::sched_yield();
            },
        }
    }

    /// After the cycle's output is published: consumes the wake-ups the producer sent while this
    /// stage polled (so that the fallback event wait does not return at once for an old one).
    pub fn done<T: ZeroCopySend + Debug + Copy + 'static>(&self, inlet: &Inlet<T>) {
        if self.strategy == WaitStrategy::PollWindow {
            inlet.clear_events();
        }
    }
}

/// Sleeps until `deadline_ns` on the inlet's event: a sample's notification ends the sleep at
/// once (a mispredicted phase costs nothing), a stale one (sent after this stage had already
/// polled its sample) only restarts it.
fn sleep_until_or_sample<T: ZeroCopySend + Debug + Copy + 'static>(
    inlet: &Inlet<T>,
    deadline_ns: u64,
) {
    let mut now = monotonic_ns();
    while now < deadline_ns && !inlet.has_samples() {
        inlet.wait(core::time::Duration::from_nanos(deadline_ns - now));
        now = monotonic_ns();
    }
}

/// What [`Waiter::wait_with`] did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wait {
    /// A sample may be there (found by polling, or woken by its notification).
    pub woke: bool,
    /// The `prepare` closure ran.
    pub prepared: bool,
}

/// Resource usage of this process, for the CPU time per process of `microhand bench`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Usage {
    /// `CLOCK_MONOTONIC`, ns.
    pub wall_ns: u64,
    /// User + system CPU time, µs.
    pub cpu_us: u64,
    /// Voluntary context switches.
    pub voluntary: u64,
    /// Involuntary context switches (preemptions).
    pub involuntary: u64,
}

impl Usage {
    /// Now (`getrusage(RUSAGE_SELF)`).
    pub fn now() -> Self {
        // SAFETY: rusage is plain data; getrusage only writes to it.
        let mut ru: libc::rusage = unsafe { core::mem::zeroed() };
        // SAFETY: a valid, writable rusage.
        unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut ru) };
        let us = |t: libc::timeval| (t.tv_sec as u64) * 1_000_000 + t.tv_usec as u64;
        Self {
            wall_ns: monotonic_ns(),
            cpu_us: us(ru.ru_utime) + us(ru.ru_stime),
            voluntary: ru.ru_nvcsw as u64,
            involuntary: ru.ru_nivcsw as u64,
        }
    }
}

/// Histogram of the CAN egress's step (compute), in both the iceoryx2 egress and the baseline.
pub const EGRESS_STEP: &str = "egress.step";
/// Histogram of the CAN egress's write of every bus's frames.
pub const EGRESS_TX: &str = "egress.tx";

/// The CAN egress's per-step accounting: commands, lost samples, deadline misses, steps without
/// a command, and its hop and end-to-end histograms. One type for the iceoryx2 egress and the
/// socket baseline, so that `microhand bench` counts both alike. No allocation.
#[derive(Debug, Clone, Copy, Default)]
pub struct EgressTally {
    commands: u64,
    deadline_misses: u64,
    gaps: u64,
    coalesced: u64,
    idle_steps: u64,
    idle_pending: u64,
    last_seq: u64,
}

impl EgressTally {
    /// A command superseded by a newer one before it was sent (a late burst).
    pub fn coalesced(&mut self) {
        self.coalesced += 1;
    }

    /// One egress step whose frames were all written at `t_sent_ns`. `command_seq` is the
    /// sequence number of the step's command (None: the step ran on its timeout without one),
    /// `h` the header of the command the frames carry (its stage stamps are the hop's and the
    /// end to end's start); `stopping`: the egress is shutting down (those steps are not
    /// counted). A step whose frames left after the next cycle began (`period_ns` after the
    /// acquisition) is a deadline miss, logged for the first ten.
    pub fn step(
        &mut self,
        lat: &mut Latency,
        command_seq: Option<u64>,
        h: &Header,
        t_sent_ns: u64,
        period_ns: u64,
        stopping: bool,
    ) {
        if stopping {
            return;
        }
        let Some(seq) = command_seq else {
            // Counted once a command follows (the steps after the master stopped are not).
            if self.commands > 0 {
                self.idle_pending += 1;
            }
            return;
        };
        self.commands += 1;
        self.idle_steps += self.idle_pending;
        self.idle_pending = 0;
        if self.last_seq != 0 && seq > self.last_seq {
            self.gaps += seq - self.last_seq - 1;
        }
        self.last_seq = self.last_seq.max(seq);
        let hop = lat.ids.hops[microhand_types::sample::stage::EGRESS - 1];
        lat.rec.record_interval(
            hop,
            h.t_stage_ns[microhand_types::sample::stage::TENDON],
            t_sent_ns,
        );
        lat.rec
            .record_interval(lat.ids.end_to_end, h.t_acquire_ns, t_sent_ns);
        let e2e = t_sent_ns.saturating_sub(h.t_acquire_ns);
        if e2e > period_ns {
            self.deadline_misses += 1;
            if self.deadline_misses <= 10 {
                tracing::warn!(
                    seq,
                    e2e_us = e2e / 1000,
                    "deadline miss: the cycle's frames left after the next cycle began"
                );
            }
        }
    }

    /// The counters for [`Latency::finish`].
    pub fn counters(&self) -> [(&'static str, u64); 5] {
        [
            ("cycles", self.commands),
            ("deadline_misses", self.deadline_misses),
            // Sequence gaps at the egress that are not commands it received and superseded.
            ("lost", self.gaps.saturating_sub(self.coalesced)),
            ("egress.idle_steps", self.idle_steps),
            ("egress.coalesced", self.coalesced),
        ]
    }
}

/// The latency histograms of one process ([`microhand_latency::Recorder::pipeline`]) and what it
/// writes to `--latency-dir` at exit: `<role>.hist.json` (merged by `microhand bench`) and one
/// `<role>.<name>.hgrm` per histogram. Recording never allocates.
pub struct Latency {
    /// The histograms.
    pub rec: Recorder,
    /// The standard pipeline histogram ids.
    pub ids: PipelineIds,
    dir: Option<PathBuf>,
    role: String,
    start: Option<Usage>,
}

impl Latency {
    /// The standard pipeline histograms plus `extra` ones, for process `role`.
    pub fn new(args: &ServiceArgs, role: &str, extra: &[&str]) -> anyhow::Result<Self> {
        Self::with_dir(args.latency_dir.clone(), role, extra)
    }

    /// As [`Latency::new`] with an explicit output directory (None = write nothing).
    pub fn with_dir(dir: Option<PathBuf>, role: &str, extra: &[&str]) -> anyhow::Result<Self> {
        let rec = Recorder::pipeline(extra)?;
        let ids = *rec
            .pipeline_ids()
            .ok_or_else(|| anyhow::anyhow!("pipeline recorder without ids"))?;
        Ok(Self {
            rec,
            ids,
            dir,
            role: role.to_string(),
            start: None,
        })
    }

    /// Id of an extra histogram created by [`Latency::new`].
    pub fn id(&self, name: &str) -> anyhow::Result<HistId> {
        self.rec
            .id(name)
            .ok_or_else(|| anyhow::anyhow!("no histogram {name:?}"))
    }

    /// Marks the start of the measured run (CPU time is counted from here): call once, when
    /// the process starts cycling.
    pub fn start(&mut self) {
        self.start = Some(Usage::now());
    }

    /// At exit: writes the histograms with `counters` plus this process's CPU time
    /// (`cpu_us.<role>`, `wall_us.<role>`, `ctx_voluntary.<role>`, `ctx_involuntary.<role>`,
    /// measured since [`Latency::start`]). Errors are logged, not returned: a failed report must
    /// not turn a clean stop into a failure.
    pub fn finish(&self, counters: &[(&str, u64)]) {
        let Some(dir) = &self.dir else {
            return;
        };
        // Serialising and writing takes milliseconds: at normal priority, so that the processes
        // still cycling on this CPU (the CAN egress sends SYNC until it stops) are not delayed.
        leave_realtime();
        let mut map: BTreeMap<String, u64> = counters
            .iter()
            .map(|(k, v)| ((*k).to_string(), *v))
            .collect();
        if let Some(s) = self.start {
            let e = Usage::now();
            let r = &self.role;
            map.insert(format!("cpu_us.{r}"), e.cpu_us.saturating_sub(s.cpu_us));
            map.insert(
                format!("wall_us.{r}"),
                e.wall_ns.saturating_sub(s.wall_ns) / 1000,
            );
            map.insert(
                format!("ctx_voluntary.{r}"),
                e.voluntary.saturating_sub(s.voluntary),
            );
            map.insert(
                format!("ctx_involuntary.{r}"),
                e.involuntary.saturating_sub(s.involuntary),
            );
        }
        match self.rec.write_exit_dir(dir, &self.role, &map) {
            Ok(p) => tracing::debug!(path = %p.display(), "latency histograms written"),
            Err(e) => tracing::error!(error = %e, "cannot write the latency histograms"),
        }
    }
}
