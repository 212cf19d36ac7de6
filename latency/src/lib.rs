//! Latency measurement of the MicroHand pipeline: allocation-free HdrHistograms per hop, end to
//! end and of the master's cycle period, HdrHistogram `.hgrm` percentile distributions, a JSON
//! summary, lossless dumps that the launcher merges across processes, and SVG percentile plots.
//!
//! Why: a master-slave loop is judged by its worst cycles, not its mean. The paper's control
//! loop closes over every stage of the pipeline (eqs. 25-27 per cycle) and the stability analysis
//! of eqs. 28-34 depends on the round-trip delay `T1 + T2`; the measured tail of the latency is
//! therefore what has to be compared with the delay margin (`microhand stability --max-delay`).
//! HdrHistogram keeps the whole distribution (3 significant digits over 1 ns..10 s) in a fixed
//! array, so the cycle can record without allocating, and the tails of several processes can be
//! merged exactly afterwards (percentiles cannot be averaged).
//!
//! * [`Recorder`]: the histograms of one process, created at start; [`Recorder::record`] and
//!   [`Recorder::record_header`] never allocate (see the type's docs).
//! * [`hgrm`]: the exact text format of HdrHistogram's `outputPercentileDistribution`, which the
//!   HdrHistogram online plotter reads, and a parser for it.
//! * [`report`]: [`HistogramSet`] (named histograms plus caller-supplied counters), its JSON
//!   [`Summary`], per-process [`Dump`]s (V2 + DEFLATE, base64, inside JSON) written at exit, and
//!   [`merge`] for the launcher.
//! * [`svg`]: percentile plots in the style of the HdrHistogram plotter, several series per plot.

pub mod hgrm;
pub mod recorder;
pub mod report;
pub mod svg;

pub use recorder::{HistId, PipelineIds, Recorder};
pub use report::{Dump, HistSummary, HistogramSet, NamedHistogram, Summary, merge, read_dumps};

use std::path::PathBuf;

/// Lowest discernible value of every histogram, ns.
pub const LOWEST_DISCERNIBLE_NS: u64 = 1;
/// Highest trackable value of every histogram, ns (10 s). Larger values are counted as out of
/// range and recorded saturated at this value.
pub const HIGHEST_TRACKABLE_NS: u64 = 10_000_000_000;
/// Significant decimal digits kept by every histogram.
pub const SIGNIFICANT_DIGITS: u8 = 3;
/// Value-unit scaling ratio of the reports: recorded nanoseconds are printed in microseconds.
pub const NS_PER_US: f64 = 1000.0;
/// Percentile ticks per half distance of the `.hgrm` output (HdrHistogram's default).
pub const TICKS_PER_HALF_DISTANCE: u32 = 5;

/// The histogram type used throughout (u64 counts).
pub type Histogram = hdrhistogram::Histogram<u64>;

/// A new empty histogram with the crate's fixed range and precision (allocates: call at start).
pub fn new_histogram() -> Result<Histogram, LatencyError> {
    Ok(Histogram::new_with_bounds(
        LOWEST_DISCERNIBLE_NS,
        HIGHEST_TRACKABLE_NS,
        SIGNIFICANT_DIGITS,
    )?)
}

/// Errors of the latency crate (none can happen while recording).
#[derive(Debug, thiserror::Error)]
pub enum LatencyError {
    /// The histogram could not be created.
    #[error("cannot create a histogram: {0}")]
    Create(#[from] hdrhistogram::CreationError),
    /// Two histograms of one recorder or dump have the same name.
    #[error("duplicate histogram name {0:?}")]
    Duplicate(String),
    /// A histogram name that cannot be used in a file name.
    #[error(
        "histogram or process name {0:?} must be non-empty ASCII letters, digits, '.', '_' or '-'"
    )]
    BadName(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// A histogram could not be serialized.
    #[error("cannot serialize histogram {name:?}: {message}")]
    Serialize {
        /// Histogram name.
        name: String,
        /// The cause.
        message: String,
    },
    /// A dump could not be read back.
    #[error("cannot read dump {path}: {message}")]
    Deserialize {
        /// The dump file.
        path: PathBuf,
        /// The cause.
        message: String,
    },
    /// Two histograms could not be added.
    #[error("cannot merge histogram {name:?}: {source}")]
    Merge {
        /// Histogram name.
        name: String,
        /// The cause.
        source: hdrhistogram::AdditionError,
    },
    /// A `.hgrm` text is not in the expected format.
    #[error(".hgrm line {line}: {message}")]
    Hgrm {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

/// Checks that `name` is usable in a file name (`[A-Za-z0-9._-]+`, not starting with '.').
pub fn check_name(name: &str) -> Result<(), LatencyError> {
    let ok = !name.is_empty()
        && !name.starts_with('.')
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'.' | b'_' | b'-'));
    if ok {
        Ok(())
    } else {
        Err(LatencyError::BadName(name.to_owned()))
    }
}

#[cfg(test)]
mod alloc_counter {
    //! A counting global allocator for this crate's unit tests (per thread, so that tests
    //! running in parallel do not disturb each other).
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
    }

    /// Allocations (alloc, alloc_zeroed, realloc) made by the current thread so far.
    pub fn allocations() -> u64 {
        ALLOCATIONS.try_with(Cell::get).unwrap_or(0)
    }

    fn count() {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
    }

    struct Counting;

    // SAFETY: forwards every call unchanged to the system allocator.
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            count();
            // SAFETY: same contract as the caller's.
            unsafe { System.alloc(layout) }
        }

        unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
            count();
            // SAFETY: same contract as the caller's.
            unsafe { System.alloc_zeroed(layout) }
        }

        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            count();
            // SAFETY: same contract as the caller's.
            unsafe { System.realloc(ptr, layout, new_size) }
        }

        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: same contract as the caller's.
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    #[global_allocator]
    static GLOBAL: Counting = Counting;
}

#[cfg(test)]
pub(crate) use alloc_counter::allocations;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names() {
        assert!(check_name("hop.master_to_teleop").is_ok());
        assert!(check_name("e2e-1").is_ok());
        for bad in ["", ".x", "a/b", "a b", "ü"] {
            assert!(check_name(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn allocation_counter_counts() {
        let before = allocations();
        let v = std::hint::black_box(vec![1_u8; 64]);
        assert!(allocations() > before);
        drop(v);
    }

    #[test]
    fn histogram_range() {
        let h = new_histogram().unwrap();
        assert_eq!(h.low(), LOWEST_DISCERNIBLE_NS);
        assert!(h.high() >= HIGHEST_TRACKABLE_NS);
        assert_eq!(h.sigfig(), SIGNIFICANT_DIGITS);
        assert!(!h.is_auto_resize());
    }
}
