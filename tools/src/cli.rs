//! Command-line glue shared by the subcommands: loading the scenario with
//! overrides, printing summaries, writing CSV.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use crate::metrics::{CSV_HEADER, TickRecord};
use crate::scenario::Scenario;

/// Which control law flies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum ControllerChoice {
    /// Lefeber, van den Eijnden, Nijmeijer: errors in the reference's body frame, integral action.
    Lefeber,
    /// Lee, Leok, McClamroch (2010): errors in the inertial frame (baseline).
    Lee,
}

/// Options every closed-loop subcommand takes.
#[derive(Clone, Debug, Args)]
pub struct ScenarioArgs {
    /// Scenario file (TOML). Without it: the paper's scenario.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Simulated duration in seconds (default: sim.duration_s, 30).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// Switch integral action off (K_P = K_p = 0, no P_e, p_e dynamics).
    #[arg(long)]
    pub no_integral: bool,
    /// Control law (default: controller.kind of the scenario, lefeber).
    #[arg(long, value_enum)]
    pub controller: Option<ControllerChoice>,
}

impl ScenarioArgs {
    /// The scenario file (or the built-in default) with the command-line overrides applied.
    pub fn load(&self, default_toml: &str) -> Result<Scenario> {
        let mut s = match &self.config {
            Some(path) => Scenario::load(path)?,
            None => Scenario::from_toml(default_toml, "(built-in default)")?,
        };
        self.apply(&mut s)?;
        Ok(s)
    }

    /// Applies the overrides to a loaded scenario.
    pub fn apply(&self, s: &mut Scenario) -> Result<()> {
        if let Some(d) = self.duration {
            anyhow::ensure!(
                d.is_finite() && d > 0.0,
                "--duration must be a positive number of seconds, got {d}"
            );
            s.sim.duration_s = d;
        }
        if self.no_integral {
            s.controller.integral = false;
        }
        if let Some(c) = self.controller {
            s.controller.kind = match c {
                ControllerChoice::Lefeber => se3_controller::config::ControllerKind::Lefeber,
                ControllerChoice::Lee => se3_controller::config::ControllerKind::Lee,
            };
        }
        Ok(())
    }
}

/// Writes the tick records as CSV (header row first).
pub fn write_csv(path: &Path, records: &[TickRecord]) -> Result<()> {
    let file = std::fs::File::create(path)
        .with_context(|| format!("cannot create CSV file {}", path.display()))?;
    let mut w = std::io::BufWriter::new(file);
    writeln!(w, "{CSV_HEADER}")?;
    for r in records {
        writeln!(w, "{}", r.csv_line())?;
    }
    w.flush()
        .with_context(|| format!("cannot write CSV file {}", path.display()))?;
    Ok(())
}

/// `println!` that returns the write's error instead of panicking (a closed pipe:
/// `se3 echo imu | head -3`); the caller's `?` passes it on, and `se3` ends
/// quietly when its reader has gone (see [`is_broken_pipe`]).
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

/// Whether an error comes from writing to a pipe whose reader has gone.
pub fn is_broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// Prints a serialisable summary as `key: value` lines, one per field.
pub fn print_human(title: &str, value: &impl serde::Serialize) -> Result<()> {
    crate::outln!("{title}")?;
    if let serde_json::Value::Object(map) = serde_json::to_value(value)? {
        for (k, v) in map {
            match v {
                serde_json::Value::Number(n) => match n.as_f64() {
                    Some(x) if n.is_f64() => crate::outln!("  {k:<28} {x:.6}")?,
                    _ => crate::outln!("  {k:<28} {n}")?,
                },
                serde_json::Value::Null => crate::outln!("  {k:<28} -")?,
                other => crate::outln!("  {k:<28} {other}")?,
            }
        }
    }
    Ok(())
}

/// Replaces this process with `se3-bridge ARGS` (next to `se3`); returns only the
/// reason it could not.
pub fn exec_bridge(args: &[std::ffi::OsString]) -> anyhow::Error {
    use std::os::unix::process::CommandExt;
    let dir = match crate::run::children::own_bin_dir() {
        Ok(d) => d,
        Err(e) => return e,
    };
    crate::run::children::build_if_run_by_cargo(&dir);
    let exe = dir.join(se3_core::msg::ProcessKind::Bridge.executable());
    if !exe.is_file() {
        return anyhow::anyhow!(
            "cannot find {} next to se3: build the whole workspace (`cargo build --release`)",
            exe.display()
        );
    }
    let e = std::process::Command::new(&exe).args(args).exec();
    anyhow::Error::new(e).context(format!("cannot run {}", exe.display()))
}
