//! What the loop measures and counts, the same way for every stage and transport: the hop that
//! ends at this stage (the producer's publish stamp to this stage's), the end to end at the
//! last chain stage (acquisition to the cycle's last CAN frame written), the master's cycle
//! period and wake-up lateness, each stage's step and publish times, sequence gaps,
//! out-of-order samples, coalesced samples and deadline misses. The histograms are written to
//! the latency directory: `<stem>.hist.json` (merged by `microhand bench` and `microhand
//! report`) and one `<stem>.<name>.hgrm` each, where the stem is the role for a process's first
//! incarnation and `<role>.<n>` for its n-th (after n - 1 restarts): each incarnation its own
//! files, never overwritten by its successor. Recording never allocates.
//!
//! Checkpoints: every [`CHECKPOINT_NS`] the loop exchanges its histograms' values for an empty
//! spare set ([`microhand_latency::Recorder::swap_values`]: constant time, no allocation) and
//! hands the filled set to a writer thread at normal priority, which adds it to the running total
//! and writes the files through a temporary file and a rename. A SIGKILL therefore leaves the
//! files of the last checkpoint, whole: it loses at most the last interval. At a clean exit the
//! total with the last interval and every counter is written. (The stage's own counters, which
//! allocate, are written at exit only; a checkpoint carries the loop's counters.)

use crate::process::{Usage, leave_realtime};
use crate::role::Role;
use microhand_latency::{HistId, PipelineIds, Recorder};
use microhand_types::sample::{Header, stage};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::mpsc;

/// Period of the histogram checkpoints, ns (module docs).
pub const CHECKPOINT_NS: u64 = 10_000_000_000;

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
    /// Cycles whose output left after the next cycle began (from this host's master tick to
    /// the frames: above one period).
    pub deadline_misses: u64,
    /// Clock-paced: cycles skipped after a stall (instead of a burst).
    pub skips: u64,
    /// Publishes that failed for some subscriber.
    pub publish_failures: u64,
    stem: String,
    checkpoints: Option<Checkpoints>,
    next_checkpoint_ns: Option<u64>,
}

/// The loop's counters at one moment (copied into a checkpoint without allocating).
#[derive(Debug, Clone, Copy)]
struct Counts {
    steps_with_input: u64,
    steps_without_input: u64,
    idle_steps: u64,
    coalesced: u64,
    deadline_misses: u64,
    skips: u64,
    publish_failures: u64,
    seq: SeqCheck,
    start: Option<Usage>,
    now: Usage,
}

/// The checkpoint writer: the spare set circulates between the loop and the thread.
struct Checkpoints {
    tx: Option<mpsc::SyncSender<(Recorder, Counts)>>,
    spare: mpsc::Receiver<Recorder>,
    handle: Option<std::thread::JoinHandle<Option<Recorder>>>,
}

/// The file stem of `role`'s `incarnation` (module docs).
pub fn file_stem(role: Role, incarnation: u32) -> String {
    if incarnation <= 1 {
        role.name().to_string()
    } else {
        format!("{}.{incarnation}", role.name())
    }
}

fn counter_map(role: Role, c: &Counts, extra: &[(String, u64)]) -> BTreeMap<String, u64> {
    let r = role.name();
    let mut map: BTreeMap<String, u64> = BTreeMap::new();
    match role {
        Role::CanEgress => {
            map.insert("cycles".into(), c.steps_with_input);
            map.insert("deadline_misses".into(), c.deadline_misses);
            // Sequence gaps at the egress that are not commands it received and superseded.
            map.insert("lost".into(), c.seq.gaps.saturating_sub(c.coalesced));
            map.insert("egress.idle_steps".into(), c.idle_steps);
            map.insert("egress.coalesced".into(), c.coalesced);
            map.insert(
                "egress.steps".into(),
                c.steps_with_input + c.steps_without_input,
            );
        }
        Role::Master => {
            map.insert("master.cycles".into(), c.steps_without_input);
            map.insert("master.skips".into(), c.skips);
        }
        _ => {}
    }
    map.insert(format!("gaps.{r}"), c.seq.gaps);
    map.insert(format!("out_of_order.{r}"), c.seq.out_of_order);
    map.insert(format!("publish_failures.{r}"), c.publish_failures);
    for (k, v) in extra {
        map.insert(k.clone(), *v);
    }
    if let Some(s) = c.start {
        let e = c.now;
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
    map
}

impl Checkpoints {
    /// Starts the writer thread (at the caller's scheduling: before the process turns
    /// real-time) with one spare set made from `rec`.
    fn start(rec: &Recorder, dir: PathBuf, stem: String, role: Role) -> std::io::Result<Self> {
        let (tx, rx) = mpsc::sync_channel::<(Recorder, Counts)>(1);
        let (back_tx, back) = mpsc::sync_channel::<Recorder>(1);
        // Both sets made now, before the process locks its memory and turns real-time.
        let mut spare = rec.clone();
        spare.reset();
        let _ = back_tx.try_send(spare);
        let mut total = rec.clone();
        total.reset();
        let handle = std::thread::Builder::new()
            .name("mh-lat-ckpt".into())
            .spawn(move || {
                let mut any = false;
                while let Ok((mut filled, counts)) = rx.recv() {
                    any = true;
                    let t = &mut total;
                    if let Err(e) = t.add_values(&filled) {
                        tracing::error!(error = %e, "latency checkpoint: cannot add the interval");
                    }
                    filled.reset();
                    let _ = back_tx.try_send(filled);
                    let map = counter_map(role, &counts, &[]);
                    if let Err(e) = t.write_exit_dir(&dir, &stem, &map) {
                        tracing::error!(error = %e, "cannot write the latency checkpoint");
                    }
                }
                any.then_some(total)
            })?;
        Ok(Self {
            tx: Some(tx),
            spare: back,
            handle: Some(handle),
        })
    }

    /// Stops the thread after the checkpoints in flight; the total of every checkpoint.
    fn stop(&mut self) -> Option<Recorder> {
        self.tx = None;
        self.handle.take().and_then(|h| h.join().ok()).flatten()
    }
}

impl Latency {
    /// The histograms of `role`'s first incarnation, written to `dir` (None = written nowhere).
    pub fn new(role: Role, dir: Option<PathBuf>) -> Result<Self, microhand_latency::LatencyError> {
        Self::of_incarnation(role, dir, 1)
    }

    /// The histograms of `role`'s `incarnation` (1 = first start), checkpointed into `dir`
    /// every [`CHECKPOINT_NS`] and written there at exit (None = written nowhere). Starts the
    /// checkpoint thread: call before the process turns real-time.
    pub fn of_incarnation(
        role: Role,
        dir: Option<PathBuf>,
        incarnation: u32,
    ) -> Result<Self, microhand_latency::LatencyError> {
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
        let stem = file_stem(role, incarnation);
        let checkpoints = match &dir {
            Some(d) => match Checkpoints::start(&rec, d.clone(), stem.clone(), role) {
                Ok(c) => Some(c),
                Err(e) => {
                    tracing::warn!(error = %e, "no latency checkpoints (thread): written at exit only");
                    None
                }
            },
            None => None,
        };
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
            stem,
            checkpoints,
            next_checkpoint_ns: None,
        })
    }

    /// Marks the start of the measured run (CPU time is counted from here).
    pub fn start(&mut self) {
        self.start = Some(Usage::now());
    }

    fn counts(&self, seq: &SeqCheck) -> Counts {
        Counts {
            steps_with_input: self.steps_with_input,
            steps_without_input: self.steps_without_input,
            idle_steps: self.idle_steps,
            coalesced: self.coalesced,
            deadline_misses: self.deadline_misses,
            skips: self.skips,
            publish_failures: self.publish_failures,
            seq: *seq,
            start: self.start,
            now: Usage::now(),
        }
    }

    /// Called by the loop off the critical path (with the status, every 100 ms): every
    /// [`CHECKPOINT_NS`] from the first call, hands the values recorded since the last
    /// checkpoint to the writer thread (module docs). Never blocks, never allocates: when the
    /// thread still holds the spare set, the checkpoint is retried at the next call. True when
    /// a checkpoint was handed over.
    pub fn checkpoint(&mut self, now_ns: u64, seq: &SeqCheck) -> bool {
        if self.checkpoints.is_none() {
            return false;
        }
        let Some(next) = self.next_checkpoint_ns else {
            self.next_checkpoint_ns = Some(now_ns.saturating_add(CHECKPOINT_NS));
            return false;
        };
        if now_ns < next {
            return false;
        }
        let counts = self.counts(seq);
        let Some(c) = self.checkpoints.as_mut() else {
            return false;
        };
        let (Some(tx), Ok(mut spare)) = (c.tx.as_ref(), c.spare.try_recv()) else {
            return false;
        };
        if !self.rec.swap_values(&mut spare) {
            return false;
        }
        if tx.try_send((spare, counts)).is_err() {
            return false;
        }
        self.next_checkpoint_ns = Some(next.saturating_add(CHECKPOINT_NS).max(now_ns));
        true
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
            // No acquisition time: a bridged master before its first usable sample.
            if h.t_acquire_ns != 0 {
                self.rec
                    .record_interval(self.ids.acquire_to_master, h.t_acquire_ns, t[k]);
            }
        } else if t[k - 1] != 0 {
            self.rec
                .record_interval(self.ids.hops[k - 1], t[k - 1], t[k]);
        }
        if k == stage::EGRESS && h.t_acquire_ns != 0 {
            self.rec
                .record_interval(self.ids.end_to_end, h.t_acquire_ns, t[k]);
            // The cycle began at the master's tick on this host (its publish stamp): the same
            // as the acquisition for a local master, but a bridged sample was acquired on the
            // console, a link's delay earlier.
            let began = if t[stage::MASTER] != 0 {
                t[stage::MASTER]
            } else {
                h.t_acquire_ns
            };
            let e2e = t[k].saturating_sub(began);
            if e2e > period_ns {
                self.deadline_misses += 1;
                if self.deadline_misses <= 10 {
                    tracing::warn!(
                        seq = h.seq,
                        cycle_us = e2e / 1000,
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
    pub fn finish(&mut self, seq: &SeqCheck, extra: &[(String, u64)]) {
        let Some(dir) = self.dir.clone() else {
            return;
        };
        // Serialising and writing takes milliseconds: at normal priority, so that the processes
        // still cycling on this CPU are not delayed.
        leave_realtime();
        let map = counter_map(self.role, &self.counts(seq), extra);
        // The checkpoints' total plus the values since the last one.
        let total = self.checkpoints.as_mut().and_then(Checkpoints::stop);
        let mut total = total;
        let rec = match total.as_mut() {
            Some(t) => {
                if let Err(e) = t.add_values(&self.rec) {
                    tracing::error!(error = %e, "latency: cannot add the last interval");
                    return;
                }
                &*t
            }
            None => &self.rec,
        };
        match rec.write_exit_dir(&dir, &self.stem, &map) {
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
    fn checkpoints_write_whole_files_and_the_exit_adds_the_last_interval() {
        let dir = std::env::temp_dir().join(format!("microhand-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut l = Latency::of_incarnation(Role::Tendon, Some(dir.clone()), 2).unwrap();
        let seq = SeqCheck::default();
        let step = |l: &mut Latency, n: u64| {
            for i in 0..n {
                l.step(
                    false,
                    i * 1000,
                    i * 1000 + 300,
                    i * 1000 + 400,
                    None,
                    1_000_000,
                );
            }
        };
        let read = |dir: &std::path::Path| {
            let p = dir.join("tendon.2.hist.json");
            let d = microhand_latency::Dump::read(&p).unwrap();
            let set = d.decode(&p).unwrap();
            set.get("step.tendon").unwrap().hist.len()
        };
        assert!(!l.checkpoint(0, &seq), "the first call arms the schedule");
        step(&mut l, 30);
        assert!(!l.checkpoint(CHECKPOINT_NS - 1, &seq));
        assert!(l.checkpoint(CHECKPOINT_NS, &seq));
        assert_eq!(
            l.rec.histogram(l.step).unwrap().len(),
            0,
            "values handed over"
        );
        // The thread writes the file (through a rename: never half of it).
        let end = std::time::Instant::now() + std::time::Duration::from_secs(20);
        while !dir.join("tendon.2.hist.json").exists() {
            assert!(std::time::Instant::now() < end, "no checkpoint file");
            std::thread::yield_now();
        }
        assert_eq!(read(&dir), 30);
        step(&mut l, 12);
        l.finish(&seq, &[]);
        assert_eq!(read(&dir), 42, "the exit writes the total");
        assert!(
            !dir.join("tendon.hist.json").exists(),
            "the incarnation's own file"
        );
        let _ = std::fs::remove_dir_all(&dir);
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
        // A bridged sample: acquired on the console 20 ms before this host's master tick. Its
        // end to end holds the link; its cycle, from the tick to the frames, met the deadline.
        let mut bridged = Header::new(3, 5_000_000);
        bridged = bridged
            .stamped(stage::MASTER, 25_000_000)
            .stamped(stage::TENDON, 25_400_000)
            .stamped(stage::EGRESS, 25_500_000);
        l.step(
            true,
            25_400_000,
            25_401_000,
            25_500_000,
            Some(&bridged),
            1_000_000,
        );
        assert_eq!(l.deadline_misses, 1, "the link counted as a miss");
        let e2e = l.rec.histogram(l.ids.end_to_end).unwrap();
        assert_eq!(e2e.len(), 3);
        assert!(e2e.max() >= 20_000_000);
    }
}
