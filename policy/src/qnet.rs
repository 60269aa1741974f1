//! The control model: an MLP from the 64-float latent to one Q-value per action, its weights
//! files (safetensors), and [`QPolicy`], the inference-only copy that actors act with.
//!
//! Input: the latent, and for a network that sees the previous action (`learner.previous_action`)
//! that action one-hot after it (all zeros at an episode's first step): 64 or 64 + `num_actions`
//! floats a row ([`NetShape::push_input`] builds a row).
//!
//! Layers: input → hidden widths → `num_actions` ([`NetShape`]; the paper's hidden widths are
//! [`HIDDEN`] = 100, 50, 25, 15, 8), ReLU between layers and none on the output. Tensors are
//! named `layers.{i}.weight` (`[d_in, d_out]`, burn's layout) and `layers.{i}.bias`
//! (`[d_out]`), `i` from 0, input side first.

use burn::module::{Param, ParamId};
use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::activation::relu;
use latentdrive_common::transition::LATENT_DIM;
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;
use std::sync::Mutex;

/// The paper's widths of the hidden layers, input side first.
pub const HIDDEN: [usize; 5] = [100, 50, 25, 15, 8];

pub use latentdrive_common::config::{
    MAX_ACTIONS, MAX_HIDDEN_LAYERS, MAX_HIDDEN_WIDTH, MIN_ACTIONS,
};

/// Why a weights buffer was refused.
#[derive(Debug, thiserror::Error)]
pub enum QNetError {
    /// The requested action count is outside `MIN_ACTIONS..=MAX_ACTIONS`.
    #[error("invalid action count {0} (expected {MIN_ACTIONS}..={MAX_ACTIONS})")]
    ActionCount(usize),
    /// The hidden widths are not 0..=MAX_HIDDEN_LAYERS widths of 1..=MAX_HIDDEN_WIDTH.
    #[error(
        "invalid hidden widths {0:?} (expected at most {MAX_HIDDEN_LAYERS} widths of 1..={MAX_HIDDEN_WIDTH})"
    )]
    Hidden(Vec<usize>),
    /// Not a safetensors container (truncated, random bytes, bad header).
    #[error("not a safetensors file: {0}")]
    Format(String),
    /// The file's tensors are not exactly those of the network.
    #[error(
        "not a Q-network with {num_actions} actions: missing {missing:?}, unexpected {unexpected:?}"
    )]
    Tensors {
        num_actions: usize,
        missing: Vec<String>,
        unexpected: Vec<String>,
    },
    /// A tensor has the wrong shape (e.g. a 5-action network loaded as a 3-action one).
    #[error("tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// A tensor is not stored as little-endian f32.
    #[error("tensor `{name}` has dtype {found}, expected F32")]
    Dtype { name: String, found: String },
    /// A tensor holds NaN or infinity.
    #[error("tensor `{name}` holds a non-finite value")]
    NonFinite { name: String },
    /// burn-store failed (serializing, or applying a file that passed the checks above).
    #[error("weights store: {0}")]
    Store(String),
}

/// The Q-network: an MLP from latent to Q-values.
#[derive(Module, Debug)]
pub struct QNetwork {
    /// The six linear layers, input side first.
    layers: Vec<Linear>,
}

/// A network's shape: the widths of its hidden layers, the size of its action set, and
/// whether its input holds the previous action after the [`LATENT_DIM`]-float latent.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NetShape {
    hidden: Vec<usize>,
    num_actions: usize,
    previous_action: bool,
}

impl NetShape {
    /// A shape, checked: `MIN_ACTIONS..=MAX_ACTIONS` actions (as `sim.actions`), at most [`MAX_HIDDEN_LAYERS`] hidden
    /// layers of `1..=MAX_HIDDEN_WIDTH` units.
    pub fn new(hidden: &[usize], num_actions: usize) -> Result<NetShape, QNetError> {
        if !(MIN_ACTIONS..=MAX_ACTIONS).contains(&num_actions) {
            return Err(QNetError::ActionCount(num_actions));
        }
        if hidden.len() > MAX_HIDDEN_LAYERS
            || hidden.iter().any(|w| !(1..=MAX_HIDDEN_WIDTH).contains(w))
        {
            return Err(QNetError::Hidden(hidden.to_vec()));
        }
        Ok(NetShape {
            hidden: hidden.to_vec(),
            num_actions,
            previous_action: false,
        })
    }

    /// The same network seeing (or not) the previous action, one-hot, after the latent.
    pub fn with_previous_action(mut self, previous_action: bool) -> NetShape {
        self.previous_action = previous_action;
        self
    }

    /// The paper's network for `num_actions` actions.
    pub fn paper(num_actions: usize) -> Result<NetShape, QNetError> {
        NetShape::new(&HIDDEN, num_actions)
    }

    /// The shape a weights file's `layers.{i}.weight` tensors describe, for a reader that does
    /// not know the widths beforehand (an actor takes the network the learner broadcasts): the
    /// hidden widths, and from the first layer's input width whether it sees the previous
    /// action. Only the shape is read here; [`QNetwork::from_bytes`] then checks the file
    /// against it.
    pub fn of_file(bytes: &[u8], num_actions: usize) -> Result<NetShape, QNetError> {
        let file = SafeTensors::deserialize(bytes).map_err(|e| QNetError::Format(e.to_string()))?;
        let first = "layers.0.weight";
        // A first layer of any other shape is checked as a latent-only one, as a whole.
        let previous_action = match file.tensor(first).map(|t| t.shape().to_vec()) {
            Ok(dims) => dims.len() == 2 && input_sees_previous_action(dims[0], num_actions),
            Err(_) => false,
        };
        let mut hidden = Vec::new();
        while hidden.len() <= MAX_HIDDEN_LAYERS {
            let name = format!("layers.{}.weight", hidden.len() + 1);
            if !file.names().contains(&name.as_str()) {
                break;
            }
            let weight = file
                .tensor(&name)
                .map_err(|e| QNetError::Format(e.to_string()))?;
            match weight.shape() {
                &[d_in, _] => hidden.push(d_in),
                other => {
                    return Err(QNetError::Shape {
                        name,
                        expected: vec![0, 0],
                        found: other.to_vec(),
                    });
                }
            }
        }
        Ok(NetShape::new(&hidden, num_actions)?.with_previous_action(previous_action))
    }

    /// The hidden widths, input side first.
    pub fn hidden(&self) -> &[usize] {
        &self.hidden
    }

    /// The size of the action set.
    pub fn num_actions(&self) -> usize {
        self.num_actions
    }

    /// Whether the input holds the previous action after the latent.
    pub fn previous_action(&self) -> bool {
        self.previous_action
    }

    /// Floats per input row: the latent's, plus `num_actions` with the previous action.
    pub fn input_width(&self) -> usize {
        LATENT_DIM
            + if self.previous_action {
                self.num_actions
            } else {
                0
            }
    }

    /// Appends one input row to `out`: `latent`, then, for a network that sees the previous
    /// action, `previous` one-hot (all zeros for `None`, an episode's first step).
    ///
    /// # Panics
    ///
    /// If `latent` is not [`LATENT_DIM`] floats or `previous` is not an action.
    pub fn push_input(&self, out: &mut Vec<f32>, latent: &[f32], previous: Option<u8>) {
        assert_eq!(latent.len(), LATENT_DIM, "a latent is {LATENT_DIM} floats");
        out.extend_from_slice(latent);
        if self.previous_action {
            let at = out.len();
            out.resize(at + self.num_actions, 0.0);
            if let Some(a) = previous {
                out[at + a as usize] = 1.0;
            }
        }
    }

    /// `(d_in, d_out)` of each layer, input side first.
    /// `(d_in, d_out)` of each layer, input side first.
    pub fn layer_dims(&self) -> Vec<(usize, usize)> {
        let mut widths = vec![self.input_width()];
        widths.extend(&self.hidden);
        widths.push(self.num_actions);
        widths.windows(2).map(|w| (w[0], w[1])).collect()
    }

    /// Every tensor the weights file of this network holds, with its shape.
    fn expected_tensors(&self) -> BTreeMap<String, Vec<usize>> {
        let mut out = BTreeMap::new();
        for (i, (d_in, d_out)) in self.layer_dims().into_iter().enumerate() {
            out.insert(format!("layers.{i}.weight"), vec![d_in, d_out]);
            out.insert(format!("layers.{i}.bias"), vec![d_out]);
        }
        out
    }
}

/// Whether a first layer `input` floats wide reads the previous action after the latent.
fn input_sees_previous_action(input: usize, num_actions: usize) -> bool {
    input == LATENT_DIM + num_actions
}

/// A parameter with a fixed id. burn keys optimizer state by parameter id and ids are random
/// by default; fixed ids let a network rebuilt from a checkpoint pick up its saved Adam moments.
fn with_id<const D: usize>(param: Param<Tensor<D>>, id: u64) -> Param<Tensor<D>> {
    let (_, value, mapper) = param.consume();
    Param::from_mapped_value(ParamId::from(id), value, mapper)
}

impl QNetwork {
    /// A freshly initialized network (burn's default Kaiming-uniform init, drawn from the
    /// device's generator: seed it with `device.seed(..)` for reproducible weights).
    pub fn new(shape: &NetShape, device: &Device) -> QNetwork {
        let layers = shape
            .layer_dims()
            .into_iter()
            .enumerate()
            .map(|(i, (d_in, d_out))| {
                let layer = LinearConfig::new(d_in, d_out).init(device);
                let id = 2 * i as u64 + 1;
                Linear {
                    weight: with_id(layer.weight, id),
                    bias: layer.bias.map(|b| with_id(b, id + 1)),
                }
            })
            .collect();
        QNetwork { layers }
    }

    /// Q-values `[batch, num_actions]` of inputs `[batch, input_width]` ([`NetShape::push_input`]).
    pub fn forward(&self, latents: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        let mut x = latents;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        x
    }

    /// The network's shape.
    pub fn shape(&self) -> NetShape {
        let dims: Vec<usize> = self
            .layers
            .iter()
            .map(|l| l.weight.val().dims()[1])
            .collect();
        let num_actions = dims[dims.len() - 1];
        let input = self.layers[0].weight.val().dims()[0];
        NetShape {
            hidden: dims[..dims.len() - 1].to_vec(),
            num_actions,
            previous_action: input_sees_previous_action(input, num_actions),
        }
    }

    /// The layer widths, e.g. `mlp 64-100-50-25-15-8-3 relu` (`mlp 67-…` with the previous
    /// action).
    pub fn architecture(&self) -> String {
        architecture(&self.shape())
    }

    /// Size of the action set (width of the output layer).
    pub fn num_actions(&self) -> usize {
        self.layers.last().map_or(0, |l| l.weight.val().dims()[1])
    }

    /// The weights as a safetensors file (burn naming). The same weights always give the same
    /// bytes (one metadata entry, as burn's default ones come out in random order).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut store = SafetensorsStore::from_bytes(None)
            .clear_metadata()
            .metadata("architecture", self.architecture());
        // Writing a module's own f32 tensors to memory cannot fail.
        self.save_into(&mut store)
            .expect("serializing Q-network weights");
        store.get_bytes().expect("serialized Q-network weights")
    }

    /// A network from a weights file, on `device`. The file must hold exactly a network of
    /// `shape` (no tensor missing or extra, every shape right, f32) and only finite values;
    /// anything else is an error, never a panic.
    pub fn from_bytes(
        bytes: &[u8],
        shape: &NetShape,
        device: &Device,
    ) -> Result<QNetwork, QNetError> {
        check_weights(bytes, shape)?;
        let mut net = QNetwork::new(shape, device);
        let mut store = SafetensorsStore::from_bytes(Some(bytes.to_vec())).allow_partial(false);
        let result = net
            .load_from(&mut store)
            .map_err(|e| QNetError::Store(e.to_string()))?;
        if !result.is_success() || !result.missing.is_empty() || !result.unused.is_empty() {
            return Err(QNetError::Store(format!(
                "does not fit: missing {:?}, unused {:?}, errors {:?}",
                result.missing, result.unused, result.errors
            )));
        }
        Ok(net)
    }
}

/// Checks a weights file against the architecture before burn sees it (burn-store aborts the
/// process if applying a tensor panics, so nothing questionable may reach it).
fn check_weights(bytes: &[u8], shape: &NetShape) -> Result<(), QNetError> {
    let file = SafeTensors::deserialize(bytes).map_err(|e| QNetError::Format(e.to_string()))?;
    let expected = shape.expected_tensors();
    let names = file.names();
    let missing: Vec<String> = expected
        .keys()
        .filter(|k| !names.contains(&k.as_str()))
        .cloned()
        .collect();
    let mut unexpected: Vec<String> = names
        .iter()
        .filter(|n| !expected.contains_key(**n))
        .map(|n| n.to_string())
        .collect();
    unexpected.sort();
    if !missing.is_empty() || !unexpected.is_empty() {
        return Err(QNetError::Tensors {
            num_actions: shape.num_actions,
            missing,
            unexpected,
        });
    }
    for (name, shape) in &expected {
        let view = file
            .tensor(name)
            .map_err(|e| QNetError::Format(e.to_string()))?;
        if view.shape() != shape.as_slice() {
            return Err(QNetError::Shape {
                name: name.clone(),
                expected: shape.clone(),
                found: view.shape().to_vec(),
            });
        }
        if view.dtype() != Dtype::F32 {
            return Err(QNetError::Dtype {
                name: name.clone(),
                found: format!("{:?}", view.dtype()),
            });
        }
        let finite = view
            .data()
            .chunks_exact(4)
            .all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite());
        if !finite {
            return Err(QNetError::NonFinite { name: name.clone() });
        }
    }
    Ok(())
}

/// Index of the largest value; ties go to the lowest index, NaN never wins.
pub fn argmax(values: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in values.iter().enumerate().skip(1) {
        if v > values[best] || values[best].is_nan() && !v.is_nan() {
            best = i;
        }
    }
    best
}

/// An inference-only Q-network, for actors and evaluation: the network's weights as plain
/// arrays and a forward pass of its own (for the actors' batches of a few latents a tensor
/// library costs more in setting up than in arithmetic), into buffers kept between calls. It
/// computes [`QNetwork::forward`] to float rounding (tested).
#[derive(Debug)]
pub struct QPolicy {
    /// `(d_in, d_out, weight [d_in × d_out] row-major, bias [d_out])` per layer, input first.
    layers: Vec<Layer>,
    shape: NetShape,
    /// The two activation buffers of the forward pass.
    scratch: Mutex<[Vec<f32>; 2]>,
}

impl Clone for QPolicy {
    fn clone(&self) -> Self {
        QPolicy {
            layers: self.layers.clone(),
            shape: self.shape.clone(),
            scratch: Mutex::default(),
        }
    }
}

impl QPolicy {
    /// The policy of a network (its weights as they are now).
    pub fn new(net: &QNetwork) -> QPolicy {
        let layers = net
            .layers
            .iter()
            .map(|l| {
                let [d_in, d_out] = l.weight.val().dims();
                let w = to_f32(l.weight.val());
                let b = l
                    .bias
                    .as_ref()
                    .map_or_else(|| vec![0.0; d_out], |b| to_f32(b.val()));
                (d_in, d_out, w, b)
            })
            .collect();
        QPolicy {
            layers,
            shape: net.shape(),
            scratch: Mutex::default(),
        }
    }

    /// A policy from a weights file holding a network of `shape` (see
    /// [`QNetwork::from_bytes`]).
    pub fn from_bytes(bytes: &[u8], shape: &NetShape) -> Result<QPolicy, QNetError> {
        let net = QNetwork::from_bytes(bytes, shape, &Device::default())?;
        Ok(QPolicy::new(&net))
    }

    /// A policy from a weights file of any hidden widths with `num_actions` outputs (the
    /// widths are read from the file, [`NetShape::of_file`], then checked as a whole).
    pub fn from_any_bytes(bytes: &[u8], num_actions: usize) -> Result<QPolicy, QNetError> {
        QPolicy::from_bytes(bytes, &NetShape::of_file(bytes, num_actions)?)
    }

    /// A policy of `shape` from its layers, `(d_in, d_out, weight [d_in × d_out] row-major,
    /// bias [d_out])` input side first, as a trainer that keeps its weights in plain memory
    /// holds them. The dimensions must be the shape's (the values are taken as they are, as
    /// [`QPolicy::new`] takes a network's: files are checked where they are read).
    pub fn from_layers(shape: NetShape, layers: Vec<Layer>) -> Result<QPolicy, QNetError> {
        let dims = shape.layer_dims();
        if layers.len() != dims.len() {
            return Err(QNetError::Store(format!(
                "{} layers for a network of {}",
                layers.len(),
                dims.len()
            )));
        }
        for (i, ((d_in, d_out, w, b), &(e_in, e_out))) in layers.iter().zip(&dims).enumerate() {
            let found = vec![*d_in, *d_out];
            if found != [e_in, e_out] || w.len() != e_in * e_out || b.len() != e_out {
                return Err(QNetError::Shape {
                    name: format!("layers.{i}.weight"),
                    expected: vec![e_in, e_out],
                    found,
                });
            }
        }
        Ok(QPolicy {
            layers,
            shape,
            scratch: Mutex::default(),
        })
    }

    /// The layers, `(d_in, d_out, weight [d_in × d_out] row-major, bias [d_out])`, input first.
    pub fn layers(&self) -> &[Layer] {
        &self.layers
    }

    /// The weights as a safetensors file: the same file [`QNetwork::to_bytes`] writes for the
    /// same weights (tensor names, shapes, f32, the `architecture` metadata entry).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut views = Vec::with_capacity(2 * self.layers.len());
        let bytes: Vec<(Vec<u8>, Vec<u8>)> = self
            .layers
            .iter()
            .map(|(_, _, w, b)| (le_bytes(w), le_bytes(b)))
            .collect();
        for (i, ((d_in, d_out, _, _), (w, b))) in self.layers.iter().zip(&bytes).enumerate() {
            views.push((
                format!("layers.{i}.weight"),
                f32_view(vec![*d_in, *d_out], w),
            ));
            views.push((format!("layers.{i}.bias"), f32_view(vec![*d_out], b)));
        }
        let metadata = std::collections::HashMap::from([(
            "architecture".to_string(),
            architecture(&self.shape),
        )]);
        safetensors::serialize(views, Some(metadata)).expect("serializing Q-network weights")
    }

    /// Size of the action set.
    pub fn num_actions(&self) -> usize {
        self.shape.num_actions
    }

    /// The network's shape (its input width: [`NetShape::input_width`]).
    pub fn shape(&self) -> &NetShape {
        &self.shape
    }

    /// Q-values of `batch` inputs given row-major (`batch × input_width` floats: the latents,
    /// with the previous action if the network sees it, [`NetShape::push_input`]), returned
    /// row-major (`batch × num_actions`).
    ///
    /// # Panics
    ///
    /// If `latents.len() != batch * input_width`.
    pub fn q_values(&self, latents: &[f32], batch: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(batch * self.shape.num_actions);
        self.forward(latents, batch, |q| out.extend_from_slice(q));
        out
    }

    /// The greedy action of each input row (argmax of its Q-values; ties go to the lowest
    /// index).
    ///
    /// # Panics
    ///
    /// If `latents.len() != batch * input_width`.
    pub fn greedy(&self, latents: &[f32], batch: usize) -> Vec<usize> {
        let mut out = Vec::with_capacity(batch);
        self.greedy_into(latents, batch, &mut out);
        out
    }

    /// As [`QPolicy::greedy`], into `out` (cleared first; no allocation once the buffers have
    /// the batch's size).
    pub fn greedy_into(&self, latents: &[f32], batch: usize, out: &mut Vec<usize>) {
        out.clear();
        let k = self.shape.num_actions;
        self.forward(latents, batch, |q| {
            out.extend(q.chunks_exact(k).map(argmax))
        });
    }

    /// The greedy action of each latent (`latents`: row-major, [`LATENT_DIM`] floats each) after
    /// its previous action (`previous`, one per latent, `None` at an episode's first step), for
    /// a network that sees it; a latent-only network ignores `previous`. `inputs` holds the
    /// rows ([`NetShape::push_input`]); `out` is cleared first. No allocation once the buffers
    /// have the batch's size.
    ///
    /// # Panics
    ///
    /// If `latents.len() != previous.len() * 64` or a previous action is not an action.
    pub fn greedy_after_into(
        &self,
        latents: &[f32],
        previous: &[Option<u8>],
        inputs: &mut Vec<f32>,
        out: &mut Vec<usize>,
    ) {
        let batch = previous.len();
        if !self.shape.previous_action {
            return self.greedy_into(latents, batch, out);
        }
        assert_eq!(
            latents.len(),
            batch * LATENT_DIM,
            "one latent per previous action"
        );
        inputs.clear();
        for (latent, before) in latents.chunks_exact(LATENT_DIM).zip(previous) {
            self.shape.push_input(inputs, latent, *before);
        }
        self.greedy_into(inputs, batch, out);
    }

    /// The forward pass; `take` sees the Q-values (`batch × num_actions`, row-major).
    fn forward(&self, latents: &[f32], batch: usize, take: impl FnOnce(&[f32])) {
        assert_eq!(
            latents.len(),
            batch * self.shape.input_width(),
            "q_values: {} floats for a batch of {batch} rows of {}",
            latents.len(),
            self.shape.input_width()
        );
        let mut guard = self.scratch.lock().unwrap_or_else(|p| p.into_inner());
        let [a, b] = &mut *guard;
        a.clear();
        a.extend_from_slice(latents);
        let last = self.layers.len() - 1;
        for (i, (d_in, d_out, w, bias)) in self.layers.iter().enumerate() {
            b.clear();
            for x in a.chunks_exact(*d_in) {
                let start = b.len();
                b.extend_from_slice(bias);
                let y = &mut b[start..];
                for (xi, row) in x.iter().zip(w.chunks_exact(*d_out)) {
                    for (yj, wij) in y.iter_mut().zip(row) {
                        *yj += xi * wij;
                    }
                }
                if i < last {
                    y.iter_mut().for_each(|v| *v = v.max(0.0));
                }
            }
            std::mem::swap(a, b);
        }
        take(a);
    }
}

/// One layer of a [`QPolicy`]: `(d_in, d_out, weight [d_in × d_out] row-major, bias [d_out])`.
pub type Layer = (usize, usize, Vec<f32>, Vec<f32>);

/// The layer widths of a shape, e.g. `mlp 64-100-50-25-15-8-3 relu`.
fn architecture(shape: &NetShape) -> String {
    let dims = shape.layer_dims();
    let mut widths = vec![dims[0].0];
    widths.extend(dims.iter().map(|d| d.1));
    let widths: Vec<String> = widths.iter().map(usize::to_string).collect();
    format!("mlp {} relu", widths.join("-"))
}

fn f32_view(shape: Vec<usize>, data: &[u8]) -> safetensors::tensor::TensorView<'_> {
    safetensors::tensor::TensorView::new(Dtype::F32, shape, data)
        .expect("a tensor's bytes match its shape")
}

fn le_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn to_f32<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("the network's tensors are f32")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_policy_writes_the_file_its_network_writes_and_is_rebuilt_from_its_layers() {
        let device = Device::default();
        for shape in [
            NetShape::paper(3).unwrap(),
            NetShape::new(&[16, 8], 5)
                .unwrap()
                .with_previous_action(true),
        ] {
            device.seed(9);
            let net = QNetwork::new(&shape, &device);
            let policy = QPolicy::new(&net);
            assert!(policy.to_bytes() == net.to_bytes(), "{shape:?}");
            let back = QPolicy::from_layers(shape.clone(), policy.layers().to_vec()).unwrap();
            assert!(back.to_bytes() == net.to_bytes());
            let mut wrong = policy.layers().to_vec();
            wrong[0].2.pop();
            assert!(QPolicy::from_layers(shape.clone(), wrong).is_err());
            let mut narrow = policy.layers().to_vec();
            narrow.pop();
            assert!(QPolicy::from_layers(shape, narrow).is_err());
        }
    }

    #[test]
    fn argmax_ties_go_to_lowest_index() {
        assert_eq!(argmax(&[1.0, 3.0, 3.0]), 1);
        assert_eq!(argmax(&[2.0, 2.0, 2.0]), 0);
        assert_eq!(argmax(&[f32::NAN, 1.0, 0.0]), 1);
        assert_eq!(argmax(&[0.0, f32::NAN, 1.0]), 2);
    }

    #[test]
    fn file_names_match_the_module() {
        for shape in [
            NetShape::paper(5).unwrap(),
            NetShape::new(&[256, 256], 7).unwrap(),
            NetShape::new(&[], 3).unwrap(),
            NetShape::paper(5).unwrap().with_previous_action(true),
        ] {
            let net = QNetwork::new(&shape, &Device::default());
            let names: Vec<String> = net
                .collect(None, None, false)
                .into_iter()
                .map(|t| t.name)
                .collect();
            let expected: Vec<String> = shape.expected_tensors().into_keys().collect();
            let mut sorted = names.clone();
            sorted.sort();
            assert_eq!(sorted, expected);
            assert_eq!(net.shape(), shape);
            assert_eq!(net.num_actions(), shape.num_actions());
        }
    }

    #[test]
    fn shapes_are_checked() {
        assert!(NetShape::new(&[100], 0).is_err());
        assert!(NetShape::new(&[100], MIN_ACTIONS - 1).is_err());
        assert!(NetShape::new(&[100], MAX_ACTIONS + 1).is_err());
        assert!(NetShape::new(&[0], 3).is_err());
        assert!(NetShape::new(&[MAX_HIDDEN_WIDTH + 1], 3).is_err());
        assert!(NetShape::new(&[8; MAX_HIDDEN_LAYERS + 1], 3).is_err());
        assert!(NetShape::new(&[MAX_HIDDEN_WIDTH; MAX_HIDDEN_LAYERS], MAX_ACTIONS).is_ok());
    }

    #[test]
    fn a_file_tells_its_shape() {
        for shape in [
            NetShape::paper(3).unwrap(),
            NetShape::new(&[256, 128], 5).unwrap(),
            NetShape::new(&[], 2).unwrap(),
            NetShape::paper(5).unwrap().with_previous_action(true),
            NetShape::new(&[], 2).unwrap().with_previous_action(true),
        ] {
            let bytes = QNetwork::new(&shape, &Device::default()).to_bytes();
            assert_eq!(
                NetShape::of_file(&bytes, shape.num_actions()).unwrap(),
                shape
            );
            let policy = QPolicy::from_any_bytes(&bytes, shape.num_actions()).unwrap();
            assert_eq!(policy.num_actions(), shape.num_actions());
        }
        // The widths come from the file, the action count is still checked against it.
        let bytes = QNetwork::new(&NetShape::paper(3).unwrap(), &Device::default()).to_bytes();
        assert!(QPolicy::from_any_bytes(&bytes, 5).is_err());
        assert!(QPolicy::from_bytes(&bytes, &NetShape::new(&[256], 3).unwrap()).is_err());
        assert!(NetShape::of_file(b"not a file", 3).is_err());
        // A network without the previous action is not one with it, nor the other way round.
        let seeing = NetShape::paper(3).unwrap().with_previous_action(true);
        assert!(QPolicy::from_bytes(&bytes, &seeing).is_err());
        let bytes = QNetwork::new(&seeing, &Device::default()).to_bytes();
        assert!(QPolicy::from_bytes(&bytes, &NetShape::paper(3).unwrap()).is_err());
        assert!(QPolicy::from_any_bytes(&bytes, 5).is_err());
    }

    #[test]
    fn an_input_row_is_the_latent_then_the_previous_action_one_hot() {
        let latent: Vec<f32> = (0..LATENT_DIM).map(|i| i as f32).collect();
        let plain = NetShape::paper(3).unwrap();
        let seeing = plain.clone().with_previous_action(true);
        assert_eq!((plain.input_width(), seeing.input_width()), (64, 67));
        let mut row = Vec::new();
        plain.push_input(&mut row, &latent, Some(2));
        assert_eq!(row, latent);
        for (previous, tail) in [
            (None, [0.0, 0.0, 0.0]),
            (Some(0), [1.0, 0.0, 0.0]),
            (Some(2), [0.0, 0.0, 1.0]),
        ] {
            row.clear();
            seeing.push_input(&mut row, &latent, previous);
            assert_eq!(&row[..LATENT_DIM], latent.as_slice());
            assert_eq!(&row[LATENT_DIM..], &tail);
        }
        // The one-hot reaches the Q-values: a network that sees it answers differently.
        let policy = QPolicy::new(&QNetwork::new(&seeing, &Device::default()));
        let mut rows = Vec::new();
        seeing.push_input(&mut rows, &latent, None);
        seeing.push_input(&mut rows, &latent, Some(1));
        let q = policy.q_values(&rows, 2);
        assert_ne!(q[..3], q[3..]);
    }
}
