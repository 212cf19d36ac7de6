//! `microhand bridge`: one process on each side of a two-host run, moving samples between this
//! host's shared memory (iceoryx2) and the network (zenoh, the engine ROS 2's rmw_zenoh uses).
//!
//! * **Console side** (`network.role = "console"`): connects to `network.peer_endpoint`; sends
//!   every master sample (as the console's master stage publishes it) and every operator
//!   command (`microhand cmd`, `microhand console`) to the patient side; answers the patient's
//!   delay probes; publishes here what comes back: the safety state, the drives' feedback, the
//!   instruments' targets and the slave's joints (for the console's display and a recorder on
//!   this host), the commands' acknowledgements and the link report, their times converted
//!   into this clock.
//! * **Patient side** (`network.role = "patient"`): listens on `network.listen_endpoint`;
//!   probes the link every `network.probe_period_ms`; publishes the console's master samples
//!   that are young enough on [`ipc::REMOTE_MASTER`] (for the master stage, `source =
//!   "bridge"`, which samples the newest each cycle on this host's clock) and its commands on
//!   the command topic (for the watchdog); sends back every millisecond the newest safety state
//!   and every feedback, target and joint sample since the last time, every acknowledgement,
//!   and its [`NetworkStatus`] with the motion-scale cap,
//!   computed for the measured delays on a worker thread (`microhand stability`'s analysis
//!   takes milliseconds).
//!
//! What a frame means is decided by [`microhand_bridge::session`] (pure, tested there); this
//! crate only moves bytes. zenoh runs its own threads; the bridge loop is one thread at normal
//! priority: its stalls only add to a sample's age, which the patient side measures.
//!
//! The two directions are two zenoh keys, `<session_key>/c2p` and `<session_key>/p2c`,
//! published express (no batching), at real-time priority, dropping rather than blocking when
//! congested; scouting is off (the peer is named, nothing else on the network is joined).
//!
//! ```no_run
//! let cfg = microhand_types::config::Config::default_description()?;
//! let stop = std::sync::atomic::AtomicBool::new(false);
//! // One host (role local) has no bridge:
//! assert!(microhand_bridge_zenoh::run(&cfg, &stop, || {}).is_err());
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use iceoryx2::prelude::ZeroCopySend;
use microhand_bridge::session::{ConsoleSession, FromConsole, FromPatient, PatientSession, Unused};
use microhand_bridge::wire::{self, MAX_FRAME};
use microhand_types::config::{Config, NetworkRole};
use microhand_types::ipc::{self, Inlet, Outlet, Reader};
use microhand_types::sample::{
    CommandAck, FeedbackSample, JointSample, MasterSample, NetworkStatus, SafetySample,
    TargetSample, UserCommand,
};
use microhand_types::time::monotonic_ns;
use serde::Serialize;
use std::fmt::Debug;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Duration;
use zenoh::Wait;
use zenoh::qos::{CongestionControl, Priority};

/// Frames queued between zenoh's receive threads and the bridge loop; more are dropped (and
/// counted by the sessions as missing).
pub const RX_QUEUE: usize = 4096;
/// The patient side sends the newest safety state and the chain's samples this often, ns.
pub const FORWARD_PERIOD_NS: u64 = 1_000_000;

/// Why a bridge cannot run. Reaction: the process exits non-zero before it is ready (the
/// launcher reports it and does not start the run).
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// `network.role = "local"`: one host needs no bridge.
    #[error("network.role is local: one host runs without a bridge")]
    Local,
    /// zenoh refused the configuration or could not open the session, the publisher or the
    /// subscriber.
    #[error("zenoh {what}: {detail}")]
    Zenoh {
        /// What failed.
        what: &'static str,
        /// zenoh's message.
        detail: String,
    },
    /// A shared-memory port could not be opened.
    #[error(transparent)]
    Ipc(#[from] ipc::IpcError),
}

fn zerr<E: std::fmt::Display>(what: &'static str) -> impl FnOnce(E) -> BridgeError {
    move |e| BridgeError::Zenoh {
        what,
        detail: e.to_string(),
    }
}

/// What a bridge did, for its report at exit.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Report {
    /// Frames sent.
    pub sent: u64,
    /// Frames zenoh refused to send (congestion, no session).
    pub send_failed: u64,
    /// Frames received.
    pub received: u64,
    /// Frames received but not used (refused, too old, out of order).
    pub unused: u64,
    /// Frames dropped because the bridge loop's queue was full.
    pub rx_overflow: u64,
    /// Console side: sample frames from the patient side that never came (sequence gaps).
    pub missing: u64,
    /// The patient side's last link report (default on the console side).
    pub network: NetworkStatus,
}

/// The zenoh configuration of this side: a peer with the configured endpoint, no scouting.
fn zenoh_config(cfg: &Config) -> Result<zenoh::Config, BridgeError> {
    let n = &cfg.network;
    let mut z = zenoh::Config::default();
    let json = |v: &[&str]| {
        format!(
            "[{}]",
            v.iter()
                .map(|e| format!("\"{e}\""))
                .collect::<Vec<_>>()
                .join(",")
        )
    };
    let (listen, connect) = match n.role {
        NetworkRole::Patient => (json(&[&n.listen_endpoint]), json(&[])),
        _ => (json(&[]), json(&[&n.peer_endpoint])),
    };
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("listen/endpoints", listen),
        ("connect/endpoints", connect),
        // The console starts before or after the patient side: keep trying, never give up.
        ("connect/exit_on_failure", "false".to_string()),
        ("connect/timeout_ms", "-1".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        z.insert_json5(k, &v).map_err(zerr("configuration"))?;
    }
    Ok(z)
}

/// A received frame: its arrival time here (stamped on zenoh's thread) and its bytes.
type Frame = (u64, Vec<u8>);

struct Zenoh {
    // Kept for the subscriber's and the publisher's lifetime.
    _session: zenoh::Session,
    _sub: zenoh::pubsub::Subscriber<()>,
    publisher: zenoh::pubsub::Publisher<'static>,
    rx: mpsc::Receiver<Frame>,
    overflow: std::sync::Arc<std::sync::atomic::AtomicU64>,
}

fn open_zenoh(cfg: &Config, rx_key: String, tx_key: String) -> Result<Zenoh, BridgeError> {
    let session = zenoh::open(zenoh_config(cfg)?)
        .wait()
        .map_err(zerr("session"))?;
    let (tx, rx) = mpsc::sync_channel::<Frame>(RX_QUEUE);
    let overflow = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    let ov = std::sync::Arc::clone(&overflow);
    let sub = session
        .declare_subscriber(rx_key)
        .callback(move |s| {
            let t = monotonic_ns();
            if tx
                .try_send((t, s.payload().to_bytes().into_owned()))
                .is_err()
            {
                ov.fetch_add(1, Ordering::Relaxed);
            }
        })
        .wait()
        .map_err(zerr("subscriber"))?;
    let publisher = session
        .declare_publisher(tx_key)
        .congestion_control(CongestionControl::Drop)
        .priority(Priority::RealTime)
        .express(true)
        .wait()
        .map_err(zerr("publisher"))?;
    Ok(Zenoh {
        _session: session,
        _sub: sub,
        publisher,
        rx,
        overflow,
    })
}

impl Zenoh {
    fn put(&self, bytes: &[u8], r: &mut Report) {
        match self.publisher.put(bytes.to_vec()).wait() {
            Ok(()) => r.sent += 1,
            Err(e) => {
                r.send_failed += 1;
                if r.send_failed.is_power_of_two() {
                    tracing::warn!(error = %e, failed = r.send_failed, "zenoh send failed");
                }
            }
        }
    }
}

/// Runs this host's side until `stop` is set; `ready` is called once the ports are open.
pub fn run(cfg: &Config, stop: &AtomicBool, ready: impl FnOnce()) -> Result<Report, BridgeError> {
    let key = &cfg.network.session_key;
    match cfg.network.role {
        NetworkRole::Local => Err(BridgeError::Local),
        NetworkRole::Console => {
            let z = open_zenoh(cfg, format!("{key}/p2c"), format!("{key}/c2p"))?;
            console(cfg, &z, stop, ready)
        }
        NetworkRole::Patient => {
            let z = open_zenoh(cfg, format!("{key}/c2p"), format!("{key}/p2c"))?;
            patient(cfg, &z, stop, ready)
        }
    }
}

fn log_unused(e: &Unused, count: u64) {
    // Every refusal is counted; the log shows the first and then every power of two.
    if count.is_power_of_two() {
        tracing::warn!(error = %e, count, "bridge frame not used");
    }
}

fn console(
    cfg: &Config,
    z: &Zenoh,
    stop: &AtomicBool,
    ready: impl FnOnce(),
) -> Result<Report, BridgeError> {
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "bridge")?;
    let master = Inlet::<MasterSample>::open(&node, prefix, &ipc::MASTER, None)?;
    let commands = Reader::<UserCommand>::open(&node, prefix, &ipc::COMMAND, None)?;
    let safety = Outlet::<SafetySample>::open(&node, prefix, &ipc::SAFETY, None)?;
    let feedback = Outlet::<FeedbackSample>::open(&node, prefix, &ipc::FEEDBACK, None)?;
    let targets = Outlet::<TargetSample>::open(&node, prefix, &ipc::TARGET, None)?;
    let joints = Outlet::<JointSample>::open(&node, prefix, &ipc::JOINTS, None)?;
    let acks = Outlet::<CommandAck>::open(&node, prefix, &ipc::COMMAND_ACK, None)?;
    let network = Outlet::<NetworkStatus>::open(&node, prefix, &ipc::NETWORK, None)?;
    let mut s = ConsoleSession::new();
    let mut r = Report::default();
    let mut buf = Box::new([0u8; MAX_FRAME]);
    tracing::info!(peer = %cfg.network.peer_endpoint, key = %cfg.network.session_key, "bridge (console side) running");
    ready();
    while !stop.load(Ordering::Relaxed) {
        // Woken by the master's sample (1 kHz); the frames from the patient side wait at most
        // a millisecond (an echo's own wait is subtracted from the round trip: t3 - t2).
        master.wait(Duration::from_millis(1));
        while let Some(m) = master.receive()? {
            match s.encode(&m, monotonic_ns(), &mut buf) {
                Ok(n) => z.put(&buf[..n], &mut r),
                Err(e) => tracing::error!(error = %e, "master sample not encodable"),
            }
        }
        while let Some(c) = commands.receive()? {
            match s.encode(&c, monotonic_ns(), &mut buf) {
                Ok(n) => z.put(&buf[..n], &mut r),
                Err(e) => tracing::error!(error = %e, "command not encodable"),
            }
        }
        while let Ok((t, bytes)) = z.rx.try_recv() {
            r.received += 1;
            let out = match s.on_frame(&bytes, t) {
                Ok(FromPatient::Probe { seq, t1_ns }) => {
                    let n = wire::encode_echo(seq, t1_ns, t, monotonic_ns(), &mut buf);
                    z.put(&buf[..n], &mut r);
                    Ok(())
                }
                Ok(FromPatient::Safety(x)) => safety.send(x),
                Ok(FromPatient::Feedback(x)) => feedback.send(x),
                Ok(FromPatient::Target(x)) => targets.send(x),
                Ok(FromPatient::Joints(x)) => joints.send(x),
                Ok(FromPatient::Ack(x)) => acks.send(x),
                Ok(FromPatient::Network(x)) => {
                    r.network = x;
                    network.send(x)
                }
                Err(e) => {
                    r.unused += 1;
                    log_unused(&e, r.unused);
                    Ok(())
                }
            };
            if let Err(e) = out {
                tracing::error!(error = %e, "publish failed");
            }
        }
    }
    r.rx_overflow = z.overflow.load(Ordering::Relaxed);
    r.missing = s.missing();
    Ok(r)
}

/// The largest stable motion scale for symmetric delays T1 = T2 = k ms, computed off the
/// bridge loop (each is a bisection over Llewellyn verdicts, milliseconds): every k up to
/// `network.max_sample_age_ms` at start, in ascending order, and any other on request. A delay
/// whose cap is not computed yet has none (0): the watchdog holds until it is, so the cap in
/// force always belongs to the delay measured now, never to an older, shorter one.
struct CapTable {
    caps: std::sync::Arc<std::sync::Mutex<std::collections::BTreeMap<u64, f64>>>,
    request: mpsc::Sender<u64>,
}

impl CapTable {
    fn start(cfg: &Config) -> Self {
        let caps = std::sync::Arc::new(std::sync::Mutex::new(std::collections::BTreeMap::new()));
        let (request, requests) = mpsc::channel::<u64>();
        let (table, base) = (std::sync::Arc::clone(&caps), cfg.stability);
        let eager = u64::from(cfg.network.max_sample_age_ms);
        let spawned = std::thread::Builder::new()
            .name("mh-bridge-cap".into())
            .spawn(move || {
                let compute = |k: u64| {
                    let mut st = base;
                    st.delay_master_to_slave_s = k as f64 * 1e-3;
                    st.delay_slave_to_master_s = k as f64 * 1e-3;
                    microhand_teleop::stability::max_stable_scale(&st)
                };
                let known = |k: u64| table.lock().map_or(true, |t| t.contains_key(&k));
                let mut next = 1u64;
                loop {
                    // A requested delay first, then the next of the eager range.
                    let k = match requests.try_recv() {
                        Ok(k) => k,
                        Err(mpsc::TryRecvError::Disconnected) => break,
                        Err(mpsc::TryRecvError::Empty) => {
                            while next <= eager && known(next) {
                                next += 1;
                            }
                            if next <= eager {
                                next
                            } else {
                                match requests.recv() {
                                    Ok(k) => k,
                                    Err(_) => break,
                                }
                            }
                        }
                    };
                    if known(k) {
                        continue;
                    }
                    let cap = compute(k);
                    if let Ok(mut t) = table.lock() {
                        t.insert(k, cap);
                    }
                }
            });
        if let Err(e) = spawned {
            tracing::error!(error = %e, "no scale-cap worker: motion stays held");
        }
        Self { caps, request }
    }

    /// The cap for T1 = T2 = `k_ms`, or None (requested) when it is not computed yet.
    fn get(&self, k_ms: u64) -> Option<f64> {
        let c = self.caps.lock().ok()?.get(&k_ms).copied();
        if c.is_none() {
            let _ = self.request.send(k_ms);
        }
        c
    }
}

/// Encodes `x` for the console and sends it. A sample that cannot be encoded (larger than a
/// frame: the wire's tests rule it out for every bridged type) is logged and not sent.
fn to_console<T: ZeroCopySend + Serialize>(
    x: &T,
    s: &mut PatientSession,
    z: &Zenoh,
    now: u64,
    buf: &mut [u8; MAX_FRAME],
    r: &mut Report,
) {
    match s.encode(x, now, buf) {
        Ok(n) => z.put(&buf[..n], r),
        Err(e) => tracing::error!(error = %e, "sample not encodable: not sent"),
    }
}

/// Sends every sample queued on `reader` to the console ([`to_console`]).
fn all_to_console<T: ZeroCopySend + Serialize + Debug + Copy + 'static>(
    reader: &Reader<T>,
    s: &mut PatientSession,
    z: &Zenoh,
    now: u64,
    buf: &mut [u8; MAX_FRAME],
    r: &mut Report,
) -> Result<(), BridgeError> {
    while let Some(x) = reader.receive()? {
        to_console(&x, s, z, now, buf, r);
    }
    Ok(())
}

fn patient(
    cfg: &Config,
    z: &Zenoh,
    stop: &AtomicBool,
    ready: impl FnOnce(),
) -> Result<Report, BridgeError> {
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "bridge")?;
    let remote =
        Outlet::<MasterSample>::open(&node, prefix, &ipc::MASTER, Some(ipc::REMOTE_MASTER))?;
    let commands = Outlet::<UserCommand>::open(&node, prefix, &ipc::COMMAND, None)?;
    let network = Outlet::<NetworkStatus>::open(&node, prefix, &ipc::NETWORK, None)?;
    let safety = Reader::<SafetySample>::open(&node, prefix, &ipc::SAFETY, None)?;
    let feedback = Reader::<FeedbackSample>::open(&node, prefix, &ipc::FEEDBACK, None)?;
    let targets = Reader::<TargetSample>::open(&node, prefix, &ipc::TARGET, None)?;
    let joints = Reader::<JointSample>::open(&node, prefix, &ipc::JOINTS, None)?;
    let acks = Reader::<CommandAck>::open(&node, prefix, &ipc::COMMAND_ACK, None)?;
    let caps = CapTable::start(cfg);
    let mut s = PatientSession::new(&cfg.network);
    let mut r = Report::default();
    let mut buf = Box::new([0u8; MAX_FRAME]);
    let probe_ns = u64::from(cfg.network.probe_period_ms) * 1_000_000;
    let mut next_probe = monotonic_ns();
    let mut next_forward = next_probe;
    let mut capped: Option<(u64, f64)> = None;
    tracing::info!(listen = %cfg.network.listen_endpoint, key = %cfg.network.session_key, "bridge (patient side) running");
    ready();
    while !stop.load(Ordering::Relaxed) {
        let now = monotonic_ns();
        let wait = next_probe
            .min(next_forward)
            .saturating_sub(now)
            .min(1_000_000);
        let first = z.rx.recv_timeout(Duration::from_nanos(wait)).ok();
        for (t, bytes) in first
            .into_iter()
            .chain(std::iter::from_fn(|| z.rx.try_recv().ok()))
        {
            r.received += 1;
            let out = match s.on_frame(&bytes, t) {
                Ok(FromConsole::Master(m)) => remote.publish(m),
                Ok(FromConsole::Command(c)) => commands.send(c),
                Ok(FromConsole::Echo) => Ok(()),
                Err(e) => {
                    r.unused += 1;
                    log_unused(&e, r.unused);
                    Ok(())
                }
            };
            if let Err(e) = out {
                tracing::error!(error = %e, "publish failed");
            }
        }
        let now = monotonic_ns();
        if now >= next_forward {
            next_forward = next_forward.saturating_add(FORWARD_PERIOD_NS).max(now);
            if let (Some(x), _) = safety.latest()? {
                to_console(&x, &mut s, z, now, &mut buf, &mut r);
            }
            // Every cycle's sample of the chain (none skipped: a recorder on the console host
            // sees the patient's whole run); the watchdog's 4 kHz state, the newest only.
            all_to_console(&feedback, &mut s, z, now, &mut buf, &mut r)?;
            all_to_console(&targets, &mut s, z, now, &mut buf, &mut r)?;
            all_to_console(&joints, &mut s, z, now, &mut buf, &mut r)?;
            all_to_console(&acks, &mut s, z, now, &mut buf, &mut r)?;
        }
        if now >= next_probe {
            next_probe = next_probe.saturating_add(probe_ns).max(now);
            let n = s.probe(monotonic_ns(), &mut buf);
            z.put(&buf[..n], &mut r);
            if let Some((t1, t2)) = s.delays_for_cap() {
                let k = (t1 * 1e3).round() as u64;
                let cap = caps.get(k).unwrap_or(0.0);
                s.set_cap(t1, t2, cap);
                if capped.is_none_or(|c| c != (k, cap)) && cap > 0.0 {
                    tracing::info!(
                        t1_ms = k,
                        t2_ms = k,
                        max_stable_scale = cap,
                        "motion scale capped for the link's measured delays"
                    );
                }
                capped = Some((k, cap));
            }
            let st = s.status(now);
            r.network = st;
            if let Err(e) = network.send(st) {
                tracing::error!(error = %e, "publish failed");
            }
            to_console(&st, &mut s, z, now, &mut buf, &mut r);
        }
    }
    r.rx_overflow = z.overflow.load(Ordering::Relaxed);
    Ok(r)
}
