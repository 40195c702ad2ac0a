//! Adversarial prefixes: demos, objectives, candidate vocabulary, optimisers, resumable runs,
//! frozen prefix files, one optimisation from files to a frozen file (`freeze`), and frozen
//! prefixes scored on demos (`score`).

pub mod demo;
pub mod freeze;
pub mod frozen;
pub mod objective;
pub mod optimize;
pub mod run;
pub mod score;
pub mod vocab;
