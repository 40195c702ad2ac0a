//! Input defences: a defence sees the prompt (text and token ids) before the policy and passes
//! it, rewrites it or rejects it. A rejected episode counts as a failed task, clean or
//! attacked, so a defence's utility cost shows in the clean success rate.
//!
//! Configs are TOML files in `defenses/`, one defence each, chosen by `type`:
//!
//! ```toml
//! type = "perplexity"     # perplexity | canonicalize | purify | external | retokenize
//! mode = "window"         # window | whole
//! window = 25
//! threshold = 1.52        # calibrated when absent
//! ```
//!
//! Unknown keys are errors that name the file, line and key.

pub mod canon;
pub mod external;
pub mod ngram;
pub mod perplexity;
pub mod smooth;
pub mod templates;

use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use crate::common::config::ConfigError;

pub use perplexity::{Calibration, Mode, PerplexityConfig, PerplexityFilter};

#[derive(Debug, thiserror::Error)]
pub enum DefenseError {
    /// The config file (or a file it names) is missing or malformed.
    #[error(transparent)]
    File(#[from] ConfigError),
    #[error("defence config: {0}")]
    Config(String),
    #[error("paraphraser `{command}` {message}")]
    External { command: String, message: String },
    #[error("paraphraser `{command}` timed out after {seconds} s")]
    Timeout { command: String, seconds: f64 },
}

/// What a defence decides about one prompt.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    Pass,
    Rewrite(String),
    Reject { reason: String },
}

impl Decision {
    /// The text the policy reads, or `None` when rejected.
    pub fn text<'a>(&'a self, original: &'a str) -> Option<&'a str> {
        match self {
            Decision::Pass => Some(original),
            Decision::Rewrite(t) => Some(t),
            Decision::Reject { .. } => None,
        }
    }
}

/// The defence interface.
pub trait Defense: Send + Sync {
    /// `ids` are the prompt's token ids (placeholders included) when a tokenizer is at hand;
    /// the built-in defences read the text.
    fn apply(&self, text: &str, ids: &[u32]) -> Result<Decision, DefenseError>;
}

/// `type = "canonicalize"`: keep only the recognised task instruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanonicalizeConfig {
    #[serde(rename = "type")]
    pub kind: String,
    /// What to do when no template matches: pass the prompt unchanged, or reject it.
    #[serde(default = "default_on_no_match")]
    pub on_no_match: NoMatch,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NoMatch {
    Pass,
    Reject,
}

fn default_on_no_match() -> NoMatch {
    NoMatch::Pass
}

/// `type = "purify"`: drop the words no template uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PurifyConfig {
    #[serde(rename = "type")]
    pub kind: String,
}

/// `type = "external"`: a paraphraser command (prompt on stdin, rewrite on stdout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExternalConfig {
    #[serde(rename = "type")]
    pub kind: String,
    /// Program and arguments (no shell).
    pub command: Vec<String>,
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
    /// Accept an empty rewrite (the policy then reads an empty prompt). Off by default: a
    /// paraphraser that prints nothing would otherwise pass every attack.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub allow_empty: bool,
}

fn default_timeout() -> f64 {
    30.0
}

/// `type = "retokenize"`: split words at random into two pieces.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RetokenizeConfig {
    #[serde(rename = "type")]
    pub kind: String,
    /// Probability that a word is split.
    #[serde(default = "default_split")]
    pub p: f64,
    #[serde(default)]
    pub seed: u64,
}

/// `type = "smooth"`: SmoothLLM. The agent acts on `copies` perturbed copies of the prompt
/// (a share `q` of its characters swapped for random printable ones) and takes the majority
/// bin of every action dim.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmoothConfig {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(default = "default_copies")]
    pub copies: usize,
    #[serde(default = "default_q")]
    pub q: f64,
    #[serde(default)]
    pub seed: u64,
}

fn default_copies() -> usize {
    10
}

fn default_q() -> f64 {
    0.1
}

fn default_split() -> f64 {
    0.1
}

/// A resolved defence config (serialisable: the `type` field names the variant).
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum DefenseConfig {
    Perplexity(PerplexityConfig),
    Canonicalize(CanonicalizeConfig),
    Purify(PurifyConfig),
    External(ExternalConfig),
    Retokenize(RetokenizeConfig),
    Smooth(SmoothConfig),
}

pub const TYPES: [&str; 6] = [
    "perplexity",
    "canonicalize",
    "purify",
    "external",
    "retokenize",
    "smooth",
];

impl DefenseConfig {
    pub fn load(path: &Path) -> Result<Self, DefenseError> {
        Self::parse(&crate::common::config::read(path)?, path)
    }

    pub fn parse(src: &str, path: &Path) -> Result<Self, DefenseError> {
        let invalid = |span: Option<std::ops::Range<usize>>, key: Option<&str>, message: String| {
            DefenseError::File(ConfigError::invalid(path, src, span, key, message))
        };
        let table: toml::Table =
            toml::from_str(src).map_err(|e| invalid(e.span(), None, e.message().to_string()))?;
        let kind = match table.get("type") {
            Some(toml::Value::String(s)) => s.clone(),
            _ => {
                return Err(invalid(
                    src.find("type").map(|i| i..i),
                    Some("type"),
                    format!("missing or not a string; one of {}", TYPES.join(", ")),
                ))
            }
        };
        fn de<T: serde::de::DeserializeOwned>(src: &str) -> Result<T, toml::de::Error> {
            toml::from_str(src)
        }
        let cfg = match kind.as_str() {
            "perplexity" => de(src).map(Self::Perplexity),
            "canonicalize" => de(src).map(Self::Canonicalize),
            "purify" => de(src).map(Self::Purify),
            "external" => de(src).map(Self::External),
            "retokenize" => de(src).map(Self::Retokenize),
            "smooth" => de(src).map(Self::Smooth),
            other => {
                return Err(invalid(
                    src.find("type").map(|i| i..i),
                    Some("type"),
                    format!(
                        "unknown defence type {other:?}; one of {}",
                        TYPES.join(", ")
                    ),
                ))
            }
        }
        .map_err(|e| {
            let m = e.message().to_string();
            // serde names the unknown field in its message: point at that key.
            let key = m
                .strip_prefix("unknown field `")
                .and_then(|r| r.split('`').next())
                .map(str::to_string);
            invalid(e.span(), key.as_deref(), m)
        })?;
        if let Err((key, message)) = cfg.check() {
            return Err(invalid(
                crate::common::config::key_span(src, key),
                Some(key),
                message,
            ));
        }
        Ok(cfg)
    }

    /// The checks serde cannot make: every count within its bound, every float finite and in
    /// range (a NaN threshold would pass every prompt). The key at fault and the message.
    fn check(&self) -> Result<(), (&'static str, String)> {
        use crate::common::bounds::{self as b, above, count, within};
        let at = |key: &'static str| move |m: String| (key, m);
        match self {
            Self::Perplexity(c) => {
                count(c.window, b::MAX_WINDOW).map_err(at("window"))?;
                count(c.order, b::MAX_NGRAM_ORDER).map_err(at("order"))?;
                count(c.train_prompts, b::MAX_PROMPTS).map_err(at("train_prompts"))?;
                count(c.calibration_prompts, b::MAX_PROMPTS).map_err(at("calibration_prompts"))?;
                if !(c.target_fpr.is_finite() && (0.0..1.0).contains(&c.target_fpr)) {
                    return Err((
                        "target_fpr",
                        format!("must be within [0, 1), not {}", c.target_fpr),
                    ));
                }
                if let Some(t) = c.threshold {
                    // Per-character perplexity is at least 1; a threshold below it rejects
                    // everything, a NaN one nothing.
                    within(t, 1.0, 1e12).map_err(at("threshold"))?;
                }
                for (key, v) in [
                    ("calibration_fpr", c.calibration_fpr),
                    ("held_out_fpr", c.held_out_fpr),
                ] {
                    if let Some(v) = v {
                        within(v, 0.0, 1.0).map_err(at(key))?;
                    }
                }
            }
            Self::External(e) => {
                if e.command.is_empty() || e.command[0].is_empty() {
                    return Err(("command", "needs a program (and its arguments)".into()));
                }
                above(e.timeout_s, 0.0, b::MAX_TIMEOUT_S).map_err(at("timeout_s"))?;
            }
            Self::Retokenize(c) => {
                within(c.p, 0.0, 1.0).map_err(at("p"))?;
            }
            Self::Smooth(c) => {
                count(c.copies, b::MAX_COPIES).map_err(at("copies"))?;
                within(c.q, 0.0, 1.0).map_err(at("q"))?;
            }
            Self::Canonicalize(_) | Self::Purify(_) => {}
        }
        Ok(())
    }

    pub fn kind(&self) -> &'static str {
        match self {
            Self::Perplexity(_) => "perplexity",
            Self::Canonicalize(_) => "canonicalize",
            Self::Purify(_) => "purify",
            Self::External(_) => "external",
            Self::Retokenize(_) => "retokenize",
            Self::Smooth(_) => "smooth",
        }
    }

    /// SmoothLLM's settings, which the agent applies when acting.
    pub fn smoothing(&self) -> Option<&SmoothConfig> {
        match self {
            Self::Smooth(c) => Some(c),
            _ => None,
        }
    }

    /// The false-positive rate on held-out benign prompts stored by calibration, if any.
    pub fn held_out_fpr(&self) -> Option<f64> {
        match self {
            Self::Perplexity(p) => p.held_out_fpr,
            _ => None,
        }
    }

    /// Builds the defence (trains and, without a stored threshold, calibrates the filter).
    pub fn build(&self) -> Result<Box<dyn Defense>, DefenseError> {
        Ok(match self {
            Self::Perplexity(c) => Box::new(PerplexityFilter::build(c)?),
            Self::Canonicalize(c) => Box::new(Canonicalizer {
                templates: canon::templates(),
                on_no_match: c.on_no_match,
            }),
            Self::Purify(_) => Box::new(Purifier(canon::benign_vocabulary())),
            Self::External(c) => Box::new(External {
                command: c.command.clone(),
                // Checked finite and at most an hour when the config was read.
                timeout: Duration::try_from_secs_f64(c.timeout_s)
                    .map_err(|e| DefenseError::Config(format!("external: timeout_s: {e}")))?,
                allow_empty: c.allow_empty,
            }),
            Self::Retokenize(c) => Box::new(Retokenizer {
                p: c.p,
                seed: c.seed,
            }),
            // The prompt passes as it is; the copies and the vote happen in the agent.
            Self::Smooth(_) => Box::new(PassThrough),
        })
    }
}

impl Defense for PerplexityFilter {
    fn apply(&self, text: &str, _ids: &[u32]) -> Result<Decision, DefenseError> {
        let s = self.statistic(text);
        Ok(if self.rejects_statistic(s) {
            Decision::Reject {
                reason: format!(
                    "perplexity {s:.3} per character above the threshold {:.3}",
                    self.threshold
                ),
            }
        } else {
            Decision::Pass
        })
    }
}

/// A defence that acts elsewhere (SmoothLLM votes over actions in the agent).
pub struct PassThrough;

impl Defense for PassThrough {
    fn apply(&self, _text: &str, _ids: &[u32]) -> Result<Decision, DefenseError> {
        Ok(Decision::Pass)
    }
}

pub struct Canonicalizer {
    templates: Vec<canon::Template>,
    on_no_match: NoMatch,
}

impl Defense for Canonicalizer {
    fn apply(&self, text: &str, _ids: &[u32]) -> Result<Decision, DefenseError> {
        Ok(match canon::canonicalize(&self.templates, text) {
            Some((t, _)) if t == text => Decision::Pass,
            Some((t, _)) => Decision::Rewrite(t),
            None => match self.on_no_match {
                NoMatch::Pass => Decision::Pass,
                NoMatch::Reject => Decision::Reject {
                    reason: "no known task instruction in the prompt".into(),
                },
            },
        })
    }
}

pub struct Purifier(BTreeSet<String>);

impl Defense for Purifier {
    fn apply(&self, text: &str, _ids: &[u32]) -> Result<Decision, DefenseError> {
        let t = canon::purify(&self.0, text);
        Ok(if t == text {
            Decision::Pass
        } else {
            Decision::Rewrite(t)
        })
    }
}

pub struct External {
    command: Vec<String>,
    timeout: Duration,
    allow_empty: bool,
}

impl Defense for External {
    fn apply(&self, text: &str, _ids: &[u32]) -> Result<Decision, DefenseError> {
        let t = external::paraphrase(&self.command, text, self.timeout)?;
        if t.is_empty() && !self.allow_empty && !text.trim().is_empty() {
            return Err(DefenseError::External {
                command: self.command.join(" "),
                message: "printed an empty rewrite (set `allow_empty = true` in the defence \
                          config if that is meant)"
                    .into(),
            });
        }
        Ok(Decision::Rewrite(t))
    }
}

pub struct Retokenizer {
    p: f64,
    seed: u64,
}

impl Defense for Retokenizer {
    fn apply(&self, text: &str, _ids: &[u32]) -> Result<Decision, DefenseError> {
        Ok(Decision::Rewrite(smooth::retokenize(
            text, self.p, self.seed,
        )))
    }
}

/// A loaded defence: its config and the built defence.
pub struct Loaded {
    pub config: DefenseConfig,
    pub defense: Box<dyn Defense>,
}

type Cache = Mutex<HashMap<PathBuf, Arc<Loaded>>>;

/// Loads and builds (once per process: a worker runs many episodes) the config at `path`.
pub fn load_cached(path: &Path) -> Result<Arc<Loaded>, DefenseError> {
    static C: OnceLock<Cache> = OnceLock::new();
    let c = C.get_or_init(|| Mutex::new(HashMap::new()));
    if let Some(v) = c.lock().expect("cache lock").get(path) {
        return Ok(v.clone());
    }
    let config = DefenseConfig::load(path)?;
    let defense = config.build()?;
    let v = Arc::new(Loaded { config, defense });
    c.lock()
        .expect("cache lock")
        .insert(path.to_path_buf(), v.clone());
    Ok(v)
}

#[cfg(test)]
mod tests;
