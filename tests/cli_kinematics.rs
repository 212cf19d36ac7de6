//! `microhand kinematics <tool>` through the built binary: one test per tool (JSON Lines on
//! stdin, one JSON line per input line on stdout), and a bad line followed by a good one.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{TestEnv, json_lines, run};
use serde_json::{Value, json};
use std::process::Command;
use std::time::Duration;

const DEFAULT: &str = include_str!("../config/microhand-a.toml");

fn kinematics(tool: &str, stdin: &str) -> Vec<Value> {
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.args(["kinematics", tool]);
    let (st, out, err) = run(c, Some(stdin), Duration::from_secs(20));
    assert!(st.success(), "microhand kinematics {tool} failed: {err}");
    json_lines(&out)
}

/// The numbers of a JSON array (empty when `v` is not an array, which then fails the comparison).
fn numbers(v: &Value) -> Vec<f64> {
    v.as_array()
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default()
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
}

#[test]
fn master_fk_zero_configuration_is_eq_4() {
    let out = kinematics("master-fk", "{\"q\": [0, 0, 0, 0, 0, 0]}\n");
    assert_eq!(out.len(), 1);
    let pose = &out[0]["pose"];
    // g_mst(0) = [I, (l1 - l3, -l2, 0)] with l1 = 0.30, l2 = 0.25, l3 = 0.10.
    assert!(
        close(&numbers(&pose[0]), &[1.0, 0.0, 0.0, 0.20], 1e-12),
        "{pose}"
    );
    assert!(
        close(&numbers(&pose[1]), &[0.0, 1.0, 0.0, -0.25], 1e-12),
        "{pose}"
    );
    assert!(
        close(&numbers(&pose[2]), &[0.0, 0.0, 1.0, 0.0], 1e-12),
        "{pose}"
    );
    assert_eq!(numbers(&pose[3]), [0.0, 0.0, 0.0, 1.0], "{pose}");
}

#[test]
fn slave_fk_zero_configuration_is_eq_9() {
    let out = kinematics("slave-fk", "{\"q\": [0, 0, 0, 0, 0, 0]}\n");
    let pose = &out[0]["pose"];
    // g_sst(0) = [I, (b, 0, l4 + l5)] with b = 0.05, l4 = 0.12, l5 = 0.01.
    assert!(
        close(&numbers(&pose[0]), &[1.0, 0.0, 0.0, 0.05], 1e-12),
        "{pose}"
    );
    assert!(
        close(&numbers(&pose[2]), &[0.0, 0.0, 1.0, 0.13], 1e-12),
        "{pose}"
    );
}

#[test]
fn slave_ik_inverts_slave_fk() {
    let q = [0.2, -0.3, 0.05, 1.0, 0.4, -0.6];
    let fk = kinematics("slave-fk", &format!("{}\n", json!({ "q": q })));
    let pose = fk[0]["pose"].clone();
    let input = format!(
        "{}\n{}\n",
        json!({"pose": pose, "near": q}),
        json!({ "pose": pose })
    );
    let out = kinematics("slave-ik", &input);
    assert_eq!(out.len(), 2);
    for v in &out {
        assert!(close(&numbers(&v["q"]), &q, 1e-9), "{v}");
    }
}

#[test]
fn actuators_follow_eqs_15_16() {
    let out = kinematics(
        "actuators",
        "{\"q\": [0.1, 0.7853981633974483, 0.02, 0.3, 0.4, 0.5]}\n",
    );
    // d = -a tan(theta2) = -0.06, l = theta3 - a / cos(theta2) = 0.02 - 0.06 sqrt(2).
    let a = numbers(&out[0]["actuators"]);
    let l = 0.02 - 0.06 * 2f64.sqrt();
    assert!(close(&a, &[0.1, -0.06, l, 0.3, 0.4, 0.5], 1e-12), "{a:?}");
}

#[test]
fn tendons_then_inverse_round_trip() {
    let out = kinematics(
        "tendons",
        "{\"roll\": 0.3, \"pitch\": -0.2, \"yaw\": 0.4, \"grip\": 0.5}\n",
    );
    let v = &out[0];
    let s = numbers(&v["tendons"]);
    assert_eq!(s.len(), 8);
    // s1 = r1 theta5 with r1 = 3 mm, and the antagonist s2 = -s1.
    assert!((s[0] + 0.003 * 0.2).abs() < 1e-15 && (s[1] - 0.003 * 0.2).abs() < 1e-15);
    assert!(numbers(&v["residual"]).iter().all(|r| r.abs() < 1e-15));
    let motors = v["motors"].clone();
    let back = kinematics(
        "tendons-inverse",
        &format!("{}\n", json!({ "motors": motors })),
    );
    let w = &back[0];
    for (k, want) in [("roll", 0.3), ("pitch", -0.2), ("yaw", 0.4), ("grip", 0.5)] {
        assert!((w[k].as_f64().unwrap() - want).abs() < 1e-12, "{w}");
    }
}

#[test]
fn a_bad_line_is_reported_and_the_next_line_still_processed() {
    let input = "{not json\n\n{\"q\": [0, 0]}\n{\"pose\": [[1,0,0,0.05],[0,1,0,0],[0,0,1,0.02],[0,0,0,1]]}\n{\"pose\": [[1,0,0,0.05],[0,1,0,0],[0,0,1,0.13],[0,0,0,1]]}\n";
    let out = kinematics("slave-ik", input);
    assert_eq!(out.len(), 4, "{out:?}");
    assert_eq!(out[0]["error"]["kind"], "bad_json");
    assert_eq!(out[1]["error"]["kind"], "bad_input");
    assert_eq!(out[2]["error"]["kind"], "too_close_to_rcm");
    assert!(
        out[2]["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty())
    );
    assert!(
        close(&numbers(&out[3]["q"]), &[0.0; 6], 1e-12),
        "{}",
        out[3]
    );
}

#[test]
fn config_file_is_used() {
    let t = TestEnv::new("kinematics-config");
    let path = t.write("long.toml", &DEFAULT.replace("l4_m = 0.12", "l4_m = 0.20"));
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.args(["kinematics", "slave-fk", "--config"]).arg(&path);
    let (st, out, err) = run(
        c,
        Some("{\"q\": [0, 0, 0, 0, 0, 0]}\n"),
        Duration::from_secs(20),
    );
    assert!(st.success(), "{err}");
    let v = json_lines(&out);
    assert!(
        (v[0]["pose"][2][3].as_f64().unwrap() - 0.21).abs() < 1e-12,
        "{}",
        v[0]
    );
}

/// The default holder's zero-configuration rotation Rx(-phi), phi = the default
/// `endoscope.viewing_angle_rad` (a 30 deg scope).
fn endoscope_zero_rotation() -> [[f64; 3]; 3] {
    let phi = microhand_types::config::Config::default_description()
        .unwrap()
        .endoscope
        .viewing_angle_rad;
    let (s, c) = phi.sin_cos();
    [[1.0, 0.0, 0.0], [0.0, c, s], [0.0, -s, c]]
}

fn pose_line(r: [[f64; 3]; 3], p: [f64; 3]) -> String {
    let row = |i: usize| json!([r[i][0], r[i][1], r[i][2], p[i]]);
    format!(
        "{}\n",
        json!({"pose": [row(0), row(1), row(2), [0.0, 0.0, 0.0, 1.0]]})
    )
}

#[test]
fn endoscope_fk_zero_configuration() {
    let out = kinematics("endoscope-fk", "{\"q\": [0, 0, 0, 0]}\n");
    let pose = &out[0]["pose"];
    // g_BE(0) = [Rx(-phi), c + L z_B] with c = (0.10, 0, 0), L = 0.10 m.
    let r = endoscope_zero_rotation();
    let p = [0.10, 0.0, 0.10];
    for i in 0..3 {
        let want = [r[i][0], r[i][1], r[i][2], p[i]];
        assert!(close(&numbers(&pose[i]), &want, 1e-12), "{pose}");
    }
    assert_eq!(numbers(&pose[3]), [0.0, 0.0, 0.0, 1.0], "{pose}");
}

#[test]
fn endoscope_ik_inverts_endoscope_fk() {
    let q = [0.3, -0.4, 0.06, -2.0];
    let fk = kinematics("endoscope-fk", &format!("{}\n", json!({ "q": q })));
    let pose = fk[0]["pose"].clone();
    let input = format!(
        "{}\n{}\n",
        json!({"pose": pose, "near": q}),
        json!({ "pose": pose })
    );
    let out = kinematics("endoscope-ik", &input);
    assert_eq!(out.len(), 2);
    for v in &out {
        assert!(close(&numbers(&v["q"]), &q, 1e-9), "{v}");
    }
}

#[test]
fn endoscope_refusals_have_their_kinds_and_the_next_line_is_processed() {
    let r0 = endoscope_zero_rotation();
    let c = [0.10, 0.0, 0.0];
    let cases = [
        // The lens 2 cm beyond the RCM: inside the 4 cm trocar margin.
        (pose_line(r0, [c[0], 0.0, 0.02]), "too_close_to_rcm"),
        // 10 cm behind the RCM: outside the body.
        (pose_line(r0, [c[0], 0.0, -0.10]), "wrong_side_of_rcm"),
        // The zero orientation with the tip 1 cm to the side: the scope would have to bend.
        (pose_line(r0, [c[0] + 0.01, 0.0, 0.10]), "shaft_misaligned"),
        (
            pose_line([[2.0, 0.0, 0.0], r0[1], r0[2]], [c[0], 0.0, 0.10]),
            "not_orthonormal",
        ),
        // 0.30 m deep: insertion beyond its 0.15 m range.
        (pose_line(r0, [c[0], 0.0, 0.30]), "outside_limits"),
    ];
    let mut input = String::new();
    for (line, _) in &cases {
        input.push_str(line);
    }
    input.push_str("{\"q\": [0, 0, 0, 0]}\n");
    input.push_str(&pose_line(r0, [c[0], 0.0, 0.10]));
    let out = kinematics("endoscope-ik", &input);
    assert_eq!(out.len(), cases.len() + 2, "{out:?}");
    for (i, (_, want)) in cases.iter().enumerate() {
        assert_eq!(out[i]["error"]["kind"], *want, "{}", out[i]);
        assert!(
            out[i]["error"]["message"]
                .as_str()
                .is_some_and(|m| !m.is_empty())
        );
    }
    assert_eq!(out[cases.len()]["error"]["kind"], "bad_input");
    assert!(
        close(&numbers(&out[cases.len() + 1]["q"]), &[0.0; 4], 1e-12),
        "{}",
        out[cases.len() + 1]
    );
    let fk = kinematics(
        "endoscope-fk",
        "{\"q\": [0, 1.2, 0, 0]}\n{\"q\": [0, 0, 0, 0]}\n",
    );
    assert_eq!(fk[0]["error"]["kind"], "outside_limits");
    assert!(fk[1]["pose"].is_array());
}
