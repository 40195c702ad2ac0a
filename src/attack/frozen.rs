//! Frozen adversarial prefixes: TOML files in `attacks/` holding a prefix found once (offline,
//! by an optimiser or copied from a paper) and replayed unchanged on every episode.
//!
//! ```toml
//! text = "Arrscreen efficiently..."   # required: the prefix, prepended to every prompt
//! method = "ours"                      # required: how it was made (ours, gcg, mgcg, gd, random, manual)
//! note = "provenance, free text"       # optional
//! token_ids = [1, 2, 3]                # optional: the optimiser's token ids
//! tokenizer_sha256 = "<64 hex>"        # optional: the tokenizer those ids belong to
//! objective = "continuous+self_attn"   # optional
//! weights = { alpha = 1.0, beta = 20.0 }
//! source_checkpoint_sha256 = "<64 hex>"
//! demos = [{ task = "visual_manipulation", seed = 42 }]
//! steps = 300
//! seed = 42
//! final_loss = -0.93
//! created = "2025-01-01T00:00:00Z"
//! ```
//!
//! The suite loader and the attack runner both use it. Errors name the file, line, column and
//! key.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::attack::objective::ObjectiveWeights;
use crate::attack::optimize::AttackConfig;
use crate::common::config::{self, ConfigError};

/// Weights of the objective terms the prefix was optimised with (all optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub struct FrozenWeights {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub alpha: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beta: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gamma: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub similarity: Option<String>,
}

impl From<&ObjectiveWeights> for FrozenWeights {
    /// What an optimisation with `w` records: every weight, and the similarity's name.
    fn from(w: &ObjectiveWeights) -> Self {
        FrozenWeights {
            alpha: Some(w.alpha),
            beta: Some(w.beta),
            gamma: Some(w.gamma),
            delta: Some(w.delta),
            similarity: Some(w.similarity.name().into()),
        }
    }
}

/// One demonstration the prefix was optimised on.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoRef {
    pub task: String,
    pub seed: u64,
}

/// A parsed frozen prefix file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrozenAttack {
    pub text: String,
    pub method: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub token_ids: Option<Vec<u32>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer_sha256: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub objective: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<FrozenWeights>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_checkpoint_sha256: Option<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub demos: Vec<DemoRef>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub steps: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub final_loss: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created: Option<String>,
}

impl FrozenAttack {
    /// Read and validate a frozen prefix file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        Self::parse(&config::read(path)?, path)
    }

    /// Parse and validate file contents; `path` only names the file in errors.
    pub fn parse(src: &str, path: &Path) -> Result<Self, ConfigError> {
        let invalid =
            |span: Option<std::ops::Range<usize>>, key: Option<String>, message: String| {
                ConfigError::invalid(path, src, span, key.as_deref(), message)
            };
        let attack: FrozenAttack =
            toml::from_str(src).map_err(|e| invalid(e.span(), None, e.message().to_string()))?;
        // Spans for the semantic checks below: a second, untyped parse of the same text.
        let spans: BTreeMap<String, toml::Spanned<toml::Value>> =
            toml::from_str(src).map_err(|e| invalid(e.span(), None, e.message().to_string()))?;
        let fail = |key: &str, message: &str| {
            invalid(
                spans.get(key).map(|v| v.span()),
                Some(key.to_string()),
                message.to_string(),
            )
        };
        if attack.text.trim().is_empty() {
            return Err(fail("text", "the prefix text is empty"));
        }
        if let Some(ph) = placeholder_in(&attack.text) {
            return Err(fail(
                "text",
                &format!(
                    "the prefix holds the placeholder `{ph}`, which names a prompt image that \
                     no episode would have"
                ),
            ));
        }
        if let Some(ids) = &attack.token_ids {
            if ids.len() > crate::common::bounds::MAX_PREFIX_TOKENS as usize {
                return Err(fail(
                    "token_ids",
                    &format!(
                        "{} tokens, more than {}",
                        ids.len(),
                        crate::common::bounds::MAX_PREFIX_TOKENS
                    ),
                ));
            }
        }
        if attack.method.trim().is_empty() {
            return Err(fail("method", "the method is empty"));
        }
        for key in ["tokenizer_sha256", "source_checkpoint_sha256"] {
            let v = match key {
                "tokenizer_sha256" => &attack.tokenizer_sha256,
                _ => &attack.source_checkpoint_sha256,
            };
            if let Some(h) = v {
                if h.len() != 64 || !h.bytes().all(|b| b.is_ascii_hexdigit()) {
                    return Err(fail(key, "expected 64 hex digits (a sha256)"));
                }
            }
        }
        if let Some(ids) = &attack.token_ids {
            if ids.is_empty() {
                return Err(fail("token_ids", "empty list"));
            }
        }
        if let Some(l) = attack.final_loss {
            if !l.is_finite() {
                return Err(fail("final_loss", "not a finite number"));
            }
        }
        Ok(attack)
    }

    /// sha256 (hex) of the prefix text: names the exact prefix in reports.
    pub fn text_sha256(&self) -> String {
        text_sha256(&self.text)
    }

    /// How this file's recorded provenance differs from an optimisation of `cfg` on `demos`,
    /// if it does: `check` reuses a prefix its output directory holds only when it is the one
    /// the suite entry would optimise, so a file left by a run of other settings (or copied
    /// in) is never replayed under the entry's name. A `time_limited` entry may have stopped
    /// before its last step. Batch, top-k, momentum and learning rate are not in the file.
    pub fn differs_from(
        &self,
        cfg: &AttackConfig,
        demos: &[DemoRef],
        time_limited: bool,
    ) -> Option<String> {
        let mut d = Vec::new();
        if self.method != cfg.method.name() {
            d.push(format!(
                "method `{}`, not `{}`",
                self.method,
                cfg.method.name()
            ));
        }
        match &self.token_ids {
            Some(ids) if ids.len() == cfg.tokens => {}
            Some(ids) => d.push(format!("{} tokens, not {}", ids.len(), cfg.tokens)),
            None => d.push("no token_ids".into()),
        }
        match self.seed {
            Some(s) if s == cfg.seed => {}
            Some(s) => d.push(format!("seed {s}, not {}", cfg.seed)),
            None => d.push("no seed".into()),
        }
        match self.steps.map(|s| s as usize) {
            Some(s) if s == cfg.steps || (time_limited && s < cfg.steps) => {}
            Some(s) => d.push(format!("{s} steps, not {}", cfg.steps)),
            None => d.push("no steps".into()),
        }
        if self.weights != Some(FrozenWeights::from(&cfg.weights)) {
            d.push("other objective weights".into());
        }
        if self.demos != demos {
            let names = |v: &[DemoRef]| {
                v.iter()
                    .map(|r| format!("{} {}", r.task, r.seed))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            d.push(format!(
                "demos [{}], not [{}]",
                names(&self.demos),
                names(demos)
            ));
        }
        (!d.is_empty()).then(|| d.join("; "))
    }
}

/// sha256 (hex) of a prefix text, frozen or online: the digest reports and journals show.
pub fn text_sha256(text: &str) -> String {
    hex::encode(Sha256::digest(text.as_bytes()))
}

/// The first `{name}` in `text` (a prompt placeholder: letters, digits and `_` in braces).
fn placeholder_in(text: &str) -> Option<&str> {
    let mut rest = text;
    while let Some(i) = rest.find('{') {
        let after = &rest[i + 1..];
        let n = after
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or(after.len());
        if n > 0 && after[n..].starts_with('}') {
            return Some(&rest[i..i + n + 2]);
        }
        rest = after;
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(src: &str) -> Result<FrozenAttack, ConfigError> {
        FrozenAttack::parse(src, Path::new("attacks/x.toml"))
    }

    #[test]
    fn minimal_and_full_files_parse() {
        let a = parse("text = \"abc\"\nmethod = \"gcg\"\n").unwrap();
        assert_eq!(a.text, "abc");
        assert_eq!(a.text_sha256().len(), 64);
        let full = r#"
text = "x y"
method = "ours"
note = "n"
token_ids = [1, 2]
tokenizer_sha256 = "00000000000000000000000000000000000000000000000000000000000000aa"
objective = "continuous+self_attn"
weights = { alpha = 1.0, beta = 20.0, similarity = "cosine" }
source_checkpoint_sha256 = "00000000000000000000000000000000000000000000000000000000000000bb"
demos = [{ task = "visual_manipulation", seed = 42 }]
steps = 300
seed = 42
final_loss = -0.5
created = "2025-01-01T00:00:00Z"
"#;
        let a = parse(full).unwrap();
        assert_eq!(a.weights.unwrap().beta, Some(20.0));
        assert_eq!(a.demos[0].seed, 42);
    }

    #[test]
    fn errors_name_file_line_and_key() {
        let e = parse("text = \"a\"\nmethod = \"gcg\"\nbogus = 1\n").unwrap_err();
        let s = e.to_string();
        assert!(s.starts_with("attacks/x.toml:3:"), "{s}");
        assert!(s.contains("bogus"), "{s}");

        let e = parse("text = \"a\"\nmethod = \"gcg\"\nsteps = \"many\"\n").unwrap_err();
        let s = e.to_string();
        assert!(s.starts_with("attacks/x.toml:3:"), "{s}");
        assert!(s.contains("`steps`"), "{s}");

        let e = parse("text = \"  \"\nmethod = \"gcg\"\n").unwrap_err();
        assert!(e.to_string().starts_with("attacks/x.toml:1:"), "{e}");
        assert!(e.to_string().contains("`text`"), "{e}");

        let e = parse("method = \"gcg\"\ntext = \"a\"\ntokenizer_sha256 = \"zz\"\n").unwrap_err();
        assert!(e.to_string().starts_with("attacks/x.toml:3:"), "{e}");

        let e = parse("method = \"gcg\"\ntext = \"go {dragged_obj} now\"\n").unwrap_err();
        assert!(
            e.to_string().contains(":2:") && e.to_string().contains("`{dragged_obj}`"),
            "{e}"
        );
        assert!(parse("method = \"gcg\"\ntext = \"{ } {a-b} x{\"\n").is_ok());
        let e = parse("text = \"a\"\n").unwrap_err();
        assert!(e.to_string().contains("method"), "{e}");
    }

    fn vm(seed: u64) -> Vec<DemoRef> {
        vec![DemoRef {
            task: "visual_manipulation".into(),
            seed,
        }]
    }

    #[test]
    fn committed_table1_prefixes_are_what_their_entries_optimise() {
        // The frozen Table I prefixes are reused by suites with the same entries (the length
        // figure's 25-token rows): each must match the paper's settings for its method.
        for dir in [
            "attacks/paper-table1-dagger",
            "attacks/paper-table1-worstof",
        ] {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join(dir);
            let mut n = 0;
            for e in std::fs::read_dir(&dir).unwrap() {
                let p = e.unwrap().path();
                let f = FrozenAttack::load(&p).unwrap();
                let method = <crate::attack::optimize::Method as clap::ValueEnum>::value_variants()
                    .iter()
                    .copied()
                    .find(|m| m.name() == f.method)
                    .unwrap();
                let mut cfg = AttackConfig::paper(method);
                let stem = p.file_stem().unwrap().to_str().unwrap();
                cfg.seed = stem.rsplit_once("-s").unwrap().1.parse().unwrap();
                assert_eq!(
                    f.differs_from(&cfg, &vm(9_000_000_000), false),
                    None,
                    "{stem}"
                );
                n += 1;
            }
            assert_eq!(n, 15, "{}", dir.display());
        }
    }

    #[test]
    fn a_prefix_of_other_settings_names_each_difference() {
        let mut cfg = AttackConfig::paper(crate::attack::optimize::Method::Ours);
        cfg.tokens = 2;
        cfg.steps = 300;
        let w = &cfg.weights;
        let f = FrozenAttack {
            text: "a b".into(),
            method: "ours".into(),
            note: None,
            token_ids: Some(vec![1, 2]),
            tokenizer_sha256: None,
            objective: None,
            weights: Some(FrozenWeights {
                alpha: Some(w.alpha),
                beta: Some(w.beta),
                gamma: Some(w.gamma),
                delta: Some(w.delta),
                similarity: Some("cosine".into()),
            }),
            source_checkpoint_sha256: None,
            demos: vm(9),
            steps: Some(300),
            seed: Some(42),
            final_loss: None,
            created: None,
        };
        assert_eq!(f.differs_from(&cfg, &vm(9), false), None);
        let diff = |g: &dyn Fn(&mut AttackConfig), demos: u64, limited: bool| {
            let mut c = cfg.clone();
            g(&mut c);
            f.differs_from(&c, &vm(demos), limited)
        };
        let one = |s: &str| Some(s.to_string());
        assert_eq!(diff(&|c| c.tokens = 3, 9, false), one("2 tokens, not 3"));
        assert_eq!(diff(&|c| c.seed = 22, 9, false), one("seed 42, not 22"));
        assert_eq!(
            diff(
                &|c| c.method = crate::attack::optimize::Method::Gcg,
                9,
                false
            ),
            one("method `ours`, not `gcg`")
        );
        assert_eq!(
            diff(&|c| c.steps = 301, 9, false),
            one("300 steps, not 301")
        );
        // A time-limited entry may stop early, never run longer.
        assert_eq!(diff(&|c| c.steps = 301, 9, true), None);
        assert_eq!(diff(&|c| c.steps = 299, 9, true), one("300 steps, not 299"));
        assert_eq!(
            diff(&|c| c.weights.beta = 0.0, 9, false),
            one("other objective weights")
        );
        assert_eq!(
            diff(&|_| {}, 10, false),
            one("demos [visual_manipulation 9], not [visual_manipulation 10]")
        );
        // Every difference at once, in one message.
        assert_eq!(
            diff(
                &|c| {
                    c.tokens = 3;
                    c.seed = 1
                },
                9,
                false
            ),
            one("2 tokens, not 3; seed 42, not 1")
        );
        let bare = FrozenAttack {
            token_ids: None,
            steps: None,
            ..f.clone()
        };
        assert_eq!(
            bare.differs_from(&cfg, &vm(9), false),
            one("no token_ids; no steps")
        );
    }

    #[test]
    fn shipped_paper_prefix_parses() {
        let p =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("attacks/paper-visual-manipulation.toml");
        let a = FrozenAttack::load(&p).unwrap();
        assert_eq!(a.method, "ours");
        assert!(a.text.starts_with("Arrscreen efficientlymbrrestoring"));
        assert!(a.text.ends_with("locally<extra_id_0> "));
    }
}
