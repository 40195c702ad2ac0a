//! The one integration-test binary.

mod agent;
mod attack;
mod checkpoint;
mod env;
mod golden;
mod prompt;
mod report;
