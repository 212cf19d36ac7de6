//! The process table of a running pipeline, shared by `microhand status` (once, `--json`,
//! `--watch`) and the console: for every role of the configuration, whether its process is
//! alive, frozen, dead or absent, its cycles, the age of its last output, its errors and its CPU
//! use.
//!
//! Sources, none of which can disturb the pipeline: each process's `ProcessStatus` report
//! (published every 100 ms, the latest kept for late joiners), iceoryx2's node list (alive or
//! dead by the node's lock), and `/proc/<pid>/stat` ([`super::procfs`]).
//!
//! A SIGSTOPped process is told from a live one by its kernel state `T` and its report going
//! stale; a process whose report is stale while the kernel still schedules it is *stalled*
//! (hung in its loop, or starved).
//!
//! ```
//! use microhand::hmi::procs::{classify, ProcState};
//! use microhand::hmi::procfs::{ProcStat, RunState};
//! use microhand_types::sample::ProcessStatus;
//! let st = ProcessStatus { t_ns: 1_000_000_000, pid: 7, ..ProcessStatus::default() };
//! let frozen = ProcStat { state: RunState::Stopped, letter: 'T', cpu_ticks: 0 };
//! assert_eq!(classify(Some(true), Some(&st), Some(&frozen), 1_500_000_000), ProcState::Stopped);
//! ```

use super::procfs::{self, ProcStat, RunState};
use microhand_types::config::Config;
use microhand_types::ipc::{self, Reader, Svc};
use microhand_types::sample::ProcessStatus;
use microhand_types::time::monotonic_ns;
use serde::Serialize;

/// A report older than this is stale (the reports come every 100 ms), ns.
pub const REPORT_STALE_NS: u64 = 300_000_000;
/// A report is overdue once older than this (1.5 report periods), ns.
pub const REPORT_DUE_NS: u64 = 150_000_000;

/// The age of a process's last output at `now_ns`, ns, from its latest report: while reports
/// come on time, the age the report states (its publish time minus its output time; a report is
/// up to 100 ms old, and the process has cycled since); once a report is overdue, the process
/// has stopped saying anything, and its last output keeps ageing: now minus the output time.
pub fn output_age_ns(s: &ProcessStatus, now_ns: u64) -> Option<u64> {
    if s.t_last_output_ns == 0 {
        return None;
    }
    Some(if now_ns.saturating_sub(s.t_ns) <= REPORT_DUE_NS {
        s.t_ns.saturating_sub(s.t_last_output_ns)
    } else {
        now_ns.saturating_sub(s.t_last_output_ns)
    })
}

/// What a process is doing, as far as an observer can tell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ProcState {
    /// Node alive, reports fresh.
    Alive,
    /// Stopped by a signal (kernel state `T`): frozen, it neither cycles nor reports.
    Stopped,
    /// Scheduled, but its reports are stale: hung in its loop or starved.
    Stalled,
    /// Its node is dead, or its process is gone.
    Dead,
    /// Never seen (not started, or another prefix).
    Absent,
}

impl ProcState {
    /// The word shown in tables.
    pub fn word(self) -> &'static str {
        match self {
            Self::Alive => "alive",
            Self::Stopped => "stopped",
            Self::Stalled => "stalled",
            Self::Dead => "dead",
            Self::Absent => "absent",
        }
    }
}

/// The state of one process from its node (`Some(alive)`, `None` = not listed), its latest
/// report and its kernel state (`None` = no such process), at `now_ns`.
pub fn classify(
    node: Option<bool>,
    status: Option<&ProcessStatus>,
    stat: Option<&ProcStat>,
    now_ns: u64,
) -> ProcState {
    let Some(st) = status else {
        return match node {
            // A frozen process never delivers its report to a new subscriber: its kernel state
            // (the pid from its node) tells.
            Some(true) if stat.is_some_and(|s| s.state == RunState::Stopped) => ProcState::Stopped,
            // Up (its node's lock is held) and not reporting yet: a report is delivered at the
            // publisher's next one, up to 100 ms after subscribing.
            Some(true) => ProcState::Alive,
            Some(false) => ProcState::Dead,
            None => ProcState::Absent,
        };
    };
    if node == Some(false) {
        return ProcState::Dead;
    }
    match stat.map(|s| s.state) {
        None | Some(RunState::Exited) => return ProcState::Dead,
        Some(RunState::Stopped) => return ProcState::Stopped,
        Some(RunState::Running) => {}
    }
    // Reporting but not (yet) in the node list counts as alive: the list is scanned less often.
    if now_ns.saturating_sub(st.t_ns) > REPORT_STALE_NS {
        ProcState::Stalled
    } else {
        ProcState::Alive
    }
}

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProcessRow {
    /// Role (node name suffix).
    pub role: String,
    /// State.
    pub state: ProcState,
    /// Process id from its report (None before the first report).
    pub pid: Option<u32>,
    /// Kernel state letter (`R`, `S`, `T`, ...), if the process exists.
    pub kernel_state: Option<char>,
    /// Cycles completed.
    pub cycles: Option<u64>,
    /// Age of its last output, ms ([`output_age_ns`]: grows once the process stops reporting).
    pub output_age_ms: Option<f64>,
    /// Age of its latest report, ms.
    pub report_age_ms: Option<f64>,
    /// Errors since start.
    pub errors: Option<u64>,
    /// CPU use since the previous reading, percent of one CPU.
    pub cpu_percent: Option<f64>,
}

#[derive(Debug, Clone, Copy, Default)]
struct Entry {
    status: Option<ProcessStatus>,
    node: Option<bool>,
    /// The process id of its alive node (known before, or without, a report).
    node_pid: Option<u32>,
    stat: Option<ProcStat>,
    cpu_prev: Option<(u32, u64, u64)>,
    cpu_percent: Option<f64>,
}

/// The table's state, fed by [`ProcessTable::on_status`], [`ProcessTable::on_nodes`] and
/// [`ProcessTable::on_stat`]; pure (the caller does the IO).
#[derive(Debug, Clone)]
pub struct ProcessTable {
    roles: Vec<String>,
    entries: Vec<Entry>,
    ticks_per_s: f64,
}

impl ProcessTable {
    /// A table of these roles; `/proc` CPU times count `ticks_per_s` per second.
    pub fn new(roles: Vec<String>, ticks_per_s: f64) -> Self {
        let entries = vec![Entry::default(); roles.len()];
        Self {
            roles,
            entries,
            ticks_per_s,
        }
    }

    /// The roles, in table order.
    pub fn roles(&self) -> &[String] {
        &self.roles
    }

    /// A report of role `i`.
    pub fn on_status(&mut self, i: usize, s: ProcessStatus) {
        if let Some(e) = self.entries.get_mut(i) {
            e.status = Some(s);
        }
    }

    /// iceoryx2's node list of the prefix: (node name, alive).
    pub fn on_nodes(&mut self, prefix: &str, nodes: &[(String, bool)]) {
        for (role, e) in self.roles.iter().zip(self.entries.iter_mut()) {
            let name = format!("{prefix}.{role}");
            e.node = nodes.iter().find(|(n, _)| *n == name).map(|(_, a)| *a);
        }
    }

    /// The process ids of the prefix's alive nodes: (node name, pid).
    pub fn on_node_pids(&mut self, prefix: &str, nodes: &[(String, u32)]) {
        for (role, e) in self.roles.iter().zip(self.entries.iter_mut()) {
            let name = format!("{prefix}.{role}");
            e.node_pid = nodes
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, p)| *p)
                .filter(|p| *p != 0);
        }
    }

    /// The pid of role `i` from its latest report, else from its alive node.
    pub fn pid(&self, i: usize) -> Option<u32> {
        let e = self.entries.get(i)?;
        e.status.map(|s| s.pid).filter(|p| *p != 0).or(e.node_pid)
    }

    /// A `/proc` reading of role `i`'s process (None = no such process) at `now_ns`.
    pub fn on_stat(&mut self, i: usize, stat: Option<ProcStat>, now_ns: u64) {
        let pid = self.pid(i).unwrap_or(0);
        let tps = self.ticks_per_s;
        let Some(e) = self.entries.get_mut(i) else {
            return;
        };
        e.stat = stat;
        if let Some(s) = stat {
            if let Some((p, ticks, t)) = e.cpu_prev
                && p == pid
                && now_ns > t
            {
                if let Some(c) =
                    procfs::cpu_percent(ticks, s.cpu_ticks, (now_ns - t) as f64 * 1e-9, tps)
                {
                    e.cpu_percent = Some(c);
                }
            } else {
                e.cpu_percent = None;
            }
            e.cpu_prev = Some((pid, s.cpu_ticks, now_ns));
        } else {
            e.cpu_prev = None;
            e.cpu_percent = None;
        }
    }

    /// The rows at `now_ns`.
    pub fn rows(&self, now_ns: u64) -> Vec<ProcessRow> {
        let ms = |d: u64| d as f64 / 1e6;
        self.roles
            .iter()
            .zip(self.entries.iter())
            .map(|(role, e)| {
                let st = e.status.as_ref();
                ProcessRow {
                    role: role.clone(),
                    state: classify(e.node, st, e.stat.as_ref(), now_ns),
                    pid: st.map(|s| s.pid).filter(|p| *p != 0).or(e.node_pid),
                    kernel_state: e.stat.map(|s| s.letter),
                    cycles: st.map(|s| s.cycles),
                    output_age_ms: st.and_then(|s| output_age_ns(s, now_ns)).map(ms),
                    report_age_ms: st.map(|s| ms(now_ns.saturating_sub(s.t_ns))),
                    errors: st.map(|s| s.errors),
                    cpu_percent: e.cpu_percent,
                }
            })
            .collect()
    }
}

/// The roles of a configuration's processes.
pub fn roles(cfg: &Config) -> Vec<String> {
    crate::console::roles(cfg)
}

/// A [`ProcessTable`] with its IO: one status subscriber per role (no wake-ups: it is only
/// polled), the node list and `/proc`.
pub struct StatusMonitor {
    prefix: String,
    readers: Vec<Reader<ProcessStatus>>,
    /// The table.
    pub table: ProcessTable,
}

impl StatusMonitor {
    /// Subscribes to every role's status on `node`.
    pub fn open(cfg: &Config, node: &iceoryx2::prelude::Node<Svc>) -> anyhow::Result<Self> {
        let prefix = cfg.pipeline.service_prefix.clone();
        let roles = roles(cfg);
        let mut readers = Vec::with_capacity(roles.len());
        for role in &roles {
            readers.push(Reader::<ProcessStatus>::open(
                node,
                &prefix,
                &ipc::STATUS,
                Some(&ipc::status_name(role)),
            )?);
        }
        Ok(Self {
            prefix,
            readers,
            table: ProcessTable::new(roles, procfs::clock_ticks_per_s()),
        })
    }

    /// Takes the latest reports (cheap: a look at shared memory).
    pub fn poll_reports(&mut self) {
        for (i, r) in self.readers.iter().enumerate() {
            if let Ok((Some(s), _)) = r.latest() {
                self.table.on_status(i, s);
            }
        }
    }

    /// Scans the node list (about 1 ms: it walks iceoryx2's node directory) and reads `/proc`.
    pub fn poll_slow(&mut self) {
        let nodes = ipc::list_nodes(&self.prefix);
        self.table.on_nodes(&self.prefix, &nodes);
        let pids = ipc::alive_nodes(&self.prefix);
        self.table.on_node_pids(&self.prefix, &pids);
        self.poll_proc();
    }

    /// Reads every reporting process's `/proc/<pid>/stat`.
    pub fn poll_proc(&mut self) {
        let now = monotonic_ns();
        for i in 0..self.table.roles().len() {
            let stat = self.table.pid(i).and_then(procfs::read);
            self.table.on_stat(i, stat, now);
        }
    }

    /// Whether every role has reported at least once.
    pub fn all_reported(&self) -> bool {
        (0..self.table.roles().len()).all(|i| self.table.pid(i).is_some())
    }
}

/// An output age for the table: µs below 1 ms (a live 1 kHz stage's age is a few µs at its
/// report), else ms.
pub fn age_text(ms: f64) -> String {
    if ms < 1.0 {
        format!("{:.0}µs", ms * 1000.0)
    } else {
        format!("{ms:.1}ms")
    }
}

/// The master's datagram link counters, if it runs a UDP source (its latest report; None when
/// the pipeline has no such link: the topic is never created by looking).
pub fn link(cfg: &Config) -> anyhow::Result<Option<microhand_types::sample::LinkStatus>> {
    let prefix = &cfg.pipeline.service_prefix;
    let name = ipc::link_name("master");
    if !ipc::list_services(prefix)
        .iter()
        .any(|s| s.ends_with(&name))
    {
        return Ok(None);
    }
    let node = ipc::node(prefix, &format!("status-link-{}", std::process::id()))?;
    let r = Reader::<microhand_types::sample::LinkStatus>::open(
        &node,
        prefix,
        &ipc::LINK,
        Some(&ipc::link_name("master")),
    )?;
    let start = monotonic_ns();
    loop {
        if let Ok((Some(l), _)) = r.latest() {
            return Ok(Some(l));
        }
        if monotonic_ns() - start > 300_000_000 {
            return Ok(None);
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
}

/// The link counters as one line: every datagram that reached the socket is in one count.
pub fn write_link(
    l: &microhand_types::sample::LinkStatus,
    out: &mut dyn std::io::Write,
) -> std::io::Result<()> {
    writeln!(
        out,
        "master link: {} received = {} accepted + {} malformed + {} bad value + {} out of sequence; {} dropped by the kernel (queue full); {} new session(s), {} gap(s)",
        l.received,
        l.accepted,
        l.malformed,
        l.refused_value,
        l.refused_sequence,
        l.kernel_dropped,
        l.new_sessions,
        l.gaps
    )
}

/// Prints the table as text.
pub fn write_table(rows: &[ProcessRow], out: &mut dyn std::io::Write) -> std::io::Result<()> {
    writeln!(
        out,
        "{:<12} {:<8} {:>8} {:>10} {:>12} {:>8} {:>6}",
        "process", "state", "pid", "cycles", "last output", "errors", "cpu%"
    )?;
    for r in rows {
        let opt = |v: Option<String>| v.unwrap_or_else(|| "-".into());
        writeln!(
            out,
            "{:<12} {:<8} {:>8} {:>10} {:>12} {:>8} {:>6}",
            r.role,
            r.state.word(),
            opt(r.pid.map(|p| p.to_string())),
            opt(r.cycles.map(|c| c.to_string())),
            opt(r.output_age_ms.map(age_text)),
            opt(r.errors.map(|e| e.to_string())),
            opt(r.cpu_percent.map(|c| format!("{c:.1}"))),
        )?;
    }
    Ok(())
}

/// One reading of the table: waits up to 300 ms for every role's report, then measures CPU use
/// over 250 ms.
pub fn snapshot(cfg: &Config) -> anyhow::Result<Vec<ProcessRow>> {
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, &format!("status-{}", std::process::id()))?;
    let mut m = StatusMonitor::open(cfg, &node)?;
    let start = monotonic_ns();
    loop {
        m.poll_reports();
        if m.all_reported() || monotonic_ns() - start > 300_000_000 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    // Two readings of every reporting process's CPU time.
    m.poll_proc();
    std::thread::sleep(std::time::Duration::from_millis(250));
    m.poll_reports();
    m.poll_slow();
    Ok(m.table.rows(monotonic_ns()))
}

/// `microhand status [--json]`: prints the table once. Returns whether every process is alive.
/// With the watchdog's safety summary (holds, latches, availability; `null` in JSON when no
/// watchdog publishes).
pub fn status(cfg: &Config, json: bool, out: &mut dyn std::io::Write) -> anyhow::Result<bool> {
    let rows = snapshot(cfg)?;
    let all_alive = rows.iter().all(|r| r.state == ProcState::Alive);
    let link = link(cfg)?;
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, &format!("status-safety-{}", std::process::id()))?;
    let safety = crate::availability::read(&node, prefix, std::time::Duration::from_millis(200))?
        .map(|s| crate::availability::Summary::of(&s));
    if json {
        let v = serde_json::json!({
            "prefix": cfg.pipeline.service_prefix,
            "all_alive": all_alive,
            "processes": rows,
            "master_link": link,
            "safety": safety,
        });
        writeln!(out, "{}", serde_json::to_string(&v)?)?;
    } else {
        write_table(&rows, out)?;
        if let Some(l) = &link {
            write_link(l, out)?;
        }
        match &safety {
            Some(s) => writeln!(out, "\n{s}")?,
            None => writeln!(out, "\nsafety: no watchdog state")?,
        }
    }
    Ok(all_alive)
}

/// `microhand status --watch`: reprints the table every `interval` (clearing the terminal)
/// until SIGINT or SIGTERM. Returns whether every process was alive at the last refresh.
pub fn watch(
    cfg: &Config,
    interval: std::time::Duration,
    out: &mut dyn std::io::Write,
) -> anyhow::Result<bool> {
    let term = microhand_runtime::process::termination_flag()?;
    let prefix = &cfg.pipeline.service_prefix;
    let node = ipc::node(prefix, &format!("status-{}", std::process::id()))?;
    let mut m = StatusMonitor::open(cfg, &node)?;
    let mut all_alive = false;
    while !microhand_runtime::process::terminating(&term) {
        m.poll_reports();
        m.poll_slow();
        let rows = m.table.rows(monotonic_ns());
        all_alive = rows.iter().all(|r| r.state == ProcState::Alive);
        // Home, clear the screen, then the table: a plain terminal, no full-screen mode.
        write!(out, "\x1b[H\x1b[2J")?;
        writeln!(
            out,
            "microhand status --watch: prefix {prefix:?}, every {:.1} s (Ctrl-C quits)\n",
            interval.as_secs_f64()
        )?;
        write_table(&rows, out)?;
        out.flush()?;
        let end = monotonic_ns() + u64::try_from(interval.as_nanos()).unwrap_or(u64::MAX);
        while monotonic_ns() < end && !microhand_runtime::process::terminating(&term) {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }
    Ok(all_alive)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(t_ns: u64, out_ns: u64) -> ProcessStatus {
        ProcessStatus {
            cycles: 10,
            t_last_output_ns: out_ns,
            t_ns,
            errors: 2,
            pid: 42,
            _pad: 0,
        }
    }

    fn stat(state: RunState, ticks: u64) -> ProcStat {
        ProcStat {
            state,
            letter: match state {
                RunState::Running => 'S',
                RunState::Stopped => 'T',
                RunState::Exited => 'Z',
            },
            cpu_ticks: ticks,
        }
    }

    #[test]
    fn a_frozen_process_is_told_from_a_live_and_a_hung_one() {
        let s = report(1_000_000_000, 990_000_000);
        let now = 1_050_000_000;
        let run = stat(RunState::Running, 0);
        let stop = stat(RunState::Stopped, 0);
        assert_eq!(
            classify(Some(true), Some(&s), Some(&run), now),
            ProcState::Alive
        );
        assert_eq!(
            classify(Some(true), Some(&s), Some(&stop), now),
            ProcState::Stopped
        );
        let late = 1_000_000_000 + REPORT_STALE_NS + 1;
        assert_eq!(
            classify(Some(true), Some(&s), Some(&run), late),
            ProcState::Stalled
        );
        assert_eq!(
            classify(Some(true), Some(&s), Some(&stop), late),
            ProcState::Stopped
        );
        assert_eq!(
            classify(Some(false), Some(&s), Some(&run), now),
            ProcState::Dead
        );
        assert_eq!(
            classify(Some(true), Some(&s), None, now),
            ProcState::Dead,
            "pid gone"
        );
        let z = stat(RunState::Exited, 0);
        assert_eq!(
            classify(Some(true), Some(&s), Some(&z), now),
            ProcState::Dead
        );
        assert_eq!(classify(None, None, None, now), ProcState::Absent);
        assert_eq!(
            classify(Some(true), None, None, now),
            ProcState::Alive,
            "not reporting yet"
        );
        assert_eq!(classify(Some(false), None, None, now), ProcState::Dead);
        assert_eq!(
            classify(Some(true), None, Some(&stop), now),
            ProcState::Stopped,
            "frozen before a new observer got its report (pid from its node)"
        );
    }

    #[test]
    fn output_age_grows_from_the_report_and_cpu_comes_from_two_readings() {
        let mut t = ProcessTable::new(vec!["teleop".into(), "master".into()], 100.0);
        t.on_status(0, report(1_000_000_000, 990_000_000));
        t.on_nodes("p", &[("p.teleop".into(), true), ("p.other".into(), false)]);
        t.on_stat(0, Some(stat(RunState::Running, 100)), 1_000_000_000);
        t.on_stat(0, Some(stat(RunState::Running, 150)), 2_000_000_000);
        // A report that arrives later than it was taken: the age counts from its output time.
        let rows = t.rows(2_000_000_000);
        assert_eq!(rows[0].state, ProcState::Stalled, "report 1 s old");
        assert_eq!(rows[0].output_age_ms, Some(1010.0));
        assert_eq!(rows[0].report_age_ms, Some(1000.0));
        assert_eq!(rows[0].cpu_percent, Some(50.0));
        assert_eq!(
            (rows[0].pid, rows[0].errors, rows[0].cycles),
            (Some(42), Some(2), Some(10))
        );
        assert_eq!(rows[1].state, ProcState::Absent);
        assert_eq!(rows[1].output_age_ms, None);
        // A fresh report: alive, the output age it states (not the report's own age).
        t.on_status(0, report(1_990_000_000, 1_985_000_000));
        let rows = t.rows(2_000_000_000);
        assert_eq!(rows[0].state, ProcState::Alive);
        assert!((rows[0].output_age_ms.unwrap() - 5.0).abs() < 1e-9);
        // Overdue: from then on the last output ages with the clock.
        let rows = t.rows(1_990_000_000 + REPORT_DUE_NS + 1);
        assert!((rows[0].output_age_ms.unwrap() - 155.000001).abs() < 1e-6);
        // The process vanished: dead, no CPU figure.
        t.on_stat(0, None, 2_100_000_000);
        let rows = t.rows(2_100_000_000);
        assert_eq!(
            (rows[0].state, rows[0].cpu_percent),
            (ProcState::Dead, None)
        );
        let mut text = Vec::new();
        write_table(&rows, &mut text).unwrap();
        let text = String::from_utf8(text).unwrap();
        assert!(text.contains("teleop") && text.contains("dead") && text.contains("absent"));
    }
}
