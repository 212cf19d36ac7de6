//! What every process does besides its loop: logging, the termination flag, the readiness line
//! the launcher waits for, its thread name, and the real-time setup (CPU pinning, SCHED_FIFO,
//! mlockall, the CPU wake-up latency limit). Where the OS refuses a real-time setting (no
//! CAP_SYS_NICE, RLIMIT_MEMLOCK, a CPU that does not exist), the process warns and keeps running
//! on normal scheduling: timing degrades, safety does not (the deadlines still hold).

use crate::role::Role;
use microhand_types::config::Config;
use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// The line a service prints on stdout once its ports are open and it is cycling.
pub const READY_LINE: &str = "microhand-ready";

/// Sets up `tracing` to stderr (`RUST_LOG` filters, default `info`) and quiets iceoryx2's own
/// logger to errors. A real-time loop never blocks on its log: lines go through a bounded queue
/// to a writer thread (spawned here, before the process turns real-time, so it runs at normal
/// priority); when the reader of stderr falls behind, lines are dropped, not waited for.
#[must_use = "dropping the guard stops the log writer; keep it until main returns"]
pub fn init_logging(role: &str) -> tracing_appender::non_blocking::WorkerGuard {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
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
pub fn termination_flag() -> std::io::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&flag))?;
    signal_hook::flag::register(signal_hook::consts::SIGINT, Arc::clone(&flag))?;
    Ok(flag)
}

/// True once termination was requested.
pub fn terminating(flag: &AtomicBool) -> bool {
    flag.load(Ordering::Relaxed)
}

/// Tells the launcher this process is ready.
pub fn announce_ready() {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{READY_LINE}");
    let _ = out.flush();
}

/// Names the calling thread `mh-<role>` (`prctl(PR_SET_NAME)`), so that `ps`, `top` and the
/// logs show the role (the kernel keeps 15 bytes).
pub fn set_thread_name(role: Role) {
    let mut name = [0u8; 16];
    let mut n = 0;
    for b in b"mh-".iter().chain(role.name().as_str().as_bytes()) {
        if n < 15 {
            name[n] = *b;
            n += 1;
        }
    }
    // SAFETY: PR_SET_NAME reads a NUL-terminated string of at most 16 bytes; `name` is one.
    unsafe {
        libc::prctl(libc::PR_SET_NAME, name.as_ptr() as libc::c_ulong, 0, 0, 0);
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

/// SCHED_FIFO at `priority` for this process; false when refused.
pub fn set_fifo(priority: u32) -> bool {
    let param = libc::sched_param {
        sched_priority: priority as libc::c_int,
    };
    // SAFETY: sched_setscheduler on this process with a valid sched_param.
    unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) == 0 }
}

/// Back to normal scheduling (SCHED_OTHER), e.g. for the work at exit.
pub fn leave_realtime() {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler on this process with a valid sched_param.
    unsafe {
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &param);
    }
}

/// The real-time setup of `role`: pinned to [`Role::cpus`], SCHED_FIFO at [`Role::priority`],
/// mlockall when `pipeline.lock_memory`.
pub fn apply_realtime(cfg: &Config, role: Role) {
    apply_realtime_on(cfg, &role.cpus(cfg), role.priority(cfg));
}

/// [`apply_realtime`] with explicit CPUs and priority; a refusal is logged, and the process
/// runs on with what it got.
pub fn apply_realtime_on(cfg: &Config, cpus: &[u32], priority: u32) {
    let g = try_realtime_on(cfg, cpus, priority);
    if let Some(Err(error)) = g.pinning {
        tracing::warn!(?cpus, %error, "CPU pinning refused: running unpinned");
    }
    if let Some(Err(error)) = g.mlock {
        tracing::warn!(%error, "mlockall refused: pages may fault in a cycle");
    }
    if let Some(Err(error)) = g.fifo {
        tracing::warn!(
            priority,
            %error,
            "SCHED_FIFO refused: running on normal scheduling (expect larger latency tails)"
        );
    }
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
/// those it creates afterwards), mlockall as `pipeline.lock_memory` says (the whole process),
/// then SCHED_FIFO at `priority` (the calling thread; 0 = leave it). Memory comes first, at
/// normal priority: locking faults every mapped page in, which on a busy disk can take seconds,
/// and at SCHED_FIFO that would starve the CPU it runs on. Nothing is logged: the caller decides
/// what a refusal means.
pub fn try_realtime_on(cfg: &Config, cpus: &[u32], priority: u32) -> RealtimeGrant {
    let pinning = try_pin_to(cpus);
    let mlock = cfg.pipeline.lock_memory.then(|| {
        // SAFETY: mlockall has no memory-safety preconditions.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc == 0 {
            Ok(())
        } else {
            Err(std::io::Error::last_os_error())
        }
    });
    let fifo = (priority > 0).then(|| {
        if set_fifo(priority) {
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
            wall_ns: microhand_types::time::monotonic_ns(),
            cpu_us: us(ru.ru_utime) + us(ru.ru_stime),
            voluntary: ru.ru_nvcsw as u64,
            involuntary: ru.ru_nivcsw as u64,
        }
    }
}
