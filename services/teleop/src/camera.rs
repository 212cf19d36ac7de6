//! The endoscope in the teleoperation mapping: the per-cycle R_ES of eq. 26 from the
//! registration and the endoscope's measured joints ([`CameraFrames`]), and the camera-control
//! mode, in which both hands move the endoscope ([`CameraControl`]). Pure: inputs and the
//! configuration in, transforms and joint targets out; no IO, no clock, no allocation.
//!
//! # Frames
//! W is the patient-side frame of `[registration]`; S_i the base frame of instrument arm i
//! (left 0, right 1), B the endoscope holder's base, E its camera frame (x image right, y image
//! down, z the viewing direction; `microhand_slave_ik::endoscope`). Eq. 25 identifies the
//! camera frame E with the monitor frame D (the monitor shows the image unrotated), so D is
//! x right, y down, z into the screen. Then
//!
//! ```text
//!   g_ES,i = (g_WB g_BE(q))^-1 g_WS,i        the slave base S_i seen from the camera
//!   eq. 26:  P_ST,i = P_ST,i-1 + Kp l R_ES,i^-1 R_DM,i dP_MH,i
//! ```
//!
//! so a hand motion to the right on the monitor moves the instrument tip to the right in the
//! image, whatever the endoscope's pose ([`CameraFrames::map`] gives R_ES^-1 R_DM per cycle).
//!
//! # Camera-control mode
//! Both instrument arms hold (the integration disengages them). The hands hold the scene, as
//! on the clinical systems: the camera moves so that the *image content* follows the hands.
//!
//! ```text
//!   on the monitor (D = E)          hands                   camera (about the RCM)
//!   +----> x                        both left   (dm_x < 0)  turns right: w += -k_pan dm_x y_E
//!   |   content follows the hands   both down   (dm_y > 0)  turns up:    w += +k_pan dm_y x_E
//!   v y                             apart       (d|v| > 0)  inserts:     dq3 = k_zoom d|v|
//!                                   line turns clockwise    rolls counter-clockwise about
//!                                   on screen   (dbeta > 0) the view point:
//!                                                           w += -k_roll dbeta a_E / cos(delta)
//! ```
//!
//! with m the hands' midpoint and v = right - left hand, both in D projected on the monitor
//! plane (x, y), beta = atan2(v_y, v_x). A camera turning right by a makes the scene turn left
//! by a in the image, so content moves with the hands. Each cycle the camera orientation is
//! turned by exp(w) in its own frame (w in E) and the insertion changed by dq3; the view IK
//! (`EndoscopeKinematics::view_ik`) gives the joints. Every joint but q3 turns about the RCM, so
//! each such step is a rigid rotation of the scope about the RCM, which it keeps by construction.
//! The camera turns about the RCM, not about its lens, so a pan also translates the view (in the
//! same image direction: the content moves further, never the other way). Zoom moves the tip
//! along the shaft (with an oblique scope the content also slides along the image's y axis,
//! toward the bottom when zooming in).
//!
//! Roll. An oblique scope cannot turn about its own optical axis while its shaft stays in the
//! RCM: a roll of the scope about its shaft (q4) sweeps the view around a cone, a rotation about
//! the optical axis through the RCM swings the lens sideways. The image rolls instead about the
//! *view point* V, on the optical axis `camera_control.view_point_distance_m` (w) beyond the
//! lens: the rotation axis a_E is the line from the RCM through V, a_E = unit(D s_E + w z_E) in E
//! (D = L + q3, s_E the shaft seen from the camera). V stays at the image centre. A turn by t
//! about a_E turns the image about V by t cos(delta) to first order (delta the angle between a_E
//! and the optical axis, cos(delta) = a_E . z_E >= cos 70 deg; 17 deg for the default 30 deg
//! scope at q3 = 0), so the camera turns by k_roll dbeta / cos(delta): the image turns with the
//! hands (exactly with a 0 deg scope, where a_E = z_E and only q4 moves). w = 0 gives the plain
//! roll of the scope about its shaft.
//!
//! No jump: at entry the hands' references are captured and the output starts at the measured
//! joints; only increments move the camera. A step faster than the joint velocity limits is
//! scaled down as a whole (direction kept) and the rest is dropped: the camera never runs on
//! after the hands stop. A refused step (joint limit, hands too close, bad input) holds the last
//! target and drops that cycle's increment, so reversing the hands moves the camera at once.
//!
//! ```
//! use microhand_teleop::camera::{CameraControl, CameraFrames};
//! use nalgebra::Vector3;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! // With the default registration the camera at q = 0 sees the slave frames as the constant
//! // default of eq. 26 (R_ES = I).
//! let frames = CameraFrames::new(&cfg);
//! let r_es = frames.r_es(&[0.0; 4], 0).unwrap();
//! assert!((r_es - nalgebra::Matrix3::identity()).amax() < 1e-12);
//! // Camera control: enter at the measured joints, then the hands move apart: zoom in.
//! let mut cc = CameraControl::new(&cfg);
//! let hands = [Vector3::new(0.2, -0.25, 0.0), Vector3::new(0.2, -0.25, 0.0)];
//! cc.enter(&[0.0; 4], &hands).unwrap();
//! let apart = [hands[0] - Vector3::x() * 1e-3, hands[1] + Vector3::x() * 1e-3];
//! let step = cc.step(&apart).unwrap();
//! assert!(step.q[2] > 0.0);
//! ```

use microhand_slave_ik::endoscope::{EndoscopeError, EndoscopeKinematics};
use microhand_types::config::Config;
use microhand_types::sample::ARMS;
use microhand_types::screw::{Rigid, rpy};
use nalgebra::{Matrix3, Rotation3, Vector3};

/// Errors of the endoscope frames and of the camera-control mapping.
///
/// Safety reaction, every variant: no new endoscope target this cycle (the holder keeps its last
/// target); for [`CameraFrames`], the instrument arms keep their last target (no eq. 26 step
/// with an unknown R_ES).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum CameraError {
    /// A hand position or an endoscope joint is NaN or infinite. Reaction: hold; in camera
    /// control the hand references are captured again at the next valid sample (no jump).
    #[error("camera input is not finite")]
    NonFinite,
    /// [`CameraControl::step`] outside the camera-control mode. Reaction: hold.
    #[error("camera control is not active")]
    NotActive,
    /// The hands are `separation_m` apart on the monitor plane, closer than
    /// `camera_control.min_hand_separation_m`: the line between them defines no roll.
    /// Reaction: hold; the references are captured again once they are apart.
    #[error("hands {separation_m:.4} m apart, closer than {min_m:.4} m")]
    HandsTooClose {
        /// Distance between the hands on the monitor plane, m.
        separation_m: f64,
        /// The minimum, m.
        min_m: f64,
    },
    /// No instrument arm with this index (0 = left, 1 = right). Reaction: hold.
    #[error("no instrument arm {arm}")]
    NoSuchArm {
        /// The index asked for.
        arm: usize,
    },
    /// The endoscope refused the joints or the view (joint limit, trocar, wrong side).
    /// Reaction: hold the last target; this cycle's hand increment is dropped.
    #[error(transparent)]
    Endoscope(#[from] EndoscopeError),
}

impl CameraError {
    /// Nonzero code for a sample's `error` field: 311..=314, or the endoscope's own code.
    pub fn code(&self) -> u32 {
        match self {
            Self::NonFinite => 311,
            Self::NotActive => 312,
            Self::HandsTooClose { .. } => 313,
            Self::NoSuchArm { .. } => 314,
            Self::Endoscope(e) => e.code(),
        }
    }
}

/// The rigid motion of a registration entry: position m, rpy rad (R = Rz Ry Rx).
fn pose(p: &[f64; 3], angles: &[f64; 3]) -> Rigid {
    Rigid {
        r: rpy(*angles),
        p: Vector3::from(*p),
    }
}

/// g_ES = g_WE^-1 g_WS: the slave base S seen from the camera E, for the camera pose `g_we`
/// and the slave base pose `g_ws`, both in W (eq. 25's g_ES).
pub fn g_es(g_we: &Rigid, g_ws: &Rigid) -> Rigid {
    g_we.inverse().compose(g_ws)
}

/// The registered frames: the per-cycle R_ES of eq. 26.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraFrames {
    kin: EndoscopeKinematics,
    g_wb: Rigid,
    g_ws: [Rigid; ARMS],
    r_dm: [Matrix3<f64>; ARMS],
}

impl CameraFrames {
    /// The frames of the validated configuration: `[registration]`, `[endoscope]` and
    /// `teleop.monitor_from_master_rpy_rad` (R_DM per arm).
    pub fn new(cfg: &Config) -> Self {
        let reg = &cfg.registration;
        let te = &cfg.teleop;
        Self {
            kin: EndoscopeKinematics::new(&cfg.endoscope),
            g_wb: pose(&reg.endoscope_base_position_m, &reg.endoscope_base_rpy_rad),
            g_ws: [0, 1].map(|i| {
                pose(
                    &reg.instrument_base_position_m[i],
                    &reg.instrument_base_rpy_rad[i],
                )
            }),
            r_dm: [0, 1].map(|i| rpy(te.monitor_from_master_rpy_rad[i])),
        }
    }

    /// The endoscope kinematics in use.
    pub fn kinematics(&self) -> &EndoscopeKinematics {
        &self.kin
    }

    /// The registered base pose g_WS of instrument arm `arm` (0 left, 1 right).
    pub fn g_ws(&self, arm: usize) -> Result<Rigid, CameraError> {
        self.g_ws
            .get(arm)
            .copied()
            .ok_or(CameraError::NoSuchArm { arm })
    }

    /// The camera pose in W, g_WE = g_WB g_BE(q), for the endoscope's measured joints `q`
    /// (q1, q2, q4 rad, q3 m). Only finiteness is checked: a measured pose is what it is (the
    /// holder's own stage checks its limits). Per-cycle, allocation-free.
    pub fn g_we(&self, q: &[f64; 4]) -> Result<Rigid, CameraError> {
        if q.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::NonFinite);
        }
        Ok(self.g_wb.compose(&self.kin.fk(q)))
    }

    /// g_ES of instrument arm `arm` for the endoscope joints `q`: (g_WB g_BE(q))^-1 g_WS,arm.
    /// Per-cycle, allocation-free.
    pub fn g_es(&self, q: &[f64; 4], arm: usize) -> Result<Rigid, CameraError> {
        let g_ws = self.g_ws(arm)?;
        Ok(g_es(&self.g_we(q)?, &g_ws))
    }

    /// R_ES of instrument arm `arm` (the rotation of [`Self::g_es`]).
    pub fn r_es(&self, q: &[f64; 4], arm: usize) -> Result<Matrix3<f64>, CameraError> {
        Ok(self.g_es(q, arm)?.r)
    }

    /// The map of eq. 26 for arm `arm`, R_ES^-1 R_DM, from the endoscope joints `q`: it takes a
    /// master increment dP_MH (in M) to the slave increment direction (in S). Per-cycle,
    /// allocation-free.
    pub fn map(&self, q: &[f64; 4], arm: usize) -> Result<Matrix3<f64>, CameraError> {
        Ok(self.r_es(q, arm)?.transpose() * self.r_dm[arm])
    }

    /// [`Self::map`] of both arms `[left, right]` with one endoscope FK: what teleop needs each
    /// cycle. R_ES,i^-1 R_DM,i = R_WS,i^T R_WE R_DM,i. Per-cycle, allocation-free.
    pub fn maps(&self, q: &[f64; 4]) -> Result<[Matrix3<f64>; ARMS], CameraError> {
        let r_we = self.g_we(q)?.r;
        Ok([0, 1].map(|i| self.g_ws[i].r.transpose() * r_we * self.r_dm[i]))
    }
}

/// The hands seen on the monitor plane.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Hands {
    /// Midpoint, in D, m.
    mid: Vector3<f64>,
    /// Distance on the monitor plane (x, y), m.
    separation: f64,
    /// Angle of the right hand seen from the left one, on the monitor plane, rad.
    angle: f64,
}

/// The mode's state while active.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Active {
    /// Last endoscope joint target.
    q: [f64; 4],
    /// The hands at the last accepted sample; `None` = capture at the next valid sample.
    hands: Option<Hands>,
}

/// One camera-control step's output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraStep {
    /// Endoscope joint targets [q1 rad, q2 rad, q3 m, q4 rad].
    pub q: [f64; 4],
    /// The step was scaled down to the joint velocity limits.
    pub velocity_limited: bool,
}

/// The camera-control mode mapping: both hands move the endoscope (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraControl {
    kin: EndoscopeKinematics,
    r_dm: [Matrix3<f64>; ARMS],
    t_dm: [Vector3<f64>; ARMS],
    pan: f64,
    zoom: f64,
    roll: f64,
    min_separation: f64,
    view_point: f64,
    max_step: [f64; 4],
    state: Option<Active>,
}

impl CameraControl {
    /// The mapping of the validated configuration: `[camera_control]` (scales, console
    /// geometry), `[endoscope]` (kinematics, velocity limits), `teleop.monitor_from_master_rpy_rad`
    /// (R_DM) and `pipeline.cycle_period_us` (the step the velocity limits allow per cycle).
    /// Starts inactive.
    pub fn new(cfg: &Config) -> Self {
        let cc = &cfg.camera_control;
        let dt = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
        Self {
            kin: EndoscopeKinematics::new(&cfg.endoscope),
            r_dm: [0, 1].map(|i| rpy(cfg.teleop.monitor_from_master_rpy_rad[i])),
            t_dm: [0, 1].map(|i| Vector3::from(cc.master_base_in_monitor_m[i])),
            pan: cc.pan_scale_rad_per_m,
            zoom: cc.zoom_scale_m_per_m,
            roll: cc.roll_scale_rad_per_rad,
            min_separation: cc.min_hand_separation_m,
            view_point: cc.view_point_distance_m,
            max_step: cfg.endoscope.velocity_limits().map(|v| v * dt),
            state: None,
        }
    }

    /// Whether the mode is active.
    pub fn is_active(&self) -> bool {
        self.state.is_some()
    }

    /// The last endoscope joint target while active.
    pub fn target(&self) -> Option<[f64; 4]> {
        self.state.map(|a| a.q)
    }

    /// Enters the mode at the endoscope's measured joints `q_measured` (q1, q2, q4 rad, q3 m)
    /// with the master handle positions `hands` (p_MH of the left and right master, each in its
    /// own base frame M_i, m): both become the references, so the first step with the same hands
    /// outputs `q_measured` exactly. Refuses non-finite input, joints outside the holder's
    /// limits and hands closer than the minimum; the mode then stays inactive.
    pub fn enter(
        &mut self,
        q_measured: &[f64; 4],
        hands: &[Vector3<f64>; ARMS],
    ) -> Result<(), CameraError> {
        self.state = None;
        if q_measured.iter().any(|v| !v.is_finite()) {
            return Err(CameraError::NonFinite);
        }
        self.kin.check_joints(q_measured)?;
        let h = self.hands(hands)?;
        self.state = Some(Active {
            q: *q_measured,
            hands: Some(h),
        });
        Ok(())
    }

    /// Leaves the mode (the endoscope keeps its last target).
    pub fn exit(&mut self) {
        self.state = None;
    }

    /// The hands in D on the monitor plane.
    fn hands(&self, hands: &[Vector3<f64>; ARMS]) -> Result<Hands, CameraError> {
        if hands.iter().any(|h| h.iter().any(|v| !v.is_finite())) {
            return Err(CameraError::NonFinite);
        }
        let left = self.r_dm[0] * hands[0] + self.t_dm[0];
        let right = self.r_dm[1] * hands[1] + self.t_dm[1];
        let v = right - left;
        let separation = v.x.hypot(v.y);
        if !(separation.is_finite() && (left + right).iter().all(|c| c.is_finite())) {
            // Finite but huge positions (overflow): as bad as NaN.
            return Err(CameraError::NonFinite);
        }
        if separation < self.min_separation {
            return Err(CameraError::HandsTooClose {
                separation_m: separation,
                min_m: self.min_separation,
            });
        }
        Ok(Hands {
            mid: (left + right) * 0.5,
            separation,
            angle: v.y.atan2(v.x),
        })
    }

    /// One cycle: the master handle positions `hands` (as in [`Self::enter`]) in, endoscope
    /// joint targets out (see the module docs for the mapping). On an error the last target
    /// holds (it stays in [`Self::target`]). Per-cycle, allocation-free.
    pub fn step(&mut self, hands: &[Vector3<f64>; ARMS]) -> Result<CameraStep, CameraError> {
        let Some(active) = self.state else {
            return Err(CameraError::NotActive);
        };
        let now = match self.hands(hands) {
            Ok(h) => h,
            Err(e) => {
                self.set_hands(None);
                return Err(e);
            }
        };
        let hold = CameraStep {
            q: active.q,
            velocity_limited: false,
        };
        let Some(last) = active.hands else {
            // First valid sample after a refusal: new references, no motion.
            self.set_hands(Some(now));
            return Ok(hold);
        };
        self.set_hands(Some(now));
        let dm = now.mid - last.mid;
        let dangle = microhand_slave_ik::subproblems::wrap_angle(now.angle - last.angle);
        let axis = self.roll_axis(&active.q);
        let w = Vector3::new(self.pan * dm.y, -self.pan * dm.x, 0.0)
            - axis * (self.roll * dangle / axis.z);
        let dq3 = self.zoom * (now.separation - last.separation);
        if w == Vector3::zeros() && dq3 == 0.0 {
            return Ok(hold);
        }
        let r = self.kin.fk(&active.q).r * Rotation3::new(w).into_inner();
        let goal = self.kin.view_ik(&r, active.q[2] + dq3, &active.q)?;
        // Velocity limit: scale the whole joint step so no joint exceeds its limit.
        let mut scale: f64 = 1.0;
        for k in 0..4 {
            let d = (goal[k] - active.q[k]).abs();
            if d > self.max_step[k] {
                scale = scale.min(self.max_step[k] / d);
            }
        }
        let mut q = goal;
        if scale < 1.0 {
            for k in 0..4 {
                q[k] = active.q[k] + scale * (goal[k] - active.q[k]);
            }
        }
        if let Some(a) = self.state.as_mut() {
            a.q = q;
        }
        Ok(CameraStep {
            q,
            velocity_limited: scale < 1.0,
        })
    }

    /// The roll axis a_E at joints `q`: the unit vector, in E, from the RCM through the view
    /// point, D s_E + w z_E normalised (D = L + q3 > 0 for joints within limits, so it is never
    /// zero: s_E . z_E = cos phi > 0).
    pub fn roll_axis(&self, q: &[f64; 4]) -> Vector3<f64> {
        (self.kin.shaft_in_camera() * self.kin.depth(q) + Vector3::z() * self.view_point)
            .normalize()
    }

    fn set_hands(&mut self, hands: Option<Hands>) {
        if let Some(a) = self.state.as_mut() {
            a.hands = hands;
        }
    }
}

#[cfg(test)]
mod tests;
