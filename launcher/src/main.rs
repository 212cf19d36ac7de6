//! `microhand`: the MicroHand command line. See `microhand --help`.

use clap::{Parser, Subcommand};
use microhand::{console, kinematics_cli, service, stability_cli, supervisor};
use microhand_types::config::{Config, RawConfig};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "microhand",
    version,
    about = "MicroHand A master-slave surgical robot control stack"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
#[allow(clippy::enum_variant_names)] // `microhand cmd` is the operator's word for it
enum Cmd {
    /// Start the whole pipeline (default: built-in config, synthetic master, simulated drives).
    Up(supervisor::UpArgs),
    /// One process of the pipeline (started by `microhand up`, not by hand).
    Service(service::ServiceArgs),
    /// List each process of a running pipeline: alive, stopped, stalled or dead, cycles, age of
    /// its last output, errors, CPU use.
    Status {
        /// Configuration file of the running pipeline.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Service prefix of the running pipeline.
        #[arg(long)]
        prefix: Option<String>,
        /// Print one JSON object instead of the table.
        #[arg(long, conflicts_with = "watch")]
        json: bool,
        /// Refresh the table in the terminal until Ctrl-C.
        #[arg(long)]
        watch: bool,
        /// Refresh period of --watch, s.
        #[arg(long, default_value_t = 0.5, requires = "watch")]
        interval: f64,
    },
    /// The surgeon's console: a live full-screen terminal HMI attached to a running pipeline
    /// (processes, watchdog, arms, drives, latency, events; e-stop, reset, clutch, scale, mode,
    /// parameters; training with scores).
    Console(microhand::hmi::ConsoleArgs),
    /// Send an operator command: estop | reset | clutch on|off | scale K | mode teleop|hold|camera |
    /// grip K | tremor HZ|off | orientation absolute|relative. Prints the watchdog's
    /// acknowledgement; exits 1 on a refusal.
    Cmd {
        /// Configuration file of the running pipeline.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Service prefix of the running pipeline.
        #[arg(long)]
        prefix: Option<String>,
        /// Identity of this console (sources are merged, the most conservative wins).
        #[arg(long, default_value_t = 1)]
        source: u32,
        /// The command words.
        #[arg(required = true, num_args = 1..=2)]
        words: Vec<String>,
    },
    /// Flight recorder: every topic of a running pipeline into an MCAP file (Foxglove, mcap tools).
    Record(microhand::record::RecordArgs),
    /// What a run directory says: duration, availability, holds, latches, restarts, commands,
    /// latency, drives, CAN log (`--json`, `--html`). Default: the latest run.
    Report(microhand::report::ReportArgs),
    /// Export a recording as CSV, one file per channel.
    Export(microhand::record::ExportArgs),
    /// Determinism check: a recording's inputs through the pure stages again, every output
    /// compared bit for bit (exit 0 identical, 1 a difference, 3 not verifiable).
    Replay(microhand::record::ReplayArgs),
    /// Fault injection on a running pipeline: kill and freeze each process, measure detection.
    Chaos(microhand::chaos::ChaosArgs),
    /// Experiments of the paper on the real pipeline (tracking response: Table 1, Figure 15).
    Experiment {
        #[command(subcommand)]
        what: microhand::experiment::ExperimentCmd,
    },
    /// How real-time this host is, and whether the configuration can run here (exit 0 yes, 1 no).
    Doctor(microhand::doctor::DoctorArgs),
    /// Latency benchmark: the iceoryx2 pipeline against a socket baseline, histograms, report.
    Bench(microhand::bench::BenchArgs),
    /// User-space link emulator (delay, jitter, loss) between two UDP peers, until SIGINT/SIGTERM.
    Link(microhand::link_cli::LinkArgs),
    /// One side of a two-host run over zenoh (started by `microhand up --role console|patient`).
    Bridge(microhand::bridge_cli::BridgeArgs),
    /// Offline kinematics: JSON Lines on stdin, one JSON line per input line on stdout.
    Kinematics {
        /// Which map.
        tool: kinematics_cli::Tool,
        /// Configuration file.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Configuration: show the effective description, or check a file.
    Config {
        #[command(subcommand)]
        what: ConfigCmd,
    },
    /// Two-port stability (Llewellyn) and transparency analysis, eqs. 28-37.
    Stability {
        /// Configuration file.
        #[arg(long)]
        config: Option<PathBuf>,
        #[command(flatten)]
        args: stability_cli::StabilityArgs,
    },
}

#[derive(Subcommand, Debug)]
enum ConfigCmd {
    /// Print the effective description as JSON (SI units, the paper's symbols as keys).
    Show {
        /// Configuration file.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Validate a file and say what is wrong.
    Check {
        /// The file.
        file: PathBuf,
    },
}

fn load(config: &Option<PathBuf>, prefix: &Option<String>) -> anyhow::Result<Config> {
    let mut raw = RawConfig::read(config.as_deref())?;
    if let Some(p) = prefix {
        raw.pipeline.service_prefix = p.clone();
    }
    Ok(raw.validate()?)
}

fn main() -> std::process::ExitCode {
    let _log = microhand_runtime::process::init_logging("microhand");
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => std::process::ExitCode::from(code),
        Err(e) => {
            // One line, no backtrace; a closed stderr does not turn it into a panic.
            use std::io::Write;
            let _ = writeln!(std::io::stderr().lock(), "error: {e:#}");
            std::process::ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<u8> {
    use std::io::Write;
    let stdout = std::io::stdout();
    match cli.cmd {
        Cmd::Up(args) => Ok(u8::try_from(supervisor::up(&args)?).unwrap_or(1)),
        Cmd::Service(args) => {
            service::run(&args)?;
            Ok(0)
        }
        Cmd::Status {
            config,
            prefix,
            json,
            watch,
            interval,
        } => {
            let cfg = load(&config, &prefix)?;
            let ok = if watch {
                if !(interval.is_finite() && interval >= 0.05) {
                    anyhow::bail!("--interval must be at least 0.05 s");
                }
                microhand::hmi::procs::watch(
                    &cfg,
                    std::time::Duration::from_secs_f64(interval),
                    &mut stdout.lock(),
                )?
            } else {
                microhand::hmi::procs::status(&cfg, json, &mut stdout.lock())?
            };
            Ok(if ok { 0 } else { 1 })
        }
        Cmd::Console(args) => microhand::hmi::run(&args),
        Cmd::Cmd {
            config,
            prefix,
            source,
            words,
        } => {
            let cfg = load(&config, &prefix)?;
            Ok(if console::cmd(&cfg, &words, source, &mut stdout.lock())? {
                0
            } else {
                1
            })
        }
        Cmd::Record(args) => {
            let cfg = load(&args.config, &args.prefix)?;
            let ok = microhand::record::record(&args, &cfg, &mut stdout.lock())?;
            Ok(if ok { 0 } else { 1 })
        }
        Cmd::Report(args) => microhand::report::run(&args, &mut stdout.lock()),
        Cmd::Export(args) => {
            let ok = microhand::record::export_csv(&args, &mut stdout.lock())?;
            Ok(if ok { 0 } else { 1 })
        }
        Cmd::Replay(args) => microhand::record::replay(&args, &mut stdout.lock()),
        Cmd::Link(args) => microhand::link_cli::run(&args, &mut stdout.lock()),
        Cmd::Bridge(args) => {
            let cfg = load(&args.config, &args.prefix)?;
            microhand::bridge_cli::run(&cfg, &mut stdout.lock())
        }
        Cmd::Chaos(args) => {
            let cfg = load(&args.config, &args.prefix)?;
            Ok(if microhand::chaos::run(&args, &cfg, &mut stdout.lock())? {
                0
            } else {
                1
            })
        }
        Cmd::Experiment { what } => match what {
            microhand::experiment::ExperimentCmd::Tracking(args) => {
                microhand::experiment::tracking(&args, &mut stdout.lock())
            }
        },
        Cmd::Doctor(args) => {
            let cfg = load(&args.config, &args.prefix)?;
            microhand::doctor::run(&args, &cfg, &mut stdout.lock())
        }
        Cmd::Bench(args) => Ok(u8::try_from(microhand::bench::run(&args)?).unwrap_or(1)),
        Cmd::Kinematics { tool, config } => {
            let cfg = Config::load(config.as_deref())?;
            let stdin = std::io::stdin();
            kinematics_cli::run(tool, &cfg, &mut stdin.lock(), &mut stdout.lock())?;
            Ok(0)
        }
        Cmd::Config { what } => match what {
            ConfigCmd::Show { config } => {
                let cfg = Config::load(config.as_deref())?;
                writeln!(
                    stdout.lock(),
                    "{}",
                    serde_json::to_string_pretty(&cfg.to_paper_json())?
                )?;
                Ok(0)
            }
            ConfigCmd::Check { file } => match Config::load(Some(&file)) {
                Ok(cfg) => match microhand::preflight::check_config(&cfg) {
                    Ok(_) => {
                        writeln!(stdout.lock(), "{}: ok", file.display())?;
                        Ok(0)
                    }
                    Err(e) => {
                        writeln!(stdout.lock(), "{}: {e}", file.display())?;
                        Ok(1)
                    }
                },
                Err(e) => {
                    writeln!(stdout.lock(), "{e}")?;
                    Ok(1)
                }
            },
        },
        Cmd::Stability { config, args } => {
            let cfg = Config::load(config.as_deref())?;
            let ok = stability_cli::run(&args, &cfg, &mut stdout.lock())?;
            Ok(if ok { 0 } else { 1 })
        }
    }
}
