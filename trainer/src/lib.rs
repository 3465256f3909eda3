//! fastrlap-trainer: RLPD on the encoder's features, the replay buffers it learns from,
//! checkpoints, and the export of the actor as ONNX for the car; and offline, the prior
//! dataset and the encoder's pre-training on it. Both updates run on one engine of explicit
//! forward and backward passes (`engine`).

pub mod agent;
pub mod bench;
pub mod checkpoint;
pub mod dataset;
pub mod demo;
pub mod engine;
mod export;
pub mod guidance;
pub mod isa;
pub mod keys;
#[cfg(test)]
mod nets;
pub mod pretrain;
pub mod progress;
pub mod replay;
pub mod serve;
pub mod store;

pub use export::export_actor;
