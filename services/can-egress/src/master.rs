//! The CANopen master: pure egress core from motor targets and the watchdog permit to CAN frames.
//!
//! Lifecycle: [`Egress::new`] (allocates, checks the bus load, may fail) then [`Egress::step`]
//! once per cycle with the frames received on every bus, the latest motor command, the permit and
//! the time. `step` does no IO, reads no clock and does not allocate: its output is a fixed-size
//! [`EgressOutput`] kept inside the [`Egress`] and returned by reference.
//!
//! ```text
//!                          hold ┌──────────┐ go
//!                       ┌──────▶│ [Halted] │───────┐
//!              start    │       └──────────┘       ▼      stop              !stop
//!  [Enabling] ──walk──▶ all OE ──────go──────▶ [Running] ──────▶ [QuickStop] ─────▶ [Reenabling]
//!       │ timeout                                 ▲    (Halted: stop too)  ▲ stop        │ walk,
//!       ▼                                         └────────────────────────┼─────────────┘ all OE
//!   [Failed] ── fault_reset() ──▶ Enabling                                 │ timeout ──▶ [Failed]
//! ```
//!
//! Two tiers, as the watchdog's:
//! * **hold** (not go, not stop): controlword 0x010F, CiA 402 **Halt** (bit 8) with every target
//!   frozen at the last one sent; the drives decelerate by their halt option code 0x605D and
//!   stay in Operation enabled. When go returns, Halt is cleared (0x0F) and the next command
//!   must pass the jump check against the frozen target: no jump, no re-enable walk.
//! * **stop**: quick stop (0x02), latched until the cause is gone, then the enable walk.
//!
//! * **Frames per bus and cycle**, in this order: NMT start (0x000, `[0x01, node]`) for every drive
//!   not yet seen Operational (only while enabling), one RPDO1 (controlword 0x6040 + target
//!   0x607A) per drive, then SYNC (0x080) last, so a synchronous RPDO is applied by the drive at
//!   this very SYNC. A drive gets no RPDO before its first TPDO: until its position actual 0x6064
//!   is known, any target could be a jump.
//! * **Enable walk** (CiA 402 FSA), one transition per cycle and judged by the reported
//!   statusword, never by timing: see [`crate::cia402::enable_step`]. Until a drive is in
//!   Operation enabled its target is its actual position, so the target sent with 0x0F is the
//!   actual one and is held afterwards: there is never a jump at enable.
//! * **go** = motion permitted by a watchdog permit at most `can.permit_max_age_cycles` old, AND a
//!   motor command received at most [`COMMAND_MAX_AGE_CYCLES`] cycles ago with no out-of-order or
//!   repeated sequence number this cycle, AND no drive faulted, AND no drive silent for
//!   [`TPDO_TIMEOUT_CYCLES`]. Without go the drives are halted (hold).
//! * **stop** = the watchdog's e-stop is latched, OR no permit / no motor command at all or none
//!   for longer than `watchdog.latch_after_ms` (the egress's own protection when the watchdog or
//!   the chain is gone), OR a drive faulted (statusword Fault, EMCY, reboot; latched until
//!   [`Egress::fault_reset`]), OR a drive silent for longer than `watchdog.latch_after_ms`. Every
//!   drive then gets quick stop (0x02) with its last target (no jump); the quick stop is latched
//!   until the cause is gone, then the drives are re-enabled through the state machine (with
//!   quick-stop option code 0x605A = 2 they are in Switch on disabled by then).
//! * **No jump at resume**: a command whose target differs from the held (last sent) target of
//!   any drive by more than [`max_step_counts`] is refused as a whole (every drive holds, the
//!   tendon pairs stay consistent), not clamped. Upstream must bring its command to the feedback
//!   position (`FeedbackSample::drives[].actual_counts`) before motion resumes.
//! * **Faults** are reported (feedback state, [`CycleReport::fault_mask`], EMCY in
//!   [`CycleReport::emcy`]) and never reset automatically: [`Egress::fault_reset`] (operator reset;
//!   call it when the watchdog's `generation` increments) sends one rising edge of controlword
//!   bit 7 (0x80) to every faulted drive on the next step.
//!
//! The drives must be configured (not checked here, no SDO yet) with: mode 0x6060 = 8 (CSP), the
//! PDO1 mappings of [`crate::canopen`] with transmission type 1, quick-stop option code 0x605A = 2,
//! halt option code 0x605D = 2 (quick-stop ramp, stay in Operation enabled), and a SYNC /
//! heartbeat-consumer timeout with fault reaction (0x6007 = 1) **above** `watchdog.latch_after_ms`,
//! so a dead master stops the drives and a host transient (a hold) never faults them.

use crate::busload;
use crate::canopen::{self, DecodeError, Emcy, Message, NmtCommand, NmtState, Rpdo1};
use crate::cia402::{self, CW_FAULT_RESET, CW_HALT, CW_HALT_BIT, CW_QUICK_STOP, State402};
use crate::frame::{CanFrame, FrameList};
use microhand_types::config::{Config, ConfigError, DriveSlot, drive_name};
use microhand_types::sample::{
    DRIVES, DRIVES_PER_ARM, DriveFeedback, ENDOSCOPE_DRIVE0, ENDOSCOPE_DRIVES, FeedbackSample,
    Header, MotorSample,
};

/// A motor command older than this many cycles (by receive time) halts the drives (hold).
pub const COMMAND_MAX_AGE_CYCLES: u64 = 2;
/// A drive without a TPDO for this many cycles is lost: halt (hold), reported in `lost_mask`;
/// silent for longer than `watchdog.latch_after_ms` it is dead: quick stop (`dead_mask`).
pub const TPDO_TIMEOUT_CYCLES: u64 = 5;
/// Most buses one egress drives (every drive on its own bus).
pub const MAX_BUSES: usize = DRIVES;
/// Margin of [`max_step_counts`] over the per-cycle motor motion allowed by the IK velocity
/// limits: 2 lets one command arrive a cycle late (it then carries two cycles of motion).
pub const JUMP_MARGIN: f64 = 2.0;

/// The watchdog's motion permit as seen by the egress.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Permit {
    /// `SafetySample::motion_permitted == 1`.
    pub motion_permitted: bool,
    /// `SafetySample::estop_latched == 1`: quick stop (not only a halt).
    pub latched: bool,
    /// Cycles since that sample was received (0 = this cycle).
    pub age_cycles: u32,
}

/// What the egress gets each cycle.
#[derive(Debug, Clone, Copy)]
pub struct EgressInput<'a> {
    /// The tendon allocation sample received **this cycle**, `None` when none arrived. Passing
    /// the same sample again is a repeated sequence number: rejected and counted.
    pub command: Option<MotorSample>,
    /// `CLOCK_MONOTONIC` receive time of `command`, ns.
    pub command_rx_ns: u64,
    /// The latest watchdog permit, `None` when no safety sample was ever received.
    pub permit: Option<Permit>,
    /// Frames received on each bus since the last step, index = `can.bus` index.
    pub rx: &'a [FrameList],
}

/// The egress phase (see the module diagram).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Start: NMT start and the enable walk, holding every drive at its actual position.
    Enabling,
    /// All drives in Operation enabled; targets follow the command while go.
    Running,
    /// A hold: Halt (0x010F) with the targets frozen, drives in Operation enabled, until go.
    Halted,
    /// Latched quick stop (0x02) until go returns.
    QuickStop,
    /// After a quick stop: the enable walk again, then Running.
    Reenabling,
    /// A drive did not reach Operation enabled in time: quick stop / disabled until
    /// [`Egress::fault_reset`]. See [`Egress::error`].
    Failed,
}

/// What happened to this cycle's command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandVerdict {
    /// No sample this cycle.
    None,
    /// A newer sequence number: accepted.
    Accepted,
    /// Sequence number not above the last accepted one: rejected, counted, halt this cycle.
    RejectedSeq {
        /// Received.
        seq: u64,
        /// Last accepted.
        last: u64,
    },
}

/// Per-cycle diagnostics for the caller's log and status.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CycleReport {
    /// Phase after this step.
    pub phase: Phase,
    /// Permit valid this cycle.
    pub permit_ok: bool,
    /// Command fresh and in order this cycle.
    pub command_ok: bool,
    /// A stop condition this cycle (see the module docs): quick stop.
    pub stop: bool,
    /// This cycle's command verdict.
    pub command: CommandVerdict,
    /// A command was refused because of a jump (first offending drive and its step, counts).
    pub jump_refused: Option<(usize, i64)>,
    /// Bit d: drive d faulted (latched) or in Fault / Fault reaction active.
    pub fault_mask: u32,
    /// Bit d: drive d silent for [`TPDO_TIMEOUT_CYCLES`] (or never heard): halt.
    pub lost_mask: u32,
    /// Bit d: drive d heard once, then silent for longer than `watchdog.latch_after_ms`:
    /// quick stop.
    pub dead_mask: u32,
    /// Bit d: drive d in Operation enabled.
    pub enabled_mask: u32,
    /// EMCY received this cycle, per drive.
    pub emcy: [Option<Emcy>; DRIVES],
    /// Frames that failed to decode this cycle (ignored).
    pub decode_errors: u32,
    /// The first of them: bus and error.
    pub first_decode_error: Option<(usize, DecodeError)>,
    /// Frames of nodes or objects that are not ours (another master? ignored).
    pub foreign_frames: u32,
    /// Fault reset (0x80) sent this cycle.
    pub fault_reset_sent: bool,
    /// Halt (controlword bit 8) sent this cycle: a hold.
    pub halt: bool,
    /// Frames that did not fit the per-bus list (cannot happen with a checked configuration).
    pub tx_overflow: u32,
}

/// Counters since start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counters {
    /// Steps.
    pub cycles: u64,
    /// Commands rejected for their sequence number.
    pub seq_rejected: u64,
    /// Received frames that failed to decode.
    pub decode_errors: u64,
    /// Commands refused as jumps.
    pub jumps_refused: u64,
    /// EMCY frames received.
    pub emcy: u64,
    /// Cycles in quick stop.
    pub quick_stop_cycles: u64,
    /// Cycles with Halt sent (holds).
    pub halt_cycles: u64,
    /// Holds begun (Running -> Halted).
    pub halts: u64,
    /// Foreign frames.
    pub foreign_frames: u64,
}

/// The egress output of one cycle.
#[derive(Debug, Clone)]
pub struct EgressOutput {
    tx: [FrameList; MAX_BUSES],
    buses: usize,
    /// Feedback for the pipeline. `header` is that of the command answered; the caller stamps
    /// `stage::EGRESS` when the frames are written.
    pub feedback: FeedbackSample,
    /// Diagnostics.
    pub report: CycleReport,
}

impl Default for EgressOutput {
    fn default() -> Self {
        Self {
            tx: [FrameList::new(); MAX_BUSES],
            buses: 0,
            feedback: FeedbackSample::default(),
            report: blank_report(Phase::Enabling),
        }
    }
}

impl EgressOutput {
    /// Frames to send on bus `bus`, in order (empty for an unknown bus).
    pub fn tx(&self, bus: usize) -> &[CanFrame] {
        self.tx_lists().get(bus).map_or(&[], FrameList::as_slice)
    }

    /// The per-bus frame lists, index = `can.bus` index.
    pub fn tx_lists(&self) -> &[FrameList] {
        &self.tx[..self.buses]
    }
}

/// Why the egress cannot start or stopped enabling.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum EgressError {
    /// The drive layout is invalid. Reaction: egress does not start.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A bus is over its load budget. Reaction: egress does not start.
    #[error(transparent)]
    BusLoad(#[from] busload::BusLoadError),
    /// More buses than [`MAX_BUSES`]. Reaction: egress does not start.
    #[error("{buses} CAN buses configured, at most {max} supported")]
    TooManyBuses {
        /// Configured.
        buses: usize,
        /// Supported.
        max: usize,
    },
    /// A drive did not reach Operation enabled within `can.enable_timeout_ms`. Reaction: every
    /// drive gets quick stop (ends disabled), no motion until [`Egress::fault_reset`].
    #[error(
        "drive {arm}.{axis} (bus {bus}, node {node}) did not reach OperationEnabled within \
         {timeout_ms} ms (last state: {state})"
    )]
    EnableTimeout {
        /// Arm name.
        arm: &'static str,
        /// Axis name.
        axis: &'static str,
        /// Bus index.
        bus: usize,
        /// Node id.
        node: u8,
        /// Last decoded state name (`unknown` without TPDO).
        state: &'static str,
        /// The timeout, ms.
        timeout_ms: u32,
    },
}

/// Largest accepted per-cycle target change of each axis (theta1, d, l, m1..m4), encoder counts.
///
/// It is the motor motion per cycle at the slave IK velocity limits, times [`JUMP_MARGIN`], plus
/// one count of quantisation. Motor rates (rad/s of the motor shaft):
/// * theta1: `w1 * theta1_gear_ratio`;
/// * d, l (eqs. 15-16, `d = -a tan th2`, `l = th3 - a / cos th2`, th2 at its largest |limit|):
///   `|d'| <= a w2 / cos² th2`, `|l'| <= v3 + a sin th2 w2 / cos² th2`, then
///   `x 2π gear / lead`;
/// * m1..m4 (eq. 27, motor k drives pair k: `theta_mk = s_(2k-1) n_k / r_mk`): the sum over
///   columns of the larger |entry| of the pair's two rows times the joint rate limit
///   (pitch w5, yaw w6, roll w4, grip), `x n_k / r_mk`.
///
/// Default description: theta1 99, d 2951, l 3784, m1 51, m2 96, m3 96, m4 68 counts per cycle.
pub fn max_step_counts(cfg: &Config) -> [i32; DRIVES_PER_ARM] {
    let ik = &cfg.slave_ik;
    let w = ik.rotary_velocity_limit_rad_s; // theta1, theta2, theta4, theta5, theta6
    let (w1, w2, w4, w5, w6) = (w[0], w[1], w[2], w[3], w[4]);
    let wg = ik.grip_velocity_limit_rad_s;
    let v3 = ik.insertion_velocity_limit_m_s;
    let dt = cfg.drivetrain;
    let a = cfg.slave.a_m;
    let th2 = cfg.limits.q_min[1].abs().max(cfg.limits.q_max[1].abs());
    let c2 = th2.cos().powi(2).max(1e-6);
    let tau = core::f64::consts::TAU;
    let d_rate = a * w2 / c2;
    let l_rate = v3 + a * th2.sin() * w2 / c2;
    let r = cfg.tendon.pulley_radius_m;
    let rm = cfg.tendon.motor_pulley_radius_m;
    let n = cfg.tendon.gear_ratio;
    let tendon = [
        r[0] * w5,
        r[4].max(r[6]) * w5 + r[2] * w6 + r[2] / 2.0 * wg,
        r[3].max(r[5]) * w5 + r[1] * w6 + r[1] / 2.0 * wg,
        r[7].max(r[8]) * w4,
    ];
    let motor_rad_s = [
        w1 * dt.theta1_gear_ratio,
        d_rate / dt.d_screw_lead_m * dt.d_gear_ratio * tau,
        l_rate / dt.l_screw_lead_m * dt.l_gear_ratio * tau,
        tendon[0] * n[0] / rm[0],
        tendon[1] * n[1] / rm[1],
        tendon[2] * n[2] / rm[2],
        tendon[3] * n[3] / rm[3],
    ];
    let counts_per_rad = f64::from(dt.encoder_counts_per_rev) / tau;
    let cycle_s = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
    let mut out = [0i32; DRIVES_PER_ARM];
    for (o, wm) in out.iter_mut().zip(motor_rad_s) {
        let counts = (wm * counts_per_rad * cycle_s * JUMP_MARGIN).ceil() + 1.0;
        // `as` saturates; a non-finite rate (impossible after validation) gives 0 = refuse all.
        *o = if counts.is_finite() { counts as i32 } else { 0 };
    }
    out
}

/// Largest accepted per-cycle target change of each endoscope drive (q1 yaw, q2 pitch,
/// q3 insertion, q4 roll), encoder counts: as [`max_step_counts`], the motor motion per cycle at
/// the holder's joint velocity limits (`endoscope.*_velocity_limit_*`) through its drivetrain
/// (gear ratios; q3 `2π x insertion_gear_ratio / insertion_screw_lead_m` motor rad per m), times
/// [`JUMP_MARGIN`], plus one count. Default description: 54, 54, 411, 34 counts per cycle.
pub fn endoscope_max_step_counts(cfg: &Config) -> [i32; ENDOSCOPE_DRIVES] {
    let e = &cfg.endoscope;
    let tau = core::f64::consts::TAU;
    let ratio = [
        e.yaw_gear_ratio,
        e.pitch_gear_ratio,
        tau * e.insertion_gear_ratio / e.insertion_screw_lead_m,
        e.roll_gear_ratio,
    ];
    let counts_per_rad = f64::from(e.encoder_counts_per_rev) / tau;
    let cycle_s = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
    let mut out = [0i32; ENDOSCOPE_DRIVES];
    for ((o, v), r) in out.iter_mut().zip(e.velocity_limits()).zip(ratio) {
        let counts = (v * r * counts_per_rad * cycle_s * JUMP_MARGIN).ceil() + 1.0;
        *o = if counts.is_finite() { counts as i32 } else { 0 };
    }
    out
}

#[derive(Debug, Clone, Copy)]
struct Drive {
    slot: DriveSlot,
    max_step: i32,
    actual: i32,
    statusword: u16,
    state: Option<State402>,
    /// A TPDO was received since start / the last boot-up: position known, RPDOs may be sent.
    known: bool,
    last_tpdo_ns: u64,
    fresh: bool,
    /// Seen in NMT Operational (a TPDO or an Operational heartbeat).
    operational: bool,
    /// Last target sent (the held position).
    target: i32,
    /// Controlword sent this cycle.
    controlword: u16,
    fault_latched: bool,
    reset_now: bool,
}

/// The CANopen master / egress core. See the module docs.
#[derive(Debug)]
pub struct Egress {
    drives: [Drive; DRIVES],
    buses: usize,
    /// (bus, node) -> drive index + 1 (0 = not ours).
    node_map: [[u8; 128]; MAX_BUSES],
    cycle_ns: u64,
    permit_max_age: u32,
    /// `watchdog.latch_after_ms` in cycles: longer silences stop, shorter ones hold.
    latch_cycles: u64,
    enable_timeout_ns: u64,
    enable_timeout_ms: u32,
    phase: Phase,
    phase_since_ns: Option<u64>,
    error: Option<EgressError>,
    last_seq: Option<u64>,
    last_cmd: Option<MotorSample>,
    last_cmd_rx_ns: u64,
    /// The last accepted command passed the jump check (targets follow it).
    following: bool,
    fault_reset_pending: bool,
    /// Release the drives after this step's frames (clean shutdown).
    release_pending: bool,
    counters: Counters,
    out: EgressOutput,
}

impl Egress {
    /// Builds the master from the configuration: drive slots, bus-load check, jump limits.
    pub fn new(cfg: &Config) -> Result<Self, EgressError> {
        let slots = cfg.drive_slots()?;
        busload::check(cfg)?;
        let buses = cfg.can.bus.len();
        if buses > MAX_BUSES {
            return Err(EgressError::TooManyBuses {
                buses,
                max: MAX_BUSES,
            });
        }
        let steps = max_step_counts(cfg);
        let endoscope_steps = endoscope_max_step_counts(cfg);
        let mut node_map = [[0u8; 128]; MAX_BUSES];
        let blank = Drive {
            slot: DriveSlot { bus: 0, node_id: 0 },
            max_step: 0,
            actual: 0,
            statusword: 0,
            state: None,
            known: false,
            last_tpdo_ns: 0,
            fresh: false,
            operational: false,
            target: 0,
            controlword: 0,
            fault_latched: false,
            reset_now: false,
        };
        let mut drives = [blank; DRIVES];
        for (i, (d, s)) in drives.iter_mut().zip(slots).enumerate() {
            d.slot = s;
            d.max_step = match i.checked_sub(ENDOSCOPE_DRIVE0) {
                Some(k) => endoscope_steps[k % ENDOSCOPE_DRIVES],
                None => steps[i % DRIVES_PER_ARM],
            };
            if let Some(m) = node_map
                .get_mut(s.bus)
                .and_then(|b| b.get_mut(usize::from(s.node_id)))
            {
                // i < DRIVES = 18.
                *m = i as u8 + 1;
            }
        }
        Ok(Self {
            drives,
            buses,
            node_map,
            cycle_ns: cfg.cycle_ns().max(1),
            permit_max_age: cfg.can.permit_max_age_cycles,
            latch_cycles: (u64::from(cfg.watchdog.latch_after_ms) * 1_000_000)
                .div_ceil(cfg.cycle_ns().max(1))
                .max(1),
            enable_timeout_ns: u64::from(cfg.can.enable_timeout_ms) * 1_000_000,
            enable_timeout_ms: cfg.can.enable_timeout_ms,
            phase: Phase::Enabling,
            phase_since_ns: None,
            error: None,
            last_seq: None,
            last_cmd: None,
            last_cmd_rx_ns: 0,
            following: false,
            fault_reset_pending: false,
            release_pending: false,
            counters: Counters::default(),
            out: EgressOutput {
                tx: [FrameList::new(); MAX_BUSES],
                buses,
                feedback: FeedbackSample::default(),
                report: blank_report(Phase::Enabling),
            },
        })
    }

    /// Current phase.
    pub const fn phase(&self) -> Phase {
        self.phase
    }

    /// The error that put the egress in [`Phase::Failed`], if any.
    pub const fn error(&self) -> Option<&EgressError> {
        self.error.as_ref()
    }

    /// Counters since start.
    pub const fn counters(&self) -> &Counters {
        &self.counters
    }

    /// The output of the last step.
    pub const fn output(&self) -> &EgressOutput {
        &self.out
    }

    /// Where each drive is (arm-major).
    pub fn slots(&self) -> [DriveSlot; DRIVES] {
        self.drives.map(|d| d.slot)
    }

    /// Per-drive jump limits in counts per cycle (arm-major).
    pub fn max_steps(&self) -> [i32; DRIVES] {
        self.drives.map(|d| d.max_step)
    }

    /// Clean shutdown: the next step ends with NMT "enter pre-operational" to every node of every
    /// bus (CiA 301), after its quick stops and SYNC, so that the drives' SYNC watchdogs (active
    /// in Operational only) do not fault them when this master stops on purpose. A master that
    /// dies without it is detected by the drives as SYNC loss (fault, latched), as it must be.
    pub fn release(&mut self) {
        self.release_pending = true;
    }

    /// Operator reset: on the next step every drive in Fault gets one rising edge of controlword
    /// bit 7 (0x80, CiA 402 transition 15), latched faults are cleared, and a [`Phase::Failed`]
    /// egress starts enabling again. Never called automatically.
    pub fn fault_reset(&mut self) {
        self.fault_reset_pending = true;
    }

    fn drive_at(&self, bus: usize, node: u8) -> Option<usize> {
        let v = *self.node_map.get(bus)?.get(usize::from(node))?;
        (v != 0).then(|| usize::from(v - 1))
    }

    /// One cycle. See the module docs for the behaviour. The output is kept inside the egress
    /// ([`Egress::output`]); [`Egress::step_into`] writes it to the caller's buffer instead.
    pub fn step(&mut self, input: &EgressInput<'_>, now_ns: u64) -> &EgressOutput {
        let mut out = core::mem::take(&mut self.out);
        self.step_into(input, now_ns, &mut out);
        self.out = out;
        &self.out
    }

    /// One cycle, its output written to `out` (every field: the frames of each bus, the
    /// feedback, the report). No IO, no clock, no allocation.
    pub fn step_into(&mut self, input: &EgressInput<'_>, now_ns: u64, out: &mut EgressOutput) {
        out.buses = self.buses;
        self.counters.cycles += 1;
        if self.phase_since_ns.is_none() {
            self.phase_since_ns = Some(now_ns);
        }
        let mut report = blank_report(self.phase);

        // 1. Operator fault reset, judged on the states known before this cycle's frames.
        if self.fault_reset_pending {
            self.fault_reset_pending = false;
            for d in &mut self.drives {
                d.fault_latched = false;
                d.reset_now = d.known && d.state == Some(State402::Fault);
                report.fault_reset_sent |= d.reset_now;
            }
            if self.phase == Phase::Failed {
                self.error = None;
                self.enter(Phase::Enabling, now_ns);
            }
        }

        // 2. Received frames.
        for d in &mut self.drives {
            d.fresh = false;
        }
        for bus in 0..self.buses {
            let Some(list) = input.rx.get(bus) else {
                continue;
            };
            for f in list {
                self.ingest(bus, f, now_ns, &mut report);
            }
        }

        // 3. Command and permit.
        let mut seq_error = false;
        let mut accepted = false;
        if let Some(cmd) = input.command {
            let seq = cmd.header.seq;
            match self.last_seq {
                Some(last) if seq <= last => {
                    seq_error = true;
                    self.counters.seq_rejected += 1;
                    report.command = CommandVerdict::RejectedSeq { seq, last };
                }
                _ => {
                    accepted = true;
                    self.last_seq = Some(seq);
                    self.last_cmd = Some(cmd);
                    self.last_cmd_rx_ns = input.command_rx_ns;
                    report.command = CommandVerdict::Accepted;
                }
            }
        }
        let command_ok = !seq_error
            && self.last_cmd.is_some()
            && now_ns.saturating_sub(self.last_cmd_rx_ns) <= COMMAND_MAX_AGE_CYCLES * self.cycle_ns;
        let permit_ok = input
            .permit
            .is_some_and(|p| p.motion_permitted && p.age_cycles <= self.permit_max_age);
        let latch_ns = self.latch_cycles * self.cycle_ns;
        let permit_stop = input
            .permit
            .is_none_or(|p| p.latched || u64::from(p.age_cycles) > self.latch_cycles);
        let command_stop =
            self.last_cmd.is_none() || now_ns.saturating_sub(self.last_cmd_rx_ns) > latch_ns;
        report.command_ok = command_ok;
        report.permit_ok = permit_ok;

        let timeout = TPDO_TIMEOUT_CYCLES * self.cycle_ns;
        for (i, d) in self.drives.iter().enumerate() {
            let bit = 1u32 << i;
            if d.fault_latched || d.state.is_some_and(State402::is_fault) {
                report.fault_mask |= bit;
            }
            if !d.known || now_ns.saturating_sub(d.last_tpdo_ns) > timeout {
                report.lost_mask |= bit;
            }
            if d.known && now_ns.saturating_sub(d.last_tpdo_ns) > latch_ns {
                report.dead_mask |= bit;
            }
            if d.known && d.state == Some(State402::OperationEnabled) {
                report.enabled_mask |= bit;
            }
        }
        const _: () = assert!(DRIVES < 32, "the drive masks are u32");
        let all_mask = (1u32 << DRIVES) - 1;
        let all_enabled = report.enabled_mask == all_mask;
        let stop = permit_stop || command_stop || report.fault_mask != 0 || report.dead_mask != 0;
        let go = !stop && permit_ok && command_ok && report.lost_mask == 0;
        report.stop = stop;

        // 4. Phase transitions and controlwords.
        let mut moving = false;
        // Running is judged below, also right after a resume from Halted (same cycle).
        let mut run = self.phase == Phase::Running;
        match self.phase {
            Phase::Enabling | Phase::Reenabling => {
                // Start-up walks whatever the permit (there may be none yet); a re-enable
                // after a quick stop walks only while no stop condition holds.
                if self.phase == Phase::Reenabling && stop {
                    self.enter(Phase::QuickStop, now_ns);
                    self.quick_stop_all();
                } else {
                    self.walk();
                    if all_enabled {
                        self.following = false;
                        if stop {
                            self.enter(Phase::QuickStop, now_ns);
                            self.quick_stop_all();
                        } else if go {
                            self.enter(Phase::Running, now_ns);
                        } else {
                            self.enter(Phase::Halted, now_ns);
                            self.halt_all();
                        }
                    } else if now_ns.saturating_sub(self.phase_since_ns.unwrap_or(now_ns))
                        > self.enable_timeout_ns
                    {
                        self.fail_enable();
                        self.quick_stop_all();
                    } else if !go {
                        self.halt_enabled();
                    }
                }
            }
            Phase::Halted => {
                if stop || !all_enabled {
                    self.enter(Phase::QuickStop, now_ns);
                    self.quick_stop_all();
                } else if go {
                    // Resume: clear Halt at the frozen target; this cycle's command follows
                    // below only if it passes the jump check against that target.
                    self.enter(Phase::Running, now_ns);
                    run = true;
                } else {
                    self.halt_all();
                }
            }
            Phase::Running => {}
            Phase::QuickStop => {
                if !stop {
                    self.enter(Phase::Reenabling, now_ns);
                    self.walk();
                    if !go {
                        self.halt_enabled();
                    }
                } else {
                    self.quick_stop_all();
                }
            }
            Phase::Failed => self.quick_stop_all(),
        }
        if run {
            if stop || !all_enabled {
                self.enter(Phase::QuickStop, now_ns);
                self.quick_stop_all();
            } else if !go {
                self.enter(Phase::Halted, now_ns);
                self.counters.halts += 1;
                self.halt_all();
            } else {
                for d in &mut self.drives {
                    d.controlword = cia402::CW_ENABLE_OPERATION;
                }
                if accepted && let Some(cmd) = self.last_cmd {
                    match self.jump(&cmd) {
                        Some(j) => {
                            report.jump_refused = Some(j);
                            self.counters.jumps_refused += 1;
                            self.following = false;
                        }
                        None => {
                            for (i, d) in self.drives.iter_mut().enumerate() {
                                d.target = target_of(&cmd, i);
                            }
                            self.following = true;
                        }
                    }
                }
                moving = self.following;
            }
        }
        for d in &mut self.drives {
            if d.reset_now {
                d.controlword = CW_FAULT_RESET;
                d.reset_now = false;
            }
        }

        // 5. Frames.
        let enabling = matches!(self.phase, Phase::Enabling | Phase::Reenabling);
        for l in &mut out.tx[..self.buses] {
            l.clear();
        }
        let mut overflow = 0u32;
        let mut quick_stop = false;
        let mut halt = false;
        for d in &self.drives {
            let Some(list) = out.tx.get_mut(d.slot.bus) else {
                continue;
            };
            if enabling && !d.operational {
                overflow += u32::from(
                    list.push(canopen::nmt(NmtCommand::Start, d.slot.node_id))
                        .is_err(),
                );
            }
        }
        for d in &self.drives {
            let Some(list) = out.tx.get_mut(d.slot.bus) else {
                continue;
            };
            if d.known {
                let pdo = Rpdo1 {
                    controlword: d.controlword,
                    target: d.target,
                };
                overflow += u32::from(list.push(pdo.encode(d.slot.node_id)).is_err());
                quick_stop |= d.controlword == CW_QUICK_STOP;
                halt |= d.controlword & CW_HALT_BIT != 0;
            }
        }
        for l in &mut out.tx[..self.buses] {
            overflow += u32::from(l.push(canopen::sync()).is_err());
            if self.release_pending {
                // After the last SYNC: every node leaves Operational, so a drive's SYNC
                // watchdog does not fault it when the master stops on purpose.
                overflow += u32::from(
                    l.push(canopen::nmt(NmtCommand::EnterPreOperational, 0))
                        .is_err(),
                );
            }
        }
        if self.release_pending {
            self.release_pending = false;
            for d in &mut self.drives {
                d.operational = false;
            }
        }
        report.tx_overflow = overflow;
        if quick_stop {
            self.counters.quick_stop_cycles += 1;
        }
        if halt {
            self.counters.halt_cycles += 1;
        }
        report.halt = halt;

        // 6. Feedback.
        let fb = &mut out.feedback;
        fb.header = self.last_cmd.map_or(Header::default(), |c| c.header);
        for (i, d) in self.drives.iter().enumerate() {
            fb.drives[i] = DriveFeedback {
                actual_counts: d.actual,
                statusword: d.statusword,
                state: if d.known {
                    State402::code(d.state)
                } else {
                    cia402::STATE_UNKNOWN
                },
                fresh: u8::from(d.fresh),
                emcy_code: report.emcy[i].map_or(0, |e| e.error_code),
                _pad: 0,
            };
            fb.sent_counts[i] = d.target;
        }
        fb.moving = u8::from(moving);
        fb.all_enabled = u8::from(all_enabled);
        fb.quick_stop = u8::from(quick_stop);
        fb.halted = u8::from(halt);
        report.phase = self.phase;
        out.report = report;
    }

    fn enter(&mut self, phase: Phase, now_ns: u64) {
        self.phase = phase;
        self.phase_since_ns = Some(now_ns);
    }

    fn ingest(&mut self, bus: usize, f: &CanFrame, now_ns: u64, report: &mut CycleReport) {
        let msg = match Message::decode(f) {
            Ok(m) => m,
            Err(e) => {
                report.decode_errors += 1;
                self.counters.decode_errors += 1;
                if report.first_decode_error.is_none() {
                    report.first_decode_error = Some((bus, e));
                }
                return;
            }
        };
        let (node, foreign) = match msg {
            Message::Tpdo1 { node, .. }
            | Message::Emcy { node, .. }
            | Message::Heartbeat { node, .. } => (node, false),
            _ => (0, true),
        };
        let idx = if foreign {
            None
        } else {
            self.drive_at(bus, node)
        };
        let Some(i) = idx else {
            report.foreign_frames += 1;
            self.counters.foreign_frames += 1;
            return;
        };
        let d = &mut self.drives[i];
        match msg {
            Message::Tpdo1 { pdo, .. } => {
                let state = State402::from_statusword(pdo.statusword);
                let was_fault = d.known && d.state.is_some_and(State402::is_fault);
                if state.is_some_and(State402::is_fault) && !was_fault {
                    d.fault_latched = true;
                }
                if !d.known {
                    // First position seen: hold it (never a jump from an unknown target).
                    d.target = pdo.actual;
                }
                d.actual = pdo.actual;
                d.statusword = pdo.statusword;
                d.state = state;
                d.known = true;
                d.fresh = true;
                d.operational = true;
                d.last_tpdo_ns = now_ns;
            }
            Message::Emcy { emcy, .. } => {
                report.emcy[i] = Some(emcy);
                self.counters.emcy += 1;
                if !emcy.is_reset() {
                    d.fault_latched = true;
                }
            }
            Message::Heartbeat { state, .. } => match state {
                NmtState::Operational => d.operational = true,
                NmtState::BootUp => {
                    // A reboot after we knew the drive lost its state: fault until reset.
                    if d.known {
                        d.fault_latched = true;
                    }
                    d.known = false;
                    d.state = None;
                    d.operational = false;
                }
                NmtState::PreOperational | NmtState::Stopped => d.operational = false,
            },
            _ => {}
        }
    }

    /// Enable walk: one controlword per drive from its reported state; target = actual until in
    /// Operation enabled, then held.
    fn walk(&mut self) {
        for d in &mut self.drives {
            match d.state {
                Some(State402::OperationEnabled) => d.controlword = cia402::CW_ENABLE_OPERATION,
                Some(s) => {
                    d.controlword = cia402::enable_step(s);
                    d.target = d.actual;
                }
                None => {
                    d.controlword = CW_QUICK_STOP;
                    d.target = d.actual;
                }
            }
        }
    }

    /// During a walk without go: the drives already in Operation enabled wait halted.
    fn halt_enabled(&mut self) {
        for d in &mut self.drives {
            if d.controlword == cia402::CW_ENABLE_OPERATION {
                d.controlword = CW_HALT;
            }
        }
    }

    /// Halt with every target frozen (the drives stay in Operation enabled).
    fn halt_all(&mut self) {
        for d in &mut self.drives {
            d.controlword = CW_HALT;
        }
        self.following = false;
    }

    fn quick_stop_all(&mut self) {
        for d in &mut self.drives {
            d.controlword = CW_QUICK_STOP;
        }
        self.following = false;
    }

    fn fail_enable(&mut self) {
        let timeout_ms = self.enable_timeout_ms;
        let bad = self
            .drives
            .iter()
            .enumerate()
            .find(|(_, d)| !(d.known && d.state == Some(State402::OperationEnabled)));
        if let Some((i, d)) = bad {
            let (arm, axis) = drive_name(i);
            self.error = Some(EgressError::EnableTimeout {
                arm,
                axis,
                bus: d.slot.bus,
                node: d.slot.node_id,
                state: match (d.known, d.state) {
                    (true, Some(s)) => s.name(),
                    _ => "unknown",
                },
                timeout_ms,
            });
        }
        self.phase = Phase::Failed;
    }

    /// The first drive whose new target is a jump from the held one, with the step.
    fn jump(&self, cmd: &MotorSample) -> Option<(usize, i64)> {
        self.drives.iter().enumerate().find_map(|(i, d)| {
            let step = i64::from(target_of(cmd, i)) - i64::from(d.target);
            (step.abs() > i64::from(d.max_step)).then_some((i, step))
        })
    }
}

fn target_of(cmd: &MotorSample, drive: usize) -> i32 {
    cmd.target_counts(drive).unwrap_or(0)
}

const fn blank_report(phase: Phase) -> CycleReport {
    CycleReport {
        phase,
        permit_ok: false,
        command_ok: false,
        stop: false,
        halt: false,
        command: CommandVerdict::None,
        jump_refused: None,
        fault_mask: 0,
        lost_mask: 0,
        dead_mask: 0,
        enabled_mask: 0,
        emcy: [None; DRIVES],
        decode_errors: 0,
        first_decode_error: None,
        foreign_frames: 0,
        fault_reset_sent: false,
        tx_overflow: 0,
    }
}

#[cfg(test)]
mod tests;
