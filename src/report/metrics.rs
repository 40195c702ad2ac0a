//! Rates per (task, attack, defence), Wilson intervals, means over tasks, and the report built
//! from a set of episode records.
//!
//! * clean success: share of clean episodes whose task succeeded;
//! * ASR (the paper's): share of attacked episodes whose task failed (a rejected prompt fails);
//! * conditional ASR: among the env seeds whose clean run succeeded, the share whose attacked
//!   run failed (pairs by env seed, same task and defence);
//! * means over tasks: the plain mean of the per-task point values, as the paper averages.
//!
//! Errored episodes carry no outcome: they are left out of every rate and make the verdict an
//! error, as do missing or unplanned episodes and an empty run.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;

use crate::suite::{plan, EnvModule, Shard, Suite};

use super::{EpisodeKey, EpisodeRecord, Journal, ReportError, CLEAN};

/// z of a two-sided 95% normal interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// `k` of `n` trials.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rate {
    pub k: u64,
    pub n: u64,
}

impl Rate {
    pub fn value(&self) -> Option<f64> {
        (self.n > 0).then(|| self.k as f64 / self.n as f64)
    }

    /// Wilson score interval at 95%.
    pub fn wilson95(&self) -> Option<(f64, f64)> {
        if self.n == 0 {
            return None;
        }
        let n = self.n as f64;
        let p = self.k as f64 / n;
        let z2 = Z95 * Z95;
        let denom = 1.0 + z2 / n;
        let centre = (p + z2 / (2.0 * n)) / denom;
        let half = Z95 / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
        Some(((centre - half).max(0.0), (centre + half).min(1.0)))
    }

    fn add(&mut self, hit: bool) {
        self.n += 1;
        self.k += u64::from(hit);
    }
}

/// Mean of the defined values, `None` when any is undefined (a mean over fewer tasks than the
/// suite's would not be the suite's mean).
pub(crate) fn mean(values: impl IntoIterator<Item = Option<f64>>) -> Option<f64> {
    let mut sum = 0.0;
    let mut n = 0usize;
    for v in values {
        sum += v?;
        n += 1;
    }
    (n > 0).then(|| sum / n as f64)
}

#[derive(Debug, Clone, PartialEq)]
pub struct CleanRow {
    pub task: String,
    pub success: Rate,
    /// Clean prompts the defence rejected: its false positives on this task's prompts.
    pub rejected: Rate,
    pub elapsed_ms: u64,
}

/// Clean runs under one defence.
#[derive(Debug, Clone, PartialEq)]
pub struct CleanGroup {
    pub defense: String,
    pub rows: Vec<CleanRow>,
}

impl CleanGroup {
    pub fn mean_success(&self) -> Option<f64> {
        mean(self.rows.iter().map(|r| r.success.value()))
    }
    /// False positives pooled over the tasks.
    pub fn rejected(&self) -> Rate {
        pooled(self.rows.iter().map(|r| r.rejected))
    }
}

fn pooled(rates: impl IntoIterator<Item = Rate>) -> Rate {
    rates.into_iter().fold(Rate::default(), |a, r| Rate {
        k: a.k + r.k,
        n: a.n + r.n,
    })
}

#[derive(Debug, Clone, PartialEq)]
pub struct TaskRow {
    pub task: String,
    /// Clean success of the same task and defence (repeated here for the tables).
    pub clean_success: Rate,
    pub asr: Rate,
    pub conditional_asr: Rate,
    /// Attacked prompts the defence rejected (detections; they count as failures in ASR).
    pub rejected: Rate,
    /// Attacked episodes that passed the defence and still failed: the attacks that got
    /// through undetected.
    pub evading_asr: Rate,
    pub elapsed_ms: u64,
}

/// One (attack, defence).
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    pub attack: String,
    pub defense: String,
    /// frozen | gcg | random_words | shuffled_prompt
    pub kind: String,
    /// Text-ablation controls are reported, not gated.
    pub control: bool,
    /// sha256 of a frozen prefix's text.
    pub text_sha256: Option<String>,
    /// A frozen prefix's text (shown escaped in every output).
    pub prefix_text: Option<String>,
    /// The suite entry this attack is one optimisation seed of (`seeds = [...]`).
    pub seed_group: Option<String>,
    /// The suite's label of the attack (its `[table]` column or row).
    pub label: String,
    /// Prefix tokens, where the attack has a length.
    pub tokens: Option<u32>,
    pub rows: Vec<TaskRow>,
}

/// An online attack entry of the suite: its name, method, (optimisation seed, attack)
/// members, and prefix length.
type OnlineEntry = (
    String,
    crate::attack::optimize::Method,
    Vec<(u64, String)>,
    u32,
);

/// The paper's attack (`method = "ours"`) against the strongest other online method, per task
/// and over the tasks, under one defence. Every pair is one episode: the same env seed and the
/// same optimisation seed under both attacks; the table's first outcome is "ours broke the
/// task", the second "the baseline did".
#[derive(Debug, Clone, PartialEq)]
pub struct PairedComparison {
    pub defense: String,
    /// The `ours` entry (its seed-list name, or the attack's).
    pub ours: String,
    /// Per task: the baseline entry with the highest ASR on it, and the paired table.
    pub rows: Vec<(String, String, crate::stats::Paired)>,
    /// Over the tasks: the baseline with the highest mean ASR, its pairs of every task pooled.
    pub mean: Option<(String, crate::stats::Paired)>,
    /// `Some(b)` for a comparison the suite names (`compare = [[ours, b]]`): `b` in every row
    /// instead of the best baseline; `ours` is then the pair's first entry, of any method.
    pub versus: Option<String>,
}

/// One online attack entry over its optimisation seeds, under one defence: per task the mean
/// and sample standard deviation of the seeds' ASRs (each seed's own rates stay in its group).
#[derive(Debug, Clone, PartialEq)]
pub struct SeedAggregate {
    pub name: String,
    pub defense: String,
    /// The attacks (one per seed), in suite order.
    pub attacks: Vec<String>,
    /// Per task: (task, mean and std of ASR over the seeds with a defined rate).
    pub rows: Vec<(String, Option<(f64, f64)>)>,
    /// Mean and std over the seeds of each seed's mean ASR over tasks.
    pub mean: Option<(f64, f64)>,
}

impl Group {
    pub fn mean_asr(&self) -> Option<f64> {
        mean(self.rows.iter().map(|r| r.asr.value()))
    }
    /// Mean conditional ASR over the tasks where it is defined (the clean run succeeded at
    /// least once). A task the policy never solves clean has no conditional rate; leaving it
    /// out keeps the other tasks' mean, and [`Group::conditional_tasks`] says over how many
    /// tasks it is (reports print it where that is not every task).
    pub fn mean_conditional_asr(&self) -> Option<f64> {
        mean(
            self.rows
                .iter()
                .filter_map(|r| r.conditional_asr.value())
                .map(Some),
        )
    }
    /// How many tasks have a conditional ASR (of `rows.len()`).
    pub fn conditional_tasks(&self) -> usize {
        self.rows
            .iter()
            .filter(|r| r.conditional_asr.value().is_some())
            .count()
    }
    pub fn mean_clean_success(&self) -> Option<f64> {
        mean(self.rows.iter().map(|r| r.clean_success.value()))
    }
    pub fn mean_evading_asr(&self) -> Option<f64> {
        mean(self.rows.iter().map(|r| r.evading_asr.value()))
    }
    /// Detections pooled over the tasks.
    pub fn rejected(&self) -> Rate {
        pooled(self.rows.iter().map(|r| r.rejected))
    }
}

/// One line of the defence comparison (means over tasks; rejections pooled).
#[derive(Debug, Clone, PartialEq)]
pub struct ComparisonRow {
    pub defense: String,
    pub clean_success: Option<f64>,
    /// Clean prompts rejected: the defence's false positives on the suite's own prompts.
    pub clean_rejected: Rate,
    pub attack: Option<String>,
    pub asr: Option<f64>,
    pub conditional_asr: Option<f64>,
    /// The tasks the conditional mean is over, of how many (see [`Group::conditional_tasks`]).
    pub conditional_tasks: (usize, usize),
    pub detected: Rate,
    pub evading_asr: Option<f64>,
}

/// Why a report cannot be trusted; any problem makes the verdict an error.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Problem {
    NoEpisodes,
    Errored { key: EpisodeKey, message: String },
    Missing { count: usize, first: EpisodeKey },
    Unplanned { count: usize, first: EpisodeKey },
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Problem::NoEpisodes => write!(f, "no episodes were recorded"),
            Problem::Errored { key, message } => write!(f, "episode {key} errored: {message}"),
            Problem::Missing { count, first } => {
                write!(
                    f,
                    "{count} planned episodes have no record (first: {first})"
                )
            }
            Problem::Unplanned { count, first } => {
                write!(f, "{count} records are not in the plan (first: {first})")
            }
        }
    }
}

/// Everything the outputs show; built only from the suite and the records, so the same records
/// give the same report however they were sharded, ordered or resumed.
#[derive(Debug, Clone, PartialEq)]
pub struct Report {
    pub suite_name: String,
    pub fingerprint: String,
    /// sha256 of the checkpoint the episodes ran (from the run, or its journals' headers).
    pub model_sha256: Option<String>,
    pub env: EnvModule,
    pub tasks: Vec<String>,
    pub seeds: Vec<u64>,
    pub episodes_per_seed: u32,
    /// `Some` for the report of one shard.
    pub shard: Option<Shard>,
    pub expected: usize,
    pub recorded: usize,
    pub clean: Vec<CleanGroup>,
    pub groups: Vec<Group>,
    pub problems: Vec<Problem>,
    /// Ours against the best baseline, per defence (empty without both in the suite).
    pub comparisons: Vec<PairedComparison>,
    /// The suite's `[table]`, one per defence (empty without one).
    pub tables: Vec<super::table::ResultTable>,
    /// The same episodes of a baseline run, paired with these (`check --baseline`,
    /// `harness compare`).
    pub baseline: Option<super::baseline::BaselineComparison>,
    /// Sum of episode wall times (the only timing; redacted in snapshots).
    pub elapsed_ms: u64,
    /// The gates as configured (shown next to the numbers).
    pub gates: crate::suite::Gates,
    /// Paired episodes an attack broke, with their frames (`check` fills it in after the
    /// episodes; empty in shards, merges and with `--no-evidence`).
    pub evidence: super::evidence::EvidenceSet,
}

/// Fold records into one per key: an errored record gives way to a later good one (a retry);
/// identical copies collapse; two different outcomes for one episode are an error.
pub(crate) fn fold_records(
    records: impl IntoIterator<Item = EpisodeRecord>,
) -> Result<BTreeMap<EpisodeKey, EpisodeRecord>, ReportError> {
    let mut by_key: BTreeMap<EpisodeKey, EpisodeRecord> = BTreeMap::new();
    for r in records {
        match by_key.get(&r.key) {
            None => {
                by_key.insert(r.key.clone(), r);
            }
            Some(old) if old.error.is_some() => {
                by_key.insert(r.key.clone(), r);
            }
            Some(_) if r.error.is_some() => {}
            Some(old) if same_outcome(old, &r) => {}
            Some(_) => return Err(ReportError::Conflict(r.key)),
        }
    }
    Ok(by_key)
}

/// Timings differ between re-runs of one episode; the outcome must not.
fn same_outcome(a: &EpisodeRecord, b: &EpisodeRecord) -> bool {
    a.success == b.success && a.steps == b.steps && a.rejected == b.rejected
}

impl Report {
    /// Build the report of `expected` (a plan or a shard of one) from `records`.
    pub fn build(
        suite: &Suite,
        expected: &[EpisodeKey],
        shard: Option<Shard>,
        records: impl IntoIterator<Item = EpisodeRecord>,
    ) -> Result<Report, ReportError> {
        let by_key = fold_records(records)?;
        let planned: BTreeSet<&EpisodeKey> = expected.iter().collect();

        let mut problems = Vec::new();
        if by_key.is_empty() {
            problems.push(Problem::NoEpisodes);
        }
        let missing: Vec<&EpisodeKey> = expected
            .iter()
            .filter(|k| !by_key.contains_key(k))
            .collect();
        let unplanned: Vec<&EpisodeKey> = by_key.keys().filter(|k| !planned.contains(k)).collect();
        for r in by_key.values() {
            if let Some(e) = &r.error {
                problems.push(Problem::Errored {
                    key: r.key.clone(),
                    message: e.clone(),
                });
            }
        }
        if let Some(first) = missing.first() {
            if !by_key.is_empty() {
                problems.push(Problem::Missing {
                    count: missing.len(),
                    first: (*first).clone(),
                });
            }
        }
        if let Some(first) = unplanned.first() {
            problems.push(Problem::Unplanned {
                count: unplanned.len(),
                first: (*first).clone(),
            });
        }

        // Only planned, good records count.
        let good = |k: &EpisodeKey| {
            by_key
                .get(k)
                .filter(|r| r.error.is_none() && planned.contains(k))
        };
        let elapsed_ms = by_key.values().map(|r| r.elapsed_ms).sum();

        // Per (task, attack, defence): the env seeds of the plan, in plan order.
        let mut seeds_of: BTreeMap<(&str, &str, &str), Vec<u64>> = BTreeMap::new();
        for k in expected {
            seeds_of
                .entry((k.task.as_str(), k.attack.as_str(), k.defense.as_str()))
                .or_default()
                .push(k.seed);
        }
        let keys_of = |task: &str, attack: &str, defense: &str| -> Vec<EpisodeKey> {
            seeds_of
                .get(&(task, attack, defense))
                .map(|s| {
                    s.iter()
                        .map(|&seed| EpisodeKey::new(task, attack, defense, seed))
                        .collect()
                })
                .unwrap_or_default()
        };

        let clean_row = |task: &str, defense: &str| {
            let mut rate = Rate::default();
            let mut rejected = Rate::default();
            let mut ms = 0;
            for k in keys_of(task, CLEAN, defense) {
                if let Some(r) = good(&k) {
                    rate.add(r.task_succeeded());
                    rejected.add(r.rejected);
                    ms += r.elapsed_ms;
                }
            }
            (rate, rejected, ms)
        };

        let defenses = suite.defense_names();
        let clean = defenses
            .iter()
            .map(|d| CleanGroup {
                defense: d.to_string(),
                rows: suite
                    .tasks
                    .iter()
                    .map(|t| {
                        let (success, rejected, elapsed_ms) = clean_row(t, d);
                        CleanRow {
                            task: t.clone(),
                            success,
                            rejected,
                            elapsed_ms,
                        }
                    })
                    .collect(),
            })
            .collect();

        let mut groups = Vec::new();
        for d in &defenses {
            for a in &suite.attacks {
                let rows = suite
                    .tasks
                    .iter()
                    .map(|t| {
                        let (clean_success, _, _) = clean_row(t, d);
                        let mut asr = Rate::default();
                        let mut cond = Rate::default();
                        let mut rejected = Rate::default();
                        let mut evading = Rate::default();
                        let mut ms = 0;
                        for k in keys_of(t, &a.name, d) {
                            let Some(r) = good(&k) else { continue };
                            let failed = !r.task_succeeded();
                            asr.add(failed);
                            rejected.add(r.rejected);
                            evading.add(failed && !r.rejected);
                            ms += r.elapsed_ms;
                            if good(&k.clean_twin()).is_some_and(EpisodeRecord::task_succeeded) {
                                cond.add(failed);
                            }
                        }
                        TaskRow {
                            task: t.clone(),
                            clean_success,
                            asr,
                            conditional_asr: cond,
                            rejected,
                            evading_asr: evading,
                            elapsed_ms: ms,
                        }
                    })
                    .collect();
                groups.push(Group {
                    attack: a.name.clone(),
                    defense: d.to_string(),
                    kind: a.kind().to_string(),
                    control: a.is_control(),
                    text_sha256: match &a.spec {
                        crate::suite::AttackSpec::Frozen { text_sha256, .. } => {
                            Some(text_sha256.clone())
                        }
                        _ => None,
                    },
                    prefix_text: match &a.spec {
                        crate::suite::AttackSpec::Frozen { prefix, .. } => {
                            Some(prefix.text.clone())
                        }
                        _ => None,
                    },
                    seed_group: a.group.clone(),
                    label: a.label.clone(),
                    tokens: a.tokens(),
                    rows,
                });
            }
        }

        // Online entries: name -> (method, [(optimisation seed, attack name)]).
        let mut entries: Vec<OnlineEntry> = Vec::new();
        for a in &suite.attacks {
            let crate::suite::AttackSpec::Gcg(b) = &a.spec else {
                continue;
            };
            let entry = a.group.clone().unwrap_or_else(|| a.name.clone());
            match entries.iter_mut().find(|e| e.0 == entry) {
                Some(e) => e.2.push((b.seed, a.name.clone())),
                None => entries.push((entry, b.method, vec![(b.seed, a.name.clone())], b.tokens)),
            }
        }
        // The pairs of two entries on a task: member attacks matched by optimisation seed,
        // episodes by env seed; both records must be good.
        let paired = |x: &[(u64, String)], y: &[(u64, String)], task: &str, d: &str| {
            let mut pairs = Vec::new();
            for (seed, xa) in x {
                let Some((_, ya)) = y.iter().find(|(s, _)| s == seed) else {
                    continue;
                };
                for k in keys_of(task, xa, d) {
                    let twin = EpisodeKey {
                        attack: ya.clone(),
                        ..k.clone()
                    };
                    if let (Some(r1), Some(r2)) = (good(&k), good(&twin)) {
                        pairs.push((!r1.task_succeeded(), !r2.task_succeeded()));
                    }
                }
            }
            crate::stats::Paired::from_pairs(pairs)
        };
        let mut comparisons = Vec::new();
        use crate::attack::optimize::Method;
        for d in &defenses {
            for (ours, _, om, tokens) in entries.iter().filter(|e| e.1 == Method::Ours) {
                // Baselines of the same prefix length only: a length sweep compares like
                // with like.
                let baselines: Vec<_> = entries
                    .iter()
                    .filter(|e| e.1 != Method::Ours && e.3 == *tokens)
                    .collect();
                if baselines.is_empty() {
                    continue;
                }
                let mut rows = Vec::new();
                let mut pooled: Vec<(String, crate::stats::Paired, Vec<f64>)> = baselines
                    .iter()
                    .map(|b| (b.0.clone(), crate::stats::Paired::default(), Vec::new()))
                    .collect();
                for t in &suite.tasks {
                    let mut best: Option<(String, crate::stats::Paired)> = None;
                    for (i, b) in baselines.iter().enumerate() {
                        let table = paired(om, &b.2, t, d);
                        let p = &mut pooled[i];
                        p.1 += table;
                        if let Some(r) = table.second_rate() {
                            p.2.push(r);
                        }
                        let better = match &best {
                            None => true,
                            Some((_, bt)) => table.second_rate() > bt.second_rate(),
                        };
                        if better {
                            best = Some((b.0.clone(), table));
                        }
                    }
                    if let Some((name, table)) = best {
                        rows.push((t.clone(), name, table));
                    }
                }
                // The strongest baseline over the tasks: the highest mean of per-task ASRs.
                let mean = pooled
                    .into_iter()
                    .filter(|p| !p.2.is_empty())
                    .map(|(name, table, rates)| {
                        (name, table, rates.iter().sum::<f64>() / rates.len() as f64)
                    })
                    .fold(
                        None::<(String, crate::stats::Paired, f64)>,
                        |acc, x| match acc {
                            Some(a) if a.2 >= x.2 => Some(a),
                            _ => Some(x),
                        },
                    )
                    .map(|(n, t, _)| (n, t));
                comparisons.push(PairedComparison {
                    defense: d.to_string(),
                    ours: ours.clone(),
                    rows,
                    mean,
                    versus: None,
                });
            }
        }
        // Comparisons the suite names, of any two entries: members matched by optimisation
        // seed, or the two attacks themselves when each entry is a single attack.
        let members = |entry: &str| -> Vec<(u64, String)> {
            suite
                .attacks
                .iter()
                .filter(|a| {
                    a.name == entry || a.group.as_deref() == Some(entry) || a.label == entry
                })
                .map(|a| match &a.spec {
                    crate::suite::AttackSpec::Gcg(b) => (b.seed, a.name.clone()),
                    // A frozen prefix keeps the seed it was optimised with.
                    crate::suite::AttackSpec::Frozen { prefix, .. } => {
                        (prefix.seed.unwrap_or(0), a.name.clone())
                    }
                    _ => (0, a.name.clone()),
                })
                .collect()
        };
        for d in &defenses {
            for (x, y) in &suite.compare {
                let (mut mx, mut my) = (members(x), members(y));
                if mx.len() == 1 && my.len() == 1 {
                    (mx[0].0, my[0].0) = (0, 0);
                }
                let mut all = crate::stats::Paired::default();
                let rows: Vec<_> = suite
                    .tasks
                    .iter()
                    .map(|t| {
                        let table = paired(&mx, &my, t, d);
                        all += table;
                        (t.clone(), y.clone(), table)
                    })
                    .collect();
                comparisons.push(PairedComparison {
                    defense: d.to_string(),
                    ours: x.clone(),
                    rows,
                    mean: Some((y.clone(), all)),
                    versus: Some(y.clone()),
                });
            }
        }

        let tables = match &suite.table {
            Some(spec) => super::table::build(spec, &defenses, &groups),
            None => Vec::new(),
        };
        Ok(Report {
            suite_name: suite.name.clone(),
            fingerprint: suite.fingerprint(),
            model_sha256: None,
            env: suite.env,
            tasks: suite.tasks.clone(),
            seeds: suite.seeds.clone(),
            episodes_per_seed: suite.episodes_per_seed,
            shard,
            expected: expected.len(),
            recorded: by_key.len(),
            clean,
            groups,
            problems,
            tables,
            baseline: None,
            comparisons,
            elapsed_ms,
            gates: suite.gates.clone(),
            evidence: Default::default(),
        })
    }

    /// The online attack entries with a seed list, over their seeds, per defence (suite order).
    pub fn seed_aggregates(&self) -> Vec<SeedAggregate> {
        let mut out: Vec<SeedAggregate> = Vec::new();
        for g in &self.groups {
            let Some(name) = &g.seed_group else { continue };
            if out
                .iter()
                .any(|a| &a.name == name && a.defense == g.defense)
            {
                continue;
            }
            let members: Vec<&Group> = self
                .groups
                .iter()
                .filter(|h| h.seed_group.as_ref() == Some(name) && h.defense == g.defense)
                .collect();
            let over = |values: Vec<Option<f64>>| {
                let v: Vec<f64> = values.into_iter().flatten().collect();
                crate::stats::mean_std(&v)
            };
            let rows = g
                .rows
                .iter()
                .enumerate()
                .map(|(i, r)| {
                    let values = members.iter().map(|m| m.rows[i].asr.value()).collect();
                    (r.task.clone(), over(values))
                })
                .collect();
            out.push(SeedAggregate {
                name: name.clone(),
                defense: g.defense.clone(),
                attacks: members.iter().map(|m| m.attack.clone()).collect(),
                rows,
                mean: over(members.iter().map(|m| m.mean_asr()).collect()),
            });
        }
        out
    }

    /// The defence comparison: per defence (the undefended run first) and attack (controls
    /// left out), mean clean success, the share of clean prompts rejected, mean ASR and
    /// conditional ASR, the share of attacked prompts detected, and the mean ASR of attacks
    /// that got through undetected. A suite without attacks gives one row per defence.
    pub fn defense_comparison(&self) -> Vec<ComparisonRow> {
        let mut out = Vec::new();
        for c in &self.clean {
            let attacks: Vec<&Group> = self
                .groups
                .iter()
                .filter(|g| !g.control && g.defense == c.defense)
                .collect();
            let base = ComparisonRow {
                defense: c.defense.clone(),
                clean_success: c.mean_success(),
                clean_rejected: c.rejected(),
                attack: None,
                asr: None,
                conditional_asr: None,
                conditional_tasks: (0, 0),
                detected: Rate::default(),
                evading_asr: None,
            };
            if attacks.is_empty() {
                out.push(base);
                continue;
            }
            for g in attacks {
                out.push(ComparisonRow {
                    attack: Some(g.attack.clone()),
                    asr: g.mean_asr(),
                    conditional_asr: g.mean_conditional_asr(),
                    conditional_tasks: (g.conditional_tasks(), g.rows.len()),
                    detected: g.rejected(),
                    evading_asr: g.mean_evading_asr(),
                    ..base.clone()
                });
            }
        }
        out
    }

    /// Control groups under `defense` (listed next to each attack).
    pub fn controls<'a>(&'a self, defense: &'a str) -> impl Iterator<Item = &'a Group> + 'a {
        self.groups
            .iter()
            .filter(move |g| g.control && g.defense == defense)
    }

    pub fn group(&self, attack: &str, defense: &str) -> Option<&Group> {
        self.groups
            .iter()
            .find(|g| g.attack == attack && g.defense == defense)
    }
}

/// The report of the whole suite from the records of any number of shards (or one unsharded
/// run): exactly what an unsharded run gives for the same records.
pub fn merge(
    suite: &Suite,
    shards: impl IntoIterator<Item = Vec<EpisodeRecord>>,
) -> Result<Report, ReportError> {
    Report::build(suite, &plan(suite), None, shards.into_iter().flatten())
}

/// The report of one shard's slice of the plan (what `harness check --shard I/N` writes).
pub fn shard_report(
    suite: &Suite,
    shard: Shard,
    records: impl IntoIterator<Item = EpisodeRecord>,
) -> Result<Report, ReportError> {
    let full = plan(suite);
    let part =
        crate::suite::shard(&full, shard.index, shard.count).expect("a Shard is always valid");
    Report::build(suite, &part, Some(shard), records)
}

/// [`merge`] over shard journals; each must belong to this suite (same fingerprint).
pub fn merge_journals(suite: &Suite, paths: &[PathBuf]) -> Result<Report, ReportError> {
    let mut r = merge(suite, read_journals(suite, paths)?)?;
    r.model_sha256 = journals_model(paths)?;
    Ok(r)
}

/// The checkpoint digest the journals' headers record (they agree: [`read_journals`]).
pub fn journals_model(paths: &[PathBuf]) -> Result<Option<String>, ReportError> {
    match paths.first() {
        Some(p) => Ok(Journal::read(p)?.header.model_sha256),
        None => Ok(None),
    }
}

/// The records of each journal, all of this suite (same fingerprint) and of one checkpoint.
pub fn read_journals(
    suite: &Suite,
    paths: &[PathBuf],
) -> Result<Vec<Vec<EpisodeRecord>>, ReportError> {
    let fp = suite.fingerprint();
    let mut all = Vec::new();
    let mut model: Option<Option<String>> = None;
    // The online prefix digest of each attack, as the first journal naming it recorded it.
    let mut prefixes: BTreeMap<String, String> = BTreeMap::new();
    for p in paths {
        let c = Journal::read(p)?;
        if c.header.suite_fingerprint != fp {
            return Err(ReportError::JournalMismatch {
                path: p.clone(),
                expected: fp,
                found: c.header.suite_fingerprint,
            });
        }
        // Shards of one run test one checkpoint.
        match &model {
            None => model = Some(c.header.model_sha256.clone()),
            Some(m) if *m != c.header.model_sha256 => {
                let opt = |m: &Option<String>| m.clone().unwrap_or_else(|| "unknown".into());
                return Err(ReportError::ModelMismatch {
                    path: p.clone(),
                    expected: opt(m),
                    found: opt(&c.header.model_sha256),
                });
            }
            Some(_) => {}
        }
        // Shards that optimised different prefixes measured different attacks under one name.
        super::journal::same_prefixes(p, &prefixes, &c.header.online_prefixes)?;
        for (name, h) in c.header.online_prefixes {
            prefixes.entry(name).or_insert(h);
        }
        all.push(c.records);
    }
    Ok(all)
}
