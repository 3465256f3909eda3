//! The views of candle's CPU storage that the custom kernels work on.

use candle_core::{CpuStorage, Layout, Result, bail};

/// The f32 values a layout selects; the kernels refuse strided or other-typed input
/// rather than copy it behind the caller's back.
pub(crate) fn f32_values<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&v[a..b]),
        _ => bail!("{what} must be contiguous f32"),
    }
}

/// [`f32_values`] for the tensor an in-place kernel writes.
pub(crate) fn f32_values_mut<'a>(
    s: &'a mut CpuStorage,
    l: &Layout,
    what: &str,
) -> Result<&'a mut [f32]> {
    match (s, l.contiguous_offsets()) {
        (CpuStorage::F32(v), Some((a, b))) => Ok(&mut v[a..b]),
        _ => bail!("{what} must be contiguous f32"),
    }
}
