//! LatentDrive's perception: the data set of RGB and label images recorded by random driving,
//! the encoder–decoder of the paper trained with a class-weighted cross-entropy, and the
//! exported encoder that turns a camera image into the 64-float semantic latent.
//!
//! - [`dataset`]: the MCAP data set (Foxglove-readable), class statistics and loss weights.
//! - [`collect`]: recording it from the simulator.
//! - [`model`]: the architecture, layer by layer, and the loss.
//! - [`train`], [`eval`]: training with checkpoints and resumption; IoU reports;
//!   [`augment`]: the low-light and streak changes of training images.
//! - [`encoder`], [`store`]: the exported encoder (`encode(rgb, batch) -> [batch, 64]`) and
//!   weight files; [`fast`]: its inference path (im2col + one matrix product per layer).

pub mod augment;
pub mod bench;
pub mod collect;
/// The data set format lives in a crate of its own (`latentdrive-dataset`), so that tools that
/// read it (the fuzzer, say) need not build the network.
pub use latentdrive_dataset as dataset;
pub mod encoder;
pub mod eval;
pub mod fast;
pub mod fast_train;
pub mod model;
pub mod store;
pub mod train;

pub use encoder::LatentEncoder;
pub use model::{LATENT, Preset, Widths};
