//! What a recording's messages are: one MCAP channel per topic, and per arm where a sample carries
//! both arms; JSON messages whose JSON Schemas are derived from the sample types.
//!
//! | sample | channels | message |
//! |---|---|---|
//! | `MasterSample` | `/master/left`, `/master/right` | [`ArmMessage<MasterArm>`] |
//! | `TargetSample` | `/target/left`, `/target/right` | [`TargetArmMessage`] |
//! | `JointSample` | `/joints/left`, `/joints/right` | [`JointArmMessage`] |
//! | `MotorSample` | `/motors/left`, `/motors/right` | [`EndoscopeArmMessage<MotorArm, EndoscopeMotors>`] |
//! | `FeedbackSample` | `/feedback/left`, `/feedback/right` | [`FeedbackArmMessage`] |
//! | `SafetySample` | `/safety` | the sample |
//! | `UserCommand` | `/command` | the sample |
//! | `ProcessStatus` | `/status/<role>` | the sample |
//! | `CanBatch` | `/can/<interface>/tx`, `/can/<interface>/rx` | the sample, its `count` frames |
//!
//! The endoscope holder's fields of a chain sample (its targets, joints, drive targets and
//! drives) are sample-wide: both arms' messages carry them, as the motion scale, so either
//! channel alone shows the endoscope, and joining checks that both agree.
//!
//! The schemas are inline (no `$ref`) objects of `number`, `integer`, `array` and `object`
//! fields, the subset Foxglove's JSON-Schema parser reads. JSON has no NaN or infinity: a
//! non-finite `f64` is written as `null` (the schema says `number`, so such a message does not
//! validate: a recorded fault never looks like a number) and [`decode`] reads `null` back as NaN.
//!
//! ```
//! use microhand_recorder::messages::{self, Kind, SplitSample};
//! use microhand_types::sample::{MasterArm, MasterSample};
//! let mut s = MasterSample::default();
//! s.header.seq = 7;
//! s.arms[1].q_rad[0] = 0.25;
//! let mut buf = Vec::new();
//! messages::encode(&messages::Sample::Master(s), 1, &mut buf).unwrap();
//! let right: messages::ArmMessage<MasterArm> = messages::decode(&buf).unwrap();
//! assert_eq!(right.arm.q_rad[0], 0.25);
//! let left = s.part(0);
//! assert_eq!(MasterSample::join([left, right]).unwrap(), s);
//! assert_eq!(Kind::Master.schema_name(), "microhand::MasterArmMessage::v1");
//! ```

use crate::RecorderError;
use microhand_types::sample::{
    ARMS, CanBatch, DRIVES_PER_ARM, DriveFeedback, ENDOSCOPE_DRIVE0, ENDOSCOPE_DRIVES,
    EndoscopeJoints, EndoscopeMotors, FeedbackSample, Header, JointArm, JointSample, MasterArm,
    MasterSample, MotorArm, MotorSample, NetworkStatus, ProcessStatus, SafetySample, SideSeen,
    TargetArm, TargetSample, UserCommand, stage,
};
use schemars::JsonSchema;
use serde::de::{
    DeserializeOwned, DeserializeSeed, IntoDeserializer, MapAccess, SeqAccess, Visitor,
};
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Arm names, channel suffixes (index = arm).
pub const ARM_NAMES: [&str; ARMS] = ["left", "right"];

/// The MCAP schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// The MCAP message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";

/// One arm's part of a sample that carries both arms: the sample's header and `arms[arm]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ArmMessage<A> {
    /// The sample's header (the master cycle it belongs to and its stages' publish stamps).
    pub header: Header,
    /// This arm's fields.
    pub arm: A,
}

/// One arm's part of a chain sample that carries the endoscope too: the sample's header,
/// `arms[arm]` and the sample-wide endoscope part.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct EndoscopeArmMessage<A, E> {
    /// The sample's header.
    pub header: Header,
    /// This arm's fields.
    pub arm: A,
    /// The endoscope holder's fields (the same in both arms' messages).
    pub endoscope: E,
}

/// One arm's part of a [`TargetSample`]: header, the arm's target and the sample-wide motion
/// scale and endoscope target.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetArmMessage {
    /// The sample's header.
    pub header: Header,
    /// This arm's target.
    pub arm: TargetArm,
    /// Motion scale Kp in force this cycle (both arms).
    pub motion_scale: f64,
    /// The endoscope's joint target (both arms).
    pub endoscope: EndoscopeJoints,
    /// The safety and feedback samples the step read (both arms).
    pub side: SideSeen,
}

/// One arm's part of a [`JointSample`]: header, the arm's joints and the sample-wide endoscope
/// command and side inputs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct JointArmMessage {
    /// The sample's header.
    pub header: Header,
    /// This arm's joint command.
    pub arm: JointArm,
    /// The endoscope's joint command (both arms).
    pub endoscope: EndoscopeJoints,
    /// The safety and feedback samples the step read (both arms).
    pub side: SideSeen,
}

/// One arm's part of a [`FeedbackSample`]: header, the arm's seven drives (arm-major slice of
/// `drives` and `sent_counts`) and the sample-wide flags.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FeedbackArmMessage {
    /// Header of the motor command this cycle answered.
    pub header: Header,
    /// This arm's drives, theta1, d, l, m1..m4.
    pub drives: [DriveFeedback; DRIVES_PER_ARM],
    /// The targets sent to this arm's drives this cycle, counts, same order.
    pub sent_counts: [i32; DRIVES_PER_ARM],
    /// 1 when the egress moved the drives this cycle (both arms).
    pub moving: u8,
    /// 1 when all drives (both arms) are in Operation enabled.
    pub all_enabled: u8,
    /// 1 when a quick stop was commanded this cycle (both arms).
    pub quick_stop: u8,
    /// The endoscope holder's drives, q1 yaw, q2 pitch, q3 insertion, q4 roll (both arms).
    pub endoscope_drives: [DriveFeedback; ENDOSCOPE_DRIVES],
    /// The targets sent to the endoscope's drives this cycle, counts (both arms).
    pub endoscope_sent_counts: [i32; ENDOSCOPE_DRIVES],
}

/// A sample taken off a topic, as queued for the writer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sample {
    /// Master acquisition output.
    Master(MasterSample),
    /// Teleop output.
    Target(TargetSample),
    /// Slave IK output.
    Joints(JointSample),
    /// Tendon allocation output.
    Motors(MotorSample),
    /// CAN egress feedback.
    Feedback(FeedbackSample),
    /// Watchdog safety state.
    Safety(SafetySample),
    /// Operator command.
    Command(UserCommand),
    /// A process's status report.
    Status(ProcessStatus),
    /// The telesurgery link as the patient side measures it (two-host runs).
    Network(NetworkStatus),
    /// A sim bus's frames of one cycle (either direction).
    Can(CanBatch),
}

/// The kind of a recorded topic: its schema, its channels and how its publish stamp is found.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Kind {
    /// `master` topic.
    Master,
    /// `target` topic.
    Target,
    /// `joints` topic.
    Joints,
    /// `motors` topic.
    Motors,
    /// `feedback` topic.
    Feedback,
    /// `safety` topic.
    Safety,
    /// `command` topic.
    Command,
    /// `status/<role>` topics.
    Status,
    /// `network` topic (two-host runs: the link's delay, jitter, scale cap, losses).
    Network,
    /// `bus/<n>/tx`: CAN egress -> drives.
    CanTx,
    /// `bus/<n>/rx`: drives -> CAN egress.
    CanRx,
}

impl Kind {
    /// Every kind.
    pub const ALL: [Kind; 11] = [
        Kind::Master,
        Kind::Target,
        Kind::Joints,
        Kind::Motors,
        Kind::Feedback,
        Kind::Safety,
        Kind::Command,
        Kind::Status,
        Kind::Network,
        Kind::CanTx,
        Kind::CanRx,
    ];

    /// Whether the kind's samples are split into one channel per arm.
    pub const fn per_arm(self) -> bool {
        matches!(
            self,
            Kind::Master | Kind::Target | Kind::Joints | Kind::Motors | Kind::Feedback
        )
    }

    /// Number of channels of one topic of this kind (2 when split per arm).
    pub const fn channels(self) -> usize {
        if self.per_arm() { ARMS } else { 1 }
    }

    /// The MCAP schema name (versioned like the sample type names).
    pub const fn schema_name(self) -> &'static str {
        match self {
            Kind::Master => "microhand::MasterArmMessage::v1",
            Kind::Target => "microhand::TargetArmMessage::v3",
            Kind::Joints => "microhand::JointArmMessage::v3",
            Kind::Motors => "microhand::MotorArmMessage::v2",
            Kind::Feedback => "microhand::FeedbackArmMessage::v4",
            Kind::Safety => "microhand::SafetySample::v4",
            Kind::Command => "microhand::UserCommand::v1",
            Kind::Status => "microhand::ProcessStatus::v1",
            Kind::Network => "microhand::NetworkStatus::v1",
            Kind::CanTx | Kind::CanRx => "microhand::CanBatch::v1",
        }
    }

    /// The JSON Schema of this kind's messages, derived from the types.
    pub fn schema(self) -> Value {
        match self {
            Kind::Master => schema_for::<ArmMessage<MasterArm>>(self),
            Kind::Target => schema_for::<TargetArmMessage>(self),
            Kind::Joints => schema_for::<JointArmMessage>(self),
            Kind::Motors => schema_for::<EndoscopeArmMessage<MotorArm, EndoscopeMotors>>(self),
            Kind::Feedback => schema_for::<FeedbackArmMessage>(self),
            Kind::Safety => schema_for::<SafetySample>(self),
            Kind::Command => schema_for::<UserCommand>(self),
            Kind::Status => schema_for::<ProcessStatus>(self),
            Kind::Network => schema_for::<NetworkStatus>(self),
            Kind::CanTx | Kind::CanRx => schema_for::<CanBatch>(self),
        }
    }

    /// Whether a sample belongs on a topic of this kind.
    pub fn accepts(self, s: &Sample) -> bool {
        matches!(
            (self, s),
            (Kind::Master, Sample::Master(_))
                | (Kind::Target, Sample::Target(_))
                | (Kind::Joints, Sample::Joints(_))
                | (Kind::Motors, Sample::Motors(_))
                | (Kind::Feedback, Sample::Feedback(_))
                | (Kind::Safety, Sample::Safety(_))
                | (Kind::Command, Sample::Command(_))
                | (Kind::Status, Sample::Status(_))
                | (Kind::Network, Sample::Network(_))
                | (Kind::CanTx | Kind::CanRx, Sample::Can(_))
        )
    }

    /// Whether the kind's sequence number counts the producer's cycles, so that a forward jump
    /// is a lost sample (see [`crate::capture::SeqTracker`]). Commands carry a sender's id-like
    /// sequence and status reports are sampled every 100 ms, link reports carry no sequence:
    /// no loss can be told from them.
    pub const fn seq_tracked(self) -> bool {
        !matches!(self, Kind::Command | Kind::Status | Kind::Network)
    }
}

fn schema_for<T: JsonSchema>(kind: Kind) -> Value {
    let generator = schemars::generate::SchemaSettings::draft2020_12()
        .with(|s| s.inline_subschemas = true)
        .for_serialize()
        .into_generator();
    let mut schema = generator.into_root_schema_for::<T>().to_value();
    if let Value::Object(m) = &mut schema {
        m.insert("title".into(), Value::String(kind.schema_name().into()));
        let note = "MicroHand flight recorder message. Times are CLOCK_MONOTONIC ns; a \
                    non-finite number (NaN, infinity) is written as null.";
        let desc = match m.get("description").and_then(Value::as_str) {
            Some(d) => format!("{d}\n\n{note}"),
            None => note.to_string(),
        };
        m.insert("description".into(), Value::String(desc));
    }
    schema
}

impl Sample {
    /// The sample's sequence number as the recorder tracks it: the master cycle carried in the
    /// header, the watchdog's cycle, the command's sender sequence, the status's cycle count,
    /// the link report's probe count.
    pub fn seq(&self) -> u64 {
        match self {
            Sample::Master(s) => s.header.seq,
            Sample::Target(s) => s.header.seq,
            Sample::Joints(s) => s.header.seq,
            Sample::Motors(s) => s.header.seq,
            Sample::Feedback(s) => s.header.seq,
            Sample::Safety(s) => s.seq,
            Sample::Command(s) => s.seq,
            Sample::Status(s) => s.cycles,
            Sample::Network(s) => s.probes_sent,
            Sample::Can(s) => s.header.seq,
        }
    }

    /// The sample's own publish stamp, `CLOCK_MONOTONIC` ns, 0 when it has none: each stage's
    /// `t_stage_ns` entry for the chain (the egress's for feedback and for a transmitted CAN
    /// batch), `t_ns` for safety, commands and status. A received CAN batch (`rx`) carries the
    /// header of the transmitted batch it answers, so it has no stamp of its own.
    pub fn publish_stamp_ns(&self, kind: Kind) -> u64 {
        match self {
            Sample::Master(s) => s.header.t_stage_ns[stage::MASTER],
            Sample::Target(s) => s.header.t_stage_ns[stage::TELEOP],
            Sample::Joints(s) => s.header.t_stage_ns[stage::SLAVE_IK],
            Sample::Motors(s) => s.header.t_stage_ns[stage::TENDON],
            Sample::Feedback(s) => s.header.t_stage_ns[stage::EGRESS],
            Sample::Safety(s) => s.t_ns,
            Sample::Command(s) => s.t_ns,
            Sample::Status(s) => s.t_ns,
            Sample::Network(s) => s.t_ns,
            Sample::Can(s) => match kind {
                Kind::CanTx => s.header.t_stage_ns[stage::EGRESS],
                _ => 0,
            },
        }
    }
}

/// Serialises channel `part` of `sample` (the arm for per-arm kinds, 0 otherwise) as JSON into
/// `buf` (cleared first). `part` out of range is an error.
pub fn encode(sample: &Sample, part: usize, buf: &mut Vec<u8>) -> Result<(), RecorderError> {
    buf.clear();
    let per_arm = matches!(
        sample,
        Sample::Master(_)
            | Sample::Target(_)
            | Sample::Joints(_)
            | Sample::Motors(_)
            | Sample::Feedback(_)
    );
    if part >= if per_arm { ARMS } else { 1 } {
        return Err(RecorderError::NoSuchPart { part });
    }
    let r = match sample {
        Sample::Master(s) => serde_json::to_writer(&mut *buf, &s.part(part)),
        Sample::Target(s) => serde_json::to_writer(&mut *buf, &s.part(part)),
        Sample::Joints(s) => serde_json::to_writer(&mut *buf, &s.part(part)),
        Sample::Motors(s) => serde_json::to_writer(&mut *buf, &s.part(part)),
        Sample::Feedback(s) => serde_json::to_writer(&mut *buf, &s.part(part)),
        Sample::Safety(s) => serde_json::to_writer(&mut *buf, s),
        Sample::Command(s) => serde_json::to_writer(&mut *buf, s),
        Sample::Status(s) => serde_json::to_writer(&mut *buf, s),
        Sample::Network(s) => serde_json::to_writer(&mut *buf, s),
        Sample::Can(s) => serde_json::to_writer(&mut *buf, s),
    };
    r.map_err(|e| RecorderError::Encode(e.to_string()))
}

/// A sample type recorded as one channel per arm: its per-arm message and the way back.
pub trait SplitSample: Sized {
    /// The per-arm message.
    type Part: Serialize + DeserializeOwned + JsonSchema;
    /// The message of arm `arm` (0 = left, 1 = right; clamped to 1).
    fn part(&self, arm: usize) -> Self::Part;
    /// The sample from its two arms' messages (left, right); refuses parts of different cycles
    /// (headers or sample-wide fields that differ).
    fn join(parts: [Self::Part; ARMS]) -> Result<Self, RecorderError>;
}

/// Refuses two arms' copies of a sample-wide part that differ (compared as their JSON, so NaN
/// equals NaN).
fn same_part<T: Serialize>(a: &T, b: &T, h: &Header) -> Result<(), RecorderError> {
    let (x, y) = (serde_json::to_value(a), serde_json::to_value(b));
    match (x, y) {
        (Ok(x), Ok(y)) if x == y => Ok(()),
        _ => Err(RecorderError::ArmMismatch {
            left_seq: h.seq,
            right_seq: h.seq,
        }),
    }
}

fn same_header(a: &Header, b: &Header) -> Result<(), RecorderError> {
    if a == b {
        Ok(())
    } else {
        Err(RecorderError::ArmMismatch {
            left_seq: a.seq,
            right_seq: b.seq,
        })
    }
}

macro_rules! split_arm_sample {
    ($sample:ty, $arm:ty) => {
        impl SplitSample for $sample {
            type Part = ArmMessage<$arm>;
            fn part(&self, arm: usize) -> Self::Part {
                ArmMessage {
                    header: self.header,
                    arm: self.arms[arm.min(ARMS - 1)],
                }
            }
            fn join([l, r]: [Self::Part; ARMS]) -> Result<Self, RecorderError> {
                same_header(&l.header, &r.header)?;
                Ok(Self {
                    header: l.header,
                    arms: [l.arm, r.arm],
                })
            }
        }
    };
}
split_arm_sample!(MasterSample, MasterArm);

macro_rules! split_endoscope_sample {
    ($sample:ty, $arm:ty, $endo:ty) => {
        impl SplitSample for $sample {
            type Part = EndoscopeArmMessage<$arm, $endo>;
            fn part(&self, arm: usize) -> Self::Part {
                EndoscopeArmMessage {
                    header: self.header,
                    arm: self.arms[arm.min(ARMS - 1)],
                    endoscope: self.endoscope,
                }
            }
            fn join([l, r]: [Self::Part; ARMS]) -> Result<Self, RecorderError> {
                same_header(&l.header, &r.header)?;
                same_part(&l.endoscope, &r.endoscope, &l.header)?;
                Ok(Self {
                    header: l.header,
                    arms: [l.arm, r.arm],
                    endoscope: l.endoscope,
                })
            }
        }
    };
}
split_endoscope_sample!(MotorSample, MotorArm, EndoscopeMotors);

impl SplitSample for TargetSample {
    type Part = TargetArmMessage;
    fn part(&self, arm: usize) -> Self::Part {
        TargetArmMessage {
            header: self.header,
            arm: self.arms[arm.min(ARMS - 1)],
            motion_scale: self.motion_scale,
            endoscope: self.endoscope,
            side: self.side,
        }
    }
    fn join([l, r]: [Self::Part; ARMS]) -> Result<Self, RecorderError> {
        same_header(&l.header, &r.header)?;
        if (l.motion_scale.to_bits() != r.motion_scale.to_bits()
            && !(l.motion_scale.is_nan() && r.motion_scale.is_nan()))
            || l.side != r.side
        {
            return Err(RecorderError::ArmMismatch {
                left_seq: l.header.seq,
                right_seq: r.header.seq,
            });
        }
        same_part(&l.endoscope, &r.endoscope, &l.header)?;
        Ok(Self {
            header: l.header,
            arms: [l.arm, r.arm],
            motion_scale: l.motion_scale,
            endoscope: l.endoscope,
            side: l.side,
        })
    }
}

impl SplitSample for JointSample {
    type Part = JointArmMessage;
    fn part(&self, arm: usize) -> Self::Part {
        JointArmMessage {
            header: self.header,
            arm: self.arms[arm.min(ARMS - 1)],
            endoscope: self.endoscope,
            side: self.side,
        }
    }
    fn join([l, r]: [Self::Part; ARMS]) -> Result<Self, RecorderError> {
        same_header(&l.header, &r.header)?;
        same_part(&l.endoscope, &r.endoscope, &l.header)?;
        if l.side != r.side {
            return Err(RecorderError::ArmMismatch {
                left_seq: l.header.seq,
                right_seq: r.header.seq,
            });
        }
        Ok(Self {
            header: l.header,
            arms: [l.arm, r.arm],
            endoscope: l.endoscope,
            side: l.side,
        })
    }
}

impl SplitSample for FeedbackSample {
    type Part = FeedbackArmMessage;
    fn part(&self, arm: usize) -> Self::Part {
        let a = arm.min(ARMS - 1) * DRIVES_PER_ARM;
        let mut drives = [DriveFeedback::default(); DRIVES_PER_ARM];
        drives.copy_from_slice(&self.drives[a..a + DRIVES_PER_ARM]);
        let mut sent_counts = [0; DRIVES_PER_ARM];
        sent_counts.copy_from_slice(&self.sent_counts[a..a + DRIVES_PER_ARM]);
        let e = ENDOSCOPE_DRIVE0..ENDOSCOPE_DRIVE0 + ENDOSCOPE_DRIVES;
        let mut endoscope_drives = [DriveFeedback::default(); ENDOSCOPE_DRIVES];
        endoscope_drives.copy_from_slice(&self.drives[e.clone()]);
        let mut endoscope_sent_counts = [0; ENDOSCOPE_DRIVES];
        endoscope_sent_counts.copy_from_slice(&self.sent_counts[e]);
        FeedbackArmMessage {
            header: self.header,
            drives,
            sent_counts,
            moving: self.moving,
            all_enabled: self.all_enabled,
            quick_stop: self.quick_stop,
            endoscope_drives,
            endoscope_sent_counts,
        }
    }
    fn join([l, r]: [Self::Part; ARMS]) -> Result<Self, RecorderError> {
        same_header(&l.header, &r.header)?;
        if (l.moving, l.all_enabled, l.quick_stop) != (r.moving, r.all_enabled, r.quick_stop)
            || (l.endoscope_drives, l.endoscope_sent_counts)
                != (r.endoscope_drives, r.endoscope_sent_counts)
        {
            return Err(RecorderError::ArmMismatch {
                left_seq: l.header.seq,
                right_seq: r.header.seq,
            });
        }
        let mut s = FeedbackSample {
            header: l.header,
            moving: l.moving,
            all_enabled: l.all_enabled,
            quick_stop: l.quick_stop,
            ..FeedbackSample::default()
        };
        for (arm, part) in [l, r].iter().enumerate() {
            let a = arm * DRIVES_PER_ARM;
            s.drives[a..a + DRIVES_PER_ARM].copy_from_slice(&part.drives);
            s.sent_counts[a..a + DRIVES_PER_ARM].copy_from_slice(&part.sent_counts);
        }
        let e = ENDOSCOPE_DRIVE0..ENDOSCOPE_DRIVE0 + ENDOSCOPE_DRIVES;
        s.drives[e.clone()].copy_from_slice(&l.endoscope_drives);
        s.sent_counts[e].copy_from_slice(&l.endoscope_sent_counts);
        Ok(s)
    }
}

/// Decodes one message's JSON into `T` (a per-arm message or a whole sample type), reading a
/// `null` where a number is expected as NaN (how [`encode`] wrote a non-finite value). Floats
/// read back bit-exact (shortest round-trip formatting, `float_roundtrip` parsing).
pub fn decode<T: DeserializeOwned>(data: &[u8]) -> Result<T, RecorderError> {
    let v: Value =
        serde_json::from_slice(data).map_err(|e| RecorderError::Decode(e.to_string()))?;
    T::deserialize(NullAsNan(&v)).map_err(|e| RecorderError::Decode(e.to_string()))
}

/// A `serde_json::Value` deserializer that reads `null` as NaN where a float is asked for.
struct NullAsNan<'a>(&'a Value);

type JErr = serde_json::Error;

impl<'de> serde::Deserializer<'de> for NullAsNan<'_> {
    type Error = JErr;

    fn deserialize_any<V: Visitor<'de>>(self, v: V) -> Result<V::Value, JErr> {
        match self.0 {
            Value::Null => v.visit_unit(),
            Value::Bool(b) => v.visit_bool(*b),
            Value::Number(n) => {
                if let Some(u) = n.as_u64() {
                    v.visit_u64(u)
                } else if let Some(i) = n.as_i64() {
                    v.visit_i64(i)
                } else {
                    v.visit_f64(n.as_f64().unwrap_or(f64::NAN))
                }
            }
            Value::String(s) => v.visit_str(s),
            Value::Array(a) => {
                let mut seq = Seq(a.iter());
                let out = v.visit_seq(&mut seq)?;
                if seq.0.next().is_some() {
                    return Err(serde::de::Error::invalid_length(a.len(), &"fewer elements"));
                }
                Ok(out)
            }
            Value::Object(m) => v.visit_map(Map {
                iter: m.iter(),
                value: None,
            }),
        }
    }

    fn deserialize_f64<V: Visitor<'de>>(self, v: V) -> Result<V::Value, JErr> {
        match self.0 {
            Value::Null => v.visit_f64(f64::NAN),
            _ => self.deserialize_any(v),
        }
    }

    fn deserialize_f32<V: Visitor<'de>>(self, v: V) -> Result<V::Value, JErr> {
        match self.0 {
            Value::Null => v.visit_f32(f32::NAN),
            _ => self.deserialize_any(v),
        }
    }

    fn deserialize_option<V: Visitor<'de>>(self, v: V) -> Result<V::Value, JErr> {
        match self.0 {
            Value::Null => v.visit_none(),
            _ => v.visit_some(self),
        }
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 char str string bytes byte_buf unit
        unit_struct newtype_struct seq tuple tuple_struct map struct enum identifier ignored_any
    }
}

struct Seq<'a>(std::slice::Iter<'a, Value>);

impl<'de> SeqAccess<'de> for &mut Seq<'_> {
    type Error = JErr;
    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, JErr> {
        match self.0.next() {
            Some(v) => seed.deserialize(NullAsNan(v)).map(Some),
            None => Ok(None),
        }
    }
    fn size_hint(&self) -> Option<usize> {
        Some(self.0.len())
    }
}

struct Map<'a> {
    iter: serde_json::map::Iter<'a>,
    value: Option<&'a Value>,
}

impl<'de> MapAccess<'de> for Map<'_> {
    type Error = JErr;
    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, JErr> {
        match self.iter.next() {
            Some((k, v)) => {
                self.value = Some(v);
                let key: serde::de::value::StrDeserializer<'_, JErr> =
                    k.as_str().into_deserializer();
                seed.deserialize(key).map(Some)
            }
            None => Ok(None),
        }
    }
    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, JErr> {
        match self.value.take() {
            Some(v) => seed.deserialize(NullAsNan(v)),
            None => Err(serde::de::Error::custom("value without a key")),
        }
    }
}
