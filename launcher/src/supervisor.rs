//! `microhand up`: starts every process of the pipeline in order, waits until each is ready,
//! forwards their logs, stops them all cleanly on Ctrl-C, SIGTERM or the end of the duration, and
//! exits non-zero if any process failed.
//!
//! Why process groups and `PR_SET_PDEATHSIG`: each child runs in its own process group so that a
//! terminal's Ctrl-C reaches only the launcher, which then stops the children in a safe order
//! (master first, so the slave holds; CAN egress before the drives, so it can quick-stop them;
//! watchdog last). If the launcher itself is killed, the kernel sends SIGTERM to every child
//! (PDEATHSIG), so no pipeline keeps running unsupervised.

use crate::shell;
use anyhow::{Context, bail};
use microhand_types::config::{Config, MasterSource, RestartPolicy};
use microhand_types::ipc;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// `microhand up` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct UpArgs {
    /// Configuration file (default: the built-in config/microhand-a.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Run for this many seconds, then stop (default: until Ctrl-C or SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Master source: `synthetic [SCRIPT]`, `replay FILE` or `udp ADDR`.
    #[arg(long, num_args = 1..=2, value_names = ["KIND", "ARG"])]
    pub source: Vec<String>,
    /// Write every CAN frame sent and received to this candump-format log.
    #[arg(long)]
    pub can_log: Option<PathBuf>,
    /// Directory for the run's effective config, logs and latency histograms
    /// (default: a directory under the system temp dir named after the service prefix).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// Override `pipeline.service_prefix` (isolates concurrent runs, e.g. in tests).
    #[arg(long)]
    pub prefix: Option<String>,
}

/// One pipeline process.
#[derive(Debug, Clone)]
pub struct ProcSpec {
    /// Role (node name suffix).
    pub role: String,
    /// Binary name.
    pub bin: &'static str,
    /// Extra arguments.
    pub args: Vec<String>,
}

/// The processes in start order.
pub fn process_specs(cfg: &Config, can_log: Option<&Path>) -> Vec<ProcSpec> {
    // Start order: the watchdog first; the stages that wait for input; then the drives and the
    // CAN egress, which starts SYNC (from then on few processes start, so start-up churn cannot
    // delay a SYNC); the master, which paces everything, last.
    let mut v = vec![ProcSpec {
        role: "watchdog".into(),
        bin: "microhand-watchdog",
        args: vec![],
    }];
    for (role, bin) in [
        ("tendon", "microhand-tendon"),
        ("slave-ik", "microhand-slave-ik"),
        ("teleop", "microhand-teleop"),
    ] {
        v.push(ProcSpec {
            role: role.into(),
            bin,
            args: vec![],
        });
    }
    if cfg.can.backend == microhand_types::config::CanBackend::Sim {
        for b in 0..cfg.can.bus.len() {
            v.push(ProcSpec {
                role: format!("drive-sim-{b}"),
                bin: "microhand-drive-sim",
                args: vec!["--bus".into(), b.to_string()],
            });
        }
    }
    let mut egress_args = vec![];
    if let Some(p) = can_log {
        egress_args.push("--can-log".into());
        egress_args.push(p.display().to_string());
    }
    v.push(ProcSpec {
        role: "can-egress".into(),
        bin: "microhand-can-egress",
        args: egress_args,
    });
    v.push(ProcSpec {
        role: "master".into(),
        bin: "microhand-master",
        args: vec![],
    });
    v
}

/// Applies the command-line overrides and validates the result.
pub fn effective_config(args: &UpArgs) -> anyhow::Result<Config> {
    let mut cfg = Config::load(args.config.as_deref())?;
    if let Some(p) = &args.prefix {
        cfg.pipeline.service_prefix = p.clone();
    }
    match args.source.as_slice() {
        [] => {}
        [k] if k == "synthetic" => cfg.master_acquisition.source = MasterSource::Synthetic,
        [k, s] if k == "synthetic" => {
            cfg.master_acquisition.source = MasterSource::Synthetic;
            cfg.master_acquisition.synthetic_script = s.clone();
        }
        [k, f] if k == "replay" => {
            cfg.master_acquisition.source = MasterSource::Replay;
            cfg.master_acquisition.replay_file = std::fs::canonicalize(f)
                .with_context(|| format!("replay file {f}"))?
                .display()
                .to_string();
        }
        [k, a] if k == "udp" => {
            cfg.master_acquisition.source = MasterSource::Udp;
            cfg.master_acquisition.udp_bind = a.clone();
        }
        other => {
            bail!("--source takes `synthetic [SCRIPT]`, `replay FILE` or `udp ADDR`, not {other:?}")
        }
    }
    if microhand_master::synthetic::Script::by_name(&cfg.master_acquisition.synthetic_script)
        .is_none()
    {
        bail!(
            "config key `master_acquisition.synthetic_script`: unknown script {:?} (known: {:?})",
            cfg.master_acquisition.synthetic_script,
            microhand_master::synthetic::NAMES
        );
    }
    cfg.validate()?;
    Ok(cfg)
}

/// Makes sure every service binary exists next to the launcher and is not older than it.
///
/// `cargo run` builds only the binary it runs, so when the launcher was started by cargo (the
/// `CARGO` variable is set) and a sibling is missing or stale, it asks the same cargo to build the
/// launcher package's binaries, in the launcher's own profile. Started any other way, a missing
/// binary is an error that says how to build it.
fn ensure_binaries(bin_dir: &Path, specs: &[ProcSpec]) -> anyhow::Result<()> {
    let me = std::env::current_exe()?;
    let my_time = std::fs::metadata(&me).and_then(|m| m.modified()).ok();
    let stale = specs.iter().any(|s| {
        let t = std::fs::metadata(bin_dir.join(s.bin))
            .and_then(|m| m.modified())
            .ok();
        match (t, my_time) {
            (None, _) => true,
            (Some(t), Some(mine)) => t < mine,
            (Some(_), None) => false,
        }
    });
    // Tests and scripted runs that built everything themselves set MICROHAND_NO_BUILD.
    if !stale || std::env::var_os("MICROHAND_NO_BUILD").is_some() {
        return Ok(());
    }
    let (Ok(cargo), Ok(manifest_dir)) =
        (std::env::var("CARGO"), std::env::var("CARGO_MANIFEST_DIR"))
    else {
        let missing: Vec<&str> = specs
            .iter()
            .map(|s| s.bin)
            .filter(|b| !bin_dir.join(b).exists())
            .collect();
        if missing.is_empty() {
            return Ok(());
        }
        bail!(
            "missing service binaries {missing:?} in {}: build them with `cargo build --release`",
            bin_dir.display()
        );
    };
    let release = bin_dir.file_name().is_some_and(|n| n == "release");
    tracing::info!(
        "building the service binaries (cargo build --bins{})",
        if release { " --release" } else { "" }
    );
    let mut c = Command::new(cargo);
    c.args(["build", "--bins", "--manifest-path"])
        .arg(Path::new(&manifest_dir).join("Cargo.toml"));
    if release {
        c.arg("--release");
    }
    let st = c.status().context("running cargo build")?;
    if !st.success() {
        bail!("cargo build of the service binaries failed ({st})");
    }
    Ok(())
}

struct Running {
    spec: ProcSpec,
    child: Child,
    restarts: Vec<Instant>,
}

fn spawn(
    spec: &ProcSpec,
    bin_dir: &Path,
    config: &Path,
    latency_dir: &Path,
    ready_tx: &mpsc::Sender<String>,
    restarted: bool,
) -> anyhow::Result<Child> {
    let path = bin_dir.join(spec.bin);
    let mut cmd = Command::new(&path);
    cmd.arg("--config")
        .arg(config)
        .arg("--latency-dir")
        .arg(latency_dir)
        .args(&spec.args)
        .args(if restarted {
            &["--restarted"][..]
        } else {
            &[][..]
        })
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    {
        use std::os::unix::process::CommandExt;
        cmd.process_group(0);
        // SAFETY: prctl is async-signal-safe; it only sets this child's parent-death signal.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
    }
    let mut child = cmd.spawn().with_context(|| {
        format!(
            "cannot start {} (build it with `cargo build --release`)",
            path.display()
        )
    })?;
    let role = spec.role.clone();
    if let Some(out) = child.stdout.take() {
        let tx = ready_tx.clone();
        let role = role.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if line.trim() == shell::READY_LINE {
                    let _ = tx.send(role.clone());
                } else {
                    eprintln!("[{role}] {line}");
                }
            }
        });
    }
    if let Some(err) = child.stderr.take() {
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                eprintln!("[{role}] {line}");
            }
        });
    }
    Ok(child)
}

fn signal(child: &Child, sig: i32) {
    if let Ok(pid) = i32::try_from(child.id()) {
        // SAFETY: kill(2) with a pid we own; no memory is involved.
        unsafe {
            libc::kill(pid, sig);
        }
    }
}

fn stop_all(running: &mut [Running]) -> Vec<(String, Option<i32>)> {
    let mut results = Vec::new();
    // Master first (the slave holds), then the stages, then the CAN egress (it quick-stops the
    // drives), then the drives, the watchdog last.
    let rank = |role: &str| match role {
        "master" => 0,
        "teleop" => 1,
        "slave-ik" => 2,
        "tendon" => 3,
        "can-egress" => 4,
        "watchdog" => 6,
        _ => 5,
    };
    running.sort_by_key(|r| rank(&r.spec.role));
    for r in running.iter_mut() {
        if let Ok(Some(st)) = r.child.try_wait() {
            results.push((r.spec.role.clone(), st.code()));
            continue;
        }
        signal(&r.child, libc::SIGTERM);
        let deadline = Instant::now() + Duration::from_secs(3);
        let code = loop {
            match r.child.try_wait() {
                Ok(Some(st)) => break st.code(),
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(5))
                }
                _ => {
                    tracing::warn!(role = %r.spec.role, "did not stop on SIGTERM, killing");
                    let _ = r.child.kill();
                    break r.child.wait().ok().and_then(|s| s.code());
                }
            }
        };
        results.push((r.spec.role.clone(), code));
    }
    results
}

/// Runs `microhand up`. Returns the process exit code.
pub fn up(args: &UpArgs) -> anyhow::Result<i32> {
    let cfg = effective_config(args)?;
    let loads = microhand_can::busload::check(&cfg)?;
    for l in &loads {
        tracing::info!("{l}");
    }
    let prefix = cfg.pipeline.service_prefix.clone();
    let run_dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| std::env::temp_dir().join(format!("microhand-{prefix}")));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("run dir {}", run_dir.display()))?;
    let latency_dir = run_dir.join("latency");
    std::fs::create_dir_all(&latency_dir)?;
    let config_path = run_dir.join("config.toml");
    std::fs::write(&config_path, toml::to_string(&cfg)?)?;
    let cleaned = ipc::remove_stale(&prefix);
    if cleaned > 0 {
        tracing::info!(
            cleaned,
            "removed resources of dead processes of an earlier run"
        );
    }
    let bin_dir = std::env::current_exe()?
        .parent()
        .map(Path::to_path_buf)
        .context("launcher has no directory")?;
    let specs = process_specs(&cfg, args.can_log.as_deref());
    ensure_binaries(&bin_dir, &specs)?;
    let _wakeup_latency = crate::shell::hold_cpu_wakeup_latency(&cfg);
    let term = shell::termination_flag()?;
    let (ready_tx, ready_rx) = mpsc::channel::<String>();
    let mut running: Vec<Running> = Vec::new();
    let mut failed: Option<String> = None;
    for spec in &specs {
        let child = match spawn(spec, &bin_dir, &config_path, &latency_dir, &ready_tx, false) {
            Ok(c) => c,
            Err(e) => {
                failed = Some(format!("{e:#}"));
                break;
            }
        };
        running.push(Running {
            spec: spec.clone(),
            child,
            restarts: Vec::new(),
        });
        let deadline = Instant::now() + Duration::from_secs(15);
        let ok = loop {
            match ready_rx.recv_timeout(Duration::from_millis(20)) {
                Ok(role) if role == spec.role => break true,
                Ok(_) => {}
                Err(_) => {}
            }
            if let Some(r) = running.last_mut() {
                if let Ok(Some(st)) = r.child.try_wait() {
                    failed = Some(format!("{} exited during start-up ({st})", spec.role));
                    break false;
                }
            }
            if Instant::now() > deadline {
                failed = Some(format!("{} did not become ready within 15 s", spec.role));
                break false;
            }
            if shell::terminating(&term) {
                failed = Some("interrupted during start-up".into());
                break false;
            }
        };
        if !ok {
            break;
        }
        tracing::info!(role = %spec.role, pid = running.last().map(|r| r.child.id()), "ready");
    }
    if failed.is_none() {
        tracing::info!(prefix = %prefix, run_dir = %run_dir.display(), "pipeline running");
        println!("{}", shell::READY_LINE);
        let start = Instant::now();
        'run: loop {
            std::thread::sleep(Duration::from_millis(10));
            if shell::terminating(&term) {
                tracing::info!("termination requested, stopping");
                break;
            }
            if args
                .duration
                .is_some_and(|d| start.elapsed().as_secs_f64() >= d)
            {
                tracing::info!("duration reached, stopping");
                break;
            }
            for r in running.iter_mut() {
                if let Ok(Some(st)) = r.child.try_wait() {
                    let role = r.spec.role.clone();
                    let window = Duration::from_secs_f64(cfg.supervision.restart_window_s);
                    r.restarts.retain(|t| t.elapsed() < window);
                    let policy = cfg.supervision.policy(&role);
                    if policy == RestartPolicy::Never
                        || r.restarts.len() >= cfg.supervision.max_restarts as usize
                    {
                        failed = Some(format!(
                            "{role} exited unexpectedly ({st}); policy {policy:?}, {} restart(s) in the window",
                            r.restarts.len()
                        ));
                        break 'run;
                    }
                    tracing::error!(
                        role = %role,
                        status = %st,
                        restart = r.restarts.len() + 1,
                        max = cfg.supervision.max_restarts,
                        "process died: restarting it (motion stays stopped until the operator resets and engages)"
                    );
                    ipc::remove_stale(&prefix);
                    match spawn(
                        &r.spec,
                        &bin_dir,
                        &config_path,
                        &latency_dir,
                        &ready_tx,
                        true,
                    ) {
                        Ok(c) => {
                            r.child = c;
                            r.restarts.push(Instant::now());
                        }
                        Err(e) => {
                            failed = Some(format!("restart of {role} failed: {e:#}"));
                            break 'run;
                        }
                    }
                }
            }
            // Readiness lines of restarted processes.
            while let Ok(role) = ready_rx.try_recv() {
                tracing::info!(role = %role, "ready again");
            }
        }
    }
    if let Some(f) = &failed {
        tracing::error!("{f}");
    }
    let results = stop_all(&mut running);
    let cleaned = ipc::remove_stale(&prefix);
    if cleaned > 0 {
        tracing::info!(cleaned, "removed resources of killed processes");
    }
    let mut bad = failed.is_some();
    for (role, code) in &results {
        if *code != Some(0) {
            tracing::error!(role = %role, code = ?code, "process did not exit cleanly");
            bad = true;
        }
    }
    Ok(if bad { 1 } else { 0 })
}

/// A pipeline started programmatically (by `microhand bench`): the processes of `specs`, in
/// order, each waited for until ready, with the given configuration file and latency directory;
/// stopped in the safe order by [`Pipeline::stop`]. No restarts: a process that exits is a
/// failed run ([`Pipeline::check`]).
pub struct Pipeline {
    running: Vec<Running>,
}

impl Pipeline {
    /// Starts `specs` in order (binaries next to this executable). On any failure the processes
    /// already started are stopped and the error says which one failed.
    pub fn start(
        specs: &[ProcSpec],
        config_path: &Path,
        latency_dir: &Path,
        term: &std::sync::atomic::AtomicBool,
    ) -> anyhow::Result<Self> {
        let bin_dir = std::env::current_exe()?
            .parent()
            .map(Path::to_path_buf)
            .context("launcher has no directory")?;
        ensure_binaries(&bin_dir, specs)?;
        std::fs::create_dir_all(latency_dir)
            .with_context(|| format!("latency dir {}", latency_dir.display()))?;
        let (ready_tx, ready_rx) = mpsc::channel::<String>();
        let mut p = Self {
            running: Vec::new(),
        };
        for spec in specs {
            let child = match spawn(spec, &bin_dir, config_path, latency_dir, &ready_tx, false) {
                Ok(c) => c,
                Err(e) => {
                    p.stop();
                    return Err(e);
                }
            };
            p.running.push(Running {
                spec: spec.clone(),
                child,
                restarts: Vec::new(),
            });
            let deadline = Instant::now() + Duration::from_secs(15);
            let failure = loop {
                if let Ok(role) = ready_rx.recv_timeout(Duration::from_millis(10))
                    && role == spec.role
                {
                    break None;
                }
                if let Some(r) = p.running.last_mut()
                    && let Ok(Some(st)) = r.child.try_wait()
                {
                    break Some(format!("{} exited during start-up ({st})", spec.role));
                }
                if Instant::now() > deadline {
                    break Some(format!("{} did not become ready within 15 s", spec.role));
                }
                if term.load(std::sync::atomic::Ordering::Relaxed) {
                    break Some("interrupted during start-up".into());
                }
            };
            if let Some(f) = failure {
                p.stop();
                bail!("{f}");
            }
        }
        Ok(p)
    }

    /// Role and process id of every process, in start order.
    pub fn pids(&self) -> Vec<(String, u32)> {
        self.running
            .iter()
            .map(|r| (r.spec.role.clone(), r.child.id()))
            .collect()
    }

    /// The first process that exited by itself, with its status, if any.
    pub fn check(&mut self) -> Option<String> {
        for r in self.running.iter_mut() {
            if let Ok(Some(st)) = r.child.try_wait() {
                return Some(format!("{} exited unexpectedly ({st})", r.spec.role));
            }
        }
        None
    }

    /// Stops every process (SIGTERM in the safe order of `microhand up`; SIGKILL after 3 s) and
    /// returns each role's exit code.
    pub fn stop(&mut self) -> Vec<(String, Option<i32>)> {
        let results = stop_all(&mut self.running);
        self.running.clear();
        results
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        if !self.running.is_empty() {
            self.stop();
        }
    }
}
