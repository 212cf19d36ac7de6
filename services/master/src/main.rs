//! Master acquisition process: paces the pipeline at the configured cycle on absolute deadlines,
//! reads the configured source, runs [`microhand_master::Acquisition::step`] and publishes.

use anyhow::Context;
use clap::Parser;
use microhand::shell::{self, Latency, ServiceArgs, StatusReporter, Waiter};
use microhand_master::{Acquisition, ArmInput, datagram, replay::Replay, synthetic::Script};
use microhand_types::config::MasterSource;
use microhand_types::ipc::{self, Outlet};
use microhand_types::sample::{ARMS, MasterSample, stage};
use microhand_types::time::{monotonic_ns, sleep_until_ns};

/// Histogram of the master's wake-up lateness (actual wake-up minus the absolute deadline).
const WAKE_LATENESS: &str = "master.wake_lateness";

#[derive(Parser, Debug)]
#[command(about = "MicroHand master acquisition")]
struct Args {
    #[command(flatten)]
    common: ServiceArgs,
}

enum Source {
    Synthetic(Script),
    Replay(Replay),
    Udp {
        socket: std::net::UdpSocket,
        seq: datagram::SequenceCheck,
        last_rx_ns: [u64; ARMS],
        stale_ns: u64,
    },
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let _log = shell::init_logging("master");
    let cfg = args.common.load()?;
    let term = shell::termination_flag()?;
    let ma = &cfg.master_acquisition;
    let mut source = match ma.source {
        MasterSource::Synthetic => Source::Synthetic(
            Script::by_name(&ma.synthetic_script)
                .with_context(|| format!("unknown synthetic script {:?}", ma.synthetic_script))?,
        ),
        MasterSource::Replay => {
            Source::Replay(Replay::load(std::path::Path::new(&ma.replay_file))?)
        }
        MasterSource::Udp => {
            let socket = std::net::UdpSocket::bind(&ma.udp_bind)
                .with_context(|| format!("bind {}", ma.udp_bind))?;
            socket.set_nonblocking(true)?;
            Source::Udp {
                socket,
                seq: datagram::SequenceCheck::default(),
                last_rx_ns: [0; ARMS],
                stale_ns: u64::from(ma.stale_timeout_us) * 1000,
            }
        }
    };
    tracing::info!(source = ?ma.source, script = %ma.synthetic_script, "master acquisition starting");
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, "master")?;
    let outlet = Outlet::<MasterSample>::open(&node, prefix, &ipc::MASTER, None)?;
    let mut status = StatusReporter::new(&node, prefix, "master")?;
    let mut acq = Acquisition::new(&cfg);
    let period = cfg.cycle_ns();
    let t0 = monotonic_ns();
    // Cycle index since boot: above any number a previous (killed) master published.
    acq.start_sequence_after(t0 / period);
    let mut next = t0 + period;
    let mut buf = [0u8; 256];
    let mut last_err = [0u32; ARMS];
    // The master records its cycle period (jitter), how late it woke, and acquisition -> publish.
    let mut lat = Latency::new(&args.common, "master", &[WAKE_LATENESS])?;
    let wake_id = lat.id(WAKE_LATENESS)?;
    let (mut cycles, mut skips) = (0u64, 0u64);
    // Poll window: the CPU goes to the polling teleop right after the publish.
    let mut hand = Waiter::new(&cfg, stage::MASTER);
    shell::apply_realtime_chain(&cfg, stage::MASTER);
    shell::announce_ready();
    lat.start();
    while !shell::terminating(&term) {
        hand.restore_priority();
        sleep_until_ns(next);
        let now = monotonic_ns();
        lat.rec.record_cycle(now);
        lat.rec.record_interval(wake_id, next, now);
        let t_s = (now - t0) as f64 * 1e-9;
        let mut inputs = [ArmInput::NoNews; ARMS];
        match &mut source {
            Source::Synthetic(s) => {
                for (arm, input) in inputs.iter_mut().enumerate() {
                    *input = ArmInput::Reading(s.sample(arm, t_s));
                }
            }
            Source::Replay(r) => {
                for (arm, input) in inputs.iter_mut().enumerate() {
                    *input = match r.reading(arm, t_s) {
                        Some(x) => ArmInput::Reading(x),
                        None => ArmInput::Stale,
                    };
                }
            }
            Source::Udp {
                socket,
                seq,
                last_rx_ns,
                stale_ns,
            } => {
                while let Ok((n, from)) = socket.recv_from(&mut buf) {
                    match datagram::decode(&buf[..n]).and_then(|d| seq.accept(&d).map(|_| d)) {
                        Ok(d) => {
                            last_rx_ns[d.arm] = now;
                            inputs[d.arm] = ArmInput::Reading(microhand_master::Reading {
                                q_rad: d.q_rad,
                                grip_rad: d.grip_rad,
                                clutch: d.clutch,
                            });
                        }
                        Err(e) => {
                            tracing::warn!(%from, error = %e, "master datagram rejected; arm holds");
                            // Which arm is unknown for a malformed datagram: hold both.
                            for i in inputs.iter_mut() {
                                *i = ArmInput::Rejected(e.code());
                            }
                        }
                    }
                }
                for arm in 0..ARMS {
                    if matches!(inputs[arm], ArmInput::NoNews)
                        && now.saturating_sub(last_rx_ns[arm]) > *stale_ns
                    {
                        inputs[arm] = ArmInput::Stale;
                    }
                }
            }
        }
        let mut sample = acq.step(&inputs, now);
        // t_stage_ns[MASTER] is the publish time (acquisition is t_acquire_ns).
        sample.header = sample.header.stamped(stage::MASTER, monotonic_ns());
        if let Err(e) = outlet.publish(sample) {
            tracing::error!(error = %e, "publish failed");
        }
        hand.hand_over_and_notify(&outlet);
        cycles += 1;
        lat.rec.record_interval(
            lat.ids.acquire_to_master,
            sample.header.t_acquire_ns,
            sample.header.t_stage_ns[stage::MASTER],
        );
        for arm in 0..ARMS {
            let e = sample.arms[arm].error;
            if e != last_err[arm] {
                if e != 0 {
                    tracing::warn!(
                        arm,
                        code = e,
                        what = microhand_master::describe(e),
                        "master input rejected: arm holds"
                    );
                } else {
                    tracing::info!(arm, "master input valid again");
                }
                last_err[arm] = e;
            }
        }
        status.cycle(now, acq.rejected());
        next += period;
        if now > next + 10 * period {
            // Far behind (host stall): skip the lost cycles instead of bursting.
            next = now + period;
            skips += 1;
        }
    }
    lat.finish(&[("master.cycles", cycles), ("master.skips", skips)]);
    tracing::info!("master acquisition stopped");
    Ok(())
}
