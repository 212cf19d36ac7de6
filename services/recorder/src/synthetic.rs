//! A full pipeline's worth of synthetic samples, shaped like the real ones: per 1 ms cycle one
//! master, target, joints, motors and feedback sample (both arms moving on slow sinusoids, the
//! header stamped by each stage), four safety samples (the watchdog's 250 µs period), one
//! transmitted (SYNC + one RPDO per drive) and one received (one TPDO per drive) CAN batch per
//! bus, and every 100 cycles one status report per process. For tests and for measuring the
//! recorder's cost and file size; it is pure (the caller gives the cycle and its time).
//!
//! ```
//! use microhand_recorder::synthetic::Synthetic;
//! let s = Synthetic::default_pipeline();
//! let mut out = Vec::new();
//! s.cycle(0, 1_000_000, &mut out);
//! // 5 chain samples, 4 safety, a tx and an rx batch per bus (9), a status per process (15):
//! assert_eq!(out.len(), 5 + 4 + 2 * 9 + 15); // cycle 0 carries the status reports
//! ```

use crate::capture::{Source, pipeline_sources};
use crate::messages::Sample;
use microhand_types::sample::{
    ARMS, CanBatch, DRIVES, DRIVES_PER_ARM, DriveFeedback, ENDOSCOPE_DRIVE0, ENDOSCOPE_DRIVES,
    FeedbackSample, Header, JointSample, MasterSample, MotorSample, Pose, ProcessStatus,
    RawCanFrame, SafetySample, TargetSample, flags, stage,
};

/// A synthetic pipeline: its CAN buses (two drives each, arm-major as the default layout) and
/// its processes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Synthetic {
    interfaces: Vec<String>,
    roles: Vec<String>,
}

/// Cycle period, ns (1 kHz).
pub const PERIOD_NS: u64 = 1_000_000;
/// Watchdog samples per cycle.
pub const SAFETY_PER_CYCLE: u64 = 4;

impl Synthetic {
    /// A pipeline with these bus interfaces and process roles.
    pub fn new(interfaces: Vec<String>, roles: Vec<String>) -> Self {
        Self { interfaces, roles }
    }

    /// The default layout: 9 buses `mh0..mh8`, 15 processes.
    pub fn default_pipeline() -> Self {
        let interfaces = (0..9).map(|b| format!("mh{b}")).collect();
        let mut roles: Vec<String> = ["watchdog", "tendon", "slave-ik", "teleop"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        roles.extend((0..9).map(|b| format!("drive-sim-{b}")));
        roles.push("can-egress".into());
        roles.push("master".into());
        Self::new(interfaces, roles)
    }

    /// The sources, as [`pipeline_sources`] orders them.
    pub fn sources(&self) -> Vec<Source> {
        pipeline_sources(&self.interfaces, &self.roles)
    }

    /// Appends cycle `k`'s samples, acquired at `t_ns` (`CLOCK_MONOTONIC`), as (source index,
    /// sample) pairs, in the order the pipeline publishes them.
    pub fn cycle(&self, k: u64, t_ns: u64, out: &mut Vec<(usize, Sample)>) {
        let seq = k + 1;
        let t = t_ns as f64 * 1e-9;
        let stamp = |h: Header, st: usize, us: u64| h.stamped(st, t_ns + us * 1000);
        let h = stamp(Header::new(seq, t_ns), stage::MASTER, 6);

        let mut m = MasterSample {
            header: h,
            ..MasterSample::default()
        };
        for a in 0..ARMS {
            let arm = &mut m.arms[a];
            for (i, q) in arm.q_rad.iter_mut().enumerate() {
                *q = 0.4 * (0.5 * t + i as f64 + a as f64).sin();
            }
            arm.grip_rad = 0.3 + 0.2 * (1.3 * t).sin();
            arm.pose = pose(t, a);
            arm.flags = flags::VALID | flags::ENGAGED;
        }
        out.push((0, Sample::Master(m)));

        let h = stamp(h, stage::TELEOP, 21);
        let mut tg = TargetSample {
            header: h,
            motion_scale: 0.3,
            ..TargetSample::default()
        };
        for a in 0..ARMS {
            tg.arms[a].pose = pose(t + 0.01, a);
            tg.arms[a].grip_rad = m.arms[a].grip_rad * 0.9;
            tg.arms[a].flags = m.arms[a].flags;
        }
        for (i, q) in tg.endoscope.q.iter_mut().enumerate() {
            *q = 0.02 * (0.3 * t + i as f64).sin();
        }
        tg.endoscope.flags = flags::VALID;
        out.push((1, Sample::Target(tg)));

        let h = stamp(h, stage::SLAVE_IK, 38);
        let mut j = JointSample {
            header: h,
            ..JointSample::default()
        };
        for a in 0..ARMS {
            for i in 0..6 {
                j.arms[a].q[i] = 0.8 * m.arms[a].q_rad[i];
                j.arms[a].actuators[i] = 0.7 * m.arms[a].q_rad[i] + 0.01;
            }
            j.arms[a].grip_rad = tg.arms[a].grip_rad;
            j.arms[a].flags = m.arms[a].flags;
        }
        j.endoscope = tg.endoscope;
        out.push((2, Sample::Joints(j)));

        let h = stamp(h, stage::TENDON, 52);
        let mut mo = MotorSample {
            header: h,
            ..MotorSample::default()
        };
        for a in 0..ARMS {
            for d in 0..DRIVES_PER_ARM {
                let rad = 40.0 * j.arms[a].actuators[d % 6] + d as f64 * 0.1;
                mo.arms[a].motor_rad[d] = rad;
                mo.arms[a].target_counts[d] = (rad * 4096.0 / core::f64::consts::TAU) as i32;
            }
            for r in mo.arms[a].residual_m.iter_mut() {
                *r = 1e-9 * (t * 3.0).cos();
            }
            mo.arms[a].flags = m.arms[a].flags;
        }
        for d in 0..ENDOSCOPE_DRIVES {
            let rad = 160.0 * j.endoscope.q[d];
            mo.endoscope.motor_rad[d] = rad;
            mo.endoscope.target_counts[d] = (rad * 2048.0 / core::f64::consts::TAU) as i32;
        }
        mo.endoscope.flags = flags::VALID;
        out.push((3, Sample::Motors(mo)));

        let h = stamp(h, stage::EGRESS, 81);
        let mut fb = FeedbackSample {
            header: h,
            moving: 1,
            all_enabled: 1,
            ..FeedbackSample::default()
        };
        for a in 0..ARMS {
            for d in 0..DRIVES_PER_ARM {
                let i = a * DRIVES_PER_ARM + d;
                let target = mo.arms[a].target_counts[d];
                fb.sent_counts[i] = target;
                fb.drives[i] = DriveFeedback {
                    actual_counts: target - ((k + i as u64) % 3) as i32,
                    statusword: 0x1237,
                    state: 5,
                    fresh: 1,
                    ..DriveFeedback::default()
                };
            }
        }
        for d in 0..ENDOSCOPE_DRIVES {
            let i = ENDOSCOPE_DRIVE0 + d;
            let target = mo.endoscope.target_counts[d];
            fb.sent_counts[i] = target;
            fb.drives[i] = DriveFeedback {
                actual_counts: target - ((k + i as u64) % 3) as i32,
                statusword: 0x1237,
                state: 5,
                fresh: 1,
                ..DriveFeedback::default()
            };
        }
        out.push((4, Sample::Feedback(fb)));

        for w in 0..SAFETY_PER_CYCLE {
            out.push((
                5,
                Sample::Safety(SafetySample {
                    seq: SAFETY_PER_CYCLE * k + w + 1,
                    t_ns: t_ns + 600_000 + w * 250_000,
                    motion_permitted: 1,
                    generation: 1,
                    ..SafetySample::default()
                }),
            ));
        }

        let first_bus = 7;
        for b in 0..self.interfaces.len() {
            let mut tx = CanBatch {
                header: h,
                bus: b as u32,
                ..CanBatch::default()
            };
            let mut rx = CanBatch {
                header: h,
                bus: b as u32,
                ..CanBatch::default()
            };
            push_frame(&mut tx, 0x80, &[]);
            for node in 0..2usize {
                let i = (2 * b + node) % DRIVES;
                let target = fb.sent_counts[i].to_le_bytes();
                let actual = fb.drives[i].actual_counts.to_le_bytes();
                let id = node as u32 + 1;
                let cw = 0x000Fu16.to_le_bytes();
                push_frame(
                    &mut tx,
                    0x200 + id,
                    &[cw[0], cw[1], target[0], target[1], target[2], target[3]],
                );
                let sw = fb.drives[i].statusword.to_le_bytes();
                push_frame(
                    &mut rx,
                    0x180 + id,
                    &[sw[0], sw[1], actual[0], actual[1], actual[2], actual[3]],
                );
            }
            out.push((first_bus + 2 * b, Sample::Can(tx)));
            out.push((first_bus + 2 * b + 1, Sample::Can(rx)));
        }

        if k.is_multiple_of(100) {
            let first_status = first_bus + 2 * self.interfaces.len();
            for r in 0..self.roles.len() {
                out.push((
                    first_status + r,
                    Sample::Status(ProcessStatus {
                        cycles: k,
                        t_last_output_ns: t_ns,
                        t_ns: t_ns + 900_000,
                        errors: 0,
                        pid: 1000 + r as u32,
                        ..ProcessStatus::default()
                    }),
                ));
            }
        }
    }
}

fn pose(t: f64, arm: usize) -> Pose {
    let (s, c) = (0.3 * t + arm as f64).sin_cos();
    Pose {
        r: [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0],
        p_m: [0.1 * s, 0.05 * c, 0.02 * (t * 0.7).sin() - 0.05],
    }
}

fn push_frame(b: &mut CanBatch, id: u32, data: &[u8]) {
    let n = b.count as usize;
    if n >= b.frames.len() {
        return;
    }
    let mut f = RawCanFrame {
        id,
        len: data.len().min(8) as u8,
        ..RawCanFrame::default()
    };
    f.data[..data.len().min(8)].copy_from_slice(&data[..data.len().min(8)]);
    b.frames[n] = f;
    b.count += 1;
}
