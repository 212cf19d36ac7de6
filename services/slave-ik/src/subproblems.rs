//! Paden-Kahan subproblems 1-3 (Murray, Li & Sastry, *A Mathematical Introduction to Robotic
//! Manipulation*, 1994, section 3.3.2), used by the slave inverse kinematics (paper eqs. 17-21).
//!
//! Every function takes revolute twists as a unit axis `w` through a point `r` (metres), works on
//! the stack only and never allocates. Results:
//! * `None`: the subproblem is *degenerate* (a point on an axis, parallel axes): the angle is
//!   undetermined, there is no unique answer to give;
//! * `Some(Solutions)`: zero, one or two solutions, angles in rad within (-pi, pi].
//!
//! The functions solve the equations as posed and do not verify that the data are consistent
//! (e.g. that `p` and `q` are at the same distance from the axis in subproblem 1): the caller
//! checks its final answer (the slave IK compares FK(IK) with its target).

use core::f64::consts::PI;
use nalgebra::Vector3;

/// Relative size under which a projected vector counts as zero (degenerate subproblem).
const DEGENERATE_REL: f64 = 1e-12;
/// Relative mismatch of |p - r| and |q - r| beyond which subproblem 2 has no solution.
const CONSISTENT_REL: f64 = 1e-9;
/// Relative slack allowed when a cosine or a squared length is just outside its domain by
/// rounding: such a case is taken as the tangent (one) solution.
const TANGENT_REL: f64 = 1e-12;

/// Up to two solutions of a subproblem (the wrist angles of eqs. 18-21), stored inline (no
/// allocation); its methods are plain container accessors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solutions<T: Copy + Default> {
    items: [T; 2],
    len: usize,
}

impl<T: Copy + Default> Solutions<T> {
    /// No solution.
    pub fn none() -> Self {
        Self {
            items: [T::default(); 2],
            len: 0,
        }
    }

    /// Exactly one solution.
    pub fn one(a: T) -> Self {
        Self {
            items: [a, T::default()],
            len: 1,
        }
    }

    /// Two solutions.
    pub fn two(a: T, b: T) -> Self {
        Self {
            items: [a, b],
            len: 2,
        }
    }

    /// Number of solutions, 0..=2.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when there is no solution.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The solutions as a slice (length 0..=2).
    pub fn as_slice(&self) -> &[T] {
        &self.items[..self.len.min(2)]
    }

    /// Iterates over the solutions.
    pub fn iter(&self) -> core::slice::Iter<'_, T> {
        self.as_slice().iter()
    }
}

/// Wraps an angle `theta` (rad, any finite value) into (-pi, pi], rad: the range of the
/// subproblem angles of eqs. 17-21.
pub fn wrap_angle(theta: f64) -> f64 {
    // Fast paths for the usual case (atan2 results and their sums), no floating-point modulo.
    if theta > -PI && theta <= PI {
        return theta;
    }
    if theta > PI && theta <= 3.0 * PI {
        return theta - 2.0 * PI;
    }
    if theta > -3.0 * PI && theta <= -PI {
        return theta + 2.0 * PI;
    }
    let t = theta.rem_euclid(2.0 * PI);
    if t > PI { t - 2.0 * PI } else { t }
}

/// Projection of `x` onto the plane perpendicular to the unit vector `w`: x' = x - w w^T x.
fn project(w: &Vector3<f64>, x: &Vector3<f64>) -> Vector3<f64> {
    x - w * w.dot(x)
}

/// Subproblem 1 (Murray 3.3.2, used by eqs. 17-21): the angle theta with e^{xi theta} p = q for
/// the revolute twist xi with unit axis `w` through `r`.
///
/// `w`: unit axis (dimensionless); `r`, `p`, `q`: points, m. Returns
/// theta = atan2(w . (u' x v'), u' . v') in (-pi, pi] with u = p - r, v = q - r and u', v' their
/// projections perpendicular to `w`; that is the exact solution when the data are consistent
/// (w.u = w.v, |u'| = |v'|) and otherwise the angle bringing e^{xi theta} p nearest to q.
/// `None` when `p` or `q` lies on the axis (|u'| or |v'| is zero): the angle is undetermined.
pub fn subproblem1(
    w: &Vector3<f64>,
    r: &Vector3<f64>,
    p: &Vector3<f64>,
    q: &Vector3<f64>,
) -> Option<f64> {
    let u = p - r;
    let v = q - r;
    let up = project(w, &u);
    let vp = project(w, &v);
    // Squared lengths against the squared tolerance: no square roots on the per-cycle path.
    let tol2 = DEGENERATE_REL * DEGENERATE_REL * u.norm_squared().max(v.norm_squared());
    if !(up.norm_squared() > tol2 && vp.norm_squared() > tol2) {
        return None;
    }
    Some(w.dot(&up.cross(&vp)).atan2(up.dot(&vp)))
}

/// The intermediate points of subproblem 2 (Murray 3.3.2, eq. 21 of the paper): the points c
/// with c = e^{xi2 theta2} p and q = e^{xi1 theta1} c, for two revolute twists whose unit axes
/// `w1`, `w2` meet at the point `r`.
///
/// `w1`, `w2`: unit axes, not parallel; `r`, `p`, `q`: points, m. With u = p - r, v = q - r,
/// c = r + alpha w1 + beta w2 + gamma (w1 x w2) where
/// alpha = ((w1.w2) w2.u - w1.v) / ((w1.w2)^2 - 1), beta = ((w1.w2) w1.v - w2.u) / ((w1.w2)^2 - 1)
/// and gamma^2 = (|u|^2 - alpha^2 - beta^2 - 2 alpha beta w1.w2) / |w1 x w2|^2.
/// Returns 0 points when |u| and |v| differ (relative 1e-9) or gamma^2 < 0 (q not reachable),
/// 1 when gamma = 0 (tangent), else 2 (gamma > 0 first). `None` when the axes are parallel.
/// Lets a caller that knows which branch it needs solve only that one (two subproblems 1).
pub fn subproblem2_points(
    w1: &Vector3<f64>,
    w2: &Vector3<f64>,
    r: &Vector3<f64>,
    p: &Vector3<f64>,
    q: &Vector3<f64>,
) -> Option<Solutions<Vector3<f64>>> {
    let u = p - r;
    let v = q - r;
    let a = w1.dot(w2);
    let cross = w1.cross(w2);
    let cross2 = cross.norm_squared();
    if cross2 <= DEGENERATE_REL {
        return None;
    }
    let denom = a * a - 1.0;
    let alpha = (a * w2.dot(&u) - w1.dot(&v)) / denom;
    let beta = (a * w1.dot(&v) - w2.dot(&u)) / denom;
    let u2 = u.norm_squared();
    let v2 = v.norm_squared();
    // Rotations about axes through r keep the distance to r: |u| must equal |v|.
    if (u2 - v2).abs() > CONSISTENT_REL * u2.max(v2) {
        return Some(Solutions::none());
    }
    let gamma2 = (u2 - alpha * alpha - beta * beta - 2.0 * alpha * beta * a) / cross2;
    let tol = TANGENT_REL * u2.max(v2);
    let base = r + w1 * alpha + w2 * beta;
    if gamma2 < -tol {
        Some(Solutions::none())
    } else if gamma2 <= tol {
        Some(Solutions::one(base))
    } else {
        let g = cross * gamma2.sqrt();
        Some(Solutions::two(base + g, base - g))
    }
}

/// Subproblem 2 (Murray 3.3.2, eq. 21 of the paper): the angles (theta1, theta2) with
/// e^{xi1 theta1} e^{xi2 theta2} p = q for two revolute twists whose unit axes `w1`, `w2` meet at
/// the point `r`.
///
/// `w1`, `w2`: unit axes, not parallel; `r`, `p`, `q`: points, m. For each intermediate point c
/// of [`subproblem2_points`], theta2 is subproblem 1 from p to c about w2 and theta1 subproblem 1
/// from c to q about w1. Returns 0, 1 (tangent) or 2 solutions, each (theta1, theta2) in rad.
/// `None` when the axes are parallel or a subproblem 1 is degenerate (p or c on an axis).
pub fn subproblem2(
    w1: &Vector3<f64>,
    w2: &Vector3<f64>,
    r: &Vector3<f64>,
    p: &Vector3<f64>,
    q: &Vector3<f64>,
) -> Option<Solutions<(f64, f64)>> {
    let points = subproblem2_points(w1, w2, r, p, q)?;
    let solve = |c: &Vector3<f64>| -> Option<(f64, f64)> {
        let theta2 = subproblem1(w2, r, p, c)?;
        let theta1 = subproblem1(w1, r, c, q)?;
        Some((theta1, theta2))
    };
    match points.as_slice() {
        [c] => solve(c).map(Solutions::one),
        [c1, c2] => Some(Solutions::two(solve(c1)?, solve(c2)?)),
        _ => Some(Solutions::none()),
    }
}

/// Subproblem 3 (Murray 3.3.2, eqs. 18-20 of the paper): the angles theta with
/// |e^{xi theta} p - q| = delta for the revolute twist xi with unit axis `w` through `r`.
///
/// `w`: unit axis; `r`, `p`, `q`: points, m; `delta`: distance, m (>= 0). With u = p - r,
/// v = q - r, u', v' their projections perpendicular to `w` and
/// delta'^2 = delta^2 - |w.(p - q)|^2: theta = theta0 +- acos((|u'|^2 + |v'|^2 - delta'^2) /
/// (2 |u'| |v'|)), theta0 = atan2(w.(u' x v'), u'.v'). Returns 0 solutions when no rotation
/// reaches the distance, 1 in the tangent case, else 2, each in (-pi, pi]. `None` when `p` or `q`
/// lies on the axis (the distance does not depend on theta) or `delta` is negative or not finite.
pub fn subproblem3(
    w: &Vector3<f64>,
    r: &Vector3<f64>,
    p: &Vector3<f64>,
    q: &Vector3<f64>,
    delta: f64,
) -> Option<Solutions<f64>> {
    if !(delta.is_finite() && delta >= 0.0) {
        return None;
    }
    let u = p - r;
    let v = q - r;
    let up = project(w, &u);
    let vp = project(w, &v);
    let (nu2, nv2) = (up.norm_squared(), vp.norm_squared());
    let tol2 = DEGENERATE_REL * DEGENERATE_REL * u.norm_squared().max(v.norm_squared());
    if !(nu2 > tol2 && nv2 > tol2) {
        return None;
    }
    let axial = w.dot(&(p - q));
    let delta_p2 = delta * delta - axial * axial;
    let theta0 = w.dot(&up.cross(&vp)).atan2(up.dot(&vp));
    let cos_phi = (nu2 + nv2 - delta_p2) / (2.0 * (nu2 * nv2).sqrt());
    if !cos_phi.is_finite() {
        return None;
    }
    if cos_phi.abs() > 1.0 + TANGENT_REL {
        return Some(Solutions::none());
    }
    let phi = cos_phi.clamp(-1.0, 1.0).acos();
    if phi == 0.0 || phi == PI {
        Some(Solutions::one(wrap_angle(theta0 + phi)))
    } else {
        Some(Solutions::two(
            wrap_angle(theta0 + phi),
            wrap_angle(theta0 - phi),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::f64::consts::FRAC_PI_2;
    use microhand_types::screw::revolute;
    use proptest::prelude::*;

    fn v(x: f64, y: f64, z: f64) -> Vector3<f64> {
        Vector3::new(x, y, z)
    }

    fn sorted(s: &Solutions<f64>) -> Vec<f64> {
        let mut x: Vec<f64> = s.iter().copied().collect();
        x.sort_by(f64::total_cmp);
        x
    }

    #[test]
    fn solutions_container() {
        let n: Solutions<f64> = Solutions::none();
        assert!(n.is_empty() && n.as_slice().is_empty());
        assert_eq!(Solutions::one(1.0).as_slice(), &[1.0]);
        assert_eq!(Solutions::two(1.0, 2.0).iter().sum::<f64>(), 3.0);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(-0.5) + 0.5).abs() < 1e-15);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
        assert!((wrap_angle(2.5 * PI) - 0.5 * PI).abs() < 1e-12);
        assert!((wrap_angle(-2.5 * PI) + 0.5 * PI).abs() < 1e-12);
        assert!((wrap_angle(-7.5 * PI) - 0.5 * PI).abs() < 1e-12);
        assert!((wrap_angle(PI) - PI).abs() < 1e-15);
    }

    #[test]
    fn subproblem1_hand_worked() {
        // Rotating (1, 0, 0) about z through the origin onto (0, 1, 0): +90 deg.
        let t = subproblem1(
            &Vector3::z(),
            &v(0.0, 0.0, 0.0),
            &v(1.0, 0.0, 0.0),
            &v(0.0, 1.0, 0.0),
        );
        assert!((t.unwrap() - FRAC_PI_2).abs() < 1e-15);
        // Axis z through (1, 1, 0); p = (2, 1, 5) to q = (1, 0, 5): u = (1, 0), v = (0, -1): -90 deg
        // (the axial height 5 is the same for both points and does not matter).
        let t = subproblem1(
            &Vector3::z(),
            &v(1.0, 1.0, 0.0),
            &v(2.0, 1.0, 5.0),
            &v(1.0, 0.0, 5.0),
        );
        assert!((t.unwrap() + FRAC_PI_2).abs() < 1e-15);
        // Half a turn about x: (0, 1, 0) -> (0, -1, 0) gives pi.
        let t = subproblem1(
            &Vector3::x(),
            &v(0.0, 0.0, 0.0),
            &v(0.0, 1.0, 0.0),
            &v(0.0, -1.0, 0.0),
        );
        assert!((t.unwrap() - PI).abs() < 1e-15);
        // A point on the axis: degenerate.
        assert_eq!(
            subproblem1(
                &Vector3::z(),
                &v(0.0, 0.0, 0.0),
                &v(0.0, 0.0, 2.0),
                &v(1.0, 0.0, 2.0)
            ),
            None
        );
    }

    #[test]
    fn subproblem2_hand_worked() {
        // Axes z (first) and y (second) through the origin; p = (0, 0, 1) (on the z axis).
        // e^{z t1} e^{y t2} p = (sin t2 cos t1, sin t2 sin t1, cos t2). q = (0, 1, 0):
        // t2 = +90 deg, t1 = +90 deg, or t2 = -90 deg, t1 = -90 deg.
        let s = subproblem2(
            &Vector3::z(),
            &Vector3::y(),
            &v(0.0, 0.0, 0.0),
            &v(0.0, 0.0, 1.0),
            &v(0.0, 1.0, 0.0),
        )
        .unwrap();
        assert_eq!(s.len(), 2);
        let mut got: Vec<(f64, f64)> = s.iter().copied().collect();
        got.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert!((got[0].0 + FRAC_PI_2).abs() < 1e-12 && (got[0].1 + FRAC_PI_2).abs() < 1e-12);
        assert!((got[1].0 - FRAC_PI_2).abs() < 1e-12 && (got[1].1 - FRAC_PI_2).abs() < 1e-12);
        // q farther from r than p: no rotation reaches it.
        let s = subproblem2(
            &Vector3::z(),
            &Vector3::y(),
            &v(0.0, 0.0, 0.0),
            &v(0.0, 0.0, 1.0),
            &v(0.0, 2.0, 0.0),
        )
        .unwrap();
        assert!(s.is_empty());
        // p = (1, 0, 0) about y then z onto q = (0, 1, 0): (c1 c2, s1 c2, -s2) = (0, 1, 0), so
        // (t1, t2) = (90 deg, 0) or (-90 deg, 180 deg).
        let s = subproblem2(
            &Vector3::z(),
            &Vector3::y(),
            &v(0.0, 0.0, 0.0),
            &v(1.0, 0.0, 0.0),
            &v(0.0, 1.0, 0.0),
        )
        .unwrap();
        let mut got: Vec<(f64, f64)> = s.iter().copied().collect();
        got.sort_by(|a, b| a.0.total_cmp(&b.0));
        assert_eq!(got.len(), 2);
        assert!((got[0].0 + FRAC_PI_2).abs() < 1e-12 && (got[0].1.abs() - PI).abs() < 1e-12);
        assert!((got[1].0 - FRAC_PI_2).abs() < 1e-12 && got[1].1.abs() < 1e-12);
        // Tangent case (gamma = 0): axes z and w2 = (1, 0, 1)/sqrt(2) at 45 deg; the intermediate
        // point c = (1, 0, 0) lies in their plane. p = e^{-w2 90deg} c = (1/2, -1/sqrt(2), 1/2),
        // q = e^{z 90deg} c = (0, 1, 0): the one solution is (90 deg, 90 deg).
        let w2 = v(1.0, 0.0, 1.0).normalize();
        let h = core::f64::consts::FRAC_1_SQRT_2;
        let s = subproblem2(
            &Vector3::z(),
            &w2,
            &v(0.0, 0.0, 0.0),
            &v(0.5, -h, 0.5),
            &v(0.0, 1.0, 0.0),
        )
        .unwrap();
        assert_eq!(s.len(), 1);
        let (a, b) = s.as_slice()[0];
        assert!(
            (a - FRAC_PI_2).abs() < 1e-9 && (b - FRAC_PI_2).abs() < 1e-9,
            "{a} {b}"
        );
        // Parallel axes: degenerate.
        assert!(
            subproblem2(
                &Vector3::z(),
                &Vector3::z(),
                &v(0.0, 0.0, 0.0),
                &v(1.0, 0.0, 0.0),
                &v(0.0, 1.0, 0.0)
            )
            .is_none()
        );
    }

    #[test]
    fn subproblem2_points_hand_worked() {
        // p = (0, 0, 1) about y to c, then about z onto q = (0, 1, 0): c = (+-1, 0, 0).
        let pts = subproblem2_points(
            &Vector3::z(),
            &Vector3::y(),
            &v(0.0, 0.0, 0.0),
            &v(0.0, 0.0, 1.0),
            &v(0.0, 1.0, 0.0),
        )
        .unwrap();
        let mut xs: Vec<f64> = pts.iter().map(|c| c.x).collect();
        xs.sort_by(f64::total_cmp);
        assert_eq!(xs.len(), 2);
        assert!((xs[0] + 1.0).abs() < 1e-12 && (xs[1] - 1.0).abs() < 1e-12);
        assert!(pts.iter().all(|c| c.y.abs() < 1e-12 && c.z.abs() < 1e-12));
    }

    #[test]
    fn subproblem3_hand_worked() {
        // About z through the origin, p = (1, 0, 0), q = (2, 0, 0): |e^{z t} p - q| = 1 at t = 0
        // (tangent, one solution), = sqrt(5) at t = +-90 deg, = 3 at t = pi (tangent).
        let (w, o, p, q) = (
            Vector3::z(),
            v(0.0, 0.0, 0.0),
            v(1.0, 0.0, 0.0),
            v(2.0, 0.0, 0.0),
        );
        let s = subproblem3(&w, &o, &p, &q, 1.0).unwrap();
        assert_eq!(s.len(), 1);
        assert!(s.as_slice()[0].abs() < 1e-12);
        let s = subproblem3(&w, &o, &p, &q, 5.0f64.sqrt()).unwrap();
        let got = sorted(&s);
        assert_eq!(got.len(), 2);
        assert!((got[0] + FRAC_PI_2).abs() < 1e-12 && (got[1] - FRAC_PI_2).abs() < 1e-12);
        let s = subproblem3(&w, &o, &p, &q, 3.0).unwrap();
        assert_eq!(s.len(), 1);
        assert!((s.as_slice()[0].abs() - PI).abs() < 1e-12);
        // Out of reach on both sides.
        assert!(subproblem3(&w, &o, &p, &q, 0.5).unwrap().is_empty());
        assert!(subproblem3(&w, &o, &p, &q, 3.5).unwrap().is_empty());
        // With an axial offset: q = (2, 0, 1): delta'^2 = delta^2 - 1.
        let q2 = v(2.0, 0.0, 1.0);
        let got = sorted(&subproblem3(&w, &o, &p, &q2, 6.0f64.sqrt()).unwrap());
        assert!((got[0] + FRAC_PI_2).abs() < 1e-12 && (got[1] - FRAC_PI_2).abs() < 1e-12);
        // p on the axis or a negative distance: degenerate.
        assert!(subproblem3(&w, &o, &v(0.0, 0.0, 3.0), &q, 1.0).is_none());
        assert!(subproblem3(&w, &o, &p, &q, -1.0).is_none());
        assert!(subproblem3(&w, &o, &p, &q, f64::NAN).is_none());
    }

    fn unit() -> impl Strategy<Value = Vector3<f64>> {
        (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64)
            .prop_filter("not tiny", |(x, y, z)| x * x + y * y + z * z > 0.1)
            .prop_map(|(x, y, z)| v(x, y, z).normalize())
    }

    fn point() -> impl Strategy<Value = Vector3<f64>> {
        (-1.0..1.0f64, -1.0..1.0f64, -1.0..1.0f64).prop_map(|(x, y, z)| v(x, y, z))
    }

    proptest! {
        #[test]
        fn subproblem1_recovers_the_angle(w in unit(), r in point(), p in point(), t in -3.1..3.1f64) {
            prop_assume!((p - r - w * w.dot(&(p - r))).norm() > 1e-3);
            let q = revolute(&w, &r, t).apply(&p);
            let got = subproblem1(&w, &r, &p, &q).unwrap();
            prop_assert!((got - t).abs() < 1e-9, "{got} vs {t}");
        }

        #[test]
        fn subproblem2_solutions_map_p_to_q(
            w1 in unit(), w2 in unit(), r in point(), p in point(), t1 in -3.1..3.1f64, t2 in -3.1..3.1f64
        ) {
            prop_assume!(w1.cross(&w2).norm() > 0.2);
            prop_assume!((p - r - w2 * w2.dot(&(p - r))).norm() > 1e-2);
            let q = revolute(&w1, &r, t1).compose(&revolute(&w2, &r, t2)).apply(&p);
            if let Some(s) = subproblem2(&w1, &w2, &r, &p, &q) {
                prop_assert!(!s.is_empty());
                for (a, b) in s.iter() {
                    let got = revolute(&w1, &r, *a).compose(&revolute(&w2, &r, *b)).apply(&p);
                    prop_assert!((got - q).norm() < 1e-6, "{}", (got - q).norm());
                }
            }
        }

        #[test]
        fn subproblem3_solutions_have_the_distance(
            w in unit(), r in point(), p in point(), q in point(), t in -3.1..3.1f64
        ) {
            prop_assume!((p - r - w * w.dot(&(p - r))).norm() > 1e-2);
            prop_assume!((q - r - w * w.dot(&(q - r))).norm() > 1e-2);
            let delta = (revolute(&w, &r, t).apply(&p) - q).norm();
            let s = subproblem3(&w, &r, &p, &q, delta).unwrap();
            prop_assert!(!s.is_empty());
            let mut hit = false;
            for a in s.iter() {
                let d = (revolute(&w, &r, *a).apply(&p) - q).norm();
                prop_assert!((d - delta).abs() < 1e-6);
                hit |= (wrap_angle(a - t)).abs() < 1e-5;
            }
            prop_assert!(hit || s.len() == 1);
        }
    }
}
