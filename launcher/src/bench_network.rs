//! `microhand bench --network`: the master-to-CAN latency across the telesurgery link.
//!
//! Each run splits the pipeline as two hosts would (`microhand up --role console|patient`): a
//! console side (synthetic master, console bridge) and a patient side (patient bridge, master
//! stage on the bridged samples, teleop, IK, tendon, egress, drives, watchdog), each over its own
//! iceoryx2 prefix, with the link emulator (`microhand_bridge::link::relay`, what `microhand
//! link` runs) between them on loopback, one run per `--link-delay-ms` value, in rounds of
//! `--segments` so that a drift of the host falls on every delay alike. The same rounds run the
//! one-host pipeline (no bridge) as the reference.
//!
//! The end to end of the patient side runs from the console's acquisition (converted into the
//! patient's clock with the estimated offset) to the patient's last CAN frame of that cycle:
//! link, both bridges, the patient's master tick and its chain. Its `acquire -> master` part is
//! the same start to the patient's master stage (the network's share); the hops after it are the
//! patient's chain. The link figures (one-way delay, jitter, round trip, scale cap, missing and
//! too old samples) are the patient bridge's own `network` reports, read by the bench.
//!
//! Writes under `--out DIR`: `network.json`, `report.txt`, `network-<d>ms/` and `one-host/`
//! (merged `.hgrm` files), `segments/` (each run's configs and per-process dumps). A benchmark:
//! it exits 0 whenever every run started and stopped cleanly, whatever the figures.

use crate::bench::{self, BenchArgs};
use crate::service::TransportKind;
use crate::supervisor::{self, Layout, Pipeline};
use anyhow::{Context, bail};
use microhand_bridge::link::{LinkModel, LinkParams, Switch, relay};
use microhand_latency::recorder::{ACQUIRE_TO_MASTER, END_TO_END, HOP_NAMES};
use microhand_latency::{HistogramSet, merge, read_dumps};
use microhand_runtime::process;
use microhand_types::config::{Config, MasterSource, NetworkRole};
use microhand_types::ipc::{self, Reader};
use microhand_types::sample::NetworkStatus;
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::net::UdpSocket;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// What the patient bridge's `network` reports said over one run.
#[derive(Debug, Default, Clone)]
struct LinkSeen {
    /// Every report's newest-sample delay, ns (reports with a sample only).
    delays_ns: Vec<i64>,
    /// The last report.
    last: Option<NetworkStatus>,
    /// The smallest scale cap reported once known.
    min_cap: Option<f64>,
}

impl LinkSeen {
    fn add(&mut self, n: NetworkStatus) {
        if n.frames_received > 0 && n.round_trip_ns > 0 {
            self.delays_ns.push(n.master_delay_ns);
        }
        if n.max_stable_scale > 0.0 {
            self.min_cap = Some(
                self.min_cap
                    .map_or(n.max_stable_scale, |c: f64| c.min(n.max_stable_scale)),
            );
        }
        self.last = Some(n);
    }

    fn merge(&mut self, o: LinkSeen) {
        self.delays_ns.extend(o.delays_ns);
        if let Some(c) = o.min_cap {
            self.min_cap = Some(self.min_cap.map_or(c, |m| m.min(c)));
        }
        if o.last.is_some() {
            self.last = o.last;
        }
    }
}

/// One link setting's runs, merged.
#[derive(Default)]
struct NetMeasured {
    patient: Vec<HistogramSet>,
    console: Vec<HistogramSet>,
    link: LinkSeen,
    /// Per run: (missing, too old, frames received) from its last report.
    counts: Vec<(u64, u64, u64)>,
    seconds: f64,
}

/// A free UDP port on loopback (bound, read, released: the patient bridge binds it next).
fn free_udp_port() -> anyhow::Result<u16> {
    let s = UdpSocket::bind("127.0.0.1:0").context("a free UDP port on 127.0.0.1")?;
    Ok(s.local_addr()?.port())
}

fn merged_dumps(dir: &Path) -> anyhow::Result<HistogramSet> {
    let dumps = read_dumps(dir)?;
    Ok(merge(dumps.iter().map(|(_, s)| s))?)
}

/// Stops `p` and fails unless every process exited 0.
fn stop_clean(mut p: Pipeline, what: &str) -> anyhow::Result<()> {
    let bad: Vec<String> = p
        .stop()
        .iter()
        .filter(|(_, c)| *c != Some(0))
        .map(|(r, c)| format!("{r} ({c:?})"))
        .collect();
    if !bad.is_empty() {
        bail!("{what}: processes did not exit cleanly: {}", bad.join(", "));
    }
    Ok(())
}

/// One run across the link: patient side, link, console side; `seconds` measured.
fn network_segment(
    cfg: &Config,
    link: [LinkParams; 2],
    name: &str,
    seconds: f64,
    out: &Path,
    term: &AtomicBool,
) -> anyhow::Result<(HistogramSet, HistogramSet, LinkSeen)> {
    let dir = out.join("segments").join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
    let base = format!("{}{}", cfg.pipeline.service_prefix, name.replace('-', ""));
    let (pp, pc) = (format!("{base}p"), format!("{base}c"));
    let port = free_udp_port()?;
    let a = UdpSocket::bind("127.0.0.1:0").context("link side A socket")?;
    let b = UdpSocket::bind("127.0.0.1:0").context("link side B socket")?;
    let a_addr = a.local_addr()?;
    let patient_addr: std::net::SocketAddr = ([127, 0, 0, 1], port).into();
    let patient = cfg.with(|r| {
        r.pipeline.service_prefix = pp.clone();
        r.network.role = NetworkRole::Patient;
        r.network.listen_endpoint = format!("udp/{patient_addr}");
        r.network.session_key = base.clone();
        r.master_acquisition.source = MasterSource::Bridge;
    })?;
    let console = cfg.with(|r| {
        r.pipeline.service_prefix = pc.clone();
        r.network.role = NetworkRole::Console;
        r.network.peer_endpoint = format!("udp/{a_addr}");
        r.network.session_key = base.clone();
    })?;
    let layout = Layout {
        transport: TransportKind::Iceoryx2,
        socket_dir: None,
        can_log: None,
    };
    let start_side = |c: &Config, side: &str| -> anyhow::Result<Pipeline> {
        let path = dir.join(format!("{side}.toml"));
        std::fs::write(&path, toml::to_string(c)?)?;
        ipc::remove_stale(&c.pipeline.service_prefix);
        let specs = supervisor::process_specs(c, &layout);
        Pipeline::start(&specs, &path, &dir.join(side).join("latency"), term)
            .with_context(|| format!("{name}: {side} side"))
    };
    tracing::info!(run = name, seconds, "network run starting");
    let patient_run = start_side(&patient, "patient")?;
    let stop = Arc::new(AtomicBool::new(false));
    let relay_thread = {
        let stop = Arc::clone(&stop);
        std::thread::Builder::new()
            .name("link".into())
            .spawn(move || relay(&a, &b, patient_addr, link, &stop, &Switch::default()))?
    };
    let finish_link = |stop: &AtomicBool| {
        stop.store(true, Ordering::SeqCst);
        relay_thread.join()
    };
    let console_run = match start_side(&console, "console") {
        Ok(p) => p,
        Err(e) => {
            let _ = stop_clean(patient_run, name);
            let _ = finish_link(&stop);
            return Err(e);
        }
    };
    let (mut patient_run, mut console_run) = (patient_run, console_run);
    // The run's own errors (its report reader) end it like a failed process: both sides
    // stopped, the link thread joined.
    let observed = (|| -> anyhow::Result<(LinkSeen, Option<String>)> {
        let node = ipc::node(&pp, "bench-network")?;
        let reports = Reader::<NetworkStatus>::open(&node, &pp, &ipc::NETWORK, None)?;
        let mut seen = LinkSeen::default();
        let begin = Instant::now();
        while begin.elapsed().as_secs_f64() < seconds {
            std::thread::sleep(Duration::from_millis(20));
            while let Ok(Some(n)) = reports.receive() {
                seen.add(n);
            }
            if process::terminating(term) {
                return Ok((seen, Some("interrupted".to_string())));
            }
            if let Some(f) = patient_run.check().or_else(|| console_run.check()) {
                return Ok((seen, Some(f)));
            }
        }
        Ok((seen, None))
    })();
    // The patient side first: its histograms end while samples still flow (after the console
    // stopped, its newest sample would only age until the latch).
    let p = stop_clean(patient_run, &format!("{name} patient side"));
    let c = stop_clean(console_run, &format!("{name} console side"));
    let relayed = finish_link(&stop);
    for prefix in [&pp, &pc] {
        ipc::remove_stale(prefix);
    }
    let (seen, failed) = observed.with_context(|| format!("{name}: the link reports"))?;
    if let Some(f) = failed {
        bail!("{name}: {f}");
    }
    p?;
    c?;
    match relayed {
        Ok(Ok(_)) => {}
        Ok(Err(e)) => bail!("{name}: link emulator: {e}"),
        Err(_) => bail!("{name}: the link emulator thread panicked"),
    }
    Ok((
        merged_dumps(&dir.join("patient").join("latency"))?,
        merged_dumps(&dir.join("console").join("latency"))?,
        seen,
    ))
}

fn q_us(set: &HistogramSet, name: &str, q: f64) -> f64 {
    set.get(name)
        .map_or(0.0, |h| bench::quantile_us(&h.hist, q))
}

fn max_us(set: &HistogramSet, name: &str) -> f64 {
    set.get(name).map_or(0.0, |h| h.hist.max() as f64 / 1000.0)
}

fn median_ms(v: &[i64]) -> Option<f64> {
    let f: Vec<f64> = v.iter().map(|d| *d as f64 / 1e6).collect();
    bench::median(&f)
}

/// The link parameters each way for a one-way delay of `delay_ms`.
fn link_params(args: &BenchArgs, delay_ms: f64) -> anyhow::Result<[LinkParams; 2]> {
    use crate::link_cli::ns;
    let p = LinkParams {
        delay_ns: ns(delay_ms, "link-delay-ms")?,
        jitter_ns: ns(args.link_jitter_ms, "link-jitter-ms")?,
        loss: args.link_loss,
        loss_burst: args.link_loss_burst,
        seed: 1,
    };
    LinkModel::new(p)?;
    Ok([p, LinkParams { seed: 2, ..p }])
}

/// Runs `microhand bench --network`. Returns the exit code.
pub fn run(
    args: &BenchArgs,
    cfg: &Config,
    notes: &[String],
    out: &Path,
    term: &AtomicBool,
) -> anyhow::Result<i32> {
    let mut delays: Vec<f64> = Vec::new();
    for d in &args.link_delay_ms {
        if !delays.contains(d) {
            delays.push(*d);
        }
    }
    if delays.is_empty() {
        bail!("--link-delay-ms names no delay");
    }
    let params: Vec<[LinkParams; 2]> = delays
        .iter()
        .map(|d| link_params(args, *d))
        .collect::<anyhow::Result<_>>()?;
    let age_ms = f64::from(cfg.network.max_sample_age_ms);
    if let Some(d) = delays
        .iter()
        .find(|d| **d + args.link_jitter_ms + 5.0 >= age_ms)
    {
        bail!(
            "--link-delay-ms {d}: a sample would be older than network.max_sample_age_ms = \
             {age_ms} ms on arrival (every arm would hold); raise it with --set"
        );
    }
    let seg_s = args.duration / f64::from(args.segments);
    let mut runs: Vec<NetMeasured> = delays.iter().map(|_| NetMeasured::default()).collect();
    let mut local: Vec<HistogramSet> = Vec::new();
    for i in 0..args.segments {
        let r = bench::segment(cfg, TransportKind::Iceoryx2, 0, i, seg_s, out, term)?;
        local.push(r.merged);
        for (k, (d, p)) in delays.iter().zip(&params).enumerate() {
            let name = format!("network-{k}-{i}");
            let (pat, con, seen) = network_segment(cfg, *p, &name, seg_s, out, term)
                .with_context(|| format!("link delay {d} ms, round {i}"))?;
            let m = &mut runs[k];
            let last = seen.last.unwrap_or_default();
            m.counts.push((
                last.samples_missing,
                last.samples_too_old,
                last.frames_received,
            ));
            m.patient.push(pat);
            m.console.push(con);
            m.link.merge(seen);
            m.seconds += seg_s;
        }
    }
    let local = merge(&local)?;
    local.write_report(&out.join("one-host"))?;
    let mut rows: Vec<Value> = Vec::new();
    let mut merged: Vec<(f64, HistogramSet, HistogramSet, NetMeasured)> = Vec::new();
    for (d, m) in delays.iter().zip(runs) {
        let pat = merge(&m.patient)?;
        let con = merge(&m.console)?;
        pat.write_report(&out.join(format!("network-{d}ms")).join("patient"))?;
        con.write_report(&out.join(format!("network-{d}ms")).join("console"))?;
        merged.push((*d, pat, con, m));
    }
    for (d, pat, con, m) in &merged {
        let last = m.link.last.unwrap_or_default();
        let sum = |f: fn(&(u64, u64, u64)) -> u64| m.counts.iter().map(f).sum::<u64>();
        let mut hops = serde_json::Map::new();
        for h in HOP_NAMES {
            hops.insert(h.into(), bench::hist_json(pat, h));
        }
        rows.push(json!({
            "link_delay_ms": d,
            "link_jitter_ms": args.link_jitter_ms,
            "link_loss": args.link_loss,
            "link_loss_burst": args.link_loss_burst,
            "seconds": m.seconds,
            "e2e": bench::hist_json(pat, END_TO_END),
            "acquire_to_patient_master": bench::hist_json(pat, ACQUIRE_TO_MASTER),
            "patient_hops": hops,
            "console_acquire_to_master": bench::hist_json(con, ACQUIRE_TO_MASTER),
            "measured_one_way_delay_median_ms": median_ms(&m.link.delays_ns),
            "measured_one_way_delay_min_ms": m.link.delays_ns.iter().min().map(|v| *v as f64 / 1e6),
            "measured_one_way_delay_max_ms": m.link.delays_ns.iter().max().map(|v| *v as f64 / 1e6),
            "last_report": {
                "round_trip_ms": last.round_trip_ns as f64 / 1e6,
                "round_trip_max_ms": last.round_trip_max_ns as f64 / 1e6,
                "jitter_ms": last.jitter_ns as f64 / 1e6,
                "t1_s": last.t1_s,
                "t2_s": last.t2_s,
                "max_stable_scale": last.max_stable_scale,
            },
            "min_scale_cap": m.link.min_cap,
            "samples_missing": sum(|c| c.0),
            "samples_too_old": sum(|c| c.1),
            "frames_received": sum(|c| c.2),
            "patient_counters": pat.counters,
        }));
    }
    let doc = json!({
        "one_host": {
            "e2e": bench::hist_json(&local, END_TO_END),
            "acquire_to_master": bench::hist_json(&local, ACQUIRE_TO_MASTER),
        },
        "network": rows,
        "settings": {
            "rate_hz": 1e6 / f64::from(cfg.pipeline.cycle_period_us),
            "segments": args.segments,
            "segment_s": seg_s,
            "max_sample_age_ms": cfg.network.max_sample_age_ms,
            "notes": notes,
        },
    });
    let text = serde_json::to_string_pretty(&doc)?;
    std::fs::write(out.join("network.json"), &text)?;
    if let Some(j) = &args.json {
        std::fs::write(j, &text).with_context(|| format!("--json {}", j.display()))?;
    }
    let report = table(cfg, args, &local, &merged);
    std::fs::write(out.join("report.txt"), &report)?;
    print!("{report}");
    println!("files: {}", out.display());
    Ok(0)
}

fn table(
    cfg: &Config,
    args: &BenchArgs,
    local: &HistogramSet,
    merged: &[(f64, HistogramSet, HistogramSet, NetMeasured)],
) -> String {
    let hz = 1e6 / f64::from(cfg.pipeline.cycle_period_us);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "MicroHand bench --network: {hz:.0} Hz, {} s per setting in {} rounds; link jitter \
         +-{} ms, loss {} (bursts of {}) each way (loopback, the link emulator in the bench)",
        args.duration, args.segments, args.link_jitter_ms, args.link_loss, args.link_loss_burst
    );
    let _ = writeln!(
        s,
        "\nconsole acquisition -> patient's last CAN frame (ms): p50 / p99 / p99.9 / max"
    );
    let _ = writeln!(
        s,
        "{:<14} {:>8} {:>8} {:>8} {:>8}   {:>18} {:>18}",
        "link", "p50", "p99", "p99.9", "max", "to patient master", "patient chain p50"
    );
    let ms = |us: f64| format!("{:.2}", us / 1000.0);
    let row = |s: &mut String, label: &str, set: &HistogramSet| {
        let a2m = q_us(set, ACQUIRE_TO_MASTER, 0.5);
        let chain = q_us(set, END_TO_END, 0.5) - a2m;
        let _ = writeln!(
            s,
            "{label:<14} {:>8} {:>8} {:>8} {:>8}   {:>18} {:>18}",
            ms(q_us(set, END_TO_END, 0.5)),
            ms(q_us(set, END_TO_END, 0.99)),
            ms(q_us(set, END_TO_END, 0.999)),
            ms(max_us(set, END_TO_END)),
            ms(a2m),
            ms(chain),
        );
    };
    row(&mut s, "one host", local);
    for (d, pat, _, _) in merged {
        row(&mut s, &format!("{d} ms"), pat);
    }
    let _ = writeln!(
        s,
        "\nlink as the patient side measured it (ms; its `network` reports)"
    );
    let _ = writeln!(
        s,
        "{:<14} {:>10} {:>10} {:>10} {:>8} {:>10} {:>8} {:>10} {:>9} {:>8}",
        "link",
        "delay p50",
        "delay min",
        "delay max",
        "jitter",
        "RTT max",
        "T1=T2",
        "scale cap",
        "missing",
        "too old"
    );
    for (d, _, _, m) in merged {
        let last = m.link.last.unwrap_or_default();
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
        let _ = writeln!(
            s,
            "{:<14} {:>10} {:>10} {:>10} {:>8.2} {:>10.2} {:>8.3} {:>10} {:>9} {:>8}",
            format!("{d} ms"),
            f(median_ms(&m.link.delays_ns)),
            f(m.link.delays_ns.iter().min().map(|v| *v as f64 / 1e6)),
            f(m.link.delays_ns.iter().max().map(|v| *v as f64 / 1e6)),
            last.jitter_ns as f64 / 1e6,
            last.round_trip_max_ns as f64 / 1e6,
            last.t1_s,
            m.link.min_cap.map_or("-".into(), |c| format!("{c:.4}")),
            m.counts.iter().map(|c| c.0).sum::<u64>(),
            m.counts.iter().map(|c| c.1).sum::<u64>(),
        );
    }
    let _ = writeln!(
        s,
        "\n\"to patient master\": console acquisition to the patient's master stage (link, both \
         bridges, the patient's tick); \"patient chain\": the rest (e2e p50 minus it). One \
         host: the same pipeline with no bridge. A loopback link: two hosts add their \
         network's own delay and their clock estimate's error."
    );
    s
}

/// Output directory for `--out` absent.
pub fn default_out(prefix: &str) -> PathBuf {
    std::env::temp_dir().join(format!("microhand-bench-network-{prefix}"))
}
