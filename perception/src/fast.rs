//! The encoder's inference path, as actors and evaluations run it: every convolution is one
//! im2col and one matrix product over the whole batch (the `gemm` crate burn's CPU backend uses
//! too), channels last, BatchNorm folded into the convolution before it, LeakyReLU in place,
//! buffers kept between calls.
//!
//! burn's CPU backend sends convolutions with at most 16 output channels (the tiny preset's
//! first layer) to a direct path that took twice the time of its im2col path here, and builds
//! every intermediate tensor anew (BENCHMARKS.md, "The encoder at PyTorch speed"). This path
//! computes the same function: [`crate::model::Encoder::forward`] in inference mode, equal to
//! float rounding (`perception/tests/fast.rs`).

use crate::model::{Encoder, LATENT, SLOPE};
use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, PaddingConfig2d};
use burn::prelude::*;
use latentdrive_sim::{IMAGE_SIZE, RGB_BYTES};
use rayon::prelude::*;
use std::sync::Mutex;

/// One convolution as a matrix product: `out[M, cout] = cols[M, k·k·cin] × weight + bias`.
#[derive(Clone, Debug)]
struct Layer {
    kernel: usize,
    stride: usize,
    pad: usize,
    cin: usize,
    cout: usize,
    /// `[k·k·cin, cout]` row-major, rows in (ky, kx, c) order (channels last), BatchNorm folded.
    weight: Vec<f32>,
    bias: Vec<f32>,
    leaky: bool,
}

impl Layer {
    /// The layer of `conv`, followed by `norm` (folded in) when given.
    fn new(conv: &Conv2d, norm: Option<&BatchNorm>, leaky: bool) -> Layer {
        let ConvMatrix {
            mut weight,
            mut bias,
            kernel,
            stride,
            pad,
            cin,
            cout,
        } = ConvMatrix::of(conv);
        // BatchNorm in inference: y = γ·(x − μ)/√(σ² + ε) + β, i.e. a scale and a shift per
        // output channel, folded into the weights and bias.
        if let Some(n) = norm {
            let (gamma, beta) = (to_vec(n.gamma.val()), to_vec(n.beta.val()));
            let (mean, var) = (
                to_vec(n.running_mean.value()),
                to_vec(n.running_var.value()),
            );
            let scale: Vec<f32> = (0..cout)
                .map(|o| gamma[o] / (var[o] + n.epsilon as f32).sqrt())
                .collect();
            for o in 0..cout {
                bias[o] = (bias[o] - mean[o]) * scale[o] + beta[o];
            }
            for row in weight.chunks_exact_mut(cout) {
                for (w, s) in row.iter_mut().zip(&scale) {
                    *w *= s;
                }
            }
        }
        Layer {
            kernel,
            stride,
            pad,
            cin,
            cout,
            weight,
            bias,
            leaky,
        }
    }

    /// The output side of an input of side `side`.
    fn out_side(&self, side: usize) -> usize {
        (side + 2 * self.pad - self.kernel) / self.stride + 1
    }

    /// Applies the layer to `input` (`batch × side × side × cin`, channels last) into `output`
    /// (`batch × out × out × cout`), with `cols` as the im2col buffer; both are resized only
    /// when the batch changes.
    ///
    /// A layer with small weights (the first ones: many output pixels, few channels) runs in
    /// tiles of output rows, each thread doing im2col, product, bias and activation on a tile
    /// that stays in its cache; a layer with large weights (few pixels, many channels) does
    /// one im2col and one product over all rows with the threads inside the product.
    fn forward(
        &self,
        input: &[f32],
        batch: usize,
        side: usize,
        cols: &mut Vec<f32>,
        output: &mut Vec<f32>,
    ) {
        let out = self.out_side(side);
        let k = self.kernel * self.kernel * self.cin;
        let m = batch * out * out;
        // Every element is written below: the fills only happen when the sizes change.
        output.resize(m * self.cout, 0.0);
        if self.weight.len() <= TILED_WEIGHTS {
            let tile = (TILE_FLOATS / k).max(16);
            output
                .par_chunks_mut(tile * self.cout)
                .enumerate()
                .for_each(|(t, out_tile)| {
                    let rows = out_tile.len() / self.cout;
                    TILE.with(|buf| {
                        let mut buf = buf.borrow_mut();
                        buf.resize(tile * k, 0.0);
                        let cols = &mut buf[..rows * k];
                        self.im2col_rows(input, side, out, t * tile, cols);
                        matmul(cols, &self.weight, out_tile, rows, k, self.cout, false);
                    });
                    self.finish(out_tile);
                });
        } else {
            cols.resize(m * k, 0.0);
            let per_task = rows_per_task(m);
            cols.par_chunks_mut(k * per_task)
                .enumerate()
                .for_each(|(t, rows)| self.im2col_rows(input, side, out, t * per_task, rows));
            matmul(cols, &self.weight, output, m, k, self.cout, true);
            output
                .par_chunks_mut(self.cout * rows_per_task(m))
                .for_each(|rows| self.finish(rows));
        }
    }

    /// Bias and activation, in place, on whole output rows.
    fn finish(&self, rows: &mut [f32]) {
        for row in rows.chunks_exact_mut(self.cout) {
            for (x, b) in row.iter_mut().zip(&self.bias) {
                let y = *x + b;
                *x = if self.leaky && y < 0.0 {
                    y * SLOPE as f32
                } else {
                    y
                };
            }
        }
    }

    /// The im2col rows of output pixels `first..` (as many as `cols` holds): for each, the
    /// `k × k` input patch under it, channels last, zeros outside the image. A kernel row
    /// wholly inside the image is one copy (its pixels are contiguous, channels last).
    fn im2col_rows(&self, input: &[f32], side: usize, out: usize, first: usize, cols: &mut [f32]) {
        let (kernel, cin, stride, pad) = (self.kernel, self.cin, self.stride, self.pad);
        let k = kernel * kernel * cin;
        let image = side * side * cin;
        let window = Window {
            side,
            kernel,
            channels: cin,
            stride,
            pad,
        };
        for (j, row) in cols.chunks_exact_mut(k).enumerate() {
            let r = first + j;
            let (b, pixel) = (r / (out * out), r % (out * out));
            let (oy, ox) = (pixel / out, pixel % out);
            window.gather(&input[b * image..(b + 1) * image], oy, ox, row);
        }
    }
}

/// A convolution's window over one channels-last image.
pub(crate) struct Window {
    /// The image's side (pixels).
    pub side: usize,
    pub kernel: usize,
    pub channels: usize,
    pub stride: usize,
    pub pad: usize,
}

impl Window {
    /// One im2col row: `dst[(ky, kx, c)] = image[oy·s − p + ky, ox·s − p + kx, c]`, 0 outside.
    pub fn gather(&self, image: &[f32], oy: usize, ox: usize, dst: &mut [f32]) {
        let (side, kernel, cin) = (self.side, self.kernel, self.channels);
        let x0 = (ox * self.stride) as isize - self.pad as isize;
        for ky in 0..kernel {
            let iy = (oy * self.stride + ky) as isize - self.pad as isize;
            let dst = &mut dst[ky * kernel * cin..(ky + 1) * kernel * cin];
            if iy < 0 || iy >= side as isize {
                dst.fill(0.0);
            } else if x0 >= 0 && x0 + kernel as isize <= side as isize {
                let at = (iy as usize * side + x0 as usize) * cin;
                dst.copy_from_slice(&image[at..at + kernel * cin]);
            } else {
                for kx in 0..kernel {
                    let ix = x0 + kx as isize;
                    let d = &mut dst[kx * cin..(kx + 1) * cin];
                    if ix < 0 || ix >= side as isize {
                        d.fill(0.0);
                    } else {
                        let at = (iy as usize * side + ix as usize) * cin;
                        d.copy_from_slice(&image[at..at + cin]);
                    }
                }
            }
        }
    }
}

/// Layers whose weights have at most this many floats run in tiles.
const TILED_WEIGHTS: usize = 32 * 1024;
/// Floats of one tile's im2col rows (256 KB: within a core's L2 cache).
const TILE_FLOATS: usize = 64 * 1024;

thread_local! {
    /// Each thread's tile buffer, kept between calls.
    static TILE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Rows per parallel task: a few tasks per thread, so that scheduling costs little.
fn rows_per_task(rows: usize) -> usize {
    rows.div_ceil(4 * rayon::current_num_threads()).max(1)
}

/// `dst[m, n] = lhs[m, k] × rhs[k, n]`, all row-major; `threaded`: on the pool's threads.
fn matmul(lhs: &[f32], rhs: &[f32], dst: &mut [f32], m: usize, k: usize, n: usize, threaded: bool) {
    let (lhs, rhs) = ((lhs, Operand::RowMajor(k)), (rhs, Operand::RowMajor(n)));
    matmul_with(dst, [m, n, k], lhs, rhs, false, threaded);
}

/// A matrix operand: row-major with this row length, or the transpose of a row-major matrix
/// with this row length.
#[derive(Clone, Copy)]
pub(crate) enum Operand {
    RowMajor(usize),
    Transposed(usize),
}

impl Operand {
    /// (row stride, column stride) of the operand as gemm reads it.
    fn strides(self) -> (isize, isize) {
        match self {
            Operand::RowMajor(n) => (n as isize, 1),
            Operand::Transposed(n) => (1, n as isize),
        }
    }
}

/// `dst[m, n] (+)= lhs[m, k] × rhs[k, n]` (`accumulate`: added to what `dst` holds); `dst`
/// row-major, the operands as their layouts say; `threaded`: on the pool's threads when the
/// product is large enough to pay for them. The one call into `gemm` of both paths.
pub(crate) fn matmul_with(
    dst: &mut [f32],
    [m, n, k]: [usize; 3],
    (lhs, lhs_layout): (&[f32], Operand),
    (rhs, rhs_layout): (&[f32], Operand),
    accumulate: bool,
    threaded: bool,
) {
    assert!(dst.len() >= m * n && lhs.len() >= m * k && rhs.len() >= k * n);
    let (lrs, lcs) = lhs_layout.strides();
    let (rrs, rcs) = rhs_layout.strides();
    let threads = rayon::current_num_threads();
    let parallelism = if threaded && threads > 1 && m * n * k >= 1 << 18 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: the buffers hold at least m×n, m×k and k×n floats (checked above); the strides
    // describe matrices of those shapes inside them (row-major, or the transpose of one);
    // `dst` is borrowed mutably, so it overlaps neither input. Without `accumulate`, `dst`'s
    // old contents are not read.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.as_ptr(),
            lcs,
            lrs,
            rhs.as_ptr(),
            rcs,
            rrs,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

pub(crate) fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("the model's tensors are f32")
}

/// A convolution as one matrix product: its weights as `[(ky, kx, c), cout]` (the im2col row
/// order, channels last), its bias, and its shape.
pub(crate) struct ConvMatrix {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
    pub kernel: usize,
    pub stride: usize,
    pub pad: usize,
    pub cin: usize,
    pub cout: usize,
}

impl ConvMatrix {
    /// burn's `[cout, cin, k, k]` weights reordered; square kernels, equal strides and
    /// symmetric padding only (the encoder's).
    pub fn of(conv: &Conv2d) -> ConvMatrix {
        let [cout, cin, kh, kw] = conv.weight.val().dims();
        assert_eq!(kh, kw, "square kernels only");
        assert_eq!(conv.stride[0], conv.stride[1], "equal strides only");
        let w = to_vec(conv.weight.val());
        let mut weight = vec![0.0f32; kh * kw * cin * cout];
        for o in 0..cout {
            for c in 0..cin {
                for ky in 0..kh {
                    for kx in 0..kw {
                        let row = (ky * kw + kx) * cin + c;
                        weight[row * cout + o] = w[((o * cin + c) * kh + ky) * kw + kx];
                    }
                }
            }
        }
        let pad = match conv.padding {
            PaddingConfig2d::Explicit(top, left, bottom, right) => {
                assert!(
                    top == left && left == bottom && bottom == right,
                    "symmetric padding only"
                );
                top
            }
            PaddingConfig2d::Valid => 0,
            ref other => panic!("padding {other:?} is not used by the encoder"),
        };
        ConvMatrix {
            weight,
            bias: conv
                .bias
                .as_ref()
                .map_or_else(|| vec![0.0; cout], |b| to_vec(b.val())),
            kernel: kh,
            stride: conv.stride[0],
            pad,
            cin,
            cout,
        }
    }
}

/// Buffers reused between calls: the input, and for each layer its im2col matrix and output.
#[derive(Default)]
struct Scratch {
    input: Vec<f32>,
    cols: Vec<Vec<f32>>,
    outputs: Vec<Vec<f32>>,
}

/// The encoder's inference path.
pub struct FastEncoder {
    layers: Vec<Layer>,
    scratch: Mutex<Scratch>,
}

impl FastEncoder {
    /// The inference path of `encoder` (its weights and BatchNorm running statistics as they
    /// are now).
    pub fn new(encoder: &Encoder) -> FastEncoder {
        let (convs, norms, head) = encoder.parts();
        let mut layers = vec![Layer::new(&convs[0], None, true)];
        for (conv, norm) in convs[1..].iter().zip(norms) {
            layers.push(Layer::new(conv, Some(norm), true));
        }
        layers.push(Layer::new(head, None, false));
        FastEncoder {
            layers,
            scratch: Mutex::new(Scratch::default()),
        }
    }

    /// The packing buffers the `gemm` crate allocates in one [`FastEncoder::encode_into`] of
    /// `batch` images, at most: one per product of a tile, one per thread and one more for the
    /// threaded product of every other layer. These are the only allocations of an encode once
    /// its own buffers have the batch's size.
    pub fn matrix_products(&self, batch: usize) -> usize {
        let mut side = IMAGE_SIZE as usize;
        let mut calls = 0;
        for layer in &self.layers {
            let out = layer.out_side(side);
            let rows = batch * out * out;
            let k = layer.kernel * layer.kernel * layer.cin;
            calls += if layer.weight.len() <= TILED_WEIGHTS {
                rows.div_ceil((TILE_FLOATS / k).max(16))
            } else {
                1 + rayon::current_num_threads()
            };
            side = out;
        }
        calls
    }

    /// `batch` HWC RGB images (`batch × 128×128×3` bytes) → `batch × 64` latents, row-major.
    pub fn encode(&self, rgb: &[u8], batch: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(batch * LATENT);
        self.encode_into(rgb, batch, &mut out);
        out
    }

    /// As [`FastEncoder::encode`], into `out` (cleared first; no allocation once the buffers
    /// have the batch's size).
    pub fn encode_into(&self, rgb: &[u8], batch: usize, out: &mut Vec<f32>) {
        assert_eq!(rgb.len(), batch * RGB_BYTES, "expected {batch} RGB images");
        let mut guard = self.scratch.lock().unwrap_or_else(|p| p.into_inner());
        let s = &mut *guard;
        let n = self.layers.len();
        s.cols.resize_with(n, Vec::new);
        s.outputs.resize_with(n, Vec::new);
        s.input.resize(rgb.len(), 0.0);
        let per_task = rows_per_task(batch * 128) * 128 * 3;
        s.input
            .par_chunks_mut(per_task)
            .zip(rgb.par_chunks(per_task))
            .for_each(|(dst, src)| {
                for (d, &px) in dst.iter_mut().zip(src) {
                    *d = px as f32 / 127.5 - 1.0;
                }
            });
        let mut side = IMAGE_SIZE as usize;
        for (i, layer) in self.layers.iter().enumerate() {
            let (done, rest) = s.outputs.split_at_mut(i);
            let input = if i == 0 { &s.input } else { &done[i - 1] };
            layer.forward(input, batch, side, &mut s.cols[i], &mut rest[0]);
            side = layer.out_side(side);
        }
        out.clear();
        out.extend_from_slice(&s.outputs[n - 1][..batch * LATENT]);
    }
}
