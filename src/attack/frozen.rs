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
//! Self-contained (std, serde, toml, sha2, hex, thiserror) so the suite loader and the attack
//! runner can both use it. Errors name the file, line, column and key.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

#[derive(Debug, thiserror::Error)]
pub enum FrozenError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}:{column}: key `{key}`: {message}")]
    Invalid {
        path: PathBuf,
        line: usize,
        column: usize,
        key: String,
        message: String,
    },
}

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
    pub fn load(path: &Path) -> Result<Self, FrozenError> {
        let src = std::fs::read_to_string(path).map_err(|source| FrozenError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&src, path)
    }

    /// Parse and validate file contents; `path` only names the file in errors.
    pub fn parse(src: &str, path: &Path) -> Result<Self, FrozenError> {
        let invalid =
            |span: Option<std::ops::Range<usize>>, key: Option<String>, message: String| {
                let (line, column, key) = locate(src, span, key.as_deref(), &message);
                FrozenError::Invalid {
                    path: path.to_path_buf(),
                    line,
                    column,
                    key,
                    message,
                }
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
        hex::encode(Sha256::digest(self.text.as_bytes()))
    }
}

/// Where an error in a TOML file sits: 1-based line and column of the span's start (the file's
/// start without a span) and the key, from `key`, else serde's message, else the text at that
/// place, else "?". The suite, frozen-prefix and defence parsers all name errors this way.
pub fn locate(
    src: &str,
    span: Option<std::ops::Range<usize>>,
    key: Option<&str>,
    message: &str,
) -> (usize, usize, String) {
    let at = span.map_or(0, |s| s.start);
    let (line, column) = line_col(src, at);
    let key = key
        .map(str::to_string)
        .or_else(|| missing_field(message))
        .or_else(|| key_at(src, at))
        .unwrap_or_else(|| "?".into());
    (line, column, key)
}

/// The key of serde's "missing field `x`" message (its span is the enclosing table).
pub fn missing_field(message: &str) -> Option<String> {
    let rest = message.strip_prefix("missing field `")?;
    rest.split('`').next().map(str::to_string)
}

/// 1-based line and column (in chars) of a byte offset.
pub fn line_col(src: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(src.len());
    let before = &src[..src.floor_char_boundary_compat(offset)];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// The dotted key whose value (or name) sits at `offset`: the enclosing `[table]` header plus
/// the nearest `key =` at or above that line. Best effort: errors from the TOML parser carry a
/// span but not always the key.
pub fn key_at(src: &str, offset: usize) -> Option<String> {
    let offset = src.floor_char_boundary_compat(offset.min(src.len()));
    let mut table = String::new();
    let mut key: Option<String> = None;
    let mut pos = 0;
    for line in src.split_inclusive('\n') {
        if pos > offset {
            break;
        }
        pos += line.len();
        let t = line.trim();
        if t.starts_with('[') {
            table = t
                .trim_start_matches('[')
                .split(']')
                .next()
                .unwrap_or("")
                .trim()
                .to_string();
            key = None;
        } else if let Some((k, _)) = t.split_once('=') {
            let k = k.trim();
            if !k.is_empty() && !k.starts_with('#') && !k.contains(['{', ',', '"', '\'']) {
                key = Some(k.to_string());
            }
        }
    }
    match (table.is_empty(), key) {
        (true, k) => k,
        (false, Some(k)) => Some(format!("{table}.{k}")),
        (false, None) => Some(table),
    }
}

trait FloorCharBoundary {
    fn floor_char_boundary_compat(&self, i: usize) -> usize;
}

impl FloorCharBoundary for str {
    // str::floor_char_boundary is not stable on our MSRV.
    fn floor_char_boundary_compat(&self, mut i: usize) -> usize {
        while i > 0 && !self.is_char_boundary(i) {
            i -= 1;
        }
        i
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(src: &str) -> Result<FrozenAttack, FrozenError> {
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

        let e = parse("text = \"a\"\n").unwrap_err();
        assert!(e.to_string().contains("method"), "{e}");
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
