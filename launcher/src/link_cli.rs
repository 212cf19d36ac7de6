//! `microhand link`: the user-space link emulator between two sides of a telesurgery setup
//! (`microhand_bridge::link`), for tests and for trying a configuration against a bad network
//! on a kernel without netem. Side A sends to `--listen-a`; what arrives there goes, delayed,
//! jittered and thinned, to `--to`, from `--listen-b`; the answers to `--listen-b` go back to
//! side A's last address. SIGUSR1 cuts the link (both ways, what is in flight too), SIGUSR2
//! restores it. Runs until SIGINT or SIGTERM, then prints what it did.

use anyhow::Context;
use microhand_bridge::link::{LinkParams, Switch, relay};
use std::io::Write;
use std::net::{SocketAddr, UdpSocket};

/// `microhand link` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct LinkArgs {
    /// Address side A sends to (bound here).
    #[arg(long)]
    pub listen_a: SocketAddr,
    /// Address the relay sends to side B from (bound here).
    #[arg(long)]
    pub listen_b: SocketAddr,
    /// Side B's address.
    #[arg(long)]
    pub to: SocketAddr,
    /// One-way delay each way, ms (0..=10000).
    #[arg(long, default_value_t = 0.0)]
    pub delay_ms: f64,
    /// Jitter each way, ms: uniform within +- this around the delay (at most the delay).
    #[arg(long, default_value_t = 0.0)]
    pub jitter_ms: f64,
    /// Share of datagrams lost each way, 0..1 (at most 0.5 with `--loss-burst`).
    #[arg(long, default_value_t = 0.0)]
    pub loss: f64,
    /// Mean length of a burst of losses, datagrams (1 = independent losses; above 1 the Gilbert
    /// model: losses come in bursts of this mean length, the share stays `--loss`).
    #[arg(long, default_value_t = 1.0)]
    pub loss_burst: f64,
    /// Seed of the loss and jitter draws (the B to A direction uses seed + 1).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// A link time given in ms on the command line (`--WHAT`), checked (0..=10 s), in ns.
pub(crate) fn ns(ms: f64, what: &str) -> anyhow::Result<u64> {
    anyhow::ensure!(
        ms.is_finite() && (0.0..=10_000.0).contains(&ms),
        "--{what} must be within 0..=10000 ms"
    );
    Ok((ms * 1e6).round() as u64)
}

/// Runs the relay until a termination signal; prints its counters. Exit code 0.
pub fn run(args: &LinkArgs, out: &mut impl Write) -> anyhow::Result<u8> {
    let p = LinkParams {
        delay_ns: ns(args.delay_ms, "delay-ms")?,
        jitter_ns: ns(args.jitter_ms, "jitter-ms")?,
        loss: args.loss,
        loss_burst: args.loss_burst,
        seed: args.seed,
    };
    let back = LinkParams {
        seed: args.seed.wrapping_add(1),
        ..p
    };
    // Refused parameters before any socket is bound.
    microhand_bridge::link::LinkModel::new(p)?;
    let a =
        UdpSocket::bind(args.listen_a).with_context(|| format!("--listen-a {}", args.listen_a))?;
    let b =
        UdpSocket::bind(args.listen_b).with_context(|| format!("--listen-b {}", args.listen_b))?;
    let stop = microhand_runtime::process::termination_flag()?;
    let switch = Switch::default();
    signal_hook::flag::register(
        signal_hook::consts::SIGUSR1,
        std::sync::Arc::clone(&switch.cut),
    )?;
    signal_hook::flag::register(
        signal_hook::consts::SIGUSR2,
        std::sync::Arc::clone(&switch.restore),
    )?;
    writeln!(
        out,
        "link {} -> {} (from {}): delay {} ms, jitter {} ms, loss {} (bursts of {} on average)",
        a.local_addr()?,
        args.to,
        b.local_addr()?,
        args.delay_ms,
        args.jitter_ms,
        args.loss,
        args.loss_burst
    )?;
    writeln!(out, "{}", microhand_runtime::process::READY_LINE)?;
    out.flush()?;
    let st = relay(&a, &b, args.to, [p, back], &stop, &switch)?;
    writeln!(
        out,
        "forwarded a->b {} b->a {}; lost a->b {} b->a {}; cut a->b {} b->a {}",
        st.forwarded[0], st.forwarded[1], st.dropped[0], st.dropped[1], st.cut[0], st.cut[1]
    )?;
    Ok(0)
}
