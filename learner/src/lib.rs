//! The DQN learner service. Not built yet (issue 4); this crate holds its place.
