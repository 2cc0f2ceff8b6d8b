//! The commander's intents as the controller flies them: each [`TrajectoryUpload`] says
//! what to fly from its start time `t0` on — armed with a piecewise-polynomial reference,
//! or disarmed (zero thrust). The controller queues an upload until its `t0` and switches
//! at the first tick at or after it ([`IntentSchedule::advance`]); since the commander
//! starts every new reference from the current one at `t0` (position through snap, yaw
//! through `ψ''`), the switch makes no jump in `f_r`, `ω_r` or `τ_r`.
//!
//! A newer intent replaces every earlier one from its `t0` on: queued intents that would
//! start at or after it are dropped (superseded before they were due), earlier ones still
//! fly until its `t0`. One whose `t0` has passed when it arrives (an emergency stop, sent
//! without lead) is flown from the next tick.
//!
//! An upload is refused (counted, the schedule unchanged) when its id is not newer than
//! every id seen, when its polynomial is invalid ([`PiecewisePolynomial::new`]), or when
//! the queue is full. No allocation after [`IntentSchedule::new`].

use se3_core::msg::{
    TRAJECTORY_COEFFICIENTS, TRAJECTORY_MAX_SEGMENTS, TrajectorySegment, TrajectoryUpload,
};

use crate::flat_output::{FlatOutput, Trajectory};
use crate::trajectory::PiecewisePolynomial;
use crate::trajectory::polynomial::{COEFFICIENTS, MAX_SEGMENTS, PolynomialError, Segment};

// The wire format and the library agree on the segment layout.
const _: () = assert!(TRAJECTORY_COEFFICIENTS == COEFFICIENTS);
const _: () = assert!(TRAJECTORY_MAX_SEGMENTS == MAX_SEGMENTS);

/// Uploads waiting for their start time, at most.
pub const QUEUE: usize = 4;

/// The commander's lead (`commander.lead_s`: it publishes an intent decided at estimate
/// `k` with `t0 ≥ t_k + lead_s`) in whole ticks of `dt_s`, rounded down: in lockstep the
/// controller handles estimate `k` once the commander has handled `k − lead_ticks`, and
/// every intent due by tick `k` has been decided by then.
pub fn lead_ticks(lead_s: f64, dt_s: f64) -> u64 {
    // The tolerance keeps 0.02 s / 0.002 s at 10 ticks despite rounding.
    ((lead_s / dt_s) * (1.0 + 1e-9)).floor().max(0.0) as u64
}

/// What the controller must fly from `t0_ns` on.
#[derive(Clone, Debug, PartialEq)]
pub struct Intent {
    pub id: u64,
    /// Start, ns on the stack's time base.
    pub t0_ns: u64,
    /// False: zero thrust at the actuator.
    pub armed: bool,
    /// The reference from `t0` (its start time is `t0_ns` in s).
    pub trajectory: PiecewisePolynomial,
}

/// Why an upload was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum UploadError {
    #[error("trajectory id {id} is not newer than {newest}, the newest seen")]
    NotNewer { id: u64, newest: u64 },
    #[error("trajectory id {id}: {source}")]
    Polynomial { id: u64, source: PolynomialError },
    #[error("trajectory id {id}: {QUEUE} uploads already wait for their start time")]
    QueueFull { id: u64 },
    #[error(
        "trajectory id {id}: this controller flies its configured reference (reference.kind = \"commander\" flies uploads)"
    )]
    NotCommanded { id: u64 },
}

/// The message of `intent` (header left to the publisher).
pub fn to_upload(intent: &Intent) -> TrajectoryUpload {
    let mut up = TrajectoryUpload {
        id: intent.id,
        t0_ns: intent.t0_ns,
        armed: u32::from(intent.armed),
        ..Default::default()
    };
    let segments = intent.trajectory.segments();
    for (w, s) in up.segments.iter_mut().zip(segments) {
        *w = TrajectorySegment {
            duration_s: s.duration_s,
            coefficients: s.coefficients,
        };
    }
    up.n_segments = segments.len() as u32;
    up
}

/// The intent of a (contract-validated) upload.
pub fn from_upload(up: &TrajectoryUpload) -> Result<Intent, UploadError> {
    let mut segments = [Segment::constant(&Default::default(), 0.0, 1.0); MAX_SEGMENTS];
    let used = up.used_segments();
    for (s, w) in segments.iter_mut().zip(used) {
        *s = Segment {
            duration_s: w.duration_s,
            coefficients: w.coefficients,
        };
    }
    let trajectory = PiecewisePolynomial::new(up.t0_ns as f64 * 1e-9, &segments[..used.len()])
        .map_err(|source| UploadError::Polynomial { id: up.id, source })?;
    Ok(Intent {
        id: up.id,
        t0_ns: up.t0_ns,
        armed: up.armed == 1,
        trajectory,
    })
}

/// The intent flown now and those waiting for their start.
#[derive(Debug)]
pub struct IntentSchedule {
    current: Option<Intent>,
    queued: Vec<Intent>,
    newest_id: u64,
    /// Uploads refused.
    pub refused: u64,
    /// Switches to a new intent.
    pub switches: u64,
}

impl Default for IntentSchedule {
    fn default() -> Self {
        Self::new()
    }
}

impl IntentSchedule {
    /// No intent yet: disarmed.
    pub fn new() -> Self {
        Self {
            current: None,
            queued: Vec::with_capacity(QUEUE),
            newest_id: 0,
            refused: 0,
            switches: 0,
        }
    }

    /// Queues `up` until its start time (see the module doc for what is refused).
    pub fn offer(&mut self, up: &TrajectoryUpload) -> Result<(), UploadError> {
        let out = self.try_offer(up);
        if out.is_err() {
            self.refused += 1;
        }
        out
    }

    fn try_offer(&mut self, up: &TrajectoryUpload) -> Result<(), UploadError> {
        if up.id <= self.newest_id {
            return Err(UploadError::NotNewer {
                id: up.id,
                newest: self.newest_id,
            });
        }
        let intent = from_upload(up)?;
        // Superseded before they were due.
        self.queued.retain(|q| q.t0_ns < intent.t0_ns);
        if self.queued.len() == QUEUE {
            return Err(UploadError::QueueFull { id: intent.id });
        }
        self.newest_id = intent.id;
        self.queued.push(intent);
        Ok(())
    }

    /// Switches to the newest queued intent whose start is at or before `now_ns` (those
    /// before it were superseded without being flown); its id if there was a switch.
    pub fn advance(&mut self, now_ns: u64) -> Option<u64> {
        let due = self.queued.iter().take_while(|i| i.t0_ns <= now_ns).count();
        if due == 0 {
            return None;
        }
        let mut drained = self.queued.drain(..due);
        let newest = drained.next_back();
        drop(drained);
        self.current = newest;
        self.switches += 1;
        self.current.as_ref().map(|i| i.id)
    }

    /// The intent flown now.
    pub fn current(&self) -> Option<&Intent> {
        self.current.as_ref()
    }

    /// Armed by the current intent (none yet: disarmed).
    pub fn armed(&self) -> bool {
        self.current.as_ref().is_some_and(|i| i.armed)
    }

    /// The current reference at `t` (s); `None` before the first intent.
    pub fn flat_output(&self, t: f64) -> Option<FlatOutput> {
        self.current.as_ref().map(|i| i.trajectory.flat_output(t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::{Timing, Waypoint, min_snap};
    use nalgebra::Vector3;

    fn rest(p: Vector3<f64>) -> FlatOutput {
        let mut rho = [Vector3::zeros(); 5];
        rho[0] = p;
        FlatOutput { rho, psi: [0.0; 3] }
    }

    fn intent(id: u64, t0_s: f64, from: &FlatOutput, to: Vector3<f64>) -> Intent {
        let limits = Timing::Limits {
            speed_m_s: 1.0,
            acceleration_m_s2: 1.0,
        };
        // The start as the wire carries it (ns), so the round trip is exact.
        let t0_ns = (t0_s * 1e9).round() as u64;
        let t0 = t0_ns as f64 * 1e-9;
        Intent {
            id,
            t0_ns,
            armed: true,
            trajectory: min_snap(t0, from, &[Waypoint::at(to)], &limits).expect("plans"),
        }
    }

    #[test]
    fn an_intent_survives_the_wire_bit_for_bit() {
        let i = intent(
            3,
            1.25,
            &rest(Vector3::zeros()),
            Vector3::new(1.0, 2.0, -1.0),
        );
        let up = to_upload(&i);
        assert_eq!(up.validate(), Ok(()));
        assert_eq!(from_upload(&up), Ok(i));
    }

    #[test]
    fn the_switch_happens_at_the_start_time_and_not_before() {
        let mut s = IntentSchedule::new();
        assert!(!s.armed());
        assert_eq!(s.flat_output(0.0), None);
        let first = intent(1, 0.5, &rest(Vector3::zeros()), Vector3::new(1.0, 0.0, 0.0));
        s.offer(&to_upload(&first)).expect("accepted");
        assert_eq!(s.advance(499_999_999), None);
        assert!(!s.armed());
        assert_eq!(s.advance(500_000_000), Some(1));
        assert!(s.armed());
        assert_eq!(s.current(), Some(&first));
        assert_eq!(s.advance(600_000_000), None);
    }

    #[test]
    fn a_re_plan_flown_through_the_schedule_is_continuous_through_the_snap() {
        let mut s = IntentSchedule::new();
        let first = intent(
            1,
            0.0,
            &rest(Vector3::zeros()),
            Vector3::new(3.0, 0.0, -1.0),
        );
        s.offer(&to_upload(&first)).expect("accepted");
        s.advance(0);
        // A re-plan from the flown reference's state at 1.234 s (mid-flight).
        let t0 = 1.234;
        let second = intent(
            2,
            t0,
            &first.trajectory.flat_output(t0),
            Vector3::new(0.0, 2.0, -2.0),
        );
        s.offer(&to_upload(&second)).expect("accepted");
        let before = s.flat_output(t0).expect("flying");
        s.advance((t0 * 1e9).round() as u64);
        let after = s.flat_output(t0).expect("flying");
        for k in 0..5 {
            let scale = before.rho[k].norm().max(1.0);
            assert!(
                (after.rho[k] - before.rho[k]).norm() <= 1e-9 * scale,
                "order {k}: {} vs {}",
                after.rho[k],
                before.rho[k]
            );
        }
        for k in 0..3 {
            assert!((after.psi[k] - before.psi[k]).abs() <= 1e-9 * before.psi[k].abs().max(1.0));
        }
    }

    #[test]
    fn stale_invalid_and_excess_uploads_are_refused_and_a_newer_intent_supersedes() {
        let mut s = IntentSchedule::new();
        let a = intent(5, 1.0, &rest(Vector3::zeros()), Vector3::new(1.0, 0.0, 0.0));
        s.offer(&to_upload(&a)).expect("accepted");
        // Not newer.
        let old = intent(5, 2.0, &rest(Vector3::zeros()), Vector3::new(1.0, 0.0, 0.0));
        assert!(matches!(
            s.offer(&to_upload(&old)),
            Err(UploadError::NotNewer { id: 5, newest: 5 })
        ));
        // Starts before the one queued: supersedes it (an emergency stop without lead).
        let early = intent(6, 0.5, &rest(Vector3::zeros()), Vector3::new(1.0, 0.0, 0.0));
        s.offer(&to_upload(&early)).expect("accepted");
        // A bad duration (what validate() would refuse too) never reaches the schedule.
        let mut bad = to_upload(&intent(
            7,
            2.0,
            &rest(Vector3::zeros()),
            Vector3::new(1.0, 0.0, 0.0),
        ));
        bad.segments[0].duration_s = 0.0;
        assert!(matches!(
            s.offer(&bad),
            Err(UploadError::Polynomial { id: 7, .. })
        ));
        for id in 8..11 {
            let i = intent(
                id,
                2.0 + id as f64,
                &rest(Vector3::zeros()),
                Vector3::new(1.0, 0.0, 0.0),
            );
            s.offer(&to_upload(&i)).expect("room in the queue");
        }
        let full = intent(
            11,
            20.0,
            &rest(Vector3::zeros()),
            Vector3::new(1.0, 0.0, 0.0),
        );
        assert!(matches!(
            s.offer(&to_upload(&full)),
            Err(UploadError::QueueFull { id: 11 })
        ));
        assert_eq!(s.refused, 3);
        // The queue flies in order: the newest due intent wins.
        assert_eq!(s.advance(12_000_000_000), Some(10));
    }

    #[test]
    fn a_disarming_upload_disarms_at_its_start() {
        let mut s = IntentSchedule::new();
        let mut a = intent(1, 0.0, &rest(Vector3::zeros()), Vector3::new(1.0, 0.0, 0.0));
        s.offer(&to_upload(&a)).expect("accepted");
        s.advance(0);
        assert!(s.armed());
        a.id = 2;
        a.armed = false;
        a.t0_ns = 1_000;
        s.offer(&to_upload(&a)).expect("accepted");
        s.advance(1_000);
        assert!(!s.armed());
    }
}
