//! The RCM mechanism's actuator space (paper eqs. 15-16, Table 1).
//!
//! The pitch of the RCM mechanism, theta2, and the insertion, theta3, are produced by two coupled
//! prismatic actuators d and l: d = -a tan(theta2), l = theta3 - a / cos(theta2), with a the
//! actuator offset (`slave.a_m`). Inversely theta2 = atan(-d / a), theta3 = l + a / cos(theta2)
//! = l + sqrt(a^2 + d^2). The actuator vector is [theta1, d, l, theta4, theta5, theta6]
//! (rad, m, m, rad, rad, rad), the space in which Table 1 reports the tracking errors.
//! Allocation-free; never returns NaN.

use core::f64::consts::FRAC_PI_2;
use microhand_types::config::SlaveGeometry;

/// Largest |theta2| accepted, rad: just inside pi/2, where eqs. 15-16 diverge.
pub const THETA2_MAX_RAD: f64 = FRAC_PI_2 - 1e-6;

/// A joint or actuator vector refused by the eqs. 15-16 maps.
///
/// Safety reaction, every variant: the slave IK stage publishes no new command for the arm (flag
/// `HOLD`, this code in `error`); the drives hold the last good command.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ActuatorError {
    /// An input (or the result) is NaN or infinite; `index` 0..=5 in the input vector.
    /// Reaction: hold the last good command.
    #[error("actuator map: element {index} is not a finite number")]
    NonFinite {
        /// Index 0..=5 of the offending element.
        index: usize,
    },
    /// |theta2| >= [`THETA2_MAX_RAD`]: tan and 1/cos of eqs. 15-16 diverge.
    /// Reaction: hold the last good command.
    #[error("theta2 = {theta2_rad} rad is outside the domain of eqs. 15-16 (|theta2| < pi/2)")]
    Theta2OutOfDomain {
        /// The refused theta2, rad.
        theta2_rad: f64,
    },
    /// The actuator offset `slave.a_m` is not a finite number > 0 (the config validation refuses
    /// such a file; kept for a hand-built geometry). Reaction: hold the last good command.
    #[error("slave.a_m = {a_m} m must be a finite number > 0")]
    InvalidGeometry {
        /// The offset a, m.
        a_m: f64,
    },
}

impl ActuatorError {
    /// Nonzero code for the sample's `error` field, unique in this crate (411..=413).
    pub fn code(&self) -> u32 {
        match self {
            Self::NonFinite { .. } => 411,
            Self::Theta2OutOfDomain { .. } => 412,
            Self::InvalidGeometry { .. } => 413,
        }
    }
}

fn check_a(g: &SlaveGeometry) -> Result<f64, ActuatorError> {
    if g.a_m.is_finite() && g.a_m > 0.0 {
        Ok(g.a_m)
    } else {
        Err(ActuatorError::InvalidGeometry { a_m: g.a_m })
    }
}

fn check_finite(x: &[f64; 6]) -> Result<(), ActuatorError> {
    match x.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ActuatorError::NonFinite { index }),
        None => Ok(()),
    }
}

/// Joints to actuators, eqs. 15-16: [theta1, theta2, theta3, theta4, theta5, theta6]
/// (rad, rad, m, rad, rad, rad; |theta2| < [`THETA2_MAX_RAD`]) to
/// [theta1, d, l, theta4, theta5, theta6] (rad, m, m, rad, rad, rad) with d = -a tan(theta2) and
/// l = theta3 - a / cos(theta2). `g.a_m`: actuator offset a, m (> 0). Per-cycle, allocation-free.
pub fn to_actuators(g: &SlaveGeometry, q: &[f64; 6]) -> Result<[f64; 6], ActuatorError> {
    let a = check_a(g)?;
    check_finite(q)?;
    if q[1].abs() >= THETA2_MAX_RAD {
        return Err(ActuatorError::Theta2OutOfDomain { theta2_rad: q[1] });
    }
    let (s2, c2) = q[1].sin_cos();
    let out = [q[0], -a * s2 / c2, q[2] - a / c2, q[3], q[4], q[5]];
    check_finite(&out)?;
    Ok(out)
}

/// Actuators to joints, inverse of eqs. 15-16: [theta1, d, l, theta4, theta5, theta6]
/// (rad, m, m, rad, rad, rad; any finite d, l) to [theta1, theta2, theta3, theta4, theta5, theta6]
/// (rad, rad in (-pi/2, pi/2), m, rad, rad, rad) with theta2 = atan(-d / a) and
/// theta3 = l + a / cos(theta2) = l + sqrt(a^2 + d^2). `g.a_m`: a, m (> 0). Allocation-free.
pub fn from_actuators(g: &SlaveGeometry, act: &[f64; 6]) -> Result<[f64; 6], ActuatorError> {
    let a = check_a(g)?;
    check_finite(act)?;
    let d = act[1];
    let out = [
        act[0],
        (-d).atan2(a),
        act[2] + a.hypot(d),
        act[3],
        act[4],
        act[5],
    ];
    check_finite(&out)?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use proptest::prelude::*;

    fn geometry() -> SlaveGeometry {
        Config::default_description().unwrap().slave
    }

    #[test]
    fn hand_worked() {
        let g = geometry();
        // theta2 = 0: d = 0, l = theta3 - a.
        let act = to_actuators(&g, &[0.1, 0.0, 0.02, 0.3, 0.4, 0.5]).unwrap();
        assert_eq!(act, [0.1, 0.0, 0.02 - g.a_m, 0.3, 0.4, 0.5]);
        // theta2 = 45 deg: d = -a, l = theta3 - a sqrt(2).
        let act =
            to_actuators(&g, &[0.0, core::f64::consts::FRAC_PI_4, 0.0, 0.0, 0.0, 0.0]).unwrap();
        assert!((act[1] + g.a_m).abs() < 1e-15);
        assert!((act[2] + g.a_m * 2f64.sqrt()).abs() < 1e-15);
    }

    #[test]
    fn each_error_variant() {
        let g = geometry();
        let e = to_actuators(&g, &[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert_eq!(e, ActuatorError::NonFinite { index: 1 });
        let e = from_actuators(&g, &[0.0, 0.0, f64::INFINITY, 0.0, 0.0, 0.0]).unwrap_err();
        assert_eq!(e, ActuatorError::NonFinite { index: 2 });
        let e = to_actuators(&g, &[0.0, FRAC_PI_2, 0.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert_eq!(
            e,
            ActuatorError::Theta2OutOfDomain {
                theta2_rad: FRAC_PI_2
            }
        );
        let bad = SlaveGeometry { a_m: 0.0, ..g };
        let e = to_actuators(&bad, &[0.0; 6]).unwrap_err();
        assert_eq!(e, ActuatorError::InvalidGeometry { a_m: 0.0 });
        assert!(from_actuators(&bad, &[0.0; 6]).is_err());
        // A huge but finite d still gives finite joints (theta2 -> -pi/2, theta3 huge).
        let q = from_actuators(&g, &[0.0, 1e300, 0.0, 0.0, 0.0, 0.0]).unwrap();
        assert!(q.iter().all(|v| v.is_finite()));
        let codes = [e.code(), ActuatorError::NonFinite { index: 0 }.code(), 412];
        assert!(codes.iter().all(|c| *c != 0));
    }

    fn joints() -> impl Strategy<Value = [f64; 6]> {
        let l = Config::default_description().unwrap().limits;
        let r = |i: usize| l.q_min[i]..=l.q_max[i];
        [r(0), r(1), r(2), r(3), r(4), r(5)]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn round_trip_over_the_joint_space(q in joints()) {
            let g = geometry();
            let act = to_actuators(&g, &q).unwrap();
            let back = from_actuators(&g, &act).unwrap();
            for i in 0..6 {
                prop_assert!((back[i] - q[i]).abs() < 1e-12, "{i}: {} vs {}", back[i], q[i]);
            }
        }
    }
}
