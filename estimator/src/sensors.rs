//! The sensor model: what an IMU, an onboard AHRS and an external, delayed position system
//! would report about the plant's true state.
//!
//! Called once per simulation tick with the truth, it returns
//! - an IMU sample every call: `gyro = ω + b_g + n_g`, `accel = f_sp + b_a + n_a` (FRD), with
//!   white noise `n` and biases `b` that follow a random walk `b ← b + σ_rw √dt N(0, I)`;
//! - an attitude at the AHRS rate: `R exp(S(n_R))`, `n_R ~ N(0, σ_R² I)` (body frame);
//! - a position fix: sampled at the position rate as `ρ + n_ρ`, dropped with the configured
//!   probability, then held in a fixed-capacity delay line and returned `delay` later, with
//!   its measurement time, exactly as the paper's simulation delays position by 0.1 s.
//!
//! Rates and delays are in simulated time, so the output is a deterministic function of the
//! seed and of the call sequence. Each sensor draws from its own ChaCha8 stream, so changing
//! one sensor's settings does not change another's noise.
//!
//! Sampling happens at calls: a rate above the call rate yields one sample per call, and at
//! most one delayed fix is released per call (call at least at the position rate).

use nalgebra::{Matrix3, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_distr::StandardNormal;
use se3_core::msg::limits;
use se3_core::{RigidBodyState, so3};

use crate::config::SensorParams;
use crate::ring::Ring;

/// Tolerance on simulated times when deciding whether a sample or a release is due, s.
pub const TIME_EPS_S: f64 = 1e-9;

/// One IMU sample (body FRD).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImuReading {
    /// Sample time, s (simulated).
    pub t: f64,
    /// Angular rate, rad/s.
    pub gyro: Vector3<f64>,
    /// Specific force (acceleration minus gravity, in the body frame), m/s².
    pub accel: Vector3<f64>,
}

/// One attitude from the AHRS.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AttitudeReading {
    /// Measurement time, s.
    pub t: f64,
    /// Body (FRD) to NED rotation.
    pub r: Matrix3<f64>,
}

/// One position fix from the external system.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PositionReading {
    /// When the position was measured (not when it was delivered), s.
    pub t_measured: f64,
    /// Position, NED, m.
    pub position: Vector3<f64>,
}

/// What the sensors publish at one call.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorOutput {
    pub imu: ImuReading,
    /// At the AHRS rate, else `None`.
    pub attitude: Option<AttitudeReading>,
    /// The fix measured `delay` ago, when one is due, else `None`.
    pub position: Option<PositionReading>,
}

/// Drift-free sampling schedule: samples at `t0 + n · period`, the first at the first call.
#[derive(Clone, Copy, Debug)]
struct Schedule {
    period: f64,
    t0: Option<f64>,
    n: f64,
}

impl Schedule {
    fn new(period: f64) -> Self {
        Self {
            period,
            t0: None,
            n: 0.0,
        }
    }

    /// Whether a sample is due at `t`; advances past `t` when it is.
    fn due(&mut self, t: f64) -> bool {
        let Some(t0) = self.t0 else {
            self.t0 = Some(t);
            self.n = 1.0;
            return true;
        };
        if t + TIME_EPS_S >= t0 + self.n * self.period {
            // Skip samples missed by calls slower than the rate.
            self.n = ((t + TIME_EPS_S - t0) / self.period).floor() + 1.0;
            true
        } else {
            false
        }
    }
}

/// Each axis of `v` within `±full_scale` (NaN stays NaN: the estimator rejects it).
fn clip(v: &Vector3<f64>, full_scale: f64) -> Vector3<f64> {
    v.map(|x| x.clamp(-full_scale, full_scale))
}

/// Three independent standard normal draws scaled by `std`.
fn gauss3(rng: &mut ChaCha8Rng, std: f64) -> Vector3<f64> {
    let x: f64 = rng.sample(StandardNormal);
    let y: f64 = rng.sample(StandardNormal);
    let z: f64 = rng.sample(StandardNormal);
    Vector3::new(x, y, z) * std
}

/// The noisy, biased, sampled and delayed sensors of one vehicle.
#[derive(Clone, Debug)]
pub struct SensorModel {
    params: SensorParams,
    rng_imu: ChaCha8Rng,
    rng_ahrs: ChaCha8Rng,
    rng_position: ChaCha8Rng,
    gyro_bias: Vector3<f64>,
    accel_bias: Vector3<f64>,
    t_prev: Option<f64>,
    attitude_schedule: Schedule,
    position_schedule: Schedule,
    delay_line: Ring<PositionReading>,
    dropped: u64,
    overflowed: u64,
}

impl SensorModel {
    /// A sensor model with the given parameters; `seed` fixes every noise sequence.
    pub fn new(cfg: &SensorParams, seed: u64) -> Self {
        let stream = |k: u64| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(k);
            rng
        };
        Self {
            params: cfg.clone(),
            rng_imu: stream(1),
            rng_ahrs: stream(2),
            rng_position: stream(3),
            gyro_bias: cfg.gyro_bias_initial_rad_s,
            accel_bias: cfg.accel_bias_initial_m_s2,
            t_prev: None,
            attitude_schedule: Schedule::new(cfg.attitude_period_s),
            position_schedule: Schedule::new(cfg.position_period_s),
            delay_line: Ring::new(cfg.delay_line_capacity),
            dropped: 0,
            overflowed: 0,
        }
    }

    pub fn params(&self) -> &SensorParams {
        &self.params
    }

    /// The true gyro bias now, rad/s (zero when ideal).
    pub fn gyro_bias(&self) -> Vector3<f64> {
        if self.params.ideal {
            Vector3::zeros()
        } else {
            self.gyro_bias
        }
    }

    /// The true accelerometer bias now, m/s² (zero when ideal).
    pub fn accel_bias(&self) -> Vector3<f64> {
        if self.params.ideal {
            Vector3::zeros()
        } else {
            self.accel_bias
        }
    }

    /// Fixes lost to the configured dropout.
    pub fn dropped_count(&self) -> u64 {
        self.dropped
    }

    /// Fixes lost because the delay line was full (calls slower than the position rate).
    pub fn overflow_count(&self) -> u64 {
        self.overflowed
    }

    /// The sensors' output at time `t` (s) for the true state and the true specific force
    /// `f_sp = Rᵀ (v' − g e3)` in the body frame (m/s²). The IMU reads at most its full
    /// scale on an axis (the contract's limits: 16 g, 2000 °/s), as a real one clips.
    pub fn sample(
        &mut self,
        t: f64,
        truth: &RigidBodyState,
        specific_force_body: &Vector3<f64>,
    ) -> SensorOutput {
        let mut out = self.sample_unclipped(t, truth, specific_force_body);
        out.imu.accel = clip(&out.imu.accel, limits::SPECIFIC_FORCE_M_S2);
        out.imu.gyro = clip(&out.imu.gyro, limits::ANGULAR_VELOCITY_RAD_S);
        out
    }

    fn sample_unclipped(
        &mut self,
        t: f64,
        truth: &RigidBodyState,
        specific_force_body: &Vector3<f64>,
    ) -> SensorOutput {
        if self.params.ideal {
            return SensorOutput {
                imu: ImuReading {
                    t,
                    gyro: truth.omega,
                    accel: *specific_force_body,
                },
                attitude: Some(AttitudeReading { t, r: truth.r }),
                position: Some(PositionReading {
                    t_measured: t,
                    position: truth.rho,
                }),
            };
        }
        let p = &self.params;
        if !t.is_finite() {
            // A broken clock must not poison the schedules or the biases: readings stamped
            // with the bad time (which the estimator rejects), nothing sampled.
            return SensorOutput {
                imu: ImuReading {
                    t,
                    gyro: truth.omega + self.gyro_bias,
                    accel: specific_force_body + self.accel_bias,
                },
                attitude: None,
                position: None,
            };
        }
        let dt = match self.t_prev {
            Some(t_prev) if t > t_prev => t - t_prev,
            _ => 0.0,
        };
        if self.t_prev.is_none_or(|t_prev| t > t_prev) {
            self.t_prev = Some(t);
        }

        // IMU: bias random walk b ← b + σ_rw √dt N(0, I), then y = x + b + n.
        let sqrt_dt = dt.sqrt();
        let gyro_noise = gauss3(&mut self.rng_imu, p.gyro_noise_std_rad_s);
        self.gyro_bias += gauss3(&mut self.rng_imu, p.gyro_bias_random_walk_rad_s2 * sqrt_dt);
        let accel_noise = gauss3(&mut self.rng_imu, p.accel_noise_std_m_s2);
        self.accel_bias += gauss3(&mut self.rng_imu, p.accel_bias_random_walk_m_s3 * sqrt_dt);
        let imu = ImuReading {
            t,
            gyro: truth.omega + self.gyro_bias + gyro_noise,
            accel: specific_force_body + self.accel_bias + accel_noise,
        };

        // AHRS: R exp(S(n_R)) at its rate.
        let attitude = if self.attitude_schedule.due(t) {
            let n_r = gauss3(&mut self.rng_ahrs, p.attitude_noise_std_rad);
            Some(AttitudeReading {
                t,
                r: truth.r * so3::exp(&n_r),
            })
        } else {
            None
        };

        // Position: sample, maybe drop, delay.
        if self.position_schedule.due(t) {
            let u: f64 = self.rng_position.random();
            let n_rho = gauss3(&mut self.rng_position, p.position_noise_std_m);
            if u < p.dropout_probability {
                self.dropped += 1;
            } else if self
                .delay_line
                .push(PositionReading {
                    t_measured: t,
                    position: truth.rho + n_rho,
                })
                .is_some()
            {
                self.overflowed += 1;
            }
        }
        let delay = p.position_delay_s;
        let position = match self.delay_line.front() {
            Some(fix) if t + TIME_EPS_S >= fix.t_measured + delay => self.delay_line.pop_front(),
            _ => None,
        };

        SensorOutput {
            imu,
            attitude,
            position,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SensorConfig;

    const TICK_S: f64 = 0.002;

    fn truth_at(t: f64) -> (RigidBodyState, Vector3<f64>) {
        let state = RigidBodyState {
            rho: Vector3::new(t.cos(), t.sin(), 1.5 + t.sin()),
            r: so3::exp(&Vector3::new(0.2 * t.sin(), 0.1 * t.cos(), 0.3 * t)),
            nu: Vector3::new(0.1, 0.2, 0.3),
            omega: Vector3::new(0.5 * t.cos(), -0.2, 0.3),
        };
        (state, Vector3::new(0.1 * t.sin(), 0.0, -9.81))
    }

    fn run(params: &SensorParams, seed: u64, ticks: usize) -> Vec<SensorOutput> {
        let mut model = SensorModel::new(params, seed);
        (0..ticks)
            .map(|k| {
                let t = k as f64 * TICK_S;
                let (state, f_sp) = truth_at(t);
                model.sample(t, &state, &f_sp)
            })
            .collect()
    }

    fn default_params() -> SensorParams {
        SensorConfig::default().validate().expect("defaults valid")
    }

    #[test]
    fn the_same_seed_gives_identical_outputs_and_another_seed_does_not() {
        let p = default_params();
        let a = run(&p, 7, 2000);
        let b = run(&p, 7, 2000);
        let c = run(&p, 8, 2000);
        assert_eq!(a, b);
        assert_ne!(a, c);
        let gyro_differs = a
            .iter()
            .zip(&c)
            .filter(|(x, y)| x.imu.gyro != y.imu.gyro)
            .count();
        assert_eq!(gyro_differs, a.len());
        let fixes_differ = a
            .iter()
            .zip(&c)
            .filter_map(|(x, y)| Some((x.position?, y.position?)))
            .filter(|(x, y)| x.position != y.position)
            .count();
        assert!(fixes_differ > 100, "{fixes_differ}");
    }

    #[test]
    fn a_fix_measured_at_t_appears_exactly_delay_later() {
        let p = default_params();
        let out = run(&p, 1, 1000);
        let mut seen = 0;
        for (k, o) in out.iter().enumerate() {
            let t = k as f64 * TICK_S;
            if let Some(fix) = o.position {
                assert!(
                    (t - fix.t_measured - 0.1).abs() < 1e-9,
                    "fix measured {} seen at {t}",
                    fix.t_measured
                );
                seen += 1;
            }
            if t < 0.1 - 1e-9 {
                assert!(
                    o.position.is_none(),
                    "nothing may arrive before the delay, got one at {t}"
                );
            }
        }
        // Fixes measured at 0, 0.01, …, 1.89 arrive by t = 1.998.
        assert_eq!(seen, 190);
    }

    #[test]
    fn a_delay_that_is_not_a_multiple_of_the_tick_rounds_up_to_the_next_call() {
        let mut c = SensorConfig::default();
        c.position.delay_ms = 7.0;
        let p = c.validate().expect("valid");
        for (k, o) in run(&p, 1, 500).iter().enumerate() {
            if let Some(fix) = o.position {
                let late = k as f64 * TICK_S - fix.t_measured;
                assert!(
                    (0.007 - 1e-9..0.007 + TICK_S).contains(&late),
                    "late by {late}"
                );
            }
        }
    }

    #[test]
    fn a_zero_delay_returns_the_fix_in_the_same_call() {
        let mut c = SensorConfig::default();
        c.position.delay_ms = 0.0;
        let p = c.validate().expect("valid");
        let out = run(&p, 1, 100);
        let fix = out[0].position.expect("first call samples");
        assert_eq!(fix.t_measured, 0.0);
        assert_eq!(out.iter().filter(|o| o.position.is_some()).count(), 20);
    }

    #[test]
    fn outputs_come_at_the_configured_rates() {
        let mut c = SensorConfig::default();
        c.ahrs.rate_hz = 50.0;
        c.position.rate_hz = 100.0;
        c.position.delay_ms = 0.0;
        let p = c.validate().expect("valid");
        let out = run(&p, 3, 5000); // 10 s
        let att: Vec<f64> = out.iter().filter_map(|o| o.attitude.map(|a| a.t)).collect();
        let pos: Vec<f64> = out
            .iter()
            .filter_map(|o| o.position.map(|f| f.t_measured))
            .collect();
        assert_eq!(att.len(), 500);
        assert_eq!(pos.len(), 1000);
        assert!(att.windows(2).all(|w| (w[1] - w[0] - 0.02).abs() < 1e-9));
        assert!(pos.windows(2).all(|w| (w[1] - w[0] - 0.01).abs() < 1e-9));
        assert_eq!(out.len(), 5000, "an IMU sample every call");
    }

    #[test]
    fn a_rate_that_does_not_divide_the_tick_keeps_its_average() {
        let mut c = SensorConfig::default();
        c.position.rate_hz = 30.0;
        c.position.delay_ms = 0.0;
        let p = c.validate().expect("valid");
        let n = run(&p, 3, 5000)
            .iter()
            .filter(|o| o.position.is_some())
            .count();
        assert_eq!(n, 300);
    }

    /// Sample standard deviation of each component, pooled over the three axes.
    fn pooled_std(samples: &[Vector3<f64>]) -> f64 {
        let n = samples.len() as f64;
        let mean = samples.iter().sum::<Vector3<f64>>() / n;
        let ss: f64 = samples.iter().map(|s| (s - mean).norm_squared()).sum();
        (ss / (3.0 * (n - 1.0))).sqrt()
    }

    #[test]
    fn the_noise_standard_deviations_match_the_config() {
        let mut c = SensorConfig::default();
        c.imu.gyro_bias_random_walk_rad_s2 = 0.0;
        c.imu.accel_bias_random_walk_m_s3 = 0.0;
        c.position.delay_ms = 0.0;
        let p = c.validate().expect("valid");
        let mut model = SensorModel::new(&p, 11);
        let (state, f_sp) = truth_at(0.3);
        let (mut gyro, mut accel, mut att, mut pos) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for k in 0..60_000 {
            let o = model.sample(k as f64 * TICK_S, &state, &f_sp);
            gyro.push(o.imu.gyro - state.omega);
            accel.push(o.imu.accel - f_sp);
            if let Some(a) = o.attitude {
                att.push(so3::log(&(state.r.transpose() * a.r)));
            }
            if let Some(f) = o.position {
                pos.push(f.position - state.rho);
            }
        }
        // 180 000 (IMU) or 36 000 (AHRS, position) draws: the std of a sample std is σ/√(2N) < 0.4 %.
        let check = |name: &str, measured: f64, expected: f64| {
            let rel = (measured / expected - 1.0).abs();
            assert!(
                rel < 0.02,
                "{name}: measured {measured}, configured {expected}"
            );
        };
        check("gyro", pooled_std(&gyro), 0.005);
        check("accel", pooled_std(&accel), 0.1);
        check("attitude", pooled_std(&att), 0.5f64.to_radians());
        check("position", pooled_std(&pos), 0.01);
        // With the random walk off, the mean error is the initial bias.
        let gyro_mean = gyro.iter().sum::<Vector3<f64>>() / gyro.len() as f64;
        assert!(
            (gyro_mean - p.gyro_bias_initial_rad_s).amax() < 1e-4,
            "{gyro_mean}"
        );
        let accel_mean = accel.iter().sum::<Vector3<f64>>() / accel.len() as f64;
        assert!(
            (accel_mean - p.accel_bias_initial_m_s2).amax() < 2e-3,
            "{accel_mean}"
        );
    }

    #[test]
    fn the_bias_random_walk_grows_with_the_square_root_of_time() {
        let mut c = SensorConfig::default();
        c.imu.gyro_bias_random_walk_rad_s2 = 0.01;
        c.imu.accel_bias_random_walk_m_s3 = 0.02;
        let p = c.validate().expect("valid");
        let (state, f_sp) = truth_at(0.0);
        let horizon_s: f64 = 25.0;
        let (mut g, mut a) = (Vec::new(), Vec::new());
        for seed in 0..400 {
            let mut model = SensorModel::new(&p, seed);
            for k in 0..=250 {
                model.sample(k as f64 * 0.1, &state, &f_sp);
            }
            g.push(model.gyro_bias() - p.gyro_bias_initial_rad_s);
            a.push(model.accel_bias() - p.accel_bias_initial_m_s2);
        }
        // 1200 draws: the std of the sample std is about 2 %; allow 3 sigma.
        let rms = |v: &[Vector3<f64>]| {
            (v.iter().map(|x| x.norm_squared()).sum::<f64>() / (3.0 * v.len() as f64)).sqrt()
        };
        let expected_g = 0.01 * horizon_s.sqrt();
        let expected_a = 0.02 * horizon_s.sqrt();
        assert!(
            (rms(&g) / expected_g - 1.0).abs() < 0.07,
            "gyro bias walk {} vs {expected_g}",
            rms(&g)
        );
        assert!(
            (rms(&a) / expected_a - 1.0).abs() < 0.07,
            "accel bias walk {} vs {expected_a}",
            rms(&a)
        );
    }

    #[test]
    fn dropouts_lose_the_configured_fraction_of_fixes() {
        let mut c = SensorConfig::default();
        c.position.dropout_probability = 0.25;
        let p = c.validate().expect("valid");
        let mut model = SensorModel::new(&p, 5);
        let (state, f_sp) = truth_at(0.0);
        let mut received = 0u64;
        for k in 0..50_000 {
            if model
                .sample(k as f64 * TICK_S, &state, &f_sp)
                .position
                .is_some()
            {
                received += 1;
            }
        }
        let sampled = 10_000u64;
        let in_flight = sampled - received - model.dropped_count();
        assert!(in_flight <= 10, "{in_flight} still in the delay line");
        let fraction = model.dropped_count() as f64 / sampled as f64;
        // Binomial std √(p(1-p)/n) = 0.43 %; allow 4 sigma.
        assert!(
            (fraction - 0.25).abs() < 0.018,
            "dropped fraction {fraction}"
        );
        assert_eq!(model.overflow_count(), 0);
    }

    #[test]
    fn the_imu_clips_at_its_full_scale_like_a_real_one() {
        for ideal in [true, false] {
            let c = SensorConfig {
                ideal,
                ..SensorConfig::default()
            };
            let mut model = SensorModel::new(&c.validate().expect("valid"), 0);
            let (mut state, _) = truth_at(0.0);
            state.omega = Vector3::new(50.0, -0.1, -80.0);
            // A hard landing's impulse over one 2 ms period: 2 m/s stopped.
            let f_sp = Vector3::new(0.3, 0.0, -9.81 - 1000.0);
            let o = model.sample(0.0, &state, &f_sp);
            assert_eq!(o.imu.accel.z, -limits::SPECIFIC_FORCE_M_S2, "ideal {ideal}");
            assert!((o.imu.accel.x - 0.3).abs() < 0.1, "ideal {ideal}");
            assert_eq!(o.imu.gyro.x, limits::ANGULAR_VELOCITY_RAD_S);
            assert_eq!(o.imu.gyro.z, -limits::ANGULAR_VELOCITY_RAD_S);
            assert!((o.imu.gyro.y + 0.1).abs() < 0.05);
        }
    }

    #[test]
    fn ideal_sensors_return_the_truth_every_call_without_delay() {
        let c = SensorConfig {
            ideal: true,
            ..SensorConfig::default()
        };
        let p = c.validate().expect("valid");
        let mut model = SensorModel::new(&p, 0);
        for k in 0..50 {
            let t = k as f64 * TICK_S;
            let (state, f_sp) = truth_at(t);
            let o = model.sample(t, &state, &f_sp);
            assert_eq!(
                o.imu,
                ImuReading {
                    t,
                    gyro: state.omega,
                    accel: f_sp
                }
            );
            assert_eq!(o.attitude, Some(AttitudeReading { t, r: state.r }));
            assert_eq!(
                o.position,
                Some(PositionReading {
                    t_measured: t,
                    position: state.rho
                })
            );
        }
        assert_eq!(model.gyro_bias(), Vector3::zeros());
    }

    #[test]
    fn a_non_finite_time_samples_nothing_and_changes_nothing() {
        let p = default_params();
        let mut model = SensorModel::new(&p, 1);
        let mut reference = SensorModel::new(&p, 1);
        let (state, f_sp) = truth_at(0.0);
        let bad = model.sample(f64::NAN, &state, &f_sp);
        assert!(bad.attitude.is_none() && bad.position.is_none() && bad.imu.t.is_nan());
        for k in 0..200 {
            let t = k as f64 * TICK_S;
            assert_eq!(
                model.sample(t, &state, &f_sp),
                reference.sample(t, &state, &f_sp)
            );
        }
    }

    #[test]
    fn attitude_readings_are_rotations() {
        let p = default_params();
        for o in run(&p, 2, 500) {
            if let Some(a) = o.attitude {
                assert!(so3::is_rotation(&a.r, 1e-12));
            }
        }
    }
}
