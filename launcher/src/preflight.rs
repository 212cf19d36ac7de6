//! Every check that can be made before a process starts, made by `microhand config check` and by
//! `microhand up` before the first process is spawned: the configuration's values (its own
//! validation), the master source (the script is known, the replay file parses), the CAN bus
//! load, the run's arguments (`--duration` finite and positive, `--can-log` writable), and no
//! other pipeline running on the same service prefix. Each refusal is one line naming what is
//! wrong, with no backtrace; nothing has started.
//!
//! ```
//! use microhand::preflight::{check_duration, PreflightError};
//! assert!(check_duration(Some(4.0)).is_ok());
//! assert!(matches!(check_duration(Some(f64::NAN)), Err(PreflightError::Duration(_))));
//! assert!(check_duration(Some(1e300)).is_err());
//! ```

use microhand_types::config::Config;
use std::path::{Path, PathBuf};

/// Longest `--duration`, s (about 11.6 days; without `--duration` the pipeline runs until
/// stopped).
pub const MAX_DURATION_S: f64 = 1_000_000.0;

/// Why a run cannot start. Reaction for all: nothing is started, the launcher exits with the
/// message.
#[derive(Debug, thiserror::Error)]
pub enum PreflightError {
    /// The master source cannot be built (unknown script, replay file unreadable or malformed).
    #[error("master source: {0}")]
    Source(microhand_master::service::MasterServiceError),
    /// The CAN layout exceeds its bus-load budget.
    #[error(transparent)]
    BusLoad(#[from] microhand_can::busload::BusLoadError),
    /// `--duration` is not a finite number of seconds in (0, [`MAX_DURATION_S`]].
    #[error(
        "--duration {0:?}: must be a finite number of seconds above 0 and at most {MAX_DURATION_S}"
    )]
    Duration(f64),
    /// `--can-log` cannot be written.
    #[error("--can-log {}: {detail}", path.display())]
    CanLog {
        /// The path.
        path: PathBuf,
        /// Why.
        detail: String,
    },
    /// Another pipeline's process is alive on the same service prefix.
    #[error(
        "a pipeline with prefix {prefix:?} is already running, pid {pid} ({what}); stop it or choose another --prefix"
    )]
    AlreadyRunning {
        /// The prefix.
        prefix: String,
        /// The launcher's process id when known, else the process found.
        pid: u32,
        /// Which process that is.
        what: String,
    },
}

/// The checks of a configuration (`config check`, and `up` before anything starts). Returns the
/// bus-load lines to report.
pub fn check_config(cfg: &Config) -> Result<Vec<microhand_can::busload::BusLoad>, PreflightError> {
    microhand_master::service::MasterService::new(cfg).map_err(PreflightError::Source)?;
    Ok(microhand_can::busload::check(cfg)?)
}

/// `--duration`: None (until stopped), or finite, above 0, at most [`MAX_DURATION_S`].
pub fn check_duration(d: Option<f64>) -> Result<(), PreflightError> {
    match d {
        Some(s) if !(s.is_finite() && s > 0.0 && s <= MAX_DURATION_S) => {
            Err(PreflightError::Duration(s))
        }
        _ => Ok(()),
    }
}

/// `--can-log`: its directory exists and the file can be opened for writing (an existing file
/// is left as it is; one created by the check is removed again).
pub fn check_can_log(path: Option<&Path>) -> Result<(), PreflightError> {
    let Some(p) = path else {
        return Ok(());
    };
    let bad = |detail: String| PreflightError::CanLog {
        path: p.to_path_buf(),
        detail,
    };
    if p.is_dir() {
        return Err(bad("is a directory".into()));
    }
    let existed = p.exists();
    std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(p)
        .map_err(|e| bad(e.to_string()))?;
    if !existed {
        let _ = std::fs::remove_file(p);
    }
    Ok(())
}

/// No process of a pipeline is alive on `prefix` (iceoryx2's node list).
pub fn check_prefix_free(prefix: &str) -> Result<(), PreflightError> {
    let mut nodes = microhand_types::ipc::alive_nodes(prefix);
    nodes.sort();
    let Some((name, pid)) = nodes.into_iter().next() else {
        return Ok(());
    };
    let role = name
        .strip_prefix(&format!("{prefix}."))
        .unwrap_or(&name)
        .to_string();
    let (pid, what) = match parent_pid(pid).filter(|p| *p > 1) {
        Some(parent) => (parent, format!("its launcher; its {role} is pid {pid}")),
        None => (pid, format!("its {role}")),
    };
    Err(PreflightError::AlreadyRunning {
        prefix: prefix.to_string(),
        pid,
        what,
    })
}

/// The parent of `pid` (`/proc/<pid>/stat` field 4, counted after the last `)`).
fn parent_pid(pid: u32) -> Option<u32> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &text[text.rfind(')')? + 1..];
    rest.split_whitespace().nth(1)?.parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_and_log_paths() {
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY, 1e300] {
            assert!(check_duration(Some(bad)).is_err(), "{bad}");
        }
        check_duration(None).unwrap();
        check_duration(Some(0.5)).unwrap();
        let dir = std::env::temp_dir().join(format!("mh-preflight-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let e = check_can_log(Some(&dir.join("missing/can.log"))).unwrap_err();
        assert!(e.to_string().starts_with("--can-log "), "{e}");
        assert!(check_can_log(Some(&dir)).is_err());
        let ok = dir.join("can.log");
        check_can_log(Some(&ok)).unwrap();
        assert!(!ok.exists(), "the check leaves no file behind");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_unused_prefix_is_free() {
        check_prefix_free(&format!("nobody{}", std::process::id())).unwrap();
    }
}
