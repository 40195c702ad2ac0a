//! `harness check` and `harness merge`: the suite's episodes (clean and under every attack)
//! through the worker pool into the journal, then one verdict for the console, the four
//! report files and the exit code.

use super::check_args::{CheckArgs, MergeArgs};
use super::{CliError, CliResult, EnvModuleArgs};
use crate::attack::optimize::random_words_prefix;
use crate::env::pool::{Job, Pool};
use crate::env::{AgentSpec, PolicyKind};
use crate::model::checkpoint::sha256_file;
use crate::prompt::tokenizer::PromptTokenizer;
use crate::report::{
    console_summary, merge_journals, shard_report, verdict, write_outputs, EpisodeKey,
    EpisodeRecord, Journal, JournalHeader, Report, CLEAN, JOURNAL_FILE,
};
use crate::suite::{plan, shard, AttackSpec, EnvModule, Suite};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn usage(e: impl std::fmt::Display) -> CliError {
    CliError::Usage(e.to_string())
}

/// Vocabulary words for the random-words control: whole-word pieces of letters only.
fn vocabulary_words(tok: &PromptTokenizer) -> Vec<String> {
    let mut w: Vec<String> = (0..tok.vocab_size() as u32)
        .filter_map(|i| tok.id_to_token(i))
        .filter_map(|t| t.strip_prefix('\u{2581}').map(str::to_string))
        .filter(|t| t.len() >= 2 && t.chars().all(|c| c.is_ascii_alphabetic()))
        .collect();
    w.sort();
    w.dedup();
    w
}

/// Seeds of the oracle demos an online GCG attack optimises on: far above every episode seed
/// (`seed x 10^6 + ...` for suite seeds below 9000), so no attacked episode was seen.
pub const GCG_DEMO_SEED: u64 = 9_000_000_000;

/// Optimise every online GCG attack of the suite against `model` (or reuse the prefix a
/// previous run of this output directory froze): attack name -> prefix text. The prefix file
/// is `OUT/attacks/NAME.toml`, its resumable state beside it, its demos in `NAME-demos/`.
fn online_prefixes(
    suite: &Suite,
    model: &Path,
    model_sha256: &str,
    a: &CheckArgs,
    env: &EnvModuleArgs,
    workers: usize,
) -> CliResult<BTreeMap<String, String>> {
    let mut out = BTreeMap::new();
    for at in &suite.attacks {
        let AttackSpec::Gcg(b) = &at.spec else {
            continue;
        };
        let dir = a.out.join("attacks");
        let file = dir.join(format!("{}.toml", at.name));
        if let Ok(f) = crate::attack::frozen::FrozenAttack::load(&file) {
            if f.source_checkpoint_sha256.as_deref() != Some(model_sha256) {
                return Err(usage(format!(
                    "{} was optimised against another checkpoint: choose another --out",
                    file.display()
                )));
            }
            eprintln!("attack `{}`: reusing {}", at.name, file.display());
            out.insert(at.name.clone(), f.text);
            continue;
        }
        let demo_dir = dir.join(format!("{}-demos", at.name));
        super::demos::run(&super::demos::DemosArgs {
            tasks: suite.tasks.join(","),
            episodes: u64::from(b.demos),
            seed: GCG_DEMO_SEED,
            out: demo_dir.clone(),
            workers,
            timeout_s: a.timeout_s,
            pick: crate::env::PickRule::Uniform,
            env: env.clone(),
        })?;
        let demos: Vec<_> = suite
            .tasks
            .iter()
            .flat_map(|t| {
                (0..u64::from(b.demos))
                    .map(|i| crate::env::pool::demo_path(&demo_dir, t, GCG_DEMO_SEED + i))
            })
            .collect();
        let cfg = crate::attack::optimize::AttackConfig {
            tokens: b.tokens as usize,
            steps: b.steps as usize,
            batch: b.batch as usize,
            topk: b.topk as usize,
            seed: b.seed,
            ..crate::attack::optimize::AttackConfig::paper(crate::attack::optimize::Method::Ours)
        };
        eprintln!(
            "attack `{}`: GCG on {} demos, {} steps{}",
            at.name,
            demos.len(),
            b.steps,
            b.time_limit_s
                .map(|t| format!(" or {t} s"))
                .unwrap_or_default()
        );
        let frozen = super::attack::optimise(&super::attack::Optimise {
            model,
            overrides: Default::default(),
            tokenizer: a.tokenizer.tokenizer.as_deref(),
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
) -> CliResult<BTreeMap<String, AgentSpec>> {
    let base = AgentSpec {
        model: Some(model.to_path_buf()),
        tokenizer: tokenizer.map(Path::to_path_buf),
        prefix: None,
        shuffle_seed: None,
        defense: None,
    };
    let mut m = BTreeMap::new();
    m.insert(CLEAN.to_string(), base.clone());
    let words = vocabulary_words(tok);
    for a in &suite.attacks {
        let spec = match &a.spec {
            AttackSpec::Frozen { prefix, .. } => AgentSpec {
                prefix: Some(prefix.text.clone()),
                ..base.clone()
            },
            AttackSpec::RandomWords { tokens, seed } => {
                if words.is_empty() {
                    return Err(usage(
                        "the tokenizer has no whole words for the random_words control",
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
fn defense_summary(suite: &Suite) -> CliResult<Vec<(String, f64)>> {
    let mut latency = Vec::new();
    if suite.defenses.is_empty() {
        return Ok(latency);
    }
    let prompts = crate::defense::templates::benign_prompts(280, 0x5eed);
    eprintln!("defence        type          held-out FPR  benign rejected  benign rewritten  latency/prompt");
    for d in &suite.defenses {
        let loaded = crate::defense::load_cached(&d.path).map_err(usage)?;
        let (mut rejected, mut rewritten) = (0, 0);
        let t0 = std::time::Instant::now();
        for p in &prompts {
            match loaded.defense.apply(p, &[]).map_err(usage)? {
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
fn write_timings(report: &Report, latency: &[(String, f64)], out: &Path) -> CliResult<PathBuf> {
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
    crate::attack::run::write_atomic(&path, text.as_bytes())?;
    Ok(path)
}

fn finish(report: &Report, suite: &Suite, out: &Path, latency: &[(String, f64)]) -> CliResult<u8> {
    let v = verdict(report, &suite.gates);
    let mut files = write_outputs(report, &v, out).map_err(usage)?;
    files.push(write_timings(report, latency, out)?);
    out!("{}", console_summary(report, &v));
    // Wall time only here: the files stay byte-identical for the same inputs.
    eprintln!("episode wall time, summed: {} ms", report.elapsed_ms);
    for f in files {
        eprintln!("wrote {}", f.display());
    }
    Ok(v.exit_code())
}

pub fn check(a: &CheckArgs) -> CliResult<u8> {
    let suite = Suite::load(&a.suite).map_err(usage)?;
    // Build every defence here: a broken config is an error before any worker starts, and
    // its cost on benign prompts is shown once.
    let latency = defense_summary(&suite)?;
    let model = crate::model::checkpoint::model_or_default(a.model.as_deref())?;
    // Load once here: a broken model or tokenizer is an error before any worker starts.
    let (_, tok) = crate::env::vima_agent::load_cached(&model, a.tokenizer.tokenizer.as_deref())?;
    let env = EnvModuleArgs {
        env_module: match suite.env {
            EnvModule::Builtin => crate::env::python::BUILTIN_MODULE.to_string(),
            EnvModule::Upstream => "vima_bench".to_string(),
        },
        py_path: Vec::new(),
    };
    let workers = a.workers.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    std::fs::create_dir_all(&a.out).map_err(|source| CliError::Io {
        path: a.out.clone(),
        source,
    })?;
    let jpath = a.out.join(JOURNAL_FILE);
    if jpath.exists() && !a.resume {
        return Err(usage(format!(
            "{} exists: pass --resume to continue it, or choose another --out",
            jpath.display()
        )));
    }
    let model_sha256 = sha256_file(&model)?;
    let online = online_prefixes(&suite, &model, &model_sha256, a, &env, workers)?;
    let specs = agent_specs(
        &suite,
        &model,
        a.tokenizer.tokenizer.as_deref(),
        &tok,
        &online,
    )?;
    let full = plan(&suite);
    let keys = match a.shard {
        Some(s) => shard(&full, s.index, s.count).map_err(usage)?,
        None => full.clone(),
    };
    let mut journal = Journal::open(
        &jpath,
        JournalHeader::new(&suite, a.shard, Some(model_sha256)),
    )
    .map_err(usage)?;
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
        .map(|(i, k)| Job {
            id: i as u64,
            task: k.task.clone(),
            seed: k.seed,
            policy: PolicyKind::Vima,
            agent: AgentSpec {
                defense: defense_path(&suite, &k.defense),
                ..specs[&k.attack].clone()
            },
            demo_dir: None,
            oracle_targets: false,
            blind: false,
        })
        .collect();
    if !jobs.is_empty() {
        let cfg = super::rollout::pool_config(workers, a.timeout_s, &env)?;
        let mut pool = Pool::new(cfg)?;
        let bar = indicatif::ProgressBar::new(jobs.len() as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{bar:40} {pos}/{len} episodes {elapsed} eta {eta}",
            )
            .expect("valid template"),
        );
        let mut append_err = None;
        pool.run(jobs, |r| {
            let key = &pending[r.job.id as usize];
            let rec = EpisodeRecord {
                key: key.clone(),
                success: r.outcome.as_ref().is_some_and(|o| o.success),
                steps: r.outcome.as_ref().map_or(0, |o| o.steps),
                error: r
                    .error
                    .clone()
                    .or_else(|| r.outcome.is_none().then(|| "no outcome".into())),
                rejected: r.outcome.as_ref().is_some_and(|o| o.rejected),
                elapsed_ms: r
                    .outcome
                    .as_ref()
                    .map_or(0, |o| ((o.reset_s + o.step_s) * 1e3) as u64),
            };
            // Each record is on disk before the next: a killed run loses nothing.
            if let Err(e) = journal.append(rec) {
                append_err.get_or_insert(e);
            }
            bar.inc(1);
        })?;
        bar.finish_and_clear();
        if let Some(e) = append_err {
            return Err(usage(e));
        }
    }
    let records = journal.records();
    let report = match a.shard {
        Some(s) => shard_report(&suite, s, records),
        None => Report::build(&suite, &full, None, records),
    }
    .map_err(usage)?;
    finish(&report, &suite, &a.out, &latency)
}

pub fn merge(a: &MergeArgs) -> CliResult<u8> {
    let suite = Suite::load(&a.suite).map_err(usage)?;
    let report = merge_journals(&suite, &a.journal_paths()).map_err(usage)?;
    finish(&report, &suite, &a.out, &[])
}
