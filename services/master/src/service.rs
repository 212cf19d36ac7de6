//! The master acquisition process's stage: paced by the runtime on absolute deadlines (one tick
//! per cycle), it reads the configured source and runs [`Acquisition::step`].
//!
//! The script and replay time of a tick is its cycle index times the period (the ticks are on an
//! absolute grid), not the clock at which the process happened to wake: the same script gives
//! the same samples on every run and every transport. UDP datagrams are read by the stage's
//! [`MasterIo`] (at most [`MAX_DATAGRAMS`] per tick, a bounded cost whatever arrives) into
//! [`Datagrams`]; decoding and the sequence check are the stage's, pure.

use crate::{Acquisition, ArmInput, Reading, datagram, replay::Replay, synthetic::Script};
use microhand_runtime::{Io, IoError, Outlet, Pacing, Published, Role, Stage, Topic, Transport};
use microhand_types::config::{Config, MasterSource};
use microhand_types::sample::{ARMS, MasterSample, stage};

/// Most datagrams taken per tick (two arms, several readings each); the rest wait in the
/// socket (or are dropped by the kernel when it is full).
pub const MAX_DATAGRAMS: usize = 32;
/// Room for one datagram and a byte more (a longer datagram shows as too long).
const SLOT: usize = datagram::LEN + 1;

/// The datagrams received since the last tick (the master's side input).
#[derive(Debug, Clone, Copy)]
pub struct Datagrams {
    buf: [[u8; SLOT]; MAX_DATAGRAMS],
    len: [usize; MAX_DATAGRAMS],
    n: usize,
}

impl Default for Datagrams {
    fn default() -> Self {
        Self {
            buf: [[0; SLOT]; MAX_DATAGRAMS],
            len: [0; MAX_DATAGRAMS],
            n: 0,
        }
    }
}

impl Datagrams {
    /// The datagrams, in arrival order.
    pub fn iter(&self) -> impl Iterator<Item = &[u8]> {
        self.buf[..self.n]
            .iter()
            .zip(&self.len[..self.n])
            .map(|(b, l)| &b[..*l])
    }

    /// Adds one (false when full).
    pub fn push(&mut self, bytes: &[u8]) -> bool {
        if self.n >= MAX_DATAGRAMS {
            return false;
        }
        let l = bytes.len().min(SLOT);
        self.buf[self.n][..l].copy_from_slice(&bytes[..l]);
        self.len[self.n] = l;
        self.n += 1;
        true
    }

    /// Empties the buffer.
    pub fn clear(&mut self) {
        self.n = 0;
    }

    /// Number of datagrams.
    pub fn len(&self) -> usize {
        self.n
    }

    /// No datagram.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
}

/// Where the master readings come from.
#[derive(Debug)]
pub enum Source {
    /// A built-in script.
    Synthetic(Script),
    /// A recorded file.
    Replay(Replay),
    /// Datagrams of a master device's driver.
    Udp {
        /// Per-arm sequence check.
        seq: datagram::SequenceCheck,
        /// Last valid datagram per arm, ns.
        last_rx_ns: [u64; ARMS],
        /// Silence after which an arm is stale, ns.
        stale_ns: u64,
    },
}

/// The master acquisition process's stage.
pub struct MasterService {
    /// The pure acquisition.
    pub acq: Acquisition,
    source: Source,
    udp_bind: String,
    period_ns: u64,
    first_tick_ns: Option<u64>,
    tick_ns: u64,
    logged_err: [u32; ARMS],
    rejected_now: u32,
    last_rejection: Option<datagram::DatagramError>,
    rejections: u64,
}

/// Why the master stage cannot be built. Reaction: the process does not start.
#[derive(Debug, thiserror::Error)]
pub enum MasterServiceError {
    /// `master_acquisition.synthetic_script` names no script.
    #[error("unknown synthetic script {0:?} (known: {known:?})", known = crate::synthetic::NAMES)]
    UnknownScript(String),
    /// The replay file could not be loaded.
    #[error(transparent)]
    Replay(#[from] crate::replay::ReplayError),
}

impl MasterService {
    /// The stage with the configured source (a replay file is loaded now).
    pub fn new(cfg: &Config) -> Result<Self, MasterServiceError> {
        let ma = &cfg.master_acquisition;
        let source = match ma.source {
            MasterSource::Synthetic => {
                Source::Synthetic(Script::by_name(&ma.synthetic_script).ok_or_else(|| {
                    MasterServiceError::UnknownScript(ma.synthetic_script.clone())
                })?)
            }
            MasterSource::Replay => {
                Source::Replay(Replay::load(std::path::Path::new(&ma.replay_file))?)
            }
            MasterSource::Udp => Source::Udp {
                seq: datagram::SequenceCheck::default(),
                last_rx_ns: [0; ARMS],
                stale_ns: u64::from(ma.stale_timeout_us) * 1000,
            },
        };
        Ok(Self {
            acq: Acquisition::new(cfg),
            source,
            udp_bind: ma.udp_bind.clone(),
            period_ns: cfg.cycle_ns(),
            first_tick_ns: None,
            tick_ns: 0,
            logged_err: [0; ARMS],
            rejected_now: 0,
            last_rejection: None,
            rejections: 0,
        })
    }

    /// The time of the current tick in the script or the replay, s: its cycle index times the
    /// period.
    fn script_time_s(&self) -> f64 {
        let first = self.first_tick_ns.unwrap_or(self.tick_ns);
        let k = (self.tick_ns.saturating_sub(first) + self.period_ns / 2) / self.period_ns.max(1);
        k as f64 * self.period_ns as f64 * 1e-9
    }
}

impl Stage for MasterService {
    type Input = ();
    type Side = Datagrams;
    type Output = MasterSample;
    type Io<T: Transport> = MasterIo<T>;

    fn role(&self) -> Role {
        Role::Master
    }

    fn pacing(&self) -> Pacing {
        Pacing::Clock {
            period_ns: self.period_ns,
        }
    }

    fn input_topic(&self) -> Option<Topic> {
        None
    }

    fn woke(&mut self, scheduled_ns: u64, now_ns: u64) {
        if self.first_tick_ns.is_none() {
            self.first_tick_ns = Some(scheduled_ns);
            // Cycle index since boot: above any number a previous (killed) master published.
            self.acq
                .start_sequence_after(now_ns / self.period_ns.max(1));
        }
        self.tick_ns = scheduled_ns;
    }

    fn step(&mut self, _input: Option<&()>, side: &Datagrams, now_ns: u64, out: &mut MasterSample) {
        let t_s = self.script_time_s();
        let mut inputs = [ArmInput::NoNews; ARMS];
        self.rejected_now = 0;
        match &mut self.source {
            Source::Synthetic(s) => {
                for (arm, input) in inputs.iter_mut().enumerate() {
                    *input = ArmInput::Reading(s.sample(arm, t_s));
                }
            }
            Source::Replay(r) => {
                for (arm, input) in inputs.iter_mut().enumerate() {
                    *input = match r.reading(arm, t_s) {
                        Some(x) => ArmInput::Reading(x),
                        None => ArmInput::Stale,
                    };
                }
            }
            Source::Udp {
                seq,
                last_rx_ns,
                stale_ns,
            } => {
                for bytes in side.iter() {
                    match datagram::decode(bytes).and_then(|d| seq.accept(&d).map(|_| d)) {
                        Ok(d) => {
                            last_rx_ns[d.arm] = now_ns;
                            inputs[d.arm] = ArmInput::Reading(Reading {
                                q_rad: d.q_rad,
                                grip_rad: d.grip_rad,
                                clutch: d.clutch,
                            });
                        }
                        Err(e) => {
                            self.rejected_now += 1;
                            self.rejections += 1;
                            self.last_rejection = Some(e);
                            // Which arm is unknown for a malformed datagram: hold both.
                            for i in inputs.iter_mut() {
                                *i = ArmInput::Rejected(e.code());
                            }
                        }
                    }
                }
                for arm in 0..ARMS {
                    if matches!(inputs[arm], ArmInput::NoNews)
                        && now_ns.saturating_sub(last_rx_ns[arm]) > *stale_ns
                    {
                        inputs[arm] = ArmInput::Stale;
                    }
                }
            }
        }
        *out = self.acq.step(&inputs, now_ns);
    }

    fn after(&mut self, out: &MasterSample, _now_ns: u64) {
        if self.rejected_now > 0 {
            if let Some(e) = &self.last_rejection {
                tracing::warn!(count = self.rejected_now, error = %e, "master datagram rejected; arm holds");
            }
        }
        for arm in 0..ARMS {
            let e = out.arms[arm].error;
            if e != self.logged_err[arm] {
                if e != 0 {
                    tracing::warn!(
                        arm,
                        code = e,
                        what = crate::describe(e),
                        "master input rejected: arm holds"
                    );
                } else {
                    tracing::info!(arm, "master input valid again");
                }
                self.logged_err[arm] = e;
            }
        }
    }

    fn errors(&self) -> u64 {
        self.acq.rejected()
    }

    fn counters(&self) -> Vec<(String, u64)> {
        vec![("master.datagrams_rejected".into(), self.rejections)]
    }
}

/// The master's ports: its output topic and, for the UDP source, the socket.
pub struct MasterIo<T: Transport> {
    out: T::Outlet<MasterSample>,
    udp: Option<std::net::UdpSocket>,
}

impl<T: Transport> Io<T, MasterService> for MasterIo<T> {
    fn open(t: &mut T, stage: &MasterService) -> Result<Self, IoError> {
        let udp = match &stage.source {
            Source::Udp { .. } => Some(open_udp(&stage.udp_bind)?),
            _ => None,
        };
        Ok(Self {
            out: t.outlet(&Topic::of::<MasterSample>())?,
            udp,
        })
    }

    fn refresh(&mut self, side: &mut Datagrams, _now_ns: u64) -> bool {
        side.clear();
        let Some(sock) = &self.udp else {
            return false;
        };
        let mut buf = [0u8; SLOT];
        while side.len() < MAX_DATAGRAMS {
            match sock.recv_from(&mut buf) {
                Ok((n, _)) => {
                    side.push(&buf[..n.min(SLOT)]);
                }
                Err(_) => break,
            }
        }
        !side.is_empty()
    }

    fn publish(&mut self, out: &mut MasterSample, now: &dyn Fn() -> u64) -> Published {
        // t_stage_ns[MASTER] is the publish time (acquisition is t_acquire_ns).
        let t = now();
        out.header = out.header.stamped(stage::MASTER, t);
        let ok = self.out.publish(out);
        Published {
            header: Some(out.header),
            stamp_ns: t,
            sent: true,
            failed: !ok,
        }
    }

    fn notify(&mut self) {
        self.out.notify();
    }
}

fn open_udp(addr: &str) -> Result<std::net::UdpSocket, IoError> {
    let dev = |detail: String| IoError::Device {
        what: format!("master UDP socket {addr}"),
        detail,
    };
    let s = std::net::UdpSocket::bind(addr).map_err(|e| dev(e.to_string()))?;
    s.set_nonblocking(true).map_err(|e| dev(e.to_string()))?;
    Ok(s)
}
