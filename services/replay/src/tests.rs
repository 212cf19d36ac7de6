// Tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use super::*;
use crate::sim::{Plan, Run};
use microhand_recorder::messages::Sample;
use microhand_testkit::TestEnv;
use microhand_types::sample::flags;

fn cfg() -> Config {
    Config::load(None).unwrap()
}

fn write_and_replay(t: &TestEnv, name: &str, run: &Run) -> Report {
    let path = t.path(name);
    sim::write(&path, &cfg(), run).unwrap();
    replay(&load(&path).unwrap()).unwrap()
}

fn stage<'a>(r: &'a Report, name: &str) -> &'a StageReport {
    r.stages.iter().find(|s| s.stage == name).unwrap()
}

#[test]
fn a_synthetic_recording_of_the_real_stages_replays_identical() {
    let t = TestEnv::new("replayident");
    let run = sim::run(&cfg(), &Plan::short(2500)).unwrap();
    // The run exercises the stages: both arms engage, the hold suspends them, the IK solves.
    let targets: Vec<&TargetSample> = run
        .samples
        .iter()
        .filter_map(|(_, _, s)| match s {
            Sample::Target(x) => Some(x),
            _ => None,
        })
        .collect();
    for arm in 0..2 {
        assert!(
            targets
                .iter()
                .any(|x| x.arms[arm].flags & flags::ENGAGED != 0),
            "arm {arm} never engaged"
        );
        assert!(
            targets
                .iter()
                .any(|x| x.arms[arm].flags & flags::NOT_PERMITTED != 0),
            "arm {arm} never suspended by the hold"
        );
    }
    let solved = run.samples.iter().any(|(_, _, s)| {
        matches!(s, Sample::Joints(j) if j.arms[1].flags & flags::HOLD == 0 && j.arms[1].flags & flags::VALID != 0 && j.arms[1].flags & flags::ENGAGED != 0)
    });
    assert!(solved, "the IK never followed an engaged target");
    assert!(
        targets.iter().any(|x| x.motion_scale == 0.4),
        "the scale command reached teleop"
    );

    let r = write_and_replay(&t, "sim.mcap", &run);
    println!("{r}");
    assert!(r.identical(), "{r}");
    assert_eq!(r.exit_code(), 0);
    for s in &r.stages {
        assert_eq!(s.identical, 2500, "{r}");
        assert!(s.start_checked, "{r}");
    }
    assert_eq!(r.commands, 1);
    let text = r.to_string();
    assert!(text.ends_with("identical"), "{text}");
}

/// Replaces the sample of source `src` with seq `seq` through `f`.
fn modify(run: &Run, src: usize, seq: u64, f: impl Fn(&mut Sample)) -> Run {
    let mut out = run.clone();
    let mut hit = false;
    for (s, _, x) in out.samples.iter_mut() {
        if *s == src && x.seq() == seq {
            f(x);
            hit = true;
        }
    }
    assert!(hit, "no sample {seq} on source {src}");
    out
}

#[test]
fn a_corrupted_output_is_reported_at_its_seq_and_field() {
    let t = TestEnv::new("replaycorrupt");
    let run = sim::run(&cfg(), &Plan::short(1400)).unwrap();
    let seq = match run.samples.iter().find_map(|(s, _, x)| match x {
        Sample::Joints(j) if *s == 2 && j.arms[1].flags & flags::ENGAGED != 0 => Some(j.header.seq),
        _ => None,
    }) {
        Some(s) => s + 100,
        None => panic!("no engaged joint command"),
    };
    // One bit of one recorded joint value (written with the writer, as a recorder would).
    let bad = modify(&run, 2, seq, |x| {
        if let Sample::Joints(j) = x {
            j.arms[1].q[2] = f64::from_bits(j.arms[1].q[2].to_bits() ^ 1);
        }
    });
    let r = write_and_replay(&t, "bad.mcap", &bad);
    assert_eq!(r.exit_code(), 1, "{r}");
    assert!(
        matches!(stage(&r, "teleop").outcome, Outcome::Identical),
        "{r}"
    );
    let d = r.difference().unwrap();
    assert_eq!(
        (d.topic.as_str(), d.arm, d.seq, d.field.as_str()),
        ("/joints/right", 1, seq, "arm.q.2"),
        "{r}"
    );
    let (a, b) = (d.recorded.as_f64().unwrap(), d.recomputed.as_f64().unwrap());
    assert_eq!(a.to_bits() ^ b.to_bits(), 1, "{r}");
    assert_eq!((d.inputs.topic, d.inputs.seq), ("/target", seq));
    assert!(d.inputs.side.safety_seq > 0 && d.inputs.safety.is_some());
    assert_eq!(
        stage(&r, "slave-ik").identical,
        seq - 1,
        "verified up to it: {r}"
    );
    let text = r.to_string();
    assert!(
        text.contains(&format!("/joints/right seq {seq} field arm.q.2")),
        "{text}"
    );

    // A corrupted side-input record is the same step's difference, not a crash: a teleop
    // output whose motion scale was changed.
    let bad = modify(&run, 1, seq, |x| {
        if let Sample::Target(t) = x {
            t.motion_scale += 0.5;
        }
    });
    let r = write_and_replay(&t, "bad2.mcap", &bad);
    let d = r.difference().unwrap();
    assert_eq!(
        (d.topic.as_str(), d.seq, d.field.as_str()),
        ("/target/left", seq, "motion_scale"),
        "{r}"
    );
}

#[test]
fn a_missing_input_is_unverifiable_never_a_difference() {
    let t = TestEnv::new("replaymissing");
    let run = sim::run(&cfg(), &Plan::short(1400)).unwrap();
    let seq = 1200;
    let target = run
        .samples
        .iter()
        .find_map(|(s, _, x)| match x {
            Sample::Target(t) if *s == 1 && t.header.seq == seq => Some(*t),
            _ => None,
        })
        .unwrap();
    // The safety state teleop read at `seq` was dropped by the recorder.
    let mut dropped = run.clone();
    dropped
        .samples
        .retain(|(_, _, x)| !matches!(x, Sample::Safety(s) if s.t_ns == target.side.safety_t_ns));
    let r = write_and_replay(&t, "nosafety.mcap", &dropped);
    assert_eq!(r.exit_code(), 3, "{r}");
    assert!(r.difference().is_none(), "{r}");
    match &stage(&r, "teleop").outcome {
        Outcome::Unverifiable(u) => {
            assert_eq!(u.from_seq, seq, "{r}");
            assert!(u.reason.starts_with("input missing"), "{r}");
            assert!(u.reason.contains("safety"), "{r}");
        }
        o => panic!("{o:?}\n{r}"),
    }
    assert_eq!(stage(&r, "teleop").identical, seq - 1);
    assert!(
        matches!(stage(&r, "tendon").outcome, Outcome::Identical),
        "{r}"
    );
    assert!(
        r.to_string()
            .contains(&format!("cannot verify from seq {seq}: input missing")),
        "{r}"
    );

    // A master sample missing: teleop cannot be verified from it on.
    let mut dropped = run.clone();
    dropped
        .samples
        .retain(|(s, _, x)| !(*s == 0 && x.seq() == seq));
    let r = write_and_replay(&t, "nomaster.mcap", &dropped);
    match &stage(&r, "teleop").outcome {
        Outcome::Unverifiable(u) => assert_eq!(u.from_seq, seq, "{r}"),
        o => panic!("{o:?}\n{r}"),
    }
    assert!(r.difference().is_none(), "{r}");

    // A teleop output missing: its state after it is unknown, and slave IK lacks its input.
    let mut dropped = run.clone();
    dropped
        .samples
        .retain(|(s, _, x)| !(*s == 1 && x.seq() == seq));
    let r = write_and_replay(&t, "notarget.mcap", &dropped);
    for name in ["teleop", "slave-ik"] {
        match &stage(&r, name).outcome {
            Outcome::Unverifiable(u) => assert_eq!(u.from_seq, seq, "{name}: {r}"),
            o => panic!("{name}: {o:?}\n{r}"),
        }
    }
    assert!(
        matches!(stage(&r, "tendon").outcome, Outcome::Identical),
        "{r}"
    );
}

#[test]
fn a_recording_that_starts_after_the_stages_is_unverifiable() {
    let t = TestEnv::new("replaylate");
    let run = sim::run(&cfg(), &Plan::short(1000)).unwrap();
    let mut late = run.clone();
    let from = sim::T0_NS + 300 * sim::PERIOD_NS;
    late.samples.retain(|(_, rx, _)| *rx >= from);
    let r = write_and_replay(&t, "late.mcap", &late);
    assert_eq!(r.exit_code(), 3, "{r}");
    for s in &r.stages {
        match &s.outcome {
            Outcome::Unverifiable(u) => {
                assert!(u.reason.contains("lacks"), "{r}");
                assert_eq!(s.identical, 0, "{r}");
            }
            o => panic!("{}: {o:?}\n{r}", s.stage),
        }
    }
}

#[test]
fn nothing_to_compare_is_not_identical() {
    let t = TestEnv::new("replayempty");
    let r = write_and_replay(&t, "empty.mcap", &Run::default());
    assert!(!r.identical());
    assert_eq!(r.exit_code(), 3);
    assert!(r.stages.iter().all(|s| s.outcome == Outcome::Nothing));
}

#[test]
fn a_recording_without_configuration_is_refused() {
    let t = TestEnv::new("replaynocfg");
    let path = t.path("nocfg.mcap");
    let (p, h) = microhand_recorder::writer::start(
        &path,
        sim::sources(),
        &microhand_recorder::writer::WriterOptions::default(),
        &[],
    )
    .unwrap();
    h.finish(p).unwrap();
    match load(&path) {
        Err(ReplayError::NoConfig { key }) => assert_eq!(key, "config_toml"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn the_recorded_configuration_is_the_effective_one() {
    let t = TestEnv::new("replaycfg");
    let mut raw = RawConfig::built_in().unwrap();
    raw.teleop.motion_scale = 0.25;
    raw.pipeline.service_prefix = "replaycfg".into();
    let cfg = raw.validate().unwrap();
    let path = t.path("cfg.mcap");
    sim::write(&path, &cfg, &Run::default()).unwrap();
    assert_eq!(load(&path).unwrap().config, cfg);
}

#[test]
fn extra_prepares_on_older_side_inputs_do_not_change_a_step() {
    // The runtime may call `prepare` several times between two steps (each time a side input
    // changed); the step must depend only on the side inputs at the step, which the output
    // records. Run teleop once with prepares on every intermediate feedback and once with
    // only the step's: the outputs are the same bits.
    let cfg = cfg();
    let run = sim::run(&cfg, &Plan::short(1400)).unwrap();
    let mut plain = TeleopService::new(&cfg).unwrap();
    let mut busy = TeleopService::new(&cfg).unwrap();
    let (mut o1, mut o2) = (TeleopOut::default(), TeleopOut::default());
    let mut safety = None;
    let mut feedbacks: Vec<FeedbackSample> = Vec::new();
    for (_, _, s) in &run.samples {
        match s {
            Sample::Safety(x) => safety = Some(*x),
            Sample::Feedback(f) => feedbacks.push(*f),
            Sample::Master(m) => {
                let mut fb = feedbacks.last().copied();
                // Every 7th step the newest feedback lacks one drive's reading (no measured
                // pose): an older, complete one that a prepare saw must not stand in for it.
                if m.header.seq % 7 == 0
                    && let Some(f) = fb.as_mut()
                {
                    f.drives[3].fresh = 0;
                }
                if let Some(mut old) = feedbacks.last().copied() {
                    old.drives[0].actual_counts += 1000;
                    busy.prepare(&side(safety, Some(old)), 0);
                }
                let s = side(safety, fb);
                busy.prepare(&s, 0);
                busy.step(Some(m), &s, 0, &mut o2);
                plain.prepare(&s, 0);
                plain.step(Some(m), &s, 0, &mut o1);
                assert_eq!(
                    bytes_of(&o1.target),
                    bytes_of(&o2.target),
                    "seq {}",
                    m.header.seq
                );
            }
            _ => {}
        }
    }
}
