//! Tick order at a node's input: every stream carries the truth tick it
//! derives from, and a node handles each tick once, in increasing order.

use se3_core::time::monotonic_ns;

use crate::ports::RateLimit;

/// A forward jump of more than this many ticks (0.2 s at 500 Hz) is believed
/// only when the next sample continues from it.
pub const MAX_TICK_JUMP: u64 = 100;

/// What [`TickGate::admit`] decided about a sample's tick.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TickVerdict {
    /// Newer than everything handled: use it.
    Accept,
    /// Not newer than a tick already handled: ignore it (counted as late).
    Late,
    /// Far ahead of the stream: held until the next sample confirms the jump.
    Held,
}

/// Admits ticks in increasing order. A single sample from far in the future
/// (a corrupt or hostile tick) would otherwise make every later, genuine sample
/// look late; so a jump of more than [`MAX_TICK_JUMP`] ticks is accepted only
/// when the following sample continues from it (a real restart of the stream),
/// and is rejected otherwise. Two or more consecutive bad samples confirm a
/// jump too; so after a jump, [`REVERT_AFTER`] samples that continue the *old*
/// stream one after the other prove it bogus, and the gate goes back to it (a
/// restarted stream's old publisher is gone and cannot do that).
#[derive(Clone, Copy, Debug)]
pub struct TickGate {
    last: Option<u64>,
    held: Option<u64>,
    /// After an accepted jump: the old stream's newest tick, and how many of its
    /// samples have continued it in a row since.
    abandoned: Option<(u64, u32)>,
    /// Far-ahead ticks that the next sample did not confirm, and confirmed jumps
    /// that the old stream then disproved (rejected samples).
    pub rejected_jumps: u64,
    /// The last `Accept` went back to the old stream: what the consumer built on
    /// the bogus samples must be undone ([`Self::take_reverted`]).
    reverted: bool,
    /// The "jumped far ahead" warning of [`Self::accept`]: at most one line a
    /// second, with the count of the ones it suppressed.
    held_log: RateLimit,
}

/// Wall time between two "jumped far ahead" warnings of one gate, ns.
pub const HELD_WARNING_PERIOD_NS: u64 = 1_000_000_000;

impl Default for TickGate {
    fn default() -> Self {
        Self {
            last: None,
            held: None,
            abandoned: None,
            rejected_jumps: 0,
            reverted: false,
            held_log: RateLimit::new(HELD_WARNING_PERIOD_NS),
        }
    }
}

/// Samples continuing the old stream in a row that undo a confirmed jump.
pub const REVERT_AFTER: u32 = 2;

impl TickGate {
    pub fn new() -> Self {
        Self::default()
    }

    /// Decides about tick `k`; the caller uses the sample on `Accept*` only.
    pub fn admit(&mut self, k: u64) -> TickVerdict {
        let Some(last) = self.last else {
            self.last = Some(k);
            return TickVerdict::Accept;
        };
        if let Some(held) = self.held.take() {
            if k == held.wrapping_add(1) {
                // The jump is confirmed: the stream really continues from there
                // (unless the old one goes on, see `abandoned`).
                self.abandoned = Some((last, 0));
                self.last = Some(k);
                return TickVerdict::Accept;
            }
            self.rejected_jumps += 1;
        }
        if k <= last {
            // The old stream going on: newer than its last tick, within a jump of it
            // (the bad samples took the place of some of its ticks).
            if let Some((old, n)) = self.abandoned
                && k > old
                && k <= old.saturating_add(MAX_TICK_JUMP)
            {
                if n + 1 >= REVERT_AFTER {
                    // The old stream is alive: the jump was bogus.
                    self.abandoned = None;
                    self.rejected_jumps += 1;
                    self.reverted = true;
                    self.last = Some(k);
                    return TickVerdict::Accept;
                }
                self.abandoned = Some((k, n + 1));
            }
            return TickVerdict::Late;
        }
        if k > last.saturating_add(MAX_TICK_JUMP) {
            self.held = Some(k);
            return TickVerdict::Held;
        }
        // The new stream goes on: the old one's run of samples is broken.
        if let Some((_, n)) = self.abandoned.as_mut() {
            *n = 0;
        }
        self.last = Some(k);
        TickVerdict::Accept
    }
}

impl TickGate {
    /// Whether the gate went back to the old stream since the last call (then
    /// state built on the samples of the bogus jump is wrong: reset it).
    pub fn take_reverted(&mut self) -> bool {
        std::mem::take(&mut self.reverted)
    }

    /// [`TickGate::admit`] for a node loop: a late tick is counted in `late`,
    /// a held jump is logged (at most once a second, with the number of
    /// suppressed repeats); `true` means use the sample.
    pub fn accept(&mut self, k: u64, late: &mut u64) -> bool {
        self.accept_at(k, late, monotonic_ns())
    }

    /// [`TickGate::accept`] at wall time `now_ns` (what the log's rate limit uses).
    pub fn accept_at(&mut self, k: u64, late: &mut u64, now_ns: u64) -> bool {
        match self.admit(k) {
            TickVerdict::Accept => true,
            TickVerdict::Late => {
                *late += 1;
                false
            }
            TickVerdict::Held => {
                if let Some(suppressed) = self.held_log.allow(now_ns) {
                    tracing::warn!(
                        tick = k,
                        suppressed,
                        "an input jumped far ahead of the stream: held until the next sample confirms it"
                    );
                }
                false
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use std::sync::{Arc, Mutex};

    /// Collects what a `tracing` subscriber writes.
    #[derive(Clone, Default)]
    struct Captured(Arc<Mutex<Vec<u8>>>);

    impl Write for Captured {
        fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
            self.0
                .lock()
                .map_err(|_| std::io::Error::other("poisoned"))?
                .extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Captured {
        fn lines(&self) -> Vec<String> {
            let bytes = self.0.lock().map(|b| b.clone()).unwrap_or_default();
            String::from_utf8_lossy(&bytes)
                .lines()
                .map(str::to_owned)
                .collect()
        }
    }

    #[test]
    fn the_far_ahead_warning_is_rate_limited_with_a_count_of_the_suppressed_ones() {
        let out = Captured::default();
        let writer = out.clone();
        let subscriber = tracing_subscriber::fmt()
            .with_writer(move || writer.clone())
            .with_ansi(false)
            .finish();
        let mut late = 0;
        tracing::subscriber::with_default(subscriber, || {
            let mut g = TickGate::new();
            // A 100 kHz stream whose every other sample jumps far ahead, for 2.5 s of wall time:
            // 125 000 held samples.
            let mut k = 0u64;
            for i in 0..250_000u64 {
                let now_ns = 1_000 + i * 10_000;
                if i % 2 == 1 {
                    assert!(!g.accept_at(k + 1_000_000, &mut late, now_ns));
                } else {
                    k += 1;
                    assert!(g.accept_at(k, &mut late, now_ns));
                }
            }
            assert_eq!(
                g.rejected_jumps, 124_999,
                "every held jump is still counted"
            );
        });
        let lines: Vec<String> = out
            .lines()
            .into_iter()
            .filter(|l| l.contains("jumped far ahead"))
            .collect();
        assert_eq!(
            lines.len(),
            3,
            "one line per second of wall time: {lines:#?}"
        );
        assert!(lines[0].contains("suppressed=0"), "{}", lines[0]);
        // The lines at 1 s and 2 s each count the 49 999 held samples in between.
        for l in &lines[1..] {
            assert!(l.contains("suppressed=49999"), "{l}");
        }
        assert_eq!(late, 0);
    }

    #[test]
    fn ticks_in_order_are_accepted_and_repeats_are_late() {
        let mut g = TickGate::new();
        assert_eq!(g.admit(5), TickVerdict::Accept);
        assert_eq!(g.admit(6), TickVerdict::Accept);
        assert_eq!(g.admit(6), TickVerdict::Late);
        assert_eq!(g.admit(3), TickVerdict::Late);
        assert_eq!(g.admit(8), TickVerdict::Accept, "a small gap is just a gap");
    }

    #[test]
    fn one_tick_from_the_far_future_does_not_block_the_stream() {
        let mut g = TickGate::new();
        for k in 0..10 {
            assert_eq!(g.admit(k), TickVerdict::Accept);
        }
        assert_eq!(g.admit(u64::MAX - 1), TickVerdict::Held);
        assert_eq!(g.admit(10), TickVerdict::Accept);
        assert_eq!(g.admit(11), TickVerdict::Accept);
        assert_eq!(g.rejected_jumps, 1);
        assert_eq!(g.admit(1_000_000), TickVerdict::Held);
        assert_eq!(g.admit(11), TickVerdict::Late, "a repeat stays late");
        assert_eq!(g.rejected_jumps, 2);
    }

    #[test]
    fn consecutive_bad_ticks_are_undone_when_the_old_stream_goes_on() {
        let mut g = TickGate::new();
        for k in 0..=10 {
            assert_eq!(g.admit(k), TickVerdict::Accept);
        }
        // Two samples from a bad clock, one after the other, confirm a jump ...
        assert_eq!(g.admit(90_000), TickVerdict::Held);
        assert_eq!(g.admit(90_001), TickVerdict::Accept);
        // ... until the genuine stream shows it is still there (the bad samples
        // took the place of its ticks 11 and 12).
        assert_eq!(g.admit(13), TickVerdict::Late);
        assert!(!g.take_reverted());
        assert_eq!(g.admit(14), TickVerdict::Accept, "back on the old stream");
        assert!(g.take_reverted() && !g.take_reverted());
        assert_eq!(g.admit(15), TickVerdict::Accept);
        assert_eq!(g.rejected_jumps, 1);
        // Interleaved bad samples do not keep it away either.
        assert_eq!(g.admit(90_002), TickVerdict::Held);
        assert_eq!(g.admit(16), TickVerdict::Accept);
        assert_eq!(g.rejected_jumps, 2);
    }

    #[test]
    fn a_stale_old_sample_does_not_undo_a_real_restart() {
        let mut g = TickGate::new();
        assert_eq!(g.admit(100), TickVerdict::Accept);
        assert_eq!(g.admit(9_000), TickVerdict::Held);
        assert_eq!(g.admit(9_001), TickVerdict::Accept);
        // Stragglers of the old stream, each followed by the new stream going on.
        assert_eq!(g.admit(101), TickVerdict::Late);
        assert_eq!(g.admit(9_002), TickVerdict::Accept);
        assert_eq!(g.admit(102), TickVerdict::Late);
        assert_eq!(g.admit(9_003), TickVerdict::Accept);
        assert_eq!(
            g.admit(100),
            TickVerdict::Late,
            "not newer than the old stream"
        );
        assert_eq!(
            g.admit(500),
            TickVerdict::Late,
            "too far from the old stream"
        );
        assert_eq!(g.rejected_jumps, 0);
    }

    #[test]
    fn a_confirmed_jump_is_a_restart_of_the_stream() {
        let mut g = TickGate::new();
        assert_eq!(g.admit(0), TickVerdict::Accept);
        assert_eq!(g.admit(5000), TickVerdict::Held);
        assert_eq!(g.admit(5001), TickVerdict::Accept);
        assert_eq!(g.admit(5002), TickVerdict::Accept);
        assert_eq!(g.admit(1), TickVerdict::Late);
        assert_eq!(g.rejected_jumps, 0);
    }
}
