//! The producer side: samples taken off the topics go into a bounded queue to the writer
//! thread. Pushing never blocks and never allocates: when the queue is full the sample is
//! dropped and counted. Each topic's sequence numbers are watched for gaps, the samples the
//! recorder never saw (its subscriber queue overflowed and iceoryx2's safe overflow discarded
//! the oldest, or the producer skipped that cycle).
//!
//! ```
//! use microhand_recorder::capture::SeqTracker;
//! let mut t = SeqTracker::default();
//! assert_eq!(t.observe(10), 0);
//! assert_eq!(t.observe(11), 0);
//! assert_eq!(t.observe(15), 3);   // 12, 13, 14 never seen
//! assert_eq!(t.observe(15), 0);   // a repeat (the egress re-answers a held command)
//! assert_eq!(t.observe(2), 0);    // back to the start: the producer restarted
//! assert_eq!(t.observe(0), 0);    // 0: not from a cycle (a default header), ignored
//! assert_eq!(t.observe(3), 0);
//! ```

use crate::RecorderError;
use crate::messages::{ARM_NAMES, Kind, Sample};
use std::sync::mpsc::{SyncSender, TrySendError};

/// One recorded topic.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Source {
    /// Its kind (schema, channels, stamps).
    pub kind: Kind,
    /// The MCAP topic, e.g. `/master` (its channels are `/master/left` and `/master/right`),
    /// `/can/mh0/tx`, `/status/teleop`.
    pub topic: String,
}

impl Source {
    /// A source of `kind` recorded under `topic`.
    pub fn new(kind: Kind, topic: impl Into<String>) -> Self {
        Self {
            kind,
            topic: topic.into(),
        }
    }

    /// The topics of this source's channels, in part order (`<topic>/left`, `<topic>/right`
    /// for per-arm kinds).
    pub fn channel_topics(&self) -> Vec<String> {
        if self.kind.per_arm() {
            ARM_NAMES
                .iter()
                .map(|a| format!("{}/{a}", self.topic))
                .collect()
        } else {
            vec![self.topic.clone()]
        }
    }
}

/// Counts lost samples from a topic's sequence numbers.
///
/// A forward jump of `n > 1` means `n - 1` samples were never seen. A repeat is not a loss (the
/// feedback and CAN batches carry the header of the command they answer, repeated while a
/// command is held); a step back is a restarted producer, not a loss; 0 is a default header
/// (no cycle: a quick stop without a command) and is ignored.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SeqTracker {
    last: Option<u64>,
}

impl SeqTracker {
    /// Observes `seq`; returns how many samples were skipped before it.
    pub fn observe(&mut self, seq: u64) -> u64 {
        if seq == 0 {
            return 0;
        }
        let lost = match self.last {
            Some(last) if seq > last => seq - last - 1,
            _ => 0,
        };
        self.last = Some(seq);
        lost
    }
}

/// A sample on its way to the writer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Entry {
    /// Index of its [`Source`].
    pub source: u16,
    /// When the recorder took it off the topic, `CLOCK_MONOTONIC` ns.
    pub receive_ns: u64,
    /// The sample.
    pub sample: Sample,
}

/// Per-source counts of the producer side.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counters {
    /// Samples taken off the topic (queued or dropped).
    pub received: u64,
    /// Samples dropped because the writer's queue was full.
    pub dropped: u64,
    /// Samples missing from the topic's sequence (see [`SeqTracker`]).
    pub lost: u64,
}

/// What became of a pushed sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pushed {
    /// In the queue.
    Queued,
    /// The queue was full: dropped and counted.
    Dropped,
}

/// The producer end of the writer's queue. Made by [`crate::writer::start`].
pub struct Producer {
    tx: SyncSender<Entry>,
    kinds: Vec<Kind>,
    topics: Vec<String>,
    trackers: Vec<SeqTracker>,
    counters: Vec<Counters>,
}

impl Producer {
    pub(crate) fn new(tx: SyncSender<Entry>, sources: &[Source]) -> Self {
        Self {
            tx,
            kinds: sources.iter().map(|s| s.kind).collect(),
            topics: sources.iter().map(|s| s.topic.clone()).collect(),
            trackers: vec![SeqTracker::default(); sources.len()],
            counters: vec![Counters::default(); sources.len()],
        }
    }

    /// Queues `sample`, taken off source `source` at `receive_ns` (`CLOCK_MONOTONIC`). Never
    /// blocks, never allocates. A full queue drops the sample ([`Pushed::Dropped`], counted);
    /// a sample that does not belong to the source is refused; an ended writer thread is
    /// [`RecorderError::WriterStopped`].
    pub fn push(
        &mut self,
        source: usize,
        receive_ns: u64,
        sample: Sample,
    ) -> Result<Pushed, RecorderError> {
        let index = self.admit(source, &sample)?;
        match self.tx.try_send(Entry {
            source: index,
            receive_ns,
            sample,
        }) {
            Ok(()) => Ok(Pushed::Queued),
            Err(TrySendError::Full(_)) => {
                self.counters[source].dropped += 1;
                Ok(Pushed::Dropped)
            }
            Err(TrySendError::Disconnected(_)) => Err(RecorderError::WriterStopped),
        }
    }

    /// Checks that `sample` belongs to `source`, counts it and watches its sequence.
    fn admit(&mut self, source: usize, sample: &Sample) -> Result<u16, RecorderError> {
        let (Some(kind), Ok(index)) = (self.kinds.get(source), u16::try_from(source)) else {
            return Err(RecorderError::WrongSource {
                source_index: source,
                topic: String::new(),
            });
        };
        if !kind.accepts(sample) {
            return Err(RecorderError::WrongSource {
                source_index: source,
                topic: self.topics[source].clone(),
            });
        }
        let c = &mut self.counters[source];
        c.received += 1;
        if kind.seq_tracked() {
            c.lost += self.trackers[source].observe(sample.seq());
        }
        Ok(index)
    }

    /// The counts so far, in source order.
    pub fn counters(&self) -> &[Counters] {
        &self.counters
    }

    /// Like [`Producer::push`], but waits while the queue is full instead of dropping: for
    /// offline writers (synthetic recordings, conversions), never for a live capture.
    pub fn push_wait(
        &mut self,
        source: usize,
        receive_ns: u64,
        sample: Sample,
    ) -> Result<(), RecorderError> {
        let index = self.admit(source, &sample)?;
        self.tx
            .send(Entry {
                source: index,
                receive_ns,
                sample,
            })
            .map_err(|_| RecorderError::WriterStopped)
    }

    pub(crate) fn into_counters(self) -> Vec<Counters> {
        self.counters
    }
}

/// The sources of a whole pipeline, in this order: `/master`, `/target`, `/joints`, `/motors`,
/// `/feedback`, `/safety`, `/command`, then `/can/<interface>/tx` and `/can/<interface>/rx` per
/// sim bus (in `interfaces` order, bus index = position), then `/status/<role>` per process.
pub fn pipeline_sources(interfaces: &[String], roles: &[String]) -> Vec<Source> {
    let mut v = vec![
        Source::new(Kind::Master, "/master"),
        Source::new(Kind::Target, "/target"),
        Source::new(Kind::Joints, "/joints"),
        Source::new(Kind::Motors, "/motors"),
        Source::new(Kind::Feedback, "/feedback"),
        Source::new(Kind::Safety, "/safety"),
        Source::new(Kind::Command, "/command"),
    ];
    for i in interfaces {
        v.push(Source::new(Kind::CanTx, format!("/can/{i}/tx")));
        v.push(Source::new(Kind::CanRx, format!("/can/{i}/rx")));
    }
    for r in roles {
        v.push(Source::new(Kind::Status, format!("/status/{r}")));
    }
    v
}
