//! The socket baseline: the classic design the iceoryx2 pipeline is compared with. Every sample
//! is copied into one Unix datagram per subscriber; a stage blocks on its input socket.
//!
//! Layout under the run's socket directory: one directory per topic (`master`, `bus_3_tx`), in
//! it one socket per subscriber, bound by the subscriber (`<role>.sock`). A publisher sends to
//! every socket of its topic's directory; it looks at the directory again whenever the
//! directory changed (a `stat` per publish, no allocation unless it changed: a subscriber
//! started or restarted), so start order does not matter. A full or vanished subscriber drops
//! the sample for that subscriber only (non-blocking sends), as a dead consumer must never block
//! a producer.

use super::{Inlet, Outlet, Topic, Transport, TransportError};
use microhand_types::sample::{Message, bytes_of, from_bytes};
use std::ffi::CString;
use std::os::fd::AsRawFd;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};

/// Largest sample a socket carries (a receive buffer of this size lives on the stack).
pub const MAX_SAMPLE: usize = 4096;

/// Unix datagram ports of one process.
pub struct Sockets {
    dir: PathBuf,
    me: String,
    inlets: u32,
}

impl Sockets {
    /// Ports of process `role` under the socket directory `dir` (created if missing).
    pub fn new(dir: &Path, role: &str) -> Result<Self, TransportError> {
        std::fs::create_dir_all(dir).map_err(|source| TransportError::Socket {
            path: dir.display().to_string(),
            source,
        })?;
        Ok(Self {
            dir: dir.to_path_buf(),
            me: role.to_string(),
            inlets: 0,
        })
    }

    fn topic_dir(&self, topic: &Topic) -> Result<PathBuf, TransportError> {
        let d = self.dir.join(topic.name.replace('/', "_"));
        std::fs::create_dir_all(&d).map_err(|source| TransportError::Socket {
            path: d.display().to_string(),
            source,
        })?;
        Ok(d)
    }
}

fn sock_err(path: &Path) -> impl FnOnce(std::io::Error) -> TransportError + '_ {
    move |source| TransportError::Socket {
        path: path.display().to_string(),
        source,
    }
}

/// A bound input socket.
pub struct SocketInlet<M: Message> {
    sock: UnixDatagram,
    path: PathBuf,
    /// Datagrams of the wrong size (dropped).
    pub malformed: u64,
    _m: core::marker::PhantomData<M>,
}

impl<M: Message> Drop for SocketInlet<M> {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

fn poll_in(fd: i32, timeout_ns: u64) -> bool {
    let mut pfd = libc::pollfd {
        fd,
        events: libc::POLLIN,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
    };
    // SAFETY: one valid pollfd, a valid timespec, no signal mask change.
    let n = unsafe { libc::ppoll(&mut pfd, 1, &ts, core::ptr::null()) };
    n > 0 && pfd.revents & libc::POLLIN != 0
}

impl<M: Message> Inlet<M> for SocketInlet<M> {
    fn receive(&mut self) -> Option<M> {
        let mut buf = [0u8; MAX_SAMPLE];
        while let Ok(n) = self.sock.recv(&mut buf) {
            match from_bytes::<M>(&buf[..n]) {
                Some(m) => return Some(m),
                None => self.malformed += 1,
            }
        }
        None
    }

    fn has_samples(&self) -> bool {
        poll_in(self.sock.as_raw_fd(), 0)
    }

    fn wait(&mut self, timeout_ns: u64) -> bool {
        poll_in(self.sock.as_raw_fd(), timeout_ns)
    }

    fn clear_events(&mut self) -> bool {
        false
    }
}

/// A publisher to every subscriber socket of one topic.
pub struct SocketOutlet<M: Message> {
    dir: PathBuf,
    dir_c: CString,
    stamp: (i64, i64),
    peers: Vec<UnixDatagram>,
    /// Sends that failed (a full or vanished subscriber).
    pub dropped: u64,
    _m: core::marker::PhantomData<M>,
}

impl<M: Message> SocketOutlet<M> {
    fn dir_stamp(&self) -> Option<(i64, i64)> {
        // SAFETY: stat is plain data; zeroed is a valid value to be overwritten.
        let mut st: libc::stat = unsafe { core::mem::zeroed() };
        // SAFETY: a NUL-terminated path and a writable stat.
        let rc = unsafe { libc::stat(self.dir_c.as_ptr(), &mut st) };
        (rc == 0).then_some((st.st_mtime, st.st_mtime_nsec))
    }

    /// Connects to every subscriber socket now in the topic directory.
    fn rescan(&mut self) {
        self.peers.clear();
        let Ok(entries) = std::fs::read_dir(&self.dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "sock") {
                if let Ok(s) = UnixDatagram::unbound() {
                    if s.set_nonblocking(true).is_ok() && s.connect(&p).is_ok() {
                        self.peers.push(s);
                    }
                }
            }
        }
    }
}

impl<M: Message> Outlet<M> for SocketOutlet<M> {
    fn publish(&mut self, m: &M) -> bool {
        if let Some(st) = self.dir_stamp()
            && st != self.stamp
        {
            self.stamp = st;
            self.rescan();
        }
        let bytes = bytes_of(m);
        let mut ok = true;
        for p in &self.peers {
            if p.send(bytes).is_err() {
                self.dropped += 1;
                ok = false;
            }
        }
        ok
    }

    fn notify(&mut self) {}
}

impl Transport for Sockets {
    type Inlet<M: Message> = SocketInlet<M>;
    type Outlet<M: Message> = SocketOutlet<M>;

    fn name(&self) -> &'static str {
        "sockets"
    }

    fn inlet<M: Message>(
        &mut self,
        topic: &Topic,
        _wake: bool,
    ) -> Result<Self::Inlet<M>, TransportError> {
        let dir = self.topic_dir(topic)?;
        let n = self.inlets;
        self.inlets += 1;
        let name = if n == 0 {
            format!("{}.sock", self.me)
        } else {
            format!("{}.{n}.sock", self.me)
        };
        let path = dir.join(name);
        let _ = std::fs::remove_file(&path);
        let sock = UnixDatagram::bind(&path).map_err(sock_err(&path))?;
        sock.set_nonblocking(true).map_err(sock_err(&path))?;
        Ok(SocketInlet {
            sock,
            path,
            malformed: 0,
            _m: core::marker::PhantomData,
        })
    }

    fn outlet<M: Message>(&mut self, topic: &Topic) -> Result<Self::Outlet<M>, TransportError> {
        let dir = self.topic_dir(topic)?;
        let dir_c =
            CString::new(dir.as_os_str().as_bytes()).map_err(|_| TransportError::Socket {
                path: dir.display().to_string(),
                source: std::io::Error::from(std::io::ErrorKind::InvalidInput),
            })?;
        let mut o = SocketOutlet {
            dir,
            dir_c,
            stamp: (0, 0),
            peers: Vec::with_capacity(16),
            dropped: 0,
            _m: core::marker::PhantomData,
        };
        if let Some(st) = o.dir_stamp() {
            o.stamp = st;
        }
        o.rescan();
        Ok(o)
    }

    fn pollable(&self) -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::sample::SafetySample;

    #[test]
    fn a_subscriber_started_after_its_publisher_is_found() {
        let dir = std::env::temp_dir().join(format!("mh-uds-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut a = Sockets::new(&dir, "a").unwrap();
        let mut b = Sockets::new(&dir, "b").unwrap();
        let topic = Topic::of::<SafetySample>();
        let mut out = a.outlet::<SafetySample>(&topic).unwrap();
        let s = SafetySample {
            seq: 7,
            ..SafetySample::default()
        };
        assert!(out.publish(&s), "no subscriber yet: nothing to fail");
        let mut inlet = b.inlet::<SafetySample>(&topic, true).unwrap();
        assert!(!inlet.has_samples());
        assert!(out.publish(&s));
        assert!(inlet.wait(1_000_000_000));
        assert_eq!(inlet.receive().map(|x| x.seq), Some(7));
        assert_eq!(inlet.receive(), None);
        // A datagram of another size is dropped and counted.
        let raw = UnixDatagram::unbound().unwrap();
        raw.send_to(b"junk", &inlet.path).unwrap();
        assert_eq!(inlet.receive(), None);
        assert_eq!(inlet.malformed, 1);
        drop(inlet);
        assert!(!out.publish(&s) || out.dropped == 0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
