//! `se3 record FILE.mcap`: attaches to a stack that is already running
//! (`se3 run`, or a driver flying on its own) and records its topics until
//! `--duration` has passed on the wall clock or Ctrl-C. Its subscribers are
//! polled (no listener: the publishers send it no wake-up) every 10 ms with
//! the largest queues the contract allows; what those queues lose shows up
//! as sequence gaps, counted per topic, and what the writer's queue drops is
//! counted too.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use iceoryx2::node::Node;
use iceoryx2::prelude::{Service, ipc};
use se3_core::msg::{
    ActuatorCommand, ImuSample, Message, MissionStatus, PoseFix, ProcessKind, StateEstimate,
    Status, TrajectoryUpload, VehicleTruth,
};
use se3_core::names;
use se3_core::topics::Topic;
use se3_node::ports::Inlet;
use se3_node::{channel, error, logging};

use super::writer::{
    DEFAULT_QUEUE, QueuePolicy, RecordOptions, Recording, RecordingReport, Sample, Tap,
    run_metadata,
};
use crate::topics::parse_topic;

/// `se3 record` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct RecordArgs {
    /// The MCAP file to write.
    pub file: PathBuf,
    /// Stack instance (default `default`).
    #[arg(long, value_name = "NAME", default_value = "default")]
    pub instance: String,
    /// iceoryx2 file prefix of the stack (default: iceoryx2's).
    #[arg(long, value_name = "PREFIX")]
    pub iceoryx_prefix: Option<String>,
    /// Topics to record (default: all): truth, imu, pose, estimate, command, status.
    #[arg(long, value_name = "TOPIC", value_delimiter = ',', num_args = 1..)]
    pub topics: Option<Vec<String>>,
    /// Stop after this many wall-clock seconds (default: until Ctrl-C or the stack stops).
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
    /// The scenario the stack flies, for the reference path and the tracking errors
    /// (default: the resolved file of the `se3 run` of this instance, if found).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Also serve the live view on this address.
    #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub foxglove: Option<String>,
    /// Print the report as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// The polled subscribers of a recorder, one per wanted topic.
pub struct Inlets<S: Service> {
    pub truth: Option<Inlet<S, VehicleTruth>>,
    pub imu: Option<Inlet<S, ImuSample>>,
    pub pose: Option<Inlet<S, PoseFix>>,
    pub estimate: Option<Inlet<S, StateEstimate>>,
    pub command: Option<Inlet<S, ActuatorCommand>>,
    pub status: Option<Inlet<S, Status>>,
    pub trajectory: Option<Inlet<S, TrajectoryUpload>>,
    pub mission: Option<Inlet<S, MissionStatus>>,
}

fn polled<S: Service, M: Message>(
    node: &Node<S>,
    instance: &str,
    want: bool,
) -> Result<Option<Inlet<S, M>>, error::ContractError> {
    if !want {
        return Ok(None);
    }
    let max = M::TOPIC.qos().max_buffer_size;
    Ok(Some(
        channel::open_channel::<S, M>(node, instance)?.polled_inlet(max)?,
    ))
}

impl<S: Service> Inlets<S> {
    pub fn open(
        node: &Node<S>,
        instance: &str,
        want: impl Fn(Topic) -> bool,
    ) -> Result<Self, error::ContractError> {
        Ok(Self {
            truth: polled(node, instance, want(Topic::Truth))?,
            imu: polled(node, instance, want(Topic::Imu))?,
            pose: polled(node, instance, want(Topic::Pose))?,
            estimate: polled(node, instance, want(Topic::Estimate))?,
            command: polled(node, instance, want(Topic::Command))?,
            status: polled(node, instance, want(Topic::Status))?,
            trajectory: polled(node, instance, want(Topic::Trajectory))?,
            mission: polled(node, instance, want(Topic::Mission))?,
        })
    }

    /// Hands everything queued to `tap`, in tick order of the loop (truth,
    /// pose, imu, estimate, command, status); returns how many messages.
    pub fn drain(&self, tap: &Tap) -> Result<u64, error::ContractError> {
        let mut n = 0;
        macro_rules! take_all {
            ($inlet:expr, $variant:ident) => {
                if let Some(i) = &$inlet {
                    while let Some(m) = i.take()? {
                        tap.offer(Sample::$variant(m));
                        n += 1;
                    }
                }
            };
        }
        take_all!(self.truth, Truth);
        take_all!(self.pose, Pose);
        take_all!(self.imu, Imu);
        take_all!(self.estimate, Estimate);
        take_all!(self.command, Command);
        take_all!(self.status, Status);
        take_all!(self.mission, Mission);
        if let Some(i) = &self.trajectory {
            while let Some(m) = i.take()? {
                tap.offer(Sample::Trajectory(Box::new(m)));
                n += 1;
            }
        }
        Ok(n)
    }

    /// Sequence gaps per topic.
    pub fn lost(&self) -> Vec<(Topic, u64)> {
        let mut v = Vec::new();
        macro_rules! lost {
            ($inlet:expr, $t:expr) => {
                if let Some(i) = &$inlet {
                    v.push(($t, i.counters().lost));
                }
            };
        }
        lost!(self.truth, Topic::Truth);
        lost!(self.imu, Topic::Imu);
        lost!(self.pose, Topic::Pose);
        lost!(self.estimate, Topic::Estimate);
        lost!(self.command, Topic::Command);
        lost!(self.status, Topic::Status);
        lost!(self.trajectory, Topic::Trajectory);
        lost!(self.mission, Topic::Mission);
        v
    }
}

/// The resolved file of the newest `se3 run` of `instance` on this machine, if any.
pub fn find_resolved_config(instance: &str) -> Option<PathBuf> {
    let prefix = format!("se3-run-{instance}-");
    std::fs::read_dir(std::env::temp_dir())
        .ok()?
        .flatten()
        .filter(|e| {
            let name = e.file_name();
            let name = name.to_string_lossy();
            name.starts_with(&prefix) && name.ends_with(".toml")
        })
        .max_by_key(|e| e.metadata().and_then(|m| m.modified()).ok())
        .map(|e| e.path())
}

/// The scenario of a resolved file (its `[run]` and `[latency]` are the launcher's).
pub fn scenario_of_resolved(text: &str, origin: &str) -> Result<crate::scenario::Scenario> {
    let mut table: toml::Table =
        toml::from_str(text).with_context(|| format!("invalid config {origin}"))?;
    table.remove("run");
    table.remove("latency");
    let text = toml::to_string(&table)?;
    Ok(crate::scenario::Scenario::from_toml(&text, origin)?)
}

fn read_scenario(path: &Path) -> Result<(String, Option<crate::scenario::Scenario>)> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read config file {}", path.display()))?;
    let scenario = scenario_of_resolved(&text, &path.display().to_string())?;
    Ok((text, Some(scenario)))
}

/// What [`attach`] records and where.
struct Attach<'a> {
    instance: &'a str,
    iceoryx_prefix: Option<&'a str>,
    file: Option<PathBuf>,
    foxglove: Option<String>,
    topics: Option<Vec<Topic>>,
    config: Option<&'a Path>,
    duration: Option<f64>,
    source: &'static str,
}

/// Records until `shutdown`, the duration, or the stack stopped (nothing
/// arrived for 2 s after something had).
pub fn run(args: &RecordArgs, shutdown: &AtomicBool) -> Result<RecordingReport> {
    let topics = match &args.topics {
        Some(v) => Some(
            v.iter()
                .map(|s| parse_topic(s))
                .collect::<Result<Vec<_>>>()?,
        ),
        None => None,
    };
    if let Some(t) = &topics
        && t.contains(&Topic::Control)
    {
        anyhow::bail!("the control topic is the launcher's own and is not recorded");
    }
    attach(
        &Attach {
            instance: &args.instance,
            iceoryx_prefix: args.iceoryx_prefix.as_deref(),
            file: Some(args.file.clone()),
            foxglove: args.foxglove.clone(),
            topics,
            config: args.config.as_deref(),
            duration: args.duration,
            source: "se3 record",
        },
        shutdown,
    )
}

/// `se3 view`: the live view of a running stack, without a file.
pub fn view(
    target: &crate::topics::Target,
    foxglove: &str,
    config: Option<&Path>,
    duration: Option<f64>,
    shutdown: &AtomicBool,
) -> Result<RecordingReport> {
    attach(
        &Attach {
            instance: &target.instance,
            iceoryx_prefix: target.iceoryx_prefix.as_deref(),
            file: None,
            foxglove: Some(foxglove.to_string()),
            topics: None,
            config,
            duration,
            source: "se3 view",
        },
        shutdown,
    )
}

fn attach(a: &Attach<'_>, shutdown: &AtomicBool) -> Result<RecordingReport> {
    logging::quiet_iceoryx_logs();
    if let Some(d) = a.duration {
        anyhow::ensure!(
            d.is_finite() && d > 0.0,
            "--duration must be a positive number of seconds, got {d}"
        );
    }
    names::validate_instance(a.instance)?;
    let (scenario_text, scenario) = match a.config {
        Some(p) => read_scenario(p)?,
        None => match find_resolved_config(a.instance) {
            Some(p) => match read_scenario(&p) {
                Ok(s) => {
                    tracing::info!("scenario from {}", p.display());
                    s
                }
                Err(e) => {
                    tracing::warn!("{e:#}: recording without the reference");
                    (String::new(), None)
                }
            },
            None => (String::new(), None),
        },
    };
    let iox = channel::iceoryx_config(a.iceoryx_prefix)?;
    let node = channel::create_node::<ipc::Service>(&iox, a.instance, ProcessKind::Other)
        .context("cannot attach to the stack")?;
    let topics = a.topics.clone();
    let opts = RecordOptions {
        file: a.file.clone(),
        foxglove: a.foxglove.clone(),
        queue: DEFAULT_QUEUE,
        policy: QueuePolicy::Drop,
        scenario,
        metadata: run_metadata(&scenario_text, a.instance, "attached", a.source),
        topics: topics.clone(),
    };
    let want = |t: Topic| topics.as_ref().is_none_or(|v| v.contains(&t));
    let inlets = Inlets::<ipc::Service>::open(&node, a.instance, want)?;
    let recording = Recording::start(opts)?;
    let tap = recording.tap();
    let started = Instant::now();
    let mut last_data = Instant::now();
    let mut seen_any = false;
    eprintln!(
        "{}: instance {:?}{}{} (Ctrl-C to stop)",
        a.source,
        a.instance,
        a.file
            .as_ref()
            .map_or(String::new(), |f| format!(", recording to {}", f.display())),
        recording
            .port()
            .map_or(String::new(), |p| format!(", live view on port {p}")),
    );
    loop {
        if inlets.drain(&tap)? > 0 {
            last_data = Instant::now();
            seen_any = true;
        }
        if shutdown.load(Ordering::Relaxed) {
            break;
        }
        if a.duration
            .is_some_and(|d| started.elapsed().as_secs_f64() >= d)
        {
            break;
        }
        if seen_any && last_data.elapsed() > Duration::from_secs(2) {
            tracing::info!("nothing received for 2 s: the stack stopped");
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    inlets.drain(&tap)?;
    drop(tap);
    Ok(recording.finish(&inlets.lost()))
}
