//! The one loop. [`Runner`] holds a stage, its ports and its bookkeeping, and does one round of
//! work at a time ([`Runner::poll`]: take the input, check its sequence, step, stamp, publish,
//! hand over, record latency, report status), never blocking; [`Runner::wait`] blocks until
//! there may be work (the wait strategies of [`crate::waiter`]). A process is one runner in a
//! loop of wait and poll ([`run_process`]); the in-process floor is every runner of a pipeline
//! polled in chain order by one thread, sleeping until the next deadline ([`run_local`]).

use crate::clock::{Clock, Monotonic};
use crate::latency::{Latency, SeqCheck};
use crate::process;
use crate::role::Role;
use crate::stage::{Io, IoError, Pacing, Stage};
#[allow(unused_imports)]
use crate::transport::Inlet;
use crate::transport::{Outlet, Topic, Transport, TransportError};
use crate::waiter::{Os, Waiter};
use microhand_types::config::Config;
use microhand_types::sample::{LinkStatus, Message, ProcessStatus};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

/// Status report period, ns.
const STATUS_PERIOD_NS: u64 = 100_000_000;
/// Cycles a clock-paced stage may fall behind before it skips the lost cycles instead of
/// bursting through them.
const MAX_BEHIND_CYCLES: u64 = 10;

/// Errors of setting up a runner; fatal at start.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// A port or device.
    #[error(transparent)]
    Io(#[from] IoError),
    /// A transport port.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The histograms.
    #[error(transparent)]
    Latency(#[from] microhand_latency::LatencyError),
}

/// How a process was started.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Where the latency histograms are checkpointed and written at exit (None = nowhere).
    pub latency_dir: Option<PathBuf>,
    /// The run's event log ([`crate::events`]; None = no events).
    pub events: Option<PathBuf>,
    /// Which start of this process this is: 1 (or 0, unknown) the first, +1 per restart.
    pub incarnation: u32,
    /// Started by the launcher after a failure.
    pub restarted: bool,
}

/// Opens the event log of `opts` for `role`; a failure is a warning (the run goes on without
/// events). Call before the process turns real-time (the writer thread inherits its
/// scheduling).
pub fn open_events(opts: &Options, role: &str) {
    if let Some(p) = &opts.events {
        if let Err(e) = crate::events::init(p, role, opts.incarnation.max(1)) {
            tracing::warn!(error = %e, "no event log: running without it");
        }
    }
}

/// Records that the process is running (ports open, about to announce readiness).
pub fn started_event(opts: &Options) {
    crate::events::emit(crate::events::Event::Started {
        pid: std::process::id(),
        restarted: opts.restarted,
    });
}

/// Records a clean stop in the event log and waits (1 s at most) until it is written.
pub fn close_events() {
    crate::events::emit(crate::events::Event::Stopped {
        log_suppressed: crate::log::suppressed(),
        events_dropped: crate::events::dropped(),
    });
    crate::events::flush(std::time::Duration::from_secs(1));
}

/// A stage with its ports and bookkeeping (module docs).
pub struct Runner<S: Stage, T: Transport, C: Clock = Monotonic> {
    stage: S,
    role: Role,
    pacing: Pacing,
    io: S::Io<T>,
    inlet: Option<T::Inlet<S::Input>>,
    status_out: T::Outlet<ProcessStatus>,
    link_out: Option<T::Outlet<LinkStatus>>,
    status: ProcessStatus,
    next_status_ns: u64,
    side: S::Side,
    out: S::Output,
    clock: C,
    sched: Os,
    waiter: Waiter,
    seq: SeqCheck,
    lat: Latency,
    period_ns: u64,
    /// Clock pacing: the next tick. Otherwise unused.
    next_tick_ns: u64,
    last_step_ns: u64,
    prepared: bool,
    stop_left: Option<u32>,
}

impl<S: Stage, T: Transport, C: Clock> Runner<S, T, C> {
    /// Opens the stage's ports on `t` and prepares its bookkeeping.
    pub fn new(
        stage: S,
        t: &mut T,
        cfg: &Config,
        clock: C,
        opts: &Options,
    ) -> Result<Self, RunError> {
        let role = stage.role();
        let pacing = stage.pacing();
        let io = S::Io::<T>::open(t, &stage)?;
        let inlet = match stage.input_topic() {
            Some(topic) => Some(t.inlet::<S::Input>(&topic, true)?),
            None => None,
        };
        let status_out = t.outlet::<ProcessStatus>(&Topic::status(role.name().as_str()))?;
        let link_out = match stage.link() {
            Some(_) => Some(t.outlet::<LinkStatus>(&Topic::named(
                microhand_types::ipc::LINK,
                microhand_types::ipc::link_name(role.name().as_str()),
            ))?),
            None => None,
        };
        let waiter = Waiter::new(cfg, role.chain_stage(), role.priority(cfg), t.pollable());
        let now = clock.now_ns();
        let period_ns = cfg.cycle_ns();
        let next_tick_ns = match pacing {
            Pacing::Clock { period_ns } => now + period_ns,
            _ => now,
        };
        Ok(Self {
            stage,
            role,
            pacing,
            io,
            inlet,
            status_out,
            link_out,
            status: ProcessStatus {
                pid: std::process::id(),
                ..ProcessStatus::default()
            },
            next_status_ns: 0,
            side: S::Side::default(),
            out: S::Output::default(),
            clock,
            sched: Os,
            waiter,
            seq: SeqCheck::default(),
            lat: Latency::of_incarnation(role, opts.latency_dir.clone(), opts.incarnation)?,
            period_ns,
            next_tick_ns,
            last_step_ns: now,
            prepared: false,
            stop_left: None,
        })
    }

    /// The role.
    pub fn role(&self) -> Role {
        self.role
    }

    /// The stage (for tests and reports).
    pub fn stage(&self) -> &S {
        &self.stage
    }

    /// Starts the measured run (CPU time is counted from here).
    pub fn start(&mut self) {
        self.lat.start();
        self.last_step_ns = self.clock.now_ns();
        if let Pacing::Clock { period_ns } = self.pacing {
            self.next_tick_ns = self.last_step_ns + period_ns;
        }
    }

    /// The next time this runner has work without an input (its tick or its input timeout).
    pub fn due_ns(&self) -> Option<u64> {
        match self.stop_left {
            Some(0) => return None,
            // The last steps a cycle apart (the CAN egress's quick stops reach the drives).
            Some(_) => return Some(self.last_step_ns + self.period_ns),
            None => {}
        }
        match self.pacing {
            Pacing::Clock { .. } => Some(self.next_tick_ns),
            p => p.timeout_ns().map(|t| self.last_step_ns + t),
        }
    }

    /// Termination was requested: the stage says how many more steps it needs.
    pub fn begin_stop(&mut self) {
        if self.stop_left.is_none() {
            self.stop_left = Some(self.stage.stop_steps());
        }
    }

    /// Stopping, and the stage's last steps are done.
    pub fn finished(&self) -> bool {
        self.stop_left == Some(0)
    }

    /// Blocks until there may be work: the tick (clock pacing), an input, or the input timeout.
    pub fn wait(&mut self) {
        if self.stop_left.is_some() {
            if self.stop_left != Some(0) {
                self.clock.sleep_until(self.last_step_ns + self.period_ns);
            }
            return;
        }
        let Self {
            waiter,
            sched,
            clock,
            inlet,
            io,
            side,
            stage,
            prepared,
            ..
        } = self;
        match self.pacing {
            Pacing::Clock { .. } => {
                waiter.restore_priority(sched);
                clock.sleep_until(self.next_tick_ns);
            }
            pacing => {
                let Some(inlet) = inlet.as_mut() else {
                    clock.sleep_until(clock.now_ns() + self.period_ns);
                    return;
                };
                let limit = match pacing.timeout_ns() {
                    Some(t) => self.last_step_ns + t,
                    // Bounded, so that the status and the termination flag are seen.
                    None => clock.now_ns() + 2 * self.period_ns,
                };
                let w = waiter.wait(clock, sched, inlet, limit, || {
                    let now = clock.now_ns();
                    io.refresh(side, now);
                    stage.prepare(side, now);
                });
                *prepared = w.prepared;
                if pacing.timeout_ns().is_some() {
                    stage.woke(limit, clock.now_ns());
                }
            }
        }
    }

    /// Does the work that is due now, without blocking: every queued input (or the newest),
    /// the tick, the step on timeout, a stop step. True when it stepped.
    pub fn poll(&mut self) -> bool {
        let now = self.clock.now_ns();
        let stepped = if let Some(left) = self.stop_left {
            if left > 0 && now >= self.last_step_ns + self.period_ns {
                self.refresh(now);
                self.step_once(None, now);
                self.stop_left = Some(left - 1);
                true
            } else {
                false
            }
        } else {
            match self.pacing {
                Pacing::Clock { period_ns } => self.poll_clock(now, period_ns),
                Pacing::EachInput | Pacing::EachInputOr { .. } => self.poll_each(now),
                Pacing::NewestOr { .. } => self.poll_newest(now),
            }
        };
        if let Some(inlet) = self.inlet.as_mut() {
            self.waiter.done(inlet);
        }
        self.prepared = false;
        self.status_tick();
        stepped
    }

    fn refresh(&mut self, now: u64) {
        let fresh = self.io.refresh(&mut self.side, now);
        if fresh || !self.prepared {
            self.stage.prepare(&self.side, now);
        }
    }

    fn poll_clock(&mut self, now: u64, period_ns: u64) -> bool {
        if now < self.next_tick_ns {
            return false;
        }
        let scheduled = self.next_tick_ns;
        self.stage.woke(scheduled, now);
        self.lat.woke(scheduled, now);
        let mut nominal = scheduled + period_ns;
        if now > nominal + MAX_BEHIND_CYCLES * period_ns {
            // Far behind (a host stall): skip the lost cycles instead of bursting.
            nominal = now + period_ns;
            self.lat.skips += 1;
        }
        self.next_tick_ns = self.stage.next_tick(nominal, now);
        self.refresh(now);
        self.step_once(None, now);
        true
    }

    /// Takes the next input whose sequence number is in order (out-of-order ones are dropped and
    /// counted here).
    fn next_input(&mut self, now: u64) -> Option<S::Input> {
        let inlet = self.inlet.as_mut()?;
        loop {
            let m = inlet.receive()?;
            if let Some(h) = m.header() {
                if self.stage.sequenced() && !self.seq.accept(h.seq) {
                    let n = self.seq.out_of_order;
                    if n <= 10 || n.is_power_of_two() {
                        tracing::warn!(
                            seq = h.seq,
                            last = self.seq.last(),
                            dropped = n,
                            "out-of-order input dropped"
                        );
                    }
                    continue;
                }
                self.waiter.observe(h, now);
            }
            return Some(m);
        }
    }

    fn timed_out(&self, now: u64) -> bool {
        self.pacing
            .timeout_ns()
            .is_some_and(|t| now >= self.last_step_ns + t)
    }

    fn poll_each(&mut self, now: u64) -> bool {
        let mut stepped = false;
        let mut refreshed = false;
        while let Some(m) = self.next_input(now) {
            if !refreshed {
                self.refresh(now);
                refreshed = true;
            }
            let t = self.clock.now_ns();
            self.step_once(Some(&m), t);
            stepped = true;
        }
        if !stepped && self.timed_out(now) {
            self.refresh(now);
            self.step_once(None, now);
            stepped = true;
        }
        stepped
    }

    fn poll_newest(&mut self, now: u64) -> bool {
        let mut newest: Option<S::Input> = None;
        while let Some(m) = self.next_input(now) {
            if newest.is_some() {
                // After a late burst only the newest input is stepped (the older ones counted).
                self.lat.coalesced += 1;
            }
            newest = Some(m);
        }
        if newest.is_none() && !self.timed_out(now) {
            return false;
        }
        self.refresh(now);
        let t = self.clock.now_ns();
        self.step_once(newest.as_ref(), t);
        true
    }

    fn step_once(&mut self, input: Option<&S::Input>, t0: u64) {
        self.stage.step(input, &self.side, t0, &mut self.out);
        let t1 = self.clock.now_ns();
        let clock = &self.clock;
        let p = self.io.publish(&mut self.out, &|| clock.now_ns());
        let io = &mut self.io;
        self.waiter
            .hand_over_and_notify(&mut self.sched, || io.notify());
        let t2 = if p.sent { p.stamp_ns } else { t1 };
        self.lat.step(
            input.is_some(),
            t0,
            t1,
            t2,
            p.header.as_ref(),
            self.period_ns,
        );
        if p.failed {
            self.lat.publish_failures += 1;
        }
        self.last_step_ns = t0;
        if p.sent {
            self.status.cycles += 1;
            self.status.t_last_output_ns = t2;
        }
        self.stage.after(&self.out, t2);
    }

    fn status_tick(&mut self) {
        let now = self.clock.now_ns();
        if now >= self.next_status_ns {
            self.next_status_ns = now + STATUS_PERIOD_NS;
            self.lat.checkpoint(now, &self.seq);
            self.status.t_ns = now;
            self.status.errors = self.stage.errors();
            self.status_out.publish(&self.status);
            self.status_out.notify();
            if let (Some(out), Some(mut link)) = (self.link_out.as_mut(), self.stage.link()) {
                link.t_ns = now;
                out.publish(&link);
                out.notify();
            }
        }
    }

    /// At exit: closes devices, writes the histograms and counters.
    pub fn finish(&mut self) {
        self.io.finish();
        let mut extra = self.stage.counters();
        let r = self.role.name();
        extra.push((format!("polled.{r}"), self.waiter.polled));
        extra.push((format!("poll_fallbacks.{r}"), self.waiter.fallbacks));
        extra.push((format!("log_suppressed.{r}"), crate::log::suppressed()));
        extra.push((
            format!("log_queue_dropped.{r}"),
            crate::log::queue_dropped(),
        ));
        extra.push((
            format!("log_write_failures.{r}"),
            crate::log::write_failures(),
        ));
        self.lat.finish(&self.seq, &extra);
    }
}

/// A runner as the in-process executor sees it.
pub trait Task {
    /// [`Runner::poll`].
    fn poll(&mut self) -> bool;
    /// [`Runner::due_ns`].
    fn due_ns(&self) -> Option<u64>;
    /// [`Runner::begin_stop`].
    fn begin_stop(&mut self);
    /// [`Runner::finished`].
    fn finished(&self) -> bool;
    /// [`Runner::start`].
    fn start(&mut self);
    /// [`Runner::finish`].
    fn finish(&mut self);
    /// [`Runner::role`].
    fn role(&self) -> Role;
}

impl<S: Stage, T: Transport, C: Clock> Task for Runner<S, T, C> {
    fn poll(&mut self) -> bool {
        Runner::poll(self)
    }
    fn due_ns(&self) -> Option<u64> {
        Runner::due_ns(self)
    }
    fn begin_stop(&mut self) {
        Runner::begin_stop(self);
    }
    fn finished(&self) -> bool {
        Runner::finished(self)
    }
    fn start(&mut self) {
        Runner::start(self);
    }
    fn finish(&mut self) {
        Runner::finish(self);
    }
    fn role(&self) -> Role {
        Runner::role(self)
    }
}

/// One process: the stage's runner in a loop of wait and poll until SIGTERM/SIGINT and the
/// stage's last steps. Sets the thread name, the real-time setup of the role, prints the
/// readiness line, and writes the report at exit.
pub fn run_process<S: Stage, T: Transport>(
    stage: S,
    mut t: T,
    cfg: &Config,
    opts: &Options,
) -> anyhow::Result<()> {
    let role = stage.role();
    process::set_thread_name(role);
    let term = process::termination_flag()?;
    open_events(opts, role.name().as_str());
    let mut r = Runner::new(stage, &mut t, cfg, Monotonic, opts)?;
    process::apply_realtime(cfg, role);
    started_event(opts);
    process::announce_ready();
    tracing::info!(transport = t.name(), "{role} running");
    r.start();
    loop {
        if process::terminating(&term) {
            r.begin_stop();
        }
        if r.finished() {
            break;
        }
        r.wait();
        r.poll();
    }
    r.finish();
    process::log_report();
    close_events();
    tracing::info!("{role} stopped");
    Ok(())
}

/// Every task in one thread: after each round in which some task stepped, another round (in
/// order: a sample published by one task is taken by the next in the same round), then a sleep
/// until the earliest deadline (bounded to one period, so that a stop request is seen).
pub struct Executor<'a, C: Clock> {
    tasks: Vec<Box<dyn Task + 'a>>,
    clock: C,
    period_ns: u64,
}

impl<'a, C: Clock> Executor<'a, C> {
    /// An executor of `tasks` (in chain order) on `clock`.
    pub fn new(tasks: Vec<Box<dyn Task + 'a>>, clock: C, period_ns: u64) -> Self {
        Self {
            tasks,
            clock,
            period_ns,
        }
    }

    /// Starts every task's measured run.
    pub fn start(&mut self) {
        for t in &mut self.tasks {
            t.start();
        }
    }

    /// Polls every task until none has work, then sleeps until the earliest deadline.
    pub fn round(&mut self) {
        let mut progressed = true;
        while progressed {
            progressed = false;
            for t in &mut self.tasks {
                progressed |= t.poll();
            }
        }
        let now = self.clock.now_ns();
        let due = self
            .tasks
            .iter()
            .filter_map(|t| t.due_ns())
            .min()
            .unwrap_or(now + self.period_ns)
            .min(now + self.period_ns);
        if due > now {
            self.clock.sleep_until(due);
        }
    }

    /// Runs rounds until the clock reaches `t_ns`.
    pub fn run_until(&mut self, t_ns: u64) {
        while self.clock.now_ns() < t_ns {
            self.round();
        }
    }

    /// Runs rounds until `term` is set, then the tasks' last steps; then writes their reports.
    pub fn run(&mut self, term: &AtomicBool) {
        while !process::terminating(term) {
            self.round();
        }
        self.stop();
    }

    /// Asks every task to stop, runs their last steps and writes their reports.
    pub fn stop(&mut self) {
        for t in &mut self.tasks {
            t.begin_stop();
        }
        while !self.tasks.iter().all(|t| t.finished()) {
            self.round();
        }
        for t in &mut self.tasks {
            t.finish();
        }
    }
}
