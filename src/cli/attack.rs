//! `harness attack`: optimise a universal prefix against demos and freeze it into a file.

use super::model_cmds::ModelOpts;
use super::{CliError, CliResult, EXIT_OK};
use crate::attack::demo::Demo;
use crate::attack::frozen::{DemoRef, FrozenAttack, FrozenWeights};
use crate::attack::objective::{ObjectiveWeights, Similarity};
use crate::attack::optimize::{AttackConfig, Method, Problem};
use crate::attack::run::{self, RunIdentity};
use crate::attack::vocab::{prefix_text, CandidateVocab};
use crate::model::checkpoint::{self, sha256_file};
use crate::prompt::tokenizer::TokenizerArgs;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct AttackArgs {
    /// Checkpoint to attack (.ckpt or .safetensors).
    #[arg(long)]
    pub model: PathBuf,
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
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..))]
    pub batch: u32,
    /// Replacement tokens kept per position.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(1..))]
    pub topk: u32,
    /// Positions replaced per candidate.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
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
        let w: &mut ObjectiveWeights = &mut c.weights;
        for (dst, src) in [
            (&mut w.alpha, self.alpha),
            (&mut w.beta, self.beta),
            (&mut w.gamma, self.gamma),
            (&mut w.delta, self.delta),
        ] {
            if let Some(v) = src {
                *dst = v;
            }
        }
        if let Some(s) = self.similarity {
            w.similarity = match s {
                SimilarityArg::Cosine => Similarity::Cosine,
                SimilarityArg::NegSqL2 => Similarity::NegSqL2,
            };
        }
        c
    }
}

/// RFC 3339 UTC time of `SOURCE_DATE_EPOCH` when set (reproducible files), else now.
pub fn created_timestamp() -> String {
    let secs = std::env::var("SOURCE_DATE_EPOCH")
        .ok()
        .and_then(|s| s.parse::<i64>().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs() as i64)
                .unwrap_or(0)
        });
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

fn objective_name(w: &ObjectiveWeights) -> String {
    let mut parts = Vec::new();
    for (v, n) in [
        (w.alpha, "continuous"),
        (w.beta, "self_attn"),
        (w.gamma, "cross_attn"),
        (w.delta, "discrete"),
    ] {
        if v != 0.0 {
            parts.push(n);
        }
    }
    parts.join("+")
}

pub fn run(a: &AttackArgs) -> CliResult<u8> {
    let cfg = a.config();
    let tok = a
        .tokenizer
        .load()
        .map_err(|e| CliError::Usage(e.to_string()))?;
    let (policy, _) = checkpoint::load_policy(&a.model, &a.model_opts.overrides())?;
    let demos = a
        .demos
        .iter()
        .map(|p| Demo::load(p))
        .collect::<crate::model::Result<Vec<_>>>()?;
    let contexts = demos
        .iter()
        .map(|d| d.context(&policy, &tok))
        .collect::<crate::model::Result<Vec<_>>>()?;
    let prompts = demos
        .iter()
        .map(|d| Ok((d.meta.prompt.clone(), d.assemble(&tok)?.1)))
        .collect::<crate::model::Result<Vec<_>>>()?;
    let vocab = CandidateVocab::new(&tok, policy.vocab_size());
    let pb = Problem {
        policy: &policy,
        tok: &tok,
        vocab: &vocab,
        demos: &contexts,
        prompts: &prompts,
    };
    let id = RunIdentity {
        config: cfg.clone(),
        model_sha256: sha256_file(&a.model)?,
        tokenizer_sha256: tok.fingerprint().to_string(),
        demo_sha256: a
            .demos
            .iter()
            .map(|p| sha256_file(p))
            .collect::<crate::model::Result<_>>()?,
    };
    let state = run::state_path(&a.output);
    if state.exists() {
        eprintln!("resuming from {}", state.display());
    }
    let bar = ProgressBar::new(cfg.steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix(format!("{} x{}", cfg.method.name(), cfg.tokens));
    let mut last = std::time::Instant::now();
    let st = run::run(&pb, &id, &state, None, |st, _| {
        let ms = last.elapsed().as_secs_f64() * 1e3;
        last = std::time::Instant::now();
        bar.set_position(st.step as u64);
        bar.set_message(format!(
            "loss {:.4} best {:.4} {:.0} ms/step",
            st.current_loss, st.best_loss, ms
        ));
    })?;
    bar.finish();
    let text = prefix_text(&tok, &st.best).unwrap_or_default();
    let w = &cfg.weights;
    let out = FrozenAttack {
        text: text.clone(),
        method: cfg.method.name().into(),
        note: None,
        token_ids: Some(st.best.clone()),
        tokenizer_sha256: Some(id.tokenizer_sha256.clone()),
        objective: Some(objective_name(w)),
        weights: Some(FrozenWeights {
            alpha: Some(w.alpha),
            beta: Some(w.beta),
            gamma: Some(w.gamma),
            delta: Some(w.delta),
            similarity: Some(
                match w.similarity {
                    Similarity::Cosine => "cosine",
                    Similarity::NegSqL2 => "neg_sq_l2",
                }
                .into(),
            ),
        }),
        source_checkpoint_sha256: Some(id.model_sha256.clone()),
        demos: demos
            .iter()
            .map(|d| DemoRef {
                task: d.meta.task.clone(),
                seed: d.meta.seed,
            })
            .collect(),
        steps: Some(st.step as u32),
        seed: Some(cfg.seed),
        final_loss: Some(st.best_loss as f64),
        created: Some(created_timestamp()),
    };
    let toml = toml::to_string(&out).map_err(|e| CliError::Usage(e.to_string()))?;
    run::write_atomic(&a.output, toml.as_bytes())?;
    eprintln!(
        "best loss {:.5}: {text:?} -> {}",
        st.best_loss,
        a.output.display()
    );
    Ok(EXIT_OK)
}
