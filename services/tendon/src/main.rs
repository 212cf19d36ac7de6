//! Tendon allocation process: waits for each joint command, runs
//! [`microhand_tendon::stage::TendonStage`] (eq. 27, least squares, transmissions) and publishes
//! the drive targets in encoder counts.

use clap::Parser;
use microhand::shell::{self, ServiceArgs, StatusReporter};
use microhand_tendon::stage::TendonStage;
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{ARMS, JointSample, MotorSample};
use microhand_types::time::monotonic_ns;
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(about = "MicroHand tendon allocation")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    shell::init_logging("tendon");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let mut stage = TendonStage::new(&cfg)?;
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "tendon")?;
    let joints = Inlet::<JointSample>::open(&node, prefix, &ipc::JOINTS, None)?;
    let outlet = Outlet::<MotorSample>::open(&node, prefix, &ipc::MOTORS, None)?;
    let mut status = StatusReporter::new(&node, prefix, "tendon")?;
    let timeout = Duration::from_nanos(2 * cfg.cycle_ns());
    let mut last_seq = 0u64;
    let mut last_err = [0u32; ARMS];
    shell::apply_realtime(&cfg);
    shell::announce_ready();
    while !shell::terminating(&term) {
        joints.wait(timeout);
        while let Ok(Some(j)) = joints.receive() {
            if j.header.seq <= last_seq {
                tracing::warn!(seq = j.header.seq, last_seq, "out-of-order joint sample dropped");
                continue;
            }
            last_seq = j.header.seq;
            let now = monotonic_ns();
            let out = stage.step(&j, now);
            for arm in 0..ARMS {
                let e = out.arms[arm].error;
                let refused = out.arms[arm].flags & microhand_types::sample::flags::TENDON_RESIDUAL != 0;
                let e = if refused { e.max(1) } else { 0 };
                if e != last_err[arm] && refused {
                    tracing::warn!(arm, code = e, "tendon allocation refused: holding the last targets");
                }
                last_err[arm] = e;
            }
            if let Err(e) = outlet.send(out) {
                tracing::error!(error = %e, "publish failed");
            }
            status.cycle(now, stage.failures);
        }
        status.tick(monotonic_ns());
    }
    tracing::info!(failures = stage.failures, "tendon allocation stopped");
    Ok(())
}
