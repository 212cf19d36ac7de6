//! Reports at the end of a run, and the lossless per-process dumps merged by the launcher.
//!
//! Why dumps: each pipeline process records the hops it sees in its own address space; the tail
//! of the whole pipeline is only known after adding the histograms (percentiles of parts cannot
//! be combined). Each process therefore writes, at exit, `<process>.hist.json` holding every
//! histogram in HdrHistogram's V2 + DEFLATE serialization (base64, lossless and compact) with its
//! out-of-range and rejected counters and the caller's counters, next to human-readable
//! `<process>.<name>.hgrm` files. The launcher reads the dumps back ([`read_dumps`]), adds them
//! ([`merge`]) and writes the run's report ([`HistogramSet::write_report`]): one `.hgrm` per
//! histogram plus `summary.json`.

use crate::hgrm::percentile_distribution;
use crate::{
    Histogram, LatencyError, NS_PER_US, TICKS_PER_HALF_DISTANCE, check_name, new_histogram,
};
use base64::Engine as _;
use base64::engine::general_purpose::STANDARD as BASE64;
use hdrhistogram::serialization::{Deserializer, Serializer as _, V2DeflateSerializer};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Format tag of a [`Dump`].
pub const DUMP_FORMAT: &str = "microhand-latency-dump-v1";
/// File name suffix of a dump.
pub const DUMP_SUFFIX: &str = ".hist.json";
/// File name of the JSON summary of a report.
pub const SUMMARY_FILE: &str = "summary.json";

/// One named histogram with its counters.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedHistogram {
    /// Name (also the `.hgrm` file stem).
    pub name: String,
    /// The histogram, ns.
    pub hist: Histogram,
    /// Values above the range, recorded saturated.
    pub out_of_range: u64,
    /// Negative intervals, not recorded.
    pub rejected: u64,
}

/// Histograms and counters of a process or of a merged run.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HistogramSet {
    /// The histograms, in order.
    pub histograms: Vec<NamedHistogram>,
    /// Counters supplied by the caller (`cycles`, `deadline_misses`, `lost`, ...).
    pub counters: BTreeMap<String, u64>,
}

/// Summary of one histogram, in microseconds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HistSummary {
    /// Histogram name.
    pub name: String,
    /// Number of recorded values.
    pub count: u64,
    /// Smallest value, µs.
    pub min_us: f64,
    /// Median, µs.
    pub p50_us: f64,
    /// 90th percentile, µs.
    pub p90_us: f64,
    /// 99th percentile, µs.
    pub p99_us: f64,
    /// 99.9th percentile, µs.
    pub p99_9_us: f64,
    /// 99.99th percentile, µs.
    pub p99_99_us: f64,
    /// Largest value, µs.
    pub max_us: f64,
    /// Mean, µs.
    pub mean_us: f64,
    /// Standard deviation, µs.
    pub stddev_us: f64,
    /// Values above the range (recorded saturated).
    pub out_of_range: u64,
    /// Negative intervals (not recorded).
    pub rejected: u64,
}

impl HistSummary {
    /// The summary of `h` (all zeros when empty).
    pub fn of(h: &NamedHistogram) -> Self {
        let hist = &h.hist;
        let us = |ns: u64| ns as f64 / NS_PER_US;
        let q = |quantile: f64| {
            if hist.is_empty() {
                0.0
            } else {
                us(hist.value_at_quantile(quantile))
            }
        };
        let empty = hist.is_empty();
        Self {
            name: h.name.clone(),
            count: hist.len(),
            min_us: if empty { 0.0 } else { us(hist.min()) },
            p50_us: q(0.5),
            p90_us: q(0.9),
            p99_us: q(0.99),
            p99_9_us: q(0.999),
            p99_99_us: q(0.9999),
            max_us: if empty { 0.0 } else { us(hist.max()) },
            mean_us: hist.mean() / NS_PER_US,
            stddev_us: hist.stdev() / NS_PER_US,
            out_of_range: h.out_of_range,
            rejected: h.rejected,
        }
    }
}

/// The JSON summary of a run (`summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Unit of every `*_us` field.
    pub unit: String,
    /// One entry per histogram.
    pub histograms: Vec<HistSummary>,
    /// The caller's counters.
    pub counters: BTreeMap<String, u64>,
}

/// One histogram inside a [`Dump`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DumpedHistogram {
    /// Name.
    pub name: String,
    /// Values above the range.
    pub out_of_range: u64,
    /// Negative intervals.
    pub rejected: u64,
    /// HdrHistogram V2 + DEFLATE serialization, base64 (standard alphabet, padded).
    pub v2_deflate_base64: String,
}

/// The lossless dump of one process, written at exit as `<process>.hist.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dump {
    /// [`DUMP_FORMAT`].
    pub format: String,
    /// Process name.
    pub process: String,
    /// The histograms.
    pub histograms: Vec<DumpedHistogram>,
    /// The process's counters.
    pub counters: BTreeMap<String, u64>,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> LatencyError + '_ {
    move |source| LatencyError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `bytes` to `path` through a temporary file and a rename, so a reader never sees half
/// a file.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), LatencyError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = PathBuf::from(tmp);
    std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

impl HistogramSet {
    /// The histogram called `name`.
    pub fn get(&self, name: &str) -> Option<&NamedHistogram> {
        self.histograms.iter().find(|h| h.name == name)
    }

    /// The JSON summary.
    pub fn summary(&self) -> Summary {
        Summary {
            unit: "us".to_owned(),
            histograms: self.histograms.iter().map(HistSummary::of).collect(),
            counters: self.counters.clone(),
        }
    }

    /// The `.hgrm` text of each histogram, `(name, text)`.
    pub fn percentile_distributions(&self) -> Vec<(String, String)> {
        self.histograms
            .iter()
            .map(|h| {
                (
                    h.name.clone(),
                    percentile_distribution(&h.hist, TICKS_PER_HALF_DISTANCE, NS_PER_US),
                )
            })
            .collect()
    }

    /// Writes the report of a run into `dir` (created if needed): `<name>.hgrm` per histogram
    /// and [`SUMMARY_FILE`]. Returns the files written.
    pub fn write_report(&self, dir: &Path) -> Result<Vec<PathBuf>, LatencyError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let mut written = Vec::new();
        for (name, text) in self.percentile_distributions() {
            check_name(&name)?;
            let path = dir.join(format!("{name}.hgrm"));
            write_atomic(&path, text.as_bytes())?;
            written.push(path);
        }
        let path = dir.join(SUMMARY_FILE);
        let json =
            serde_json::to_vec_pretty(&self.summary()).map_err(|e| LatencyError::Serialize {
                name: SUMMARY_FILE.to_owned(),
                message: e.to_string(),
            })?;
        write_atomic(&path, &json)?;
        written.push(path);
        Ok(written)
    }

    /// The lossless dump of this set for process `process`.
    pub fn to_dump(&self, process: &str) -> Result<Dump, LatencyError> {
        check_name(process)?;
        let mut serializer = V2DeflateSerializer::new();
        let mut histograms = Vec::with_capacity(self.histograms.len());
        for h in &self.histograms {
            let mut bytes = Vec::new();
            serializer
                .serialize(&h.hist, &mut bytes)
                .map_err(|e| LatencyError::Serialize {
                    name: h.name.clone(),
                    message: format!("{e:?}"),
                })?;
            histograms.push(DumpedHistogram {
                name: h.name.clone(),
                out_of_range: h.out_of_range,
                rejected: h.rejected,
                v2_deflate_base64: BASE64.encode(&bytes),
            });
        }
        Ok(Dump {
            format: DUMP_FORMAT.to_owned(),
            process: process.to_owned(),
            histograms,
            counters: self.counters.clone(),
        })
    }

    /// Writes `<dir>/<process>.hist.json` and `<dir>/<process>.<name>.hgrm` (dir created if
    /// needed); returns the dump's path.
    pub fn write_dump(&self, dir: &Path, process: &str) -> Result<PathBuf, LatencyError> {
        let dump = self.to_dump(process)?;
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        for (name, text) in self.percentile_distributions() {
            check_name(&name)?;
            write_atomic(&dir.join(format!("{process}.{name}.hgrm")), text.as_bytes())?;
        }
        let path = dir.join(format!("{process}{DUMP_SUFFIX}"));
        let json = serde_json::to_vec(&dump).map_err(|e| LatencyError::Serialize {
            name: process.to_owned(),
            message: e.to_string(),
        })?;
        write_atomic(&path, &json)?;
        Ok(path)
    }
}

impl Dump {
    /// Decodes the histograms (the `path` is only for error messages).
    pub fn decode(&self, path: &Path) -> Result<HistogramSet, LatencyError> {
        let fail = |message: String| LatencyError::Deserialize {
            path: path.to_path_buf(),
            message,
        };
        if self.format != DUMP_FORMAT {
            return Err(fail(format!(
                "format {:?}, expected {DUMP_FORMAT:?}",
                self.format
            )));
        }
        let mut deserializer = Deserializer::new();
        let mut histograms = Vec::with_capacity(self.histograms.len());
        for d in &self.histograms {
            let bytes = BASE64
                .decode(d.v2_deflate_base64.as_bytes())
                .map_err(|e| fail(format!("{}: base64: {e}", d.name)))?;
            let hist: Histogram = deserializer
                .deserialize(&mut bytes.as_slice())
                .map_err(|e| fail(format!("{}: {e}", d.name)))?;
            if histograms.iter().any(|h: &NamedHistogram| h.name == d.name) {
                return Err(LatencyError::Duplicate(d.name.clone()));
            }
            histograms.push(NamedHistogram {
                name: d.name.clone(),
                hist,
                out_of_range: d.out_of_range,
                rejected: d.rejected,
            });
        }
        Ok(HistogramSet {
            histograms,
            counters: self.counters.clone(),
        })
    }

    /// Reads one dump file.
    pub fn read(path: &Path) -> Result<Self, LatencyError> {
        let text = std::fs::read(path).map_err(io_err(path))?;
        serde_json::from_slice(&text).map_err(|e| LatencyError::Deserialize {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
    }
}

/// Reads and decodes every `*.hist.json` in `dir`, sorted by file name: `(process, set)`.
pub fn read_dumps(dir: &Path) -> Result<Vec<(String, HistogramSet)>, LatencyError> {
    let mut paths = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let path = entry.map_err(io_err(dir))?.path();
        if path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.ends_with(DUMP_SUFFIX))
        {
            paths.push(path);
        }
    }
    paths.sort();
    paths
        .iter()
        .map(|p| {
            let dump = Dump::read(p)?;
            Ok((dump.process.clone(), dump.decode(p)?))
        })
        .collect()
}

/// Adds sets: histograms with the same name are added (in first-seen order), counters with the
/// same key summed. Processes must record distinct hops, or the caller renames them first
/// (e.g. `process.name`), or a hop seen by two processes is counted twice.
pub fn merge<'a>(
    sets: impl IntoIterator<Item = &'a HistogramSet>,
) -> Result<HistogramSet, LatencyError> {
    let mut out = HistogramSet::default();
    for set in sets {
        for h in &set.histograms {
            let index = match out.histograms.iter().position(|m| m.name == h.name) {
                Some(i) => i,
                None => {
                    let mut hist = new_histogram()?;
                    // Off the cycle: accept a dump from a histogram with a wider range.
                    hist.auto(true);
                    out.histograms.push(NamedHistogram {
                        name: h.name.clone(),
                        hist,
                        out_of_range: 0,
                        rejected: 0,
                    });
                    out.histograms.len() - 1
                }
            };
            if let Some(m) = out.histograms.get_mut(index) {
                m.hist.add(&h.hist).map_err(|source| LatencyError::Merge {
                    name: h.name.clone(),
                    source,
                })?;
                m.out_of_range = m.out_of_range.saturating_add(h.out_of_range);
                m.rejected = m.rejected.saturating_add(h.rejected);
            }
        }
        for (k, v) in &set.counters {
            let slot = out.counters.entry(k.clone()).or_insert(0);
            *slot = slot.saturating_add(*v);
        }
    }
    for m in &mut out.histograms {
        m.hist.auto(false);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Recorder;
    use crate::hgrm;
    use proptest::prelude::*;

    fn tmpdir(tag: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("microhand-latency-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn counters(pairs: &[(&str, u64)]) -> BTreeMap<String, u64> {
        pairs.iter().map(|(k, v)| ((*k).to_owned(), *v)).collect()
    }

    #[test]
    fn summary_fields() {
        let mut r = Recorder::new(&["lat", "empty"]).unwrap();
        let id = r.id("lat").unwrap();
        for us in 1..=1000_u64 {
            r.record(id, us * 1000);
        }
        r.record(id, 20_000_000_000); // out of range
        r.record_interval(id, 5, 4); // rejected
        let set = r.snapshot(&counters(&[
            ("cycles", 1001),
            ("deadline_misses", 2),
            ("lost", 3),
        ]));
        let s = set.summary();
        let json = serde_json::to_value(&s).unwrap();
        let lat = &json["histograms"][0];
        for key in [
            "count",
            "min_us",
            "p50_us",
            "p90_us",
            "p99_us",
            "p99_9_us",
            "p99_99_us",
            "max_us",
            "mean_us",
            "stddev_us",
            "out_of_range",
            "rejected",
        ] {
            assert!(lat.get(key).is_some(), "{key}");
        }
        assert_eq!(json["unit"], "us");
        assert_eq!(json["counters"]["deadline_misses"], 2);
        assert_eq!(json["counters"]["lost"], 3);
        assert_eq!(json["counters"]["cycles"], 1001);
        let h = &s.histograms[0];
        assert_eq!(h.count, 1001);
        assert_eq!(h.out_of_range, 1);
        assert_eq!(h.rejected, 1);
        assert!((h.min_us - 1.0).abs() < 1e-9);
        // 1001 values: the value at quantile q is the ceil(q * 1001)-th, within 0.1%.
        for (got, want) in [
            (h.p50_us, 501.0),
            (h.p90_us, 901.0),
            (h.p99_us, 991.0),
            (h.p99_9_us, 1000.0),
        ] {
            assert!(got >= want && got <= want * 1.001, "{got} {want}");
        }
        assert!(h.max_us >= 10_000_000.0 * 0.999, "{}", h.max_us);
        let e = &s.histograms[1];
        assert_eq!((e.count, e.max_us, e.p99_us), (0, 0.0, 0.0));
        // Round trip through JSON.
        let back: Summary = serde_json::from_value(json).unwrap();
        assert_eq!(back, s);
    }

    #[test]
    fn report_files() {
        let mut r = Recorder::pipeline(&[]).unwrap();
        for i in 0..5000_u64 {
            r.record_cycle(i * 1_000_000 + (i % 3) * 10_000);
        }
        let dir = tmpdir("report");
        let files = r
            .snapshot(&counters(&[("cycles", 5000)]))
            .write_report(&dir)
            .unwrap();
        assert_eq!(files.len(), r.len() + 1);
        let text = std::fs::read_to_string(dir.join("master.cycle_period.hgrm")).unwrap();
        let p = hgrm::parse(&text).unwrap();
        assert_eq!(p.total_count, 4999);
        // Periods of 1010, 1010 and 980 µs.
        assert!((p.max - 1010.0).abs() < 1.0, "{}", p.max);
        let summary: Summary =
            serde_json::from_slice(&std::fs::read(dir.join(SUMMARY_FILE)).unwrap()).unwrap();
        assert_eq!(summary.counters["cycles"], 5000);
        // Empty histograms still give well-formed files.
        let text = std::fs::read_to_string(dir.join("e2e.acquire_to_egress.hgrm")).unwrap();
        assert_eq!(hgrm::parse(&text).unwrap().total_count, 0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn dumps_merge_exactly() {
        let names = ["hop.a", "hop.b"];
        let mut p1 = Recorder::new(&names).unwrap();
        let mut p2 = Recorder::new(&names[..1]).unwrap();
        let mut whole = Recorder::new(&names).unwrap();
        let (a1, b1, a2) = (
            p1.id("hop.a").unwrap(),
            p1.id("hop.b").unwrap(),
            p2.id("hop.a").unwrap(),
        );
        let (wa, wb) = (whole.id("hop.a").unwrap(), whole.id("hop.b").unwrap());
        for i in 0..20_000_u64 {
            let v = 1_000 + (i * 7919) % 3_000_000;
            if i % 3 == 0 {
                p2.record(a2, v);
            } else {
                p1.record(a1, v);
            }
            whole.record(wa, v);
            p1.record(b1, v / 2);
            whole.record(wb, v / 2);
        }
        p2.record(a2, u64::MAX);
        whole.record(wa, u64::MAX);
        let dir = tmpdir("merge");
        p1.write_exit_dir(&dir, "teleop", &counters(&[("cycles", 10), ("lost", 1)]))
            .unwrap();
        p2.write_exit_dir(
            &dir,
            "egress",
            &counters(&[("cycles", 10), ("deadline_misses", 4)]),
        )
        .unwrap();
        assert!(dir.join("teleop.hop.a.hgrm").exists());
        let dumps = read_dumps(&dir).unwrap();
        assert_eq!(
            dumps.iter().map(|(p, _)| p.as_str()).collect::<Vec<_>>(),
            vec!["egress", "teleop"]
        );
        let merged = merge(dumps.iter().map(|(_, s)| s)).unwrap();
        let reference = whole.snapshot(&BTreeMap::new());
        for name in names {
            let m = merged.get(name).unwrap();
            let w = reference.get(name).unwrap();
            assert_eq!(m.hist, w.hist, "{name}");
            assert_eq!(m.out_of_range, w.out_of_range, "{name}");
            for q in [0.0, 0.5, 0.9, 0.99, 0.999, 0.9999, 1.0] {
                assert_eq!(m.hist.value_at_quantile(q), w.hist.value_at_quantile(q));
            }
        }
        assert_eq!(merged.counters["cycles"], 20);
        assert_eq!(merged.counters["lost"], 1);
        assert_eq!(merged.counters["deadline_misses"], 4);
        // Order of first appearance: egress's hop.a first.
        assert_eq!(merged.histograms[0].name, "hop.a");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn corrupt_dumps_are_errors() {
        let r = Recorder::new(&["x"]).unwrap();
        let mut dump = r.snapshot(&BTreeMap::new()).to_dump("p").unwrap();
        dump.histograms[0].v2_deflate_base64 = "!!".to_owned();
        assert!(dump.decode(Path::new("p.hist.json")).is_err());
        dump.format = "other".to_owned();
        assert!(dump.decode(Path::new("p.hist.json")).is_err());
        assert!(r.snapshot(&BTreeMap::new()).to_dump("a/b").is_err());
        assert!(read_dumps(Path::new("/nonexistent/microhand")).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn merge_of_any_split_equals_the_whole(
            values in proptest::collection::vec(0_u64..20_000_000_000, 1..300),
            split in proptest::collection::vec(0_usize..3, 300),
        ) {
            let mut parts: Vec<Recorder> = (0..3).map(|_| Recorder::new(&["v"]).unwrap()).collect();
            let mut whole = Recorder::new(&["v"]).unwrap();
            let id = whole.id("v").unwrap();
            for (v, s) in values.iter().zip(split.iter().cycle()) {
                parts[*s].record(id, *v);
                whole.record(id, *v);
            }
            let sets: Vec<HistogramSet> = parts
                .iter()
                .map(|p| p.snapshot(&BTreeMap::new()).to_dump("p").unwrap().decode(Path::new("p")).unwrap())
                .collect();
            let merged = merge(&sets).unwrap();
            let w = whole.snapshot(&BTreeMap::new());
            prop_assert_eq!(&merged.get("v").unwrap().hist, &w.get("v").unwrap().hist);
            prop_assert_eq!(merged.get("v").unwrap().out_of_range, w.get("v").unwrap().out_of_range);
        }
    }
}
