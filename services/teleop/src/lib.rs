//! Teleoperation mapping: the intuitive control of eqs. 25-26 with motion scaling, the clutch,
//! engagement without jumps, the open-and-close algorithm for the grip, and an optional tremor
//! low-pass filter on the master motion. [`stability`] holds the two-port analysis (eqs. 28-37)
//! used to refuse a motion scale that would make the loop potentially unstable. [`camera`] holds
//! the per-cycle R_ES from the registration and the endoscope joints, and the camera-control
//! mode mapping.
//!
//! Eq. 26, per arm i (E endoscope, S slave base, D monitor, M master base, H handle, T tool):
//! `R_ST = R_ES^-1 R_DM R_MH` and `P_ST,i = P_ST,i-1 + Kp l R_ES^-1 R_DM dP_MH,i`, with R_ES,i
//! computed every cycle from the endoscope's measured joints and the registration
//! ([`camera::CameraFrames::maps`]); without a valid, fresh measurement the engaged arms are
//! suspended (target held, no eq. 26 step with an unknown R_ES) and re-anchor when it returns.
//!
//! The endoscope's joint target is published every cycle ([`TargetSample::endoscope`]): the
//! measured joints before the first engagement and while motion is not permitted, held
//! otherwise, and moved by both hands in the camera-control mode ([`mode::CAMERA`], see
//! [`camera::CameraControl`]). In that mode both instrument arms are suspended (targets
//! frozen); leaving it re-anchors them as at a clutch release (no jump) with the new R_ES, so
//! instrument motion is intuitive in the new view. A clutch press or an invalid master in the
//! mode holds the camera; it follows again from the hands' new references.
//!
//! Engagement rules (what a surgeon expects):
//! * the slave follows only when the arm is *engaged*: valid master data, clutch released, no
//!   console clutch, motion permitted by the watchdog, and the slave's pose known from feedback;
//! * engaging needs an operator action: a clutch release seen while everything else is ready.
//!   After start, an e-stop, a reset or a lost permit, nothing re-engages by itself;
//! * a watchdog **hold** (`SafetySample::hold`: permit withdrawn by a transient, not latched)
//!   only *suspends* an engaged arm ([`Engage::Suspended`]): the target stays where it is (the
//!   drives are halted there) and the arm stays engaged for the operator. When the permit
//!   returns in the same generation it resumes with no jump and no replay of the master motion
//!   made during the hold: in `relative` mode it re-anchors as at a clutch release (master
//!   reference and orientation offset captured again, the first increment is zero); in
//!   `absolute` mode it waits for the alignment gate, as at engagement;
//! * at engagement the master position reference is captured (the first increment is zero);
//!   in `relative` mode the orientation offset is captured too; in `absolute` mode the arm engages
//!   only when the master orientation is within tolerance of the slave's, and the remaining
//!   offset is blended out over [`ABSOLUTE_BLEND_S`] so the slave never jumps;
//! * a change of motion scale changes only future increments (no jump);
//! * the other run-time parameters come from the operator consoles through the watchdog's
//!   [`SafetySample`] ([`microhand_types::sample::param`] bits) and never make the slave jump: a
//!   new grip amplitude is reached at [`GRIP_AMPLITUDE_RATE_PER_S`]; a new tremor cutoff
//!   restarts the filter from its current output (switching it off re-captures the master
//!   reference, so the filter's lag is not added as a step); an orientation-mode change is
//!   refused while an arm is engaged or aligning (the watchdog refuses such a command; if one
//!   arrives in the cycle an arm engages, it is reported and applied at the next disengagement).
//!
//! ```
//! use microhand_teleop::Teleop;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let t = Teleop::new(&cfg).unwrap();
//! assert_eq!(t.motion_scale(), cfg.teleop.motion_scale);
//! ```

pub mod camera;
pub mod service;
pub mod stability;

use microhand_types::config::{Config, OrientationMode};
use microhand_types::sample::{
    ARMS, ENDOSCOPE_DRIVES, EndoscopeJoints, MasterSample, Pose, SafetySample, SideSeen, TargetArm,
    TargetSample, flags, mode, orientation, param, stage,
};
use microhand_types::screw::{rotation_angle, rpy};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// Time over which an absolute-mode residual orientation offset is blended out, s.
pub const ABSOLUTE_BLEND_S: f64 = 0.5;

/// Fastest change of the grip amplitude factor in force after a run-time change, per second:
/// with the master grip at most 80 deg (1.4 rad), the jaw moves at most 1.4 rad/s because of it,
/// well under `slave_ik.grip_velocity_limit_rad_s`.
pub const GRIP_AMPLITUDE_RATE_PER_S: f64 = 1.0;

/// Errors of the teleop mapping. Reaction: the arm holds its last target (no motion).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TeleopError {
    /// A run-time motion scale outside the configured range (refused, the old scale stays).
    #[error("motion scale {kp} is outside the accepted range {min}..{max}")]
    ScaleOutOfRange {
        /// Requested.
        kp: f64,
        /// Minimum.
        min: f64,
        /// Maximum.
        max: f64,
    },
    /// A motion scale that breaks Llewellyn's criterion with the configured dynamics and delay
    /// (checked at start with the analysis's details).
    #[error(transparent)]
    Unstable(#[from] stability::StabilityError),
    /// A run-time motion scale above the largest absolutely stable one (computed once at start:
    /// the criterion is monotone in Kp, so a request is a comparison).
    #[error("motion scale {kp} breaks Llewellyn's criterion: the largest stable scale is {max:.4}")]
    AboveStableScale {
        /// Requested.
        kp: f64,
        /// The largest stable scale.
        max: f64,
    },
    /// The master pose in the sample is not finite (rejected, the arm holds).
    #[error("master pose is not finite")]
    NonFinite,
    /// A run-time grip amplitude factor outside `teleop.grip_amplitude_range` (refused, the old
    /// factor stays).
    #[error("grip amplitude {value} is outside the accepted range {min}..{max}")]
    GripOutOfRange {
        /// Requested.
        value: f64,
        /// Minimum.
        min: f64,
        /// Maximum.
        max: f64,
    },
    /// A run-time tremor cutoff neither 0 (off) nor within `teleop.tremor_filter_cutoff_range_hz`
    /// (refused, the old cutoff stays).
    #[error("tremor cutoff {hz} Hz is neither 0 (off) nor within {min}..{max} Hz")]
    TremorOutOfRange {
        /// Requested, Hz.
        hz: f64,
        /// Minimum, Hz.
        min: f64,
        /// Maximum, Hz.
        max: f64,
    },
    /// An orientation-mode change while an arm is engaged or aligning (refused now; the shell's
    /// request is applied at the next disengagement, see the module docs).
    #[error("orientation mode changes only while no arm is engaged")]
    OrientationWhileEngaged,
    /// No valid, fresh measurement of the endoscope's joints this cycle (feedback stale, a
    /// drive not answering, or not decodable): R_ES is unknown. Reaction: the engaged arms are
    /// suspended (targets held) and the camera holds; both re-anchor when it returns.
    #[error("endoscope joints not measured this cycle: R_ES unknown")]
    EndoscopeUnmeasured,
    /// The endoscope frames or the camera-control step refused (see [`camera::CameraError`]).
    /// Reaction: as the variant says (hold, no jump).
    #[error(transparent)]
    Camera(#[from] camera::CameraError),
}

impl TeleopError {
    /// Error code for the sample's `error` field.
    pub fn code(&self) -> u32 {
        match self {
            Self::ScaleOutOfRange { .. } => 301,
            Self::Unstable(_) | Self::AboveStableScale { .. } => 302,
            Self::NonFinite => 303,
            Self::GripOutOfRange { .. } => 304,
            Self::TremorOutOfRange { .. } => 305,
            Self::OrientationWhileEngaged => 306,
            Self::EndoscopeUnmeasured => 307,
            Self::Camera(e) => e.code(),
        }
    }
}

/// Second-order Butterworth low-pass (bilinear transform), one per coordinate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowPass {
    b: [f64; 3],
    a: [f64; 2],
    x: [f64; 2],
    y: [f64; 2],
}

impl LowPass {
    /// A filter with `cutoff_hz` at sample rate `fs_hz` (cutoff below Nyquist; checked by config).
    pub fn new(cutoff_hz: f64, fs_hz: f64) -> Self {
        let k = (core::f64::consts::PI * cutoff_hz / fs_hz).tan();
        let q = core::f64::consts::FRAC_1_SQRT_2;
        let norm = 1.0 / (1.0 + k / q + k * k);
        let b0 = k * k * norm;
        Self {
            b: [b0, 2.0 * b0, b0],
            a: [2.0 * (k * k - 1.0) * norm, (1.0 - k / q + k * k) * norm],
            x: [0.0; 2],
            y: [0.0; 2],
        }
    }

    /// Sets the filter to steady state at `v` (no transient on engagement).
    pub fn reset(&mut self, v: f64) {
        self.x = [v; 2];
        self.y = [v; 2];
    }

    /// Filters one sample.
    pub fn step(&mut self, v: f64) -> f64 {
        let y = self.b[0] * v + self.b[1] * self.x[0] + self.b[2] * self.x[1]
            - self.a[0] * self.y[0]
            - self.a[1] * self.y[1];
        self.x = [v, self.x[0]];
        self.y = [y, self.y[0]];
        y
    }
}

/// Engagement state of one arm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Engage {
    /// Slave pose unknown (no feedback yet): nothing is published for this arm.
    Uninitialised,
    /// Holding; waits for a clutch press (to arm) then a release (to engage).
    Holding {
        /// The clutch was seen pressed (or the master invalid) since the hold began, so the next
        /// release is an operator action.
        armed: bool,
    },
    /// Absolute mode: released, waiting for the master orientation to align.
    Aligning,
    /// Following the master.
    Engaged,
    /// Engaged (or aligning) when a watchdog hold withdrew the permit: the target is held; on
    /// resume the arm re-anchors (relative) or aligns (absolute) without operator action.
    Suspended,
}

#[derive(Debug, Clone, Copy)]
struct Arm {
    map: Matrix3<f64>,
    state: Engage,
    target: Pose,
    last_master_p: Vector3<f64>,
    r_offset: Matrix3<f64>,
    blend_from: UnitQuaternion<f64>,
    blend_left_s: f64,
    filter: [LowPass; 3],
    grip_rad: f64,
    /// The tremor filter changed: re-anchor the filter (or the reference) at the next step.
    recapture: bool,
}

/// The pure teleop mapping stage.
#[derive(Debug, Clone)]
pub struct Teleop {
    arms: [Arm; ARMS],
    kp: f64,
    kp_range: [f64; 2],
    mode: OrientationMode,
    tolerance_rad: f64,
    grip_amplitude: f64,
    grip_amplitude_target: f64,
    grip_amplitude_range: [f64; 2],
    grip_range: [f64; 2],
    filtering: bool,
    cutoff_hz: f64,
    cutoff_range_hz: [f64; 2],
    fs_hz: f64,
    pending_mode: Option<OrientationMode>,
    last_request: Requests,
    dt_s: f64,
    /// The largest absolutely stable motion scale, computed at construction.
    max_stable_kp: f64,
    generation: Option<u32>,
    last_console_scale: f64,
    resync: bool,
    /// R_ES per cycle from the endoscope's joints and the registration.
    frames: camera::CameraFrames,
    /// The camera-control mapping (active in [`mode::CAMERA`]).
    camera: camera::CameraControl,
    /// The endoscope's joint target; `None` until first measured.
    endoscope: Option<[f64; ENDOSCOPE_DRIVES]>,
    /// The camera-control mode was in force at the last step.
    camera_mode: bool,
}

/// The operator's parameter requests last seen in a [`SafetySample`] (a request is acted on
/// once, when it changes).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Requests {
    grip_amplitude: Option<f64>,
    tremor_cutoff_hz: Option<f64>,
    orientation: Option<u8>,
}

/// What happened in a step that the shell should log (state changes only, no allocation).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Events {
    /// Arms that engaged this step.
    pub engaged: [bool; ARMS],
    /// Arms that disengaged this step.
    pub disengaged: [bool; ARMS],
    /// Arms suspended by a watchdog hold this step.
    pub suspended: [bool; ARMS],
    /// Arms that resumed after a hold this step (re-anchored, or aligning in absolute mode).
    pub resumed: [bool; ARMS],
    /// A run-time scale request and its outcome.
    pub scale_change: Option<(f64, Result<(), TeleopErrorKind>)>,
    /// A run-time grip amplitude request and its outcome.
    pub grip_change: Option<(f64, Result<(), TeleopErrorKind>)>,
    /// A run-time tremor cutoff request (Hz, 0 = off) and its outcome.
    pub tremor_change: Option<(f64, Result<(), TeleopErrorKind>)>,
    /// An orientation-mode request and its outcome (`Err(Engaged)`: applied at the next
    /// disengagement, reported again with `Ok` then).
    pub orientation_change: Option<(OrientationMode, Result<(), TeleopErrorKind>)>,
    /// The camera-control mode started (`Some(true)`) or ended (`Some(false)`) this step.
    pub camera: Option<bool>,
    /// Error code of the endoscope this step (0 = none): R_ES unknown or a camera step refused.
    pub endoscope_error: u32,
}

/// Copyable kind of a refused run-time parameter, for [`Events`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TeleopErrorKind {
    /// Outside the range.
    OutOfRange,
    /// Breaks the stability criterion.
    Unstable,
    /// An arm is engaged (orientation mode).
    Engaged,
}

impl TeleopErrorKind {
    fn of(e: &TeleopError) -> Self {
        match e {
            TeleopError::Unstable(_) => Self::Unstable,
            TeleopError::OrientationWhileEngaged => Self::Engaged,
            _ => Self::OutOfRange,
        }
    }
}

impl Teleop {
    /// A mapping for the configured frames, scale and mode. Refuses a start scale that breaks
    /// the stability criterion.
    pub fn new(cfg: &Config) -> Result<Self, TeleopError> {
        let t = &cfg.teleop;
        stability::check_motion_scale(&cfg.stability, t.motion_scale)?;
        let max_stable_kp = stability::max_stable_scale(&cfg.stability);
        let fs = 1e6 / f64::from(cfg.pipeline.cycle_period_us);
        let lp = LowPass::new(t.tremor_filter_cutoff_hz.max(1e-3), fs);
        let arm = |i: usize| Arm {
            // R_ES^-1 R_DM (eq. 26), set every cycle from the endoscope's measured joints; no
            // arm follows before the first measurement (EndoscopeUnmeasured suspends them).
            map: rpy(t.monitor_from_master_rpy_rad[i]),
            state: Engage::Uninitialised,
            target: Pose::IDENTITY,
            last_master_p: Vector3::zeros(),
            r_offset: Matrix3::identity(),
            blend_from: UnitQuaternion::identity(),
            blend_left_s: 0.0,
            filter: [lp; 3],
            grip_rad: 0.0,
            recapture: false,
        };
        Ok(Self {
            arms: [arm(0), arm(1)],
            kp: t.motion_scale,
            kp_range: t.motion_scale_range,
            mode: t.orientation_mode,
            tolerance_rad: t.engage_orientation_tolerance_rad,
            grip_amplitude: t.grip_amplitude,
            grip_amplitude_target: t.grip_amplitude,
            grip_amplitude_range: t.grip_amplitude_range,
            grip_range: [cfg.limits.grip_min_rad, cfg.limits.grip_max_rad],
            filtering: t.tremor_filter_cutoff_hz > 0.0,
            cutoff_hz: t.tremor_filter_cutoff_hz,
            cutoff_range_hz: t.tremor_filter_cutoff_range_hz,
            fs_hz: fs,
            pending_mode: None,
            last_request: Requests::default(),
            dt_s: 1.0 / fs,
            max_stable_kp,
            generation: None,
            last_console_scale: 0.0,
            resync: true,
            frames: camera::CameraFrames::new(cfg),
            camera: camera::CameraControl::new(cfg),
            endoscope: None,
            camera_mode: false,
        })
    }

    /// The endoscope's joint target ([q1 rad, q2 rad, q3 m, q4 rad]); `None` until measured.
    pub fn endoscope_target(&self) -> Option<[f64; ENDOSCOPE_DRIVES]> {
        self.endoscope
    }

    /// Whether the camera-control mapping is following the hands.
    pub fn camera_active(&self) -> bool {
        self.camera.is_active()
    }

    /// The motion scale Kp in force.
    pub fn motion_scale(&self) -> f64 {
        self.kp
    }

    /// The largest absolutely stable motion scale (Llewellyn's criterion, eqs. 28-34).
    pub fn max_stable_scale(&self) -> f64 {
        self.max_stable_kp
    }

    /// Engagement state of `arm`.
    pub fn state(&self, arm: usize) -> Engage {
        self.arms[arm.min(ARMS - 1)].state
    }

    /// Sets the slave's measured pose and grip (from drive feedback) as the held target: always
    /// before the first engagement, and while motion is not permitted (the drives were stopped
    /// and are re-enabled at their actual position). Ignored otherwise: while the clutch is held
    /// the drives keep the last commanded target.
    pub fn observe_slave(&mut self, arm: usize, pose: &Pose, grip_rad: f64) {
        let a = &mut self.arms[arm.min(ARMS - 1)];
        if !pose.is_finite() || !grip_rad.is_finite() {
            return;
        }
        match a.state {
            Engage::Uninitialised => {
                a.target = *pose;
                a.grip_rad = grip_rad;
                a.state = Engage::Holding { armed: false };
            }
            Engage::Holding { .. } | Engage::Aligning if self.resync => {
                a.target = *pose;
                a.grip_rad = grip_rad;
            }
            _ => {}
        }
    }

    /// Requests a new motion scale (console `scale K` or configuration). Refused outside the
    /// range or when it breaks Llewellyn's criterion; the old scale then stays.
    pub fn set_motion_scale(&mut self, kp: f64) -> Result<(), TeleopError> {
        if !(kp.is_finite() && kp >= self.kp_range[0] && kp <= self.kp_range[1]) {
            return Err(TeleopError::ScaleOutOfRange {
                kp,
                min: self.kp_range[0],
                max: self.kp_range[1],
            });
        }
        if kp > self.max_stable_kp {
            return Err(TeleopError::AboveStableScale {
                kp,
                max: self.max_stable_kp,
            });
        }
        self.kp = kp;
        Ok(())
    }

    /// The grip amplitude factor in force (it moves towards a new request at
    /// [`GRIP_AMPLITUDE_RATE_PER_S`]).
    pub fn grip_amplitude(&self) -> f64 {
        self.grip_amplitude
    }

    /// The tremor filter cutoff in force, Hz (0 = off).
    pub fn tremor_cutoff_hz(&self) -> f64 {
        self.cutoff_hz
    }

    /// The orientation engage mode in force.
    pub fn orientation_mode(&self) -> OrientationMode {
        self.mode
    }

    /// Requests a new open-and-close amplitude factor. Refused outside
    /// `teleop.grip_amplitude_range` (the old factor stays); accepted, the factor in force moves
    /// to it at [`GRIP_AMPLITUDE_RATE_PER_S`], so the jaw never jumps.
    pub fn set_grip_amplitude(&mut self, value: f64) -> Result<(), TeleopError> {
        let [min, max] = self.grip_amplitude_range;
        if !(value.is_finite() && value >= min && value <= max) {
            return Err(TeleopError::GripOutOfRange { value, min, max });
        }
        self.grip_amplitude_target = value;
        Ok(())
    }

    /// Requests a new tremor filter cutoff, Hz (0 = off). Refused unless 0 or within
    /// `teleop.tremor_filter_cutoff_range_hz`. The filter restarts from its current output, so
    /// the slave does not jump (see the module docs).
    pub fn set_tremor_cutoff(&mut self, hz: f64) -> Result<(), TeleopError> {
        let [min, max] = self.cutoff_range_hz;
        if !(hz == 0.0 || (hz.is_finite() && hz >= min && hz <= max)) {
            return Err(TeleopError::TremorOutOfRange { hz, min, max });
        }
        if hz == self.cutoff_hz {
            return Ok(());
        }
        let lp = LowPass::new(hz.max(1e-3), self.fs_hz);
        for a in &mut self.arms {
            // The state is re-anchored at the next step (Arm::recapture).
            a.filter = [lp; 3];
            a.recapture = true;
        }
        self.cutoff_hz = hz;
        self.filtering = hz > 0.0;
        Ok(())
    }

    /// Sets the orientation engage mode. Refused while an arm is engaged or aligning: the
    /// mode decides how the orientation is captured at engagement, so it may change only
    /// between engagements.
    pub fn set_orientation_mode(&mut self, mode: OrientationMode) -> Result<(), TeleopError> {
        if self
            .arms
            .iter()
            .any(|a| matches!(a.state, Engage::Engaged | Engage::Aligning))
        {
            return Err(TeleopError::OrientationWhileEngaged);
        }
        self.mode = mode;
        Ok(())
    }

    /// Acts on the operator's parameter requests of the safety sample (each once, when it
    /// changes) and on a deferred orientation change.
    fn apply_requests(&mut self, s: &SafetySample, ev: &mut Events) {
        let req = Requests {
            grip_amplitude: (s.params & param::GRIP_AMPLITUDE != 0).then_some(s.grip_amplitude),
            tremor_cutoff_hz: (s.params & param::TREMOR_CUTOFF != 0).then_some(s.tremor_cutoff_hz),
            orientation: (s.params & param::ORIENTATION != 0).then_some(s.orientation_mode),
        };
        let last = self.last_request;
        // A request whose bit is cleared (a restarted watchdog) keeps the value in force.
        if let Some(v) = req.grip_amplitude
            && last.grip_amplitude != Some(v)
        {
            let r = self.set_grip_amplitude(v);
            ev.grip_change = Some((v, r.map_err(|e| TeleopErrorKind::of(&e))));
        }
        if let Some(v) = req.tremor_cutoff_hz
            && last.tremor_cutoff_hz != Some(v)
        {
            let r = self.set_tremor_cutoff(v);
            ev.tremor_change = Some((v, r.map_err(|e| TeleopErrorKind::of(&e))));
        }
        if let Some(v) = req.orientation
            && last.orientation != Some(v)
        {
            let m = if v == orientation::ABSOLUTE {
                OrientationMode::Absolute
            } else {
                OrientationMode::Relative
            };
            let r = self.set_orientation_mode(m);
            self.pending_mode = r.is_err().then_some(m);
            ev.orientation_change = Some((m, r.map_err(|e| TeleopErrorKind::of(&e))));
        }
        self.last_request = req;
    }

    fn disengage(a: &mut Arm, armed: bool, ev: &mut bool) {
        if matches!(
            a.state,
            Engage::Engaged | Engage::Aligning | Engage::Suspended
        ) {
            *ev = matches!(a.state, Engage::Engaged | Engage::Suspended);
        }
        if a.state != Engage::Uninitialised {
            a.state = Engage::Holding { armed };
        }
    }

    /// One cycle: master sample, the latest safety state and the endoscope's joints measured
    /// this cycle (`None`: stale or invalid feedback) in, slave and endoscope targets out.
    pub fn step(
        &mut self,
        master: &MasterSample,
        safety: Option<&SafetySample>,
        endoscope: Option<&[f64; ENDOSCOPE_DRIVES]>,
        now_ns: u64,
    ) -> (TargetSample, Events) {
        let mut ev = Events::default();
        let permitted = safety.is_some_and(|s| s.motion_permitted == 1);
        // Camera-control mode: only with motion permitted (a hold or latch wins).
        let camera_mode = permitted && safety.is_some_and(|s| s.mode == mode::CAMERA);
        // eq. 26's R_ES^-1 R_DM of both arms from the measured endoscope joints.
        let maps = endoscope
            .ok_or(TeleopError::EndoscopeUnmeasured)
            .and_then(|q| self.frames.maps(q).map_err(TeleopError::from));
        let map_error = match maps {
            Ok(m) => {
                for (a, map) in self.arms.iter_mut().zip(m) {
                    a.map = map;
                }
                0
            }
            Err(e) => e.code(),
        };
        // A hold (transient, not latched): engaged arms are suspended, not disengaged.
        let hold = safety.is_some_and(|s| s.hold == 1 && s.estop_latched == 0);
        let console_clutch = safety.is_some_and(|s| s.console_clutch == 1);
        // A new watchdog generation (reset) requires a fresh engagement by the operator.
        let gen_changed = match (safety, self.generation) {
            (Some(s), Some(g)) => s.generation != g,
            _ => false,
        };
        if let Some(s) = safety {
            self.generation = Some(s.generation);
            if s.motion_scale > 0.0 && s.motion_scale != self.last_console_scale {
                self.last_console_scale = s.motion_scale;
                let r = self.set_motion_scale(s.motion_scale).map_err(|e| match e {
                    TeleopError::Unstable(_) | TeleopError::AboveStableScale { .. } => {
                        TeleopErrorKind::Unstable
                    }
                    _ => TeleopErrorKind::OutOfRange,
                });
                ev.scale_change = Some((s.motion_scale, r));
            }
            self.apply_requests(s, &mut ev);
        }
        if let Some(m) = self.pending_mode
            && self.set_orientation_mode(m).is_ok()
        {
            self.pending_mode = None;
            ev.orientation_change = Some((m, Ok(())));
        }
        // The amplitude in force moves towards the request without a jump.
        let step = GRIP_AMPLITUDE_RATE_PER_S * self.dt_s;
        self.grip_amplitude +=
            (self.grip_amplitude_target - self.grip_amplitude).clamp(-step, step);
        // While suspended the drives are halted at the held target: no resync to the feedback.
        self.resync = !permitted && !hold;
        let mut out = TargetSample {
            header: master.header,
            arms: [TargetArm::default(); ARMS],
            motion_scale: self.kp,
            endoscope: EndoscopeJoints::default(),
            // Filled by the stage, which knows the side inputs it read.
            side: SideSeen::default(),
        };
        // The instruments stand still in camera mode and without R_ES: suspended as in a hold.
        let suspend = hold || (permitted && (camera_mode || map_error != 0));
        for i in 0..ARMS {
            let m = &master.arms[i];
            let kp = self.kp;
            let a = &mut self.arms[i];
            if a.state == Engage::Uninitialised {
                continue;
            }
            let was_engaged = a.state == Engage::Engaged;
            let valid = m.flags & flags::VALID != 0 && m.pose.is_finite() && m.grip_rad.is_finite();
            let clutch = m.flags & flags::CLUTCH != 0 || console_clutch;
            let mut extra = if camera_mode { flags::CAMERA } else { 0 };
            if suspend && valid && !gen_changed {
                if clutch {
                    // The operator clutches during the hold: as any clutch press.
                    Self::disengage(a, true, &mut ev.disengaged[i]);
                } else if matches!(a.state, Engage::Engaged | Engage::Aligning) {
                    ev.suspended[i] = a.state == Engage::Engaged;
                    a.state = Engage::Suspended;
                }
                // A holding arm stays as it is (armed or not).
                if a.state == Engage::Suspended {
                    extra |= if hold {
                        flags::NOT_PERMITTED
                    } else if camera_mode {
                        0
                    } else {
                        flags::HOLD
                    };
                }
            } else if !valid || !permitted || gen_changed {
                // Not following. Invalid master data or a permit loss arms the next release only
                // if the clutch is seen pressed afterwards (the operator must act).
                Self::disengage(a, false, &mut ev.disengaged[i]);
                if !valid {
                    extra |= flags::HOLD;
                }
            } else if clutch {
                Self::disengage(a, true, &mut ev.disengaged[i]);
            } else {
                // Ready, clutch released.
                let r_map = a.map * m.pose.rotation();
                let resuming = a.state == Engage::Suspended;
                if resuming {
                    ev.resumed[i] = true;
                }
                if a.state == (Engage::Holding { armed: true }) || resuming {
                    a.state = match self.mode {
                        OrientationMode::Relative => Engage::Engaged,
                        OrientationMode::Absolute => Engage::Aligning,
                    };
                }
                if a.state == Engage::Aligning {
                    let err = rotation_angle(&(r_map.transpose() * a.target.rotation()));
                    if err <= self.tolerance_rad {
                        a.state = Engage::Engaged;
                    } else {
                        extra |= flags::ALIGNING;
                    }
                }
                if a.state == Engage::Engaged && !was_engaged {
                    // Just engaged, or resumed after a hold: capture references (no jump; the
                    // master motion made meanwhile is not replayed).
                    ev.engaged[i] = !resuming;
                    a.recapture = false;
                    let p = m.pose.position();
                    for k in 0..3 {
                        a.filter[k].reset(p[k]);
                    }
                    a.last_master_p = p;
                    let r_slave = a.target.rotation();
                    match self.mode {
                        OrientationMode::Relative => {
                            a.r_offset = r_map.transpose() * r_slave;
                            a.blend_left_s = 0.0;
                        }
                        OrientationMode::Absolute => {
                            a.r_offset = Matrix3::identity();
                            a.blend_from = UnitQuaternion::from_rotation_matrix(
                                &Rotation3::from_matrix_unchecked(r_map.transpose() * r_slave),
                            );
                            a.blend_left_s = ABSOLUTE_BLEND_S;
                        }
                    }
                }
                if a.state == Engage::Engaged {
                    let raw = m.pose.position();
                    if a.recapture {
                        // The tremor filter changed while engaged: a new filter starts from
                        // the last filtered position; without a filter the reference moves to
                        // the raw position (the old filter's lag is dropped, not stepped in).
                        a.recapture = false;
                        if self.filtering {
                            for k in 0..3 {
                                a.filter[k].reset(a.last_master_p[k]);
                            }
                        } else {
                            a.last_master_p = raw;
                        }
                    }
                    let p = if self.filtering {
                        Vector3::new(
                            a.filter[0].step(raw.x),
                            a.filter[1].step(raw.y),
                            a.filter[2].step(raw.z),
                        )
                    } else {
                        raw
                    };
                    if self.filtering {
                        extra |= flags::FILTERED;
                    }
                    // eq. 26, position increment, l = 1 while engaged
                    let dp = p - a.last_master_p;
                    a.last_master_p = p;
                    let ps = a.target.position() + kp * (a.map * dp);
                    // eq. 26, orientation
                    let mut r = r_map * a.r_offset;
                    if a.blend_left_s > 0.0 {
                        a.blend_left_s = (a.blend_left_s - self.dt_s).max(0.0);
                        let w = a.blend_left_s / ABSOLUTE_BLEND_S;
                        let off = UnitQuaternion::identity().slerp(&a.blend_from, w);
                        r = r_map * off.to_rotation_matrix().into_inner();
                    }
                    a.target = Pose::from_parts(&r, &ps);
                    // Open-and-close algorithm: amplitude factor on the master grip.
                    let g = self.grip_amplitude * m.grip_rad;
                    a.grip_rad = g.clamp(self.grip_range[0], self.grip_range[1]);
                    if a.grip_rad != g {
                        extra |= flags::VELOCITY_LIMITED;
                    }
                }
            }
            // A suspended arm is still engaged for the operator (and for availability).
            let engaged = matches!(a.state, Engage::Engaged | Engage::Suspended);
            out.arms[i] = TargetArm {
                pose: a.target,
                grip_rad: a.grip_rad,
                flags: flags::VALID
                    | extra
                    | if engaged { flags::ENGAGED } else { 0 }
                    | if clutch && valid { flags::CLUTCH } else { 0 },
                error: if !valid {
                    if m.error != 0 {
                        m.error
                    } else {
                        TeleopError::NonFinite.code()
                    }
                } else if suspend && !hold && !camera_mode {
                    map_error
                } else {
                    0
                },
            };
        }
        out.endoscope =
            self.endoscope_step(master, console_clutch, camera_mode, endoscope, &mut ev);
        if map_error != 0 && ev.endoscope_error == 0 {
            ev.endoscope_error = map_error;
        }
        out.header = out.header.stamped(stage::TELEOP, now_ns);
        (out, ev)
    }

    /// The endoscope's target this cycle: the measurement while resynchronising (and the first
    /// one), held otherwise, moved by the hands in camera mode.
    fn endoscope_step(
        &mut self,
        master: &MasterSample,
        console_clutch: bool,
        camera_mode: bool,
        measured: Option<&[f64; ENDOSCOPE_DRIVES]>,
        ev: &mut Events,
    ) -> EndoscopeJoints {
        if let Some(q) = measured
            && (self.endoscope.is_none() || self.resync)
        {
            self.endoscope = Some(*q);
        }
        let Some(mut q) = self.endoscope else {
            self.camera.exit();
            return EndoscopeJoints::default();
        };
        let mut f = flags::VALID;
        let mut error = 0;
        if camera_mode {
            f |= flags::CAMERA;
            let hands_ok = master.arms.iter().all(|m| {
                m.flags & flags::VALID != 0 && m.flags & flags::CLUTCH == 0 && m.pose.is_finite()
            }) && !console_clutch;
            let hands = [
                master.arms[0].pose.position(),
                master.arms[1].pose.position(),
            ];
            if measured.is_none() {
                // Without its feedback the holder is not moved (the watchdog judges the drives).
                self.camera.exit();
                f |= flags::HOLD;
                error = TeleopError::EndoscopeUnmeasured.code();
            } else if !hands_ok {
                // Clutch or no master: the camera holds; the hands' references are captured
                // again when both are back.
                self.camera.exit();
                f |= flags::HOLD | flags::CLUTCH;
            } else if !self.camera.is_active() {
                // Enter at the held target: the first step outputs it exactly (no jump).
                if let Err(e) = self.camera.enter(&q, &hands) {
                    f |= flags::HOLD | flags::INPUT_REJECTED;
                    error = TeleopError::from(e).code();
                }
            } else {
                match self.camera.step(&hands) {
                    Ok(s) => {
                        q = s.q;
                        if s.velocity_limited {
                            f |= flags::VELOCITY_LIMITED;
                        }
                    }
                    Err(e) => {
                        f |= flags::HOLD | flags::INPUT_REJECTED;
                        error = TeleopError::from(e).code();
                    }
                }
            }
        } else {
            self.camera.exit();
        }
        self.endoscope = Some(q);
        if camera_mode != self.camera_mode {
            self.camera_mode = camera_mode;
            ev.camera = Some(camera_mode);
        }
        ev.endoscope_error = error;
        EndoscopeJoints { q, flags: f, error }
    }
}

#[cfg(test)]
mod tests;
