//! `microhand kinematics <tool>`: the offline kinematics maps over JSON Lines.
//!
//! Reads one JSON object per line from the input and writes exactly one JSON line per non-blank
//! input line, in order, flushing after each (so it can be driven interactively through a pipe).
//! Units: metres and radians; poses are row-major 4x4 homogeneous matrices.
//!
//! | tool | input | output |
//! |---|---|---|
//! | `master-fk` | `{"q": [t1..t6]}` | `{"pose": [[r11,r12,r13,px],..,[0,0,0,1]]}` (appendix 1) |
//! | `slave-fk` | `{"q": [t1, t2, t3 (m), t4, t5, t6]}` | `{"pose": ..}` (appendix 2) |
//! | `slave-ik` | `{"pose": .., "near": [6 numbers, optional, default 0]}` | `{"q": [..]}` (eqs. 11-21) |
//! | `actuators` | `{"q": [..]}` | `{"actuators": [theta1, d, l, theta4, theta5, theta6]}` (eqs. 15-16) |
//! | `tendons` | `{"roll": r, "pitch": p, "yaw": y, "grip": g}` | `{"tendons": [s1..s8], "motors": [m1..m4], "residual": [4]}` (eq. 27) |
//! | `tendons-inverse` | `{"motors": [m1..m4]}` | `{"roll": .., "pitch": .., "yaw": .., "grip": ..}` |
//! | `endoscope-fk` | `{"q": [q1, q2, q3 (m), q4]}` | `{"pose": ..}`: g_BE, the camera frame in the holder's base |
//! | `endoscope-ik` | `{"pose": .., "near": [4 numbers, optional, default 0]}` | `{"q": [..]}` |
//!
//! The joint inputs of `master-fk`, `slave-fk`, `actuators`, `tendons` and `endoscope-fk` are
//! checked against the configured limits as the pipeline checks them. A bad line gives
//! `{"error": {"kind": "<kind>", "message": ".."}}` and the next line is still processed; kinds:
//! `bad_json` (not JSON or not UTF-8), `bad_input` (wrong shape, unknown key, pose bottom row not
//! [0, 0, 0, 1]), and the kinematics errors `non_finite`, `not_orthonormal`, `too_close_to_rcm`,
//! `degenerate_wrist`, `outside_limits`, `no_solution`, `residual`, `invalid_geometry`,
//! `singular`, `out_of_range`, and for the endoscope `wrong_side_of_rcm` and `shaft_misaligned`.

use microhand_master::kinematics::{MasterError, MasterKinematics};
use microhand_slave_ik::endoscope::{EndoscopeError, EndoscopeKinematics};
use microhand_slave_ik::{ActuatorError, IkError, SlaveKinematics, actuators};
use microhand_tendon::{TendonError, TendonMap, WristJoints};
use microhand_types::config::Config;
use microhand_types::screw::Rigid;
use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;
use serde::de::DeserializeOwned;
use serde_json::{Value, json};
use std::io::{self, BufRead, Write};

/// The map a `microhand kinematics` run applies to every line.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Tool {
    /// Master forward kinematics (eqs. 1-5, appendix 1): `{"q"}` -> `{"pose"}`.
    MasterFk,
    /// Slave forward kinematics (eqs. 6-10, appendix 2): `{"q"}` -> `{"pose"}`.
    SlaveFk,
    /// Slave inverse kinematics (eqs. 11-21): `{"pose", "near"?}` -> `{"q"}`.
    SlaveIk,
    /// RCM actuators (eqs. 15-16): `{"q"}` -> `{"actuators"}`.
    Actuators,
    /// Tendon allocation (eq. 27): `{"roll","pitch","yaw","grip"}` -> tendons, motors, residual.
    Tendons,
    /// Motors back to wrist joints: `{"motors"}` -> `{"roll","pitch","yaw","grip"}`.
    TendonsInverse,
    /// Endoscope holder forward kinematics: `{"q": [q1, q2, q3, q4]}` -> `{"pose"}` (g_BE).
    EndoscopeFk,
    /// Endoscope holder inverse kinematics: `{"pose", "near"?}` -> `{"q"}`.
    EndoscopeIk,
}

/// One refused line: the `kind` and a human-readable message.
#[derive(Debug, Clone, PartialEq)]
struct LineError {
    kind: &'static str,
    message: String,
}

impl LineError {
    fn new(kind: &'static str, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
        }
    }
}

impl From<MasterError> for LineError {
    fn from(e: MasterError) -> Self {
        let kind = match e {
            MasterError::NonFinite { .. } => "non_finite",
            MasterError::OutOfRange { .. } | MasterError::GripOutOfRange { .. } => "outside_limits",
        };
        Self::new(kind, e.to_string())
    }
}

impl From<IkError> for LineError {
    fn from(e: IkError) -> Self {
        let kind = match e {
            IkError::NonFinite => "non_finite",
            IkError::NotOrthonormal { .. } => "not_orthonormal",
            IkError::TooCloseToRcm { .. } => "too_close_to_rcm",
            IkError::DegenerateWrist => "degenerate_wrist",
            IkError::OutsideLimits { .. } => "outside_limits",
            IkError::NoSolution => "no_solution",
        };
        Self::new(kind, e.to_string())
    }
}

impl From<EndoscopeError> for LineError {
    fn from(e: EndoscopeError) -> Self {
        let kind = match e {
            EndoscopeError::NonFinite => "non_finite",
            EndoscopeError::NotOrthonormal { .. } => "not_orthonormal",
            EndoscopeError::TooCloseToRcm { .. } => "too_close_to_rcm",
            EndoscopeError::WrongSideOfRcm { .. } => "wrong_side_of_rcm",
            EndoscopeError::ShaftMisaligned { .. } => "shaft_misaligned",
            EndoscopeError::OutsideLimits { .. } => "outside_limits",
        };
        Self::new(kind, e.to_string())
    }
}

impl From<ActuatorError> for LineError {
    fn from(e: ActuatorError) -> Self {
        let kind = match e {
            ActuatorError::NonFinite { .. } => "non_finite",
            ActuatorError::Theta2OutOfDomain { .. } => "outside_limits",
            ActuatorError::InvalidGeometry { .. } => "invalid_geometry",
        };
        Self::new(kind, e.to_string())
    }
}

impl From<TendonError> for LineError {
    fn from(e: TendonError) -> Self {
        let kind = match e {
            TendonError::NonFinite { .. } => "non_finite",
            TendonError::Residual { .. } => "residual",
            TendonError::InvalidGeometry { .. } => "invalid_geometry",
            TendonError::Singular { .. } => "singular",
            TendonError::CountsOutOfRange { .. } => "out_of_range",
        };
        Self::new(kind, e.to_string())
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JointsIn {
    q: [f64; 6],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct IkIn {
    pose: [[f64; 4]; 4],
    #[serde(default)]
    near: Option<[f64; 6]>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EndoscopeJointsIn {
    q: [f64; 4],
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EndoscopeIkIn {
    pose: [[f64; 4]; 4],
    #[serde(default)]
    near: Option<[f64; 4]>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WristIn {
    roll: f64,
    pitch: f64,
    yaw: f64,
    grip: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct MotorsIn {
    motors: [f64; 4],
}

/// The kinematics of one configuration, built once per run.
struct Maps<'a> {
    cfg: &'a Config,
    master: MasterKinematics,
    slave: SlaveKinematics,
    endoscope: EndoscopeKinematics,
    tendon: Option<TendonMap>,
}

fn parse<T: DeserializeOwned>(v: Value) -> Result<T, LineError> {
    serde_json::from_value(v).map_err(|e| LineError::new("bad_input", e.to_string()))
}

fn pose_json(g: &Rigid) -> Value {
    let row = |i: usize| json!([g.r[(i, 0)], g.r[(i, 1)], g.r[(i, 2)], g.p[i]]);
    json!({"pose": [row(0), row(1), row(2), [0.0, 0.0, 0.0, 1.0]]})
}

fn pose_from(m: &[[f64; 4]; 4]) -> Result<Rigid, LineError> {
    let bottom = [0.0, 0.0, 0.0, 1.0];
    if m[3]
        .iter()
        .zip(bottom.iter())
        .any(|(a, b)| (a - b).abs() > 1e-9)
    {
        return Err(LineError::new(
            "bad_input",
            format!("pose bottom row {:?} is not [0, 0, 0, 1]", m[3]),
        ));
    }
    Ok(Rigid {
        r: Matrix3::new(
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
        ),
        p: Vector3::new(m[0][3], m[1][3], m[2][3]),
    })
}

impl Maps<'_> {
    /// The answer to one line, or why it is refused.
    fn line(&self, tool: Tool, text: &str) -> Result<Value, LineError> {
        let v: Value =
            serde_json::from_str(text).map_err(|e| LineError::new("bad_json", e.to_string()))?;
        match tool {
            Tool::MasterFk => {
                let i: JointsIn = parse(v)?;
                self.master.check(&i.q, self.cfg.master.grip_range_rad[0])?;
                Ok(pose_json(&self.master.fk(&i.q)))
            }
            Tool::SlaveFk => {
                let i: JointsIn = parse(v)?;
                self.slave.check_joints(&i.q)?;
                Ok(pose_json(&self.slave.fk(&i.q)))
            }
            Tool::SlaveIk => {
                let i: IkIn = parse(v)?;
                let target = pose_from(&i.pose)?;
                let q = self.slave.ik(&target, &i.near.unwrap_or([0.0; 6]))?;
                Ok(json!({ "q": q }))
            }
            Tool::Actuators => {
                let i: JointsIn = parse(v)?;
                self.slave.check_joints(&i.q)?;
                let a = actuators::to_actuators(&self.cfg.slave, &i.q)?;
                Ok(json!({ "actuators": a }))
            }
            Tool::Tendons => {
                let i: WristIn = parse(v)?;
                self.check_wrist(&i)?;
                let map = self.tendon_map()?;
                let a = map.allocate(&WristJoints {
                    roll: i.roll,
                    pitch: i.pitch,
                    yaw: i.yaw,
                    grip: i.grip,
                })?;
                Ok(json!({
                    "tendons": a.tendons_m,
                    "motors": a.motors_rad,
                    "residual": a.residual_m,
                }))
            }
            Tool::TendonsInverse => {
                let i: MotorsIn = parse(v)?;
                let w = self.tendon_map()?.inverse(&i.motors)?;
                Ok(json!({"roll": w.roll, "pitch": w.pitch, "yaw": w.yaw, "grip": w.grip}))
            }
            Tool::EndoscopeFk => {
                let i: EndoscopeJointsIn = parse(v)?;
                self.endoscope.check_joints(&i.q)?;
                Ok(pose_json(&self.endoscope.fk(&i.q)))
            }
            Tool::EndoscopeIk => {
                let i: EndoscopeIkIn = parse(v)?;
                let target = pose_from(&i.pose)?;
                let q = self.endoscope.ik(&target, &i.near.unwrap_or([0.0; 4]))?;
                Ok(json!({ "q": q }))
            }
        }
    }

    fn tendon_map(&self) -> Result<&TendonMap, LineError> {
        self.tendon
            .as_ref()
            .ok_or_else(|| LineError::new("invalid_geometry", "no tendon map"))
    }

    /// The wrist joints within the slave limits (theta4..theta6) and the grip range.
    fn check_wrist(&self, w: &WristIn) -> Result<(), LineError> {
        let l = &self.cfg.limits;
        let values = [(3, w.roll), (4, w.pitch), (5, w.yaw)];
        for (joint, value) in values {
            if !value.is_finite() {
                return Err(IkError::NonFinite.into());
            }
            if !(l.q_min[joint]..=l.q_max[joint]).contains(&value) {
                return Err(IkError::OutsideLimits {
                    joint,
                    value,
                    min: l.q_min[joint],
                    max: l.q_max[joint],
                }
                .into());
            }
        }
        if !(l.grip_min_rad..=l.grip_max_rad).contains(&w.grip) {
            return Err(LineError::new(
                "outside_limits",
                format!(
                    "grip {} rad is outside {}..{} rad",
                    w.grip, l.grip_min_rad, l.grip_max_rad
                ),
            ));
        }
        Ok(())
    }
}

/// Runs `tool` (the map of eqs. 1-5, 6-10, 11-21, 15-16, 27 or the endoscope holder's, see the
/// module table) over every line of `input` (JSON Lines), writing one JSON line per non-blank
/// input line to `out`: the result, or `{"error": {"kind", "message"}}` for a refused line.
/// `cfg`: the validated configuration whose geometry and limits are used. Only I/O errors (and
/// a tendon geometry that cannot be factored, for the tendon tools) end the run.
pub fn run(
    tool: Tool,
    cfg: &Config,
    input: &mut dyn BufRead,
    out: &mut dyn Write,
) -> io::Result<()> {
    let tendon = match tool {
        Tool::Tendons | Tool::TendonsInverse => Some(
            TendonMap::new(&cfg.tendon)
                .map_err(|e| io::Error::new(io::ErrorKind::InvalidInput, e.to_string()))?,
        ),
        _ => None,
    };
    let maps = Maps {
        cfg,
        master: MasterKinematics::new(&cfg.master),
        slave: SlaveKinematics::new(&cfg.slave, &cfg.limits),
        endoscope: EndoscopeKinematics::new(&cfg.endoscope),
        tendon,
    };
    let mut buf = Vec::new();
    loop {
        buf.clear();
        if input.read_until(b'\n', &mut buf)? == 0 {
            break;
        }
        let reply = match std::str::from_utf8(&buf) {
            Ok(text) if text.trim().is_empty() => continue,
            Ok(text) => maps.line(tool, text),
            Err(e) => Err(LineError::new("bad_json", format!("not UTF-8: {e}"))),
        };
        let value =
            reply.unwrap_or_else(|e| json!({"error": {"kind": e.kind, "message": e.message}}));
        serde_json::to_writer(&mut *out, &value)?;
        out.write_all(b"\n")?;
        out.flush()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::default_description().unwrap()
    }

    fn lines(tool: Tool, input: &str) -> Vec<Value> {
        let mut out = Vec::new();
        run(tool, &cfg(), &mut input.as_bytes(), &mut out).unwrap();
        String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    fn kind(v: &Value) -> &str {
        v["error"]["kind"].as_str().unwrap_or("")
    }

    #[test]
    fn master_fk_zero_is_eq_4() {
        let c = cfg();
        let v = lines(Tool::MasterFk, "{\"q\": [0, 0, 0, 0, 0, 0]}\n");
        assert_eq!(v.len(), 1);
        let pose = &v[0]["pose"];
        assert!((pose[0][3].as_f64().unwrap() - (c.master.l1_m - c.master.l3_m)).abs() < 1e-15);
        assert!((pose[1][3].as_f64().unwrap() + c.master.l2_m).abs() < 1e-15);
        assert_eq!(pose[3], json!([0.0, 0.0, 0.0, 1.0]));
    }

    #[test]
    fn slave_fk_then_ik_round_trip() {
        let q = [0.1, -0.2, 0.03, 0.4, 0.5, -0.6];
        let fk = lines(Tool::SlaveFk, &format!("{}\n", json!({ "q": q })));
        let pose = fk[0]["pose"].clone();
        let ik = lines(
            Tool::SlaveIk,
            &format!(
                "{}\n{}\n",
                json!({"pose": pose, "near": q}),
                json!({ "pose": pose })
            ),
        );
        assert_eq!(ik.len(), 2);
        for v in &ik {
            let got: Vec<f64> = serde_json::from_value(v["q"].clone()).unwrap();
            for i in 0..6 {
                assert!((got[i] - q[i]).abs() < 1e-9, "{v}");
            }
        }
    }

    #[test]
    fn actuators_and_tendons() {
        let c = cfg();
        let v = lines(
            Tool::Actuators,
            "{\"q\": [0.1, 0.0, 0.02, 0.3, 0.4, 0.5]}\n",
        );
        let a: Vec<f64> = serde_json::from_value(v[0]["actuators"].clone()).unwrap();
        assert!((a[2] - (0.02 - c.slave.a_m)).abs() < 1e-15);
        let v = lines(
            Tool::Tendons,
            "{\"roll\": 0.3, \"pitch\": -0.2, \"yaw\": 0.4, \"grip\": 0.5}\n",
        );
        assert_eq!(v[0]["tendons"].as_array().unwrap().len(), 8);
        assert_eq!(v[0]["residual"].as_array().unwrap().len(), 4);
        let motors = v[0]["motors"].clone();
        let back = lines(
            Tool::TendonsInverse,
            &format!("{}\n", json!({ "motors": motors })),
        );
        assert!((back[0]["yaw"].as_f64().unwrap() - 0.4).abs() < 1e-12);
        assert!((back[0]["grip"].as_f64().unwrap() - 0.5).abs() < 1e-12);
    }

    #[test]
    fn bad_lines_are_reported_and_the_next_line_is_processed() {
        let input = "not json\n\n{\"q\": [1, 2]}\n{\"q\": [0,0,0,0,0,0], \"x\": 1}\n{\"q\": [0,0,0,0,0,0]}\n";
        let v = lines(Tool::SlaveFk, input);
        assert_eq!(v.len(), 4, "{v:?}");
        assert_eq!(kind(&v[0]), "bad_json");
        assert_eq!(kind(&v[1]), "bad_input");
        assert_eq!(kind(&v[2]), "bad_input");
        assert!(v[3]["pose"].is_array());
        let v = lines(Tool::SlaveFk, "{\"q\": [3, 0, 0, 0, 0, 0]}\n");
        assert_eq!(kind(&v[0]), "outside_limits");
        let v = lines(Tool::MasterFk, "{\"q\": [0, 0, 0, 0, 3, 0]}\n");
        assert_eq!(kind(&v[0]), "outside_limits");
        let mut bytes = b"\xff\xfe\n".to_vec();
        bytes.extend_from_slice(b"{\"motors\": [0, 0, 0, 0]}\n");
        let mut out = Vec::new();
        run(
            Tool::TendonsInverse,
            &cfg(),
            &mut bytes.as_slice(),
            &mut out,
        )
        .unwrap();
        let text = String::from_utf8(out).unwrap();
        let v: Vec<Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(kind(&v[0]), "bad_json");
        assert!(v[1]["roll"].is_f64());
    }

    #[test]
    fn ik_errors_have_their_kinds() {
        let c = cfg();
        let b = c.slave.b_m;
        let pose = |r: [[f64; 3]; 3], p: [f64; 3]| {
            json!({"pose": [
                [r[0][0], r[0][1], r[0][2], p[0]],
                [r[1][0], r[1][1], r[1][2], p[1]],
                [r[2][0], r[2][1], r[2][2], p[2]],
                [0, 0, 0, 1]
            ]})
        };
        let id = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let cases = [
            (pose(id, [b, 0.0, 0.02]), "too_close_to_rcm"),
            (
                pose(
                    [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                    [b, 0.0, 0.1],
                ),
                "not_orthonormal",
            ),
            (
                pose(
                    [[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]],
                    [b, 0.0, 0.1],
                ),
                "degenerate_wrist",
            ),
            (pose(id, [b + 0.1, 0.005, 0.0]), "no_solution"),
            (pose(id, [b, 0.0, 0.5]), "outside_limits"),
        ];
        let mut input = String::new();
        for (line, _) in &cases {
            input.push_str(&format!("{line}\n"));
        }
        input.push_str("{\"pose\": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,2]]}\n");
        let v = lines(Tool::SlaveIk, &input);
        for (i, (_, want)) in cases.iter().enumerate() {
            assert_eq!(kind(&v[i]), *want, "{}", v[i]);
            assert!(
                v[i]["error"]["message"]
                    .as_str()
                    .is_some_and(|m| !m.is_empty())
            );
        }
        assert_eq!(kind(&v[cases.len()]), "bad_input");
    }

    #[test]
    fn endoscope_fk_ik_round_trip_and_error_kinds() {
        let c = cfg();
        let q = [0.3, -0.2, 0.05, 1.1];
        let fk = lines(Tool::EndoscopeFk, &format!("{}\n", json!({ "q": q })));
        let pose = fk[0]["pose"].clone();
        let ik = lines(Tool::EndoscopeIk, &format!("{}\n", json!({ "pose": pose })));
        let got: Vec<f64> = serde_json::from_value(ik[0]["q"].clone()).unwrap();
        assert!(
            got.iter().zip(q).all(|(a, b)| (a - b).abs() < 1e-9),
            "{}",
            ik[0]
        );
        // Zero configuration: the tip on z_B, L beyond the RCM.
        let z = lines(Tool::EndoscopeFk, "{\"q\": [0, 0, 0, 0]}\n");
        let tip_z = c.endoscope.rcm_position_m[2] + c.endoscope.scope_length_m;
        assert!((z[0]["pose"][2][3].as_f64().unwrap() - tip_z).abs() < 1e-15);
        let v = lines(
            Tool::EndoscopeFk,
            "{\"q\": [0, 0, 1.0, 0]}\n{\"q\": [0, 0, 0]}\n",
        );
        assert_eq!(kind(&v[0]), "outside_limits");
        assert_eq!(kind(&v[1]), "bad_input");
    }

    #[test]
    fn tendon_limits_and_tool_names() {
        let v = lines(
            Tool::Tendons,
            "{\"roll\": 0.0, \"pitch\": 0.0, \"yaw\": 0.0, \"grip\": -0.5}\n{\"roll\": 0.0, \"pitch\": 2.0, \"yaw\": 0.0, \"grip\": 0.1}\n",
        );
        assert_eq!(kind(&v[0]), "outside_limits");
        assert_eq!(kind(&v[1]), "outside_limits");
        use clap::ValueEnum;
        let names: Vec<String> = Tool::value_variants()
            .iter()
            .filter_map(|t| t.to_possible_value().map(|p| p.get_name().to_string()))
            .collect();
        assert_eq!(
            names,
            [
                "master-fk",
                "slave-fk",
                "slave-ik",
                "actuators",
                "tendons",
                "tendons-inverse",
                "endoscope-fk",
                "endoscope-ik"
            ]
        );
    }
}
