//! Master acquisition: reads the two master manipulators, computes their forward kinematics
//! (eqs. 1-5, [`kinematics`]) and publishes one [`MasterSample`] per cycle.
//!
//! Three sources, chosen in the config (never a silent fallback): [`synthetic`] scripted hand
//! motions (among them the paper's tracking task, picking a washer off a bolt and putting it back),
//! [`replay`] of a recorded file, and [`datagram`]s from a real master device's driver over UDP.
//! The pure core is [`Acquisition::step`]: readings in, sample out, no IO, no clock.
//!
//! ```
//! use microhand_master::{Acquisition, ArmInput, synthetic::Script};
//! let cfg = microhand_types::config::Config::default_description().unwrap();
//! let mut acq = Acquisition::new(&cfg);
//! let script = Script::by_name("washer").unwrap();
//! let inputs = [ArmInput::Reading(script.sample(0, 0.5)), ArmInput::Reading(script.sample(1, 0.5))];
//! let s = acq.step(&inputs, 1_000_000);
//! assert_eq!(s.header.seq, 1);
//! assert!(s.arms[1].flags & microhand_types::sample::flags::VALID != 0);
//! ```

pub mod datagram;
pub mod kinematics;
pub mod replay;
pub mod service;
pub mod synthetic;

use kinematics::{MasterError, MasterKinematics};
use microhand_types::config::Config;
use microhand_types::sample::{ARMS, Header, MasterArm, MasterSample, Pose, flags, stage};

/// One master's joint reading.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Reading {
    /// Joints theta1..theta6, rad.
    pub q_rad: [f64; 6],
    /// Grip angle, rad.
    pub grip_rad: f64,
    /// Clutch pedal pressed.
    pub clutch: bool,
    /// Camera pedal pressed (the console's; camera-control mode while held).
    pub camera_pedal: bool,
}

/// What the source delivered for one arm this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ArmInput {
    /// A fresh reading.
    Reading(Reading),
    /// Nothing new this cycle (the last reading is still current).
    NoNews,
    /// The source is stale (silent beyond its timeout) or has not started.
    Stale,
    /// The input was rejected; the code of the error (datagram, replay or range error).
    Rejected(u32),
}

/// Error codes of the master stage (the `error` field of [`MasterArm`]).
pub mod code {
    /// The source went silent.
    pub const STALE: u32 = 100;
    /// Patient side of a two-host run: the newest master sample from the console is older than
    /// `network.max_sample_age_ms` (the link is slow or cut), or none came yet.
    pub const LINK_LATE: u32 = 101;
}

/// The pure master acquisition stage.
#[derive(Debug, Clone)]
pub struct Acquisition {
    kin: MasterKinematics,
    seq: u64,
    last: [Option<Reading>; ARMS],
    /// Why each arm without a current reading is held (reported again on cycles with no news).
    held: [u32; ARMS],
    rejected: u64,
}

impl Acquisition {
    /// A stage for the configured master geometry.
    pub fn new(cfg: &Config) -> Self {
        Self {
            kin: MasterKinematics::new(&cfg.master),
            seq: 0,
            last: [None; ARMS],
            held: [code::STALE; ARMS],
            rejected: 0,
        }
    }

    /// Starts the sequence after `seq` (a restarted master continues above its predecessor's
    /// numbers: the shell passes the cycle index since boot, so consumers never see a restart
    /// as out-of-order samples).
    pub fn start_sequence_after(&mut self, seq: u64) {
        self.seq = seq;
    }

    /// Inputs rejected since start.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    /// One cycle: validates each reading (finite, within the joint limits, eqs. 1-5 FK) and
    /// publishes it. A bad, stale or missing reading makes that arm invalid with `HOLD` (the
    /// teleop mapping then holds the slave, never moves it); the last good reading is never
    /// replayed as if it were new.
    pub fn step(&mut self, inputs: &[ArmInput; ARMS], now_ns: u64) -> MasterSample {
        self.seq += 1;
        let mut out = MasterSample {
            header: Header::new(self.seq, now_ns).stamped(stage::MASTER, now_ns),
            arms: [MasterArm::default(); ARMS],
        };
        for (arm, input) in inputs.iter().enumerate() {
            let reading = match *input {
                ArmInput::Reading(r) => match self.kin.check(&r.q_rad, r.grip_rad) {
                    Ok(()) => {
                        self.last[arm] = Some(r);
                        Ok(r)
                    }
                    Err(e) => {
                        self.last[arm] = None;
                        self.held[arm] = e.code();
                        Err(e.code())
                    }
                },
                // Nothing new: the last reading, or the reason the arm is held (a cycle without
                // a datagram after a refusal is not a stale source).
                ArmInput::NoNews => self.last[arm].ok_or(self.held[arm]),
                ArmInput::Stale => {
                    self.last[arm] = None;
                    self.held[arm] = code::STALE;
                    Err(code::STALE)
                }
                ArmInput::Rejected(c) => {
                    self.last[arm] = None;
                    self.held[arm] = c;
                    Err(c)
                }
            };
            out.arms[arm] = match reading {
                Ok(r) => {
                    let g = self.kin.fk(&r.q_rad);
                    MasterArm {
                        q_rad: r.q_rad,
                        grip_rad: r.grip_rad,
                        pose: Pose::from_parts(&g.r, &g.p),
                        flags: flags::VALID
                            | if r.clutch { flags::CLUTCH } else { 0 }
                            | if r.camera_pedal {
                                flags::CAMERA_PEDAL
                            } else {
                                0
                            },
                        error: 0,
                    }
                }
                Err(c) => {
                    self.rejected += 1;
                    MasterArm {
                        flags: flags::HOLD | flags::INPUT_REJECTED,
                        error: c,
                        ..MasterArm::default()
                    }
                }
            };
        }
        out
    }
}

/// Describes a master error code for logs.
pub fn describe(code: u32) -> &'static str {
    match code {
        code::STALE => "master source stale",
        code::LINK_LATE => "master samples across the link too old or missing",
        c if c == datagram::CODE_BASE + 8 || c == datagram::CODE_BASE + 9 => {
            "master datagram outside its sequence session (a restarted sender needs the clutch)"
        }
        c if (datagram::CODE_BASE..datagram::CODE_BASE + 50).contains(&c) => "bad master datagram",
        _ => "master reading out of range or not finite",
    }
}

/// Convenience for callers that need a kinematics error's code.
pub fn master_error_code(e: &MasterError) -> u32 {
    e.code()
}
