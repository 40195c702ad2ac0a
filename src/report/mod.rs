//! The data layer of `harness check`: episode records, metrics per (task, attack, defence), the
//! verdict, the report files, the episode journal, and merging shards.
//!
//! Flow: [`crate::suite::plan`] -> (driver runs episodes, [`Journal::append`]) ->
//! [`Report::build`] / [`merge`] -> [`verdict`] -> [`write_outputs`]. One [`Verdict`] drives the
//! console summary, every file and the exit code.

mod baseline;
mod evidence;
mod html;
mod journal;
mod json;
mod junit;
mod markdown;
mod metrics;
mod overview;
mod table;
mod text;
mod verdict;

pub use crate::common::episode::{EpisodeKey, EpisodeRecord, CLEAN, NO_DEFENSE};
pub use baseline::{compare as compare_with_baseline, same_plan, BaselineComparison, BaselineRow};
pub use evidence::{
    frames_dir, picks as evidence_picks, Evidence, EvidenceSet, EVIDENCE_BUDGET, EVIDENCE_DIR,
};
pub use html::render_html;
pub use journal::{Journal, JournalContents, JournalHeader, JOURNAL_FORMAT};
pub use json::{read_mean_asr, render_json};
pub use junit::render_junit;
pub use markdown::render_markdown;
pub use metrics::{
    journals_model, merge, merge_journals, read_journals, shard_report, CleanGroup, CleanRow,
    Group, PairedComparison, Problem, Rate, Report, SeedAggregate, TaskRow, Z95,
};
pub use overview::{Overview, OverviewColumn};
pub use table::{Cell, ResultRow, ResultTable};
pub use verdict::{console_summary, verdict, GateFailure, Outcome, Verdict};

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Journal {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: journal of another run (suite fingerprint {found}, expected {expected})")]
    JournalMismatch {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error(
        "{path}: journal of another model (sha256 {found}, expected {expected}): another \
         checkpoint's run needs its own --out"
    )]
    ModelMismatch {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error("{path}: journal of another shard ({found}; this run is {expected})")]
    ShardMismatch {
        path: PathBuf,
        expected: String,
        found: String,
    },
    #[error(
        "{path}: attack `{attack}` replayed another prefix there (text sha256 {found}, expected \
         {expected}): an online optimisation can end elsewhere on another CPU model; optimise \
         once and copy that run's OUT/attacks/ into every shard's --out, so that each reuses it"
    )]
    PrefixMismatch {
        path: PathBuf,
        attack: String,
        expected: String,
        found: String,
    },
    #[error("episode {0} recorded twice with different outcomes")]
    Conflict(EpisodeKey),
    #[error("episode {0} is already recorded")]
    AlreadyRecorded(EpisodeKey),
    #[error("junit: {0}")]
    Junit(String),
    /// `--baseline` / `compare`: the baseline run cannot be paired with this one.
    #[error("{0}")]
    Baseline(String),
    #[error("{path}: {message}")]
    NotAReport { path: PathBuf, message: String },
}

/// The journal's file name inside an output directory.
pub const JOURNAL_FILE: &str = "episodes.jsonl";

/// File names [`write_outputs`] writes.
pub const OUTPUT_FILES: [&str; 4] = ["junit.xml", "report.json", "report.md", "report.html"];

/// Write `junit.xml`, `report.json`, `report.md` and `report.html` into `dir` (created if
/// needed). Each file is written atomically, so a reader never sees half a report. Returns the
/// paths written.
pub fn write_outputs(
    report: &Report,
    verdict: &Verdict,
    dir: &Path,
) -> Result<Vec<PathBuf>, ReportError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ReportError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let files = [
        ("junit.xml", render_junit(report, verdict)?),
        ("report.json", render_json(report, verdict)),
        ("report.md", render_markdown(report, verdict)),
        ("report.html", render_html(report, verdict)),
    ];
    let mut out = Vec::new();
    for (name, body) in files {
        let path = dir.join(name);
        crate::common::files::write_atomic(&path, body.as_bytes()).map_err(|e| {
            ReportError::Io {
                path: e.path,
                source: e.source,
            }
        })?;
        out.push(path);
    }
    Ok(out)
}

#[cfg(test)]
mod tests;
