//! The CAN egress process's stage: the CANopen master. Each step takes the tendon allocation's
//! newest drive targets, the watchdog's permit and the frames the drives sent, runs
//! [`Egress::step_into`] (RPDOs then SYNC on every bus; Halt when the permit is withdrawn or the
//! permit or the command is late, quick stop on a latch), and its [`EgressIo`] writes the frames to the configured backend and publishes the
//! drives' feedback.
//!
//! Timing: a step runs as soon as the cycle's command arrives (lowest latency); if none arrives
//! within 1.5 cycles of the previous step, the step runs without one (the drives hold, SYNC keeps
//! coming), so the bus never goes silent while this process lives. At termination it runs three
//! more steps with the permit withdrawn: every drive gets a quick stop before the process exits.
//!
//! The end to end latency ends when the last bus's frames were written (`t_stage_ns[EGRESS]` of
//! the feedback: for `sim`, published in shared memory, where the drive simulators read them).

use crate::backend::{CanBackend, SocketCanBackend};
use crate::master::{CommandVerdict, EgressOutput, MAX_BUSES, Phase};
use crate::{CanFrame, Egress, EgressError, EgressInput, FrameList, Permit};
use microhand_runtime::{
    Inlet, Io, IoError, Latest, Outlet, Pacing, Published, Role, Stage, Topic, Transport,
};
use microhand_types::config::{CanBackend as BackendKind, Config};
use microhand_types::sample::{CanBatch, FeedbackSample, MotorSample, SafetySample, stage};
use microhand_types::time::realtime_ns;
use std::path::PathBuf;
use std::sync::mpsc;

/// The egress's side inputs: the newest safety state and the frames received on every bus
/// since the last step.
#[derive(Debug, Clone)]
pub struct EgressSide {
    /// The watchdog's newest state and its receive time.
    pub safety: Latest<SafetySample>,
    /// Frames received per bus since the last step (index = `can.bus` index).
    pub rx: [FrameList; MAX_BUSES],
}

impl Default for EgressSide {
    fn default() -> Self {
        Self {
            safety: Latest::default(),
            rx: [FrameList::new(); MAX_BUSES],
        }
    }
}

/// The CAN egress process's stage.
pub struct EgressService {
    /// The pure CANopen master.
    pub egress: Egress,
    buses: usize,
    period_ns: u64,
    backend: BackendKind,
    interfaces: Vec<String>,
    can_log: Option<PathBuf>,
    stopping: bool,
    stop_steps_left: u32,
    last_generation: Option<u32>,
    reset_sent: bool,
    last_phase: Phase,
    last_permit_ok: bool,
    last_fault_mask: u32,
    last_drives: Option<(Phase, [u32; 4])>,
}

impl EgressService {
    /// The master for the configured buses and drives; `can_log`: write every frame to this
    /// candump-format file.
    pub fn new(cfg: &Config, can_log: Option<PathBuf>) -> Result<Self, EgressError> {
        Ok(Self {
            egress: Egress::new(cfg)?,
            buses: cfg.can.bus.len(),
            period_ns: cfg.cycle_ns().max(1),
            backend: cfg.can.backend,
            interfaces: cfg.can.bus.iter().map(|b| b.interface.clone()).collect(),
            can_log,
            stopping: false,
            stop_steps_left: 0,
            last_generation: None,
            reset_sent: false,
            last_phase: Phase::Enabling,
            last_permit_ok: false,
            last_fault_mask: 0,
            last_drives: None,
        })
    }
}

impl Stage for EgressService {
    type Input = MotorSample;
    type Side = EgressSide;
    type Output = EgressOutput;
    type Io<T: Transport> = EgressIo<T>;

    fn role(&self) -> Role {
        Role::CanEgress
    }

    fn pacing(&self) -> Pacing {
        Pacing::NewestOr {
            timeout_ns: self.period_ns + self.period_ns / 2,
        }
    }

    fn input_topic(&self) -> Option<Topic> {
        Some(Topic::of::<MotorSample>())
    }

    /// Three more steps, a cycle apart, with the permit withdrawn: every drive gets a quick stop;
    /// the last one releases the bus (NMT pre-operational).
    fn stop_steps(&mut self) -> u32 {
        self.stopping = true;
        self.stop_steps_left = 3;
        3
    }

    fn step(
        &mut self,
        input: Option<&MotorSample>,
        side: &EgressSide,
        now_ns: u64,
        out: &mut EgressOutput,
    ) {
        if let Some(s) = side.safety.get() {
            if self.last_generation.is_some_and(|g| g != s.generation) {
                // The operator reset the e-stop: clear latched drive faults (0x80 edge).
                self.egress.fault_reset();
                self.reset_sent = true;
            }
            self.last_generation = Some(s.generation);
        }
        let permit = if self.stopping {
            // Shutting down: as a latched e-stop, so every drive gets a quick stop.
            Some(Permit {
                motion_permitted: false,
                latched: true,
                age_cycles: 0,
            })
        } else {
            side.safety.get().map(|s| {
                // The permit's age from the watchdog's own publish stamp (the same monotonic
                // clock), rounded up: "at most N cycles old" means N periods, not N + 0.99.
                let from = if s.t_ns > 0 && s.t_ns <= now_ns {
                    s.t_ns
                } else {
                    side.safety.rx_ns
                };
                Permit {
                    motion_permitted: s.motion_permitted == 1,
                    latched: s.estop_latched == 1,
                    age_cycles: u32::try_from(
                        now_ns.saturating_sub(from).div_ceil(self.period_ns.max(1)),
                    )
                    .unwrap_or(u32::MAX),
                }
            })
        };
        if self.stopping {
            self.stop_steps_left = self.stop_steps_left.saturating_sub(1);
            if self.stop_steps_left == 0 {
                self.egress.release();
            }
        }
        let input = EgressInput {
            command: input.copied(),
            command_rx_ns: now_ns,
            permit,
            rx: &side.rx[..self.buses],
        };
        self.egress.step_into(&input, now_ns, out);
    }

    fn after(&mut self, out: &EgressOutput, _now_ns: u64) {
        let report = &out.report;
        if microhand_runtime::events::enabled() {
            self.emit_events(report);
        }
        if self.reset_sent {
            tracing::warn!("operator reset: fault reset to the drives");
            self.reset_sent = false;
        }
        if report.phase != self.last_phase {
            tracing::info!(from = ?self.last_phase, to = ?report.phase, "egress phase");
            self.last_phase = report.phase;
        }
        if report.permit_ok != self.last_permit_ok {
            if report.permit_ok {
                tracing::info!("motion permit fresh: drives follow the command");
            } else {
                tracing::warn!("no fresh motion permit: halt (hold), or quick stop on a latch");
            }
            self.last_permit_ok = report.permit_ok;
        }
        if let Some((drive, delta)) = report.jump_refused {
            tracing::warn!(drive, delta_counts = delta, "target jump refused: holding");
        }
        if let CommandVerdict::RejectedSeq { seq, last } = report.command {
            tracing::warn!(seq, last, "out-of-order motor command rejected");
        }
        if report.fault_mask != self.last_fault_mask {
            if report.fault_mask != 0 {
                tracing::error!(
                    fault_mask = report.fault_mask,
                    "drive fault (latched until the operator's reset)"
                );
            } else {
                tracing::info!("drive faults cleared");
            }
            self.last_fault_mask = report.fault_mask;
        }
        for (d, e) in report.emcy.iter().enumerate() {
            if let Some(e) = e {
                tracing::error!(drive = d, emcy = ?e, "EMCY");
            }
        }
        if report.decode_errors > 0 {
            tracing::warn!(count = report.decode_errors, first = ?report.first_decode_error, "malformed frames ignored");
        }
    }

    fn errors(&self) -> u64 {
        let c = self.egress.counters();
        c.seq_rejected + c.decode_errors
    }

    fn counters(&self) -> Vec<(String, u64)> {
        let c = self.egress.counters();
        vec![
            ("egress.jumps_refused".into(), c.jumps_refused),
            ("egress.quick_stop_cycles".into(), c.quick_stop_cycles),
            ("egress.halt_cycles".into(), c.halt_cycles),
            ("egress.halts".into(), c.halts),
            ("egress.decode_errors".into(), c.decode_errors),
            ("egress.emcy".into(), c.emcy),
        ]
    }
}

impl EgressService {
    /// The event log's lines of a step: the drives' state when the step changed it (phase or a
    /// drive's enabled, fault, lost or dead bit), each EMCY, the operator's fault reset.
    fn emit_events(&mut self, report: &crate::master::CycleReport) {
        use microhand_runtime::events::{Event, emit};
        let masks = [
            report.enabled_mask,
            report.fault_mask,
            report.lost_mask,
            report.dead_mask,
        ];
        if self.last_drives != Some((report.phase, masks)) {
            self.last_drives = Some((report.phase, masks));
            emit(Event::Drives {
                phase: format!("{:?}", report.phase),
                enabled_mask: masks[0],
                fault_mask: masks[1],
                lost_mask: masks[2],
                dead_mask: masks[3],
            });
        }
        for (drive, e) in report.emcy.iter().enumerate() {
            if let Some(e) = e {
                emit(Event::Emcy {
                    drive,
                    error_code: e.error_code,
                    error_register: e.error_register,
                });
            }
        }
        if self.reset_sent {
            emit(Event::FaultReset {});
        }
    }
}

/// The configured CAN backend; there is never a fallback from one to the other.
pub enum Bus<T: Transport> {
    /// The virtual bus to the drive simulators: one topic pair per bus.
    Sim {
        /// Egress -> drives, per bus.
        tx: Vec<T::Outlet<CanBatch>>,
        /// Drives -> egress, per bus.
        rx: Vec<T::Inlet<CanBatch>>,
        /// Malformed batches' frames.
        rejected: u64,
    },
    /// Real interfaces (or vcan).
    SocketCan(SocketCanBackend),
}

/// One logged frame (the logging thread formats and writes it, off the cycle path).
#[derive(Clone, Copy)]
struct Logged {
    wall_ns: u64,
    bus: u8,
    frame: CanFrame,
}

/// Bytes of whole log lines gathered before one write.
const LOG_CHUNK_BYTES: usize = 8192;

/// The candump log: frames go through a bounded queue to a writer thread; when it falls behind,
/// lines are dropped and counted, never waited for.
struct CanLog {
    tx: Option<mpsc::SyncSender<Logged>>,
    handle: Option<std::thread::JoinHandle<()>>,
    dropped: u64,
}

impl CanLog {
    /// Appends: a restarted egress continues the run's log (the launcher creates it empty at
    /// the start of the run), so the frames before and during a fault are kept.
    fn open(path: &std::path::Path, interfaces: Vec<String>) -> Result<Self, IoError> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| IoError::Device {
                what: format!("CAN log {}", path.display()),
                detail: e.to_string(),
            })?;
        let (tx, rx) = mpsc::sync_channel::<Logged>(65_536);
        let handle = std::thread::Builder::new()
            .name("mh-can-log".into())
            .spawn(move || {
                use std::io::Write;
                // Whole lines only reach the file (one `write` of complete lines, O_APPEND):
                // a killed egress leaves no torn line for its restarted successor to append to.
                let mut file = file;
                let mut buf: Vec<u8> = Vec::with_capacity(LOG_CHUNK_BYTES + 128);
                loop {
                    let l = match rx.recv_timeout(std::time::Duration::from_millis(50)) {
                        Ok(l) => l,
                        Err(mpsc::RecvTimeoutError::Timeout) => {
                            if !buf.is_empty() {
                                let _ = file.write_all(&buf);
                                buf.clear();
                            }
                            continue;
                        }
                        Err(mpsc::RecvTimeoutError::Disconnected) => break,
                    };
                    let iface = interfaces
                        .get(usize::from(l.bus))
                        .map(String::as_str)
                        .unwrap_or("?");
                    let _ = crate::candump::write_line(&mut buf, l.wall_ns, iface, &l.frame);
                    if buf.len() >= LOG_CHUNK_BYTES {
                        let _ = file.write_all(&buf);
                        buf.clear();
                    }
                }
                let _ = file.write_all(&buf);
            })
            .map_err(|e| IoError::Device {
                what: "CAN log thread".into(),
                detail: e.to_string(),
            })?;
        Ok(Self {
            tx: Some(tx),
            handle: Some(handle),
            dropped: 0,
        })
    }

    fn log(&mut self, bus: usize, frames: &[CanFrame]) {
        let Some(tx) = &self.tx else {
            return;
        };
        let wall_ns = realtime_ns();
        for f in frames {
            let l = Logged {
                wall_ns,
                bus: u8::try_from(bus).unwrap_or(u8::MAX),
                frame: *f,
            };
            if tx.try_send(l).is_err() {
                self.dropped += 1;
            }
        }
    }

    fn close(&mut self) {
        self.tx = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
        if self.dropped > 0 {
            tracing::warn!(
                dropped = self.dropped,
                "CAN log lines dropped (logger too slow)"
            );
        }
    }
}

/// The egress's ports: the safety topic, the feedback topic, the CAN backend and the log.
pub struct EgressIo<T: Transport> {
    safety: T::Inlet<SafetySample>,
    feedback: T::Outlet<FeedbackSample>,
    bus: Bus<T>,
    buses: usize,
    log: Option<CanLog>,
    /// A step consumed the received frames: the next refresh starts empty lists.
    stepped: bool,
}

impl<T: Transport> Io<T, EgressService> for EgressIo<T> {
    fn open(t: &mut T, stage: &EgressService) -> Result<Self, IoError> {
        let bus = match stage.backend {
            BackendKind::Sim => {
                let mut tx = Vec::with_capacity(stage.buses);
                let mut rx = Vec::with_capacity(stage.buses);
                for b in 0..stage.buses {
                    tx.push(t.outlet::<CanBatch>(&Topic::bus_tx(b))?);
                    rx.push(t.inlet::<CanBatch>(&Topic::bus_rx(b), false)?);
                }
                Bus::Sim {
                    tx,
                    rx,
                    rejected: 0,
                }
            }
            BackendKind::Socketcan => {
                Bus::SocketCan(SocketCanBackend::open(&stage.interfaces).map_err(|e| {
                    IoError::Device {
                        what: "SocketCAN backend (no fallback to sim)".into(),
                        detail: e.to_string(),
                    }
                })?)
            }
        };
        let log = match &stage.can_log {
            Some(p) => Some(CanLog::open(p, stage.interfaces.clone())?),
            None => None,
        };
        Ok(Self {
            safety: t.inlet::<SafetySample>(&Topic::of::<SafetySample>(), false)?,
            feedback: t.outlet::<FeedbackSample>(&Topic::of::<FeedbackSample>())?,
            bus,
            buses: stage.buses,
            log,
            stepped: true,
        })
    }

    fn refresh(&mut self, side: &mut EgressSide, now_ns: u64) -> bool {
        let mut fresh = side.safety.take(&mut self.safety, now_ns);
        if self.stepped {
            for l in &mut side.rx[..self.buses] {
                l.clear();
            }
            self.stepped = false;
        }
        for b in 0..self.buses {
            let list = &mut side.rx[b];
            let before = list.len();
            match &mut self.bus {
                Bus::Sim { rx, rejected, .. } => {
                    if let Some(i) = rx.get_mut(b) {
                        while let Some(batch) = i.receive() {
                            let (frames, bad) = FrameList::from_batch(&batch);
                            *rejected += u64::from(bad);
                            let _ = list.extend_from_slice(frames.as_slice());
                        }
                    }
                }
                Bus::SocketCan(s) => {
                    let _ = s.receive(b, list);
                }
            }
            if list.len() > before {
                fresh = true;
                if let Some(log) = &mut self.log {
                    log.log(b, &list.as_slice()[before..]);
                }
            }
        }
        fresh
    }

    fn publish(&mut self, out: &mut EgressOutput, now: &dyn Fn() -> u64) -> Published {
        self.stepped = true;
        let header = out.feedback.header;
        for b in 0..self.buses {
            let frames = out.tx(b);
            match &mut self.bus {
                Bus::Sim { tx, .. } => {
                    if let Some(o) = tx.get_mut(b) {
                        // Visible to the drive simulator now; woken by `notify` after the
                        // cycle's timestamp. The batch carries its own publish time.
                        let mut list = FrameList::new();
                        let _ = list.extend_from_slice(frames);
                        let h = header.stamped(stage::EGRESS, now());
                        o.publish(&list.to_batch(h, u32::try_from(b).unwrap_or(u32::MAX)));
                    }
                }
                Bus::SocketCan(s) => {
                    if let Err(e) = s.send(b, frames) {
                        tracing::error!(bus = b, error = %e, "CAN send failed");
                    }
                }
            }
        }
        let t_sent = now();
        if let Some(log) = &mut self.log {
            for b in 0..self.buses {
                log.log(b, out.tx(b));
            }
        }
        out.feedback.header = out.feedback.header.stamped(stage::EGRESS, t_sent);
        let ok = self.feedback.publish(&out.feedback);
        Published {
            header: Some(out.feedback.header),
            stamp_ns: t_sent,
            sent: true,
            failed: !ok,
        }
    }

    fn notify(&mut self) {
        if let Bus::Sim { tx, .. } = &mut self.bus {
            for o in tx.iter_mut() {
                o.notify();
            }
        }
        self.feedback.notify();
    }

    fn finish(&mut self) {
        if let Some(log) = &mut self.log {
            log.close();
        }
    }
}
