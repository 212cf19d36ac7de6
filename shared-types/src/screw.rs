//! Screw-theory primitives (Murray, Li & Sastry, ch. 2-3) shared by the master and slave
//! kinematics: exponentials of revolute and prismatic twists and rigid motions as (R, p) pairs.
//! Allocation-free; everything is on the stack.

use nalgebra::{Matrix3, Vector3};

/// A rigid motion g = [R p; 0 1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    /// Rotation.
    pub r: Matrix3<f64>,
    /// Translation, m.
    pub p: Vector3<f64>,
}

impl Rigid {
    /// The identity motion.
    pub fn identity() -> Self {
        Self {
            r: Matrix3::identity(),
            p: Vector3::zeros(),
        }
    }

    /// Composition self * other.
    pub fn compose(&self, other: &Rigid) -> Rigid {
        Rigid {
            r: self.r * other.r,
            p: self.r * other.p + self.p,
        }
    }

    /// The inverse motion.
    pub fn inverse(&self) -> Rigid {
        let rt = self.r.transpose();
        Rigid {
            r: rt,
            p: -(rt * self.p),
        }
    }

    /// Applies the motion to a point.
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.r * x + self.p
    }
}

/// The skew-symmetric matrix of `w` (w^ x = w x x).
pub fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// Rodrigues' formula e^{w^ theta} for a unit axis `w`.
pub fn rot_exp(w: &Vector3<f64>, theta: f64) -> Matrix3<f64> {
    let k = hat(w);
    let (s, c) = theta.sin_cos();
    Matrix3::identity() + k * s + k * k * (1.0 - c)
}

/// e^{xi^ theta} of a revolute twist with unit axis `w` through the point `q`:
/// R = e^{w^ theta}, p = (I - R) q.
pub fn revolute(w: &Vector3<f64>, q: &Vector3<f64>, theta: f64) -> Rigid {
    let r = rot_exp(w, theta);
    Rigid {
        r,
        p: (Matrix3::identity() - r) * q,
    }
}

/// e^{xi^ theta} of a prismatic twist along the unit direction `v`: R = I, p = v theta.
pub fn prismatic(v: &Vector3<f64>, theta: f64) -> Rigid {
    Rigid {
        r: Matrix3::identity(),
        p: v * theta,
    }
}

/// Rotation from roll-pitch-yaw about fixed x, y, z: Rz(yaw) Ry(pitch) Rx(roll).
pub fn rpy(rpy: [f64; 3]) -> Matrix3<f64> {
    rot_exp(&Vector3::z(), rpy[2]) * rot_exp(&Vector3::y(), rpy[1]) * rot_exp(&Vector3::x(), rpy[0])
}

/// Angle of the rotation `r` (0..pi), robust near 0 and pi.
pub fn rotation_angle(r: &Matrix3<f64>) -> f64 {
    let c = ((r.trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    let s = 0.5
        * Vector3::new(
            r[(2, 1)] - r[(1, 2)],
            r[(0, 2)] - r[(2, 0)],
            r[(1, 0)] - r[(0, 1)],
        )
        .norm();
    s.atan2(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rodrigues_matches_nalgebra() {
        let w = Vector3::new(1.0, 2.0, -0.5).normalize();
        let ours = rot_exp(&w, 0.7);
        let theirs = nalgebra::Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(w), 0.7);
        assert!((ours - theirs.into_inner()).norm() < 1e-14);
    }

    #[test]
    fn revolute_fixes_its_axis_point() {
        let q = Vector3::new(0.3, -0.1, 0.2);
        let g = revolute(&Vector3::y(), &q, 1.1);
        assert!((g.apply(&q) - q).norm() < 1e-15);
        let g2 = g.compose(&g.inverse());
        assert!((g2.r - Matrix3::identity()).norm() < 1e-14 && g2.p.norm() < 1e-14);
    }

    #[test]
    fn rotation_angle_of_known_rotations() {
        assert!((rotation_angle(&rot_exp(&Vector3::x(), 0.3)) - 0.3).abs() < 1e-12);
        assert!((rotation_angle(&rot_exp(&Vector3::z(), 3.1)) - 3.1).abs() < 1e-9);
        assert!(rotation_angle(&Matrix3::identity()).abs() < 1e-15);
        assert!((rpy([0.0, 0.0, 0.4]) - rot_exp(&Vector3::z(), 0.4)).norm() < 1e-15);
    }
}
