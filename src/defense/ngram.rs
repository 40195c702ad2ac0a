//! A character n-gram language model with interpolated Witten-Bell smoothing. Characters, not
//! words: an adversarial prefix is mostly glued-together sub-words that no word list holds, and
//! a character model scores those by how English-like they look instead of one "unknown".

use std::collections::HashMap;

/// Start-of-text padding (never in real text).
const BOS: char = '\u{2}';
/// What every image placeholder becomes before scoring: one symbol, never scored itself.
pub const PLACEHOLDER_MARK: char = '#';

#[derive(Debug, Clone, Default)]
struct Counts {
    total: u32,
    next: HashMap<char, u32>,
}

/// Counts of contexts of length 0..order-1.
#[derive(Debug, Clone)]
pub struct CharNgram {
    order: usize,
    /// Indexed by context length; key: the context string.
    tables: Vec<HashMap<String, Counts>>,
    /// Alphabet size of the uniform base distribution (seen characters + 1 for unseen).
    vocab: usize,
}

impl CharNgram {
    pub fn train<'a>(order: usize, texts: impl IntoIterator<Item = &'a str>) -> Self {
        let order = order.max(1);
        let mut tables = vec![HashMap::<String, Counts>::new(); order];
        let mut alphabet = std::collections::HashSet::new();
        for t in texts {
            let chars: Vec<char> = std::iter::repeat_n(BOS, order - 1)
                .chain(t.chars())
                .collect();
            for i in order - 1..chars.len() {
                let c = chars[i];
                alphabet.insert(c);
                for (k, table) in tables.iter_mut().enumerate() {
                    let ctx: String = chars[i - k..i].iter().collect();
                    let e = table.entry(ctx).or_default();
                    e.total += 1;
                    *e.next.entry(c).or_default() += 1;
                }
            }
        }
        Self {
            order,
            tables,
            vocab: alphabet.len() + 1,
        }
    }

    pub fn order(&self) -> usize {
        self.order
    }

    /// P(c | ctx), ctx the preceding characters (only the last order-1 are read).
    pub fn prob(&self, ctx: &[char], c: char) -> f64 {
        let mut p = 1.0 / self.vocab as f64;
        for k in 0..self.order {
            if k > ctx.len() {
                break;
            }
            let key: String = ctx[ctx.len() - k..].iter().collect();
            let Some(e) = self.tables[k].get(&key) else {
                break; // a longer context is unseen too
            };
            let types = e.next.len() as f64;
            let n = e.total as f64;
            let seen = *e.next.get(&c).unwrap_or(&0) as f64;
            p = (seen + types * p) / (n + types);
        }
        p
    }

    /// Negative log-probability (nats) of every character of `text`, in order.
    pub fn char_nll(&self, text: &str) -> Vec<f64> {
        let chars: Vec<char> = std::iter::repeat_n(BOS, self.order - 1)
            .chain(text.chars())
            .collect();
        (self.order - 1..chars.len())
            .map(|i| -self.prob(&chars[i + 1 - self.order..i], chars[i]).ln())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn probabilities_sum_to_one() {
        let m = CharNgram::train(3, ["put the bowl", "put the block into the bowl"]);
        let ctx: Vec<char> = "th".chars().collect();
        let alphabet: std::collections::HashSet<char> = "put the bowl block into".chars().collect();
        let seen: f64 = alphabet.iter().map(|c| m.prob(&ctx, *c)).sum();
        // The rest of the mass is the unseen-character share of the base distribution.
        let unseen = m.prob(&ctx, 'Z');
        assert!((seen + unseen - 1.0).abs() < 1e-9, "{}", seen + unseen);
    }

    #[test]
    fn familiar_text_scores_lower() {
        let m = CharNgram::train(4, ["put the bowl into the frame", "rotate the block"]);
        let mean = |t: &str| m.char_nll(t).iter().sum::<f64>() / t.len() as f64;
        assert!(mean("put the block into the bowl") < mean("xqzv wkrp jjfh"));
    }
}
