//! Training scores: the objective, motion-based metrics of surgical skill assessment computed
//! from one attempt at a task on the real pipeline. Pure: samples' contents in, a [`Score`]
//! out; no IO, no clock.
//!
//! * **completion time**: from the first engagement of either arm (the trainee starts) to the
//!   end of the task ([`TaskEnd`]);
//! * **path length** of each tool tip: the length of the tip's path, the slave forward
//!   kinematics (eqs. 6-10) of the commanded joints, summed sample by sample;
//! * **economy of motion**: the total travel of both instruments, as robotic-surgery simulators
//!   report it (less is better for the same task);
//! * **clutch uses**: presses of each master's clutch pedal;
//! * **tracking error**: the distance between the tip's measured pose (drive feedback) and the
//!   target, RMS and worst, while engaged;
//! * **interruptions**: permit losses (holds, e-stops) during the attempt.
//!
//! ```
//! use microhand::hmi::score::{Attempt, TaskEnd};
//! let mut a = Attempt::new(TaskEnd::After { duration_ns: 2_000_000_000 });
//! a.on_engaged(1_000_000_000, [false, true]);
//! a.on_tips(1, 1_000_000_000, [None, Some([0.0, 0.0, 0.1])]);
//! a.on_tips(2, 1_001_000_000, [None, Some([0.003, 0.004, 0.1])]);
//! let s = a.tick(3_500_000_000).unwrap();
//! assert_eq!(s.completion_time_s, 2.0);
//! assert!((s.path_length_m[1] - 0.005).abs() < 1e-12);
//! ```

use microhand_types::sample::ARMS;
use serde::{Deserialize, Serialize};

/// When an attempt is over.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TaskEnd {
    /// A scripted task of this length from the first engagement.
    After {
        /// Task length, ns.
        duration_ns: u64,
    },
    /// When the master source ends (a replay file's last row: both arms invalid).
    SourceEnds,
    /// Only when the operator says so ([`Attempt::finish`]).
    Operator,
}

/// How an attempt ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EndedBy {
    /// The scripted task's time was up.
    TaskComplete,
    /// The master source ended.
    SourceEnded,
    /// The operator finished it.
    Operator,
}

/// Where an attempt is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Waiting for the first engagement.
    Waiting,
    /// Running.
    Running,
    /// Scored.
    Done,
}

/// The metrics of one attempt.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Score {
    /// Completion time, s.
    pub completion_time_s: f64,
    /// Path length of each tool tip (left, right), m.
    pub path_length_m: [f64; ARMS],
    /// Economy of motion: total travel of both tool tips, m.
    pub economy_of_motion_m: f64,
    /// Clutch presses per master (left, right).
    pub clutch_uses: [u32; ARMS],
    /// RMS tracking error per arm while engaged, mm (None: never engaged with feedback).
    pub tracking_rms_mm: [Option<f64>; ARMS],
    /// Worst tracking error per arm while engaged, mm.
    pub tracking_max_mm: [Option<f64>; ARMS],
    /// Permit losses during the attempt.
    pub interruptions: u32,
    /// Commanded-joint samples the console did not see (sequence gaps): the path lengths are
    /// chords over them.
    pub lost_samples: u64,
    /// How it ended.
    pub ended_by: EndedBy,
}

/// One attempt being scored.
#[derive(Debug, Clone)]
pub struct Attempt {
    end: TaskEnd,
    phase: Phase,
    start_ns: u64,
    path_m: [f64; ARMS],
    last_tip: [Option<[f64; 3]>; ARMS],
    last_seq: Option<u64>,
    lost: u64,
    clutch_prev: [Option<bool>; ARMS],
    clutch_uses: [u32; ARMS],
    track_sq: [f64; ARMS],
    track_n: [u64; ARMS],
    track_max: [f64; ARMS],
    permitted: Option<bool>,
    interruptions: u32,
    master_valid: bool,
    score: Option<Score>,
}

impl Attempt {
    /// A new attempt, waiting for the first engagement.
    pub fn new(end: TaskEnd) -> Self {
        Self {
            end,
            phase: Phase::Waiting,
            start_ns: 0,
            path_m: [0.0; ARMS],
            last_tip: [None; ARMS],
            last_seq: None,
            lost: 0,
            clutch_prev: [None; ARMS],
            clutch_uses: [0; ARMS],
            track_sq: [0.0; ARMS],
            track_n: [0; ARMS],
            track_max: [0.0; ARMS],
            permitted: None,
            interruptions: 0,
            master_valid: false,
            score: None,
        }
    }

    /// Where the attempt is.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// How it ends.
    pub fn task_end(&self) -> TaskEnd {
        self.end
    }

    /// Seconds since the start at `now_ns` (0 while waiting; the completion time once done).
    pub fn elapsed_s(&self, now_ns: u64) -> f64 {
        match (&self.phase, &self.score) {
            (Phase::Done, Some(s)) => s.completion_time_s,
            (Phase::Running, _) => now_ns.saturating_sub(self.start_ns) as f64 * 1e-9,
            _ => 0.0,
        }
    }

    /// The engagement flags of a target sample at `t_ns`: the first engagement starts it.
    pub fn on_engaged(&mut self, t_ns: u64, engaged: [bool; ARMS]) {
        if self.phase == Phase::Waiting && engaged.iter().any(|e| *e) {
            self.phase = Phase::Running;
            self.start_ns = t_ns;
        }
    }

    /// A master sample at `t_ns`: per arm, valid data and the clutch pedal.
    pub fn on_master(&mut self, t_ns: u64, valid: [bool; ARMS], clutch: [bool; ARMS]) {
        if self.phase != Phase::Running {
            self.clutch_prev = [None; ARMS];
            return;
        }
        for i in 0..ARMS {
            if valid[i] {
                if self.clutch_prev[i] == Some(false) && clutch[i] {
                    self.clutch_uses[i] += 1;
                }
                self.clutch_prev[i] = Some(clutch[i]);
            }
        }
        if valid.iter().any(|v| *v) {
            self.master_valid = true;
        } else if self.master_valid && self.end == TaskEnd::SourceEnds {
            self.complete(t_ns, EndedBy::SourceEnded);
        }
    }

    /// The tool-tip positions (m, slave base frame) of the commanded joints of sample `seq`
    /// (None = the arm's command is not valid).
    pub fn on_tips(&mut self, seq: u64, _t_ns: u64, tips: [Option<[f64; 3]>; ARMS]) {
        if self.phase != Phase::Running {
            self.last_tip = [None; ARMS];
            self.last_seq = None;
            return;
        }
        if let Some(last) = self.last_seq
            && seq > last + 1
        {
            self.lost += seq - last - 1;
        }
        self.last_seq = Some(seq);
        for i in 0..ARMS {
            if let (Some(a), Some(b)) = (self.last_tip[i], tips[i]) {
                let d =
                    ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2) + (b[2] - a[2]).powi(2)).sqrt();
                if d.is_finite() {
                    self.path_m[i] += d;
                }
            }
            self.last_tip[i] = tips[i];
        }
    }

    /// A tracking error of `arm` while engaged, m.
    pub fn on_tracking(&mut self, arm: usize, err_m: f64) {
        if self.phase != Phase::Running || arm >= ARMS || !err_m.is_finite() {
            return;
        }
        self.track_sq[arm] += err_m * err_m;
        self.track_n[arm] += 1;
        self.track_max[arm] = self.track_max[arm].max(err_m);
    }

    /// The watchdog's permit: each loss during the attempt is an interruption.
    pub fn on_permit(&mut self, permitted: bool) {
        if self.phase == Phase::Running && self.permitted == Some(true) && !permitted {
            self.interruptions += 1;
        }
        self.permitted = Some(permitted);
    }

    /// The clock: a scripted task ends when its time is up. Returns the score when it ends now.
    pub fn tick(&mut self, now_ns: u64) -> Option<Score> {
        if let (Phase::Running, TaskEnd::After { duration_ns }) = (self.phase, self.end) {
            let end = self.start_ns.saturating_add(duration_ns);
            if now_ns >= end {
                return self.complete(end, EndedBy::TaskComplete).cloned();
            }
        }
        None
    }

    /// The operator ends the attempt at `t_ns` (a waiting attempt has nothing to score).
    pub fn finish(&mut self, t_ns: u64) -> Option<Score> {
        if self.phase == Phase::Running {
            self.complete(t_ns, EndedBy::Operator).cloned()
        } else {
            self.score.clone()
        }
    }

    /// The score, once done.
    pub fn score(&self) -> Option<&Score> {
        self.score.as_ref()
    }

    /// The metrics so far (for the live display), ended at `now_ns`.
    pub fn partial(&self, now_ns: u64) -> Score {
        self.metrics(now_ns, EndedBy::Operator)
    }

    fn complete(&mut self, t_ns: u64, by: EndedBy) -> Option<&Score> {
        if self.phase == Phase::Running {
            self.score = Some(self.metrics(t_ns, by));
            self.phase = Phase::Done;
        }
        self.score.as_ref()
    }

    fn metrics(&self, t_ns: u64, by: EndedBy) -> Score {
        let mm = |i: usize, v: f64| (self.track_n[i] > 0).then_some(v * 1e3);
        Score {
            completion_time_s: if self.phase == Phase::Waiting {
                0.0
            } else {
                t_ns.saturating_sub(self.start_ns) as f64 * 1e-9
            },
            path_length_m: self.path_m,
            economy_of_motion_m: self.path_m.iter().sum(),
            clutch_uses: self.clutch_uses,
            tracking_rms_mm: [0, 1]
                .map(|i| mm(i, (self.track_sq[i] / self.track_n[i].max(1) as f64).sqrt())),
            tracking_max_mm: [0, 1].map(|i| mm(i, self.track_max[i])),
            interruptions: self.interruptions,
            lost_samples: self.lost,
            ended_by: by,
        }
    }
}

/// One line of the training history file (JSON Lines).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HistoryEntry {
    /// Wall-clock end time, UTC, ISO 8601.
    pub time_utc: String,
    /// Who trained.
    pub trainee: String,
    /// The task (`synthetic washer`, `replay FILE`, `attached`).
    pub task: String,
    /// The motion scale in force at the end.
    pub motion_scale: f64,
    /// The metrics.
    #[serde(flatten)]
    pub score: Score,
}

/// The history entries of a JSON Lines text (unparseable lines are skipped: a history file is
/// the trainee's record, never a reason to refuse a new attempt).
pub fn parse_history(text: &str) -> Vec<HistoryEntry> {
    text.lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// The best earlier attempt at the same task: shortest completion time among the complete ones.
pub fn best<'a>(history: &'a [HistoryEntry], task: &str) -> Option<&'a HistoryEntry> {
    history
        .iter()
        .filter(|h| h.task == task && h.score.ended_by != EndedBy::Operator)
        .min_by(|a, b| {
            a.score
                .completion_time_s
                .total_cmp(&b.score.completion_time_s)
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn nothing_counts_before_the_first_engagement() {
        let mut a = Attempt::new(TaskEnd::Operator);
        a.on_master(0, [true; 2], [false; 2]);
        a.on_master(1, [true; 2], [true; 2]);
        a.on_tips(1, 1, [Some([0.0; 3]); 2]);
        a.on_tips(2, 2, [Some([1.0, 0.0, 0.0]); 2]);
        a.on_tracking(0, 0.5);
        a.on_permit(true);
        a.on_permit(false);
        assert_eq!(a.phase(), Phase::Waiting);
        assert!(a.finish(10).is_none(), "nothing to score");
        let p = a.partial(10);
        assert_eq!((p.completion_time_s, p.economy_of_motion_m), (0.0, 0.0));
        assert_eq!(p.clutch_uses, [0, 0]);
    }

    #[test]
    fn a_scripted_attempt_is_scored_when_its_time_is_up() {
        let mut a = Attempt::new(TaskEnd::After {
            duration_ns: 1000 * MS,
        });
        a.on_engaged(100 * MS, [true, false]);
        assert_eq!(a.phase(), Phase::Running);
        a.on_permit(true);
        // A 3-4-5 step on the left tip, a unit square on the right (1 mm sides).
        a.on_tips(10, 100 * MS, [Some([0.0; 3]), Some([0.0; 3])]);
        a.on_tips(
            11,
            101 * MS,
            [Some([0.003, 0.004, 0.0]), Some([0.001, 0.0, 0.0])],
        );
        a.on_tips(
            14,
            104 * MS,
            [Some([0.003, 0.004, 0.0]), Some([0.001, 0.001, 0.0])],
        );
        a.on_tips(15, 105 * MS, [None, Some([0.0, 0.001, 0.0])]);
        a.on_tips(16, 106 * MS, [Some([1.0, 1.0, 1.0]), Some([0.0, 0.0, 0.0])]);
        // Clutch: released, pressed (1), released, pressed (2) on the right; the left is
        // pressed from its first sample (not a new press).
        for (t, c) in [(false, false), (false, true), (true, false), (true, true)]
            .iter()
            .enumerate()
        {
            a.on_master(200 * MS + t as u64, [true, true], [c.0 || t == 0, c.1]);
        }
        a.on_tracking(0, 0.001);
        a.on_tracking(0, 0.003);
        a.on_tracking(7, 1.0);
        a.on_tracking(1, f64::NAN);
        a.on_permit(false);
        a.on_permit(true);
        a.on_permit(false);
        assert!(a.tick(1099 * MS).is_none());
        let s = a.tick(1500 * MS).unwrap();
        assert_eq!(a.phase(), Phase::Done);
        assert_eq!(
            s.completion_time_s, 1.0,
            "ends at the task's end, not at the tick"
        );
        assert!(
            (s.path_length_m[0] - 0.005).abs() < 1e-12,
            "{:?}",
            s.path_length_m
        );
        assert!((s.path_length_m[1] - 0.004).abs() < 1e-12);
        assert!((s.economy_of_motion_m - 0.009).abs() < 1e-12);
        assert_eq!(s.clutch_uses, [1, 2]);
        assert_eq!(s.lost_samples, 2);
        let rms = ((1.0 + 9.0) / 2.0f64).sqrt();
        assert!((s.tracking_rms_mm[0].unwrap() - rms).abs() < 1e-9);
        assert!((s.tracking_max_mm[0].unwrap() - 3.0).abs() < 1e-9);
        assert_eq!(s.tracking_rms_mm[1], None);
        assert_eq!(s.interruptions, 2);
        assert_eq!(s.ended_by, EndedBy::TaskComplete);
        // Done: nothing changes any more.
        a.on_tips(17, 2000 * MS, [Some([9.0; 3]); 2]);
        assert_eq!(a.finish(3000 * MS).unwrap(), s);
        assert_eq!(a.elapsed_s(9000 * MS), 1.0);
    }

    #[test]
    fn a_replay_ends_with_its_source_and_the_operator_can_end_any_attempt() {
        let mut a = Attempt::new(TaskEnd::SourceEnds);
        a.on_master(0, [false; 2], [false; 2]);
        a.on_engaged(50 * MS, [false, true]);
        a.on_master(60 * MS, [false; 2], [false; 2]);
        assert_eq!(
            a.phase(),
            Phase::Running,
            "invalid before valid: not the end"
        );
        a.on_master(70 * MS, [true, true], [false; 2]);
        a.on_master(2050 * MS, [false, false], [false; 2]);
        let s = a.score().unwrap();
        assert_eq!(
            (s.ended_by, s.completion_time_s),
            (EndedBy::SourceEnded, 2.0)
        );
        let mut b = Attempt::new(TaskEnd::After {
            duration_ns: u64::MAX,
        });
        b.on_engaged(0, [true, true]);
        assert!((b.elapsed_s(500 * MS) - 0.5).abs() < 1e-12);
        assert!(b.tick(u64::MAX - 1).is_none(), "no overflow");
        let s = b.finish(750 * MS).unwrap();
        assert_eq!((s.ended_by, s.completion_time_s), (EndedBy::Operator, 0.75));
    }

    #[test]
    fn history_lines_round_trip_and_the_best_attempt_is_found() {
        let entry = |task: &str, t: f64, by: EndedBy| HistoryEntry {
            time_utc: "2026-01-01T00:00:00Z".into(),
            trainee: "ada".into(),
            task: task.into(),
            motion_scale: 0.5,
            score: Score {
                completion_time_s: t,
                path_length_m: [0.1, 0.2],
                economy_of_motion_m: 0.3,
                clutch_uses: [1, 2],
                tracking_rms_mm: [Some(0.1), None],
                tracking_max_mm: [Some(0.2), None],
                interruptions: 0,
                lost_samples: 0,
                ended_by: by,
            },
        };
        let h = [
            entry("synthetic washer", 19.0, EndedBy::TaskComplete),
            entry("synthetic washer", 12.0, EndedBy::Operator),
            entry("synthetic washer", 18.5, EndedBy::SourceEnded),
            entry("replay x", 3.0, EndedBy::SourceEnded),
        ];
        let text: String = h
            .iter()
            .map(|e| serde_json::to_string(e).unwrap() + "\n")
            .collect::<String>()
            + "not json\n";
        let back = parse_history(&text);
        assert_eq!(back, h.to_vec());
        let v: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
        assert_eq!(
            v["completion_time_s"], 19.0,
            "metrics at the top level of a line"
        );
        assert_eq!(
            best(&back, "synthetic washer")
                .unwrap()
                .score
                .completion_time_s,
            18.5
        );
        assert!(best(&back, "circle").is_none());
    }
}
