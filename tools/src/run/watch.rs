//! What the launcher watches while a run goes on: every child's heartbeat, who is
//! connected to every stream, and the run's own iceoryx2 domain to remove at the end.

use iceoryx2::prelude::ipc;
use se3_core::msg::{ProcessKind, RunControl};
use se3_core::time::monotonic_ns;
use se3_node::{channel, error, shm};

use super::recorder::Recorder;

/// Removes the `global_mgmt` file of the iceoryx2 domain `stack.iceoryx_prefix`
/// (`None`: iceoryx2's shared default, never touched) when dropped, if no node
/// of the domain is left ([`shm::remove_domain_if_unused`]).
pub struct DomainCleanup(pub Option<String>);

impl Drop for DomainCleanup {
    fn drop(&mut self) {
        if let Some(prefix) = &self.0
            && shm::remove_domain_if_unused(prefix)
        {
            tracing::debug!("removed the iceoryx2 domain {prefix}");
        }
    }
}

/// The launcher's heartbeat deadline on every child's `status` while the run goes on.
#[derive(Default)]
pub struct HeartbeatWatch {
    pub deadline_ns: u64,
    /// Per process slot: silent now, and silences so far.
    silent: [bool; 8],
    misses: [u64; 8],
}

impl HeartbeatWatch {
    pub fn check(
        &mut self,
        rec: &Recorder<ipc::Service>,
        stack: &[ProcessKind],
        excused: impl Fn(ProcessKind) -> bool,
    ) {
        let now = monotonic_ns();
        for &k in stack {
            let i = k as usize % 8;
            let rx = rec.status_rx_ns(k);
            let silent_for = now.saturating_sub(rx);
            let silent = rx > 0 && silent_for > self.deadline_ns && !excused(k);
            if silent && !self.silent[i] {
                self.misses[i] += 1;
                tracing::warn!(
                    "no heartbeat from {} for {:.0} ms (stalled or hung?)",
                    k.executable(),
                    silent_for as f64 * 1e-6
                );
            } else if !silent && self.silent[i] {
                tracing::info!("{}: heartbeat back", k.executable());
            }
            self.silent[i] = silent;
        }
    }

    pub fn misses(&self, k: ProcessKind) -> u64 {
        self.misses[k as usize % 8]
    }
}

/// Handles on every pub-sub service, to see who is connected.
pub struct Connections {
    pub truth: channel::Channel<ipc::Service, se3_core::msg::VehicleTruth>,
    imu: channel::Channel<ipc::Service, se3_core::msg::ImuSample>,
    pose: channel::Channel<ipc::Service, se3_core::msg::PoseFix>,
    estimate: channel::Channel<ipc::Service, se3_core::msg::StateEstimate>,
    command: channel::Channel<ipc::Service, se3_core::msg::ActuatorCommand>,
    control: channel::Channel<ipc::Service, RunControl>,
    /// A mission stack's: the commander's uploads and status.
    mission: Option<(
        channel::Channel<ipc::Service, se3_core::msg::TrajectoryUpload>,
        channel::Channel<ipc::Service, se3_core::msg::MissionStatus>,
    )>,
}

impl Connections {
    pub fn open(
        node: &iceoryx2::node::Node<ipc::Service>,
        instance: &str,
        commander: bool,
    ) -> Result<Self, error::ContractError> {
        Ok(Self {
            truth: channel::open_channel(node, instance)?,
            imu: channel::open_channel(node, instance)?,
            pose: channel::open_channel(node, instance)?,
            estimate: channel::open_channel(node, instance)?,
            command: channel::open_channel(node, instance)?,
            control: channel::open_channel(node, instance)?,
            mission: if commander {
                Some((
                    channel::open_channel(node, instance)?,
                    channel::open_channel(node, instance)?,
                ))
            } else {
                None
            },
        })
    }

    /// Every stream has its publisher and its subscribers (the recorder's included;
    /// `sim`: se3-sensors subscribes to the truth too; `truth`: a truth is published).
    pub fn ready(&self, passthrough: bool, sim: bool, truth: bool) -> bool {
        let truth_subs = if passthrough {
            3
        } else if sim {
            2
        } else {
            1
        };
        let (imu_subs, pose_subs) = if passthrough { (0, 0) } else { (1, 1) };
        (!truth || (self.truth.publishers() == 1 && self.truth.subscribers() >= truth_subs))
            && self.imu.publishers() == 1
            && self.imu.subscribers() >= imu_subs
            && self.pose.publishers() == 1
            && self.pose.subscribers() >= pose_subs
            && self.estimate.publishers() == 1
            && self.estimate.subscribers() >= 2
            && self.command.publishers() == 1
            && self.command.subscribers() >= 2
            && self.control.subscribers() >= 1
            && self.mission.as_ref().is_none_or(|(t, m)| {
                t.publishers() == 1
                    && t.subscribers() >= 1
                    && m.publishers() == 1
                    && m.subscribers() >= 1
            })
    }
}
