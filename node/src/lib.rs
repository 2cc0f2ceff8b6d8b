//! `se3-node`: the runtime every process of the se3 stack is built on, over the
//! message contract of `se3-core`.
//!
//! - [`config`]: the `[stack]` and `[run]` sections of the resolved scenario file;
//!   [`context`]: a node's options, [`context::NodeContext`], errors and exit codes;
//!   [`process`]: the entry point every process binary shares (signals, logging).
//! - [`channel`]: opening the contract's services (iceoryx2 config, node, QoS,
//!   contract version) with [`error::ContractError`]; [`ports`]: the typed ports
//!   (validated inlets and outlets, status reporting, peer and silence watching,
//!   the recorder's pace); [`tick`]: tick order at a node's input.
//! - [`scaffold`]: what every node loop is built on (node, heartbeat, peer watch, stop
//!   summary) and the loop of a pipeline stage ([`scaffold::run_stage`]).
//! - [`driver`]: the kit a hardware or external-simulator driver is written with.
//! - [`faults`]: test-only fault injection at the publishing outlet (`[faults]`).
//! - [`os`]: scheduling, affinity, CPU time and waits; [`timer`]: the periodic
//!   realtime tick; [`latency`]: the `[latency]` experiment and timing logs;
//!   [`timing`]: a pipeline node's wait strategy and timing log, from its context.
//! - [`logging`], [`shm`]: log set-up and shared-memory clean-up; [`alloc_counter`]: the
//!   counting allocator of the crates' no-allocation tests.

pub mod alloc_counter;
pub mod channel;
pub mod config;
pub mod context;
pub mod driver;
pub mod error;
pub mod faults;
pub mod latency;
pub mod logging;
pub mod os;
pub mod ports;
pub mod process;
pub mod scaffold;
pub mod shm;
pub mod tick;
pub mod timer;
pub mod timing;
