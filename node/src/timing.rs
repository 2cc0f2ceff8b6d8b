//! How a pipeline node (sensors, estimator, controller) waits for its input and
//! logs its timing for `se3 latency`, set up from its context.

use crate::config::ResolvedConfig;
use crate::context::{NodeContext, NodeError};
use crate::latency::{
    LatencyConfig, LatencyParams, PIPELINE_COLUMNS, TimingLog, WaitStrategy, WaitWindow,
    apply_latency_scheduling,
};

/// The `[latency]` table of a node's resolved file, validated.
pub fn latency_params(cfg: &ResolvedConfig) -> Result<LatencyParams, NodeError> {
    let c: LatencyConfig = cfg.section("latency")?;
    c.validate().map_err(|e| NodeError::Config(e.to_string()))
}

/// How a pipeline node (sensors, estimator, controller) waits for its input
/// and logs its timing for `se3 latency`: the shared set-up of every node loop.
#[derive(Debug)]
pub struct PipelineTiming {
    pub params: LatencyParams,
    pub log: TimingLog,
    /// `--busy-poll` forces [`WaitStrategy::Spin`]; otherwise `latency.wait`.
    pub strategy: WaitStrategy,
    pub window: WaitWindow,
}

impl PipelineTiming {
    /// Reads `[latency]`, applies its scheduling to this process (`process`
    /// names it in logs) and prepares the timing log.
    pub fn new(ctx: &NodeContext, process: &str) -> Result<Self, NodeError> {
        let params = latency_params(&ctx.config)?;
        let mut log = TimingLog::new(&params, process, PIPELINE_COLUMNS);
        let sched = apply_latency_scheduling(&params, process);
        let strategy = if ctx.busy_poll {
            WaitStrategy::Spin
        } else {
            params.input_wait(process)
        };
        log.set_info(format!("{process}: {sched}, wait {}", strategy.as_str()));
        let window = WaitWindow::new(&params, ctx.time.dt_ns);
        Ok(Self {
            params,
            log,
            strategy,
            window,
        })
    }
}
