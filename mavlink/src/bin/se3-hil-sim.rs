//! `se3-hil-sim`: the se3 plant behind the PX4 simulator interface (the
//! simulator's side of the MAVLink HIL link), the CI peer of `se3-mavlink`.
//! Listens on TCP, flies one run in lockstep with the autopilot that
//! connects (holding the pending step for the next one that connects if the
//! link drops), prints a one-line summary and exits (0 done; 1 a bad
//! configuration or a failed link, logged; 2 a bad command line).

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::Parser;
use se3_mavlink::hil_sim::{self, SimArgs};

/// The se3 plant as a PX4-style HIL simulator.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Scenario file (a plain scenario or the resolved file of `se3 run`).
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Address to listen on (PX4 SITL connects to TCP 4560).
    #[arg(long, default_value = "127.0.0.1:4560")]
    listen: String,
    /// Seconds to wait for the autopilot to connect and send its HEARTBEAT.
    #[arg(long, default_value_t = 60.0)]
    connect_timeout_s: f64,
    /// Seconds to wait for each HIL_ACTUATOR_CONTROLS answer.
    #[arg(long, default_value_t = 10.0)]
    step_timeout_s: f64,
    /// Seconds to wait for the autopilot to connect again after the link
    /// dropped (the pending step is then sent again); 0: a dropped link ends the run.
    #[arg(long, default_value_t = 30.0)]
    reconnect_timeout_s: f64,
}

fn seconds(name: &str, s: f64) -> Result<Duration, String> {
    Duration::try_from_secs_f64(s)
        .map_err(|_| format!("--{name} must be a non-negative number of seconds, got {s}"))
}

fn main() -> ExitCode {
    se3_node::logging::init_process_logging();
    let a = Args::parse();
    let args = match (
        seconds("connect-timeout-s", a.connect_timeout_s),
        seconds("step-timeout-s", a.step_timeout_s),
        seconds("reconnect-timeout-s", a.reconnect_timeout_s),
    ) {
        (Ok(connect_timeout), Ok(step_timeout), Ok(reconnect_timeout)) => SimArgs {
            config: a.config,
            listen: a.listen,
            connect_timeout,
            step_timeout,
            reconnect_timeout,
        },
        (Err(e), _, _) | (_, Err(e), _) | (_, _, Err(e)) => {
            tracing::error!("{e}");
            return ExitCode::from(2);
        }
    };
    let shutdown = Arc::new(AtomicBool::new(false));
    let flag = shutdown.clone();
    if let Err(e) = ctrlc::set_handler(move || flag.store(true, Ordering::Relaxed)) {
        tracing::error!("cannot install the signal handler: {e}");
        return ExitCode::from(1);
    }
    match hil_sim::run(&args, &shutdown) {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            tracing::error!("se3-hil-sim: {e}");
            ExitCode::from(1)
        }
    }
}
