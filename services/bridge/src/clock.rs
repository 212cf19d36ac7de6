//! The link's round trip, one-way delays, jitter and the offset between the two hosts' clocks,
//! from echoed timestamps (the NTP on-wire exchange, RFC 5905 section 8).
//!
//! Each side probes the other every few milliseconds with its send time t1; the other side
//! answers with t1, its receive time t2 and its send time t3; the prober reads its receive
//! time t4. With `theta` the other clock minus this one and `d1`, `d2` the delays there and back:
//!
//! ```text
//!   t2 = t1 + theta + d1        rtt   = (t4 - t1) - (t3 - t2) = d1 + d2
//!   t4 = t3 - theta + d2        theta = ((t2 - t1) + (t3 - t4)) / 2   (exact when d1 = d2)
//! ```
//!
//! Queueing only ever adds delay, so the exchange with the smallest round trip in a window is
//! the least disturbed one; its offset is used ([`LinkEstimator::offset_ns`], the NTP clock
//! filter). A sample from the other side stamped `source_ns` in its clock was sent at
//! `source_ns - theta` here: its age at `now_ns` is [`LinkEstimator::age_ns`], which is the
//! one-way delay T1 (or T2) of that sample. An asymmetric path biases theta by half the
//! asymmetry, and no exchange of timestamps can see it; the round trip T1 + T2, the only way
//! the delays enter the stability criterion (eqs. 33-37), is exact whatever the asymmetry.
//! Jitter is the RFC 3550 estimate: the mean deviation of the transit time between
//! consecutive samples, smoothed by 1/16.
//!
//! Pure: timestamps in, estimates out; no clock read, no IO, no allocation.
//!
//! ```
//! use microhand_bridge::clock::LinkEstimator;
//! let mut l = LinkEstimator::new(64);
//! // The other clock is 5 s ahead; 10 ms each way; the echo leaves 0.1 ms after the probe came.
//! let (theta, d) = (5_000_000_000i64, 10_000_000u64);
//! let t1 = 1_000_000_000u64;
//! let t2 = (t1 + d) as i64 + theta;
//! let t3 = t2 + 100_000;
//! let t4 = (t3 - theta) as u64 + d;
//! l.echo(t1, t2 as u64, t3 as u64, t4).unwrap();
//! assert_eq!(l.round_trip_ns(), Some(2 * d));
//! assert_eq!(l.offset_ns(), Some(theta));
//! // A sample the other side stamped at its time t3 is 10 ms old when it arrives here at t4.
//! assert_eq!(l.age_ns(t3 as u64, t4), Some(d as i64));
//! ```

/// An exchange that cannot be right. Reaction: it is ignored (the estimate keeps the window's
/// other exchanges); counted by the caller.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ClockError {
    /// The echo came back before the probe left, or the other side answered before it received
    /// the probe: a replayed or forged echo, or a clock that jumped.
    #[error("timestamps out of order (t1 {t1}, t2 {t2}, t3 {t3}, t4 {t4})")]
    Order {
        /// Probe sent, here.
        t1: u64,
        /// Probe received, there.
        t2: u64,
        /// Echo sent, there.
        t3: u64,
        /// Echo received, here.
        t4: u64,
    },
}

/// One exchange: round trip and offset, ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
struct Exchange {
    rtt_ns: u64,
    offset_ns: i64,
}

/// Window capacity (exchanges).
pub const MAX_WINDOW: usize = 256;

/// The estimator of one side of the link (module docs).
#[derive(Debug, Clone)]
pub struct LinkEstimator {
    window: [Exchange; MAX_WINDOW],
    len: usize,
    next: usize,
    capacity: usize,
    jitter_ns: f64,
    last_transit_ns: Option<i64>,
    exchanges: u64,
}

impl LinkEstimator {
    /// An estimator over the last `window` exchanges (1..=[`MAX_WINDOW`], clamped): with probes
    /// every 10 ms, 64 is the last 0.64 s.
    pub fn new(window: usize) -> Self {
        Self {
            window: [Exchange::default(); MAX_WINDOW],
            len: 0,
            next: 0,
            capacity: window.clamp(1, MAX_WINDOW),
            jitter_ns: 0.0,
            last_transit_ns: None,
            exchanges: 0,
        }
    }

    /// One echo: probe sent here at `t1`, received there at `t2`, echo sent there at `t3`,
    /// received here at `t4` (each in its own host's clock, ns).
    pub fn echo(&mut self, t1: u64, t2: u64, t3: u64, t4: u64) -> Result<(), ClockError> {
        if t4 < t1 || t3 < t2 || t4 - t1 < t3 - t2 {
            return Err(ClockError::Order { t1, t2, t3, t4 });
        }
        let rtt_ns = (t4 - t1) - (t3 - t2);
        let offset_ns = ((t2 as i128 - t1 as i128) + (t3 as i128 - t4 as i128)) / 2;
        self.window[self.next] = Exchange {
            rtt_ns,
            offset_ns: offset_ns as i64,
        };
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.exchanges += 1;
        Ok(())
    }

    fn best(&self) -> Option<&Exchange> {
        self.window[..self.len].iter().min_by_key(|e| e.rtt_ns)
    }

    /// Smallest round trip in the window, ns (None before the first echo).
    pub fn round_trip_ns(&self) -> Option<u64> {
        self.best().map(|e| e.rtt_ns)
    }

    /// Largest round trip in the window, ns.
    pub fn round_trip_max_ns(&self) -> Option<u64> {
        self.window[..self.len].iter().map(|e| e.rtt_ns).max()
    }

    /// The other clock minus this one, ns, from the least delayed exchange of the window.
    pub fn offset_ns(&self) -> Option<i64> {
        self.best().map(|e| e.offset_ns)
    }

    /// Age at `now_ns` (this clock) of a sample the other side stamped `source_ns` (its
    /// clock), ns: its one-way delay when `now_ns` is its arrival. None before the first echo.
    /// Negative only within the offset's error.
    pub fn age_ns(&self, source_ns: u64, now_ns: u64) -> Option<i64> {
        let theta = self.offset_ns()?;
        Some((now_ns as i128 - (source_ns as i128 - theta as i128)) as i64)
    }

    /// A sample arrived: its source time there and its arrival here. Updates the jitter
    /// (RFC 3550, section 6.4.1) and returns its one-way delay, ns (None before the first
    /// echo).
    pub fn arrival(&mut self, source_ns: u64, arrival_ns: u64) -> Option<i64> {
        let transit = (arrival_ns as i128 - source_ns as i128) as i64;
        if let Some(last) = self.last_transit_ns {
            let d = (transit - last).unsigned_abs() as f64;
            self.jitter_ns += (d - self.jitter_ns) / 16.0;
        }
        self.last_transit_ns = Some(transit);
        self.age_ns(source_ns, arrival_ns)
    }

    /// Interarrival jitter, ns (RFC 3550).
    pub fn jitter_ns(&self) -> f64 {
        self.jitter_ns
    }

    /// Exchanges accepted since the start.
    pub fn exchanges(&self) -> u64 {
        self.exchanges
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use proptest::prelude::*;

    /// One exchange over a link with delays d1 there and d2 back, the other clock `theta`
    /// ahead, probing at t1 and answering after `hold`.
    fn exchange(l: &mut LinkEstimator, t1: u64, theta: i64, d1: u64, d2: u64, hold: u64) {
        let t2 = ((t1 + d1) as i64 + theta) as u64;
        let t3 = t2 + hold;
        let t4 = (t3 as i64 - theta) as u64 + d2;
        l.echo(t1, t2, t3, t4).unwrap();
    }

    #[test]
    fn queueing_delay_does_not_bias_the_offset() {
        let mut l = LinkEstimator::new(16);
        let theta = -3_000_000_000;
        // 20 ms each way at best; most exchanges queued up to 15 ms longer in one direction.
        for k in 0..16u64 {
            let extra = if k == 7 { 0 } else { 1_000_000 * (k % 15 + 1) };
            exchange(
                &mut l,
                10_000_000_000 + k * 10_000_000,
                theta,
                20_000_000 + extra,
                20_000_000,
                50_000,
            );
        }
        assert_eq!(l.round_trip_ns(), Some(40_000_000));
        assert_eq!(l.offset_ns(), Some(theta));
        assert_eq!(l.round_trip_max_ns(), Some(40_000_000 + 15_000_000));
    }

    #[test]
    fn the_window_forgets_old_exchanges() {
        let mut l = LinkEstimator::new(4);
        exchange(&mut l, 1_000_000, 0, 1_000, 1_000, 0);
        for k in 1..=4 {
            exchange(
                &mut l,
                1_000_000 + k * 1_000_000,
                0,
                20_000_000,
                20_000_000,
                0,
            );
        }
        // The 2 us round trip left the window: the link is slower now.
        assert_eq!(l.round_trip_ns(), Some(40_000_000));
    }

    #[test]
    fn impossible_exchanges_are_refused() {
        let mut l = LinkEstimator::new(8);
        assert!(
            l.echo(100, 50, 40, 200).is_err(),
            "answered before received"
        );
        assert!(
            l.echo(100, 0, 500, 200).is_err(),
            "held longer than the round trip"
        );
        assert!(l.echo(100, 0, 0, 50).is_err(), "back before sent");
        assert_eq!(l.round_trip_ns(), None);
        assert_eq!(l.age_ns(1, 2), None);
    }

    #[test]
    fn jitter_follows_the_transit_variation() {
        let mut l = LinkEstimator::new(8);
        exchange(&mut l, 0, 0, 1_000_000, 1_000_000, 0);
        // Transit alternating 10 and 12 ms: |D| = 2 ms every sample, J converges to it.
        for k in 0..400u64 {
            let src = 1_000_000_000 + k * 1_000_000;
            let d = if k % 2 == 0 { 10_000_000 } else { 12_000_000 };
            l.arrival(src, src + d);
        }
        assert!(
            (l.jitter_ns() - 2_000_000.0).abs() < 1_000.0,
            "{}",
            l.jitter_ns()
        );
    }

    proptest! {
        /// On a symmetric path the offset and every sample's one-way delay are exact, whatever
        /// the clocks and the delay; an asymmetric one biases the offset by half the asymmetry
        /// and leaves the round trip exact.
        #[test]
        fn symmetric_paths_give_the_exact_offset_and_delay(
            theta in -1_000_000_000_000i64..1_000_000_000_000,
            d in 0u64..500_000_000,
            asym in 0u64..50_000_000,
            hold in 0u64..5_000_000,
        ) {
            let t1 = 2_000_000_000_000u64;
            let mut l = LinkEstimator::new(8);
            exchange(&mut l, t1, theta, d, d, hold);
            prop_assert_eq!(l.offset_ns(), Some(theta));
            let src = (t1 as i64 + theta) as u64;
            prop_assert_eq!(l.age_ns(src, t1 + d), Some(d as i64));
            let mut a = LinkEstimator::new(8);
            exchange(&mut a, t1, theta, d + asym, d, hold);
            prop_assert_eq!(a.round_trip_ns(), Some(2 * d + asym));
            let bias = a.offset_ns().unwrap() - theta;
            prop_assert!((bias - (asym / 2) as i64).abs() <= 1);
        }
    }
}
