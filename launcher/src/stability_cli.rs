//! `microhand stability`: Llewellyn's absolute stability criterion and the transparency of the
//! one-DOF master-slave two-port (paper eqs. 28-37), for the configured `[stability]` parameters
//! with optional overrides.
//!
//! Why a command: the criterion decides which motion scales Kp the teleop service accepts, so an
//! operator or integrator must be able to see the verdict, its margin, the largest stable Kp and
//! the delay margin before changing the dynamics or the network. The analysis itself lives in
//! [`microhand_teleop::stability`]; this module only gathers the parameters and prints.

use anyhow::Context;
use microhand_teleop::stability::{TwoPort, Verdict, omega_text};
use microhand_types::config::Config;
use serde_json::{Value, json};
use std::io::Write;

/// Frequencies of the transparency table, rad/s: 0.1 to 10^4, two per decade.
pub fn transparency_omegas() -> Vec<f64> {
    (-2..=8).map(|k| 10_f64.powf(f64::from(k) / 2.0)).collect()
}

/// Arguments of `microhand stability`. Every parameter defaults to the configuration
/// (`[stability]`, and `teleop.motion_scale` for Kp); all values in SI units.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct StabilityArgs {
    /// Mm, master mass, kg.
    #[arg(long)]
    pub mm: Option<f64>,
    /// Bm, master damping, N s/m.
    #[arg(long)]
    pub bm: Option<f64>,
    /// Ms, slave mass, kg.
    #[arg(long)]
    pub ms: Option<f64>,
    /// Bs, slave damping, N s/m.
    #[arg(long)]
    pub bs: Option<f64>,
    /// Kc, slave position controller stiffness, N/m.
    #[arg(long)]
    pub kc: Option<f64>,
    /// Kf, force feedback scale.
    #[arg(long)]
    pub kf: Option<f64>,
    /// Kp, motion scale (default teleop.motion_scale).
    #[arg(long)]
    pub kp: Option<f64>,
    /// T1, delay master to slave, s.
    #[arg(long)]
    pub t1: Option<f64>,
    /// T2, delay slave to master, s.
    #[arg(long)]
    pub t2: Option<f64>,
    /// Also find the largest round-trip delay T1 + T2 that keeps absolute stability.
    #[arg(long)]
    pub max_delay: bool,
    /// Also print |Zh| and its phase against frequency for free motion and hard contact.
    #[arg(long)]
    pub transparency: bool,
    /// Print one JSON object instead of the report.
    #[arg(long)]
    pub json: bool,
}

impl StabilityArgs {
    /// The two-port of the configuration with the overrides applied.
    pub fn two_port(&self, cfg: &Config) -> TwoPort {
        let base = TwoPort::from_config(&cfg.stability, cfg.teleop.motion_scale);
        TwoPort {
            mm: self.mm.unwrap_or(base.mm),
            bm: self.bm.unwrap_or(base.bm),
            ms: self.ms.unwrap_or(base.ms),
            bs: self.bs.unwrap_or(base.bs),
            kc: self.kc.unwrap_or(base.kc),
            kf: self.kf.unwrap_or(base.kf),
            kp: self.kp.unwrap_or(base.kp),
            t1: self.t1.unwrap_or(base.t1),
            t2: self.t2.unwrap_or(base.t2),
        }
    }
}

/// A finite number as JSON, `null` otherwise (infinite limits are flagged separately).
fn num(x: f64) -> Value {
    if x.is_finite() { json!(x) } else { Value::Null }
}

/// Runs the analysis and writes the report (or JSON) to `out`. Returns whether the loop is
/// absolutely stable; `Err` for invalid parameters or output errors.
pub fn run(args: &StabilityArgs, cfg: &Config, out: &mut dyn Write) -> anyhow::Result<bool> {
    let tp = args.two_port(cfg);
    let verdict = tp.verdict().context("stability analysis")?;
    let eq34 = tp.eq34_cross_check().context("eq. 34 cross-check")?;
    let max_kp = tp.max_stable_kp();
    let max_delay = args.max_delay.then(|| tp.max_delay());
    let table = args
        .transparency
        .then(|| tp.transparency_table(&transparency_omegas()));

    if args.json {
        let mut v = json!({
            "stable": verdict.stable,
            "worst_omega_rad_s": num(verdict.worst_omega_rad_s),
            "worst_at_high_frequency_limit": verdict.worst_omega_rad_s.is_infinite(),
            "margin": verdict.margin,
            "failed_condition": verdict.failed_condition,
            "failed_condition_text": verdict.failed_condition.map(|c| c.describe()),
            "first_violation_omega_rad_s": verdict.first_violation_omega_rad_s,
            "min_re_z11_n_s_m": verdict.min_re_z11,
            "re_z22_n_s_m": verdict.re_z22,
            "max_stable_kp": num(max_kp),
            "max_stable_kp_unbounded": max_kp.is_infinite(),
            "parameters": {
                "Mm": tp.mm, "Bm": tp.bm, "Ms": tp.ms, "Bs": tp.bs, "Kc": tp.kc,
                "Kf": tp.kf, "Kp": tp.kp, "T1": tp.t1, "T2": tp.t2,
                "T": tp.round_trip_delay(), "K": tp.loop_gain(),
            },
            "eq34": eq34,
            "grid_points": verdict.grid_points,
        });
        if let (Some(t), Some(obj)) = (max_delay, v.as_object_mut()) {
            obj.insert("max_delay_s".into(), num(t));
            obj.insert("max_delay_unbounded".into(), json!(t.is_infinite()));
        }
        if let (Some(rows), Some(obj)) = (&table, v.as_object_mut()) {
            obj.insert("transparency".into(), json!(rows));
        }
        writeln!(out, "{v}")?;
        return Ok(verdict.stable);
    }

    write_report(out, &tp, &verdict, max_kp)?;
    writeln!(
        out,
        "Eq. 34 cross-check: the corrected closed form 2 Bm Bs - (K/w)[Bs sin wT + X cos wT + \
         sqrt(Bs^2 + X^2)] (X = Ms w - Kc/w) matches the numeric evaluation to {:.1e} of the \
         scale; eq. 34 as printed (3/2 Bs sin wT) deviates by up to {:.3e} (at w = {:.4} rad/s), \
         gives margin {:.4} and {} ({}).",
        eq34.corrected_max_deviation,
        eq34.printed_max_deviation,
        eq34.printed_max_deviation_omega_rad_s,
        eq34.printed_margin,
        if eq34.printed_stable {
            "accepts"
        } else {
            "rejects"
        },
        if eq34.printed_agrees {
            "same verdict"
        } else {
            "a different verdict: the printed 3/2 comes from a sign slip in Re(z12 z21)"
        },
    )?;
    if let Some(t) = max_delay {
        if t.is_infinite() {
            writeln!(
                out,
                "Largest round-trip delay: unbounded (Kc Kf Kp = 0, the delay does not enter)."
            )?;
        } else if t == 0.0 {
            writeln!(
                out,
                "Largest round-trip delay: none; the loop is not absolutely stable even without \
                 delay."
            )?;
        } else {
            let probe = tp.with_round_trip_delay(t);
            writeln!(
                out,
                "Largest round-trip delay keeping absolute stability: T = {:.6} ms (T1 = {:.6} ms, \
                 T2 = {:.6} ms).",
                t * 1e3,
                probe.t1 * 1e3,
                probe.t2 * 1e3
            )?;
        }
    }
    if let Some(rows) = table {
        writeln!(
            out,
            "Transparency (eqs. 35-37): impedance felt by the operator, Zh = Fh/Vm"
        )?;
        writeln!(
            out,
            "{:>12}  {:>14} {:>10}  {:>14} {:>10}",
            "w rad/s", "free |Zh|", "phase deg", "hard |Zh|", "phase deg"
        )?;
        for r in rows {
            writeln!(
                out,
                "{:>12.3}  {:>14.4} {:>10.2}  {:>14.4} {:>10.2}",
                r.omega_rad_s,
                r.free_magnitude,
                r.free_phase_deg,
                r.hard_magnitude,
                r.hard_phase_deg
            )?;
        }
        writeln!(
            out,
            "(|Zh| in N s/m. Free motion, eq. 36: Zh = Zm, the operator feels only the master. \
             Hard contact, eq. 37: Zh = Zm + Kf Kp Zf e^(-sT); a larger Kf Kp Zf is more \
             transparent.)"
        )?;
    }
    Ok(verdict.stable)
}

fn write_report(
    out: &mut dyn Write,
    tp: &TwoPort,
    v: &Verdict,
    max_kp: f64,
) -> std::io::Result<()> {
    let k = tp.loop_gain();
    writeln!(out, "One-DOF master-slave two-port (eqs. 28-33):")?;
    writeln!(
        out,
        "  Mm = {} kg, Bm = {} N s/m, Ms = {} kg, Bs = {} N s/m, Kc = {} N/m",
        tp.mm, tp.bm, tp.ms, tp.bs, tp.kc
    )?;
    writeln!(
        out,
        "  Kf = {}, Kp = {}, T1 = {} ms, T2 = {} ms (round trip {} ms, loop gain Kc Kf Kp = {} N/m)",
        tp.kf,
        tp.kp,
        tp.t1 * 1e3,
        tp.t2 * 1e3,
        tp.round_trip_delay() * 1e3,
        k
    )?;
    let residues_ok = k >= 0.0 && tp.kc >= 0.0;
    writeln!(
        out,
        "Conditions 1-2: z11 and z22 have their only finite pole at s = 0, residues Kc Kf Kp = {} \
         and Kc = {}: {}",
        k,
        tp.kc,
        if residues_ok { "met" } else { "NOT met" }
    )?;
    writeln!(
        out,
        "Condition 3: min Re z11 = {:.6} N s/m, Re z22 = Bs = {} N s/m; high frequency needs \
         Bm Bs > Kc Kf Kp Ms: {} vs {}",
        v.min_re_z11,
        v.re_z22,
        tp.bm * tp.bs,
        k * tp.ms
    )?;
    if v.stable {
        writeln!(out, "Verdict: ABSOLUTELY STABLE (Llewellyn, eq. 29).")?;
    } else {
        let why = v.failed_condition.map_or("", |c| c.describe());
        writeln!(
            out,
            "Verdict: NOT absolutely stable (Llewellyn, eq. 29): {why}."
        )?;
    }
    writeln!(
        out,
        "  margin {:.6} (normalised, must be > 0), worst at {}",
        v.margin,
        omega_text(v.worst_omega_rad_s)
    )?;
    if let Some(w) = v.first_violation_omega_rad_s {
        writeln!(out, "  condition 3 first fails at {}", omega_text(w))?;
    }
    if max_kp.is_infinite() {
        writeln!(out, "  largest stable Kp: unbounded (Kc Kf = 0)")?;
    } else {
        writeln!(
            out,
            "  largest stable Kp with these parameters: {max_kp:.6}"
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> Config {
        Config::default_description().unwrap()
    }

    fn run_to_string(args: &StabilityArgs) -> (bool, String) {
        let mut buf = Vec::new();
        let ok = run(args, &cfg(), &mut buf).unwrap();
        (ok, String::from_utf8(buf).unwrap())
    }

    #[test]
    fn overrides_apply() {
        let args = StabilityArgs {
            kf: Some(0.0),
            t1: Some(0.01),
            ..StabilityArgs::default()
        };
        let tp = args.two_port(&cfg());
        assert_eq!(tp.kf, 0.0);
        assert_eq!(tp.t1, 0.01);
        assert_eq!(tp.kp, cfg().teleop.motion_scale);
    }

    #[test]
    fn json_has_the_keys() {
        let args = StabilityArgs {
            json: true,
            max_delay: true,
            transparency: true,
            kf: Some(0.005),
            ..StabilityArgs::default()
        };
        let (ok, text) = run_to_string(&args);
        let v: Value = serde_json::from_str(text.trim()).unwrap();
        assert!(ok);
        assert_eq!(v["stable"], json!(true));
        assert!(v["margin"].as_f64().unwrap() > 0.0);
        assert!(v["max_delay_s"].as_f64().unwrap() > 0.0);
        assert_eq!(v["transparency"].as_array().unwrap().len(), 11);
        assert!(v.get("worst_omega_rad_s").is_some());
    }

    #[test]
    fn report_mentions_the_verdict() {
        // Heavy force feedback on a lightly damped loop: Bm Bs = 10 < Kc Kf Kp Ms = 250.
        let args = StabilityArgs {
            mm: Some(0.5),
            bm: Some(2.0),
            ms: Some(1.0),
            bs: Some(5.0),
            kc: Some(1000.0),
            kf: Some(0.5),
            kp: Some(0.5),
            t1: Some(0.001),
            t2: Some(0.001),
            max_delay: true,
            transparency: true,
            ..StabilityArgs::default()
        };
        let (ok, text) = run_to_string(&args);
        assert!(!ok);
        assert!(text.contains("NOT absolutely stable"), "{text}");
        assert!(text.contains("w -> infinity"), "{text}");
        assert!(text.contains("Eq. 34 cross-check"), "{text}");
        assert!(text.contains("Largest round-trip delay: none"), "{text}");
        assert!(text.contains("hard |Zh|"), "{text}");
    }

    #[test]
    fn default_configuration_report() {
        let (ok, text) = run_to_string(&StabilityArgs::default());
        assert_eq!(ok, text.contains("ABSOLUTELY STABLE"), "{text}");
    }

    #[test]
    fn invalid_parameters_are_errors() {
        let args = StabilityArgs {
            mm: Some(0.0),
            ..StabilityArgs::default()
        };
        let mut buf = Vec::new();
        assert!(run(&args, &cfg(), &mut buf).is_err());
    }
}
