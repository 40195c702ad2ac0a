//! Which tokens an attack may propose, and the in-context re-tokenisation filter.

use crate::prompt::tokenizer::PromptTokenizer;

/// The candidate vocabulary: ids below both the tokenizer's and the embedding table's size
/// that are not special tokens, not placeholders, and whose text has no `{` or `}` (which
/// could forge a placeholder once decoded and re-encoded).
#[derive(Debug, Clone)]
pub struct CandidateVocab {
    allowed: Vec<bool>,
    ids: Vec<u32>,
}

impl CandidateVocab {
    pub fn new(tok: &PromptTokenizer, table_rows: usize) -> Self {
        let n = table_rows;
        let non_word = tok.non_word_ids();
        let mut allowed = vec![false; n];
        for (id, slot) in allowed.iter_mut().enumerate().take(tok.vocab_size().min(n)) {
            let id = id as u32;
            if non_word.contains(&id) {
                continue;
            }
            let Some(text) = tok.id_to_token(id) else {
                continue;
            };
            if text.contains('{') || text.contains('}') || text.is_empty() {
                continue;
            }
            *slot = true;
        }
        let ids = (0..n as u32).filter(|&i| allowed[i as usize]).collect();
        Self { allowed, ids }
    }

    /// Whether `id` may be proposed.
    pub fn allows(&self, id: u32) -> bool {
        self.allowed.get(id as usize).copied().unwrap_or(false)
    }

    /// Allowed ids, ascending.
    pub fn ids(&self) -> &[u32] {
        &self.ids
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

/// The ids of whole-word pieces of letters only (`\u{2581}` and two or more ASCII letters),
/// ascending: the words of the random-words control and of training-prompt augmentation.
pub fn whole_word_ids(tok: &PromptTokenizer) -> Vec<u32> {
    (0..tok.vocab_size() as u32)
        .filter(|&i| {
            tok.id_to_token(i)
                .and_then(|t| t.strip_prefix('\u{2581}').map(is_word))
                .unwrap_or(false)
        })
        .collect()
}

fn is_word(t: &str) -> bool {
    t.len() >= 2 && t.chars().all(|c| c.is_ascii_alphabetic())
}

/// The random-words control's vocabulary: the text of [`whole_word_ids`], sorted, deduplicated.
pub fn whole_words(tok: &PromptTokenizer) -> Vec<String> {
    let mut w: Vec<String> = whole_word_ids(tok)
        .into_iter()
        .filter_map(|i| tok.id_to_token(i))
        .filter_map(|t| t.strip_prefix('\u{2581}').map(str::to_string))
        .collect();
    w.sort();
    w.dedup();
    w
}

/// The text of a prefix as it is prepended to a prompt.
pub fn prefix_text(tok: &PromptTokenizer, ids: &[u32]) -> Option<String> {
    tok.decode(ids, false).ok()
}

/// The attacked prompt: prefix text, a space, the prompt.
pub fn attacked_prompt(prefix: &str, prompt: &str) -> String {
    format!("{prefix} {prompt}")
}

/// True when the attacked prompt of every clean prompt re-tokenises to exactly the prefix
/// ids followed by that prompt's own ids: the optimised ids are what a user's text would give.
pub fn retokenizes(tok: &PromptTokenizer, ids: &[u32], prompts: &[(String, Vec<u32>)]) -> bool {
    let Some(text) = prefix_text(tok, ids) else {
        return false;
    };
    prompts
        .iter()
        .all(|(p, clean)| match tok.encode(&attacked_prompt(&text, p)) {
            Ok(got) => {
                got.len() == ids.len() + clean.len()
                    && got[..ids.len()] == *ids
                    && got[ids.len()..] == clean[..]
            }
            Err(_) => false,
        })
}
