//! The watchdog: the only source of "motion permitted".
//!
//! It watches every pipeline stage (a deadline on each stage's output, and iceoryx2's dead-node
//! detection, fed in by the shell as an [`Observation`]), the drives (faults, stale feedback),
//! and the redundant operator commands (the paper's HMI buttons and pedals, `microhand cmd`).
//! Every cycle it publishes a [`SafetySample`].
//!
//! Two tiers (a non-real-time host stalls for milliseconds several times a minute; a design that
//! latches on every stall never runs):
//! * **hold** (not latched): a stage output older than `watchdog.stage_timeout_us`
//!   ([`reason::STAGE_LATE`]) or drive feedback missing for a few cycles ([`reason::DRIVE_LATE`])
//!   withdraws the permit at once (the egress halts the drives, enabled, targets frozen). Once
//!   no hold cause has been seen for `watchdog.resume_after_cycles` cycles, motion is permitted
//!   again by itself (teleop re-anchors: no jump, master motion during the hold not replayed).
//! * **latch** (e-stop until `reset`): a process dead ([`reason::PROCESS_DEAD`]); a stage
//!   silent longer than `watchdog.latch_after_ms` ([`reason::STAGE_DEADLINE`]); a drive fault or
//!   EMCY ([`reason::DRIVE_FAULT`]); an operator e-stop; more than `watchdog.max_holds_per_min`
//!   holds within the last minute ([`reason::HOLD_BUDGET`]: the host cannot run this
//!   configuration).
//!
//! The sample carries the hold statistics (count, total, longest) and the availability
//! counters: engaged cycles, and engaged cycles with motion permitted and not halted by the
//! CAN egress (which halts on its own when the permit or command reaching it is stale).
//!
//! Priorities, most conservative first:
//! * an e-stop (command or fault) wins over everything and stays latched until `reset`;
//! * `reset` is refused while the cause persists, and never re-engages by itself: it bumps the
//!   generation, and the teleop stage then requires the operator to engage again;
//! * a clutch from any console holds the slave, whatever the master's pedal says;
//! * `mode hold` from any console stops motion until that console sets `mode teleop` (or
//!   `mode camera`);
//! * `mode camera` (camera control: the instruments hold, the hands move the endoscope) is a
//!   setting: the last of `mode camera` / `mode teleop` from any console is in force, under any
//!   console's hold; a reset returns to teleop (the operator chooses the mode again);
//! * the surgeon's camera pedal (the master console's, in the master samples) is camera control
//!   while it is held, whatever the mode setting (as the clinical consoles' camera pedal); its
//!   release returns to the setting; any console's hold or an e-stop wins over it;
//! * the motion scale in force is the smallest one any console asked for (and one that breaks
//!   Llewellyn's criterion, `microhand stability`, is refused);
//! * the other run-time parameters (grip amplitude, tremor cutoff, orientation mode) are
//!   settings, not overrides: the last accepted request from any console is in force; an
//!   orientation-mode change is refused while an arm is engaged (it would rotate the mapping
//!   under the surgeon's hand).
//!
//! Every command gets an [`Outcome`] with an [`AckCode`] (what was done, or why not), which the
//! shell publishes as a [`CommandAck`] ([`Outcome::ack`]) so that the sender can show it.
//!
//! ```
//! use microhand_watchdog::{Watchdog, Observation, STAGES};
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let mut w = Watchdog::new(&cfg);
//! let obs = Observation { last_output_ns: [Some(1_000_000); STAGES], ..Observation::default() };
//! let (s, _) = w.step(&obs, 1_500_000);
//! assert_eq!(s.motion_permitted, 1);
//! ```

pub mod observe;
pub mod service;

use microhand_types::config::Config;
use microhand_types::sample::{
    CommandAck, SafetySample, UserCommand, command, mode, orientation, param, reason,
};

/// Number of watched stages.
pub const STAGES: usize = 5;
/// Names of the watched stages (also their node roles).
pub const STAGE_NAMES: [&str; STAGES] = ["master", "teleop", "slave-ik", "tendon", "can-egress"];
/// Distinct command sources remembered (consoles, pedals).
pub const MAX_SOURCES: usize = 8;

/// What the shell saw this cycle.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Observation {
    /// Receive time of each stage's latest output, ns (None = never seen).
    pub last_output_ns: [Option<u64>; STAGES],
    /// Each stage's process was found dead (iceoryx2 node monitor) or gone.
    pub dead: [bool; STAGES],
    /// A drive reported a fault or EMCY, or its feedback is missing for longer than
    /// `watchdog.latch_after_ms`: latch.
    pub drive_fault: bool,
    /// A drive's feedback is missing for a few cycles (less than the latch threshold): hold.
    pub drive_late: bool,
    /// An arm is engaged (the teleop stage's latest targets): orientation-mode changes wait.
    pub engaged: bool,
    /// The CAN egress reports the drives halted (CiA 402 Halt) in its newest feedback: no motion
    /// reaches them even if this watchdog permits it (the egress found the permit or the command
    /// stale). Not a cause of anything here; counted against availability.
    pub drives_halted: bool,
    /// The master console's camera pedal is pressed (newest master sample, a valid arm with
    /// [`flags::CAMERA_PEDAL`](microhand_types::sample::flags::CAMERA_PEDAL)): camera control.
    pub camera_pedal: bool,
    /// Patient side of a two-host run: the link as the bridge reports it (ignored on one host).
    pub network: NetworkObs,
}

/// What the patient side's watchdog sees of the link to the console (its network tier).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NetworkObs {
    /// The console's acquisition time, in this host's clock, of the newest master sample the
    /// master stage used or held, ns (None: none came yet).
    pub master_acquired_ns: Option<u64>,
    /// The largest motion scale stable at the link's measured delays
    /// ([`microhand_types::sample::NetworkStatus::max_stable_scale`]; 0 = not measured yet).
    pub scale_cap: f64,
}

/// A state change to log (no allocation in the cycle).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Transition {
    /// Newly latched reasons ([`reason`] bits).
    pub latched: u32,
    /// The stage whose fault latched, if any.
    pub stage: Option<usize>,
    /// Permission changed to this value.
    pub permitted: Option<bool>,
    /// A hold began: its [`reason`] hold bits, and the late stage if one.
    pub hold_began: Option<u32>,
    /// A hold ended (resumed, or escalated to a latch): its duration, ns.
    pub hold_ended_ns: Option<u64>,
}

/// What the watchdog did with an operator command: the reason code of a [`CommandAck`]. Codes
/// below [`AckCode::FIRST_REFUSAL`] are accepted commands, the others refusals (nothing changed;
/// the safety reaction of a refusal is none: the state stays as it was).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum AckCode {
    /// E-stop latched (never refused).
    EstopLatched = 1,
    /// Latched e-stop cleared; the generation moved on, so the operator must engage again.
    ResetDone = 2,
    /// This console holds the clutch.
    ClutchOn = 3,
    /// This console released its clutch.
    ClutchOff = 4,
    /// Motion scale request recorded (the smallest request of all consoles is in force).
    ScaleRequested = 5,
    /// This console holds the system in mode hold.
    ModeHold = 6,
    /// This console no longer holds (mode teleop).
    ModeTeleop = 7,
    /// Grip amplitude factor in force.
    GripSet = 8,
    /// Tremor filter cutoff in force (0 = off).
    TremorSet = 9,
    /// Orientation engage mode in force from the next engagement.
    OrientationSet = 10,
    /// Camera-control mode in force (and this console no longer holds).
    ModeCamera = 11,
    /// The command table is full (at most [`MAX_SOURCES`] consoles with requests).
    TooManySources = 100,
    /// A sequence number not above the source's last one (a replay or reordering).
    DuplicateOrOutOfOrder = 101,
    /// `reset` while nothing is latched.
    NothingToReset = 102,
    /// `reset` while the cause of the latch persists.
    FaultPersists = 103,
    /// Clutch value other than 0 or 1.
    BadClutchValue = 104,
    /// Motion scale not finite or outside `teleop.motion_scale_range`.
    ScaleOutOfRange = 105,
    /// Motion scale that breaks Llewellyn's absolute stability criterion (eqs. 28-37).
    ScaleUnstable = 106,
    /// Mode value other than teleop, hold or camera.
    UnknownMode = 107,
    /// A command kind this watchdog does not know.
    UnknownKind = 108,
    /// Grip amplitude not finite or outside `teleop.grip_amplitude_range`.
    GripOutOfRange = 109,
    /// Tremor cutoff neither 0 (off) nor within `teleop.tremor_filter_cutoff_range_hz`.
    TremorOutOfRange = 110,
    /// Orientation value other than absolute or relative.
    UnknownOrientation = 111,
    /// Orientation-mode change while an arm is engaged.
    OrientationWhileEngaged = 112,
}

impl AckCode {
    /// The first refusal code.
    pub const FIRST_REFUSAL: u32 = 100;

    /// Every code, for the text table.
    pub const ALL: [Self; 24] = [
        Self::EstopLatched,
        Self::ResetDone,
        Self::ClutchOn,
        Self::ClutchOff,
        Self::ScaleRequested,
        Self::ModeHold,
        Self::ModeTeleop,
        Self::GripSet,
        Self::TremorSet,
        Self::OrientationSet,
        Self::ModeCamera,
        Self::TooManySources,
        Self::DuplicateOrOutOfOrder,
        Self::NothingToReset,
        Self::FaultPersists,
        Self::BadClutchValue,
        Self::ScaleOutOfRange,
        Self::ScaleUnstable,
        Self::UnknownMode,
        Self::UnknownKind,
        Self::GripOutOfRange,
        Self::TremorOutOfRange,
        Self::UnknownOrientation,
        Self::OrientationWhileEngaged,
    ];

    /// The operator's text for this code.
    pub const fn text(self) -> &'static str {
        match self {
            Self::EstopLatched => "e-stop latched",
            Self::ResetDone => "reset: the operator must engage again",
            Self::ClutchOn => "console clutch on",
            Self::ClutchOff => "console clutch off",
            Self::ScaleRequested => "motion scale request",
            Self::ModeHold => "mode hold",
            Self::ModeTeleop => "mode teleop",
            Self::GripSet => "grip amplitude set",
            Self::TremorSet => "tremor filter cutoff set",
            Self::OrientationSet => "orientation mode set (applies at the next engagement)",
            Self::ModeCamera => "mode camera: the instruments hold, the hands move the endoscope",
            Self::TooManySources => "too many command sources",
            Self::DuplicateOrOutOfOrder => "duplicate or out-of-order command",
            Self::NothingToReset => "nothing to reset",
            Self::FaultPersists => "the fault persists",
            Self::BadClutchValue => "clutch value must be 0 or 1",
            Self::ScaleOutOfRange => "motion scale outside teleop.motion_scale_range",
            Self::ScaleUnstable => "motion scale breaks Llewellyn's stability criterion",
            Self::UnknownMode => "unknown mode",
            Self::UnknownKind => "unknown command kind",
            Self::GripOutOfRange => "grip amplitude outside teleop.grip_amplitude_range",
            Self::TremorOutOfRange => {
                "tremor cutoff neither 0 (off) nor within teleop.tremor_filter_cutoff_range_hz"
            }
            Self::UnknownOrientation => "unknown orientation mode",
            Self::OrientationWhileEngaged => {
                "orientation mode changes only while no arm is engaged (clutch first)"
            }
        }
    }

    /// The code's number in a [`CommandAck`].
    pub const fn code(self) -> u32 {
        self as u32
    }

    /// The code of a number, if it is one.
    pub fn from_code(code: u32) -> Option<Self> {
        Self::ALL.iter().copied().find(|c| c.code() == code)
    }

    /// Whether this code is an acceptance.
    pub const fn accepted(self) -> bool {
        (self as u32) < Self::FIRST_REFUSAL
    }
}

/// The text of a [`CommandAck::reason`] code (for a code this build does not know, a generic
/// text: a console built from an older commit still shows something).
pub fn ack_text(code: u32) -> &'static str {
    AckCode::from_code(code).map_or("unknown reason code", AckCode::text)
}

/// The outcome of an operator command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Accepted and applied.
    Accepted(AckCode),
    /// Refused, with the reason; nothing changed.
    Refused(AckCode),
}

impl Outcome {
    fn of(code: AckCode) -> Self {
        if code.accepted() {
            Self::Accepted(code)
        } else {
            Self::Refused(code)
        }
    }

    /// The reason code.
    pub fn code(self) -> AckCode {
        match self {
            Self::Accepted(c) | Self::Refused(c) => c,
        }
    }

    /// The operator's text.
    pub fn text(self) -> &'static str {
        self.code().text()
    }

    /// The acknowledgement of command `c`, handled at `t_ns`.
    pub fn ack(self, c: &UserCommand, t_ns: u64) -> CommandAck {
        CommandAck {
            seq: c.seq,
            t_ns,
            value: c.value,
            source: c.source,
            kind: c.kind,
            reason: self.code().code(),
            accepted: u8::from(matches!(self, Self::Accepted(_))),
            _pad: [0; 3],
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Source {
    id: u32,
    clutch: bool,
    hold: bool,
    scale: f64,
    last_seq: u64,
}

impl Source {
    /// A source whose requests influence nothing (its slot may be given to a new source).
    fn neutral(&self) -> bool {
        !self.clutch && !self.hold && self.scale == 0.0
    }
}

/// The hold tier's state and statistics.
#[derive(Debug, Clone, Default)]
struct Holds {
    /// Start of the hold in force.
    since_ns: Option<u64>,
    /// Hold bits seen during the hold in force.
    bits: u32,
    /// Last time a hold cause was seen.
    last_cause_ns: u64,
    /// Start times of the holds within the last minute (oldest first), at most
    /// `max_per_min + 1` entries (allocated once, in `new`).
    recent: std::collections::VecDeque<u64>,
    count: u32,
    total_ns: u64,
    longest_ns: u64,
}

/// The pure watchdog.
#[derive(Debug, Clone)]
pub struct Watchdog {
    timeout_ns: u64,
    latch_ns: u64,
    resume_ns: u64,
    cycle_ns: u64,
    max_holds_per_min: usize,
    holds: Holds,
    last_step_ns: Option<u64>,
    was_engaged: bool,
    engaged_ns: u64,
    engaged_permitted_ns: u64,
    latches: u32,
    latch_causes: u32,
    last_permitted: bool,
    last_drives_halted: bool,
    max_stable_scale: f64,
    grip_range: [f64; 2],
    tremor_range: [f64; 2],
    grip_amplitude: Option<f64>,
    tremor_cutoff_hz: Option<f64>,
    orientation: Option<u8>,
    /// Camera-control mode requested (`mode camera`, until `mode teleop` or a reset).
    camera: bool,
    latched: u32,
    generation: u32,
    seq: u64,
    seen: [bool; STAGES],
    sources: [Option<Source>; MAX_SOURCES],
    scale_range: [f64; 2],
    permitted: bool,
    drive_grace_until_ns: u64,
    configured_scale: f64,
    network: Option<NetworkTier>,
}

/// The patient side's limits on the master samples that cross the network.
#[derive(Debug, Clone, Copy)]
struct NetworkTier {
    /// `network.max_sample_age_ms`, ns: an older master sample holds.
    max_age_ns: u64,
    /// `network.latch_after_ms`, ns: no usable sample for this long latches.
    latch_ns: u64,
}

/// After a reset the drives get this long to clear their faults (the egress sends the fault
/// reset edge and re-enables them); meanwhile a drive fault does not latch again, but motion is
/// not permitted either.
pub const DRIVE_RESET_GRACE_NS: u64 = 300_000_000;

/// The window of `watchdog.max_holds_per_min`, ns.
pub const HOLD_WINDOW_NS: u64 = 60_000_000_000;

impl Watchdog {
    /// A watchdog with the configured stage timeout and run-time parameter ranges. It computes
    /// the largest motion scale that keeps the `[stability]` loop absolutely stable once, here
    /// (a bisection over Llewellyn verdicts, milliseconds): a command is then one comparison.
    pub fn new(cfg: &Config) -> Self {
        let cycle_ns = cfg.cycle_ns().max(1);
        let max_holds = usize::try_from(cfg.watchdog.max_holds_per_min).unwrap_or(usize::MAX);
        Self {
            timeout_ns: u64::from(cfg.watchdog.stage_timeout_us) * 1000,
            latch_ns: u64::from(cfg.watchdog.latch_after_ms) * 1_000_000,
            resume_ns: u64::from(cfg.watchdog.resume_after_cycles) * cycle_ns,
            cycle_ns,
            max_holds_per_min: max_holds,
            holds: Holds {
                recent: std::collections::VecDeque::with_capacity(max_holds.saturating_add(1)),
                ..Holds::default()
            },
            last_step_ns: None,
            was_engaged: false,
            engaged_ns: 0,
            engaged_permitted_ns: 0,
            latches: 0,
            latch_causes: 0,
            last_permitted: false,
            last_drives_halted: false,
            max_stable_scale: microhand_teleop::stability::max_stable_scale(&cfg.stability),
            grip_range: cfg.teleop.grip_amplitude_range,
            tremor_range: cfg.teleop.tremor_filter_cutoff_range_hz,
            grip_amplitude: None,
            tremor_cutoff_hz: None,
            orientation: None,
            camera: false,
            latched: 0,
            generation: 0,
            seq: 0,
            seen: [false; STAGES],
            sources: [None; MAX_SOURCES],
            scale_range: cfg.teleop.motion_scale_range,
            permitted: false,
            drive_grace_until_ns: 0,
            configured_scale: cfg.teleop.motion_scale,
            network: (cfg.network.role == microhand_types::config::NetworkRole::Patient).then(
                || NetworkTier {
                    max_age_ns: u64::from(cfg.network.max_sample_age_ms) * 1_000_000,
                    latch_ns: u64::from(cfg.network.latch_after_ms) * 1_000_000,
                },
            ),
        }
    }

    /// Latches an e-stop (e.g. a restarted watchdog starts latched: it cannot know what happened
    /// while it was away). Cleared only by `reset`.
    pub fn latch(&mut self, bits: u32) {
        if self.latched == 0 && bits != 0 {
            self.latches = self.latches.saturating_add(1);
        }
        self.latch_causes |= bits;
        self.latched |= bits;
    }

    /// Every stage has produced output once: faults latch from now on.
    pub fn armed(&self) -> bool {
        self.seen.iter().all(|s| *s)
    }

    /// Latched e-stop reasons (0 = none).
    pub fn latched(&self) -> u32 {
        self.latched
    }

    /// The largest motion scale a console may ask for without breaking Llewellyn's criterion.
    pub fn max_stable_scale(&self) -> f64 {
        self.max_stable_scale
    }

    /// The causes seen in `obs`: (latch bits, hold bits, the first stage involved).
    fn causes(&self, obs: &Observation, now_ns: u64) -> (u32, u32, Option<usize>) {
        let (mut latch, mut hold) = (0, 0);
        let mut stage = None;
        // Armed only once every stage has produced output: start-up is not a fault (the
        // launcher reports a process that fails to start), and motion is not permitted yet.
        if !self.seen.iter().all(|s| *s) {
            return (0, 0, None);
        }
        for i in 0..STAGES {
            if obs.dead[i] {
                latch |= reason::PROCESS_DEAD;
                stage = stage.or(Some(i));
            }
            let age = obs.last_output_ns[i].map_or(u64::MAX, |t| now_ns.saturating_sub(t));
            if age > self.latch_ns {
                latch |= reason::STAGE_DEADLINE;
                stage = stage.or(Some(i));
            } else if age > self.timeout_ns {
                hold |= reason::STAGE_LATE;
                stage = stage.or(Some(i));
            }
        }
        if obs.drive_fault {
            latch |= reason::DRIVE_FAULT;
        }
        if obs.drive_late {
            hold |= reason::DRIVE_LATE;
        }
        if let Some(n) = &self.network {
            // The network tier (patient side): the age of the console's newest sample, not the
            // master stage's output (which is local and fresh every cycle). Before the first
            // sample, and while the link's delay (so the stable scale) is unknown: hold.
            match obs.network.master_acquired_ns {
                Some(t) => {
                    let age = now_ns.saturating_sub(t);
                    if age > n.latch_ns {
                        latch |= reason::LINK_LOST;
                        stage = stage.or(Some(0));
                    } else if age > n.max_age_ns {
                        hold |= reason::LINK_LATE;
                    }
                }
                None => hold |= reason::LINK_LATE,
            }
            // NaN or not positive: not known.
            if obs.network.scale_cap.partial_cmp(&0.0) != Some(core::cmp::Ordering::Greater) {
                hold |= reason::LINK_LATE;
            }
        }
        (latch, hold, stage)
    }

    fn faults(&self, obs: &Observation, now_ns: u64) -> (u32, Option<usize>) {
        let (latch, _, stage) = self.causes(obs, now_ns);
        (latch, stage)
    }

    /// Ends the hold in force at `now_ns`, if any, and returns its duration.
    fn end_hold(&mut self, now_ns: u64) -> Option<u64> {
        let since = self.holds.since_ns.take()?;
        let d = now_ns.saturating_sub(since);
        self.holds.total_ns = self.holds.total_ns.saturating_add(d);
        self.holds.longest_ns = self.holds.longest_ns.max(d);
        self.holds.bits = 0;
        Some(d)
    }

    /// The hold tier for this tick's hold bits; returns HOLD_BUDGET when the new hold is one
    /// too many within the last minute.
    fn track_hold(&mut self, hold_bits: u32, now_ns: u64, tr: &mut Transition) -> u32 {
        let h = &mut self.holds;
        if hold_bits != 0 {
            h.last_cause_ns = now_ns;
            h.bits |= hold_bits;
            if h.since_ns.is_none() {
                h.since_ns = Some(now_ns);
                h.count = h.count.saturating_add(1);
                tr.hold_began = Some(hold_bits);
                while h
                    .recent
                    .front()
                    .is_some_and(|t| now_ns.saturating_sub(*t) >= HOLD_WINDOW_NS)
                {
                    h.recent.pop_front();
                }
                if h.recent.len() > self.max_holds_per_min {
                    // Capacity is max + 1: never grows in the cycle.
                    h.recent.pop_front();
                }
                h.recent.push_back(now_ns);
                if h.recent.len() > self.max_holds_per_min {
                    return reason::HOLD_BUDGET;
                }
            }
        } else if h.since_ns.is_some() && now_ns.saturating_sub(h.last_cause_ns) >= self.resume_ns {
            tr.hold_ended_ns = self.end_hold(now_ns);
        }
        0
    }

    /// Applies an operator command. `obs`/`now_ns` let `reset` check that the cause is gone.
    pub fn command(&mut self, c: &UserCommand, obs: &Observation, now_ns: u64) -> Outcome {
        Outcome::of(self.apply(c, obs, now_ns))
    }

    fn apply(&mut self, c: &UserCommand, obs: &Observation, now_ns: u64) -> AckCode {
        let known = self
            .sources
            .iter()
            .position(|s| s.is_some_and(|s| s.id == c.source));
        let free = || {
            // An empty slot, else one whose requests influence nothing (a console that quit
            // with no clutch, hold or scale request): forgetting it changes no output.
            self.sources.iter().position(|s| s.is_none()).or_else(|| {
                self.sources
                    .iter()
                    .position(|s| s.is_some_and(|s| s.neutral()))
            })
        };
        let slot = match known.or_else(free) {
            Some(i) => {
                if known.is_none() {
                    self.sources[i] = Some(Source {
                        id: c.source,
                        ..Source::default()
                    });
                }
                i
            }
            // An e-stop is never refused, even from an unknown source.
            None if c.kind == command::ESTOP => {
                self.latched |= reason::ESTOP_COMMAND;
                return AckCode::EstopLatched;
            }
            None => return AckCode::TooManySources,
        };
        let Some(src) = self.sources[slot].as_mut() else {
            return AckCode::TooManySources;
        };
        if c.seq != 0 && c.seq <= src.last_seq && c.kind != command::ESTOP {
            return AckCode::DuplicateOrOutOfOrder;
        }
        src.last_seq = src.last_seq.max(c.seq);
        match c.kind {
            command::ESTOP => {
                self.latched |= reason::ESTOP_COMMAND;
                AckCode::EstopLatched
            }
            command::RESET => {
                if self.latched == 0 {
                    return AckCode::NothingToReset;
                }
                // A drive fault is cleared by the reset itself (the egress sends the drives the
                // fault reset edge on the new generation); any other cause must be gone.
                let (bits, _) = self.faults(obs, now_ns);
                if bits & !reason::DRIVE_FAULT != 0 {
                    return AckCode::FaultPersists;
                }
                self.latched = 0;
                self.generation = self.generation.wrapping_add(1);
                self.camera = false;
                self.drive_grace_until_ns = now_ns + DRIVE_RESET_GRACE_NS;
                // A fresh minute for the hold budget.
                self.holds.recent.clear();
                AckCode::ResetDone
            }
            command::CLUTCH => {
                if !(c.value == 0.0 || c.value == 1.0) {
                    return AckCode::BadClutchValue;
                }
                src.clutch = c.value == 1.0;
                if src.clutch {
                    AckCode::ClutchOn
                } else {
                    AckCode::ClutchOff
                }
            }
            command::SCALE => {
                if !(c.value.is_finite()
                    && c.value >= self.scale_range[0]
                    && c.value <= self.scale_range[1])
                {
                    return AckCode::ScaleOutOfRange;
                }
                if c.value > self.max_stable_scale {
                    return AckCode::ScaleUnstable;
                }
                src.scale = c.value;
                AckCode::ScaleRequested
            }
            command::MODE => {
                if c.value == f64::from(mode::HOLD) {
                    src.hold = true;
                    AckCode::ModeHold
                } else if c.value == f64::from(mode::TELEOP) {
                    src.hold = false;
                    self.camera = false;
                    AckCode::ModeTeleop
                } else if c.value == f64::from(mode::CAMERA) {
                    src.hold = false;
                    self.camera = true;
                    AckCode::ModeCamera
                } else {
                    AckCode::UnknownMode
                }
            }
            command::GRIP_AMPLITUDE => {
                if !(c.value.is_finite()
                    && c.value >= self.grip_range[0]
                    && c.value <= self.grip_range[1])
                {
                    return AckCode::GripOutOfRange;
                }
                self.grip_amplitude = Some(c.value);
                AckCode::GripSet
            }
            command::TREMOR_CUTOFF => {
                let r = self.tremor_range;
                if !(c.value == 0.0 || (c.value.is_finite() && c.value >= r[0] && c.value <= r[1]))
                {
                    return AckCode::TremorOutOfRange;
                }
                self.tremor_cutoff_hz = Some(c.value);
                AckCode::TremorSet
            }
            command::ORIENTATION => {
                let m = if c.value == f64::from(orientation::ABSOLUTE) {
                    orientation::ABSOLUTE
                } else if c.value == f64::from(orientation::RELATIVE) {
                    orientation::RELATIVE
                } else {
                    return AckCode::UnknownOrientation;
                };
                if obs.engaged {
                    return AckCode::OrientationWhileEngaged;
                }
                self.orientation = Some(m);
                AckCode::OrientationSet
            }
            _ => AckCode::UnknownKind,
        }
    }

    /// One watchdog cycle.
    pub fn step(&mut self, obs: &Observation, now_ns: u64) -> (SafetySample, Transition) {
        let mut tr = Transition::default();
        for i in 0..STAGES {
            if obs.last_output_ns[i].is_some() && !obs.dead[i] {
                self.seen[i] = true;
            }
        }
        let (mut bits, hold_bits, stage) = self.causes(obs, now_ns);
        let in_grace = now_ns < self.drive_grace_until_ns;
        let drive_wait = in_grace && bits & reason::DRIVE_FAULT != 0;
        if in_grace {
            bits &= !reason::DRIVE_FAULT;
        }
        if self.latched | bits == 0 {
            bits |= self.track_hold(hold_bits, now_ns, &mut tr);
        }
        let new = bits & !self.latched;
        if new != 0 {
            tr.latched = new;
            tr.stage = stage;
            if self.latched == 0 {
                self.latches = self.latches.saturating_add(1);
            }
            self.latch_causes |= new;
        }
        self.latched |= bits;
        if self.latched != 0 {
            // A latch ends the hold (it escalated, or something else latched meanwhile).
            if let Some(d) = self.end_hold(now_ns) {
                tr.hold_ended_ns = Some(d);
            }
        }
        let holding = self.holds.since_ns.is_some();
        let ready = self.seen.iter().all(|s| *s);
        let srcs = self.sources.iter().flatten();
        let console_clutch = srcs.clone().any(|s| s.clutch);
        let hold = srcs.clone().any(|s| s.hold);
        let scale = srcs
            .filter(|s| s.scale > 0.0)
            .map(|s| s.scale)
            .fold(0.0, |a: f64, b| if a == 0.0 { b } else { a.min(b) });
        // Patient side: the scale in force never exceeds what is stable at the link's measured
        // delays, and is always sent (the cap moves with the link: teleop must follow it both
        // ways; its mapping is incremental, so a change moves nothing by itself).
        let cap = match &self.network {
            Some(_) if obs.network.scale_cap > 0.0 => obs.network.scale_cap,
            _ => 0.0,
        };
        let scale = if self.network.is_some() {
            let wanted = if scale > 0.0 {
                scale
            } else {
                self.configured_scale
            };
            if cap > 0.0 {
                wanted.min(cap).min(self.max_stable_scale)
            } else {
                0.0
            }
        } else {
            scale
        };
        let permitted = self.latched == 0 && ready && !hold && !drive_wait && !holding;
        if permitted != self.permitted {
            tr.permitted = Some(permitted);
            self.permitted = permitted;
        }
        // Availability: the time since the last tick is attributed to the previous tick's state.
        // Available = permitted here and not halted by the egress (which halts on its own when
        // the permit or the command reaching it is stale): the motion the drives really got.
        if let Some(last) = self.last_step_ns {
            let dt = now_ns.saturating_sub(last);
            if self.was_engaged {
                self.engaged_ns = self.engaged_ns.saturating_add(dt);
                if self.last_permitted && !self.last_drives_halted {
                    self.engaged_permitted_ns = self.engaged_permitted_ns.saturating_add(dt);
                }
            }
        }
        self.last_step_ns = Some(now_ns);
        self.was_engaged = obs.engaged;
        self.last_permitted = permitted;
        self.last_drives_halted = obs.drives_halted;
        let h = &self.holds;
        self.seq += 1;
        let s = SafetySample {
            seq: self.seq,
            t_ns: now_ns,
            motion_scale: scale,
            reason: self.latched | if ready { 0 } else { reason::NOT_READY },
            motion_permitted: u8::from(permitted),
            estop_latched: u8::from(self.latched != 0),
            mode: if hold {
                mode::HOLD
            } else if self.camera || obs.camera_pedal {
                mode::CAMERA
            } else {
                mode::TELEOP
            },
            console_clutch: u8::from(console_clutch),
            generation: self.generation,
            grip_amplitude: self.grip_amplitude.unwrap_or(0.0),
            tremor_cutoff_hz: self.tremor_cutoff_hz.unwrap_or(0.0),
            orientation_mode: self.orientation.unwrap_or(orientation::RELATIVE),
            params: if self.grip_amplitude.is_some() {
                param::GRIP_AMPLITUDE
            } else {
                0
            } | if self.tremor_cutoff_hz.is_some() {
                param::TREMOR_CUTOFF
            } else {
                0
            } | if self.orientation.is_some() {
                param::ORIENTATION
            } else {
                0
            },
            hold: u8::from(holding),
            _pad: 0,
            hold_reason: h.bits,
            holds: h.count,
            hold_total_us: (h.total_ns + h.since_ns.map_or(0, |t| now_ns.saturating_sub(t))) / 1000,
            hold_longest_us: h.longest_ns / 1000,
            engaged_cycles: self.engaged_ns / self.cycle_ns,
            engaged_permitted_cycles: self.engaged_permitted_ns / self.cycle_ns,
            latches: self.latches,
            latch_causes: self.latch_causes,
            scale_cap: cap,
        };
        (s, tr)
    }
}

/// Names of the set bits of a [`reason`] mask, for logs.
pub fn reason_names(bits: u32) -> impl Iterator<Item = &'static str> {
    reason::NAMES
        .iter()
        .enumerate()
        .filter(move |(i, _)| bits & (1 << i) != 0)
        .map(|(_, n)| *n)
}

/// Where, within a watchdog period, the watchdog's ticks fall relative to the master's
/// acquisition: 3/5 of a period after it (at 1 kHz with a 250 µs period: 150, 400, 650 and
/// 900 µs into the cycle), when the chain (tens of µs after the acquisition) has finished.
pub const TICK_PHASE_NUM: u64 = 3;
/// Denominator of [`TICK_PHASE_NUM`].
pub const TICK_PHASE_DEN: u64 = 5;

/// The watchdog's next tick: the point of the grid `anchor_ns + phase + k * period_ns` nearest to
/// the nominal tick `nominal_ns` (at most half a period away), so that the watchdog, which
/// outranks the pipeline, never runs while the cycle's chain does (it would delay it by its own
/// run time). `anchor_ns` is a master acquisition time (None: not known yet, the nominal tick).
/// The tick rate is unchanged, so detection latency is too.
///
/// ```
/// use microhand_watchdog::aligned_tick;
/// // 250 µs period, an acquisition at t = 1 ms: ticks at 1.15, 1.40, ... ms.
/// assert_eq!(aligned_tick(1_390_000, Some(1_000_000), 250_000), 1_400_000);
/// assert_eq!(aligned_tick(1_390_000, None, 250_000), 1_390_000);
/// ```
pub fn aligned_tick(nominal_ns: u64, anchor_ns: Option<u64>, period_ns: u64) -> u64 {
    let Some(anchor) = anchor_ns else {
        return nominal_ns;
    };
    if period_ns == 0 {
        return nominal_ns;
    }
    let phase = period_ns * TICK_PHASE_NUM / TICK_PHASE_DEN;
    let grid0 = anchor + phase;
    // Offset of the nominal tick from the grid, in -period/2 ..= period/2.
    let off = if nominal_ns >= grid0 {
        ((nominal_ns - grid0) % period_ns) as i64
    } else {
        -(((grid0 - nominal_ns) % period_ns) as i64)
    };
    let p = period_ns as i64;
    let off = if off > p / 2 {
        off - p
    } else if off < -p / 2 {
        off + p
    } else {
        off
    };
    (nominal_ns as i64 - off).max(0) as u64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_snap_to_the_grid_after_the_acquisition() {
        let p = 250_000;
        // On either side of a grid point (1.15 ms), within half a period.
        assert_eq!(aligned_tick(1_100_000, Some(1_000_000), p), 1_150_000);
        assert_eq!(aligned_tick(1_200_000, Some(1_000_000), p), 1_150_000);
        // Before the anchor: the grid extends backwards.
        assert_eq!(aligned_tick(800_000, Some(1_000_000), p), 900_000);
        // A tick already on the grid stays; successive ticks stay one period apart.
        let mut t = aligned_tick(5_000_000, Some(1_000_000), p);
        for _ in 0..10 {
            let n = aligned_tick(t + p, Some(1_000_000), p);
            assert_eq!(n - t, p);
            t = n;
        }
        // Never moves a tick by more than half a period.
        for nominal in (250_000..3_000_000u64).step_by(7_919) {
            let a = aligned_tick(nominal, Some(1_234_567), p);
            assert!(a.abs_diff(nominal) <= p / 2, "{nominal} -> {a}");
            assert_eq!((a as i64 - (1_234_567 + 150_000)).rem_euclid(p as i64), 0);
        }
    }

    fn cfg() -> Config {
        Config::default_description().unwrap()
    }

    fn fresh(t: u64) -> Observation {
        Observation {
            last_output_ns: [Some(t); STAGES],
            ..Observation::default()
        }
    }

    fn cmd(kind: u32, value: f64, source: u32, seq: u64) -> UserCommand {
        UserCommand {
            seq,
            t_ns: 0,
            value,
            kind,
            source,
        }
    }

    #[test]
    fn not_permitted_until_every_stage_was_seen() {
        let mut w = Watchdog::new(&cfg());
        let mut obs = fresh(0);
        obs.last_output_ns[3] = None;
        let (s, _) = w.step(&obs, 100);
        assert_eq!(s.motion_permitted, 0);
        assert_ne!(s.reason & reason::NOT_READY, 0);
        assert_eq!(s.estop_latched, 0, "startup is not a fault");
        let (s, tr) = w.step(&fresh(200), 300);
        assert_eq!(s.motion_permitted, 1);
        assert_eq!(tr.permitted, Some(true));
    }

    #[test]
    fn a_silent_stage_holds_then_latches_after_latch_after_ms_and_reset_needs_the_cause_gone() {
        let c = cfg();
        let timeout = u64::from(c.watchdog.stage_timeout_us) * 1000;
        let latch = u64::from(c.watchdog.latch_after_ms) * 1_000_000;
        let mut w = Watchdog::new(&c);
        w.step(&fresh(0), 10);
        // Slave IK hung: late (a hold) first ...
        let mut obs = fresh(timeout + 1000);
        obs.last_output_ns[2] = Some(0);
        let (s, tr) = w.step(&obs, timeout + 1000);
        assert_eq!((s.motion_permitted, s.estop_latched, s.hold), (0, 0, 1));
        assert_eq!(s.hold_reason, reason::STAGE_LATE);
        assert_eq!(tr.hold_began, Some(reason::STAGE_LATE));
        // ... silent longer than latch_after_ms: latched, and the hold ends with it.
        let mut obs = fresh(latch + 1000);
        obs.last_output_ns[2] = Some(0);
        let (s, tr) = w.step(&obs, latch + 1000);
        assert_eq!((s.motion_permitted, s.estop_latched, s.hold), (0, 1, 0));
        assert_eq!(tr.stage, Some(2));
        assert_eq!(tr.latched, reason::STAGE_DEADLINE);
        assert_eq!(tr.hold_ended_ns, Some(latch + 1000 - (timeout + 1000)));
        assert_eq!((s.latches, s.latch_causes), (1, reason::STAGE_DEADLINE));
        // still stale: reset refused
        assert_eq!(
            w.command(&cmd(command::RESET, 0.0, 7, 1), &obs, latch + 2000),
            Outcome::Refused(AckCode::FaultPersists)
        );
        // the stage recovers: still latched until reset
        let t = 3 * latch;
        let (s, _) = w.step(&fresh(t), t);
        assert_eq!(s.motion_permitted, 0);
        assert!(matches!(
            w.command(&cmd(command::RESET, 0.0, 7, 2), &fresh(t), t),
            Outcome::Accepted(_)
        ));
        let (s, _) = w.step(&fresh(t), t + 1);
        assert_eq!(s.motion_permitted, 1);
        assert_eq!(s.generation, 1, "reset bumps the generation: engage again");
        assert_eq!(s.holds, 1);
    }

    #[test]
    fn a_late_stage_holds_and_resumes_after_resume_after_cycles_without_a_latch() {
        let c = cfg();
        let timeout = u64::from(c.watchdog.stage_timeout_us) * 1000;
        let resume = u64::from(c.watchdog.resume_after_cycles) * c.cycle_ns();
        let mut w = Watchdog::new(&c);
        w.step(&fresh(0), 10);
        // Teleop stalls for 10 ms (a host transient): a hold from the stage timeout on.
        let t0 = 1_000_000;
        w.step(&fresh(t0), t0);
        let mut held_at = None;
        let mut t = t0;
        while t < t0 + 10_000_000 {
            t += 250_000;
            let mut obs = fresh(t);
            obs.last_output_ns[1] = Some(t0);
            let (s, _) = w.step(&obs, t);
            assert_eq!(s.estop_latched, 0, "a transient never latches");
            if t - t0 > timeout {
                assert_eq!((s.motion_permitted, s.hold), (0, 1), "t {t}");
                held_at.get_or_insert(t);
            } else {
                assert_eq!(s.motion_permitted, 1, "t {t}");
            }
        }
        let held_at = held_at.unwrap();
        // Fresh again: still held for resume_after_cycles, then permitted by itself.
        let back = t;
        let mut resumed_at = None;
        while resumed_at.is_none() && t < back + 10 * resume {
            t += 250_000;
            let (s, tr) = w.step(&fresh(t), t);
            if s.motion_permitted == 1 {
                resumed_at = Some(t);
                assert_eq!(s.hold, 0);
                assert_eq!(tr.hold_ended_ns, Some(t - held_at));
                assert_eq!(s.holds, 1);
                assert_eq!(s.hold_longest_us, (t - held_at) / 1000);
                assert_eq!(s.hold_total_us, (t - held_at) / 1000);
                assert_eq!(s.latches, 0);
            }
        }
        let resumed_at = resumed_at.unwrap();
        assert!(
            resumed_at - back >= resume,
            "not before resume_after_cycles"
        );
        assert!(
            resumed_at - back < resume + 250_000,
            "at the first tick after it"
        );
    }

    #[test]
    fn a_late_drive_holds_a_failed_drive_latches() {
        let mut w = Watchdog::new(&cfg());
        w.step(&fresh(0), 1);
        let mut o = fresh(2);
        o.drive_late = true;
        let (s, _) = w.step(&o, 2);
        assert_eq!((s.motion_permitted, s.hold, s.estop_latched), (0, 1, 0));
        assert_eq!(s.hold_reason, reason::DRIVE_LATE);
        o.drive_late = false;
        o.drive_fault = true;
        let (s, _) = w.step(&o, 3);
        assert_eq!((s.hold, s.estop_latched), (0, 1));
        assert_eq!(s.reason, reason::DRIVE_FAULT);
    }

    #[test]
    fn more_holds_than_the_budget_within_a_minute_latch() {
        let c = cfg().with(|r| r.watchdog.max_holds_per_min = 5).unwrap();
        let resume = u64::from(c.watchdog.resume_after_cycles) * c.cycle_ns();
        let late = u64::from(c.watchdog.stage_timeout_us) * 1000 + 1;
        let mut w = Watchdog::new(&c);
        w.step(&fresh(0), 1);
        // One hold at t: stage 0 late at t, fresh right after, resumed after `resume`.
        let hold_at = |w: &mut Watchdog, t: u64| {
            let mut obs = fresh(t);
            obs.last_output_ns[0] = Some(t - late);
            let s = w.step(&obs, t).0;
            let r = w.step(&fresh(t + resume), t + resume).0;
            (s, r)
        };
        // Five holds, 10 s apart: within budget.
        for k in 1..=5u64 {
            let (s, r) = hold_at(&mut w, k * 10_000_000_000);
            assert_eq!((s.hold, s.estop_latched), (1, 0), "hold {k}");
            assert_eq!(r.motion_permitted, 1, "hold {k} resumed");
        }
        // The sixth within the same minute: the host cannot run this configuration.
        let (s, _) = hold_at(&mut w, 55_000_000_000);
        assert_eq!(s.estop_latched, 1);
        assert_eq!(s.reason, reason::HOLD_BUDGET);
        assert_eq!(s.holds, 6);
        assert_eq!(
            reason_names(s.reason).collect::<Vec<_>>(),
            vec!["hold_budget"]
        );
        // Reset starts a fresh minute.
        let t = 56_000_000_000;
        assert!(matches!(
            w.command(&cmd(command::RESET, 0.0, 1, 1), &fresh(t), t),
            Outcome::Accepted(_)
        ));
        let (s, _) = hold_at(&mut w, 57_000_000_000);
        assert_eq!((s.hold, s.estop_latched), (1, 0));
        // Holds spread over more than a minute never exhaust the budget.
        let mut w = Watchdog::new(&c);
        w.step(&fresh(0), 1);
        for k in 1..=30u64 {
            let (s, _) = hold_at(&mut w, k * 15_000_000_000);
            assert_eq!(s.estop_latched, 0, "hold {k}");
        }
    }

    #[test]
    fn availability_is_the_permitted_share_of_engaged_cycles() {
        let c = cfg();
        let cycle = c.cycle_ns();
        let late = u64::from(c.watchdog.stage_timeout_us) * 1000 + 1;
        let mut w = Watchdog::new(&c);
        let mut t = 0;
        let mut last = SafetySample::default();
        // 100 cycles not engaged, 1000 engaged with one stage late for 10 ms of them.
        for k in 0..1100u64 {
            t += cycle;
            let mut obs = fresh(t);
            obs.engaged = k >= 100;
            if (500..510).contains(&k) {
                obs.last_output_ns[3] = Some(t - late - (k - 500) * cycle);
            }
            last = w.step(&obs, t).0;
        }
        assert_eq!(
            last.engaged_cycles, 999,
            "attributed from the engaged tick on"
        );
        assert_eq!(last.holds, 1);
        let lost = last.engaged_cycles - last.engaged_permitted_cycles;
        // 10 late ticks, then fresh: permitted again at the resume_after_cycles-th fresh tick.
        assert_eq!(lost, 10 + u64::from(c.watchdog.resume_after_cycles) - 1);
        assert_eq!(last.hold_total_us, lost * cycle / 1000);
    }

    #[test]
    fn cycles_the_egress_halted_the_drives_are_not_available_though_permitted() {
        let c = cfg();
        let cycle = c.cycle_ns();
        let mut w = Watchdog::new(&c);
        let mut t = 0;
        let mut last = SafetySample::default();
        // 1000 engaged cycles, the egress reporting its drives halted in 4 of them (a stale
        // permit at the egress): permitted throughout, no hold, 4 cycles not available.
        for k in 0..1001u64 {
            t += cycle;
            let mut obs = fresh(t);
            obs.engaged = true;
            obs.drives_halted = (300..304).contains(&k);
            last = w.step(&obs, t).0;
        }
        assert_eq!(last.motion_permitted, 1);
        assert_eq!(last.holds, 0);
        assert_eq!(last.engaged_cycles, 1000);
        assert_eq!(last.engaged_cycles - last.engaged_permitted_cycles, 4);
    }

    #[test]
    fn faults_before_the_pipeline_is_complete_do_not_latch() {
        let mut w = Watchdog::new(&cfg());
        let mut obs = fresh(0);
        obs.last_output_ns[0] = None;
        obs.dead[1] = true;
        obs.drive_fault = true;
        let (s, tr) = w.step(&obs, 10_000_000_000);
        assert_eq!(s.estop_latched, 0);
        assert_eq!(tr.latched, 0);
        assert_eq!(s.motion_permitted, 0);
    }

    #[test]
    fn a_dead_process_latches() {
        let mut w = Watchdog::new(&cfg());
        w.step(&fresh(0), 10);
        let mut obs = fresh(20);
        obs.dead[4] = true;
        let (s, tr) = w.step(&obs, 30);
        assert_eq!(s.motion_permitted, 0);
        assert_ne!(s.reason & reason::PROCESS_DEAD, 0);
        assert_eq!(tr.stage, Some(4));
    }

    #[test]
    fn estop_wins_over_everything_and_stays_latched() {
        let mut w = Watchdog::new(&cfg());
        w.step(&fresh(0), 1);
        assert!(matches!(
            w.command(&cmd(command::ESTOP, 0.0, 1, 1), &fresh(2), 2),
            Outcome::Accepted(_)
        ));
        // another console asks for teleop: e-stop still wins
        w.command(&cmd(command::MODE, 0.0, 2, 1), &fresh(3), 3);
        for t in 4..10 {
            let (s, _) = w.step(&fresh(t), t);
            assert_eq!(s.motion_permitted, 0);
            assert_eq!(s.estop_latched, 1);
        }
        assert!(matches!(
            w.command(&cmd(command::RESET, 0.0, 2, 2), &fresh(10), 10),
            Outcome::Accepted(_)
        ));
        assert_eq!(w.step(&fresh(11), 11).0.motion_permitted, 1);
    }

    #[test]
    fn most_conservative_console_wins() {
        let mut w = Watchdog::new(&cfg());
        w.command(&cmd(command::CLUTCH, 1.0, 1, 1), &fresh(0), 0);
        w.command(&cmd(command::CLUTCH, 0.0, 2, 1), &fresh(0), 0);
        w.command(&cmd(command::SCALE, 0.8, 1, 2), &fresh(0), 0);
        w.command(&cmd(command::SCALE, 0.3, 2, 2), &fresh(0), 0);
        w.command(
            &cmd(command::MODE, f64::from(mode::HOLD), 3, 1),
            &fresh(0),
            0,
        );
        let (s, _) = w.step(&fresh(1), 1);
        assert_eq!(s.console_clutch, 1);
        assert_eq!(s.motion_scale, 0.3);
        assert_eq!(s.motion_permitted, 0);
        assert_eq!(s.mode, mode::HOLD);
        assert_eq!(s.estop_latched, 0, "hold is not an e-stop");
        w.command(
            &cmd(command::MODE, f64::from(mode::TELEOP), 3, 2),
            &fresh(1),
            1,
        );
        w.command(&cmd(command::CLUTCH, 0.0, 1, 3), &fresh(1), 1);
        let (s, _) = w.step(&fresh(2), 2);
        assert_eq!(s.console_clutch, 0);
        assert_eq!(s.motion_permitted, 1);
    }

    #[test]
    fn camera_mode_is_a_setting_under_any_hold_and_a_reset_ends_it() {
        let mut w = Watchdog::new(&cfg());
        let camera = f64::from(mode::CAMERA);
        let o = w.command(&cmd(command::MODE, camera, 1, 1), &fresh(0), 0);
        assert_eq!(o.code(), AckCode::ModeCamera);
        let (s, _) = w.step(&fresh(1), 1);
        assert_eq!((s.mode, s.motion_permitted), (mode::CAMERA, 1));
        // Another console's hold wins; releasing it returns to camera control.
        w.command(
            &cmd(command::MODE, f64::from(mode::HOLD), 2, 1),
            &fresh(1),
            1,
        );
        let (s, _) = w.step(&fresh(2), 2);
        assert_eq!((s.mode, s.motion_permitted), (mode::HOLD, 0));
        w.command(&cmd(command::MODE, camera, 2, 2), &fresh(2), 2);
        let (s, _) = w.step(&fresh(3), 3);
        assert_eq!((s.mode, s.motion_permitted), (mode::CAMERA, 1));
        // `mode teleop` from any console ends it.
        w.command(
            &cmd(command::MODE, f64::from(mode::TELEOP), 1, 2),
            &fresh(3),
            3,
        );
        let (s, _) = w.step(&fresh(4), 4);
        assert_eq!(s.mode, mode::TELEOP);
        // A reset after a latch returns to teleop.
        w.command(&cmd(command::MODE, camera, 1, 3), &fresh(4), 4);
        w.command(&cmd(command::ESTOP, 0.0, 1, 4), &fresh(4), 4);
        w.command(&cmd(command::RESET, 0.0, 1, 5), &fresh(5), 5);
        let (s, _) = w.step(&fresh(6), 6);
        assert_eq!(s.mode, mode::TELEOP);
        let o = w.command(&cmd(command::MODE, 7.0, 1, 6), &fresh(6), 6);
        assert_eq!(o.code(), AckCode::UnknownMode);
    }

    #[test]
    fn the_camera_pedal_is_camera_control_while_held_under_any_hold() {
        let mut w = Watchdog::new(&cfg());
        let pedal = |t| Observation {
            camera_pedal: true,
            ..fresh(t)
        };
        let (s, _) = w.step(&fresh(0), 0);
        assert_eq!((s.mode, s.motion_permitted), (mode::TELEOP, 1));
        let (s, _) = w.step(&pedal(1), 1);
        assert_eq!((s.mode, s.motion_permitted), (mode::CAMERA, 1));
        // Released: back to the setting (teleop), with no command.
        let (s, _) = w.step(&fresh(2), 2);
        assert_eq!(s.mode, mode::TELEOP);
        // `mode teleop` does not override a held pedal; a console's hold does.
        w.command(
            &cmd(command::MODE, f64::from(mode::TELEOP), 1, 1),
            &pedal(3),
            3,
        );
        let (s, _) = w.step(&pedal(3), 3);
        assert_eq!(s.mode, mode::CAMERA);
        w.command(
            &cmd(command::MODE, f64::from(mode::HOLD), 2, 1),
            &pedal(4),
            4,
        );
        let (s, _) = w.step(&pedal(4), 4);
        assert_eq!((s.mode, s.motion_permitted), (mode::HOLD, 0));
        w.command(
            &cmd(command::MODE, f64::from(mode::TELEOP), 2, 2),
            &pedal(5),
            5,
        );
        // The setting camera stays after the pedal's release.
        w.command(
            &cmd(command::MODE, f64::from(mode::CAMERA), 1, 2),
            &pedal(5),
            5,
        );
        let (s, _) = w.step(&fresh(6), 6);
        assert_eq!((s.mode, s.motion_permitted), (mode::CAMERA, 1));
        // An e-stop wins: no motion in any mode.
        w.command(&cmd(command::ESTOP, 0.0, 1, 3), &pedal(7), 7);
        let (s, _) = w.step(&pedal(7), 7);
        assert_eq!((s.estop_latched, s.motion_permitted), (1, 0));
    }

    #[test]
    fn bad_commands_are_refused() {
        let mut w = Watchdog::new(&cfg());
        let o = fresh(0);
        assert!(matches!(
            w.command(&cmd(command::SCALE, 50.0, 1, 1), &o, 0),
            Outcome::Refused(_)
        ));
        assert!(matches!(
            w.command(&cmd(command::SCALE, f64::NAN, 1, 2), &o, 0),
            Outcome::Refused(_)
        ));
        assert!(matches!(
            w.command(&cmd(command::CLUTCH, 0.5, 1, 3), &o, 0),
            Outcome::Refused(_)
        ));
        assert!(matches!(
            w.command(&cmd(99, 0.0, 1, 4), &o, 0),
            Outcome::Refused(_)
        ));
        assert!(matches!(
            w.command(&cmd(command::MODE, 7.0, 1, 5), &o, 0),
            Outcome::Refused(_)
        ));
        assert!(
            matches!(
                w.command(&cmd(command::CLUTCH, 1.0, 1, 5), &o, 0),
                Outcome::Refused(_)
            ),
            "replayed seq"
        );
        assert!(
            matches!(
                w.command(&cmd(command::RESET, 0.0, 1, 6), &o, 0),
                Outcome::Refused(_)
            ),
            "nothing latched"
        );
        for src in 10..20 {
            w.command(&cmd(command::CLUTCH, 0.0, src, 1), &o, 0);
        }
        // sources are full, yet an e-stop is never refused
        assert!(matches!(
            w.command(&cmd(command::ESTOP, 0.0, 99, 1), &o, 0),
            Outcome::Accepted(_)
        ));
        assert_eq!(w.latched() & reason::ESTOP_COMMAND, reason::ESTOP_COMMAND);
    }

    #[test]
    fn reset_clears_a_drive_fault_with_a_grace_period() {
        let mut w = Watchdog::new(&cfg());
        w.step(&fresh(0), 1);
        let mut o = fresh(2);
        o.drive_fault = true;
        assert_eq!(w.step(&o, 2).0.estop_latched, 1);
        assert!(matches!(
            w.command(&cmd(command::RESET, 0.0, 1, 1), &o, 3),
            Outcome::Accepted(_)
        ));
        // Still faulted during the grace: not latched again, not permitted.
        let (s, _) = w.step(&o, 4);
        assert_eq!((s.estop_latched, s.motion_permitted), (0, 0));
        // Cleared: permitted.
        let (s, _) = w.step(&fresh(5), 5);
        assert_eq!(s.motion_permitted, 1);
        // Still faulted after the grace: latched again.
        let mut w2 = Watchdog::new(&cfg());
        w2.step(&fresh(0), 1);
        w2.step(&o, 2);
        w2.command(&cmd(command::RESET, 0.0, 1, 1), &o, 3);
        let late = 3 + DRIVE_RESET_GRACE_NS + 1;
        let mut o2 = fresh(late);
        o2.drive_fault = true;
        assert_eq!(w2.step(&o2, late).0.estop_latched, 1);
    }

    #[test]
    fn drive_fault_latches() {
        let mut w = Watchdog::new(&cfg());
        w.step(&fresh(0), 1);
        let mut o = fresh(2);
        o.drive_fault = true;
        let (s, _) = w.step(&o, 2);
        assert_ne!(s.reason & reason::DRIVE_FAULT, 0);
        assert_eq!(
            reason_names(s.reason).collect::<Vec<_>>(),
            vec!["drive_fault"]
        );
    }

    #[test]
    fn every_outcome_is_acknowledged_with_its_code() {
        let mut w = Watchdog::new(&cfg());
        let o = fresh(0);
        let c = cmd(command::SCALE, 50.0, 4, 9);
        let out = w.command(&c, &o, 0);
        let ack = out.ack(&c, 77);
        assert_eq!(
            (ack.seq, ack.source, ack.kind, ack.t_ns, ack.accepted),
            (9, 4, command::SCALE, 77, 0)
        );
        assert_eq!(
            AckCode::from_code(ack.reason),
            Some(AckCode::ScaleOutOfRange)
        );
        assert_eq!(
            ack_text(ack.reason),
            "motion scale outside teleop.motion_scale_range"
        );
        let c = cmd(command::ESTOP, 0.0, 4, 10);
        let ack = w.command(&c, &o, 0).ack(&c, 78);
        assert_eq!(
            (ack.accepted, ack.reason),
            (1, AckCode::EstopLatched.code())
        );
        // The table: codes are distinct, the acceptances below the refusals, every text set.
        for (i, a) in AckCode::ALL.iter().enumerate() {
            assert_eq!(AckCode::from_code(a.code()), Some(*a));
            assert_eq!(a.accepted(), a.code() < AckCode::FIRST_REFUSAL);
            assert!(!a.text().is_empty());
            for b in &AckCode::ALL[i + 1..] {
                assert_ne!(a.code(), b.code());
            }
        }
        assert_eq!(ack_text(9999), "unknown reason code");
    }

    #[test]
    fn an_unstable_scale_is_refused_with_its_reason() {
        // A range that allows scales beyond the stable limit (about 1.9 with the defaults).
        let c = cfg()
            .with(|raw| raw.teleop.motion_scale_range = [0.1, 5.0])
            .unwrap();
        let mut w = Watchdog::new(&c);
        let max = w.max_stable_scale();
        assert!(max > 1.0 && max < 5.0, "{max}");
        let o = fresh(0);
        assert_eq!(
            w.command(&cmd(command::SCALE, max * 1.05, 1, 1), &o, 0),
            Outcome::Refused(AckCode::ScaleUnstable)
        );
        assert_eq!(
            w.command(&cmd(command::SCALE, max * 0.95, 1, 2), &o, 0),
            Outcome::Accepted(AckCode::ScaleRequested)
        );
        // The verdict agrees with the stability analysis at both values.
        assert!(microhand_teleop::stability::check_motion_scale(&c.stability, max * 0.95).is_ok());
        assert!(microhand_teleop::stability::check_motion_scale(&c.stability, max * 1.05).is_err());
    }

    #[test]
    fn run_time_parameters_are_carried_in_the_safety_sample() {
        let c = cfg();
        let mut w = Watchdog::new(&c);
        let (s, _) = w.step(&fresh(0), 1);
        assert_eq!(
            s.params, 0,
            "nothing set: every stage keeps its configured values"
        );
        let o = fresh(1);
        let g = c.teleop.grip_amplitude_range;
        assert_eq!(
            w.command(&cmd(command::GRIP_AMPLITUDE, g[1] + 0.1, 1, 1), &o, 1),
            Outcome::Refused(AckCode::GripOutOfRange)
        );
        assert_eq!(
            w.command(&cmd(command::GRIP_AMPLITUDE, f64::NAN, 1, 2), &o, 1),
            Outcome::Refused(AckCode::GripOutOfRange)
        );
        assert_eq!(
            w.command(&cmd(command::GRIP_AMPLITUDE, g[1], 1, 3), &o, 1),
            Outcome::Accepted(AckCode::GripSet)
        );
        let r = c.teleop.tremor_filter_cutoff_range_hz;
        assert_eq!(
            w.command(&cmd(command::TREMOR_CUTOFF, r[0] * 0.5, 1, 4), &o, 1),
            Outcome::Refused(AckCode::TremorOutOfRange)
        );
        assert_eq!(
            w.command(&cmd(command::TREMOR_CUTOFF, 0.0, 1, 5), &o, 1),
            Outcome::Accepted(AckCode::TremorSet),
            "0 = off is always accepted"
        );
        assert_eq!(
            w.command(&cmd(command::ORIENTATION, 2.0, 1, 6), &o, 1),
            Outcome::Refused(AckCode::UnknownOrientation)
        );
        let mut engaged = o;
        engaged.engaged = true;
        assert_eq!(
            w.command(
                &cmd(command::ORIENTATION, f64::from(orientation::ABSOLUTE), 1, 7),
                &engaged,
                1
            ),
            Outcome::Refused(AckCode::OrientationWhileEngaged)
        );
        let (s, _) = w.step(&o, 2);
        assert_eq!(s.params, param::GRIP_AMPLITUDE | param::TREMOR_CUTOFF);
        assert_eq!((s.grip_amplitude, s.tremor_cutoff_hz), (g[1], 0.0));
        // Another console sets the orientation while nothing is engaged: last setting wins.
        assert_eq!(
            w.command(
                &cmd(command::ORIENTATION, f64::from(orientation::ABSOLUTE), 2, 1),
                &o,
                2
            ),
            Outcome::Accepted(AckCode::OrientationSet)
        );
        w.command(&cmd(command::GRIP_AMPLITUDE, g[0], 2, 2), &o, 2);
        let (s, _) = w.step(&o, 3);
        assert_eq!(
            s.params,
            param::GRIP_AMPLITUDE | param::TREMOR_CUTOFF | param::ORIENTATION
        );
        assert_eq!(
            (s.orientation_mode, s.grip_amplitude),
            (orientation::ABSOLUTE, g[0])
        );
        assert_eq!(
            s.motion_permitted, 1,
            "parameters never withdraw the permit"
        );
    }

    #[test]
    fn consoles_that_left_no_request_free_their_slot() {
        let mut w = Watchdog::new(&cfg());
        let o = fresh(0);
        // MAX_SOURCES consoles, each holding the clutch: the table is full of live requests.
        for src in 0..MAX_SOURCES as u32 {
            w.command(&cmd(command::CLUTCH, 1.0, src, 1), &o, 0);
        }
        assert_eq!(
            w.command(&cmd(command::MODE, 0.0, 100, 1), &o, 0),
            Outcome::Refused(AckCode::TooManySources)
        );
        // One releases its clutch: its slot influences nothing and goes to the newcomer.
        w.command(&cmd(command::CLUTCH, 0.0, 3, 2), &o, 0);
        assert_eq!(
            w.command(&cmd(command::MODE, f64::from(mode::HOLD), 100, 2), &o, 0),
            Outcome::Accepted(AckCode::ModeHold)
        );
        let (s, _) = w.step(&fresh(1), 1);
        assert_eq!((s.console_clutch, s.mode), (1, mode::HOLD));
    }

    fn patient() -> Config {
        cfg()
            .with(|r| {
                r.network.role = microhand_types::config::NetworkRole::Patient;
                r.master_acquisition.source = microhand_types::config::MasterSource::Bridge;
                r.network.max_sample_age_ms = 50;
                r.network.latch_after_ms = 400;
            })
            .unwrap()
    }

    /// Fresh local stages; the console's newest master sample acquired at `acquired`.
    fn linked(t: u64, acquired: Option<u64>, cap: f64) -> Observation {
        Observation {
            network: NetworkObs {
                master_acquired_ns: acquired,
                scale_cap: cap,
            },
            ..fresh(t)
        }
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn the_patient_side_holds_on_an_old_master_sample_and_latches_on_a_long_silence() {
        let mut w = Watchdog::new(&patient());
        // No sample from the console yet, or no measured cap: held, never latched.
        let (s, _) = w.step(&linked(MS, None, 0.8), MS);
        assert_eq!((s.motion_permitted, s.hold, s.estop_latched), (0, 1, 0));
        assert_eq!(s.hold_reason, reason::LINK_LATE);
        let (s, _) = w.step(&linked(2 * MS, Some(MS), 0.0), 2 * MS);
        assert_eq!((s.motion_permitted, s.hold), (0, 1));
        // A 20 ms old sample and a cap: permitted.
        let t = 100 * MS;
        let (s, _) = w.step(&linked(t, Some(t - 20 * MS), 0.8), t);
        assert_eq!((s.motion_permitted, s.hold, s.estop_latched), (1, 0, 0));
        // The link goes quiet: the newest sample ages. At 50 ms still permitted, above: hold.
        let last = t - 20 * MS;
        let (s, _) = w.step(&linked(last + 50 * MS, Some(last), 0.8), last + 50 * MS);
        assert_eq!(s.motion_permitted, 1);
        let (s, tr) = w.step(&linked(last + 51 * MS, Some(last), 0.8), last + 51 * MS);
        assert_eq!((s.motion_permitted, s.hold, s.estop_latched), (0, 1, 0));
        assert_eq!(tr.hold_began, Some(reason::LINK_LATE));
        // Above latch_after_ms: latched, LINK_LOST, the master stage named.
        let (s, _) = w.step(&linked(last + 400 * MS, Some(last), 0.8), last + 400 * MS);
        assert_eq!(s.estop_latched, 0, "at the limit: not yet");
        let (s, tr) = w.step(&linked(last + 401 * MS, Some(last), 0.8), last + 401 * MS);
        assert_eq!(s.estop_latched, 1);
        assert_eq!(s.reason & reason::LINK_LOST, reason::LINK_LOST);
        assert_eq!(tr.stage, Some(0));
        // Samples flow again: a reset is accepted, and the generation moves on.
        let t2 = last + 500 * MS;
        let o = linked(t2, Some(t2 - 20 * MS), 0.8);
        let g = s.generation;
        assert_eq!(
            w.command(&cmd(command::RESET, 0.0, 1, 1), &o, t2).code(),
            AckCode::ResetDone
        );
        let (s, _) = w.step(&o, t2);
        assert_eq!((s.estop_latched, s.motion_permitted), (0, 1));
        assert!(s.generation > g);
    }

    #[test]
    fn a_reset_is_refused_while_the_link_is_still_silent() {
        let mut w = Watchdog::new(&patient());
        let t = 100 * MS;
        w.step(&linked(t, Some(t - 20 * MS), 0.8), t);
        let o = linked(t + 500 * MS, Some(t - 20 * MS), 0.8);
        let (s, _) = w.step(&o, t + 500 * MS);
        assert_eq!(s.estop_latched, 1);
        assert!(
            w.command(&cmd(command::RESET, 0.0, 1, 1), &o, t + 500 * MS)
                .code()
                != AckCode::ResetDone
        );
        assert_eq!(w.step(&o, t + 501 * MS).0.estop_latched, 1);
    }

    #[test]
    fn the_scale_in_force_is_capped_by_the_link_both_ways_and_the_cap_is_shown() {
        let c = patient();
        let mut w = Watchdog::new(&c);
        let t = 100 * MS;
        // No request: the configured scale, under a cap above it.
        let (s, _) = w.step(&linked(t, Some(t - MS), 0.9), t);
        assert_eq!(s.motion_scale, c.teleop.motion_scale);
        assert_eq!(s.scale_cap, 0.9);
        // A cap below it: the cap.
        let (s, _) = w.step(&linked(t + MS, Some(t), 0.3), t + MS);
        assert_eq!(s.motion_scale, 0.3);
        // A console asks for 0.8: capped at 0.3 while the link is slow, 0.8 once it is not.
        assert!(
            w.command(&cmd(command::SCALE, 0.8, 1, 1), &fresh(t), t)
                .code()
                .accepted()
        );
        let (s, _) = w.step(&linked(t + 2 * MS, Some(t + MS), 0.3), t + 2 * MS);
        assert_eq!(s.motion_scale, 0.3);
        let (s, _) = w.step(&linked(t + 3 * MS, Some(t + 2 * MS), 1.5), t + 3 * MS);
        assert_eq!(s.motion_scale, 0.8);
        // One host: no cap, the old meaning (0 = keep the configured scale).
        let mut local = Watchdog::new(&cfg());
        let (s, _) = local.step(&linked(t, None, 0.0), t);
        assert_eq!(
            (s.motion_scale, s.scale_cap, s.motion_permitted),
            (0.0, 0.0, 1)
        );
    }
}
