//! `microhand service <role>`: every process of the pipeline is this one binary. The launcher
//! starts each role through its own executable (`std::env::current_exe()`), so one build gives
//! every process and nothing is ever built at run time.
//!
//! The stage of each role lives in its service library (`Stage` implementations); its process
//! loop is the runtime's ([`microhand_runtime::run_process`]). With `--transport local` one
//! process runs every role in one thread ([`microhand_runtime::run_local`]): the floor of
//! `microhand bench`.

use anyhow::{Context, bail};
use microhand_can::service::EgressService;
use microhand_drive_sim::service::DriveSimService;
use microhand_master::service::MasterService;
use microhand_runtime::transport::iox::Iceoryx2;
use microhand_runtime::transport::local::Local;
use microhand_runtime::transport::uds::Sockets;
use microhand_runtime::{
    Clock, Executor, Monotonic, Options, Role, Runner, Task, Transport, process,
};
use microhand_slave_ik::stage::IkService;
use microhand_teleop::service::TeleopService;
use microhand_tendon::stage::{FeedbackDecoder, TendonService};
use microhand_types::config::Config;
use microhand_watchdog::service::WatchdogService;
use std::path::PathBuf;

/// How the processes exchange samples.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum TransportKind {
    /// iceoryx2 shared memory, one process per stage (the product).
    #[default]
    Iceoryx2,
    /// Unix datagram sockets, one process per stage (the classic design, `microhand bench`'s
    /// baseline).
    Sockets,
    /// Every stage in one thread of one process (the floor: no isolation).
    Local,
}

impl TransportKind {
    /// The name used in reports and directories.
    pub fn name(self) -> &'static str {
        match self {
            TransportKind::Iceoryx2 => "iceoryx2",
            TransportKind::Sockets => "sockets",
            TransportKind::Local => "local",
        }
    }
}

/// `microhand service` arguments (the launcher passes them; not for interactive use).
#[derive(clap::Args, Debug, Clone)]
pub struct ServiceArgs {
    /// The role: master, teleop, slave-ik, tendon, can-egress, drive-sim-<bus>, watchdog; or
    /// `all` with `--transport local`.
    pub role: String,
    /// Configuration file (default: the built-in config/microhand-a.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Directory where the process writes its latency histograms at exit.
    #[arg(long)]
    pub latency_dir: Option<PathBuf>,
    /// Set by the launcher when it restarts this process after a failure.
    #[arg(long)]
    pub restarted: bool,
    /// The run's event log (`events.jsonl`): this process appends its safety-relevant events.
    #[arg(long)]
    pub events: Option<PathBuf>,
    /// Which start of this process this is (1 = first; the launcher counts restarts): names
    /// its latency files and its event lines.
    #[arg(long, default_value_t = 1)]
    pub incarnation: u32,
    /// How samples travel.
    #[arg(long, value_enum, default_value_t = TransportKind::Iceoryx2)]
    pub transport: TransportKind,
    /// Directory of the sockets (`--transport sockets`).
    #[arg(long)]
    pub socket_dir: Option<PathBuf>,
    /// CAN egress: write every frame sent and received to this candump-format log.
    #[arg(long)]
    pub can_log: Option<PathBuf>,
    /// `observers` only: consumers of every chain topic (1..=8), as a recorder and consoles
    /// would add them (`microhand bench --consumers`).
    #[arg(long, default_value_t = 1)]
    pub consumers: u32,
}

/// The pseudo-role of [`run_observers`]: not a stage, extra readers of the chain topics.
pub const OBSERVERS: &str = "observers";

/// Most extra consumers per topic (the edges accept [`microhand_types::ipc::MAX_OBSERVERS`]
/// subscribers, three of them the pipeline's own).
pub const MAX_CONSUMERS: u32 = 8;

/// Runs one service process (or, with the local transport, the whole pipeline in one thread).
pub fn run(args: &ServiceArgs) -> anyhow::Result<()> {
    let cfg = Config::load(args.config.as_deref())?;
    let opts = Options {
        latency_dir: args.latency_dir.clone(),
        events: args.events.clone(),
        incarnation: args.incarnation,
        restarted: args.restarted,
    };
    if args.transport == TransportKind::Local {
        if args.role != "all" {
            bail!("--transport local runs every role in one thread: use `microhand service all`");
        }
        return run_local(&cfg, &opts, args);
    }
    if args.role == OBSERVERS {
        return match args.transport {
            TransportKind::Iceoryx2 => run_observers(
                Iceoryx2::new(&cfg.pipeline.service_prefix, OBSERVERS)?,
                &cfg,
                args.consumers,
            ),
            TransportKind::Sockets => {
                let dir = args
                    .socket_dir
                    .as_ref()
                    .context("--transport sockets needs --socket-dir")?;
                run_observers(Sockets::new(dir, OBSERVERS)?, &cfg, args.consumers)
            }
            TransportKind::Local => {
                bail!("observers attach to other processes: not with --transport local")
            }
        };
    }
    let role = Role::parse(&args.role).with_context(|| {
        format!(
            "unknown role {:?} (master, teleop, slave-ik, tendon, can-egress, drive-sim-<bus>, watchdog)",
            args.role
        )
    })?;
    let name = role.name();
    match args.transport {
        TransportKind::Iceoryx2 => {
            let t = Iceoryx2::new(&cfg.pipeline.service_prefix, name.as_str())?;
            dispatch(role, t, &cfg, &opts, args)
        }
        TransportKind::Sockets => {
            let dir = args
                .socket_dir
                .as_ref()
                .context("--transport sockets needs --socket-dir")?;
            let t = Sockets::new(dir, name.as_str())?;
            dispatch(role, t, &cfg, &opts, args)
        }
        TransportKind::Local => bail!("internal: the local transport is handled above"),
    }
}

fn dispatch<T: Transport>(
    role: Role,
    t: T,
    cfg: &Config,
    opts: &Options,
    args: &ServiceArgs,
) -> anyhow::Result<()> {
    use microhand_runtime::run_process;
    match role {
        Role::Master => run_process(MasterService::new(cfg)?, t, cfg, opts),
        Role::Teleop => run_process(TeleopService::new(cfg)?, t, cfg, opts),
        Role::SlaveIk => run_process(
            IkService::new(cfg, FeedbackDecoder::new(cfg)?),
            t,
            cfg,
            opts,
        ),
        Role::Tendon => run_process(TendonService::new(cfg)?, t, cfg, opts),
        Role::CanEgress => {
            for l in microhand_can::busload::check(cfg)? {
                tracing::info!("{l}");
            }
            run_process(EgressService::new(cfg, args.can_log.clone())?, t, cfg, opts)
        }
        Role::DriveSim(b) => run_process(DriveSimService::new(cfg, usize::from(b))?, t, cfg, opts),
        Role::Watchdog => run_process(WatchdogService::new(cfg, args.restarted), t, cfg, opts),
    }
}

/// Every role of the pipeline as tasks of one thread on the in-process transport `t`, in chain
/// order (master, teleop, slave IK, tendon, CAN egress, drive simulators, watchdog).
pub fn local_pipeline<C: Clock + Clone + 'static>(
    cfg: &Config,
    opts: &Options,
    can_log: Option<PathBuf>,
    t: &mut Local,
    clock: &C,
) -> anyhow::Result<Vec<Box<dyn Task>>> {
    let decoder = FeedbackDecoder::new(cfg)?;
    let c = || clock.clone();
    let mut tasks: Vec<Box<dyn Task>> = vec![
        Box::new(Runner::new(MasterService::new(cfg)?, t, cfg, c(), opts)?),
        Box::new(Runner::new(TeleopService::new(cfg)?, t, cfg, c(), opts)?),
        Box::new(Runner::new(
            IkService::new(cfg, decoder),
            t,
            cfg,
            c(),
            opts,
        )?),
        Box::new(Runner::new(TendonService::new(cfg)?, t, cfg, c(), opts)?),
        Box::new(Runner::new(
            EgressService::new(cfg, can_log)?,
            t,
            cfg,
            c(),
            opts,
        )?),
    ];
    if cfg.can.backend == microhand_types::config::CanBackend::Sim {
        for b in 0..cfg.can.bus.len() {
            tasks.push(Box::new(Runner::new(
                DriveSimService::new(cfg, b)?,
                t,
                cfg,
                c(),
                opts,
            )?));
        }
    }
    tasks.push(Box::new(Runner::new(
        WatchdogService::new(cfg, false),
        t,
        cfg,
        c(),
        opts,
    )?));
    Ok(tasks)
}

/// Every role of the pipeline, in one thread, polled in chain order.
fn run_local(cfg: &Config, opts: &Options, args: &ServiceArgs) -> anyhow::Result<()> {
    microhand_runtime::open_events(opts, "all");
    let mut t = Local::new();
    let tasks = local_pipeline(cfg, opts, args.can_log.clone(), &mut t, &Monotonic)?;
    let n = tasks.len();
    let term = process::termination_flag()?;
    process::set_thread_name(Role::Master);
    process::apply_realtime(cfg, Role::Master);
    microhand_runtime::started_event(opts);
    process::announce_ready();
    tracing::info!(
        tasks = n,
        "whole pipeline running in one thread (transport local)"
    );
    let mut exec = Executor::new(tasks, Monotonic, cfg.cycle_ns());
    exec.start();
    exec.run(&term);
    process::log_report();
    microhand_runtime::close_events();
    tracing::info!("pipeline stopped");
    Ok(())
}

/// Drains `n` subscribers of each chain topic (master, target, joints, motors, feedback) every
/// `recorder.poll_period_cycles` at normal priority, without wake-ups (the recorder's pattern, and
/// the console's): what extra consumers cost the producers, on the transport `t`. Over sockets
/// every consumer is one more datagram per sample, as in a socket design. Counts what it read.
fn run_observers<T: Transport>(mut t: T, cfg: &Config, n: u32) -> anyhow::Result<()> {
    use microhand_runtime::{Inlet, Topic};
    use microhand_types::sample::{
        FeedbackSample, JointSample, MasterSample, MotorSample, TargetSample,
    };
    if !(1..=MAX_CONSUMERS).contains(&n) {
        bail!("--consumers must be 1..={MAX_CONSUMERS}, not {n}");
    }
    let mut master = Vec::new();
    let mut target = Vec::new();
    let mut joints = Vec::new();
    let mut motors = Vec::new();
    let mut feedback = Vec::new();
    for _ in 0..n {
        master.push(t.inlet::<MasterSample>(&Topic::of::<MasterSample>(), false)?);
        target.push(t.inlet::<TargetSample>(&Topic::of::<TargetSample>(), false)?);
        joints.push(t.inlet::<JointSample>(&Topic::of::<JointSample>(), false)?);
        motors.push(t.inlet::<MotorSample>(&Topic::of::<MotorSample>(), false)?);
        feedback.push(t.inlet::<FeedbackSample>(&Topic::of::<FeedbackSample>(), false)?);
    }
    fn drain<M: microhand_types::sample::Message, I: Inlet<M>>(v: &mut [I]) -> u64 {
        let mut k = 0;
        for i in v.iter_mut() {
            while i.receive().is_some() {
                k += 1;
            }
        }
        k
    }
    let term = process::termination_flag()?;
    process::announce_ready();
    tracing::info!(consumers = n, transport = t.name(), "observers running");
    let mut got = [0u64; 5];
    // The recorder's polling period: the pattern these consumers stand for.
    let period = std::time::Duration::from_nanos(
        u64::from(cfg.recorder.poll_period_cycles) * cfg.cycle_ns(),
    );
    while !process::terminating(&term) {
        got[0] += drain(&mut master);
        got[1] += drain(&mut target);
        got[2] += drain(&mut joints);
        got[3] += drain(&mut motors);
        got[4] += drain(&mut feedback);
        std::thread::sleep(period);
    }
    tracing::info!(
        master = got[0],
        target = got[1],
        joints = got[2],
        motors = got[3],
        feedback = got[4],
        "observers stopped: samples read"
    );
    Ok(())
}
