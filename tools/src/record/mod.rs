//! Recording and live view of a running stack: every topic to MCAP (one
//! protobuf schema per channel, [`schema`]) and/or over the Foxglove
//! WebSocket protocol, plus visualisation channels in Foxglove's well-known
//! schemas ([`viz`]: frame transforms with a fixed NED → ENU frame, poses, the
//! reference path and the vehicle as scene entities, the tracking errors).
//!
//! Recording lives in the launcher (or in `se3 record`), never in a real-time
//! node: the launcher's polled inlets hand every message to a [`Tap`], a
//! bounded queue to one writer thread that encodes, compresses and writes.
//! When the queue is full the message is dropped and counted
//! ([`QueuePolicy::Drop`], realtime: nothing waits for the recorder), or the
//! launcher waits for the writer ([`QueuePolicy::Wait`], lockstep: the plant
//! is paced on the launcher's progress anyway, so the run slows down instead
//! of losing messages).
//!
//! Time: every message is logged at `epoch + header.sample_time_ns`, where
//! `epoch` is the Unix time of tick 0 (from the first message's publish
//! stamp), so a lockstep recording plays back at simulated speed; the
//! message's own publish time (`CLOCK_MONOTONIC`, as on the wire) stays in
//! its `header.publish_time_ns`.

pub mod attach;
mod channels;
pub mod schema;
pub mod viz;
mod writer;

pub use channels::topics;
pub use writer::*;
