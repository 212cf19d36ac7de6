//! The histograms of one process.
//!
//! Every histogram is created by the constructor with the fixed range
//! [`LOWEST_DISCERNIBLE_NS`]..[`HIGHEST_TRACKABLE_NS`] and auto-resize off, so its counts array
//! is allocated once. Recording is then an index into a `Vec` that never changes length plus
//! `saturating_record` (which clamps instead of resizing): nothing can allocate or grow in the
//! cycle. Values above the range are recorded at the top and counted in `out_of_range`; negative
//! intervals (a clock anomaly or a stage that stamped out of order) are not recorded and are
//! counted in `rejected`.

use crate::report::{HistogramSet, NamedHistogram};
use crate::{HIGHEST_TRACKABLE_NS, Histogram, LatencyError, check_name, new_histogram};
use microhand_types::sample::{Header, STAGES, stage};
use std::collections::BTreeMap;
use std::path::Path;

#[cfg(doc)]
use crate::LOWEST_DISCERNIBLE_NS;

/// Index of a histogram in its [`Recorder`], returned at creation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct HistId(usize);

/// Name of the hop from acquisition to the master's publish.
pub const ACQUIRE_TO_MASTER: &str = "hop.acquire_to_master";
/// Names of the hops `t_stage_ns[k] - t_stage_ns[k - 1]`, `k = 1..STAGES`.
pub const HOP_NAMES: [&str; STAGES - 1] = [
    "hop.master_to_teleop",
    "hop.teleop_to_slave_ik",
    "hop.slave_ik_to_tendon",
    "hop.tendon_to_egress",
    "hop.egress_to_feedback",
];
/// Name of the end-to-end latency `t_stage_ns[EGRESS] - t_acquire_ns`.
pub const END_TO_END: &str = "e2e.acquire_to_egress";
/// Name of the master's cycle period histogram (jitter).
pub const CYCLE_PERIOD: &str = "master.cycle_period";

/// The standard pipeline histograms of a [`Recorder::pipeline`] recorder.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PipelineIds {
    /// `t_stage_ns[MASTER] - t_acquire_ns`.
    pub acquire_to_master: HistId,
    /// `t_stage_ns[k] - t_stage_ns[k - 1]` for `k = 1..STAGES` (index `k - 1`).
    pub hops: [HistId; STAGES - 1],
    /// `t_stage_ns[EGRESS] - t_acquire_ns`.
    pub end_to_end: HistId,
    /// Period between successive [`Recorder::record_cycle`] calls.
    pub cycle_period: HistId,
}

#[derive(Debug, Clone)]
struct Series {
    name: String,
    hist: Histogram,
    out_of_range: u64,
    rejected: u64,
    last_ns: Option<u64>,
}

impl Series {
    #[inline]
    fn record(&mut self, value_ns: u64) {
        if value_ns > HIGHEST_TRACKABLE_NS {
            self.out_of_range = self.out_of_range.saturating_add(1);
        }
        self.hist.saturating_record(value_ns);
    }

    #[inline]
    fn record_interval(&mut self, earlier_ns: u64, later_ns: u64) {
        match later_ns.checked_sub(earlier_ns) {
            Some(d) => self.record(d),
            None => self.rejected = self.rejected.saturating_add(1),
        }
    }
}

/// Named latency histograms of one process, preallocated at construction (module docs).
#[derive(Debug, Clone)]
pub struct Recorder {
    series: Vec<Series>,
    pipeline: Option<PipelineIds>,
}

impl Recorder {
    /// A recorder with one histogram per name (allocates all of them now).
    pub fn new(names: &[&str]) -> Result<Self, LatencyError> {
        let mut r = Self {
            series: Vec::with_capacity(names.len()),
            pipeline: None,
        };
        for name in names {
            r.add(name)?;
        }
        Ok(r)
    }

    /// A recorder with the standard pipeline histograms ([`ACQUIRE_TO_MASTER`], [`HOP_NAMES`],
    /// [`END_TO_END`], [`CYCLE_PERIOD`]) followed by `extra` ones.
    pub fn pipeline(extra: &[&str]) -> Result<Self, LatencyError> {
        let mut r = Self::new(&[])?;
        let acquire_to_master = r.add(ACQUIRE_TO_MASTER)?;
        let mut hops = [acquire_to_master; STAGES - 1];
        for (slot, name) in hops.iter_mut().zip(HOP_NAMES) {
            *slot = r.add(name)?;
        }
        let end_to_end = r.add(END_TO_END)?;
        let cycle_period = r.add(CYCLE_PERIOD)?;
        r.pipeline = Some(PipelineIds {
            acquire_to_master,
            hops,
            end_to_end,
            cycle_period,
        });
        for name in extra {
            r.add(name)?;
        }
        Ok(r)
    }

    /// Adds a histogram (allocates: at start only).
    pub fn add(&mut self, name: &str) -> Result<HistId, LatencyError> {
        check_name(name)?;
        if self.id(name).is_some() {
            return Err(LatencyError::Duplicate(name.to_owned()));
        }
        self.series.push(Series {
            name: name.to_owned(),
            hist: new_histogram()?,
            out_of_range: 0,
            rejected: 0,
            last_ns: None,
        });
        Ok(HistId(self.series.len() - 1))
    }

    /// The id of the histogram called `name`.
    pub fn id(&self, name: &str) -> Option<HistId> {
        self.series.iter().position(|s| s.name == name).map(HistId)
    }

    /// The standard pipeline ids, when created by [`Recorder::pipeline`].
    pub fn pipeline_ids(&self) -> Option<&PipelineIds> {
        self.pipeline.as_ref()
    }

    /// Number of histograms.
    pub fn len(&self) -> usize {
        self.series.len()
    }

    /// Whether the recorder has no histograms.
    pub fn is_empty(&self) -> bool {
        self.series.is_empty()
    }

    /// Names in creation order.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.series.iter().map(|s| s.name.as_str())
    }

    /// The histogram `id`.
    pub fn histogram(&self, id: HistId) -> Option<&Histogram> {
        self.series.get(id.0).map(|s| &s.hist)
    }

    /// Values above [`HIGHEST_TRACKABLE_NS`] recorded (saturated) into `id`.
    pub fn out_of_range(&self, id: HistId) -> u64 {
        self.series.get(id.0).map_or(0, |s| s.out_of_range)
    }

    /// Negative intervals refused by `id`.
    pub fn rejected(&self, id: HistId) -> u64 {
        self.series.get(id.0).map_or(0, |s| s.rejected)
    }

    /// Records `value_ns` into `id`. Allocation-free; an unknown id is ignored.
    #[inline]
    pub fn record(&mut self, id: HistId, value_ns: u64) {
        if let Some(s) = self.series.get_mut(id.0) {
            s.record(value_ns);
        }
    }

    /// Records `later_ns - earlier_ns` into `id`, or counts it as rejected when negative.
    #[inline]
    pub fn record_interval(&mut self, id: HistId, earlier_ns: u64, later_ns: u64) {
        if let Some(s) = self.series.get_mut(id.0) {
            s.record_interval(earlier_ns, later_ns);
        }
    }

    /// Records the time since the previous call for `id` (nothing on the first call): a period.
    #[inline]
    pub fn record_period(&mut self, id: HistId, now_ns: u64) {
        if let Some(s) = self.series.get_mut(id.0) {
            if let Some(last) = s.last_ns {
                s.record_interval(last, now_ns);
            }
            s.last_ns = Some(now_ns);
        }
    }

    /// The master's cycle period ([`CYCLE_PERIOD`]): call once per cycle with the cycle's time.
    #[inline]
    pub fn record_cycle(&mut self, now_ns: u64) {
        if let Some(ids) = self.pipeline {
            self.record_period(ids.cycle_period, now_ns);
        }
    }

    /// Records the hop latencies `t_stage_ns[k] - t_stage_ns[k - 1]`, acquisition to master and
    /// end to end (`t_stage_ns[EGRESS] - t_acquire_ns`) that the header carries. Stamps still 0
    /// (stage not reached yet in this process) are skipped; negative differences are rejected.
    /// Allocation-free; does nothing for a recorder without [`Recorder::pipeline`] ids.
    pub fn record_header(&mut self, h: &Header) {
        let Some(ids) = self.pipeline else {
            return;
        };
        let t = &h.t_stage_ns;
        if h.t_acquire_ns != 0 && t[stage::MASTER] != 0 {
            self.record_interval(ids.acquire_to_master, h.t_acquire_ns, t[stage::MASTER]);
        }
        for k in 1..STAGES {
            if t[k - 1] != 0 && t[k] != 0 {
                self.record_interval(ids.hops[k - 1], t[k - 1], t[k]);
            }
        }
        if h.t_acquire_ns != 0 && t[stage::EGRESS] != 0 {
            self.record_interval(ids.end_to_end, h.t_acquire_ns, t[stage::EGRESS]);
        }
    }

    /// Clears every histogram and counter (keeps the allocations).
    pub fn reset(&mut self) {
        for s in &mut self.series {
            s.hist.reset();
            s.out_of_range = 0;
            s.rejected = 0;
            s.last_ns = None;
        }
    }

    /// Exchanges the recorded values of every histogram with those of `spare` (a recorder made
    /// with the same names, e.g. a clone of this one, reset), keeping this recorder's state
    /// (the last time of [`Recorder::record_cycle`]): afterwards this recorder holds `spare`'s
    /// values (empty, for a checkpoint) and `spare` the values recorded until now. Constant
    /// time and no allocation, so a checkpoint can take the values out of the cycle. False (and
    /// nothing exchanged) when the two recorders do not have the same histograms.
    pub fn swap_values(&mut self, spare: &mut Recorder) -> bool {
        if self.series.len() != spare.series.len()
            || self
                .series
                .iter()
                .zip(&spare.series)
                .any(|(a, b)| a.name != b.name)
        {
            return false;
        }
        for (a, b) in self.series.iter_mut().zip(spare.series.iter_mut()) {
            core::mem::swap(&mut a.hist, &mut b.hist);
            core::mem::swap(&mut a.out_of_range, &mut b.out_of_range);
            core::mem::swap(&mut a.rejected, &mut b.rejected);
        }
        true
    }

    /// Adds the values of `other` (a recorder with the same histograms) to this one: the
    /// running total of a process's checkpoints. Off the cycle (it walks every bucket).
    pub fn add_values(&mut self, other: &Recorder) -> Result<(), LatencyError> {
        for (a, b) in self.series.iter_mut().zip(&other.series) {
            if a.name != b.name {
                return Err(LatencyError::Duplicate(b.name.clone()));
            }
            a.hist.add(&b.hist).map_err(|source| LatencyError::Merge {
                name: a.name.clone(),
                source,
            })?;
            a.out_of_range = a.out_of_range.saturating_add(b.out_of_range);
            a.rejected = a.rejected.saturating_add(b.rejected);
        }
        Ok(())
    }

    /// A copy of the histograms with `counters` (e.g. `cycles`, `deadline_misses`, `lost`), for
    /// reports and dumps (allocates: at the end of a run).
    pub fn snapshot(&self, counters: &BTreeMap<String, u64>) -> HistogramSet {
        HistogramSet {
            histograms: self
                .series
                .iter()
                .map(|s| NamedHistogram {
                    name: s.name.clone(),
                    hist: s.hist.clone(),
                    out_of_range: s.out_of_range,
                    rejected: s.rejected,
                })
                .collect(),
            counters: counters.clone(),
        }
    }

    /// At exit: writes `<dir>/<process>.hist.json` (lossless, for [`crate::merge`]) and one
    /// `<dir>/<process>.<name>.hgrm` per histogram. Returns the dump's path.
    pub fn write_exit_dir(
        &self,
        dir: &Path,
        process: &str,
        counters: &BTreeMap<String, u64>,
    ) -> Result<std::path::PathBuf, LatencyError> {
        self.snapshot(counters).write_dump(dir, process)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::allocations;

    fn header(seq: u64, t0: u64, stamps: [u64; STAGES]) -> Header {
        let mut h = Header::new(seq, t0);
        for (k, t) in stamps.into_iter().enumerate() {
            h = h.stamped(k, t);
        }
        h
    }

    #[test]
    fn recording_does_not_allocate_or_grow() {
        let mut r = Recorder::pipeline(&["extra"]).unwrap();
        let extra = r.id("extra").unwrap();
        let len_before: Vec<usize> = r.series.iter().map(|s| s.hist.distinct_values()).collect();
        let cap_before = r.series.capacity();
        let h = header(1, 1_000, [2_000, 5_000, 9_000, 14_000, 20_000, 27_000]);
        let before = allocations();
        let mut t = 0_u64;
        for i in 0..200_000_u64 {
            t += 1_000_000 + (i % 7) * 1_000;
            r.record_cycle(t);
            r.record_header(&h);
            r.record(extra, i * 50_000);
            r.record(extra, u64::MAX); // out of range: saturated, counted
            r.record_interval(extra, 10, 5); // negative: rejected
        }
        let after = allocations();
        assert_eq!(after - before, 0, "recording allocated");
        let len_after: Vec<usize> = r.series.iter().map(|s| s.hist.distinct_values()).collect();
        assert_eq!(len_before, len_after);
        assert_eq!(cap_before, r.series.capacity());
        assert_eq!(r.out_of_range(extra), 200_000);
        assert_eq!(r.rejected(extra), 200_000);
        let hist = r.histogram(extra).unwrap();
        assert_eq!(hist.len(), 400_000);
        assert!(hist.max() >= HIGHEST_TRACKABLE_NS);
    }

    #[test]
    fn header_hops_and_end_to_end() {
        let mut r = Recorder::pipeline(&[]).unwrap();
        let ids = *r.pipeline_ids().unwrap();
        r.record_header(&header(
            1,
            1_000,
            [2_000, 5_000, 9_000, 14_000, 20_000, 27_000],
        ));
        let v = |r: &Recorder, id| r.histogram(id).unwrap().max();
        assert_eq!(v(&r, ids.acquire_to_master), 1_000);
        let expected = [3_000, 4_000, 5_000, 6_000, 7_000];
        for (k, e) in expected.iter().enumerate() {
            let h = r.histogram(ids.hops[k]).unwrap();
            assert_eq!(h.len(), 1);
            assert!(h.equivalent(h.max(), *e), "hop {k}: {} vs {e}", h.max());
        }
        let e2e = r.histogram(ids.end_to_end).unwrap();
        assert!(e2e.equivalent(e2e.max(), 19_000));
        // Partly stamped header (as seen by the teleop process): only the hops present.
        let mut r = Recorder::pipeline(&[]).unwrap();
        r.record_header(&header(2, 1_000, [2_000, 3_000, 0, 0, 0, 0]));
        assert_eq!(r.histogram(ids.hops[0]).unwrap().len(), 1);
        assert_eq!(r.histogram(ids.hops[1]).unwrap().len(), 0);
        assert_eq!(r.histogram(ids.end_to_end).unwrap().len(), 0);
        // Out of order: rejected, not recorded.
        r.record_header(&header(3, 1_000, [2_000, 1_500, 0, 0, 0, 0]));
        assert_eq!(r.rejected(ids.hops[0]), 1);
        assert_eq!(r.histogram(ids.hops[0]).unwrap().len(), 1);
    }

    #[test]
    fn cycle_period_is_the_difference_of_calls() {
        let mut r = Recorder::pipeline(&[]).unwrap();
        let id = r.pipeline_ids().unwrap().cycle_period;
        for t in [1_000_000, 2_000_000, 3_050_000] {
            r.record_cycle(t);
        }
        let h = r.histogram(id).unwrap();
        assert_eq!(h.len(), 2);
        assert!(h.equivalent(h.max(), 1_050_000));
        assert!(h.equivalent(h.min(), 1_000_000));
        r.reset();
        assert_eq!(r.histogram(id).unwrap().len(), 0);
    }

    #[test]
    fn swapping_values_takes_them_out_without_allocating() {
        let mut r = Recorder::pipeline(&["extra"]).unwrap();
        let extra = r.id("extra").unwrap();
        let mut spare = r.clone();
        r.record(extra, 5_000);
        r.record(extra, u64::MAX);
        r.record_cycle(1_000_000);
        r.record_cycle(2_000_000);
        let before = allocations();
        assert!(r.swap_values(&mut spare));
        assert_eq!(allocations() - before, 0);
        assert_eq!(r.histogram(extra).unwrap().len(), 0);
        assert_eq!(r.out_of_range(extra), 0);
        assert_eq!(spare.histogram(extra).unwrap().len(), 2);
        assert_eq!(spare.out_of_range(extra), 1);
        // The cycle period goes on from the last call, not from scratch.
        r.record_cycle(3_000_000);
        let period = r.pipeline_ids().unwrap().cycle_period;
        assert_eq!(r.histogram(period).unwrap().len(), 1);
        assert!(!r.swap_values(&mut Recorder::new(&["other"]).unwrap()));
        // The running total of the checkpoints.
        let mut total = spare.clone();
        total.add_values(&spare).unwrap();
        assert_eq!(total.histogram(extra).unwrap().len(), 4);
        assert_eq!(total.out_of_range(extra), 2);
    }

    #[test]
    fn names_are_unique_and_checked() {
        let mut r = Recorder::new(&["a"]).unwrap();
        assert!(matches!(r.add("a"), Err(LatencyError::Duplicate(_))));
        assert!(matches!(r.add("a/b"), Err(LatencyError::BadName(_))));
        assert_eq!(r.names().collect::<Vec<_>>(), vec!["a"]);
        assert!(Recorder::pipeline(&["hop.master_to_teleop"]).is_err());
        // A recorder without pipeline ids ignores headers.
        r.record_header(&header(1, 1, [2, 3, 4, 5, 6, 7]));
        assert_eq!(r.histogram(HistId(0)).unwrap().len(), 0);
    }
}
