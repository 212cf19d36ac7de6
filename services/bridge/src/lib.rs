//! MicroHand across two hosts: the surgeon's console on one, the patient side on the other
//! (eqs. 28-37 are written for exactly this loop, with the delays T1 and T2).
//!
//! This crate holds what the bridge processes are built from, each part pure and tested on its
//! own:
//! * [`wire`]: the checked, versioned frame a sample crosses the network in;
//! * [`clock`]: the link's round trip, one-way delays, jitter and clock offset from echoed
//!   timestamps, so that the patient side can judge a master sample's age in its own clock;
//! * [`session`]: what each side's bridge does with the frames it receives (the age limit, the
//!   clock conversion, the order check, the delays the motion-scale cap is computed for);
//! * [`link`]: a user-space link emulator (delay, jitter, loss) for tests between network
//!   namespaces, on kernels without netem.
//!
//! ```
//! use microhand_bridge::{clock::LinkEstimator, wire};
//! let mut buf = [0u8; wire::MAX_FRAME];
//! let n = wire::encode_probe(1, 5_000, &mut buf);
//! assert!(matches!(wire::decode(&buf[..n]), Ok(wire::Decoded::Probe { seq: 1, source_ns: 5_000 })));
//! let l = LinkEstimator::new(64);
//! assert_eq!(l.round_trip_ns(), None);
//! ```

pub mod clock;
pub mod link;
pub mod session;
pub mod wire;
