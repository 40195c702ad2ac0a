//! The `harness` binary: a thin dispatcher over `vima_harness::cli`.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use vima_harness::cli::{bench_env, rollout, worker};

#[derive(Parser)]
#[command(
    name = "harness",
    version,
    about = "Release gate for VIMA robot policies"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Roll a policy out on VIMA-Bench tasks and print success per task.
    Rollout(rollout::RolloutArgs),
    /// Benchmarks.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Episode worker started by the rollout pool (line-delimited JSON on stdin/stdout).
    #[command(hide = true)]
    Worker(worker::WorkerArgs),
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Env throughput with the oracle policy, per task, for each worker count.
    Env(bench_env::BenchEnvArgs),
}

fn run() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Rollout(a) => rollout::run(&a)?,
        Command::Bench(BenchCommand::Env(a)) => bench_env::run(&a)?,
        Command::Worker(a) => worker::run(&a)?,
    }
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}
