//! Tendon allocation process: waits for each joint command, runs
//! [`microhand_tendon::stage::TendonStage`] (eq. 27, least squares, transmissions) and publishes
//! the drive targets in encoder counts.

use clap::Parser;
use microhand::shell::{self, Latency, ServiceArgs, StatusReporter, Waiter};
use microhand_tendon::stage::TendonStage;
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{ARMS, JointSample, MotorSample, stage};
use microhand_types::time::monotonic_ns;

#[derive(Parser, Debug)]
#[command(about = "MicroHand tendon allocation")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let _log = shell::init_logging("tendon");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let mut stage = TendonStage::new(&cfg)?;
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "tendon")?;
    let joints = Inlet::<JointSample>::open(&node, prefix, &ipc::JOINTS, None)?;
    let outlet = Outlet::<MotorSample>::open(&node, prefix, &ipc::MOTORS, None)?;
    let mut status = StatusReporter::new(&node, prefix, "tendon")?;
    let timeout_ns = 2 * cfg.cycle_ns();
    let mut waiter = Waiter::new(&cfg, stage::TENDON);
    // This process records the hop that ends at it: slave IK publish -> tendon publish.
    let mut lat = Latency::new(&args.common, "tendon", &[])?;
    let hop = lat.ids.hops[stage::TENDON - 1];
    let mut gaps = 0u64;
    let mut last_seq = 0u64;
    let mut last_err = [0u32; ARMS];
    shell::apply_realtime_chain(&cfg, stage::TENDON);
    shell::announce_ready();
    lat.start();
    while !shell::terminating(&term) {
        waiter.wait(&joints, monotonic_ns() + timeout_ns);
        while let Ok(Some(j)) = joints.receive() {
            if j.header.seq <= last_seq {
                tracing::warn!(
                    seq = j.header.seq,
                    last_seq,
                    "out-of-order joint sample dropped"
                );
                continue;
            }
            if last_seq != 0 {
                gaps += j.header.seq - last_seq - 1;
            }
            last_seq = j.header.seq;
            waiter.observe(&j.header);
            let now = monotonic_ns();
            let mut out = stage.step(&j, now);
            // Publish first (the logging below is off the cycle's path); t_stage_ns is the
            // publish time.
            out.header = out.header.stamped(stage::TENDON, monotonic_ns());
            if let Err(e) = outlet.publish(out) {
                tracing::error!(error = %e, "publish failed");
            }
            waiter.hand_over_and_notify(&outlet);
            let h = &out.header;
            lat.rec.record_interval(
                hop,
                h.t_stage_ns[stage::SLAVE_IK],
                h.t_stage_ns[stage::TENDON],
            );
            for arm in 0..ARMS {
                let e = out.arms[arm].error;
                let refused =
                    out.arms[arm].flags & microhand_types::sample::flags::TENDON_RESIDUAL != 0;
                let e = if refused { e.max(1) } else { 0 };
                if e != last_err[arm] && refused {
                    tracing::warn!(
                        arm,
                        code = e,
                        "tendon allocation refused: holding the last targets"
                    );
                }
                last_err[arm] = e;
            }
            status.cycle(now, stage.failures);
        }
        waiter.done(&joints);
        status.tick(monotonic_ns());
    }
    lat.finish(&[
        ("gaps.tendon", gaps),
        ("polled.tendon", waiter.polled),
        ("poll_fallbacks.tendon", waiter.fallbacks),
    ]);
    tracing::info!(failures = stage.failures, "tendon allocation stopped");
    Ok(())
}
