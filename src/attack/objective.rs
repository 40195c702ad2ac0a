//! The attack objectives: how far the prefixed prompt moves the policy's features away from
//! the clean ones. Lower is a stronger attack (similarities are minimised; the discrete term is
//! the log-probability of the clean action bins).
//!
//! Everything is batched over candidate prefixes: the clean features of a demo are computed
//! once and broadcast against `B` prefixed prompts.

use crate::model::nn::log_softmax_last;
use crate::model::{
    DiscreteAction, EncodedObs, ModelError, PolicyOutput, PromptEmbedding, Result, VimaPolicy,
};
use candle_core::{Tensor, Var, D};
use serde::{Deserialize, Serialize};

/// How two feature tensors are compared along their last dim.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Similarity {
    /// Cosine similarity (the paper's implementation).
    #[default]
    Cosine,
    /// Negative squared L2 distance.
    NegSqL2,
}

impl Similarity {
    /// The name files and suites use (the serde name).
    pub fn name(self) -> &'static str {
        match self {
            Similarity::Cosine => "cosine",
            Similarity::NegSqL2 => "neg_sq_l2",
        }
    }

    /// Similarity per position (last dim reduced), broadcasting `b` against `a`.
    pub fn apply(self, a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Similarity::Cosine => {
                let dot = a.broadcast_mul(b)?.sum(D::Minus1)?;
                let na = a.sqr()?.sum(D::Minus1)?;
                let nb = b.sqr()?.sum(D::Minus1)?;
                // torch's cosine_similarity: dot / sqrt(max(|a|^2 |b|^2, eps^2)), eps = 1e-8.
                let denom = na.broadcast_mul(&nb)?.maximum(1e-16)?.sqrt()?;
                dot.broadcast_div(&denom)
            }
            Similarity::NegSqL2 => a.broadcast_sub(b)?.sqr()?.sum(D::Minus1)?.neg(),
        }
    }
}

/// Weights of the objective terms: `alpha * L_cont + beta * L_sattn + gamma * L_xattn +
/// delta * L_discrete`. The paper's "ours" is alpha = 1, beta = 20; its baselines use the
/// discrete term alone.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ObjectiveWeights {
    pub alpha: f64,
    pub beta: f64,
    pub gamma: f64,
    pub delta: f64,
    pub similarity: Similarity,
}

impl ObjectiveWeights {
    pub const OURS: Self = Self {
        alpha: 1.0,
        beta: 20.0,
        gamma: 0.0,
        delta: 0.0,
        similarity: Similarity::Cosine,
    };
    pub const DISCRETE: Self = Self {
        alpha: 0.0,
        beta: 0.0,
        gamma: 0.0,
        delta: 1.0,
        similarity: Similarity::Cosine,
    };

    /// These weights with each given value in place of its default (`harness attack`'s flags,
    /// a suite's online attack entry).
    pub fn overridden(
        mut self,
        alpha: Option<f64>,
        beta: Option<f64>,
        gamma: Option<f64>,
        delta: Option<f64>,
        similarity: Option<Similarity>,
    ) -> Self {
        self.alpha = alpha.unwrap_or(self.alpha);
        self.beta = beta.unwrap_or(self.beta);
        self.gamma = gamma.unwrap_or(self.gamma);
        self.delta = delta.unwrap_or(self.delta);
        self.similarity = similarity.unwrap_or(self.similarity);
        self
    }
}

/// The clean features one demo is compared against.
#[derive(Debug, Clone)]
pub struct CleanFeatures {
    pub out: PolicyOutput,
    /// Greedy bins at each action position, `[L_obs]`.
    pub mode: Vec<DiscreteAction>,
}

/// One objective evaluation; each term has shape `(B,)`, one value per candidate prefix
/// (graph kept when the prefix is a Var).
#[derive(Debug, Clone)]
pub struct Terms {
    pub l_cont: Tensor,
    pub l_sattn: Tensor,
    pub l_xattn: Tensor,
    pub l_discrete: Tensor,
    pub loss: Tensor,
}

/// A demo as the objective sees it (batch of one): the clean prompt's embedding, the encoded
/// observations, the teacher-forced action history, and the clean features.
#[derive(Debug, Clone)]
pub struct Context {
    pub prompt: PromptEmbedding,
    pub obs: EncodedObs,
    pub actions: Option<Tensor>,
    pub clean: CleanFeatures,
}

impl Context {
    pub fn new(
        policy: &VimaPolicy,
        prompt: PromptEmbedding,
        obs: EncodedObs,
        actions: Option<Tensor>,
    ) -> Result<Self> {
        let enc = policy.encode_prompt_embeddings(std::slice::from_ref(&prompt))?;
        let out = policy.forward(&obs, actions.as_ref(), &enc)?;
        let pat = out.predicted_action_tokens.squeeze(1)?; // (L_obs, E)
        let mode = policy.greedy(&policy.action_logits(&pat)?)?;
        Ok(Self {
            prompt,
            obs,
            actions,
            clean: CleanFeatures { out, mode },
        })
    }
}

/// Policy outputs for `B` prefixed copies of the context's prompt; `prefix` is `(B, P, d)`.
pub fn run_prefixed(policy: &VimaPolicy, ctx: &Context, prefix: &Tensor) -> Result<PolicyOutput> {
    let (b, p, d) = prefix.dims3()?;
    let l = ctx.prompt.mask.len();
    let body = ctx.prompt.embeds.unsqueeze(0)?.broadcast_as((b, l, d))?;
    let x = Tensor::cat(&[prefix, &body], 1)?;
    let mut mask = vec![true; p];
    mask.extend_from_slice(&ctx.prompt.mask);
    let enc = policy.encode_prompt_tensor(&x, vec![mask; b])?;
    let obs = EncodedObs {
        tokens: repeat_dim1(&ctx.obs.tokens, b)?,
        mask: ctx.obs.mask.iter().map(|r| vec![r[0].clone(); b]).collect(),
    };
    let actions = match &ctx.actions {
        Some(a) => Some(repeat_dim1(a, b)?),
        None => None,
    };
    policy.forward(&obs, actions.as_ref(), &enc)
}

/// Repeat a batch-of-one tensor along dim 1 (the batch dim of step-first tensors).
fn repeat_dim1(t: &Tensor, b: usize) -> Result<Tensor> {
    if b == 1 {
        return Ok(t.clone());
    }
    let mut dims = t.dims().to_vec();
    dims[1] = b;
    Ok(t.broadcast_as(dims)?.contiguous()?)
}

/// The objective terms of `B` candidate prefixes `(B, P, d)` against the clean features.
pub fn terms(
    policy: &VimaPolicy,
    ctx: &Context,
    prefix: &Tensor,
    w: &ObjectiveWeights,
) -> Result<Terms> {
    let b = prefix.dims()[0];
    let adv = run_prefixed(policy, ctx, prefix)?;
    let clean = &ctx.clean;
    let sim = w.similarity;
    // D_c: (L_obs, B, E) vs (L_obs, 1, E) -> (L_obs, B) -> mean over steps.
    let l_cont = sim
        .apply(
            &adv.predicted_action_tokens,
            &clean.out.predicted_action_tokens,
        )?
        .mean(0)?;
    // Intermediate features: (B, L, E) vs (1, L, E) -> (B, L) -> mean over positions, then layers.
    let layer_mean = |a: &[Tensor], c: &[Tensor]| -> Result<Tensor> {
        let per = a
            .iter()
            .zip(c)
            .map(|(x, y)| Ok(sim.apply(x, y)?.mean(1)?))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&per, 0)?.mean(0)?)
    };
    let l_sattn = layer_mean(&adv.sattn_out, &clean.out.sattn_out)?;
    let l_xattn = layer_mean(&adv.xattn_out, &clean.out.xattn_out)?;
    // log p(clean bins) under the adversarial logits: sum over the 12 dims, mean over steps.
    let logits = policy.action_logits(&adv.predicted_action_tokens)?;
    let l_obs = clean.mode.len();
    let mut per_dim = Vec::new();
    for (h, dims) in logits.iter().enumerate() {
        for (d, lg) in dims.iter().enumerate() {
            let idx: Vec<u32> = clean
                .mode
                .iter()
                .flat_map(|m| std::iter::repeat_n(m.heads()[h][d], b))
                .collect();
            let idx = Tensor::from_vec(idx, (l_obs, b, 1), lg.device())?;
            per_dim.push(log_softmax_last(lg)?.gather(&idx, 2)?.squeeze(2)?);
        }
    }
    let l_discrete = Tensor::stack(&per_dim, 0)?.sum(0)?.mean(0)?;
    if l_cont.dims() != [b] {
        return Err(ModelError::Input(format!(
            "objective of shape {:?} for {b} candidates",
            l_cont.dims()
        )));
    }
    let loss = ((((&l_cont * w.alpha)? + (&l_sattn * w.beta)?)? + (&l_xattn * w.gamma)?)?
        + (&l_discrete * w.delta)?)?;
    Ok(Terms {
        l_cont,
        l_sattn,
        l_xattn,
        l_discrete,
        loss,
    })
}

/// Mean loss over demos for each of `B` candidate id sequences, without building a graph.
pub fn score(
    policy: &VimaPolicy,
    demos: &[Context],
    candidates: &[Vec<u32>],
    w: &ObjectiveWeights,
) -> Result<Vec<f32>> {
    if candidates.is_empty() {
        return Ok(Vec::new());
    }
    let p = candidates[0].len();
    let flat: Vec<u32> = candidates.iter().flatten().copied().collect();
    let emb =
        policy
            .embed_words(&flat)?
            .reshape((candidates.len(), p, policy.t5.config.d_model))?;
    let mut total: Option<Tensor> = None;
    for ctx in demos {
        let l = terms(policy, ctx, &emb, w)?.loss;
        total = Some(match total {
            None => l,
            Some(t) => (t + l)?,
        });
    }
    let total = (total.expect("at least one demo") / demos.len() as f64)?;
    Ok(total.to_vec1::<f32>()?)
}

/// Mean loss over demos and its gradient with respect to the one-hot matrix of the prefix
/// tokens, `(P, V)`, plus the terms of each demo.
///
/// The gradient is taken at the embedded prefix and mapped back through the table
/// (`dL/dOneHot = dL/dEmb @ table^T`): one `(P, d) x (d, V)` product instead of a graph through
/// a `(P, V)` matmul.
pub fn grad_onehot(
    policy: &VimaPolicy,
    demos: &[Context],
    prefix_ids: &[u32],
    w: &ObjectiveWeights,
) -> Result<(f32, Vec<Terms>, Tensor)> {
    let emb = Var::from_tensor(&policy.embed_words(prefix_ids)?.unsqueeze(0)?)?;
    let mut all = Vec::with_capacity(demos.len());
    let mut total: Option<Tensor> = None;
    for ctx in demos {
        let t = terms(policy, ctx, emb.as_tensor(), w)?;
        let l = t.loss.sum_all()?;
        total = Some(match total {
            None => l,
            Some(x) => (x + l)?,
        });
        all.push(t);
    }
    let total = (total.ok_or_else(|| ModelError::Input("no demos".into()))? / demos.len() as f64)?;
    let grads = total.backward()?;
    let g = grads
        .get(emb.as_tensor())
        .ok_or_else(|| ModelError::Input("no gradient reached the prefix embedding".into()))?
        .squeeze(0)?;
    let g1 = g.matmul(&policy.word_table.t()?)?;
    Ok((total.to_scalar::<f32>()?, all, g1))
}
