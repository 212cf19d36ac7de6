//! Unit tests: encoding and schemas, the producer, chunk bounding, recovery of torn files, CSV.

use crate::RecorderError;
use crate::capture::{Pushed, Source, pipeline_sources};
use crate::messages::{self, ArmMessage, Kind, Sample, SplitSample};
use crate::reader::{self, End};
use crate::synthetic::{PERIOD_NS, Synthetic};
use crate::writer::{self, WriterOptions};
use microhand_testkit::TestEnv;
use microhand_types::sample::{
    CAN_BATCH_FRAMES, CanBatch, FeedbackSample, Header, JointSample, MasterArm, MasterSample,
    MotorSample, NetworkStatus, ProcessStatus, RawCanFrame, SafetySample, TargetSample,
    UserCommand, stage,
};
use proptest::prelude::*;
use serde_json::Value;
use std::path::Path;

const OFFSET: i64 = 1_700_000_000_000_000_000;

fn opts() -> WriterOptions {
    WriterOptions {
        clock_offset_ns: OFFSET,
        ..WriterOptions::default()
    }
}

/// Writes `cycles` synthetic cycles (receive time = acquisition + 200 µs, not paced).
fn write_synthetic(path: &Path, cycles: u64, o: &WriterOptions) -> writer::WriteReport {
    let syn = Synthetic::default_pipeline();
    let (mut p, h) =
        writer::start(path, syn.sources(), o, &[("run".into(), "unit".into())]).expect("start");
    let mut batch = Vec::new();
    for k in 0..cycles {
        let t = 1_000_000_000 + k * PERIOD_NS;
        batch.clear();
        syn.cycle(k, t, &mut batch);
        for (src, s) in batch.drain(..) {
            p.push_wait(src, t + 200_000, s).expect("push");
        }
    }
    h.finish(p).expect("finish")
}

fn all_samples() -> Vec<(Kind, Sample)> {
    let syn = Synthetic::default_pipeline();
    let sources = syn.sources();
    let mut batch = Vec::new();
    syn.cycle(0, 5_000_000, &mut batch);
    let mut v: Vec<(Kind, Sample)> = batch
        .into_iter()
        .map(|(i, s)| (sources[i].kind, s))
        .collect();
    v.push((
        Kind::Command,
        Sample::Command(UserCommand {
            seq: 3,
            t_ns: 9,
            value: 0.25,
            kind: 4,
            source: 77,
        }),
    ));
    v.push((
        Kind::Network,
        Sample::Network(NetworkStatus {
            t_ns: 11,
            round_trip_ns: 40_000_000,
            round_trip_max_ns: 41_000_000,
            offset_ns: -12_345,
            master_delay_ns: 20_100_000,
            jitter_ns: 80_000,
            t1_s: 0.021,
            t2_s: 0.021,
            max_stable_scale: 0.992,
            frames_received: 1000,
            ..NetworkStatus::default()
        }),
    ));
    v
}

/// The subset of JSON Schema that Foxglove's parser reads: inline objects whose properties
/// each have one `type` string; array items not arrays; no `$ref`.
fn assert_foxglove_subset(s: &Value, path: &str) {
    let o = s
        .as_object()
        .unwrap_or_else(|| panic!("{path}: not an object"));
    assert!(!o.contains_key("$ref"), "{path}: $ref");
    assert_eq!(o.get("type"), Some(&Value::from("object")), "{path}: type");
    let props = o["properties"].as_object().expect("properties");
    assert!(!props.is_empty(), "{path}: no properties");
    for (name, p) in props {
        let p_path = format!("{path}.{name}");
        let t = p["type"]
            .as_str()
            .unwrap_or_else(|| panic!("{p_path}: type not a string"));
        match t {
            "object" => assert_foxglove_subset(p, &p_path),
            "array" => {
                let it = &p["items"];
                let it_t = it["type"]
                    .as_str()
                    .unwrap_or_else(|| panic!("{p_path}: items type"));
                assert!(
                    matches!(it_t, "number" | "integer" | "boolean" | "string" | "object"),
                    "{p_path}: items of type {it_t}"
                );
                if it_t == "object" {
                    assert_foxglove_subset(it, &p_path);
                }
            }
            "number" | "integer" | "boolean" | "string" => {}
            other => panic!("{p_path}: type {other}"),
        }
    }
}

#[test]
fn schemas_are_valid_inline_and_foxglove_readable() {
    for k in Kind::ALL {
        let s = k.schema();
        jsonschema::meta::validate(&s).unwrap_or_else(|e| panic!("{k:?}: {e}"));
        assert!(!s.to_string().contains("$ref"), "{k:?} has a $ref");
        assert_eq!(s["title"], Value::from(k.schema_name()));
        assert_foxglove_subset(&s, k.schema_name());
    }
    // Units and meanings travel with the schema (from the types' doc comments).
    let m = Kind::Master.schema();
    let d = m["properties"]["arm"]["properties"]["q_rad"]["description"]
        .as_str()
        .unwrap();
    assert!(d.contains("rad"), "{d}");
}

#[test]
fn every_message_validates_against_its_schema() {
    let mut seen = std::collections::BTreeSet::new();
    let mut buf = Vec::new();
    for (kind, s) in all_samples() {
        let v = jsonschema::validator_for(&kind.schema()).unwrap();
        for part in 0..kind.channels() {
            messages::encode(&s, part, &mut buf).unwrap();
            let inst: Value = serde_json::from_slice(&buf).unwrap();
            if let Err(e) = v.validate(&inst) {
                panic!("{kind:?} part {part}: {e}\n{inst}");
            }
        }
        seen.insert(kind);
    }
    assert_eq!(seen.len(), Kind::ALL.len(), "{seen:?}");
    // And a message of another schema does not: the validator is not trivially true.
    let v = jsonschema::validator_for(&Kind::Safety.schema()).unwrap();
    messages::encode(&all_samples()[0].1, 0, &mut buf).unwrap();
    assert!(!v.is_valid(&serde_json::from_slice(&buf).unwrap()));
}

#[test]
fn per_arm_messages_carry_the_header_and_that_arm() {
    let mut s = MasterSample {
        header: Header::new(42, 1000).stamped(stage::MASTER, 1100),
        ..MasterSample::default()
    };
    s.arms[0].q_rad[2] = -0.5;
    s.arms[1].q_rad[2] = 0.75;
    let mut buf = Vec::new();
    for (arm, want) in [(0, -0.5), (1, 0.75)] {
        messages::encode(&Sample::Master(s), arm, &mut buf).unwrap();
        let v: Value = serde_json::from_slice(&buf).unwrap();
        assert_eq!(v["header"]["seq"], 42);
        assert_eq!(v["header"]["t_stage_ns"][0], 1100);
        assert_eq!(v["arm"]["q_rad"][2], want);
        assert!(v.get("arms").is_none());
    }
    assert!(matches!(
        messages::encode(&Sample::Master(s), 2, &mut buf),
        Err(RecorderError::NoSuchPart { part: 2 })
    ));
    assert!(matches!(
        messages::encode(&Sample::Safety(SafetySample::default()), 1, &mut buf),
        Err(RecorderError::NoSuchPart { part: 1 })
    ));
    let mut fb = FeedbackSample::default();
    fb.drives[9].actual_counts = -12;
    fb.sent_counts[9] = 33;
    messages::encode(&Sample::Feedback(fb), 1, &mut buf).unwrap();
    let v: Value = serde_json::from_slice(&buf).unwrap();
    assert_eq!(v["drives"][2]["actual_counts"], -12);
    assert_eq!(v["sent_counts"][2], 33);
    assert_eq!(v["drives"].as_array().unwrap().len(), 7);
}

#[test]
fn can_batch_writes_only_its_valid_frames_and_refuses_bad_counts() {
    let mut b = CanBatch {
        bus: 3,
        count: 2,
        ..CanBatch::default()
    };
    b.frames[0] = RawCanFrame {
        id: 0x80,
        ..RawCanFrame::default()
    };
    b.frames[1].id = 0x201;
    b.frames[5].id = 0x7FF; // beyond count: not data
    let text = serde_json::to_string(&b).unwrap();
    let v: Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["frames"].as_array().unwrap().len(), 2);
    assert!(!text.contains("2047"));
    let back: CanBatch = messages::decode(text.as_bytes()).unwrap();
    let mut want = b;
    want.frames[5] = RawCanFrame::default();
    assert_eq!(back, want);
    let bad = text.replace("\"count\":2", "\"count\":3");
    assert!(matches!(
        messages::decode::<CanBatch>(bad.as_bytes()),
        Err(RecorderError::Decode(_))
    ));
    let frames = vec![RawCanFrame::default(); CAN_BATCH_FRAMES + 1];
    let too_many = serde_json::json!({"header": Header::default(), "bus": 0,
        "count": CAN_BATCH_FRAMES + 1, "frames": frames});
    assert!(messages::decode::<CanBatch>(too_many.to_string().as_bytes()).is_err());
    // A count beyond the array serialises the whole array, never past it.
    let over = CanBatch {
        count: 99,
        ..CanBatch::default()
    };
    let v: Value = serde_json::to_value(over).unwrap();
    assert_eq!(v["frames"].as_array().unwrap().len(), CAN_BATCH_FRAMES);
}

#[test]
fn non_finite_values_are_null_never_a_number_and_read_back_as_nan() {
    let mut s = MasterSample::default();
    s.arms[0].q_rad[1] = f64::NAN;
    s.arms[0].grip_rad = f64::INFINITY;
    let mut buf = Vec::new();
    messages::encode(&Sample::Master(s), 0, &mut buf).unwrap();
    let v: Value = serde_json::from_slice(&buf).unwrap();
    assert!(v["arm"]["q_rad"][1].is_null());
    assert!(v["arm"]["grip_rad"].is_null());
    assert!(!jsonschema::is_valid(&Kind::Master.schema(), &v));
    let back: ArmMessage<MasterArm> = messages::decode(&buf).unwrap();
    assert!(back.arm.q_rad[1].is_nan());
    assert!(back.arm.grip_rad.is_nan());
    assert_eq!(back.arm.q_rad[0], 0.0);
    // A null where an integer belongs is refused, not read as 0.
    let bad = String::from_utf8(buf)
        .unwrap()
        .replace("\"flags\":0", "\"flags\":null");
    assert!(messages::decode::<ArmMessage<MasterArm>>(bad.as_bytes()).is_err());
}

#[test]
fn joining_arms_of_different_cycles_is_refused() {
    let mut a = JointSample::default();
    a.header.seq = 5;
    let mut b = a;
    b.header.seq = 6;
    assert!(matches!(
        JointSample::join([a.part(0), b.part(1)]),
        Err(RecorderError::ArmMismatch {
            left_seq: 5,
            right_seq: 6
        })
    ));
    let t = TargetSample {
        motion_scale: 0.3,
        ..TargetSample::default()
    };
    let mut r = t.part(1);
    r.motion_scale = 0.5;
    assert!(TargetSample::join([t.part(0), r]).is_err());
    let f = FeedbackSample::default();
    let mut r = f.part(1);
    r.quick_stop = 1;
    assert!(FeedbackSample::join([f.part(0), r]).is_err());
}

fn finite() -> impl Strategy<Value = f64> {
    any::<f64>().prop_filter("finite", |v| v.is_finite())
}

fn header() -> impl Strategy<Value = Header> {
    (any::<u64>(), any::<u64>(), any::<[u64; 6]>()).prop_map(|(seq, t, st)| Header {
        seq,
        t_acquire_ns: t,
        t_stage_ns: st,
    })
}

fn round_trip<S: SplitSample + PartialEq + std::fmt::Debug + Copy>(s: S, wrap: fn(S) -> Sample) {
    let mut parts = Vec::new();
    let mut buf = Vec::new();
    for arm in 0..2 {
        messages::encode(&wrap(s), arm, &mut buf).unwrap();
        parts.push(messages::decode::<S::Part>(&buf).unwrap());
    }
    let [l, r]: [S::Part; 2] = parts.try_into().ok().unwrap();
    assert_eq!(S::join([l, r]).unwrap(), s);
}

proptest! {
    #[test]
    fn split_samples_round_trip_bit_exact(
        h in header(),
        f in proptest::collection::vec(finite(), 64),
        i in proptest::collection::vec(any::<i32>(), 28),
        u in proptest::collection::vec(any::<u32>(), 8),
    ) {
        let mut m = MasterSample { header: h, ..MasterSample::default() };
        let mut t = TargetSample { header: h, motion_scale: f[63], ..TargetSample::default() };
        let mut j = JointSample { header: h, ..JointSample::default() };
        let mut mo = MotorSample { header: h, ..MotorSample::default() };
        let mut fb = FeedbackSample { header: h, moving: 1, quick_stop: (u[0] & 1) as u8, ..FeedbackSample::default() };
        for a in 0..2 {
            let o = 30 * a;
            m.arms[a].q_rad.copy_from_slice(&f[o..o + 6]);
            m.arms[a].grip_rad = f[o + 6];
            m.arms[a].pose.r.copy_from_slice(&f[o + 7..o + 16]);
            m.arms[a].pose.p_m.copy_from_slice(&f[o + 16..o + 19]);
            m.arms[a].flags = u[a];
            m.arms[a].error = u[a + 2];
            t.arms[a].pose = m.arms[a].pose;
            t.arms[a].grip_rad = f[o + 19];
            t.arms[a].flags = u[a + 4];
            j.arms[a].q.copy_from_slice(&f[o + 20..o + 26]);
            j.arms[a].actuators.copy_from_slice(&f[o..o + 6]);
            j.arms[a].grip_rad = f[o + 26];
            mo.arms[a].target_counts.copy_from_slice(&i[7 * a..7 * a + 7]);
            mo.arms[a].motor_rad.copy_from_slice(&f[o + 7..o + 14]);
            mo.arms[a].residual_m.copy_from_slice(&f[o + 26..o + 30]);
            mo.arms[a].error = u[a + 6];
        }
        for d in 0..14 {
            fb.drives[d].actual_counts = i[d];
            fb.drives[d].statusword = (u[d % 8] >> 3) as u16;
            fb.drives[d].state = (u[d % 8] >> 20) as u8;
            fb.sent_counts[d] = i[14 + d];
        }
        let side = microhand_types::sample::SideSeen {
            safety_seq: u64::from(u[0]),
            safety_t_ns: h.t_acquire_ns,
            feedback_seq: u64::from(u[1]),
            feedback_t_ns: h.seq,
        };
        t.side = side;
        j.side = side;
        round_trip(m, Sample::Master);
        round_trip(t, Sample::Target);
        round_trip(j, Sample::Joints);
        round_trip(mo, Sample::Motors);
        round_trip(fb, Sample::Feedback);
    }

    #[test]
    fn whole_samples_round_trip(seq in any::<u64>(), t in any::<u64>(), v in finite(), n in 0u32..=32, ids in any::<[u32; 32]>()) {
        let s = SafetySample { seq, t_ns: t, motion_scale: v, reason: ids[0], motion_permitted: 1, estop_latched: 0, mode: 1, console_clutch: 1, generation: ids[1], ..SafetySample::default() };
        let c = UserCommand { seq, t_ns: t, value: v, kind: ids[2], source: ids[3] };
        let st = ProcessStatus { cycles: seq, t_last_output_ns: t, t_ns: t / 2, errors: seq / 3, pid: ids[4], _pad: 0 };
        let mut b = CanBatch { header: Header::new(seq, t), bus: ids[5], count: n, ..CanBatch::default() };
        for k in 0..n as usize {
            b.frames[k].id = ids[k] & 0x7FF;
            b.frames[k].len = (ids[k] % 9) as u8;
            b.frames[k].data = ids[k].to_le_bytes().repeat(2).try_into().unwrap();
        }
        let mut buf = Vec::new();
        messages::encode(&Sample::Safety(s), 0, &mut buf).unwrap();
        prop_assert_eq!(messages::decode::<SafetySample>(&buf).unwrap(), s);
        messages::encode(&Sample::Command(c), 0, &mut buf).unwrap();
        prop_assert_eq!(messages::decode::<UserCommand>(&buf).unwrap(), c);
        messages::encode(&Sample::Status(st), 0, &mut buf).unwrap();
        prop_assert_eq!(messages::decode::<ProcessStatus>(&buf).unwrap(), st);
        messages::encode(&Sample::Can(b), 0, &mut buf).unwrap();
        prop_assert_eq!(messages::decode::<CanBatch>(&buf).unwrap(), b);
    }
}

#[test]
fn a_full_queue_drops_and_counts_without_blocking() {
    let sources = vec![Source::new(Kind::Safety, "/safety")];
    // A queue of 2 that nobody drains: the third push must come back at once, dropped.
    let (tx, rx) = std::sync::mpsc::sync_channel(2);
    let mut p = crate::capture::Producer::new(tx, &sources);
    let mut got = Vec::new();
    for seq in 1..=5 {
        let s = Sample::Safety(SafetySample {
            seq,
            ..SafetySample::default()
        });
        got.push(p.push(0, seq, s).unwrap());
    }
    assert_eq!(
        got,
        [
            Pushed::Queued,
            Pushed::Queued,
            Pushed::Dropped,
            Pushed::Dropped,
            Pushed::Dropped
        ]
    );
    let c = p.counters()[0];
    assert_eq!((c.received, c.dropped, c.lost), (5, 3, 0));
    // What was queued is the oldest, untouched.
    assert_eq!(rx.try_recv().unwrap().sample.seq(), 1);
    assert_eq!(rx.try_recv().unwrap().receive_ns, 2);
}

#[test]
fn producer_counts_gaps_and_refuses_wrong_sources() {
    let t = TestEnv::new("producer");
    let sources = vec![
        Source::new(Kind::Safety, "/safety"),
        Source::new(Kind::Command, "/command"),
    ];
    let o = WriterOptions {
        queue_capacity: 64,
        ..opts()
    };
    let (mut p, h) = writer::start(&t.path("p.mcap"), sources, &o, &[]).unwrap();
    let mut dropped = 0;
    for k in 1..=10_000u64 {
        let seq = if k > 5000 { k + 10 } else { k }; // 5001..=5010 never seen
        let s = Sample::Safety(SafetySample {
            seq,
            t_ns: k,
            ..SafetySample::default()
        });
        if p.push(0, k, s).unwrap() == Pushed::Dropped {
            dropped += 1;
        }
    }
    let c = p.counters()[0];
    assert_eq!(c.received, 10_000);
    assert_eq!(c.dropped, dropped);
    assert_eq!(
        c.lost, 10,
        "dropped samples are not gaps: the recorder saw them"
    );
    assert!(matches!(
        p.push(1, 0, Sample::Safety(SafetySample::default())),
        Err(RecorderError::WrongSource {
            source_index: 1,
            ..
        })
    ));
    assert!(matches!(
        p.push(7, 0, Sample::Safety(SafetySample::default())),
        Err(RecorderError::WrongSource {
            source_index: 7,
            ..
        })
    ));
    // Commands are not sequence-tracked: their seq is the sender's.
    for seq in [5, 900, 3] {
        let c = UserCommand {
            seq,
            ..UserCommand::default()
        };
        p.push_wait(1, 0, Sample::Command(c)).unwrap();
    }
    assert_eq!(p.counters()[1].lost, 0);
    let report = h.finish(p).unwrap();
    assert_eq!(report.sources[0].written[0].1, 10_000 - dropped);
    assert_eq!(report.dropped(), dropped);
    assert_eq!(report.lost(), 10);
    let rec = reader::read_all(&report.path).unwrap();
    assert_eq!(rec.on("/safety").len() as u64, 10_000 - dropped);
    assert_eq!(rec.on("/command").len(), 3);
}

#[test]
fn a_stopped_writer_is_reported_to_the_producer() {
    let t = TestEnv::new("stopped");
    let sources = vec![Source::new(Kind::Safety, "/safety")];
    let (p, h) = writer::start(&t.path("s.mcap"), sources.clone(), &opts(), &[]).unwrap();
    // A producer whose writer thread has ended: its queue is disconnected.
    let mut p2 = {
        let (tx, rx) = std::sync::mpsc::sync_channel(4);
        drop(rx);
        crate::capture::Producer::new(tx, &sources)
    };
    assert!(matches!(
        p2.push(0, 0, Sample::Safety(SafetySample::default())),
        Err(RecorderError::WriterStopped)
    ));
    h.finish(p).unwrap();
}

#[test]
fn start_refuses_existing_files_and_duplicate_topics() {
    let t = TestEnv::new("refuse");
    let existing = t.write("old.mcap", "a previous recording");
    let s = vec![Source::new(Kind::Safety, "/safety")];
    assert!(matches!(
        writer::start(&existing, s, &opts(), &[]),
        Err(RecorderError::Io { .. })
    ));
    assert_eq!(
        std::fs::read_to_string(&existing).unwrap(),
        "a previous recording"
    );
    let dup = vec![
        Source::new(Kind::Master, "/m"),
        Source::new(Kind::Safety, "/m/left"),
    ];
    assert!(matches!(
        writer::start(&t.path("dup.mcap"), dup, &opts(), &[]),
        Err(RecorderError::DuplicateTopic(t)) if t == "/m/left"
    ));
}

#[test]
fn chunks_hold_at_most_one_period_of_data_and_times_are_converted() {
    let t = TestEnv::new("chunks");
    let path = t.path("c.mcap");
    let report = write_synthetic(&path, 1000, &opts());
    let rec = reader::read_all(&path).unwrap();
    assert!(rec.end.finished());
    assert_eq!(rec.messages.len() as u64, report.messages);
    // The first chunk holds the schemas and channels, written at start; then 1 s of data at
    // 100 ms per chunk: 10 chunks, none spanning 100 ms of receive time.
    assert_eq!(rec.chunks[0].messages, 0);
    assert_eq!(rec.chunks.len(), 11, "{:?}", rec.chunks);
    assert_eq!(report.chunks, 11);
    for c in &rec.chunks[1..] {
        assert!(c.publish_time.1 - c.publish_time.0 < 100_000_000, "{c:?}");
        assert!(c.messages > 0);
    }
    let total: u64 = rec.chunks.iter().map(|c| c.messages).sum();
    assert_eq!(total, report.messages);
    // Per cycle: 5 per-arm samples (10 messages), 4 safety, 18 CAN (9 buses, tx and rx);
    // status every 100 cycles (15 processes).
    assert_eq!(report.messages, 1000 * (10 + 4 + 18) + 10 * 15);
    // Log time = the stage's publish stamp, publish time = receive time, both + the offset.
    let m = rec.on("/joints/right");
    assert_eq!(m.len(), 1000);
    let j: messages::JointArmMessage = messages::decode(&m[3].data).unwrap();
    assert_ne!(j.endoscope.flags, 0, "the endoscope is recorded");
    let stamp = j.header.t_stage_ns[stage::SLAVE_IK];
    assert_eq!(
        m[3].log_time,
        (i128::from(stamp) + i128::from(OFFSET)) as u64
    );
    assert_eq!(
        m[3].publish_time,
        (i128::from(j.header.t_acquire_ns + 200_000) + i128::from(OFFSET)) as u64
    );
    assert_eq!(m[3].sequence, 4);
    // A received CAN batch has no stamp of its own: log time = receive time.
    let rx = rec.on("/can/mh2/rx");
    assert_eq!(rx[0].log_time, rx[0].publish_time);
    // The metadata record keeps the offset and the caller's pairs.
    let (_, meta) = rec
        .metadata
        .iter()
        .find(|(n, _)| n == writer::METADATA_NAME)
        .unwrap();
    assert_eq!(meta[writer::OFFSET_KEY], OFFSET.to_string());
    assert_eq!(meta["run"], "unit");
    // Every channel exists with its schema, even one that got no message.
    let topics: Vec<&str> = rec.channels.values().map(|c| c.topic.as_str()).collect();
    let want: Vec<String> = Synthetic::default_pipeline()
        .sources()
        .iter()
        .flat_map(|s| s.channel_topics())
        .collect();
    assert_eq!(topics, want);
    let cmd = rec.channel_id("/command").unwrap();
    assert_eq!(
        rec.channels[&cmd].schema.as_ref().unwrap().name,
        Kind::Command.schema_name()
    );
    assert!(rec.on("/command").is_empty());
}

#[test]
fn an_idle_writer_closes_its_chunk_after_one_period() {
    let t = TestEnv::new("idle");
    let o = WriterOptions {
        chunk_duration_ns: 20_000_000,
        ..opts()
    };
    let (mut p, h) = writer::start(
        &t.path("i.mcap"),
        vec![Source::new(Kind::Safety, "/safety")],
        &o,
        &[],
    )
    .unwrap();
    p.push(0, 1, Sample::Safety(SafetySample::default()))
        .unwrap();
    // No more data: the chunk must still be closed (on disk) by the writer's own clock.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    while h.progress().chunks() == 0 {
        assert!(
            std::time::Instant::now() < deadline,
            "the idle chunk was never closed"
        );
        std::thread::yield_now();
    }
    assert_eq!(h.progress().messages(), 1);
    let torn = reader::read_all(&t.path("i.mcap")).unwrap();
    assert_eq!(torn.messages.len(), 1);
    assert!(!torn.end.finished());
    h.finish(p).unwrap();
}

#[test]
fn a_torn_file_gives_every_complete_chunk_at_any_cut() {
    let t = TestEnv::new("torn");
    let path = t.path("full.mcap");
    write_synthetic(&path, 400, &opts());
    let full = std::fs::read(&path).unwrap();
    let whole = reader::read_all(&path).unwrap();
    assert_eq!(whole.chunks.len(), 1 + 4, "definitions, then 4 x 100 ms");
    let mut cuts: Vec<usize> = (0..full.len()).step_by(997).collect();
    for c in &whole.chunks {
        let (a, b) = (c.offset as usize, (c.offset + c.bytes) as usize);
        cuts.extend([a, a + 1, a + 9, b - 1, b, b + 1]);
    }
    cuts.push(full.len() - 1);
    let cut_path = t.path("cut.mcap");
    for cut in cuts {
        std::fs::write(&cut_path, &full[..cut]).unwrap();
        let rec = reader::read_all(&cut_path).unwrap_or_else(|e| panic!("cut at {cut}: {e}"));
        let complete: Vec<_> = whole
            .chunks
            .iter()
            .filter(|c| (c.offset + c.bytes) as usize <= cut)
            .collect();
        let want: u64 = complete.iter().map(|c| c.messages).sum();
        assert_eq!(rec.messages.len() as u64, want, "cut at {cut}");
        assert_eq!(rec.chunks.len(), complete.len(), "cut at {cut}");
        assert_eq!(&rec.messages[..], &whole.messages[..want as usize]);
        match rec.end {
            End::Truncated {
                offset, torn_bytes, ..
            } => assert_eq!((offset + torn_bytes) as usize, cut, "cut at {cut}"),
            End::Finished => panic!("cut at {cut} read as finished"),
        }
    }
    // The whole file is finished.
    assert!(whole.end.finished());
    // A zero-filled tail (a crash's unwritten blocks) after a cut is the torn tail too.
    let c1 = &whole.chunks[2];
    let mut z = full[..(c1.offset + c1.bytes) as usize].to_vec();
    z.extend(std::iter::repeat_n(0u8, 8192));
    std::fs::write(&cut_path, &z).unwrap();
    let rec = reader::read_all(&cut_path).unwrap();
    assert_eq!(rec.chunks.len(), 3);
    assert!(matches!(
        rec.end,
        End::Truncated {
            torn_bytes: 8192,
            ..
        }
    ));
}

#[test]
fn damaged_and_foreign_files_are_errors_not_recordings() {
    let t = TestEnv::new("damaged");
    let path = t.path("d.mcap");
    write_synthetic(&path, 200, &opts());
    let whole = reader::read_all(&path).unwrap();
    let mut bytes = std::fs::read(&path).unwrap();
    // Flip bytes in the middle of the first data chunk's compressed data.
    let c = whole.chunks[1];
    let mid = (c.offset + c.bytes / 2) as usize;
    for b in &mut bytes[mid..mid + 16] {
        *b ^= 0x5A;
    }
    let bad = t.path("bad.mcap");
    std::fs::write(&bad, &bytes).unwrap();
    let mut r = reader::Reader::open(&bad).unwrap();
    let err = loop {
        match r.next_message() {
            Ok(Some(_)) => {}
            Ok(None) => panic!("damaged chunk read without error"),
            Err(e) => break e,
        }
    };
    assert!(
        matches!(err, RecorderError::Corrupt { offset, .. } if offset == c.offset),
        "{err}"
    );
    let foreign = t.write("x.mcap", "PK\u{3}\u{4} not a recording");
    assert!(matches!(
        reader::Reader::open(&foreign),
        Err(RecorderError::NotMcap { .. })
    ));
    // An empty file (killed before its first chunk) is an empty, truncated recording.
    let empty = t.write("e.mcap", "");
    let rec = reader::read_all(&empty).unwrap();
    assert!(rec.messages.is_empty());
    assert!(matches!(
        rec.end,
        End::Truncated {
            offset: 0,
            torn_bytes: 0,
            ..
        }
    ));
}

fn read_csv(path: &Path) -> (Vec<String>, Vec<Vec<String>>) {
    let mut r = csv::Reader::from_path(path).unwrap();
    let header = r.headers().unwrap().iter().map(String::from).collect();
    let rows = r
        .records()
        .map(|rec| rec.unwrap().iter().map(String::from).collect())
        .collect();
    (header, rows)
}

#[test]
fn csv_export_writes_one_file_per_channel_with_flattened_columns() {
    let t = TestEnv::new("csv");
    let path = t.path("e.mcap");
    let sources = vec![
        Source::new(Kind::Master, "/master"),
        Source::new(Kind::CanTx, "/can/mh0/tx"),
        Source::new(Kind::Status, "/status/teleop"),
    ];
    let (mut p, h) = writer::start(&path, sources, &opts(), &[]).unwrap();
    for k in 1..=3u64 {
        let mut m = MasterSample {
            header: Header::new(k, 10 * k).stamped(stage::MASTER, 10 * k + 1),
            ..MasterSample::default()
        };
        m.arms[0].q_rad[0] = 0.125 * k as f64;
        m.arms[1].q_rad[5] = -1e-20;
        if k == 2 {
            m.arms[0].grip_rad = f64::NAN;
        }
        p.push_wait(0, 100 * k, Sample::Master(m)).unwrap();
    }
    for n in [1u32, 3] {
        let mut b = CanBatch {
            count: n,
            ..CanBatch::default()
        };
        b.header.seq = u64::from(n);
        for i in 0..n as usize {
            b.frames[i].id = 0x200 + i as u32;
        }
        p.push_wait(1, 500, Sample::Can(b)).unwrap();
    }
    h.finish(p).unwrap();

    let out = t.path("csv");
    let report = crate::export::export(&path, &out).unwrap();
    assert!(report.end.finished());
    let names: Vec<_> = report
        .files
        .iter()
        .map(|f| f.path.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "master_left.csv",
            "master_right.csv",
            "can_mh0_tx.csv",
            "status_teleop.csv"
        ]
    );

    let (hdr, rows) = read_csv(&out.join("master_left.csv"));
    assert_eq!(
        &hdr[..6],
        [
            "log_time_ns",
            "publish_time_ns",
            "sequence",
            "header.seq",
            "header.t_acquire_ns",
            "header.t_stage_ns.0"
        ]
    );
    let col = |name: &str| hdr.iter().position(|h| h == name).unwrap();
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[1][col("header.seq")], "2");
    assert_eq!(rows[2][col("arm.q_rad.0")], "0.375");
    assert_eq!(rows[1][col("arm.grip_rad")], "nan");
    assert_eq!(rows[0][col("arm.pose.r.8")], "1.0");
    assert_eq!(
        rows[0][col("log_time_ns")],
        ((11 + OFFSET) as u64).to_string()
    );
    assert_eq!(
        rows[0][col("publish_time_ns")],
        ((100 + OFFSET) as u64).to_string()
    );
    let (hdr_r, rows_r) = read_csv(&out.join("master_right.csv"));
    let v: f64 = rows_r[0][hdr_r.iter().position(|h| h == "arm.q_rad.5").unwrap()]
        .parse()
        .unwrap();
    assert_eq!(v, -1e-20);

    // CAN: columns for the longest batch, empty cells where a batch has fewer frames.
    let (hdr, rows) = read_csv(&out.join("can_mh0_tx.csv"));
    let col = |name: &str| hdr.iter().position(|h| h == name).unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0][col("count")], "1");
    assert_eq!(rows[0][col("frames.0.id")], "512");
    assert_eq!(rows[0][col("frames.2.id")], "");
    assert_eq!(rows[1][col("frames.2.id")], "514");
    assert_eq!(rows[1][col("frames.2.data.7")], "0");
    assert_eq!(*hdr.last().unwrap(), "frames.2.data.7");

    // A channel without messages: a file with the time columns only.
    let (hdr, rows) = read_csv(&out.join("status_teleop.csv"));
    assert_eq!(hdr, crate::export::TIME_COLUMNS);
    assert!(rows.is_empty());
}

#[test]
fn csv_export_refuses_topics_that_share_a_file_name() {
    let t = TestEnv::new("clash");
    let path = t.path("n.mcap");
    let sources = vec![
        Source::new(Kind::Safety, "/a_b"),
        Source::new(Kind::Safety, "/a/b"),
    ];
    let (p, h) = writer::start(&path, sources, &opts(), &[]).unwrap();
    h.finish(p).unwrap();
    let out = t.path("csv");
    assert!(matches!(
        crate::export::export(&path, &out),
        Err(RecorderError::NameClash { .. })
    ));
    assert!(!out.exists(), "nothing is written before the refusal");
}

#[test]
fn pipeline_sources_cover_every_topic() {
    let s = pipeline_sources(&["mh0".into(), "mh1".into()], &["master".into()]);
    let topics: Vec<String> = s.iter().flat_map(|s| s.channel_topics()).collect();
    assert_eq!(
        topics,
        [
            "/master/left",
            "/master/right",
            "/target/left",
            "/target/right",
            "/joints/left",
            "/joints/right",
            "/motors/left",
            "/motors/right",
            "/feedback/left",
            "/feedback/right",
            "/safety",
            "/command",
            "/can/mh0/tx",
            "/can/mh0/rx",
            "/can/mh1/tx",
            "/can/mh1/rx",
            "/status/master"
        ]
    );
}

#[test]
fn whole_sample_schemas_carry_the_sample_type_version() {
    use iceoryx2::prelude::ZeroCopySend;
    use microhand_types::sample::{CanBatch, ProcessStatus, SafetySample, UserCommand};
    // SAFETY: type_name only returns the static name given by `#[type_name]`.
    let names = unsafe {
        [
            (Kind::Safety, SafetySample::type_name()),
            (Kind::Command, UserCommand::type_name()),
            (Kind::Status, ProcessStatus::type_name()),
            (Kind::Network, NetworkStatus::type_name()),
            (Kind::CanTx, CanBatch::type_name()),
        ]
    };
    for (kind, name) in names {
        assert_eq!(
            kind.schema_name(),
            name,
            "{kind:?}: bump the schema with the sample"
        );
    }
}

#[test]
fn per_arm_schemas_carry_the_sample_type_version() {
    use iceoryx2::prelude::ZeroCopySend;
    use microhand_types::sample::{
        FeedbackSample, JointSample, MasterSample, MotorSample, TargetSample,
    };
    // SAFETY: type_name only returns the static name given by `#[type_name]`.
    let names = unsafe {
        [
            (Kind::Master, MasterSample::type_name()),
            (Kind::Target, TargetSample::type_name()),
            (Kind::Joints, JointSample::type_name()),
            (Kind::Motors, MotorSample::type_name()),
            (Kind::Feedback, FeedbackSample::type_name()),
        ]
    };
    let version = |n: &str| n.rsplit("::").next().unwrap_or_default().to_string();
    for (kind, name) in names {
        assert_eq!(
            version(kind.schema_name()),
            version(name),
            "{kind:?} ({}): bump the schema with the sample {name}",
            kind.schema_name()
        );
    }
}
