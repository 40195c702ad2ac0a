//! Adversarial prefixes: demos, objectives, candidate vocabulary, optimisers, resumable runs,
//! frozen prefix files, and one optimisation from files to a frozen file (`freeze`).

pub mod demo;
pub mod freeze;
pub mod frozen;
pub mod objective;
pub mod optimize;
pub mod run;
pub mod vocab;
