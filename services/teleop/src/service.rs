//! The teleop mapping process's stage: [`Teleop`] on every master sample, with the slave's
//! measured pose from the drive feedback for holding and engagement, and the endoscope's
//! measured joints (for R_ES and the camera-control mode): valid only while each of its four
//! drives answered (a fresh TPDO) in a feedback sample published within
//! `watchdog.stage_timeout_us` of the step (one late TPDO is not a loss; a silent drive is).
//!
//! The step is a function of its master sample and of the *newest* safety state and feedback
//! at the step (and the stage's state): `prepare` only precomputes the measured pose (forward
//! kinematics, in the poll window), which the step takes over; the output records which safety
//! and feedback samples it used ([`TargetSample::side`]), so a replay of a recording can feed
//! exactly those. The endoscope's freshness is judged on the feedback's own publish stamp, which
//! the recording has, not on its receive time.

use crate::{Engage, Events, Teleop, TeleopError, TeleopErrorKind};
use microhand_runtime::{Emit, Latest, Pacing, Role, StdIo, Topic, Transport};
use microhand_slave_ik::endoscope::transmission::EndoscopeTransmission;
use microhand_slave_ik::kinematics::SlaveKinematics;
use microhand_tendon::stage::FeedbackDecoder;
use microhand_types::config::Config;
use microhand_types::sample::{
    ARMS, DRIVES, DriveFeedback, ENDOSCOPE_DRIVE0, ENDOSCOPE_DRIVES, FeedbackSample, MasterSample,
    Pose, SafetySample, SideSeen, TargetSample, stage,
};

/// A step's output: the targets, what changed, and the engagement states before the step.
#[derive(Debug, Clone, Copy, Default)]
pub struct TeleopOut {
    /// The published targets.
    pub target: TargetSample,
    /// Engagement and scale events of the step.
    pub events: Events,
    /// Engagement states before the step.
    pub before: [Option<Engage>; ARMS],
    /// Engagement states after the step.
    pub after: [Option<Engage>; ARMS],
}

impl Emit for TeleopOut {
    type Msg = TargetSample;
    fn message(&mut self) -> Option<&mut TargetSample> {
        Some(&mut self.target)
    }
}

/// The measured slave pose and grip of each arm (None: not known from that feedback).
type Measured = [Option<(Pose, f64)>; ARMS];

/// The teleop process's stage.
pub struct TeleopService {
    /// The pure mapping.
    pub teleop: Teleop,
    decoder: FeedbackDecoder,
    kin: SlaveKinematics,
    endoscope_tx: EndoscopeTransmission,
    /// Feedback older than this is stale for the endoscope's joints, ns.
    stale_ns: u64,
    /// The endoscope's joints measured for this cycle (`None`: stale or missing).
    endoscope: Option<[f64; ENDOSCOPE_DRIVES]>,
    /// Each endoscope drive's last fresh position, counts, and its feedback's publish stamp.
    endoscope_counts: [(i32, Option<u64>); ENDOSCOPE_DRIVES],
    /// The last endoscope error logged (0 = none).
    logged_endoscope_error: u32,
    /// The measured pose and grip of each arm (`None` for an arm: not all drives fresh, or the
    /// counts do not decode) from these drive readings: a pure function of them, so a cached
    /// value is used only for the same readings.
    measured: Option<([DriveFeedback; DRIVES], Measured)>,
    /// Operator parameter requests refused so far (reported as the process's errors).
    refusals: u64,
}

impl TeleopService {
    /// The stage for the configured frames, scale and mode.
    pub fn new(cfg: &Config) -> Result<Self, TeleopServiceError> {
        Ok(Self {
            teleop: Teleop::new(cfg)?,
            decoder: FeedbackDecoder::new(cfg)?,
            kin: SlaveKinematics::new(&cfg.slave, &cfg.limits),
            endoscope_tx: EndoscopeTransmission::new(&cfg.endoscope),
            stale_ns: u64::from(cfg.watchdog.stage_timeout_us) * 1000,
            endoscope: None,
            endoscope_counts: [(0, None); ENDOSCOPE_DRIVES],
            logged_endoscope_error: 0,
            measured: None,
            refusals: 0,
        })
    }

    /// The measured pose and grip of each arm from `fb` (no IO, no allocation).
    fn measure(&self, fb: &FeedbackSample) -> Measured {
        let mut out = [None; ARMS];
        if !fb.drives.iter().all(|d| d.fresh == 1) {
            return out;
        }
        for (arm, o) in out.iter_mut().enumerate() {
            if let Some((q, grip)) = self.decoder.joints(&fb.arm_counts(arm)) {
                let g = self.kin.fk(&q);
                *o = Some((Pose::from_parts(&g.r, &g.p), grip));
            }
        }
        out
    }

    /// The endoscope's joints for a step at `now_ns` from the step's feedback `fb`: each drive's
    /// last fresh position, valid while every drive's is at most `stale_ns` old (by the
    /// feedback's publish stamp).
    fn measure_endoscope(&mut self, fb: Option<&FeedbackSample>, now_ns: u64) {
        if let Some(fb) = fb {
            let t = fb.header.t_stage_ns[stage::EGRESS];
            let endo = &fb.drives[ENDOSCOPE_DRIVE0..ENDOSCOPE_DRIVE0 + ENDOSCOPE_DRIVES];
            for (last, d) in self.endoscope_counts.iter_mut().zip(endo) {
                if d.fresh == 1 {
                    *last = (d.actual_counts, Some(t));
                }
            }
        }
        let fresh = self
            .endoscope_counts
            .iter()
            .all(|(_, t)| t.is_some_and(|t| now_ns.saturating_sub(t) <= self.stale_ns));
        self.endoscope = fresh.then(|| {
            self.endoscope_tx
                .from_counts(&self.endoscope_counts.map(|c| c.0))
        });
    }

    /// The measured poses of the newest feedback, computed now unless `prepare` did.
    fn measured_for(&mut self, fb: &FeedbackSample) -> Measured {
        match &self.measured {
            Some((d, m)) if *d == fb.drives => *m,
            _ => {
                let m = self.measure(fb);
                self.measured = Some((fb.drives, m));
                m
            }
        }
    }
}

/// Why the teleop stage cannot be built. Reaction: the process does not start.
#[derive(Debug, thiserror::Error)]
pub enum TeleopServiceError {
    /// The mapping (a start scale that breaks the stability criterion).
    #[error(transparent)]
    Teleop(#[from] TeleopError),
    /// The feedback decoder (the tendon map).
    #[error(transparent)]
    Tendon(#[from] microhand_tendon::TendonError),
}

impl microhand_runtime::Stage for TeleopService {
    type Input = MasterSample;
    type Side = (Latest<SafetySample>, Latest<FeedbackSample>);
    type Output = TeleopOut;
    type Io<T: Transport> = StdIo<T, Self>;

    fn role(&self) -> Role {
        Role::Teleop
    }

    fn pacing(&self) -> Pacing {
        Pacing::EachInput
    }

    fn input_topic(&self) -> Option<Topic> {
        Some(Topic::of::<MasterSample>())
    }

    fn output_topic(&self) -> Option<Topic> {
        Some(Topic::of::<TargetSample>())
    }

    /// The slave's measured pose from the newest drive feedback (needs no master sample: in the
    /// poll window it is done before the sample arrives); the step takes it over.
    fn prepare(&mut self, side: &Self::Side, _now_ns: u64) {
        if let Some(fb) = side.1.get() {
            self.measured_for(fb);
        }
    }

    fn step(
        &mut self,
        input: Option<&MasterSample>,
        side: &Self::Side,
        now_ns: u64,
        out: &mut TeleopOut,
    ) {
        let Some(m) = input else {
            return;
        };
        // The measured slave pose of the newest feedback (the held target before engagement
        // and while motion is not permitted).
        if let Some(fb) = side.1.get() {
            let measured = self.measured_for(fb);
            for (arm, pose) in measured.iter().enumerate() {
                if let Some((p, grip)) = pose {
                    self.teleop.observe_slave(arm, p, *grip);
                }
            }
        }
        self.measure_endoscope(side.1.get(), now_ns);
        out.before = [Some(self.teleop.state(0)), Some(self.teleop.state(1))];
        let (t, ev) = self
            .teleop
            .step(m, side.0.get(), self.endoscope.as_ref(), now_ns);
        out.target = t;
        out.target.side = SideSeen::of(side.0.get(), side.1.get());
        out.events = ev;
        out.after = [Some(self.teleop.state(0)), Some(self.teleop.state(1))];
    }

    fn after(&mut self, out: &TeleopOut, _now_ns: u64) {
        if microhand_runtime::events::enabled() {
            emit_events(out);
        }
        let ev = &out.events;
        match ev.camera {
            Some(true) => {
                tracing::info!("camera control: instruments held, the hands move the endoscope")
            }
            Some(false) => {
                tracing::info!("camera control ended: instruments re-anchor at the clutch release")
            }
            None => {}
        }
        if ev.endoscope_error != self.logged_endoscope_error {
            if ev.endoscope_error != 0 {
                tracing::warn!(
                    code = ev.endoscope_error,
                    "endoscope: R_ES unknown or camera step refused: holding"
                );
            } else {
                tracing::info!("endoscope: measured again");
            }
            self.logged_endoscope_error = ev.endoscope_error;
        }
        for arm in 0..ARMS {
            if ev.engaged[arm] {
                tracing::info!(arm, "engaged");
            }
            if ev.disengaged[arm] {
                tracing::info!(arm, "disengaged: holding");
            }
            if ev.suspended[arm] {
                tracing::info!(arm, "suspended by a watchdog hold: target held");
            }
            if ev.resumed[arm] {
                tracing::info!(arm, "resumed after the hold: re-anchored (no replay)");
            }
            if out.before[arm] != out.after[arm] {
                tracing::debug!(arm, from = ?out.before[arm], to = ?out.after[arm], "engage state");
            }
        }
        if let Some((k, r)) = ev.scale_change {
            match r {
                Ok(()) => tracing::info!(scale = k, "motion scale changed"),
                Err(TeleopErrorKind::OutOfRange) => {
                    tracing::warn!(
                        scale = k,
                        kept = self.teleop.motion_scale(),
                        "motion scale refused: outside teleop.motion_scale_range"
                    )
                }
                Err(TeleopErrorKind::Unstable) => tracing::warn!(
                    scale = k,
                    max_stable = self.teleop.max_stable_scale(),
                    kept = self.teleop.motion_scale(),
                    "motion scale refused: it breaks Llewellyn's criterion"
                ),
                Err(e) => tracing::warn!(scale = k, reason = ?e, "motion scale refused"),
            }
        }
        for (what, change) in [
            ("grip amplitude", ev.grip_change),
            ("tremor cutoff Hz", ev.tremor_change),
        ] {
            match change {
                Some((v, Ok(()))) => tracing::info!(value = v, "{what} changed"),
                Some((v, Err(e))) => {
                    self.refusals += 1;
                    tracing::warn!(value = v, reason = ?e, "{what} refused")
                }
                None => {}
            }
        }
        match ev.orientation_change {
            Some((m, Ok(()))) => tracing::info!(mode = ?m, "orientation mode changed"),
            Some((m, Err(e))) => tracing::warn!(
                mode = ?m,
                reason = ?e,
                "orientation mode change deferred to the next disengagement"
            ),
            None => {}
        }
    }

    fn errors(&self) -> u64 {
        self.refusals
    }
}

/// The event log's lines of a step: what the step decided about each arm's engagement (the
/// clutch, a hold, a resume) and the outcomes of run-time parameter requests.
fn emit_events(out: &TeleopOut) {
    use microhand_runtime::events::{Event, emit};
    let ev = &out.events;
    let state = |s: Option<crate::Engage>| s.map_or_else(|| "-".to_string(), |s| format!("{s:?}"));
    for arm in 0..ARMS {
        let change = if ev.engaged[arm] {
            "engaged"
        } else if ev.disengaged[arm] {
            "disengaged"
        } else if ev.suspended[arm] {
            "suspended"
        } else if ev.resumed[arm] {
            "resumed"
        } else if out.before[arm] != out.after[arm] {
            "state"
        } else {
            continue;
        };
        emit(Event::Engagement {
            arm,
            change: change.into(),
            from: state(out.before[arm]),
            to: state(out.after[arm]),
        });
    }
    let param = |name: &str, value: String, r: &Result<(), TeleopErrorKind>| Event::Parameter {
        name: name.into(),
        value,
        accepted: r.is_ok(),
        reason: r.err().map(|e| format!("{e:?}")),
    };
    if let Some((k, r)) = &ev.scale_change {
        emit(param("scale", k.to_string(), r));
    }
    if let Some((v, r)) = &ev.grip_change {
        emit(param("grip", v.to_string(), r));
    }
    if let Some((v, r)) = &ev.tremor_change {
        emit(param("tremor_hz", v.to_string(), r));
    }
    if let Some((m, r)) = &ev.orientation_change {
        emit(param("orientation", format!("{m:?}"), r));
    }
}
