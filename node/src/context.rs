//! What a node starts from: its command-line options, the resolved
//! configuration, its [`NodeContext`], and why it stopped ([`NodeError`], exit codes).

use std::time::Duration;

use iceoryx2::prelude::*;
use se3_core::msg::{self, ProcessKind};
use se3_core::names::NameError;

use crate::channel::iceoryx_config;
use crate::config::{ConfigError, ResolvedConfig, RunSection, StackConfig, StackParams, invalid};
use crate::error::ContractError;

/// Exit codes of the node binaries (the launcher reports them).
pub mod exit_code {
    /// Stopped by a signal, clean shutdown.
    pub const OK: u8 = 0;
    /// A runtime failure (iceoryx2 port error, ...).
    pub const RUNTIME: u8 = 1;
    /// The configuration was refused.
    pub const CONFIG: u8 = 2;
    /// The contract refused the connection (second command publisher, other build).
    pub const CONTRACT: u8 = 3;
}

/// Why a node stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum NodeError {
    #[error("configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Contract(#[from] ContractError),
    #[error("{0}")]
    Runtime(String),
}

impl From<ConfigError> for NodeError {
    fn from(e: ConfigError) -> Self {
        NodeError::Config(e.to_string())
    }
}

impl NodeError {
    pub fn exit_code(&self) -> u8 {
        match self {
            NodeError::Config(_) => exit_code::CONFIG,
            NodeError::Contract(
                ContractError::PublisherLimit { .. }
                | ContractError::SubscriberLimit { .. }
                | ContractError::Incompatible { .. }
                | ContractError::Name(NameError::BadInstance(_)),
            ) => exit_code::CONTRACT,
            NodeError::Contract(_) | NodeError::Runtime(_) => exit_code::RUNTIME,
        }
    }
}

/// The options every node binary takes on its command line.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NodeOptions {
    /// The resolved scenario file (absent: every section at its default).
    pub config: Option<std::path::PathBuf>,
    /// Overrides `stack.instance`.
    pub instance: Option<String>,
    /// Overrides `stack.iceoryx_prefix`.
    pub iceoryx_prefix: Option<String>,
    /// `--lockstep` (else realtime).
    pub lockstep: bool,
    /// `--busy-poll`: in realtime, poll the inputs (yielding the CPU between polls) instead of sleeping.
    pub busy_poll: bool,
    /// Plant: wait for a `Start` on the control topic before tick 0.
    pub wait_for_start: bool,
    /// Run on this CPU only (`--cpu`, set by the launcher per `stack.cpu_pinning`).
    pub cpu: Option<usize>,
}

/// Everything a node needs besides its own library's sections.
#[derive(Clone, Debug)]
pub struct NodeContext {
    pub kind: ProcessKind,
    pub config: ResolvedConfig,
    pub stack: StackParams,
    pub run: RunSection,
    pub time: se3_core::time::TimeBase,
    pub clock: msg::ClockMode,
    pub busy_poll: bool,
    pub wait_for_start: bool,
    pub iceoryx: Config,
    /// Test-only fault injection for this process (`[faults]`; empty normally).
    pub faults: crate::faults::FaultPlan,
}

impl NodeContext {
    /// Reads the config file and applies the command-line overrides (and
    /// `--cpu`: pins the calling thread, a warning if refused).
    pub fn new(kind: ProcessKind, opts: &NodeOptions) -> Result<Self, ConfigError> {
        if let Some(cpu) = opts.cpu
            && !crate::os::pin_to_cpu(cpu)
        {
            tracing::warn!(cpu, "cannot pin to the CPU; running unpinned");
        }
        let config = match &opts.config {
            Some(path) => ResolvedConfig::load(path)?,
            None => ResolvedConfig {
                origin: "(defaults)".to_string(),
                table: toml::Table::new(),
            },
        };
        let mut stack_cfg: StackConfig = config.section("stack")?;
        if let Some(i) = &opts.instance {
            stack_cfg.instance = i.clone();
        }
        if let Some(p) = &opts.iceoryx_prefix {
            stack_cfg.iceoryx_prefix = p.clone();
        }
        let stack = stack_cfg.validate()?;
        let run: RunSection = config.section("run")?;
        let time = run.validate()?;
        // Test-only: `[faults]` makes this process's outlets corrupt messages.
        let faults = crate::faults::plan_from_config(&config, kind, time.dt_ns)?;
        let iceoryx = iceoryx_config(stack.iceoryx_prefix.as_deref())
            .map_err(|e| invalid("stack.iceoryx_prefix", e.to_string()))?;
        Ok(Self {
            kind,
            config,
            stack,
            run,
            time,
            clock: if opts.lockstep {
                msg::ClockMode::Lockstep
            } else {
                msg::ClockMode::Realtime
            },
            busy_poll: opts.busy_poll,
            wait_for_start: opts.wait_for_start,
            iceoryx,
            faults,
        })
    }

    /// The last tick of the run (`duration_s / dt`, rounded as `se3 sim`).
    pub fn last_tick(&self) -> u64 {
        self.time.ticks_in(self.run.duration_s)
    }

    /// How long an input may be silent before its peer is reported: the
    /// configured deadline in realtime, the lockstep timeout in lockstep.
    pub fn input_deadline(&self) -> Duration {
        match self.clock {
            msg::ClockMode::Realtime => self.stack.peer_deadline,
            msg::ClockMode::Lockstep => self.stack.lockstep_timeout,
        }
    }

    pub fn instance(&self) -> &str {
        &self.stack.instance
    }
}
