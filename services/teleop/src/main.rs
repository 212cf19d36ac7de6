//! Teleop mapping process: waits for each master sample, runs [`microhand_teleop::Teleop::step`]
//! with the latest safety state, and publishes the slave targets. Drive feedback gives the
//! slave's measured pose for holding and engagement.

use clap::Parser;
use microhand::shell::{self, Latency, ServiceArgs, StatusReporter, Waiter};
use microhand_slave_ik::kinematics::SlaveKinematics;
use microhand_teleop::Teleop;
use microhand_tendon::stage::FeedbackDecoder;
use microhand_types::ipc::{self, Inlet, Outlet, Reader};
use microhand_types::sample::{
    ARMS, DRIVES_PER_ARM, FeedbackSample, MasterSample, Pose, SafetySample, TargetSample, stage,
};
use microhand_types::time::monotonic_ns;

#[derive(Parser, Debug)]
#[command(about = "MicroHand teleoperation mapping")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let _log = shell::init_logging("teleop");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let mut teleop = Teleop::new(&cfg)?;
    let decoder = FeedbackDecoder::new(&cfg)?;
    let kin = SlaveKinematics::new(&cfg.slave, &cfg.limits);
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "teleop")?;
    let master = Inlet::<MasterSample>::open(&node, prefix, &ipc::MASTER, None)?;
    let safety = Reader::<SafetySample>::open(&node, prefix, &ipc::SAFETY, None)?;
    let feedback = Reader::<FeedbackSample>::open(&node, prefix, &ipc::FEEDBACK, None)?;
    let outlet = Outlet::<TargetSample>::open(&node, prefix, &ipc::TARGET, None)?;
    let mut status = StatusReporter::new(&node, prefix, "teleop")?;
    let timeout_ns = 2 * cfg.cycle_ns();
    let mut waiter = Waiter::new(&cfg, stage::TELEOP);
    // This process records the hop that ends at it: master publish -> teleop publish.
    let mut lat = Latency::new(&args.common, "teleop", &[])?;
    let hop = lat.ids.hops[stage::TELEOP - 1];
    let mut gaps = 0u64;
    let mut last_safety: Option<SafetySample> = None;
    let mut last_seq = 0u64;
    let mut errors = 0u64;
    tracing::info!(scale = teleop.motion_scale(), mode = ?cfg.teleop.orientation_mode, "teleop starting");
    shell::apply_realtime_chain(&cfg, stage::TELEOP);
    shell::announce_ready();
    lat.start();
    while !shell::terminating(&term) {
        // The drive feedback (slave pose) does not depend on the master sample: in the poll
        // window it is taken before the sample arrives.
        let w = waiter.wait_with(&master, monotonic_ns() + timeout_ns, || {
            observe_feedback(&feedback, &decoder, &kin, &mut teleop)
        });
        if !w.prepared {
            observe_feedback(&feedback, &decoder, &kin, &mut teleop);
        }
        if let Ok((Some(s), _)) = safety.latest() {
            last_safety = Some(s);
        }
        while let Ok(Some(m)) = master.receive() {
            if m.header.seq <= last_seq {
                errors += 1;
                tracing::warn!(
                    seq = m.header.seq,
                    last_seq,
                    "out-of-order master sample dropped"
                );
                continue;
            }
            if last_seq != 0 {
                gaps += m.header.seq - last_seq - 1;
            }
            last_seq = m.header.seq;
            waiter.observe(&m.header);
            let now = monotonic_ns();
            let before: [_; ARMS] = [teleop.state(0), teleop.state(1)];
            let (mut out, ev) = teleop.step(&m, last_safety.as_ref(), now);
            // Publish first (the logging below is off the cycle's path); t_stage_ns is the
            // publish time.
            out.header = out.header.stamped(stage::TELEOP, monotonic_ns());
            if let Err(e) = outlet.publish(out) {
                tracing::error!(error = %e, "publish failed");
            }
            waiter.hand_over_and_notify(&outlet);
            let h = &out.header;
            lat.rec.record_interval(
                hop,
                h.t_stage_ns[stage::MASTER],
                h.t_stage_ns[stage::TELEOP],
            );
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
            for (what, change) in [
                ("grip amplitude", ev.grip_change),
                ("tremor cutoff Hz", ev.tremor_change),
            ] {
                match change {
                    Some((v, Ok(()))) => tracing::info!(value = v, "{what} changed"),
                    Some((v, Err(e))) => {
                        errors += 1;
                        tracing::warn!(value = v, reason = ?e, "{what} refused")
                    }
                    None => {}
                }
            }
            match ev.orientation_change {
                Some((m, Ok(()))) => tracing::info!(mode = ?m, "orientation mode changed"),
                Some((m, Err(e))) => {
                    tracing::warn!(mode = ?m, reason = ?e, "orientation mode change deferred to the next disengagement")
                }
                None => {}
            }
            status.cycle(now, errors);
        }
        waiter.done(&master);
        status.tick(monotonic_ns());
    }
    lat.finish(&[
        ("gaps.teleop", gaps),
        ("polled.teleop", waiter.polled),
        ("poll_fallbacks.teleop", waiter.fallbacks),
    ]);
    tracing::info!("teleop stopped");
    Ok(())
}

/// The slave's measured pose from the newest drive feedback, for holding and engagement.
fn observe_feedback(
    feedback: &Reader<FeedbackSample>,
    decoder: &FeedbackDecoder,
    kin: &SlaveKinematics,
    teleop: &mut Teleop,
) {
    let Ok((Some(fb), _)) = feedback.latest() else {
        return;
    };
    if !fb.drives.iter().all(|d| d.fresh == 1) {
        return;
    }
    for arm in 0..ARMS {
        let mut c = [0i32; DRIVES_PER_ARM];
        for (k, d) in fb.drives[arm * DRIVES_PER_ARM..(arm + 1) * DRIVES_PER_ARM]
            .iter()
            .enumerate()
        {
            c[k] = d.actual_counts;
        }
        if let Some((q, grip)) = decoder.joints(&c) {
            let g = kin.fk(&q);
            teleop.observe_slave(arm, &Pose::from_parts(&g.r, &g.p), grip);
        }
    }
}
