//! Per-cycle cost of the endoscope functions: the holder's pose IK and view IK, the eq. 26 map
//! R_ES^-1 R_DM of both instrument arms from the registration and the endoscope joints, and one
//! camera-control step (hands in, endoscope joint targets out). All run every 1 kHz cycle when
//! integrated; the target is a few microseconds at most in total.
//!
//! Run: `cargo bench -p microhand-teleop --bench camera`.

use criterion::{Criterion, criterion_group, criterion_main};
use microhand_slave_ik::endoscope::EndoscopeKinematics;
use microhand_teleop::camera::{CameraControl, CameraFrames};
use microhand_types::config::Config;
use nalgebra::Vector3;
use std::hint::black_box;

fn benches(c: &mut Criterion) {
    let Ok(cfg) = Config::default_description() else {
        return;
    };
    let kin = EndoscopeKinematics::new(&cfg.endoscope);
    let q = [0.3, -0.2, 0.05, 1.1];
    let g = kin.fk(&q);
    c.bench_function("endoscope_ik", |b| {
        b.iter(|| kin.ik(black_box(&g), black_box(&q)))
    });
    c.bench_function("endoscope_view_ik", |b| {
        b.iter(|| kin.view_ik(black_box(&g.r), black_box(q[2]), black_box(&q)))
    });
    let frames = CameraFrames::new(&cfg);
    c.bench_function("eq26_maps_both_arms", |b| {
        b.iter(|| frames.maps(black_box(&q)))
    });
    let mut cc = CameraControl::new(&cfg);
    let home = [Vector3::new(0.2, -0.25, 0.0), Vector3::new(0.2, -0.25, 0.0)];
    if cc.enter(&q, &home).is_err() {
        return;
    }
    // Hands oscillating by 0.1 mm: pan, zoom and roll increments every cycle, within limits.
    let mut flip = false;
    c.bench_function("camera_control_step", |b| {
        b.iter(|| {
            flip = !flip;
            let d = if flip { 1e-4 } else { -1e-4 };
            let hands = [
                home[0] + Vector3::new(d, 0.5 * d, 0.0),
                home[1] + Vector3::new(2.0 * d, -d, 0.0),
            ];
            cc.step(black_box(&hands))
        })
    });
}

criterion_group!(camera, benches);
criterion_main!(camera);
