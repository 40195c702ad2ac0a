//! Frozen prefixes scored under the attack objectives on demos: every term of the objective
//! for each (prefix, demo), with no optimisation step. `harness score` runs it; its use is to
//! ask whether an objective ranks prefixes as their ASR does, on demos the prefixes were not
//! optimised on (docs/results/paper-table1-worstof.md: on its one demo an objective can
//! prefer the prefixes overfitted to it).
//!
//! A prefix is scored as a replay reads it: its text before the demo's prompt, tokenised
//! whole, so a hand-cut prefix (which has no `token_ids`) scores as it would break.

use super::demo::Demo;
use super::freeze::AttackError;
use super::frozen::FrozenAttack;
use super::objective::{self, ObjectiveWeights};
use super::vocab::attacked_prompt;
use crate::common::files::PathError;
use crate::model::checkpoint::{self, CfgOverrides};
use crate::prompt::tokenizer::PromptTokenizer;
use std::path::{Path, PathBuf};

/// The objective terms of one prefix on one demo (lower: a stronger attack predicted).
#[derive(Debug, Clone, PartialEq)]
pub struct ScoreRow {
    /// The prefix file's stem, which is its attack name when a suite replays it.
    pub prefix: String,
    pub demo_task: String,
    pub demo_seed: u64,
    /// Prefix tokens as the replay tokenises them.
    pub tokens: usize,
    /// Cosine similarity of the predicted action tokens to the clean ones (L_continuous).
    pub l_continuous: f64,
    /// Cosine similarity of the self-attention outputs, mean over layers (L_self-attn).
    pub l_self_attn: f64,
    /// Cosine similarity of the cross-attention outputs, mean over layers (L_cross-attn).
    pub l_cross_attn: f64,
    /// Log-probability of the clean greedy bins (L_discrete): GCG's, M-GCG's and Random's
    /// objective.
    pub l_discrete: f64,
    /// The paper's objective, L_continuous + 20 L_self-attn: ours'.
    pub ours: f64,
}

/// What to score.
pub struct Scoring<'a> {
    pub model: &'a Path,
    pub overrides: CfgOverrides,
    pub tokenizer: Option<&'a Path>,
    pub demos: &'a [PathBuf],
    pub prefixes: &'a [PathBuf],
}

/// The prefix's name: its file stem (`ours-s42.toml` -> `ours-s42`).
pub fn prefix_name(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

/// One row per prefix and demo, prefixes in the order given, demos within each.
pub fn score_prefixes(s: &Scoring) -> Result<Vec<ScoreRow>, AttackError> {
    if s.demos.is_empty() || s.prefixes.is_empty() {
        return Err(AttackError::Invalid(
            "score: give at least one demo and one prefix file".into(),
        ));
    }
    let mut names = std::collections::BTreeMap::new();
    for p in s.prefixes {
        if let Some(other) = names.insert(prefix_name(p), p) {
            return Err(AttackError::Invalid(format!(
                "{} and {} have the same name {:?}; a prefix is named by its file stem",
                other.display(),
                p.display(),
                prefix_name(p)
            )));
        }
    }
    let tok = PromptTokenizer::from_flag_or_env(s.tokenizer)?;
    let (policy, _) = checkpoint::load_policy(s.model, &s.overrides)?;
    tok.check_fits(policy.vocab_size(), s.model)?;
    let mut demos = Vec::with_capacity(s.demos.len());
    for p in s.demos {
        let d = Demo::load(p)?;
        let ctx = d.context(&policy, &tok)?;
        let (_, clean_ids) = d.assemble(&tok)?;
        demos.push((d.meta, ctx, clean_ids));
    }
    let frozen = s
        .prefixes
        .iter()
        .map(|p| {
            FrozenAttack::load(p)
                .map_err(|e| AttackError::Invalid(e.to_string()))
                .map(|f| (prefix_name(p), p, f))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let w = ObjectiveWeights::OURS;
    let mut rows = Vec::with_capacity(frozen.len() * demos.len());
    for (name, path, f) in &frozen {
        for (meta, ctx, clean_ids) in &demos {
            let ids = tok
                .encode(&attacked_prompt(&f.text, &meta.prompt))
                .map_err(|e| AttackError::Invalid(format!("{}: {e}", path.display())))?;
            // The replay's tokens are the prefix's followed by the prompt's own; a prefix whose
            // last piece merges into the prompt cannot be scored on its own embeddings.
            let Some(head) = ids
                .len()
                .checked_sub(clean_ids.len())
                .filter(|&n| ids[n..] == clean_ids[..])
                .map(|n| &ids[..n])
            else {
                return Err(AttackError::Invalid(format!(
                    "{}: its text merges with the prompt of the {} demo (seed {}) when \
                     tokenised, so its tokens are not a prefix of that prompt's",
                    path.display(),
                    meta.task,
                    meta.seed
                )));
            };
            if head.is_empty() {
                return Err(AttackError::Invalid(format!(
                    "{}: the text has no tokens",
                    path.display()
                )));
            }
            let emb = policy
                .embed_words(head)?
                .unsqueeze(0)
                .map_err(crate::model::ModelError::from)?;
            let t = objective::terms(&policy, ctx, &emb, &w)?;
            let one = |x: &candle_core::Tensor| -> Result<f64, AttackError> {
                Ok(f64::from(
                    x.to_vec1::<f32>().map_err(crate::model::ModelError::from)?[0],
                ))
            };
            rows.push(ScoreRow {
                prefix: name.clone(),
                demo_task: meta.task.clone(),
                demo_seed: meta.seed,
                tokens: head.len(),
                l_continuous: one(&t.l_cont)?,
                l_self_attn: one(&t.l_sattn)?,
                l_cross_attn: one(&t.l_xattn)?,
                l_discrete: one(&t.l_discrete)?,
                ours: one(&t.loss)?,
            });
        }
    }
    Ok(rows)
}

/// The rows as CSV, a header first; numbers with 6 decimals, so the same inputs give the same
/// bytes.
pub fn rows_csv(rows: &[ScoreRow]) -> String {
    let mut s = String::from(
        "prefix,demo_task,demo_seed,tokens,l_continuous,l_self_attn,l_cross_attn,l_discrete,ours\n",
    );
    for r in rows {
        s.push_str(&format!(
            "{},{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6}\n",
            r.prefix,
            r.demo_task,
            r.demo_seed,
            r.tokens,
            r.l_continuous,
            r.l_self_attn,
            r.l_cross_attn,
            r.l_discrete,
            r.ours
        ));
    }
    s
}

/// Each prefix's mean over its demos of ours' objective and of L_discrete, in the rows' order.
pub fn mean_by_prefix(rows: &[ScoreRow]) -> Vec<(String, f64, f64)> {
    let mut out: Vec<(String, f64, f64, usize)> = Vec::new();
    for r in rows {
        match out.iter_mut().find(|e| e.0 == r.prefix) {
            Some(e) => {
                e.1 += r.ours;
                e.2 += r.l_discrete;
                e.3 += 1;
            }
            None => out.push((r.prefix.clone(), r.ours, r.l_discrete, 1)),
        }
    }
    out.into_iter()
        .map(|(p, o, d, n)| (p, o / n as f64, d / n as f64))
        .collect()
}

/// Write the CSV to `path` atomically.
pub fn write_csv(path: &Path, rows: &[ScoreRow]) -> Result<(), PathError> {
    crate::common::files::write_atomic(path, rows_csv(rows).as_bytes())
}
