//! The reports' evidence: the paired episodes the attacks broke, run once more with their
//! frames saved. Episodes are deterministic (same seed, same model, same prefix), so the re-run
//! must give the journal's outcomes; a pair whose re-run does not is named and never shown.
//! Frames already on disk (a resumed run) are reused.

use std::path::Path;

use crate::env::frames::frame_paths;
use crate::env::pool::{Job, Pool};
use crate::report::{EpisodeKey, EpisodeRecord, Evidence, EvidenceSet, Report, EVIDENCE_BUDGET};

use super::{episode_job, GateError, Request};
use crate::env::AgentSpec;

/// The frames directory of a key, relative to `--out` and absolute.
fn dir_of(out: &Path, k: &EpisodeKey) -> (String, std::path::PathBuf) {
    let rel = crate::report::frames_dir(&k.attack, &k.defense);
    // Absolute: the workers need not share this process's working directory.
    let abs = out.join(&rel);
    (rel, std::path::absolute(&abs).unwrap_or(abs))
}

fn have_frames(out: &Path, k: &EpisodeKey) -> bool {
    let (_, dir) = dir_of(out, k);
    frame_paths(&dir, &k.task, k.seed)
        .iter()
        .all(|p| p.is_file())
}

/// Picks the pairs, re-runs those without frames on disk, and reads the PNGs back within
/// [`EVIDENCE_BUDGET`].
pub(super) fn collect(
    r: &Request,
    report: &Report,
    records: &[EpisodeRecord],
    specs: &std::collections::BTreeMap<String, AgentSpec>,
) -> Result<EvidenceSet, GateError> {
    let picks = crate::report::evidence_picks(report, records);
    let by_key: std::collections::BTreeMap<&EpisodeKey, &EpisodeRecord> =
        records.iter().map(|x| (&x.key, x)).collect();
    let mut keys: Vec<&EpisodeKey> = Vec::new();
    for (c, a) in &picks {
        for k in [c, a] {
            if !have_frames(r.out, k) && !keys.contains(&k) {
                keys.push(k);
            }
        }
    }
    let mut failed: Vec<EpisodeKey> = Vec::new();
    if !keys.is_empty() {
        eprintln!(
            "evidence: re-running {} episodes for their frames",
            keys.len()
        );
        let jobs: Vec<Job> = keys
            .iter()
            .enumerate()
            .map(|(i, k)| episode_job(r.suite, specs, i, k, Some(dir_of(r.out, k).1)))
            .collect();
        let mut pool = Pool::new(r.pool.clone())?;
        pool.run(jobs, |res| {
            let k = keys[res.job.id as usize];
            let journal = by_key[k];
            let same = res
                .outcome
                .as_ref()
                .is_some_and(|o| o.success == journal.success && o.rejected == journal.rejected);
            if !same {
                // Never show frames of another outcome, now or on a resume.
                let (_, dir) = dir_of(r.out, k);
                for p in frame_paths(&dir, &k.task, k.seed) {
                    let _ = std::fs::remove_file(p);
                }
                failed.push(k.clone());
            }
        })?;
    }
    let mut set = EvidenceSet::default();
    let mut bytes = 0;
    for (c, a) in picks {
        if failed.contains(&c) || failed.contains(&a) {
            set.not_reproduced.push(format!(
                "{} / {} / {} seed {}",
                a.task, a.attack, a.defense, a.seed
            ));
            continue;
        }
        let mut files: Vec<String> = Vec::new();
        let mut images: Vec<Vec<u8>> = Vec::new();
        for k in [&c, &a] {
            let (rel, dir) = dir_of(r.out, k);
            for p in frame_paths(&dir, &k.task, k.seed) {
                let name = p.file_name().expect("a file name").to_string_lossy();
                files.push(format!("{rel}/{name}"));
                images.push(std::fs::read(&p).map_err(crate::common::files::at(&p))?);
            }
        }
        let size: usize = images.iter().map(Vec::len).sum();
        if bytes + size > EVIDENCE_BUDGET {
            set.left_out += 1;
            continue;
        }
        bytes += size;
        set.shown.push(Evidence {
            task: a.task.clone(),
            attack: a.attack.clone(),
            defense: a.defense.clone(),
            seed: a.seed,
            files: files.try_into().expect("four files"),
            images: images.try_into().expect("four images"),
        });
    }
    Ok(set)
}
