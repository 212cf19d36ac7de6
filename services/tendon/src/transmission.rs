//! Drive transmissions and encoder counts of one arm's seven drives, in
//! [`microhand_types::sample::DRIVES_PER_ARM`] order: [theta1, d, l, m1, m2, m3, m4].
//!
//! theta1 is geared (`theta1_gear_ratio` motor rad per joint rad); the RCM actuators d and l of
//! eqs. 15-16 are lead screws (metres per screw revolution) behind gear heads (motor revolutions
//! per screw revolution); the tendon motors m1..m4 are already rotor angles (eq. 23) and pass
//! through. Counts = round(motor rad x counts_per_rev / 2 pi). Allocation-free.

use crate::map::TendonError;
use core::f64::consts::TAU;
use microhand_types::config::DriveTrain;

/// Motor-side transmission ratios of one arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transmission {
    /// Encoder counts per motor radian.
    counts_per_rad: f64,
    /// Motor rad per theta1 rad.
    theta1_ratio: f64,
    /// Motor rad per metre of d.
    d_rad_per_m: f64,
    /// Motor rad per metre of l.
    l_rad_per_m: f64,
}

impl Transmission {
    /// Ratios from the drive train, for the RCM actuators theta1, d, l (eqs. 15-16) and the motor
    /// angles of eq. 23 (validated by `Config::validate`: counts per revolution,
    /// gear ratios and screw leads finite and positive): counts/rad = cpr / 2 pi; theta1:
    /// `theta1_gear_ratio` motor rad per rad; d, l: 2 pi x gear ratio / lead motor rad per m.
    pub fn new(d: &DriveTrain) -> Self {
        Self {
            counts_per_rad: f64::from(d.encoder_counts_per_rev) / TAU,
            theta1_ratio: d.theta1_gear_ratio,
            d_rad_per_m: TAU * d.d_gear_ratio / d.d_screw_lead_m,
            l_rad_per_m: TAU * d.l_gear_ratio / d.l_screw_lead_m,
        }
    }

    /// Motor shaft angles of the seven drives, rad: `actuators` = [theta1 (rad), d (m), l (m),
    /// theta4, theta5, theta6] of eqs. 15-16 (only the first three are used; the wrist is
    /// tendon-driven), `motors_rad` = theta_m1..theta_m4 of eq. 23 (rad, passed through).
    /// Non-finite inputs propagate and are refused by [`Self::to_counts`]. Per-cycle.
    pub fn motor_rad(&self, actuators: &[f64; 6], motors_rad: &[f64; 4]) -> [f64; 7] {
        [
            actuators[0] * self.theta1_ratio,
            actuators[1] * self.d_rad_per_m,
            actuators[2] * self.l_rad_per_m,
            motors_rad[0],
            motors_rad[1],
            motors_rad[2],
            motors_rad[3],
        ]
    }

    /// Motor angles (rad, the output of [`Self::motor_rad`]: eqs. 15-16 drives and eq. 23 motors)
    /// to encoder counts, rounded to the nearest count. A non-finite angle is
    /// [`TendonError::NonFinite`], a count outside i32 [`TendonError::CountsOutOfRange`].
    /// Per-cycle.
    pub fn to_counts(&self, motor_rad: &[f64; 7]) -> Result<[i32; 7], TendonError> {
        let mut out = [0i32; 7];
        for (drive, (&rad, dst)) in motor_rad.iter().zip(out.iter_mut()).enumerate() {
            let counts = (rad * self.counts_per_rad).round();
            if !counts.is_finite() {
                return Err(TendonError::NonFinite { index: drive });
            }
            if counts < f64::from(i32::MIN) || counts > f64::from(i32::MAX) {
                return Err(TendonError::CountsOutOfRange { drive, counts });
            }
            // In range and integral: the conversion is exact.
            *dst = counts as i32;
        }
        Ok(out)
    }

    /// Encoder counts of the seven drives (any i32) back to ((theta1 rad, d m, l m) of eqs. 15-16,
    /// motor angles theta_m1..theta_m4 rad of eq. 23). Always finite. Per-cycle.
    pub fn from_counts(&self, counts: &[i32; 7]) -> ([f64; 3], [f64; 4]) {
        let rad = counts.map(|c| f64::from(c) / self.counts_per_rad);
        (
            [
                rad[0] / self.theta1_ratio,
                rad[1] / self.d_rad_per_m,
                rad[2] / self.l_rad_per_m,
            ],
            [rad[3], rad[4], rad[5], rad[6]],
        )
    }

    /// Size of one encoder count in motor radians (the resolution of eq. 23's theta_m).
    pub fn rad_per_count(&self) -> f64 {
        1.0 / self.counts_per_rad
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use proptest::prelude::*;

    fn tx() -> (Transmission, DriveTrain) {
        let d = Config::default_description().unwrap().drivetrain;
        (Transmission::new(&d), d)
    }

    #[test]
    fn hand_worked() {
        let (t, d) = tx();
        // One screw revolution of d = lead metres = gear ratio motor revolutions.
        let m = t.motor_rad(&[0.0, d.d_screw_lead_m, 0.0, 0.0, 0.0, 0.0], &[0.0; 4]);
        assert!((m[1] - TAU * d.d_gear_ratio).abs() < 1e-12);
        let c = t.to_counts(&m).unwrap();
        assert_eq!(
            c[1],
            (d.d_gear_ratio as i32) * d.encoder_counts_per_rev as i32
        );
        // theta1 = 1 rad: theta1_gear_ratio motor rad.
        let m = t.motor_rad(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[0.5, -0.5, 0.0, 0.0]);
        assert!((m[0] - d.theta1_gear_ratio).abs() < 1e-12);
        assert_eq!(&m[3..], &[0.5, -0.5, 0.0, 0.0]);
        let c = t
            .to_counts(&[0.0, 0.0, 0.0, TAU, -TAU / 2.0, 0.0, 0.0])
            .unwrap();
        let cpr = d.encoder_counts_per_rev as i32;
        assert_eq!(c, [0, 0, 0, cpr, -cpr / 2, 0, 0]);
    }

    #[test]
    fn each_error_variant() {
        let (t, _) = tx();
        let mut m = [0.0; 7];
        m[4] = f64::NAN;
        assert_eq!(t.to_counts(&m), Err(TendonError::NonFinite { index: 4 }));
        m[4] = f64::NEG_INFINITY;
        assert_eq!(t.to_counts(&m), Err(TendonError::NonFinite { index: 4 }));
        m[4] = 1e10;
        assert!(matches!(
            t.to_counts(&m),
            Err(TendonError::CountsOutOfRange { drive: 4, .. })
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn counts_round_trip(c in proptest::array::uniform7(-2_000_000i32..2_000_000)) {
            let (t, _) = tx();
            let (rcm, motors) = t.from_counts(&c);
            let act = [rcm[0], rcm[1], rcm[2], 0.0, 0.0, 0.0];
            prop_assert_eq!(t.to_counts(&t.motor_rad(&act, &motors)).unwrap(), c);
        }

        #[test]
        fn angles_round_trip_within_one_count(
            a in proptest::array::uniform3(-0.2..0.2f64),
            m in proptest::array::uniform4(-50.0..50.0f64),
        ) {
            let (t, d) = tx();
            let act = [a[0], a[1], a[2], 0.0, 0.0, 0.0];
            let c = t.to_counts(&t.motor_rad(&act, &m)).unwrap();
            let (rcm, motors) = t.from_counts(&c);
            let half = 0.5 * t.rad_per_count() * (1.0 + 1e-9);
            prop_assert!((rcm[0] - a[0]).abs() * d.theta1_gear_ratio <= half);
            prop_assert!((rcm[1] - a[1]).abs() * TAU * d.d_gear_ratio / d.d_screw_lead_m <= half);
            prop_assert!((rcm[2] - a[2]).abs() * TAU * d.l_gear_ratio / d.l_screw_lead_m <= half);
            for k in 0..4 {
                prop_assert!((motors[k] - m[k]).abs() <= half);
            }
        }
    }
}
