//! Fixed-layout samples exchanged between the pipeline processes.
//!
//! Every type is `#[repr(C)]`, [`ZeroCopySend`] and carries a versioned type name, so two binaries
//! built from different commits refuse to connect instead of misreading each other's memory.
//! Sizes are asserted at compile time. Every pipeline sample starts with a [`Header`]; every sample
//! carries both instrument arms ([`ARMS`]: left, right), as MicroHand A has two masters and two
//! instrument manipulators, and the chain samples carry the endoscope holder (its joints
//! [`EndoscopeJoints`], its drive targets [`EndoscopeMotors`], its drives after the instrument
//! arms' in [`FeedbackSample`]).
//!
//! Units: metres, radians, seconds; times are `CLOCK_MONOTONIC` nanoseconds.

use iceoryx2::prelude::ZeroCopySend;
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Number of master/slave arm pairs (left = 0, right = 1).
pub const ARMS: usize = 2;
/// Drives per instrument arm: theta1, d, l (RCM mechanism) then the four tendon motors
/// m1 (pitch pair), m2 and m3 (the two jaw halves), m4 (roll) of eq. 27.
pub const DRIVES_PER_ARM: usize = 7;
/// Drives of the endoscope holder, joint order: q1 pivot yaw, q2 pivot pitch, q3 insertion,
/// q4 roll (`microhand_slave_ik::endoscope`).
pub const ENDOSCOPE_DRIVES: usize = 4;
/// Global index of the first endoscope drive: the instrument arms' drives come first
/// (arm-major), then the endoscope's, in [`FeedbackSample::drives`].
pub const ENDOSCOPE_DRIVE0: usize = ARMS * DRIVES_PER_ARM;
/// Total number of drives: the two instrument arms, then the endoscope holder.
pub const DRIVES: usize = ENDOSCOPE_DRIVE0 + ENDOSCOPE_DRIVES;
/// Number of per-stage publish timestamps in the [`Header`].
pub const STAGES: usize = 6;

/// Index of each stage's publish timestamp in [`Header::t_stage_ns`].
pub mod stage {
    /// Master acquisition publish time.
    pub const MASTER: usize = 0;
    /// Teleoperation mapping publish time.
    pub const TELEOP: usize = 1;
    /// Slave inverse kinematics publish time.
    pub const SLAVE_IK: usize = 2;
    /// Tendon allocation publish time.
    pub const TENDON: usize = 3;
    /// CAN egress: the time the last CAN frame of the cycle was written.
    pub const EGRESS: usize = 4;
    /// Drive simulator / feedback time.
    pub const FEEDBACK: usize = 5;
    /// Human-readable names, same order.
    pub const NAMES: [&str; super::STAGES] = [
        "master", "teleop", "slave_ik", "tendon", "egress", "feedback",
    ];
}

/// Common header of every pipeline sample.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::Header::v1")]
#[repr(C)]
pub struct Header {
    /// Master cycle number; strictly increasing along the chain, carried unchanged.
    pub seq: u64,
    /// Master acquisition time, `CLOCK_MONOTONIC` ns, carried unchanged through the chain.
    pub t_acquire_ns: u64,
    /// Publish time of each stage, indexed by [`stage`]; 0 = not yet published.
    pub t_stage_ns: [u64; STAGES],
}

impl Header {
    /// A header for a new master cycle.
    pub const fn new(seq: u64, t_acquire_ns: u64) -> Self {
        Self {
            seq,
            t_acquire_ns,
            t_stage_ns: [0; STAGES],
        }
    }

    /// The same cycle, stamped by `stage` at `t_ns`.
    pub const fn stamped(mut self, stage: usize, t_ns: u64) -> Self {
        if stage < STAGES {
            self.t_stage_ns[stage] = t_ns;
        }
        self
    }
}

/// A rigid pose: rotation (row-major 3x3) and position in metres.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Serialize, Deserialize, JsonSchema)]
#[type_name("microhand::Pose::v1")]
#[repr(C)]
pub struct Pose {
    /// Rotation matrix, row-major.
    pub r: [f64; 9],
    /// Position, metres.
    pub p_m: [f64; 3],
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    /// The identity pose.
    pub const IDENTITY: Self = Self {
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p_m: [0.0; 3],
    };

    /// From a nalgebra isometry-like pair.
    pub fn from_parts(r: &nalgebra::Matrix3<f64>, p: &nalgebra::Vector3<f64>) -> Self {
        let mut out = Self::IDENTITY;
        for i in 0..3 {
            for j in 0..3 {
                out.r[3 * i + j] = r[(i, j)];
            }
            out.p_m[i] = p[i];
        }
        out
    }

    /// Rotation as a nalgebra matrix.
    pub fn rotation(&self) -> nalgebra::Matrix3<f64> {
        nalgebra::Matrix3::from_row_slice(&self.r)
    }

    /// Position as a nalgebra vector.
    pub fn position(&self) -> nalgebra::Vector3<f64> {
        nalgebra::Vector3::from_column_slice(&self.p_m)
    }

    /// Row-major 4x4 homogeneous transform.
    pub fn to_homogeneous(&self) -> [[f64; 4]; 4] {
        let r = &self.r;
        let p = &self.p_m;
        [
            [r[0], r[1], r[2], p[0]],
            [r[3], r[4], r[5], p[1]],
            [r[6], r[7], r[8], p[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// True when every entry is finite.
    pub fn is_finite(&self) -> bool {
        self.r.iter().chain(self.p_m.iter()).all(|v| v.is_finite())
    }
}

/// Per-arm status flags (bit set), accumulated along the chain.
pub mod flags {
    /// The arm's data in this sample is valid (the source produced it).
    pub const VALID: u32 = 1 << 0;
    /// Master clutch pedal pressed (disconnected, l = 0 in eq. 26).
    pub const CLUTCH: u32 = 1 << 1;
    /// Teleoperation engaged for this arm (slave follows the master).
    pub const ENGAGED: u32 = 1 << 2;
    /// Waiting for the master orientation to align with the slave's (absolute mode).
    pub const ALIGNING: u32 = 1 << 3;
    /// The stage holds the last good command because of an error (see the arm's `error`).
    pub const HOLD: u32 = 1 << 4;
    /// A joint velocity limit reduced this step.
    pub const VELOCITY_LIMITED: u32 = 1 << 5;
    /// The input was rejected (NaN, out of range, stale, out of order).
    pub const INPUT_REJECTED: u32 = 1 << 6;
    /// Tendon residual above the configured bound.
    pub const TENDON_RESIDUAL: u32 = 1 << 7;
    /// Motion not permitted by the watchdog: egress is holding / quick-stopping.
    pub const NOT_PERMITTED: u32 = 1 << 8;
    /// Tremor filter active on this arm.
    pub const FILTERED: u32 = 1 << 9;
    /// Camera-control mode in force: the instrument arms hold, the hands move the endoscope.
    pub const CAMERA: u32 = 1 << 10;
    /// Master sample: the console's camera pedal is pressed (camera-control mode while held;
    /// the watchdog arbitrates it with the operator's mode commands).
    pub const CAMERA_PEDAL: u32 = 1 << 11;
}

/// One master manipulator's reading.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::MasterArm::v1")]
#[repr(C)]
pub struct MasterArm {
    /// Master joints theta1..theta6, rad.
    pub q_rad: [f64; 6],
    /// Grip (open/close, the 7th master DOF), rad, 0 = closed.
    pub grip_rad: f64,
    /// Master handle pose in the master base frame M (eqs. 1-5).
    pub pose: Pose,
    /// [`flags`] bits.
    pub flags: u32,
    /// Error code of the last rejected input (0 = none), see the service's error enum.
    pub error: u32,
}

/// Master acquisition output: both masters at one acquisition instant.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::MasterSample::v1")]
#[repr(C)]
pub struct MasterSample {
    /// Common header.
    pub header: Header,
    /// Left and right master.
    pub arms: [MasterArm; ARMS],
}

/// Which side-input samples a chain stage's step read (the newest of each topic at the step).
///
/// A stage steps on its input but reads the *newest* safety state and drive feedback, so which
/// of those it saw is not known from the log times; the stage writes their identities here, so
/// that `microhand replay` feeds exactly the samples the stage used. A sample is identified by
/// its publish stamp (unique across restarts of its producer); the sequence number is for
/// people. All zero: none was read (none received yet).
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::SideSeen::v1")]
#[repr(C)]
pub struct SideSeen {
    /// [`SafetySample::seq`] of the safety state read, 0 = none.
    pub safety_seq: u64,
    /// [`SafetySample::t_ns`] (its publish time, ns) of that safety state, 0 = none.
    pub safety_t_ns: u64,
    /// `header.seq` of the drive feedback read (the motor command it answered), 0 = none.
    pub feedback_seq: u64,
    /// `header.t_stage_ns[stage::EGRESS]` (its publish time, ns) of that feedback, 0 = none.
    pub feedback_t_ns: u64,
}

impl SideSeen {
    /// The identities of `safety` and `feedback` (None: not read).
    pub fn of(safety: Option<&SafetySample>, feedback: Option<&FeedbackSample>) -> Self {
        Self {
            safety_seq: safety.map_or(0, |s| s.seq),
            safety_t_ns: safety.map_or(0, |s| s.t_ns),
            feedback_seq: feedback.map_or(0, |f| f.header.seq),
            feedback_t_ns: feedback.map_or(0, |f| f.header.t_stage_ns[stage::EGRESS]),
        }
    }
}

/// One arm's desired slave tool pose.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::TargetArm::v1")]
#[repr(C)]
pub struct TargetArm {
    /// Desired tool pose in the slave base frame S (eq. 26).
    pub pose: Pose,
    /// Desired open/close angle, rad.
    pub grip_rad: f64,
    /// [`flags`] bits.
    pub flags: u32,
    /// Error code (0 = none).
    pub error: u32,
}

/// Teleop mapping output.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::TargetSample::v3")]
#[repr(C)]
pub struct TargetSample {
    /// Common header.
    pub header: Header,
    /// Left and right arm targets.
    pub arms: [TargetArm; ARMS],
    /// Motion scale Kp in force this cycle.
    pub motion_scale: f64,
    /// Endoscope joint targets (held outside the camera-control mode).
    pub endoscope: EndoscopeJoints,
    /// The safety and feedback samples the step read (for a replay of a recording).
    pub side: SideSeen,
}

/// The endoscope holder's joints: a target (teleop, slave IK) or a measurement.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::EndoscopeJoints::v1")]
#[repr(C)]
pub struct EndoscopeJoints {
    /// [q1 pivot yaw rad, q2 pivot pitch rad, q3 insertion m, q4 roll rad].
    pub q: [f64; ENDOSCOPE_DRIVES],
    /// [`flags`] bits.
    pub flags: u32,
    /// Error code (0 = none).
    pub error: u32,
}

/// One arm's joint command.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::JointArm::v1")]
#[repr(C)]
pub struct JointArm {
    /// Slave joints theta1..theta6 (theta3 in metres).
    pub q: [f64; 6],
    /// Actuator space (theta1 rad, d m, l m, theta4, theta5, theta6 rad), eqs. 15-16.
    pub actuators: [f64; 6],
    /// Open/close angle, rad.
    pub grip_rad: f64,
    /// [`flags`] bits.
    pub flags: u32,
    /// Error code (0 = none).
    pub error: u32,
}

/// Slave IK output.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::JointSample::v3")]
#[repr(C)]
pub struct JointSample {
    /// Common header.
    pub header: Header,
    /// Left and right arm.
    pub arms: [JointArm; ARMS],
    /// Endoscope joint command, checked against the holder's limits.
    pub endoscope: EndoscopeJoints,
    /// The safety and feedback samples the step read (for a replay of a recording).
    pub side: SideSeen,
}

/// One arm's drive targets.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::MotorArm::v1")]
#[repr(C)]
pub struct MotorArm {
    /// Target positions of the arm's drives in encoder counts, [`DRIVES_PER_ARM`] order.
    pub target_counts: [i32; DRIVES_PER_ARM],
    /// Padding (keeps the f64 fields aligned).
    #[serde(skip)]
    pub _pad: u32,
    /// Motor shaft angles, rad, same order.
    pub motor_rad: [f64; DRIVES_PER_ARM],
    /// Per-pair tendon residual, m (eq. 27 least squares).
    pub residual_m: [f64; 4],
    /// [`flags`] bits.
    pub flags: u32,
    /// Error code (0 = none).
    pub error: u32,
}

/// Tendon allocation output.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::MotorSample::v2")]
#[repr(C)]
pub struct MotorSample {
    /// Common header.
    pub header: Header,
    /// Left and right arm.
    pub arms: [MotorArm; ARMS],
    /// Endoscope holder's drive targets.
    pub endoscope: EndoscopeMotors,
}

/// The endoscope holder's drive targets.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::EndoscopeMotors::v1")]
#[repr(C)]
pub struct EndoscopeMotors {
    /// Target positions in encoder counts, joint order (q1, q2, q3, q4).
    pub target_counts: [i32; ENDOSCOPE_DRIVES],
    /// Motor shaft angles, rad, same order.
    pub motor_rad: [f64; ENDOSCOPE_DRIVES],
    /// [`flags`] bits.
    pub flags: u32,
    /// Error code (0 = none).
    pub error: u32,
}

impl MotorSample {
    /// The target of drive `drive` (global index: arm-major, then the endoscope), counts;
    /// `None` for an index past [`DRIVES`].
    pub fn target_counts(&self, drive: usize) -> Option<i32> {
        if drive < ENDOSCOPE_DRIVE0 {
            self.arms
                .get(drive / DRIVES_PER_ARM)
                .and_then(|a| a.target_counts.get(drive % DRIVES_PER_ARM))
                .copied()
        } else {
            self.endoscope
                .target_counts
                .get(drive - ENDOSCOPE_DRIVE0)
                .copied()
        }
    }

    /// Sets the target of drive `drive` (as [`Self::target_counts`]); ignored past [`DRIVES`].
    pub fn set_target_counts(&mut self, drive: usize, counts: i32) {
        let slot = if drive < ENDOSCOPE_DRIVE0 {
            self.arms
                .get_mut(drive / DRIVES_PER_ARM)
                .and_then(|a| a.target_counts.get_mut(drive % DRIVES_PER_ARM))
        } else {
            self.endoscope
                .target_counts
                .get_mut(drive - ENDOSCOPE_DRIVE0)
        };
        if let Some(s) = slot {
            *s = counts;
        }
    }
}

/// One drive's feedback, from its TPDO.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::DriveFeedback::v2")]
#[repr(C)]
pub struct DriveFeedback {
    /// Position actual value (0x6064), counts.
    pub actual_counts: i32,
    /// Statusword (0x6041).
    pub statusword: u16,
    /// Decoded CiA 402 state (see the egress crate's `State402`).
    pub state: u8,
    /// 1 when a TPDO arrived this cycle.
    pub fresh: u8,
    /// Error code of an EMCY the drive sent this cycle (0 = none or "error reset").
    pub emcy_code: u16,
    /// Padding.
    pub _pad: u16,
}

/// CAN egress output: what the drives report.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::FeedbackSample::v4")]
#[repr(C)]
pub struct FeedbackSample {
    /// Header of the motor command this cycle answered.
    pub header: Header,
    /// Per drive, arm-major ([`DRIVES_PER_ARM`] per arm), then the endoscope's
    /// [`ENDOSCOPE_DRIVES`] from [`ENDOSCOPE_DRIVE0`].
    pub drives: [DriveFeedback; DRIVES],
    /// The drive targets sent this cycle, counts, same order.
    pub sent_counts: [i32; DRIVES],
    /// 1 when the egress moved the drives this cycle (fresh permit and command).
    pub moving: u8,
    /// 1 when all drives are in Operation enabled.
    pub all_enabled: u8,
    /// 1 when a quick stop was commanded this cycle.
    pub quick_stop: u8,
    /// 1 when Halt (controlword bit 8, a hold) was commanded this cycle.
    pub halted: u8,
    /// Padding.
    #[serde(skip)]
    pub _pad: [u8; 4],
}

impl FeedbackSample {
    /// Arm `arm`'s drives' position actual values (0x6064), counts, in drive order; zeros for an
    /// arm that does not exist.
    pub fn arm_counts(&self, arm: usize) -> [i32; DRIVES_PER_ARM] {
        let mut c = [0i32; DRIVES_PER_ARM];
        if let Some(d) = self
            .drives
            .get(arm * DRIVES_PER_ARM..(arm + 1) * DRIVES_PER_ARM)
        {
            for (c, d) in c.iter_mut().zip(d) {
                *c = d.actual_counts;
            }
        }
        c
    }
}

/// Operating mode published by the watchdog.
pub mod mode {
    /// Teleoperation: the slaves follow the masters when engaged.
    pub const TELEOP: u8 = 0;
    /// Hold: no motion from the masters; drives hold position.
    pub const HOLD: u8 = 1;
    /// Camera control: both instrument arms hold, the masters' motion moves the endoscope.
    pub const CAMERA: u8 = 2;
    /// Names, by value.
    pub const NAMES: [&str; 3] = ["teleop", "hold", "camera"];

    /// The name of a mode value (`"?"` for an unknown one).
    pub fn name(mode: u8) -> &'static str {
        NAMES.get(usize::from(mode)).copied().unwrap_or("?")
    }
}

/// Why motion is not permitted (bits, [`SafetySample::reason`]).
pub mod reason {
    /// Operator e-stop command.
    pub const ESTOP_COMMAND: u32 = 1 << 0;
    /// A pipeline process died.
    pub const PROCESS_DEAD: u32 = 1 << 1;
    /// A pipeline stage was silent for longer than `watchdog.latch_after_ms` (hung or dead):
    /// latches. (Older than `watchdog.stage_timeout_us` only is [`STAGE_LATE`], a hold.)
    pub const STAGE_DEADLINE: u32 = 1 << 2;
    /// A drive reported a fault.
    pub const DRIVE_FAULT: u32 = 1 << 3;
    /// The system has not been started/engaged since start or reset.
    pub const NOT_READY: u32 = 1 << 4;
    /// Hold (not latched): a stage output older than `watchdog.stage_timeout_us`.
    pub const STAGE_LATE: u32 = 1 << 5;
    /// Hold (not latched): a drive's feedback missing for a few cycles (shorter than
    /// `watchdog.latch_after_ms`).
    pub const DRIVE_LATE: u32 = 1 << 6;
    /// Latch: more than `watchdog.max_holds_per_min` holds within the last minute (the host
    /// cannot run this configuration).
    pub const HOLD_BUDGET: u32 = 1 << 7;
    /// Hold (not latched), patient side of a two-host run: the newest master sample from the
    /// console is older than `network.max_sample_age_ms`, or the link's delay (and so the
    /// largest stable motion scale) is not measured yet.
    pub const LINK_LATE: u32 = 1 << 8;
    /// Latch, patient side of a two-host run: no master sample crossed the link for longer
    /// than `network.latch_after_ms`.
    pub const LINK_LOST: u32 = 1 << 9;
    /// The bits that only hold (never latch).
    pub const HOLD_BITS: u32 = STAGE_LATE | DRIVE_LATE | LINK_LATE;
    /// Names, bit order.
    pub const NAMES: [&str; 10] = [
        "estop_command",
        "process_dead",
        "stage_deadline",
        "drive_fault",
        "not_ready",
        "stage_late",
        "drive_late",
        "hold_budget",
        "link_late",
        "link_lost",
    ];
}

/// Orientation engage modes carried in [`SafetySample::orientation_mode`] and the value of an
/// [`command::ORIENTATION`] command (the config's `teleop.orientation_mode`).
pub mod orientation {
    /// Follow only once the master orientation is within tolerance of the slave's (eq. 26).
    pub const ABSOLUTE: u8 = 0;
    /// Capture the master-slave orientation offset at engagement.
    pub const RELATIVE: u8 = 1;
}

/// Which run-time parameters an operator set ([`SafetySample::params`] bits); a parameter whose
/// bit is clear keeps the value the teleop stage has (the configured one after start).
pub mod param {
    /// [`super::SafetySample::grip_amplitude`] is set.
    pub const GRIP_AMPLITUDE: u8 = 1 << 0;
    /// [`super::SafetySample::tremor_cutoff_hz`] is set (0 Hz = filter off).
    pub const TREMOR_CUTOFF: u8 = 1 << 1;
    /// [`super::SafetySample::orientation_mode`] is set.
    pub const ORIENTATION: u8 = 1 << 2;
}

/// The watchdog's safety state, the only source of "motion permitted", and the operator's
/// run-time parameters (the consoles' commands go through the watchdog, so they reach the
/// pipeline on the one sample every stage already reads).
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::SafetySample::v4")]
#[repr(C)]
pub struct SafetySample {
    /// Watchdog cycle number.
    pub seq: u64,
    /// Publish time, ns.
    pub t_ns: u64,
    /// Motion scale Kp commanded by the operator console (0 = keep the configured one).
    pub motion_scale: f64,
    /// Open-and-close amplitude factor set by an operator (valid when [`param::GRIP_AMPLITUDE`]
    /// is set in `params`), within `teleop.grip_amplitude_range`.
    pub grip_amplitude: f64,
    /// Tremor filter cutoff set by an operator, Hz, 0 = off (valid when
    /// [`param::TREMOR_CUTOFF`] is set), within `teleop.tremor_filter_cutoff_range_hz`.
    pub tremor_cutoff_hz: f64,
    /// [`reason`] bits of the latched e-stop (0 = not latched).
    pub reason: u32,
    /// 1 = motion permitted.
    pub motion_permitted: u8,
    /// 1 = e-stop latched (until `reset`).
    pub estop_latched: u8,
    /// [`mode`] value.
    pub mode: u8,
    /// Console clutch override: 1 = clutch held by the console (overrides the pedal).
    pub console_clutch: u8,
    /// Generation counter: incremented on every reset, so consumers know engagement is required.
    pub generation: u32,
    /// Orientation engage mode set by an operator ([`orientation`]; valid when
    /// [`param::ORIENTATION`] is set).
    pub orientation_mode: u8,
    /// [`param`] bits: which run-time parameters an operator set.
    pub params: u8,
    /// 1 = a hold is in force: motion withdrawn, **not** latched (the drives are halted,
    /// enabled); it ends by itself once every stage is fresh again.
    pub hold: u8,
    /// Padding.
    #[serde(skip)]
    pub _pad: u8,
    /// [`reason`] hold bits ([`reason::HOLD_BITS`]) of the hold in force (0 = none).
    pub hold_reason: u32,
    /// Holds since the watchdog started.
    pub holds: u32,
    /// Total time in holds since start, µs.
    pub hold_total_us: u64,
    /// Longest hold since start, µs.
    pub hold_longest_us: u64,
    /// Pipeline cycles (watchdog time / cycle period) in which teleoperation was engaged.
    pub engaged_cycles: u64,
    /// Of those, the cycles in which motion was permitted and reached the drives (not halted by
    /// the CAN egress on a stale permit or command): availability = this / engaged.
    pub engaged_permitted_cycles: u64,
    /// E-stop latches since start.
    pub latches: u32,
    /// [`reason`] bits of every latch since start (the causes, accumulated).
    pub latch_causes: u32,
    /// Patient side of a two-host run: the largest motion scale Llewellyn's criterion allows
    /// at the link's measured delays ([`NetworkStatus::max_stable_scale`]); the scale in force
    /// (`motion_scale`) is at most this. 0 = no cap (one host).
    pub scale_cap: f64,
}

/// Kinds of operator command ([`UserCommand::kind`]).
pub mod command {
    /// Emergency stop (latched).
    pub const ESTOP: u32 = 1;
    /// Reset a latched e-stop.
    pub const RESET: u32 = 2;
    /// Console clutch: value 1 = on, 0 = off.
    pub const CLUTCH: u32 = 3;
    /// Motion scale Kp: value.
    pub const SCALE: u32 = 4;
    /// Mode: value = [`super::mode`].
    pub const MODE: u32 = 5;
    /// Open-and-close amplitude factor: value (within `teleop.grip_amplitude_range`).
    pub const GRIP_AMPLITUDE: u32 = 6;
    /// Tremor filter cutoff: value in Hz, 0 = off (else within
    /// `teleop.tremor_filter_cutoff_range_hz`).
    pub const TREMOR_CUTOFF: u32 = 7;
    /// Orientation engage mode: value = [`super::orientation`]; only while no arm is engaged.
    pub const ORIENTATION: u32 = 8;
    /// Names, by kind (index = kind; 0 is no kind).
    pub const NAMES: [&str; 9] = [
        "?",
        "estop",
        "reset",
        "clutch",
        "scale",
        "mode",
        "grip",
        "tremor",
        "orientation",
    ];

    /// The name of a command kind (`"?"` for an unknown one).
    pub fn name(kind: u32) -> &'static str {
        NAMES
            .get(usize::try_from(kind).unwrap_or(0))
            .copied()
            .unwrap_or("?")
    }
}

/// A redundant operator command (HMI button, pedal, console).
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::UserCommand::v1")]
#[repr(C)]
pub struct UserCommand {
    /// Sender's sequence number.
    pub seq: u64,
    /// Send time, ns.
    pub t_ns: u64,
    /// Command value (see [`command`]).
    pub value: f64,
    /// [`command`] kind.
    pub kind: u32,
    /// Sender id (process id of the console).
    pub source: u32,
}

/// The watchdog's answer to one [`UserCommand`]: published for every command it handles, so
/// that the sender (and every other console) sees whether it was applied and why not.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::CommandAck::v1")]
#[repr(C)]
pub struct CommandAck {
    /// The command's sequence number ([`UserCommand::seq`]).
    pub seq: u64,
    /// When the watchdog handled it, `CLOCK_MONOTONIC` ns.
    pub t_ns: u64,
    /// The command's value.
    pub value: f64,
    /// The command's source ([`UserCommand::source`]).
    pub source: u32,
    /// The command's [`command`] kind.
    pub kind: u32,
    /// Reason code: what was done, or why it was refused (text table: the watchdog library's
    /// `AckCode`).
    pub reason: u32,
    /// 1 = accepted and applied, 0 = refused (nothing changed).
    pub accepted: u8,
    /// Padding.
    pub _pad: [u8; 3],
}

/// A classic CAN frame in shared memory (sim bus).
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::RawCanFrame::v1")]
#[repr(C)]
pub struct RawCanFrame {
    /// 11-bit identifier.
    pub id: u32,
    /// Data length 0..=8.
    pub len: u8,
    /// Padding.
    #[serde(skip)]
    pub _pad: [u8; 3],
    /// Payload.
    pub data: [u8; 8],
}

/// Maximum frames in one [`CanBatch`].
pub const CAN_BATCH_FRAMES: usize = 32;

/// The frames one side put on one bus in one cycle (sim backend).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, JsonSchema)]
#[type_name("microhand::CanBatch::v1")]
#[repr(C)]
pub struct CanBatch {
    /// Header of the cycle that produced the frames.
    pub header: Header,
    /// Bus index.
    pub bus: u32,
    /// Number of valid frames.
    pub count: u32,
    /// Frames, in bus order (serialised: only the `count` valid ones).
    #[schemars(with = "Vec<RawCanFrame>", length(max = 32))]
    pub frames: [RawCanFrame; CAN_BATCH_FRAMES],
}

/// The counters of a device link (the master's UDP datagrams), published with the process's
/// status every 100 ms on [`crate::ipc::link_name`]`(role)`. Every datagram that reached the
/// socket is counted once: `received + kernel_dropped` is what the sender sent (less what is
/// still queued), and `received = accepted + malformed + refused_value + refused_sequence`.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::LinkStatus::v1")]
#[repr(C)]
pub struct LinkStatus {
    /// Time of this report, ns.
    pub t_ns: u64,
    /// Datagrams read from the socket.
    pub received: u64,
    /// Accepted (valid, in session).
    pub accepted: u64,
    /// Refused as malformed (size, magic, version, CRC, arm index, reserved flags).
    pub malformed: u64,
    /// Refused for a non-finite value.
    pub refused_value: u64,
    /// Refused by the sequence session (duplicate, out of order, too far ahead).
    pub refused_sequence: u64,
    /// Dropped by the kernel because the socket's queue was full (a flood beyond the per-cycle
    /// budget), from `SO_RXQ_OVFL`.
    pub kernel_dropped: u64,
    /// New sessions started (a restarted sender recognised).
    pub new_sessions: u64,
    /// Datagrams missing inside sessions (sequence gaps).
    pub gaps: u64,
}

/// The link between the surgeon's console and the patient side, as the patient side's bridge
/// measures it (`microhand bridge`, published every `network.probe_period_ms` on
/// [`crate::ipc::NETWORK`]; the console's bridge forwards it back to the console). Delays from
/// echoed timestamps (NTP's on-wire exchange): the round trip is exact, the split into T1 and
/// T2 assumes a symmetric path (no timestamp exchange can see asymmetry; eqs. 33-37 need
/// only their sum and each is bounded by the round trip).
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::NetworkStatus::v1")]
#[repr(C)]
pub struct NetworkStatus {
    /// Time of this report, ns (patient side's `CLOCK_MONOTONIC`).
    pub t_ns: u64,
    /// Smallest round trip of the estimator's window, ns (0 = none measured yet).
    pub round_trip_ns: u64,
    /// Largest round trip of the window, ns.
    pub round_trip_max_ns: u64,
    /// Console clock minus patient clock, ns (from the least-delayed exchange).
    pub offset_ns: i64,
    /// One-way delay of the newest master sample (console acquisition to arrival here), ns.
    pub master_delay_ns: i64,
    /// Interarrival jitter of the master samples (RFC 3550), ns.
    pub jitter_ns: u64,
    /// T1 the scale cap was computed for (half the window's largest round trip, rounded up to
    /// a millisecond), s.
    pub t1_s: f64,
    /// T2 the scale cap was computed for, s.
    pub t2_s: f64,
    /// The largest motion scale Llewellyn's criterion allows at (T1, T2) (0 = not yet known:
    /// motion is held until it is).
    pub max_stable_scale: f64,
    /// Patient-side time of the newest frame from the console, ns (0 = none yet).
    pub last_rx_ns: u64,
    /// Frames received from the console.
    pub frames_received: u64,
    /// Frames refused (CRC, version, sample type, payload).
    pub frames_refused: u64,
    /// Master samples older than `network.max_sample_age_ms` on arrival (not used).
    pub samples_too_old: u64,
    /// Master samples lost or reordered on the way (sequence gaps and regressions).
    pub samples_missing: u64,
    /// Delay probes sent.
    pub probes_sent: u64,
    /// Echoes received (completed exchanges).
    pub echoes_received: u64,
}

/// Liveness/progress report of one process, for `microhand status` and the watchdog.
#[derive(
    Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Serialize, Deserialize, JsonSchema,
)]
#[type_name("microhand::ProcessStatus::v1")]
#[repr(C)]
pub struct ProcessStatus {
    /// Cycles completed.
    pub cycles: u64,
    /// Time of the last output, ns.
    pub t_last_output_ns: u64,
    /// Time of this report, ns.
    pub t_ns: u64,
    /// Errors (rejected inputs, holds) since start.
    pub errors: u64,
    /// Process id.
    pub pid: u32,
    /// Padding.
    #[serde(skip)]
    pub _pad: u32,
}

/// A sample that travels on a topic: `#[repr(C)]` plain data ([`ZeroCopySend`], `Copy`), with the
/// pipeline [`Header`] where it has one (the runtime stamps it and checks its sequence).
///
/// # Safety
///
/// An implementing type consists of integers and floats only (arrays and structs of them),
/// with every padding byte an explicit field (the size asserts below check it), so that its
/// bytes are all initialised and any byte pattern of its size is a valid value: a transport may
/// send a sample as its bytes and read one back from bytes of the right length.
pub unsafe trait Message:
    ZeroCopySend + Copy + core::fmt::Debug + Default + 'static
{
    /// The pipeline header of a chain sample.
    fn header(&self) -> Option<&Header> {
        None
    }
    /// The pipeline header, mutable (for the publish stamp).
    fn header_mut(&mut self) -> Option<&mut Header> {
        None
    }
}

macro_rules! message_with_header {
    ($($t:ty),*) => {$(
        // SAFETY: integers, floats and explicit padding only (see the size asserts).
        unsafe impl Message for $t {
            fn header(&self) -> Option<&Header> {
                Some(&self.header)
            }
            fn header_mut(&mut self) -> Option<&mut Header> {
                Some(&mut self.header)
            }
        }
    )*};
}
message_with_header!(
    MasterSample,
    TargetSample,
    JointSample,
    MotorSample,
    FeedbackSample,
    CanBatch
);
// SAFETY: integers, floats and explicit padding only (see the size asserts).
unsafe impl Message for SafetySample {}
// SAFETY: as above.
unsafe impl Message for UserCommand {}
// SAFETY: as above.
unsafe impl Message for ProcessStatus {}
// SAFETY: as above.
unsafe impl Message for CommandAck {}
// SAFETY: as above.
unsafe impl Message for LinkStatus {}
// SAFETY: as above.
unsafe impl Message for NetworkStatus {}
// SAFETY: no bytes at all. The trigger of a clock-paced stage (no input).
unsafe impl Message for () {}

/// The bytes of a sample.
pub fn bytes_of<M: Message>(m: &M) -> &[u8] {
    // SAFETY: `Message` guarantees every byte of `M` is initialised; the slice covers exactly
    // the value and lives as long as the borrow.
    unsafe { core::slice::from_raw_parts((m as *const M).cast::<u8>(), core::mem::size_of::<M>()) }
}

/// A sample from its bytes, if the length is right.
pub fn from_bytes<M: Message>(b: &[u8]) -> Option<M> {
    if b.len() != core::mem::size_of::<M>() {
        return None;
    }
    // SAFETY: the length is that of `M`, and `Message` guarantees any byte pattern of that size
    // is a valid `M`; `read_unaligned` needs no alignment.
    Some(unsafe { core::ptr::read_unaligned(b.as_ptr().cast::<M>()) })
}

/// Serialised as `{header, bus, count, frames}` with only the `count` valid frames (the unused
/// slots of the fixed array are not data).
impl Serialize for CanBatch {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeStruct;
        let n = (self.count as usize).min(CAN_BATCH_FRAMES);
        let mut st = s.serialize_struct("CanBatch", 4)?;
        st.serialize_field("header", &self.header)?;
        st.serialize_field("bus", &self.bus)?;
        st.serialize_field("count", &self.count)?;
        st.serialize_field("frames", &self.frames[..n])?;
        st.end()
    }
}

/// The inverse of the `Serialize` impl: refuses a `count` that differs from the number of
/// frames or exceeds [`CAN_BATCH_FRAMES`].
impl<'de> Deserialize<'de> for CanBatch {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Wire {
            header: Header,
            bus: u32,
            count: u32,
            frames: Vec<RawCanFrame>,
        }
        let w = Wire::deserialize(d)?;
        if w.frames.len() > CAN_BATCH_FRAMES || w.frames.len() != w.count as usize {
            return Err(serde::de::Error::custom(format!(
                "CanBatch: count {} with {} frames (at most {CAN_BATCH_FRAMES})",
                w.count,
                w.frames.len()
            )));
        }
        let mut b = CanBatch {
            header: w.header,
            bus: w.bus,
            count: w.count,
            ..CanBatch::default()
        };
        b.frames[..w.frames.len()].copy_from_slice(&w.frames);
        Ok(b)
    }
}

const _: () = assert!(core::mem::size_of::<Header>() == 64);
const _: () = assert!(core::mem::size_of::<Pose>() == 96);
const _: () = assert!(core::mem::size_of::<MasterArm>() == 160);
const _: () = assert!(core::mem::size_of::<MasterSample>() == 64 + 2 * 160);
const _: () = assert!(core::mem::size_of::<TargetArm>() == 112);
const _: () = assert!(core::mem::size_of::<EndoscopeJoints>() == 32 + 8);
const _: () = assert!(core::mem::size_of::<SideSeen>() == 32);
const _: () = assert!(core::mem::size_of::<TargetSample>() == 64 + 2 * 112 + 8 + 40 + 32);
const _: () = assert!(core::mem::size_of::<JointArm>() == 112);
const _: () = assert!(core::mem::size_of::<JointSample>() == 64 + 2 * 112 + 40 + 32);
const _: () = assert!(core::mem::size_of::<MotorArm>() == 32 + 56 + 32 + 8);
const _: () = assert!(core::mem::size_of::<EndoscopeMotors>() == 16 + 32 + 8);
const _: () = assert!(core::mem::size_of::<MotorSample>() == 64 + 2 * 128 + 56);
const _: () = assert!(core::mem::size_of::<DriveFeedback>() == 12);
const _: () = assert!(DRIVES == 18);
const _: () = assert!(core::mem::size_of::<FeedbackSample>() == 64 + 18 * 12 + 18 * 4 + 8);
const _: () = assert!(core::mem::size_of::<SafetySample>() == 112);
const _: () = assert!(core::mem::size_of::<NetworkStatus>() == 128);
const _: () = assert!(core::mem::size_of::<CommandAck>() == 40);
const _: () = assert!(core::mem::size_of::<UserCommand>() == 32);
const _: () = assert!(core::mem::size_of::<RawCanFrame>() == 16);
const _: () = assert!(core::mem::size_of::<CanBatch>() == 64 + 8 + 32 * 16);
const _: () = assert!(core::mem::size_of::<ProcessStatus>() == 40);
const _: () = assert!(core::mem::size_of::<LinkStatus>() == 72);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_stamp_keeps_acquisition_time() {
        let h = Header::new(7, 1000).stamped(stage::TELEOP, 1500);
        assert_eq!(h.seq, 7);
        assert_eq!(h.t_acquire_ns, 1000);
        assert_eq!(h.t_stage_ns[stage::TELEOP], 1500);
        assert_eq!(h.stamped(99, 1).t_stage_ns, h.t_stage_ns);
    }

    #[test]
    fn command_names_cover_every_kind() {
        assert_eq!(command::name(command::ESTOP), "estop");
        assert_eq!(command::name(command::ORIENTATION), "orientation");
        assert_eq!(command::name(0), "?");
        assert_eq!(command::name(99), "?");
        assert_eq!(command::name(u32::MAX), "?");
    }

    #[test]
    fn motor_targets_by_global_drive_index() {
        let mut m = MotorSample::default();
        for d in 0..DRIVES {
            m.set_target_counts(d, 100 + d as i32);
        }
        m.set_target_counts(DRIVES, -1);
        assert_eq!(m.arms[0].target_counts[0], 100);
        assert_eq!(m.arms[1].target_counts[DRIVES_PER_ARM - 1], 113);
        assert_eq!(m.endoscope.target_counts, [114, 115, 116, 117]);
        for d in 0..DRIVES {
            assert_eq!(m.target_counts(d), Some(100 + d as i32));
        }
        assert_eq!(m.target_counts(DRIVES), None);
    }

    #[test]
    fn pose_round_trip() {
        let r = nalgebra::Rotation3::from_euler_angles(0.1, -0.2, 0.3).into_inner();
        let p = nalgebra::Vector3::new(0.01, 0.02, -0.03);
        let pose = Pose::from_parts(&r, &p);
        assert_eq!(pose.rotation(), r);
        assert_eq!(pose.position(), p);
        assert_eq!(pose.to_homogeneous()[3], [0.0, 0.0, 0.0, 1.0]);
        assert!(pose.is_finite());
    }
}
