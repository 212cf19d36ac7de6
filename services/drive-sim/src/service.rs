//! The drive simulator process's stage: the CiA 402 drives of one CAN bus, stepped by every
//! batch of frames the egress puts on the bus, and on silence (one cycle without frames), so
//! that a dead CAN egress is seen as SYNC loss and the drives fault (latched).
//!
//! The simulated drives run on this process's own time ([`MonitorClock`]): a host stall that
//! froze the simulator is not a SYNC loss (a real drive does not stall with its controller's
//! host); a silent CAN egress while this process runs is detected as before.

use crate::{Bus, SimError};
use microhand_can::FrameList;
use microhand_runtime::{Pacing, Role, StdIo, Topic, Transport};
use microhand_types::config::Config;
use microhand_types::sample::CanBatch;
use microhand_types::time::MonitorClock;

/// The drive simulator process's stage.
pub struct DriveSimService {
    /// The drives of the bus.
    pub bus: Bus,
    index: usize,
    clock: MonitorClock,
    period_ns: u64,
    frames: FrameList,
    out: FrameList,
    rejected: u64,
    stall_ns: u64,
    sync_faults_logged: u64,
}

impl DriveSimService {
    /// The drives of `can.bus[bus]`.
    pub fn new(cfg: &Config, bus: usize) -> Result<Self, SimError> {
        let period_ns = cfg.cycle_ns();
        Ok(Self {
            bus: Bus::from_config(cfg, bus, &[])?,
            index: bus,
            clock: MonitorClock::new(period_ns),
            period_ns,
            frames: FrameList::new(),
            out: FrameList::new(),
            rejected: 0,
            stall_ns: 0,
            sync_faults_logged: 0,
        })
    }

    fn sync_timeouts(&self) -> u64 {
        self.bus
            .drives()
            .iter()
            .map(|d| d.counters().sync_timeouts)
            .sum()
    }
}

impl microhand_runtime::Stage for DriveSimService {
    type Input = CanBatch;
    type Side = ();
    type Output = Option<CanBatch>;
    type Io<T: Transport> = StdIo<T, Self>;

    fn role(&self) -> Role {
        Role::DriveSim(u8::try_from(self.index).unwrap_or(u8::MAX))
    }

    fn pacing(&self) -> Pacing {
        Pacing::EachInputOr {
            timeout_ns: self.period_ns,
        }
    }

    fn input_topic(&self) -> Option<Topic> {
        Some(Topic::bus_tx(self.index))
    }

    fn sequenced(&self) -> bool {
        // Every egress step's frames carry the header of its newest command, also the steps
        // without a new one: a repeated number is not an out-of-order sample here.
        false
    }

    fn output_topic(&self) -> Option<Topic> {
        Some(Topic::bus_rx(self.index))
    }

    fn woke(&mut self, scheduled_ns: u64, now_ns: u64) {
        self.stall_ns = self.stall_ns.max(self.clock.tick(scheduled_ns, now_ns));
    }

    fn step(
        &mut self,
        input: Option<&CanBatch>,
        _side: &(),
        now_ns: u64,
        out: &mut Option<CanBatch>,
    ) {
        let header = match input {
            Some(batch) => {
                let (frames, bad) = FrameList::from_batch(batch);
                self.rejected += u64::from(bad);
                self.frames = frames;
                batch.header
            }
            None => {
                self.frames.clear();
                Default::default()
            }
        };
        self.out.clear();
        self.bus.step(
            self.frames.as_slice(),
            self.clock.now(now_ns),
            &mut self.out,
        );
        *out = (!self.out.is_empty()).then(|| {
            self.out
                .to_batch(header, u32::try_from(self.index).unwrap_or(u32::MAX))
        });
    }

    fn after(&mut self, _out: &Option<CanBatch>, _now_ns: u64) {
        if self.stall_ns > self.period_ns {
            tracing::warn!(
                bus = self.index,
                stall_us = self.stall_ns / 1000,
                "drive simulator was not scheduled (host stall): its drives' time stood still"
            );
        }
        self.stall_ns = 0;
        let timeouts = self.sync_timeouts();
        if timeouts > self.sync_faults_logged {
            tracing::error!(
                bus = self.index,
                "SYNC lost: drives faulted (latched until fault reset), EMCY 0x8130 sent"
            );
            self.sync_faults_logged = timeouts;
        }
    }

    fn errors(&self) -> u64 {
        self.rejected
    }
}
