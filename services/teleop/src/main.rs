//! Teleop mapping process: waits for each master sample, runs [`microhand_teleop::Teleop::step`]
//! with the latest safety state, and publishes the slave targets. Drive feedback gives the
//! slave's measured pose for holding and engagement.

use clap::Parser;
use microhand::shell::{self, ServiceArgs, StatusReporter};
use microhand_slave_ik::kinematics::SlaveKinematics;
use microhand_teleop::Teleop;
use microhand_tendon::stage::FeedbackDecoder;
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{
    ARMS, DRIVES_PER_ARM, FeedbackSample, MasterSample, Pose, SafetySample, TargetSample,
};
use microhand_types::time::monotonic_ns;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(about = "MicroHand teleoperation mapping")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    shell::init_logging("teleop");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let mut teleop = Teleop::new(&cfg)?;
    let decoder = FeedbackDecoder::new(&cfg)?;
    let kin = SlaveKinematics::new(&cfg.slave, &cfg.limits);
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "teleop")?;
    let master = Inlet::<MasterSample>::open(&node, prefix, &ipc::MASTER, None)?;
    let safety = Inlet::<SafetySample>::open(&node, prefix, &ipc::SAFETY, None)?;
    let feedback = Inlet::<FeedbackSample>::open(&node, prefix, &ipc::FEEDBACK, None)?;
    let outlet = Outlet::<TargetSample>::open(&node, prefix, &ipc::TARGET, None)?;
    let mut status = StatusReporter::new(&node, prefix, "teleop")?;
    let timeout = Duration::from_nanos(2 * cfg.cycle_ns());
    let mut last_safety: Option<SafetySample> = None;
    let mut last_seq = 0u64;
    let mut errors = 0u64;
    tracing::info!(scale = teleop.motion_scale(), mode = ?cfg.teleop.orientation_mode, "teleop starting");
    shell::apply_realtime(&cfg);
    shell::announce_ready();
    while !shell::terminating(&term) {
        master.wait(timeout);
        if let Ok((Some(s), _)) = safety.latest() {
            last_safety = Some(s);
        }
        if let Ok((Some(fb), _)) = feedback.latest() {
            for arm in 0..ARMS {
                let mut c = [0i32; DRIVES_PER_ARM];
                for (k, d) in fb.drives[arm * DRIVES_PER_ARM..(arm + 1) * DRIVES_PER_ARM].iter().enumerate() {
                    c[k] = d.actual_counts;
                }
                if fb.all_enabled == 1 {
                    if let Some((q, grip)) = decoder.joints(&c) {
                        let g = kin.fk(&q);
                        teleop.observe_slave(arm, &Pose::from_parts(&g.r, &g.p), grip);
                    }
                }
            }
        }
        while let Ok(Some(m)) = master.receive() {
            if m.header.seq <= last_seq {
                errors += 1;
                tracing::warn!(seq = m.header.seq, last_seq, "out-of-order master sample dropped");
                continue;
            }
            last_seq = m.header.seq;
            let now = monotonic_ns();
            let before: [_; ARMS] = [teleop.state(0), teleop.state(1)];
            let (out, ev) = teleop.step(&m, last_safety.as_ref(), now);
            for arm in 0..ARMS {
                if ev.engaged[arm] {
                    tracing::info!(arm, "engaged");
                }
                if ev.disengaged[arm] {
                    tracing::info!(arm, "disengaged: holding");
                }
                if before[arm] != teleop.state(arm) {
                    tracing::debug!(arm, from = ?before[arm], to = ?teleop.state(arm), "engage state");
                }
            }
            if let Some((k, r)) = ev.scale_change {
                match r {
                    Ok(()) => tracing::info!(scale = k, "motion scale changed"),
                    Err(e) => {
                        errors += 1;
                        tracing::warn!(scale = k, reason = ?e, kept = teleop.motion_scale(), "motion scale refused")
                    }
                }
            }
            if let Err(e) = outlet.send(out) {
                tracing::error!(error = %e, "publish failed");
            }
            status.cycle(now, errors);
        }
        status.tick(monotonic_ns());
    }
    tracing::info!("teleop stopped");
    Ok(())
}
