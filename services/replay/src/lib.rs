//! The determinism check of the pipeline: a recording's inputs fed through the pure stages
//! again, every recomputed output compared bit for bit with the recorded one.
//!
//! A recording made by `microhand record` (or `up --record`) holds every chain sample, every
//! safety state and drive feedback, and the effective configuration (metadata key
//! [`microhand_recorder::writer::CONFIG_KEY`]). [`load`] reads it with the recorder's reader;
//! [`replay`] builds the teleop, slave IK and tendon stages from that configuration and runs
//! each through its `prepare` and `step` (the same pure functions the runtime calls) on the
//! *recorded* inputs of that stage, in sequence order:
//!
//! | stage | input | side inputs | output |
//! |---|---|---|---|
//! | teleop | `/master` | safety, feedback | `/target` |
//! | slave IK | `/target` | safety, feedback | `/joints` |
//! | tendon allocation | `/joints` | none | `/motors` |
//!
//! Each stage is checked against its own recorded inputs, so a difference is attributed to the
//! stage that made it. The side inputs are the samples the stage recorded as read
//! ([`microhand_types::sample::SideSeen`] in its output: a stage reads the *newest* safety and
//! feedback at its step, which log times cannot tell). The operator's commands reach teleop
//! through the safety state (the watchdog's `motion_scale`, `params`, ...), so they are fed
//! with it. Floats are compared bit for bit: the stages are deterministic (no clock, no
//! randomness, no threads), and the recording keeps every finite `f64` exactly (shortest
//! round-trip JSON), so no tolerance is needed. The one exception is NaN: JSON has none, the
//! recording writes `null` and reads it back as the canonical NaN, so two NaNs are equal.
//!
//! What cannot be checked is said, never reported as a difference: a missing input, output or
//! side sample (the recorder dropped or lost it, see its counters), a gap in a stage's
//! sequence, a recording that starts after the stage's first step (its first status report
//! counts more outputs than the recording holds), or a restarted stage (its state is not in
//! the recording). The stage is then verified up to that sequence number
//! ([`Outcome::Unverifiable`]).
//!
//! The watchdog and the CAN egress are not replayed: their steps read the clock and devices
//! (bus frames, the monotonic time of each check), which the recording does not hold exactly.
//!
//! ```
//! use microhand_replay::{Outcome, sim};
//! let cfg = microhand_types::config::Config::load(None).unwrap();
//! let dir = std::env::temp_dir().join(format!("mh-replay-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("sim.mcap");
//! let run = sim::run(&cfg, &sim::Plan::short(300)).unwrap();
//! sim::write(&path, &cfg, &run).unwrap();
//! let report = microhand_replay::replay(&microhand_replay::load(&path).unwrap()).unwrap();
//! assert!(report.identical(), "{report}");
//! assert!(report.stages.iter().all(|s| matches!(s.outcome, Outcome::Identical)));
//! std::fs::remove_dir_all(&dir).unwrap();
//! ```

pub mod sim;

use microhand_recorder::RecorderError;
use microhand_recorder::messages::{
    self, ArmMessage, EndoscopeArmMessage, FeedbackArmMessage, JointArmMessage, Kind, SplitSample,
    TargetArmMessage,
};
use microhand_recorder::reader::{End, Reader};
use microhand_runtime::{Latest, Stage};
use microhand_slave_ik::stage::IkService;
use microhand_teleop::service::{TeleopOut, TeleopService};
use microhand_tendon::stage::{FeedbackDecoder, TendonService};
use microhand_types::config::{Config, RawConfig};
use microhand_types::sample::{
    EndoscopeMotors, FeedbackSample, JointSample, MasterArm, MasterSample, MotorArm, MotorSample,
    ProcessStatus, SafetySample, SideSeen, TargetSample, bytes_of, stage,
};
use serde::Serialize;
use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Errors of a replay. Reaction to each: no verdict is given (the command exits with an error);
/// nothing is written.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The recording could not be read (IO, not MCAP, a corrupt record).
    #[error(transparent)]
    Recorder(#[from] RecorderError),
    /// The recording has no configuration record (made by an older recorder): the stages
    /// cannot be built as they ran.
    #[error(
        "the recording holds no configuration (metadata key {key:?}): it was made by an older recorder, replay cannot build the stages as they ran"
    )]
    NoConfig {
        /// The missing metadata key.
        key: &'static str,
    },
    /// The recorded configuration does not parse or validate.
    #[error("the recorded configuration: {0}")]
    Config(#[from] microhand_types::config::ConfigError),
    /// A stage could not be built from the recorded configuration.
    #[error("building the {stage} stage: {detail}")]
    Stage {
        /// The stage.
        stage: &'static str,
        /// Why.
        detail: String,
    },
    /// A chain channel has a schema other than the one this replay reads (an older recording
    /// whose outputs do not say which side inputs they read).
    #[error(
        "{topic} has schema {found}, replay reads {expected} (outputs that record their side inputs); record again with this version"
    )]
    Schema {
        /// The channel.
        topic: String,
        /// Its schema.
        found: String,
        /// The schema replay reads.
        expected: &'static str,
    },
    /// A message does not decode into its channel's type.
    #[error("{topic}: message {index}: {detail}")]
    Decode {
        /// The channel.
        topic: String,
        /// Index of the message on its channel.
        index: u64,
        /// What the decoder said.
        detail: String,
    },
    /// A synthetic run could not be written (see [`sim`]).
    #[error("writing the synthetic recording: {0}")]
    Write(String),
}

/// Samples of one per-arm chain topic, by key (the header's seq; the feedback's egress stamp),
/// with the keys that could not be used.
#[derive(Debug, Clone)]
pub struct Chain<S> {
    /// Whole samples (both arms' messages found), by key.
    pub by_key: BTreeMap<u64, S>,
    /// Keys seen more than once (two samples with one key: not one sample).
    pub duplicates: BTreeSet<u64>,
    /// Keys with one arm's message only (the other was not recorded).
    pub unpaired: BTreeSet<u64>,
}

impl<S> Default for Chain<S> {
    fn default() -> Self {
        Self {
            by_key: BTreeMap::new(),
            duplicates: BTreeSet::new(),
            unpaired: BTreeSet::new(),
        }
    }
}

impl<S> Chain<S> {
    /// Whether key `k` is a usable sample (present, not duplicated).
    fn usable(&self, k: u64) -> Option<&S> {
        if self.duplicates.contains(&k) {
            return None;
        }
        self.by_key.get(&k)
    }
    /// Whether anything (even unusable) was recorded under key `k`.
    fn seen(&self, k: u64) -> bool {
        self.by_key.contains_key(&k) || self.duplicates.contains(&k) || self.unpaired.contains(&k)
    }
}

/// Joins per-arm messages into samples.
struct Joiner<S: SplitSample> {
    pending: BTreeMap<u64, [Option<S::Part>; 2]>,
    chain: Chain<S>,
}

impl<S: SplitSample> Joiner<S> {
    fn new() -> Self {
        Self {
            pending: BTreeMap::new(),
            chain: Chain::default(),
        }
    }

    fn add(&mut self, key: u64, arm: usize, part: S::Part) {
        let slot = self.pending.entry(key).or_insert([None, None]);
        if slot[arm].is_some() {
            self.chain.duplicates.insert(key);
            return;
        }
        slot[arm] = Some(part);
        if slot[0].is_some()
            && slot[1].is_some()
            && let Some([Some(l), Some(r)]) = self.pending.remove(&key)
        {
            match S::join([l, r]) {
                Ok(s) => {
                    if self.chain.by_key.insert(key, s).is_some() {
                        self.chain.duplicates.insert(key);
                    }
                }
                Err(_) => {
                    self.chain.duplicates.insert(key);
                }
            }
        }
    }

    fn finish(mut self) -> Chain<S> {
        for (k, _) in std::mem::take(&mut self.pending) {
            self.chain.unpaired.insert(k);
        }
        self.chain
    }
}

/// A recording, decoded: what [`replay`] needs.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The recorded pipeline's effective configuration.
    pub config: Config,
    /// Master samples by seq.
    pub master: Chain<MasterSample>,
    /// Teleop outputs by seq.
    pub target: Chain<TargetSample>,
    /// Slave IK outputs by seq.
    pub joints: Chain<JointSample>,
    /// Tendon outputs by seq.
    pub motors: Chain<MotorSample>,
    /// Drive feedback by its egress publish stamp (`header.t_stage_ns[EGRESS]`).
    pub feedback: Chain<FeedbackSample>,
    /// Safety states by publish time (`t_ns`).
    pub safety: BTreeMap<u64, SafetySample>,
    /// Safety publish times recorded more than once.
    pub safety_duplicates: BTreeSet<u64>,
    /// Status reports per role (`teleop`, `slave-ik`, ...), in file order.
    pub status: BTreeMap<String, Vec<ProcessStatus>>,
    /// Operator commands recorded.
    pub commands: u64,
    /// Messages per channel.
    pub messages: BTreeMap<String, u64>,
    /// How the file ended.
    pub end: End,
}

fn decode<T: serde::de::DeserializeOwned>(
    topic: &str,
    index: u64,
    data: &[u8],
) -> Result<T, ReplayError> {
    messages::decode(data).map_err(|e| ReplayError::Decode {
        topic: topic.to_string(),
        index,
        detail: e.to_string(),
    })
}

/// Which chain channel a topic is, and its arm.
fn chain_channel(topic: &str) -> Option<(Kind, usize)> {
    let (base, arm) = topic.rsplit_once('/')?;
    let arm = messages::ARM_NAMES.iter().position(|a| *a == arm)?;
    let kind = match base {
        "/master" => Kind::Master,
        "/target" => Kind::Target,
        "/joints" => Kind::Joints,
        "/motors" => Kind::Motors,
        "/feedback" => Kind::Feedback,
        _ => return None,
    };
    Some((kind, arm))
}

/// Reads a recording (a torn one up to its last complete chunk) and decodes the samples replay
/// needs. Memory: the chain, safety and feedback samples of the whole run (a 60 s run: 250 MB
/// resident, 5 s); the CAN channels are counted, not decoded.
pub fn load(path: &Path) -> Result<Recording, ReplayError> {
    let mut r = Reader::open(path)?;
    let mut master = Joiner::<MasterSample>::new();
    let mut target = Joiner::<TargetSample>::new();
    let mut joints = Joiner::<JointSample>::new();
    let mut motors = Joiner::<MotorSample>::new();
    let mut feedback = Joiner::<FeedbackSample>::new();
    let mut safety = BTreeMap::new();
    let mut safety_duplicates = BTreeSet::new();
    let mut status: BTreeMap<String, Vec<ProcessStatus>> = BTreeMap::new();
    let mut commands = 0u64;
    let mut messages: BTreeMap<String, u64> = BTreeMap::new();
    let mut checked = BTreeSet::new();
    while let Some(m) = r.next_message()? {
        let Some(ch) = r.channel(m.channel) else {
            continue;
        };
        let topic = ch.topic.clone();
        let n = messages.entry(topic.clone()).or_insert(0);
        let index = *n;
        *n += 1;
        if let Some((kind, arm)) = chain_channel(&topic) {
            if checked.insert(m.channel) {
                let found = ch
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default();
                if found != kind.schema_name() {
                    return Err(ReplayError::Schema {
                        topic,
                        found,
                        expected: kind.schema_name(),
                    });
                }
            }
            let d = &m.data;
            match kind {
                Kind::Master => {
                    let p: ArmMessage<MasterArm> = decode(&topic, index, d)?;
                    master.add(p.header.seq, arm, p);
                }
                Kind::Target => {
                    let p: TargetArmMessage = decode(&topic, index, d)?;
                    target.add(p.header.seq, arm, p);
                }
                Kind::Joints => {
                    let p: JointArmMessage = decode(&topic, index, d)?;
                    joints.add(p.header.seq, arm, p);
                }
                Kind::Motors => {
                    let p: EndoscopeArmMessage<MotorArm, EndoscopeMotors> =
                        decode(&topic, index, d)?;
                    motors.add(p.header.seq, arm, p);
                }
                _ => {
                    let p: FeedbackArmMessage = decode(&topic, index, d)?;
                    feedback.add(p.header.t_stage_ns[stage::EGRESS], arm, p);
                }
            }
        } else if topic == "/safety" {
            let s: SafetySample = decode(&topic, index, &m.data)?;
            if safety.insert(s.t_ns, s).is_some() {
                safety_duplicates.insert(s.t_ns);
            }
        } else if topic == "/command" {
            commands += 1;
        } else if let Some(role) = topic.strip_prefix("/status/") {
            let s: ProcessStatus = decode(&topic, index, &m.data)?;
            status.entry(role.to_string()).or_default().push(s);
        }
    }
    let end = r.end().unwrap_or(End::Finished);
    let key = microhand_recorder::writer::CONFIG_KEY;
    let text = r.config_toml().ok_or(ReplayError::NoConfig { key })?;
    let config = RawConfig::parse(text, Path::new("<recorded configuration>"))?.validate()?;
    Ok(Recording {
        config,
        master: master.finish(),
        target: target.finish(),
        joints: joints.finish(),
        motors: motors.finish(),
        feedback: feedback.finish(),
        safety,
        safety_duplicates,
        status,
        commands,
        messages,
        end,
    })
}

/// The inputs of a step that produced a difference.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Inputs {
    /// The input topic (`/master`, `/target`, `/joints`).
    pub topic: &'static str,
    /// The input's seq.
    pub seq: u64,
    /// The side samples the step read (all zero for tendon).
    pub side: SideSeen,
    /// The input's message for the arm of the difference (JSON).
    pub input: Value,
    /// The safety state read (JSON), if any.
    pub safety: Option<Value>,
    /// The feedback read, this arm's message (JSON), if any.
    pub feedback: Option<Value>,
}

/// The first field where a recomputed output differs from the recorded one.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Difference {
    /// The channel (`/target/left`).
    pub topic: String,
    /// The arm (0 left, 1 right).
    pub arm: usize,
    /// The sample's seq.
    pub seq: u64,
    /// The field, dotted with array indexes (`arm.pose.p_m.1`).
    pub field: String,
    /// The recorded value (JSON; a float exactly, `null` for NaN).
    pub recorded: Value,
    /// The recomputed value.
    pub recomputed: Value,
    /// What produced it.
    pub inputs: Inputs,
}

/// Why a stage could not be verified from some seq on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Unverifiable {
    /// The first seq that cannot be verified.
    pub from_seq: u64,
    /// Why (`input missing: ...`).
    pub reason: String,
}

/// A stage's verdict.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "verdict", rename_all = "snake_case")]
pub enum Outcome {
    /// Every recorded output recomputed bit for bit.
    Identical,
    /// A recomputed output differs (the first one).
    Differs(Box<Difference>),
    /// Verified up to a seq, then not verifiable.
    Unverifiable(Unverifiable),
    /// No recorded output to compare.
    Nothing,
}

/// One stage's replay.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageReport {
    /// The stage (`teleop`, `slave-ik`, `tendon`).
    pub stage: &'static str,
    /// Its output topic.
    pub output: &'static str,
    /// Outputs recomputed and found identical.
    pub identical: u64,
    /// The first and last seq compared (0, 0 when none).
    pub seq_range: (u64, u64),
    /// Whether the recording's start was checked against the stage's first status report.
    pub start_checked: bool,
    /// The verdict.
    pub outcome: Outcome,
}

/// The replay of a recording.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Report {
    /// Per stage, in chain order.
    pub stages: Vec<StageReport>,
    /// Messages per channel of the recording.
    pub messages: BTreeMap<String, u64>,
    /// Operator commands recorded (they reach teleop through the safety state).
    pub commands: u64,
    /// Whether the file was finished (a torn one is replayed up to its last complete chunk).
    pub finished: bool,
}

impl Report {
    /// Every stage verified to the end of its recorded outputs, and identical.
    pub fn identical(&self) -> bool {
        !self.stages.is_empty()
            && self
                .stages
                .iter()
                .all(|s| matches!(s.outcome, Outcome::Identical))
    }

    /// The first difference, in chain order.
    pub fn difference(&self) -> Option<&Difference> {
        self.stages.iter().find_map(|s| match &s.outcome {
            Outcome::Differs(d) => Some(&**d),
            _ => None,
        })
    }

    /// Exit status for the command line: 0 identical, 1 a difference, 3 not (wholly) verifiable.
    pub fn exit_code(&self) -> u8 {
        if self.identical() {
            0
        } else if self.difference().is_some() {
            1
        } else {
            3
        }
    }
}

fn show(v: &Value) -> String {
    match v {
        Value::Number(n) if n.is_f64() => {
            let f = n.as_f64().unwrap_or(f64::NAN);
            format!("{f:?} (bits {:#018x})", f.to_bits())
        }
        Value::Null => "NaN (null)".to_string(),
        other => other.to_string(),
    }
}

impl std::fmt::Display for Report {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if !self.finished {
            writeln!(
                f,
                "the recording was not finished: replayed up to its last complete chunk"
            )?;
        }
        writeln!(
            f,
            "{:<10} {:<8} {:>10} {:>24}  verdict",
            "stage", "output", "identical", "seq range"
        )?;
        for s in &self.stages {
            let verdict = match &s.outcome {
                Outcome::Identical => "identical".to_string(),
                Outcome::Differs(d) => format!("DIFFERS at seq {} ({})", d.seq, d.field),
                Outcome::Unverifiable(u) => {
                    format!("cannot verify from seq {}: {}", u.from_seq, u.reason)
                }
                Outcome::Nothing => "nothing recorded to compare".to_string(),
            };
            let range = format!("{}..{}", s.seq_range.0, s.seq_range.1);
            writeln!(
                f,
                "{:<10} {:<8} {:>10} {:>24}  {verdict}{}",
                s.stage,
                s.output,
                s.identical,
                range,
                if s.start_checked {
                    ""
                } else {
                    " (start not checked: no status report of the stage)"
                }
            )?;
        }
        let count = |t: &str| {
            self.messages
                .iter()
                .filter(|(k, _)| *k == t || k.strip_prefix(t).is_some_and(|r| r.starts_with('/')))
                .map(|(_, n)| *n)
                .sum::<u64>()
        };
        writeln!(
            f,
            "samples: /master {} /target {} /joints {} /motors {} /feedback {} (messages, both arms), /safety {}, /command {}",
            count("/master"),
            count("/target"),
            count("/joints"),
            count("/motors"),
            count("/feedback"),
            count("/safety"),
            self.commands
        )?;
        if let Some(d) = self.difference() {
            writeln!(
                f,
                "first difference: {} seq {} field {}: recorded {}, recomputed {}",
                d.topic,
                d.seq,
                d.field,
                show(&d.recorded),
                show(&d.recomputed)
            )?;
            let i = &d.inputs;
            writeln!(f, "  input {} seq {}: {}", i.topic, i.seq, i.input)?;
            if let Some(s) = &i.safety {
                writeln!(
                    f,
                    "  safety seq {} (t {} ns): {s}",
                    i.side.safety_seq, i.side.safety_t_ns
                )?;
            }
            if let Some(fb) = &i.feedback {
                writeln!(
                    f,
                    "  feedback seq {} (t {} ns): {fb}",
                    i.side.feedback_seq, i.side.feedback_t_ns
                )?;
            }
        }
        write!(
            f,
            "{}",
            match self.exit_code() {
                0 => "identical",
                1 => "DIFFERENT",
                _ => "not verified (see above)",
            }
        )
    }
}

/// A stage as replay runs it: the same `prepare` and `step` as the runtime.
trait Replayed {
    type In: SplitSample + Copy;
    type Out: SplitSample + Copy + microhand_types::sample::Message;
    const NAME: &'static str;
    const INPUT: &'static str;
    const OUTPUT: &'static str;
    const STAMP: usize;
    fn side_of(out: &Self::Out) -> SideSeen;
    fn run(
        &mut self,
        input: &Self::In,
        safety: Option<SafetySample>,
        feedback: Option<FeedbackSample>,
        now_ns: u64,
    ) -> Self::Out;
}

struct TeleopRun {
    svc: TeleopService,
    out: TeleopOut,
}

fn side(
    safety: Option<SafetySample>,
    feedback: Option<FeedbackSample>,
) -> (Latest<SafetySample>, Latest<FeedbackSample>) {
    (
        Latest {
            value: safety,
            ..Latest::default()
        },
        Latest {
            value: feedback,
            ..Latest::default()
        },
    )
}

impl Replayed for TeleopRun {
    type In = MasterSample;
    type Out = TargetSample;
    const NAME: &'static str = "teleop";
    const INPUT: &'static str = "/master";
    const OUTPUT: &'static str = "/target";
    const STAMP: usize = stage::TELEOP;
    fn side_of(out: &TargetSample) -> SideSeen {
        out.side
    }
    fn run(
        &mut self,
        input: &MasterSample,
        safety: Option<SafetySample>,
        feedback: Option<FeedbackSample>,
        now_ns: u64,
    ) -> TargetSample {
        let s = side(safety, feedback);
        self.svc.prepare(&s, now_ns);
        self.svc.step(Some(input), &s, now_ns, &mut self.out);
        self.out.target
    }
}

struct IkRun {
    svc: IkService<FeedbackDecoder>,
    out: JointSample,
}

impl Replayed for IkRun {
    type In = TargetSample;
    type Out = JointSample;
    const NAME: &'static str = "slave-ik";
    const INPUT: &'static str = "/target";
    const OUTPUT: &'static str = "/joints";
    const STAMP: usize = stage::SLAVE_IK;
    fn side_of(out: &JointSample) -> SideSeen {
        out.side
    }
    fn run(
        &mut self,
        input: &TargetSample,
        safety: Option<SafetySample>,
        feedback: Option<FeedbackSample>,
        now_ns: u64,
    ) -> JointSample {
        let s = side(safety, feedback);
        self.svc.prepare(&s, now_ns);
        self.svc.step(Some(input), &s, now_ns, &mut self.out);
        self.out
    }
}

struct TendonRun {
    svc: TendonService,
    out: MotorSample,
}

impl Replayed for TendonRun {
    type In = JointSample;
    type Out = MotorSample;
    const NAME: &'static str = "tendon";
    const INPUT: &'static str = "/joints";
    const OUTPUT: &'static str = "/motors";
    const STAMP: usize = stage::TENDON;
    fn side_of(_out: &MotorSample) -> SideSeen {
        SideSeen::default()
    }
    fn run(
        &mut self,
        input: &JointSample,
        _safety: Option<SafetySample>,
        _feedback: Option<FeedbackSample>,
        now_ns: u64,
    ) -> MotorSample {
        self.svc.prepare(&(), now_ns);
        self.svc.step(Some(input), &(), now_ns, &mut self.out);
        self.out
    }
}

/// Leaves of a JSON value, dotted paths, in field order.
fn leaves(v: &Value, path: &mut String, out: &mut Vec<(String, Value)>) {
    match v {
        Value::Object(m) => {
            for (k, x) in m {
                let n = path.len();
                if !path.is_empty() {
                    path.push('.');
                }
                path.push_str(k);
                leaves(x, path, out);
                path.truncate(n);
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                let n = path.len();
                path.push('.');
                path.push_str(&i.to_string());
                leaves(x, path, out);
                path.truncate(n);
            }
        }
        leaf => out.push((path.clone(), leaf.clone())),
    }
}

/// Bit-for-bit equality of two JSON leaves (floats by their bits; `null` = NaN).
fn same_leaf(a: &Value, b: &Value) -> bool {
    match (a, b) {
        (Value::Number(x), Value::Number(y)) if x.is_f64() || y.is_f64() => {
            match (x.as_f64(), y.as_f64()) {
                (Some(p), Some(q)) => x.is_f64() == y.is_f64() && p.to_bits() == q.to_bits(),
                _ => false,
            }
        }
        _ => a == b,
    }
}

fn to_json<T: Serialize>(t: &T) -> Value {
    serde_json::to_value(t).unwrap_or(Value::Null)
}

/// The first differing field of two samples (per arm), if any.
fn first_difference<S: SplitSample>(
    recorded: &S,
    recomputed: &S,
) -> Option<(usize, String, Value, Value)> {
    for arm in 0..2 {
        let (a, b) = (to_json(&recorded.part(arm)), to_json(&recomputed.part(arm)));
        let (mut la, mut lb) = (Vec::new(), Vec::new());
        leaves(&a, &mut String::new(), &mut la);
        leaves(&b, &mut String::new(), &mut lb);
        for i in 0..la.len().max(lb.len()) {
            match (la.get(i), lb.get(i)) {
                (Some((pa, va)), Some((pb, vb))) if pa == pb => {
                    if !same_leaf(va, vb) {
                        return Some((arm, pa.clone(), va.clone(), vb.clone()));
                    }
                }
                (x, y) => {
                    let path = x.or(y).map(|p| p.0.clone()).unwrap_or_default();
                    let val = |o: Option<&(String, Value)>| o.map_or(Value::Null, |p| p.1.clone());
                    return Some((arm, path, val(x), val(y)));
                }
            }
        }
    }
    None
}

fn header_of<S: microhand_types::sample::Message>(s: &S) -> microhand_types::sample::Header {
    s.header().copied().unwrap_or_default()
}

/// Checks the start and restarts of a stage from its status reports: the seq from which its
/// outputs cannot be verified, and whether the start was checked.
fn status_limits<S: microhand_types::sample::Message>(
    outputs: &Chain<S>,
    stamp: usize,
    statuses: Option<&Vec<ProcessStatus>>,
    name: &str,
) -> (Option<Unverifiable>, bool) {
    let Some(st) = statuses.filter(|s| !s.is_empty()) else {
        return (None, false);
    };
    let first_seq = outputs.by_key.keys().next().copied().unwrap_or(0);
    let stamp_of = |s: &S| header_of(s).t_stage_ns[stamp];
    // The first report of the first process: every output it counts must be recorded.
    if let Some(s0) = st.iter().find(|s| s.pid == st[0].pid && s.cycles > 0) {
        let have = outputs
            .by_key
            .values()
            .filter(|o| stamp_of(o) <= s0.t_last_output_ns)
            .count() as u64;
        if have < s0.cycles {
            return (
                Some(Unverifiable {
                    from_seq: first_seq,
                    reason: format!(
                        "input missing: the recording lacks {} of the first {} outputs of {name} (it started after the stage)",
                        s0.cycles - have,
                        s0.cycles
                    ),
                }),
                true,
            );
        }
    }
    if let Some(i) = st.iter().position(|s| s.pid != st[0].pid) {
        let last_old = st[..i]
            .iter()
            .map(|s| s.t_last_output_ns)
            .max()
            .unwrap_or(0);
        if let Some((k, _)) = outputs.by_key.iter().find(|(_, o)| stamp_of(o) > last_old) {
            return (
                Some(Unverifiable {
                    from_seq: *k,
                    reason: format!(
                        "{name} restarted (pid {} then {}): its state is not in the recording",
                        st[0].pid, st[i].pid
                    ),
                }),
                true,
            );
        }
    }
    (None, true)
}

fn missing(from_seq: u64, what: String) -> Outcome {
    Outcome::Unverifiable(Unverifiable {
        from_seq,
        reason: format!("input missing: {what}"),
    })
}

fn check<R: Replayed>(
    r: &mut R,
    rec: &Recording,
    inputs: &Chain<R::In>,
    outputs: &Chain<R::Out>,
) -> StageReport {
    let mut report = StageReport {
        stage: R::NAME,
        output: R::OUTPUT,
        identical: 0,
        seq_range: (0, 0),
        start_checked: false,
        outcome: Outcome::Nothing,
    };
    let (Some(&first), Some(&last)) = (
        outputs.by_key.keys().next(),
        outputs.by_key.keys().next_back(),
    ) else {
        return report;
    };
    let (limit, checked) = status_limits(outputs, R::STAMP, rec.status.get(R::NAME), R::NAME);
    report.start_checked = checked;
    let stop = limit.as_ref().map_or(u64::MAX, |u| u.from_seq);
    let mut outcome = Outcome::Identical;
    // Every seq from the first output to the last: each must have its input and its output.
    let mut seq = first;
    while seq <= last {
        if seq >= stop {
            outcome = Outcome::Unverifiable(limit.clone().unwrap_or(Unverifiable {
                from_seq: seq,
                reason: String::new(),
            }));
            break;
        }
        let (Some(input), Some(recorded)) = (inputs.usable(seq), outputs.usable(seq)) else {
            let what = match (inputs.seen(seq), outputs.seen(seq)) {
                (_, _) if inputs.duplicates.contains(&seq) || outputs.duplicates.contains(&seq) => {
                    format!("seq {seq} recorded twice on {} or {}", R::INPUT, R::OUTPUT)
                }
                (false, false) => format!(
                    "{} and {} seq {seq} not in the recording (a sequence gap)",
                    R::INPUT,
                    R::OUTPUT
                ),
                (false, _) => format!("{} seq {seq} not in the recording", R::INPUT),
                (_, false) => format!(
                    "{} seq {seq} not in the recording (the stage's state after it is unknown)",
                    R::OUTPUT
                ),
                _ => format!("seq {seq}: one arm's message only"),
            };
            outcome = missing(seq, what);
            break;
        };
        let side = R::side_of(recorded);
        let safety = if side.safety_t_ns == 0 {
            None
        } else {
            match rec.safety.get(&side.safety_t_ns) {
                Some(s)
                    if s.seq == side.safety_seq
                        && !rec.safety_duplicates.contains(&side.safety_t_ns) =>
                {
                    Some(*s)
                }
                _ => {
                    outcome = missing(
                        seq,
                        format!(
                            "safety seq {} (t {} ns) read by {} is not in the recording",
                            side.safety_seq,
                            side.safety_t_ns,
                            R::NAME
                        ),
                    );
                    break;
                }
            }
        };
        let feedback = if side.feedback_t_ns == 0 {
            None
        } else {
            match rec.feedback.usable(side.feedback_t_ns) {
                Some(f) if f.header.seq == side.feedback_seq => Some(*f),
                _ => {
                    outcome = missing(
                        seq,
                        format!(
                            "feedback seq {} (t {} ns) read by {} is not in the recording",
                            side.feedback_seq,
                            side.feedback_t_ns,
                            R::NAME
                        ),
                    );
                    break;
                }
            }
        };
        let own_stamp = header_of(recorded).t_stage_ns[R::STAMP];
        let mut recomputed = r.run(input, safety, feedback, own_stamp);
        // The stage's own stamp is its publish time (IO, not computation): taken as recorded.
        if let Some(h) = microhand_types::sample::Message::header_mut(&mut recomputed) {
            h.t_stage_ns[R::STAMP] = own_stamp;
        }
        if bytes_of(&recomputed) != bytes_of(recorded) {
            if let Some((arm, field, a, b)) = first_difference(recorded, &recomputed) {
                outcome = Outcome::Differs(Box::new(Difference {
                    topic: format!("{}/{}", R::OUTPUT, messages::ARM_NAMES[arm]),
                    arm,
                    seq,
                    field,
                    recorded: a,
                    recomputed: b,
                    inputs: Inputs {
                        topic: R::INPUT,
                        seq,
                        side,
                        input: to_json(&input.part(arm)),
                        safety: safety.as_ref().map(to_json),
                        feedback: feedback.as_ref().map(|f| to_json(&f.part(arm))),
                    },
                }));
                report.seq_range = (first, seq);
                break;
            }
        }
        report.identical += 1;
        report.seq_range = (first, seq);
        seq += 1;
    }
    report.outcome = outcome;
    report
}

fn stage_error(stage: &'static str) -> impl Fn(String) -> ReplayError {
    move |detail| ReplayError::Stage { stage, detail }
}

/// Replays a recording: the stages built from its configuration, each run on its recorded
/// inputs and compared with its recorded outputs (module docs).
pub fn replay(rec: &Recording) -> Result<Report, ReplayError> {
    let cfg = &rec.config;
    let mut teleop = TeleopRun {
        svc: TeleopService::new(cfg).map_err(|e| stage_error("teleop")(e.to_string()))?,
        out: TeleopOut::default(),
    };
    let decoder = FeedbackDecoder::new(cfg).map_err(|e| stage_error("slave-ik")(e.to_string()))?;
    let mut ik = IkRun {
        svc: IkService::new(cfg, decoder),
        out: JointSample::default(),
    };
    let mut tendon = TendonRun {
        svc: TendonService::new(cfg).map_err(|e| stage_error("tendon")(e.to_string()))?,
        out: MotorSample::default(),
    };
    let stages = vec![
        check(&mut teleop, rec, &rec.master, &rec.target),
        check(&mut ik, rec, &rec.target, &rec.joints),
        check(&mut tendon, rec, &rec.joints, &rec.motors),
    ];
    Ok(Report {
        stages,
        messages: rec.messages.clone(),
        commands: rec.commands,
        finished: rec.end.finished(),
    })
}

#[cfg(test)]
mod tests;
