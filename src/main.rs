use clap::Parser;
use std::process::ExitCode;
use vima_harness::cli::{self, Cli, EXIT_ERROR};

fn main() -> ExitCode {
    // candle asks for the thread count on every op, and without this variable that means
    // reading the CPU and cgroup files each time (a third of a small model's training time).
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    }
    let args = Cli::parse();
    match cli::run(args).map_err(anyhow::Error::from) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(EXIT_ERROR)
        }
    }
}
