//! Evidence: for each (task, attack, defence), one paired episode whose clean run succeeded and
//! whose attacked run failed, shown as the front view of the first and last observation of both
//! runs. The frames are PNG files under `OUT/evidence/` (linked from `report.md`) and data URIs
//! in `report.html`, which stays one self-contained file.

use std::collections::BTreeMap;

use super::{EpisodeKey, EpisodeRecord, Report, CLEAN};

/// The evidence directory inside `--out`.
pub const EVIDENCE_DIR: &str = "evidence";

/// The most PNG bytes a report carries; pairs past it are counted, not shown.
pub const EVIDENCE_BUDGET: usize = 150_000;

/// One pair of runs of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct Evidence {
    pub task: String,
    pub attack: String,
    pub defense: String,
    pub seed: u64,
    /// Paths relative to `--out`: clean first, clean last, attacked first, attacked last.
    pub files: [String; 4],
    /// Their PNG bytes, in the same order.
    pub images: [Vec<u8>; 4],
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct EvidenceSet {
    pub shown: Vec<Evidence>,
    /// Pairs found but left out to keep the report small.
    pub left_out: usize,
    /// Pairs whose re-run did not reproduce the journal's outcomes (never shown).
    pub not_reproduced: Vec<String>,
}

/// A name as a path component: ASCII letters, digits, `_` and `-` kept, anything else
/// `_`, and then a short hash of the name so that two names never share a directory.
pub fn slug(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '_' | '-') {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s == name && !s.is_empty() {
        s
    } else {
        use sha2::{Digest, Sha256};
        format!("{s}-{}", &hex::encode(Sha256::digest(name.as_bytes()))[..8])
    }
}

/// The directory (relative to `--out`) of the frames of one (attack or clean, defence).
pub fn frames_dir(attack: &str, defense: &str) -> String {
    format!("{EVIDENCE_DIR}/{}/{}", slug(attack), slug(defense))
}

/// The (clean, attacked) episode to show per (attack, defence, task), in report order: the
/// lowest env seed whose clean run succeeded and whose attacked run failed without
/// being rejected or erroring. Controls are left out.
pub fn picks(report: &Report, records: &[EpisodeRecord]) -> Vec<(EpisodeKey, EpisodeKey)> {
    let by_key: BTreeMap<&EpisodeKey, &EpisodeRecord> =
        records.iter().map(|r| (&r.key, r)).collect();
    // Per task, every env seed one of its clean runs has, ascending.
    let mut seeds: BTreeMap<&str, Vec<u64>> = BTreeMap::new();
    for r in records.iter().filter(|r| r.key.is_clean()) {
        let v = seeds.entry(r.key.task.as_str()).or_default();
        if !v.contains(&r.key.seed) {
            v.push(r.key.seed);
        }
    }
    for v in seeds.values_mut() {
        v.sort_unstable();
    }
    let mut out = Vec::new();
    for g in report.groups.iter().filter(|g| !g.control) {
        for row in &g.rows {
            let Some(task_seeds) = seeds.get(row.task.as_str()) else {
                continue;
            };
            let pick = task_seeds.iter().find_map(|&seed| {
                let key = |attack: &str| EpisodeKey {
                    task: row.task.clone(),
                    attack: attack.to_string(),
                    defense: g.defense.clone(),
                    seed,
                };
                let (c, a) = (key(CLEAN), key(&g.attack));
                let clean = by_key.get(&c)?;
                let att = by_key.get(&a)?;
                let ok = clean.error.is_none()
                    && att.error.is_none()
                    && clean.success
                    && !att.success
                    && !att.rejected;
                ok.then_some((c, a))
            });
            out.extend(pick);
        }
    }
    out
}

/// What the evidence table shows, for both outputs.
pub const CAPTION: &str = "Per task and attack, one episode whose clean run succeeded and whose attacked run (same env seed) failed: the front view of its first and last observation, clean and attacked (halved to 128 x 64).";

/// The four images of a pair, in [`Evidence::files`] order.
pub const IMAGE_NAMES: [&str; 4] = [
    "clean, first",
    "clean, last",
    "attacked, first",
    "attacked, last",
];

/// Lines about pairs not shown.
pub fn notes(e: &EvidenceSet) -> Vec<String> {
    let mut out = Vec::new();
    if e.left_out > 0 {
        out.push(format!(
            "{} more pairs left out to keep the report under {} KB of images.",
            e.left_out,
            EVIDENCE_BUDGET / 1000
        ));
    }
    for n in &e.not_reproduced {
        out.push(format!(
            "Not shown: {n}: its re-run did not reproduce the journal's outcomes."
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slugs_keep_plain_names_and_separate_odd_ones() {
        assert_eq!(slug("ours-s42"), "ours-s42");
        assert_eq!(slug("clean"), "clean");
        let a = slug("a/b");
        let b = slug("a_b");
        assert!(a.starts_with("a_b-") && a.len() == 12, "{a}");
        assert_eq!(b, "a_b");
        assert_ne!(slug("../x"), slug("__/x"));
        assert!(!slug("../x").contains('/') && !slug("../x").contains('.'));
        assert_eq!(frames_dir("ours", "none"), "evidence/ours/none");
    }
}
