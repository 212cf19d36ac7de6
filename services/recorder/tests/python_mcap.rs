//! A recording read by the Python `mcap` package, a reader we did not write: channels, schemas,
//! message counts and one decoded message's fields.
//!
//! The interpreter: `$MICROHAND_MCAP_PYTHON` (set by `.ci/run`, which creates the virtualenv),
//! else `target/mcap-venv/bin/python3` of the workspace. Without either, or without the `mcap`
//! package in it, the test FAILS with the command that sets it up: it never passes silently.

// Test helpers report failures by panicking.
#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

use microhand_recorder::synthetic::{PERIOD_NS, Synthetic};
use microhand_recorder::writer::{self, WriterOptions};
use microhand_testkit::TestEnv;
use microhand_types::sample::stage;
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

const SETUP: &str = "python3 -m venv target/mcap-venv && target/mcap-venv/bin/pip install 'mcap>=1.2,<2' (what .ci/run does), or set MICROHAND_MCAP_PYTHON to a Python with the mcap package";

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("MICROHAND_MCAP_PYTHON") {
        let p = PathBuf::from(p);
        assert!(
            p.exists(),
            "MICROHAND_MCAP_PYTHON={} does not exist; {SETUP}",
            p.display()
        );
        return p;
    }
    let fallback =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/mcap-venv/bin/python3");
    assert!(
        fallback.exists(),
        "no Python with the mcap package: {} is missing; {SETUP}",
        fallback.display()
    );
    fallback
}

const SCRIPT: &str = r#"
import json, sys
from mcap.reader import make_reader

out = {"channels": {}, "counts": {}, "first": {}}
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    summary = reader.get_summary()
    for ch in summary.channels.values():
        sc = summary.schemas[ch.schema_id]
        out["channels"][ch.topic] = {
            "schema": sc.name,
            "schema_encoding": sc.encoding,
            "message_encoding": ch.message_encoding,
            "title": json.loads(sc.data)["title"],
        }
    out["statistics_messages"] = summary.statistics.message_count
    out["statistics_chunks"] = summary.statistics.chunk_count
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        out["counts"][channel.topic] = out["counts"].get(channel.topic, 0) + 1
        if channel.topic not in out["first"]:
            out["first"][channel.topic] = {
                "log_time": message.log_time,
                "publish_time": message.publish_time,
                "sequence": message.sequence,
                "data": json.loads(message.data),
            }
print(json.dumps(out))
"#;

#[test]
fn the_python_mcap_package_reads_a_recording() {
    let py = python();
    let t = TestEnv::new("pymcap");
    let path = t.path("py.mcap");
    let syn = Synthetic::default_pipeline();
    let offset = 1_750_000_000_000_000_000i64;
    let opts = WriterOptions {
        clock_offset_ns: offset,
        ..WriterOptions::default()
    };
    let (mut p, h) = writer::start(&path, syn.sources(), &opts, &[]).unwrap();
    let mut batch = Vec::new();
    let mut first_master = None;
    for k in 0..250u64 {
        let t0 = 2_000_000_000 + k * PERIOD_NS;
        batch.clear();
        syn.cycle(k, t0, &mut batch);
        for (src, s) in batch.drain(..) {
            if let (None, microhand_recorder::messages::Sample::Master(m)) = (&first_master, &s) {
                first_master = Some(*m);
            }
            p.push_wait(src, t0 + 300_000, s).unwrap();
        }
    }
    let report = h.finish(p).unwrap();
    let script = t.write("read.py", SCRIPT);
    let mut cmd = Command::new(&py);
    cmd.arg(&script).arg(&path);
    let (st, stdout, stderr) = microhand_testkit::run(cmd, None, Duration::from_secs(120));
    assert!(
        st.success(),
        "{} failed ({st}); {SETUP}\n--- stdout:\n{stdout}\n--- stderr:\n{stderr}",
        py.display()
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("bad output {e}: {stdout}\n{stderr}"));

    // Channels and schemas.
    let want: Vec<String> = syn
        .sources()
        .iter()
        .flat_map(|s| s.channel_topics())
        .collect();
    let channels = v["channels"].as_object().unwrap();
    assert_eq!(channels.len(), want.len());
    for s in syn.sources() {
        for topic in s.channel_topics() {
            let c = &channels[&topic];
            assert_eq!(c["schema"], s.kind.schema_name(), "{topic}");
            assert_eq!(c["title"], s.kind.schema_name(), "{topic}");
            assert_eq!(c["schema_encoding"], "jsonschema");
            assert_eq!(c["message_encoding"], "json");
        }
    }
    // Message counts, per channel and in the summary's statistics.
    assert_eq!(v["statistics_messages"], report.messages);
    assert_eq!(v["statistics_chunks"], report.chunks);
    for s in &report.sources {
        for (topic, n) in &s.written {
            let got = v["counts"].get(topic).and_then(|c| c.as_u64()).unwrap_or(0);
            assert_eq!(got, *n, "{topic}");
        }
    }
    assert_eq!(v["counts"]["/master/left"], 250);
    assert_eq!(v["counts"]["/safety"], 1000);
    // One decoded message, field by field.
    let m = first_master.unwrap();
    let first = &v["first"]["/master/right"];
    assert_eq!(first["sequence"], 1);
    assert_eq!(
        first["log_time"].as_u64().unwrap(),
        (i128::from(m.header.t_stage_ns[stage::MASTER]) + i128::from(offset)) as u64
    );
    assert_eq!(
        first["publish_time"].as_u64().unwrap(),
        (i128::from(m.header.t_acquire_ns + 300_000) + i128::from(offset)) as u64
    );
    let d = &first["data"];
    assert_eq!(d["header"]["seq"], m.header.seq);
    assert_eq!(d["header"]["t_acquire_ns"], m.header.t_acquire_ns);
    for i in 0..6 {
        assert_eq!(d["arm"]["q_rad"][i].as_f64().unwrap(), m.arms[1].q_rad[i]);
    }
    assert_eq!(
        d["arm"]["pose"]["r"][4].as_f64().unwrap(),
        m.arms[1].pose.r[4]
    );
    assert_eq!(d["arm"]["flags"], m.arms[1].flags);
    let can = &v["first"]["/can/mh3/tx"]["data"];
    assert_eq!(can["bus"], 3);
    assert_eq!(can["count"], 3);
    assert_eq!(can["frames"].as_array().unwrap().len(), 3);
}
