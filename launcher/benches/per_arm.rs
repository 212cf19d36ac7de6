//! One arm's per-cycle kinematics, end to end: master check + forward kinematics (appendix 1),
//! the relative teleop mapping (eq. 26 with Kp), slave inverse kinematics (eqs. 11-21), the RCM
//! actuators (eqs. 15-16), the tendon allocation (eq. 27, least squares) and the encoder counts.
//! Target: well under 1 us per arm (the pipeline runs two arms at 1 kHz).
//!
//! Run: `cargo bench -p microhand --bench per_arm`.

use criterion::{Criterion, criterion_group, criterion_main};
use microhand_master::kinematics::MasterKinematics;
use microhand_slave_ik::{SlaveKinematics, actuators};
use microhand_tendon::{TendonMap, Transmission, WristJoints};
use microhand_types::config::Config;
use microhand_types::screw::Rigid;
use std::hint::black_box;

/// Everything one arm needs per cycle, built once.
struct Arm {
    cfg: Config,
    master: MasterKinematics,
    slave: SlaveKinematics,
    tendon: TendonMap,
    tx: Transmission,
    /// Master pose and slave pose at engagement (the relative mapping's references).
    master0: Rigid,
    slave0: Rigid,
    q: [f64; 6],
}

impl Arm {
    fn new() -> Option<Self> {
        let cfg = Config::default_description().ok()?;
        let master = MasterKinematics::new(&cfg.master);
        let slave = SlaveKinematics::new(&cfg.slave, &cfg.limits);
        let tendon = TendonMap::new(&cfg.tendon).ok()?;
        let tx = Transmission::new(&cfg.drivetrain);
        let q = [0.1, -0.15, 0.03, 0.2, 0.1, -0.1];
        let master0 = master.fk(&[0.0, 0.2, 0.1, 0.0, 0.0, 0.0]);
        let slave0 = slave.fk(&q);
        Some(Self {
            cfg,
            master,
            slave,
            tendon,
            tx,
            master0,
            slave0,
            q,
        })
    }

    /// One cycle for one arm; returns the seven drive targets.
    fn cycle(&mut self, qm: &[f64; 6], grip: f64) -> [i32; 7] {
        if self.master.check(qm, grip).is_err() {
            return [0; 7];
        }
        let m = self.master.fk(qm);
        // Relative teleop mapping: position increments scaled by Kp, orientation offset kept.
        let kp = self.cfg.teleop.motion_scale;
        let target = Rigid {
            r: m.r * self.master0.r.transpose() * self.slave0.r,
            p: self.slave0.p + (m.p - self.master0.p) * kp,
        };
        let Ok(q) = self.slave.ik(&target, &self.q) else {
            return [0; 7];
        };
        self.q = q;
        let Ok(act) = actuators::to_actuators(&self.cfg.slave, &q) else {
            return [0; 7];
        };
        let w = WristJoints {
            roll: q[3],
            pitch: q[4],
            yaw: q[5],
            grip,
        };
        let Ok(a) = self.tendon.allocate(&w) else {
            return [0; 7];
        };
        self.tx
            .to_counts(&self.tx.motor_rad(&act, &a.motors_rad))
            .unwrap_or([0; 7])
    }
}

fn per_arm(c: &mut Criterion) {
    let Some(mut arm) = Arm::new() else {
        eprintln!("per_arm: the default configuration does not load");
        std::process::exit(1);
    };
    // A small hand motion around the engagement pose, 256 samples.
    let path: Vec<([f64; 6], f64)> = (0..256)
        .map(|i| {
            let t = f64::from(i) / 256.0 * std::f64::consts::TAU;
            (
                [
                    0.05 * t.sin(),
                    0.2 + 0.05 * t.cos(),
                    0.1 + 0.03 * (2.0 * t).sin(),
                    0.2 * t.sin(),
                    0.15 * t.cos(),
                    0.1 * (3.0 * t).sin(),
                ],
                0.3 + 0.2 * t.sin(),
            )
        })
        .collect();
    // Every sample must go through the whole chain (not an early error return).
    if path.iter().any(|(qm, g)| arm.cycle(qm, *g) == [0; 7]) {
        eprintln!("per_arm: the benchmark path is not reachable end to end");
        std::process::exit(1);
    }
    let mut i = 0usize;
    c.bench_function(
        "per_arm: master FK + slave IK + actuators + tendons + counts",
        |b| {
            b.iter(|| {
                let (qm, g) = &path[i & 255];
                i = i.wrapping_add(1);
                black_box(arm.cycle(black_box(qm), black_box(*g)))
            })
        },
    );
}

/// The stages one by one, on the same path, to see where the time goes.
fn stages(c: &mut Criterion) {
    let Some(arm) = Arm::new() else {
        eprintln!("per_arm: the default configuration does not load");
        std::process::exit(1);
    };
    let q = arm.q;
    let qm = [0.02, 0.22, 0.11, 0.1, 0.1, 0.05];
    let target = arm.slave.fk(&q);
    let near = [q[0] + 0.01, q[1], q[2], q[3] - 0.01, q[4], q[5]];
    let w = WristJoints {
        roll: q[3],
        pitch: q[4],
        yaw: q[5],
        grip: 0.4,
    };
    let act = [q[0], 0.01, -0.02, 0.0, 0.0, 0.0];
    c.bench_function("stage: master check + FK (appendix 1)", |b| {
        b.iter(|| {
            let qm = black_box(&qm);
            let ok = arm.master.check(qm, 0.3).is_ok();
            (ok, arm.master.fk(qm))
        })
    });
    c.bench_function("stage: slave IK (eqs. 11-21)", |b| {
        b.iter(|| arm.slave.ik(black_box(&target), black_box(&near)))
    });
    c.bench_function("stage: actuators + tendon allocate + counts", |b| {
        b.iter(|| {
            let a = actuators::to_actuators(&arm.cfg.slave, black_box(&q));
            let t = arm.tendon.allocate(black_box(&w));
            match (a, t) {
                (Ok(_), Ok(t)) => arm
                    .tx
                    .to_counts(&arm.tx.motor_rad(&act, &t.motors_rad))
                    .ok(),
                _ => None,
            }
        })
    });
}

criterion_group!(benches, per_arm, stages);
criterion_main!(benches);
