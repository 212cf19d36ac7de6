//! `microhand stability` through the real binary: the JSON keys, the delay margin, an override
//! that the criterion must reject, and the transparency table (paper eqs. 28-37).

// The helpers below are test harness code: a failed spawn or parse is a failed test.
#![allow(clippy::expect_used, clippy::panic, clippy::unwrap_used)]

use serde_json::Value;
use std::process::{Command, Output};

fn microhand(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_microhand"))
        .arg("stability")
        .args(args)
        .output()
        .expect("run microhand stability")
}

/// Runs with `--json` and parses stdout; the exit status (0 stable, 1 not) is checked too.
fn json(args: &[&str]) -> Value {
    let mut all = args.to_vec();
    all.push("--json");
    let out = microhand(&all);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let v: Value = serde_json::from_str(stdout.trim()).unwrap_or_else(|e| {
        panic!(
            "not JSON ({e}): stdout {stdout:?}, stderr {:?}",
            String::from_utf8_lossy(&out.stderr)
        )
    });
    let stable = v["stable"].as_bool().expect("stable is a bool");
    assert_eq!(out.status.code(), Some(if stable { 0 } else { 1 }), "{v}");
    v
}

#[test]
fn json_report_has_the_verdict_keys() {
    let v = json(&[]);
    assert!(v["stable"].is_boolean());
    assert!(v["margin"].is_number());
    assert!(v.get("worst_omega_rad_s").is_some());
    // The defaults' verdict is whatever the criterion says; the keys must be consistent.
    if v["stable"] == Value::Bool(true) {
        assert!(v["margin"].as_f64().unwrap() > 0.0);
        assert!(v["failed_condition"].is_null());
    } else {
        assert!(v["margin"].as_f64().unwrap() <= 0.0);
        assert!(v["failed_condition"].is_string());
    }
    assert!(v["eq34"]["corrected_max_deviation"].as_f64().unwrap() < 1e-9);
}

#[test]
fn without_force_feedback_the_loop_is_stable() {
    let v = json(&["--kf", "0"]);
    assert_eq!(v["stable"], Value::Bool(true));
    assert!((v["margin"].as_f64().unwrap() - 1.0).abs() < 1e-9);
}

#[test]
fn max_delay_is_reported() {
    let v = json(&["--max-delay", "--kf", "0.005"]);
    assert_eq!(v["stable"], Value::Bool(true));
    let t = v["max_delay_s"].as_f64().expect("max_delay_s is a number");
    assert!(t > v["parameters"]["T"].as_f64().unwrap(), "{v}");
    // Just above the delay margin the same command rejects the loop.
    let half = format!("{}", t * 1.01 / 2.0);
    let above = json(&["--kf", "0.005", "--t1", &half, "--t2", &half]);
    assert_eq!(above["stable"], Value::Bool(false), "{above}");
    // Default parameters: the key is there even when no delay is stable.
    let v = json(&["--max-delay"]);
    assert!(v.get("max_delay_s").is_some());
}

#[test]
fn long_delay_and_low_damping_is_rejected() {
    let v = json(&["--t1", "0.05", "--t2", "0.05", "--bm", "0.1"]);
    assert_eq!(v["stable"], Value::Bool(false));
    assert!(v["margin"].as_f64().unwrap() < 0.0);
}

#[test]
fn transparency_table_is_printed() {
    let out = microhand(&["--transparency", "--kf", "0.005"]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{text}");
    assert!(text.contains("ABSOLUTELY STABLE"), "{text}");
    assert!(
        text.contains("free |Zh|") && text.contains("hard |Zh|"),
        "{text}"
    );
    // One row per frequency, 0.1 .. 1e4 rad/s.
    let rows = text
        .lines()
        .filter(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            f.len() == 5 && f.iter().all(|x| x.parse::<f64>().is_ok())
        })
        .count();
    assert_eq!(rows, 11, "{text}");
    let v = json(&["--transparency", "--kf", "0.005"]);
    let rows = v["transparency"].as_array().expect("transparency rows");
    assert_eq!(rows.len(), 11);
    assert!(
        rows[0]["hard_magnitude"].as_f64().unwrap() > rows[0]["free_magnitude"].as_f64().unwrap()
    );
}

#[test]
fn invalid_override_fails_cleanly() {
    let out = microhand(&["--mm=-1", "--json"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("Mm"));
}
