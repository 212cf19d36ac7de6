//! A user-space link emulator: what `netem` does in a kernel that has it (these machines' does
//! not). Each datagram entering the link is dropped with probability `loss`, or delayed by
//! `delay` plus a uniform jitter in `[-jitter, +jitter]`; a datagram never overtakes the one
//! before it (a path, not a spray: as netem with a rate limit), so jitter shows as bunching.
//! Losses are independent, or come in bursts (`loss_burst` > 1: the Gilbert model, netem's
//! `loss gemodel` with no loss in the good state and every datagram lost in the bad one, which
//! lasts `loss_burst` datagrams on average), as a congested or radio path loses them.
//!
//! [`LinkModel`] is the pure schedule (arrival in, release time or drop out; seeded, so a test
//! is repeatable); [`relay`] is the process around it: a UDP relay between two sockets, one
//! schedule per direction, used by the two-host tests between their network namespaces.
//!
//! ```
//! use microhand_bridge::link::{LinkModel, LinkParams};
//! let p = LinkParams { delay_ns: 20_000_000, jitter_ns: 0, loss: 0.0, loss_burst: 1.0, seed: 1 };
//! let mut l = LinkModel::new(p).unwrap();
//! assert_eq!(l.admit(1_000), Some(20_001_000));
//! ```

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use std::collections::VecDeque;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// A link's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkParams {
    /// Fixed one-way delay, ns (0..=10 s).
    pub delay_ns: u64,
    /// Jitter amplitude, ns: uniform in `[-jitter, +jitter]` around the delay (at most the delay).
    pub jitter_ns: u64,
    /// Share of the datagrams lost, 0..1 (0..=0.5 with bursts).
    pub loss: f64,
    /// Mean length of a burst of losses, datagrams (1..=100000; 1 = independent losses).
    pub loss_burst: f64,
    /// Seed of the loss and jitter draws.
    pub seed: u64,
}

/// Parameters a link cannot have. Reaction: the emulator does not start.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum LinkError {
    /// Delay above 10 s.
    #[error("delay {0} ns is above 10 s")]
    Delay(u64),
    /// Jitter larger than the delay (a datagram would leave before it came).
    #[error("jitter {jitter_ns} ns is larger than the delay {delay_ns} ns")]
    Jitter {
        /// The jitter.
        jitter_ns: u64,
        /// The delay.
        delay_ns: u64,
    },
    /// Loss not a probability in 0..1.
    #[error("loss {0} is not within 0..1")]
    Loss(f64),
    /// Burst length not within 1..=100000 datagrams, or bursts with a loss above 0.5 (the good
    /// state would have to last less than one datagram).
    #[error(
        "loss burst {burst} datagrams with loss {loss}: the burst must be 1..=100000 and, above 1, the loss at most 0.5"
    )]
    Burst {
        /// The mean burst length.
        burst: f64,
        /// The loss share.
        loss: f64,
    },
}

/// The schedule of one direction of a link (module docs).
#[derive(Debug)]
pub struct LinkModel {
    p: LinkParams,
    rng: StdRng,
    last_release_ns: u64,
    admitted: u64,
    dropped: u64,
    /// Gilbert model: in the bad state (every datagram lost).
    bad: bool,
    /// Good -> bad and bad -> good transition probabilities per datagram.
    to_bad: f64,
    to_good: f64,
}

impl LinkModel {
    /// A link with these parameters, checked.
    pub fn new(p: LinkParams) -> Result<Self, LinkError> {
        if p.delay_ns > 10_000_000_000 {
            return Err(LinkError::Delay(p.delay_ns));
        }
        if p.jitter_ns > p.delay_ns {
            return Err(LinkError::Jitter {
                jitter_ns: p.jitter_ns,
                delay_ns: p.delay_ns,
            });
        }
        if !(0.0..1.0).contains(&p.loss) {
            return Err(LinkError::Loss(p.loss));
        }
        let b = p.loss_burst;
        if !(1.0..=100_000.0).contains(&b) || (b > 1.0 && p.loss > 0.5) {
            return Err(LinkError::Burst {
                burst: b,
                loss: p.loss,
            });
        }
        // Stationary share of the bad state: to_bad / (to_bad + to_good) = loss.
        let to_good = 1.0 / b;
        let to_bad = p.loss * to_good / (1.0 - p.loss);
        Ok(Self {
            p,
            rng: StdRng::seed_from_u64(p.seed),
            last_release_ns: 0,
            admitted: 0,
            dropped: 0,
            bad: false,
            to_bad,
            to_good,
        })
    }

    /// A datagram entering the link at `arrival_ns`: its release time, or None if it is lost.
    pub fn admit(&mut self, arrival_ns: u64) -> Option<u64> {
        let lost = if self.p.loss <= 0.0 {
            false
        } else if self.p.loss_burst > 1.0 {
            let flip = if self.bad { self.to_good } else { self.to_bad };
            if self.rng.random_bool(flip) {
                self.bad = !self.bad;
            }
            self.bad
        } else {
            self.rng.random_bool(self.p.loss)
        };
        if lost {
            self.dropped += 1;
            return None;
        }
        let j = if self.p.jitter_ns > 0 {
            let j = self.p.jitter_ns as i64;
            self.rng.random_range(-j..=j)
        } else {
            0
        };
        let release = (arrival_ns + self.p.delay_ns).saturating_add_signed(j);
        let release = release.max(self.last_release_ns).max(arrival_ns);
        self.last_release_ns = release;
        self.admitted += 1;
        Some(release)
    }

    /// Datagrams passed (scheduled) so far.
    pub fn admitted(&self) -> u64 {
        self.admitted
    }

    /// Datagrams lost so far.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }
}

/// What a relay did, per direction (a to b, b to a).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RelayStats {
    /// Datagrams forwarded.
    pub forwarded: [u64; 2],
    /// Datagrams lost on purpose.
    pub dropped: [u64; 2],
    /// Datagrams that met the link cut (not forwarded, not counted in `dropped`).
    pub cut: [u64; 2],
}

/// Requests to cut the link (both directions: every datagram that arrives is discarded, and
/// those in flight too) and to restore it; set from outside (`microhand link` sets them on
/// SIGUSR1 and SIGUSR2), consumed by the relay within one poll.
#[derive(Debug, Default)]
pub struct Switch {
    /// Cut the link.
    pub cut: std::sync::Arc<AtomicBool>,
    /// Restore it.
    pub restore: std::sync::Arc<AtomicBool>,
}

/// Relays datagrams between `a` (bound here, where side A sends) and `b_peer` (side B's
/// address, reached from `b`, bound here too) through one [`LinkModel`] per direction, until
/// `stop` is set: what side A sends to `a` goes to `b_peer`, what comes back to `b` goes to
/// the last address A sent from. The sockets poll every 200 us; a datagram is released within
/// that of its scheduled time.
pub fn relay(
    a: &UdpSocket,
    b: &UdpSocket,
    b_peer: SocketAddr,
    params: [LinkParams; 2],
    stop: &AtomicBool,
    switch: &Switch,
) -> Result<RelayStats, std::io::Error> {
    let invalid = |e: LinkError| std::io::Error::new(std::io::ErrorKind::InvalidInput, e);
    let mut models = [
        LinkModel::new(params[0]).map_err(invalid)?,
        LinkModel::new(params[1]).map_err(invalid)?,
    ];
    for s in [a, b] {
        s.set_nonblocking(true)?;
    }
    let start = Instant::now();
    let now = || start.elapsed().as_nanos() as u64;
    let mut queue: [VecDeque<(u64, Vec<u8>)>; 2] = [VecDeque::new(), VecDeque::new()];
    let mut a_peer: Option<SocketAddr> = None;
    let mut stats = RelayStats::default();
    let mut buf = vec![0u8; 65_536];
    let mut is_cut = false;
    while !stop.load(Ordering::Relaxed) {
        if switch.cut.swap(false, Ordering::Relaxed) {
            is_cut = true;
            for dir in 0..2 {
                stats.cut[dir] += queue[dir].len() as u64;
                queue[dir].clear();
            }
        }
        if switch.restore.swap(false, Ordering::Relaxed) {
            is_cut = false;
        }
        let mut busy = false;
        // Intake.
        for (dir, sock) in [(0usize, a), (1, b)] {
            loop {
                match sock.recv_from(&mut buf) {
                    Ok((n, from)) => {
                        busy = true;
                        if dir == 0 {
                            a_peer = Some(from);
                        }
                        if is_cut {
                            stats.cut[dir] += 1;
                            continue;
                        }
                        match models[dir].admit(now()) {
                            Some(t) => queue[dir].push_back((t, buf[..n].to_vec())),
                            None => stats.dropped[dir] += 1,
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                    Err(e) => return Err(e),
                }
            }
        }
        // Release what is due.
        let t = now();
        for dir in 0..2 {
            while queue[dir].front().is_some_and(|(due, _)| *due <= t) {
                let Some((_, d)) = queue[dir].pop_front() else {
                    break;
                };
                let (sock, to) = if dir == 0 {
                    (b, Some(b_peer))
                } else {
                    (a, a_peer)
                };
                if let Some(to) = to {
                    // A full socket buffer or an unreachable peer is the link's loss too.
                    if sock.send_to(&d, to).is_ok() {
                        stats.forwarded[dir] += 1;
                    } else {
                        stats.dropped[dir] += 1;
                    }
                }
                busy = true;
            }
        }
        if !busy {
            // Until a socket is readable or the next datagram is due (at most 1 ms, so that a
            // stop request is seen): the emulator adds its delay, not its polling period.
            let next = queue
                .iter()
                .filter_map(|q| q.front().map(|(due, _)| *due))
                .min()
                .map_or(1_000_000, |due| due.saturating_sub(now()).min(1_000_000));
            wait_readable(&[a, b], next);
        }
    }
    Ok(stats)
}

/// Blocks until one of `socks` is readable or `timeout_ns` passed (`ppoll`: nanosecond
/// timeouts on high-resolution timers, where `poll`'s are whole milliseconds).
fn wait_readable(socks: &[&UdpSocket], timeout_ns: u64) {
    use std::os::fd::AsRawFd;
    let mut fds = [libc::pollfd {
        fd: -1,
        events: libc::POLLIN,
        revents: 0,
    }; 2];
    for (f, s) in fds.iter_mut().zip(socks) {
        f.fd = s.as_raw_fd();
    }
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    let n = socks.len().min(fds.len()) as libc::nfds_t;
    // SAFETY: `fds` holds `n` valid pollfd entries on descriptors the caller's sockets own for
    // the duration of the call; `ts` is a valid timespec; no signal mask change.
    unsafe {
        libc::ppoll(fds.as_mut_ptr(), n, &ts, core::ptr::null());
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use std::time::Duration;

    fn params(delay_ms: u64, jitter_ms: u64, loss: f64) -> LinkParams {
        LinkParams {
            delay_ns: delay_ms * 1_000_000,
            jitter_ns: jitter_ms * 1_000_000,
            loss,
            loss_burst: 1.0,
            seed: 7,
        }
    }

    /// Lengths of the runs of consecutive losses.
    fn bursts(lost: &[bool]) -> Vec<usize> {
        let mut out = Vec::new();
        let mut run = 0;
        for l in lost {
            if *l {
                run += 1;
            } else if run > 0 {
                out.push(run);
                run = 0;
            }
        }
        out
    }

    #[test]
    fn bursty_loss_keeps_the_share_and_lengthens_the_runs() {
        let lost = |burst: f64| {
            let mut l = LinkModel::new(LinkParams {
                loss_burst: burst,
                ..params(1, 0, 0.05)
            })
            .unwrap();
            (0..400_000u64)
                .map(|k| l.admit(k).is_none())
                .collect::<Vec<_>>()
        };
        for burst in [1.0, 20.0] {
            let v = lost(burst);
            let share = v.iter().filter(|l| **l).count() as f64 / v.len() as f64;
            assert!((share - 0.05).abs() < 0.01, "burst {burst}: share {share}");
            let runs = bursts(&v);
            let mean = runs.iter().sum::<usize>() as f64 / runs.len() as f64;
            // Independent losses: runs of 1/(1-p) = 1.05; Gilbert: the configured mean.
            let want = if burst > 1.0 { burst } else { 1.0 / 0.95 };
            assert!(
                (mean - want).abs() < 0.15 * want,
                "burst {burst}: mean run {mean}, want {want}"
            );
        }
    }

    #[test]
    fn delay_and_jitter_stay_in_their_band_and_keep_the_order() {
        let mut l = LinkModel::new(params(20, 2, 0.0)).unwrap();
        let mut last = 0;
        let (mut lo, mut hi) = (u64::MAX, 0);
        for k in 0..10_000u64 {
            let at = k * 1_000_000;
            let r = l.admit(at).unwrap();
            assert!(r >= last, "reordered");
            last = r;
            lo = lo.min(r - at);
            hi = hi.max(r - at);
        }
        assert!(
            lo >= 18_000_000 && hi <= 22_000_000 + 1_000_000,
            "{lo} {hi}"
        );
        assert!(hi - lo > 3_000_000, "no jitter: {lo} {hi}");
    }

    #[test]
    fn loss_is_the_configured_share_and_repeatable() {
        let run = || {
            let mut l = LinkModel::new(params(1, 0, 0.05)).unwrap();
            let lost: Vec<bool> = (0..20_000u64).map(|k| l.admit(k).is_none()).collect();
            (lost, l.dropped(), l.admitted())
        };
        let (a, dropped, admitted) = run();
        assert_eq!(dropped + admitted, 20_000);
        let share = dropped as f64 / 20_000.0;
        assert!((share - 0.05).abs() < 0.006, "{share}");
        assert_eq!(run().0, a, "same seed, same losses");
    }

    #[test]
    fn impossible_links_are_refused() {
        assert!(matches!(
            LinkModel::new(params(1, 2, 0.0)),
            Err(LinkError::Jitter { .. })
        ));
        assert!(matches!(
            LinkModel::new(params(1, 0, 1.0)),
            Err(LinkError::Loss(_))
        ));
        assert!(matches!(
            LinkModel::new(params(1, 0, f64::NAN)),
            Err(LinkError::Loss(_))
        ));
        assert!(matches!(
            LinkModel::new(params(20_000, 0, 0.0)),
            Err(LinkError::Delay(_))
        ));
        for (burst, loss) in [(0.5, 0.05), (f64::NAN, 0.05), (2e5, 0.05), (10.0, 0.6)] {
            assert!(
                matches!(
                    LinkModel::new(LinkParams {
                        loss_burst: burst,
                        ..params(1, 0, loss)
                    }),
                    Err(LinkError::Burst { .. })
                ),
                "{burst} {loss}"
            );
        }
    }

    /// The relay on loopback: both directions pass, each datagram no earlier than the delay.
    #[test]
    fn the_relay_delays_both_directions() {
        let a = UdpSocket::bind("127.0.0.1:0").unwrap();
        let b = UdpSocket::bind("127.0.0.1:0").unwrap();
        let side_a = UdpSocket::bind("127.0.0.1:0").unwrap();
        let side_b = UdpSocket::bind("127.0.0.1:0").unwrap();
        side_b
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        side_a
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        let (a_addr, b_peer) = (a.local_addr().unwrap(), side_b.local_addr().unwrap());
        let stop = AtomicBool::new(false);
        let p = params(15, 0, 0.0);
        std::thread::scope(|s| {
            let h = s.spawn(|| relay(&a, &b, b_peer, [p, p], &stop, &Switch::default()));
            let mut buf = [0u8; 64];
            for k in 0..5u8 {
                let sent = Instant::now();
                side_a.send_to(&[k; 8], a_addr).unwrap();
                let (n, from) = side_b.recv_from(&mut buf).unwrap();
                assert!(sent.elapsed() >= Duration::from_millis(15));
                assert_eq!(&buf[..n], &[k; 8]);
                let back = Instant::now();
                side_b.send_to(&[k + 100; 4], from).unwrap();
                let (n, _) = side_a.recv_from(&mut buf).unwrap();
                assert!(back.elapsed() >= Duration::from_millis(15));
                assert_eq!(&buf[..n], &[k + 100; 4]);
            }
            stop.store(true, Ordering::Relaxed);
            let st = h.join().unwrap().unwrap();
            assert_eq!(st.forwarded, [5, 5]);
            assert_eq!(st.dropped, [0, 0]);
        });
    }
}
