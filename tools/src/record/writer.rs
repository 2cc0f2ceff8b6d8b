//! The recorder itself: options, the [`Tap`] the launcher feeds, the writer thread that
//! encodes, compresses and writes (MCAP and/or the live view), its report and the run metadata.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{self, Receiver, SyncSender, TrySendError};
use std::thread::JoinHandle;

use anyhow::{Context as _, Result};
use foxglove::{Context, McapCompression, McapWriteOptions, WebSocketServer};
use se3_core::msg::{
    ActuatorCommand, ImuSample, MissionStatus, PoseFix, StateEstimate, Status, TrajectoryUpload,
    VehicleTruth,
};
use se3_core::topics::Topic;
use serde::Serialize;

use super::channels::{Channels, topics};
use super::viz;
use crate::scenario::Scenario;

/// The MCAP metadata record with the run's description.
pub const METADATA_RUN: &str = "se3.run";
/// The MCAP metadata record with the recorder's counters (written at the end).
pub const METADATA_RECORDER: &str = "se3.recorder";

/// Default queue between the launcher and the writer thread, messages (≈ 13 MB).
pub const DEFAULT_QUEUE: usize = 65_536;

/// The recorded topics (every stream of the contract; `control` is the launcher's own).
pub const RECORDED: [Topic; 8] = [
    Topic::Truth,
    Topic::Imu,
    Topic::Pose,
    Topic::Estimate,
    Topic::Command,
    Topic::Status,
    Topic::Trajectory,
    Topic::Mission,
];

/// The MCAP channel of a topic.
pub fn channel_of(topic: Topic) -> Option<&'static str> {
    match topic {
        Topic::Truth => Some(topics::TRUTH),
        Topic::Imu => Some(topics::IMU),
        Topic::Pose => Some(topics::POSE),
        Topic::Estimate => Some(topics::ESTIMATE),
        Topic::Command => Some(topics::COMMAND),
        Topic::Status => Some(topics::STATUS),
        Topic::Trajectory => Some(topics::TRAJECTORY),
        Topic::Mission => Some(topics::MISSION),
        Topic::Control | Topic::Operator => None,
    }
}

/// One message taken from the stack.
#[derive(Clone, Debug)]
pub enum Sample {
    Truth(VehicleTruth),
    Imu(ImuSample),
    Pose(PoseFix),
    Estimate(StateEstimate),
    Command(ActuatorCommand),
    Status(Status),
    /// Boxed: an upload is about 10 kB, every other message a few hundred bytes.
    Trajectory(Box<TrajectoryUpload>),
    Mission(MissionStatus),
}

impl Sample {
    pub fn topic(&self) -> Topic {
        match self {
            Sample::Truth(_) => Topic::Truth,
            Sample::Imu(_) => Topic::Imu,
            Sample::Pose(_) => Topic::Pose,
            Sample::Estimate(_) => Topic::Estimate,
            Sample::Command(_) => Topic::Command,
            Sample::Status(_) => Topic::Status,
            Sample::Trajectory(_) => Topic::Trajectory,
            Sample::Mission(_) => Topic::Mission,
        }
    }

    pub fn header(&self) -> &se3_core::msg::Header {
        match self {
            Sample::Truth(m) => &m.header,
            Sample::Imu(m) => &m.header,
            Sample::Pose(m) => &m.header,
            Sample::Estimate(m) => &m.header,
            Sample::Command(m) => &m.header,
            Sample::Status(m) => &m.header,
            Sample::Trajectory(m) => &m.header,
            Sample::Mission(m) => &m.header,
        }
    }
}

fn slot(topic: Topic) -> usize {
    topic as usize
}

/// What happens when the writer falls behind and its queue is full.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum QueuePolicy {
    /// Drop the message and count it (realtime: never hold anything up).
    Drop,
    /// The caller waits until the writer has room (lockstep: the launcher paces the plant).
    Wait,
}

/// Counters shared by the [`Tap`] and the writer, per topic.
#[derive(Debug, Default)]
pub struct Counters {
    offered: [AtomicU64; SLOTS],
    dropped: [AtomicU64; SLOTS],
    written: [AtomicU64; SLOTS],
}

/// One counter per topic.
const SLOTS: usize = Topic::ALL.len() + 1;

impl Counters {
    fn get(a: &[AtomicU64; SLOTS], t: Topic) -> u64 {
        a[slot(t)].load(Ordering::Relaxed)
    }
    pub fn offered(&self, t: Topic) -> u64 {
        Self::get(&self.offered, t)
    }
    pub fn dropped(&self, t: Topic) -> u64 {
        Self::get(&self.dropped, t)
    }
    pub fn written(&self, t: Topic) -> u64 {
        Self::get(&self.written, t)
    }
}

/// The launcher's end of the queue: [`Tap::offer`] never blocks with [`QueuePolicy::Drop`].
#[derive(Clone, Debug)]
pub struct Tap {
    tx: SyncSender<Sample>,
    policy: QueuePolicy,
    counters: Arc<Counters>,
}

impl Tap {
    /// Hands a message to the writer (or drops and counts it).
    pub fn offer(&self, s: Sample) {
        let t = s.topic();
        self.counters.offered[slot(t)].fetch_add(1, Ordering::Relaxed);
        let sent = match self.policy {
            QueuePolicy::Drop => match self.tx.try_send(s) {
                Ok(()) => true,
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => false,
            },
            QueuePolicy::Wait => self.tx.send(s).is_ok(),
        };
        if !sent {
            self.counters.dropped[slot(t)].fetch_add(1, Ordering::Relaxed);
        }
    }

    pub fn counters(&self) -> &Counters {
        &self.counters
    }
}

/// The recording options of `se3 run`.
#[derive(Clone, Debug, clap::Args)]
pub struct RunRecordArgs {
    /// Record every topic to this MCAP file (protobuf schemas, visualisation
    /// channels, the resolved scenario as metadata; docs/recording.md).
    #[arg(long, value_name = "FILE.mcap")]
    pub record: Option<PathBuf>,
    /// Serve the live view over the Foxglove WebSocket protocol (default address
    /// 127.0.0.1:8765, loopback only; port 0 picks a free one).
    #[arg(long, value_name = "ADDR:PORT", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub foxglove: Option<String>,
    /// Messages the recording's queue holds before it drops (realtime) or the
    /// launcher waits for the writer (lockstep).
    #[arg(long, value_name = "N", default_value_t = DEFAULT_QUEUE, hide = true)]
    pub record_queue: usize,
}

impl Default for RunRecordArgs {
    fn default() -> Self {
        Self {
            record: None,
            foxglove: None,
            record_queue: DEFAULT_QUEUE,
        }
    }
}

/// What to record and where.
#[derive(Clone, Debug)]
pub struct RecordOptions {
    /// The MCAP file (created; an existing file is replaced).
    pub file: Option<PathBuf>,
    /// Serve the live view on this `host:port` (port 0: any free port).
    pub foxglove: Option<String>,
    /// Queue length between the launcher and the writer, messages.
    pub queue: usize,
    pub policy: QueuePolicy,
    /// The scenario (for the reference path and the tracking errors); `None`: no reference.
    pub scenario: Option<Scenario>,
    /// The `se3.run` metadata record (scenario, versions, machine, ...).
    pub metadata: BTreeMap<String, String>,
    /// Record only these topics (`None`: all).
    pub topics: Option<Vec<Topic>>,
}

impl RecordOptions {
    pub fn wants(&self, t: Topic) -> bool {
        self.topics.as_ref().is_none_or(|v| v.contains(&t))
    }
}

/// Per-topic figures of a finished recording.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TopicReport {
    /// Messages taken from the stack.
    pub offered: u64,
    /// Messages written (to the file and/or the live view).
    pub written: u64,
    /// Messages dropped because the writer's queue was full.
    pub dropped: u64,
    /// Messages the recorder's own iceoryx2 queue lost (sequence gaps), if known.
    pub lost: u64,
}

/// A finished recording.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RecordingReport {
    pub file: Option<String>,
    pub bytes: u64,
    /// Simulated time covered (first to last truth/imu sample), s.
    pub sim_span_s: f64,
    pub bytes_per_sim_second: Option<f64>,
    /// Messages dropped over every topic (queue full).
    pub dropped: u64,
    /// The live view's port, if it served one.
    pub foxglove_port: Option<u16>,
    pub topics: BTreeMap<String, TopicReport>,
    /// A writer error, if the writer stopped early.
    pub error: Option<String>,
}

/// A running recording: the writer thread and its queue.
pub struct Recording {
    tap: Tap,
    thread: Option<JoinHandle<Result<WriterDone>>>,
    ws: Option<foxglove::WebSocketServerHandle>,
    file: Option<PathBuf>,
    port: Option<u16>,
}

struct WriterDone {
    sim_span_s: f64,
}

/// The Unix time minus `CLOCK_MONOTONIC`, ns.
fn unix_minus_monotonic_ns() -> i128 {
    let unix = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as i128);
    unix - i128::from(se3_core::time::monotonic_ns())
}

/// The machine, for the metadata: kernel, CPU model and count.
pub fn machine_description() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".to_string());
    let kernel = std::fs::read_to_string("/proc/sys/kernel/osrelease")
        .map_or_else(|_| "unknown kernel".to_string(), |s| s.trim().to_string());
    let n = std::thread::available_parallelism().map_or(0, |n| n.get());
    format!(
        "{} {}, kernel {kernel}, {n} x {cpu}",
        std::env::consts::OS,
        std::env::consts::ARCH
    )
}

/// The `se3.run` metadata every recording carries.
pub fn run_metadata(
    scenario_toml: &str,
    instance: &str,
    clock: &str,
    source: &str,
) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("scenario".to_string(), scenario_toml.to_string()),
        (
            "contract_version".to_string(),
            se3_core::msg::CONTRACT_VERSION.to_string(),
        ),
        (
            "program_version".to_string(),
            format!("se3 {}", env!("CARGO_PKG_VERSION")),
        ),
        ("machine".to_string(), machine_description()),
        ("instance".to_string(), instance.to_string()),
        ("clock".to_string(), clock.to_string()),
        ("source".to_string(), source.to_string()),
    ])
}

impl Recording {
    /// Creates the file and/or starts the live view, and the writer thread.
    pub fn start(opts: RecordOptions) -> Result<Self> {
        let ctx = Context::new();
        let channels = Channels::new(&ctx);
        let mcap = match &opts.file {
            Some(path) => {
                let file = std::fs::File::create(path)
                    .with_context(|| format!("cannot create the recording {}", path.display()))?;
                let options = McapWriteOptions::new()
                    .compression(Some(McapCompression::Zstd))
                    .chunk_size(Some(1 << 20))
                    // Compress in the writer thread itself (no zstd worker threads).
                    .compression_threads(0);
                let handle = ctx
                    .mcap_writer_with_options(options)
                    .create(BufWriter::new(file))
                    .with_context(|| format!("cannot start the recording {}", path.display()))?;
                handle
                    .write_metadata(METADATA_RUN, opts.metadata.clone())
                    .context("cannot write the recording's metadata")?;
                Some(handle)
            }
            None => None,
        };
        let (ws, port) = match &opts.foxglove {
            Some(addr) => {
                let (host, port) = parse_host_port(addr)?;
                let handle = WebSocketServer::new()
                    .name("se3")
                    .context(&ctx)
                    .bind(host.clone(), port)
                    .start_blocking()
                    .with_context(|| format!("cannot serve the live view on {addr}"))?;
                let port = handle.port();
                tracing::info!(
                    "live view: ws://{host}:{port} (Foxglove: open a connection to this address; layout docs/foxglove-layout.json)"
                );
                (Some(handle), Some(port))
            }
            None => (None, None),
        };
        let counters = Arc::new(Counters::default());
        let (tx, rx) = mpsc::sync_channel(opts.queue.max(1));
        let tap = Tap {
            tx,
            policy: opts.policy,
            counters: counters.clone(),
        };
        let file = opts.file.clone();
        let thread = std::thread::Builder::new()
            .name("se3-record".to_string())
            .spawn(move || writer_loop(rx, channels, mcap, opts, counters))
            .context("cannot start the recording thread")?;
        Ok(Self {
            tap,
            thread: Some(thread),
            ws,
            file,
            port,
        })
    }

    /// A handle for the launcher's inlets.
    pub fn tap(&self) -> Tap {
        self.tap.clone()
    }

    /// The live view's port.
    pub fn port(&self) -> Option<u16> {
        self.port
    }

    /// Closes the queue, waits for the writer to flush and close the file.
    /// `lost` are the recorder's own inlet losses per topic.
    pub fn finish(mut self, lost: &[(Topic, u64)]) -> RecordingReport {
        let counters = self.tap.counters.clone();
        // Closing our sender ends the writer once every clone of the tap is gone.
        drop(std::mem::replace(
            &mut self.tap,
            Tap {
                tx: mpsc::sync_channel(1).0,
                policy: QueuePolicy::Drop,
                counters: counters.clone(),
            },
        ));
        let done = self.thread.take().map(|t| {
            t.join()
                .unwrap_or_else(|_| Err(anyhow::anyhow!("the recording thread panicked")))
        });
        if let Some(ws) = self.ws.take() {
            drop(ws.stop());
        }
        let mut report = RecordingReport {
            file: self.file.as_ref().map(|p| p.display().to_string()),
            foxglove_port: self.port,
            ..Default::default()
        };
        match done {
            Some(Ok(d)) => report.sim_span_s = d.sim_span_s,
            Some(Err(e)) => report.error = Some(format!("{e:#}")),
            None => {}
        }
        if let Some(p) = &self.file {
            report.bytes = std::fs::metadata(p).map_or(0, |m| m.len());
            if report.sim_span_s > 0.0 {
                report.bytes_per_sim_second = Some(report.bytes as f64 / report.sim_span_s);
            }
        }
        for t in RECORDED {
            let r = TopicReport {
                offered: counters.offered(t),
                written: counters.written(t),
                dropped: counters.dropped(t),
                lost: lost.iter().find(|(k, _)| *k == t).map_or(0, |(_, n)| *n),
            };
            report.dropped += r.dropped;
            report.topics.insert(t.name().to_string(), r);
        }
        report
    }
}

/// `host:port` (`[::1]:port` for IPv6); the host alone means port 8765.
pub fn parse_host_port(s: &str) -> Result<(String, u16)> {
    let (host, port) = match s.rsplit_once(':') {
        Some((h, p)) if !h.is_empty() && !p.contains(']') => (
            h.trim_start_matches('[').trim_end_matches(']').to_string(),
            p.parse::<u16>()
                .with_context(|| format!("--foxglove {s:?}: the port must be 0..=65535"))?,
        ),
        _ => (s.to_string(), 8765),
    };
    anyhow::ensure!(!host.is_empty(), "--foxglove {s:?}: no host");
    Ok((host, port))
}

fn writer_loop(
    rx: Receiver<Sample>,
    ch: Channels,
    mcap: Option<foxglove::McapWriterHandle<BufWriter<std::fs::File>>>,
    opts: RecordOptions,
    counters: Arc<Counters>,
) -> Result<WriterDone> {
    let offset = unix_minus_monotonic_ns();
    let mut viz = viz::Viz::new(opts.scenario.as_ref());
    let mut epoch: Option<u64> = None;
    let (mut first, mut last) = (u64::MAX, 0u64);
    while let Ok(s) = rx.recv() {
        let h = *s.header();
        let epoch = *epoch.get_or_insert_with(|| {
            let at = offset + i128::from(h.publish_time_ns) - i128::from(h.sample_time_ns);
            at.clamp(0, i128::from(u64::MAX)) as u64
        });
        let log_time = epoch.saturating_add(h.sample_time_ns);
        if matches!(s, Sample::Truth(_) | Sample::Imu(_)) {
            first = first.min(h.sample_time_ns);
            last = last.max(h.sample_time_ns);
        }
        match &s {
            Sample::Truth(m) => {
                ch.truth.log_with_time(&m.into(), log_time);
                viz.on_truth(m, log_time, &ch);
            }
            Sample::Imu(m) => ch.imu.log_with_time(&m.into(), log_time),
            Sample::Pose(m) => ch.pose.log_with_time(&m.into(), log_time),
            Sample::Estimate(m) => {
                ch.estimate.log_with_time(&m.into(), log_time);
                viz.on_estimate(m, log_time, &ch);
            }
            Sample::Command(m) => {
                ch.command.log_with_time(&m.into(), log_time);
                viz.on_command(m, log_time, &ch);
            }
            Sample::Status(m) => ch.status.log_with_time(&m.into(), log_time),
            Sample::Trajectory(m) => ch.trajectory.log_with_time(&m.as_ref().into(), log_time),
            Sample::Mission(m) => ch.mission.log_with_time(&m.into(), log_time),
        }
        counters.written[slot(s.topic())].fetch_add(1, Ordering::Relaxed);
    }
    if let Some(handle) = mcap {
        let mut meta = BTreeMap::new();
        for t in RECORDED {
            let name = t.name();
            meta.insert(format!("{name}.written"), counters.written(t).to_string());
            meta.insert(format!("{name}.dropped"), counters.dropped(t).to_string());
        }
        handle
            .write_metadata(METADATA_RECORDER, meta)
            .context("cannot write the recorder's metadata")?;
        handle.close().context("cannot close the recording")?;
    }
    let sim_span_s = if last >= first && first != u64::MAX {
        (last - first) as f64 * 1e-9
    } else {
        0.0
    };
    Ok(WriterDone { sim_span_s })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_stream_of_the_contract_is_recorded_and_has_a_channel() {
        let streams: Vec<Topic> = Topic::ALL
            .into_iter()
            .filter(|t| *t != Topic::Control)
            .collect();
        assert_eq!(RECORDED.to_vec(), streams);
        for t in RECORDED {
            assert!(channel_of(t).is_some(), "{t:?} has no channel");
        }
        assert_eq!(channel_of(Topic::Control), None);
    }

    #[test]
    fn host_and_port_are_parsed_with_a_default_port() {
        assert_eq!(
            parse_host_port("127.0.0.1:9000").expect("parses"),
            ("127.0.0.1".to_string(), 9000)
        );
        assert_eq!(
            parse_host_port("localhost").expect("parses"),
            ("localhost".to_string(), 8765)
        );
        assert_eq!(
            parse_host_port("[::1]:0").expect("parses"),
            ("::1".to_string(), 0)
        );
        assert!(parse_host_port("127.0.0.1:99999").is_err());
    }

    #[test]
    fn the_foxglove_layout_names_only_channels_the_recording_has() {
        let layout: serde_json::Value =
            serde_json::from_str(include_str!("../../../docs/foxglove-layout.json"))
                .expect("docs/foxglove-layout.json is JSON");
        let known = [
            topics::TRUTH,
            topics::IMU,
            topics::POSE,
            topics::ESTIMATE,
            topics::COMMAND,
            topics::STATUS,
            topics::TRACKING,
            topics::TF,
            topics::POSE_TRUTH,
            topics::POSE_ESTIMATE,
            topics::SCENE,
        ];
        let mut seen = 0;
        for (id, panel) in layout["configById"].as_object().expect("panels") {
            for p in panel["paths"].as_array().into_iter().flatten() {
                let path = p["value"].as_str().expect("a message path");
                let topic = path.split('.').next().expect("a topic");
                assert!(known.contains(&topic), "{id}: {path}");
                seen += 1;
            }
            for topic in panel["topics"]
                .as_object()
                .into_iter()
                .flat_map(|m| m.keys())
            {
                assert!(known.contains(&topic.as_str()), "{id}: {topic}");
                seen += 1;
            }
        }
        assert!(seen >= 8, "the layout plots {seen} series");
    }

    #[test]
    fn a_full_queue_drops_and_counts_instead_of_blocking() {
        let (tx, rx) = mpsc::sync_channel(2);
        let tap = Tap {
            tx,
            policy: QueuePolicy::Drop,
            counters: Arc::new(Counters::default()),
        };
        for _ in 0..5 {
            tap.offer(Sample::Imu(ImuSample::default()));
        }
        assert_eq!(tap.counters().offered(Topic::Imu), 5);
        assert_eq!(tap.counters().dropped(Topic::Imu), 3);
        assert_eq!(rx.try_iter().count(), 2);
    }
}
