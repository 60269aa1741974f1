//! The encoder–decoder's training step over plain arrays, as the inference path
//! ([`crate::fast`]) does its forward: channels last, every convolution and transposed
//! convolution one im2col or col2im and one matrix product (the `gemm` crate) forward and two
//! backward, BatchNorm in training mode, LeakyReLU, the class-weighted cross-entropy and Adam by
//! hand, buffers kept between steps.
//!
//! It computes what burn's autodiff computes for [`crate::model::Autoencoder`] with
//! [`crate::model::weighted_cross_entropy`] and burn's Adam (β 0.9 / 0.999, ε 1e-5): the same
//! loss and gradients to float rounding (`perception/tests/fast_train.rs`). burn's CPU backend
//! took 5–6× PyTorch's time for this step (BENCHMARKS.md), most of it in its own convolution
//! loops.

use crate::fast::Operand::{self, RowMajor, Transposed};
use crate::fast::{ConvMatrix, Window, to_vec};
use crate::model::{Autoencoder, SLOPE};
use burn::module::{Param, RunningState};
use burn::nn::BatchNorm;
use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::prelude::*;
use latentdrive_common::classes::NUM_CLASSES;
use latentdrive_sim::{IMAGE_SIZE, LABEL_BYTES, RGB_BYTES};
use rayon::prelude::*;
use std::time::Instant;

/// The Adam state file's magic and version.
const ADAM_MAGIC: &[u8; 8] = b"LDADAM\0\0";
const ADAM_VERSION: u32 = 1;

/// Adam's constants, burn's defaults.
const BETA1: f32 = 0.9;
const BETA2: f32 = 0.999;
const ADAM_EPS: f32 = 1e-5;

/// A tensor being trained: its values, gradient and Adam's moments.
#[derive(Clone, Debug)]
struct Weight {
    value: Vec<f32>,
    grad: Vec<f32>,
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Weight {
    fn new(value: Vec<f32>) -> Weight {
        let n = value.len();
        Weight {
            value,
            grad: vec![0.0; n],
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    /// burn's Adam step `t` (1-based) with learning rate `lr`.
    fn adam(&mut self, lr: f32, t: i32) {
        let c2 = (1.0 - BETA2.powi(t)).sqrt();
        let factor = c2 / (1.0 - BETA1.powi(t));
        let eps = ADAM_EPS * c2;
        for (((x, g), m), v) in self
            .value
            .iter_mut()
            .zip(&self.grad)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            *x -= lr * (*m * factor) / (v.sqrt() + eps);
        }
    }
}

/// A convolution (`transposed` false: the `big` side is its input) or a transposed
/// convolution (`transposed`: the `big` side is its output), kernel `k`, stride `s`, padding
/// `p`: output pixel `o` of a convolution reads input pixels `o·s − p + κ`; input pixel `i` of a
/// transposed convolution adds into output pixels `i·s − p + κ`.
#[derive(Clone, Debug)]
struct Linear {
    transposed: bool,
    k: usize,
    s: usize,
    p: usize,
    cin: usize,
    cout: usize,
    /// Convolution: `[k·k·cin, cout]`; transposed: `[cin, k·k·cout]`; rows in (ky, kx, c).
    weight: Weight,
    bias: Weight,
}

/// BatchNorm in training mode, with its running statistics.
#[derive(Clone, Debug)]
struct Norm {
    gamma: Weight,
    beta: Weight,
    mean: Vec<f32>,
    var: Vec<f32>,
    eps: f32,
    momentum: f32,
}

/// One stage: a linear layer, then BatchNorm and LeakyReLU when it has them.
#[derive(Clone, Debug)]
struct Stage {
    linear: Linear,
    norm: Option<Norm>,
    leaky: bool,
    /// Input and output sides.
    side_in: usize,
    side_out: usize,
}

/// What a stage keeps from its forward pass for its backward pass.
#[derive(Default)]
struct Kept {
    /// The stage's output (after BatchNorm and LeakyReLU).
    out: Vec<f32>,
    /// Normalized pre-activations and 1/σ per channel (BatchNorm stages).
    xhat: Vec<f32>,
    inv_std: Vec<f32>,
    /// Seconds spent in the stage's forward and backward passes, summed over steps.
    seconds: (f64, f64),
}

/// Where a training step's time goes, per stage (see [`FastTrain::stage_times`]).
#[derive(Clone, Debug, serde::Serialize)]
pub struct StageTime {
    /// E.g. `conv 16→32 64→32` or `convT 16→13 64→128` (channels, then sides).
    pub stage: String,
    pub forward_seconds: f64,
    pub backward_seconds: f64,
}

/// The training state: the stages of encoder then decoder, what each kept, the buffers.
pub struct FastTrain {
    stages: Vec<Stage>,
    kept: Vec<Kept>,
    input: Vec<f32>,
    cols: Vec<f32>,
    grad: Vec<f32>,
    grad_next: Vec<f32>,
    step: i32,
    /// Seconds in the loss (forward and gradient), summed over steps.
    loss_seconds: f64,
    /// The first stage trained: 0, or the decoder's first when the encoder is frozen (its
    /// stages are then neither run nor updated; the input is the latent).
    first: usize,
}

fn conv_linear(conv: &Conv2d) -> Linear {
    let m = ConvMatrix::of(conv);
    Linear {
        transposed: false,
        k: m.kernel,
        s: m.stride,
        p: m.pad,
        cin: m.cin,
        cout: m.cout,
        weight: Weight::new(m.weight),
        bias: Weight::new(m.bias),
    }
}

fn conv_transpose_linear(conv: &ConvTranspose2d) -> Linear {
    let [cin, cout, k, _] = conv.weight.val().dims();
    let w = to_vec(conv.weight.val());
    let mut weight = vec![0.0; cin * k * k * cout];
    for i in 0..cin {
        for o in 0..cout {
            for ky in 0..k {
                for kx in 0..k {
                    weight[i * k * k * cout + (ky * k + kx) * cout + o] =
                        w[((i * cout + o) * k + ky) * k + kx];
                }
            }
        }
    }
    let bias = conv
        .bias
        .as_ref()
        .map_or(vec![0.0; cout], |b| to_vec(b.val()));
    Linear {
        transposed: true,
        k,
        s: conv.stride[0],
        p: conv.padding[0],
        cin,
        cout,
        weight: Weight::new(weight),
        bias: Weight::new(bias),
    }
}

fn norm(n: &BatchNorm) -> Norm {
    Norm {
        gamma: Weight::new(to_vec(n.gamma.val())),
        beta: Weight::new(to_vec(n.beta.val())),
        mean: to_vec(n.running_mean.value()),
        var: to_vec(n.running_var.value()),
        eps: n.epsilon as f32,
        momentum: n.momentum as f32,
    }
}

impl FastTrain {
    /// The training state of `model` (its weights and BatchNorm statistics as they are now,
    /// fresh Adam moments).
    pub fn new(model: &Autoencoder) -> FastTrain {
        let (convs, norms, head) = model.encoder.parts();
        let (dhead, ups, dnorms) = model.decoder.parts();
        let mut stages = Vec::new();
        let mut side = IMAGE_SIZE as usize;
        let mut push = |linear: Linear, norm: Option<Norm>, leaky: bool| {
            let out = if linear.transposed {
                (side - 1) * linear.s + linear.k - 2 * linear.p
            } else {
                (side + 2 * linear.p - linear.k) / linear.s + 1
            };
            stages.push(Stage {
                linear,
                norm,
                leaky,
                side_in: side,
                side_out: out,
            });
            side = out;
        };
        push(conv_linear(&convs[0]), None, true);
        for (c, n) in convs[1..].iter().zip(norms) {
            push(conv_linear(c), Some(norm(n)), true);
        }
        push(conv_linear(head), None, false);
        push(conv_transpose_linear(dhead), Some(norm(&dnorms[0])), true);
        let last = ups.len() - 1;
        for (k, up) in ups.iter().enumerate() {
            let n = (k < last).then(|| norm(&dnorms[k + 1]));
            push(conv_transpose_linear(up), n, k < last);
        }
        let kept = stages.iter().map(|_| Kept::default()).collect();
        FastTrain {
            stages,
            kept,
            input: Vec::new(),
            cols: Vec::new(),
            grad: Vec::new(),
            grad_next: Vec::new(),
            step: 0,
            loss_seconds: 0.0,
            first: 0,
        }
    }

    /// From now on trains the decoder alone: the encoder's stages keep their values, and
    /// [`FastTrain::latent_step`] takes the latents an inference encoder computed.
    pub fn freeze_encoder(&mut self) {
        self.first = self
            .stages
            .iter()
            .position(|s| s.linear.transposed)
            .expect("a decoder stage");
    }

    /// Floats per image at the first trained stage's input (the latent's when frozen).
    fn input_len(&self) -> usize {
        let st = &self.stages[self.first];
        st.side_in * st.side_in * st.linear.cin
    }

    /// Seconds per stage (and the loss, last) since the start, summed over steps.
    pub fn stage_times(&self) -> Vec<StageTime> {
        let mut out: Vec<StageTime> = self
            .stages
            .iter()
            .zip(&self.kept)
            .map(|(st, kept)| {
                let l = &st.linear;
                StageTime {
                    stage: format!(
                        "{} {}→{} {}→{}",
                        if l.transposed { "convT" } else { "conv" },
                        l.cin,
                        l.cout,
                        st.side_in,
                        st.side_out
                    ),
                    forward_seconds: kept.seconds.0,
                    backward_seconds: kept.seconds.1,
                }
            })
            .collect();
        out.push(StageTime {
            stage: "loss".into(),
            forward_seconds: self.loss_seconds,
            backward_seconds: 0.0,
        });
        out
    }

    /// Steps taken (Adam's time).
    pub fn steps(&self) -> i32 {
        self.step
    }

    /// Forward and backward on `batch` HWC RGB images and their labels, with the class
    /// `weights`: the gradients are left in place, the loss (before any update) returned.
    pub fn loss_and_gradients(
        &mut self,
        rgb: &[u8],
        labels: &[u8],
        batch: usize,
        weights: &[f32; NUM_CLASSES],
    ) -> f32 {
        assert_eq!(rgb.len(), batch * RGB_BYTES, "expected {batch} RGB images");
        assert_eq!(self.first, 0, "a frozen encoder's step takes latents");
        self.input.clear();
        self.input
            .extend(rgb.iter().map(|&px| px as f32 / 127.5 - 1.0));
        self.run(labels, batch, weights)
    }

    /// [`FastTrain::loss_and_gradients`] of the decoder alone (after
    /// [`FastTrain::freeze_encoder`]), from `batch` latents.
    pub fn latent_loss_and_gradients(
        &mut self,
        latent: &[f32],
        labels: &[u8],
        batch: usize,
        weights: &[f32; NUM_CLASSES],
    ) -> f32 {
        assert!(self.first > 0, "the encoder is not frozen");
        assert_eq!(
            latent.len(),
            batch * self.input_len(),
            "expected {batch} latents"
        );
        self.input.clear();
        self.input.extend_from_slice(latent);
        self.run(labels, batch, weights)
    }

    /// Forward from `self.input` through the trained stages, the loss, backward.
    fn run(&mut self, labels: &[u8], batch: usize, weights: &[f32; NUM_CLASSES]) -> f32 {
        assert_eq!(
            labels.len(),
            batch * LABEL_BYTES,
            "expected {batch} label images"
        );
        for i in self.first..self.stages.len() {
            let t = Instant::now();
            self.forward_stage(i, batch);
            self.kept[i].seconds.0 += t.elapsed().as_secs_f64();
        }
        let n = self.stages.len();
        let t = Instant::now();
        let loss = cross_entropy(&self.kept[n - 1].out, labels, weights, &mut self.grad);
        self.loss_seconds += t.elapsed().as_secs_f64();
        for i in (self.first..n).rev() {
            let t = Instant::now();
            self.backward_stage(i, batch, i > self.first);
            self.kept[i].seconds.1 += t.elapsed().as_secs_f64();
            std::mem::swap(&mut self.grad, &mut self.grad_next);
        }
        loss
    }

    /// One training step: forward, backward, Adam with learning rate `lr`; returns the loss.
    pub fn step(
        &mut self,
        rgb: &[u8],
        labels: &[u8],
        batch: usize,
        weights: &[f32; NUM_CLASSES],
        lr: f64,
    ) -> f32 {
        let loss = self.loss_and_gradients(rgb, labels, batch, weights);
        self.adam(lr);
        loss
    }

    /// [`FastTrain::step`] of the decoder alone, from `batch` latents.
    pub fn latent_step(
        &mut self,
        latent: &[f32],
        labels: &[u8],
        batch: usize,
        weights: &[f32; NUM_CLASSES],
        lr: f64,
    ) -> f32 {
        let loss = self.latent_loss_and_gradients(latent, labels, batch, weights);
        self.adam(lr);
        loss
    }

    /// Adam on the trained stages.
    fn adam(&mut self, lr: f64) {
        self.step += 1;
        let (lr, t) = (lr as f32, self.step);
        self.stages[self.first..].par_iter_mut().for_each(|s| {
            s.linear.weight.adam(lr, t);
            s.linear.bias.adam(lr, t);
            if let Some(n) = &mut s.norm {
                n.gamma.adam(lr, t);
                n.beta.adam(lr, t);
            }
        });
    }

    fn forward_stage(&mut self, i: usize, batch: usize) {
        let (done, rest) = self.kept.split_at_mut(i);
        let input = if i == self.first {
            &self.input
        } else {
            &done[i - 1].out
        };
        let kept = &mut rest[0];
        let st = &mut self.stages[i];
        let l = &st.linear;
        let rows_out = batch * st.side_out * st.side_out;
        let k = l.k * l.k;
        if l.transposed {
            // col2im adds into it.
            zeroed(&mut kept.out, rows_out * l.cout);
            // cols[rows_in, k·k·cout] = input × W, scattered into the output.
            let rows_in = batch * st.side_in * st.side_in;
            self.cols.resize(rows_in * k * l.cout, 0.0);
            matmul(
                &mut self.cols,
                rows_in,
                k * l.cout,
                l.cin,
                input,
                RowMajor(l.cin),
                &l.weight.value,
                RowMajor(k * l.cout),
                false,
            );
            col2im(
                &self.cols,
                &mut kept.out,
                batch,
                st.side_out,
                st.side_in,
                l.k,
                l.s,
                l.p,
                l.cout,
            );
        } else {
            sized(&mut kept.out, rows_out * l.cout);
            self.cols.resize(rows_out * k * l.cin, 0.0);
            im2col(
                input,
                &mut self.cols,
                batch,
                st.side_in,
                st.side_out,
                l.k,
                l.s,
                l.p,
                l.cin,
            );
            matmul(
                &mut kept.out,
                rows_out,
                l.cout,
                k * l.cin,
                &self.cols,
                RowMajor(k * l.cin),
                &l.weight.value,
                RowMajor(l.cout),
                false,
            );
        }
        add_rows(&mut kept.out, &l.bias.value);
        if let Some(n) = &mut st.norm {
            batch_norm_forward(n, &mut kept.out, &mut kept.xhat, &mut kept.inv_std);
        }
        if st.leaky {
            kept.out.par_iter_mut().for_each(|x| {
                if *x < 0.0 {
                    *x *= SLOPE as f32;
                }
            });
        }
    }

    /// From `self.grad` (the loss's gradient at stage `i`'s output) to its parameters'
    /// gradients and, when `input_grad`, the gradient at its input into `self.grad_next`.
    // Long because a stage's backward pass is one sequence of products over buffers it borrows
    // from `self` at once (activation, convolution, bias, optional input gradient).
    fn backward_stage(&mut self, i: usize, batch: usize, input_grad: bool) {
        let kept = &self.kept[i];
        let input = if i == self.first {
            &self.input
        } else {
            &self.kept[i - 1].out
        };
        let st = &mut self.stages[i];
        let dy = &mut self.grad;
        if st.leaky {
            dy.par_iter_mut().zip(&kept.out).for_each(|(g, &y)| {
                if y < 0.0 {
                    *g *= SLOPE as f32;
                }
            });
        }
        if let Some(n) = &mut st.norm {
            batch_norm_backward(n, dy, &kept.xhat, &kept.inv_std);
        }
        let l = &mut st.linear;
        sum_rows(dy, &mut l.bias.grad);
        let k = l.k * l.k;
        let rows_out = batch * st.side_out * st.side_out;
        let rows_in = batch * st.side_in * st.side_in;
        let dx = &mut self.grad_next;
        if l.transposed {
            // dcols = im2col(dy) [rows_in, k·k·cout]; dW = inputᵀ·dcols; dx = dcols·Wᵀ.
            self.cols.resize(rows_in * k * l.cout, 0.0);
            im2col(
                dy,
                &mut self.cols,
                batch,
                st.side_out,
                st.side_in,
                l.k,
                l.s,
                l.p,
                l.cout,
            );
            matmul(
                &mut l.weight.grad,
                l.cin,
                k * l.cout,
                rows_in,
                input,
                Transposed(l.cin),
                &self.cols,
                RowMajor(k * l.cout),
                false,
            );
            if input_grad {
                dx.resize(rows_in * l.cin, 0.0);
                matmul(
                    dx,
                    rows_in,
                    l.cin,
                    k * l.cout,
                    &self.cols,
                    RowMajor(k * l.cout),
                    &l.weight.value,
                    Transposed(k * l.cout),
                    false,
                );
            }
        } else {
            // cols = im2col(input); dW = colsᵀ·dy; dx = col2im(dy·Wᵀ).
            let kk = k * l.cin;
            self.cols.resize(rows_out * kk, 0.0);
            im2col(
                input,
                &mut self.cols,
                batch,
                st.side_in,
                st.side_out,
                l.k,
                l.s,
                l.p,
                l.cin,
            );
            matmul(
                &mut l.weight.grad,
                kk,
                l.cout,
                rows_out,
                &self.cols,
                Transposed(kk),
                dy,
                RowMajor(l.cout),
                false,
            );
            if input_grad {
                matmul(
                    &mut self.cols,
                    rows_out,
                    kk,
                    l.cout,
                    dy,
                    RowMajor(l.cout),
                    &l.weight.value,
                    Transposed(l.cout),
                    false,
                );
                zeroed(dx, rows_in * l.cin);
                col2im(
                    &self.cols,
                    dx,
                    batch,
                    st.side_in,
                    st.side_out,
                    l.k,
                    l.s,
                    l.p,
                    l.cin,
                );
            }
        }
    }

    /// Every trained tensor, in a fixed order: per stage its weight, bias, then γ and β.
    fn weights(&self) -> impl Iterator<Item = &Weight> {
        self.stages.iter().flat_map(|s| {
            let n = s.norm.as_ref();
            [Some(&s.linear.weight), Some(&s.linear.bias)]
                .into_iter()
                .chain([n.map(|n| &n.gamma), n.map(|n| &n.beta)])
                .flatten()
        })
    }

    fn weights_mut(&mut self) -> impl Iterator<Item = &mut Weight> {
        self.stages.iter_mut().flat_map(|s| {
            let (lin, norm) = (&mut s.linear, s.norm.as_mut());
            let (gamma, beta) = match norm {
                Some(n) => (Some(&mut n.gamma), Some(&mut n.beta)),
                None => (None, None),
            };
            [Some(&mut lin.weight), Some(&mut lin.bias), gamma, beta]
                .into_iter()
                .flatten()
        })
    }

    /// Adam's state (step and moments) as bytes: `ADAM_MAGIC`, version u32, step u32, count
    /// u64 of floats, then every tensor's first and second moments (f32, little-endian).
    pub fn adam_state(&self) -> Vec<u8> {
        let floats: usize = self.weights().map(|w| 2 * w.m.len()).sum();
        let mut out = Vec::with_capacity(24 + 4 * floats);
        out.extend_from_slice(ADAM_MAGIC);
        out.extend_from_slice(&ADAM_VERSION.to_le_bytes());
        out.extend_from_slice(&(self.step as u32).to_le_bytes());
        out.extend_from_slice(&(floats as u64).to_le_bytes());
        for w in self.weights() {
            for x in w.m.iter().chain(&w.v) {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        out
    }

    /// Restores what [`FastTrain::adam_state`] wrote; a file of another shape or version is
    /// an error, and the state is then left as it was.
    pub fn restore_adam(&mut self, bytes: &[u8]) -> Result<(), String> {
        let head = 8 + 4 + 4 + 8;
        if bytes.len() < head || &bytes[..8] != ADAM_MAGIC {
            return Err("not a LatentDrive Adam state".into());
        }
        let word = |at: usize| {
            u32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
        };
        let version = word(8);
        if version != ADAM_VERSION {
            return Err(format!(
                "Adam state version {version}, this build reads {ADAM_VERSION}"
            ));
        }
        let step = word(12);
        let mut count = [0u8; 8];
        count.copy_from_slice(&bytes[16..24]);
        let floats = u64::from_le_bytes(count) as usize;
        let expected: usize = self.weights().map(|w| 2 * w.m.len()).sum();
        if floats != expected || bytes.len() != head + 4 * floats {
            return Err(format!(
                "an Adam state of {floats} floats in {} bytes, this model has {expected}",
                bytes.len()
            ));
        }
        let mut values = bytes[head..]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]));
        for w in self.weights_mut() {
            for x in w.m.iter_mut().chain(w.v.iter_mut()) {
                *x = values.next().unwrap_or(0.0);
            }
        }
        self.step = step as i32;
        Ok(())
    }

    /// Writes the trained values (weights and BatchNorm statistics) into `model`, which must
    /// have the architecture this state was made from.
    pub fn write_into(&self, model: &mut Autoencoder) {
        let device = model.encoder.parts().0[0].weight.val().device();
        let mut stages = self.stages.iter();
        let mut next = || stages.next().expect("as many stages as layers");
        {
            let (convs, norms, head) = model.encoder.parts_mut();
            let s = next();
            write_conv(&mut convs[0], &s.linear, &device);
            for (c, n) in convs[1..].iter_mut().zip(norms.iter_mut()) {
                let s = next();
                write_conv(c, &s.linear, &device);
                write_norm(n, s.norm.as_ref().expect("a BatchNorm stage"), &device);
            }
            write_conv(head, &next().linear, &device);
        }
        let (dhead, ups, dnorms) = model.decoder.parts_mut();
        let s = next();
        write_conv_transpose(dhead, &s.linear, &device);
        write_norm(
            &mut dnorms[0],
            s.norm.as_ref().expect("a BatchNorm stage"),
            &device,
        );
        for (k, up) in ups.iter_mut().enumerate() {
            let s = next();
            write_conv_transpose(up, &s.linear, &device);
            if let Some(n) = &s.norm {
                write_norm(&mut dnorms[k + 1], n, &device);
            }
        }
    }

    /// The gradients of every parameter, in burn's layouts and the order of
    /// [`FastTrain::write_into`]: per stage its weight, bias, then γ and β when it has a
    /// BatchNorm (for tests against burn's autodiff).
    pub fn gradients(&self) -> Vec<Vec<f32>> {
        let mut out = Vec::new();
        for s in &self.stages {
            let l = &s.linear;
            out.push(burn_layout(l, &l.weight.grad));
            out.push(l.bias.grad.clone());
            if let Some(n) = &s.norm {
                out.push(n.gamma.grad.clone());
                out.push(n.beta.grad.clone());
            }
        }
        out
    }
}

/// A weight of `l` (ours: `[k·k·cin, cout]` or `[cin, k·k·cout]`) in burn's layout
/// (`[cout, cin, k, k]` or `[cin, cout, k, k]`).
fn burn_layout(l: &Linear, w: &[f32]) -> Vec<f32> {
    let (k, cin, cout) = (l.k, l.cin, l.cout);
    let mut out = vec![0.0; w.len()];
    for i in 0..cin {
        for o in 0..cout {
            for ky in 0..k {
                for kx in 0..k {
                    let tap = ky * k + kx;
                    if l.transposed {
                        out[((i * cout + o) * k + ky) * k + kx] =
                            w[i * k * k * cout + tap * cout + o];
                    } else {
                        out[((o * cin + i) * k + ky) * k + kx] = w[(tap * cin + i) * cout + o];
                    }
                }
            }
        }
    }
    out
}

fn param<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Param<Tensor<D>> {
    Param::from_tensor(Tensor::from_data(TensorData::new(values, shape), device))
}

fn write_conv(conv: &mut Conv2d, l: &Linear, device: &Device) {
    conv.weight = param(
        burn_layout(l, &l.weight.value),
        [l.cout, l.cin, l.k, l.k],
        device,
    );
    conv.bias = Some(param(l.bias.value.clone(), [l.cout], device));
}

fn write_conv_transpose(conv: &mut ConvTranspose2d, l: &Linear, device: &Device) {
    conv.weight = param(
        burn_layout(l, &l.weight.value),
        [l.cin, l.cout, l.k, l.k],
        device,
    );
    conv.bias = Some(param(l.bias.value.clone(), [l.cout], device));
}

fn write_norm(bn: &mut BatchNorm, n: &Norm, device: &Device) {
    let c = n.mean.len();
    bn.gamma = param(n.gamma.value.clone(), [c], device);
    bn.beta = param(n.beta.value.clone(), [c], device);
    bn.running_mean = RunningState::new(Tensor::from_data(
        TensorData::new(n.mean.clone(), [c]),
        device,
    ));
    bn.running_var = RunningState::new(Tensor::from_data(
        TensorData::new(n.var.clone(), [c]),
        device,
    ));
}

/// `dst[m, n] (+)= lhs[m, k] × rhs[k, n]`; `dst` row-major; on the pool's threads when large.
#[allow(clippy::too_many_arguments)]
fn matmul(
    dst: &mut [f32],
    m: usize,
    n: usize,
    k: usize,
    lhs: &[f32],
    lhs_layout: Operand,
    rhs: &[f32],
    rhs_layout: Operand,
    accumulate: bool,
) {
    let (lhs, rhs) = ((lhs, lhs_layout), (rhs, rhs_layout));
    crate::fast::matmul_with(dst, [m, n, k], lhs, rhs, accumulate, true);
}

/// `cols[b·out·out + pixel, (ky, kx, c)] = big[b, oy·s − p + ky, ox·s − p + kx, c]` (0 outside).
#[allow(clippy::too_many_arguments)]
fn im2col(
    big: &[f32],
    cols: &mut [f32],
    batch: usize,
    side_big: usize,
    side_out: usize,
    k: usize,
    s: usize,
    p: usize,
    c: usize,
) {
    let row = k * k * c;
    let image = side_big * side_big * c;
    let rows = batch * side_out * side_out;
    let per_task = rows.div_ceil(4 * rayon::current_num_threads()).max(1);
    let window = Window {
        side: side_big,
        kernel: k,
        channels: c,
        stride: s,
        pad: p,
    };
    cols[..rows * row]
        .par_chunks_mut(row * per_task)
        .enumerate()
        .for_each(|(t, chunk)| {
            for (j, dst) in chunk.chunks_exact_mut(row).enumerate() {
                let r = t * per_task + j;
                let (b, pixel) = (r / (side_out * side_out), r % (side_out * side_out));
                let (oy, ox) = (pixel / side_out, pixel % side_out);
                let src = &big[b * image..(b + 1) * image];
                window.gather(src, oy, ox, dst);
            }
        });
}

/// The adjoint of [`im2col`]: `big[b, oy·s − p + ky, ox·s − p + kx, c] += cols[…]`, one image
/// per task (their pixels are apart).
#[allow(clippy::too_many_arguments)]
fn col2im(
    cols: &[f32],
    big: &mut [f32],
    batch: usize,
    side_big: usize,
    side_small: usize,
    k: usize,
    s: usize,
    p: usize,
    c: usize,
) {
    let row = k * k * c;
    let image = side_big * side_big * c;
    let per_image = side_small * side_small;
    big[..batch * image]
        .par_chunks_mut(image)
        .enumerate()
        .for_each(|(b, dst)| {
            for pixel in 0..per_image {
                let src = &cols[(b * per_image + pixel) * row..(b * per_image + pixel + 1) * row];
                let (oy, ox) = (pixel / side_small, pixel % side_small);
                for ky in 0..k {
                    let iy = (oy * s + ky) as isize - p as isize;
                    if iy < 0 || iy >= side_big as isize {
                        continue;
                    }
                    for kx in 0..k {
                        let ix = (ox * s + kx) as isize - p as isize;
                        if ix < 0 || ix >= side_big as isize {
                            continue;
                        }
                        let at = (iy as usize * side_big + ix as usize) * c;
                        let from = &src[(ky * k + kx) * c..(ky * k + kx + 1) * c];
                        for (d, v) in dst[at..at + c].iter_mut().zip(from) {
                            *d += v;
                        }
                    }
                }
            }
        });
}

/// `buf` with `n` floats whose values are about to be overwritten (not cleared).
fn sized(buf: &mut Vec<f32>, n: usize) {
    buf.resize(n, 0.0);
}

/// `buf` with `n` zeros.
fn zeroed(buf: &mut Vec<f32>, n: usize) {
    buf.clear();
    buf.resize(n, 0.0);
}

/// Adds `bias` to every row of `x`.
fn add_rows(x: &mut [f32], bias: &[f32]) {
    let c = bias.len();
    x.par_chunks_mut(c * 256).for_each(|rows| {
        for row in rows.chunks_exact_mut(c) {
            for (v, b) in row.iter_mut().zip(bias) {
                *v += b;
            }
        }
    });
}

/// Rows per block of the reductions: fixed, so that the sums come out the same whatever the
/// threads (blocks are summed in parallel, then in order).
const BLOCK_ROWS: usize = 1024;

/// Per-channel sums over the rows of `a` and `b` (both `[rows, c]`) of `f(a, b, channel)`, in
/// f64, deterministic: fixed blocks, summed in order.
fn channel_sums(
    a: &[f32],
    b: &[f32],
    c: usize,
    f: impl Fn(f32, f32, usize) -> f64 + Sync,
) -> Vec<f64> {
    assert_eq!(a.len(), b.len());
    let block = BLOCK_ROWS * c;
    let partials: Vec<Vec<f64>> = a
        .par_chunks(block)
        .zip(b.par_chunks(block))
        .map(|(a, b)| {
            let mut acc = vec![0f64; c];
            for (ra, rb) in a.chunks_exact(c).zip(b.chunks_exact(c)) {
                for (ch, ((s, &x), &y)) in acc.iter_mut().zip(ra).zip(rb).enumerate() {
                    *s += f(x, y, ch);
                }
            }
            acc
        })
        .collect();
    let mut total = vec![0f64; c];
    for p in partials {
        total.iter_mut().zip(p).for_each(|(t, v)| *t += v);
    }
    total
}

/// Per-column sums of the rows of `x` into `out` (its length is the column count).
fn sum_rows(x: &[f32], out: &mut [f32]) {
    let sums = channel_sums(x, x, out.len(), |v, _, _| v as f64);
    for (o, s) in out.iter_mut().zip(sums) {
        *o = s as f32;
    }
}

/// BatchNorm in training mode on rows of `x` (`[rows, C]`), in place: the batch's mean and
/// (biased) variance per channel, the running statistics moved towards them, `xhat` and
/// `inv_std` kept for the backward pass.
fn batch_norm_forward(n: &mut Norm, x: &mut [f32], xhat: &mut Vec<f32>, inv_std: &mut Vec<f32>) {
    let c = n.mean.len();
    let rows = x.len() / c;
    let mut mean = vec![0f32; c];
    sum_rows(x, &mut mean);
    mean.iter_mut().for_each(|m| *m /= rows as f32);
    let squares: Vec<f32> = channel_sums(x, x, c, |v, _, ch| {
        let d = (v - mean[ch]) as f64;
        d * d
    })
    .iter()
    .map(|s| (*s / rows as f64) as f32)
    .collect();
    inv_std.clear();
    inv_std.extend(squares.iter().map(|v| 1.0 / (v + n.eps).sqrt()));
    for ch in 0..c {
        n.mean[ch] = n.mean[ch] * (1.0 - n.momentum) + mean[ch] * n.momentum;
        n.var[ch] = n.var[ch] * (1.0 - n.momentum) + squares[ch] * n.momentum;
    }
    sized(xhat, x.len());
    let (gamma, beta, inv) = (&n.gamma.value, &n.beta.value, &*inv_std);
    x.par_chunks_mut(c * 256)
        .zip(xhat.par_chunks_mut(c * 256))
        .for_each(|(rows, hats)| {
            for (row, hat) in rows.chunks_exact_mut(c).zip(hats.chunks_exact_mut(c)) {
                for ch in 0..c {
                    let h = (row[ch] - mean[ch]) * inv[ch];
                    hat[ch] = h;
                    row[ch] = gamma[ch] * h + beta[ch];
                }
            }
        });
}

/// The backward pass of [`batch_norm_forward`]: `dy` (at its output) becomes the gradient at
/// its input; γ's and β's gradients are set.
fn batch_norm_backward(n: &mut Norm, dy: &mut [f32], xhat: &[f32], inv_std: &[f32]) {
    let c = inv_std.len();
    let rows = dy.len() / c;
    let sum_dy = channel_sums(dy, dy, c, |g, _, _| g as f64);
    let sum_dy_xhat = channel_sums(dy, xhat, c, |g, h, _| (g * h) as f64);
    for ch in 0..c {
        n.beta.grad[ch] = sum_dy[ch] as f32;
        n.gamma.grad[ch] = sum_dy_xhat[ch] as f32;
    }
    let gamma = &n.gamma.value;
    let m = rows as f32;
    let mean_dy: Vec<f32> = sum_dy.iter().map(|s| *s as f32 / m).collect();
    let mean_dy_xhat: Vec<f32> = sum_dy_xhat.iter().map(|s| *s as f32 / m).collect();
    dy.par_chunks_mut(c * 256)
        .zip(xhat.par_chunks(c * 256))
        .for_each(|(g, h)| {
            for (gr, hr) in g.chunks_exact_mut(c).zip(h.chunks_exact(c)) {
                for ch in 0..c {
                    gr[ch] = gamma[ch]
                        * inv_std[ch]
                        * (gr[ch] - mean_dy[ch] - hr[ch] * mean_dy_xhat[ch]);
                }
            }
        });
}

/// The class-weighted cross-entropy of logits (`[pixels, 13]`, channels last) against labels,
/// averaged over the pixels, and its gradient at the logits into `grad`.
fn cross_entropy(
    logits: &[f32],
    labels: &[u8],
    weights: &[f32; NUM_CLASSES],
    grad: &mut Vec<f32>,
) -> f32 {
    let pixels = labels.len();
    sized(grad, logits.len());
    let per_task = BLOCK_ROWS;
    let partials: Vec<f64> = grad
        .par_chunks_mut(NUM_CLASSES * per_task)
        .zip(logits.par_chunks(NUM_CLASSES * per_task))
        .zip(labels.par_chunks(per_task))
        .map(|((g, z), y)| {
            let mut sum = 0f64;
            for ((gp, zp), &label) in g
                .chunks_exact_mut(NUM_CLASSES)
                .zip(z.chunks_exact(NUM_CLASSES))
                .zip(y)
            {
                let label = (label as usize).min(NUM_CLASSES - 1);
                let max = zp.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut denom = 0f32;
                for (gi, &zi) in gp.iter_mut().zip(zp) {
                    *gi = (zi - max).exp();
                    denom += *gi;
                }
                let w = weights[label];
                let log_p = zp[label] - max - denom.ln();
                sum -= (w * log_p) as f64;
                let scale = w / pixels as f32;
                for gi in gp.iter_mut() {
                    *gi = *gi / denom * scale;
                }
                gp[label] -= scale;
            }
            sum
        })
        .collect();
    (partials.iter().sum::<f64>() / pixels as f64) as f32
}
