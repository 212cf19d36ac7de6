//! Tendon allocation of the MicroHand instrument wrist (paper eqs. 22-24, 27): wrist joints to the
//! eight tendon displacements to the four motor angles by least squares, with the per-pair
//! residual bounded, and back; and the transmissions of one arm's seven drives to encoder counts.
//!
//! * [`map`]: [`TendonMap`], [`WristJoints`], [`Allocation`], [`TendonError`];
//! * [`transmission`]: [`Transmission`] (theta1, d, l, m1..m4 to and from counts);
//! * [`stage`]: the service's pure per-cycle stage (allocation, counts, hold on error).
//!
//! Units: metres and radians. The least squares is factored once with faer at construction; the
//! per-cycle functions use fixed-size nalgebra matrices, never allocate, never panic and never
//! return NaN. A refused input is an error whose `code()` goes into the sample's `error` field;
//! the stage then holds the last good targets.
//!
//! ```
//! use microhand_tendon::{TendonMap, Transmission, WristJoints};
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let map = TendonMap::new(&cfg.tendon).unwrap();
//! let w = WristJoints { roll: 0.3, pitch: -0.2, yaw: 0.4, grip: 0.5 };
//! let a = map.allocate(&w).unwrap();
//! let back = map.inverse(&a.motors_rad).unwrap();
//! assert!((back.yaw - w.yaw).abs() < 1e-12);
//! let tx = Transmission::new(&cfg.drivetrain);
//! let counts = tx.to_counts(&tx.motor_rad(&[0.0, 0.01, -0.02, 0.0, 0.0, 0.0], &a.motors_rad)).unwrap();
//! assert_eq!(counts.len(), 7);
//! ```

pub mod map;
pub mod stage;
pub mod transmission;

pub use map::{Allocation, TendonError, TendonMap, WristJoints};
pub use transmission::Transmission;
