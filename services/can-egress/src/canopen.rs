//! The CiA 301 subset we speak: NMT, SYNC, EMCY, heartbeat and the fixed PDO1 layouts.
//!
//! COB-IDs follow the CiA 301 pre-defined connection set (11-bit id = 4-bit function code +
//! 7-bit node id): NMT 0x000, SYNC 0x080 (object 0x1005), EMCY 0x080 + node (0x1014),
//! TPDO1 0x180 + node (0x1800/0x1A00), RPDO1 0x200 + node (0x1400/0x1600), heartbeat / boot-up
//! 0x700 + node (0x1017 producer time).
//!
//! The PDO mappings are fixed, not read from the drive by SDO: they must be configured on every
//! drive as
//! * RPDO1 (master -> drive): controlword 0x6040 (u16 LE) + target position 0x607A (i32 LE), 6 bytes,
//!   transmission type 1 (synchronous: applied at the next SYNC);
//! * TPDO1 (drive -> master): statusword 0x6041 (u16 LE) + position actual value 0x6064 (i32 LE),
//!   6 bytes, transmission type 1 (sent on every SYNC).
//!
//! A 6-byte PDO costs 115 bit worst case against 135 for 8 bytes (see [`crate::busload`]).
//! Decoders return a typed [`DecodeError`] for a wrong length or identifier: a malformed packet
//! is dropped and counted, never acted upon.

use crate::frame::CanFrame;

/// NMT node control (master -> all), 2 bytes `[command specifier, node id]`.
pub const COB_NMT: u16 = 0x000;
/// SYNC (object 0x1005), DLC 0 (0x1019 SYNC counter overflow = 0).
pub const COB_SYNC: u16 = 0x080;
/// EMCY base: EMCY of node n is `COB_EMCY + n` (object 0x1014).
pub const COB_EMCY: u16 = 0x080;
/// TPDO1 base (drive -> master).
pub const COB_TPDO1: u16 = 0x180;
/// RPDO1 base (master -> drive).
pub const COB_RPDO1: u16 = 0x200;
/// Heartbeat / boot-up base (object 0x1017 producer heartbeat time).
pub const COB_HEARTBEAT: u16 = 0x700;

/// Highest CANopen node id.
pub const MAX_NODE_ID: u8 = 127;
/// Length of RPDO1 and TPDO1, bytes.
pub const PDO1_LEN: usize = 6;
/// Length of an EMCY frame, bytes.
pub const EMCY_LEN: usize = 8;

/// EMCY error code 0x0000: error reset / no error.
pub const EMCY_NO_ERROR: u16 = 0x0000;
/// EMCY error code 0x8100: communication, generic.
pub const EMCY_COMMUNICATION: u16 = 0x8100;
/// EMCY error code 0x8130: life guard or heartbeat error (our drive sim: SYNC lost).
pub const EMCY_HEARTBEAT: u16 = 0x8130;
/// EMCY error code 0x8210: PDO not processed due to length error.
pub const EMCY_PDO_LENGTH: u16 = 0x8210;
/// EMCY error code 0x8250: RPDO timeout.
pub const EMCY_RPDO_TIMEOUT: u16 = 0x8250;
/// Error register (0x1001) bit 0: generic error.
pub const ERROR_REGISTER_GENERIC: u8 = 0x01;
/// Error register (0x1001) bit 4: communication error.
pub const ERROR_REGISTER_COMMUNICATION: u8 = 0x10;

/// True for a valid CANopen node id, 1..=127 (0 addresses all nodes in NMT only).
pub const fn is_node_id(node: u8) -> bool {
    node >= 1 && node <= MAX_NODE_ID
}

/// COB-ID of node `node`'s EMCY.
pub const fn emcy_id(node: u8) -> u16 {
    COB_EMCY + (node & 0x7F) as u16
}

/// COB-ID of node `node`'s TPDO1.
pub const fn tpdo1_id(node: u8) -> u16 {
    COB_TPDO1 + (node & 0x7F) as u16
}

/// COB-ID of node `node`'s RPDO1.
pub const fn rpdo1_id(node: u8) -> u16 {
    COB_RPDO1 + (node & 0x7F) as u16
}

/// COB-ID of node `node`'s heartbeat.
pub const fn heartbeat_id(node: u8) -> u16 {
    COB_HEARTBEAT + (node & 0x7F) as u16
}

/// A received frame that does not match the layout of its COB-ID (malformed packet).
///
/// Safety reaction: the frame is ignored and counted; the caller logs it. A drive whose TPDOs are
/// all malformed looks silent and is handled as a lost drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Data length differs from the fixed layout. Reaction: frame ignored, counted.
    #[error("frame {id:#05x}: length {got}, expected {expected}")]
    WrongLength {
        /// COB-ID.
        id: u16,
        /// Layout length.
        expected: u8,
        /// Received length.
        got: u8,
    },
    /// A decoder was called with a frame of another object. Reaction: frame ignored, counted.
    #[error("frame {id:#05x} is not a {expected}")]
    WrongId {
        /// COB-ID.
        id: u16,
        /// What the decoder expected.
        expected: &'static str,
    },
    /// NMT command specifier not in CiA 301. Reaction: frame ignored.
    #[error("unknown NMT command specifier {0:#04x}")]
    UnknownNmtCommand(u8),
    /// Heartbeat state byte not in CiA 301. Reaction: frame ignored.
    #[error("unknown heartbeat state {0:#04x}")]
    UnknownNmtState(u8),
}

/// NMT command specifiers (CiA 301 §7.2.8.3.1.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum NmtCommand {
    /// Start remote node: -> Operational (PDOs exchanged).
    Start = 0x01,
    /// Stop remote node: -> Stopped.
    Stop = 0x02,
    /// Enter pre-operational: PDOs stop.
    EnterPreOperational = 0x80,
    /// Reset node (application and communication).
    ResetNode = 0x81,
    /// Reset communication.
    ResetCommunication = 0x82,
}

impl NmtCommand {
    /// From the command specifier byte.
    pub const fn from_u8(cs: u8) -> Option<Self> {
        match cs {
            0x01 => Some(Self::Start),
            0x02 => Some(Self::Stop),
            0x80 => Some(Self::EnterPreOperational),
            0x81 => Some(Self::ResetNode),
            0x82 => Some(Self::ResetCommunication),
            _ => None,
        }
    }
}

/// NMT states as carried in the heartbeat byte (CiA 301 §7.2.8.3.2.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum NmtState {
    /// Boot-up message (sent once after reset, then Pre-operational).
    BootUp = 0x00,
    /// Stopped.
    Stopped = 0x04,
    /// Operational: PDOs are exchanged.
    Operational = 0x05,
    /// Pre-operational: SDO only, no PDO.
    PreOperational = 0x7F,
}

impl NmtState {
    /// From the heartbeat byte (bit 7, the toggle bit of node guarding, is ignored).
    pub const fn from_u8(b: u8) -> Option<Self> {
        match b & 0x7F {
            0x00 => Some(Self::BootUp),
            0x04 => Some(Self::Stopped),
            0x05 => Some(Self::Operational),
            0x7F => Some(Self::PreOperational),
            _ => None,
        }
    }
}

/// An NMT node-control frame: `node` = 0 addresses every node.
pub const fn nmt(command: NmtCommand, node: u8) -> CanFrame {
    CanFrame::from_valid(COB_NMT, 2, [command as u8, node & 0x7F, 0, 0, 0, 0, 0, 0])
}

/// The SYNC frame, DLC 0 (no counter: 0x1019 = 0).
pub const fn sync() -> CanFrame {
    CanFrame::from_valid(COB_SYNC, 0, [0; 8])
}

/// A heartbeat (or, with [`NmtState::BootUp`], boot-up) frame of node `node`.
pub const fn heartbeat(node: u8, state: NmtState) -> CanFrame {
    CanFrame::from_valid(heartbeat_id(node), 1, [state as u8, 0, 0, 0, 0, 0, 0, 0])
}

/// An emergency object (EMCY, 0x1014): error code (LE), error register 0x1001, 5 manufacturer bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Emcy {
    /// Error code (CiA 301 table 21 / CiA 402), e.g. [`EMCY_HEARTBEAT`].
    pub error_code: u16,
    /// Error register (object 0x1001).
    pub error_register: u8,
    /// Manufacturer-specific bytes 3..8.
    pub manufacturer: [u8; 5],
}

impl Emcy {
    /// True for the "error reset / no error" EMCY (code 0x0000).
    pub const fn is_reset(&self) -> bool {
        self.error_code == EMCY_NO_ERROR
    }

    /// The EMCY frame of node `node`.
    pub const fn encode(&self, node: u8) -> CanFrame {
        let c = self.error_code.to_le_bytes();
        let m = self.manufacturer;
        CanFrame::from_valid(
            emcy_id(node),
            EMCY_LEN as u8,
            [
                c[0],
                c[1],
                self.error_register,
                m[0],
                m[1],
                m[2],
                m[3],
                m[4],
            ],
        )
    }

    /// Decodes an EMCY frame (any node).
    pub fn decode(f: &CanFrame) -> Result<(u8, Self), DecodeError> {
        let node = (f.id() & 0x7F) as u8;
        if f.id() & !0x7F != COB_EMCY || node == 0 {
            return Err(DecodeError::WrongId {
                id: f.id(),
                expected: "EMCY",
            });
        }
        let d = exact(f, EMCY_LEN)?;
        Ok((
            node,
            Self {
                error_code: u16::from_le_bytes([d[0], d[1]]),
                error_register: d[2],
                manufacturer: [d[3], d[4], d[5], d[6], d[7]],
            },
        ))
    }
}

/// RPDO1: controlword 0x6040 + target position 0x607A.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Rpdo1 {
    /// Controlword (0x6040).
    pub controlword: u16,
    /// Target position (0x607A), counts.
    pub target: i32,
}

impl Rpdo1 {
    /// The RPDO1 frame for node `node`.
    pub const fn encode(&self, node: u8) -> CanFrame {
        let c = self.controlword.to_le_bytes();
        let t = self.target.to_le_bytes();
        CanFrame::from_valid(
            rpdo1_id(node),
            PDO1_LEN as u8,
            [c[0], c[1], t[0], t[1], t[2], t[3], 0, 0],
        )
    }

    /// Decodes an RPDO1 frame (any node) into (node, pdo).
    pub fn decode(f: &CanFrame) -> Result<(u8, Self), DecodeError> {
        let node = node_of(f, COB_RPDO1, "RPDO1")?;
        let d = exact(f, PDO1_LEN)?;
        Ok((
            node,
            Self {
                controlword: u16::from_le_bytes([d[0], d[1]]),
                target: i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
            },
        ))
    }
}

/// TPDO1: statusword 0x6041 + position actual value 0x6064.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Tpdo1 {
    /// Statusword (0x6041).
    pub statusword: u16,
    /// Position actual value (0x6064), counts.
    pub actual: i32,
}

impl Tpdo1 {
    /// The TPDO1 frame of node `node`.
    pub const fn encode(&self, node: u8) -> CanFrame {
        let s = self.statusword.to_le_bytes();
        let a = self.actual.to_le_bytes();
        CanFrame::from_valid(
            tpdo1_id(node),
            PDO1_LEN as u8,
            [s[0], s[1], a[0], a[1], a[2], a[3], 0, 0],
        )
    }

    /// Decodes a TPDO1 frame (any node) into (node, pdo).
    pub fn decode(f: &CanFrame) -> Result<(u8, Self), DecodeError> {
        let node = node_of(f, COB_TPDO1, "TPDO1")?;
        let d = exact(f, PDO1_LEN)?;
        Ok((
            node,
            Self {
                statusword: u16::from_le_bytes([d[0], d[1]]),
                actual: i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
            },
        ))
    }
}

fn node_of(f: &CanFrame, base: u16, what: &'static str) -> Result<u8, DecodeError> {
    let node = (f.id() & 0x7F) as u8;
    if f.id() & !0x7F != base || node == 0 {
        return Err(DecodeError::WrongId {
            id: f.id(),
            expected: what,
        });
    }
    Ok(node)
}

fn exact(f: &CanFrame, len: usize) -> Result<&[u8], DecodeError> {
    if f.len() != len {
        return Err(DecodeError::WrongLength {
            id: f.id(),
            expected: len as u8,
            got: f.len() as u8,
        });
    }
    Ok(f.data())
}

/// A received frame, classified by COB-ID and decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Message {
    /// NMT node control; `node` 0 = all nodes.
    Nmt {
        /// Command.
        command: NmtCommand,
        /// Addressed node (0 = broadcast).
        node: u8,
    },
    /// SYNC.
    Sync,
    /// EMCY of `node`.
    Emcy {
        /// Producer node.
        node: u8,
        /// Content.
        emcy: Emcy,
    },
    /// TPDO1 of `node`.
    Tpdo1 {
        /// Producer node.
        node: u8,
        /// Content.
        pdo: Tpdo1,
    },
    /// RPDO1 for `node`.
    Rpdo1 {
        /// Consumer node.
        node: u8,
        /// Content.
        pdo: Rpdo1,
    },
    /// Heartbeat (or boot-up, state [`NmtState::BootUp`]) of `node`.
    Heartbeat {
        /// Producer node.
        node: u8,
        /// Reported NMT state.
        state: NmtState,
    },
    /// Any other identifier (SDO, other PDOs, foreign traffic): not ours, ignored.
    Other {
        /// COB-ID.
        id: u16,
    },
}

impl Message {
    /// Classifies and decodes a frame. Length errors of our objects are [`DecodeError`]s.
    pub fn decode(f: &CanFrame) -> Result<Self, DecodeError> {
        let id = f.id();
        let node = (id & 0x7F) as u8;
        match (id & !0x7F, node) {
            (COB_NMT, 0) => {
                let d = exact(f, 2)?;
                let command =
                    NmtCommand::from_u8(d[0]).ok_or(DecodeError::UnknownNmtCommand(d[0]))?;
                Ok(Self::Nmt {
                    command,
                    node: d[1],
                })
            }
            (COB_SYNC, 0) => {
                // DLC 0 is what we send (0x1019 = 0); DLC 1 (a SYNC counter) is accepted too.
                if f.len() > 1 {
                    return Err(DecodeError::WrongLength {
                        id,
                        expected: 0,
                        got: f.len() as u8,
                    });
                }
                Ok(Self::Sync)
            }
            (COB_EMCY, _) => Emcy::decode(f).map(|(node, emcy)| Self::Emcy { node, emcy }),
            (COB_TPDO1, n) if n != 0 => {
                Tpdo1::decode(f).map(|(node, pdo)| Self::Tpdo1 { node, pdo })
            }
            (COB_RPDO1, n) if n != 0 => {
                Rpdo1::decode(f).map(|(node, pdo)| Self::Rpdo1 { node, pdo })
            }
            (COB_HEARTBEAT, n) if n != 0 => {
                let d = exact(f, 1)?;
                let state = NmtState::from_u8(d[0]).ok_or(DecodeError::UnknownNmtState(d[0]))?;
                Ok(Self::Heartbeat { node, state })
            }
            _ => Ok(Self::Other { id }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn cob_ids() {
        assert_eq!(emcy_id(1), 0x081);
        assert_eq!(tpdo1_id(3), 0x183);
        assert_eq!(rpdo1_id(2), 0x202);
        assert_eq!(heartbeat_id(127), 0x77F);
        assert!(is_node_id(1) && is_node_id(127) && !is_node_id(0) && !is_node_id(128));
    }

    #[test]
    fn fixed_frames() {
        let f = nmt(NmtCommand::Start, 1);
        assert_eq!((f.id(), f.data()), (0x000, &[0x01, 0x01][..]));
        let s = sync();
        assert_eq!((s.id(), s.len()), (0x080, 0));
        let h = heartbeat(2, NmtState::Operational);
        assert_eq!((h.id(), h.data()), (0x702, &[0x05][..]));
        assert_eq!(Message::decode(&s), Ok(Message::Sync));
        assert_eq!(
            Message::decode(&f),
            Ok(Message::Nmt {
                command: NmtCommand::Start,
                node: 1
            })
        );
        assert_eq!(
            Message::decode(&heartbeat(5, NmtState::BootUp)),
            Ok(Message::Heartbeat {
                node: 5,
                state: NmtState::BootUp
            })
        );
    }

    #[test]
    fn pdo_layout_matches_the_notes() {
        // cantools example of the notes: RPDO1 {Controlword 0x0F, TargetPosition 123456} -> 0f0040e20100.
        let f = Rpdo1 {
            controlword: 0x0F,
            target: 123_456,
        }
        .encode(1);
        assert_eq!(f.id(), 0x201);
        assert_eq!(f.data(), &[0x0F, 0x00, 0x40, 0xE2, 0x01, 0x00]);
        let t = Tpdo1 {
            statusword: 0x0237,
            actual: -5,
        }
        .encode(1);
        assert_eq!(t.data(), &[0x37, 0x02, 0xFB, 0xFF, 0xFF, 0xFF]);
    }

    #[test]
    fn emcy_example_of_the_notes() {
        // `081#3081110000000000`: 0x8130, register 0x11.
        let e = Emcy {
            error_code: EMCY_HEARTBEAT,
            error_register: ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION,
            manufacturer: [0; 5],
        };
        let f = e.encode(1);
        assert_eq!(f.id(), 0x081);
        assert_eq!(f.data(), &[0x30, 0x81, 0x11, 0, 0, 0, 0, 0]);
        assert_eq!(Emcy::decode(&f), Ok((1, e)));
        assert_eq!(Message::decode(&f), Ok(Message::Emcy { node: 1, emcy: e }));
    }

    #[test]
    fn malformed_packets_are_typed_errors() {
        let short = CanFrame::new(0x181, &[0x37, 0x02, 0]).unwrap();
        assert_eq!(
            Tpdo1::decode(&short),
            Err(DecodeError::WrongLength {
                id: 0x181,
                expected: 6,
                got: 3
            })
        );
        assert!(matches!(
            Message::decode(&short),
            Err(DecodeError::WrongLength { .. })
        ));
        let wrong = CanFrame::new(0x281, &[0; 6]).unwrap();
        assert!(matches!(
            Tpdo1::decode(&wrong),
            Err(DecodeError::WrongId { .. })
        ));
        assert!(matches!(
            Rpdo1::decode(&short),
            Err(DecodeError::WrongId { .. })
        ));
        let emcy7 = CanFrame::new(0x081, &[0; 7]).unwrap();
        assert!(matches!(
            Emcy::decode(&emcy7),
            Err(DecodeError::WrongLength { .. })
        ));
        let sync2 = CanFrame::new(0x080, &[0, 0]).unwrap();
        assert!(Message::decode(&sync2).is_err());
        let nmt_bad = CanFrame::new(0x000, &[0x05, 0]).unwrap();
        assert_eq!(
            Message::decode(&nmt_bad),
            Err(DecodeError::UnknownNmtCommand(5))
        );
        let hb_bad = CanFrame::new(0x701, &[0x33]).unwrap();
        assert_eq!(
            Message::decode(&hb_bad),
            Err(DecodeError::UnknownNmtState(0x33))
        );
        let sdo = CanFrame::new(0x581, &[0; 8]).unwrap();
        assert_eq!(Message::decode(&sdo), Ok(Message::Other { id: 0x581 }));
    }

    proptest! {
        #[test]
        fn pdo_round_trip(node in 1u8..=127, cw in any::<u16>(), pos in any::<i32>()) {
            let r = Rpdo1 { controlword: cw, target: pos };
            prop_assert_eq!(Rpdo1::decode(&r.encode(node)), Ok((node, r)));
            let t = Tpdo1 { statusword: cw, actual: pos };
            prop_assert_eq!(Tpdo1::decode(&t.encode(node)), Ok((node, t)));
            prop_assert_eq!(Message::decode(&t.encode(node)), Ok(Message::Tpdo1 { node, pdo: t }));
        }

        #[test]
        fn decode_never_panics(id in 0u16..=0x7FF, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let f = CanFrame::new(id, &data).unwrap();
            let _ = Message::decode(&f);
        }
    }
}
