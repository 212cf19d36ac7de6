//! How a downstream stage waits for its input: `pipeline.wait_strategy`.
//!
//! * **event**: block on the inlet's wake-up (an iceoryx2 listener, a socket) until the
//!   producer's notification or the deadline.
//! * **poll window**: the master paces the pipeline on absolute deadlines, so the next sample's
//!   acquisition is predictable: the lower envelope of the acquisition times seen (the master's
//!   wake-up is late, never early) plus one period. Its arrival here is that plus this stage's
//!   lag behind the acquisition (the lower envelope of the lags seen, so that the stages of one
//!   chain open their windows one after the other instead of all polling at once). The stage
//!   does its sample-independent work (`prepare`: side inputs) half a cycle before, sleeps (on
//!   its wake-up, so an early sample still wakes it) until `poll_window_us` before the
//!   arrival, then polls the inlet's shared-memory queue until the sample is there or
//!   `poll_budget_us` past the prediction. Then, or with no prediction (start, a stopped
//!   master), it falls back to the event wait, so a late or missing sample is handled as with
//!   `event`: same deadlines. Producers keep notifying, so the fallback always works.
//!
//! With priorities falling along the chain (`pipeline.chain_priority_step`), a stage that has
//! published steps down below every chain stage for its bookkeeping ([`Waiter::hand_over`]) and
//! back up before its next wait, so the rest of the chain runs first. Nothing here allocates;
//! the clock and the scheduler are parameters, so every window, budget and fallback is tested
//! with a fake clock (see the tests).

use crate::clock::Clock;
use crate::transport::Inlet;
use microhand_types::config::{Config, WaitStrategy};
use microhand_types::sample::{Header, Message};

/// Upward drift of a stage's lag estimate per sample, ns (1 µs per 40 cycles).
const LAG_DRIFT_NS: u64 = 25;

/// Priority changes and yields, so that tests can run the waiter without touching the real
/// scheduler.
pub trait Scheduler {
    /// This process to SCHED_FIFO at `priority`.
    fn set_fifo(&mut self, priority: u32);
    /// Gives the CPU to a runnable thread of the same priority.
    fn yield_now(&mut self);
}

/// The real scheduler (`sched_setscheduler`, `sched_yield`).
#[derive(Debug, Clone, Copy, Default)]
pub struct Os;

impl Scheduler for Os {
    fn set_fifo(&mut self, priority: u32) {
        crate::process::set_fifo(priority);
    }

    fn yield_now(&mut self) {
        // SAFETY: sched_yield has no preconditions.
        unsafe {
            libc::sched_yield();
        }
    }
}

/// What a wait did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Wait {
    /// A sample may be there (found by polling, or woken by its notification).
    pub woke: bool,
    /// The `prepare` closure ran.
    pub prepared: bool,
}

/// The wait of one stage (see the module docs).
#[derive(Debug, Clone)]
pub struct Waiter {
    strategy: WaitStrategy,
    period_ns: u64,
    window_ns: u64,
    budget_ns: u64,
    next_cycle_ns: Option<u64>,
    lag_ns: Option<u64>,
    /// This stage's SCHED_FIFO priority and the one it steps down to after publishing, or None
    /// (one priority for all: yield instead).
    demotion: Option<(u32, u32)>,
    demoted: bool,
    /// Poll in the window (false for an event-driven stage above the chain).
    spin: bool,
    /// The consumer of this stage's output waits on its event: notify before stepping down.
    notify_first: bool,
    /// Waits that found the sample by polling.
    pub polled: u64,
    /// Waits whose poll budget ran out (then waited on the event).
    pub fallbacks: u64,
}

impl Waiter {
    /// The waiter of chain stage `stage` ([`microhand_types::sample::stage`] index; None for a
    /// process off the chain: event waits only). `pollable`: the transport's queues can be
    /// polled without a system call (else the strategy is `event`).
    pub fn new(cfg: &Config, stage: Option<usize>, priority: u32, pollable: bool) -> Self {
        use microhand_types::sample::stage::{EGRESS, TENDON};
        let p = &cfg.pipeline;
        let graded = p.realtime_priority > 0 && p.chain_priority_step > 0 && stage.is_some();
        let demotion = graded.then_some((priority, p.realtime_priority));
        let above = graded && p.egress_above_chain;
        let spin = !(above && stage.is_some_and(|s| s >= EGRESS));
        let notify_first = above && stage == Some(TENDON);
        let strategy = if pollable && stage.is_some() {
            p.wait_strategy
        } else {
            WaitStrategy::Event
        };
        Self {
            strategy,
            period_ns: cfg.cycle_ns(),
            window_ns: u64::from(p.poll_window_us) * 1000,
            budget_ns: u64::from(p.poll_budget_us) * 1000,
            next_cycle_ns: None,
            lag_ns: None,
            demotion,
            demoted: false,
            spin,
            notify_first,
            polled: 0,
            fallbacks: 0,
        }
    }

    /// The strategy in force.
    pub fn strategy(&self) -> WaitStrategy {
        self.strategy
    }

    /// The predicted time of the next master cycle (its publish stamp), if any.
    pub fn next_cycle_ns(&self) -> Option<u64> {
        self.next_cycle_ns
    }

    /// Learns the master's cycle phase from the header of a sample just taken, received at
    /// `now_ns` (call in order, for every sample).
    pub fn observe(&mut self, h: &Header, now_ns: u64) {
        // The master's publish stamp is its cycle's phase on this host (the acquisition time of
        // a sample bridged from another host is that host's, converted: not this grid).
        let t = match h.t_stage_ns[microhand_types::sample::stage::MASTER] {
            0 => h.t_acquire_ns,
            t => t,
        };
        if t == 0 {
            return;
        }
        // This stage's lag behind the acquisition: the lower envelope of what it saw, rising
        // slowly so that it follows a chain that became slower.
        let lag = now_ns.saturating_sub(t).min(self.period_ns / 2);
        self.lag_ns = Some(match self.lag_ns {
            Some(l) => (l + LAG_DRIFT_NS).min(lag),
            None => lag,
        });
        let tolerance = self.period_ns / 4;
        let scheduled = match self.next_cycle_ns {
            // On the predicted grid, woken late: keep the grid.
            Some(p) if t >= p && t - p < tolerance => p,
            // Earlier than predicted (the previous one was late): the grid moves down.
            Some(p) if t < p && p - t < tolerance => t,
            // First sample, a skipped cycle, a restarted master: re-phase.
            _ => t,
        };
        self.next_cycle_ns = Some(scheduled.saturating_add(self.period_ns));
    }

    /// Waits until `inlet` has a sample or until the absolute time `limit_ns`, running
    /// `prepare` (the sample-independent work) half a cycle before the predicted cycle if the
    /// sample is not there yet. `prepare` runs at most once, and only in the poll window
    /// ([`Wait::prepared`]; if not, the caller does that work itself).
    pub fn wait<M: Message, C: Clock, S: Scheduler>(
        &mut self,
        clock: &C,
        sched: &mut S,
        inlet: &mut impl Inlet<M>,
        limit_ns: u64,
        prepare: impl FnOnce(),
    ) -> Wait {
        let mut prepared = false;
        self.restore_priority(sched);
        if self.strategy == WaitStrategy::PollWindow
            && let Some(cycle) = self.next_cycle_ns
        {
            let next = cycle + self.lag_ns.unwrap_or(0);
            let start = next.saturating_sub(self.window_ns);
            let stop = next.saturating_add(self.budget_ns).min(limit_ns);
            let prepare_at = cycle.saturating_sub(self.period_ns / 2).min(start);
            if clock.now_ns() < stop {
                sleep_until_or_sample(clock, inlet, prepare_at);
                if !inlet.has_samples() {
                    prepare();
                    prepared = true;
                }
                if !self.spin {
                    return event_wait(clock, inlet, limit_ns, prepared);
                }
                sleep_until_or_sample(clock, inlet, start);
                loop {
                    if inlet.has_samples() {
                        self.polled += 1;
                        return Wait {
                            woke: true,
                            prepared,
                        };
                    }
                    if clock.now_ns() >= stop {
                        break;
                    }
                    if self.demotion.is_some() {
                        // Priorities fall along the chain: the producer preempts this poll when
                        // it wakes, and nothing this poll could yield to needs the CPU.
                        core::hint::spin_loop();
                    } else {
                        // One priority: let the producer (queued behind) run.
                        sched.yield_now();
                    }
                }
                self.fallbacks += 1;
            }
        }
        event_wait(clock, inlet, limit_ns, prepared)
    }

    /// After publishing: [`Waiter::hand_over`] and the notification, in the order that puts the
    /// consumer on the CPU first (a polling consumer needs no notification, an event-driven one
    /// needs it before this process steps down).
    pub fn hand_over_and_notify<S: Scheduler>(&mut self, sched: &mut S, notify: impl FnOnce()) {
        if self.notify_first {
            notify();
            self.hand_over(sched);
        } else {
            self.hand_over(sched);
            notify();
        }
    }

    /// Back at this stage's chain priority after [`Waiter::hand_over`] stepped it down (done by
    /// [`Waiter::wait`]; a clock-paced stage calls it before its sleep).
    pub fn restore_priority<S: Scheduler>(&mut self, sched: &mut S) {
        if self.demoted
            && let Some((high, _)) = self.demotion
        {
            sched.set_fifo(high);
            self.demoted = false;
        }
    }

    /// After publishing a sample in the poll-window strategy: gives the CPU to the (polling)
    /// consumer at once, before this process's own bookkeeping and the wake-up notification.
    /// With one priority for the chain: a yield. With priorities falling along the chain: this
    /// process steps down below every chain stage until its next wait. A no-op for `event`.
    pub fn hand_over<S: Scheduler>(&mut self, sched: &mut S) {
        if self.strategy != WaitStrategy::PollWindow {
            return;
        }
        match self.demotion {
            Some((_, low)) => {
                sched.set_fifo(low);
                self.demoted = true;
            }
            None => sched.yield_now(),
        }
    }

    /// After the cycle's output is published: consumes the wake-ups the producer sent while this
    /// stage polled (so that the fallback event wait does not return at once for an old one).
    pub fn done<M: Message>(&self, inlet: &mut impl Inlet<M>) {
        if self.strategy == WaitStrategy::PollWindow {
            inlet.clear_events();
        }
    }
}

fn event_wait<M: Message, C: Clock>(
    clock: &C,
    inlet: &mut impl Inlet<M>,
    limit_ns: u64,
    prepared: bool,
) -> Wait {
    let now = clock.now_ns();
    let woke = if now >= limit_ns {
        inlet.has_samples()
    } else {
        inlet.wait(limit_ns - now) || inlet.has_samples()
    };
    Wait { woke, prepared }
}

/// Sleeps until `deadline_ns` on the inlet's wake-up: a sample's notification ends the sleep at
/// once (a mispredicted phase costs nothing), a stale one (sent after this stage had already
/// polled its sample) only restarts it.
fn sleep_until_or_sample<M: Message, C: Clock>(
    clock: &C,
    inlet: &mut impl Inlet<M>,
    deadline_ns: u64,
) {
    let mut now = clock.now_ns();
    while now < deadline_ns && !inlet.has_samples() {
        inlet.wait(deadline_ns - now);
        now = clock.now_ns();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::FakeClock;
    use microhand_types::sample::MasterSample;

    /// An inlet whose samples arrive at given fake times; waiting advances the fake clock.
    struct Scripted {
        clock: FakeClock,
        arrivals: Vec<u64>,
        queued: usize,
        polls: u64,
    }

    impl Scripted {
        fn deliver(&mut self) {
            let now = self.clock.now_ns();
            while self.arrivals.first().is_some_and(|t| *t <= now) {
                self.arrivals.remove(0);
                self.queued += 1;
            }
        }
    }

    impl Inlet<MasterSample> for Scripted {
        fn receive(&mut self) -> Option<MasterSample> {
            self.deliver();
            if self.queued > 0 {
                self.queued -= 1;
                Some(MasterSample::default())
            } else {
                None
            }
        }
        fn has_samples(&self) -> bool {
            // Polling costs 1 µs of fake time.
            let c = self.clock.clone();
            c.advance(1_000);
            let now = c.now_ns();
            self.queued > 0 || self.arrivals.first().is_some_and(|t| *t <= now)
        }
        fn wait(&mut self, timeout_ns: u64) -> bool {
            self.polls += 1;
            let now = self.clock.now_ns();
            let until = now + timeout_ns;
            match self.arrivals.first() {
                Some(t) if *t <= until => {
                    self.clock.set(*t);
                    self.deliver();
                    true
                }
                _ => {
                    self.clock.set(until);
                    false
                }
            }
        }
        fn clear_events(&mut self) -> bool {
            false
        }
    }

    #[derive(Default)]
    struct Recorded {
        fifo: Vec<u32>,
        yields: u64,
    }
    impl Scheduler for Recorded {
        fn set_fifo(&mut self, p: u32) {
            self.fifo.push(p);
        }
        fn yield_now(&mut self) {
            self.yields += 1;
        }
    }

    fn cfg(strategy: WaitStrategy) -> Config {
        Config::default_description()
            .unwrap()
            .with(|r| r.pipeline.wait_strategy = strategy)
            .unwrap()
    }

    fn header(t: u64) -> Header {
        Header::new(1, t)
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn poll_window_prepares_half_a_cycle_before_and_finds_the_sample_by_polling() {
        let c = cfg(WaitStrategy::PollWindow);
        let clock = FakeClock::new(10 * MS);
        let mut w = Waiter::new(&c, Some(1), 60, true);
        // A sample acquired at 10 ms, seen here 30 µs later: the next is predicted at
        // 11 ms + 30 µs.
        w.observe(&header(10 * MS), 10 * MS + 30_000);
        assert_eq!(w.next_cycle_ns(), Some(11 * MS));
        let mut inlet = Scripted {
            clock: clock.clone(),
            arrivals: vec![11 * MS + 30_000],
            queued: 0,
            polls: 0,
        };
        let mut sched = Recorded::default();
        let mut prepared_at = None;
        let r = w.wait(&clock, &mut sched, &mut inlet, 13 * MS, || {
            prepared_at = Some(clock.now_ns())
        });
        assert_eq!(
            r,
            Wait {
                woke: true,
                prepared: true
            }
        );
        // Prepared at (not before) half a cycle before the cycle.
        let p = prepared_at.unwrap();
        assert!((10_500_000..10_510_000).contains(&p), "prepared at {p}");
        assert_eq!(w.polled, 1);
        assert_eq!(w.fallbacks, 0);
        // The window opened 50 µs before the arrival: the sample was found within a poll.
        assert!(clock.now_ns() >= 11 * MS + 30_000);
        assert!(clock.now_ns() <= 11 * MS + 32_000, "{}", clock.now_ns());
    }

    #[test]
    fn a_late_sample_exhausts_the_budget_then_the_event_wait_takes_it() {
        let c = cfg(WaitStrategy::PollWindow);
        let clock = FakeClock::new(10 * MS);
        let mut w = Waiter::new(&c, Some(2), 59, true);
        w.observe(&header(10 * MS), 10 * MS);
        // 400 µs late: beyond the 150 µs budget.
        let mut inlet = Scripted {
            clock: clock.clone(),
            arrivals: vec![11 * MS + 400_000],
            queued: 0,
            polls: 0,
        };
        let mut sched = Recorded::default();
        let r = w.wait(&clock, &mut sched, &mut inlet, 13 * MS, || {});
        assert!(r.woke);
        assert_eq!(w.fallbacks, 1);
        assert_eq!(w.polled, 0);
        assert_eq!(clock.now_ns(), 11 * MS + 400_000);
    }

    #[test]
    fn a_missing_sample_times_out_at_the_limit() {
        for s in [WaitStrategy::PollWindow, WaitStrategy::Event] {
            let c = cfg(s);
            let clock = FakeClock::new(10 * MS);
            let mut w = Waiter::new(&c, Some(3), 58, true);
            w.observe(&header(10 * MS), 10 * MS);
            let mut inlet = Scripted {
                clock: clock.clone(),
                arrivals: vec![],
                queued: 0,
                polls: 0,
            };
            let mut sched = Recorded::default();
            let r = w.wait(&clock, &mut sched, &mut inlet, 12 * MS, || {});
            assert!(!r.woke, "{s:?}");
            assert!(clock.now_ns() >= 12 * MS && clock.now_ns() < 12 * MS + 5_000);
        }
    }

    #[test]
    fn without_a_prediction_or_polling_it_is_an_event_wait() {
        let c = cfg(WaitStrategy::PollWindow);
        let clock = FakeClock::new(10 * MS);
        // Not pollable (sockets): event strategy whatever the config says.
        let w = Waiter::new(&c, Some(1), 60, false);
        assert_eq!(w.strategy(), WaitStrategy::Event);
        // Pollable but no sample seen yet: the event wait, no prepare.
        let mut w = Waiter::new(&c, Some(1), 60, true);
        let mut inlet = Scripted {
            clock: clock.clone(),
            arrivals: vec![10 * MS + 200_000],
            queued: 0,
            polls: 0,
        };
        let mut sched = Recorded::default();
        let r = w.wait(&clock, &mut sched, &mut inlet, 13 * MS, || {
            panic!("prepared")
        });
        assert_eq!(
            r,
            Wait {
                woke: true,
                prepared: false
            }
        );
        assert_eq!(inlet.polls, 1);
    }

    #[test]
    fn hand_over_steps_down_and_the_next_wait_steps_back_up() {
        let c = cfg(WaitStrategy::PollWindow);
        let clock = FakeClock::new(10 * MS);
        let mut w = Waiter::new(&c, Some(1), 54, true);
        let mut sched = Recorded::default();
        let mut notified = false;
        w.hand_over_and_notify(&mut sched, || notified = true);
        assert!(notified);
        assert_eq!(sched.fifo, vec![c.pipeline.realtime_priority]);
        let mut inlet = Scripted {
            clock: clock.clone(),
            arrivals: vec![10 * MS],
            queued: 0,
            polls: 0,
        };
        w.wait(&clock, &mut sched, &mut inlet, 11 * MS, || {});
        assert_eq!(sched.fifo, vec![c.pipeline.realtime_priority, 54]);
        // One priority for the chain: a yield instead.
        let c1 = c.with(|r| r.pipeline.chain_priority_step = 0).unwrap();
        let mut w = Waiter::new(&c1, Some(1), 50, true);
        let mut sched = Recorded::default();
        w.hand_over(&mut sched);
        assert_eq!((sched.fifo.len(), sched.yields), (0, 1));
    }

    #[test]
    fn the_phase_follows_a_late_master_and_re_phases_after_a_skip() {
        let c = cfg(WaitStrategy::PollWindow);
        let mut w = Waiter::new(&c, Some(1), 60, true);
        w.observe(&header(10 * MS), 10 * MS + 20_000);
        // Woken 100 µs late: the grid stays.
        w.observe(&header(11 * MS + 100_000), 11 * MS + 120_000);
        assert_eq!(w.next_cycle_ns(), Some(12 * MS));
        // A skipped cycle (5 ms stall): re-phase on the new sample.
        w.observe(&header(17 * MS + 300_000), 17 * MS + 320_000);
        assert_eq!(w.next_cycle_ns(), Some(18 * MS + 300_000));
    }
}
