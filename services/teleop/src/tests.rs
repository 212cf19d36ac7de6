use super::*;
use microhand_types::sample::{Header, MasterArm, mode, orientation, param};

/// The endoscope at its home (q = 0): with the default registration R_ES = I there.
const HOME: [f64; 4] = [0.0; 4];

fn cfg() -> Config {
    Config::default_description().unwrap()
}

fn safety(permitted: bool, generation: u32) -> SafetySample {
    SafetySample {
        motion_permitted: u8::from(permitted),
        generation,
        ..SafetySample::default()
    }
}

fn master(seq: u64, p: [f64; 3], r: Matrix3<f64>, clutch: bool) -> MasterSample {
    let arm = MasterArm {
        pose: Pose::from_parts(&r, &Vector3::from(p)),
        grip_rad: 0.3,
        flags: flags::VALID | if clutch { flags::CLUTCH } else { 0 },
        ..MasterArm::default()
    };
    MasterSample {
        header: Header::new(seq, seq * 1_000_000),
        arms: [arm, arm],
    }
}

fn slave_home() -> Pose {
    Pose::from_parts(&Matrix3::identity(), &Vector3::new(0.05, 0.0, 0.13))
}

/// Runs `n` cycles with a fixed master pose.
fn run(
    t: &mut Teleop,
    seq: &mut u64,
    n: usize,
    p: [f64; 3],
    clutch: bool,
    s: &SafetySample,
) -> TargetSample {
    let mut last = None;
    for _ in 0..n {
        *seq += 1;
        let (out, _) = t.step(
            &master(*seq, p, Matrix3::identity(), clutch),
            Some(s),
            Some(&HOME),
            *seq,
        );
        last = Some(out);
    }
    last.unwrap()
}

fn no_filter() -> Config {
    cfg()
        .with(|r| r.teleop.tremor_filter_cutoff_hz = 0.0)
        .unwrap()
}

#[test]
fn nothing_is_published_before_the_slave_pose_is_known() {
    let mut t = Teleop::new(&cfg()).unwrap();
    let (out, _) = t.step(
        &master(1, [0.0; 3], Matrix3::identity(), false),
        Some(&safety(true, 0)),
        Some(&HOME),
        1,
    );
    assert_eq!(out.arms[0].flags & flags::VALID, 0);
}

#[test]
fn engagement_needs_a_clutch_release_and_does_not_jump() {
    let mut t = Teleop::new(&no_filter()).unwrap();
    let s = safety(true, 0);
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    // Clutch released from the start: not an operator action, so no engagement.
    let out = run(&mut t, &mut seq, 5, [0.2, -0.25, 0.0], false, &s);
    assert_eq!(out.arms[1].flags & flags::ENGAGED, 0);
    assert_eq!(out.arms[1].pose, slave_home());
    // Press, then release: engaged, and the target is still the held pose.
    run(&mut t, &mut seq, 3, [0.2, -0.25, 0.0], true, &s);
    let out = run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    assert_ne!(out.arms[1].flags & flags::ENGAGED, 0);
    assert!((out.arms[1].pose.position() - slave_home().position()).norm() < 1e-12);
    assert!((out.arms[1].pose.rotation() - slave_home().rotation()).norm() < 1e-12);
}

#[test]
fn increments_are_scaled_and_rotated_by_the_measured_endoscope_pose() {
    // The endoscope panned, tilted, inserted and rolled: R_ES comes from its measured joints
    // and the registration every cycle (eq. 26), not from a constant.
    let c = no_filter();
    let q_e = [0.3, -0.2, 0.02, 1.2];
    let frames = camera::CameraFrames::new(&c);
    let kp = c.teleop.motion_scale;
    let mut t = Teleop::new(&c).unwrap();
    let s = safety(true, 0);
    t.observe_slave(1, &slave_home(), 0.2);
    let at = |t: &mut Teleop, seq: u64, p: [f64; 3], clutch: bool| {
        t.step(
            &master(seq, p, Matrix3::identity(), clutch),
            Some(&s),
            Some(&q_e),
            seq,
        )
        .0
    };
    at(&mut t, 1, [0.2, -0.25, 0.0], true);
    at(&mut t, 2, [0.2, -0.25, 0.0], false);
    let out = at(&mut t, 3, [0.21, -0.25, 0.0], false);
    assert_ne!(out.arms[1].flags & flags::ENGAGED, 0);
    let d = out.arms[1].pose.position() - slave_home().position();
    let dp = Vector3::new(0.01, 0.0, 0.0);
    assert!(
        (d - kp * frames.map(&q_e, 1).unwrap() * dp).norm() < 1e-12,
        "{d:?}"
    );
    // Seen from the camera, the tip moved as the hand did on the monitor (R_ES d = Kp R_DM dp).
    let r_dm = microhand_types::screw::rpy(c.teleop.monitor_from_master_rpy_rad[1]);
    let seen = frames.r_es(&q_e, 1).unwrap() * d;
    assert!((seen - kp * r_dm * dp).norm() < 1e-12, "{seen:?}");
    // Not the home mapping: the camera pose matters.
    assert!((d - kp * frames.map(&HOME, 1).unwrap() * dp).norm() > 1e-4);
}

#[test]
fn without_an_endoscope_measurement_the_engaged_arm_holds_and_re_anchors() {
    let c = no_filter();
    let (mut t, mut seq) = engaged(&c);
    let s = safety(true, 0);
    let before = one(&mut t, &mut seq, [0.2, -0.25, 0.0], &s).0;
    // Stale endoscope feedback: the target is held (no eq. 26 step with an unknown R_ES),
    // flagged with the typed error; the hand's motion meanwhile is not replayed.
    for k in 1..=5 {
        seq += 1;
        let p = [0.2 + 0.002 * f64::from(k), -0.25, 0.0];
        let (out, ev) = t.step(
            &master(seq, p, Matrix3::identity(), false),
            Some(&s),
            None,
            seq,
        );
        assert_eq!(out.arms[1].pose, before.arms[1].pose);
        assert_ne!(out.arms[1].flags & flags::HOLD, 0);
        assert_eq!(out.arms[1].error, TeleopError::EndoscopeUnmeasured.code());
        assert_eq!(ev.endoscope_error, 307);
        assert_eq!(t.state(1), Engage::Suspended);
    }
    // Measured again: resumes from the held target, the next increment only.
    let out = one(&mut t, &mut seq, [0.21, -0.25, 0.0], &s).0;
    assert_close(
        &out.arms[1].pose,
        &before.arms[1].pose,
        "re-anchored: no step",
    );
    let out = one(&mut t, &mut seq, [0.211, -0.25, 0.0], &s).0;
    let d = (out.arms[1].pose.position() - before.arms[1].pose.position()).norm();
    assert!((d - c.teleop.motion_scale * 0.001).abs() < 1e-12, "{d}");
}

/// The same pose up to rounding (a re-anchored orientation is recomposed).
fn assert_close(a: &Pose, b: &Pose, what: &str) {
    let d =
        a.r.iter()
            .zip(&b.r)
            .chain(a.p_m.iter().zip(&b.p_m))
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
    assert!(d < 1e-12, "{what}: {a:?} vs {b:?}");
}

/// A safety sample in camera mode.
fn camera_mode() -> SafetySample {
    SafetySample {
        mode: mode::CAMERA,
        ..safety(true, 0)
    }
}

#[test]
fn camera_mode_holds_the_instruments_moves_the_endoscope_and_re_anchors_at_exit() {
    let c = no_filter();
    let (mut t, mut seq) = engaged(&c);
    let s = safety(true, 0);
    let cam = camera_mode();
    let before = one(&mut t, &mut seq, [0.2, -0.25, 0.0], &s).0;
    assert_eq!(before.endoscope.q, HOME);
    assert_eq!(before.endoscope.flags & flags::CAMERA, 0);
    // Entering: the camera starts at its target (no jump) and the instruments are frozen.
    let mut q = HOME;
    let mut last = before;
    for k in 0..200 {
        seq += 1;
        // Both hands move left on the monitor (master -x... in D: -x for both): pan.
        let p = [0.2 - 1e-4 * f64::from(k), -0.25, 0.0];
        let (out, ev) = t.step(
            &master(seq, p, Matrix3::identity(), false),
            Some(&cam),
            Some(&q),
            seq,
        );
        if k == 0 {
            assert_eq!(ev.camera, Some(true));
            assert_eq!(out.endoscope.q, HOME, "entry: no jump");
        }
        assert_eq!(out.arms[1].pose, before.arms[1].pose, "instrument frozen");
        assert_ne!(out.arms[1].flags & flags::CAMERA, 0);
        assert_ne!(out.endoscope.flags & flags::CAMERA, 0);
        assert_eq!(out.endoscope.error, 0);
        let max = c.endoscope.velocity_limits();
        let dt = f64::from(c.pipeline.cycle_period_us) * 1e-6;
        for j in 0..4 {
            assert!((out.endoscope.q[j] - last.endoscope.q[j]).abs() <= max[j] * dt * (1.0 + 1e-9));
        }
        // The holder follows its target (as measured by the next cycle).
        q = out.endoscope.q;
        last = out;
    }
    assert!(
        (q[0] - HOME[0]).abs() + (q[1] - HOME[1]).abs() > 1e-3,
        "the camera panned: {q:?}"
    );
    // Leaving: the instruments re-anchor (the first output is the held target), then follow
    // with the new R_ES.
    seq += 1;
    let p = [0.18, -0.25, 0.0];
    let (out, ev) = t.step(
        &master(seq, p, Matrix3::identity(), false),
        Some(&s),
        Some(&q),
        seq,
    );
    assert_eq!(ev.camera, Some(false));
    assert_close(&out.arms[1].pose, &before.arms[1].pose, "no jump at exit");
    assert_eq!(out.endoscope.q, q, "the endoscope holds where it is");
    seq += 1;
    let p2 = [0.19, -0.25, 0.0];
    let (out, _) = t.step(
        &master(seq, p2, Matrix3::identity(), false),
        Some(&s),
        Some(&q),
        seq,
    );
    let d = out.arms[1].pose.position() - before.arms[1].pose.position();
    let frames = camera::CameraFrames::new(&c);
    let want = c.teleop.motion_scale * frames.map(&q, 1).unwrap() * Vector3::new(0.01, 0.0, 0.0);
    assert!((d - want).norm() < 1e-12, "{d:?} vs {want:?}");
}

#[test]
fn camera_mode_holds_the_endoscope_on_a_clutch_and_without_its_feedback() {
    let c = no_filter();
    let (mut t, mut seq) = engaged(&c);
    let cam = camera_mode();
    seq += 1;
    let (out, _) = t.step(
        &master(seq, [0.2, -0.25, 0.0], Matrix3::identity(), false),
        Some(&cam),
        Some(&HOME),
        seq,
    );
    assert_eq!(out.endoscope.q, HOME);
    // Clutch: the camera holds while the hands move.
    for k in 1..20 {
        seq += 1;
        let p = [0.2 + 1e-3 * f64::from(k), -0.25, 0.0];
        let (out, _) = t.step(
            &master(seq, p, Matrix3::identity(), true),
            Some(&cam),
            Some(&HOME),
            seq,
        );
        assert_eq!(out.endoscope.q, HOME);
        assert_ne!(out.endoscope.flags & flags::HOLD, 0);
    }
    // Feedback stale: held, with the typed error.
    seq += 1;
    let (out, _) = t.step(
        &master(seq, [0.3, -0.25, 0.0], Matrix3::identity(), false),
        Some(&cam),
        None,
        seq,
    );
    assert_eq!(out.endoscope.q, HOME);
    assert_eq!(out.endoscope.error, TeleopError::EndoscopeUnmeasured.code());
    // Back: new references, no jump for the motion made meanwhile.
    seq += 1;
    let (out, _) = t.step(
        &master(seq, [0.3, -0.25, 0.0], Matrix3::identity(), false),
        Some(&cam),
        Some(&HOME),
        seq,
    );
    assert_eq!(out.endoscope.q, HOME);
    // A hold withdraws the mode (the watchdog's permit wins).
    seq += 1;
    let (out, _) = t.step(
        &master(seq, [0.31, -0.25, 0.0], Matrix3::identity(), false),
        Some(&SafetySample {
            mode: mode::CAMERA,
            ..held(0)
        }),
        Some(&HOME),
        seq,
    );
    assert_eq!(out.endoscope.q, HOME);
    assert_eq!(out.endoscope.flags & flags::CAMERA, 0);
}

#[test]
fn clutch_holds_and_re_engagement_does_not_jump() {
    let mut t = Teleop::new(&no_filter()).unwrap();
    let s = safety(true, 0);
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    run(&mut t, &mut seq, 2, [0.2, -0.25, 0.0], true, &s);
    run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    let moved = run(&mut t, &mut seq, 1, [0.22, -0.25, 0.0], false, &s);
    // Clutch: the master moves far, the slave holds.
    let held = run(&mut t, &mut seq, 10, [0.30, -0.20, 0.05], true, &s);
    assert_eq!(held.arms[1].pose, moved.arms[1].pose);
    assert_eq!(held.arms[1].flags & flags::ENGAGED, 0);
    // Release at the new master place: no jump.
    let re = run(&mut t, &mut seq, 1, [0.30, -0.20, 0.05], false, &s);
    assert!((re.arms[1].pose.position() - moved.arms[1].pose.position()).norm() < 1e-12);
    assert_ne!(re.arms[1].flags & flags::ENGAGED, 0);
}

#[test]
fn scale_change_affects_only_later_increments() {
    let mut t = Teleop::new(&no_filter()).unwrap();
    let mut s = safety(true, 0);
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    run(&mut t, &mut seq, 2, [0.2, -0.25, 0.0], true, &s);
    run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    let before = run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    s.motion_scale = 0.25;
    let same = run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    assert_eq!(
        same.arms[1].pose, before.arms[1].pose,
        "a scale change alone moves nothing"
    );
    assert_eq!(t.motion_scale(), 0.25);
    let after = run(&mut t, &mut seq, 1, [0.204, -0.25, 0.0], false, &s);
    let d = after.arms[1].pose.position() - before.arms[1].pose.position();
    assert!((d.x - 0.25 * 0.004).abs() < 1e-12);
    // Out of range: refused, scale kept.
    s.motion_scale = 5.0;
    let (_, ev) = t.step(
        &master(seq + 1, [0.204, -0.25, 0.0], Matrix3::identity(), false),
        Some(&s),
        Some(&HOME),
        0,
    );
    assert_eq!(
        ev.scale_change,
        Some((5.0, Err(TeleopErrorKind::OutOfRange)))
    );
    assert_eq!(t.motion_scale(), 0.25);
}

#[test]
fn invalid_master_data_or_lost_permit_holds_until_the_operator_engages_again() {
    let mut t = Teleop::new(&no_filter()).unwrap();
    let s = safety(true, 0);
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    run(&mut t, &mut seq, 2, [0.2, -0.25, 0.0], true, &s);
    run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    let at = run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    // NaN in the master pose: hold.
    let mut m = master(seq + 1, [f64::NAN, 0.0, 0.0], Matrix3::identity(), false);
    seq += 1;
    let (out, _) = t.step(&m, Some(&s), Some(&HOME), 0);
    assert_eq!(out.arms[1].pose, at.arms[1].pose);
    assert_ne!(out.arms[1].flags & flags::HOLD, 0);
    assert_eq!(out.arms[1].flags & flags::ENGAGED, 0);
    // Valid again with the clutch released: still holding (needs press + release).
    m = master(seq + 1, [0.25, -0.25, 0.0], Matrix3::identity(), false);
    seq += 1;
    let (out, _) = t.step(&m, Some(&s), Some(&HOME), 0);
    assert_eq!(out.arms[1].pose, at.arms[1].pose);
    assert_eq!(out.arms[1].flags & flags::ENGAGED, 0);
    // Permit lost: holding; permit back: still holding.
    run(&mut t, &mut seq, 2, [0.25, -0.25, 0.0], true, &s);
    run(&mut t, &mut seq, 1, [0.25, -0.25, 0.0], false, &s);
    let off = run(
        &mut t,
        &mut seq,
        3,
        [0.26, -0.25, 0.0],
        false,
        &safety(false, 0),
    );
    assert_eq!(off.arms[1].flags & flags::ENGAGED, 0);
    let back = run(&mut t, &mut seq, 3, [0.27, -0.25, 0.0], false, &s);
    assert_eq!(back.arms[1].flags & flags::ENGAGED, 0);
    // A reset (new generation) also disengages.
    run(&mut t, &mut seq, 2, [0.27, -0.25, 0.0], true, &s);
    run(&mut t, &mut seq, 1, [0.27, -0.25, 0.0], false, &s);
    let g = run(
        &mut t,
        &mut seq,
        1,
        [0.27, -0.25, 0.0],
        false,
        &safety(true, 1),
    );
    assert_eq!(g.arms[1].flags & flags::ENGAGED, 0);
}

#[test]
fn absolute_mode_waits_for_alignment_then_blends_without_a_jump() {
    let c = no_filter()
        .with(|r| r.teleop.orientation_mode = OrientationMode::Absolute)
        .unwrap();
    let mut t = Teleop::new(&c).unwrap();
    let s = safety(true, 0);
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    let far = rpy([0.0, 0.0, 0.5]);
    let near = rpy([0.0, 0.0, 0.04]);
    let step = |t: &mut Teleop, seq: &mut u64, r: Matrix3<f64>, clutch: bool| {
        *seq += 1;
        t.step(
            &master(*seq, [0.2, -0.25, 0.0], r, clutch),
            Some(&s),
            Some(&HOME),
            *seq,
        )
        .0
    };
    step(&mut t, &mut seq, far, true);
    let out = step(&mut t, &mut seq, far, false);
    assert_ne!(out.arms[1].flags & flags::ALIGNING, 0);
    assert_eq!(out.arms[1].flags & flags::ENGAGED, 0);
    let out = step(&mut t, &mut seq, near, false);
    assert_ne!(out.arms[1].flags & flags::ENGAGED, 0);
    // First engaged target equals the slave's orientation; then it converges to the master's.
    assert!(
        rotation_angle(&(out.arms[1].pose.rotation().transpose() * slave_home().rotation())) < 1e-3
    );
    let mut prev = out.arms[1].pose.rotation();
    for _ in 0..600 {
        let o = step(&mut t, &mut seq, near, false);
        let r = o.arms[1].pose.rotation();
        assert!(
            rotation_angle(&(prev.transpose() * r)) < 0.001,
            "blend step too large"
        );
        prev = r;
    }
    assert!(rotation_angle(&(prev.transpose() * near)) < 1e-9);
}

#[test]
fn tremor_filter_attenuates_tremor_and_passes_slow_motion() {
    let mut lp = LowPass::new(8.0, 1000.0);
    lp.reset(0.0);
    let mut peak_fast: f64 = 0.0;
    let mut peak_slow: f64 = 0.0;
    let mut lp2 = LowPass::new(8.0, 1000.0);
    lp2.reset(0.0);
    for i in 0..4000 {
        let t = i as f64 * 1e-3;
        let y = lp.step((2.0 * core::f64::consts::PI * 12.0 * t).sin());
        let y2 = lp2.step((2.0 * core::f64::consts::PI * 0.5 * t).sin());
        if i > 2000 {
            peak_fast = peak_fast.max(y.abs());
            peak_slow = peak_slow.max(y2.abs());
        }
    }
    assert!(peak_fast < 0.5, "12 Hz tremor passes with {peak_fast}");
    assert!(peak_slow > 0.99, "0.5 Hz motion attenuated to {peak_slow}");
}

#[test]
fn grip_follows_the_open_and_close_algorithm() {
    let c = no_filter().with(|r| r.teleop.grip_amplitude = 2.0).unwrap();
    let mut t = Teleop::new(&c).unwrap();
    let s = safety(true, 0);
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    run(&mut t, &mut seq, 2, [0.2, -0.25, 0.0], true, &s);
    let out = run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    assert!(
        (out.arms[1].grip_rad - 0.6).abs() < 1e-12,
        "amplitude factor 2 on 0.3 rad"
    );
}

/// Steps once with the master at `p` (identity orientation, clutch released).
fn one(t: &mut Teleop, seq: &mut u64, p: [f64; 3], s: &SafetySample) -> (TargetSample, Events) {
    *seq += 1;
    t.step(
        &master(*seq, p, Matrix3::identity(), false),
        Some(s),
        Some(&HOME),
        *seq,
    )
}

/// An engaged right arm (press, then release).
fn engaged(c: &Config) -> (Teleop, u64) {
    let mut t = Teleop::new(c).unwrap();
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    let s = safety(true, 0);
    run(&mut t, &mut seq, 2, [0.2, -0.25, 0.0], true, &s);
    let out = run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    assert_ne!(out.arms[1].flags & flags::ENGAGED, 0);
    (t, seq)
}

#[test]
fn a_grip_amplitude_change_ramps_without_a_jump_and_a_bad_one_is_refused() {
    let c = no_filter();
    let (mut t, mut seq) = engaged(&c);
    let mut s = safety(true, 0);
    // Master grip 0.3 rad (see `master`), amplitude 1.0 -> 2.0: the jaw goes 0.3 -> 0.6 rad.
    s.params = param::GRIP_AMPLITUDE;
    s.grip_amplitude = 2.0;
    let (first, ev) = one(&mut t, &mut seq, [0.2, -0.25, 0.0], &s);
    assert_eq!(ev.grip_change, Some((2.0, Ok(()))));
    let dt = 1e-3;
    let max_step = GRIP_AMPLITUDE_RATE_PER_S * dt * 0.3 + 1e-12;
    let mut prev = first.arms[1].grip_rad;
    assert!((prev - 0.3).abs() <= max_step, "first step {prev}");
    for _ in 0..1500 {
        let (o, ev) = one(&mut t, &mut seq, [0.2, -0.25, 0.0], &s);
        assert_eq!(ev.grip_change, None, "a request is acted on once");
        let g = o.arms[1].grip_rad;
        assert!((g - prev).abs() <= max_step, "jaw step {} rad", g - prev);
        prev = g;
    }
    assert!((prev - 0.6).abs() < 1e-9, "reached {prev}");
    assert_eq!(t.grip_amplitude(), 2.0);
    // Out of range (and NaN): refused, the factor stays.
    for bad in [c.teleop.grip_amplitude_range[1] + 0.5, f64::NAN] {
        s.grip_amplitude = bad;
        let (_, ev) = one(&mut t, &mut seq, [0.2, -0.25, 0.0], &s);
        assert!(matches!(
            ev.grip_change,
            Some((_, Err(TeleopErrorKind::OutOfRange)))
        ));
        assert_eq!(t.grip_amplitude(), 2.0);
        assert!(t.set_grip_amplitude(bad).is_err());
    }
}

#[test]
fn a_tremor_cutoff_change_while_moving_makes_no_jump() {
    let c = cfg(); // filter on, 8 Hz
    let (mut t, mut seq) = engaged(&c);
    let mut s = safety(true, 0);
    // The master moves at a constant 0.1 m/s along x.
    let mut x = 0.2;
    let mut last = None;
    let mut steady: f64 = 0.0;
    let mut step_at = |t: &mut Teleop, seq: &mut u64, s: &SafetySample, x: &mut f64| {
        *x += 1e-4;
        let (o, ev) = one(t, seq, [*x, -0.25, 0.0], s);
        let p = o.arms[1].pose.position();
        let d = last.map_or(0.0, |l: Vector3<f64>| (p - l).norm());
        last = Some(p);
        (d, ev)
    };
    for _ in 0..500 {
        steady = step_at(&mut t, &mut seq, &s, &mut x).0;
    }
    let kp = c.teleop.motion_scale;
    assert!((steady - kp * 1e-4).abs() < 1e-6, "steady step {steady}");
    // 8 Hz -> 3 Hz -> off -> 12 Hz, each while moving: no step above the steady one (plus the
    // few % overshoot of a filter restarted at rest catching up with the ramp). Without the
    // re-anchoring, switching off would step in the old filter's lag (~1.4 mm here).
    for (hz, want) in [(3.0, 3.0), (0.0, 0.0), (12.0, 12.0)] {
        s.params = param::TREMOR_CUTOFF;
        s.tremor_cutoff_hz = hz;
        let (d, ev) = step_at(&mut t, &mut seq, &s, &mut x);
        assert_eq!(ev.tremor_change, Some((hz, Ok(()))));
        assert_eq!(t.tremor_cutoff_hz(), want);
        assert!(d <= steady * 1.1, "{hz} Hz: step {d} > steady {steady}");
        for _ in 0..300 {
            let (d, _) = step_at(&mut t, &mut seq, &s, &mut x);
            assert!(d <= steady * 1.1, "{hz} Hz: step {d} after the change");
        }
    }
    // Below the range, above it, NaN: refused, the cutoff stays.
    for bad in [0.5, 500.0, f64::NAN] {
        s.tremor_cutoff_hz = bad;
        let (_, ev) = step_at(&mut t, &mut seq, &s, &mut x);
        assert!(matches!(
            ev.tremor_change,
            Some((_, Err(TeleopErrorKind::OutOfRange)))
        ));
        assert_eq!(t.tremor_cutoff_hz(), 12.0);
    }
}

#[test]
fn an_orientation_mode_change_waits_until_no_arm_is_engaged() {
    let c = no_filter();
    let (mut t, mut seq) = engaged(&c);
    assert_eq!(t.orientation_mode(), OrientationMode::Relative);
    assert_eq!(
        t.set_orientation_mode(OrientationMode::Absolute),
        Err(TeleopError::OrientationWhileEngaged)
    );
    let mut s = safety(true, 0);
    s.params = param::ORIENTATION;
    s.orientation_mode = orientation::ABSOLUTE;
    let (o, ev) = one(&mut t, &mut seq, [0.2, -0.25, 0.0], &s);
    assert_eq!(
        ev.orientation_change,
        Some((OrientationMode::Absolute, Err(TeleopErrorKind::Engaged)))
    );
    assert_ne!(o.arms[1].flags & flags::ENGAGED, 0, "the arm stays engaged");
    assert_eq!(t.orientation_mode(), OrientationMode::Relative);
    // Clutch pressed: disengaged, the change applies; the next engagement is absolute.
    seq += 1;
    let (_, ev) = t.step(
        &master(seq, [0.2, -0.25, 0.0], Matrix3::identity(), true),
        Some(&s),
        Some(&HOME),
        seq,
    );
    assert_eq!(ev.orientation_change, None, "applied from the next step");
    seq += 1;
    let (_, ev) = t.step(
        &master(seq, [0.2, -0.25, 0.0], Matrix3::identity(), true),
        Some(&s),
        Some(&HOME),
        seq,
    );
    assert_eq!(
        ev.orientation_change,
        Some((OrientationMode::Absolute, Ok(())))
    );
    assert_eq!(t.orientation_mode(), OrientationMode::Absolute);
    // While holding, a change applies at once.
    s.orientation_mode = orientation::RELATIVE;
    seq += 1;
    let (_, ev) = t.step(
        &master(seq, [0.2, -0.25, 0.0], Matrix3::identity(), true),
        Some(&s),
        Some(&HOME),
        seq,
    );
    assert_eq!(
        ev.orientation_change,
        Some((OrientationMode::Relative, Ok(())))
    );
    assert_eq!(t.orientation_mode(), OrientationMode::Relative);
}

#[test]
fn parameters_cleared_by_a_restarted_watchdog_keep_the_values_in_force() {
    let c = no_filter();
    let (mut t, mut seq) = engaged(&c);
    let mut s = safety(true, 0);
    s.params = param::GRIP_AMPLITUDE | param::TREMOR_CUTOFF;
    s.grip_amplitude = 1.5;
    s.tremor_cutoff_hz = 5.0;
    one(&mut t, &mut seq, [0.2, -0.25, 0.0], &s);
    let restarted = safety(true, 0);
    let (_, ev) = one(&mut t, &mut seq, [0.2, -0.25, 0.0], &restarted);
    assert_eq!((ev.grip_change, ev.tremor_change), (None, None));
    assert_eq!(t.tremor_cutoff_hz(), 5.0);
    for _ in 0..1000 {
        one(&mut t, &mut seq, [0.2, -0.25, 0.0], &restarted);
    }
    assert_eq!(t.grip_amplitude(), 1.5);
}

fn held(generation: u32) -> SafetySample {
    SafetySample {
        motion_permitted: 0,
        hold: 1,
        hold_reason: microhand_types::sample::reason::STAGE_LATE,
        generation,
        ..SafetySample::default()
    }
}

#[test]
fn a_hold_suspends_and_relative_resume_re_anchors_without_replaying_the_master() {
    let c = no_filter();
    let (mut t, mut seq) = engaged(&c);
    let ok = safety(true, 0);
    // Moving: the slave follows.
    let mut p = [0.2, -0.25, 0.0];
    for _ in 0..10 {
        p[0] += 1e-4;
        one(&mut t, &mut seq, p, &ok);
    }
    let (before, _) = one(&mut t, &mut seq, p, &ok);
    let held_pose = before.arms[1].pose;
    // A hold: suspended (still engaged for the operator), the target does not move while the
    // master moves 5 mm; feedback is not taken over (the drives are halted at the target).
    let (out, ev) = one(&mut t, &mut seq, p, &held(0));
    assert!(ev.suspended[1] && !ev.disengaged[1]);
    assert_eq!(t.state(1), Engage::Suspended);
    for _ in 0..50 {
        p[1] += 1e-4;
        let (o, _) = one(&mut t, &mut seq, p, &held(0));
        assert_eq!(o.arms[1].pose, held_pose);
        assert_ne!(o.arms[1].flags & flags::ENGAGED, 0);
        assert_ne!(o.arms[1].flags & flags::NOT_PERMITTED, 0);
    }
    t.observe_slave(1, &slave_home(), 0.2);
    assert_eq!(out.arms[1].pose, held_pose);
    // Resume: no operator action needed; the first target is the held one (zero increment),
    // the 5 mm made during the hold are not replayed; later increments are followed.
    let (o, ev) = one(&mut t, &mut seq, p, &ok);
    assert!(ev.resumed[1] && !ev.engaged[1]);
    assert_eq!(t.state(1), Engage::Engaged);
    assert!((o.arms[1].pose.position() - held_pose.position()).norm() < 1e-12);
    assert!(
        rotation_angle(&(o.arms[1].pose.rotation().transpose() * held_pose.rotation())) < 1e-12
    );
    p[0] += 1e-4;
    let (o, _) = one(&mut t, &mut seq, p, &ok);
    let d = o.arms[1].pose.position() - held_pose.position();
    assert!(
        (d.norm() - c.teleop.motion_scale * 1e-4).abs() < 1e-12,
        "{d:?}"
    );
}

#[test]
fn a_latch_or_a_reset_during_a_hold_needs_a_new_engagement() {
    let c = no_filter();
    let (mut t, mut seq) = engaged(&c);
    let p = [0.2, -0.25, 0.0];
    one(&mut t, &mut seq, p, &held(0));
    assert_eq!(t.state(1), Engage::Suspended);
    // The hold escalated to a latch: disengaged.
    let latched = SafetySample {
        estop_latched: 1,
        ..held(0)
    };
    let (_, ev) = one(&mut t, &mut seq, p, &latched);
    assert!(ev.disengaged[1]);
    assert!(matches!(t.state(1), Engage::Holding { armed: false }));
    // Permitted again after the reset: nothing engages by itself.
    let (o, _) = one(&mut t, &mut seq, p, &safety(true, 1));
    assert_eq!(o.arms[1].flags & flags::ENGAGED, 0);
    // Clutch pressed during a hold: disengaged, armed (a release engages as usual).
    let (mut t, mut seq) = engaged(&c);
    seq += 1;
    t.step(
        &master(seq, p, Matrix3::identity(), true),
        Some(&held(0)),
        Some(&HOME),
        seq,
    );
    assert_eq!(t.state(1), Engage::Holding { armed: true });
}

#[test]
fn absolute_mode_resumes_through_the_alignment_gate() {
    let c = no_filter()
        .with(|r| r.teleop.orientation_mode = OrientationMode::Absolute)
        .unwrap();
    let mut t = Teleop::new(&c).unwrap();
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    let ok = safety(true, 0);
    let aligned = Matrix3::identity();
    let far = rpy([0.0, 0.0, 0.5]);
    let mut step = |t: &mut Teleop, r: Matrix3<f64>, clutch: bool, s: &SafetySample| {
        seq += 1;
        t.step(
            &master(seq, [0.2, -0.25, 0.0], r, clutch),
            Some(s),
            Some(&HOME),
            seq,
        )
    };
    step(&mut t, aligned, true, &ok);
    step(&mut t, aligned, false, &ok);
    assert_eq!(t.state(1), Engage::Engaged);
    let (o, _) = step(&mut t, aligned, false, &ok);
    let held_pose = o.arms[1].pose;
    step(&mut t, aligned, false, &held(0));
    assert_eq!(t.state(1), Engage::Suspended);
    // The master rotated away during the hold: resume waits for the alignment gate.
    let (o, ev) = step(&mut t, far, false, &ok);
    assert!(ev.resumed[1]);
    assert_eq!(t.state(1), Engage::Aligning);
    assert_ne!(o.arms[1].flags & flags::ALIGNING, 0);
    assert_eq!(o.arms[1].pose, held_pose);
    // Aligned again: engaged at the held target (no jump).
    let (o, _) = step(&mut t, aligned, false, &ok);
    assert_eq!(t.state(1), Engage::Engaged);
    assert!((o.arms[1].pose.position() - held_pose.position()).norm() < 1e-12);
    assert!(rotation_angle(&(o.arms[1].pose.rotation().transpose() * held_pose.rotation())) < 1e-9);
}
