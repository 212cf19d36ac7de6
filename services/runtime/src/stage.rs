//! The [`Stage`] trait: what a process computes, apart from everything else it does.
//!
//! Lifecycle (as copper-rs's tasks): the service library builds its stage from the validated
//! configuration (`new`: the only place that allocates, may fail); the runtime opens its ports
//! ([`Io::open`]) and starts it; then it calls [`Stage::prepare`] and [`Stage::step`] once per
//! step and [`Stage::after`] once the step's output is published; at termination it asks
//! [`Stage::stop_steps`] how many more steps the stage needs to leave things safe (the CAN
//! egress quick-stops every drive) and runs them; then the process writes its report and exits.
//!
//! `prepare` and `step` do no IO, read no clock (the time is an argument) and do not allocate:
//! tests of every stage run them directly, and a counting allocator checks the last point.
//! `after` may log (it runs after the output is out).
//!
//! How a stage's side inputs are gathered and its output published is its [`Io`]: for most
//! stages the runtime's [`StdIo`] (side inputs = newest values of topics, output = one topic);
//! stages with a device (the master's UDP socket, the CAN bus) or many topics (the watchdog)
//! have their own. An `Io` only moves data; every decision is in the stage.

use crate::role::Role;
use crate::transport::{Inlet, Outlet, Topic, Transport, TransportError};
use microhand_types::ipc::OnTopic;
use microhand_types::sample::{Header, Message};

/// When the runtime steps a stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// One step per input sample, in order (teleop, slave IK, tendon).
    EachInput,
    /// One step per input sample, or one without input when none came for `timeout_ns` after
    /// the last step (drive simulator: its SYNC watchdog runs on silence).
    EachInputOr {
        /// ns after the last step.
        timeout_ns: u64,
    },
    /// One step with the newest input (older ones are coalesced and counted), or one without an
    /// input `timeout_ns` after the last step (CAN egress: the bus never goes silent).
    NewestOr {
        /// ns after the last step.
        timeout_ns: u64,
    },
    /// On absolute deadlines every `period_ns` (master, watchdog); a stage may move its ticks
    /// ([`Stage::next_tick`]).
    Clock {
        /// Period, ns.
        period_ns: u64,
    },
}

impl Pacing {
    /// The longest a step may wait for its input before stepping without one.
    pub fn timeout_ns(&self) -> Option<u64> {
        match self {
            Pacing::EachInputOr { timeout_ns } | Pacing::NewestOr { timeout_ns } => {
                Some(*timeout_ns)
            }
            _ => None,
        }
    }
}

/// A stage's computation (module docs).
pub trait Stage: Sized {
    /// The sample that triggers a step (`()` for a clock-paced stage).
    type Input: Message;
    /// What a step reads besides its input (newest values of other topics, device data),
    /// gathered by the stage's [`Io`].
    type Side: Default;
    /// What a step writes (owned by the runtime, reused every step: a step overwrites it).
    type Output: Default;
    /// How side inputs are read and the output published over transport `T`.
    type Io<T: Transport>: Io<T, Self>;

    /// Which process this is.
    fn role(&self) -> Role;
    /// When it steps.
    fn pacing(&self) -> Pacing;
    /// The topic of its input (None for a clock-paced stage).
    fn input_topic(&self) -> Option<Topic>;
    /// Whether the runtime checks its input's sequence numbers (drops an input whose number is
    /// not above the last one, counts gaps). False for inputs that repeat a cycle's header (a
    /// drive simulator's bus frames).
    fn sequenced(&self) -> bool {
        true
    }
    /// The topic of its output, for [`StdIo`].
    fn output_topic(&self) -> Option<Topic> {
        None
    }
    /// Work that needs only the side inputs, done before the input arrives (in the poll window)
    /// or right after the wait. No IO, no clock, no allocation.
    fn prepare(&mut self, _side: &Self::Side, _now_ns: u64) {}
    /// One step: `input` is None for a clock-paced stage and for a step on timeout. No IO, no
    /// clock, no allocation.
    fn step(
        &mut self,
        input: Option<&Self::Input>,
        side: &Self::Side,
        now_ns: u64,
        out: &mut Self::Output,
    );
    /// After the output is published (off the cycle's critical path): log state changes and
    /// emit them to the run's event log ([`crate::events::emit`]).
    fn after(&mut self, _out: &Self::Output, _now_ns: u64) {}
    /// A wake-up of a clock- or timeout-paced stage: scheduled for `scheduled_ns`, at `now_ns`
    /// (a monitor discounts its own stalls with it).
    fn woke(&mut self, _scheduled_ns: u64, _now_ns: u64) {}
    /// A clock-paced stage's next tick after the nominal one (default: the nominal one).
    fn next_tick(&self, nominal_ns: u64, _now_ns: u64) -> u64 {
        nominal_ns
    }
    /// Termination was requested: how many more steps (on timeout, without input) the stage
    /// needs to leave things safe. It knows from this call on that it is stopping.
    fn stop_steps(&mut self) -> u32 {
        0
    }
    /// Errors so far (rejected inputs, holds, refusals), for the process status.
    fn errors(&self) -> u64 {
        0
    }
    /// Counters for the report at exit (`name`, value); names carry the role.
    fn counters(&self) -> Vec<(String, u64)> {
        Vec::new()
    }
    /// The counters of the stage's device link, if it has one: published with the status (every
    /// 100 ms) on `link/<role>`. Whether the stage has a link is decided at start (the first
    /// answer); no allocation.
    fn link(&self) -> Option<microhand_types::sample::LinkStatus> {
        None
    }
}

/// What [`Io::publish`] published.
#[derive(Debug, Clone, Copy, Default)]
pub struct Published {
    /// The header of the published sample, stamped (None: nothing with a header).
    pub header: Option<Header>,
    /// The publish time (the stamp), ns.
    pub stamp_ns: u64,
    /// Something was published.
    pub sent: bool,
    /// Delivery failed for some subscriber.
    pub failed: bool,
}

/// The data side of a stage over transport `T`: side inputs in, output out.
pub trait Io<T: Transport, S: Stage>: Sized {
    /// Opens the ports (and devices) of `stage`.
    fn open(t: &mut T, stage: &S) -> Result<Self, IoError>;
    /// Reads the side inputs into `side` (newest values; device data since the last step), at
    /// `now_ns`. True when something new came.
    fn refresh(&mut self, side: &mut S::Side, now_ns: u64) -> bool;
    /// Publishes a step's output, stamping it with the publish time from `now` (taken as late as
    /// possible: after a device write, for the CAN egress).
    fn publish(&mut self, out: &mut S::Output, now: &dyn Fn() -> u64) -> Published;
    /// Wakes the consumers of what was published.
    fn notify(&mut self);
    /// At exit (flush a log, close a device).
    fn finish(&mut self) {}
}

/// Errors of opening a stage's ports or devices; fatal at start.
#[derive(Debug, thiserror::Error)]
pub enum IoError {
    /// A transport port.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// A device (socket, file, CAN interface) could not be opened.
    #[error("{what}: {detail}")]
    Device {
        /// What.
        what: String,
        /// Why.
        detail: String,
    },
    /// The stage has no output topic for [`StdIo`].
    #[error("{0} has no output topic")]
    NoOutput(Role),
}

/// The newest value of a topic, as a side input.
#[derive(Debug, Clone, Copy)]
pub struct Latest<M> {
    /// The newest sample (None = none ever).
    pub value: Option<M>,
    /// When it was received (runtime clock), ns.
    pub rx_ns: u64,
    /// Samples received in all.
    pub received: u64,
}

impl<M> Default for Latest<M> {
    fn default() -> Self {
        Self {
            value: None,
            rx_ns: 0,
            received: 0,
        }
    }
}

impl<M: Message> Latest<M> {
    /// Takes the newest sample of `inlet`; true when there was one.
    pub fn take(&mut self, inlet: &mut impl Inlet<M>, now_ns: u64) -> bool {
        let (v, skipped) = inlet.latest();
        match v {
            Some(v) => {
                self.value = Some(v);
                self.rx_ns = now_ns;
                self.received += 1 + u64::from(skipped);
                true
            }
            None => false,
        }
    }

    /// The newest value, if any.
    pub fn get(&self) -> Option<&M> {
        self.value.as_ref()
    }
}

/// Side inputs made of topics' newest values: `()`, [`Latest`], and pairs of them.
pub trait SideInputs: Default {
    /// The inlets.
    type Ports<T: Transport>;
    /// Opens the inlets (without wake-ups: side inputs are sampled, never waited on).
    fn open<T: Transport>(t: &mut T) -> Result<Self::Ports<T>, TransportError>;
    /// Takes the newest values; true when something new came.
    fn refresh<T: Transport>(&mut self, p: &mut Self::Ports<T>, now_ns: u64) -> bool;
}

impl SideInputs for () {
    type Ports<T: Transport> = ();
    fn open<T: Transport>(_t: &mut T) -> Result<(), TransportError> {
        Ok(())
    }
    fn refresh<T: Transport>(&mut self, _p: &mut (), _now_ns: u64) -> bool {
        false
    }
}

impl<M: OnTopic> SideInputs for Latest<M> {
    type Ports<T: Transport> = T::Inlet<M>;
    fn open<T: Transport>(t: &mut T) -> Result<T::Inlet<M>, TransportError> {
        t.inlet::<M>(&Topic::of::<M>(), false)
    }
    fn refresh<T: Transport>(&mut self, p: &mut T::Inlet<M>, now_ns: u64) -> bool {
        self.take(p, now_ns)
    }
}

impl<A: SideInputs, B: SideInputs> SideInputs for (A, B) {
    type Ports<T: Transport> = (A::Ports<T>, B::Ports<T>);
    fn open<T: Transport>(t: &mut T) -> Result<Self::Ports<T>, TransportError> {
        Ok((A::open(t)?, B::open(t)?))
    }
    fn refresh<T: Transport>(&mut self, p: &mut Self::Ports<T>, now_ns: u64) -> bool {
        let a = self.0.refresh(&mut p.0, now_ns);
        let b = self.1.refresh(&mut p.1, now_ns);
        a || b
    }
}

/// A step's output that is one sample on one topic (or none this step).
pub trait Emit: Default {
    /// The sample type.
    type Msg: Message;
    /// The sample to publish this step, if any.
    fn message(&mut self) -> Option<&mut Self::Msg>;
}

macro_rules! emit_self {
    ($($t:ty),*) => {$(
        impl Emit for $t {
            type Msg = $t;
            fn message(&mut self) -> Option<&mut $t> {
                Some(self)
            }
        }
    )*};
}
emit_self!(
    microhand_types::sample::MasterSample,
    microhand_types::sample::TargetSample,
    microhand_types::sample::JointSample,
    microhand_types::sample::MotorSample,
    microhand_types::sample::FeedbackSample,
    microhand_types::sample::SafetySample,
    microhand_types::sample::CanBatch
);

impl<M: Message> Emit for Option<M> {
    type Msg = M;
    fn message(&mut self) -> Option<&mut M> {
        self.as_mut()
    }
}

/// The standard [`Io`]: side inputs from [`SideInputs`], the output one sample on
/// [`Stage::output_topic`], stamped by the stage's chain index at publish.
pub struct StdIo<T: Transport, S: Stage>
where
    S::Side: SideInputs,
    S::Output: Emit,
{
    side: <S::Side as SideInputs>::Ports<T>,
    out: T::Outlet<<S::Output as Emit>::Msg>,
    stage: Option<usize>,
}

impl<T: Transport, S: Stage> Io<T, S> for StdIo<T, S>
where
    S::Side: SideInputs,
    S::Output: Emit,
{
    fn open(t: &mut T, stage: &S) -> Result<Self, IoError> {
        let topic = stage
            .output_topic()
            .ok_or_else(|| IoError::NoOutput(stage.role()))?;
        Ok(Self {
            side: <S::Side as SideInputs>::open(t)?,
            out: t.outlet(&topic)?,
            stage: stage.role().stamp_index(),
        })
    }

    fn refresh(&mut self, side: &mut S::Side, now_ns: u64) -> bool {
        side.refresh(&mut self.side, now_ns)
    }

    fn publish(&mut self, out: &mut S::Output, now: &dyn Fn() -> u64) -> Published {
        let Some(m) = out.message() else {
            return Published {
                stamp_ns: now(),
                ..Published::default()
            };
        };
        let t = now();
        if let (Some(h), Some(k)) = (m.header_mut(), self.stage) {
            *h = h.stamped(k, t);
        }
        let ok = self.out.publish(m);
        Published {
            header: m.header().copied(),
            stamp_ns: t,
            sent: true,
            failed: !ok,
        }
    }

    fn notify(&mut self) {
        self.out.notify();
    }
}
