//! The tendon map of the wrist: joints to tendon displacements to motor angles (paper eqs. 22-24
//! and 27), by least squares, and back.
//!
//! Eq. 27 (eq. 22 lost a row in print): s = A [theta5, theta6, theta4, grip]^T with
//!
//! ```text
//!        [  r1   0   0    0    ]   s1  pitch pair (motor 1)
//!        [ -r1   0   0    0    ]   s2
//!        [  r5   r3  0    r3/2 ]   s3  jaw half A (motor 2)
//!  A  =  [ -r7  -r3  0   -r3/2 ]   s4
//!        [  r4   r2  0   -r2/2 ]   s5  jaw half B (motor 3)
//!        [ -r6  -r2  0    r2/2 ]   s6
//!        [  0    0   r8   0    ]   s7  roll pair (motor 4)
//!        [  0    0  -r9   0    ]   s8
//! ```
//!
//! and eqs. 23-24: s = B theta_m, motor k driving the pair (s_{2k-1}, s_{2k}) with
//! s_{2k-1} = (r_mk / n_k) theta_mk, s_{2k} = -(r_mk / n_k) theta_mk. A pair is exactly consistent
//! only when its rows are opposite (r5 = r7, r4 = r6, r8 = r9); otherwise the motors are the
//! least-squares solution theta_m = B^+ A theta and the per-pair residual (the tendon length the
//! pretension must absorb) is reported and bounded. The matrices are factored once with faer at
//! construction and stored as fixed-size nalgebra matrices: the per-cycle calls never allocate.

use faer::Mat;
use microhand_types::config::TendonGeometry;
use nalgebra::{SMatrix, SVector, Vector4};

/// Smallest accepted ratio of the smallest to the largest singular value of B and of B^+ A.
pub const MIN_RCOND: f64 = 1e-9;

/// Wrist joint angles of one instrument (the slave's theta4..theta6 and the open/close angle).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct WristJoints {
    /// theta4, roll about the shaft, rad (paper: -170..170 deg).
    pub roll: f64,
    /// theta5, pitch, rad (-90..90 deg).
    pub pitch: f64,
    /// theta6, yaw (the jaw axis; the middle plane of the jaws), rad (-90..90 deg).
    pub yaw: f64,
    /// Open/close angle between the jaw halves, rad (0..80 deg).
    pub grip: f64,
}

/// One allocation (eqs. 27 and 23-24).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Allocation {
    /// Tendon displacements s1..s8 required by the joints (eq. 27), m.
    pub tendons_m: [f64; 8],
    /// Motor (rotor) angles theta_m1..theta_m4 (eq. 23), least squares, rad.
    pub motors_rad: [f64; 4],
    /// Per pair k (motor k + 1), the Euclidean norm of the least-squares residual of its two
    /// tendons, |s_pair - B theta_m|, m (>= 0; 0 when the pair's radii are equal).
    pub residual_m: [f64; 4],
}

/// A tendon-map or transmission error.
///
/// Safety reaction of the per-cycle variants: the tendon stage publishes no new drive targets for
/// the arm (flags `HOLD` | `TENDON_RESIDUAL`, this code in `error`); the drives hold the last good
/// targets. The construction variants stop the service before it starts.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum TendonError {
    /// An input is NaN or infinite, or so large that the result overflows: `index` of the
    /// offending (or, on overflow, the largest) input: roll, pitch, yaw, grip = 0..=3 for
    /// [`TendonMap::allocate`], the motor 0..=3 for [`TendonMap::inverse`], the drive 0..=6 for
    /// `Transmission::to_counts`. Reaction: hold the last good targets.
    #[error("tendon input {index} is not a finite number")]
    NonFinite {
        /// Index of the offending input.
        index: usize,
    },
    /// The least-squares residual of pair `pair` (0..=3 = motor 1..4) exceeds
    /// `tendon.residual_bound_m`: the pretension could not absorb it. Reaction: hold the last
    /// good targets.
    #[error("tendon pair {pair} residual {residual_m:e} m above the bound {bound_m:e} m")]
    Residual {
        /// Pair 0..=3 (motor 1..4).
        pair: usize,
        /// Its residual, m.
        residual_m: f64,
        /// The configured bound, m.
        bound_m: f64,
    },
    /// A geometry value is not a finite number > 0 (`what` names the key). Reaction: the
    /// service refuses to start.
    #[error("tendon geometry {what} = {value} must be a finite number > 0")]
    InvalidGeometry {
        /// The key, e.g. `tendon.pulley_radius_m`.
        what: &'static str,
        /// The value.
        value: f64,
    },
    /// The motor map B (eqs. 23-24) or the joints-to-motors map B^+ A (eq. 27) is singular or
    /// ill-conditioned (`rcond` = smallest / largest singular value below [`MIN_RCOND`]).
    /// Reaction: the service refuses to start.
    #[error("tendon map {what} is singular (rcond {rcond:e})")]
    Singular {
        /// Which matrix.
        what: &'static str,
        /// Its reciprocal condition number.
        rcond: f64,
    },
    /// A drive target does not fit an i32 encoder count (`drive` 0..=6 in
    /// [theta1, d, l, m1..m4] order). Reaction: hold the last good targets.
    #[error("drive {drive} target {counts:e} counts is out of the i32 range")]
    CountsOutOfRange {
        /// Drive index 0..=6.
        drive: usize,
        /// The rounded count.
        counts: f64,
    },
}

impl TendonError {
    /// Nonzero code for the sample's `error` field, unique in this crate (501..=505).
    pub fn code(&self) -> u32 {
        match self {
            Self::NonFinite { .. } => 501,
            Self::Residual { .. } => 502,
            Self::InvalidGeometry { .. } => 503,
            Self::Singular { .. } => 504,
            Self::CountsOutOfRange { .. } => 505,
        }
    }
}

/// The joints <-> tendons <-> motors map of one instrument (eqs. 22-24, 27).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TendonMap {
    /// A of eq. 27, 8 x 4, columns (theta5, theta6, theta4, grip), m/rad.
    a: SMatrix<f64, 8, 4>,
    /// B^+ A: joints (eq. 27 column order) to least-squares motor angles.
    motors_from_joints: SMatrix<f64, 4, 4>,
    /// (I - B B^+) A: joints to the tendon residual.
    residual_from_joints: SMatrix<f64, 8, 4>,
    /// (B^+ A)^-1: motor angles to joints (eq. 27 column order).
    joints_from_motors: SMatrix<f64, 4, 4>,
    bound_m: f64,
}

fn positive(what: &'static str, value: f64) -> Result<f64, TendonError> {
    if value.is_finite() && value > 0.0 {
        Ok(value)
    } else {
        Err(TendonError::InvalidGeometry { what, value })
    }
}

/// Pseudo-inverse of `m` by SVD (faer) and its reciprocal condition number.
fn pinv(m: &Mat<f64>, what: &'static str) -> Result<Mat<f64>, TendonError> {
    let svd = m
        .thin_svd()
        .map_err(|_| TendonError::Singular { what, rcond: 0.0 })?;
    let s = svd.S().column_vector();
    let n = s.nrows();
    let (largest, smallest) = if n == 0 { (0.0, 0.0) } else { (s[0], s[n - 1]) };
    let rcond = if largest > 0.0 {
        smallest / largest
    } else {
        0.0
    };
    if rcond.is_nan() || rcond < MIN_RCOND {
        return Err(TendonError::Singular { what, rcond });
    }
    Ok(svd.pseudoinverse())
}

/// Index of the element of largest magnitude.
fn largest(x: &[f64]) -> usize {
    let mut best = 0;
    for (i, v) in x.iter().enumerate() {
        if v.abs() > x[best].abs() {
            best = i;
        }
    }
    best
}

fn to_nalgebra<const R: usize, const C: usize>(m: &Mat<f64>) -> SMatrix<f64, R, C> {
    SMatrix::<f64, R, C>::from_fn(|i, j| m[(i, j)])
}

impl TendonMap {
    /// Builds eq. 27's A from the pulley radii r1..r9 (m, > 0), the motor map B of eqs. 23-24
    /// from the motor pulley radii r_m1..r_m4 (m, > 0) and gear ratios n1..n4 (> 0), and factors
    /// the least squares once (faer SVD): B^+, B^+ A and its inverse. `t.residual_bound_m`: the
    /// largest per-pair residual accepted, m (> 0).
    pub fn new(t: &TendonGeometry) -> Result<Self, TendonError> {
        let mut r = [0.0; 9];
        for (dst, &v) in r.iter_mut().zip(t.pulley_radius_m.iter()) {
            *dst = positive("tendon.pulley_radius_m", v)?;
        }
        let mut c = [0.0; 4];
        for (k, ck) in c.iter_mut().enumerate() {
            let rm = positive("tendon.motor_pulley_radius_m", t.motor_pulley_radius_m[k])?;
            let n = positive("tendon.gear_ratio", t.gear_ratio[k])?;
            *ck = rm / n;
        }
        let bound_m = positive("tendon.residual_bound_m", t.residual_bound_m)?;
        let [r1, r2, r3, r4, r5, r6, r7, r8, r9] = r;
        #[rustfmt::skip]
        let a = SMatrix::<f64, 8, 4>::from_row_slice(&[
             r1,  0.0, 0.0,  0.0,
            -r1,  0.0, 0.0,  0.0,
             r5,  r3,  0.0,  r3 / 2.0,
            -r7, -r3,  0.0, -r3 / 2.0,
             r4,  r2,  0.0, -r2 / 2.0,
            -r6, -r2,  0.0,  r2 / 2.0,
             0.0, 0.0, r8,   0.0,
             0.0, 0.0, -r9,  0.0,
        ]);
        // Eqs. 23-24: s_{2k-1} = c_k theta_mk, s_{2k} = -c_k theta_mk, c_k = r_mk / n_k.
        let b = Mat::<f64>::from_fn(8, 4, |i, j| {
            if i / 2 == j {
                if i % 2 == 0 { c[j] } else { -c[j] }
            } else {
                0.0
            }
        });
        let a_f = Mat::<f64>::from_fn(8, 4, |i, j| a[(i, j)]);
        let b_pinv = pinv(&b, "B (eqs. 23-24)")?;
        let m = &b_pinv * &a_f;
        let m_inv = pinv(&m, "B^+ A (eq. 27)")?;
        let residual = &a_f - &b * &m;
        Ok(Self {
            a,
            motors_from_joints: to_nalgebra::<4, 4>(&m),
            residual_from_joints: to_nalgebra::<8, 4>(&residual),
            joints_from_motors: to_nalgebra::<4, 4>(&m_inv),
            bound_m,
        })
    }

    /// Eq. 27 then eqs. 23-24 by least squares: the wrist joints `w` (roll theta4, pitch theta5,
    /// yaw theta6, grip; rad, finite) to the eight tendon displacements (m), the four motor
    /// angles (rad) and the per-pair residuals (m). A residual above `residual_bound_m` is
    /// [`TendonError::Residual`] (the first offending pair). Per-cycle, allocation-free.
    pub fn allocate(&self, w: &WristJoints) -> Result<Allocation, TendonError> {
        let input = [w.roll, w.pitch, w.yaw, w.grip];
        if let Some(index) = input.iter().position(|v| !v.is_finite()) {
            return Err(TendonError::NonFinite { index });
        }
        // Eq. 27 column order: theta5, theta6, theta4, grip.
        let theta = Vector4::new(w.pitch, w.yaw, w.roll, w.grip);
        let s: SVector<f64, 8> = self.a * theta;
        let m = self.motors_from_joints * theta;
        let res: SVector<f64, 8> = self.residual_from_joints * theta;
        let mut out = Allocation::default();
        for i in 0..8 {
            out.tendons_m[i] = s[i];
        }
        for k in 0..4 {
            out.motors_rad[k] = m[k];
            // Plain square root (an overflow to infinity is caught as non-finite below).
            let (a, b) = (res[2 * k], res[2 * k + 1]);
            out.residual_m[k] = (a * a + b * b).sqrt();
        }
        let all = out
            .tendons_m
            .iter()
            .chain(out.motors_rad.iter())
            .chain(out.residual_m.iter());
        if all.clone().any(|v| !v.is_finite()) {
            // Finite but huge inputs overflowed: blame the largest one.
            return Err(TendonError::NonFinite {
                index: largest(&input),
            });
        }
        for (pair, &residual_m) in out.residual_m.iter().enumerate() {
            if residual_m > self.bound_m {
                return Err(TendonError::Residual {
                    pair,
                    residual_m,
                    bound_m: self.bound_m,
                });
            }
        }
        Ok(out)
    }

    /// Inverse of [`Self::allocate`] (eq. 27 with eqs. 23-24 solved for the joints): motor
    /// angles theta_m1..theta_m4 (rad, finite) to the wrist joints (rad), joints =
    /// (B^+ A)^-1 theta_m, so that `inverse(allocate(w).motors_rad) = w` exactly (up to
    /// rounding) whatever the radii. Per-cycle, allocation-free.
    pub fn inverse(&self, motors_rad: &[f64; 4]) -> Result<WristJoints, TendonError> {
        if let Some(index) = motors_rad.iter().position(|v| !v.is_finite()) {
            return Err(TendonError::NonFinite { index });
        }
        let j = self.joints_from_motors * Vector4::from_column_slice(motors_rad);
        let w = WristJoints {
            pitch: j[0],
            yaw: j[1],
            roll: j[2],
            grip: j[3],
        };
        if [w.roll, w.pitch, w.yaw, w.grip]
            .iter()
            .any(|v| !v.is_finite())
        {
            return Err(TendonError::NonFinite {
                index: largest(motors_rad),
            });
        }
        Ok(w)
    }

    /// The eq. 27 matrix A (8 x 4, columns theta5, theta6, theta4, grip), m/rad.
    pub fn matrix(&self) -> &SMatrix<f64, 8, 4> {
        &self.a
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use proptest::prelude::*;

    fn geometry() -> TendonGeometry {
        Config::default_description().unwrap().tendon
    }

    #[test]
    fn hand_worked_pitch_only() {
        // Pitch 0.1 rad alone: s1 = r1 0.1, s2 = -r1 0.1; motor 1 = s1 n1 / r_m1.
        let t = geometry();
        let map = TendonMap::new(&t).unwrap();
        let a = map
            .allocate(&WristJoints {
                pitch: 0.1,
                ..WristJoints::default()
            })
            .unwrap();
        let r1 = t.pulley_radius_m[0];
        assert!((a.tendons_m[0] - 0.1 * r1).abs() < 1e-15);
        assert!((a.tendons_m[1] + 0.1 * r1).abs() < 1e-15);
        let m1 = 0.1 * r1 * t.gear_ratio[0] / t.motor_pulley_radius_m[0];
        assert!((a.motors_rad[0] - m1).abs() < 1e-12);
        // The pitch pulls the jaw tendons over the idlers too: s3 = r5 0.1, s5 = r4 0.1.
        assert!((a.tendons_m[2] - 0.1 * t.pulley_radius_m[4]).abs() < 1e-15);
        assert!((a.tendons_m[4] - 0.1 * t.pulley_radius_m[3]).abs() < 1e-15);
        assert!(a.residual_m.iter().all(|r| r.abs() < 1e-15));
    }

    #[test]
    fn hand_worked_grip_and_roll() {
        // Grip g alone: pair 2 gets +-r3 g/2, pair 3 -+r2 g/2 (the jaw halves move apart);
        // roll alone drives pair 4 only.
        let t = geometry();
        let map = TendonMap::new(&t).unwrap();
        let a = map
            .allocate(&WristJoints {
                grip: 0.4,
                ..WristJoints::default()
            })
            .unwrap();
        let (r2, r3) = (t.pulley_radius_m[1], t.pulley_radius_m[2]);
        assert!((a.tendons_m[2] - r3 * 0.2).abs() < 1e-15);
        assert!((a.tendons_m[4] + r2 * 0.2).abs() < 1e-15);
        assert!(a.motors_rad[1] > 0.0 && a.motors_rad[2] < 0.0);
        assert!(a.motors_rad[0].abs() < 1e-15 && a.motors_rad[3].abs() < 1e-15);
        let a = map
            .allocate(&WristJoints {
                roll: -1.0,
                ..WristJoints::default()
            })
            .unwrap();
        let m4 = -t.pulley_radius_m[7] * t.gear_ratio[3] / t.motor_pulley_radius_m[3];
        assert!((a.motors_rad[3] - m4).abs() < 1e-12);
        assert!(a.motors_rad[..3].iter().all(|m| m.abs() < 1e-15));
    }

    #[test]
    fn unequal_radii_give_the_least_squares_residual() {
        // r8 != r9: the roll pair is inconsistent; the motor takes the mean and each tendon is
        // off by (r8 - r9) theta4 / 2, residual norm |r8 - r9| |theta4| / sqrt(2).
        let mut t = geometry();
        t.pulley_radius_m[7] = 0.0040;
        t.pulley_radius_m[8] = 0.0039;
        t.residual_bound_m = 1.0;
        let map = TendonMap::new(&t).unwrap();
        let a = map
            .allocate(&WristJoints {
                roll: 1.0,
                ..WristJoints::default()
            })
            .unwrap();
        let expect = 0.0001 / 2f64.sqrt();
        assert!(
            (a.residual_m[3] - expect).abs() < 1e-15,
            "{}",
            a.residual_m[3]
        );
        let m4 = 0.00395 * t.gear_ratio[3] / t.motor_pulley_radius_m[3];
        assert!((a.motors_rad[3] - m4).abs() < 1e-12);
        // and inverse still recovers the joints exactly.
        let w = map.inverse(&a.motors_rad).unwrap();
        assert!((w.roll - 1.0).abs() < 1e-12);
    }

    #[test]
    fn each_error_variant() {
        let t = geometry();
        let map = TendonMap::new(&t).unwrap();
        let e = map
            .allocate(&WristJoints {
                yaw: f64::NAN,
                ..WristJoints::default()
            })
            .unwrap_err();
        assert_eq!(e, TendonError::NonFinite { index: 2 });
        let e = map.inverse(&[0.0, f64::INFINITY, 0.0, 0.0]).unwrap_err();
        assert_eq!(e, TendonError::NonFinite { index: 1 });
        // Residual above the bound.
        let mut bad = t;
        bad.pulley_radius_m[6] = 0.0030; // r7 != r5
        let e = TendonMap::new(&bad)
            .unwrap()
            .allocate(&WristJoints {
                pitch: 1.0,
                ..WristJoints::default()
            })
            .unwrap_err();
        assert!(
            matches!(e, TendonError::Residual { pair: 1, residual_m, bound_m }
                if residual_m > bound_m && bound_m == t.residual_bound_m),
            "{e:?}"
        );
        // Invalid geometry.
        let mut bad = t;
        bad.gear_ratio[2] = 0.0;
        assert_eq!(
            TendonMap::new(&bad).unwrap_err(),
            TendonError::InvalidGeometry {
                what: "tendon.gear_ratio",
                value: 0.0
            }
        );
        // Singular: the jaw columns theta6 and grip dependent? Not with positive radii; a huge
        // spread of radii makes the motor map ill-conditioned instead.
        let mut bad = t;
        bad.motor_pulley_radius_m = [1.0, 1.0, 1.0, 1e-12];
        bad.gear_ratio = [1.0, 1.0, 1.0, 1e3];
        assert!(matches!(
            TendonMap::new(&bad).unwrap_err(),
            TendonError::Singular { .. }
        ));
        let codes = [
            TendonError::NonFinite { index: 0 }.code(),
            TendonError::Residual {
                pair: 0,
                residual_m: 0.0,
                bound_m: 0.0,
            }
            .code(),
            TendonError::InvalidGeometry {
                what: "",
                value: 0.0,
            }
            .code(),
            TendonError::Singular {
                what: "",
                rcond: 0.0,
            }
            .code(),
            TendonError::CountsOutOfRange {
                drive: 0,
                counts: 0.0,
            }
            .code(),
        ];
        let mut d = codes.to_vec();
        d.sort_unstable();
        d.dedup();
        assert_eq!(d.len(), codes.len());
        assert!(codes.iter().all(|c| *c != 0));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn allocate_then_inverse_round_trip(
            roll in -2.9671..2.9671f64, pitch in -1.4835..1.4835f64,
            yaw in -1.4835..1.4835f64, grip in 0.0..1.3963f64,
        ) {
            let map = TendonMap::new(&geometry()).unwrap();
            let w = WristJoints { roll, pitch, yaw, grip };
            let a = map.allocate(&w).unwrap();
            prop_assert!(a.residual_m.iter().all(|r| *r < 1e-15));
            let back = map.inverse(&a.motors_rad).unwrap();
            for (x, y) in [(back.roll, roll), (back.pitch, pitch), (back.yaw, yaw), (back.grip, grip)] {
                prop_assert!((x - y).abs() < 1e-12, "{x} vs {y}");
            }
        }

        #[test]
        fn motors_reproduce_the_tendons(
            roll in -2.9671..2.9671f64, pitch in -1.4835..1.4835f64,
            yaw in -1.4835..1.4835f64, grip in 0.0..1.3963f64,
        ) {
            // Eq. 24 with equal radii: B theta_m = A theta exactly.
            let t = geometry();
            let map = TendonMap::new(&t).unwrap();
            let a = map.allocate(&WristJoints { roll, pitch, yaw, grip }).unwrap();
            for k in 0..4 {
                let c = t.motor_pulley_radius_m[k] / t.gear_ratio[k];
                prop_assert!((a.tendons_m[2 * k] - c * a.motors_rad[k]).abs() < 1e-15);
                prop_assert!((a.tendons_m[2 * k + 1] + c * a.motors_rad[k]).abs() < 1e-15);
            }
        }
    }
}
