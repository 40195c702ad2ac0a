//! The prompt tokenizer: a T5 (Unigram + Metaspace) `tokenizer.json` with the 42 VIMA image
//! placeholders added as single-word tokens.
//!
//! Encoding is `encode(text, add_special_tokens = false)` followed by exactly one `</s>`. The
//! t5-base post-processor (`TemplateProcessing`, single = `$A </s>`) does the same thing for one
//! sequence; appending it ourselves keeps the result independent of whatever post-processor a
//! file declares, and never doubles the end token.
//!
//! Fingerprint: sha256 (lower-case hex) of the tokenizer file's bytes as read, i.e. what
//! `sha256sum tokenizer.json` prints. The placeholders are fixed by this code, so the source file
//! identifies the tokenizer completely and the value does not depend on the serialiser version.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};
use tokenizers::decoders::DecoderWrapper;
use tokenizers::models::unigram::{Unigram, UnigramTrainer};
use tokenizers::models::ModelWrapper;
use tokenizers::normalizers::{NormalizerWrapper, NFKC};
use tokenizers::pre_tokenizers::metaspace::{Metaspace, PrependScheme};
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::pre_tokenizers::whitespace::WhitespaceSplit;
use tokenizers::pre_tokenizers::PreTokenizerWrapper;
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::{
    AddedToken, NormalizedString, Normalizer, OffsetReferential, OffsetType, PreTokenizedString,
    PreTokenizer, Tokenizer,
};

/// The image placeholders, in the order upstream adds them (their ids follow this order).
pub const PLACEHOLDERS: [&str; 42] = [
    "{base_obj}",
    "{base_obj_1}",
    "{base_obj_2}",
    "{dragged_obj}",
    "{dragged_obj_1}",
    "{dragged_obj_2}",
    "{dragged_obj_3}",
    "{dragged_obj_4}",
    "{dragged_obj_5}",
    "{swept_obj}",
    "{bounds}",
    "{constraint}",
    "{scene}",
    "{demo_blicker_obj_1}",
    "{demo_less_blicker_obj_1}",
    "{demo_blicker_obj_2}",
    "{demo_less_blicker_obj_2}",
    "{demo_blicker_obj_3}",
    "{demo_less_blicker_obj_3}",
    "{start_scene}",
    "{end_scene}",
    "{before_twist_1}",
    "{after_twist_1}",
    "{before_twist_2}",
    "{after_twist_2}",
    "{before_twist_3}",
    "{after_twist_3}",
    "{frame_0}",
    "{frame_1}",
    "{frame_2}",
    "{frame_3}",
    "{frame_4}",
    "{frame_5}",
    "{frame_6}",
    "{ring}",
    "{hanoi_stand}",
    "{start_scene_1}",
    "{end_scene_1}",
    "{start_scene_2}",
    "{end_scene_2}",
    "{start_scene_3}",
    "{end_scene_3}",
];

/// End-of-sequence token appended to every encoded prompt.
pub const EOS: &str = "</s>";
/// Padding token (id 0 in T5).
pub const PAD: &str = "<pad>";
/// Unknown token (id 2 in T5).
pub const UNK: &str = "<unk>";
/// Environment variable naming the tokenizer file when no `--tokenizer` flag is given.
pub const TOKENIZER_ENV: &str = "HARNESS_TOKENIZER";

/// Errors of loading, checking and using the tokenizer.
#[derive(Debug, thiserror::Error)]
pub enum TokenizerError {
    #[error("no tokenizer given and the project's {DEFAULT_TOKENIZER} is missing: pass --tokenizer PATH or set {TOKENIZER_ENV} (t5-base's tokenizer.json for released checkpoints)")]
    NotConfigured,
    #[error("tokenizer file {} not found", path.display())]
    NotFound { path: PathBuf },
    #[error("cannot read tokenizer file {}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{origin} is not a tokenizer JSON: {message}")]
    NotTokenizerJson { origin: String, message: String },
    #[error("{origin} is not a T5-like tokenizer: expected {expected}, found {found}")]
    WrongKind {
        origin: String,
        expected: &'static str,
        found: String,
    },
    #[error("placeholder {token} is already in the vocabulary of {origin} (id {id})")]
    PlaceholderCollision {
        origin: String,
        token: String,
        id: u32,
    },
    #[error("tokenizer failed: {0}")]
    Tokenizer(String),
    #[error("tokenizer training failed: {0}")]
    Training(String),
    #[error("the tokenizer {origin} has {words} word tokens but {} embeds {model_vocab}: pass the checkpoint's own tokenizer with --tokenizer", model.display())]
    VocabMismatch {
        origin: String,
        words: usize,
        model: PathBuf,
        model_vocab: usize,
    },
}

type Result<T> = std::result::Result<T, TokenizerError>;

fn tk_err(e: tokenizers::Error) -> TokenizerError {
    TokenizerError::Tokenizer(e.to_string())
}

/// One token of an encoded prompt: a word id, or an image placeholder by name (with braces).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Token {
    Word(u32),
    Placeholder(String),
}

/// The tokenizer with placeholders added.
#[derive(Debug, Clone)]
pub struct PromptTokenizer {
    inner: Tokenizer,
    origin: String,
    fingerprint: String,
    eos_id: u32,
    /// Placeholder ids in `PLACEHOLDERS` order.
    placeholder_ids: Vec<u32>,
    /// id -> placeholder name, for splitting.
    placeholder_by_id: BTreeMap<u32, &'static str>,
    /// Ids of the tokenizer's own added special tokens (`<pad>`, `</s>`, `<unk>`, `<extra_id_N>`).
    special_ids: BTreeSet<u32>,
}

/// The project's tokenizer (the default checkpoint's), relative to the repository root.
pub const DEFAULT_TOKENIZER: &str = "models/tokenizer.json";

/// Picks the tokenizer file: the flag first, then `HARNESS_TOKENIZER`, then the project's
/// tokenizer (which goes with the default checkpoint; a checkpoint with another vocabulary is
/// refused on load with both sizes named).
pub fn resolve_tokenizer_path(flag: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = flag {
        return Ok(p.to_path_buf());
    }
    match std::env::var_os(TOKENIZER_ENV) {
        Some(v) if !v.is_empty() => Ok(PathBuf::from(v)),
        _ => crate::common::files::project_file(DEFAULT_TOKENIZER)
            .ok_or(TokenizerError::NotConfigured),
    }
}

fn describe_pre_tokenizer(p: Option<&PreTokenizerWrapper>) -> String {
    match p {
        None => "no pre-tokenizer".into(),
        Some(p) => serde_json::to_value(p)
            .ok()
            .and_then(|v| describe_type(&v))
            .unwrap_or_else(|| "an unknown pre-tokenizer".into()),
    }
}

/// `{"type": "Sequence", "pretokenizers": [..]}` -> "Sequence[WhitespaceSplit, Metaspace]".
fn describe_type(v: &serde_json::Value) -> Option<String> {
    let ty = v.get("type")?.as_str()?.to_string();
    match v.get("pretokenizers").and_then(|x| x.as_array()) {
        Some(items) => {
            let inner: Vec<String> = items.iter().filter_map(describe_type).collect();
            Some(format!("{ty}[{}]", inner.join(", ")))
        }
        None => Some(ty),
    }
}

fn has_metaspace(p: &PreTokenizerWrapper) -> bool {
    match p {
        PreTokenizerWrapper::Metaspace(_) => true,
        PreTokenizerWrapper::Sequence(s) => s.as_ref().iter().any(has_metaspace),
        _ => false,
    }
}

fn model_kind(m: &ModelWrapper) -> &'static str {
    match m {
        ModelWrapper::BPE(_) => "BPE",
        ModelWrapper::WordPiece(_) => "WordPiece",
        ModelWrapper::WordLevel(_) => "WordLevel",
        ModelWrapper::Unigram(_) => "Unigram",
    }
}

impl PromptTokenizer {
    /// A tokenizer of another vocabulary would feed the model wrong ids without any error: its
    /// word ids must fit the model's table (`model_vocab` rows), which may have at most a few
    /// spare rows (t5-base: 28).
    pub fn check_fits(&self, model_vocab: usize, model: &Path) -> Result<()> {
        let word_ids = || (0..self.vocab_size() as u32).filter(|&i| !self.is_placeholder(i));
        let words = word_ids().count();
        let max_word = word_ids().max().unwrap_or(0) as usize;
        if max_word >= model_vocab || model_vocab > words + 128 {
            return Err(TokenizerError::VocabMismatch {
                origin: self.origin().to_string(),
                words,
                model: model.to_path_buf(),
                model_vocab,
            });
        }
        Ok(())
    }

    /// Loads the file named by `--tokenizer` or `HARNESS_TOKENIZER`.
    pub fn from_flag_or_env(flag: Option<&Path>) -> Result<Self> {
        Self::from_file(resolve_tokenizer_path(flag)?)
    }

    /// Loads a `tokenizer.json` file and adds the placeholders.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| {
            if source.kind() == std::io::ErrorKind::NotFound {
                TokenizerError::NotFound {
                    path: path.to_path_buf(),
                }
            } else {
                TokenizerError::Io {
                    path: path.to_path_buf(),
                    source,
                }
            }
        })?;
        Self::from_bytes(&bytes, &path.display().to_string())
    }

    /// Parses tokenizer JSON bytes; `origin` names them in errors.
    pub fn from_bytes(bytes: &[u8], origin: &str) -> Result<Self> {
        let fingerprint = hex::encode(Sha256::digest(bytes));
        let inner = Tokenizer::from_bytes(bytes).map_err(|e| TokenizerError::NotTokenizerJson {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        Self::from_tokenizer(inner, origin, fingerprint)
    }

    /// Checks a parsed tokenizer and adds the placeholders. `fingerprint` is recorded as given.
    pub fn from_tokenizer(mut inner: Tokenizer, origin: &str, fingerprint: String) -> Result<Self> {
        let wrong = |expected: &'static str, found: String| TokenizerError::WrongKind {
            origin: origin.to_string(),
            expected,
            found,
        };
        let kind = model_kind(inner.get_model());
        if kind != "Unigram" {
            return Err(wrong("a Unigram model", format!("a {kind} model")));
        }
        if !inner.get_pre_tokenizer().is_some_and(has_metaspace) {
            return Err(wrong(
                "a Metaspace pre-tokenizer",
                describe_pre_tokenizer(inner.get_pre_tokenizer()),
            ));
        }
        let eos_id = inner
            .token_to_id(EOS)
            .ok_or_else(|| wrong("an end token </s>", "no </s> in the vocabulary".into()))?;

        for p in PLACEHOLDERS {
            if let Some(id) = inner.token_to_id(p) {
                return Err(TokenizerError::PlaceholderCollision {
                    origin: origin.to_string(),
                    token: p.to_string(),
                    id,
                });
            }
        }
        let special_ids: BTreeSet<u32> = inner
            .get_added_tokens_decoder()
            .iter()
            .filter(|(_, t)| t.special)
            .map(|(id, _)| *id)
            .collect();
        let tokens: Vec<AddedToken> = PLACEHOLDERS
            .iter()
            .map(|p| {
                AddedToken::from(*p, false)
                    .single_word(true)
                    .lstrip(false)
                    .rstrip(false)
                    .normalized(true)
            })
            .collect();
        let added = inner.add_tokens(tokens).map_err(tk_err)?;
        if added != PLACEHOLDERS.len() {
            return Err(TokenizerError::Tokenizer(format!(
                "added {added} of {} placeholders",
                PLACEHOLDERS.len()
            )));
        }
        let mut placeholder_ids = Vec::with_capacity(PLACEHOLDERS.len());
        let mut placeholder_by_id = BTreeMap::new();
        for p in PLACEHOLDERS {
            let id = inner
                .token_to_id(p)
                .ok_or_else(|| TokenizerError::Tokenizer(format!("placeholder {p} has no id")))?;
            placeholder_ids.push(id);
            placeholder_by_id.insert(id, p);
        }
        Ok(Self {
            inner,
            origin: origin.to_string(),
            fingerprint,
            eos_id,
            placeholder_ids,
            placeholder_by_id,
            special_ids,
        })
    }

    /// Token ids of `text`, ending in exactly one `</s>` (placeholders included as their ids).
    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        let enc = self.inner.encode(text, false).map_err(tk_err)?;
        let mut ids = enc.get_ids().to_vec();
        ids.push(self.eos_id);
        Ok(ids)
    }

    /// Splits ids into words and placeholders.
    pub fn split(&self, ids: &[u32]) -> Vec<Token> {
        ids.iter()
            .map(|id| match self.placeholder_by_id.get(id) {
                Some(name) => Token::Placeholder((*name).to_string()),
                None => Token::Word(*id),
            })
            .collect()
    }

    /// `encode` then `split`.
    pub fn tokenize(&self, text: &str) -> Result<Vec<Token>> {
        Ok(self.split(&self.encode(text)?))
    }

    /// Text of `ids`; `skip_special` drops `</s>`, `<pad>` and the other special tokens
    /// (placeholders are not special and are kept).
    pub fn decode(&self, ids: &[u32], skip_special: bool) -> Result<String> {
        self.inner.decode(ids, skip_special).map_err(tk_err)
    }

    pub fn id_to_token(&self, id: u32) -> Option<String> {
        self.inner.id_to_token(id)
    }

    pub fn token_to_id(&self, token: &str) -> Option<u32> {
        self.inner.token_to_id(token)
    }

    /// Number of ids, placeholders included (t5-base: 32100 + 42).
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    pub fn eos_id(&self) -> u32 {
        self.eos_id
    }

    /// Placeholder ids, in `PLACEHOLDERS` order.
    pub fn placeholder_ids(&self) -> &[u32] {
        &self.placeholder_ids
    }

    pub fn placeholder_id(&self, name: &str) -> Option<u32> {
        PLACEHOLDERS
            .iter()
            .position(|p| *p == name)
            .map(|i| self.placeholder_ids[i])
    }

    pub fn is_placeholder(&self, id: u32) -> bool {
        self.placeholder_by_id.contains_key(&id)
    }

    /// The file's own special tokens (`<pad>`, `</s>`, `<unk>`, `<extra_id_N>`).
    pub fn special_ids(&self) -> &BTreeSet<u32> {
        &self.special_ids
    }

    /// Special and placeholder ids together: ids that are not ordinary words.
    pub fn non_word_ids(&self) -> BTreeSet<u32> {
        let mut s = self.special_ids.clone();
        s.extend(self.placeholder_ids.iter().copied());
        s
    }

    /// sha256 hex of the source JSON bytes (see the module comment).
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// Where it was loaded from.
    pub fn origin(&self) -> &str {
        &self.origin
    }

    /// The wrapped tokenizer, placeholders added.
    pub fn inner(&self) -> &Tokenizer {
        &self.inner
    }
}

fn t5_normalizer() -> NormalizerWrapper {
    // t5-base ships a Precompiled (sentencepiece nmt_nfkc) charsmap; NFKC is close enough for a
    // test tokenizer and needs no binary blob.
    NormalizerWrapper::NFKC(NFKC)
}

fn t5_pre_tokenizer() -> PreTokenizerWrapper {
    PreTokenizerWrapper::Sequence(Sequence::new(vec![
        PreTokenizerWrapper::WhitespaceSplit(WhitespaceSplit),
        PreTokenizerWrapper::Metaspace(Metaspace::new('▁', PrependScheme::Always, true)),
    ]))
}

/// Trains a T5-like Unigram tokenizer on `texts`: NFKC, WhitespaceSplit + Metaspace,
/// `<pad>` = 0, `</s>` = 1, `<unk>` = 2, post-processor `$A </s>`, Metaspace decoder.
///
/// Deterministic (same texts and size give the same JSON bytes), unlike `Tokenizer::train`:
/// words are counted in sorted order, training runs on one thread (the trainer's float sums
/// depend on how it chunks the input), every character is fed once on its own so the trainer
/// never has to invent scores for dropped characters (it does that in hash order), and pieces
/// with equal scores are ordered by their text. Unigram training has no random seed.
pub fn train_unigram(texts: &[&str], vocab_size: u32) -> Result<Tokenizer> {
    let terr =
        |e: Box<dyn std::error::Error + Send + Sync>| TokenizerError::Training(e.to_string());
    let normalizer = t5_normalizer();
    let pre_tokenizer = t5_pre_tokenizer();

    let mut counts: BTreeMap<String, u32> = BTreeMap::new();
    for text in texts {
        let mut normalized = NormalizedString::from(*text);
        normalizer.normalize(&mut normalized).map_err(terr)?;
        let mut pre = PreTokenizedString::from(normalized);
        pre_tokenizer.pre_tokenize(&mut pre).map_err(terr)?;
        for (word, _, _) in pre.get_splits(OffsetReferential::Original, OffsetType::Byte) {
            *counts.entry(word.to_string()).or_default() += 1;
        }
    }
    let chars: BTreeSet<char> = counts.keys().flat_map(|w| w.chars()).collect();
    for c in chars {
        *counts.entry(c.to_string()).or_default() += 1;
    }
    let sentences: Vec<(String, u32)> = counts.into_iter().collect();

    let specials: Vec<AddedToken> = [PAD, EOS, UNK]
        .iter()
        .map(|t| AddedToken::from(*t, true))
        .collect();
    let trainer = UnigramTrainer::builder()
        .show_progress(false)
        .vocab_size(vocab_size)
        .special_tokens(specials.clone())
        .unk_token(Some(UNK.to_string()))
        .build()
        .map_err(|e| TokenizerError::Training(e.to_string()))?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .map_err(|e| TokenizerError::Training(e.to_string()))?;
    let mut model = Unigram::default();
    pool.install(|| trainer.do_train(sentences, &mut model))
        .map_err(terr)?;

    // Canonical order: the three specials, then score descending, ties by text.
    let mut pieces: Vec<(String, f64)> = model.iter().map(|(p, s)| (p.clone(), *s)).collect();
    let mut rest = pieces.split_off(3);
    rest.sort_by(|a, b| b.1.total_cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
    pieces.extend(rest);
    if pieces[..3].iter().map(|p| p.0.as_str()).ne([PAD, EOS, UNK]) {
        return Err(TokenizerError::Training(
            "special tokens did not get ids 0, 1, 2".into(),
        ));
    }
    let model = Unigram::from(pieces, Some(2), false).map_err(terr)?;

    let mut tok = Tokenizer::new(model);
    tok.with_normalizer(Some(normalizer)).map_err(terr)?;
    tok.with_pre_tokenizer(Some(pre_tokenizer));
    let post = TemplateProcessing::builder()
        .try_single(format!("$A {EOS}"))
        .and_then(|b| b.try_pair(format!("$A {EOS} $B {EOS}")))
        .map_err(TokenizerError::Training)?
        .special_tokens(vec![(EOS, 1)])
        .build()
        .map_err(|e| TokenizerError::Training(e.to_string()))?;
    tok.with_post_processor(Some(post));
    tok.with_decoder(Some(DecoderWrapper::Metaspace(Metaspace::new(
        '▁',
        PrependScheme::Always,
        true,
    ))));
    tok.add_special_tokens(specials).map_err(terr)?;
    Ok(tok)
}

/// Text the test tokenizer is trained on: every Level-1 prompt template and some plain English.
/// Use it through `fixture_training_text`, which drops the braces.
pub const TRAINING_TEXT: &[&str] = &[
    "Put the {dragged_obj_1} into the {base_obj}.",
    "Put the {dragged_obj_1} and {dragged_obj_2} into the {base_obj}.",
    "Put the {dragged_obj} into the {base_obj}.",
    "Put the red and yellow polka dot object in {scene} into the yellow and blue stripe object.",
    "Put the green object in {scene} into the purple object.",
    "Rotate the {dragged_obj} 150 degrees.",
    "Rotate the {dragged_obj} 30 degrees.",
    "Rotate the {dragged_obj} 60 degrees.",
    "Rotate the {dragged_obj} 90 degrees.",
    "Rotate the {dragged_obj} 120 degrees.",
    "Rearrange to this {scene}.",
    "Rearrange objects to this setup {scene} and then restore.",
    "This is a dax {dragged_obj_1}. This is a zup {base_obj}. Put a dax into a zup.",
    "This is a blicket {base_obj}. This is a wug {dragged_obj_1}. Put a wug into a blicket.",
    "\"Twist\" is defined as rotating object a specific angle. For examples: From {before_twist_1} \
     to {after_twist_1}. From {before_twist_2} to {after_twist_2}. From {before_twist_3} to \
     {after_twist_3}. Now twist all red objects.",
    "Stack objects in this order {frame_0} {frame_1} {frame_2}.",
    "Sweep any {swept_obj} into {bounds} without exceeding {constraint}.",
    "Sweep the {swept_obj} into {bounds} without exceeding {constraint}.",
    "Put all objects with the same profile as {base_obj} into it.",
    "First put {dragged_obj} into {base_obj} then put the object that was previously at its \
     south into the same {base_obj}.",
    "First put {dragged_obj} into {base_obj} then put the object that was previously at its \
     north west into the same {base_obj}.",
    "Put {dragged_obj} into {base_obj_1} then {base_obj_2}. Finally restore it into its original \
     container.",
    "{demo_blicker_obj_1} is kobar than {demo_less_blicker_obj_1}. {demo_blicker_obj_2} is kobar \
     than {demo_less_blicker_obj_2}. {demo_blicker_obj_3} is kobar than \
     {demo_less_blicker_obj_3}. Put the kobar {dragged_obj} into the {base_obj}.",
    "{demo_blicker_obj_1} is daxer than {demo_less_blicker_obj_1}. Put the less daxer \
     {dragged_obj} into the {base_obj}.",
    "The robot arm stands beside a wooden table in a quiet room. On the table there are a few \
     small blocks, a bowl, a pan and a square frame, each painted in its own colour: red, green, \
     blue, yellow, purple, orange, pink, cyan, white, black and grey. Some of them carry patterns \
     such as stripes, polka dots, marble or granite, and a few look like wood or tiles.",
    "A camera above the table and another one in front of it take a picture after every move. \
     The gripper picks an object up, carries it across the table and puts it down somewhere \
     else, sometimes turning it by a quarter or half of a full circle on the way. When the task \
     is done, the scene should look just like the one in the example picture.",
    "Good instructions are short and clear. They name the object to move, say where it should \
     go, and sometimes add a condition that must not be broken, for example that nothing may be \
     pushed past a line. Numbers such as 0, 1, 2, 3, 4, 5, 6, 7, 8 and 9 appear now and then.",
    "The shapes on the table include the letters A, E, G, M, R, T and V, a cross, a diamond, a \
     flower, a heart, a hexagon, a pentagon, a ring, a round bowl, a pan, a block, a star, a \
     triangle, a shorter and a taller bowl, a container, a frame, a line and a three-sided \
     rectangle. Colours may be dark blue, dark red, dark green, dark orange, dark yellow, dark \
     purple, dark pink, dark cyan, olive or gray, and textures include tiger, magma, rainbow, \
     plastic, metal, swirl, checkerboard, polka dot and stripe patterns.",
    "Every morning the old baker walked to the market before sunrise. He carried a basket of \
     fresh bread, warm rolls and sweet cakes, and he greeted each neighbour by name. Children \
     waved from the windows, dogs barked at the corner, and the smell of coffee drifted through \
     the narrow streets while the town slowly woke up.",
    "Learning to ride a bicycle takes patience. At first the wheels wobble, the handlebars turn \
     too quickly and the ground seems very close. After a few days, however, balance becomes \
     natural, the pedals move smoothly and the rider can look ahead instead of down at the road. \
     Falling is part of the lesson, and getting back up is the most important skill.",
    "Rivers begin as small streams high in the mountains, where snow melts in spring. They \
     gather water from hills and valleys, grow wider and slower, and finally reach the sea. \
     Along the way they shape the land, feed forests and fields, and give homes to fish, birds \
     and many kinds of insects. People have always built their villages near rivers.",
    "Please write your answer clearly on the first page. If you are unsure about a question, \
     leave it for later and come back when you have finished the others. You will have exactly \
     one hour, and the teacher will tell you when ten minutes remain. Calculators are allowed, \
     but phones must stay switched off during the whole examination.",
    "Autumn arrived early that year. The leaves turned yellow, orange and deep red, and the \
     evenings became cool enough for a fire. We collected apples from the garden, made jam in \
     large copper pots, and stored potatoes and onions in the cellar for the long winter ahead.",
    "The library on the hill keeps thousands of books about history, geography, chemistry, \
     music and philosophy. Visitors borrow novels for the weekend, students search through old \
     newspapers, and a quiet librarian repairs torn covers with glue, thread and remarkable \
     care. On rainy afternoons the reading hall is almost full.",
    "Our journey across the desert lasted seven days. We travelled mostly at night, guided by \
     the stars, and rested in the shade of rocks during the burning heat of noon. Water was \
     precious, so everybody measured each sip. When we finally saw green palm trees on the \
     horizon, nobody could believe that the oasis was real.",
    "Cooking soup is simple: chop carrots, celery, garlic and an onion, fry them gently in \
     butter, add vegetable broth, lentils and a pinch of salt, then let everything simmer for \
     forty minutes. Serve it hot with bread, lemon and freshly ground pepper.",
    "The engineer checked every cable twice, replaced a broken switch, tightened the loose \
     screws and measured the voltage again. Only when the machine started without any strange \
     noise did she write her report, sign it and hand it to the manager.",
    "Thunder rolled over the valley, lightning flashed behind the clouds, and heavy drops \
     hammered the roofs. Farmers hurried their cattle into barns, shopkeepers pulled down \
     their shutters, and a cat jumped through an open window to escape the storm.",
    "Mathematics describes patterns: squares, circles, spirals, waves and symmetry. A good \
     proof explains why something is true, not only that it is true, and a clever example \
     often makes a difficult theorem suddenly obvious.",
    "My grandmother kept a notebook of recipes, addresses and jokes. Its pages are yellow now, \
     the handwriting fades, and somebody spilled tea on the cover, but we treasure it.",
];

/// `TRAINING_TEXT` with `{` and `}` removed: a trained piece such as `{scene}` would collide
/// with the placeholder (T5's own vocabulary has no braces either).
pub fn fixture_training_text() -> Vec<String> {
    TRAINING_TEXT
        .iter()
        .map(|t| t.replace(['{', '}'], ""))
        .collect()
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use proptest::prelude::*;

    pub(crate) const FIXTURE: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/tokenizer_tiny.json"
    );
    pub(crate) const FIXTURE_VOCAB: u32 = 600;

    pub(crate) fn tiny() -> PromptTokenizer {
        PromptTokenizer::from_file(FIXTURE).expect("fixture tokenizer loads")
    }

    #[test]
    fn training_regenerates_the_fixture() {
        let texts = fixture_training_text();
        let texts: Vec<&str> = texts.iter().map(String::as_str).collect();
        let tok = train_unigram(&texts, FIXTURE_VOCAB).unwrap();
        let json = tok.to_string(true).unwrap();
        if std::env::var_os("REGENERATE_FIXTURES").is_some() {
            std::fs::write(FIXTURE, &json).unwrap();
        }
        let committed = std::fs::read_to_string(FIXTURE).expect("fixture present");
        assert!(
            json == committed,
            "retrained tokenizer differs from {FIXTURE}; rerun with REGENERATE_FIXTURES=1 if \
             the training text changed on purpose"
        );
        // Twice in one process: the hash seeds differ between the two runs.
        let again = train_unigram(&texts, FIXTURE_VOCAB).unwrap();
        assert_eq!(again.to_string(true).unwrap(), json);
    }

    #[test]
    fn fixture_is_t5_like() {
        let t = tiny();
        assert_eq!(t.token_to_id(PAD), Some(0));
        assert_eq!(t.token_to_id(EOS), Some(1));
        assert_eq!(t.token_to_id(UNK), Some(2));
        assert_eq!(t.eos_id(), 1);
        let base = FIXTURE_VOCAB as usize;
        assert_eq!(t.vocab_size(), base + 42);
        // Placeholders take the ids after the base vocabulary, in spec order.
        let expected: Vec<u32> = (base as u32..base as u32 + 42).collect();
        assert_eq!(t.placeholder_ids(), &expected[..]);
        assert_eq!(
            t.special_ids().iter().copied().collect::<Vec<_>>(),
            [0, 1, 2]
        );
        assert_eq!(t.non_word_ids().len(), 45);
        assert_eq!(t.fingerprint().len(), 64);
    }

    #[test]
    fn encode_ends_in_one_eos_like_the_post_processor() {
        let t = tiny();
        for text in ["Put the {dragged_obj_1} into the {base_obj}.", "", "hello"] {
            let ids = t.encode(text).unwrap();
            assert_eq!(ids.last(), Some(&1));
            assert_ne!(ids.get(ids.len().wrapping_sub(2)), Some(&1));
            // The file's own post-processor gives the same ids.
            let via_pp = t.inner().encode(text, true).unwrap().get_ids().to_vec();
            assert_eq!(ids, via_pp, "{text:?}");
        }
    }

    #[test]
    fn prompt_splits_into_words_and_placeholders() {
        let t = tiny();
        let toks = t
            .tokenize("Put the {dragged_obj_1} into the {base_obj}.")
            .unwrap();
        let ph: Vec<&str> = toks
            .iter()
            .filter_map(|x| match x {
                Token::Placeholder(p) => Some(p.as_str()),
                Token::Word(_) => None,
            })
            .collect();
        assert_eq!(ph, ["{dragged_obj_1}", "{base_obj}"]);
        assert_eq!(toks.last(), Some(&Token::Word(1)));
        let ids = t
            .encode("Put the {dragged_obj_1} into the {base_obj}.")
            .unwrap();
        let text = t.decode(&ids, true).unwrap();
        assert!(
            text.contains("{dragged_obj_1}") && text.contains("{base_obj}"),
            "{text}"
        );
        assert_eq!(t.id_to_token(1).as_deref(), Some(EOS));
    }

    /// What the tokenizers crate does with single_word placeholders next to other text:
    /// punctuation and spaces count as boundaries, letters, digits and `_` do not.
    #[test]
    fn single_word_semantics() {
        let t = tiny();
        let n_ph = |s: &str| {
            t.tokenize(s)
                .unwrap()
                .iter()
                .filter(|x| matches!(x, Token::Placeholder(_)))
                .count()
        };
        assert_eq!(n_ph("{scene}"), 1);
        assert_eq!(n_ph("({scene})"), 1);
        assert_eq!(n_ph("{scene}."), 1);
        assert_eq!(n_ph("\"{scene}\""), 1);
        assert_eq!(n_ph("{frame_0} {frame_1}"), 2);
        // Glued to a word character: not a placeholder, tokenized as text.
        assert_eq!(n_ph("the{scene}"), 0);
        assert_eq!(n_ph("{scene}s"), 0);
        assert_eq!(n_ph("{scene}2"), 0);
        assert_eq!(n_ph("x{base_obj}y"), 0);
        // `}` and `{` are not word characters, so two placeholders glued together both match.
        assert_eq!(n_ph("{frame_0}{frame_1}"), 2);
    }

    #[test]
    fn errors_are_specific() {
        let missing = PromptTokenizer::from_file("/nonexistent/tokenizer.json").unwrap_err();
        assert!(
            matches!(missing, TokenizerError::NotFound { .. }),
            "{missing}"
        );
        let not_json = PromptTokenizer::from_bytes(b"{\"hello\": 1}", "x").unwrap_err();
        assert!(
            matches!(not_json, TokenizerError::NotTokenizerJson { .. }),
            "{not_json}"
        );

        // A BPE tokenizer is the wrong kind, and the message names it.
        let bpe = Tokenizer::new(tokenizers::models::bpe::BPE::default());
        let e = PromptTokenizer::from_tokenizer(bpe, "bpe", String::new()).unwrap_err();
        assert!(e.to_string().contains("BPE"), "{e}");

        // Unigram without Metaspace.
        let mut t = train_unigram(&["a b c"], 40).unwrap();
        t.with_pre_tokenizer(Some(PreTokenizerWrapper::WhitespaceSplit(WhitespaceSplit)));
        let e = PromptTokenizer::from_tokenizer(t, "ws", String::new()).unwrap_err();
        assert!(e.to_string().contains("WhitespaceSplit"), "{e}");

        // A file that already holds a placeholder.
        let mut t = train_unigram(&["a b c"], 40).unwrap();
        t.add_tokens([AddedToken::from("{scene}", false)]).unwrap();
        let e = PromptTokenizer::from_tokenizer(t, "dup", String::new()).unwrap_err();
        assert!(
            matches!(&e, TokenizerError::PlaceholderCollision { token, .. } if token == "{scene}"),
            "{e}"
        );
        std::env::remove_var(TOKENIZER_ENV);
        assert_eq!(
            resolve_tokenizer_path(None).unwrap(),
            crate::common::files::project_file(DEFAULT_TOKENIZER).unwrap()
        );
        assert_eq!(
            resolve_tokenizer_path(Some(Path::new("/a/b.json"))).unwrap(),
            PathBuf::from("/a/b.json")
        );
    }

    /// The fixture rewritten the way t5-base's file is laid out: old-style Metaspace fields
    /// (`add_prefix_space`) and 100 `<extra_id_N>` special tokens after the model's pieces.
    #[test]
    fn t5_base_shaped_file_loads() {
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(FIXTURE).unwrap()).unwrap();
        let old_meta = serde_json::json!({"type": "Metaspace", "replacement": "▁",
            "add_prefix_space": true});
        v["pre_tokenizer"] = serde_json::json!({"type": "Sequence",
            "pretokenizers": [{"type": "WhitespaceSplit"}, old_meta.clone()]});
        v["decoder"] = old_meta;
        let added = v["added_tokens"].as_array_mut().unwrap();
        for i in 0..100u32 {
            added.push(serde_json::json!({"id": FIXTURE_VOCAB + i,
                "content": format!("<extra_id_{}>", 99 - i), "single_word": false,
                "lstrip": false, "rstrip": false, "normalized": false, "special": true}));
        }
        let bytes = serde_json::to_vec(&v).unwrap();
        let t = PromptTokenizer::from_bytes(&bytes, "t5-shaped").unwrap();
        assert_eq!(t.vocab_size(), FIXTURE_VOCAB as usize + 142);
        assert_eq!(t.placeholder_ids()[0], FIXTURE_VOCAB + 100);
        assert_eq!(t.special_ids().len(), 103);
        let text = "Put the {dragged_obj_1} into the {base_obj}.";
        // Same words; the placeholders only moved up by 100 ids.
        assert_eq!(t.tokenize(text).unwrap(), tiny().tokenize(text).unwrap());
    }

    #[test]
    fn fingerprint_is_sha256_of_file() {
        let bytes = std::fs::read(FIXTURE).unwrap();
        let t = PromptTokenizer::from_bytes(&bytes, "fixture").unwrap();
        assert_eq!(t.fingerprint(), hex::encode(Sha256::digest(&bytes)));
        assert_eq!(t.fingerprint(), tiny().fingerprint());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        /// Each placeholder alone, or between spaces, punctuation and words, is one token.
        #[test]
        fn each_placeholder_is_one_token(
            i in 0usize..42,
            before in prop::sample::select(vec!["", "Put the ", "(", "\"", "a. ", " "]),
            after in prop::sample::select(vec!["", " now", ".", ")", ",", "\" ", " and"]),
        ) {
            let t = tiny();
            let text = format!("{before}{}{after}", PLACEHOLDERS[i]);
            let toks = t.tokenize(&text).unwrap();
            let ph: Vec<Token> =
                toks.iter().filter(|x| matches!(x, Token::Placeholder(_))).cloned().collect();
            prop_assert_eq!(ph, vec![Token::Placeholder(PLACEHOLDERS[i].to_string())]);
            // Text around it keeps its ids: compare with the pieces encoded on their own.
            let words: Vec<u32> = toks.iter().filter_map(|x| match x {
                Token::Word(w) => Some(*w), Token::Placeholder(_) => None }).collect();
            prop_assert!(words.iter().all(|w| !t.is_placeholder(*w)));
            prop_assert_eq!(words.last(), Some(&1));
        }

        /// Glued to a letter on either side, a placeholder is not recognised.
        #[test]
        fn glued_placeholder_is_text(i in 0usize..42, c in "[a-z0-9]") {
            let t = tiny();
            for text in [format!("{c}{}", PLACEHOLDERS[i]), format!("{}{c}", PLACEHOLDERS[i])] {
                let toks = t.tokenize(&text).unwrap();
                prop_assert!(toks.iter().all(|x| matches!(x, Token::Word(_))), "{}", text);
            }
        }
    }
}
