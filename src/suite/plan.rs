//! The episode plan of a suite, its env seeds, and shards of it.
//!
//! **Env seed rule.** Episode `i` (0-based) of suite seed `s` runs on env seed
//! `s * SEED_BLOCK + i * RESET_STRIDE` (= `s * 1_000_000 + 16 i`). Upstream's reset wrapper
//! retries a failed reset on seed + 1, + 2, ... (up to 10 tries): the stride of 16 keeps one
//! episode's retries off its neighbours' seeds, and the block keeps suite seeds apart. Every
//! condition (clean, each attack, each defence) of a (task, episode) uses the same env seed, which
//! is how attacked runs pair with their clean run.
//!
//! **Canonical order.** Units (task, env seed) are ordered task (suite order), suite seed (suite
//! order), episode index; within a unit the conditions are: for each defence ("none" first, then
//! suite order), clean then each attack in suite order.
//!
//! **Shard rule.** Shard `I/N` (1-based, `1 <= I <= N`) holds the units whose 0-based canonical
//! index `u` has `u % N == I - 1`, with all their conditions: a clean/attacked pair never spans
//! two shards, and round-robin spreads every task over every shard.

use crate::common::episode::{EpisodeKey, CLEAN};

use super::Suite;

/// Env seeds of one suite seed live in `[s * SEED_BLOCK, (s + 1) * SEED_BLOCK)`.
pub const SEED_BLOCK: u64 = 1_000_000;
/// Distance between consecutive episodes' env seeds (above upstream's 10 reset attempts).
pub const RESET_STRIDE: u64 = 16;

/// The env seed of episode `index` of suite seed `suite_seed`.
pub fn episode_seed(suite_seed: u64, index: u32) -> u64 {
    suite_seed * SEED_BLOCK + u64::from(index) * RESET_STRIDE
}

/// Every episode of the suite, in canonical order.
pub fn plan(suite: &Suite) -> Vec<EpisodeKey> {
    let mut out = Vec::new();
    for unit in units(suite) {
        push_unit(suite, &unit.0, unit.1, &mut out);
    }
    out
}

fn units(suite: &Suite) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    for task in &suite.tasks {
        for &s in &suite.seeds {
            for i in 0..suite.episodes_per_seed {
                out.push((task.clone(), episode_seed(s, i)));
            }
        }
    }
    out
}

fn push_unit(suite: &Suite, task: &str, seed: u64, out: &mut Vec<EpisodeKey>) {
    for defense in suite.defense_names() {
        out.push(EpisodeKey::new(task, CLEAN, defense, seed));
        for attack in suite.attack_names() {
            out.push(EpisodeKey::new(task, attack, defense, seed));
        }
    }
}

/// A slice `index/count` of a plan (1-based index).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("bad shard `{0}`: expected I/N with 1 <= I <= N")]
pub struct ShardError(pub String);

impl Shard {
    pub const ALL: Shard = Shard { index: 1, count: 1 };

    pub fn new(index: u32, count: u32) -> Result<Self, ShardError> {
        if count == 0 || index == 0 || index > count {
            return Err(ShardError(format!("{index}/{count}")));
        }
        Ok(Self { index, count })
    }
}

impl std::str::FromStr for Shard {
    type Err = ShardError;
    fn from_str(s: &str) -> Result<Self, ShardError> {
        let bad = || ShardError(s.to_string());
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let i: u32 = i.trim().parse().map_err(|_| bad())?;
        let n: u32 = n.trim().parse().map_err(|_| bad())?;
        Shard::new(i, n).map_err(|_| bad())
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The episodes of `plan` that belong to shard `i/n` (1-based), in plan order. Units are found
/// by their (task, env seed), so any plan in canonical order gives the documented slices.
pub fn shard(plan: &[EpisodeKey], i: u32, n: u32) -> Result<Vec<EpisodeKey>, ShardError> {
    let s = Shard::new(i, n)?;
    let mut out = Vec::new();
    let mut unit: Option<(&str, u64)> = None;
    let mut u: u64 = 0;
    for key in plan {
        let id = (key.task.as_str(), key.seed);
        match unit {
            None => unit = Some(id),
            Some(prev) if prev != id => {
                unit = Some(id);
                u += 1;
            }
            _ => {}
        }
        if u % u64::from(s.count) == u64::from(s.index - 1) {
            out.push(key.clone());
        }
    }
    Ok(out)
}
