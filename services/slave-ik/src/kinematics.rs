//! Forward and inverse kinematics of the slave instrument manipulator (paper eqs. 6-21,
//! appendix 2), tendons removed.
//!
//! Joints: theta1 (about x through the origin) and theta2 (about y through r_s = (b, 0, 0))
//! pivot the shaft about the remote centre of motion r_s; theta3 is the insertion along the
//! shaft, in metres; theta4 roll (about the shaft), theta5 pitch, theta6 yaw (the jaw axis).
//! The tool frame sits on the jaw axis; at theta = 0 it is [I, (b, 0, l4 + l5)] (eq. 9).
//!
//! [`SlaveKinematics::fk`] is the appendix-2 closed form with the transposition erratum of
//! `shared/design/paper-notes.md` (the printed r_sij is R_s[j][i]); [`SlaveKinematics::fk_poe`]
//! the product of exponentials of eqs. 6-10, its reference. [`SlaveKinematics::ik`] follows the
//! paper: the vector loop of eqs. 12-14 for theta1..theta3, then eq. 17 and Paden-Kahan
//! subproblem 3 for theta6 (eqs. 18-20) and subproblem 2 for theta4, theta5 (eq. 21), and it
//! verifies its own answer (FK of the solution against the target) so that it never returns a
//! wrong solution silently. Everything is allocation-free.
//!
//! ```
//! use microhand_slave_ik::SlaveKinematics;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let kin = SlaveKinematics::new(&cfg.slave, &cfg.limits);
//! let q = [0.2, -0.3, 0.05, 1.0, 0.4, -0.6];
//! let back = kin.ik(&kin.fk(&q), &[0.0; 6]).unwrap();
//! assert!(q.iter().zip(back.iter()).all(|(a, b)| (a - b).abs() < 1e-9));
//! ```

use crate::subproblems::{subproblem1, subproblem2_points, subproblem3, wrap_angle};
use core::f64::consts::TAU;
use microhand_types::config::{SlaveGeometry, SlaveLimits};
use microhand_types::screw::{Rigid, prismatic, revolute};
use nalgebra::{Matrix3, Vector3};

/// Largest deviation from orthonormality accepted in a target rotation:
/// max(|R^T R - I|_max, |det R - 1|).
pub const ORTHONORMAL_TOL: f64 = 1e-6;
/// Largest position residual |p(FK(IK(g))) - p(g)| accepted, m.
pub const RESIDUAL_POS_TOL_M: f64 = 1e-6;
/// Largest rotation residual max|R(FK(IK(g))) - R(g)| accepted (entries; ~ rad for small errors).
pub const RESIDUAL_ROT_TOL: f64 = 1e-6;
/// Below this distance of the tool point from the line through the RCM along the tool x-axis
/// (|r5 x w|, eq. 13), the direction n of eq. 13 is undefined, m.
pub const DEGENERATE_M: f64 = 1e-9;
/// Tolerance of the theta6 pre-filter of [`SlaveKinematics::ik`] (looser than
/// [`RESIDUAL_ROT_TOL`], so it never drops a candidate the rotation check would accept).
const PREFILTER_TOL: f64 = 4.0 * RESIDUAL_ROT_TOL;
/// Slack on the joint limits for values that differ from a limit by rounding only (the value is
/// then clamped onto the limit), rad or m.
const LIMIT_SLACK: f64 = 1e-12;

/// Why the slave IK (or a joint check) refused.
///
/// Safety reaction, every variant: the slave IK stage publishes no new joint command for the arm
/// (flag `HOLD`, this code in `error`); the drives hold the last good command.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The target pose, `near` or the joint vector contains NaN or infinity.
    /// Reaction: hold the last good command.
    #[error("slave IK input is not finite")]
    NonFinite,
    /// The target rotation is not a rotation: max(|R^T R - I|, |det R - 1|) = `error` above
    /// [`ORTHONORMAL_TOL`]. Reaction: hold the last good command.
    #[error("target rotation is not orthonormal (error {error:e})")]
    NotOrthonormal {
        /// The deviation from orthonormality.
        error: f64,
    },
    /// The wrist (pitch axis point) would be `distance_m` from the RCM, less than the configured
    /// `limits.rcm_min_distance_m` (the instrument would withdraw into the trocar). When the
    /// target tool point itself is that close, `distance_m` is the RCM to tool point distance,
    /// an upper bound of the wrist distance of any configuration reaching it.
    /// Reaction: hold the last good command.
    #[error("wrist {distance_m:.4} m from the RCM, closer than the minimum {min_m:.4} m")]
    TooCloseToRcm {
        /// Distance RCM to wrist, m.
        distance_m: f64,
        /// The minimum, m.
        min_m: f64,
    },
    /// The wrist geometry is singular: the tool x-axis points at the RCM (eq. 13 undefined) or a
    /// subproblem is degenerate. Reaction: hold the last good command.
    #[error("degenerate wrist configuration (eq. 13 or a subproblem is undefined)")]
    DegenerateWrist,
    /// The solution violates a joint limit (`joint` 0..=5, theta3 in m, others in rad).
    /// Reaction: hold the last good command.
    #[error("joint {joint} = {value} outside {min}..{max}")]
    OutsideLimits {
        /// Joint index 0..=5.
        joint: usize,
        /// Solution value (rad, or m for joint 2).
        value: f64,
        /// Lower limit.
        min: f64,
        /// Upper limit.
        max: f64,
    },
    /// The target is not reachable by the RCM-constrained arm: the tool point is within l5 of the
    /// line through the RCM along the tool x-axis (the pose needs |pitch| >= 90 deg, eq. 13), or
    /// no subproblem solution reproduces the target by FK within [`RESIDUAL_POS_TOL_M`] /
    /// [`RESIDUAL_ROT_TOL`]. Reaction: hold the last good command.
    #[error("target pose not reachable through the RCM")]
    NoSolution,
}

impl IkError {
    /// Nonzero code for the sample's `error` field, unique in this crate (401..=406).
    pub fn code(&self) -> u32 {
        match self {
            Self::NonFinite => 401,
            Self::NotOrthonormal { .. } => 402,
            Self::TooCloseToRcm { .. } => 403,
            Self::DegenerateWrist => 404,
            Self::OutsideLimits { .. } => 405,
            Self::NoSolution => 406,
        }
    }
}

/// Forward and inverse kinematics of one slave instrument manipulator (eqs. 6-21).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveKinematics {
    b: f64,
    l4: f64,
    l5: f64,
    q_min: [f64; 6],
    q_max: [f64; 6],
    rcm_min: f64,
}

/// Maximum absolute entry of a 3x3 matrix.
fn max_abs(m: &Matrix3<f64>) -> f64 {
    m.iter().fold(0.0f64, |a, v| a.max(v.abs()))
}

/// Rz(a) Ry(b) Rx(c), the wrist rotation of eq. 17, from the (sin, cos) of a, b and c.
fn rzyx((sa, ca): (f64, f64), (sb, cb): (f64, f64), (sc, cc): (f64, f64)) -> Matrix3<f64> {
    Matrix3::new(
        ca * cb,
        ca * sb * sc - sa * cc,
        ca * sb * cc + sa * sc,
        sa * cb,
        sa * sb * sc + ca * cc,
        sa * sb * cc - ca * sc,
        -sb,
        cb * sc,
        cb * cc,
    )
}

impl SlaveKinematics {
    /// Builds the kinematics (eqs. 6-9) for geometry `g` (b in m, any finite value; l4 and l5
    /// in m, both positive) and limits `limits` (theta3 in m, others in rad;
    /// `rcm_min_distance_m` in m, positive), as validated by `Config::validate`.
    pub fn new(g: &SlaveGeometry, limits: &SlaveLimits) -> Self {
        Self {
            b: g.b_m,
            l4: g.l4_m,
            l5: g.l5_m,
            q_min: limits.q_min,
            q_max: limits.q_max,
            rcm_min: limits.rcm_min_distance_m,
        }
    }

    /// The remote centre of motion r_s = (b, 0, 0) in the slave frame S, m (eq. 12).
    pub fn rcm(&self) -> Vector3<f64> {
        Vector3::new(self.b, 0.0, 0.0)
    }

    /// Closed-form forward kinematics (eq. 10 evaluated: appendix 2), with the erratum: the
    /// printed r_sij is the entry R_s[j][i] (row j, column i), i.e.
    /// R_s = Rx(t1) Ry(t2) Rz(t4) Ry(t5) Rx(t6).
    ///
    /// `q`: theta1, theta2 (rad), theta3 (m), theta4..theta6 (rad); any finite values (limits are
    /// checked by [`Self::check_joints`]). Returns the tool frame in S, position in m. NaN in
    /// `q` propagates: check first. Per-cycle, allocation-free.
    pub fn fk(&self, q: &[f64; 6]) -> Rigid {
        let sc = [
            q[0].sin_cos(),
            q[1].sin_cos(),
            (0.0, 1.0),
            q[3].sin_cos(),
            q[4].sin_cos(),
            q[5].sin_cos(),
        ];
        self.closed_form(&sc, q[2])
    }

    /// Appendix 2 from the (sin, cos) of theta1, theta2, theta4, theta5, theta6 (`sc[2]` is
    /// unused) and theta3 in m: the body of [`Self::fk`], shared with the IK's own check.
    fn closed_form(&self, sc: &[(f64, f64); 6], t3: f64) -> Rigid {
        let [(s1, c1), (s2, c2), _, (s4, c4), (s5, c5), (s6, c6)] = *sc;
        // The appendix entries as printed.
        let r11 = c2 * c4 * c5 - s2 * s5;
        let r12 = s1 * s2 * c4 * c5 + c1 * s4 * c5 + s1 * c2 * s5;
        let r13 = s1 * s4 * c5 - c1 * (s2 * c4 * c5 + c2 * s5);
        let r21 = s2 * c5 * s6 + c2 * (c4 * s5 * s6 - s4 * c6);
        let r22 =
            c1 * (c4 * c6 + s4 * s5 * s6) - s1 * (s2 * s4 * c6 + (c2 * c5 - s2 * c4 * s5) * s6);
        let r23 =
            c6 * (s1 * c4 + c1 * s2 * s4) + (s1 * s4 * s5 + c1 * (c2 * c5 - s2 * c4 * s5)) * s6;
        let r31 = s2 * c5 * c6 + c2 * (c4 * s5 * c6 + s4 * s6);
        let r32 = c4 * (s1 * s2 * s5 * c6 - c1 * s6) - s1 * c2 * c5 * c6
            + s4 * (c1 * s5 * c6 + s1 * s2 * s6);
        let r33 =
            s1 * (s4 * s5 * c6 - c4 * s6) + c1 * (c2 * c5 * c6 - s2 * (c4 * s5 * c6 + s4 * s6));
        // Transposed (erratum): Matrix3::new takes rows.
        let r = Matrix3::new(r11, r21, r31, r12, r22, r32, r13, r23, r33);
        let (l4, l5) = (self.l4, self.l5);
        let depth = l4 + t3 + l5 * c5;
        let p = Vector3::new(
            self.b + depth * s2 + l5 * c2 * c4 * s5,
            l5 * (s1 * s2 * c4 + c1 * s4) * s5 - c2 * depth * s1,
            l5 * s1 * s4 * s5 + c1 * (c2 * depth - l5 * s2 * c4 * s5),
        );
        Rigid { r, p }
    }

    /// Product of exponentials, eqs. 6-10: w1 = w6 = x, w2 = w5 = y, w4 = z, v3 = z (prismatic);
    /// q1 = 0, q2 = q3 = q4 = (b, 0, 0), q5 = (b, 0, l4), q6 = (b, 0, l4 + l5);
    /// g_sst(0) = [I, (b, 0, l4 + l5)]. `q` as in [`Self::fk`]. The reference for the closed
    /// form (equal within 1e-12); allocation-free.
    pub fn fk_poe(&self, q: &[f64; 6]) -> Rigid {
        let (x, y, z) = (Vector3::x(), Vector3::y(), Vector3::z());
        let rs = self.rcm();
        let q5 = Vector3::new(self.b, 0.0, self.l4);
        let q6 = Vector3::new(self.b, 0.0, self.l4 + self.l5);
        let g0 = Rigid {
            r: Matrix3::identity(),
            p: q6,
        };
        revolute(&x, &Vector3::zeros(), q[0])
            .compose(&revolute(&y, &rs, q[1]))
            .compose(&prismatic(&z, q[2]))
            .compose(&revolute(&z, &rs, q[3]))
            .compose(&revolute(&y, &q5, q[4]))
            .compose(&revolute(&x, &q6, q[5]))
            .compose(&g0)
    }

    /// Checks a joint vector (eqs. 6-10 domain): finite, the wrist at least
    /// `rcm_min_distance_m` from the RCM (l4 + theta3, m), every joint within
    /// `limits.q_min..=q_max` (theta3 in m, others rad).
    pub fn check_joints(&self, q: &[f64; 6]) -> Result<(), IkError> {
        if q.iter().any(|v| !v.is_finite()) {
            return Err(IkError::NonFinite);
        }
        let depth = self.l4 + q[2];
        if depth < self.rcm_min {
            return Err(IkError::TooCloseToRcm {
                distance_m: depth,
                min_m: self.rcm_min,
            });
        }
        for (joint, &value) in q.iter().enumerate() {
            let (min, max) = (self.q_min[joint], self.q_max[joint]);
            if !(min..=max).contains(&value) {
                return Err(IkError::OutsideLimits {
                    joint,
                    value,
                    min,
                    max,
                });
            }
        }
        Ok(())
    }

    /// The representative of the rotary angle `theta` (rad) modulo 2 pi inside the limits of
    /// `joint` nearest to `near` (rad); when none is inside, the one nearest to `near`.
    fn wrap_into(&self, joint: usize, theta: f64, near: f64) -> f64 {
        let (min, max) = (self.q_min[joint], self.q_max[joint]);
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

    /// Clamps the joints `joints` of `q` within rounding of a limit onto it, and reports the
    /// first violated limit (values in rad, theta3 in m).
    fn limit(&self, q: &mut [f64; 6], joints: core::ops::Range<usize>) -> Result<(), IkError> {
        for joint in joints {
            let value = q[joint];
            let (min, max) = (self.q_min[joint], self.q_max[joint]);
            if !(value >= min - LIMIT_SLACK && value <= max + LIMIT_SLACK) {
                return Err(IkError::OutsideLimits {
                    joint,
                    value,
                    min,
                    max,
                });
            }
            q[joint] = value.clamp(min, max);
        }
        Ok(())
    }

    /// Inverse kinematics, eqs. 11-21: the joints [theta1, theta2 (rad), theta3 (m), theta4,
    /// theta5, theta6 (rad)] with FK = `target`.
    ///
    /// `target`: g_d = [w v u r; 0 1] of eq. 11, tool frame in S, position in m; its rotation
    /// must be orthonormal within [`ORTHONORMAL_TOL`] (it is re-orthonormalised, keeping w).
    /// `near`: the current joints (same units): among the solutions, the one within the limits
    /// nearest to `near` is returned, rotary angles taken modulo 2 pi into the limits (so a roll
    /// near +-pi never jumps by a turn).
    ///
    /// Steps: eq. 12 r5 = r - r_s; eq. 13 n = unit(r5 - (r5.w) w), r4 = r5 - l5 n (the wrist
    /// relative to the RCM, at least `rcm_min_distance_m` long); eq. 14
    /// r4/|r4| = (s2, -s1 c2, c1 c2) gives theta1, theta2 and theta3 = |r4| - l4; eq. 17
    /// g1 = e^{-xi3 t3} e^{-xi2 t2} e^{-xi1 t1} g_d g_sst(0)^-1; eqs. 18-20 subproblem 3 on
    /// p_r = (b, l5, l4 + l5) and the wrist centre p_w = (b, 0, l4) gives theta6; eq. 21
    /// subproblem 2 gives theta4, theta5 (applied, for conditioning over the whole pitch range,
    /// to the point p_r2 = e^{-xi6 t6} (p_w + l5 x), for which eq. 21 holds as for any point).
    /// Every candidate is verified by FK against the target (within [`RESIDUAL_POS_TOL_M`] and
    /// [`RESIDUAL_ROT_TOL`]): a wrong answer is never returned.
    ///
    /// The part of r5 perpendicular to w has length (l4 + theta3) cos(theta5) + l5, so a pose
    /// where it is not longer than l5 needs |theta5| >= 90 deg: [`IkError::NoSolution`].
    /// Per-cycle, allocation-free.
    pub fn ik(&self, target: &Rigid, near: &[f64; 6]) -> Result<[f64; 6], IkError> {
        let finite = target
            .r
            .iter()
            .chain(target.p.iter())
            .all(|v| v.is_finite())
            && near.iter().all(|v| v.is_finite());
        if !finite {
            return Err(IkError::NonFinite);
        }
        let rd = target.r;
        let ortho = max_abs(&(rd.transpose() * rd - Matrix3::identity()))
            .max((rd.determinant() - 1.0).abs());
        if ortho.is_nan() || ortho > ORTHONORMAL_TOL {
            return Err(IkError::NotOrthonormal { error: ortho });
        }
        // Re-orthonormalise (Gram-Schmidt, keeping the tool x-axis w of eq. 13).
        let w = rd.column(0).normalize();
        let v0 = rd.column(1).into_owned();
        let v = (v0 - w * w.dot(&v0)).normalize();
        let u = w.cross(&v);
        let goal = Rigid {
            r: Matrix3::from_columns(&[w, v, u]),
            p: target.p,
        };

        // Eq. 12. Any wrist is at most |r5| from the RCM (|r5|^2 = D^2 + l5^2 + 2 D l5 c5).
        let rs = self.rcm();
        let r5 = goal.p - rs;
        let r5_norm = r5.norm();
        if r5_norm < self.rcm_min {
            return Err(IkError::TooCloseToRcm {
                distance_m: r5_norm,
                min_m: self.rcm_min,
            });
        }
        // Eq. 13: n is the unit of w x (r5 x w), the part of r5 perpendicular to w.
        let perp = r5 - w * w.dot(&r5);
        let perp_norm = perp.norm();
        if perp_norm.is_nan() || perp_norm <= DEGENERATE_M {
            return Err(IkError::DegenerateWrist);
        }
        if perp_norm <= self.l5 {
            return Err(IkError::NoSolution);
        }
        let n = perp / perp_norm;
        let r4 = r5 - n * self.l5;
        let dist = r4.norm();
        if dist < self.rcm_min {
            return Err(IkError::TooCloseToRcm {
                distance_m: dist,
                min_m: self.rcm_min,
            });
        }
        // Eq. 14: r4 / |r4| = Rx(t1) Ry(t2) z = (s2, -s1 c2, c1 c2), c2 >= 0.
        let s = r4 / dist;
        // |s| = 1: no overflow, a plain square root (hypot is slower).
        let c2 = (s.y * s.y + s.z * s.z).sqrt();
        let mut arm = [
            self.wrap_into(0, (-s.y).atan2(s.z), near[0]),
            self.wrap_into(1, s.x.atan2(c2), near[1]),
            dist - self.l4,
            0.0,
            0.0,
            0.0,
        ];
        self.limit(&mut arm, 0..3)?;
        let [t1, t2, t3, ..] = arm;

        // Eq. 17: g1 = e^{-xi3 t3} e^{-xi2 t2} e^{-xi1 t1} g_d g_sst(0)^-1. With
        // R12 = Rx(t1) Ry(t2) (its third column is s, eq. 14) and r_s on the theta1 axis:
        // g1 = [R12^T R_d, R12^T (r - r_s - R_d p6) + r_s - t3 z]. sin and cos of t1, t2 are
        // read off s (no trigonometry): s2 = s.x, c2 = |(s.y, s.z)|, s1 = -s.y / c2, c1 = s.z / c2.
        let (x, y, z) = (Vector3::x(), Vector3::y(), Vector3::z());
        let pw = Vector3::new(self.b, 0.0, self.l4);
        let p6 = Vector3::new(self.b, 0.0, self.l4 + self.l5);
        let (s1, c1) = if c2 > 0.0 {
            (-s.y / c2, s.z / c2)
        } else {
            (0.0, 1.0)
        };
        let s2 = s.x;
        let r12 = Matrix3::new(c2, 0.0, s2, s1 * s2, c1, -s1 * c2, -c1 * s2, s1, c1 * c2);
        let r12t = r12.transpose();
        let g1 = Rigid {
            r: r12t * goal.r,
            p: r12t * (goal.p - rs - goal.r * p6) + rs - z * t3,
        };

        // Eqs. 18-20: |e^{xi6 t6} p_r - p_w| = |g1 p_r - p_w|, subproblem 3 about the jaw axis.
        let pr = Vector3::new(self.b, self.l5, self.l4 + self.l5);
        let delta = (g1.apply(&pr) - pw).norm();
        let sols6 = subproblem3(&x, &p6, &pr, &pw, delta).ok_or(IkError::DegenerateWrist)?;

        // Eq. 21 for each theta6; every candidate verified on the rotation, then by FK.
        let p2 = pw + x * self.l5;
        let mut inside: Option<([f64; 6], f64)> = None;
        let mut outside: Option<(IkError, f64)> = None;
        for &t6 in sols6.iter() {
            let sc6 = t6.sin_cos();
            // Necessary condition (a cheap pre-filter; the rotation check below is stricter).
            // The shaft s = -s5 w + c5 n' and, by eqs. 13-14, s = ((r5.w) w + (|r5 x w| - l5) n)
            // / |r4|; the position needs n' = n, so the solution has c5 = (|r5 x w| - l5) / |r4|
            // > 0 (checked above). Then the third row of Rz Ry Rx, (-s5, c5 s6, c5 c6), puts
            // (g1.R[2][1], g1.R[2][2]) along (s6, c6): this drops the second subproblem-3 root
            // (pi - theta6) early.
            let (r21, r22) = (g1.r[(2, 1)], g1.r[(2, 2)]);
            if (sc6.0 * r22 - sc6.1 * r21).abs() > PREFILTER_TOL
                || sc6.0 * r21 + sc6.1 * r22 < -PREFILTER_TOL
            {
                continue;
            }
            // p_r2 = e^{-xi6 t6} p2 = p6 + Rx(-t6) (p2 - p6), p2 - p6 = (l5, 0, -l5).
            let pr2 = p6 + Vector3::new(self.l5, -self.l5 * sc6.0, -self.l5 * sc6.1);
            let q2 = g1.apply(&pr2);
            let points =
                subproblem2_points(&z, &y, &pw, &p2, &q2).ok_or(IkError::DegenerateWrist)?;
            for c in points.iter() {
                // Subproblem 2's intermediate point is c = p_w + Ry(t5) (l5 x), whose x offset is
                // l5 cos(t5): the branch with cos(t5) <= 0 puts the jaw axis on the wrong side
                // (2 l5 off, see above) and is skipped before any trigonometry.
                if c.x - pw.x <= 0.0 {
                    continue;
                }
                let t5 = subproblem1(&y, &pw, &p2, c).ok_or(IkError::DegenerateWrist)?;
                let t4 = subproblem1(&z, &pw, c, &q2).ok_or(IkError::DegenerateWrist)?;
                let sc4 = t4.sin_cos();
                let sc5 = t5.sin_cos();
                let wrist_err = max_abs(&(rzyx(sc4, sc5, sc6) - g1.r));
                if wrist_err.is_nan() || wrist_err > RESIDUAL_ROT_TOL {
                    continue;
                }
                let mut q = [
                    t1,
                    t2,
                    t3,
                    self.wrap_into(3, t4, near[3]),
                    self.wrap_into(4, t5, near[4]),
                    self.wrap_into(5, t6, near[5]),
                ];
                let limits = self.limit(&mut q, 3..6);
                // FK of the candidate (appendix 2 with the sines and cosines of its angles).
                let check = self.closed_form(&[(s1, c1), (s2, c2), (0.0, 1.0), sc4, sc5, sc6], t3);
                let pos_err = (check.p - goal.p).norm();
                let rot_err = max_abs(&(check.r - goal.r));
                if !(pos_err <= RESIDUAL_POS_TOL_M && rot_err <= RESIDUAL_ROT_TOL) {
                    continue;
                }
                let d2: f64 = q
                    .iter()
                    .zip(near.iter())
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum();
                match limits {
                    Ok(()) if inside.is_none_or(|(_, d)| d2 < d) => inside = Some((q, d2)),
                    Err(e) if outside.is_none_or(|(_, d)| d2 < d) => outside = Some((e, d2)),
                    _ => {}
                }
            }
        }
        match (inside, outside) {
            (Some((q, _)), _) => Ok(q),
            (None, Some((e, _))) => Err(e),
            (None, None) => Err(IkError::NoSolution),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::actuators::{from_actuators, to_actuators};
    use microhand_types::config::Config;
    use microhand_types::screw::rot_exp;
    use proptest::prelude::*;

    fn setup() -> (SlaveKinematics, Config) {
        let cfg = Config::default_description().unwrap();
        (SlaveKinematics::new(&cfg.slave, &cfg.limits), cfg)
    }

    fn max_diff(a: &Rigid, b: &Rigid) -> f64 {
        max_abs(&(a.r - b.r)).max((a.p - b.p).amax())
    }

    /// Joint vectors over the whole joint space within the configured limits.
    fn joints() -> impl Strategy<Value = [f64; 6]> {
        let (_, cfg) = setup();
        let l = cfg.limits;
        let r = |i: usize| l.q_min[i]..=l.q_max[i];
        [r(0), r(1), r(2), r(3), r(4), r(5)]
    }

    #[test]
    fn zero_configuration_is_eq_9() {
        let (k, cfg) = setup();
        let g = cfg.slave;
        for f in [SlaveKinematics::fk, SlaveKinematics::fk_poe] {
            let g0 = f(&k, &[0.0; 6]);
            assert!(max_abs(&(g0.r - Matrix3::identity())) < 1e-15);
            assert!((g0.p - Vector3::new(g.b_m, 0.0, g.l4_m + g.l5_m)).amax() < 1e-15);
        }
        assert_eq!(k.rcm(), Vector3::new(g.b_m, 0.0, 0.0));
    }

    #[test]
    fn rcm_is_fixed_by_theta1_and_theta2() {
        // The shaft line always passes through r_s: the wrist point minus the RCM is along the
        // shaft direction Rx(t1) Ry(t2) z, whatever the joints.
        let (k, cfg) = setup();
        let q = [0.4, -0.7, 0.03, 1.1, 0.0, 0.0];
        let g = k.fk(&q);
        let shaft = rot_exp(&Vector3::x(), q[0]) * rot_exp(&Vector3::y(), q[1]) * Vector3::z();
        let expect = k.rcm() + shaft * (cfg.slave.l4_m + q[2] + cfg.slave.l5_m);
        assert!((g.p - expect).norm() < 1e-15);
    }

    #[test]
    fn printed_rotation_is_the_transpose() {
        // Erratum: R_s[1][0] (row 2, column 1) equals the printed r_s12.
        let (k, _) = setup();
        let q: [f64; 6] = [0.3, 0.2, 0.0, 0.5, 0.4, 0.1];
        let (s1, c1) = q[0].sin_cos();
        let (s2, c2) = q[1].sin_cos();
        let (s4, c4) = q[3].sin_cos();
        let (s5, c5) = q[4].sin_cos();
        let printed_r12 = s1 * s2 * c4 * c5 + c1 * s4 * c5 + s1 * c2 * s5;
        assert!((k.fk_poe(&q).r[(1, 0)] - printed_r12).abs() < 1e-15);
    }

    #[test]
    fn ik_hand_worked_zero_and_roll_wrap() {
        let (k, cfg) = setup();
        let q = k.ik(&k.fk(&[0.0; 6]), &[0.0; 6]).unwrap();
        assert!(q.iter().all(|v| v.abs() < 1e-12), "{q:?}");
        // Roll at its limit region: the answer is inside the limits whatever `near` says.
        let lim = cfg.limits.q_max[3];
        let q0 = [0.1, 0.1, 0.0, lim - 1e-3, 0.2, 0.3];
        let q = k.ik(&k.fk(&q0), &[0.1, 0.1, 0.0, -lim, 0.2, 0.3]).unwrap();
        assert!((q[3] - q0[3]).abs() < 1e-9);
    }

    #[test]
    fn error_non_finite() {
        let (k, _) = setup();
        let mut g = k.fk(&[0.0; 6]);
        assert_eq!(k.ik(&g, &[f64::NAN; 6]), Err(IkError::NonFinite));
        g.p.x = f64::INFINITY;
        assert_eq!(k.ik(&g, &[0.0; 6]), Err(IkError::NonFinite));
        assert_eq!(
            k.check_joints(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]),
            Err(IkError::NonFinite)
        );
    }

    #[test]
    fn error_not_orthonormal() {
        let (k, _) = setup();
        let mut g = k.fk(&[0.1, 0.2, 0.0, 0.3, 0.4, 0.5]);
        g.r[(0, 0)] += 1e-3;
        assert!(
            matches!(k.ik(&g, &[0.0; 6]), Err(IkError::NotOrthonormal { error }) if error > 1e-4)
        );
        // A reflection is orthogonal but not a rotation.
        let mut g = k.fk(&[0.0; 6]);
        g.r = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        assert!(matches!(
            k.ik(&g, &[0.0; 6]),
            Err(IkError::NotOrthonormal { .. })
        ));
        // Tiny rounding-level errors are accepted.
        let mut g = k.fk(&[0.1, 0.2, 0.0, 0.3, 0.4, 0.5]);
        g.r[(0, 0)] += 1e-9;
        assert!(k.ik(&g, &[0.0; 6]).is_ok());
    }

    #[test]
    fn error_too_close_to_rcm() {
        let (k, cfg) = setup();
        let min = cfg.limits.rcm_min_distance_m;
        // Tool point l5 + 0.035 m beyond the RCM along the shaft: the wrist would be 0.035 m
        // from the RCM, inside the trocar.
        let g = Rigid {
            r: Matrix3::identity(),
            p: k.rcm() + Vector3::new(0.0, 0.0, 0.035 + cfg.slave.l5_m),
        };
        let e = k.ik(&g, &[0.0; 6]).unwrap_err();
        assert!(
            matches!(e, IkError::TooCloseToRcm { distance_m, min_m }
                if (distance_m - 0.035).abs() < 1e-12 && min_m == min),
            "{e:?}"
        );
        // The tool point itself closer than the minimum (here at the RCM).
        let g = Rigid {
            r: Matrix3::identity(),
            p: k.rcm(),
        };
        let e = k.ik(&g, &[0.0; 6]).unwrap_err();
        assert!(matches!(e, IkError::TooCloseToRcm { distance_m, .. } if distance_m == 0.0));
        let e = k
            .check_joints(&[0.0, 0.0, -cfg.slave.l4_m + 0.01, 0.0, 0.0, 0.0])
            .unwrap_err();
        assert!(matches!(e, IkError::TooCloseToRcm { .. }));
    }

    #[test]
    fn error_degenerate_wrist() {
        let (k, _) = setup();
        // The tool x-axis points straight at the RCM: eq. 13 has no direction n.
        let p = k.rcm() + Vector3::new(0.0, 0.0, 0.1);
        let r = rot_exp(&Vector3::y(), -core::f64::consts::FRAC_PI_2); // x -> z
        let e = k.ik(&Rigid { r, p }, &[0.0; 6]).unwrap_err();
        assert_eq!(e, IkError::DegenerateWrist);
    }

    #[test]
    fn error_outside_limits() {
        let (k, cfg) = setup();
        let lim = cfg.limits;
        // theta1 beyond its limit: reachable geometrically, refused by the limits.
        let q = [lim.q_max[0] + 0.2, 0.1, 0.0, 0.3, 0.2, 0.1];
        let e = k.ik(&k.fk(&q), &q).unwrap_err();
        assert!(
            matches!(e, IkError::OutsideLimits { joint: 0, .. }),
            "{e:?}"
        );
        // Insertion beyond theta3_max.
        let q = [0.0, 0.0, lim.q_max[2] + 0.01, 0.0, 0.0, 0.0];
        let e = k.ik(&k.fk(&q), &q).unwrap_err();
        assert!(
            matches!(e, IkError::OutsideLimits { joint: 2, .. }),
            "{e:?}"
        );
        // Yaw beyond its limit.
        let q = [0.0, 0.0, 0.0, 0.0, 0.0, lim.q_max[5] + 0.05];
        let e = k.ik(&k.fk(&q), &q).unwrap_err();
        assert!(
            matches!(e, IkError::OutsideLimits { joint: 5, .. }),
            "{e:?}"
        );
        let e = k
            .check_joints(&[0.0, 0.0, 0.0, 0.0, lim.q_min[4] - 0.1, 0.0])
            .unwrap_err();
        assert!(matches!(e, IkError::OutsideLimits { joint: 4, .. }));
        assert_eq!(k.check_joints(&[0.0; 6]), Ok(()));
    }

    #[test]
    fn error_no_solution() {
        let (k, cfg) = setup();
        // The jaw axis (tool x) passes within l5 of ... the tool point is 0.5 l5 off the line
        // through the RCM along w: the pose needs a pitch beyond 90 deg.
        let g = Rigid {
            r: Matrix3::identity(),
            p: k.rcm() + Vector3::new(0.1, 0.5 * cfg.slave.l5_m, 0.0),
        };
        assert_eq!(k.ik(&g, &[0.0; 6]), Err(IkError::NoSolution));
        // A pose made with a pitch of 94.5 deg: no configuration with |pitch| < 90 deg has it.
        let g = k.fk_poe(&[0.1, 0.1, 0.0, 0.2, 1.65, 0.3]);
        assert_eq!(k.ik(&g, &[0.0; 6]), Err(IkError::NoSolution));
    }

    #[test]
    fn ik_finds_the_configuration_within_the_pitch_range() {
        // A pose made with a pitch of 143 deg (and yaw 166 deg) is also reached with
        // |pitch| < 90 deg by another shaft direction (eq. 13 picks it; the yaw turns by pi):
        // the answer is exact and within the limits.
        let (k, _) = setup();
        let g = k.fk_poe(&[0.0, 0.0, 0.0, -2.0, 2.5, 2.9]);
        let q = k.ik(&g, &[0.0; 6]).unwrap();
        assert!(q[4].abs() < core::f64::consts::FRAC_PI_2);
        assert!(max_diff(&k.fk(&q), &g) < 1e-9);
        assert!(k.check_joints(&q).is_ok());
    }

    #[test]
    fn huge_inputs_are_refused_without_nan() {
        let (k, _) = setup();
        for big in [1e300, -1e300, 1e200, f64::MAX] {
            let g = Rigid {
                r: Matrix3::identity(),
                p: Vector3::new(big, big, big),
            };
            match k.ik(&g, &[big; 6]) {
                Ok(q) => panic!("huge target solved: {q:?}"),
                Err(IkError::OutsideLimits { value, .. }) => assert!(!value.is_nan()),
                Err(IkError::NotOrthonormal { error }) => assert!(!error.is_nan()),
                Err(IkError::TooCloseToRcm { distance_m, .. }) => assert!(!distance_m.is_nan()),
                Err(_) => {}
            }
        }
    }

    #[test]
    fn error_codes_are_unique_and_nonzero() {
        let all = [
            IkError::NonFinite,
            IkError::NotOrthonormal { error: 1.0 },
            IkError::TooCloseToRcm {
                distance_m: 0.0,
                min_m: 0.0,
            },
            IkError::DegenerateWrist,
            IkError::OutsideLimits {
                joint: 0,
                value: 0.0,
                min: 0.0,
                max: 0.0,
            },
            IkError::NoSolution,
        ];
        let mut codes: Vec<u32> = all.iter().map(IkError::code).collect();
        codes.extend([411, 412, 413]);
        assert!(codes.iter().all(|c| *c != 0));
        let mut dedup = codes.clone();
        dedup.sort_unstable();
        dedup.dedup();
        assert_eq!(dedup.len(), codes.len());
        assert_eq!(
            crate::actuators::ActuatorError::NonFinite { index: 0 }.code(),
            411
        );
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
        fn ik_inverts_fk(q in joints(), dq in proptest::array::uniform6(-0.05..0.05f64)) {
            let (k, _) = setup();
            let mut near = q;
            for i in 0..6 {
                near[i] += if i == 2 { dq[i] * 0.1 } else { dq[i] };
            }
            let got = k.ik(&k.fk(&q), &near).unwrap();
            for i in 0..6 {
                prop_assert!((got[i] - q[i]).abs() < 1e-9, "joint {i}: {} vs {}", got[i], q[i]);
            }
            prop_assert!(k.check_joints(&got).is_ok());
        }

        #[test]
        fn actuators_round_trip_over_the_joint_space(q in joints()) {
            let (_, cfg) = setup();
            let back = from_actuators(&cfg.slave, &to_actuators(&cfg.slave, &q).unwrap()).unwrap();
            for i in 0..6 {
                prop_assert!((back[i] - q[i]).abs() < 1e-12);
            }
        }

        #[test]
        fn ik_never_returns_a_wrong_answer(
            q in joints(),
            dp in proptest::array::uniform3(-0.02..0.02f64),
            rv in proptest::array::uniform3(-0.5..0.5f64),
        ) {
            // Arbitrary poses around the workspace: either refused, or exact.
            let (k, _) = setup();
            let g = k.fk(&q);
            let rot = nalgebra::Rotation3::new(Vector3::from(rv)).into_inner();
            let target = Rigid { r: rot * g.r, p: g.p + Vector3::from(dp) };
            if let Ok(sol) = k.ik(&target, &q) {
                let back = k.fk(&sol);
                prop_assert!((back.p - target.p).norm() < 1e-6);
                prop_assert!(max_abs(&(back.r - target.r)) < 1e-6);
                prop_assert!(k.check_joints(&sol).is_ok());
            }
        }
    }
}
