//! `microhand record` (the flight recorder process), `microhand export` (CSV) and
//! `microhand replay` (the determinism check, `microhand-replay`).
//!
//! The recorder attaches to a running pipeline (or waits for one: the topics are opened with the
//! pipeline's own settings, so the pipeline may start after it) with one [`Reader`] per topic:
//! a subscriber without a wake-up listener, so no publisher notifies it. At normal priority it
//! drains every subscriber each `recorder.poll_period_cycles`, pushes the samples into the writer's
//! queue (never blocking), and on SIGINT/SIGTERM or `--duration` drains once more, finishes the
//! file (summary, index) and prints what it recorded, dropped and lost.

use crate::console;
use anyhow::Context;
use microhand_recorder::capture::{Producer, Pushed, Source, pipeline_sources};
use microhand_recorder::messages::{Kind, Sample};
use microhand_recorder::{export, reader, writer};
use microhand_runtime::process as shell;
use microhand_types::config::{CanBackend, Config, NetworkRole};
use microhand_types::ipc::{self, Reader, Svc};
use microhand_types::sample::{
    CanBatch, FeedbackSample, JointSample, MasterSample, MotorSample, NetworkStatus, ProcessStatus,
    SafetySample, TargetSample, UserCommand,
};
use microhand_types::time::{monotonic_ns, sleep_until_ns};
use std::io::Write;
use std::path::PathBuf;

/// Arguments of `microhand record`.
#[derive(clap::Args, Debug, Clone)]
pub struct RecordArgs {
    /// The MCAP file to create (an existing file is never overwritten).
    #[arg(long)]
    pub out: PathBuf,
    /// Configuration file of the pipeline (default: the built-in one).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Service prefix of the pipeline.
    #[arg(long)]
    pub prefix: Option<String>,
    /// Stop after this many seconds (default: at SIGINT or SIGTERM).
    #[arg(long)]
    pub duration: Option<f64>,
}

/// Arguments of `microhand export`.
#[derive(clap::Args, Debug, Clone)]
pub struct ExportArgs {
    /// The recording (a torn one is exported up to its last complete chunk).
    pub file: PathBuf,
    /// Directory for the CSV files, one per channel (created when missing).
    #[arg(long)]
    pub csv: PathBuf,
}

/// Arguments of `microhand replay`.
#[derive(clap::Args, Debug, Clone)]
pub struct ReplayArgs {
    /// The recording (a torn one is replayed up to its last complete chunk).
    pub file: PathBuf,
    /// Print the report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// `microhand replay FILE`: the recorded inputs through the pure stages, every output compared
/// bit for bit. Returns the exit status: 0 identical, 1 a difference, 3 not (wholly)
/// verifiable (an input missing, nothing to compare).
pub fn replay(args: &ReplayArgs, out: &mut dyn Write) -> anyhow::Result<u8> {
    let rec = microhand_replay::load(&args.file)
        .with_context(|| format!("reading {}", args.file.display()))?;
    let report = microhand_replay::replay(&rec)
        .with_context(|| format!("replaying {}", args.file.display()))?;
    if args.json {
        writeln!(out, "{}", serde_json::to_string(&report)?)?;
    } else {
        writeln!(out, "{report}")?;
    }
    Ok(report.exit_code())
}

/// One subscriber, typed by its topic's sample.
enum Port {
    Master(Reader<MasterSample>),
    Target(Reader<TargetSample>),
    Joints(Reader<JointSample>),
    Motors(Reader<MotorSample>),
    Feedback(Reader<FeedbackSample>),
    Safety(Reader<SafetySample>),
    Command(Reader<UserCommand>),
    Status(Reader<ProcessStatus>),
    Network(Reader<NetworkStatus>),
    Can(Reader<CanBatch>),
}

impl Port {
    fn receive(&self) -> Result<Option<Sample>, ipc::IpcError> {
        Ok(match self {
            Port::Master(r) => r.receive()?.map(Sample::Master),
            Port::Target(r) => r.receive()?.map(Sample::Target),
            Port::Joints(r) => r.receive()?.map(Sample::Joints),
            Port::Motors(r) => r.receive()?.map(Sample::Motors),
            Port::Feedback(r) => r.receive()?.map(Sample::Feedback),
            Port::Safety(r) => r.receive()?.map(Sample::Safety),
            Port::Command(r) => r.receive()?.map(Sample::Command),
            Port::Status(r) => r.receive()?.map(Sample::Status),
            Port::Network(r) => r.receive()?.map(Sample::Network),
            Port::Can(r) => r.receive()?.map(Sample::Can),
        })
    }
}

/// The iceoryx2 topic of each recorded source, in [`pipeline_sources`] order, then the link
/// report's on either side of a two-host run (`network`).
fn open_ports(
    node: &iceoryx2::prelude::Node<Svc>,
    prefix: &str,
    buses: usize,
    roles: &[String],
    network: bool,
) -> anyhow::Result<Vec<Port>> {
    // The deep recorder queues: a stall of this normal-priority process loses nothing that
    // a replay needs (see `TopicSpec::recorder_buffer`).
    let mut v = vec![
        Port::Master(Reader::open_recorder(node, prefix, &ipc::MASTER, None)?),
        Port::Target(Reader::open_recorder(node, prefix, &ipc::TARGET, None)?),
        Port::Joints(Reader::open_recorder(node, prefix, &ipc::JOINTS, None)?),
        Port::Motors(Reader::open_recorder(node, prefix, &ipc::MOTORS, None)?),
        Port::Feedback(Reader::open_recorder(node, prefix, &ipc::FEEDBACK, None)?),
        Port::Safety(Reader::open_recorder(node, prefix, &ipc::SAFETY, None)?),
        Port::Command(Reader::open_recorder(node, prefix, &ipc::COMMAND, None)?),
    ];
    for b in 0..buses {
        for name in [ipc::bus_tx_name(b), ipc::bus_rx_name(b)] {
            v.push(Port::Can(Reader::open_recorder(
                node,
                prefix,
                &ipc::bus_spec("bus"),
                Some(&name),
            )?));
        }
    }
    for r in roles {
        v.push(Port::Status(Reader::open(
            node,
            prefix,
            &ipc::STATUS,
            Some(&ipc::status_name(r)),
        )?));
    }
    if network {
        v.push(Port::Network(Reader::open_recorder(
            node,
            prefix,
            &ipc::NETWORK,
            None,
        )?));
    }
    Ok(v)
}

/// Drains every port once; returns false when the writer has stopped.
fn drain(ports: &[Port], producer: &mut Producer, receive_errors: &mut u64) -> bool {
    let now = monotonic_ns();
    for (i, p) in ports.iter().enumerate() {
        loop {
            match p.receive() {
                Ok(Some(s)) => match producer.push(i, now, s) {
                    Ok(Pushed::Queued | Pushed::Dropped) => {}
                    Err(_) => return false,
                },
                Ok(None) => break,
                Err(_) => {
                    *receive_errors += 1;
                    break;
                }
            }
        }
    }
    true
}

/// Runs the recorder until SIGINT/SIGTERM or `--duration`; prints the counts. Returns whether
/// the file was finished (writer errors are errors).
pub fn record(args: &RecordArgs, cfg: &Config, out: &mut dyn Write) -> anyhow::Result<bool> {
    if let Some(d) = args.duration {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration must be a number of seconds > 0"
        );
    }
    let term = shell::termination_flag()?;
    let prefix = &cfg.pipeline.service_prefix;
    let roles = console::roles(cfg);
    let interfaces: Vec<String> = match cfg.can.backend {
        CanBackend::Sim => cfg.can.bus.iter().map(|b| b.interface.clone()).collect(),
        CanBackend::Socketcan => {
            writeln!(
                out,
                "can.backend = socketcan: CAN frames are on the kernel's interfaces, not recorded here (candump them)"
            )?;
            Vec::new()
        }
    };
    let network = cfg.network.role != NetworkRole::Local;
    let mut sources = pipeline_sources(&interfaces, &roles);
    if network {
        sources.push(Source::new(Kind::Network, "/network"));
    }
    let node = ipc::node(prefix, "recorder")?;
    let ports = open_ports(&node, prefix, interfaces.len(), &roles, network)?;
    let rc = &cfg.recorder;
    let opts = writer::WriterOptions {
        chunk_duration_ns: u64::from(rc.chunk_duration_ms) * 1_000_000,
        queue_capacity: rc.queue_capacity_samples as usize,
        zstd_level: rc.zstd_level,
        sync_every_chunk: rc.sync_every_chunk,
        clock_offset_ns: writer::clock_offset_ns(),
    };
    let config_name = args
        .config
        .as_ref()
        .map_or("<built-in microhand-a.toml>".to_string(), |p| {
            p.display().to_string()
        });
    // The effective configuration (file, overrides and prefix applied): a replay builds its
    // stages from it and needs nothing else.
    let config_toml = toml::to_string(cfg).context("serialising the configuration")?;
    let meta = [
        (writer::CONFIG_KEY.to_string(), config_toml),
        ("service_prefix".to_string(), prefix.clone()),
        ("config".to_string(), config_name),
        (
            "cycle_period_us".to_string(),
            cfg.pipeline.cycle_period_us.to_string(),
        ),
    ];
    let channels: usize = sources.iter().map(|s| s.kind.channels()).sum();
    let (mut producer, handle) = writer::start(&args.out, sources, &opts, &meta)
        .with_context(|| format!("recording to {}", args.out.display()))?;
    writeln!(
        out,
        "recording {} topics ({channels} channels) of prefix {prefix:?} to {}",
        ports.len(),
        args.out.display()
    )?;
    shell::announce_ready();

    let period = u64::from(rc.poll_period_cycles) * cfg.cycle_ns();
    let start = monotonic_ns();
    let stop_at = args
        .duration
        .map(|d| start.saturating_add((d * 1e9) as u64));
    let mut next = start;
    let mut receive_errors = 0u64;
    let mut writer_alive = true;
    while !shell::terminating(&term) && stop_at.is_none_or(|t| monotonic_ns() < t) {
        if !drain(&ports, &mut producer, &mut receive_errors) {
            writer_alive = false;
            break;
        }
        next = next.saturating_add(period).max(monotonic_ns());
        sleep_until_ns(next);
    }
    // What is still queued in the subscribers belongs to the recording.
    if writer_alive {
        drain(&ports, &mut producer, &mut receive_errors);
    }
    let report = handle
        .finish(producer)
        .with_context(|| format!("recording to {}", args.out.display()))?;
    drop(ports);
    writeln!(out, "{report}")?;
    if receive_errors > 0 {
        writeln!(out, "receive errors: {receive_errors}")?;
    }
    let counts: Vec<(Kind, u64)> = report
        .sources
        .iter()
        .map(|s| (s.kind, s.counters.received))
        .collect();
    if counts.iter().all(|(_, n)| *n == 0) {
        writeln!(
            out,
            "no sample was received: is a pipeline running with prefix {prefix:?}?"
        )?;
    }
    Ok(true)
}

/// `microhand export FILE --csv DIR`.
pub fn export_csv(args: &ExportArgs, out: &mut dyn Write) -> anyhow::Result<bool> {
    let report = export::export(&args.file, &args.csv)
        .with_context(|| format!("exporting {}", args.file.display()))?;
    for f in &report.files {
        writeln!(
            out,
            "{:<28} {:>10} rows  {}",
            f.topic,
            f.rows,
            f.path.display()
        )?;
    }
    if let reader::End::Truncated {
        offset, torn_bytes, ..
    } = report.end
    {
        writeln!(
            out,
            "the recording was not finished (its writer was stopped): read up to byte {offset}, {torn_bytes} torn bytes after it"
        )?;
    }
    Ok(true)
}
