use super::*;
use microhand_slave_ik::SlaveKinematics;
use microhand_types::screw::{rot_exp, rotation_angle};

fn cfg() -> Config {
    Config::default_description().unwrap()
}

/// The default configuration with a 0 deg scope.
fn straight() -> Config {
    cfg()
        .with(|raw| raw.endoscope.viewing_angle_rad = 0.0)
        .unwrap()
}

fn max_abs(m: &Matrix3<f64>) -> f64 {
    m.iter().fold(0.0f64, |a, v| a.max(v.abs()))
}

/// Where the hands are on the console, in D: midpoint, separation on the monitor plane, angle
/// of the line from the left to the right hand (rad, from x toward y = clockwise on screen).
#[derive(Debug, Clone, Copy)]
struct Grip {
    mid: Vector3<f64>,
    sep: f64,
    angle: f64,
}

/// The master zero configuration of both masters: handles 0.4 m apart, 0.3 m below the
/// monitor centre (see `[camera_control]`).
fn home() -> Grip {
    Grip {
        mid: Vector3::new(0.0, 0.30, -0.50),
        sep: 0.40,
        angle: 0.0,
    }
}

/// The master handle positions p_MH (each in its own M_i) for a grip seen in D.
fn hands(c: &Config, g: &Grip) -> [Vector3<f64>; 2] {
    let half = Vector3::new(g.angle.cos(), g.angle.sin(), 0.0) * (0.5 * g.sep);
    let d = [g.mid - half, g.mid + half];
    [0, 1].map(|i| {
        rpy(c.teleop.monitor_from_master_rpy_rad[i]).transpose()
            * (d[i] - Vector3::from(c.camera_control.master_base_in_monitor_m[i]))
    })
}

/// Moves the grip linearly from `a` to `b` in `n` cycles; the last step's output.
fn drive(cc: &mut CameraControl, c: &Config, a: &Grip, b: &Grip, n: usize) -> CameraStep {
    let mut last = None;
    for k in 1..=n {
        let t = k as f64 / n as f64;
        let g = Grip {
            mid: a.mid + (b.mid - a.mid) * t,
            sep: a.sep + (b.sep - a.sep) * t,
            angle: a.angle + (b.angle - a.angle) * t,
        };
        last = Some(cc.step(&hands(c, &g)).unwrap());
    }
    last.unwrap()
}

/// The image of the scene point `p` (in B) by the camera at joints `q`: (x/z, y/z) and depth z.
fn project(kin: &EndoscopeKinematics, q: &[f64; 4], p: &Vector3<f64>) -> (f64, f64, f64) {
    let x = kin.fk(q).inverse().apply(p);
    (x.x / x.z, x.y / x.z, x.z)
}

/// A generic start away from the zero configuration.
const Q0: [f64; 4] = [0.1, -0.1, 0.02, 0.3];

#[test]
fn pan_moves_the_image_content_with_the_hands() {
    // Hands left, right, up, down by 2 cm: a scene point on the optical axis moves the same way
    // in the image, and the camera turns the other way (left hands: the view turns right).
    for c in [cfg(), straight()] {
        let kin = EndoscopeKinematics::new(&c.endoscope);
        let pan = c.camera_control.pan_scale_rad_per_m;
        let r0 = kin.fk(&Q0).r;
        let on_axis = kin.fk(&Q0).apply(&Vector3::new(0.0, 0.0, 0.1));
        for (name, dir) in [
            ("left", Vector3::new(-1.0, 0.0, 0.0)),
            ("right", Vector3::new(1.0, 0.0, 0.0)),
            ("up", Vector3::new(0.0, -1.0, 0.0)),
            ("down", Vector3::new(0.0, 1.0, 0.0)),
        ] {
            let mut cc = CameraControl::new(&c);
            cc.enter(&Q0, &hands(&c, &home())).unwrap();
            let to = Grip {
                mid: home().mid + dir * 0.02,
                ..home()
            };
            let out = drive(&mut cc, &c, &home(), &to, 400);
            assert!(!out.velocity_limited, "{name}");
            // The camera turned by exactly w = k_pan (dy, -dx, 0) in its own frame.
            let w = Vector3::new(pan * dir.y, -pan * dir.x, 0.0) * 0.02;
            let want = r0 * Rotation3::new(w).into_inner();
            assert!(max_abs(&(kin.fk(&out.q).r - want)) < 1e-9, "{name}");
            // The view direction turned opposite to the hands.
            let turned = r0.transpose() * kin.fk(&out.q).r.column(2);
            assert!(turned.dot(&dir) < -0.03, "{name}: {turned:?}");
            // The content followed the hands.
            let (u, v, _) = project(&kin, &out.q, &on_axis);
            let moved = Vector3::new(u, v, 0.0);
            let off = moved.angle(&dir);
            assert!(
                moved.norm() > 0.04 && off < 1e-6,
                "{name}: {moved:?}, {off} rad off"
            );
            // The shaft still passes through the RCM (the view IK keeps it by construction).
            let g = kin.fk(&out.q);
            let s = g.r * kin.shaft_in_camera();
            assert!((g.p - kin.rcm()).cross(&s).norm() < 1e-12);
        }
    }
}

#[test]
fn hands_apart_zoom_in_together_zoom_out() {
    for c in [cfg(), straight()] {
        let kin = EndoscopeKinematics::new(&c.endoscope);
        let zoom = c.camera_control.zoom_scale_m_per_m;
        let on_axis = kin.fk(&Q0).apply(&Vector3::new(0.0, 0.0, 0.1));
        for (name, dsep) in [("in", 0.04), ("out", -0.04)] {
            let mut cc = CameraControl::new(&c);
            cc.enter(&Q0, &hands(&c, &home())).unwrap();
            let to = Grip {
                sep: home().sep + dsep,
                ..home()
            };
            let out = drive(&mut cc, &c, &home(), &to, 1000);
            assert!(!out.velocity_limited);
            assert!((out.q[2] - (Q0[2] + zoom * dsep)).abs() < 1e-12, "{name}");
            // Orientation unchanged; the lens moved along the shaft: the scene point comes nearer
            // or goes further (and, seen through an oblique scope, slides along the image's y).
            assert!(
                max_abs(&(kin.fk(&out.q).r - kin.fk(&Q0).r)) < 1e-12,
                "{name}"
            );
            let (u, v, depth) = project(&kin, &out.q, &on_axis);
            let (s, co) = c.endoscope.viewing_angle_rad.sin_cos();
            let along = zoom * dsep;
            assert!((depth - (0.1 - along * co)).abs() < 1e-12, "{name}");
            assert!(
                u.abs() < 1e-12 && (v - along * s / depth).abs() < 1e-12,
                "{name}"
            );
            assert!(if dsep > 0.0 { depth < 0.1 } else { depth > 0.1 }, "{name}");
        }
    }
}

#[test]
fn turning_the_hands_rolls_the_image_with_them() {
    // The line between the hands turns by +-0.3 rad: the camera rolls by -+0.3 rad about the
    // axis from the RCM through the view point, so the image content turns with the hands about
    // the image centre.
    for c in [cfg(), straight()] {
        let kin = EndoscopeKinematics::new(&c.endoscope);
        let w = c.camera_control.view_point_distance_m;
        let g0 = kin.fk(&Q0);
        let view_point = g0.apply(&Vector3::new(0.0, 0.0, w));
        let beside = g0.apply(&Vector3::new(0.01, 0.0, w));
        let oblique = c.endoscope.viewing_angle_rad > 0.0;
        for turn in [0.3, -0.3] {
            let mut cc = CameraControl::new(&c);
            cc.enter(&Q0, &hands(&c, &home())).unwrap();
            let axis = cc.roll_axis(&Q0);
            let to = Grip {
                angle: turn,
                ..home()
            };
            let out = drive(&mut cc, &c, &home(), &to, 1000);
            assert!(!out.velocity_limited);
            let want = g0.r * rot_exp(&axis, -turn / axis.z);
            assert!(max_abs(&(kin.fk(&out.q).r - want)) < 1e-9, "turn {turn}");
            // The view point stays at the image centre; a point beside it turns about it.
            let (u, v, _) = project(&kin, &out.q, &view_point);
            assert!(u.abs() < 1e-9 && v.abs() < 1e-9, "{u} {v}");
            let (u, v, _) = project(&kin, &out.q, &beside);
            let seen = v.atan2(u);
            if oblique {
                assert!((seen - turn).abs() < 0.01 * turn.abs(), "{seen} vs {turn}");
                // An oblique scope needs the pivots too.
                assert!((out.q[0] - Q0[0]).abs() > 1e-3);
            } else {
                // A 0 deg scope rolls in place about its optical axis: exactly, q4 only.
                assert!((axis - Vector3::z()).amax() < 1e-15);
                assert!((seen - turn).abs() < 1e-9, "{seen} vs {turn}");
                assert!((out.q[3] - (Q0[3] - turn)).abs() < 1e-9);
                assert!((out.q[0] - Q0[0]).abs() < 1e-12 && (out.q[1] - Q0[1]).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn fast_hands_are_velocity_limited_without_run_on() {
    let c = cfg();
    let kin = EndoscopeKinematics::new(&c.endoscope);
    let dt = f64::from(c.pipeline.cycle_period_us) * 1e-6;
    let max: [f64; 4] = c.endoscope.velocity_limits().map(|v| v * dt);
    let mut cc = CameraControl::new(&c);
    cc.enter(&Q0, &hands(&c, &home())).unwrap();
    // 5 cm left and 10 cm apart within one cycle.
    let jump = Grip {
        mid: home().mid - Vector3::x() * 0.05,
        sep: home().sep + 0.10,
        ..home()
    };
    let out = cc.step(&hands(&c, &jump)).unwrap();
    assert!(out.velocity_limited);
    let pan = c.camera_control.pan_scale_rad_per_m;
    let r = kin.fk(&Q0).r * Rotation3::new(Vector3::new(0.0, pan * 0.05, 0.0)).into_inner();
    let zoom = c.camera_control.zoom_scale_m_per_m * 0.10;
    let goal = kin.view_ik(&r, Q0[2] + zoom, &Q0).unwrap();
    let mut ratio = [0.0; 4];
    for k in 0..4 {
        let d = out.q[k] - Q0[k];
        assert!(
            d.abs() <= max[k] * (1.0 + 1e-12),
            "joint {k}: {d} > {}",
            max[k]
        );
        ratio[k] = d / (goal[k] - Q0[k]);
    }
    // One scale for the whole step: the joint-space direction is kept, one joint at its limit.
    assert!(
        ratio
            .iter()
            .all(|r| (r - ratio[0]).abs() < 1e-9 && *r > 0.0 && *r < 1.0)
    );
    assert!((0..4).any(|k| ((out.q[k] - Q0[k]).abs() - max[k]).abs() < 1e-15));
    // The hands stop: the camera stops too (the rest of the jump is dropped, not caught up).
    let still = cc.step(&hands(&c, &jump)).unwrap();
    assert_eq!(still.q, out.q);
    assert!(!still.velocity_limited);
}

#[test]
fn no_jump_at_entry() {
    let c = cfg();
    let mut cc = CameraControl::new(&c);
    // Hands anywhere on the console, the endoscope anywhere in its range.
    let odd = Grip {
        mid: Vector3::new(0.12, 0.21, -0.37),
        sep: 0.27,
        angle: 0.7,
    };
    let q = [-0.4, 0.3, 0.1, -1.2];
    cc.enter(&q, &hands(&c, &odd)).unwrap();
    let first = cc.step(&hands(&c, &odd)).unwrap();
    assert_eq!(first.q, q);
    // Leave, move the hands far while not in the mode, enter again there: still no jump.
    let moved = drive(
        &mut cc,
        &c,
        &odd,
        &Grip {
            mid: odd.mid + Vector3::new(0.01, 0.0, 0.0),
            ..odd
        },
        10,
    );
    cc.exit();
    assert!(!cc.is_active());
    let far = Grip {
        mid: Vector3::new(-0.2, 0.4, -0.3),
        sep: 0.5,
        angle: -0.4,
    };
    assert_eq!(cc.step(&hands(&c, &far)), Err(CameraError::NotActive));
    cc.enter(&moved.q, &hands(&c, &far)).unwrap();
    assert_eq!(cc.step(&hands(&c, &far)).unwrap().q, moved.q);
    assert_eq!(cc.target(), Some(moved.q));
}

#[test]
fn bad_hands_hold_and_resume_without_a_jump() {
    let c = cfg();
    let kin = EndoscopeKinematics::new(&c.endoscope);
    let mut cc = CameraControl::new(&c);
    cc.enter(&Q0, &hands(&c, &home())).unwrap();
    let mut bad = hands(&c, &home());
    bad[1].y = f64::NAN;
    assert_eq!(cc.step(&bad), Err(CameraError::NonFinite));
    assert_eq!(cc.target(), Some(Q0));
    // Finite but absurd positions overflow the hand geometry: refused the same way.
    let huge = [
        Vector3::new(-f64::MAX, 0.0, 0.0),
        Vector3::new(f64::MAX, 0.0, 0.0),
    ];
    assert_eq!(cc.step(&huge), Err(CameraError::NonFinite));
    assert_eq!(cc.target(), Some(Q0));
    // Meanwhile the hands moved 3 cm: the next valid sample is the new reference, no motion.
    let there = Grip {
        mid: home().mid + Vector3::x() * 0.03,
        ..home()
    };
    assert_eq!(cc.step(&hands(&c, &there)).unwrap().q, Q0);
    // Then 0.1 mm more moves the camera by 0.1 mm's worth only.
    let on = Grip {
        mid: there.mid + Vector3::x() * 1e-4,
        ..there
    };
    let out = cc.step(&hands(&c, &on)).unwrap();
    assert!(!out.velocity_limited);
    let turned = rotation_angle(&(kin.fk(&Q0).r.transpose() * kin.fk(&out.q).r));
    assert!((turned - c.camera_control.pan_scale_rad_per_m * 1e-4).abs() < 1e-9);
    // Hands too close together: refused, held, references captured again once apart.
    let close = Grip { sep: 0.01, ..on };
    let e = cc.step(&hands(&c, &close)).unwrap_err();
    assert!(
        matches!(e, CameraError::HandsTooClose { separation_m, min_m }
            if (separation_m - 0.01).abs() < 1e-12 && min_m == c.camera_control.min_hand_separation_m),
        "{e:?}"
    );
    assert_eq!(cc.step(&hands(&c, &home())).unwrap().q, out.q);
}

#[test]
fn a_joint_limit_holds_and_reversing_moves_back_at_once() {
    let c = straight();
    let lim = c.endoscope.yaw_range_rad[1];
    let q = [lim - 1e-3, 0.0, 0.0, 0.0];
    let mut cc = CameraControl::new(&c);
    cc.enter(&q, &hands(&c, &home())).unwrap();
    // Hands left: the camera turns right, q1 grows into its limit.
    let mut g = home();
    let mut refused = None;
    for _ in 0..20 {
        g.mid.x -= 1e-3;
        match cc.step(&hands(&c, &g)) {
            Ok(s) => assert!(s.q[0] <= lim),
            Err(e) => {
                refused = Some(e);
                break;
            }
        }
    }
    let e = refused.unwrap();
    assert!(
        matches!(
            e,
            CameraError::Endoscope(EndoscopeError::OutsideLimits { joint: 0, .. })
        ),
        "{e:?}"
    );
    assert_eq!(e.code(), 426);
    let held = cc.target().unwrap();
    // Reversing: the very next step moves back.
    g.mid.x += 1e-4;
    let back = cc.step(&hands(&c, &g)).unwrap();
    assert!(back.q[0] < held[0]);
}

#[test]
fn entry_refuses_bad_joints_and_hands() {
    let c = cfg();
    let mut cc = CameraControl::new(&c);
    let h = hands(&c, &home());
    assert_eq!(
        cc.enter(&[0.0, f64::NAN, 0.0, 0.0], &h),
        Err(CameraError::NonFinite)
    );
    let beyond = [0.0, 0.0, c.endoscope.insertion_range_m[1] + 0.01, 0.0];
    assert!(matches!(
        cc.enter(&beyond, &h),
        Err(CameraError::Endoscope(EndoscopeError::OutsideLimits {
            joint: 2,
            ..
        }))
    ));
    let close = hands(&c, &Grip { sep: 0.0, ..home() });
    assert!(matches!(
        cc.enter(&Q0, &close),
        Err(CameraError::HandsTooClose { .. })
    ));
    assert!(!cc.is_active());
    assert_eq!(cc.step(&h), Err(CameraError::NotActive));
}

#[test]
fn error_codes_are_unique_and_nonzero() {
    let all = [
        CameraError::NonFinite,
        CameraError::NotActive,
        CameraError::HandsTooClose {
            separation_m: 0.0,
            min_m: 0.0,
        },
        CameraError::NoSuchArm { arm: 2 },
    ];
    let mut codes: Vec<u32> = all.iter().map(CameraError::code).collect();
    codes.extend([301, 302, 303]);
    codes.extend(421..=426);
    let mut dedup = codes.clone();
    dedup.sort_unstable();
    dedup.dedup();
    assert_eq!(dedup.len(), codes.len());
    assert!(codes.iter().all(|c| *c != 0));
}

#[test]
fn the_default_registration_gives_r_es_identity_at_the_endoscope_home() {
    // At q = 0 the instrument frames are turned like the camera frame (config comments).
    let c = cfg();
    let f = CameraFrames::new(&c);
    for arm in 0..2 {
        let r = f.r_es(&[0.0; 4], arm).unwrap();
        assert!(
            max_abs(&(r - Matrix3::identity())) < 1e-12,
            "arm {arm}: {r}"
        );
    }
}

#[test]
fn g_es_is_the_slave_base_seen_from_the_camera() {
    let c = cfg();
    let f = CameraFrames::new(&c);
    let kin = f.kinematics();
    let q = [0.3, -0.2, 0.05, 1.1];
    for arm in 0..2 {
        let g = f.g_es(&q, arm).unwrap();
        let g_we = f.g_we(&q).unwrap();
        // g_WE g_ES = g_WS.
        let back = g_we.compose(&g);
        let g_ws = f.g_ws(arm).unwrap();
        assert!(max_abs(&(back.r - g_ws.r)) < 1e-12 && (back.p - g_ws.p).amax() < 1e-12);
        // The instrument's RCM (b, 0, 0) in S, seen from the camera, by hand: W coordinates of the
        // port, then into E through the endoscope FK in B.
        let rcm_s = Vector3::new(c.slave.b_m, 0.0, 0.0);
        let port_w = g_ws.apply(&rcm_s);
        let reg = &c.registration;
        let g_wb = Rigid {
            r: rpy(reg.endoscope_base_rpy_rad),
            p: Vector3::from(reg.endoscope_base_position_m),
        };
        let in_e = kin.fk(&q).inverse().apply(&g_wb.inverse().apply(&port_w));
        assert!((g.apply(&rcm_s) - in_e).amax() < 1e-12);
        // eq. 26's map is R_ES^-1 R_DM.
        let r_dm = rpy(c.teleop.monitor_from_master_rpy_rad[arm]);
        assert!(max_abs(&(f.map(&q, arm).unwrap() - g.r.transpose() * r_dm)) < 1e-15);
        assert!(max_abs(&(f.maps(&q).unwrap()[arm] - g.r.transpose() * r_dm)) < 1e-12);
    }
    // The registered ports are where the TOML says: 9 cm either side of the camera port.
    let port = |arm: usize| {
        f.g_ws(arm)
            .unwrap()
            .apply(&Vector3::new(c.slave.b_m, 0.0, 0.0))
    };
    assert!((port(0) - Vector3::new(-0.09, -0.04, 0.0)).amax() < 1e-12);
    assert!((port(1) - Vector3::new(0.09, -0.04, 0.0)).amax() < 1e-12);
    let reg = &c.registration;
    let endo_port =
        rpy(reg.endoscope_base_rpy_rad) * kin.rcm() + Vector3::from(reg.endoscope_base_position_m);
    assert!(endo_port.amax() < 1e-12);
    assert_eq!(f.g_es(&q, 2), Err(CameraError::NoSuchArm { arm: 2 }));
    assert_eq!(f.map(&q, 2), Err(CameraError::NoSuchArm { arm: 2 }));
    assert_eq!(
        f.maps(&[f64::NAN, 0.0, 0.0, 0.0]),
        Err(CameraError::NonFinite)
    );
    assert_eq!(
        f.g_es(&[0.0, 0.0, f64::INFINITY, 0.0], 0),
        Err(CameraError::NonFinite)
    );
}

/// The instrument joints that put arm `arm`'s tool point at `p_w` (in W) with the wrist
/// straight (eq. 14: the shaft from the RCM through the point).
fn reach(c: &Config, f: &CameraFrames, arm: usize, p_w: &Vector3<f64>) -> [f64; 6] {
    let p = f.g_ws(arm).unwrap().inverse().apply(p_w);
    let d = p - Vector3::new(c.slave.b_m, 0.0, 0.0);
    let s = d.normalize();
    let c2 = s.y.hypot(s.z);
    let t3 = d.norm() - c.slave.l4_m - c.slave.l5_m;
    [(-s.y).atan2(s.z), s.x.atan2(c2), t3, 0.0, 0.0, 0.0]
}

#[test]
fn intuition_survives_a_pan_and_a_90_deg_roll_of_the_endoscope() {
    // Registration defaults; the endoscope pans (hands 10 cm right: the view turns left) and
    // the image rolls by 90 deg (the hands' line turned 90 deg). Then a master motion to the
    // right on the monitor, mapped by eq. 26 with the new R_ES, moves each instrument tip to the
    // right in the new image, within 2 deg; with the constant R_ES of the configuration it
    // would not.
    let tilted = cfg()
        .with(|raw| raw.teleop.monitor_from_master_rpy_rad = [[0.3, -0.2, 0.5], [-0.1, 0.4, -0.6]])
        .unwrap();
    for c in [cfg(), tilted] {
        let f = CameraFrames::new(&c);
        let kin = f.kinematics();
        let slave = SlaveKinematics::new(&c.slave, &c.limits);
        let mut cc = CameraControl::new(&c);
        cc.enter(&[0.0; 4], &hands(&c, &home())).unwrap();
        let panned = Grip {
            mid: home().mid + Vector3::x() * 0.10,
            ..home()
        };
        let q_pan = drive(&mut cc, &c, &home(), &panned, 2000).q;
        let rolled = Grip {
            angle: core::f64::consts::FRAC_PI_2,
            ..panned
        };
        let q = drive(&mut cc, &c, &panned, &rolled, 4000).q;
        // The image did roll by 90 deg about the view point, and the view panned left.
        let roll = kin.fk(&q_pan).r.transpose() * kin.fk(&q).r;
        let axis = cc.roll_axis(&q_pan);
        let about = rot_exp(&axis, -core::f64::consts::FRAC_PI_2 / axis.z);
        assert!(max_abs(&(roll - about)) < 1e-6, "{roll}");
        // Seen on the monitor: the view point stays at the centre and the content about it
        // turned 90 deg clockwise, with the hands. The image of the neighbourhood of the view
        // point is the 2x2 map M (columns: the images of small x and y steps); its rotation
        // (polar part) is the image roll. An oblique scope's M also shears a little at this
        // large angle (the roll is exact to first order, see the module docs): within 3 deg.
        let w = c.camera_control.view_point_distance_m;
        let g_pan = kin.fk(&q_pan);
        let (u, v, _) = project(kin, &q, &g_pan.apply(&Vector3::new(0.0, 0.0, w)));
        assert!(u.abs() < 1e-9 && v.abs() < 1e-9);
        let eps = 1e-6;
        let (mx0, mx1, _) = project(kin, &q, &g_pan.apply(&Vector3::new(eps, 0.0, w)));
        let (my0, my1, _) = project(kin, &q, &g_pan.apply(&Vector3::new(0.0, eps, w)));
        let seen = (mx1 - my0).atan2(mx0 + my1);
        assert!(
            (seen - core::f64::consts::FRAC_PI_2).abs() < 3f64.to_radians(),
            "{} deg",
            seen.to_degrees()
        );
        assert!(
            kin.fk(&q_pan)
                .r
                .column(2)
                .dot(&kin.fk(&[0.0; 4]).r.column(0))
                < -0.1
        );

        let g_we = f.g_we(&q).unwrap();
        let kp = c.teleop.motion_scale;
        for arm in 0..2 {
            // The tip 8 cm in front of the camera, 1.5 cm to its side of the image centre.
            let side = if arm == 0 { -0.015 } else { 0.015 };
            let p_w = g_we.apply(&Vector3::new(side, 0.0, 0.08));
            let q_inst = reach(&c, &f, arm, &p_w);
            slave.check_joints(&q_inst).unwrap();
            let start = slave.fk(&q_inst);
            // 5 mm to the right on the monitor, as the master sees it: dP_M = R_DM^T x_D.
            let r_dm = rpy(c.teleop.monitor_from_master_rpy_rad[arm]);
            let dp_m = r_dm.transpose() * Vector3::new(0.005, 0.0, 0.0);
            let g_es = f.g_es(&q, arm).unwrap();
            let image_dir = |map: &Matrix3<f64>| {
                // eq. 26, position: P_ST,i = P_ST,i-1 + Kp R_ES^-1 R_DM dP_MH.
                let target = Rigid {
                    r: start.r,
                    p: start.p + map * dp_m * kp,
                };
                let sol = slave.ik(&target, &q_inst).unwrap();
                let (a, b) = (g_es.apply(&start.p), g_es.apply(&slave.fk(&sol).p));
                assert!(a.z > 0.0 && b.z > 0.0, "the tip is in front of the camera");
                // In the camera frame, and as the pinhole image motion.
                let d3 = b - a;
                let duv = Vector3::new(b.x / b.z - a.x / a.z, b.y / b.z - a.y / a.z, 0.0);
                (d3.angle(&Vector3::x()), duv.angle(&Vector3::x()))
            };
            let (off3, off_img) = image_dir(&f.map(&q, arm).unwrap());
            let two_deg = 2f64.to_radians();
            assert!(
                off3 < two_deg && off_img < two_deg,
                "arm {arm}: {off3} {off_img} rad"
            );
            // R_ES of the endoscope's home is the wrong map after the roll.
            let constant = f.r_es(&[0.0; 4], arm).unwrap().transpose() * r_dm;
            let (bad3, _) = image_dir(&constant);
            assert!(bad3 > 45f64.to_radians(), "arm {arm}: {bad3} rad");
        }
    }
}
