//! `microhand record` against topics this test publishes (no pipeline is started), then
//! `microhand export`: every published sample is recorded or counted lost, the file is finished
//! on SIGINT, and the CSV holds the values.

// Test helpers report failures by panicking.
#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

use microhand_recorder::messages::{self, ArmMessage};
use microhand_recorder::reader;
use microhand_testkit::{Proc, TestEnv};
use microhand_types::ipc::{self, Outlet};
use microhand_types::sample::{
    CanBatch, Header, MasterArm, MasterSample, ProcessStatus, SafetySample, UserCommand, stage,
};
use microhand_types::time::{monotonic_ns, sleep_until_ns};
use std::process::Command;
use std::time::Duration;

/// The `received` and `lost` columns of a topic's line in the recorder's report.
fn counts(stdout: &str, topic: &str) -> (u64, u64, u64) {
    let line = stdout
        .lines()
        .find(|l| l.split_whitespace().next() == Some(topic))
        .unwrap_or_else(|| panic!("no line for {topic} in\n{stdout}"));
    let w: Vec<u64> = line
        .split_whitespace()
        .skip(1)
        .map(|x| x.parse().unwrap())
        .collect();
    (w[0], w[1], w[3])
}

#[test]
fn record_captures_published_topics_and_finishes_on_sigint() {
    let t = TestEnv::new("clirecord");
    let out = t.path("run.mcap");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_microhand"));
    cmd.args(["record", "--prefix", &t.prefix, "--out"])
        .arg(&out);
    let mut rec = Proc::spawn(cmd, None);
    rec.wait_for_stdout("microhand-ready", Duration::from_secs(60));

    let n = 300u64;
    {
        let node = ipc::node(&t.prefix, "publisher").unwrap();
        let master = Outlet::<MasterSample>::open(&node, &t.prefix, &ipc::MASTER, None).unwrap();
        let safety = Outlet::<SafetySample>::open(&node, &t.prefix, &ipc::SAFETY, None).unwrap();
        let command = Outlet::<UserCommand>::open(&node, &t.prefix, &ipc::COMMAND, None).unwrap();
        let tx0 = Outlet::<CanBatch>::open(
            &node,
            &t.prefix,
            &ipc::bus_spec("bus"),
            Some(&ipc::bus_tx_name(0)),
        )
        .unwrap();
        let status = Outlet::<ProcessStatus>::open(
            &node,
            &t.prefix,
            &ipc::STATUS,
            Some(&ipc::status_name("master")),
        )
        .unwrap();
        let start = monotonic_ns();
        for k in 1..=n {
            // Paced like the pipeline (1 kHz), so that a polling recorder keeps up.
            sleep_until_ns(start + k * 1_000_000);
            let now = monotonic_ns();
            let mut m = MasterSample {
                header: Header::new(k, now).stamped(stage::MASTER, now + 1),
                ..MasterSample::default()
            };
            m.arms[1].q_rad[3] = 0.001 * k as f64;
            master.send(m).unwrap();
            safety
                .send(SafetySample {
                    seq: k,
                    t_ns: now,
                    ..SafetySample::default()
                })
                .unwrap();
            let mut b = CanBatch {
                header: m.header.stamped(stage::EGRESS, now + 2),
                count: 1,
                ..CanBatch::default()
            };
            b.frames[0].id = 0x80;
            tx0.send(b).unwrap();
            if k % 100 == 0 {
                command
                    .send(UserCommand {
                        seq: k,
                        t_ns: now,
                        kind: 3,
                        value: 1.0,
                        source: 9,
                    })
                    .unwrap();
                status
                    .send(ProcessStatus {
                        cycles: k,
                        t_ns: now,
                        ..ProcessStatus::default()
                    })
                    .unwrap();
            }
        }
        rec.signal(libc::SIGINT);
        rec.assert_success(Duration::from_secs(60));
    }
    let stdout = rec.stdout();

    let file = reader::read_all(&out).unwrap_or_else(|e| rec.fail(&format!("read: {e}")));
    assert!(file.end.finished(), "SIGINT must finish the file");
    let (_, meta) = file
        .metadata
        .iter()
        .find(|(n, _)| n == "microhand.recording")
        .unwrap();
    assert_eq!(meta["service_prefix"], t.prefix);
    // Every channel of the pipeline exists, published to or not.
    for topic in [
        "/master/left",
        "/feedback/right",
        "/can/mh6/rx",
        "/status/watchdog",
        "/command",
    ] {
        assert!(file.channel_id(topic).is_some(), "{topic}");
    }
    // Each published sample is in the file or counted lost (a host stall can overflow a
    // subscriber's 8 samples); the file holds what the report says.
    for topic in ["/master/left", "/master/right", "/safety", "/can/mh0/tx"] {
        let (written, received, lost) = counts(&stdout, topic);
        assert_eq!(file.on(topic).len() as u64, written, "{topic}\n{stdout}");
        assert_eq!(received, written, "{topic}: nothing dropped\n{stdout}");
        assert_eq!(received + lost, n, "{topic}: received + lost\n{stdout}");
        assert!(received > n / 2, "{topic}: {received} of {n}\n{stdout}");
    }
    assert_eq!(
        file.on("/command").len(),
        3,
        "a 64-deep queue loses no command"
    );
    assert!(!file.on("/status/master").is_empty());
    assert!(file.on("/joints/left").is_empty());
    let last = file.on("/master/right").last().copied().unwrap();
    let m: ArmMessage<MasterArm> = messages::decode(&last.data).unwrap();
    assert_eq!(
        m.header.seq, n,
        "the final drain after SIGINT keeps the newest samples"
    );
    assert_eq!(m.arm.q_rad[3], 0.001 * n as f64);

    // Export: one CSV per channel, the values in their columns.
    let csv_dir = t.path("csv");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_microhand"));
    cmd.arg("export").arg(&out).arg("--csv").arg(&csv_dir);
    let (st, so, se) = microhand_testkit::run(cmd, None, Duration::from_secs(60));
    assert!(st.success(), "export: {st}\n{so}\n{se}");
    let text = std::fs::read_to_string(csv_dir.join("master_right.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let seq_col = header.iter().position(|h| *h == "header.seq").unwrap();
    let q_col = header.iter().position(|h| *h == "arm.q_rad.3").unwrap();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(rows.len(), file.on("/master/right").len());
    let row = rows.last().unwrap();
    assert_eq!(row[seq_col], n.to_string());
    assert_eq!(row[q_col].parse::<f64>().unwrap(), 0.001 * n as f64);
    t.assert_no_ipc_left();
}

#[test]
fn record_refuses_to_overwrite_a_file() {
    let t = TestEnv::new("clirecordexists");
    let out = t.write("old.mcap", "keep me");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_microhand"));
    cmd.args(["record", "--prefix", &t.prefix, "--duration", "1", "--out"])
        .arg(&out);
    let (st, so, se) = microhand_testkit::run(cmd, None, Duration::from_secs(60));
    assert!(!st.success(), "{so}\n{se}");
    assert!(se.contains("old.mcap"), "{se}");
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "keep me");
    t.assert_no_ipc_left();
}

/// The Python `mcap` package (a reader we did not write): `$MICROHAND_MCAP_PYTHON`, set by
/// `.ci/run`, else the workspace's `target/mcap-venv`. Missing, the test fails.
fn python() -> std::path::PathBuf {
    let p = std::env::var_os("MICROHAND_MCAP_PYTHON")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
                .join("../target/mcap-venv/bin/python3")
        });
    assert!(
        p.exists(),
        "no Python with the mcap package at {} (.ci/run creates it: python3 -m venv target/mcap-venv && target/mcap-venv/bin/pip install 'mcap>=1.2,<2')",
        p.display()
    );
    p
}

const COUNT_PY: &str = r#"
import json, sys
from mcap.reader import make_reader
counts, schemas = {}, {}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        schemas[channel.topic] = schema.name
print(json.dumps({"counts": counts, "schemas": schemas}))
"#;

#[test]
fn up_record_writes_every_topic_of_the_running_pipeline() {
    let _g = microhand_testkit::pipeline_lock();
    let t = TestEnv::new("uprecord");
    let out = t.path("up.mcap");
    let cfg = t.tolerant_config();
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("up")
        .arg("--config")
        .arg(&cfg)
        .args(["--prefix", &t.prefix, "--duration", "5", "--run-dir"])
        .arg(t.path("run"))
        .arg("--record")
        .arg(&out)
        .env("RUST_LOG", "warn");
    let mut p = Proc::spawn(c, None);
    p.assert_success(Duration::from_secs(120));

    let script = t.write("count.py", COUNT_PY);
    let py = python();
    let mut cmd = Command::new(&py);
    cmd.arg(&script).arg(&out);
    let (st, stdout, stderr) = microhand_testkit::run(cmd, None, Duration::from_secs(120));
    assert!(
        st.success(),
        "{} failed ({st}):\n{stdout}\n{stderr}",
        py.display()
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let counts = &v["counts"];
    // Every chain topic per arm, at about 1 kHz for the ~4.5 s the pipeline ran after start-up
    // (a loose floor: the recorder runs at normal priority and counts what it loses).
    for side in ["left", "right"] {
        for topic in ["master", "target", "joints", "motors", "feedback"] {
            let name = format!("/{topic}/{side}");
            let n = counts[&name].as_u64().unwrap_or(0);
            assert!(n > 2000, "{name}: {n} messages in {counts}");
        }
    }
    assert!(counts["/safety"].as_u64().unwrap_or(0) > 8000, "{counts}");
    for role in [
        "master",
        "teleop",
        "slave-ik",
        "tendon",
        "can-egress",
        "watchdog",
    ] {
        let name = format!("/status/{role}");
        assert!(
            counts[&name].as_u64().unwrap_or(0) > 0,
            "{name} in {counts}"
        );
    }
    assert!(
        counts
            .as_object()
            .unwrap()
            .keys()
            .any(|k| k.starts_with("/can/") && k.ends_with("/tx")),
        "no CAN channel in {counts}"
    );
    assert_eq!(
        v["schemas"]["/master/left"],
        "microhand::MasterArmMessage::v1"
    );
    assert_eq!(v["schemas"]["/safety"], "microhand::SafetySample::v4");

    // The determinism check: the recorded inputs through the stages again, bit for bit.
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_microhand"));
    cmd.arg("replay").arg(&out).arg("--json");
    let (st, stdout, stderr) = microhand_testkit::run(cmd, None, Duration::from_secs(300));
    let report: serde_json::Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("replay --json: {e}\n{stdout}\n{stderr}"));
    assert!(st.success(), "replay: {st}\n{stdout}\n{stderr}");
    for s in report["stages"].as_array().unwrap() {
        assert_eq!(s["outcome"]["verdict"], "identical", "{s}\n{stdout}");
        assert_eq!(s["start_checked"], true, "{s}");
        let n = s["identical"].as_u64().unwrap();
        assert!(n > 2000, "{} compared {n}: {s}", s["stage"]);
    }
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_microhand"));
    cmd.arg("replay").arg(&out);
    let (st, stdout, stderr) = microhand_testkit::run(cmd, None, Duration::from_secs(300));
    assert!(st.success(), "replay: {st}\n{stdout}\n{stderr}");
    assert_eq!(stdout.trim().lines().last(), Some("identical"), "{stdout}");
    t.assert_no_ipc_left();
}

/// A recorder killed mid-run (SIGKILL: no chance to finish its file) stops nothing: the run goes
/// on without a hold or a lost permit, `up` reports the recorder's death and exits 0, and the
/// file reads back up to its last complete chunk, gap-free, with the samples of the
/// second before the kill.
#[test]
fn a_killed_recorder_leaves_its_complete_chunks_and_the_pipeline_never_holds() {
    let _g = microhand_testkit::pipeline_lock();
    let t = TestEnv::new("killrec");
    let out = t.path("killed.mcap");
    let cfg = t.tolerant_config();
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("up")
        .arg("--config")
        .arg(&cfg)
        .args(["--prefix", &t.prefix, "--duration", "12", "--run-dir"])
        .arg(t.path("run"))
        .arg("--record")
        .arg(&out)
        .env("RUST_LOG", "info");
    let started = monotonic_ns();
    let mut p = Proc::spawn(c, None);
    // The recorder starts first; the launcher logs its pid when it is ready.
    let needle = "ready process=recorder pid=";
    let end = std::time::Instant::now() + Duration::from_secs(60);
    let pid: i32 = loop {
        let err = p.stderr();
        if let Some(i) = err.find(needle) {
            let rest = &err[i + needle.len()..];
            let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
            if let Ok(pid) = digits.parse() {
                break pid;
            }
        }
        if std::time::Instant::now() > end {
            p.fail("no recorder ready line within 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let node = ipc::node(&t.prefix, "test-observer").unwrap();
    let safety =
        ipc::Reader::<SafetySample>::open_recorder(&node, &t.prefix, &ipc::SAFETY, None).unwrap();
    // Until the pipeline permits motion, then 1.5 s with the recorder, 3 s after its death.
    let end = std::time::Instant::now() + Duration::from_secs(60);
    let mut permitted = false;
    while !permitted {
        while let Ok(Some(s)) = safety.receive() {
            permitted |= s.motion_permitted == 1;
        }
        if std::time::Instant::now() > end {
            p.fail("the pipeline did not permit motion within 60 s");
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut observed = 0u64;
    let mut lost = Vec::new();
    let mut watch = |secs: f64| {
        let end = std::time::Instant::now() + Duration::from_secs_f64(secs);
        while std::time::Instant::now() < end {
            while let Ok(Some(s)) = safety.receive() {
                observed += 1;
                if s.motion_permitted != 1 || s.hold != 0 || s.estop_latched != 0 {
                    lost.push(s);
                }
            }
            std::thread::sleep(Duration::from_millis(1));
        }
    };
    watch(1.5);
    let killed_at = monotonic_ns();
    // SAFETY: kill(2) on the recorder this run started.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill {pid}");
    watch(3.0);
    drop(safety);
    drop(node);
    assert!(
        lost.is_empty(),
        "{} of {observed} safety samples without the permit around the recorder's death: {:?}\n{}",
        lost.len(),
        lost.first(),
        p.stderr()
    );
    assert!(observed > 10_000, "only {observed} safety samples observed");
    p.assert_success(Duration::from_secs(120));
    let err = p.stderr();
    assert!(
        err.contains("the recorder exited: the run goes on unrecorded"),
        "the launcher did not report the recorder's death:\n{err}"
    );
    assert!(
        p.stdout().contains("holds 0 "),
        "the run held: {}\n{err}",
        p.stdout()
    );

    let rec = reader::read_all(&out).unwrap_or_else(|e| panic!("read {}: {e}", out.display()));
    let reader::End::Truncated {
        offset, torn_bytes, ..
    } = rec.end
    else {
        panic!("a killed recording reads as finished")
    };
    let len = std::fs::metadata(&out).unwrap().len();
    assert_eq!(
        offset + torn_bytes,
        len,
        "the reader stopped before the torn tail"
    );
    for side in ["left", "right"] {
        let topic = format!("/master/{side}");
        let msgs = rec.on(&topic);
        // >= 1.5 s at 1 kHz before the kill, less at most one chunk (100 ms) not completed.
        assert!(msgs.len() > 1200, "{topic}: {} messages", msgs.len());
        for w in msgs.windows(2) {
            assert_eq!(w[1].sequence, w[0].sequence + 1, "{topic}: a gap");
        }
    }
    // Nothing after the kill: the recorded span (wall-clock publish stamps) is shorter than
    // the time from `up`'s start to the kill (the run went on for 7 s more).
    let master = rec.on("/master/left");
    let span_ns = master.last().unwrap().log_time - master.first().unwrap().log_time;
    let before_kill_ns = killed_at - started;
    assert!(
        span_ns > 1_200_000_000 && span_ns < before_kill_ns,
        "{span_ns} ns recorded, {before_kill_ns} ns from start to the kill"
    );
    t.assert_no_ipc_left();
}
