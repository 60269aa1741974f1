//! The Q-network's training arithmetic, written out: dense layers with ReLU between them, the
//! forward pass keeping each layer's output, the backward pass, per-tensor gradient clipping and
//! Adam, all on plain `f32` buffers that live as long as the learner (no allocation per update)
//! with the matrix products in `gemm`. It computes what burn's `Linear` + autodiff + `Adam`
//! computed for this network (the same initialization law, loss gradients, clipping rule and
//! Adam formula, burn's defaults β₁ 0.9, β₂ 0.999, ε 1e-5), without their per-operation
//! allocations and copies: on a 2-core machine the paper's update of 512 went from 2.0 ms to
//! about a third of that (BENCHMARKS.md).
//!
//! Layout: a layer's weight is `d_in × d_out`, row-major (burn's and the weights file's
//! layout); activations are `rows × width`, row-major.

use latentdrive_common::Rng;
use latentdrive_policy::qnet::{Layer, NetShape, QNetError, QPolicy};

/// One dense layer: `y = x·W + b`.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Dense {
    pub d_in: usize,
    pub d_out: usize,
    /// `d_in × d_out`, row-major.
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

/// The MLP: dense layers, ReLU after each but the last.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Net {
    pub layers: Vec<Dense>,
}

/// Adam's β₁, β₂ and ε (burn's defaults, which the learner always used).
const BETA_1: f32 = 0.9;
const BETA_2: f32 = 0.999;
const EPSILON: f32 = 1e-5;

impl Net {
    /// Fresh weights of `shape`: burn's default for `Linear` (Kaiming uniform with gain
    /// 1/√3), every weight and bias uniform in ±1/√d_in, drawn layer by layer (weight, then
    /// bias) from `seed`.
    pub fn init(shape: &NetShape, seed: u64) -> Net {
        let mut rng = Rng::new(seed);
        let layers = shape
            .layer_dims()
            .into_iter()
            .map(|(d_in, d_out)| {
                let bound = 1.0 / (d_in as f64).sqrt();
                let mut draw = |n: usize| -> Vec<f32> {
                    (0..n).map(|_| rng.range(-bound, bound) as f32).collect()
                };
                let w = draw(d_in * d_out);
                let b = draw(d_out);
                Dense { d_in, d_out, w, b }
            })
            .collect();
        Net { layers }
    }

    /// The weights of an inference policy.
    pub fn of_policy(policy: &QPolicy) -> Net {
        let layers = policy
            .layers()
            .iter()
            .map(|(d_in, d_out, w, b)| Dense {
                d_in: *d_in,
                d_out: *d_out,
                w: w.clone(),
                b: b.clone(),
            })
            .collect();
        Net { layers }
    }

    /// An inference copy of these weights.
    pub fn policy(&self, shape: &NetShape) -> Result<QPolicy, QNetError> {
        let layers: Vec<Layer> = self
            .layers
            .iter()
            .map(|l| (l.d_in, l.d_out, l.w.clone(), l.b.clone()))
            .collect();
        QPolicy::from_layers(shape.clone(), layers)
    }

    /// Copies `other`'s weights into these (same shape) without allocating.
    pub fn copy_from(&mut self, other: &Net) {
        for (a, b) in self.layers.iter_mut().zip(&other.layers) {
            a.w.copy_from_slice(&b.w);
            a.b.copy_from_slice(&b.b);
        }
    }

    /// The forward pass of `rows` inputs `x` (`rows × d_in`): each layer's output goes to
    /// `outs[i]` (`rows × d_out`, after the ReLU but for the last layer's, which is the
    /// Q-values).
    pub fn forward(&self, x: &[f32], rows: usize, outs: &mut [Vec<f32>], par: Par) {
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            let (before, rest) = outs.split_at_mut(i);
            let input = if i == 0 { x } else { &before[i - 1] };
            let out = &mut rest[0];
            out.clear();
            for _ in 0..rows {
                out.extend_from_slice(&layer.b);
            }
            // out (rows × d_out) += input (rows × d_in) · W (d_in × d_out)
            matmul(
                out,
                (rows, layer.d_out),
                Mat::rows(input, layer.d_in),
                Mat::rows(&layer.w, layer.d_out),
                layer.d_in,
                true,
                par,
            );
            if i < last {
                out.iter_mut().for_each(|v| *v = v.max(0.0));
            }
        }
    }

    /// The backward pass after [`Net::forward`] of `pass.x` into `pass.outs`: `d_out` is the
    /// loss's gradient with respect to the last layer's output (`rows × outputs`; overwritten);
    /// each layer's weight and bias gradients go to `grads`, `d_hidden` is scratch.
    pub fn backward(
        &self,
        pass: Pass,
        d_out: &mut Vec<f32>,
        d_hidden: &mut Vec<f32>,
        grads: &mut Grads,
        par: Par,
    ) {
        let Pass { x, rows, outs } = pass;
        for i in (0..self.layers.len()).rev() {
            let layer = &self.layers[i];
            let input = if i == 0 { x } else { &outs[i - 1] };
            let (gw, gb) = &mut grads.layers[i];
            // dW (d_in × d_out) = inputᵀ (d_in × rows) · dY (rows × d_out)
            matmul(
                gw,
                (layer.d_in, layer.d_out),
                Mat::cols(input, layer.d_in),
                Mat::rows(d_out, layer.d_out),
                rows,
                false,
                par,
            );
            gb.iter_mut().for_each(|g| *g = 0.0);
            for row in d_out.chunks_exact(layer.d_out) {
                gb.iter_mut().zip(row).for_each(|(g, d)| *g += d);
            }
            if i == 0 {
                break;
            }
            // dX (rows × d_in) = dY (rows × d_out) · Wᵀ (d_out × d_in), through the ReLU.
            d_hidden.clear();
            d_hidden.resize(rows * layer.d_in, 0.0);
            matmul(
                d_hidden,
                (rows, layer.d_in),
                Mat::rows(d_out, layer.d_out),
                Mat::cols(&layer.w, layer.d_out),
                layer.d_out,
                false,
                par,
            );
            d_hidden
                .iter_mut()
                .zip(input)
                .for_each(|(d, a)| *d = if *a > 0.0 { *d } else { 0.0 });
            std::mem::swap(d_out, d_hidden);
        }
    }
}

/// A forward pass to go back through: its input (`rows × d_in`) and each layer's output.
#[derive(Clone, Copy)]
pub(crate) struct Pass<'a> {
    pub x: &'a [f32],
    pub rows: usize,
    pub outs: &'a [Vec<f32>],
}

/// Gradients (or Adam moments) of every weight and bias, shaped as a [`Net`]'s.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Grads {
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Grads {
    pub fn zeros(net: &Net) -> Grads {
        Grads {
            layers: net
                .layers
                .iter()
                .map(|l| (vec![0.0; l.w.len()], vec![0.0; l.b.len()]))
                .collect(),
        }
    }

    /// Every tensor, weight then bias, input side first.
    pub fn tensors(&self) -> impl Iterator<Item = &Vec<f32>> {
        self.layers.iter().flat_map(|(w, b)| [w, b])
    }

    pub fn tensors_mut(&mut self) -> impl Iterator<Item = &mut Vec<f32>> {
        self.layers.iter_mut().flat_map(|(w, b)| [w, b])
    }

    /// Scales each tensor whose L2 norm passes `max_norm` down to it (burn's
    /// `GradientClipping::Norm`, applied to each parameter alone:
    /// `g · min(1, max_norm / (‖g‖ + f32::MIN_POSITIVE))`).
    pub fn clip_each(&mut self, max_norm: f32) {
        for g in self.tensors_mut() {
            let norm = g.iter().map(|x| x * x).sum::<f32>().sqrt();
            let coef = (max_norm / (norm + f32::MIN_POSITIVE)).min(1.0);
            if coef < 1.0 {
                g.iter_mut().for_each(|x| *x *= coef);
            }
        }
    }
}

/// Adam's state: both moments of every parameter and the step count.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Adam {
    pub m: Grads,
    pub v: Grads,
    /// Steps taken (0: none; the moments are then zero).
    pub time: u64,
}

impl Adam {
    pub fn new(net: &Net) -> Adam {
        Adam {
            m: Grads::zeros(net),
            v: Grads::zeros(net),
            time: 0,
        }
    }

    /// One step of `lr` on `net` with `grads` (burn's formula: `θ −= lr · m·√(1−β₂ᵗ)/(1−β₁ᵗ) /
    /// (√v + ε·√(1−β₂ᵗ))`, the bias-corrected Adam).
    pub fn step(&mut self, net: &mut Net, grads: &Grads, lr: f32) {
        self.time += 1;
        let t = self.time.min(i32::MAX as u64) as i32;
        let correction_2 = (1.0 - BETA_2.powi(t)).sqrt();
        let factor = correction_2 / (1.0 - BETA_1.powi(t));
        let eps = EPSILON * correction_2;
        let params = net.layers.iter_mut().flat_map(|l| [&mut l.w, &mut l.b]);
        let moments = self.m.tensors_mut().zip(self.v.tensors_mut());
        for ((p, g), (m, v)) in params.zip(grads.tensors()).zip(moments) {
            for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                *m = *m * BETA_1 + g * (1.0 - BETA_1);
                *v = *v * BETA_2 + g * g * (1.0 - BETA_2);
                *p -= lr * (*m * factor / (v.sqrt() + eps));
            }
        }
    }
}

/// A matrix operand: a slice with its strides (`row` between rows, `col` between columns).
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    row: isize,
    col: isize,
}

impl<'a> Mat<'a> {
    /// A row-major matrix `width` columns wide.
    fn rows(data: &'a [f32], width: usize) -> Mat<'a> {
        Mat {
            data,
            row: width as isize,
            col: 1,
        }
    }

    /// The transpose of a row-major matrix `width` columns wide.
    fn cols(data: &'a [f32], width: usize) -> Mat<'a> {
        Mat {
            data,
            row: 1,
            col: width as isize,
        }
    }
}

/// How many threads the matrix products use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Par(pub usize);

/// `dst (m × n, row-major) = [dst +] lhs (m × k) · rhs (k × n)`, on `par` threads (of rayon's
/// global pool when more than one).
#[allow(clippy::too_many_arguments)]
fn matmul(
    dst: &mut [f32],
    (m, n): (usize, usize),
    lhs: Mat,
    rhs: Mat,
    k: usize,
    add: bool,
    par: Par,
) {
    assert!(dst.len() >= m * n, "matmul: destination too small");
    // Every index the strides reach lies inside its slice.
    let last = |a: Mat, r: usize, c: usize| {
        (r.saturating_sub(1) as isize * a.row + c.saturating_sub(1) as isize * a.col) as usize
    };
    assert!(
        m == 0 || k == 0 || last(lhs, m, k) < lhs.data.len(),
        "matmul: lhs too small"
    );
    assert!(
        k == 0 || n == 0 || last(rhs, k, n) < rhs.data.len(),
        "matmul: rhs too small"
    );
    let parallelism = match par.0 {
        0 | 1 => gemm::Parallelism::None,
        n => gemm::Parallelism::Rayon(n),
    };
    // SAFETY: the three operands are valid for the extents checked above, and `dst` is
    // borrowed mutably, so it does not alias `lhs` or `rhs`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            add,
            lhs.data.as_ptr(),
            lhs.col,
            lhs.row,
            rhs.data.as_ptr(),
            rhs.col,
            rhs.row,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The same products by the textbook loop.
    fn naive(lhs: Mat, rhs: Mat, m: usize, n: usize, k: usize) -> Vec<f32> {
        let at =
            |a: Mat, r: usize, c: usize| a.data[(r as isize * a.row + c as isize * a.col) as usize];
        let mut out = vec![0.0; m * n];
        for r in 0..m {
            for c in 0..n {
                out[r * n + c] = (0..k).map(|j| at(lhs, r, j) * at(rhs, j, c)).sum();
            }
        }
        out
    }

    fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| (x - y).abs() <= tol * (1.0 + y.abs()))
    }

    #[test]
    fn matmul_agrees_with_the_loop_for_plain_and_transposed_operands() {
        let mut rng = Rng::new(3);
        let mut v =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect() };
        let (m, n, k) = (37, 11, 5);
        let (a, b, at, bt) = (v(m * k), v(k * n), v(k * m), v(n * k));
        for (lhs, rhs) in [
            (Mat::rows(&a, k), Mat::rows(&b, n)),
            (Mat::cols(&at, m), Mat::rows(&b, n)),
            (Mat::rows(&a, k), Mat::cols(&bt, k)),
        ] {
            let want = naive(lhs, rhs, m, n, k);
            let mut got = vec![0.0; m * n];
            matmul(&mut got, (m, n), lhs, rhs, k, false, Par(1));
            assert!(close(&got, &want, 1e-5));
            // Accumulating adds the product to what is there.
            let mut acc = vec![1.0; m * n];
            matmul(&mut acc, (m, n), lhs, rhs, k, true, Par(1));
            let plus: Vec<f32> = want.iter().map(|x| x + 1.0).collect();
            assert!(close(&acc, &plus, 1e-5));
        }
    }

    /// ½·Σ (Q(x)·c)², a scalar of the outputs, for finite differences.
    fn objective(net: &Net, x: &[f32], rows: usize, c: &[f32]) -> f64 {
        let mut outs = vec![Vec::new(); net.layers.len()];
        net.forward(x, rows, &mut outs, Par(1));
        let q = outs.last().unwrap();
        q.iter()
            .zip(c)
            .map(|(q, c)| 0.5 * (q * c) as f64 * (q * c) as f64)
            .sum()
    }

    #[test]
    fn backward_gives_the_gradient_finite_differences_measure() {
        let shape = NetShape::new(&[7, 5], 3).unwrap();
        let net = Net::init(&shape, 11);
        let rows = 6;
        let mut rng = Rng::new(4);
        let x: Vec<f32> = (0..rows * shape.input_width())
            .map(|_| rng.range(-1.0, 1.0) as f32)
            .collect();
        let c: Vec<f32> = (0..rows * 3).map(|_| rng.range(0.5, 1.5) as f32).collect();
        let mut outs = vec![Vec::new(); net.layers.len()];
        net.forward(&x, rows, &mut outs, Par(1));
        let mut d_out: Vec<f32> = outs[2].iter().zip(&c).map(|(q, c)| q * c * c).collect();
        let mut grads = Grads::zeros(&net);
        let pass = Pass {
            x: &x,
            rows,
            outs: &outs,
        };
        net.backward(pass, &mut d_out, &mut Vec::new(), &mut grads, Par(1));
        let h = 1e-3f32;
        let mut checked = 0;
        for li in 0..net.layers.len() {
            for (pi, is_bias) in [(0usize, false), (1, false), (0, true)] {
                let mut plus = net.clone();
                let mut minus = net.clone();
                let (p, q) = if is_bias {
                    (&mut plus.layers[li].b[pi], &mut minus.layers[li].b[pi])
                } else {
                    (&mut plus.layers[li].w[pi], &mut minus.layers[li].w[pi])
                };
                *p += h;
                *q -= h;
                let numeric = (objective(&plus, &x, rows, &c) - objective(&minus, &x, rows, &c))
                    / (2.0 * h as f64);
                let (gw, gb) = &grads.layers[li];
                let analytic = if is_bias { gb[pi] } else { gw[pi] } as f64;
                assert!(
                    (numeric - analytic).abs() < 2e-3 * (1.0 + analytic.abs()),
                    "layer {li} {} {pi}: numeric {numeric}, analytic {analytic}",
                    if is_bias { "bias" } else { "weight" }
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 9);
    }

    #[test]
    fn the_forward_pass_is_the_policys() {
        let shape = NetShape::new(&[9, 4], 5)
            .unwrap()
            .with_previous_action(true);
        let net = Net::init(&shape, 2);
        let policy = net.policy(&shape).unwrap();
        let rows = 13;
        let mut rng = Rng::new(8);
        let x: Vec<f32> = (0..rows * shape.input_width())
            .map(|_| rng.range(-2.0, 2.0) as f32)
            .collect();
        let mut outs = vec![Vec::new(); net.layers.len()];
        net.forward(&x, rows, &mut outs, Par(1));
        assert!(close(
            outs.last().unwrap(),
            &policy.q_values(&x, rows),
            1e-5
        ));
        assert_eq!(Net::of_policy(&policy), net);
    }

    #[test]
    fn clipping_scales_only_the_tensors_above_the_norm() {
        let net = Net::init(&NetShape::new(&[2], 2).unwrap(), 1);
        let mut g = Grads::zeros(&net);
        g.layers[0].1 = vec![3.0, 4.0];
        g.layers[1].1 = vec![0.3, 0.4];
        g.clip_each(1.0);
        assert!(close(&g.layers[0].1, &[0.6, 0.8], 1e-6));
        assert_eq!(g.layers[1].1, vec![0.3, 0.4]);
    }

    #[test]
    fn adam_takes_its_first_step_of_the_learning_rate_against_the_gradient() {
        // At t = 1 the bias-corrected step is lr · g / (|g| + ε): lr · sign(g) for |g| ≫ ε.
        let mut net = Net::init(&NetShape::new(&[2], 2).unwrap(), 1);
        let before = net.clone();
        let mut g = Grads::zeros(&net);
        g.layers[0].0 = vec![2.0; g.layers[0].0.len()];
        g.layers[1].1 = vec![-0.5, 0.0];
        let mut adam = Adam::new(&net);
        adam.step(&mut net, &g, 0.01);
        assert_eq!(adam.time, 1);
        for (a, b) in net.layers[0].w.iter().zip(&before.layers[0].w) {
            assert!((b - a - 0.01).abs() < 1e-6);
        }
        assert!((net.layers[1].b[0] - before.layers[1].b[0] - 0.01).abs() < 1e-6);
        // Parameters with a zero gradient do not move.
        assert_eq!(net.layers[0].b, before.layers[0].b);
    }
}
