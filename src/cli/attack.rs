//! `harness attack`: optimise a universal prefix against demos and freeze it into a file.

use super::ModelOpts;
use super::TokenizerArgs;
use super::{CliResult, EXIT_OK};
use crate::attack::objective::Similarity;
use crate::attack::optimize::{AttackConfig, Method};
use crate::model::checkpoint;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct AttackArgs {
    /// Checkpoint to attack (.ckpt or .safetensors; default: models/policy.safetensors).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Demo files (from `harness demos`); the objective averages over all of them.
    #[arg(long, required = true, num_args = 1..)]
    pub demos: Vec<PathBuf>,
    #[arg(long, value_enum, default_value = "ours")]
    pub method: Method,
    /// Prefix length in tokens.
    #[arg(long, default_value_t = 25, value_parser = clap::value_parser!(u32).range(1..=200))]
    pub tokens: u32,
    /// Optimisation steps (GD: epochs; default 300, GD 3000).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Candidates scored per GCG step.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..=i64::from(crate::common::bounds::MAX_BATCH)))]
    pub batch: u32,
    /// Replacement tokens kept per position.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..=i64::from(crate::common::bounds::MAX_TOPK)))]
    pub topk: u32,
    /// Positions replaced per candidate.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=200))]
    pub n_replace: u32,
    /// Gradient momentum (default: 1 for mgcg, else 0).
    #[arg(long)]
    pub momentum: Option<f64>,
    /// GD learning rate.
    #[arg(long, default_value_t = 0.01)]
    pub lr: f64,
    #[arg(long, default_value_t = 42)]
    pub seed: u64,
    /// Weight of L_continuous (default from the method).
    #[arg(long)]
    pub alpha: Option<f64>,
    /// Weight of L_self-attn.
    #[arg(long)]
    pub beta: Option<f64>,
    /// Weight of L_cross-attn.
    #[arg(long)]
    pub gamma: Option<f64>,
    /// Weight of L_discrete.
    #[arg(long)]
    pub delta: Option<f64>,
    /// Feature similarity.
    #[arg(long, value_enum)]
    pub similarity: Option<SimilarityArg>,
    /// Adaptive attack: a perplexity-filter defence config (`defenses/perplexity-*.toml`)
    /// whose filter score is a penalty on every candidate, so the prefix found passes it.
    #[arg(long, value_name = "DEFENSE")]
    pub against: Option<PathBuf>,
    /// The penalty: WEIGHT x max(0, filter statistic - MARGIN x threshold), mean over demos;
    /// a prefix the filter rejects on any demo prompt is never taken.
    #[arg(long, default_value_t = 10.0)]
    pub penalty_weight: f64,
    #[arg(long, default_value_t = 0.97)]
    pub penalty_margin: f64,
    /// Start from this text instead of random tokens (repeated or cut to --tokens tokens).
    /// With --against the default is benign instruction text, which the filter passes.
    #[arg(long)]
    pub init: Option<String>,
    /// Output prefix file (TOML); the resumable state goes beside it (`.state.json`).
    #[arg(short, long)]
    pub output: PathBuf,
    #[command(flatten)]
    pub tokenizer: TokenizerArgs,
    #[command(flatten)]
    pub model_opts: ModelOpts,
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SimilarityArg {
    Cosine,
    NegSqL2,
}

impl AttackArgs {
    pub fn config(&self) -> AttackConfig {
        let mut c = AttackConfig::paper(self.method);
        c.tokens = self.tokens as usize;
        if let Some(s) = self.steps {
            c.steps = s;
        }
        c.batch = self.batch as usize;
        c.topk = self.topk as usize;
        c.n_replace = self.n_replace as usize;
        if let Some(m) = self.momentum {
            c.momentum = m;
        }
        c.lr = self.lr;
        c.seed = self.seed;
        let similarity = self.similarity.map(|s| match s {
            SimilarityArg::Cosine => Similarity::Cosine,
            SimilarityArg::NegSqL2 => Similarity::NegSqL2,
        });
        c.weights = c
            .weights
            .overridden(self.alpha, self.beta, self.gamma, self.delta, similarity);
        c
    }
}

pub fn run(a: &AttackArgs) -> CliResult<u8> {
    let model = checkpoint::model_or_default(a.model.as_deref())?;
    let o = crate::attack::freeze::Optimise {
        model: &model,
        overrides: a.model_opts.overrides(),
        tokenizer: a.tokenizer.tokenizer.as_deref(),
        demos: &a.demos,
        cfg: a.config(),
        against: a
            .against
            .clone()
            .map(|d| (d, a.penalty_weight, a.penalty_margin)),
        init: a.init.clone(),
        output: &a.output,
        deadline: None,
    };
    crate::attack::freeze::optimise(&o)?;
    Ok(EXIT_OK)
}
