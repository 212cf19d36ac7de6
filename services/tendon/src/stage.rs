//! The tendon allocation service's pure stage: joint commands in, drive targets (encoder counts)
//! out, through eq. 27 (tendons and least-squares motor angles) and the drive transmissions.
//! A residual above the bound, or counts out of range, holds the last good targets and is
//! flagged. [`FeedbackDecoder`] maps drive feedback back to joints (for the other stages' seeds).
//! The endoscope's joints go to its drives through its own drivetrain
//! ([`EndoscopeTransmission`]: gear heads, the insertion's lead screw); a command that cannot be
//! expressed in counts holds its last good targets and is flagged.

use crate::{TendonMap, Transmission, WristJoints};
use microhand_runtime::{Pacing, Role, StdIo, Topic, Transport};
use microhand_slave_ik::endoscope::transmission::EndoscopeTransmission;
use microhand_types::config::{Config, SlaveGeometry};
use microhand_types::sample::{
    ARMS, DRIVES_PER_ARM, EndoscopeJoints, EndoscopeMotors, JointSample, MotorArm, MotorSample,
    flags, stage,
};

/// The pure tendon allocation stage.
#[derive(Debug, Clone)]
pub struct TendonStage {
    map: TendonMap,
    tx: Transmission,
    last: [Option<MotorArm>; ARMS],
    endoscope_tx: EndoscopeTransmission,
    endoscope_last: Option<EndoscopeMotors>,
    /// Allocations refused since start.
    pub failures: u64,
}

/// Flags passed through.
const PASS: u32 = flags::ENGAGED
    | flags::CLUTCH
    | flags::ALIGNING
    | flags::FILTERED
    | flags::VELOCITY_LIMITED
    | flags::INPUT_REJECTED;

impl TendonStage {
    /// A stage for the configured wrist and drive train.
    pub fn new(cfg: &Config) -> Result<Self, crate::TendonError> {
        Ok(Self {
            map: TendonMap::new(&cfg.tendon)?,
            tx: Transmission::new(&cfg.drivetrain),
            last: [None; ARMS],
            endoscope_tx: EndoscopeTransmission::new(&cfg.endoscope),
            endoscope_last: None,
            failures: 0,
        })
    }

    /// The endoscope's drive targets from its joint command; the last good ones held (flagged)
    /// when the command is not valid or not expressible in counts.
    fn endoscope_step(&mut self, j: &EndoscopeJoints) -> EndoscopeMotors {
        let pass = j.flags & (PASS | flags::HOLD | flags::CAMERA);
        if j.flags & flags::VALID == 0 {
            return self
                .endoscope_last
                .map_or_else(EndoscopeMotors::default, |mut l| {
                    l.flags = flags::VALID | flags::HOLD;
                    l
                });
        }
        let m = self.endoscope_tx.motor_rad(&j.q);
        match self.endoscope_tx.to_counts(&m) {
            Ok(c) => {
                let out = EndoscopeMotors {
                    target_counts: c,
                    motor_rad: m,
                    flags: flags::VALID | pass,
                    error: j.error,
                };
                self.endoscope_last = Some(out);
                out
            }
            Err(e) => {
                self.failures += 1;
                self.endoscope_last
                    .map_or_else(EndoscopeMotors::default, |mut l| {
                        l.flags = flags::VALID | flags::HOLD | flags::INPUT_REJECTED | pass;
                        l.error = e.code();
                        l
                    })
            }
        }
    }

    /// One cycle.
    pub fn step(&mut self, j: &JointSample, now_ns: u64) -> MotorSample {
        let mut out = MotorSample {
            header: j.header,
            arms: [MotorArm::default(); ARMS],
            endoscope: self.endoscope_step(&j.endoscope),
        };
        for i in 0..ARMS {
            let ja = &j.arms[i];
            if ja.flags & flags::VALID == 0 {
                if let Some(mut l) = self.last[i] {
                    l.flags = flags::VALID | flags::HOLD;
                    out.arms[i] = l;
                }
                continue;
            }
            let pass = ja.flags & (PASS | flags::HOLD);
            let w = WristJoints {
                roll: ja.q[3],
                pitch: ja.q[4],
                yaw: ja.q[5],
                grip: ja.grip_rad,
            };
            let result = self.map.allocate(&w).and_then(|a| {
                let m = self.tx.motor_rad(&ja.actuators, &a.motors_rad);
                let c = self.tx.to_counts(&m)?;
                Ok((a, m, c))
            });
            match result {
                Ok((a, m, c)) => {
                    let arm = MotorArm {
                        target_counts: c,
                        _pad: 0,
                        motor_rad: m,
                        residual_m: a.residual_m,
                        flags: flags::VALID | pass,
                        error: ja.error,
                    };
                    self.last[i] = Some(arm);
                    out.arms[i] = arm;
                }
                Err(e) => {
                    self.failures += 1;
                    if let Some(mut l) = self.last[i] {
                        l.flags = flags::VALID | flags::HOLD | flags::TENDON_RESIDUAL | pass;
                        l.error = e.code();
                        out.arms[i] = l;
                    }
                }
            }
        }
        out.header = out.header.stamped(stage::TENDON, now_ns);
        out
    }
}

/// Maps one arm's drive positions (counts) back to slave joints and grip.
#[derive(Debug, Clone)]
pub struct FeedbackDecoder {
    map: TendonMap,
    tx: Transmission,
    geom: SlaveGeometry,
}

impl FeedbackDecoder {
    /// A decoder for the configured robot.
    pub fn new(cfg: &Config) -> Result<Self, crate::TendonError> {
        Ok(Self {
            map: TendonMap::new(&cfg.tendon)?,
            tx: Transmission::new(&cfg.drivetrain),
            geom: cfg.slave,
        })
    }

    /// Actuator space (theta1, d, l, theta4, theta5, theta6) and grip from the arm's counts.
    pub fn actuators(&self, counts: &[i32; DRIVES_PER_ARM]) -> Option<([f64; 6], f64)> {
        let (rcm, motors) = self.tx.from_counts(counts);
        let w = self.map.inverse(&motors).ok()?;
        Some(([rcm[0], rcm[1], rcm[2], w.roll, w.pitch, w.yaw], w.grip))
    }

    /// Joints theta1..theta6 and grip from the arm's counts (eqs. 15-16 inverted, eq. 27 inverted).
    pub fn joints(&self, counts: &[i32; DRIVES_PER_ARM]) -> Option<([f64; 6], f64)> {
        let (a, grip) = self.actuators(counts)?;
        let q = microhand_slave_ik::actuators::from_actuators(&self.geom, &a).ok()?;
        Some((q, grip))
    }
}

impl microhand_slave_ik::stage::JointDecoder for FeedbackDecoder {
    fn joints(&self, counts: &[i32; DRIVES_PER_ARM]) -> Option<([f64; 6], f64)> {
        FeedbackDecoder::joints(self, counts)
    }
}

/// The tendon allocation process's stage: [`TendonStage`] on every joint command.
pub struct TendonService {
    /// The pure allocation stage.
    pub tendon: TendonStage,
    logged_err: [u32; ARMS],
}

impl TendonService {
    /// The stage for the configured wrist and drive train.
    pub fn new(cfg: &Config) -> Result<Self, crate::TendonError> {
        Ok(Self {
            tendon: TendonStage::new(cfg)?,
            logged_err: [0; ARMS],
        })
    }
}

impl microhand_runtime::Stage for TendonService {
    type Input = JointSample;
    type Side = ();
    type Output = MotorSample;
    type Io<T: Transport> = StdIo<T, Self>;

    fn role(&self) -> Role {
        Role::Tendon
    }

    fn pacing(&self) -> Pacing {
        Pacing::EachInput
    }

    fn input_topic(&self) -> Option<Topic> {
        Some(Topic::of::<JointSample>())
    }

    fn output_topic(&self) -> Option<Topic> {
        Some(Topic::of::<MotorSample>())
    }

    fn step(
        &mut self,
        input: Option<&JointSample>,
        _side: &(),
        now_ns: u64,
        out: &mut MotorSample,
    ) {
        if let Some(j) = input {
            *out = self.tendon.step(j, now_ns);
        }
    }

    fn after(&mut self, out: &MotorSample, _now_ns: u64) {
        for arm in 0..ARMS {
            let refused = out.arms[arm].flags & flags::TENDON_RESIDUAL != 0;
            let e = if refused {
                out.arms[arm].error.max(1)
            } else {
                0
            };
            if e != self.logged_err[arm] && refused {
                tracing::warn!(
                    arm,
                    code = e,
                    "tendon allocation refused: holding the last targets"
                );
            }
            self.logged_err[arm] = e;
        }
    }

    fn errors(&self) -> u64 {
        self.tendon.failures
    }

    fn counters(&self) -> Vec<(String, u64)> {
        vec![("tendon.failures".into(), self.tendon.failures)]
    }
}

#[cfg(test)]
mod tests {
    // Tests report failures by panicking.
    #![allow(clippy::unwrap_used)]
    use super::*;
    use microhand_types::config::Config;

    #[test]
    fn endoscope_joints_become_counts_through_its_drivetrain_and_a_bad_one_holds() {
        let cfg = Config::default_description().unwrap();
        let mut st = TendonStage::new(&cfg).unwrap();
        let tx = EndoscopeTransmission::new(&cfg.endoscope);
        let mut j = JointSample::default();
        // Nothing valid yet: nothing to hold, no target.
        assert_eq!(st.step(&j, 0).endoscope.flags, 0);
        j.endoscope = EndoscopeJoints {
            q: [0.1, -0.05, 0.01, 0.3],
            flags: flags::VALID | flags::CAMERA,
            error: 0,
        };
        let out = st.step(&j, 1).endoscope;
        let want = tx.to_counts(&tx.motor_rad(&j.endoscope.q)).unwrap();
        assert_eq!(out.target_counts, want);
        assert_eq!(out.flags, flags::VALID | flags::CAMERA);
        // Not expressible in counts: the last good targets held, flagged with the code.
        j.endoscope.q[2] = 1e9;
        let held = st.step(&j, 2).endoscope;
        assert_eq!(held.target_counts, want);
        assert_ne!(held.flags & flags::HOLD, 0);
        assert_eq!(held.error, 432);
        assert_eq!(st.failures, 1);
    }
}
