//! The one place where iceoryx2 services are created, so that every process opens each topic with
//! the same settings (an `open` with different settings fails, see `shared/design/iceoryx2-notes.md`).
//!
//! Every real-time topic: safe overflow on (a dead or stalled subscriber can never block a
//! publisher), one publisher (a zombie second writer fails loudly with
//! `ExceedsMaxSupportedPublishers`), no history unless stated, a small buffer. Each topic is paired
//! with an event service of the same name used to wake the consumer.

use core::fmt::Debug;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};

/// The service flavour used by every MicroHand process: inter-process shared memory.
pub type Svc = ipc::Service;
/// A publish-subscribe service of payload `T`.
pub type Topic<T> = publish_subscribe::PortFactory<Svc, T, ()>;
/// An event service (wake-ups).
pub type Event = event::PortFactory<Svc>;

/// The event id sent after a sample was published.
pub const EVENT_SAMPLE: EventId = EventId::new(1);
/// The event id emitted when a notifier's node was found dead and cleaned.
pub const EVENT_NOTIFIER_DEAD: EventId = EventId::new(3);

/// Settings of one topic; the values below are the only ones used anywhere.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicSpec {
    /// Name below the service prefix.
    pub name: &'static str,
    /// Maximum publishers (1 for every pipeline edge).
    pub max_publishers: usize,
    /// Maximum subscribers.
    pub max_subscribers: usize,
    /// Samples kept for late joiners.
    pub history: usize,
    /// Subscriber queue length.
    pub buffer: usize,
    /// Queue length of a recording observer's subscriber ([`Reader::open_recorder`], the flight
    /// recorder): the service's maximum, while the pipeline's own subscribers keep `buffer`. A
    /// deep queue lets a normal-priority recorder through a host stall without losing samples
    /// (the publisher's shared memory grows with it; its cycle does not).
    pub recorder_buffer: usize,
}

/// [`TopicSpec::recorder_buffer`] of the chain topics and the safety state: 64 ms of the
/// watchdog's 4 kHz safety, 256 ms of a 1 kHz chain topic.
pub const RECORDER_BUFFER: usize = 256;

/// Subscribers a pipeline edge accepts: its consumers in the pipeline (at most 3), plus the
/// observers that attach to a running pipeline (`microhand console`, several at once; `microhand
/// cmd`; tests). A publisher delivers only to connected subscribers, so a higher limit costs it
/// nothing per cycle.
pub const MAX_OBSERVERS: usize = 16;

const fn edge(name: &'static str, history: usize) -> TopicSpec {
    TopicSpec {
        name,
        max_publishers: 1,
        max_subscribers: MAX_OBSERVERS,
        history,
        buffer: 8,
        recorder_buffer: RECORDER_BUFFER,
    }
}

/// Master acquisition -> teleop ([`crate::sample::MasterSample`]).
pub const MASTER: TopicSpec = edge("master", 0);
/// Teleop -> slave IK ([`crate::sample::TargetSample`]).
pub const TARGET: TopicSpec = edge("target", 0);
/// Slave IK -> tendon allocation ([`crate::sample::JointSample`]).
pub const JOINTS: TopicSpec = edge("joints", 0);
/// Tendon allocation -> CAN egress ([`crate::sample::MotorSample`]).
pub const MOTORS: TopicSpec = edge("motors", 0);
/// CAN egress -> teleop, watchdog, tools ([`crate::sample::FeedbackSample`]).
pub const FEEDBACK: TopicSpec = edge("feedback", 1);
/// Watchdog -> everyone ([`crate::sample::SafetySample`]).
pub const SAFETY: TopicSpec = edge("safety", 1);
/// Operator consoles -> watchdog ([`crate::sample::UserCommand`]); many writers, deep queue so
/// that no command is overwritten before the watchdog reads it.
pub const COMMAND: TopicSpec = TopicSpec {
    name: "command",
    max_publishers: 8,
    max_subscribers: 4,
    history: 0,
    buffer: 64,
    recorder_buffer: 64,
};

/// A sample type's topic: where it is published unless a name is given (the sim buses and the
/// per-process status topics are named per instance).
pub trait OnTopic: crate::sample::Message {
    /// The topic.
    const TOPIC: TopicSpec;
}

macro_rules! on_topic {
    ($($t:ty => $spec:expr),* $(,)?) => {$(
        impl OnTopic for $t {
            const TOPIC: TopicSpec = $spec;
        }
    )*};
}
on_topic!(
    crate::sample::MasterSample => MASTER,
    crate::sample::TargetSample => TARGET,
    crate::sample::JointSample => JOINTS,
    crate::sample::MotorSample => MOTORS,
    crate::sample::FeedbackSample => FEEDBACK,
    crate::sample::SafetySample => SAFETY,
    crate::sample::UserCommand => COMMAND,
    crate::sample::ProcessStatus => STATUS,
    crate::sample::CommandAck => COMMAND_ACK,
    crate::sample::LinkStatus => LINK,
    crate::sample::NetworkStatus => NETWORK,
);

/// Patient side of a two-host run: the console's master samples as they arrived, in this
/// host's clock (`microhand bridge` -> the master stage with `source = "bridge"`, which samples
/// the newest each cycle). Name of a [`MASTER`]-shaped topic.
pub const REMOTE_MASTER: &str = "master-remote";

/// The link's measurements ([`crate::sample::NetworkStatus`]) from the patient side's bridge:
/// the watchdog's scale cap, the consoles' display. The latest is kept for late joiners.
pub const NETWORK: TopicSpec = TopicSpec {
    name: "network",
    max_publishers: 1,
    max_subscribers: MAX_OBSERVERS,
    history: 1,
    buffer: 2,
    recorder_buffer: 16,
};

/// Watchdog -> consoles ([`crate::sample::CommandAck`]): one acknowledgement per command
/// handled. Consumers poll it (a [`Reader`], no wake-up); a deep queue so that a console
/// reading at 20 Hz sees every acknowledgement of a burst.
pub const COMMAND_ACK: TopicSpec = TopicSpec {
    name: "command-ack",
    max_publishers: 1,
    max_subscribers: MAX_OBSERVERS,
    history: 0,
    buffer: 64,
    recorder_buffer: 64,
};
/// Every process's liveness report ([`crate::sample::ProcessStatus`]) under
/// [`status_name`]`(role)`: the latest report is kept for late joiners.
pub const STATUS: TopicSpec = TopicSpec {
    name: "status",
    max_publishers: 1,
    max_subscribers: MAX_OBSERVERS,
    history: 1,
    buffer: 2,
    recorder_buffer: 2,
};

/// A device link's counters ([`crate::sample::LinkStatus`]) under [`link_name`]`(role)`: the
/// latest report is kept for late joiners.
pub const LINK: TopicSpec = TopicSpec {
    name: "link",
    max_publishers: 1,
    max_subscribers: MAX_OBSERVERS,
    history: 1,
    buffer: 2,
    recorder_buffer: 2,
};
/// Link counters of process `role` ([`crate::sample::LinkStatus`]).
pub fn link_name(role: &str) -> String {
    format!("link/{role}")
}

/// Sim CAN bus `bus`, master -> drives ([`crate::sample::CanBatch`]).
pub fn bus_tx_name(bus: usize) -> String {
    format!("bus/{bus}/tx")
}
/// Sim CAN bus `bus`, drives -> master ([`crate::sample::CanBatch`]).
pub fn bus_rx_name(bus: usize) -> String {
    format!("bus/{bus}/rx")
}
/// Spec of a sim bus topic.
pub const fn bus_spec(name: &'static str) -> TopicSpec {
    TopicSpec {
        name,
        max_publishers: 1,
        max_subscribers: 3,
        history: 0,
        buffer: 8,
        recorder_buffer: 32,
    }
}
/// The sim CAN bus topics (named [`bus_tx_name`], [`bus_rx_name`]).
pub const BUS: TopicSpec = bus_spec("bus");
/// Status of process `role` ([`crate::sample::ProcessStatus`]).
pub fn status_name(role: &str) -> String {
    format!("status/{role}")
}

/// Errors of service setup; all are fatal at start (the process exits and the launcher reports it).
#[derive(Debug, thiserror::Error)]
pub enum IpcError {
    /// The service or node name is not valid for iceoryx2.
    #[error("invalid iceoryx2 name {name:?}")]
    InvalidName {
        /// The name.
        name: String,
    },
    /// iceoryx2 refused to create or open something.
    #[error("iceoryx2 {what} {name:?}: {detail}")]
    Iceoryx {
        /// What was being created.
        what: &'static str,
        /// Service or node name.
        name: String,
        /// iceoryx2's error.
        detail: String,
    },
}

fn iox<'a, E: Debug>(what: &'static str, name: &'a str) -> impl FnOnce(E) -> IpcError + 'a {
    move |e| IpcError::Iceoryx {
        what,
        name: name.to_string(),
        detail: format!("{e:?}"),
    }
}

/// Full service name: `<prefix>/<name>`.
pub fn service_name(prefix: &str, name: &str) -> String {
    format!("{prefix}/{name}")
}

/// Creates this process's node, named `<prefix>.<role>`. iceoryx2's own signal handling is off:
/// the process shells install theirs (SIGINT/SIGTERM set a flag their loops check every cycle).
pub fn node(prefix: &str, role: &str) -> Result<Node<Svc>, IpcError> {
    let name = format!("{prefix}.{role}");
    let node_name: NodeName = name
        .as_str()
        .try_into()
        .map_err(|_| IpcError::InvalidName { name: name.clone() })?;
    NodeBuilder::new()
        .name(&node_name)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(iox("node", &name))
}

/// Opens (or creates) the publish-subscribe service `spec` under `prefix`, with `name` overriding
/// `spec.name` when given (per-bus and per-role topics).
pub fn topic<T: ZeroCopySend + Debug + 'static>(
    node: &Node<Svc>,
    prefix: &str,
    spec: &TopicSpec,
    name: Option<&str>,
) -> Result<Topic<T>, IpcError> {
    let full = service_name(prefix, name.unwrap_or(spec.name));
    let sname: ServiceName = full
        .as_str()
        .try_into()
        .map_err(|_| IpcError::InvalidName { name: full.clone() })?;
    node.service_builder(&sname)
        .publish_subscribe::<T>()
        .max_publishers(spec.max_publishers)
        .max_subscribers(spec.max_subscribers)
        .history_size(spec.history)
        .subscriber_max_buffer_size(spec.buffer.max(spec.recorder_buffer))
        .enable_safe_overflow(true)
        .max_nodes(24)
        .open_or_create()
        .map_err(iox("publish-subscribe service", &full))
}

/// Opens (or creates) the event service paired with a topic.
pub fn event(node: &Node<Svc>, prefix: &str, name: &str) -> Result<Event, IpcError> {
    let full = service_name(prefix, name);
    let sname: ServiceName = full
        .as_str()
        .try_into()
        .map_err(|_| IpcError::InvalidName { name: full.clone() })?;
    node.service_builder(&sname)
        .event()
        .max_notifiers(8)
        .max_listeners(8)
        .max_nodes(24)
        .notifier_dead_event(EVENT_NOTIFIER_DEAD)
        .open_or_create()
        .map_err(iox("event service", &full))
}

/// A publisher with its wake-up notifier.
pub struct Outlet<T: ZeroCopySend + Debug + 'static> {
    publisher: iceoryx2::port::publisher::Publisher<Svc, T, ()>,
    notifier: iceoryx2::port::notifier::Notifier<Svc>,
    _topic: Topic<T>,
    _event: Event,
}

impl<T: ZeroCopySend + Debug + Copy + 'static> Outlet<T> {
    /// Opens the topic and its event and creates the ports.
    pub fn open(
        node: &Node<Svc>,
        prefix: &str,
        spec: &TopicSpec,
        name: Option<&str>,
    ) -> Result<Self, IpcError> {
        let n = name.unwrap_or(spec.name);
        let topic = topic::<T>(node, prefix, spec, name)?;
        let ev = event(node, prefix, n)?;
        let publisher = topic
            .publisher_builder()
            .max_loaned_samples(2)
            .create()
            .map_err(iox("publisher", n))?;
        let notifier = ev
            .notifier_builder()
            .default_event_id(EVENT_SAMPLE)
            .create()
            .map_err(iox("notifier", n))?;
        Ok(Self {
            publisher,
            notifier,
            _topic: topic,
            _event: ev,
        })
    }

    /// Publishes `value` (copied once into shared memory) and wakes the listeners.
    pub fn send(&self, value: T) -> Result<(), IpcError> {
        self.publish(value)?;
        self.notify()
    }

    /// Publishes `value` without waking anyone: the sample is visible to a polling subscriber at
    /// once; call [`Outlet::notify`] afterwards for the listeners (e.g. after the cycle's
    /// timestamp, so that the wake-ups are off the measured path).
    pub fn publish(&self, value: T) -> Result<(), IpcError> {
        self.publisher
            .send_copy(value)
            .map_err(iox("send", "sample"))?;
        Ok(())
    }

    /// Wakes the listeners of this topic (after one or more [`Outlet::publish`]).
    pub fn notify(&self) -> Result<(), IpcError> {
        self.notifier.notify().map_err(iox("notify", "sample"))?;
        Ok(())
    }
}

/// A subscriber with its wake-up listener.
pub struct Inlet<T: ZeroCopySend + Debug + 'static> {
    subscriber: iceoryx2::port::subscriber::Subscriber<Svc, T, ()>,
    listener: iceoryx2::port::listener::Listener<Svc>,
    _topic: Topic<T>,
    _event: Event,
}

impl<T: ZeroCopySend + Debug + Copy + 'static> Inlet<T> {
    /// Opens the topic and its event and creates the ports.
    pub fn open(
        node: &Node<Svc>,
        prefix: &str,
        spec: &TopicSpec,
        name: Option<&str>,
    ) -> Result<Self, IpcError> {
        let n = name.unwrap_or(spec.name);
        let topic = topic::<T>(node, prefix, spec, name)?;
        let ev = event(node, prefix, n)?;
        let subscriber = topic
            .subscriber_builder()
            .buffer_size(spec.buffer)
            .create()
            .map_err(iox("subscriber", n))?;
        let listener = ev.listener_builder().create().map_err(iox("listener", n))?;
        Ok(Self {
            subscriber,
            listener,
            _topic: topic,
            _event: ev,
        })
    }

    /// The next queued sample, oldest first.
    pub fn receive(&self) -> Result<Option<T>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Ok(Some(*s)),
            Ok(None) => Ok(None),
            Err(e) => Err(iox("receive", "sample")(e)),
        }
    }

    /// Whether a sample is queued (no copy, no syscall: a look at the shared-memory queue).
    pub fn has_samples(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }

    /// Drains the queue and returns the newest sample and how many were dropped before it.
    pub fn latest(&self) -> Result<(Option<T>, u32), IpcError> {
        let mut last = None;
        let mut skipped = 0u32;
        while let Some(v) = self.receive()? {
            if last.is_some() {
                skipped = skipped.saturating_add(1);
            }
            last = Some(v);
        }
        Ok((last, skipped))
    }

    /// Consumes pending wake-ups without blocking; returns true when a notifier died.
    pub fn clear_events(&self) -> bool {
        let mut dead = false;
        let _ = self.listener.try_wait(|e| {
            if e.id == EVENT_NOTIFIER_DEAD {
                dead = true;
            }
        });
        dead
    }

    /// Blocks up to `timeout` for a wake-up (then consumes all pending ones). Returns true when
    /// woken, false on timeout or signal.
    ///
    /// Why not `Listener::timed_wait`: it sets `SO_RCVTIMEO`, whose resolution is the kernel tick
    /// (4 ms at HZ = 250), far too coarse for a 1 ms cycle. `ppoll` on the listener's descriptor
    /// uses high-resolution timers.
    pub fn wait(&self, timeout: core::time::Duration) -> bool {
        // SAFETY: the descriptor is owned by the listener, which outlives this call; we only poll it.
        let fd = unsafe { self.listener.file_descriptor().native_handle() };
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ts = libc::timespec {
            tv_sec: timeout.as_secs() as libc::time_t,
            tv_nsec: timeout.subsec_nanos() as libc::c_long,
        };
        // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
        let n = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
        if n > 0 {
            let _ = self.listener.try_wait(|_| {});
            true
        } else {
            false
        }
    }

    /// The wake-up listener (for attaching to a WaitSet).
    pub fn listener(&self) -> &iceoryx2::port::listener::Listener<Svc> {
        &self.listener
    }
}

/// A subscriber without a wake-up listener: for inputs a process only samples (the latest
/// safety state, drive feedback) and never waits on. Having no listener, it costs the producer no
/// notification (each listener of an event is one datagram per `notify`).
pub struct Reader<T: ZeroCopySend + Debug + 'static> {
    subscriber: iceoryx2::port::subscriber::Subscriber<Svc, T, ()>,
    _topic: Topic<T>,
}

impl<T: ZeroCopySend + Debug + Copy + 'static> Reader<T> {
    /// Opens the topic and creates the subscriber.
    pub fn open(
        node: &Node<Svc>,
        prefix: &str,
        spec: &TopicSpec,
        name: Option<&str>,
    ) -> Result<Self, IpcError> {
        Self::open_with(node, prefix, spec, name, spec.buffer)
    }

    /// Opens the topic with the flight recorder's deep queue ([`TopicSpec::recorder_buffer`]).
    pub fn open_recorder(
        node: &Node<Svc>,
        prefix: &str,
        spec: &TopicSpec,
        name: Option<&str>,
    ) -> Result<Self, IpcError> {
        Self::open_with(node, prefix, spec, name, spec.recorder_buffer)
    }

    fn open_with(
        node: &Node<Svc>,
        prefix: &str,
        spec: &TopicSpec,
        name: Option<&str>,
        buffer: usize,
    ) -> Result<Self, IpcError> {
        let n = name.unwrap_or(spec.name);
        let topic = topic::<T>(node, prefix, spec, name)?;
        let subscriber = topic
            .subscriber_builder()
            .buffer_size(buffer)
            .create()
            .map_err(iox("subscriber", n))?;
        Ok(Self {
            subscriber,
            _topic: topic,
        })
    }

    /// The next queued sample, oldest first.
    pub fn receive(&self) -> Result<Option<T>, IpcError> {
        match self.subscriber.receive() {
            Ok(Some(s)) => Ok(Some(*s)),
            Ok(None) => Ok(None),
            Err(e) => Err(iox("receive", "sample")(e)),
        }
    }

    /// Drains the queue and returns the newest sample and how many were dropped before it.
    pub fn latest(&self) -> Result<(Option<T>, u32), IpcError> {
        let mut last = None;
        let mut skipped = 0u32;
        while let Some(v) = self.receive()? {
            if last.is_some() {
                skipped = skipped.saturating_add(1);
            }
            last = Some(v);
        }
        Ok((last, skipped))
    }

    /// Whether a sample is queued (no copy, no syscall).
    pub fn has_samples(&self) -> bool {
        self.subscriber.has_samples().unwrap_or(false)
    }
}

/// Removes the resources of dead nodes whose name starts with `<prefix>.` (left by a killed run).
/// Returns how many dead nodes were cleaned.
pub fn remove_stale(prefix: &str) -> usize {
    let mut cleaned = 0usize;
    let want = format!("{prefix}.");
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Dead(view) = state {
            let ours = view
                .details()
                .as_ref()
                .map(|d| d.name().as_str().starts_with(&want))
                .unwrap_or(true);
            if ours && view.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// Every node of this prefix: (name, alive).
pub fn list_nodes(prefix: &str) -> Vec<(String, bool)> {
    let mut out = Vec::new();
    let want = format!("{prefix}.");
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        let (details, alive) = match &state {
            NodeState::Alive(v) => (v.details().clone(), true),
            NodeState::Dead(v) => (v.details().clone(), false),
            _ => (None, false),
        };
        if let Some(d) = details {
            let name = d.name().as_str().to_string();
            if name.starts_with(&want) {
                out.push((name, alive));
            }
        }
        CallbackProgression::Continue
    });
    out
}

/// Every alive node of this prefix: (name, process id).
pub fn alive_nodes(prefix: &str) -> Vec<(String, u32)> {
    let mut out = Vec::new();
    let want = format!("{prefix}.");
    let _ = Node::<Svc>::list(Config::global_config(), |state| {
        if let NodeState::Alive(v) = &state {
            if let Some(d) = v.details() {
                let name = d.name().as_str().to_string();
                if name.starts_with(&want) {
                    let pid = v
                        .id()
                        .pid::<Svc>()
                        .ok()
                        .and_then(|p| u32::try_from(p.value()).ok())
                        .unwrap_or(0);
                    out.push((name, pid));
                }
            }
        }
        CallbackProgression::Continue
    });
    out
}

/// Names of every service under this prefix that still exists (for leak checks in tests).
pub fn list_services(prefix: &str) -> Vec<String> {
    use iceoryx2::service::Service as _;
    let mut out = Vec::new();
    let want = format!("{prefix}/");
    let _ = Svc::list(Config::global_config(), |s| {
        let n = s.static_details.name().as_str();
        if n.starts_with(&want) {
            out.push(n.to_string());
        }
        CallbackProgression::Continue
    });
    out
}
