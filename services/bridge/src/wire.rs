//! The frames that cross the network between the console and the patient side.
//!
//! Shared memory carries the samples as they lie in memory; a network carries them between
//! hosts that need not share a compiler, a layout or a byte order, and through links that
//! corrupt, lose, duplicate and reorder. So a frame carries a sample in a portable encoding
//! (postcard, a compact serde format: little-endian floats bit for bit, varint integers), names
//! the sample's versioned type, and is checked whole. Little-endian, `HEADER_LEN` bytes of
//! header, the payload, then a CRC:
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | magic `MHB1` |
//! | 4 | 2 | version, u16 = 1 |
//! | 6 | 1 | kind: 1 sample, 2 probe, 3 echo ([`Kind`]) |
//! | 7 | 1 | reserved, 0 |
//! | 8 | 4 | CRC-32 of the sample's versioned type name (`microhand::MasterSample::v1`), 0 for probe and echo |
//! | 12 | 8 | sequence number, u64, per sender and kind |
//! | 20 | 8 | source time, u64 ns, the sender's CLOCK_MONOTONIC when it sent the frame |
//! | 28 | 4 | payload length, u32 (at most [`MAX_PAYLOAD`]) |
//! | 32 | n | payload |
//! | 32 + n | 4 | CRC-32 (IEEE) of bytes 0..32 + n |
//!
//! A probe has no payload; an echo's payload is the probe's source time and the echoer's
//! receive time (two u64 ns, little-endian), and its source time is the echo's send time: the
//! four timestamps of [`crate::clock`].
//!
//! Every field is validated and a bad frame is refused with a typed [`WireError`]; the safety
//! reaction of every refusal is the same: the frame is dropped and counted, never used. A
//! dropped master sample makes the patient side's master input older, which the age limit turns
//! into a hold (and a long silence into a latch), so no corrupt frame can move the slave.
//!
//! ```
//! use microhand_bridge::wire::{self, Decoded};
//! use microhand_types::sample::MasterSample;
//! let mut s = MasterSample::default();
//! s.header.seq = 7;
//! s.arms[1].q_rad[0] = 0.25;
//! let mut buf = [0u8; wire::MAX_FRAME];
//! let n = wire::encode_sample(&s, 41, 1_000_000, &mut buf).unwrap();
//! match wire::decode(&buf[..n]).unwrap() {
//!     Decoded::Sample(f) => {
//!         assert_eq!((f.seq, f.source_ns), (41, 1_000_000));
//!         let back: MasterSample = f.sample().unwrap();
//!         assert_eq!(back, s);
//!     }
//!     other => panic!("{other:?}"),
//! }
//! // One flipped bit anywhere: refused.
//! buf[40] ^= 0x10;
//! assert!(wire::decode(&buf[..n]).is_err());
//! ```

use iceoryx2::prelude::ZeroCopySend;
use serde::Serialize;
use serde::de::DeserializeOwned;

/// Magic of a bridge frame.
pub const MAGIC: [u8; 4] = *b"MHB1";
/// Wire format version.
pub const VERSION: u16 = 1;
/// Header bytes before the payload.
pub const HEADER_LEN: usize = 32;
/// Largest payload, bytes (the largest sample, the drive feedback, needs about a tenth).
pub const MAX_PAYLOAD: usize = 16 * 1024;
/// Largest frame, bytes.
pub const MAX_FRAME: usize = HEADER_LEN + MAX_PAYLOAD + 4;

/// What a frame carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    /// One sample of a bridged topic.
    Sample = 1,
    /// A time probe: "echo my source time".
    Probe = 2,
    /// The answer to a probe.
    Echo = 3,
}

/// Why a frame was refused. Reaction, every variant: the frame is dropped and counted; the
/// sample it may have carried is not used (its topic ages, see the module docs).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// Shorter than a header and a CRC, or longer than [`MAX_FRAME`].
    #[error("frame is {got} bytes (at least {} and at most {MAX_FRAME})", HEADER_LEN + 4)]
    Length {
        /// Bytes received.
        got: usize,
    },
    /// Not a bridge frame.
    #[error("not a MicroHand bridge frame (bad magic)")]
    Magic,
    /// Another version of the wire format.
    #[error("wire format version {0}, this build speaks {VERSION}")]
    Version(u16),
    /// The CRC does not match: corrupted in transit.
    #[error("CRC mismatch (stated {stated:#010x}, computed {computed:#010x})")]
    Crc {
        /// CRC in the frame.
        stated: u32,
        /// CRC of the bytes received.
        computed: u32,
    },
    /// Unknown kind byte, or a reserved byte that is not 0.
    #[error("unknown frame kind {kind} or reserved byte {reserved}")]
    Kind {
        /// The kind byte.
        kind: u8,
        /// The reserved byte.
        reserved: u8,
    },
    /// The stated payload length disagrees with the frame's size, or a probe or echo has the
    /// wrong payload.
    #[error("payload of {stated} bytes stated, {actual} present")]
    PayloadLength {
        /// Length in the header.
        stated: usize,
        /// Bytes actually there.
        actual: usize,
    },
    /// The sample is of another type or version than the receiver expects (the two sides run
    /// different builds).
    #[error("sample type {got:#010x} where {expected} ({want:#010x}) was expected")]
    Type {
        /// Type CRC in the frame.
        got: u32,
        /// Type CRC expected.
        want: u32,
        /// The expected type's name.
        expected: &'static str,
    },
    /// The payload does not decode as the sample type (or leaves bytes over).
    #[error("payload does not decode: {0}")]
    Payload(String),
    /// The sample does not fit [`MAX_PAYLOAD`] (a build error, not a link error).
    #[error("sample does not encode in {MAX_PAYLOAD} bytes: {0}")]
    Encode(String),
}

/// The versioned type name of `T` (its `#[type_name]`, as iceoryx2 knows it).
pub fn type_name<T: ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` only returns the static name given by `#[type_name]` (or the Rust
    // type name); it has no precondition.
    unsafe { <T as ZeroCopySend>::type_name() }
}

/// The 32-bit tag of `T`'s versioned type name carried in a sample frame.
pub fn type_tag<T: ZeroCopySend>() -> u32 {
    crc32fast::hash(type_name::<T>().as_bytes())
}

fn header(buf: &mut [u8], kind: Kind, tag: u32, seq: u64, source_ns: u64, len: usize) {
    buf[0..4].copy_from_slice(&MAGIC);
    buf[4..6].copy_from_slice(&VERSION.to_le_bytes());
    buf[6] = kind as u8;
    buf[7] = 0;
    buf[8..12].copy_from_slice(&tag.to_le_bytes());
    buf[12..20].copy_from_slice(&seq.to_le_bytes());
    buf[20..28].copy_from_slice(&source_ns.to_le_bytes());
    buf[28..32].copy_from_slice(&(len as u32).to_le_bytes());
}

fn seal(buf: &mut [u8], len: usize) -> usize {
    let end = HEADER_LEN + len;
    let crc = crc32fast::hash(&buf[..end]);
    buf[end..end + 4].copy_from_slice(&crc.to_le_bytes());
    end + 4
}

/// Encodes `sample` with sequence number `seq` and source time `source_ns` into `buf`
/// (at least [`MAX_FRAME`] bytes); returns the frame's length. No allocation.
pub fn encode_sample<T: ZeroCopySend + Serialize>(
    sample: &T,
    seq: u64,
    source_ns: u64,
    buf: &mut [u8; MAX_FRAME],
) -> Result<usize, WireError> {
    let len = postcard::to_slice(sample, &mut buf[HEADER_LEN..HEADER_LEN + MAX_PAYLOAD])
        .map_err(|e| WireError::Encode(e.to_string()))?
        .len();
    header(buf, Kind::Sample, type_tag::<T>(), seq, source_ns, len);
    Ok(seal(buf, len))
}

/// Encodes a time probe sent at `source_ns`.
pub fn encode_probe(seq: u64, source_ns: u64, buf: &mut [u8; MAX_FRAME]) -> usize {
    header(buf, Kind::Probe, 0, seq, source_ns, 0);
    seal(buf, 0)
}

/// Encodes the echo of a probe: the probe's source time `t1_ns`, its receive time here `t2_ns`,
/// and this echo's send time `t3_ns`.
pub fn encode_echo(
    seq: u64,
    t1_ns: u64,
    t2_ns: u64,
    t3_ns: u64,
    buf: &mut [u8; MAX_FRAME],
) -> usize {
    header(buf, Kind::Echo, 0, seq, t3_ns, 16);
    buf[HEADER_LEN..HEADER_LEN + 8].copy_from_slice(&t1_ns.to_le_bytes());
    buf[HEADER_LEN + 8..HEADER_LEN + 16].copy_from_slice(&t2_ns.to_le_bytes());
    seal(buf, 16)
}

/// A checked sample frame; its payload is decoded by [`SampleFrame::sample`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleFrame<'a> {
    /// Tag of the sample's versioned type name.
    pub type_tag: u32,
    /// Sender's sequence number.
    pub seq: u64,
    /// Sender's send time, ns (its clock).
    pub source_ns: u64,
    payload: &'a [u8],
}

impl SampleFrame<'_> {
    /// The sample, if the frame carries a `T` of this build's version.
    pub fn sample<T: ZeroCopySend + DeserializeOwned>(&self) -> Result<T, WireError> {
        let want = type_tag::<T>();
        if self.type_tag != want {
            return Err(WireError::Type {
                got: self.type_tag,
                want,
                expected: type_name::<T>(),
            });
        }
        match postcard::take_from_bytes::<T>(self.payload) {
            Ok((s, [])) => Ok(s),
            Ok((_, rest)) => Err(WireError::Payload(format!(
                "{} bytes left over",
                rest.len()
            ))),
            Err(e) => Err(WireError::Payload(e.to_string())),
        }
    }
}

/// A decoded, checked frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decoded<'a> {
    /// A sample (type checked when it is decoded).
    Sample(SampleFrame<'a>),
    /// A time probe sent at `source_ns`.
    Probe {
        /// Sequence number.
        seq: u64,
        /// The prober's send time, ns (its clock).
        source_ns: u64,
    },
    /// An echo: the four timestamps but the receive time here.
    Echo {
        /// Sequence number.
        seq: u64,
        /// The probe's send time (the prober's clock), ns.
        t1_ns: u64,
        /// The probe's receive time at the echoer (its clock), ns.
        t2_ns: u64,
        /// The echo's send time (the echoer's clock), ns.
        t3_ns: u64,
    },
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

/// Checks and decodes one frame (size, magic, version, CRC, kind, payload length).
pub fn decode(b: &[u8]) -> Result<Decoded<'_>, WireError> {
    if b.len() < HEADER_LEN + 4 || b.len() > MAX_FRAME {
        return Err(WireError::Length { got: b.len() });
    }
    if b[0..4] != MAGIC {
        return Err(WireError::Magic);
    }
    let version = u16::from_le_bytes([b[4], b[5]]);
    if version != VERSION {
        return Err(WireError::Version(version));
    }
    let end = b.len() - 4;
    let stated = u32_at(b, end);
    let computed = crc32fast::hash(&b[..end]);
    if stated != computed {
        return Err(WireError::Crc { stated, computed });
    }
    let len = u32_at(b, 28) as usize;
    let actual = end - HEADER_LEN;
    if len != actual {
        return Err(WireError::PayloadLength {
            stated: len,
            actual,
        });
    }
    let (seq, source_ns) = (u64_at(b, 12), u64_at(b, 20));
    let payload = &b[HEADER_LEN..end];
    let fixed = |n: usize| {
        if len == n {
            Ok(())
        } else {
            Err(WireError::PayloadLength {
                stated: n,
                actual: len,
            })
        }
    };
    match (b[6], b[7]) {
        (1, 0) => Ok(Decoded::Sample(SampleFrame {
            type_tag: u32_at(b, 8),
            seq,
            source_ns,
            payload,
        })),
        (2, 0) => {
            fixed(0)?;
            Ok(Decoded::Probe { seq, source_ns })
        }
        (3, 0) => {
            fixed(16)?;
            Ok(Decoded::Echo {
                seq,
                t1_ns: u64_at(payload, 0),
                t2_ns: u64_at(payload, 8),
                t3_ns: source_ns,
            })
        }
        (kind, reserved) => Err(WireError::Kind { kind, reserved }),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::panic)]
    use super::*;
    use microhand_types::sample::{FeedbackSample, MasterSample, SafetySample, UserCommand};
    use proptest::prelude::*;

    fn frame<T: ZeroCopySend + Serialize>(s: &T) -> Vec<u8> {
        let mut buf = [0u8; MAX_FRAME];
        let n = encode_sample(s, 3, 5, &mut buf).unwrap();
        buf[..n].to_vec()
    }

    fn sample_of<T: ZeroCopySend + DeserializeOwned>(b: &[u8]) -> Result<T, WireError> {
        match decode(b)? {
            Decoded::Sample(f) => f.sample(),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn every_bridged_type_fits_and_round_trips() {
        let mut f = FeedbackSample::default();
        f.header.seq = u64::MAX;
        f.sent_counts[17] = -123_456;
        let b = frame(&f);
        assert!(b.len() < MAX_FRAME / 4, "feedback frame {} bytes", b.len());
        assert_eq!(sample_of::<FeedbackSample>(&b).unwrap(), f);
        let s = SafetySample {
            motion_scale: 0.3,
            ..SafetySample::default()
        };
        assert_eq!(sample_of::<SafetySample>(&frame(&s)).unwrap(), s);
        let c = UserCommand::default();
        assert_eq!(sample_of::<UserCommand>(&frame(&c)).unwrap(), c);
    }

    #[test]
    fn a_sample_of_another_type_is_refused() {
        let b = frame(&SafetySample::default());
        assert!(matches!(
            sample_of::<MasterSample>(&b),
            Err(WireError::Type { expected, .. }) if expected == "microhand::MasterSample::v1"
        ));
    }

    #[test]
    fn every_malformation_is_refused() {
        let good = frame(&MasterSample::default());
        assert!(matches!(
            decode(&good[..20]),
            Err(WireError::Length { got: 20 })
        ));
        let mut b = good.clone();
        b[0] = b'X';
        assert_eq!(decode(&b), Err(WireError::Magic));
        let reseal = |b: &mut Vec<u8>| {
            let end = b.len() - 4;
            let crc = crc32fast::hash(&b[..end]);
            b[end..].copy_from_slice(&crc.to_le_bytes());
        };
        let mut b = good.clone();
        b[4] = 2;
        reseal(&mut b);
        assert_eq!(decode(&b), Err(WireError::Version(2)));
        let mut b = good.clone();
        b[6] = 9;
        reseal(&mut b);
        assert!(matches!(decode(&b), Err(WireError::Kind { kind: 9, .. })));
        let mut b = good.clone();
        b[28] ^= 1;
        reseal(&mut b);
        assert!(matches!(decode(&b), Err(WireError::PayloadLength { .. })));
        // A payload cut short but consistently framed: refused by the payload decoder.
        let mut b = good[..HEADER_LEN + 10].to_vec();
        b[28..32].copy_from_slice(&10u32.to_le_bytes());
        b.extend_from_slice(&[0; 4]);
        reseal(&mut b);
        assert!(matches!(
            sample_of::<MasterSample>(&b),
            Err(WireError::Payload(_))
        ));
        // A probe with a payload.
        let mut buf = [0u8; MAX_FRAME];
        let n = encode_echo(1, 2, 3, 4, &mut buf);
        let mut b = buf[..n].to_vec();
        b[6] = Kind::Probe as u8;
        reseal(&mut b);
        assert!(matches!(decode(&b), Err(WireError::PayloadLength { .. })));
    }

    #[test]
    fn probe_and_echo_carry_the_four_timestamps() {
        let mut buf = [0u8; MAX_FRAME];
        let n = encode_probe(9, 1_000, &mut buf);
        assert_eq!(
            decode(&buf[..n]),
            Ok(Decoded::Probe {
                seq: 9,
                source_ns: 1_000
            })
        );
        let n = encode_echo(9, 1_000, 5_000, 5_100, &mut buf);
        assert_eq!(
            decode(&buf[..n]),
            Ok(Decoded::Echo {
                seq: 9,
                t1_ns: 1_000,
                t2_ns: 5_000,
                t3_ns: 5_100
            })
        );
    }

    proptest! {
        /// Any single corrupted byte of a frame is refused (CRC-32 detects every burst of up
        /// to 32 bits), and the decoder never panics on it.
        #[test]
        fn any_flipped_byte_is_refused(at in 0usize..200, bits in 1u8..=255, q in -3.0f64..3.0) {
            let mut s = MasterSample::default();
            s.arms[0].q_rad[2] = q;
            let mut b = frame(&s);
            let at = at % b.len();
            b[at] ^= bits;
            prop_assert!(decode(&b).is_err() || sample_of::<MasterSample>(&b).is_err());
        }

        /// Arbitrary bytes never panic the decoder.
        #[test]
        fn arbitrary_bytes_never_panic(b in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = decode(&b).map(|d| match d {
                Decoded::Sample(f) => f.sample::<MasterSample>().is_ok(),
                _ => true,
            });
        }
    }
}
