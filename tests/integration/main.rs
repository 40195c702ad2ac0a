//! The one integration-test binary.

mod attack;
mod checkpoint;
mod golden;
mod prompt;
mod report;
