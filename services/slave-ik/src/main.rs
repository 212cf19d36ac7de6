//! Slave IK process: waits for each target sample, runs [`microhand_slave_ik::stage::IkStage`]
//! and publishes joint and actuator commands. Drive feedback seeds the stage at start and while
//! the drives are stopped.

use clap::Parser;
use microhand::shell::{self, Latency, ServiceArgs, StatusReporter, Waiter};
use microhand_slave_ik::stage::IkStage;
use microhand_tendon::stage::FeedbackDecoder;
use microhand_types::ipc::{self, Inlet, Outlet, Reader};
use microhand_types::sample::{
    ARMS, DRIVES_PER_ARM, FeedbackSample, JointSample, SafetySample, TargetSample, flags, stage,
};
use microhand_types::time::monotonic_ns;

#[derive(Parser, Debug)]
#[command(about = "MicroHand slave inverse kinematics")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let _log = shell::init_logging("slave-ik");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let mut stage = IkStage::new(&cfg);
    let decoder = FeedbackDecoder::new(&cfg)?;
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "slave-ik")?;
    let targets = Inlet::<TargetSample>::open(&node, prefix, &ipc::TARGET, None)?;
    let safety = Reader::<SafetySample>::open(&node, prefix, &ipc::SAFETY, None)?;
    let feedback = Reader::<FeedbackSample>::open(&node, prefix, &ipc::FEEDBACK, None)?;
    let outlet = Outlet::<JointSample>::open(&node, prefix, &ipc::JOINTS, None)?;
    let mut status = StatusReporter::new(&node, prefix, "slave-ik")?;
    let timeout_ns = 2 * cfg.cycle_ns();
    let mut waiter = Waiter::new(&cfg, stage::SLAVE_IK);
    // This process records the hop that ends at it: teleop publish -> slave IK publish.
    let mut lat = Latency::new(&args.common, "slave-ik", &[])?;
    let hop = lat.ids.hops[stage::SLAVE_IK - 1];
    let mut gaps = 0u64;
    let mut permitted = false;
    let mut last_seq = 0u64;
    let mut last_err = [0u32; ARMS];
    shell::apply_realtime_chain(&cfg, stage::SLAVE_IK);
    shell::announce_ready();
    lat.start();
    while !shell::terminating(&term) {
        // The side inputs (safety, drive feedback for seeding) do not depend on the target:
        // in the poll window they are taken before it arrives.
        let w = waiter.wait_with(&targets, monotonic_ns() + timeout_ns, || {
            side_inputs(&safety, &feedback, &decoder, &mut stage, &mut permitted)
        });
        if !w.prepared {
            side_inputs(&safety, &feedback, &decoder, &mut stage, &mut permitted);
        }
        while let Ok(Some(t)) = targets.receive() {
            if t.header.seq <= last_seq {
                tracing::warn!(seq = t.header.seq, last_seq, "out-of-order target dropped");
                continue;
            }
            if last_seq != 0 {
                gaps += t.header.seq - last_seq - 1;
            }
            last_seq = t.header.seq;
            waiter.observe(&t.header);
            let now = monotonic_ns();
            let mut out = stage.step(&t, now);
            // Publish first (the logging below is off the cycle's path); t_stage_ns is the
            // publish time.
            out.header = out.header.stamped(stage::SLAVE_IK, monotonic_ns());
            if let Err(e) = outlet.publish(out) {
                tracing::error!(error = %e, "publish failed");
            }
            waiter.hand_over_and_notify(&outlet);
            let h = &out.header;
            lat.rec.record_interval(
                hop,
                h.t_stage_ns[stage::TELEOP],
                h.t_stage_ns[stage::SLAVE_IK],
            );
            for arm in 0..ARMS {
                let a = &out.arms[arm];
                let e = if a.flags & flags::INPUT_REJECTED != 0 {
                    a.error.max(1)
                } else {
                    0
                };
                if e != last_err[arm] {
                    if e != 0 {
                        tracing::warn!(
                            arm,
                            code = a.error,
                            "IK refused the target: holding the last good command"
                        );
                    } else {
                        tracing::info!(arm, "IK solving again");
                    }
                    last_err[arm] = e;
                }
            }
            status.cycle(now, stage.failures);
        }
        waiter.done(&targets);
        status.tick(monotonic_ns());
    }
    lat.finish(&[
        ("gaps.slave-ik", gaps),
        ("polled.slave-ik", waiter.polled),
        ("poll_fallbacks.slave-ik", waiter.fallbacks),
    ]);
    tracing::info!(
        failures = stage.failures,
        limited = stage.limited,
        "slave IK stopped"
    );
    Ok(())
}

/// Reads the safety state and the newest drive feedback, and seeds the stage from the measured
/// joints where allowed.
fn side_inputs(
    safety: &Reader<SafetySample>,
    feedback: &Reader<FeedbackSample>,
    decoder: &FeedbackDecoder,
    stage_ik: &mut IkStage,
    permitted: &mut bool,
) {
    if let Ok((Some(s), _)) = safety.latest() {
        *permitted = s.motion_permitted == 1;
    }
    if let Ok((Some(fb), _)) = feedback.latest() {
        for arm in 0..ARMS {
            // Seed from the measured joints only while the drives do not follow commands
            // (start, e-stop, quick stop): never in the middle of a motion.
            if (!stage_ik.is_seeded(arm) || (!*permitted && fb.moving == 0))
                && fb.drives.iter().all(|d| d.fresh == 1)
            {
                let mut c = [0i32; DRIVES_PER_ARM];
                for (k, d) in fb.drives[arm * DRIVES_PER_ARM..(arm + 1) * DRIVES_PER_ARM]
                    .iter()
                    .enumerate()
                {
                    c[k] = d.actual_counts;
                }
                if let Some((q, grip)) = decoder.joints(&c) {
                    stage_ik.seed(arm, q, grip);
                }
            }
        }
    }
}
