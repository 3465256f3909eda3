//! The link between a car and the trainer over zenoh: key expressions, the wire format of
//! every message on them, actor signatures, and opening a session from the TOML config.
//! Both ends use this crate, so a format change is one change.

mod files;
pub mod framed;
pub mod keys;
pub mod pki;
pub mod session;
pub mod signing;
pub mod wire;
