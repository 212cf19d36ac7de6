//! The one configuration file: the robot description and one section per service.
//!
//! Two phases, as ripgrep does with its arguments: [`Config::parse`] only deserialises (unknown
//! keys, missing keys and wrong types are refused by serde with the key and line), then
//! [`Config::validate`] checks every value and every cross-field rule and names the key that is
//! wrong. Nothing starts before both passed. There are no serde defaults: a key missing from the
//! file is an error, so a typo can never silently fall back to a default.
//!
//! Units are SI and named in the key (`l4_m`, `cycle_period_us`); angles are radians.

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The default robot description, `config/microhand-a.toml`, compiled in.
pub const DEFAULT_TOML: &str = include_str!("../../config/microhand-a.toml");

/// A configuration error: always names the file and the key.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {message}")]
    Io {
        /// File path.
        path: PathBuf,
        /// OS error text.
        message: String,
    },
    /// Unknown key, missing key, wrong type or TOML syntax (serde names the key and the line).
    #[error("config {path}: {message}")]
    Parse {
        /// File path (or `<built-in>`).
        path: PathBuf,
        /// The parser's message, with line and key.
        message: String,
    },
    /// A `KEY=VALUE` override names no key or gives a value of the wrong type.
    #[error("override `{key}`: {reason}")]
    Override {
        /// The dotted key.
        key: String,
        /// Why it is refused.
        reason: String,
    },
    /// A value that parses but is impossible or unsafe.
    #[error("config key `{key}`: {reason}")]
    Invalid {
        /// Dotted key path, e.g. `slave.l4_m`.
        key: String,
        /// Why it is refused.
        reason: String,
    },
}

fn invalid(key: impl Into<String>, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.into(),
        reason: reason.into(),
    }
}

/// Master manipulator geometry (eqs. 1-5, Figure 8).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MasterGeometry {
    /// l1, shoulder link length, m (0.05..1).
    pub l1_m: f64,
    /// l2, parallelogram link length, m (0.05..1).
    pub l2_m: f64,
    /// l3, handle offset, m (0..1).
    pub l3_m: f64,
    /// Lower joint limits theta1..theta6, rad.
    pub q_min_rad: [f64; 6],
    /// Upper joint limits theta1..theta6, rad.
    pub q_max_rad: [f64; 6],
    /// Grip (7th DOF) range of the master, rad: [closed, open].
    pub grip_range_rad: [f64; 2],
}

/// Slave instrument manipulator geometry (eqs. 6-16, Figures 9-10).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlaveGeometry {
    /// b, x offset of the remote centre of motion r_s = (b, 0, 0) from the S origin, m.
    pub b_m: f64,
    /// l4, RCM to wrist (pitch axis) at theta3 = 0, m (> 0).
    pub l4_m: f64,
    /// l5, pitch axis to the jaw (yaw) axis, m (> 0).
    pub l5_m: f64,
    /// a, offset of the RCM mechanism's prismatic actuators (eqs. 15-16), m (> 0).
    pub a_m: f64,
}

/// Joint and actuator limits of the slave.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlaveLimits {
    /// Lower limits theta1..theta6 (theta3 in m, the others in rad).
    pub q_min: [f64; 6],
    /// Upper limits theta1..theta6 (theta3 in m, the others in rad).
    pub q_max: [f64; 6],
    /// Open/close angle range, rad (paper: 0..80 deg).
    pub grip_min_rad: f64,
    /// Open/close angle upper limit, rad.
    pub grip_max_rad: f64,
    /// Minimum distance from the RCM to the wrist point along the shaft, m: poses closer are
    /// refused by the IK (the instrument must stay inserted beyond the trocar).
    pub rcm_min_distance_m: f64,
}

/// Tendon-driven wrist (eqs. 22-24, 27).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TendonGeometry {
    /// Instrument pulley radii r1..r9, m (> 0).
    pub pulley_radius_m: [f64; 9],
    /// Motor-side pulley radii r_m1..r_m4, m (> 0).
    pub motor_pulley_radius_m: [f64; 4],
    /// Gear reduction ratios n1..n4 (> 0).
    pub gear_ratio: [f64; 4],
    /// Largest per-pair least-squares residual accepted, m: above it the allocation is a fault.
    pub residual_bound_m: f64,
}

/// Transmissions of the RCM mechanism drives and the encoders.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveTrain {
    /// Encoder counts per motor revolution (after quadrature), all drives.
    pub encoder_counts_per_rev: u32,
    /// Gear ratio of the theta1 drive (motor rad per joint rad).
    pub theta1_gear_ratio: f64,
    /// Gear ratio of the d drive (motor revolutions per lead-screw revolution).
    pub d_gear_ratio: f64,
    /// Lead of the d screw, m per screw revolution.
    pub d_screw_lead_m: f64,
    /// Gear ratio of the l drive.
    pub l_gear_ratio: f64,
    /// Lead of the l screw, m per screw revolution.
    pub l_screw_lead_m: f64,
}

/// Pipeline-wide settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pipeline {
    /// Control cycle, µs (125..=10000; 1000 = 1 kHz as the paper).
    pub cycle_period_us: u32,
    /// Prefix of every iceoryx2 service and node name (letters, digits, `_`, `-`).
    pub service_prefix: String,
    /// SCHED_FIFO priority of every pipeline process (1..=98), 0 = normal scheduling. Where
    /// the OS refuses it, the process warns and runs on normal scheduling.
    pub realtime_priority: u32,
    /// Lock every pipeline process's memory (mlockall) so a page fault never stalls a cycle.
    pub lock_memory: bool,
    /// CPU wake-up latency limit the launcher requests for the whole run through the kernel's
    /// PM QoS (`/dev/cpu_dma_latency`), µs (0..=10000): idle CPUs then stay in idle states
    /// that wake within that time (0 = poll, never halt: no halt/wake-up cost on a timer or a
    /// cross-CPU wake-up, at the price of idle CPUs spinning); -1 = leave the system's setting.
    /// Where refused (no permission), the launcher warns and the run goes on.
    pub cpu_wakeup_latency_us: i32,
    /// How a downstream stage (teleop, slave IK, tendon, CAN egress) waits for its input.
    pub wait_strategy: WaitStrategy,
    /// Poll window: the stage sleeps until this long before the predicted arrival of the next
    /// sample (the next master cycle), then polls, µs (1..cycle_period_us/2).
    pub poll_window_us: u32,
    /// Poll window: the longest a stage polls past the predicted arrival before it falls back to
    /// the event wait, µs (0..=cycle_period_us/4).
    pub poll_budget_us: u32,
    /// SCHED_FIFO priority step along the chain (0 = one priority for every process). With a
    /// step, priorities fall along the chain (master `realtime_priority + 5 step` .. CAN egress
    /// `+ step`), so a stage polling for its input never delays its producer; a stage steps down
    /// to `realtime_priority` for its bookkeeping after publishing.
    pub chain_priority_step: u32,
    /// With a `chain_priority_step`: the CAN egress runs above the whole chain
    /// (`realtime_priority + 6 step`) and waits on its event (it cannot poll there), so no chain
    /// process can delay its SYNC; false: it is the last, lowest stage (`+ step`) and polls like
    /// the others (lower latency).
    pub egress_above_chain: bool,
    /// CPUs the chain processes (master, teleop, slave IK, tendon, CAN egress) are pinned to;
    /// empty = not pinned. Where the OS refuses, the process warns and runs unpinned.
    pub chain_cpus: Vec<u32>,
    /// How the chain stages use `chain_cpus`.
    pub chain_placement: ChainPlacement,
    /// CPUs the drive simulators and the watchdog are pinned to; empty = not pinned.
    pub support_cpus: Vec<u32>,
}

/// How the chain stages are placed on `pipeline.chain_cpus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ChainPlacement {
    /// Every chain stage may run on any CPU of `chain_cpus` (one CPU: each hop is a context
    /// switch on that CPU).
    Shared,
    /// Chain stage k (master = 0 .. CAN egress = 4) runs on `chain_cpus[k mod len]`: with two
    /// CPUs consecutive stages alternate, so a stage polls for its input on one CPU while its
    /// producer computes on the other, and a hop is a cache-line transfer, not a wake-up.
    Alternate,
}

/// How a downstream pipeline stage waits for its input sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WaitStrategy {
    /// Block on the topic's event (an iceoryx2 listener, a Unix datagram socket) until the
    /// producer's notification, with a timeout.
    Event,
    /// Predict the next sample's arrival from the master's cycle; do the sample-independent work
    /// half a cycle before; sleep until `poll_window_us` before the arrival, then poll the
    /// subscriber for at most `poll_budget_us` past the prediction; then fall back to the event
    /// wait. No wake-up is on the sample's path when the prediction holds.
    PollWindow,
}

/// Master source selection.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MasterSource {
    /// Built-in scripted hand motions.
    Synthetic,
    /// A recorded file.
    Replay,
    /// Datagrams from a real master device's driver.
    Udp,
    /// Patient side of a two-host run: the console's master samples, carried by `microhand
    /// bridge` (`network.role = "patient"`). Each cycle takes the newest; one older than
    /// `network.max_sample_age_ms` is not used (the arm holds).
    Bridge,
}

/// The built-in synthetic scripts (`master_acquisition.synthetic_script`; the master crate's
/// `synthetic::Script::by_name` knows each).
pub const SYNTHETIC_SCRIPTS: [&str; 4] = ["washer", "circle", "clutch", "hold"];

/// Master acquisition service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MasterAcquisition {
    /// Which source to read.
    pub source: MasterSource,
    /// Synthetic script name (`washer`, `circle`, `clutch`, `hold`).
    pub synthetic_script: String,
    /// Replay file (CSV or JSON Lines), used when `source = "replay"`.
    pub replay_file: String,
    /// UDP bind address, used when `source = "udp"`.
    pub udp_bind: String,
    /// A datagram source silent for longer than this is stale: the arm is invalid and held, µs
    /// (one cycle..=1 s).
    pub stale_timeout_us: u32,
    /// Largest step of a datagram sequence number over the last accepted one of its arm
    /// (1 = no datagram may be lost; 1..=1,000,000). A bigger jump is refused: a corrupted or
    /// hostile number can never push the session out of reach of the real sender.
    pub max_sequence_jump: u32,
    /// Consecutive in-order datagrams, the last with the clutch pressed, after which a sender
    /// whose numbers broke the session (restarted from 0, or jumped) is accepted as a new session
    /// (2..=1000). Until then its arm holds.
    pub session_restart_datagrams: u32,
}

/// Orientation engage mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OrientationMode {
    /// Follow only once the master orientation is within tolerance of the slave's (eq. 26).
    Absolute,
    /// Capture the master-slave orientation offset at engagement.
    Relative,
}

/// Teleoperation mapping (eqs. 25-26, open-and-close algorithm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Teleop {
    /// Motion scale Kp at start (eq. 26).
    pub motion_scale: f64,
    /// Smallest and largest motion scale accepted at run time.
    pub motion_scale_range: [f64; 2],
    /// Orientation engage mode.
    pub orientation_mode: OrientationMode,
    /// Absolute mode: largest master-slave orientation error that engages, rad.
    pub engage_orientation_tolerance_rad: f64,
    /// Amplitude factor of the open-and-close algorithm (slave grip = factor x master grip).
    pub grip_amplitude: f64,
    /// Smallest and largest amplitude factor accepted at run time (operator console).
    pub grip_amplitude_range: [f64; 2],
    /// Tremor low-pass cutoff on the master motion, Hz (0 = off).
    pub tremor_filter_cutoff_hz: f64,
    /// Smallest and largest tremor cutoff accepted at run time, Hz (0 = off is always accepted).
    pub tremor_filter_cutoff_range_hz: [f64; 2],
    /// R_DM per arm: rotation of the master base frame M seen from the monitor frame D, rpy, rad.
    pub monitor_from_master_rpy_rad: [[f64; 3]; 2],
}

/// Slave IK service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlaveIk {
    /// Velocity limits of theta1, theta2, theta4, theta5, theta6, rad/s.
    pub rotary_velocity_limit_rad_s: [f64; 5],
    /// Velocity limit of the insertion theta3, m/s.
    pub insertion_velocity_limit_m_s: f64,
    /// Velocity limit of the open/close angle, rad/s.
    pub grip_velocity_limit_rad_s: f64,
}

/// CAN backend selection; never a silent fallback from one to the other.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CanBackend {
    /// Linux SocketCAN (real hardware or vcan).
    Socketcan,
    /// Virtual bus over iceoryx2 to the drive simulator.
    Sim,
}

/// One CAN bus and the drives on it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanBus {
    /// Interface name (SocketCAN) or label (sim), e.g. `can0`.
    pub interface: String,
    /// Drives on this bus, in node-id order (node id = position + 1): `left.theta1`, `right.m4`.
    pub drives: Vec<String>,
}

/// CAN egress (CANopen master, CiA 402 CSP).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Can {
    /// Backend.
    pub backend: CanBackend,
    /// Bit rate of every bus, bit/s (classic CAN: 10 000..=1 000 000).
    pub bitrate_bit_s: u32,
    /// Largest worst-case bus load accepted (0..1), default 0.7.
    pub bus_load_budget: f64,
    /// Largest age of the watchdog's motion permit, in cycles, that still lets drives move.
    pub permit_max_age_cycles: u32,
    /// Time allowed for every drive to reach Operation enabled at start, ms.
    pub enable_timeout_ms: u32,
    /// The buses.
    pub bus: Vec<CanBus>,
}

/// Drive simulator (a DC servo motor with gear head per drive, CiA 402 device).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DriveSim {
    /// Rotor plus reflected load inertia, kg m^2.
    pub inertia_kg_m2: f64,
    /// Viscous friction, N m s/rad.
    pub viscous_friction_n_m_s: f64,
    /// Coulomb friction, N m.
    pub coulomb_friction_n_m: f64,
    /// Motor torque limit, N m.
    pub torque_limit_n_m: f64,
    /// Position loop proportional gain, N m/rad.
    pub kp_n_m_rad: f64,
    /// Position loop derivative gain, N m s/rad.
    pub kd_n_m_s_rad: f64,
    /// Integration substeps per cycle.
    pub substeps: u32,
    /// SYNC missing for this many cycles -> fault (latched) and EMCY 0x8130.
    pub sync_timeout_cycles: u32,
    /// Heartbeat producer period, ms.
    pub heartbeat_period_ms: u32,
}

/// Watchdog.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Watchdog {
    /// A stage whose output is older than this is dead (hung or stalled), µs.
    pub stage_timeout_us: u32,
    /// Watchdog period, µs (at most the pipeline cycle).
    pub period_us: u32,
    /// A stage silent (no output) for longer than this latches the e-stop, ms (above
    /// `stage_timeout_us`; dVRK's watchdog trips at 30 ms).
    pub latch_after_ms: u32,
    /// After a hold, motion resumes once every stage has been fresh for this many cycles
    /// (1..=1000).
    pub resume_after_cycles: u32,
    /// More holds than this within a minute latch the e-stop: the host cannot run this
    /// configuration (1..=100000).
    pub max_holds_per_min: u32,
}

/// One-DOF two-port model of the master-slave loop (eqs. 28-37), for the stability analysis
/// and the run-time check of the motion scale Kp (= `teleop.motion_scale`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stability {
    /// Mm, master mass, kg (> 0).
    pub master_mass_kg: f64,
    /// Bm, master damping, N s/m (>= 0).
    pub master_damping_n_s_m: f64,
    /// Ms, slave mass, kg (> 0).
    pub slave_mass_kg: f64,
    /// Bs, slave damping, N s/m (>= 0).
    pub slave_damping_n_s_m: f64,
    /// Kc, slave position controller stiffness, N/m (> 0).
    pub controller_stiffness_n_m: f64,
    /// Kf, force feedback scale (>= 0; 0 = no force feedback, as MicroHand A today).
    pub force_scale: f64,
    /// T1, delay master -> slave, s (>= 0).
    pub delay_master_to_slave_s: f64,
    /// T2, delay slave -> master, s (>= 0).
    pub delay_slave_to_master_s: f64,
}

/// What the launcher does when a process exits unexpectedly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RestartPolicy {
    /// Never restart: the run stops (the launcher exits non-zero).
    Never,
    /// Restart, at most `supervision.max_restarts` times per `supervision.restart_window_s`.
    OnFailure,
}

/// Restart policy per process. A restarted process never re-enables motion by itself: the
/// watchdog has latched an e-stop and the operator must reset and engage again.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Supervision {
    /// Master acquisition.
    pub master: RestartPolicy,
    /// Teleop mapping.
    pub teleop: RestartPolicy,
    /// Slave IK.
    pub slave_ik: RestartPolicy,
    /// Tendon allocation.
    pub tendon: RestartPolicy,
    /// CAN egress.
    pub can_egress: RestartPolicy,
    /// Watchdog (a restarted watchdog starts latched).
    pub watchdog: RestartPolicy,
    /// Drive simulators (a real controller's reboot is not the launcher's to restart).
    pub drive_sim: RestartPolicy,
    /// Restarts allowed per process within the window before the run stops.
    pub max_restarts: u32,
    /// The window, s (> 0).
    pub restart_window_s: f64,
}

/// Endoscope holder (paper Figure 7): four active joints about the incision as a remote centre
/// of motion. q1 pivot yaw and q2 pivot pitch about the RCM, q3 insertion along the scope axis,
/// q4 roll of the scope about its own axis (`microhand_slave_ik::endoscope` has the frames).
/// Lengths in m, angles in rad.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Endoscope {
    /// The remote centre of motion (the incision) in the holder's base frame B, m (each
    /// coordinate within +-1 m).
    pub rcm_position_m: [f64; 3],
    /// Distance from the RCM to the scope tip (the camera) along the shaft at q3 = 0, m (> 0).
    pub scope_length_m: f64,
    /// Physical length of the scope shaft, m: the deepest tip (scope_length_m + insertion max)
    /// must stay below it, or the holder would be pushed into the trocar.
    pub shaft_length_m: f64,
    /// Viewing angle: the tilt of the optical axis from the shaft, rad (0..=70 deg; 0 or 30 deg
    /// laparoscopes are common).
    pub viewing_angle_rad: f64,
    /// q1 pivot yaw range [min, max], rad (strictly inside -90..90 deg).
    pub yaw_range_rad: [f64; 2],
    /// q2 pivot pitch range [min, max], rad (strictly inside -90..90 deg).
    pub pitch_range_rad: [f64; 2],
    /// q3 insertion range [min, max], m (the tip is scope_length_m + q3 beyond the RCM).
    pub insertion_range_m: [f64; 2],
    /// q4 roll range [min, max], rad (within -180..180 deg).
    pub roll_range_rad: [f64; 2],
    /// The tip must stay at least this far beyond the RCM (inside the trocar the view is lost), m.
    pub rcm_min_distance_m: f64,
    /// Velocity limit of q1, rad/s (> 0).
    pub yaw_velocity_limit_rad_s: f64,
    /// Velocity limit of q2, rad/s (> 0).
    pub pitch_velocity_limit_rad_s: f64,
    /// Velocity limit of q3, m/s (> 0).
    pub insertion_velocity_limit_m_s: f64,
    /// Velocity limit of q4, rad/s (> 0).
    pub roll_velocity_limit_rad_s: f64,
    /// Encoder counts per motor revolution (after quadrature), all four drives (> 0).
    pub encoder_counts_per_rev: u32,
    /// Gear ratio of the q1 drive, motor rad per joint rad (> 0).
    pub yaw_gear_ratio: f64,
    /// Gear ratio of the q2 drive, motor rad per joint rad (> 0).
    pub pitch_gear_ratio: f64,
    /// Gear ratio of the q3 drive, motor revolutions per lead-screw revolution (> 0).
    pub insertion_gear_ratio: f64,
    /// Lead of the q3 screw, m per screw revolution (> 0).
    pub insertion_screw_lead_m: f64,
    /// Gear ratio of the q4 drive (at the scope), motor rad per joint rad (> 0).
    pub roll_gear_ratio: f64,
}

impl Endoscope {
    /// Largest viewing angle accepted, rad (70 deg, the most oblique laparoscopes in use).
    pub const MAX_VIEWING_ANGLE_RAD: f64 = 70.0 * core::f64::consts::PI / 180.0;

    /// Lower joint limits [q1, q2, q3, q4] (rad, rad, m, rad).
    pub fn q_min(&self) -> [f64; 4] {
        [
            self.yaw_range_rad[0],
            self.pitch_range_rad[0],
            self.insertion_range_m[0],
            self.roll_range_rad[0],
        ]
    }

    /// Upper joint limits [q1, q2, q3, q4] (rad, rad, m, rad).
    pub fn q_max(&self) -> [f64; 4] {
        [
            self.yaw_range_rad[1],
            self.pitch_range_rad[1],
            self.insertion_range_m[1],
            self.roll_range_rad[1],
        ]
    }

    /// Velocity limits [q1, q2, q3, q4] (rad/s, rad/s, m/s, rad/s).
    pub fn velocity_limits(&self) -> [f64; 4] {
        [
            self.yaw_velocity_limit_rad_s,
            self.pitch_velocity_limit_rad_s,
            self.insertion_velocity_limit_m_s,
            self.roll_velocity_limit_rad_s,
        ]
    }

    /// Checks every key (names the failing one, `endoscope.<key>`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        use core::f64::consts::{FRAC_PI_2, PI};
        for (k, v) in self.rcm_position_m.iter().enumerate() {
            finite(&format!("endoscope.rcm_position_m[{k}]"), *v)?;
            if v.abs() > 1.0 {
                return Err(invalid(
                    format!("endoscope.rcm_position_m[{k}]"),
                    format!("{v} m is more than 1 m from the holder's base (mm typed as m?)"),
                ));
            }
        }
        positive("endoscope.scope_length_m", self.scope_length_m)?;
        positive("endoscope.shaft_length_m", self.shaft_length_m)?;
        let va = self.viewing_angle_rad;
        if !(va.is_finite() && (0.0..=Self::MAX_VIEWING_ANGLE_RAD).contains(&va)) {
            return Err(invalid(
                "endoscope.viewing_angle_rad",
                format!("{va} must be 0..=1.2217 rad (0..=70 deg)"),
            ));
        }
        for (key, r) in [
            ("yaw_range_rad", self.yaw_range_rad),
            ("pitch_range_rad", self.pitch_range_rad),
        ] {
            range_pair(&format!("endoscope.{key}"), r)?;
            if r[0] <= -FRAC_PI_2 || r[1] >= FRAC_PI_2 {
                return Err(invalid(
                    format!("endoscope.{key}"),
                    "the pivots must stay strictly inside -pi/2..pi/2 (the IK's unique branch)",
                ));
            }
        }
        range_pair("endoscope.insertion_range_m", self.insertion_range_m)?;
        range_pair("endoscope.roll_range_rad", self.roll_range_rad)?;
        if self.roll_range_rad[0] < -PI || self.roll_range_rad[1] > PI {
            return Err(invalid(
                "endoscope.roll_range_rad",
                "must lie within -pi..pi",
            ));
        }
        positive("endoscope.rcm_min_distance_m", self.rcm_min_distance_m)?;
        let shallowest = self.scope_length_m + self.insertion_range_m[0];
        if shallowest < self.rcm_min_distance_m {
            return Err(invalid(
                "endoscope.insertion_range_m",
                format!(
                    "the shallowest tip scope_length_m + min = {shallowest:.4} m is closer to \
                     the RCM than endoscope.rcm_min_distance_m = {:.4} m",
                    self.rcm_min_distance_m
                ),
            ));
        }
        let deepest = self.scope_length_m + self.insertion_range_m[1];
        if deepest >= self.shaft_length_m {
            return Err(invalid(
                "endoscope.insertion_range_m",
                format!(
                    "the deepest tip scope_length_m + max = {deepest:.4} m is not shorter than \
                     the shaft (endoscope.shaft_length_m = {:.4} m)",
                    self.shaft_length_m
                ),
            ));
        }
        positive(
            "endoscope.yaw_velocity_limit_rad_s",
            self.yaw_velocity_limit_rad_s,
        )?;
        positive(
            "endoscope.pitch_velocity_limit_rad_s",
            self.pitch_velocity_limit_rad_s,
        )?;
        positive(
            "endoscope.insertion_velocity_limit_m_s",
            self.insertion_velocity_limit_m_s,
        )?;
        positive(
            "endoscope.roll_velocity_limit_rad_s",
            self.roll_velocity_limit_rad_s,
        )?;
        if self.encoder_counts_per_rev == 0 {
            return Err(invalid("endoscope.encoder_counts_per_rev", "must be > 0"));
        }
        positive("endoscope.yaw_gear_ratio", self.yaw_gear_ratio)?;
        positive("endoscope.pitch_gear_ratio", self.pitch_gear_ratio)?;
        positive("endoscope.insertion_gear_ratio", self.insertion_gear_ratio)?;
        positive(
            "endoscope.insertion_screw_lead_m",
            self.insertion_screw_lead_m,
        )?;
        positive("endoscope.roll_gear_ratio", self.roll_gear_ratio)?;
        Ok(())
    }
}

/// Where each arm's base frame is in one patient-side frame W (the registration of the set-up
/// joints): position of the base origin in W, m, and its orientation as roll-pitch-yaw about the
/// fixed x, y, z axes of W (R = Rz(yaw) Ry(pitch) Rx(roll)), rad. Arms: `[left, right]`
/// instrument base frames S_i and the endoscope holder's base frame B.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Registration {
    /// Origin of S_i in W, `[left, right]`, m (each coordinate within +-3 m).
    pub instrument_base_position_m: [[f64; 3]; 2],
    /// Orientation of S_i in W, `[left, right]`, rpy, rad (each within -pi..pi).
    pub instrument_base_rpy_rad: [[f64; 3]; 2],
    /// Origin of the endoscope base B in W, m (each coordinate within +-3 m).
    pub endoscope_base_position_m: [f64; 3],
    /// Orientation of B in W, rpy, rad (each within -pi..pi).
    pub endoscope_base_rpy_rad: [f64; 3],
}

impl Registration {
    /// Largest coordinate of a base origin accepted, m: an arm further from the patient frame
    /// is a unit slip (mm typed as m), not a set-up.
    pub const MAX_OFFSET_M: f64 = 3.0;

    /// Checks every key (names the failing one, `registration.<key>[..]`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let pos = |key: String, v: f64| -> Result<(), ConfigError> {
            finite(&key, v)?;
            if v.abs() > Self::MAX_OFFSET_M {
                return Err(invalid(
                    key,
                    format!("{v} m is more than 3 m from the patient frame (mm typed as m?)"),
                ));
            }
            Ok(())
        };
        let ang = |key: String, v: f64| -> Result<(), ConfigError> {
            finite(&key, v)?;
            if v.abs() > core::f64::consts::PI {
                return Err(invalid(
                    key,
                    format!("{v} rad is outside -pi..pi (degrees typed as radians?)"),
                ));
            }
            Ok(())
        };
        for arm in 0..2 {
            for k in 0..3 {
                pos(
                    format!("registration.instrument_base_position_m[{arm}][{k}]"),
                    self.instrument_base_position_m[arm][k],
                )?;
                ang(
                    format!("registration.instrument_base_rpy_rad[{arm}][{k}]"),
                    self.instrument_base_rpy_rad[arm][k],
                )?;
            }
        }
        for k in 0..3 {
            pos(
                format!("registration.endoscope_base_position_m[{k}]"),
                self.endoscope_base_position_m[k],
            )?;
            ang(
                format!("registration.endoscope_base_rpy_rad[{k}]"),
                self.endoscope_base_rpy_rad[k],
            )?;
        }
        Ok(())
    }
}

/// Camera-control mode (both instrument arms hold; both hands move the endoscope so that the
/// image follows them): scales and the console geometry the mapping needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraControl {
    /// Pan: camera rotation per metre of motion of the hands' midpoint on the monitor, rad/m
    /// (0 < v <= 20).
    pub pan_scale_rad_per_m: f64,
    /// Zoom: insertion per metre of change of the distance between the hands, m/m (0 < v <= 5).
    pub zoom_scale_m_per_m: f64,
    /// Roll: image rotation per radian the line between the hands turns, rad/rad (0 < v <= 2).
    pub roll_scale_rad_per_rad: f64,
    /// Closest the hands may be on the monitor plane for the line between them to define a
    /// roll, m (0.01..=0.5).
    pub min_hand_separation_m: f64,
    /// The view point the image rolls about: the scene point on the optical axis this far
    /// beyond the lens stays at the image centre while the image turns, m (0..=0.3; 0 = roll
    /// about the shaft only; no effect with a 0 deg scope).
    pub view_point_distance_m: f64,
    /// Origin of each master's base frame M_i in the monitor frame D, `[left, right]`, m (each
    /// coordinate within +-3 m): with `teleop.monitor_from_master_rpy_rad` it puts both hands
    /// in one frame.
    pub master_base_in_monitor_m: [[f64; 3]; 2],
}

impl CameraControl {
    /// Checks every key (names the failing one, `camera_control.<key>`).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bounded = |key: &str, v: f64, max: f64| -> Result<(), ConfigError> {
            positive(key, v)?;
            if v > max {
                return Err(invalid(key, format!("{v} is above {max}")));
            }
            Ok(())
        };
        bounded(
            "camera_control.pan_scale_rad_per_m",
            self.pan_scale_rad_per_m,
            20.0,
        )?;
        bounded(
            "camera_control.zoom_scale_m_per_m",
            self.zoom_scale_m_per_m,
            5.0,
        )?;
        bounded(
            "camera_control.roll_scale_rad_per_rad",
            self.roll_scale_rad_per_rad,
            2.0,
        )?;
        let sep = self.min_hand_separation_m;
        if !(sep.is_finite() && (0.01..=0.5).contains(&sep)) {
            return Err(invalid(
                "camera_control.min_hand_separation_m",
                format!("{sep} must be 0.01..=0.5 m"),
            ));
        }
        let vp = self.view_point_distance_m;
        if !(vp.is_finite() && (0.0..=0.3).contains(&vp)) {
            return Err(invalid(
                "camera_control.view_point_distance_m",
                format!("{vp} must be 0..=0.3 m"),
            ));
        }
        for arm in 0..2 {
            for k in 0..3 {
                let key = format!("camera_control.master_base_in_monitor_m[{arm}][{k}]");
                let v = self.master_base_in_monitor_m[arm][k];
                finite(&key, v)?;
                if v.abs() > Registration::MAX_OFFSET_M {
                    return Err(invalid(
                        key,
                        format!("{v} m is more than 3 m from the monitor"),
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Which side of a two-host run this host is (`microhand up --role`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum NetworkRole {
    /// One host: the whole pipeline over shared memory, no bridge.
    Local,
    /// The surgeon's console: master acquisition and the bridge (which connects to
    /// `network.peer_endpoint`); the operator's commands cross to the patient side.
    Console,
    /// The patient side: the bridge (listening on `network.listen_endpoint`), the master stage
    /// on the bridged samples (`master_acquisition.source = "bridge"`), teleop .. CAN egress,
    /// the drives and the watchdog.
    Patient,
}

/// Two hosts (telesurgery): the bridge between them and the patient side's delay-aware safety.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Network {
    /// Which side this host is.
    pub role: NetworkRole,
    /// The zenoh endpoint the patient side's bridge listens on (`udp/ADDR:PORT` or
    /// `tcp/ADDR:PORT`).
    pub listen_endpoint: String,
    /// The zenoh endpoint of the patient side that the console's bridge connects to (`up
    /// --peer`); required on the console side.
    pub peer_endpoint: String,
    /// Key prefix of this pair's topics on the zenoh network (letters, digits, `-`, `_`, `/`):
    /// two pairs on one network keep apart by it.
    pub session_key: String,
    /// A master sample older than this (console acquisition to the patient side's cycle) is not
    /// used: its arm holds, and the watchdog withdraws the permit (hold, `link_late`), ms
    /// (1..=1000; above the link's one-way delay).
    pub max_sample_age_ms: u32,
    /// No usable master sample for this long latches the e-stop (`link_lost`), ms (above
    /// `max_sample_age_ms`, ..=60000).
    pub latch_after_ms: u32,
    /// The patient side probes the link (an echoed timestamp) this often, ms (1..=1000).
    pub probe_period_ms: u32,
    /// Exchanges the delay and clock-offset estimate spans (4..=10000); the scale cap follows
    /// the largest round trip among them.
    pub estimator_window: u32,
}

/// Flight recorder (`microhand record`): subscribes to every topic without a wake-up, at
/// normal priority, and writes an MCAP file.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recorder {
    /// Chunk period, ms (10..=10000): a chunk holds less than this much data, and is closed this
    /// long after its first message when no more come; a killed recorder loses at most this.
    pub chunk_duration_ms: u32,
    /// Queue between the polling loop and the writer thread, samples (64..=1048576; about 28
    /// samples per cycle at 1 kHz with the default buses). A full queue drops, never blocks.
    pub queue_capacity_samples: u32,
    /// The recorder drains every subscriber once per this many pipeline cycles (1..=16: its
    /// queues hold 32 CAN batches, 256 samples of the others, so half the shallowest is left
    /// for a stall). Counted in cycles because the cost is per send between two drains: each
    /// drain pulls a queue's shared cache lines to the recorder's CPU, and the publisher's next
    /// send pulls them back.
    pub poll_period_cycles: u32,
    /// zstd compression level of the chunks (1..=19).
    pub zstd_level: u32,
    /// `fdatasync` after every chunk: the file survives a power loss, not only a killed recorder.
    pub sync_every_chunk: bool,
}

/// The configuration file as parsed (phase 1): structure, key names and types checked by serde,
/// values not yet. Only [`RawConfig::validate`] turns it into a [`Config`], the type the rest
/// of the program takes; a [`RawConfig`] is what a tool edits (typed) before validating again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawConfig {
    /// Master manipulator.
    pub master: MasterGeometry,
    /// Slave instrument manipulator.
    pub slave: SlaveGeometry,
    /// Slave limits.
    pub limits: SlaveLimits,
    /// Tendon wrist.
    pub tendon: TendonGeometry,
    /// Drive transmissions and encoders.
    pub drivetrain: DriveTrain,
    /// Pipeline-wide settings.
    pub pipeline: Pipeline,
    /// Master acquisition.
    pub master_acquisition: MasterAcquisition,
    /// Teleop mapping.
    pub teleop: Teleop,
    /// Slave IK.
    pub slave_ik: SlaveIk,
    /// CAN egress.
    pub can: Can,
    /// Drive simulator.
    pub drive_sim: DriveSim,
    /// Watchdog.
    pub watchdog: Watchdog,
    /// Two-port stability model.
    pub stability: Stability,
    /// Restart policies of the launcher.
    pub supervision: Supervision,
    /// Endoscope holder: geometry, limits, drives.
    pub endoscope: Endoscope,
    /// Arm base frames in the patient-side frame W.
    pub registration: Registration,
    /// Camera-control mode mapping.
    pub camera_control: CameraControl,
    /// Flight recorder.
    pub recorder: Recorder,
    /// Two hosts: the bridge and the network's safety limits.
    pub network: Network,
}

/// A validated configuration: every value and cross-field rule checked (phase 2). Read it as a
/// [`RawConfig`] (it dereferences to one); to change it, take the raw form
/// ([`Config::to_raw`]), edit it and validate again.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(transparent)]
pub struct Config(RawConfig);

impl core::ops::Deref for Config {
    type Target = RawConfig;
    fn deref(&self) -> &RawConfig {
        &self.0
    }
}

/// The axes of one arm's drives, in [`crate::sample::DRIVES_PER_ARM`] order.
pub const DRIVE_AXES: [&str; 7] = ["theta1", "d", "l", "m1", "m2", "m3", "m4"];
/// Arm names, index order.
pub const ARM_NAMES: [&str; 2] = ["left", "right"];
/// Name of the endoscope holder in drive names (`endoscope.yaw`).
pub const ENDOSCOPE_NAME: &str = "endoscope";
/// The axes of the endoscope holder's drives, in joint order (q1..q4,
/// [`crate::sample::ENDOSCOPE_DRIVES`]).
pub const ENDOSCOPE_AXES: [&str; 4] = ["yaw", "pitch", "insertion", "roll"];

/// Where one drive sits: bus index and node id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DriveSlot {
    /// Index into `can.bus`.
    pub bus: usize,
    /// CANopen node id (1..=127).
    pub node_id: u8,
}

/// Parses a drive name `left.theta1` or `endoscope.roll` into its global drive index
/// (arm-major, then the endoscope's from [`crate::sample::ENDOSCOPE_DRIVE0`]).
pub fn drive_index(name: &str) -> Option<usize> {
    let (arm, axis) = name.split_once('.')?;
    if arm == ENDOSCOPE_NAME {
        let x = ENDOSCOPE_AXES.iter().position(|n| *n == axis)?;
        return Some(crate::sample::ENDOSCOPE_DRIVE0 + x);
    }
    let a = ARM_NAMES.iter().position(|n| *n == arm)?;
    let x = DRIVE_AXES.iter().position(|n| *n == axis)?;
    Some(a * DRIVE_AXES.len() + x)
}

/// The (arm or holder, axis) names of a global drive index, the inverse of [`drive_index`]:
/// `("left", "theta1")`, `("endoscope", "roll")`; `("?", "?")` past the last drive.
pub fn drive_name(drive: usize) -> (&'static str, &'static str) {
    if let Some(x) = drive.checked_sub(crate::sample::ENDOSCOPE_DRIVE0) {
        return match ENDOSCOPE_AXES.get(x) {
            Some(a) => (ENDOSCOPE_NAME, a),
            None => ("?", "?"),
        };
    }
    (
        ARM_NAMES[drive / DRIVE_AXES.len()],
        DRIVE_AXES[drive % DRIVE_AXES.len()],
    )
}

const BUILT_IN: &str = "<built-in microhand-a.toml>";

impl RawConfig {
    /// Parses TOML text (phase 1).
    pub fn parse(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_path_buf(),
            message: e.to_string(),
        })
    }

    /// Reads and parses a file, or the built-in default when `path` is `None`.
    pub fn read(path: Option<&Path>) -> Result<Self, ConfigError> {
        match path {
            None => Self::parse(DEFAULT_TOML, Path::new(BUILT_IN)),
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| ConfigError::Io {
                    path: p.to_path_buf(),
                    message: e.to_string(),
                })?;
                Self::parse(&text, p)
            }
        }
    }

    /// The built-in default, parsed.
    pub fn built_in() -> Result<Self, ConfigError> {
        Self::read(None)
    }

    /// Sets the dotted `key` (`watchdog.stage_timeout_us`, `can.bus`) to `value` in TOML syntax
    /// (`3000`, `"event"`, `[0, 1]`; a bare word is taken as a string): the typed override of
    /// `--set KEY=VALUE`. An unknown key or a value of the wrong type is refused with its name.
    pub fn set(&mut self, key: &str, value: &str) -> Result<(), ConfigError> {
        let bad = |reason: String| ConfigError::Override {
            key: key.to_string(),
            reason,
        };
        let parsed: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {value}")) {
            Ok(mut t) => t.remove("v").ok_or_else(|| bad("no value".into()))?,
            Err(_) => toml::Value::String(value.to_string()),
        };
        let mut table = toml::Table::try_from(&*self).map_err(|e| bad(e.to_string()))?;
        let mut parts: Vec<&str> = key.split('.').collect();
        let last = parts
            .pop()
            .filter(|l| !l.is_empty())
            .ok_or_else(|| bad("empty key".into()))?;
        let mut t = &mut table;
        for p in parts {
            t = t
                .get_mut(p)
                .and_then(toml::Value::as_table_mut)
                .ok_or_else(|| bad(format!("no section {p:?}")))?;
        }
        if !t.contains_key(last) {
            return Err(bad("no such key".into()));
        }
        t.insert(last.to_string(), parsed);
        let text = toml::to_string(&table).map_err(|e| bad(e.to_string()))?;
        *self = Self::parse(&text, Path::new("<override>")).map_err(|e| bad(e.to_string()))?;
        Ok(())
    }

    /// Applies `KEY=VALUE` overrides in order ([`RawConfig::set`]).
    pub fn set_all<S: AsRef<str>>(&mut self, overrides: &[S]) -> Result<(), ConfigError> {
        for o in overrides {
            let o = o.as_ref();
            let (k, v) = o.split_once('=').ok_or_else(|| ConfigError::Override {
                key: o.to_string(),
                reason: "expected KEY=VALUE".into(),
            })?;
            self.set(k.trim(), v.trim())?;
        }
        Ok(())
    }

    /// Phase 2: every section, then the rules that join sections. Returns the first problem,
    /// naming its key, or the validated [`Config`].
    pub fn validate(self) -> Result<Config, ConfigError> {
        self.master.validate()?;
        self.slave.validate()?;
        self.limits.validate(&self.slave)?;
        self.tendon.validate()?;
        self.drivetrain.validate()?;
        self.pipeline.validate()?;
        self.master_acquisition.validate(&self.pipeline)?;
        self.teleop.validate(&self.pipeline)?;
        self.slave_ik.validate()?;
        self.can.validate()?;
        self.drive_slots()?;
        self.drive_sim.validate()?;
        self.stability.validate()?;
        self.supervision.validate()?;
        self.watchdog.validate(&self.pipeline)?;
        self.endoscope.validate()?;
        self.registration.validate()?;
        self.camera_control.validate()?;
        self.recorder.validate()?;
        self.network.validate(&self.master_acquisition)?;
        Ok(Config(self))
    }

    /// Where each drive (global index, arm-major) sits on the buses.
    pub fn drive_slots(&self) -> Result<[DriveSlot; crate::sample::DRIVES], ConfigError> {
        let mut slots = [None; crate::sample::DRIVES];
        for (b, bus) in self.can.bus.iter().enumerate() {
            for (i, name) in bus.drives.iter().enumerate() {
                let key = format!("can.bus[{b}].drives[{i}]");
                let idx = drive_index(name).ok_or_else(|| {
                    invalid(
                        &key,
                        format!(
                            "unknown drive {name:?}: expected <left|right>.<theta1|d|l|m1|m2|m3|m4> \
                             or endoscope.<yaw|pitch|insertion|roll>"
                        ),
                    )
                })?;
                if slots[idx].is_some() {
                    return Err(invalid(key, format!("drive {name:?} is assigned twice")));
                }
                let node_id = u8::try_from(i + 1)
                    .ok()
                    .filter(|n| *n <= 127)
                    .ok_or_else(|| invalid(&key, "more than 127 drives on one bus"))?;
                slots[idx] = Some(DriveSlot { bus: b, node_id });
            }
        }
        let mut out = [DriveSlot { bus: 0, node_id: 0 }; crate::sample::DRIVES];
        for (i, s) in slots.iter().enumerate() {
            out[i] = s.ok_or_else(|| {
                let (arm, axis) = drive_name(i);
                invalid("can.bus", format!("drive {arm}.{axis} is on no bus"))
            })?;
        }
        Ok(out)
    }

    /// Cycle period in nanoseconds.
    pub fn cycle_ns(&self) -> u64 {
        u64::from(self.pipeline.cycle_period_us) * 1000
    }
}

impl Config {
    /// Reads, parses and validates a file, or the built-in default when `path` is `None`.
    pub fn load(path: Option<&Path>) -> Result<Self, ConfigError> {
        RawConfig::read(path)?.validate()
    }

    /// [`Config::load`] with `KEY=VALUE` overrides applied before validation.
    pub fn load_with<S: AsRef<str>>(
        path: Option<&Path>,
        overrides: &[S],
    ) -> Result<Self, ConfigError> {
        let mut raw = RawConfig::read(path)?;
        raw.set_all(overrides)?;
        raw.validate()
    }

    /// The built-in default description, validated.
    pub fn default_description() -> Result<Self, ConfigError> {
        Self::load(None)
    }

    /// The raw form, to edit and validate again.
    pub fn to_raw(&self) -> RawConfig {
        self.0.clone()
    }

    /// This configuration with `edit` applied, validated again.
    pub fn with(&self, edit: impl FnOnce(&mut RawConfig)) -> Result<Self, ConfigError> {
        let mut raw = self.to_raw();
        edit(&mut raw);
        raw.validate()
    }

    /// Where each drive (global index, arm-major) sits on the buses (checked by validation).
    pub fn drive_slots(&self) -> Result<[DriveSlot; crate::sample::DRIVES], ConfigError> {
        self.0.drive_slots()
    }

    /// The description as JSON with the paper's symbols as keys (`microhand config show`).
    pub fn to_paper_json(&self) -> serde_json::Value {
        serde_json::json!({
            "master": {
                "l1": self.master.l1_m, "l2": self.master.l2_m, "l3": self.master.l3_m,
                "q_min": self.master.q_min_rad, "q_max": self.master.q_max_rad,
                "grip_range": self.master.grip_range_rad,
            },
            "slave": {"b": self.slave.b_m, "l4": self.slave.l4_m, "l5": self.slave.l5_m, "a": self.slave.a_m},
            "tendon": {
                "r": self.tendon.pulley_radius_m,
                "rm": self.tendon.motor_pulley_radius_m,
                "n": self.tendon.gear_ratio,
                "residual_bound": self.tendon.residual_bound_m,
            },
            "limits": {
                "q_min": self.limits.q_min, "q_max": self.limits.q_max,
                "grip_min": self.limits.grip_min_rad, "grip_max": self.limits.grip_max_rad,
                "rcm_min_distance": self.limits.rcm_min_distance_m,
            },
            "drivetrain": self.drivetrain,
            "pipeline": self.pipeline,
            "master_acquisition": self.master_acquisition,
            "teleop": self.teleop,
            "slave_ik": self.slave_ik,
            "can": self.can,
            "drive_sim": self.drive_sim,
            "watchdog": self.watchdog,
            "stability": self.stability,
            "supervision": self.supervision,
            "endoscope": self.endoscope,
            "registration": self.registration,
            "camera_control": self.camera_control,
            "recorder": self.recorder,
            "network": self.network,
        })
    }
}

impl MasterGeometry {
    fn validate(&self) -> Result<(), ConfigError> {
        in_range("master.l1_m", self.l1_m, 0.05, 1.0)?;
        in_range("master.l2_m", self.l2_m, 0.05, 1.0)?;
        in_range("master.l3_m", self.l3_m, 0.0, 1.0)?;
        ranges(
            "master.q_min_rad",
            "master.q_max_rad",
            &self.q_min_rad,
            &self.q_max_rad,
        )?;
        range_pair("master.grip_range_rad", self.grip_range_rad)
    }
}

impl SlaveGeometry {
    fn validate(&self) -> Result<(), ConfigError> {
        finite("slave.b_m", self.b_m)?;
        positive("slave.l4_m", self.l4_m)?;
        positive("slave.l5_m", self.l5_m)?;
        positive("slave.a_m", self.a_m)
    }
}

impl SlaveLimits {
    fn validate(&self, s: &SlaveGeometry) -> Result<(), ConfigError> {
        use core::f64::consts::{FRAC_PI_2, PI};
        ranges("limits.q_min", "limits.q_max", &self.q_min, &self.q_max)?;
        for (i, (lo, hi)) in self.q_min.iter().zip(self.q_max.iter()).enumerate() {
            if i != 2 && (*lo < -PI || *hi > PI) {
                return Err(invalid(
                    format!("limits.q_min/q_max[{i}]"),
                    "rotary joint limits must lie within -pi..pi",
                ));
            }
        }
        if self.q_min[1] <= -FRAC_PI_2 || self.q_max[1] >= FRAC_PI_2 {
            return Err(invalid(
                "limits.q_min/q_max[1]",
                "theta2 must stay inside -pi/2..pi/2 (eqs. 15-16 divide by cos theta2)",
            ));
        }
        if self.q_min[4] <= -FRAC_PI_2 || self.q_max[4] >= FRAC_PI_2 {
            return Err(invalid(
                "limits.q_min/q_max[4]",
                "pitch theta5 must stay strictly inside -pi/2..pi/2 (the IK of eq. 13 needs it)",
            ));
        }
        positive("limits.rcm_min_distance_m", self.rcm_min_distance_m)?;
        if s.l4_m + self.q_min[2] < self.rcm_min_distance_m {
            return Err(invalid(
                "limits.q_min[2]",
                format!(
                    "the shallowest insertion l4 + theta3_min = {:.4} m is closer to the RCM than \
                     limits.rcm_min_distance_m = {:.4} m",
                    s.l4_m + self.q_min[2],
                    self.rcm_min_distance_m
                ),
            ));
        }
        non_negative("limits.grip_min_rad", self.grip_min_rad)?;
        if !(self.grip_max_rad.is_finite() && self.grip_max_rad > self.grip_min_rad) {
            return Err(invalid(
                "limits.grip_max_rad",
                "must be finite and greater than limits.grip_min_rad",
            ));
        }
        Ok(())
    }
}

impl TendonGeometry {
    fn validate(&self) -> Result<(), ConfigError> {
        for (i, r) in self.pulley_radius_m.iter().enumerate() {
            positive(&format!("tendon.pulley_radius_m[{i}]"), *r)?;
        }
        for i in 0..4 {
            positive(
                &format!("tendon.motor_pulley_radius_m[{i}]"),
                self.motor_pulley_radius_m[i],
            )?;
            positive(&format!("tendon.gear_ratio[{i}]"), self.gear_ratio[i])?;
        }
        positive("tendon.residual_bound_m", self.residual_bound_m)
    }
}

impl DriveTrain {
    fn validate(&self) -> Result<(), ConfigError> {
        if self.encoder_counts_per_rev == 0 {
            return Err(invalid("drivetrain.encoder_counts_per_rev", "must be > 0"));
        }
        positive("drivetrain.theta1_gear_ratio", self.theta1_gear_ratio)?;
        positive("drivetrain.d_gear_ratio", self.d_gear_ratio)?;
        positive("drivetrain.d_screw_lead_m", self.d_screw_lead_m)?;
        positive("drivetrain.l_gear_ratio", self.l_gear_ratio)?;
        positive("drivetrain.l_screw_lead_m", self.l_screw_lead_m)
    }
}

impl Pipeline {
    fn validate(&self) -> Result<(), ConfigError> {
        let p = self;
        if !(125..=10_000).contains(&p.cycle_period_us) {
            return Err(invalid(
                "pipeline.cycle_period_us",
                "must be 125..=10000 µs",
            ));
        }
        if p.service_prefix.is_empty()
            || p.service_prefix.len() > 48
            || !p
                .service_prefix
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        {
            return Err(invalid(
                "pipeline.service_prefix",
                "must be 1..=48 characters of letters, digits, '_' or '-'",
            ));
        }
        if p.realtime_priority > 98 {
            return Err(invalid(
                "pipeline.realtime_priority",
                "must be 0 (off) or 1..=98",
            ));
        }
        // The watchdog runs WATCHDOG_PRIORITY_OFFSET above realtime_priority: no chain process
        // may run at or above it (a busy stage would delay detection).
        let chain_top = p.chain_priority_step * if p.egress_above_chain { 6 } else { 5 };
        if p.realtime_priority > 0 && chain_top >= WATCHDOG_PRIORITY_OFFSET {
            return Err(invalid(
                "pipeline.chain_priority_step",
                format!(
                    "the chain would run {chain_top} above realtime_priority, at or above the \
                     watchdog ({WATCHDOG_PRIORITY_OFFSET} above): the safety monitor must outrank \
                     every stage it watches"
                ),
            ));
        }
        if p.realtime_priority > 0 && p.realtime_priority + WATCHDOG_PRIORITY_OFFSET > 98 {
            return Err(invalid(
                "pipeline.realtime_priority",
                format!("the watchdog runs {WATCHDOG_PRIORITY_OFFSET} above it: at most 88"),
            ));
        }
        if !(-1..=10_000).contains(&p.cpu_wakeup_latency_us) {
            return Err(invalid(
                "pipeline.cpu_wakeup_latency_us",
                "must be -1 (leave the system's setting) or 0..=10000 µs",
            ));
        }
        if p.poll_window_us == 0 || p.poll_window_us > p.cycle_period_us / 2 {
            return Err(invalid(
                "pipeline.poll_window_us",
                "must be 1..=cycle_period_us/2 µs",
            ));
        }
        if p.poll_budget_us > p.cycle_period_us / 4 {
            // The CAN egress's deadline is 1.5 cycles after its last step; the polls of the
            // stages above it (they overlap in time) must end well before.
            return Err(invalid(
                "pipeline.poll_budget_us",
                "must be at most cycle_period_us/4 µs",
            ));
        }
        if p.chain_placement == ChainPlacement::Alternate && p.chain_cpus.len() < 2 {
            return Err(invalid(
                "pipeline.chain_placement",
                "\"alternate\" needs at least two pipeline.chain_cpus",
            ));
        }
        for (key, cpus) in [
            ("pipeline.chain_cpus", &p.chain_cpus),
            ("pipeline.support_cpus", &p.support_cpus),
        ] {
            for (i, c) in cpus.iter().enumerate() {
                if *c >= 1024 {
                    return Err(invalid(format!("{key}[{i}]"), "CPU numbers are 0..1024"));
                }
                if cpus[..i].contains(c) {
                    return Err(invalid(
                        format!("{key}[{i}]"),
                        format!("CPU {c} is listed twice"),
                    ));
                }
            }
        }
        Ok(())
    }
}

impl MasterAcquisition {
    fn validate(&self, p: &Pipeline) -> Result<(), ConfigError> {
        let ma = self;
        if !SYNTHETIC_SCRIPTS.contains(&ma.synthetic_script.as_str()) {
            return Err(invalid(
                "master_acquisition.synthetic_script",
                format!(
                    "unknown script {:?} (known: {})",
                    ma.synthetic_script,
                    SYNTHETIC_SCRIPTS.join(", ")
                ),
            ));
        }
        if ma.source == MasterSource::Replay && ma.replay_file.is_empty() {
            return Err(invalid(
                "master_acquisition.replay_file",
                "source = \"replay\" needs a file",
            ));
        }
        if ma.source == MasterSource::Udp && ma.udp_bind.parse::<std::net::SocketAddr>().is_err() {
            return Err(invalid(
                "master_acquisition.udp_bind",
                format!("{:?} is not an address:port", ma.udp_bind),
            ));
        }
        if ma.stale_timeout_us < p.cycle_period_us || ma.stale_timeout_us > 1_000_000 {
            return Err(invalid(
                "master_acquisition.stale_timeout_us",
                format!(
                    "{} µs is outside one cycle ({} µs)..=1,000,000 µs",
                    ma.stale_timeout_us, p.cycle_period_us
                ),
            ));
        }
        if !(1..=1_000_000).contains(&ma.max_sequence_jump) {
            return Err(invalid(
                "master_acquisition.max_sequence_jump",
                format!("{} is outside 1..=1000000", ma.max_sequence_jump),
            ));
        }
        if !(2..=1000).contains(&ma.session_restart_datagrams) {
            return Err(invalid(
                "master_acquisition.session_restart_datagrams",
                format!("{} is outside 2..=1000", ma.session_restart_datagrams),
            ));
        }
        Ok(())
    }
}

impl Teleop {
    fn validate(&self, p: &Pipeline) -> Result<(), ConfigError> {
        let te = self;
        range_pair("teleop.motion_scale_range", te.motion_scale_range)?;
        if te.motion_scale_range[0] <= 0.0 {
            return Err(invalid("teleop.motion_scale_range", "scales must be > 0"));
        }
        if !(te.motion_scale >= te.motion_scale_range[0]
            && te.motion_scale <= te.motion_scale_range[1])
        {
            return Err(invalid(
                "teleop.motion_scale",
                format!(
                    "{} is outside teleop.motion_scale_range {:?}",
                    te.motion_scale, te.motion_scale_range
                ),
            ));
        }
        positive(
            "teleop.engage_orientation_tolerance_rad",
            te.engage_orientation_tolerance_rad,
        )?;
        range_pair("teleop.grip_amplitude_range", te.grip_amplitude_range)?;
        if te.grip_amplitude_range[0] <= 0.0 {
            return Err(invalid(
                "teleop.grip_amplitude_range",
                "amplitude factors must be > 0",
            ));
        }
        positive("teleop.grip_amplitude", te.grip_amplitude)?;
        if !(te.grip_amplitude >= te.grip_amplitude_range[0]
            && te.grip_amplitude <= te.grip_amplitude_range[1])
        {
            return Err(invalid(
                "teleop.grip_amplitude",
                format!(
                    "{} is outside teleop.grip_amplitude_range {:?}",
                    te.grip_amplitude, te.grip_amplitude_range
                ),
            ));
        }
        let nyquist = 0.5e6 / f64::from(p.cycle_period_us);
        let cut = te.tremor_filter_cutoff_range_hz;
        range_pair("teleop.tremor_filter_cutoff_range_hz", cut)?;
        if cut[0] <= 0.0 || cut[1] >= nyquist {
            return Err(invalid(
                "teleop.tremor_filter_cutoff_range_hz",
                format!("cutoffs must be > 0 and below the Nyquist frequency {nyquist} Hz"),
            ));
        }
        non_negative("teleop.tremor_filter_cutoff_hz", te.tremor_filter_cutoff_hz)?;
        if te.tremor_filter_cutoff_hz != 0.0
            && !(te.tremor_filter_cutoff_hz >= cut[0] && te.tremor_filter_cutoff_hz <= cut[1])
        {
            return Err(invalid(
                "teleop.tremor_filter_cutoff_hz",
                format!(
                    "{} Hz is neither 0 (off) nor within teleop.tremor_filter_cutoff_range_hz {cut:?}",
                    te.tremor_filter_cutoff_hz
                ),
            ));
        }
        for arm in 0..2 {
            for k in 0..3 {
                finite(
                    &format!("teleop.monitor_from_master_rpy_rad[{arm}][{k}]"),
                    te.monitor_from_master_rpy_rad[arm][k],
                )?;
            }
        }
        Ok(())
    }
}

impl SlaveIk {
    fn validate(&self) -> Result<(), ConfigError> {
        for (i, v) in self.rotary_velocity_limit_rad_s.iter().enumerate() {
            in_range_open(
                &format!("slave_ik.rotary_velocity_limit_rad_s[{i}]"),
                *v,
                MAX_ROTARY_VELOCITY_RAD_S,
            )?;
        }
        in_range_open(
            "slave_ik.insertion_velocity_limit_m_s",
            self.insertion_velocity_limit_m_s,
            MAX_INSERTION_VELOCITY_M_S,
        )?;
        in_range_open(
            "slave_ik.grip_velocity_limit_rad_s",
            self.grip_velocity_limit_rad_s,
            MAX_ROTARY_VELOCITY_RAD_S,
        )
    }
}

/// Upper bound of the slave's rotary and grip velocity limits, rad/s: far above what a surgical
/// wrist does (the paper's drives reach a few rad/s), low enough that a typo cannot disable the
/// limiter.
pub const MAX_ROTARY_VELOCITY_RAD_S: f64 = 50.0;
/// Upper bound of the slave's insertion velocity limit, m/s.
pub const MAX_INSERTION_VELOCITY_M_S: f64 = 1.0;

impl Can {
    fn validate(&self) -> Result<(), ConfigError> {
        let c = self;
        if !(10_000..=1_000_000).contains(&c.bitrate_bit_s) {
            return Err(invalid(
                "can.bitrate_bit_s",
                "classic CAN runs at 10 000..=1 000 000 bit/s",
            ));
        }
        if !(c.bus_load_budget > 0.0 && c.bus_load_budget <= 1.0) {
            return Err(invalid("can.bus_load_budget", "must be in (0, 1]"));
        }
        if c.permit_max_age_cycles == 0 {
            return Err(invalid("can.permit_max_age_cycles", "must be >= 1"));
        }
        if c.enable_timeout_ms == 0 {
            return Err(invalid("can.enable_timeout_ms", "must be > 0"));
        }
        if c.bus.is_empty() {
            return Err(invalid("can.bus", "at least one bus is needed"));
        }
        for (b, bus) in c.bus.iter().enumerate() {
            if bus.interface.is_empty() || bus.interface.len() > 15 {
                return Err(invalid(
                    format!("can.bus[{b}].interface"),
                    "must be 1..=15 characters (a Linux interface name)",
                ));
            }
            if c.bus[..b].iter().any(|o| o.interface == bus.interface) {
                return Err(invalid(
                    format!("can.bus[{b}].interface"),
                    format!("{:?} is used twice", bus.interface),
                ));
            }
        }
        Ok(())
    }
}

impl DriveSim {
    fn validate(&self) -> Result<(), ConfigError> {
        let ds = self;
        positive("drive_sim.inertia_kg_m2", ds.inertia_kg_m2)?;
        non_negative(
            "drive_sim.viscous_friction_n_m_s",
            ds.viscous_friction_n_m_s,
        )?;
        non_negative("drive_sim.coulomb_friction_n_m", ds.coulomb_friction_n_m)?;
        positive("drive_sim.torque_limit_n_m", ds.torque_limit_n_m)?;
        positive("drive_sim.kp_n_m_rad", ds.kp_n_m_rad)?;
        non_negative("drive_sim.kd_n_m_s_rad", ds.kd_n_m_s_rad)?;
        if !(1..=1000).contains(&ds.substeps) {
            return Err(invalid("drive_sim.substeps", "must be 1..=1000"));
        }
        if ds.sync_timeout_cycles < 2 {
            return Err(invalid("drive_sim.sync_timeout_cycles", "must be >= 2"));
        }
        if ds.heartbeat_period_ms == 0 {
            return Err(invalid("drive_sim.heartbeat_period_ms", "must be > 0"));
        }
        Ok(())
    }
}

impl Stability {
    fn validate(&self) -> Result<(), ConfigError> {
        let st = self;
        positive("stability.master_mass_kg", st.master_mass_kg)?;
        non_negative("stability.master_damping_n_s_m", st.master_damping_n_s_m)?;
        positive("stability.slave_mass_kg", st.slave_mass_kg)?;
        non_negative("stability.slave_damping_n_s_m", st.slave_damping_n_s_m)?;
        positive(
            "stability.controller_stiffness_n_m",
            st.controller_stiffness_n_m,
        )?;
        non_negative("stability.force_scale", st.force_scale)?;
        non_negative(
            "stability.delay_master_to_slave_s",
            st.delay_master_to_slave_s,
        )?;
        non_negative(
            "stability.delay_slave_to_master_s",
            st.delay_slave_to_master_s,
        )
    }
}

impl Supervision {
    fn validate(&self) -> Result<(), ConfigError> {
        positive("supervision.restart_window_s", self.restart_window_s)
    }
}

impl Network {
    fn validate(&self, ma: &MasterAcquisition) -> Result<(), ConfigError> {
        let n = self;
        let endpoint = |key: &str, e: &str| -> Result<(), ConfigError> {
            let addr = e
                .strip_prefix("udp/")
                .or_else(|| e.strip_prefix("tcp/"))
                .ok_or_else(|| {
                    invalid(key, format!("{e:?} is not udp/ADDR:PORT or tcp/ADDR:PORT"))
                })?;
            addr.parse::<std::net::SocketAddr>()
                .map(|_| ())
                .map_err(|_| invalid(key, format!("{addr:?} is not an address:port")))
        };
        endpoint("network.listen_endpoint", &n.listen_endpoint)?;
        if n.role == NetworkRole::Console || !n.peer_endpoint.is_empty() {
            endpoint("network.peer_endpoint", &n.peer_endpoint)?;
        }
        if n.session_key.is_empty()
            || n.session_key.starts_with('/')
            || n.session_key.ends_with('/')
            || !n
                .session_key
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '/'))
        {
            return Err(invalid(
                "network.session_key",
                "must be letters, digits, '-', '_' and inner '/'",
            ));
        }
        if !(1..=1000).contains(&n.max_sample_age_ms) {
            return Err(invalid("network.max_sample_age_ms", "must be 1..=1000"));
        }
        if n.latch_after_ms <= n.max_sample_age_ms || n.latch_after_ms > 60_000 {
            return Err(invalid(
                "network.latch_after_ms",
                "must be above network.max_sample_age_ms (a hold comes before a latch) and at most 60000",
            ));
        }
        if !(1..=1000).contains(&n.probe_period_ms) {
            return Err(invalid("network.probe_period_ms", "must be 1..=1000"));
        }
        if !(4..=10_000).contains(&n.estimator_window) {
            return Err(invalid("network.estimator_window", "must be 4..=10000"));
        }
        match (n.role, ma.source) {
            (NetworkRole::Patient, MasterSource::Bridge) => Ok(()),
            (NetworkRole::Patient, _) => Err(invalid(
                "master_acquisition.source",
                "the patient side takes its master samples from the bridge: source = \"bridge\"",
            )),
            (_, MasterSource::Bridge) => Err(invalid(
                "master_acquisition.source",
                "source = \"bridge\" is the patient side's: network.role = \"patient\"",
            )),
            _ => Ok(()),
        }
    }
}

impl Recorder {
    fn validate(&self) -> Result<(), ConfigError> {
        let r = self;
        if !(10..=10_000).contains(&r.chunk_duration_ms) {
            return Err(invalid("recorder.chunk_duration_ms", "must be 10..=10000"));
        }
        if !(64..=1_048_576).contains(&r.queue_capacity_samples) {
            return Err(invalid(
                "recorder.queue_capacity_samples",
                "must be 64..=1048576",
            ));
        }
        if !(1..=16).contains(&r.poll_period_cycles) {
            return Err(invalid(
                "recorder.poll_period_cycles",
                "must be 1..=16 (a drain takes that many CAN batches of a queue of 32: half is left for a stall)",
            ));
        }
        if !(1..=19).contains(&r.zstd_level) {
            return Err(invalid("recorder.zstd_level", "must be 1..=19"));
        }
        Ok(())
    }
}

impl Watchdog {
    fn validate(&self, p: &Pipeline) -> Result<(), ConfigError> {
        let w = self;
        if w.period_us == 0 || w.period_us > p.cycle_period_us {
            return Err(invalid(
                "watchdog.period_us",
                "must be > 0 and at most pipeline.cycle_period_us",
            ));
        }
        if w.stage_timeout_us < 2 * p.cycle_period_us {
            return Err(invalid(
                "watchdog.stage_timeout_us",
                "must be at least two cycles (one late sample is not a dead stage)",
            ));
        }
        if u64::from(w.latch_after_ms) * 1000 <= u64::from(w.stage_timeout_us) {
            return Err(invalid(
                "watchdog.latch_after_ms",
                "must be above watchdog.stage_timeout_us (a hold comes before a latch)",
            ));
        }
        if !(1..=1000).contains(&w.resume_after_cycles) {
            return Err(invalid("watchdog.resume_after_cycles", "must be 1..=1000"));
        }
        if !(1..=100_000).contains(&w.max_holds_per_min) {
            return Err(invalid("watchdog.max_holds_per_min", "must be 1..=100000"));
        }

        Ok(())
    }
}

/// How far above `pipeline.realtime_priority` the watchdog runs (above every chain process).
pub const WATCHDOG_PRIORITY_OFFSET: u32 = 10;

fn in_range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(invalid(key, format!("{v} is outside {lo}..={hi}")))
    }
}
/// `v` in `0 < v <= hi`, finite.
fn in_range_open(key: &str, v: f64, hi: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 && v <= hi {
        Ok(())
    } else {
        Err(invalid(key, format!("{v} is outside 0 (excluded)..={hi}")))
    }
}

fn finite(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(invalid(key, format!("{v} is not a finite number")))
    }
}

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("{v} must be a finite number > 0")))
    }
}

fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("{v} must be a finite number >= 0")))
    }
}

fn range_pair(key: &str, r: [f64; 2]) -> Result<(), ConfigError> {
    if r[0].is_finite() && r[1].is_finite() && r[0] < r[1] {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("[{}, {}] must be finite with min < max", r[0], r[1]),
        ))
    }
}

fn ranges(kmin: &str, kmax: &str, lo: &[f64; 6], hi: &[f64; 6]) -> Result<(), ConfigError> {
    for i in 0..6 {
        finite(&format!("{kmin}[{i}]"), lo[i])?;
        finite(&format!("{kmax}[{i}]"), hi[i])?;
        if lo[i] >= hi[i] {
            return Err(invalid(
                format!("{kmin}[{i}]"),
                format!("min {} is not below {kmax}[{i}] = {}", lo[i], hi[i]),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The parser's refusals need keys that no typed value can express: edits of the parsed
    /// table (never of the file's text).
    fn with_table(edit: impl Fn(&mut toml::Table)) -> Result<Config, ConfigError> {
        let mut t: toml::Table = toml::from_str(DEFAULT_TOML).unwrap();
        edit(&mut t);
        let text = toml::to_string(&t).unwrap();
        RawConfig::parse(&text, Path::new("test.toml"))?.validate()
    }

    fn section<'a>(t: &'a mut toml::Table, name: &str) -> &'a mut toml::Table {
        t.get_mut(name).unwrap().as_table_mut().unwrap()
    }

    /// The default with a typed edit, validated.
    fn typed(edit: impl FnOnce(&mut RawConfig)) -> Result<Config, ConfigError> {
        let mut raw = RawConfig::built_in().unwrap();
        edit(&mut raw);
        raw.validate()
    }

    fn invalid_key(e: ConfigError) -> String {
        match e {
            ConfigError::Invalid { key, .. } => key,
            other => panic!("expected Invalid, got {other}"),
        }
    }

    #[test]
    fn default_is_valid() {
        let cfg = Config::default_description().unwrap();
        assert_eq!(cfg.pipeline.cycle_period_us, 1000);
        assert_eq!(cfg.drive_slots().unwrap().len(), crate::sample::DRIVES);
        assert_eq!(
            crate::sample::DRIVES,
            18,
            "two instrument arms of 7 drives, the endoscope 4"
        );
    }

    #[test]
    fn the_repo_file_is_the_built_in_default() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/microhand-a.toml");
        let from_file = Config::load(Some(&path)).unwrap();
        assert_eq!(from_file, Config::default_description().unwrap());
    }

    #[test]
    fn unknown_key_is_refused_with_its_name() {
        let e = with_table(|t| {
            section(t, "slave").insert("l6_m".into(), 0.1.into());
        })
        .unwrap_err();
        assert!(
            matches!(&e, ConfigError::Parse { message, .. } if message.contains("l6_m")),
            "{e}"
        );
    }

    #[test]
    fn missing_key_is_refused_with_its_name() {
        let e = with_table(|t| {
            section(t, "slave").remove("l4_m");
        })
        .unwrap_err();
        assert!(
            matches!(&e, ConfigError::Parse { message, .. } if message.contains("l4_m")),
            "{e}"
        );
    }

    #[test]
    fn wrong_type_is_refused() {
        let e = with_table(|t| {
            section(t, "slave").insert("l4_m".into(), "long".into());
        })
        .unwrap_err();
        assert!(
            matches!(&e, ConfigError::Parse { message, .. } if message.contains("l4_m")),
            "{e}"
        );
    }

    #[test]
    fn overrides_are_typed_and_refuse_unknown_keys() {
        let mut raw = RawConfig::built_in().unwrap();
        raw.set("watchdog.stage_timeout_us", "5000").unwrap();
        raw.set("pipeline.wait_strategy", "event").unwrap();
        raw.set("pipeline.chain_cpus", "[]").unwrap();
        assert_eq!(raw.watchdog.stage_timeout_us, 5000);
        assert_eq!(raw.pipeline.wait_strategy, WaitStrategy::Event);
        assert!(raw.pipeline.chain_cpus.is_empty());
        for (k, v) in [
            ("watchdog.stage_timeout", "5000"),
            ("nosection.key", "1"),
            ("watchdog.stage_timeout_us", "\"soon\""),
            ("pipeline.wait_strategy", "sometimes"),
            ("", "1"),
        ] {
            let e = raw.set(k, v).unwrap_err();
            assert!(matches!(e, ConfigError::Override { .. }), "{k}={v}: {e}");
        }
        assert!(raw.set_all(&["watchdog.period_us"]).is_err(), "no =");
        let cfg = Config::load_with(None, &["watchdog.latch_after_ms=40"]).unwrap();
        assert_eq!(cfg.watchdog.latch_after_ms, 40);
        // A validated config is changed only through its raw form, validated again.
        let e = cfg.with(|r| r.watchdog.latch_after_ms = 1).unwrap_err();
        assert_eq!(invalid_key(e), "watchdog.latch_after_ms");
    }

    #[test]
    fn network_values_and_role_source_pairs_are_refused_by_key() {
        for (key, bad) in [
            ("max_sample_age_ms", toml::Value::from(0i64)),
            ("latch_after_ms", toml::Value::from(100i64)),
            ("probe_period_ms", toml::Value::from(0i64)),
            ("estimator_window", toml::Value::from(3i64)),
            ("listen_endpoint", toml::Value::from("10.0.0.1:7447")),
            ("listen_endpoint", toml::Value::from("udp/somewhere")),
            ("session_key", toml::Value::from("a b")),
            ("session_key", toml::Value::from("/x")),
        ] {
            let e = with_table(|t| {
                section(t, "network").insert(key.into(), bad.clone());
            })
            .unwrap_err();
            assert_eq!(invalid_key(e), format!("network.{key}"), "{key} = {bad}");
        }
        // A console needs its peer; a patient takes its master samples from the bridge, and
        // only a patient may.
        let e = with_table(|t| {
            section(t, "network").insert("role".into(), "console".into());
        })
        .unwrap_err();
        assert_eq!(invalid_key(e), "network.peer_endpoint");
        let e = with_table(|t| {
            section(t, "network").insert("role".into(), "patient".into());
        })
        .unwrap_err();
        assert_eq!(invalid_key(e), "master_acquisition.source");
        let e = with_table(|t| {
            section(t, "master_acquisition").insert("source".into(), "bridge".into());
        })
        .unwrap_err();
        assert_eq!(invalid_key(e), "master_acquisition.source");
        assert!(
            with_table(|t| {
                section(t, "network").insert("role".into(), "patient".into());
                section(t, "master_acquisition").insert("source".into(), "bridge".into());
            })
            .is_ok()
        );
        assert!(
            with_table(|t| {
                section(t, "network").insert("role".into(), "console".into());
                section(t, "network").insert("peer_endpoint".into(), "udp/10.0.0.2:7447".into());
            })
            .is_ok()
        );
    }

    #[test]
    fn recorder_values_out_of_range_are_refused_by_key() {
        for (key, bad) in [
            ("chunk_duration_ms", 5i64),
            ("chunk_duration_ms", 10_001),
            ("queue_capacity_samples", 63),
            ("poll_period_cycles", 0),
            ("poll_period_cycles", 17),
            ("zstd_level", 0),
            ("zstd_level", 20),
        ] {
            let e = with_table(|t| {
                section(t, "recorder").insert(key.into(), bad.into());
            })
            .unwrap_err();
            assert_eq!(invalid_key(e), format!("recorder.{key}"), "{key} = {bad}");
        }
        let e = with_table(|t| {
            section(t, "recorder").insert("chunk_size_mb".into(), 1.into());
        })
        .unwrap_err();
        assert!(
            matches!(&e, ConfigError::Parse { message, .. } if message.contains("chunk_size_mb"))
        );
    }

    #[test]
    fn values_outside_their_documented_ranges_are_refused() {
        let e = typed(|r| r.slave.l5_m = -0.01).unwrap_err();
        assert_eq!(invalid_key(e), "slave.l5_m");
        let e = typed(|r| r.master.l1_m = 0.0).unwrap_err();
        assert_eq!(invalid_key(e), "master.l1_m");
        let e = typed(|r| r.master.l1_m = 5.0).unwrap_err();
        assert_eq!(invalid_key(e), "master.l1_m", "documented 0.05..1");
        let e = typed(|r| r.master.l3_m = f64::NAN).unwrap_err();
        assert_eq!(invalid_key(e), "master.l3_m");
        let e = typed(|r| r.slave_ik.insertion_velocity_limit_m_s = 1e308).unwrap_err();
        assert_eq!(invalid_key(e), "slave_ik.insertion_velocity_limit_m_s");
        let e = typed(|r| r.slave_ik.rotary_velocity_limit_rad_s[2] = 51.0).unwrap_err();
        assert_eq!(invalid_key(e), "slave_ik.rotary_velocity_limit_rad_s[2]");
        let e = typed(|r| r.slave_ik.grip_velocity_limit_rad_s = 0.0).unwrap_err();
        assert_eq!(invalid_key(e), "slave_ik.grip_velocity_limit_rad_s");
        let e = typed(|r| r.master_acquisition.synthetic_script = "dance".into()).unwrap_err();
        assert_eq!(invalid_key(e), "master_acquisition.synthetic_script");
        let e = typed(|r| r.master_acquisition.max_sequence_jump = 0).unwrap_err();
        assert_eq!(invalid_key(e), "master_acquisition.max_sequence_jump");
        let e = typed(|r| r.master_acquisition.session_restart_datagrams = 1).unwrap_err();
        assert_eq!(
            invalid_key(e),
            "master_acquisition.session_restart_datagrams"
        );
        let e = typed(|r| r.master_acquisition.stale_timeout_us = 5_000_000).unwrap_err();
        assert_eq!(invalid_key(e), "master_acquisition.stale_timeout_us");
    }

    #[test]
    fn min_above_max_is_refused() {
        let e = typed(|r| r.limits.q_min[3] = 3.0).unwrap_err();
        assert_eq!(invalid_key(e), "limits.q_min[3]");
        let e = typed(|r| r.limits.grip_max_rad = -0.1).unwrap_err();
        assert_eq!(invalid_key(e), "limits.grip_max_rad");
    }

    #[test]
    fn insertion_too_close_to_rcm_is_refused() {
        let e = typed(|r| r.limits.rcm_min_distance_m = 0.5).unwrap_err();
        assert_eq!(invalid_key(e), "limits.q_min[2]");
    }

    #[test]
    fn pipeline_and_service_values_are_checked() {
        type Edit = fn(&mut RawConfig);
        let cases: [(Edit, &str); 13] = [
            (
                |r| r.pipeline.cycle_period_us = 50,
                "pipeline.cycle_period_us",
            ),
            (
                |r| r.pipeline.service_prefix = "a/b".into(),
                "pipeline.service_prefix",
            ),
            (|r| r.teleop.motion_scale = 7.0, "teleop.motion_scale"),
            (
                |r| r.teleop.tremor_filter_cutoff_hz = 600.0,
                "teleop.tremor_filter_cutoff_hz",
            ),
            (|r| r.can.bus_load_budget = 1.5, "can.bus_load_budget"),
            (|r| r.can.bitrate_bit_s = 2_000_000, "can.bitrate_bit_s"),
            (
                |r| r.drive_sim.sync_timeout_cycles = 1,
                "drive_sim.sync_timeout_cycles",
            ),
            (
                |r| r.watchdog.stage_timeout_us = 500,
                "watchdog.stage_timeout_us",
            ),
            (|r| r.watchdog.latch_after_ms = 2, "watchdog.latch_after_ms"),
            (
                |r| r.watchdog.resume_after_cycles = 0,
                "watchdog.resume_after_cycles",
            ),
            (
                |r| r.slave_ik.insertion_velocity_limit_m_s = -1.0,
                "slave_ik.insertion_velocity_limit_m_s",
            ),
            (
                |r| r.slave_ik.insertion_velocity_limit_m_s = f64::INFINITY,
                "slave_ik.insertion_velocity_limit_m_s",
            ),
            (
                |r| r.pipeline.chain_priority_step = 2,
                "pipeline.chain_priority_step",
            ),
        ];
        for (edit, want) in cases {
            let e = typed(edit).unwrap_err();
            assert_eq!(invalid_key(e), want);
        }
    }

    #[test]
    fn no_chain_process_may_reach_the_watchdog_priority() {
        // step 1: chain top = +5 < +10 (valid); with the egress above the chain +6 (valid);
        // step 2: +10 = the watchdog's: refused.
        assert!(typed(|r| r.pipeline.egress_above_chain = true).is_ok());
        let e = typed(|r| {
            r.pipeline.chain_priority_step = 2;
            r.pipeline.egress_above_chain = false;
        })
        .unwrap_err();
        assert_eq!(invalid_key(e), "pipeline.chain_priority_step");
        assert!(
            typed(|r| {
                r.pipeline.realtime_priority = 0;
                r.pipeline.chain_priority_step = 5;
            })
            .is_ok(),
            "no real-time priorities at all: nothing to order"
        );
    }

    #[test]
    fn wrong_enum_value_is_refused() {
        let e = with_table(|t| {
            section(t, "can").insert("backend".into(), "vcan-or-whatever".into());
        })
        .unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }));
    }

    #[test]
    fn drive_layout_is_checked() {
        let e = typed(|r| r.can.bus[0].drives = vec!["left.theta7".into()]).unwrap_err();
        assert_eq!(invalid_key(e), "can.bus[0].drives[0]");
        let e = typed(|r| {
            r.can.bus.pop();
        })
        .unwrap_err();
        assert_eq!(invalid_key(e), "can.bus");
    }

    #[test]
    fn drive_index_parses_names() {
        assert_eq!(drive_index("left.theta1"), Some(0));
        assert_eq!(drive_index("right.m4"), Some(13));
        assert_eq!(drive_index("endoscope.yaw"), Some(14));
        assert_eq!(drive_index("endoscope.roll"), Some(17));
        assert_eq!(drive_index("endoscope.theta1"), None);
        for d in 0..crate::sample::DRIVES {
            let (a, x) = drive_name(d);
            assert_eq!(drive_index(&format!("{a}.{x}")), Some(d));
        }
        assert_eq!(drive_name(crate::sample::DRIVES), ("?", "?"));
        assert_eq!(drive_index("middle.d"), None);
        assert_eq!(drive_index("left"), None);
    }

    proptest::proptest! {
        // Fuzzing the parser: arbitrary text, and the default file with one byte changed or a
        // line dropped, never panics, and whatever parses and validates is a usable config.
        #[test]
        fn parser_never_panics_on_garbage(text in ".{0,400}") {
            let _ = RawConfig::parse(&text, Path::new("fuzz.toml")).map(|c| c.validate());
        }

        #[test]
        fn parser_never_panics_on_mutated_files(pos in 0usize..DEFAULT_TOML.len(), byte in proptest::prelude::any::<u8>(), drop_line in 0usize..300) {
            let mut bytes = DEFAULT_TOML.as_bytes().to_vec();
            bytes[pos] = byte;
            if let Ok(text) = String::from_utf8(bytes) {
                if let Ok(c) = RawConfig::parse(&text, Path::new("fuzz.toml")) {
                    if let Ok(v) = c.validate() {
                        proptest::prop_assert!(v.drive_slots().is_ok());
                    }
                }
            }
            let dropped: String = DEFAULT_TOML
                .lines()
                .enumerate()
                .filter(|(i, _)| *i != drop_line)
                .map(|(_, l)| format!("{l}\n"))
                .collect();
            let _ = RawConfig::parse(&dropped, Path::new("fuzz.toml")).map(|c| c.validate());
        }
    }

    fn arr(v: &[f64]) -> toml::Value {
        toml::Value::Array(v.iter().map(|x| (*x).into()).collect())
    }

    /// `[[a, b, c], [d, e, f]]` with entry `[arm][k]` replaced by `v`.
    fn nested(t: &toml::Table, key: &str, arm: usize, k: usize, v: f64) -> toml::Value {
        let mut outer = t[key].as_array().unwrap().clone();
        let mut inner = outer[arm].as_array().unwrap().clone();
        inner[k] = v.into();
        outer[arm] = toml::Value::Array(inner);
        toml::Value::Array(outer)
    }

    #[test]
    fn endoscope_values_are_checked() {
        let cases: Vec<(&str, toml::Value, &str)> = vec![
            ("scope_length_m", 0.0.into(), "endoscope.scope_length_m"),
            ("shaft_length_m", (-0.3).into(), "endoscope.shaft_length_m"),
            // Degrees typed as radians, and a negative angle.
            (
                "viewing_angle_rad",
                30.0.into(),
                "endoscope.viewing_angle_rad",
            ),
            (
                "viewing_angle_rad",
                (-0.1).into(),
                "endoscope.viewing_angle_rad",
            ),
            (
                "viewing_angle_rad",
                f64::NAN.into(),
                "endoscope.viewing_angle_rad",
            ),
            (
                "yaw_range_rad",
                arr(&[-1.6, 1.0]),
                "endoscope.yaw_range_rad",
            ),
            (
                "pitch_range_rad",
                arr(&[0.5, -0.5]),
                "endoscope.pitch_range_rad",
            ),
            (
                "pitch_range_rad",
                arr(&[-0.5, 1.6]),
                "endoscope.pitch_range_rad",
            ),
            // The shallowest tip (0.10 - 0.08 m) inside the 0.04 m trocar margin.
            (
                "insertion_range_m",
                arr(&[-0.08, 0.1]),
                "endoscope.insertion_range_m",
            ),
            // The deepest tip (0.10 + 0.25 m) beyond the 0.30 m shaft.
            (
                "insertion_range_m",
                arr(&[-0.05, 0.25]),
                "endoscope.insertion_range_m",
            ),
            (
                "roll_range_rad",
                arr(&[-3.5, 3.0]),
                "endoscope.roll_range_rad",
            ),
            (
                "rcm_min_distance_m",
                (-0.01).into(),
                "endoscope.rcm_min_distance_m",
            ),
            (
                "rcm_position_m",
                arr(&[0.0, 2.0, 0.0]),
                "endoscope.rcm_position_m[1]",
            ),
            (
                "yaw_velocity_limit_rad_s",
                0.0.into(),
                "endoscope.yaw_velocity_limit_rad_s",
            ),
            (
                "pitch_velocity_limit_rad_s",
                f64::INFINITY.into(),
                "endoscope.pitch_velocity_limit_rad_s",
            ),
            (
                "insertion_velocity_limit_m_s",
                (-0.05).into(),
                "endoscope.insertion_velocity_limit_m_s",
            ),
            (
                "roll_velocity_limit_rad_s",
                f64::NAN.into(),
                "endoscope.roll_velocity_limit_rad_s",
            ),
            (
                "encoder_counts_per_rev",
                0.into(),
                "endoscope.encoder_counts_per_rev",
            ),
            ("yaw_gear_ratio", 0.0.into(), "endoscope.yaw_gear_ratio"),
            (
                "pitch_gear_ratio",
                (-1.0).into(),
                "endoscope.pitch_gear_ratio",
            ),
            (
                "insertion_gear_ratio",
                0.0.into(),
                "endoscope.insertion_gear_ratio",
            ),
            (
                "insertion_screw_lead_m",
                0.0.into(),
                "endoscope.insertion_screw_lead_m",
            ),
            (
                "roll_gear_ratio",
                f64::NAN.into(),
                "endoscope.roll_gear_ratio",
            ),
        ];
        for (key, val, want) in cases {
            let e = with_table(|t| {
                section(t, "endoscope").insert(key.into(), val.clone());
            })
            .unwrap_err();
            assert_eq!(invalid_key(e), want, "{key} = {val}");
        }
    }

    #[test]
    fn registration_values_are_checked() {
        let e = with_table(|t| {
            let r = section(t, "registration");
            let v = nested(r, "instrument_base_rpy_rad", 1, 2, 90.0);
            r.insert("instrument_base_rpy_rad".into(), v);
        })
        .unwrap_err();
        assert_eq!(invalid_key(e), "registration.instrument_base_rpy_rad[1][2]");
        let e = with_table(|t| {
            let r = section(t, "registration");
            let v = nested(r, "instrument_base_position_m", 0, 1, f64::NAN);
            r.insert("instrument_base_position_m".into(), v);
        })
        .unwrap_err();
        assert_eq!(
            invalid_key(e),
            "registration.instrument_base_position_m[0][1]"
        );
        // Millimetres typed as metres.
        let e = with_table(|t| {
            section(t, "registration")
                .insert("endoscope_base_position_m".into(), arr(&[-100.0, 0.0, 0.0]));
        })
        .unwrap_err();
        assert_eq!(invalid_key(e), "registration.endoscope_base_position_m[0]");
        let e = with_table(|t| {
            section(t, "registration")
                .insert("endoscope_base_rpy_rad".into(), arr(&[60.0, 0.0, 0.0]));
        })
        .unwrap_err();
        assert_eq!(invalid_key(e), "registration.endoscope_base_rpy_rad[0]");
    }

    #[test]
    fn camera_control_values_are_checked() {
        let cases: Vec<(&str, toml::Value, &str)> = vec![
            (
                "pan_scale_rad_per_m",
                0.0.into(),
                "camera_control.pan_scale_rad_per_m",
            ),
            (
                "pan_scale_rad_per_m",
                50.0.into(),
                "camera_control.pan_scale_rad_per_m",
            ),
            (
                "zoom_scale_m_per_m",
                (-0.5).into(),
                "camera_control.zoom_scale_m_per_m",
            ),
            (
                "roll_scale_rad_per_rad",
                f64::NAN.into(),
                "camera_control.roll_scale_rad_per_rad",
            ),
            (
                "min_hand_separation_m",
                0.0.into(),
                "camera_control.min_hand_separation_m",
            ),
            (
                "min_hand_separation_m",
                2.0.into(),
                "camera_control.min_hand_separation_m",
            ),
            (
                "view_point_distance_m",
                (-0.01).into(),
                "camera_control.view_point_distance_m",
            ),
            (
                "view_point_distance_m",
                80.0.into(),
                "camera_control.view_point_distance_m",
            ),
        ];
        for (key, val, want) in cases {
            let e = with_table(|t| {
                section(t, "camera_control").insert(key.into(), val.clone());
            })
            .unwrap_err();
            assert_eq!(invalid_key(e), want, "{key} = {val}");
        }
        let e = with_table(|t| {
            let c = section(t, "camera_control");
            let v = nested(c, "master_base_in_monitor_m", 1, 0, f64::INFINITY);
            c.insert("master_base_in_monitor_m".into(), v);
        })
        .unwrap_err();
        assert_eq!(
            invalid_key(e),
            "camera_control.master_base_in_monitor_m[1][0]"
        );
    }

    #[test]
    fn new_sections_refuse_unknown_and_missing_keys() {
        let e = with_table(|t| {
            section(t, "endoscope").insert("scope_lenght_m".into(), 0.1.into());
        })
        .unwrap_err();
        assert!(
            matches!(&e, ConfigError::Parse { message, .. } if message.contains("scope_lenght_m")),
            "{e}"
        );
        let e = with_table(|t| {
            section(t, "camera_control").remove("pan_scale_rad_per_m");
        })
        .unwrap_err();
        assert!(
            matches!(&e, ConfigError::Parse { message, .. } if message.contains("pan_scale_rad_per_m")),
            "{e}"
        );
        let e = with_table(|t| {
            t.remove("registration");
        })
        .unwrap_err();
        assert!(
            matches!(&e, ConfigError::Parse { message, .. } if message.contains("registration")),
            "{e}"
        );
    }

    #[test]
    fn endoscope_limits_in_joint_order() {
        let e = Config::default_description().unwrap().endoscope;
        let (lo, hi) = (e.q_min(), e.q_max());
        assert_eq!(
            lo,
            [
                e.yaw_range_rad[0],
                e.pitch_range_rad[0],
                e.insertion_range_m[0],
                e.roll_range_rad[0]
            ]
        );
        assert_eq!(hi[2], e.insertion_range_m[1]);
        assert_eq!(e.velocity_limits()[2], e.insertion_velocity_limit_m_s);
        let v = Config::default_description().unwrap().to_paper_json();
        assert!(v["endoscope"]["scope_length_m"].is_f64());
        assert_eq!(
            v["registration"]["instrument_base_rpy_rad"]
                .as_array()
                .unwrap()
                .len(),
            2
        );
        assert!(v["camera_control"]["pan_scale_rad_per_m"].is_f64());
    }

    #[test]
    fn paper_json_has_the_symbols() {
        let v = Config::default_description().unwrap().to_paper_json();
        assert!(v["slave"]["l4"].is_f64());
        assert_eq!(v["tendon"]["r"].as_array().unwrap().len(), 9);
        assert_eq!(v["limits"]["q_min"].as_array().unwrap().len(), 6);
    }
}
