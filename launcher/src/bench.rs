//! `microhand bench`: the latency benchmark of the whole pipeline against a socket baseline.
//!
//! One invocation runs the iceoryx2 pipeline (`microhand up`'s processes: synthetic master,
//! simulated drives, watchdog) and the socket baseline (`microhand-uds-stage`, the same five
//! stages and step functions chained over Unix datagram sockets with blocking `recv`, see
//! `launcher/src/baseline.rs`) in alternating segments (iceoryx2, sockets, iceoryx2, ...), so
//! that drift of the machine's load hits both. Both run with the same configuration, hence the
//! same scheduling: `pipeline.realtime_priority` (SCHED_FIFO), `pipeline.lock_memory`,
//! `pipeline.chain_cpus` for the five chain processes (the iceoryx2 drive simulators and
//! watchdog on `pipeline.support_cpus`). Every process records its histograms
//! ([`crate::shell::Latency`]) and writes them at exit; the bench merges them per transport and
//! writes, under `--out DIR`:
//!
//! * `iceoryx2/` and `sockets/`: one `<histogram>.hgrm` each (HdrHistogram percentile format)
//!   and `summary.json`;
//! * `e2e.svg`: the end-to-end percentile distributions of both;
//! * `bench.json` (also `--json FILE`): `{"iceoryx2": {...}, "sockets": {...}, ...}`, each with
//!   `e2e` (`p50_us` .. `max_us`), `deadline_misses`, `lost`, `cycles`, hops, period, CPU;
//! * `report.txt`: the printed table;
//! * `segments/<transport>-<n>/`: each segment's config, per-process dumps and `.hgrm` files.
//!
//! A benchmark, not a test: it reports and exits 0 whenever every segment ran and stopped
//! cleanly, whatever the figures.

use crate::service::TransportKind;
use crate::supervisor::{self, Layout, Pipeline};
use anyhow::{Context, bail};
use microhand_latency::recorder::{ACQUIRE_TO_MASTER, CYCLE_PERIOD, END_TO_END, HOP_NAMES};
use microhand_latency::svg::{Series, percentile_plot};
use microhand_latency::{HistSummary, HistogramSet, merge, read_dumps};
use microhand_runtime::Role;
use microhand_runtime::latency::{EGRESS_STEP, EGRESS_TX};
use microhand_runtime::process;
use microhand_types::config::{Config, MasterSource, RawConfig};
use microhand_types::ipc;
use serde_json::{Value, json};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

/// `microhand bench` arguments.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Measured seconds per transport, split into `--segments` alternating segments.
    #[arg(long, default_value_t = 30.0)]
    pub duration: f64,
    /// Cycle rate, Hz: sets `pipeline.cycle_period_us` = round(1e6 / HZ) (and lowers
    /// `watchdog.period_us` to one cycle where it is longer). The CAN bus-load check applies at
    /// that rate: a layout over `can.bus_load_budget` is refused (use a config with more buses).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Configuration file (default: the built-in config/microhand-a.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override one configuration key, `SECTION.KEY=VALUE` (VALUE in TOML syntax, e.g.
    /// `pipeline.wait_strategy=event`, `pipeline.chain_cpus=[]`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Also write the JSON result to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Output directory (default: a directory under the system temp dir named after the prefix).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Alternating segments per transport.
    #[arg(long, default_value_t = 3)]
    pub segments: u32,
    /// Which transports to run, in each round of segments: iceoryx2 (the product), sockets
    /// (the same processes over Unix datagram sockets), local (every stage in one thread).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = vec![TransportKind::Iceoryx2, TransportKind::Sockets, TransportKind::Local])]
    pub transports: Vec<TransportKind>,
    /// iceoryx2 service prefix (default: `bench<pid>`; each segment appends its own suffix).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Extra consumers of every chain topic, one run per value (`0,1,3`: side by side), as a
    /// recorder and consoles add them; over sockets each is one more datagram per sample. The
    /// in-process transport runs only with 0 (nothing can attach to it).
    #[arg(long, value_delimiter = ',', default_values_t = vec![0u32])]
    pub consumers: Vec<u32>,
    /// Split the pipeline as two hosts would (console: master and bridge; patient: the rest
    /// and bridge), over zenoh through the link emulator on loopback, one run per
    /// `--link-delay-ms`, beside the one-host pipeline; reports the console's acquisition to the
    /// patient's CAN frame and the link as the patient side measured it. iceoryx2 only.
    #[arg(long)]
    pub network: bool,
    /// With `--network`: the link's one-way delay each way, ms, one run per value.
    #[arg(long, value_delimiter = ',', default_values_t = vec![0.0, 20.0])]
    pub link_delay_ms: Vec<f64>,
    /// With `--network`: jitter each way, ms (uniform within +- this; at most the delay).
    #[arg(long, default_value_t = 0.0)]
    pub link_jitter_ms: f64,
    /// With `--network`: share of datagrams lost each way, 0..1.
    #[arg(long, default_value_t = 0.0)]
    pub link_loss: f64,
    /// With `--network`: mean length of a burst of losses, datagrams (1 = independent).
    #[arg(long, default_value_t = 1.0)]
    pub link_loss_burst: f64,
}

/// The histograms reported, in table order: (name, label).
const REPORTED: [(&str, &str); 9] = [
    (END_TO_END, "end to end (acquire -> last CAN frame)"),
    (ACQUIRE_TO_MASTER, "master: acquire -> publish"),
    (HOP_NAMES[0], "hop master -> teleop"),
    (HOP_NAMES[1], "hop teleop -> slave IK"),
    (HOP_NAMES[2], "hop slave IK -> tendon"),
    (HOP_NAMES[3], "hop tendon -> egress (frames written)"),
    (EGRESS_STEP, "  of which egress step (compute)"),
    (EGRESS_TX, "  of which egress CAN write (all buses)"),
    (CYCLE_PERIOD, "master cycle period"),
];

/// Percentiles of the table and of the JSON: (quantile, JSON key, column title).
const PERCENTILES: [(f64, &str, &str); 5] = [
    (0.5, "p50_us", "p50"),
    (0.9, "p90_us", "p90"),
    (0.99, "p99_us", "p99"),
    (0.999, "p999_us", "p99.9"),
    (0.9999, "p9999_us", "p99.99"),
];

/// CPU time counters, as `/proc/stat`'s first line (jiffies).
#[derive(Debug, Clone, Copy, Default)]
struct HostStat {
    total: u64,
    idle: u64,
    steal: u64,
}

impl HostStat {
    fn read() -> Self {
        let text = std::fs::read_to_string("/proc/stat").unwrap_or_default();
        let Some(line) = text.lines().next() else {
            return Self::default();
        };
        let v: Vec<u64> = line
            .split_whitespace()
            .skip(1)
            .filter_map(|x| x.parse().ok())
            .collect();
        let get = |i: usize| v.get(i).copied().unwrap_or(0);
        Self {
            // user nice system idle iowait irq softirq steal (guest time is inside user)
            total: (0..8).map(get).sum(),
            idle: get(3) + get(4),
            steal: get(7),
        }
    }

    fn delta(self, before: Self) -> Self {
        Self {
            total: self.total.saturating_sub(before.total),
            idle: self.idle.saturating_sub(before.idle),
            steal: self.steal.saturating_sub(before.steal),
        }
    }

    fn add(&mut self, o: Self) {
        self.total += o.total;
        self.idle += o.idle;
        self.steal += o.steal;
    }

    fn pct(part: u64, total: u64) -> f64 {
        if total == 0 {
            0.0
        } else {
            100.0 * part as f64 / total as f64
        }
    }
}

/// CPU use of one process from `/proc/<pid>/schedstat` (ns on the CPU, ns waiting runnable)
/// and `/proc/<pid>/status` (context switches): the main thread, which does all the work.
#[derive(Debug, Clone, Copy, Default)]
struct ProcCpu {
    cpu_ns: u64,
    runq_ns: u64,
    voluntary: u64,
    involuntary: u64,
    wall_ns: u64,
}

impl ProcCpu {
    fn read(pid: u32) -> Option<Self> {
        let sched = std::fs::read_to_string(format!("/proc/{pid}/schedstat")).ok()?;
        let mut f = sched.split_whitespace().map(|x| x.parse::<u64>().ok());
        let cpu_ns = f.next()??;
        let runq_ns = f.next()??;
        let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
        let field = |k: &str| {
            status
                .lines()
                .find_map(|l| l.strip_prefix(k))
                .and_then(|v| v.trim().parse::<u64>().ok())
                .unwrap_or(0)
        };
        Some(Self {
            cpu_ns,
            runq_ns,
            voluntary: field("voluntary_ctxt_switches:"),
            involuntary: field("nonvoluntary_ctxt_switches:"),
            wall_ns: microhand_types::time::monotonic_ns(),
        })
    }

    fn delta(self, before: Self) -> Self {
        Self {
            cpu_ns: self.cpu_ns.saturating_sub(before.cpu_ns),
            runq_ns: self.runq_ns.saturating_sub(before.runq_ns),
            voluntary: self.voluntary.saturating_sub(before.voluntary),
            involuntary: self.involuntary.saturating_sub(before.involuntary),
            wall_ns: self.wall_ns.saturating_sub(before.wall_ns),
        }
    }

    fn add(&mut self, o: Self) {
        self.cpu_ns += o.cpu_ns;
        self.runq_ns += o.runq_ns;
        self.voluntary += o.voluntary;
        self.involuntary += o.involuntary;
        self.wall_ns += o.wall_ns;
    }
}

/// Everything measured for one transport.
#[derive(Default)]
struct Measured {
    merged: HistogramSet,
    host: HostStat,
    cpu: BTreeMap<String, ProcCpu>,
    segments: u32,
    seconds: f64,
    /// Each segment's end-to-end p99, µs, in segment order (the spread a comparison must beat).
    segment_p99_us: Vec<f64>,
}

/// What one segment measured.
pub(crate) struct SegmentResult {
    pub(crate) merged: HistogramSet,
    host: HostStat,
    cpu: Vec<(String, ProcCpu)>,
}

/// The bench's configuration: the file, `--rate`, `--set`, a synthetic master; validated, and
/// the CAN bus load checked at the rate. Returns it with notes on what was adjusted.
fn bench_config(args: &BenchArgs) -> anyhow::Result<(Config, Vec<String>)> {
    let mut cfg = RawConfig::read(args.config.as_deref())?;
    cfg.set_all(&args.set)?;
    let mut notes = Vec::new();
    if let Some(hz) = args.rate {
        if !(hz.is_finite() && hz > 0.0) {
            bail!("--rate must be a positive number of Hz");
        }
        let us = (1e6 / hz).round();
        if !(125.0..=10_000.0).contains(&us) {
            bail!(
                "--rate {hz} Hz gives a {us} µs cycle; pipeline.cycle_period_us must be 125..=10000"
            );
        }
        cfg.pipeline.cycle_period_us = us as u32;
        if (1e6 / us - hz).abs() > 1e-6 * hz {
            notes.push(format!(
                "--rate {hz} Hz: cycle {us} µs = {:.3} Hz",
                1e6 / us
            ));
        }
        if cfg.watchdog.period_us > cfg.pipeline.cycle_period_us {
            notes.push(format!(
                "watchdog.period_us lowered from {} to one cycle, {} µs",
                cfg.watchdog.period_us, cfg.pipeline.cycle_period_us
            ));
            cfg.watchdog.period_us = cfg.pipeline.cycle_period_us;
        }
        let half = cfg.pipeline.cycle_period_us / 2;
        let quarter = cfg.pipeline.cycle_period_us / 4;
        if cfg.pipeline.poll_window_us > half {
            notes.push(format!(
                "pipeline.poll_window_us lowered to half a cycle, {half} µs"
            ));
            cfg.pipeline.poll_window_us = half;
        }
        if cfg.pipeline.poll_budget_us > quarter {
            cfg.pipeline.poll_budget_us = quarter;
            notes.push(format!(
                "pipeline.poll_budget_us lowered to a quarter cycle, {quarter} µs"
            ));
        }
    }
    cfg.master_acquisition.source = MasterSource::Synthetic;
    let cfg = cfg.validate()?;
    microhand_can::busload::check(&cfg).with_context(|| {
        format!(
            "CAN bus load at {:.0} Hz (the drive simulators run the real bus timing)",
            1e6 / f64::from(cfg.pipeline.cycle_period_us)
        )
    })?;
    Ok((cfg, notes))
}

/// Runs one segment and returns the merged histograms of its processes.
pub(crate) fn segment(
    cfg: &Config,
    transport: TransportKind,
    consumers: u32,
    index: u32,
    seconds: f64,
    out: &Path,
    term: &AtomicBool,
) -> anyhow::Result<SegmentResult> {
    let dir = out
        .join("segments")
        .join(format!("{}-{index}", transport.name()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
    let latency_dir = dir.join("latency");
    let prefix = format!("{}s{index}", cfg.pipeline.service_prefix);
    let cfg = cfg.with(|r| r.pipeline.service_prefix = prefix.clone())?;
    let config_path = dir.join("config.toml");
    std::fs::write(&config_path, toml::to_string(&cfg)?)?;
    if transport == TransportKind::Iceoryx2 {
        ipc::remove_stale(&prefix);
    }
    let layout = Layout {
        transport,
        socket_dir: (transport == TransportKind::Sockets).then(|| dir.join("sock")),
        can_log: None,
    };
    let mut specs = supervisor::process_specs(&cfg, &layout);
    if consumers > 0 {
        specs.push(supervisor::ProcSpec::observers(&layout, consumers));
    }
    tracing::info!(
        transport = transport.name(),
        segment = index,
        seconds,
        "segment starting"
    );
    let mut pipeline = Pipeline::start(&specs, &config_path, &latency_dir, term)
        .with_context(|| format!("{} segment {index}", transport.name()))?;
    let before = HostStat::read();
    let pids = pipeline.pids();
    let cpu_before: Vec<Option<ProcCpu>> = pids.iter().map(|(_, p)| ProcCpu::read(*p)).collect();
    let start = Instant::now();
    let mut failed = None;
    while start.elapsed().as_secs_f64() < seconds {
        std::thread::sleep(Duration::from_millis(20));
        if process::terminating(term) {
            failed = Some("interrupted".to_string());
            break;
        }
        if let Some(f) = pipeline.check() {
            failed = Some(f);
            break;
        }
    }
    let host = HostStat::read().delta(before);
    let cpu: Vec<(String, ProcCpu)> = pids
        .iter()
        .zip(cpu_before)
        .filter_map(|((role, pid), b)| Some((role.clone(), ProcCpu::read(*pid)?.delta(b?))))
        .collect();
    let results = pipeline.stop();
    if transport == TransportKind::Iceoryx2 {
        ipc::remove_stale(&prefix);
    }
    if let Some(f) = failed {
        bail!("{} segment {index}: {f}", transport.name());
    }
    let bad: Vec<String> = results
        .iter()
        .filter(|(_, c)| *c != Some(0))
        .map(|(r, c)| format!("{r} ({c:?})"))
        .collect();
    if !bad.is_empty() {
        bail!(
            "{} segment {index}: processes did not exit cleanly: {}",
            transport.name(),
            bad.join(", ")
        );
    }
    let dumps = read_dumps(&latency_dir)?;
    let merged = merge(dumps.iter().map(|(_, s)| s))?;
    Ok(SegmentResult { merged, host, cpu })
}

pub(crate) fn quantile_us(h: &microhand_latency::Histogram, q: f64) -> f64 {
    if h.is_empty() {
        0.0
    } else {
        h.value_at_quantile(q) as f64 / 1000.0
    }
}

pub(crate) fn hist_json(set: &HistogramSet, name: &str) -> Value {
    let Some(h) = set.get(name) else {
        return Value::Null;
    };
    let s = HistSummary::of(h);
    let mut m = serde_json::Map::new();
    m.insert("count".into(), json!(s.count));
    for (q, key, _) in PERCENTILES {
        m.insert(key.into(), json!(quantile_us(&h.hist, q)));
    }
    m.insert("max_us".into(), json!(s.max_us));
    m.insert("mean_us".into(), json!(s.mean_us));
    m.insert("min_us".into(), json!(s.min_us));
    Value::Object(m)
}

/// Per-process CPU use over the measured windows: (role, % of one CPU, CPU µs per cycle,
/// run-queue wait µs per cycle, voluntary and involuntary context switches per cycle), in
/// pipeline order.
fn cpu_table(m: &Measured, cycles_per_s: f64) -> Vec<(String, f64, f64, f64, f64, f64)> {
    let order = |r: &str| Role::parse(r).map_or(u8::MAX, |r| r.stop_rank());
    let mut out: Vec<_> = m
        .cpu
        .iter()
        .filter(|(_, c)| c.wall_ns > 0)
        .map(|(role, c)| {
            let secs = c.wall_ns as f64 / 1e9;
            let cycles = (secs * cycles_per_s).max(1.0);
            (
                role.clone(),
                100.0 * c.cpu_ns as f64 / c.wall_ns as f64,
                c.cpu_ns as f64 / 1000.0 / cycles,
                c.runq_ns as f64 / 1000.0 / cycles,
                c.voluntary as f64 / cycles,
                c.involuntary as f64 / cycles,
            )
        })
        .collect();
    out.sort_by(|a, b| (order(&a.0), &a.0).cmp(&(order(&b.0), &b.0)));
    out
}

fn counter(set: &HistogramSet, k: &str) -> u64 {
    set.counters.get(k).copied().unwrap_or(0)
}

fn transport_json(m: &Measured, cycles_per_s: f64) -> Value {
    let set = &m.merged;
    let mut hops = serde_json::Map::new();
    for (name, _) in REPORTED.iter().skip(1).take(7) {
        hops.insert((*name).into(), hist_json(set, name));
    }
    hops.insert(HOP_NAMES[4].into(), hist_json(set, HOP_NAMES[4]));
    let mut cpu = serde_json::Map::new();
    for (role, pct, per_cycle, runq, vol, invol) in cpu_table(m, cycles_per_s) {
        cpu.insert(
            role,
            json!({"cpu_pct": pct, "cpu_us_per_cycle": per_cycle, "runqueue_wait_us_per_cycle": runq,
                   "ctx_voluntary_per_cycle": vol, "ctx_involuntary_per_cycle": invol}),
        );
    }
    json!({
        "e2e": hist_json(set, END_TO_END),
        "period": hist_json(set, CYCLE_PERIOD),
        "wake_lateness": hist_json(set, "master.wake_lateness"),
        "hops": hops,
        "deadline_misses": counter(set, "deadline_misses"),
        "lost": counter(set, "lost"),
        "cycles": counter(set, "cycles"),
        "master_cycles": counter(set, "master.cycles"),
        "egress_idle_steps": counter(set, "egress.idle_steps"),
        "coalesced": counter(set, "egress.coalesced"),
        "segments": m.segments,
        "seconds": m.seconds,
        "segment_e2e_p99_us": m.segment_p99_us,
        "segment_e2e_p99_median_us": median(&m.segment_p99_us),
        "cpu": cpu,
        "counters": set.counters,
        "host": {
            "busy_pct": HostStat::pct(m.host.total - m.host.idle, m.host.total),
            "steal_pct": HostStat::pct(m.host.steal, m.host.total),
        },
    })
}

fn fmt_us(v: f64) -> String {
    if v >= 1000.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.1}")
    }
}

/// The printed report.
fn table(cfg: &Config, notes: &[String], results: &[(TransportKind, Measured)]) -> String {
    let p = &cfg.pipeline;
    let hz = 1e6 / f64::from(p.cycle_period_us);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "MicroHand bench: {hz:.0} Hz (cycle {} µs)",
        p.cycle_period_us
    );
    for (t, m) in results {
        let _ = writeln!(
            s,
            "  {}: {} segment(s), {:.1} s measured, host busy {:.0} %, steal {:.1} %",
            t.name(),
            m.segments,
            m.seconds,
            HostStat::pct(m.host.total - m.host.idle, m.host.total),
            HostStat::pct(m.host.steal, m.host.total)
        );
    }
    let _ = writeln!(
        s,
        "  scheduling (every transport): {}, mlockall {}, chain CPUs {:?} ({:?}), support CPUs {:?}, CPU wake-up limit {}",
        if p.realtime_priority == 0 {
            "SCHED_OTHER".to_string()
        } else if p.chain_priority_step == 0 {
            format!("SCHED_FIFO {}", p.realtime_priority)
        } else {
            let pr = |k: usize| microhand_runtime::role::CHAIN[k].priority(cfg);
            format!(
                "SCHED_FIFO master {} teleop {} slave-ik {} tendon {} egress {}, after publishing {}, drive sims {}",
                pr(0),
                pr(1),
                pr(2),
                pr(3),
                pr(4),
                p.realtime_priority,
                p.realtime_priority
            )
        },
        if p.lock_memory { "on" } else { "off" },
        p.chain_cpus,
        p.chain_placement,
        p.support_cpus,
        if p.cpu_wakeup_latency_us < 0 {
            "system default".to_string()
        } else {
            format!("{} µs", p.cpu_wakeup_latency_us)
        }
    );
    let _ = writeln!(
        s,
        "  iceoryx2 and local wait: {:?} (window {} µs, budget {} µs); sockets: blocking wait on the socket",
        p.wait_strategy, p.poll_window_us, p.poll_budget_us
    );
    for n in notes {
        let _ = writeln!(s, "  note: {n}");
    }
    let _ = writeln!(s);
    let _ = write!(s, "{:<40} {:<9}", "latency, µs", "");
    for (_, _, title) in PERCENTILES {
        let _ = write!(s, " {title:>8}");
    }
    let _ = writeln!(s, " {:>8} {:>9}", "max", "n");
    let get = |t: TransportKind, name: &str| {
        results
            .iter()
            .find(|(x, _)| *x == t)
            .and_then(|(_, m)| m.merged.get(name))
    };
    for (name, label) in REPORTED {
        for (t, _) in results {
            let Some(h) = get(*t, name) else { continue };
            let _ = write!(s, "{label:<40} {:<9}", t.name());
            for (q, _, _) in PERCENTILES {
                let _ = write!(s, " {:>8}", fmt_us(quantile_us(&h.hist, q)));
            }
            let max = if h.hist.is_empty() {
                0.0
            } else {
                h.hist.max() as f64 / 1000.0
            };
            let _ = writeln!(s, " {:>8} {:>9}", fmt_us(max), h.hist.len());
        }
        for (other, label) in [
            (TransportKind::Sockets, "/sockets"),
            (TransportKind::Local, "/local"),
        ] {
            let (Some(a), Some(b)) = (get(TransportKind::Iceoryx2, name), get(other, name)) else {
                continue;
            };
            if name == CYCLE_PERIOD || a.hist.is_empty() || b.hist.is_empty() {
                continue;
            }
            let _ = write!(s, "{:<40} {:<9}", "ratio iceoryx2", label);
            for (q, _, _) in PERCENTILES {
                let _ = write!(
                    s,
                    " {:>8.2}",
                    quantile_us(&a.hist, q) / quantile_us(&b.hist, q).max(1e-9)
                );
            }
            let _ = writeln!(
                s,
                " {:>8.2}",
                a.hist.max() as f64 / (b.hist.max() as f64).max(1.0)
            );
        }
    }
    if let Some(h) = get(TransportKind::Iceoryx2, HOP_NAMES[4]) {
        let _ = write!(
            s,
            "{:<40} {:<9}",
            "bus: egress publish -> drive sim", "iceoryx2"
        );
        for (q, _, _) in PERCENTILES {
            let _ = write!(s, " {:>8}", fmt_us(quantile_us(&h.hist, q)));
        }
        let max = if h.hist.is_empty() {
            0.0
        } else {
            h.hist.max() as f64 / 1000.0
        };
        let _ = writeln!(s, " {:>8} {:>9}", fmt_us(max), h.hist.len());
    }
    let _ = writeln!(s);
    for (t, m) in results {
        let set = &m.merged;
        let period = set.get(CYCLE_PERIOD).map(|h| &h.hist);
        let jitter = period
            .filter(|h| !h.is_empty())
            .map(|h| {
                let nominal = cfg.cycle_ns() as f64;
                let lo = (nominal - h.min() as f64).max(0.0);
                let hi = (h.max() as f64 - nominal).max(0.0);
                format!(
                    "period jitter -{:.1}/+{:.1} µs (p99.99 {:.1} µs)",
                    lo / 1000.0,
                    hi / 1000.0,
                    quantile_us(h, 0.9999) - nominal / 1000.0
                )
            })
            .unwrap_or_default();
        let _ = writeln!(
            s,
            "{:<9} cycles {} (master {}), deadline misses {}, lost {}, coalesced {}, egress steps without a command {}; {jitter}",
            t.name(),
            counter(set, "cycles"),
            counter(set, "master.cycles"),
            counter(set, "deadline_misses"),
            counter(set, "lost"),
            counter(set, "egress.coalesced"),
            counter(set, "egress.idle_steps"),
        );
    }
    let _ = writeln!(s);
    let _ = writeln!(
        s,
        "{:<9} {:<14} {:>7} {:>10} {:>12} {:>10} {:>10}",
        "CPU", "process", "% CPU", "µs/cycle", "runq µs/cyc", "vol/cyc", "invol/cyc"
    );
    for (t, m) in results {
        let rows = cpu_table(m, hz);
        let total: f64 = rows.iter().map(|r| r.1).sum();
        for (role, pct, per_cycle, runq, vol, invol) in rows {
            let _ = writeln!(
                s,
                "{:<9} {role:<14} {pct:>7.1} {per_cycle:>10.1} {runq:>12.1} {vol:>10.2} {invol:>10.2}",
                t.name()
            );
        }
        let _ = writeln!(s, "{:<9} {:<14} {total:>7.1}", t.name(), "total");
    }
    let _ = writeln!(
        s,
        "\nCaveat: on a shared VM, tails above about 1 ms are the host (steal), not the transport."
    );
    s
}

/// Runs `microhand bench`. Returns the exit code.
pub fn run(args: &BenchArgs) -> anyhow::Result<i32> {
    let (cfg, notes) = bench_config(args)?;
    if !(args.duration.is_finite() && args.duration > 0.0) || args.segments == 0 {
        bail!("--duration must be > 0 s and --segments > 0");
    }
    let prefix = args
        .prefix
        .clone()
        .unwrap_or_else(|| format!("bench{}", std::process::id()));
    let cfg = cfg.with(|r| r.pipeline.service_prefix = prefix.clone())?;
    let out = args.out.clone().unwrap_or_else(|| {
        if args.network {
            crate::bench_network::default_out(&prefix)
        } else {
            std::env::temp_dir().join(format!("microhand-bench-{prefix}"))
        }
    });
    std::fs::create_dir_all(&out).with_context(|| format!("output dir {}", out.display()))?;
    std::fs::write(out.join("config.toml"), toml::to_string(&cfg)?)?;
    // Held for every segment of every transport.
    let _wakeup_latency = process::hold_cpu_wakeup_latency(&cfg);
    if args.network {
        if args.consumers != [0] {
            bail!("--network runs without --consumers");
        }
        let term = process::termination_flag()?;
        return crate::bench_network::run(args, &cfg, &notes, &out, &term);
    }
    let mut transports: Vec<TransportKind> = Vec::new();
    for t in &args.transports {
        if !transports.contains(t) {
            transports.push(*t);
        }
    }
    if transports.is_empty() {
        bail!("--transports names no transport");
    }
    let seg_s = args.duration / f64::from(args.segments);
    let term = process::termination_flag()?;
    let mut consumers: Vec<u32> = Vec::new();
    for n in &args.consumers {
        if *n > crate::service::MAX_CONSUMERS {
            bail!(
                "--consumers: at most {} per topic",
                crate::service::MAX_CONSUMERS
            );
        }
        if !consumers.contains(n) {
            consumers.push(*n);
        }
    }
    if consumers.is_empty() {
        consumers.push(0);
    }
    let plan: Vec<FanOut> = consumers
        .iter()
        .map(|n| FanOut {
            consumers: *n,
            // One output directory per fan-out when several are compared.
            dir: if consumers.len() == 1 {
                out.clone()
            } else {
                out.join(format!("consumers-{n}"))
            },
            transports: transports
                .iter()
                .copied()
                .filter(|t| *n == 0 || *t != TransportKind::Local)
                .collect(),
        })
        .collect();
    let fanout = measure(&cfg, &plan, args.segments, seg_s, &term)?;
    let Some((_, done)) = fanout.first() else {
        bail!("no measurement");
    };
    let done: &[(TransportKind, Measured)] = done;
    let hz = 1e6 / f64::from(cfg.pipeline.cycle_period_us);
    // The plot.
    let e2e: Vec<(String, &microhand_latency::Histogram)> = done
        .iter()
        .filter_map(|(t, m)| {
            m.merged
                .get(END_TO_END)
                .map(|h| (t.name().to_string(), &h.hist))
        })
        .collect();
    let series: Vec<Series<'_>> = e2e
        .iter()
        .map(|(l, h)| Series { label: l, hist: h })
        .collect();
    let svg = percentile_plot(
        &format!("MicroHand end-to-end latency (acquisition -> last CAN frame), {hz:.0} Hz"),
        &series,
    );
    std::fs::write(out.join("e2e.svg"), svg)?;
    // The JSON.
    let p = &cfg.pipeline;
    let mut doc = serde_json::Map::new();
    for (t, m) in done {
        doc.insert(t.name().into(), transport_json(m, hz));
    }
    for other in [TransportKind::Sockets, TransportKind::Local] {
        let (Some((_, a)), Some((_, b))) = (
            done.iter().find(|(t, _)| *t == TransportKind::Iceoryx2),
            done.iter().find(|(t, _)| *t == other),
        ) else {
            continue;
        };
        let mut ratio = serde_json::Map::new();
        for (name, _) in REPORTED {
            if let (Some(x), Some(y)) = (a.merged.get(name), b.merged.get(name)) {
                if x.hist.is_empty() || y.hist.is_empty() || name == CYCLE_PERIOD {
                    continue;
                }
                let mut r = serde_json::Map::new();
                for (q, key, _) in PERCENTILES {
                    r.insert(
                        key.into(),
                        json!(quantile_us(&x.hist, q) / quantile_us(&y.hist, q).max(1e-9)),
                    );
                }
                r.insert(
                    "max_us".into(),
                    json!(x.hist.max() as f64 / (y.hist.max() as f64).max(1.0)),
                );
                ratio.insert(name.into(), Value::Object(r));
            }
        }
        doc.insert(
            format!("ratio_iceoryx2_over_{}", other.name()),
            Value::Object(ratio),
        );
    }
    doc.insert(
        "settings".into(),
        json!({
            "rate_hz": hz,
            "cycle_period_us": p.cycle_period_us,
            "segments_per_transport": args.segments,
            "segment_s": seg_s,
            "realtime_priority": p.realtime_priority,
            "chain_priority_step": p.chain_priority_step,
            "egress_above_chain": p.egress_above_chain,
            "lock_memory": p.lock_memory,
            "chain_cpus": p.chain_cpus,
            "chain_placement": p.chain_placement,
            "cpu_wakeup_latency_us": p.cpu_wakeup_latency_us,
            "support_cpus": p.support_cpus,
            "wait_strategy": p.wait_strategy,
            "poll_window_us": p.poll_window_us,
            "poll_budget_us": p.poll_budget_us,
            "buses": cfg.can.bus.len(),
            "notes": notes,
        }),
    );
    if fanout.len() > 1 || consumers != [0] {
        let rows: Vec<Value> = fanout
            .iter()
            .map(|(n, d)| {
                let mut row = serde_json::Map::new();
                row.insert("consumers".into(), json!(n));
                for (t, m) in d {
                    row.insert(t.name().into(), transport_json(m, hz));
                }
                Value::Object(row)
            })
            .collect();
        doc.insert("fanout".into(), Value::Array(rows));
    }
    let doc = Value::Object(doc);
    let text = serde_json::to_string_pretty(&doc)?;
    std::fs::write(out.join("bench.json"), &text)?;
    if let Some(j) = &args.json {
        std::fs::write(j, &text).with_context(|| format!("--json {}", j.display()))?;
    }
    let mut report = table(&cfg, &notes, done);
    if fanout.len() > 1 {
        for (n, d) in &fanout[1..] {
            let _ = writeln!(report, "\nwith {n} extra consumer(s) of every chain topic:");
            report.push_str(&table(&cfg, &notes, d));
        }
        report.push_str(&fanout_table(&fanout));
    }
    std::fs::write(out.join("report.txt"), &report)?;
    print!("{report}");
    println!("files: {}", out.display());
    Ok(0)
}

/// What one fan-out measured: its consumer count, each transport's result.
type FanOutResult = (u32, Vec<(TransportKind, Measured)>);

/// One fan-out of the bench: this many extra consumers per chain topic, on these transports,
/// written under `dir`.
struct FanOut {
    consumers: u32,
    transports: Vec<TransportKind>,
    dir: PathBuf,
}

/// Runs `segments` rounds; each round runs one segment of every transport of every fan-out,
/// so that a drift of the host (another tenant, a thermal change) falls on all of them alike
/// and a comparison between fan-outs is not a comparison between times. Writes each
/// transport's merged report under its fan-out's directory.
fn measure(
    cfg: &Config,
    plan: &[FanOut],
    segments: u32,
    seg_s: f64,
    term: &AtomicBool,
) -> anyhow::Result<Vec<FanOutResult>> {
    type Acc = (TransportKind, Measured, Vec<HistogramSet>);
    let mut results: Vec<Vec<Acc>> = Vec::new();
    for f in plan {
        std::fs::create_dir_all(&f.dir)
            .with_context(|| format!("output dir {}", f.dir.display()))?;
        results.push(
            f.transports
                .iter()
                .map(|t| (*t, Measured::default(), Vec::new()))
                .collect(),
        );
    }
    for i in 0..segments {
        for (f, acc) in plan.iter().zip(results.iter_mut()) {
            for (t, m, sets) in acc.iter_mut() {
                let r = segment(cfg, *t, f.consumers, i, seg_s, &f.dir, term)?;
                if let Some(h) = r.merged.get(END_TO_END) {
                    m.segment_p99_us.push(quantile_us(&h.hist, 0.99));
                }
                sets.push(r.merged);
                m.host.add(r.host);
                for (role, c) in r.cpu {
                    m.cpu.entry(role).or_default().add(c);
                }
                m.segments += 1;
                m.seconds += seg_s;
            }
        }
    }
    let mut fanout = Vec::new();
    for (f, acc) in plan.iter().zip(results) {
        let mut done: Vec<(TransportKind, Measured)> = Vec::new();
        for (t, mut m, sets) in acc {
            m.merged = merge(&sets)?;
            m.merged.write_report(&f.dir.join(t.name()))?;
            done.push((t, m));
        }
        fanout.push((f.consumers, done));
    }
    Ok(fanout)
}

/// Median of `v` (None when empty).
pub(crate) fn median(v: &[f64]) -> Option<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    match n {
        0 => None,
        _ if n % 2 == 1 => Some(s[n / 2]),
        _ => Some((s[n / 2 - 1] + s[n / 2]) / 2.0),
    }
}

/// End to end p50 / p99 / p99.99 per transport and fan-out, side by side.
fn fanout_table(fanout: &[FanOutResult]) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "\nfan-out: end to end p50 / p99 / p99.99 µs (extra consumers of every chain topic)"
    );
    let _ = writeln!(
        s,
        "  {:>9}  {:>26}  {:>26}",
        "consumers", "iceoryx2", "sockets"
    );
    let base = |k: TransportKind| {
        fanout
            .first()
            .and_then(|(_, d)| d.iter().find(|(t, _)| *t == k))
            .and_then(|(_, m)| median(&m.segment_p99_us))
    };
    let mut per_segment = String::new();
    for (n, d) in fanout {
        for (t, m) in d {
            let Some(med) = median(&m.segment_p99_us) else {
                continue;
            };
            let lo = m.segment_p99_us.iter().copied().fold(f64::MAX, f64::min);
            let hi = m.segment_p99_us.iter().copied().fold(f64::MIN, f64::max);
            let vs = base(*t)
                .filter(|b| *n > 0 && *b > 0.0)
                .map_or(String::new(), |b| {
                    format!(", {:+.1} % vs 0", (med / b - 1.0) * 100.0)
                });
            let _ = writeln!(
                per_segment,
                "  {n:>9}  {:<9} median {} (min {}, max {}, {} segments{vs})",
                t.name(),
                fmt_us(med),
                fmt_us(lo),
                fmt_us(hi),
                m.segment_p99_us.len()
            );
        }
    }
    for (n, d) in fanout {
        let cell = |k: TransportKind| {
            d.iter()
                .find(|(t, _)| *t == k)
                .and_then(|(_, m)| m.merged.get(END_TO_END))
                .map_or("-".to_string(), |h| {
                    format!(
                        "{} / {} / {}",
                        fmt_us(quantile_us(&h.hist, 0.5)),
                        fmt_us(quantile_us(&h.hist, 0.99)),
                        fmt_us(quantile_us(&h.hist, 0.9999))
                    )
                })
        };
        let _ = writeln!(
            s,
            "  {n:>9}  {:>26}  {:>26}",
            cell(TransportKind::Iceoryx2),
            cell(TransportKind::Sockets)
        );
    }
    let _ = writeln!(
        s,
        "\nend to end p99 per segment, µs (the fan-outs' segments interleaved in time):"
    );
    s.push_str(&per_segment);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rate_and_bus_load() {
        let args = |rate: f64, set: &[&str]| BenchArgs {
            duration: 1.0,
            rate: Some(rate),
            config: None,
            set: set.iter().map(|s| (*s).to_string()).collect(),
            json: None,
            out: None,
            segments: 1,
            transports: vec![TransportKind::Iceoryx2, TransportKind::Sockets],
            prefix: None,
            consumers: vec![0],
            network: false,
            link_delay_ms: vec![0.0, 20.0],
            link_jitter_ms: 0.0,
            link_loss: 0.0,
            link_loss_burst: 1.0,
        };
        let (cfg, _) = bench_config(&args(1000.0, &["pipeline.wait_strategy=event"]))
            .unwrap_or_else(|e| unreachable!("{e:#}"));
        assert_eq!(cfg.pipeline.cycle_period_us, 1000);
        assert_eq!(
            cfg.pipeline.wait_strategy,
            microhand_types::config::WaitStrategy::Event
        );
        // Two drives per bus at 2 kHz need 103 % of a 1 Mbit/s bus: refused, with the numbers.
        let e = bench_config(&args(2000.0, &[]))
            .err()
            .map(|e| format!("{e:#}"))
            .unwrap_or_default();
        assert!(e.contains("bus_load_budget"), "{e}");
    }
}
