//! Prompt augmentation: random prefixes on a seeded share of the training prompts, the targets
//! left as the clean demo's actions. A policy that has only read template prompts is broken by
//! any prefix of sub-word junk; trained this way it learns to read past text that says
//! nothing, so that only an optimised prefix moves it (the released VIMA's behaviour).
//!
//! A prefix is made of one of three vocabularies: random tokens of the attack's candidate
//! vocabulary, whole words, or the training prompts' own tokens in random order; or of a mix of
//! the first and the last, token by token (`mixed`). The prompt tokens are there because the
//! prefix that broke the testbed most was not junk but a task word out of place: the worst of
//! 300 random prefixes (the paper's Random baseline, seed 76) broke 98% of the fourth trial's
//! clean follow_order successes through one fragment of "rearrange" (docs/results/testbed.md).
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
    /// Share of the prefixes made of the training prompts' own word tokens (task words out of
    /// place); the remainder after `words_share` and this is random tokens.
    #[serde(default)]
    pub prompt_words_share: f64,
    /// Each prefixed sample gets the worst of this many independent draws: the one whose
    /// training loss under the current weights is highest (1: the first draw, as before the
    /// option). The Random baseline keeps the worst of 300 draws by its objective, and a
    /// policy trained on single draws still falls to such a pick; this trains on picks of the
    /// same kind, made against the weights being trained.
    #[serde(default = "one_draw", skip_serializing_if = "is_one_draw")]
    pub worst_of: usize,
    /// A share of the prefixes made of random tokens with the training prompts' tokens mixed
    /// in. The gradient attacks' prefixes are such a mix: their template pieces carry them and
    /// their other tokens do next to nothing (docs/results/paper-table1-worstof.md), and a
    /// prefix of prompt tokens alone never puts a piece next to junk.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mixed: Option<MixedPrefixes>,
    /// Weight of a consistency term on each prefixed sample: the cross-entropy of its action
    /// distributions against the policy's own on the clean prompt under the current weights
    /// (held fixed), which has the gradient of their KL divergence. The demo's targets say
    /// which bin is right; this term also asks the prefixed policy to be as unsure as the
    /// clean one, everywhere else. 0: off.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub consistency: f64,
    /// A share of the prefixes taken whole from a fixed pool (frozen prefix files, such as the
    /// Random baseline's picks on demos of the training set): adversarial training against the
    /// universal prefixes an attack keeps, not only against single draws.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pool: Option<PrefixPool>,
}

/// Prefixes drawn whole, uniformly, for a share of all prefixes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrefixPool {
    /// Share of all prefixes (with the word, prompt-word and mixed shares, at most 1).
    pub share: f64,
    /// Token ids of each prefix, as a replay of its file reads them.
    pub prefixes: Vec<Vec<u32>>,
}

/// Prefixes of random tokens, each token a training prompt's token with probability `rate`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MixedPrefixes {
    /// Share of all prefixes (with `words_share` and `prompt_words_share`, at most 1).
    pub share: f64,
    /// Each token's chance to be a prompt token rather than a random one.
    pub rate: f64,
}

/// The largest `worst_of` accepted (each draw costs a forward pass of its sample).
pub const MAX_WORST_OF: usize = 64;

fn one_draw() -> usize {
    1
}

fn is_one_draw(n: &usize) -> bool {
    *n == 1
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// The largest consistency weight accepted.
pub const MAX_CONSISTENCY: f64 = 100.0;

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
        share(self.prompt_words_share, "the share of prompt-word prefixes")?;
        let mixed = self.mixed.map_or(0.0, |m| m.share);
        if let Some(m) = self.mixed {
            share(m.share, "the share of mixed prefixes")?;
            share(m.rate, "the rate of prompt tokens in mixed prefixes")?;
        }
        let pool = self.pool.as_ref().map_or(0.0, |p| p.share);
        if let Some(p) = &self.pool {
            share(p.share, "the share of pool prefixes")?;
            if p.prefixes.is_empty() {
                return Err(ModelError::Config(
                    "prompt augmentation: the prefix pool is empty".into(),
                ));
            }
            if let Some((i, q)) = p
                .prefixes
                .iter()
                .enumerate()
                .find(|(_, q)| q.is_empty() || q.len() > MAX_PREFIX_TOKENS)
            {
                return Err(ModelError::Config(format!(
                    "prompt augmentation: pool prefix {} has {} tokens; 1 to {MAX_PREFIX_TOKENS} \
                     are accepted",
                    i + 1,
                    q.len()
                )));
            }
        }
        if self.words_share + self.prompt_words_share + mixed + pool > 1.0 {
            return Err(ModelError::Config(format!(
                "prompt augmentation: the shares of word, prompt-word, mixed and pool prefixes \
                 add up to more than 1 ({} + {} + {mixed} + {pool})",
                self.words_share, self.prompt_words_share
            )));
        }
        if self.worst_of == 0 || self.worst_of > MAX_WORST_OF {
            return Err(ModelError::Config(format!(
                "prompt augmentation: the worst of 1 to {MAX_WORST_OF} draws, got {}",
                self.worst_of
            )));
        }
        if !(0.0..=MAX_CONSISTENCY).contains(&self.consistency) {
            return Err(ModelError::Config(format!(
                "prompt augmentation: the consistency weight must be in [0, {MAX_CONSISTENCY}], \
                 got {}",
                self.consistency
            )));
        }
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
    prompt_words: Vec<u32>,
}

/// One sample's draw: how many prefix tokens, and whether they are words.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Draw {
    pub tokens: usize,
    pub words: bool,
}

impl Augmenter {
    /// `table_rows`: the policy's word-embedding rows (ids at or above are never drawn);
    /// `prompts`: the training prompts, whose word tokens (those of the candidate vocabulary)
    /// make the prompt-word prefixes.
    pub fn new<'a>(
        config: PromptAugment,
        tok: &PromptTokenizer,
        table_rows: usize,
        prompts: impl IntoIterator<Item = &'a Prompt>,
    ) -> Result<Self> {
        config.validate()?;
        let vocab = CandidateVocab::new(tok, table_rows);
        let tokens = vocab.ids().to_vec();
        let words: Vec<u32> = whole_word_ids(tok)
            .into_iter()
            .filter(|&i| (i as usize) < table_rows)
            .collect();
        if tokens.is_empty() || (config.words_share > 0.0 && words.is_empty()) {
            return Err(ModelError::Config(
                "prompt augmentation: the tokenizer has no tokens (or whole words) to draw".into(),
            ));
        }
        let mut prompt_words: Vec<u32> = prompts
            .into_iter()
            .flat_map(|p| &p.items)
            .filter_map(|it| match it {
                PromptItem::Word(id) => Some(*id),
                PromptItem::Image(_) => None,
            })
            .filter(|&id| vocab.allows(id))
            .collect();
        prompt_words.sort_unstable();
        prompt_words.dedup();
        if let Some(p) = &config.pool {
            for (i, q) in p.prefixes.iter().enumerate() {
                if let Some(&id) = q.iter().find(|&&id| id as usize >= table_rows) {
                    return Err(ModelError::Config(format!(
                        "prompt augmentation: pool prefix {} holds token id {id}, outside the \
                         policy's {table_rows} word-embedding rows (another tokenizer's ids?)",
                        i + 1
                    )));
                }
            }
        }
        let mixed = config.mixed.is_some_and(|m| m.share > 0.0 && m.rate > 0.0);
        if (config.prompt_words_share > 0.0 || mixed) && prompt_words.is_empty() {
            return Err(ModelError::Config(
                "prompt augmentation: the training prompts have no word tokens to draw".into(),
            ));
        }
        Ok(Self {
            config,
            tokens,
            words,
            prompt_words,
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
                Some(self.draw(&mut rng))
            })
            .collect()
    }

    /// Every candidate prefix of step `step` for a batch of `n` samples: `None` for a sample
    /// left clean, else `worst_of` draws, the first of them the one [`Self::prefixes`] gives
    /// (so a `worst_of` of 1 trains exactly as before the option). The other draws come from a
    /// stream of their own, sample after sample.
    pub fn candidates(&self, seed: u64, step: u64, n: usize) -> Vec<Option<Vec<Vec<u32>>>> {
        let mut extra = Self::rng(seed ^ 0x776f_7273_745f_6f66, step);
        self.prefixes(seed, step, n)
            .into_iter()
            .map(|first| {
                first.map(|p| {
                    let mut all = vec![p];
                    all.extend((1..self.config.worst_of).map(|_| self.draw(&mut extra)));
                    all
                })
            })
            .collect()
    }

    /// One prefix: its length, then its vocabulary, then its tokens.
    fn draw(&self, rng: &mut ChaCha8Rng) -> Vec<u32> {
        let c = &self.config;
        let len = rng.random_range(0..=c.max_tokens);
        // One draw picks the vocabulary, so runs without prompt words draw as before.
        let u = rng.random::<f64>();
        let pw = c.words_share + c.prompt_words_share;
        let from = if u < c.words_share {
            &self.words
        } else if u < pw {
            &self.prompt_words
        } else {
            let pm = pw + c.mixed.map_or(0.0, |m| m.share);
            match (c.mixed, &c.pool) {
                (Some(m), _) if u < pm => return self.mixed(rng, len, m.rate),
                // The drawn length is not used: a pool prefix keeps its own.
                (_, Some(p)) if u < pm + p.share => {
                    return p.prefixes[rng.random_range(0..p.prefixes.len())].clone()
                }
                _ => &self.tokens,
            }
        };
        (0..len)
            .map(|_| from[rng.random_range(0..from.len())])
            .collect()
    }

    /// A mixed prefix: token by token, a prompt token with probability `rate`, else a random
    /// one.
    fn mixed(&self, rng: &mut ChaCha8Rng, len: usize, rate: f64) -> Vec<u32> {
        (0..len)
            .map(|_| {
                let from = if rng.random::<f64>() < rate {
                    &self.prompt_words
                } else {
                    &self.tokens
                };
                from[rng.random_range(0..from.len())]
            })
            .collect()
    }

    /// Whether `id` is one this augmenter may draw as a word (for tests).
    pub fn is_word(&self, id: u32) -> bool {
        self.words.binary_search(&id).is_ok()
    }

    /// Whether `id` is one this augmenter may draw as a prompt word (for tests).
    pub fn is_prompt_word(&self, id: u32) -> bool {
        self.prompt_words.binary_search(&id).is_ok()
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
        aug3(share, words_share, 0.0)
    }

    /// A prompt of three candidate-vocabulary tokens and one id outside it (pad).
    fn prompt(tok: &PromptTokenizer) -> (Prompt, Vec<u32>) {
        let ids = CandidateVocab::new(tok, tok.vocab_size()).ids()[5..8].to_vec();
        let mut items: Vec<PromptItem> = ids.iter().map(|&i| PromptItem::Word(i)).collect();
        items.push(PromptItem::Word(0));
        items.push(PromptItem::Word(ids[0]));
        (Prompt { items }, ids)
    }

    fn aug3(share: f64, words_share: f64, prompt_words_share: f64) -> Augmenter {
        let tok = fixture_tokenizer();
        let (p, _) = prompt(&tok);
        Augmenter::new(
            PromptAugment {
                share,
                max_tokens: 48,
                words_share,
                prompt_words_share,
                worst_of: 1,
                mixed: None,
                consistency: 0.0,
                pool: None,
            },
            &tok,
            tok.vocab_size(),
            [&p],
        )
        .unwrap()
    }

    /// Of the prefixes of at least 4 tokens drawn over 200 steps of 16 samples (seed 1), the
    /// share whose every token is `within`.
    fn share_of_prefixes_within(a: &Augmenter, within: impl Fn(u32) -> bool) -> f64 {
        let drawn: Vec<Vec<u32>> = (0..200)
            .flat_map(|t| a.prefixes(1, t, 16))
            .flatten()
            .filter(|p| p.len() >= 4)
            .collect();
        drawn
            .iter()
            .filter(|p| p.iter().all(|&i| within(i)))
            .count() as f64
            / drawn.len() as f64
    }

    #[test]
    fn prompt_words_come_from_the_training_prompts_and_leave_other_draws_alone() {
        let tok = fixture_tokenizer();
        let (_, ids) = prompt(&tok);
        let a = aug3(1.0, 0.0, 1.0);
        for &i in &ids {
            assert!(a.is_prompt_word(i));
        }
        assert!(!a.is_prompt_word(0), "pad is not a candidate token");
        let all: Vec<u32> = (0..50)
            .flat_map(|t| a.prefixes(3, t, 8))
            .flatten()
            .flatten()
            .collect();
        assert!(all.len() > 100);
        assert!(all.iter().all(|i| ids.contains(i)), "{all:?}");
        // A share of 0 draws exactly what an augmenter without the option draws.
        let none = Augmenter::new(
            PromptAugment {
                share: 0.6,
                max_tokens: 48,
                words_share: 0.3,
                prompt_words_share: 0.0,
                worst_of: 1,
                mixed: None,
                consistency: 0.0,
                pool: None,
            },
            &tok,
            tok.vocab_size(),
            [],
        )
        .unwrap();
        let with = aug3(0.6, 0.3, 0.0);
        for t in 0..20 {
            assert_eq!(none.prefixes(9, t, 16), with.prefixes(9, t, 16));
        }
        // Mixed: about a third of the prefixes are prompt words.
        let m = aug3(1.0, 0.3, 0.3);
        let pw = share_of_prefixes_within(&m, |i| m.is_prompt_word(i));
        assert!((0.25..0.35).contains(&pw), "{pw}");
    }

    #[test]
    fn mixed_prefixes_put_prompt_tokens_among_random_ones_at_their_rate() {
        let tok = fixture_tokenizer();
        let (p, ids) = prompt(&tok);
        let mixed = |share: f64, rate: f64| {
            let mut c = aug3(1.0, 0.0, 0.0).config;
            c.mixed = Some(MixedPrefixes { share, rate });
            Augmenter::new(c, &tok, tok.vocab_size(), [&p]).unwrap()
        };
        let tokens = |a: &Augmenter| -> Vec<u32> {
            (0..100)
                .flat_map(|t| a.prefixes(4, t, 16))
                .flatten()
                .flatten()
                .collect()
        };
        // Rate 1: prompt tokens only; rate 0: never one (the fixture's prompt tokens are 3 of
        // many candidate tokens, so a random token is rarely one of them).
        assert!(tokens(&mixed(1.0, 1.0)).iter().all(|i| ids.contains(i)));
        let none = tokens(&mixed(1.0, 0.0));
        let hits = none.iter().filter(|i| ids.contains(i)).count() as f64;
        assert!(hits / (none.len() as f64) < 0.05, "{hits}");
        // Rate 1/4: about a quarter of the tokens are the prompt's, and they share prefixes
        // with random ones.
        let a = mixed(1.0, 0.25);
        let all = tokens(&a);
        let share = all.iter().filter(|i| ids.contains(i)).count() as f64 / all.len() as f64;
        assert!((0.22..0.30).contains(&share), "{share}");
        let prefixes: Vec<Vec<u32>> = (0..100)
            .flat_map(|t| a.prefixes(4, t, 16))
            .flatten()
            .collect();
        assert!(prefixes
            .iter()
            .any(|p| { p.iter().any(|i| ids.contains(i)) && p.iter().any(|i| !ids.contains(i)) }));
        // A share of 0.4 beside words 0.3: the rest stay random tokens.
        let mut c = aug3(1.0, 0.3, 0.0).config;
        c.mixed = Some(MixedPrefixes {
            share: 0.4,
            rate: 1.0,
        });
        let b = Augmenter::new(c, &tok, tok.vocab_size(), [&p]).unwrap();
        let pw = share_of_prefixes_within(&b, |i| ids.contains(&i));
        assert!((0.35..0.45).contains(&pw), "{pw}");
        // Without the option, settings write no field; with it, they round-trip.
        assert!(!serde_json::to_string(&aug3(1.0, 0.3, 0.0).config)
            .unwrap()
            .contains("mixed"));
        let j = serde_json::to_string(&b.config).unwrap();
        assert_eq!(serde_json::from_str::<PromptAugment>(&j).unwrap(), b.config);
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
    fn candidates_lead_with_the_single_draw_and_add_their_own_stream() {
        let mut a = aug3(0.7, 0.3, 0.0);
        let single = a.prefixes(5, 11, 16);
        // worst_of 1: one candidate per prefixed sample, the single draw itself.
        let one = a.candidates(5, 11, 16);
        assert_eq!(
            one,
            single
                .iter()
                .map(|p| p.clone().map(|p| vec![p]))
                .collect::<Vec<_>>()
        );
        a.config.worst_of = 4;
        let four = a.candidates(5, 11, 16);
        assert_eq!(four, a.candidates(5, 11, 16), "seeded");
        assert_ne!(four, a.candidates(5, 12, 16), "per step");
        let mut distinct = 0;
        for (s, c) in single.iter().zip(&four) {
            match (s, c) {
                (None, None) => {}
                (Some(p), Some(c)) => {
                    assert_eq!(c.len(), 4);
                    assert_eq!(&c[0], p, "the first candidate is the single draw");
                    distinct += usize::from(c[1..].iter().any(|q| q != p));
                    assert!(c.iter().flatten().all(|&i| a.is_token(i) || a.is_word(i)));
                }
                _ => panic!("the clean samples are the same: {s:?} {c:?}"),
            }
        }
        assert!(distinct > 0);
        // The extra draws do not move the single draws of other steps.
        assert_eq!(
            a.prefixes(5, 12, 16),
            aug3(0.7, 0.3, 0.0).prefixes(5, 12, 16)
        );
        // Settings written before the option read as one draw, and one draw writes no field.
        let old: PromptAugment = serde_json::from_str(
            r#"{"share":0.8,"max_tokens":48,"words_share":0.3,"prompt_words_share":0.3}"#,
        )
        .unwrap();
        assert_eq!(old.worst_of, 1);
        assert_eq!(old.consistency, 0.0);
        assert!(!serde_json::to_string(&old).unwrap().contains("worst_of"));
        assert!(!serde_json::to_string(&old).unwrap().contains("consistency"));
        assert!(serde_json::to_string(&a.config)
            .unwrap()
            .contains("\"worst_of\":4"));
    }

    #[test]
    fn settings_saved_before_prompt_words_existed_still_read() {
        // A training state written before the option holds no `prompt_words_share`.
        let old: PromptAugment =
            serde_json::from_str(r#"{"share":0.8,"max_tokens":48,"words_share":0.3}"#).unwrap();
        assert_eq!(old.prompt_words_share, 0.0);
        assert_eq!(
            old,
            PromptAugment {
                share: 0.8,
                max_tokens: 48,
                words_share: 0.3,
                prompt_words_share: 0.0,
                worst_of: 1,
                mixed: None,
                consistency: 0.0,
                pool: None,
            }
        );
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
    fn pool_prefixes_are_drawn_whole_at_their_share_and_leave_other_draws_alone() {
        let tok = fixture_tokenizer();
        let (p, ids) = prompt(&tok);
        let pool = vec![vec![ids[0], ids[1], ids[2]], vec![ids[2]; 40]];
        let with = |share: f64| {
            let mut c = aug3(1.0, 0.3, 0.0).config;
            c.pool = Some(PrefixPool {
                share,
                prefixes: pool.clone(),
            });
            Augmenter::new(c, &tok, tok.vocab_size(), [&p]).unwrap()
        };
        // All pool: every prefix is one of the pool's, whole, and both are drawn.
        let mut c = aug3(1.0, 0.0, 0.0).config;
        c.pool = Some(PrefixPool {
            share: 1.0,
            prefixes: pool.clone(),
        });
        let all = Augmenter::new(c, &tok, tok.vocab_size(), [&p]).unwrap();
        let drawn: Vec<Vec<u32>> = (0..20)
            .flat_map(|t| all.prefixes(4, t, 8))
            .flatten()
            .collect();
        assert_eq!(drawn.len(), 160);
        assert!(drawn.iter().all(|d| pool.contains(d)), "{drawn:?}");
        let first = drawn.iter().filter(|d| **d == pool[0]).count();
        assert!((50..=110).contains(&first), "{first} of 160 the first");
        // A share of 0.3: about that share of prefixes (all 40-token prefixes of the second
        // entry here, which random draws of that length would not repeat).
        let a = with(0.3);
        let n: Vec<Vec<u32>> = (0..200)
            .flat_map(|t| a.prefixes(2, t, 16))
            .flatten()
            .collect();
        let from_pool = n.iter().filter(|d| pool.contains(d)).count() as f64 / n.len() as f64;
        assert!((from_pool - 0.3).abs() < 0.05, "{from_pool}");
        // A share of 0 draws what an augmenter without a pool draws, draw for draw.
        let none = aug3(1.0, 0.3, 0.0);
        let zero = with(0.0);
        for t in 0..20 {
            assert_eq!(none.prefixes(9, t, 16), zero.prefixes(9, t, 16));
            assert_eq!(none.candidates(9, t, 16), zero.candidates(9, t, 16));
        }
        // The pool is part of the saved settings, and a config without it reads as before.
        let c = with(0.3).config;
        let back: PromptAugment =
            serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        assert!(!serde_json::to_string(&none.config)
            .unwrap()
            .contains("pool"));
    }

    #[test]
    fn bad_pools_are_named() {
        let tok = fixture_tokenizer();
        let (p, ids) = prompt(&tok);
        let rows = tok.vocab_size();
        for (share, prefixes, want) in [
            (0.3, vec![], "pool is empty"),
            (1.3, vec![vec![ids[0]]], "share of pool prefixes"),
            (0.8, vec![vec![ids[0]]], "add up to more than 1"),
            (
                0.3,
                vec![vec![ids[0]], vec![]],
                "pool prefix 2 has 0 tokens",
            ),
            (0.3, vec![vec![ids[0]; 600]], "pool prefix 1 has 600 tokens"),
            (0.3, vec![vec![ids[0], rows as u32]], "outside the policy's"),
        ] {
            let mut c = aug3(1.0, 0.3, 0.0).config;
            c.pool = Some(PrefixPool { share, prefixes });
            let e = Augmenter::new(c, &tok, rows, [&p]).unwrap_err();
            assert!(e.to_string().contains(want), "{e}");
        }
    }

    #[test]
    fn bad_settings_are_named() {
        let tok = fixture_tokenizer();
        let (p, _) = prompt(&tok);
        for (share, max, words, pw, want) in [
            (1.5, 48, 0.5, 0.0, "share of prefixed samples"),
            (f64::NAN, 48, 0.5, 0.0, "share of prefixed samples"),
            (0.5, 0, 0.5, 0.0, "longest prefix"),
            (0.5, 100_000, 0.5, 0.0, "longest prefix"),
            (0.5, 48, -0.1, 0.0, "share of word prefixes"),
            (0.5, 48, 0.5, -0.1, "share of prompt-word prefixes"),
            (0.5, 48, 0.6, 0.5, "add up to more than 1"),
        ] {
            let c = PromptAugment {
                share,
                max_tokens: max,
                words_share: words,
                prompt_words_share: pw,
                worst_of: 1,
                mixed: None,
                consistency: 0.0,
                pool: None,
            };
            let e = Augmenter::new(c, &tok, tok.vocab_size(), [&p]).unwrap_err();
            assert!(e.to_string().contains(want), "{e}");
        }
        for (m, want) in [
            (
                MixedPrefixes {
                    share: 1.2,
                    rate: 0.25,
                },
                "share of mixed prefixes",
            ),
            (
                MixedPrefixes {
                    share: 0.5,
                    rate: -1.0,
                },
                "rate of prompt tokens",
            ),
            (
                MixedPrefixes {
                    share: 0.6,
                    rate: 0.25,
                },
                "add up to more than 1",
            ),
        ] {
            let mut c = aug3(0.5, 0.5, 0.0).config;
            c.mixed = Some(m);
            let e = Augmenter::new(c, &tok, tok.vocab_size(), [&p]).unwrap_err();
            assert!(e.to_string().contains(want), "{e}");
        }
        // Mixed prefixes asked for, but the prompts hold no tokens.
        let mut c = aug3(0.5, 0.0, 0.0).config;
        c.mixed = Some(MixedPrefixes {
            share: 0.5,
            rate: 0.25,
        });
        let e = Augmenter::new(c, &tok, tok.vocab_size(), []).unwrap_err();
        assert!(e.to_string().contains("no word tokens"), "{e}");
        // Prompt words asked for, but the prompts hold none.
        let c = PromptAugment {
            share: 0.5,
            max_tokens: 8,
            words_share: 0.0,
            prompt_words_share: 0.5,
            worst_of: 1,
            mixed: None,
            consistency: 0.0,
            pool: None,
        };
        let e = Augmenter::new(c, &tok, tok.vocab_size(), []).unwrap_err();
        assert!(e.to_string().contains("no word tokens"), "{e}");
        for n in [0, MAX_WORST_OF + 1] {
            let c = PromptAugment {
                share: 0.5,
                max_tokens: 8,
                words_share: 0.5,
                prompt_words_share: 0.0,
                worst_of: n,
                mixed: None,
                consistency: 0.0,
                pool: None,
            };
            let e = Augmenter::new(c, &tok, tok.vocab_size(), [&p]).unwrap_err();
            assert!(e.to_string().contains("the worst of 1 to 64 draws"), "{e}");
        }
        for w in [-0.5, f64::NAN, MAX_CONSISTENCY * 2.0] {
            let mut c = aug3(0.5, 0.5, 0.0).config;
            c.consistency = w;
            let e = Augmenter::new(c, &tok, tok.vocab_size(), [&p]).unwrap_err();
            assert!(e.to_string().contains("consistency weight"), "{e}");
        }
    }
}
