//! Adversarial prefixes: demos, objectives, candidate vocabulary, optimisers, runs.

pub mod demo;
pub mod frozen;
pub mod objective;
pub mod optimize;
pub mod run;
pub mod vocab;
