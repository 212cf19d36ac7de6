//! CiA 402 drive profile: controlword 0x6040, statusword 0x6041 and the power state machine (FSA).
//!
//! The drives run in Cyclic Synchronous Position mode (0x6060 = 8): the master writes the target
//! position 0x607A every cycle in RPDO1 and the drive follows it without ramps of its own, so the
//! master alone is responsible for never commanding a jump (see [`crate::master`]).
//!
//! State decoding uses the masks of CiA DSP 402 V3.0 table 27 (the same as python `canopen`
//! `State402.SW_MASK`). Statusword bit 9 (remote) is set by every value the simulator produces:
//! 0x0237 is a healthy drive in Operation enabled.

/// Controlword "Shutdown" (transitions 2, 6, 8): -> Ready to switch on.
pub const CW_SHUTDOWN: u16 = 0x0006;
/// Controlword "Switch on" (transition 3): -> Switched on. Same bits as "Disable operation" (5).
pub const CW_SWITCH_ON: u16 = 0x0007;
/// Controlword "Enable operation" (transitions 4, 16; from Ready to switch on: 3 + 4).
pub const CW_ENABLE_OPERATION: u16 = 0x000F;
/// Controlword bit 8 "Halt": in Operation enabled the drive stops as its halt option code
/// 0x605D says (1..=4: slow down on the slow-down ramp / quick-stop ramp / current / voltage
/// limit) and holds, **staying in Operation enabled**; clearing the bit resumes the mode of
/// operation. A temporary stop, unlike quick stop.
pub const CW_HALT_BIT: u16 = 1 << 8;
/// Controlword "Enable operation" with Halt (0x010F): the drives stop and hold, enabled.
pub const CW_HALT: u16 = CW_ENABLE_OPERATION | CW_HALT_BIT;
/// Controlword "Quick stop" (transitions 7, 10, 11): bit 2 is active low.
pub const CW_QUICK_STOP: u16 = 0x0002;
/// Controlword "Disable voltage" (transitions 7, 9, 10, 12): power stage off at once.
pub const CW_DISABLE_VOLTAGE: u16 = 0x0000;
/// Controlword "Fault reset" (transition 15): acts on the **rising edge** of bit 7.
pub const CW_FAULT_RESET: u16 = 0x0080;

/// Statusword bit 9: remote (the drive is controlled over the fieldbus).
pub const SW_REMOTE: u16 = 1 << 9;
/// Statusword bit 10: target reached; with Halt set, "the axis has stopped" (CiA 402).
pub const SW_TARGET_REACHED: u16 = 1 << 10;
/// Statusword bit 4: voltage enabled.
pub const SW_VOLTAGE_ENABLED: u16 = 1 << 4;
/// Statusword bit 3: fault.
pub const SW_FAULT: u16 = 1 << 3;

/// Feedback `state` code for "no valid statusword yet" ([`microhand_types::sample::DriveFeedback::state`]).
pub const STATE_UNKNOWN: u8 = 0xFF;

/// The CiA 402 power states. The discriminant is the code carried in
/// [`microhand_types::sample::DriveFeedback::state`] ([`STATE_UNKNOWN`] when none).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum State402 {
    /// Not ready to switch on (self test after power up).
    NotReadyToSwitchOn = 0,
    /// Switch on disabled: power stage off, waiting for "Shutdown".
    SwitchOnDisabled = 1,
    /// Ready to switch on.
    ReadyToSwitchOn = 2,
    /// Switched on: power stage on, no torque.
    SwitchedOn = 3,
    /// Operation enabled: the drive follows the target.
    OperationEnabled = 4,
    /// Quick stop active: decelerating on the quick-stop ramp.
    QuickStopActive = 5,
    /// Fault reaction active.
    FaultReactionActive = 6,
    /// Fault: power stage off, latched until a fault reset (rising edge of controlword bit 7).
    Fault = 7,
}

impl State402 {
    /// All states, discriminant order.
    pub const ALL: [Self; 8] = [
        Self::NotReadyToSwitchOn,
        Self::SwitchOnDisabled,
        Self::ReadyToSwitchOn,
        Self::SwitchedOn,
        Self::OperationEnabled,
        Self::QuickStopActive,
        Self::FaultReactionActive,
        Self::Fault,
    ];

    /// Decodes the statusword (bits 0..6) with the CiA 402 masks; `None` for a pattern that is no
    /// state (e.g. `x00 0001`), which the master treats as "unknown" (no transition attempted).
    pub const fn from_statusword(sw: u16) -> Option<Self> {
        let m4f = sw & 0x4F;
        let m6f = sw & 0x6F;
        if m4f == 0x00 {
            Some(Self::NotReadyToSwitchOn)
        } else if m4f == 0x40 {
            Some(Self::SwitchOnDisabled)
        } else if m6f == 0x21 {
            Some(Self::ReadyToSwitchOn)
        } else if m6f == 0x23 {
            Some(Self::SwitchedOn)
        } else if m6f == 0x27 {
            Some(Self::OperationEnabled)
        } else if m6f == 0x07 {
            Some(Self::QuickStopActive)
        } else if m4f == 0x0F {
            Some(Self::FaultReactionActive)
        } else if m4f == 0x08 {
            Some(Self::Fault)
        } else {
            None
        }
    }

    /// The statusword a simulated drive reports in this state: remote (bit 9) set, voltage
    /// enabled (bit 4) while the power stage is on. Operation enabled = 0x0237.
    pub const fn statusword(self) -> u16 {
        SW_REMOTE
            | match self {
                Self::NotReadyToSwitchOn => 0x00,
                Self::SwitchOnDisabled => 0x40,
                Self::ReadyToSwitchOn => 0x31,
                Self::SwitchedOn => 0x33,
                Self::OperationEnabled => 0x37,
                Self::QuickStopActive => 0x17,
                Self::FaultReactionActive => 0x1F,
                Self::Fault => 0x08,
            }
    }

    /// From the feedback code (the discriminant); `None` for [`STATE_UNKNOWN`] and others.
    pub const fn from_code(code: u8) -> Option<Self> {
        if (code as usize) < Self::ALL.len() {
            Some(Self::ALL[code as usize])
        } else {
            None
        }
    }

    /// The feedback code of an optional state.
    pub const fn code(state: Option<Self>) -> u8 {
        match state {
            Some(s) => s as u8,
            None => STATE_UNKNOWN,
        }
    }

    /// True in Fault or Fault reaction active.
    pub const fn is_fault(self) -> bool {
        matches!(self, Self::Fault | Self::FaultReactionActive)
    }

    /// Name as in CiA 402 (for logs).
    pub const fn name(self) -> &'static str {
        match self {
            Self::NotReadyToSwitchOn => "NotReadyToSwitchOn",
            Self::SwitchOnDisabled => "SwitchOnDisabled",
            Self::ReadyToSwitchOn => "ReadyToSwitchOn",
            Self::SwitchedOn => "SwitchedOn",
            Self::OperationEnabled => "OperationEnabled",
            Self::QuickStopActive => "QuickStopActive",
            Self::FaultReactionActive => "FaultReactionActive",
            Self::Fault => "Fault",
        }
    }
}

/// A device-side command decoded from the controlword (CiA 402 table "device control commands";
/// fault reset is edge-triggered and handled separately, see [`fault_reset_edge`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command {
    /// `0xxx x110`.
    Shutdown,
    /// `0xxx 0111` (also "Disable operation").
    SwitchOn,
    /// `0xxx 1111`.
    EnableOperation,
    /// `0xxx xx0x`.
    DisableVoltage,
    /// `0xxx x01x`.
    QuickStop,
}

impl Command {
    /// Decodes the controlword; `None` when bit 7 (fault reset) is set or the pattern is no command.
    pub const fn decode(cw: u16) -> Option<Self> {
        if cw & 0x80 != 0 {
            None
        } else if cw & 0x02 == 0 {
            Some(Self::DisableVoltage)
        } else if cw & 0x06 == 0x02 {
            Some(Self::QuickStop)
        } else if cw & 0x07 == 0x06 {
            Some(Self::Shutdown)
        } else if cw & 0x0F == 0x07 {
            Some(Self::SwitchOn)
        } else if cw & 0x0F == 0x0F {
            Some(Self::EnableOperation)
        } else {
            None
        }
    }
}

/// True when `cw` has a rising edge of bit 7 (fault reset, transition 15) relative to `prev`.
pub const fn fault_reset_edge(prev: u16, cw: u16) -> bool {
    prev & CW_FAULT_RESET == 0 && cw & CW_FAULT_RESET != 0
}

/// The controlword the master sends to walk a drive from `state` towards Operation enabled, one
/// transition per cycle, judged from the reported state (not by timing):
/// Switch on disabled -> 0x06, Ready to switch on -> 0x07, Switched on -> 0x0F, Operation enabled
/// -> 0x0F (stay). Quick stop active -> 0x06: with quick-stop option code 0x605A = 2 the drive
/// leaves Quick stop active by itself once stopped (to Switch on disabled) and 0x06 then continues
/// the walk. Not ready / fault states -> 0x00 and wait: a fault is never reset automatically.
pub const fn enable_step(state: State402) -> u16 {
    match state {
        State402::SwitchOnDisabled | State402::QuickStopActive => CW_SHUTDOWN,
        State402::ReadyToSwitchOn => CW_SWITCH_ON,
        State402::SwitchedOn | State402::OperationEnabled => CW_ENABLE_OPERATION,
        State402::NotReadyToSwitchOn | State402::FaultReactionActive | State402::Fault => {
            CW_DISABLE_VOLTAGE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn statusword_decoding_table() {
        // (statusword, state): the table of the notes, with don't-care bits both ways.
        let table: [(u16, Option<State402>); 20] = [
            (0x0000, Some(State402::NotReadyToSwitchOn)),
            (0x0220, Some(State402::NotReadyToSwitchOn)),
            (0x0040, Some(State402::SwitchOnDisabled)),
            (0x0250, Some(State402::SwitchOnDisabled)),
            (0x0260, Some(State402::SwitchOnDisabled)),
            (0x0021, Some(State402::ReadyToSwitchOn)),
            (0x0231, Some(State402::ReadyToSwitchOn)),
            (0x0023, Some(State402::SwitchedOn)),
            (0x0233, Some(State402::SwitchedOn)),
            (0x0027, Some(State402::OperationEnabled)),
            (0x0237, Some(State402::OperationEnabled)),
            (0x1637, Some(State402::OperationEnabled)),
            (0x0007, Some(State402::QuickStopActive)),
            (0x0217, Some(State402::QuickStopActive)),
            (0x000F, Some(State402::FaultReactionActive)),
            (0x003F, Some(State402::FaultReactionActive)),
            (0x0008, Some(State402::Fault)),
            (0x0238, Some(State402::Fault)),
            (0x0001, None),
            (0x0061, None),
        ];
        for (sw, want) in table {
            assert_eq!(State402::from_statusword(sw), want, "statusword {sw:#06x}");
        }
    }

    #[test]
    fn simulator_statuswords_decode_to_themselves() {
        for s in State402::ALL {
            let sw = s.statusword();
            assert_ne!(sw & SW_REMOTE, 0);
            assert_eq!(State402::from_statusword(sw), Some(s), "{}", s.name());
            assert_eq!(State402::from_code(s as u8), Some(s));
        }
        assert_eq!(State402::OperationEnabled.statusword(), 0x0237);
        assert_eq!(State402::from_code(STATE_UNKNOWN), None);
        assert_eq!(State402::code(None), STATE_UNKNOWN);
    }

    #[test]
    fn controlword_commands() {
        assert_eq!(Command::decode(CW_SHUTDOWN), Some(Command::Shutdown));
        assert_eq!(Command::decode(CW_SWITCH_ON), Some(Command::SwitchOn));
        assert_eq!(
            Command::decode(CW_ENABLE_OPERATION),
            Some(Command::EnableOperation)
        );
        assert_eq!(Command::decode(CW_QUICK_STOP), Some(Command::QuickStop));
        // Halt (bit 8) does not change the device command: still Enable operation.
        assert_eq!(CW_HALT, 0x010F);
        assert_eq!(Command::decode(CW_HALT), Some(Command::EnableOperation));
        assert_eq!(
            State402::from_statusword(State402::OperationEnabled.statusword() | SW_TARGET_REACHED),
            Some(State402::OperationEnabled)
        );
        assert_eq!(Command::decode(0x000B), Some(Command::QuickStop));
        assert_eq!(
            Command::decode(CW_DISABLE_VOLTAGE),
            Some(Command::DisableVoltage)
        );
        assert_eq!(Command::decode(CW_FAULT_RESET), None);
        assert!(fault_reset_edge(0x00, 0x80));
        assert!(!fault_reset_edge(0x80, 0x80));
        assert!(!fault_reset_edge(0x80, 0x06));
    }

    #[test]
    fn enable_walk() {
        assert_eq!(enable_step(State402::SwitchOnDisabled), 0x06);
        assert_eq!(enable_step(State402::ReadyToSwitchOn), 0x07);
        assert_eq!(enable_step(State402::SwitchedOn), 0x0F);
        assert_eq!(enable_step(State402::OperationEnabled), 0x0F);
        assert_eq!(enable_step(State402::QuickStopActive), 0x06);
        assert_eq!(enable_step(State402::Fault), 0x00);
    }
}
