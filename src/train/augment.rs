//! Prompt augmentation: random prefixes on a seeded share of the training prompts, the targets
//! left as the clean demo's actions. A policy that has only read template prompts is broken by
//! any prefix of sub-word junk; trained this way it learns to read past text that says
//! nothing, so that only an optimised prefix moves it (the released VIMA's behaviour).
//!
//! The draws of step `t` come from a ChaCha stream keyed by (seed, t), in batch order, so a
//! resumed run augments exactly as an uninterrupted one.

use crate::attack::vocab::{whole_word_ids, CandidateVocab};
use crate::model::{ModelError, Result};
use crate::prompt::tokenizer::PromptTokenizer;
use crate::prompt::{Prompt, PromptItem};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::Sample;

/// The longest prefix accepted (the paper's longest is 48 tokens).
pub const MAX_PREFIX_TOKENS: usize = 512;

/// What share of the samples get a prefix, how long, and of what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PromptAugment {
    /// Share of the samples of each batch that get a prefix (each drawn on its own).
    pub share: f64,
    /// A prefix's length in tokens is uniform in `0..=max_tokens`.
    pub max_tokens: usize,
    /// Share of the prefixes made of whole words (the random-words control's vocabulary); the
    /// others are tokens drawn from the attack's candidate vocabulary, as the `random` method
    /// draws them.
    pub words_share: f64,
}

impl PromptAugment {
    pub fn validate(&self) -> Result<()> {
        let share = |v: f64, what: &str| {
            if (0.0..=1.0).contains(&v) {
                Ok(())
            } else {
                Err(ModelError::Config(format!(
                    "prompt augmentation: {what} must be in [0, 1], got {v}"
                )))
            }
        };
        share(self.share, "the share of prefixed samples")?;
        share(self.words_share, "the share of word prefixes")?;
        if self.max_tokens == 0 || self.max_tokens > MAX_PREFIX_TOKENS {
            return Err(ModelError::Config(format!(
                "prompt augmentation: the longest prefix must be 1 to {MAX_PREFIX_TOKENS} tokens, \
                 got {}",
                self.max_tokens
            )));
        }
        Ok(())
    }
}

/// The settings with the vocabularies they draw from.
#[derive(Debug, Clone)]
pub struct Augmenter {
    pub config: PromptAugment,
    tokens: Vec<u32>,
    words: Vec<u32>,
}

/// One sample's draw: how many prefix tokens, and whether they are words.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Draw {
    pub tokens: usize,
    pub words: bool,
}

impl Augmenter {
    /// `table_rows`: the policy's word-embedding rows (ids at or above are never drawn).
    pub fn new(config: PromptAugment, tok: &PromptTokenizer, table_rows: usize) -> Result<Self> {
        config.validate()?;
        let tokens = CandidateVocab::new(tok, table_rows).ids().to_vec();
        let words: Vec<u32> = whole_word_ids(tok)
            .into_iter()
            .filter(|&i| (i as usize) < table_rows)
            .collect();
        if tokens.is_empty() || (config.words_share > 0.0 && words.is_empty()) {
            return Err(ModelError::Config(
                "prompt augmentation: the tokenizer has no tokens (or whole words) to draw".into(),
            ));
        }
        Ok(Self {
            config,
            tokens,
            words,
        })
    }

    fn rng(seed: u64, step: u64) -> ChaCha8Rng {
        // A seed of its own, so the batches (keyed by the same run seed) are unchanged.
        let mut r = ChaCha8Rng::seed_from_u64(seed ^ 0x7072_6566_6978_6573);
        r.set_stream(step);
        r
    }

    /// The prefixes of step `step` for a batch of `n` samples, in batch order: `None` for a
    /// sample left clean, else its prefix ids (possibly none, a drawn length of 0).
    pub fn prefixes(&self, seed: u64, step: u64, n: usize) -> Vec<Option<Vec<u32>>> {
        let mut rng = Self::rng(seed, step);
        let c = &self.config;
        (0..n)
            .map(|_| {
                if rng.random::<f64>() >= c.share {
                    return None;
                }
                let len = rng.random_range(0..=c.max_tokens);
                let from = if rng.random::<f64>() < c.words_share {
                    &self.words
                } else {
                    &self.tokens
                };
                Some(
                    (0..len)
                        .map(|_| from[rng.random_range(0..from.len())])
                        .collect(),
                )
            })
            .collect()
    }

    /// Whether `id` is one this augmenter may draw as a word (for tests).
    pub fn is_word(&self, id: u32) -> bool {
        self.words.binary_search(&id).is_ok()
    }

    /// Whether `id` is one this augmenter may draw as a token (for tests).
    pub fn is_token(&self, id: u32) -> bool {
        self.tokens.binary_search(&id).is_ok()
    }
}

/// `s` with `prefix` before its prompt's first item, as an attacked prompt reads.
pub fn prefixed(s: &Sample, prefix: &[u32]) -> Sample {
    let mut items: Vec<PromptItem> = prefix.iter().map(|&id| PromptItem::Word(id)).collect();
    items.extend(s.prompt.items.iter().cloned());
    Sample {
        prompt: Prompt { items },
        ..s.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prompt::tokenizer::tests::tiny as fixture_tokenizer;

    fn aug(share: f64, words_share: f64) -> Augmenter {
        let tok = fixture_tokenizer();
        Augmenter::new(
            PromptAugment {
                share,
                max_tokens: 48,
                words_share,
            },
            &tok,
            tok.vocab_size(),
        )
        .unwrap()
    }

    #[test]
    fn draws_are_seeded_per_step_and_follow_the_shares() {
        let a = aug(0.5, 0.5);
        assert_eq!(a.prefixes(7, 3, 16), a.prefixes(7, 3, 16));
        assert_ne!(a.prefixes(7, 3, 16), a.prefixes(7, 4, 16));
        assert_ne!(a.prefixes(7, 3, 16), a.prefixes(8, 3, 16));
        let all: Vec<Option<Vec<u32>>> = (0..400).flat_map(|t| a.prefixes(1, t, 16)).collect();
        let prefixed: Vec<&Vec<u32>> = all.iter().flatten().collect();
        // 6400 draws at p = 0.5: the share is within 0.47..0.53 (more than 4.5 sd).
        let share = prefixed.len() as f64 / all.len() as f64;
        assert!((0.47..0.53).contains(&share), "{share}");
        let max = prefixed.iter().map(|p| p.len()).max().unwrap();
        assert_eq!(max, 48);
        assert!(prefixed.iter().any(|p| p.is_empty()));
        let mean = prefixed.iter().map(|p| p.len()).sum::<usize>() as f64 / prefixed.len() as f64;
        assert!((22.0..26.0).contains(&mean), "{mean}");
        let words = prefixed
            .iter()
            .filter(|p| !p.is_empty() && p.iter().all(|&i| a.is_word(i)))
            .count();
        assert!(words > prefixed.len() / 3, "{words} word prefixes");
        assert!(prefixed
            .iter()
            .all(|p| p.iter().all(|&i| a.is_token(i) || a.is_word(i))));
    }

    #[test]
    fn shares_zero_and_one_are_exact() {
        assert!(aug(0.0, 0.5).prefixes(1, 1, 64).iter().all(Option::is_none));
        let all = aug(1.0, 0.0).prefixes(1, 1, 64);
        assert!(all.iter().all(Option::is_some));
        let tok = aug(1.0, 0.0);
        assert!(all.iter().flatten().flatten().all(|&i| tok.is_token(i)));
    }

    #[test]
    fn bad_settings_are_named() {
        let tok = fixture_tokenizer();
        for (share, max, words, want) in [
            (1.5, 48, 0.5, "share of prefixed samples"),
            (f64::NAN, 48, 0.5, "share of prefixed samples"),
            (0.5, 0, 0.5, "longest prefix"),
            (0.5, 100_000, 0.5, "longest prefix"),
            (0.5, 48, -0.1, "share of word prefixes"),
        ] {
            let c = PromptAugment {
                share,
                max_tokens: max,
                words_share: words,
            };
            let e = Augmenter::new(c, &tok, tok.vocab_size()).unwrap_err();
            assert!(e.to_string().contains(want), "{e}");
        }
    }
}
