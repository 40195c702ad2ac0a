//! `harness demos`: oracle episodes recorded as demo files for training, resumable (episodes
//! whose demo file already loads are skipped).

use std::path::PathBuf;

use super::EnvModuleArgs;
use crate::attack::demo::Demo;
use crate::env::pool::{demo_path, make_jobs};
use crate::env::{parse_tasks, EnvError, PickRule, PolicyKind};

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
    let policy = match args.pick {
        PickRule::Central => PolicyKind::OracleCentral,
        PickRule::Canonical => PolicyKind::OracleCanonical,
        PickRule::Axis => PolicyKind::OracleAxis,
        PickRule::Uniform => PolicyKind::Oracle,
    };
    let all = make_jobs(&tasks, args.episodes, args.seed, policy);
    let total = all.len();
    // A file that does not load is a killed write: record that episode again.
    let mut jobs: Vec<_> = all
        .into_iter()
        .filter(|j| Demo::load(&demo_path(&args.out, &j.task, j.seed)).is_err())
        .collect();
    let skipped = total - jobs.len();
    for j in &mut jobs {
        j.demo_dir = Some(args.out.clone());
    }
    eprintln!(
        "{} episodes to record, {skipped} already in {}",
        jobs.len(),
        args.out.display()
    );
    if jobs.is_empty() {
        return Ok(());
    }
    let cfg = super::rollout::pool_config(args.workers, args.timeout_s, &args.env)?;
    let report = super::rollout::run_with_progress(cfg, jobs)?;
    let errors = report.records.iter().filter(|r| r.error.is_some()).count();
    // An episode in which the oracle never acted leaves no file (nothing to imitate).
    let recorded: Vec<_> = report
        .records
        .iter()
        .filter(|r| r.error.is_none() && demo_path(&args.out, &r.job.task, r.job.seed).exists())
        .collect();
    let ok = recorded
        .iter()
        .filter(|r| r.outcome.as_ref().is_some_and(|o| o.success))
        .count();
    let empty = report.records.len() - errors - recorded.len();
    outln!(
        "recorded {} episodes ({ok} successful) in {}; {errors} failed to run, {empty} had no \
         action to record",
        recorded.len(),
        args.out.display()
    );
    if let Some(r) = report.records.iter().find(|r| r.error.is_some()) {
        return Err(EnvError::Worker(format!(
            "{errors} episode(s) failed; first: {} seed {}: {}",
            r.job.task,
            r.job.seed,
            r.error.as_deref().unwrap_or_default()
        )));
    }
    Ok(())
}
