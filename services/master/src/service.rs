//! The master acquisition process's stage: paced by the runtime on absolute deadlines (one tick
//! per cycle), it reads the configured source and runs [`Acquisition::step`].
//!
//! The script and replay time of a tick is its cycle index times the period (the ticks are on an
//! absolute grid), not the clock at which the process happened to wake: the same script gives
//! the same samples on every run and every transport. UDP datagrams are read by the stage's
//! [`MasterIo`] (at most [`MAX_DATAGRAMS`] per tick, a bounded cost whatever arrives: a flood
//! beyond it overflows the socket's queue, and the kernel's drop count comes with the next
//! datagram, `SO_RXQ_OVFL`) into [`Datagrams`]; decoding and the sequence sessions are the
//! stage's, pure. Every datagram is counted once ([`LinkStatus`], published with the status).
//!
//! A refusal holds the arm it belongs to (both arms for a datagram that cannot be attributed);
//! the arm stays held with that reason (not "stale") until a valid datagram of its session comes.

use crate::{Acquisition, ArmInput, Reading, code, datagram, replay::Replay, synthetic::Script};
use microhand_runtime::{
    Inlet, Io, IoError, Outlet, Pacing, Published, Role, Stage, Topic, Transport,
};
use microhand_types::config::{Config, MasterSource};
use microhand_types::sample::{ARMS, LinkStatus, MasterSample, flags, stage};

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
    /// The socket's count of datagrams the kernel dropped (queue full), since it was opened.
    pub kernel_dropped: u64,
    /// Bridge source: the newest of the console's master samples the bridge delivered (in this
    /// host's clock), None when none came since the last tick.
    pub remote: Option<MasterSample>,
}

impl Default for Datagrams {
    fn default() -> Self {
        Self {
            buf: [[0; SLOT]; MAX_DATAGRAMS],
            len: [0; MAX_DATAGRAMS],
            n: 0,
            kernel_dropped: 0,
            remote: None,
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
// One per process, built once and never moved in the cycle: the size is no cost.
#[allow(clippy::large_enum_variant)]
pub enum Source {
    /// A built-in script.
    Synthetic(Script),
    /// A recorded file.
    Replay(Replay),
    /// Datagrams of a master device's driver.
    Udp {
        /// Per-arm sequence sessions.
        seq: datagram::Sessions,
        /// Last valid datagram per arm, ns.
        last_rx_ns: [u64; ARMS],
        /// Silence after which an arm is stale, ns.
        stale_ns: u64,
    },
    /// The console's master samples, carried by `microhand bridge` (patient side).
    Bridge {
        /// The newest one taken (header times in this host's clock).
        newest: Option<MasterSample>,
        /// Older than this at a tick, it is not used, ns (`network.max_sample_age_ms`).
        max_age_ns: u64,
    },
}

/// The master acquisition process's stage.
pub struct MasterService {
    /// The pure acquisition.
    pub acq: Acquisition,
    source: Source,
    udp_bind: String,
    script: String,
    replay_file: String,
    period_ns: u64,
    first_tick_ns: Option<u64>,
    tick_ns: u64,
    logged_err: [u32; ARMS],
    rejected_now: u32,
    last_rejection: Option<datagram::DatagramError>,
    rejections: u64,
    /// New sessions this tick: (arm, previous last number, first number), for the log.
    new_sessions: [Option<(u64, u64)>; ARMS],
    link: LinkStatus,
}

/// Why the master stage cannot be built. Reaction: the process does not start.
#[derive(Debug, thiserror::Error)]
pub enum MasterServiceError {
    /// `master_acquisition.synthetic_script` names no script.
    #[error("unknown synthetic script {0:?} (known: {known:?})", known = crate::synthetic::NAMES)]
    UnknownScript(String),
    /// The replay file could not be loaded (unreadable or malformed).
    #[error("replay file {path}: {error}")]
    Replay {
        /// The file.
        path: String,
        /// What is wrong.
        error: crate::replay::ReplayError,
    },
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
                Source::Replay(Replay::load(std::path::Path::new(&ma.replay_file)).map_err(
                    |error| MasterServiceError::Replay {
                        path: ma.replay_file.clone(),
                        error,
                    },
                )?)
            }
            MasterSource::Udp => Source::Udp {
                seq: datagram::Sessions::new(
                    u64::from(ma.max_sequence_jump),
                    ma.session_restart_datagrams,
                ),
                last_rx_ns: [0; ARMS],
                stale_ns: u64::from(ma.stale_timeout_us) * 1000,
            },
            MasterSource::Bridge => Source::Bridge {
                newest: None,
                max_age_ns: u64::from(cfg.network.max_sample_age_ms) * 1_000_000,
            },
        };
        Ok(Self {
            acq: Acquisition::new(cfg),
            source,
            udp_bind: ma.udp_bind.clone(),
            script: ma.synthetic_script.clone(),
            replay_file: ma.replay_file.clone(),
            period_ns: cfg.cycle_ns(),
            first_tick_ns: None,
            tick_ns: 0,
            logged_err: [0; ARMS],
            rejected_now: 0,
            last_rejection: None,
            rejections: 0,
            new_sessions: [None; ARMS],
            link: LinkStatus::default(),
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
                self.new_sessions = [None; ARMS];
                let link = &mut self.link;
                link.kernel_dropped = side.kernel_dropped;
                let mut held = [None; ARMS];
                for bytes in side.iter() {
                    link.received += 1;
                    let verdict =
                        datagram::decode(bytes).and_then(|d| seq.accept(&d).map(|v| (d, v)));
                    match verdict {
                        Ok((d, v)) => {
                            link.accepted += 1;
                            last_rx_ns[d.arm] = now_ns;
                            if let datagram::Verdict::NewSession { previous } = v {
                                self.new_sessions[d.arm] = Some((previous, d.seq));
                            }
                            inputs[d.arm] = ArmInput::Reading(Reading {
                                q_rad: d.q_rad,
                                grip_rad: d.grip_rad,
                                clutch: d.clutch,
                                camera_pedal: d.camera_pedal,
                            });
                        }
                        Err(e) => {
                            match e.class() {
                                datagram::RefusalClass::Malformed => link.malformed += 1,
                                datagram::RefusalClass::Value => link.refused_value += 1,
                                datagram::RefusalClass::Sequence => link.refused_sequence += 1,
                            }
                            self.rejected_now += 1;
                            self.rejections += 1;
                            self.last_rejection = Some(e);
                            // The arm of a datagram with a good CRC is known: only it holds.
                            // One that cannot be attributed holds both (the link is corrupt).
                            match arm_of(bytes).filter(|_| e.arm_known()) {
                                Some(arm) => held[arm] = Some(e.code()),
                                None => held = [Some(e.code()); ARMS],
                            }
                        }
                    }
                }
                link.gaps = seq.gaps;
                link.new_sessions = seq.restarts;
                for arm in 0..ARMS {
                    // Any refusal in the tick holds its arm, whatever the order of arrival.
                    if let Some(c) = held[arm] {
                        inputs[arm] = ArmInput::Rejected(c);
                    } else if matches!(inputs[arm], ArmInput::NoNews)
                        && now_ns.saturating_sub(last_rx_ns[arm]) > *stale_ns
                    {
                        inputs[arm] = ArmInput::Stale;
                    }
                }
            }
            Source::Bridge { newest, max_age_ns } => {
                // The console's samples, as acquired there: the acquisition time becomes this
                // sample's (so the age and the end-to-end latency include the link), the poses
                // are recomputed here from the joints (the same FK, validated again).
                let fresh = match (side.remote, &*newest) {
                    (Some(r), Some(n)) => r.header.seq > n.header.seq,
                    (Some(_), None) => true,
                    _ => false,
                };
                if fresh {
                    *newest = side.remote;
                }
                for (arm, input) in inputs.iter_mut().enumerate() {
                    *input = match newest {
                        Some(n) if now_ns.saturating_sub(n.header.t_acquire_ns) <= *max_age_ns => {
                            let a = &n.arms[arm];
                            if a.flags & flags::VALID == 0 {
                                ArmInput::Rejected(if a.error != 0 { a.error } else { code::STALE })
                            } else if fresh {
                                ArmInput::Reading(Reading {
                                    q_rad: a.q_rad,
                                    grip_rad: a.grip_rad,
                                    clutch: a.flags & flags::CLUTCH != 0,
                                    camera_pedal: a.flags & flags::CAMERA_PEDAL != 0,
                                })
                            } else {
                                ArmInput::NoNews
                            }
                        }
                        _ => ArmInput::Rejected(code::LINK_LATE),
                    };
                }
            }
        }
        *out = self.acq.step(&inputs, now_ns);
        if let Source::Bridge { newest, .. } = &self.source {
            // 0 = no sample from the console yet (the watchdog holds until one comes).
            out.header.t_acquire_ns = newest.map_or(0, |n| n.header.t_acquire_ns.min(now_ns));
        }
    }

    fn after(&mut self, out: &MasterSample, _now_ns: u64) {
        for (arm, n) in self.new_sessions.iter().enumerate() {
            if let Some((previous, first)) = n {
                tracing::warn!(
                    arm,
                    previous,
                    first,
                    "master sender restarted: new sequence session accepted with the clutch pressed"
                );
            }
        }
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
        let l = &self.link;
        vec![
            ("master.datagrams_rejected".into(), self.rejections),
            ("master.datagrams_received".into(), l.received),
            ("master.datagrams_accepted".into(), l.accepted),
            ("master.datagrams_malformed".into(), l.malformed),
            ("master.datagrams_refused_value".into(), l.refused_value),
            (
                "master.datagrams_refused_sequence".into(),
                l.refused_sequence,
            ),
            ("master.datagrams_kernel_dropped".into(), l.kernel_dropped),
            ("master.sessions_restarted".into(), l.new_sessions),
        ]
    }

    fn link(&self) -> Option<LinkStatus> {
        matches!(self.source, Source::Udp { .. }).then_some(self.link)
    }
}

/// The arm byte of a datagram long enough to have one (its validity is the decoder's).
fn arm_of(bytes: &[u8]) -> Option<usize> {
    bytes.get(6).map(|a| usize::from(*a)).filter(|a| *a < ARMS)
}

/// The master's ports: its output topic and, for the UDP source, the socket.
pub struct MasterIo<T: Transport> {
    out: T::Outlet<MasterSample>,
    udp: Option<std::net::UdpSocket>,
    remote: Option<T::Inlet<MasterSample>>,
}

impl<T: Transport> Io<T, MasterService> for MasterIo<T> {
    fn open(t: &mut T, stage: &MasterService) -> Result<Self, IoError> {
        let udp = match &stage.source {
            Source::Udp { .. } => Some(open_udp(&stage.udp_bind)?),
            _ => None,
        };
        match &stage.source {
            Source::Synthetic(_) => {
                tracing::info!(script = %stage.script, "master source: synthetic")
            }
            Source::Replay(r) => {
                tracing::info!(file = %stage.replay_file, end_s = r.end_s(), "master source: replay")
            }
            Source::Udp { .. } => {
                tracing::info!(bind = %stage.udp_bind, "master source: udp datagrams")
            }
            Source::Bridge { max_age_ns, .. } => {
                tracing::info!(
                    max_age_ms = max_age_ns / 1_000_000,
                    "master source: the console's samples across the bridge"
                )
            }
        }
        let remote = match &stage.source {
            Source::Bridge { .. } => Some(t.inlet(
                &Topic::named(
                    microhand_types::ipc::MASTER,
                    microhand_types::ipc::REMOTE_MASTER,
                ),
                false,
            )?),
            _ => None,
        };
        Ok(Self {
            out: t.outlet(&Topic::of::<MasterSample>())?,
            udp,
            remote,
        })
    }

    fn refresh(&mut self, side: &mut Datagrams, _now_ns: u64) -> bool {
        side.clear();
        if let Some(r) = &mut self.remote {
            side.remote = None;
            while let Some(s) = r.receive() {
                side.remote = Some(s);
            }
            return side.remote.is_some();
        }
        let Some(sock) = &self.udp else {
            return false;
        };
        let mut buf = [0u8; SLOT];
        // The per-tick budget: the rest waits in the socket, or overflows it (counted by the
        // kernel, read below), so a flood costs each tick at most MAX_DATAGRAMS reads.
        while side.len() < MAX_DATAGRAMS {
            match recv_counting_drops(sock, &mut buf) {
                Ok((n, drops)) => {
                    side.push(&buf[..n.min(SLOT)]);
                    if let Some(d) = drops {
                        side.kernel_dropped = side.kernel_dropped.max(u64::from(d));
                    }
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
    use std::os::fd::AsRawFd;
    let dev = |detail: String| IoError::Device {
        what: format!("master UDP socket {addr}"),
        detail,
    };
    let s = std::net::UdpSocket::bind(addr).map_err(|e| dev(e.to_string()))?;
    s.set_nonblocking(true).map_err(|e| dev(e.to_string()))?;
    let on: libc::c_int = 1;
    // SAFETY: setsockopt on our socket with a c_int option value of the size given.
    let rc = unsafe {
        libc::setsockopt(
            s.as_raw_fd(),
            libc::SOL_SOCKET,
            libc::SO_RXQ_OVFL,
            (&on as *const libc::c_int).cast(),
            core::mem::size_of::<libc::c_int>() as libc::socklen_t,
        )
    };
    if rc != 0 {
        return Err(dev(format!(
            "SO_RXQ_OVFL (the kernel's drop count): {}",
            std::io::Error::last_os_error()
        )));
    }
    Ok(s)
}

/// One datagram (non-blocking) and, when the kernel dropped datagrams on this socket since it
/// was opened, its cumulative drop count (`SO_RXQ_OVFL`).
fn recv_counting_drops(
    sock: &std::net::UdpSocket,
    buf: &mut [u8],
) -> std::io::Result<(usize, Option<u32>)> {
    use std::os::fd::AsRawFd;
    let mut iov = libc::iovec {
        iov_base: buf.as_mut_ptr().cast(),
        iov_len: buf.len(),
    };
    // Room for one cmsg with a u32, 8-byte aligned.
    let mut control = [0u64; 8];
    // SAFETY: msghdr is plain data; zeroed is a valid empty header.
    let mut msg: libc::msghdr = unsafe { core::mem::zeroed() };
    msg.msg_iov = &mut iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control.as_mut_ptr().cast();
    msg.msg_controllen = core::mem::size_of_val(&control) as _;
    // SAFETY: msg points at a live iovec over `buf` and a control buffer of the size given.
    let n = unsafe { libc::recvmsg(sock.as_raw_fd(), &mut msg, libc::MSG_DONTWAIT) };
    if n < 0 {
        return Err(std::io::Error::last_os_error());
    }
    let mut drops = None;
    // SAFETY: the CMSG macros walk the control buffer the kernel filled, within
    // msg_controllen; the data of an SO_RXQ_OVFL message is one u32.
    unsafe {
        let mut c = libc::CMSG_FIRSTHDR(&msg);
        while !c.is_null() {
            if (*c).cmsg_level == libc::SOL_SOCKET && (*c).cmsg_type == libc::SO_RXQ_OVFL {
                drops = Some(core::ptr::read_unaligned(libc::CMSG_DATA(c).cast::<u32>()));
            }
            c = libc::CMSG_NXTHDR(&msg, c);
        }
    }
    Ok((n as usize, drops))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::datagram::{Datagram, encode};
    use microhand_types::sample::flags;

    fn udp_stage() -> MasterService {
        let cfg = Config::default_description()
            .unwrap()
            .with(|r| {
                r.master_acquisition.source = MasterSource::Udp;
                r.master_acquisition.max_sequence_jump = 100;
                r.master_acquisition.session_restart_datagrams = 3;
            })
            .unwrap();
        MasterService::new(&cfg).unwrap()
    }

    fn dg(arm: usize, seq: u64, clutch: bool) -> [u8; datagram::LEN] {
        encode(&Datagram {
            arm,
            seq,
            device_time_ns: 0,
            q_rad: [0.0, 0.3, 0.0, 0.0, 0.0, 0.0],
            grip_rad: 0.3,
            clutch,
            camera_pedal: false,
        })
    }

    fn tick(m: &mut MasterService, t_ms: u64, dgs: &[&[u8]]) -> MasterSample {
        let mut side = Datagrams::default();
        for d in dgs {
            side.push(d);
        }
        let now = t_ms * 1_000_000;
        m.woke(now, now);
        let mut out = MasterSample::default();
        m.step(None, &side, now, &mut out);
        out
    }

    fn valid(s: &MasterSample, arm: usize) -> bool {
        s.arms[arm].flags & flags::VALID != 0
    }

    #[test]
    fn one_arms_refusals_never_hold_the_other_and_the_reason_is_kept() {
        let mut m = udp_stage();
        let o = tick(&mut m, 1, &[&dg(0, 10, false), &dg(1, 10, false)]);
        assert!(valid(&o, 0) && valid(&o, 1));
        // A hostile arm-0 number, then arm 1 as usual.
        let o = tick(&mut m, 2, &[&dg(0, u64::MAX, false), &dg(1, 11, false)]);
        assert!(!valid(&o, 0), "arm 0 holds for its refused datagram");
        assert_eq!(o.arms[0].error, datagram::CODE_BASE + 9);
        assert!(valid(&o, 1), "arm 1 never holds for arm 0's refusal");
        // A tick without datagrams: still held for the refusal, not "stale".
        let o = tick(&mut m, 3, &[]);
        assert_eq!(o.arms[0].error, datagram::CODE_BASE + 9);
        // The real sender continues: arm 0 valid again (the window did not move).
        let o = tick(&mut m, 4, &[&dg(0, 11, false), &dg(1, 12, false)]);
        assert!(valid(&o, 0) && valid(&o, 1));
        // Garbage cannot be attributed: both hold.
        let mut bad = dg(0, 12, false);
        bad[30] ^= 1;
        let o = tick(&mut m, 5, &[&bad, &dg(1, 13, false)]);
        assert!(!valid(&o, 0) && !valid(&o, 1));
        let l = m.link().unwrap();
        assert_eq!(l.received, 8);
        assert_eq!(
            l.accepted + l.malformed + l.refused_sequence + l.refused_value,
            8
        );
        assert_eq!((l.malformed, l.refused_sequence), (1, 1));
    }

    #[test]
    fn a_restarted_sender_is_followed_after_the_clutch() {
        let mut m = udp_stage();
        for k in 1..=20 {
            tick(&mut m, k, &[&dg(0, 1000 + k, false)]);
        }
        // Restart from 0, clutch released: held.
        for k in 0..10 {
            let o = tick(&mut m, 30 + k, &[&dg(0, k, false)]);
            assert!(!valid(&o, 0));
        }
        // Clutch pressed: a new session, valid with the clutch flag.
        let o = tick(&mut m, 40, &[&dg(0, 10, true)]);
        assert!(valid(&o, 0));
        assert_ne!(o.arms[0].flags & flags::CLUTCH, 0);
        let o = tick(&mut m, 41, &[&dg(0, 11, false)]);
        assert!(valid(&o, 0));
        assert_eq!(m.link().unwrap().new_sessions, 1);
    }

    fn bridge_stage() -> MasterService {
        let cfg = Config::default_description()
            .unwrap()
            .with(|r| {
                r.network.role = microhand_types::config::NetworkRole::Patient;
                r.master_acquisition.source = MasterSource::Bridge;
                r.network.max_sample_age_ms = 50;
            })
            .unwrap();
        MasterService::new(&cfg).unwrap()
    }

    /// A console master sample (times already in this host's clock), arm 1 valid.
    fn remote(seq: u64, acquired_ms: u64, clutch: bool) -> MasterSample {
        let mut m = MasterSample::default();
        m.header.seq = seq;
        m.header.t_acquire_ns = acquired_ms * 1_000_000;
        m.arms[1] = microhand_types::sample::MasterArm {
            q_rad: [0.0, 0.3, 0.0, 0.0, 0.0, 0.0],
            grip_rad: 0.3,
            flags: flags::VALID | if clutch { flags::CLUTCH } else { 0 },
            ..Default::default()
        };
        m.arms[0].flags = flags::HOLD | flags::INPUT_REJECTED;
        m.arms[0].error = code::STALE;
        m
    }

    fn bridge_tick(m: &mut MasterService, t_ms: u64, r: Option<MasterSample>) -> MasterSample {
        let side = Datagrams {
            remote: r,
            ..Datagrams::default()
        };
        let now = t_ms * 1_000_000;
        m.woke(now, now);
        let mut out = MasterSample::default();
        m.step(None, &side, now, &mut out);
        out
    }

    #[test]
    fn bridged_samples_are_used_while_young_and_never_replayed_as_new() {
        let mut m = bridge_stage();
        // Nothing from the console yet: both arms held for the link, no acquisition time.
        let o = bridge_tick(&mut m, 100, None);
        assert!(!valid(&o, 0) && !valid(&o, 1));
        assert_eq!(o.arms[1].error, code::LINK_LATE);
        assert_eq!(o.header.t_acquire_ns, 0);
        // A 20 ms old sample: arm 1 valid (the FK recomputed here), arm 0 keeps its reason.
        let o = bridge_tick(&mut m, 120, Some(remote(7, 100, true)));
        assert!(valid(&o, 1) && !valid(&o, 0));
        assert_eq!(o.arms[0].error, code::STALE);
        assert_eq!(o.arms[1].flags & flags::CLUTCH, flags::CLUTCH);
        assert_eq!(
            o.header.t_acquire_ns, 100_000_000,
            "the console's acquisition time"
        );
        assert!(o.header.seq > 0);
        let pose = o.arms[1].pose;
        // No news for 30 ms more (age 50 ms): the same reading, still valid.
        let o = bridge_tick(&mut m, 150, None);
        assert!(valid(&o, 1));
        assert_eq!(o.arms[1].pose, pose);
        assert_eq!(o.header.t_acquire_ns, 100_000_000);
        // Older than 50 ms: held for the link, and the age stays visible to the watchdog.
        let o = bridge_tick(&mut m, 151, None);
        assert!(!valid(&o, 1));
        assert_eq!(o.arms[1].error, code::LINK_LATE);
        assert_eq!(o.header.t_acquire_ns, 100_000_000);
        // A replayed (not newer) sample changes nothing.
        let o = bridge_tick(&mut m, 152, Some(remote(7, 140, false)));
        assert!(!valid(&o, 1));
        // A newer one: valid again.
        let o = bridge_tick(&mut m, 160, Some(remote(8, 150, false)));
        assert!(valid(&o, 1));
        assert_eq!(o.header.t_acquire_ns, 150_000_000);
    }
}
