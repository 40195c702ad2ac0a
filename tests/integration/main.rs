//! The one integration-test binary.

mod agent;
mod attack;
mod check;
mod checkpoint;
mod ci_files;
mod cli_output;
mod defense;
mod env;
mod fuzz;
mod golden;
mod hostile;
mod layers;
mod prompt;
mod report;
mod train;
