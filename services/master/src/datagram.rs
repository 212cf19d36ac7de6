//! The master datagram: what a real master device's driver sends over UDP, one datagram per arm
//! per reading. Little-endian, 84 bytes:
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 4 | magic `MHM1` |
//! | 4 | 2 | version, u16 = 1 |
//! | 6 | 1 | arm, u8: 0 left, 1 right |
//! | 7 | 1 | flags, u8: bit 0 clutch pressed, bit 1 camera pedal pressed; other bits must be 0 |
//! | 8 | 8 | sequence number, u64, increasing per arm (see [`Sessions`]) |
//! | 16 | 8 | device timestamp, u64 ns (informative) |
//! | 24 | 48 | joints theta1..theta6, 6 x f64, rad |
//! | 72 | 8 | grip, f64, rad |
//! | 80 | 4 | CRC-32 (IEEE) of bytes 0..80, u32 |
//!
//! Every field is validated; a bad datagram is rejected with a typed error and the arm holds.
//! A datagram whose arm is known (its CRC is right) holds only that arm; one that cannot be
//! attributed (wrong size, magic, version, CRC or arm index) holds both: the link is corrupt.
//!
//! Sequence numbers form a per-arm *session* ([`Sessions`]): each accepted number lies above the
//! last one by at most `master_acquisition.max_sequence_jump`. A number outside that window (a
//! duplicate, a replay, a restarted sender counting from 0, a corrupted or hostile 2^64-1) is
//! refused and never moves the window, so one datagram cannot lock the arm out. A sender that
//! restarted is recognised by its numbers: `session_restart_datagrams` refused datagrams in
//! order among themselves, the last with the clutch pressed, start a new session (the arm held
//! meanwhile; the teleop stage then waits for the clutch release before it follows again).
//!
//! ```
//! use microhand_master::datagram::{Datagram, Sessions, Verdict};
//! let mut s = Sessions::new(1000, 3);
//! let d = |seq, clutch| Datagram { arm: 0, seq, device_time_ns: 0, q_rad: [0.0; 6], grip_rad: 0.0, clutch, camera_pedal: false };
//! assert_eq!(s.accept(&d(500, false)), Ok(Verdict::InSession));
//! assert!(s.accept(&d(u64::MAX, false)).is_err()); // far ahead: refused, the window stays
//! assert_eq!(s.accept(&d(501, false)), Ok(Verdict::InSession));
//! // The sender restarts from 0: held until three in order, the third with the clutch pressed.
//! assert!(s.accept(&d(0, true)).is_err());
//! assert!(s.accept(&d(1, true)).is_err());
//! assert_eq!(s.accept(&d(2, true)), Ok(Verdict::NewSession { previous: 501 }));
//! assert_eq!(s.accept(&d(3, false)), Ok(Verdict::InSession));
//! ```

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
    /// The console's camera pedal pressed (held: camera-control mode). The console's driver
    /// sets it in both arms' datagrams; either one pressed is enough.
    pub camera_pedal: bool,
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
    /// Sequence number not above the last accepted one (duplicate, out of order, or a
    /// restarted sender: see [`Sessions`]).
    #[error("sequence {seq} is not after {last} (duplicate, out of order, or a restarted sender)")]
    OutOfOrder {
        /// Received.
        seq: u64,
        /// Last accepted.
        last: u64,
    },
    /// Sequence number further above the last accepted one than
    /// `master_acquisition.max_sequence_jump` (corrupted, hostile, or a restarted sender).
    #[error("sequence {seq} jumps more than {max} past {last}")]
    TooFarAhead {
        /// Received.
        seq: u64,
        /// Last accepted.
        last: u64,
        /// The bound.
        max: u64,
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
                Self::TooFarAhead { .. } => 9,
            }
    }

    /// Whether the datagram's arm is known (its CRC held and its arm index exists): the
    /// refusal then holds that arm only.
    pub fn arm_known(&self) -> bool {
        !matches!(
            self,
            Self::Length { .. } | Self::Magic | Self::Version(_) | Self::Arm(_) | Self::Crc { .. }
        )
    }

    /// The class of the refusal, for the link counters.
    pub fn class(&self) -> RefusalClass {
        match self {
            Self::Length { .. }
            | Self::Magic
            | Self::Version(_)
            | Self::Arm(_)
            | Self::Flags(_)
            | Self::Crc { .. } => RefusalClass::Malformed,
            Self::NonFinite(_) => RefusalClass::Value,
            Self::OutOfOrder { .. } | Self::TooFarAhead { .. } => RefusalClass::Sequence,
        }
    }
}

/// What kind of refusal, for the counters of the link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefusalClass {
    /// Size, magic, version, CRC, arm index or reserved flags.
    Malformed,
    /// A non-finite joint or grip.
    Value,
    /// Outside the arm's sequence window.
    Sequence,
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
    if b[7] & !0b11 != 0 {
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
        camera_pedal: b[7] & 0b10 != 0,
    })
}

/// Encodes a datagram (for device drivers, tools and tests).
pub fn encode(d: &Datagram) -> [u8; LEN] {
    let mut b = [0u8; LEN];
    b[0..4].copy_from_slice(&MAGIC);
    b[4..6].copy_from_slice(&VERSION.to_le_bytes());
    b[6] = d.arm as u8;
    b[7] = u8::from(d.clutch) | u8::from(d.camera_pedal) << 1;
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

/// What [`Sessions::accept`] made of an accepted datagram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// In the arm's current session.
    InSession,
    /// The first datagram of a new session: the sender restarted (or its numbers jumped), and
    /// it showed `session_restart_datagrams` in order with the clutch pressed at the last.
    NewSession {
        /// The last number of the previous session.
        previous: u64,
    },
}

/// One arm's session.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Session {
    /// Last accepted number (None: no datagram yet).
    last: Option<u64>,
    /// The candidate stream of refused datagrams: its last number and length.
    candidate: Option<(u64, u32)>,
}

/// Per-arm sequence sessions (module docs): a bounded window above the last accepted number,
/// and the recognition of a restarted sender. Pure; one per link.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sessions {
    arms: [Session; 2],
    max_jump: u64,
    restart_run: u32,
    /// Datagrams missing between accepted ones (within a session).
    pub gaps: u64,
    /// New sessions started after a restart.
    pub restarts: u64,
}

impl Sessions {
    /// Sessions with `max_jump` (`master_acquisition.max_sequence_jump`, >= 1) and
    /// `restart_run` (`master_acquisition.session_restart_datagrams`, >= 1).
    pub fn new(max_jump: u64, restart_run: u32) -> Self {
        Self {
            arms: [Session::default(); 2],
            max_jump: max_jump.max(1),
            restart_run: restart_run.max(1),
            gaps: 0,
            restarts: 0,
        }
    }

    /// The last accepted number of `arm`.
    pub fn last(&self, arm: usize) -> Option<u64> {
        self.arms[arm.min(1)].last
    }

    /// Accepts `d` if its number is in its arm's window; else refuses it, and starts a new
    /// session when the refused ones show a restarted sender (module docs).
    pub fn accept(&mut self, d: &Datagram) -> Result<Verdict, DatagramError> {
        let max = self.max_jump;
        let run_needed = self.restart_run;
        let s = &mut self.arms[d.arm.min(1)];
        let Some(last) = s.last else {
            s.last = Some(d.seq);
            return Ok(Verdict::InSession);
        };
        let ahead = d.seq.wrapping_sub(last);
        if d.seq > last && ahead <= max {
            self.gaps += ahead - 1;
            s.last = Some(d.seq);
            s.candidate = None;
            return Ok(Verdict::InSession);
        }
        // Refused. Does it continue the candidate stream of a restarted sender?
        let run = match s.candidate {
            Some((c, n)) if d.seq > c && d.seq - c <= max => n.saturating_add(1),
            _ => 1,
        };
        if run >= run_needed && d.clutch {
            s.last = Some(d.seq);
            s.candidate = None;
            self.restarts += 1;
            return Ok(Verdict::NewSession { previous: last });
        }
        s.candidate = Some((d.seq, run));
        Err(if d.seq <= last {
            DatagramError::OutOfOrder { seq: d.seq, last }
        } else {
            DatagramError::TooFarAhead {
                seq: d.seq,
                last,
                max,
            }
        })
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
            camera_pedal: true,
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
        let mut b = encode(&sample());
        b[7] = 0b100;
        let crc = crc32fast::hash(&b[..80]);
        b[80..].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(decode(&b), Err(DatagramError::Flags(0b100)));
    }

    #[test]
    fn clutch_and_camera_pedal_are_separate_bits() {
        for (clutch, camera_pedal) in [(false, false), (true, false), (false, true), (true, true)] {
            let d = Datagram {
                clutch,
                camera_pedal,
                ..sample()
            };
            let b = encode(&d);
            assert_eq!(b[7], u8::from(clutch) | u8::from(camera_pedal) << 1);
            assert_eq!(decode(&b), Ok(d));
        }
    }

    fn at(arm: usize, seq: u64, clutch: bool) -> Datagram {
        Datagram {
            arm,
            seq,
            clutch,
            ..sample()
        }
    }

    #[test]
    fn sequence_must_increase_per_arm_within_the_window() {
        let mut s = Sessions::new(10, 3);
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
        d.seq = 56;
        assert_eq!(
            s.accept(&d),
            Err(DatagramError::TooFarAhead {
                seq: 56,
                last: 45,
                max: 10
            })
        );
        d.seq = 55;
        s.accept(&d).unwrap();
        d.arm = 0;
        d.seq = 1;
        s.accept(&d).unwrap();
    }

    #[test]
    fn a_hostile_number_never_moves_the_window() {
        let mut s = Sessions::new(1000, 3);
        s.accept(&at(0, 143_831, false)).unwrap();
        assert!(s.accept(&at(0, u64::MAX, false)).is_err());
        for k in 143_832..144_000 {
            assert_eq!(s.accept(&at(0, k, false)), Ok(Verdict::InSession));
        }
        assert_eq!(s.last(0), Some(143_999));
        assert_eq!(s.last(1), None, "the other arm is untouched");
    }

    #[test]
    fn a_restarted_sender_starts_a_new_session_only_with_the_clutch_pressed() {
        let mut s = Sessions::new(1000, 3);
        for k in 1..=100 {
            s.accept(&at(1, k, false)).unwrap();
        }
        // Restarted from 0 with the clutch released: refused however long it goes on.
        for k in 0..50 {
            assert!(s.accept(&at(1, k, false)).is_err());
        }
        // The clutch pressed: accepted once the run is long enough (it already is).
        assert_eq!(
            s.accept(&at(1, 50, true)),
            Ok(Verdict::NewSession { previous: 100 })
        );
        assert_eq!(s.accept(&at(1, 51, false)), Ok(Verdict::InSession));
        assert_eq!(s.restarts, 1);
        // A lone datagram with the clutch pressed does not start a session.
        let mut s = Sessions::new(1000, 3);
        s.accept(&at(0, 10, false)).unwrap();
        assert!(s.accept(&at(0, 0, true)).is_err());
        assert!(s.accept(&at(0, 11, false)).is_ok());
        assert!(s.accept(&at(0, 0, true)).is_err());
        assert!(s.accept(&at(0, 5000, true)).is_err());
        assert!(s.accept(&at(0, 5001, true)).is_err());
        assert_eq!(s.last(0), Some(11));
    }

    #[test]
    fn refusals_name_their_arm_only_when_it_is_known() {
        assert!(
            !DatagramError::Crc {
                stated: 0,
                computed: 1
            }
            .arm_known()
        );
        assert!(!DatagramError::Arm(3).arm_known());
        assert!(DatagramError::NonFinite(2).arm_known());
        assert!(DatagramError::OutOfOrder { seq: 1, last: 2 }.arm_known());
        assert_eq!(
            DatagramError::TooFarAhead {
                seq: 9,
                last: 1,
                max: 2
            }
            .class(),
            RefusalClass::Sequence
        );
    }

    proptest! {
        #[test]
        fn decoder_never_panics_on_garbage(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = decode(&bytes);
        }

        /// Whatever came before, a restarted sender's stream is followed again after
        /// `restart_run` datagrams with the clutch pressed, and the other arm never notices.
        #[test]
        fn any_history_then_a_restarted_sender_is_accepted(
            history in proptest::collection::vec((0usize..2, any::<u64>(), any::<bool>()), 0..60),
            start in any::<u64>(),
        ) {
            let mut s = Sessions::new(1000, 3);
            for (arm, seq, clutch) in &history {
                let _ = s.accept(&at(*arm, *seq, *clutch));
            }
            let other = s.last(1);
            let start = start.min(u64::MAX - 10);
            let ok: Vec<bool> = (0..4).map(|k| s.accept(&at(0, start + k, true)).is_ok()).collect();
            prop_assert!(ok[2] && ok[3], "in session from the third datagram on: {:?}", ok);
            prop_assert_eq!(s.accept(&at(0, start + 4, false)), Ok(Verdict::InSession));
            prop_assert_eq!(s.last(1), other);
        }

        #[test]
        fn single_bit_flips_are_caught(bit in 0usize..(80 * 8)) {
            let mut b = encode(&sample());
            b[bit / 8] ^= 1 << (bit % 8);
            prop_assert!(decode(&b).is_err());
        }
    }
}
