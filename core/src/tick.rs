//! Tick order at a node's input: every stream carries the truth tick it
//! derives from, and a node handles each tick once, in increasing order.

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
/// and is rejected otherwise.
#[derive(Clone, Copy, Debug, Default)]
pub struct TickGate {
    last: Option<u64>,
    held: Option<u64>,
    /// Far-ahead ticks that the next sample did not confirm (rejected samples).
    pub rejected_jumps: u64,
}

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
                // The jump is confirmed: the stream really continues from there.
                self.last = Some(k);
                return TickVerdict::Accept;
            }
            self.rejected_jumps += 1;
        }
        if k <= last {
            return TickVerdict::Late;
        }
        if k > last.saturating_add(MAX_TICK_JUMP) {
            self.held = Some(k);
            return TickVerdict::Held;
        }
        self.last = Some(k);
        TickVerdict::Accept
    }
}

impl TickGate {
    /// [`TickGate::admit`] for a node loop: a late tick is counted in `late`,
    /// a held jump is logged; `true` means use the sample.
    pub fn accept(&mut self, k: u64, late: &mut u64) -> bool {
        match self.admit(k) {
            TickVerdict::Accept => true,
            TickVerdict::Late => {
                *late += 1;
                false
            }
            TickVerdict::Held => {
                tracing::warn!(
                    tick = k,
                    "an input jumped far ahead of the stream: held until the next sample confirms it"
                );
                false
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
