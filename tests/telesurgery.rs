//! Two hosts: the surgeon's console in one network namespace, the patient side in another,
//! joined by a veth pair, with `microhand link` (the user-space link emulator: this kernel has
//! no netem) on the path adding delay and loss. Each side is `microhand up --role ...` over its
//! own iceoryx2 prefix; only zenoh crosses between them.
//!
//! The namespaces, the veth pair and the addresses (10.99.0.0/30, only inside the namespaces)
//! are the test's own and are removed when it ends. Needs root and `ip` (iproute2): without
//! them the test fails, it never passes silently. One test at a time (the pipeline lock): the
//! patient side is a whole pipeline.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_testkit::{Proc, TestEnv, pipeline_lock};
use microhand_types::config::Config;
use microhand_types::ipc::{self, Reader};
use microhand_types::sample::{
    ARMS, DRIVES_PER_ARM, FeedbackSample, JointSample, NetworkStatus, SafetySample, TargetSample,
    flags, reason,
};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

const CONSOLE_ADDR: &str = "10.99.0.1";
const PATIENT_ADDR: &str = "10.99.0.2";
/// The console's bridge sends here (the link emulator, on the console's host).
const LINK_PORT: u16 = 7500;
/// The link emulator sends to the patient from here.
const LINK_OUT_PORT: u16 = 7501;
/// The patient side's bridge listens here.
const PATIENT_PORT: u16 = 7447;
const DELAY_MS: f64 = 20.0;
const MAX_AGE_MS: u32 = 60;
const LATCH_MS: u32 = 400;

fn ip(args: &[&str]) {
    let out = Command::new("ip")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("`ip` (iproute2) is needed: {e}"));
    assert!(
        out.status.success(),
        "ip {}: {}{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Two network namespaces joined by a veth pair; removed on drop.
struct Hosts {
    console: String,
    patient: String,
}

impl Hosts {
    fn new() -> Self {
        let id = std::process::id();
        let h = Self {
            console: format!("mhc{id}"),
            patient: format!("mhp{id}"),
        };
        let (vc, vp) = (format!("vc{id}"), format!("vp{id}"));
        ip(&["netns", "add", &h.console]);
        ip(&["netns", "add", &h.patient]);
        ip(&["link", "add", &vc, "type", "veth", "peer", "name", &vp]);
        ip(&["link", "set", &vc, "netns", &h.console]);
        ip(&["link", "set", &vp, "netns", &h.patient]);
        for (ns, dev, addr) in [
            (&h.console, &vc, CONSOLE_ADDR),
            (&h.patient, &vp, PATIENT_ADDR),
        ] {
            ip(&["-n", ns, "addr", "add", &format!("{addr}/30"), "dev", dev]);
            ip(&["-n", ns, "link", "set", dev, "up"]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        h
    }

    /// `microhand ARGS` inside namespace `ns`.
    fn microhand(ns: &str, args: &[&str]) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns, env!("CARGO_BIN_EXE_microhand")])
            .args(args)
            .env("RUST_LOG", "info");
        c
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        // Deleting a namespace deletes its end of the veth pair, and so the pair.
        for ns in [&self.console, &self.patient] {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
    }
}

fn link(h: &Hosts, extra: &[&str]) -> Proc {
    let a = format!("{CONSOLE_ADDR}:{LINK_PORT}");
    let b = format!("{CONSOLE_ADDR}:{LINK_OUT_PORT}");
    let to = format!("{PATIENT_ADDR}:{PATIENT_PORT}");
    let mut args = vec!["link", "--listen-a", &a, "--listen-b", &b, "--to", &to];
    args.extend_from_slice(extra);
    let mut p = Proc::spawn(Hosts::microhand(&h.console, &args), None);
    p.wait_for_stdout("microhand-ready", Duration::from_secs(20));
    p
}

fn up(ns: &str, t: &TestEnv, config: &Path, role: &str, peer: &str) -> Proc {
    let run = t.path("run");
    let mut p = Proc::spawn(
        Hosts::microhand(
            ns,
            &[
                "up",
                "--config",
                config.to_str().unwrap(),
                "--prefix",
                &t.prefix,
                "--run-dir",
                run.to_str().unwrap(),
                "--role",
                role,
                "--peer",
                peer,
                "--host-check-s",
                "0",
            ],
        ),
        None,
    );
    p.wait_for_stdout("microhand-ready", Duration::from_secs(90));
    p
}

fn stop(mut p: Proc) -> String {
    p.signal(libc::SIGTERM);
    let st = p.wait(Duration::from_secs(30));
    if !st.success() {
        p.fail("did not exit cleanly");
    }
    format!("{}{}", p.stdout(), p.stderr())
}

/// What the test sees of the patient side (through its own subscribers, in shared memory).
struct Patient {
    _node: iceoryx2::prelude::Node<ipc::Svc>,
    safety: Reader<SafetySample>,
    network: Reader<NetworkStatus>,
    targets: Reader<TargetSample>,
    joints: Reader<JointSample>,
    feedback: Reader<FeedbackSample>,
    all_feedback: Vec<FeedbackSample>,
    trace: Vec<(f64, SafetySample)>,
    all_joints: Vec<JointSample>,
    all_targets: Vec<TargetSample>,
    last_network: Option<NetworkStatus>,
    start: Instant,
}

impl Patient {
    fn new(prefix: &str) -> Self {
        let node = ipc::node(prefix, "test-observer").unwrap();
        Self {
            safety: Reader::open(&node, prefix, &ipc::SAFETY, None).unwrap(),
            network: Reader::open(&node, prefix, &ipc::NETWORK, None).unwrap(),
            targets: Reader::open(&node, prefix, &ipc::TARGET, None).unwrap(),
            joints: Reader::open(&node, prefix, &ipc::JOINTS, None).unwrap(),
            feedback: Reader::open_recorder(&node, prefix, &ipc::FEEDBACK, None).unwrap(),
            all_feedback: Vec::new(),
            _node: node,
            trace: Vec::new(),
            all_joints: Vec::new(),
            all_targets: Vec::new(),
            last_network: None,
            start: Instant::now(),
        }
    }

    /// Drains every subscriber once.
    fn poll(&mut self) {
        let t = self.start.elapsed().as_secs_f64();
        while let Ok(Some(s)) = self.safety.receive() {
            self.trace.push((t, s));
        }
        while let Ok(Some(n)) = self.network.receive() {
            self.last_network = Some(n);
        }
        while let Ok(Some(s)) = self.targets.receive() {
            self.all_targets.push(s);
        }
        while let Ok(Some(s)) = self.joints.receive() {
            self.all_joints.push(s);
        }
        while let Ok(Some(s)) = self.feedback.receive() {
            self.all_feedback.push(s);
        }
    }

    /// Polls until `cond` holds for the newest safety sample (and returns the time it did), or
    /// fails after `timeout`.
    fn until(&mut self, what: &str, timeout: Duration, cond: impl Fn(&Self) -> bool) -> f64 {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            self.poll();
            if cond(self) {
                return self.start.elapsed().as_secs_f64();
            }
            std::thread::sleep(Duration::from_micros(500));
        }
        panic!(
            "{what}: not within {timeout:?}; newest safety {:?}, network {:?}",
            self.trace.last(),
            self.last_network
        )
    }

    fn safety(&self) -> Option<&SafetySample> {
        self.trace.last().map(|(_, s)| s)
    }

    fn engaged(&self) -> bool {
        self.all_targets
            .last()
            .is_some_and(|t| t.arms.iter().any(|a| a.flags & flags::ENGAGED != 0))
    }

    /// Polls for `secs`.
    fn watch(&mut self, secs: f64) {
        let end = Instant::now() + Duration::from_secs_f64(secs);
        while Instant::now() < end {
            self.poll();
            std::thread::sleep(Duration::from_micros(500));
        }
    }
}

fn config(t: &TestEnv) -> std::path::PathBuf {
    t.config_with("tele.toml", |r| {
        // The local tiers as the other pipeline tests have them on this shared VM.
        r.watchdog.stage_timeout_us = 50_000;
        r.watchdog.latch_after_ms = 500;
        r.can.permit_max_age_cycles = 50;
        r.drive_sim.sync_timeout_cycles = 600;
        r.network.max_sample_age_ms = MAX_AGE_MS;
        r.network.latch_after_ms = LATCH_MS;
        r.network.session_key = format!("microhand/{}", t.prefix);
    })
}

/// `microhand stability --t1 T1 --t2 T2 --json`'s largest stable Kp.
fn stability_max_kp(config: &Path, t1: f64, t2: f64) -> f64 {
    let mut c = Command::new(env!("CARGO_BIN_EXE_microhand"));
    c.args(["stability", "--config", config.to_str().unwrap(), "--json"])
        .args(["--t1", &t1.to_string(), "--t2", &t2.to_string()]);
    let (_, out, err) = microhand_testkit::run(c, None, Duration::from_secs(60));
    let v: serde_json::Value =
        serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}{err}"));
    v["max_stable_kp"].as_f64().unwrap()
}

/// Worst distance, mm, between the slave's measured tool position (drive counts -> tendon
/// inverse -> slave FK) and the target teleop computed for the same cycle, in steady following
/// (moving, engaged, 300 cycles after any quick stop); and how many cycles were compared.
fn worst_tracking_mm(
    cfg: &Config,
    targets: &[TargetSample],
    fb: &[FeedbackSample],
) -> (f64, usize) {
    let decoder = microhand_tendon::stage::FeedbackDecoder::new(cfg).unwrap();
    let kin = microhand_slave_ik::kinematics::SlaveKinematics::new(&cfg.slave, &cfg.limits);
    let by_seq: std::collections::HashMap<u64, &TargetSample> =
        targets.iter().map(|s| (s.header.seq, s)).collect();
    let (mut worst, mut compared, mut since_stop) = (0.0f64, 0usize, 0usize);
    for f in fb {
        since_stop = if f.quick_stop == 1 || f.moving == 0 {
            0
        } else {
            since_stop + 1
        };
        let Some(t) = by_seq.get(&f.header.seq).filter(|_| since_stop >= 300) else {
            continue;
        };
        for arm in 0..ARMS {
            let a = &t.arms[arm];
            if a.flags & flags::ENGAGED == 0 {
                continue;
            }
            let mut c = [0i32; DRIVES_PER_ARM];
            for k in 0..DRIVES_PER_ARM {
                c[k] = f.drives[arm * DRIVES_PER_ARM + k].actual_counts;
            }
            let (q, _) = decoder.joints(&c).unwrap();
            worst = worst.max((kin.fk(&q).p - a.pose.position()).norm() * 1e3);
            compared += 1;
        }
    }
    (worst, compared)
}

/// Largest per-cycle step of the commanded joints over consecutive cycles (both arms).
fn max_step_ratio(cfg: &Config, js: &[JointSample]) -> f64 {
    let dt = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
    let v = cfg.slave_ik.rotary_velocity_limit_rad_s;
    let lim = [
        v[0] * dt,
        v[1] * dt,
        cfg.slave_ik.insertion_velocity_limit_m_s * dt,
        v[2] * dt,
        v[3] * dt,
        v[4] * dt,
    ];
    let mut worst: f64 = 0.0;
    for w in js.windows(2) {
        if w[1].header.seq != w[0].header.seq + 1 {
            continue;
        }
        for arm in 0..ARMS {
            let (a, b) = (&w[0].arms[arm], &w[1].arms[arm]);
            if a.flags & flags::VALID == 0 || b.flags & flags::VALID == 0 {
                continue;
            }
            for j in 0..6 {
                worst = worst.max((b.q[j] - a.q[j]).abs() / lim[j]);
            }
        }
    }
    worst
}

/// The washer task across a 20 ms link: the delay measured within 1 ms, the scale cap equal to
/// `microhand stability`'s for the measured delays; cutting the link holds within
/// `max_sample_age_ms` and latches after `latch_after_ms`; restored, the operator's reset from
/// the console (across the link) and a fresh engagement resume with no jump.
#[test]
fn the_console_and_the_patient_side_across_a_delayed_link_hold_latch_and_resume() {
    let _g = pipeline_lock();
    let tc = TestEnv::new("teleconsole");
    let tp = TestEnv::new("telepatient");
    let cfg_path = config(&tp);
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let hosts = Hosts::new();
    let delay = DELAY_MS.to_string();
    let link_p = link(&hosts, &["--delay-ms", &delay]);
    let patient = up(
        &hosts.patient,
        &tp,
        &cfg_path,
        "patient",
        &format!("udp/{PATIENT_ADDR}:{PATIENT_PORT}"),
    );
    let mut obs = Patient::new(&tp.prefix);
    let console = up(
        &hosts.console,
        &tc,
        &cfg_path,
        "console",
        &format!("udp/{CONSOLE_ADDR}:{LINK_PORT}"),
    );

    // 1. The console's washer task reaches the patient side: permitted and engaged.
    obs.until(
        "motion permitted and engaged",
        Duration::from_secs(40),
        |o| o.safety().is_some_and(|s| s.motion_permitted == 1) && o.engaged(),
    );
    obs.watch(8.0);
    // The console host sees the patient's instruments: its bridge publishes their targets and
    // joints there, times in the console's clock (one host clock here: offset estimate ~0).
    {
        let node = ipc::node(&tc.prefix, "test-console-observer").unwrap();
        let targets = Reader::<TargetSample>::open(&node, &tc.prefix, &ipc::TARGET, None).unwrap();
        let joints = Reader::<JointSample>::open(&node, &tc.prefix, &ipc::JOINTS, None).unwrap();
        obs.watch(0.5);
        let (Ok((Some(t), _)), Ok((Some(j), _))) = (targets.latest(), joints.latest()) else {
            panic!("no target or joint sample on the console host");
        };
        let there = obs
            .all_targets
            .iter()
            .find(|p| p.header.seq == t.header.seq)
            .unwrap_or_else(|| panic!("console's target {} not a patient's", t.header.seq));
        assert_eq!(there.arms, t.arms, "the target changed on its way");
        let dt = there.header.t_stage_ns[1].abs_diff(t.header.t_stage_ns[1]);
        assert!(dt < 2_000_000, "target time converted {dt} ns off");
        assert!(
            obs.all_joints
                .iter()
                .any(|p| p.header.seq == j.header.seq && p.arms == j.arms),
            "console's joints {} not a patient's",
            j.header.seq
        );
    }
    let n = obs.last_network.unwrap();
    // The link's one-way delay: half the least-delayed round trip of the window (NTP's
    // estimate); the newest master sample's own delay adds its queueing on top.
    let one_way_ms = n.round_trip_ns as f64 * 1e-6 / 2.0;
    let delay_ms = n.master_delay_ns as f64 * 1e-6;
    assert!(
        (one_way_ms - DELAY_MS).abs() <= 1.0,
        "measured one-way delay {one_way_ms:.3} ms for {DELAY_MS} ms added: {n:?}"
    );
    assert!(
        (DELAY_MS - 1.0..=DELAY_MS + 5.0).contains(&delay_ms),
        "newest master sample {delay_ms:.3} ms on its way: {n:?}"
    );
    // The cap's delays: half the window's largest round trip, rounded up to a millisecond.
    let half_max = n.round_trip_max_ns as f64 * 1e-9 / 2.0;
    assert!(
        n.t1_s >= half_max && n.t1_s <= half_max + 1e-3 && n.t1_s == n.t2_s,
        "{n:?}"
    );
    let want = stability_max_kp(&cfg_path, n.t1_s, n.t2_s);
    println!(
        "link of {DELAY_MS} ms each way: one-way {one_way_ms:.3} ms, newest master sample {delay_ms:.3} ms, round trip {:.3} ms (max {:.3}), jitter {:.3} ms; T1 = T2 = {} ms, scale cap {:.4} (stability: {want:.4})",
        n.round_trip_ns as f64 * 1e-6,
        n.round_trip_max_ns as f64 * 1e-6,
        n.jitter_ns as f64 * 1e-6,
        n.t1_s * 1e3,
        n.max_stable_scale
    );
    assert!(
        (n.max_stable_scale - want).abs() <= 1e-9 * want,
        "cap {} where `microhand stability --t1 {} --t2 {}` gives {want}",
        n.max_stable_scale,
        n.t1_s,
        n.t2_s
    );
    let s = *obs.safety().unwrap();
    assert_eq!(s.scale_cap, n.max_stable_scale, "the operator sees the cap");
    let kp = obs.all_targets.last().unwrap().motion_scale;
    assert!(
        kp <= want + 1e-12,
        "scale in force {kp} above the cap {want}"
    );
    let engaged = obs
        .all_targets
        .iter()
        .filter(|t| t.arms.iter().any(|a| a.flags & flags::ENGAGED != 0))
        .count();
    assert!(engaged > 5_000, "engaged only {engaged} cycles");
    let (worst_mm, compared) = worst_tracking_mm(&cfg, &obs.all_targets, &obs.all_feedback);
    println!("tracking across the link: worst {worst_mm:.3} mm over {compared} arm-cycles");
    assert!(compared > 3_000, "compared only {compared} cycles");
    assert!(worst_mm < 1.0, "worst tracking error {worst_mm:.3} mm");

    // 2. Cut: a hold within max_sample_age_ms, a latch after latch_after_ms.
    obs.poll();
    let holds_before = obs.safety().unwrap().holds;
    let t_cut = obs.start.elapsed().as_secs_f64();
    link_p.signal(libc::SIGUSR1);
    let t_hold = obs.until("hold after the cut", Duration::from_secs(5), |o| {
        o.safety()
            .is_some_and(|s| s.hold == 1 && s.hold_reason & reason::LINK_LATE != 0)
    });
    let t_latch = obs.until("latch after the cut", Duration::from_secs(5), |o| {
        o.safety()
            .is_some_and(|s| s.estop_latched == 1 && s.reason & reason::LINK_LOST != 0)
    });
    let (hold_ms, latch_ms) = ((t_hold - t_cut) * 1e3, (t_latch - t_cut) * 1e3);
    println!("cut: hold after {hold_ms:.1} ms, latch after {latch_ms:.1} ms");
    // The newest sample was already ~20 ms old at the cut; the test's own polling adds < 1 ms.
    assert!(
        hold_ms <= f64::from(MAX_AGE_MS) + 5.0,
        "hold {hold_ms:.1} ms after the cut"
    );
    assert!(
        latch_ms >= f64::from(LATCH_MS) - DELAY_MS - 5.0 && latch_ms <= f64::from(LATCH_MS) + 20.0,
        "latch {latch_ms:.1} ms after the cut"
    );
    assert!(obs.safety().unwrap().holds > holds_before);

    // 3. Restored: the operator resets from the console (the command crosses the link, its
    //    acknowledgement comes back) and the synthetic hand engages again; no jump anywhere.
    link_p.signal(libc::SIGUSR2);
    let reset = || {
        let (st, out, err) = microhand_testkit::run(
            Hosts::microhand(
                &hosts.console,
                &[
                    "cmd",
                    "--config",
                    cfg_path.to_str().unwrap(),
                    "--prefix",
                    &tc.prefix,
                    "reset",
                ],
            ),
            None,
            Duration::from_secs(20),
        );
        (st.success(), format!("{out}{err}"))
    };
    // The cause (no usable sample) persists until samples flow again: a reset is refused until
    // then.
    let mut tries = Vec::new();
    let t0 = Instant::now();
    loop {
        let (ok, out) = reset();
        tries.push(out);
        if ok || t0.elapsed() > Duration::from_secs(15) {
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(
        tries.last().unwrap().contains("accepted") || tries.last().unwrap().contains("reset"),
        "reset from the console: {tries:?}"
    );
    let resumed_from = obs.all_joints.len();
    obs.until(
        "engaged again after the reset",
        Duration::from_secs(30),
        |o| {
            o.safety()
                .is_some_and(|s| s.motion_permitted == 1 && s.estop_latched == 0)
                && o.engaged()
        },
    );
    obs.watch(3.0);
    let ratio = max_step_ratio(&cfg, &obs.all_joints);
    assert!(
        ratio <= 1.0001,
        "a commanded joint stepped {ratio:.3} x its velocity limit in a cycle"
    );
    assert!(obs.all_joints.len() > resumed_from + 2_000);

    let c_out = stop(console);
    let p_out = stop(patient);
    let l_out = stop(link_p);
    println!("link: {l_out}");
    assert!(p_out.contains("link_lost"), "{p_out}");
    assert!(c_out.contains("bridge"), "{c_out}");
    drop(obs);
    tc.assert_no_ipc_left();
    tp.assert_no_ipc_left();
}

/// Mean length of the loss bursts, datagrams (the console sends about 1.1 a millisecond): a
/// burst longer than about 60 outlasts the age limit (60 ms less the 5 ms link) and holds; one
/// longer than about 430 (the latch, 400 ms) has a chance of 2e-5 per burst.
const LOSS_BURST: &str = "40";
/// The loss test watches this long, s: about 40 bursts of each direction, a dozen of them holds.
const LOSS_WATCH_S: f64 = 30.0;

/// 5 % of the datagrams lost each way, in bursts (the Gilbert model: a congested or radio
/// path): the link report counts the missing samples, a burst longer than the age limit holds
/// and the hold ends by itself when young samples come again, the slave never latches (the
/// link's silences stay below `latch_after_ms`, the holds below the hold budget) and never jumps.
#[test]
fn five_percent_loss_in_bursts_holds_never_latches_never_jumps() {
    let _g = pipeline_lock();
    let tc = TestEnv::new("lossconsole");
    let tp = TestEnv::new("losspatient");
    let cfg_path = config(&tp);
    let cfg = Config::load(Some(&cfg_path)).unwrap();
    let hosts = Hosts::new();
    let link_p = link(
        &hosts,
        &[
            "--delay-ms",
            "5",
            "--loss",
            "0.05",
            "--loss-burst",
            LOSS_BURST,
            "--seed",
            "3",
        ],
    );
    let patient = up(
        &hosts.patient,
        &tp,
        &cfg_path,
        "patient",
        &format!("udp/{PATIENT_ADDR}:{PATIENT_PORT}"),
    );
    let mut obs = Patient::new(&tp.prefix);
    let console = up(
        &hosts.console,
        &tc,
        &cfg_path,
        "console",
        &format!("udp/{CONSOLE_ADDR}:{LINK_PORT}"),
    );
    obs.until(
        "motion permitted and engaged",
        Duration::from_secs(40),
        |o| o.safety().is_some_and(|s| s.motion_permitted == 1) && o.engaged(),
    );
    let holds_before = obs.safety().unwrap().holds;
    let watch_from = obs.trace.len();
    obs.watch(LOSS_WATCH_S);
    let s = *obs.safety().unwrap();
    let n = obs.last_network.unwrap();
    println!(
        "5 % loss in bursts of {LOSS_BURST}: {} master samples missing of {} frames, {} holds \
         during the {LOSS_WATCH_S} s (longest hold of the run {:.1} ms)",
        n.samples_missing,
        n.frames_received,
        s.holds - holds_before,
        s.hold_longest_us as f64 / 1e3
    );
    assert_eq!(s.latches, 0, "latched under 5 % loss: {s:?}");
    assert!(
        s.holds > holds_before,
        "no hold under bursts of loss: {s:?}"
    );
    // Each hold is a transient: the permit comes back with no reset.
    let watched = &obs.trace[watch_from..];
    let first_hold = watched
        .iter()
        .position(|(_, s)| s.hold == 1 && s.hold_reason & reason::LINK_LATE != 0)
        .expect("a link_late hold in the trace");
    assert!(
        watched[first_hold..]
            .iter()
            .any(|(_, s)| s.hold == 0 && s.motion_permitted == 1),
        "the permit did not come back after the first hold"
    );
    assert!(
        obs.trace.iter().all(|(_, s)| s.estop_latched == 0),
        "latched at some point"
    );
    let missing = n.samples_missing as f64 / (n.frames_received + n.samples_missing) as f64;
    assert!(
        (0.02..0.10).contains(&missing),
        "missing share {missing:.3} for 5 % loss: {n:?}"
    );
    let ratio = max_step_ratio(&cfg, &obs.all_joints);
    assert!(ratio <= 1.0001, "a joint stepped {ratio:.3} x its limit");
    stop(console);
    stop(patient);
    stop(link_p);
    drop(obs);
    tc.assert_no_ipc_left();
    tp.assert_no_ipc_left();
}
