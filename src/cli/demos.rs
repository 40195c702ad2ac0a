//! `harness demos`: oracle episodes recorded as demo files for training, resumable (episodes
//! whose demo file already loads are skipped).

use std::path::PathBuf;

use super::EnvModuleArgs;
use crate::agent::demos::record;
use crate::env::{parse_tasks, EnvError, PickRule};

#[derive(Debug, Clone, clap::Args)]
pub struct DemosArgs {
    /// Comma-separated task names, or `all` for the 13 Level-1 tasks.
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// Episodes per task (seeds seed, seed + 1, ...).
    #[arg(long, default_value_t = 100)]
    pub episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Directory of demo files (`TASK-SEED.demo.safetensors`).
    #[arg(long, short = 'o', default_value = "demos")]
    pub out: PathBuf,
    /// Worker processes (one env each).
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Seconds a worker may spend on one episode before it is restarted.
    #[arg(long, default_value_t = 120)]
    pub timeout_s: u64,
    /// Where the oracle picks objects up: `central` (a deterministic point well inside the
    /// object, which a policy can imitate), `canonical` (the same, chosen in the object's own
    /// frame, so the same point of the object whatever its pose), `axis` (a point on the shape's
    /// mirror axis, well inside the object: one place of the object at every yaw) or `uniform` (the
    /// benchmark oracle's random point).
    #[arg(long, value_enum, default_value = "central")]
    pub pick: PickRule,
    #[command(flatten)]
    pub env: EnvModuleArgs,
}

pub fn run(args: &DemosArgs) -> Result<(), EnvError> {
    let tasks = parse_tasks(&args.tasks)?;
    let cfg = super::pool_config(args.workers, args.timeout_s, &args.env)?;
    cfg.module.supports(None, Some(args.pick), false)?;
    let s = record(&tasks, args.episodes, args.seed, args.pick, &args.out, cfg)?;
    if s.run == 0 {
        return Ok(());
    }
    outln!(
        "recorded {} episodes ({} successful) in {}; {} failed to run, {} had no action to record",
        s.recorded,
        s.successful,
        args.out.display(),
        s.failed,
        s.empty
    );
    if let Some((task, seed, e)) = &s.first_error {
        return Err(EnvError::Worker(format!(
            "{} episode(s) failed; first: {task} seed {seed}: {e}",
            s.failed
        )));
    }
    Ok(())
}
