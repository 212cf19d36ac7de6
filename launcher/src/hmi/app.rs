//! The console's IO: a sampler thread that drains the pipeline's topics every millisecond
//! (their queues hold 8 samples, so it keeps every sample of the 1 kHz chain) and sends the
//! operator's commands; the terminal loop (25 frames per second, keys handled as they come);
//! and, for training, the pipeline the console starts itself.

use super::keys::{self, Action, Page};
use super::model::{Level, Model};
use super::procs::{ProcessRow, StatusMonitor};
use super::score::{self, HistoryEntry, TaskEnd};
use super::view::{self, Ui};
use anyhow::{Context, bail};
use microhand_types::config::Config;
use microhand_types::ipc::{self, Outlet, Reader};
use microhand_types::sample::{
    CommandAck, FeedbackSample, JointSample, MasterSample, SafetySample, TargetSample, UserCommand,
};
use microhand_types::time::{monotonic_ns, realtime_ns};
use ratatui::crossterm::event::{self, Event, KeyEventKind};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, mpsc};
use std::time::Duration;

/// `microhand console` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct ConsoleArgs {
    /// Configuration file of the pipeline (default: the built-in config/microhand-a.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Service prefix of the pipeline.
    #[arg(long)]
    pub prefix: Option<String>,
    /// This console's command source id (default: its process id, so that every console is
    /// its own source).
    #[arg(long)]
    pub source: Option<u32>,
    /// Training: start the pipeline with this master source (`synthetic SCRIPT` or `replay
    /// FILE`, as `microhand up --source`) and score one attempt at it.
    #[arg(long, num_args = 1..=2, value_names = ["KIND", "ARG"])]
    pub train: Vec<String>,
    /// Training history, JSON Lines, one line per scored attempt (default:
    /// `microhand-training.jsonl` in the current directory).
    #[arg(long)]
    pub history: Option<PathBuf>,
    /// Trainee's name in the history (default: $USER).
    #[arg(long)]
    pub trainee: Option<String>,
    /// Training: directory of the pipeline's log (`pipeline.log`) and of its runs (one run
    /// directory each, `latest` the newest; default under the temp dir).
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
}

/// What the sampler hands the terminal loop.
enum Incoming {
    Master(MasterSample),
    Target(TargetSample),
    Joints(JointSample),
    Feedback(FeedbackSample),
    Safety(SafetySample, u64),
    Ack(CommandAck),
    Processes(Vec<ProcessRow>),
    SendFailed(UserCommand, String),
}

/// Samples buffered for the terminal loop at most (a stalled terminal: ~10 s of the chain);
/// beyond, chain samples are dropped (counted), states and acknowledgements never.
const INBOX_MAX: usize = 40_000;

/// How often the console drains its subscribers: every 4 cycles (the recorder's default). A
/// subscriber polled less often costs its publisher less (each drain pulls the queue's shared
/// cache lines to this CPU, the publisher's next send pulls them back); 4 samples of a chain
/// topic fit its queue of 8, the safety states (up to 4 per cycle) its deep one.
fn drain_period(cfg: &Config) -> Duration {
    Duration::from_nanos(cfg.cycle_ns() * 4)
}

struct Link {
    inbox: Arc<Mutex<Vec<Incoming>>>,
    commands: mpsc::Sender<UserCommand>,
    source: u32,
    seq: u64,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Link {
    fn start(cfg: &Config, source: u32) -> anyhow::Result<Self> {
        let inbox = Arc::new(Mutex::new(Vec::new()));
        let (commands, rx) = mpsc::channel::<UserCommand>();
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
        let (cfg, inbox2, stop2) = (cfg.clone(), Arc::clone(&inbox), Arc::clone(&stop));
        let thread = std::thread::Builder::new()
            .name("console-sampler".into())
            .spawn(move || {
                if let Err(e) = sampler(&cfg, &inbox2, &rx, &stop2, &ready_tx) {
                    let _ = ready_tx.send(Err(format!("{e:#}")));
                }
            })?;
        match ready_rx.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => bail!("cannot attach to the pipeline: {e}"),
            Err(_) => bail!("cannot attach to the pipeline: no answer within 10 s"),
        }
        Ok(Self {
            inbox,
            commands,
            source,
            // Strictly increasing, and above the numbers of an earlier console with the same
            // source.
            seq: realtime_ns(),
            thread: Some(thread),
            stop,
        })
    }

    /// Sends a command (published by the sampler thread at once) and returns it.
    fn send(&mut self, kind: u32, value: f64) -> UserCommand {
        self.seq += 1;
        let c = UserCommand {
            seq: self.seq,
            t_ns: monotonic_ns(),
            value,
            kind,
            source: self.source,
        };
        let _ = self.commands.send(c);
        c
    }

    fn take(&self) -> Vec<Incoming> {
        self.inbox
            .lock()
            .map(|mut v| std::mem::take(&mut *v))
            .unwrap_or_default()
    }
}

impl Drop for Link {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Removes what dead consoles of this prefix left in iceoryx2 (a killed console cannot clean
/// up; its publisher slot on the command topic would stay taken). Only nodes named
/// `<prefix>.console.*` whose owner is gone: nothing of the pipeline is touched.
fn remove_dead_consoles(prefix: &str) {
    use iceoryx2::node::{NodeState, NodeView};
    use iceoryx2::prelude::{CallbackProgression, Node};
    let want = format!("{prefix}.console.");
    let _ = Node::<ipc::Svc>::list(iceoryx2::config::Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let ours = view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str().starts_with(&want));
            if ours {
                let _ = view.try_remove_stale_resources();
            }
        }
        CallbackProgression::Continue
    });
}

fn sampler(
    cfg: &Config,
    inbox: &Mutex<Vec<Incoming>>,
    rx: &mpsc::Receiver<UserCommand>,
    stop: &AtomicBool,
    ready: &mpsc::Sender<Result<(), String>>,
) -> anyhow::Result<()> {
    let prefix = &cfg.pipeline.service_prefix;
    remove_dead_consoles(prefix);
    let node = ipc::node(prefix, &format!("console.{}", std::process::id()))?;
    let master = Reader::<MasterSample>::open(&node, prefix, &ipc::MASTER, None)?;
    let target = Reader::<TargetSample>::open(&node, prefix, &ipc::TARGET, None)?;
    let joints = Reader::<JointSample>::open(&node, prefix, &ipc::JOINTS, None)?;
    let feedback = Reader::<FeedbackSample>::open(&node, prefix, &ipc::FEEDBACK, None)?;
    // The watchdog's 4 kHz states outrun a normal queue between two drains: the deep one.
    let safety = Reader::<SafetySample>::open_recorder(&node, prefix, &ipc::SAFETY, None)?;
    let acks = Reader::<CommandAck>::open(&node, prefix, &ipc::COMMAND_ACK, None)?;
    let outlet = Outlet::<UserCommand>::open(&node, prefix, &ipc::COMMAND, None)?;
    let mut status = StatusMonitor::open(cfg, &node)?;
    let _ = ready.send(Ok(()));
    let mut local: Vec<Incoming> = Vec::with_capacity(256);
    let mut states: Vec<Incoming> = Vec::with_capacity(64);
    let mut last_safety: Option<(SafetySample, u64)> = None;
    let mut next_reports = 0u64;
    let mut next_slow = 0u64;
    let period = drain_period(cfg);
    while !stop.load(Ordering::Relaxed) {
        let now = monotonic_ns();
        // Published without a wake-up: the watchdog polls its commands every tick, and a
        // notification nobody drains would only fill its listener's socket.
        let send = |c: UserCommand, local: &mut Vec<Incoming>| {
            if let Err(e) = outlet.publish(c) {
                local.push(Incoming::SendFailed(c, e.to_string()));
            }
        };
        while let Ok(c) = rx.try_recv() {
            send(c, &mut local);
        }
        while let Ok(Some(s)) = master.receive() {
            local.push(Incoming::Master(s));
        }
        while let Ok(Some(s)) = target.receive() {
            local.push(Incoming::Target(s));
        }
        while let Ok(Some(s)) = joints.receive() {
            local.push(Incoming::Joints(s));
        }
        while let Ok(Some(s)) = feedback.receive() {
            local.push(Incoming::Feedback(s));
        }
        // Acknowledgements before the states they caused, so that the log says who latched an
        // e-stop: the watchdog publishes a tick's acknowledgements before its state, so the
        // states are read first and the acknowledgements after them (every state read then
        // has its acknowledgement), and handed over acknowledgements first.
        while let Ok(Some(s)) = safety.receive() {
            // 4 kHz of mostly identical states: keep every change, else one per 20 ms.
            let keep = match last_safety {
                None => true,
                Some((p, t)) => {
                    let same = SafetySample {
                        seq: p.seq,
                        t_ns: p.t_ns,
                        ..s
                    } == p;
                    !same || now.saturating_sub(t) > 20_000_000
                }
            };
            if keep {
                last_safety = Some((s, now));
                states.push(Incoming::Safety(s, now));
            }
        }
        while let Ok(Some(a)) = acks.receive() {
            local.push(Incoming::Ack(a));
        }
        local.append(&mut states);
        if now >= next_reports {
            next_reports = now + 100_000_000;
            status.poll_reports();
            if now >= next_slow {
                next_slow = now + 500_000_000;
                status.poll_slow();
            } else {
                status.poll_proc();
            }
            local.push(Incoming::Processes(status.table.rows(monotonic_ns())));
        }
        if !local.is_empty()
            && let Ok(mut v) = inbox.lock()
        {
            if v.len() > INBOX_MAX {
                // The terminal loop is not draining (a stalled terminal): keep what matters.
                local.retain(|i| {
                    !matches!(
                        i,
                        Incoming::Master(_)
                            | Incoming::Target(_)
                            | Incoming::Joints(_)
                            | Incoming::Feedback(_)
                    )
                });
            }
            v.append(&mut local);
        }
        // Until the next drain, or at once for an operator's command.
        match rx.recv_timeout(period) {
            Ok(c) => send(c, &mut local),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => std::thread::sleep(period),
        }
    }
    Ok(())
}

/// The pipeline a training console starts: `microhand up` with the task's master source, in
/// its own process group, stopped by the console when it quits. If the console dies, the
/// kernel sends the launcher SIGTERM (`PR_SET_PDEATHSIG`) and it stops the pipeline in its
/// safe order: a training run does not go on unattended.
struct TrainingPipeline {
    child: std::process::Child,
    log: PathBuf,
}

impl TrainingPipeline {
    fn start(args: &ConsoleArgs, cfg: &Config) -> anyhow::Result<Self> {
        use std::io::BufRead;
        let prefix = &cfg.pipeline.service_prefix;
        let run_dir = args
            .run_dir
            .clone()
            .unwrap_or_else(|| std::env::temp_dir().join(format!("microhand-{prefix}")));
        std::fs::create_dir_all(&run_dir)
            .with_context(|| format!("run dir {}", run_dir.display()))?;
        let log = run_dir.join("pipeline.log");
        let err = std::fs::File::create(&log).with_context(|| log.display().to_string())?;
        let mut c = std::process::Command::new(std::env::current_exe()?);
        c.arg("up")
            .arg("--prefix")
            .arg(prefix)
            .arg("--run-base")
            .arg(&run_dir);
        if let Some(p) = &args.config {
            c.arg("--config").arg(p);
        }
        c.arg("--source").args(&args.train);
        c.stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(err);
        {
            use std::os::unix::process::CommandExt;
            c.process_group(0);
            // SAFETY: prctl is async-signal-safe; it only sets the child's parent-death signal.
            unsafe {
                c.pre_exec(|| {
                    libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                    Ok(())
                });
            }
        }
        eprintln!(
            "starting the training pipeline (microhand up --source {}; log {})",
            args.train.join(" "),
            log.display()
        );
        let mut child = c.spawn().context("cannot start microhand up")?;
        let out = child.stdout.take().context("no stdout")?;
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(out).lines().map_while(Result::ok) {
                if line.trim() == microhand_runtime::process::READY_LINE {
                    let _ = tx.send(());
                }
            }
        });
        let mut p = Self { child, log };
        let deadline = monotonic_ns() + 90_000_000_000;
        loop {
            if rx.recv_timeout(Duration::from_millis(50)).is_ok() {
                return Ok(p);
            }
            if let Ok(Some(st)) = p.child.try_wait() {
                bail!(
                    "the training pipeline exited during start-up ({st}); see {}",
                    p.log.display()
                );
            }
            if monotonic_ns() > deadline {
                p.stop();
                bail!(
                    "the training pipeline was not ready within 90 s; see {}",
                    p.log.display()
                );
            }
        }
    }

    fn exited(&mut self) -> Option<std::process::ExitStatus> {
        self.child.try_wait().ok().flatten()
    }

    fn stop(&mut self) {
        if self.exited().is_some() {
            return;
        }
        if let Ok(pid) = i32::try_from(self.child.id()) {
            // SAFETY: kill(2) on our own child.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
        let deadline = monotonic_ns() + 30_000_000_000;
        while monotonic_ns() < deadline {
            if self.exited().is_some() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for TrainingPipeline {
    fn drop(&mut self) {
        self.stop();
    }
}

/// The task of `--train` and when an attempt at it ends.
pub fn training_task(train: &[String], cfg: &Config) -> anyhow::Result<(String, TaskEnd)> {
    use microhand_master::synthetic::Script;
    match train {
        [k] if k == "synthetic" => training_task(
            &[k.clone(), cfg.master_acquisition.synthetic_script.clone()],
            cfg,
        ),
        [k, name] if k == "synthetic" => {
            let script = Script::by_name(name).with_context(|| {
                format!(
                    "unknown synthetic script {name:?} (known: {:?})",
                    microhand_master::synthetic::NAMES
                )
            })?;
            // One loop of the script from its first clutch release (every script releases at
            // 1 s, when the attempt starts); a circle task is three circles.
            let len_s = match script {
                Script::Keys(k) => k
                    .iter()
                    .filter_map(|keys| keys.last().map(|x| x.t_s))
                    .fold(0.0, f64::max),
                Script::Circle { period_s, .. } => 1.0 + 3.0 * period_s,
            };
            let task_s = (len_s - 1.0).max(1.0);
            Ok((
                format!("synthetic {name}"),
                TaskEnd::After {
                    duration_ns: (task_s * 1e9) as u64,
                },
            ))
        }
        [k, file] if k == "replay" => {
            microhand_master::replay::Replay::load(Path::new(file))
                .with_context(|| format!("replay file {file}"))?;
            Ok((format!("replay {file}"), TaskEnd::SourceEnds))
        }
        other => bail!("--train takes `synthetic [SCRIPT]` or `replay FILE`, not {other:?}"),
    }
}

/// `YYYY-MM-DDTHH:MM:SS.mmmZ` of a wall-clock time (civil-from-days, proleptic Gregorian).
pub fn iso8601(t_wall_ns: u64) -> String {
    let ms = t_wall_ns / 1_000_000;
    let secs = ms / 1000;
    let days = (secs / 86_400) as i64;
    let tod = secs % 86_400;
    // Howard Hinnant's days-to-civil.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{:03}Z",
        tod / 3600,
        (tod / 60) % 60,
        tod % 60,
        ms % 1000
    )
}

fn append_history(path: &Path, e: &HistoryEntry) -> anyhow::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let mut f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .with_context(|| format!("history {}", path.display()))?;
    writeln!(f, "{}", serde_json::to_string(e)?)?;
    Ok(())
}

fn verdicts(cfg: &Config, around: f64) -> Vec<(f64, bool, String)> {
    let r = cfg.teleop.motion_scale_range;
    let step = keys::SCALE_STEP;
    [
        around - 2.0 * step,
        around - step,
        around,
        around + step,
        around + 2.0 * step,
    ]
    .into_iter()
    .map(|k| (k * 1e6).round() / 1e6)
    .filter(|k| *k > 0.0)
    .map(|k| {
        let range = if k < r[0] || k > r[1] {
            " (outside teleop.motion_scale_range)"
        } else {
            ""
        };
        match microhand_teleop::stability::check_motion_scale(&cfg.stability, k) {
            Ok(v) => (
                k,
                true,
                format!(
                    "margin {:.3}, worst at {}{range}",
                    v.margin,
                    microhand_teleop::stability::omega_text(v.worst_omega_rad_s)
                ),
            ),
            Err(e) => (k, false, format!("{e}{range}")),
        }
    })
    .collect()
}

/// Runs the console until `q`, Ctrl-C, SIGINT or SIGTERM. Returns the exit code.
pub fn run(args: &ConsoleArgs) -> anyhow::Result<u8> {
    let mut cfg = Config::load(args.config.as_deref())?;
    if let Some(p) = &args.prefix {
        cfg = cfg.with(|raw| raw.pipeline.service_prefix = p.clone())?;
    }
    let training = if args.train.is_empty() {
        None
    } else {
        Some(training_task(&args.train, &cfg)?)
    };
    let history_path = args
        .history
        .clone()
        .unwrap_or_else(|| PathBuf::from("microhand-training.jsonl"));
    let trainee = args
        .trainee
        .clone()
        .or_else(|| std::env::var("USER").ok())
        .unwrap_or_else(|| "trainee".into());
    let mut pipeline = match &training {
        Some(_) => Some(TrainingPipeline::start(args, &cfg)?),
        None => None,
    };
    let source = args.source.unwrap_or_else(std::process::id);
    let mut model = Model::new(&cfg, source)?;
    let mut link = Link::start(&cfg, source)?;
    let term_flag = microhand_runtime::process::termination_flag()?;
    let mut ui = Ui {
        page: Some(if training.is_some() {
            Page::Training
        } else {
            Page::Overview
        }),
        task: training.as_ref().map(|t| t.0.clone()),
        history_path: Some(history_path.display().to_string()),
        prefix: cfg.pipeline.service_prefix.clone(),
        max_stable_scale: microhand_teleop::stability::max_stable_scale(&cfg.stability),
        ..Ui::default()
    };
    let history = std::fs::read_to_string(&history_path).unwrap_or_default();
    let task_name = ui.task.clone().unwrap_or_else(|| "attached".into());
    ui.best = score::best(&score::parse_history(&history), &task_name).cloned();
    if let Some((_, end)) = &training {
        model.start_attempt(*end, realtime_ns());
    }
    model.log(
        realtime_ns(),
        Level::Info,
        format!(
            "console attached to {:?} as command source {source}",
            cfg.pipeline.service_prefix
        ),
    );
    let mut terminal = ratatui::try_init().context("cannot take over the terminal")?;
    let mut verdict_for = f64::NAN;
    let mut pipeline_reported = false;
    let frame_ns = 40_000_000u64;
    let mut next_frame = monotonic_ns();
    let mut quit = false;
    let result = (|| -> anyhow::Result<()> {
        while !quit && !microhand_runtime::process::terminating(&term_flag) {
            let now = monotonic_ns();
            let wait = Duration::from_nanos(next_frame.saturating_sub(now));
            if event::poll(wait)? {
                while event::poll(Duration::ZERO)? {
                    let Event::Key(k) = event::read()? else {
                        continue;
                    };
                    if k.kind != KeyEventKind::Press {
                        continue;
                    }
                    let Some(a) = keys::action(k.code, k.modifiers) else {
                        continue;
                    };
                    // Commands first, the e-stop before anything else is looked at.
                    if let Some((kind, value)) = keys::command_for(a, &model) {
                        let c = link.send(kind, value);
                        // Pending at once: the next press of the same key steps from it.
                        model.on_sent(&c, monotonic_ns());
                        continue;
                    }
                    match a {
                        Action::Page(p) => ui.page = Some(p),
                        Action::NextPage => {
                            ui.page = Some(ui.page.unwrap_or(Page::Overview).next())
                        }
                        Action::PrevPage => {
                            ui.page = Some(ui.page.unwrap_or(Page::Overview).prev())
                        }
                        Action::ScrollUp(n) => ui.log_scroll = ui.log_scroll.saturating_add(n),
                        Action::ScrollDown(n) => ui.log_scroll = ui.log_scroll.saturating_sub(n),
                        Action::ScrollEnd => ui.log_scroll = 0,
                        Action::StartAttempt => {
                            let end = training.as_ref().map_or(TaskEnd::Operator, |t| t.1);
                            model.start_attempt(end, realtime_ns());
                            ui.page = Some(Page::Training);
                        }
                        Action::FinishAttempt => {
                            if let Some(a) = model.attempt.as_mut() {
                                a.finish(monotonic_ns());
                            }
                        }
                        Action::Quit => quit = true,
                        _ => {}
                    }
                }
                if monotonic_ns() < next_frame {
                    continue;
                }
            }
            next_frame = monotonic_ns() + frame_ns;
            let wall = realtime_ns();
            for item in link.take() {
                match item {
                    Incoming::Master(s) => model.on_master(&s),
                    Incoming::Target(s) => model.on_target(&s, wall),
                    Incoming::Joints(s) => model.on_joints(&s),
                    Incoming::Feedback(s) => model.on_feedback(&s, wall),
                    Incoming::Safety(s, t) => model.on_safety(&s, t, wall),
                    Incoming::Ack(a) => model.on_ack(&a, wall),
                    Incoming::Processes(rows) => model.on_processes(rows, wall),
                    Incoming::SendFailed(c, e) => model.on_send_error(&c, &e, wall),
                }
            }
            let now = monotonic_ns();
            model.tick(now, wall);
            if let Some(s) = model.take_finished(wall) {
                let entry = HistoryEntry {
                    time_utc: iso8601(wall),
                    trainee: trainee.clone(),
                    task: task_name.clone(),
                    motion_scale: model.motion_scale(),
                    score: s,
                };
                match append_history(&history_path, &entry) {
                    Ok(()) => model.log(
                        wall,
                        Level::Info,
                        format!("score appended to {}", history_path.display()),
                    ),
                    Err(e) => model.log(
                        wall,
                        Level::Error,
                        format!("cannot write the history: {e:#}"),
                    ),
                }
                let text = std::fs::read_to_string(&history_path).unwrap_or_default();
                ui.best = score::best(&score::parse_history(&text), &task_name).cloned();
            }
            if let Some(p) = pipeline.as_mut()
                && !pipeline_reported
                && let Some(st) = p.exited()
            {
                pipeline_reported = true;
                model.log(
                    wall,
                    Level::Error,
                    format!(
                        "the training pipeline exited ({st}); see {}",
                        p.log.display()
                    ),
                );
            }
            let kp = model.motion_scale();
            if kp != verdict_for {
                verdict_for = kp;
                ui.verdicts = verdicts(&cfg, kp);
            }
            ui.now_ns = now;
            ui.now_wall_ns = wall;
            terminal.draw(|f| view::draw(f, &model, &ui))?;
        }
        Ok(())
    })();
    ratatui::restore();
    drop(link);
    if let Some(mut p) = pipeline.take() {
        eprintln!("stopping the training pipeline");
        p.stop();
    }
    result?;
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iso8601_of_known_instants() {
        assert_eq!(iso8601(0), "1970-01-01T00:00:00.000Z");
        assert_eq!(iso8601(951_782_400_123_000_000), "2000-02-29T00:00:00.123Z");
        assert_eq!(
            iso8601(1_798_761_599_000_000_000),
            "2026-12-31T23:59:59.000Z"
        );
    }

    #[test]
    fn training_tasks_know_their_end() {
        let cfg = Config::default_description().unwrap();
        let (name, end) = training_task(&["synthetic".into(), "washer".into()], &cfg).unwrap();
        assert_eq!(name, "synthetic washer");
        assert_eq!(
            end,
            TaskEnd::After {
                duration_ns: 19_000_000_000
            }
        );
        let (name, _) = training_task(&["synthetic".into()], &cfg).unwrap();
        assert_eq!(name, "synthetic washer", "the configured script");
        assert!(training_task(&["synthetic".into(), "nope".into()], &cfg).is_err());
        assert!(training_task(&["replay".into(), "/nonexistent.csv".into()], &cfg).is_err());
        assert!(training_task(&["udp".into(), "127.0.0.1:1".into()], &cfg).is_err());
        let v = verdicts(&cfg, 0.5);
        assert_eq!(v.len(), 5);
        assert!(v.iter().all(|(_, ok, _)| *ok), "{v:?}");
    }
}
