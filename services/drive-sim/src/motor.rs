//! The DC servo motor with gear head behind one simulated drive, in motor-shaft units.
//!
//! J θ'' = τ − b θ' − c sgn(θ') with inertia J, viscous friction b, Coulomb friction c (sticking
//! when |τ| ≤ c at rest) and the amplifier's torque limit on τ. Integrated with semi-implicit
//! (symplectic) Euler, `substeps` per cycle: v += a h, then θ += v h, which stays stable for the
//! stiff PD loop where explicit Euler would gain energy.
//!
//! The drive's position loop is a PD on the **encoder** position (quantised to counts), as a real
//! drive sees it: τ = kp (θ_ref − θ_enc) + kd (ω_ref − ω), gains in N m/rad and N m s/rad of the
//! motor shaft. In CSP the target arrives once per cycle; the drive interpolates it linearly over
//! the cycle (as with 0x60C2 interpolation time period = cycle) and uses the interpolated slope
//! as velocity feed-forward ω_ref, so a ramp is followed with a small, bounded error.

use microhand_types::config::DriveSim as DriveSimParams;

/// What the power stage does during one cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Drive {
    /// Operation enabled: PD position loop towards a target moving linearly from `from_rad`
    /// to `to_rad` over the cycle.
    Position {
        /// Target at the start of the cycle, rad.
        from_rad: f64,
        /// Target at the end of the cycle, rad.
        to_rad: f64,
    },
    /// Quick stop active: brake at the torque limit to standstill (the quick-stop ramp).
    Brake,
    /// Power stage off (disabled, fault): no torque, friction stops the motor.
    Off,
}

/// Motor state and parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Motor {
    /// Shaft angle, rad.
    pub pos_rad: f64,
    /// Shaft speed, rad/s.
    pub vel_rad_s: f64,
    /// Torque applied in the last substep, N m.
    pub torque_n_m: f64,
    inertia: f64,
    viscous: f64,
    coulomb: f64,
    torque_limit: f64,
    kp: f64,
    kd: f64,
    substeps: u32,
    rad_per_count: f64,
}

impl Motor {
    /// A motor at rest at `pos_rad`. `rad_per_count` is the encoder resolution.
    pub fn new(p: &DriveSimParams, rad_per_count: f64, pos_rad: f64) -> Self {
        Self {
            pos_rad,
            vel_rad_s: 0.0,
            torque_n_m: 0.0,
            inertia: p.inertia_kg_m2,
            viscous: p.viscous_friction_n_m_s,
            coulomb: p.coulomb_friction_n_m,
            torque_limit: p.torque_limit_n_m,
            kp: p.kp_n_m_rad,
            kd: p.kd_n_m_s_rad,
            substeps: p.substeps.max(1),
            rad_per_count,
        }
    }

    /// The encoder reading, counts (rounded to the nearest count; saturates at the i32 range).
    pub fn encoder_counts(&self) -> i32 {
        // `as` saturates and maps NaN to 0; NaN cannot occur with validated parameters.
        (self.pos_rad / self.rad_per_count).round() as i32
    }

    /// Advances one cycle of `cycle_s` seconds.
    pub fn advance(&mut self, drive: Drive, cycle_s: f64) {
        let n = self.substeps;
        let h = cycle_s / f64::from(n);
        for k in 0..n {
            let tau = match drive {
                Drive::Position { from_rad, to_rad } => {
                    // Reference and measurement at the same instant, the start of the substep.
                    let frac = f64::from(k) / f64::from(n);
                    let reference = from_rad + (to_rad - from_rad) * frac;
                    let w_ref = (to_rad - from_rad) / cycle_s;
                    let measured = f64::from(self.encoder_counts()) * self.rad_per_count;
                    let t = self.kp * (reference - measured) + self.kd * (w_ref - self.vel_rad_s);
                    t.clamp(-self.torque_limit, self.torque_limit)
                }
                Drive::Brake => {
                    // Torque that stops the shaft in this substep, within the limit.
                    (-self.inertia * self.vel_rad_s / h)
                        .clamp(-self.torque_limit, self.torque_limit)
                }
                Drive::Off => 0.0,
            };
            self.torque_n_m = tau;
            self.integrate(tau, h, drive == Drive::Brake);
        }
    }

    /// One semi-implicit Euler substep. `braking`: a sign change of the speed means the brake
    /// reached standstill within the substep, so the speed is set to exactly zero.
    fn integrate(&mut self, tau: f64, h: f64, braking: bool) {
        let v = self.vel_rad_s;
        if v == 0.0 {
            if tau.abs() <= self.coulomb {
                return; // static friction holds
            }
            let a = (tau - self.coulomb * tau.signum()) / self.inertia;
            self.vel_rad_s = a * h;
        } else {
            let a = (tau - self.viscous * v - self.coulomb * v.signum()) / self.inertia;
            let mut v_new = v + a * h;
            // Friction cannot reverse the motion (it stops it, then sticks while |τ| <= c), and
            // the brake stops at standstill rather than reversing.
            if v_new * v < 0.0 && (braking || tau.abs() <= self.coulomb) {
                v_new = 0.0;
            }
            self.vel_rad_s = v_new;
        }
        self.pos_rad += self.vel_rad_s * h;
    }

    /// True at standstill.
    pub fn stopped(&self) -> bool {
        self.vel_rad_s == 0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use microhand_types::config::Config;

    fn motor() -> Motor {
        let cfg = Config::default_description().unwrap();
        Motor::new(&cfg.drive_sim, core::f64::consts::TAU / 2048.0, 0.0)
    }

    #[test]
    fn holds_still_when_off_and_friction_stops_it() {
        let mut m = motor();
        m.advance(Drive::Off, 1e-3);
        assert_eq!((m.pos_rad, m.vel_rad_s), (0.0, 0.0));
        m.vel_rad_s = 50.0;
        for _ in 0..2000 {
            m.advance(Drive::Off, 1e-3);
        }
        assert!(m.stopped(), "{}", m.vel_rad_s);
    }

    #[test]
    fn brake_stops_within_the_torque_limit() {
        let mut m = motor();
        m.vel_rad_s = 100.0;
        let mut cycles = 0;
        while !m.stopped() && cycles < 100 {
            m.advance(Drive::Brake, 1e-3);
            assert!(m.torque_n_m.abs() <= 0.12 + 1e-12);
            cycles += 1;
        }
        // 100 rad/s at 0.12 N m / 1.5e-6 kg m^2 = 80 000 rad/s^2: 1.25 ms.
        assert!(m.stopped());
        assert_eq!(cycles, 2);
    }

    #[test]
    fn position_loop_settles_on_a_step() {
        let mut m = motor();
        let target = 100.0 * core::f64::consts::TAU / 2048.0;
        for _ in 0..200 {
            m.advance(
                Drive::Position {
                    from_rad: target,
                    to_rad: target,
                },
                1e-3,
            );
        }
        assert!(
            (m.encoder_counts() - 100).abs() <= 1,
            "{}",
            m.encoder_counts()
        );
    }
}
