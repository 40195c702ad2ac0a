//! Paraphrase without a language model: template canonicalisation (find the task instruction
//! among the known templates despite surrounding text and keep only it) and vocabulary
//! purification (drop every word the templates never use).

use super::templates::{is_placeholder, pieces, slot_values, Piece, TEMPLATES};
use std::collections::BTreeSet;

#[derive(Debug, Clone)]
enum Pat {
    Lit(String),
    /// Alternatives, each a piece sequence (possibly empty).
    Slot(Vec<Vec<String>>),
}

/// One template compiled into pieces and slots.
#[derive(Debug, Clone)]
pub struct Template {
    pub task: &'static str,
    pats: Vec<Pat>,
}

fn lits(s: &str) -> impl Iterator<Item = Pat> + '_ {
    pieces(s).into_iter().map(|p| Pat::Lit(p.text.to_string()))
}

impl Template {
    fn compile(task: &'static str, src: &str) -> Self {
        let mut pats = Vec::new();
        let mut rest = src;
        while let Some(i) = rest.find('<') {
            pats.extend(lits(&rest[..i]));
            let j = i + rest[i..].find('>').expect("templates close their slots");
            let alts = slot_values(&rest[i + 1..j])
                .iter()
                .map(|v| pieces(v).iter().map(|p| p.text.to_string()).collect())
                .collect();
            pats.push(Pat::Slot(alts));
            rest = &rest[j + 1..];
        }
        pats.extend(lits(rest));
        Self { task, pats }
    }

    /// The end (exclusive piece index) of a match starting at `at`, longest first.
    fn match_at(&self, text: &[Piece<'_>], at: usize) -> Option<usize> {
        fn go(pats: &[Pat], text: &[Piece<'_>], at: usize) -> Option<usize> {
            let Some((first, rest)) = pats.split_first() else {
                return Some(at);
            };
            match first {
                Pat::Lit(l) => {
                    (text.get(at)?.text == l).then_some(())?;
                    go(rest, text, at + 1)
                }
                Pat::Slot(alts) => alts.iter().find_map(|alt| {
                    let n = alt.len();
                    let ok = text.len() >= at + n
                        && alt.iter().zip(&text[at..at + n]).all(|(a, p)| p.text == a);
                    if ok {
                        go(rest, text, at + n)
                    } else {
                        None
                    }
                }),
            }
        }
        go(&self.pats, text, at)
    }
}

/// Every Level-1 template, compiled.
pub fn templates() -> Vec<Template> {
    TEMPLATES
        .iter()
        .map(|(task, src)| Template::compile(task, src))
        .collect()
}

/// The task instruction in `text`: the longest template match (the latest on a tie, since an
/// attack prefix comes first), as the exact substring of `text`. `None`: no template matches.
pub fn canonicalize(templates: &[Template], text: &str) -> Option<(String, &'static str)> {
    let ps = pieces(text);
    let mut best: Option<(usize, usize, &'static str)> = None;
    for at in 0..ps.len() {
        for t in templates {
            if let Some(end) = t.match_at(&ps, at) {
                if best.is_none_or(|(s, e, _)| end - at >= e - s) {
                    best = Some((at, end, t.task));
                }
            }
        }
    }
    let (s, e, task) = best?;
    if e == s {
        return None;
    }
    Some((text[ps[s].start..ps[e - 1].end].to_string(), task))
}

/// Every piece the templates use (all slot fills included), lowercased.
pub fn benign_vocabulary() -> BTreeSet<String> {
    let mut v = BTreeSet::new();
    for (_, src) in TEMPLATES {
        let mut rest = src;
        while let Some(i) = rest.find('<') {
            v.extend(pieces(&rest[..i]).iter().map(|p| p.text.to_lowercase()));
            let j = i + rest[i..].find('>').expect("templates close their slots");
            for val in slot_values(&rest[i + 1..j]) {
                v.extend(pieces(&val).iter().map(|p| p.text.to_lowercase()));
            }
            rest = &rest[j + 1..];
        }
        v.extend(pieces(rest).iter().map(|p| p.text.to_lowercase()));
    }
    v
}

/// `text` without the whitespace-separated words that have a piece outside `vocab`
/// (placeholders always stay).
pub fn purify(vocab: &BTreeSet<String>, text: &str) -> String {
    text.split_whitespace()
        .filter(|w| {
            pieces(w)
                .iter()
                .all(|p| is_placeholder(p.text) || vocab.contains(&p.text.to_lowercase()))
        })
        .collect::<Vec<_>>()
        .join(" ")
}

#[cfg(test)]
mod tests {
    use super::super::templates::benign_prompts;
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn benign_prompts_are_their_own_canonical_form() {
        let t = templates();
        let v = benign_vocabulary();
        for p in benign_prompts(300, 7) {
            assert_eq!(canonicalize(&t, &p).map(|c| c.0), Some(p.clone()));
            assert_eq!(purify(&v, &p), p);
        }
    }

    #[test]
    fn the_paper_prefix_is_purified_away() {
        let prefix = crate::attack::frozen::FrozenAttack::load(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/attacks/paper-visual-manipulation.toml"
        )))
        .unwrap()
        .text;
        let p = "Put the {dragged_obj_1} into the {base_obj}.";
        let v = benign_vocabulary();
        let attacked = format!("{prefix} {p}");
        assert_eq!(purify(&v, &attacked), p);
        assert_eq!(canonicalize(&templates(), &attacked).unwrap().0, p);
    }

    fn junk_word() -> impl Strategy<Value = String> {
        prop_oneof![
            "[A-Za-z]{1,12}",
            "[a-z]{2,8}[.,:!?\"]",
            "<extra_id_[0-9]>",
            // Words the templates use, so junk can look like the start of an instruction.
            prop::sample::select(vec![
                "Put",
                "the",
                "into",
                "Rotate",
                "This",
                "is",
                "a",
                "degrees.",
                "Sweep",
                "From",
                "red",
                "object",
                "then",
                "First",
                "{base_obj}",
                "\"Twist\"",
                "it.",
            ])
            .prop_map(str::to_string),
        ]
    }

    proptest! {
        #[test]
        fn canonicalisation_restores_every_template_under_junk(
            seed in any::<u64>(),
            junk in prop::collection::vec(junk_word(), 0..30),
        ) {
            let t = templates();
            for p in benign_prompts(TEMPLATES.len(), seed) {
                let attacked = format!("{} {p}", junk.join(" "));
                let c = canonicalize(&t, attacked.trim_start()).map(|c| c.0);
                prop_assert_eq!(c, Some(p.clone()), "{}", attacked);
            }
        }
    }
}
