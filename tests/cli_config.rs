//! `microhand config show` and `microhand config check` through the built binary.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{TestEnv, run};
use std::process::Command;
use std::time::Duration;

fn microhand() -> Command {
    Command::new(env!("CARGO_BIN_EXE_microhand"))
}

const DEFAULT: &str = include_str!("../config/microhand-a.toml");

#[test]
fn show_prints_the_paper_symbols_in_si() {
    let mut c = microhand();
    c.args(["config", "show"]);
    let (st, out, err) = run(c, None, Duration::from_secs(20));
    assert!(st.success(), "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for k in ["l1", "l2", "l3"] {
        assert!(v["master"][k].is_f64(), "master.{k}");
    }
    for k in ["b", "l4", "l5", "a"] {
        assert!(v["slave"][k].is_f64(), "slave.{k}");
    }
    assert_eq!(v["tendon"]["r"].as_array().unwrap().len(), 9);
    assert_eq!(v["tendon"]["rm"].as_array().unwrap().len(), 4);
    assert_eq!(v["tendon"]["n"].as_array().unwrap().len(), 4);
    assert_eq!(v["limits"]["q_min"].as_array().unwrap().len(), 6);
    assert!((v["limits"]["grip_max"].as_f64().unwrap() - 80f64.to_radians()).abs() < 1e-4);
}

#[test]
fn check_accepts_the_default_and_names_what_is_wrong() {
    let t = TestEnv::new("check");
    let good = t.write("good.toml", DEFAULT);
    let mut c = microhand();
    c.args(["config", "check"]).arg(&good);
    let (st, out, _) = run(c, None, Duration::from_secs(20));
    assert!(st.success(), "{out}");
    assert!(out.contains("ok"));

    let cases = [
        (
            "unknown.toml",
            DEFAULT.replace("l5_m = 0.010", "l5_m = 0.010\nl6_m = 0.02"),
            "l6_m",
        ),
        ("missing.toml", DEFAULT.replace("a_m = 0.06", ""), "a_m"),
        (
            "type.toml",
            DEFAULT.replace("l4_m = 0.12", "l4_m = \"long\""),
            "l4_m",
        ),
        (
            "negative.toml",
            DEFAULT.replace("l4_m = 0.12", "l4_m = -0.12"),
            "slave.l4_m",
        ),
        (
            "minmax.toml",
            DEFAULT.replace("grip_max_rad = 1.3963", "grip_max_rad = -1.0"),
            "limits.grip_max_rad",
        ),
        (
            "busload.toml",
            DEFAULT
                .replace(
                    "drives = [\"left.theta1\", \"left.d\"]",
                    "drives = [\"left.theta1\", \"left.d\", \"left.l\"]",
                )
                .replace(
                    "drives = [\"left.l\", \"left.m1\"]",
                    "drives = [\"left.m1\"]",
                ),
            "74.5",
        ),
    ];
    for (name, text, want) in cases {
        assert_ne!(text, DEFAULT, "{name}: the edit did not apply");
        let p = t.write(name, &text);
        let mut c = microhand();
        c.args(["config", "check"]).arg(&p);
        let (st, out, err) = run(c, None, Duration::from_secs(20));
        assert_eq!(st.code(), Some(1), "{name}: {out}{err}");
        assert!(out.contains(want), "{name}: expected {want:?} in {out:?}");
    }
}
