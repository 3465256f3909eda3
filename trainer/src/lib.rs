//! fastrlap-trainer: RLPD on the encoder's features (explicit forward and backward passes),
//! the replay buffers it learns from, checkpoints, and the export of the actor as ONNX for
//! the car; and offline, the prior dataset and the encoder's pre-training on it (candle).

pub mod adam;
pub mod agent;
pub mod bench;
pub mod checkpoint;
pub mod conv;
pub mod dataset;
pub mod demo;
pub mod engine;
mod export;
pub mod fused;
pub mod guidance;
pub mod isa;
pub mod keys;
pub mod nets;
pub mod pretrain;
pub mod progress;
pub mod replay;
pub mod serve;
mod storage;
pub mod store;

pub use export::export_actor;

/// Keeps candle's element-wise ops on one thread unless `CANDLE_NUM_THREADS` says otherwise.
/// Its spinning thread pool costs more than it saves on these small tensors; the ensemble's
/// matmuls and layer norms run head by head on all cores instead. Call at the start of
/// `main`, before any thread exists.
#[allow(unsafe_code)] // set_var: safe only while the process has one thread.
pub fn single_threaded_elementwise() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: called first thing in main, while the process has one thread.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
}
