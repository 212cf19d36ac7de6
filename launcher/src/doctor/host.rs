//! Host facts for `microhand doctor`: the kernel, CPU isolation, the CPU wake-up latency limit,
//! interrupts, limits and capabilities, `/dev/shm` and this prefix's iceoryx2 leftovers, and the
//! per-CPU counters (`/proc/stat` steal time, `/proc/interrupts`) read before and after the
//! measurement. The parsers are pure and tested on sample text; [`read`] and [`Counters::read`]
//! do the IO. A file that cannot be read gives `None` or an empty list, never an error: the
//! report says "unknown".
//!
//! ```
//! use microhand::doctor::host::parse_cpu_list;
//! assert_eq!(parse_cpu_list("0-2,5\n"), vec![0, 1, 2, 5]);
//! assert!(parse_cpu_list("").is_empty());
//! ```

use super::verdict::{HostFacts, IrqFact};
use std::collections::BTreeMap;
use std::path::Path;

/// A Linux CPU list ("0-3,8,10-11"), sorted and without duplicates; malformed parts are skipped.
pub fn parse_cpu_list(text: &str) -> Vec<u32> {
    let mut out = std::collections::BTreeSet::new();
    for part in text
        .trim()
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
    {
        match part.split_once('-') {
            Some((a, b)) => {
                if let (Ok(a), Ok(b)) = (a.parse::<u32>(), b.parse::<u32>()) {
                    // A range beyond CPU_SETSIZE is not a CPU list.
                    if a <= b && b < 4096 {
                        out.extend(a..=b);
                    }
                }
            }
            None => {
                if let Ok(c) = part.parse() {
                    out.insert(c);
                }
            }
        }
    }
    out.into_iter().collect()
}

/// Time of one CPU in `/proc/stat`, in USER_HZ ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CpuTime {
    /// user + nice + system + idle + iowait + irq + softirq + steal (guest time is part of user).
    pub total: u64,
    /// Time the hypervisor ran something else while this virtual CPU wanted to run.
    pub steal: u64,
}

/// The `cpuN` lines of `/proc/stat`.
pub fn parse_proc_stat(text: &str) -> BTreeMap<u32, CpuTime> {
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let mut f = line.split_whitespace();
        let Some(name) = f.next() else { continue };
        let Some(n) = name.strip_prefix("cpu").and_then(|n| n.parse::<u32>().ok()) else {
            continue;
        };
        let v: Vec<u64> = f.take(8).filter_map(|x| x.parse().ok()).collect();
        if v.len() < 4 {
            continue;
        }
        out.insert(
            n,
            CpuTime {
                total: v.iter().sum(),
                steal: v.get(7).copied().unwrap_or(0),
            },
        );
    }
    out
}

/// One line of `/proc/interrupts`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IrqLine {
    /// The IRQ number (None for the per-CPU lines: LOC, RES, CAL, TLB, ...).
    pub irq: Option<u32>,
    /// The label (`LOC`, or the number).
    pub label: String,
    /// The device or description (the last field).
    pub name: String,
    /// Count per CPU, by the CPU numbers of the header.
    pub counts: BTreeMap<u32, u64>,
}

/// `/proc/interrupts`: the header names the CPU columns (offline CPUs have none).
pub fn parse_interrupts(text: &str) -> Vec<IrqLine> {
    let mut lines = text.lines();
    let cpus: Vec<u32> = lines
        .next()
        .map(|h| {
            h.split_whitespace()
                .filter_map(|c| c.strip_prefix("CPU").and_then(|n| n.parse().ok()))
                .collect()
        })
        .unwrap_or_default();
    let mut out = Vec::new();
    for line in lines {
        let Some((label, rest)) = line.split_once(':') else {
            continue;
        };
        let label = label.trim().to_string();
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let mut counts = BTreeMap::new();
        let mut used = 0;
        for (cpu, f) in cpus.iter().zip(fields.iter()) {
            match f.parse::<u64>() {
                Ok(n) => {
                    counts.insert(*cpu, n);
                    used += 1;
                }
                Err(_) => break,
            }
        }
        // A device IRQ's counts are followed by the chip, the hardware IRQ with its trigger
        // type, then the devices ("uhci_hcd:usb1, i915" when shared); a per-CPU line's by its
        // description.
        let irq: Option<u32> = label.parse().ok();
        let skip = if irq.is_some() && fields.len() > used + 2 {
            used + 2
        } else {
            used
        };
        let name = fields.get(skip..).unwrap_or_default().join(" ");
        out.push(IrqLine {
            irq,
            label,
            name,
            counts,
        });
    }
    out
}

/// PREEMPT_RT from `/sys/kernel/realtime` (older RT patches: "1") or `uname -v`.
pub fn is_preempt_rt(kernel_version: &str, sys_realtime: Option<&str>) -> bool {
    sys_realtime.is_some_and(|s| s.trim() == "1")
        || kernel_version.contains("PREEMPT_RT")
        || kernel_version.contains("PREEMPT RT")
}

/// The kernel command line's CPU isolation parameters.
pub fn isolation_params(cmdline: &str) -> Vec<String> {
    cmdline
        .split_whitespace()
        .filter(|p| {
            ["isolcpus=", "nohz_full=", "rcu_nocbs=", "irqaffinity="]
                .iter()
                .any(|k| p.starts_with(k))
        })
        .map(str::to_string)
        .collect()
}

/// A capability bit of the `CapEff:` line of `/proc/self/status`.
pub fn has_capability(status: &str, bit: u32) -> Option<bool> {
    let hex = status
        .lines()
        .find_map(|l| l.strip_prefix("CapEff:"))?
        .trim();
    let v = u64::from_str_radix(hex, 16).ok()?;
    Some(v & (1u64 << bit) != 0)
}

/// Locked memory of this process, KiB (the `VmLck:` line of `/proc/self/status`).
pub fn locked_kib(status: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmLck:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

/// This process has locked memory (an earlier mlockall): read before the probes lock it.
pub fn memory_locked() -> bool {
    text("/proc/self/status")
        .and_then(|s| locked_kib(&s))
        .is_some_and(|k| k > 0)
}

/// CAP_IPC_LOCK.
const CAP_IPC_LOCK: u32 = 14;
/// CAP_SYS_NICE.
const CAP_SYS_NICE: u32 = 23;

fn text(path: impl AsRef<Path>) -> Option<String> {
    std::fs::read_to_string(path).ok()
}

fn number(path: &str) -> Option<i64> {
    text(path)?.trim().parse().ok()
}

/// The online CPUs (`/sys/devices/system/cpu/online`, else 0..available_parallelism).
pub fn online_cpus() -> Vec<u32> {
    let v = text("/sys/devices/system/cpu/online")
        .map(|t| parse_cpu_list(&t))
        .unwrap_or_default();
    if !v.is_empty() {
        return v;
    }
    let n = std::thread::available_parallelism().map_or(1, |n| n.get());
    (0..u32::try_from(n).unwrap_or(1)).collect()
}

/// The system's CPU wake-up latency limit, µs (the kernel answers a read of
/// `/dev/cpu_dma_latency` with the current target as a native-endian s32).
pub fn cpu_dma_latency_us() -> Option<i64> {
    use std::io::Read;
    let mut b = [0u8; 4];
    std::fs::File::open("/dev/cpu_dma_latency")
        .and_then(|mut f| f.read_exact(&mut b))
        .ok()?;
    Some(i64::from(i32::from_ne_bytes(b)))
}

/// A soft resource limit (None = unlimited or unknown).
fn soft_limit(resource: libc::__rlimit_resource_t) -> Option<u64> {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes into the valid rlimit given.
    let rc = unsafe { libc::getrlimit(resource, &mut r) };
    (rc == 0 && r.rlim_cur != libc::RLIM_INFINITY).then_some(r.rlim_cur)
}

fn shm_free_bytes() -> Option<u64> {
    // SAFETY: statvfs is plain data; zeroed is a valid value to be overwritten.
    let mut s: libc::statvfs = unsafe { core::mem::zeroed() };
    let path = c"/dev/shm";
    // SAFETY: a NUL-terminated path and a valid, writable statvfs.
    let rc = unsafe { libc::statvfs(path.as_ptr(), &mut s) };
    (rc == 0).then(|| s.f_bavail.saturating_mul(s.f_frsize))
}

/// The facts of this host for prefix `prefix` (before the measurement).
pub fn read(prefix: &str) -> HostFacts {
    let kernel_version = text("/proc/sys/kernel/version")
        .map(|t| t.trim().to_string())
        .unwrap_or_default();
    let sys_rt = text("/sys/kernel/realtime");
    let status = text("/proc/self/status").unwrap_or_default();
    let (mut iox_files, mut iox_bytes) = (0u64, 0u64);
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for e in dir.flatten() {
            if e.file_name().to_string_lossy().starts_with("iox2_") {
                iox_files += 1;
                iox_bytes += e.metadata().map_or(0, |m| m.len());
            }
        }
    }
    let nodes = microhand_types::ipc::list_nodes(prefix);
    let interrupts = text("/proc/interrupts")
        .map(|t| parse_interrupts(&t))
        .unwrap_or_default();
    let device_irqs = interrupts
        .iter()
        .filter_map(|l| {
            let irq = l.irq?;
            let dir = format!("/proc/irq/{irq}");
            Some(IrqFact {
                irq,
                name: l.name.clone(),
                affinity: text(format!("{dir}/smp_affinity_list"))
                    .map(|t| parse_cpu_list(&t))
                    .unwrap_or_default(),
                effective: text(format!("{dir}/effective_affinity_list"))
                    .map(|t| parse_cpu_list(&t))
                    .unwrap_or_default(),
            })
        })
        .collect();
    HostFacts {
        kernel_release: text("/proc/sys/kernel/osrelease")
            .map(|t| t.trim().to_string())
            .unwrap_or_default(),
        preempt_rt: is_preempt_rt(&kernel_version, sys_rt.as_deref()),
        kernel_version,
        online_cpus: online_cpus(),
        isolated_cpus: text("/sys/devices/system/cpu/isolated")
            .map(|t| parse_cpu_list(&t))
            .unwrap_or_default(),
        nohz_full_cpus: text("/sys/devices/system/cpu/nohz_full")
            .map(|t| parse_cpu_list(&t))
            .unwrap_or_default(),
        isolation_params: text("/proc/cmdline")
            .map(|t| isolation_params(&t))
            .unwrap_or_default(),
        cpu_dma_latency_before_us: cpu_dma_latency_us(),
        cpu_dma_latency_during_us: None,
        wakeup_latency_held: false,
        rt_runtime_us: number("/proc/sys/kernel/sched_rt_runtime_us"),
        rt_period_us: number("/proc/sys/kernel/sched_rt_period_us"),
        memlock_limit_bytes: soft_limit(libc::RLIMIT_MEMLOCK),
        rtprio_limit: soft_limit(libc::RLIMIT_RTPRIO),
        cap_ipc_lock: has_capability(&status, CAP_IPC_LOCK),
        cap_sys_nice: has_capability(&status, CAP_SYS_NICE),
        shm_free_bytes: shm_free_bytes(),
        shm_iceoryx2_files: iox_files,
        shm_iceoryx2_bytes: iox_bytes,
        prefix_nodes_alive: nodes
            .iter()
            .filter(|(_, a)| *a)
            .map(|(n, _)| n.clone())
            .collect(),
        prefix_nodes_dead: nodes
            .iter()
            .filter(|(_, a)| !*a)
            .map(|(n, _)| n.clone())
            .collect(),
        prefix_services: microhand_types::ipc::list_services(prefix),
        device_irqs,
    }
}

/// One thread's `/proc/<pid>/task/<tid>/stat`, the fields the doctor reads.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TaskStat {
    /// Thread id.
    pub tid: u32,
    /// Thread name.
    pub comm: String,
    /// Parent process id (2 = a kernel thread).
    pub ppid: u32,
    /// User + system time, clock ticks.
    pub ticks: u64,
    /// The CPU it last ran on.
    pub cpu: u32,
    /// Real-time priority (0 for normal scheduling).
    pub rt_priority: u32,
    /// Scheduling policy: 0 normal, 1 FIFO, 2 RR, 3 batch, 5 idle, 6 deadline.
    pub policy: u32,
}

/// Parses a `stat` line of a task (the name, in parentheses, may hold spaces and parentheses).
pub fn parse_task_stat(text: &str) -> Option<TaskStat> {
    let open = text.find('(')?;
    let close = text.rfind(')')?;
    let tid = text.get(..open)?.trim().parse().ok()?;
    let comm = text.get(open + 1..close)?.to_string();
    // Fields after the name, from field 3 (state) on.
    let f: Vec<&str> = text.get(close + 1..)?.split_whitespace().collect();
    let num = |i: usize| f.get(i).and_then(|x| x.parse::<u64>().ok());
    Some(TaskStat {
        tid,
        comm,
        ppid: u32::try_from(num(1)?).ok()?,
        ticks: num(11)? + num(12)?,
        cpu: u32::try_from(num(36)?).ok()?,
        rt_priority: u32::try_from(num(37)?).ok()?,
        policy: u32::try_from(num(38)?).ok()?,
    })
}

/// The name of a real-time policy (None: not real-time).
pub fn rt_policy_name(policy: u32) -> Option<&'static str> {
    match policy {
        1 => Some("FIFO"),
        2 => Some("RR"),
        6 => Some("DEADLINE"),
        _ => None,
    }
}

/// The real-time threads of the other processes (not kernel threads, not this process), by
/// process id and thread id.
pub fn other_rt_tasks() -> BTreeMap<(u32, u32), TaskStat> {
    let me = std::process::id();
    let mut out = BTreeMap::new();
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return out;
    };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|n| n.parse::<u32>().ok()) else {
            continue;
        };
        if pid == me || pid == 2 {
            continue;
        }
        let Some(main) = text(format!("/proc/{pid}/stat")).and_then(|t| parse_task_stat(&t)) else {
            continue;
        };
        if main.ppid == 2 {
            continue;
        }
        let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
            continue;
        };
        for t in tasks.flatten() {
            let stat = text(t.path().join("stat")).and_then(|t| parse_task_stat(&t));
            if let Some(st) = stat.filter(|s| rt_policy_name(s.policy).is_some()) {
                out.insert((pid, st.tid), st);
            }
        }
    }
    out
}

/// Clock ticks per second of the `stat` times.
fn clock_ticks() -> u64 {
    // SAFETY: sysconf has no preconditions.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    u64::try_from(t).ok().filter(|t| *t > 0).unwrap_or(100)
}

/// The per-CPU counters read before and after the measurement.
#[derive(Debug, Clone, Default)]
pub struct Counters {
    /// When they were read, `CLOCK_MONOTONIC` ns.
    pub t_ns: u64,
    /// `/proc/stat`.
    pub stat: BTreeMap<u32, CpuTime>,
    /// `/proc/interrupts`.
    pub irqs: Vec<IrqLine>,
    /// [`other_rt_tasks`].
    pub rt_tasks: BTreeMap<(u32, u32), TaskStat>,
}

impl Counters {
    /// Reads the files (empty where unreadable).
    pub fn read() -> Self {
        Self {
            t_ns: microhand_types::time::monotonic_ns(),
            stat: text("/proc/stat")
                .map(|t| parse_proc_stat(&t))
                .unwrap_or_default(),
            irqs: text("/proc/interrupts")
                .map(|t| parse_interrupts(&t))
                .unwrap_or_default(),
            rt_tasks: other_rt_tasks(),
        }
    }

    /// The real-time threads of other processes seen after the measurement, with the share of
    /// a CPU each used between `self` (before) and `after`.
    pub fn rt_tasks(&self, after: &Self) -> Vec<super::verdict::RtTask> {
        let secs = after.t_ns.saturating_sub(self.t_ns) as f64 / 1e9;
        let hz = clock_ticks() as f64;
        after
            .rt_tasks
            .iter()
            .map(|(&(pid, tid), t)| {
                let was = self.rt_tasks.get(&(pid, tid)).map_or(0, |b| b.ticks);
                let used = t.ticks.saturating_sub(was) as f64 / hz;
                super::verdict::RtTask {
                    pid,
                    tid,
                    comm: t.comm.clone(),
                    policy: rt_policy_name(t.policy).unwrap_or("?").to_string(),
                    priority: t.rt_priority,
                    cpu: t.cpu,
                    cpu_percent: if secs > 0.0 {
                        (used / secs * 100.0).min(100.0)
                    } else {
                        0.0
                    },
                }
            })
            .collect()
    }

    /// Steal time of `cpu` between `self` (before) and `after`, % of its time.
    pub fn steal_percent(&self, after: &Self, cpu: u32) -> Option<f64> {
        let (a, b) = (self.stat.get(&cpu)?, after.stat.get(&cpu)?);
        let total = b.total.checked_sub(a.total)?;
        let steal = b.steal.checked_sub(a.steal)?;
        (total > 0).then(|| steal as f64 / total as f64 * 100.0)
    }

    /// Device interrupts handled on `cpu` between `self` (before) and `after` (those that fired).
    pub fn device_irqs(&self, after: &Self, cpu: u32) -> Vec<super::verdict::IrqCount> {
        after
            .irqs
            .iter()
            .filter_map(|l| {
                let irq = l.irq?;
                let now = *l.counts.get(&cpu)?;
                let was = self
                    .irqs
                    .iter()
                    .find(|b| b.irq == Some(irq))
                    .and_then(|b| b.counts.get(&cpu).copied())
                    .unwrap_or(0);
                let count = now.saturating_sub(was);
                (count > 0).then(|| super::verdict::IrqCount {
                    irq,
                    name: l.name.clone(),
                    count,
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const INTERRUPTS: &str = "           CPU0       CPU1       \n 24:          1          0  IO-APIC   5-edge      ACPI:Ged\n 36:          0      65909 PCI-MSIX-0000:00:02.0   1-edge      virtio1-req.0\n 41:       1496          0 PCI-MSIX-0000:00:04.0   1-edge      virtio3-rx\nLOC:     694202     860643   Local timer interrupts\nERR:          0\n";

    #[test]
    fn cpu_lists() {
        assert_eq!(parse_cpu_list("0-1"), vec![0, 1]);
        assert_eq!(parse_cpu_list("3,1-2,2"), vec![1, 2, 3]);
        assert_eq!(parse_cpu_list(" 4 \n"), vec![4]);
        assert_eq!(parse_cpu_list("x,2-1,5"), vec![5]);
        assert!(parse_cpu_list("0-99999999").is_empty());
    }

    #[test]
    fn proc_stat_steal() {
        let before = parse_proc_stat(
            "cpu  177360 0 22373 79087 2036 0 138 392 0 0\ncpu0 100 0 10 100 0 0 0 0 0 0\ncpu1 100 0 10 100 0 0 0 5 0 0\nintr 1 2\n",
        );
        assert_eq!(before.len(), 2);
        assert_eq!(
            before[&1],
            CpuTime {
                total: 215,
                steal: 5
            }
        );
        let after =
            parse_proc_stat("cpu0 150 0 20 130 0 0 0 0 0 0\ncpu1 150 0 20 130 0 0 0 15 0 0\n");
        let (b, a) = (
            Counters {
                stat: before,
                ..Counters::default()
            },
            Counters {
                stat: after,
                ..Counters::default()
            },
        );
        assert_eq!(b.steal_percent(&a, 0), Some(0.0));
        // 10 of 100 ticks stolen.
        assert_eq!(b.steal_percent(&a, 1), Some(10.0));
        assert_eq!(b.steal_percent(&a, 2), None);
        // Counters that went backwards (a CPU hot-plugged) give no figure.
        assert_eq!(a.steal_percent(&b, 1), None);
    }

    #[test]
    fn interrupts_by_cpu() {
        let v = parse_interrupts(INTERRUPTS);
        assert_eq!(v.len(), 5);
        assert_eq!(v[1].irq, Some(36));
        assert_eq!(v[1].name, "virtio1-req.0");
        assert_eq!(v[1].counts[&1], 65909);
        assert_eq!(v[3].irq, None);
        assert_eq!(v[3].label, "LOC");
        assert_eq!(v[3].name, "Local timer interrupts");
        assert_eq!(v[0].name, "ACPI:Ged");
        assert_eq!(v[4].counts.len(), 1);
        let before = Counters {
            irqs: v,
            ..Counters::default()
        };
        let after = Counters {
            irqs: parse_interrupts(&INTERRUPTS.replace("1496", "1536")),
            ..Counters::default()
        };
        let fired = before.device_irqs(&after, 0);
        assert_eq!(fired.len(), 1);
        assert_eq!((fired[0].irq, fired[0].count), (41, 40));
        assert_eq!(fired[0].name, "virtio3-rx");
        assert!(before.device_irqs(&after, 1).is_empty());
    }

    #[test]
    fn task_stats() {
        // A name with a space and a parenthesis; a FIFO 50 thread on CPU 1.
        let line = "7529 (no (alloc) x) R 7000 7528 7000 0 -1 4194560 100 0 0 0 371541 12 0 0 -51 0 3 0 1000 100000 500 18446744073709551615 1 1 0 0 0 0 0 0 0 0 0 0 17 1 50 1 0 0 0 0 0 0 0 0 0 0 0\n";
        let t = parse_task_stat(line).unwrap();
        assert_eq!(t.tid, 7529);
        assert_eq!(t.comm, "no (alloc) x");
        assert_eq!(t.ppid, 7000);
        assert_eq!(t.ticks, 371_553);
        assert_eq!((t.cpu, t.rt_priority, t.policy), (1, 50, 1));
        assert_eq!(rt_policy_name(t.policy), Some("FIFO"));
        assert_eq!(rt_policy_name(0), None);
        assert!(parse_task_stat("garbage").is_none());
        assert!(parse_task_stat("1 (x) R 0").is_none());
        // Its share of a CPU between two readings 2 s apart: 1 s of 2 = 50 %.
        let mut before = Counters {
            t_ns: 0,
            ..Counters::default()
        };
        before.rt_tasks.insert((7528, 7529), t.clone());
        let mut after = Counters {
            t_ns: 2_000_000_000,
            ..Counters::default()
        };
        let hz = clock_ticks();
        after.rt_tasks.insert(
            (7528, 7529),
            TaskStat {
                ticks: t.ticks + hz,
                ..t
            },
        );
        let v = before.rt_tasks(&after);
        assert_eq!(v.len(), 1);
        assert_eq!((v[0].pid, v[0].tid, v[0].priority), (7528, 7529, 50));
        assert_eq!(v[0].policy, "FIFO");
        assert!((v[0].cpu_percent - 50.0).abs() < 1e-9);
    }

    #[test]
    fn kernel_and_capabilities() {
        assert!(is_preempt_rt("#1 SMP PREEMPT_RT Thu", None));
        assert!(is_preempt_rt("#1 SMP", Some("1\n")));
        assert!(!is_preempt_rt("#1 SMP PREEMPT_DYNAMIC @0", Some("0")));
        assert_eq!(
            isolation_params("quiet isolcpus=1 nohz_full=1 irqaffinity=0 psi=1"),
            vec!["isolcpus=1", "nohz_full=1", "irqaffinity=0"]
        );
        let st = "Name:\tx\nCapEff:\t0000000000804000\n";
        assert_eq!(has_capability(st, CAP_IPC_LOCK), Some(true));
        assert_eq!(has_capability(st, CAP_SYS_NICE), Some(true));
        assert_eq!(
            has_capability("CapEff:\t0000000000000000\n", CAP_SYS_NICE),
            Some(false)
        );
        assert_eq!(has_capability("Name: x\n", CAP_SYS_NICE), None);
        assert_eq!(locked_kib("VmLck:\t    1024 kB\n"), Some(1024));
        assert_eq!(locked_kib("VmLck:\t       0 kB\n"), Some(0));
        assert_eq!(locked_kib("VmPin: 0 kB\n"), None);
    }
}
