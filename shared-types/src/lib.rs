//! Shared types of the MicroHand teleoperation pipeline: the fixed-layout iceoryx2 samples
//! ([`sample`]), the validated configuration ([`config`]), screw-theory primitives used by the
//! master and slave kinematics ([`screw`]), the one function that opens every iceoryx2 service
//! ([`ipc`]) and the process clocks ([`time`]).
//!
//! ```
//! use microhand_types::config::Config;
//! let cfg = Config::default_description().unwrap();
//! assert!(cfg.slave.l4_m > 0.0);
//! ```

pub mod config;
pub mod ipc;
pub mod sample;
pub mod screw;
pub mod time;
