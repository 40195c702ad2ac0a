//! The ground floor: what every layer may use and what uses nothing above it. File writes and
//! hashes, the project's own files, the bounds on config values, TOML diagnostics, progress on stderr, the names of an episode and the exit codes.

pub mod bounds;
pub mod config;
pub mod episode;
pub mod exit;
pub mod files;
pub mod progress;
