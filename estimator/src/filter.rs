//! The estimator: IMU + AHRS attitude + delayed position fixes → the full state `(ρ, R, ν, ω)`.
//!
//! - Attitude ([`crate::attitude`]): the bias-corrected gyro is integrated through the
//!   exponential map at every IMU sample; each AHRS reading pulls `R̂` toward it (Mahony) and
//!   updates the gyro-bias estimate `b̂_g`. The reading is compared with the `R̂` buffered at its
//!   own time, so a late attitude does not bias the filter.
//! - Position, velocity, accelerometer bias ([`crate::position`]): a linear KF in NED driven by
//!   `a = R̂ (y_a − b_a) + g e3`.
//! - Delayed fusion by buffer and replay, as PX4's EKF2 does with its delayed horizon: every IMU
//!   step stores its input and the KF prior in a fixed-capacity ring. A fix is placed at the
//!   buffered instant nearest its *measurement* time; the KF is restored there, updated, and
//!   re-propagated through the buffered inputs to now, re-applying every later fix already in the
//!   buffer. The result is the one a filter that had the fix on time would have (to round-off),
//!   also for fixes arriving out of order. A fix older than the buffer or from the future (by
//!   more than one nominal IMU period) is rejected and counted.
//!
//! Inputs with a non-finite value or an absurd magnitude (|gyro| > 35 rad/s or |accel| >
//! 160 m/s² on an axis, |position| > 100 km) are rejected, not applied, and counted.
//!
//! Divergence ([`Health`]): a filter that integrated a wrong acceleration rejects every later
//! fix by its innovation gate and would dead-reckon away for good. Two defences:
//! - A clipped accelerometer sample (an axis at `accel_saturation_m_s2`, the full scale) is
//!   integrated as read, but the process noise of its step is raised to
//!   `saturated_accel_noise_std_m_s2`, fully correlated over a run of clipped steps (the
//!   velocity standard deviation grows by `n · σ_sat · dt` after `n` of them), so the KF's
//!   covariance says what it no longer knows and the next fixes pass the gate and pull the
//!   state back. Counted; the filter is [`Health::Recovering`] until fixes confirm it.
//! - `divergence_gated_fixes` (N) consecutive fixes failing the gate declare the estimate
//!   [`Health::Diverged`]. The innovations `ν_j = z_j − H x̂⁻(t_j)` of those fixes against the
//!   buffered, dead-reckoned priors are fitted with a line `a + b (t − t_N)`; if the fixes
//!   agree with each other (RMS residual below `divergence_max_residual_sigma · σ_fix`), the
//!   position and velocity at the newest fix's instant become `ρ̂ + a − δ b`, `v̂ + b` with the
//!   fit's covariance (the bias and its covariance are kept), stored in that instant's slot
//!   like a fix and replayed to now: the 0.1 s delay is undone exactly as for a fix. Counted
//!   ([`Estimator::reinit_count`]); the filter is then `Recovering` until N consecutive fixes
//!   pass the gate, and back to [`Health::Converged`] (a recovery, counted).
//!
//! No allocation after [`Estimator::new`]; no panics.

use nalgebra::{Matrix3, Vector3};
use se3_core::{RigidBodyState, so3};

use crate::attitude;
use crate::config::{EstimatorParams, MAX_DIVERGENCE_FIXES};
use crate::position::{self, BIAS, Covariance, POS, ProcessNoise, StateVector, StepInput, VEL};
use crate::ring::Ring;
use crate::sensors::{AttitudeReading, ImuReading, PositionReading};

/// Largest plausible angular rate on an axis, rad/s: the contract's limit (a 2000 °/s gyro).
pub const MAX_GYRO_RAD_S: f64 = se3_core::msg::limits::ANGULAR_VELOCITY_RAD_S;
/// Largest plausible specific force on an axis, m/s²: the contract's limit (16 g).
pub const MAX_ACCEL_M_S2: f64 = se3_core::msg::limits::SPECIFIC_FORCE_M_S2;
/// Largest plausible position coordinate, m: the contract's limit.
pub const MAX_POSITION_M: f64 = se3_core::msg::limits::POSITION_M;
/// Largest orthonormality error of an attitude reading that is still projected and used.
pub const MAX_ORTHONORMALITY_ERROR: f64 = 1e-3;

/// Why an input was not applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum Rejection {
    #[error("a value is NaN or infinite")]
    NonFinite,
    #[error("a value is out of the plausible range")]
    OutOfRange,
    #[error("the timestamp does not increase")]
    TimeNotIncreasing,
    #[error("the attitude is not a rotation matrix")]
    NotARotation,
    #[error("no IMU history yet (waiting for IMU and attitude)")]
    NotReady,
    #[error("the measurement time is after the latest IMU sample")]
    FromFuture,
    #[error("the measurement time is older than the replay buffer")]
    TooOld,
    #[error("a fix at this instant was already fused")]
    Duplicate,
    #[error("the innovation exceeds the gate")]
    InnovationGate,
    #[error("the innovation covariance is not positive definite")]
    Singular,
}

/// Rejected inputs, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RejectionCounts {
    pub non_finite: u64,
    pub out_of_range: u64,
    pub time_not_increasing: u64,
    pub not_a_rotation: u64,
    pub not_ready: u64,
    pub from_future: u64,
    pub too_old: u64,
    pub duplicate: u64,
    pub innovation_gate: u64,
    pub singular: u64,
}

impl RejectionCounts {
    fn count(&mut self, r: Rejection) {
        let c = match r {
            Rejection::NonFinite => &mut self.non_finite,
            Rejection::OutOfRange => &mut self.out_of_range,
            Rejection::TimeNotIncreasing => &mut self.time_not_increasing,
            Rejection::NotARotation => &mut self.not_a_rotation,
            Rejection::NotReady => &mut self.not_ready,
            Rejection::FromFuture => &mut self.from_future,
            Rejection::TooOld => &mut self.too_old,
            Rejection::Duplicate => &mut self.duplicate,
            Rejection::InnovationGate => &mut self.innovation_gate,
            Rejection::Singular => &mut self.singular,
        };
        *c = c.saturating_add(1);
    }

    /// Every reason with its count, in declaration order.
    pub fn by_reason(&self) -> [(&'static str, u64); 10] {
        [
            ("non-finite", self.non_finite),
            ("out of range", self.out_of_range),
            ("time not increasing", self.time_not_increasing),
            ("not a rotation", self.not_a_rotation),
            ("not ready", self.not_ready),
            ("from the future", self.from_future),
            ("too old", self.too_old),
            ("duplicate", self.duplicate),
            ("innovation gate", self.innovation_gate),
            ("singular", self.singular),
        ]
    }

    /// The reasons that occurred, e.g. `"innovation gate 20, too old 1"`; empty if none.
    pub fn describe(&self) -> String {
        self.by_reason()
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(reason, n)| format!("{reason} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// Sum over every reason.
    pub fn total(&self) -> u64 {
        self.by_reason()
            .iter()
            .fold(0u64, |a, (_, n)| a.saturating_add(*n))
    }
}

/// How far the position/velocity estimate can be trusted (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Health {
    /// The fixes agree with the estimate.
    #[default]
    Converged,
    /// `divergence_gated_fixes` consecutive fixes failed the gate and have not (yet) allowed
    /// a re-initialisation (they disagree with each other, or too few are in the buffer).
    Diverged,
    /// Re-initialised from the fixes, reset to a fix after the timeout, or the accelerometer
    /// clipped: until `divergence_gated_fixes` consecutive fixes pass the gate.
    Recovering,
}

impl Health {
    pub fn as_str(self) -> &'static str {
        match self {
            Health::Converged => "converged",
            Health::Diverged => "diverged",
            Health::Recovering => "recovering",
        }
    }
}

/// The newest fixes that failed the gate in a row: `(t_measured, z)`, oldest first.
#[derive(Clone, Copy, Debug)]
struct GatedFixes {
    buf: [(f64, Vector3<f64>); MAX_DIVERGENCE_FIXES as usize],
    /// Index of the next write.
    next: usize,
    len: usize,
}

impl GatedFixes {
    fn new() -> Self {
        Self {
            buf: [(0.0, Vector3::zeros()); MAX_DIVERGENCE_FIXES as usize],
            next: 0,
            len: 0,
        }
    }

    fn push(&mut self, t: f64, z: Vector3<f64>) {
        let n = self.buf.len();
        self.buf[self.next] = (t, z);
        self.next = (self.next + 1) % n;
        self.len = (self.len + 1).min(n);
    }

    fn clear(&mut self) {
        self.len = 0;
    }

    /// The newest `count` (or fewer), oldest first.
    fn newest(&self, count: usize) -> impl Iterator<Item = (f64, Vector3<f64>)> + '_ {
        let n = self.buf.len();
        let take = count.min(self.len);
        (0..take).map(move |j| self.buf[(self.next + n - take + j) % n])
    }
}

/// The estimator's output.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Estimate {
    /// Time of the latest IMU sample, s.
    pub t: f64,
    /// `ρ̂` (NED), `R̂`, `ν̂ = R̂ᵀ v̂`, `ω̂ = y_g − b̂_g` (latest gyro sample).
    pub state: RigidBodyState,
    /// `b̂_g`, rad/s (FRD).
    pub gyro_bias: Vector3<f64>,
    /// `b̂_a`, m/s² (FRD).
    pub accel_bias: Vector3<f64>,
    /// Standard deviation of `ρ̂` per NED axis, m.
    pub position_std: Vector3<f64>,
    /// Standard deviation of `v̂` per NED axis, m/s.
    pub velocity_std: Vector3<f64>,
}

/// A fix stored at a buffered instant, re-applied on every replay through it.
#[derive(Clone, Copy, Debug)]
struct StoredFix {
    z: Vector3<f64>,
    delta: f64,
    kind: FixKind,
}

/// How a stored fix acts on the KF at its instant.
#[derive(Clone, Copy, Debug)]
enum FixKind {
    /// The KF update.
    Update,
    /// The position is reset to the fix (after `position_reset_timeout_s` of gated fixes).
    Reset,
    /// Position `z` and velocity `v` re-initialised from a line fit of gated fixes, with the
    /// fit's per-axis variances.
    Reinit {
        v: Vector3<f64>,
        var_p: f64,
        var_v: f64,
        cov_pv: f64,
    },
}

/// One buffered IMU instant: the step that ended there, the attitude then, the KF prior there
/// (before the fix of this instant, if any) and that fix.
#[derive(Clone, Copy, Debug)]
struct Slot {
    t: f64,
    input: StepInput,
    r_hat: Matrix3<f64>,
    x_prior: StateVector,
    p_prior: Covariance,
    fix: Option<StoredFix>,
    /// The process noise of the step that ended here (raised for a clipped accelerometer).
    noise: ProcessNoise,
}

/// The attitude + position/velocity/accel-bias estimator with delayed-fix fusion.
#[derive(Clone, Debug)]
pub struct Estimator {
    params: EstimatorParams,
    noise: ProcessNoise,
    // Attitude.
    r_hat: Matrix3<f64>,
    gyro_bias: Vector3<f64>,
    attitude_initialized: bool,
    t_last_attitude: f64,
    // KF posterior at the latest IMU instant.
    x: StateVector,
    p: Covariance,
    position_initialized: bool,
    t_last_fix_accepted: f64,
    // History.
    last_imu: Option<ImuReading>,
    history: Ring<Slot>,
    // Counters.
    rejections: RejectionCounts,
    imu_gaps: u64,
    position_resets: u64,
    // Divergence.
    health: Health,
    gated: GatedFixes,
    /// Fixes accepted in a row since the last gated fix or clipped sample.
    accepted_in_a_row: u32,
    /// Clipped steps in a row (0: the last step was clean).
    clipped_run: u32,
    /// Whether the latest IMU sample was clipped.
    last_clipped: bool,
    saturated_samples: u64,
    divergences: u64,
    recoveries: u64,
    reinits: u64,
}

impl Estimator {
    /// A fresh estimator; allocates its replay buffer (`params.buffer_capacity` steps).
    pub fn new(params: &EstimatorParams) -> Self {
        let mut e = Self {
            params: params.clone(),
            noise: ProcessNoise {
                accel_std_m_s2: params.accel_noise_std_m_s2,
                accel_bias_walk_m_s3: params.accel_bias_random_walk_m_s3,
            },
            r_hat: Matrix3::identity(),
            gyro_bias: Vector3::zeros(),
            attitude_initialized: false,
            t_last_attitude: f64::NEG_INFINITY,
            x: StateVector::zeros(),
            p: Covariance::identity(),
            position_initialized: false,
            t_last_fix_accepted: f64::NEG_INFINITY,
            last_imu: None,
            history: Ring::new(params.buffer_capacity),
            rejections: RejectionCounts::default(),
            imu_gaps: 0,
            position_resets: 0,
            health: Health::Converged,
            gated: GatedFixes::new(),
            accepted_in_a_row: 0,
            clipped_run: 0,
            last_clipped: false,
            saturated_samples: 0,
            divergences: 0,
            recoveries: 0,
            reinits: 0,
        };
        e.restart_position(false);
        e
    }

    pub fn params(&self) -> &EstimatorParams {
        &self.params
    }

    /// Back to the state of [`Estimator::new`], except that the counters and the bias
    /// estimates (gyro and accelerometer, with its covariance) are kept: biases outlive a restart.
    pub fn reset(&mut self) {
        self.r_hat = Matrix3::identity();
        self.attitude_initialized = false;
        self.t_last_attitude = f64::NEG_INFINITY;
        self.restart_position(true);
        self.last_imu = None;
    }

    /// Forgets position, velocity and the history (the initial covariance of the config);
    /// keeps the accelerometer bias and its covariance when `keep_bias`.
    fn restart_position(&mut self, keep_bias: bool) {
        let pr = &self.params;
        let b_a = self.x.fixed_rows::<3>(BIAS).into_owned();
        let p_bias = self.p.fixed_view::<3, 3>(BIAS, BIAS).into_owned();
        self.x = StateVector::zeros();
        self.p = Covariance::zeros();
        for (at, std) in [
            (POS, pr.initial_position_std_m),
            (VEL, pr.initial_velocity_std_m_s),
            (BIAS, pr.initial_accel_bias_std_m_s2),
        ] {
            for k in at..at + 3 {
                self.p[(k, k)] = std * std;
            }
        }
        if keep_bias {
            self.x.fixed_rows_mut::<3>(BIAS).copy_from(&b_a);
            self.p.fixed_view_mut::<3, 3>(BIAS, BIAS).copy_from(&p_bias);
        }
        self.position_initialized = false;
        self.t_last_fix_accepted = f64::NEG_INFINITY;
        self.history.clear();
        // A restart forgets what it distrusted; an open divergence episode ends with it.
        if self.health == Health::Diverged {
            self.recoveries = self.recoveries.saturating_add(1);
        }
        self.health = Health::Converged;
        self.gated.clear();
        self.accepted_in_a_row = 0;
        self.clipped_run = 0;
        self.last_clipped = false;
    }

    /// Attitude and at least one position fix have been received: the estimate means something.
    pub fn initialized(&self) -> bool {
        self.attitude_initialized && self.position_initialized
    }

    /// Whether the attitude (and with it the angular velocity) is estimated: from the
    /// first attitude reading on, before the first fix too.
    pub fn attitude_initialized(&self) -> bool {
        self.attitude_initialized
    }

    /// Number of rejected inputs, all reasons.
    pub fn rejected_count(&self) -> u64 {
        self.rejections.total()
    }

    /// Rejected inputs by reason.
    pub fn rejections(&self) -> &RejectionCounts {
        &self.rejections
    }

    /// IMU gaps longer than `max_imu_gap_s` (each restarted the estimator).
    pub fn imu_gap_count(&self) -> u64 {
        self.imu_gaps
    }

    /// Fixes that reset the position after the gate had rejected fixes for too long.
    pub fn position_reset_count(&self) -> u64 {
        self.position_resets
    }

    /// How far the position/velocity estimate can be trusted now.
    pub fn health(&self) -> Health {
        self.health
    }

    /// Accelerometer samples at or beyond `accel_saturation_m_s2` on an axis (accepted).
    pub fn saturated_sample_count(&self) -> u64 {
        self.saturated_samples
    }

    /// Times the estimate was declared diverged (`divergence_gated_fixes` gated fixes in a row).
    pub fn divergence_count(&self) -> u64 {
        self.divergences
    }

    /// Divergences that ended: the fixes confirmed the estimate again (or a restart).
    /// `divergence_count() > recovery_count()` means the estimate is diverged now.
    pub fn recovery_count(&self) -> u64 {
        self.recoveries
    }

    /// Re-initialisations of position and velocity from a line fit of gated fixes.
    pub fn reinit_count(&self) -> u64 {
        self.reinits
    }

    /// Time span covered by the replay buffer now, s (`[oldest, latest]` IMU instants).
    pub fn buffer_span(&self) -> Option<(f64, f64)> {
        Some((self.history.front()?.t, self.history.back()?.t))
    }

    fn reject(&mut self, r: Rejection) -> Result<(), Rejection> {
        self.rejections.count(r);
        Err(r)
    }

    /// Prediction with one IMU sample: attitude through the exp map, then the KF step.
    pub fn on_imu(&mut self, imu: &ImuReading) -> Result<(), Rejection> {
        if !imu.t.is_finite()
            || !imu
                .gyro
                .iter()
                .chain(imu.accel.iter())
                .all(|v| v.is_finite())
        {
            return self.reject(Rejection::NonFinite);
        }
        if imu.gyro.amax() > MAX_GYRO_RAD_S || imu.accel.amax() > MAX_ACCEL_M_S2 {
            return self.reject(Rejection::OutOfRange);
        }
        let clipped = imu.accel.amax() >= self.params.accel_saturation_m_s2;
        let prev = match self.last_imu {
            Some(prev) if imu.t <= prev.t => return self.reject(Rejection::TimeNotIncreasing),
            Some(prev) if imu.t - prev.t > self.params.max_imu_gap_s => {
                self.imu_gaps = self.imu_gaps.saturating_add(1);
                self.reset();
                None
            }
            other => other,
        };
        self.last_imu = Some(*imu);
        if clipped {
            self.saturated_samples = self.saturated_samples.saturating_add(1);
            self.accepted_in_a_row = 0;
            if self.health == Health::Converged && self.position_initialized {
                self.health = Health::Recovering;
            }
        }
        // The trapezoidal step uses both ends: it is clipped if either is.
        let step_clipped = clipped || (self.last_clipped && prev.is_some());
        self.last_clipped = clipped;
        self.clipped_run = if step_clipped {
            self.clipped_run.saturating_add(1)
        } else {
            0
        };
        if !self.attitude_initialized {
            return Ok(());
        }
        let Some(prev) = prev.filter(|_| !self.history.is_empty()) else {
            // First instant of the history: the KF prior as it stands.
            self.push_slot(
                imu.t,
                StepInput {
                    dt: 0.0,
                    a_nav: Vector3::zeros(),
                    m: Matrix3::zeros(),
                },
                self.noise,
            );
            return Ok(());
        };
        let dt = imu.t - prev.t;
        let omega_mean = (prev.gyro + imu.gyro) * 0.5 - self.gyro_bias;
        let r_prev = self.r_hat;
        self.r_hat = attitude::propagate(&r_prev, &omega_mean, dt);
        let input = StepInput::trapezoid(dt, &r_prev, &prev.accel, &self.r_hat, &imu.accel);
        let noise = self.step_noise();
        (self.x, self.p) = position::predict(&self.x, &self.p, &input, &noise);
        self.push_slot(imu.t, input, noise);
        Ok(())
    }

    /// The process noise of the step just taken: the configured one, or for the `n`-th clipped
    /// step in a row `σ² = σ_a² + (2n − 1) σ_sat²`, so that `n` clipped steps add the variance
    /// of one unknown offset `n σ_sat dt` to the velocity (`Σ (2k − 1) = n²`).
    fn step_noise(&self) -> ProcessNoise {
        if self.clipped_run == 0 {
            return self.noise;
        }
        let n = f64::from(self.clipped_run);
        let sat = self.params.saturated_accel_noise_std_m_s2;
        ProcessNoise {
            accel_std_m_s2: (self.noise.accel_std_m_s2.powi(2) + (2.0 * n - 1.0) * sat * sat)
                .sqrt(),
            ..self.noise
        }
    }

    fn push_slot(&mut self, t: f64, input: StepInput, noise: ProcessNoise) {
        self.history.push(Slot {
            t,
            input,
            r_hat: self.r_hat,
            x_prior: self.x,
            p_prior: self.p,
            fix: None,
            noise,
        });
    }

    /// The buffered instant nearest `t` and `δ = t − t_i`; rejects `t` more than one IMU
    /// period outside the buffer.
    fn match_instant(&self, t: f64) -> Result<(usize, f64), Rejection> {
        let (Some(first), Some(last)) = (self.history.front(), self.history.back()) else {
            return Err(Rejection::NotReady);
        };
        let tol = self.params.imu_period_s;
        if t > last.t + tol {
            return Err(Rejection::FromFuture);
        }
        if t < first.t - tol {
            return Err(Rejection::TooOld);
        }
        // Binary search for the first instant at or after t.
        let (mut lo, mut hi) = (0usize, self.history.len());
        while lo < hi {
            let mid = lo + (hi - lo) / 2;
            match self.history.get(mid) {
                Some(s) if s.t < t => lo = mid + 1,
                _ => hi = mid,
            }
        }
        let time = |i: usize| self.history.get(i).map_or(f64::NAN, |s| s.t);
        let i = if lo == 0 {
            0
        } else if lo >= self.history.len() || (t - time(lo - 1)) <= (time(lo) - t) {
            lo - 1
        } else {
            lo
        };
        Ok((i, t - time(i)))
    }

    /// Complementary correction toward an AHRS attitude, with gyro-bias estimation.
    pub fn on_attitude(&mut self, a: &AttitudeReading) -> Result<(), Rejection> {
        if !a.t.is_finite() || !a.r.iter().all(|v| v.is_finite()) {
            return self.reject(Rejection::NonFinite);
        }
        if so3::orthonormality_error(&a.r) > MAX_ORTHONORMALITY_ERROR || a.r.determinant() <= 0.0 {
            return self.reject(Rejection::NotARotation);
        }
        let Some(r_meas) = so3::nearest_rotation(&a.r) else {
            return self.reject(Rejection::NotARotation);
        };
        if !self.attitude_initialized {
            self.r_hat = r_meas;
            self.attitude_initialized = true;
            self.t_last_attitude = a.t;
            // The history starts at the latest IMU sample, if any.
            if let Some(imu) = self.last_imu {
                self.push_slot(
                    imu.t,
                    StepInput {
                        dt: 0.0,
                        a_nav: Vector3::zeros(),
                        m: Matrix3::zeros(),
                    },
                    self.noise,
                );
            }
            return Ok(());
        }
        if a.t <= self.t_last_attitude {
            return self.reject(Rejection::TimeNotIncreasing);
        }
        // The estimate at the reading's time (the current one if no history yet).
        let r_then = if self.history.is_empty() {
            self.r_hat
        } else {
            match self.match_instant(a.t) {
                Ok((i, _)) => self.history.get(i).map_or(self.r_hat, |s| s.r_hat),
                Err(r) => return self.reject(r),
            }
        };
        let dt = (a.t - self.t_last_attitude).min(self.params.max_imu_gap_s);
        self.t_last_attitude = a.t;
        let phi = attitude::attitude_error_world(&r_then, &r_meas);
        let alpha = attitude::correction_fraction(self.params.attitude_k_p_per_s, dt);
        let (r_new, theta) = attitude::correct(&self.r_hat, &phi, alpha);
        self.r_hat = r_new;
        self.gyro_bias = attitude::update_gyro_bias(
            &self.gyro_bias,
            &theta,
            self.params.attitude_k_i_per_s2,
            dt,
            self.params.gyro_bias_limit_rad_s,
        );
        Ok(())
    }

    /// Fuses a position fix at its measurement time (buffer and replay).
    pub fn on_position(&mut self, fix: &PositionReading) -> Result<(), Rejection> {
        if !fix.t_measured.is_finite() || !fix.position.iter().all(|v| v.is_finite()) {
            return self.reject(Rejection::NonFinite);
        }
        if fix.position.amax() > MAX_POSITION_M {
            return self.reject(Rejection::OutOfRange);
        }
        let (i, delta) = match self.match_instant(fix.t_measured) {
            Ok(m) => m,
            Err(r) => return self.reject(r),
        };
        let Some(slot) = self.history.get(i).copied() else {
            return self.reject(Rejection::NotReady);
        };
        if slot.fix.is_some() {
            return self.reject(Rejection::Duplicate);
        }
        let pr = &self.params;
        let (nu, s) = position::innovation(
            &slot.x_prior,
            &slot.p_prior,
            &fix.position,
            delta,
            pr.position_noise_std_m,
        );
        let mut reset = false;
        if self.position_initialized && position::fails_gate(&nu, &s, pr.position_gate_sigma) {
            if fix.t_measured - self.t_last_fix_accepted > pr.position_reset_timeout_s {
                reset = true;
            } else {
                self.gated.push(fix.t_measured, fix.position);
                self.accepted_in_a_row = 0;
                let n = pr.divergence_gated_fixes as usize;
                if n > 0 && self.gated.len >= n {
                    if self.health != Health::Diverged {
                        self.health = Health::Diverged;
                        self.divergences = self.divergences.saturating_add(1);
                    }
                    if self.reinitialize_from_gated() {
                        return Ok(());
                    }
                }
                return self.reject(Rejection::InnovationGate);
            }
        }
        let stored = StoredFix {
            z: fix.position,
            delta,
            kind: if reset {
                FixKind::Reset
            } else {
                FixKind::Update
            },
        };
        if apply_fix(
            &slot.x_prior,
            &slot.p_prior,
            &stored,
            pr.position_noise_std_m,
        )
        .is_none()
        {
            return self.reject(Rejection::Singular);
        }
        if let Some(s) = self.history.get_mut(i) {
            s.fix = Some(stored);
        }
        self.replay_from(i);
        self.gated.clear();
        if reset {
            self.position_resets = self.position_resets.saturating_add(1);
            self.accepted_in_a_row = 0;
            if self.health == Health::Converged {
                self.health = Health::Recovering;
            }
        } else if self.position_initialized {
            self.accepted_in_a_row = self.accepted_in_a_row.saturating_add(1);
            if self.health == Health::Diverged {
                self.health = Health::Recovering;
            }
            if self.health == Health::Recovering
                && self.accepted_in_a_row >= self.params.divergence_gated_fixes.max(1)
                && self.clipped_run == 0
            {
                self.end_degraded();
            }
        }
        self.position_initialized = true;
        self.t_last_fix_accepted = self.t_last_fix_accepted.max(fix.t_measured);
        Ok(())
    }

    /// Back to [`Health::Converged`]; a divergence episode (one that re-initialised or was
    /// declared) is counted as recovered.
    fn end_degraded(&mut self) {
        if self.divergences > self.recoveries {
            self.recoveries = self.recoveries.saturating_add(1);
        }
        self.health = Health::Converged;
    }

    /// Re-initialises position and velocity from the gated fixes still inside the buffer
    /// (see the module doc); false if they are too few or disagree with each other.
    fn reinitialize_from_gated(&mut self) -> bool {
        let pr = &self.params;
        let sigma = pr.position_noise_std_m;
        let n = pr.divergence_gated_fixes as usize;
        // (t_j, ν_j) against the dead-reckoned prior at each fix's instant.
        let mut points = [(0.0, Vector3::zeros()); MAX_DIVERGENCE_FIXES as usize];
        let mut m = 0;
        let mut newest: Option<(usize, f64, f64)> = None;
        for (t, z) in self.gated.newest(n) {
            let Ok((i, delta)) = self.match_instant(t) else {
                continue;
            };
            let Some(slot) = self.history.get(i) else {
                continue;
            };
            let (nu, _) = position::innovation(&slot.x_prior, &slot.p_prior, &z, delta, sigma);
            points[m] = (t, nu);
            m += 1;
            if newest.is_none_or(|(_, _, tn)| t > tn) {
                newest = Some((i, delta, t));
            }
        }
        let Some((i, delta, t_n)) = newest else {
            return false;
        };
        let Some(fit) = position::fit_line(&points[..m], t_n, sigma) else {
            return false;
        };
        if fit.rms.is_nan() || fit.rms > pr.divergence_max_residual_sigma * sigma {
            return false;
        }
        let Some(slot) = self.history.get(i).copied() else {
            return false;
        };
        // ρ(t_i) = ρ̂ + a − δ b, v = v̂ + b, from ν = z − ρ̂ − δ v̂ fitted at t_N = t_i + δ.
        let rho_hat = slot.x_prior.fixed_rows::<3>(POS).into_owned();
        let v_hat = slot.x_prior.fixed_rows::<3>(VEL).into_owned();
        let rho = rho_hat + fit.a - fit.b * delta;
        let v = v_hat + fit.b;
        let var_p = fit.var_a - 2.0 * delta * fit.cov_ab + delta * delta * fit.var_b;
        let cov_pv = fit.cov_ab - delta * fit.var_b;
        let stored = StoredFix {
            z: rho,
            delta: 0.0,
            kind: FixKind::Reinit {
                v,
                var_p,
                var_v: fit.var_b,
                cov_pv,
            },
        };
        if !rho.iter().chain(v.iter()).all(|c| c.is_finite()) || var_p.is_nan() || var_p <= 0.0 {
            return false;
        }
        if let Some(s) = self.history.get_mut(i) {
            s.fix = Some(stored);
        }
        self.replay_from(i);
        self.gated.clear();
        self.reinits = self.reinits.saturating_add(1);
        self.health = Health::Recovering;
        self.accepted_in_a_row = 0;
        self.t_last_fix_accepted = self.t_last_fix_accepted.max(t_n);
        true
    }

    /// Recomputes the KF from instant `i` to now through the buffered inputs and fixes.
    fn replay_from(&mut self, i: usize) {
        let sigma = self.params.position_noise_std_m;
        let Some(first) = self.history.get(i).copied() else {
            return;
        };
        let (mut x, mut p) = posterior(&first, sigma);
        for j in i + 1..self.history.len() {
            let Some(slot) = self.history.get_mut(j) else {
                break;
            };
            (x, p) = position::predict(&x, &p, &slot.input, &slot.noise);
            slot.x_prior = x;
            slot.p_prior = p;
            (x, p) = posterior(slot, sigma);
        }
        self.x = x;
        self.p = p;
    }

    /// The current estimate (meaningful once [`Estimator::initialized`]).
    pub fn estimate(&self) -> Estimate {
        let (t, gyro) = self
            .last_imu
            .map_or((0.0, Vector3::zeros()), |m| (m.t, m.gyro));
        let v = self.x.fixed_rows::<3>(VEL).into_owned();
        let std3 = |at: usize| {
            Vector3::new(
                self.p[(at, at)],
                self.p[(at + 1, at + 1)],
                self.p[(at + 2, at + 2)],
            )
            .map(|v| v.max(0.0).sqrt())
        };
        Estimate {
            t,
            state: RigidBodyState {
                rho: self.x.fixed_rows::<3>(POS).into_owned(),
                r: self.r_hat,
                nu: self.r_hat.transpose() * v,
                omega: gyro - self.gyro_bias,
            },
            gyro_bias: self.gyro_bias,
            accel_bias: self.x.fixed_rows::<3>(BIAS).into_owned(),
            position_std: std3(POS),
            velocity_std: std3(VEL),
        }
    }

    /// Inertial velocity `v̂` (NED), m/s.
    pub fn velocity(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(VEL).into_owned()
    }

    /// The KF covariance of `[ρ, v, b_a]`.
    pub fn covariance(&self) -> &Covariance {
        &self.p
    }
}

/// The KF state at a buffered instant after its fix (if any).
fn posterior(slot: &Slot, sigma: f64) -> (StateVector, Covariance) {
    match &slot.fix {
        Some(fix) => apply_fix(&slot.x_prior, &slot.p_prior, fix, sigma)
            .unwrap_or((slot.x_prior, slot.p_prior)),
        None => (slot.x_prior, slot.p_prior),
    }
}

fn apply_fix(
    x: &StateVector,
    p: &Covariance,
    fix: &StoredFix,
    sigma: f64,
) -> Option<(StateVector, Covariance)> {
    match fix.kind {
        FixKind::Update => position::update(x, p, &fix.z, fix.delta, sigma),
        FixKind::Reset => Some(position::reset_position(x, p, &fix.z, fix.delta, sigma)),
        FixKind::Reinit {
            v,
            var_p,
            var_v,
            cov_pv,
        } => Some(position::reinitialize(
            x, p, &fix.z, &v, var_p, var_v, cov_pv,
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{EstimatorConfig, SensorConfig};
    use crate::sensors::{SensorModel, SensorOutput};
    use se3_core::STANDARD_GRAVITY;
    use se3_core::so3::e3;

    const TICK_S: f64 = 0.002;

    /// ZYX Euler angles `(φ, θ, ψ)` of the synthetic attitude and their rates.
    fn euler(t: f64) -> ([f64; 3], [f64; 3]) {
        let phi = 0.2 * (0.9 * t).sin();
        let theta = 0.15 * (0.7 * t).cos();
        let psi = 0.4 * t + 0.3 * (0.5 * t).sin();
        let rates = [
            0.18 * (0.9 * t).cos(),
            -0.105 * (0.7 * t).sin(),
            0.4 + 0.15 * (0.5 * t).cos(),
        ];
        ([phi, theta, psi], rates)
    }

    fn rot_x(a: f64) -> Matrix3<f64> {
        let (s, c) = a.sin_cos();
        Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
    }

    fn rot_y(a: f64) -> Matrix3<f64> {
        let (s, c) = a.sin_cos();
        Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
    }

    /// Analytic truth: `ρ = [cos t, sin t, 1.5 + sin t]`, `R = Rz(ψ) Ry(θ) Rx(φ)`, and the
    /// specific force `f_sp = Rᵀ (ρ'' − g e3)` an ideal accelerometer reads.
    fn truth(t: f64) -> (RigidBodyState, Vector3<f64>) {
        let ([phi, theta, psi], [dphi, dtheta, dpsi]) = euler(t);
        let r = so3::rot_z(psi) * rot_y(theta) * rot_x(phi);
        let omega = Vector3::new(
            dphi - dpsi * theta.sin(),
            dtheta * phi.cos() + dpsi * phi.sin() * theta.cos(),
            -dtheta * phi.sin() + dpsi * phi.cos() * theta.cos(),
        );
        let (s, c) = t.sin_cos();
        let rho = Vector3::new(c, s, 1.5 + s);
        let v = Vector3::new(-s, c, c);
        let a = Vector3::new(-c, -s, -s);
        let state = RigidBodyState {
            rho,
            r,
            nu: r.transpose() * v,
            omega,
        };
        (state, r.transpose() * (a - e3::<f64>() * STANDARD_GRAVITY))
    }

    fn estimator() -> Estimator {
        Estimator::new(
            &EstimatorConfig::default()
                .validate()
                .expect("default estimator config"),
        )
    }

    fn sensors(cfg: &SensorConfig, seed: u64) -> SensorModel {
        SensorModel::new(&cfg.validate().expect("sensor config"), seed)
    }

    fn sample(model: &mut SensorModel, k: usize) -> (f64, RigidBodyState, SensorOutput) {
        let t = k as f64 * TICK_S;
        let (state, f_sp) = truth(t);
        (t, state, model.sample(t, &state, &f_sp))
    }

    #[test]
    fn the_synthetic_truth_is_consistent() {
        // ω from the Euler rates equals vee(Rᵀ R') by central differences, and ν = Rᵀ ρ'.
        let h = 1e-6;
        for &t in &[0.0, 1.3, 7.7] {
            let (s, _) = truth(t);
            let r_dot = (truth(t + h).0.r - truth(t - h).0.r) / (2.0 * h);
            assert!((so3::vee(&(s.r.transpose() * r_dot)) - s.omega).amax() < 1e-8);
            let v_fd = (truth(t + h).0.rho - truth(t - h).0.rho) / (2.0 * h);
            assert!((s.r * s.nu - v_fd).amax() < 1e-8);
        }
    }

    /// Feeds one tick's readings; fixes go through `deliver`, which decides when they arrive.
    fn feed(est: &mut Estimator, out: &SensorOutput) {
        est.on_imu(&out.imu).expect("valid IMU");
        if let Some(a) = out.attitude {
            est.on_attitude(&a).expect("valid attitude");
        }
    }

    fn state_difference(a: &Estimator, b: &Estimator) -> f64 {
        let dx = (a.x - b.x).amax();
        let dp = (a.p - b.p).amax();
        let dr = (a.r_hat - b.r_hat).amax();
        dx.max(dp).max(dr)
    }

    /// Runs three filters on the same IMU and attitude stream for `duration_s`: `on_time` gets each
    /// fix at its measurement instant, `late` gets it 0.1 s later (buffer and replay), `naive` gets
    /// it 0.1 s later stamped with its arrival time (what a filter without replay would do).
    /// `late` receives its fixes in reversed groups of `group` (out of order) when `group > 1`.
    /// Returns the three filters and the largest on_time-vs-late difference seen mid-run.
    fn run_delayed_fusion(duration_s: f64, group: usize) -> (Estimator, Estimator, Estimator, f64) {
        let mut cfg = SensorConfig::default();
        cfg.position.delay_ms = 0.0; // the fixes come on time; this test delays them itself
        let mut model = sensors(&cfg, 3);
        let (mut on_time, mut late) = (estimator(), estimator());
        // Without the innovation gate, which would reject most of its stale fixes.
        let ungated = EstimatorConfig {
            position_gate_sigma: 0.0,
            ..EstimatorConfig::default()
        };
        let mut naive = Estimator::new(&ungated.validate().expect("valid"));
        let delay = 0.1;
        let mut in_flight: Vec<PositionReading> = Vec::new();
        let mut arrived: Vec<PositionReading> = Vec::new();
        let mut mid_run_difference = 0.0f64;
        let ticks = (duration_s / TICK_S).round() as usize;
        for k in 0..=ticks {
            let (t, _, out) = sample(&mut model, k);
            feed(&mut on_time, &out);
            feed(&mut late, &out);
            feed(&mut naive, &out);
            if let Some(fix) = out.position
                && fix.t_measured <= duration_s - delay + 1e-9
            {
                on_time.on_position(&fix).expect("on-time fix accepted");
                in_flight.push(fix);
            }
            while let Some(fix) = in_flight
                .first()
                .copied()
                .filter(|f| t + 1e-9 >= f.t_measured + delay)
            {
                in_flight.remove(0);
                let stamped_on_arrival = PositionReading {
                    t_measured: t,
                    ..fix
                };
                naive
                    .on_position(&stamped_on_arrival)
                    .expect("naive fix accepted");
                arrived.push(fix);
                if arrived.len() >= group || in_flight.is_empty() && t + 1e-9 >= duration_s {
                    for f in arrived.iter().rev() {
                        late.on_position(f).expect("late fix accepted");
                    }
                    arrived.clear();
                }
            }
            if k == ticks / 2 {
                mid_run_difference = state_difference(&on_time, &late);
            }
        }
        for f in arrived.iter().rev() {
            late.on_position(f).expect("late fix accepted");
        }
        (on_time, late, naive, mid_run_difference)
    }

    #[test]
    fn delayed_fusion_by_replay_equals_fusion_on_time() {
        let (on_time, late, naive, mid_run) = run_delayed_fusion(10.0, 1);
        assert_eq!(on_time.rejected_count(), 0);
        assert_eq!(late.rejected_count(), 0);
        let (a, b) = (on_time.estimate(), late.estimate());
        assert_eq!(
            a.state.r, b.state.r,
            "the attitude path does not depend on the fixes"
        );
        let worst = state_difference(&on_time, &late);
        assert!(
            worst < 1e-9,
            "late filter differs from the on-time one by {worst:e}"
        );
        assert!((a.state.rho - b.state.rho).amax() < 1e-9);
        assert!((a.state.nu - b.state.nu).amax() < 1e-9);
        assert!((a.accel_bias - b.accel_bias).amax() < 1e-9);
        // The comparison can fail: mid-run the late filter lacks 0.1 s of fixes, and a filter
        // that fuses late fixes as if they were fresh ends far from the on-time one.
        assert!(mid_run > 1e-6, "mid-run difference {mid_run:e}");
        let naive_error = (naive.estimate().state.rho - a.state.rho).norm();
        println!(
            "replay vs on time: {worst:.1e}; mid-run {mid_run:.1e}; naive position off by {naive_error:.3} m"
        );
        assert!(naive_error > 1e-2, "naive filter off by only {naive_error}");
    }

    #[test]
    fn fixes_arriving_out_of_order_give_the_same_result() {
        let (on_time, late, _, _) = run_delayed_fusion(5.0, 5);
        assert_eq!(late.rejected_count(), 0);
        let worst = state_difference(&on_time, &late);
        assert!(worst < 1e-9, "out-of-order filter differs by {worst:e}");
        println!("out of order vs on time: {worst:.1e}");
    }

    #[test]
    fn a_fix_between_imu_instants_is_fused_with_the_velocity_times_the_offset() {
        // Constant velocity along north, exact IMU: a fix 1 ms after an instant at the true
        // position must leave the estimate on the truth.
        let mut est = estimator();
        let v = Vector3::new(2.0, 0.0, 0.0);
        let f_sp = -e3::<f64>() * STANDARD_GRAVITY;
        est.on_attitude(&AttitudeReading {
            t: 0.0,
            r: Matrix3::identity(),
        })
        .expect("attitude");
        for k in 0..=200 {
            let t = k as f64 * TICK_S;
            est.on_imu(&ImuReading {
                t,
                gyro: Vector3::zeros(),
                accel: f_sp,
            })
            .expect("imu");
            if k % 5 == 0 {
                let tm = t - 0.1 + 0.001;
                if tm > 0.0 {
                    est.on_position(&PositionReading {
                        t_measured: tm,
                        position: v * tm,
                    })
                    .expect("fix");
                }
            }
        }
        let e = est.estimate();
        assert!(
            (e.state.rho - v * e.t).norm() < 2e-3,
            "{} vs {}",
            e.state.rho,
            v * e.t
        );
        assert!((est.velocity() - v).norm() < 0.05, "{}", est.velocity());
    }

    struct FlightErrors {
        position_rms_m: f64,
        velocity_rms_m_s: f64,
        attitude_rms_deg: f64,
        attitude_max_deg: f64,
        rate_rms_rad_s: f64,
        predicted_position_std_m: f64,
        predicted_velocity_std_m_s: f64,
        gyro_bias_error_rad_s: f64,
        accel_bias_error_m_s2: f64,
        rejected: u64,
    }

    /// Flies the synthetic trajectory for `duration_s` with the given sensors and the default
    /// estimator; errors are measured over the second half.
    fn fly(cfg: &SensorConfig, seed: u64, duration_s: f64) -> FlightErrors {
        let mut model = sensors(cfg, seed);
        let mut est = estimator();
        let (mut se_p, mut se_v, mut se_r, mut se_w, mut max_r) = (0.0, 0.0, 0.0, 0.0, 0.0f64);
        let (mut var_p, mut var_v, mut n) = (0.0, 0.0, 0.0);
        let ticks = (duration_s / TICK_S).round() as usize;
        for k in 0..=ticks {
            let (t, truth, out) = sample(&mut model, k);
            feed(&mut est, &out);
            if let Some(f) = out.position {
                est.on_position(&f).expect("fix accepted");
            }
            if t >= duration_s / 2.0 {
                assert!(est.initialized());
                let e = est.estimate();
                se_p += (e.state.rho - truth.rho).norm_squared();
                se_v += (e.state.nu - truth.nu).norm_squared();
                let d = so3::distance(&e.state.r, &truth.r);
                se_r += d * d;
                max_r = max_r.max(d);
                se_w += (e.state.omega - truth.omega).norm_squared();
                var_p += e.position_std.norm_squared();
                var_v += e.velocity_std.norm_squared();
                n += 1.0;
            }
        }
        let e = est.estimate();
        FlightErrors {
            position_rms_m: (se_p / n).sqrt(),
            velocity_rms_m_s: (se_v / n).sqrt(),
            attitude_rms_deg: (se_r / n).sqrt().to_degrees(),
            attitude_max_deg: max_r.to_degrees(),
            rate_rms_rad_s: (se_w / n).sqrt(),
            predicted_position_std_m: (var_p / n).sqrt(),
            predicted_velocity_std_m_s: (var_v / n).sqrt(),
            gyro_bias_error_rad_s: (e.gyro_bias - model.gyro_bias()).norm(),
            accel_bias_error_m_s2: (e.accel_bias - model.accel_bias()).norm(),
            rejected: est.rejected_count(),
        }
    }

    #[test]
    fn the_synthetic_flight_is_tracked_within_the_noise_bounds() {
        let cfg = SensorConfig::default();
        let initial_gyro_bias = Vector3::from(cfg.imu.gyro_bias_initial_rad_s).norm();
        for seed in [1, 2, 3] {
            let e = fly(&cfg, seed, 60.0);
            println!(
                "seed {seed}: position RMS {:.2} mm (KF std {:.2} mm), velocity RMS {:.2} mm/s (KF std {:.2}), \
                 attitude RMS {:.3}° max {:.3}°, rate RMS {:.4} rad/s, gyro-bias error {:.2e} rad/s, \
                 accel-bias error {:.2e} m/s²",
                e.position_rms_m * 1e3,
                e.predicted_position_std_m * 1e3,
                e.velocity_rms_m_s * 1e3,
                e.predicted_velocity_std_m_s * 1e3,
                e.attitude_rms_deg,
                e.attitude_max_deg,
                e.rate_rms_rad_s,
                e.gyro_bias_error_rad_s,
                e.accel_bias_error_m_s2,
            );
            assert_eq!(e.rejected, 0);
            // Position: fixes of 1 cm per axis (1.7 cm as a 3-D norm) at 100 Hz, averaged by the KF
            // over ~0.1 s of IMU dead reckoning; better than one raw fix, and as good as the
            // filter itself claims (RMS within a factor 1.5 of its own std).
            assert!(e.position_rms_m < 0.01, "position RMS {}", e.position_rms_m);
            let consistency = e.position_rms_m / e.predicted_position_std_m;
            assert!(
                (0.67..1.5).contains(&consistency),
                "position RMS / KF std = {consistency}"
            );
            // Velocity is not measured: differentiating 1 cm fixes over the ~0.1 s KF memory gives
            // ~1 cm/s; 3 cm/s leaves room for attitude-induced accel errors (g · 0.1° ≈ 0.02 m/s²).
            assert!(
                e.velocity_rms_m_s < 0.03,
                "velocity RMS {}",
                e.velocity_rms_m_s
            );
            let consistency = e.velocity_rms_m_s / e.predicted_velocity_std_m_s;
            assert!(
                (0.5..2.0).contains(&consistency),
                "velocity RMS / KF std = {consistency}"
            );
            // Attitude: 0.5° per axis per reading at 100 Hz through a k_p = 1/s low-pass: each axis
            // keeps σ √(k_p Δt / 2) ≈ 0.035°, 0.06° as a norm; bound 0.15° RMS, 0.4° peak.
            assert!(
                e.attitude_rms_deg < 0.15,
                "attitude RMS {}°",
                e.attitude_rms_deg
            );
            assert!(
                e.attitude_max_deg < 0.4,
                "attitude max {}°",
                e.attitude_max_deg
            );
            // Rate: the raw gyro noise (0.005 rad/s per axis, 0.0087 as a norm) plus the bias error.
            assert!(
                e.rate_rms_rad_s < 0.0087 * 1.1,
                "rate RMS {}",
                e.rate_rms_rad_s
            );
            // Gyro bias: at least 90 % of the initial bias removed after 60 s.
            assert!(
                e.gyro_bias_error_rad_s < 0.1 * initial_gyro_bias,
                "gyro bias error {}",
                e.gyro_bias_error_rad_s
            );
            // Accel bias: observable through the rotating attitude; within 0.03 m/s² (of 0.1).
            assert!(
                e.accel_bias_error_m_s2 < 0.03,
                "accel bias error {}",
                e.accel_bias_error_m_s2
            );
        }
    }

    #[test]
    fn noise_free_sensors_with_delay_are_tracked_almost_exactly() {
        // Biases, noise and dropouts off, the 0.1 s delay kept: what remains is the integration
        // error of the trapezoidal prediction.
        let cfg = SensorConfig {
            imu: crate::config::ImuNoiseConfig {
                gyro_noise_std_rad_s: 0.0,
                gyro_bias_initial_rad_s: [0.0; 3],
                gyro_bias_random_walk_rad_s2: 0.0,
                accel_noise_std_m_s2: 0.0,
                accel_bias_initial_m_s2: [0.0; 3],
                accel_bias_random_walk_m_s3: 0.0,
            },
            ahrs: crate::config::AhrsConfig {
                attitude_noise_std_deg: 0.0,
                ..Default::default()
            },
            position: crate::config::PositionConfig {
                noise_std_m: 0.0,
                ..Default::default()
            },
            ..SensorConfig::default()
        };
        let e = fly(&cfg, 0, 20.0);
        println!(
            "noise-free: position RMS {:.2e} m, velocity RMS {:.2e} m/s, attitude max {:.2e}°, gyro-bias error {:.2e}",
            e.position_rms_m, e.velocity_rms_m_s, e.attitude_max_deg, e.gyro_bias_error_rad_s
        );
        assert!(e.position_rms_m < 1e-5, "position RMS {}", e.position_rms_m);
        assert!(
            e.velocity_rms_m_s < 1e-5,
            "velocity RMS {}",
            e.velocity_rms_m_s
        );
        assert!(
            e.attitude_max_deg < 1e-4,
            "attitude max {}°",
            e.attitude_max_deg
        );
        assert!(
            e.gyro_bias_error_rad_s < 1e-6,
            "gyro bias error {}",
            e.gyro_bias_error_rad_s
        );
    }

    #[test]
    fn it_is_not_initialized_until_attitude_and_a_fix_arrive() {
        let mut est = estimator();
        let (_, f_sp) = truth(0.0);
        let imu = |t: f64| ImuReading {
            t,
            gyro: Vector3::zeros(),
            accel: f_sp,
        };
        est.on_imu(&imu(0.0)).expect("imu");
        assert!(!est.initialized());
        // No history before an attitude: a fix cannot be placed.
        let fix = PositionReading {
            t_measured: 0.0,
            position: Vector3::new(1.0, 2.0, 3.0),
        };
        assert_eq!(est.on_position(&fix), Err(Rejection::NotReady));
        est.on_attitude(&AttitudeReading {
            t: 0.0,
            r: truth(0.0).0.r,
        })
        .expect("attitude");
        assert!(!est.initialized());
        est.on_imu(&imu(TICK_S)).expect("imu");
        est.on_position(&PositionReading {
            t_measured: TICK_S,
            ..fix
        })
        .expect("fix");
        assert!(est.initialized());
        assert!((est.estimate().state.rho - fix.position).norm() < 1e-6);
        assert!(est.estimate().position_std.amax() < 0.011);
    }

    fn flying_estimator(seconds: f64) -> (Estimator, SensorModel, usize) {
        let mut model = sensors(&SensorConfig::default(), 9);
        let mut est = estimator();
        let ticks = (seconds / TICK_S).round() as usize;
        for k in 0..ticks {
            let (_, _, out) = sample(&mut model, k);
            feed(&mut est, &out);
            if let Some(f) = out.position {
                est.on_position(&f).expect("fix");
            }
        }
        (est, model, ticks)
    }

    #[test]
    fn bad_inputs_are_rejected_counted_and_not_applied() {
        let (mut est, _, ticks) = flying_estimator(2.0);
        let before = est.estimate();
        let t = before.t;
        let good_imu = ImuReading {
            t: t + TICK_S,
            gyro: Vector3::new(0.1, 0.0, 0.0),
            accel: Vector3::new(0.0, 0.0, -9.8),
        };
        let r = before.state.r;
        let good_fix = PositionReading {
            t_measured: t - 0.1,
            position: before.state.rho,
        };
        let fused_fix_time = ((t - 0.2) / 0.01).round() * 0.01;
        let cases: Vec<(&str, Result<(), Rejection>, Rejection)> = vec![
            (
                "NaN gyro",
                est.on_imu(&ImuReading {
                    gyro: Vector3::new(f64::NAN, 0.0, 0.0),
                    ..good_imu
                }),
                Rejection::NonFinite,
            ),
            (
                "inf accel",
                est.on_imu(&ImuReading {
                    accel: Vector3::new(0.0, f64::INFINITY, 0.0),
                    ..good_imu
                }),
                Rejection::NonFinite,
            ),
            (
                "NaN time",
                est.on_imu(&ImuReading {
                    t: f64::NAN,
                    ..good_imu
                }),
                Rejection::NonFinite,
            ),
            (
                "gyro 36 rad/s",
                est.on_imu(&ImuReading {
                    gyro: Vector3::new(0.0, 0.0, -36.0),
                    ..good_imu
                }),
                Rejection::OutOfRange,
            ),
            (
                "accel 170 m/s²",
                est.on_imu(&ImuReading {
                    accel: Vector3::new(170.0, 0.0, 0.0),
                    ..good_imu
                }),
                Rejection::OutOfRange,
            ),
            (
                "IMU from the past",
                est.on_imu(&ImuReading {
                    t: t - TICK_S,
                    ..good_imu
                }),
                Rejection::TimeNotIncreasing,
            ),
            (
                "IMU repeated",
                est.on_imu(&ImuReading { t, ..good_imu }),
                Rejection::TimeNotIncreasing,
            ),
            (
                "NaN attitude",
                est.on_attitude(&AttitudeReading { t, r: r * f64::NAN }),
                Rejection::NonFinite,
            ),
            (
                "scaled attitude",
                est.on_attitude(&AttitudeReading { t, r: r * 1.1 }),
                Rejection::NotARotation,
            ),
            (
                "reflection",
                est.on_attitude(&AttitudeReading { t, r: -r }),
                Rejection::NotARotation,
            ),
            (
                "attitude from the future",
                est.on_attitude(&AttitudeReading { t: t + 0.5, r }),
                Rejection::FromFuture,
            ),
            (
                "NaN fix",
                est.on_position(&PositionReading {
                    position: Vector3::new(0.0, f64::NAN, 0.0),
                    ..good_fix
                }),
                Rejection::NonFinite,
            ),
            (
                "fix 1000 km away",
                est.on_position(&PositionReading {
                    position: Vector3::new(1e6, 0.0, 0.0),
                    ..good_fix
                }),
                Rejection::OutOfRange,
            ),
            (
                "fix from the future",
                est.on_position(&PositionReading {
                    t_measured: t + 0.5,
                    ..good_fix
                }),
                Rejection::FromFuture,
            ),
            (
                "fix older than the buffer",
                est.on_position(&PositionReading {
                    t_measured: t - 0.5,
                    ..good_fix
                }),
                Rejection::TooOld,
            ),
            (
                "fix already fused",
                est.on_position(&PositionReading {
                    t_measured: fused_fix_time,
                    ..good_fix
                }),
                Rejection::Duplicate,
            ),
            (
                "fix 1 m off",
                est.on_position(&PositionReading {
                    t_measured: t - 0.099,
                    position: before.state.rho + Vector3::new(1.0, 0.0, 0.0),
                }),
                Rejection::InnovationGate,
            ),
        ];
        for (name, result, expected) in &cases {
            assert_eq!(result, &Err(*expected), "{name}");
        }
        assert_eq!(est.rejected_count(), cases.len() as u64);
        assert_eq!(est.rejections().non_finite, 5);
        assert!(
            est.rejections()
                .describe()
                .starts_with("non-finite 5, out of range 3"),
            "{}",
            est.rejections().describe()
        );
        assert_eq!(est.rejections().out_of_range, 3);
        assert_eq!(
            est.estimate(),
            before,
            "no rejected input may change the estimate"
        );
        // The buffer spans 0.3 s; a good input is still accepted afterwards.
        let (t0, t1) = est.buffer_span().expect("history");
        assert!(
            (t1 - t0 - 0.3).abs() < 1e-9 && t1 == t,
            "{t0} {t1} after {ticks} ticks"
        );
        est.on_imu(&good_imu).expect("good IMU accepted");
        assert_ne!(est.estimate(), before);
    }

    #[test]
    fn without_detection_the_gate_rejects_a_jump_until_the_timeout_then_resets_to_it() {
        let mut model = sensors(&SensorConfig::default(), 4);
        let mut est = Estimator::new(
            &EstimatorConfig {
                divergence_gated_fixes: 0,
                ..EstimatorConfig::default()
            }
            .validate()
            .expect("valid"),
        );
        let offset = Vector3::new(0.0, 2.0, 0.0); // the motion-capture origin moves by 2 m at 5 s
        let mut first_reset = None;
        for k in 0..5000 {
            let (t, truth, out) = sample(&mut model, k);
            feed(&mut est, &out);
            if let Some(mut f) = out.position {
                if f.t_measured >= 5.0 {
                    f.position += offset;
                }
                let result = est.on_position(&f);
                if f.t_measured >= 5.0 && result.is_ok() && first_reset.is_none() {
                    first_reset = Some(f.t_measured);
                    assert_eq!(est.position_reset_count(), 1);
                }
            }
            if t > 8.0 {
                assert!((est.estimate().state.rho - truth.rho - offset).norm() < 0.05);
            }
        }
        let t_reset = first_reset.expect("the position was reset");
        assert!((t_reset - 6.0).abs() < 0.02, "reset at {t_reset}");
        assert_eq!(
            est.rejections().innovation_gate,
            100,
            "1 s of 100 Hz fixes rejected"
        );
    }

    #[test]
    fn a_jump_of_the_fixes_is_taken_after_divergence_gated_fixes_in_a_row() {
        let mut model = sensors(&SensorConfig::default(), 4);
        let mut est = estimator();
        let offset = Vector3::new(0.0, 2.0, 0.0); // the motion-capture origin moves by 2 m at 5 s
        let mut taken_at = None;
        for k in 0..5000 {
            let (t, truth, out) = sample(&mut model, k);
            feed(&mut est, &out);
            if let Some(mut f) = out.position {
                if f.t_measured >= 5.0 {
                    f.position += offset;
                }
                let result = est.on_position(&f);
                if f.t_measured >= 5.0 && result.is_ok() && taken_at.is_none() {
                    taken_at = Some(f.t_measured);
                    assert_eq!(est.reinit_count(), 1);
                    assert_eq!(est.health(), Health::Recovering);
                }
            }
            if t > 6.0 {
                assert!((est.estimate().state.rho - truth.rho - offset).norm() < 0.05);
            }
        }
        let t_taken = taken_at.expect("the fixes were taken");
        assert!((t_taken - 5.09).abs() < 0.005, "taken at {t_taken}");
        assert_eq!(
            est.rejections().innovation_gate,
            9,
            "the first 9 of the 10 in a row"
        );
        assert_eq!((est.divergence_count(), est.recovery_count()), (1, 1));
        assert_eq!(est.position_reset_count(), 0);
        assert_eq!(est.health(), Health::Converged);
    }

    /// A vehicle at rest at `(0, 0, −1)` (NED) with the default sensors for 4 s, whose
    /// accelerometer reads `spike` for `samples` samples from 2 s on (ticks 1000..).
    struct SpikeAtRest {
        est: Estimator,
        /// Fixes released from the first spiked sample up to the last tick at which the
        /// position error exceeded `POSITION_BOUND_M` or the velocity error
        /// `VELOCITY_BOUND_M_S` (0: never).
        fixes_to_recover: usize,
        /// Largest errors after the recovery, and before the spike.
        max_after: (f64, f64),
        max_before: (f64, f64),
        /// Health at each released fix after the spike (in order, repeats collapsed).
        health_path: Vec<Health>,
    }

    const SPIKE_TICK: usize = 1000;
    /// What counts as back to normal at rest with 1 cm fixes (the run before the spike stays
    /// below a third of these).
    const POSITION_BOUND_M: f64 = 0.03;
    const VELOCITY_BOUND_M_S: f64 = 0.1;

    fn spike_at_rest(cfg: &EstimatorConfig, spike: Vector3<f64>, samples: usize) -> SpikeAtRest {
        let mut model = sensors(&SensorConfig::default(), 11);
        let mut est = Estimator::new(&cfg.validate().expect("estimator config"));
        let at_rest = RigidBodyState {
            rho: Vector3::new(0.0, 0.0, -1.0),
            ..RigidBodyState::at_rest()
        };
        let f_sp = -e3::<f64>() * STANDARD_GRAVITY;
        let mut errors = Vec::new();
        let mut fix_ticks = Vec::new();
        let mut health_path: Vec<Health> = Vec::new();
        for k in 0..2000 {
            let t = k as f64 * TICK_S;
            let mut out = model.sample(t, &at_rest, &f_sp);
            if (SPIKE_TICK..SPIKE_TICK + samples).contains(&k) {
                out.imu.accel = spike;
            }
            feed(&mut est, &out);
            if let Some(f) = out.position {
                let _ = est.on_position(&f);
                if k >= SPIKE_TICK {
                    fix_ticks.push(k);
                    if health_path.last() != Some(&est.health()) {
                        health_path.push(est.health());
                    }
                }
            }
            let e = est.estimate();
            if est.initialized() && k > 500 {
                errors.push((k, (e.state.rho - at_rest.rho).norm(), est.velocity().norm()));
            }
        }
        let last_bad = errors
            .iter()
            .filter(|(k, p, v)| {
                *k >= SPIKE_TICK && (*p > POSITION_BOUND_M || *v > VELOCITY_BOUND_M_S)
            })
            .map(|(k, _, _)| *k)
            .next_back();
        let fixes_to_recover =
            last_bad.map_or(0, |kb| fix_ticks.iter().filter(|&&k| k <= kb).count());
        let max = |range: &dyn Fn(usize) -> bool| {
            errors
                .iter()
                .filter(|(k, _, _)| range(*k))
                .fold((0.0f64, 0.0f64), |(mp, mv), (_, p, v)| {
                    (mp.max(*p), mv.max(*v))
                })
        };
        let max_before = max(&|k| k < SPIKE_TICK);
        let max_after = max(&|k| last_bad.is_none_or(|kb| k > kb));
        SpikeAtRest {
            est,
            fixes_to_recover,
            max_after,
            max_before,
            health_path,
        }
    }

    fn full_scale() -> Vector3<f64> {
        Vector3::repeat(MAX_ACCEL_M_S2)
    }

    #[test]
    fn ten_clipped_accelerometer_samples_at_rest_are_recovered_from_within_a_few_fixes() {
        let r = spike_at_rest(&EstimatorConfig::default(), full_scale(), 10);
        println!(
            "10 clipped samples: back within {} fixes, max error after {:.4} m / {:.4} m/s \
             (before {:.4} / {:.4}), gated {}, health {:?}",
            r.fixes_to_recover,
            r.max_after.0,
            r.max_after.1,
            r.max_before.0,
            r.max_before.1,
            r.est.rejections().innovation_gate,
            r.health_path
        );
        assert!(
            r.max_before.0 < POSITION_BOUND_M / 2.0 && r.max_before.1 < VELOCITY_BOUND_M_S / 2.0
        );
        assert_eq!(r.est.saturated_sample_count(), 10);
        // The first fix measured after the spike comes 0.1 s (10 fixes) after it began.
        assert!(
            r.fixes_to_recover <= 25,
            "recovered after {} fixes",
            r.fixes_to_recover
        );
        assert!(r.max_after.0 < POSITION_BOUND_M && r.max_after.1 < VELOCITY_BOUND_M_S);
        assert_eq!(r.est.health(), Health::Converged);
        assert_eq!(
            r.est.divergence_count(),
            r.est.recovery_count(),
            "no divergence left open"
        );
        assert!(
            r.est.rejections().innovation_gate < 20,
            "{} fixes gated",
            r.est.rejections().innovation_gate
        );
        // Both defences off is the filter before them: the clipped samples taken as truth, the
        // fixes gated for good (position resets every second, the velocity error stays).
        let old = EstimatorConfig {
            saturated_accel_noise_std_m_s2: 1e-9,
            divergence_gated_fixes: 0,
            ..EstimatorConfig::default()
        };
        let r = spike_at_rest(&old, full_scale(), 10);
        println!(
            "10 clipped samples, both defences off: {} fixes gated, {} position resets, final \
             velocity error {:.2} m/s",
            r.est.rejections().innovation_gate,
            r.est.position_reset_count(),
            r.est.velocity().norm()
        );
        assert!(r.est.rejections().innovation_gate > 80);
        assert!(r.est.velocity().norm() > 1.0);
    }

    #[test]
    fn half_a_second_of_clipped_accelerometer_at_rest_is_recovered_from() {
        let r = spike_at_rest(&EstimatorConfig::default(), full_scale(), 250);
        println!(
            "250 clipped samples: back within {} fixes after the spike began, max error after \
             {:.4} m / {:.4} m/s, divergences {}, re-inits {}, health {:?}",
            r.fixes_to_recover,
            r.max_after.0,
            r.max_after.1,
            r.est.divergence_count(),
            r.est.reinit_count(),
            r.health_path
        );
        assert_eq!(r.est.saturated_sample_count(), 250);
        // 50 fixes are released during the 0.5 s spike; then the delay and the recovery.
        assert!(
            r.fixes_to_recover <= 50 + 10 + 25,
            "recovered after {} fixes",
            r.fixes_to_recover
        );
        assert!(r.max_after.0 < POSITION_BOUND_M && r.max_after.1 < VELOCITY_BOUND_M_S);
        assert_eq!(r.est.health(), Health::Converged);
    }

    #[test]
    fn a_spike_below_full_scale_is_detected_as_a_divergence_and_re_initialised_from_the_fixes() {
        // 150 m/s² is not clipped: the covariance does not know, and the gate locks the fixes
        // out until N of them in a row declare the divergence.
        let r = spike_at_rest(&EstimatorConfig::default(), Vector3::repeat(150.0), 10);
        println!(
            "10 samples at 150 m/s²: back within {} fixes, max error after {:.4} m / {:.4} m/s, \
             gated {}, health {:?}",
            r.fixes_to_recover,
            r.max_after.0,
            r.max_after.1,
            r.est.rejections().innovation_gate,
            r.health_path
        );
        assert_eq!(r.est.saturated_sample_count(), 0);
        assert_eq!(r.est.divergence_count(), 1);
        assert_eq!(r.est.reinit_count(), 1);
        assert_eq!(r.est.recovery_count(), 1);
        // Declared and re-initialised at the same fix: `diverged` lasts no longer than that.
        assert_eq!(
            r.health_path,
            [Health::Converged, Health::Recovering, Health::Converged]
        );
        // The delay (10 fixes), the fixes the gate still took, N = 10 gated ones, then
        // N accepted to confirm.
        assert!(
            r.fixes_to_recover <= 10 + 5 + 10,
            "recovered after {} fixes",
            r.fixes_to_recover
        );
        assert!(r.max_after.0 < POSITION_BOUND_M && r.max_after.1 < VELOCITY_BOUND_M_S);
        assert_eq!(r.est.health(), Health::Converged);
        assert_eq!(
            r.est.position_reset_count(),
            0,
            "the 1 s timeout never came"
        );
    }

    #[test]
    fn without_divergence_detection_the_spike_locks_the_estimator_out() {
        // What the detection is for: the same spike with it turned off leaves the gate
        // rejecting fixes until the 1 s timeout, and the velocity error stays.
        let cfg = EstimatorConfig {
            divergence_gated_fixes: 0,
            ..EstimatorConfig::default()
        };
        let r = spike_at_rest(&cfg, Vector3::repeat(150.0), 10);
        assert!(
            r.est.rejections().innovation_gate > 50,
            "{}",
            r.est.rejections().innovation_gate
        );
        assert!(r.fixes_to_recover > 60, "{}", r.fixes_to_recover);
        assert_eq!(r.est.divergence_count(), 0);
    }

    #[test]
    fn a_normal_flight_declares_no_divergence_and_clips_nothing() {
        for seed in [1, 2, 3] {
            let mut model = sensors(&SensorConfig::default(), seed);
            let mut est = estimator();
            for k in 0..15_000 {
                let (_, _, out) = sample(&mut model, k);
                feed(&mut est, &out);
                if let Some(f) = out.position {
                    est.on_position(&f).expect("fix accepted");
                }
                assert_eq!(est.health(), Health::Converged, "seed {seed} tick {k}");
            }
            assert_eq!(
                (
                    est.divergence_count(),
                    est.reinit_count(),
                    est.saturated_sample_count()
                ),
                (0, 0, 0)
            );
        }
    }

    #[test]
    fn outlier_fixes_that_disagree_with_each_other_do_not_re_initialise_the_estimate() {
        let mut model = sensors(&SensorConfig::default(), 5);
        let mut est = estimator();
        let mut rng = 0x1234_5678u64;
        let mut noise = || {
            rng = rng
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 4.0
        };
        let mut max_error_during = 0.0f64;
        for k in 0..3000 {
            let (t, truth, out) = sample(&mut model, k);
            feed(&mut est, &out);
            if let Some(mut f) = out.position {
                let outlier = (3.0..3.3).contains(&f.t_measured);
                if outlier {
                    // 0.3 s of fixes scattered ±2 m at random (a reflection in the motion capture).
                    f.position += Vector3::new(noise(), noise(), noise());
                }
                let _ = est.on_position(&f);
            }
            if (3.0..3.5).contains(&t) {
                max_error_during =
                    max_error_during.max((est.estimate().state.rho - truth.rho).norm());
            }
            if t > 4.0 {
                assert!(
                    (est.estimate().state.rho - truth.rho).norm() < 0.05,
                    "t {t}"
                );
            }
        }
        assert!(
            est.divergence_count() >= 1,
            "so many gated fixes are declared"
        );
        assert_eq!(est.reinit_count(), 0, "scattered fixes fit no line");
        assert_eq!(est.recovery_count(), est.divergence_count());
        assert_eq!(est.health(), Health::Converged);
        assert!(
            max_error_during < 0.1,
            "dead-reckoned meanwhile: {max_error_during}"
        );
    }

    #[test]
    fn an_imu_gap_restarts_the_estimator() {
        let (mut est, mut model, ticks) = flying_estimator(1.0);
        assert!(est.initialized());
        let (_, _, out) = sample(&mut model, ticks + 100);
        est.on_imu(&out.imu).expect("accepted as a new start");
        assert_eq!(est.imu_gap_count(), 1);
        assert!(!est.initialized());
        assert_eq!(est.buffer_span(), None);
    }

    #[test]
    fn a_late_attitude_is_compared_with_the_estimate_at_its_own_time() {
        // Exact gyro, AHRS readings 20 ms late: the filter must not drift or learn a bias.
        let mut est = estimator();
        let mut pending: Vec<AttitudeReading> = Vec::new();
        for k in 0..10_000 {
            let t = k as f64 * TICK_S;
            let (truth_now, f_sp) = truth(t);
            if k % 5 == 0 {
                pending.push(AttitudeReading { t, r: truth_now.r });
            }
            if k == 0 {
                est.on_attitude(&pending.remove(0))
                    .expect("initial attitude");
            }
            est.on_imu(&ImuReading {
                t,
                gyro: truth_now.omega,
                accel: f_sp,
            })
            .expect("imu");
            while pending.first().is_some_and(|a| t + 1e-9 >= a.t + 0.02) {
                let a = pending.remove(0);
                est.on_attitude(&a)
                    .expect("late attitude within the buffer");
            }
        }
        let e = est.estimate();
        let d = so3::distance(&e.state.r, &truth(e.t).0.r);
        assert!(d.to_degrees() < 1e-3, "attitude error {}°", d.to_degrees());
        assert!(
            e.gyro_bias.norm() < 1e-4,
            "learned a spurious bias {}",
            e.gyro_bias
        );
    }

    #[test]
    fn sensing_and_estimating_do_not_allocate_per_call() {
        let mut model = sensors(&SensorConfig::default(), 5);
        let mut est = estimator();
        let step = |model: &mut SensorModel, est: &mut Estimator, k: usize| {
            let (t, _, out) = sample(model, k);
            feed(est, &out);
            if let Some(f) = out.position {
                est.on_position(&f).expect("fix");
            }
            // Rejection paths too.
            let _ = est.on_imu(&ImuReading {
                t,
                gyro: Vector3::new(f64::NAN, 0.0, 0.0),
                accel: Vector3::zeros(),
            });
            let _ = est.on_position(&PositionReading {
                t_measured: t + 1.0,
                position: Vector3::zeros(),
            });
            est.estimate()
        };
        // Warm up: fill the delay line and the replay buffer.
        for k in 0..1000 {
            step(&mut model, &mut est, k);
        }
        let before = se3_node::alloc_counter::allocations_by_this_thread();
        for k in 1000..3000 {
            step(&mut model, &mut est, k);
        }
        let allocations = se3_node::alloc_counter::allocations_by_this_thread() - before;
        assert_eq!(allocations, 0, "{allocations} allocations in 2000 ticks");
        // The counter does count: a Vec allocates.
        let v: Vec<u8> = Vec::with_capacity(8);
        assert!(
            se3_node::alloc_counter::allocations_by_this_thread() > before,
            "{}",
            v.capacity()
        );
    }
}
