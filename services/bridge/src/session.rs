//! What each side's bridge does with the frames it receives: pure (bytes and times in, samples
//! and counters out), so that the bridge process only moves bytes between zenoh and shared
//! memory.
//!
//! The **patient side** ([`PatientSession`]) probes the link, takes the console's master
//! samples and operator commands, and judges each master sample's age in its own clock: a
//! sample's acquisition time is converted with the estimated clock offset, and one older than
//! `network.max_sample_age_ms` on arrival (or one that comes before the offset is known) is not
//! used. It also chooses the delays the motion-scale cap is computed for (eqs. 33-37):
//! `T1 = T2 =` half the largest round trip of the estimator's window, rounded up to a
//! millisecond (the round trip is exact; its split is not observable, and the bound holds for
//! any split).
//!
//! The **console side** ([`ConsoleSession`]) answers the probes and takes the patient side's
//! safety state, drive feedback, instrument targets, slave joints, acknowledgements and link
//! reports, converting their times into
//! its own clock with the offset the patient side measured (carried in its
//! [`NetworkStatus`]), so that the console compares them with its own `CLOCK_MONOTONIC`.
//!
//! Both refuse a sample frame whose number is not above the sender's last one (a duplicate or a
//! reordered frame) and count the numbers that never came.
//!
//! ```
//! use microhand_bridge::{session::{ConsoleSession, FromConsole, FromPatient, PatientSession}, wire};
//! use microhand_types::sample::MasterSample;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let (mut patient, mut console) = (PatientSession::new(&cfg.network), ConsoleSession::new());
//! let mut buf = [0u8; wire::MAX_FRAME];
//! // The patient probes at 1.000 s; the console (clock 5 s ahead) answers; 10 ms each way.
//! let n = patient.probe(1_000_000_000, &mut buf);
//! let Ok(FromPatient::Probe { seq, t1_ns }) = console.on_frame(&buf[..n], 6_010_000_000) else { panic!() };
//! let n = wire::encode_echo(seq, t1_ns, 6_010_000_000, 6_010_000_000, &mut buf);
//! assert!(matches!(patient.on_frame(&buf[..n], 1_020_000_000), Ok(FromConsole::Echo)));
//! // A master sample acquired at console time 6.020 s, sent at once, arrives 10 ms later.
//! let mut m = MasterSample::default();
//! m.header.seq = 1;
//! m.header.t_acquire_ns = 6_020_000_000;
//! let n = console.encode(&m, 6_020_000_000, &mut buf).unwrap();
//! let Ok(FromConsole::Master(here)) = patient.on_frame(&buf[..n], 1_030_000_000) else { panic!() };
//! assert_eq!(here.header.t_acquire_ns, 1_020_000_000); // in the patient's clock
//! assert_eq!(patient.status(1_030_000_000).master_delay_ns, 10_000_000);
//! ```

use crate::clock::{ClockError, LinkEstimator};
use crate::wire::{self, Decoded, MAX_FRAME, SampleFrame, WireError};
use iceoryx2::prelude::ZeroCopySend;
use microhand_types::config::Network;
use microhand_types::sample::{
    CommandAck, FeedbackSample, Header, JointSample, MasterSample, NetworkStatus, STAGES,
    SafetySample, TargetSample, UserCommand,
};
use serde::Serialize;

/// Why a received frame was not used. Reaction for every variant: the frame is dropped and
/// counted (in [`NetworkStatus`] on the patient side); a dropped master sample leaves the
/// patient's master input older, which the master stage and the watchdog turn into a hold, and
/// a long silence into a latch. Nothing unused can move the slave.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Unused {
    /// The frame is malformed, corrupted, of another wire version or of another sample type.
    #[error(transparent)]
    Wire(#[from] WireError),
    /// An echo whose timestamps cannot be right (forged, replayed, or a clock jumped).
    #[error(transparent)]
    Clock(#[from] ClockError),
    /// A frame numbered at or below the sender's last one: a duplicate or a reordered frame.
    #[error("frame {seq} not after {last} (duplicate or reordered)")]
    OutOfOrder {
        /// Its number.
        seq: u64,
        /// The sender's last number accepted.
        last: u64,
    },
    /// A master sample that came before the first completed probe: its age cannot be judged.
    #[error("master sample before the link's clock offset is known")]
    Unaged,
    /// A master sample older than `network.max_sample_age_ms` on arrival.
    #[error("master sample {seq} is {age_ms:.1} ms old on arrival (limit {limit_ms} ms)")]
    TooOld {
        /// Its master sequence number.
        seq: u64,
        /// Its age, ms.
        age_ms: f64,
        /// The limit, ms.
        limit_ms: u64,
    },
    /// A frame of a kind this side never receives (a probe from the console, an echo from the
    /// patient side).
    #[error("a {0} frame is not sent to this side")]
    Unexpected(&'static str),
}

/// A time converted between the two clocks (`theta` = console clock minus patient clock); 0
/// stays 0 (not stamped).
fn shift(t_ns: u64, by_ns: i64) -> u64 {
    if t_ns == 0 {
        return 0;
    }
    (i128::from(t_ns) + i128::from(by_ns)).clamp(1, i128::from(u64::MAX)) as u64
}

/// Sender-side numbering and receiver-side order check of sample frames.
#[derive(Debug, Clone, Copy, Default)]
struct Order {
    sent: u64,
    last_received: Option<u64>,
    missing: u64,
}

impl Order {
    fn next(&mut self) -> u64 {
        self.sent += 1;
        self.sent
    }

    fn accept(&mut self, seq: u64) -> Result<(), Unused> {
        if let Some(last) = self.last_received {
            if seq <= last {
                return Err(Unused::OutOfOrder { seq, last });
            }
            self.missing += seq - last - 1;
        }
        self.last_received = Some(seq);
        Ok(())
    }
}

/// What a usable frame from the console is.
#[derive(Debug, Clone, Copy, PartialEq)]
// Returned by value once per frame and consumed at once: boxing would allocate per frame.
#[allow(clippy::large_enum_variant)]
pub enum FromConsole {
    /// A master sample young enough, its times in this host's clock: for the master stage.
    Master(MasterSample),
    /// An operator command: for the watchdog (commands are not aged: an e-stop always counts).
    Command(UserCommand),
    /// The echo of a probe: the estimate moved.
    Echo,
}

/// The patient side's bridge logic (module docs).
#[derive(Debug, Clone)]
pub struct PatientSession {
    est: LinkEstimator,
    max_age_ns: u64,
    frames: Order,
    last_master: Option<u64>,
    probe_seq: u64,
    status: NetworkStatus,
}

impl PatientSession {
    /// The session for the configured limits.
    pub fn new(n: &Network) -> Self {
        Self {
            est: LinkEstimator::new(n.estimator_window as usize),
            max_age_ns: u64::from(n.max_sample_age_ms) * 1_000_000,
            frames: Order::default(),
            last_master: None,
            probe_seq: 0,
            status: NetworkStatus::default(),
        }
    }

    /// Encodes the next probe, sent at `now_ns`, into `buf`; returns its length.
    pub fn probe(&mut self, now_ns: u64, buf: &mut [u8; MAX_FRAME]) -> usize {
        self.probe_seq += 1;
        self.status.probes_sent += 1;
        wire::encode_probe(self.probe_seq, now_ns, buf)
    }

    /// Encodes a sample for the console (safety, feedback, acknowledgement, link report).
    pub fn encode<T: ZeroCopySend + Serialize>(
        &mut self,
        sample: &T,
        now_ns: u64,
        buf: &mut [u8; MAX_FRAME],
    ) -> Result<usize, WireError> {
        wire::encode_sample(sample, self.frames.next(), now_ns, buf)
    }

    /// A frame from the console, received at `now_ns` (this clock).
    pub fn on_frame(&mut self, b: &[u8], now_ns: u64) -> Result<FromConsole, Unused> {
        self.status.frames_received += 1;
        self.status.last_rx_ns = now_ns;
        let r = self.classify(b, now_ns);
        match &r {
            Err(Unused::TooOld { .. } | Unused::Unaged) => self.status.samples_too_old += 1,
            Err(Unused::OutOfOrder { .. }) => self.status.samples_missing += 1,
            Err(_) => self.status.frames_refused += 1,
            Ok(_) => {}
        }
        r
    }

    fn classify(&mut self, b: &[u8], now_ns: u64) -> Result<FromConsole, Unused> {
        match wire::decode(b)? {
            Decoded::Echo {
                t1_ns,
                t2_ns,
                t3_ns,
                ..
            } => {
                self.est.echo(t1_ns, t2_ns, t3_ns, now_ns)?;
                self.status.echoes_received += 1;
                Ok(FromConsole::Echo)
            }
            Decoded::Probe { .. } => Err(Unused::Unexpected("probe")),
            Decoded::Sample(f) if f.type_tag == wire::type_tag::<UserCommand>() => {
                let c: UserCommand = f.sample()?;
                self.frames.accept(f.seq)?;
                Ok(FromConsole::Command(c))
            }
            Decoded::Sample(f) => self.master(&f, now_ns),
        }
    }

    fn master(&mut self, f: &SampleFrame<'_>, now_ns: u64) -> Result<FromConsole, Unused> {
        let mut m: MasterSample = f.sample()?;
        self.frames.accept(f.seq)?;
        if let Some(last) = self.last_master {
            if m.header.seq <= last {
                return Err(Unused::OutOfOrder {
                    seq: m.header.seq,
                    last,
                });
            }
        }
        self.last_master = Some(m.header.seq);
        if let Some(d) = self.est.arrival(f.source_ns, now_ns) {
            self.status.master_delay_ns = d;
        }
        let theta = self.est.offset_ns().ok_or(Unused::Unaged)?;
        let h = &mut m.header;
        h.t_acquire_ns = shift(h.t_acquire_ns, -theta).min(now_ns);
        for k in 0..STAGES {
            h.t_stage_ns[k] = shift(h.t_stage_ns[k], -theta).min(now_ns);
        }
        let age = now_ns.saturating_sub(h.t_acquire_ns);
        if h.t_acquire_ns == 0 || age > self.max_age_ns {
            return Err(Unused::TooOld {
                seq: h.seq,
                age_ms: age as f64 * 1e-6,
                limit_ms: self.max_age_ns / 1_000_000,
            });
        }
        Ok(FromConsole::Master(m))
    }

    /// The delays (T1, T2), s, the motion-scale cap is to be computed for: half the window's
    /// largest round trip each, rounded up to a millisecond (at least 1 ms). None before the
    /// first echo.
    pub fn delays_for_cap(&self) -> Option<(f64, f64)> {
        let rtt = self.est.round_trip_max_ns()?;
        let half_ms = rtt.div_ceil(2).div_ceil(1_000_000).max(1);
        let t = half_ms as f64 * 1e-3;
        Some((t, t))
    }

    /// Records the cap computed for (`t1_s`, `t2_s`) (the caller runs the stability analysis
    /// off this thread: it takes milliseconds).
    pub fn set_cap(&mut self, t1_s: f64, t2_s: f64, max_stable_scale: f64) {
        self.status.t1_s = t1_s;
        self.status.t2_s = t2_s;
        self.status.max_stable_scale = max_stable_scale;
    }

    /// The link report at `now_ns`.
    pub fn status(&self, now_ns: u64) -> NetworkStatus {
        let mut s = self.status;
        s.t_ns = now_ns;
        s.round_trip_ns = self.est.round_trip_ns().unwrap_or(0);
        s.round_trip_max_ns = self.est.round_trip_max_ns().unwrap_or(0);
        s.offset_ns = self.est.offset_ns().unwrap_or(0);
        s.jitter_ns = self.est.jitter_ns() as u64;
        s.samples_missing += self.frames.missing;
        s
    }
}

/// What a usable frame from the patient side is (times in the console's clock).
#[derive(Debug, Clone, Copy, PartialEq)]
// Returned by value once per frame and consumed at once: boxing would allocate per frame.
#[allow(clippy::large_enum_variant)]
pub enum FromPatient {
    /// A probe: answer it with [`wire::encode_echo`] (`t2` its arrival, `t3` the echo's send
    /// time).
    Probe {
        /// Its number.
        seq: u64,
        /// Its send time, the patient's clock.
        t1_ns: u64,
    },
    /// The watchdog's safety state.
    Safety(SafetySample),
    /// The drives' feedback.
    Feedback(FeedbackSample),
    /// Teleop's targets (the instruments' commanded poses).
    Target(TargetSample),
    /// The slave IK's joints.
    Joints(JointSample),
    /// An acknowledgement of an operator command.
    Ack(CommandAck),
    /// The link as the patient side measures it.
    Network(NetworkStatus),
}

/// The console side's bridge logic (module docs).
#[derive(Debug, Clone, Default)]
pub struct ConsoleSession {
    frames: Order,
    /// Console clock minus patient clock, from the newest link report.
    theta_ns: Option<i64>,
    /// Frames received, refused.
    pub received: u64,
    /// Frames refused (malformed, wrong type, out of order).
    pub refused: u64,
}

impl ConsoleSession {
    /// A session before any frame.
    pub fn new() -> Self {
        Self::default()
    }

    /// Encodes a master sample or an operator command for the patient side, sent at `now_ns`.
    pub fn encode<T: ZeroCopySend + Serialize>(
        &mut self,
        sample: &T,
        now_ns: u64,
        buf: &mut [u8; MAX_FRAME],
    ) -> Result<usize, WireError> {
        wire::encode_sample(sample, self.frames.next(), now_ns, buf)
    }

    /// Sample frames from the patient side that never came.
    pub fn missing(&self) -> u64 {
        self.frames.missing
    }

    /// A frame from the patient side, received at `now_ns` (this clock).
    pub fn on_frame(&mut self, b: &[u8], now_ns: u64) -> Result<FromPatient, Unused> {
        self.received += 1;
        let r = self.classify(b, now_ns);
        if r.is_err() {
            self.refused += 1;
        }
        r
    }

    fn classify(&mut self, b: &[u8], _now_ns: u64) -> Result<FromPatient, Unused> {
        let f = match wire::decode(b)? {
            Decoded::Probe { seq, source_ns } => {
                return Ok(FromPatient::Probe {
                    seq,
                    t1_ns: source_ns,
                });
            }
            Decoded::Echo { .. } => return Err(Unused::Unexpected("echo")),
            Decoded::Sample(f) => f,
        };
        let tag = f.type_tag;
        let out = if tag == wire::type_tag::<NetworkStatus>() {
            let mut n: NetworkStatus = f.sample()?;
            self.theta_ns = Some(n.offset_ns).filter(|_| n.round_trip_ns > 0);
            let th = self.theta_ns.unwrap_or(0);
            n.t_ns = shift(n.t_ns, th);
            n.last_rx_ns = shift(n.last_rx_ns, th);
            FromPatient::Network(n)
        } else if tag == wire::type_tag::<SafetySample>() {
            let mut s: SafetySample = f.sample()?;
            s.t_ns = shift(s.t_ns, self.theta_ns.unwrap_or(0));
            FromPatient::Safety(s)
        } else if tag == wire::type_tag::<FeedbackSample>() {
            let mut s: FeedbackSample = f.sample()?;
            self.shift_header(&mut s.header);
            FromPatient::Feedback(s)
        } else if tag == wire::type_tag::<TargetSample>() {
            let mut s: TargetSample = f.sample()?;
            self.shift_header(&mut s.header);
            FromPatient::Target(s)
        } else if tag == wire::type_tag::<JointSample>() {
            let mut s: JointSample = f.sample()?;
            self.shift_header(&mut s.header);
            FromPatient::Joints(s)
        } else {
            let mut a: CommandAck = f.sample()?;
            a.t_ns = shift(a.t_ns, self.theta_ns.unwrap_or(0));
            FromPatient::Ack(a)
        };
        self.frames.accept(f.seq)?;
        Ok(out)
    }

    /// A pipeline header's times into this clock (0, no time, stays 0).
    fn shift_header(&self, h: &mut Header) {
        let th = self.theta_ns.unwrap_or(0);
        h.t_acquire_ns = shift(h.t_acquire_ns, th);
        for k in 0..STAGES {
            h.t_stage_ns[k] = shift(h.t_stage_ns[k], th);
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::panic)]
    use super::*;
    use microhand_types::config::Config;
    use proptest::prelude::*;

    const MS: u64 = 1_000_000;

    fn network() -> Network {
        Config::default_description().unwrap().network.clone()
    }

    /// A patient and a console session with one completed exchange over a link of `d1` there
    /// and `d2` back, the console's clock `theta` ahead; returns the patient's time after it.
    fn linked(theta: i64, d1: u64, d2: u64) -> (PatientSession, ConsoleSession, u64) {
        let (mut p, mut c) = (PatientSession::new(&network()), ConsoleSession::new());
        let mut buf = [0u8; MAX_FRAME];
        let t1 = 1_000 * MS;
        let n = p.probe(t1, &mut buf);
        let t2 = ((t1 + d1) as i64 + theta) as u64;
        let Ok(FromPatient::Probe { seq, t1_ns }) = c.on_frame(&buf[..n], t2) else {
            panic!("probe")
        };
        let n = wire::encode_echo(seq, t1_ns, t2, t2, &mut buf);
        let t4 = t1 + d1 + d2;
        assert_eq!(p.on_frame(&buf[..n], t4), Ok(FromConsole::Echo));
        (p, c, t4)
    }

    fn master(seq: u64, t_console: u64) -> MasterSample {
        let mut m = MasterSample::default();
        m.header.seq = seq;
        m.header.t_acquire_ns = t_console;
        m.header.t_stage_ns[0] = t_console + 20_000;
        m.arms[0].q_rad[1] = 0.3;
        m
    }

    #[test]
    fn a_master_sample_before_the_first_echo_is_not_used() {
        let (mut p, mut c) = (PatientSession::new(&network()), ConsoleSession::new());
        let mut buf = [0u8; MAX_FRAME];
        let n = c.encode(&master(1, 5 * MS), 5 * MS, &mut buf).unwrap();
        assert_eq!(p.on_frame(&buf[..n], 6 * MS), Err(Unused::Unaged));
        assert_eq!(p.status(6 * MS).samples_too_old, 1);
    }

    #[test]
    fn an_old_master_sample_is_refused_and_counted_a_young_one_converted() {
        let theta = 3_000 * MS as i64;
        let (mut p, mut c, t) = linked(theta, 20 * MS, 20 * MS);
        let limit = u64::from(network().max_sample_age_ms) * MS;
        let mut buf = [0u8; MAX_FRAME];
        // Acquired (console clock) so that it arrives exactly at the limit: used.
        let arrive = t + 5 * MS;
        let acq_here = arrive - limit;
        let acq_there = (acq_here as i64 + theta) as u64;
        let n = c
            .encode(&master(1, acq_there), acq_there, &mut buf)
            .unwrap();
        let Ok(FromConsole::Master(m)) = p.on_frame(&buf[..n], arrive) else {
            panic!("young enough")
        };
        assert_eq!(m.header.t_acquire_ns, acq_here);
        assert_eq!(m.header.t_stage_ns[0], acq_here + 20_000);
        assert_eq!(m.arms, master(1, 0).arms);
        // One nanosecond older: refused.
        let n = c
            .encode(&master(2, acq_there), acq_there, &mut buf)
            .unwrap();
        assert!(matches!(
            p.on_frame(&buf[..n], arrive + 1),
            Err(Unused::TooOld { seq: 2, .. })
        ));
        assert_eq!(p.status(arrive).samples_too_old, 1);
    }

    #[test]
    fn duplicates_and_reordered_frames_are_refused_gaps_counted() {
        let (mut p, mut c, t) = linked(0, MS, MS);
        let mut buf = [0u8; MAX_FRAME];
        let frames: Vec<Vec<u8>> = (1..=4)
            .map(|k| {
                let n = c
                    .encode(&master(k, t + k * MS), t + k * MS, &mut buf)
                    .unwrap();
                buf[..n].to_vec()
            })
            .collect();
        let at = t + 5 * MS;
        assert!(matches!(
            p.on_frame(&frames[0], at),
            Ok(FromConsole::Master(_))
        ));
        assert!(matches!(
            p.on_frame(&frames[2], at),
            Ok(FromConsole::Master(_))
        ));
        // The second arrives late, the third again: both refused.
        assert!(matches!(
            p.on_frame(&frames[1], at),
            Err(Unused::OutOfOrder { seq: 2, last: 3 })
        ));
        assert!(matches!(
            p.on_frame(&frames[2], at),
            Err(Unused::OutOfOrder { .. })
        ));
        assert!(matches!(
            p.on_frame(&frames[3], at),
            Ok(FromConsole::Master(_))
        ));
        // Frame 2 never came in order (1 gap), two refused frames.
        assert_eq!(p.status(at).samples_missing, 1 + 2);
    }

    #[test]
    fn an_echo_from_the_console_side_and_a_probe_to_the_patient_are_refused() {
        let (mut p, mut c) = (PatientSession::new(&network()), ConsoleSession::new());
        let mut buf = [0u8; MAX_FRAME];
        let n = wire::encode_probe(1, 5, &mut buf);
        assert_eq!(p.on_frame(&buf[..n], 9), Err(Unused::Unexpected("probe")));
        let n = wire::encode_echo(1, 1, 2, 3, &mut buf);
        assert_eq!(c.on_frame(&buf[..n], 9), Err(Unused::Unexpected("echo")));
        assert_eq!(p.status(9).frames_refused, 1);
        assert_eq!(c.refused, 1);
    }

    #[test]
    fn the_console_takes_the_patients_times_into_its_own_clock() {
        let theta = 7_000 * MS as i64;
        let (mut p, mut c, t) = linked(theta, 4 * MS, 4 * MS);
        let mut buf = [0u8; MAX_FRAME];
        let st = p.status(t);
        assert_eq!(st.offset_ns, theta);
        assert_eq!(st.round_trip_ns, 8 * MS);
        let n = p.encode(&st, t, &mut buf).unwrap();
        let Ok(FromPatient::Network(n)) = c.on_frame(&buf[..n], 0) else {
            panic!("network status")
        };
        assert_eq!(n.t_ns, (t as i64 + theta) as u64);
        let s = SafetySample {
            seq: 3,
            t_ns: t + MS,
            ..SafetySample::default()
        };
        let k = p.encode(&s, t + MS, &mut buf).unwrap();
        let Ok(FromPatient::Safety(back)) = c.on_frame(&buf[..k], 0) else {
            panic!("safety")
        };
        assert_eq!(back.t_ns, (t as i64 + MS as i64 + theta) as u64);
        // The instruments' targets and joints cross too, every stamp converted (0 stays 0).
        let mut tg = TargetSample::default();
        tg.header.seq = 9;
        tg.header.t_acquire_ns = t;
        tg.header.t_stage_ns[1] = t + 2 * MS;
        let k = p.encode(&tg, t + 2 * MS, &mut buf).unwrap();
        let Ok(FromPatient::Target(back)) = c.on_frame(&buf[..k], 0) else {
            panic!("target")
        };
        assert_eq!(back.header.seq, 9);
        assert_eq!(back.header.t_acquire_ns, (t as i64 + theta) as u64);
        assert_eq!(
            back.header.t_stage_ns[1],
            (t as i64 + 2 * MS as i64 + theta) as u64
        );
        assert_eq!(back.header.t_stage_ns[2], 0);
        let mut js = JointSample::default();
        js.header.t_stage_ns[2] = t + 3 * MS;
        let k = p.encode(&js, t + 3 * MS, &mut buf).unwrap();
        let Ok(FromPatient::Joints(back)) = c.on_frame(&buf[..k], 0) else {
            panic!("joints")
        };
        assert_eq!(
            back.header.t_stage_ns[2],
            (t as i64 + 3 * MS as i64 + theta) as u64
        );
    }

    proptest! {
        /// The cap's delays are the window's largest round trip halved and rounded up to a
        /// millisecond: never below the true one-way delays of a symmetric link.
        #[test]
        fn the_caps_delays_bound_the_links(d_us in 0u64..200_000, theta in 0i64..1_000_000_000) {
            let (p, _, _) = linked(theta, d_us * 1000, d_us * 1000);
            let (t1, t2) = p.delays_for_cap().unwrap();
            prop_assert_eq!(t1, t2);
            prop_assert!(t1 >= d_us as f64 * 1e-6 - 1e-12);
            prop_assert!(t1 < d_us as f64 * 1e-6 + 1e-3 + 1e-12);
            prop_assert!(t1 >= 1e-3);
        }

        /// Any byte flipped in a master frame: never used.
        #[test]
        fn a_corrupted_master_frame_is_never_used(pos in 0usize..200, bit in 0u8..8) {
            let (mut p, mut c, t) = linked(0, MS, MS);
            let mut buf = [0u8; MAX_FRAME];
            let n = c.encode(&master(1, t), t, &mut buf).unwrap();
            let pos = pos % n;
            buf[pos] ^= 1 << bit;
            prop_assert!(p.on_frame(&buf[..n], t + MS).is_err());
        }
    }
}
