use super::*;
use microhand_can::canopen::{EMCY_HEARTBEAT, heartbeat_id, nmt, rpdo1_id, sync, tpdo1_id};
use microhand_can::cia402::{
    CW_ENABLE_OPERATION, CW_FAULT_RESET, CW_HALT, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON,
    SW_TARGET_REACHED,
};

const CYCLE: u64 = 1_000_000;

fn cfg() -> Config {
    Config::default_description().unwrap()
}

struct H {
    d: DriveSim,
    now: u64,
}

impl H {
    fn new(initial: i32) -> Self {
        let c = cfg();
        let d = DriveSim::new(
            1,
            &c.drive_sim,
            c.drivetrain.encoder_counts_per_rev,
            initial,
            c.cycle_ns(),
        )
        .unwrap();
        Self { d, now: 0 }
    }

    /// One millisecond with these frames on the bus.
    fn run(&mut self, rx: &[CanFrame]) -> FrameList {
        self.now += CYCLE;
        let mut tx = FrameList::new();
        self.d.step(rx, self.now, &mut tx);
        tx
    }

    /// RPDO (cw, target) + SYNC; returns the TPDO and every other frame.
    fn cycle(&mut self, cw: u16, target: i32) -> (Tpdo1, FrameList) {
        let r = Rpdo1 {
            controlword: cw,
            target,
        }
        .encode(1);
        let tx = self.run(&[r, sync()]);
        let mut other = FrameList::new();
        let mut tpdo = None;
        for f in &tx {
            match Tpdo1::decode(f) {
                Ok((1, t)) => tpdo = Some(t),
                _ => other.push(*f).unwrap(),
            }
        }
        (tpdo.unwrap(), other)
    }

    fn operational(initial: i32) -> Self {
        let mut h = Self::new(initial);
        h.run(&[]);
        h.run(&[nmt(NmtCommand::Start, 0)]);
        h
    }

    fn enabled(initial: i32) -> Self {
        let mut h = Self::operational(initial);
        h.cycle(CW_SHUTDOWN, initial);
        h.cycle(CW_SWITCH_ON, initial);
        let (t, _) = h.cycle(CW_ENABLE_OPERATION, initial);
        assert_eq!(t.statusword, 0x0237);
        h
    }
}

#[test]
fn boots_and_obeys_nmt() {
    let mut h = H::new(17);
    let tx = h.run(&[]);
    assert_eq!(tx.as_slice(), &[canopen::heartbeat(1, NmtState::BootUp)]);
    assert_eq!(tx.as_slice()[0].id(), 0x701);
    assert_eq!(h.d.nmt_state(), NmtState::PreOperational);
    assert_eq!(h.d.state(), State402::SwitchOnDisabled);
    // Pre-operational: no PDO either way.
    let r = Rpdo1 {
        controlword: CW_SHUTDOWN,
        target: 0,
    }
    .encode(1);
    assert!(h.run(&[r, sync()]).is_empty());
    assert_eq!(h.d.counters().rpdo_not_operational, 1);
    assert_eq!(h.d.state(), State402::SwitchOnDisabled);
    // NMT start addressed to another node: ignored; to us: Operational.
    h.run(&[nmt(NmtCommand::Start, 2)]);
    assert_eq!(h.d.nmt_state(), NmtState::PreOperational);
    h.run(&[nmt(NmtCommand::Start, 1)]);
    assert_eq!(h.d.nmt_state(), NmtState::Operational);
    let tx = h.run(&[sync()]);
    assert_eq!(
        Tpdo1::decode(&tx.as_slice()[0]),
        Ok((
            1,
            Tpdo1 {
                statusword: 0x0240,
                actual: 17
            }
        ))
    );
    // Reset node: boot-up again, Pre-operational.
    let tx = h.run(&[nmt(NmtCommand::ResetNode, 0)]);
    assert_eq!(tx.as_slice(), &[canopen::heartbeat(1, NmtState::BootUp)]);
    assert_eq!(h.d.nmt_state(), NmtState::PreOperational);
}

#[test]
fn enable_sequence_via_controlwords() {
    let mut h = H::operational(500);
    let (t, _) = h.cycle(0x0000, 500);
    assert_eq!(t.statusword, 0x0240);
    // Switch on before shutdown: not a transition from Switch on disabled.
    let (t, _) = h.cycle(CW_SWITCH_ON, 500);
    assert_eq!(t.statusword, 0x0240);
    let (t, _) = h.cycle(CW_SHUTDOWN, 500);
    assert_eq!(
        (t.statusword, State402::from_statusword(t.statusword)),
        (0x0231, Some(State402::ReadyToSwitchOn))
    );
    let (t, _) = h.cycle(CW_SWITCH_ON, 500);
    assert_eq!(t.statusword, 0x0233);
    let (t, _) = h.cycle(CW_ENABLE_OPERATION, 500);
    assert_eq!(t.statusword, 0x0237);
    assert_eq!(t.actual, 500);
    // Disable operation, then 3 + 4 straight from Ready to switch on.
    let (t, _) = h.cycle(CW_SHUTDOWN, 500);
    assert_eq!(t.statusword, 0x0231);
    let (t, _) = h.cycle(CW_ENABLE_OPERATION, 500);
    assert_eq!(t.statusword, 0x0237);
    let (t, _) = h.cycle(0x0000, 500);
    assert_eq!(t.statusword, 0x0240);
}

/// CSP ramp: the target accelerates at 1 count/cycle² (≈ 3 070 rad/s²) to 40 counts/cycle
/// (≈ 123 rad/s of the motor, 7 300 rpm) and cruises for 500 cycles. Bound, at every TPDO:
/// |actual − target| ≤ 3 counts while accelerating (no acceleration feed-forward: the loop needs
/// e = (J a + c + b ω) / kp ≈ 2.6 counts) and ≤ 1 count at cruise (friction / kp ≈ 0.2 counts plus
/// encoder quantisation); within 1 count after the ramp stops.
#[test]
fn csp_follows_a_ramp_with_bounded_error() {
    let mut h = H::enabled(0);
    let mut target = 0i32;
    let mut speed = 0i32;
    let mut max_err = 0i32;
    let mut cruise_err = 0i32;
    for k in 0..600 {
        speed = (speed + 1).min(40);
        target += speed;
        let (t, _) = h.cycle(CW_ENABLE_OPERATION, target);
        assert_eq!(t.statusword, 0x0237);
        let err = (t.actual - target).abs();
        max_err = max_err.max(err);
        if k > 100 {
            cruise_err = cruise_err.max(err);
        }
    }
    assert!(max_err <= 3, "max tracking error {max_err} counts");
    assert!(cruise_err <= 1, "cruise tracking error {cruise_err} counts");
    for _ in 0..100 {
        h.cycle(CW_ENABLE_OPERATION, target);
    }
    let (t, _) = h.cycle(CW_ENABLE_OPERATION, target);
    assert!(
        (t.actual - target).abs() <= 1,
        "settled at {} for {target}",
        t.actual
    );
    assert!(h.d.motor().torque_n_m.abs() <= cfg().drive_sim.torque_limit_n_m);
}

#[test]
fn sync_loss_faults_with_emcy_latched_until_fault_reset() {
    let mut h = H::enabled(100);
    h.cycle(CW_ENABLE_OPERATION, 100);
    // No SYNC: faults after sync_timeout_cycles (on the next step without SYNC).
    let n = cfg().drive_sim.sync_timeout_cycles;
    let mut emcy = None;
    for k in 1..=n + 1 {
        let tx = h.run(&[]);
        if let Some(f) = tx.iter().find(|f| f.id() == 0x081) {
            emcy = Some((k, *f));
        }
    }
    let (k, f) = emcy.unwrap();
    assert_eq!(k, n + 1);
    assert_eq!(f.data(), &[0x30, 0x81, 0x11, 0, 0, 0, 0, 0]);
    assert_eq!(Emcy::decode(&f).unwrap().1.error_code, EMCY_HEARTBEAT);
    assert_eq!(h.d.state(), State402::Fault);
    assert_eq!(h.d.counters().sync_timeouts, 1);
    // SYNC back: TPDOs report Fault; no controlword but a reset edge leaves it.
    for cw in [CW_ENABLE_OPERATION, CW_SHUTDOWN, 0x0000, CW_QUICK_STOP] {
        let (t, other) = h.cycle(cw, 100);
        assert_eq!(t.statusword, 0x0208, "cw {cw:#x}");
        assert!(other.is_empty(), "one EMCY only");
    }
    let (t, other) = h.cycle(CW_FAULT_RESET, 100);
    assert_eq!(t.statusword, 0x0240);
    assert_eq!(
        other.as_slice(),
        &[Emcy::default().encode(1)],
        "EMCY error reset"
    );
    // Holding 0x80 is no new edge; then the normal walk.
    let (t, _) = h.cycle(CW_FAULT_RESET, 100);
    assert_eq!(t.statusword, 0x0240);
    h.cycle(CW_SHUTDOWN, 100);
    h.cycle(CW_SWITCH_ON, 100);
    let (t, _) = h.cycle(CW_ENABLE_OPERATION, 100);
    assert_eq!(t.statusword, 0x0237);
    // A second fault needs a new edge: 0x80 low in between (it was, in the walk).
    for _ in 0..=n {
        h.run(&[]);
    }
    assert_eq!(h.d.state(), State402::Fault);
}

#[test]
fn no_sync_watchdog_before_the_first_sync() {
    let mut h = H::operational(0);
    for _ in 0..50 {
        h.run(&[]);
    }
    assert_eq!(h.d.state(), State402::SwitchOnDisabled);
}

#[test]
fn quick_stop_brakes_then_switch_on_disabled() {
    let mut h = H::enabled(0);
    let mut target = 0;
    for k in 0..80 {
        target += (k + 1).min(40);
        h.cycle(CW_ENABLE_OPERATION, target);
    }
    let speed = h.d.motor().vel_rad_s;
    assert!(speed > 100.0, "{speed}");
    let (t1, _) = h.cycle(CW_QUICK_STOP, target + 40);
    assert_eq!(t1.statusword, 0x0217, "Quick stop active while braking");
    let mut sw = vec![t1.statusword];
    let mut last = t1.actual;
    for _ in 0..5 {
        let (t, _) = h.cycle(CW_QUICK_STOP, target + 40);
        sw.push(t.statusword);
        last = t.actual;
    }
    assert_eq!(sw.last(), Some(&0x0240), "{sw:x?}");
    assert!(h.d.motor().stopped());
    // Braked at the torque limit from ~123 rad/s: ~1.5 ms, about 30 counts past the QS point.
    let (t, _) = h.cycle(CW_QUICK_STOP, target + 40);
    assert_eq!(
        t.actual, last,
        "stays where it stopped, no snap to the target"
    );
    assert!((last - target).abs() < 60, "{last} vs {target}");
}

/// Halt (0x605D = 2): from cruise speed the axis brakes on the quick-stop ramp and holds where
/// it stopped, in Operation enabled, ignoring targets; bit 10 says "stopped". Clearing Halt
/// resumes CSP at the RPDO's target without a torque spike beyond the limit.
#[test]
fn halt_decelerates_holds_and_stays_enabled() {
    let mut h = H::enabled(0);
    let mut target = 0;
    for k in 0..80 {
        target += (k + 1).min(40);
        h.cycle(CW_ENABLE_OPERATION, target);
    }
    assert!(h.d.motor().vel_rad_s > 100.0);
    // The master freezes the target at the last one sent.
    let (t1, _) = h.cycle(CW_HALT, target);
    assert_eq!(
        State402::from_statusword(t1.statusword),
        Some(State402::OperationEnabled)
    );
    assert_eq!(t1.statusword & SW_TARGET_REACHED, 0, "still braking");
    let mut stopped_at = None;
    for k in 0..5 {
        let (t, _) = h.cycle(CW_HALT, target);
        if t.statusword & SW_TARGET_REACHED != 0 {
            stopped_at = Some((k, t.actual));
            break;
        }
    }
    let (k, at) = stopped_at.unwrap();
    assert!(k <= 2, "stops within the quick-stop ramp: {k}");
    assert_eq!(t1.statusword | SW_TARGET_REACHED, 0x0637);
    // Holds there, enabled, even if a later RPDO carries another target.
    for far in [target, target + 500, target - 500] {
        let (t, other) = h.cycle(CW_HALT, far);
        assert_eq!(t.statusword, 0x0637);
        assert!((t.actual - at).abs() <= 1, "{} vs {at}", t.actual);
        assert!(other.is_empty(), "no EMCY: a halt is no fault");
    }
    assert!(h.d.halted());
    assert!(h.d.counters().halted_syncs >= 5);
    // Resume at the frozen target (a few counts from the stop point): converges, no spike.
    let mut last = 0;
    for _ in 0..50 {
        let (t, _) = h.cycle(CW_ENABLE_OPERATION, target);
        assert_eq!(t.statusword, 0x0237);
        assert!(h.d.motor().torque_n_m.abs() <= cfg().drive_sim.torque_limit_n_m);
        last = t.actual;
    }
    assert!(!h.d.halted());
    assert!((last - target).abs() <= 1, "{last} vs {target}");
}

#[test]
fn halt_at_rest_reports_target_reached_at_once_and_quick_stop_still_works() {
    let mut h = H::enabled(500);
    let (t, _) = h.cycle(CW_HALT, 500);
    assert_eq!(t.statusword, 0x0637);
    assert_eq!(t.actual, 500);
    // Halted, a quick stop (a latch) still applies: at rest it completes within the SYNC
    // (Quick stop active -> Switch on disabled, option code 0x605A = 2).
    let (t, _) = h.cycle(CW_QUICK_STOP, 500);
    assert_eq!(t.statusword, 0x0240);
    assert!(!h.d.halted());
}

/// A transient (a hold, at most `watchdog.latch_after_ms`) must never fault a drive: the
/// default SYNC-loss timeout is above the latch threshold.
#[test]
fn default_sync_timeout_is_above_the_latch_threshold() {
    let c = cfg();
    let timeout_us =
        u64::from(c.drive_sim.sync_timeout_cycles) * u64::from(c.pipeline.cycle_period_us);
    assert!(timeout_us > u64::from(c.watchdog.latch_after_ms) * 1000);
    let mut h = H::enabled(0);
    h.cycle(CW_ENABLE_OPERATION, 0);
    let latch_cycles = c.watchdog.latch_after_ms * 1000 / c.pipeline.cycle_period_us;
    for _ in 0..latch_cycles {
        assert!(h.run(&[]).iter().all(|f| f.id() != 0x081), "no EMCY");
    }
    assert_eq!(h.d.state(), State402::OperationEnabled);
    assert_eq!(h.d.counters().sync_timeouts, 0);
}

#[test]
fn malformed_rpdo_is_ignored_and_counted() {
    let mut h = H::enabled(10);
    let bad = CanFrame::new(rpdo1_id(1), &[0x02, 0x00, 0, 0, 0]).unwrap();
    let tx = h.run(&[bad, sync()]);
    assert_eq!(h.d.counters().malformed_rpdo, 1);
    assert!(matches!(
        h.d.counters().last_malformed,
        Some(DecodeError::WrongLength {
            expected: 6,
            got: 5,
            ..
        })
    ));
    assert_eq!(h.d.state(), State402::OperationEnabled);
    let t = Tpdo1::decode(&tx.as_slice()[0]).unwrap().1;
    assert_eq!((t.statusword, t.actual), (0x0237, 10));
    // Another node's RPDO is not ours.
    let other = Rpdo1 {
        controlword: CW_QUICK_STOP,
        target: 0,
    }
    .encode(2);
    h.run(&[other, sync()]);
    assert_eq!(h.d.state(), State402::OperationEnabled);
    assert_eq!(h.d.counters().malformed_rpdo, 1);
}

#[test]
fn heartbeat_every_period() {
    let mut h = H::operational(0);
    let mut beats = Vec::new();
    for _ in 0..350 {
        let tx = h.run(&[sync()]);
        for f in &tx {
            if f.id() == heartbeat_id(1) {
                beats.push((h.now, f.data()[0]));
            }
        }
    }
    // Boot at 1 ms, then every 100 ms.
    assert_eq!(
        beats,
        vec![(101 * CYCLE, 5), (201 * CYCLE, 5), (301 * CYCLE, 5)]
    );
}

#[test]
fn invalid_parameters_are_refused() {
    let c = cfg();
    assert_eq!(
        DriveSim::new(0, &c.drive_sim, 2048, 0, CYCLE).unwrap_err(),
        SimError::InvalidNodeId(0)
    );
    let mut p = c.drive_sim.clone();
    p.inertia_kg_m2 = 0.0;
    assert!(matches!(
        DriveSim::new(1, &p, 2048, 0, CYCLE),
        Err(SimError::InvalidParameter {
            name: "inertia_kg_m2",
            ..
        })
    ));
    assert!(DriveSim::new(1, &c.drive_sim, 0, 0, CYCLE).is_err());
    let buses = c.can.bus.len();
    assert!(matches!(
        Bus::from_config(&c, buses, &[]),
        Err(SimError::NoSuchBus(b)) if b == buses
    ));
}

#[test]
fn endoscope_drives_use_the_endoscope_encoder() {
    // A finer endoscope encoder: the same shaft angle reads 4x the counts.
    let c = cfg()
        .with(|r| r.endoscope.encoder_counts_per_rev = 8192)
        .unwrap();
    let slots = c.drive_slots().unwrap();
    let e = slots[microhand_types::sample::ENDOSCOPE_DRIVE0];
    let bus = Bus::from_config(&c, e.bus, &[]).unwrap();
    let arm = Bus::from_config(&c, 0, &[]).unwrap();
    let per_count = |b: &Bus| b.drives()[0].rad_per_count;
    assert!((per_count(&arm) / per_count(&bus) - 4.0).abs() < 1e-12);
}

#[test]
fn bus_answers_in_node_order() {
    let c = cfg();
    let mut bus = Bus::from_config(&c, 0, &[11, 22]).unwrap();
    assert_eq!(bus.drives().len(), 2);
    let mut tx = FrameList::new();
    bus.step(&[], CYCLE, &mut tx);
    assert_eq!(
        tx.iter().map(|f| f.id()).collect::<Vec<_>>(),
        vec![0x701, 0x702]
    );
    tx.clear();
    bus.step(&[nmt(NmtCommand::Start, 0), sync()], 2 * CYCLE, &mut tx);
    let ids: Vec<u16> = tx.iter().map(|f| f.id()).collect();
    assert_eq!(ids, vec![tpdo1_id(1), tpdo1_id(2)]);
    assert_eq!(Tpdo1::decode(&tx.as_slice()[1]).unwrap().1.actual, 22);
    assert_eq!(bus.drive(2).unwrap().actual_counts(), 22);
}

/// The egress core of `microhand-can` against simulated drives on all nine buses, frames
/// exchanged each cycle with one cycle of latency: start-up, enable, following, quick stop.
#[test]
fn closed_loop_with_the_egress() {
    use microhand_can::master::{Egress, EgressInput, Permit, Phase};
    use microhand_types::sample::{DRIVES, MotorSample};

    let c = cfg();
    let slots = c.drive_slots().unwrap();
    let mut egress = Egress::new(&c).unwrap();
    let init = |d: usize| 100 * d as i32 - 300;
    let mut buses: Vec<Bus> = (0..c.can.bus.len())
        .map(|b| {
            let counts: Vec<i32> = (0..DRIVES)
                .filter(|d| slots[*d].bus == b)
                .map(|d| (slots[d].node_id, init(d)))
                .collect::<Vec<_>>()
                .into_iter()
                .map(|(_, v)| v)
                .collect();
            Bus::from_config(&c, b, &counts).unwrap()
        })
        .collect();
    let mut rx = vec![FrameList::new(); buses.len()];
    let permit = Some(Permit {
        motion_permitted: true,
        latched: false,
        age_cycles: 0,
    });
    let mut now = 0;
    let mut seq = 0;
    let mut phases = Vec::new();
    let mut max_err = 0i32;
    let mut running = 0;
    let actual = |buses: &Vec<Bus>, d: usize| {
        buses[slots[d].bus]
            .drive(slots[d].node_id)
            .unwrap()
            .actual_counts()
    };
    for k in 0..400u32 {
        now += CYCLE;
        seq += 1;
        let mut cmd = MotorSample::default();
        cmd.header.seq = seq;
        for d in 0..DRIVES {
            // Hold the start position, then a smooth move of up to 200 counts.
            let s = if k < 50 {
                0.0
            } else {
                f64::from(k - 50) / 300.0
            };
            let s = s.min(1.0);
            let s = s * s * (3.0 - 2.0 * s);
            cmd.set_target_counts(d, init(d) + (200.0 * s).round() as i32);
        }
        let input = EgressInput {
            command: Some(cmd),
            command_rx_ns: now,
            permit,
            rx: &rx,
        };
        let out = egress.step(&input, now).clone();
        if phases.last() != Some(&out.report.phase) {
            phases.push(out.report.phase);
        }
        assert!(out.report.jump_refused.is_none(), "cycle {k}");
        assert_eq!(out.report.decode_errors, 0);
        for (b, bus) in buses.iter_mut().enumerate() {
            rx[b].clear();
            bus.step(out.tx(b), now, &mut rx[b]);
        }
        if out.report.phase == Phase::Running {
            running += 1;
            // The cycle that reaches Running holds; motion starts with the next command.
            assert_eq!(out.feedback.moving, u8::from(running > 1), "cycle {k}");
            for d in 0..DRIVES {
                let err = (actual(&buses, d) - out.feedback.sent_counts[d]).abs();
                max_err = max_err.max(err);
            }
        }
    }
    assert_eq!(phases, vec![Phase::Enabling, Phase::Running]);
    assert!(max_err <= 2, "tracking error {max_err}");
    for d in 0..DRIVES {
        assert!((actual(&buses, d) - (init(d) + 200)).abs() <= 1);
    }

    // Permit withdrawn, not latched (a hold): Halt, every drive stays enabled and stands still
    // at the target; then permitted again: the same target is followed with no step.
    let held: Vec<i32> = (0..DRIVES).map(|d| actual(&buses, d)).collect();
    for k in 0..20 {
        now += CYCLE;
        seq += 1;
        let mut cmd = MotorSample::default();
        cmd.header.seq = seq;
        for d in 0..DRIVES {
            // Upstream keeps the target: it is held during the hold.
            cmd.set_target_counts(d, init(d) + 200);
        }
        let hold = k < 10;
        let input = EgressInput {
            command: Some(cmd),
            command_rx_ns: now,
            permit: Some(Permit {
                motion_permitted: !hold,
                latched: false,
                age_cycles: 0,
            }),
            rx: &rx,
        };
        let out = egress.step(&input, now).clone();
        assert_eq!(
            out.report.phase,
            if hold { Phase::Halted } else { Phase::Running },
            "cycle {k}"
        );
        assert_eq!(out.feedback.quick_stop, 0);
        for (b, bus) in buses.iter_mut().enumerate() {
            rx[b].clear();
            bus.step(out.tx(b), now, &mut rx[b]);
        }
        for d in 0..DRIVES {
            assert!(
                (actual(&buses, d) - held[d]).abs() <= 1,
                "cycle {k} drive {d}"
            );
        }
        if hold && k > 2 {
            for bus in &buses {
                for d in bus.drives() {
                    assert!(d.halted());
                    assert_ne!(d.statusword() & SW_TARGET_REACHED, 0);
                }
            }
        }
    }

    // Latched: quick stop everywhere, the drives end disabled where they are.
    for _ in 0..10 {
        now += CYCLE;
        let input = EgressInput {
            command: None,
            command_rx_ns: now,
            permit: Some(Permit {
                motion_permitted: false,
                latched: true,
                age_cycles: 0,
            }),
            rx: &rx,
        };
        let out = egress.step(&input, now).clone();
        assert_eq!(out.report.phase, Phase::QuickStop);
        for (b, bus) in buses.iter_mut().enumerate() {
            rx[b].clear();
            bus.step(out.tx(b), now, &mut rx[b]);
        }
    }
    for bus in &buses {
        for d in bus.drives() {
            assert_eq!(d.state(), State402::SwitchOnDisabled);
            assert_eq!(d.counters().malformed_rpdo, 0);
        }
    }
}
