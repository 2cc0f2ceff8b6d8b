//! Request rate limiting: a token bucket (pure; the time is passed in).

/// Admits `rate_hz` requests per second on average, up to `burst` at once.
#[derive(Clone, Debug)]
pub struct TokenBucket {
    rate_hz: f64,
    burst: f64,
    tokens: f64,
    last_s: Option<f64>,
}

impl TokenBucket {
    /// A full bucket.
    pub fn new(rate_hz: f64, burst: u32) -> Self {
        Self {
            rate_hz,
            burst: f64::from(burst),
            tokens: f64::from(burst),
            last_s: None,
        }
    }

    /// Whether a request at `now_s` (monotonic seconds) is admitted (and takes a token).
    pub fn admit(&mut self, now_s: f64) -> bool {
        if let Some(last) = self.last_s {
            let dt = (now_s - last).max(0.0);
            self.tokens = (self.tokens + dt * self.rate_hz).min(self.burst);
        }
        self.last_s = Some(self.last_s.map_or(now_s, |l| l.max(now_s)));
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_burst_passes_then_the_rate_holds() {
        let mut b = TokenBucket::new(2.0, 3);
        assert!((0..3).all(|_| b.admit(0.0)), "the burst");
        assert!(!b.admit(0.0), "the bucket is empty");
        assert!(!b.admit(0.4), "0.8 tokens back");
        assert!(b.admit(0.5), "one token back after 0.5 s at 2 Hz");
        assert!(!b.admit(0.5));
        // A long pause refills to the burst only.
        assert_eq!((0..10).filter(|_| b.admit(100.0)).count(), 3);
    }

    proptest! {
        /// Over any sequence of request times, no more than burst + rate x span pass.
        #[test]
        fn never_more_than_burst_plus_rate_times_span(
            rate in 0.5f64..50.0,
            burst in 1u32..20,
            gaps in proptest::collection::vec(0.0f64..0.2, 1..300),
        ) {
            let mut b = TokenBucket::new(rate, burst);
            let mut t = 0.0;
            let mut admitted = 0u32;
            for g in &gaps {
                t += g;
                admitted += u32::from(b.admit(t));
            }
            prop_assert!(f64::from(admitted) <= f64::from(burst) + rate * t + 1e-9);
        }
    }
}
