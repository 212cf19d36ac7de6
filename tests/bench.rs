//! `microhand bench` runs and writes well-formed files. Not a timed test: the figures depend on
//! the machine; only the structure is checked (hgrm parse, JSON keys, SVG is XML).

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{Proc, TestEnv, pipeline_lock};
use std::process::Command;
use std::time::Duration;

#[test]
fn a_short_bench_writes_its_report() {
    let _g = pipeline_lock();
    let t = TestEnv::new("bench");
    let out = t.path("out");
    let json = t.path("result.json");
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("bench")
        .args(["--duration", "2", "--segments", "2", "--prefix"])
        .arg(&t.prefix)
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .env("RUST_LOG", "warn");
    let mut p = Proc::spawn(c, None);
    p.assert_success(Duration::from_secs(180));
    let stdout = p.stdout();
    for want in [
        "p99.99",
        "iceoryx2",
        "sockets",
        "local",
        "ratio",
        "deadline misses",
        "% CPU",
    ] {
        assert!(
            stdout.contains(want),
            "{want:?} missing in the report:\n{stdout}"
        );
    }

    // JSON: all three transports with the required keys.
    let text = std::fs::read_to_string(&json).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    for transport in ["iceoryx2", "sockets", "local"] {
        let t = &v[transport];
        for k in ["p50_us", "p99_us", "p9999_us", "max_us"] {
            let x = t["e2e"][k]
                .as_f64()
                .unwrap_or_else(|| panic!("{transport}.e2e.{k} in {text}"));
            assert!(x > 0.0 && x < 10_000_000.0, "{transport}.e2e.{k} = {x}");
        }
        for k in ["deadline_misses", "lost", "cycles"] {
            assert!(t[k].is_u64(), "{transport}.{k} in {text}");
        }
        assert!(
            t["cycles"].as_u64().unwrap() > 500,
            "{transport}: too few cycles in {text}"
        );
        assert!(t["e2e"]["p50_us"].as_f64() <= t["e2e"]["p99_us"].as_f64());
    }
    assert_eq!(
        std::fs::read_to_string(out.join("bench.json")).unwrap(),
        text
    );

    // .hgrm files parse, for every transport, and agree with the summary.
    for transport in ["iceoryx2", "sockets", "local"] {
        let dir = out.join(transport);
        let e2e = std::fs::read_to_string(dir.join("e2e.acquire_to_egress.hgrm")).unwrap();
        let parsed = microhand_latency::hgrm::parse(&e2e).unwrap();
        assert!(parsed.total_count > 500);
        for hop in microhand_latency::recorder::HOP_NAMES.iter().take(4) {
            let text = std::fs::read_to_string(dir.join(format!("{hop}.hgrm"))).unwrap();
            let p = microhand_latency::hgrm::parse(&text).unwrap();
            assert!(p.total_count > 500, "{transport} {hop}");
        }
        let period = std::fs::read_to_string(dir.join("master.cycle_period.hgrm")).unwrap();
        assert!(microhand_latency::hgrm::parse(&period).unwrap().total_count > 500);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap())
                .unwrap();
        let hists = summary["histograms"].as_array().unwrap();
        let e2e_summary = hists
            .iter()
            .find(|h| h["name"] == "e2e.acquire_to_egress")
            .unwrap();
        assert_eq!(e2e_summary["count"].as_u64(), Some(parsed.total_count));
    }

    // The SVG is XML with one curve per transport.
    let svg = std::fs::read_to_string(out.join("e2e.svg")).unwrap();
    let doc = roxmltree::Document::parse(&svg).unwrap();
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    assert_eq!(
        doc.descendants()
            .filter(|n| n.has_tag_name("polyline"))
            .count(),
        3
    );
    // Nothing left in shared memory by any iceoryx2 segment (prefix + "s<segment>").
    for i in 0..2 {
        let prefix = format!("{}s{i}", t.prefix);
        let nodes = microhand_types::ipc::list_nodes(&prefix);
        let services = microhand_types::ipc::list_services(&prefix);
        assert!(
            nodes.is_empty() && services.is_empty(),
            "left behind: {nodes:?} {services:?}"
        );
    }
}

#[test]
fn bench_compares_extra_consumers_side_by_side() {
    let _g = pipeline_lock();
    let t = TestEnv::new("benchfan");
    let out = t.path("out");
    let json = t.path("result.json");
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("bench")
        .args(["--duration", "2", "--segments", "1", "--consumers", "0,2"])
        .args(["--transports", "iceoryx2,sockets,local", "--prefix"])
        .arg(&t.prefix)
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .env("RUST_LOG", "warn");
    let mut p = Proc::spawn(c, None);
    p.assert_success(Duration::from_secs(180));
    let stdout = p.stdout();
    assert!(stdout.contains("fan-out"), "no fan-out table:\n{stdout}");
    assert!(
        stdout.contains("observers"),
        "the consumers' process is not in the CPU table:\n{stdout}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["fanout"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!(rows[0]["consumers"], 0);
    assert_eq!(rows[1]["consumers"], 2);
    // The in-process floor runs without consumers only (nothing can attach to it).
    assert!(rows[0]["local"].is_object() && rows[1]["local"].is_null());
    for row in rows {
        for transport in ["iceoryx2", "sockets"] {
            let e = &row[transport]["e2e"];
            assert!(e["p99_us"].as_f64().unwrap() > 0.0, "{row}");
            assert!(row[transport]["cycles"].as_u64().unwrap() > 500, "{row}");
        }
    }
    for n in [0, 2] {
        assert!(
            out.join(format!("consumers-{n}/iceoryx2/summary.json"))
                .exists()
        );
    }
    for i in 0..1 {
        let prefix = format!("{}s{i}", t.prefix);
        assert!(microhand_types::ipc::list_nodes(&prefix).is_empty());
    }
}

#[test]
fn bench_network_reports_master_to_can_across_the_link() {
    let _g = pipeline_lock();
    let t = TestEnv::new("benchnet");
    let out = t.path("out");
    let json = t.path("result.json");
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.arg("bench")
        .args(["--network", "--link-delay-ms", "10"])
        .args(["--duration", "3", "--segments", "1", "--prefix"])
        .arg(&t.prefix)
        .arg("--out")
        .arg(&out)
        .arg("--json")
        .arg(&json)
        .env("RUST_LOG", "warn");
    let mut p = Proc::spawn(c, None);
    p.assert_success(Duration::from_secs(240));
    let stdout = p.stdout();
    assert!(
        stdout.contains("console acquisition -> patient's last CAN frame"),
        "no network table:\n{stdout}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = v["network"].as_array().unwrap();
    assert_eq!(rows.len(), 1, "{v}");
    let row = &rows[0];
    assert_eq!(row["link_delay_ms"], 10.0);
    // The patient side's end to end starts at the console's acquisition: it holds the link.
    let e2e = &row["e2e"];
    assert!(e2e["count"].as_u64().unwrap() > 1000, "{row}");
    let p50 = e2e["p50_us"].as_f64().unwrap();
    assert!(
        p50 >= 9_000.0,
        "e2e p50 {p50} µs below the 10 ms link: {row}"
    );
    let local = v["one_host"]["e2e"]["p50_us"].as_f64().unwrap();
    assert!(local > 0.0 && local < p50, "{v}");
    let a2m = row["acquire_to_patient_master"]["p50_us"].as_f64().unwrap();
    assert!(a2m >= 9_000.0 && a2m <= p50, "{row}");
    // The link as the patient bridge measured it (offset from the least-delayed exchange).
    let d = row["measured_one_way_delay_median_ms"].as_f64().unwrap();
    assert!(d >= 9.0, "measured delay {d} ms: {row}");
    assert!(row["min_scale_cap"].as_f64().unwrap() > 0.0, "{row}");
    assert!(out.join("network-10ms/patient/summary.json").exists());
    assert!(out.join("one-host/summary.json").exists());
    for prefix in [
        format!("{}network00p", t.prefix),
        format!("{}network00c", t.prefix),
        format!("{}s0", t.prefix),
    ] {
        assert!(
            microhand_types::ipc::list_nodes(&prefix).is_empty(),
            "{prefix} left behind"
        );
    }
}
