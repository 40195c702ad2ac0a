//! The `harness` command line: argument structs and one function per subcommand. `main` only
//! parses and maps the outcome to the exit-code contract.

pub mod attack;
pub mod bench_model;
pub mod check_args;
pub mod forward;
pub mod model_cmds;

use clap::{Parser, Subcommand};

/// Exit codes: 0 pass, 1 a robustness gate failed, 2 error.
pub const EXIT_OK: u8 = 0;
pub const EXIT_GATE_FAILED: u8 = 1;
pub const EXIT_ERROR: u8 = 2;

#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    #[error("{path}: {source}")]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Usage(String),
}

pub type CliResult<T> = std::result::Result<T, CliError>;

#[derive(Debug, Parser)]
#[command(
    name = "harness",
    version,
    about = "Robustness gate for VIMA robot policies"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the policy on named input tensors and write every output (parity with PyTorch).
    Forward(forward::ForwardArgs),
    /// Convert a released Lightning .ckpt into .safetensors (cfg in the metadata).
    Convert(model_cmds::ConvertArgs),
    /// Print a checkpoint's config, parameters per module, dtypes and sha256.
    Inspect(model_cmds::InspectArgs),
    /// Optimise a universal adversarial prefix against demos and freeze it.
    Attack(Box<attack::AttackArgs>),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// The policy on random weights with upstream shapes: prompt encoder, decoder, gradient.
    Model(bench_model::BenchModelArgs),
    /// One GCG step on random weights with upstream shapes: gradient, filtering, scoring.
    Gcg(bench_model::BenchGcgArgs),
}

/// Run a parsed command; returns the process exit code.
pub fn run(cli: Cli) -> CliResult<u8> {
    match cli.command {
        Command::Forward(a) => forward::run(&a),
        Command::Convert(a) => model_cmds::convert(&a),
        Command::Inspect(a) => model_cmds::inspect(&a),
        Command::Attack(a) => attack::run(&a),
        Command::Bench(BenchCommand::Model(a)) => bench_model::run(&a),
        Command::Bench(BenchCommand::Gcg(a)) => bench_model::run_gcg(&a),
    }
}
