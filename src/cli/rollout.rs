//! `harness rollout`: success per task over seeded episodes, in parallel workers.

use std::path::PathBuf;

use super::EnvModuleArgs;
use crate::agent::make_policy;
use crate::env::pool::{make_jobs, summarize, PoolConfig, RunReport, TaskSummary};
use crate::env::{parse_tasks, AgentSpec, EnvError, PolicyKind};

#[derive(Debug, Clone, clap::Args)]
pub struct RolloutArgs {
    /// Comma-separated task names, or `all` for the 13 Level-1 tasks.
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// Episodes per task (seeds seed, seed + 1, ...).
    #[arg(long, default_value_t = 10)]
    pub episodes: u64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// `oracle` (the env's scripted oracle), `oracle-central` / `oracle-canonical` /
    /// `oracle-axis` (the oracle with `harness demos --pick`'s rules) or `vima` (the VIMA
    /// policy of --model).
    #[arg(long, default_value = "oracle")]
    pub policy: PolicyKind,
    /// Model checkpoint for --policy vima (default: the project's, models/policy.safetensors).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub tokenizer: super::TokenizerArgs,
    /// Adversarial prefix text prepended to every prompt (prefix, a space, the prompt).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Record every episode as a demo file (`TASK-SEED.demo.safetensors`) in this directory,
    /// for `harness attack --demos`.
    #[arg(long, value_name = "DIR")]
    pub record_demos: Option<PathBuf>,
    /// With --record-demos: store the central-pick oracle's action at every state the policy
    /// visits as that step's training target (corrections for `harness train`, DAgger-style).
    #[arg(long, requires = "record_demos")]
    pub oracle_targets: bool,
    /// Blank camera images (the built-in simulator renders nothing): for oracle policies,
    /// which read no image; same outcomes, a fraction of the time.
    #[arg(long, conflicts_with = "record_demos")]
    pub blind: bool,
    /// Worker processes (one env each).
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Seconds a worker may spend on one episode before it is restarted.
    #[arg(long, default_value_t = 120)]
    pub timeout_s: u64,
    /// Also write every episode record as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub env: EnvModuleArgs,
}

/// Runs the episodes with a progress bar on stderr.
pub fn rollout(args: &RolloutArgs, cfg: PoolConfig) -> Result<RunReport, EnvError> {
    // Fail before starting workers when the policy cannot run.
    let model = match args.policy {
        PolicyKind::Vima => Some(
            crate::model::checkpoint::model_or_default(args.model.as_deref())
                .map_err(|e| EnvError::Policy(e.to_string()))?,
        ),
        PolicyKind::Oracle
        | PolicyKind::OracleCentral
        | PolicyKind::OracleCanonical
        | PolicyKind::OracleAxis => args.model.clone(),
    };
    let spec = AgentSpec {
        model,
        tokenizer: args.tokenizer.tokenizer.clone(),
        prefix: args.prefix.clone(),
        shuffle_seed: None,
        defense: None,
        model_sha256: None,
    };
    if args.blind && args.policy == PolicyKind::Vima {
        return Err(EnvError::Policy(
            "--blind is for oracle policies: the VIMA policy reads the images".into(),
        ));
    }
    cfg.module
        .supports(Some(args.policy), None, args.oracle_targets)?;
    make_policy(args.policy, &spec)?;
    let tasks = parse_tasks(&args.tasks)?;
    let mut jobs = make_jobs(&tasks, args.episodes, args.seed, args.policy);
    for j in &mut jobs {
        j.agent.clone_from(&spec);
        j.demo_dir.clone_from(&args.record_demos);
        j.oracle_targets = args.oracle_targets;
        j.blind = args.blind;
    }
    crate::env::pool::run_with_progress(cfg, jobs)
}

/// The per-task table printed by `harness rollout`.
pub fn format_summary(summary: &[TaskSummary], restarts: u32) -> String {
    let mut s = format!(
        "{:<28} {:>9} {:>8} {:>7}\n",
        "task", "success", "rate", "errors"
    );
    let (mut n, mut k) = (0, 0);
    for t in summary {
        s += &format!(
            "{:<28} {:>4}/{:<4} {:>7.1}% {:>7}\n",
            t.task,
            t.successes,
            t.episodes,
            100.0 * t.rate(),
            t.errors
        );
        n += t.episodes;
        k += t.successes;
    }
    s += &format!(
        "{:<28} {:>4}/{:<4} {:>7.1}%   worker restarts: {restarts}\n",
        "all",
        k,
        n,
        if n == 0 {
            0.0
        } else {
            100.0 * k as f64 / n as f64
        }
    );
    s
}

pub fn run(args: &RolloutArgs) -> Result<(), EnvError> {
    let cfg = super::pool_config(args.workers, args.timeout_s, &args.env)?;
    let report = rollout(args, cfg)?;
    if let Some(path) = &args.json {
        let s = serde_json::to_string_pretty(&report.records)
            .map_err(|e| EnvError::Worker(e.to_string()))?;
        std::fs::write(path, s)?;
    }
    out!(
        "{}",
        format_summary(&summarize(&report.records), report.restarts)
    );
    // Episodes that could not run make the whole run an error (exit 2), after the table.
    if let Some(r) = report.records.iter().find(|r| r.error.is_some()) {
        let n = report.records.iter().filter(|r| r.error.is_some()).count();
        return Err(EnvError::Worker(format!(
            "{n} episode(s) failed to run; first: {} seed {}: {}",
            r.job.task,
            r.job.seed,
            r.error.as_deref().unwrap_or_default()
        )));
    }
    Ok(())
}
