//! Forward kinematics of the 7-DOF master manipulator (paper eqs. 1-5 and appendix 1).
//!
//! Joints theta1..theta3 position the handle, theta4..theta6 orient it (their axes meet at the
//! wrist point), the 7th DOF is the grip. Joint 2 is driven through a parallelogram, so the
//! position depends on the *relative* angle theta2 - theta1 (eq. 5), and theta1, theta3 do not
//! turn the handle: R_m = Rz(theta2) Rz(theta4) Rx(theta5) Rz(theta6) (the printed appendix
//! rotation is garbled; this is the reading of `shared/design/paper-notes.md`).
//!
//! [`MasterKinematics::fk`] is the closed form of appendix 1, used every cycle;
//! [`MasterKinematics::fk_poe`] is the product of exponentials of eqs. 1-5, kept as the
//! reference the closed form is tested against. Both are allocation-free. Units: metres, radians.
//!
//! ```
//! use microhand_master::kinematics::MasterKinematics;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let kin = MasterKinematics::new(&cfg.master);
//! let g = kin.fk(&[0.0; 6]);
//! // zero configuration, eq. 4: g_mst(0) = [I, (l1 - l3, -l2, 0)]
//! assert!((g.p.x - (cfg.master.l1_m - cfg.master.l3_m)).abs() < 1e-15);
//! assert!((g.p.y + cfg.master.l2_m).abs() < 1e-15);
//! ```

use microhand_types::config::MasterGeometry;
use microhand_types::screw::{Rigid, revolute, rot_exp};
use nalgebra::{Matrix3, Vector3};

/// A master reading refused by [`MasterKinematics::check`].
///
/// Safety reaction, every variant: the master stage marks the arm invalid (`HOLD`,
/// `INPUT_REJECTED`) and the slave holds its last good command; the reading is never used.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum MasterError {
    /// A joint reading is NaN or infinite (`joint` 0..=5 = theta1..theta6, 6 = the grip).
    /// Reaction: the reading is dropped, the slave holds its last good command.
    #[error("master joint {joint} is not a finite number")]
    NonFinite {
        /// Joint index: 0..=5 = theta1..theta6, 6 = grip.
        joint: usize,
    },
    /// A joint reading is outside the configured limits `master.q_min_rad..q_max_rad`
    /// (a sensor fault or a device outside its calibrated range).
    /// Reaction: the reading is dropped, the slave holds its last good command.
    #[error("master joint {joint} = {value} rad is outside {min}..{max} rad")]
    OutOfRange {
        /// Joint index 0..=5 (theta1..theta6).
        joint: usize,
        /// The reading, rad.
        value: f64,
        /// Lower limit, rad.
        min: f64,
        /// Upper limit, rad.
        max: f64,
    },
    /// The grip angle is outside `master.grip_range_rad`.
    /// Reaction: the reading is dropped, the slave holds its last good command.
    #[error("master grip {value} rad is outside its range")]
    GripOutOfRange {
        /// The grip reading, rad (finite).
        value: f64,
    },
}

impl MasterError {
    /// Nonzero code for the sample's `error` field, unique in this crate (101..=103; the master
    /// stage's own codes are 100 and 200..).
    pub fn code(&self) -> u32 {
        match self {
            Self::NonFinite { .. } => 101,
            Self::OutOfRange { .. } => 102,
            Self::GripOutOfRange { .. } => 103,
        }
    }
}

/// The master forward kinematics for one geometry (eqs. 1-5).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterKinematics {
    l1: f64,
    l2: f64,
    l3: f64,
    q_min: [f64; 6],
    q_max: [f64; 6],
    grip: [f64; 2],
}

impl MasterKinematics {
    /// Builds the kinematics of eqs. 1-4 from the geometry: link lengths l1, l2, l3 in m
    /// (validated by `Config::validate`: l1, l2 in 0.05..1 m, l3 in 0..1 m), joint limits in rad,
    /// grip range in rad.
    pub fn new(g: &MasterGeometry) -> Self {
        Self {
            l1: g.l1_m,
            l2: g.l2_m,
            l3: g.l3_m,
            q_min: g.q_min_rad,
            q_max: g.q_max_rad,
            grip: g.grip_range_rad,
        }
    }

    /// Closed-form forward kinematics, appendix 1 (the per-cycle path; eq. 5 evaluated):
    ///
    /// p_m = (l1 c1 + l2 s2 c3 - l3 c2, l1 s1 - l2 c2 c3 - l3 s2, -l2 s3),
    /// R_m = Rz(theta2 + theta4) Rx(theta5) Rz(theta6) expanded as in the appendix.
    ///
    /// `q`: theta1..theta6, rad, finite (any value; the limits are checked by [`Self::check`]).
    /// Returns the handle frame H in the master base frame M, position in m. NaN in `q`
    /// propagates: call [`Self::check`] first (the master stage does).
    pub fn fk(&self, q: &[f64; 6]) -> Rigid {
        let (s1, c1) = q[0].sin_cos();
        let (s2, c2) = q[1].sin_cos();
        let (s3, c3) = q[2].sin_cos();
        let (s4, c4) = q[3].sin_cos();
        let (s5, c5) = q[4].sin_cos();
        let (s6, c6) = q[5].sin_cos();
        // cos and sin of theta2 + theta4, written as the appendix does.
        let c24 = c2 * c4 - s2 * s4;
        let s24 = s2 * c4 + c2 * s4;
        let r = Matrix3::new(
            c24 * c6 - s24 * c5 * s6,
            -c24 * s6 - s24 * c5 * c6,
            s24 * s5,
            s24 * c6 + c24 * c5 * s6,
            -s24 * s6 + c24 * c5 * c6,
            -c24 * s5,
            s5 * s6,
            s5 * c6,
            c5,
        );
        let p = Vector3::new(
            self.l1 * c1 + self.l2 * s2 * c3 - self.l3 * c2,
            self.l1 * s1 - self.l2 * c2 * c3 - self.l3 * s2,
            -self.l2 * s3,
        );
        Rigid { r, p }
    }

    /// Product of exponentials, eqs. 1-5: twists of eqs. 1-3 (w1 = w2 = w4 = w6 = z,
    /// w3 = w5 = x; q1 = 0, q2 = q3 = (l1, 0, 0), q4 = q5 = q6 = (l1 - l3, -l2, 0)) and
    /// g_mst(0) of eq. 4. Position: e^{xi1 theta1} e^{xi2 (theta2 - theta1)} e^{xi3 theta3}
    /// e^{xi4 theta4} e^{xi5 theta5} e^{xi6 theta6} g_mst(0) (the parallelogram makes joint 2
    /// enter as theta2 - theta1; the wrist twists fix the wrist point). Rotation (eq. 5):
    /// e^{w2 theta2} e^{w4 theta4} e^{w5 theta5} e^{w6 theta6}.
    ///
    /// `q`: theta1..theta6, rad. The reference implementation for [`Self::fk`] (equal within
    /// 1e-12); allocation-free but slower.
    pub fn fk_poe(&self, q: &[f64; 6]) -> Rigid {
        let z = Vector3::z();
        let x = Vector3::x();
        let q2 = Vector3::new(self.l1, 0.0, 0.0);
        let qw = Vector3::new(self.l1 - self.l3, -self.l2, 0.0);
        let g0 = Rigid {
            r: Matrix3::identity(),
            p: qw,
        };
        let chain = revolute(&z, &Vector3::zeros(), q[0])
            .compose(&revolute(&z, &q2, q[1] - q[0]))
            .compose(&revolute(&x, &q2, q[2]))
            .compose(&revolute(&z, &qw, q[3]))
            .compose(&revolute(&x, &qw, q[4]))
            .compose(&revolute(&z, &qw, q[5]))
            .compose(&g0);
        let r = rot_exp(&z, q[1]) * rot_exp(&z, q[3]) * rot_exp(&x, q[4]) * rot_exp(&z, q[5]);
        Rigid { r, p: chain.p }
    }

    /// Validates one master reading before it is used (eqs. 1-5 domain): every joint finite and
    /// within `q_min_rad..=q_max_rad` (rad), the grip finite and within `grip_range_rad` (rad).
    pub fn check(&self, q: &[f64; 6], grip_rad: f64) -> Result<(), MasterError> {
        for (joint, &value) in q.iter().enumerate() {
            if !value.is_finite() {
                return Err(MasterError::NonFinite { joint });
            }
            let (min, max) = (self.q_min[joint], self.q_max[joint]);
            if !(min..=max).contains(&value) {
                return Err(MasterError::OutOfRange {
                    joint,
                    value,
                    min,
                    max,
                });
            }
        }
        if !grip_rad.is_finite() {
            return Err(MasterError::NonFinite { joint: 6 });
        }
        if !(self.grip[0]..=self.grip[1]).contains(&grip_rad) {
            return Err(MasterError::GripOutOfRange { value: grip_rad });
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use proptest::prelude::*;

    fn kin() -> (MasterKinematics, MasterGeometry) {
        let cfg = Config::default_description().unwrap();
        (MasterKinematics::new(&cfg.master), cfg.master)
    }

    fn max_diff(a: &Rigid, b: &Rigid) -> f64 {
        (a.r - b.r).amax().max((a.p - b.p).amax())
    }

    fn joints() -> impl Strategy<Value = [f64; 6]> {
        let (_, g) = kin();
        let r = |i: usize| g.q_min_rad[i]..=g.q_max_rad[i];
        [r(0), r(1), r(2), r(3), r(4), r(5)]
    }

    #[test]
    fn zero_configuration_is_eq_4() {
        let (k, g) = kin();
        for f in [MasterKinematics::fk, MasterKinematics::fk_poe] {
            let g0 = f(&k, &[0.0; 6]);
            assert!((g0.r - Matrix3::identity()).amax() < 1e-15);
            assert!((g0.p - Vector3::new(g.l1_m - g.l3_m, -g.l2_m, 0.0)).amax() < 1e-15);
        }
    }

    #[test]
    fn hand_worked_position() {
        // theta1 = 90 deg, theta2 = 90 deg (parallelogram relative angle 0), theta3 = 0:
        // p = l1 (0, 1, 0) + Rz(90) (-l3, -l2, 0) = (l2, l1 - l3, 0).
        let (k, g) = kin();
        let h = core::f64::consts::FRAC_PI_2;
        let p = k.fk(&[h, h, 0.0, 0.0, 0.0, 0.0]).p;
        assert!((p - Vector3::new(g.l2_m, g.l1_m - g.l3_m, 0.0)).amax() < 1e-15);
        // theta3 = 90 deg turns the l2 link down: p = (l1 - l3, 0, -l2).
        let p = k.fk(&[0.0, 0.0, h, 0.0, 0.0, 0.0]).p;
        assert!((p - Vector3::new(g.l1_m - g.l3_m, 0.0, -g.l2_m)).amax() < 1e-15);
    }

    #[test]
    fn theta1_and_theta3_do_not_turn_the_handle() {
        let (k, _) = kin();
        let a = k.fk(&[0.3, 0.2, -0.4, 0.5, 0.6, 0.7]);
        let b = k.fk(&[-0.9, 0.2, 0.8, 0.5, 0.6, 0.7]);
        assert!((a.r - b.r).amax() < 1e-15);
        assert!((a.p - b.p).amax() > 1e-3);
    }

    #[test]
    fn each_error_variant() {
        let (k, g) = kin();
        let mut q = [0.0; 6];
        assert_eq!(k.check(&q, 0.5), Ok(()));
        q[3] = f64::NAN;
        assert_eq!(k.check(&q, 0.5), Err(MasterError::NonFinite { joint: 3 }));
        q[3] = f64::INFINITY;
        assert_eq!(k.check(&q, 0.5), Err(MasterError::NonFinite { joint: 3 }));
        q[3] = 0.0;
        assert_eq!(
            k.check(&q, f64::NAN),
            Err(MasterError::NonFinite { joint: 6 })
        );
        q[1] = g.q_max_rad[1] + 0.01;
        assert_eq!(
            k.check(&q, 0.5),
            Err(MasterError::OutOfRange {
                joint: 1,
                value: q[1],
                min: g.q_min_rad[1],
                max: g.q_max_rad[1]
            })
        );
        q[1] = 0.0;
        assert_eq!(
            k.check(&q, -0.1),
            Err(MasterError::GripOutOfRange { value: -0.1 })
        );
        let codes = [
            MasterError::NonFinite { joint: 0 }.code(),
            MasterError::OutOfRange {
                joint: 0,
                value: 0.0,
                min: 0.0,
                max: 0.0,
            }
            .code(),
            MasterError::GripOutOfRange { value: 0.0 }.code(),
        ];
        assert!(codes.iter().all(|c| *c != 0));
        assert!(codes[0] != codes[1] && codes[1] != codes[2] && codes[0] != codes[2]);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn closed_form_equals_product_of_exponentials(q in joints()) {
            let (k, _) = kin();
            let d = max_diff(&k.fk(&q), &k.fk_poe(&q));
            prop_assert!(d < 1e-12, "difference {d}");
            prop_assert!(k.check(&q, 0.0).is_ok());
        }

        #[test]
        fn rotation_is_orthonormal_and_position_geometric(q in joints()) {
            let (k, g) = kin();
            let f = k.fk(&q);
            prop_assert!((f.r.transpose() * f.r - Matrix3::identity()).amax() < 1e-14);
            prop_assert!((f.r.determinant() - 1.0).abs() < 1e-14);
            // paper-notes: p = l1 (c1, s1, 0) + Rz(theta2) Rx(theta3) (-l3, -l2, 0)
            let p = Vector3::new(g.l1_m * q[0].cos(), g.l1_m * q[0].sin(), 0.0)
                + rot_exp(&Vector3::z(), q[1])
                    * rot_exp(&Vector3::x(), q[2])
                    * Vector3::new(-g.l3_m, -g.l2_m, 0.0);
            prop_assert!((f.p - p).amax() < 1e-14);
        }
    }
}
