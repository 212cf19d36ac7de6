//! MicroHand drive simulator: a CiA 402 servo drive per CANopen node, pure.
//!
//! Each [`DriveSim`] is one node: NMT slave, CiA 402 power state machine, synchronous PDOs, a
//! heartbeat producer, a SYNC watchdog and the [`motor`] model behind its position loop. A
//! [`Bus`] holds the drives of one bus. `step` takes the frames the master put on the bus, the
//! time (ns) and a frame list to append the answers to; no IO, no clock, no allocation.
//!
//! Behaviour (what the egress relies on, and what real drives must be configured to do):
//! * **NMT** (CiA 301): after power-on the node sends its boot-up message 0x700+node `[0x00]` and
//!   is Pre-operational; NMT start (`000#01nn` or `000#0100`) makes it Operational. PDOs (RPDO1
//!   in, TPDO1 out) and SYNC are processed in Operational only. NMT reset node / communication
//!   sends a new boot-up and returns to Pre-operational (reset node also resets the FSA).
//! * **CiA 402 FSA**: driven by the controlword (0x6040) at each SYNC; statuswords as
//!   [`State402::statusword`] (remote bit set, 0x0237 in Operation enabled). Not ready to switch
//!   on -> Switch on disabled happens at boot. From Ready to switch on, 0x0F goes straight to
//!   Operation enabled (transitions 3 + 4).
//! * **Quick stop** (0x02 in Operation enabled, transition 11): Quick stop active, braking at the
//!   torque limit; quick-stop option code 0x605A = 2: once stopped the drive goes to Switch on
//!   disabled (transition 12) with the power stage off.
//! * **Halt** (controlword bit 8 in Operation enabled, e.g. 0x010F): the drive stops as halt
//!   option code 0x605D = [`HALT_OPTION_CODE`] says (2: on the quick-stop ramp, here the torque
//!   limit) and then holds the standstill position with its position loop, **staying in
//!   Operation enabled**; targets received meanwhile are not followed. Statusword bit 10
//!   (target reached) is set once the axis stands still. Clearing the bit resumes CSP from the
//!   target of that RPDO, with no feed-forward spike. A temporary stop, unlike quick stop.
//! * **Fault**: latched; only a rising edge of controlword bit 7 (transition 15) leaves it, to
//!   Switch on disabled, with an EMCY "error reset" (code 0x0000). Fault reaction is immediate
//!   (power stage off), so Fault reaction active is never reported.
//! * **Synchronous RPDO**: the last RPDO1 received is applied at the next SYNC (controlword and
//!   target together); then the motor advances one cycle and TPDO1 (statusword + position
//!   actual 0x6064) is sent. The model only advances on SYNC: without SYNC the simulated time
//!   stands still (a real motor would go on under the drive's loop until the SYNC watchdog).
//! * **SYNC watchdog**: once a first SYNC was seen in Operational, no SYNC for more than
//!   `sync_timeout_cycles` cycles -> Fault and EMCY 0x8130 (heartbeat / life guard error, error
//!   register 0x11). This is the drive-side protection against a dead master (0x6007 = fault).
//! * **Heartbeat** (0x1017 = `heartbeat_period_ms`): NMT state on 0x700+node.
//! * **Motor**: powered only in Operation enabled (PD loop) and Quick stop active (brake); in
//!   every other state the power stage is off and friction alone stops the shaft.
//! * A malformed RPDO (wrong length) is ignored and counted, no EMCY (a real drive may send
//!   0x8210).

pub mod motor;
pub mod service;

use microhand_can::canopen::{
    self, DecodeError, ERROR_REGISTER_COMMUNICATION, ERROR_REGISTER_GENERIC, Emcy, Message,
    NmtCommand, NmtState, Rpdo1, Tpdo1,
};
use microhand_can::cia402::{CW_HALT_BIT, Command, SW_TARGET_REACHED, State402, fault_reset_edge};
use microhand_can::frame::{CanFrame, FrameList};
use microhand_types::config::{Config, DriveSim as DriveSimParams};
use motor::{Drive, Motor};

/// The halt option code 0x605D the simulator implements: 2 = slow down on the quick-stop ramp
/// and stay in Operation enabled (CiA 402; 1 would use the slow-down ramp, 3 the current limit,
/// 4 the voltage limit; the simulated quick-stop ramp is the torque limit).
pub const HALT_OPTION_CODE: u16 = 2;

/// A simulator that cannot be built.
///
/// Safety reaction: the simulator process does not start (the egress then never sees the drive
/// and fails its enable timeout).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// Node id outside 1..=127. Reaction: not started.
    #[error("node id {0} is not a CANopen node id (1..=127)")]
    InvalidNodeId(u8),
    /// A parameter that makes the model meaningless (zero, negative or not finite).
    /// Reaction: not started.
    #[error("drive simulator parameter {name} = {value} is invalid")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// Bus index outside `can.bus`. Reaction: not started.
    #[error("no CAN bus with index {0}")]
    NoSuchBus(usize),
}

/// Counters since start, for diagnostics and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimCounters {
    /// SYNCs processed (in Operational).
    pub syncs: u64,
    /// RPDO1 frames ignored because malformed (wrong length).
    pub malformed_rpdo: u64,
    /// Last malformed-RPDO error.
    pub last_malformed: Option<DecodeError>,
    /// RPDOs ignored because the node was not Operational.
    pub rpdo_not_operational: u64,
    /// SYNC timeouts (faults raised by the SYNC watchdog).
    pub sync_timeouts: u64,
    /// Frames that did not fit the output list.
    pub tx_overflow: u64,
    /// SYNCs processed halted (controlword bit 8 in Operation enabled).
    pub halted_syncs: u64,
}

/// One simulated CiA 402 drive (one CANopen node).
#[derive(Debug, Clone)]
pub struct DriveSim {
    node: u8,
    cycle_ns: u64,
    cycle_s: f64,
    rad_per_count: f64,
    motor: Motor,
    booted: bool,
    nmt: NmtState,
    state: State402,
    prev_cw: u16,
    pending: Option<Rpdo1>,
    /// Target applied at the last SYNC, counts.
    target: i32,
    /// Target applied at the SYNC before (start of the interpolation), counts.
    prev_target: i32,
    /// Halt (controlword bit 8) in force.
    halt: bool,
    /// Where the halted axis stood still, rad (None: still braking, or not halted).
    hold_rad: Option<f64>,
    last_sync_ns: Option<u64>,
    sync_timeout_ns: u64,
    heartbeat_ns: u64,
    last_heartbeat_ns: u64,
    counters: SimCounters,
}

fn check(name: &'static str, value: f64, positive: bool) -> Result<(), SimError> {
    let ok = value.is_finite() && if positive { value > 0.0 } else { value >= 0.0 };
    if ok {
        Ok(())
    } else {
        Err(SimError::InvalidParameter { name, value })
    }
}

impl DriveSim {
    /// A powered-off drive of node `node_id` whose encoder reads `initial_counts`; it boots on
    /// the first [`DriveSim::step`].
    pub fn new(
        node_id: u8,
        params: &DriveSimParams,
        counts_per_rev: u32,
        initial_counts: i32,
        cycle_ns: u64,
    ) -> Result<Self, SimError> {
        if !canopen::is_node_id(node_id) {
            return Err(SimError::InvalidNodeId(node_id));
        }
        check("inertia_kg_m2", params.inertia_kg_m2, true)?;
        check(
            "viscous_friction_n_m_s",
            params.viscous_friction_n_m_s,
            false,
        )?;
        check("coulomb_friction_n_m", params.coulomb_friction_n_m, false)?;
        check("torque_limit_n_m", params.torque_limit_n_m, true)?;
        check("kp_n_m_rad", params.kp_n_m_rad, true)?;
        check("kd_n_m_s_rad", params.kd_n_m_s_rad, false)?;
        check("substeps", f64::from(params.substeps), true)?;
        check("counts_per_rev", f64::from(counts_per_rev), true)?;
        check("cycle_ns", cycle_ns as f64, true)?;
        let rad_per_count = core::f64::consts::TAU / f64::from(counts_per_rev);
        Ok(Self {
            node: node_id,
            cycle_ns,
            cycle_s: cycle_ns as f64 * 1e-9,
            rad_per_count,
            motor: Motor::new(
                params,
                rad_per_count,
                f64::from(initial_counts) * rad_per_count,
            ),
            booted: false,
            nmt: NmtState::BootUp,
            state: State402::NotReadyToSwitchOn,
            prev_cw: 0,
            pending: None,
            target: initial_counts,
            prev_target: initial_counts,
            halt: false,
            hold_rad: None,
            last_sync_ns: None,
            sync_timeout_ns: u64::from(params.sync_timeout_cycles).saturating_mul(cycle_ns),
            heartbeat_ns: u64::from(params.heartbeat_period_ms).saturating_mul(1_000_000),
            last_heartbeat_ns: 0,
            counters: SimCounters::default(),
        })
    }

    /// Node id.
    pub const fn node_id(&self) -> u8 {
        self.node
    }

    /// Cycle period (the SYNC period the drive expects), ns.
    pub const fn cycle_ns(&self) -> u64 {
        self.cycle_ns
    }

    /// Encoder position (position actual value 0x6064), counts.
    pub fn actual_counts(&self) -> i32 {
        self.motor.encoder_counts()
    }

    /// CiA 402 state.
    pub const fn state(&self) -> State402 {
        self.state
    }

    /// Statusword (0x6041) as the TPDO reports it: the state's, with bit 10 (target reached)
    /// while halted at standstill.
    pub const fn statusword(&self) -> u16 {
        let halted_still = self.halted() && self.hold_rad.is_some();
        self.state.statusword() | if halted_still { SW_TARGET_REACHED } else { 0 }
    }

    /// Halted: Operation enabled with controlword bit 8 set.
    pub const fn halted(&self) -> bool {
        self.halt && matches!(self.state, State402::OperationEnabled)
    }

    /// NMT state (BootUp before the first step).
    pub const fn nmt_state(&self) -> NmtState {
        self.nmt
    }

    /// Target applied at the last SYNC, counts.
    pub const fn target_counts(&self) -> i32 {
        self.target
    }

    /// The motor (position, speed, torque).
    pub const fn motor(&self) -> &Motor {
        &self.motor
    }

    /// Counters since start.
    pub const fn counters(&self) -> &SimCounters {
        &self.counters
    }

    fn push(&mut self, tx: &mut FrameList, f: CanFrame) {
        if tx.push(f).is_err() {
            self.counters.tx_overflow += 1;
        }
    }

    fn boot(&mut self, now_ns: u64, tx: &mut FrameList) {
        self.booted = true;
        self.nmt = NmtState::PreOperational;
        // Transition 1: self test passed.
        self.state = State402::SwitchOnDisabled;
        self.pending = None;
        self.last_sync_ns = None;
        self.last_heartbeat_ns = now_ns;
        self.push(tx, canopen::heartbeat(self.node, NmtState::BootUp));
    }

    /// One step: handle `rx` in bus order, then the SYNC watchdog and the heartbeat.
    pub fn step(&mut self, rx: &[CanFrame], now_ns: u64, tx: &mut FrameList) {
        if !self.booted {
            self.boot(now_ns, tx);
        }
        for f in rx {
            match Message::decode(f) {
                Ok(Message::Nmt { command, node }) if node == 0 || node == self.node => {
                    self.nmt_command(command, now_ns, tx);
                }
                Ok(Message::Rpdo1 { node, pdo }) if node == self.node => {
                    if self.nmt == NmtState::Operational {
                        self.pending = Some(pdo);
                    } else {
                        self.counters.rpdo_not_operational += 1;
                    }
                }
                Ok(Message::Sync) if self.nmt == NmtState::Operational => self.sync(now_ns, tx),
                Err(e) if f.id() == canopen::rpdo1_id(self.node) => {
                    self.counters.malformed_rpdo += 1;
                    self.counters.last_malformed = Some(e);
                }
                _ => {}
            }
        }
        if self.nmt == NmtState::Operational
            && let Some(t) = self.last_sync_ns
            && now_ns.saturating_sub(t) > self.sync_timeout_ns
        {
            self.last_sync_ns = None;
            self.counters.sync_timeouts += 1;
            if self.state != State402::Fault {
                self.fault(canopen::EMCY_HEARTBEAT, tx);
            }
        }
        if self.heartbeat_ns > 0
            && now_ns.saturating_sub(self.last_heartbeat_ns) >= self.heartbeat_ns
        {
            self.last_heartbeat_ns = now_ns;
            let hb = canopen::heartbeat(self.node, self.nmt);
            self.push(tx, hb);
        }
    }

    fn nmt_command(&mut self, command: NmtCommand, now_ns: u64, tx: &mut FrameList) {
        match command {
            NmtCommand::Start => self.nmt = NmtState::Operational,
            NmtCommand::Stop => self.nmt = NmtState::Stopped,
            NmtCommand::EnterPreOperational => self.nmt = NmtState::PreOperational,
            NmtCommand::ResetNode => {
                self.prev_cw = 0;
                self.boot(now_ns, tx);
            }
            NmtCommand::ResetCommunication => {
                let state = self.state;
                self.boot(now_ns, tx);
                self.state = state;
            }
        }
        if self.nmt != NmtState::Operational {
            self.last_sync_ns = None;
        }
    }

    fn fault(&mut self, code: u16, tx: &mut FrameList) {
        self.state = State402::Fault;
        let e = Emcy {
            error_code: code,
            error_register: ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION,
            manufacturer: [0; 5],
        };
        self.push(tx, e.encode(self.node));
    }

    fn sync(&mut self, now_ns: u64, tx: &mut FrameList) {
        self.counters.syncs += 1;
        self.last_sync_ns = Some(now_ns);
        let was = self.state;
        let was_halted = self.halted();
        if let Some(p) = self.pending.take() {
            self.apply_controlword(p.controlword, tx);
            self.halt = p.controlword & CW_HALT_BIT != 0;
            self.prev_target = self.target;
            self.target = p.target;
        } else {
            self.prev_target = self.target;
        }
        if self.state == State402::OperationEnabled
            && (was != State402::OperationEnabled || was_halted)
        {
            // Enabled or un-halted this cycle: start the loop at the target, no feed-forward
            // spike.
            self.prev_target = self.target;
        }
        if !self.halted() {
            self.hold_rad = None;
        }
        let drive = match self.state {
            State402::OperationEnabled if self.halted() => match self.hold_rad {
                // Halt option code 2: brake on the quick-stop ramp, then hold.
                None => Drive::Brake,
                Some(at) => Drive::Position {
                    from_rad: at,
                    to_rad: at,
                },
            },
            State402::OperationEnabled => Drive::Position {
                from_rad: f64::from(self.prev_target) * self.rad_per_count,
                to_rad: f64::from(self.target) * self.rad_per_count,
            },
            State402::QuickStopActive => Drive::Brake,
            _ => Drive::Off,
        };
        self.motor.advance(drive, self.cycle_s);
        if self.halted() {
            self.counters.halted_syncs += 1;
            if self.hold_rad.is_none() && self.motor.stopped() {
                self.hold_rad = Some(f64::from(self.motor.encoder_counts()) * self.rad_per_count);
            }
        }
        if self.state == State402::QuickStopActive && self.motor.stopped() {
            // Quick-stop option code 2: stopped -> Switch on disabled (transition 12).
            self.state = State402::SwitchOnDisabled;
        }
        let t = Tpdo1 {
            statusword: self.statusword(),
            actual: self.motor.encoder_counts(),
        };
        self.push(tx, t.encode(self.node));
    }

    fn apply_controlword(&mut self, cw: u16, tx: &mut FrameList) {
        use State402::*;
        let edge = fault_reset_edge(self.prev_cw, cw);
        self.prev_cw = cw;
        if self.state == Fault {
            if edge {
                self.state = SwitchOnDisabled;
                self.push(tx, Emcy::default().encode(self.node));
            }
            return;
        }
        let Some(c) = Command::decode(cw) else {
            return;
        };
        self.state = match (self.state, c) {
            (SwitchOnDisabled, Command::Shutdown) => ReadyToSwitchOn, // 2
            (ReadyToSwitchOn, Command::SwitchOn) => SwitchedOn,       // 3
            (ReadyToSwitchOn | SwitchedOn, Command::EnableOperation) => OperationEnabled, // 3+4, 4
            (SwitchedOn | OperationEnabled, Command::Shutdown) => ReadyToSwitchOn, // 6, 8
            (OperationEnabled, Command::SwitchOn) => SwitchedOn,      // 5
            (OperationEnabled, Command::QuickStop) => QuickStopActive, // 11
            (
                ReadyToSwitchOn | SwitchedOn | OperationEnabled | QuickStopActive,
                Command::DisableVoltage,
            ) => {
                SwitchOnDisabled // 7, 10, 9, 12
            }
            (ReadyToSwitchOn | SwitchedOn, Command::QuickStop) => SwitchOnDisabled, // 7, 10
            (s, _) => s,
        };
    }
}

/// The drives of one bus; each sees every frame, answers in node order.
#[derive(Debug, Clone)]
pub struct Bus {
    drives: Vec<DriveSim>,
}

impl Bus {
    /// A bus of the given drives.
    pub fn new(drives: Vec<DriveSim>) -> Self {
        Self { drives }
    }

    /// The drives of `can.bus[bus]` (node id = position + 1), encoders at `initial_counts[i]`
    /// for the i-th drive of the bus (0 when the slice is shorter). An endoscope drive's encoder
    /// resolution is `endoscope.encoder_counts_per_rev`, an instrument drive's
    /// `drivetrain.encoder_counts_per_rev`.
    pub fn from_config(cfg: &Config, bus: usize, initial_counts: &[i32]) -> Result<Self, SimError> {
        let b = cfg.can.bus.get(bus).ok_or(SimError::NoSuchBus(bus))?;
        let mut drives = Vec::with_capacity(b.drives.len());
        for (i, name) in b.drives.iter().enumerate() {
            let node = u8::try_from(i + 1).map_err(|_| SimError::InvalidNodeId(u8::MAX))?;
            // The same motor model behind every drive; the encoder of the arm's drivetrain.
            let endoscope = microhand_types::config::drive_index(name)
                .is_some_and(|d| d >= microhand_types::sample::ENDOSCOPE_DRIVE0);
            let counts_per_rev = if endoscope {
                cfg.endoscope.encoder_counts_per_rev
            } else {
                cfg.drivetrain.encoder_counts_per_rev
            };
            drives.push(DriveSim::new(
                node,
                &cfg.drive_sim,
                counts_per_rev,
                initial_counts.get(i).copied().unwrap_or(0),
                cfg.cycle_ns(),
            )?);
        }
        Ok(Self { drives })
    }

    /// One step of every drive with the same received frames.
    pub fn step(&mut self, rx: &[CanFrame], now_ns: u64, tx: &mut FrameList) {
        for d in &mut self.drives {
            d.step(rx, now_ns, tx);
        }
    }

    /// The drives, node order.
    pub fn drives(&self) -> &[DriveSim] {
        &self.drives
    }

    /// The drives, mutable (tests, fault injection).
    pub fn drives_mut(&mut self) -> &mut [DriveSim] {
        &mut self.drives
    }

    /// The drive with node id `node`.
    pub fn drive(&self, node: u8) -> Option<&DriveSim> {
        self.drives.iter().find(|d| d.node == node)
    }
}

#[cfg(test)]
mod tests;
