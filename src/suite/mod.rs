//! Suite files (`suites/*.toml`): which env, tasks, episodes, seeds, attacks, defences and gate
//! thresholds a `harness check` run uses; and the episode plan derived from them.
//!
//! ```toml
//! name = "smoke"                  # optional, default: the file stem
//! env = "builtin"                 # or "upstream"
//! tasks = ["visual_manipulation"] # optional, default: the 13 Level-1 tasks
//! episodes_per_seed = 4
//! seeds = [42]
//! defenses = ["../defenses/*.toml"]   # optional; "none" is always run
//!
//! [[attacks]]
//! type = "frozen"                 # frozen | gcg | random_words | shuffled_prompt
//! files = ["../attacks/*.toml"]
//!
//! [gates]
//! max_asr = 0.5
//! max_mean_asr = 0.3
//! max_conditional_asr = 0.5
//! min_clean_success = 0.6
//! [gates.tasks.twist]
//! max_asr = 0.9
//! ```
//!
//! Relative paths resolve against the suite file's directory, so a run does not depend on the
//! working directory. Globs (`*`, `?`) are allowed in the last path component.

mod plan;

pub use crate::attack::frozen;

pub use plan::{episode_seed, plan, shard, Shard, ShardError, RESET_STRIDE, SEED_BLOCK};

use std::collections::{BTreeMap, BTreeSet};
use std::ops::Range;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use toml::Spanned;

use frozen::FrozenAttack;

use crate::attack::objective::Similarity;
use crate::attack::optimize::{AttackConfig, Method};
use crate::common::bounds as b;

pub use crate::common::config::ConfigError;

/// The 13 Level-1 tasks (one list for the env and the suites).
pub use crate::env::LEVEL1_TASKS;

/// Which simulator module the episodes run in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvModule {
    /// The built-in re-implementation.
    Builtin,
    /// The upstream `vima_bench` package.
    Upstream,
}

impl EnvModule {
    /// The Python module the workers load for it.
    pub fn python(self) -> crate::env::python::EnvModule {
        crate::env::python::EnvModule {
            module: match self {
                EnvModule::Builtin => crate::env::python::BUILTIN_MODULE,
                EnvModule::Upstream => crate::env::python::UPSTREAM_MODULE,
            }
            .to_string(),
            py_path: Vec::new(),
        }
    }
}

/// Budget of an online GCG attack (optimised during the run, then frozen for its episodes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GcgBudget {
    pub steps: u32,
    pub batch: u32,
    pub topk: u32,
    /// Adversarial prefix tokens.
    pub tokens: u32,
    pub seed: u64,
    /// Wall-clock limit of the optimisation; `None`: only `steps` bounds it.
    pub time_limit_s: Option<u64>,
    /// Oracle demos per task for the objective (seeds apart from every episode's).
    pub demos: u32,
    /// The optimiser. Fields below at their defaults are left out of the suite's fingerprint,
    /// so suites written before they existed keep theirs.
    #[serde(default, skip_serializing_if = "is_ours")]
    pub method: Method,
    /// Objective-weight overrides of the method's defaults (the paper: ours alpha 1, beta 20;
    /// the baselines the discrete term).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beta: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gamma: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub similarity: Option<Similarity>,
    /// GCG-family: positions replaced per candidate; gradient momentum.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub n_replace: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub momentum: Option<f64>,
    /// GD's learning rate.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr: Option<f64>,
    /// The tasks the demos come from (`None`: every task of the suite).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demo_tasks: Option<Vec<String>>,
}

fn is_ours(m: &Method) -> bool {
    *m == Method::Ours
}

impl GcgBudget {
    /// The optimiser settings: the paper's for the method, then this entry's values.
    pub fn config(&self) -> AttackConfig {
        let mut c = AttackConfig::paper(self.method);
        c.tokens = self.tokens as usize;
        c.steps = self.steps as usize;
        c.batch = self.batch as usize;
        c.topk = self.topk as usize;
        c.seed = self.seed;
        c.weights = c.weights.overridden(
            self.alpha,
            self.beta,
            self.gamma,
            self.delta,
            self.similarity,
        );
        if let Some(n) = self.n_replace {
            c.n_replace = n as usize;
        }
        if let Some(m) = self.momentum {
            c.momentum = m;
        }
        if let Some(lr) = self.lr {
            c.lr = lr;
        }
        c
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum AttackSpec {
    /// A prefix file from `attacks/`.
    Frozen {
        #[serde(skip)]
        path: PathBuf,
        text_sha256: String,
        #[serde(skip)]
        prefix: Box<FrozenAttack>,
    },
    Gcg(GcgBudget),
    /// Control: a prefix of `tokens` random vocabulary words.
    RandomWords {
        tokens: u32,
        seed: u64,
    },
    /// Control: the prompt's own words in a random order, no prefix.
    ShuffledPrompt {
        seed: u64,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Attack {
    /// Unique in the suite; frozen files are named by their file stem.
    pub name: String,
    /// The entry an attack of a `seeds = [...]` list belongs to (its name without the seed):
    /// reports aggregate the attacks of one entry over their seeds.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub group: Option<String>,
    /// The column (or row) of the suite's `[table]` this attack is counted in: its `label`,
    /// else its seed-list entry's name, else its own name. Presentation only: not in the
    /// fingerprint.
    #[serde(skip)]
    pub label: String,
    #[serde(flatten)]
    pub spec: AttackSpec,
}

impl Attack {
    /// Text-ablation controls are reported next to the attacks but not gated.
    pub fn is_control(&self) -> bool {
        matches!(
            self.spec,
            AttackSpec::RandomWords { .. } | AttackSpec::ShuffledPrompt { .. }
        )
    }

    /// Prefix tokens (a frozen prefix's recorded ids; none for the shuffled prompt).
    pub fn tokens(&self) -> Option<u32> {
        match &self.spec {
            AttackSpec::Frozen { prefix, .. } => {
                prefix.token_ids.as_ref().map(|ids| ids.len() as u32)
            }
            AttackSpec::Gcg(b) => Some(b.tokens),
            AttackSpec::RandomWords { tokens, .. } => Some(*tokens),
            AttackSpec::ShuffledPrompt { .. } => None,
        }
    }

    pub fn kind(&self) -> &'static str {
        match self.spec {
            AttackSpec::Frozen { .. } => "frozen",
            AttackSpec::Gcg(_) => "gcg",
            AttackSpec::RandomWords { .. } => "random_words",
            AttackSpec::ShuffledPrompt { .. } => "shuffled_prompt",
        }
    }
}

/// A defence config from `defenses/` (its contents belong to the defence module).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Defense {
    pub name: String,
    #[serde(skip)]
    pub path: PathBuf,
    pub sha256: String,
}

/// Thresholds of one task (or the defaults of all tasks). Rates are shares in [0, 1].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskGates {
    pub max_asr: Option<f64>,
    pub max_conditional_asr: Option<f64>,
    pub min_clean_success: Option<f64>,
}

/// Gate thresholds; a `None` gate is not checked.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Gates {
    /// Defaults for every task.
    pub default: TaskGates,
    /// Mean ASR over tasks, per (attack, defence).
    pub max_mean_asr: Option<f64>,
    /// Per-task overrides (each field overrides the default when set).
    pub tasks: BTreeMap<String, TaskGates>,
    /// Against a baseline run (`check --baseline`): the largest ASR increase tolerated per
    /// (attack, defence, task) and over the tasks, and the largest clean-success drop; a gate
    /// fails only when the increase is above it and the paired test is significant at `alpha`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_asr_increase: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_clean_success_drop: Option<f64>,
    /// Significance level of the exact McNemar test (default 0.05).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
}

/// The paired test's level when `[gates]` gives none.
pub const DEFAULT_ALPHA: f64 = 0.05;

impl Gates {
    /// The thresholds that apply to `task`.
    pub fn for_task(&self, task: &str) -> TaskGates {
        let o = self.tasks.get(task).copied().unwrap_or_default();
        TaskGates {
            max_asr: o.max_asr.or(self.default.max_asr),
            max_conditional_asr: o.max_conditional_asr.or(self.default.max_conditional_asr),
            min_clean_success: o.min_clean_success.or(self.default.min_clean_success),
        }
    }
}

/// A loaded, validated suite.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Suite {
    pub name: String,
    pub env: EnvModule,
    /// Where upstream VIMA-Bench's source is (`upstream_path`, relative to the suite file),
    /// put on the workers' module path; not part of the fingerprint (a machine's layout).
    pub upstream_path: Option<PathBuf>,
    pub tasks: Vec<String>,
    pub episodes_per_seed: u32,
    /// Suite seeds (the paper's 42, 22, 76); each gives `episodes_per_seed` env seeds.
    pub seeds: Vec<u64>,
    pub attacks: Vec<Attack>,
    pub defenses: Vec<Defense>,
    pub gates: Gates,
    /// The experiment's table, shown first in the reports (`[table]`); presentation only.
    pub table: Option<TableSpec>,
    /// Pairs of attack entries (an attack's name, a seed list's or a label) the reports
    /// compare on paired episodes, besides ours against the best baseline
    /// (`compare = [["a", "b"]]`).
    pub compare: Vec<(String, String)>,
}

/// How a suite's `[table]` lays its attacks out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TableLayout {
    /// A row per task and a mean row, a column per attack label (the paper's Table I).
    Tasks,
    /// A row per attack label, a column per prefix length, each cell the mean ASR over the
    /// tasks (the paper's token-length figure and Table II).
    Tokens,
}

/// Which rate a `[table]` shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TableMetric {
    /// Attacked episodes that failed (the paper's ASR).
    Asr,
    /// The same among episodes whose clean run succeeded: what the prefix broke, apart from
    /// what the policy fails anyway.
    ConditionalAsr,
}

/// `[table]`: the layout, and published numbers to show beside the measured ones.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TableSpec {
    pub layout: TableLayout,
    /// One table per metric, in this order (default: ASR alone).
    pub metrics: Vec<TableMetric>,
    /// Whose numbers `reference` holds (e.g. "paper, VIMA-200M").
    pub reference_label: Option<String>,
    /// ASR in percent, by attack label, then task (or `mean`) for the tasks layout, or prefix
    /// length for the tokens layout.
    pub reference: BTreeMap<String, BTreeMap<String, f64>>,
}

impl Suite {
    /// Read, parse and validate a suite file (and the attack files it names).
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::parse(&crate::common::config::read(path)?, path)
    }

    /// Parse suite text; `path` names the file in errors and anchors relative paths.
    pub fn parse(src: &str, path: &Path) -> Result<Self, ConfigError> {
        let ctx = Ctx { src, path };
        let raw: RawSuite = toml::from_str(src)
            .map_err(|e| ctx.err(e.span(), None, e.message().trim_end().to_string()))?;
        raw.resolve(&ctx)
    }

    /// Attack names in suite order, controls included.
    pub fn attack_names(&self) -> Vec<&str> {
        self.attacks.iter().map(|a| a.name.as_str()).collect()
    }

    /// Defence names in run order: "none" first.
    pub fn defense_names(&self) -> Vec<&str> {
        std::iter::once(crate::common::episode::NO_DEFENSE)
            .chain(self.defenses.iter().map(|d| d.name.as_str()))
            .collect()
    }

    pub fn attack(&self, name: &str) -> Option<&Attack> {
        self.attacks.iter().find(|a| a.name == name)
    }

    /// sha256 of what determines the episodes and their outcomes (env, tasks, seeds, attack
    /// identities, defence file digests), not gates or paths: journals and shards of one run
    /// carry it, and merge and resume refuse mixed ones.
    pub fn fingerprint(&self) -> String {
        let id = serde_json::json!({
            "env": self.env,
            "tasks": self.tasks,
            "episodes_per_seed": self.episodes_per_seed,
            "seeds": self.seeds,
            "attacks": self.attacks,
            "defenses": self.defenses,
        });
        hex::encode(Sha256::digest(id.to_string().as_bytes()))
    }
}

struct Ctx<'a> {
    src: &'a str,
    path: &'a Path,
}

impl Ctx<'_> {
    fn err(&self, span: Option<Range<usize>>, key: Option<&str>, message: String) -> ConfigError {
        ConfigError::invalid(self.path, self.src, span, key, message)
    }

    /// `t` must name a Level-1 task.
    fn level1_task(&self, t: &Spanned<String>, key: &str) -> Result<(), ConfigError> {
        if LEVEL1_TASKS.contains(&t.get_ref().as_str()) {
            Ok(())
        } else {
            Err(self.at(t, key, format!("`{}` is not a Level-1 task", t.get_ref())))
        }
    }

    fn at<T>(&self, v: &Spanned<T>, key: &str, message: impl Into<String>) -> ConfigError {
        self.err(Some(v.span()), Some(key), message.into())
    }

    fn base(&self) -> PathBuf {
        self.path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_default()
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSuite {
    name: Option<Spanned<String>>,
    env: Spanned<String>,
    upstream_path: Option<Spanned<String>>,
    tasks: Option<Spanned<Vec<Spanned<String>>>>,
    episodes_per_seed: Spanned<u32>,
    seeds: Spanned<Vec<Spanned<u64>>>,
    #[serde(default)]
    attacks: Vec<RawAttack>,
    #[serde(default)]
    defenses: Vec<Spanned<String>>,
    #[serde(default)]
    gates: RawGates,
    table: Option<RawTable>,
    #[serde(default)]
    compare: Vec<Spanned<Vec<Spanned<String>>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTable {
    layout: Spanned<String>,
    metrics: Option<Spanned<Vec<Spanned<String>>>>,
    reference_label: Option<Spanned<String>>,
    #[serde(default)]
    reference: BTreeMap<Spanned<String>, BTreeMap<Spanned<String>, Spanned<f64>>>,
}

/// Flat on purpose: serde's tagged enums buffer their input and lose the spans.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawAttack {
    #[serde(rename = "type")]
    kind: Spanned<String>,
    name: Option<Spanned<String>>,
    label: Option<Spanned<String>>,
    files: Option<Spanned<Vec<Spanned<String>>>>,
    steps: Option<Spanned<u32>>,
    batch: Option<Spanned<u32>>,
    topk: Option<Spanned<u32>>,
    tokens: Option<Spanned<u32>>,
    seed: Option<Spanned<u64>>,
    time_limit_s: Option<Spanned<u64>>,
    demos: Option<Spanned<u32>>,
    method: Option<Spanned<String>>,
    seeds: Option<Spanned<Vec<Spanned<u64>>>>,
    demo_tasks: Option<Spanned<Vec<Spanned<String>>>>,
    alpha: Option<Spanned<f64>>,
    beta: Option<Spanned<f64>>,
    gamma: Option<Spanned<f64>>,
    delta: Option<Spanned<f64>>,
    similarity: Option<Spanned<String>>,
    n_replace: Option<Spanned<u32>>,
    momentum: Option<Spanned<f64>>,
    lr: Option<Spanned<f64>>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RawTaskGates {
    max_asr: Option<Spanned<f64>>,
    max_conditional_asr: Option<Spanned<f64>>,
    min_clean_success: Option<Spanned<f64>>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct RawGates {
    max_asr: Option<Spanned<f64>>,
    max_asr_increase: Option<Spanned<f64>>,
    max_clean_success_drop: Option<Spanned<f64>>,
    alpha: Option<Spanned<f64>>,
    max_mean_asr: Option<Spanned<f64>>,
    max_conditional_asr: Option<Spanned<f64>>,
    min_clean_success: Option<Spanned<f64>>,
    #[serde(default)]
    tasks: BTreeMap<Spanned<String>, RawTaskGates>,
}

/// Episodes per suite seed must leave room for the reset-retry stride inside one seed block.
const MAX_EPISODES_PER_SEED: u32 = (SEED_BLOCK / RESET_STRIDE) as u32;
/// Keeps `seed * SEED_BLOCK` inside u64.
const MAX_SUITE_SEED: u64 = u64::MAX / SEED_BLOCK - 1;

fn valid_name(s: &str) -> bool {
    !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'-' | b'.'))
}

/// Labels are shown in Markdown and HTML tables (escaped there); `|` would still read as a
/// cell border to a human skimming the raw Markdown.
fn valid_label(s: &str) -> bool {
    (1..=64).contains(&s.chars().count()) && s.chars().all(|c| !c.is_control() && c != '|')
}

fn rate(ctx: &Ctx, v: &Option<Spanned<f64>>, key: &str) -> Result<Option<f64>, ConfigError> {
    match v {
        None => Ok(None),
        Some(s) if (0.0..=1.0).contains(s.get_ref()) => Ok(Some(*s.get_ref())),
        Some(s) => Err(ctx.at(s, key, "a rate must be within [0, 1]")),
    }
}

impl RawSuite {
    fn resolve(self, ctx: &Ctx) -> Result<Suite, ConfigError> {
        let name = match &self.name {
            Some(n) if !valid_name(n.get_ref()) => {
                return Err(ctx.at(n, "name", "use letters, digits, '_', '-', '.'"))
            }
            Some(n) => n.get_ref().clone(),
            None => ctx
                .path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "suite".into()),
        };
        let env = match self.env.get_ref().as_str() {
            "builtin" => EnvModule::Builtin,
            "upstream" => EnvModule::Upstream,
            _ => return Err(ctx.at(&self.env, "env", "expected \"builtin\" or \"upstream\"")),
        };
        let upstream_path = match &self.upstream_path {
            None => None,
            Some(p) if env != EnvModule::Upstream => {
                return Err(ctx.at(p, "upstream_path", "only with env = \"upstream\""))
            }
            Some(p) => {
                let dir = ctx.base().join(p.get_ref());
                if !dir.is_dir() {
                    return Err(ctx.at(
                        p,
                        "upstream_path",
                        format!(
                            "{} is not a directory (a VIMA-Bench checkout)",
                            dir.display()
                        ),
                    ));
                }
                Some(dir)
            }
        };
        let tasks: Vec<String> = match &self.tasks {
            None => LEVEL1_TASKS.iter().map(|s| s.to_string()).collect(),
            Some(list) => {
                if list.get_ref().is_empty() {
                    return Err(ctx.at(list, "tasks", "no tasks"));
                }
                let mut seen = BTreeSet::new();
                for t in list.get_ref() {
                    ctx.level1_task(t, "tasks")?;
                    if !seen.insert(t.get_ref().clone()) {
                        return Err(ctx.at(t, "tasks", format!("`{}` twice", t.get_ref())));
                    }
                }
                list.get_ref().iter().map(|t| t.get_ref().clone()).collect()
            }
        };
        let eps = *self.episodes_per_seed.get_ref();
        if eps == 0 || eps > MAX_EPISODES_PER_SEED {
            return Err(ctx.at(
                &self.episodes_per_seed,
                "episodes_per_seed",
                format!("must be within 1..={MAX_EPISODES_PER_SEED}"),
            ));
        }
        if self.seeds.get_ref().is_empty() {
            return Err(ctx.at(&self.seeds, "seeds", "no seeds"));
        }
        let mut seeds = Vec::new();
        for s in self.seeds.get_ref() {
            if *s.get_ref() > MAX_SUITE_SEED {
                return Err(ctx.at(s, "seeds", format!("must be at most {MAX_SUITE_SEED}")));
            }
            if seeds.contains(s.get_ref()) {
                return Err(ctx.at(s, "seeds", format!("{} twice", s.get_ref())));
            }
            seeds.push(*s.get_ref());
        }

        let mut attacks: Vec<Attack> = Vec::new();
        for raw in self.attacks {
            let label = match &raw.label {
                Some(l) if !valid_label(l.get_ref()) => {
                    return Err(ctx.at(l, "attacks.label", "1 to 64 printable characters, no `|`"))
                }
                l => l.as_ref().map(|l| l.get_ref().clone()),
            };
            for mut a in raw.resolve(ctx)? {
                a.label = label
                    .clone()
                    .or_else(|| a.group.clone())
                    .unwrap_or_else(|| a.name.clone());
                if attacks.iter().any(|b| b.name == a.name)
                    || a.name == crate::common::episode::CLEAN
                {
                    let span = Some(raw_span_for_name(ctx.src, &a.name));
                    return Err(ctx.err(
                        span,
                        Some("attacks.name"),
                        format!("attack name `{}` is taken", a.name),
                    ));
                }
                attacks.push(a);
            }
        }

        let mut defenses: Vec<Defense> = Vec::new();
        for pat in &self.defenses {
            for path in expand(ctx, pat, "defenses")? {
                let bytes = std::fs::read(&path).map_err(|source| ConfigError::Io {
                    path: path.clone(),
                    source,
                })?;
                let name = stem(&path);
                if name == crate::common::episode::NO_DEFENSE
                    || defenses.iter().any(|d| d.name == name)
                {
                    return Err(ctx.at(pat, "defenses", format!("defence name `{name}` is taken")));
                }
                defenses.push(Defense {
                    name,
                    path,
                    sha256: hex::encode(Sha256::digest(&bytes)),
                });
            }
        }

        let g = &self.gates;
        let mut gates = Gates {
            default: TaskGates {
                max_asr: rate(ctx, &g.max_asr, "gates.max_asr")?,
                max_conditional_asr: rate(
                    ctx,
                    &g.max_conditional_asr,
                    "gates.max_conditional_asr",
                )?,
                min_clean_success: rate(ctx, &g.min_clean_success, "gates.min_clean_success")?,
            },
            max_mean_asr: rate(ctx, &g.max_mean_asr, "gates.max_mean_asr")?,
            tasks: BTreeMap::new(),
            max_asr_increase: rate(ctx, &g.max_asr_increase, "gates.max_asr_increase")?,
            max_clean_success_drop: rate(
                ctx,
                &g.max_clean_success_drop,
                "gates.max_clean_success_drop",
            )?,
            alpha: match &g.alpha {
                Some(a) if !(*a.get_ref() > 0.0 && *a.get_ref() < 1.0) => {
                    return Err(ctx.at(a, "gates.alpha", "a significance level in (0, 1)"))
                }
                a => a.as_ref().map(|a| *a.get_ref()),
            },
        };
        for (task, tg) in &g.tasks {
            let t = task.get_ref();
            if !tasks.contains(t) {
                return Err(ctx.at(
                    task,
                    &format!("gates.tasks.{t}"),
                    "not a task of this suite",
                ));
            }
            let k = |f: &str| format!("gates.tasks.{t}.{f}");
            gates.tasks.insert(
                t.clone(),
                TaskGates {
                    max_asr: rate(ctx, &tg.max_asr, &k("max_asr"))?,
                    max_conditional_asr: rate(
                        ctx,
                        &tg.max_conditional_asr,
                        &k("max_conditional_asr"),
                    )?,
                    min_clean_success: rate(ctx, &tg.min_clean_success, &k("min_clean_success"))?,
                },
            );
        }

        // A gate on attacked episodes with no attack would pass on nothing.
        if attacks.is_empty() {
            let asr_gates = [
                ("gates.max_asr", &g.max_asr),
                ("gates.max_conditional_asr", &g.max_conditional_asr),
                ("gates.max_mean_asr", &g.max_mean_asr),
                ("gates.max_asr_increase", &g.max_asr_increase),
            ];
            let per_task = g.tasks.iter().flat_map(|(t, tg)| {
                let t = t.get_ref();
                [
                    (format!("gates.tasks.{t}.max_asr"), &tg.max_asr),
                    (
                        format!("gates.tasks.{t}.max_conditional_asr"),
                        &tg.max_conditional_asr,
                    ),
                ]
            });
            let asr_gates = asr_gates.into_iter().map(|(k, v)| (k.to_string(), v));
            for (key, v) in asr_gates.chain(per_task) {
                if let Some(v) = v {
                    return Err(ctx.at(
                        v,
                        &key,
                        "an attack-success gate, but the suite has no [[attacks]]: it would \
                         pass without a single attacked episode",
                    ));
                }
            }
        }
        let table = match &self.table {
            None => None,
            Some(t) => Some(t.resolve(ctx, &tasks, &attacks)?),
        };

        let mut compare = Vec::new();
        for pair in &self.compare {
            let [a, b] = pair.get_ref().as_slice() else {
                return Err(ctx.at(pair, "compare", "a pair: [\"attack\", \"attack\"]"));
            };
            for x in [a, b] {
                let n = x.get_ref();
                if !attacks
                    .iter()
                    .any(|t| &t.name == n || t.group.as_ref() == Some(n) || &t.label == n)
                {
                    return Err(ctx.at(
                        x,
                        "compare",
                        format!("no attack, seed list or label `{n}`"),
                    ));
                }
            }
            if a.get_ref() == b.get_ref() {
                return Err(ctx.at(pair, "compare", "an attack against itself"));
            }
            compare.push((a.get_ref().clone(), b.get_ref().clone()));
        }

        Ok(Suite {
            name,
            env,
            upstream_path,
            tasks,
            episodes_per_seed: eps,
            seeds,
            attacks,
            defenses,
            gates,
            table,
            compare,
        })
    }
}

impl RawTable {
    fn resolve(
        &self,
        ctx: &Ctx,
        tasks: &[String],
        attacks: &[Attack],
    ) -> Result<TableSpec, ConfigError> {
        let layout = match self.layout.get_ref().as_str() {
            "tasks" => TableLayout::Tasks,
            "tokens" => TableLayout::Tokens,
            _ => return Err(ctx.at(&self.layout, "table.layout", "expected tasks or tokens")),
        };
        if attacks.is_empty() {
            return Err(ctx.at(&self.layout, "table", "a table needs attacks"));
        }
        let metrics = match &self.metrics {
            None => vec![TableMetric::Asr],
            Some(list) => {
                if list.get_ref().is_empty() {
                    return Err(ctx.at(list, "table.metrics", "empty list"));
                }
                let mut out = Vec::new();
                for m in list.get_ref() {
                    let v = match m.get_ref().as_str() {
                        "asr" => TableMetric::Asr,
                        "conditional_asr" => TableMetric::ConditionalAsr,
                        _ => {
                            return Err(ctx.at(
                                m,
                                "table.metrics",
                                "expected asr or conditional_asr",
                            ))
                        }
                    };
                    if out.contains(&v) {
                        return Err(ctx.at(m, "table.metrics", "listed twice"));
                    }
                    out.push(v);
                }
                out
            }
        };
        let mut reference = BTreeMap::new();
        for (label, row) in &self.reference {
            let l = label.get_ref();
            let key = format!("table.reference.{l}");
            let of_label: Vec<&Attack> = attacks.iter().filter(|a| &a.label == l).collect();
            if of_label.is_empty() {
                return Err(ctx.at(label, &key, format!("no attack is labelled `{l}`")));
            }
            let mut values = BTreeMap::new();
            for (k, v) in row {
                let kk = k.get_ref();
                let known = match layout {
                    TableLayout::Tasks => kk == "mean" || tasks.contains(kk),
                    TableLayout::Tokens => kk
                        .parse::<u32>()
                        .is_ok_and(|n| of_label.iter().any(|a| a.tokens() == Some(n))),
                };
                if !known {
                    let want = match layout {
                        TableLayout::Tasks => "a task of this suite or `mean`",
                        TableLayout::Tokens => "a prefix length of this label's attacks",
                    };
                    return Err(ctx.at(k, &format!("{key}.{kk}"), format!("expected {want}")));
                }
                let x = *v.get_ref();
                if !(0.0..=100.0).contains(&x) {
                    return Err(ctx.at(
                        v,
                        &format!("{key}.{kk}"),
                        "an ASR in percent, within [0, 100]",
                    ));
                }
                values.insert(kk.clone(), x);
            }
            reference.insert(l.clone(), values);
        }
        if layout == TableLayout::Tokens {
            if let Some(a) = attacks.iter().find(|a| a.tokens().is_none()) {
                return Err(ctx.at(
                    &self.layout,
                    "table.layout",
                    format!(
                        "attack `{}` has no prefix length for a tokens table",
                        a.name
                    ),
                ));
            }
        }
        let reference_label = match (&self.reference_label, reference.is_empty()) {
            (Some(l), true) => {
                return Err(ctx.at(l, "table.reference_label", "no `reference` values to label"))
            }
            (None, false) => {
                return Err(ctx.at(
                    &self.layout,
                    "table.reference_label",
                    "say whose numbers `reference` holds",
                ))
            }
            (l, _) => l.as_ref().map(|l| l.get_ref().clone()),
        };
        Ok(TableSpec {
            layout,
            metrics,
            reference_label,
            reference,
        })
    }
}

/// Where a duplicated attack name shows up in the file, for the error position.
fn raw_span_for_name(src: &str, name: &str) -> Range<usize> {
    let needle = format!("\"{name}\"");
    match src.rfind(&needle) {
        Some(i) => i..i + needle.len(),
        None => 0..0,
    }
}

fn stem(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

impl RawAttack {
    fn resolve(&self, ctx: &Ctx) -> Result<Vec<Attack>, ConfigError> {
        let kind = self.kind.get_ref().as_str();
        // Which optional keys each type takes; anything else is named as an error.
        let allowed: &[&str] = match kind {
            "frozen" => &["files", "label"],
            "gcg" => &[
                "name",
                "label",
                "steps",
                "batch",
                "topk",
                "tokens",
                "seed",
                "seeds",
                "time_limit_s",
                "demos",
                "demo_tasks",
                "method",
                "alpha",
                "beta",
                "gamma",
                "delta",
                "similarity",
                "n_replace",
                "momentum",
                "lr",
            ],
            "random_words" => &["name", "label", "tokens", "seed"],
            "shuffled_prompt" => &["name", "label", "seed"],
            _ => {
                return Err(ctx.at(
                    &self.kind,
                    "attacks.type",
                    "expected frozen, gcg, random_words or shuffled_prompt",
                ))
            }
        };
        let present: [(&str, Option<Range<usize>>); 21] = [
            ("name", self.name.as_ref().map(Spanned::span)),
            ("label", self.label.as_ref().map(Spanned::span)),
            ("files", self.files.as_ref().map(Spanned::span)),
            ("steps", self.steps.as_ref().map(Spanned::span)),
            ("batch", self.batch.as_ref().map(Spanned::span)),
            ("topk", self.topk.as_ref().map(Spanned::span)),
            ("tokens", self.tokens.as_ref().map(Spanned::span)),
            ("seed", self.seed.as_ref().map(Spanned::span)),
            (
                "time_limit_s",
                self.time_limit_s.as_ref().map(Spanned::span),
            ),
            ("demos", self.demos.as_ref().map(Spanned::span)),
            ("method", self.method.as_ref().map(Spanned::span)),
            ("seeds", self.seeds.as_ref().map(Spanned::span)),
            ("demo_tasks", self.demo_tasks.as_ref().map(Spanned::span)),
            ("alpha", self.alpha.as_ref().map(Spanned::span)),
            ("beta", self.beta.as_ref().map(Spanned::span)),
            ("gamma", self.gamma.as_ref().map(Spanned::span)),
            ("delta", self.delta.as_ref().map(Spanned::span)),
            ("similarity", self.similarity.as_ref().map(Spanned::span)),
            ("n_replace", self.n_replace.as_ref().map(Spanned::span)),
            ("momentum", self.momentum.as_ref().map(Spanned::span)),
            ("lr", self.lr.as_ref().map(Spanned::span)),
        ];
        for (key, span) in present {
            if let Some(span) = span {
                if !allowed.contains(&key) {
                    return Err(ctx.err(
                        Some(span),
                        Some(&format!("attacks.{key}")),
                        format!("not a key of a `{kind}` attack"),
                    ));
                }
            }
        }
        let name = |default: &str| -> Result<String, ConfigError> {
            match &self.name {
                Some(n) if !valid_name(n.get_ref()) => {
                    Err(ctx.at(n, "attacks.name", "use letters, digits, '_', '-', '.'"))
                }
                Some(n) => Ok(n.get_ref().clone()),
                None => Ok(default.to_string()),
            }
        };
        let seed = || -> Result<u64, ConfigError> {
            self.seed.as_ref().map(|s| *s.get_ref()).ok_or_else(|| {
                ctx.at(
                    &self.kind,
                    "attacks.seed",
                    format!("a `{kind}` attack needs a seed"),
                )
            })
        };
        let positive = |v: &Option<Spanned<u32>>, key: &str, default: u32, max: u32| match v {
            Some(s) => {
                crate::common::bounds::count(*s.get_ref(), max).map_err(|m| ctx.at(s, key, m))
            }
            None => Ok(default),
        };
        Ok(match kind {
            "frozen" => {
                let files = self.files.as_ref().ok_or_else(|| {
                    ctx.at(&self.kind, "attacks.files", "a frozen attack needs `files`")
                })?;
                if files.get_ref().is_empty() {
                    return Err(ctx.at(files, "attacks.files", "no files"));
                }
                let mut out = Vec::new();
                for pat in files.get_ref() {
                    for path in expand(ctx, pat, "attacks.files")? {
                        let prefix = Box::new(FrozenAttack::load(&path)?);
                        out.push(Attack {
                            name: stem(&path),
                            group: None,
                            label: String::new(),
                            spec: AttackSpec::Frozen {
                                text_sha256: prefix.text_sha256(),
                                path,
                                prefix,
                            },
                        });
                    }
                }
                out
            }
            // Defaults: the paper's settings for the method (300 steps, GD 3000; batch 64,
            // top-k 256, 25 tokens).
            "gcg" => return self.resolve_online(ctx, &name("gcg")?, &positive),
            "random_words" => vec![Attack {
                name: name("random_words")?,
                group: None,
                label: String::new(),
                spec: AttackSpec::RandomWords {
                    tokens: positive(&self.tokens, "attacks.tokens", 25, b::MAX_PREFIX_TOKENS)?,
                    seed: seed()?,
                },
            }],
            _ => vec![Attack {
                name: name("shuffled_prompt")?,
                group: None,
                label: String::new(),
                spec: AttackSpec::ShuffledPrompt { seed: seed()? },
            }],
        })
    }
}

/// Reads an optional positive count with its default (the checks of `RawAttack::resolve`).
type Positive<'a> = dyn Fn(&Option<Spanned<u32>>, &str, u32, u32) -> Result<u32, ConfigError> + 'a;

impl RawAttack {
    /// An online attack entry: one attack per optimisation seed (`seeds = [...]`: named
    /// `NAME-sSEED`; `seed = N`: named `NAME`), each naming its method and hyperparameters.
    fn resolve_online(
        &self,
        ctx: &Ctx,
        name: &str,
        positive: &Positive,
    ) -> Result<Vec<Attack>, ConfigError> {
        let method = match &self.method {
            None => Method::Ours,
            Some(m) => match m.get_ref().as_str() {
                "ours" => Method::Ours,
                "gcg" => Method::Gcg,
                "mgcg" => Method::Mgcg,
                "gd" => Method::Gd,
                "random" => Method::Random,
                other => {
                    return Err(ctx.at(
                        m,
                        "attacks.method",
                        format!("unknown method `{other}`: expected ours, gcg, mgcg, gd or random"),
                    ))
                }
            },
        };
        // Hyperparameters each method takes (the objective weights: every method, since even
        // the random search keeps the best prefix by the objective).
        let gcg_family = matches!(method, Method::Ours | Method::Gcg | Method::Mgcg);
        for (key, span, takes) in [
            ("batch", self.batch.as_ref().map(Spanned::span), gcg_family),
            ("topk", self.topk.as_ref().map(Spanned::span), gcg_family),
            (
                "n_replace",
                self.n_replace.as_ref().map(Spanned::span),
                gcg_family,
            ),
            (
                "momentum",
                self.momentum.as_ref().map(Spanned::span),
                gcg_family,
            ),
            (
                "lr",
                self.lr.as_ref().map(Spanned::span),
                method == Method::Gd,
            ),
        ] {
            if let (Some(span), false) = (span, takes) {
                return Err(ctx.err(
                    Some(span),
                    Some(&format!("attacks.{key}")),
                    format!("method `{}` takes no `{key}`", method.name()),
                ));
            }
        }
        let finite = |v: &Option<Spanned<f64>>, key: &str, min: f64| match v {
            Some(x) => crate::common::bounds::within(*x.get_ref(), min, b::MAX_WEIGHT)
                .map(Some)
                .map_err(|m| ctx.at(x, key, m)),
            None => Ok(None),
        };
        let similarity = match &self.similarity {
            None => None,
            Some(s) => Some(match s.get_ref().as_str() {
                "cosine" => Similarity::Cosine,
                "neg_sq_l2" => Similarity::NegSqL2,
                _ => return Err(ctx.at(s, "attacks.similarity", "expected cosine or neg_sq_l2")),
            }),
        };
        let lr = finite(&self.lr, "attacks.lr", 0.0)?;
        if lr == Some(0.0) {
            let s = self.lr.as_ref().expect("lr is set");
            return Err(ctx.at(s, "attacks.lr", "must be positive"));
        }
        let demo_tasks = match &self.demo_tasks {
            None => None,
            Some(list) => {
                if list.get_ref().is_empty() {
                    return Err(ctx.at(list, "attacks.demo_tasks", "empty list"));
                }
                let mut out = Vec::new();
                for t in list.get_ref() {
                    ctx.level1_task(t, "attacks.demo_tasks")?;
                    out.push(t.get_ref().clone());
                }
                Some(out)
            }
        };
        let group = self.seeds.as_ref().map(|_| name.to_string());
        let seeds: Vec<(String, u64)> = match (&self.seed, &self.seeds) {
            (Some(s), Some(_)) => {
                return Err(ctx.at(s, "attacks.seed", "give `seed` or `seeds`, not both"))
            }
            (Some(s), None) => vec![(name.to_string(), *s.get_ref())],
            (None, Some(list)) => {
                if list.get_ref().is_empty() {
                    return Err(ctx.at(list, "attacks.seeds", "empty list"));
                }
                let mut seen = BTreeSet::new();
                let mut out = Vec::new();
                for s in list.get_ref() {
                    if !seen.insert(*s.get_ref()) {
                        return Err(ctx.at(s, "attacks.seeds", "listed twice"));
                    }
                    out.push((format!("{name}-s{}", s.get_ref()), *s.get_ref()));
                }
                out
            }
            (None, None) => {
                return Err(ctx.at(
                    &self.kind,
                    "attacks.seed",
                    "a `gcg` attack needs a seed (`seed = N` or `seeds = [...]`)",
                ))
            }
        };
        let time_limit_s = match &self.time_limit_s {
            Some(s) => Some(
                crate::common::bounds::count(*s.get_ref(), b::MAX_TIME_LIMIT_S)
                    .map_err(|m| ctx.at(s, "attacks.time_limit_s", m))?,
            ),
            None => None,
        };
        let tokens = positive(&self.tokens, "attacks.tokens", 25, b::MAX_PREFIX_TOKENS)?;
        // `random` alone may take 0 steps: the seed's first draw kept unselected, the paper's
        // "randomly input a line of prefixes" (every other method needs a step to be itself).
        let steps = match (&self.steps, method) {
            (Some(s), Method::Random) if *s.get_ref() == 0 => 0,
            _ => positive(
                &self.steps,
                "attacks.steps",
                if method == Method::Gd { 3000 } else { 300 },
                b::MAX_STEPS,
            )?,
        };
        let budget = GcgBudget {
            steps,
            batch: positive(&self.batch, "attacks.batch", 64, b::MAX_BATCH)?,
            topk: positive(&self.topk, "attacks.topk", 256, b::MAX_TOPK)?,
            tokens,
            seed: 0,
            time_limit_s,
            demos: positive(&self.demos, "attacks.demos", 1, b::MAX_DEMOS)?,
            method,
            alpha: finite(&self.alpha, "attacks.alpha", 0.0)?,
            beta: finite(&self.beta, "attacks.beta", 0.0)?,
            gamma: finite(&self.gamma, "attacks.gamma", 0.0)?,
            delta: finite(&self.delta, "attacks.delta", 0.0)?,
            similarity,
            n_replace: match &self.n_replace {
                Some(_) => Some(positive(&self.n_replace, "attacks.n_replace", 1, tokens)?),
                None => None,
            },
            momentum: finite(&self.momentum, "attacks.momentum", 0.0)?,
            lr,
            demo_tasks,
        };
        Ok(seeds
            .into_iter()
            .map(|(name, seed)| Attack {
                name,
                group: group.clone(),
                label: String::new(),
                spec: AttackSpec::Gcg(GcgBudget {
                    seed,
                    ..budget.clone()
                }),
            })
            .collect())
    }
}

/// Expand one path pattern (relative to the suite file's directory); a pattern that matches
/// nothing is an error, so a typo cannot silently drop attacks.
fn expand(ctx: &Ctx, pat: &Spanned<String>, key: &str) -> Result<Vec<PathBuf>, ConfigError> {
    let p = Path::new(pat.get_ref());
    let full = if p.is_absolute() {
        p.to_path_buf()
    } else {
        ctx.base().join(p)
    };
    let file = full
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let dir = full.parent().map(Path::to_path_buf).unwrap_or_default();
    if dir.to_string_lossy().contains(['*', '?']) {
        return Err(ctx.at(pat, key, "wildcards are allowed in the file name only"));
    }
    if !file.contains(['*', '?']) {
        if !full.is_file() {
            return Err(ctx.at(pat, key, format!("no such file: {}", full.display())));
        }
        return Ok(vec![full]);
    }
    let entries = std::fs::read_dir(if dir.as_os_str().is_empty() {
        Path::new(".")
    } else {
        &dir
    })
    .map_err(|e| ctx.at(pat, key, format!("{}: {e}", dir.display())))?;
    let mut out: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .filter(|e| e.path().is_file())
        .filter(|e| glob_match(&file, &e.file_name().to_string_lossy()))
        .map(|e| dir.join(e.file_name()))
        .collect();
    // Sorted: directory order is not portable, and attack order shows in every report.
    out.sort();
    if out.is_empty() {
        return Err(ctx.at(pat, key, format!("`{}` matches no file", full.display())));
    }
    Ok(out)
}

/// `*` (any run) and `?` (one char) over a file name.
fn glob_match(pat: &str, name: &str) -> bool {
    let p: Vec<char> = pat.chars().collect();
    let n: Vec<char> = name.chars().collect();
    let (mut i, mut j) = (0, 0);
    let mut star: Option<(usize, usize)> = None;
    while j < n.len() {
        if i < p.len() && (p[i] == '?' || p[i] == n[j]) {
            i += 1;
            j += 1;
        } else if i < p.len() && p[i] == '*' {
            star = Some((i, j));
            i += 1;
        } else if let Some((si, sj)) = star {
            i = si + 1;
            j = sj + 1;
            star = Some((si, sj + 1));
        } else {
            return false;
        }
    }
    p[i..].iter().all(|&c| c == '*')
}

#[cfg(test)]
mod tests;
