//! The console's keys and what each one sends. Pure: a key and the model in, an [`Action`]
//! and, for a command, its kind and value out. Every command key becomes a `UserCommand` on
//! the command topic, exactly as `microhand cmd` sends it, so the watchdog's priority rules
//! decide; the console never second-guesses them (a scale beyond the range is sent and the
//! refusal shown).
//!
//! The e-stop (space bar, `e`, `E`) works on every page, in every state, and is never behind a
//! dialog: there are no dialogs.
//!
//! ```
//! use microhand::hmi::keys::{action, Action};
//! use ratatui::crossterm::event::{KeyCode, KeyModifiers};
//! assert_eq!(action(KeyCode::Char(' '), KeyModifiers::NONE), Some(Action::Estop));
//! ```

use super::model::Model;
use microhand_types::config::OrientationMode;
use microhand_types::sample::{command, mode, orientation};
use ratatui::crossterm::event::{KeyCode, KeyModifiers};

/// Step of the motion scale keys.
pub const SCALE_STEP: f64 = 0.05;
/// Step of the grip amplitude keys.
pub const GRIP_STEP: f64 = 0.1;
/// Step of the tremor cutoff keys, Hz.
pub const TREMOR_STEP_HZ: f64 = 1.0;

/// The console's pages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Page {
    /// Processes, watchdog, both arms, latency, recent events.
    Overview,
    /// Drives and buses.
    Drives,
    /// Run-time parameters with their ranges and the stability verdict.
    Parameters,
    /// Training task and score.
    Training,
    /// The whole event log.
    Log,
}

impl Page {
    /// Every page, in tab order.
    pub const ALL: [Self; 5] = [
        Self::Overview,
        Self::Drives,
        Self::Parameters,
        Self::Training,
        Self::Log,
    ];

    /// The tab title.
    pub fn title(self) -> &'static str {
        match self {
            Self::Overview => "1 Overview",
            Self::Drives => "2 Drives",
            Self::Parameters => "3 Parameters",
            Self::Training => "4 Training",
            Self::Log => "5 Log",
        }
    }

    fn index(self) -> usize {
        Self::ALL.iter().position(|p| *p == self).unwrap_or(0)
    }

    /// The next page (wrapping).
    pub fn next(self) -> Self {
        Self::ALL[(self.index() + 1) % Self::ALL.len()]
    }

    /// The previous page (wrapping).
    pub fn prev(self) -> Self {
        Self::ALL[(self.index() + Self::ALL.len() - 1) % Self::ALL.len()]
    }
}

/// What a key does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Emergency stop.
    Estop,
    /// Reset a latched e-stop.
    Reset,
    /// Toggle this console's clutch.
    Clutch,
    /// Motion scale one step up.
    ScaleUp,
    /// Motion scale one step down.
    ScaleDown,
    /// Mode hold.
    Hold,
    /// Mode teleop.
    Teleop,
    /// Mode camera: the instruments hold, the hands move the endoscope (`t` ends it).
    Camera,
    /// Toggle the orientation mode (absolute / relative).
    Orientation,
    /// Grip amplitude one step up.
    GripUp,
    /// Grip amplitude one step down.
    GripDown,
    /// Tremor cutoff one step up.
    TremorUp,
    /// Tremor cutoff one step down.
    TremorDown,
    /// Tremor filter off, or back on at the configured cutoff.
    TremorToggle,
    /// Show a page.
    Page(Page),
    /// Next page.
    NextPage,
    /// Previous page.
    PrevPage,
    /// Scroll the log towards older events.
    ScrollUp(usize),
    /// Scroll the log towards newer events.
    ScrollDown(usize),
    /// Follow the newest events again.
    ScrollEnd,
    /// Arm a new training attempt.
    StartAttempt,
    /// Finish the training attempt now.
    FinishAttempt,
    /// Quit the console (the pipeline runs on).
    Quit,
}

/// The action of a key, if any.
pub fn action(code: KeyCode, mods: KeyModifiers) -> Option<Action> {
    if mods.contains(KeyModifiers::CONTROL) {
        return match code {
            KeyCode::Char('c') | KeyCode::Char('q') => Some(Action::Quit),
            _ => None,
        };
    }
    Some(match code {
        KeyCode::Char(' ') | KeyCode::Char('e') | KeyCode::Char('E') => Action::Estop,
        KeyCode::Char('r') => Action::Reset,
        KeyCode::Char('c') => Action::Clutch,
        KeyCode::Char('+') | KeyCode::Char('=') => Action::ScaleUp,
        KeyCode::Char('-') | KeyCode::Char('_') => Action::ScaleDown,
        KeyCode::Char('h') => Action::Hold,
        KeyCode::Char('t') => Action::Teleop,
        KeyCode::Char('v') => Action::Camera,
        KeyCode::Char('o') => Action::Orientation,
        KeyCode::Char('G') => Action::GripUp,
        KeyCode::Char('g') => Action::GripDown,
        KeyCode::Char(']') => Action::TremorUp,
        KeyCode::Char('[') => Action::TremorDown,
        KeyCode::Char('\\') => Action::TremorToggle,
        KeyCode::Char('1') => Action::Page(Page::Overview),
        KeyCode::Char('2') => Action::Page(Page::Drives),
        KeyCode::Char('3') => Action::Page(Page::Parameters),
        KeyCode::Char('4') => Action::Page(Page::Training),
        KeyCode::Char('5') => Action::Page(Page::Log),
        KeyCode::Tab => Action::NextPage,
        KeyCode::BackTab => Action::PrevPage,
        KeyCode::Up => Action::ScrollUp(1),
        KeyCode::Down => Action::ScrollDown(1),
        KeyCode::PageUp => Action::ScrollUp(10),
        KeyCode::PageDown => Action::ScrollDown(10),
        KeyCode::End => Action::ScrollEnd,
        KeyCode::Char('s') => Action::StartAttempt,
        KeyCode::Char('x') => Action::FinishAttempt,
        KeyCode::Char('q') => Action::Quit,
        _ => return None,
    })
}

fn round(v: f64, step: f64) -> f64 {
    // On the step grid, printed without binary noise.
    ((v / step).round() * step * 1e6).round() / 1e6
}

/// The command an action sends, as `(kind, value)`, from the model's current values.
pub fn command_for(a: Action, m: &Model) -> Option<(u32, f64)> {
    let own = m.own();
    Some(match a {
        Action::Estop => (command::ESTOP, 0.0),
        Action::Reset => (command::RESET, 0.0),
        Action::Clutch => {
            let on = m
                .pending_value(command::CLUTCH)
                .map_or(own.clutch == Some(true), |v| v == 1.0);
            (command::CLUTCH, if on { 0.0 } else { 1.0 })
        }
        Action::ScaleUp | Action::ScaleDown => {
            // From this console's newest request (sent or accepted), else the scale in force.
            let base = m
                .pending_value(command::SCALE)
                .or(own.scale)
                .unwrap_or_else(|| m.motion_scale());
            let base = round(base, SCALE_STEP);
            let d = if a == Action::ScaleUp {
                SCALE_STEP
            } else {
                -SCALE_STEP
            };
            (command::SCALE, round(base + d, SCALE_STEP))
        }
        Action::Hold => (command::MODE, f64::from(mode::HOLD)),
        Action::Teleop => (command::MODE, f64::from(mode::TELEOP)),
        Action::Camera => (command::MODE, f64::from(mode::CAMERA)),
        Action::Orientation => (
            command::ORIENTATION,
            f64::from(match m.orientation_mode() {
                OrientationMode::Absolute => orientation::RELATIVE,
                OrientationMode::Relative => orientation::ABSOLUTE,
            }),
        ),
        Action::GripUp | Action::GripDown => {
            let d = if a == Action::GripUp {
                GRIP_STEP
            } else {
                -GRIP_STEP
            };
            let base = m
                .pending_value(command::GRIP_AMPLITUDE)
                .unwrap_or_else(|| m.grip_amplitude());
            (
                command::GRIP_AMPLITUDE,
                round(round(base, GRIP_STEP) + d, GRIP_STEP),
            )
        }
        Action::TremorUp | Action::TremorDown => {
            let now = m
                .pending_value(command::TREMOR_CUTOFF)
                .unwrap_or_else(|| m.tremor_cutoff_hz());
            let range = m.cfg.teleop.tremor_filter_cutoff_range_hz;
            let v = match (a == Action::TremorUp, now == 0.0) {
                // Off: up switches it on at the lowest cutoff; down stays off (sent: a no-op).
                (true, true) => range[0],
                (false, true) => 0.0,
                (true, false) => round(now + TREMOR_STEP_HZ, TREMOR_STEP_HZ),
                (false, false) => round(now - TREMOR_STEP_HZ, TREMOR_STEP_HZ),
            };
            (command::TREMOR_CUTOFF, v)
        }
        Action::TremorToggle => {
            let now = m.tremor_cutoff_hz();
            let configured = m.cfg.teleop.tremor_filter_cutoff_hz;
            let range = m.cfg.teleop.tremor_filter_cutoff_range_hz;
            let on = if configured > 0.0 {
                configured
            } else {
                range[0]
            };
            (command::TREMOR_CUTOFF, if now > 0.0 { 0.0 } else { on })
        }
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;
    use microhand_types::sample::{CommandAck, SafetySample, UserCommand, param};

    #[test]
    fn the_estop_has_three_keys_and_no_modifier_hides_it() {
        for k in [' ', 'e', 'E'] {
            assert_eq!(
                action(KeyCode::Char(k), KeyModifiers::NONE),
                Some(Action::Estop)
            );
            assert_eq!(
                action(KeyCode::Char(k), KeyModifiers::SHIFT),
                Some(Action::Estop)
            );
        }
        assert_eq!(
            action(KeyCode::Char('c'), KeyModifiers::CONTROL),
            Some(Action::Quit)
        );
        assert_eq!(action(KeyCode::Char('z'), KeyModifiers::NONE), None);
        assert_eq!(
            action(KeyCode::Char('v'), KeyModifiers::NONE),
            Some(Action::Camera)
        );
        assert_eq!(Page::Log.next(), Page::Overview);
        assert_eq!(Page::Overview.prev(), Page::Log);
    }

    #[test]
    fn command_values_follow_the_model() {
        let cfg = Config::default_description().unwrap();
        let mut m = Model::new(&cfg, 5).unwrap();
        assert_eq!(command_for(Action::Estop, &m), Some((command::ESTOP, 0.0)));
        assert_eq!(
            command_for(Action::Clutch, &m),
            Some((command::CLUTCH, 1.0))
        );
        // Default Kp 0.5: one step up and down.
        assert_eq!(
            command_for(Action::ScaleUp, &m),
            Some((command::SCALE, 0.55))
        );
        assert_eq!(
            command_for(Action::ScaleDown, &m),
            Some((command::SCALE, 0.45))
        );
        // After our own accepted request of 0.3 the steps start there.
        m.on_ack(
            &CommandAck {
                source: 5,
                kind: command::SCALE,
                value: 0.3,
                accepted: 1,
                ..CommandAck::default()
            },
            0,
        );
        assert_eq!(
            command_for(Action::ScaleUp, &m),
            Some((command::SCALE, 0.35))
        );
        // Presses faster than the acknowledgements add up.
        let sent = |kind, value, seq| UserCommand {
            seq,
            t_ns: 0,
            value,
            kind,
            source: 5,
        };
        m.on_sent(&sent(command::SCALE, 0.35, 1), 0);
        assert_eq!(
            command_for(Action::ScaleUp, &m),
            Some((command::SCALE, 0.4))
        );
        m.on_ack(
            &CommandAck {
                seq: 1,
                source: 5,
                kind: command::SCALE,
                value: 0.35,
                accepted: 1,
                ..CommandAck::default()
            },
            0,
        );
        assert!(m.pending.is_empty());
        m.on_ack(
            &CommandAck {
                source: 5,
                kind: command::CLUTCH,
                value: 1.0,
                accepted: 1,
                ..CommandAck::default()
            },
            0,
        );
        assert_eq!(
            command_for(Action::Clutch, &m),
            Some((command::CLUTCH, 0.0))
        );
        assert_eq!(
            command_for(Action::Orientation, &m),
            Some((command::ORIENTATION, f64::from(orientation::ABSOLUTE)))
        );
        assert_eq!(
            command_for(Action::GripUp, &m),
            Some((command::GRIP_AMPLITUDE, 1.1))
        );
        assert_eq!(
            command_for(Action::TremorDown, &m),
            Some((command::TREMOR_CUTOFF, 7.0))
        );
        assert_eq!(
            command_for(Action::TremorToggle, &m),
            Some((command::TREMOR_CUTOFF, 0.0))
        );
        // The filter switched off by an operator: up starts at the range's lowest cutoff.
        let s = SafetySample {
            params: param::TREMOR_CUTOFF,
            tremor_cutoff_hz: 0.0,
            ..SafetySample::default()
        };
        m.on_safety(&s, 0, 0);
        assert_eq!(
            command_for(Action::TremorUp, &m),
            Some((
                command::TREMOR_CUTOFF,
                cfg.teleop.tremor_filter_cutoff_range_hz[0]
            ))
        );
        assert_eq!(
            command_for(Action::TremorToggle, &m),
            Some((command::TREMOR_CUTOFF, 8.0))
        );
        assert_eq!(command_for(Action::NextPage, &m), None);
    }
}
