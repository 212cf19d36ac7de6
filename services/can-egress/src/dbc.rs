//! Decoding frames with a DBC file, `config/microhand-cia402.dbc` in particular.
//!
//! Why: the DBC is the outside description of our bus (cantools, SavvyCAN, python-can read it).
//! Decoding our own candump logs with it, rather than with [`crate::canopen`], checks that the
//! file and the encoder agree, and lets an integration test compare the logged targets with what
//! the tendon allocation published. Parsing uses the `can-dbc` crate (AST only); the signal
//! extraction (start bit, size, Intel/Motorola byte order, sign, factor, offset) is ours.
//! Start-up / test use: allocates freely.

use crate::candump;
use crate::frame::CanFrame;
use std::path::Path;

/// The DBC that describes the MicroHand buses, relative to the workspace root.
pub const MICROHAND_DBC: &str = "config/microhand-cia402.dbc";

/// A DBC that cannot be loaded or a frame that cannot be decoded.
///
/// Safety reaction: none, this is an offline / test tool; the caller reports the error.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DbcError {
    /// The file could not be read.
    #[error("cannot read DBC {path}: {message}")]
    Io {
        /// File path.
        path: String,
        /// OS error text.
        message: String,
    },
    /// The text is not a valid DBC.
    #[error("DBC parse error: {0}")]
    Parse(String),
    /// A signal that this decoder cannot handle (wider than 64 bits, outside its message).
    #[error("DBC message {message}, signal {signal}: {reason}")]
    BadSignal {
        /// Message name.
        message: String,
        /// Signal name.
        signal: String,
        /// Why.
        reason: &'static str,
    },
    /// No message with this identifier.
    #[error("no DBC message with id {0:#05x}")]
    UnknownId(u16),
    /// The frame is shorter than the message's signals need.
    #[error("frame {id:#05x} has {got} bytes, DBC message needs {expected}")]
    WrongLength {
        /// Identifier.
        id: u16,
        /// DBC message size.
        expected: usize,
        /// Frame length.
        got: usize,
    },
    /// A candump log line did not parse.
    #[error("candump log line {line}: {source}")]
    Log {
        /// 1-based line number.
        line: usize,
        /// The parse error.
        source: candump::CandumpError,
    },
}

/// One signal of a message.
#[derive(Debug, Clone, PartialEq)]
pub struct DbcSignal {
    /// Name.
    pub name: String,
    /// Start bit as written in the DBC (LSB for Intel, MSB in sawtooth numbering for Motorola).
    pub start_bit: u32,
    /// Size, bits (1..=64).
    pub size: u32,
    /// `@1` Intel (little endian) when true, `@0` Motorola otherwise.
    pub little_endian: bool,
    /// `-` signed two's complement when true.
    pub signed: bool,
    /// Physical = raw x factor + offset.
    pub factor: f64,
    /// Offset.
    pub offset: f64,
    /// Unit.
    pub unit: String,
    /// `VAL_` names.
    pub values: Vec<(i64, String)>,
}

impl DbcSignal {
    /// The raw value (sign-extended when signed), or `None` if the frame is too short.
    pub fn raw(&self, data: &[u8]) -> Option<i64> {
        let bit = |pos: u32| -> Option<u64> {
            let byte = data.get((pos / 8) as usize)?;
            Some(u64::from((byte >> (pos % 8)) & 1))
        };
        let mut v: u64 = 0;
        if self.little_endian {
            for i in 0..self.size {
                v |= bit(self.start_bit + i)? << i;
            }
        } else {
            let mut pos = self.start_bit;
            for _ in 0..self.size {
                v = (v << 1) | bit(pos)?;
                pos = if pos.is_multiple_of(8) {
                    pos + 15
                } else {
                    pos - 1
                };
            }
        }
        if self.signed && self.size < 64 && (v >> (self.size - 1)) & 1 == 1 {
            v |= u64::MAX << self.size;
        }
        // Unsigned values above i64::MAX do not occur in our DBC (at most 40 bits).
        Some(v as i64)
    }

    /// The physical value, raw x factor + offset.
    pub fn decode(&self, data: &[u8]) -> Option<f64> {
        self.raw(data).map(|r| r as f64 * self.factor + self.offset)
    }

    /// The `VAL_` name of a raw value.
    pub fn value_name(&self, raw: i64) -> Option<&str> {
        self.values
            .iter()
            .find(|(v, _)| *v == raw)
            .map(|(_, n)| n.as_str())
    }

    /// Bytes the signal needs.
    fn bytes_needed(&self) -> Option<u32> {
        if self.little_endian {
            Some((self.start_bit + self.size).div_ceil(8))
        } else {
            let mut pos = self.start_bit;
            let mut max = pos;
            for _ in 1..self.size {
                pos = if pos.is_multiple_of(8) {
                    pos + 15
                } else {
                    pos.checked_sub(1)?
                };
                max = max.max(pos);
            }
            Some(max / 8 + 1)
        }
    }
}

/// One message.
#[derive(Debug, Clone, PartialEq)]
pub struct DbcMessage {
    /// 11-bit identifier.
    pub id: u16,
    /// Name.
    pub name: String,
    /// Size, bytes.
    pub size: usize,
    /// Signals, file order.
    pub signals: Vec<DbcSignal>,
}

impl DbcMessage {
    /// The signal called `name`.
    pub fn signal(&self, name: &str) -> Option<&DbcSignal> {
        self.signals.iter().find(|s| s.name == name)
    }
}

/// A parsed DBC, reduced to what decoding needs.
#[derive(Debug, Clone, PartialEq)]
pub struct Dbc {
    messages: Vec<DbcMessage>,
}

/// Reads and parses a DBC file.
pub fn load_dbc(path: impl AsRef<Path>) -> Result<Dbc, DbcError> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| DbcError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    Dbc::parse(&text)
}

impl Dbc {
    /// Parses DBC text. Extended-id messages are skipped (none in ours).
    pub fn parse(text: &str) -> Result<Self, DbcError> {
        let ast = can_dbc::Dbc::try_from(text).map_err(|e| DbcError::Parse(e.to_string()))?;
        let mut messages = Vec::with_capacity(ast.messages.len());
        for m in &ast.messages {
            let can_dbc::MessageId::Standard(id) = m.id else {
                continue;
            };
            let mut signals = Vec::with_capacity(m.signals.len());
            for s in &m.signals {
                let bad = |reason| DbcError::BadSignal {
                    message: m.name.clone(),
                    signal: s.name.clone(),
                    reason,
                };
                let start_bit =
                    u32::try_from(s.start_bit).map_err(|_| bad("start bit too large"))?;
                let size = u32::try_from(s.size).map_err(|_| bad("size too large"))?;
                if !(1..=64).contains(&size) {
                    return Err(bad("size must be 1..=64 bits"));
                }
                let values = ast
                    .value_descriptions_for_signal(m.id, &s.name)
                    .map(|v| v.iter().map(|d| (d.id, d.description.clone())).collect())
                    .unwrap_or_default();
                let sig = DbcSignal {
                    name: s.name.clone(),
                    start_bit,
                    size,
                    little_endian: s.byte_order == can_dbc::ByteOrder::LittleEndian,
                    signed: s.value_type == can_dbc::ValueType::Signed,
                    factor: s.factor,
                    offset: s.offset,
                    unit: s.unit.clone(),
                    values,
                };
                match sig.bytes_needed() {
                    Some(n) if u64::from(n) <= m.size => {}
                    _ => return Err(bad("signal lies outside its message")),
                }
                signals.push(sig);
            }
            messages.push(DbcMessage {
                id,
                name: m.name.clone(),
                size: usize::try_from(m.size).unwrap_or(usize::MAX),
                signals,
            });
        }
        Ok(Self { messages })
    }

    /// Every message, file order.
    pub fn messages(&self) -> &[DbcMessage] {
        &self.messages
    }

    /// The message with identifier `id`.
    pub fn message(&self, id: u16) -> Option<&DbcMessage> {
        self.messages.iter().find(|m| m.id == id)
    }

    /// The message called `name`.
    pub fn message_by_name(&self, name: &str) -> Option<&DbcMessage> {
        self.messages.iter().find(|m| m.name == name)
    }

    /// Decodes a frame into `(signal name, physical value)` pairs, file order.
    pub fn decode(&self, id: u16, data: &[u8]) -> Result<Vec<(&str, f64)>, DbcError> {
        let m = self.message(id).ok_or(DbcError::UnknownId(id))?;
        if data.len() < m.size {
            return Err(DbcError::WrongLength {
                id,
                expected: m.size,
                got: data.len(),
            });
        }
        m.signals
            .iter()
            .map(|s| {
                s.decode(data)
                    .map(|v| (s.name.as_str(), v))
                    .ok_or(DbcError::WrongLength {
                        id,
                        expected: m.size,
                        got: data.len(),
                    })
            })
            .collect()
    }

    /// [`Dbc::decode`] of a [`CanFrame`].
    pub fn decode_frame(&self, f: &CanFrame) -> Result<Vec<(&str, f64)>, DbcError> {
        self.decode(f.id(), f.data())
    }
}

/// Which PDO a [`PositionFrame`] came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PositionKind {
    /// RPDO1 (master -> drive): `word` = Controlword, `position` = TargetPosition.
    Target,
    /// TPDO1 (drive -> master): `word` = Statusword, `position` = PositionActual.
    Actual,
}

/// One RPDO1 / TPDO1 of a candump log, decoded with the DBC.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PositionFrame {
    /// Log timestamp, µs.
    pub t_us: u64,
    /// Interface (`can.bus[].interface`).
    pub iface: String,
    /// Node id (from the identifier).
    pub node: u8,
    /// RPDO or TPDO.
    pub kind: PositionKind,
    /// Controlword or statusword.
    pub word: u16,
    /// Target or actual position, counts.
    pub position: i32,
}

/// Decodes every RPDO1_N*/TPDO1_N* frame of a candump `-L` log with the DBC's signal
/// definitions (`Controlword`/`TargetPosition`, `Statusword`/`PositionActual`). Other frames
/// are skipped; blank lines are ignored; a malformed line is an error naming its number.
pub fn decode_position_frames(dbc: &Dbc, log: &str) -> Result<Vec<PositionFrame>, DbcError> {
    let mut out = Vec::new();
    for (i, line) in log.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let rec = candump::parse_line(line).map_err(|source| DbcError::Log {
            line: i + 1,
            source,
        })?;
        let f = rec.frame;
        let Some(m) = dbc.message(f.id()) else {
            continue;
        };
        let (kind, word_sig, pos_sig) = if m.name.starts_with("RPDO1_") {
            (PositionKind::Target, "Controlword", "TargetPosition")
        } else if m.name.starts_with("TPDO1_") {
            (PositionKind::Actual, "Statusword", "PositionActual")
        } else {
            continue;
        };
        let get = |name: &str| -> Result<i64, DbcError> {
            m.signal(name)
                .ok_or(DbcError::BadSignal {
                    message: m.name.clone(),
                    signal: name.to_owned(),
                    reason: "signal missing",
                })?
                .raw(f.data())
                .ok_or(DbcError::WrongLength {
                    id: f.id(),
                    expected: m.size,
                    got: f.len(),
                })
        };
        let word = get(word_sig)?;
        let position = get(pos_sig)?;
        out.push(PositionFrame {
            t_us: rec.t_us,
            iface: rec.iface.to_owned(),
            node: (f.id() & 0x7F) as u8,
            kind,
            word: u16::try_from(word).unwrap_or(u16::MAX),
            position: i32::try_from(position).unwrap_or(i32::MAX),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::{self, Emcy, NmtCommand, NmtState, Rpdo1, Tpdo1};

    fn ours() -> Dbc {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(MICROHAND_DBC);
        load_dbc(path).unwrap()
    }

    #[test]
    fn describes_every_frame_for_nodes_1_to_3() {
        let dbc = ours();
        let nmt = dbc.message(0x000).unwrap();
        assert_eq!((nmt.name.as_str(), nmt.size), ("NMT", 2));
        let sync = dbc.message(0x080).unwrap();
        assert_eq!(
            (sync.name.as_str(), sync.size, sync.signals.len()),
            ("SYNC", 0, 0)
        );
        for n in 1u8..=3 {
            for (id, name, size) in [
                (canopen::rpdo1_id(n), format!("RPDO1_N{n}"), 6),
                (canopen::tpdo1_id(n), format!("TPDO1_N{n}"), 6),
                (canopen::emcy_id(n), format!("EMCY_N{n}"), 8),
                (canopen::heartbeat_id(n), format!("HEARTBEAT_N{n}"), 1),
            ] {
                let m = dbc.message(id).unwrap();
                assert_eq!((m.name.clone(), m.size), (name, size));
            }
            let r = dbc.message(canopen::rpdo1_id(n)).unwrap();
            let cw = r.signal("Controlword").unwrap();
            assert_eq!(
                (cw.start_bit, cw.size, cw.little_endian, cw.signed),
                (0, 16, true, false)
            );
            assert_eq!(cw.value_name(0x0F), Some("EnableOperation"));
            assert_eq!(cw.value_name(0x80), Some("FaultReset"));
            let tp = r.signal("TargetPosition").unwrap();
            assert_eq!(
                (tp.start_bit, tp.size, tp.little_endian, tp.signed),
                (16, 32, true, true)
            );
            let t = dbc.message(canopen::tpdo1_id(n)).unwrap();
            let sw = t.signal("Statusword").unwrap();
            assert_eq!(sw.value_name(0x0237), Some("OperationEnabled_Remote"));
            let pa = t.signal("PositionActual").unwrap();
            assert_eq!(
                (pa.start_bit, pa.size, pa.little_endian, pa.signed),
                (16, 32, true, true)
            );
        }
    }

    #[test]
    fn decodes_what_our_encoder_produces() {
        let dbc = ours();
        for (cw, target) in [
            (0x0F_u16, 123_456_i32),
            (0x02, -1),
            (0x80, i32::MIN),
            (0x06, i32::MAX),
        ] {
            let f = Rpdo1 {
                controlword: cw,
                target,
            }
            .encode(2);
            let v = dbc.decode_frame(&f).unwrap();
            assert_eq!(
                v,
                vec![
                    ("Controlword", f64::from(cw)),
                    ("TargetPosition", f64::from(target))
                ]
            );
        }
        let f = Tpdo1 {
            statusword: 0x0237,
            actual: -987_654,
        }
        .encode(3);
        assert_eq!(
            dbc.decode_frame(&f).unwrap(),
            vec![("Statusword", 567.0), ("PositionActual", -987_654.0)]
        );
        let e = Emcy {
            error_code: canopen::EMCY_HEARTBEAT,
            error_register: 0x11,
            manufacturer: [1, 2, 3, 4, 5],
        }
        .encode(1);
        let v = dbc.decode_frame(&e).unwrap();
        assert_eq!(v[0], ("ErrorCode", f64::from(0x8130_u16)));
        assert_eq!(v[1], ("ErrorRegister", 17.0));
        assert_eq!(v[2], ("ManufacturerSpecific", 0x05_0403_0201_u64 as f64));
        let h = canopen::heartbeat(2, NmtState::Operational);
        assert_eq!(dbc.decode_frame(&h).unwrap(), vec![("NmtState", 5.0)]);
        let n = canopen::nmt(NmtCommand::Start, 1);
        assert_eq!(
            dbc.decode_frame(&n).unwrap(),
            vec![("CommandSpecifier", 1.0), ("NodeId", 1.0)]
        );
        assert!(dbc.decode_frame(&canopen::sync()).unwrap().is_empty());
        let short = CanFrame::new(0x181, &[0x37, 0x02]).unwrap();
        assert!(matches!(
            dbc.decode_frame(&short),
            Err(DbcError::WrongLength { .. })
        ));
        assert_eq!(dbc.decode(0x581, &[]), Err(DbcError::UnknownId(0x581)));
    }

    #[test]
    fn motorola_signals() {
        let text = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\nBO_ 256 M: 4 A\n SG_ Big : 7|16@0- (1,0) [0|0] \"\" A\n SG_ Nib : 19|4@0+ (0.5,1) [0|0] \"\" A\n";
        let dbc = Dbc::parse(text).unwrap();
        let m = dbc.message(0x100).unwrap();
        let big = m.signal("Big").unwrap();
        assert_eq!(big.raw(&[0xFF, 0xFE, 0, 0]), Some(-2));
        assert_eq!(big.raw(&[0x12, 0x34, 0, 0]), Some(0x1234));
        let nib = m.signal("Nib").unwrap();
        assert_eq!(nib.raw(&[0, 0, 0x0A, 0]), Some(0xA));
        assert_eq!(nib.decode(&[0, 0, 0x0A, 0]), Some(6.0));
    }

    #[test]
    fn candump_log_positions() {
        let dbc = ours();
        let mut log = Vec::new();
        let frames = [
            canopen::nmt(NmtCommand::Start, 1),
            Rpdo1 {
                controlword: 0x0F,
                target: 4242,
            }
            .encode(1),
            Rpdo1 {
                controlword: 0x0F,
                target: -7,
            }
            .encode(2),
            canopen::sync(),
            Tpdo1 {
                statusword: 0x0237,
                actual: 4240,
            }
            .encode(1),
        ];
        for (i, f) in frames.iter().enumerate() {
            candump::write_line(&mut log, 1_000_000_000 + i as u64 * 1000, "mh0", f).unwrap();
        }
        let text = String::from_utf8(log).unwrap();
        let p = decode_position_frames(&dbc, &text).unwrap();
        assert_eq!(p.len(), 3);
        assert_eq!(
            p[0],
            PositionFrame {
                t_us: 1_000_001,
                iface: "mh0".into(),
                node: 1,
                kind: PositionKind::Target,
                word: 0x0F,
                position: 4242
            }
        );
        assert_eq!((p[1].node, p[1].position), (2, -7));
        assert_eq!(
            (p[2].kind, p[2].word, p[2].position),
            (PositionKind::Actual, 0x0237, 4240)
        );
        let bad = decode_position_frames(&dbc, "(1.000000) mh0 080#\nnonsense");
        assert!(matches!(bad, Err(DbcError::Log { line: 2, .. })));
        let short = decode_position_frames(&dbc, "(1.000000) mh0 181#01");
        assert!(matches!(
            short,
            Err(DbcError::WrongLength { id: 0x181, .. })
        ));
    }

    #[test]
    fn parse_errors_are_typed() {
        assert!(matches!(
            Dbc::parse("BO_ nonsense"),
            Err(DbcError::Parse(_))
        ));
        let outside = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\nBO_ 256 M: 2 A\n SG_ X : 8|16@1+ (1,0) [0|0] \"\" A\n";
        assert!(matches!(
            Dbc::parse(outside),
            Err(DbcError::BadSignal { .. })
        ));
        assert!(matches!(
            load_dbc("/nonexistent/x.dbc"),
            Err(DbcError::Io { .. })
        ));
    }
}
