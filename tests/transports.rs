//! The same stages through every transport compute the same thing: the synthetic washer script,
//! run by `microhand up` over iceoryx2 (one process per stage), Unix datagram sockets (one
//! process per stage) and the in-process transport (every stage in one thread), sends the same
//! CAN target sequence to the drives, sample for sample.
//!
//! How it is compared: the CAN log of each run is cut into egress steps (one SYNC per bus per
//! step), each step gives the vector of the 14 drives' RPDO targets, and runs of identical
//! vectors collapse to one (the drives hold still, or the egress stepped without a new command).
//! Two runs can differ only where the transport's timing differs: a command coalesced after a
//! late burst (its vector is skipped), a quick stop and re-enable after a late command (a
//! re-enable vector at the actual position). So the vectors common to two runs must come in the
//! same order in both, and most vectors of the shorter run must be common.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{Proc, TestEnv, pipeline_lock};
use microhand_types::config::Config;
use microhand_types::sample::DRIVES;
use std::collections::HashSet;
use std::process::Command;
use std::time::Duration;

/// The distinct drive-target vectors of a CAN log, in order (None: no RPDO for that drive yet).
fn target_vectors(cfg: &Config, log: &str) -> Vec<[Option<i32>; DRIVES]> {
    let slots = cfg.drive_slots().unwrap();
    let buses = cfg.can.bus.len();
    // Per bus, the steps seen so far (a SYNC closes a step).
    let mut steps: Vec<Vec<[Option<i32>; DRIVES]>> = vec![Vec::new(); buses];
    let mut open: Vec<[Option<i32>; DRIVES]> = vec![[None; DRIVES]; buses];
    for line in log.lines() {
        let rec = microhand_can::candump::parse_line(line).unwrap();
        let Some(bus) = cfg.can.bus.iter().position(|b| b.interface == rec.iface) else {
            continue;
        };
        let id = rec.frame.id();
        if id == 0x080 {
            steps[bus].push(open[bus]);
            open[bus] = [None; DRIVES];
        } else if (0x201..=0x27F).contains(&id) {
            let node = (id - 0x200) as u8;
            let d = rec.frame.data();
            let target = i32::from_le_bytes([d[2], d[3], d[4], d[5]]);
            if let Some(drive) = slots.iter().position(|s| s.bus == bus && s.node_id == node) {
                open[bus][drive] = Some(target);
            }
        }
    }
    let n = steps.iter().map(Vec::len).min().unwrap_or(0);
    let mut out: Vec<[Option<i32>; DRIVES]> = Vec::new();
    for i in 0..n {
        let mut v = [None; DRIVES];
        for b in 0..buses {
            for (k, t) in steps[b][i].iter().enumerate() {
                if t.is_some() {
                    v[k] = *t;
                }
            }
        }
        if v.iter().any(Option::is_some) && out.last() != Some(&v) {
            out.push(v);
        }
    }
    out
}

fn run(t: &TestEnv, transport: &str, cfg_path: &std::path::Path) -> String {
    let log = t.path(&format!("can-{transport}.log"));
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("up")
        .arg("--config")
        .arg(cfg_path)
        .arg("--prefix")
        .arg(format!("{}{}", t.prefix, &transport[..1]))
        .arg("--run-dir")
        .arg(t.path(&format!("run-{transport}")))
        .args(["--transport", transport, "--duration", "6", "--can-log"])
        .arg(&log)
        .env("RUST_LOG", "warn");
    let mut p = Proc::spawn(c, None);
    p.assert_success(Duration::from_secs(120));
    std::fs::read_to_string(&log).unwrap()
}

#[test]
fn every_transport_sends_the_same_can_targets() {
    let _g = pipeline_lock();
    let t = TestEnv::new("transports");
    let cfg_path = t.tolerant_config();
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let runs: Vec<(&str, Vec<[Option<i32>; DRIVES]>)> = ["iceoryx2", "sockets", "local"]
        .into_iter()
        .map(|tr| (tr, target_vectors(&cfg, &run(&t, tr, &cfg_path))))
        .collect();
    for (name, v) in &runs {
        // The washer script engages at 1 s: about 5 s of motion in a 6 s run.
        assert!(
            v.len() > 3_000,
            "{name}: only {} distinct target vectors",
            v.len()
        );
    }
    let (a_name, a) = &runs[0];
    for (b_name, b) in &runs[1..] {
        let in_a: HashSet<&[Option<i32>; DRIVES]> = a.iter().collect();
        let in_b: HashSet<&[Option<i32>; DRIVES]> = b.iter().collect();
        let common_a: Vec<_> = a.iter().filter(|v| in_b.contains(v)).collect();
        let common_b: Vec<_> = b.iter().filter(|v| in_a.contains(v)).collect();
        assert_eq!(
            common_a, common_b,
            "{a_name} and {b_name} send the common target vectors in another order"
        );
        let shorter = a.len().min(b.len());
        assert!(
            common_a.len() as f64 >= 0.9 * shorter as f64,
            "{a_name} vs {b_name}: only {} of {shorter} target vectors in common",
            common_a.len()
        );
    }
    t.assert_no_ipc_left();
}
