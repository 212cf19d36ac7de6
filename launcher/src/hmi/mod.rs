//! `microhand console`: the surgeon's console, a full-screen terminal program (ratatui on
//! crossterm) attached to a running pipeline as one more process. The paper's human-machine
//! interface: "parameter setting, mode selection, surgeon training and data display, including
//! work status information and warning or error information", with redundant user commands.
//!
//! **Never in the way.** The console only reads samples (subscribers without wake-ups: it costs
//! the producers no notification, and safe overflow means a console that stops reading, hangs
//! or dies never blocks anyone) and sends operator commands on the command topic, exactly as
//! `microhand cmd` does; the watchdog's priority rules decide, and its acknowledgement
//! ([`microhand_types::sample::CommandAck`]) is shown, refusals with their reason. Several
//! consoles may run at once, each its own command source (its process id by default).
//!
//! * [`model`]: the console's picture of the pipeline and the event log (pure);
//! * [`view`]: the pages, laid out for the terminal's size (pure);
//! * [`keys`]: the keys and the commands they send (pure);
//! * [`procs`], [`procfs`]: the process table, shared with `microhand status`;
//! * [`stats`]: the latency and tracking windows;
//! * [`score`]: training scores (pure, unit-tested);
//! * [`app`]: the IO: the sampler thread, the terminal, the training pipeline.
//!
//! ```
//! use microhand::hmi::keys::{command_for, Action};
//! use microhand::hmi::model::Model;
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let m = Model::new(&cfg, 1).unwrap();
//! // The space bar's command: an e-stop, whatever the state.
//! assert_eq!(command_for(Action::Estop, &m), Some((microhand_types::sample::command::ESTOP, 0.0)));
//! ```

pub mod app;
pub mod keys;
pub mod model;
pub mod procfs;
pub mod procs;
pub mod score;
pub mod stats;
pub mod view;

pub use app::{ConsoleArgs, run};
