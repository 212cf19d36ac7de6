//! The `microhand` command line: one binary for every tool and every process of the pipeline.
//!
//! * [`service`]: `microhand service <role>`, the processes of the pipeline (their loop is the
//!   runtime's, `microhand-runtime`; their computation the service libraries');
//! * [`supervisor`]: `microhand up`, starting, watching and stopping the pipeline;
//! * [`rundir`]: the run directory (config, `run.json`, events, logs, CAN log, histograms);
//! * [`report`]: `microhand report`, what a run directory says (text, JSON, HTML);
//! * [`console`]: `microhand status` and `microhand cmd`;
//! * [`availability`]: the safety summary (holds, latches, availability) of status and up;
//! * [`record`]: `microhand record` (the flight recorder), `microhand export` and `microhand
//!   replay`;
//! * [`hmi`]: `microhand console`, the surgeon's terminal console;
//! * [`doctor`]: `microhand doctor`, whether this host can run a configuration;
//! * [`preflight`]: the checks made before anything starts (`config check`, `up`);
//! * [`kinematics_cli`], [`stability_cli`]: the offline tools;
//! * [`link_cli`]: `microhand link`, the user-space link emulator for telesurgery tests;
//! * [`bench`], [`bench_network`]: `microhand bench`, the latency benchmark (transports and
//!   fan-out; `--network`: across the bridge and an emulated link).

pub mod availability;
pub mod bench;
pub mod bench_network;
pub mod bridge_cli;
pub mod chaos;
pub mod console;
pub mod doctor;
pub mod experiment;
pub mod hmi;
pub mod kinematics_cli;
pub mod link_cli;
pub mod preflight;
pub mod record;
pub mod report;
pub mod rundir;
pub mod service;
pub mod stability_cli;
pub mod supervisor;
