//! Hostile input and operator mistakes against the real processes (`microhand up`, one test at a
//! time, each with its own prefix and directory): datagrams a careless or hostile sender can
//! produce (a proptest-driven sender), a flood of garbage, a closed output pipe, a stopped
//! process, and the mistakes that must be refused before anything starts. After each input
//! case the arm must follow again (after a clutch cycle), and the other arm must never hold
//! because of it.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_master::datagram::{Datagram, LEN, encode};
use microhand_testkit::{Proc, TestEnv, pipeline_lock};
use microhand_types::config::RawConfig;
use microhand_types::ipc::{self, Inlet};
use microhand_types::sample::{JointSample, MasterSample, TargetSample, flags};
use proptest::prelude::*;
use proptest::test_runner::{Config as PtConfig, TestCaseError, TestRunner};
use std::process::Command;
use std::time::{Duration, Instant};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_microhand")
}

fn up(t: &TestEnv, extra: &[&str]) -> Proc {
    let cfg = t.tolerant_config();
    let mut c = Command::new(bin());
    c.arg("up")
        .arg("--config")
        .arg(&cfg)
        .arg("--prefix")
        .arg(&t.prefix)
        .arg("--run-dir")
        .arg(t.path("run"))
        .args(extra)
        .env("RUST_LOG", "info");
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

fn port() -> u16 {
    30_000 + (std::process::id() % 10_000) as u16
}

/// The hand's motion at `s` seconds (rad), the same for both arms.
fn motion(s: f64) -> [f64; 6] {
    let w = 0.1 * (2.0 * std::f64::consts::PI * 0.5 * s).sin();
    [w, 0.5 * w, -0.5 * w, 0.0, 0.0, 0.0]
}

fn datagram(arm: usize, seq: u64, clutch: bool, q: [f64; 6]) -> [u8; LEN] {
    encode(&Datagram {
        arm,
        seq,
        device_time_ns: 0,
        q_rad: q,
        grip_rad: 0.3,
        clutch,
        camera_pedal: false,
    })
}

/// What the test saw of the pipeline.
struct Seen {
    /// (s, master sample).
    master: Vec<(f64, MasterSample)>,
    /// (s, teleop targets).
    targets: Vec<(f64, TargetSample)>,
    /// (s, commanded joints).
    joints: Vec<(f64, JointSample)>,
}

impl Seen {
    /// Range of arm `arm`'s commanded theta1 in [a, b) s.
    fn moved(&self, arm: usize, a: f64, b: f64) -> f64 {
        let v: Vec<f64> = self
            .joints
            .iter()
            .filter(|(s, _)| *s >= a && *s < b)
            .map(|(_, j)| j.arms[arm].q[0])
            .collect();
        v.iter().cloned().fold(f64::MIN, f64::max) - v.iter().cloned().fold(f64::MAX, f64::min)
    }

    /// Whether arm `arm` was valid in every master sample and engaged in every target in [a, b).
    fn never_held(&self, arm: usize, a: f64, b: f64) -> Result<(), String> {
        for (s, m) in self.master.iter().filter(|(s, _)| *s >= a && *s < b) {
            if m.arms[arm].flags & flags::VALID == 0 {
                return Err(format!(
                    "arm {arm} master sample invalid at {s:.3} s (error {})",
                    m.arms[arm].error
                ));
            }
        }
        for (s, t) in self.targets.iter().filter(|(s, _)| *s >= a && *s < b) {
            if t.arms[arm].flags & flags::ENGAGED == 0 {
                return Err(format!("arm {arm} disengaged at {s:.3} s"));
            }
        }
        Ok(())
    }
}

/// The test's view of the pipeline: subscribers to the master samples, targets and joints.
struct Observer {
    _node: iceoryx2::prelude::Node<ipc::Svc>,
    master: Inlet<MasterSample>,
    targets: Inlet<TargetSample>,
    joints: Inlet<JointSample>,
    sock: std::net::UdpSocket,
    t0: Instant,
}

impl Observer {
    fn open(t: &TestEnv) -> Self {
        let node = ipc::node(&t.prefix, "hostile-observer").unwrap();
        Self {
            master: Inlet::<MasterSample>::open(&node, &t.prefix, &ipc::MASTER, None).unwrap(),
            targets: Inlet::<TargetSample>::open(&node, &t.prefix, &ipc::TARGET, None).unwrap(),
            joints: Inlet::<JointSample>::open(&node, &t.prefix, &ipc::JOINTS, None).unwrap(),
            _node: node,
            sock: std::net::UdpSocket::bind("127.0.0.1:0").unwrap(),
            t0: Instant::now(),
        }
    }

    fn now(&self) -> f64 {
        self.t0.elapsed().as_secs_f64()
    }

    /// Drives the link at 1 kHz for `secs`: `each(s, k)` gives the datagrams of tick `k` at
    /// `s` seconds; the samples seen meanwhile go to `seen`. Returns the datagrams sent.
    fn drive(
        &self,
        secs: f64,
        mut each: impl FnMut(f64, u64) -> Vec<[u8; LEN]>,
        seen: &mut Seen,
    ) -> u64 {
        let addr = format!("127.0.0.1:{}", port());
        let start = Instant::now();
        let mut k = 0u64;
        let mut sent = 0;
        while start.elapsed().as_secs_f64() < secs {
            let s = self.now();
            for d in each(s, k) {
                if self.sock.send_to(&d, &addr).is_ok() {
                    sent += 1;
                }
            }
            while let Ok(Some(m)) = self.master.receive() {
                seen.master.push((s, m));
            }
            while let Ok(Some(x)) = self.targets.receive() {
                seen.targets.push((s, x));
            }
            while let Ok(Some(j)) = self.joints.receive() {
                seen.joints.push((s, j));
            }
            k += 1;
            let next = Duration::from_micros(1000 * k);
            if let Some(d) = next.checked_sub(start.elapsed()) {
                std::thread::sleep(d);
            }
        }
        sent
    }
}

fn seen() -> Seen {
    Seen {
        master: Vec::new(),
        targets: Vec::new(),
        joints: Vec::new(),
    }
}

/// One hostile datagram for arm 0: its number, clutch and kind (0 valid, 1 a NaN joint, 2 a
/// reserved flag bit; all with a correct CRC, so that the arm is known).
#[derive(Debug, Clone)]
struct Hostile {
    seq: u64,
    clutch: bool,
    kind: u8,
}

fn hostile() -> impl Strategy<Value = Vec<Hostile>> {
    let seq = prop_oneof![
        Just(u64::MAX),
        Just(0u64),
        any::<u64>(),
        (0u64..3000),
        (u64::MAX - 3000..=u64::MAX),
    ];
    proptest::collection::vec(
        (seq, any::<bool>(), 0u8..3).prop_map(|(seq, clutch, kind)| Hostile { seq, clutch, kind }),
        1..60,
    )
}

fn hostile_bytes(h: &Hostile, q: [f64; 6]) -> [u8; LEN] {
    let mut q = q;
    if h.kind == 1 {
        q[2] = f64::NAN;
    }
    let mut b = datagram(0, h.seq, h.clutch, q);
    if h.kind == 2 {
        b[7] |= 0x40;
        let crc = crc32fast::hash(&b[..80]);
        b[80..].copy_from_slice(&crc.to_le_bytes());
    }
    b
}

/// After any sequence of arm-0 datagrams, a restarted sender (new numbers from a random start,
/// the clutch pressed then released) makes arm 0 follow again within 1 s; arm 1, fed a good
/// stream throughout, never holds.
#[test]
fn any_datagrams_then_a_restarted_sender_is_followed_and_the_other_arm_never_holds() {
    let _g = pipeline_lock();
    let t = TestEnv::new("sessions");
    let addr = format!("127.0.0.1:{}", port());
    let p = up(&t, &["--source", "udp", &addr]);
    let o = Observer::open(&t);
    let seen = std::cell::RefCell::new(seen());
    // Both arms engage: clutch pressed for 0.5 s, then released and moving.
    let seq1 = std::cell::Cell::new(0u64);
    let mut seq0 = 1_000_000u64;
    o.drive(
        1.5,
        |s, k| {
            seq1.set(seq1.get() + 1);
            seq0 += 1;
            let clutch = k < 500;
            vec![
                datagram(0, seq0, clutch, motion(s)),
                datagram(1, seq1.get(), clutch, motion(s)),
            ]
        },
        &mut seen.borrow_mut(),
    );
    let engaged_at = o.now();
    assert!(
        seen.borrow().moved(1, 1.0, engaged_at) > 1e-3,
        "arm 1 did not follow at the start\n{}",
        p.stderr()
    );
    let mut runner = TestRunner::new(PtConfig {
        cases: 4,
        failure_persistence: None,
        ..PtConfig::default()
    });
    let restart = std::cell::Cell::new(5_000_000u64);
    let result = runner.run(&(hostile(), any::<u64>()), |(bad, start)| {
        let mut seen = seen.borrow_mut();
        let case_t = o.now();
        // The hostile datagrams, one per tick, arm 1 as usual.
        let mut i = 0;
        o.drive(
            bad.len() as f64 * 1e-3 + 0.02,
            |s, _| {
                seq1.set(seq1.get() + 1);
                let mut v = vec![datagram(1, seq1.get(), false, motion(s))];
                if let Some(h) = bad.get(i) {
                    v.push(hostile_bytes(h, motion(s)));
                }
                i += 1;
                v
            },
            &mut seen,
        );
        // The restarted sender: new numbers, clutch pressed 0.2 s, then released and moving.
        restart.set(restart.get().wrapping_add(start % 1_000_000_000));
        let mut s0 = restart.get();
        let restart_t = o.now();
        o.drive(
            1.2,
            |s, k| {
                seq1.set(seq1.get() + 1);
                s0 = s0.wrapping_add(1);
                vec![
                    datagram(0, s0, k < 200, motion(s)),
                    datagram(1, seq1.get(), false, motion(s)),
                ]
            },
            &mut seen,
        );
        let end = o.now();
        let moved = seen.moved(0, restart_t + 0.2, restart_t + 1.2);
        if moved <= 1e-3 {
            return Err(TestCaseError::fail(format!(
                "arm 0 did not follow the restarted sender within 1 s after the clutch (moved {moved} rad)"
            )));
        }
        seen.never_held(1, case_t, end)
            .map_err(TestCaseError::fail)?;
        // The next case starts from here: forget older samples.
        seen.master.retain(|(s, _)| *s >= end);
        seen.targets.retain(|(s, _)| *s >= end);
        seen.joints.retain(|(s, _)| *s >= end);
        Ok(())
    });
    drop(o);
    let logs = stop(p);
    if let Err(e) = result {
        panic!("{e}\n{logs}");
    }
    assert!(
        logs.contains("new sequence session accepted"),
        "no restart in the logs\n{logs}"
    );
    t.assert_no_ipc_left();
}

/// A 2 s flood of garbage at the highest rate Python sends: the log stays short, the link
/// counters account for every datagram, and both arms follow again after a clutch cycle.
#[test]
fn a_garbage_flood_is_counted_not_logged_and_the_arms_follow_again() {
    let _g = pipeline_lock();
    let t = TestEnv::new("flood");
    let addr = format!("127.0.0.1:{}", port());
    let p = up(&t, &["--source", "udp", &addr]);
    let flood = t.write(
        "flood.py",
        "import os, socket, sys, time\n\
         port = int(sys.argv[1])\n\
         s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n\
         junk = [os.urandom(n % 120 + 1) for n in range(512)]\n\
         n = 0\n\
         end = time.monotonic() + 2.0\n\
         while time.monotonic() < end:\n\
         \x20   for j in junk:\n\
         \x20       s.sendto(j, ('127.0.0.1', port))\n\
         \x20   n += len(junk)\n\
         print(n)\n",
    );
    let o = Observer::open(&t);
    let mut seen = seen();
    let mut seq = [0u64; 2];
    let mut good = |s: f64, clutch: bool| {
        let mut v = Vec::new();
        for (arm, n) in seq.iter_mut().enumerate() {
            *n += 1;
            v.push(datagram(arm, *n, clutch, motion(s)));
        }
        v
    };
    let mut sent = o.drive(1.0, |s, k| good(s, k < 500), &mut seen);
    let mut py = Command::new("python3");
    py.arg(&flood).arg(port().to_string());
    let mut flooder = Proc::spawn(py, None);
    sent += o.drive(2.0, |s, _| good(s, false), &mut seen);
    flooder.assert_success(Duration::from_secs(30));
    let flooded: u64 = flooder.stdout().trim().parse().unwrap();
    // After the flood: a clutch cycle, then both arms follow.
    let after = o.now();
    sent += o.drive(1.5, |s, k| good(s, k < 300), &mut seen);
    for arm in 0..2 {
        assert!(
            seen.moved(arm, after + 0.3, after + 1.5) > 1e-3,
            "arm {arm} did not follow after the flood\n{}",
            p.stderr()
        );
    }
    drop(o);
    // Every datagram counted: what reached the socket, and what the kernel dropped.
    std::thread::sleep(Duration::from_millis(300));
    let mut c = Command::new(bin());
    c.arg("status")
        .arg("--config")
        .arg(t.tolerant_config())
        .arg("--prefix")
        .arg(&t.prefix)
        .arg("--json");
    let (_, out, err) = microhand_testkit::run(c, None, Duration::from_secs(20));
    let v: serde_json::Value = serde_json::from_str(out.trim())
        .unwrap_or_else(|e| panic!("status --json: {e}\n{out}{err}"));
    let l = &v["master_link"];
    let n = |k: &str| l[k].as_u64().unwrap_or_else(|| panic!("no {k} in {l}"));
    assert_eq!(
        n("received"),
        n("accepted") + n("malformed") + n("refused_value") + n("refused_sequence"),
        "{l}"
    );
    assert_eq!(
        n("received") + n("kernel_dropped"),
        sent + flooded,
        "every datagram sent is received or counted as dropped: {l}"
    );
    assert!(n("malformed") > 0, "{l}");
    let logs = stop(p);
    let lines = logs.lines().count();
    assert!(
        lines < 600,
        "{lines} log lines for a {flooded}-datagram flood\n{logs}"
    );
    assert!(logs.contains("more like this"), "no summary line\n{logs}");
    // The figures (timing is the benchmarks' to assert, not a test's): printed with --nocapture.
    let counter = |proc_: &str, k: &str| {
        std::fs::read_to_string(t.path(&format!("run/latency/{proc_}.hist.json")))
            .ok()
            .and_then(|r| serde_json::from_str::<serde_json::Value>(&r).ok())
            .and_then(|v| v["counters"][k].as_u64())
    };
    eprintln!(
        "flood: {flooded} garbage datagrams in 2 s; link {l}; {lines} log lines; \
         can-egress deadline misses {:?}, master skips {:?}",
        counter("can-egress", "deadline_misses"),
        counter("master", "master.skips")
    );
    t.assert_no_ipc_left();
}

/// `up ... 2>&1 | head -1`: the launcher loses its output after one line and runs on to its
/// duration, exiting 0, with the pipeline cycling all along.
#[test]
fn a_closed_output_pipe_does_not_stop_the_pipeline() {
    let _g = pipeline_lock();
    let t = TestEnv::new("headone");
    let script = format!(
        "{} up --duration 4 --config {} --prefix {} --run-dir {} 2>&1 | head -1; exit ${{PIPESTATUS[0]}}",
        bin(),
        t.tolerant_config().display(),
        t.prefix,
        t.path("run").display()
    );
    let mut c = Command::new("bash");
    c.arg("-c").arg(&script);
    let (st, out, err) = microhand_testkit::run(c, None, Duration::from_secs(90));
    assert!(st.success(), "up | head -1 exited {st}\n{out}{err}");
    assert_eq!(out.lines().count(), 1, "{out}");
    let report = std::fs::read_to_string(t.path("run/latency/master.hist.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&report).unwrap();
    let cycles = v["counters"]["master.cycles"].as_u64().unwrap();
    assert!(
        cycles > 3000,
        "the master cycled {cycles} times in a 4 s run\n{report}"
    );
    t.assert_no_ipc_left();
}

/// A raw config with `edit`, written without validation (the mistake under test).
fn unvalidated(t: &TestEnv, name: &str, edit: impl FnOnce(&mut RawConfig)) -> std::path::PathBuf {
    let mut raw = RawConfig::built_in().unwrap();
    edit(&mut raw);
    t.write(name, &toml::to_string(&raw).unwrap())
}

fn refused(args: &[&str], needle: &str) {
    let mut c = Command::new(bin());
    c.args(args);
    let (st, out, err) = microhand_testkit::run(c, None, Duration::from_secs(30));
    let text = format!("{out}{err}");
    assert!(!st.success(), "{args:?} was accepted\n{text}");
    assert!(text.contains(needle), "{args:?}: no {needle:?} in\n{text}");
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "{args:?}: not one line\n{text}");
    assert!(
        !text.contains("backtrace") && !text.contains("panicked"),
        "{text}"
    );
}

/// Every operator mistake of the issue is one clear line before anything starts.
#[test]
fn mistakes_are_refused_in_one_line_before_start() {
    let _g = pipeline_lock();
    let t = TestEnv::new("mistakes");
    let p = t.prefix.clone();
    for (name, key, edit) in [
        (
            "script.toml",
            "master_acquisition.synthetic_script",
            Box::new(|r: &mut RawConfig| r.master_acquisition.synthetic_script = "dance".into())
                as Box<dyn FnOnce(&mut RawConfig)>,
        ),
        (
            "l1.toml",
            "master.l1_m",
            Box::new(|r: &mut RawConfig| r.master.l1_m = 5.0),
        ),
        (
            "vel.toml",
            "slave_ik.insertion_velocity_limit_m_s",
            Box::new(|r: &mut RawConfig| r.slave_ik.insertion_velocity_limit_m_s = 1e308),
        ),
    ] {
        let f = unvalidated(&t, name, edit);
        let fs = f.display().to_string();
        refused(&["config", "check", &fs], key);
        refused(&["up", "--config", &fs, "--prefix", &p], key);
    }
    let bad_replay = t.write("bad.csv", "t_s,arm\n0.0,left\n");
    let replay_cfg = unvalidated(&t, "replay.toml", |r| {
        r.master_acquisition.source = microhand_types::config::MasterSource::Replay;
        r.master_acquisition.replay_file = bad_replay.display().to_string();
    });
    refused(
        &["config", "check", &replay_cfg.display().to_string()],
        "replay file",
    );
    refused(
        &[
            "up",
            "--prefix",
            &p,
            "--source",
            "replay",
            &bad_replay.display().to_string(),
        ],
        "CSV header",
    );
    for d in ["nan", "inf", "1e300", "0"] {
        refused(&["up", "--prefix", &p, "--duration", d], "--duration");
    }
    let missing = t.path("no/such/dir/can.log");
    refused(
        &[
            "up",
            "--prefix",
            &p,
            "--can-log",
            &missing.display().to_string(),
        ],
        "--can-log",
    );
    assert!(ipc::alive_nodes(&p).is_empty(), "something started");
    // A second pipeline on a running prefix: refused with the first one's pid.
    let first = up(&t, &[]);
    refused(
        &[
            "up",
            "--config",
            &t.tolerant_config().display().to_string(),
            "--prefix",
            &p,
            "--duration",
            "2",
        ],
        &format!("already running, pid {}", first.pid()),
    );
    stop(first);
    t.assert_no_ipc_left();
}

/// `status` shows real output ages and tells a frozen (SIGSTOP) process from a live one.
#[test]
fn status_tells_a_stopped_process_and_shows_output_ages() {
    let _g = pipeline_lock();
    let t = TestEnv::new("stopped");
    let p = up(&t, &[]);
    let status = || {
        let mut c = Command::new(bin());
        c.arg("status")
            .arg("--config")
            .arg(t.tolerant_config())
            .arg("--prefix")
            .arg(&t.prefix)
            .arg("--json");
        let (_, out, err) = microhand_testkit::run(c, None, Duration::from_secs(20));
        let v: serde_json::Value = serde_json::from_str(out.trim())
            .unwrap_or_else(|e| panic!("status --json: {e}\n{out}{err}"));
        v["processes"].as_array().unwrap().clone()
    };
    let row = |rows: &[serde_json::Value], role: &str| {
        rows.iter()
            .find(|r| r["role"] == role)
            .unwrap_or_else(|| panic!("no {role} in {rows:?}"))
            .clone()
    };
    let rows = status();
    let master = row(&rows, "master");
    let age = master["output_age_ms"].as_f64().unwrap();
    assert!(age > 0.0 && age < 100.0, "master output age {age} ms");
    let teleop = row(&rows, "teleop");
    let pid = teleop["pid"].as_u64().unwrap() as i32;
    // SAFETY: kill(2) on a process of this test's pipeline.
    unsafe { libc::kill(pid, libc::SIGSTOP) };
    let frozen = row(&status(), "teleop");
    // SAFETY: as above.
    unsafe { libc::kill(pid, libc::SIGCONT) };
    assert_eq!(frozen["state"], "stopped", "{frozen}");
    assert_eq!(frozen["pid"].as_u64(), Some(pid as u64), "{frozen}");
    let logs = stop(p);
    assert!(!logs.contains("panicked"), "{logs}");
    t.assert_no_ipc_left();
}
