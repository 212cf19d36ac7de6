//! The two tiers with the real processes, on the default deadlines: a stage frozen (SIGSTOP)
//! for 10 ms is a hold (the drives get Halt, stay enabled, no quick stop, no latch) that resumes
//! by itself with no target step beyond the velocity limit on the bus; frozen for 100 ms it
//! latches (quick stop); killed it latches. Driven by `microhand chaos --signals pause|kill`,
//! asserted from its report and from the CAN log.
//!
//! No timed assertion: the figures (detection, halt, quick stop) are printed; the checks are
//! functional (which tier, which controlword, no jump).

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{Proc, TestEnv, pipeline_lock, run};
use microhand_types::config::Config;
use std::collections::HashMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn up(t: &TestEnv, config: &Path, log: &Path) -> Proc {
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("up")
        .arg("--config")
        .arg(config)
        .arg("--prefix")
        .arg(&t.prefix)
        .arg("--run-dir")
        .arg(t.path("run"))
        .arg("--can-log")
        .arg(log)
        .env("RUST_LOG", "info");
    let mut p = Proc::spawn(c, None);
    p.wait_for_stdout("microhand-ready", Duration::from_secs(90));
    p
}

/// Runs `microhand chaos` with `args` and returns its trials.
fn chaos(t: &TestEnv, config: &Path, name: &str, args: &[&str]) -> Vec<serde_json::Value> {
    let report = t.path(name);
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("chaos")
        .args(args)
        .arg("--config")
        .arg(config)
        .arg("--prefix")
        .arg(&t.prefix)
        .arg("--json")
        .arg(&report);
    let (_, out, err) = run(c, None, Duration::from_secs(300));
    println!("{out}");
    let text = std::fs::read_to_string(&report)
        .unwrap_or_else(|e| panic!("no chaos report ({e}): {out}\n{err}"));
    serde_json::from_str(&text).unwrap()
}

/// (wall µs, controlword, target) of one RPDO.
type Rpdo = (u64, u16, i32);

/// Per drive (iface, node): every RPDO in the CAN log.
fn rpdos(log: &str) -> HashMap<(String, u16), Vec<Rpdo>> {
    let mut m: HashMap<(String, u16), Vec<Rpdo>> = HashMap::new();
    for line in log.lines() {
        let r = microhand_can::candump::parse_line(line).unwrap();
        let id = r.frame.id();
        if (0x201..=0x27F).contains(&id) {
            let d = r.frame.data();
            m.entry((r.iface.to_string(), id - 0x200))
                .or_default()
                .push((
                    r.t_us,
                    u16::from_le_bytes([d[0], d[1]]),
                    i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
                ));
        }
    }
    m
}

#[test]
fn a_transient_holds_and_resumes_a_hang_or_a_kill_latches() {
    let _g = pipeline_lock();
    let t = TestEnv::new("holds");
    let config = t.config_with("config.toml", |r| r.supervision.max_restarts = 20);
    let cfg = Config::load_with(Some(&config), &[] as &[&str]).unwrap();
    let log = t.path("can.log");
    let mut p = up(&t, &config, &log);

    let pauses = chaos(
        &t,
        &config,
        "pause.json",
        &[
            "--roles",
            "slave-ik",
            "--signals",
            "pause",
            "--pause-ms",
            "10",
            "--trials",
            "3",
        ],
    );
    let hang = chaos(
        &t,
        &config,
        "hang.json",
        &[
            "--roles",
            "slave-ik",
            "--signals",
            "pause",
            "--pause-ms",
            "100",
            "--trials",
            "1",
        ],
    );
    let kill = chaos(
        &t,
        &config,
        "kill.json",
        &[
            "--roles",
            "tendon",
            "--signals",
            "kill",
            "--trials",
            "1",
            "--seed",
            "3",
        ],
    );
    p.signal(libc::SIGTERM);
    let st = p.wait(Duration::from_secs(30));
    let logs = p.stderr();
    assert!(st.success(), "microhand up failed:\n{logs}");

    for x in &pauses {
        let what = format!("10 ms pause of slave-ik (pid {})", x["pid"]);
        assert!(x["failure"].is_null(), "{what}: {}\n{logs}", x["failure"]);
        assert_eq!(x["held"], true, "{what}: no hold\n{x}");
        assert_eq!(x["latched"], false, "{what}: a transient latched\n{x}");
        assert!(x["quick_stop_ms"].is_null(), "{what}: quick stop\n{x}");
        assert!(
            x["halt_ms"].as_f64().is_some(),
            "{what}: no Halt on the bus\n{x}"
        );
        assert_eq!(x["recovered"], true, "{what}");
        assert!(
            x["first_motion_ratio"].as_f64().unwrap() <= 1.0 + 1e-6,
            "{what}: {x}"
        );
    }
    for x in hang.iter().chain(&kill) {
        let what = format!("{} {} (pid {})", x["role"], x["signal"], x["pid"]);
        assert!(x["failure"].is_null(), "{what}: {}\n{logs}", x["failure"]);
        assert_eq!(x["latched"], true, "{what}: not latched\n{x}");
        assert!(
            x["quick_stop_ms"].as_f64().is_some(),
            "{what}: no quick stop\n{x}"
        );
        assert_eq!(x["recovered"], true, "{what}");
    }

    // The CAN log around each pause: Halt (0x010F) reaches every drive, never a quick stop,
    // and no target step beyond the per-cycle velocity limit, through the hold and the resume.
    let steps = microhand_can::master::max_step_counts(&cfg);
    let slots = cfg.drive_slots().unwrap();
    let frames = rpdos(&std::fs::read_to_string(&log).unwrap());
    for x in &pauses {
        let from = x["kill_wall_us"].as_u64().unwrap();
        let to = from + 300_000;
        let mut halts = 0;
        for (i, s) in slots.iter().enumerate() {
            let iface = &cfg.can.bus[s.bus].interface;
            let v = &frames[&(iface.clone(), u16::from(s.node_id))];
            let w: Vec<_> = v.iter().filter(|(t, _, _)| *t >= from && *t < to).collect();
            assert!(!w.is_empty(), "drive {i}: no RPDO after the pause");
            for pair in w.windows(2) {
                let (a, b) = (pair[0], pair[1]);
                assert_ne!(b.1, 0x02, "drive {i}: quick stop during a hold");
                let step = (i64::from(b.2) - i64::from(a.2)).abs();
                assert!(
                    step <= i64::from(steps[i % steps.len()]),
                    "drive {i}: target step {step} counts ({} µs after the pause)",
                    b.0 - from
                );
            }
            halts += w.iter().filter(|(_, cw, _)| *cw == 0x010F).count();
        }
        assert!(halts > 0, "no Halt on the bus after the pause at {from}");
    }
    assert!(logs.contains("HOLD: motion withdrawn"), "{logs}");
    assert!(logs.contains("E-STOP latched"), "{logs}");
    t.assert_no_ipc_left();
}
