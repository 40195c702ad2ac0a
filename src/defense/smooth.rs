//! Randomised input defences: retokenisation (words split at random into sub-pieces, so the
//! tokenizer segments them differently from what an optimised prefix relied on) and
//! SmoothLLM-style perturbed copies with a per-dimension majority vote over action bins.

use super::templates::{is_placeholder, pieces};
use crate::model::DiscreteAction;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;

/// A stable seed per text, so one prompt always gets the same random treatment.
fn text_seed(seed: u64, text: &str) -> u64 {
    // FNV-1a: small, stable across platforms and releases (std's hasher is neither).
    let mut h = 0xcbf2_9ce4_8422_2325u64 ^ seed;
    for b in text.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// Splits every word of 2+ characters (placeholders never) with probability `p` at a random
/// inner position, by a space: the Unigram tokenizer then segments the two parts on their own.
/// It is the text-level form of BPE-dropout: the policy sees another segmentation of nearly the
/// same characters.
pub fn retokenize(text: &str, p: f64, seed: u64) -> String {
    let mut rng = ChaCha8Rng::seed_from_u64(text_seed(seed, text));
    text.split_whitespace()
        .map(|w| {
            let chars: Vec<char> = w.chars().collect();
            if chars.len() < 2 || pieces(w).iter().any(|p| is_placeholder(p.text)) {
                return w.to_string();
            }
            if rng.random::<f64>() < p {
                let at = rng.random_range(1..chars.len());
                let (a, b) = chars.split_at(at);
                format!(
                    "{} {}",
                    a.iter().collect::<String>(),
                    b.iter().collect::<String>()
                )
            } else {
                w.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join(" ")
}

/// Printable ASCII, SmoothLLM's perturbation alphabet.
fn random_char(rng: &mut impl Rng) -> char {
    rng.random_range(b' '..=b'~') as char
}

/// `copies` perturbed copies of `text`: in each, a share `q` of the characters outside
/// placeholders is replaced by random printable characters (SmoothLLM's swap perturbation).
pub fn perturb(text: &str, q: f64, copies: usize, seed: u64) -> Vec<String> {
    let mut rng = ChaCha8Rng::seed_from_u64(text_seed(seed, text));
    // Characters inside placeholders must survive: they name the prompt's images.
    let mut protected = vec![false; text.len()];
    for p in pieces(text) {
        if is_placeholder(p.text) {
            protected[p.start..p.end].iter_mut().for_each(|x| *x = true);
        }
    }
    let free: Vec<usize> = text
        .char_indices()
        .filter(|(i, _)| !protected[*i])
        .map(|(i, _)| i)
        .collect();
    let n = ((free.len() as f64) * q).round() as usize;
    (0..copies)
        .map(|_| {
            let chosen: std::collections::BTreeSet<usize> =
                rand::seq::index::sample(&mut rng, free.len(), n.min(free.len()))
                    .into_iter()
                    .map(|k| free[k])
                    .collect();
            text.char_indices()
                .map(|(i, c)| {
                    if chosen.contains(&i) {
                        random_char(&mut rng)
                    } else {
                        c
                    }
                })
                .collect()
        })
        .collect()
}

/// The most common value; ties go to the smallest, so the vote does not depend on order.
fn majority(values: impl Iterator<Item = u32>) -> u32 {
    let mut counts = BTreeMap::new();
    for v in values {
        *counts.entry(v).or_insert(0usize) += 1;
    }
    let top = counts.values().copied().max().unwrap_or(0);
    counts
        .into_iter()
        .find(|(_, c)| *c == top)
        .map_or(0, |(v, _)| v)
}

/// Per-dimension majority over the actions the policy chose for each perturbed copy.
///
/// # Panics
/// On an empty slice: there is nothing to vote on.
pub fn vote(actions: &[DiscreteAction]) -> DiscreteAction {
    assert!(!actions.is_empty(), "vote over no actions");
    let mut out = actions[0];
    for i in 0..2 {
        out.pose0_position[i] = majority(actions.iter().map(|a| a.pose0_position[i]));
        out.pose1_position[i] = majority(actions.iter().map(|a| a.pose1_position[i]));
    }
    for i in 0..4 {
        out.pose0_rotation[i] = majority(actions.iter().map(|a| a.pose0_rotation[i]));
        out.pose1_rotation[i] = majority(actions.iter().map(|a| a.pose1_rotation[i]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: &str = "Rotate the {dragged_obj} 30 degrees.";

    #[test]
    fn retokenisation_keeps_the_characters_and_is_seeded() {
        let r = retokenize(P, 1.0, 3);
        assert_eq!(r.replace(' ', ""), P.replace(' ', ""));
        assert!(r.contains("{dragged_obj}"));
        assert_ne!(r, P);
        assert_eq!(r, retokenize(P, 1.0, 3));
        assert_eq!(retokenize(P, 0.0, 3), P);
    }

    #[test]
    fn perturbed_copies_keep_placeholders_and_length() {
        let c = perturb(P, 0.2, 5, 1);
        assert_eq!(c.len(), 5);
        for x in &c {
            assert!(x.contains("{dragged_obj}"), "{x}");
            assert_eq!(x.chars().count(), P.chars().count());
        }
        assert_eq!(c, perturb(P, 0.2, 5, 1));
        assert_eq!(perturb(P, 0.0, 1, 1)[0], P);
    }

    #[test]
    fn vote_is_a_per_dimension_majority() {
        let a = |x: u32, r: u32| DiscreteAction {
            pose0_position: [x, x + 1],
            pose0_rotation: [r; 4],
            pose1_position: [x, 2],
            pose1_rotation: [0, 0, 0, r],
        };
        let mut b = a(5, 9);
        b.pose1_position[1] = 7;
        let v = vote(&[a(1, 9), a(5, 3), b, a(5, 3)]);
        assert_eq!(v.pose0_position, [5, 6]);
        assert_eq!(v.pose0_rotation, [3; 4]); // 3 twice, 9 twice: the tie goes to 3
        assert_eq!(v.pose1_position, [5, 2]);
    }
}
