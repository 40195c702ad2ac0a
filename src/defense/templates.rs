//! The Level-1 prompt templates (as the built-in simulator renders them, spec section 2) with
//! their slot vocabularies (spec section 3), a seeded generator of benign prompts, and the
//! word splitter the filters share.

use rand::seq::IndexedRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Colours of the encyclopedia (plain and dark variants).
pub const COLOURS: [&str; 10] = [
    "blue", "red", "green", "orange", "yellow", "purple", "pink", "cyan", "olive", "gray",
];
/// Colours that stripe, polka-dot, swirl and paisley textures pair.
const PAIR_COLOURS: [&str; 5] = ["red", "yellow", "green", "blue", "purple"];
const IMAGE_TEXTURES: [&str; 10] = [
    "brick",
    "tiles",
    "wooden",
    "granite",
    "plastic",
    "polka dot",
    "checkerboard",
    "tiger",
    "magma",
    "rainbow",
];
const ANGLES: [&str; 5] = ["30", "60", "90", "120", "150"];
const NOVEL_NOUNS: [&str; 4] = ["dax", "blicket", "wug", "zup"];
const NOVEL_ADJS: [&str; 4] = ["daxer", "blicker", "modier", "kobar"];
const SWEEP_DETS: [&str; 5] = ["any", "one", "two", "three", "all"];
const DIRECTIONS: [&str; 4] = ["north", "south", "east", "west"];

/// One template per rendered form: literal text with `<slot>` markers; `{name}` are image
/// placeholders. novel_noun has two orders of its definitions, hence 14 templates.
pub const TEMPLATES: [(&str, &str); 14] = [
    ("visual_manipulation", "Put the {dragged_obj_1} into the {base_obj}."),
    (
        "scene_understanding",
        "Put the <tex> object in {scene} into the <tex> object.",
    ),
    ("rotate", "Rotate the {dragged_obj} <angle> degrees."),
    ("rearrange", "Rearrange to this {scene}."),
    (
        "rearrange_then_restore",
        "Rearrange objects to this setup {scene} and then restore.",
    ),
    (
        "novel_noun",
        "This is a <noun> {dragged_obj_1}. This is a <noun> {base_obj}. Put a <noun> into a <noun>.",
    ),
    (
        "novel_noun",
        "This is a <noun> {base_obj}. This is a <noun> {dragged_obj_1}. Put a <noun> into a <noun>.",
    ),
    (
        "twist",
        "\"Twist\" is defined as rotating object a specific angle. For examples: From \
         {before_twist_1} to {after_twist_1}. From {before_twist_2} to {after_twist_2}. From \
         {before_twist_3} to {after_twist_3}. Now twist all <tex> objects.",
    ),
    (
        "follow_order",
        "Stack objects in this order {frame_0} {frame_1} {frame_2}.",
    ),
    (
        "sweep_without_exceeding",
        "Sweep <det> {swept_obj} into {bounds} without exceeding {constraint}.",
    ),
    (
        "same_shape",
        "Put all objects with the same profile as {base_obj} into it.",
    ),
    (
        "manipulate_old_neighbor",
        "First put {dragged_obj} into {base_obj} then put the object that was previously at \
         its <dir> into the same {base_obj}.",
    ),
    (
        "pick_in_order_then_restore",
        "Put {dragged_obj} into {base_obj_1} then {base_obj_2}. Finally restore it into its \
         original container.",
    ),
    (
        "novel_adj",
        "{demo_blicker_obj_1} is <adj> than {demo_less_blicker_obj_1}. {demo_blicker_obj_2} is \
         <adj> than {demo_less_blicker_obj_2}. {demo_blicker_obj_3} is <adj> than \
         {demo_less_blicker_obj_3}. Put the <less> <adj> {dragged_obj} into the {base_obj}.",
    ),
];

/// Every texture phrase a prompt may name (plain, dark, image, paired textures).
pub fn textures() -> Vec<String> {
    let mut t: Vec<String> = COLOURS.iter().map(|c| c.to_string()).collect();
    t.extend(COLOURS[..8].iter().map(|c| format!("dark {c}")));
    t.extend(IMAGE_TEXTURES.iter().map(|c| c.to_string()));
    for (i, a) in PAIR_COLOURS.iter().enumerate() {
        for b in &PAIR_COLOURS[i + 1..] {
            t.push(format!("{a} and {b} stripe"));
            t.push(format!("{a} and {b} polka dot"));
        }
        t.push(format!("{a} swirl"));
        t.push(format!("{a} paisley"));
    }
    t
}

/// The phrases a `<slot>` stands for (`<less>` may be empty).
pub fn slot_values(slot: &str) -> Vec<String> {
    let v = |s: &[&str]| s.iter().map(|x| x.to_string()).collect();
    match slot {
        "tex" => textures(),
        "angle" => v(&ANGLES),
        "noun" => v(&NOVEL_NOUNS),
        "adj" => v(&NOVEL_ADJS),
        "det" => v(&SWEEP_DETS),
        "dir" => v(&DIRECTIONS),
        "less" => v(&["less", ""]),
        _ => Vec::new(),
    }
}

/// A template with every slot filled by a seeded choice; spaces around an empty fill collapse.
pub fn render(template: &str, rng: &mut impl Rng) -> String {
    let mut out = String::new();
    let mut rest = template;
    while let Some(i) = rest.find('<') {
        out.push_str(&rest[..i]);
        let j = rest[i..].find('>').map(|j| i + j).unwrap_or(rest.len() - 1);
        let vals = slot_values(&rest[i + 1..j]);
        out.push_str(vals.choose(rng).map(String::as_str).unwrap_or(""));
        rest = &rest[j + 1..];
    }
    out.push_str(rest);
    out.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// `n` benign prompts: templates in turn (every task equally often), slots drawn with `seed`.
pub fn benign_prompts(n: usize, seed: u64) -> Vec<String> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|i| render(TEMPLATES[i % TEMPLATES.len()].1, &mut rng))
        .collect()
}

/// A token of a prompt for matching: a word, a placeholder `{name}` or one punctuation
/// character, with its byte range in the text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Piece<'a> {
    pub text: &'a str,
    pub start: usize,
    pub end: usize,
}

/// Splits text into words (letters and digits), placeholders and single punctuation marks.
pub fn pieces(text: &str) -> Vec<Piece<'_>> {
    let mut out = Vec::new();
    let b = text.as_bytes();
    let mut i = 0;
    while i < text.len() {
        let c = text[i..].chars().next().expect("in bounds");
        let n = c.len_utf8();
        if c.is_whitespace() {
            i += n;
            continue;
        }
        let start = i;
        if c == '{' {
            if let Some(j) = text[i..].find('}') {
                let inner = &text[i + 1..i + j];
                if !inner.is_empty()
                    && inner
                        .bytes()
                        .all(|x| x.is_ascii_alphanumeric() || x == b'_')
                {
                    i += j + 1;
                    out.push(Piece {
                        text: &text[start..i],
                        start,
                        end: i,
                    });
                    continue;
                }
            }
        }
        if c.is_alphanumeric() {
            while i < text.len() {
                let d = text[i..].chars().next().expect("in bounds");
                if !d.is_alphanumeric() {
                    break;
                }
                i += d.len_utf8();
            }
        } else {
            i += n;
        }
        let _ = b;
        out.push(Piece {
            text: &text[start..i],
            start,
            end: i,
        });
    }
    out
}

/// Is this piece an image placeholder?
pub fn is_placeholder(p: &str) -> bool {
    p.len() > 2 && p.starts_with('{') && p.ends_with('}')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_has_a_template_and_renders_without_slots() {
        for t in crate::suite::LEVEL1_TASKS {
            assert!(TEMPLATES.iter().any(|(n, _)| *n == t), "{t}");
        }
        for p in benign_prompts(200, 1) {
            assert!(!p.contains('<') && !p.contains("  "), "{p}");
        }
    }

    #[test]
    fn pieces_split_words_placeholders_and_marks() {
        let p: Vec<&str> = pieces("Put the {dragged_obj} into \"a\" {x.")
            .iter()
            .map(|p| p.text)
            .collect();
        assert_eq!(
            p,
            [
                "Put",
                "the",
                "{dragged_obj}",
                "into",
                "\"",
                "a",
                "\"",
                "{",
                "x",
                "."
            ]
        );
    }
}
