//! The channels of a recording: their names and the foxglove channels they are written on.

use std::sync::Arc;

use foxglove::{Channel, Context};

use super::schema;

/// Channel (topic) names in recordings and on the live view.
pub mod topics {
    pub const TRUTH: &str = "/se3/truth";
    pub const IMU: &str = "/se3/imu";
    pub const POSE: &str = "/se3/pose";
    pub const ESTIMATE: &str = "/se3/estimate";
    pub const COMMAND: &str = "/se3/command";
    pub const STATUS: &str = "/se3/status";
    pub const TRAJECTORY: &str = "/se3/trajectory";
    pub const MISSION: &str = "/se3/mission";
    pub const TRACKING: &str = "/se3/tracking";
    pub const TF: &str = "/tf";
    pub const POSE_TRUTH: &str = "/se3/viz/pose_truth";
    pub const POSE_ESTIMATE: &str = "/se3/viz/pose_estimate";
    pub const SCENE: &str = "/se3/viz/scene";
}

/// The foxglove channels of a recording.
pub(super) struct Channels {
    /// The channels close when their context goes: it lives as long as they do.
    _ctx: Arc<Context>,
    pub(super) truth: Channel<schema::VehicleTruth>,
    pub(super) imu: Channel<schema::ImuSample>,
    pub(super) pose: Channel<schema::PoseFix>,
    pub(super) estimate: Channel<schema::StateEstimate>,
    pub(super) command: Channel<schema::ActuatorCommand>,
    pub(super) status: Channel<schema::Status>,
    pub(super) trajectory: Channel<schema::TrajectoryUpload>,
    pub(super) mission: Channel<schema::MissionStatus>,
    pub(super) tracking: Channel<schema::Tracking>,
    pub(super) tf: Channel<foxglove::schemas::FrameTransforms>,
    pub(super) pose_truth: Channel<foxglove::schemas::PoseInFrame>,
    pub(super) pose_estimate: Channel<foxglove::schemas::PoseInFrame>,
    pub(super) scene: Channel<foxglove::schemas::SceneUpdate>,
}

impl Channels {
    pub(super) fn new(ctx: &Arc<Context>) -> Self {
        Self {
            _ctx: ctx.clone(),
            truth: ctx.channel_builder(topics::TRUTH).build(),
            imu: ctx.channel_builder(topics::IMU).build(),
            pose: ctx.channel_builder(topics::POSE).build(),
            estimate: ctx.channel_builder(topics::ESTIMATE).build(),
            command: ctx.channel_builder(topics::COMMAND).build(),
            status: ctx.channel_builder(topics::STATUS).build(),
            trajectory: ctx.channel_builder(topics::TRAJECTORY).build(),
            mission: ctx.channel_builder(topics::MISSION).build(),
            tracking: ctx.channel_builder(topics::TRACKING).build(),
            tf: ctx.channel_builder(topics::TF).build(),
            pose_truth: ctx.channel_builder(topics::POSE_TRUTH).build(),
            pose_estimate: ctx.channel_builder(topics::POSE_ESTIMATE).build(),
            scene: ctx.channel_builder(topics::SCENE).build(),
        }
    }
}
