//! The trainer's numerical engine: each network one flat buffer laid out by [`params`],
//! the dense, LayerNorm and activation kernels, the layer passes built on them, the
//! encoder's convolution, and Adam. The RLPD update (`agent`) runs on it; the encoder's
//! pre-training runs its convolution and Adam inside candle's graph.

pub mod adam;
pub mod conv;
pub(crate) mod kernels;
pub mod params;
pub(crate) mod passes;

pub use kernels::{Activation, gemm_rate};
