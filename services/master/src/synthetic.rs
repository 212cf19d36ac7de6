//! Built-in scripted hand motions, one per arm, as keyframes in master joint space joined by
//! minimum-jerk segments (smooth position, velocity and acceleration, as a hand moves).
//!
//! * `washer`: the paper's tracking task (Table 1, Figure 15). The right hand approaches a bolt,
//!   opens the grip, descends, grasps the washer, lifts it off and carries it aside; the clutch is
//!   pressed to reposition the master; then it brings the washer back, descends onto the bolt,
//!   releases it and retracts. The left hand assists with a slow retraction motion. The net
//!   engaged master displacement over one 20 s loop is zero, so the slave does not drift.
//! * `circle`: both hands trace circles (steady tracking).
//! * `clutch`: the right hand moves while the clutch toggles every two seconds (engage/re-engage).
//! * `hold`: the hands rest; the clutch is released after one second.
//!
//! Every script starts with the clutch pressed (the operator settles) and releases it at 1 s.

use crate::Reading;

/// One keyframe: time, master joints, grip, clutch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Key {
    /// Time from the loop start, s.
    pub t_s: f64,
    /// Master joints theta1..theta6, rad.
    pub q: [f64; 6],
    /// Grip, rad.
    pub grip_rad: f64,
    /// Clutch pressed from this keyframe until the next.
    pub clutch: bool,
}

const fn k(t_s: f64, q: [f64; 6], grip_deg: f64, clutch: bool) -> Key {
    Key {
        t_s,
        q,
        grip_rad: grip_deg * core::f64::consts::PI / 180.0,
        clutch,
    }
}

const H: [f64; 6] = [0.0; 6];
const A: [f64; 6] = [0.15, 0.10, -0.20, 0.2, 0.15, -0.1];
const B: [f64; 6] = [0.15, 0.18, -0.30, 0.2, 0.2, -0.1];
const C: [f64; 6] = [0.15, 0.05, -0.05, 0.1, 0.1, 0.0];
const D: [f64; 6] = [-0.10, 0.00, 0.05, -0.2, -0.1, 0.2];
// Second half: the first half's poses shifted by -D (the clutch moved the master back home).
const CD: [f64; 6] = [0.25, 0.05, -0.10, 0.3, 0.2, -0.2];
const BD: [f64; 6] = [0.25, 0.18, -0.35, 0.4, 0.3, -0.3];
const AD: [f64; 6] = [0.25, 0.10, -0.25, 0.4, 0.25, -0.3];
const ND: [f64; 6] = [0.10, 0.0, -0.05, 0.2, 0.1, -0.2];

const WASHER_RIGHT: [Key; 17] = [
    k(0.0, H, 10.0, true),
    k(1.0, H, 10.0, false),
    k(3.0, A, 45.0, false),
    k(4.0, B, 45.0, false),
    k(5.0, B, 12.0, false),
    k(7.0, C, 12.0, false),
    k(8.5, D, 12.0, false),
    k(9.0, D, 12.0, true),
    k(10.5, H, 12.0, true),
    k(11.0, H, 12.0, false),
    k(12.5, CD, 12.0, false),
    k(14.0, BD, 12.0, false),
    k(15.0, BD, 45.0, false),
    k(16.5, AD, 30.0, false),
    k(18.0, ND, 10.0, false),
    k(18.5, ND, 10.0, true),
    k(20.0, H, 10.0, true),
];

const L1: [f64; 6] = [-0.08, 0.05, 0.05, -0.1, 0.05, 0.1];
const WASHER_LEFT: [Key; 6] = [
    k(0.0, H, 20.0, true),
    k(1.0, H, 20.0, false),
    k(6.0, L1, 30.0, false),
    k(12.0, H, 20.0, false),
    k(18.5, H, 20.0, true),
    k(20.0, H, 20.0, true),
];

const HOLD: [Key; 3] = [
    k(0.0, H, 20.0, true),
    k(1.0, H, 20.0, false),
    k(10.0, H, 20.0, false),
];

const CLUTCH_RIGHT: [Key; 9] = [
    k(0.0, H, 10.0, true),
    k(1.0, H, 10.0, false),
    k(3.0, A, 40.0, true),
    k(5.0, H, 10.0, false),
    k(7.0, A, 40.0, true),
    k(9.0, H, 10.0, false),
    k(11.0, ND, 30.0, true),
    k(13.0, H, 10.0, false),
    k(14.0, H, 10.0, true),
];

/// A script: keyframes per arm, or a parametric circle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Script {
    /// Keyframes per arm, looped with the period of the last keyframe.
    Keys([&'static [Key]; 2]),
    /// Circles of the given joint amplitude, rad, and period, s.
    Circle {
        /// Amplitude, rad.
        amplitude_rad: f64,
        /// Period, s.
        period_s: f64,
    },
}

/// Names accepted by [`Script::by_name`].
pub const NAMES: [&str; 4] = microhand_types::config::SYNTHETIC_SCRIPTS;

impl Script {
    /// The built-in script of that name.
    pub fn by_name(name: &str) -> Option<Self> {
        Some(match name {
            "washer" => Script::Keys([&WASHER_LEFT, &WASHER_RIGHT]),
            "hold" => Script::Keys([&HOLD, &HOLD]),
            "clutch" => Script::Keys([&HOLD, &CLUTCH_RIGHT]),
            "circle" => Script::Circle {
                amplitude_rad: 0.12,
                period_s: 4.0,
            },
            _ => return None,
        })
    }

    /// The reading of `arm` (0 left, 1 right) at `t_s` seconds since the script started.
    pub fn sample(&self, arm: usize, t_s: f64) -> Reading {
        match self {
            Script::Keys(keys) => sample_keys(keys[arm.min(1)], t_s),
            Script::Circle {
                amplitude_rad,
                period_s,
            } => {
                if t_s < 1.0 {
                    return Reading {
                        q_rad: H,
                        grip_rad: 0.3,
                        clutch: true,
                        camera_pedal: false,
                    };
                }
                // Ramp the amplitude in over 1 s so the start is smooth.
                let ramp = ((t_s - 1.0) / 1.0).clamp(0.0, 1.0);
                let w = 2.0 * core::f64::consts::PI / period_s;
                let ph = w * (t_s - 1.0) + if arm == 0 { core::f64::consts::PI } else { 0.0 };
                let a = amplitude_rad * ramp;
                Reading {
                    q_rad: [
                        a * ph.sin(),
                        0.5 * a * (1.0 - ph.cos()),
                        -0.5 * a * (1.0 - ph.cos()),
                        a * ph.sin(),
                        0.5 * a * ph.cos() - 0.5 * a,
                        0.0,
                    ],
                    grip_rad: 0.3 + 0.2 * ramp * (0.5 * ph).sin().abs(),
                    clutch: false,
                    camera_pedal: false,
                }
            }
        }
    }
}

fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
}

fn sample_keys(keys: &[Key], t_s: f64) -> Reading {
    let (first, last) = match (keys.first(), keys.last()) {
        (Some(f), Some(l)) => (f, l),
        _ => return Reading::default(),
    };
    let period = last.t_s;
    let t = if period > 0.0 && t_s >= period {
        t_s % period
    } else {
        t_s.max(0.0)
    };
    let mut prev = first;
    for next in keys.iter().skip(1) {
        if t < next.t_s {
            let span = next.t_s - prev.t_s;
            let s = if span > 0.0 {
                min_jerk((t - prev.t_s) / span)
            } else {
                1.0
            };
            let mut q = [0.0; 6];
            for (i, qi) in q.iter_mut().enumerate() {
                *qi = prev.q[i] + s * (next.q[i] - prev.q[i]);
            }
            return Reading {
                q_rad: q,
                grip_rad: prev.grip_rad + s * (next.grip_rad - prev.grip_rad),
                clutch: prev.clutch,
                camera_pedal: false,
            };
        }
        prev = next;
    }
    Reading {
        q_rad: last.q,
        grip_rad: last.grip_rad,
        clutch: last.clutch,
        camera_pedal: false,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::MasterKinematics;
    use microhand_types::config::Config;

    #[test]
    fn every_script_stays_within_the_master_limits_and_is_smooth() {
        let cfg = Config::default_description().unwrap();
        let kin = MasterKinematics::new(&cfg.master);
        for name in NAMES {
            let s = Script::by_name(name).unwrap();
            for arm in 0..2 {
                let mut prev = s.sample(arm, 0.0);
                for i in 1..40_000 {
                    let r = s.sample(arm, i as f64 * 0.001);
                    kin.check(&r.q_rad, r.grip_rad).unwrap();
                    for j in 0..6 {
                        // 1 ms steps: a hand moves well under 3 rad/s.
                        assert!(
                            (r.q_rad[j] - prev.q_rad[j]).abs() < 0.003,
                            "{name} arm {arm} t {i}"
                        );
                    }
                    prev = r;
                }
            }
        }
    }

    #[test]
    fn washer_script_clutches_and_grasps() {
        let s = Script::by_name("washer").unwrap();
        assert!(s.sample(1, 0.5).clutch);
        assert!(!s.sample(1, 2.0).clutch);
        assert!(s.sample(1, 9.5).clutch);
        assert!(!s.sample(1, 12.0).clutch);
        // open before the grasp, closed while carrying
        assert!(s.sample(1, 4.0).grip_rad > s.sample(1, 6.0).grip_rad + 0.4);
        // loops
        assert_eq!(s.sample(1, 2.0), s.sample(1, 22.0));
        assert!(Script::by_name("nope").is_none());
    }

    #[test]
    fn washer_net_engaged_displacement_is_small() {
        // The master returns (in joint space) to where the loop started; only the clutch moves it.
        let s = Script::by_name("washer").unwrap();
        let mut net = [0.0; 6];
        let mut prev = s.sample(1, 0.0);
        for i in 1..=20_000 {
            let r = s.sample(1, i as f64 * 0.001);
            if !r.clutch && !prev.clutch {
                for j in 0..6 {
                    net[j] += r.q_rad[j] - prev.q_rad[j];
                }
            }
            prev = r;
        }
        for v in net {
            assert!(v.abs() < 0.02, "{net:?}");
        }
    }
}
