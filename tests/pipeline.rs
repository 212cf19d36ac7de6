//! The whole pipeline with the real processes, started by `microhand up` (one test at a time: the
//! CI machine has two cores). Each test observes the run through its own iceoryx2 subscriber on
//! the test's private service prefix, and checks that nothing is left in shared memory.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{Proc, TestEnv, pipeline_lock};
use microhand_types::config::Config;
use microhand_types::ipc::{self, Inlet};
use microhand_types::sample::{
    ARMS, DRIVES_PER_ARM, FeedbackSample, JointSample, MotorSample, TargetSample, flags,
};
use std::collections::HashMap;
use std::process::Command;
use std::time::{Duration, Instant};

fn up(t: &TestEnv, extra: &[&str]) -> Proc {
    let cfg = t.tolerant_config();
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("up")
        .arg("--config")
        .arg(&cfg)
        .arg("--prefix")
        .arg(&t.prefix)
        .arg("--run-dir")
        .arg(t.path("run"))
        .args(extra)
        .env("RUST_LOG", "info");
    let mut p = Proc::spawn(c, None);
    p.wait_for_stdout("microhand-ready", Duration::from_secs(90));
    p
}

fn cmd(t: &TestEnv, words: &[&str]) -> String {
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("cmd")
        .arg("--config")
        .arg(t.tolerant_config())
        .arg("--prefix")
        .arg(&t.prefix)
        .args(words);
    let (st, out, err) = microhand_testkit::run(c, None, Duration::from_secs(20));
    assert!(st.success(), "cmd {words:?}: {out}{err}");
    out
}

/// What a test records from the running pipeline.
#[derive(Default)]
struct Trace {
    targets: Vec<TargetSample>,
    joints: Vec<JointSample>,
    motors: Vec<MotorSample>,
    feedback: Vec<FeedbackSample>,
}

fn record(t: &TestEnv, secs: f64, mut during: impl FnMut(f64)) -> Trace {
    let node = ipc::node(&t.prefix, "test-observer").unwrap();
    let targets = Inlet::<TargetSample>::open(&node, &t.prefix, &ipc::TARGET, None).unwrap();
    let joints = Inlet::<JointSample>::open(&node, &t.prefix, &ipc::JOINTS, None).unwrap();
    let motors = Inlet::<MotorSample>::open(&node, &t.prefix, &ipc::MOTORS, None).unwrap();
    let feedback = Inlet::<FeedbackSample>::open(&node, &t.prefix, &ipc::FEEDBACK, None).unwrap();
    let mut tr = Trace::default();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < secs {
        while let Ok(Some(s)) = targets.receive() {
            tr.targets.push(s);
        }
        while let Ok(Some(s)) = joints.receive() {
            tr.joints.push(s);
        }
        while let Ok(Some(s)) = motors.receive() {
            tr.motors.push(s);
        }
        while let Ok(Some(s)) = feedback.receive() {
            tr.feedback.push(s);
        }
        during(start.elapsed().as_secs_f64());
        std::thread::sleep(Duration::from_micros(500));
    }
    tr
}

fn stop(mut p: Proc) -> String {
    p.signal(libc::SIGTERM);
    let st = p.wait(Duration::from_secs(30));
    if !st.success() {
        p.fail("microhand up did not exit cleanly");
    }
    p.stderr()
}

/// Largest per-cycle joint step of the commanded joints, per joint, over the trace.
fn max_joint_steps(js: &[JointSample]) -> [[f64; 6]; ARMS] {
    let mut m = [[0.0; 6]; ARMS];
    for w in js.windows(2) {
        if w[1].header.seq != w[0].header.seq + 1 {
            continue;
        }
        for arm in 0..ARMS {
            let (a, b) = (&w[0].arms[arm], &w[1].arms[arm]);
            if a.flags & flags::VALID == 0 || b.flags & flags::VALID == 0 {
                continue;
            }
            for j in 0..6 {
                m[arm][j] = f64::max(m[arm][j], (b.q[j] - a.q[j]).abs());
            }
        }
    }
    m
}

fn limits_per_cycle(cfg: &Config) -> [f64; 6] {
    let dt = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
    let v = cfg.slave_ik.rotary_velocity_limit_rad_s;
    [
        v[0] * dt,
        v[1] * dt,
        cfg.slave_ik.insertion_velocity_limit_m_s * dt,
        v[2] * dt,
        v[3] * dt,
        v[4] * dt,
    ]
}

/// The slave's measured tool pose (drive actual counts -> tendons inverse -> eqs. 15-16 -> slave
/// FK) follows the pose the teleop mapping computed from the master; engagement, clutch,
/// re-engagement and a scale change make no jump; the CAN log decoded with the DBC carries the
/// targets the tendon allocation published; nothing is left in shared memory.
#[test]
fn synthetic_washer_task_is_followed_without_jumps() {
    let _g = pipeline_lock();
    let t = TestEnv::new("washer");
    let log = t.path("can.log");
    let p = up(&t, &["--can-log", log.to_str().unwrap()]);
    let mut scaled = false;
    let tr = record(&t, 14.0, |s| {
        if s > 7.0 && !scaled {
            scaled = true;
            let out = cmd(&t, &["scale", "0.3"]);
            assert!(out.contains("motion_permitted=1"), "{out}");
        }
    });
    let logs = stop(p);
    let cfg = Config::default_description().unwrap();

    // 1. The pipeline ran and engaged.
    assert!(
        tr.targets.len() > 10_000,
        "only {} target samples",
        tr.targets.len()
    );
    let engaged = tr
        .targets
        .iter()
        .filter(|s| s.arms[1].flags & flags::ENGAGED != 0)
        .count();
    assert!(
        engaged > 5_000,
        "right arm engaged only {engaged} cycles\n{logs}"
    );
    assert!(logs.contains("engaged"), "{logs}");
    assert!(logs.contains("motion scale changed"), "{logs}");
    assert!(tr.targets.last().unwrap().motion_scale == 0.3);

    // 2. No jump: every commanded joint step within its velocity limit (plus rounding).
    let lim = limits_per_cycle(&cfg);
    let steps = max_joint_steps(&tr.joints);
    for arm in 0..ARMS {
        for j in 0..6 {
            assert!(
                steps[arm][j] <= lim[j] * 1.0001,
                "arm {arm} joint {j}: step {} > {}",
                steps[arm][j],
                lim[j]
            );
        }
    }

    // 3. Tracking: measured pose vs the target of the same cycle.
    let decoder = microhand_tendon::stage::FeedbackDecoder::new(&cfg).unwrap();
    let kin = microhand_slave_ik::kinematics::SlaveKinematics::new(&cfg.slave, &cfg.limits);
    let by_seq: HashMap<u64, &TargetSample> =
        tr.targets.iter().map(|s| (s.header.seq, s)).collect();
    let mut worst_mm: f64 = 0.0;
    let mut compared = 0;
    // Compare only in steady following: moving, and no quick stop in the previous 300 cycles
    // (after a quick stop the drives re-enable at their actual position and catch up).
    let mut since_stop = 0usize;
    for fb in tr.feedback.iter() {
        since_stop = if fb.quick_stop == 1 || fb.moving == 0 {
            0
        } else {
            since_stop + 1
        };
        if since_stop < 300 {
            continue;
        }
        let Some(target) = by_seq.get(&fb.header.seq) else {
            continue;
        };
        let a = &target.arms[1];
        if a.flags & flags::ENGAGED == 0 {
            continue;
        }
        let mut c = [0i32; DRIVES_PER_ARM];
        for k in 0..DRIVES_PER_ARM {
            c[k] = fb.drives[DRIVES_PER_ARM + k].actual_counts;
        }
        let (q, _) = decoder.joints(&c).unwrap();
        let g = kin.fk(&q);
        let err = (g.p - a.pose.position()).norm() * 1e3;
        worst_mm = worst_mm.max(err);
        compared += 1;
    }
    assert!(compared > 3_000, "compared only {compared} cycles");
    // Bound: the drive loop lags its target by a few cycles; at the script's hand speeds
    // (scaled by Kp) this stays well under 1 mm.
    assert!(worst_mm < 1.0, "worst tracking error {worst_mm:.3} mm");

    // 4. The CAN log, decoded with the DBC, carries the tendon allocation's targets.
    let dbc = microhand_can::dbc::load_dbc(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/microhand-cia402.dbc"
    )))
    .unwrap();
    let slots = cfg.drive_slots().unwrap();
    let mut published: Vec<std::collections::HashSet<i32>> = vec![Default::default(); slots.len()];
    for m in &tr.motors {
        for arm in 0..ARMS {
            if m.arms[arm].flags & flags::VALID != 0 {
                for k in 0..DRIVES_PER_ARM {
                    published[arm * DRIVES_PER_ARM + k].insert(m.arms[arm].target_counts[k]);
                }
            }
        }
    }
    let text = std::fs::read_to_string(&log).unwrap();
    let mut seen_targets = 0usize;
    let mut matched = 0usize;
    let mut held = 0usize;
    // Before a drive's first commanded target, the egress holds it at its actual position.
    let mut started = vec![false; slots.len()];
    for line in text.lines() {
        let rec = microhand_can::candump::parse_line(line).unwrap();
        let id = rec.frame.id();
        if !(0x201..=0x27F).contains(&id) {
            continue;
        }
        let bus = cfg
            .can
            .bus
            .iter()
            .position(|b| b.interface == rec.iface)
            .unwrap();
        let node = (id - 0x200) as u8;
        let drive = slots
            .iter()
            .position(|s| s.bus == bus && s.node_id == node)
            .unwrap();
        let sig = dbc.decode(id, rec.frame.data()).unwrap();
        let target = sig.iter().find(|(n, _)| *n == "TargetPosition").unwrap().1 as i32;
        let cw = sig.iter().find(|(n, _)| *n == "Controlword").unwrap().1 as u16;
        if cw != 0x0F {
            continue;
        }
        started[drive] |= published[drive].contains(&target);
        if !started[drive] {
            continue;
        }
        seen_targets += 1;
        if published[drive].contains(&target) {
            matched += 1;
        } else {
            held += 1;
        }
    }
    assert!(
        seen_targets > 10_000,
        "only {seen_targets} RPDOs with enable-operation in the log"
    );
    // Every moving target in the log came from the tendon allocation; the few others are the
    // hold-at-actual targets sent while enabling, before the first command.
    assert!(
        matched as f64 >= 0.97 * seen_targets as f64,
        "{matched} of {seen_targets} matched ({held} others)"
    );

    t.assert_no_ipc_left();
}

/// Bad master input over UDP (a corrupted datagram, an out-of-order one, a NaN joint, a joint
/// beyond its limit): each is logged with its reason and the slave holds, never moves.
#[test]
fn bad_master_datagrams_hold_the_slave() {
    use microhand_master::datagram::{Datagram, encode};
    let _g = pipeline_lock();
    let t = TestEnv::new("udp");
    let port = 40_000 + (std::process::id() % 20_000) as u16;
    let addr = format!("127.0.0.1:{port}");
    let p = up(&t, &["--source", "udp", &addr]);
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut seq = [0u64; 2];
    let mut send = |arm: usize, q: [f64; 6], clutch: bool, mangle: u8| {
        seq[arm] += 1;
        let d = Datagram {
            arm,
            seq: if mangle == 2 { 1 } else { seq[arm] },
            device_time_ns: 0,
            q_rad: q,
            grip_rad: 0.3,
            clutch,
            camera_pedal: false,
        };
        let mut b = encode(&d);
        if mangle == 1 {
            b[30] ^= 0x55; // corrupted in transit: CRC mismatch
        }
        sock.send_to(&b, &addr).unwrap();
    };
    // (start s, end s, what): 0 good, 1 corrupted, 2 out of order, 3 NaN, 4 beyond the limit.
    let phases = [
        (0.0, 1.5, 0u8),
        (1.5, 3.5, 0),
        (3.5, 4.0, 1),
        (4.0, 4.5, 0),
        (4.5, 5.0, 2),
        (5.0, 5.5, 3),
        (5.5, 6.0, 4),
    ];
    let node = ipc::node(&t.prefix, "test-observer").unwrap();
    let joints = Inlet::<JointSample>::open(&node, &t.prefix, &ipc::JOINTS, None).unwrap();
    let mut trace: Vec<(f64, JointSample)> = Vec::new();
    let start = Instant::now();
    let mut k = 0u64;
    while start.elapsed().as_secs_f64() < 6.0 {
        let s = start.elapsed().as_secs_f64();
        let phase = phases
            .iter()
            .find(|(a, b, _)| s >= *a && s < *b)
            .map(|p| p.2)
            .unwrap_or(0);
        let clutch = s < 1.0;
        let w = 0.1 * (2.0 * std::f64::consts::PI * 0.5 * s).sin();
        let mut q = [w, 0.5 * w, -0.5 * w, 0.0, 0.0, 0.0];
        let mut mangle = 0;
        match phase {
            1 => mangle = 1,
            2 => mangle = 2,
            3 => q[2] = f64::NAN,
            4 => q[0] = 3.0,
            _ => {}
        }
        for arm in 0..2 {
            send(arm, q, clutch, mangle);
        }
        while let Ok(Some(j)) = joints.receive() {
            trace.push((s, j));
        }
        k += 1;
        let next = Duration::from_micros(1000 * k);
        if let Some(d) = next.checked_sub(start.elapsed()) {
            std::thread::sleep(d);
        }
    }
    drop(joints);
    drop(node);
    let logs = stop(p);
    // Moving while the input was good and engaged.
    let moving = |a: f64, b: f64| {
        let v: Vec<f64> = trace
            .iter()
            .filter(|(s, _)| *s >= a && *s < b)
            .map(|(_, j)| j.arms[1].q[0])
            .collect();
        v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
    };
    assert!(
        moving(2.0, 3.5) > 1e-3,
        "the slave did not follow good datagrams\n{logs}"
    );
    // Every bad phase: after one in-flight cycle, the commanded joints do not move.
    for (a, b, what) in phases.iter().filter(|p| p.2 != 0) {
        let span = moving(a + 0.02, *b);
        assert!(
            span < 1e-9,
            "phase {what}: the slave moved {span} rad on bad input\n{logs}"
        );
    }
    for needle in [
        "CRC mismatch",
        "out of order",
        "non-finite",
        "master input rejected",
    ] {
        assert!(logs.contains(needle), "no {needle:?} in the logs\n{logs}");
    }
    t.assert_no_ipc_left();
}

/// Camera-control mode in the running pipeline (`microhand up`, both hands tracing circles):
/// `cmd mode camera` freezes both instrument arms' targets while the endoscope's drives follow
/// the hands; `cmd mode teleop` re-engages the instruments with no step beyond the velocity
/// limits (joints and drive targets), and the CAN log carries the endoscope's moving targets.
#[test]
fn camera_mode_moves_the_endoscope_and_holds_the_instruments() {
    use microhand_types::sample::{ENDOSCOPE_DRIVE0, ENDOSCOPE_DRIVES};
    let _g = pipeline_lock();
    let t = TestEnv::new("camera");
    let log = t.path("can.log");
    let p = up(
        &t,
        &[
            "--source",
            "synthetic",
            "circle",
            "--can-log",
            log.to_str().unwrap(),
        ],
    );
    let (mut entered, mut left) = (false, false);
    let tr = record(&t, 10.0, |s| {
        if s > 3.0 && !entered {
            entered = true;
            let out = cmd(&t, &["mode", "camera"]);
            assert!(out.contains("mode=camera"), "{out}");
        }
        if s > 7.0 && !left {
            left = true;
            let out = cmd(&t, &["mode", "teleop"]);
            assert!(out.contains("mode=teleop"), "{out}");
        }
    });
    let logs = stop(p);
    let cfg = Config::default_description().unwrap();
    assert!(logs.contains("camera control: instruments held"), "{logs}");
    assert!(logs.contains("camera control ended"), "{logs}");

    // The camera window, as teleop published it.
    let in_camera = |s: &TargetSample| s.endoscope.flags & flags::CAMERA != 0;
    let cam: Vec<&TargetSample> = tr.targets.iter().filter(|s| in_camera(s)).collect();
    assert!(
        cam.len() > 2_000,
        "only {} camera cycles\n{logs}",
        cam.len()
    );
    let engaged_before = tr
        .targets
        .iter()
        .take_while(|s| !in_camera(s))
        .filter(|s| s.arms[1].flags & flags::ENGAGED != 0)
        .count();
    assert!(engaged_before > 500, "not engaged before: {engaged_before}");
    // Instrument targets frozen, the endoscope's moving.
    for s in &cam {
        for arm in 0..ARMS {
            assert_eq!(s.arms[arm].pose, cam[0].arms[arm].pose, "arm {arm} moved");
        }
    }
    let q_span: f64 = (0..ENDOSCOPE_DRIVES)
        .map(|k| {
            let v = cam.iter().map(|s| s.endoscope.q[k]);
            v.clone().fold(f64::MIN, f64::max) - v.fold(f64::MAX, f64::min)
        })
        .sum();
    assert!(q_span > 0.01, "the endoscope hardly moved: {q_span}");

    // The drives: the endoscope's sent targets move, the instruments' stand still (after the
    // IK's few cycles of catching up with the frozen target).
    let seqs: std::collections::HashSet<u64> = cam.iter().map(|s| s.header.seq).collect();
    let fb: Vec<&FeedbackSample> = tr
        .feedback
        .iter()
        .filter(|f| seqs.contains(&f.header.seq) && f.moving == 1)
        .skip(100)
        .collect();
    assert!(fb.len() > 1_000, "only {} moving camera cycles", fb.len());
    let distinct = |d: usize| {
        fb.iter()
            .map(|f| f.sent_counts[d])
            .collect::<std::collections::HashSet<_>>()
            .len()
    };
    for d in 0..ENDOSCOPE_DRIVE0 {
        assert_eq!(distinct(d), 1, "instrument drive {d} moved in camera mode");
    }
    let moving: usize = (ENDOSCOPE_DRIVE0..ENDOSCOPE_DRIVE0 + ENDOSCOPE_DRIVES)
        .map(distinct)
        .sum();
    assert!(moving > 100, "endoscope drive targets: {moving} distinct");

    // No jump anywhere, in particular at the entry and the exit: joint steps within the
    // velocity limits, the egress never refused a target as a jump.
    let lim = limits_per_cycle(&cfg);
    let steps = max_joint_steps(&tr.joints);
    for arm in 0..ARMS {
        for j in 0..6 {
            assert!(
                steps[arm][j] <= lim[j] * 1.0001,
                "arm {arm} joint {j}: step {} > {}",
                steps[arm][j],
                lim[j]
            );
        }
    }
    let dt = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
    let v = cfg.endoscope.velocity_limits();
    for w in tr.joints.windows(2) {
        let (a, b) = (&w[0].endoscope, &w[1].endoscope);
        if w[1].header.seq != w[0].header.seq + 1 || a.flags & b.flags & flags::VALID == 0 {
            continue;
        }
        for k in 0..ENDOSCOPE_DRIVES {
            assert!(
                (b.q[k] - a.q[k]).abs() <= v[k] * dt * 1.0001,
                "endoscope joint {k} stepped {}",
                b.q[k] - a.q[k]
            );
        }
    }
    assert!(!logs.contains("target jump refused"), "{logs}");
    // After the exit the right arm follows the hand again (re-anchored, engaged).
    let after = tr
        .targets
        .iter()
        .skip_while(|s| !in_camera(s))
        .skip_while(|s| in_camera(s))
        .collect::<Vec<_>>();
    assert!(after.len() > 1_000);
    assert!(
        after
            .iter()
            .skip(100)
            .all(|s| s.arms[1].flags & flags::ENGAGED != 0)
    );
    let first = after[0].arms[1].pose.position();
    let moved = after
        .iter()
        .map(|s| (s.arms[1].pose.position() - first).norm())
        .fold(0.0, f64::max);
    assert!(
        moved > 1e-3,
        "the instrument did not follow after the exit: {moved}"
    );

    // The CAN log carries the endoscope's moving targets on its buses (mh7, mh8).
    let text = std::fs::read_to_string(&log).unwrap();
    let endo_rpdos: std::collections::HashSet<&str> = text
        .lines()
        .filter(|l| l.contains(" mh7 20") || l.contains(" mh8 20"))
        .filter_map(|l| l.split_whitespace().nth(2))
        .collect();
    assert!(
        endo_rpdos.len() > 100,
        "{} distinct endoscope RPDOs",
        endo_rpdos.len()
    );

    t.assert_no_ipc_left();
}

/// Hand positions in the monitor frame D (x image right, y image down, m), both arms, at `s`
/// seconds of the pedal test's script, with its clutch and camera pedal.
struct Script {
    home: [nalgebra::Vector3<f64>; ARMS],
}

/// Minimum-jerk blend 0..1.
fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
}

/// The pedal test's script: (start s, phase).
const PAN_S: f64 = 3.0;
const ROLL_S: f64 = 5.0;
const STROKE_S: f64 = 4.5;
const STROKES: usize = 3;
const STROKE_RAD: f64 = std::f64::consts::FRAC_PI_6;
const PAN_M: f64 = 0.05;
const RELEASE_S: f64 = ROLL_S + STROKES as f64 * STROKE_S;
const RIGHT_S: f64 = RELEASE_S + 1.0;
const RIGHT_M: f64 = 0.02;
const END_S: f64 = RIGHT_S + 2.5;

impl Script {
    /// (hands in D, clutch, camera pedal) at `s`.
    fn at(&self, s: f64) -> ([nalgebra::Vector3<f64>; ARMS], bool, bool) {
        use nalgebra::Vector3;
        let left = Vector3::new(-1.0, 0.0, 0.0);
        let mid = (self.home[0] + self.home[1]) / 2.0;
        let half = (self.home[1] - self.home[0]) / 2.0;
        let pan = left * PAN_M * min_jerk((s - PAN_S) / 1.5);
        // The line between the hands turned by `b` on the monitor plane about its midpoint.
        let turned = |b: f64| {
            let r = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), b);
            [mid + pan - r * half, mid + pan + r * half]
        };
        if s < 1.5 {
            return (self.home, true, false);
        }
        if s < PAN_S {
            // Engaged from 1.5 s; the pedal pressed from 2.5 s, the hands still.
            return (self.home, false, s >= 2.5);
        }
        if s < ROLL_S {
            return (turned(0.0), false, true);
        }
        if s < RELEASE_S {
            // Strokes: turn the line by STROKE_RAD in 3 s, clutch, turn it back, release.
            let u = (s - ROLL_S) % STROKE_S;
            return if u < 3.0 {
                (turned(STROKE_RAD * min_jerk(u / 3.0)), false, true)
            } else if u < 3.4 {
                (turned(STROKE_RAD), true, true)
            } else if u < 4.2 {
                (
                    turned(STROKE_RAD * (1.0 - min_jerk((u - 3.4) / 0.8))),
                    true,
                    true,
                )
            } else {
                (turned(0.0), false, true)
            };
        }
        // The pedal released; then both hands move right on the monitor.
        let right = -left * RIGHT_M * min_jerk((s - RIGHT_S) / 1.5);
        let h = turned(0.0);
        ([h[0] + right, h[1] + right], false, false)
    }
}

/// Master joints putting the handle at `p` (master base frame M, m) with the handle frame
/// unturned (theta4 = -theta2, theta5 = theta6 = 0): Newton on theta1..theta3 from `q0`.
fn master_ik(
    kin: &microhand_master::kinematics::MasterKinematics,
    p: &nalgebra::Vector3<f64>,
    q0: [f64; 6],
) -> [f64; 6] {
    let mut q = q0;
    for _ in 0..30 {
        q[3] = -q[1];
        let e = p - kin.fk(&q).p;
        if e.norm() < 1e-12 {
            break;
        }
        let mut j = nalgebra::Matrix3::zeros();
        for k in 0..3 {
            let mut d = q;
            d[k] += 1e-7;
            d[3] = -d[1];
            j.set_column(k, &((kin.fk(&d).p - kin.fk(&q).p) / 1e-7));
        }
        let dq = j.lu().solve(&e).expect("master Jacobian singular");
        for k in 0..3 {
            q[k] += dq[k];
        }
    }
    q[3] = -q[1];
    assert!((kin.fk(&q).p - p).norm() < 1e-9, "master IK failed for {p}");
    q
}

/// Camera control by the surgeon's camera pedal (master datagram flag bit 1), and intuition
/// after the camera moved (eq. 25 with g_ES from the measured endoscope joints): the hands pan
/// the view and roll it by three strokes of 30 deg (clutching in between, as a surgeon
/// ratchets); releasing the pedal re-engages the instruments, and a hand motion to the right on
/// the monitor then moves each instrument tip to the right in the new endoscope image (its
/// direction in the camera frame E within 2 deg of the commanded one).
#[test]
fn camera_pedal_pans_and_rolls_the_view_and_the_instruments_follow_it_intuitively() {
    use microhand_master::datagram::{Datagram, encode};
    use microhand_master::kinematics::MasterKinematics;
    use microhand_slave_ik::SlaveKinematics;
    use microhand_teleop::camera::CameraFrames;
    use microhand_types::sample::SafetySample;
    use nalgebra::Vector3;
    let _g = pipeline_lock();
    let t = TestEnv::new("pedal");
    let cfg = Config::default_description().unwrap();
    let mkin = MasterKinematics::new(&cfg.master);
    let base: [Vector3<f64>; ARMS] =
        [0, 1].map(|i| Vector3::from(cfg.camera_control.master_base_in_monitor_m[i]));
    // The default R_DM is the identity (a hand in D = base + p in M).
    assert_eq!(cfg.teleop.monitor_from_master_rpy_rad, [[0.0; 3]; 2]);
    let script = Script {
        home: [0, 1].map(|i| base[i] + mkin.fk(&[0.0; 6]).p),
    };
    let port = 40_000 + ((std::process::id() + 7) % 20_000) as u16;
    let addr = format!("127.0.0.1:{port}");
    // The test's own sender thread runs at normal priority beside the real-time pipeline: a
    // stall of it beyond the 20 ms stale timeout would disengage an arm (a stale master), which
    // is not what this test is about.
    let p = up(
        &t,
        &[
            "--source",
            "udp",
            &addr,
            "--set",
            "master_acquisition.stale_timeout_us=250000",
        ],
    );
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    let node = ipc::node(&t.prefix, "test-observer").unwrap();
    let targets = Inlet::<TargetSample>::open(&node, &t.prefix, &ipc::TARGET, None).unwrap();
    let joints = Inlet::<JointSample>::open(&node, &t.prefix, &ipc::JOINTS, None).unwrap();
    let safety = Inlet::<SafetySample>::open(&node, &t.prefix, &ipc::SAFETY, None).unwrap();
    let mut tg: Vec<(f64, TargetSample)> = Vec::new();
    let mut js: Vec<(f64, JointSample)> = Vec::new();
    let mut q = [[0.0; 6]; ARMS];
    let start = Instant::now();
    // The script's clock starts when the watchdog first permits motion (the clutch is held
    // until then, as an operator waits for the ready light).
    let mut permitted_at: Option<f64> = None;
    let mut k = 0u64;
    loop {
        let now = start.elapsed().as_secs_f64();
        while let Ok(Some(x)) = safety.receive() {
            if x.motion_permitted == 1 && permitted_at.is_none() {
                permitted_at = Some(now);
            }
        }
        assert!(
            permitted_at.is_some() || now < 30.0,
            "motion never permitted"
        );
        let s = permitted_at.map_or(0.0, |p| now - p);
        if s >= END_S {
            break;
        }
        let (hands, clutch, camera_pedal) = script.at(s);
        for arm in 0..ARMS {
            q[arm] = master_ik(&mkin, &(hands[arm] - base[arm]), q[arm]);
            let d = Datagram {
                arm,
                seq: k + 1,
                device_time_ns: 0,
                q_rad: q[arm],
                grip_rad: 0.3,
                clutch,
                camera_pedal,
            };
            sock.send_to(&encode(&d), &addr).unwrap();
        }
        while let Ok(Some(x)) = targets.receive() {
            tg.push((s, x));
        }
        while let Ok(Some(x)) = joints.receive() {
            js.push((s, x));
        }
        k += 1;
        if let Some(d) = Duration::from_micros(1000 * k).checked_sub(start.elapsed()) {
            std::thread::sleep(d);
        }
    }
    drop((targets, joints, safety, node));
    let logs = stop(p);
    assert!(logs.contains("camera control: instruments held"), "{logs}");
    assert!(logs.contains("camera control ended"), "{logs}");

    // The pedal alone (no `cmd mode`) switched the mode, while held only.
    let in_camera = |x: &TargetSample| x.endoscope.flags & flags::CAMERA != 0;
    let camera_between = |a: f64, b: f64| {
        let w: Vec<bool> = tg
            .iter()
            .filter(|(s, _)| *s >= a && *s < b)
            .map(|(_, x)| in_camera(x))
            .collect();
        assert!(w.len() > 100, "{} targets in {a}..{b} s\n{logs}", w.len());
        w
    };
    assert!(
        camera_between(1.5, 2.4).iter().all(|c| !c),
        "camera before the pedal"
    );
    assert!(
        camera_between(2.7, RELEASE_S).iter().all(|c| *c),
        "camera mode left while the pedal was held\n{logs}"
    );
    assert!(
        camera_between(RELEASE_S + 0.2, END_S).iter().all(|c| !c),
        "camera mode after the pedal's release"
    );
    for arm in 0..ARMS {
        let engaged = |a: f64, b: f64| {
            tg.iter()
                .filter(|(s, _)| *s >= a && *s < b)
                .all(|(_, x)| x.arms[arm].flags & flags::ENGAGED != 0)
        };
        assert!(
            engaged(2.0, 2.4),
            "arm {arm} not engaged before the pedal\n{logs}"
        );
        assert!(
            engaged(RIGHT_S, END_S),
            "arm {arm} not engaged after the pedal\n{logs}"
        );
    }

    // The camera frame before and after: panned, and rolled by about 90 deg (three strokes).
    let frames = CameraFrames::new(&cfg);
    let endo_at = |at: f64| {
        js.iter()
            .rev()
            .find(|(s, j)| *s <= at && j.endoscope.flags & flags::VALID != 0)
            .map(|(_, j)| j.endoscope.q)
            .unwrap_or_else(|| panic!("no endoscope joints before {at} s"))
    };
    let (q_before, q_after) = (endo_at(2.4), endo_at(RIGHT_S));
    let (e0, e1) = (
        frames.g_we(&q_before).unwrap(),
        frames.g_we(&q_after).unwrap(),
    );
    // The image roll: the new image x axis in the old image plane.
    let x1 = e1.r.column(0).into_owned();
    let roll = (x1.dot(&e0.r.column(1)))
        .atan2(x1.dot(&e0.r.column(0)))
        .abs();
    assert!(
        roll > 80f64.to_radians() && roll < 110f64.to_radians(),
        "the image rolled {:.1} deg (endoscope {q_before:?} -> {q_after:?})",
        roll.to_degrees()
    );
    let z_turn = e0.r.column(2).angle(&e1.r.column(2));
    assert!(
        z_turn > 2f64.to_radians(),
        "the view axis turned only {:.2} deg",
        z_turn.to_degrees()
    );
    println!(
        "image roll {:.1} deg, view axis turned {:.1} deg, endoscope {q_before:?} -> {q_after:?}",
        roll.to_degrees(),
        z_turn.to_degrees()
    );

    // Intuition: each instrument tip's motion seen from the camera, where the hands moved right.
    let skin = SlaveKinematics::new(&cfg.slave, &cfg.limits);
    let arm_at = |arm: usize, at: f64| {
        js.iter()
            .rev()
            .find(|(s, j)| *s <= at && j.arms[arm].flags & flags::VALID != 0)
            .map(|(_, j)| j.arms[arm].q)
            .unwrap_or_else(|| panic!("no joints of arm {arm} before {at} s"))
    };
    for arm in 0..ARMS {
        let g_ws = frames.g_ws(arm).unwrap();
        let tip = |at: f64| g_ws.apply(&skin.fk(&arm_at(arm, at)).p);
        let d_w = tip(END_S) - tip(RIGHT_S);
        let d_e = e1.r.transpose() * d_w;
        assert!(
            d_e.norm() > 0.5 * cfg.teleop.motion_scale * RIGHT_M,
            "arm {arm}: the tip moved {} m\n{logs}",
            d_e.norm()
        );
        let in_3d = d_e.angle(&Vector3::x());
        let in_image = Vector3::new(d_e.x, d_e.y, 0.0).angle(&Vector3::x());
        println!(
            "arm {arm}: tip moved {:.2} mm, {:.3} deg off the hands' direction in E ({:.3} deg on the image plane)",
            d_e.norm() * 1e3,
            in_3d.to_degrees(),
            in_image.to_degrees()
        );
        assert!(
            in_3d < 2f64.to_radians() && in_image < 2f64.to_radians(),
            "arm {arm}: tip direction in E {d_e} is {:.2} deg off +x",
            in_3d.to_degrees()
        );
        // The mapping of the endoscope's first pose would have moved it far off.
        let stale = e0.r.transpose() * d_w;
        assert!(
            stale.angle(&Vector3::x()) > 45f64.to_radians(),
            "arm {arm}: the view hardly changed"
        );
    }
    t.assert_no_ipc_left();
}
