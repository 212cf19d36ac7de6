//! A recording whose writer process is SIGKILLed mid-run reads back up to its last complete
//! chunk: the child writes a paced synthetic pipeline (`microhand-recorder-synth --paced`),
//! prints its progress after every chunk, and is killed after the fifth.

// Test helpers report failures by panicking.
#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

use microhand_recorder::messages::Kind;
use microhand_recorder::reader::{self, End};
use microhand_testkit::{Proc, TestEnv};
use std::process::Command;
use std::time::Duration;

/// The last `chunks N messages M` line printed.
fn last_progress(stdout: &str) -> (u64, u64) {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with("chunks "))
        .unwrap_or_else(|| panic!("no progress line in {stdout:?}"));
    let w: Vec<&str> = line.split_whitespace().collect();
    (w[1].parse().unwrap(), w[3].parse().unwrap())
}

#[test]
fn a_sigkilled_writer_leaves_every_complete_chunk_readable() {
    let t = TestEnv::new("sigkill");
    let path = t.path("killed.mcap");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_microhand-recorder-synth"));
    cmd.arg("--out")
        .arg(&path)
        .args(["--paced", "--seconds", "300"]);
    let mut child = Proc::spawn(cmd, None);
    child.wait_for_stdout("chunks 6 ", Duration::from_secs(120));
    child.signal(libc::SIGKILL);
    let st = child.wait(Duration::from_secs(30));
    assert!(!st.success(), "the writer was not killed: {st}");
    let (chunks, messages) = last_progress(&child.stdout());
    assert!(chunks >= 6);

    let rec = reader::read_all(&path).unwrap_or_else(|e| child.fail(&format!("read: {e}")));
    // Never finished; everything it had reported complete is there (the first chunk holds
    // the schemas and channels, written before any message).
    let End::Truncated {
        offset, torn_bytes, ..
    } = rec.end
    else {
        child.fail("a killed recording reads as finished")
    };
    let len = std::fs::metadata(&path).unwrap().len();
    assert_eq!(offset + torn_bytes, len);
    let data_chunks = rec.chunks.iter().filter(|c| c.messages > 0).count() as u64;
    assert!(data_chunks >= chunks - 1, "{data_chunks} < {chunks} - 1");
    assert!(
        rec.messages.len() as u64 >= messages,
        "{} messages read, {messages} reported complete before the kill",
        rec.messages.len()
    );
    // Every channel is defined; every message decodes and validates against its schema; each
    // sequence-tracked channel is gap-free (nothing inside the complete chunks is missing).
    // 5 per-arm kinds x 2, safety and command, 9 buses x 2 directions, 15 processes.
    assert_eq!(rec.channels.len(), 10 + 2 + 18 + 15);
    for c in rec.channels.values() {
        let schema = c.schema.as_ref().unwrap();
        let schema: serde_json::Value = serde_json::from_slice(&schema.data).unwrap();
        let v = jsonschema::validator_for(&schema).unwrap();
        let msgs = rec.on(&c.topic);
        for m in &msgs {
            let inst: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
            assert!(v.is_valid(&inst), "{}: {inst}", c.topic);
        }
        let tracked = !c.topic.starts_with("/status/") && c.topic != "/command";
        if tracked && !msgs.is_empty() {
            for w in msgs.windows(2) {
                assert_eq!(w[1].sequence, w[0].sequence + 1, "{}", c.topic);
            }
            assert_eq!(msgs[0].sequence, 1, "{}", c.topic);
        }
    }
    assert!(!rec.on("/master/left").is_empty());
    assert_eq!(
        rec.channels
            .values()
            .filter(|c| c.schema.as_ref().unwrap().name == Kind::CanTx.schema_name())
            .count(),
        18
    );
}
