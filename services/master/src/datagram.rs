//! The master datagram: what a real master device's driver sends over UDP, one datagram per arm
//! per reading. Little-endian, 84 bytes:
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | magic `MHM1` |
//! | 4 | 2 | version, u16 = 1 |
//! | 6 | 1 | arm, u8: 0 left, 1 right |
//! | 7 | 1 | flags, u8: bit 0 clutch pressed; other bits must be 0 |
//! | 8 | 8 | sequence number, u64, strictly increasing per arm |
//! | 16 | 8 | device timestamp, u64 ns (informative) |
//! | 24 | 48 | joints theta1..theta6, 6 x f64, rad |
//! | 72 | 8 | grip, f64, rad |
//! | 80 | 4 | CRC-32 (IEEE) of bytes 0..80, u32 |
//!
//! Every field is validated; a bad datagram is rejected with a typed error and the arm holds.

/// Datagram length, bytes.
pub const LEN: usize = 84;
/// Magic bytes.
pub const MAGIC: [u8; 4] = *b"MHM1";
/// Format version.
pub const VERSION: u16 = 1;
/// First error code of this module.
pub const CODE_BASE: u32 = 200;

/// A decoded datagram.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Datagram {
    /// Arm index.
    pub arm: usize,
    /// Sequence number.
    pub seq: u64,
    /// Device time, ns.
    pub device_time_ns: u64,
    /// Joints, rad.
    pub q_rad: [f64; 6],
    /// Grip, rad.
    pub grip_rad: f64,
    /// Clutch pressed.
    pub clutch: bool,
}

/// Why a datagram was rejected. Reaction for all: the datagram is dropped, the arm is held
/// (no motion) until a valid one arrives; the count is reported in the process status.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum DatagramError {
    /// Wrong size.
    #[error("datagram is {got} bytes, expected {LEN}")]
    Length {
        /// Received size.
        got: usize,
    },
    /// Not a MicroHand master datagram.
    #[error("bad magic")]
    Magic,
    /// Unsupported version.
    #[error("unsupported version {0}")]
    Version(u16),
    /// Arm index not 0 or 1.
    #[error("arm {0} does not exist")]
    Arm(u8),
    /// Reserved flag bits set.
    #[error("reserved flag bits set: {0:#04x}")]
    Flags(u8),
    /// CRC mismatch (corrupted).
    #[error("CRC mismatch: datagram says {stated:#010x}, content gives {computed:#010x}")]
    Crc {
        /// CRC in the datagram.
        stated: u32,
        /// CRC of the content.
        computed: u32,
    },
    /// A joint or the grip is NaN or infinite.
    #[error("non-finite value in field {0}")]
    NonFinite(usize),
    /// Sequence number not above the last accepted one (duplicate or out of order).
    #[error("sequence {seq} is not after {last} (duplicate or out of order)")]
    OutOfOrder {
        /// Received.
        seq: u64,
        /// Last accepted.
        last: u64,
    },
}

impl DatagramError {
    /// Error code for the sample's `error` field.
    pub fn code(&self) -> u32 {
        CODE_BASE
            + match self {
                Self::Length { .. } => 1,
                Self::Magic => 2,
                Self::Version(_) => 3,
                Self::Arm(_) => 4,
                Self::Flags(_) => 5,
                Self::Crc { .. } => 6,
                Self::NonFinite(_) => 7,
                Self::OutOfOrder { .. } => 8,
            }
    }
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// Decodes and validates one datagram (not the sequence: see [`SequenceCheck`]).
pub fn decode(b: &[u8]) -> Result<Datagram, DatagramError> {
    if b.len() != LEN {
        return Err(DatagramError::Length { got: b.len() });
    }
    if b[0..4] != MAGIC {
        return Err(DatagramError::Magic);
    }
    let version = u16::from_le_bytes([b[4], b[5]]);
    if version != VERSION {
        return Err(DatagramError::Version(version));
    }
    let stated = u32::from_le_bytes([b[80], b[81], b[82], b[83]]);
    let computed = crc32fast::hash(&b[..80]);
    if stated != computed {
        return Err(DatagramError::Crc { stated, computed });
    }
    if b[6] > 1 {
        return Err(DatagramError::Arm(b[6]));
    }
    if b[7] & !1 != 0 {
        return Err(DatagramError::Flags(b[7]));
    }
    let mut q = [0.0; 6];
    for (i, qi) in q.iter_mut().enumerate() {
        *qi = f64::from_bits(u64_at(b, 24 + 8 * i));
        if !qi.is_finite() {
            return Err(DatagramError::NonFinite(i));
        }
    }
    let grip = f64::from_bits(u64_at(b, 72));
    if !grip.is_finite() {
        return Err(DatagramError::NonFinite(6));
    }
    Ok(Datagram {
        arm: usize::from(b[6]),
        seq: u64_at(b, 8),
        device_time_ns: u64_at(b, 16),
        q_rad: q,
        grip_rad: grip,
        clutch: b[7] & 1 != 0,
    })
}

/// Encodes a datagram (for device drivers, tools and tests).
pub fn encode(d: &Datagram) -> [u8; LEN] {
    let mut b = [0u8; LEN];
    b[0..4].copy_from_slice(&MAGIC);
    b[4..6].copy_from_slice(&VERSION.to_le_bytes());
    b[6] = d.arm as u8;
    b[7] = u8::from(d.clutch);
    b[8..16].copy_from_slice(&d.seq.to_le_bytes());
    b[16..24].copy_from_slice(&d.device_time_ns.to_le_bytes());
    for (i, q) in d.q_rad.iter().enumerate() {
        b[24 + 8 * i..32 + 8 * i].copy_from_slice(&q.to_le_bytes());
    }
    b[72..80].copy_from_slice(&d.grip_rad.to_le_bytes());
    let crc = crc32fast::hash(&b[..80]);
    b[80..84].copy_from_slice(&crc.to_le_bytes());
    b
}

/// Per-arm sequence check: strictly increasing; gaps are allowed and counted.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SequenceCheck {
    last: [Option<u64>; 2],
    /// Datagrams missing between accepted ones.
    pub gaps: u64,
}

impl SequenceCheck {
    /// Accepts `d` if its sequence number is after the last accepted one for its arm.
    pub fn accept(&mut self, d: &Datagram) -> Result<(), DatagramError> {
        let slot = &mut self.last[d.arm.min(1)];
        if let Some(last) = *slot {
            if d.seq <= last {
                return Err(DatagramError::OutOfOrder { seq: d.seq, last });
            }
            self.gaps += d.seq - last - 1;
        }
        *slot = Some(d.seq);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sample() -> Datagram {
        Datagram {
            arm: 1,
            seq: 42,
            device_time_ns: 7,
            q_rad: [0.1, -0.2, 0.3, -0.4, 0.5, -0.6],
            grip_rad: 0.7,
            clutch: true,
        }
    }

    #[test]
    fn round_trip() {
        assert_eq!(decode(&encode(&sample())).unwrap(), sample());
    }

    #[test]
    fn every_malformation_is_rejected() {
        let good = encode(&sample());
        assert_eq!(decode(&good[..83]), Err(DatagramError::Length { got: 83 }));
        let mut b = good;
        b[0] = b'X';
        assert_eq!(decode(&b), Err(DatagramError::Magic));
        let mut b = good;
        b[4] = 9;
        assert_eq!(decode(&b), Err(DatagramError::Version(9)));
        let mut b = good;
        b[30] ^= 0xFF;
        assert!(matches!(decode(&b), Err(DatagramError::Crc { .. })));
        let mut d = sample();
        d.q_rad[2] = f64::NAN;
        assert_eq!(decode(&encode(&d)), Err(DatagramError::NonFinite(2)));
        d.q_rad[2] = 0.0;
        d.grip_rad = f64::INFINITY;
        assert_eq!(decode(&encode(&d)), Err(DatagramError::NonFinite(6)));
        let mut b = encode(&sample());
        b[6] = 5;
        let crc = crc32fast::hash(&b[..80]);
        b[80..].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(decode(&b), Err(DatagramError::Arm(5)));
        let mut b = encode(&sample());
        b[7] = 0x81;
        let crc = crc32fast::hash(&b[..80]);
        b[80..].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(decode(&b), Err(DatagramError::Flags(0x81)));
    }

    #[test]
    fn sequence_must_increase_per_arm() {
        let mut s = SequenceCheck::default();
        let mut d = sample();
        s.accept(&d).unwrap();
        assert!(matches!(
            s.accept(&d),
            Err(DatagramError::OutOfOrder { .. })
        ));
        d.seq = 40;
        assert!(s.accept(&d).is_err());
        d.seq = 45;
        s.accept(&d).unwrap();
        assert_eq!(s.gaps, 2);
        d.arm = 0;
        d.seq = 1;
        s.accept(&d).unwrap();
    }

    proptest! {
        #[test]
        fn decoder_never_panics_on_garbage(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = decode(&bytes);
        }

        #[test]
        fn single_bit_flips_are_caught(bit in 0usize..(80 * 8)) {
            let mut b = encode(&sample());
            b[bit / 8] ^= 1 << (bit % 8);
            prop_assert!(decode(&b).is_err());
        }
    }
}
