//! `microhand experiment tracking` through the real binary: it starts the whole pipeline (washer
//! script, simulated drives) on the test's own prefix, records a short window after engagement
//! and writes the RMS table, the trajectories and the Figure 15-style plot; every RMS error must
//! be below the paper's Table 1, and nothing may be left in shared memory.

// Test harness code: a failed spawn or parse is a failed test.
#![allow(clippy::expect_used, clippy::panic, clippy::unwrap_used)]

use microhand_testkit::{Proc, TestEnv, pipeline_lock};
use std::process::Command;
use std::time::Duration;

const KEYS: [&str; 6] = [
    "theta1_deg",
    "d_mm",
    "l_mm",
    "theta4_deg",
    "theta5_deg",
    "theta6_deg",
];
const PAPER: [f64; 6] = [0.0850, 0.1350, 0.0601, 0.1986, 0.2250, 0.2968];

#[test]
fn tracking_experiment_beats_table_1_and_leaves_nothing_behind() {
    let _g = pipeline_lock();
    let t = TestEnv::new("tracking");
    let out = t.path("out");
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    // 8 s after engagement: the approach, the grasp, the lift and the carry of the washer, kept
    // short so the test stays quick (the full 20 s loop is the command's default).
    c.args([
        "experiment",
        "tracking",
        "--duration",
        "8",
        // A run stopped by a latched e-stop (a missed deadline on a loaded CI host) measures
        // nothing; the experiment repeats it and says why. Accuracy is judged on a valid run.
        "--attempts",
        "3",
        // Accuracy is what this test judges: wide watchdog deadlines (a host stall of this
        // shared VM must not stop the run); the deadlines themselves are tests/faults.rs's.
        "--config",
        t.tolerant_config().to_str().unwrap(),
        "--prefix",
        &t.prefix,
        "--out",
    ])
    .arg(&out)
    .env("RUST_LOG", "info")
    // cargo built every service binary of the package for this test; without CARGO, `up` never
    // starts a nested `cargo build` (whose feature set differs from the test's: it would rebuild
    // the world and miss the start-up timeout).
    .env_remove("CARGO");
    let mut p = Proc::spawn(c, None);
    p.assert_success(Duration::from_secs(360));
    let stdout = p.stdout();
    assert!(stdout.contains("paper Table 1"), "{stdout}");

    // rms.json: the six keys, finite, non-negative, each below the paper's.
    let rms: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("rms.json")).unwrap()).unwrap();
    let obj = rms.as_object().unwrap();
    assert_eq!(obj.len(), 6, "{rms}");
    for (k, paper) in KEYS.iter().zip(PAPER) {
        let v = obj
            .get(*k)
            .and_then(serde_json::Value::as_f64)
            .unwrap_or_else(|| panic!("{k} missing in {rms}"));
        assert!(v.is_finite() && v >= 0.0, "{k} = {v}");
        assert!(
            v < paper,
            "{k}: RMS {v} not below the paper's {paper}\n{stdout}"
        );
    }

    // The CSV: header and one row per cycle of the window.
    let csv = std::fs::read_to_string(out.join("tracking.csv")).unwrap();
    let mut lines = csv.lines();
    let header = lines.next().unwrap();
    let mut want = vec!["t_s".to_string(), "seq".to_string()];
    for k in KEYS {
        let (name, unit) = k.split_once('_').unwrap();
        want.push(format!("{name}_desired_{unit}"));
        want.push(format!("{name}_actual_{unit}"));
    }
    assert_eq!(header, want.join(","));
    let rows: Vec<&str> = lines.collect();
    assert!(rows.len() > 7_000, "only {} rows", rows.len());
    let mut last_t = f64::NEG_INFINITY;
    for r in &rows {
        let v: Vec<f64> = r.split(',').map(|x| x.parse().unwrap()).collect();
        assert_eq!(v.len(), 14);
        assert!(v.iter().all(|x| x.is_finite()));
        assert!(v[0] > last_t, "time not increasing at {r}");
        last_t = v[0];
    }
    // The arm really moved: the desired theta1 and d span more than the error many times over.
    let col = |i: usize| {
        rows.iter()
            .map(move |r| r.split(',').nth(i).unwrap().parse::<f64>().unwrap())
    };
    let span =
        |i: usize| col(i).fold(f64::NEG_INFINITY, f64::max) - col(i).fold(f64::INFINITY, f64::min);
    assert!(span(2) > 1.0, "theta1 spans only {} deg", span(2));
    assert!(span(4) > 1.0, "d spans only {} mm", span(4));

    // The SVG parses as XML, with a desired, an actual and an error curve in each of the six
    // panels.
    let svg = std::fs::read_to_string(out.join("tracking.svg")).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    assert_eq!(
        doc.descendants()
            .filter(|n| n.has_tag_name("polyline"))
            .count(),
        18
    );

    t.assert_no_ipc_left();
}
