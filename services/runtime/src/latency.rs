//! What the loop measures and counts, the same way for every stage and transport: the hop that
//! ends at this stage (the producer's publish stamp to this stage's), the end to end at the
//! last chain stage (acquisition to the cycle's last CAN frame written), the master's cycle
//! period and wake-up lateness, each stage's step and publish times, sequence gaps,
//! out-of-order samples, coalesced samples and deadline misses. At exit the histograms are
//! written to the latency directory: `<role>.hist.json` (merged by `microhand bench`) and one
//! `<role>.<name>.hgrm` each. Recording never allocates.

use crate::process::{Usage, leave_realtime};
use crate::role::Role;
use microhand_latency::{HistId, PipelineIds, Recorder};
use microhand_types::sample::{Header, stage};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Histogram of the CAN egress's step (compute).
pub const EGRESS_STEP: &str = "step.can-egress";
/// Histogram of the CAN egress's write of every bus's frames (its publish).
pub const EGRESS_TX: &str = "publish.can-egress";
/// Histogram of the master's wake-up lateness (actual wake-up minus the absolute deadline).
pub const WAKE_LATENESS: &str = "master.wake_lateness";

/// Sequence accounting of one input stream.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SeqCheck {
    last: u64,
    /// Sequence numbers skipped (samples that never arrived here).
    pub gaps: u64,
    /// Samples dropped because their sequence number was not above the last one.
    pub out_of_order: u64,
}

impl SeqCheck {
    /// Accepts `seq` if it is above the last accepted one (counting the gap), else counts it.
    pub fn accept(&mut self, seq: u64) -> bool {
        if seq <= self.last {
            self.out_of_order += 1;
            return false;
        }
        if self.last != 0 {
            self.gaps += seq - self.last - 1;
        }
        self.last = seq;
        true
    }

    /// The last accepted sequence number (0 = none yet).
    pub fn last(&self) -> u64 {
        self.last
    }
}

/// The histograms and counters of one process.
pub struct Latency {
    /// The histograms.
    pub rec: Recorder,
    /// The standard pipeline histogram ids.
    pub ids: PipelineIds,
    step: HistId,
    publish: HistId,
    wake: HistId,
    dir: Option<PathBuf>,
    role: Role,
    start: Option<Usage>,
    /// Steps that consumed an input.
    pub steps_with_input: u64,
    /// Steps without input (timeout or clock).
    pub steps_without_input: u64,
    idle_pending: u64,
    /// Idle steps between two commands (the last chain stage: a command came late).
    pub idle_steps: u64,
    /// Inputs superseded by a newer one before they were stepped.
    pub coalesced: u64,
    /// Cycles whose output left after the next cycle began (end to end above one period).
    pub deadline_misses: u64,
    /// Clock-paced: cycles skipped after a stall (instead of a burst).
    pub skips: u64,
    /// Publishes that failed for some subscriber.
    pub publish_failures: u64,
}

impl Latency {
    /// The histograms of `role`, written to `dir` at exit (None = written nowhere).
    pub fn new(role: Role, dir: Option<PathBuf>) -> Result<Self, microhand_latency::LatencyError> {
        let name = role.name();
        let step_name = format!("step.{name}");
        let publish_name = format!("publish.{name}");
        let wake_name = if role == Role::Master {
            WAKE_LATENESS.to_string()
        } else {
            format!("wake.{name}")
        };
        let rec = Recorder::pipeline(&[&step_name, &publish_name, &wake_name])?;
        let missing = || microhand_latency::LatencyError::BadName(step_name.clone());
        let ids = *rec.pipeline_ids().ok_or_else(missing)?;
        let step = rec.id(&step_name).ok_or_else(missing)?;
        let publish = rec.id(&publish_name).ok_or_else(missing)?;
        let wake = rec.id(&wake_name).ok_or_else(missing)?;
        Ok(Self {
            rec,
            ids,
            step,
            publish,
            wake,
            dir,
            role,
            start: None,
            steps_with_input: 0,
            steps_without_input: 0,
            idle_pending: 0,
            idle_steps: 0,
            coalesced: 0,
            deadline_misses: 0,
            skips: 0,
            publish_failures: 0,
        })
    }

    /// Marks the start of the measured run (CPU time is counted from here).
    pub fn start(&mut self) {
        self.start = Some(Usage::now());
    }

    /// A wake-up of a clock-paced stage, scheduled for `scheduled_ns`, at `now_ns`.
    pub fn woke(&mut self, scheduled_ns: u64, now_ns: u64) {
        self.rec.record_interval(self.wake, scheduled_ns, now_ns);
        if self.role == Role::Master {
            self.rec.record_cycle(now_ns);
        }
    }

    /// One step: computed from `t0` to `t1`, published from `t1` to `t2`; `input` says
    /// whether it consumed an input; `published` is the header it published (stamped),
    /// `period_ns` the cycle.
    pub fn step(
        &mut self,
        input: bool,
        t0: u64,
        t1: u64,
        t2: u64,
        published: Option<&Header>,
        period_ns: u64,
    ) {
        self.rec.record_interval(self.step, t0, t1);
        self.rec.record_interval(self.publish, t1, t2);
        if input {
            self.steps_with_input += 1;
            self.idle_steps += self.idle_pending;
            self.idle_pending = 0;
        } else {
            self.steps_without_input += 1;
            // Counted once an input follows (the steps after the producer stopped are not).
            if self.steps_with_input > 0 {
                self.idle_pending += 1;
            }
        }
        let (Some(h), Some(k)) = (published, self.role.stamp_index()) else {
            return;
        };
        if !input && k != stage::MASTER {
            return;
        }
        let t = &h.t_stage_ns;
        if k == stage::MASTER {
            self.rec
                .record_interval(self.ids.acquire_to_master, h.t_acquire_ns, t[k]);
        } else if t[k - 1] != 0 {
            self.rec
                .record_interval(self.ids.hops[k - 1], t[k - 1], t[k]);
        }
        if k == stage::EGRESS && h.t_acquire_ns != 0 {
            self.rec
                .record_interval(self.ids.end_to_end, h.t_acquire_ns, t[k]);
            let e2e = t[k].saturating_sub(h.t_acquire_ns);
            if e2e > period_ns {
                self.deadline_misses += 1;
                if self.deadline_misses <= 10 {
                    tracing::warn!(
                        seq = h.seq,
                        e2e_us = e2e / 1000,
                        "deadline miss: the cycle's frames left after the next cycle began"
                    );
                }
            }
        }
    }

    /// At exit: writes the histograms with this process's counters, the loop's `extra` ones
    /// and its CPU time (`cpu_us.<role>`, `wall_us.<role>`, `ctx_voluntary.<role>`,
    /// `ctx_involuntary.<role>`, since [`Latency::start`]). Errors are logged, not returned: a
    /// failed report must not turn a clean stop into a failure.
    pub fn finish(&self, seq: &SeqCheck, extra: &[(String, u64)]) {
        let Some(dir) = &self.dir else {
            return;
        };
        // Serialising and writing takes milliseconds: at normal priority, so that the processes
        // still cycling on this CPU are not delayed.
        leave_realtime();
        let r = self.role.name();
        let mut map: BTreeMap<String, u64> = BTreeMap::new();
        match self.role {
            Role::CanEgress => {
                map.insert("cycles".into(), self.steps_with_input);
                map.insert("deadline_misses".into(), self.deadline_misses);
                // Sequence gaps at the egress that are not commands it received and superseded.
                map.insert("lost".into(), seq.gaps.saturating_sub(self.coalesced));
                map.insert("egress.idle_steps".into(), self.idle_steps);
                map.insert("egress.coalesced".into(), self.coalesced);
                map.insert(
                    "egress.steps".into(),
                    self.steps_with_input + self.steps_without_input,
                );
            }
            Role::Master => {
                map.insert("master.cycles".into(), self.steps_without_input);
                map.insert("master.skips".into(), self.skips);
            }
            _ => {}
        }
        map.insert(format!("gaps.{r}"), seq.gaps);
        map.insert(format!("out_of_order.{r}"), seq.out_of_order);
        map.insert(format!("publish_failures.{r}"), self.publish_failures);
        for (k, v) in extra {
            map.insert(k.clone(), *v);
        }
        if let Some(s) = self.start {
            let e = Usage::now();
            map.insert(format!("cpu_us.{r}"), e.cpu_us.saturating_sub(s.cpu_us));
            map.insert(
                format!("wall_us.{r}"),
                e.wall_ns.saturating_sub(s.wall_ns) / 1000,
            );
            map.insert(
                format!("ctx_voluntary.{r}"),
                e.voluntary.saturating_sub(s.voluntary),
            );
            map.insert(
                format!("ctx_involuntary.{r}"),
                e.involuntary.saturating_sub(s.involuntary),
            );
        }
        match self.rec.write_exit_dir(dir, r.as_str(), &map) {
            Ok(p) => tracing::debug!(path = %p.display(), "latency histograms written"),
            Err(e) => tracing::error!(error = %e, "cannot write the latency histograms"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sequence_gaps_and_out_of_order_are_counted() {
        let mut s = SeqCheck::default();
        assert!(s.accept(10));
        assert!(s.accept(11));
        assert!(s.accept(14));
        assert!(!s.accept(14));
        assert!(!s.accept(3));
        assert_eq!((s.gaps, s.out_of_order, s.last()), (2, 2, 14));
    }

    #[test]
    fn the_egress_counts_deadline_misses_and_idle_steps() {
        let mut l = Latency::new(Role::CanEgress, None).unwrap();
        let mut h = Header::new(1, 1_000_000);
        h = h
            .stamped(stage::TENDON, 1_040_000)
            .stamped(stage::EGRESS, 1_050_000);
        l.step(true, 1_041_000, 1_043_000, 1_050_000, Some(&h), 1_000_000);
        l.step(false, 2_500_000, 2_501_000, 2_502_000, None, 1_000_000);
        let mut late = Header::new(2, 3_000_000);
        late = late
            .stamped(stage::TENDON, 4_100_000)
            .stamped(stage::EGRESS, 4_200_000);
        l.step(
            true,
            4_100_000,
            4_101_000,
            4_200_000,
            Some(&late),
            1_000_000,
        );
        assert_eq!(l.deadline_misses, 1);
        assert_eq!(l.idle_steps, 1);
        assert_eq!(l.steps_with_input, 2);
        let e2e = l.rec.histogram(l.ids.end_to_end).unwrap();
        assert_eq!(e2e.len(), 2);
    }
}
