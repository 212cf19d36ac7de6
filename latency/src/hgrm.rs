//! HdrHistogram percentile distribution text (`.hgrm`).
//!
//! Why this exact format: it is what HdrHistogram's `outputPercentileDistribution` prints and
//! what the HdrHistogram online plotter (and most HdrHistogram tooling) reads, so a run's files
//! can be dropped into those tools unchanged. Layout, as in the Java `AbstractHistogram`:
//!
//! ```text
//!        Value     Percentile TotalCount 1/(1-Percentile)
//!
//!        1.023 0.000000000000          1           1.00
//!      ...
//!     1000.447 1.000000000000     100000
//! #[Mean    =      500.123, StdDeviation   =      288.675]
//! #[Max     =     1000.447, Total count    =       100000]
//! #[Buckets =           24, SubBuckets     =         2048]
//! ```
//!
//! Header `%12s %14s %10s %14s` and an empty line; one row per percentile step
//! (`percentileTicksPerHalfDistance` = 5) as `%12.{d}f %2.12f %10d %14.2f`, with `d` the number of
//! significant digits and values divided by the value-unit scaling ratio (1000: ns to µs); the
//! last row (percentile 1.0) has no `1/(1-Percentile)` column; then the three footer lines.
//! Values are the highest equivalent value of each iterated bucket, the mean and standard
//! deviation use each bucket's median equivalent value, as in HdrHistogram.

use crate::{Histogram, LatencyError};
use std::fmt::Write as _;

/// Writes the percentile distribution of `hist` in HdrHistogram's text format (module docs).
pub fn percentile_distribution(
    hist: &Histogram,
    ticks_per_half_distance: u32,
    scaling: f64,
) -> String {
    let d = usize::from(hist.sigfig());
    let mut out = String::new();
    let _ = write!(
        out,
        "{:>12} {:>14} {:>10} {:>14}\n\n",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    );
    let mut total = 0_u64;
    if !hist.is_empty() {
        for v in hist.iter_quantiles(ticks_per_half_distance.max(1)) {
            total = total.saturating_add(v.count_since_last_iteration());
            let value = v.value_iterated_to() as f64 / scaling;
            let q = v.quantile_iterated_to();
            if q < 1.0 {
                let _ = writeln!(
                    out,
                    "{value:>12.d$} {q:>2.12} {total:>10} {:>14.2}",
                    1.0 / (1.0 - q)
                );
            } else {
                let _ = writeln!(out, "{value:>12.d$} {q:>2.12} {total:>10}");
            }
        }
    }
    let _ = writeln!(
        out,
        "#[Mean    = {:>12.d$}, StdDeviation   = {:>12.d$}]",
        hist.mean() / scaling,
        hist.stdev() / scaling
    );
    let _ = writeln!(
        out,
        "#[Max     = {:>12.d$}, Total count    = {:>12}]",
        hist.max() as f64 / scaling,
        hist.len()
    );
    let _ = writeln!(
        out,
        "#[Buckets = {:>12}, SubBuckets     = {:>12}]",
        hist.buckets(),
        sub_bucket_count(hist.sigfig())
    );
    out
}

/// HdrHistogram's sub-bucket count for `sigfig` digits: the power of two at or above
/// `2 * 10^sigfig` (2048 for 3 digits).
pub fn sub_bucket_count(sigfig: u8) -> u64 {
    let largest = 2 * 10_u64.pow(u32::from(sigfig));
    largest.next_power_of_two().max(2)
}

/// One row of a `.hgrm` text.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Row {
    /// Value, in the file's unit (µs for this crate).
    pub value: f64,
    /// Percentile as a fraction in `[0, 1]`.
    pub percentile: f64,
    /// Count of values at or below `value`.
    pub total_count: u64,
    /// `1/(1-Percentile)`; `None` on the last row.
    pub inverse: Option<f64>,
}

/// A parsed `.hgrm` text.
#[derive(Debug, Clone, PartialEq)]
pub struct Parsed {
    /// The rows, in order.
    pub rows: Vec<Row>,
    /// Footer mean.
    pub mean: f64,
    /// Footer standard deviation.
    pub std_deviation: f64,
    /// Footer max.
    pub max: f64,
    /// Footer total count.
    pub total_count: u64,
    /// Footer bucket count.
    pub buckets: u64,
    /// Footer sub-bucket count.
    pub sub_buckets: u64,
}

fn bad(line: usize, message: impl Into<String>) -> LatencyError {
    LatencyError::Hgrm {
        line,
        message: message.into(),
    }
}

fn number<T: std::str::FromStr>(line: usize, s: &str) -> Result<T, LatencyError> {
    s.trim()
        .parse()
        .map_err(|_| bad(line, format!("not a number: {s:?}")))
}

/// Parses a footer line `#[A = x, B = y]` into `(x, y)`.
fn footer(line: usize, text: &str, a: &str, b: &str) -> Result<(String, String), LatencyError> {
    let inner = text
        .strip_prefix("#[")
        .and_then(|t| t.strip_suffix(']'))
        .ok_or_else(|| bad(line, "footer must be #[...]"))?;
    let (left, right) = inner
        .split_once(',')
        .ok_or_else(|| bad(line, "footer needs two fields"))?;
    let field = |part: &str, key: &str| -> Result<String, LatencyError> {
        let (k, v) = part
            .split_once('=')
            .ok_or_else(|| bad(line, "footer field needs '='"))?;
        if k.trim() != key {
            return Err(bad(line, format!("expected {key}, found {}", k.trim())));
        }
        Ok(v.trim().to_owned())
    };
    Ok((field(left, a)?, field(right, b)?))
}

/// Parses and checks a `.hgrm` text: the exact header, rows with non-decreasing values,
/// percentiles and counts, the last row at percentile 1 without an inverse column, and the three
/// footer lines.
pub fn parse(text: &str) -> Result<Parsed, LatencyError> {
    let lines: Vec<&str> = text.lines().collect();
    let header = format!(
        "{:>12} {:>14} {:>10} {:>14}",
        "Value", "Percentile", "TotalCount", "1/(1-Percentile)"
    );
    if lines.first() != Some(&header.as_str()) {
        return Err(bad(1, "header line differs from HdrHistogram's"));
    }
    if lines.get(1) != Some(&"") {
        return Err(bad(2, "an empty line must follow the header"));
    }
    let mut rows = Vec::new();
    let mut i = 2;
    while let Some(line) = lines.get(i) {
        if line.starts_with('#') {
            break;
        }
        let n = i + 1;
        let f: Vec<&str> = line.split_whitespace().collect();
        let row = match f.as_slice() {
            [v, p, c, inv] => Row {
                value: number(n, v)?,
                percentile: number(n, p)?,
                total_count: number(n, c)?,
                inverse: Some(number(n, inv)?),
            },
            [v, p, c] => Row {
                value: number(n, v)?,
                percentile: number(n, p)?,
                total_count: number(n, c)?,
                inverse: None,
            },
            _ => return Err(bad(n, "a row has 3 or 4 columns")),
        };
        if let Some(prev) = rows.last().copied() {
            let prev: Row = prev;
            if row.value < prev.value
                || row.percentile < prev.percentile
                || row.total_count < prev.total_count
            {
                return Err(bad(n, "rows must not decrease"));
            }
            if prev.inverse.is_none() {
                return Err(bad(n, "only the last row may lack 1/(1-Percentile)"));
            }
        }
        if !(0.0..=1.0).contains(&row.percentile) {
            return Err(bad(n, "percentile outside [0, 1]"));
        }
        rows.push(row);
        i += 1;
    }
    if let Some(last) = rows.last()
        && (last.inverse.is_some() || last.percentile != 1.0)
    {
        return Err(bad(
            i,
            "the last row must be at percentile 1 without an inverse",
        ));
    }
    let get = |k: usize| {
        lines
            .get(k)
            .copied()
            .ok_or_else(|| bad(k + 1, "missing footer"))
    };
    let (mean, sd) = footer(i + 1, get(i)?, "Mean", "StdDeviation")?;
    let (max, count) = footer(i + 2, get(i + 1)?, "Max", "Total count")?;
    let (buckets, sub) = footer(i + 3, get(i + 2)?, "Buckets", "SubBuckets")?;
    if lines.len() != i + 3 {
        return Err(bad(i + 4, "text after the footer"));
    }
    let parsed = Parsed {
        rows,
        mean: number(i + 1, &mean)?,
        std_deviation: number(i + 1, &sd)?,
        max: number(i + 2, &max)?,
        total_count: number(i + 2, &count)?,
        buckets: number(i + 3, &buckets)?,
        sub_buckets: number(i + 3, &sub)?,
    };
    if let Some(last) = parsed.rows.last()
        && last.total_count != parsed.total_count
    {
        return Err(bad(i, "last row's TotalCount differs from the footer's"));
    }
    Ok(parsed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{NS_PER_US, TICKS_PER_HALF_DISTANCE, new_histogram};

    fn uniform() -> Histogram {
        let mut h = new_histogram().unwrap();
        for us in 1..=10_000_u64 {
            h.record(us * 1000).unwrap();
        }
        h
    }

    #[test]
    fn format_matches_hdrhistogram() {
        let h = uniform();
        let text = percentile_distribution(&h, TICKS_PER_HALF_DISTANCE, NS_PER_US);
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(
            lines[0],
            "       Value     Percentile TotalCount 1/(1-Percentile)"
        );
        assert_eq!(lines[1], "");
        // First row: the minimum (1 µs recorded exactly), percentile 0.
        assert_eq!(
            lines[2],
            "       1.000 0.000000000000          1           1.00"
        );
        let n = lines.len();
        assert!(lines[n - 3].starts_with("#[Mean    = "), "{}", lines[n - 3]);
        assert!(lines[n - 2].starts_with("#[Max     = "), "{}", lines[n - 2]);
        assert_eq!(
            lines[n - 1],
            "#[Buckets =           24, SubBuckets     =         2048]"
        );
        assert!(
            lines[n - 2].ends_with("Total count    =        10000]"),
            "{}",
            lines[n - 2]
        );
        // Last row: percentile 1, three columns.
        let last: Vec<&str> = lines[n - 4].split_whitespace().collect();
        assert_eq!(last.len(), 3);
        assert_eq!(last[1], "1.000000000000");
        assert_eq!(last[2], "10000");
        // Column widths of a middle row: 12 + 1 + 14 + 1 + 10 + 1 + 14.
        assert_eq!(
            lines[3].len(),
            12 + 1 + 14 + 1 + 10 + 1 + 14,
            "{:?}",
            lines[3]
        );
    }

    #[test]
    fn percentiles_are_right_on_known_data() {
        let h = uniform();
        let text = percentile_distribution(&h, TICKS_PER_HALF_DISTANCE, NS_PER_US);
        let p = parse(&text).unwrap();
        assert_eq!(p.total_count, 10_000);
        assert_eq!(p.sub_buckets, 2048);
        assert_eq!(p.buckets, u64::from(h.buckets()));
        assert!((p.mean - 5000.5).abs() < 5.0, "{}", p.mean);
        // Uniform 1..10000: stddev = sqrt((n^2 - 1)/12).
        assert!(
            (p.std_deviation - 2886.75).abs() < 5.0,
            "{}",
            p.std_deviation
        );
        assert!((p.max - 10_000.0).abs() <= 10.0, "{}", p.max);
        // Percentile steps as HdrHistogram: 0, 0.1, ..., 0.5, 0.55, ..., 0.75, 0.775, ...
        let ps: Vec<f64> = p.rows.iter().map(|r| r.percentile).collect();
        for (got, want) in ps.iter().zip([
            0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.775,
        ]) {
            assert!((got - want).abs() < 1e-12, "{ps:?}");
        }
        // Each row's value is the value at that percentile within the histogram's precision.
        for r in &p.rows {
            let exact = (r.percentile * 10_000.0).ceil().max(1.0);
            assert!((r.value - exact).abs() <= exact * 1e-3 + 1e-3, "{r:?}");
            assert!(
                (r.total_count as f64 - exact).abs() <= exact * 1e-3 + 1.0,
                "{r:?}"
            );
            if let Some(inv) = r.inverse {
                assert!((inv - 1.0 / (1.0 - r.percentile)).abs() < 0.006, "{r:?}");
            }
        }
    }

    #[test]
    fn empty_histogram_has_header_and_footer_only() {
        let h = new_histogram().unwrap();
        let text = percentile_distribution(&h, TICKS_PER_HALF_DISTANCE, NS_PER_US);
        let p = parse(&text).unwrap();
        assert!(p.rows.is_empty());
        assert_eq!(p.total_count, 0);
    }

    #[test]
    fn malformed_text_is_rejected() {
        let h = uniform();
        let text = percentile_distribution(&h, TICKS_PER_HALF_DISTANCE, NS_PER_US);
        assert!(parse(&text.replacen("Value", "Valu", 1)).is_err());
        let no_footer: String = text.lines().take(10).map(|l| format!("{l}\n")).collect();
        assert!(parse(&no_footer).is_err());
        assert!(parse(&format!("{text}extra\n")).is_err());
        assert_eq!(sub_bucket_count(2), 256);
        assert_eq!(sub_bucket_count(3), 2048);
    }
}
