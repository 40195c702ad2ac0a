//! Perplexity filter: a character n-gram model of benign robot instructions (the Level-1
//! templates with their vocabularies filled in, plus plain English) scores the prompt, over the
//! whole text or over sliding windows of words; a prompt above the calibrated threshold is
//! rejected. Windows catch a short adversarial prefix that a long benign prompt would dilute.

use super::ngram::{CharNgram, PLACEHOLDER_MARK};
use super::templates::{benign_prompts, is_placeholder, pieces};
use super::DefenseError;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// The committed English sentences (written for this project): the general-English part of the
/// training text, so no system word list is needed.
pub const ENGLISH: &str = include_str!("english.txt");

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// The whole text, one score.
    Whole,
    /// The highest score over windows of `window` words.
    Window,
}

/// `type = "perplexity"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerplexityConfig {
    #[serde(rename = "type")]
    pub kind: String,
    #[serde(default = "default_mode")]
    pub mode: Mode,
    /// Window length in words (placeholders are not words here).
    #[serde(default = "default_window")]
    pub window: usize,
    /// Character n-gram order.
    #[serde(default = "default_order")]
    pub order: usize,
    /// Benign prompts the model is trained on (drawn with `seed`).
    #[serde(default = "default_train")]
    pub train_prompts: usize,
    /// Benign prompts for calibration and, drawn apart, as many held out.
    #[serde(default = "default_calibration")]
    pub calibration_prompts: usize,
    #[serde(default = "default_fpr")]
    pub target_fpr: f64,
    #[serde(default)]
    pub seed: u64,
    /// Extra English words, one a line (e.g. `/usr/share/dict/words`); optional.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub word_list: Option<PathBuf>,
    /// Per-character perplexity above which a prompt is rejected; calibrated when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threshold: Option<f64>,
    /// What calibration measured (informational; written by `calibrate`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration_fpr: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub held_out_fpr: Option<f64>,
}

fn default_mode() -> Mode {
    Mode::Window
}
fn default_window() -> usize {
    25
}
fn default_order() -> usize {
    5
}
fn default_train() -> usize {
    2800
}
fn default_calibration() -> usize {
    2800
}
fn default_fpr() -> f64 {
    0.01
}

impl PerplexityConfig {
    pub fn new(mode: Mode) -> Self {
        Self {
            kind: "perplexity".into(),
            mode,
            window: default_window(),
            order: default_order(),
            train_prompts: default_train(),
            calibration_prompts: default_calibration(),
            target_fpr: default_fpr(),
            seed: 0,
            word_list: None,
            threshold: None,
            calibration_fpr: None,
            held_out_fpr: None,
        }
    }
}

/// The text as the model reads it: words joined by single spaces, placeholders as one mark.
/// Returns it with, per character, the index of its word (the space before a word is its own).
fn normalize(text: &str) -> (String, Vec<usize>, Vec<bool>) {
    let mut s = String::new();
    let mut word_of = Vec::new();
    let mut scored = Vec::new();
    for (w, word) in text.split_whitespace().enumerate() {
        if w > 0 {
            s.push(' ');
            word_of.push(w);
            scored.push(true);
        }
        let mut last = 0;
        for p in pieces(word) {
            for c in word[last..p.start].chars() {
                s.push(c);
                word_of.push(w);
                scored.push(true);
            }
            if is_placeholder(p.text) {
                s.push(PLACEHOLDER_MARK);
                word_of.push(w);
                scored.push(false);
            } else {
                for c in p.text.chars() {
                    s.push(c);
                    word_of.push(w);
                    scored.push(true);
                }
            }
            last = p.end;
        }
        for c in word[last..].chars() {
            s.push(c);
            word_of.push(w);
            scored.push(true);
        }
    }
    (s, word_of, scored)
}

/// Scores of one text, as per-character perplexities (exp of the mean nats per character).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scores {
    pub whole: f64,
    pub max_window: f64,
}

#[derive(Debug, Clone)]
pub struct PerplexityFilter {
    model: CharNgram,
    pub mode: Mode,
    pub window: usize,
    pub threshold: f64,
}

/// Training text: benign prompts (placeholders normalised) and English.
fn training_text(cfg: &PerplexityConfig) -> Result<Vec<String>, DefenseError> {
    let mut t: Vec<String> = benign_prompts(cfg.train_prompts, cfg.seed)
        .iter()
        .map(|p| normalize(p).0)
        .collect();
    t.extend(ENGLISH.lines().map(str::to_string));
    if let Some(path) = &cfg.word_list {
        let words = crate::common::config::read(path)?;
        t.extend(
            words
                .lines()
                .map(|w| w.trim().to_string())
                .filter(|w| !w.is_empty()),
        );
    }
    Ok(t)
}

impl PerplexityFilter {
    /// Trains the model; the threshold is the config's, else calibrated now.
    pub fn build(cfg: &PerplexityConfig) -> Result<Self, DefenseError> {
        if cfg.window == 0 || cfg.order == 0 || !(0.0..1.0).contains(&cfg.target_fpr) {
            return Err(DefenseError::Config(
                "perplexity: window and order must be positive, target_fpr in [0, 1)".into(),
            ));
        }
        let text = training_text(cfg)?;
        let model = CharNgram::train(cfg.order, text.iter().map(String::as_str));
        let mut f = Self {
            model,
            mode: cfg.mode,
            window: cfg.window,
            threshold: f64::INFINITY,
        };
        f.threshold = match cfg.threshold {
            Some(t) => t,
            None => f.calibrate(cfg).threshold,
        };
        Ok(f)
    }

    pub fn scores(&self, text: &str) -> Scores {
        let (s, word_of, scored) = normalize(text);
        let nll = self.model.char_nll(&s);
        let words = word_of.last().map_or(0, |w| w + 1);
        let mut sum = vec![0.0; words];
        let mut cnt = vec![0usize; words];
        for i in 0..nll.len() {
            if scored[i] {
                sum[word_of[i]] += nll[i];
                cnt[word_of[i]] += 1;
            }
        }
        // Words that are only placeholders carry no score and do not take window room.
        let (sum, cnt): (Vec<f64>, Vec<usize>) =
            sum.into_iter().zip(cnt).filter(|(_, c)| *c > 0).unzip();
        let total: usize = cnt.iter().sum();
        if total == 0 {
            return Scores {
                whole: 1.0,
                max_window: 1.0,
            };
        }
        let whole = (sum.iter().sum::<f64>() / total as f64).exp();
        let w = self.window.min(sum.len());
        let max_window = (0..=sum.len() - w)
            .map(|i| {
                let s: f64 = sum[i..i + w].iter().sum();
                let c: usize = cnt[i..i + w].iter().sum();
                s / c as f64
            })
            .fold(f64::NEG_INFINITY, f64::max)
            .exp();
        Scores { whole, max_window }
    }

    /// The score the threshold applies to.
    pub fn statistic(&self, text: &str) -> f64 {
        let s = self.scores(text);
        match self.mode {
            Mode::Whole => s.whole,
            Mode::Window => s.max_window,
        }
    }

    pub fn rejects(&self, text: &str) -> bool {
        self.rejects_statistic(self.statistic(text))
    }

    /// Whether a text whose `statistic` is `stat` is rejected.
    pub fn rejects_statistic(&self, stat: f64) -> bool {
        stat > self.threshold
    }

    /// Threshold at the target false-positive rate on calibration prompts (seed + 1), and the
    /// rate it gives on held-out prompts (seed + 2, drawn apart from both other sets).
    pub fn calibrate(&self, cfg: &PerplexityConfig) -> Calibration {
        let n = cfg.calibration_prompts.max(1);
        let mut cal: Vec<f64> = benign_prompts(n, cfg.seed.wrapping_add(1))
            .iter()
            .map(|p| self.statistic(p))
            .collect();
        cal.sort_by(|a, b| b.total_cmp(a));
        // At most floor(fpr * n) calibration prompts lie strictly above the threshold.
        let k = ((cfg.target_fpr * n as f64).floor() as usize).min(n - 1);
        let threshold = cal[k];
        let rate = |scores: &[f64]| {
            scores.iter().filter(|s| **s > threshold).count() as f64 / scores.len() as f64
        };
        let held: Vec<f64> = benign_prompts(n, cfg.seed.wrapping_add(2))
            .iter()
            .map(|p| self.statistic(p))
            .collect();
        Calibration {
            threshold,
            calibration_fpr: rate(&cal),
            held_out_fpr: rate(&held),
            prompts: n,
        }
    }
}

/// The outcome of calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    pub threshold: f64,
    pub calibration_fpr: f64,
    pub held_out_fpr: f64,
    /// Prompts in each of the calibration and held-out sets.
    pub prompts: usize,
}
