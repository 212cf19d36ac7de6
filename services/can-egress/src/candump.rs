//! candump `-L` log lines: `(sec.usec) iface ID#DATA`, the interchange format of can-utils,
//! python-can (`CanutilsLogWriter`/`Reader`) and `socketcan::dump`.
//!
//! Why this format: a run can be recorded on the sim bus and on a real bus alike and then be
//! replayed or decoded by outside tools (cantools with `config/microhand-cia402.dbc`, python-can).
//! We write exactly what `candump -L` writes (can-utils `candump.c`: `(%010llu.%06llu)`, 3 hex
//! digits for an 11-bit id, uppercase data, no direction suffix). The parser also accepts the
//! ` R`/` T` suffix that `candump -x` and python-can append, and `.` separators in the data.
//!
//! Timestamps are wall-clock (`CLOCK_REALTIME`) nanoseconds given by the caller, truncated to µs.
//! [`format_line`] writes into a caller buffer without allocating; [`write_line`] goes to any
//! [`std::io::Write`] and belongs to a logging thread, not to the real-time path.

use crate::frame::{CanFrame, FrameError};
use core::fmt::Write as _;

/// Longest line [`format_line`] can produce (20-digit seconds, 15-character interface, 8 bytes).
pub const MAX_LINE_LEN: usize = 72;

/// Direction suffix of a `candump -x` style line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// ` R`: received.
    Received,
    /// ` T`: transmitted.
    Transmitted,
}

/// A log line that cannot be written or parsed.
///
/// Safety reaction: none needed, logs are diagnostics; the logging thread counts the line and
/// goes on, a parser reports the line number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CandumpError {
    /// The output buffer is shorter than the line. Reaction: line not written.
    #[error("buffer too small for a candump line")]
    BufferTooSmall,
    /// Interface name empty, longer than 15 bytes or containing whitespace or `#`.
    /// Reaction: line not written.
    #[error("interface name must be 1..=15 characters without spaces or '#'")]
    BadInterface,
    /// `(sec.usec)` missing or malformed (six fractional digits required). Reaction: line refused.
    #[error("bad timestamp field (expected `(seconds.microseconds)`)")]
    BadTimestamp,
    /// Fewer than three fields. Reaction: line refused.
    #[error("line ends early (expected `(time) iface ID#DATA`)")]
    MissingField,
    /// Identifier not 3 hex digits. Reaction: line refused.
    #[error("bad CAN id (expected 3 hex digits)")]
    BadId,
    /// Odd number of hex digits or a non-hex character in the data. Reaction: line refused.
    #[error("bad data field (expected pairs of hex digits)")]
    BadData,
    /// Remote, CAN FD, CAN XL or 29-bit frames: not used by this master. Reaction: line refused.
    #[error("unsupported frame form (remote, FD, XL or extended id)")]
    Unsupported,
    /// A fourth field other than `R` or `T`. Reaction: line refused.
    #[error("bad direction suffix (expected R or T)")]
    BadDirection,
    /// The frame itself is invalid (more than 8 bytes). Reaction: line refused.
    #[error(transparent)]
    Frame(#[from] FrameError),
}

/// One parsed log line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Record<'a> {
    /// Timestamp, µs since the epoch.
    pub t_us: u64,
    /// Interface name.
    pub iface: &'a str,
    /// The frame.
    pub frame: CanFrame,
    /// Direction suffix, when present.
    pub direction: Option<Direction>,
}

struct Cursor<'a> {
    buf: &'a mut [u8],
    pos: usize,
}

impl core::fmt::Write for Cursor<'_> {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        let end = self.pos.checked_add(s.len()).ok_or(core::fmt::Error)?;
        let dst = self.buf.get_mut(self.pos..end).ok_or(core::fmt::Error)?;
        dst.copy_from_slice(s.as_bytes());
        self.pos = end;
        Ok(())
    }
}

fn valid_iface(iface: &str) -> bool {
    !iface.is_empty()
        && iface.len() <= 15
        && !iface.bytes().any(|b| b.is_ascii_whitespace() || b == b'#')
}

/// Writes `(sec.usec) iface ID#DATA` (no newline) into `buf`; returns the length written.
pub fn format_line(
    buf: &mut [u8],
    wall_ns: u64,
    iface: &str,
    frame: &CanFrame,
) -> Result<usize, CandumpError> {
    if !valid_iface(iface) {
        return Err(CandumpError::BadInterface);
    }
    let t_us = wall_ns / 1000;
    let mut c = Cursor { buf, pos: 0 };
    let mut body = || -> core::fmt::Result {
        write!(
            c,
            "({:010}.{:06}) {} {:03X}#",
            t_us / 1_000_000,
            t_us % 1_000_000,
            iface,
            frame.id()
        )?;
        for b in frame.data() {
            write!(c, "{b:02X}")?;
        }
        Ok(())
    };
    body().map_err(|_| CandumpError::BufferTooSmall)?;
    Ok(c.pos)
}

/// Writes one line plus `\n` to `w` (logging thread; a single `write_all` per line).
pub fn write_line<W: std::io::Write>(
    w: &mut W,
    wall_ns: u64,
    iface: &str,
    frame: &CanFrame,
) -> std::io::Result<()> {
    let mut buf = [0u8; MAX_LINE_LEN + 1];
    let n = format_line(&mut buf, wall_ns, iface, frame)
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))?;
    buf[n] = b'\n';
    w.write_all(&buf[..=n])
}

fn hex_nibble(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    }
}

/// Parses one candump `-L` line (surrounding whitespace and a trailing newline are ignored).
pub fn parse_line(line: &str) -> Result<Record<'_>, CandumpError> {
    let mut fields = line.split_ascii_whitespace();
    let ts = fields.next().ok_or(CandumpError::MissingField)?;
    let iface = fields.next().ok_or(CandumpError::MissingField)?;
    let body = fields.next().ok_or(CandumpError::MissingField)?;
    let direction = match fields.next() {
        None => None,
        Some("R") => Some(Direction::Received),
        Some("T") => Some(Direction::Transmitted),
        Some(_) => return Err(CandumpError::BadDirection),
    };
    if fields.next().is_some() {
        return Err(CandumpError::BadDirection);
    }

    let inner = ts
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or(CandumpError::BadTimestamp)?;
    let (sec, usec) = inner.split_once('.').ok_or(CandumpError::BadTimestamp)?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(sec) || usec.len() != 6 || !digits(usec) {
        return Err(CandumpError::BadTimestamp);
    }
    let sec: u64 = sec.parse().map_err(|_| CandumpError::BadTimestamp)?;
    let usec: u64 = usec.parse().map_err(|_| CandumpError::BadTimestamp)?;
    let t_us = sec
        .checked_mul(1_000_000)
        .and_then(|v| v.checked_add(usec))
        .ok_or(CandumpError::BadTimestamp)?;

    let (id, data) = body.split_once('#').ok_or(CandumpError::BadId)?;
    if id.len() == 8 {
        return Err(CandumpError::Unsupported);
    }
    if id.len() != 3 {
        return Err(CandumpError::BadId);
    }
    let mut idv: u16 = 0;
    for b in id.bytes() {
        idv = (idv << 4) | u16::from(hex_nibble(b).ok_or(CandumpError::BadId)?);
    }
    if data.starts_with('#') || data.starts_with('R') || data.starts_with('r') || data.contains('_')
    {
        return Err(CandumpError::Unsupported);
    }
    let mut bytes = [0u8; 8];
    let mut n = 0usize;
    let mut hi: Option<u8> = None;
    for b in data.bytes() {
        if b == b'.' && hi.is_none() {
            continue;
        }
        let v = hex_nibble(b).ok_or(CandumpError::BadData)?;
        match hi.take() {
            None => hi = Some(v),
            Some(h) => {
                let slot = bytes
                    .get_mut(n)
                    .ok_or(FrameError::LengthOutOfRange { len: n + 1 })?;
                *slot = (h << 4) | v;
                n += 1;
            }
        }
    }
    if hi.is_some() {
        return Err(CandumpError::BadData);
    }
    let frame = CanFrame::new(idv, &bytes[..n])?;
    Ok(Record {
        t_us,
        iface,
        frame,
        direction,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::{Rpdo1, Tpdo1, sync};
    use socketcan::EmbeddedFrame;

    const T: u64 = 1_700_000_000_123_456_789;

    #[test]
    fn formats_like_candump() {
        let f = CanFrame::new(0x181, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap();
        let mut buf = [0u8; MAX_LINE_LEN];
        let n = format_line(&mut buf, T, "can0", &f).unwrap();
        assert_eq!(
            core::str::from_utf8(&buf[..n]).unwrap(),
            "(1700000000.123456) can0 181#0102030405060708"
        );
        let n = format_line(&mut buf, 5_000_000_007_000, "mh0", &sync()).unwrap();
        assert_eq!(
            core::str::from_utf8(&buf[..n]).unwrap(),
            "(0000005000.000007) mh0 080#"
        );
        let f = Rpdo1 {
            controlword: 0x0F,
            target: 123_456,
        }
        .encode(1);
        let n = format_line(&mut buf, T, "mh0", &f).unwrap();
        assert!(
            core::str::from_utf8(&buf[..n])
                .unwrap()
                .ends_with(" 201#0F0040E20100")
        );
    }

    #[test]
    fn format_errors() {
        let f = CanFrame::new(0x7FF, &[0xFF; 8]).unwrap();
        let mut small = [0u8; 20];
        assert_eq!(
            format_line(&mut small, T, "can0", &f),
            Err(CandumpError::BufferTooSmall)
        );
        let mut buf = [0u8; MAX_LINE_LEN];
        assert_eq!(
            format_line(&mut buf, T, "", &f),
            Err(CandumpError::BadInterface)
        );
        assert_eq!(
            format_line(&mut buf, T, "a b", &f),
            Err(CandumpError::BadInterface)
        );
        assert!(format_line(&mut buf, u64::MAX, "abcdefghijklmno", &f).is_ok());
    }

    #[test]
    fn parses_own_and_foreign_lines() {
        let r = parse_line("(1700000000.123456) can0 181#0102030405060708\n").unwrap();
        assert_eq!(r.t_us, 1_700_000_000_123_456);
        assert_eq!(r.iface, "can0");
        assert_eq!(r.frame.id(), 0x181);
        assert_eq!(r.frame.data(), &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(r.direction, None);
        let r = parse_line("(1700000000.000001) can0 080# R").unwrap();
        assert_eq!((r.frame.id(), r.frame.len()), (0x080, 0));
        assert_eq!(r.direction, Some(Direction::Received));
        let r = parse_line("(1.000000) vcan0 201#0f.00.40.e2.01.00 T").unwrap();
        assert_eq!(r.frame.data(), &[0x0F, 0, 0x40, 0xE2, 1, 0]);
        assert_eq!(r.direction, Some(Direction::Transmitted));
    }

    #[test]
    fn parse_rejects_malformed_lines() {
        let cases: [(&str, CandumpError); 11] = [
            ("", CandumpError::MissingField),
            ("(1.000000) can0", CandumpError::MissingField),
            ("1.000000 can0 181#00", CandumpError::BadTimestamp),
            ("(1.0001) can0 181#00", CandumpError::BadTimestamp),
            ("(1.000000) can0 18#00", CandumpError::BadId),
            ("(1.000000) can0 18G#00", CandumpError::BadId),
            ("(1.000000) can0 181#0", CandumpError::BadData),
            ("(1.000000) can0 181#R", CandumpError::Unsupported),
            ("(1.000000) can0 12345678#00", CandumpError::Unsupported),
            ("(1.000000) can0 181#00 X", CandumpError::BadDirection),
            (
                "(1.000000) can0 181#000102030405060708",
                CandumpError::Frame(FrameError::LengthOutOfRange { len: 9 }),
            ),
        ];
        for (line, want) in cases {
            assert_eq!(parse_line(line), Err(want), "{line:?}");
        }
        assert_eq!(
            parse_line("(1.000000) can0 123##1112233"),
            Err(CandumpError::Unsupported)
        );
    }

    #[test]
    fn round_trip_and_socketcan_reader_agrees() {
        let frames = [
            sync(),
            Rpdo1 {
                controlword: 0x0F,
                target: -42,
            }
            .encode(2),
            Tpdo1 {
                statusword: 0x0237,
                actual: 1_000_000,
            }
            .encode(2),
            crate::canopen::heartbeat(1, crate::canopen::NmtState::Operational),
        ];
        let mut log = Vec::new();
        for (i, f) in frames.iter().enumerate() {
            write_line(&mut log, T + i as u64 * 1_000_000, "mh3", f).unwrap();
        }
        let text = String::from_utf8(log.clone()).unwrap();
        for (line, f) in text.lines().zip(frames.iter()) {
            let r = parse_line(line).unwrap();
            assert_eq!(r.frame, *f);
            assert_eq!(r.iface, "mh3");
        }
        let reader = socketcan::dump::Reader::from_reader(log.as_slice());
        let mut n = 0;
        for (rec, f) in reader.zip(frames.iter()) {
            let rec = rec.unwrap();
            assert_eq!(rec.device, "mh3");
            assert_eq!(rec.t_us, (T + n as u64 * 1_000_000) / 1000);
            assert_eq!(rec.direction, None);
            match rec.frame {
                socketcan::CanAnyFrame::Normal(sf) => {
                    assert_eq!(
                        CanFrame::try_from(&socketcan::CanFrame::Data(sf)).unwrap(),
                        *f
                    );
                    assert_eq!(sf.data(), f.data());
                }
                other => panic!("unexpected frame {other:?}"),
            }
            n += 1;
        }
        assert_eq!(n, frames.len());
    }
}
