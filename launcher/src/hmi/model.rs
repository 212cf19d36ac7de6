//! The console's picture of the running pipeline, built from the samples it reads: pure (each
//! ingest takes the sample and the time, no IO, no clock), so that what the screen shows and
//! which events it logs are unit-tested without a pipeline.
//!
//! Events are derived from the state changes observed: permit changes, e-stop latches with
//! their reasons, resets, mode and clutch changes, process deaths, stops and restarts, drive
//! state changes, engagement, and every command acknowledgement (refusals with their reason).
//!
//! ```
//! use microhand::hmi::model::{Model, Level};
//! use microhand_types::sample::SafetySample;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let mut m = Model::new(&cfg, 7).unwrap();
//! let s = SafetySample { motion_permitted: 1, ..SafetySample::default() };
//! m.on_safety(&s, 1_000, 2_000);
//! m.on_safety(&SafetySample { estop_latched: 1, reason: 1, ..s }, 2_000, 3_000);
//! let last = m.events().back().unwrap();
//! assert_eq!(last.level, Level::Error);
//! assert!(last.text.contains("E-STOP latched: estop_command"));
//! ```

use super::procs::{ProcState, ProcessRow};
use super::score::{Attempt, Phase, Score, TaskEnd};
use super::stats::Window;
use microhand_can::busload::BusLoad;
use microhand_slave_ik::kinematics::SlaveKinematics;
use microhand_tendon::stage::FeedbackDecoder;
use microhand_types::config::{Config, OrientationMode};
use microhand_types::sample::{
    ARMS, CommandAck, DRIVES, DRIVES_PER_ARM, FeedbackSample, JointSample, MasterSample,
    SafetySample, TargetSample, UserCommand, command, flags, mode, orientation, param, stage,
};
use std::collections::{BTreeMap, VecDeque};

/// Events kept for the log (the oldest go first).
pub const MAX_EVENTS: usize = 2000;
/// Span of the latency and tracking windows, ns.
pub const WINDOW_NS: u64 = 5_000_000_000;
/// A command without an acknowledgement after this long is reported, ns.
pub const ACK_TIMEOUT_NS: u64 = 1_000_000_000;
/// Target samples kept to pair with the feedback of the same cycle.
const RECENT_TARGETS: usize = 64;

/// Severity of a log event.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// A normal state change.
    Info,
    /// Something the operator should notice (a refusal, a hold, a stall).
    Warn,
    /// A fault (e-stop latched, a process died or froze, a drive fault).
    Error,
}

/// One log line.
#[derive(Debug, Clone, PartialEq)]
pub struct Event {
    /// Wall-clock time, ns since the Unix epoch.
    pub t_wall_ns: u64,
    /// Severity.
    pub level: Level,
    /// What happened.
    pub text: String,
}

/// What one console asked for, as far as the acknowledgements seen since this console started
/// tell.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ConsoleRequests {
    /// Its clutch request.
    pub clutch: Option<bool>,
    /// Its hold request.
    pub hold: Option<bool>,
    /// Its motion scale request.
    pub scale: Option<f64>,
    /// Its last acknowledgement.
    pub last: Option<CommandAck>,
}

/// A command this console sent and is waiting to see acknowledged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pending {
    /// The command.
    pub cmd: UserCommand,
    /// When it was sent (monotonic ns).
    pub sent_ns: u64,
}

/// Short names of the CiA 402 states ([`microhand_can::cia402::State402`] order).
pub const STATE_NAMES: [&str; 8] = [
    "not ready",
    "sw-on disabled",
    "ready",
    "switched on",
    "enabled",
    "quick stop",
    "fault reaction",
    "FAULT",
];

/// The name of a CiA 402 state number.
pub fn state_name(s: u8) -> &'static str {
    STATE_NAMES.get(usize::from(s)).copied().unwrap_or("?")
}

/// Text of a command for the log: `scale 0.35`, `clutch on`, ...
pub fn describe_command(kind: u32, value: f64) -> String {
    let name = command::name(kind);
    match kind {
        command::ESTOP | command::RESET => name.to_string(),
        command::CLUTCH => format!("{name} {}", if value == 1.0 { "on" } else { "off" }),
        command::MODE => format!(
            "{name} {}",
            if value == f64::from(mode::HOLD) {
                "hold"
            } else if value == f64::from(mode::CAMERA) {
                "camera"
            } else {
                "teleop"
            }
        ),
        command::ORIENTATION => format!(
            "{name} {}",
            if value == f64::from(orientation::ABSOLUTE) {
                "absolute"
            } else {
                "relative"
            }
        ),
        command::TREMOR_CUTOFF if value == 0.0 => format!("{name} off"),
        _ => format!("{name} {value}"),
    }
}

/// The console's state.
pub struct Model {
    kin: SlaveKinematics,
    decoder: FeedbackDecoder,
    /// The configuration of the pipeline (limits, names, ranges).
    pub cfg: Config,
    /// This console's command source id.
    pub source: u32,
    /// Drive names, arm-major (`left.theta1` ...).
    pub drive_names: Vec<String>,
    /// Interface of each drive's bus, arm-major.
    pub drive_bus: Vec<String>,
    /// Worst-case load of every bus (`microhand_can::busload::check`), or why it failed.
    pub bus_loads: Result<Vec<BusLoad>, String>,
    /// Latest samples.
    pub master: Option<MasterSample>,
    /// Latest teleop targets.
    pub target: Option<TargetSample>,
    /// Latest commanded joints.
    pub joints: Option<JointSample>,
    /// Latest drive feedback.
    pub feedback: Option<FeedbackSample>,
    /// Latest safety state, and when it was received (monotonic ns).
    pub safety: Option<(SafetySample, u64)>,
    recent_targets: VecDeque<TargetSample>,
    /// Tracking error per arm, mm, last [`WINDOW_NS`], while engaged.
    pub tracking_mm: [Window; ARMS],
    /// End-to-end latency (acquisition to the last CAN frame), µs, last [`WINDOW_NS`].
    pub latency_us: Window,
    /// The process table.
    pub processes: Vec<ProcessRow>,
    processes_seen: bool,
    /// Every console's requests seen (source id -> requests).
    pub consoles: BTreeMap<u32, ConsoleRequests>,
    /// Commands sent and not yet acknowledged.
    pub pending: Vec<Pending>,
    /// This console's last acknowledgement.
    pub last_ack: Option<CommandAck>,
    /// A command could not be sent (the reason).
    pub send_error: Option<String>,
    /// Joint samples the console missed (sequence gaps).
    pub lost_samples: u64,
    last_joint_seq: Option<u64>,
    events: VecDeque<Event>,
    /// The training attempt, if any.
    pub attempt: Option<Attempt>,
    /// The last finished attempt's score (taken by the shell to write the history).
    pub finished: Option<Score>,
    handed_over: bool,
    /// The console whose accepted e-stop the watchdog acknowledged, and the time of the state
    /// it latched (the acknowledgement's `t_ns`).
    estop_by: Option<(u32, u64)>,
}

impl Model {
    /// A model for this configuration; `source` is this console's command source id.
    pub fn new(cfg: &Config, source: u32) -> anyhow::Result<Self> {
        let slots = cfg.drive_slots()?;
        let mut names = vec![String::new(); DRIVES];
        for bus in &cfg.can.bus {
            for d in &bus.drives {
                if let Some(i) = microhand_types::config::drive_index(d) {
                    names[i] = d.clone();
                }
            }
        }
        let drive_bus = slots
            .iter()
            .map(|s| {
                cfg.can
                    .bus
                    .get(s.bus)
                    .map(|b| b.interface.clone())
                    .unwrap_or_default()
            })
            .collect();
        Ok(Self {
            kin: SlaveKinematics::new(&cfg.slave, &cfg.limits),
            decoder: FeedbackDecoder::new(cfg)?,
            cfg: cfg.clone(),
            source,
            drive_names: names,
            drive_bus,
            bus_loads: microhand_can::busload::check(cfg).map_err(|e| e.to_string()),
            master: None,
            target: None,
            joints: None,
            feedback: None,
            safety: None,
            recent_targets: VecDeque::with_capacity(RECENT_TARGETS),
            tracking_mm: [
                Window::new(WINDOW_NS, 20_000),
                Window::new(WINDOW_NS, 20_000),
            ],
            latency_us: Window::new(WINDOW_NS, 20_000),
            processes: Vec::new(),
            processes_seen: false,
            consoles: BTreeMap::new(),
            pending: Vec::new(),
            last_ack: None,
            send_error: None,
            lost_samples: 0,
            last_joint_seq: None,
            events: VecDeque::with_capacity(256),
            attempt: None,
            finished: None,
            handed_over: false,
            estop_by: None,
        })
    }

    /// The log, oldest first.
    pub fn events(&self) -> &VecDeque<Event> {
        &self.events
    }

    /// Adds a log line.
    pub fn log(&mut self, t_wall_ns: u64, level: Level, text: String) {
        if self.events.len() == MAX_EVENTS {
            self.events.pop_front();
        }
        self.events.push_back(Event {
            t_wall_ns,
            level,
            text,
        });
    }

    /// The value of this console's newest unacknowledged command of `kind`, if any (what the
    /// next step of a key starts from, so that repeated presses add up).
    pub fn pending_value(&self, kind: u32) -> Option<f64> {
        self.pending
            .iter()
            .rev()
            .find(|p| p.cmd.kind == kind)
            .map(|p| p.cmd.value)
    }

    /// This console's own requests.
    pub fn own(&self) -> ConsoleRequests {
        self.consoles.get(&self.source).copied().unwrap_or_default()
    }

    /// The orientation mode in force (an operator's setting, else the configured one).
    pub fn orientation_mode(&self) -> OrientationMode {
        match self.safety {
            Some((s, _)) if s.params & param::ORIENTATION != 0 => {
                if s.orientation_mode == orientation::ABSOLUTE {
                    OrientationMode::Absolute
                } else {
                    OrientationMode::Relative
                }
            }
            _ => self.cfg.teleop.orientation_mode,
        }
    }

    /// The grip amplitude factor requested (an operator's setting, else the configured one).
    pub fn grip_amplitude(&self) -> f64 {
        match self.safety {
            Some((s, _)) if s.params & param::GRIP_AMPLITUDE != 0 => s.grip_amplitude,
            _ => self.cfg.teleop.grip_amplitude,
        }
    }

    /// The tremor cutoff requested, Hz, 0 = off (an operator's setting, else the configured one).
    pub fn tremor_cutoff_hz(&self) -> f64 {
        match self.safety {
            Some((s, _)) if s.params & param::TREMOR_CUTOFF != 0 => s.tremor_cutoff_hz,
            _ => self.cfg.teleop.tremor_filter_cutoff_hz,
        }
    }

    /// The motion scale in force (the teleop stage's, else the configured one).
    pub fn motion_scale(&self) -> f64 {
        self.target
            .map(|t| t.motion_scale)
            .filter(|k| *k > 0.0)
            .unwrap_or(self.cfg.teleop.motion_scale)
    }

    /// A master sample.
    pub fn on_master(&mut self, m: &MasterSample) {
        if let Some(a) = self.attempt.as_mut() {
            let valid = [0, 1].map(|i| m.arms[i].flags & flags::VALID != 0);
            let clutch = [0, 1].map(|i| m.arms[i].flags & flags::CLUTCH != 0);
            a.on_master(m.header.t_acquire_ns, valid, clutch);
        }
        self.master = Some(*m);
    }

    /// A teleop target sample.
    pub fn on_target(&mut self, t: &TargetSample, now_wall_ns: u64) {
        let engaged = [0, 1].map(|i| t.arms[i].flags & flags::ENGAGED != 0);
        if let Some(prev) = self.target {
            for (i, name) in ["left", "right"].iter().enumerate() {
                let was = prev.arms[i].flags & flags::ENGAGED != 0;
                if was != engaged[i] {
                    let text = if engaged[i] {
                        format!("{name} arm engaged")
                    } else {
                        format!("{name} arm disengaged: holding")
                    };
                    self.log(now_wall_ns, Level::Info, text);
                }
            }
        }
        if let Some(a) = self.attempt.as_mut() {
            a.on_engaged(t.header.t_acquire_ns, engaged);
        }
        if self.recent_targets.len() == RECENT_TARGETS {
            self.recent_targets.pop_front();
        }
        self.recent_targets.push_back(*t);
        self.target = Some(*t);
    }

    /// A commanded-joint sample.
    pub fn on_joints(&mut self, j: &JointSample) {
        let seq = j.header.seq;
        if let Some(last) = self.last_joint_seq
            && seq > last + 1
        {
            self.lost_samples += seq - last - 1;
        }
        self.last_joint_seq = Some(seq);
        if let Some(a) = self.attempt.as_mut() {
            let tips = [0, 1].map(|i| {
                let arm = &j.arms[i];
                (arm.flags & flags::VALID != 0).then(|| {
                    let g = self.kin.fk(&arm.q);
                    [g.p.x, g.p.y, g.p.z]
                })
            });
            a.on_tips(seq, j.header.t_acquire_ns, tips);
        }
        self.joints = Some(*j);
    }

    /// A drive feedback sample: drive states, tracking error, end-to-end latency.
    pub fn on_feedback(&mut self, fb: &FeedbackSample, now_wall_ns: u64) {
        let h = &fb.header;
        let egress = h.t_stage_ns[stage::EGRESS];
        if h.t_acquire_ns > 0 && egress >= h.t_acquire_ns {
            self.latency_us
                .push(egress, (egress - h.t_acquire_ns) as f64 * 1e-3);
        }
        if let Some(prev) = self.feedback {
            self.drive_changes(&prev, fb, now_wall_ns);
        }
        // Measured tool pose (drive counts -> tendons inverse -> eqs. 15-16 -> FK) against the
        // target of the cycle this feedback answered.
        if let Some(t) = self
            .recent_targets
            .iter()
            .rev()
            .find(|t| t.header.seq == h.seq)
        {
            for arm in 0..ARMS {
                let ta = &t.arms[arm];
                let d = &fb.drives[arm * DRIVES_PER_ARM..(arm + 1) * DRIVES_PER_ARM];
                if ta.flags & flags::ENGAGED == 0 || !d.iter().all(|x| x.fresh == 1) {
                    continue;
                }
                let c = fb.arm_counts(arm);
                if let Some((q, _)) = self.decoder.joints(&c) {
                    let g = self.kin.fk(&q);
                    let err = (g.p - ta.pose.position()).norm();
                    self.tracking_mm[arm].push(egress.max(h.t_acquire_ns), err * 1e3);
                    if let Some(a) = self.attempt.as_mut() {
                        a.on_tracking(arm, err);
                    }
                }
            }
        }
        self.feedback = Some(*fb);
    }

    fn drive_changes(&mut self, prev: &FeedbackSample, fb: &FeedbackSample, now_wall_ns: u64) {
        // One line per distinct transition, naming the drives (a quick stop moves all 14).
        let mut groups: Vec<((u8, u8), Vec<usize>)> = Vec::new();
        for k in 0..DRIVES {
            let (a, b) = (prev.drives[k].state, fb.drives[k].state);
            if a != b {
                match groups.iter_mut().find(|(t, _)| *t == (a, b)) {
                    Some((_, v)) => v.push(k),
                    None => groups.push(((a, b), vec![k])),
                }
            }
        }
        for ((a, b), drives) in groups {
            let who = if drives.len() == DRIVES {
                "all drives".to_string()
            } else {
                drives
                    .iter()
                    .map(|k| self.drive_names[*k].as_str())
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            let level = if b == 7 || b == 6 {
                Level::Error
            } else if b == 5 {
                Level::Warn
            } else {
                Level::Info
            };
            let text = format!("{who}: {} -> {}", state_name(a), state_name(b));
            self.log(now_wall_ns, level, text);
        }
    }

    /// A safety sample received at `now_ns` (monotonic) / `now_wall_ns`.
    pub fn on_safety(&mut self, s: &SafetySample, now_ns: u64, now_wall_ns: u64) {
        let reasons = |bits: u32| {
            microhand_watchdog::reason_names(bits)
                .collect::<Vec<_>>()
                .join(", ")
        };
        match self.safety.map(|(p, _)| p) {
            None => {
                let text = if s.motion_permitted == 1 {
                    "watchdog: motion permitted".to_string()
                } else {
                    format!("watchdog: motion not permitted ({})", reasons(s.reason))
                };
                let level = if s.estop_latched == 1 {
                    Level::Error
                } else {
                    Level::Info
                };
                self.log(now_wall_ns, level, text);
            }
            Some(p) => {
                if s.estop_latched == 1 && p.estop_latched == 0 {
                    let by = if s.reason & microhand_types::sample::reason::ESTOP_COMMAND != 0 {
                        match self.estop_by.map(|(src, _)| src) {
                            Some(src) if src == self.source => " (e-stop from this console)".into(),
                            Some(src) => format!(" (e-stop from console {src})"),
                            None => String::new(),
                        }
                    } else {
                        String::new()
                    };
                    let text = format!("E-STOP latched: {}{by}", reasons(s.reason));
                    self.log(now_wall_ns, Level::Error, text);
                } else if s.estop_latched == 1 && s.reason & !p.reason != 0 {
                    let text = format!("also latched: {}", reasons(s.reason & !p.reason));
                    self.log(now_wall_ns, Level::Error, text);
                }
                if s.generation != p.generation {
                    let text = format!(
                        "reset: generation {}; the operator must engage again (clutch press and release)",
                        s.generation
                    );
                    self.log(now_wall_ns, Level::Info, text);
                }
                if s.motion_permitted != p.motion_permitted {
                    if s.motion_permitted == 1 {
                        self.log(now_wall_ns, Level::Info, "motion permitted".into());
                    } else {
                        let mut why = reasons(s.reason);
                        if s.mode == mode::HOLD {
                            why = if why.is_empty() {
                                "mode hold".into()
                            } else {
                                format!("{why}, mode hold")
                            };
                        }
                        if why.is_empty() {
                            why = "drives re-enabling after the reset".into();
                        }
                        let text = format!("motion permit withdrawn: {why}");
                        self.log(now_wall_ns, Level::Warn, text);
                    }
                }
                if s.mode != p.mode {
                    let (l, t) = if s.mode == mode::HOLD {
                        (Level::Warn, "mode hold (a console holds the system)")
                    } else if s.mode == mode::CAMERA {
                        (
                            Level::Info,
                            "mode camera (instruments held, the hands move the endoscope)",
                        )
                    } else {
                        (Level::Info, "mode teleop")
                    };
                    self.log(now_wall_ns, l, t.into());
                }
                if s.console_clutch != p.console_clutch {
                    let t = if s.console_clutch == 1 {
                        "console clutch held: the slaves hold"
                    } else {
                        "console clutch released"
                    };
                    self.log(now_wall_ns, Level::Info, t.into());
                }
            }
        }
        // A state without the latch from after the acknowledged e-stop (a reset) ends its
        // attribution; the older states of the same drain, handed over after the
        // acknowledgement, do not.
        if s.estop_latched == 0 && self.estop_by.is_some_and(|(_, t)| s.t_ns > t) {
            self.estop_by = None;
        }
        if let Some(a) = self.attempt.as_mut() {
            a.on_permit(s.motion_permitted == 1);
        }
        self.safety = Some((*s, now_ns));
    }

    /// A command this console sent at `now_ns`.
    pub fn on_sent(&mut self, c: &UserCommand, now_ns: u64) {
        self.send_error = None;
        self.pending.push(Pending {
            cmd: *c,
            sent_ns: now_ns,
        });
    }

    /// A command could not be sent.
    pub fn on_send_error(&mut self, c: &UserCommand, why: &str, now_wall_ns: u64) {
        let text = format!(
            "could not send {}: {why}",
            describe_command(c.kind, c.value)
        );
        self.send_error = Some(text.clone());
        self.log(now_wall_ns, Level::Error, text);
    }

    /// An acknowledgement from the watchdog (of any console's command).
    pub fn on_ack(&mut self, a: &CommandAck, now_wall_ns: u64) {
        let accepted = a.accepted == 1;
        let what = describe_command(a.kind, a.value);
        let text = microhand_watchdog::ack_text(a.reason);
        let own = a.source == self.source;
        let who = if own {
            "this console".to_string()
        } else {
            format!("console {}", a.source)
        };
        if accepted {
            self.log(
                now_wall_ns,
                Level::Info,
                format!("{who}: {what}: accepted: {text}"),
            );
        } else {
            self.log(
                now_wall_ns,
                Level::Warn,
                format!("{who}: {what}: refused: {text}"),
            );
        }
        if accepted && a.kind == command::ESTOP {
            self.estop_by = Some((a.source, a.t_ns));
        }
        let entry = self.consoles.entry(a.source).or_default();
        entry.last = Some(*a);
        if accepted {
            match a.kind {
                command::CLUTCH => entry.clutch = Some(a.value == 1.0),
                command::MODE => entry.hold = Some(a.value == f64::from(mode::HOLD)),
                command::SCALE => entry.scale = Some(a.value),
                _ => {}
            }
        }
        if own {
            self.pending
                .retain(|p| !(p.cmd.seq == a.seq && p.cmd.kind == a.kind));
            self.last_ack = Some(*a);
        }
    }

    /// The process table at the time of `rows`; logs the state changes.
    pub fn on_processes(&mut self, rows: Vec<ProcessRow>, now_wall_ns: u64) {
        // Until the first report arrives every role looks absent: that is not news, and the
        // first table that has reports logs only what is not alive.
        if rows.iter().all(|r| r.state == ProcState::Absent) && !self.processes_seen {
            self.processes = rows;
            return;
        }
        let first = !self.processes_seen;
        self.processes_seen = true;
        let mut lines = Vec::new();
        for r in &rows {
            let prev = self.processes.iter().find(|p| p.role == r.role);
            let changed = prev.map(|p| p.state) != Some(r.state);
            if let Some(p) = prev
                && let (Some(a), Some(b)) = (p.pid, r.pid)
                && a != b
            {
                lines.push((
                    Level::Warn,
                    format!("{}: restarted (pid {a} -> {b})", r.role),
                ));
            }
            if !changed || (first && r.state == ProcState::Alive) {
                continue;
            }
            let (level, text) = match r.state {
                ProcState::Alive if first => continue,
                ProcState::Alive => (Level::Info, format!("{}: alive", r.role)),
                ProcState::Stopped => (
                    Level::Error,
                    format!(
                        "{}: stopped (kernel state {}: frozen by a signal)",
                        r.role,
                        r.kernel_state.unwrap_or('T')
                    ),
                ),
                ProcState::Stalled => (
                    Level::Warn,
                    format!(
                        "{}: stalled (no status report for {:.0} ms)",
                        r.role,
                        r.report_age_ms.unwrap_or(0.0)
                    ),
                ),
                ProcState::Dead => (Level::Error, format!("{}: dead", r.role)),
                ProcState::Absent => (Level::Warn, format!("{}: absent (not running)", r.role)),
            };
            lines.push((level, text));
        }
        for (l, t) in lines {
            self.log(now_wall_ns, l, t);
        }
        self.processes = rows;
    }

    /// The clock, once per frame: unanswered commands, the training attempt's end, the windows.
    pub fn tick(&mut self, now_ns: u64, now_wall_ns: u64) {
        let late: Vec<Pending> = self
            .pending
            .iter()
            .filter(|p| now_ns.saturating_sub(p.sent_ns) > ACK_TIMEOUT_NS)
            .copied()
            .collect();
        if !late.is_empty() {
            self.pending
                .retain(|p| now_ns.saturating_sub(p.sent_ns) <= ACK_TIMEOUT_NS);
            for p in late {
                let text = format!(
                    "{}: no acknowledgement within 1 s: is the watchdog running?",
                    describe_command(p.cmd.kind, p.cmd.value)
                );
                self.log(now_wall_ns, Level::Error, text);
            }
        }
        for w in &mut self.tracking_mm {
            w.expire(now_ns);
        }
        self.latency_us.expire(now_ns);
        if let Some(a) = self.attempt.as_mut() {
            a.tick(now_ns);
            // Ended by its time, its source or the operator: hand the score over once.
            if a.phase() == Phase::Done && !self.handed_over {
                self.finished = a.score().cloned();
                self.handed_over = true;
            }
        }
    }

    /// Starts a new training attempt (it begins at the next engagement).
    pub fn start_attempt(&mut self, end: TaskEnd, now_wall_ns: u64) {
        self.attempt = Some(Attempt::new(end));
        self.handed_over = false;
        self.finished = None;
        self.log(
            now_wall_ns,
            Level::Info,
            "training attempt armed: it starts at the next engagement".into(),
        );
    }

    /// Takes the score of an attempt that just ended (once).
    pub fn take_finished(&mut self, now_wall_ns: u64) -> Option<Score> {
        let s = self.finished.take()?;
        let text = format!(
            "attempt scored: {:.1} s, tool paths {:.0} / {:.0} mm, {} clutch uses",
            s.completion_time_s,
            s.path_length_m[0] * 1e3,
            s.path_length_m[1] * 1e3,
            s.clutch_uses[0] + s.clutch_uses[1]
        );
        self.log(now_wall_ns, Level::Info, text);
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::sample::{DriveFeedback, Header, reason};

    fn model() -> Model {
        Model::new(&Config::default_description().unwrap(), 7).unwrap()
    }

    fn texts(m: &Model) -> Vec<String> {
        m.events().iter().map(|e| e.text.clone()).collect()
    }

    /// The sampler hands a drain's acknowledgements over before its states, so states older
    /// than an acknowledged e-stop can follow it: they keep the attribution, a later reset
    /// ends it.
    #[test]
    fn an_estop_keeps_its_console_through_older_states_of_the_same_drain() {
        let mut m = model();
        let ok = |t_ns| SafetySample {
            motion_permitted: 1,
            t_ns,
            ..SafetySample::default()
        };
        m.on_safety(&ok(80), 1, 1);
        m.on_ack(
            &CommandAck {
                source: 7,
                kind: command::ESTOP,
                accepted: 1,
                t_ns: 100,
                reason: microhand_watchdog::AckCode::EstopLatched.code(),
                ..CommandAck::default()
            },
            2,
        );
        m.on_safety(&ok(90), 3, 3);
        let latched = |t_ns, reason| SafetySample {
            motion_permitted: 0,
            estop_latched: 1,
            reason,
            t_ns,
            ..SafetySample::default()
        };
        m.on_safety(&latched(100, reason::ESTOP_COMMAND), 4, 4);
        let t = texts(&m);
        assert!(
            t.contains(&"E-STOP latched: estop_command (e-stop from this console)".to_string()),
            "{t:?}"
        );
        m.on_safety(
            &SafetySample {
                generation: 1,
                ..ok(200)
            },
            5,
            5,
        );
        m.on_safety(&latched(300, reason::ESTOP_COMMAND), 6, 6);
        let t = texts(&m);
        assert!(
            t.contains(&"E-STOP latched: estop_command".to_string()),
            "a later latch attributed to the old e-stop: {t:?}"
        );
    }

    #[test]
    fn safety_changes_become_events_with_their_reasons() {
        let mut m = model();
        let ok = SafetySample {
            motion_permitted: 1,
            ..SafetySample::default()
        };
        m.on_safety(&ok, 1, 1);
        m.on_safety(&ok, 2, 2);
        assert_eq!(texts(&m), vec!["watchdog: motion permitted"]);
        m.on_ack(
            &CommandAck {
                source: 9,
                kind: command::ESTOP,
                accepted: 1,
                reason: microhand_watchdog::AckCode::EstopLatched.code(),
                ..CommandAck::default()
            },
            3,
        );
        let latched = SafetySample {
            motion_permitted: 0,
            estop_latched: 1,
            reason: reason::ESTOP_COMMAND,
            ..ok
        };
        m.on_safety(&latched, 4, 4);
        let t = texts(&m);
        assert!(
            t.contains(&"console 9: estop: accepted: e-stop latched".to_string()),
            "{t:?}"
        );
        assert!(
            t.contains(&"E-STOP latched: estop_command (e-stop from console 9)".to_string()),
            "{t:?}"
        );
        assert!(
            t.contains(&"motion permit withdrawn: estop_command".to_string()),
            "{t:?}"
        );
        m.on_safety(
            &SafetySample {
                reason: reason::ESTOP_COMMAND | reason::STAGE_DEADLINE,
                ..latched
            },
            5,
            5,
        );
        assert_eq!(texts(&m).last().unwrap(), "also latched: stage_deadline");
        let reset = SafetySample {
            generation: 1,
            ..ok
        };
        m.on_safety(&reset, 6, 6);
        let t = texts(&m);
        assert!(
            t.iter().any(|x| x.starts_with("reset: generation 1")),
            "{t:?}"
        );
        assert_eq!(t.last().unwrap(), "motion permitted");
        m.on_safety(
            &SafetySample {
                mode: mode::HOLD,
                motion_permitted: 0,
                console_clutch: 1,
                ..reset
            },
            7,
            7,
        );
        let t = texts(&m);
        assert!(
            t.contains(&"motion permit withdrawn: mode hold".to_string()),
            "{t:?}"
        );
        assert!(t.contains(&"console clutch held: the slaves hold".to_string()));
        assert_eq!(
            m.events()
                .iter()
                .filter(|e| e.level == Level::Error)
                .count(),
            2
        );
    }

    #[test]
    fn acknowledgements_track_every_console_and_refusals_are_shown() {
        let mut m = model();
        let c = UserCommand {
            seq: 5,
            kind: command::SCALE,
            value: 3.0,
            source: 7,
            t_ns: 0,
        };
        m.on_sent(&c, 100);
        assert_eq!(m.pending.len(), 1);
        let refused = CommandAck {
            seq: 5,
            source: 7,
            kind: command::SCALE,
            value: 3.0,
            accepted: 0,
            reason: microhand_watchdog::AckCode::ScaleOutOfRange.code(),
            ..CommandAck::default()
        };
        m.on_ack(&refused, 1);
        assert!(m.pending.is_empty());
        assert_eq!(
            texts(&m).last().unwrap(),
            "this console: scale 3: refused: motion scale outside teleop.motion_scale_range"
        );
        assert_eq!(m.own().scale, None, "a refusal changes no request");
        m.on_ack(
            &CommandAck {
                source: 3,
                kind: command::CLUTCH,
                value: 1.0,
                accepted: 1,
                ..CommandAck::default()
            },
            2,
        );
        assert_eq!(m.consoles[&3].clutch, Some(true));
        // A command never answered is reported once.
        m.on_sent(&UserCommand { seq: 6, ..c }, 1_000);
        m.tick(1_000 + ACK_TIMEOUT_NS / 2, 3);
        assert_eq!(m.pending.len(), 1);
        m.tick(2_000 + ACK_TIMEOUT_NS, 4);
        assert!(m.pending.is_empty());
        assert!(
            texts(&m)
                .last()
                .unwrap()
                .contains("no acknowledgement within 1 s")
        );
    }

    #[test]
    fn process_and_drive_changes_are_logged_once() {
        let mut m = model();
        let row = |state: ProcState, pid: u32| ProcessRow {
            role: "teleop".into(),
            state,
            pid: Some(pid),
            kernel_state: Some('S'),
            cycles: Some(1),
            output_age_ms: Some(1.0),
            report_age_ms: Some(1.0),
            errors: Some(0),
            cpu_percent: None,
        };
        m.on_processes(vec![row(ProcState::Alive, 10)], 1);
        assert!(m.events().is_empty(), "alive at start is not news");
        m.on_processes(vec![row(ProcState::Stopped, 10)], 2);
        m.on_processes(vec![row(ProcState::Stopped, 10)], 3);
        m.on_processes(vec![row(ProcState::Alive, 11)], 4);
        assert_eq!(
            texts(&m),
            vec![
                "teleop: stopped (kernel state S: frozen by a signal)",
                "teleop: restarted (pid 10 -> 11)",
                "teleop: alive"
            ]
        );
        let mut fb = FeedbackSample::default();
        for d in fb.drives.iter_mut() {
            d.state = 4;
        }
        m.on_feedback(&fb, 5);
        let mut stopped = fb;
        for d in stopped.drives.iter_mut() {
            d.state = 5;
        }
        stopped.drives[0] = DriveFeedback {
            state: 7,
            ..DriveFeedback::default()
        };
        m.on_feedback(&stopped, 6);
        let t = texts(&m);
        assert!(
            t.contains(&"left.theta1: enabled -> FAULT".to_string()),
            "{t:?}"
        );
        let qs = t
            .iter()
            .find(|x| x.ends_with("enabled -> quick stop"))
            .unwrap();
        assert!(qs.starts_with("left.d, left.l"), "{qs}");
    }

    #[test]
    fn latency_and_tracking_come_from_the_feedback_of_the_same_cycle() {
        let cfg = Config::default_description().unwrap();
        let mut m = Model::new(&cfg, 1).unwrap();
        m.start_attempt(TaskEnd::Operator, 0);
        // The slave at q = 0 with measured counts for q = 0: tracking error 0 against its FK.
        let kin = SlaveKinematics::new(&cfg.slave, &cfg.limits);
        let q = [0.0, 0.0, 0.05, 0.0, 0.0, 0.0];
        let g = kin.fk(&q);
        let dec = FeedbackDecoder::new(&cfg).unwrap();
        // Find counts that decode to q (the tendon stage's forward map).
        let mut ts = microhand_tendon::stage::TendonStage::new(&cfg).unwrap();
        let mut js = JointSample {
            header: Header::new(10, 1_000),
            ..JointSample::default()
        };
        let act = microhand_slave_ik::actuators::to_actuators(&cfg.slave, &q).unwrap();
        for arm in 0..ARMS {
            js.arms[arm].q = q;
            js.arms[arm].actuators = act;
            js.arms[arm].flags = flags::VALID;
        }
        let ms = ts.step(&js, 2_000);
        let mut target = TargetSample {
            header: Header::new(10, 1_000),
            ..TargetSample::default()
        };
        target.arms[1].pose = microhand_types::sample::Pose::from_parts(&g.r, &g.p);
        target.arms[1].flags = flags::VALID | flags::ENGAGED;
        m.on_target(&target, 0);
        let mut fb = FeedbackSample {
            header: Header::new(10, 1_000).stamped(stage::EGRESS, 251_000),
            ..FeedbackSample::default()
        };
        for arm in 0..ARMS {
            for k in 0..DRIVES_PER_ARM {
                fb.drives[arm * DRIVES_PER_ARM + k] = DriveFeedback {
                    actual_counts: ms.arms[arm].target_counts[k],
                    fresh: 1,
                    ..DriveFeedback::default()
                };
            }
        }
        let c: [i32; DRIVES_PER_ARM] = ms.arms[1].target_counts;
        let (qd, _) = dec.joints(&c).unwrap();
        let expect_mm = (kin.fk(&qd).p - g.p).norm() * 1e3;
        m.on_feedback(&fb, 0);
        assert_eq!(m.latency_us.last(), Some(250.0));
        assert!(m.tracking_mm[0].is_empty(), "the left arm is not engaged");
        let e = m.tracking_mm[1].last().unwrap();
        assert!((e - expect_mm).abs() < 1e-9 && e < 0.05, "{e} mm");
        // Feedback of a cycle whose target is unknown: no tracking figure.
        fb.header.seq = 99;
        m.on_feedback(&fb, 0);
        assert_eq!(m.tracking_mm[1].len(), 1);
    }
}
