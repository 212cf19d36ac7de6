//! `microhand experiment tracking`: the paper's tracking response experiment (Table 1, Figure 15)
//! on the real pipeline.
//!
//! What it does: starts `microhand up` as a child process on a private service prefix with the
//! scripted washer pick-and-place master motion (`synthetic washer`) and the simulated drives,
//! records through its own iceoryx2 observer node, from the first cycle in which the right arm
//! is engaged and for one full script loop (20 s, `--duration`), the desired and the actual
//! trajectory of each actuator of the moving (right) arm, then stops the child cleanly and checks
//! that no iceoryx2 node or service of the prefix is left.
//!
//! * **desired** of cycle k: the slave IK's `JointSample.arms[1].actuators` (theta1, d, l, theta4,
//!   theta5, theta6; eqs. 15-16), the joint-space command computed from the master;
//! * **actual** of cycle k: the drives' position actual values (0x6064) in the CAN egress's
//!   `FeedbackSample` of header seq k (`drives[7..14]`), mapped back through the drive
//!   transmissions and, for the wrist, eq. 27 inverted ([`FeedbackDecoder::actuators`]).
//!
//! **Alignment** (why seq k against seq k, no shift): the feedback sample of seq k is published by
//! the egress in the step that sends the command of cycle k; the positions in it are the TPDOs
//! answering the SYNC of cycle k-1, i.e. the shafts' positions at the end of cycle k-1 = the
//! start of cycle k, the moment command k reaches the drives. The desired value of seq k is the
//! master's command for that same instant (acquired at the start of cycle k, within the
//! pipeline's sub-millisecond latency). So both are the same instant of time, as in the paper's
//! Figure 15 (commanded and measured trajectories against one time axis), and the error includes
//! every lag of the loop: the one cycle the command needs to reach the drive and the drive's own
//! following error. Comparing desired k-1 against that feedback would only measure the drive's
//! following error of the target it was given; it is reported separately for information
//! (`summary.json`, "drive following error"), never as the result.
//!
//! **Validity**: the result is only a tracking measurement when the drives followed the command.
//! Short quick stops (the egress's reaction to a late cycle on an overloaded host) are kept in the
//! data, as they are part of how the system tracks; a stop longer than [`MAX_STOP_S`] (a latched
//! e-stop) or more than [`MAX_NOT_MOVING`] of the window without motion makes the run invalid.
//! An invalid run is repeated up to `--attempts` times (each reason is logged and listed in
//! `summary.json`, its log kept as `up-invalid-N.log`); when none is valid: no `rms.json`, an
//! error (exit 2). Exit 0: every RMS error below the paper's; 1: one is not.
//!
//! Outputs in `--out DIR`: `rms.json` (the six RMS errors, deg and mm), `tracking.csv` (time,
//! desired and actual per actuator), `tracking.svg` (six panels like Figure 15),
//! `summary.json` (the measured and paper values, the alignment, counts) and `up.log` (the
//! child's log).

use anyhow::{Context, bail};
use microhand_latency::svg::escape;
use microhand_tendon::stage::FeedbackDecoder;
use microhand_types::config::{MasterSource, RawConfig};
use microhand_types::ipc::{self, Inlet};
use microhand_types::sample::{DRIVES_PER_ARM, FeedbackSample, JointSample, flags};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The arm that moves in the washer task (right).
pub const ARM: usize = 1;
/// Actuator names, JointArm::actuators order (the keys of `rms.json` without the unit).
pub const NAMES: [&str; 6] = ["theta1", "d", "l", "theta4", "theta5", "theta6"];
/// Units of the table (rotations in degrees, translations in millimetres).
pub const UNITS: [&str; 6] = ["deg", "mm", "mm", "deg", "deg", "deg"];
/// The paper's Table 1: RMS tracking error per joint (deg, mm, mm, deg, deg, deg).
pub const PAPER_RMS: [f64; 6] = [0.0850, 0.1350, 0.0601, 0.1986, 0.2250, 0.2968];
/// One loop of the washer script, s.
pub const WASHER_LOOP_S: f64 = 20.0;

/// Factor from SI (rad, m) to the table's units.
fn to_unit(i: usize) -> f64 {
    if UNITS[i] == "deg" {
        180.0 / core::f64::consts::PI
    } else {
        1000.0
    }
}

/// The `rms.json` key of actuator `i`, e.g. `theta1_deg`.
pub fn key(i: usize) -> String {
    format!("{}_{}", NAMES[i], UNITS[i])
}

/// `microhand experiment` subcommands.
#[derive(clap::Subcommand, Debug, Clone)]
pub enum ExperimentCmd {
    /// Tracking response (Table 1, Figure 15): the washer task on the real pipeline, desired vs
    /// actual actuator trajectories of the right arm, RMS errors against the paper's.
    Tracking(TrackingArgs),
}

/// `microhand experiment tracking` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct TrackingArgs {
    /// Configuration file (default: the built-in config/microhand-a.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output directory for rms.json, tracking.csv, tracking.svg, summary.json, up.log.
    #[arg(long, default_value = "microhand-tracking")]
    pub out: PathBuf,
    /// Seconds recorded after engagement (default: one full loop of the washer script).
    #[arg(long, default_value_t = WASHER_LOOP_S)]
    pub duration: f64,
    /// Service prefix of the private pipeline (default: `exp<pid>`).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Runs of the pipeline allowed to obtain one valid window: a run whose drives were stopped
    /// (a latched e-stop, e.g. a missed deadline on an overloaded host) measures nothing and is
    /// repeated, its reason logged and kept in summary.json.
    #[arg(long, default_value_t = 1)]
    pub attempts: u32,
}

/// One paired cycle: time since engagement, desired and actual actuators (SI units).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// Master cycle number.
    pub seq: u64,
    /// Time since the first engaged cycle (master acquisition clock), s.
    pub t_s: f64,
    /// Desired actuators (rad, m, m, rad, rad, rad).
    pub desired: [f64; 6],
    /// Actual actuators, same units.
    pub actual: [f64; 6],
}

/// The result of pairing desired and actual trajectories.
#[derive(Debug, Clone, PartialEq)]
pub struct Analysis {
    /// Paired cycles, seq order.
    pub rows: Vec<Row>,
    /// Cycles of the window.
    pub window_cycles: u64,
    /// RMS of desired(k) - actual(k), table units (the result).
    pub rms: [f64; 6],
    /// Largest |desired(k) - actual(k)|, table units.
    pub max_abs: [f64; 6],
    /// RMS of desired(k-1) - actual(k): the drives' following error of the target they were
    /// given, without the one-cycle transport (information only), table units.
    pub rms_drive_following: [f64; 6],
    /// Paired cycles in which the egress was not moving the drives (hold or quick stop).
    pub not_moving: usize,
    /// Longest run of consecutive paired cycles without motion (an e-stop shows here).
    pub longest_stop: usize,
    /// Paired cycles whose feedback had a stale (not fresh) TPDO on one of the arm's drives.
    pub stale: usize,
    /// Largest motor speed seen, per drive of the arm, encoder counts/s (from consecutive
    /// fresh actual counts).
    pub max_motor_speed_counts_s: [f64; DRIVES_PER_ARM],
}

fn rms_of(sum_sq: &[f64; 6], n: usize) -> [f64; 6] {
    let mut out = [0.0; 6];
    if n > 0 {
        for i in 0..6 {
            out[i] = (sum_sq[i] / n as f64).sqrt() * to_unit(i);
        }
    }
    out
}

/// Pairs the desired actuators of each joint sample of seq in `[seq0, seq0 + cycles)` with the
/// decoded feedback of the same seq (module docs: same instant), and computes the errors.
pub fn analyse(
    joints: &[JointSample],
    feedback: &[FeedbackSample],
    decoder: &FeedbackDecoder,
    seq0: u64,
    cycles: u64,
    cycle_s: f64,
) -> Analysis {
    let in_window = |s: u64| s >= seq0 && s < seq0 + cycles;
    let desired: HashMap<u64, (&JointSample, [f64; 6])> = joints
        .iter()
        .filter(|j| in_window(j.header.seq) || j.header.seq + 1 == seq0)
        .map(|j| (j.header.seq, (j, j.arms[ARM].actuators)))
        .collect();
    let t0 = desired.get(&seq0).map(|(j, _)| j.header.t_acquire_ns);
    let mut rows = Vec::with_capacity(feedback.len());
    let mut not_moving = 0;
    let mut run = 0usize;
    let mut longest_stop = 0usize;
    let mut stale = 0;
    let mut sum_sq = [0.0; 6];
    let mut lag_sq = [0.0; 6];
    let mut lag_n = 0usize;
    let mut max_abs = [0.0_f64; 6];
    let mut fbs: Vec<&FeedbackSample> = feedback
        .iter()
        .filter(|f| in_window(f.header.seq))
        .collect();
    fbs.sort_by_key(|f| f.header.seq);
    fbs.dedup_by_key(|f| f.header.seq);
    let mut max_speed = [0.0_f64; DRIVES_PER_ARM];
    let mut prev_counts: Option<(u64, [i32; DRIVES_PER_ARM])> = None;
    for fb in fbs {
        let seq = fb.header.seq;
        let Some((j, d)) = desired.get(&seq) else {
            continue;
        };
        let mut counts = [0i32; DRIVES_PER_ARM];
        let mut fresh = true;
        for (k, c) in counts.iter_mut().enumerate() {
            let drive = &fb.drives[ARM * DRIVES_PER_ARM + k];
            *c = drive.actual_counts;
            fresh &= drive.fresh == 1;
        }
        let Some((a, _grip)) = decoder.actuators(&counts) else {
            continue;
        };
        if let Some((ps, pc)) = prev_counts
            && ps + 1 == seq
            && fresh
        {
            for k in 0..DRIVES_PER_ARM {
                let v = f64::from(counts[k] - pc[k]).abs() / cycle_s;
                max_speed[k] = max_speed[k].max(v);
            }
        }
        prev_counts = fresh.then_some((seq, counts));
        if fb.moving == 0 {
            not_moving += 1;
            run += 1;
            longest_stop = longest_stop.max(run);
        } else {
            run = 0;
        }
        if !fresh {
            stale += 1;
        }
        for i in 0..6 {
            let e = d[i] - a[i];
            sum_sq[i] += e * e;
            max_abs[i] = max_abs[i].max(e.abs() * to_unit(i));
        }
        if let Some((_, dp)) = seq.checked_sub(1).and_then(|p| desired.get(&p)) {
            for i in 0..6 {
                let e = dp[i] - a[i];
                lag_sq[i] += e * e;
            }
            lag_n += 1;
        }
        let t_s = match t0 {
            Some(t0) => (j.header.t_acquire_ns as f64 - t0 as f64) * 1e-9,
            None => (seq - seq0) as f64 * cycle_s,
        };
        rows.push(Row {
            seq,
            t_s,
            desired: *d,
            actual: a,
        });
    }
    let n = rows.len();
    Analysis {
        window_cycles: cycles,
        rms: rms_of(&sum_sq, n),
        max_abs,
        rms_drive_following: rms_of(&lag_sq, lag_n),
        not_moving,
        longest_stop,
        stale,
        max_motor_speed_counts_s: max_speed,
        rows,
    }
}

/// The trajectories as CSV: `t_s,seq` then desired and actual per actuator, table units.
pub fn csv(rows: &[Row]) -> String {
    let mut s = String::with_capacity(rows.len() * 200 + 256);
    s.push_str("t_s,seq");
    for i in 0..6 {
        let _ = write!(
            s,
            ",{n}_desired_{u},{n}_actual_{u}",
            n = NAMES[i],
            u = UNITS[i]
        );
    }
    s.push('\n');
    for r in rows {
        let _ = write!(s, "{:.6},{}", r.t_s, r.seq);
        for i in 0..6 {
            let f = to_unit(i);
            let _ = write!(s, ",{:.6},{:.6}", r.desired[i] * f, r.actual[i] * f);
        }
        s.push('\n');
    }
    s
}

fn nice_step(span: f64, target: f64) -> f64 {
    let raw = (span / target).max(1e-12);
    let mag = 10_f64.powf(raw.log10().floor());
    let norm = raw / mag;
    let f = if norm <= 1.0 {
        1.0
    } else if norm <= 2.0 {
        2.0
    } else if norm <= 5.0 {
        5.0
    } else {
        10.0
    };
    f * mag
}

fn fmt_tick(v: f64, step: f64) -> String {
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    let v = if v.abs() < step * 1e-6 { 0.0 } else { v };
    format!("{v:.decimals$}")
}

/// A y axis: nice step, lower and upper bound covering `[lo, hi]`.
fn axis(lo: f64, hi: f64, target: f64) -> (f64, f64, f64) {
    let (mut lo, mut hi) = if lo.is_finite() && hi.is_finite() {
        (lo, hi)
    } else {
        (-1.0, 1.0)
    };
    if hi - lo < 1e-9 {
        lo -= 0.5;
        hi += 0.5;
    }
    let step = nice_step(hi - lo, target);
    (step, (lo / step).floor() * step, (hi / step).ceil() * step)
}

/// Ticks from `lo` to `hi` by `step`.
fn ticks(lo: f64, hi: f64, step: f64) -> impl Iterator<Item = f64> {
    let n = ((hi - lo) / step + 1e-6).floor() as usize;
    (0..=n).map(move |k| lo + k as f64 * step)
}

/// Six panels (3 rows x 2 columns) of desired (solid) and actual (dashed) trajectory against
/// time, like the paper's Figure 15, each titled with its RMS error; the error desired - actual
/// is drawn in grey against the right-hand axis (its own scale, min/max per plotted point so that
/// no spike is lost). Hand-written SVG, every text escaped: well-formed XML.
pub fn svg(title: &str, rows: &[Row], rms: &[f64; 6]) -> String {
    const COLS: usize = 2;
    const TOP: f64 = 80.0;
    const PANEL_H: f64 = 260.0;
    const PANEL_W: f64 = 470.0;
    const LEFT: f64 = 80.0;
    const GAP_X: f64 = 150.0;
    const GAP_Y: f64 = 60.0;
    const W: f64 = LEFT + 2.0 * PANEL_W + GAP_X + 80.0;
    const H: f64 = TOP + 3.0 * PANEL_H + 2.0 * GAP_Y + 50.0;
    const GREY: &str = "#7f7f7f";
    let stride = (rows.len() / 2000).max(1);
    let t_max = rows.last().map_or(1.0, |r| r.t_s.max(1e-3));
    let mut s = String::new();
    let _ = writeln!(s, r#"<?xml version="1.0" encoding="UTF-8"?>"#);
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(
        s,
        r#"<rect x="0" y="0" width="{W}" height="{H}" fill="white"/>"#
    );
    let _ = writeln!(
        s,
        r#"<text x="{}" y="28" text-anchor="middle" font-size="16">{}</text>"#,
        W / 2.0,
        escape(title)
    );
    for (k, (colour, dash, label)) in [
        ("#1f77b4", "", "desired (slave IK command, cycle k)"),
        (
            "#d62728",
            r#" stroke-dasharray="6 3""#,
            "actual (drive feedback, cycle k)",
        ),
        (GREY, "", "error desired - actual (right axis)"),
    ]
    .iter()
    .enumerate()
    {
        let x = W / 2.0 - 450.0 + 320.0 * k as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{x:.1}" y1="48" x2="{:.1}" y2="48" stroke="{colour}" stroke-width="2"{dash}/><text x="{:.1}" y="52">{}</text>"#,
            x + 30.0,
            x + 36.0,
            escape(label)
        );
    }
    for i in 0..6 {
        let f = to_unit(i);
        let x0 = LEFT + (i % COLS) as f64 * (PANEL_W + GAP_X);
        let y0 = TOP + (i / COLS) as f64 * (PANEL_H + GAP_Y);
        let (mut lo, mut hi, mut e_max) = (f64::INFINITY, f64::NEG_INFINITY, 0.0_f64);
        for r in rows {
            for v in [r.desired[i] * f, r.actual[i] * f] {
                lo = lo.min(v);
                hi = hi.max(v);
            }
            e_max = e_max.max(((r.desired[i] - r.actual[i]) * f).abs());
        }
        let (step, y_lo, y_hi) = axis(lo, hi, 5.0);
        let e_max = if e_max > 0.0 { e_max } else { 1e-3 };
        let (e_step, e_lo, e_hi) = axis(-e_max, e_max, 4.0);
        let sx = |t: f64| x0 + (t / t_max).clamp(0.0, 1.0) * PANEL_W;
        let sy = |v: f64| y0 + PANEL_H - ((v - y_lo) / (y_hi - y_lo)).clamp(0.0, 1.0) * PANEL_H;
        let se = |v: f64| y0 + PANEL_H - ((v - e_lo) / (e_hi - e_lo)).clamp(0.0, 1.0) * PANEL_H;
        let t_step = nice_step(t_max, 8.0);
        let _ = writeln!(s, r##"<g stroke="#dddddd" stroke-width="1">"##);
        for y in ticks(y_lo, y_hi, step) {
            let py = sy(y);
            let _ = writeln!(
                s,
                r#"<line x1="{x0:.2}" y1="{py:.2}" x2="{:.2}" y2="{py:.2}"/>"#,
                x0 + PANEL_W
            );
        }
        for t in ticks(0.0, t_max, t_step) {
            let px = sx(t);
            let _ = writeln!(
                s,
                r#"<line x1="{px:.2}" y1="{y0:.2}" x2="{px:.2}" y2="{:.2}"/>"#,
                y0 + PANEL_H
            );
        }
        let _ = writeln!(s, "</g>");
        let _ = writeln!(
            s,
            r#"<rect x="{x0:.2}" y="{y0:.2}" width="{PANEL_W}" height="{PANEL_H}" fill="none" stroke="black"/>"#
        );
        for y in ticks(y_lo, y_hi, step) {
            let _ = writeln!(
                s,
                r#"<text x="{:.2}" y="{:.2}" text-anchor="end">{}</text>"#,
                x0 - 6.0,
                sy(y) + 4.0,
                escape(&fmt_tick(y, step))
            );
        }
        for e in ticks(e_lo, e_hi, e_step) {
            let _ = writeln!(
                s,
                r#"<text x="{:.2}" y="{:.2}" fill="{GREY}">{}</text>"#,
                x0 + PANEL_W + 6.0,
                se(e) + 4.0,
                escape(&fmt_tick(e, e_step))
            );
        }
        for t in ticks(0.0, t_max, t_step) {
            let _ = writeln!(
                s,
                r#"<text x="{:.2}" y="{:.2}" text-anchor="middle">{}</text>"#,
                sx(t),
                y0 + PANEL_H + 15.0,
                escape(&fmt_tick(t, t_step))
            );
        }
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" text-anchor="middle" font-size="13">{}</text>"#,
            x0 + PANEL_W / 2.0,
            y0 - 8.0,
            escape(&format!(
                "{} ({}): RMS error {:.4} {} (paper {:.4})",
                NAMES[i], UNITS[i], rms[i], UNITS[i], PAPER_RMS[i]
            ))
        );
        let cy = y0 + PANEL_H / 2.0;
        let lx = x0 - 55.0;
        let _ = writeln!(
            s,
            r#"<text x="{lx:.2}" y="{cy:.2}" text-anchor="middle" transform="rotate(-90 {lx:.2} {cy:.2})">{}</text>"#,
            escape(&format!("{} ({})", NAMES[i], UNITS[i]))
        );
        let rx = x0 + PANEL_W + 62.0;
        let _ = writeln!(
            s,
            r#"<text x="{rx:.2}" y="{cy:.2}" text-anchor="middle" fill="{GREY}" transform="rotate(90 {rx:.2} {cy:.2})">{}</text>"#,
            escape(&format!("error ({})", UNITS[i]))
        );
        let _ = writeln!(
            s,
            r#"<text x="{:.2}" y="{:.2}" text-anchor="middle">time since engagement (s)</text>"#,
            x0 + PANEL_W / 2.0,
            y0 + PANEL_H + 32.0
        );
        // The error first (behind), as a min/max envelope per plotted point.
        let mut pts = String::new();
        for chunk in rows.chunks(stride) {
            let (mut a, mut b) = (f64::INFINITY, f64::NEG_INFINITY);
            for r in chunk {
                let e = (r.desired[i] - r.actual[i]) * f;
                a = a.min(e);
                b = b.max(e);
            }
            let t = chunk[0].t_s;
            let _ = write!(pts, "{:.2},{:.2} {:.2},{:.2} ", sx(t), se(a), sx(t), se(b));
        }
        if !pts.is_empty() {
            let _ = writeln!(
                s,
                r#"<polyline fill="none" stroke="{GREY}" stroke-width="0.8" points="{}"/>"#,
                pts.trim_end()
            );
        }
        for (colour, dash, actual) in [
            ("#1f77b4", "", false),
            ("#d62728", r#" stroke-dasharray="6 3""#, true),
        ] {
            let mut pts = String::new();
            let mut push = |r: &Row| {
                let v = if actual { r.actual[i] } else { r.desired[i] } * f;
                let _ = write!(pts, "{:.2},{:.2} ", sx(r.t_s), sy(v));
            };
            for r in rows.iter().step_by(stride) {
                push(r);
            }
            if let Some(last) = rows.last()
                && !(rows.len() - 1).is_multiple_of(stride)
            {
                push(last);
            }
            if !pts.is_empty() {
                let _ = writeln!(
                    s,
                    r#"<polyline fill="none" stroke="{colour}" stroke-width="1.5"{dash} points="{}"/>"#,
                    pts.trim_end()
                );
            }
        }
    }
    let _ = writeln!(s, "</svg>");
    s
}

/// The printed table: measured RMS next to the paper's Table 1.
pub fn table(a: &Analysis) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "tracking RMS error, right arm, desired(k) vs actual(k) at the same instant, {} of {} cycles paired",
        a.rows.len(),
        a.window_cycles
    );
    let _ = writeln!(
        s,
        "{:<14} {:>12} {:>16} {:>12} {:>22}",
        "actuator", "measured", "paper Table 1", "max |error|", "drive following error"
    );
    for i in 0..6 {
        let verdict = if a.rms[i] < PAPER_RMS[i] {
            "below"
        } else {
            "ABOVE"
        };
        let _ = writeln!(
            s,
            "{:<14} {:>12.4} {:>16.4} {:>12.4} {:>22.4}   {verdict}",
            format!("{} ({})", NAMES[i], UNITS[i]),
            a.rms[i],
            PAPER_RMS[i],
            a.max_abs[i],
            a.rms_drive_following[i]
        );
    }
    s
}

/// Sends `sig` to the child's process group: `microhand up` itself and whatever it started in its
/// own group (a `cargo build` of the service binaries); the pipeline processes have their own
/// groups and are stopped by `up` in its ordered shutdown.
fn signal_group(child: &Child, sig: i32) {
    if let Ok(pid) = i32::try_from(child.id()) {
        // SAFETY: kill(2) on the process group of our own child (created with process_group(0),
        // so its id is the child's pid); no memory involved.
        unsafe {
            libc::kill(-pid, sig);
        }
    }
}

/// Stops the child with SIGTERM (its own ordered shutdown), waits up to 30 s, then kills it.
/// Returns the exit code (None when killed or signalled).
fn stop_child(child: &mut Child) -> Option<i32> {
    if let Ok(Some(st)) = child.try_wait() {
        signal_group(child, libc::SIGTERM);
        return st.code();
    }
    signal_group(child, libc::SIGTERM);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        match child.try_wait() {
            Ok(Some(st)) => return st.code(),
            Ok(None) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(20)),
            _ => {
                tracing::warn!("microhand up did not stop on SIGTERM within 30 s, killing it");
                signal_group(child, libc::SIGKILL);
                return child.wait().ok().and_then(|s| s.code());
            }
        }
    }
}

/// What was recorded from the running pipeline.
struct Recording {
    joints: Vec<JointSample>,
    feedback: Vec<FeedbackSample>,
    seq0: u64,
}

/// Records JOINTS and FEEDBACK until `cycles` cycles after the first engaged cycle of the right
/// arm. `Ok(Err(why))`: no valid window (no engagement, the drives stopped, the window took too
/// long); `Err`: the child exited, an interruption or an IPC error.
fn record(
    prefix: &str,
    cycles: u64,
    cycle_s: f64,
    child: &mut Child,
    term: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<Result<Recording, String>> {
    let node = ipc::node(prefix, "experiment-observer")?;
    let joints = Inlet::<JointSample>::open(&node, prefix, &ipc::JOINTS, None)?;
    let feedback = Inlet::<FeedbackSample>::open(&node, prefix, &ipc::FEEDBACK, None)?;
    let n = usize::try_from(cycles).unwrap_or(0) + 2000;
    let mut rec = Recording {
        joints: Vec::with_capacity(n),
        feedback: Vec::with_capacity(n),
        seq0: 0,
    };
    let mut seq0: Option<u64> = None;
    let start = Instant::now();
    // The washer script releases the clutch 1 s after the master starts; a pipeline that has not
    // engaged long after that is held by a latched e-stop.
    let engage_timeout = Duration::from_secs(20);
    let window_timeout = Duration::from_secs_f64(cycles as f64 * cycle_s * 2.0 + 10.0);
    let mut engaged_at = None;
    let mut stopped = 0u64;
    loop {
        feedback.wait(Duration::from_millis(2));
        while let Some(j) = joints.receive()? {
            if seq0.is_none() && j.arms[ARM].flags & flags::ENGAGED != 0 {
                seq0 = Some(j.header.seq);
                engaged_at = Some(Instant::now());
                tracing::info!(seq = j.header.seq, "right arm engaged: recording");
            }
            if seq0.is_some() {
                rec.joints.push(j);
            } else {
                // Keep the cycle before engagement too (the drive-following reference).
                rec.joints.clear();
                rec.joints.push(j);
            }
        }
        let mut last_fb = None;
        while let Some(f) = feedback.receive()? {
            if seq0.is_some() {
                rec.feedback.push(f);
                stopped = if f.moving == 0 { stopped + 1 } else { 0 };
            }
            last_fb = Some(f.header.seq);
        }
        if stopped as f64 * cycle_s > 2.0 * MAX_STOP_S {
            return Ok(Err(format!(
                "the drives stopped following {:.1} s after engagement and did not resume \
                 (a latched e-stop?)",
                (rec.feedback.len() as u64).saturating_sub(stopped) as f64 * cycle_s
            )));
        }
        if let (Some(s0), Some(l)) = (seq0, last_fb)
            && l >= s0 + cycles
        {
            rec.seq0 = s0;
            return Ok(Ok(rec));
        }
        if shell_terminating(term) {
            bail!("interrupted");
        }
        if let Ok(Some(st)) = child.try_wait() {
            bail!("microhand up exited during the recording ({st})");
        }
        match engaged_at {
            None if start.elapsed() > engage_timeout => {
                return Ok(Err(format!(
                    "the right arm did not engage within {engage_timeout:?} (a latched e-stop?)"
                )));
            }
            Some(t) if t.elapsed() > window_timeout => {
                return Ok(Err(format!(
                    "the {cycles}-cycle window was not complete after {window_timeout:?}"
                )));
            }
            _ => {}
        }
    }
}

fn shell_terminating(term: &std::sync::atomic::AtomicBool) -> bool {
    microhand_runtime::process::terminating(term)
}

/// Starts `microhand up` (this very binary) on `prefix` with the washer script; returns the child
/// once it printed its ready line. Its stderr (the pipeline's log) goes to `log`.
fn start_up(
    cfg_path: Option<&Path>,
    prefix: &str,
    run_dir: &Path,
    log: &Path,
    backstop_s: f64,
    term: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<Child> {
    let me = std::env::current_exe()?;
    let log_file = std::fs::File::create(log).with_context(|| format!("log {}", log.display()))?;
    let mut cmd = Command::new(&me);
    cmd.arg("up");
    if let Some(p) = cfg_path {
        cmd.arg("--config").arg(p);
    }
    cmd.args(["--source", "synthetic", "washer", "--prefix", prefix])
        .arg("--run-dir")
        .arg(run_dir)
        .arg("--duration")
        .arg(format!("{backstop_s:.0}"))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::from(log_file));
    {
        use std::os::unix::process::CommandExt;
        // Own process group: a terminal's Ctrl-C reaches only this process, which then stops the
        // pipeline in order; if this process dies, the kernel stops the pipeline (PDEATHSIG).
        cmd.process_group(0);
        // SAFETY: prctl is async-signal-safe; it only sets this child's parent-death signal.
        unsafe {
            cmd.pre_exec(|| {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                Ok(())
            });
        }
    }
    let mut child = cmd
        .spawn()
        .with_context(|| format!("cannot start {} up", me.display()))?;
    let (tx, rx) = std::sync::mpsc::channel::<()>();
    if let Some(out) = child.stdout.take() {
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if line.trim() == microhand_runtime::process::READY_LINE {
                    let _ = tx.send(());
                }
            }
        });
    }
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        if rx.recv_timeout(Duration::from_millis(50)).is_ok() {
            return Ok(child);
        }
        if let Ok(Some(st)) = child.try_wait() {
            bail!(
                "microhand up exited during start-up ({st}); see {}",
                log.display()
            );
        }
        if Instant::now() > deadline {
            stop_child(&mut child);
            bail!(
                "microhand up was not ready within 120 s; see {}",
                log.display()
            );
        }
        if shell_terminating(term) {
            stop_child(&mut child);
            bail!("interrupted during start-up");
        }
    }
}

/// Longest stop of the drives a valid run may contain, s: a quick stop and re-enable after a late
/// cycle takes a few tens of ms; a latched e-stop stops the drives for the rest of the run.
pub const MAX_STOP_S: f64 = 0.2;
/// Largest fraction of the window a valid run may spend with the drives not following.
pub const MAX_NOT_MOVING: f64 = 0.05;

/// Why the run does not measure tracking (the drives did not follow the command), or None.
pub fn validity(a: &Analysis, cycle_s: f64) -> Option<String> {
    let n = a.rows.len().max(1);
    if a.longest_stop as f64 * cycle_s > MAX_STOP_S {
        return Some(format!(
            "the drives stopped following for {:.3} s in a row (e-stop or quick stop)",
            a.longest_stop as f64 * cycle_s
        ));
    }
    if a.not_moving as f64 > MAX_NOT_MOVING * n as f64 {
        return Some(format!(
            "the drives did not follow in {} of {n} cycles (quick stops)",
            a.not_moving
        ));
    }
    None
}

fn json_row(v: &[f64; 6]) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for (i, x) in v.iter().enumerate() {
        m.insert(key(i), serde_json::json!(x));
    }
    serde_json::Value::Object(m)
}

/// One run of the pipeline: starts `microhand up`, records, stops it and checks that it exited
/// cleanly and left no iceoryx2 resources. `Ok(Err(why))`: the run gave no valid window.
fn run_pipeline(
    args: &TrackingArgs,
    prefix: &str,
    cycles: u64,
    cycle_s: f64,
    log: &Path,
    term: &std::sync::atomic::AtomicBool,
) -> anyhow::Result<Result<Recording, String>> {
    let backstop = 60.0 + args.duration * 2.0 + 30.0;
    let mut child = start_up(
        args.config.as_deref(),
        prefix,
        &args.out.join("run"),
        log,
        backstop,
        term,
    )?;
    let recorded = record(prefix, cycles, cycle_s, &mut child, term);
    // The observer node is dropped inside `record`; now stop the pipeline and check it left nothing.
    let code = stop_child(&mut child);
    // `microhand up` removes what its processes leave; anything still here is a leak (reported
    // below as an error), cleaned so that the next run starts clean.
    let nodes = ipc::list_nodes(prefix);
    let services = ipc::list_services(prefix);
    let cleaned = if nodes.is_empty() {
        0
    } else {
        ipc::remove_stale(prefix)
    };
    let rec = recorded.map_err(|e| anyhow::anyhow!("{e:#} (see {})", log.display()))?;
    if code != Some(0) {
        bail!(
            "microhand up did not exit cleanly ({code:?}); see {}",
            log.display()
        );
    }
    if !nodes.is_empty() || !services.is_empty() {
        bail!(
            "iceoryx2 resources left behind by the pipeline: nodes {nodes:?}, services \
             {services:?} ({cleaned} dead nodes cleaned now)"
        );
    }
    Ok(rec)
}

/// Runs `microhand experiment tracking`. Returns the exit code: 0 when every RMS error is below
/// the paper's, 1 otherwise.
pub fn tracking(args: &TrackingArgs, out: &mut dyn std::io::Write) -> anyhow::Result<u8> {
    if !(args.duration.is_finite() && args.duration > 0.0) {
        bail!("--duration must be a positive number of seconds");
    }
    let mut raw = RawConfig::read(args.config.as_deref())?;
    let prefix = args
        .prefix
        .clone()
        .unwrap_or_else(|| format!("exp{}", std::process::id()));
    raw.pipeline.service_prefix = prefix.clone();
    raw.master_acquisition.source = MasterSource::Synthetic;
    raw.master_acquisition.synthetic_script = "washer".into();
    let cfg = raw.validate()?;
    let cycle_s = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
    let cycles = (args.duration / cycle_s).round() as u64;
    let decoder = FeedbackDecoder::new(&cfg)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("--out {}", args.out.display()))?;
    // Never leave the result of an earlier run next to the files of a failed or invalid one.
    let rms_path = args.out.join("rms.json");
    if rms_path.exists() {
        std::fs::remove_file(&rms_path)?;
    }
    for e in std::fs::read_dir(&args.out)?.flatten() {
        if e.file_name().to_string_lossy().starts_with("up-invalid-") {
            std::fs::remove_file(e.path())?;
        }
    }
    if !ipc::list_nodes(&prefix).is_empty() {
        let cleaned = ipc::remove_stale(&prefix);
        if ipc::list_nodes(&prefix).iter().any(|(_, alive)| *alive) {
            bail!("a pipeline with prefix {prefix:?} is already running");
        }
        tracing::info!(
            cleaned,
            "removed resources of dead processes of an earlier run"
        );
    }
    let term = microhand_runtime::process::termination_flag()?;
    let log = args.out.join("up.log");
    let mut invalid_attempts: Vec<String> = Vec::new();
    let mut last: Option<(Analysis, Option<String>)> = None;
    for attempt in 1..=args.attempts.max(1) {
        tracing::info!(prefix = %prefix, out = %args.out.display(), attempt, "starting the pipeline (microhand up)");
        let outcome = match run_pipeline(args, &prefix, cycles, cycle_s, &log, &term)? {
            Err(why) => Err(why),
            Ok(rec) => {
                let a = analyse(
                    &rec.joints,
                    &rec.feedback,
                    &decoder,
                    rec.seq0,
                    cycles,
                    cycle_s,
                );
                let why = if (a.rows.len() as f64) < 0.9 * cycles as f64 {
                    Some(format!(
                        "only {} of {cycles} cycles could be paired (the observer missed samples)",
                        a.rows.len()
                    ))
                } else {
                    validity(&a, cycle_s)
                };
                let valid = why.is_none();
                last = Some((a, why.clone()));
                if valid {
                    Ok(())
                } else {
                    Err(why.unwrap_or_default())
                }
            }
        };
        match outcome {
            Ok(()) => break,
            Err(why) => {
                let kept = args.out.join(format!("up-invalid-{attempt}.log"));
                let _ = std::fs::rename(&log, &kept);
                tracing::warn!(attempt, reason = %why, log = %kept.display(), "no valid tracking measurement");
                invalid_attempts.push(why);
            }
        }
    }
    let Some((a, invalid)) = last else {
        bail!(
            "no valid tracking measurement in {} attempt(s): {}",
            invalid_attempts.len(),
            invalid_attempts.join("; ")
        );
    };
    let rms = json_row(&a.rms);
    if invalid.is_none() {
        std::fs::write(&rms_path, serde_json::to_string_pretty(&rms)? + "\n")?;
    }
    std::fs::write(args.out.join("tracking.csv"), csv(&a.rows))?;
    let title = format!(
        "Tracking response, washer task, right arm: desired vs actual ({:.1} s after engagement)",
        a.rows.last().map_or(0.0, |r| r.t_s)
    );
    std::fs::write(args.out.join("tracking.svg"), svg(&title, &a.rows, &a.rms))?;
    let all_below = (0..6).all(|i| a.rms[i] < PAPER_RMS[i]);
    let summary = serde_json::json!({
        "experiment": "tracking",
        "script": "washer",
        "arm": "right",
        "alignment": "desired = JointSample seq k arms[1].actuators; actual = FeedbackSample seq k \
                      drives[7..14] decoded (TPDOs answering SYNC k-1 = positions at the start of \
                      cycle k); same instant, no shift",
        "duration_s": args.duration,
        "window_cycles": cycles,
        "paired_cycles": a.rows.len(),
        "valid": invalid.is_none(),
        "invalid_because": invalid,
        "invalid_attempts": invalid_attempts,
        "not_moving_cycles": a.not_moving,
        "longest_stop_cycles": a.longest_stop,
        "stale_feedback_cycles": a.stale,
        "rms": rms,
        "paper_rms": json_row(&PAPER_RMS),
        "max_abs_error": json_row(&a.max_abs),
        "drive_following_rms_information_only": json_row(&a.rms_drive_following),
        "max_motor_speed_rad_s": a.max_motor_speed_counts_s.map(|c| {
            c * core::f64::consts::TAU / f64::from(cfg.drivetrain.encoder_counts_per_rev)
        }),
        "all_below_paper": all_below,
        "drive_sim": cfg.drive_sim,
    });
    std::fs::write(
        args.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    write!(out, "{}", table(&a))?;
    if invalid.is_some() {
        bail!(
            "no valid tracking measurement in {} attempt(s): {} (logs up-invalid-N.log in {}); \
             no rms.json written",
            invalid_attempts.len(),
            invalid_attempts.join("; "),
            args.out.display()
        );
    }
    writeln!(
        out,
        "wrote {}/{{rms.json, tracking.csv, tracking.svg, summary.json}}",
        args.out.display()
    )?;
    Ok(if all_below { 0 } else { 1 })
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use microhand_types::sample::{DriveFeedback, Header, JointArm};

    fn cfg() -> Config {
        Config::default_description().unwrap()
    }

    /// Feedback whose counts encode `act` exactly (through the tendon stage's own transmission).
    fn feedback_for(cfg: &Config, seq: u64, q: &[f64; 6], grip: f64) -> FeedbackSample {
        let mut stage = microhand_tendon::stage::TendonStage::new(cfg).unwrap();
        let mut j = joint(cfg, seq, q);
        j.arms[ARM].grip_rad = grip;
        let m = stage.step(&j, 0);
        let mut fb = FeedbackSample {
            header: Header::new(seq, 0),
            moving: 1,
            ..Default::default()
        };
        for k in 0..DRIVES_PER_ARM {
            fb.drives[ARM * DRIVES_PER_ARM + k] = DriveFeedback {
                actual_counts: m.arms[ARM].target_counts[k],
                fresh: 1,
                ..Default::default()
            };
        }
        fb
    }

    fn joint(cfg: &Config, seq: u64, q: &[f64; 6]) -> JointSample {
        let mut arms = [JointArm::default(); 2];
        arms[ARM] = JointArm {
            q: *q,
            actuators: microhand_slave_ik::actuators::to_actuators(&cfg.slave, q).unwrap(),
            grip_rad: 0.2,
            flags: flags::VALID | flags::ENGAGED,
            error: 0,
        };
        JointSample {
            header: Header::new(seq, seq * 1_000_000),
            arms,
            ..JointSample::default()
        }
    }

    fn q_at(k: u64) -> [f64; 6] {
        let t = k as f64 * 1e-3;
        [
            0.1 * t,
            0.05 * t,
            0.05 + 0.01 * t,
            0.2 * t,
            -0.1 * t,
            0.3 * t,
        ]
    }

    #[test]
    fn same_seq_pairing_counts_the_one_cycle_lag_and_nothing_else() {
        let cfg = cfg();
        let dec = FeedbackDecoder::new(&cfg).unwrap();
        // The actual of seq k is exactly the desired of seq k-1 (a perfect drive one cycle late).
        let joints: Vec<JointSample> = (99..1100).map(|k| joint(&cfg, k, &q_at(k))).collect();
        let fbs: Vec<FeedbackSample> = (100..1100)
            .map(|k| feedback_for(&cfg, k, &q_at(k - 1), 0.2))
            .collect();
        let a = analyse(&joints, &fbs, &dec, 100, 1000, 1e-3);
        assert_eq!(a.rows.len(), 1000);
        assert_eq!(a.not_moving, 0);
        // theta1 moves 0.1 rad/s: one cycle = 1e-4 rad = 0.00573 deg (plus count rounding).
        assert!(
            (a.rms[0] - 1e-4_f64.to_degrees()).abs() < 2e-4,
            "{:?}",
            a.rms
        );
        // The drive-following variant sees only the count rounding.
        assert!(
            a.rms_drive_following[0] < 1e-3,
            "{:?}",
            a.rms_drive_following
        );
        // theta6 moves 0.3 rad/s through the tendons: 3e-4 rad per cycle, within encoder resolution.
        assert!(
            (a.rms[5] - 3e-4_f64.to_degrees()).abs() < 0.01,
            "{:?}",
            a.rms
        );
        assert!(a.rows[1].t_s > a.rows[0].t_s);
        assert!((a.rows[999].t_s - 0.999).abs() < 1e-9);
    }

    #[test]
    fn missing_samples_are_skipped_not_shifted() {
        let cfg = cfg();
        let dec = FeedbackDecoder::new(&cfg).unwrap();
        let joints: Vec<JointSample> = (0..200).map(|k| joint(&cfg, k, &q_at(k))).collect();
        let fbs: Vec<FeedbackSample> = (0..200)
            .filter(|k| k % 3 != 0)
            .map(|k| feedback_for(&cfg, k, &q_at(k), 0.2))
            .collect();
        let a = analyse(&joints, &fbs, &dec, 0, 200, 1e-3);
        assert_eq!(a.rows.len(), 133);
        for i in 0..6 {
            assert!(a.rms[i] < 0.02, "{i}: {:?}", a.rms);
        }
    }

    #[test]
    fn a_run_whose_drives_stopped_is_not_a_measurement() {
        let cfg = cfg();
        let dec = FeedbackDecoder::new(&cfg).unwrap();
        let joints: Vec<JointSample> = (0..2000).map(|k| joint(&cfg, k, &q_at(k))).collect();
        let moving = |k: u64| {
            let mut f = feedback_for(&cfg, k, &q_at(0), 0.2);
            f.moving = u8::from(k < 1000);
            f
        };
        let fbs: Vec<FeedbackSample> = (0..2000).map(moving).collect();
        let a = analyse(&joints, &fbs, &dec, 0, 2000, 1e-3);
        assert_eq!((a.not_moving, a.longest_stop), (1000, 1000));
        let why = validity(&a, 1e-3).unwrap();
        assert!(why.contains("1.000 s in a row"), "{why}");
        // Short quick stops are part of the run, up to a budget.
        let fbs: Vec<FeedbackSample> = (0..2000)
            .map(|k| {
                let mut f = feedback_for(&cfg, k, &q_at(k), 0.2);
                f.moving = u8::from(k % 100 >= 3);
                f
            })
            .collect();
        let a = analyse(&joints, &fbs, &dec, 0, 2000, 1e-3);
        assert_eq!((a.not_moving, a.longest_stop), (60, 3));
        assert_eq!(validity(&a, 1e-3), None);
    }

    #[test]
    fn outputs_are_well_formed() {
        let cfg = cfg();
        let dec = FeedbackDecoder::new(&cfg).unwrap();
        let joints: Vec<JointSample> = (0..3000).map(|k| joint(&cfg, k, &q_at(k))).collect();
        let fbs: Vec<FeedbackSample> = (1..3000)
            .map(|k| feedback_for(&cfg, k, &q_at(k - 1), 0.2))
            .collect();
        let a = analyse(&joints, &fbs, &dec, 1, 2999, 1e-3);
        let text = csv(&a.rows);
        let mut lines = text.lines();
        let header = lines.next().unwrap();
        assert!(header.starts_with("t_s,seq,theta1_desired_deg,theta1_actual_deg,d_desired_mm"));
        assert_eq!(header.split(',').count(), 14);
        assert_eq!(lines.clone().count(), 2999);
        assert!(lines.all(|l| l.split(',').count() == 14));
        let svg = svg("a <b> & c", &a.rows, &a.rms);
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let polylines = doc
            .descendants()
            .filter(|n| n.has_tag_name("polyline"))
            .count();
        assert_eq!(polylines, 18);
        let t = table(&a);
        assert!(t.contains("theta1 (deg)") && t.contains("0.0850"), "{t}");
        assert_eq!(key(1), "d_mm");
        assert_eq!(key(5), "theta6_deg");
    }
}
