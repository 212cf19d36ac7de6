//! Sliding windows of the console's figures: end-to-end latency (p50/p99 and a sparkline of
//! the last seconds) and tracking error (RMS of the last seconds). Fixed capacity, so a
//! console left running for hours uses the same memory.
//!
//! ```
//! use microhand::hmi::stats::Window;
//! let mut w = Window::new(5_000_000_000, 1000);
//! for i in 0..100u64 {
//!     w.push(i * 1_000_000, (i % 10) as f64);
//! }
//! assert_eq!(w.percentile(0.5), Some(5.0));
//! ```

use std::collections::VecDeque;

/// Values with their times, the last `span_ns` of them, at most `capacity`.
#[derive(Debug, Clone)]
pub struct Window {
    span_ns: u64,
    capacity: usize,
    values: VecDeque<(u64, f64)>,
}

impl Window {
    /// A window over the last `span_ns`, keeping at most `capacity` values (the oldest go first).
    pub fn new(span_ns: u64, capacity: usize) -> Self {
        Self {
            span_ns,
            capacity: capacity.max(1),
            values: VecDeque::with_capacity(capacity.min(1 << 16)),
        }
    }

    /// Adds a value at `t_ns` (non-finite values are not figures: ignored) and drops the values
    /// older than the span before it.
    pub fn push(&mut self, t_ns: u64, v: f64) {
        if !v.is_finite() {
            return;
        }
        if self.values.len() == self.capacity {
            self.values.pop_front();
        }
        self.values.push_back((t_ns, v));
        self.expire(t_ns);
    }

    /// Drops the values older than the span before `now_ns`.
    pub fn expire(&mut self, now_ns: u64) {
        while let Some(&(t, _)) = self.values.front() {
            if now_ns.saturating_sub(t) > self.span_ns {
                self.values.pop_front();
            } else {
                break;
            }
        }
    }

    /// Number of values.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// No values.
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// The newest value.
    pub fn last(&self) -> Option<f64> {
        self.values.back().map(|(_, v)| *v)
    }

    /// The `q` quantile (0..=1, nearest rank).
    pub fn percentile(&self, q: f64) -> Option<f64> {
        if self.values.is_empty() {
            return None;
        }
        let mut v: Vec<f64> = self.values.iter().map(|(_, v)| *v).collect();
        v.sort_by(f64::total_cmp);
        let rank = (q.clamp(0.0, 1.0) * (v.len() - 1) as f64).round() as usize;
        v.get(rank).copied()
    }

    /// The largest value.
    pub fn max(&self) -> Option<f64> {
        self.values.iter().map(|(_, v)| *v).reduce(f64::max)
    }

    /// Root mean square.
    pub fn rms(&self) -> Option<f64> {
        if self.values.is_empty() {
            return None;
        }
        let s: f64 = self.values.iter().map(|(_, v)| v * v).sum();
        Some((s / self.values.len() as f64).sqrt())
    }

    /// The window cut into `columns` equal time slices ending at `now_ns`, each slice's maximum
    /// (0 for an empty slice): a sparkline that shows every spike.
    pub fn columns(&self, now_ns: u64, columns: usize) -> Vec<f64> {
        let mut out = vec![0.0; columns];
        if columns == 0 {
            return out;
        }
        let start = now_ns.saturating_sub(self.span_ns);
        let width = (self.span_ns / columns as u64).max(1);
        for &(t, v) in &self.values {
            if t < start {
                continue;
            }
            let i = usize::try_from((t - start) / width)
                .unwrap_or(usize::MAX)
                .min(columns - 1);
            out[i] = out[i].max(v);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_keeps_its_span_and_capacity() {
        let mut w = Window::new(1_000, 4);
        w.push(0, 1.0);
        w.push(500, f64::NAN);
        w.push(600, 3.0);
        assert_eq!(w.len(), 2);
        w.push(1_500, 5.0);
        assert_eq!(w.len(), 2, "the value at 0 expired");
        for t in 1_501..1_510 {
            w.push(t, 1.0);
        }
        assert_eq!(w.len(), 4, "capacity");
        assert_eq!(w.last(), Some(1.0));
        w.expire(10_000);
        assert!(w.is_empty());
        assert_eq!((w.percentile(0.5), w.rms(), w.max()), (None, None, None));
    }

    #[test]
    fn percentiles_rms_and_columns() {
        let mut w = Window::new(10_000, 1000);
        for i in 0..100u64 {
            w.push(i * 100, i as f64 + 1.0);
        }
        assert_eq!(w.percentile(0.5), Some(51.0));
        assert_eq!(w.percentile(0.99), Some(99.0));
        assert_eq!(w.percentile(1.0), Some(100.0));
        assert_eq!(w.max(), Some(100.0));
        let mut c = Window::new(10_000, 10);
        c.push(0, 3.0);
        c.push(0, 4.0);
        assert_eq!(c.rms(), Some((12.5f64).sqrt()));
        let cols = w.columns(10_000, 10);
        assert_eq!(cols.len(), 10);
        assert_eq!(cols[0], 10.0);
        assert_eq!(cols[9], 100.0);
        assert!(w.columns(10_000, 0).is_empty());
    }
}
