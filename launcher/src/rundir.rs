//! The run directory: the robot's black box. `microhand up` makes one directory per run, never
//! reused, and everything a person asks about the run afterwards is in it:
//!
//! ```text
//! <base>/<prefix>-<UTC start>/      e.g. runs/microhand-20261215T203301Z/ (-2, -3: same second)
//!   config.toml                     the effective configuration (file, --set and --prefix applied)
//!   run.json                        version, git describe, command line, start, host check
//!   events.jsonl                    one JSON line per safety-relevant event, every process
//!   can.log                         every CAN frame (candump -L), appended by each egress
//!   logs/<process>.<n>.log          each process's log, n-th incarnation, plain text
//!   latency/<role>[.<n>].hist.json  histograms, checkpointed every 10 s (+ .hgrm)
//! <base>/latest -> <prefix>-<UTC start>
//! ```
//!
//! The base is `--run-base`, else `$XDG_STATE_HOME/microhand/runs` (the XDG place for data that
//! outlives a session: a black box should survive a reboot), else `/tmp/microhand/runs` (a host
//! without XDG_STATE_HOME; labs should give `--run-base`). `latest` is replaced atomically (a
//! new symlink renamed over it), so a reader never sees it missing. `--run-dir` still forces a
//! path, refused if it exists and is not empty (a run never mixes with another's files).
//!
//! ```
//! use microhand::rundir::{utc_stamp, dir_name};
//! // 2026-12-15 20:33:01 UTC
//! assert_eq!(utc_stamp(1_797_366_781), "20261215T203301Z");
//! assert_eq!(dir_name("lab", 1_797_366_781, 1), "lab-20261215T203301Z");
//! assert_eq!(dir_name("lab", 1_797_366_781, 2), "lab-20261215T203301Z-2");
//! ```

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// File name of the run's facts.
pub const RUN_JSON: &str = "run.json";
/// The effective configuration.
pub const CONFIG_FILE: &str = "config.toml";
/// The CAN log, unless `--can-log` names another file.
pub const CAN_LOG: &str = "can.log";
/// The processes' logs.
pub const LOGS_DIR: &str = "logs";
/// The latency histograms.
pub const LATENCY_DIR: &str = "latency";
/// The link to the newest run in the base.
pub const LATEST: &str = "latest";
/// Format tag of [`RunInfo`].
pub const RUN_FORMAT: &str = "microhand-run-v1";

/// The git description of the source this binary was built from (`git describe --always
/// --dirty` at build time), if it was built from a git checkout.
pub const GIT_DESCRIBE: Option<&str> = option_env!("MICROHAND_GIT_DESCRIBE");

/// `run.json`: what the run was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunInfo {
    /// [`RUN_FORMAT`].
    pub format: String,
    /// Version of the program.
    pub version: String,
    /// `git describe` at build time.
    pub git: Option<String>,
    /// The launcher's command line.
    pub command_line: Vec<String>,
    /// Start, UTC (`20261215T203301Z`).
    pub start_utc: String,
    /// Start, ns since the epoch (the clock of the event log and the CAN log).
    pub start_unix_ns: u64,
    /// Service prefix.
    pub prefix: String,
    /// Transport.
    pub transport: String,
    /// The CAN log (absolute, or relative to the run directory).
    pub can_log: String,
    /// The host check at start (`microhand doctor`'s summary), None when skipped.
    pub host_check: Option<HostCheck>,
    /// Host name.
    pub hostname: String,
    /// The launcher's pid.
    pub launcher_pid: u32,
}

/// The host check's verdict at start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostCheck {
    /// This configuration can run on this host.
    pub can_run: bool,
    /// The summary paragraph.
    pub summary: String,
}

/// `YYYYMMDDTHHMMSSZ` of `unix_s` seconds since the epoch.
pub fn utc_stamp(unix_s: i64) -> String {
    match time::OffsetDateTime::from_unix_timestamp(unix_s) {
        Ok(t) => format!(
            "{:04}{:02}{:02}T{:02}{:02}{:02}Z",
            t.year(),
            u8::from(t.month()),
            t.day(),
            t.hour(),
            t.minute(),
            t.second()
        ),
        Err(_) => format!("{unix_s}s"),
    }
}

/// The directory name of the `n`-th run of `prefix` started in second `unix_s` (n = 1 first).
pub fn dir_name(prefix: &str, unix_s: i64, n: u32) -> String {
    if n <= 1 {
        format!("{prefix}-{}", utc_stamp(unix_s))
    } else {
        format!("{prefix}-{}-{n}", utc_stamp(unix_s))
    }
}

/// The default base (module docs).
pub fn default_base() -> PathBuf {
    match std::env::var_os("XDG_STATE_HOME").filter(|v| !v.is_empty()) {
        Some(s) => PathBuf::from(s).join("microhand").join("runs"),
        None => PathBuf::from("/tmp/microhand/runs"),
    }
}

/// Makes a new directory `<base>/<prefix>-<stamp>[-n]` (never an existing one: `create_dir`
/// fails on an existing name, and the next suffix is tried) and points `latest` at it.
pub fn create(base: &Path, prefix: &str, unix_s: i64) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(base).with_context(|| format!("run base {}", base.display()))?;
    for n in 1..=1000 {
        let name = dir_name(prefix, unix_s, n);
        let dir = base.join(&name);
        match std::fs::create_dir(&dir) {
            Ok(()) => {
                point_latest(base, &name)?;
                return Ok(dir);
            }
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e).with_context(|| format!("run dir {}", dir.display())),
        }
    }
    bail!(
        "more than 1000 runs of prefix {prefix} in one second under {}",
        base.display()
    )
}

/// Replaces `<base>/latest` by a link to `name` atomically (a new link renamed over it).
pub fn point_latest(base: &Path, name: &str) -> anyhow::Result<()> {
    let tmp = base.join(format!(".{LATEST}.{}", std::process::id()));
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(name, &tmp).with_context(|| format!("link {}", tmp.display()))?;
    std::fs::rename(&tmp, base.join(LATEST))
        .with_context(|| format!("{} in {}", LATEST, base.display()))
}

/// `--run-dir`: the forced directory, created; refused if it exists and is not empty.
pub fn force(dir: &Path) -> anyhow::Result<PathBuf> {
    if dir.exists() {
        let mut entries = std::fs::read_dir(dir)
            .with_context(|| format!("--run-dir {} is not a readable directory", dir.display()))?;
        if entries.next().is_some() {
            bail!(
                "--run-dir {} exists and is not empty: a run never reuses another's directory \
                 (give a new one, or --run-base for one made per run)",
                dir.display()
            );
        }
    }
    std::fs::create_dir_all(dir).with_context(|| format!("--run-dir {}", dir.display()))?;
    Ok(dir.to_path_buf())
}

/// Makes the run's subdirectories and writes its config and `run.json`.
pub fn populate(dir: &Path, config_toml: &str, info: &RunInfo) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir.join(LOGS_DIR))?;
    std::fs::create_dir_all(dir.join(LATENCY_DIR))?;
    std::fs::write(dir.join(CONFIG_FILE), config_toml)?;
    std::fs::write(dir.join(RUN_JSON), serde_json::to_vec_pretty(info)?)?;
    Ok(())
}

/// The host name (`/proc/sys/kernel/hostname`; `?` when unreadable).
pub fn hostname() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "?".into())
}

/// The log file of `process`'s `incarnation`.
pub fn log_path(dir: &Path, process: &str, incarnation: u32) -> PathBuf {
    dir.join(LOGS_DIR)
        .join(format!("{process}.{incarnation}.log"))
}

/// `line` without ANSI escape sequences (CSI `ESC [ ... final` and two-byte `ESC x`): the
/// files are plain text even if a process coloured its output.
pub fn strip_ansi(line: &str) -> std::borrow::Cow<'_, str> {
    if !line.contains('\u{1b}') {
        return std::borrow::Cow::Borrowed(line);
    }
    let mut out = String::with_capacity(line.len());
    let mut it = line.chars().peekable();
    while let Some(c) = it.next() {
        if c != '\u{1b}' {
            out.push(c);
            continue;
        }
        // CSI: parameters and intermediates, then one final byte in 0x40..=0x7E; any other
        // escape is two characters.
        if it.next() == Some('[') {
            for d in it.by_ref() {
                if ('\u{40}'..='\u{7e}').contains(&d) {
                    break;
                }
            }
        }
    }
    std::borrow::Cow::Owned(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("microhand-rundir-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn stamps_are_utc() {
        assert_eq!(utc_stamp(0), "19700101T000000Z");
        assert_eq!(utc_stamp(951_825_599), "20000229T115959Z");
    }

    #[test]
    fn runs_in_the_same_second_get_suffixes_and_latest_follows() {
        let base = tmp("same");
        let a = create(&base, "p", 1_797_366_781).unwrap();
        let b = create(&base, "p", 1_797_366_781).unwrap();
        let c = create(&base, "p", 1_797_366_782).unwrap();
        assert_eq!(a.file_name().unwrap(), "p-20261215T203301Z");
        assert_eq!(b.file_name().unwrap(), "p-20261215T203301Z-2");
        assert_eq!(c.file_name().unwrap(), "p-20261215T203302Z");
        let latest = std::fs::read_link(base.join(LATEST)).unwrap();
        assert_eq!(latest, PathBuf::from("p-20261215T203302Z"));
        assert_eq!(
            std::fs::canonicalize(base.join(LATEST)).unwrap(),
            std::fs::canonicalize(&c).unwrap()
        );
        let _ = std::fs::remove_dir_all(&base);
    }

    #[test]
    fn a_forced_dir_must_be_new_or_empty() {
        let d = tmp("forced");
        force(&d).unwrap();
        force(&d).unwrap();
        std::fs::write(d.join("x"), "y").unwrap();
        let e = force(&d).unwrap_err().to_string();
        assert!(e.contains("not empty"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn colour_codes_are_stripped() {
        assert_eq!(
            strip_ansi("\u{1b}[2m2026\u{1b}[0m \u{1b}[33m WARN\u{1b}[0m hold"),
            "2026  WARN hold"
        );
        assert_eq!(strip_ansi("plain"), "plain");
    }
}
