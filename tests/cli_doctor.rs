//! `microhand doctor` through the real binary: the JSON report's structure and the consistency
//! of its figures (every cycle counted once, percentiles in order, counts that contain each
//! other, holds from the silences), a configuration built by typed values, and bad input.
//! No latency figure is asserted: this host's stalls are what the command measures.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{TestEnv, run};
use microhand_types::config::Config;
use serde_json::Value;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn microhand() -> Command {
    Command::new(env!("CARGO_BIN_EXE_microhand"))
}

/// Runs `microhand doctor --seconds 1 --json <dir>/doctor.json --prefix <test prefix>` plus
/// `extra`; checks the exit status against the report and returns (report, stdout).
fn doctor(t: &TestEnv, extra: &[&str]) -> (Value, String) {
    let json = t.path("doctor.json");
    let mut c = microhand();
    c.args(["doctor", "--seconds", "1", "--prefix", &t.prefix, "--json"])
        .arg(&json)
        .args(extra);
    let (st, out, err) = run(c, None, Duration::from_secs(60));
    let dump = format!("status {st}\nstdout:\n{out}\nstderr:\n{err}");
    let code = st.code().unwrap_or_else(|| panic!("killed: {dump}"));
    assert!(code == 0 || code == 1, "{dump}");
    let text = std::fs::read_to_string(&json).unwrap_or_else(|e| panic!("{e}: {dump}"));
    let v: Value = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{e}: {dump}"));
    let can_run = v["can_run"].as_bool().expect("can_run is a bool");
    assert_eq!(code == 0, can_run, "{dump}");
    let cpus = v["measurement"]["cpus"].as_array().unwrap();
    if cpus.iter().any(|c| c["starved"] == true) {
        assert!(!can_run, "a starved probe cannot run: {dump}");
    }
    let fails = v["verdicts"]
        .as_array()
        .unwrap()
        .iter()
        .any(|x| x["level"] == "fail");
    assert_eq!(can_run, !fails, "{dump}");
    (v, out)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

fn n(v: &Value) -> u64 {
    v.as_u64().unwrap_or_else(|| panic!("not a count: {v}"))
}

/// The figures of one CPU are consistent with `cycles` grid points of the measurement. A probe
/// starved by a busy real-time task of another process (a shared host) has its own checks.
fn check_cpu(c: &Value, cycles: u64, stage_timeout_us: f64) {
    assert_eq!(n(&c["cycles"]), cycles, "{c}");
    assert_eq!(n(&c["wakeups"]) + n(&c["skipped_cycles"]), cycles, "{c}");
    if c["starved"] == true {
        // Moved to normal scheduling a second after the end: silent for longer than that.
        assert!(f(&c["longest_silence_us"]) >= 1e6, "{c}");
        assert!(n(&c["silences_at_or_above_latch"]) >= 1, "{c}");
        if c["partial"] == true {
            return;
        }
    } else {
        assert_eq!(c["partial"], false, "{c}");
        assert!(n(&c["wakeups"]) > 0, "{c}");
    }
    let (p50, p99, p9999, max) = (
        f(&c["p50_us"]),
        f(&c["p99_us"]),
        f(&c["p99_99_us"]),
        f(&c["max_us"]),
    );
    assert!(
        0.0 <= p50 && p50 <= p99 && p99 <= p9999 && p9999 <= max,
        "{c}"
    );
    // A silence is a cycle plus the lateness of the wake-up that ends it.
    assert!(f(&c["longest_silence_us"]) >= max, "{c}");
    let late_cycle = n(&c["late_at_or_above_cycle"]);
    let late_timeout = n(&c["late_at_or_above_stage_timeout"]);
    let late_latch = n(&c["late_at_or_above_latch"]);
    assert!(
        late_cycle >= late_timeout && late_timeout >= late_latch,
        "{c}"
    );
    let sil = n(&c["silences_at_or_above_stage_timeout"]);
    assert!(
        sil >= late_timeout && sil >= n(&c["silences_at_or_above_latch"]),
        "{c}"
    );
    assert_eq!(
        sil > 0,
        f(&c["longest_silence_us"]) >= stage_timeout_us,
        "{c}"
    );
    let hist: u64 = c["histogram"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| n(&b["count"]))
        .sum();
    assert_eq!(hist, n(&c["wakeups"]), "{c}");
    // Granted or refused, never both.
    if n(&c["priority"]) > 0 {
        assert_eq!(
            c["fifo"].as_bool().unwrap(),
            c["fifo_error"].is_null(),
            "{c}"
        );
    } else {
        assert_eq!(c["fifo"], false, "{c}");
    }
}

/// The holds are made of the silences listed.
fn check_holds(m: &Value, stage_timeout_us: f64) {
    let cpus = m["cpus"].as_array().unwrap();
    let h = &m["holds"];
    let per_cpu: u64 = cpus
        .iter()
        .map(|c| n(&c["silences_at_or_above_stage_timeout"]))
        .sum();
    assert_eq!(n(&h["silences"]), per_cpu, "{m}");
    assert!(n(&h["holds"]) <= n(&h["silences"]), "{m}");
    assert_eq!(
        n(&h["holds"]) == 0,
        h["upper_95_per_min"].is_number(),
        "{m}"
    );
    let expect = n(&h["holds"]) as f64 * 60.0 / f(&m["seconds"]);
    assert!((f(&h["per_min"]) - expect).abs() < 1e-6, "{m}");
    let list = m["silences"].as_array().unwrap();
    assert_eq!(
        list.len() as u64 + n(&m["silences_dropped"]),
        n(&h["silences"])
    );
    let mut last = 0;
    for s in list {
        let (from, to) = (n(&s["from_ns"]), n(&s["to_ns"]));
        assert!(from >= last, "sorted: {m}");
        last = from;
        assert!((to - from) as f64 >= stage_timeout_us * 1e3, "{s}");
        assert!(to - from >= n(&s["late_ns"]), "{s}");
    }
}

fn keys(v: &Value) -> Vec<&str> {
    v["verdicts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x["key"].as_str().unwrap())
        .collect()
}

#[test]
fn json_report_of_the_default_configuration_is_consistent() {
    let t = TestEnv::new("doctorjson");
    let (v, out) = doctor(&t, &[]);
    let cfg = Config::default_description().unwrap();
    assert_eq!(f(&v["requested_s"]), 1.0);
    assert!(v["config_file"].is_null());
    assert_eq!(v["pipeline"]["service_prefix"], t.prefix.as_str());
    assert_eq!(n(&v["watchdog"]["stage_timeout_us"]), 3000);
    let host = &v["host"];
    assert!(!host["online_cpus"].as_array().unwrap().is_empty());
    assert!(host["preempt_rt"].is_boolean());
    // A fresh prefix: nothing of it in shared memory, and the doctor leaves nothing either.
    for k in ["prefix_nodes_alive", "prefix_nodes_dead", "prefix_services"] {
        assert_eq!(host[k], Value::Array(vec![]), "{k}");
    }
    t.assert_no_ipc_left();

    let m = &v["measurement"];
    assert_eq!(m["interrupted"], false);
    assert_eq!(f(&m["seconds"]), 1.0);
    let cpus = m["cpus"].as_array().unwrap();
    // The default: the chain on CPU 0 at its master's priority, the support on CPU 1.
    let plan: Vec<(u64, &str, u64)> = cpus
        .iter()
        .map(|c| (n(&c["cpu"]), c["role"].as_str().unwrap(), n(&c["priority"])))
        .collect();
    assert_eq!(plan, vec![(0, "chain", 55), (1, "support", 50)]);
    let cycles = 1_000_000 / u64::from(cfg.pipeline.cycle_period_us);
    for c in cpus {
        check_cpu(c, cycles, 3000.0);
    }
    check_holds(m, 3000.0);

    let k = keys(&v);
    for want in [
        "pipeline.cycle_period_us",
        "watchdog.stage_timeout_us",
        "watchdog.latch_after_ms",
        "watchdog.max_holds_per_min",
        "pipeline.realtime_priority",
        "pipeline.lock_memory",
        "pipeline.cpu_wakeup_latency_us",
        "pipeline.chain_cpus",
        "pipeline.support_cpus",
        "pipeline.service_prefix",
        "host.kernel",
        "host.steal",
        "host.dev_shm",
    ] {
        assert!(k.contains(&want), "{want} missing from {k:?}");
    }
    for x in v["verdicts"].as_array().unwrap() {
        let text = x["text"].as_str().unwrap();
        let key = x["key"].as_str().unwrap();
        if let Some(short) = key.strip_prefix("watchdog.") {
            assert!(text.starts_with(&format!("{short} = ")), "{text}");
        }
        assert!(out.contains(text), "stdout lacks {text:?}:\n{out}");
        assert!(
            ["ok", "warn", "fail"].contains(&x["level"].as_str().unwrap()),
            "{x}"
        );
    }
    let summary = v["summary"].as_str().unwrap();
    assert!(summary.contains("stage_timeout_us = 3000"), "{summary}");
    assert!(out.contains("result: this configuration can"), "{out}");
}

#[test]
fn a_configuration_built_by_values_is_measured_as_given() {
    let t = TestEnv::new("doctorvalues");
    let file = t.config_with("values.toml", |r| {
        r.pipeline.cycle_period_us = 2000;
        r.pipeline.realtime_priority = 0;
        r.pipeline.lock_memory = false;
        r.pipeline.cpu_wakeup_latency_us = -1;
        r.pipeline.chain_cpus = vec![];
        r.pipeline.support_cpus = vec![];
        r.watchdog.stage_timeout_us = 6000;
    });
    let (v, _) = doctor(&t, &["--config", file.to_str().unwrap()]);
    assert_eq!(
        v["config_file"].as_str().map(Path::new),
        Some(file.as_path())
    );
    let online = v["host"]["online_cpus"].clone();
    let m = &v["measurement"];
    let cpus = m["cpus"].as_array().unwrap();
    // Unpinned sets: every online CPU, at normal scheduling.
    let probed: Vec<Value> = cpus.iter().map(|c| c["cpu"].clone()).collect();
    assert_eq!(Value::Array(probed), online);
    for c in cpus {
        assert_eq!(c["role"], "chain-and-support", "{c}");
        assert_eq!(n(&c["priority"]), 0, "{c}");
        check_cpu(c, 500, 6000.0);
    }
    check_holds(m, 6000.0);
    assert_eq!(v["host"]["wakeup_latency_held"], false);
    let verdict = |key: &str| {
        v["verdicts"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["key"] == key)
            .unwrap_or_else(|| panic!("no {key}"))
            .clone()
    };
    let r = verdict("pipeline.realtime_priority");
    assert_eq!(r["level"], "warn");
    assert!(
        r["text"]
            .as_str()
            .unwrap()
            .contains("normal scheduling by configuration"),
        "{r}"
    );
    assert_eq!(verdict("pipeline.lock_memory")["level"], "warn");
    assert_eq!(verdict("pipeline.chain_cpus")["level"], "warn");
    assert!(
        verdict("watchdog.stage_timeout_us")["text"]
            .as_str()
            .unwrap()
            .starts_with("stage_timeout_us = 6000: "),
    );
}

#[test]
fn bad_input_is_an_error_with_status_2() {
    let t = TestEnv::new("doctorbad");
    let missing = t.path("missing.toml");
    let cases: [(Vec<&str>, &str); 5] = [
        (vec!["--seconds", "0"], "measurement time"),
        (vec!["--seconds", "nan"], "measurement time"),
        (vec!["--seconds=-1"], "measurement time"),
        (
            vec!["--config", missing.to_str().unwrap()],
            "cannot read config",
        ),
        (vec!["--prefix", "bad prefix!"], "service_prefix"),
    ];
    for (args, why) in cases {
        let mut c = microhand();
        c.arg("doctor").args(&args);
        let (st, out, err) = run(c, None, Duration::from_secs(20));
        assert_eq!(st.code(), Some(2), "{args:?}: {out} {err}");
        assert!(err.contains(why), "{args:?}: stderr {err:?}");
    }
}
