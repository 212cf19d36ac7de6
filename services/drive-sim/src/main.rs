//! Drive simulator process: stands in for the CiA 402 motor controllers of one CAN bus. It
//! receives the master's frames over the iceoryx2 virtual bus, advances every drive's state
//! machine and motor model (SYNC-driven), and answers with TPDOs, heartbeats and EMCYs. With no
//! frame for a cycle it still steps, so a silent master (dead CAN egress) is detected as SYNC
//! loss and the drives fault (latched).

use clap::Parser;
use microhand::shell::{self, CpuClass, Latency, ServiceArgs, StatusReporter};
use microhand_can::FrameList;
use microhand_drive_sim::Bus;
use microhand_types::ipc::{self, Inlet, Outlet};
use microhand_types::sample::{CanBatch, Header, stage};
use microhand_types::time::{MonitorClock, monotonic_ns};
use std::time::Duration;

#[derive(Parser, Debug)]
#[command(about = "MicroHand CiA 402 drive simulator (one CAN bus)")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
    /// Index of the bus in `can.bus`.
    #[arg(long)]
    bus: usize,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let _log = shell::init_logging("drive-sim");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let role = format!("drive-sim-{}", args.bus);
    let mut bus = Bus::from_config(&cfg, args.bus, &[])?;
    let prefix = cfg.pipeline.service_prefix.clone();
    let node = ipc::node(&prefix, &role)?;
    let rx = Inlet::<CanBatch>::open(
        &node,
        &prefix,
        &ipc::bus_spec("bus"),
        Some(&ipc::bus_tx_name(args.bus)),
    )?;
    let tx = Outlet::<CanBatch>::open(
        &node,
        &prefix,
        &ipc::bus_spec("bus"),
        Some(&ipc::bus_rx_name(args.bus)),
    )?;
    let mut status = StatusReporter::new(&node, &prefix, &role)?;
    let period = Duration::from_nanos(cfg.cycle_ns());
    let mut out = FrameList::new();
    let mut rejected = 0u64;
    let mut faults_seen = 0u64;
    tracing::info!(bus = args.bus, interface = %cfg.can.bus[args.bus].interface, drives = bus.drives().len(), "drive simulator starting");
    // This process records the bus hop: the egress's publish of the batch -> its receipt here
    // (t_stage_ns[FEEDBACK] - t_stage_ns[EGRESS]); one value per bus and cycle.
    let mut lat = Latency::new(&args.common, &role, &[])?;
    let hop = lat.ids.hops[stage::FEEDBACK - 1];
    shell::apply_realtime_as(&cfg, CpuClass::Support);
    shell::announce_ready();
    lat.start();
    // The simulated drives run on this process's own time: a host stall that froze this
    // simulator is not a SYNC loss (a real drive does not stall with its controller's host);
    // a silent CAN egress while this process runs is detected as before.
    let period_ns = cfg.cycle_ns();
    let mut clock = MonitorClock::new(period_ns);
    while !shell::terminating(&term) {
        let started = monotonic_ns();
        let woke = rx.wait(period);
        let stall = clock.tick(started.saturating_add(period_ns), monotonic_ns());
        if stall > period_ns {
            tracing::warn!(
                bus = args.bus,
                stall_us = stall / 1000,
                "drive simulator was not scheduled (host stall): its drives' time stood still"
            );
        }
        let mut header = Header::default();
        let mut any = false;
        while let Ok(Some(batch)) = rx.receive() {
            let t_egress = batch.header.t_stage_ns[stage::EGRESS];
            if t_egress != 0 {
                lat.rec.record_interval(hop, t_egress, monotonic_ns());
            }
            let (frames, bad) = FrameList::from_batch(&batch);
            rejected += u64::from(bad);
            header = batch.header;
            out.clear();
            bus.step(frames.as_slice(), clock.now(monotonic_ns()), &mut out);
            any = true;
            if !out.is_empty() {
                let _ = tx.send(out.to_batch(header, args.bus as u32));
            }
        }
        if !any && !woke {
            // Silence: step anyway so the SYNC watchdog runs.
            out.clear();
            bus.step(&[], clock.now(monotonic_ns()), &mut out);
            if !out.is_empty() {
                let _ = tx.send(out.to_batch(header, args.bus as u32));
            }
        }
        let timeouts: u64 = bus
            .drives()
            .iter()
            .map(|d| d.counters().sync_timeouts)
            .sum();
        if timeouts > faults_seen {
            tracing::error!(
                bus = args.bus,
                "SYNC lost: drives faulted (latched until fault reset), EMCY 0x8130 sent"
            );
            faults_seen = timeouts;
        }
        status.cycle(monotonic_ns(), rejected);
    }
    lat.finish(&[]);
    tracing::info!(bus = args.bus, "drive simulator stopped");
    Ok(())
}
