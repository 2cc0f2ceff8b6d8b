//! The controller's failsafe ladder for a stale estimate (`[failsafe]`),
//! pure logic on wall-clock nanoseconds (no I/O, no allocation).
//!
//! ```text
//! running ──(no accepted estimate for estimate_timeout_ms)──► hold ──(hold_s)──► descend ──(descend_s)──► motors_off
//!    ▲                                                          │                  │                        │
//!    └──────────────────── a fresh accepted estimate ───────────┴──────────────────┴────────────────────────┘
//! ```
//!
//! - `hold`: thrust `m̂ g`, zero torque. No fresh attitude exists, so "hold
//!   the last attitude" cannot be closed-loop; zero torque keeps the body
//!   rate the vehicle had (a damping torque `−K ω̂` on the *last* ω̂ would be
//!   a constant open-loop torque, worse than none).
//! - `descend`: thrust `descend_thrust_ratio · m̂ g` (default 0.9: about
//!   1 m/s² downwards for a level vehicle), zero torque.
//! - `motors_off`: zero wrench until a fresh estimate arrives.
//!
//! Every rung starts at its *scheduled* time (the estimate's age), not when
//! the node happened to notice, so a late poll yields the same ladder.
//! The node ([`crate::node`]) runs it in realtime only: in lockstep the plant
//! waits for command `k` and its own lockstep timeout rules.

use nalgebra::Vector3;
use se3_core::Wrench;
use se3_core::msg::Mode;
use serde::{Deserialize, Serialize};

/// `[failsafe]`: the controller's ladder for a stale estimate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailsafeConfig {
    /// Run the ladder in realtime (default true; lockstep never runs it).
    pub enabled: bool,
    /// No accepted estimate for this long enters `hold`, ms (default 15: below
    /// the plant's `stack.command_timeout_ms` of 20, so the plant keeps
    /// receiving commands across the hand-over).
    pub estimate_timeout_ms: f64,
    /// Time in `hold` before `descend`, s (default 1).
    pub hold_s: f64,
    /// Time in `descend` before `motors_off`, s (default 3).
    pub descend_s: f64,
    /// Thrust while descending, a fraction of `m̂ g` (default 0.9).
    pub descend_thrust_ratio: f64,
}

impl Default for FailsafeConfig {
    fn default() -> Self {
        Self {
            enabled: true,
            estimate_timeout_ms: 15.0,
            hold_s: 1.0,
            descend_s: 3.0,
            descend_thrust_ratio: 0.9,
        }
    }
}

/// A `[failsafe]` value out of range; the message names the field.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum LadderConfigError {
    #[error("failsafe.{field} must be {rule}, got {value}")]
    OutOfRange {
        field: &'static str,
        rule: &'static str,
        value: f64,
    },
}

/// Validated [`FailsafeConfig`], in ns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LadderParams {
    pub enabled: bool,
    pub estimate_timeout_ns: u64,
    pub hold_ns: u64,
    pub descend_ns: u64,
    pub descend_thrust_ratio: f64,
}

impl FailsafeConfig {
    pub fn validate(&self) -> Result<LadderParams, LadderConfigError> {
        let check = |field, rule, value: f64, ok: bool| {
            if value.is_finite() && ok {
                Ok(())
            } else {
                Err(LadderConfigError::OutOfRange { field, rule, value })
            }
        };
        let t = self.estimate_timeout_ms;
        check(
            "estimate_timeout_ms",
            "in (0, 60000] ms",
            t,
            t > 0.0 && t <= 60_000.0,
        )?;
        let h = self.hold_s;
        check("hold_s", "in [0, 3600] s", h, (0.0..=3600.0).contains(&h))?;
        let d = self.descend_s;
        check(
            "descend_s",
            "in [0, 3600] s",
            d,
            (0.0..=3600.0).contains(&d),
        )?;
        let r = self.descend_thrust_ratio;
        check(
            "descend_thrust_ratio",
            "in [0, 1]",
            r,
            (0.0..=1.0).contains(&r),
        )?;
        let ns = |s: f64| (s * 1e9).round() as u64;
        Ok(LadderParams {
            enabled: self.enabled,
            estimate_timeout_ns: ns(t * 1e-3),
            hold_ns: ns(h),
            descend_ns: ns(d),
            descend_thrust_ratio: r,
        })
    }
}

/// The rungs of the ladder.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rung {
    /// Fresh estimates: the tracking law commands.
    Running,
    Hold,
    Descend,
    MotorsOff,
}

impl Rung {
    /// The status mode reported for it.
    pub fn mode(self) -> Mode {
        match self {
            Rung::Running => Mode::Running,
            Rung::Hold => Mode::Hold,
            Rung::Descend => Mode::Descend,
            Rung::MotorsOff => Mode::MotorsOff,
        }
    }
}

/// A change of rung.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Transition {
    pub from: Rung,
    pub to: Rung,
    /// Age of the last accepted estimate at the (scheduled) transition, ns.
    pub age_ns: u64,
}

/// The ladder's state.
#[derive(Clone, Debug)]
pub struct Ladder {
    params: LadderParams,
    rung: Rung,
    /// Wall time of the last accepted estimate (`None`: none yet, inactive).
    last_fresh_ns: Option<u64>,
    /// When the current rung began (scheduled), ns.
    rung_since_ns: u64,
    /// Times the ladder left `running`.
    pub entries: u64,
}

impl Ladder {
    pub fn new(params: LadderParams) -> Self {
        Self {
            params,
            rung: Rung::Running,
            last_fresh_ns: None,
            rung_since_ns: 0,
            entries: 0,
        }
    }

    pub fn params(&self) -> &LadderParams {
        &self.params
    }

    pub fn rung(&self) -> Rung {
        self.rung
    }

    /// Whether the ladder (not the law) commands now.
    pub fn active(&self) -> bool {
        self.rung != Rung::Running
    }

    /// An estimate was accepted at `now_ns`: back to `running` (the transition,
    /// if the ladder was active).
    pub fn on_fresh(&mut self, now_ns: u64) -> Option<Transition> {
        let age_ns = self.last_fresh_ns.map_or(0, |t| now_ns.saturating_sub(t));
        self.last_fresh_ns = Some(now_ns);
        let from = self.rung;
        if from == Rung::Running {
            return None;
        }
        self.rung = Rung::Running;
        self.rung_since_ns = now_ns;
        Some(Transition {
            from,
            to: Rung::Running,
            age_ns,
        })
    }

    /// When the next rung is due (`None`: nothing scheduled — disabled, no
    /// estimate yet, or at the last rung).
    pub fn next_change_ns(&self) -> Option<u64> {
        let last = self.last_fresh_ns?;
        if !self.params.enabled {
            return None;
        }
        match self.rung {
            Rung::Running => Some(last.saturating_add(self.params.estimate_timeout_ns)),
            Rung::Hold => Some(self.rung_since_ns.saturating_add(self.params.hold_ns)),
            Rung::Descend => Some(self.rung_since_ns.saturating_add(self.params.descend_ns)),
            Rung::MotorsOff => None,
        }
    }

    /// Advances one rung if it is due at `now_ns` (call until `None`: a late
    /// poll may owe several).
    pub fn poll(&mut self, now_ns: u64) -> Option<Transition> {
        let at = self.next_change_ns()?;
        if now_ns <= at {
            return None;
        }
        let from = self.rung;
        let to = match from {
            Rung::Running => {
                self.entries += 1;
                Rung::Hold
            }
            Rung::Hold => Rung::Descend,
            Rung::Descend | Rung::MotorsOff => Rung::MotorsOff,
        };
        self.rung = to;
        self.rung_since_ns = at;
        Some(Transition {
            from,
            to,
            age_ns: at.saturating_sub(self.last_fresh_ns.unwrap_or(at)),
        })
    }

    /// The estimate publisher is known dead: the estimate is stale now, so
    /// `running` enters `hold` at once instead of at the timeout.
    pub fn on_publisher_dead(&mut self, now_ns: u64) -> Option<Transition> {
        let last = self.last_fresh_ns?;
        if self.rung != Rung::Running || !self.params.enabled {
            return None;
        }
        self.entries += 1;
        self.rung = Rung::Hold;
        self.rung_since_ns = now_ns;
        Some(Transition {
            from: Rung::Running,
            to: Rung::Hold,
            age_ns: now_ns.saturating_sub(last),
        })
    }

    /// The ladder's wrench for hover thrust `hover_n` (`m̂ g`); `None` while running.
    pub fn wrench(&self, hover_n: f64) -> Option<Wrench> {
        let f = match self.rung {
            Rung::Running => return None,
            Rung::Hold => hover_n,
            Rung::Descend => self.params.descend_thrust_ratio * hover_n,
            Rung::MotorsOff => 0.0,
        };
        Some(Wrench {
            f,
            tau: Vector3::zeros(),
        })
    }
}

/// The ladder's command clock. While the ladder commands, no estimate says which tick it
/// is: the controller commands every tick of its own clock, extrapolated from the last
/// accepted estimate, `k = k_e + ⌊(now − t_e) / dt⌋` (`t_e` when that estimate arrived),
/// never ahead of the plant (which published tick `k` before its estimate could exist)
/// and never a tick already commanded.
#[derive(Clone, Copy, Debug)]
pub struct CommandClock {
    dt_ns: u64,
    /// The last accepted estimate: (tick, seq, receive time, ns).
    last_estimate: Option<(u64, u64, u64)>,
    /// The newest tick commanded (by the law or the ladder).
    last_command_tick: Option<u64>,
}

impl CommandClock {
    /// A clock with tick period `dt_ns` (at least 1 ns).
    pub fn new(dt_ns: u64) -> Self {
        Self {
            dt_ns: dt_ns.max(1),
            last_estimate: None,
            last_command_tick: None,
        }
    }

    /// The law commanded `tick` for the estimate `seq` that arrived at `received_ns`.
    pub fn on_estimate(&mut self, tick: u64, seq: u64, received_ns: u64) {
        self.last_estimate = Some((tick, seq, received_ns));
        self.last_command_tick = Some(self.last_command_tick.map_or(tick, |c| c.max(tick)));
    }

    /// The tick of the last accepted estimate (0 before the first).
    pub fn last_estimate_tick(&self) -> u64 {
        self.last_estimate.map_or(0, |e| e.0)
    }

    /// When the next tick of the clock falls (`None` before the first estimate).
    pub fn next_tick_ns(&self) -> Option<u64> {
        let (k_e, _, t_e) = self.last_estimate?;
        let next_k = self.last_command_tick.map_or(k_e, |c| c.max(k_e)) + 1;
        Some(t_e.saturating_add((next_k - k_e).saturating_mul(self.dt_ns)))
    }

    /// The tick to command at `now_ns` and the seq of the last estimate, if that tick
    /// has not been commanded yet (it is then counted as commanded).
    pub fn due(&mut self, now_ns: u64) -> Option<(u64, u64)> {
        let (k_e, seq_e, t_e) = self.last_estimate?;
        let k = k_e + now_ns.saturating_sub(t_e) / self.dt_ns;
        if self.last_command_tick.is_some_and(|c| k <= c) {
            return None;
        }
        self.last_command_tick = Some(k);
        Some((k, seq_e))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;
    const S: u64 = 1_000_000_000;

    fn ladder() -> Ladder {
        Ladder::new(FailsafeConfig::default().validate().expect("defaults"))
    }

    #[test]
    fn the_defaults_are_the_documented_ones() {
        let p = FailsafeConfig::default().validate().expect("valid");
        assert_eq!(p.estimate_timeout_ns, 15 * MS);
        assert_eq!((p.hold_ns, p.descend_ns), (S, 3 * S));
        assert_eq!(p.descend_thrust_ratio, 0.9);
        assert!(p.enabled);
    }

    #[test]
    fn a_stale_estimate_climbs_hold_descend_motors_off_on_schedule() {
        let mut l = ladder();
        assert_eq!(l.poll(10 * S), None, "inactive before the first estimate");
        let t0 = 10 * S;
        assert_eq!(l.on_fresh(t0), None);
        assert_eq!(l.poll(t0 + 15 * MS), None, "not before the timeout");
        let hold = l.poll(t0 + 15 * MS + 1).expect("hold");
        assert_eq!(
            (hold.from, hold.to, hold.age_ns),
            (Rung::Running, Rung::Hold, 15 * MS)
        );
        assert_eq!(
            l.wrench(4.7),
            Some(Wrench {
                f: 4.7,
                tau: Vector3::zeros()
            })
        );
        assert_eq!(l.poll(t0 + S), None);
        let d = l.poll(t0 + 15 * MS + S + 1).expect("descend");
        assert_eq!((d.to, d.age_ns), (Rung::Descend, 15 * MS + S));
        assert!((l.wrench(10.0).expect("wrench").f - 9.0).abs() < 1e-12);
        let off = l.poll(t0 + 15 * MS + 4 * S + 1).expect("motors off");
        assert_eq!((off.to, off.age_ns), (Rung::MotorsOff, 15 * MS + 4 * S));
        assert_eq!(l.wrench(10.0).map(|w| w.f), Some(0.0));
        assert_eq!(l.poll(t0 + 100 * S), None, "the last rung");
        assert_eq!(l.rung().mode(), Mode::MotorsOff);
        assert_eq!(l.entries, 1);
    }

    #[test]
    fn a_late_poll_owes_every_rung_at_its_scheduled_time() {
        let mut l = ladder();
        l.on_fresh(0);
        let mut seen = Vec::new();
        while let Some(t) = l.poll(2 * S) {
            seen.push((t.to, t.age_ns));
        }
        assert_eq!(
            seen,
            vec![(Rung::Hold, 15 * MS), (Rung::Descend, 15 * MS + S)]
        );
        assert_eq!(l.next_change_ns(), Some(15 * MS + 4 * S));
    }

    #[test]
    fn a_fresh_estimate_returns_to_running_from_any_rung() {
        for wait in [20 * MS, 2 * S, 10 * S] {
            let mut l = ladder();
            l.on_fresh(0);
            while l.poll(wait).is_some() {}
            assert!(l.active());
            let back = l.on_fresh(wait).expect("back to running");
            assert_eq!((back.to, back.age_ns), (Rung::Running, wait));
            assert_eq!(l.wrench(5.0), None);
            assert!(!l.active());
            assert_eq!(l.poll(wait + 10 * MS), None, "fresh again");
        }
    }

    #[test]
    fn a_disabled_ladder_never_leaves_running() {
        let mut l = Ladder::new(
            FailsafeConfig {
                enabled: false,
                ..Default::default()
            }
            .validate()
            .expect("valid"),
        );
        l.on_fresh(0);
        assert_eq!(l.poll(100 * S), None);
        assert_eq!(l.on_publisher_dead(S), None);
        assert_eq!(l.wrench(5.0), None);
    }

    #[test]
    fn a_dead_estimator_enters_hold_at_once() {
        let mut l = ladder();
        l.on_fresh(S);
        let t = l.on_publisher_dead(S + MS).expect("hold");
        assert_eq!(t.to, Rung::Hold);
        assert_eq!(
            l.on_publisher_dead(S + 2 * MS),
            None,
            "already in the ladder"
        );
    }

    #[test]
    fn out_of_range_values_name_their_field() {
        let bad = [
            (
                FailsafeConfig {
                    estimate_timeout_ms: 0.0,
                    ..Default::default()
                },
                "failsafe.estimate_timeout_ms",
            ),
            (
                FailsafeConfig {
                    hold_s: -1.0,
                    ..Default::default()
                },
                "failsafe.hold_s",
            ),
            (
                FailsafeConfig {
                    descend_s: f64::NAN,
                    ..Default::default()
                },
                "failsafe.descend_s",
            ),
            (
                FailsafeConfig {
                    descend_thrust_ratio: 1.5,
                    ..Default::default()
                },
                "failsafe.descend_thrust_ratio",
            ),
        ];
        for (cfg, field) in bad {
            let err = cfg.validate().expect_err("out of range");
            assert!(err.to_string().starts_with(field), "{err}");
        }
        let err = toml::from_str::<FailsafeConfig>("hold_z = 1\n").expect_err("a typo");
        assert!(err.to_string().contains("hold_z"), "{err}");
        let cfg: FailsafeConfig = toml::from_str("hold_s = 2.5\n").expect("valid");
        assert_eq!(
            (cfg.hold_s, cfg.descend_s),
            (2.5, 3.0),
            "the rest at its default"
        );
    }

    #[test]
    fn the_command_clock_extrapolates_ticks_from_the_last_estimate_and_never_repeats_one() {
        let dt = 2 * MS;
        let mut c = CommandClock::new(dt);
        assert_eq!(
            (c.due(S), c.next_tick_ns()),
            (None, None),
            "no estimate yet"
        );
        c.on_estimate(100, 7, S);
        assert_eq!(c.last_estimate_tick(), 100);
        assert_eq!(c.next_tick_ns(), Some(S + dt), "tick 101 one period later");
        assert_eq!(c.due(S + dt / 2), None, "tick 100 was commanded by the law");
        assert_eq!(c.due(S + dt), Some((101, 7)));
        assert_eq!(c.due(S + dt + 1), None, "tick 101 is not commanded twice");
        assert_eq!(c.next_tick_ns(), Some(S + 2 * dt));
        // A late poll jumps to the tick of its time, never ahead of it.
        assert_eq!(c.due(S + 5 * dt + dt / 2), Some((105, 7)));
        // A fresh estimate for an older tick than commanded keeps the newest commanded.
        c.on_estimate(103, 9, S + 6 * dt);
        assert_eq!(c.due(S + 6 * dt + dt), None, "tick 104 <= 105 already sent");
        assert_eq!(c.due(S + 6 * dt + 3 * dt), Some((106, 9)));
    }
}
