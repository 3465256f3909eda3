//! fastrlap-onnx: the project's own ONNX writer and the networks it exports (the conv
//! encoder and the actor), with reference forward passes to check exports against and the
//! float32 bound within which two computations of them agree.

pub mod arch;
pub mod graph;
pub mod nets;
pub mod rounding;

use sha2::{Digest, Sha256};

/// SHA-256 of a model file, lower-case hex: how a model is identified once written.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}
