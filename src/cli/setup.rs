//! `harness setup upstream`: parse, call [`crate::env::setup`], print what was done.

use std::path::PathBuf;

use crate::env::setup::{setup_upstream, UpstreamSetup, CPU_TORCH_INDEX};

use super::{CliResult, EXIT_OK};

#[derive(Debug, clap::Args)]
pub struct SetupUpstreamArgs {
    /// A checkout of VIMA-Bench (github.com/vimalabs/VIMABench): the directory with setup.py.
    #[arg(long, value_name = "DIR")]
    pub source: PathBuf,
    /// Run every install step even if the venv already has this checkout.
    #[arg(long)]
    pub force: bool,
    /// Package index tried first for torch (the default index is the fallback).
    #[arg(long, value_name = "URL", default_value = CPU_TORCH_INDEX)]
    pub torch_index: String,
}

pub fn upstream(a: &SetupUpstreamArgs) -> CliResult<u8> {
    let opts = UpstreamSetup {
        source: a.source.clone(),
        force: a.force,
        torch_index: a.torch_index.clone(),
    };
    let done = setup_upstream(&opts, &mut |line| outln!("{line}"))?;
    outln!(
        "upstream VIMA-Bench is ready in {} ({} install steps run); use it with \
         --env-module vima_bench, or env = \"upstream\" in a suite",
        done.venv.display(),
        done.steps_run.len()
    );
    Ok(EXIT_OK)
}
