//! The surgeon's console (`microhand console`) against the real pipeline, driven like a person
//! drives it: in tmux, keys typed with `send-keys`, the screen read with `capture-pane`. One
//! test at a time (the pipeline lock); each test has its own tmux server (`-L`), directory and
//! service prefix, and on failure prints the screen, the console's stderr and the pipeline's
//! logs.
//!
//! tmux is required: `.ci/run` installs it, and a test that finds it missing fails.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{Proc, TestEnv, pipeline_lock};
use microhand_types::config::Config;
use microhand_types::ipc::{self, Reader};
use microhand_types::sample::{FeedbackSample, SafetySample};
use std::process::Command;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_microhand");

fn up(t: &TestEnv, extra: &[&str]) -> Proc {
    let mut c = Command::new(BIN);
    c.arg("up")
        .arg("--config")
        .arg(t.tolerant_config())
        .arg("--prefix")
        .arg(&t.prefix)
        .arg("--run-dir")
        .arg(t.path("run"))
        .args(extra)
        .env("RUST_LOG", "info")
        .env("MICROHAND_NO_BUILD", "1");
    let mut p = Proc::spawn(c, None);
    p.wait_for_stdout("microhand-ready", Duration::from_secs(90));
    p
}

fn stop(mut p: Proc) -> String {
    p.signal(libc::SIGTERM);
    let st = p.wait(Duration::from_secs(30));
    if !st.success() {
        p.fail("microhand up did not exit cleanly");
    }
    p.stderr()
}

/// A tmux server of its own with one session running one console.
struct Tmux {
    socket: String,
    session: String,
    err: std::path::PathBuf,
}

impl Tmux {
    fn tmux(&self, args: &[&str]) -> std::process::Output {
        Command::new("tmux")
            .arg("-L")
            .arg(&self.socket)
            .args(args)
            .output()
            .unwrap_or_else(|e| {
                panic!("tmux {args:?}: {e} (is tmux installed? .ci/run installs it)")
            })
    }

    /// Starts `microhand <args>` in a detached `w`x`h` session (the console is the pane's
    /// process: `exec`, so its pid is the pane's).
    fn start(t: &TestEnv, name: &str, w: u16, h: u16, args: &[String]) -> Self {
        let have = Command::new("tmux").arg("-V").output();
        assert!(
            have.as_ref().is_ok_and(|o| o.status.success()),
            "tmux is not installed (the console tests need it; .ci/run installs it): {have:?}"
        );
        let err = t.path(&format!("{name}.stderr"));
        let quoted: Vec<String> = args.iter().map(|a| format!("'{a}'")).collect();
        let cmd = format!("exec {BIN} {} 2>{}", quoted.join(" "), err.display());
        let m = Self {
            socket: format!("{}-{name}", t.prefix),
            session: name.to_string(),
            err,
        };
        let (ws, hs) = (w.to_string(), h.to_string());
        let out = m.tmux(&["new-session", "-d", "-s", name, "-x", &ws, "-y", &hs, &cmd]);
        assert!(out.status.success(), "tmux new-session: {out:?}");
        // The window keeps the size we give it, whatever client (none) is attached.
        m.tmux(&["set-option", "-t", name, "window-size", "manual"]);
        m
    }

    fn screen(&self) -> String {
        let out = self.tmux(&["capture-pane", "-p", "-t", &self.session]);
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    fn keys(&self, keys: &[&str]) {
        let mut a = vec!["send-keys", "-t", self.session.as_str()];
        a.extend_from_slice(keys);
        let out = self.tmux(&a);
        assert!(out.status.success(), "send-keys {keys:?}: {out:?}");
    }

    fn resize(&self, w: u16, h: u16) {
        let (ws, hs) = (w.to_string(), h.to_string());
        let out = self.tmux(&["resize-window", "-t", &self.session, "-x", &ws, "-y", &hs]);
        assert!(out.status.success(), "resize-window: {out:?}");
    }

    fn pid(&self) -> i32 {
        let out = self.tmux(&["display-message", "-p", "-t", &self.session, "#{pane_pid}"]);
        String::from_utf8_lossy(&out.stdout).trim().parse().unwrap()
    }

    fn alive(&self) -> bool {
        self.tmux(&["has-session", "-t", &self.session])
            .status
            .success()
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.err).unwrap_or_default()
    }

    /// Waits until the screen satisfies `ok`; panics with everything a reader needs otherwise.
    fn wait_for(
        &self,
        what: &str,
        timeout: Duration,
        logs: &dyn Fn() -> String,
        ok: impl Fn(&str) -> bool,
    ) -> String {
        let end = Instant::now() + timeout;
        let mut s = String::new();
        while Instant::now() < end {
            s = self.screen();
            if ok(&s) {
                return s;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!(
            "the console did not show {what} within {timeout:?}\n--- screen:\n{s}\n--- console stderr:\n{}\n--- pipeline logs:\n{}",
            self.stderr(),
            logs()
        );
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.tmux(&["kill-server"]);
    }
}

fn console_args(t: &TestEnv, extra: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = vec![
        "console".into(),
        "--config".into(),
        t.tolerant_config().display().to_string(),
        "--prefix".into(),
        t.prefix.clone(),
    ];
    v.extend(extra.iter().map(|s| s.to_string()));
    v
}

/// The signed numbers after each `θ`/`d ` joint label on the screen (both arm panels).
fn joint_values(screen: &str) -> Vec<f64> {
    let mut v = Vec::new();
    for line in screen.lines() {
        for part in line.split('│') {
            let p = part.trim_start();
            if p.starts_with('θ') || p.starts_with("d ") {
                if let Some(x) = p
                    .split_whitespace()
                    .nth(1)
                    .map(|s| s.trim_end_matches("mm").trim_end_matches('°'))
                    .and_then(|s| s.parse::<f64>().ok())
                {
                    v.push(x);
                }
            }
        }
    }
    v
}

/// The roles whose process line says `alive`.
fn alive_roles(screen: &str, roles: &[String]) -> Vec<String> {
    roles
        .iter()
        .filter(|r| {
            screen.lines().any(|l| {
                l.split('│').any(|cell| {
                    cell.trim_start().starts_with(&format!("{r} ")) && cell.contains(" alive ")
                })
            })
        })
        .cloned()
        .collect()
}

/// Every RPDO of the CAN log as (wall µs, interface, node, controlword), decoded with the DBC.
fn rpdos(text: &str) -> Vec<(u64, String, u16, u16)> {
    let dbc = microhand_can::dbc::load_dbc(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../config/microhand-cia402.dbc"
    )))
    .unwrap();
    let mut out = Vec::new();
    for line in text.lines() {
        let rec = microhand_can::candump::parse_line(line).unwrap();
        let id = rec.frame.id();
        if !(0x201..=0x27F).contains(&id) {
            continue;
        }
        let sig = dbc.decode(id, rec.frame.data()).unwrap();
        let cw = sig.iter().find(|(n, _)| *n == "Controlword").unwrap().1 as u16;
        out.push((rec.t_us, rec.iface.to_string(), id - 0x200, cw));
    }
    out
}

fn wall_us() -> u64 {
    microhand_types::time::realtime_ns() / 1000
}

/// The console lists every process alive with the permit and moving joints; its e-stop key
/// latches the e-stop (the CAN log shows every drive quick-stopped) and the screen says why;
/// reset and re-engagement by the console's clutch work; a refused command shows its reason;
/// the layout holds at 80x24 and 200x60; `q` quits.
#[test]
fn the_console_shows_the_pipeline_and_its_keys_command_it() {
    let _g = pipeline_lock();
    let t = TestEnv::new("console");
    let log = t.path("can.log");
    // The circle script releases the pedal at 1 s and never presses it again: re-engaging after
    // the reset is the console clutch's doing.
    let p = up(
        &t,
        &[
            "--can-log",
            log.to_str().unwrap(),
            "--source",
            "synthetic",
            "circle",
        ],
    );
    let cfg = Config::default_description().unwrap();
    let mut roles: Vec<String> = microhand::hmi::procs::roles(&cfg);
    roles.sort();
    let c = Tmux::start(
        &t,
        "main",
        160,
        48,
        &console_args(&t, &["--source", "4242"]),
    );
    c.wait_for(
        "every process alive and the permit",
        Duration::from_secs(30),
        &|| p.stderr(),
        |s| s.contains("MOTION PERMITTED") && alive_roles(s, &roles).len() == roles.len(),
    );
    // The script releases the pedal at 1 s: engaged, joints moving (the values change).
    let s = c.wait_for(
        "the right arm engaged",
        Duration::from_secs(10),
        &|| p.stderr(),
        |s| s.contains("Right: ENGAGED"),
    );
    let a = joint_values(&s);
    assert_eq!(a.len(), 12, "two arms of six joints\n{s}");
    c.wait_for(
        "the joints moving",
        Duration::from_secs(10),
        &|| p.stderr(),
        |s| {
            let b = joint_values(s);
            b.len() == 12 && b != a
        },
    );

    // A scale beyond the range: refused, with the reason, by the watchdog.
    for _ in 0..12 {
        c.keys(&["+"]);
    }
    c.wait_for(
        "the refusal's reason",
        Duration::from_secs(10),
        &|| p.stderr(),
        |s| s.contains("refused: motion scale outside teleop.motion_scale_range"),
    );

    // E-stop: space bar.
    let before_estop = wall_us();
    c.keys(&["Space"]);
    let s = c.wait_for(
        "the latched e-stop",
        Duration::from_secs(10),
        &|| p.stderr(),
        |s| {
            // The teleop stage disengages at its next cycle after the latch.
            s.contains("E-STOP LATCHED: estop_command")
                && s.contains("E-STOP latched: estop_command (e-stop from this console)")
                && !s.contains("Right: ENGAGED")
        },
    );
    // The e-stop holds: nothing re-engages by itself (the screen half a second later).
    std::thread::sleep(Duration::from_millis(500));
    let s2 = c.screen();
    assert!(
        s2.contains("E-STOP LATCHED") && !s2.contains("Right: ENGAGED"),
        "{s}\n{s2}"
    );
    let before_reset = wall_us();
    c.keys(&["r"]);
    c.wait_for("the reset", Duration::from_secs(10), &|| p.stderr(), |s| {
        s.contains("MOTION PERMITTED (gen 1") && s.contains("reset: generation 1")
    });
    // Re-engagement from the console: clutch on, then off (an operator's press and release).
    c.keys(&["c"]);
    c.wait_for(
        "the console clutch",
        Duration::from_secs(10),
        &|| p.stderr(),
        |s| s.contains("console clutch held"),
    );
    c.keys(&["c"]);
    c.wait_for(
        "re-engagement",
        Duration::from_secs(10),
        &|| p.stderr(),
        |s| s.contains("Right: ENGAGED") && s.contains("console clutch released"),
    );

    // Layouts.
    c.resize(80, 24);
    // Every panel of the small layout, once the redraw after the resize is complete (a capture
    // can fall between the top and the bottom of one redraw).
    let small_needles = [
        "MOTION PERMITTED",
        "Processes",
        "watchdog",
        "master",
        "drive-sim x9",
        "Left:",
        "Right:",
        "latency",
        "E-STOP",
        "5 Log",
    ];
    let small = c.wait_for(
        "the 80x24 layout with all its panels",
        Duration::from_secs(5),
        &|| p.stderr(),
        |s| s.lines().count() >= 24 && small_needles.iter().all(|n| s.contains(n)),
    );
    assert!(small.lines().all(|l| l.chars().count() <= 80), "{small}");
    c.resize(200, 60);
    let big_needles = [
        "Drives (CiA 402)",
        "Bus load",
        "mh6",
        "right.m4",
        "drive-sim-6",
        "Events",
        "Watchdog",
        "end-to-end latency",
        "*4242",
    ];
    c.wait_for(
        "the 200x60 layout with all its panels",
        Duration::from_secs(5),
        &|| p.stderr(),
        |s| big_needles.iter().all(|n| s.contains(n)),
    );
    // The parameters page: the scale's stability verdict.
    c.keys(&["3"]);
    c.wait_for(
        "the parameters page",
        Duration::from_secs(5),
        &|| p.stderr(),
        |s| {
            s.contains("largest stable Kp") && s.contains("motion scale Kp") && s.contains("stable")
        },
    );
    c.keys(&["q"]);
    let end = Instant::now() + Duration::from_secs(10);
    while c.alive() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(!c.alive(), "q did not quit\n{}", c.screen());
    let logs = stop(p);

    // The CAN log: after the e-stop and before the reset, every drive was sent quick stop.
    let frames = rpdos(&std::fs::read_to_string(&log).unwrap());
    let slots = cfg.drive_slots().unwrap();
    for s in slots.iter() {
        let iface = &cfg.can.bus[s.bus].interface;
        let n = frames
            .iter()
            .filter(|(tt, i, node, cw)| {
                *tt > before_estop
                    && *tt < before_reset
                    && i == iface
                    && *node == u16::from(s.node_id)
                    && *cw == 0x02
            })
            .count();
        assert!(
            n > 0,
            "{iface} node {}: no quick stop after the e-stop\n{logs}",
            s.node_id
        );
    }
    assert!(
        logs.contains("operator command accepted: e-stop latched"),
        "{logs}"
    );
    t.assert_no_ipc_left();
}

/// A console frozen (SIGSTOP) for 2 s and then killed never affects the pipeline: no permit
/// loss in the safety samples, the chain keeps its rate; a second console keeps refreshing
/// meanwhile, and a new console attaches afterwards.
#[test]
fn a_frozen_then_killed_console_never_holds_the_pipeline() {
    let _g = pipeline_lock();
    let t = TestEnv::new("frozen");
    let p = up(&t, &["--source", "synthetic", "circle"]);
    let a = Tmux::start(&t, "a", 160, 48, &console_args(&t, &[]));
    let b = Tmux::start(&t, "b", 120, 40, &console_args(&t, &[]));
    for c in [&a, &b] {
        c.wait_for("the permit", Duration::from_secs(30), &|| p.stderr(), |s| {
            s.contains("MOTION PERMITTED")
        });
    }
    let node = ipc::node(&t.prefix, "test-observer").unwrap();
    let safety = Reader::<SafetySample>::open(&node, &t.prefix, &ipc::SAFETY, None).unwrap();
    let feedback = Reader::<FeedbackSample>::open(&node, &t.prefix, &ipc::FEEDBACK, None).unwrap();
    let pid = a.pid();
    let mut observed = 0usize;
    let mut lost_permit = Vec::new();
    let mut fb_seqs = (u64::MAX, 0u64, 0usize);
    let mut observe = |secs: f64| {
        let end = Instant::now() + Duration::from_secs_f64(secs);
        while Instant::now() < end {
            while let Ok(Some(s)) = safety.receive() {
                observed += 1;
                if s.motion_permitted != 1 || s.estop_latched != 0 {
                    lost_permit.push(s);
                }
            }
            while let Ok(Some(f)) = feedback.receive() {
                fb_seqs.0 = fb_seqs.0.min(f.header.seq);
                fb_seqs.1 = fb_seqs.1.max(f.header.seq);
                fb_seqs.2 += 1;
            }
            std::thread::sleep(Duration::from_micros(500));
        }
    };
    observe(0.5);
    // SAFETY: kill(2) on the console we started.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let b_before = b.screen();
    observe(2.0);
    let b_during = b.screen();
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGKILL) };
    observe(2.0);
    let logs_so_far = p.stderr();
    assert!(
        lost_permit.is_empty(),
        "{} of {observed} safety samples without the permit while a console was frozen or killed: {:?}\n{logs_so_far}",
        lost_permit.len(),
        lost_permit.first()
    );
    assert!(observed > 1000, "only {observed} safety samples observed");
    let span = fb_seqs.1 - fb_seqs.0;
    assert!(
        span > 3500 && fb_seqs.2 > 3000,
        "the chain slowed down: {fb_seqs:?}\n{logs_so_far}"
    );
    // The other console kept refreshing (its clock moved) while the first was frozen.
    assert_ne!(
        b_before.lines().next(),
        b_during.lines().next(),
        "console b froze too\n{b_during}"
    );
    assert!(b_during.contains("MOTION PERMITTED"), "{b_during}");
    // A new console attaches after the killed one (its leftovers are cleaned).
    let c = Tmux::start(&t, "c", 160, 48, &console_args(&t, &[]));
    c.wait_for(
        "the permit on a new console",
        Duration::from_secs(30),
        &|| p.stderr(),
        |s| s.contains("MOTION PERMITTED"),
    );
    c.keys(&["q"]);
    b.keys(&["q"]);
    drop(safety);
    drop(feedback);
    drop(node);
    let end = Instant::now() + Duration::from_secs(10);
    while (b.alive() || c.alive()) && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(50));
    }
    stop(p);
    t.assert_no_ipc_left();
}

/// Training: `console --train replay FILE` starts the pipeline with a trainee's recorded
/// session, scores the attempt (first engagement to the end of the recording) and appends it
/// to the history file; `q` stops the pipeline it started.
#[test]
fn training_scores_a_replayed_session_into_the_history() {
    let _g = pipeline_lock();
    let t = TestEnv::new("train");
    // A 6 s session: the pedal pressed for the first 0.5 s, then a slow motion of the right
    // hand with one clutch use (2.5 - 3.0 s) and a still left hand.
    let mut csv = String::from(microhand_master::replay::CSV_HEADER);
    csv.push('\n');
    for k in 0..=600 {
        let ts = k as f64 * 0.01;
        let w = 0.08 * (2.0 * std::f64::consts::PI * 0.25 * ts).sin();
        for arm in 0..2 {
            let q = if arm == 1 {
                [w, 0.5 * w, -0.5 * w, 0.0, 0.0, 0.0]
            } else {
                [0.0; 6]
            };
            let clutch = ts < 0.5 || (arm == 1 && (2.5..3.0).contains(&ts));
            csv.push_str(&format!(
                "{ts:.3},{arm},{},{},{},{},{},{},0.3,{}\n",
                q[0],
                q[1],
                q[2],
                q[3],
                q[4],
                q[5],
                u8::from(clutch)
            ));
        }
    }
    let replay = t.write("session.csv", &csv);
    let history = t.path("history.jsonl");
    let args = console_args(
        &t,
        &[
            "--train",
            "replay",
            replay.to_str().unwrap(),
            "--history",
            history.to_str().unwrap(),
            "--trainee",
            "ada",
            "--run-dir",
            t.path("run").to_str().unwrap(),
        ],
    );
    let c = Tmux::start(&t, "train", 160, 48, &args);
    // The pipeline the console started logs into its run dir.
    let run_log = t.path("run/pipeline.log");
    let logs = || std::fs::read_to_string(&run_log).unwrap_or_default();
    let s = c.wait_for("the scored attempt", Duration::from_secs(120), &logs, |s| {
        s.contains("DONE: scored")
    });
    let text = std::fs::read_to_string(&history)
        .unwrap_or_else(|e| panic!("no history: {e}\n{s}\n{}", c.stderr()));
    let lines = microhand_testkit::json_lines(&text);
    assert_eq!(lines.len(), 1, "{text}");
    let h = &lines[0];
    let what = format!("{h}\n--- screen:\n{s}\n--- pipeline log:\n{}", logs());
    assert_eq!(h["trainee"], "ada", "{what}");
    assert_eq!(h["ended_by"], "source-ended", "{what}");
    let ct = h["completion_time_s"].as_f64().unwrap();
    // Engaged at the pedal's release (0.5 s), the recording ends at 6 s.
    assert!((ct - 5.5).abs() < 0.5, "completion time {ct}\n{what}");
    let right = h["path_length_m"][1].as_f64().unwrap();
    let left = h["path_length_m"][0].as_f64().unwrap();
    assert!(
        right > 0.005 && left < 0.1 * right,
        "paths {left} {right}\n{what}"
    );
    assert_eq!(h["clutch_uses"][1], 1, "{what}");
    assert_eq!(h["clutch_uses"][0], 0, "{what}");
    assert!(h["tracking_rms_mm"][1].as_f64().is_some(), "{what}");
    assert!(
        (h["economy_of_motion_m"].as_f64().unwrap() - (left + right)).abs() < 1e-9,
        "{what}"
    );
    assert!(s.contains("completion time"), "{s}");
    c.keys(&["q"]);
    let end = Instant::now() + Duration::from_secs(90);
    while c.alive() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(!c.alive(), "q did not quit\n{}", c.screen());
    // The console stops the pipeline it started in its safe order (up to 3 s per process).
    let end = Instant::now() + Duration::from_secs(60);
    while !microhand_types::ipc::list_nodes(&t.prefix).is_empty() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(100));
    }
    t.assert_no_ipc_left();
}
