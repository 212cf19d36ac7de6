//! The egress core against scripted CiA 402 drives, over a loopback with one cycle of latency.

use super::*;
use crate::canopen::{Message, Tpdo1};
use crate::cia402::{self, Command, State402, fault_reset_edge};

const CYCLE: u64 = 1_000_000;

/// A scripted drive: the CiA 402 FSA with instant position following and knobs for misbehaviour.
#[derive(Debug, Clone, Copy)]
struct Script {
    node: u8,
    state: State402,
    actual: i32,
    nmt_operational: bool,
    prev_cw: u16,
    /// SYNCs to wait in Switch on disabled before obeying Shutdown (tests "not blind timing").
    sod_delay: u32,
    /// Never leaves Switch on disabled.
    stuck: bool,
    /// SYNCs spent in Quick stop active, moving `coast` counts each, before Switch on disabled.
    qs_cycles: u32,
    coast: i32,
    qs_left: u32,
    /// Answer SYNC with a TPDO.
    talk: bool,
    /// Answer SYNC with a 5-byte (malformed) TPDO instead.
    malformed: bool,
    /// Largest |target - actual| seen at any SYNC while following (a jump detector).
    max_jump: i64,
    /// SYNCs spent halted in Operation enabled.
    halted_cycles: u32,
}

impl Script {
    fn new(node: u8, actual: i32) -> Self {
        Self {
            node,
            state: State402::SwitchOnDisabled,
            actual,
            nmt_operational: false,
            prev_cw: 0,
            sod_delay: 0,
            stuck: false,
            qs_cycles: 2,
            coast: 0,
            qs_left: 0,
            talk: true,
            malformed: false,
            max_jump: 0,
            halted_cycles: 0,
        }
    }

    fn step(&mut self, rx: &[CanFrame], tx: &mut FrameList) {
        let mut pending = None;
        for f in rx {
            match Message::decode(f) {
                Ok(Message::Nmt {
                    command: NmtCommand::Start,
                    node,
                }) if node == 0 || node == self.node => self.nmt_operational = true,
                Ok(Message::Rpdo1 { node, pdo }) if node == self.node && self.nmt_operational => {
                    pending = Some(pdo)
                }
                Ok(Message::Sync) if self.nmt_operational => {
                    if let Some(p) = pending.take() {
                        self.apply(p);
                    } else {
                        self.tick_quick_stop();
                    }
                    if self.talk {
                        let f = Tpdo1 {
                            statusword: self.state.statusword(),
                            actual: self.actual,
                        }
                        .encode(self.node);
                        let f = if self.malformed {
                            CanFrame::new(f.id(), &f.data()[..5]).unwrap()
                        } else {
                            f
                        };
                        tx.push(f).unwrap();
                    }
                }
                _ => {}
            }
        }
    }

    fn tick_quick_stop(&mut self) {
        if self.state == State402::QuickStopActive {
            if self.qs_left == 0 {
                self.state = State402::SwitchOnDisabled;
            } else {
                self.qs_left -= 1;
                self.actual += self.coast;
            }
        }
    }

    fn apply(&mut self, p: Rpdo1) {
        use State402::*;
        let cw = p.controlword;
        let before = self.state;
        if self.state == Fault {
            if fault_reset_edge(self.prev_cw, cw) {
                self.state = SwitchOnDisabled;
            }
        } else {
            self.state = match (self.state, Command::decode(cw)) {
                (SwitchOnDisabled, Some(Command::Shutdown)) if !self.stuck => {
                    if self.sod_delay > 0 {
                        self.sod_delay -= 1;
                        SwitchOnDisabled
                    } else {
                        ReadyToSwitchOn
                    }
                }
                (ReadyToSwitchOn, Some(Command::SwitchOn)) => SwitchedOn,
                (ReadyToSwitchOn | SwitchedOn, Some(Command::EnableOperation)) => OperationEnabled,
                (SwitchedOn | OperationEnabled, Some(Command::Shutdown)) => ReadyToSwitchOn,
                (OperationEnabled, Some(Command::SwitchOn)) => SwitchedOn,
                (OperationEnabled, Some(Command::QuickStop)) => {
                    self.qs_left = self.qs_cycles;
                    QuickStopActive
                }
                (
                    ReadyToSwitchOn | SwitchedOn | OperationEnabled,
                    Some(Command::DisableVoltage),
                )
                | (ReadyToSwitchOn | SwitchedOn, Some(Command::QuickStop))
                | (QuickStopActive, Some(Command::DisableVoltage)) => SwitchOnDisabled,
                (s, _) => s,
            };
            if before == QuickStopActive && self.state == QuickStopActive {
                self.tick_quick_stop();
            }
        }
        if self.state == OperationEnabled {
            self.max_jump = self
                .max_jump
                .max((i64::from(p.target) - i64::from(self.actual)).abs());
            if cw & cia402::CW_HALT_BIT == 0 {
                self.actual = p.target;
            } else {
                // Halt: stopped, holding where it is; the target is not followed.
                self.halted_cycles += 1;
            }
        }
        self.prev_cw = cw;
    }
}

struct Rig {
    egress: Egress,
    drives: Vec<Script>,
    slots: [DriveSlot; DRIVES],
    rx: Vec<FrameList>,
    now: u64,
    seq: u64,
    /// Controlwords sent to drive 0, one per cycle (None = no RPDO).
    cw0: Vec<Option<u16>>,
}

fn initial(i: usize) -> i32 {
    1000 * (i as i32 + 1)
}

impl Rig {
    fn new() -> Self {
        let cfg = Config::default_description().unwrap();
        let egress = Egress::new(&cfg).unwrap();
        let slots = cfg.drive_slots().unwrap();
        let drives = (0..DRIVES)
            .map(|i| Script::new(slots[i].node_id, initial(i)))
            .collect();
        Self {
            egress,
            drives,
            slots,
            rx: vec![FrameList::new(); cfg.can.bus.len()],
            now: 0,
            seq: 0,
            cw0: Vec::new(),
        }
    }

    fn permit() -> Option<Permit> {
        Some(Permit {
            motion_permitted: true,
            latched: false,
            age_cycles: 0,
        })
    }

    /// Motion withdrawn, not latched: a hold.
    fn withdrawn() -> Option<Permit> {
        Some(Permit {
            motion_permitted: false,
            latched: false,
            age_cycles: 0,
        })
    }

    /// The watchdog's e-stop latched.
    fn latched() -> Option<Permit> {
        Some(Permit {
            motion_permitted: false,
            latched: true,
            age_cycles: 0,
        })
    }

    fn cmd(&mut self, targets: [i32; DRIVES]) -> Option<MotorSample> {
        self.seq += 1;
        Some(sample(self.seq, targets))
    }

    fn cycle(&mut self, command: Option<MotorSample>, permit: Option<Permit>) -> EgressOutput {
        self.now += CYCLE;
        let input = EgressInput {
            command,
            command_rx_ns: self.now,
            permit,
            rx: &self.rx,
        };
        let out = self.egress.step(&input, self.now).clone();
        self.cw0
            .push(sent(&out, &self.slots, 0).map(|p| p.controlword));
        for (bus, rx) in self.rx.iter_mut().enumerate() {
            rx.clear();
            for (i, d) in self.drives.iter_mut().enumerate() {
                if self.slots[i].bus == bus {
                    d.step(out.tx(bus), rx);
                }
            }
        }
        out
    }

    fn actuals(&self) -> [i32; DRIVES] {
        core::array::from_fn(|i| self.drives[i].actual)
    }

    /// Runs until every drive is enabled, holding with the permit and a command at the actuals.
    fn enable(&mut self) {
        for _ in 0..20 {
            let c = self.cmd(self.actuals());
            let out = self.cycle(c, Self::permit());
            if out.report.phase == Phase::Running && out.feedback.all_enabled == 1 {
                return;
            }
        }
        panic!("did not enable: {:?}", self.egress.phase());
    }
}

fn sample(seq: u64, targets: [i32; DRIVES]) -> MotorSample {
    let mut s = MotorSample::default();
    s.header.seq = seq;
    for (i, t) in targets.iter().enumerate() {
        s.set_target_counts(i, *t);
    }
    s
}

fn sent(out: &EgressOutput, slots: &[DriveSlot; DRIVES], drive: usize) -> Option<Rpdo1> {
    let s = slots[drive];
    out.tx(s.bus).iter().find_map(|f| match Rpdo1::decode(f) {
        Ok((n, p)) if n == s.node_id => Some(p),
        _ => None,
    })
}

fn all_sent(out: &EgressOutput, slots: &[DriveSlot; DRIVES]) -> Vec<Rpdo1> {
    (0..DRIVES).map(|d| sent(out, slots, d).unwrap()).collect()
}

#[test]
fn enable_sequence_walks_by_statusword() {
    let mut rig = Rig::new();
    rig.drives[0].sod_delay = 3; // drive 0 is slow to obey Shutdown
    // Cycle 1: NMT start per node, no RPDO (position unknown), SYNC last.
    let out = rig.cycle(None, None);
    let bus0: Vec<u16> = out.tx(0).iter().map(|f| f.id()).collect();
    assert_eq!(bus0, vec![0x000, 0x000, 0x080]);
    assert_eq!(out.tx(0)[0].data(), &[0x01, 1]);
    assert_eq!(out.tx(0)[1].data(), &[0x01, 2]);
    assert_eq!(out.feedback.drives[0].state, cia402::STATE_UNKNOWN);

    for _ in 0..12 {
        let out = rig.cycle(None, None);
        // Every RPDO holds the actual position: never a jump while enabling.
        for (i, p) in all_sent(&out, &rig.slots).iter().enumerate() {
            assert_eq!(p.target, initial(i), "drive {i}");
        }
        // Order per bus: RPDO of every drive, SYNC last.
        let ids: Vec<u16> = out.tx(3).iter().map(|f| f.id()).collect();
        assert_eq!(ids, vec![0x201, 0x202, 0x080]);
        if out.report.phase != Phase::Enabling {
            break;
        }
    }
    // No permit and no command ever: quick stop as soon as every drive is enabled.
    assert_eq!(rig.egress.phase(), Phase::QuickStop);
    // Drive 0: nothing, then Shutdown until the drive reports Ready (3 extra cycles), then
    // Switch on, then Enable operation (with Halt: there is no go), then quick stop.
    let cw: Vec<u16> = rig.cw0.iter().flatten().copied().collect();
    assert_eq!(
        &cw[..7],
        &[0x06, 0x06, 0x06, 0x06, 0x07, 0x010F, 0x02],
        "{cw:x?}"
    );
    assert_eq!(rig.cw0[0], None);
    let out = rig.cycle(None, None);
    assert_eq!(
        out.report.phase,
        Phase::QuickStop,
        "no permit: quick stop once enabled"
    );
    assert_eq!(out.feedback.quick_stop, 1);
    for d in &rig.drives {
        assert_eq!(d.max_jump, 0);
    }
}

#[test]
fn runs_and_moves_with_permit_and_fresh_commands() {
    let mut rig = Rig::new();
    rig.enable();
    for k in 1..=10 {
        let mut t = rig.actuals();
        t.iter_mut().for_each(|x| *x += 5);
        let c = rig.cmd(t);
        let out = rig.cycle(c, Rig::permit());
        assert_eq!(out.report.phase, Phase::Running, "cycle {k}");
        assert_eq!(out.feedback.moving, 1);
        assert_eq!(out.feedback.quick_stop, 0);
        assert_eq!(out.feedback.sent_counts, t);
        assert_eq!(out.feedback.header.seq, rig.seq);
        assert!(
            all_sent(&out, &rig.slots)
                .iter()
                .all(|p| p.controlword == 0x0F)
        );
    }
    // One missing command is tolerated (the target stays), a second late cycle too; the
    // third halts the drives (a hold), enabled, at the same target.
    let held = rig.cycle(None, Rig::permit());
    assert_eq!(held.report.phase, Phase::Running);
    let held2 = rig.cycle(None, Rig::permit());
    assert_eq!(held2.report.phase, Phase::Running);
    assert_eq!(held2.feedback.sent_counts, held.feedback.sent_counts);
    let halt = rig.cycle(None, Rig::permit());
    assert_halt_hold(&halt, &rig, &held.feedback.sent_counts);
    assert!(!halt.report.command_ok);
    assert!(!halt.report.stop);
    assert_eq!(rig.egress.counters().halts, 1);
    // Silent for longer than watchdog.latch_after_ms (30 cycles): quick stop.
    let mut stopped_after = None;
    for k in 4..=40 {
        let out = rig.cycle(None, Rig::permit());
        if out.report.phase == Phase::QuickStop {
            assert!(out.report.stop);
            assert_eq!(out.feedback.quick_stop, 1);
            stopped_after = Some(k);
            break;
        }
        assert_halt_hold(&out, &rig, &held.feedback.sent_counts);
    }
    assert_eq!(
        stopped_after,
        Some(31),
        "the first cycle more than 30 ms after the command"
    );
}

fn assert_halt_hold(out: &EgressOutput, rig: &Rig, held: &[i32; DRIVES]) {
    assert_eq!(out.report.phase, Phase::Halted);
    assert!(out.report.halt);
    assert_eq!(out.feedback.quick_stop, 0);
    assert_eq!(out.feedback.moving, 0);
    assert_eq!(
        out.feedback.all_enabled, 1,
        "a hold keeps the drives enabled"
    );
    for (i, p) in all_sent(out, &rig.slots).iter().enumerate() {
        assert_eq!(p.controlword, 0x010F, "drive {i}: Halt");
        assert_eq!(p.target, held[i], "drive {i} must hold its last target");
    }
}

#[test]
fn halt_on_a_withdrawn_or_stale_permit_then_resume_without_jump() {
    let mut rig = Rig::new();
    rig.enable();
    let mut t = rig.actuals();
    t.iter_mut().for_each(|x| *x += 20);
    let c = rig.cmd(t);
    rig.cycle(c, Rig::permit());
    // Permit one cycle older than can.permit_max_age_cycles, then withdrawn: Halt at the frozen
    // target, even though the command moves on.
    let max_age = Config::default_description()
        .unwrap()
        .can
        .permit_max_age_cycles;
    let mut ahead = t;
    ahead.iter_mut().for_each(|x| *x += 10);
    let c = rig.cmd(ahead);
    let out = rig.cycle(
        c,
        Some(Permit {
            motion_permitted: true,
            latched: false,
            age_cycles: max_age + 1,
        }),
    );
    assert!(!out.report.permit_ok);
    assert_halt_hold(&out, &rig, &t);
    for _ in 0..10 {
        let c = rig.cmd(ahead);
        let out = rig.cycle(c, Rig::withdrawn());
        assert_halt_hold(&out, &rig, &t);
    }
    assert!(
        rig.drives
            .iter()
            .all(|d| d.state == State402::OperationEnabled)
    );
    assert_eq!(rig.actuals(), t, "halted: the drives did not move");
    assert!(rig.drives.iter().all(|d| d.halted_cycles == 11));
    // Permit back: Halt cleared at once (no re-enable walk), the command within the step limit
    // is followed, no jump.
    for d in &mut rig.drives {
        d.max_jump = 0;
    }
    let c = rig.cmd(ahead);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.report.phase, Phase::Running);
    assert!(!out.report.halt);
    assert_eq!(out.feedback.moving, 1);
    assert_eq!(out.feedback.sent_counts, ahead);
    assert!(
        all_sent(&out, &rig.slots)
            .iter()
            .all(|p| p.controlword == 0x0F)
    );
    assert!(rig.drives.iter().all(|d| d.max_jump <= 10));
    assert_eq!(rig.egress.counters().halts, 1);
    assert_eq!(
        rig.egress.counters().quick_stop_cycles,
        0,
        "a hold is no quick stop"
    );
}

#[test]
fn a_command_far_from_the_frozen_target_is_refused_at_resume() {
    let mut rig = Rig::new();
    rig.enable();
    let t = rig.actuals();
    let c = rig.cmd(t);
    rig.cycle(c, Rig::withdrawn());
    // Upstream replayed the master's motion during the hold: a jump, refused as a whole.
    let mut far = t;
    far[1] += rig.egress.max_steps()[1] + 1;
    let c = rig.cmd(far);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.report.phase, Phase::Running);
    assert_eq!(
        out.report.jump_refused,
        Some((1, i64::from(rig.egress.max_steps()[1] + 1)))
    );
    assert_eq!(out.feedback.sent_counts, t);
    assert_eq!(out.feedback.moving, 0);
}

#[test]
fn a_drive_enabled_first_waits_halted_while_there_is_no_go() {
    let mut rig = Rig::new();
    rig.drives[0].sod_delay = 4;
    let mut halted_seen = false;
    for _ in 0..12 {
        let c = rig.cmd(rig.actuals());
        let out = rig.cycle(c, Rig::withdrawn());
        if out.report.phase == Phase::Enabling
            && let Some(p) = sent(&out, &rig.slots, 3)
            && p.controlword == 0x010F
        {
            halted_seen = true;
        }
        if out.report.phase != Phase::Enabling {
            break;
        }
    }
    assert!(
        halted_seen,
        "drive 3 enabled before drive 0 and waited halted"
    );
    assert_eq!(rig.egress.phase(), Phase::Halted);
    assert!(rig.drives.iter().all(|d| d.max_jump == 0));
}

fn assert_quick_stop_hold(out: &EgressOutput, rig: &Rig, held: &[i32; DRIVES]) {
    assert_eq!(out.report.phase, Phase::QuickStop);
    assert_eq!(out.feedback.quick_stop, 1);
    assert_eq!(out.feedback.moving, 0);
    for (i, p) in all_sent(out, &rig.slots).iter().enumerate() {
        assert_eq!(p.controlword, 0x02, "drive {i}");
        assert_eq!(p.target, held[i], "drive {i} must hold its last target");
    }
}

#[test]
fn quick_stop_on_a_latch_then_reenable_without_jump() {
    let mut rig = Rig::new();
    rig.enable();
    for d in &mut rig.drives {
        d.coast = 3; // the drives drift 3 counts per quick-stop cycle
    }
    let mut t = rig.actuals();
    t.iter_mut().for_each(|x| *x += 20);
    let c = rig.cmd(t);
    rig.cycle(c, Rig::permit());
    // The watchdog latched its e-stop.
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::latched());
    assert!(!out.report.permit_ok);
    assert!(out.report.stop);
    assert_quick_stop_hold(&out, &rig, &t);
    // Latched while the e-stop stays latched, or the permit is missing or older than the latch
    // threshold (also with a fresh command).
    let old = Some(Permit {
        motion_permitted: true,
        latched: false,
        age_cycles: 31,
    });
    for p in [Rig::latched(), None, old, Rig::latched(), None] {
        let c = rig.cmd(t);
        let out = rig.cycle(c, p);
        assert_quick_stop_hold(&out, &rig, &t);
    }
    assert!(
        rig.drives
            .iter()
            .all(|d| d.state == State402::SwitchOnDisabled)
    );
    let drifted = rig.actuals();
    assert_eq!(drifted[0], t[0] + 6);
    for d in &mut rig.drives {
        d.max_jump = 0;
    }

    // Permit back: re-enable through the state machine, target = actual (no jump).
    let mut phases = Vec::new();
    for _ in 0..8 {
        let c = rig.cmd(t);
        let out = rig.cycle(c, Rig::permit());
        phases.push(out.report.phase);
        if out.report.phase == Phase::Reenabling {
            for (i, p) in all_sent(&out, &rig.slots).iter().enumerate() {
                assert_eq!(p.target, drifted[i]);
            }
        }
        if out.report.phase == Phase::Running {
            break;
        }
    }
    assert_eq!(phases[0], Phase::Reenabling);
    assert_eq!(phases.last(), Some(&Phase::Running));
    let cw: Vec<u16> = rig.cw0.iter().rev().take(4).flatten().copied().collect();
    assert_eq!(cw, vec![0x0F, 0x0F, 0x07, 0x06], "{cw:x?}");
    assert!(rig.drives.iter().all(|d| d.max_jump == 0));

    // The old command (6 counts away) is within the step limit and resumes motion.
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.feedback.moving, 1);
    assert_eq!(out.feedback.sent_counts, t);
}

#[test]
fn halt_on_out_of_order_or_repeated_seq() {
    let mut rig = Rig::new();
    rig.enable();
    let t = rig.actuals();
    let good = sample(rig.seq + 1, t);
    rig.seq += 1;
    let out = rig.cycle(Some(good), Rig::permit());
    assert_eq!(out.feedback.moving, 1);
    // Repeated.
    let out = rig.cycle(Some(good), Rig::permit());
    assert_eq!(
        out.report.command,
        CommandVerdict::RejectedSeq {
            seq: rig.seq,
            last: rig.seq
        }
    );
    assert_halt_hold(&out, &rig, &t);
    assert_eq!(rig.egress.counters().seq_rejected, 1);
    // Out of order.
    let old = sample(rig.seq - 3, t);
    let out = rig.cycle(Some(old), Rig::permit());
    assert!(matches!(
        out.report.command,
        CommandVerdict::RejectedSeq { .. }
    ));
    assert_eq!(rig.egress.counters().seq_rejected, 2);
    assert_halt_hold(&out, &rig, &t);
    // A good command resumes.
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.report.phase, Phase::Running);
    assert_eq!(out.feedback.moving, 1);
}

#[test]
fn no_permit_ever_means_no_motion() {
    let mut rig = Rig::new();
    for _ in 0..30 {
        let mut t = rig.actuals();
        t[0] += 1;
        let c = rig.cmd(t);
        let out = rig.cycle(c, None);
        assert_eq!(out.feedback.moving, 0);
    }
    assert_eq!(rig.egress.phase(), Phase::QuickStop);
    assert_eq!(rig.drives[0].actual, initial(0));
}

#[test]
fn jump_is_refused_not_clamped() {
    let mut rig = Rig::new();
    rig.enable();
    let steps = rig.egress.max_steps();
    assert_eq!(&steps[..7], &[99, 2951, 3784, 51, 96, 96, 68]);
    let held = rig.actuals();
    // The upstream still commands 0 everywhere: far from the held positions.
    let c = rig.cmd([0; DRIVES]);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.report.jump_refused, Some((0, -i64::from(initial(0)))));
    assert_eq!(out.feedback.moving, 0);
    assert_eq!(out.feedback.sent_counts, held);
    assert_eq!(
        out.report.phase,
        Phase::Running,
        "a refused jump holds, it does not stop"
    );
    // One drive just over its limit refuses the whole command.
    let mut t = held;
    t[3] += steps[3] + 1;
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.report.jump_refused, Some((3, i64::from(steps[3] + 1))));
    assert_eq!(out.feedback.sent_counts, held);
    // At the limit: accepted.
    let mut t = held;
    t[3] += steps[3];
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.report.jump_refused, None);
    assert_eq!(out.feedback.moving, 1);
    assert_eq!(out.feedback.sent_counts, t);
    assert_eq!(rig.egress.counters().jumps_refused, 2);
}

#[test]
fn endoscope_drives_follow_and_a_jump_of_one_is_refused_as_a_whole() {
    let mut rig = Rig::new();
    rig.enable();
    let steps = rig.egress.max_steps();
    assert_eq!(&steps[ENDOSCOPE_DRIVE0..], &[54, 54, 411, 34]);
    let held = rig.actuals();
    // The insertion drive (q3) follows a step at its limit, carried in the endoscope part.
    let q3 = ENDOSCOPE_DRIVE0 + 2;
    let mut t = held;
    t[q3] += steps[q3];
    let c = rig.cmd(t).unwrap();
    assert_eq!(c.endoscope.target_counts[2], t[q3]);
    let out = rig.cycle(Some(c), Rig::permit());
    assert_eq!(out.report.jump_refused, None);
    assert_eq!(sent(&out, &rig.slots, q3).unwrap().target, t[q3]);
    // Just over the roll drive's limit: every drive holds (the instruments too).
    let mut u = t;
    u[0] += 1;
    u[DRIVES - 1] += steps[DRIVES - 1] + 1;
    let c = rig.cmd(u);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(
        out.report.jump_refused,
        Some((DRIVES - 1, i64::from(steps[DRIVES - 1] + 1)))
    );
    assert_eq!(out.feedback.sent_counts, t);
}

#[test]
fn an_endoscope_drive_fault_quick_stops_every_drive() {
    let mut rig = Rig::new();
    rig.enable();
    let t = rig.actuals();
    let d = ENDOSCOPE_DRIVE0 + 1;
    rig.drives[d].state = State402::Fault;
    let mut faulted = false;
    for _ in 0..3 {
        let c = rig.cmd(t);
        let out = rig.cycle(c, Rig::permit());
        faulted |= out.report.fault_mask & (1 << d) != 0;
    }
    assert!(faulted, "the endoscope drive's fault is reported");
    assert_eq!(rig.egress.phase(), Phase::QuickStop);
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::permit());
    assert!(
        (0..DRIVES)
            .filter(|i| *i != d)
            .all(|i| sent(&out, &rig.slots, i).unwrap().controlword == 0x02)
    );
}

#[test]
fn fault_is_reported_not_reset_until_asked() {
    let mut rig = Rig::new();
    rig.enable();
    let t = rig.actuals();
    rig.drives[5].state = State402::Fault;
    let emcy = Emcy {
        error_code: canopen::EMCY_HEARTBEAT,
        error_register: 0x11,
        manufacturer: [0; 5],
    };
    let bus = rig.slots[5].bus;
    rig.rx[bus].push(emcy.encode(rig.slots[5].node_id)).unwrap();
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.report.emcy[5], Some(emcy));
    assert_ne!(out.report.fault_mask & (1 << 5), 0);
    assert_eq!(out.report.phase, Phase::QuickStop);
    for _ in 0..10 {
        let c = rig.cmd(t);
        let out = rig.cycle(c, Rig::permit());
        assert_eq!(out.feedback.drives[5].state, State402::Fault as u8);
        assert_ne!(out.report.fault_mask, 0);
        assert!(
            all_sent(&out, &rig.slots)
                .iter()
                .all(|p| p.controlword & 0x80 == 0)
        );
    }
    assert_eq!(rig.drives[5].state, State402::Fault);
    rig.egress.fault_reset();
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::permit());
    assert!(out.report.fault_reset_sent);
    assert_eq!(sent(&out, &rig.slots, 5).unwrap().controlword, 0x80);
    assert_eq!(sent(&out, &rig.slots, 4).unwrap().controlword, 0x02);
    // Then the normal walk back to Running.
    for _ in 0..10 {
        let c = rig.cmd(t);
        let out = rig.cycle(c, Rig::permit());
        assert!(sent(&out, &rig.slots, 5).unwrap().controlword & 0x80 == 0);
        if out.report.phase == Phase::Running {
            break;
        }
    }
    assert_eq!(rig.egress.phase(), Phase::Running);
    assert_eq!(rig.drives[5].state, State402::OperationEnabled);
}

#[test]
fn enable_timeout_is_a_typed_error_and_drives_stay_disabled() {
    let mut rig = Rig::new();
    rig.drives[9].stuck = true;
    let mut failed = None;
    for _ in 0..1100 {
        let out = rig.cycle(None, None);
        if out.report.phase == Phase::Failed {
            failed = Some(out);
            break;
        }
    }
    let out = failed.unwrap();
    assert!(
        rig.now > 1_000 * CYCLE,
        "not before enable_timeout_ms = 1000"
    );
    let e = rig.egress.error().unwrap();
    assert_eq!(
        e,
        &EgressError::EnableTimeout {
            arm: "right",
            axis: "l",
            bus: 5,
            node: 1,
            state: "SwitchOnDisabled",
            timeout_ms: 1000
        }
    );
    assert!(e.to_string().contains("right.l (bus 5, node 1)"));
    assert_eq!(out.feedback.quick_stop, 1);
    for _ in 0..5 {
        let out = rig.cycle(None, Rig::permit());
        assert_eq!(out.report.phase, Phase::Failed);
    }
    assert!(
        rig.drives
            .iter()
            .all(|d| d.state == State402::SwitchOnDisabled)
    );
    // Operator reset: enabling again.
    rig.drives[9].stuck = false;
    rig.egress.fault_reset();
    rig.enable();
    assert!(rig.egress.error().is_none());
}

#[test]
fn malformed_tpdo_is_counted_and_ignored_then_drive_is_lost() {
    let mut rig = Rig::new();
    rig.enable();
    let t = rig.actuals();
    rig.drives[2].malformed = true;
    let c = rig.cmd(t);
    rig.cycle(c, Rig::permit());
    let c = rig.cmd(t);
    let out = rig.cycle(c, Rig::permit());
    assert_eq!(out.report.decode_errors, 1);
    assert!(matches!(
        out.report.first_decode_error,
        Some((
            1,
            DecodeError::WrongLength {
                expected: 6,
                got: 5,
                ..
            }
        ))
    ));
    assert_eq!(out.feedback.drives[2].fresh, 0);
    assert_eq!(
        out.feedback.drives[2].actual_counts, t[2],
        "last good value kept"
    );
    assert_eq!(out.report.phase, Phase::Running);
    // Silent for TPDO_TIMEOUT_CYCLES: lost, a hold (Halt); for longer than latch_after_ms:
    // dead, quick stop.
    let mut lost_at = None;
    let mut dead_at = None;
    for k in 0..40 {
        let c = rig.cmd(t);
        let out = rig.cycle(c, Rig::permit());
        if out.report.lost_mask != 0 && lost_at.is_none() {
            assert_eq!(out.report.lost_mask, 1 << 2);
            assert_halt_hold(&out, &rig, &t);
            lost_at = Some(k);
        }
        if out.report.dead_mask != 0 {
            assert_eq!(out.report.dead_mask, 1 << 2);
            assert_eq!(out.report.phase, Phase::QuickStop);
            dead_at = Some(k);
            break;
        }
    }
    let (lost, dead) = (lost_at.unwrap(), dead_at.unwrap());
    assert!(dead > lost + 20, "lost at {lost}, dead at {dead}");
    assert!(rig.egress.counters().decode_errors >= 5);
}

#[test]
fn foreign_frames_are_ignored() {
    let mut rig = Rig::new();
    rig.rx[0].push(Tpdo1::default().encode(9)).unwrap(); // node 9 is not on bus 0
    rig.rx[0].push(canopen::sync()).unwrap(); // another SYNC producer
    let out = rig.cycle(None, None);
    assert_eq!(out.report.foreign_frames, 2);
    assert_eq!(out.report.decode_errors, 0);
}

#[test]
fn config_errors_are_typed() {
    let cfg = Config::default_description()
        .unwrap()
        .with(|r| {
            let moved = r.can.bus[1].drives.pop().unwrap();
            r.can.bus[0].drives.push(moved);
        })
        .unwrap();
    assert!(matches!(Egress::new(&cfg), Err(EgressError::BusLoad(_))));
    // A drive on no bus never reaches the egress: validation refuses the configuration.
    let e = Config::default_description()
        .unwrap()
        .with(|r| r.can.bus[0].drives.clear())
        .unwrap_err();
    assert!(e.to_string().contains("can.bus"), "{e}");
}
