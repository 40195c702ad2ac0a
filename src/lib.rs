//! vima-harness: robustness gate for VIMA policies.
//!
//! Data flows one way: suite file -> episodes (env + policy) -> attacks -> metrics -> verdict
//! -> outputs.

pub mod agent;
pub mod attack;
pub mod cli;
pub mod common;
pub mod defense;
pub mod env;
pub mod gate;
pub mod model;
pub mod prompt;
pub mod report;
pub mod stats;
pub mod suite;
pub mod train;
