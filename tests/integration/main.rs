//! The one integration-test binary.

mod checkpoint;
mod golden;
mod prompt;
mod report;
