//! `microhand up`: starts every process of the pipeline in order, waits until each is ready,
//! forwards their logs, stops them all cleanly on Ctrl-C, SIGTERM or the end of the duration, and
//! exits non-zero if any process failed.
//!
//! Why process groups and `PR_SET_PDEATHSIG`: each child runs in its own process group so that a
//! terminal's Ctrl-C reaches only the launcher, which then stops the children in a safe order
//! (master first, so the slave holds; CAN egress before the drives, so it can quick-stop them;
//! watchdog last). If the launcher itself is killed, the kernel sends SIGTERM to every child
//! (PDEATHSIG), so no pipeline keeps running unsupervised.

use crate::service::TransportKind;
use anyhow::{Context, bail};
use microhand_runtime::Role;
use microhand_runtime::process::{self, READY_LINE};
use microhand_types::config::{Config, MasterSource, RawConfig, RestartPolicy};
use microhand_types::ipc;
use std::io::{BufRead, BufReader, Write};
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
    /// Override one configuration key, `SECTION.KEY=VALUE` (VALUE in TOML syntax, e.g.
    /// `watchdog.stage_timeout_us=5000`, `pipeline.chain_cpus=[]`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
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
    /// How the processes exchange samples: iceoryx2 (the product), sockets (the classic
    /// design), local (every stage in one thread of one process).
    #[arg(long, value_enum, default_value_t = TransportKind::Iceoryx2)]
    pub transport: TransportKind,
    /// Record every topic into this MCAP file (`microhand record`, one more process at normal
    /// priority; iceoryx2 only). The recorder is an observer: if it dies the run goes on.
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Seconds of the host check at start (`microhand doctor`'s probes at the pipeline's
    /// priorities and CPUs; it warns when this host cannot run the configuration); 0 skips it.
    #[arg(long, default_value_t = 1.0)]
    pub host_check_s: f64,
}

/// One process of a pipeline: `microhand service <args>`.
#[derive(Debug, Clone)]
pub struct ProcSpec {
    /// Name in logs and reports (the role's name, or `all` for the one-thread pipeline).
    pub name: String,
    /// The role (None for the one-thread pipeline).
    pub role: Option<Role>,
    /// Arguments after `microhand service`, or after `microhand record` for the recorder.
    pub args: Vec<String>,
}

impl ProcSpec {
    /// The flight recorder (`microhand record --out FILE`): not a stage (no role), an observer.
    pub fn recorder(out: &Path) -> Self {
        Self {
            name: "recorder".into(),
            role: None,
            args: vec!["--out".into(), out.display().to_string()],
        }
    }

    /// Extra consumers of every chain topic (`microhand service observers`, for the bench).
    pub fn observers(layout: &Layout, consumers: u32) -> Self {
        let mut args = vec![
            crate::service::OBSERVERS.to_string(),
            "--consumers".into(),
            consumers.to_string(),
            "--transport".into(),
            layout.transport.name().to_string(),
        ];
        if let Some(d) = &layout.socket_dir {
            args.push("--socket-dir".into());
            args.push(d.display().to_string());
        }
        Self {
            name: crate::service::OBSERVERS.into(),
            role: None,
            args,
        }
    }

    /// The recorder is the only process that is not `microhand service`.
    fn is_recorder(&self) -> bool {
        self.name == "recorder"
    }
}

/// How a pipeline's processes are laid out.
#[derive(Debug, Clone, Default)]
pub struct Layout {
    /// The transport.
    pub transport: TransportKind,
    /// The sockets' directory (`sockets`).
    pub socket_dir: Option<PathBuf>,
    /// The CAN egress's candump log.
    pub can_log: Option<PathBuf>,
}

/// The processes of a pipeline in start order ([`Role::all`]); with the local transport, the
/// one process that runs them all.
pub fn process_specs(cfg: &Config, layout: &Layout) -> Vec<ProcSpec> {
    let mut common = vec![
        "--transport".to_string(),
        layout.transport.name().to_string(),
    ];
    if let Some(d) = &layout.socket_dir {
        common.push("--socket-dir".into());
        common.push(d.display().to_string());
    }
    let can_log = |args: &mut Vec<String>| {
        if let Some(p) = &layout.can_log {
            args.push("--can-log".into());
            args.push(p.display().to_string());
        }
    };
    if layout.transport == TransportKind::Local {
        let mut args = vec!["all".to_string()];
        args.extend(common);
        can_log(&mut args);
        return vec![ProcSpec {
            name: "all".into(),
            role: None,
            args,
        }];
    }
    Role::all(cfg)
        .into_iter()
        .map(|role| {
            let mut args = vec![role.name().to_string()];
            args.extend(common.iter().cloned());
            if role == Role::CanEgress {
                can_log(&mut args);
            }
            ProcSpec {
                name: role.name().to_string(),
                role: Some(role),
                args,
            }
        })
        .collect()
}

/// Applies the command-line overrides (typed, through [`RawConfig::set`]) and validates.
pub fn effective_config(args: &UpArgs) -> anyhow::Result<Config> {
    let mut raw = RawConfig::read(args.config.as_deref())?;
    if let Some(p) = &args.prefix {
        raw.pipeline.service_prefix = p.clone();
    }
    let ma = &mut raw.master_acquisition;
    match args.source.as_slice() {
        [] => {}
        [k] if k == "synthetic" => ma.source = MasterSource::Synthetic,
        [k, s] if k == "synthetic" => {
            ma.source = MasterSource::Synthetic;
            ma.synthetic_script = s.clone();
        }
        [k, f] if k == "replay" => {
            ma.source = MasterSource::Replay;
            ma.replay_file = std::fs::canonicalize(f)
                .with_context(|| format!("replay file {f}"))?
                .display()
                .to_string();
        }
        [k, a] if k == "udp" => {
            ma.source = MasterSource::Udp;
            ma.udp_bind = a.clone();
        }
        other => {
            bail!("--source takes `synthetic [SCRIPT]`, `replay FILE` or `udp ADDR`, not {other:?}")
        }
    }
    raw.set_all(&args.set)?;
    Ok(raw.validate()?)
}

struct Running {
    spec: ProcSpec,
    child: Child,
    restarts: Vec<Instant>,
    /// An observer that exited (the recorder): no longer watched.
    gone: bool,
}

/// Writes one line of a child's output to our stderr. A failed write (a closed pipe, a full
/// disk) drops the line: logging must never stop the launcher, and with it the robot.
fn forward(name: &str, line: &str) {
    let mut err = std::io::stderr().lock();
    let _ = writeln!(err, "[{name}] {line}");
}

fn spawn(
    spec: &ProcSpec,
    config: &Path,
    latency_dir: &Path,
    ready_tx: &mpsc::Sender<String>,
    restarted: bool,
) -> anyhow::Result<Child> {
    let me = std::env::current_exe().context("the launcher's own executable")?;
    let mut cmd = Command::new(&me);
    if spec.is_recorder() {
        cmd.arg("record")
            .args(&spec.args)
            .arg("--config")
            .arg(config);
    } else {
        cmd.arg("service")
            .args(&spec.args)
            .arg("--config")
            .arg(config)
            .arg("--latency-dir")
            .arg(latency_dir)
            .args(if restarted {
                &["--restarted"][..]
            } else {
                &[][..]
            });
    }
    cmd.stdin(Stdio::null())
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
    let mut child = cmd
        .spawn()
        .with_context(|| format!("cannot start {} service {}", me.display(), spec.name))?;
    let name = spec.name.clone();
    if let Some(out) = child.stdout.take() {
        let tx = ready_tx.clone();
        let name = name.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if line.trim() == READY_LINE {
                    let _ = tx.send(name.clone());
                } else {
                    forward(&name, &line);
                }
            }
        });
    }
    if let Some(err) = child.stderr.take() {
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                forward(&name, &line);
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

/// Stops every process in the safe order ([`Role::stop_rank`]: master first, so the slave
/// holds; the CAN egress before the drives, so it can quick-stop them; the watchdog last):
/// SIGTERM, then SIGKILL after 3 s. Returns each process's exit code.
fn stop_all(running: &mut [Running]) -> Vec<(String, Option<i32>)> {
    let mut results = Vec::new();
    // The recorder last, so that it records the stop.
    running.sort_by_key(|r| {
        (
            r.spec.is_recorder(),
            r.spec.role.map_or(0, |r| r.stop_rank()),
        )
    });
    for r in running.iter_mut() {
        if let Ok(Some(st)) = r.child.try_wait() {
            results.push((r.spec.name.clone(), st.code()));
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
                    tracing::warn!(process = %r.spec.name, "did not stop on SIGTERM, killing");
                    let _ = r.child.kill();
                    break r.child.wait().ok().and_then(|s| s.code());
                }
            }
        };
        results.push((r.spec.name.clone(), code));
    }
    results
}

/// Starts `spec` and waits for its readiness line (15 s at most).
fn start_one(
    spec: &ProcSpec,
    config: &Path,
    latency_dir: &Path,
    ready_tx: &mpsc::Sender<String>,
    ready_rx: &mpsc::Receiver<String>,
    term: &std::sync::atomic::AtomicBool,
    running: &mut Vec<Running>,
) -> Result<(), String> {
    let child = spawn(spec, config, latency_dir, ready_tx, false).map_err(|e| format!("{e:#}"))?;
    running.push(Running {
        spec: spec.clone(),
        child,
        restarts: Vec::new(),
        gone: false,
    });
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        if let Ok(name) = ready_rx.recv_timeout(Duration::from_millis(10))
            && name == spec.name
        {
            return Ok(());
        }
        if let Some(r) = running.last_mut()
            && let Ok(Some(st)) = r.child.try_wait()
        {
            return Err(format!("{} exited during start-up ({st})", spec.name));
        }
        if Instant::now() > deadline {
            return Err(format!("{} did not become ready within 15 s", spec.name));
        }
        if process::terminating(term) {
            return Err("interrupted during start-up".into());
        }
    }
}

/// Runs `microhand up`. Returns the process exit code.
pub fn up(args: &UpArgs) -> anyhow::Result<i32> {
    crate::preflight::check_duration(args.duration)?;
    let cfg = effective_config(args)?;
    let loads = crate::preflight::check_config(&cfg)?;
    crate::preflight::check_can_log(args.can_log.as_deref())?;
    if args.transport == TransportKind::Iceoryx2 {
        crate::preflight::check_prefix_free(&cfg.pipeline.service_prefix)?;
    }
    for l in &loads {
        tracing::info!("{l}");
    }
    if !(args.host_check_s.is_finite() && (0.0..=60.0).contains(&args.host_check_s)) {
        bail!("--host-check-s must be 0..=60 s");
    }
    if args.host_check_s > 0.0 {
        match crate::doctor::quick_check(&cfg, Duration::from_secs_f64(args.host_check_s)) {
            Ok(r) if r.can_run => {
                tracing::info!("{}", crate::doctor::summary_paragraph(&r));
            }
            Ok(r) => tracing::warn!(
                "{} (`microhand doctor --seconds 60` measures longer)",
                crate::doctor::summary_paragraph(&r)
            ),
            Err(e) => tracing::warn!(error = %e, "host check failed; starting without it"),
        }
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
    let iceoryx2 = args.transport == TransportKind::Iceoryx2;
    if iceoryx2 {
        let cleaned = ipc::remove_stale(&prefix);
        if cleaned > 0 {
            tracing::info!(
                cleaned,
                "removed resources of dead processes of an earlier run"
            );
        }
    }
    let layout = Layout {
        transport: args.transport,
        socket_dir: (args.transport == TransportKind::Sockets).then(|| run_dir.join("sockets")),
        can_log: args.can_log.clone(),
    };
    if let Some(log) = &args.can_log {
        // Empty at the start of the run; the egress appends (a restart continues the log).
        std::fs::File::create(log).with_context(|| format!("--can-log {}", log.display()))?;
    }
    let mut specs = process_specs(&cfg, &layout);
    if let Some(out) = &args.record {
        if !iceoryx2 {
            bail!("--record needs the iceoryx2 transport (the recorder subscribes to its topics)");
        }
        // First, so that it sees the pipeline from its first sample.
        specs.insert(0, ProcSpec::recorder(out));
    }
    let _wakeup_latency = process::hold_cpu_wakeup_latency(&cfg);
    let term = process::termination_flag()?;
    let (ready_tx, ready_rx) = mpsc::channel::<String>();
    let mut running: Vec<Running> = Vec::new();
    let mut failed: Option<String> = None;
    for spec in &specs {
        if let Err(f) = start_one(
            spec,
            &config_path,
            &latency_dir,
            &ready_tx,
            &ready_rx,
            &term,
            &mut running,
        ) {
            failed = Some(f);
            break;
        }
        tracing::info!(process = %spec.name, pid = running.last().map(|r| r.child.id()), "ready");
    }
    if failed.is_none() {
        tracing::info!(prefix = %prefix, transport = args.transport.name(), run_dir = %run_dir.display(), "pipeline running");
        // A closed stdout (`| head -1`) must not stop the pipeline: the line is dropped.
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{READY_LINE}").and_then(|()| out.flush());
        drop(out);
        let start = Instant::now();
        'run: loop {
            std::thread::sleep(Duration::from_millis(10));
            if process::terminating(&term) {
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
                if r.gone {
                    continue;
                }
                if let Ok(Some(st)) = r.child.try_wait() {
                    let name = r.spec.name.clone();
                    if r.spec.is_recorder() {
                        // An observer: the robot does not depend on it. Reported, not restarted
                        // (a new file would hide the gap).
                        tracing::error!(status = %st, "the recorder exited: the run goes on unrecorded");
                        r.gone = true;
                        continue;
                    }
                    let window = Duration::from_secs_f64(cfg.supervision.restart_window_s);
                    r.restarts.retain(|t| t.elapsed() < window);
                    let policy = r
                        .spec
                        .role
                        .map_or(RestartPolicy::Never, |role| role.restart_policy(&cfg));
                    if policy == RestartPolicy::Never
                        || r.restarts.len() >= cfg.supervision.max_restarts as usize
                    {
                        failed = Some(format!(
                            "{name} exited unexpectedly ({st}); policy {policy:?}, {} restart(s) in the window",
                            r.restarts.len()
                        ));
                        break 'run;
                    }
                    tracing::error!(
                        process = %name,
                        status = %st,
                        restart = r.restarts.len() + 1,
                        max = cfg.supervision.max_restarts,
                        "process died: restarting it (motion stays stopped until the operator resets and engages)"
                    );
                    if iceoryx2 {
                        ipc::remove_stale(&prefix);
                    }
                    match spawn(&r.spec, &config_path, &latency_dir, &ready_tx, true) {
                        Ok(c) => {
                            r.child = c;
                            r.restarts.push(Instant::now());
                        }
                        Err(e) => {
                            failed = Some(format!("restart of {name} failed: {e:#}"));
                            break 'run;
                        }
                    }
                }
            }
            // Readiness lines of restarted processes.
            while let Ok(name) = ready_rx.try_recv() {
                tracing::info!(process = %name, "ready again");
            }
        }
    }
    if let Some(f) = &failed {
        tracing::error!("{f}");
    }
    // The run's safety summary, read while the watchdog still publishes.
    let summary = if iceoryx2 {
        ipc::node(&prefix, &format!("up-summary-{}", std::process::id()))
            .ok()
            .and_then(|n| crate::availability::read(&n, &prefix, Duration::from_millis(200)).ok())
            .flatten()
            .map(|s| crate::availability::Summary::of(&s))
    } else {
        None
    };
    let results = stop_all(&mut running);
    if let Some(s) = &summary {
        tracing::info!(summary = %s, "end of run");
        // A closed stdout (`up | head -1`) must not turn a clean run into a failed one.
        let mut out = std::io::stdout().lock();
        let _ = writeln!(out, "{s}").and_then(|()| out.flush());
    }
    if iceoryx2 {
        let cleaned = ipc::remove_stale(&prefix);
        if cleaned > 0 {
            tracing::info!(cleaned, "removed resources of killed processes");
        }
    }
    let mut bad = failed.is_some();
    for (name, code) in &results {
        if *code != Some(0) && name == "recorder" {
            tracing::error!(code = ?code, "the recorder did not exit cleanly: the file may lack its summary (its complete chunks are readable)");
        } else if *code != Some(0) {
            tracing::error!(process = %name, code = ?code, "process did not exit cleanly");
            bad = true;
        }
    }
    process::log_report();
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
    /// Starts `specs` in order. On any failure the processes already started are stopped and
    /// the error says which one failed.
    pub fn start(
        specs: &[ProcSpec],
        config_path: &Path,
        latency_dir: &Path,
        term: &std::sync::atomic::AtomicBool,
    ) -> anyhow::Result<Self> {
        std::fs::create_dir_all(latency_dir)
            .with_context(|| format!("latency dir {}", latency_dir.display()))?;
        let (ready_tx, ready_rx) = mpsc::channel::<String>();
        let mut p = Self {
            running: Vec::new(),
        };
        for spec in specs {
            if let Err(f) = start_one(
                spec,
                config_path,
                latency_dir,
                &ready_tx,
                &ready_rx,
                term,
                &mut p.running,
            ) {
                p.stop();
                bail!("{f}");
            }
        }
        Ok(p)
    }

    /// Name and process id of every process, in start order.
    pub fn pids(&self) -> Vec<(String, u32)> {
        self.running
            .iter()
            .map(|r| (r.spec.name.clone(), r.child.id()))
            .collect()
    }

    /// The first process that exited by itself, with its status, if any.
    pub fn check(&mut self) -> Option<String> {
        for r in self.running.iter_mut() {
            if let Ok(Some(st)) = r.child.try_wait() {
                return Some(format!("{} exited unexpectedly ({st})", r.spec.name));
            }
        }
        None
    }

    /// Stops every process (SIGTERM in the safe order of `microhand up`; SIGKILL after 3 s) and
    /// returns each one's exit code.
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
