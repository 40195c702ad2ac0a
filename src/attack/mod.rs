//! Adversarial prefixes: objectives (and, later, optimisers and frozen prefix files).

pub mod objective;
