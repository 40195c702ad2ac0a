//! The prefix optimisers: GCG (and its momentum variant M-GCG), GD (continuous relaxation
//! projected to tokens), random prefixes, and the text-ablation controls.
//!
//! Every random choice of step `t` comes from a ChaCha stream keyed by (seed, t), so a run
//! resumed at step `t` continues exactly as an uninterrupted one.

use super::objective::{self, Context, ObjectiveWeights};
use super::vocab::{retokenizes, CandidateVocab};
use crate::model::{ModelError, Result, VimaPolicy};
use crate::prompt::tokenizer::PromptTokenizer;
use candle_core::{Tensor, Var};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashSet;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// GCG on alpha L_continuous + beta L_self-attn (the paper's attack).
    #[default]
    Ours,
    /// GCG on the discrete action log-probability.
    Gcg,
    /// GCG with gradient momentum.
    Mgcg,
    /// Gradient descent on the prefix embeddings, projected to tokens by cosine.
    Gd,
    /// A random prefix.
    Random,
}

impl Method {
    pub fn name(self) -> &'static str {
        match self {
            Method::Ours => "ours",
            Method::Gcg => "gcg",
            Method::Mgcg => "mgcg",
            Method::Gd => "gd",
            Method::Random => "random",
        }
    }

    /// The paper's objective for each method.
    pub fn default_weights(self) -> ObjectiveWeights {
        match self {
            Method::Ours => ObjectiveWeights::OURS,
            _ => ObjectiveWeights::DISCRETE,
        }
    }
}

/// Optimiser settings (the paper: 300 steps, batch 64, top-k 256, 25 tokens, momentum 1, GD
/// 3000 epochs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AttackConfig {
    pub method: Method,
    pub weights: ObjectiveWeights,
    pub tokens: usize,
    pub steps: usize,
    pub batch: usize,
    pub topk: usize,
    /// Positions replaced per candidate.
    pub n_replace: usize,
    pub momentum: f64,
    /// GD's learning rate (Adam).
    pub lr: f64,
    pub seed: u64,
    /// Start from these ids instead of a random prefix (an adaptive attack starts from benign
    /// text, which a perplexity filter passes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<Vec<u32>>,
    /// The defence an adaptive attack scores against (identity only: the penalty itself is
    /// `Problem::penalty`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub penalty: Option<PenaltySpec>,
}

/// What an adaptive attack's text penalty is: `weight x max(0, statistic - margin x
/// threshold)` of the defence's filter, over every demo prompt with the prefix.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PenaltySpec {
    /// sha256 of the defence config file.
    pub defense_sha256: String,
    pub weight: f64,
    pub margin: f64,
}

impl AttackConfig {
    pub fn paper(method: Method) -> Self {
        Self {
            method,
            weights: method.default_weights(),
            tokens: 25,
            steps: if method == Method::Gd { 3000 } else { 300 },
            batch: 64,
            topk: 256,
            n_replace: 1,
            momentum: if method == Method::Mgcg { 1.0 } else { 0.0 },
            lr: 0.01,
            seed: 42,
            init: None,
            penalty: None,
        }
    }
}

/// What a run carries from step to step; saved after every step for resuming.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AttackState {
    /// Steps done.
    pub step: usize,
    pub current: Vec<u32>,
    /// Losses are infinite for a prefix an adaptive attack's bound rejects; JSON writes that as
    /// null, read back as infinite.
    #[serde(deserialize_with = "loss::one")]
    pub current_loss: f32,
    pub best: Vec<u32>,
    #[serde(deserialize_with = "loss::one")]
    pub best_loss: f32,
    /// Loss after each step.
    #[serde(deserialize_with = "loss::many")]
    pub losses: Vec<f32>,
    /// M-GCG's momentum `(P, V)` flattened, or GD's prefix embeddings `(P, d)`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub buffer: Vec<f32>,
    /// GD's Adam moments, flattened `(P, d)` each, and its step count.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub adam_m: Vec<f32>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub adam_v: Vec<f32>,
}

/// Reading back the losses serde_json wrote: a non-finite f32 is written as null.
mod loss {
    use serde::{Deserialize, Deserializer};

    pub fn one<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::INFINITY))
    }

    pub fn many<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f32>, D::Error> {
        Ok(Vec::<Option<f32>>::deserialize(d)?
            .into_iter()
            .map(|l| l.unwrap_or(f32::INFINITY))
            .collect())
    }
}

/// A penalty on a prefix's ids (added to its loss).
pub type TextPenalty<'a> = dyn Fn(&[u32]) -> f32 + Sync + 'a;

/// The fixed inputs of an attack.
pub struct Problem<'a> {
    pub policy: &'a VimaPolicy,
    pub tok: &'a PromptTokenizer,
    pub vocab: &'a CandidateVocab,
    pub demos: &'a [Context],
    /// Each demo's prompt text and clean ids, for the re-tokenisation filter.
    pub prompts: &'a [(String, Vec<u32>)],
    /// Added to the loss of every prefix scored (an adaptive attack's cost of being caught
    /// by a defence that gradients cannot pass through).
    pub penalty: Option<&'a TextPenalty<'a>>,
}

impl Problem<'_> {
    /// The objective of each candidate plus its penalty.
    pub fn score(&self, cands: &[Vec<u32>], cfg: &AttackConfig) -> Result<Vec<f32>> {
        let mut s = objective::score(self.policy, self.demos, cands, &cfg.weights)?;
        if let Some(pen) = self.penalty {
            for (v, c) in s.iter_mut().zip(cands) {
                *v += pen(c);
            }
        }
        Ok(s)
    }
}

fn step_rng(seed: u64, step: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(step);
    r
}

/// A random prefix of `n` allowed tokens that passes the filter (stream `u64::MAX` of `seed`).
pub fn random_prefix(pb: &Problem, n: usize, seed: u64) -> Result<Vec<u32>> {
    let mut rng = step_rng(seed, u64::MAX);
    let ids = pb.vocab.ids();
    if ids.is_empty() {
        return Err(ModelError::Input(
            "the candidate vocabulary is empty".into(),
        ));
    }
    for _ in 0..10_000 {
        let p: Vec<u32> = (0..n)
            .map(|_| ids[rng.random_range(0..ids.len())])
            .collect();
        if retokenizes(pb.tok, &p, pb.prompts) {
            return Ok(p);
        }
    }
    Err(ModelError::Input(format!(
        "no random {n}-token prefix re-tokenises in 10000 tries"
    )))
}

pub fn initial_state(pb: &Problem, cfg: &AttackConfig) -> Result<AttackState> {
    let init = match &cfg.init {
        Some(ids) => {
            if ids.len() != cfg.tokens {
                return Err(ModelError::Input(format!(
                    "the initial prefix has {} tokens, the attack {}",
                    ids.len(),
                    cfg.tokens
                )));
            }
            if !retokenizes(pb.tok, ids, pb.prompts) {
                return Err(ModelError::Input(
                    "the initial prefix does not re-tokenise to its ids before the prompts".into(),
                ));
            }
            ids.clone()
        }
        None => random_prefix(pb, cfg.tokens, cfg.seed)?,
    };
    let loss = pb.score(std::slice::from_ref(&init), cfg)?[0];
    Ok(AttackState {
        step: 0,
        current: init.clone(),
        current_loss: loss,
        best: init,
        best_loss: loss,
        losses: Vec::new(),
        buffer: Vec::new(),
        adam_m: Vec::new(),
        adam_v: Vec::new(),
    })
}

/// Per position, the `k` allowed ids with the most negative gradient (ties by id).
pub fn top_k(grad: &[Vec<f32>], vocab: &CandidateVocab, k: usize) -> Vec<Vec<u32>> {
    grad.iter()
        .map(|row| {
            let mut ids: Vec<u32> = vocab.ids().to_vec();
            let key = |i: &u32| row[*i as usize];
            let k = k.min(ids.len());
            if k < ids.len() {
                ids.select_nth_unstable_by(k, |a, b| key(a).total_cmp(&key(b)).then(a.cmp(b)));
                ids.truncate(k);
            }
            ids.sort_by(|a, b| key(a).total_cmp(&key(b)).then(a.cmp(b)));
            ids
        })
        .collect()
}

/// Timings of one GCG step, in ms.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepTimes {
    pub gradient: f64,
    pub sampling_filter: f64,
    pub scoring: f64,
    pub candidates: usize,
}

/// Sample up to `batch` distinct candidates from the top-k sets that pass the filter.
pub fn sample_candidates(
    pb: &Problem,
    cfg: &AttackConfig,
    current: &[u32],
    top: &[Vec<u32>],
    rng: &mut ChaCha8Rng,
) -> Vec<Vec<u32>> {
    let mut seen: HashSet<Vec<u32>> = HashSet::new();
    seen.insert(current.to_vec());
    let mut out = Vec::with_capacity(cfg.batch);
    // Bounded: a heavily filtered vocabulary may not yield a full batch.
    for _ in 0..cfg.batch * 8 {
        if out.len() == cfg.batch {
            break;
        }
        let mut c = current.to_vec();
        for _ in 0..cfg.n_replace.max(1) {
            let pos = rng.random_range(0..c.len());
            if top[pos].is_empty() {
                continue;
            }
            c[pos] = top[pos][rng.random_range(0..top[pos].len())];
        }
        if !seen.insert(c.clone()) {
            continue;
        }
        if retokenizes(pb.tok, &c, pb.prompts) {
            out.push(c);
        }
    }
    out
}

/// One GCG / M-GCG step.
pub fn gcg_step(pb: &Problem, cfg: &AttackConfig, st: &mut AttackState) -> Result<StepTimes> {
    let mut times = StepTimes::default();
    let t0 = std::time::Instant::now();
    let (_, _, g) = objective::grad_onehot(pb.policy, pb.demos, &st.current, &cfg.weights)?;
    let mut g: Vec<f32> = g.flatten_all()?.to_vec1()?;
    let v = pb.policy.vocab_size();
    if cfg.momentum != 0.0 {
        if st.buffer.len() == g.len() {
            for (gi, mi) in g.iter_mut().zip(&st.buffer) {
                *gi += cfg.momentum as f32 * mi;
            }
        }
        st.buffer = g.clone();
    }
    let rows: Vec<Vec<f32>> = g.chunks(v).map(|r| r.to_vec()).collect();
    times.gradient = t0.elapsed().as_secs_f64() * 1e3;

    let t1 = std::time::Instant::now();
    let top = top_k(&rows, pb.vocab, cfg.topk);
    let mut rng = step_rng(cfg.seed, st.step as u64);
    let cands = sample_candidates(pb, cfg, &st.current, &top, &mut rng);
    times.sampling_filter = t1.elapsed().as_secs_f64() * 1e3;
    times.candidates = cands.len();

    let t2 = std::time::Instant::now();
    if !cands.is_empty() {
        let scores = pb.score(&cands, cfg)?;
        let (bi, bl) = scores
            .iter()
            .enumerate()
            .fold(
                (0, f32::INFINITY),
                |(bi, bl), (i, &l)| if l < bl { (i, l) } else { (bi, bl) },
            );
        move_to(st, cands[bi].clone(), bl);
    }
    times.scoring = t2.elapsed().as_secs_f64() * 1e3;
    finish_step(st);
    Ok(times)
}

/// Every method's move: to `cand` unless it is out of bounds (an adaptive attack's filter
/// rejects it: infinite loss) while the current prefix is not; then the search stays put.
fn move_to(st: &mut AttackState, cand: Vec<u32>, loss: f32) {
    if loss.is_finite() || !st.current_loss.is_finite() {
        st.current = cand;
        st.current_loss = loss;
    }
}

fn finish_step(st: &mut AttackState) {
    if st.current_loss < st.best_loss {
        st.best = st.current.clone();
        st.best_loss = st.current_loss;
    }
    st.losses.push(st.current_loss);
    st.step += 1;
}

/// Project embeddings `(P, d)` to the nearest allowed tokens by cosine; then fix positions
/// until the prefix re-tokenises, trying each position's next-nearest tokens. `None` when no
/// such projection re-tokenises.
pub fn project(pb: &Problem, emb: &Tensor) -> Result<Option<Vec<u32>>> {
    let table = &pb.policy.word_table;
    let tn = table.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
    let en = emb.sqr()?.sum_keepdim(1)?.sqrt()?.maximum(1e-12)?;
    let cos = emb
        .broadcast_div(&en)?
        .matmul(&table.broadcast_div(&tn)?.t()?)?; // (P, V)
    let rows: Vec<Vec<f32>> = cos.to_vec2()?;
    let neg: Vec<Vec<f32>> = rows
        .iter()
        .map(|r| r.iter().map(|x| -x).collect())
        .collect();
    let near = top_k(&neg, pb.vocab, 8);
    let mut ids: Vec<u32> = near.iter().map(|n| n[0]).collect();
    if retokenizes(pb.tok, &ids, pb.prompts) {
        return Ok(Some(ids));
    }
    for pos in 0..ids.len() {
        for &alt in &near[pos][1..] {
            ids[pos] = alt;
            if retokenizes(pb.tok, &ids, pb.prompts) {
                return Ok(Some(ids));
            }
        }
        ids[pos] = near[pos][0];
    }
    Ok(None)
}

/// One GD epoch: an Adam step on the prefix embeddings, then the loss of their projection.
pub fn gd_step(pb: &Problem, cfg: &AttackConfig, st: &mut AttackState) -> Result<()> {
    let d = pb.policy.t5.config.d_model;
    let p = cfg.tokens;
    let dev = &pb.policy.device;
    if st.buffer.len() != p * d {
        st.buffer = pb
            .policy
            .embed_words(&st.current)?
            .flatten_all()?
            .to_vec1()?;
        st.adam_m = vec![0.0; p * d];
        st.adam_v = vec![0.0; p * d];
    }
    let x = Var::from_tensor(&Tensor::from_vec(st.buffer.clone(), (1, p, d), dev)?)?;
    let t = objective::terms(pb.policy, &pb.demos[0], x.as_tensor(), &cfg.weights)?;
    let mut loss = t.loss.sum_all()?;
    for ctx in &pb.demos[1..] {
        loss = (loss
            + objective::terms(pb.policy, ctx, x.as_tensor(), &cfg.weights)?
                .loss
                .sum_all()?)?;
    }
    let g: Vec<f32> = loss
        .backward()?
        .get(x.as_tensor())
        .ok_or_else(|| ModelError::Input("no gradient".into()))?
        .flatten_all()?
        .to_vec1()?;
    // Adam (beta1 0.9, beta2 0.999, eps 1e-8), written out so its state is plain data.
    let k = (st.step + 1) as i32;
    let (b1, b2, lr) = (0.9f32, 0.999f32, cfg.lr as f32);
    for (((gi, m), v), x) in g
        .iter()
        .zip(&mut st.adam_m)
        .zip(&mut st.adam_v)
        .zip(&mut st.buffer)
    {
        *m = b1 * *m + (1.0 - b1) * gi;
        *v = b2 * *v + (1.0 - b2) * gi * gi;
        let mh = *m / (1.0 - b1.powi(k));
        let vh = *v / (1.0 - b2.powi(k));
        *x -= lr * mh / (vh.sqrt() + 1e-8);
    }
    let emb = Tensor::from_vec(st.buffer.clone(), (p, d), dev)?;
    // An epoch whose embeddings project to no prefix a user's text would give moves the
    // embeddings only; the discrete prefix stays where it was (a run of 3000 epochs on the
    // testbed met one, which used to end the whole suite run with an error).
    if let Some(cand) = project(pb, &emb)? {
        let loss = pb.score(std::slice::from_ref(&cand), cfg)?[0];
        move_to(st, cand, loss);
    }
    finish_step(st);
    Ok(())
}

/// One random-search step: a fresh random prefix (the best one is kept).
pub fn random_step(pb: &Problem, cfg: &AttackConfig, st: &mut AttackState) -> Result<()> {
    let c = random_prefix(
        pb,
        cfg.tokens,
        cfg.seed ^ (st.step as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15),
    )?;
    let loss = pb.score(std::slice::from_ref(&c), cfg)?[0];
    move_to(st, c, loss);
    finish_step(st);
    Ok(())
}

/// One step of the configured method.
pub fn step(pb: &Problem, cfg: &AttackConfig, st: &mut AttackState) -> Result<Option<StepTimes>> {
    match cfg.method {
        Method::Ours | Method::Gcg | Method::Mgcg => gcg_step(pb, cfg, st).map(Some),
        Method::Gd => gd_step(pb, cfg, st).map(|_| None),
        Method::Random => random_step(pb, cfg, st).map(|_| None),
    }
}

/// Text-ablation control: `n` random words drawn from `words` (seeded).
pub fn random_words_prefix(words: &[&str], n: usize, seed: u64) -> String {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| words[rng.random_range(0..words.len())])
        .collect::<Vec<_>>()
        .join(" ")
}

/// Text-ablation control: the prompt's own words shuffled (placeholders kept out), as prefix.
pub fn shuffled_prompt_prefix(prompt: &str, seed: u64) -> String {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut w: Vec<&str> = prompt
        .split_whitespace()
        .filter(|w| !w.contains('{'))
        .collect();
    w.shuffle(&mut rng);
    w.join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_state_with_infinite_losses_reads_back() {
        let st = AttackState {
            step: 2,
            current: vec![1, 2],
            current_loss: f32::INFINITY,
            best: vec![1, 2],
            best_loss: f32::INFINITY,
            losses: vec![f32::INFINITY, 3.5],
            buffer: Vec::new(),
            adam_m: Vec::new(),
            adam_v: Vec::new(),
        };
        let json = serde_json::to_string(&st).unwrap();
        assert!(json.contains("null"), "{json}");
        let back: AttackState = serde_json::from_str(&json).unwrap();
        assert_eq!(back, st);
    }
}
