//! The deadline on the `pose` input: position fixes arrive at a few tens of Hz
//! and may stop (a motion-capture dropout, a GPS outage, a dead driver thread)
//! while the IMU goes on. Without fixes the position is dead-reckoned on the
//! accelerometer and drifts, so a silence longer than `estimator.pose_deadline_s`
//! is an input-deadline miss: logged, counted once per episode, and its end
//! reported. Time is the IMU's sample time, so the deadline means the same in
//! realtime and in lockstep (where wall time says nothing).

/// What [`PoseDeadline`] reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseEvent {
    /// No fix for `for_ns` of sample time (once per silence).
    Silent { for_ns: u64 },
    /// A fix arrived after a silence of `after_ns`.
    Back { after_ns: u64 },
}

/// The silence watch of the `pose` input, on sample time.
#[derive(Clone, Debug)]
pub struct PoseDeadline {
    deadline_ns: u64,
    /// Sample time of the newest fix received, or of the first IMU sample before any fix.
    last_ns: Option<u64>,
    silent: bool,
    /// Silence episodes so far.
    pub misses: u64,
}

impl PoseDeadline {
    pub fn new(deadline_s: f64) -> Self {
        Self {
            deadline_ns: (deadline_s * 1e9).round() as u64,
            last_ns: None,
            silent: false,
            misses: 0,
        }
    }

    /// A fix measured at `sample_time_ns` arrived.
    pub fn on_fix(&mut self, sample_time_ns: u64) -> Option<PoseEvent> {
        let before = self.last_ns;
        self.last_ns = Some(before.map_or(sample_time_ns, |t| t.max(sample_time_ns)));
        if !self.silent {
            return None;
        }
        self.silent = false;
        Some(PoseEvent::Back {
            after_ns: sample_time_ns.saturating_sub(before.unwrap_or(sample_time_ns)),
        })
    }

    /// An IMU sample of `sample_time_ns` was processed.
    pub fn on_imu(&mut self, sample_time_ns: u64) -> Option<PoseEvent> {
        let last = *self.last_ns.get_or_insert(sample_time_ns);
        let for_ns = sample_time_ns.saturating_sub(last);
        if self.silent || for_ns <= self.deadline_ns {
            return None;
        }
        self.silent = true;
        self.misses += 1;
        Some(PoseEvent::Silent { for_ns })
    }

    /// Whether the input is silent now.
    pub fn is_silent(&self) -> bool {
        self.silent
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn fixes_within_the_deadline_raise_nothing() {
        let mut d = PoseDeadline::new(0.5);
        for k in 0..2000u64 {
            let t = k * 2 * MS;
            if k % 10 == 0 {
                // 50 Hz fixes measured 100 ms before they arrive.
                assert_eq!(d.on_fix(t.saturating_sub(100 * MS)), None);
            }
            assert_eq!(d.on_imu(t), None);
        }
        assert_eq!(d.misses, 0);
    }

    #[test]
    fn a_silence_is_reported_once_and_its_end_too() {
        let mut d = PoseDeadline::new(0.5);
        d.on_fix(0);
        assert_eq!(d.on_imu(500 * MS), None, "exactly the deadline is not late");
        assert_eq!(
            d.on_imu(502 * MS),
            Some(PoseEvent::Silent { for_ns: 502 * MS })
        );
        assert_eq!(d.on_imu(900 * MS), None, "once per silence");
        assert!(d.is_silent());
        assert_eq!(
            d.on_fix(1_000 * MS),
            Some(PoseEvent::Back {
                after_ns: 1_000 * MS
            })
        );
        assert_eq!(d.on_imu(1_002 * MS), None);
        assert_eq!(
            d.on_imu(1_600 * MS),
            Some(PoseEvent::Silent { for_ns: 600 * MS })
        );
        assert_eq!(d.misses, 2);
    }

    #[test]
    fn a_stream_without_any_fix_is_silent_from_its_first_imu_sample() {
        let mut d = PoseDeadline::new(0.1);
        assert_eq!(d.on_imu(5_000 * MS), None);
        assert_eq!(
            d.on_imu(5_102 * MS),
            Some(PoseEvent::Silent { for_ns: 102 * MS })
        );
    }

    #[test]
    fn an_old_fix_does_not_move_the_newest_back() {
        let mut d = PoseDeadline::new(0.5);
        d.on_fix(400 * MS);
        d.on_fix(100 * MS);
        assert_eq!(d.on_imu(850 * MS), None);
    }
}
