//! Worst-case bus load per cycle, checked at start: a bus that cannot carry its cycle is refused.
//!
//! Classic CAN, 11-bit identifier, n data bytes: 47 + 8n bits from SOF through the 3-bit
//! interframe space, of which the 34 + 8n bits SOF..CRC are subject to bit stuffing, adding at
//! most ⌊(34 + 8n − 1)/4⌋ stuff bits. So SYNC (DLC 0) costs 55 bit and a 6-byte PDO 115 bit.
//!
//! Per bus and cycle the egress sends one SYNC and one RPDO1 per drive, and every drive answers
//! with one TPDO1: 55 + 230 x drives bit. At 1 Mbit/s and 1 kHz: 2 drives = 51.5 %, 3 drives
//! = 74.5 %, which is over the 70 % planning budget (the rest is headroom for heartbeats, EMCY,
//! SDO and error-frame retransmissions). This runs once at start and may allocate.

use crate::canopen::PDO1_LEN;
use microhand_types::config::Config;

/// Worst-case length of a classic 11-bit data frame with `n` data bytes, in bit times
/// (including stuff bits and the interframe space).
pub const fn frame_bits_worst(n: u8) -> u32 {
    let n = (if n > 8 { 8 } else { n }) as u32;
    47 + 8 * n + (34 + 8 * n - 1) / 4
}

/// Worst-case bits per cycle on a bus with `drives` drives: SYNC + RPDO1 + TPDO1 per drive.
pub const fn cycle_bits_worst(drives: u32) -> u32 {
    frame_bits_worst(0) + drives * 2 * frame_bits_worst(PDO1_LEN as u8)
}

/// The load of one bus.
#[derive(Debug, Clone, PartialEq)]
pub struct BusLoad {
    /// Index into `can.bus`.
    pub bus: usize,
    /// Interface name.
    pub interface: String,
    /// Drives on the bus.
    pub drives: usize,
    /// Worst-case bits per cycle.
    pub bits_per_cycle: u32,
    /// Worst-case bus time per cycle, µs.
    pub us_per_cycle: f64,
    /// Cycle period, µs.
    pub cycle_us: u32,
    /// Worst-case load, 0..1 (may exceed 1 for an impossible configuration).
    pub load: f64,
    /// Budget `can.bus_load_budget`, 0..1.
    pub budget: f64,
}

impl core::fmt::Display for BusLoad {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "can.bus[{}] ({}): {} drives, {:.1} µs per {} µs cycle = {:.1} % worst-case load \
             (budget {:.1} %)",
            self.bus,
            self.interface,
            self.drives,
            self.us_per_cycle,
            self.cycle_us,
            self.load * 100.0,
            self.budget * 100.0
        )
    }
}

/// A bus over its budget.
///
/// Safety reaction: the egress refuses to start (no frame is sent): an overloaded bus delays
/// TPDOs and RPDOs past the cycle, so drives would miss SYNCs and targets unpredictably.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BusLoadError {
    /// Worst-case load above `can.bus_load_budget`. Reaction: egress does not start.
    #[error(
        "can.bus[{bus}] ({interface}): {drives} drives need {us_per_cycle:.1} µs per {cycle_us} µs cycle \
         = {load_pct:.1} % worst-case load > budget {budget_pct:.1} % (can.bus_load_budget); \
         move drives to another bus or lower the rate"
    )]
    OverBudget {
        /// Index into `can.bus`.
        bus: usize,
        /// Interface name.
        interface: String,
        /// Drives on the bus.
        drives: usize,
        /// Worst-case bus time per cycle, µs.
        us_per_cycle: f64,
        /// Cycle period, µs.
        cycle_us: u32,
        /// Worst-case load, percent.
        load_pct: f64,
        /// Budget, percent.
        budget_pct: f64,
    },
}

/// The load of a bus with `drives` drives at `bitrate_bit_s` and a `cycle_us` cycle.
pub fn bus_load(drives: usize, bitrate_bit_s: u32, cycle_us: u32) -> (u32, f64, f64) {
    let bits = cycle_bits_worst(u32::try_from(drives).unwrap_or(u32::MAX / 512));
    let us = f64::from(bits) * 1e6 / f64::from(bitrate_bit_s.max(1));
    (bits, us, us / f64::from(cycle_us.max(1)))
}

/// Checks every bus of the configuration; returns the loads, or the first bus over budget.
pub fn check(cfg: &Config) -> Result<Vec<BusLoad>, BusLoadError> {
    let cycle_us = cfg.pipeline.cycle_period_us;
    let budget = cfg.can.bus_load_budget;
    let mut out = Vec::with_capacity(cfg.can.bus.len());
    for (b, bus) in cfg.can.bus.iter().enumerate() {
        let (bits, us, load) = bus_load(bus.drives.len(), cfg.can.bitrate_bit_s, cycle_us);
        // Compare in tenths of a percent, as displayed, so 70.0 % passes a 0.7 budget exactly.
        if (load * 1000.0).round() > (budget * 1000.0).round() {
            return Err(BusLoadError::OverBudget {
                bus: b,
                interface: bus.interface.clone(),
                drives: bus.drives.len(),
                us_per_cycle: us,
                cycle_us,
                load_pct: load * 100.0,
                budget_pct: budget * 100.0,
            });
        }
        out.push(BusLoad {
            bus: b,
            interface: bus.interface.clone(),
            drives: bus.drives.len(),
            bits_per_cycle: bits,
            us_per_cycle: us,
            cycle_us,
            load,
            budget,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_lengths_of_the_notes() {
        assert_eq!(frame_bits_worst(0), 55);
        assert_eq!(frame_bits_worst(6), 115);
        assert_eq!(frame_bits_worst(8), 135);
        assert_eq!(frame_bits_worst(9), 135);
    }

    #[test]
    fn three_drives_at_1_mbit_1_khz_is_74_5_percent() {
        let (bits, us, load) = bus_load(3, 1_000_000, 1000);
        assert_eq!(bits, 745);
        assert!((us - 745.0).abs() < 1e-9);
        assert!((load - 0.745).abs() < 1e-12);
        let (_, _, two) = bus_load(2, 1_000_000, 1000);
        assert!((two - 0.515).abs() < 1e-12);
    }

    #[test]
    fn default_layout_passes_and_three_drives_fail() {
        let cfg = Config::default_description().unwrap();
        let loads = check(&cfg).unwrap();
        // Seven buses for the instrument arms, two for the endoscope holder.
        assert_eq!(loads.len(), 9);
        assert!(
            loads
                .iter()
                .all(|l| l.drives == 2 && (l.load - 0.515).abs() < 1e-9)
        );

        let cfg = cfg
            .with(|r| {
                let moved = r.can.bus[1].drives.pop().unwrap();
                r.can.bus[0].drives.push(moved);
            })
            .unwrap();
        let e = check(&cfg).unwrap_err();
        let text = e.to_string();
        assert!(text.contains("can.bus[0] (mh0)"), "{text}");
        assert!(text.contains("3 drives"), "{text}");
        assert!(text.contains("745.0 µs per 1000 µs"), "{text}");
        assert!(text.contains("74.5 %"), "{text}");
        assert!(text.contains("70.0 %"), "{text}");
        match e {
            BusLoadError::OverBudget {
                bus,
                drives,
                load_pct,
                ..
            } => {
                assert_eq!((bus, drives), (0, 3));
                assert!((load_pct - 74.5).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn slower_bus_or_cycle_scales() {
        let (_, _, load) = bus_load(2, 500_000, 1000);
        assert!((load - 1.03).abs() < 1e-9);
        let (_, _, load) = bus_load(3, 1_000_000, 2000);
        assert!((load - 0.3725).abs() < 1e-9);
    }
}
