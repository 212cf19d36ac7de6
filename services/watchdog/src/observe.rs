//! What the watchdog observes, built from plain inputs: each stage's newest publish stamp, the
//! newest drive feedback, and iceoryx2's node list. Pure and unit-tested: the process only
//! gathers these values ([`crate::service`]).
//!
//! A drive counts as failed (reason `drive_fault`, a latch) when its feedback reports Fault or
//! Fault reaction active, when it sent an EMCY with an error code (not the "error reset"
//! 0x0000), or when, after every drive was once in Operation enabled, it was silent (no TPDO)
//! in more than `latch_after_ms / cycle` feedback samples in a row. Silent in more than
//! `max(stage_timeout / cycle, 3)` samples but fewer it is late (`drive_late`, a hold: a
//! stalled drive simulator or a lost frame burst). A stage's process is dead when its node is
//! listed dead (its owner is gone), or gone after it was seen alive.

use crate::{Observation, STAGES};
use microhand_can::cia402::State402;
use microhand_types::config::Config;
use microhand_types::sample::{DRIVES, FeedbackSample};

/// Fewest feedback samples without a drive's TPDO after which that drive counts as missing.
pub const MISSING_CYCLES: u32 = 3;

/// One scan of iceoryx2's node list for the pipeline's stages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NodeScan {
    /// Stage i's node is listed and alive.
    pub alive: [bool; STAGES],
    /// Stage i's node is listed and dead (its owner is gone).
    pub dead: [bool; STAGES],
}

impl NodeScan {
    /// The scan as one word (for a scanner thread to publish atomically): bit i alive, bit 8 + i
    /// dead, bit 16 = a scan was done.
    pub fn to_word(&self) -> u32 {
        let mut w = 1u32 << 16;
        for i in 0..STAGES {
            w |= u32::from(self.alive[i]) << i;
            w |= u32::from(self.dead[i]) << (8 + i);
        }
        w
    }

    /// From [`NodeScan::to_word`]; None when no scan was done yet.
    pub fn from_word(w: u32) -> Option<Self> {
        if w & (1 << 16) == 0 {
            return None;
        }
        let mut s = Self::default();
        for i in 0..STAGES {
            s.alive[i] = w & (1 << i) != 0;
            s.dead[i] = w & (1 << (8 + i)) != 0;
        }
        Some(s)
    }
}

/// Why a drive counts as failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveFault {
    /// The drive reports Fault or Fault reaction active.
    State {
        /// Drive index (arm-major).
        drive: usize,
    },
    /// The drive sent an EMCY with an error code.
    Emcy {
        /// Drive index.
        drive: usize,
        /// CiA 301 / 402 error code.
        code: u16,
    },
    /// The drive stopped answering (no TPDO).
    Missing {
        /// Drive index.
        drive: usize,
        /// Feedback samples in a row without its TPDO.
        silent: u32,
    },
}

/// What the watchdog process saw in one tick.
#[derive(Debug, Clone, Copy, Default)]
pub struct Seen<'a> {
    /// Newest publish stamp of each stage's output, in the watchdog's (monitor) time.
    pub stage_stamp_ns: [Option<u64>; STAGES],
    /// A drive feedback sample that came since the last tick (the newest).
    pub feedback: Option<&'a FeedbackSample>,
    /// The newest node scan (None: none yet, or the transport has no node list).
    pub nodes: Option<NodeScan>,
    /// An arm is engaged in the teleop stage's newest targets.
    pub engaged: bool,
    /// The camera pedal is pressed in the newest master sample (a valid arm).
    pub camera_pedal: bool,
    /// The network tier's inputs (patient side of a two-host run).
    pub network: crate::NetworkObs,
}

/// Builds the [`Observation`] the watchdog decides on (module docs).
#[derive(Debug, Clone)]
pub struct Observer {
    missing_cycles: u32,
    dead_cycles: u32,
    silent: [u32; DRIVES],
    enabled_once: bool,
    known: [bool; STAGES],
    obs: Observation,
    cause: Option<DriveFault>,
}

impl Observer {
    /// An observer for the configured cycle and stage timeout.
    pub fn new(cfg: &Config) -> Self {
        Self {
            missing_cycles: (cfg.watchdog.stage_timeout_us / cfg.pipeline.cycle_period_us.max(1))
                .max(MISSING_CYCLES),
            dead_cycles: (cfg.watchdog.latch_after_ms.saturating_mul(1000)
                / cfg.pipeline.cycle_period_us.max(1))
            .max(MISSING_CYCLES + 1),
            silent: [0; DRIVES],
            enabled_once: false,
            known: [false; STAGES],
            obs: Observation::default(),
            cause: None,
        }
    }

    /// Updates the observation with one tick's inputs.
    pub fn observe(&mut self, seen: &Seen<'_>) -> &Observation {
        self.obs.last_output_ns = seen.stage_stamp_ns;
        self.obs.engaged = seen.engaged;
        self.obs.camera_pedal = seen.camera_pedal;
        self.obs.network = seen.network;
        if let Some(fb) = seen.feedback {
            let mut cause = None;
            let mut late = false;
            for (k, d) in fb.drives.iter().enumerate() {
                self.silent[k] = if d.fresh == 1 {
                    0
                } else {
                    self.silent[k].saturating_add(1)
                };
                let state = State402::from_code(d.state);
                if matches!(
                    state,
                    Some(State402::Fault) | Some(State402::FaultReactionActive)
                ) {
                    cause = cause.or(Some(DriveFault::State { drive: k }));
                }
                if d.emcy_code != 0 {
                    cause = cause.or(Some(DriveFault::Emcy {
                        drive: k,
                        code: d.emcy_code,
                    }));
                }
                if self.enabled_once && self.silent[k] > self.dead_cycles {
                    cause = cause.or(Some(DriveFault::Missing {
                        drive: k,
                        silent: self.silent[k],
                    }));
                } else if self.enabled_once && self.silent[k] > self.missing_cycles {
                    late = true;
                }
            }
            self.enabled_once |= fb.all_enabled == 1;
            self.obs.drive_fault = cause.is_some();
            self.obs.drive_late = late;
            self.obs.drives_halted = fb.halted == 1;
            self.cause = cause;
        }
        if let Some(n) = seen.nodes {
            for i in 0..STAGES {
                self.known[i] |= n.alive[i];
                self.obs.dead[i] = n.dead[i] || (self.known[i] && !n.alive[i]);
            }
        }
        &self.obs
    }

    /// The observation so far.
    pub fn observation(&self) -> &Observation {
        &self.obs
    }

    /// Why the drives count as failed in the current observation (the first drive found).
    pub fn drive_fault(&self) -> Option<DriveFault> {
        self.cause
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::sample::DriveFeedback;

    fn cfg() -> Config {
        Config::default_description().unwrap()
    }

    fn feedback(state: State402, fresh: bool) -> FeedbackSample {
        let mut fb = FeedbackSample::default();
        for d in &mut fb.drives {
            *d = DriveFeedback {
                state: State402::code(Some(state)),
                fresh: u8::from(fresh),
                ..DriveFeedback::default()
            };
        }
        fb.all_enabled = u8::from(state == State402::OperationEnabled);
        fb
    }

    fn seen(fb: &FeedbackSample) -> Seen<'_> {
        Seen {
            feedback: Some(fb),
            ..Seen::default()
        }
    }

    #[test]
    fn a_faulted_drive_or_an_emcy_is_a_drive_fault() {
        let mut o = Observer::new(&cfg());
        let ok = feedback(State402::OperationEnabled, true);
        assert!(!o.observe(&seen(&ok)).drive_fault);
        let mut f = ok;
        f.drives[5].state = State402::code(Some(State402::Fault));
        assert!(o.observe(&seen(&f)).drive_fault);
        assert_eq!(o.drive_fault(), Some(DriveFault::State { drive: 5 }));
        let mut e = ok;
        e.drives[9].emcy_code = 0x8130;
        assert!(o.observe(&seen(&e)).drive_fault);
        assert_eq!(
            o.drive_fault(),
            Some(DriveFault::Emcy {
                drive: 9,
                code: 0x8130
            })
        );
        assert!(!o.observe(&seen(&ok)).drive_fault, "cleared with the cause");
    }

    #[test]
    fn the_endoscope_drives_are_watched_as_the_instruments() {
        use microhand_types::sample::{DRIVES, ENDOSCOPE_DRIVE0};
        let c = cfg();
        let late = (c.watchdog.stage_timeout_us / c.pipeline.cycle_period_us).max(MISSING_CYCLES);
        let mut o = Observer::new(&c);
        let ok = feedback(State402::OperationEnabled, true);
        o.observe(&seen(&ok));
        let mut e = ok;
        e.drives[DRIVES - 1].emcy_code = 0x8130;
        assert!(o.observe(&seen(&e)).drive_fault);
        assert_eq!(
            o.drive_fault(),
            Some(DriveFault::Emcy {
                drive: DRIVES - 1,
                code: 0x8130
            })
        );
        let mut quiet = ok;
        quiet.drives[ENDOSCOPE_DRIVE0].fresh = 0;
        let mut obs = *o.observe(&seen(&quiet));
        for _ in 0..late {
            obs = *o.observe(&seen(&quiet));
        }
        assert!(
            obs.drive_late && !obs.drive_fault,
            "a silent endoscope drive holds"
        );
    }

    #[test]
    fn a_silent_drive_counts_only_after_every_drive_was_enabled_and_after_the_timeout() {
        let c = cfg();
        let late = (c.watchdog.stage_timeout_us / c.pipeline.cycle_period_us).max(MISSING_CYCLES);
        let limit = c.watchdog.latch_after_ms * 1000 / c.pipeline.cycle_period_us;
        let mut o = Observer::new(&c);
        // Before enabling: silence is start-up, not a fault.
        let starting = feedback(State402::SwitchOnDisabled, false);
        for _ in 0..50 {
            assert!(!o.observe(&seen(&starting)).drive_fault);
        }
        let ok = feedback(State402::OperationEnabled, true);
        o.observe(&seen(&ok));
        let mut quiet = ok;
        quiet.drives[3].fresh = 0;
        // Late (a hold) after the stage timeout, failed (a latch) after the latch threshold.
        for n in 1..=limit {
            let obs = o.observe(&seen(&quiet));
            assert!(!obs.drive_fault, "silent {n}");
            assert_eq!(obs.drive_late, n > late, "silent {n}");
        }
        let obs = o.observe(&seen(&quiet));
        assert!(obs.drive_fault);
        assert!(!obs.drive_late);
        assert!(matches!(
            o.drive_fault(),
            Some(DriveFault::Missing { drive: 3, .. })
        ));
        // Without a new feedback sample the observation stays (the watchdog's own stall is
        // counted once, not per tick).
        assert!(o.observe(&Seen::default()).drive_fault);
    }

    #[test]
    fn dead_by_file_lock_or_gone_after_being_alive() {
        let mut o = Observer::new(&cfg());
        let mut n = NodeScan {
            alive: [true, true, false, true, true],
            ..NodeScan::default()
        };
        // Slave IK never seen: absent is not dead (the launcher reports a failed start).
        assert_eq!(
            o.observe(&Seen {
                nodes: Some(n),
                ..Seen::default()
            })
            .dead,
            [false; STAGES]
        );
        n.alive[1] = false;
        let obs = o.observe(&Seen {
            nodes: Some(n),
            ..Seen::default()
        });
        assert!(obs.dead[1], "teleop gone after being alive");
        n.dead[2] = true;
        let obs = o.observe(&Seen {
            nodes: Some(n),
            ..Seen::default()
        });
        assert!(obs.dead[2], "listed dead");
        assert_eq!(NodeScan::from_word(n.to_word()), Some(n));
        assert_eq!(NodeScan::from_word(0), None);
    }
}
