//! The processes of a pipeline, in one place: each role's name, CPU class, real-time priority,
//! restart policy and position in the start and stop order.

use core::fmt;
use microhand_types::config::{ChainPlacement, Config, RestartPolicy};
use microhand_types::sample::stage;

/// How far above `pipeline.realtime_priority` the watchdog runs: above every chain process, so
/// that a busy stage never delays detection (validation refuses a chain priority at or above
/// it).
pub use microhand_types::config::WATCHDOG_PRIORITY_OFFSET;

/// One process of the pipeline. Every process is `microhand service <role>`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Role {
    /// Master acquisition: paces the pipeline (eqs. 1-5).
    Master,
    /// Teleoperation mapping (eqs. 25-26).
    Teleop,
    /// Slave inverse kinematics (eqs. 11-21).
    SlaveIk,
    /// Tendon allocation (eq. 27).
    Tendon,
    /// CAN egress: the CANopen master.
    CanEgress,
    /// The simulated drives of one CAN bus (index into `can.bus`).
    DriveSim(u8),
    /// The watchdog: the only source of "motion permitted".
    Watchdog,
}

/// Which CPU set a process is pinned to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CpuClass {
    /// The cycle's critical path (`pipeline.chain_cpus`): master .. CAN egress.
    Chain,
    /// Everything else (`pipeline.support_cpus`): drive simulators, watchdog.
    Support,
}

/// The chain roles in chain order (master = stage 0 .. CAN egress = stage 4).
pub const CHAIN: [Role; 5] = [
    Role::Master,
    Role::Teleop,
    Role::SlaveIk,
    Role::Tendon,
    Role::CanEgress,
];

impl Role {
    /// The role's name: node name suffix, log prefix, status topic, `microhand service <name>`.
    pub fn name(&self) -> RoleName {
        let mut n = RoleName::default();
        match self {
            Role::DriveSim(b) => {
                n.push("drive-sim-");
                n.push_num(u32::from(*b));
            }
            other => n.push(other.base_name()),
        }
        n
    }

    /// The name without a bus index (`drive-sim` for every drive simulator).
    pub const fn base_name(&self) -> &'static str {
        match self {
            Role::Master => "master",
            Role::Teleop => "teleop",
            Role::SlaveIk => "slave-ik",
            Role::Tendon => "tendon",
            Role::CanEgress => "can-egress",
            Role::DriveSim(_) => "drive-sim",
            Role::Watchdog => "watchdog",
        }
    }

    /// Parses a role name (`drive-sim-3` is the simulator of bus 3).
    pub fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "master" => Role::Master,
            "teleop" => Role::Teleop,
            "slave-ik" => Role::SlaveIk,
            "tendon" => Role::Tendon,
            "can-egress" => Role::CanEgress,
            "watchdog" => Role::Watchdog,
            n => Role::DriveSim(n.strip_prefix("drive-sim-")?.parse().ok()?),
        })
    }

    /// Index of the chain stage ([`stage`]: master = 0 .. CAN egress = 4), None off the chain.
    pub const fn chain_stage(&self) -> Option<usize> {
        match self {
            Role::Master => Some(stage::MASTER),
            Role::Teleop => Some(stage::TELEOP),
            Role::SlaveIk => Some(stage::SLAVE_IK),
            Role::Tendon => Some(stage::TENDON),
            Role::CanEgress => Some(stage::EGRESS),
            _ => None,
        }
    }

    /// Which publish stamp of the [`microhand_types::sample::Header`] this process sets: its
    /// chain stage, or [`stage::FEEDBACK`] for a drive simulator (the drives' answer to the
    /// cycle's frames). None for the watchdog.
    pub const fn stamp_index(&self) -> Option<usize> {
        match self {
            Role::DriveSim(_) => Some(stage::FEEDBACK),
            r => r.chain_stage(),
        }
    }

    /// The CPU set the process is pinned to.
    pub const fn cpu_class(&self) -> CpuClass {
        match self.chain_stage() {
            Some(_) => CpuClass::Chain,
            None => CpuClass::Support,
        }
    }

    /// The CPUs this process is pinned to (empty = not pinned): a chain stage on
    /// `pipeline.chain_cpus` (with `chain_placement = "alternate"`, stage k on
    /// `chain_cpus[k mod len]`), the others on `pipeline.support_cpus`.
    pub fn cpus(&self, cfg: &Config) -> Vec<u32> {
        let p = &cfg.pipeline;
        match self.chain_stage() {
            Some(k)
                if p.chain_placement == ChainPlacement::Alternate && !p.chain_cpus.is_empty() =>
            {
                vec![p.chain_cpus[k % p.chain_cpus.len()]]
            }
            Some(_) => p.chain_cpus.clone(),
            None => p.support_cpus.clone(),
        }
    }

    /// The SCHED_FIFO priority (0 = normal scheduling). With `chain_priority_step` = 0 every
    /// pipeline process runs at `realtime_priority`; otherwise priorities fall along the chain
    /// so that a stage polling for its input never delays its producer: master
    /// `realtime_priority + 5 step`, teleop `+ 4 step`, slave IK `+ 3 step`, tendon `+ 2 step`,
    /// CAN egress `+ step` (with `egress_above_chain`: `+ 6 step`, above the chain). A stage
    /// doing its bookkeeping after publishing steps down to `realtime_priority` (see
    /// [`crate::Waiter::hand_over`]). Drive simulators run at `realtime_priority`, the watchdog
    /// [`WATCHDOG_PRIORITY_OFFSET`] above it.
    pub fn priority(&self, cfg: &Config) -> u32 {
        let p = &cfg.pipeline;
        if p.realtime_priority == 0 {
            return 0;
        }
        match self {
            Role::Watchdog => (p.realtime_priority + WATCHDOG_PRIORITY_OFFSET).min(98),
            Role::DriveSim(_) => p.realtime_priority,
            chain => {
                let k = chain.chain_stage().unwrap_or(0);
                if p.chain_priority_step == 0 {
                    return p.realtime_priority;
                }
                let steps = if k >= stage::EGRESS {
                    if p.egress_above_chain { 6 } else { 1 }
                } else {
                    u32::try_from(5 - k).unwrap_or(0)
                };
                p.realtime_priority + steps * p.chain_priority_step
            }
        }
    }

    /// The launcher's restart policy for this process (`[supervision]`).
    pub fn restart_policy(&self, cfg: &Config) -> RestartPolicy {
        let s = &cfg.supervision;
        match self {
            Role::Master => s.master,
            Role::Teleop => s.teleop,
            Role::SlaveIk => s.slave_ik,
            Role::Tendon => s.tendon,
            Role::CanEgress => s.can_egress,
            Role::Watchdog => s.watchdog,
            Role::DriveSim(_) => s.drive_sim,
        }
    }

    /// Every process of a configuration, in start order: the watchdog first; the stages that
    /// wait for input; then the drives and the CAN egress, which starts SYNC (from then on few
    /// processes start, so start-up churn cannot delay a SYNC); the master, which paces
    /// everything, last. With a SocketCAN backend there are no drive simulators.
    pub fn all(cfg: &Config) -> Vec<Role> {
        let mut v = vec![Role::Watchdog, Role::Tendon, Role::SlaveIk, Role::Teleop];
        if cfg.can.backend == microhand_types::config::CanBackend::Sim {
            for b in 0..cfg.can.bus.len() {
                v.push(Role::DriveSim(u8::try_from(b).unwrap_or(u8::MAX)));
            }
        }
        v.push(Role::CanEgress);
        v.push(Role::Master);
        v
    }

    /// Rank in the stop order: master first (the slave holds), then the stages, then the CAN
    /// egress (it quick-stops the drives), then the drives, the watchdog last.
    pub const fn stop_rank(&self) -> u8 {
        match self {
            Role::Master => 0,
            Role::Teleop => 1,
            Role::SlaveIk => 2,
            Role::Tendon => 3,
            Role::CanEgress => 4,
            Role::DriveSim(_) => 5,
            Role::Watchdog => 6,
        }
    }
}

impl fmt::Display for Role {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name().as_str())
    }
}

/// A role's name without allocation (at most 16 bytes: `drive-sim-255`).
#[derive(Clone, Copy, PartialEq, Eq, Default)]
pub struct RoleName {
    buf: [u8; 16],
    len: usize,
}

impl RoleName {
    fn push(&mut self, s: &str) {
        for b in s.bytes() {
            if self.len < self.buf.len() {
                self.buf[self.len] = b;
                self.len += 1;
            }
        }
    }

    fn push_num(&mut self, mut v: u32) {
        let mut digits = [0u8; 10];
        let mut n = 0;
        loop {
            digits[n] = b'0' + (v % 10) as u8;
            n += 1;
            v /= 10;
            if v == 0 {
                break;
            }
        }
        for i in (0..n).rev() {
            if self.len < self.buf.len() {
                self.buf[self.len] = digits[i];
                self.len += 1;
            }
        }
    }

    /// The name.
    pub fn as_str(&self) -> &str {
        core::str::from_utf8(&self.buf[..self.len]).unwrap_or("?")
    }
}

impl fmt::Debug for RoleName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_str(), f)
    }
}

impl fmt::Display for RoleName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::default_description().unwrap()
    }

    #[test]
    fn names_parse_back() {
        for r in Role::all(&cfg()) {
            assert_eq!(Role::parse(r.name().as_str()), Some(r), "{r}");
        }
        assert_eq!(Role::DriveSim(13).name().as_str(), "drive-sim-13");
        assert_eq!(Role::parse("drive-sim-x"), None);
        assert_eq!(Role::parse("egress"), None);
        assert_eq!(Role::parse("slave_ik"), None);
    }

    #[test]
    fn thread_names_fit_the_kernel_limit() {
        // PR_SET_NAME keeps 15 bytes.
        assert!(format!("mh-{}", Role::DriveSim(255).name()).len() <= 16);
        assert!(format!("mh-{}", Role::CanEgress.name()).len() <= 15);
    }

    #[test]
    fn priorities_fall_along_the_chain_below_the_watchdog() {
        let c = cfg();
        let p: Vec<u32> = CHAIN.iter().map(|r| r.priority(&c)).collect();
        for w in p.windows(2) {
            assert!(w[0] > w[1], "{p:?}");
        }
        let wd = Role::Watchdog.priority(&c);
        assert!(p.iter().all(|x| *x < wd), "{p:?} vs watchdog {wd}");
        assert_eq!(Role::DriveSim(0).priority(&c), c.pipeline.realtime_priority);
    }

    #[test]
    fn start_order_has_the_watchdog_first_and_the_master_last() {
        let all = Role::all(&cfg());
        assert_eq!(all.first(), Some(&Role::Watchdog));
        assert_eq!(all.last(), Some(&Role::Master));
        assert_eq!(all.len(), 6 + cfg().can.bus.len());
    }

    #[test]
    fn alternate_placement_spreads_the_chain() {
        let c = cfg()
            .with(|r| {
                r.pipeline.chain_cpus = vec![0, 1];
                r.pipeline.chain_placement = ChainPlacement::Alternate;
            })
            .unwrap();
        assert_eq!(Role::Master.cpus(&c), vec![0]);
        assert_eq!(Role::Teleop.cpus(&c), vec![1]);
        assert_eq!(Role::Watchdog.cpus(&c), c.pipeline.support_cpus);
    }
}
