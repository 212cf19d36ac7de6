//! The run directory as the robot's black box (`microhand up`, `microhand report`): a run in
//! which every restartable process is killed once leaves, in its directory, the whole CAN log
//! (no gap longer than the egress's restart), an event line for each kill and each restart,
//! the killed processes' histograms up to their last checkpoint, every process's log, and a
//! report that names each fault; two runs with the same prefix leave two directories.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_runtime::events::{Event, Record, parse_log};
use microhand_testkit::{Proc, TestEnv, pipeline_lock, run};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// The processes `microhand up` restarts (`[supervision]` of the default configuration: every
/// role but the drive simulators).
const RESTARTABLE: [&str; 6] = [
    "watchdog",
    "tendon",
    "slave-ik",
    "teleop",
    "can-egress",
    "master",
];

/// What a SIGKILL of the egress can cost the CAN log beyond the restart itself, ms: its log
/// writer's buffer (written at 8 KiB, a few ms of the default buses' traffic, or after 50 ms
/// without a frame) dies with it, plus the new egress's first step (at most 1.5 cycles after
/// it is running) and a stall of this shared host.
const CAN_LOSS_MARGIN_MS: f64 = 60.0;

fn up(t: &TestEnv, config: &Path, base: &Path, extra: &[&str]) -> Proc {
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("up")
        .arg("--config")
        .arg(config)
        .arg("--prefix")
        .arg(&t.prefix)
        .arg("--run-base")
        .arg(base)
        .args(extra)
        .env("RUST_LOG", "info");
    Proc::spawn(c, None)
}

fn events(dir: &Path) -> Vec<Record> {
    let (ok, bad) = parse_log(&std::fs::read_to_string(dir.join("events.jsonl")).unwrap());
    assert!(bad.is_empty(), "unreadable event lines: {bad:?}");
    ok
}

fn step_count(path: &Path, role: &str) -> (u64, u64) {
    let dump = microhand_latency::Dump::read(path).unwrap();
    let set = dump.decode(path).unwrap();
    let n = set.get(&format!("step.{role}")).map_or(0, |h| h.hist.len());
    let wall_us = set
        .counters
        .get(&format!("wall_us.{role}"))
        .copied()
        .unwrap_or(0);
    (n, wall_us)
}

#[test]
fn a_run_with_every_restartable_process_killed_keeps_its_black_box() {
    let _g = pipeline_lock();
    let t = TestEnv::new("blackbox");
    let config = t.config_with("config.toml", |_| {});
    let base = t.path("runs");
    let mut p = up(&t, &config, &base, &["--host-check-s", "0"]);
    p.wait_for_stdout("microhand-ready", Duration::from_secs(90));
    let dir = std::fs::canonicalize(base.join("latest")).unwrap();
    // Each process's first checkpoint (10 s after its start): the kills below come after it.
    let end = Instant::now() + Duration::from_secs(60);
    while !RESTARTABLE
        .iter()
        .all(|r| dir.join(format!("latency/{r}.hist.json")).exists())
    {
        if Instant::now() > end {
            p.fail("no latency checkpoint within 60 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let report = t.path("chaos.json");
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.args(["chaos", "--trials", "1", "--seed", "5", "--signals", "kill"])
        .arg("--config")
        .arg(&config)
        .arg("--prefix")
        .arg(&t.prefix)
        .arg("--json")
        .arg(&report);
    let (_, chaos_out, chaos_err) = run(c, None, Duration::from_secs(600));
    p.signal(libc::SIGTERM);
    let st = p.wait(Duration::from_secs(60));
    let trials: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap_or_else(|e| {
            p.fail(&format!("no chaos report ({e}): {chaos_out}\n{chaos_err}"))
        }))
        .unwrap();
    if !st.success() {
        p.fail("microhand up failed");
    }
    let ev = events(&dir);
    let dump = || {
        format!(
            "--- chaos:\n{chaos_out}\n--- events:\n{}",
            std::fs::read_to_string(dir.join("events.jsonl")).unwrap_or_default()
        )
    };

    for role in RESTARTABLE {
        let trial = trials
            .iter()
            .find(|x| x["role"] == role)
            .unwrap_or_else(|| panic!("no trial of {role}\n{}", dump()));
        let pid = trial["pid"].as_u64().unwrap() as u32;
        // An event line for the kill (with the signal) and for the restart.
        assert!(
            ev.iter().any(|r| matches!(&r.event, Event::ProcessDied { process, pid: p, signal: Some(9), restarting: true, of_incarnation: 1, .. } if process == role && *p == pid)),
            "no death of {role} (pid {pid}) in the events\n{}",
            dump()
        );
        assert!(
            ev.iter().any(|r| matches!(&r.event, Event::ProcessRestarted { process, new_incarnation: 2, .. } if process == role)),
            "no restart of {role}\n{}",
            dump()
        );
        let started = |inc: u32| {
            ev.iter()
                .find(|r| {
                    r.role == role
                        && r.incarnation == inc
                        && matches!(r.event, Event::Started { .. })
                })
                .unwrap_or_else(|| panic!("{role} #{inc} did not record its start\n{}", dump()))
                .ts_ns
        };
        let (t1, t2) = (started(1), started(2));
        // The killed incarnation's histograms, up to its last checkpoint: whole files (they
        // decode), covering the run until less than one interval before the kill.
        let kill_ns = trial["kill_wall_us"].as_u64().unwrap() * 1000;
        let (steps, wall_us) = step_count(&dir.join(format!("latency/{role}.hist.json")), role);
        assert!(steps > 0, "{role}: empty checkpoint");
        let covered_until = t1 + wall_us * 1000;
        let lost_s = (kill_ns as f64 - covered_until as f64) / 1e9;
        assert!(
            (-1.0..=11.0).contains(&lost_s),
            "{role}: the checkpoint ends {lost_s:.1} s before the kill (interval 10 s)"
        );
        // The restarted incarnation wrote its own files at the clean stop.
        let (steps2, _) = step_count(&dir.join(format!("latency/{role}.2.hist.json")), role);
        assert!(steps2 > 0, "{role} #2: no histograms");
        // Each incarnation's log, plain text.
        for inc in [1, 2] {
            let log = std::fs::read_to_string(dir.join(format!("logs/{role}.{inc}.log")))
                .unwrap_or_else(|e| panic!("{role} #{inc} log: {e}"));
            assert!(log.contains("running"), "{role} #{inc} log:\n{log}");
            assert!(!log.contains('\u{1b}'), "colour codes in the {role} log");
        }
        if role == "can-egress" {
            // The CAN log: appended by both incarnations, no gap longer than the restart (from
            // the kill to the new egress running) plus what a kill can cost (see the constant).
            let restart_ms = (t2 - kill_ns) as f64 / 1e6;
            let text = std::fs::read_to_string(dir.join("can.log")).unwrap();
            let mut ts: Vec<u64> = text
                .lines()
                .map(|l| microhand_can::candump::parse_line(l).unwrap().t_us)
                .collect();
            ts.sort_unstable();
            let (first, last) = (ts[0] * 1000, *ts.last().unwrap() * 1000);
            assert!(first < kill_ns && last > t2, "the log spans the kill");
            let longest_ms = ts.windows(2).map(|w| w[1] - w[0]).max().unwrap() as f64 / 1000.0;
            println!(
                "CAN log: {} frames, longest gap {longest_ms:.1} ms, egress restart {restart_ms:.1} ms",
                ts.len()
            );
            assert!(
                longest_ms <= restart_ms + CAN_LOSS_MARGIN_MS,
                "CAN log gap {longest_ms:.1} ms > restart {restart_ms:.1} ms + {CAN_LOSS_MARGIN_MS} ms"
            );
        }
    }

    // The report names each fault, in text and JSON.
    let report_of = |args: &[&str]| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
        c.arg("report").arg(&dir).args(args);
        let (st, out, err) = run(c, None, Duration::from_secs(120));
        assert!(st.success(), "report {args:?}: {err}");
        out
    };
    let text = report_of(&[]);
    println!("{text}");
    let json: serde_json::Value = serde_json::from_str(&report_of(&["--json"])).unwrap();
    for role in RESTARTABLE {
        let pid = trials.iter().find(|x| x["role"] == role).unwrap()["pid"].clone();
        assert!(
            text.contains(&format!(
                "{role} #1 (pid {pid}) killed by SIGKILL; restarted as #2"
            )),
            "{role} not in the report:\n{text}"
        );
        assert!(
            json["faults"]
                .as_array()
                .unwrap()
                .iter()
                .any(|f| f["process"] == role
                    && f["signal"] == 9
                    && f["restarted_as"] == 2
                    && f["pid"] == pid),
            "{role} not in the JSON report"
        );
    }
    assert_eq!(json["ended"], true);
    assert!(
        !json["latches"].as_array().unwrap().is_empty(),
        "kills latch"
    );
    assert!(
        json["latency"]
            .as_array()
            .unwrap()
            .iter()
            .any(|h| h["name"] == "e2e.acquire_to_egress")
    );
    assert!(json["can"]["frames"].as_u64().unwrap() > 1000);
    let page = report_of(&["--html"]);
    assert!(page.contains("<svg") && page.contains("can-egress"));
    t.assert_no_ipc_left();
}

#[test]
fn two_runs_with_the_same_prefix_leave_two_directories() {
    let _g = pipeline_lock();
    let t = TestEnv::new("tworuns");
    let config = t.config_with("config.toml", |_| {});
    let base = t.path("runs");
    let mut pids = Vec::new();
    for _ in 0..2 {
        let mut p = up(
            &t,
            &config,
            &base,
            &["--host-check-s", "0", "--duration", "0.5"],
        );
        p.assert_success(Duration::from_secs(120));
        pids.push(p.pid());
    }
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(&base)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap() != "latest")
        .collect();
    dirs.sort();
    assert_eq!(dirs.len(), 2, "{dirs:?}");
    for d in &dirs {
        let name = d.file_name().unwrap().to_str().unwrap();
        assert!(name.starts_with(&format!("{}-", t.prefix)), "{name}");
        assert!(d.join("config.toml").exists() && d.join("can.log").exists());
    }
    let launcher = |d: &Path| {
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(d.join("run.json")).unwrap()).unwrap();
        v["launcher_pid"].as_u64().unwrap() as u32
    };
    let latest = std::fs::canonicalize(base.join("latest")).unwrap();
    assert_eq!(launcher(&latest), pids[1], "latest is the second run");
    let first = dirs.iter().find(|d| launcher(d) == pids[0]).unwrap();
    assert_ne!(std::fs::canonicalize(first).unwrap(), latest);
    t.assert_no_ipc_left();
}
