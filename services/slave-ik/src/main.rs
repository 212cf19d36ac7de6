//! Slave IK process: waits for each target sample, runs [`microhand_slave_ik::stage::IkStage`]
//! and publishes joint and actuator commands. Drive feedback seeds the stage at start and while
//! the drives are stopped.

use clap::Parser;
use microhand::shell::{self, ServiceArgs, StatusReporter};
use microhand_slave_ik::stage::IkStage;
use microhand_tendon::stage::FeedbackDecoder;
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{
    ARMS, DRIVES_PER_ARM, FeedbackSample, JointSample, SafetySample, TargetSample, flags,
};
use microhand_types::time::monotonic_ns;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(about = "MicroHand slave inverse kinematics")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    shell::init_logging("slave-ik");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let mut stage = IkStage::new(&cfg);
    let decoder = FeedbackDecoder::new(&cfg)?;
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "slave-ik")?;
    let targets = Inlet::<TargetSample>::open(&node, prefix, &ipc::TARGET, None)?;
    let safety = Inlet::<SafetySample>::open(&node, prefix, &ipc::SAFETY, None)?;
    let feedback = Inlet::<FeedbackSample>::open(&node, prefix, &ipc::FEEDBACK, None)?;
    let outlet = Outlet::<JointSample>::open(&node, prefix, &ipc::JOINTS, None)?;
    let mut status = StatusReporter::new(&node, prefix, "slave-ik")?;
    let timeout = Duration::from_nanos(2 * cfg.cycle_ns());
    let mut permitted = false;
    let mut last_seq = 0u64;
    let mut last_err = [0u32; ARMS];
    shell::apply_realtime(&cfg);
    shell::announce_ready();
    while !shell::terminating(&term) {
        targets.wait(timeout);
        if let Ok((Some(s), _)) = safety.latest() {
            permitted = s.motion_permitted == 1;
        }
        if let Ok((Some(fb), _)) = feedback.latest() {
            for arm in 0..ARMS {
                if (!permitted || !stage.is_seeded(arm)) && fb.all_enabled == 1 {
                    let mut c = [0i32; DRIVES_PER_ARM];
                    for (k, d) in fb.drives[arm * DRIVES_PER_ARM..(arm + 1) * DRIVES_PER_ARM]
                        .iter()
                        .enumerate()
                    {
                        c[k] = d.actual_counts;
                    }
                    if let Some((q, grip)) = decoder.joints(&c) {
                        stage.seed(arm, q, grip);
                    }
                }
            }
        }
        while let Ok(Some(t)) = targets.receive() {
            if t.header.seq <= last_seq {
                tracing::warn!(seq = t.header.seq, last_seq, "out-of-order target dropped");
                continue;
            }
            last_seq = t.header.seq;
            let now = monotonic_ns();
            let out = stage.step(&t, now);
            for arm in 0..ARMS {
                let a = &out.arms[arm];
                let e = if a.flags & flags::INPUT_REJECTED != 0 { a.error.max(1) } else { 0 };
                if e != last_err[arm] {
                    if e != 0 {
                        tracing::warn!(arm, code = a.error, "IK refused the target: holding the last good command");
                    } else {
                        tracing::info!(arm, "IK solving again");
                    }
                    last_err[arm] = e;
                }
            }
            if let Err(e) = outlet.send(out) {
                tracing::error!(error = %e, "publish failed");
            }
            status.cycle(now, stage.failures);
        }
        status.tick(monotonic_ns());
    }
    tracing::info!(failures = stage.failures, limited = stage.limited, "slave IK stopped");
    Ok(())
}
