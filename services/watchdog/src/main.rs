//! Watchdog process: every `watchdog.period_us` it drains every stage's output topic (their
//! receive times are the deadlines' inputs), checks iceoryx2's node list for dead processes,
//! applies the operator commands, runs [`microhand_watchdog::Watchdog::step`] and publishes the
//! safety state, the only source of "motion permitted".

use clap::Parser;
use microhand::shell::{self, ServiceArgs, StatusReporter};
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{
    FeedbackSample, JointSample, MasterSample, MotorSample, SafetySample, TargetSample,
    UserCommand, stage,
};
use microhand_types::time::{monotonic_ns, sleep_until_ns};
use microhand_watchdog::{Observation, Outcome, STAGE_NAMES, STAGES, Watchdog, reason_names};

#[derive(Parser, Debug)]
#[command(about = "MicroHand watchdog")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

/// Node-list scan period. iceoryx2 sees a dead process at once (its node's file lock is gone),
/// but a scan walks the node directory and costs about 0.8 ms here, so it runs every 50 ms; the
/// per-stage output deadline (`watchdog.stage_timeout_us`) is what detects a death or a hang
/// within 5 ms, and the scan names the cause.
const NODE_SCAN_NS: u64 = 50_000_000;
/// Fewest feedback samples without a drive's TPDO after which that drive counts as missing
/// (the count used is the stage timeout in cycles, at least this).
const MISSING_CYCLES: u32 = 3;

/// Drains a stage's topic; the stage's output time is its own publish stamp (not our drain
/// time, which lags by up to one watchdog period), capped at `now`.
fn drain<T: iceoryx2::prelude::ZeroCopySend + core::fmt::Debug + Copy + 'static>(
    inlet: &Inlet<T>,
    now: u64,
    seen: &mut Option<u64>,
    stamp: impl Fn(&T) -> u64,
) -> Option<T> {
    let mut last = None;
    while let Ok(Some(s)) = inlet.receive() {
        let t = stamp(&s).min(now);
        *seen = Some(seen.map_or(t, |p| p.max(t)));
        last = Some(s);
    }
    last
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    shell::init_logging("watchdog");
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
    let mut next_scan = 0u64;
    let node_names: Vec<String> = STAGE_NAMES
        .iter()
        .map(|r| format!("{prefix}.{r}"))
        .collect();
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
    while !shell::terminating(&term) {
        sleep_until_ns(next);
        next += period;
        let now = monotonic_ns();
        drain(&master, now, &mut obs.last_output_ns[0], |s| {
            s.header.t_stage_ns[stage::MASTER]
        });
        drain(&target, now, &mut obs.last_output_ns[1], |s| {
            s.header.t_stage_ns[stage::TELEOP]
        });
        drain(&joints, now, &mut obs.last_output_ns[2], |s| {
            s.header.t_stage_ns[stage::SLAVE_IK]
        });
        drain(&motors, now, &mut obs.last_output_ns[3], |s| {
            s.header.t_stage_ns[stage::TENDON]
        });
        if let Some(fb) = drain(&feedback, now, &mut obs.last_output_ns[4], |s| {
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
        if now >= next_scan {
            next_scan = now + NODE_SCAN_NS;
            let nodes = ipc::list_nodes(&prefix);
            for i in 0..STAGES {
                let st = nodes
                    .iter()
                    .find(|(n, _)| *n == node_names[i])
                    .map(|(_, a)| *a);
                if st == Some(true) {
                    known[i] = true;
                }
                // Dead by file lock, or gone after having been alive.
                obs.dead[i] = st == Some(false) || (known[i] && st.is_none());
            }
        }
        while let Ok(Some(c)) = commands.receive() {
            match wd.command(&c, &obs, now) {
                Outcome::Accepted(what) => {
                    tracing::warn!(
                        source = c.source,
                        kind = c.kind,
                        value = c.value,
                        "operator command accepted: {what}"
                    )
                }
                Outcome::Refused(why) => {
                    tracing::warn!(
                        source = c.source,
                        kind = c.kind,
                        value = c.value,
                        "operator command refused: {why}"
                    )
                }
            }
        }
        let (s, tr) = wd.step(&obs, now);
        if tr.latched != 0 {
            let reasons: Vec<&str> = reason_names(tr.latched).collect();
            tracing::error!(
                stage = tr.stage.map(|i| STAGE_NAMES[i]),
                ?reasons,
                t_mono_ns = now,
                "E-STOP latched"
            );
        }
        if let Some(p) = tr.permitted {
            tracing::warn!(permitted = p, reasons = ?reason_names(s.reason).collect::<Vec<_>>(), "motion permission changed");
        }
        if let Err(e) = outlet.send(s) {
            tracing::error!(error = %e, "publish failed");
        }
        status.cycle(now, 0);
    }
    tracing::info!("watchdog stopped");
    Ok(())
}
