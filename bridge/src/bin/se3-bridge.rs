//! `se3-bridge`: the stack beyond the host over Zenoh. `serve` (the default, started
//! by `se3 run --bridge FILE` or next to a running stack) publishes the telemetry and
//! answers operator requests; `echo`, `hz`, `cmd` and `link` are the remote clients
//! (`se3 echo|hz|cmd --zenoh FILE` run them).

use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use clap::{Parser, Subcommand};
use se3_bridge::client::{self, Remote};
use se3_core::msg::ProcessKind;
use se3_node::process::{self, NodeArgs};
use se3_tools::cmd::CmdRequest;

/// The se3 Zenoh bridge and its remote clients.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Bridge a running stack: telemetry out, operator requests in (reads `[bridge]` of --config).
    Serve {
        #[command(flatten)]
        node: NodeArgs,
        /// Open the request interface without authentication (only with every endpoint on loopback).
        #[arg(long)]
        insecure: bool,
    },
    /// Print a bridged topic's messages (as `se3 echo`).
    Echo {
        #[command(flatten)]
        remote: Remote,
        /// A topic the bridge publishes (estimate, status, mission, truth, ...).
        topic: String,
        /// One JSON object per message and line.
        #[arg(long)]
        json: bool,
        /// Stop after N messages.
        #[arg(short = 'n', value_name = "N")]
        count: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long, value_name = "S")]
        duration: Option<f64>,
    },
    /// Rate and latency of bridged topics (as `se3 hz`).
    Hz {
        #[command(flatten)]
        remote: Remote,
        #[arg(required = true, num_args = 1..)]
        topics: Vec<String>,
        /// Measure for this many seconds.
        #[arg(long, value_name = "S", default_value_t = 5.0)]
        duration: f64,
        /// Print one JSON array on stdout.
        #[arg(long)]
        json: bool,
    },
    /// One operator request through the bridge (as `se3 cmd`, same exit codes).
    Cmd {
        #[command(flatten)]
        remote: Remote,
        /// Longest wait for the reply, s.
        #[arg(long, value_name = "S", default_value_t = 3.0, global = true)]
        timeout: f64,
        /// The reply as one JSON object.
        #[arg(long, global = true)]
        json: bool,
        #[command(subcommand)]
        request: CmdRequest,
    },
    /// Hold an operator link until Ctrl-C (its loss makes the bridge hold, then land).
    Link {
        #[command(flatten)]
        remote: Remote,
        /// This ground station's name (the token `<prefix>/<instance>/link/<name>`).
        #[arg(long, default_value = "gcs")]
        name: String,
    },
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Command::Serve { node, insecure } = args.command {
        return process::main(ProcessKind::Bridge, node, false, |ctx, shutdown| {
            se3_bridge::serve::run(ctx, shutdown, insecure)
        });
    }
    // A client says what went wrong itself; Zenoh's own lines only when asked (SE3_LOG).
    se3_node::logging::init_logging("warn,zenoh=error");
    let shutdown = Arc::new(AtomicBool::new(false));
    {
        let s = Arc::clone(&shutdown);
        if let Err(e) =
            ctrlc::set_handler(move || s.store(true, std::sync::atomic::Ordering::Relaxed))
        {
            eprintln!("se3-bridge: cannot handle Ctrl-C: {e}");
        }
    }
    let result = match &args.command {
        Command::Serve { .. } => unreachable!("handled above"),
        Command::Echo {
            remote,
            topic,
            json,
            count,
            duration,
        } => client::echo(
            remote,
            topic,
            *json,
            *count,
            *duration,
            &shutdown,
            &mut std::io::stdout().lock(),
        ),
        Command::Hz {
            remote,
            topics,
            duration,
            json,
        } => client::hz(remote, topics, *duration, *json, &shutdown),
        Command::Cmd {
            remote,
            timeout,
            json,
            request,
        } => client::cmd(remote, request, *timeout, *json),
        Command::Link { remote, name } => client::link(remote, name, &shutdown),
    };
    match result {
        Ok(code) => ExitCode::from(code as u8),
        Err(e) if se3_tools::cli::is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("se3-bridge: {e:#}");
            ExitCode::from(2)
        }
    }
}
