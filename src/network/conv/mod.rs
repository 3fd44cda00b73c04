//! The CPU convolution the network runs on, in place of candle 0.11's (which reaches a quarter of
//! its own matmul speed here, and whose input gradient goes through a naive transposed conv).
//!
//! Forward: a direct convolution on NCHW tensors. Weights are packed once per layer in blocks of
//! 6 output channels (4 for what 6 leave over), `[block][cin][ky][kx][width]`; the input is
//! zero-padded and split into `stride` column phases, so every tap of a stride-2 kernel is a
//! contiguous load. The register tile is one block × 16 output pixels (up to 12 AVX2
//! accumulators, one FMA per weight broadcast and input vector); rows are spread over the current
//! rayon pool, and input channels go in passes where a row's input would not fit in L2. Bias
//! (with batch-norm folded into it), a residual add and the ReLU are applied while the tile is
//! still in registers' reach. A 1×1 layer is one long row per image where its planes allow
//! (stride 1 read in place; stride 2 with short output rows first sampled into such planes).
//!
//! Three kernels take over where they are faster (with AVX2; `kernel` picks): `winograd4`
//! (Winograd's F(4×4, 3×3)) runs the 3×3 stride-1 layers; `strided`, Winograd's minimal
//! filtering split by even and odd samples, the 3×3 stride-2 layers with channels enough (both
//! on `strided`'s tiling and `winograd`'s matrix products), except those of small maps whose
//! output rows are not whole register tiles, which `channels` runs (its vectors run over output
//! channels), as it runs the other such stride-2 layers (all four are private modules of
//! `src/network/conv/`).
//!
//! Backward (training): the weight gradient is `dY · im2col(X)ᵀ` and the input gradient is
//! `col2im(Wᵀ · dY)`, both on the `gemm` crate that candle itself uses for matmul.
//!
//! Shapes other than 1×1 / 3×3 kernels with stride 1 or 2, dtypes other than f32 and devices
//! other than the CPU go through candle's own convolution, which stays the reference.

use std::cell::RefCell;
use std::sync::Arc;

use candle_core::backend::BackendStorage;
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::hwc::HWC_PIXELS;

mod channels;
mod strided;
mod winograd;
mod winograd4;

const LANES: usize = 8;

/// `n` rounded up to whole vectors of LANES floats.
fn whole_vectors(n: usize) -> usize {
    n.div_ceil(LANES) * LANES
}
/// Output channels per register tile.
const NJ: usize = 6;
/// Output channels of the narrow tile, for the channels that do not fill blocks of 6.
const NJ_NARROW: usize = 4;
/// 8-wide vectors of output pixels per register tile. 6 × 2 accumulators, 2 input vectors and
/// one broadcast weight fit the 16 AVX2 registers (4 × 3 needs all 16 and spilled).
const NV: usize = 2;

/// The geometry of one convolution layer (square kernel, same stride and padding on both axes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvShape {
    pub cin: usize,
    pub cout: usize,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ConvShape {
    /// Whether the kernels of this module cover this shape (otherwise candle's conv runs).
    pub fn supported(&self) -> bool {
        matches!(self.kernel, 1 | 3)
            && matches!(self.stride, 1 | 2)
            && self.pad < self.kernel
            && self.cin > 0
            && self.cout > 0
    }

    pub fn out_hw(&self, h: usize, w: usize) -> Result<(usize, usize)> {
        let (k, s, p) = (self.kernel, self.stride, self.pad);
        if h + 2 * p < k || w + 2 * p < k {
            bail!("conv input {h}×{w} is smaller than the {k}×{k} kernel with padding {p}");
        }
        Ok(((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1))
    }

    fn taps(&self) -> usize {
        self.kernel * self.kernel
    }

    /// FLOPs of one image (multiply and add counted separately).
    pub fn flops(&self, ho: usize, wo: usize) -> f64 {
        2.0 * (self.cin * self.taps() * self.cout * ho * wo) as f64
    }
}

/// A layer's weights in the kernel's layout, with its bias (zeros when it has none).
#[derive(Debug)]
pub struct PackedConv {
    shape: ConvShape,
    /// Blocks of output channels, `[block][cin][ky][kx][width]`; see [`channel_blocks`].
    weights: Vec<f32>,
    /// The first channel and the width (NJ or NJ_NARROW) of every block.
    blocks: Vec<(usize, usize)>,
    bias: Vec<f32>,
    /// The weights in groups of output channels, for the calls [`channels`] runs: packed from
    /// `weights` on the first such call (whether a call runs there depends on its input size,
    /// so layers that never do keep one copy of their weights).
    channels: std::sync::OnceLock<channels::ChannelWeights>,
    /// The weights' transform for the calls [`strided`] or [`winograd4`] runs (whichever covers
    /// the layer's stride), made on the first such call (as `channels`: a layer whose calls all
    /// run on [`channels`] never needs it).
    minimal: std::sync::OnceLock<strided::MinimalWeights>,
}

impl PackedConv {
    /// `weight`: (cout, cin, k, k) row-major; `bias`: cout values.
    pub fn new(shape: ConvShape, weight: &[f32], bias: Option<&[f32]>) -> Self {
        let (cin, cout, taps) = (shape.cin, shape.cout, shape.taps());
        assert_eq!(weight.len(), cout * cin * taps, "weight size");
        let blocks = channel_blocks(cout);
        let &(last, width) = blocks.last().expect("cout > 0");
        let mut weights = vec![0.0; (last + width) * cin * taps];
        for &(c0, width) in &blocks {
            let block = &mut weights[c0 * cin * taps..(c0 + width) * cin * taps];
            for (j, co) in (c0..(c0 + width).min(cout)).enumerate() {
                for ci in 0..cin {
                    for t in 0..taps {
                        block[(ci * taps + t) * width + j] = weight[(co * cin + ci) * taps + t];
                    }
                }
            }
        }
        // Padded to whole blocks of 6 (Winograd's) and of the blocks above, so a tile may read
        // a block's biases past cout.
        let mut padded = vec![0.0; cout.div_ceil(NJ) * NJ];
        if let Some(b) = bias {
            assert_eq!(b.len(), cout, "bias size");
            padded[..cout].copy_from_slice(b);
        }
        let bias = padded;
        Self {
            shape,
            weights,
            blocks,
            bias,
            channels: std::sync::OnceLock::new(),
            minimal: std::sync::OnceLock::new(),
        }
    }

    pub fn shape(&self) -> ConvShape {
        self.shape
    }
}

/// The register tiles' blocks of `cout` output channels: `(first channel, width)`, blocks of 6
/// and, for what is left, of 4 (a block of 4 runs almost as fast per channel on this CPU, whose
/// single 256-bit FMA a cycle leaves loads to spare): 32 channels are 6·4 + 4·2 rather than six
/// blocks of 6, one of them two-thirds padding. Only a last block can be partly padding.
fn channel_blocks(cout: usize) -> Vec<(usize, usize)> {
    let (sixes, narrow) = match (cout / NJ, cout % NJ) {
        (s, 0) => (s, 0),
        (s, 2) if s > 0 => (s - 1, 2), // 6 + 2 = 4 + 4
        (s, 1..=4) => (s, 1),
        (s, _) => (s + 1, 0),
    };
    let widths = std::iter::repeat_n(NJ, sixes).chain(std::iter::repeat_n(NJ_NARROW, narrow));
    let mut c0 = 0;
    widths
        .map(|w| {
            let b = (c0, w);
            c0 += w;
            b
        })
        .collect()
}

/// One convolution as the network ran it: its shape and the input batch size.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ConvCall {
    pub shape: ConvShape,
    pub n: usize,
    pub h: usize,
    pub w: usize,
}

thread_local! {
    static RECORDING: RefCell<Option<Vec<ConvCall>>> = const { RefCell::new(None) };
}

/// Run `f` and list the fused convolutions it ran on this thread, in order (the shapes a
/// network actually uses, for benchmarks).
pub fn record<R>(f: impl FnOnce() -> R) -> (R, Vec<ConvCall>) {
    let outer = RECORDING.with(|r| r.borrow_mut().replace(Vec::new()));
    let out = f();
    let calls = RECORDING.with(|r| std::mem::replace(&mut *r.borrow_mut(), outer));
    (out, calls.unwrap_or_default())
}

/// Add a call to the recording of this thread, if one is on.
/// (N, C, H, W) of a row-major buffer.
pub type Dims = (usize, usize, usize, usize);

fn note_call(shape: ConvShape, (n, _, h, w): Dims) {
    RECORDING.with(|r| {
        if let Some(calls) = r.borrow_mut().as_mut() {
            calls.push(ConvCall { shape, n, h, w });
        }
    });
}

/// Floats of one band of prepared input rows (192 KiB: within L2 beside the weights).
const BAND_FLOATS: usize = 48 * 1024;
/// Floats of prepared input rows for one output row in one pass over input channels (see the
/// band path of [`direct`]; 576 KiB: the passes' rows stream through L2).
const PASS_FLOATS: usize = 144 * 1024;

thread_local! {
    /// One band of prepared input rows of a direct convolution, per worker.
    static BAND: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// The sampled input of a [`sampled_1x1`] call on the calling thread, reused.
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// A spaced-apart input closed up for a kernel that reads planes of h·w (see [`run`]).
    static SPACED: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
    /// One piece of a (h, w, C) output, as cout rows of HWC_PIXELS, per worker (see
    /// [`FusedConv::run_into_hwc`]).
    static PIECE: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Geometry of the prepared input of one image: `[ci][phase][row][col]`.
///
/// 3×3: zero-padded rows, columns split into `stride` phases (column c of phase ph holds padded
/// column c·s + ph), so output row y reads prepared rows y·s .. y·s + 2. 1×1 (no padding): only
/// the sampled pixels, `[ci][y][x] = x[ci][y·s][x·s]`, so output row y reads prepared row y.
#[derive(Clone, Copy)]
struct Prep {
    wq: usize,
    plane: usize,
    image: usize,
    /// Prepared rows per output row.
    row_step: usize,
    /// The input itself already has this layout (1×1, stride 1, width a multiple of 8).
    direct: bool,
}

/// Planes a multiple of 4 KiB apart put a tile's loads from every channel in the same L1 set
/// (4K aliasing: 256 × 256 planes ran 1×1 convs at a third of the speed).
fn aliased(floats: usize) -> bool {
    floats % 1024 == 0
}

/// Floats per prepared plane of `floats` values: an odd number of cache lines, so that a tile's
/// loads from consecutive channels fall in different L1 sets (the stem ran 2 % faster than with
/// slack for 4 KB multiples only).
fn plane_len(floats: usize) -> usize {
    (floats.div_ceil(16) | 1) * 16
}

impl Prep {
    fn new(shape: &ConvShape, h: usize, w: usize, ho: usize, wo: usize) -> Self {
        let (k, s) = (shape.kernel, shape.stride);
        let wr = whole_vectors(wo);
        let (wq, rows, phases, row_step) = if k == 1 {
            (wr, ho, 1, 1)
        } else {
            (whole_vectors(wr + (k - 1) / s), (ho - 1) * s + k, s, s)
        };
        // An aliased input is copied rather than read in place; a copy's planes are spaced
        // apart by an odd number of cache lines.
        let direct = k == 1 && s == 1 && w % LANES == 0 && !aliased(h * w);
        let plane = if direct { h * w } else { plane_len(rows * wq) };
        Self {
            wq,
            plane,
            image: shape.cin * phases * plane,
            row_step,
            direct,
        }
    }
}

/// Prepared rows `rows` of one input channel `src` (h, w) into `d` (its phases, `prep.plane`
/// floats apart), row `rows.start` first.
fn prepare_rows(
    shape: &ConvShape,
    src: &[f32],
    h: usize,
    w: usize,
    prep: Prep,
    rows: std::ops::Range<usize>,
    d: &mut [f32],
) {
    let (s, p) = (shape.stride, shape.pad);
    // A 1×1 row is written whole below (its pixels, then zeros to whole vectors); a 3×3 one
    // only between its padding. Zeroing the 1×1 bands first, and copying a stride-1 row through
    // a strided iterator, had taken `paper`'s 128 → 21 at 256² to 1.35× its time.
    if shape.kernel != 1 {
        d.fill(0.0);
    }
    let band = rows.len();
    for (r, row_index) in rows.enumerate() {
        let at = r * prep.wq;
        if shape.kernel == 1 {
            let out = &mut d[at..at + prep.wq];
            // The same row of the next band (a worker's next task, as a rayon range splits),
            // asked for now: a band reads one row of each of many planes far apart, which the
            // hardware prefetcher does not follow. `paper`'s 128 → 17 at 256² took 0.91 of its
            // time, 128 → 21 0.83–0.85, 64 → 128 stride 2 0.93 (calls interleaved one by one).
            let next = (row_index + band) * s * w;
            if let Some(ahead) = src.get(next..next + w) {
                crate::lanes::prefetch(ahead);
            }
            let Some(row) = src.get(row_index * s * w..row_index * s * w + w) else {
                out.fill(0.0);
                continue;
            };
            // Stride 2 samples every other pixel: a row's ⌈w / 2⌉.
            let filled = if s == 1 {
                out[..w].copy_from_slice(row);
                w
            } else {
                let n = w.div_ceil(2);
                even_samples(row, &mut out[..n]);
                n
            };
            out[filled..].fill(0.0);
            continue;
        }
        let Some(iy) = row_index.checked_sub(p).filter(|&iy| iy < h) else {
            continue;
        };
        let row = &src[iy * w..(iy + 1) * w];
        if s == 1 {
            d[at + p..at + p + w].copy_from_slice(row);
            continue;
        }
        // Stride 2: padded column j = input column j − p goes to phase j % 2, column j / 2.
        // One pass over pairs of padded columns (vectorisable deinterleave).
        let (even, odd) = d[at..].split_at_mut(prep.plane);
        let (even, odd) = (&mut even[..prep.wq], &mut odd[..prep.wq]);
        let mut j = p; // padded index of input column 0
        let mut c = 0;
        if j % 2 == 1 {
            odd[j / 2] = row[0];
            j += 1;
            c = 1;
        }
        let pairs = ((w - c) / 2).min(prep.wq - j / 2);
        for (k, pair) in row[c..c + 2 * pairs].chunks_exact(2).enumerate() {
            even[j / 2 + k] = pair[0];
            odd[j / 2 + k] = pair[1];
        }
        let last = c + 2 * pairs;
        if last < w && (j / 2 + pairs) < prep.wq {
            even[j / 2 + pairs] = row[last];
        }
    }
}

#[derive(Clone, Copy)]
struct SyncPtr(*mut f32);
// SAFETY: every task writes a disjoint set of output elements.
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}

impl SyncPtr {
    /// (A method, so that closures capture the whole `Sync` wrapper, not its raw field.)
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// Where a tile's results go: `out[j·stride + x]` for channel j < `channels` and pixel
/// x < `pixels` of the tile, after `+ bias[j]`, `+ residual[j·stride + x]` and the ReLU.
#[derive(Clone, Copy)]
struct Epilogue {
    out: *mut f32,
    residual: *const f32,
    bias: *const f32,
    stride: usize,
    channels: usize,
    pixels: usize,
    relu: bool,
}

impl Epilogue {
    /// The epilogue over the whole output of image `img` of a call (`cout` planes of `ho × wo`,
    /// written at `dst`, with the call's residual, if any, of the same shape), every channel's
    /// bias from `bias`.
    ///
    /// # Safety
    /// `dst` (and `residual`) must hold at least `img + 1` images of the output's shape.
    unsafe fn image(
        dst: SyncPtr,
        residual: Option<&[f32]>,
        img: usize,
        (cout, ho, wo): (usize, usize, usize),
        bias: &[f32],
        relu: bool,
    ) -> Self {
        let at = img * cout * ho * wo;
        Self {
            // SAFETY: the caller's.
            out: unsafe { dst.get().add(at) },
            residual: residual.map_or(std::ptr::null(), |r| r[at..].as_ptr()),
            bias: bias.as_ptr(),
            stride: ho * wo,
            channels: cout,
            pixels: wo,
            relu,
        }
    }
}

/// One register tile: the `J` output channels of one block × `V·8` pixels of one row, whose
/// first prepared input (phase 0, first tap row) is at `src`; results through the epilogue.
///
/// # Safety
/// `src` must address a prepared image laid out as `prep` with at least `cin` channels and the
/// tile's rows and columns inside it; `w` must hold `cin · K² · J` packed weights; the
/// epilogue's pointers must cover its channels × pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::needless_range_loop)] // j and i index the accumulators and the loads together
unsafe fn tile_avx2<const K: usize, const S: usize, const V: usize, const J: usize>(
    src: *const f32,
    prep: Prep,
    cin: usize,
    w: *const f32,
    e: Epilogue,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm256_setzero_ps(); V]; J];
    let mut wp = w;
    for ci in 0..cin {
        let base = src.add(ci * S * prep.plane);
        for ky in 0..K {
            for kx in 0..K {
                let p = base.add((kx % S) * prep.plane + ky * prep.wq + kx / S);
                let mut v = [_mm256_setzero_ps(); V];
                for (i, vi) in v.iter_mut().enumerate() {
                    *vi = _mm256_loadu_ps(p.add(i * LANES));
                }
                for (j, aj) in acc.iter_mut().enumerate() {
                    let wv = _mm256_broadcast_ss(&*wp.add(j));
                    for i in 0..V {
                        aj[i] = _mm256_fmadd_ps(wv, v[i], aj[i]);
                    }
                }
                wp = wp.add(J);
            }
        }
    }
    // Lanes of the last vector that hold pixels of this tile.
    let tail = e.pixels - (V - 1) * LANES;
    for j in 0..J.min(e.channels) {
        let b = _mm256_broadcast_ss(&*e.bias.add(j));
        for i in 0..V {
            let count = if i + 1 < V { LANES } else { tail };
            finish8(
                _mm256_add_ps(acc[j][i], b),
                &e,
                j * e.stride + i * LANES,
                count,
            );
        }
    }
}

/// Store the first `count` lanes of `y` at `e.out + at`, after adding the residual there (if
/// the epilogue has one) and the ReLU (if it asks for one).
///
/// # Safety
/// `e.out` (and `e.residual`) must hold `count` floats at `at`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn finish8(mut y: std::arch::x86_64::__m256, e: &Epilogue, at: usize, count: usize) {
    use std::arch::x86_64::*;
    let full = count == LANES;
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(count as i32), lanes);
    if !e.residual.is_null() {
        let r = if full {
            _mm256_loadu_ps(e.residual.add(at))
        } else {
            _mm256_maskload_ps(e.residual.add(at), mask)
        };
        y = _mm256_add_ps(y, r);
    }
    if e.relu {
        y = _mm256_max_ps(y, _mm256_setzero_ps());
    }
    if full {
        _mm256_storeu_ps(e.out.add(at), y);
    } else {
        _mm256_maskstore_ps(e.out.add(at), mask, y);
    }
}

/// The same tile in portable Rust (the compiler vectorises the 8-wide lanes).
///
/// # Safety
/// As [`tile_avx2`].
#[allow(clippy::needless_range_loop)]
unsafe fn tile_portable<const K: usize, const S: usize, const V: usize, const J: usize>(
    src: *const f32,
    prep: Prep,
    cin: usize,
    w: *const f32,
    e: Epilogue,
) {
    let mut acc = [[[0.0f32; LANES]; V]; J];
    let mut wp = w;
    for ci in 0..cin {
        let base = src.add(ci * S * prep.plane);
        for ky in 0..K {
            for kx in 0..K {
                let p = base.add((kx % S) * prep.plane + ky * prep.wq + kx / S);
                let mut v = [[0.0f32; LANES]; V];
                for (i, vi) in v.iter_mut().enumerate() {
                    for (l, x) in vi.iter_mut().enumerate() {
                        *x = *p.add(i * LANES + l);
                    }
                }
                for (j, aj) in acc.iter_mut().enumerate() {
                    let wv = *wp.add(j);
                    for i in 0..V {
                        for l in 0..LANES {
                            aj[i][l] += wv * v[i][l];
                        }
                    }
                }
                wp = wp.add(J);
            }
        }
    }
    for j in 0..J.min(e.channels) {
        for x in 0..e.pixels {
            let at = j * e.stride + x;
            let mut y = acc[j][x / LANES][x % LANES] + *e.bias.add(j);
            if !e.residual.is_null() {
                y += *e.residual.add(at);
            }
            *e.out.add(at) = if e.relu { y.max(0.0) } else { y };
        }
    }
}

type TileFn = unsafe fn(*const f32, Prep, usize, *const f32, Epilogue);

/// The tile for `vectors` (1 or NV) vectors of pixels and a block `width` (NJ or NJ_NARROW)
/// channels wide.
fn tile_fn(kernel: usize, stride: usize, vectors: usize, width: usize) -> TileFn {
    macro_rules! by_channels {
        ($f:ident, $k:literal, $s:literal, $v:expr) => {
            if width == NJ {
                $f::<$k, $s, $v, NJ> as TileFn
            } else {
                $f::<$k, $s, $v, NJ_NARROW>
            }
        };
    }
    macro_rules! pick {
        ($f:ident) => {
            // 1×1 inputs are prepared subsampled: they read as stride 1.
            match (kernel, stride, vectors) {
                (1, _, 1) => by_channels!($f, 1, 1, 1),
                (1, _, _) => by_channels!($f, 1, 1, NV),
                (3, 1, 1) => by_channels!($f, 3, 1, 1),
                (3, 1, _) => by_channels!($f, 3, 1, NV),
                (3, _, 1) => by_channels!($f, 3, 2, 1),
                _ => by_channels!($f, 3, 2, NV),
            }
        };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        return pick!(tile_avx2);
    }
    pick!(tile_portable)
}

/// One call of a layer: `n` images (cin, h, w), NCHW, an optional residual of the output's
/// shape, and whether the ReLU follows.
#[derive(Clone, Copy)]
struct Call<'a> {
    x: &'a [f32],
    n: usize,
    h: usize,
    w: usize,
    /// Floats from one input channel's plane to the next (h·w, or more where the caller
    /// spaces its planes apart): see [`FusedConv::run_into_planes`].
    plane: usize,
    residual: Option<&'a [f32]>,
    relu: bool,
    /// The output laid out (n, ho, wo, cout) instead of (n, cout, ho, wo): only for a call
    /// the direct kernel reads in place as one long row (see [`FusedConv::run_into_hwc`]).
    hwc: bool,
}

impl<'a> Call<'a> {
    /// Input channel `ci` of image `img` (h·w floats).
    fn channel(&self, cin: usize, img: usize, ci: usize) -> &'a [f32] {
        &self.x[(img * cin + ci) * self.plane..][..self.h * self.w]
    }
}

/// `out = relu?(conv(x) + bias + residual?)` for a batch of `n` images (cin, h, w), NCHW, whose
/// channel planes lie `plane` floats apart (h·w when they follow one another).
#[allow(clippy::too_many_arguments)]
pub fn forward(
    packed: &PackedConv,
    x: &[f32],
    n: usize,
    (h, w): (usize, usize),
    plane: usize,
    residual: Option<&[f32]>,
    relu: bool,
    out: &mut [f32],
) -> Result<()> {
    let call = Call {
        x,
        n,
        h,
        w,
        plane,
        residual,
        relu,
        hwc: false,
    };
    let out_len = check(packed, call)?;
    if out.len() != out_len {
        bail!("conv output has {} values, expected {out_len}", out.len());
    }
    run(packed, call, SyncPtr(out.as_mut_ptr()));
    Ok(())
}

/// [`forward`] into a new buffer, which is not zeroed first: the kernels write every element
/// (zeroing the outputs of one frame took about 2 ms).
fn forward_new(packed: &PackedConv, call: Call) -> Result<Vec<f32>> {
    let len = check(packed, call)?;
    let mut out: Vec<std::mem::MaybeUninit<f32>> = Vec::with_capacity(len);
    // SAFETY: MaybeUninit elements need no initialisation.
    unsafe { out.set_len(len) };
    run(packed, call, SyncPtr(out.as_mut_ptr().cast()));
    let mut out = std::mem::ManuallyDrop::new(out);
    // SAFETY: `run` wrote all `len` floats (every output channel, row and column of every
    // image); the allocation is the one `out` owned, with its capacity.
    Ok(unsafe { Vec::from_raw_parts(out.as_mut_ptr().cast(), len, out.capacity()) })
}

/// The output length of a call, after checking the input and residual sizes.
fn check(packed: &PackedConv, call: Call) -> Result<usize> {
    let Call {
        x,
        n,
        h,
        w,
        plane,
        residual,
        ..
    } = call;
    let shape = packed.shape;
    let (ho, wo) = shape.out_hw(h, w)?;
    let (cin, cout) = (shape.cin, shape.cout);
    if plane < h * w {
        bail!("conv input planes of {plane} floats cannot hold {h}×{w}");
    }
    if x.len() != n * cin * plane {
        bail!(
            "conv input has {} values, expected {n}×{cin} planes of {plane} ({h}×{w})",
            x.len()
        );
    }
    let out_len = n * cout * ho * wo;
    if residual.is_some_and(|r| r.len() != out_len) {
        bail!("conv residual size does not match {n}×{cout}×{ho}×{wo}");
    }
    Ok(out_len)
}

/// The kernels of this module, one of which runs each call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kernel {
    Winograd4,
    Channels,
    Strided,
    Sampled,
    Direct,
}

/// The kernel that runs a call of `shape` on `n` images of h × w: each where it was measured
/// faster than those after it (see their modules).
fn kernel(shape: &ConvShape, n: usize, h: usize, w: usize) -> Kernel {
    let strided = strided::covers(shape);
    if winograd4::covers(shape) {
        Kernel::Winograd4
    } else if strided && strided::tiles(shape, h, w) >= strided::OVER_CHANNELS_TILES {
        Kernel::Strided
    } else if channels::covers(shape) && channels::runs(shape, n, h, w) {
        Kernel::Channels
    } else if strided {
        Kernel::Strided
    } else if sampled_hw(shape, h, w).is_some() {
        Kernel::Sampled
    } else {
        Kernel::Direct
    }
}

/// Run the layer into `out` (n × cout × ho × wo floats, sizes checked), writing every element.
fn run(packed: &PackedConv, call: Call, out: SyncPtr) {
    let scratch = |f: &dyn Fn(&mut Vec<f32>)| {
        let mut buf = SCRATCH.with(|s| std::mem::take(&mut *s.borrow_mut()));
        f(&mut buf);
        SCRATCH.with(|s| *s.borrow_mut() = buf);
    };
    let kernel = kernel(&packed.shape, call.n, call.h, call.w);
    assert!(
        !call.hwc || kernel == Kernel::Direct,
        "only the direct kernel writes (h, w, C)"
    );
    // Planes spaced apart are read as they lie by the strided kernel and the direct kernel's
    // bands (which copy their rows anyway); for the others they are closed up first.
    let spaced = call.plane != call.h * call.w;
    let reads_spaced = match kernel {
        Kernel::Strided | Kernel::Winograd4 => true,
        Kernel::Direct => packed.shape.kernel != 1,
        _ => false,
    };
    if spaced && !reads_spaced {
        let hw = call.h * call.w;
        let mut planes = SPACED.with(|s| std::mem::take(&mut *s.borrow_mut()));
        close_up_planes(call.x, call.plane, hw, &mut planes);
        let compact = Call {
            x: &planes,
            plane: hw,
            ..call
        };
        run(packed, compact, out);
        SPACED.with(|s| *s.borrow_mut() = planes);
        return;
    }
    match kernel {
        Kernel::Channels => {
            let weights = packed
                .channels
                .get_or_init(|| channels::ChannelWeights::new(packed));
            channels::forward(&packed.shape, weights, &packed.bias, call, out);
        }
        Kernel::Strided => {
            let weights = packed
                .minimal
                .get_or_init(|| strided::MinimalWeights::new(packed));
            strided::forward(packed, strided::STRIDE_2, weights, call, out);
        }
        Kernel::Winograd4 => {
            let weights = packed
                .minimal
                .get_or_init(|| strided::MinimalWeights::transformed(packed, winograd4::gt));
            strided::forward(packed, winograd4::F4X4, weights, call, out);
        }
        Kernel::Sampled => scratch(&|buf| sampled_1x1(packed, call, out, buf)),
        Kernel::Direct => direct(packed, packed.shape, call, out),
    }
}

/// Planes of `hw` floats that lie `plane` (≥ hw) floats apart in `x` (a whole number of them),
/// closed up into `out`.
pub fn close_up_planes(x: &[f32], plane: usize, hw: usize, out: &mut Vec<f32>) {
    out.clear();
    out.extend(x.chunks_exact(plane).flat_map(|p| &p[..hw]));
}

/// Floats of one image's sampled input (1 MiB) up to which a 1×1 stride-2 layer runs on
/// [`sampled_1x1`].
const SAMPLED_FLOATS: usize = 256 * 1024;

/// Floats of sampled input (256 KiB) up to which [`sampled_1x1`] samples on one thread.
const SERIAL_SAMPLE_FLOATS: usize = 64 * 1024;

/// The output size of a call that [`sampled_1x1`] runs: a 1×1 stride-2 layer whose output rows
/// are not a whole number of NV-vector tiles (20 and 40 pixels in the `default` preset: the row
/// tiles used 83 % of a row's lanes, or ended on a one-vector tile) and whose sampled input is
/// small; None for the rest.
fn sampled_hw(shape: &ConvShape, h: usize, w: usize) -> Option<(usize, usize)> {
    let (ho, wo) = shape.out_hw(h, w).ok()?;
    (shape.kernel == 1
        && shape.stride == 2
        && wo % (NV * LANES) != 0
        && shape.cin * ho * wo <= SAMPLED_FLOATS)
        .then_some((ho, wo))
}

/// A 1×1 stride-2 layer as a 1×1 stride-1 layer on its sampled pixels `x[ci][2y][2x]`, each
/// image's channels laid out in `buf` as planes of ho·wo in the output's own pixel order: the
/// direct kernel reads such planes in place as one long row per image, so its tiles run across
/// the ends of the output rows and no lane is left unused but at the end of the image.
fn sampled_1x1(packed: &PackedConv, call: Call, dst: SyncPtr, buf: &mut Vec<f32>) {
    let (h, w) = (call.h, call.w);
    let (ho, wo) = sampled_hw(&packed.shape, h, w).expect("the caller checked");
    let pixels = ho * wo;
    buf.resize(call.n * packed.shape.cin * pixels, 0.0);
    let sample = |(d, src): (&mut [f32], &[f32])| {
        for (y, out) in d.chunks_exact_mut(wo).enumerate() {
            even_samples(&src[2 * y * w..][..w], out);
        }
    };
    // A small sampling runs on the calling thread: 64 → 96 at 40² (25,600 floats) took 0.052
    // ms in all against 0.058 with the sampling spread over the pool (interleaved calls).
    if buf.len() <= SERIAL_SAMPLE_FLOATS {
        buf.chunks_mut(pixels)
            .zip(call.x.chunks(h * w))
            .for_each(sample);
    } else {
        buf.par_chunks_mut(pixels)
            .zip(call.x.par_chunks(h * w))
            .for_each(sample);
    }
    let shape = ConvShape {
        stride: 1,
        ..packed.shape
    };
    let call = Call {
        x: buf,
        h: 1,
        w: pixels,
        plane: pixels,
        ..call
    };
    direct(packed, shape, call, dst);
}

/// `out[x] = row[2x]` for every x of `out` (⌈row.len() / 2⌉ of them). Eight at a time where
/// the CPU has AVX2: `default`'s 32 → 64 1×1 stride 2 at 80² took 0.086 ms against 0.090 with
/// `step_by(2)`'s one value at a time, its 64 → 96 at 40² 0.052 against 0.054 (medians of 15
/// interleaved runs of 1,001 and 2,001 calls).
fn even_samples(row: &[f32], out: &mut [f32]) {
    let mut x = 0;
    #[cfg(target_arch = "x86_64")]
    if winograd::avx2() {
        let whole = (row.len() / (2 * LANES)).min(out.len() / LANES);
        // SAFETY: the `whole` blocks read row[..16·whole] and write out[..8·whole].
        unsafe { even_samples_avx2(row.as_ptr(), out.as_mut_ptr(), whole) };
        x = whole * LANES;
    }
    for (o, v) in out[x..].iter_mut().zip(row[2 * x..].iter().step_by(2)) {
        *o = *v;
    }
}

/// `out[i] = src[2i]` for i < 8·blocks.
///
/// # Safety
/// `src` holds 16·blocks floats, `out` 8·blocks.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn even_samples_avx2(src: *const f32, out: *mut f32, blocks: usize) {
    use std::arch::x86_64::*;
    for b in 0..blocks {
        let v0 = _mm256_loadu_ps(src.add(16 * b));
        let v1 = _mm256_loadu_ps(src.add(16 * b + LANES));
        // Samples 0, 1, 4, 5 | 2, 3, 6, 7, then the middle two 64-bit lanes swapped.
        let evens = _mm256_shuffle_ps::<0x88>(v0, v1);
        let ordered = _mm256_permute4x64_pd::<0xD8>(_mm256_castps_pd(evens));
        _mm256_storeu_ps(out.add(LANES * b), _mm256_castpd_ps(ordered));
    }
}

/// [`forward`] on the direct kernel, for any supported shape: `packed`'s weights as a layer of
/// `shape` (its own, or the stride-1 view of [`sampled_1x1`]).
/// Whether the direct kernel reads a layer's h × w input in place as one long row per image:
/// a 1×1 stride-1 layer on planes of whole vectors that are not 4K-aliased.
fn one_long_row(shape: &ConvShape, h: usize, w: usize) -> bool {
    shape.kernel == 1 && shape.stride == 1 && (h * w) % LANES == 0 && !aliased(h * w)
}

fn direct(packed: &PackedConv, shape: ConvShape, call: Call, dst: SyncPtr) {
    let Call {
        x,
        n,
        h,
        w,
        residual,
        relu,
        ..
    } = call;
    let (cin, cout) = (shape.cin, shape.cout);
    // A 1×1 stride-1 layer read in place is one long row per image, so no vector is wasted on
    // the end of each row (a third of a 20 × 20 map's lanes were); tasks split that row.
    let (h, w) = if one_long_row(&shape, h, w) {
        (1, h * w)
    } else {
        (h, w)
    };
    let (ho, wo) = shape.out_hw(h, w).expect("checked by forward");
    let prep = Prep::new(&shape, h, w, ho, wo);
    let vectors = wo.div_ceil(LANES);
    // Per run of NV vectors: its first vector, and its tiles for blocks of NJ and NJ_NARROW
    // channels.
    let tiles: Vec<(usize, TileFn, TileFn)> = (0..vectors)
        .step_by(NV)
        .map(|v0| {
            let v = (vectors - v0).min(NV);
            (
                v0,
                tile_fn(shape.kernel, shape.stride, v, NJ),
                tile_fn(shape.kernel, shape.stride, v, NJ_NARROW),
            )
        })
        .collect();
    let taps = shape.taps();
    let res = residual.map_or(std::ptr::null(), <[f32]>::as_ptr) as usize;
    assert!(
        !call.hwc || (prep.direct && ho == 1 && res == 0),
        "a (h, w, C) output only of a flattened image read in place, without a residual"
    );
    // Loop order over a row's tiles. Tiles outer, channel blocks inner: the tile's input
    // (cin × k rows × 18 floats) stays in L1 while the packed weights stream from L2, which
    // suits few output channels (the stem's 32). Blocks outer, tiles inner: a block's weights
    // stay in L1 while the input streams from L2, and the stores run along the rows of 4 or 6
    // channels instead of striding over every output plane, planes that share a few cache sets
    // when they are a multiple of 4 KB apart (`paper`'s 128 → 512 at 256² ran 1.15× faster,
    // its 64 → 128 1.17×; small maps gain nothing).
    let blocks_outer = cout >= 64 && ho * wo >= 64 * 64;
    // Output row y of image img over input channels `pass` (all of them unless the band path
    // splits them), whose first prepared input row is at `row_src` (laid out as `p`). The first
    // pass adds the bias and the residual, later ones add what the earlier ones stored, the last
    // applies the ReLU.
    // The tiles store into the output itself, or with `piece` (a buffer's address and the
    // pixel at its start) into a buffer of cout rows of HWC_PIXELS.
    let row = |img: usize,
               y: usize,
               row_src: *const f32,
               p: Prep,
               tiles: &[(usize, TileFn, TileFn)],
               pass: std::ops::Range<usize>,
               piece: Option<(usize, usize)>| {
        let (first, last) = (pass.start == 0, pass.end == cin);
        let run = |v0: usize, tile: TileFn, (co, width): (usize, usize)| {
            let x0 = v0 * LANES;
            let at = ((img * cout + co) * ho + y) * wo + x0;
            // SAFETY (all pointers): channels co.., row y, pixels x0.. of image img, or of the
            // piece that holds them.
            let (out, stride) = match piece {
                None => (unsafe { dst.get().add(at) }, ho * wo),
                Some((buf, start)) => (
                    unsafe { (buf as *mut f32).add(co * HWC_PIXELS + x0 - start) },
                    HWC_PIXELS,
                ),
            };
            let e = Epilogue {
                out,
                residual: if !first {
                    out
                } else if res == 0 {
                    std::ptr::null()
                } else {
                    unsafe { (res as *const f32).add(at) }
                },
                bias: if first {
                    unsafe { packed.bias.as_ptr().add(co) }
                } else {
                    NO_BIAS.as_ptr()
                },
                stride,
                channels: cout - co,
                pixels: (wo - x0).min(NV * LANES),
                relu: relu && last,
            };
            let wts = unsafe {
                packed
                    .weights
                    .as_ptr()
                    .add((co * cin + pass.start * width) * taps)
            };
            // SAFETY: the prepared rows hold every tap of output row y for the pass's channels,
            // with wq ≥ 8·vectors + (k−1)/s columns per phase, which covers every load of every
            // tile; this task alone writes row y of image img.
            unsafe { tile(row_src.add(x0), p, pass.len(), wts, e) };
        };
        let tile = |v0, wide, narrow, block: (usize, usize)| {
            run(v0, if block.1 == NJ { wide } else { narrow }, block)
        };
        if blocks_outer {
            for &block in &packed.blocks {
                for &(v0, wide, narrow) in tiles {
                    tile(v0, wide, narrow, block);
                }
            }
        } else {
            for &(v0, wide, narrow) in tiles {
                for &block in &packed.blocks {
                    tile(v0, wide, narrow, block);
                }
            }
        }
    };
    if prep.direct {
        // Tiles per task: all of a row, or 64-pixel pieces of a flattened image.
        const PIECE_TILES: usize = HWC_PIXELS / (NV * LANES);
        let chunk = if ho == 1 { PIECE_TILES } else { tiles.len() };
        let pieces = tiles.len().div_ceil(chunk);
        (0..n * ho * pieces).into_par_iter().for_each(|t| {
            let (r, c) = (t / pieces, t % pieces);
            let (img, y) = (r / ho, r % ho);
            let mine = &tiles[c * chunk..((c + 1) * chunk).min(tiles.len())];
            // SAFETY: row y of image img of the input itself.
            let row_src = unsafe { x.as_ptr().add(img * cin * h * w + y * w) };
            if !call.hwc {
                row(img, y, row_src, prep, mine, 0..cin, None);
                return;
            }
            // The piece's channels into a buffer in L1, then turned into the output's pixels.
            PIECE.with(|b| {
                let buf = &mut *b.borrow_mut();
                buf.resize(cout * HWC_PIXELS, 0.0);
                let start = mine[0].0 * LANES;
                let pixels = (wo - start).min(HWC_PIXELS);
                let at = Some((buf.as_mut_ptr() as usize, start));
                row(img, y, row_src, prep, mine, 0..cin, at);
                // SAFETY: pixels start.. of image img, all channels, which this task alone
                // writes.
                let d = unsafe {
                    std::slice::from_raw_parts_mut(
                        dst.get().add((img * wo + start) * cout),
                        pixels * cout,
                    )
                };
                crate::hwc::piece(buf, HWC_PIXELS, cout, d);
            });
        });
        return;
    }
    // Bands of output rows, each preparing its own input rows into a buffer that stays in L2
    // (preparing the whole image first sent it through memory twice: 10 MB for the stem).
    // Where one output row of all input channels would take more than PASS_FLOATS, the input
    // channels go in passes, each adding to what the last stored: the 160-channel stem at 1024²
    // needed 2 MB a row, and ran 1.19× faster in four passes of 40 channels (1.15× in eleven of
    // 15).
    let phases = prep.image / (cin * prep.plane);
    let halo = shape.kernel - prep.row_step.min(shape.kernel);
    let per_channel_row = phases * prep.wq;
    let passes = (cin * per_channel_row * shape.kernel).div_ceil(PASS_FLOATS);
    let pass_len = cin.div_ceil(passes);
    let per_row = pass_len * per_channel_row;
    let mut band = ((BAND_FLOATS / per_row).saturating_sub(halo) / prep.row_step)
        .clamp(1, ho.div_ceil(8).max(1));
    // A few bands are shared evenly between the threads (7 bands of 3 of a 20-row map kept one
    // thread idle for a seventh of the call; 10 of 2 ran it 1.1× faster).
    let threads = rayon::current_num_threads();
    if n * ho.div_ceil(band) < 16 * threads {
        while band > 1 && n * ho.div_ceil(band) % threads != 0 {
            band -= 1;
        }
    }
    let rows_b = (band - 1) * prep.row_step + shape.kernel;
    let plane_b = plane_len(rows_b * prep.wq);
    let prep_b = Prep {
        plane: plane_b,
        image: pass_len * phases * plane_b,
        ..prep
    };
    let bands = ho.div_ceil(band);
    (0..n * bands).into_par_iter().for_each(|t| {
        let (img, y0) = (t / bands, t % bands * band);
        let y1 = (y0 + band).min(ho);
        let r0 = y0 * prep.row_step;
        let rows = r0..r0 + (y1 - 1 - y0) * prep.row_step + shape.kernel;
        BAND.with(|b| {
            let buf = &mut *b.borrow_mut();
            buf.resize(prep_b.image + 16, 0.0);
            // Planes start on cache lines.
            let off = (64 - buf.as_ptr() as usize % 64) % 64 / std::mem::size_of::<f32>();
            let buf = &mut buf[off..off + prep_b.image];
            for c0 in (0..cin).step_by(pass_len) {
                let pass = c0..(c0 + pass_len).min(cin);
                let channels = pass.clone().map(|ci| call.channel(cin, img, ci));
                for (d, src) in buf.chunks_mut(phases * plane_b).zip(channels) {
                    prepare_rows(&shape, src, h, w, prep_b, rows.clone(), d);
                }
                for y in y0..y1 {
                    // SAFETY: prepared row (y − y0)·row_step of the band, inside the buffer.
                    let row_src = unsafe { buf.as_ptr().add((y - y0) * prep.row_step * prep.wq) };
                    row(img, y, row_src, prep_b, &tiles, pass.clone(), None);
                }
            }
        });
    });
}

/// The bias of every pass over input channels after the first.
static NO_BIAS: [f32; NJ] = [0.0; NJ];

/// `col[(ci·k + ky)·k + kx][y·wo + x] = x[ci][y·s + ky − p][x·s + kx − p]` (zero outside).
fn im2col(shape: &ConvShape, x: &[f32], h: usize, w: usize, ho: usize, wo: usize, col: &mut [f32]) {
    let (k, s, p) = (shape.kernel, shape.stride, shape.pad);
    let pixels = ho * wo;
    // One task per input channel (its k² rows of col).
    col.par_chunks_mut(k * k * pixels)
        .zip(x.par_chunks(h * w))
        .for_each(|(dst, plane)| {
            for (t, dst) in dst.chunks_exact_mut(pixels).enumerate() {
                let (ky, kx) = (t / k, t % k);
                // Output columns whose input column x·s + kx − p lies in 0..w.
                let x0 = p.saturating_sub(kx).div_ceil(s).min(wo);
                let x1 = (w + p).saturating_sub(kx).div_ceil(s).clamp(x0, wo);
                for (y, d) in dst.chunks_exact_mut(wo).enumerate() {
                    let Some(iy) = (y * s + ky).checked_sub(p).filter(|&iy| iy < h) else {
                        d.fill(0.0);
                        continue;
                    };
                    d[..x0].fill(0.0);
                    d[x1..].fill(0.0);
                    if x0 < x1 {
                        let src = &plane[iy * w + x0 * s + kx - p..];
                        for (e, v) in d[x0..x1].iter_mut().zip(src.iter().step_by(s)) {
                            *e = *v;
                        }
                    }
                }
            }
        });
}

/// The inverse scatter of [`im2col`]: `gx[ci][iy][ix] += col[…]`.
fn col2im(
    shape: &ConvShape,
    col: &[f32],
    h: usize,
    w: usize,
    ho: usize,
    wo: usize,
    gx: &mut [f32],
) {
    let (k, s, p) = (shape.kernel, shape.stride, shape.pad);
    let pixels = ho * wo;
    gx.par_chunks_mut(h * w)
        .enumerate()
        .for_each(|(ci, plane)| {
            plane.fill(0.0);
            for ky in 0..k {
                for kx in 0..k {
                    let src = &col[((ci * k + ky) * k + kx) * pixels..][..pixels];
                    for y in 0..ho {
                        let Some(iy) = (y * s + ky).checked_sub(p).filter(|&iy| iy < h) else {
                            continue;
                        };
                        for xx in 0..wo {
                            if let Some(ix) = (xx * s + kx).checked_sub(p).filter(|&ix| ix < w) {
                                plane[iy * w + ix] += src[y * wo + xx];
                            }
                        }
                    }
                }
            }
        });
}

/// `dst (m×n) = [dst +] lhs (m×k) · rhs (k×n)`, each given by (row stride, column stride).
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_strides: (usize, usize),
    accumulate: bool,
    lhs: &[f32],
    lhs_strides: (usize, usize),
    rhs: &[f32],
    rhs_strides: (usize, usize),
) {
    let last = |(rs, cs): (usize, usize), r: usize, c: usize| (r - 1) * rs + (c - 1) * cs;
    assert!(m > 0 && n > 0 && k > 0);
    assert!(last(dst_strides, m, n) < dst.len());
    assert!(last(lhs_strides, m, k) < lhs.len());
    assert!(last(rhs_strides, k, n) < rhs.len());
    // SAFETY: the asserts above keep every element gemm touches inside the slices.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            dst_strides.1 as isize,
            dst_strides.0 as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_strides.1 as isize,
            lhs_strides.0 as isize,
            rhs.as_ptr(),
            rhs_strides.1 as isize,
            rhs_strides.0 as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::Rayon(0),
        )
    }
}

/// dL/dW = Σ_images dY (cout × P) · im2col(X)ᵀ (P × cin·k²).
pub fn grad_weight(
    shape: &ConvShape,
    x: &[f32],
    dy: &[f32],
    n: usize,
    h: usize,
    w: usize,
) -> Result<Vec<f32>> {
    let (ho, wo) = shape.out_hw(h, w)?;
    let (pixels, kdim) = (ho * wo, shape.cin * shape.taps());
    let mut gw = vec![0.0; shape.cout * kdim];
    let mut col = vec![0.0; kdim * pixels];
    for img in 0..n {
        im2col(
            shape,
            &x[img * shape.cin * h * w..][..shape.cin * h * w],
            h,
            w,
            ho,
            wo,
            &mut col,
        );
        let dyi = &dy[img * shape.cout * pixels..][..shape.cout * pixels];
        matmul(
            shape.cout,
            kdim,
            pixels,
            &mut gw,
            (kdim, 1),
            img > 0,
            dyi,
            (pixels, 1),
            &col,
            (1, pixels),
        );
    }
    Ok(gw)
}

/// dL/dX = col2im(Wᵀ (cin·k² × cout) · dY (cout × P)) for each image.
pub fn grad_input(
    shape: &ConvShape,
    weight: &[f32],
    dy: &[f32],
    n: usize,
    h: usize,
    w: usize,
) -> Result<Vec<f32>> {
    let (ho, wo) = shape.out_hw(h, w)?;
    let (pixels, kdim) = (ho * wo, shape.cin * shape.taps());
    let mut gx = vec![0.0; n * shape.cin * h * w];
    let mut col = vec![0.0; kdim * pixels];
    for img in 0..n {
        let dyi = &dy[img * shape.cout * pixels..][..shape.cout * pixels];
        matmul(
            kdim,
            pixels,
            shape.cout,
            &mut col,
            (pixels, 1),
            false,
            weight,
            (1, kdim),
            dyi,
            (pixels, 1),
        );
        col2im(
            shape,
            &col,
            h,
            w,
            ho,
            wo,
            &mut gx[img * shape.cin * h * w..][..shape.cin * h * w],
        );
    }
    Ok(gx)
}

fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        bail!("{what}: expected f32 storage, got {:?}", s.dtype());
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => bail!("{what}: tensor is not contiguous"),
    }
}

fn dims4(l: &Layout, what: &str) -> Result<(usize, usize, usize, usize)> {
    match l.shape().dims() {
        &[n, c, h, w] => Ok((n, c, h, w)),
        d => bail!("{what}: expected a 4-d tensor, got shape {d:?}"),
    }
}

/// The trainable convolution: forward on our kernel, backward on [`grad_input`] and
/// [`grad_weight`].
struct ConvOp {
    stride: usize,
    pad: usize,
}

impl ConvOp {
    fn shape(&self, w: &Layout) -> Result<ConvShape> {
        let (cout, cin, kh, kw) = dims4(w, "conv weight")?;
        if kh != kw {
            bail!("conv weight: kernel {kh}×{kw} is not square");
        }
        Ok(ConvShape {
            cin,
            cout,
            kernel: kh,
            stride: self.stride,
            pad: self.pad,
        })
    }
}

impl CustomOp2 for ConvOp {
    fn name(&self) -> &'static str {
        "osis-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let shape = self.shape(l2)?;
        let (n, c, h, w) = dims4(l1, "conv input")?;
        if c != shape.cin {
            bail!(
                "conv input has {c} channels, the weight expects {}",
                shape.cin
            );
        }
        let packed = PackedConv::new(shape, f32_slice(s2, l2, "conv weight")?, None);
        let (ho, wo) = shape.out_hw(h, w)?;
        let call = Call {
            x: f32_slice(s1, l1, "conv input")?,
            n,
            h,
            w,
            plane: h * w,
            residual: None,
            relu: false,
            hwc: false,
        };
        let out = forward_new(&packed, call)?;
        Ok((CpuStorage::F32(out), Shape::from((n, shape.cout, ho, wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (_, _, h, wd) = x.dims4()?;
        let gx = dy.apply_op2_no_bwd(
            w,
            &GradInputOp {
                stride: self.stride,
                pad: self.pad,
                h,
                w: wd,
            },
        )?;
        let gw = x.apply_op2_no_bwd(
            &dy,
            &GradWeightOp {
                stride: self.stride,
                pad: self.pad,
                w_shape: w.dims4()?,
            },
        )?;
        Ok((Some(gx), Some(gw)))
    }
}

struct GradInputOp {
    stride: usize,
    pad: usize,
    h: usize,
    w: usize,
}

impl CustomOp2 for GradInputOp {
    fn name(&self) -> &'static str {
        "osis-conv2d-grad-input"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let shape = ConvOp {
            stride: self.stride,
            pad: self.pad,
        }
        .shape(l2)?;
        let (n, ..) = dims4(l1, "conv output gradient")?;
        let dy = f32_slice(s1, l1, "conv output gradient")?;
        let gx = grad_input(
            &shape,
            f32_slice(s2, l2, "conv weight")?,
            dy,
            n,
            self.h,
            self.w,
        )?;
        Ok((
            CpuStorage::F32(gx),
            Shape::from((n, shape.cin, self.h, self.w)),
        ))
    }
}

struct GradWeightOp {
    stride: usize,
    pad: usize,
    w_shape: (usize, usize, usize, usize),
}

impl CustomOp2 for GradWeightOp {
    fn name(&self) -> &'static str {
        "osis-conv2d-grad-weight"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (cout, cin, k, _) = self.w_shape;
        let shape = ConvShape {
            cin,
            cout,
            kernel: k,
            stride: self.stride,
            pad: self.pad,
        };
        let (n, _, h, w) = dims4(l1, "conv input")?;
        let gw = grad_weight(
            &shape,
            f32_slice(s1, l1, "conv input")?,
            f32_slice(s2, l2, "conv output gradient")?,
            n,
            h,
            w,
        )?;
        Ok((CpuStorage::F32(gw), Shape::from(self.w_shape)))
    }
}

fn ours(x: &Tensor, shape: &ConvShape) -> bool {
    shape.supported() && x.dtype() == DType::F32 && x.device().is_cpu()
}

/// `x` (N, Cin, H, W) ⋆ `w` (Cout, Cin, k, k), differentiable. Runs on this module's kernels where
/// they cover the shape, dtype and device, on candle's conv otherwise.
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, pad: usize) -> Result<Tensor> {
    let (cout, cin, kh, kw) = w.dims4()?;
    let shape = ConvShape {
        cin,
        cout,
        kernel: kh,
        stride,
        pad,
    };
    if kh == kw && w.dtype() == DType::F32 && ours(x, &shape) {
        x.contiguous()?
            .apply_op2(&w.contiguous()?, ConvOp { stride, pad })
    } else {
        x.conv2d(w, pad, stride, 1, 1)
    }
}

/// An inference convolution with its bias (batch-norm folded in), an optional residual add and
/// an optional ReLU fused into one pass; no gradient.
#[derive(Clone, Debug)]
pub struct FusedConv {
    packed: Arc<PackedConv>,
}

impl FusedConv {
    /// `None` when the kernels do not cover this shape or dtype (the caller keeps candle's conv).
    pub fn new(shape: ConvShape, weight: &Tensor, bias: Option<&Tensor>) -> Result<Option<Self>> {
        if !shape.supported() || weight.dtype() != DType::F32 || !weight.device().is_cpu() {
            return Ok(None);
        }
        let w = weight.flatten_all()?.to_vec1::<f32>()?;
        let b = bias
            .map(|b| b.flatten_all()?.to_vec1::<f32>())
            .transpose()?;
        Ok(Some(Self {
            packed: Arc::new(PackedConv::new(shape, &w, b.as_deref())),
        }))
    }

    pub fn shape(&self) -> ConvShape {
        self.packed.shape
    }

    /// `relu?(conv(x) + bias + residual?)` of a borrowed (n, cin, h, w) buffer, read in place,
    /// into `out`, resized to the output (a buffer reused from frame to frame keeps its size,
    /// so nothing is allocated or zeroed). Returns the output's dims.
    pub fn run_into(
        &self,
        x: &[f32],
        dims: Dims,
        residual: Option<&[f32]>,
        relu: bool,
        out: &mut Vec<f32>,
    ) -> Result<Dims> {
        self.run_into_planes(x, dims, dims.2 * dims.3, residual, relu, out)
    }

    /// [`Self::run_into`] of an input whose channel planes lie `plane` (≥ h·w) floats apart:
    /// `x` holds n·cin of them. The BEV input is laid out so, because planes a multiple of 4 KiB
    /// apart slow down the voxelization's adds (see [`crate::bev::PLANE_PAD`]).
    pub fn run_into_planes(
        &self,
        x: &[f32],
        dims: Dims,
        plane: usize,
        residual: Option<&[f32]>,
        relu: bool,
        out: &mut Vec<f32>,
    ) -> Result<Dims> {
        let (n, _, h, w) = dims;
        let out_dims = self.sized_output(dims, out)?;
        forward(&self.packed, x, n, (h, w), plane, residual, relu, out)?;
        Ok(out_dims)
    }

    /// A call's start: the call noted (see [`record`]), its channels checked, and `out`
    /// resized to its output (kept where it has that size already, so nothing is zeroed).
    /// Returns the output's dims.
    fn sized_output(&self, dims: Dims, out: &mut Vec<f32>) -> Result<Dims> {
        let (n, c, h, w) = dims;
        let shape = self.packed.shape;
        note_call(shape, dims);
        if c != shape.cin {
            bail!(
                "conv input has {c} channels, the layer expects {}",
                shape.cin
            );
        }
        let (ho, wo) = shape.out_hw(h, w)?;
        let len = n * shape.cout * ho * wo;
        if out.len() != len {
            out.clear();
            out.resize(len, 0.0);
        }
        Ok((n, shape.cout, ho, wo))
    }

    /// [`Self::run_into`] without a residual, its output laid out (n, ho, wo, cout), each
    /// pixel's channels contiguous (the returned dims are still (n, cout, ho, wo)). A 1×1
    /// stride-1 layer the direct kernel reads in place as one long row writes it so itself,
    /// each task's 64 pixels of every channel into a buffer in L1 and then turned into the
    /// output's pixels; any other layer runs as usual into `turned` (the caller's, reused),
    /// and its output is turned after. The `default` point map (32 → 64 channels at 80²):
    /// turned after the call, the turn took 0.376 ms of a frame on this 2-core Zen (the
    /// median of 180 frames).
    pub fn run_into_hwc(
        &self,
        x: &[f32],
        dims: Dims,
        relu: bool,
        out: &mut Vec<f32>,
        turned: &mut Vec<f32>,
    ) -> Result<Dims> {
        let (n, _, h, w) = dims;
        let shape = self.packed.shape;
        if !(one_long_row(&shape, h, w) && kernel(&shape, n, h, w) == Kernel::Direct) {
            let got @ (_, c, ho, wo) = self.run_into(x, dims, None, relu, turned)?;
            crate::hwc::images_to_hwc(turned, c, ho * wo, out);
            return Ok(got);
        }
        let out_dims = self.sized_output(dims, out)?;
        let call = Call {
            x,
            n,
            h,
            w,
            plane: h * w,
            residual: None,
            relu,
            hwc: true,
        };
        check(&self.packed, call)?;
        run(&self.packed, call, SyncPtr(out.as_mut_ptr()));
        Ok(out_dims)
    }

    /// `relu?(conv(x) + bias + residual?)`; `x` (and the residual) must be f32 on the CPU.
    pub fn apply(&self, x: &Tensor, residual: Option<&Tensor>, relu: bool) -> Result<Tensor> {
        let x = x.contiguous()?;
        RECORDING.with(|r| -> Result<()> {
            if let Some(calls) = r.borrow_mut().as_mut() {
                let (n, _, h, w) = x.dims4()?;
                calls.push(ConvCall {
                    shape: self.shape(),
                    n,
                    h,
                    w,
                });
            }
            Ok(())
        })?;
        match residual {
            None => x.apply_op1_no_bwd(&Fused { conv: self, relu }),
            Some(r) => x.apply_op2_no_bwd(&r.contiguous()?, &Fused { conv: self, relu }),
        }
    }
}

struct Fused<'a> {
    conv: &'a FusedConv,
    relu: bool,
}

impl Fused<'_> {
    fn run(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        residual: Option<(&CpuStorage, &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let shape = self.conv.packed.shape;
        let (n, c, h, w) = dims4(l1, "conv input")?;
        if c != shape.cin {
            bail!(
                "conv input has {c} channels, the layer expects {}",
                shape.cin
            );
        }
        let (ho, wo) = shape.out_hw(h, w)?;
        let out_shape = Shape::from((n, shape.cout, ho, wo));
        let r = match residual {
            Some((s, l)) => {
                if l.shape() != &out_shape {
                    bail!(
                        "residual has shape {:?}, the conv output {:?}",
                        l.shape(),
                        out_shape
                    );
                }
                Some(f32_slice(s, l, "residual")?)
            }
            None => None,
        };
        let call = Call {
            x: f32_slice(s1, l1, "conv input")?,
            n,
            h,
            w,
            plane: h * w,
            residual: r,
            relu: self.relu,
            hwc: false,
        };
        let out = forward_new(&self.conv.packed, call)?;
        Ok((CpuStorage::F32(out), out_shape))
    }
}

impl CustomOp1 for Fused<'_> {
    fn name(&self) -> &'static str {
        "osis-fused-conv2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run(s, l, None)
    }
}

impl CustomOp2 for Fused<'_> {
    fn name(&self) -> &'static str {
        "osis-fused-conv2d-residual"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run(s1, l1, Some((s2, l2)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        let mut rng = crate::rng::SplitMix64::new(seed);
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
    }

    /// max |a − b| / max |b|.
    fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let m = b
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        d / m.max(1e-12)
    }

    const CASES: &[(usize, usize, usize, usize, usize, usize, usize)] = &[
        // (n, cin, cout, h, w, k, s)
        (1, 3, 5, 9, 13, 3, 1),
        (2, 7, 4, 16, 16, 3, 2),
        (1, 6, 9, 15, 11, 3, 2),
        (2, 5, 8, 10, 21, 1, 1),
        (1, 4, 6, 12, 17, 1, 2),
        (1, 24, 32, 20, 20, 3, 1),
        (1, 16, 21, 7, 40, 3, 1),
        // Rows wide enough that a band holds fewer output rows than the clamp allows.
        (1, 24, 8, 64, 320, 3, 2),
        // 128 × 8 = 1024 floats per plane: the 4K-aliasing slack, on a 1×1 layer.
        (1, 2, 3, 128, 8, 1, 1),
        // 1×1 on planes of whole vectors: read in place as one row per image, split in pieces.
        (2, 5, 7, 6, 12, 1, 1),
        (1, 9, 13, 20, 20, 1, 1),
        // 3×3 stride 2 with short output rows (20 × 20 out, as the `default` preset's
        // 64 → 96), and a 7 × 5 output.
        (1, 64, 96, 40, 40, 3, 2),
        (1, 5, 7, 13, 9, 3, 2),
        // Rows so long that the input channels go in passes (51 + 50; 150 + 150 on the 1×1),
        // each pass adding to what the last stored; blocks of 6 and 4 channels, padded ones.
        (2, 101, 10, 5, 600, 3, 2),
        (1, 300, 2, 3, 1024, 1, 2),
        // A 1×1 stride-2 layer on the bands (16-pixel output rows) from rows of odd width.
        (1, 3, 5, 6, 31, 1, 2),
        // Maps of ≥ 64² outputs and ≥ 64 channels, whose rows run channel blocks outer.
        (1, 5, 70, 64, 64, 1, 1),
        (1, 3, 64, 128, 130, 3, 2),
        // 3×3 stride 2 with channels enough for the strided kernel, on rows of whole tiles.
        (1, 32, 64, 32, 64, 3, 2),
        // 1×1 stride 2 on sampled pixels in one row (outputs not a whole number of tiles
        // wide): 20 × 20 out with 2 images, and 9 × 6 (above), sampled on one thread; 200
        // channels of 20 × 20, sampled on the pool.
        (2, 16, 10, 40, 40, 1, 2),
        (1, 200, 12, 40, 40, 1, 2),
    ];

    #[test]
    fn im2col_matches_its_definition() {
        // Every supported kernel, stride and padding, on maps from one pixel up, odd and even.
        for (k, pads) in [(1, 0..1), (3, 0..3)] {
            for pad in pads {
                for stride in 1..=2 {
                    for (h, w) in [(1, 1), (1, 4), (2, 3), (5, 4), (6, 7)] {
                        let shape = ConvShape {
                            cin: 2,
                            cout: 1,
                            kernel: k,
                            stride,
                            pad,
                        };
                        let Ok((ho, wo)) = shape.out_hw(h, w) else {
                            continue;
                        };
                        let x: Vec<f32> = (0..2 * h * w).map(|i| i as f32 + 1.0).collect();
                        let mut col = vec![f32::NAN; 2 * k * k * ho * wo];
                        im2col(&shape, &x, h, w, ho, wo, &mut col);
                        for (r, row) in col.chunks(ho * wo).enumerate() {
                            let (ci, ky, kx) = (r / (k * k), r / k % k, r % k);
                            for (at, &got) in row.iter().enumerate() {
                                let (iy, ix) = (at / wo * stride + ky, at % wo * stride + kx);
                                let want = match (iy.checked_sub(pad), ix.checked_sub(pad)) {
                                    (Some(iy), Some(ix)) if iy < h && ix < w => {
                                        x[(ci * h + iy) * w + ix]
                                    }
                                    _ => 0.0,
                                };
                                assert_eq!(got, want, "{shape:?} on {h}×{w}: row {r}, pixel {at}");
                            }
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn channel_blocks_cover_every_channel_once() {
        for cout in 1..=70 {
            let blocks = channel_blocks(cout);
            let mut next = 0;
            for (i, &(c0, width)) in blocks.iter().enumerate() {
                assert_eq!(c0, next, "cout {cout}");
                assert!(width == NJ || width == NJ_NARROW, "cout {cout}");
                next += width;
                if i + 1 < blocks.len() {
                    assert!(next <= cout, "cout {cout}: only the last block is padded");
                }
            }
            assert!(
                next >= cout && next - cout < NJ_NARROW,
                "cout {cout}: {blocks:?}"
            );
        }
        assert_eq!(channel_blocks(32).iter().map(|b| b.1).sum::<usize>(), 32);
    }

    #[test]
    fn forward_matches_candle_with_bias_residual_relu() {
        for (i, &(n, cin, cout, h, w, k, s)) in CASES.iter().enumerate() {
            let x = rand(&[n, cin, h, w], i as u64);
            let wt = rand(&[cout, cin, k, k], 100 + i as u64);
            let b = rand(&[cout], 200 + i as u64);
            let p = k / 2;
            let reference = x.conv2d(&wt, p, s, 1, 1).unwrap();
            let plain = conv2d(&x, &wt, s, p).unwrap();
            assert!(rel_err(&plain, &reference) < 1e-5, "case {i}");

            let res = rand(reference.dims(), 300 + i as u64);
            let want = (reference
                .broadcast_add(&b.reshape((1, cout, 1, 1)).unwrap())
                .unwrap()
                + &res)
                .unwrap()
                .relu()
                .unwrap();
            let shape = ConvShape {
                cin,
                cout,
                kernel: k,
                stride: s,
                pad: p,
            };
            let fused = FusedConv::new(shape, &wt, Some(&b)).unwrap().unwrap();
            let got = fused.apply(&x, Some(&res), true).unwrap();
            assert!(rel_err(&got, &want) < 1e-5, "case {i} fused");
        }
    }

    /// `shape` on `n` random images of h × w with a bias, a residual and the ReLU, through
    /// [`forward`] and through the direct kernel: both write every output element, and they
    /// agree within `tol` of the largest output. Returns the packed layer.
    fn against_direct(
        shape: ConvShape,
        n: usize,
        h: usize,
        w: usize,
        seed: u64,
        tol: f32,
        case: usize,
    ) -> PackedConv {
        against_direct_on(run, shape, n, h, w, seed, tol, case)
    }

    /// [`against_direct`] through `kernel` in place of [`forward`]'s choice.
    #[allow(clippy::too_many_arguments)]
    fn against_direct_on(
        kernel: impl Fn(&PackedConv, Call, SyncPtr),
        shape: ConvShape,
        n: usize,
        h: usize,
        w: usize,
        seed: u64,
        tol: f32,
        case: usize,
    ) -> PackedConv {
        let (cin, cout, k) = (shape.cin, shape.cout, shape.kernel);
        let (ho, wo) = shape.out_hw(h, w).unwrap();
        let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let xs = flat(&rand(&[n, cin, h, w], seed));
        let wt = flat(&rand(&[cout, cin, k, k], seed + 100));
        let b = flat(&rand(&[cout], seed + 200));
        let r = flat(&rand(&[n, cout, ho, wo], seed + 300));
        let packed = PackedConv::new(shape, &wt, Some(&b));
        let mut got = vec![f32::NAN; n * cout * ho * wo];
        let call = Call {
            x: &xs,
            n,
            h,
            w,
            plane: h * w,
            residual: Some(&r),
            relu: true,
            hwc: false,
        };
        check(&packed, call).unwrap();
        kernel(&packed, call, SyncPtr(got.as_mut_ptr()));
        let mut want = vec![f32::NAN; got.len()];
        direct(&packed, packed.shape, call, SyncPtr(want.as_mut_ptr()));
        assert!(
            got.iter().chain(&want).all(|v| v.is_finite()),
            "case {case}"
        );
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let err = got
            .iter()
            .zip(&want)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(err <= tol * scale, "case {case}: off by {err} of {scale}");
        packed
    }

    #[test]
    fn winograd4_matches_the_direct_kernel() {
        // Odd and even sizes, widths under, at and over a vector of tiles, cout not a multiple
        // of 6, several images; bias, residual and ReLU fused.
        for (i, &(n, cin, cout, h, w)) in [
            (1, 3, 5, 9, 13),
            (2, 7, 8, 16, 16),
            (1, 16, 21, 7, 40),
            (2, 32, 32, 33, 35),
            (1, 5, 13, 1, 1),
            (1, 4, 7, 2, 50),
            // Several rows of tiles per task, laid end to end: the `default` preset's 64 → 64 at
            // 40² (rows of 10 tiles) and 96 → 96 at 20² (of 5); a last task with fewer rows.
            (1, 64, 64, 40, 40),
            (1, 96, 96, 20, 20),
            (2, 6, 9, 17, 30),
            (1, 8, 12, 13, 12),
            // A row wider than a task (pieces of 40 tiles, the last one short), its 128 input
            // channels in passes, each adding to the last one's products.
            (1, 128, 40, 6, 1030),
        ]
        .iter()
        .enumerate()
        {
            let shape = ConvShape {
                cin,
                cout,
                kernel: 3,
                stride: 1,
                pad: 1,
            };
            if !winograd4::covers(&shape) {
                return; // no AVX2 here: the direct kernel runs these shapes anyway
            }
            assert_eq!(kernel(&shape, n, h, w), Kernel::Winograd4);
            against_direct(shape, n, h, w, 500 + i as u64, 1e-5, i);
        }
    }

    #[test]
    fn the_channel_kernel_matches_the_direct_kernel() {
        // 3×3 stride-2 layers whose output rows are not whole tiles: the `default` preset's
        // 64 → 96 at 40² and 32 → 64 at 80²; a partial group of channels, several images, odd
        // sizes; one output row; bands of a few rows (200 channels of 40 padded columns);
        // padding 0 and 2.
        for (i, &(n, cin, cout, h, w, pad)) in [
            (1, 64, 96, 40, 40, 1),
            (1, 32, 64, 80, 80, 1),
            (2, 5, 20, 9, 13, 1),
            (1, 3, 7, 2, 3, 1),
            (1, 16, 33, 41, 23, 1),
            (2, 40, 16, 30, 10, 1),
            (1, 200, 24, 20, 38, 1),
            (1, 4, 16, 11, 11, 0),
            (1, 4, 17, 11, 11, 2),
        ]
        .iter()
        .enumerate()
        {
            let shape = ConvShape {
                cin,
                cout,
                kernel: 3,
                stride: 2,
                pad,
            };
            if !channels::covers(&shape) {
                return; // no AVX2 here: the direct kernel runs these shapes anyway
            }
            assert!(channels::runs(&shape, n, h, w), "case {i}");
            // Both kernels sum in the same order.
            against_direct(shape, n, h, w, 900 + i as u64, 1e-6, i);
        }
        // Rows of whole tiles stay on the direct kernel, and so do rows too long for a band.
        let shape = |cin| ConvShape {
            cin,
            cout: 32,
            kernel: 3,
            stride: 2,
            pad: 1,
        };
        assert!(!channels::runs(&shape(24), 1, 160, 160));
        assert!(!channels::runs(&shape(600), 1, 100, 100));
    }

    #[test]
    fn the_strided_kernel_matches_the_direct_kernel() {
        if !winograd::avx2() {
            return; // the direct kernel runs these shapes anyway
        }
        let strided_kernel = |packed: &PackedConv, call: Call, out: SyncPtr| {
            let weights = strided::MinimalWeights::new(packed);
            strided::forward(packed, strided::STRIDE_2, &weights, call, out);
        };
        // Odd sizes and one-pixel outputs; several images; blocks of 6 and 4 channels, the
        // last padded; small maps with rows of tiles end to end; a row wider than a task
        // (pieces, the last one short) with its 160 input channels in passes.
        for (i, &(n, cin, cout, h, w)) in [
            (1, 32, 32, 13, 9),
            (1, 16, 32, 1, 2),
            (2, 40, 70, 33, 66),
            (1, 64, 64, 40, 40),
            (3, 24, 48, 10, 30),
            (1, 160, 32, 10, 1030),
        ]
        .iter()
        .enumerate()
        {
            let shape = ConvShape {
                cin,
                cout,
                kernel: 3,
                stride: 2,
                pad: 1,
            };
            against_direct_on(strided_kernel, shape, n, h, w, 1300 + i as u64, 1e-5, i);
        }
        let plan = |cin, cout, h: usize, w: usize| {
            let (th, tw) = (h.div_ceil(4), w.div_ceil(4));
            strided::tasks(1, (th, tw), strided::POINTS, cin, cout, 2)
        };
        // The wide row above: four pieces of 72 tiles (258 in all), four passes of 40.
        let wide = plan(160, 32, 10, 1030);
        assert_eq!((wide.rows, wide.columns, wide.pieces), (1, 72, 4));
        assert_eq!(wide.pass, 40);
        // 256 output channels: pieces of 16 tiles, not of the 8 that PRODUCT_BYTES allows.
        assert_eq!(plan(128, 256, 128, 128).columns, 16);
        // A small map (`default`'s 32 → 64 at 80²): two rows of tiles end to end, in one pass.
        let small = plan(32, 64, 80, 80);
        assert_eq!(
            (small.rows, small.columns, small.pieces, small.pass),
            (2, 20, 1, 32)
        );
        // `default`'s 24 → 32 at 160² stays on the direct kernel, `paper`'s layers do not,
        // and rows that are not whole tiles go to the channel kernel where they are few.
        let shape = |cin, cout| ConvShape {
            cin,
            cout,
            kernel: 3,
            stride: 2,
            pad: 1,
        };
        if strided::covers(&shape(32, 64)) {
            assert_eq!(kernel(&shape(24, 32), 1, 160, 160), Kernel::Direct);
            assert_eq!(kernel(&shape(160, 32), 1, 1024, 1024), Kernel::Strided);
            assert_eq!(kernel(&shape(64, 128), 1, 256, 256), Kernel::Strided);
            assert_eq!(kernel(&shape(64, 96), 1, 40, 40), Kernel::Channels);
            assert_eq!(kernel(&shape(32, 64), 1, 80, 80), Kernel::Strided);
        }
    }

    /// Input planes spaced apart (NaN between them) give the same bits as planes back to back,
    /// on every kernel: those that read them in place and those that get them closed up.
    #[test]
    fn spaced_input_planes_give_the_same_outputs() {
        let mut rng = crate::rng::SplitMix64::new(5);
        // (cin, cout, kernel, stride, n, h, w, the kernel that runs it with AVX2)
        for (cin, cout, k, s, n, h, w, want) in [
            (24, 24, 3, 2, 1, 64, 64, Kernel::Direct),
            (32, 64, 3, 2, 1, 80, 80, Kernel::Strided),
            (64, 96, 3, 2, 2, 40, 40, Kernel::Channels),
            (32, 32, 3, 1, 1, 24, 24, Kernel::Winograd4),
            (64, 96, 1, 2, 1, 40, 40, Kernel::Sampled),
            (32, 48, 1, 1, 1, 16, 16, Kernel::Direct),
        ] {
            let shape = ConvShape {
                cin,
                cout,
                kernel: k,
                stride: s,
                pad: k / 2,
            };
            if winograd::avx2() {
                assert_eq!(kernel(&shape, n, h, w), want, "{shape:?} at {h}×{w}");
            }
            let mut rand = |len: usize| -> Vec<f32> {
                (0..len).map(|_| rng.range(-1.0, 1.0) as f32).collect()
            };
            let (weight, bias) = (rand(cout * cin * k * k), rand(cout));
            let x = rand(n * cin * h * w);
            let packed = PackedConv::new(shape, &weight, Some(&bias));
            let conv = FusedConv {
                packed: Arc::new(packed),
            };
            let dims = (n, cin, h, w);
            let (mut compact, mut spaced) = (Vec::new(), Vec::new());
            conv.run_into(&x, dims, None, true, &mut compact).unwrap();
            let pad = 16 + 3 * (k + s);
            let planes: Vec<f32> = x
                .chunks_exact(h * w)
                .flat_map(|p| p.iter().copied().chain(std::iter::repeat_n(f32::NAN, pad)))
                .collect();
            conv.run_into_planes(&planes, dims, h * w + pad, None, true, &mut spaced)
                .unwrap();
            let differ = compact
                .iter()
                .zip(&spaced)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            assert_eq!(differ, 0, "{shape:?} at {h}×{w}");
            assert!(conv
                .run_into_planes(&planes[1..], dims, h * w + pad, None, true, &mut spaced)
                .is_err());
            assert!(conv
                .run_into_planes(&x, dims, h * w - 1, None, true, &mut spaced)
                .is_err());
        }
    }

    /// The (h, w, C) output, written by the direct kernel's pieces or turned after the call,
    /// is the (C, h, w) output turned, bit for bit; into one buffer reused from case to case.
    #[test]
    fn an_hwc_output_is_the_chw_output_turned() {
        let mut rng = crate::rng::SplitMix64::new(9);
        let (mut hwc, mut turned) = (vec![7.0; 5], Vec::new());
        // (n, cin, cout, h, w): the `default` point map's shape and a smaller one with its
        // last piece short (104 pixels: 64 + 40) and channels that fill no 8 × 8 block, in
        // place; planes of 1024 floats (copied, not read in place), a width that is not whole
        // vectors, and 3×3 layers, turned after the call.
        for (n, cin, cout, h, w, k, relu) in [
            (1, 32, 64, 80, 80, 1, false),
            (2, 5, 13, 8, 13, 1, true),
            (1, 3, 9, 32, 32, 1, false),
            (1, 4, 6, 5, 7, 1, false),
            (2, 6, 10, 9, 11, 3, true),
        ] {
            let shape = ConvShape {
                cin,
                cout,
                kernel: k,
                stride: 1,
                pad: k / 2,
            };
            let mut rand = |len: usize| -> Vec<f32> {
                (0..len).map(|_| rng.range(-1.0, 1.0) as f32).collect()
            };
            let (weight, bias) = (rand(cout * cin * k * k), rand(cout));
            let x = rand(n * cin * h * w);
            let conv = FusedConv {
                packed: Arc::new(PackedConv::new(shape, &weight, Some(&bias))),
            };
            let dims = (n, cin, h, w);
            let mut chw = Vec::new();
            let want_dims = conv.run_into(&x, dims, None, relu, &mut chw).unwrap();
            let got_dims = conv
                .run_into_hwc(&x, dims, relu, &mut hwc, &mut turned)
                .unwrap();
            assert_eq!(got_dims, want_dims);
            let image = cout * h * w;
            let want: Vec<u32> = chw
                .chunks_exact(image)
                .flat_map(|m| {
                    (0..h * w).flat_map(move |p| (0..cout).map(move |c| m[c * h * w + p].to_bits()))
                })
                .collect();
            let got: Vec<u32> = hwc.iter().map(|v| v.to_bits()).collect();
            assert!(got == want, "{n} × {cin} → {cout} at {h}×{w}, {k}×{k}");
            // A wrong input is an error, and the next call is right again.
            assert!(conv
                .run_into_hwc(&x[1..], dims, relu, &mut hwc, &mut turned)
                .is_err());
            assert!(conv
                .run_into_hwc(&x, (n, cin + 1, h, w), relu, &mut hwc, &mut turned)
                .is_err());
            conv.run_into_hwc(&x, dims, relu, &mut hwc, &mut turned)
                .unwrap();
            assert!(hwc.iter().map(|v| v.to_bits()).eq(want.iter().copied()));
        }
    }

    #[test]
    fn tasks_take_rows_of_tiles_end_to_end_where_it_saves_rounds() {
        // (images, tile rows, tiles per row, channels, threads) → rows per task.
        let rows = |images, th, tw, channels: usize, threads| {
            let column_bytes = 16 * channels * std::mem::size_of::<f32>();
            winograd::rows_per_task(images, th, tw, column_bytes, 1 << 20, threads)
        };
        assert_eq!(rows(1, 20, 20, 64 + 64, 2), 2);
        assert_eq!(rows(1, 10, 10, 96 + 96, 2), 5);
        // Rows of whole vectors: one row a task already wastes nothing.
        assert_eq!(rows(1, 40, 40, 32 + 32, 2), 1);
        assert_eq!(rows(1, 128, 128, 128 + 128, 2), 1);
        // A task's buffers stay within the budget (1 MiB): 2 048 channels allow one row only.
        assert_eq!(rows(1, 10, 10, 2048, 2), 1);
    }

    #[test]
    fn gradients_match_candle() {
        for (i, &(n, cin, cout, h, w, k, s)) in CASES.iter().enumerate() {
            // candle's own conv backward fails on stride 2 with mixed parity: skip those there.
            if s == 2 && h % 2 != w % 2 {
                continue;
            }
            let x = Var::from_tensor(&rand(&[n, cin, h, w], 10 + i as u64)).unwrap();
            let wt = Var::from_tensor(&rand(&[cout, cin, k, k], 110 + i as u64)).unwrap();
            let p = k / 2;
            let y_ref = x.conv2d(&wt, p, s, 1, 1).unwrap();
            let g = rand(y_ref.dims(), 210 + i as u64);
            let loss_ref = (y_ref * &g).unwrap().sum_all().unwrap();
            let grads_ref = loss_ref.backward().unwrap();
            let loss = (conv2d(&x, &wt, s, p).unwrap() * &g)
                .unwrap()
                .sum_all()
                .unwrap();
            let grads = loss.backward().unwrap();
            for (v, what) in [(&x, "input"), (&wt, "weight")] {
                let e = rel_err(grads.get(v).unwrap(), grads_ref.get(v).unwrap());
                assert!(e < 1e-5, "case {i}: {what} gradient off by {e}");
            }
        }
    }

    #[test]
    fn unsupported_shapes_fall_back_to_candle() {
        let x = rand(&[1, 2, 9, 9], 1);
        let wt = rand(&[3, 2, 5, 5], 2);
        let got = conv2d(&x, &wt, 1, 2).unwrap();
        let want = x.conv2d(&wt, 2, 1, 1, 1).unwrap();
        assert!(rel_err(&got, &want) < 1e-6);
        let shape = ConvShape {
            cin: 2,
            cout: 3,
            kernel: 5,
            stride: 1,
            pad: 2,
        };
        assert!(FusedConv::new(shape, &wt, None).unwrap().is_none());
    }

    #[test]
    fn bad_inputs_are_errors() {
        let wt = rand(&[3, 2, 3, 3], 2);
        let shape = ConvShape {
            cin: 2,
            cout: 3,
            kernel: 3,
            stride: 1,
            pad: 1,
        };
        let fused = FusedConv::new(shape, &wt, None).unwrap().unwrap();
        let err = fused
            .apply(&rand(&[1, 4, 8, 8], 1), None, false)
            .unwrap_err();
        assert!(err.to_string().contains("4 channels"), "{err}");
        let err = fused
            .apply(
                &rand(&[1, 2, 8, 8], 1),
                Some(&rand(&[1, 3, 4, 4], 3)),
                false,
            )
            .unwrap_err();
        assert!(err.to_string().contains("residual"), "{err}");
    }
}
