//! The watchdog process's stage: every `watchdog.period_us` it takes every stage's newest
//! output stamp, the drive feedback, the node list and the operator commands, runs the
//! [`Observer`] and [`Watchdog::step`], and publishes the safety state, the only source of
//! "motion permitted".
//!
//! Deadlines run on the watchdog's own time ([`MonitorClock`]): a host stall that froze the
//! watchdog (and, as a rule, the pipeline with it) is not a stage's fault; a stage that hangs
//! while the watchdog runs is detected as before. The ticks are phased 3/5 of a period after
//! the master's acquisition ([`aligned_tick`]), so that the watchdog, which outranks the
//! pipeline, never runs while the chain does.
//!
//! The node list is scanned on a thread of its own at normal scheduling (a scan walks the node
//! directory and costs about 0.8 ms): iceoryx2 sees a dead process at once (its node's file lock
//! is gone), the stage deadline detects a death or a hang within 5 ms, the scan names the cause.

use crate::observe::{NodeScan, Observer, Seen};
use crate::{
    AckCode, Outcome, STAGE_NAMES, STAGES, Transition, Watchdog, aligned_tick, reason_names,
};
use microhand_runtime::events::{self, Event};
use microhand_runtime::{
    Inlet, Io, IoError, Latest, Outlet, Pacing, Published, Role, Stage, Topic, Transport,
};
use microhand_types::config::Config;
use microhand_types::sample::{
    CommandAck, FeedbackSample, JointSample, MasterSample, MotorSample, NetworkStatus,
    SafetySample, TargetSample, UserCommand, flags, reason, stage,
};
use microhand_types::time::MonitorClock;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

/// Most operator commands handled per tick (the command topic's queue).
pub const MAX_COMMANDS: usize = 64;

/// Node-list scan period.
const NODE_SCAN: std::time::Duration = std::time::Duration::from_millis(50);

/// What the watchdog reads each tick.
#[derive(Debug, Clone)]
pub struct WatchdogSide {
    /// Master acquisition output.
    pub master: Latest<MasterSample>,
    /// Teleop output.
    pub target: Latest<TargetSample>,
    /// Slave IK output.
    pub joints: Latest<JointSample>,
    /// Tendon output.
    pub motors: Latest<MotorSample>,
    /// CAN egress output.
    pub feedback: Latest<FeedbackSample>,
    /// Operator commands received since the last tick.
    pub commands: [UserCommand; MAX_COMMANDS],
    /// How many of `commands` are valid.
    pub n_commands: usize,
    /// The newest node scan.
    pub nodes: Option<NodeScan>,
    /// Patient side of a two-host run: the bridge's newest link report.
    pub network: Latest<NetworkStatus>,
}

impl Default for WatchdogSide {
    fn default() -> Self {
        Self {
            master: Latest::default(),
            target: Latest::default(),
            joints: Latest::default(),
            motors: Latest::default(),
            feedback: Latest::default(),
            commands: [UserCommand::default(); MAX_COMMANDS],
            n_commands: 0,
            nodes: None,
            network: Latest::default(),
        }
    }
}

/// A tick's output.
#[derive(Debug, Clone)]
pub struct WatchdogOut {
    /// The published safety state.
    pub safety: SafetySample,
    /// What changed.
    pub transition: Transition,
    /// The commands handled this tick and their outcomes.
    pub outcomes: [(UserCommand, Outcome); MAX_COMMANDS],
    /// How many of `outcomes` are valid.
    pub n_outcomes: usize,
    /// Each stage's output age at this tick, µs (watchdog time; u64::MAX = never seen).
    pub ages_us: [u64; STAGES],
}

impl Default for WatchdogOut {
    fn default() -> Self {
        Self {
            safety: SafetySample::default(),
            transition: Transition::default(),
            outcomes: [(
                UserCommand::default(),
                Outcome::Refused(AckCode::UnknownKind),
            ); MAX_COMMANDS],
            n_outcomes: 0,
            ages_us: [u64::MAX; STAGES],
        }
    }
}

/// The watchdog process's stage.
pub struct WatchdogService {
    /// The pure watchdog.
    pub wd: Watchdog,
    observer: Observer,
    clock: MonitorClock,
    period_ns: u64,
    stage_timeout_ns: u64,
    latch_ns: u64,
    anchor: Option<u64>,
    stall_ns: u64,
    feedback_seen: u64,
    drive_fault_logged: bool,
    next_counters_ns: u64,
    /// The patient side of a two-host run (the network tier applies).
    patient: bool,
}

/// Period of the [`Event::SafetyCounters`] line in the event log, ns.
const COUNTERS_EVENT_NS: u64 = 1_000_000_000;

fn names(bits: u32) -> Vec<String> {
    reason_names(bits).map(str::to_string).collect()
}

fn ages(ages_us: &[u64; STAGES]) -> std::collections::BTreeMap<String, u64> {
    STAGE_NAMES
        .iter()
        .zip(ages_us)
        .filter(|(_, a)| **a != u64::MAX)
        .map(|(n, a)| ((*n).to_string(), *a))
        .collect()
}

impl WatchdogService {
    /// The watchdog of the configured pipeline. A `restarted` watchdog starts with the e-stop
    /// latched: it cannot know what happened while it was away.
    pub fn new(cfg: &Config, restarted: bool) -> Self {
        let period_ns = u64::from(cfg.watchdog.period_us) * 1000;
        let mut wd = Watchdog::new(cfg);
        if restarted {
            wd.latch(reason::PROCESS_DEAD);
        }
        Self {
            wd,
            observer: Observer::new(cfg),
            clock: MonitorClock::new(period_ns),
            period_ns,
            stage_timeout_ns: u64::from(cfg.watchdog.stage_timeout_us) * 1000,
            latch_ns: u64::from(cfg.watchdog.latch_after_ms) * 1_000_000,
            anchor: None,
            stall_ns: 0,
            feedback_seen: 0,
            drive_fault_logged: false,
            next_counters_ns: 0,
            patient: cfg.network.role == microhand_types::config::NetworkRole::Patient,
        }
    }
}

impl Stage for WatchdogService {
    type Input = ();
    type Side = WatchdogSide;
    type Output = WatchdogOut;
    type Io<T: Transport> = WatchdogIo<T>;

    fn role(&self) -> Role {
        Role::Watchdog
    }

    fn pacing(&self) -> Pacing {
        Pacing::Clock {
            period_ns: self.period_ns,
        }
    }

    fn input_topic(&self) -> Option<Topic> {
        None
    }

    fn woke(&mut self, scheduled_ns: u64, now_ns: u64) {
        self.stall_ns = self.clock.tick(scheduled_ns, now_ns);
    }

    fn next_tick(&self, nominal_ns: u64, now_ns: u64) -> u64 {
        // Never earlier than a quarter period from now: a late tick does not cause a burst.
        aligned_tick(nominal_ns, self.anchor, self.period_ns).max(now_ns + self.period_ns / 4)
    }

    fn step(&mut self, _input: Option<&()>, side: &WatchdogSide, wall: u64, out: &mut WatchdogOut) {
        let now = self.clock.now(wall);
        if self.stall_ns > self.latch_ns && self.wd.armed() {
            // The watchdog itself was away longer than the latch threshold (stopped, or the
            // host froze): the egress has quick-stopped on its stale permit meanwhile, and the
            // watchdog cannot know what happened. Latch, as a restarted watchdog does.
            self.wd.latch(reason::STAGE_DEADLINE);
        }
        // A stage's output time is its own publish stamp (not our read time), capped at now.
        let at = |t: Option<u64>| t.map(|t| self.clock.at(t.min(wall)));
        let stamps = [
            at(side
                .master
                .get()
                .map(|s| s.header.t_stage_ns[stage::MASTER])),
            at(side
                .target
                .get()
                .map(|s| s.header.t_stage_ns[stage::TELEOP])),
            at(side
                .joints
                .get()
                .map(|s| s.header.t_stage_ns[stage::SLAVE_IK])),
            at(side
                .motors
                .get()
                .map(|s| s.header.t_stage_ns[stage::TENDON])),
            at(side
                .feedback
                .get()
                .map(|s| s.header.t_stage_ns[stage::EGRESS])),
        ];
        if let Some(m) = side.master.get() {
            // The master's publish stamp: its cycle's phase on this host (a bridged sample's
            // acquisition time is the console's).
            self.anchor = Some(m.header.t_stage_ns[stage::MASTER]).filter(|t| *t > 0 && *t <= wall);
        }
        let feedback = (side.feedback.received != self.feedback_seen)
            .then(|| side.feedback.get())
            .flatten();
        self.feedback_seen = side.feedback.received;
        let seen = Seen {
            stage_stamp_ns: stamps,
            feedback,
            nodes: side.nodes,
            engaged: side
                .target
                .get()
                .is_some_and(|t| t.arms.iter().any(|a| a.flags & flags::ENGAGED != 0)),
            network: crate::NetworkObs {
                master_acquired_ns: side
                    .master
                    .get()
                    .map(|m| m.header.t_acquire_ns)
                    .filter(|t| *t > 0)
                    .map(|t| self.clock.at(t.min(wall))),
                scale_cap: side.network.get().map_or(0.0, |n| n.max_stable_scale),
            },
            camera_pedal: side.master.get().is_some_and(|m| {
                m.arms.iter().any(|a| {
                    a.flags & (flags::VALID | flags::CAMERA_PEDAL)
                        == flags::VALID | flags::CAMERA_PEDAL
                })
            }),
        };
        let obs = *self.observer.observe(&seen);
        out.n_outcomes = 0;
        for c in &side.commands[..side.n_commands.min(MAX_COMMANDS)] {
            let o = self.wd.command(c, &obs, now);
            out.outcomes[out.n_outcomes] = (*c, o);
            out.n_outcomes += 1;
        }
        let (mut s, tr) = self.wd.step(&obs, now);
        // Consumers compare the sample's time with their CLOCK_MONOTONIC.
        s.t_ns = wall;
        out.safety = s;
        out.transition = tr;
        out.ages_us = obs
            .last_output_ns
            .map(|t| t.map_or(u64::MAX, |t| now.saturating_sub(t) / 1000));
    }

    fn after(&mut self, out: &WatchdogOut, wall: u64) {
        if self.stall_ns > self.latch_ns && self.wd.armed() {
            tracing::error!(
                stall_us = self.stall_ns / 1000,
                "watchdog away longer than watchdog.latch_after_ms: E-STOP latched"
            );
        } else if self.stall_ns > self.stage_timeout_ns {
            tracing::warn!(
                stall_us = self.stall_ns / 1000,
                "watchdog was not scheduled (host stall): that time is not counted against the stages"
            );
        }
        let fault = self.observer.observation().drive_fault;
        if fault && !self.drive_fault_logged {
            tracing::error!(cause = ?self.observer.drive_fault(), "drive fault or missing drive feedback");
        }
        self.drive_fault_logged = fault;
        for (c, o) in &out.outcomes[..out.n_outcomes] {
            match o {
                Outcome::Accepted(what) => tracing::warn!(
                    source = c.source,
                    kind = c.kind,
                    value = c.value,
                    "operator command accepted: {}",
                    what.text()
                ),
                Outcome::Refused(why) => tracing::warn!(
                    source = c.source,
                    kind = c.kind,
                    value = c.value,
                    "operator command refused: {}",
                    why.text()
                ),
            }
        }
        let tr = &out.transition;
        if tr.latched != 0 {
            let reasons: Vec<&str> = reason_names(tr.latched).collect();
            tracing::error!(
                stage = tr.stage.map(|i| STAGE_NAMES[i]),
                ?reasons,
                ages_us = ?out.ages_us,
                stalled_us = self.clock.stalled_ns() / 1000,
                t_mono_ns = wall,
                "E-STOP latched"
            );
        }
        if let Some(bits) = tr.hold_began {
            tracing::warn!(
                reasons = ?reason_names(bits).collect::<Vec<_>>(),
                ages_us = ?out.ages_us,
                "HOLD: motion withdrawn (not latched), drives halted"
            );
        }
        if let Some(d) = tr.hold_ended_ns {
            let s = &out.safety;
            tracing::warn!(
                hold_us = d / 1000,
                holds = s.holds,
                longest_us = s.hold_longest_us,
                latched = s.estop_latched == 1,
                "hold ended"
            );
        }
        if let Some(p) = tr.permitted {
            tracing::warn!(permitted = p, reasons = ?reason_names(out.safety.reason).collect::<Vec<_>>(), "motion permission changed");
        }
        if events::enabled() {
            self.emit_events(out, wall);
        }
    }
}

impl WatchdogService {
    /// The event log's lines of this tick: what the step decided (its [`Transition`] and the
    /// commands' outcomes), and the counters once a second.
    fn emit_events(&mut self, out: &WatchdogOut, wall: u64) {
        for (c, o) in &out.outcomes[..out.n_outcomes] {
            let (accepted, outcome) = match o {
                Outcome::Accepted(what) => (true, what.text()),
                Outcome::Refused(why) => (false, why.text()),
            };
            events::emit(Event::Command {
                source: c.source,
                command: microhand_types::sample::command::name(c.kind).to_string(),
                value: c.value,
                accepted,
                outcome: outcome.to_string(),
            });
        }
        let tr = &out.transition;
        if let Some(bits) = tr.hold_began {
            events::emit(Event::Hold {
                reasons: names(bits),
                ages_us: ages(&out.ages_us),
            });
        }
        if let Some(d) = tr.hold_ended_ns {
            events::emit(Event::HoldEnded {
                hold_us: d / 1000,
                latched: out.safety.estop_latched == 1,
            });
        }
        if tr.latched != 0 {
            events::emit(Event::Latch {
                stage: tr.stage.map(|i| STAGE_NAMES[i].to_string()),
                reasons: names(tr.latched),
                ages_us: ages(&out.ages_us),
                stalled_us: self.clock.stalled_ns() / 1000,
            });
        }
        if let Some(p) = tr.permitted {
            events::emit(Event::Permit {
                permitted: p,
                reasons: names(out.safety.reason | out.safety.hold_reason),
            });
        }
        let changed = tr.latched != 0 || tr.hold_began.is_some() || tr.hold_ended_ns.is_some();
        if changed || wall >= self.next_counters_ns {
            self.next_counters_ns = wall.saturating_add(COUNTERS_EVENT_NS);
            let s = &out.safety;
            events::emit(Event::SafetyCounters {
                engaged_cycles: s.engaged_cycles,
                engaged_permitted_cycles: s.engaged_permitted_cycles,
                holds: s.holds,
                hold_total_us: s.hold_total_us,
                latches: s.latches,
            });
        }
    }
}

/// The watchdog's ports: every stage's output, the commands, the safety topic, the node
/// scanner.
pub struct WatchdogIo<T: Transport> {
    master: T::Inlet<MasterSample>,
    target: T::Inlet<TargetSample>,
    joints: T::Inlet<JointSample>,
    motors: T::Inlet<MotorSample>,
    feedback: T::Inlet<FeedbackSample>,
    commands: T::Inlet<UserCommand>,
    safety: T::Outlet<SafetySample>,
    /// One acknowledgement per command handled; the consoles poll it (no wake-up to send).
    acks: T::Outlet<CommandAck>,
    network: Option<T::Inlet<NetworkStatus>>,
    scan: Option<Arc<AtomicU32>>,
    stop: Arc<AtomicBool>,
    stepped: bool,
}

fn spawn_node_scanner(prefix: String, stop: Arc<AtomicBool>) -> Result<Arc<AtomicU32>, IoError> {
    let word = Arc::new(AtomicU32::new(0));
    let out = Arc::clone(&word);
    let names: Vec<String> = STAGE_NAMES
        .iter()
        .map(|r| format!("{prefix}.{r}"))
        .collect();
    // Spawned before the process turns real-time: the scanner stays on normal scheduling.
    std::thread::Builder::new()
        .name("mh-node-scan".into())
        .spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let nodes = microhand_types::ipc::list_nodes(&prefix);
                let mut s = NodeScan::default();
                for (i, name) in names.iter().enumerate() {
                    match nodes.iter().find(|(n, _)| n == name).map(|(_, a)| *a) {
                        Some(true) => s.alive[i] = true,
                        Some(false) => s.dead[i] = true,
                        None => {}
                    }
                }
                out.store(s.to_word(), Ordering::Release);
                std::thread::sleep(NODE_SCAN);
            }
        })
        .map_err(|e| IoError::Device {
            what: "node scanner thread".into(),
            detail: e.to_string(),
        })?;
    Ok(word)
}

impl<T: Transport> Io<T, WatchdogService> for WatchdogIo<T> {
    fn open(t: &mut T, stage: &WatchdogService) -> Result<Self, IoError> {
        let stop = Arc::new(AtomicBool::new(false));
        let scan = match t.node_prefix() {
            Some(p) => Some(spawn_node_scanner(p.to_string(), Arc::clone(&stop))?),
            None => None,
        };
        Ok(Self {
            master: t.inlet(&Topic::of::<MasterSample>(), false)?,
            target: t.inlet(&Topic::of::<TargetSample>(), false)?,
            joints: t.inlet(&Topic::of::<JointSample>(), false)?,
            motors: t.inlet(&Topic::of::<MotorSample>(), false)?,
            feedback: t.inlet(&Topic::of::<FeedbackSample>(), false)?,
            commands: t.inlet(&Topic::of::<UserCommand>(), false)?,
            safety: t.outlet(&Topic::of::<SafetySample>())?,
            acks: t.outlet(&Topic::of::<CommandAck>())?,
            network: if stage.patient {
                Some(t.inlet(&Topic::of::<NetworkStatus>(), false)?)
            } else {
                None
            },
            scan,
            stop,
            stepped: false,
        })
    }

    fn refresh(&mut self, side: &mut WatchdogSide, now_ns: u64) -> bool {
        let mut fresh = side.master.take(&mut self.master, now_ns);
        fresh |= side.target.take(&mut self.target, now_ns);
        fresh |= side.joints.take(&mut self.joints, now_ns);
        fresh |= side.motors.take(&mut self.motors, now_ns);
        fresh |= side.feedback.take(&mut self.feedback, now_ns);
        if let Some(n) = &mut self.network {
            fresh |= side.network.take(n, now_ns);
        }
        if self.stepped {
            side.n_commands = 0;
            self.stepped = false;
        }
        while side.n_commands < MAX_COMMANDS {
            let Some(c) = self.commands.receive() else {
                break;
            };
            side.commands[side.n_commands] = c;
            side.n_commands += 1;
            fresh = true;
        }
        if let Some(w) = &self.scan {
            side.nodes = NodeScan::from_word(w.load(Ordering::Acquire));
        }
        fresh
    }

    fn publish(&mut self, out: &mut WatchdogOut, now: &dyn Fn() -> u64) -> Published {
        self.stepped = true;
        // The acknowledgements before the state they caused: a console that reads the states
        // first and then the acknowledgements has the acknowledgement of every state it read
        // (and can say who latched an e-stop). Only a tick with commands has any.
        for (c, o) in &out.outcomes[..out.n_outcomes] {
            if !self.acks.publish(&o.ack(c, out.safety.t_ns)) {
                tracing::error!("acknowledgement publish failed");
            }
        }
        let ok = self.safety.publish(&out.safety);
        Published {
            header: None,
            stamp_ns: now(),
            sent: true,
            failed: !ok,
        }
    }

    fn notify(&mut self) {
        self.safety.notify();
    }

    fn finish(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}
