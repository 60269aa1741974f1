//! The actor service: vectorised environments, encoding, ε-greedy action selection and
//! transition publishing over zenoh. Not built yet (issue 4); this crate holds its place.
