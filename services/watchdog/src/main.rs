//! Watchdog process: every `watchdog.period_us` it drains every stage's output topic (their
//! receive times are the deadlines' inputs), checks iceoryx2's node list for dead processes,
//! applies the operator commands, runs [`microhand_watchdog::Watchdog::step`] and publishes the
//! safety state, the only source of "motion permitted".

use clap::Parser;
use microhand::shell::{self, ServiceArgs, StatusReporter};
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{
    CommandAck, FeedbackSample, JointSample, MasterSample, MotorSample, SafetySample, TargetSample,
    UserCommand, flags, stage,
};
use microhand_types::time::{MonitorClock, monotonic_ns, sleep_until_ns};
use microhand_watchdog::{
    Observation, Outcome, STAGE_NAMES, STAGES, Watchdog, aligned_tick, reason_names,
};

#[derive(Parser, Debug)]
#[command(about = "MicroHand watchdog")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

/// Node-list scan period. iceoryx2 sees a dead process at once (its node's file lock is gone),
/// but a scan walks the node directory and costs about 0.8 ms here, so it runs every 50 ms on
/// its own thread at normal scheduling (never delaying the real-time loop or, on a shared CPU, a
/// pipeline stage); the per-stage output deadline (`watchdog.stage_timeout_us`) is what detects
/// a death or a hang within 5 ms, and the scan names the cause.
const NODE_SCAN: std::time::Duration = std::time::Duration::from_millis(50);

/// The node scanner's latest result, one word: bit i = stage i's node is listed and alive, bit
/// 8 + i = listed and dead (its owner is gone), bit 16 = at least one scan done.
fn spawn_node_scanner(
    prefix: String,
    term: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> anyhow::Result<std::sync::Arc<std::sync::atomic::AtomicU32>> {
    use std::sync::atomic::{AtomicU32, Ordering};
    let word = std::sync::Arc::new(AtomicU32::new(0));
    let out = std::sync::Arc::clone(&word);
    let names: Vec<String> = STAGE_NAMES
        .iter()
        .map(|r| format!("{prefix}.{r}"))
        .collect();
    std::thread::Builder::new()
        .name("node-scan".into())
        .spawn(move || {
            while !shell::terminating(&term) {
                let nodes = ipc::list_nodes(&prefix);
                let mut w = 1u32 << 16;
                for (i, name) in names.iter().enumerate() {
                    match nodes.iter().find(|(n, _)| n == name).map(|(_, a)| *a) {
                        Some(true) => w |= 1 << i,
                        Some(false) => w |= 1 << (8 + i),
                        None => {}
                    }
                }
                out.store(w, Ordering::Release);
                std::thread::sleep(NODE_SCAN);
            }
        })?;
    Ok(word)
}
/// Fewest feedback samples without a drive's TPDO after which that drive counts as missing
/// (the count used is the stage timeout in cycles, at least this).
const MISSING_CYCLES: u32 = 3;

/// Drains a stage's topic; the stage's output time is its own publish stamp (not our drain
/// time, which lags by up to one watchdog period), capped at `now`.
fn drain<T: iceoryx2::prelude::ZeroCopySend + core::fmt::Debug + Copy + 'static>(
    inlet: &Inlet<T>,
    clock: &MonitorClock,
    now: u64,
    seen: &mut Option<u64>,
    stamp: impl Fn(&T) -> u64,
) -> Option<T> {
    let mut last = None;
    while let Ok(Some(s)) = inlet.receive() {
        let t = clock.at(stamp(&s).min(now));
        *seen = Some(seen.map_or(t, |p| p.max(t)));
        last = Some(s);
    }
    last
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let _log = shell::init_logging("watchdog");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let prefix = cfg.pipeline.service_prefix.clone();
    let node = ipc::node(&prefix, "watchdog")?;
    let master = Inlet::<MasterSample>::open(&node, &prefix, &ipc::MASTER, None)?;
    let target = Inlet::<TargetSample>::open(&node, &prefix, &ipc::TARGET, None)?;
    let joints = Inlet::<JointSample>::open(&node, &prefix, &ipc::JOINTS, None)?;
    let motors = Inlet::<MotorSample>::open(&node, &prefix, &ipc::MOTORS, None)?;
    let feedback = Inlet::<FeedbackSample>::open(&node, &prefix, &ipc::FEEDBACK, None)?;
    let commands = Inlet::<UserCommand>::open(&node, &prefix, &ipc::COMMAND, None)?;
    let outlet = Outlet::<SafetySample>::open(&node, &prefix, &ipc::SAFETY, None)?;
    // One acknowledgement per command handled; the consoles poll it (no wake-up to send).
    let acks = Outlet::<CommandAck>::open(&node, &prefix, &ipc::COMMAND_ACK, None)?;
    let mut status = StatusReporter::new(&node, &prefix, "watchdog")?;
    let mut wd = Watchdog::new(&cfg);
    if args.common.restarted {
        wd.latch(microhand_types::sample::reason::PROCESS_DEAD);
        tracing::error!(
            "watchdog restarted after a failure: starting with the e-stop latched (reset needed)"
        );
    }
    let mut obs = Observation::default();
    let period = u64::from(cfg.watchdog.period_us) * 1000;
    let mut next = monotonic_ns() + period;
    // Spawned before this thread turns real-time: the scanner stays on normal scheduling.
    let scan = spawn_node_scanner(prefix.clone(), std::sync::Arc::clone(&term))?;
    let mut known = [false; STAGES];
    let mut drive_fault_logged = false;
    let mut silent = [0u32; microhand_types::sample::DRIVES];
    let mut enabled_once = false;
    let missing_cycles =
        (cfg.watchdog.stage_timeout_us / cfg.pipeline.cycle_period_us).max(MISSING_CYCLES);
    shell::apply_realtime(&cfg);
    // The safety monitor outranks the pipeline it watches: a busy stage never delays detection.
    if cfg.pipeline.realtime_priority > 0 {
        let param = libc::sched_param {
            sched_priority: (cfg.pipeline.realtime_priority + 10).min(98) as libc::c_int,
        };
        // SAFETY: sched_setscheduler on this process with a valid sched_param.
        unsafe {
            libc::sched_setscheduler(0, libc::SCHED_FIFO, &param);
        }
    }
    shell::announce_ready();
    // The latest master acquisition time: the ticks are phased after it (see aligned_tick).
    let mut anchor: Option<u64> = None;
    // Deadlines run on this watchdog's own time: a host stall that froze it (and, as a rule,
    // the pipeline with it) is not a stage's fault. A stage that hangs while the watchdog runs
    // is detected as before.
    let mut clock = MonitorClock::new(period);
    while !shell::terminating(&term) {
        sleep_until_ns(next);
        let wall = monotonic_ns();
        let stall = clock.tick(next, wall);
        if stall > u64::from(cfg.watchdog.stage_timeout_us) * 1000 {
            tracing::warn!(
                stall_us = stall / 1000,
                "watchdog was not scheduled (host stall): that time is not counted against the stages"
            );
        }
        let now = clock.now(wall);
        if let Some(m) = drain(&master, &clock, wall, &mut obs.last_output_ns[0], |s| {
            s.header.t_stage_ns[stage::MASTER]
        }) {
            anchor = Some(m.header.t_acquire_ns).filter(|t| *t > 0 && *t <= wall);
        }
        // Never earlier than a quarter period from now: a late tick does not cause a burst.
        next = aligned_tick(next + period, anchor, period).max(wall + period / 4);
        if let Some(t) = drain(&target, &clock, wall, &mut obs.last_output_ns[1], |s| {
            s.header.t_stage_ns[stage::TELEOP]
        }) {
            obs.engaged = t.arms.iter().any(|a| a.flags & flags::ENGAGED != 0);
        }
        drain(&joints, &clock, wall, &mut obs.last_output_ns[2], |s| {
            s.header.t_stage_ns[stage::SLAVE_IK]
        });
        drain(&motors, &clock, wall, &mut obs.last_output_ns[3], |s| {
            s.header.t_stage_ns[stage::TENDON]
        });
        if let Some(fb) = drain(&feedback, &clock, wall, &mut obs.last_output_ns[4], |s| {
            s.header.t_stage_ns[stage::EGRESS]
        }) {
            // A drive silent for more than MISSING_CYCLES feedback samples counts as failed.
            for (k, d) in fb.drives.iter().enumerate() {
                silent[k] = if d.fresh == 1 {
                    0
                } else {
                    silent[k].saturating_add(1)
                };
            }
            let fault = fb.drives.iter().any(|d| {
                d.state == microhand_can::cia402::State402::Fault as u8
                    || d.state == microhand_can::cia402::State402::FaultReactionActive as u8
            }) || (enabled_once && silent.iter().any(|n| *n > missing_cycles));
            enabled_once |= fb.all_enabled == 1;
            obs.drive_fault = fault;
            if fault && !drive_fault_logged {
                tracing::error!("drive fault or missing drive feedback");
            }
            drive_fault_logged = fault;
        }
        let w = scan.load(std::sync::atomic::Ordering::Acquire);
        if w & (1 << 16) != 0 {
            for i in 0..STAGES {
                let alive = w & (1 << i) != 0;
                let dead = w & (1 << (8 + i)) != 0;
                known[i] |= alive;
                // Dead by file lock, or gone after having been alive.
                obs.dead[i] = dead || (known[i] && !alive);
            }
        }
        while let Ok(Some(c)) = commands.receive() {
            let outcome = wd.command(&c, &obs, now);
            if let Err(e) = acks.publish(outcome.ack(&c, wall)) {
                tracing::error!(error = %e, "acknowledgement publish failed");
            }
            match outcome {
                Outcome::Accepted(what) => {
                    tracing::warn!(
                        source = c.source,
                        kind = c.kind,
                        value = c.value,
                        "operator command accepted: {}",
                        what.text()
                    )
                }
                Outcome::Refused(why) => {
                    tracing::warn!(
                        source = c.source,
                        kind = c.kind,
                        value = c.value,
                        "operator command refused: {}",
                        why.text()
                    )
                }
            }
        }
        let (mut s, tr) = wd.step(&obs, now);
        // Consumers compare the sample's time with their CLOCK_MONOTONIC.
        s.t_ns = wall;
        if tr.latched != 0 {
            let reasons: Vec<&str> = reason_names(tr.latched).collect();
            // Each stage's output age in µs (watchdog time), for the diagnosis.
            let ages_us = obs
                .last_output_ns
                .map(|t| t.map_or(u64::MAX, |t| now.saturating_sub(t) / 1000));
            tracing::error!(
                stage = tr.stage.map(|i| STAGE_NAMES[i]),
                ?reasons,
                ?ages_us,
                stalled_us = clock.stalled_ns() / 1000,
                t_mono_ns = wall,
                "E-STOP latched"
            );
        }
        if let Some(p) = tr.permitted {
            tracing::warn!(permitted = p, reasons = ?reason_names(s.reason).collect::<Vec<_>>(), "motion permission changed");
        }
        if let Err(e) = outlet.send(s) {
            tracing::error!(error = %e, "publish failed");
        }
        status.cycle(wall, 0);
    }
    tracing::info!("watchdog stopped");
    Ok(())
}
