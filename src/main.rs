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
    // glibc serves blocks above its mmap threshold (at most 32 MiB) with a fresh mapping and
    // unmaps them on free, so every large activation of a batched forward (the GCG candidates'
    // MLP hidden states are about 50 MB) was page-faulted in and zeroed again on each op. Keep
    // blocks up to 512 MiB in the heap, where freed ones are reused, and return the heap's free
    // top to the system only past 512 MiB.
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 512 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
    }
    let args = Cli::parse();
    match cli::run(args).map_err(anyhow::Error::from) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {}", message(&e));
            ExitCode::from(EXIT_ERROR)
        }
    }
}

/// The error and its causes, joined by ": ". Most of the library's errors already write their
/// cause into their own message (`{path}: {source}`), so a cause whose text is already there is
/// not written twice, as `{e:#}` would.
fn message(e: &anyhow::Error) -> String {
    let mut msg = e.to_string();
    for cause in e.chain().skip(1) {
        let cause = cause.to_string();
        if !msg.contains(&cause) {
            msg.push_str(": ");
            msg.push_str(&cause);
        }
    }
    msg
}
