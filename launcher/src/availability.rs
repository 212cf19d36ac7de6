//! The safety summary of a run, from the watchdog's [`SafetySample`]: the state (permitted,
//! hold, latched), holds (count, total, longest), latches with their causes, and availability,
//! the share of engaged cycles in which motion was permitted and reached the drives. Shown by `microhand status`
//! (text and `--json`) and at the end of `microhand up`.
//!
//! ```
//! use microhand::availability::Summary;
//! use microhand_types::sample::{SafetySample, reason};
//! let s = SafetySample {
//!     holds: 2, hold_total_us: 9_000, hold_longest_us: 6_000,
//!     engaged_cycles: 10_000, engaged_permitted_cycles: 9_991,
//!     latches: 1, latch_causes: reason::PROCESS_DEAD, ..SafetySample::default()
//! };
//! let m = Summary::of(&s);
//! assert_eq!(m.availability_pct, Some(99.91));
//! // Rounded down: 25 cycles lost in 524 871 is not 100.00 %.
//! assert_eq!(microhand::availability::pct(524_846, 524_871), Some(99.99));
//! assert_eq!(m.latch_causes, vec!["process_dead"]);
//! assert!(m.to_string().contains("holds 2 (total 9.0 ms, longest 6.0 ms)"));
//! ```

use microhand_types::sample::{SafetySample, reason};
use serde::Serialize;

/// Availability in percent, `permitted` of `engaged` cycles, rounded *down* to 0.01 %: a run
/// that lost a cycle never shows 100.00 % (None when never engaged).
pub fn pct(permitted: u64, engaged: u64) -> Option<f64> {
    (engaged > 0).then(|| (10_000.0 * permitted as f64 / engaged as f64).floor() / 100.0)
}

/// What a run's safety counters say (the watchdog's counters since it started).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// `permitted`, `hold`, `latched` or `not permitted` (mode hold, not ready, no engagement).
    pub state: &'static str,
    /// Names of the latched reasons in force (empty when not latched).
    pub latched_reasons: Vec<&'static str>,
    /// Names of the hold reasons of the hold in force.
    pub hold_reasons: Vec<&'static str>,
    /// Holds since the watchdog started.
    pub holds: u32,
    /// Total time in holds, ms.
    pub hold_total_ms: f64,
    /// Longest hold, ms.
    pub hold_longest_ms: f64,
    /// E-stop latches since the watchdog started.
    pub latches: u32,
    /// Names of every latch cause since start.
    pub latch_causes: Vec<&'static str>,
    /// Engaged cycles.
    pub engaged_cycles: u64,
    /// Engaged cycles with motion permitted.
    pub engaged_permitted_cycles: u64,
    /// 100 x permitted / engaged, rounded to 0.01 % (None before any engagement).
    pub availability_pct: Option<f64>,
}

fn names(bits: u32) -> Vec<&'static str> {
    reason::NAMES
        .iter()
        .enumerate()
        .filter(|(i, _)| bits & (1 << i) != 0)
        .map(|(_, n)| *n)
        .collect()
}

impl Summary {
    /// The summary of one safety sample.
    pub fn of(s: &SafetySample) -> Self {
        let state = if s.estop_latched == 1 {
            "latched"
        } else if s.hold == 1 {
            "hold"
        } else if s.motion_permitted == 1 {
            "permitted"
        } else {
            "not permitted"
        };
        let availability_pct = pct(s.engaged_permitted_cycles, s.engaged_cycles);
        Self {
            state,
            latched_reasons: if s.estop_latched == 1 {
                names(s.reason & !reason::NOT_READY)
            } else {
                Vec::new()
            },
            hold_reasons: names(s.hold_reason),
            holds: s.holds,
            hold_total_ms: s.hold_total_us as f64 / 1000.0,
            hold_longest_ms: s.hold_longest_us as f64 / 1000.0,
            latches: s.latches,
            latch_causes: names(s.latch_causes),
            engaged_cycles: s.engaged_cycles,
            engaged_permitted_cycles: s.engaged_permitted_cycles,
            availability_pct,
        }
    }
}

impl std::fmt::Display for Summary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "safety: {}", self.state)?;
        if !self.latched_reasons.is_empty() {
            write!(f, " ({})", self.latched_reasons.join(", "))?;
        }
        if !self.hold_reasons.is_empty() {
            write!(f, " ({})", self.hold_reasons.join(", "))?;
        }
        write!(
            f,
            "; holds {} (total {:.1} ms, longest {:.1} ms); latches {}",
            self.holds, self.hold_total_ms, self.hold_longest_ms, self.latches
        )?;
        if !self.latch_causes.is_empty() {
            write!(f, " ({})", self.latch_causes.join(", "))?;
        }
        match self.availability_pct {
            Some(p) => write!(
                f,
                "; availability {p:.2} % ({} of {} engaged cycles with motion)",
                self.engaged_permitted_cycles, self.engaged_cycles
            ),
            None => write!(f, "; availability - (never engaged)"),
        }
    }
}

/// Reads the newest safety sample of the running pipeline `prefix` on `node`, waiting up to
/// `wait` for one (the watchdog publishes every `watchdog.period_us`).
pub fn read(
    node: &iceoryx2::prelude::Node<microhand_types::ipc::Svc>,
    prefix: &str,
    wait: std::time::Duration,
) -> anyhow::Result<Option<SafetySample>> {
    let r = microhand_types::ipc::Reader::<SafetySample>::open(
        node,
        prefix,
        &microhand_types::ipc::SAFETY,
        None,
    )?;
    let end = std::time::Instant::now() + wait;
    loop {
        if let (Some(s), _) = r.latest()? {
            return Ok(Some(s));
        }
        if std::time::Instant::now() >= end {
            return Ok(None);
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_and_reasons() {
        let latched = SafetySample {
            estop_latched: 1,
            reason: reason::STAGE_DEADLINE | reason::NOT_READY,
            latches: 1,
            latch_causes: reason::STAGE_DEADLINE,
            ..SafetySample::default()
        };
        let m = Summary::of(&latched);
        assert_eq!(m.state, "latched");
        assert_eq!(m.latched_reasons, vec!["stage_deadline"]);
        assert_eq!(m.availability_pct, None);
        assert!(m.to_string().contains("latches 1 (stage_deadline)"), "{m}");
        let hold = SafetySample {
            hold: 1,
            hold_reason: reason::STAGE_LATE,
            ..SafetySample::default()
        };
        let m = Summary::of(&hold);
        assert_eq!(
            (m.state, m.hold_reasons.clone()),
            ("hold", vec!["stage_late"])
        );
        let v = serde_json::to_value(&m).unwrap();
        assert_eq!(v["state"], "hold");
        assert_eq!(v["holds"], 0);
    }
}
