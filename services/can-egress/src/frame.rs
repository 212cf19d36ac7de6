//! Classic CAN 2.0A data frames and a fixed-capacity frame list.
//!
//! Why our own type and not `socketcan::CanFrame`: the egress core is pure and must also run with
//! the iceoryx2 sim bus ([`RawCanFrame`]), so it needs a small `Copy` frame whose invariants
//! (11-bit identifier, at most 8 data bytes) are checked once, at construction. Every CANopen
//! object we use (CiA 301 pre-defined connection set: NMT, SYNC, EMCY, PDO, heartbeat) is an
//! 11-bit data frame, so remote, extended and error frames are refused rather than carried.
//!
//! Every conversion from the outside (shared memory, SocketCAN) validates: a malformed frame is a
//! [`FrameError`], never a panic.

use microhand_types::sample::{CAN_BATCH_FRAMES, CanBatch, Header, RawCanFrame};
use socketcan::{EmbeddedFrame, StandardId};

/// Largest standard (11-bit) identifier.
pub const MAX_STANDARD_ID: u16 = 0x7FF;
/// Largest classic CAN payload, bytes.
pub const MAX_DATA_LEN: usize = 8;
/// Capacity of a [`FrameList`]: one [`CanBatch`] worth of frames.
pub const FRAME_LIST_CAPACITY: usize = CAN_BATCH_FRAMES;

/// A frame that cannot be represented as a classic 11-bit data frame.
///
/// Safety reaction everywhere: the frame is dropped and counted by the receiver; it never reaches
/// a state machine, so a corrupted frame cannot move a drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    /// The identifier does not fit in 11 bits. Reaction: frame refused.
    #[error("CAN id {id:#x} is not an 11-bit identifier (max 0x7FF)")]
    IdOutOfRange {
        /// The offending identifier.
        id: u32,
    },
    /// More than 8 data bytes. Reaction: frame refused.
    #[error("CAN data length {len} exceeds 8 bytes")]
    LengthOutOfRange {
        /// The offending length.
        len: usize,
    },
    /// A 29-bit (extended) frame: no CANopen object of ours uses one. Reaction: frame ignored.
    #[error("extended (29-bit) CAN frame {id:#x} is not used by this CANopen master")]
    Extended {
        /// The 29-bit identifier.
        id: u32,
    },
    /// A remote transmission request: CiA 301 discourages RTR and we never answer one.
    /// Reaction: frame ignored.
    #[error("remote (RTR) frame {id:#x} is not supported")]
    Remote {
        /// The identifier.
        id: u32,
    },
    /// A SocketCAN error frame (bus error report), not data. Reaction: frame ignored by the
    /// framing layer; the backend reports bus errors separately.
    #[error("CAN error frame (bus error report), not a data frame")]
    ErrorFrame,
}

/// A classic CAN 2.0A data frame: 11-bit identifier, 0..=8 data bytes.
///
/// Fields are private so the invariants (`id <= 0x7FF`, `len <= 8`, unused bytes zero) always
/// hold. Bytes beyond `len` are always zero, so `==` compares only the meaningful payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct CanFrame {
    id: u16,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// A data frame with `data` as payload.
    pub fn new(id: u16, data: &[u8]) -> Result<Self, FrameError> {
        if id > MAX_STANDARD_ID {
            return Err(FrameError::IdOutOfRange { id: u32::from(id) });
        }
        if data.len() > MAX_DATA_LEN {
            return Err(FrameError::LengthOutOfRange { len: data.len() });
        }
        let mut d = [0u8; 8];
        d[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            // Checked above: data.len() <= 8.
            len: data.len() as u8,
            data: d,
        })
    }

    /// A data frame from its parts; bytes of `data` beyond `len` are ignored (zeroed).
    pub fn from_parts(id: u32, len: usize, data: [u8; 8]) -> Result<Self, FrameError> {
        let id16 = u16::try_from(id)
            .ok()
            .filter(|i| *i <= MAX_STANDARD_ID)
            .ok_or(FrameError::IdOutOfRange { id })?;
        if len > MAX_DATA_LEN {
            return Err(FrameError::LengthOutOfRange { len });
        }
        Self::new(id16, &data[..len])
    }

    /// Construction for the CANopen encoders of this crate, whose ids and lengths are constants
    /// in range by construction; out-of-range input is masked rather than trusted.
    pub(crate) const fn from_valid(id: u16, len: u8, data: [u8; 8]) -> Self {
        let len = if len as usize > MAX_DATA_LEN { 8 } else { len };
        let mut d = [0u8; 8];
        let mut i = 0;
        while i < len as usize {
            d[i] = data[i];
            i += 1;
        }
        Self {
            id: id & MAX_STANDARD_ID,
            len,
            data: d,
        }
    }

    /// The 11-bit identifier (COB-ID).
    pub const fn id(&self) -> u16 {
        self.id
    }

    /// Data length code, 0..=8.
    pub const fn len(&self) -> usize {
        self.len as usize
    }

    /// True for a frame without data bytes (e.g. SYNC).
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The payload, `len()` bytes.
    pub fn data(&self) -> &[u8] {
        &self.data[..self.len as usize]
    }

    /// All 8 data bytes (zero beyond `len()`).
    pub const fn raw_data(&self) -> [u8; 8] {
        self.data
    }

    /// The socketcan frame, for `socketcan::CanSocket::write_frame` ([`socketcan::Socket`]).
    ///
    /// Cannot fail for a valid [`CanFrame`]; the `Result` exists because the socketcan
    /// constructors return `Option`, and this crate does not `unwrap`.
    pub fn to_socketcan(&self) -> Result<socketcan::CanFrame, FrameError> {
        let id = StandardId::new(self.id).ok_or(FrameError::IdOutOfRange {
            id: u32::from(self.id),
        })?;
        socketcan::CanFrame::new(id, self.data())
            .ok_or(FrameError::LengthOutOfRange { len: self.len() })
    }
}

impl From<CanFrame> for RawCanFrame {
    fn from(f: CanFrame) -> Self {
        RawCanFrame {
            id: u32::from(f.id),
            len: f.len,
            _pad: [0; 3],
            data: f.data,
        }
    }
}

impl TryFrom<RawCanFrame> for CanFrame {
    type Error = FrameError;

    /// Validates a frame read from shared memory (the sim bus): another process wrote it.
    fn try_from(r: RawCanFrame) -> Result<Self, FrameError> {
        CanFrame::from_parts(r.id, usize::from(r.len), r.data)
    }
}

impl TryFrom<&RawCanFrame> for CanFrame {
    type Error = FrameError;

    fn try_from(r: &RawCanFrame) -> Result<Self, FrameError> {
        CanFrame::try_from(*r)
    }
}

impl TryFrom<&socketcan::CanFrame> for CanFrame {
    type Error = FrameError;

    fn try_from(f: &socketcan::CanFrame) -> Result<Self, FrameError> {
        match f {
            socketcan::CanFrame::Error(_) => Err(FrameError::ErrorFrame),
            socketcan::CanFrame::Remote(r) => Err(FrameError::Remote { id: id_raw(r.id()) }),
            socketcan::CanFrame::Data(d) => match d.id() {
                socketcan::Id::Extended(e) => Err(FrameError::Extended { id: e.as_raw() }),
                socketcan::Id::Standard(s) => CanFrame::new(s.as_raw(), d.data()),
            },
        }
    }
}

impl TryFrom<socketcan::CanFrame> for CanFrame {
    type Error = FrameError;

    fn try_from(f: socketcan::CanFrame) -> Result<Self, FrameError> {
        CanFrame::try_from(&f)
    }
}

impl TryFrom<CanFrame> for socketcan::CanFrame {
    type Error = FrameError;

    fn try_from(f: CanFrame) -> Result<Self, FrameError> {
        f.to_socketcan()
    }
}

fn id_raw(id: socketcan::Id) -> u32 {
    match id {
        socketcan::Id::Standard(s) => u32::from(s.as_raw()),
        socketcan::Id::Extended(e) => e.as_raw(),
    }
}

/// The list is full: the frame was not added.
///
/// Safety reaction: the caller counts it; for the egress this cannot happen with a configuration
/// that passed [`crate::busload::check`] (at most 2 + 2 x drives frames per bus and cycle).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("frame list full ({FRAME_LIST_CAPACITY} frames)")]
pub struct FrameListFull;

/// Up to [`FRAME_LIST_CAPACITY`] frames in bus order, without allocation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameList {
    frames: [CanFrame; FRAME_LIST_CAPACITY],
    len: usize,
}

impl Default for FrameList {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameList {
    /// An empty list.
    pub const fn new() -> Self {
        Self {
            frames: [CanFrame {
                id: 0,
                len: 0,
                data: [0; 8],
            }; FRAME_LIST_CAPACITY],
            len: 0,
        }
    }

    /// Appends a frame.
    pub fn push(&mut self, f: CanFrame) -> Result<(), FrameListFull> {
        let slot = self.frames.get_mut(self.len).ok_or(FrameListFull)?;
        *slot = f;
        self.len += 1;
        Ok(())
    }

    /// Appends every frame of `frames`; stops at the first that does not fit.
    pub fn extend_from_slice(&mut self, frames: &[CanFrame]) -> Result<(), FrameListFull> {
        frames.iter().try_for_each(|f| self.push(*f))
    }

    /// Removes every frame.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Number of frames.
    pub const fn len(&self) -> usize {
        self.len
    }

    /// True when empty.
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// True when no further frame fits.
    pub const fn is_full(&self) -> bool {
        self.len >= FRAME_LIST_CAPACITY
    }

    /// The frames, in insertion (bus) order.
    pub fn as_slice(&self) -> &[CanFrame] {
        &self.frames[..self.len]
    }

    /// Iterates over the frames.
    pub fn iter(&self) -> core::slice::Iter<'_, CanFrame> {
        self.as_slice().iter()
    }

    /// A [`CanBatch`] for the iceoryx2 sim bus.
    pub fn to_batch(&self, header: Header, bus: u32) -> CanBatch {
        let mut b = CanBatch {
            header,
            bus,
            count: 0,
            frames: [RawCanFrame::default(); CAN_BATCH_FRAMES],
        };
        for (dst, src) in b.frames.iter_mut().zip(self.iter()) {
            *dst = RawCanFrame::from(*src);
        }
        // len <= CAN_BATCH_FRAMES = 32 by construction.
        b.count = self.len as u32;
        b
    }

    /// Reads a [`CanBatch`] written by another process. Malformed frames (and a `count` above
    /// the capacity) are skipped; the number of skipped frames is returned for the caller to count.
    pub fn from_batch(batch: &CanBatch) -> (Self, u32) {
        let mut out = Self::new();
        let n = (batch.count as usize).min(CAN_BATCH_FRAMES);
        let mut rejected = batch.count.saturating_sub(n as u32);
        for raw in &batch.frames[..n] {
            match CanFrame::try_from(raw) {
                Ok(f) => {
                    if out.push(f).is_err() {
                        rejected += 1;
                    }
                }
                Err(_) => rejected += 1,
            }
        }
        (out, rejected)
    }
}

impl<'a> IntoIterator for &'a FrameList {
    type Item = &'a CanFrame;
    type IntoIter = core::slice::Iter<'a, CanFrame>;

    fn into_iter(self) -> Self::IntoIter {
        self.iter()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn constructor_validates() {
        assert!(CanFrame::new(0x7FF, &[1, 2, 3]).is_ok());
        assert_eq!(
            CanFrame::new(0x800, &[]),
            Err(FrameError::IdOutOfRange { id: 0x800 })
        );
        assert_eq!(
            CanFrame::new(0x100, &[0; 9]),
            Err(FrameError::LengthOutOfRange { len: 9 })
        );
        assert_eq!(
            CanFrame::from_parts(0x1_0000, 0, [0; 8]),
            Err(FrameError::IdOutOfRange { id: 0x1_0000 })
        );
        let f = CanFrame::from_parts(0x181, 2, [1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        assert_eq!(f.data(), &[1, 2]);
        assert_eq!(f.raw_data(), [1, 2, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn malformed_raw_frames_are_errors() {
        let mut r = RawCanFrame {
            id: 0x900,
            len: 2,
            ..Default::default()
        };
        assert!(matches!(
            CanFrame::try_from(r),
            Err(FrameError::IdOutOfRange { .. })
        ));
        r.id = 0x181;
        r.len = 200;
        assert_eq!(
            CanFrame::try_from(r),
            Err(FrameError::LengthOutOfRange { len: 200 })
        );
    }

    #[test]
    fn socketcan_rejects_non_data_frames() {
        let ext =
            socketcan::CanFrame::new(socketcan::ExtendedId::new(0x12345).unwrap(), &[1]).unwrap();
        assert_eq!(
            CanFrame::try_from(&ext),
            Err(FrameError::Extended { id: 0x12345 })
        );
        let rtr = socketcan::CanFrame::new_remote(StandardId::new(0x181).unwrap(), 6).unwrap();
        assert_eq!(
            CanFrame::try_from(&rtr),
            Err(FrameError::Remote { id: 0x181 })
        );
    }

    #[test]
    fn socketcan_text_matches_candump() {
        let f = CanFrame::new(0x201, &[0x0F, 0x00, 0x40, 0xE2, 0x01, 0x00]).unwrap();
        let s = f.to_socketcan().unwrap();
        assert_eq!(format!("{s:X}"), "201#0F0040E20100");
    }

    #[test]
    fn list_capacity_and_batch_round_trip() {
        let mut l = FrameList::new();
        for i in 0..FRAME_LIST_CAPACITY {
            l.push(CanFrame::new(i as u16, &[i as u8]).unwrap())
                .unwrap();
        }
        assert!(l.is_full());
        assert_eq!(l.push(CanFrame::default()), Err(FrameListFull));
        let b = l.to_batch(Header::new(3, 4), 1);
        assert_eq!(b.count, 32);
        let (back, rej) = FrameList::from_batch(&b);
        assert_eq!(rej, 0);
        assert_eq!(back, l);

        let mut bad = b;
        bad.frames[5].len = 9;
        bad.count = 40;
        let (back, rej) = FrameList::from_batch(&bad);
        assert_eq!(back.len(), 31);
        assert_eq!(rej, 1 + 8);
    }

    proptest! {
        #[test]
        fn round_trips(id in 0u16..=0x7FF, data in proptest::collection::vec(any::<u8>(), 0..=8)) {
            let f = CanFrame::new(id, &data).unwrap();
            prop_assert_eq!(CanFrame::try_from(RawCanFrame::from(f)).unwrap(), f);
            let s = socketcan::CanFrame::try_from(f).unwrap();
            prop_assert_eq!(CanFrame::try_from(&s).unwrap(), f);
            prop_assert_eq!(f.data(), &data[..]);
        }

        #[test]
        fn raw_never_panics(id in any::<u32>(), len in any::<u8>(), data in any::<[u8; 8]>()) {
            let r = RawCanFrame { id, len, _pad: [0; 3], data };
            let ok = id <= 0x7FF && len <= 8;
            prop_assert_eq!(CanFrame::try_from(r).is_ok(), ok);
        }
    }
}
