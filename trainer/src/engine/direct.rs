//! The encoder's convolutions computed in place, without im2col, for its 32 filters on a
//! CPU with AVX-512. im2col copies the frames out again (2.2 values for each, 1.3 MB an
//! image) and reads the copy back, and a general gemm tiles a 32-wide output poorly; here
//! a tile of output pixels keeps its 32 sums in registers (two a pixel) while each weight
//! row is loaded once for the whole tile, and the frames are read where they lie. Other
//! CPUs take im2col and gemm (on AVX2 the same passes gained too little: `docs/results.md`).
// Unsafe: the AVX-512 copies, and their loads and stores, which check their slices first.
#![allow(unsafe_code)]

use fastrlap_onnx::nets::{CONV_FILTERS, Conv};

use super::conv::Geometry;
use crate::isa::{Isa, Kernels};

const K: usize = Conv::KERNEL;
const F: usize = CONV_FILTERS;

/// The largest tile (output pixels, or weight rows for the weights' gradient): 24 of the
/// 32 registers hold its sums, two more a weight row or a pixel's gradients.
const MOST_TILED: usize = 12;

/// The direct passes of one conv geometry.
#[derive(Debug, Clone, Copy)]
// Off x86-64 no `Direct` is made: its tiles, its passes and their arguments go unused there.
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(super) struct Direct {
    g: Geometry,
    /// Output pixels a tile of the forward pass and of the input's gradient.
    pixels: usize,
    /// Weight rows a tile of the weights' gradient: a divisor of a kernel row's `K c`.
    taps: usize,
}

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code, unused_variables))]
impl Direct {
    /// `None` where the direct passes do not apply: not 32 filters, channels other than
    /// the frames' 9 or a layer's 32, or kernels other than AVX-512's.
    pub(super) fn new(k: Kernels, g: &Geometry) -> Option<Direct> {
        if k.isa() != Isa::Avx512 || g.f != F || !matches!(g.c, 9 | 32) {
            return None;
        }
        let tiles = g.o.div_ceil(MOST_TILED);
        let taps = (1..=MOST_TILED)
            .rev()
            .find(|t| (K * g.c).is_multiple_of(*t))?;
        Some(Direct {
            g: *g,
            pixels: g.o.div_ceil(tiles),
            taps,
        })
    }

    /// Whether [`Direct::input_grad`] applies: the channels are a whole number of
    /// registers (a layer's 32, not the frames' 9).
    pub(super) fn has_input_grad(&self) -> bool {
        self.g.c == F
    }

    /// `y = conv(x, w) + b` on one image, through a ReLU where `relu`.
    pub(super) fn forward(&self, x: &[f32], w: &[f32], b: &[f32], y: &mut [f32], relu: bool) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `new` makes a `Direct` only from AVX-512's `Kernels`, which exist only
        // where this CPU runs AVX-512.
        unsafe {
            avx512::forward(self.g, self.pixels, x, w, b, y, relu)
        };
    }

    /// `dw` and `db` += conv(x, w) + b's weight and bias gradients from `dy` on one image.
    pub(super) fn weight_grad(&self, x: &[f32], dy: &[f32], dw: &mut [f32], db: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as in `forward`.
        unsafe {
            avx512::weight_grad(self.g, self.taps, x, dy, dw, db)
        };
    }

    /// `dx = conv(x, w)`'s input gradient from `dy` on one image (where
    /// [`Direct::has_input_grad`]); `wt` holds [`Direct::transposed`] values of scratch.
    pub(super) fn input_grad(&self, w: &[f32], dy: &[f32], dx: &mut [f32], wt: &mut [f32]) {
        assert!(
            self.has_input_grad(),
            "direct input gradient of {:?}",
            self.g
        );
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as in `forward`.
        unsafe {
            avx512::input_grad(self.g, self.pixels, w, dy, dx, wt)
        };
    }

    /// Values of the weights transposed tap by tap that [`Direct::input_grad`] needs.
    pub(super) fn transposed(g: &Geometry) -> usize {
        K * K * g.f * g.c
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::{
        __m512, _MM_HINT_T0, _mm_prefetch, _mm512_add_ps, _mm512_fmadd_ps, _mm512_loadu_ps,
        _mm512_max_ps, _mm512_set1_ps, _mm512_setzero_ps, _mm512_storeu_ps,
    };
    use std::ops::Range;

    use super::{Conv, F, Geometry, K};

    const S: usize = Conv::STRIDE;
    const LANES: usize = 16;
    /// Registers of a pixel's 32 filters (or channels).
    const N: usize = F / LANES;
    type Row = [__m512; N];

    /// Where the tiles of `n` output pixels of a row of `o` start: every `n`, the last moved
    /// back to end at the row's end (it repeats some of the one before).
    fn tile_starts(o: usize, n: usize) -> impl Iterator<Item = usize> {
        assert!((1..=o).contains(&n), "tiles of {n} in a row of {o}");
        (0..o.div_ceil(n)).map(move |t| (t * n).min(o - n))
    }

    /// Panics unless the geometry has `C` channels and `F` filters and the slices (an
    /// image, the weights, the output or its gradient) its sizes.
    fn check<const C: usize>(g: &Geometry, image: &[f32], weights: &[f32], out: &[f32]) {
        assert_eq!((g.c, g.f), (C, F), "direct conv: {g:?}");
        g.check(image, weights, out);
    }

    /// Calls `$f::<C, T>` for the tile size `$t` (1 to 12) as a constant, so that the
    /// tile's sums are registers.
    macro_rules! tiled {
        ($t:expr, $f:ident::<$c:literal>($($arg:expr),*)) => {
            match $t {
                1 => $f::<$c, 1>($($arg),*),
                2 => $f::<$c, 2>($($arg),*),
                3 => $f::<$c, 3>($($arg),*),
                4 => $f::<$c, 4>($($arg),*),
                5 => $f::<$c, 5>($($arg),*),
                6 => $f::<$c, 6>($($arg),*),
                7 => $f::<$c, 7>($($arg),*),
                8 => $f::<$c, 8>($($arg),*),
                9 => $f::<$c, 9>($($arg),*),
                10 => $f::<$c, 10>($($arg),*),
                11 => $f::<$c, 11>($($arg),*),
                t => {
                    assert_eq!(t, super::MOST_TILED, "tiles of 1 to 12");
                    $f::<$c, 12>($($arg),*)
                }
            }
        };
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn forward(
        g: Geometry,
        pixels: usize,
        x: &[f32],
        w: &[f32],
        b: &[f32],
        y: &mut [f32],
        relu: bool,
    ) {
        match g.c {
            9 => tiled!(pixels, forward_image::<9>(g, x, w, b, y, relu)),
            _ => tiled!(pixels, forward_image::<32>(g, x, w, b, y, relu)),
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn weight_grad(
        g: Geometry,
        taps: usize,
        x: &[f32],
        dy: &[f32],
        dw: &mut [f32],
        db: &mut [f32],
    ) {
        match g.c {
            9 => tiled!(taps, weight_grad_image::<9>(g, x, dy, dw, db)),
            _ => tiled!(taps, weight_grad_image::<32>(g, x, dy, dw, db)),
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) fn input_grad(
        g: Geometry,
        pixels: usize,
        w: &[f32],
        dy: &[f32],
        dx: &mut [f32],
        wt: &mut [f32],
    ) {
        tiled!(pixels, input_grad_image::<32>(g, w, dy, dx, wt))
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn load(s: &[f32; F]) -> Row {
        let mut row = [_mm512_setzero_ps(); N];
        for (n, v) in row.iter_mut().enumerate() {
            // SAFETY: `s` holds N * LANES values.
            *v = unsafe { _mm512_loadu_ps(s.as_ptr().add(n * LANES)) };
        }
        row
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn store(row: &Row, s: &mut [f32; F]) {
        for (n, v) in row.iter().enumerate() {
            // SAFETY: as in `load`.
            unsafe { _mm512_storeu_ps(s.as_mut_ptr().add(n * LANES), *v) };
        }
    }

    /// `acc += v * row`, lane by lane.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn fma(acc: &mut Row, v: f32, row: &Row) {
        let v = _mm512_set1_ps(v);
        for (a, r) in acc.iter_mut().zip(row) {
            *a = _mm512_fmadd_ps(v, *r, *a);
        }
    }

    /// `s += row`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn add_into(s: &mut [f32; F], row: &Row) {
        let sum = load(s);
        let mut out = *row;
        for (o, v) in out.iter_mut().zip(sum) {
            *o = _mm512_add_ps(*o, v);
        }
        store(&out, s);
    }

    /// The input rows output row `r + 1` reads that row `r` does not, by their values.
    fn next_rows<const C: usize>(g: &Geometry, r: usize) -> Range<usize> {
        let row = |i: usize| i.min(g.h) * g.h * C;
        row((r + 1) * S + 1)..row((r + 1) * S + K)
    }

    /// Asks for part `part` of `parts` of `x[range]` in the first cache: the frames come
    /// from memory, and a row's reads wait on them unless they were asked for while the
    /// row before was computed.
    #[inline]
    #[target_feature(enable = "avx512f")]
    fn prefetch(x: &[f32], range: Range<usize>, part: usize, parts: usize) {
        assert!(range.end <= x.len(), "prefetch beyond the image");
        let len = range.len();
        let (from, to) = (len * part / parts, len * (part + 1) / parts);
        for at in (range.start + from..range.start + to).step_by(LANES) {
            // SAFETY: `at` lies inside `x`; a prefetch reads nothing the program sees.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(x.as_ptr().add(at).cast()) };
        }
    }

    /// `y = conv(x, w) + b`, through a ReLU where `relu`: each tile of `P` pixels of an
    /// output row sums its `K x K x C` products in registers, a weight row loaded once for
    /// the tile.
    #[target_feature(enable = "avx512f")]
    fn forward_image<const C: usize, const P: usize>(
        g: Geometry,
        x: &[f32],
        w: &[f32],
        b: &[f32],
        y: &mut [f32],
        relu: bool,
    ) {
        check::<C>(&g, x, w, y);
        let (h, o) = (g.h, g.o);
        let bias = load(b.try_into().expect("a bias a filter"));
        // A kernel row over every channel: contiguous in NHWC, and `K C` rows of weights.
        let taps = K * C;
        let span = (P - 1) * S * C + taps;
        let rows = w.as_chunks::<F>().0;
        let out = y.as_chunks_mut::<F>().0;
        let tiles = o.div_ceil(P);
        for r in 0..o {
            for (t, q0) in tile_starts(o, P).enumerate() {
                prefetch(x, next_rows::<C>(&g, r), t, tiles);
                let mut acc = [bias; P];
                for dr in 0..K {
                    let at = ((r * S + dr) * h + q0 * S) * C;
                    let xs = &x[at..at + span];
                    for (kk, wk) in rows[dr * taps..(dr + 1) * taps].iter().enumerate() {
                        let wk = load(wk);
                        for (p, a) in acc.iter_mut().enumerate() {
                            fma(a, xs[p * S * C + kk], &wk);
                        }
                    }
                }
                if relu {
                    for a in &mut acc {
                        for v in a {
                            *v = _mm512_max_ps(*v, _mm512_setzero_ps());
                        }
                    }
                }
                for (a, y) in acc.iter().zip(&mut out[r * o + q0..r * o + q0 + P]) {
                    store(a, y);
                }
            }
        }
    }

    /// `dw += x^T dy` over the image's output pixels, a row at a time (its gradients and
    /// the three input rows it reads stay in the core's first cache): `T` weight rows'
    /// sums in registers, each pixel's 32 gradients loaded once for them; and `db += `
    /// the sum of `dy`'s rows.
    #[target_feature(enable = "avx512f")]
    fn weight_grad_image<const C: usize, const T: usize>(
        g: Geometry,
        x: &[f32],
        dy: &[f32],
        dw: &mut [f32],
        db: &mut [f32],
    ) {
        check::<C>(&g, x, dw, dy);
        let (h, o) = (g.h, g.o);
        let taps = K * C;
        assert_eq!(
            taps % T,
            0,
            "tiles of {T} weight rows in kernel rows of {taps}"
        );
        let d = dy.as_chunks::<F>().0;
        let dw = dw.as_chunks_mut::<F>().0;
        let tiles = K * taps / T;
        let mut bias = [_mm512_setzero_ps(); N];
        for (r, d_row) in d.chunks_exact(o).enumerate() {
            for dq in d_row {
                for (s, v) in bias.iter_mut().zip(load(dq)) {
                    *s = _mm512_add_ps(*s, v);
                }
            }
            for dr in 0..K {
                let row = (r * S + dr) * h * C;
                for t0 in (0..taps).step_by(T) {
                    prefetch(x, next_rows::<C>(&g, r), (dr * taps + t0) / T, tiles);
                    let mut acc = [[_mm512_setzero_ps(); N]; T];
                    for (q, dq) in d_row.iter().enumerate() {
                        let at = row + q * S * C + t0;
                        let xs: &[f32; T] = x[at..at + T].try_into().expect("T values");
                        let dq = load(dq);
                        for (a, v) in acc.iter_mut().zip(xs) {
                            fma(a, *v, &dq);
                        }
                    }
                    let at = dr * taps + t0;
                    for (s, a) in dw[at..at + T].iter_mut().zip(&acc) {
                        add_into(s, a);
                    }
                }
            }
        }
        add_into(db.try_into().expect("a bias a filter"), &bias);
    }

    /// `dx = dy w^T` put back onto the input's pixels: for each of the `K x K` taps, a tile
    /// of `P` output pixels sums, in registers, the `C` gradients of the input pixels that
    /// tap reads, from the tap's weights transposed into `wt` ([tap][filter][channel]).
    #[target_feature(enable = "avx512f")]
    fn input_grad_image<const C: usize, const P: usize>(
        g: Geometry,
        w: &[f32],
        dy: &[f32],
        dx: &mut [f32],
        wt: &mut [f32],
    ) {
        const { assert!(C == F, "the channels are a pixel's registers") };
        check::<C>(&g, dx, w, dy);
        let (h, o) = (g.h, g.o);
        let wt = &mut wt[..K * K * F * C];
        // w's rows are (tap, channel), its columns filters.
        for (tap, block) in wt.chunks_exact_mut(F * C).enumerate() {
            for (j, row) in block.chunks_exact_mut(C).enumerate() {
                for (ch, v) in row.iter_mut().enumerate() {
                    *v = w[(tap * C + ch) * F + j];
                }
            }
        }
        let wt = wt.as_chunks::<F>().0;
        let d = dy.as_chunks::<F>().0;
        dx.fill(0.0);
        let dx = dx.as_chunks_mut::<F>().0;
        for r in 0..o {
            let mut done = 0usize;
            for q0 in tile_starts(o, P) {
                // A tile moved back to the row's end repeats pixels whose gradients are in.
                let mut dyt = [[0.0f32; F]; P];
                for (p, t) in dyt.iter_mut().enumerate().skip(done.saturating_sub(q0)) {
                    *t = d[r * o + q0 + p];
                }
                done = q0 + P;
                for tap in 0..K * K {
                    let (dr, dc) = (tap / K, tap % K);
                    let mut acc = [[_mm512_setzero_ps(); N]; P];
                    for (j, wj) in wt[tap * F..(tap + 1) * F].iter().enumerate() {
                        let wj = load(wj);
                        for (a, t) in acc.iter_mut().zip(&dyt) {
                            fma(a, t[j], &wj);
                        }
                    }
                    for (p, a) in acc.iter().enumerate() {
                        add_into(&mut dx[(r * S + dr) * h + (q0 + p) * S + dc], a);
                    }
                }
            }
        }
    }
}
