//! `se3`: the quadrotor stack's command line.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use se3_tools::cli::{self, ScenarioArgs};
use se3_tools::{montecarlo, plots, sim};

/// Almost-global SE(3) tracking control of a quadrotor (Lefeber, van den Eijnden, Nijmeijer).
#[derive(Parser)]
#[command(name = "se3", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Closed loop in one process, ideal state feedback (the paper's scenario by default).
    Sim(SimArgs),
    /// Random initial conditions on the model-matched vehicle: the region of attraction
    /// (in-process; with --stack also through the real processes).
    Montecarlo(MonteCarloArgs),
    /// The multi-process stack over iceoryx2 (plant, sensors, estimator, controller).
    Run(se3_tools::run::RunArgs),
    /// Closed-loop latency and jitter of the stack, with its baselines.
    Latency(se3_tools::latency::LatencyArgs),
    /// Runs a driver process against a stand-in stack and reports which rule of the
    /// driver contract it breaks (bench use: the vehicle gets thrust commands).
    DriverCheck(se3_tools::driver_check::DriverCheckArgs),
    /// Attaches to a running stack and records its topics to MCAP (docs/recording.md).
    Record(se3_tools::record::attach::RecordArgs),
    /// Attaches to a running stack and serves the live view over the Foxglove
    /// WebSocket protocol (no file).
    View(ViewArgs),
    /// Feeds a recording's imu/pose through the estimator and controller and
    /// compares the new commands with the recorded ones.
    Replay(se3_tools::replay::ReplayArgs),
    /// The topics of a running stack: services, publishers, subscribers, rates, nodes.
    Topics(se3_tools::topics::TopicsArgs),
    /// Prints the decoded messages of a topic of a running stack.
    Echo(se3_tools::topics::EchoArgs),
    /// Rate and interval statistics of topics of a running stack.
    Hz(se3_tools::topics::HzArgs),
    /// Sends one request to the commander of a running mission stack (arm, takeoff H,
    /// goto X Y Z, waypoints FILE, hold, land, disarm, estop) and prints its answer.
    Cmd(se3_tools::cmd::CmdArgs),
    /// The Zenoh bridge (runs se3-bridge: `serve` next to a running stack, or its remote
    /// clients `echo`, `hz`, `cmd`, `link`; see docs/bridge.md).
    #[command(disable_help_flag = true)]
    Bridge {
        #[arg(
            trailing_var_arg = true,
            allow_hyphen_values = true,
            value_name = "ARGS"
        )]
        args: Vec<std::ffi::OsString>,
    },
}

#[derive(clap::Args)]
struct ViewArgs {
    #[command(flatten)]
    target: se3_tools::topics::Target,
    /// Address of the live view (loopback by default; port 0 picks a free one).
    #[arg(long, value_name = "ADDR:PORT", default_value = "127.0.0.1:8765")]
    foxglove: String,
    /// The scenario the stack flies, for the reference path and the tracking errors
    /// (default: the resolved file of the `se3 run` of this instance, if found).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Stop after this many seconds (default: until Ctrl-C or the stack stops).
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
}

#[derive(clap::Args)]
struct SimArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Write every control tick as CSV.
    #[arg(long, value_name = "FILE")]
    csv: Option<PathBuf>,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Write the paper's figures as PNGs into this directory (runs the
    /// scenario once more with the integral action toggled, for Fig. 1).
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
}

#[derive(clap::Args)]
#[command(mut_arg("duration", |a| a.help(
    "Simulated duration of each run in seconds (default: montecarlo.duration_s, 80)"
)))]
struct MonteCarloArgs {
    #[command(flatten)]
    scenario: ScenarioArgs,
    /// Number of random starts (two fixed upside-down starts are added).
    #[arg(long, default_value_t = 100)]
    runs: usize,
    /// Seed of the first run; run i uses seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Fly only this start: seed:N (the random start of seed N), upside-down-x or
    /// upside-down-y (every run of a report has the command that replays it).
    #[arg(long, value_name = "START", conflicts_with_all = ["runs", "seed"])]
    start: Option<montecarlo::Start>,
    /// Worker threads (default: all cores); with --stack, the stacks flown at once.
    #[arg(long, visible_alias = "parallel", value_name = "N")]
    threads: Option<usize>,
    /// Also fly every start through the real processes (se3-plant, se3-sensors,
    /// se3-estimator, se3-controller in lockstep: the scenario's sensors, delays,
    /// actuator limits and motor lag), several isolated stacks at once, and report
    /// both side by side. Without --config: `se3 run`'s scenario (config/stack.toml).
    #[arg(long)]
    stack: bool,
    /// Directory of the stack's binaries (default: next to this executable).
    #[arg(long, value_name = "DIR", hide = true)]
    bin_dir: Option<PathBuf>,
    /// Print the report as one JSON object on stdout (with every run's outcome;
    /// with --stack: `in_process` and `stack`).
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    // First, before any thread starts: SIGINT/SIGTERM/SIGHUP are taken by one thread that
    // knows which signal came (until a subcommand has started something, it exits at once).
    let stop = match se3_node::process::stop_on_signals() {
        Ok(stop) => stop,
        Err(e) => {
            eprintln!("se3: error: cannot take the stop signals: {e}");
            return ExitCode::from(1);
        }
    };
    let cli = Cli::parse();
    // A stack Monte Carlo launches many stacks: their launcher's lines would bury its
    // progress (each run's failures are in its report).
    let default_filter = match &cli.command {
        Command::Montecarlo(a) if a.stack => "warn,se3_tools::run=off",
        _ => "info",
    };
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(se3_node::logging::stderr_colour())
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| default_filter.into()),
        )
        .init();
    // Through a Zenoh bridge: the same command line, run by se3-bridge.
    let via_bridge = match &cli.command {
        Command::Echo(a) => a.zenoh.is_some(),
        Command::Hz(a) => a.zenoh.is_some(),
        Command::Cmd(a) => a.zenoh.is_some(),
        Command::Bridge { .. } => true,
        _ => false,
    };
    if via_bridge {
        let mut args: Vec<std::ffi::OsString> = std::env::args_os().skip(1).collect();
        if matches!(cli.command, Command::Bridge { .. })
            && let Some(i) = args.iter().position(|a| a == "bridge")
        {
            args.remove(i);
        }
        let e = cli::exec_bridge(&args);
        eprintln!("se3: error: {e:#}");
        return ExitCode::from(2);
    }
    let result = match cli.command {
        Command::Sim(a) => run_sim(a).map(|()| 0),
        Command::Montecarlo(a) => run_montecarlo(a, stop.flag()),
        Command::Run(a) => se3_tools::run::main(a, stop.flag()),
        Command::Latency(a) => se3_tools::latency::main(a, stop.flag()),
        Command::DriverCheck(a) => run_driver_check(a, stop.flag()),
        Command::Record(a) => run_record(a, deferred(stop)),
        Command::View(a) => run_view(a, deferred(stop)),
        Command::Replay(a) => se3_tools::replay::main(&a),
        Command::Topics(a) => se3_tools::topics::topics(&a, deferred(stop)),
        Command::Echo(a) => {
            se3_tools::topics::echo(&a, deferred(stop), &mut std::io::stdout().lock())
        }
        Command::Hz(a) => se3_tools::topics::hz(&a, deferred(stop)),
        Command::Cmd(a) => se3_tools::cmd::main(&a),
        Command::Bridge { .. } => unreachable!("run by se3-bridge above"),
    };
    match result {
        Ok(code) => ExitCode::from(code.clamp(0, 255) as u8),
        // Its reader went away (`se3 echo imu | head -3`): nothing more to say.
        Err(e) if cli::is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("se3: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// The stop flag of a command that ends on its own after a signal (closing
/// its recording or its subscriptions) instead of being ended at once.
fn deferred(stop: &se3_node::process::Stop) -> &std::sync::atomic::AtomicBool {
    stop.defer();
    stop.flag()
}

fn print_recording(report: &se3_tools::record::RecordingReport, json: bool) -> Result<()> {
    if json {
        se3_tools::outln!("{}", serde_json::to_string(report)?)?;
    } else {
        let mut v = serde_json::to_value(report)?;
        if let Some(m) = v.as_object_mut() {
            m.remove("topics");
        }
        cli::print_human("se3 record", &v)?;
        se3_tools::outln!("topics")?;
        for (name, t) in &report.topics {
            se3_tools::outln!(
                "  {name:<10} offered {:<8} written {:<8} dropped {:<6} lost {}",
                t.offered,
                t.written,
                t.dropped,
                t.lost
            )?;
        }
    }
    Ok(())
}

fn run_record(
    a: se3_tools::record::attach::RecordArgs,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<i32> {
    let report = se3_tools::record::attach::run(&a, stop)?;
    print_recording(&report, a.json)?;
    Ok(if report.error.is_some() { 1 } else { 0 })
}

fn run_view(a: ViewArgs, stop: &std::sync::atomic::AtomicBool) -> Result<i32> {
    let report = se3_tools::record::attach::view(
        &a.target,
        &a.foxglove,
        a.config.as_deref(),
        a.duration,
        stop,
    )?;
    print_recording(&report, false)?;
    Ok(0)
}

fn run_driver_check(
    a: se3_tools::driver_check::DriverCheckArgs,
    shutdown: &std::sync::atomic::AtomicBool,
) -> Result<i32> {
    let report = se3_tools::driver_check::run(&a, shutdown)?;
    if a.json {
        se3_tools::outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        se3_tools::driver_check::print(&report)?;
    }
    Ok(if report.passed() { 0 } else { 1 })
}

fn run_sim(a: SimArgs) -> Result<()> {
    let scenario = a.scenario.load("")?;
    let long = scenario.sim.duration_s >= 600.0;
    let run = sim::simulate(&scenario, a.csv.is_some() || a.plots.is_some(), |p| {
        if long && ((p * 100.0).round() as u64).is_multiple_of(10) {
            eprint!("\rsimulating: {:>3.0} %", p * 100.0);
        }
    })?;
    if long {
        eprintln!();
    }
    if let Some(w) = &run.preflight.warning {
        tracing::warn!("{w}");
    }
    if let Some(path) = &a.csv {
        cli::write_csv(path, &run.records)?;
    }
    if let Some(dir) = &a.plots {
        write_plots(dir, &scenario, &run)?;
    }
    if a.json {
        let mut v = serde_json::to_value(&run.summary)?;
        v["preflight"] = serde_json::to_value(&run.preflight)?;
        se3_tools::outln!("{}", serde_json::to_string(&v)?)?;
    } else {
        cli::print_human(
            &format!(
                "se3 sim: {} controller, integral action {}, {:.1} s",
                scenario.controller.kind_name(),
                if scenario.controller.integral {
                    "on"
                } else {
                    "off"
                },
                run.summary.duration_s
            ),
            &run.summary,
        )?;
        cli::print_human("preflight", &run.preflight)?;
    }
    Ok(())
}

fn write_plots(
    dir: &std::path::Path,
    scenario: &se3_tools::scenario::Scenario,
    run: &sim::SimRun,
) -> Result<()> {
    std::fs::create_dir_all(dir)
        .with_context(|| format!("cannot create plot directory {}", dir.display()))?;
    let mut other = scenario.clone();
    other.controller.integral = !scenario.controller.integral;
    let other_run = sim::simulate(&other, true, |_| {})?;
    let (with, without) = if scenario.controller.integral {
        (&run.records, &other_run.records)
    } else {
        (&other_run.records, &run.records)
    };
    fn fail(what: &'static str) -> impl Fn(Box<dyn std::error::Error>) -> anyhow::Error {
        move |e| anyhow::anyhow!("cannot draw {what}: {e}")
    }
    plots::position_errors(&dir.join("fig1_position_error.png"), with, without, 0.0)
        .map_err(fail("Fig. 1"))?;
    let steady = (scenario.sim.duration_s / 3.0).min(10.0);
    plots::position_errors(
        &dir.join("fig1b_position_error_steady.png"),
        with,
        without,
        steady,
    )
    .map_err(fail("Fig. 1 (steady state)"))?;
    plots::attitude_errors(&dir.join("fig2_attitude_error.png"), &run.records)
        .map_err(fail("Fig. 2"))?;
    plots::path_3d(&dir.join("path_3d.png"), &run.records).map_err(fail("the 3-D path"))?;
    eprintln!("plots written to {}", dir.display());
    Ok(())
}

fn run_montecarlo(a: MonteCarloArgs, shutdown: &std::sync::atomic::AtomicBool) -> Result<i32> {
    montecarlo::check_runs(a.runs).map_err(anyhow::Error::msg)?;
    let threads = a
        .threads
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    anyhow::ensure!(
        threads >= 1,
        "--threads/--parallel must be at least 1, got 0"
    );
    if a.stack {
        montecarlo::stack::check_parallel(threads).map_err(anyhow::Error::msg)?;
    }
    // `--stack` flies `se3 run`'s scenario by default; in-process, the paper's.
    let (text, origin) = if a.stack {
        montecarlo::stack::scenario_text(a.scenario.config.as_deref())?
    } else {
        match &a.scenario.config {
            Some(path) => (
                se3_tools::scenario::read_config_text(path)?,
                path.display().to_string(),
            ),
            None => (String::new(), "(built-in default)".to_string()),
        }
    };
    let mut scenario = se3_tools::scenario::Scenario::from_toml(&text, &origin)?;
    a.scenario.apply(&mut scenario)?;
    if let Some(d) = a.scenario.duration {
        scenario.montecarlo.duration_s = d;
    }
    let (starts, seed) = match a.start {
        Some(s @ montecarlo::Start::Random { seed }) => (vec![s], seed),
        Some(s) => (vec![s], a.seed),
        None => (montecarlo::starts(&scenario, a.runs, a.seed), a.seed),
    };
    let report = montecarlo::run_starts(&scenario, &starts, seed, threads, |done, total| {
        if done == total || done % (total / 20).max(1) == 0 {
            eprint!("\rmontecarlo: {done}/{total} runs");
            if done == total {
                eprintln!("{}", if a.stack { " in-process" } else { "" });
            }
        }
    })?;
    if !a.stack {
        if a.json {
            se3_tools::outln!("{}", serde_json::to_string(&report)?)?;
        } else {
            let mut v = serde_json::to_value(&report)?;
            if let Some(m) = v.as_object_mut() {
                m.remove("outcomes");
            }
            cli::print_human(
                &format!("se3 montecarlo: {} controller", report.controller),
                &v,
            )?;
        }
        return Ok(0);
    }
    let base: toml::Table =
        toml::from_str(&text).with_context(|| format!("invalid config {origin}"))?;
    let experiment = montecarlo::stack::Experiment {
        scenario: &scenario,
        base: &base,
        origin: &origin,
        args: &a.scenario,
        bin_dir: a.bin_dir.clone(),
        parallel: threads,
    };
    let began = std::time::Instant::now();
    let stack = montecarlo::stack::run(&experiment, &starts, seed, shutdown, |done, total| {
        let elapsed = began.elapsed().as_secs_f64();
        let eta = elapsed / done as f64 * (total - done) as f64;
        eprint!(
            "\rmontecarlo --stack: {done}/{total} runs, {elapsed:.0} s elapsed, ETA {eta:.0} s   "
        );
        if done == total {
            eprintln!();
        }
    })?;
    if stack.interrupted {
        eprintln!(
            "\nse3 montecarlo: {}; {} of {} starts flew",
            se3_node::process::stop_description(),
            stack.flown,
            stack.starts
        );
    }
    if a.json {
        se3_tools::outln!(
            "{}",
            serde_json::to_string(&serde_json::json!({ "in_process": report, "stack": stack }))?
        )?;
    } else {
        montecarlo::stack::print_comparison(&mut std::io::stdout().lock(), &report, &stack)?;
    }
    Ok(if stack.interrupted {
        se3_tools::run::EXIT_INTERRUPTED
    } else if stack.failed > 0 {
        se3_tools::run::EXIT_CHILD_DIED
    } else {
        0
    })
}
