//! `microhand bridge`: this host's side of a two-host run (`microhand_bridge_zenoh`), started
//! by `microhand up --role console|patient` with the run's configuration. Runs until SIGINT or
//! SIGTERM, then prints what it carried.

use std::io::Write;
use std::path::PathBuf;

/// `microhand bridge` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct BridgeArgs {
    /// Configuration file of this side (its `[network]` section says which side it is).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Service prefix of this side's pipeline.
    #[arg(long)]
    pub prefix: Option<String>,
}

/// Runs the bridge until a termination signal. Exit code 0 after a clean stop.
pub fn run(cfg: &microhand_types::config::Config, out: &mut impl Write) -> anyhow::Result<u8> {
    let stop = microhand_runtime::process::termination_flag()?;
    let r = microhand_bridge_zenoh::run(cfg, &stop, microhand_runtime::process::announce_ready)?;
    let n = &r.network;
    writeln!(
        out,
        "bridge: sent {} (failed {}), received {} (unused {}, queue overflow {}, missing {})",
        r.sent, r.send_failed, r.received, r.unused, r.rx_overflow, r.missing
    )?;
    if n.round_trip_ns > 0 {
        writeln!(
            out,
            "link: round trip {:.2} ms (max {:.2} ms), master delay {:.2} ms, jitter {:.2} ms, T1 {:.0} ms T2 {:.0} ms, max stable scale {:.3}; master samples too old {}, missing {}",
            n.round_trip_ns as f64 * 1e-6,
            n.round_trip_max_ns as f64 * 1e-6,
            n.master_delay_ns as f64 * 1e-6,
            n.jitter_ns as f64 * 1e-6,
            n.t1_s * 1e3,
            n.t2_s * 1e3,
            n.max_stable_scale,
            n.samples_too_old,
            n.samples_missing
        )?;
    }
    Ok(0)
}
