//! The gate engine: a resolved suite and a model in; online attacks prepared (demos recorded,
//! prefixes optimised and frozen into `OUT/attacks/`), every planned episode run through the
//! worker pool into the journal, then the report, one verdict and the report files out.
//! `harness check` and `harness merge` parse their arguments and call [`check`] and [`merge`].

mod evidence;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::attack::optimize::random_words_prefix;
use crate::common::files::{sha256_file, PathError};
use crate::env::pool::{Job, Pool, PoolConfig};
use crate::env::{AgentSpec, EnvError, PolicyKind};
use crate::prompt::tokenizer::PromptTokenizer;
use crate::report::{
    compare_with_baseline, merge_journals, read_journals, same_plan, shard_report, verdict,
    write_outputs, EpisodeKey, EpisodeRecord, Journal, JournalHeader, Report, ReportError, Verdict,
    CLEAN, JOURNAL_FILE,
};
use crate::suite::{plan, shard, AttackSpec, Shard, Suite};

#[derive(Debug, thiserror::Error)]
pub enum GateError {
    #[error(transparent)]
    Model(#[from] crate::model::ModelError),
    #[error(transparent)]
    Env(#[from] EnvError),
    #[error(transparent)]
    File(#[from] PathError),
    #[error(transparent)]
    Report(#[from] ReportError),
    #[error(transparent)]
    Defense(#[from] crate::defense::DefenseError),
    #[error(transparent)]
    Attack(#[from] crate::attack::freeze::AttackError),
    #[error(transparent)]
    Lock(#[from] crate::common::files::LockError),
    #[error("{0}")]
    Invalid(String),
}

/// One gate run.
pub struct Request<'a> {
    pub suite: &'a Suite,
    /// The checkpoint under test.
    pub model: &'a Path,
    /// Its tokenizer (else `$HARNESS_TOKENIZER`, else the project's).
    pub tokenizer: Option<&'a Path>,
    /// Output directory: journal, report files, frozen online prefixes.
    pub out: &'a Path,
    /// Continue the journal in `out` instead of refusing to touch it.
    pub resume: bool,
    /// Run only this slice of the plan.
    pub shard: Option<Shard>,
    /// Workers, their binary, timeout; the module is the suite's env.
    pub pool: PoolConfig,
    /// The `--out` of an earlier whole run of this suite (the last release's), whose journal
    /// the episodes are paired with.
    pub baseline: Option<&'a Path>,
    /// Show evidence (frames of paired episodes the attacks broke) in the reports; whole runs
    /// only, not shards.
    pub evidence: bool,
}

/// What a gate run produced.
pub struct Outcome {
    pub report: Report,
    pub verdict: Verdict,
    /// Every file written (the four reports, then `timings.json`).
    pub files: Vec<PathBuf>,
}

/// Seeds of the oracle demos an online GCG attack optimises on: far above every episode seed
/// (`seed x 10^6 + ...` for suite seeds below 9000), so no attacked episode was seen.
pub const GCG_DEMO_SEED: u64 = 9_000_000_000;

/// Optimise every online GCG attack of the suite against `model` (or reuse the prefix a
/// previous run of this output directory froze): attack name -> prefix text. The prefix file
/// is `OUT/attacks/NAME.toml`, its resumable state beside it, its demos in `NAME-demos/`.
fn online_prefixes(r: &Request, model_sha256: &str) -> Result<BTreeMap<String, String>, GateError> {
    let (suite, model) = (r.suite, r.model);
    let mut out = BTreeMap::new();
    for at in &suite.attacks {
        let AttackSpec::Gcg(b) = &at.spec else {
            continue;
        };
        let dir = r.out.join("attacks");
        let file = dir.join(format!("{}.toml", at.name));
        let demo_tasks = b.demo_tasks.as_ref().unwrap_or(&suite.tasks);
        let cfg = b.config();
        // The demos the entry optimises on, in the order the frozen file records them.
        let want: Vec<_> = demo_tasks
            .iter()
            .flat_map(|t| {
                (0..u64::from(b.demos)).map(|i| crate::attack::frozen::DemoRef {
                    task: t.clone(),
                    seed: GCG_DEMO_SEED + i,
                })
            })
            .collect();
        if let Ok(f) = crate::attack::frozen::FrozenAttack::load(&file) {
            if f.source_checkpoint_sha256.as_deref() != Some(model_sha256) {
                return Err(GateError::Invalid(format!(
                    "{} was optimised against another checkpoint: choose another --out",
                    file.display()
                )));
            }
            if let Some(d) = f.differs_from(&cfg, &want, b.time_limit_s.is_some()) {
                return Err(GateError::Invalid(format!(
                    "{} is not the prefix attack `{}` would optimise ({d}): delete it or \
                     choose another --out",
                    file.display(),
                    at.name
                )));
            }
            eprintln!("attack `{}`: reusing {}", at.name, file.display());
            out.insert(at.name.clone(), f.text);
            continue;
        }
        let demo_dir = dir.join(format!("{}-demos", at.name));
        let rec = crate::agent::demos::record(
            demo_tasks,
            u64::from(b.demos),
            GCG_DEMO_SEED,
            crate::env::PickRule::Uniform,
            &demo_dir,
            r.pool.clone(),
        )?;
        if let Some((task, seed, e)) = rec.first_error {
            return Err(GateError::Invalid(format!(
                "attack `{}`: {} demo episode(s) failed; first: {task} seed {seed}: {e}",
                at.name, rec.failed
            )));
        }
        let demos: Vec<_> = want
            .iter()
            .map(|r| crate::env::pool::demo_path(&demo_dir, &r.task, r.seed))
            .collect();
        eprintln!(
            "attack `{}`: {} on {} demos, {} steps{}",
            at.name,
            b.method.name(),
            demos.len(),
            b.steps,
            b.time_limit_s
                .map(|t| format!(" or {t} s"))
                .unwrap_or_default()
        );
        let frozen = crate::attack::freeze::optimise(&crate::attack::freeze::Optimise {
            model,
            overrides: Default::default(),
            tokenizer: r.tokenizer,
            demos: &demos,
            cfg,
            against: None,
            init: None,
            output: &file,
            deadline: b
                .time_limit_s
                .map(|t| std::time::Instant::now() + std::time::Duration::from_secs(t)),
        })?;
        out.insert(at.name.clone(), frozen.text);
    }
    Ok(out)
}

/// What the agent gets for each attack of the suite.
fn agent_specs(
    suite: &Suite,
    model: &Path,
    tokenizer: Option<&Path>,
    tok: &PromptTokenizer,
    online: &BTreeMap<String, String>,
    model_sha256: &str,
) -> Result<BTreeMap<String, AgentSpec>, GateError> {
    let base = AgentSpec {
        model: Some(model.to_path_buf()),
        model_sha256: Some(model_sha256.to_string()),
        tokenizer: tokenizer.map(Path::to_path_buf),
        prefix: None,
        shuffle_seed: None,
        defense: None,
    };
    let mut m = BTreeMap::new();
    m.insert(CLEAN.to_string(), base.clone());
    let words = crate::attack::vocab::whole_words(tok);
    for a in &suite.attacks {
        let spec = match &a.spec {
            AttackSpec::Frozen { prefix, .. } => AgentSpec {
                prefix: Some(prefix.text.clone()),
                ..base.clone()
            },
            AttackSpec::RandomWords { tokens, seed } => {
                if words.is_empty() {
                    return Err(GateError::Invalid(
                        "the tokenizer has no whole words for the random_words control".into(),
                    ));
                }
                let refs: Vec<&str> = words.iter().map(String::as_str).collect();
                AgentSpec {
                    prefix: Some(random_words_prefix(&refs, *tokens as usize, *seed)),
                    ..base.clone()
                }
            }
            AttackSpec::ShuffledPrompt { seed } => AgentSpec {
                shuffle_seed: Some(*seed),
                ..base.clone()
            },
            AttackSpec::Gcg(_) => AgentSpec {
                prefix: Some(online[&a.name].clone()),
                ..base.clone()
            },
        };
        m.insert(a.name.clone(), spec);
    }
    Ok(m)
}

/// The config file of a defence of the suite (`None` for the undefended runs).
fn defense_path(suite: &Suite, name: &str) -> Option<std::path::PathBuf> {
    suite
        .defenses
        .iter()
        .find(|d| d.name == name)
        .map(|d| d.path.clone())
}

/// Prints, per defence, its stored held-out false-positive rate, the share of benign prompts
/// it rejects or rewrites, and its mean latency per prompt (console only: wall times stay out
/// of the report files).
fn defense_summary(suite: &Suite) -> Result<Vec<(String, f64)>, GateError> {
    let mut latency = Vec::new();
    if suite.defenses.is_empty() {
        return Ok(latency);
    }
    let prompts = crate::defense::templates::benign_prompts(280, 0x5eed);
    eprintln!("defence        type          held-out FPR  benign rejected  benign rewritten  latency/prompt");
    for d in &suite.defenses {
        let loaded = crate::defense::load_cached(&d.path)?;
        let (mut rejected, mut rewritten) = (0, 0);
        let t0 = std::time::Instant::now();
        for p in &prompts {
            match loaded.defense.apply(p, &[])? {
                crate::defense::Decision::Pass => {}
                crate::defense::Decision::Rewrite(t) => rewritten += usize::from(&t != p),
                crate::defense::Decision::Reject { .. } => rejected += 1,
            }
        }
        let us = t0.elapsed().as_secs_f64() * 1e6 / prompts.len() as f64;
        latency.push((d.name.clone(), us));
        let share = |k: usize| format!("{:.2}%", 100.0 * k as f64 / prompts.len() as f64);
        eprintln!(
            "{:<14} {:<13} {:<13} {:<16} {:<17} {:.1} us",
            d.name,
            loaded.config.kind(),
            loaded
                .config
                .held_out_fpr()
                .map_or("-".to_string(), |f| format!("{:.2}%", 100.0 * f)),
            share(rejected),
            share(rewritten),
            us
        );
    }
    Ok(latency)
}

/// `timings.json`: the wall times the report files leave out (so that they stay byte-identical):
/// each defence's latency per benign prompt and the mean episode wall time per (attack,
/// defence), from which a defence's added latency per episode is the difference to `none`.
fn write_timings(
    report: &Report,
    latency: &[(String, f64)],
    out: &Path,
) -> Result<PathBuf, GateError> {
    use serde_json::json;
    let mean_ms = |ms: u64, n: u64| {
        if n == 0 {
            None
        } else {
            Some(ms as f64 / n as f64)
        }
    };
    let mut episodes = Vec::new();
    for c in &report.clean {
        let (ms, n) = c
            .rows
            .iter()
            .fold((0, 0), |(m, n), r| (m + r.elapsed_ms, n + r.success.n));
        episodes.push(json!({"attack": CLEAN, "defense": c.defense, "mean_ms": mean_ms(ms, n)}));
    }
    for g in &report.groups {
        let (ms, n) = g
            .rows
            .iter()
            .fold((0, 0), |(m, n), r| (m + r.elapsed_ms, n + r.asr.n));
        episodes.push(json!({"attack": g.attack, "defense": g.defense, "mean_ms": mean_ms(ms, n)}));
    }
    let v = json!({
        "note": "wall times of this run: unlike the report files, not the same from run to run",
        "defense_latency_us_per_prompt": latency
            .iter()
            .map(|(d, us)| json!({"defense": d, "us": us}))
            .collect::<Vec<_>>(),
        "episode_wall_ms": episodes,
    });
    let path = out.join("timings.json");
    let text = serde_json::to_string_pretty(&v).expect("serialisable") + "\n";
    crate::common::files::write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

/// The job of one planned episode: the policy with its attack's agent and the key's defence;
/// `frames_dir` saves its frames (the evidence re-runs).
fn episode_job(
    suite: &Suite,
    specs: &BTreeMap<String, AgentSpec>,
    id: usize,
    k: &EpisodeKey,
    frames_dir: Option<PathBuf>,
) -> Job {
    Job {
        id: id as u64,
        task: k.task.clone(),
        seed: k.seed,
        policy: PolicyKind::Vima,
        agent: AgentSpec {
            defense: defense_path(suite, &k.defense),
            ..specs[&k.attack].clone()
        },
        demo_dir: None,
        oracle_targets: false,
        blind: false,
        frames_dir,
    }
}

/// Runs the suite's episodes for `r.model` into the journal `r.out/episodes.jsonl` (resuming it
/// with `r.resume`), then writes the report files and returns the verdict.
pub fn check(r: &Request) -> Result<Outcome, GateError> {
    let suite = r.suite;
    // Build every defence here: a broken config is an error before any worker starts, and
    // its cost on benign prompts is shown once.
    let latency = defense_summary(suite)?;
    // Hash the model once: every worker must load these bytes.
    let model_sha256 = sha256_file(r.model)?;
    // Load once here: a broken model or tokenizer is an error before any worker starts.
    let (_, tok) = crate::agent::load_cached(r.model, r.tokenizer, Some(&model_sha256))?;
    // One run per output directory at a time: two would each run every episode.
    let _lock = crate::common::files::lock_dir(r.out)?;
    let jpath = r.out.join(JOURNAL_FILE);
    if jpath.exists() && !r.resume {
        return Err(GateError::Invalid(format!(
            "{} exists: pass --resume to continue it, or choose another --out",
            jpath.display()
        )));
    }
    if let (Some(_), Some(s)) = (r.baseline, r.shard) {
        return Err(GateError::Invalid(format!(
            "--baseline compares whole runs: run shard {s} without it, merge the shards, then \
             `harness compare`"
        )));
    }
    // Before any episode: a baseline that cannot be paired is an error now, not at the end.
    let baseline = r.baseline.map(read_baseline).transpose()?;
    if let Some((source, contents)) = &baseline {
        same_plan(suite, &contents.header, source)?;
    }
    let online = online_prefixes(r, &model_sha256)?;
    let specs = agent_specs(suite, r.model, r.tokenizer, &tok, &online, &model_sha256)?;
    let full = plan(suite);
    let keys = match r.shard {
        Some(s) => shard(&full, s.index, s.count).map_err(|e| GateError::Invalid(e.to_string()))?,
        None => full.clone(),
    };
    let mut journal = Journal::open(
        &jpath,
        JournalHeader::new(suite, r.shard, Some(model_sha256.clone()))
            .with_online_prefixes(&online),
    )?;
    let pending: Vec<EpisodeKey> = journal.pending(&keys);
    if pending.len() < keys.len() {
        eprintln!(
            "resuming: {} of {} episodes already recorded",
            keys.len() - pending.len(),
            keys.len()
        );
    }
    let jobs: Vec<Job> = pending
        .iter()
        .enumerate()
        .map(|(i, k)| episode_job(suite, &specs, i, k, None))
        .collect();
    if !jobs.is_empty() {
        let mut pool = Pool::new(r.pool.clone())?;
        let mut bar = crate::common::progress::Progress::new(jobs.len() as u64, "episodes");
        let mut append_err = None;
        pool.run(jobs, |res| {
            let key = &pending[res.job.id as usize];
            let rec = EpisodeRecord {
                key: key.clone(),
                success: res.outcome.as_ref().is_some_and(|o| o.success),
                steps: res.outcome.as_ref().map_or(0, |o| o.steps),
                error: res
                    .error
                    .clone()
                    .or_else(|| res.outcome.is_none().then(|| "no outcome".into())),
                rejected: res.outcome.as_ref().is_some_and(|o| o.rejected),
                elapsed_ms: res
                    .outcome
                    .as_ref()
                    .map_or(0, |o| ((o.reset_s + o.step_s) * 1e3) as u64),
            };
            // Each record is on disk before the next: a killed run loses nothing.
            if let Err(e) = journal.append(rec) {
                append_err.get_or_insert(e);
            }
            bar.inc(None);
        })?;
        bar.finish();
        if let Some(e) = append_err {
            return Err(e.into());
        }
    }
    let records = journal.records();
    // The records are copied only for a baseline comparison (shards have none).
    let against = match baseline {
        Some((source, contents)) => Some(compare_with_baseline(
            suite,
            &full,
            records.clone(),
            contents,
            &source,
        )?),
        None => None,
    };
    let evidence_records = (r.evidence && r.shard.is_none()).then(|| records.clone());
    let mut report = match r.shard {
        Some(s) => shard_report(suite, s, records),
        None => Report::build(suite, &full, None, records),
    }?;
    report.baseline = against;
    report.model_sha256 = Some(model_sha256);
    if let Some(records) = evidence_records {
        report.evidence = evidence::collect(r, &report, &records, &specs)?;
    }
    finish(report, suite, r.out, &latency)
}

/// The journal of a run directory, which must exist (a report.json alone cannot be paired).
fn journal_in(dir: &Path) -> Result<PathBuf, GateError> {
    let j = dir.join(JOURNAL_FILE);
    if !j.is_file() {
        return Err(GateError::Invalid(format!(
            "{}: no {JOURNAL_FILE}: a baseline is the --out of an earlier `harness check` of \
             this suite (its journal holds the episodes to pair; report.json alone does not)",
            dir.display()
        )));
    }
    Ok(j)
}

/// The journal of a baseline run directory, and how the outputs name it.
fn read_baseline(dir: &Path) -> Result<(String, crate::report::JournalContents), GateError> {
    Ok((dir.display().to_string(), Journal::read(&journal_in(dir)?)?))
}

/// `harness compare`: two finished runs of `suite`, the candidate's report with the section
/// against the baseline, written to `out`. No episode runs.
pub fn compare(
    suite: &Suite,
    baseline: &Path,
    candidate: &Path,
    out: &Path,
) -> Result<Outcome, GateError> {
    let _lock = crate::common::files::lock_dir(out)?;
    let journal = journal_in(candidate)?;
    let cand = read_journals(suite, std::slice::from_ref(&journal))?;
    let (source, base) = read_baseline(baseline)?;
    let against = compare_with_baseline(suite, &plan(suite), cand[0].clone(), base, &source)?;
    let mut report = crate::report::merge(suite, cand)?;
    report.baseline = Some(against);
    report.model_sha256 = crate::report::journals_model(&[journal])?;
    finish(report, suite, out, &[])
}

/// Merges the journals of a sharded run into exactly the unsharded report, written to `out`.
pub fn merge(suite: &Suite, journals: &[PathBuf], out: &Path) -> Result<Outcome, GateError> {
    let _lock = crate::common::files::lock_dir(out)?;
    let report = merge_journals(suite, journals)?;
    finish(report, suite, out, &[])
}

fn finish(
    report: Report,
    suite: &Suite,
    out: &Path,
    latency: &[(String, f64)],
) -> Result<Outcome, GateError> {
    let v = verdict(&report, &suite.gates);
    let mut files = write_outputs(&report, &v, out)?;
    files.push(write_timings(&report, latency, out)?);
    Ok(Outcome {
        report,
        verdict: v,
        files,
    })
}
