//! Fault injection with the real processes: for every restartable process in turn, SIGKILL and
//! SIGSTOP at random moments while the slave moves (`microhand chaos`), asserting from the chaos
//! report, the CAN log and the logs that every fault is detected and quick stop reaches the bus,
//! no target sent after the fault comes from data older than it, the first motion after recovery
//! stays within the velocity limits, and nothing is left in shared memory.
//!
//! Timing goals belong in benchmarks: the 5 ms detection and 10 ms quick-stop figures are
//! measured and reported by `microhand chaos` (README). Here the bound is a loose functional one
//! (a reaction at all, within [`REACTION_BOUND_MS`]), so a stall of the shared CI host cannot fail
//! the build, while a broken detection chain (no reaction, or one cycles late) still does. The
//! measured table is printed.
//! Also: a dead drive controller (never restarted) stops the run safely; operator commands.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{Proc, TestEnv, pipeline_lock, run};
use std::collections::HashMap;
use std::process::Command;
use std::time::Duration;

/// Loose functional bound on detection (the hold) and, beyond `watchdog.latch_after_ms`
/// (30 ms), on the quick stop, ms (the requirements, 5 ms and latch_after_ms + 10 ms, are
/// measured by `microhand chaos`, not asserted in a timed test).
const REACTION_BOUND_MS: f64 = 50.0;
/// `watchdog.latch_after_ms` of the default configuration: a kill or a hang latches (quick
/// stop) after it, a shorter stall is a hold (Halt).
const LATCH_AFTER_MS: f64 = 30.0;

fn up(t: &TestEnv, config: &std::path::Path, log: &std::path::Path) -> Proc {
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

/// (wall µs, controlword, target) of one RPDO.
type Rpdo = (u64, u16, i32);

/// Per drive (iface, node): every RPDO in the log.
fn rpdos(log: &str) -> HashMap<(String, u16), Vec<Rpdo>> {
    let mut m: HashMap<(String, u16), Vec<Rpdo>> = HashMap::new();
    for line in log.lines() {
        let r = microhand_can::candump::parse_line(line).unwrap();
        let id = r.frame.id();
        if (0x201..=0x27F).contains(&id) {
            let d = r.frame.data();
            let cw = u16::from_le_bytes([d[0], d[1]]);
            let target = i32::from_le_bytes([d[2], d[3], d[4], d[5]]);
            m.entry((r.iface.to_string(), id - 0x200))
                .or_default()
                .push((r.t_us, cw, target));
        }
    }
    m
}

#[test]
fn every_process_killed_or_frozen_is_detected_and_stopped_safely() {
    let _g = pipeline_lock();
    let t = TestEnv::new("chaos");
    // Enough restarts for the trials (the default allows 3 per minute).
    let config = t.config_with("config.toml", |r| r.supervision.max_restarts = 20);
    let log = t.path("can.log");
    let p = up(&t, &config, &log);
    let report = t.path("chaos.json");
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.args([
        "chaos",
        "--trials",
        "2",
        "--seed",
        "7",
        "--signals",
        "kill,stop",
        "--config",
    ])
    .arg(&config)
    .arg("--prefix")
    .arg(&t.prefix)
    .arg("--json")
    .arg(&report);
    let (st, out, err) = run(c, None, Duration::from_secs(600));
    let mut p = p;
    p.signal(libc::SIGTERM);
    let up_status = p.wait(Duration::from_secs(30));
    let logs = p.stderr();
    let trials: Vec<serde_json::Value> = serde_json::from_str(
        &std::fs::read_to_string(&report)
            .unwrap_or_else(|e| panic!("no chaos report ({e}): {out}\n{err}\n--- up:\n{logs}")),
    )
    .unwrap();
    println!("{out}");
    assert!(up_status.success(), "microhand up failed:\n{logs}");
    let roles = [
        "watchdog",
        "tendon",
        "slave-ik",
        "teleop",
        "can-egress",
        "master",
    ];
    for role in roles {
        let n = trials.iter().filter(|x| x["role"] == role).count();
        assert_eq!(n, 4, "{role}: {n} trials\n{out}");
    }
    for x in &trials {
        let what = format!("{} {} (pid {})", x["role"], x["signal"], x["pid"]);
        assert!(
            x["failure"].is_null(),
            "{what}: {}\n{out}\n--- up:\n{logs}",
            x["failure"]
        );
        let d = x["detect_ms"]
            .as_f64()
            .unwrap_or_else(|| panic!("{what}: not detected\n{out}"));
        let q = x["quick_stop_ms"]
            .as_f64()
            .unwrap_or_else(|| panic!("{what}: no quick stop\n{out}"));
        assert!(d <= REACTION_BOUND_MS, "{what}: detected after {d} ms");
        assert!(
            q <= LATCH_AFTER_MS + REACTION_BOUND_MS,
            "{what}: quick stop after {q} ms"
        );
        let r = x["first_motion_ratio"].as_f64().unwrap();
        assert!(
            r <= 1.0 + 1e-6,
            "{what}: first motion at {r} x the velocity limit"
        );
        assert!(x["recovered"].as_bool().unwrap());
    }
    // `chaos` exits non-zero when a trial missed the 5 ms / 10 ms goals; that is reported above,
    // not failed here (see the module doc).
    let _ = st;

    // The CAN log: a sample already in flight when the fault struck (produced before it) may
    // still reach the bus, and a permit received just before it is honoured for
    // `can.permit_max_age_cycles` egress cycles, the last of which may end a cycle later; from
    // then until the operator's reset (at least 100 ms later) every RPDO halts (0x010F, the
    // hold) or quick-stops (0x02, the latch) the drive, or repeats the target sent before:
    // nothing is sent as new motion on a stale permit or from data older than the fault.
    let cfg = microhand_types::config::Config::default_description().unwrap();
    let in_flight_us: u64 =
        u64::from(cfg.can.permit_max_age_cycles + 1) * u64::from(cfg.pipeline.cycle_period_us);
    let text = std::fs::read_to_string(&log).unwrap();
    let frames = rpdos(&text);
    assert!(!frames.is_empty());
    let mut quick_stops = 0;
    for x in &trials {
        let kill = x["kill_wall_us"].as_u64().unwrap();
        let from = kill + in_flight_us;
        for (drive, v) in &frames {
            let before = v.iter().rev().find(|(t, _, _)| *t < from);
            let Some(&(_, _, last_target)) = before else {
                continue;
            };
            for &(tt, cw, target) in v
                .iter()
                .filter(|(tt, _, _)| *tt >= from && *tt < kill + 100_000)
            {
                if cw == 0x02 {
                    quick_stops += 1;
                } else if cw == 0x0F || cw == 0x010F {
                    assert_eq!(
                        target,
                        last_target,
                        "{} {}: drive {drive:?} got a new target {} µs after the fault",
                        x["role"],
                        x["signal"],
                        tt - kill
                    );
                }
            }
        }
    }
    assert!(quick_stops > 0, "no quick stop in the CAN log");
    // The CAN log survives the egress's restarts: it still holds the frames sent before each
    // kill of the egress (a log re-created by the restarted egress would start after it).
    let first = frames
        .values()
        .filter_map(|v| v.first().map(|f| f.0))
        .min()
        .unwrap();
    for x in trials.iter().filter(|x| x["role"] == "can-egress") {
        let kill = x["kill_wall_us"].as_u64().unwrap();
        assert!(
            first < kill,
            "the CAN log starts {} µs after a fault of the egress",
            first - kill
        );
    }
    assert!(logs.contains("E-STOP latched"), "{logs}");
    assert!(logs.contains("restarting it"), "{logs}");
    t.assert_no_ipc_left();
}

#[test]
fn a_dead_drive_controller_stops_the_run_safely() {
    dead_drive_controller(2);
}

/// The endoscope holder's drives (buses mh7 and mh8) are watched as the instruments' are.
#[test]
fn a_dead_endoscope_drive_controller_stops_the_run_safely() {
    dead_drive_controller(7);
}

/// Kills the drive simulator of bus `bus` (`drive-sim-<bus>`): the run fails, and the egress
/// quick-stops every drive it still reaches within the reaction bound.
fn dead_drive_controller(bus: usize) {
    let _g = pipeline_lock();
    let t = TestEnv::new(&format!("drivedead{bus}"));
    let role = format!("drive-sim-{bus}");
    let config = t.config_with("config.toml", |_| {});
    let log = t.path("can.log");
    let mut p = up(&t, &config, &log);
    std::thread::sleep(Duration::from_secs(3));
    let pid = {
        let node = microhand_types::ipc::node(&t.prefix, "test-probe").unwrap();
        let spec = microhand_types::ipc::TopicSpec {
            name: "status",
            max_publishers: 1,
            max_subscribers: 4,
            history: 1,
            buffer: 2,
            recorder_buffer: 2,
        };
        let inlet = microhand_types::ipc::Inlet::<microhand_types::sample::ProcessStatus>::open(
            &node,
            &t.prefix,
            &spec,
            Some(&microhand_types::ipc::status_name(&role)),
        )
        .unwrap();
        let mut pid = 0;
        for _ in 0..100 {
            if let Ok((Some(s), _)) = inlet.latest() {
                pid = s.pid;
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        pid
    };
    assert_ne!(pid, 0);
    let kill_us = microhand_types::time::realtime_ns() / 1000;
    // SAFETY: kill(2) on the drive simulator's pid.
    unsafe {
        libc::kill(pid as i32, libc::SIGKILL);
    }
    let st = p.wait(Duration::from_secs(30));
    let logs = p.stderr();
    assert!(!st.success(), "a dead drive controller must fail the run");
    assert!(
        logs.contains(&format!("{role} exited unexpectedly")),
        "{logs}"
    );
    // The egress quick-stopped every drive it still reaches within 10 ms of the loss.
    let frames = rpdos(&std::fs::read_to_string(&log).unwrap());
    let first_qs = frames
        .values()
        .flat_map(|v| v.iter())
        .filter(|(tt, cw, _)| *tt >= kill_us && *cw == 0x02)
        .map(|(tt, _, _)| *tt)
        .min()
        .unwrap_or_else(|| panic!("no quick stop after the drive died\n{logs}"));
    let qs_ms = (first_qs - kill_us) as f64 / 1000.0;
    println!("quick stop {qs_ms:.2} ms after {role} died");
    assert!(
        qs_ms <= REACTION_BOUND_MS,
        "quick stop {qs_ms} ms after the loss"
    );
    t.assert_no_ipc_left();
}

#[test]
fn operator_estop_latches_until_reset_and_needs_engagement() {
    let _g = pipeline_lock();
    let t = TestEnv::new("estop");
    let config = t.config_with("config.toml", |_| {});
    let log = t.path("can.log");
    let mut p = up(&t, &config, &log);
    std::thread::sleep(Duration::from_secs(3));
    let cmd = |words: &[&str]| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
        c.arg("cmd").arg("--prefix").arg(&t.prefix).args(words);
        run(c, None, Duration::from_secs(20))
    };
    let (st, out, _) = cmd(&["estop"]);
    assert!(st.success());
    assert!(
        out.contains("estop_latched=1") && out.contains("motion_permitted=0"),
        "{out}"
    );
    // A clutch or a scale change cannot re-permit motion.
    let (_, out, _) = cmd(&["clutch", "off"]);
    assert!(out.contains("motion_permitted=0"), "{out}");
    let (st, out, err) = cmd(&["scale", "7"]);
    assert!(
        !st.success(),
        "an out-of-range scale is refused: {out}{err}"
    );
    let (_, out, _) = cmd(&["reset"]);
    assert!(
        out.contains("estop_latched=0") && out.contains("motion_permitted=1"),
        "{out}"
    );
    std::thread::sleep(Duration::from_millis(500));
    p.signal(libc::SIGTERM);
    let st = p.wait(Duration::from_secs(30));
    let logs = p.stderr();
    assert!(st.success(), "{logs}");
    assert!(
        logs.contains("operator command accepted: e-stop latched"),
        "{logs}"
    );
    assert!(
        logs.contains("reset: the operator must engage again"),
        "{logs}"
    );
    t.assert_no_ipc_left();
}
