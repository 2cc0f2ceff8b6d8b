//! The operator link: up while at least one operator's liveliness token is alive,
//! lost when the last one goes (its session closed, or Zenoh's lease expired). A
//! lost link asks the commander to hold and then land, per `[bridge.link_loss]`
//! (pure; the time is passed in).

use std::collections::BTreeSet;

use crate::config::{LinkLossAction, LinkLossConfig};

/// What the bridge asks the commander for when the link goes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LinkAction {
    Hold,
    Land,
}

/// The operators' tokens and the pending reaction to a loss.
#[derive(Clone, Debug)]
pub struct LinkMonitor {
    cfg: LinkLossConfig,
    alive: BTreeSet<String>,
    /// When the link was lost (`None`: up, or never up).
    lost_at_s: Option<f64>,
    land_pending: bool,
}

impl LinkMonitor {
    pub fn new(cfg: LinkLossConfig) -> Self {
        Self {
            cfg,
            alive: BTreeSet::new(),
            lost_at_s: None,
            land_pending: false,
        }
    }

    /// Whether an operator is connected.
    pub fn up(&self) -> bool {
        !self.alive.is_empty()
    }

    /// The operators connected.
    pub fn operators(&self) -> impl Iterator<Item = &str> {
        self.alive.iter().map(String::as_str)
    }

    /// An operator's token appeared: the link is (again) up; a pending landing is
    /// called off (the vehicle keeps holding until the operator decides).
    pub fn token_up(&mut self, name: &str) {
        self.alive.insert(name.to_string());
        self.lost_at_s = None;
        self.land_pending = false;
    }

    /// An operator's token went at `now_s`; the reaction when it was the last one.
    pub fn token_down(&mut self, name: &str, now_s: f64) -> Option<LinkAction> {
        if !self.alive.remove(name) || self.up() {
            return None;
        }
        self.lost_at_s = Some(now_s);
        match self.cfg.action {
            LinkLossAction::HoldThenLand => {
                self.land_pending = true;
                Some(LinkAction::Hold)
            }
            LinkLossAction::Hold => Some(LinkAction::Hold),
            LinkLossAction::Land => Some(LinkAction::Land),
            LinkLossAction::None => None,
        }
    }

    /// The landing of `hold-then-land`, once, when the link stayed lost for `land_after_s`.
    pub fn poll(&mut self, now_s: f64) -> Option<LinkAction> {
        let lost = self.lost_at_s?;
        if self.land_pending && now_s - lost >= self.cfg.land_after_s {
            self.land_pending = false;
            return Some(LinkAction::Land);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn monitor(action: LinkLossAction) -> LinkMonitor {
        LinkMonitor::new(LinkLossConfig {
            action,
            land_after_s: 5.0,
        })
    }

    #[test]
    fn losing_the_last_operator_holds_then_lands_once() {
        let mut m = monitor(LinkLossAction::HoldThenLand);
        assert_eq!(m.poll(0.0), None, "never up: nothing to lose");
        m.token_up("gcs");
        m.token_up("tablet");
        assert_eq!(m.token_down("tablet", 1.0), None, "gcs is still there");
        assert_eq!(m.token_down("gcs", 2.0), Some(LinkAction::Hold));
        assert_eq!(m.poll(6.9), None);
        assert_eq!(m.poll(7.0), Some(LinkAction::Land));
        assert_eq!(m.poll(8.0), None, "once");
    }

    #[test]
    fn a_link_back_in_time_calls_the_landing_off() {
        let mut m = monitor(LinkLossAction::HoldThenLand);
        m.token_up("gcs");
        assert_eq!(m.token_down("gcs", 0.0), Some(LinkAction::Hold));
        m.token_up("gcs");
        assert_eq!(m.poll(100.0), None);
        assert!(m.up());
    }

    #[test]
    fn the_other_actions() {
        let mut m = monitor(LinkLossAction::Land);
        m.token_up("a");
        assert_eq!(m.token_down("a", 0.0), Some(LinkAction::Land));
        assert_eq!(m.poll(10.0), None);
        let mut m = monitor(LinkLossAction::Hold);
        m.token_up("a");
        assert_eq!(m.token_down("a", 0.0), Some(LinkAction::Hold));
        assert_eq!(m.poll(10.0), None);
        let mut m = monitor(LinkLossAction::None);
        m.token_up("a");
        assert_eq!(m.token_down("a", 0.0), None);
        // A token the monitor never saw going away is no loss.
        let mut m = monitor(LinkLossAction::Hold);
        assert_eq!(m.token_down("stranger", 0.0), None);
    }
}
