use super::*;
use microhand_types::sample::{Header, MasterArm};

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
        let (out, _) = t.step(&master(*seq, p, Matrix3::identity(), clutch), Some(s), *seq);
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
fn increments_are_scaled_and_rotated_into_the_slave_frame() {
    // Camera rolled 90 deg about z relative to the slave base.
    let c = no_filter()
        .with(|r| {
            r.teleop.endoscope_from_slave_rpy_rad[1] = [0.0, 0.0, core::f64::consts::FRAC_PI_2]
        })
        .unwrap();
    let kp = c.teleop.motion_scale;
    let mut t = Teleop::new(&c).unwrap();
    let s = safety(true, 0);
    t.observe_slave(1, &slave_home(), 0.2);
    let mut seq = 0;
    run(&mut t, &mut seq, 2, [0.2, -0.25, 0.0], true, &s);
    run(&mut t, &mut seq, 1, [0.2, -0.25, 0.0], false, &s);
    let out = run(&mut t, &mut seq, 1, [0.21, -0.25, 0.0], false, &s);
    let d = out.arms[1].pose.position() - slave_home().position();
    // R_ES^-1 maps a master +x motion (seen on the monitor) to slave -y.
    assert!(
        (d - Vector3::new(0.0, -kp * 0.01, 0.0)).norm() < 1e-12,
        "{d:?}"
    );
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
    let (out, _) = t.step(&m, Some(&s), 0);
    assert_eq!(out.arms[1].pose, at.arms[1].pose);
    assert_ne!(out.arms[1].flags & flags::HOLD, 0);
    assert_eq!(out.arms[1].flags & flags::ENGAGED, 0);
    // Valid again with the clutch released: still holding (needs press + release).
    m = master(seq + 1, [0.25, -0.25, 0.0], Matrix3::identity(), false);
    seq += 1;
    let (out, _) = t.step(&m, Some(&s), 0);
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
        t.step(&master(*seq, [0.2, -0.25, 0.0], r, clutch), Some(&s), *seq)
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
