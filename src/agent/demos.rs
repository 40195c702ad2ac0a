//! Oracle episodes recorded as demo files (what training imitates and GCG optimises against),
//! resumable: an episode whose demo file already loads is skipped.

use std::path::Path;

use crate::attack::demo::Demo;
use crate::env::pool::{demo_path, make_jobs, run_with_progress, PoolConfig};
use crate::env::{EnvError, PickRule, PolicyKind};

/// What [`record`] did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DemoSummary {
    /// Episodes whose file was already there.
    pub skipped: usize,
    /// Episodes run now.
    pub run: usize,
    /// Files written now, and how many of those episodes succeeded.
    pub recorded: usize,
    pub successful: usize,
    /// Episodes that could not run, and the first one's task, seed and error.
    pub failed: usize,
    pub first_error: Option<(String, u64, String)>,
    /// Episodes in which the oracle never acted (nothing to imitate, no file).
    pub empty: usize,
}

/// The oracle that picks by `pick`.
pub fn oracle_kind(pick: PickRule) -> PolicyKind {
    match pick {
        PickRule::Central => PolicyKind::OracleCentral,
        PickRule::Canonical => PolicyKind::OracleCanonical,
        PickRule::Axis => PolicyKind::OracleAxis,
        PickRule::Uniform => PolicyKind::Oracle,
    }
}

/// Records `episodes` oracle episodes (seeds `seed`, `seed + 1`, ...) of each task into `out`
/// (`TASK-SEED.demo.safetensors`), skipping those already there.
pub fn record(
    tasks: &[String],
    episodes: u64,
    seed: u64,
    pick: PickRule,
    out: &Path,
    pool: PoolConfig,
) -> Result<DemoSummary, EnvError> {
    let all = make_jobs(tasks, episodes, seed, oracle_kind(pick));
    let total = all.len();
    // A file that does not load is a killed write: record that episode again.
    let mut jobs: Vec<_> = all
        .into_iter()
        .filter(|j| Demo::load(&demo_path(out, &j.task, j.seed)).is_err())
        .collect();
    let mut summary = DemoSummary {
        skipped: total - jobs.len(),
        run: jobs.len(),
        ..DemoSummary::default()
    };
    for j in &mut jobs {
        j.demo_dir = Some(out.to_path_buf());
    }
    eprintln!(
        "{} episodes to record, {} already in {}",
        jobs.len(),
        summary.skipped,
        out.display()
    );
    if jobs.is_empty() {
        return Ok(summary);
    }
    let report = run_with_progress(pool, jobs)?;
    for r in &report.records {
        if let Some(e) = &r.error {
            summary.failed += 1;
            summary
                .first_error
                .get_or_insert_with(|| (r.job.task.clone(), r.job.seed, e.clone()));
        } else if demo_path(out, &r.job.task, r.job.seed).exists() {
            summary.recorded += 1;
            summary.successful += usize::from(r.outcome.as_ref().is_some_and(|o| o.success));
        } else {
            summary.empty += 1;
        }
    }
    Ok(summary)
}
