//! Clocks. Only the thin process shells read clocks; the pure `step` functions take time as input.

/// `CLOCK_MONOTONIC` now, nanoseconds.
pub fn monotonic_ns() -> u64 {
    read(libc::CLOCK_MONOTONIC)
}

/// `CLOCK_REALTIME` now, nanoseconds since the Unix epoch (wall clock, as candump writes).
pub fn realtime_ns() -> u64 {
    read(libc::CLOCK_REALTIME)
}

fn read(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; clock_gettime only writes to it.
    let rc = unsafe { libc::clock_gettime(clock, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

/// Sleeps until the absolute `CLOCK_MONOTONIC` time `deadline_ns` (`clock_nanosleep` with
/// `TIMER_ABSTIME`: no drift, unlike a relative sleep or a WaitSet interval, which rounds up to
/// whole milliseconds). Returns early on a signal; the caller re-checks its termination flag.
pub fn sleep_until_ns(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: `ts` is a valid timespec; the remaining-time pointer may be null with TIMER_ABSTIME.
    unsafe {
        libc::clock_nanosleep(
            libc::CLOCK_MONOTONIC,
            libc::TIMER_ABSTIME,
            &ts,
            core::ptr::null_mut(),
        );
    }
}

/// A monitor's own clock: `CLOCK_MONOTONIC` minus the time the monitor itself could not run.
///
/// A deadline a monitor checks (the watchdog's stage deadlines, a simulated drive's SYNC
/// timeout) measures the monitored process, not the monitor. When the monitor's own wake-up is
/// late by more than `slack_ns` (the host did not schedule it: a whole-VM stall freezes the
/// monitored processes too), the excess is not counted: deadlines run on
/// [`MonitorClock::now`], and a timestamp taken by another process converts with
/// [`MonitorClock::at`]. A monitored process that hangs while the monitor runs is detected as
/// before; one that hangs during a monitor stall is detected the same monitor-time later.
///
/// ```
/// use microhand_types::time::MonitorClock;
/// let mut c = MonitorClock::new(250_000);
/// c.tick(1_000_000, 1_100_000);               // 100 µs late: within the slack
/// assert_eq!(c.now(1_100_000), 1_100_000);
/// c.tick(1_250_000, 6_250_000);               // 5 ms late: a stall of 4.75 ms
/// assert_eq!(c.now(6_250_000), 1_500_000);
/// assert_eq!(c.at(1_200_000), 1_200_000);     // stamped before the stall
/// assert_eq!(c.at(6_200_000), 1_450_000);     // stamped after it
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MonitorClock {
    slack_ns: u64,
    stalled_ns: u64,
    stalled_before_ns: u64,
    scheduled_ns: u64,
}

impl MonitorClock {
    /// A clock that ignores wake-up lateness up to `slack_ns` (normal scheduling jitter).
    pub fn new(slack_ns: u64) -> Self {
        Self {
            slack_ns,
            stalled_ns: 0,
            stalled_before_ns: 0,
            scheduled_ns: 0,
        }
    }

    /// Records a wake-up scheduled for `scheduled_ns` that happened at `now_ns`; returns the
    /// stall it added (lateness beyond the slack), ns.
    pub fn tick(&mut self, scheduled_ns: u64, now_ns: u64) -> u64 {
        let stall = now_ns
            .saturating_sub(scheduled_ns)
            .saturating_sub(self.slack_ns);
        self.stalled_before_ns = self.stalled_ns;
        self.stalled_ns = self.stalled_ns.saturating_add(stall);
        self.scheduled_ns = scheduled_ns;
        stall
    }

    /// Monitor time at `now_ns`.
    pub fn now(&self, now_ns: u64) -> u64 {
        now_ns.saturating_sub(self.stalled_ns)
    }

    /// Monitor time of a timestamp `t_ns` taken since the previous tick: a stamp from before
    /// the last wake-up's scheduled time predates its stall.
    pub fn at(&self, t_ns: u64) -> u64 {
        if t_ns <= self.scheduled_ns {
            t_ns.saturating_sub(self.stalled_before_ns)
        } else {
            t_ns.saturating_sub(self.stalled_ns)
        }
    }

    /// Total stall not counted so far, ns.
    pub fn stalled_ns(&self) -> u64 {
        self.stalled_ns
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn monitor_clock_discounts_only_its_own_stalls() {
        let mut c = super::MonitorClock::new(100);
        // On time: monitor time is monotonic time.
        assert_eq!(c.tick(1_000, 1_050), 0);
        assert_eq!(c.now(1_050), 1_050);
        // A stage that stopped publishing at 1_000 while the monitor runs on time: stale
        // exactly as on the monotonic clock.
        assert_eq!(c.tick(2_000, 2_000), 0);
        assert_eq!(c.now(2_000) - c.at(1_000), 1_000);
        // A 10_000 ns stall of the monitor: not counted against a stamp from before it...
        assert_eq!(c.tick(3_000, 13_000), 9_900);
        assert_eq!(c.now(13_000) - c.at(2_500), 600);
        // ...nor against a stamp from after it.
        assert_eq!(c.now(13_000) - c.at(12_900), 100);
        assert_eq!(c.stalled_ns(), 9_900);
    }
    use super::*;

    #[test]
    fn monotonic_is_monotonic_and_sleep_waits() {
        let a = monotonic_ns();
        sleep_until_ns(a + 2_000_000);
        let b = monotonic_ns();
        assert!(b >= a + 2_000_000, "slept {} ns", b - a);
        assert!(realtime_ns() > 1_600_000_000_000_000_000);
    }
}
