//! `microhand-recorder-synth`: writes a recording of synthetic samples shaped like a full
//! pipeline's (1 kHz, every topic; see `microhand_recorder::synthetic`) and prints what it cost.
//!
//! * as fast as it can (default): measures the writer's CPU time per message and per second of
//!   pipeline data, and the file size per minute;
//! * `--paced`: in real time (cycle k at start + k ms), printing `chunks N messages M` after
//!   every completed chunk (the kill-recovery test SIGKILLs it mid-run).

use anyhow::Context;
use clap::Parser;
use microhand_recorder::synthetic::{PERIOD_NS, Synthetic};
use microhand_recorder::writer::{self, WriterOptions};
use microhand_types::time::{monotonic_ns, sleep_until_ns};
use std::io::Write;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "microhand-recorder-synth",
    about = "Synthetic full-pipeline recording: cost and size of the flight recorder"
)]
struct Args {
    /// The MCAP file to create (must not exist).
    #[arg(long)]
    out: PathBuf,
    /// Seconds of pipeline data (1000 cycles each).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Run in real time and print progress after every chunk.
    #[arg(long)]
    paced: bool,
    /// zstd level of the chunks (1..=19).
    #[arg(long, default_value_t = 3)]
    zstd_level: u32,
    /// Chunk period, ms.
    #[arg(long, default_value_t = 100)]
    chunk_ms: u64,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    anyhow::ensure!(
        args.seconds.is_finite() && args.seconds > 0.0,
        "--seconds must be > 0"
    );
    anyhow::ensure!(
        (1..=19).contains(&args.zstd_level),
        "--zstd-level must be 1..=19"
    );
    let syn = Synthetic::default_pipeline();
    let opts = WriterOptions {
        chunk_duration_ns: args.chunk_ms * 1_000_000,
        zstd_level: args.zstd_level,
        clock_offset_ns: writer::clock_offset_ns(),
        ..WriterOptions::default()
    };
    let (mut producer, handle) = writer::start(&args.out, syn.sources(), &opts, &[])
        .with_context(|| format!("recording {}", args.out.display()))?;
    let cycles = (args.seconds * 1000.0).round() as u64;
    let t0 = monotonic_ns() + PERIOD_NS;
    let mut batch = Vec::with_capacity(64);
    let mut shown = 0;
    let wall0 = std::time::Instant::now();
    let mut out = std::io::stdout();
    for k in 0..cycles {
        let t = t0 + k * PERIOD_NS;
        batch.clear();
        if args.paced {
            sleep_until_ns(t + 200_000);
            syn.cycle(k, t, &mut batch);
            let now = monotonic_ns();
            for (src, s) in batch.drain(..) {
                producer.push(src, now, s)?;
            }
            let p = handle.progress();
            if p.chunks() != shown {
                shown = p.chunks();
                writeln!(out, "chunks {} messages {}", shown, p.messages())?;
                out.flush()?;
            }
        } else {
            syn.cycle(k, t, &mut batch);
            for (src, s) in batch.drain(..) {
                producer.push_wait(src, t + 200_000, s)?;
            }
        }
    }
    let report = handle.finish(producer)?;
    let wall = wall0.elapsed().as_secs_f64();
    let data_s = cycles as f64 / 1000.0;
    println!("{report}");
    println!(
        "data {data_s:.1} s, wall {wall:.2} s; writer CPU {:.2} us/message, {:.1} ms per second of data ({:.1} % of one core); file {:.2} MB/min ({:.0} bytes/message)",
        report.writer_cpu_ns as f64 / 1e3 / report.messages.max(1) as f64,
        report.writer_cpu_ns as f64 / 1e6 / data_s,
        report.writer_cpu_ns as f64 / 1e7 / data_s,
        report.bytes as f64 / 1e6 / (data_s / 60.0),
        report.bytes as f64 / report.messages.max(1) as f64,
    );
    Ok(())
}
