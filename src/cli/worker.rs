//! `harness worker` (hidden): the episode worker the pool starts.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::os::fd::FromRawFd;

use pyo3::prelude::*;

use super::EnvModuleArgs;
use crate::env::{pool, python, EnvError};

#[derive(Debug, Clone, clap::Args)]
pub struct WorkerArgs {
    #[command(flatten)]
    pub env: EnvModuleArgs,
    /// Only check that the env module imports and has `make`, then exit (0, or 2 with why).
    #[arg(long)]
    pub probe: bool,
}

/// Serves jobs from stdin. The protocol gets a private copy of stdout and fd 1 is pointed at
/// stderr, so stray prints (pybullet's C banner, Python prints) cannot corrupt the stream.
pub fn run(args: &WorkerArgs) -> Result<(), EnvError> {
    if args.probe {
        return python::probe_module(&args.env.module());
    }
    python::init_python()?;
    let fd: i32 = Python::attach(|py| -> PyResult<i32> {
        let os = py.import("os")?;
        let fd: i32 = os.getattr("dup")?.call1((1,))?.extract()?;
        os.getattr("dup2")?.call1((2, 1))?;
        Ok(fd)
    })
    .map_err(|e| EnvError::Python(e.to_string()))?;
    // SAFETY: `fd` was just created by dup() and is owned by nothing else.
    let out = unsafe { File::from_raw_fd(fd) };
    let stdin = std::io::stdin();
    pool::serve(
        &args.env.module(),
        BufReader::new(stdin.lock()),
        BufWriter::new(out),
        &mut crate::agent::run_job,
    )
}
