//! Where frames go: a [`CanBackend`] per process, selected by `can.backend` and never swapped
//! silently (a missing SocketCAN is an error, not a reason to fall back to the simulator).
//!
//! [`SocketCanBackend`] opens one raw `CAN_RAW` socket per configured interface, non-blocking, so
//! `receive` drains what arrived since the last cycle and never waits. The sim backend (iceoryx2
//! `CanBatch` samples to the drive simulator) lives in the egress binary, built on
//! [`FrameList::to_batch`] / [`FrameList::from_batch`].

use crate::frame::{CanFrame, FrameError, FrameList};
use socketcan::{CanSocket, Socket};
use std::io;

/// errno of `socket(AF_CAN)` on a kernel without SocketCAN (EAFNOSUPPORT).
pub const ERRNO_NO_AF_CAN: i32 = 97;
/// errno for an interface that does not exist (ENODEV).
pub const ERRNO_NO_DEVICE: i32 = 19;
/// errno for an interface that is down (ENETDOWN).
pub const ERRNO_NET_DOWN: i32 = 100;

/// A backend failure.
///
/// Safety reaction, in every case: the egress process reports it and exits (or refuses to
/// start); the drives then lose SYNC and RPDOs and fault on their own SYNC / heartbeat-consumer
/// timeout (0x6007 = fault). There is no fallback to another backend.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BackendError {
    /// An interface could not be opened. Reaction: the egress does not start.
    #[error("cannot open CAN interface {interface:?}: {reason} ({message})")]
    Open {
        /// Interface name.
        interface: String,
        /// OS error number, when there is one.
        errno: Option<i32>,
        /// Our reading of the errno (97: kernel has no SocketCAN, 19: no such interface).
        reason: &'static str,
        /// The OS error text.
        message: String,
    },
    /// A bus index that this backend does not have. Reaction: programming error, process exits.
    #[error("no CAN bus with index {bus}")]
    NoSuchBus {
        /// The index.
        bus: usize,
    },
    /// Writing a frame failed (not a full queue). Reaction: the process exits.
    #[error("CAN bus {bus}: write failed ({kind:?}, errno {errno:?})")]
    Send {
        /// Bus index.
        bus: usize,
        /// Error kind.
        kind: io::ErrorKind,
        /// OS error number.
        errno: Option<i32>,
    },
    /// The kernel transmit queue is full (ENOBUFS / would block): the bus is not draining, e.g.
    /// unplugged or bus-off. Reaction: the cycle's remaining frames are dropped and the error is
    /// reported; the drives fault on SYNC loss if it persists.
    #[error("CAN bus {bus}: transmit queue full ({sent} of {total} frames sent)")]
    TxQueueFull {
        /// Bus index.
        bus: usize,
        /// Frames written before the queue was full.
        sent: usize,
        /// Frames of the cycle.
        total: usize,
    },
    /// Reading failed. Reaction: the process exits.
    #[error("CAN bus {bus}: read failed ({kind:?}, errno {errno:?})")]
    Receive {
        /// Bus index.
        bus: usize,
        /// Error kind.
        kind: io::ErrorKind,
        /// OS error number.
        errno: Option<i32>,
    },
    /// More frames arrived than one [`FrameList`] holds. Reaction: `out` holds the first
    /// [`crate::frame::FRAME_LIST_CAPACITY`] frames; the rest stay queued for the next cycle.
    #[error("CAN bus {bus}: more than one frame list of frames received this cycle")]
    RxOverflow {
        /// Bus index.
        bus: usize,
    },
    /// A frame to send is invalid (cannot happen for a [`CanFrame`]). Reaction: the process exits.
    #[error("CAN bus {bus}: {source}")]
    Frame {
        /// Bus index.
        bus: usize,
        /// The frame error.
        source: FrameError,
    },
}

/// What the egress needs from a bus: send the cycle's frames, drain what was received.
pub trait CanBackend {
    /// Sends `frames` on bus `bus`, in order.
    fn send(&mut self, bus: usize, frames: &[CanFrame]) -> Result<(), BackendError>;
    /// Appends the frames received on bus `bus` since the last call to `out` (non-blocking).
    fn receive(&mut self, bus: usize, out: &mut FrameList) -> Result<(), BackendError>;
}

/// Our reading of an `open` errno.
pub const fn open_reason(errno: Option<i32>) -> &'static str {
    match errno {
        Some(ERRNO_NO_AF_CAN) => "the kernel has no SocketCAN (AF_CAN not supported)",
        Some(ERRNO_NO_DEVICE) => "no such interface",
        Some(ERRNO_NET_DOWN) => "interface is down",
        Some(1) | Some(13) => "permission denied",
        _ => "OS error",
    }
}

/// The outcome of offering one received socketcan frame to a list.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Accepted {
    /// Added.
    Added,
    /// Not a classic 11-bit data frame (remote, extended or error frame): ignored, counted.
    Ignored(FrameError),
    /// The list is full.
    Full,
}

/// Converts and appends one received frame (the framing half of `receive`, testable without a bus).
pub fn accept(frame: &socketcan::CanFrame, out: &mut FrameList) -> Accepted {
    match CanFrame::try_from(frame) {
        Ok(f) => match out.push(f) {
            Ok(()) => Accepted::Added,
            Err(_) => Accepted::Full,
        },
        Err(e) => Accepted::Ignored(e),
    }
}

/// Linux SocketCAN, one raw socket per interface.
#[derive(Debug)]
pub struct SocketCanBackend {
    sockets: Vec<(String, CanSocket)>,
    ignored: u64,
    last_ignored: Option<FrameError>,
}

impl SocketCanBackend {
    /// Opens every interface (index = bus index), non-blocking. Fails on the first interface
    /// that cannot be opened, naming it and the OS error.
    pub fn open<S: AsRef<str>>(interfaces: &[S]) -> Result<Self, BackendError> {
        let mut sockets = Vec::with_capacity(interfaces.len());
        for name in interfaces {
            let name = name.as_ref();
            let open_err = |e: io::Error| BackendError::Open {
                interface: name.to_owned(),
                errno: e.raw_os_error(),
                reason: open_reason(e.raw_os_error()),
                message: e.to_string(),
            };
            let s = CanSocket::open(name).map_err(open_err)?;
            s.set_nonblocking(true).map_err(open_err)?;
            sockets.push((name.to_owned(), s));
        }
        Ok(Self {
            sockets,
            ignored: 0,
            last_ignored: None,
        })
    }

    /// Opens the interfaces of `cfg.can.bus`, in bus order.
    pub fn from_config(cfg: &microhand_types::config::Config) -> Result<Self, BackendError> {
        let names: Vec<&str> = cfg.can.bus.iter().map(|b| b.interface.as_str()).collect();
        Self::open(&names)
    }

    /// Interface name of bus `bus`.
    pub fn interface(&self, bus: usize) -> Option<&str> {
        self.sockets.get(bus).map(|(n, _)| n.as_str())
    }

    /// Received frames ignored since start (remote, extended, error frames) and the last reason.
    pub const fn ignored(&self) -> (u64, Option<FrameError>) {
        (self.ignored, self.last_ignored)
    }
}

impl CanBackend for SocketCanBackend {
    fn send(&mut self, bus: usize, frames: &[CanFrame]) -> Result<(), BackendError> {
        let (_, sock) = self
            .sockets
            .get(bus)
            .ok_or(BackendError::NoSuchBus { bus })?;
        for (i, f) in frames.iter().enumerate() {
            let sf = f
                .to_socketcan()
                .map_err(|source| BackendError::Frame { bus, source })?;
            if let Err(e) = sock.write_frame(&sf) {
                // ENOBUFS (105) is how a full CAN tx queue shows on Linux.
                if e.kind() == io::ErrorKind::WouldBlock || e.raw_os_error() == Some(105) {
                    return Err(BackendError::TxQueueFull {
                        bus,
                        sent: i,
                        total: frames.len(),
                    });
                }
                return Err(BackendError::Send {
                    bus,
                    kind: e.kind(),
                    errno: e.raw_os_error(),
                });
            }
        }
        Ok(())
    }

    fn receive(&mut self, bus: usize, out: &mut FrameList) -> Result<(), BackendError> {
        let (_, sock) = self
            .sockets
            .get(bus)
            .ok_or(BackendError::NoSuchBus { bus })?;
        loop {
            if out.is_full() {
                return Err(BackendError::RxOverflow { bus });
            }
            match sock.read_frame() {
                Ok(f) => match accept(&f, out) {
                    Accepted::Added => {}
                    Accepted::Ignored(e) => {
                        self.ignored += 1;
                        self.last_ignored = Some(e);
                    }
                    Accepted::Full => return Err(BackendError::RxOverflow { bus }),
                },
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(()),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => {
                    return Err(BackendError::Receive {
                        bus,
                        kind: e.kind(),
                        errno: e.raw_os_error(),
                    });
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::{Rpdo1, Tpdo1, sync};
    use socketcan::{EmbeddedFrame, ExtendedId, StandardId};

    #[test]
    fn open_failure_names_interface_and_errno() {
        // This host has no SocketCAN; either way a missing interface must be a typed error.
        let e = SocketCanBackend::open(&["mhnone9"]).unwrap_err();
        match &e {
            BackendError::Open {
                interface, errno, ..
            } => {
                assert_eq!(interface, "mhnone9");
                assert!(
                    matches!(errno, Some(ERRNO_NO_DEVICE) | Some(ERRNO_NO_AF_CAN)),
                    "{e}"
                );
            }
            other => panic!("unexpected {other}"),
        }
        let text = e.to_string();
        assert!(text.contains("mhnone9"), "{text}");
        assert!(
            text.contains("no such interface") || text.contains("no SocketCAN"),
            "{text}"
        );
        assert_eq!(
            open_reason(Some(97)),
            "the kernel has no SocketCAN (AF_CAN not supported)"
        );
    }

    #[test]
    fn socket_framing_round_trip() {
        let frames = [
            sync(),
            Rpdo1 {
                controlword: 0x0F,
                target: -123_456,
            }
            .encode(2),
            Tpdo1 {
                statusword: 0x0237,
                actual: 7,
            }
            .encode(1),
        ];
        let mut out = FrameList::new();
        for f in &frames {
            let sf = f.to_socketcan().unwrap();
            assert_eq!(sf.dlc(), f.len());
            assert!(!sf.is_extended());
            assert_eq!(accept(&sf, &mut out), Accepted::Added);
        }
        assert_eq!(out.as_slice(), &frames);

        let ext = socketcan::CanFrame::new(ExtendedId::new(0x181).unwrap(), &[0]).unwrap();
        assert!(matches!(
            accept(&ext, &mut out),
            Accepted::Ignored(FrameError::Extended { .. })
        ));
        let rtr = socketcan::CanFrame::new_remote(StandardId::new(0x701).unwrap(), 1).unwrap();
        assert!(matches!(
            accept(&rtr, &mut out),
            Accepted::Ignored(FrameError::Remote { .. })
        ));
        let mut full = FrameList::new();
        for _ in 0..crate::frame::FRAME_LIST_CAPACITY {
            full.push(sync()).unwrap();
        }
        assert_eq!(
            accept(&frames[0].to_socketcan().unwrap(), &mut full),
            Accepted::Full
        );
    }
}
