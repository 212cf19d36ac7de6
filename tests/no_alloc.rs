//! No stage's step allocates, nor the loop around it: the whole pipeline (master, teleop, slave
//! IK, tendon, CAN egress, seven drive simulators, watchdog) runs on the in-process transport
//! with a fake clock, and a counting global allocator sees no allocation during two seconds of
//! teleoperation (2 000 cycles of every stage, after start-up and engagement).
//!
//! The same run is the determinism check of the pure core: two runs of the same script give the
//! same drive targets, cycle for cycle.

// Integration tests report failures by panicking.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use microhand_runtime::transport::local::Local;
use microhand_runtime::{Executor, FakeClock, Inlet, Options, Topic, Transport};
use microhand_types::config::Config;
use microhand_types::sample::{FeedbackSample, TargetSample, flags};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

/// Counts the allocations of the current thread (tests run in parallel threads).
struct Counting;

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: the caller's contract is passed on unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(Cell::get)
}

const S: u64 = 1_000_000_000;

/// Runs the washer script for `seconds` of fake time; returns the allocations counted between
/// 3 s and the end, the targets the egress sent (per feedback sample), and how many targets were
/// engaged.
fn run(seconds: u64) -> (u64, Vec<[i32; microhand_types::sample::DRIVES]>, usize) {
    let cfg = Config::default_description().unwrap();
    let clock = FakeClock::new(1_000 * S);
    let mut t = Local::new();
    let mut feedback = t
        .inlet::<FeedbackSample>(&Topic::of::<FeedbackSample>(), false)
        .unwrap();
    let mut targets = t
        .inlet::<TargetSample>(&Topic::of::<TargetSample>(), false)
        .unwrap();
    let tasks = microhand::service::local_pipeline(&cfg, &Options::default(), None, &mut t, &clock)
        .unwrap();
    let mut exec = Executor::new(tasks, clock.clone(), cfg.cycle_ns());
    let mut sent = Vec::with_capacity(10_000);
    let mut engaged = 0usize;
    exec.start();
    let t0 = clock.now_ns();
    let mut counted = 0u64;
    let drain = |fb: &mut dyn Inlet<FeedbackSample>,
                 tg: &mut dyn Inlet<TargetSample>,
                 sent: &mut Vec<[i32; microhand_types::sample::DRIVES]>,
                 engaged: &mut usize| {
        while let Some(f) = fb.receive() {
            if f.moving == 1 {
                sent.push(f.sent_counts);
            }
        }
        while let Some(s) = tg.receive() {
            if s.arms[1].flags & flags::ENGAGED != 0 {
                *engaged += 1;
            }
        }
    };
    for ms in 1..=seconds * 1000 {
        if std::env::var_os("NO_ALLOC_TRACE").is_some() && ms % 100 == 0 {
            eprintln!("ms {ms} clock {}", clock.now_ns() - t0);
        }
        let before = allocations();
        exec.run_until(t0 + ms * 1_000_000);
        if ms > 3_000 {
            counted += allocations() - before;
        }
        // Outside the counted window: the test's own bookkeeping may allocate.
        drain(&mut feedback, &mut targets, &mut sent, &mut engaged);
    }
    exec.stop();
    (counted, sent, engaged)
}

use microhand_runtime::Clock;

#[test]
fn no_stage_allocates_in_its_cycle() {
    let (allocs, sent, engaged) = run(5);
    assert!(
        engaged > 1_500,
        "the right arm engaged only {engaged} cycles"
    );
    assert!(
        sent.len() > 3_000,
        "the drives moved in only {} cycles",
        sent.len()
    );
    assert_eq!(allocs, 0, "{allocs} allocations in 2 s of teleoperation");
}

#[test]
fn the_pipeline_is_deterministic() {
    let (_, a, _) = run(4);
    let (_, b, _) = run(4);
    assert!(a.len() > 2_000);
    assert_eq!(a, b, "two runs of the same script sent different targets");
}
