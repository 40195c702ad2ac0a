//! The `harness` command line: argument structs and one function per subcommand. `main` only
//! parses and maps the outcome to the exit-code contract.

/// `print!` to stdout that never panics: once stdout is closed (`harness inspect M | head`),
/// the rest of the output is dropped and the command runs on to its own exit code; a gate's
/// verdict must not turn into a panic, or into a pass, because a reader went away.
macro_rules! out {
    ($($t:tt)*) => {
        $crate::cli::write_stdout(format_args!($($t)*))
    };
}

/// `println!` through [`out!`].
macro_rules! outln {
    () => {
        out!("\n")
    };
    ($($t:tt)*) => {
        out!("{}\n", format_args!($($t)*))
    };
}

pub mod attack;
pub mod bench_env;
pub mod bench_model;
pub mod check;
pub mod check_args;
pub mod defend;
pub mod demos;
pub mod forward;
pub mod model_cmds;
pub mod rollout;
pub mod score;
pub mod setup;
pub mod train;
pub mod worker;

use clap::{Parser, Subcommand};
use std::path::PathBuf;

use crate::env::python::{EnvModule, BUILTIN_MODULE};

static STDOUT_CLOSED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

/// What [`out!`] calls: writes and flushes, and after the first error writes nothing more.
pub(crate) fn write_stdout(args: std::fmt::Arguments) {
    use std::io::Write;
    use std::sync::atomic::Ordering;
    if STDOUT_CLOSED.load(Ordering::Relaxed) {
        return;
    }
    let mut o = std::io::stdout().lock();
    if o.write_fmt(args).and_then(|()| o.flush()).is_err() {
        STDOUT_CLOSED.store(true, Ordering::Relaxed);
    }
}

pub use crate::common::exit::{
    ERROR as EXIT_ERROR, GATE_FAILED as EXIT_GATE_FAILED, OK as EXIT_OK,
};

#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    #[error(transparent)]
    Env(#[from] crate::env::EnvError),
    #[error(transparent)]
    File(#[from] crate::common::files::PathError),
    #[error(transparent)]
    Attack(#[from] crate::attack::freeze::AttackError),
    #[error(transparent)]
    Gate(#[from] crate::gate::GateError),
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

/// Bad input as a usage error (exit 2) with the input's own message.
pub(crate) fn usage(e: impl std::fmt::Display) -> CliError {
    CliError::Usage(e.to_string())
}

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
    /// Gate a checkpoint: the suite's episodes clean and attacked, ASR per task, reports.
    Check(check_args::CheckArgs),
    /// Merge the journals of sharded `check` runs into one report.
    Merge(check_args::MergeArgs),
    /// Compare two finished runs of one suite on paired episodes (no episodes run).
    Compare(check_args::CompareArgs),
    /// Roll a policy out on VIMA-Bench tasks and print success per task.
    Rollout(rollout::RolloutArgs),
    /// Record oracle episodes as demo files for training (resumable).
    Demos(demos::DemosArgs),
    /// Behaviour-clone a policy on demo files (checkpoints, resume).
    Train(Box<train::TrainArgs>),
    /// Train the project's Unigram tokenizer on the suite's prompts and a word list.
    TrainTokenizer(train::TrainTokenizerArgs),
    /// Run the policy on named input tensors and write every output (parity with PyTorch).
    Forward(forward::ForwardArgs),
    /// Convert a released Lightning .ckpt into .safetensors (cfg in the metadata).
    Convert(model_cmds::ConvertArgs),
    /// Print a checkpoint's config, parameters per module, dtypes and sha256.
    Inspect(model_cmds::InspectArgs),
    /// Optimise a universal adversarial prefix against demos and freeze it.
    Attack(Box<attack::AttackArgs>),
    /// Score frozen prefixes under every attack objective on demos (no optimisation), and
    /// rank them against a finished run's ASR.
    Score(score::ScoreArgs),
    /// Show what a defence does to prompts (pass, rewrite, reject; a filter's statistic).
    Defend(defend::DefendArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Install optional parts into the harness's venv.
    #[command(subcommand)]
    Setup(SetupCommand),
    /// Episode worker started by the rollout pool (line-delimited JSON on stdin/stdout).
    #[command(hide = true)]
    Worker(worker::WorkerArgs),
}

#[derive(Debug, Subcommand)]
pub enum SetupCommand {
    /// Install a VIMA-Bench checkout (editable, with the pins its gym 0.21.0 needs) and run
    /// one upstream episode step as a self-test. Idempotent.
    Upstream(setup::SetupUpstreamArgs),
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// The policy on random weights with upstream shapes: prompt encoder, decoder, gradient.
    Model(bench_model::BenchModelArgs),
    /// One GCG step on random weights with upstream shapes: gradient, filtering, scoring.
    Gcg(bench_model::BenchGcgArgs),
    /// Env throughput with the oracle policy, per task, for each worker count.
    Env(bench_env::BenchEnvArgs),
}

/// Run a parsed command; returns the process exit code.
pub fn run(cli: Cli) -> CliResult<u8> {
    match cli.command {
        Command::Check(a) => check::check(&a),
        Command::Merge(a) => check::merge(&a),
        Command::Compare(a) => check::compare(&a),
        Command::Rollout(a) => rollout::run(&a).map(|_| EXIT_OK).map_err(Into::into),
        Command::Defend(a) => defend::run(&a),
        Command::Demos(a) => demos::run(&a).map(|_| EXIT_OK).map_err(Into::into),
        Command::Train(a) => train::run(&a),
        Command::TrainTokenizer(a) => train::train_tokenizer(&a),
        Command::Forward(a) => forward::run(&a),
        Command::Convert(a) => model_cmds::convert(&a),
        Command::Inspect(a) => model_cmds::inspect(&a),
        Command::Attack(a) => attack::run(&a),
        Command::Score(a) => score::run(&a),
        Command::Bench(BenchCommand::Model(a)) => bench_model::run(&a),
        Command::Bench(BenchCommand::Gcg(a)) => bench_model::run_gcg(&a),
        Command::Bench(BenchCommand::Env(a)) => {
            bench_env::run(&a).map(|_| EXIT_OK).map_err(Into::into)
        }
        Command::Setup(SetupCommand::Upstream(a)) => setup::upstream(&a),
        Command::Worker(a) => worker::run(&a).map(|_| EXIT_OK).map_err(Into::into),
    }
}

use crate::prompt::tokenizer::PromptTokenizer;

/// The `--tokenizer PATH` command-line option, for `#[command(flatten)]` into a subcommand.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TokenizerArgs {
    /// T5 tokenizer.json (t5-base's); defaults to $HARNESS_TOKENIZER.
    #[arg(long, value_name = "PATH")]
    pub tokenizer: Option<PathBuf>,
}

impl TokenizerArgs {
    /// Loads the tokenizer the flag or `HARNESS_TOKENIZER` names.
    pub fn load(&self) -> Result<PromptTokenizer, crate::prompt::tokenizer::TokenizerError> {
        PromptTokenizer::from_flag_or_env(self.tokenizer.as_deref())
    }
}

/// Which Python module provides the benchmark.
#[derive(Debug, Clone, clap::Args)]
pub struct EnvModuleArgs {
    /// Python module with the VIMA-Bench `make` API: the built-in `vima_sim`, or `vima_bench`
    /// for upstream (installed into the venv by `harness setup upstream`).
    #[arg(long, default_value = BUILTIN_MODULE)]
    pub env_module: String,
    /// Extra directories put in front of the module search path (repeatable): e.g. a
    /// VIMA-Bench checkout whose requirements are installed but which `setup upstream` did not
    /// install.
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

/// Checkpoint options shared by the commands that load one.
#[derive(Debug, clap::Args)]
pub struct ModelOpts {
    /// ViT head count, for shrunk checkpoints whose cfg lacks it (upstream: 24).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    pub vit_heads: Option<u32>,
}

impl ModelOpts {
    pub fn overrides(&self) -> crate::model::checkpoint::CfgOverrides {
        crate::model::checkpoint::CfgOverrides {
            vit_heads: self.vit_heads.map(|h| h as usize),
        }
    }
}

/// A pool configured from the common arguments.
pub fn pool_config(
    workers: usize,
    timeout_s: u64,
    env: &EnvModuleArgs,
) -> Result<crate::env::pool::PoolConfig, crate::env::EnvError> {
    let mut cfg = crate::env::pool::PoolConfig::new(worker_exe()?, workers);
    cfg.module = env.module();
    cfg.timeout = std::time::Duration::from_secs(timeout_s);
    Ok(cfg)
}

/// The binary the pool starts as workers: this one.
pub fn worker_exe() -> Result<PathBuf, crate::env::EnvError> {
    Ok(std::env::current_exe()?)
}
