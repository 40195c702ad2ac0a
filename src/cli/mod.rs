//! Command-line subcommands. Each file holds its clap argument struct and a small public `run`
//! function, so `main` stays a thin dispatcher.

pub mod bench_env;
pub mod rollout;
pub mod worker;

use std::path::PathBuf;

use crate::env::python::{EnvModule, BUILTIN_MODULE};

/// Which Python module provides the benchmark.
#[derive(Debug, Clone, clap::Args)]
pub struct EnvModuleArgs {
    /// Python module with the VIMA-Bench `make` API: the built-in `vima_sim`, or `vima_bench`
    /// when upstream is installed in the venv.
    #[arg(long, default_value = BUILTIN_MODULE)]
    pub env_module: String,
    /// Extra directories put in front of the module search path (repeatable).
    #[arg(long)]
    pub py_path: Vec<PathBuf>,
}

impl EnvModuleArgs {
    pub fn module(&self) -> EnvModule {
        EnvModule {
            module: self.env_module.clone(),
            py_path: self.py_path.clone(),
        }
    }
}

/// The binary the pool starts as workers: this one.
pub fn worker_exe() -> Result<PathBuf, crate::env::EnvError> {
    Ok(std::env::current_exe()?)
}
