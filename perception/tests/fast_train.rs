//! The training path computes burn's autodiff: the same loss and the same gradient of every
//! parameter (to float rounding) on one batch, and what it writes back into the model is what
//! it trained.

use burn::module::Param;
use burn::optim::GradientsParams;
use burn::prelude::*;
use latentdrive_common::Rng;
use latentdrive_common::classes::NUM_CLASSES;
use latentdrive_perception::Preset;
use latentdrive_perception::encoder::{device, rgb_to_tensor};
use latentdrive_perception::fast_train::FastTrain;
use latentdrive_perception::model::{Autoencoder, weighted_cross_entropy};
use latentdrive_sim::{LABEL_BYTES, RGB_BYTES};

/// `n` images with structure (gradients and blocks of classes) and their labels.
fn batch(n: usize, seed: u64) -> (Vec<u8>, Vec<u8>) {
    let mut rng = Rng::new(seed);
    let mut rgb = Vec::with_capacity(n * RGB_BYTES);
    let mut labels = Vec::with_capacity(n * LABEL_BYTES);
    for _ in 0..n {
        let (gx, gy) = (rng.range(0.0, 1.5), rng.range(0.0, 1.5));
        for p in 0..LABEL_BYTES {
            let (x, y) = ((p % 128) as f64, (p / 128) as f64);
            for c in 0..3 {
                let v = x * gx + y * gy + 30.0 * c as f64 + rng.range(0.0, 40.0);
                rgb.push(v.clamp(0.0, 255.0) as u8);
            }
            labels.push(((x as usize / 24 + y as usize / 40 + c_of(&mut rng)) % NUM_CLASSES) as u8);
        }
    }
    (rgb, labels)
}

fn c_of(rng: &mut Rng) -> usize {
    usize::from(rng.chance(0.05))
}

fn vec_of<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap()
}

/// Every parameter of the model, in the training path's order: per stage its weight, bias,
/// then γ and β when it has a BatchNorm.
type Getter<'a> = Box<dyn Fn(&GradientsParams) -> Vec<f32> + 'a>;

fn params(model: &Autoencoder) -> Vec<(String, Getter<'_>)> {
    fn w4(p: &Param<Tensor<4>>) -> Getter<'_> {
        Box::new(move |g| vec_of(g.get::<4>(p.id).expect("a gradient")))
    }
    fn w1(p: &Param<Tensor<1>>) -> Getter<'_> {
        Box::new(move |g| vec_of(g.get::<1>(p.id).expect("a gradient")))
    }
    let mut out: Vec<(String, Getter<'_>)> = Vec::new();
    let (convs, norms, head) = model.encoder.parts();
    out.push(("enc.0.weight".into(), w4(&convs[0].weight)));
    out.push(("enc.0.bias".into(), w1(convs[0].bias.as_ref().unwrap())));
    for (k, (c, n)) in convs[1..].iter().zip(norms).enumerate() {
        out.push((format!("enc.{}.weight", k + 1), w4(&c.weight)));
        out.push((format!("enc.{}.bias", k + 1), w1(c.bias.as_ref().unwrap())));
        out.push((format!("enc.norm.{k}.gamma"), w1(&n.gamma)));
        out.push((format!("enc.norm.{k}.beta"), w1(&n.beta)));
    }
    out.push(("enc.head.weight".into(), w4(&head.weight)));
    out.push(("enc.head.bias".into(), w1(head.bias.as_ref().unwrap())));
    let (dhead, ups, dnorms) = model.decoder.parts();
    out.push(("dec.head.weight".into(), w4(&dhead.weight)));
    out.push(("dec.head.bias".into(), w1(dhead.bias.as_ref().unwrap())));
    out.push(("dec.norm.0.gamma".into(), w1(&dnorms[0].gamma)));
    out.push(("dec.norm.0.beta".into(), w1(&dnorms[0].beta)));
    for (k, up) in ups.iter().enumerate() {
        out.push((format!("dec.{k}.weight"), w4(&up.weight)));
        out.push((format!("dec.{k}.bias"), w1(up.bias.as_ref().unwrap())));
        if k + 1 < ups.len() {
            out.push((
                format!("dec.norm.{}.gamma", k + 1),
                w1(&dnorms[k + 1].gamma),
            ));
            out.push((format!("dec.norm.{}.beta", k + 1), w1(&dnorms[k + 1].beta)));
        }
    }
    out
}

#[test]
fn loss_and_every_gradient_are_burns() {
    let dev = device().autodiff();
    let model = Autoencoder::seeded(Preset::Tiny.widths(), 5, &dev);
    let n = 2;
    let (rgb, labels) = batch(n, 3);
    let mut rng = Rng::new(8);
    let weights: [f32; NUM_CLASSES] = std::array::from_fn(|_| rng.range(0.2, 3.0) as f32);

    let x = rgb_to_tensor(&rgb, n, &dev);
    let y = Tensor::<3, Int>::from_data(
        TensorData::new(
            labels.iter().map(|&l| l as i64).collect::<Vec<_>>(),
            [n, 128, 128],
        ),
        &dev,
    );
    let w = Tensor::from_data(TensorData::new(weights.to_vec(), [NUM_CLASSES]), &dev);
    let loss = weighted_cross_entropy(model.logits(x), y, w);
    let burn_loss = loss.clone().into_scalar::<f32>();
    let grads = GradientsParams::from_grads(loss.backward(), &model);

    let mut fast = FastTrain::new(&model);
    let fast_loss = fast.loss_and_gradients(&rgb, &labels, n, &weights);
    assert!(
        (fast_loss - burn_loss).abs() <= 1e-5 * burn_loss.abs().max(1.0),
        "loss {fast_loss} against burn's {burn_loss}"
    );
    let ours = fast.gradients();
    let theirs = params(&model);
    assert_eq!(ours.len(), theirs.len());
    for (g, (name, get)) in ours.iter().zip(&theirs) {
        let reference = get(&grads);
        assert_eq!(g.len(), reference.len(), "{name}");
        let scale = reference.iter().fold(0f32, |m, v| m.max(v.abs()));
        let gap = g
            .iter()
            .zip(&reference)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        // The last layer agrees to 4e-6 of its largest gradient. Every BatchNorm's backward
        // subtracts nearly equal terms (the gradient's mean over the batch), which magnifies
        // rounding: from the first one on, the two agree to 0.1–0.7 % of each tensor's largest
        // gradient, in every layer alike (a wrong index or factor shows as 100 %). The biases
        // before a BatchNorm have no gradient (it removes them): both give ~1e-9.
        assert!(
            gap <= 1e-2 * scale + 1e-6,
            "{name}: largest gap {gap:e} against a largest gradient of {scale:e}"
        );
    }
}

#[test]
fn what_it_writes_back_is_what_it_trained() {
    let dev = device();
    let mut model = Autoencoder::seeded(Preset::Tiny.widths(), 9, &dev);
    let (rgb, labels) = batch(2, 4);
    let weights = [1.0f32; NUM_CLASSES];
    let mut fast = FastTrain::new(&model);
    let first = fast.step(&rgb, &labels, 2, &weights, 1e-3);
    for _ in 0..3 {
        fast.step(&rgb, &labels, 2, &weights, 1e-3);
    }
    fast.write_into(&mut model);
    // A training state made from the written model computes the same loss as the trained one.
    let mut again = FastTrain::new(&model);
    let (a, b) = (
        fast.loss_and_gradients(&rgb, &labels, 2, &weights),
        again.loss_and_gradients(&rgb, &labels, 2, &weights),
    );
    assert_eq!(a.to_bits(), b.to_bits(), "{a} vs {b}");
    assert!(
        a < first,
        "four steps on one batch lower its loss: {first} → {a}"
    );
}

#[test]
fn steps_follow_burns_training() {
    use burn::optim::AdamConfig;
    let dev = device().autodiff();
    let mut model = Autoencoder::seeded(Preset::Tiny.widths(), 13, &dev);
    let (rgb, labels) = batch(4, 6);
    let weights = [1.0f32; NUM_CLASSES];
    let mut fast = FastTrain::new(&model);
    let mut adam = AdamConfig::new().init();
    let x = rgb_to_tensor(&rgb, 4, &dev);
    let ids: Vec<i64> = labels.iter().map(|&l| l as i64).collect();
    let y = Tensor::<3, Int>::from_data(TensorData::new(ids, [4, 128, 128]), &dev);
    let w = Tensor::from_data(TensorData::new(weights.to_vec(), [NUM_CLASSES]), &dev);
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    for _ in 0..6 {
        ours.push(fast.step(&rgb, &labels, 4, &weights, 1e-3));
        let loss = weighted_cross_entropy(model.logits(x.clone()), y.clone(), w.clone());
        theirs.push(loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = adam.step(1e-3, model, grads);
    }
    for (a, b) in ours.iter().zip(&theirs) {
        assert!(
            (a - b).abs() <= 1e-3 * b.abs(),
            "losses {ours:?} against burn's {theirs:?}"
        );
    }
    assert!(ours[5] < ours[0], "{ours:?}");
}
