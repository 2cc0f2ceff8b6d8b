//! The topics of the stack and their quality of service: the one table every
//! process opens its iceoryx2 services by.
//!
//! Every topic is a publish-subscribe service `se3/<instance>/<topic>` plus an
//! event service of the same name (event id [`EVENT_DATA`] after every sample,
//! [`EVENT_PUBLISHER_DEAD`] when a dead publisher is cleaned up), so a
//! subscriber can sleep in its listener (or a WaitSet) instead of polling.
//! The nodes use plain listener waits: on this 2-vCPU VM a WaitSet wake-up
//! with a deadline attached cost about 25 µs more per hop. The instance prefix
//! lets two stacks run side by side; an iceoryx2 file prefix
//! (`se3_node::channel::iceoryx_config`) isolates tests completely.
//!
//! | topic      | type                         | rate            | publisher (max)      | subscribers                         | service buffer | overflow   |
//! |------------|------------------------------|-----------------|----------------------|-------------------------------------|----------------|------------|
//! | `truth`    | [`crate::msg::VehicleTruth`]        | 500 Hz (tick)   | se3-plant (1)        | sensors, estimator¹, launcher (6)   | 8192           | safe       |
//! | `imu`      | [`crate::msg::ImuSample`]           | 500 Hz          | se3-sensors (1)      | estimator, monitors (6)             | 8192           | safe       |
//! | `pose`     | [`crate::msg::PoseFix`]             | 100 Hz, delayed | se3-sensors (1)      | estimator, monitors (6)             | 8192           | safe       |
//! | `estimate` | [`crate::msg::StateEstimate`]       | 500 Hz          | se3-estimator (1)    | controller, launcher (6)            | 8192           | safe       |
//! | `command`  | [`crate::msg::ActuatorCommand`]     | 500 Hz          | se3-controller (**1**) | plant, launcher (6)               | 8192           | safe       |
//! | `status`   | [`crate::msg::Status`]              | 10 Hz each      | every process (8)    | launcher, monitors (4)              | 256            | safe       |
//! | `control`  | [`crate::msg::RunControl`]          | start, 100 Hz   | launcher (2)         | plant (4)                           | 8, history 1   | safe       |
//! | `trajectory` | [`crate::msg::TrajectoryUpload`]  | on change       | se3-commander (**1**) | controller, launcher, monitors (6) | 16, history 1  | safe       |
//! | `mission`  | [`crate::msg::MissionStatus`]       | lockstep: every tick; realtime: 10 Hz + changes | se3-commander (1) | controller, launcher, monitors (6) | 8192 | safe |
//! | `operator` | [`crate::msg::OperatorRequest`] → [`crate::msg::RequestReply`] | on demand | clients: `se3 cmd`, bridges (8) | server: se3-commander (1) | request-response | — |
//!
//! ¹ only with estimator kind `passthrough`.
//!
//! `trajectory` and `mission` exist only in a stack with a commander (`[reference] kind =
//! "commander"`). `operator` is a request-response service (one reply per request), not a
//! stream: it is opened with `se3_node::channel::open_operator`.
//!
//! Buffers: a subscriber chooses its own queue up to the service's maximum
//! ([`Qos::max_buffer_size`]). The recorder (launcher) asks for the maximum,
//! 8192 samples = 16 s at 500 Hz, so it loses nothing while it sleeps between
//! its drains (every 50 ms in realtime, 10 ms in lockstep); in lockstep (tens of thousands of ticks per second) the
//! plant also stays within [`crate::msg::RECORDER_WINDOW_TICKS`] of the recorder's
//! `Progress`, so a descheduled recorder slows the run instead of losing
//! samples. The pipeline nodes ask for [`PIPELINE_BUFFER`] (they handle every
//! sample as it comes), except se3-sensors in lockstep, which asks for the
//! maximum on `truth`: with a `passthrough` estimator it is outside the loop
//! and nothing paces the plant for it. The
//! queues use safe overflow (the oldest sample is overwritten), so a stalled
//! subscriber never blocks a publisher; what it misses shows up as a
//! sequence gap, counted as lost. `command` admits exactly one publisher: a
//! second controller gets `ContractError::PublisherLimit` (se3-node).
//!
//! Contract version: every service is created with the attribute
//! `contract_version = ` [`crate::msg::CONTRACT_VERSION`] and opened requiring it; a
//! process of another build gets `ContractError::Incompatible` (se3-node) (and a changed
//! layout also fails the versioned type names).

/// Root of every service name.
pub const SERVICE_ROOT: &str = "se3";
/// Attribute key holding [`crate::msg::CONTRACT_VERSION`].
pub const CONTRACT_VERSION_KEY: &str = "contract_version";
/// Event id sent after every published sample.
pub const EVENT_DATA: usize = 0;
/// Event id iceoryx2 sends when it cleans up a dead notifier (= a dead publisher).
pub const EVENT_PUBLISHER_DEAD: usize = 1;
/// Queue length a pipeline node asks for on its inputs.
pub const PIPELINE_BUFFER: usize = 64;

/// The topics of the stack.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Topic {
    Truth,
    Imu,
    Pose,
    Estimate,
    Command,
    Status,
    Control,
    Trajectory,
    Mission,
    /// The request-response service of the operator's requests (not a stream).
    Operator,
}

/// Quality of service of one topic (the same for every process that opens it).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Qos {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    /// Largest queue a subscriber may request.
    pub max_buffer_size: usize,
    /// Samples a late subscriber may request.
    pub history_size: usize,
    /// Full queue: overwrite the oldest sample (true) instead of back-pressure.
    pub safe_overflow: bool,
    /// Samples a subscriber may hold at once.
    pub max_borrowed: usize,
}

impl Topic {
    /// Every publish-subscribe topic ([`Topic::Operator`] is request-response).
    pub const ALL: [Topic; 9] = [
        Topic::Truth,
        Topic::Imu,
        Topic::Pose,
        Topic::Estimate,
        Topic::Command,
        Topic::Status,
        Topic::Control,
        Topic::Trajectory,
        Topic::Mission,
    ];

    /// The last component of the service name.
    pub fn name(self) -> &'static str {
        match self {
            Topic::Truth => "truth",
            Topic::Imu => "imu",
            Topic::Pose => "pose",
            Topic::Estimate => "estimate",
            Topic::Command => "command",
            Topic::Status => "status",
            Topic::Control => "control",
            Topic::Trajectory => "trajectory",
            Topic::Mission => "mission",
            Topic::Operator => "operator",
        }
    }

    /// The QoS table of the module doc.
    pub fn qos(self) -> Qos {
        let stream = Qos {
            max_publishers: 1,
            max_subscribers: 6,
            max_buffer_size: 8192,
            history_size: 0,
            safe_overflow: true,
            max_borrowed: 2,
        };
        match self {
            Topic::Truth
            | Topic::Imu
            | Topic::Pose
            | Topic::Estimate
            | Topic::Command
            | Topic::Mission => stream,
            Topic::Trajectory => Qos {
                max_buffer_size: 16,
                history_size: 1,
                ..stream
            },
            // Request-response: at most 8 clients, one server; a client has one request
            // in flight, and a reply is one sample.
            Topic::Operator => Qos {
                max_publishers: 8,
                max_subscribers: 1,
                max_buffer_size: 1,
                max_borrowed: 1,
                ..stream
            },
            Topic::Status => Qos {
                max_publishers: 8,
                max_subscribers: 8,
                max_buffer_size: 256,
                ..stream
            },
            Topic::Control => Qos {
                max_publishers: 2,
                max_subscribers: 4,
                max_buffer_size: 8,
                history_size: 1,
                ..stream
            },
        }
    }
}
