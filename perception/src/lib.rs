//! Perception: the encoder–decoder that turns a 128×128 RGB image into a 64-float semantic
//! latent. Not built yet (issue 3); this crate holds the workspace's place for it.
