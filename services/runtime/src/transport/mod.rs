//! How samples travel between stages. Three implementations of one [`Transport`] trait, so
//! that the same stages run through the same loop and the transports differ in the transport
//! alone:
//!
//! * [`iox::Iceoryx2`]: the product. Zero-copy shared memory, one process per stage; an inlet's
//!   queue is read without a system call (so the poll-window wait applies), each topic has an
//!   event for wake-ups, iceoryx2's node list tells a dead process.
//! * [`uds::Sockets`]: the baseline of `microhand bench`, the classic design: one process per
//!   stage, every sample a Unix datagram to each subscriber, a blocking wait on the socket.
//! * [`local::Local`]: every stage in one thread, direct hand-over through in-memory queues:
//!   the floor, which tells a user what process isolation costs.
//!
//! Every transport keeps the pipeline's overflow rule: a slow or dead consumer never blocks a
//! producer (iceoryx2 safe overflow drops the oldest sample; a full socket drops the newest).

pub mod iox;
pub mod local;
pub mod uds;

use microhand_types::ipc::{OnTopic, TopicSpec};
use microhand_types::sample::Message;

/// A topic: its settings and its name below the service prefix (`master`, `bus/3/tx`,
/// `status/teleop`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topic {
    /// Settings (queue length, publishers, subscribers, history).
    pub spec: TopicSpec,
    /// Name below the prefix.
    pub name: String,
}

impl Topic {
    /// The default topic of a sample type.
    pub fn of<M: OnTopic>() -> Self {
        Self {
            spec: M::TOPIC,
            name: M::TOPIC.name.to_string(),
        }
    }

    /// A topic with the settings `spec` and its own name.
    pub fn named(spec: TopicSpec, name: impl Into<String>) -> Self {
        Self {
            spec,
            name: name.into(),
        }
    }

    /// Sim CAN bus `bus`, egress -> drives.
    pub fn bus_tx(bus: usize) -> Self {
        Self::named(
            microhand_types::ipc::BUS,
            microhand_types::ipc::bus_tx_name(bus),
        )
    }

    /// Sim CAN bus `bus`, drives -> egress.
    pub fn bus_rx(bus: usize) -> Self {
        Self::named(
            microhand_types::ipc::BUS,
            microhand_types::ipc::bus_rx_name(bus),
        )
    }

    /// The status topic of process `role`.
    pub fn status(role: &str) -> Self {
        Self::named(
            microhand_types::ipc::STATUS,
            microhand_types::ipc::status_name(role),
        )
    }
}

/// Errors of opening a port. All are fatal at start: the process exits and the launcher reports
/// it (no port is opened in the cycle).
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// iceoryx2 refused a node, service or port.
    #[error(transparent)]
    Iceoryx2(#[from] microhand_types::ipc::IpcError),
    /// A socket could not be created, bound or connected.
    #[error("socket {path}: {source}")]
    Socket {
        /// The socket's path.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The in-process transport already has this topic with another sample type.
    #[error("topic {topic:?} is used with two sample types")]
    TypeMismatch {
        /// The topic name.
        topic: String,
    },
}

/// The receiving end of a topic.
pub trait Inlet<M: Message> {
    /// The oldest queued sample, if any (never blocks).
    fn receive(&mut self) -> Option<M>;
    /// Whether a sample is queued.
    fn has_samples(&self) -> bool;
    /// Blocks up to `timeout_ns` for a wake-up (a producer's notification, a datagram). True
    /// when woken; a wake-up does not mean a sample is there (check [`Inlet::has_samples`]).
    fn wait(&mut self, timeout_ns: u64) -> bool;
    /// Consumes pending wake-ups without blocking. True when a producer was found dead.
    fn clear_events(&mut self) -> bool;
    /// Drains the queue: the newest sample and how many older ones were skipped.
    fn latest(&mut self) -> (Option<M>, u32) {
        let mut last = None;
        let mut skipped = 0u32;
        while let Some(v) = self.receive() {
            if last.is_some() {
                skipped = skipped.saturating_add(1);
            }
            last = Some(v);
        }
        (last, skipped)
    }
}

/// The sending end of a topic.
pub trait Outlet<M: Message> {
    /// Publishes `m`: visible to every subscriber when this returns (a polling consumer sees it at
    /// once). False when it could not be delivered to some subscriber (counted by the caller).
    fn publish(&mut self, m: &M) -> bool;
    /// Wakes the subscribers waiting on this topic (after one or more publishes).
    fn notify(&mut self);
}

/// A way to carry samples between stages.
pub trait Transport {
    /// A subscriber.
    type Inlet<M: Message>: Inlet<M>;
    /// A publisher.
    type Outlet<M: Message>: Outlet<M>;
    /// Name, for logs and reports (`iceoryx2`, `sockets`, `local`).
    fn name(&self) -> &'static str;
    /// Opens a subscriber of `topic`. `wake`: the stage waits on it (an iceoryx2 listener is
    /// attached; without one, a producer's notification costs nothing for this subscriber).
    fn inlet<M: Message>(
        &mut self,
        topic: &Topic,
        wake: bool,
    ) -> Result<Self::Inlet<M>, TransportError>;
    /// Opens the publisher of `topic`.
    fn outlet<M: Message>(&mut self, topic: &Topic) -> Result<Self::Outlet<M>, TransportError>;
    /// Whether an inlet's queue can be polled without a system call (shared memory), so that the
    /// poll-window wait applies; otherwise a stage always blocks on its wake-up.
    fn pollable(&self) -> bool;
    /// The iceoryx2 service prefix, when this transport has iceoryx2's node list (which tells a
    /// dead process at once: its node's file lock is gone).
    fn node_prefix(&self) -> Option<&str> {
        None
    }
    /// Whether a wait blocks (false for the in-process transport, where nothing can arrive while
    /// the one thread waits: its executor sleeps instead).
    fn blocking(&self) -> bool {
        true
    }
}
