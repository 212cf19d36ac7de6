//! CAN egress process: the CANopen master. Each cycle it takes the tendon allocation's drive
//! targets and the watchdog's permit, runs [`microhand_can::Egress::step`] (RPDOs then SYNC on
//! every bus, quick stop when the permit or the command is stale), sends the frames through the
//! configured backend and publishes the drives' feedback.
//!
//! Timing: a step runs as soon as the cycle's command arrives (lowest latency); if none arrives
//! within 1.5 cycles of the previous step, the step runs without one (the drives hold, SYNC keeps
//! coming), so the bus never goes silent while this process lives. The wait for the command
//! follows `pipeline.wait_strategy` ([`shell::Waiter`]); the deadline is the same either way.
//!
//! Latency: this process records the hop tendon -> egress and the end-to-end latency, master
//! acquisition -> the cycle's last CAN frame written (`t_stage_ns[EGRESS]`, taken after the
//! frames of every bus were handed to the backend: for `sim`, published in shared memory, where
//! the drive simulators read them; the simulators are woken after the timestamp). A cycle whose
//! end-to-end latency exceeds the period is a deadline miss; sequence gaps are lost samples.

use anyhow::Context;
use clap::Parser;
use microhand::shell::{
    self, EGRESS_STEP, EGRESS_TX, EgressTally, Latency, ServiceArgs, StatusReporter, Waiter,
};
use microhand_can::backend::{CanBackend, SocketCanBackend};
use microhand_can::master::Phase;
use microhand_can::{CanFrame, Egress, EgressInput, FrameList, Permit};
use microhand_types::config::CanBackend as BackendKind;
use microhand_types::ipc::{self, Inlet, Outlet, Reader};
use microhand_types::sample::{CanBatch, FeedbackSample, Header, MotorSample, SafetySample, stage};
use microhand_types::time::{monotonic_ns, realtime_ns};
use std::io::Write;
use std::path::PathBuf;
use std::sync::mpsc;

#[derive(Parser, Debug)]
#[command(about = "MicroHand CAN egress (CANopen master, CiA 402 CSP)")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
    /// Write every frame sent and received to this candump-format log.
    #[arg(long)]
    can_log: Option<PathBuf>,
}

/// The virtual bus to the drive simulators: one iceoryx2 topic pair per bus.
struct SimBackend {
    tx: Vec<Outlet<CanBatch>>,
    rx: Vec<Reader<CanBatch>>,
    header: Header,
    rejected: u64,
}

impl CanBackend for SimBackend {
    fn send(
        &mut self,
        bus: usize,
        frames: &[CanFrame],
    ) -> Result<(), microhand_can::backend::BackendError> {
        let mut list = FrameList::new();
        let _ = list.extend_from_slice(frames);
        if let Some(o) = self.tx.get(bus) {
            // Published (visible to the drive simulator) now; woken by `notify_all` after the
            // cycle's timestamp. The batch carries its own publish time as the EGRESS stamp.
            let header = self.header.stamped(stage::EGRESS, monotonic_ns());
            let _ = o.publish(list.to_batch(header, bus as u32));
        }
        Ok(())
    }

    fn receive(
        &mut self,
        bus: usize,
        out: &mut FrameList,
    ) -> Result<(), microhand_can::backend::BackendError> {
        if let Some(i) = self.rx.get(bus) {
            while let Ok(Some(b)) = i.receive() {
                let (list, rejected) = FrameList::from_batch(&b);
                self.rejected += u64::from(rejected);
                let _ = out.extend_from_slice(list.as_slice());
            }
        }
        Ok(())
    }
}

impl SimBackend {
    /// Wakes every bus's drive simulator (after the frames of all buses were published).
    fn notify_all(&self) {
        for o in &self.tx {
            let _ = o.notify();
        }
    }
}

/// Receives every bus's frames into `lists` (cleared first unless they already hold frames
/// received since the last step, `pending`).
fn drain_rx(backend: &mut dyn CanBackend, lists: &mut [FrameList], pending: &mut bool) {
    for (b, list) in lists.iter_mut().enumerate() {
        if !*pending {
            list.clear();
        }
        let _ = backend.receive(b, list);
    }
    *pending = true;
}

/// The configured backend; there is no fallback from one to the other.
enum Backend {
    Sim(SimBackend),
    Socket(SocketCanBackend),
}

impl Backend {
    fn as_dyn(&mut self) -> &mut dyn CanBackend {
        match self {
            Backend::Sim(s) => s,
            Backend::Socket(s) => s,
        }
    }
}

/// One logged frame (the logging thread formats and writes it, off the cycle path).
#[derive(Clone, Copy)]
struct Logged {
    wall_ns: u64,
    bus: u8,
    frame: CanFrame,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let _log = shell::init_logging("can-egress");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let loads = microhand_can::busload::check(&cfg)?;
    for l in &loads {
        tracing::info!("{l}");
    }
    let prefix = cfg.pipeline.service_prefix.clone();
    let node = ipc::node(&prefix, "can-egress")?;
    let motors = Inlet::<MotorSample>::open(&node, &prefix, &ipc::MOTORS, None)?;
    let safety = Reader::<SafetySample>::open(&node, &prefix, &ipc::SAFETY, None)?;
    let feedback = Outlet::<FeedbackSample>::open(&node, &prefix, &ipc::FEEDBACK, None)?;
    let mut status = StatusReporter::new(&node, &prefix, "can-egress")?;
    let buses = cfg.can.bus.len();
    let mut backend = match cfg.can.backend {
        BackendKind::Sim => {
            let mut tx = Vec::new();
            let mut rx = Vec::new();
            for b in 0..buses {
                let (tn, rn) = (ipc::bus_tx_name(b), ipc::bus_rx_name(b));
                tx.push(Outlet::open(
                    &node,
                    &prefix,
                    &ipc::bus_spec("bus"),
                    Some(&tn),
                )?);
                rx.push(Reader::open(
                    &node,
                    &prefix,
                    &ipc::bus_spec("bus"),
                    Some(&rn),
                )?);
            }
            Backend::Sim(SimBackend {
                tx,
                rx,
                header: Header::default(),
                rejected: 0,
            })
        }
        BackendKind::Socketcan => Backend::Socket(
            SocketCanBackend::from_config(&cfg)
                .context("SocketCAN backend (no fallback to sim)")?,
        ),
    };
    let ifaces: Vec<String> = cfg.can.bus.iter().map(|b| b.interface.clone()).collect();
    let log_tx = match &args.can_log {
        Some(path) => {
            let file = std::fs::File::create(path)
                .with_context(|| format!("CAN log {}", path.display()))?;
            let (tx, rx) = mpsc::sync_channel::<Logged>(65_536);
            let names = ifaces.clone();
            let handle = std::thread::spawn(move || {
                let mut w = std::io::BufWriter::new(file);
                for l in rx {
                    let iface = names
                        .get(usize::from(l.bus))
                        .map(String::as_str)
                        .unwrap_or("?");
                    let _ = microhand_can::candump::write_line(&mut w, l.wall_ns, iface, &l.frame);
                }
                let _ = w.flush();
            });
            Some((tx, handle))
        }
        None => None,
    };
    let mut log_dropped = 0u64;
    let mut egress = Egress::new(&cfg)?;
    let period = cfg.cycle_ns();
    let mut rx_lists: Vec<FrameList> = (0..buses).map(|_| FrameList::new()).collect();
    let mut last_safety: Option<(SafetySample, u64)> = None;
    let mut last_step = monotonic_ns();
    let mut last_phase = Phase::Enabling;
    let mut last_permit_ok = false;
    let mut stopping_cycles = 0u32;
    let mut last_generation: Option<u32> = None;
    let mut last_fault_mask = 0u16;
    let mut waiter = Waiter::new(&cfg, stage::EGRESS);
    // Besides its hop and the end to end: the step's compute time and the time to hand every
    // bus's frames to the backend.
    let mut lat = Latency::new(&args.common, "can-egress", &[EGRESS_STEP, EGRESS_TX])?;
    let (step_id, tx_id) = (lat.id(EGRESS_STEP)?, lat.id(EGRESS_TX)?);
    let mut tally = EgressTally::default();
    // The rx lists hold frames received since the last step.
    let mut rx_pending = false;
    shell::apply_realtime_chain(&cfg, stage::EGRESS);
    shell::announce_ready();
    lat.start();
    loop {
        if shell::terminating(&term) {
            stopping_cycles += 1;
        }
        // Wait for this cycle's command, at most until 1.5 cycles after the last step.
        let deadline = last_step + period + period / 2;
        let now0 = monotonic_ns();
        if now0 < deadline && stopping_cycles == 0 {
            // The drives' frames (TPDOs of the previous SYNC, EMCY) do not depend on the
            // command: in the poll window they are taken before it arrives.
            waiter.wait_with(&motors, deadline, || {
                drain_rx(backend.as_dyn(), &mut rx_lists, &mut rx_pending)
            });
        }
        let mut command: Option<MotorSample> = None;
        while let Ok(Some(m)) = motors.receive() {
            // After a late burst only the newest command is sent (the older ones are counted).
            if command.is_some() {
                tally.coalesced();
            }
            command = Some(m);
        }
        if let Some(c) = &command {
            waiter.observe(&c.header);
        }
        if command.is_none() && monotonic_ns() < deadline && stopping_cycles == 0 {
            continue; // spurious wake-up
        }
        let now = monotonic_ns();
        if let Ok((Some(s), _)) = safety.latest() {
            if last_generation.is_some_and(|g| g != s.generation) {
                // The operator reset the e-stop: clear latched drive faults (0x80 edge).
                tracing::warn!(
                    generation = s.generation,
                    "operator reset: fault reset to the drives"
                );
                egress.fault_reset();
            }
            last_generation = Some(s.generation);
            last_safety = Some((s, now));
        }
        let permit = if stopping_cycles > 0 {
            // Shutting down: withdraw the permit so every drive gets a quick stop.
            Some(Permit {
                motion_permitted: false,
                age_cycles: 0,
            })
        } else {
            last_safety.map(|(s, rx)| Permit {
                motion_permitted: s.motion_permitted == 1,
                age_cycles: u32::try_from(now.saturating_sub(rx) / period).unwrap_or(u32::MAX),
            })
        };
        // Frames that came after the early drain (an empty receive costs ~0.1 µs).
        drain_rx(backend.as_dyn(), &mut rx_lists, &mut rx_pending);
        let wall = realtime_ns();
        if let Some((tx, _)) = &log_tx {
            for (b, list) in rx_lists.iter().enumerate() {
                for f in list.iter() {
                    if tx
                        .try_send(Logged {
                            wall_ns: wall,
                            bus: b as u8,
                            frame: *f,
                        })
                        .is_err()
                    {
                        log_dropped += 1;
                    }
                }
            }
        }
        let header = command.map(|c| c.header).unwrap_or_default();
        let input = EgressInput {
            command,
            command_rx_ns: now,
            permit,
            rx: &rx_lists,
        };
        let out = egress.step(&input, now);
        let t_stepped = monotonic_ns();
        rx_pending = false;
        let report = out.report;
        let mut fb = out.feedback;
        if let Backend::Sim(sim) = &mut backend {
            sim.header = header;
        }
        for b in 0..buses {
            let frames = out.tx(b);
            if let Err(e) = backend.as_dyn().send(b, frames) {
                tracing::error!(bus = b, error = %e, "CAN send failed");
            }
        }
        let t_sent = monotonic_ns();
        if let Backend::Sim(sim) = &backend {
            sim.notify_all();
        }
        lat.rec.record_interval(step_id, now, t_stepped);
        lat.rec.record_interval(tx_id, t_stepped, t_sent);
        let wall_sent = realtime_ns();
        if let Some((tx, _)) = &log_tx {
            for b in 0..buses {
                for f in out.tx(b) {
                    if tx
                        .try_send(Logged {
                            wall_ns: wall_sent,
                            bus: b as u8,
                            frame: *f,
                        })
                        .is_err()
                    {
                        log_dropped += 1;
                    }
                }
            }
        }
        fb.header = fb.header.stamped(stage::EGRESS, t_sent);
        let _ = feedback.send(fb);
        last_step = now;
        tally.step(
            &mut lat,
            command.as_ref().map(|c| c.header.seq),
            &fb.header,
            t_sent,
            period,
            stopping_cycles > 0,
        );
        waiter.done(&motors);
        // State-change logging only.
        if report.phase != last_phase {
            tracing::info!(from = ?last_phase, to = ?report.phase, "egress phase");
            last_phase = report.phase;
        }
        if report.permit_ok != last_permit_ok {
            if report.permit_ok {
                tracing::info!("motion permit fresh: drives follow the command");
            } else {
                tracing::warn!("no fresh motion permit: quick stop, holding");
            }
            last_permit_ok = report.permit_ok;
        }
        if let Some((drive, delta)) = report.jump_refused {
            tracing::warn!(drive, delta_counts = delta, "target jump refused: holding");
        }
        if let microhand_can::master::CommandVerdict::RejectedSeq { seq, last } = report.command {
            tracing::warn!(seq, last, "out-of-order motor command rejected");
        }
        if report.fault_mask != last_fault_mask {
            if report.fault_mask != 0 {
                tracing::error!(
                    fault_mask = report.fault_mask,
                    "drive fault (latched until the operator's reset)"
                );
            } else {
                tracing::info!("drive faults cleared");
            }
            last_fault_mask = report.fault_mask;
        }
        for (d, e) in report.emcy.iter().enumerate() {
            if let Some(e) = e {
                tracing::error!(drive = d, emcy = ?e, "EMCY");
            }
        }
        if report.decode_errors > 0 {
            tracing::warn!(count = report.decode_errors, first = ?report.first_decode_error, "malformed frames ignored");
        }
        status.cycle(
            now,
            egress.counters().seq_rejected + egress.counters().decode_errors,
        );
        if stopping_cycles >= 3 {
            break;
        }
    }
    drop(backend);
    if let Some((tx, handle)) = log_tx {
        drop(tx);
        let _ = handle.join();
    }
    if log_dropped > 0 {
        tracing::warn!(log_dropped, "CAN log lines dropped (logger too slow)");
    }
    let mut counters = tally.counters().to_vec();
    counters.extend([
        ("egress.steps", egress.counters().cycles),
        ("polled.can-egress", waiter.polled),
        ("poll_fallbacks.can-egress", waiter.fallbacks),
    ]);
    lat.finish(&counters);
    tracing::info!(counters = ?egress.counters(), "CAN egress stopped (drives quick-stopped)");
    Ok(())
}
