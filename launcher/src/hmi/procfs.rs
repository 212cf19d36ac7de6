//! `/proc/<pid>/stat`: a process's scheduler state and CPU time, to tell a frozen (SIGSTOP)
//! process from a live one and to show each process's CPU use.
//!
//! The file is `pid (comm) state ppid ...`; `comm` may itself contain spaces and parentheses,
//! so the fields are counted from the *last* `)`. Field 3 is the state (`R` running, `S`
//! sleeping, `D` disk wait, `T` stopped by a signal, `t` stopped by a tracer, `Z` zombie, `X`
//! dead, `I` idle), fields 14 and 15 the user and system CPU time in clock ticks (proc(5)).
//!
//! ```
//! use microhand::hmi::procfs::{parse_stat, RunState};
//! let s = parse_stat("4242 (microhand-tele op) T 1 1 1 0 -1 0 0 0 0 0 150 50 0 0 20 0 3").unwrap();
//! assert_eq!(s.state, RunState::Stopped);
//! assert_eq!(s.cpu_ticks, 200);
//! ```

/// What the kernel says a process is doing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunState {
    /// Running, sleeping, in disk wait or idle: scheduled normally.
    Running,
    /// Stopped by a signal (SIGSTOP, SIGTSTP) or a tracer: it does nothing until SIGCONT.
    Stopped,
    /// Exited, not yet reaped (zombie) or dead.
    Exited,
}

/// One reading of `/proc/<pid>/stat`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProcStat {
    /// Scheduler state.
    pub state: RunState,
    /// The state letter as the kernel wrote it.
    pub letter: char,
    /// User + system CPU time, clock ticks (`sysconf(_SC_CLK_TCK)` per second).
    pub cpu_ticks: u64,
}

/// A stat line that is not what proc(5) describes.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProcError {
    /// No `)` closing the command name, or too few fields after it. Reaction: the process's CPU
    /// and run state are shown as unknown ("?"); nothing else depends on them.
    #[error("malformed /proc stat line: {0}")]
    Malformed(&'static str),
}

/// Parses one `/proc/<pid>/stat` line.
pub fn parse_stat(line: &str) -> Result<ProcStat, ProcError> {
    let close = line
        .rfind(')')
        .ok_or(ProcError::Malformed("no ')' after the command name"))?;
    let mut f = line[close + 1..].split_ascii_whitespace();
    let letter = f
        .next()
        .and_then(|s| s.chars().next())
        .ok_or(ProcError::Malformed("no state field"))?;
    // After the state: ppid pgrp session tty_nr tpgid flags minflt cminflt majflt cmajflt
    // (fields 4..13), then utime stime (14, 15).
    let mut rest = f.skip(10);
    let mut tick = || -> Result<u64, ProcError> {
        rest.next()
            .ok_or(ProcError::Malformed("too few fields"))?
            .parse::<u64>()
            .map_err(|_| ProcError::Malformed("utime/stime not a number"))
    };
    let utime = tick()?;
    let stime = tick()?;
    let state = match letter {
        'T' | 't' => RunState::Stopped,
        'Z' | 'X' | 'x' => RunState::Exited,
        _ => RunState::Running,
    };
    Ok(ProcStat {
        state,
        letter,
        cpu_ticks: utime.saturating_add(stime),
    })
}

/// Reads `/proc/<pid>/stat`: `None` when the process does not exist (any more) or the line
/// cannot be parsed.
pub fn read(pid: u32) -> Option<ProcStat> {
    if pid == 0 {
        return None;
    }
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    parse_stat(&text).ok()
}

/// Clock ticks per second of the CPU times in `/proc` (`sysconf(_SC_CLK_TCK)`, 100 on Linux).
pub fn clock_ticks_per_s() -> f64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 { t as f64 } else { 100.0 }
}

/// CPU use between two readings `dt_s` apart, percent of one CPU (`None` without an interval or
/// when the counter went backwards: another process reused the pid).
pub fn cpu_percent(before: u64, after: u64, dt_s: f64, ticks_per_s: f64) -> Option<f64> {
    let positive = |x: f64| x.is_finite() && x > 0.0;
    if !positive(dt_s) || after < before || !positive(ticks_per_s) {
        return None;
    }
    Some((after - before) as f64 / ticks_per_s / dt_s * 100.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn states_and_times_are_read_after_the_last_parenthesis() {
        let s = parse_stat("17 (a) b) (c) S 1 17 17 0 -1 4194560 100 0 0 0 7 3 0 0 20 0 1 0 5 0 0")
            .unwrap();
        assert_eq!(
            (s.state, s.letter, s.cpu_ticks),
            (RunState::Running, 'S', 10)
        );
        for (c, want) in [
            ('R', RunState::Running),
            ('D', RunState::Running),
            ('I', RunState::Running),
            ('T', RunState::Stopped),
            ('t', RunState::Stopped),
            ('Z', RunState::Exited),
            ('X', RunState::Exited),
        ] {
            let line = format!("1 (x) {c} 0 0 0 0 0 0 0 0 0 0 1 1");
            assert_eq!(parse_stat(&line).unwrap().state, want, "{c}");
        }
    }

    #[test]
    fn malformed_lines_are_errors_not_panics() {
        for bad in [
            "",
            "12 noparen S 1",
            "12 (x)",
            "12 (x) S 1 2 3",
            "12 (x) S 1 1 1 0 -1 0 0 0 0 0 a b",
        ] {
            assert!(parse_stat(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn this_process_is_running_and_uses_cpu_time() {
        let s = read(std::process::id()).unwrap();
        assert_eq!(s.state, RunState::Running);
        assert!(read(0).is_none());
        assert_eq!(cpu_percent(100, 150, 1.0, 100.0), Some(50.0));
        assert_eq!(cpu_percent(150, 100, 1.0, 100.0), None);
        assert_eq!(cpu_percent(1, 2, 0.0, 100.0), None);
    }
}
