//! `microhand chaos --trials N`: fault injection on a running pipeline.
//!
//! For every process role in turn, and for each signal (`kill`: SIGKILL; `stop`: SIGSTOP for
//! 200 ms, a hang; `pause`: SIGSTOP for `--pause-ms`, then SIGCONT, a transient), it waits until
//! the slave is moving under teleoperation, waits a random moment, then attacks the process and
//! measures, from the pipeline's own samples (all `CLOCK_MONOTONIC`):
//! * detection: the first watchdog state that withdraws the permit (a hold, then for a kill or
//!   a hang the latch), after the attack (for the watchdog itself: the first egress cycle that
//!   halts or quick-stops for lack of a fresh permit);
//! * quick stop: the first egress cycle that put quick stop (controlword 0x02) on the bus (for
//!   the CAN egress itself, which cannot: the first EMCY of a drive that faulted on SYNC loss).
//!   A kill or a hang must latch and quick-stop (within `watchdog.latch_after_ms` + 10 ms); a
//!   pause must hold (Halt) and resume by itself, with no latch and no quick stop.
//!
//! A frozen process is then killed (a hung stage is treated as dead) and the launcher restarts
//! it; chaos waits until every stage produces again, resets the e-stop as an operator would,
//! engages with the console clutch, and checks that the first motion stays within the joint
//! velocity limits. It prints a table per role: trials, detection and quick-stop times
//! (min / median / max) and failures. `--soak SECONDS` instead attacks random processes with
//! random signals until the time is up, reporting every trial. A soak keeps within the
//! launcher's restart budget (`supervision.max_restarts` per `supervision.restart_window_s`):
//! a kill or a hang of a process that used its budget is replaced by a pause of the same
//! process (a restart beyond the budget stops the run, by design: [`soak_pick`]).

use anyhow::{Context, bail};
use microhand_types::config::{Config, RestartPolicy};
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{
    ARMS, CanBatch, FeedbackSample, JointSample, ProcessStatus, SafetySample, UserCommand, command,
    flags,
};
use microhand_types::time::{monotonic_ns, realtime_ns};
use serde::Serialize;
use std::time::Duration;

/// `microhand chaos` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct ChaosArgs {
    /// Configuration file of the running pipeline.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Service prefix of the running pipeline.
    #[arg(long)]
    pub prefix: Option<String>,
    /// Trials per role and signal.
    #[arg(long, default_value_t = 3)]
    pub trials: u32,
    /// Roles to attack (default: every role the supervisor restarts).
    #[arg(long, value_delimiter = ',')]
    pub roles: Vec<String>,
    /// Signals: kill, stop (a 200 ms hang, then kill), pause (`--pause-ms`, then continue).
    #[arg(long, value_delimiter = ',', default_values_t = vec!["kill".to_string(), "stop".to_string(), "pause".to_string()])]
    pub signals: Vec<String>,
    /// Write every trial as JSON to this file.
    #[arg(long)]
    pub json: Option<std::path::PathBuf>,
    /// Seed of the random kill moments.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Length of a `pause` (SIGSTOP, then SIGCONT), ms: below `watchdog.latch_after_ms` it must
    /// be a hold, above it a latch.
    #[arg(long, default_value_t = 10)]
    pub pause_ms: u64,
    /// Soak: random processes and signals (of `--roles`, `--signals`) until SECONDS are up,
    /// instead of `--trials` per role and signal.
    #[arg(long)]
    pub soak: Option<f64>,
}

/// One trial's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    /// Attacked role.
    pub role: String,
    /// `kill` or `stop`.
    pub signal: String,
    /// Process id attacked.
    pub pid: u32,
    /// Kill time, `CLOCK_MONOTONIC` ns.
    pub kill_mono_ns: u64,
    /// Kill time, wall clock µs (to match the CAN log).
    pub kill_wall_us: u64,
    /// Fault detected after, ms: the first safety reaction of any component (the egress's
    /// quick stop on a stale command or permit, or the watchdog's permit withdrawal).
    pub detect_ms: Option<f64>,
    /// The watchdog's own permit withdrawal after, ms (it latches the e-stop).
    pub watchdog_ms: Option<f64>,
    /// Quick stop (or drive fault) on the bus after, ms.
    pub quick_stop_ms: Option<f64>,
    /// The first Halt (a hold) on the bus after, ms.
    pub halt_ms: Option<f64>,
    /// The watchdog latched its e-stop after the attack.
    pub latched: bool,
    /// The watchdog reported a hold after the attack.
    pub held: bool,
    /// Length of a `pause`, ms (None for kill and stop).
    pub pause_ms: Option<u64>,
    /// Whether quick stop was measured by the drives' EMCY (egress killed) instead.
    pub by_drive_fault: bool,
    /// Recovery (restart, reset, engagement) succeeded.
    pub recovered: bool,
    /// Largest first-second joint step after re-engagement relative to its limit (<= 1 is ok).
    pub first_motion_ratio: Option<f64>,
    /// Wall time (µs) when motion resumed after the re-engagement.
    pub resumed_wall_us: Option<u64>,
    /// What went wrong, if anything.
    pub failure: Option<String>,
}

struct Observer {
    safety: Inlet<SafetySample>,
    feedback: Inlet<FeedbackSample>,
    joints: Inlet<JointSample>,
    commands: Outlet<UserCommand>,
    buses: Vec<Inlet<CanBatch>>,
    last_safety: Option<SafetySample>,
    last_feedback: Option<FeedbackSample>,
    last_joints: Option<JointSample>,
    cmd_seq: u64,
    source: u32,
    node: iceoryx2::prelude::Node<ipc::Svc>,
    prefix: String,
}

/// Events seen while draining.
#[derive(Default)]
struct Seen {
    permit_withdrawn_ns: Option<u64>,
    quick_stop_ns: Option<u64>,
    halt_ns: Option<u64>,
    latched_ns: Option<u64>,
    hold_ns: Option<u64>,
    emcy_ns: Option<u64>,
}

impl Observer {
    fn new(cfg: &Config) -> anyhow::Result<Self> {
        let prefix = cfg.pipeline.service_prefix.clone();
        let node = ipc::node(&prefix, &format!("chaos-{}", std::process::id()))?;
        let mut buses = Vec::new();
        for b in 0..cfg.can.bus.len() {
            buses.push(Inlet::open(
                &node,
                &prefix,
                &ipc::bus_spec("bus"),
                Some(&ipc::bus_rx_name(b)),
            )?);
        }
        Ok(Self {
            safety: Inlet::open(&node, &prefix, &ipc::SAFETY, None)?,
            feedback: Inlet::open(&node, &prefix, &ipc::FEEDBACK, None)?,
            joints: Inlet::open(&node, &prefix, &ipc::JOINTS, None)?,
            commands: Outlet::open(&node, &prefix, &ipc::COMMAND, None)?,
            buses,
            last_safety: None,
            last_feedback: None,
            last_joints: None,
            cmd_seq: realtime_ns(),
            source: 90,
            node,
            prefix,
        })
    }

    /// Drains every input; records the first events after `since_ns`.
    fn drain(&mut self, since_ns: u64, seen: &mut Seen, joints: Option<&mut Vec<JointSample>>) {
        while let Ok(Some(s)) = self.safety.receive() {
            if s.t_ns >= since_ns && s.motion_permitted == 0 && seen.permit_withdrawn_ns.is_none() {
                seen.permit_withdrawn_ns = Some(s.t_ns);
            }
            if s.t_ns >= since_ns && s.estop_latched == 1 && seen.latched_ns.is_none() {
                seen.latched_ns = Some(s.t_ns);
            }
            if s.t_ns >= since_ns && s.hold == 1 && seen.hold_ns.is_none() {
                seen.hold_ns = Some(s.t_ns);
            }
            self.last_safety = Some(s);
        }
        while let Ok(Some(f)) = self.feedback.receive() {
            let t = f.header.t_stage_ns[microhand_types::sample::stage::EGRESS];
            if f.quick_stop == 1 && t >= since_ns && seen.quick_stop_ns.is_none() {
                seen.quick_stop_ns = Some(t);
            }
            if f.halted == 1 && t >= since_ns && seen.halt_ns.is_none() {
                seen.halt_ns = Some(t);
            }
            self.last_feedback = Some(f);
        }
        let mut js = joints;
        while let Ok(Some(j)) = self.joints.receive() {
            if let Some(v) = js.as_deref_mut() {
                v.push(j);
            }
            self.last_joints = Some(j);
        }
        let now = monotonic_ns();
        for b in &self.buses {
            while let Ok(Some(batch)) = b.receive() {
                let n = (batch.count as usize).min(batch.frames.len());
                let emcy = batch.frames[..n].iter().any(|f| {
                    (0x081..=0x0FF).contains(&f.id) && f.len == 8 && f.data[..2] != [0, 0]
                });
                if emcy && now >= since_ns && seen.emcy_ns.is_none() {
                    seen.emcy_ns = Some(now);
                }
            }
        }
    }

    fn send(&mut self, kind: u32, value: f64) -> anyhow::Result<()> {
        self.cmd_seq += 1;
        self.commands.send(UserCommand {
            seq: self.cmd_seq,
            t_ns: monotonic_ns(),
            value,
            kind,
            source: self.source,
        })?;
        Ok(())
    }

    fn pid_of(&self, role: &str) -> Option<(u32, u64)> {
        let spec = ipc::STATUS;
        let inlet = Inlet::<ProcessStatus>::open(
            &self.node,
            &self.prefix,
            &spec,
            Some(&ipc::status_name(role)),
        )
        .ok()?;
        for _ in 0..50 {
            if let Ok((Some(s), _)) = inlet.latest() {
                return Some((s.pid, s.t_ns));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }

    fn moving(&self) -> bool {
        let permitted = self.last_safety.is_some_and(|s| s.motion_permitted == 1);
        let moving = self.last_feedback.is_some_and(|f| f.moving == 1);
        let engaged = self
            .last_joints
            .is_some_and(|j| (0..ARMS).any(|a| j.arms[a].flags & flags::ENGAGED != 0));
        permitted && moving && engaged
    }

    /// Waits until the slave moves under teleoperation; resets and engages as an operator would.
    fn wait_moving(&mut self, timeout: Duration) -> anyhow::Result<()> {
        let end = monotonic_ns() + timeout.as_nanos() as u64;
        let mut seen = Seen::default();
        let mut last_action = 0u64;
        while monotonic_ns() < end {
            self.drain(u64::MAX, &mut seen, None);
            if self.moving() {
                return Ok(());
            }
            let now = monotonic_ns();
            if now > last_action + 300_000_000 {
                last_action = now;
                let latched = self.last_safety.is_some_and(|s| s.estop_latched == 1);
                if latched {
                    self.send(command::RESET, 0.0)?;
                } else if self.last_safety.is_some_and(|s| s.motion_permitted == 1) {
                    // Engage: press and release the console clutch.
                    self.send(command::CLUTCH, 1.0)?;
                    std::thread::sleep(Duration::from_millis(30));
                    self.send(command::CLUTCH, 0.0)?;
                }
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        bail!("the slave did not move under teleoperation within {timeout:?}")
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

/// Joint step limits per cycle (theta1, theta2, theta3 [m], theta4..6).
fn limits(cfg: &Config) -> [f64; 6] {
    let dt = f64::from(cfg.pipeline.cycle_period_us) * 1e-6;
    let v = cfg.slave_ik.rotary_velocity_limit_rad_s;
    [
        v[0] * dt,
        v[1] * dt,
        cfg.slave_ik.insertion_velocity_limit_m_s * dt,
        v[2] * dt,
        v[3] * dt,
        v[4] * dt,
    ]
}

fn step_ratio(js: &[JointSample], lim: &[f64; 6]) -> f64 {
    let mut worst: f64 = 0.0;
    for w in js.windows(2) {
        if w[1].header.seq != w[0].header.seq + 1 {
            continue;
        }
        for a in 0..ARMS {
            if w[0].arms[a].flags & flags::VALID == 0 || w[1].arms[a].flags & flags::VALID == 0 {
                continue;
            }
            // Two holds in a row: while the drives do not follow commands, the slave IK's hold
            // tracks the measured joints (re-seeding, so that the next motion starts where the
            // arm is); that is the drives' own motion, not a commanded step.
            if w[0].arms[a].flags & flags::HOLD != 0 && w[1].arms[a].flags & flags::HOLD != 0 {
                continue;
            }
            for j in 0..6 {
                worst = worst.max((w[1].arms[a].q[j] - w[0].arms[a].q[j]).abs() / lim[j]);
            }
        }
    }
    worst
}

fn log_trial(log: &mut dyn std::io::Write, t: &Trial, cfg: &Config) {
    let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
    let _ = writeln!(
        log,
        "{:<11} {:<5} pid {:<7} detect {:>7} ms  halt {:>7} ms  quick stop {:>7} ms  hold {} latched {} recovered {}{}",
        t.role,
        t.signal,
        t.pid,
        f(t.detect_ms),
        f(t.halt_ms),
        f(t.quick_stop_ms),
        t.held,
        t.latched,
        t.recovered,
        match (&t.failure, trial_ok(t, cfg)) {
            (Some(e), _) => format!("  FAILED: {e}"),
            (None, false) => "  MISSED a requirement".to_string(),
            (None, true) => String::new(),
        },
    );
}

/// Runs one attack of `role` with `signal` (module docs) and returns its outcome.
#[allow(clippy::too_many_arguments)]
fn one_trial(
    obs: &mut Observer,
    cfg: &Config,
    role: &str,
    signal: &str,
    sig: i32,
    pause_ms: u64,
    lim: &[f64; 6],
    next_rand: &mut dyn FnMut() -> u64,
    log: &mut dyn std::io::Write,
) -> Trial {
    let mut t = Trial {
        role: role.to_string(),
        signal: signal.to_string(),
        pid: 0,
        kill_mono_ns: 0,
        kill_wall_us: 0,
        detect_ms: None,
        watchdog_ms: None,
        quick_stop_ms: None,
        halt_ms: None,
        latched: false,
        held: false,
        pause_ms: (signal == "pause").then_some(pause_ms),
        by_drive_fault: false,
        recovered: false,
        first_motion_ratio: None,
        resumed_wall_us: None,
        failure: None,
    };
    if let Err(e) = obs.wait_moving(Duration::from_secs(20)) {
        t.failure = Some(format!("{e:#}"));
        return t;
    }
    let Some((pid, _)) = obs.pid_of(role) else {
        t.failure = Some("no status from the process".into());
        return t;
    };
    // A random moment within the next 400 ms, while moving; the slave must still be
    // moving at that moment, or the measurement would time an earlier stop.
    let mut armed = false;
    for _ in 0..10 {
        let delay = Duration::from_micros(next_rand() % 400_000);
        let mut seen = Seen::default();
        let until = monotonic_ns() + delay.as_nanos() as u64;
        while monotonic_ns() < until {
            obs.drain(u64::MAX, &mut seen, None);
            std::thread::sleep(Duration::from_micros(500));
        }
        if obs.moving() {
            armed = true;
            break;
        }
        let _ = obs.wait_moving(Duration::from_secs(10));
    }
    if !armed {
        t.failure = Some("the slave was not moving at the kill moment".into());
        return t;
    }
    t.pid = pid;
    let mut seen = Seen::default();
    t.kill_wall_us = realtime_ns() / 1000;
    t.kill_mono_ns = monotonic_ns();
    // SAFETY: kill(2) with a pid read from the process's own status report.
    unsafe {
        libc::kill(pid as i32, sig);
    }
    let pause = signal == "pause";
    if pause {
        let until = t.kill_mono_ns + pause_ms * 1_000_000;
        while monotonic_ns() < until {
            obs.drain(t.kill_mono_ns, &mut seen, None);
            std::thread::sleep(Duration::from_micros(200));
        }
        // SAFETY: as above.
        unsafe {
            libc::kill(pid as i32, libc::SIGCONT);
        }
    }
    let end = t.kill_mono_ns + 200_000_000;
    while monotonic_ns() < end {
        obs.drain(t.kill_mono_ns, &mut seen, None);
        std::thread::sleep(Duration::from_micros(200));
    }
    let k = t.kill_mono_ns as f64;
    let ms = |n: Option<u64>| n.map(|n| (n as f64 - k) / 1e6);
    t.latched = seen.latched_ns.is_some();
    t.held = seen.hold_ns.is_some();
    t.halt_ms = ms(seen.halt_ns);
    if role == "watchdog" {
        // The egress's own protection: Halt on a stale permit, quick stop beyond the latch
        // threshold (and the watchdog latches when it comes back from such a stop).
        t.detect_ms = match (ms(seen.halt_ns), ms(seen.quick_stop_ns)) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        t.quick_stop_ms = ms(seen.quick_stop_ns);
    } else if role == "can-egress" {
        t.detect_ms = ms(seen.permit_withdrawn_ns);
        t.quick_stop_ms = ms(seen.emcy_ns);
        t.by_drive_fault = true;
    } else {
        t.watchdog_ms = ms(seen.permit_withdrawn_ns);
        t.quick_stop_ms = ms(seen.quick_stop_ns);
        t.detect_ms = [t.watchdog_ms, t.halt_ms, t.quick_stop_ms]
            .into_iter()
            .flatten()
            .reduce(f64::min);
    }
    if role == "can-egress" {
        t.watchdog_ms = t.detect_ms;
    }
    if pause {
        // A transient: the pipeline resumes by itself (teleop re-anchors), or, when the pause
        // latched (longer than latch_after_ms), after the operator's reset and engagement.
        await_recovery(obs, &mut t, lim);
        log_trial(log, &t, cfg);
        return t;
    }
    if sig == libc::SIGSTOP {
        // A hung process is treated as dead: kill it so the launcher restarts it.
        // SAFETY: as above.
        unsafe {
            libc::kill(pid as i32, libc::SIGKILL);
        }
    }
    // Recovery: a new process, then the operator resets and engages.
    let end = monotonic_ns() + 10_000_000_000;
    let mut restarted = false;
    while monotonic_ns() < end {
        if obs.pid_of(role).is_some_and(|(p, _)| p != pid) {
            restarted = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    if !restarted {
        t.failure = Some("not restarted within 10 s".into());
        return t;
    }
    await_recovery(obs, &mut t, lim);
    log_trial(log, &t, cfg);
    t
}

/// Waits until the slave moves again (15 s at most), then watches its joints for a second:
/// the trial's recovery and the largest first-motion step against the velocity limit.
fn await_recovery(obs: &mut Observer, t: &mut Trial, lim: &[f64; 6]) {
    let mut js = Vec::new();
    match obs.wait_moving(Duration::from_secs(15)) {
        Ok(()) => {
            t.recovered = true;
            t.resumed_wall_us = Some(realtime_ns() / 1000);
            let end = monotonic_ns() + 1_000_000_000;
            let mut seen = Seen::default();
            while monotonic_ns() < end {
                obs.drain(u64::MAX, &mut seen, Some(&mut js));
                std::thread::sleep(Duration::from_millis(1));
            }
            t.first_motion_ratio = Some(step_ratio(&js, lim));
        }
        Err(e) => t.failure = Some(format!("no recovery: {e:#}")),
    }
}

/// Runs the trials against the running pipeline of `cfg`; returns every trial.
pub fn run_trials(
    args: &ChaosArgs,
    cfg: &Config,
    log: &mut dyn std::io::Write,
) -> anyhow::Result<Vec<Trial>> {
    let mut obs = Observer::new(cfg)?;
    let roles: Vec<String> = if args.roles.is_empty() {
        microhand_runtime::Role::all(cfg)
            .into_iter()
            .filter(|r| r.restart_policy(cfg) == RestartPolicy::OnFailure)
            .map(|r| r.name().to_string())
            .collect()
    } else {
        args.roles.clone()
    };
    let mut sigs = Vec::new();
    for signal in &args.signals {
        sigs.push(match signal.as_str() {
            "kill" => (signal.clone(), libc::SIGKILL),
            "stop" | "pause" => (signal.clone(), libc::SIGSTOP),
            other => bail!("unknown signal {other:?}: kill, stop or pause"),
        });
    }
    if roles.is_empty() || sigs.is_empty() {
        bail!("no roles or no signals to attack");
    }
    let lim = limits(cfg);
    let mut rng = args.seed.max(1);
    let mut next_rand = move || {
        // xorshift64*: reproducible random kill moments.
        rng ^= rng >> 12;
        rng ^= rng << 25;
        rng ^= rng >> 27;
        rng.wrapping_mul(0x2545_F491_4F6C_DD1D)
    };
    let mut trials = Vec::new();
    obs.wait_moving(Duration::from_secs(20))
        .context("before the first trial")?;
    if let Some(secs) = args.soak {
        if !(secs.is_finite() && secs > 0.0) {
            bail!("--soak must be a positive number of seconds");
        }
        let end = monotonic_ns() + (secs * 1e9) as u64;
        let window_ns = (cfg.supervision.restart_window_s * 1e9) as u64;
        let mut restarts: Vec<(usize, u64)> = Vec::new();
        let pause = sigs.iter().position(|(s, _)| s == "pause");
        while monotonic_ns() < end {
            let now = monotonic_ns();
            let r = (next_rand() % roles.len() as u64) as usize;
            let k = (next_rand() % sigs.len() as u64) as usize;
            let restarting = sigs[k].0 != "pause";
            let Some(k) = soak_pick(
                &restarts,
                r,
                k,
                restarting,
                pause,
                now,
                window_ns,
                cfg.supervision.max_restarts,
            ) else {
                // Budget used and no pause to replace the signal with: wait for the window.
                std::thread::sleep(Duration::from_millis(200));
                continue;
            };
            let role = &roles[r];
            let (signal, sig) = &sigs[k];
            let t = one_trial(
                &mut obs,
                cfg,
                role,
                signal,
                *sig,
                args.pause_ms,
                &lim,
                &mut next_rand,
                log,
            );
            if sigs[k].0 != "pause" {
                // The launcher counts the death, at the kill (a random moment in the trial),
                // plus a margin for a hang's kill 200 ms later and the launcher's reaction.
                let at = if t.kill_mono_ns > 0 {
                    t.kill_mono_ns
                } else {
                    now
                };
                restarts.push((r, at.saturating_add(SOAK_RESTART_MARGIN_NS)));
            }
            trials.push(t);
        }
        return Ok(trials);
    }
    for role in &roles {
        for (signal, sig) in &sigs {
            for _ in 0..args.trials {
                let t = one_trial(
                    &mut obs,
                    cfg,
                    role,
                    signal,
                    *sig,
                    args.pause_ms,
                    &lim,
                    &mut next_rand,
                    log,
                );
                trials.push(t);
            }
        }
    }
    Ok(trials)
}

/// Margin added to a soak's kill times when it keeps within the launcher's restart window, ns.
pub const SOAK_RESTART_MARGIN_NS: u64 = 2_000_000_000;

/// The signal a soak sends to role `role` at `now_ns`: `signal` (an index of the signals),
/// unless it restarts the process (`restarting`: kill, or a hang ended by a kill) and the role
/// already had `max_restarts` restarts within `window_ns` (`restarts`: (role, time) of this
/// soak's kills and hangs); then the pause (`pause`), or None when pauses are not attacked.
#[allow(clippy::too_many_arguments)]
pub fn soak_pick(
    restarts: &[(usize, u64)],
    role: usize,
    signal: usize,
    restarting: bool,
    pause: Option<usize>,
    now_ns: u64,
    window_ns: u64,
    max_restarts: u32,
) -> Option<usize> {
    if !restarting {
        return Some(signal);
    }
    let used = restarts
        .iter()
        .filter(|(r, t)| *r == role && now_ns.saturating_sub(*t) < window_ns)
        .count();
    if used < max_restarts as usize {
        Some(signal)
    } else {
        pause
    }
}

/// Whether a trial met the requirements: detection (the hold) within 5 ms, recovery, a first
/// motion within the velocity limits; a kill or a hang latched and quick-stopped within
/// `watchdog.latch_after_ms` + 10 ms (the drives' SYNC-loss fault within their timeout + 10 ms
/// when the egress itself is attacked); a pause shorter than `watchdog.latch_after_ms` held
/// without a latch or a quick stop.
pub fn trial_ok(t: &Trial, cfg: &Config) -> bool {
    let latch_ms = f64::from(cfg.watchdog.latch_after_ms);
    let common = t.failure.is_none()
        && t.recovered
        && t.detect_ms.is_some_and(|d| d <= 5.0)
        && t.first_motion_ratio.is_some_and(|r| r <= 1.0 + 1e-6);
    if let Some(p) = t.pause_ms {
        // Shorter than the latch threshold: a hold, never a latch or a quick stop.
        common && (p as f64 >= latch_ms || (!t.latched && t.quick_stop_ms.is_none()))
    } else {
        // Without the egress the drives stop themselves on SYNC loss, after their timeout
        // (above the latch threshold, so that a transient never faults them).
        let bound_ms = if t.by_drive_fault {
            f64::from(cfg.drive_sim.sync_timeout_cycles) * f64::from(cfg.pipeline.cycle_period_us)
                / 1000.0
        } else {
            latch_ms
        } + 10.0;
        common
            && (t.latched || t.role == "watchdog")
            && t.quick_stop_ms.is_some_and(|q| q <= bound_ms)
    }
}

/// `microhand chaos`: runs the trials and prints the table. Returns true when all passed.
pub fn run(args: &ChaosArgs, cfg: &Config, out: &mut dyn std::io::Write) -> anyhow::Result<bool> {
    let trials = run_trials(args, cfg, out)?;
    writeln!(
        out,
        "\n{:<11} {:>6} {:>26} {:>26} {:>8}",
        "process", "trials", "detection ms min/med/max", "quick stop ms min/med/max", "failures"
    )?;
    let mut roles: Vec<&str> = Vec::new();
    for t in &trials {
        if !roles.contains(&t.role.as_str()) {
            roles.push(t.role.as_str());
        }
    }
    let mut all_ok = true;
    for role in roles {
        let ts: Vec<&Trial> = trials.iter().filter(|t| t.role == role).collect();
        let mut d: Vec<f64> = ts.iter().filter_map(|t| t.detect_ms).collect();
        let mut q: Vec<f64> = ts.iter().filter_map(|t| t.quick_stop_ms).collect();
        let fails = ts.iter().filter(|t| !trial_ok(t, cfg)).count();
        all_ok &= fails == 0;
        let fmt = |v: &mut Vec<f64>| {
            if v.is_empty() {
                "-".to_string()
            } else {
                let mn = v.iter().cloned().fold(f64::INFINITY, f64::min);
                let mx = v.iter().cloned().fold(0.0, f64::max);
                format!("{mn:.2} / {:.2} / {mx:.2}", median(v))
            }
        };
        writeln!(
            out,
            "{role:<11} {:>6} {:>26} {:>26} {:>8}",
            ts.len(),
            fmt(&mut d),
            fmt(&mut q),
            fails
        )?;
    }
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&trials)?)?;
    }
    Ok(all_ok)
}

#[cfg(test)]
mod tests {
    use super::soak_pick;

    const S: u64 = 1_000_000_000;

    #[test]
    fn a_soak_keeps_within_the_restart_budget() {
        // Signals: 0 kill, 1 stop, 2 pause. Budget: 3 restarts per 60 s.
        let restarts = [(4, 10 * S), (4, 20 * S), (4, 30 * S), (1, 30 * S)];
        // Role 4 used its budget: its kill becomes a pause, its pause stays one.
        assert_eq!(
            soak_pick(&restarts, 4, 0, true, Some(2), 40 * S, 60 * S, 3),
            Some(2)
        );
        assert_eq!(
            soak_pick(&restarts, 4, 1, true, Some(2), 40 * S, 60 * S, 3),
            Some(2)
        );
        assert_eq!(
            soak_pick(&restarts, 4, 2, false, Some(2), 40 * S, 60 * S, 3),
            Some(2)
        );
        // Another role still has budget.
        assert_eq!(
            soak_pick(&restarts, 1, 0, true, Some(2), 40 * S, 60 * S, 3),
            Some(0)
        );
        // Once the first restart left the window, role 4 may be killed again.
        assert_eq!(
            soak_pick(&restarts, 4, 0, true, Some(2), 71 * S, 60 * S, 3),
            Some(0)
        );
        // Without pauses to attack: nothing now.
        assert_eq!(
            soak_pick(&restarts, 4, 0, true, None, 40 * S, 60 * S, 3),
            None
        );
    }
}
