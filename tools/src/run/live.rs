//! The launcher's live status line (once a second on stderr) and the children's CPU time.

use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;

use super::recorder::Recorder;
use crate::sim::Loop;

/// What a live process has used so far, from `/proc`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Usage {
    /// CPU time, s (utime + stime of `/proc/<pid>/stat`).
    pub cpu_seconds: Option<f64>,
    /// Context switches of its main thread (voluntary + involuntary, `/proc/<pid>/status`):
    /// the thread the pipeline's loop runs in.
    pub context_switches: Option<u64>,
}

impl Usage {
    /// Of process `pid` now (fields it cannot read are `None`).
    pub fn of(pid: u32) -> Self {
        Self {
            cpu_seconds: cpu_seconds(pid),
            context_switches: context_switches(pid),
        }
    }

    /// What was used between `before` and `self`.
    pub fn since(self, before: Self) -> Self {
        Self {
            cpu_seconds: self.cpu_seconds.zip(before.cpu_seconds).map(|(a, b)| a - b),
            context_switches: self
                .context_switches
                .zip(before.context_switches)
                .map(|(a, b)| a.saturating_sub(b)),
        }
    }
}

/// CPU time of a live process so far, s (utime + stime from `/proc/<pid>/stat`).
pub fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the command name (which is in parentheses and may contain spaces).
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / 100.0) // USER_HZ is 100 on Linux
}

/// Context switches of a live process's main thread so far.
fn context_switches(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    parse_context_switches(&status)
}

/// `voluntary_ctxt_switches` + `nonvoluntary_ctxt_switches` of a `/proc/<pid>/status` text.
fn parse_context_switches(status: &str) -> Option<u64> {
    let field = |name: &str| -> Option<u64> {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))?
            .trim()
            .parse()
            .ok()
    };
    Some(field("voluntary_ctxt_switches:")? + field("nonvoluntary_ctxt_switches:")?)
}

/// The status line: sim time, tracking error, loop rate, late ticks, losses.
pub struct LiveLine {
    pub quiet: bool,
    pub tty: bool,
    pub next: Instant,
    pub last_tick: u64,
    pub last_at: Instant,
}

impl LiveLine {
    pub fn show(
        &mut self,
        rec: &Recorder<ipc::Service>,
        lp: &Loop,
        stack: &[ProcessKind],
        failsafe: bool,
    ) {
        let now = Instant::now();
        if self.quiet || now < self.next {
            return;
        }
        self.next = now + Duration::from_secs(1);
        let Some(t) = rec.newest_truth() else { return };
        let k = t.header.tick;
        let rate = (k - self.last_tick.min(k)) as f64
            / now.duration_since(self.last_at).as_secs_f64().max(1e-9);
        (self.last_tick, self.last_at) = (k, now);
        let time = k as f64 * lp.dt;
        let late = rec
            .status(ProcessKind::Plant)
            .or(rec.status(ProcessKind::Driver))
            .map_or(0, |s| s.late);
        let (lost, rejected) = stack
            .iter()
            .filter_map(|k| rec.status(*k))
            .fold((0, 0), |(l, r), s| (l + s.lost, r + s.rejected));
        // A mission's reference is the commander's: the position and flight state instead.
        let tracking = match rec.mission.map(|m| m.flight_mode()) {
            Some(mode) => {
                let p = t.state().rho;
                let mode = mode.map_or("?".to_string(), |m| m.to_string());
                format!("ρ = ({:.2}, {:.2}, {:.2}) m  {mode}", p.x, p.y, p.z)
            }
            None => {
                let err = lp
                    .reference(time)
                    .map_or(f64::NAN, |r| (r.rho_r[0] - t.state().rho).norm());
                format!("|ρ−ρ_r| = {err:.4} m")
            }
        };
        let line = format!(
            "t = {time:7.2} s  {tracking}  loop {rate:7.1} Hz  late {late}  lost {lost}  rejected {rejected}{}",
            if failsafe { "  FAILSAFE" } else { "" }
        );
        if self.tty {
            eprint!("\r\x1b[2K{line}");
        } else {
            eprintln!("{line}");
        }
    }

    pub fn finish(&self) {
        if self.tty && !self.quiet {
            eprintln!();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn context_switches_are_the_sum_of_both_kinds_in_a_status_text() {
        let status =
            "Name:\tse3-plant\nvoluntary_ctxt_switches:\t12\nnonvoluntary_ctxt_switches:\t30\n";
        assert_eq!(parse_context_switches(status), Some(42));
        assert_eq!(
            parse_context_switches("Name:\tx\nvoluntary_ctxt_switches:\t1\n"),
            None
        );
    }

    #[test]
    fn the_usage_of_this_process_is_read_and_differences_never_go_negative() {
        let me = std::process::id();
        let before = Usage::of(me);
        assert!(before.cpu_seconds.is_some() && before.context_switches.is_some());
        std::thread::sleep(std::time::Duration::from_millis(2));
        let used = Usage::of(me).since(before);
        assert!(used.cpu_seconds.is_some_and(|c| c >= 0.0));
        assert!(
            used.context_switches.is_some_and(|n| n >= 1),
            "a sleep switches away"
        );
        assert_eq!(before.since(Usage::of(me)).context_switches, Some(0));
    }
}
