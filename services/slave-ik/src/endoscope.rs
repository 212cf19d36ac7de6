//! Kinematics of the endoscope holder (paper, Figure 7 and the text on the slave endoscope
//! manipulator): "four active joints and two passive joints, applying the incision point as a
//! fulcrum to realize the remote centre of motion ... The last DC servo-motor ... realize[s] the
//! rotational motion of the endoscope around its axis." The passive joints only constrain the
//! mechanism; the model has the four active joints, as a product of exponentials (Murray, Li &
//! Sastry, ch. 3, as the instrument arm's eqs. 6-10):
//!
//! * q1 pivot yaw, rad: about the base y-axis through the RCM c;
//! * q2 pivot pitch, rad: about the x-axis turned by q1, through c;
//! * q3 insertion along the scope axis, m: the tip is L + q3 beyond c (L = `scope_length_m`);
//! * q4 roll of the scope about its own axis, rad.
//!
//! ```text
//!   base frame B (the holder's mounting flange)
//!   o----> x_B        c = rcm_position_m: the incision, fixed by construction
//!   |                 .
//!   v z_B             o c ........ q1 about y_B, q2 about Ry(q1) x_B, both through c
//!                      \
//!                       \  shaft s = Ry(q1) Rx(q2) z_B       (s = z_B at q = 0)
//!                        \ q4: roll about s
//!                         \
//!                          o tip, at c + (L + q3) s: the camera frame E
//!                         / \
//!                        /   \ s
//!                  z_E  v     phi = viewing angle (0 or 30 deg), from s to z_E
//! ```
//!
//! The camera frame E (computer-vision convention) sits at the scope tip on the shaft axis:
//!
//! ```text
//!   the image as seen on the monitor
//!   +------------------> x_E  (image right)
//!   |
//!   |    (x) z_E          z_E = the viewing direction, into the image
//!   |
//!   v y_E  (image down)
//! ```
//!
//! With the tip frame T = [Ry(q1) Rx(q2) Rz(q4), tip] (z_T = s), E = T Rx(-phi): an oblique scope
//! looks toward the image bottom (z_E = (0, sin phi, cos phi) in T); the shaft seen from the
//! camera is s_E = (0, -sin phi, cos phi), toward the image top. A 0 deg scope has E = T.
//!
//! Zero configuration: g_BE(0) = [Rx(-phi), c + L z_B]. Twists: w1 = y, w2 = x, w4 = z through
//! c; prismatic v3 = z. g_BE(q) = e^{xi1 q1} e^{xi2 q2} e^{xi3 q3} e^{xi4 q4} g_BE(0).
//!
//! q1, q2 and q4 all turn about axes through c: the camera's orientation is a spherical wrist
//! about the RCM (singular only at |q2| = 90 deg, excluded by the configuration), and the camera
//! position follows from the orientation and q3. So [`EndoscopeKinematics::view_ik`] solves any
//! camera orientation with a given insertion; [`EndoscopeKinematics::ik`] a full pose, which must
//! have its tip on the shaft line through c implied by its orientation. Both keep the RCM by
//! construction. Everything is allocation-free. Units: metres and radians.
//!
//! ```
//! use microhand_slave_ik::endoscope::EndoscopeKinematics;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let kin = EndoscopeKinematics::new(&cfg.endoscope);
//! let q = [0.3, -0.2, 0.04, 1.2];
//! let g = kin.fk(&q);
//! // The shaft passes through the RCM: the tip is L + q3 beyond it along the shaft.
//! let along = (g.p - kin.rcm()).normalize().dot(&kin.shaft(&q));
//! assert!((along - 1.0).abs() < 1e-12);
//! let back = kin.ik(&g, &[0.0; 4]).unwrap();
//! assert!(q.iter().zip(back.iter()).all(|(a, b)| (a - b).abs() < 1e-9));
//! ```

pub mod transmission;

use crate::subproblems::wrap_angle;
use core::f64::consts::TAU;
use microhand_types::config::Endoscope;
use microhand_types::screw::{Rigid, prismatic, revolute, rot_exp};
use nalgebra::{Matrix3, Vector3};

/// Largest deviation from orthonormality accepted in a target rotation:
/// max(|R^T R - I|_max, |det R - 1|).
pub const ORTHONORMAL_TOL: f64 = 1e-6;
/// Largest angle accepted between the shaft implied by a target's orientation (R s_E) and the
/// line from the RCM to the target's tip, rad. 1e-6 rad is 0.25 µm at the deepest tip: rounding
/// of a pose computed by [`EndoscopeKinematics::fk`] passes, a pose that would bend the scope
/// or move the incision does not.
pub const SHAFT_TOL_RAD: f64 = 1e-6;
/// Slack on the joint limits for values that differ from a limit by rounding only (the value is
/// then set onto the limit), rad or m.
const LIMIT_SLACK: f64 = 1e-12;

/// Why the endoscope IK (or a joint check) refused.
///
/// Safety reaction, every variant: no new endoscope joint target is produced; the holder keeps
/// its last good target (it holds still) and the caller reports the code.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum EndoscopeError {
    /// The target, `near`, the insertion or the joint vector contains NaN or infinity.
    /// Reaction: hold the last good target.
    #[error("endoscope input is not finite")]
    NonFinite,
    /// The target rotation is not a rotation: max(|R^T R - I|, |det R - 1|) = `error` above
    /// [`ORTHONORMAL_TOL`]. Reaction: hold the last good target.
    #[error("target rotation is not orthonormal (error {error:e})")]
    NotOrthonormal {
        /// The deviation from orthonormality.
        error: f64,
    },
    /// The tip would be `distance_m` beyond the RCM, less than `endoscope.rcm_min_distance_m`
    /// (the lens would withdraw into the trocar). Reaction: hold the last good target.
    #[error("scope tip {distance_m:.4} m from the RCM, closer than the minimum {min_m:.4} m")]
    TooCloseToRcm {
        /// Distance RCM to tip, m.
        distance_m: f64,
        /// The minimum, m.
        min_m: f64,
    },
    /// The shaft would point out of the half-space the pivots reach (its component along z_B,
    /// `shaft_z`, is <= 0: |q1| >= 90 deg): the tip would be on the far side of the RCM, outside
    /// the body. Reaction: hold the last good target.
    #[error("scope tip on the wrong side of the RCM (shaft z component {shaft_z:.4})")]
    WrongSideOfRcm {
        /// s . z_B of the shaft direction s.
        shaft_z: f64,
    },
    /// The target orientation's shaft (R s_E) and the line from the RCM to the target tip differ
    /// by `angle_rad`, more than [`SHAFT_TOL_RAD`]: no straight scope through the RCM has that
    /// pose. Reaction: hold the last good target.
    #[error("orientation inconsistent with a shaft through the RCM ({angle_rad:e} rad off)")]
    ShaftMisaligned {
        /// Angle between the two shaft directions, rad.
        angle_rad: f64,
    },
    /// The solution violates a joint limit (`joint` 0..=3; q3 in m, the others in rad).
    /// Reaction: hold the last good target.
    #[error("endoscope joint {joint} = {value} outside {min}..{max}")]
    OutsideLimits {
        /// Joint index 0..=3.
        joint: usize,
        /// Solution value (rad, or m for joint 2).
        value: f64,
        /// Lower limit.
        min: f64,
        /// Upper limit.
        max: f64,
    },
}

impl EndoscopeError {
    /// Nonzero code for a sample's `error` field, unique in this crate (421..=426).
    pub fn code(&self) -> u32 {
        match self {
            Self::NonFinite => 421,
            Self::NotOrthonormal { .. } => 422,
            Self::TooCloseToRcm { .. } => 423,
            Self::WrongSideOfRcm { .. } => 424,
            Self::ShaftMisaligned { .. } => 425,
            Self::OutsideLimits { .. } => 426,
        }
    }
}

/// Forward and inverse kinematics of the endoscope holder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndoscopeKinematics {
    rcm: Vector3<f64>,
    length: f64,
    /// R_TE = Rx(-phi).
    r_te: Matrix3<f64>,
    /// The shaft in E: R_TE^T z = (0, -sin phi, cos phi).
    shaft_e: Vector3<f64>,
    q_min: [f64; 4],
    q_max: [f64; 4],
    rcm_min: f64,
}

/// Maximum absolute entry of a 3x3 matrix.
fn max_abs(m: &Matrix3<f64>) -> f64 {
    m.iter().fold(0.0f64, |a, v| a.max(v.abs()))
}

/// Ry(q1) Rx(q2) from the (sin, cos) of q1 and q2; its third column is the shaft.
fn pivot((s1, c1): (f64, f64), (s2, c2): (f64, f64)) -> Matrix3<f64> {
    Matrix3::new(c1, s1 * s2, s1 * c2, 0.0, c2, -s2, -s1, c1 * s2, c1 * c2)
}

impl EndoscopeKinematics {
    /// Builds the kinematics for the holder `cfg` (as validated by `Config::validate`: RCM in B
    /// in m, `scope_length_m` > 0, viewing angle 0..=70 deg, pivot ranges inside +-90 deg,
    /// insertion range in m, roll within +-180 deg, `rcm_min_distance_m` > 0).
    pub fn new(cfg: &Endoscope) -> Self {
        let phi = cfg.viewing_angle_rad;
        let (s, c) = phi.sin_cos();
        Self {
            rcm: Vector3::from(cfg.rcm_position_m),
            length: cfg.scope_length_m,
            r_te: rot_exp(&Vector3::x(), -phi),
            shaft_e: Vector3::new(0.0, -s, c),
            q_min: cfg.q_min(),
            q_max: cfg.q_max(),
            rcm_min: cfg.rcm_min_distance_m,
        }
    }

    /// The remote centre of motion c in the base frame B, m.
    pub fn rcm(&self) -> Vector3<f64> {
        self.rcm
    }

    /// The shaft direction seen from the camera, s_E = (0, -sin phi, cos phi) (unit).
    pub fn shaft_in_camera(&self) -> Vector3<f64> {
        self.shaft_e
    }

    /// Distance from the RCM to the tip (the lens) at insertion `q[2]`: L + q3, m.
    pub fn depth(&self, q: &[f64; 4]) -> f64 {
        self.length + q[2]
    }

    /// Lower and upper joint limits [q1, q2, q3, q4] (rad, rad, m, rad).
    pub fn limits(&self) -> ([f64; 4], [f64; 4]) {
        (self.q_min, self.q_max)
    }

    /// The zero configuration g_BE(0) = [Rx(-phi), c + L z_B].
    pub fn zero_pose(&self) -> Rigid {
        Rigid {
            r: self.r_te,
            p: self.rcm + Vector3::z() * self.length,
        }
    }

    /// The shaft direction in B for joints `q` (q1, q2 in rad; the others unused): the unit
    /// vector Ry(q1) Rx(q2) z_B = (cos q2 sin q1, -sin q2, cos q2 cos q1).
    pub fn shaft(&self, q: &[f64; 4]) -> Vector3<f64> {
        let (s1, c1) = q[0].sin_cos();
        let (s2, c2) = q[1].sin_cos();
        Vector3::new(s1 * c2, -s2, c1 * c2)
    }

    /// Forward kinematics in closed form: g_BE = [Ry(q1) Rx(q2) Rz(q4) Rx(-phi),
    /// c + (L + q3) Ry(q1) Rx(q2) z_B]. `q`: q1, q2 (rad), q3 (m), q4 (rad); any finite values
    /// (limits are checked by [`Self::check_joints`]); NaN propagates: check first. Returns the
    /// camera frame E in B, position in m. Per-cycle, allocation-free.
    pub fn fk(&self, q: &[f64; 4]) -> Rigid {
        let rp = pivot(q[0].sin_cos(), q[1].sin_cos());
        let rz = rot_exp(&Vector3::z(), q[3]);
        Rigid {
            r: rp * rz * self.r_te,
            p: self.rcm + rp.column(2) * (self.length + q[2]),
        }
    }

    /// Product of exponentials: e^{xi1 q1} e^{xi2 q2} e^{xi3 q3} e^{xi4 q4} g_BE(0) with
    /// w1 = y, w2 = x, w4 = z through c and v3 = z (prismatic). `q` as in [`Self::fk`]. The
    /// reference for the closed form (equal within 1e-12); allocation-free.
    pub fn fk_poe(&self, q: &[f64; 4]) -> Rigid {
        let c = self.rcm;
        revolute(&Vector3::y(), &c, q[0])
            .compose(&revolute(&Vector3::x(), &c, q[1]))
            .compose(&prismatic(&Vector3::z(), q[2]))
            .compose(&revolute(&Vector3::z(), &c, q[3]))
            .compose(&self.zero_pose())
    }

    /// Checks a joint vector: finite, the tip at least `rcm_min_distance_m` beyond the RCM
    /// (L + q3, m), every joint within its configured range (q3 in m, the others in rad).
    pub fn check_joints(&self, q: &[f64; 4]) -> Result<(), EndoscopeError> {
        if q.iter().any(|v| !v.is_finite()) {
            return Err(EndoscopeError::NonFinite);
        }
        let depth = self.depth(q);
        if depth < self.rcm_min {
            return Err(EndoscopeError::TooCloseToRcm {
                distance_m: depth,
                min_m: self.rcm_min,
            });
        }
        for (joint, &value) in q.iter().enumerate() {
            let (min, max) = (self.q_min[joint], self.q_max[joint]);
            if !(min..=max).contains(&value) {
                return Err(EndoscopeError::OutsideLimits {
                    joint,
                    value,
                    min,
                    max,
                });
            }
        }
        Ok(())
    }

    /// Inverse kinematics of a full camera pose `target` (g_BE, position in m), `near` the
    /// current joints (chooses the roll's turn, modulo 2 pi, within the limits).
    ///
    /// The shaft s is the unit vector from the RCM to the target tip (so the RCM is kept by
    /// construction) and must agree with the orientation's shaft R s_E within
    /// [`SHAFT_TOL_RAD`]; then q1 = atan2(s_x, s_z), q2 = atan2(-s_y, |(s_x, s_z)|),
    /// q3 = |tip - c| - L and Rz(q4) = (Ry(q1) Rx(q2))^T R Rx(phi). The solution is unique
    /// (|q1|, |q2| < 90 deg). Refusals, in this order: [`EndoscopeError::NonFinite`],
    /// [`EndoscopeError::NotOrthonormal`], [`EndoscopeError::TooCloseToRcm`],
    /// [`EndoscopeError::WrongSideOfRcm`], [`EndoscopeError::ShaftMisaligned`],
    /// [`EndoscopeError::OutsideLimits`]. Per-cycle, allocation-free.
    pub fn ik(&self, target: &Rigid, near: &[f64; 4]) -> Result<[f64; 4], EndoscopeError> {
        let finite = target.p.iter().all(|v| v.is_finite());
        if !finite {
            return Err(EndoscopeError::NonFinite);
        }
        self.check_rotation(&target.r, near)?;
        let d = target.p - self.rcm;
        let dist = d.norm();
        if dist < self.rcm_min {
            return Err(EndoscopeError::TooCloseToRcm {
                distance_m: dist,
                min_m: self.rcm_min,
            });
        }
        if !dist.is_finite() {
            return Err(self.outside(2, f64::INFINITY));
        }
        let s = d / dist;
        if s.z <= 0.0 {
            return Err(EndoscopeError::WrongSideOfRcm { shaft_z: s.z });
        }
        let implied = target.r * self.shaft_e;
        let angle_rad = s.cross(&implied).norm().atan2(s.dot(&implied));
        if angle_rad.is_nan() || angle_rad > SHAFT_TOL_RAD {
            return Err(EndoscopeError::ShaftMisaligned { angle_rad });
        }
        self.solve(&s, &target.r, dist - self.length, near[3])
    }

    /// "View" inverse kinematics, for camera control: the joints that give the camera the
    /// orientation `r_be` (E in B) with insertion `insertion_m` (q3, m); the camera position
    /// follows (the tip is on the shaft R s_E through the RCM, L + q3 beyond it). `near` as in
    /// [`Self::ik`]. Any orientation whose shaft points into the reachable half-space is solved
    /// exactly; refusals: [`EndoscopeError::NonFinite`], [`EndoscopeError::NotOrthonormal`],
    /// [`EndoscopeError::TooCloseToRcm`], [`EndoscopeError::WrongSideOfRcm`],
    /// [`EndoscopeError::OutsideLimits`]. Per-cycle, allocation-free.
    pub fn view_ik(
        &self,
        r_be: &Matrix3<f64>,
        insertion_m: f64,
        near: &[f64; 4],
    ) -> Result<[f64; 4], EndoscopeError> {
        if !insertion_m.is_finite() {
            return Err(EndoscopeError::NonFinite);
        }
        self.check_rotation(r_be, near)?;
        let depth = self.length + insertion_m;
        if depth < self.rcm_min {
            return Err(EndoscopeError::TooCloseToRcm {
                distance_m: depth,
                min_m: self.rcm_min,
            });
        }
        // |R s_E| = 1 within ORTHONORMAL_TOL: normalise so the pivots are exact.
        let s = (r_be * self.shaft_e).normalize();
        if s.z.is_nan() || s.z <= 0.0 {
            return Err(EndoscopeError::WrongSideOfRcm { shaft_z: s.z });
        }
        self.solve(&s, r_be, insertion_m, near[3])
    }

    /// Finite `r` and `near`, and `r` a rotation within [`ORTHONORMAL_TOL`].
    fn check_rotation(&self, r: &Matrix3<f64>, near: &[f64; 4]) -> Result<(), EndoscopeError> {
        if r.iter().chain(near.iter()).any(|v| !v.is_finite()) {
            return Err(EndoscopeError::NonFinite);
        }
        let ortho =
            max_abs(&(r.transpose() * r - Matrix3::identity())).max((r.determinant() - 1.0).abs());
        if ortho.is_nan() || ortho > ORTHONORMAL_TOL {
            return Err(EndoscopeError::NotOrthonormal { error: ortho });
        }
        Ok(())
    }

    /// The joints for shaft `s` (unit, s_z > 0), camera orientation `r` and insertion `q3`.
    fn solve(
        &self,
        s: &Vector3<f64>,
        r: &Matrix3<f64>,
        q3: f64,
        near_roll: f64,
    ) -> Result<[f64; 4], EndoscopeError> {
        let h = s.x.hypot(s.z);
        let (q1, q2) = (s.x.atan2(s.z), (-s.y).atan2(h));
        // sin and cos of q1, q2 read off s (no trigonometry): s = (s1 c2, -s2, c1 c2).
        let rp = pivot((s.x / h, s.z / h), (-s.y, h));
        // Rz(q4) = Rp^T R_BT with R_BT = R R_TE^T.
        let m = rp.transpose() * r * self.r_te.transpose();
        let q4 = self.wrap_roll(m[(1, 0)].atan2(m[(0, 0)]), near_roll);
        let mut q = [q1, q2, q3, q4];
        for joint in 0..4 {
            let value = q[joint];
            let (min, max) = (self.q_min[joint], self.q_max[joint]);
            if !(value >= min - LIMIT_SLACK && value <= max + LIMIT_SLACK) {
                return Err(self.outside(joint, value));
            }
            q[joint] = value.clamp(min, max);
        }
        Ok(q)
    }

    fn outside(&self, joint: usize, value: f64) -> EndoscopeError {
        EndoscopeError::OutsideLimits {
            joint,
            value,
            min: self.q_min[joint],
            max: self.q_max[joint],
        }
    }

    /// The representative of the roll `theta` modulo 2 pi inside the roll limits nearest to
    /// `near` (rad); when none is inside, the one nearest to `near`.
    fn wrap_roll(&self, theta: f64, near: f64) -> f64 {
        let (min, max) = (self.q_min[3], self.q_max[3]);
        let base = wrap_angle(theta);
        let mut best = base;
        let mut best_key = (true, f64::INFINITY);
        for k in [-1.0, 0.0, 1.0] {
            let t = base + k * TAU;
            let outside = t < min - LIMIT_SLACK || t > max + LIMIT_SLACK;
            let key = (outside, (t - near).abs());
            if key < best_key {
                best_key = key;
                best = t;
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use proptest::prelude::*;

    fn setup() -> (EndoscopeKinematics, Endoscope) {
        let cfg = Config::default_description().unwrap().endoscope;
        (EndoscopeKinematics::new(&cfg), cfg)
    }

    /// The default holder with a 0 deg scope.
    fn straight() -> EndoscopeKinematics {
        let mut cfg = Config::default_description().unwrap().endoscope;
        cfg.viewing_angle_rad = 0.0;
        EndoscopeKinematics::new(&cfg)
    }

    fn max_diff(a: &Rigid, b: &Rigid) -> f64 {
        max_abs(&(a.r - b.r)).max((a.p - b.p).amax())
    }

    /// Joint vectors over the whole configured joint space.
    fn joints() -> impl Strategy<Value = [f64; 4]> {
        let (_, cfg) = setup();
        let (lo, hi) = (cfg.q_min(), cfg.q_max());
        let r = |i: usize| lo[i]..=hi[i];
        [r(0), r(1), r(2), r(3)]
    }

    #[test]
    fn zero_configuration() {
        let (k, cfg) = setup();
        let phi = cfg.viewing_angle_rad;
        for f in [EndoscopeKinematics::fk, EndoscopeKinematics::fk_poe] {
            let g0 = f(&k, &[0.0; 4]);
            let tip =
                Vector3::from(cfg.rcm_position_m) + Vector3::new(0.0, 0.0, cfg.scope_length_m);
            assert!((g0.p - tip).amax() < 1e-15);
            // x_E = x_B; the view z_E tilts by phi toward +y_B (the image bottom).
            assert!((g0.r.column(0) - Vector3::x()).amax() < 1e-15);
            let view = Vector3::new(0.0, phi.sin(), phi.cos());
            assert!((g0.r.column(2) - view).amax() < 1e-15);
        }
        // A 0 deg scope looks along the shaft, with E = B in orientation.
        let g0 = straight().fk(&[0.0; 4]);
        assert!(max_abs(&(g0.r - Matrix3::identity())) < 1e-15);
    }

    #[test]
    fn hand_worked_pivots() {
        // q1 = +90 deg turns the shaft z_B to x_B (about y); q2 = +90 deg turns it to -y_B.
        let k = straight();
        let s = k.shaft(&[core::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0]);
        assert!((s - Vector3::x()).amax() < 1e-15);
        let s = k.shaft(&[0.0, core::f64::consts::FRAC_PI_2, 0.0, 0.0]);
        assert!((s + Vector3::y()).amax() < 1e-15);
        // Roll of a 0 deg scope turns the image about the view axis: x_E -> Rz(q4) x.
        let g = k.fk(&[0.0, 0.0, 0.02, 0.5]);
        assert!((g.r.column(0) - Vector3::new(0.5f64.cos(), 0.5f64.sin(), 0.0)).amax() < 1e-15);
        assert!((g.p.z - (k.rcm().z + 0.12)).abs() < 1e-15);
    }

    #[test]
    fn the_oblique_view_sweeps_a_cone_with_the_roll() {
        // A 30 deg scope: rolling by pi swings the view by 2 phi, the tip stays.
        let (k, cfg) = setup();
        let a = k.fk(&[0.0, 0.0, 0.0, 0.0]);
        let b = k.fk(&[0.0, 0.0, 0.0, core::f64::consts::PI]);
        let angle = a.r.column(2).dot(&b.r.column(2)).clamp(-1.0, 1.0).acos();
        assert!((angle - 2.0 * cfg.viewing_angle_rad).abs() < 1e-12);
        assert!((a.p - b.p).norm() < 1e-15);
    }

    #[test]
    fn view_ik_hand_worked() {
        // Ask for the zero configuration's orientation rolled 0.3 rad about the view axis: the
        // 30 deg scope has to move all of q1, q2 and q4; the result has that exact orientation.
        let (k, _) = setup();
        let r = k.fk(&[0.0; 4]).r * rot_exp(&Vector3::z(), 0.3);
        let q = k.view_ik(&r, 0.01, &[0.0; 4]).unwrap();
        assert!(q[0].abs() > 1e-3 && q[1].abs() > 1e-3, "{q:?}");
        assert_eq!(q[2], 0.01);
        assert!(max_abs(&(k.fk(&q).r - r)) < 1e-12);
        // With a 0 deg scope it is a pure roll.
        let k = straight();
        let q = k
            .view_ik(&rot_exp(&Vector3::z(), 0.3), 0.0, &[0.0; 4])
            .unwrap();
        assert!((q[0].abs() + q[1].abs()) < 1e-15 && (q[3] - 0.3).abs() < 1e-15);
    }

    #[test]
    fn roll_is_wrapped_into_the_limits_near_the_current_roll() {
        let (k, cfg) = setup();
        let lim = cfg.roll_range_rad[1];
        let q0 = [0.1, 0.1, 0.0, lim - 1e-3];
        let q = k.ik(&k.fk(&q0), &[0.1, 0.1, 0.0, -lim]).unwrap();
        assert!((q[3] - q0[3]).abs() < 1e-9);
        // A roll of 175 deg is beyond +-170 deg whichever turn.
        let q0 = [0.1, 0.1, 0.0, 175f64.to_radians()];
        let e = k.ik(&k.fk(&q0), &[0.0; 4]).unwrap_err();
        assert!(
            matches!(e, EndoscopeError::OutsideLimits { joint: 3, .. }),
            "{e:?}"
        );
    }

    #[test]
    fn error_non_finite() {
        let (k, _) = setup();
        let mut g = k.fk(&[0.0; 4]);
        assert_eq!(k.ik(&g, &[f64::NAN; 4]), Err(EndoscopeError::NonFinite));
        g.p.y = f64::INFINITY;
        assert_eq!(k.ik(&g, &[0.0; 4]), Err(EndoscopeError::NonFinite));
        let mut g = k.fk(&[0.0; 4]);
        g.r[(1, 2)] = f64::NAN;
        assert_eq!(k.ik(&g, &[0.0; 4]), Err(EndoscopeError::NonFinite));
        let r = k.fk(&[0.0; 4]).r;
        assert_eq!(
            k.view_ik(&r, f64::NAN, &[0.0; 4]),
            Err(EndoscopeError::NonFinite)
        );
        assert_eq!(
            k.check_joints(&[0.0, f64::NEG_INFINITY, 0.0, 0.0]),
            Err(EndoscopeError::NonFinite)
        );
    }

    #[test]
    fn error_not_orthonormal() {
        let (k, _) = setup();
        let mut g = k.fk(&[0.1, 0.2, 0.0, 0.3]);
        g.r[(0, 0)] += 1e-3;
        assert!(matches!(
            k.ik(&g, &[0.0; 4]),
            Err(EndoscopeError::NotOrthonormal { error }) if error > 1e-4
        ));
        // A reflection is orthogonal but not a rotation.
        let refl = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        assert!(matches!(
            k.view_ik(&refl, 0.0, &[0.0; 4]),
            Err(EndoscopeError::NotOrthonormal { .. })
        ));
        // Rounding-level errors pass.
        let mut g = k.fk(&[0.1, 0.2, 0.0, 0.3]);
        g.r[(0, 0)] += 1e-10;
        assert!(k.ik(&g, &[0.0; 4]).is_ok());
    }

    #[test]
    fn error_too_close_to_rcm() {
        let (k, cfg) = setup();
        let min = cfg.rcm_min_distance_m;
        // The lens 3 cm beyond the RCM: inside the trocar margin (4 cm).
        let mut g = k.fk(&[0.0; 4]);
        g.p = k.rcm() + Vector3::z() * 0.03;
        let e = k.ik(&g, &[0.0; 4]).unwrap_err();
        assert!(
            matches!(e, EndoscopeError::TooCloseToRcm { distance_m, min_m }
                if (distance_m - 0.03).abs() < 1e-15 && min_m == min),
            "{e:?}"
        );
        // At the RCM itself (no shaft direction at all).
        g.p = k.rcm();
        assert!(matches!(
            k.ik(&g, &[0.0; 4]),
            Err(EndoscopeError::TooCloseToRcm { distance_m, .. }) if distance_m == 0.0
        ));
        let r = k.fk(&[0.0; 4]).r;
        let shallow = min - cfg.scope_length_m - 0.001;
        assert!(matches!(
            k.view_ik(&r, shallow, &[0.0; 4]),
            Err(EndoscopeError::TooCloseToRcm { .. })
        ));
        assert!(matches!(
            k.check_joints(&[0.0, 0.0, shallow, 0.0]),
            Err(EndoscopeError::TooCloseToRcm { .. })
        ));
    }

    #[test]
    fn error_wrong_side_of_rcm() {
        let k = straight();
        // The tip 10 cm behind the RCM (outside the body), orientation consistent with it.
        let r = rot_exp(&Vector3::x(), core::f64::consts::PI);
        let g = Rigid {
            r,
            p: k.rcm() - Vector3::z() * 0.1,
        };
        let e = k.ik(&g, &[0.0; 4]).unwrap_err();
        assert!(
            matches!(e, EndoscopeError::WrongSideOfRcm { shaft_z } if (shaft_z + 1.0).abs() < 1e-15),
            "{e:?}"
        );
        // A view whose shaft points just behind the plane of the RCM (q1 = 91.7 deg).
        let r = rot_exp(&Vector3::y(), 1.6);
        assert!(matches!(
            k.view_ik(&r, 0.0, &[0.0; 4]),
            Err(EndoscopeError::WrongSideOfRcm { .. })
        ));
    }

    #[test]
    fn error_shaft_misaligned() {
        let (k, _) = setup();
        // Orientation of one configuration, tip of another: the scope would have to bend.
        let mut g = k.fk(&[0.2, 0.0, 0.0, 0.4]);
        g.p = k.fk(&[0.25, 0.0, 0.0, 0.4]).p;
        let e = k.ik(&g, &[0.0; 4]).unwrap_err();
        assert!(
            matches!(e, EndoscopeError::ShaftMisaligned { angle_rad } if (angle_rad - 0.05).abs() < 1e-9),
            "{e:?}"
        );
        // The tolerance: a 1e-7 rad tilt of the tip about the RCM passes, 1e-5 rad does not.
        for (tilt, ok) in [(1e-7, true), (1e-5, false)] {
            let mut g = k.fk(&[0.2, 0.1, 0.0, 0.4]);
            g.p = k.rcm() + rot_exp(&Vector3::y(), tilt) * (g.p - k.rcm());
            assert_eq!(k.ik(&g, &[0.0; 4]).is_ok(), ok, "tilt {tilt}");
        }
    }

    #[test]
    fn error_outside_limits() {
        let (k, cfg) = setup();
        let hi = cfg.q_max();
        for joint in 0..3 {
            let mut q = [0.1, -0.1, 0.02, 0.3];
            q[joint] = hi[joint] + 0.02;
            let e = k.ik(&k.fk(&q), &q).unwrap_err();
            assert!(
                matches!(e, EndoscopeError::OutsideLimits { joint: j, .. } if j == joint),
                "joint {joint}: {e:?}"
            );
            assert!(matches!(
                k.check_joints(&q),
                Err(EndoscopeError::OutsideLimits { joint: j, .. }) if j == joint
            ));
        }
        assert!(matches!(
            k.view_ik(&k.fk(&[0.0; 4]).r, hi[2] + 0.01, &[0.0; 4]),
            Err(EndoscopeError::OutsideLimits { joint: 2, .. })
        ));
        assert_eq!(k.check_joints(&[0.0; 4]), Ok(()));
    }

    #[test]
    fn huge_inputs_are_refused_without_nan() {
        let (k, _) = setup();
        for big in [1e300, -1e300, f64::MAX] {
            let g = Rigid {
                r: Matrix3::identity(),
                p: Vector3::new(big, big, big.abs()),
            };
            match k.ik(&g, &[0.0; 4]) {
                Ok(q) => panic!("huge target solved: {q:?}"),
                Err(EndoscopeError::OutsideLimits { value, .. }) => assert!(!value.is_nan()),
                Err(EndoscopeError::ShaftMisaligned { angle_rad }) => {
                    assert!(!angle_rad.is_nan())
                }
                Err(EndoscopeError::WrongSideOfRcm { shaft_z }) => assert!(!shaft_z.is_nan()),
                Err(_) => {}
            }
            assert!(k.view_ik(&Matrix3::identity(), big, &[0.0; 4]).is_err());
        }
    }

    #[test]
    fn error_codes_are_unique_and_nonzero() {
        let all = [
            EndoscopeError::NonFinite,
            EndoscopeError::NotOrthonormal { error: 1.0 },
            EndoscopeError::TooCloseToRcm {
                distance_m: 0.0,
                min_m: 0.0,
            },
            EndoscopeError::WrongSideOfRcm { shaft_z: 0.0 },
            EndoscopeError::ShaftMisaligned { angle_rad: 1.0 },
            EndoscopeError::OutsideLimits {
                joint: 0,
                value: 0.0,
                min: 0.0,
                max: 0.0,
            },
        ];
        let mut codes: Vec<u32> = all.iter().map(EndoscopeError::code).collect();
        // The instrument IK and actuator codes of this crate.
        codes.extend(401..=406);
        codes.extend(411..=413);
        codes.extend(431..=432);
        let mut dedup = codes.clone();
        dedup.sort_unstable();
        dedup.dedup();
        assert_eq!(dedup.len(), codes.len());
        assert!(codes.iter().all(|c| *c != 0));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(3000))]

        #[test]
        fn closed_form_equals_product_of_exponentials(q in joints()) {
            let (k, _) = setup();
            let d = max_diff(&k.fk(&q), &k.fk_poe(&q));
            prop_assert!(d < 1e-12, "difference {d}");
        }

        #[test]
        fn ik_inverts_fk(q in joints(), dr in -0.05..0.05f64) {
            let (k, _) = setup();
            let got = k.ik(&k.fk(&q), &[0.0, 0.0, 0.0, q[3] + dr]).unwrap();
            for i in 0..4 {
                prop_assert!((got[i] - q[i]).abs() < 1e-9, "joint {i}: {} vs {}", got[i], q[i]);
            }
            prop_assert!(k.check_joints(&got).is_ok());
        }

        #[test]
        fn the_shaft_always_passes_through_the_rcm(q in joints()) {
            // The tip minus the RCM is along the shaft implied by the camera orientation, at
            // the depth L + q3, for both viewing angles.
            for k in [setup().0, straight()] {
                let g = k.fk(&q);
                let d = g.p - k.rcm();
                let s = g.r * k.shaft_in_camera();
                prop_assert!(d.cross(&s).norm() < 1e-12);
                prop_assert!(d.dot(&s) > 0.0);
                prop_assert!((d.norm() - (setup().1.scope_length_m + q[2])).abs() < 1e-12);
            }
        }

        #[test]
        fn view_ik_reaches_the_orientation_exactly(
            q in joints(),
            rv in proptest::array::uniform3(-0.4..0.4f64),
            depth in -0.05..0.15f64,
        ) {
            // Arbitrary orientations around the workspace: either refused with a typed error,
            // or FK of the answer has exactly that orientation and insertion, the tip on the
            // shaft through the RCM.
            let (k, _) = setup();
            let r = nalgebra::Rotation3::new(Vector3::from(rv)).into_inner() * k.fk(&q).r;
            match k.view_ik(&r, depth, &q) {
                Ok(sol) => {
                    let g = k.fk(&sol);
                    prop_assert!(max_abs(&(g.r - r)) < 1e-12);
                    prop_assert!(sol[2] == depth);
                    prop_assert!((g.p - k.rcm()).cross(&(r * k.shaft_in_camera())).norm() < 1e-12);
                    prop_assert!(k.check_joints(&sol).is_ok());
                }
                Err(e) => prop_assert!(matches!(
                    e,
                    EndoscopeError::OutsideLimits { .. } | EndoscopeError::WrongSideOfRcm { .. }
                ), "{e:?}"),
            }
        }

        #[test]
        fn ik_never_returns_a_wrong_answer(
            q in joints(),
            dp in proptest::array::uniform3(-0.02..0.02f64),
            rv in proptest::array::uniform3(-0.5..0.5f64),
        ) {
            // Arbitrary poses: either refused, or FK of the answer is the target (within the
            // documented tolerances).
            let (k, _) = setup();
            let g = k.fk(&q);
            let rot = nalgebra::Rotation3::new(Vector3::from(rv)).into_inner();
            for target in [
                Rigid { r: rot * g.r, p: g.p },
                Rigid { r: g.r, p: g.p + Vector3::from(dp) },
                Rigid { r: rot * g.r, p: k.rcm() + rot * (g.p - k.rcm()) },
            ] {
                if let Ok(sol) = k.ik(&target, &q) {
                    let back = k.fk(&sol);
                    prop_assert!((back.p - target.p).norm() < 1e-12);
                    prop_assert!(max_abs(&(back.r - target.r)) < 2.0 * SHAFT_TOL_RAD);
                    prop_assert!(k.check_joints(&sol).is_ok());
                }
            }
        }
    }
}
