//! The `microhand` command line and the shared shell of the service processes.
//!
//! * [`shell`]: what every service binary shares (arguments, logging, signals, readiness, status);
//! * [`supervisor`]: `microhand up`, starting, watching and stopping the pipeline;
//! * [`console`]: `microhand status` and `microhand cmd`;
//! * [`doctor`]: `microhand doctor`, whether this host can run a configuration;
//! * [`kinematics_cli`], [`stability_cli`]: the offline tools.

pub mod bench;
pub mod chaos;
pub mod console;
pub mod doctor;
pub mod experiment;
pub mod kinematics_cli;
pub mod shell;
pub mod stability_cli;
pub mod supervisor;
