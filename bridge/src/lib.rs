//! The stack beyond the host: a bridge onto [Zenoh](https://zenoh.io) that publishes
//! the stack's telemetry (decimated, protobuf with the recordings' schemas) and takes
//! operator requests from authenticated, authorised peers, plus the remote clients
//! `se3 echo/hz/cmd --zenoh` run.
//!
//! Pure logic (configuration, keys, the security rule, rate limit, operator link,
//! request form, decimation) is in its own modules and tested without Zenoh;
//! [`serve`] and [`client`] do the I/O.

pub mod client;
pub mod config;
pub mod keys;
pub mod link;
pub mod rate;
pub mod request;
pub mod security;
pub mod serve;
pub mod telemetry;
pub mod zenoh_config;
