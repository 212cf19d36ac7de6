//! A recording made by the real stages, in process: the master acquisition on a built-in
//! synthetic script, teleop, slave IK and tendon allocation through their `prepare` and `step`
//! with the side inputs a pipeline gives them (the newest safety state and drive feedback),
//! a watchdog that permits motion (with an optional hold and an operator's scale change) and
//! drives that reach each target one cycle later. For tests of [`crate::replay`] and for a
//! recording with known contents; pure apart from [`write`].
//!
//! Timing of cycle `k` (at `t0 = k` ms): master at `t0 + 5 µs`, safety states at `t0 + 0, 250,
//! 500, 750 µs`, teleop at `+30 µs`, slave IK at `+60 µs`, tendon at `+80 µs`, feedback at
//! `+100 µs`; a status report per stage every 100 cycles.

use crate::ReplayError;
use microhand_master::synthetic::Script;
use microhand_master::{Acquisition, ArmInput};
use microhand_recorder::capture::{Source, pipeline_sources};
use microhand_recorder::messages::Sample;
use microhand_recorder::writer::{self, CONFIG_KEY, WriteReport, WriterOptions};
use microhand_runtime::{Latest, Stage};
use microhand_slave_ik::stage::IkService;
use microhand_teleop::service::{TeleopOut, TeleopService};
use microhand_tendon::stage::{FeedbackDecoder, TendonService};
use microhand_types::config::Config;
use microhand_types::sample::{
    DRIVES, DRIVES_PER_ARM, DriveFeedback, ENDOSCOPE_DRIVE0, FeedbackSample, JointSample,
    MotorSample, ProcessStatus, SafetySample, UserCommand, command, flags, reason, stage,
};
use std::path::Path;

/// Monotonic time of cycle 0, ns (as after a boot).
pub const T0_NS: u64 = 5_000_000_000;
/// Cycle period, ns.
pub const PERIOD_NS: u64 = 1_000_000;
/// The stages' roles, as their status topics name them.
pub const ROLES: [&str; 3] = ["teleop", "slave-ik", "tendon"];

/// What happens in a synthetic run.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Cycles (1 ms each).
    pub cycles: u64,
    /// Built-in master script (`washer`, `circle`, `clutch`, `hold`).
    pub script: &'static str,
    /// First cycle in which the watchdog permits motion.
    pub permit_from: u64,
    /// A watchdog hold (permit withdrawn, not latched) over these cycles.
    pub hold: Option<(u64, u64)>,
    /// An operator's motion-scale command taking effect at this cycle.
    pub scale: Option<(u64, f64)>,
}

impl Plan {
    /// `cycles` of the washer script: motion permitted from 0.1 s (the operator engages at the
    /// script's clutch release, 1 s), an operator scale change at 1.2 s and a 50 ms hold at
    /// 1.5 s when the run is long enough.
    pub fn short(cycles: u64) -> Self {
        Self {
            cycles,
            script: "washer",
            permit_from: 100,
            hold: (cycles > 1600).then_some((1500, 1550)),
            scale: (cycles > 1300).then_some((1200, 0.4)),
        }
    }
}

/// The samples of a run, in publish order: (source index in [`sources`] order, receive time
/// ns, sample).
#[derive(Debug, Clone, Default)]
pub struct Run {
    /// The samples.
    pub samples: Vec<(usize, u64, Sample)>,
}

/// The recorded sources of a synthetic run: the pipeline's, without CAN buses, with the three
/// stages' status topics.
pub fn sources() -> Vec<Source> {
    let roles: Vec<String> = ROLES.iter().map(|r| r.to_string()).collect();
    pipeline_sources(&[], &roles)
}

const MASTER: usize = 0;
const TARGET: usize = 1;
const JOINTS: usize = 2;
const MOTORS: usize = 3;
const FEEDBACK: usize = 4;
const SAFETY: usize = 5;
const COMMAND: usize = 6;
const STATUS: usize = 7;

fn err(stage: &'static str) -> impl Fn(String) -> ReplayError {
    move |detail| ReplayError::Stage { stage, detail }
}

/// Runs `plan` with stages built from `cfg`.
pub fn run(cfg: &Config, plan: &Plan) -> Result<Run, ReplayError> {
    let script = Script::by_name(plan.script).ok_or_else(|| ReplayError::Stage {
        stage: "master",
        detail: format!("no built-in script {:?}", plan.script),
    })?;
    let mut acq = Acquisition::new(cfg);
    let mut teleop = TeleopService::new(cfg).map_err(|e| err("teleop")(e.to_string()))?;
    let decoder = FeedbackDecoder::new(cfg).map_err(|e| err("slave-ik")(e.to_string()))?;
    let mut ik = IkService::new(cfg, decoder);
    let mut tendon = TendonService::new(cfg).map_err(|e| err("tendon")(e.to_string()))?;
    let mut t_out = TeleopOut::default();
    let mut j_out = JointSample::default();
    let mut m_out = MotorSample::default();
    let mut safety: Latest<SafetySample> = Latest::default();
    let mut feedback: Latest<FeedbackSample> = Latest::default();
    let mut actual = [0i32; DRIVES];
    let mut safety_seq = 0u64;
    let mut scale = 0.0;
    let mut outputs = [(0u64, 0u64); 3];
    let mut out = Run::default();
    let push =
        |out: &mut Run, src: usize, t: u64, s: Sample| out.samples.push((src, t + 20_000, s));

    for k in 0..plan.cycles {
        let t0 = T0_NS + k * PERIOD_NS;
        let t_s = k as f64 * 1e-3;
        if let Some((at, kp)) = plan.scale
            && k == at
        {
            scale = kp;
            let c = UserCommand {
                seq: 1,
                t_ns: t0,
                value: kp,
                kind: command::SCALE,
                source: 7,
            };
            push(&mut out, COMMAND, t0, Sample::Command(c));
        }
        let held = plan.hold.is_some_and(|(a, b)| k >= a && k < b);
        let permitted = k >= plan.permit_from && !held;
        let safety_at = |w: u64, seq: u64| SafetySample {
            seq,
            t_ns: t0 + w * 250_000,
            motion_scale: scale,
            motion_permitted: u8::from(permitted),
            hold: u8::from(held),
            hold_reason: if held { reason::STAGE_LATE } else { 0 },
            reason: if k < plan.permit_from {
                reason::NOT_READY
            } else {
                0
            },
            generation: 1,
            ..SafetySample::default()
        };
        // The watchdog's first state of the cycle, then the master.
        safety_seq += 1;
        let s = safety_at(0, safety_seq);
        safety.value = Some(s);
        push(&mut out, SAFETY, s.t_ns, Sample::Safety(s));

        let inputs = [0, 1].map(|arm| ArmInput::Reading(script.sample(arm, t_s)));
        let m = acq.step(&inputs, t0 + 5_000);
        push(&mut out, MASTER, t0 + 5_000, Sample::Master(m));

        let side = (safety, feedback);
        let t = t0 + 30_000;
        teleop.prepare(&side, t);
        teleop.step(Some(&m), &side, t, &mut t_out);
        t_out.target.header = t_out.target.header.stamped(stage::TELEOP, t);
        let target = t_out.target;
        outputs[0] = (outputs[0].0 + 1, t);
        push(&mut out, TARGET, t, Sample::Target(target));

        let t = t0 + 60_000;
        ik.prepare(&side, t);
        ik.step(Some(&target), &side, t, &mut j_out);
        j_out.header = j_out.header.stamped(stage::SLAVE_IK, t);
        let joints = j_out;
        outputs[1] = (outputs[1].0 + 1, t);
        push(&mut out, JOINTS, t, Sample::Joints(joints));

        let t = t0 + 80_000;
        tendon.prepare(&(), t);
        tendon.step(Some(&joints), &(), t, &mut m_out);
        m_out.header = m_out.header.stamped(stage::TENDON, t);
        let motors = m_out;
        outputs[2] = (outputs[2].0 + 1, t);
        push(&mut out, MOTORS, t, Sample::Motors(motors));

        // The egress: the drives report where they are (the last target they were sent) and
        // are sent this cycle's targets while motion is permitted.
        let t = t0 + 100_000;
        let mut fb = FeedbackSample {
            header: motors.header.stamped(stage::EGRESS, t),
            moving: u8::from(permitted),
            all_enabled: 1,
            ..FeedbackSample::default()
        };
        for (i, d) in fb.drives.iter_mut().enumerate() {
            *d = DriveFeedback {
                actual_counts: actual[i],
                statusword: 0x1237,
                state: 5,
                fresh: 1,
                ..DriveFeedback::default()
            };
        }
        for (i, a) in actual.iter_mut().enumerate() {
            let f = if i < ENDOSCOPE_DRIVE0 {
                motors.arms[i / DRIVES_PER_ARM].flags
            } else {
                motors.endoscope.flags
            };
            if permitted
                && f & flags::VALID != 0
                && let Some(c) = motors.target_counts(i)
            {
                *a = c;
            }
            fb.sent_counts[i] = *a;
        }
        feedback.value = Some(fb);
        push(&mut out, FEEDBACK, t, Sample::Feedback(fb));

        for w in 1..4 {
            safety_seq += 1;
            let s = safety_at(w, safety_seq);
            safety.value = Some(s);
            push(&mut out, SAFETY, s.t_ns, Sample::Safety(s));
        }
        if k % 100 == 99 {
            for (i, (n, last)) in outputs.iter().enumerate() {
                let s = ProcessStatus {
                    cycles: *n,
                    t_last_output_ns: *last,
                    t_ns: t0 + 900_000,
                    errors: 0,
                    pid: 4242 + i as u32,
                    ..ProcessStatus::default()
                };
                push(&mut out, STATUS + i, s.t_ns, Sample::Status(s));
            }
        }
    }
    Ok(out)
}

/// Writes `run` as a recording of a pipeline configured by `cfg` (the configuration in its
/// metadata, as `microhand record` writes it). The file must not exist.
pub fn write(path: &Path, cfg: &Config, run: &Run) -> Result<WriteReport, ReplayError> {
    let toml = toml::to_string(cfg).map_err(|e| ReplayError::Write(e.to_string()))?;
    let opts = WriterOptions {
        clock_offset_ns: 1_700_000_000_000_000_000,
        ..WriterOptions::default()
    };
    let meta = [(CONFIG_KEY.to_string(), toml)];
    let (mut producer, handle) = writer::start(path, sources(), &opts, &meta)?;
    for (src, t, s) in &run.samples {
        producer.push_wait(*src, *t, *s)?;
    }
    Ok(handle.finish(producer)?)
}
