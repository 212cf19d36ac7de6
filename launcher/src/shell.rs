//! What every service process shares: argument parsing, logging, the termination flag, the
//! readiness line the launcher waits for, and the periodic status report. This is the thin
//! shell around each service's pure `step`; nothing here runs the algorithm.

use microhand_types::config::Config;
use microhand_types::ipc::{self, Outlet, Svc};
use microhand_types::sample::ProcessStatus;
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
}

impl ServiceArgs {
    /// Loads and validates the configuration.
    pub fn load(&self) -> anyhow::Result<Config> {
        Ok(Config::load(self.config.as_deref())?)
    }
}

/// Sets up `tracing` to stderr (`RUST_LOG` filters, default `info`) and quiets iceoryx2's
/// own logger to errors.
pub fn init_logging(role: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .try_init();
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    tracing::debug!(role, "logging up");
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

/// Applies the configured real-time settings: SCHED_FIFO at `pipeline.realtime_priority` and
/// mlockall. Where the OS refuses (no CAP_SYS_NICE, RLIMIT_MEMLOCK), the process warns and keeps
/// running on normal scheduling: timing then degrades, safety does not (deadlines still hold).
pub fn apply_realtime(cfg: &Config) {
    let prio = cfg.pipeline.realtime_priority;
    if prio > 0 {
        let param = libc::sched_param {
            sched_priority: prio as libc::c_int,
        };
        // SAFETY: sched_setscheduler on this process with a valid sched_param.
        let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
        if rc != 0 {
            tracing::warn!(
                priority = prio,
                error = %std::io::Error::last_os_error(),
                "SCHED_FIFO refused: running on normal scheduling (expect larger latency tails)"
            );
        }
    }
    if cfg.pipeline.lock_memory {
        // SAFETY: mlockall has no memory-safety preconditions.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc != 0 {
            tracing::warn!(error = %std::io::Error::last_os_error(), "mlockall refused: pages may fault in a cycle");
        }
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
    pub fn new(node: &iceoryx2::prelude::Node<Svc>, prefix: &str, role: &str) -> anyhow::Result<Self> {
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
