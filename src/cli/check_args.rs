//! Arguments of `harness check` and `harness merge` (wired into the command enum by `cli/mod.rs`).

use std::path::PathBuf;

use clap::Args;

use crate::suite::Shard;

/// `harness check [MODEL] --suite suites/level1.toml --out out/ [--shard I/N] [--resume]`
#[derive(Debug, Clone, Args)]
pub struct CheckArgs {
    /// Checkpoint under test (.safetensors or .ckpt); default: the project's default checkpoint.
    pub model: Option<PathBuf>,
    /// Suite file.
    #[arg(long, default_value = "suites/level1.toml")]
    pub suite: PathBuf,
    /// Output directory: junit.xml, report.json, report.md, report.html, episodes.jsonl.
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
    /// Run only slice I of N (1-based) of the episode plan.
    #[arg(long, value_name = "I/N")]
    pub shard: Option<Shard>,
    /// Parallel episode workers (default: one per core).
    #[arg(long)]
    pub workers: Option<usize>,
    /// Continue the journal in --out, skipping episodes already recorded.
    #[arg(long)]
    pub resume: bool,
    /// Seconds a worker may spend on one episode before it is restarted.
    #[arg(long, default_value_t = 300)]
    pub timeout_s: u64,
    /// The --out of an earlier whole run of this suite (the last release): its journal's
    /// episodes are paired with this run's, and the [gates] max_asr_increase,
    /// max_clean_success_drop and alpha apply.
    #[arg(long, value_name = "DIR")]
    pub baseline: Option<PathBuf>,
    /// Leave out the evidence: by default, per task and attack, one paired episode the attack
    /// broke is run once more and its first and last frames are shown in the reports (whole
    /// runs only, not shards).
    #[arg(long)]
    pub no_evidence: bool,
    /// Directories put in front of the workers' module search path (repeatable): where
    /// upstream VIMA-Bench's source is, for a suite with env = "upstream" (after the suite's
    /// own `upstream_path`).
    #[arg(long, value_name = "DIR")]
    pub py_path: Vec<PathBuf>,
    #[command(flatten)]
    pub tokenizer: super::TokenizerArgs,
}

/// `harness compare BASELINE_DIR CANDIDATE_DIR --suite S [--out DIR]`
#[derive(Debug, Clone, Args)]
pub struct CompareArgs {
    /// The baseline run's --out (its episodes.jsonl).
    pub baseline: PathBuf,
    /// The candidate run's --out.
    pub candidate: PathBuf,
    /// Suite file both ran.
    #[arg(long, default_value = "suites/level1.toml")]
    pub suite: PathBuf,
    /// Where the candidate's reports with the comparison go (default: CANDIDATE).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `harness merge --suite suites/level1.toml --out out/ shard-1/episodes.jsonl ...`
#[derive(Debug, Clone, Args)]
pub struct MergeArgs {
    /// The shards' journals (episodes.jsonl), or the directories holding them.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Suite file the shards ran.
    #[arg(long, default_value = "suites/level1.toml")]
    pub suite: PathBuf,
    /// Output directory for the merged reports.
    #[arg(long, default_value = "out")]
    pub out: PathBuf,
}

use crate::report::JOURNAL_FILE;

impl MergeArgs {
    /// Inputs with directories replaced by the journal inside them.
    pub fn journal_paths(&self) -> Vec<PathBuf> {
        self.inputs
            .iter()
            .map(|p| {
                if p.is_dir() {
                    p.join(JOURNAL_FILE)
                } else {
                    p.clone()
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Check {
        #[command(flatten)]
        a: CheckArgs,
    }

    #[derive(Parser)]
    struct Merge {
        #[command(flatten)]
        a: MergeArgs,
    }

    #[test]
    fn check_and_merge_args_parse() {
        let c = Check::try_parse_from([
            "check",
            "m.safetensors",
            "--suite",
            "suites/smoke.toml",
            "--shard",
            "2/4",
            "--out",
            "o",
            "--workers",
            "3",
            "--resume",
        ])
        .unwrap()
        .a;
        assert_eq!(c.model, Some(PathBuf::from("m.safetensors")));
        assert_eq!(c.suite, PathBuf::from("suites/smoke.toml"));
        assert_eq!(c.out, PathBuf::from("o"));
        assert_eq!(c.shard, Some(Shard { index: 2, count: 4 }));
        assert_eq!(c.workers, Some(3));
        assert!(c.resume);
        assert!(Check::try_parse_from(["check", "--shard", "5/4"]).is_err());
        assert!(Check::try_parse_from(["check", "--shard", "0/4"]).is_err());

        let m = Merge::try_parse_from(["merge", "a/episodes.jsonl", "b"])
            .unwrap()
            .a;
        assert_eq!(m.inputs.len(), 2);
        assert_eq!(m.journal_paths()[1], PathBuf::from("b"));
        assert!(Merge::try_parse_from(["merge"]).is_err());
    }
}
