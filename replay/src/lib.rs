//! The replay-buffer service. Not built yet (issue 4); this crate holds its place.
