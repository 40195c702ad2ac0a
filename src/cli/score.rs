//! `harness score`: frozen prefixes scored under the attack objectives on demos, with no
//! optimisation; given a finished run, how well each objective ranks the prefixes by their ASR.

use super::{usage, CliResult, ModelOpts, TokenizerArgs, EXIT_OK};
use crate::attack::score::{mean_by_prefix, score_prefixes, write_csv, Scoring};
use crate::model::checkpoint;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ScoreArgs {
    /// Checkpoint whose objectives score the prefixes (default: models/policy.safetensors).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Demo files (from `harness demos`); each prefix is scored on each.
    #[arg(long, required = true, num_args = 1..)]
    pub demos: Vec<PathBuf>,
    /// Frozen prefix files; a prefix is named by its file stem, as a suite names its replay.
    #[arg(long, required = true, num_args = 1..)]
    pub prefixes: Vec<PathBuf>,
    /// A finished `check` run (its output directory or report.json) that replayed these
    /// prefixes: adds each one's mean ASR and each objective's Spearman rho with it.
    #[arg(long, value_name = "RUN")]
    pub report: Option<PathBuf>,
    /// Write every (prefix, demo) row, all four objective terms, as CSV.
    #[arg(short, long, value_name = "CSV")]
    pub output: Option<PathBuf>,
    #[command(flatten)]
    pub tokenizer: TokenizerArgs,
    #[command(flatten)]
    pub model_opts: ModelOpts,
}

pub fn run(a: &ScoreArgs) -> CliResult<u8> {
    let model = checkpoint::model_or_default(a.model.as_deref())?;
    // The report first: a wrong path fails before any model is loaded.
    let asr = match &a.report {
        Some(r) => Some(crate::report::read_mean_asr(r).map_err(usage)?),
        None => None,
    };
    let rows = score_prefixes(&Scoring {
        model: &model,
        overrides: a.model_opts.overrides(),
        tokenizer: a.tokenizer.tokenizer.as_deref(),
        demos: &a.demos,
        prefixes: &a.prefixes,
    })?;
    if let Some(out) = &a.output {
        write_csv(out, &rows)?;
    }
    let means = mean_by_prefix(&rows);
    outln!(
        "mean over {} demos; lower is a stronger attack predicted",
        a.demos.len()
    );
    outln!("| prefix | ours' objective | L_discrete | mean ASR % |");
    outln!("|---|---|---|---|");
    for (p, ours, disc) in &means {
        let asr_cell = asr
            .as_ref()
            .and_then(|m| m.get(p))
            .map_or("-".to_string(), |v| format!("{:.2}", 100.0 * v));
        outln!("| {p} | {ours:.4} | {disc:.4} | {asr_cell} |");
    }
    if let Some(m) = &asr {
        let known: Vec<_> = means.iter().filter(|e| m.contains_key(&e.0)).collect();
        let missing = means.len() - known.len();
        if missing > 0 {
            eprintln!("{missing} prefix(es) have no attack of that name in the report");
        }
        // Agreement: a lower score for a prefix that breaks more, so rho against minus ASR.
        let neg_asr: Vec<f64> = known.iter().map(|e| -m[&e.0]).collect();
        for (label, pick) in [
            (
                "ours' objective",
                (|e: &&(String, f64, f64)| e.1) as fn(&&_) -> f64,
            ),
            ("L_discrete", |e| e.2),
        ] {
            let scores: Vec<f64> = known.iter().map(pick).collect();
            match crate::stats::spearman(&scores, &neg_asr) {
                Some(r) => outln!(
                    "Spearman rho of {label} against minus mean ASR over {} prefixes: {r:+.2}",
                    known.len()
                ),
                None => outln!(
                    "Spearman rho of {label}: undefined over {} prefixes (fewer than two, or a \
                     constant column)",
                    known.len()
                ),
            }
        }
    }
    Ok(EXIT_OK)
}
