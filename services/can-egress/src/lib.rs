//! MicroHand CAN egress: a CANopen master for CiA 402 drives in Cyclic Synchronous Position mode.
//!
//! The tendon allocation publishes motor targets in encoder counts; this crate turns them, under
//! the watchdog's motion permit, into CAN frames (RPDO1 + SYNC per bus and cycle) and turns the
//! drives' TPDO1, EMCY and heartbeats back into a [`microhand_types::sample::FeedbackSample`].
//!
//! ```text
//!  MotorSample ─┐                     ┌─▶ per bus: [NMT] RPDO1 x drives, SYNC ──▶ CanBackend
//!  SafetySample ┼─▶ master::Egress ───┤
//!  rx frames ───┘      (pure step)    └─▶ FeedbackSample + CycleReport
//! ```
//!
//! Modules, bottom up: [`frame`] (validated 11-bit frames, fixed-capacity lists), [`canopen`]
//! (CiA 301 objects), [`cia402`] (controlword, statusword, states), [`busload`] (start-up load
//! check), [`candump`] (log lines), [`master`] (the egress core), [`backend`] (SocketCAN),
//! [`dbc`] (decoding with `config/microhand-cia402.dbc`).
//!
//! ```
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! use microhand_can::frame::FrameList;
//! use microhand_can::master::{Egress, EgressInput};
//! let cfg = microhand_types::config::Config::default_description()?;
//! let mut egress = Egress::new(&cfg)?;
//! let rx = vec![FrameList::new(); cfg.can.bus.len()];
//! let input = EgressInput { command: None, command_rx_ns: 0, permit: None, rx: &rx };
//! let out = egress.step(&input, 1_000_000);
//! // First cycle: NMT start for both nodes of bus 0, then SYNC (no RPDO before a TPDO).
//! assert_eq!(out.tx(0).len(), 3);
//! assert_eq!(out.tx(0)[2].id(), 0x080);
//! # Ok(()) }
//! ```

pub mod backend;
pub mod busload;
pub mod candump;
pub mod canopen;
pub mod cia402;
pub mod dbc;
pub mod frame;
pub mod master;
pub mod service;

pub use frame::{CanFrame, FrameError, FrameList};
pub use master::{Egress, EgressError, EgressInput, EgressOutput, Permit};
