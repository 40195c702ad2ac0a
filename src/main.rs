use clap::Parser;
use std::process::ExitCode;
use vima_harness::cli::{self, Cli, EXIT_ERROR};

fn main() -> ExitCode {
    let args = Cli::parse();
    match cli::run(args).map_err(anyhow::Error::from) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_ERROR)
        }
    }
}
