//! The product transport: iceoryx2 zero-copy shared memory, every topic opened through
//! [`microhand_types::ipc`] (the one place that knows the topics' settings).

use super::{Inlet, Outlet, Topic, Transport, TransportError};
use microhand_types::ipc::{self, Svc};
use microhand_types::sample::Message;

/// iceoryx2 ports of one process, on its node `<prefix>.<role>`.
pub struct Iceoryx2 {
    node: iceoryx2::prelude::Node<Svc>,
    prefix: String,
}

impl Iceoryx2 {
    /// Creates this process's node `<prefix>.<role>` (iceoryx2's own signal handling off: the
    /// runtime installs its own).
    pub fn new(prefix: &str, role: &str) -> Result<Self, TransportError> {
        Ok(Self {
            node: ipc::node(prefix, role)?,
            prefix: prefix.to_string(),
        })
    }

    /// The service prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }
}

/// A subscriber, with a wake-up listener or without (a side input that is only sampled).
// Made once per port at start; its size does not matter, an indirection in every receive would.
#[allow(clippy::large_enum_variant)]
pub enum IoxInlet<M: Message> {
    /// Waited on.
    Wake(ipc::Inlet<M>),
    /// Only sampled.
    Plain(ipc::Reader<M>),
}

impl<M: Message> Inlet<M> for IoxInlet<M> {
    fn receive(&mut self) -> Option<M> {
        match self {
            IoxInlet::Wake(i) => i.receive().ok().flatten(),
            IoxInlet::Plain(r) => r.receive().ok().flatten(),
        }
    }

    fn has_samples(&self) -> bool {
        match self {
            IoxInlet::Wake(i) => i.has_samples(),
            IoxInlet::Plain(r) => r.has_samples(),
        }
    }

    fn wait(&mut self, timeout_ns: u64) -> bool {
        match self {
            IoxInlet::Wake(i) => i.wait(core::time::Duration::from_nanos(timeout_ns)),
            // Nothing to wait on: sleep the time out (never used by the runtime).
            IoxInlet::Plain(_) => {
                let t = microhand_types::time::monotonic_ns().saturating_add(timeout_ns);
                microhand_types::time::sleep_until_ns(t);
                false
            }
        }
    }

    fn clear_events(&mut self) -> bool {
        match self {
            IoxInlet::Wake(i) => i.clear_events(),
            IoxInlet::Plain(_) => false,
        }
    }
}

impl<M: Message> Outlet<M> for ipc::Outlet<M> {
    fn publish(&mut self, m: &M) -> bool {
        ipc::Outlet::publish(self, *m).is_ok()
    }

    fn notify(&mut self) {
        let _ = ipc::Outlet::notify(self);
    }
}

impl Transport for Iceoryx2 {
    type Inlet<M: Message> = IoxInlet<M>;
    type Outlet<M: Message> = ipc::Outlet<M>;

    fn name(&self) -> &'static str {
        "iceoryx2"
    }

    fn inlet<M: Message>(
        &mut self,
        topic: &Topic,
        wake: bool,
    ) -> Result<Self::Inlet<M>, TransportError> {
        Ok(if wake {
            IoxInlet::Wake(ipc::Inlet::open(
                &self.node,
                &self.prefix,
                &topic.spec,
                Some(&topic.name),
            )?)
        } else {
            IoxInlet::Plain(ipc::Reader::open(
                &self.node,
                &self.prefix,
                &topic.spec,
                Some(&topic.name),
            )?)
        })
    }

    fn outlet<M: Message>(&mut self, topic: &Topic) -> Result<Self::Outlet<M>, TransportError> {
        Ok(ipc::Outlet::open(
            &self.node,
            &self.prefix,
            &topic.spec,
            Some(&topic.name),
        )?)
    }

    fn pollable(&self) -> bool {
        true
    }

    fn node_prefix(&self) -> Option<&str> {
        Some(&self.prefix)
    }
}
