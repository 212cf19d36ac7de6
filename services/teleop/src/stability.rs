//! Two-port stability and transparency of the one-DOF master-slave loop (paper eqs. 28-37).
//!
//! # Why this module exists
//!
//! The paper models one decoupled joint of MicroHand A as a two-port network (eq. 28) and argues,
//! with Llewellyn's absolute stability criterion (eq. 29), that suitable parameters keep the loop
//! stable for *any* passive operator and *any* passive environment. The motion scale Kp enters
//! the loop gain, so a Kp accepted at run time could make the loop potentially unstable. The teleop
//! service therefore calls [`check_motion_scale`] at start and on every change of Kp and refuses a
//! Kp that breaks the criterion; `microhand stability` prints the same analysis.
//!
//! # Model (eqs. 30-33)
//!
//! From eqs. 30-32, with velocities `V = sX`, round trip `T = T1 + T2` and loop gain
//! `K = Kc Kf Kp`, the impedance matrix of eq. 28 is (signs as in `paper-notes.md`: the print of
//! eq. 33 dropped the two minus signs, which cancel in `z12 z21`):
//!
//! ```text
//! z11 = Mm s + Bm + K e^{-sT} / s        z12 = -Kf (Ms s + Bs + Kc/s) e^{-s T2}
//! z21 = -Kc Kp e^{-s T1} / s             z22 = Ms s + Bs + Kc/s
//! ```
//!
//! # Conditions 1-2 (poles), analysed analytically
//!
//! `z22` is rational with a single finite pole at `s = 0`, residue `Kc`. `z11` is not rational
//! (the delay makes `e^{-sT}` transcendental), but `e^{-sT}` is entire and `|e^{-sT}| <= 1` in the
//! closed right half-plane, so `z11` is analytic there except at `s = 0`, where it has a simple
//! pole with residue `K e^0 = Kc Kf Kp`. Hence condition 1 (no right half-plane poles) always
//! holds for this model, and condition 2 (simple imaginary-axis poles with real, non-negative
//! residues) holds iff `Kc Kf Kp >= 0` and `Kc >= 0` (a zero residue means there is no pole).
//! The poles at infinity (`Mm s`, `Ms s`) are simple with positive residues because the masses
//! are required to be positive. For the non-rational `z11`, Llewellyn's criterion is used as in
//! the delayed-teleoperation literature: condition 3 is checked on the imaginary axis, where the
//! delay is just a phase `e^{-jwT}`.
//!
//! # Condition 3 (eq. 29), evaluated numerically
//!
//! With `s = jw`, `Re z22 = Bs`, `Re z11 = Bm - K sin(wT)/w` and the third expression
//! `eta(w) = 2 Re z11 Re z22 - Re(z12 z21) - |z12 z21|` is evaluated from the complex z matrix
//! (using `Re q + |q| = (Im q)^2 / (|q| - Re q)` when `Re q < 0`, which avoids the cancellation
//! at low frequency). It is minimised over a frequency grid, see [`GridSpec`]:
//!
//! * the grid is log-spaced (`points_per_decade`) and, in addition, never lets the phase
//!   `psi(w) = wT - atan2(Bs, X)` (with `X = Ms w - Kc/w`) advance by more than
//!   `2 pi / points_per_phase_cycle` between neighbours, so the delay's oscillation in `w` and
//!   the slave resonance are resolved; extra points are placed around `sqrt(Kc/Ms)`;
//! * it starts at `low_factor` times the smallest characteristic frequency; below that the
//!   analytic limit `eta(0+) = 2 (Bm - K T) Bs - K (Kc T - Bs)^2 / (2 Kc)` is used;
//! * the lowest local minima are refined by golden-section search;
//! * above the tail frequency `w_c` no sampling is needed: writing the expression in the closed
//!   form `eta = 2 Bm Bs - (R/w) (|K| + K cos psi)` with `R = |z22(jw)|` gives the rigorous bound
//!   `eta >= 2 Bm Bs - 2 |K| sup_{w >= w_c} R/w`, and `(R/w)^2` is a convex quadratic in `1/w^2`,
//!   so that supremum is `max(Ms, R(w_c)/w_c)`. When `2 Ms Kc > Bs^2`, `w_c` is put beyond the
//!   point where `R/w` falls below `Ms` and the bound is exact (the delay makes `cos psi = 1`
//!   recur forever, so `2 Bm Bs - 2 K Ms` is the infimum as `w -> oo`); otherwise `w_c` is chosen
//!   so that the bound is conservative by at most [`TAIL_TOLERANCE`] in margin.
//!
//! The high-frequency limit shows a consequence the paper does not spell out: with force
//! feedback (Kf > 0), absolute stability needs `Bm Bs > Kc Kf Kp Ms`, whatever the delay.
//!
//! # Margin
//!
//! [`Verdict::margin`] is `inf_w eta(w) / (2 (|Bm Bs| + |K| Ms))`: dimensionless, at most 1
//! (1 means no coupling, e.g. Kf = 0), positive iff condition 3 holds, and its high-frequency
//! value is `(Bm Bs - K Ms) / (Bm Bs + K Ms)`. The normaliser is the dissipation product plus the
//! high-frequency size of the active coupling, so the margin does not vanish at either end of the
//! frequency axis the way `eta / |z11 z22|` would.
//!
//! # Eq. 34
//!
//! The closed form of the third expression for this model is
//! `eta = 2 Bm Bs - (K/w) [Bs sin wT + X cos wT + sqrt(Bs^2 + X^2)]`, i.e.
//! `Bm Bs >= (K/w) [1/2 Bs sin wT + 1/2 X cos wT + 1/2 sqrt(Bs^2 + X^2)]`. The paper prints
//! `3/2 Bs sin wT` for the first term, which is what one gets by flipping the sign of the
//! `Bs sin wT` term of `Re(z12 z21)`. [`TwoPort::eq34_cross_check`] compares both with the numeric
//! evaluation: the corrected form agrees to rounding; the printed one differs by
//! `2 (K/w) Bs sin wT` (zero for T = 0 or Kf = 0, most conservative at low frequency, where it
//! tends to `2 K Bs T`).
//!
//! # Transparency (eqs. 35-37)
//!
//! [`TwoPort::z_h`] is the impedance felt by the operator for an environment `Ze` (eq. 35);
//! free motion (eq. 36) gives `Zh = Zm`, hard contact (eq. 37) `Zh = Zm + Kf Kp Zf e^{-sT}`.
//!
//! # Time domain (eqs. 30-32)
//!
//! [`TwoPort::simulate`] integrates eqs. 30-32 with delay lines, a passive hand (mass, spring,
//! damper pushed by a bounded force pulse) and a passive spring-damper wall, as a check of the
//! frequency-domain verdict.

use microhand_types::config::Stability;
use nalgebra::Complex;
use serde::Serialize;
use std::f64::consts::PI;

/// Complex number type of the frequency responses.
pub type C64 = Complex<f64>;

/// Largest conservatism of the tail bound, in units of [`Verdict::margin`], when the slave is so
/// damped (`Bs^2 >= 2 Ms Kc`) that the bound cannot be made exact.
pub const TAIL_TOLERANCE: f64 = 1e-6;

/// Relative tolerance of the bisections of [`TwoPort::max_delay`] and
/// [`TwoPort::max_stable_kp`]; the absolute floor of the delay bisection is [`DELAY_ABS_TOL_S`].
pub const BISECTION_REL_TOL: f64 = 1e-6;

/// Absolute floor of the delay bisection tolerance, seconds.
pub const DELAY_ABS_TOL_S: f64 = 1e-9;

/// Number of uniformly spaced delays scanned by [`TwoPort::max_delay`] before bisecting.
pub const DELAY_SCAN_STEPS: usize = 32;

/// Minimum of `sin x / x` (at `x = 4.4934...`), used for `min Re z11` when `K < 0`.
const SINC_MIN: f64 = -0.217_233_628_211_221_7;

/// Errors of the stability analysis.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StabilityError {
    /// A parameter is not finite or outside its physical range.
    #[error("stability parameter {name} = {value} is invalid: {reason}")]
    InvalidParameter {
        /// Parameter name (paper symbol).
        name: &'static str,
        /// The rejected value.
        value: f64,
        /// Why it is rejected.
        reason: &'static str,
    },
    /// The delay is so long relative to the dynamics that the sampled band would be too large.
    #[error(
        "the frequency grid would need about {points} points (limit {limit}): the round-trip delay \
         is too long for the sampled analysis"
    )]
    GridTooLarge {
        /// Estimated number of points.
        points: usize,
        /// The limit of [`GridSpec::max_points`].
        limit: usize,
    },
    /// The motion scale breaks Llewellyn's absolute stability criterion.
    #[error(
        "motion scale Kp = {kp} breaks Llewellyn's absolute stability criterion (eq. 29): margin \
         {margin:.4} at {}; the largest absolutely stable Kp for these [stability] parameters is {}",
        omega_text(*worst_omega_rad_s),
        scale_text(*max_stable_kp)
    )]
    Unstable {
        /// The refused motion scale.
        kp: f64,
        /// Frequency of the worst point (`inf` = the high-frequency limit, 0 = the DC limit).
        worst_omega_rad_s: f64,
        /// Normalised margin (negative or zero here), see [`Verdict::margin`].
        margin: f64,
        /// Largest Kp that keeps the criterion, from [`max_stable_scale`].
        max_stable_kp: f64,
    },
}

/// Human-readable frequency, `w -> oo` and `w -> 0` for the limits.
pub fn omega_text(omega: f64) -> String {
    if omega.is_infinite() {
        "w -> infinity (high-frequency limit)".to_owned()
    } else if omega == 0.0 {
        "w -> 0 (low-frequency limit)".to_owned()
    } else {
        format!("w = {omega:.4} rad/s")
    }
}

fn scale_text(kp: f64) -> String {
    if kp.is_infinite() {
        "unbounded".to_owned()
    } else {
        format!("{kp:.6}")
    }
}

/// The condition of Llewellyn's criterion (eq. 29) that fails first, in the paper's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Condition {
    /// Condition 2: the pole of `z11` at `s = 0` has a negative residue `Kc Kf Kp`.
    Z11Residue,
    /// Condition 2: the pole of `z22` at `s = 0` has a negative residue `Kc`.
    Z22Residue,
    /// Condition 3: `Re z11(jw) < 0` somewhere (eq. 34, first line).
    ReZ11,
    /// Condition 3: `Re z22(jw) = Bs < 0` (eq. 34, second line).
    ReZ22,
    /// Condition 3: `2 Re z11 Re z22 - Re(z12 z21) - |z12 z21| > 0` fails somewhere (eq. 34,
    /// third line).
    Coupling,
}

impl Condition {
    /// Short description for reports.
    pub fn describe(self) -> &'static str {
        match self {
            Self::Z11Residue => "condition 2: residue Kc Kf Kp of z11 at s = 0 is negative",
            Self::Z22Residue => "condition 2: residue Kc of z22 at s = 0 is negative",
            Self::ReZ11 => "condition 3: Re z11(jw) < 0 (Bm <= Kc Kf Kp sin(wT)/w)",
            Self::ReZ22 => "condition 3: Re z22(jw) = Bs < 0",
            Self::Coupling => "condition 3: 2 Re z11 Re z22 - Re(z12 z21) - |z12 z21| <= 0",
        }
    }
}

/// Result of Llewellyn's absolute stability criterion (eq. 29) for one parameter set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Verdict {
    /// Absolutely stable: stable with every passive operator and environment.
    pub stable: bool,
    /// Frequency where the normalised third expression is smallest, rad/s. `f64::INFINITY`
    /// means the infimum is the high-frequency limit (approached, not attained); 0 the DC limit.
    pub worst_omega_rad_s: f64,
    /// `inf_w eta(w) / (2 (|Bm Bs| + |Kc Kf Kp| Ms))`, at most 1; must be > 0 (module docs).
    pub margin: f64,
    /// The first failing condition, `None` when stable.
    pub failed_condition: Option<Condition>,
    /// `min_w Re z11(jw)` (analytic: `Bm - Kc Kf Kp T` for a non-negative loop gain), N s/m.
    pub min_re_z11: f64,
    /// `Re z22(jw) = Bs`, N s/m.
    pub re_z22: f64,
    /// Lowest frequency where the third expression is <= 0, rad/s (`None` when it never is;
    /// 0 for the DC limit).
    pub first_violation_omega_rad_s: Option<f64>,
    /// Start of the analytic tail (module docs), rad/s.
    pub tail_start_rad_s: f64,
    /// Number of sampled frequencies.
    pub grid_points: usize,
}

/// How finely condition 3 is sampled (module docs). The defaults are fine enough that refining
/// changes the margin only at rounding level (see the tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridSpec {
    /// Log spacing: points per decade of frequency.
    pub points_per_decade: u32,
    /// Phase spacing: points per `2 pi` of the phase `psi(w)`.
    pub points_per_phase_cycle: u32,
    /// The grid starts at this factor times the smallest characteristic frequency.
    pub low_factor: f64,
    /// How many of the lowest local minima are refined by golden-section search.
    pub refine_minima: usize,
    /// Refuse ([`StabilityError::GridTooLarge`]) grids larger than this.
    pub max_points: usize,
}

impl Default for GridSpec {
    fn default() -> Self {
        Self {
            points_per_decade: 200,
            points_per_phase_cycle: 64,
            low_factor: 1e-3,
            refine_minima: 8,
            max_points: 4_000_000,
        }
    }
}

impl GridSpec {
    /// The same grid, `factor` times finer in both spacings and with a lower start.
    pub fn finer(&self, factor: u32) -> Self {
        Self {
            points_per_decade: self.points_per_decade.saturating_mul(factor),
            points_per_phase_cycle: self.points_per_phase_cycle.saturating_mul(factor),
            low_factor: self.low_factor / f64::from(factor.max(1)),
            refine_minima: self.refine_minima.saturating_mul(factor as usize),
            max_points: self.max_points.saturating_mul(factor as usize),
        }
    }
}

/// Comparison of the numeric third expression with the closed forms of eq. 34.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Eq34Check {
    /// Largest `|eta_numeric - eta_corrected| / scale` over the grid (rounding level expected).
    pub corrected_max_deviation: f64,
    /// Largest `|eta_numeric - eta_printed| / scale` over the grid.
    pub printed_max_deviation: f64,
    /// Where that largest deviation of the printed form occurs, rad/s.
    pub printed_max_deviation_omega_rad_s: f64,
    /// Normalised margin with the printed `3/2 Bs sin wT` term.
    pub printed_margin: f64,
    /// Verdict of the printed eq. 34 (with the same conditions 1-2).
    pub printed_stable: bool,
    /// Whether the printed eq. 34 gives the same verdict as the numeric criterion.
    pub printed_agrees: bool,
}

/// Operator-side impedance felt at one frequency (eqs. 35-37).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TransparencyPoint {
    /// Frequency, rad/s.
    pub omega_rad_s: f64,
    /// `|Zh|` in free motion (eq. 36), N s/m.
    pub free_magnitude: f64,
    /// Phase of `Zh` in free motion, degrees.
    pub free_phase_deg: f64,
    /// `|Zh|` in hard contact (eq. 37), N s/m.
    pub hard_magnitude: f64,
    /// Phase of `Zh` in hard contact, degrees.
    pub hard_phase_deg: f64,
}

/// The passive human hand of the time-domain check: a mass-spring-damper attached to the master
/// and pushing with a bounded force pulse.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HandModel {
    /// Hand mass moving with the master, kg.
    pub mass_kg: f64,
    /// Hand (arm) stiffness towards its rest position x = 0, N/m.
    pub stiffness_n_m: f64,
    /// Hand damping, N s/m.
    pub damping_n_s_m: f64,
    /// Force of the pulse, N.
    pub pulse_force_n: f64,
    /// Duration of the pulse from t = 0, s.
    pub pulse_duration_s: f64,
}

/// The passive environment of the time-domain check: a spring-damper wall in contact with the
/// slave (`Fe = Ke xs + Be vs`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct WallModel {
    /// Wall stiffness, N/m.
    pub stiffness_n_m: f64,
    /// Wall damping, N s/m.
    pub damping_n_s_m: f64,
}

/// Setup of [`TwoPort::simulate`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SimSetup {
    /// Fixed integration step, also the delay-line resolution, s.
    pub dt_s: f64,
    /// Simulated time, s.
    pub duration_s: f64,
    /// Operator model.
    pub hand: HandModel,
    /// Environment model.
    pub wall: WallModel,
    /// Amplitude (m) above which the run counts as diverged and stops.
    pub divergence_m: f64,
}

impl Default for SimSetup {
    fn default() -> Self {
        Self {
            dt_s: 1e-4,
            duration_s: 4.0,
            hand: HandModel {
                mass_kg: 0.2,
                stiffness_n_m: 100.0,
                damping_n_s_m: 1.0,
                pulse_force_n: 2.0,
                pulse_duration_s: 0.1,
            },
            wall: WallModel {
                stiffness_n_m: 2000.0,
                damping_n_s_m: 2.0,
            },
            divergence_m: 1e3,
        }
    }
}

/// Outcome of [`TwoPort::simulate`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TimeResponse {
    /// Steps integrated (fewer than planned when diverged).
    pub steps: usize,
    /// Largest `|xm|`, m.
    pub peak_master_m: f64,
    /// Largest `|xs|`, m.
    pub peak_slave_m: f64,
    /// Largest `max(|xm|, |xs|)` in the first quarter after the pulse, m.
    pub early_peak_m: f64,
    /// Largest `max(|xm|, |xs|)` in the last quarter of the run, m.
    pub late_peak_m: f64,
    /// `late_peak_m / early_peak_m`: well below 1 for a decaying response, above 1 for growth.
    pub growth: f64,
    /// Largest stored energy (masses, hand and wall springs, controller spring), J.
    pub peak_energy_j: f64,
    /// Stored energy at the end, J.
    pub final_energy_j: f64,
    /// The amplitude exceeded [`SimSetup::divergence_m`] or became non-finite.
    pub diverged: bool,
}

/// One-DOF master-slave two-port (eqs. 28-33), SI units.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TwoPort {
    /// Mm, master mass, kg.
    pub mm: f64,
    /// Bm, master damping, N s/m.
    pub bm: f64,
    /// Ms, slave mass, kg.
    pub ms: f64,
    /// Bs, slave damping, N s/m.
    pub bs: f64,
    /// Kc, slave position controller stiffness, N/m.
    pub kc: f64,
    /// Kf, force feedback scale.
    pub kf: f64,
    /// Kp, position (motion) scale.
    pub kp: f64,
    /// T1, delay master to slave, s.
    pub t1: f64,
    /// T2, delay slave to master, s.
    pub t2: f64,
}

/// The Llewellyn terms at one frequency.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Terms {
    re_z11: f64,
    eta: f64,
}

/// The sampled band of condition 3.
struct Sampled {
    omega: Vec<f64>,
    margin: Vec<f64>,
    tail_start: f64,
    tail_exact: bool,
}

impl TwoPort {
    /// The model of the `[stability]` configuration with motion scale `kp`.
    pub fn from_config(st: &Stability, kp: f64) -> Self {
        Self {
            mm: st.master_mass_kg,
            bm: st.master_damping_n_s_m,
            ms: st.slave_mass_kg,
            bs: st.slave_damping_n_s_m,
            kc: st.controller_stiffness_n_m,
            kf: st.force_scale,
            kp,
            t1: st.delay_master_to_slave_s,
            t2: st.delay_slave_to_master_s,
        }
    }

    /// Round-trip delay `T = T1 + T2`, s: the only way the delays enter condition 3 (the product
    /// `z12 z21` and `z11` carry `e^{-sT}`).
    pub fn round_trip_delay(&self) -> f64 {
        self.t1 + self.t2
    }

    /// Loop gain `K = Kc Kf Kp`, N/m (the residue of `z11` at `s = 0`).
    pub fn loop_gain(&self) -> f64 {
        self.kc * self.kf * self.kp
    }

    /// The same model with round trip `t`, split in the current `T1:T2` ratio (equally when both
    /// are 0).
    pub fn with_round_trip_delay(&self, t: f64) -> Self {
        let total = self.round_trip_delay();
        let share1 = if total > 0.0 { self.t1 / total } else { 0.5 };
        Self {
            t1: t * share1,
            t2: t * (1.0 - share1),
            ..*self
        }
    }

    /// The same model with motion scale `kp`.
    pub fn with_kp(&self, kp: f64) -> Self {
        Self { kp, ..*self }
    }

    /// Checks that every parameter is finite, the masses are positive and the delays are not
    /// negative. Dampings, stiffness and scales may have any sign: the criterion judges them.
    pub fn validate(&self) -> Result<(), StabilityError> {
        let all = [
            ("Mm", self.mm),
            ("Bm", self.bm),
            ("Ms", self.ms),
            ("Bs", self.bs),
            ("Kc", self.kc),
            ("Kf", self.kf),
            ("Kp", self.kp),
            ("T1", self.t1),
            ("T2", self.t2),
        ];
        for (name, value) in all {
            if !value.is_finite() {
                return Err(StabilityError::InvalidParameter {
                    name,
                    value,
                    reason: "not finite",
                });
            }
        }
        for (name, value) in [("Mm", self.mm), ("Ms", self.ms)] {
            if value <= 0.0 {
                return Err(StabilityError::InvalidParameter {
                    name,
                    value,
                    reason: "a mass must be > 0",
                });
            }
        }
        for (name, value) in [("T1", self.t1), ("T2", self.t2)] {
            if value < 0.0 {
                return Err(StabilityError::InvalidParameter {
                    name,
                    value,
                    reason: "a delay must be >= 0",
                });
            }
        }
        Ok(())
    }

    /// The impedance matrix of eq. 33 at `s = j omega` (signs per `paper-notes.md`), row-major:
    /// `[[z11, z12], [z21, z22]]`.
    pub fn z(&self, omega: f64) -> [[C64; 2]; 2] {
        let s = C64::new(0.0, omega);
        let z22 = s * self.ms + self.bs + C64::from(self.kc) / s;
        let z11 = s * self.mm
            + self.bm
            + C64::from(self.loop_gain()) * delay(omega, self.round_trip_delay()) / s;
        let z12 = -z22 * self.kf * delay(omega, self.t2);
        let z21 = -C64::from(self.kc * self.kp) * delay(omega, self.t1) / s;
        [[z11, z12], [z21, z22]]
    }

    /// The third expression of eq. 29 at `omega`, from the complex z matrix.
    pub fn llewellyn_eta(&self, omega: f64) -> f64 {
        self.terms(omega).eta
    }

    fn terms(&self, omega: f64) -> Terms {
        let [[z11, z12], [z21, z22]] = self.z(omega);
        let q = z12 * z21;
        let modulus = q.norm();
        // Re q + |q|, without the cancellation of two huge numbers when Re q << 0 (low w).
        let re_plus_abs = if q.re >= 0.0 {
            q.re + modulus
        } else if modulus - q.re > 0.0 {
            q.im * q.im / (modulus - q.re)
        } else {
            0.0
        };
        Terms {
            re_z11: z11.re,
            eta: 2.0 * z11.re * z22.re - re_plus_abs,
        }
    }

    /// The corrected closed form of the third expression (eq. 34 re-derived, module docs):
    /// `2 Bm Bs - (K/w) [Bs sin wT + X cos wT + sqrt(Bs^2 + X^2)]`, `X = Ms w - Kc/w`, evaluated
    /// without cancellation. Valid for `K >= 0`.
    pub fn eta_closed_form(&self, omega: f64) -> f64 {
        let k = self.loop_gain();
        let phi = omega * self.round_trip_delay();
        let x = self.ms * omega - self.kc / omega;
        let r = self.bs.hypot(x);
        let (sin_phi, cos_phi) = phi.sin_cos();
        // X cos phi + R, rewritten for X < 0 as Bs^2/(R + |X|) + 2 |X| sin^2(phi/2).
        let x_cos_plus_r = if x >= 0.0 {
            x * cos_phi + r
        } else {
            let half = (0.5 * phi).sin();
            self.bs * self.bs / (r - x) - 2.0 * x * half * half
        };
        2.0 * self.bm * self.bs - k / omega * (self.bs * sin_phi + x_cos_plus_r)
    }

    /// The third line of eq. 34 as printed (`3/2 Bs sin wT`), as `2 Bm Bs - (K/w)[...]`.
    pub fn eta_printed_eq34(&self, omega: f64) -> f64 {
        let k = self.loop_gain();
        let phi = omega * self.round_trip_delay();
        self.eta_closed_form(omega) - 2.0 * k / omega * self.bs * phi.sin()
    }

    /// The normaliser of [`Verdict::margin`]: `2 (|Bm Bs| + |Kc Kf Kp| Ms)`.
    pub fn margin_scale(&self) -> f64 {
        2.0 * ((self.bm * self.bs).abs() + self.loop_gain().abs() * self.ms)
    }

    fn normalise(&self, eta: f64) -> f64 {
        let d = self.margin_scale();
        if d > 0.0 {
            eta / d
        } else if eta < 0.0 {
            -1.0
        } else {
            0.0
        }
    }

    /// `|z22(jw)| / w = sqrt(Bs^2/w^2 + (Ms - Kc/w^2)^2)`.
    fn r_over_omega(&self, omega: f64) -> f64 {
        (self.bs / omega).hypot(self.ms - self.kc / (omega * omega))
    }

    /// `d psi / d w`, where `psi = wT - atan2(Bs, X)`.
    fn psi_rate(&self, omega: f64) -> f64 {
        let x = self.ms * omega - self.kc / omega;
        let dx = (self.ms + self.kc / (omega * omega)).abs();
        let den = self.bs * self.bs + x * x;
        let theta_rate = if den > 0.0 {
            self.bs.abs() * dx / den
        } else {
            f64::INFINITY
        };
        self.round_trip_delay() + theta_rate
    }

    /// Smallest and largest characteristic frequency of the model, rad/s.
    fn characteristic_band(&self) -> (f64, f64) {
        let k = self.loop_gain().abs();
        let t = self.round_trip_delay();
        let candidates = [
            (self.kc.abs() / self.ms).sqrt(),
            self.bs.abs() / self.ms,
            self.bm.abs() / self.mm,
            if self.bs != 0.0 {
                self.kc.abs() / self.bs.abs()
            } else {
                0.0
            },
            (k / self.mm).sqrt(),
            if self.bm != 0.0 {
                k / self.bm.abs()
            } else {
                0.0
            },
            if t > 0.0 { 1.0 / t } else { 0.0 },
        ];
        let mut lo = f64::INFINITY;
        let mut hi = 0.0_f64;
        for c in candidates {
            if c.is_finite() && c > 0.0 {
                lo = lo.min(c);
                hi = hi.max(c);
            }
        }
        if lo.is_infinite() {
            (1.0, 1.0)
        } else {
            (lo, hi)
        }
    }

    /// Start of the analytic tail and whether the tail bound is exact (module docs).
    fn tail_start(&self) -> (f64, bool) {
        let (_, hi) = self.characteristic_band();
        let disc = 2.0 * self.ms * self.kc - self.bs * self.bs;
        if disc > 0.0 && self.kc > 0.0 {
            // (R/w)^2 - Ms^2 = u (Bs^2 - 2 Ms Kc + Kc^2 u), u = 1/w^2: <= 0 beyond Kc/sqrt(disc).
            (1.25 * self.kc / disc.sqrt(), true)
        } else {
            // (R/w)/Ms - 1 ~ (Bs^2 - 2 Ms Kc)/(2 Ms^2 w^2): choose w so that it is tiny.
            let excess = (-disc).max(0.0) / (2.0 * self.ms * self.ms * TAIL_TOLERANCE);
            (excess.sqrt().max(10.0 * hi), false)
        }
    }

    /// Samples the normalised third expression over the grid (module docs).
    fn sample(&self, spec: &GridSpec) -> Result<Sampled, StabilityError> {
        let (lo_char, _) = self.characteristic_band();
        let w_lo = spec.low_factor.max(f64::MIN_POSITIVE) * lo_char;
        let (tail, tail_exact) = self.tail_start();
        let w_c = tail.max(10.0 * w_lo);
        let ppd = f64::from(spec.points_per_decade.max(4));
        let ppc = f64::from(spec.points_per_phase_cycle.max(4));
        let estimate = (w_c / w_lo).log10() * ppd
            + (w_c - w_lo) * self.round_trip_delay() * ppc / (2.0 * PI)
            + 64.0;
        if estimate.is_nan() || estimate > spec.max_points as f64 {
            return Err(StabilityError::GridTooLarge {
                points: if estimate.is_finite() {
                    estimate as usize
                } else {
                    usize::MAX
                },
                limit: spec.max_points,
            });
        }
        let ratio = 10_f64.powf(1.0 / ppd) - 1.0;
        let dpsi = 2.0 * PI / ppc;
        let mut omega = Vec::with_capacity(estimate as usize + 64);
        let mut w = w_lo;
        while w < w_c {
            omega.push(w);
            let log_step = w * ratio;
            let step0 = log_step.min(dpsi / self.psi_rate(w));
            let step = step0.min(dpsi / self.psi_rate(w + step0));
            // Guard against a zero step from an infinite rate (Bs = 0 at X = 0).
            w += step.max(w * 1e-9);
            if omega.len() > spec.max_points {
                return Err(StabilityError::GridTooLarge {
                    points: omega.len(),
                    limit: spec.max_points,
                });
            }
        }
        omega.push(w_c);
        // Points around the slave resonance sqrt(Kc/Ms), where the phase of z22 turns by pi.
        if self.kc > 0.0 {
            let wr = (self.kc / self.ms).sqrt();
            let half_width = (self.bs.abs() / (2.0 * self.ms)).max(wr * 1e-9);
            for i in -16_i32..=16 {
                let wi = wr + f64::from(i) * half_width / 4.0;
                if wi > w_lo && wi < w_c {
                    omega.push(wi);
                }
            }
            omega.sort_by(f64::total_cmp);
            omega.dedup();
        }
        let margin = omega
            .iter()
            .map(|&w| self.normalise(self.terms(w).eta))
            .collect();
        Ok(Sampled {
            omega,
            margin,
            tail_start: w_c,
            tail_exact,
        })
    }

    /// Golden-section minimum of the normalised third expression on `[a, b]`.
    fn golden_min(&self, mut a: f64, mut b: f64) -> (f64, f64) {
        let g = 0.5 * (5_f64.sqrt() - 1.0);
        let f = |w: f64| self.normalise(self.terms(w).eta);
        let mut c = b - g * (b - a);
        let mut d = a + g * (b - a);
        let mut fc = f(c);
        let mut fd = f(d);
        for _ in 0..200 {
            if (b - a) <= 1e-13 * b {
                break;
            }
            if fc < fd {
                b = d;
                d = c;
                fd = fc;
                c = b - g * (b - a);
                fc = f(c);
            } else {
                a = c;
                c = d;
                fc = fd;
                d = a + g * (b - a);
                fd = f(d);
            }
        }
        if fc < fd { (c, fc) } else { (d, fd) }
    }

    /// Llewellyn's criterion (eq. 29) with the default grid.
    pub fn verdict(&self) -> Result<Verdict, StabilityError> {
        self.verdict_with(&GridSpec::default())
    }

    /// Llewellyn's criterion (eq. 29): conditions 1-2 analytically, condition 3 numerically
    /// (module docs for the grid, the limits and the margin).
    pub fn verdict_with(&self, spec: &GridSpec) -> Result<Verdict, StabilityError> {
        self.validate()?;
        let k = self.loop_gain();
        let t = self.round_trip_delay();
        let sampled = self.sample(spec)?;

        // Condition 3 on the grid, then the lowest local minima refined.
        let n = sampled.omega.len();
        let mut minima: Vec<usize> = (0..n)
            .filter(|&i| {
                let m = sampled.margin[i];
                (i == 0 || m <= sampled.margin[i - 1]) && (i + 1 == n || m <= sampled.margin[i + 1])
            })
            .collect();
        minima.sort_by(|&a, &b| sampled.margin[a].total_cmp(&sampled.margin[b]));
        minima.truncate(spec.refine_minima.max(1));
        let mut worst = (f64::NAN, f64::INFINITY);
        for i in minima {
            let a = sampled.omega[i.saturating_sub(1)];
            let b = sampled.omega[(i + 1).min(n - 1)];
            let (w, m) = if b > a {
                self.golden_min(a, b)
            } else {
                (sampled.omega[i], sampled.margin[i])
            };
            let (w, m) = if sampled.margin[i] < m {
                (sampled.omega[i], sampled.margin[i])
            } else {
                (w, m)
            };
            if m < worst.1 {
                worst = (w, m);
            }
        }

        // Low-frequency limit (below the grid).
        let low_limit = if k == 0.0 {
            Some(self.normalise(2.0 * self.bm * self.bs))
        } else if k > 0.0 && self.kc > 0.0 {
            let d = self.kc * t - self.bs;
            Some(self.normalise(2.0 * (self.bm - k * t) * self.bs - k * d * d / (2.0 * self.kc)))
        } else {
            None
        };
        if let Some(m) = low_limit
            && m < worst.1
        {
            worst = (0.0, m);
        }

        // High-frequency tail, analytic bound.
        let w_c = sampled.tail_start;
        let sup_r = self.ms.max(self.r_over_omega(w_c));
        let tail_margin = self.normalise(2.0 * self.bm * self.bs - 2.0 * k.abs() * sup_r);
        if tail_margin < worst.1 {
            let at = if sampled.tail_exact && self.r_over_omega(w_c) <= self.ms {
                f64::INFINITY
            } else {
                w_c
            };
            worst = (at, tail_margin);
        }

        let min_re_z11 = if k >= 0.0 {
            self.bm - k * t
        } else {
            self.bm + k.abs() * t * SINC_MIN
        };
        let coupling_ok = worst.1 > 0.0;
        let failed_condition = if k < 0.0 {
            Some(Condition::Z11Residue)
        } else if self.kc < 0.0 {
            Some(Condition::Z22Residue)
        } else if min_re_z11 < 0.0 {
            Some(Condition::ReZ11)
        } else if self.bs < 0.0 {
            Some(Condition::ReZ22)
        } else if !coupling_ok {
            Some(Condition::Coupling)
        } else {
            None
        };

        let first_violation_omega_rad_s = if coupling_ok {
            None
        } else if low_limit.is_some_and(|m| m <= 0.0) {
            Some(0.0)
        } else if let Some(i) = sampled.margin.iter().position(|&m| m <= 0.0) {
            if i == 0 {
                Some(sampled.omega[0])
            } else {
                let (mut a, mut b) = (sampled.omega[i - 1], sampled.omega[i]);
                for _ in 0..60 {
                    let mid = 0.5 * (a + b);
                    if self.normalise(self.terms(mid).eta) <= 0.0 {
                        b = mid;
                    } else {
                        a = mid;
                    }
                }
                Some(b)
            }
        } else {
            Some(self.first_violation_in_tail(spec, w_c))
        };

        Ok(Verdict {
            stable: failed_condition.is_none(),
            worst_omega_rad_s: worst.0,
            margin: worst.1,
            failed_condition,
            min_re_z11,
            re_z22: self.bs,
            first_violation_omega_rad_s,
            tail_start_rad_s: w_c,
            grid_points: n,
        })
    }

    /// Where condition 3 first fails above the tail start `w_c`, when only the tail bound is
    /// negative: the grid rule is continued for at most `max_points` steps (and 1000 `w_c`),
    /// then the crossing is bisected. Returns `w_c` (a lower bound) when nothing is found.
    fn first_violation_in_tail(&self, spec: &GridSpec, w_c: f64) -> f64 {
        let ppd = f64::from(spec.points_per_decade.max(4));
        let ratio = 10_f64.powf(1.0 / ppd) - 1.0;
        let dpsi = 2.0 * PI / f64::from(spec.points_per_phase_cycle.max(4));
        let f = |w: f64| self.normalise(self.terms(w).eta);
        let mut prev = w_c;
        let mut w = w_c;
        for _ in 0..spec.max_points.min(1_000_000) {
            let step0 = (w * ratio).min(dpsi / self.psi_rate(w));
            w += step0.min(dpsi / self.psi_rate(w + step0)).max(w * 1e-9);
            if w > 1e3 * w_c {
                break;
            }
            if f(w) <= 0.0 {
                let (mut a, mut b) = (prev, w);
                for _ in 0..60 {
                    let mid = 0.5 * (a + b);
                    if f(mid) <= 0.0 {
                        b = mid;
                    } else {
                        a = mid;
                    }
                }
                return b;
            }
            prev = w;
        }
        w_c
    }

    /// Compares the numeric third expression with the corrected closed form and with eq. 34 as
    /// printed, on the default grid (module docs).
    pub fn eq34_cross_check(&self) -> Result<Eq34Check, StabilityError> {
        let spec = GridSpec::default();
        let verdict = self.verdict_with(&spec)?;
        let sampled = self.sample(&spec)?;
        let k = self.loop_gain();
        let t = self.round_trip_delay();
        let d = self.margin_scale().max(f64::MIN_POSITIVE);
        let mut corrected_max = 0.0_f64;
        let mut printed_max = 0.0_f64;
        let mut printed_at = 0.0;
        let mut printed_min = f64::INFINITY;
        for &w in &sampled.omega {
            let numeric = self.terms(w).eta;
            let corrected = self.eta_closed_form(w);
            let printed = self.eta_printed_eq34(w);
            corrected_max = corrected_max.max((numeric - corrected).abs() / d);
            let dev = (numeric - printed).abs() / d;
            if dev > printed_max {
                printed_max = dev;
                printed_at = w;
            }
            printed_min = printed_min.min(self.normalise(printed));
        }
        if k > 0.0 && self.kc > 0.0 {
            // eta(0+) of the printed form: the extra -2 (K/w) Bs sin wT tends to -2 K Bs T.
            let dd = self.kc * t - self.bs;
            let eta0 = 2.0 * (self.bm - k * t) * self.bs - k * dd * dd / (2.0 * self.kc);
            printed_min = printed_min.min(self.normalise(eta0 - 2.0 * k * self.bs * t));
        }
        // Above the tail start the extra term is bounded by 2 |K| |Bs| / w_c.
        let w_c = sampled.tail_start;
        let sup_r = self.ms.max(self.r_over_omega(w_c));
        let tail =
            2.0 * self.bm * self.bs - 2.0 * k.abs() * sup_r - 2.0 * k.abs() * self.bs.abs() / w_c;
        printed_min = printed_min.min(self.normalise(tail));
        let others_ok = !matches!(
            verdict.failed_condition,
            Some(
                Condition::Z11Residue | Condition::Z22Residue | Condition::ReZ11 | Condition::ReZ22
            )
        );
        let printed_stable = others_ok && printed_min > 0.0;
        Ok(Eq34Check {
            corrected_max_deviation: corrected_max,
            printed_max_deviation: printed_max,
            printed_max_deviation_omega_rad_s: printed_at,
            printed_margin: printed_min,
            printed_stable,
            printed_agrees: printed_stable == verdict.stable,
        })
    }

    /// Largest round-trip delay `T = T1 + T2` (split in the current ratio) such that every delay
    /// in `[0, T]` keeps absolute stability: the delay margin, s.
    ///
    /// The criterion depends on the delays only through `T`. `T` is scanned at
    /// [`DELAY_SCAN_STEPS`] uniform points up to `Bm / (Kc Kf Kp)` (beyond which
    /// `Re z11(0+) = Bm - K T < 0`), then the first stable-unstable bracket is bisected until its
    /// width is below `max(DELAY_ABS_TOL_S, BISECTION_REL_TOL * T)`; the stable end is returned.
    /// Returns 0 when even `T = 0` is not absolutely stable (or the parameters are invalid), and
    /// `f64::INFINITY` when the loop gain is 0 (no delayed coupling). A delay whose analysis
    /// fails (e.g. [`StabilityError::GridTooLarge`]) counts as not certified.
    pub fn max_delay(&self) -> f64 {
        let certified = |t: f64| {
            self.with_round_trip_delay(t)
                .verdict()
                .is_ok_and(|v| v.stable)
        };
        if !certified(0.0) {
            return 0.0;
        }
        let k = self.loop_gain();
        if k == 0.0 {
            return f64::INFINITY;
        }
        // k > 0 here (k < 0 fails condition 2 at T = 0), and bm > 0 (Re z11 >= 0 at T = 0).
        let t_hi = self.bm / k;
        let mut lo = 0.0;
        let mut hi = t_hi;
        for i in 1..=DELAY_SCAN_STEPS {
            let t = t_hi * i as f64 / DELAY_SCAN_STEPS as f64;
            if certified(t) {
                lo = t;
            } else {
                hi = t;
                break;
            }
        }
        while hi - lo > DELAY_ABS_TOL_S.max(BISECTION_REL_TOL * lo) {
            let mid = 0.5 * (lo + hi);
            if certified(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    }

    /// Largest motion scale Kp (other parameters fixed) that keeps absolute stability.
    ///
    /// The criterion is monotone in Kp >= 0: `eta = 2 Bm Bs - (R/w) K (1 + cos psi)` decreases
    /// with `K = Kc Kf Kp` at every frequency and `min Re z11 = Bm - K T` too, so bisection
    /// (tolerance [`BISECTION_REL_TOL`]) between 0 and `min(Bm Bs / (Kc Kf Ms), Bm / (Kc Kf T))`
    /// (both unstable) is exact. Returns 0 when even Kp = 0 is not stable, `f64::INFINITY` when
    /// Kp does not enter the loop (`Kc Kf = 0`).
    pub fn max_stable_kp(&self) -> f64 {
        let certified = |kp: f64| self.with_kp(kp).verdict().is_ok_and(|v| v.stable);
        if !certified(0.0) {
            return 0.0;
        }
        let per_kp = self.kc * self.kf;
        if per_kp == 0.0 {
            return f64::INFINITY;
        }
        if per_kp < 0.0 {
            return 0.0;
        }
        let mut hi = self.bm * self.bs / (per_kp * self.ms);
        let t = self.round_trip_delay();
        if t > 0.0 {
            hi = hi.min(self.bm / (per_kp * t));
        }
        let mut lo = 0.0;
        for _ in 0..200 {
            if hi - lo <= BISECTION_REL_TOL * hi {
                break;
            }
            let mid = 0.5 * (lo + hi);
            if certified(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        lo
    }

    /// Master impedance `Zm = Mm s + Bm` at `s = j omega`.
    pub fn z_m(&self, omega: f64) -> C64 {
        C64::new(self.bm, self.mm * omega)
    }

    /// Slave impedance `Zs = Ms s + Bs`.
    pub fn z_s(&self, omega: f64) -> C64 {
        C64::new(self.bs, self.ms * omega)
    }

    /// Controller impedance `Zf = Kc / s`.
    pub fn z_f(&self, omega: f64) -> C64 {
        C64::from(self.kc) / C64::new(0.0, omega)
    }

    /// Impedance felt by the operator, `Zh = Fh / Vm`, for an environment `Ze = Fe / Vs` (eq. 35):
    /// `Zh = Zm + Kf Kp Ze Zf e^{-sT} / (Ze + Zs + Zf)`.
    pub fn z_h(&self, omega: f64, z_e: C64) -> C64 {
        let zf = self.z_f(omega);
        self.z_m(omega)
            + z_e * zf * (self.kf * self.kp) * delay(omega, self.round_trip_delay())
                / (z_e + self.z_s(omega) + zf)
    }

    /// Free motion, `Ze -> 0` (eq. 36): `Zh = Zm`; the operator feels only the master.
    pub fn z_h_free_motion(&self, omega: f64) -> C64 {
        self.z_m(omega)
    }

    /// Hard contact, `Ze -> oo` (eq. 37): `Zh = Zm + Kf Kp Zf e^{-sT}`.
    pub fn z_h_hard_contact(&self, omega: f64) -> C64 {
        self.z_m(omega)
            + self.z_f(omega) * (self.kf * self.kp) * delay(omega, self.round_trip_delay())
    }

    /// `|Zh|` and phase for free motion and hard contact at each frequency (eqs. 36-37).
    pub fn transparency_table(&self, omegas: &[f64]) -> Vec<TransparencyPoint> {
        omegas
            .iter()
            .map(|&w| {
                let free = self.z_h_free_motion(w);
                let hard = self.z_h_hard_contact(w);
                TransparencyPoint {
                    omega_rad_s: w,
                    free_magnitude: free.norm(),
                    free_phase_deg: free.arg().to_degrees(),
                    hard_magnitude: hard.norm(),
                    hard_phase_deg: hard.arg().to_degrees(),
                }
            })
            .collect()
    }

    /// Integrates eqs. 30-32 with a passive hand on the master and a spring-damper wall on the
    /// slave (semi-implicit Euler at `dt_s`, delays as ring buffers of `round(T/dt)` steps).
    ///
    /// The hand adds `Fh = F_pulse(t) - Kh xm - Bh vm - Mh am` (passive apart from the bounded
    /// pulse); the wall gives `Fe = Ke xs + Be vs`. The equilibrium after the pulse is `x = 0`,
    /// so a decaying response has `growth << 1` and an unstable loop `growth >> 1` or diverges.
    pub fn simulate(&self, setup: &SimSetup) -> Result<TimeResponse, StabilityError> {
        self.validate()?;
        let checks = [
            ("dt", setup.dt_s, setup.dt_s > 0.0),
            ("duration", setup.duration_s, setup.duration_s > 0.0),
            ("hand mass", setup.hand.mass_kg, setup.hand.mass_kg >= 0.0),
            (
                "hand stiffness",
                setup.hand.stiffness_n_m,
                setup.hand.stiffness_n_m >= 0.0,
            ),
            (
                "hand damping",
                setup.hand.damping_n_s_m,
                setup.hand.damping_n_s_m >= 0.0,
            ),
            ("pulse force", setup.hand.pulse_force_n, true),
            (
                "pulse duration",
                setup.hand.pulse_duration_s,
                setup.hand.pulse_duration_s >= 0.0,
            ),
            (
                "wall stiffness",
                setup.wall.stiffness_n_m,
                setup.wall.stiffness_n_m >= 0.0,
            ),
            (
                "wall damping",
                setup.wall.damping_n_s_m,
                setup.wall.damping_n_s_m >= 0.0,
            ),
            ("divergence", setup.divergence_m, setup.divergence_m > 0.0),
        ];
        for (name, value, ok) in checks {
            if !value.is_finite() || !ok {
                return Err(StabilityError::InvalidParameter {
                    name,
                    value,
                    reason: "simulation setup must be finite and passive",
                });
            }
        }
        let steps_f = (setup.duration_s / setup.dt_s).ceil();
        if steps_f.is_nan() || steps_f > 1e9 {
            return Err(StabilityError::InvalidParameter {
                name: "duration",
                value: setup.duration_s,
                reason: "more than 1e9 steps",
            });
        }
        let steps = steps_f as usize;
        let dt = setup.dt_s;
        let mut line1 = DelayLine::new((self.t1 / dt).round() as usize);
        let mut line2 = DelayLine::new((self.t2 / dt).round() as usize);
        let (h, e) = (setup.hand, setup.wall);
        let m_master = self.mm + h.mass_kg;
        let pulse_end = h.pulse_duration_s;
        let window = ((setup.duration_s - pulse_end) / 4.0).max(dt);
        let (mut xm, mut vm, mut xs, mut vs) = (0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
        let mut out = TimeResponse {
            steps: 0,
            peak_master_m: 0.0,
            peak_slave_m: 0.0,
            early_peak_m: 0.0,
            late_peak_m: 0.0,
            growth: 0.0,
            peak_energy_j: 0.0,
            final_energy_j: 0.0,
            diverged: false,
        };
        for step in 0..steps {
            let t = step as f64 * dt;
            let f_pulse = if t < pulse_end { h.pulse_force_n } else { 0.0 };
            let xm_delayed = line1.push(xm);
            let fe = e.stiffness_n_m * xs + e.damping_n_s_m * vs;
            let fe_delayed = line2.push(fe);
            // eq. 30 with the hand's passive impedance moved to the left-hand side.
            let am = (f_pulse
                - h.stiffness_n_m * xm
                - (h.damping_n_s_m + self.bm) * vm
                - self.kf * fe_delayed)
                / m_master;
            // eqs. 31-32.
            let fs = self.kc * (self.kp * xm_delayed - xs);
            let a_s = (fs - self.bs * vs - fe) / self.ms;
            vm += am * dt;
            xm += vm * dt;
            vs += a_s * dt;
            xs += vs * dt;
            out.steps = step + 1;
            let amplitude = xm.abs().max(xs.abs());
            let spring = self.kp * xm - xs;
            let energy = 0.5
                * (m_master * vm * vm
                    + h.stiffness_n_m * xm * xm
                    + self.ms * vs * vs
                    + e.stiffness_n_m * xs * xs
                    + self.kc.abs() * spring * spring);
            out.peak_master_m = out.peak_master_m.max(xm.abs());
            out.peak_slave_m = out.peak_slave_m.max(xs.abs());
            out.peak_energy_j = out.peak_energy_j.max(energy);
            out.final_energy_j = energy;
            let t_next = t + dt;
            if t_next >= pulse_end && t_next < pulse_end + window {
                out.early_peak_m = out.early_peak_m.max(amplitude);
            }
            if t_next >= setup.duration_s - window {
                out.late_peak_m = out.late_peak_m.max(amplitude);
            }
            if !amplitude.is_finite() || amplitude > setup.divergence_m {
                out.diverged = true;
                out.late_peak_m = if amplitude.is_finite() {
                    amplitude
                } else {
                    f64::INFINITY
                };
                break;
            }
        }
        out.growth = if out.early_peak_m > 0.0 {
            out.late_peak_m / out.early_peak_m
        } else if out.late_peak_m > 0.0 {
            f64::INFINITY
        } else {
            0.0
        };
        Ok(out)
    }
}

/// `e^{-j omega t}`.
fn delay(omega: f64, t: f64) -> C64 {
    let (s, c) = (omega * t).sin_cos();
    C64::new(c, -s)
}

/// A fixed delay of `n` samples (preallocated ring buffer).
struct DelayLine {
    buf: Vec<f64>,
    head: usize,
}

impl DelayLine {
    fn new(n: usize) -> Self {
        Self {
            buf: vec![0.0; n],
            head: 0,
        }
    }

    /// Pushes `x` and returns the sample pushed `n` calls ago (0 before that).
    fn push(&mut self, x: f64) -> f64 {
        match self.buf.get_mut(self.head) {
            None => x,
            Some(slot) => {
                let out = std::mem::replace(slot, x);
                self.head = (self.head + 1) % self.buf.len();
                out
            }
        }
    }
}

/// Checks a motion scale Kp against Llewellyn's criterion for the `[stability]` parameters.
///
/// The teleop service calls this at start and on every run-time change of Kp and refuses a Kp
/// for which it returns an error: [`StabilityError::Unstable`] names the worst frequency, the
/// margin and the largest stable Kp ([`max_stable_scale`]).
pub fn check_motion_scale(st: &Stability, kp: f64) -> Result<Verdict, StabilityError> {
    let verdict = TwoPort::from_config(st, kp).verdict()?;
    if verdict.stable {
        Ok(verdict)
    } else {
        Err(StabilityError::Unstable {
            kp,
            worst_omega_rad_s: verdict.worst_omega_rad_s,
            margin: verdict.margin,
            max_stable_kp: max_stable_scale(st),
        })
    }
}

/// Largest motion scale Kp that keeps the `[stability]` loop absolutely stable (bisection, see
/// [`TwoPort::max_stable_kp`]).
pub fn max_stable_scale(st: &Stability) -> f64 {
    TwoPort::from_config(st, 0.0).max_stable_kp()
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;

    fn default_port() -> TwoPort {
        let cfg = Config::default_description().unwrap();
        TwoPort::from_config(&cfg.stability, cfg.teleop.motion_scale)
    }

    /// The first `[stability]` defaults of the project: heavy force feedback on a lightly
    /// damped loop (Bm Bs = 10 < Kc Kf Kp Ms = 250).
    fn heavy_feedback() -> TwoPort {
        TwoPort {
            mm: 0.5,
            bm: 2.0,
            ms: 1.0,
            bs: 5.0,
            kc: 1000.0,
            kf: 0.5,
            kp: 0.5,
            t1: 0.001,
            t2: 0.001,
        }
    }

    /// `tp` as a `[stability]` section (other fields from the built-in configuration).
    fn section(tp: &TwoPort) -> Stability {
        let mut st = Config::default_description().unwrap().stability;
        st.master_mass_kg = tp.mm;
        st.master_damping_n_s_m = tp.bm;
        st.slave_mass_kg = tp.ms;
        st.slave_damping_n_s_m = tp.bs;
        st.controller_stiffness_n_m = tp.kc;
        st.force_scale = tp.kf;
        st.delay_master_to_slave_s = tp.t1;
        st.delay_slave_to_master_s = tp.t2;
        st
    }

    /// A set with force feedback that the criterion accepts.
    fn damped() -> TwoPort {
        TwoPort {
            mm: 0.5,
            bm: 20.0,
            ms: 1.0,
            bs: 50.0,
            kc: 1000.0,
            kf: 0.05,
            kp: 0.5,
            t1: 0.001,
            t2: 0.001,
        }
    }

    /// Long delay, little master damping: clearly unstable.
    fn unstable() -> TwoPort {
        TwoPort {
            bm: 0.1,
            t1: 0.05,
            t2: 0.05,
            ..heavy_feedback()
        }
    }

    fn brute_force_min(tp: &TwoPort, lo: f64, hi: f64, n: usize) -> f64 {
        (0..n)
            .map(|i| lo * (hi / lo).powf(i as f64 / (n - 1) as f64))
            .map(|w| tp.normalise(tp.llewellyn_eta(w)))
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn z_matrix_matches_notes_signs() {
        let tp = damped();
        let w = 7.0;
        let [[z11, z12], [z21, z22]] = tp.z(w);
        let s = C64::new(0.0, w);
        let t = tp.round_trip_delay();
        let e = |x: f64| (-s * x).exp();
        let k = tp.loop_gain();
        assert!((z11 - (s * tp.mm + tp.bm + e(t) * k / s)).norm() < 1e-12);
        let z22_ref = s * tp.ms + tp.bs + tp.kc / s;
        assert!((z22 - z22_ref).norm() < 1e-12);
        assert!((z12 + z22_ref * tp.kf * e(tp.t2)).norm() < 1e-12);
        assert!((z21 + e(tp.t1) * tp.kc * tp.kp / s).norm() < 1e-12);
        // Re z11 = Bm - K sin(wT)/w (eq. 34, first line).
        assert!((z11.re - (tp.bm - k * (w * t).sin() / w)).abs() < 1e-12);
    }

    #[test]
    fn default_config_is_stable_over_the_motion_scale_range() {
        let cfg = Config::default_description().unwrap();
        let v = check_motion_scale(&cfg.stability, cfg.teleop.motion_scale).unwrap();
        assert!(v.stable && v.margin > 0.0, "{v:?}");
        for kp in cfg.teleop.motion_scale_range {
            check_motion_scale(&cfg.stability, kp).unwrap();
        }
        assert!(max_stable_scale(&cfg.stability) > cfg.teleop.motion_scale_range[1]);
        // The configured delays are well inside the delay margin.
        let tp = default_port();
        assert!(tp.max_delay() > 10.0 * tp.round_trip_delay());
    }

    #[test]
    fn heavy_force_feedback_breaks_the_high_frequency_limit() {
        let tp = heavy_feedback();
        let v = tp.verdict().unwrap();
        // Bm Bs = 10 < Kc Kf Kp Ms = 250: the high-frequency limit breaks condition 3.
        assert!(!v.stable, "{v:?}");
        assert_eq!(v.failed_condition, Some(Condition::Coupling));
        assert!(v.worst_omega_rad_s.is_infinite());
        let expected = (10.0 - 250.0) / (10.0 + 250.0);
        assert!((v.margin - expected).abs() < 1e-12, "{}", v.margin);
        assert!((v.min_re_z11 - (2.0 - 250.0 * 0.002)).abs() < 1e-12);
        let first = v.first_violation_omega_rad_s.unwrap();
        assert!(tp.llewellyn_eta(first * 1.0001) <= 0.0 && tp.llewellyn_eta(first * 0.999) > 0.0);
        let st = section(&tp);
        let err = check_motion_scale(&st, 0.5).unwrap_err();
        let text = err.to_string();
        assert!(text.contains("Kp = 0.5"), "{text}");
        assert!(text.contains("largest absolutely stable Kp"), "{text}");
        // Here the high-frequency limit binds: Kp_max = Bm Bs / (Kc Kf Ms) = 0.02.
        let kp_max = max_stable_scale(&st);
        assert!((kp_max - 0.02).abs() < 1e-6, "{kp_max}");
        assert!(check_motion_scale(&st, kp_max).is_ok());
        assert!(check_motion_scale(&st, kp_max * 1.001).is_err());
    }

    #[test]
    fn force_feedback_off_or_small_is_stable() {
        // The paper's MicroHand A has no force sensor: Kf = 0 decouples the ports.
        let mut st = section(&heavy_feedback());
        st.force_scale = 0.0;
        for kp in [0.1, 0.5, 1.0] {
            let v = check_motion_scale(&st, kp).unwrap();
            assert!((v.margin - 1.0).abs() < 1e-12);
        }
        assert!(max_stable_scale(&st).is_infinite());
        // With a little force feedback the whole Kp range 0.1..1 is accepted.
        st.force_scale = 0.005;
        for kp in [0.1, 0.5, 1.0] {
            check_motion_scale(&st, kp).unwrap();
        }
    }

    #[test]
    fn damped_set_is_stable_and_matches_brute_force() {
        let tp = damped();
        let v = tp.verdict().unwrap();
        assert!(v.stable, "{v:?}");
        assert!(v.margin > 0.0 && v.margin <= 1.0);
        // An independent dense scan over a wide band never goes below the reported infimum.
        let brute = brute_force_min(&tp, 1e-3, 1e6, 400_000);
        assert!(brute >= v.margin - 1e-9, "{brute} {}", v.margin);
        assert!(brute - v.margin < 1e-3, "{brute} {}", v.margin);
    }

    #[test]
    fn obviously_unstable_set_is_rejected() {
        let v = unstable().verdict().unwrap();
        assert!(!v.stable);
        assert_eq!(v.failed_condition, Some(Condition::ReZ11));
        assert!(v.margin < 0.0);
        assert!(v.first_violation_omega_rad_s.is_some());
    }

    #[test]
    fn refining_the_grid_keeps_the_verdict() {
        let cases = [
            default_port(),
            heavy_feedback(),
            damped(),
            unstable(),
            TwoPort {
                kf: 0.0,
                ..default_port()
            },
            TwoPort {
                bs: 80.0,
                kc: 500.0,
                ..damped()
            },
            // Heavily damped slave (Bs^2 > 2 Ms Kc): the conservative tail.
            TwoPort {
                bs: 100.0,
                kc: 100.0,
                ..damped()
            },
            // Lightly damped resonance.
            TwoPort {
                bs: 0.5,
                kf: 0.001,
                ..damped()
            },
            TwoPort {
                t1: 0.02,
                t2: 0.01,
                ..damped()
            },
        ];
        for tp in cases {
            let coarse = tp.verdict().unwrap();
            let fine = tp.verdict_with(&GridSpec::default().finer(4)).unwrap();
            assert_eq!(coarse.stable, fine.stable, "{tp:?}");
            assert_eq!(coarse.failed_condition, fine.failed_condition, "{tp:?}");
            assert!(
                (coarse.margin - fine.margin).abs() < 1e-7,
                "{tp:?}: {} vs {}",
                coarse.margin,
                fine.margin
            );
        }
    }

    #[test]
    fn near_boundary_is_resolved() {
        let tp = damped();
        let t_max = tp.max_delay();
        for factor in [0.999, 1.001] {
            let probe = tp.with_round_trip_delay(t_max * factor);
            let coarse = probe.verdict().unwrap();
            let fine = probe.verdict_with(&GridSpec::default().finer(4)).unwrap();
            assert_eq!(coarse.stable, fine.stable);
        }
    }

    #[test]
    fn max_delay_is_consistent_with_the_verdict() {
        for tp in [
            damped(),
            TwoPort {
                t1: 0.0,
                t2: 0.0,
                ..damped()
            },
        ] {
            let t_max = tp.max_delay();
            assert!(t_max.is_finite() && t_max > 0.0, "{t_max}");
            let below = tp.with_round_trip_delay(t_max * (1.0 - 1e-4));
            let above = tp.with_round_trip_delay(t_max * (1.0 + 1e-4));
            assert!(below.verdict().unwrap().stable);
            assert!(!above.verdict().unwrap().stable);
            assert!(tp.with_round_trip_delay(t_max).verdict().unwrap().stable);
            // Every shorter delay is stable too (delay margin).
            for i in 0..20 {
                let t = t_max * f64::from(i) / 20.0;
                assert!(tp.with_round_trip_delay(t).verdict().unwrap().stable, "{t}");
            }
        }
        // Equal split when both delays are zero; ratio kept otherwise.
        let tp = TwoPort {
            t1: 0.0,
            t2: 0.0,
            ..damped()
        }
        .with_round_trip_delay(0.01);
        assert!((tp.t1 - 0.005).abs() < 1e-15 && (tp.t2 - 0.005).abs() < 1e-15);
        let tp = TwoPort {
            t1: 0.003,
            t2: 0.001,
            ..damped()
        }
        .with_round_trip_delay(0.008);
        assert!((tp.t1 - 0.006).abs() < 1e-15 && (tp.t2 - 0.002).abs() < 1e-15);
        // Not stable without delay: 0.
        assert_eq!(heavy_feedback().max_delay(), 0.0);
    }

    #[test]
    fn kf_zero_decouples() {
        let tp = TwoPort {
            kf: 0.0,
            t1: 0.5,
            t2: 0.5,
            ..default_port()
        };
        let v = tp.verdict().unwrap();
        assert!(v.stable);
        assert!((v.margin - 1.0).abs() < 1e-12);
        assert!(tp.max_delay().is_infinite());
        assert!(tp.max_stable_kp().is_infinite());
        // Transparency: without force feedback the operator feels only the master (eqs. 36-37).
        let w = 3.0;
        assert!((tp.z_h_hard_contact(w) - tp.z_m(w)).norm() < 1e-12);
        // No damping: not absolutely stable (lossless, eta = 0).
        let lossless = TwoPort { bs: 0.0, ..tp };
        assert!(!lossless.verdict().unwrap().stable);
    }

    #[test]
    fn residue_conditions() {
        let v = TwoPort {
            kf: -0.1,
            ..damped()
        }
        .verdict()
        .unwrap();
        assert_eq!(v.failed_condition, Some(Condition::Z11Residue));
        let v = TwoPort {
            kc: -10.0,
            kf: 0.0,
            ..damped()
        }
        .verdict()
        .unwrap();
        assert_eq!(v.failed_condition, Some(Condition::Z22Residue));
        let v = TwoPort {
            bs: -1.0,
            kf: 0.0,
            ..damped()
        }
        .verdict()
        .unwrap();
        assert_eq!(v.failed_condition, Some(Condition::ReZ22));
        assert!(
            TwoPort {
                mm: 0.0,
                ..damped()
            }
            .verdict()
            .is_err()
        );
        assert!(
            TwoPort {
                t1: f64::NAN,
                ..damped()
            }
            .verdict()
            .is_err()
        );
    }

    #[test]
    fn eq34_corrected_form_matches_numeric() {
        for tp in [default_port(), heavy_feedback(), damped(), unstable()] {
            let c = tp.eq34_cross_check().unwrap();
            assert!(c.corrected_max_deviation < 1e-9, "{c:?}");
            assert!(c.printed_max_deviation > 1e-6, "{c:?}");
        }
        // Printed and corrected forms coincide without delay.
        let tp = TwoPort {
            t1: 0.0,
            t2: 0.0,
            ..damped()
        };
        for w in [0.1, 3.0, 31.0, 1000.0] {
            assert!((tp.eta_printed_eq34(w) - tp.eta_closed_form(w)).abs() < 1e-9);
        }
        let c = tp.eq34_cross_check().unwrap();
        assert!(c.printed_max_deviation < 1e-9);
        assert!(c.printed_agrees);
    }

    #[test]
    fn kp_monotone_and_max_stable_kp() {
        let tp = damped();
        let kp_max = tp.max_stable_kp();
        assert!(kp_max > tp.kp, "{kp_max}");
        assert!(tp.with_kp(kp_max).verdict().unwrap().stable);
        assert!(!tp.with_kp(kp_max * 1.0001).verdict().unwrap().stable);
        let mut last = f64::INFINITY;
        for i in 0..10 {
            let m = tp
                .with_kp(kp_max * f64::from(i) / 5.0)
                .verdict()
                .unwrap()
                .margin;
            assert!(m <= last + 1e-12);
            last = m;
        }
    }

    #[test]
    fn transparency_eq35_limits() {
        let tp = damped();
        for w in [0.5, 5.0, 50.0] {
            // eq. 35 equals the port impedance from the z parameters.
            let [[z11, z12], [z21, z22]] = tp.z(w);
            let ze = C64::new(30.0, 2.0);
            let from_z = z11 - z12 * z21 / (ze + z22);
            assert!((tp.z_h(w, ze) - from_z).norm() < 1e-9 * from_z.norm());
            // eq. 36 and eq. 37 as the limits of eq. 35.
            assert!((tp.z_h(w, C64::new(0.0, 0.0)) - tp.z_h_free_motion(w)).norm() < 1e-12);
            let hard = tp.z_h(w, C64::new(1e12, 0.0));
            assert!((hard - tp.z_h_hard_contact(w)).norm() < 1e-6 * hard.norm());
        }
        let table = tp.transparency_table(&[1.0, 10.0]);
        assert_eq!(table.len(), 2);
        assert!((table[0].free_magnitude - tp.z_m(1.0).norm()).abs() < 1e-12);
    }

    #[test]
    fn time_domain_accepted_parameters_stay_bounded() {
        for tp in [damped(), default_port()] {
            accepted_stays_bounded(&tp);
        }
    }

    fn accepted_stays_bounded(tp: &TwoPort) {
        assert!(tp.verdict().unwrap().stable, "{tp:?}");
        let setups = [
            SimSetup::default(),
            SimSetup {
                wall: WallModel {
                    stiffness_n_m: 20_000.0,
                    damping_n_s_m: 0.0,
                },
                ..SimSetup::default()
            },
            SimSetup {
                hand: HandModel {
                    mass_kg: 2.0,
                    stiffness_n_m: 0.0,
                    damping_n_s_m: 0.0,
                    ..SimSetup::default().hand
                },
                ..SimSetup::default()
            },
        ];
        for setup in setups {
            let r = tp.simulate(&setup).unwrap();
            assert!(!r.diverged, "{r:?}");
            assert!(r.growth < 0.5, "{r:?}");
            assert!(r.peak_energy_j.is_finite());
        }
    }

    #[test]
    fn time_domain_rejected_parameters_grow() {
        let tp = unstable();
        assert!(!tp.verdict().unwrap().stable);
        let r = tp.simulate(&SimSetup::default()).unwrap();
        assert!(r.diverged || r.growth > 100.0, "{r:?}");
    }

    #[test]
    fn delay_line_delays() {
        let mut line = DelayLine::new(3);
        let out: Vec<f64> = (1..=6).map(|i| line.push(f64::from(i))).collect();
        assert_eq!(out, vec![0.0, 0.0, 0.0, 1.0, 2.0, 3.0]);
        let mut none = DelayLine::new(0);
        assert_eq!(none.push(4.0), 4.0);
    }
}
