//! The trainer's numerical engine: each network one flat buffer laid out by [`params`],
//! the dense, LayerNorm and activation kernels, the layer passes built on them, the
//! encoder's convolution, and Adam. Both updates run on it: RLPD's (`agent`) and the
//! encoder's IQL pre-training (`pretrain`).

pub mod adam;
pub mod conv;
mod direct;
pub(crate) mod kernels;
pub mod params;
pub(crate) mod passes;

pub use kernels::gemm_rate;

/// Refuses a batch unless each of its `columns` (name, values, width) holds `rows` rows of
/// its width.
pub(crate) fn check_columns(rows: usize, columns: &[(&str, &[f32], usize)]) -> anyhow::Result<()> {
    for &(what, values, width) in columns {
        if values.len() != rows * width {
            anyhow::bail!(
                "batch: {what} has {} values, expected {rows} rows of {width}",
                values.len()
            );
        }
    }
    Ok(())
}
