//! Drive transmissions and encoder counts of the endoscope holder's four drives, in joint order
//! [q1 yaw, q2 pitch, q3 insertion, q4 roll].
//!
//! q1, q2 and q4 are geared (`*_gear_ratio` motor rad per joint rad); the insertion q3 is a lead
//! screw (`insertion_screw_lead_m` m per screw revolution) behind a gear head
//! (`insertion_gear_ratio` motor revolutions per screw revolution), so q3 = 1 m is
//! 2 pi x ratio / lead motor rad. Counts = round(motor rad x `encoder_counts_per_rev` / 2 pi).
//! Allocation-free.
//!
//! ```
//! use microhand_slave_ik::endoscope::transmission::EndoscopeTransmission;
//! let cfg = microhand_types::config::Config::default_description().unwrap().endoscope;
//! let t = EndoscopeTransmission::new(&cfg);
//! // One lead of insertion is `insertion_gear_ratio` motor revolutions.
//! let counts = t.to_counts(&t.motor_rad(&[0.0, 0.0, cfg.insertion_screw_lead_m, 0.0])).unwrap();
//! assert_eq!(counts[2], cfg.insertion_gear_ratio as i32 * cfg.encoder_counts_per_rev as i32);
//! ```

use core::f64::consts::TAU;
use microhand_types::config::Endoscope;

/// A motor command that cannot be expressed in encoder counts.
///
/// Safety reaction, every variant: the drive command is not sent; the holder keeps its last
/// good target.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum DriveError {
    /// A motor angle is NaN or infinite (`drive` 0..=3). Reaction: hold the last good target.
    #[error("endoscope drive {drive} command is not finite")]
    NonFinite {
        /// Drive index 0..=3 (q1, q2, q3, q4).
        drive: usize,
    },
    /// The count is outside i32 (`drive` 0..=3). Reaction: hold the last good target.
    #[error("endoscope drive {drive} command {counts} counts is outside i32")]
    CountsOutOfRange {
        /// Drive index 0..=3.
        drive: usize,
        /// The rounded count.
        counts: f64,
    },
}

impl DriveError {
    /// Nonzero code for a sample's `error` field (431..=432).
    pub fn code(&self) -> u32 {
        match self {
            Self::NonFinite { .. } => 431,
            Self::CountsOutOfRange { .. } => 432,
        }
    }
}

/// Motor-side ratios of the endoscope holder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndoscopeTransmission {
    counts_per_rad: f64,
    /// Motor rad per joint unit (rad, rad, m, rad).
    ratio: [f64; 4],
}

impl EndoscopeTransmission {
    /// Ratios of the holder `cfg` (validated: counts per revolution, gear ratios and the screw
    /// lead finite and positive).
    pub fn new(cfg: &Endoscope) -> Self {
        Self {
            counts_per_rad: f64::from(cfg.encoder_counts_per_rev) / TAU,
            ratio: [
                cfg.yaw_gear_ratio,
                cfg.pitch_gear_ratio,
                TAU * cfg.insertion_gear_ratio / cfg.insertion_screw_lead_m,
                cfg.roll_gear_ratio,
            ],
        }
    }

    /// Motor shaft angles, rad, of joints `q` = [q1 rad, q2 rad, q3 m, q4 rad]. Non-finite
    /// inputs propagate and are refused by [`Self::to_counts`]. Per-cycle.
    pub fn motor_rad(&self, q: &[f64; 4]) -> [f64; 4] {
        [
            q[0] * self.ratio[0],
            q[1] * self.ratio[1],
            q[2] * self.ratio[2],
            q[3] * self.ratio[3],
        ]
    }

    /// Motor angles (rad) to encoder counts, rounded to the nearest count. Per-cycle.
    pub fn to_counts(&self, motor_rad: &[f64; 4]) -> Result<[i32; 4], DriveError> {
        let mut out = [0i32; 4];
        for (drive, (&rad, dst)) in motor_rad.iter().zip(out.iter_mut()).enumerate() {
            let counts = (rad * self.counts_per_rad).round();
            if !counts.is_finite() {
                return Err(DriveError::NonFinite { drive });
            }
            if counts < f64::from(i32::MIN) || counts > f64::from(i32::MAX) {
                return Err(DriveError::CountsOutOfRange { drive, counts });
            }
            // In range and integral: the conversion is exact.
            *dst = counts as i32;
        }
        Ok(out)
    }

    /// Encoder counts (any i32) back to joints [q1 rad, q2 rad, q3 m, q4 rad]; always finite.
    /// Per-cycle.
    pub fn from_counts(&self, counts: &[i32; 4]) -> [f64; 4] {
        let mut q = [0.0; 4];
        for k in 0..4 {
            q[k] = f64::from(counts[k]) / self.counts_per_rad / self.ratio[k];
        }
        q
    }

    /// Size of one encoder count in joint units [rad, rad, m, rad]: the resolution of each joint.
    pub fn joint_resolution(&self) -> [f64; 4] {
        self.ratio.map(|r| 1.0 / (self.counts_per_rad * r))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use proptest::prelude::*;

    fn tx() -> (EndoscopeTransmission, Endoscope) {
        let cfg = Config::default_description().unwrap().endoscope;
        (EndoscopeTransmission::new(&cfg), cfg)
    }

    #[test]
    fn hand_worked() {
        let (t, cfg) = tx();
        let cpr = cfg.encoder_counts_per_rev as i32;
        // q1 = 2 pi / yaw ratio: one motor revolution.
        let c = t
            .to_counts(&t.motor_rad(&[TAU / cfg.yaw_gear_ratio, 0.0, 0.0, 0.0]))
            .unwrap();
        assert_eq!(c, [cpr, 0, 0, 0]);
        // Half a turn of roll backwards: roll ratio / 2 motor revolutions.
        let c = t
            .to_counts(&t.motor_rad(&[0.0, 0.0, 0.0, -core::f64::consts::PI]))
            .unwrap();
        assert_eq!(c[3], -(cfg.roll_gear_ratio as i32) * cpr / 2);
        // 1 mm of insertion = 0.5 screw revolutions = 2 motor revolutions here.
        let c = t.to_counts(&t.motor_rad(&[0.0, 0.0, 0.001, 0.0])).unwrap();
        let want = 0.001 / cfg.insertion_screw_lead_m * cfg.insertion_gear_ratio;
        assert_eq!(c[2], (want * f64::from(cpr)).round() as i32);
        let res = t.joint_resolution();
        assert!(
            (res[2] - cfg.insertion_screw_lead_m / (cfg.insertion_gear_ratio * f64::from(cpr)))
                .abs()
                < 1e-18
        );
    }

    #[test]
    fn each_error_variant() {
        let (t, _) = tx();
        assert_eq!(
            t.to_counts(&[0.0, f64::NAN, 0.0, 0.0]),
            Err(DriveError::NonFinite { drive: 1 })
        );
        assert!(matches!(
            t.to_counts(&[0.0, 0.0, 0.0, -1e10]),
            Err(DriveError::CountsOutOfRange { drive: 3, .. })
        ));
        assert_eq!(DriveError::NonFinite { drive: 0 }.code(), 431);
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn counts_round_trip(c in proptest::array::uniform4(-2_000_000i32..2_000_000)) {
            let (t, _) = tx();
            prop_assert_eq!(t.to_counts(&t.motor_rad(&t.from_counts(&c))).unwrap(), c);
        }

        #[test]
        fn joints_round_trip_within_half_a_count(
            a in proptest::array::uniform3(-1.0..1.0f64),
            q3 in -0.05..0.15f64,
        ) {
            let (t, _) = tx();
            let q = [a[0], a[1], q3, a[2]];
            let back = t.from_counts(&t.to_counts(&t.motor_rad(&q)).unwrap());
            let res = t.joint_resolution();
            for k in 0..4 {
                prop_assert!((back[k] - q[k]).abs() <= 0.5 * res[k] * (1.0 + 1e-9));
            }
        }
    }
}
