//! The exit-code contract of every `harness` command, written once: 0 success (for `check` and
//! `merge`: every gate passed), 1 a robustness gate failed, 2 error (bad input, an episode
//! that could not run, missing episodes).

pub const OK: u8 = 0;
pub const GATE_FAILED: u8 = 1;
pub const ERROR: u8 = 2;
