//! Test harness for MicroHand's integration tests, in the manner of ripgrep's `tests/util.rs`:
//! each test gets its own directory and its own iceoryx2 service prefix (so tests never see each
//! other's shared memory), children run with a timeout (a test can never hang), and on failure
//! every child's command line, status, stdout and stderr are printed.
//!
//! ```no_run
//! let t = microhand_testkit::TestEnv::new("example");
//! assert!(t.prefix.starts_with("t"));
//! ```

// A test harness reports failures by panicking, with the dump the test reader needs.
#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

static COUNTER: AtomicUsize = AtomicUsize::new(0);

/// A test's private directory and service prefix.
pub struct TestEnv {
    /// The directory (removed when the test passes).
    pub dir: PathBuf,
    /// The iceoryx2 service prefix.
    pub prefix: String,
}

impl TestEnv {
    /// A new environment named after the test.
    pub fn new(name: &str) -> Self {
        let n = COUNTER.fetch_add(1, Ordering::SeqCst);
        let clean: String = name
            .chars()
            .filter(|c| c.is_ascii_alphanumeric())
            .take(20)
            .collect();
        let prefix = format!("t{}x{n}{clean}", std::process::id());
        let dir = std::env::temp_dir().join(format!("microhand-test-{prefix}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("create {}: {e}", dir.display()));
        Self { dir, prefix }
    }

    /// A path inside the test directory.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Writes a file in the test directory and returns its path. The file is replaced whole
    /// (written beside it, then renamed): a child reading it while a test writes it again sees
    /// the old text or the new, never an empty or half-written file.
    pub fn write(&self, name: &str, text: &str) -> PathBuf {
        static N: AtomicUsize = AtomicUsize::new(0);
        let p = self.path(name);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let tmp = self.path(&format!(".{name}.{n}.tmp"));
        std::fs::write(&tmp, text).unwrap_or_else(|e| panic!("write {}: {e}", tmp.display()));
        std::fs::rename(&tmp, &p)
            .unwrap_or_else(|e| panic!("rename {} to {}: {e}", tmp.display(), p.display()));
        p
    }

    /// The default config with watchdog deadlines wide enough that a stall of this shared VM (up
    /// to tens of ms, see shared/design/iceoryx2-notes.md) does not stop a behaviour test,
    /// written as `tolerant.toml` (typed edits, never text edits); the fault tests use the
    /// default deadlines.
    pub fn tolerant_config(&self) -> PathBuf {
        self.config_with("tolerant.toml", |r| {
            r.watchdog.stage_timeout_us = 50_000;
            r.watchdog.latch_after_ms = 500;
            r.can.permit_max_age_cycles = 50;
            r.drive_sim.sync_timeout_cycles = 600;
        })
    }

    /// The default config with `edit` applied, validated and written as `name` in the test
    /// directory.
    pub fn config_with(
        &self,
        name: &str,
        edit: impl FnOnce(&mut microhand_types::config::RawConfig),
    ) -> PathBuf {
        let mut raw = microhand_types::config::RawConfig::built_in()
            .unwrap_or_else(|e| panic!("built-in config: {e}"));
        edit(&mut raw);
        let cfg = raw
            .validate()
            .unwrap_or_else(|e| panic!("test config {name}: {e}"));
        let text = toml::to_string(&cfg).unwrap_or_else(|e| panic!("serialise {name}: {e}"));
        self.write(name, &text)
    }

    /// Asserts that no iceoryx2 node or service of this test's prefix is left behind.
    pub fn assert_no_ipc_left(&self) {
        let nodes = microhand_types::ipc::list_nodes(&self.prefix);
        let services = microhand_types::ipc::list_services(&self.prefix);
        assert!(
            nodes.is_empty() && services.is_empty(),
            "iceoryx2 resources left behind: nodes {nodes:?}, services {services:?}"
        );
    }
}

impl Drop for TestEnv {
    fn drop(&mut self) {
        microhand_types::ipc::remove_stale(&self.prefix);
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// A running child whose output is captured.
pub struct Proc {
    /// Description for failure dumps.
    pub what: String,
    child: Option<Child>,
    stdout: Arc<Mutex<Vec<u8>>>,
    stderr: Arc<Mutex<Vec<u8>>>,
    status: Option<ExitStatus>,
}

fn pump(mut r: impl Read + Send + 'static, buf: Arc<Mutex<Vec<u8>>>) {
    std::thread::spawn(move || {
        let mut chunk = [0u8; 4096];
        while let Ok(n) = r.read(&mut chunk) {
            if n == 0 {
                break;
            }
            if let Ok(mut b) = buf.lock() {
                b.extend_from_slice(&chunk[..n]);
            }
        }
    });
}

impl Proc {
    /// Starts `cmd` with captured stdout and stderr and optional stdin text.
    pub fn spawn(mut cmd: Command, stdin: Option<&str>) -> Self {
        let what = format!("{cmd:?}");
        cmd.stdout(Stdio::piped()).stderr(Stdio::piped());
        cmd.stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        });
        let mut child = cmd.spawn().unwrap_or_else(|e| panic!("spawn {what}: {e}"));
        if let (Some(text), Some(mut w)) = (stdin, child.stdin.take()) {
            let text = text.to_string();
            std::thread::spawn(move || {
                let _ = w.write_all(text.as_bytes());
            });
        }
        let stdout = Arc::new(Mutex::new(Vec::new()));
        let stderr = Arc::new(Mutex::new(Vec::new()));
        if let Some(o) = child.stdout.take() {
            pump(o, Arc::clone(&stdout));
        }
        if let Some(e) = child.stderr.take() {
            pump(e, Arc::clone(&stderr));
        }
        Self {
            what,
            child: Some(child),
            stdout,
            stderr,
            status: None,
        }
    }

    /// Captured stdout so far.
    pub fn stdout(&self) -> String {
        String::from_utf8_lossy(&self.stdout.lock().map(|b| b.clone()).unwrap_or_default())
            .into_owned()
    }

    /// Captured stderr so far.
    pub fn stderr(&self) -> String {
        String::from_utf8_lossy(&self.stderr.lock().map(|b| b.clone()).unwrap_or_default())
            .into_owned()
    }

    /// Process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map(|c| c.id()).unwrap_or(0)
    }

    /// Waits until stdout contains `needle`, up to `timeout`. Panics with a dump otherwise.
    pub fn wait_for_stdout(&mut self, needle: &str, timeout: Duration) {
        let end = Instant::now() + timeout;
        while Instant::now() < end {
            if self.stdout().contains(needle) {
                return;
            }
            if let Some(c) = self.child.as_mut() {
                if let Ok(Some(st)) = c.try_wait() {
                    self.status = Some(st);
                    std::thread::sleep(Duration::from_millis(50));
                    if self.stdout().contains(needle) {
                        return;
                    }
                    self.fail(&format!("exited ({st}) before printing {needle:?}"));
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        self.fail(&format!("did not print {needle:?} within {timeout:?}"));
    }

    /// Sends a signal.
    pub fn signal(&self, sig: i32) {
        if let Ok(pid) = i32::try_from(self.pid()) {
            // SAFETY: kill(2) on our own child.
            unsafe {
                libc::kill(pid, sig);
            }
        }
    }

    /// Waits for exit up to `timeout`; kills the child and panics with a dump if it does not exit.
    pub fn wait(&mut self, timeout: Duration) -> ExitStatus {
        if let Some(st) = self.status {
            return st;
        }
        let end = Instant::now() + timeout;
        loop {
            if let Some(c) = self.child.as_mut() {
                match c.try_wait() {
                    Ok(Some(st)) => {
                        self.status = Some(st);
                        // let the pumps drain
                        std::thread::sleep(Duration::from_millis(50));
                        return st;
                    }
                    Ok(None) => {}
                    Err(e) => self.fail(&format!("wait failed: {e}")),
                }
            }
            if Instant::now() > end {
                self.signal(libc::SIGTERM);
                std::thread::sleep(Duration::from_secs(3));
                if let Some(c) = self.child.as_mut() {
                    let _ = c.kill();
                    let _ = c.wait();
                }
                self.fail(&format!("did not exit within {timeout:?}"));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Panics with the full dump of this child.
    pub fn fail(&self, why: &str) -> ! {
        panic!(
            "{why}\n--- command: {}\n--- status: {:?}\n--- stdout:\n{}\n--- stderr:\n{}",
            self.what,
            self.status,
            self.stdout(),
            self.stderr()
        );
    }

    /// Asserts a zero exit status (with a dump otherwise).
    pub fn assert_success(&mut self, timeout: Duration) {
        let st = self.wait(timeout);
        if !st.success() {
            self.fail("exited unsuccessfully");
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let pid = self.pid();
        if let Some(c) = self.child.as_mut() {
            if let Ok(None) = c.try_wait() {
                if let Ok(pid) = i32::try_from(pid) {
                    // SAFETY: kill(2) on our own child.
                    unsafe {
                        libc::kill(pid, libc::SIGTERM);
                    }
                }
                let end = Instant::now() + Duration::from_secs(5);
                while Instant::now() < end {
                    if let Ok(Some(_)) = c.try_wait() {
                        return;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

/// Runs a command to completion with a timeout, feeding `stdin`; returns (status, stdout, stderr).
pub fn run(cmd: Command, stdin: Option<&str>, timeout: Duration) -> (ExitStatus, String, String) {
    let mut p = Proc::spawn(cmd, stdin);
    let st = p.wait(timeout);
    (st, p.stdout(), p.stderr())
}

/// A global lock so tests that start the whole pipeline run one at a time (2-core CI machine).
pub fn pipeline_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: Mutex<()> = Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}

/// Parses every JSON line of `text`.
pub fn json_lines(text: &str) -> Vec<serde_json::Value> {
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("bad JSON line {l:?}: {e}")))
        .collect()
}

/// The directory of a path, for messages.
pub fn display(p: &Path) -> String {
    p.display().to_string()
}
