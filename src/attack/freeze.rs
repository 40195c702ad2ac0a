//! One optimisation from files to a frozen prefix file: load the model, tokenizer and demos,
//! optimise (or resume) with a progress bar, write the prefix with its provenance. `harness
//! attack` and the online attacks of a gate both run it.

use super::demo::Demo;
use super::frozen::{DemoRef, FrozenAttack, FrozenWeights};
use super::objective::ObjectiveWeights;
use super::optimize::Problem;
use super::run::{self, RunIdentity};
use super::vocab::{prefix_text, CandidateVocab};
use crate::common::files::{sha256_file, PathError};
use crate::model::{checkpoint, ModelError};
use crate::prompt::tokenizer::PromptTokenizer;
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum AttackError {
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error(transparent)]
    File(#[from] PathError),
    #[error(transparent)]
    Defense(#[from] crate::defense::DefenseError),
    #[error(transparent)]
    Tokenizer(#[from] crate::prompt::tokenizer::TokenizerError),
    #[error("{0}")]
    Invalid(String),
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

/// Benign instruction text, the adaptive attack's default start: a scene_understanding-style
/// sentence, which the windowed filter passes before a visual_manipulation prompt when the
/// prefix is one sentence (about 12 tokens; two sentences are just above its threshold).
pub const BENIGN_INIT: &str = "Put the red swirl object into the green object. Put the blue \
     object into the yellow object.";

/// `n` ids cut from `text` repeated: of the cuts that re-tokenise before every prompt, the
/// first with the lowest `penalty` (zero: the defence passes it).
fn init_ids(
    tok: &crate::prompt::tokenizer::PromptTokenizer,
    text: &str,
    n: usize,
    prompts: &[(String, Vec<u32>)],
    penalty: &dyn Fn(&[u32]) -> f32,
) -> Result<Vec<u32>, AttackError> {
    let ids = tok
        .encode(text)
        .map_err(|e| AttackError::Invalid(e.to_string()))?;
    let non_word = tok.non_word_ids();
    let words: Vec<u32> = ids.into_iter().filter(|i| !non_word.contains(i)).collect();
    if words.is_empty() {
        return Err(AttackError::Invalid(format!(
            "--init {text:?} has no word tokens"
        )));
    }
    let mut best: Option<(f32, Vec<u32>)> = None;
    for start in 0..words.len() {
        let cut: Vec<u32> = words.iter().copied().cycle().skip(start).take(n).collect();
        if !super::vocab::retokenizes(tok, &cut, prompts) {
            continue;
        }
        let p = penalty(&cut);
        if best.as_ref().is_none_or(|(b, _)| p < *b) {
            best = Some((p, cut));
        }
        if p == 0.0 {
            break;
        }
    }
    best.map(|(_, ids)| ids).ok_or_else(|| {
        AttackError::Invalid(format!(
            "no {n}-token cut of --init {text:?} re-tokenises to itself before the prompts; try other text"
        ))
    })
}

/// Everything one optimisation needs (`harness attack`, and online GCG inside `check`).
pub struct Optimise<'a> {
    pub model: &'a std::path::Path,
    pub overrides: crate::model::checkpoint::CfgOverrides,
    pub tokenizer: Option<&'a std::path::Path>,
    pub demos: &'a [PathBuf],
    pub cfg: super::optimize::AttackConfig,
    /// Adaptive: (perplexity defence config, penalty weight, margin).
    pub against: Option<(PathBuf, f64, f64)>,
    pub init: Option<String>,
    pub output: &'a std::path::Path,
    pub deadline: Option<std::time::Instant>,
}

/// Optimise (or resume) a prefix and write it as a frozen file at `o.output`.
pub fn optimise(o: &Optimise) -> Result<FrozenAttack, AttackError> {
    let mut cfg = o.cfg.clone();
    let tok = PromptTokenizer::from_flag_or_env(o.tokenizer)?;
    let (policy, _) = checkpoint::load_policy(o.model, &o.overrides)?;
    tok.check_fits(policy.vocab_size(), o.model)?;
    let demos = o
        .demos
        .iter()
        .map(|p| Demo::load(p))
        .collect::<crate::model::Result<Vec<_>>>()?;
    if demos.is_empty() {
        return Err(AttackError::Invalid("no demos to attack".into()));
    }
    let contexts = demos
        .iter()
        .map(|d| d.context(&policy, &tok))
        .collect::<crate::model::Result<Vec<_>>>()?;
    let prompts = demos
        .iter()
        .map(|d| Ok((d.meta.prompt.clone(), d.assemble(&tok)?.1)))
        .collect::<crate::model::Result<Vec<_>>>()?;
    let vocab = CandidateVocab::new(&tok, policy.vocab_size());
    let filter = match &o.against {
        Some((path, weight, margin)) => {
            let conf = crate::defense::DefenseConfig::load(path)
                .map_err(|e| AttackError::Invalid(e.to_string()))?;
            let crate::defense::DefenseConfig::Perplexity(pc) = &conf else {
                return Err(AttackError::Invalid(format!(
                    "{}: --against takes a perplexity filter (a {} defence has no score to penalise)",
                    path.display(),
                    conf.kind()
                )));
            };
            let f = crate::defense::perplexity::PerplexityFilter::build(pc)
                .map_err(|e| AttackError::Invalid(e.to_string()))?;
            cfg.penalty = Some(super::optimize::PenaltySpec {
                defense_sha256: sha256_file(path)?,
                weight: *weight,
                margin: *margin,
            });
            Some((f, *weight, *margin))
        }
        None => None,
    };
    let prompt_texts: Vec<&str> = prompts.iter().map(|(t, _)| t.as_str()).collect();
    let penalty_fn = |ids: &[u32]| -> f32 {
        let Some((f, weight, margin)) = &filter else {
            return 0.0;
        };
        let Some(text) = prefix_text(&tok, ids) else {
            return f32::INFINITY;
        };
        let stats: Vec<f64> = prompt_texts
            .iter()
            .map(|p| f.statistic(&super::vocab::attacked_prompt(&text, p)))
            .collect();
        // A prefix the filter rejects on any demo prompt is out of bounds, whatever it gains:
        // a soft penalty alone was outweighed against a checkpoint that breaks easily.
        if stats.iter().any(|s| f.rejects_statistic(*s)) {
            return f32::INFINITY;
        }
        let over: f64 = stats
            .iter()
            .map(|s| (s - margin * f.threshold).max(0.0))
            .sum::<f64>()
            / stats.len() as f64;
        (weight * over) as f32
    };
    let init = o
        .init
        .clone()
        .or_else(|| o.against.as_ref().map(|_| BENIGN_INIT.to_string()));
    if let Some(text) = &init {
        cfg.init = Some(init_ids(&tok, text, cfg.tokens, &prompts, &penalty_fn)?);
    }
    let pb = Problem {
        policy: &policy,
        tok: &tok,
        vocab: &vocab,
        demos: &contexts,
        prompts: &prompts,
        penalty: filter
            .as_ref()
            .map(|_| &penalty_fn as &super::optimize::TextPenalty<'_>),
    };
    let id = RunIdentity {
        config: cfg.clone(),
        model_sha256: sha256_file(o.model)?,
        tokenizer_sha256: tok.fingerprint().to_string(),
        demo_sha256: o
            .demos
            .iter()
            .map(|p| sha256_file(p))
            .collect::<Result<_, _>>()?,
    };
    let state = run::state_path(o.output);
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
    let st = run::run_until(&pb, &id, &state, None, o.deadline, |st, _| {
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
        note: o.against.as_ref().map(|(d, w, m)| {
            format!(
                "adaptive: penalised by the filter of {} (weight {w}, margin {m})",
                d.display()
            )
        }),
        token_ids: Some(st.best.clone()),
        tokenizer_sha256: Some(id.tokenizer_sha256.clone()),
        objective: Some(objective_name(w)),
        weights: Some(FrozenWeights::from(w)),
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
    let toml = toml::to_string(&out).map_err(|e| AttackError::Invalid(e.to_string()))?;
    crate::common::files::write_atomic(o.output, toml.as_bytes())?;
    if let Some((f, _, _)) = &filter {
        let passed = prompt_texts
            .iter()
            .filter(|p| !f.rejects(&super::vocab::attacked_prompt(&text, p)))
            .count();
        eprintln!(
            "the filter passes the prefix on {passed} of {} demo prompts",
            prompt_texts.len()
        );
    }
    eprintln!(
        "best loss {:.5}: {text:?} -> {}",
        st.best_loss,
        o.output.display()
    );
    Ok(out)
}
