//! The work of the stack's four processes per tick with no IPC: the cores of
//! se3-plant, se3-sensors, se3-estimator and se3-controller chained in one
//! process on the default scenario (config/stack.toml). A lockstep tick can
//! be no faster than this; `se3 sim` (plant and controller only, ideal state
//! feedback) does less work per tick. docs/latency.md compares the three.
//!
//! `cargo run --release -p se3-tools --example stack_cores [SIMULATED_SECONDS]`

use std::time::Instant;

use anyhow::{Context, Result};
use se3_estimator::core::{EstimatorCore, SensorsCore};
use se3_node::config::ResolvedConfig;
use se3_plant::core::{PlantCore, plant_params};
use se3_tools::cli::ScenarioArgs;
use se3_tools::run::resolve::{Overrides, resolve};

fn main() -> Result<()> {
    let seconds: f64 = match std::env::args().nth(1) {
        Some(a) => a.parse().context("SIMULATED_SECONDS must be a number")?,
        None => 30.0,
    };
    let args = ScenarioArgs {
        config: None,
        duration: None,
        no_integral: false,
        controller: None,
    };
    let resolved = resolve(&args, &Overrides::default())?;
    let cfg = ResolvedConfig {
        origin: "config/stack.toml".into(),
        table: resolved.table.clone(),
    };
    let time = resolved.run.validate()?;
    let initial = resolved.run.initial_state()?;
    let mut plant = PlantCore::new(plant_params(&cfg)?, initial, time, resolved.stack.failsafe)?;
    let mut sensors = SensorsCore::new(&resolved.sensors, resolved.run.seed, time)?;
    let mut estimator = EstimatorCore::new(&resolved.estimator, time)?;
    let mut controller = se3_controller::core::ControllerCore::from_config(&cfg, time)?;
    let ticks = time.ticks_in(seconds);
    let mut spent = [0u128; 4];
    let mut command = None;
    let start = Instant::now();
    for k in 0..ticks {
        let t0 = Instant::now();
        if k > 0 {
            plant.step(command.as_ref());
        }
        let mut truth = plant.truth();
        (truth.header.tick, truth.header.sample_time_ns) = (k, time.time_ns(k));
        let t1 = Instant::now();
        let measured = sensors.on_truth(&truth);
        let t2 = Instant::now();
        let mut estimate = None;
        if let Some((fix, mut imu)) = measured {
            if let Some(fix) = fix {
                estimator.on_pose(fix);
            }
            imu.header = truth.header;
            estimate = estimator.on_imu(&imu);
        }
        let t3 = Instant::now();
        if let Some(mut e) = estimate {
            e.header = truth.header;
            command = controller.on_estimate(&e).map(|mut c| {
                c.header.tick = k;
                c
            });
        }
        let t4 = Instant::now();
        for (s, (a, b)) in spent
            .iter_mut()
            .zip([(t0, t1), (t1, t2), (t2, t3), (t3, t4)])
        {
            *s += (b - a).as_nanos();
        }
    }
    let wall = start.elapsed().as_secs_f64();
    let us = |ns: u128| ns as f64 * 1e-3 / ticks as f64;
    println!(
        "{ticks} ticks ({seconds} s simulated) in {wall:.3} s: {:.0}x real time, {:.2} µs/tick \
         (plant {:.2}, sensors {:.2}, estimator {:.2}, controller {:.2})",
        seconds / wall,
        wall * 1e6 / ticks as f64,
        us(spent[0]),
        us(spent[1]),
        us(spent[2]),
        us(spent[3]),
    );
    Ok(())
}
