//! Slave instrument manipulator kinematics (paper eqs. 6-21, appendix 2): forward kinematics in
//! closed form and as a product of exponentials, the inverse kinematics of the paper (vector loop
//! for the RCM joints, Paden-Kahan subproblems for the wrist), and the RCM mechanism's actuator
//! map (eqs. 15-16).
//!
//! * [`kinematics`]: [`SlaveKinematics`] (FK, IK, joint checks) and [`IkError`];
//! * [`subproblems`]: Paden-Kahan subproblems 1-3 (Murray, Li & Sastry), reusable;
//! * [`actuators`]: joints <-> [theta1, d, l, theta4, theta5, theta6] (eqs. 15-16);
//! * [`stage`]: the service's pure per-cycle stage (IK, velocity limits, hold on error);
//! * [`endoscope`]: the endoscope holder (Figure 7): FK, IK, view IK about its RCM, and its
//!   drive transmissions.
//!
//! Units: metres and radians (theta3, d, l in m). All per-cycle functions are allocation-free,
//! never panic and never return NaN: bad input is an error whose `code()` goes into the sample's
//! `error` field, and the stage then holds the last good command.
//!
//! ```
//! use microhand_slave_ik::{SlaveKinematics, actuators};
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let kin = SlaveKinematics::new(&cfg.slave, &cfg.limits);
//! let target = kin.fk(&[0.1, -0.2, 0.03, 0.5, 0.3, -0.4]);
//! let q = kin.ik(&target, &[0.0; 6]).unwrap();
//! let act = actuators::to_actuators(&cfg.slave, &q).unwrap();
//! assert!((act[1] + cfg.slave.a_m * q[1].tan()).abs() < 1e-12); // eq. 15
//! ```

pub mod actuators;
pub mod endoscope;
pub mod kinematics;
pub mod stage;
pub mod subproblems;

pub use actuators::{ActuatorError, from_actuators, to_actuators};
pub use kinematics::{IkError, SlaveKinematics};
