//! The slave IK service's pure stage: desired tool poses in, joint and actuator commands out,
//! with per-joint velocity limits. A target the IK cannot solve (unreachable, too close to the
//! RCM, degenerate, beyond a joint limit, not finite) holds the last good command and is flagged;
//! a step that would exceed a velocity limit is limited (the whole joint step scaled down, so the
//! joint-space direction is kept) and flagged, never passed on as a jump.

use crate::actuators;
use crate::kinematics::SlaveKinematics;
use microhand_types::config::{Config, SlaveGeometry};
use microhand_types::sample::{ARMS, JointArm, JointSample, TargetSample, flags, stage};
use microhand_types::screw::Rigid;

/// Flags passed through from the teleop stage.
const PASS: u32 = flags::ENGAGED | flags::CLUTCH | flags::ALIGNING | flags::FILTERED;

/// The pure slave IK stage.
#[derive(Debug, Clone)]
pub struct IkStage {
    kin: SlaveKinematics,
    geom: SlaveGeometry,
    max_step: [f64; 6],
    max_grip_step: f64,
    last: [Option<([f64; 6], f64)>; ARMS],
    /// IK failures since start.
    pub failures: u64,
    /// Steps limited since start.
    pub limited: u64,
}

impl IkStage {
    /// A stage for the configured slave.
    pub fn new(cfg: &Config) -> Self {
        let dt = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
        let v = &cfg.slave_ik.rotary_velocity_limit_rad_s;
        Self {
            kin: SlaveKinematics::new(&cfg.slave, &cfg.limits),
            geom: cfg.slave,
            max_step: [
                v[0] * dt,
                v[1] * dt,
                cfg.slave_ik.insertion_velocity_limit_m_s * dt,
                v[2] * dt,
                v[3] * dt,
                v[4] * dt,
            ],
            max_grip_step: cfg.slave_ik.grip_velocity_limit_rad_s * dt,
            last: [None; ARMS],
            failures: 0,
            limited: 0,
        }
    }

    /// Sets the joints the next step starts from (from drive feedback: at start, and while the
    /// drives are stopped), so that limiting and the IK branch choice start at the real slave.
    pub fn seed(&mut self, arm: usize, q: [f64; 6], grip_rad: f64) {
        if arm < ARMS && q.iter().all(|v| v.is_finite()) && grip_rad.is_finite() {
            self.last[arm] = Some((q, grip_rad));
        }
    }

    /// Whether `arm` has a starting point.
    pub fn is_seeded(&self, arm: usize) -> bool {
        self.last.get(arm).is_some_and(|l| l.is_some())
    }

    /// One cycle.
    pub fn step(&mut self, t: &TargetSample, now_ns: u64) -> JointSample {
        let mut out = JointSample {
            header: t.header,
            arms: [JointArm::default(); ARMS],
        };
        for i in 0..ARMS {
            let ta = &t.arms[i];
            let Some((last_q, last_g)) = self.last[i] else {
                continue;
            };
            let pass = ta.flags & PASS;
            let hold = |f: u32, e: u32| JointArm {
                q: last_q,
                actuators: actuators::to_actuators(&self.geom, &last_q).unwrap_or([0.0; 6]),
                grip_rad: last_g,
                flags: flags::VALID | flags::HOLD | pass | f,
                error: e,
            };
            if ta.flags & flags::VALID == 0 || ta.flags & flags::HOLD != 0 {
                out.arms[i] = hold(0, ta.error);
                continue;
            }
            let g = Rigid {
                r: ta.pose.rotation(),
                p: ta.pose.position(),
            };
            let q = match self.kin.ik(&g, &last_q) {
                Ok(q) => q,
                Err(e) => {
                    self.failures += 1;
                    out.arms[i] = hold(flags::INPUT_REJECTED, e.code());
                    continue;
                }
            };
            if !ta.grip_rad.is_finite() {
                self.failures += 1;
                out.arms[i] = hold(flags::INPUT_REJECTED, 0);
                continue;
            }
            // Velocity limit: scale the whole step so no joint exceeds its limit.
            let mut scale: f64 = 1.0;
            for j in 0..6 {
                let d = (q[j] - last_q[j]).abs();
                if d > self.max_step[j] {
                    scale = scale.min(self.max_step[j] / d);
                }
            }
            let mut f = flags::VALID | pass;
            let mut qn = q;
            if scale < 1.0 {
                for j in 0..6 {
                    qn[j] = last_q[j] + scale * (q[j] - last_q[j]);
                }
                f |= flags::VELOCITY_LIMITED;
            }
            let dg = ta.grip_rad - last_g;
            let gn = if dg.abs() > self.max_grip_step {
                f |= flags::VELOCITY_LIMITED;
                last_g + self.max_grip_step.copysign(dg)
            } else {
                ta.grip_rad
            };
            if f & flags::VELOCITY_LIMITED != 0 {
                self.limited += 1;
            }
            let act = match actuators::to_actuators(&self.geom, &qn) {
                Ok(a) => a,
                Err(_) => {
                    self.failures += 1;
                    out.arms[i] = hold(flags::INPUT_REJECTED, 0);
                    continue;
                }
            };
            self.last[i] = Some((qn, gn));
            out.arms[i] = JointArm {
                q: qn,
                actuators: act,
                grip_rad: gn,
                flags: f,
                error: 0,
            };
        }
        out.header = out.header.stamped(stage::SLAVE_IK, now_ns);
        out
    }
}
