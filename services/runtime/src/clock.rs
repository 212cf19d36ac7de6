//! The runtime's clock. Only the runtime reads a clock; stages get the time as an argument.
//! The waiter and the loop take a [`Clock`], so that their windows, budgets and timeouts are
//! unit-tested with a [`FakeClock`].

use core::cell::Cell;
use std::rc::Rc;

/// A monotonic time source in nanoseconds.
pub trait Clock {
    /// Now, ns.
    fn now_ns(&self) -> u64;
    /// Sleeps until the absolute time `t_ns` (returns early on a signal).
    fn sleep_until(&self, t_ns: u64);
}

/// `CLOCK_MONOTONIC`, with absolute `clock_nanosleep` (no drift).
#[derive(Debug, Clone, Copy, Default)]
pub struct Monotonic;

impl Clock for Monotonic {
    fn now_ns(&self) -> u64 {
        microhand_types::time::monotonic_ns()
    }

    fn sleep_until(&self, t_ns: u64) {
        microhand_types::time::sleep_until_ns(t_ns);
    }
}

/// A clock that moves only when told (or when something sleeps on it): for tests of timing code.
///
/// ```
/// use microhand_runtime::clock::{Clock, FakeClock};
/// let c = FakeClock::new(1_000);
/// c.advance(500);
/// c.sleep_until(2_000);
/// assert_eq!(c.now_ns(), 2_000);
/// ```
#[derive(Debug, Clone, Default)]
pub struct FakeClock {
    t: Rc<Cell<u64>>,
}

impl FakeClock {
    /// A clock at `t_ns`.
    pub fn new(t_ns: u64) -> Self {
        Self {
            t: Rc::new(Cell::new(t_ns)),
        }
    }

    /// Moves the clock forward by `d_ns`.
    pub fn advance(&self, d_ns: u64) {
        self.t.set(self.t.get().saturating_add(d_ns));
    }

    /// Sets the clock (never backwards).
    pub fn set(&self, t_ns: u64) {
        self.t.set(self.t.get().max(t_ns));
    }
}

impl Clock for FakeClock {
    fn now_ns(&self) -> u64 {
        self.t.get()
    }

    fn sleep_until(&self, t_ns: u64) {
        self.set(t_ns);
    }
}
