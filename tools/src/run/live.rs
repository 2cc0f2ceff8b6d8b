//! The launcher's live status line (once a second on stderr) and the children's CPU time.

use std::time::{Duration, Instant};

use iceoryx2::prelude::ipc;
use se3_core::msg::ProcessKind;

use super::recorder::Recorder;
use crate::sim::Loop;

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
