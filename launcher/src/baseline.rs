//! `microhand-uds-stage`: the socket baseline of `microhand bench`.
//!
//! The same five stages as the iceoryx2 pipeline (master, teleop, slave IK, tendon, CAN egress),
//! one process each, running the same pure step functions
//! ([`microhand_master::Acquisition`], [`microhand_teleop::Teleop`],
//! [`microhand_slave_ik::stage::IkStage`], [`microhand_tendon::stage::TendonStage`],
//! [`microhand_can::Egress`]), chained over Unix datagram sockets with a **blocking** `recv` (the
//! classic design the iceoryx2 pipeline is compared with). The differences, all in the
//! baseline's favour: no watchdog (a constant "motion permitted" safety sample), no drive
//! simulator processes (the drives are simulated in the egress process, after the cycle's
//! timestamp), no status topics. The CAN write is one datagram per bus on that bus's socket
//! (`bus<k>.sock`, read back by the in-process drives), as the iceoryx2 egress publishes one
//! batch per bus: both end-to-end figures end when the last bus's frames are written. The
//! egress sends the drive feedback back to teleop and slave IK (one datagram each, after the
//! timestamp), as the iceoryx2 egress publishes it, so that both engage and seed the same way.
//!
//! Each stage binds `<socket-dir>/<role>.sock` (and `<role>.fb.sock` for the feedback of teleop
//! and slave IK) and sends to the next one's; the launcher starts them downstream first. A sample
//! is its `#[repr(C)]` bytes (the sample types have no implicit padding: see their size asserts
//! in `shared-types/src/sample.rs`); a datagram of another size is dropped and counted.
//! Latency is recorded exactly as in the iceoryx2 services (same histogram names, same
//! timestamps: publish time = just before `send`), and written to `--latency-dir` at exit.
//! Scheduling is the same as the iceoryx2 chain: [`shell::apply_realtime_chain`]
//! (`pipeline.chain_cpus`, `pipeline.realtime_priority`, `pipeline.chain_priority_step`,
//! `pipeline.lock_memory`).

use anyhow::Context;
use clap::{Parser, ValueEnum};
use iceoryx2::prelude::ZeroCopySend;
use microhand::shell::{self, EGRESS_STEP, EGRESS_TX, EgressTally, Latency, ServiceArgs};
use microhand_can::{Egress, EgressInput, FrameList, Permit};
use microhand_drive_sim::Bus;
use microhand_master::{Acquisition, ArmInput, synthetic::Script};
use microhand_slave_ik::kinematics::SlaveKinematics;
use microhand_slave_ik::stage::IkStage;
use microhand_teleop::Teleop;
use microhand_tendon::stage::{FeedbackDecoder, TendonStage};
use microhand_types::config::Config;
use microhand_types::sample::{
    ARMS, CanBatch, DRIVES_PER_ARM, FeedbackSample, JointSample, MasterSample, MotorSample, Pose,
    SafetySample, TargetSample, stage,
};
use microhand_types::time::{monotonic_ns, sleep_until_ns};
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// The stage a process runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Role {
    Master,
    Teleop,
    SlaveIk,
    Tendon,
    CanEgress,
}

impl Role {
    /// Index in [`stage`] (master = 0 .. CAN egress = 4).
    fn stage(self) -> usize {
        match self {
            Role::Master => stage::MASTER,
            Role::Teleop => stage::TELEOP,
            Role::SlaveIk => stage::SLAVE_IK,
            Role::Tendon => stage::TENDON,
            Role::CanEgress => stage::EGRESS,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Role::Master => "master",
            Role::Teleop => "teleop",
            Role::SlaveIk => "slave-ik",
            Role::Tendon => "tendon",
            Role::CanEgress => "can-egress",
        }
    }
}

#[derive(Parser, Debug)]
#[command(about = "MicroHand socket baseline stage (microhand bench)")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
    /// Which stage.
    #[arg(long, value_enum)]
    role: Role,
    /// Directory of the stages' sockets.
    #[arg(long)]
    socket_dir: PathBuf,
}

/// The bytes of a sample (plain `#[repr(C)]` data without implicit padding).
fn bytes_of<T: ZeroCopySend + Copy>(v: &T) -> &[u8] {
    // SAFETY: `v` is a valid, initialised `T` of `size_of::<T>()` bytes; the sample types are
    // `#[repr(C)]` without implicit padding (explicit `_pad` fields, size asserts), so every byte
    // is initialised.
    unsafe { core::slice::from_raw_parts((v as *const T).cast::<u8>(), core::mem::size_of::<T>()) }
}

/// A sample from its bytes, if the length is right.
fn from_bytes<T: ZeroCopySend + Copy>(b: &[u8]) -> Option<T> {
    if b.len() != core::mem::size_of::<T>() {
        return None;
    }
    // SAFETY: the length is that of `T`; the sample types consist of integers and floats only,
    // for which every bit pattern is valid; `read_unaligned` needs no alignment.
    Some(unsafe { core::ptr::read_unaligned(b.as_ptr().cast::<T>()) })
}

fn socket_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.sock"))
}

/// Binds the input socket `name` (blocking `recv` with `timeout`, so the loop sees SIGTERM: a
/// `recv` with a timeout is not restarted after a signal).
fn bind(dir: &Path, name: &str, timeout: Duration) -> anyhow::Result<UnixDatagram> {
    let path = socket_path(dir, name);
    let _ = std::fs::remove_file(&path);
    let s = UnixDatagram::bind(&path).with_context(|| format!("bind {}", path.display()))?;
    s.set_read_timeout(Some(timeout))?;
    Ok(s)
}

/// A non-blocking sender connected to the input socket `name` (a full or dead receiver drops
/// the sample instead of blocking the sender).
fn connect(dir: &Path, name: &str) -> anyhow::Result<UnixDatagram> {
    let path = socket_path(dir, name);
    let s = UnixDatagram::unbound()?;
    s.connect(&path).with_context(|| {
        format!(
            "connect {} (start the downstream stage first)",
            path.display()
        )
    })?;
    s.set_nonblocking(true)?;
    Ok(s)
}

/// One datagram if one is queued (`MSG_DONTWAIT` on a blocking socket).
fn recv_dontwait(s: &UnixDatagram, buf: &mut [u8]) -> Option<usize> {
    use std::os::fd::AsRawFd;
    // SAFETY: a valid descriptor and a writable buffer of the given length.
    let n = unsafe {
        libc::recv(
            s.as_raw_fd(),
            buf.as_mut_ptr().cast(),
            buf.len(),
            libc::MSG_DONTWAIT,
        )
    };
    usize::try_from(n).ok()
}

/// The newest sample queued on a non-blocking socket.
fn latest<T: ZeroCopySend + Copy>(s: &UnixDatagram, buf: &mut [u8]) -> Option<T> {
    let mut last = None;
    while let Ok(n) = s.recv(buf) {
        if let Some(v) = from_bytes::<T>(&buf[..n]) {
            last = Some(v);
        }
    }
    last
}

/// Per-stage counters.
#[derive(Default)]
struct Counts {
    gaps: u64,
    bad: u64,
    last_seq: u64,
}

impl Counts {
    /// False for an out-of-order sample (dropped).
    fn accept(&mut self, seq: u64) -> bool {
        if seq <= self.last_seq {
            return false;
        }
        if self.last_seq != 0 {
            self.gaps += seq - self.last_seq - 1;
        }
        self.last_seq = seq;
        true
    }
}

/// The constant safety state of the baseline: motion permitted (there is no watchdog).
fn permit() -> SafetySample {
    SafetySample {
        motion_permitted: 1,
        ..SafetySample::default()
    }
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let role = args.role;
    let _log = shell::init_logging(role.name());
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    std::fs::create_dir_all(&args.socket_dir)?;
    let extra: &[&str] = match role {
        Role::Master => &[WAKE_LATENESS],
        Role::CanEgress => &[EGRESS_STEP, EGRESS_TX],
        _ => &[],
    };
    let mut lat = Latency::new(&args.common, role.name(), extra)?;
    let r = match role {
        Role::Master => master(&cfg, &args.socket_dir, &term, &mut lat),
        Role::Teleop => teleop(&cfg, &args.socket_dir, &term, &mut lat),
        Role::SlaveIk => slave_ik(&cfg, &args.socket_dir, &term, &mut lat),
        Role::Tendon => tendon(&cfg, &args.socket_dir, &term, &mut lat),
        Role::CanEgress => egress(&cfg, &args.socket_dir, &term, &mut lat),
    };
    let _ = std::fs::remove_file(socket_path(&args.socket_dir, role.name()));
    tracing::info!(role = role.name(), "socket baseline stage stopped");
    r
}

/// Histogram of the master's wake-up lateness (as in the iceoryx2 master).
const WAKE_LATENESS: &str = "master.wake_lateness";
/// Receive timeout of the stages (only bounds how late SIGTERM is seen when idle).
const IDLE_TIMEOUT: Duration = Duration::from_millis(100);

fn ready(cfg: &Config, role: Role, lat: &mut Latency) {
    shell::apply_realtime_chain(cfg, role.stage());
    shell::announce_ready();
    lat.start();
}

fn master(cfg: &Config, dir: &Path, term: &AtomicBool, lat: &mut Latency) -> anyhow::Result<()> {
    let ma = &cfg.master_acquisition;
    let script = Script::by_name(&ma.synthetic_script)
        .with_context(|| format!("unknown synthetic script {:?}", ma.synthetic_script))?;
    let out = connect(dir, Role::Teleop.name())?;
    let mut acq = Acquisition::new(cfg);
    let wake_id = lat.id(WAKE_LATENESS)?;
    let period = cfg.cycle_ns();
    let (mut cycles, mut skips, mut dropped) = (0u64, 0u64, 0u64);
    ready(cfg, Role::Master, lat);
    let t0 = monotonic_ns();
    let mut next = t0 + period;
    while !shell::terminating(term) {
        sleep_until_ns(next);
        let now = monotonic_ns();
        lat.rec.record_cycle(now);
        lat.rec.record_interval(wake_id, next, now);
        let t_s = (now - t0) as f64 * 1e-9;
        let mut inputs = [ArmInput::NoNews; ARMS];
        for (arm, input) in inputs.iter_mut().enumerate() {
            *input = ArmInput::Reading(script.sample(arm, t_s));
        }
        let mut sample = acq.step(&inputs, now);
        sample.header = sample.header.stamped(stage::MASTER, monotonic_ns());
        if out.send(bytes_of(&sample)).is_err() {
            dropped += 1;
        }
        cycles += 1;
        lat.rec.record_interval(
            lat.ids.acquire_to_master,
            sample.header.t_acquire_ns,
            sample.header.t_stage_ns[stage::MASTER],
        );
        next += period;
        if now > next + 10 * period {
            next = now + period;
            skips += 1;
        }
    }
    lat.finish(&[
        ("master.cycles", cycles),
        ("master.skips", skips),
        ("send_dropped.master", dropped),
    ]);
    Ok(())
}

fn teleop(cfg: &Config, dir: &Path, term: &AtomicBool, lat: &mut Latency) -> anyhow::Result<()> {
    let mut teleop = Teleop::new(cfg)?;
    let decoder = FeedbackDecoder::new(cfg)?;
    let kin = SlaveKinematics::new(&cfg.slave, &cfg.limits);
    let input = bind(dir, Role::Teleop.name(), IDLE_TIMEOUT)?;
    let fb_in = bind(dir, "teleop.fb", IDLE_TIMEOUT)?;
    fb_in.set_nonblocking(true)?;
    let out = connect(dir, Role::SlaveIk.name())?;
    let hop = lat.ids.hops[stage::TELEOP - 1];
    let safety = permit();
    let mut c = Counts::default();
    let mut buf = [0u8; 1024];
    let mut fb_buf = [0u8; 1024];
    ready(cfg, Role::Teleop, lat);
    while !shell::terminating(term) {
        let Ok(n) = input.recv(&mut buf) else {
            continue;
        };
        let Some(m) = from_bytes::<MasterSample>(&buf[..n]) else {
            c.bad += 1;
            continue;
        };
        if !c.accept(m.header.seq) {
            continue;
        }
        let (mut t, _) = teleop.step(&m, Some(&safety), monotonic_ns());
        t.header = t.header.stamped(stage::TELEOP, monotonic_ns());
        let _ = out.send(bytes_of::<TargetSample>(&t));
        let h = &t.header;
        lat.rec.record_interval(
            hop,
            h.t_stage_ns[stage::MASTER],
            h.t_stage_ns[stage::TELEOP],
        );
        // The drive feedback is taken after the output is sent (off the cycle's path; it
        // serves the next cycle): the best a blocking design can do.
        if let Some(fb) = latest::<FeedbackSample>(&fb_in, &mut fb_buf) {
            if fb.drives.iter().all(|d| d.fresh == 1) {
                for arm in 0..ARMS {
                    let mut counts = [0i32; DRIVES_PER_ARM];
                    for (k, d) in fb.drives[arm * DRIVES_PER_ARM..(arm + 1) * DRIVES_PER_ARM]
                        .iter()
                        .enumerate()
                    {
                        counts[k] = d.actual_counts;
                    }
                    if let Some((q, grip)) = decoder.joints(&counts) {
                        let g = kin.fk(&q);
                        teleop.observe_slave(arm, &Pose::from_parts(&g.r, &g.p), grip);
                    }
                }
            }
        }
    }
    lat.finish(&[("gaps.teleop", c.gaps), ("bad.teleop", c.bad)]);
    let _ = std::fs::remove_file(socket_path(dir, "teleop.fb"));
    Ok(())
}

fn slave_ik(cfg: &Config, dir: &Path, term: &AtomicBool, lat: &mut Latency) -> anyhow::Result<()> {
    let mut stage_ik = IkStage::new(cfg);
    let decoder = FeedbackDecoder::new(cfg)?;
    let input = bind(dir, Role::SlaveIk.name(), IDLE_TIMEOUT)?;
    let fb_in = bind(dir, "slave-ik.fb", IDLE_TIMEOUT)?;
    fb_in.set_nonblocking(true)?;
    let out = connect(dir, Role::Tendon.name())?;
    let hop = lat.ids.hops[stage::SLAVE_IK - 1];
    let mut c = Counts::default();
    let mut buf = [0u8; 1024];
    let mut fb_buf = [0u8; 1024];
    ready(cfg, Role::SlaveIk, lat);
    while !shell::terminating(term) {
        let Ok(n) = input.recv(&mut buf) else {
            continue;
        };
        let Some(t) = from_bytes::<TargetSample>(&buf[..n]) else {
            c.bad += 1;
            continue;
        };
        if !c.accept(t.header.seq) {
            continue;
        }
        let mut j = stage_ik.step(&t, monotonic_ns());
        j.header = j.header.stamped(stage::SLAVE_IK, monotonic_ns());
        let _ = out.send(bytes_of::<JointSample>(&j));
        let h = &j.header;
        lat.rec.record_interval(
            hop,
            h.t_stage_ns[stage::TELEOP],
            h.t_stage_ns[stage::SLAVE_IK],
        );
        // The drive feedback is taken after the output is sent (off the cycle's path; it
        // serves the next cycle): the best a blocking design can do.
        if let Some(fb) = latest::<FeedbackSample>(&fb_in, &mut fb_buf) {
            // Permitted throughout (no watchdog): seed once, as the iceoryx2 stage does.
            for arm in 0..ARMS {
                if !stage_ik.is_seeded(arm) && fb.drives.iter().all(|d| d.fresh == 1) {
                    let mut counts = [0i32; DRIVES_PER_ARM];
                    for (k, d) in fb.drives[arm * DRIVES_PER_ARM..(arm + 1) * DRIVES_PER_ARM]
                        .iter()
                        .enumerate()
                    {
                        counts[k] = d.actual_counts;
                    }
                    if let Some((q, grip)) = decoder.joints(&counts) {
                        stage_ik.seed(arm, q, grip);
                    }
                }
            }
        }
    }
    lat.finish(&[("gaps.slave-ik", c.gaps), ("bad.slave-ik", c.bad)]);
    let _ = std::fs::remove_file(socket_path(dir, "slave-ik.fb"));
    Ok(())
}

fn tendon(cfg: &Config, dir: &Path, term: &AtomicBool, lat: &mut Latency) -> anyhow::Result<()> {
    let mut stage_t = TendonStage::new(cfg)?;
    let input = bind(dir, Role::Tendon.name(), IDLE_TIMEOUT)?;
    let out = connect(dir, Role::CanEgress.name())?;
    let hop = lat.ids.hops[stage::TENDON - 1];
    let mut c = Counts::default();
    let mut buf = [0u8; 1024];
    ready(cfg, Role::Tendon, lat);
    while !shell::terminating(term) {
        let Ok(n) = input.recv(&mut buf) else {
            continue;
        };
        let Some(j) = from_bytes::<JointSample>(&buf[..n]) else {
            c.bad += 1;
            continue;
        };
        if !c.accept(j.header.seq) {
            continue;
        }
        let mut m = stage_t.step(&j, monotonic_ns());
        m.header = m.header.stamped(stage::TENDON, monotonic_ns());
        let _ = out.send(bytes_of::<MotorSample>(&m));
        let h = &m.header;
        lat.rec.record_interval(
            hop,
            h.t_stage_ns[stage::SLAVE_IK],
            h.t_stage_ns[stage::TENDON],
        );
    }
    lat.finish(&[("gaps.tendon", c.gaps), ("bad.tendon", c.bad)]);
    Ok(())
}

fn egress(cfg: &Config, dir: &Path, term: &AtomicBool, lat: &mut Latency) -> anyhow::Result<()> {
    let period = cfg.cycle_ns();
    // Blocking recv for the command, at most 1.5 cycles (SO_RCVTIMEO: the kernel rounds it up
    // to its tick; only matters when a command is missing, which a clean run never has).
    let input = bind(
        dir,
        Role::CanEgress.name(),
        Duration::from_nanos(period + period / 2),
    )?;
    let fb_out = UnixDatagram::unbound()?;
    fb_out.set_nonblocking(true)?;
    let fb_paths = [
        socket_path(dir, "teleop.fb"),
        socket_path(dir, "slave-ik.fb"),
    ];
    let mut egress = Egress::new(cfg)?;
    let buses = cfg.can.bus.len();
    let mut sims = Vec::with_capacity(buses);
    for b in 0..buses {
        sims.push(Bus::from_config(cfg, b, &[])?);
    }
    let mut rx_lists: Vec<FrameList> = (0..buses).map(|_| FrameList::new()).collect();
    // The CAN write: each bus's frames as one datagram on that bus's socket (as the iceoryx2
    // egress publishes one batch per bus, and a SocketCAN egress writes each bus's frames);
    // the simulated drives below read them back.
    let mut bus_in = Vec::with_capacity(buses);
    let mut bus_out = Vec::with_capacity(buses);
    for b in 0..buses {
        let name = format!("bus{b}");
        bus_in.push(bind(dir, &name, Duration::from_millis(1))?);
        let out = connect(dir, &name)?;
        bus_out.push(out);
    }
    let mut bus_buf = vec![0u8; core::mem::size_of::<CanBatch>()];
    let step_id = lat.id(EGRESS_STEP)?;
    let tx_id = lat.id(EGRESS_TX)?;
    let mut tally = EgressTally::default();
    let mut bad = 0u64;
    let mut buf = [0u8; 1024];
    let mut stopping_cycles = 0u32;
    ready(cfg, Role::CanEgress, lat);
    loop {
        if shell::terminating(term) {
            stopping_cycles += 1;
        }
        let mut command = None;
        if stopping_cycles == 0 {
            if let Ok(n) = input.recv(&mut buf) {
                match from_bytes::<MotorSample>(&buf[..n]) {
                    Some(m) => command = Some(m),
                    None => bad += 1,
                }
                // As the iceoryx2 egress: after a late burst, only the newest command is sent.
                while let Some(n) = recv_dontwait(&input, &mut buf) {
                    match from_bytes::<MotorSample>(&buf[..n]) {
                        Some(m) => {
                            if command.is_some() {
                                tally.coalesced();
                            }
                            command = Some(m);
                        }
                        None => bad += 1,
                    }
                }
            } else if shell::terminating(term) {
                continue;
            }
        }
        let now = monotonic_ns();
        let permit = Some(Permit {
            motion_permitted: stopping_cycles == 0,
            age_cycles: 0,
        });
        let input_step = EgressInput {
            command,
            command_rx_ns: now,
            permit,
            rx: &rx_lists,
        };
        let out = egress.step(&input_step, now);
        let t_stepped = monotonic_ns();
        for (b, (sock, frames)) in bus_out.iter().zip(out.tx_lists()).enumerate() {
            // A failed write shows as a missing batch below (counted in `bad`).
            let _ = sock.send(bytes_of(&frames.to_batch(out.feedback.header, b as u32)));
        }
        let t_sent = monotonic_ns();
        lat.rec.record_interval(step_id, now, t_stepped);
        lat.rec.record_interval(tx_id, t_stepped, t_sent);
        let mut fb = out.feedback;
        fb.header = fb.header.stamped(stage::EGRESS, t_sent);
        for p in &fb_paths {
            let _ = fb_out.send_to(bytes_of(&fb), p);
        }
        for (b, sim) in sims.iter_mut().enumerate() {
            rx_lists[b].clear();
            let frames = match recv_dontwait(&bus_in[b], &mut bus_buf)
                .and_then(|n| from_bytes::<CanBatch>(&bus_buf[..n]))
            {
                Some(batch) => FrameList::from_batch(&batch).0,
                None => {
                    bad += 1;
                    FrameList::new()
                }
            };
            sim.step(frames.as_slice(), monotonic_ns(), &mut rx_lists[b]);
        }
        tally.step(
            lat,
            command.as_ref().map(|c| c.header.seq),
            &fb.header,
            t_sent,
            period,
            stopping_cycles > 0,
        );
        if stopping_cycles >= 3 {
            break;
        }
    }
    let mut counters = tally.counters().to_vec();
    counters.extend([
        ("egress.steps", egress.counters().cycles),
        ("bad.can-egress", bad),
    ]);
    lat.finish(&counters);
    Ok(())
}
