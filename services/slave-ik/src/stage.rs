//! The slave IK service's pure stage: desired tool poses in, joint and actuator commands out,
//! with per-joint velocity limits. A target the IK cannot solve (unreachable, too close to the
//! RCM, degenerate, beyond a joint limit, not finite) holds the last good command and is flagged;
//! a step that would exceed a velocity limit is limited (the whole joint step scaled down, so the
//! joint-space direction is kept) and flagged, never passed on as a jump.
//!
//! The endoscope's joint target goes through the same checks: its joint limits and trocar
//! distance ([`EndoscopeKinematics::check_joints`], typed [`crate::endoscope::EndoscopeError`]:
//! hold the last good command) and its joint velocity limits (`endoscope.*_velocity_limit_*`).

use crate::actuators;
use crate::endoscope::EndoscopeKinematics;
use crate::endoscope::transmission::EndoscopeTransmission;
use crate::kinematics::SlaveKinematics;
use microhand_runtime::{Latest, Pacing, Role, StdIo, Topic, Transport};
use microhand_types::config::{Config, SlaveGeometry};
use microhand_types::sample::{
    ARMS, DRIVES_PER_ARM, ENDOSCOPE_DRIVE0, ENDOSCOPE_DRIVES, EndoscopeJoints, FeedbackSample,
    JointArm, JointSample, SafetySample, SideSeen, TargetSample, flags, stage,
};
use microhand_types::screw::Rigid;

/// Flags passed through from the teleop stage.
const PASS: u32 =
    flags::ENGAGED | flags::CLUTCH | flags::ALIGNING | flags::FILTERED | flags::CAMERA;

/// The pure slave IK stage.
#[derive(Debug, Clone)]
pub struct IkStage {
    kin: SlaveKinematics,
    geom: SlaveGeometry,
    max_step: [f64; 6],
    max_grip_step: f64,
    last: [Option<([f64; 6], f64)>; ARMS],
    endoscope: EndoscopeKinematics,
    endoscope_max_step: [f64; ENDOSCOPE_DRIVES],
    endoscope_last: Option<[f64; ENDOSCOPE_DRIVES]>,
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
            endoscope: EndoscopeKinematics::new(&cfg.endoscope),
            endoscope_max_step: cfg.endoscope.velocity_limits().map(|v| v * dt),
            endoscope_last: None,
            failures: 0,
            limited: 0,
        }
    }

    /// Sets the endoscope joints the next step starts from (as [`Self::seed`]).
    pub fn seed_endoscope(&mut self, q: [f64; ENDOSCOPE_DRIVES]) {
        if q.iter().all(|v| v.is_finite()) {
            self.endoscope_last = Some(q);
        }
    }

    /// Whether the endoscope has a starting point.
    pub fn is_endoscope_seeded(&self) -> bool {
        self.endoscope_last.is_some()
    }

    /// The endoscope's command: the target checked against the holder's limits and velocity
    /// limits; otherwise the last good command held (flagged, with the error code).
    fn endoscope_step(&mut self, t: &EndoscopeJoints) -> EndoscopeJoints {
        let Some(last) = self.endoscope_last else {
            return EndoscopeJoints::default();
        };
        let pass = t.flags & PASS;
        let hold = |f: u32, error: u32| EndoscopeJoints {
            q: last,
            flags: flags::VALID | flags::HOLD | pass | f,
            error,
        };
        if t.flags & flags::VALID == 0 {
            return hold(0, t.error);
        }
        if let Err(e) = self.endoscope.check_joints(&t.q) {
            self.failures += 1;
            return hold(flags::INPUT_REJECTED, e.code());
        }
        let mut scale: f64 = 1.0;
        for k in 0..ENDOSCOPE_DRIVES {
            let d = (t.q[k] - last[k]).abs();
            if d > self.endoscope_max_step[k] {
                scale = scale.min(self.endoscope_max_step[k] / d);
            }
        }
        let mut f = flags::VALID | pass | (t.flags & (flags::HOLD | flags::VELOCITY_LIMITED));
        let mut q = t.q;
        if scale < 1.0 {
            for k in 0..ENDOSCOPE_DRIVES {
                q[k] = last[k] + scale * (t.q[k] - last[k]);
            }
            f |= flags::VELOCITY_LIMITED;
            self.limited += 1;
        }
        self.endoscope_last = Some(q);
        EndoscopeJoints {
            q,
            flags: f,
            error: t.error,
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
            endoscope: self.endoscope_step(&t.endoscope),
            side: SideSeen::default(),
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

/// Maps one arm's drive positions (encoder counts, [`DRIVES_PER_ARM`] order) back to joints
/// theta1..theta6 and the grip, for seeding the stage from the drive feedback. Implemented by
/// the tendon allocation's decoder (the inverse of eq. 27 and of the transmissions), which
/// depends on this crate, not the other way round.
pub trait JointDecoder {
    /// Joints and grip of one arm, None when the counts do not decode (out of range).
    fn joints(&self, counts: &[i32; DRIVES_PER_ARM]) -> Option<([f64; 6], f64)>;
}

/// The slave IK process's stage: [`IkStage`] with its seeding from the drive feedback.
///
/// Side inputs: the watchdog's safety state and the drive feedback. The stage is seeded from the
/// measured joints at start and whenever the drives do not follow commands (motion not
/// permitted and nothing moving: start, e-stop, quick stop), never in the middle of a motion.
pub struct IkService<D> {
    /// The pure IK stage.
    pub ik: IkStage,
    decoder: D,
    endoscope_tx: EndoscopeTransmission,
    permitted: bool,
    logged_err: [u32; ARMS],
    logged_endoscope_err: u32,
}

impl<D: JointDecoder> IkService<D> {
    /// The stage of the configured slave, seeded through `decoder`.
    pub fn new(cfg: &Config, decoder: D) -> Self {
        Self {
            ik: IkStage::new(cfg),
            decoder,
            endoscope_tx: EndoscopeTransmission::new(&cfg.endoscope),
            permitted: false,
            logged_err: [0; ARMS],
            logged_endoscope_err: 0,
        }
    }
}

impl<D: JointDecoder> microhand_runtime::Stage for IkService<D> {
    type Input = TargetSample;
    type Side = (Latest<SafetySample>, Latest<FeedbackSample>);
    type Output = JointSample;
    type Io<T: Transport> = StdIo<T, Self>;

    fn role(&self) -> Role {
        Role::SlaveIk
    }

    fn pacing(&self) -> Pacing {
        Pacing::EachInput
    }

    fn input_topic(&self) -> Option<Topic> {
        Some(Topic::of::<TargetSample>())
    }

    fn output_topic(&self) -> Option<Topic> {
        Some(Topic::of::<JointSample>())
    }

    fn prepare(&mut self, side: &Self::Side, _now_ns: u64) {
        if let Some(s) = side.0.get() {
            self.permitted = s.motion_permitted == 1;
        }
    }

    fn step(
        &mut self,
        input: Option<&TargetSample>,
        side: &Self::Side,
        now_ns: u64,
        out: &mut JointSample,
    ) {
        let Some(t) = input else {
            return;
        };
        // Seeded from the measured joints only on a target the stage holds on (the arm is not
        // engaged), before the hold is output: the hold shows the seed, and the first motion
        // after it starts from exactly that seed (never from a newer one the output never
        // showed). Not while the drives follow commands or still move.
        if let Some(fb) = side
            .1
            .get()
            .filter(|fb| fb.drives.iter().all(|d| d.fresh == 1))
        {
            for arm in 0..ARMS {
                let f = t.arms[arm].flags;
                let holds = f & flags::VALID == 0 || f & flags::HOLD != 0;
                let seed = !self.ik.is_seeded(arm) || (holds && !self.permitted && fb.moving == 0);
                if !seed {
                    continue;
                }
                if let Some((q, grip)) = self.decoder.joints(&fb.arm_counts(arm)) {
                    self.ik.seed(arm, q, grip);
                }
            }
            // The endoscope likewise, from its four drives.
            let f = t.endoscope.flags;
            let holds = f & flags::VALID == 0 || f & flags::HOLD != 0;
            if !self.ik.is_endoscope_seeded() || (holds && !self.permitted && fb.moving == 0) {
                let mut c = [0i32; ENDOSCOPE_DRIVES];
                for (k, d) in fb.drives[ENDOSCOPE_DRIVE0..ENDOSCOPE_DRIVE0 + ENDOSCOPE_DRIVES]
                    .iter()
                    .enumerate()
                {
                    c[k] = d.actual_counts;
                }
                self.ik.seed_endoscope(self.endoscope_tx.from_counts(&c));
            }
        }
        *out = self.ik.step(t, now_ns);
        out.side = SideSeen::of(side.0.get(), side.1.get());
    }

    fn after(&mut self, out: &JointSample, _now_ns: u64) {
        let e = &out.endoscope;
        let code = if e.flags & flags::INPUT_REJECTED != 0 {
            e.error.max(1)
        } else {
            0
        };
        if code != self.logged_endoscope_err {
            if code != 0 {
                tracing::warn!(
                    code,
                    "endoscope target refused (limits): holding the last good command"
                );
            } else {
                tracing::info!("endoscope target accepted again");
            }
            self.logged_endoscope_err = code;
        }
        for arm in 0..ARMS {
            let a = &out.arms[arm];
            let e = if a.flags & flags::INPUT_REJECTED != 0 {
                a.error.max(1)
            } else {
                0
            };
            if e != self.logged_err[arm] {
                if e != 0 {
                    tracing::warn!(
                        arm,
                        code = a.error,
                        "IK refused the target: holding the last good command"
                    );
                } else {
                    tracing::info!(arm, "IK solving again");
                }
                self.logged_err[arm] = e;
            }
        }
    }

    fn errors(&self) -> u64 {
        self.ik.failures
    }

    fn counters(&self) -> Vec<(String, u64)> {
        vec![
            ("ik.failures".into(), self.ik.failures),
            ("ik.limited".into(), self.ik.limited),
        ]
    }
}

#[cfg(test)]
mod tests {
    // Tests report failures by panicking.
    #![allow(clippy::unwrap_used, clippy::panic)]
    use super::*;
    use microhand_runtime::Stage;
    use microhand_types::sample::{Pose, SafetySample};

    /// Counts are joints in units of 1e-6 rad (or m); the grip is drive 6.
    struct Micro;
    impl JointDecoder for Micro {
        fn joints(&self, c: &[i32; DRIVES_PER_ARM]) -> Option<([f64; 6], f64)> {
            let mut q = [0.0; 6];
            for k in 0..6 {
                q[k] = f64::from(c[k]) * 1e-6;
            }
            Some((q, f64::from(c[6]) * 1e-6))
        }
    }

    fn feedback(q: &[f64; 6]) -> Latest<FeedbackSample> {
        let mut fb = FeedbackSample::default();
        // Every drive answered (the endoscope's at counts 0: q = 0).
        for d in &mut fb.drives {
            d.fresh = 1;
        }
        for arm in 0..ARMS {
            for k in 0..DRIVES_PER_ARM {
                let d = &mut fb.drives[arm * DRIVES_PER_ARM + k];
                d.fresh = 1;
                d.actual_counts = if k < 6 {
                    (q[k] * 1e6).round() as i32
                } else {
                    0
                };
            }
        }
        Latest {
            value: Some(fb),
            rx_ns: 0,
            received: 1,
        }
    }

    fn not_permitted() -> Latest<SafetySample> {
        Latest {
            value: Some(SafetySample::default()),
            rx_ns: 0,
            received: 1,
        }
    }

    #[test]
    fn the_endoscope_target_is_checked_and_velocity_limited() {
        let cfg = Config::default_description().unwrap();
        let mut s = IkService::new(&cfg, Micro);
        let side = (not_permitted(), feedback(&[0.0; 6]));
        let mut t = TargetSample::default();
        let mut out = JointSample::default();
        s.prepare(&side, 0);
        s.step(Some(&t), &side, 0, &mut out);
        // Seeded at the measured joints (counts 0), held: the target is not valid.
        assert_eq!(out.endoscope.q, [0.0; 4]);
        assert_ne!(out.endoscope.flags & flags::HOLD, 0);
        // A target far away: limited to one cycle of the velocity limits, direction kept.
        let dt = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
        let v = cfg.endoscope.velocity_limits();
        t.endoscope = EndoscopeJoints {
            q: [0.5, 0.0, 0.0, 0.0],
            flags: flags::VALID | flags::CAMERA,
            error: 0,
        };
        s.step(Some(&t), &side, 1, &mut out);
        assert!((out.endoscope.q[0] - v[0] * dt).abs() < 1e-12);
        assert_ne!(out.endoscope.flags & flags::VELOCITY_LIMITED, 0);
        assert_ne!(out.endoscope.flags & flags::CAMERA, 0);
        // Beyond a joint limit: refused with the typed error, the last command held.
        let before = out.endoscope.q;
        t.endoscope.q = [0.0, 0.0, cfg.endoscope.insertion_range_m[1] + 0.01, 0.0];
        s.step(Some(&t), &side, 2, &mut out);
        assert_eq!(out.endoscope.q, before);
        assert_ne!(out.endoscope.flags & flags::INPUT_REJECTED, 0);
        assert_eq!(out.endoscope.error, 426);
        // NaN: refused as well.
        t.endoscope.q = [f64::NAN, 0.0, 0.0, 0.0];
        s.step(Some(&t), &side, 3, &mut out);
        assert_eq!(out.endoscope.q, before);
        assert_eq!(out.endoscope.error, 421);
    }

    #[test]
    fn the_first_motion_after_a_hold_starts_from_the_seed_the_hold_showed() {
        let cfg = Config::default_description().unwrap();
        let mut s = IkService::new(&cfg, Micro);
        let q_a: [f64; 6] =
            core::array::from_fn(|k| 0.5 * (cfg.limits.q_min[k] + cfg.limits.q_max[k]));
        let max0 = cfg.slave_ik.rotary_velocity_limit_rad_s[0]
            * f64::from(cfg.pipeline.cycle_period_us)
            * 1e-6;
        // A hold (the arm not engaged), motion not permitted, the drives at q_a: seeded there.
        let side = (not_permitted(), feedback(&q_a));
        let hold = TargetSample::default();
        let mut out = JointSample::default();
        s.prepare(&side, 0);
        s.step(Some(&hold), &side, 0, &mut out);
        for k in 0..6 {
            assert!(
                (out.arms[0].q[k] - q_a[k]).abs() < 1e-5,
                "{:?}",
                out.arms[0].q
            );
        }
        assert_ne!(out.arms[0].flags & flags::HOLD, 0);
        // The drives have since crept by 3 velocity-limit steps, and this stage has not yet
        // seen the permit; the teleop stage, which has, engages with a target at q_a. The
        // first motion starts from the seed the hold showed: no step beyond the limit.
        let mut q_b = q_a;
        q_b[0] += 3.0 * max0;
        let side = (not_permitted(), feedback(&q_b));
        let kin = SlaveKinematics::new(&cfg.slave, &cfg.limits);
        let g = kin.fk(&q_a);
        let mut go = TargetSample::default();
        for arm in 0..ARMS {
            go.arms[arm].pose = Pose::from_parts(&g.r, &g.p);
            go.arms[arm].flags = flags::VALID;
        }
        s.prepare(&side, 1_000_000);
        s.step(Some(&go), &side, 1_000_000, &mut out);
        assert_ne!(out.arms[0].flags & flags::VALID, 0);
        assert_eq!(out.arms[0].flags & flags::HOLD, 0);
        for k in 0..6 {
            assert!(
                (out.arms[0].q[k] - q_a[k]).abs() <= max0 * 1.000_001,
                "joint {k}: {} from the shown seed {}",
                out.arms[0].q[k],
                q_a[k]
            );
        }
    }
}
