//! The T5 encoder of `t5_prompt_encoder.t5.encoder`, fed `inputs_embeds` with an attention
//! mask (upstream never reads the T5 token table), plus `t5_prompt_encoder_post_layer`.

use super::error::{ModelError, Result};
use super::nn::{additive_key_mask, merge_heads, softmax_last, split_heads, Linear, RmsNorm};
use super::weights::Weights;
use candle_core::{Device, Tensor};
use serde::Serialize;

/// t5-base's values for what the shapes cannot tell.
pub const T5_EPS: f64 = 1e-6;
pub const T5_MAX_DISTANCE: usize = 128;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct T5Config {
    pub d_model: usize,
    pub d_kv: usize,
    pub d_ff: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub relative_attention_num_buckets: usize,
    pub relative_attention_max_distance: usize,
    pub layer_norm_epsilon: f64,
}

#[derive(Debug, Clone)]
struct T5Block {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    attn_norm: RmsNorm,
    wi: Linear,
    wo: Linear,
    ff_norm: RmsNorm,
}

#[derive(Debug, Clone)]
pub struct T5PromptEncoder {
    pub config: T5Config,
    blocks: Vec<T5Block>,
    /// `(num_buckets, num_heads)`, only block 0 has it (shared by all blocks, as in T5).
    relative_attention_bias: Tensor,
    final_norm: RmsNorm,
    /// `None` when it is the identity (E == d_model upstream has no layer then).
    post_layer: Option<Linear>,
}

impl T5PromptEncoder {
    /// Reads `t5_prompt_encoder.t5.encoder.*` and the policy's `t5_prompt_encoder_post_layer`.
    pub fn load(w: &Weights, embed_dim: usize) -> Result<Self> {
        let enc = w.pp("t5_prompt_encoder.t5.encoder");
        let num_layers = enc.count_indexed("block", "layer.0.SelfAttention.q.weight");
        if num_layers == 0 {
            return Err(ModelError::MissingKey(
                enc.key("block.0.layer.0.SelfAttention.q.weight"),
            ));
        }
        let attn0 = enc.pp("block.0.layer.0.SelfAttention");
        let (rel, rd) = attn0.ranked("relative_attention_bias.weight", 2)?;
        let (num_buckets, num_heads) = (rd[0], rd[1]);
        let (_, qd) = attn0.ranked("q.weight", 2)?;
        let (inner, d_model) = (qd[0], qd[1]);
        if num_heads == 0 || inner % num_heads != 0 {
            return Err(ModelError::WrongShape {
                key: attn0.key("relative_attention_bias.weight"),
                expected: format!("(buckets, heads) with heads dividing {inner}"),
                found: rd,
            });
        }
        let d_kv = inner / num_heads;
        let (_, wid) = enc.ranked("block.0.layer.1.DenseReluDense.wi.weight", 2)?;
        let d_ff = wid[0];
        let config = T5Config {
            d_model,
            d_kv,
            d_ff,
            num_layers,
            num_heads,
            relative_attention_num_buckets: num_buckets,
            relative_attention_max_distance: T5_MAX_DISTANCE,
            layer_norm_epsilon: T5_EPS,
        };
        let mut blocks = Vec::with_capacity(num_layers);
        for i in 0..num_layers {
            let layer = enc.pp("block").pp(i).pp("layer");
            let (attn, ff) = (layer.pp("0.SelfAttention"), layer.pp("1.DenseReluDense"));
            blocks.push(T5Block {
                q: attn.pp("q").linear_no_bias(inner, d_model)?,
                k: attn.pp("k").linear_no_bias(inner, d_model)?,
                v: attn.pp("v").linear_no_bias(inner, d_model)?,
                o: attn.pp("o").linear_no_bias(d_model, inner)?,
                attn_norm: RmsNorm::new(layer.get("0.layer_norm.weight", &[d_model])?, T5_EPS),
                wi: ff.pp("wi").linear_no_bias(d_ff, d_model)?,
                wo: ff.pp("wo").linear_no_bias(d_model, d_ff)?,
                ff_norm: RmsNorm::new(layer.get("1.layer_norm.weight", &[d_model])?, T5_EPS),
            });
        }
        let final_norm = RmsNorm::new(enc.get("final_layer_norm.weight", &[d_model])?, T5_EPS);
        let post = w.pp("t5_prompt_encoder_post_layer");
        let post_layer = if post.contains("weight") {
            Some(post.linear_no_bias(embed_dim, d_model)?)
        } else if embed_dim == d_model {
            None
        } else {
            return Err(ModelError::MissingKey(post.key("weight")));
        };
        Ok(Self {
            config,
            blocks,
            relative_attention_bias: rel,
            final_norm,
            post_layer,
        })
    }

    /// T5's bidirectional relative-position bucket of `key - query`, in f32 as torch computes it.
    pub fn relative_position_bucket(rel: i64, num_buckets: usize, max_distance: usize) -> u32 {
        let nb = (num_buckets / 2) as i64;
        let mut bucket = if rel > 0 { nb } else { 0 };
        let rp = rel.abs();
        let max_exact = nb / 2;
        if rp < max_exact {
            bucket += rp;
        } else {
            let ratio = (rp as f32 / max_exact as f32).ln()
                / ((max_distance as f64 / max_exact as f64).ln() as f32)
                * (nb - max_exact) as f32;
            let large = (max_exact + ratio as i64).min(nb - 1);
            bucket += large;
        }
        bucket as u32
    }

    /// `(1, H, L, L)` position bias.
    fn position_bias(&self, l: usize, device: &Device) -> Result<Tensor> {
        let c = &self.config;
        let ids: Vec<u32> = (0..l)
            .flat_map(|q| {
                (0..l).map(move |k| {
                    Self::relative_position_bucket(
                        k as i64 - q as i64,
                        c.relative_attention_num_buckets,
                        c.relative_attention_max_distance,
                    )
                })
            })
            .collect();
        let ids = Tensor::from_vec(ids, l * l, device)?;
        let bias = self.relative_attention_bias.index_select(&ids, 0)?; // (L*L, H)
        Ok(bias
            .reshape((l, l, c.num_heads))?
            .permute((2, 0, 1))?
            .unsqueeze(0)?)
    }

    /// `x`: `(B, L, d_model)` input embeddings; `mask`: `(B, L)` 0/1 f32. Returns the encoder
    /// output after the final norm and the post layer, `(B, L, E)`.
    pub fn forward(&self, x: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let (_, l, _) = x.dims3()?;
        let bias = self
            .position_bias(l, x.device())?
            .broadcast_add(&additive_key_mask(mask)?)?;
        let h_n = self.config.num_heads;
        let mut h = x.clone();
        for b in &self.blocks {
            let n = b.attn_norm.forward(&h)?;
            let q = split_heads(&b.q.forward(&n)?, h_n)?;
            let k = split_heads(&b.k.forward(&n)?, h_n)?;
            let v = split_heads(&b.v.forward(&n)?, h_n)?;
            // T5 does not scale the scores by 1/sqrt(d_kv).
            let scores = q.matmul(&k.t()?)?.broadcast_add(&bias)?;
            let a = softmax_last(&scores)?.matmul(&v)?;
            h = (h + b.o.forward(&merge_heads(&a)?)?)?;
            let n = b.ff_norm.forward(&h)?;
            h = (&h + b.wo.forward(&b.wi.forward(&n)?.relu()?)?)?;
        }
        let h = self.final_norm.forward(&h)?;
        Ok(match &self.post_layer {
            Some(p) => p.forward(&h)?,
            None => h,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::T5PromptEncoder;

    /// T5's bucket rule in exact arithmetic; in f32 (as torch computes it) every value from
    /// -300 to 300 lands in the same bucket, including the exact powers of two (16, 32, 64).
    fn reference(rel: i64) -> u32 {
        let (nb, max_exact) = (16i64, 8i64);
        let mut b = if rel > 0 { nb } else { 0 };
        let rp = rel.abs();
        b += if rp < max_exact {
            rp
        } else {
            let v = ((rp as f64 / 8.0).ln() / (128f64 / 8.0).ln() * 8.0) as i64;
            (max_exact + v).min(nb - 1)
        };
        b as u32
    }

    #[test]
    fn relative_position_buckets_match_t5() {
        for rel in -300..=300 {
            assert_eq!(
                T5PromptEncoder::relative_position_bucket(rel, 32, 128),
                reference(rel),
                "rel {rel}"
            );
        }
        // Spot values of the rule: exact below 8, log-spaced above, capped at 15 (+16 for keys after).
        assert_eq!(T5PromptEncoder::relative_position_bucket(-7, 32, 128), 7);
        assert_eq!(T5PromptEncoder::relative_position_bucket(7, 32, 128), 23);
        assert_eq!(T5PromptEncoder::relative_position_bucket(-64, 32, 128), 14);
        assert_eq!(T5PromptEncoder::relative_position_bucket(-500, 32, 128), 15);
        assert_eq!(T5PromptEncoder::relative_position_bucket(500, 32, 128), 31);
    }
}
