//! A candidate against the last release: both runs of one suite saw the same episodes (same
//! plan, same env seeds), so each episode is a pair (candidate failed, baseline failed) and a
//! regression is tested on the discordant pairs (exact McNemar) instead of by comparing two
//! independent intervals. Online attacks are optimised against each model, so an online
//! attack's pairs set the candidate's own prefix against the baseline's own prefix; frozen
//! prefixes are the same text for both.

use std::collections::BTreeMap;

use super::journal::{JournalContents, JournalHeader};
use super::metrics::fold_records;
use super::{EpisodeKey, EpisodeRecord, ReportError, CLEAN};
use crate::stats::Paired;
use crate::suite::Suite;

/// One (attack or `clean`, defence, task or all tasks): the pairs (candidate failed, baseline
/// failed). For `clean` a failure is a clean episode not solved, so the increase is the drop
/// in clean success.
#[derive(Debug, Clone, PartialEq)]
pub struct BaselineRow {
    pub attack: String,
    pub defense: String,
    /// `None`: every task's pairs pooled.
    pub task: Option<String>,
    /// Whether the attack is a control (reported, never gated).
    pub control: bool,
    pub paired: Paired,
}

impl BaselineRow {
    /// Candidate's failure rate minus the baseline's: the ASR increase, or the clean-success
    /// drop for `clean`.
    pub fn increase(&self) -> Option<f64> {
        self.paired.difference()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct BaselineComparison {
    /// The baseline run's directory as given, for the outputs.
    pub source: String,
    /// The model the baseline journal was recorded with.
    pub model_sha256: Option<String>,
    /// Clean rows first, then the attacks in suite order; per (attack, defence) the tasks in
    /// suite order, then the pooled row.
    pub rows: Vec<BaselineRow>,
}

/// A baseline must have run this very plan (the model may differ): checked by [`compare`], and
/// by `check --baseline` before any episode runs.
pub fn same_plan(suite: &Suite, header: &JournalHeader, source: &str) -> Result<(), ReportError> {
    let fingerprint = suite.fingerprint();
    if header.suite_fingerprint == fingerprint {
        return Ok(());
    }
    Err(ReportError::Baseline(format!(
        "{source}: the baseline ran another plan (suite fingerprint {}, this suite's {}): \
         same suite file, seeds, attacks and defences needed",
        header.suite_fingerprint, fingerprint
    )))
}

/// Pair every planned episode of `expected` in `candidate` with the same episode in
/// `baseline`. The baseline must be a whole run of this very suite (same fingerprint, every
/// planned episode recorded without error); the model may differ.
pub fn compare(
    suite: &Suite,
    expected: &[EpisodeKey],
    candidate: Vec<EpisodeRecord>,
    baseline: JournalContents,
    source: &str,
) -> Result<BaselineComparison, ReportError> {
    same_plan(suite, &baseline.header, source)?;
    let cand = fold_records(candidate)?;
    let base = fold_records(baseline.records)?;
    let good = |m: &BTreeMap<EpisodeKey, EpisodeRecord>, k: &EpisodeKey| {
        m.get(k).filter(|r| r.error.is_none()).cloned()
    };
    let missing: Vec<&EpisodeKey> = expected
        .iter()
        .filter(|k| good(&base, k).is_none())
        .collect();
    if let Some(first) = missing.first() {
        return Err(ReportError::Baseline(format!(
            "{source}: the baseline has no good record of {} planned episodes (first: {first}); \
             finish it (check --resume) or merge its shards first",
            missing.len()
        )));
    }
    let mut cells: BTreeMap<(String, String, String), Paired> = BTreeMap::new();
    for k in expected {
        let (Some(c), Some(b)) = (good(&cand, k), good(&base, k)) else {
            continue;
        };
        *cells
            .entry((k.attack.clone(), k.defense.clone(), k.task.clone()))
            .or_default() += Paired::from_pairs([(!c.task_succeeded(), !b.task_succeeded())]);
    }
    let mut rows = Vec::new();
    let attacks = std::iter::once((CLEAN.to_string(), false)).chain(
        suite
            .attacks
            .iter()
            .map(|a| (a.name.clone(), a.is_control())),
    );
    let attacks: Vec<(String, bool)> = attacks.collect();
    for d in suite.defense_names() {
        for (a, control) in &attacks {
            let mut all = Paired::default();
            for t in &suite.tasks {
                let p = cells
                    .get(&(a.clone(), d.to_string(), t.clone()))
                    .copied()
                    .unwrap_or_default();
                all += p;
                rows.push(BaselineRow {
                    attack: a.clone(),
                    defense: d.to_string(),
                    task: Some(t.clone()),
                    control: *control,
                    paired: p,
                });
            }
            rows.push(BaselineRow {
                attack: a.clone(),
                defense: d.to_string(),
                task: None,
                control: *control,
                paired: all,
            });
        }
    }
    Ok(BaselineComparison {
        source: source.to_string(),
        model_sha256: baseline.header.model_sha256,
        rows,
    })
}
