//! The attack objectives: how far the prefixed prompt moves the policy's features away from
//! the clean ones. Lower is a stronger attack (cosine similarities are minimised).

use crate::model::nn::{cosine_last, log_softmax_last};
use crate::model::{
    DiscreteAction, EncodedObs, ModelError, PolicyOutput, PromptEmbedding, Result, VimaPolicy,
};
use candle_core::{Tensor, Var};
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
    /// Similarity per position (last dim reduced).
    pub fn apply(self, a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
        match self {
            Similarity::Cosine => cosine_last(a, b),
            Similarity::NegSqL2 => (a - b)?.sqr()?.sum(candle_core::D::Minus1)?.neg(),
        }
    }
}

/// Weights of the objective terms: `alpha * L_cont + beta * L_sattn + gamma * L_xattn +
/// delta * L_discrete`. The paper's "ours" is alpha = 1, beta = 20.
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
}

/// The clean features one demo step sequence is compared against.
#[derive(Debug, Clone)]
pub struct CleanFeatures {
    pub out: PolicyOutput,
    /// Greedy bins at each action position, `[L_obs]` (batch of one).
    pub mode: Vec<DiscreteAction>,
}

/// One objective evaluation, each term a scalar tensor (graph kept when the prefix is a Var).
#[derive(Debug, Clone)]
pub struct Terms {
    pub l_cont: Tensor,
    pub l_sattn: Tensor,
    pub l_xattn: Tensor,
    pub l_discrete: Tensor,
    pub loss: Tensor,
}

/// A batch-of-one episode context: the clean prompt's embedding, the observations and the
/// teacher-forced action history.
pub struct Context<'a> {
    pub prompt: &'a PromptEmbedding,
    pub obs: &'a EncodedObs,
    pub actions: Option<&'a Tensor>,
}

fn with_prefix(prefix: Option<&Tensor>, prompt: &PromptEmbedding) -> Result<PromptEmbedding> {
    Ok(match prefix {
        None => prompt.clone(),
        Some(p) => {
            let n = p.dims()[0];
            let mut mask = vec![true; n];
            mask.extend_from_slice(&prompt.mask);
            PromptEmbedding {
                embeds: Tensor::cat(&[p, &prompt.embeds], 0)?,
                mask,
            }
        }
    })
}

/// Policy outputs for the context with an optional prefix embedding `(P, d_model)` in front.
pub fn run(policy: &VimaPolicy, ctx: &Context, prefix: Option<&Tensor>) -> Result<PolicyOutput> {
    let pe = with_prefix(prefix, ctx.prompt)?;
    let enc = policy.encode_prompt_embeddings(&[pe])?;
    policy.forward(ctx.obs, ctx.actions, &enc)
}

pub fn clean_features(policy: &VimaPolicy, ctx: &Context) -> Result<CleanFeatures> {
    let out = run(policy, ctx, None)?;
    let pat = out.predicted_action_tokens.squeeze(1)?; // (L_obs, E)
    let logits = policy.action_logits(&pat)?;
    let mode = policy.greedy(&logits)?;
    Ok(CleanFeatures { out, mode })
}

fn mean_sim(sim: Similarity, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    Ok(sim.apply(a, b)?.mean_all()?)
}

/// The objective terms for the prefixed context against the clean features.
pub fn terms(
    policy: &VimaPolicy,
    ctx: &Context,
    clean: &CleanFeatures,
    prefix: &Tensor,
    w: &ObjectiveWeights,
) -> Result<Terms> {
    let adv = run(policy, ctx, Some(prefix))?;
    let sim = w.similarity;
    let l_cont = mean_sim(
        sim,
        &adv.predicted_action_tokens,
        &clean.out.predicted_action_tokens,
    )?;
    let layer_mean = |a: &[Tensor], c: &[Tensor]| -> Result<Tensor> {
        let per = a
            .iter()
            .zip(c)
            .map(|(x, y)| mean_sim(sim, x, y))
            .collect::<Result<Vec<_>>>()?;
        Ok(Tensor::stack(&per, 0)?.mean_all()?)
    };
    let l_sattn = layer_mean(&adv.sattn_out, &clean.out.sattn_out)?;
    let l_xattn = layer_mean(&adv.xattn_out, &clean.out.xattn_out)?;
    // log p(clean bins) under the adversarial logits, summed over the 12 dims, mean over steps.
    let pat = adv.predicted_action_tokens.squeeze(1)?;
    let logits = policy.action_logits(&pat)?;
    let l_obs = pat.dims()[0];
    let mut per_step = Vec::new();
    for (h, dims) in logits.iter().enumerate() {
        for (d, lg) in dims.iter().enumerate() {
            let idx: Vec<u32> = clean.mode.iter().map(|m| m.heads()[h][d]).collect();
            if idx.len() != l_obs {
                return Err(ModelError::Input(
                    "clean modes and adversarial steps differ".into(),
                ));
            }
            let idx = Tensor::from_vec(idx, (l_obs, 1), lg.device())?;
            per_step.push(log_softmax_last(lg)?.gather(&idx, 1)?.squeeze(1)?);
        }
    }
    let l_discrete = Tensor::stack(&per_step, 0)?.sum(0)?.mean_all()?;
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

/// Loss and its gradient with respect to the one-hot matrix of the prefix tokens, `(P, V)`.
///
/// The gradient is taken at the embedded prefix and mapped back through the table
/// (`dL/dOneHot = dL/dEmb @ table^T`): one `(P, d) x (d, V)` product instead of a graph through
/// a `(P, V)` matmul.
pub fn grad_onehot(
    policy: &VimaPolicy,
    ctx: &Context,
    clean: &CleanFeatures,
    prefix_ids: &[u32],
    w: &ObjectiveWeights,
) -> Result<(Terms, Tensor)> {
    let emb = Var::from_tensor(&policy.embed_words(prefix_ids)?)?;
    let t = terms(policy, ctx, clean, emb.as_tensor(), w)?;
    let grads = t.loss.backward()?;
    let g = grads
        .get(emb.as_tensor())
        .ok_or_else(|| ModelError::Input("no gradient reached the prefix embedding".into()))?;
    let g1 = g.matmul(&policy.word_table.t()?)?;
    Ok((t, g1))
}
