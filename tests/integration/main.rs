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

/// Asserts that a command exited 0, showing its stderr when it did not.
pub fn assert_success(o: &std::process::Output) {
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
