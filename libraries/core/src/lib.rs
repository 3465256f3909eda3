//! fastrlap-core: what the onboard services share, so that no service reaches into another:
//! the bus message types and helpers, configuration, the clock, logging, health reporting
//! (systemd and heartbeats), realtime settings, child processes that never outlive their
//! owner, and the layout of recordings and of prior datasets.

pub mod bus;
pub mod clock;
pub mod config;
pub mod dataset;
pub mod health;
pub mod launch;
pub mod logging;
pub mod messages;
pub mod process;
pub mod realtime;
pub mod recording;
pub mod systemd;
