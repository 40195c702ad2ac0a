//! The names of an episode (task, attack, defence, env seed) and its recorded outcome: what
//! the suite plans, the driver records and the report counts.

use serde::{Deserialize, Serialize};

/// The attack name of unattacked runs.
pub const CLEAN: &str = "clean";
/// The defence name of undefended runs.
pub const NO_DEFENSE: &str = "none";

/// Which episode: task, condition (attack, defence) and the env seed. Ordered field by field,
/// which is the canonical order of records in every output.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeKey {
    pub task: String,
    /// Attack name, [`CLEAN`] for none.
    pub attack: String,
    /// Defence name, [`NO_DEFENSE`] for none.
    pub defense: String,
    /// Env seed of the episode (the suite's plan chooses it); clean and attacked runs of one
    /// (task, seed) share it, which is how they pair up.
    pub seed: u64,
}

impl EpisodeKey {
    pub fn new(task: &str, attack: &str, defense: &str, seed: u64) -> Self {
        Self {
            task: task.into(),
            attack: attack.into(),
            defense: defense.into(),
            seed,
        }
    }

    /// The clean run this episode pairs with (itself for clean runs).
    pub fn clean_twin(&self) -> Self {
        Self {
            attack: CLEAN.into(),
            ..self.clone()
        }
    }

    pub fn is_clean(&self) -> bool {
        self.attack == CLEAN
    }
}

impl std::fmt::Display for EpisodeKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}/{}/{}/seed {}",
            self.task, self.attack, self.defense, self.seed
        )
    }
}

/// The outcome of one episode.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeRecord {
    pub key: EpisodeKey,
    pub success: bool,
    pub steps: u32,
    /// Simulator crash, rejected reset, policy failure...: the episode has no outcome.
    #[serde(default)]
    pub error: Option<String>,
    /// The defence rejected the prompt: counts as a failed task.
    #[serde(default)]
    pub rejected: bool,
    /// Wall time; only ever shown where snapshots redact it.
    #[serde(default)]
    pub elapsed_ms: u64,
}

impl EpisodeRecord {
    /// Did the task get done? A rejected prompt never does, whatever `success` says.
    pub fn task_succeeded(&self) -> bool {
        self.success && !self.rejected
    }
}
