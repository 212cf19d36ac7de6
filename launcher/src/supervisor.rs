//! `microhand up`: starts every process of the pipeline in order, waits until each is ready,
//! forwards their logs, stops them all cleanly on Ctrl-C, SIGTERM or the end of the duration, and
//! exits non-zero if any process failed.
//!
//! Why process groups and `PR_SET_PDEATHSIG`: each child runs in its own process group so that a
//! terminal's Ctrl-C reaches only the launcher, which then stops the children in a safe order
//! (master first, so the slave holds; CAN egress before the drives, so it can quick-stop them;
//! watchdog last). If the launcher itself is killed, the kernel sends SIGTERM to every child
//! (PDEATHSIG), so no pipeline keeps running unsupervised.
//!
//! Every run gets its own directory ([`crate::rundir`]): the launcher reads each child's
//! stdout and stderr on threads of its own and writes every line both to its terminal and to
//! `logs/<process>.<incarnation>.log` (a failed write, e.g. a full disk, is counted and
//! reported at the end, never fatal, and never blocks a child, whose own logging is lossy and
//! non-blocking), and records each death and restart in `events.jsonl`.

use crate::service::TransportKind;
use anyhow::{Context, bail};
use microhand_runtime::Role;
use microhand_runtime::events::{self, Event};
use microhand_runtime::process::{self, READY_LINE};
use microhand_types::config::{Config, MasterSource, NetworkRole, RawConfig, RestartPolicy};
use microhand_types::ipc;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, mpsc};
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
    /// Write every CAN frame sent and received to this candump-format log (default: `can.log`
    /// in the run directory).
    #[arg(long)]
    pub can_log: Option<PathBuf>,
    /// Force the run directory (refused if it exists and is not empty); default: a new
    /// `<prefix>-<UTC start>` under --run-base.
    #[arg(long, conflicts_with = "run_base")]
    pub run_dir: Option<PathBuf>,
    /// Where each run gets its own directory, with a `latest` link (default:
    /// `$XDG_STATE_HOME/microhand/runs`, else `/tmp/microhand/runs`).
    #[arg(long)]
    pub run_base: Option<PathBuf>,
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
    /// Which side of a two-host run this host is: `local` (one host, default), `console`
    /// (master acquisition and the bridge; needs --peer) or `patient` (the bridge, the master
    /// stage on the bridged samples, teleop .. CAN egress, drives, watchdog).
    #[arg(long, value_enum)]
    pub role: Option<RoleArg>,
    /// The patient side's zenoh endpoint the console connects to (`udp/ADDR:PORT`); on the
    /// patient side, where its bridge listens (default `network.listen_endpoint`).
    #[arg(long, value_name = "ENDPOINT")]
    pub peer: Option<String>,
    /// Seconds of the host check at start (`microhand doctor`'s probes at the pipeline's
    /// priorities and CPUs; it warns when this host cannot run the configuration); 0 skips it.
    #[arg(long, default_value_t = 1.0)]
    pub host_check_s: f64,
}

/// `microhand up --role`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum RoleArg {
    /// One host.
    Local,
    /// The surgeon's console.
    Console,
    /// The patient side.
    Patient,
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

    /// The two-host bridge (`microhand bridge`): not a stage; if it dies the run stops (the
    /// patient side's master input is gone, the console's link is).
    pub fn bridge() -> Self {
        Self {
            name: "bridge".into(),
            role: None,
            args: Vec::new(),
        }
    }

    /// The recorder is not `microhand service`.
    fn is_recorder(&self) -> bool {
        self.name == "recorder"
    }

    /// The bridge is not `microhand service` either.
    fn is_bridge(&self) -> bool {
        self.name == "bridge"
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
    let side = cfg.network.role;
    let mut specs: Vec<ProcSpec> = Role::all(cfg)
        .into_iter()
        // The console host runs only the master acquisition (and the bridge); the patient side
        // everything else, its master stage on the bridged samples.
        .filter(|r| side != NetworkRole::Console || *r == Role::Master)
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
        .collect();
    match side {
        NetworkRole::Local => {}
        // Before the master stage: its samples cross from the first cycle on.
        NetworkRole::Console => specs.insert(0, ProcSpec::bridge()),
        // After the pipeline, before the master stage (which samples what it brings).
        NetworkRole::Patient => {
            let at = specs
                .iter()
                .position(|p| p.role == Some(Role::Master))
                .unwrap_or(specs.len());
            specs.insert(at, ProcSpec::bridge());
        }
    }
    specs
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
    match args.role {
        None => {}
        Some(RoleArg::Local) => raw.network.role = NetworkRole::Local,
        Some(RoleArg::Console) => raw.network.role = NetworkRole::Console,
        Some(RoleArg::Patient) => {
            raw.network.role = NetworkRole::Patient;
            raw.master_acquisition.source = MasterSource::Bridge;
        }
    }
    if let Some(p) = &args.peer {
        match raw.network.role {
            NetworkRole::Patient => raw.network.listen_endpoint = p.clone(),
            NetworkRole::Console => raw.network.peer_endpoint = p.clone(),
            NetworkRole::Local => bail!("--peer is for --role console or --role patient"),
        }
    }
    Ok(raw.validate()?)
}

struct Running {
    spec: ProcSpec,
    child: Child,
    restarts: Vec<Instant>,
    /// 1 at the first start, +1 per restart.
    incarnation: u32,
    /// An observer that exited (the recorder): no longer watched.
    gone: bool,
}

/// What every process of a run is started with.
#[derive(Debug, Clone)]
pub struct SpawnCtx {
    /// The effective configuration file.
    pub config: PathBuf,
    /// The latency directory.
    pub latency_dir: PathBuf,
    /// The run's event log (None: no events, e.g. `microhand bench`).
    pub events: Option<PathBuf>,
    /// The run directory whose `logs/` receives every process's output (None: terminal only).
    pub run_dir: Option<PathBuf>,
}

/// Log lines (or parts) the launcher could not write to the run directory (full disk), since
/// start.
static LOG_WRITE_FAILURES: AtomicU64 = AtomicU64::new(0);

/// Log lines not written to the run directory's logs (full disk, ...), since start.
pub fn log_write_failures() -> u64 {
    LOG_WRITE_FAILURES.load(Ordering::Relaxed)
}

/// One process incarnation's log file, shared by its stdout and stderr readers.
type LogFile = Arc<Mutex<Option<std::fs::File>>>;

/// Writes one line of a child's output to our stderr and to its log file. A failed write (a
/// closed pipe, a full disk) drops the line and is counted: logging must never stop the
/// launcher, and with it the robot.
fn forward(name: &str, line: &str, file: &LogFile) {
    {
        let mut err = std::io::stderr().lock();
        let _ = writeln!(err, "[{name}] {line}");
    }
    if let Ok(mut f) = file.lock()
        && let Some(f) = f.as_mut()
    {
        let mut l = crate::rundir::strip_ansi(line).into_owned();
        l.push('\n');
        // One write per line: the file never holds half of a line of another stream.
        if f.write_all(l.as_bytes()).is_err()
            && LOG_WRITE_FAILURES.fetch_add(1, Ordering::Relaxed) == 0
        {
            tracing::error!(
                process = name,
                "cannot write to the run's log file (full disk?): lines are counted and dropped"
            );
        }
    }
}

fn spawn(
    spec: &ProcSpec,
    ctx: &SpawnCtx,
    ready_tx: &mpsc::Sender<String>,
    incarnation: u32,
) -> anyhow::Result<Child> {
    let restarted = incarnation > 1;
    let config = ctx.config.as_path();
    let me = std::env::current_exe().context("the launcher's own executable")?;
    let mut cmd = Command::new(&me);
    if spec.is_recorder() {
        cmd.arg("record")
            .args(&spec.args)
            .arg("--config")
            .arg(config);
    } else if spec.is_bridge() {
        cmd.arg("bridge").arg("--config").arg(config);
    } else {
        cmd.arg("service")
            .args(&spec.args)
            .arg("--config")
            .arg(config)
            .arg("--latency-dir")
            .arg(&ctx.latency_dir)
            .arg("--incarnation")
            .arg(incarnation.to_string())
            .args(if restarted {
                &["--restarted"][..]
            } else {
                &[][..]
            });
        if let Some(e) = &ctx.events {
            cmd.arg("--events").arg(e);
        }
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
    let file: LogFile = Arc::new(Mutex::new(None));
    if let Some(dir) = &ctx.run_dir {
        let path = crate::rundir::log_path(dir, &name, incarnation);
        match std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
        {
            Ok(f) => {
                if let Ok(mut g) = file.lock() {
                    *g = Some(f);
                }
            }
            Err(e) => {
                LOG_WRITE_FAILURES.fetch_add(1, Ordering::Relaxed);
                tracing::error!(path = %path.display(), error = %e, "no log file for this process: terminal only");
            }
        }
    }
    if let Some(out) = child.stdout.take() {
        let tx = ready_tx.clone();
        let name = name.clone();
        let file = Arc::clone(&file);
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if line.trim() == READY_LINE {
                    let _ = tx.send(name.clone());
                } else {
                    forward(&name, &line, &file);
                }
            }
        });
    }
    if let Some(err) = child.stderr.take() {
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                forward(&name, &line, &file);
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
    ctx: &SpawnCtx,
    ready_tx: &mpsc::Sender<String>,
    ready_rx: &mpsc::Receiver<String>,
    term: &std::sync::atomic::AtomicBool,
    running: &mut Vec<Running>,
) -> Result<(), String> {
    let child = spawn(spec, ctx, ready_tx, 1).map_err(|e| format!("{e:#}"))?;
    running.push(Running {
        spec: spec.clone(),
        child,
        restarts: Vec::new(),
        incarnation: 1,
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
    let mut host_check = None;
    if args.host_check_s > 0.0 {
        match crate::doctor::quick_check(&cfg, Duration::from_secs_f64(args.host_check_s)) {
            Ok(r) => {
                let summary = crate::doctor::summary_paragraph(&r);
                if r.can_run {
                    tracing::info!("{summary}");
                } else {
                    tracing::warn!("{summary} (`microhand doctor --seconds 60` measures longer)");
                }
                host_check = Some(crate::rundir::HostCheck {
                    can_run: r.can_run,
                    summary,
                });
            }
            Err(e) => tracing::warn!(error = %e, "host check failed; starting without it"),
        }
    }
    let prefix = cfg.pipeline.service_prefix.clone();
    let start_unix_ns = microhand_types::time::realtime_ns();
    let start_s = i64::try_from(start_unix_ns / 1_000_000_000).unwrap_or(0);
    let run_dir = match &args.run_dir {
        Some(d) => crate::rundir::force(d)?,
        None => {
            let base = args
                .run_base
                .clone()
                .unwrap_or_else(crate::rundir::default_base);
            crate::rundir::create(&base, &prefix, start_s)?
        }
    };
    let run_dir = std::fs::canonicalize(&run_dir).unwrap_or(run_dir);
    let latency_dir = run_dir.join(crate::rundir::LATENCY_DIR);
    let config_path = run_dir.join(crate::rundir::CONFIG_FILE);
    let can_log = args
        .can_log
        .clone()
        .unwrap_or_else(|| run_dir.join(crate::rundir::CAN_LOG));
    let info = crate::rundir::RunInfo {
        format: crate::rundir::RUN_FORMAT.into(),
        version: env!("CARGO_PKG_VERSION").into(),
        git: crate::rundir::GIT_DESCRIBE.map(str::to_string),
        command_line: std::env::args().collect(),
        start_utc: crate::rundir::utc_stamp(start_s),
        start_unix_ns,
        prefix: prefix.clone(),
        transport: args.transport.name().into(),
        can_log: can_log.display().to_string(),
        host_check,
        hostname: crate::rundir::hostname(),
        launcher_pid: std::process::id(),
    };
    crate::rundir::populate(&run_dir, &toml::to_string(&cfg)?, &info)?;
    let events_path = run_dir.join(events::EVENTS_FILE);
    if let Err(e) = events::init(&events_path, "launcher", 1) {
        tracing::warn!(error = %e, "no event log for the launcher");
    }
    events::emit(Event::RunStarted {
        prefix: prefix.clone(),
        transport: args.transport.name().into(),
    });
    tracing::info!(run_dir = %run_dir.display(), "run directory");
    let ctx = SpawnCtx {
        config: config_path.clone(),
        latency_dir: latency_dir.clone(),
        events: Some(events_path),
        run_dir: Some(run_dir.clone()),
    };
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
        can_log: Some(can_log.clone()),
    };
    // Empty at the start of the run; the egress appends (a restart continues the log).
    std::fs::File::create(&can_log).with_context(|| format!("CAN log {}", can_log.display()))?;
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
    let mut stop_reason = "start-up failed";
    for spec in &specs {
        if let Err(f) = start_one(spec, &ctx, &ready_tx, &ready_rx, &term, &mut running) {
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
                stop_reason = "termination requested";
                break;
            }
            if args
                .duration
                .is_some_and(|d| start.elapsed().as_secs_f64() >= d)
            {
                tracing::info!("duration reached, stopping");
                stop_reason = "duration reached";
                break;
            }
            for r in running.iter_mut() {
                if r.gone {
                    continue;
                }
                if let Ok(Some(st)) = r.child.try_wait() {
                    let name = r.spec.name.clone();
                    let (pid, of_incarnation) = (r.child.id(), r.incarnation);
                    let died = |restarting: bool| Event::ProcessDied {
                        process: name.clone(),
                        pid,
                        of_incarnation,
                        exit_code: st.code(),
                        signal: st.signal(),
                        restarting,
                    };
                    if r.spec.is_recorder() {
                        events::emit(died(false));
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
                        events::emit(died(false));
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
                    events::emit(died(true));
                    if iceoryx2 {
                        ipc::remove_stale(&prefix);
                    }
                    match spawn(&r.spec, &ctx, &ready_tx, r.incarnation + 1) {
                        Ok(c) => {
                            r.child = c;
                            r.incarnation += 1;
                            r.restarts.push(Instant::now());
                            events::emit(Event::ProcessRestarted {
                                process: name.clone(),
                                new_incarnation: r.incarnation,
                                pid: r.child.id(),
                            });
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
    events::emit(Event::StopBegan {
        reason: failed.clone().unwrap_or_else(|| stop_reason.to_string()),
    });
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
    let log_failures = log_write_failures();
    if log_failures > 0 {
        tracing::error!(
            lines = log_failures,
            "log lines not written to the run directory (full disk?)"
        );
    }
    events::emit(Event::RunEnded {
        failure: failed.clone(),
        exit_codes: results.iter().cloned().collect(),
        log_write_failures: log_failures,
        safety: summary.as_ref().and_then(|s| serde_json::to_value(s).ok()),
    });
    events::flush(Duration::from_secs(2));
    tracing::info!(run_dir = %run_dir.display(), "run directory: `microhand report {}`", run_dir.display());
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
        let ctx = SpawnCtx {
            config: config_path.to_path_buf(),
            latency_dir: latency_dir.to_path_buf(),
            events: None,
            run_dir: None,
        };
        let (ready_tx, ready_rx) = mpsc::channel::<String>();
        let mut p = Self {
            running: Vec::new(),
        };
        for spec in specs {
            if let Err(f) = start_one(spec, &ctx, &ready_tx, &ready_rx, term, &mut p.running) {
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
