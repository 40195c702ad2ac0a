//! `xattn_gpt`: the decoder. Each layer cross-attends from the observation/action sequence to
//! the prompt (`xattns.i`), then runs a causal GPT-1 block over the sequence (`h.i`).

use super::error::{ModelError, Result};
use super::nn::{additive_key_mask, merge_heads, softmax_last, split_heads, LayerNorm, Linear};
use super::weights::Scope;
use candle_core::{Device, Tensor};

const LN_EPS: f64 = 1e-5;
/// The causal mask fill of the GPT-1 attention (`w * b + -1e4 * (1 - b)`).
const CAUSAL_FILL: f64 = -1e4;

#[derive(Debug, Clone)]
struct XAttention {
    layernorm: LayerNorm,
    query: Linear,
    key_value: Linear,
    attention_out: Linear,
    ln: LayerNorm,
    linear1: Linear,
    linear2: Linear,
    gated_layer: Linear,
}

#[derive(Debug, Clone)]
struct GptBlock {
    c_attn: Linear,
    c_proj: Linear,
    ln_1: LayerNorm,
    c_fc: Linear,
    mlp_proj: Linear,
    gated_layer: Linear,
    ln_2: LayerNorm,
}

#[derive(Debug, Clone)]
pub struct XAttnGpt {
    pub embed_dim: usize,
    pub n_layers: usize,
    pub sattn_heads: usize,
    pub xattn_heads: usize,
    pub ff_dim: usize,
    positions_embed: Tensor,
    xattn_positions_embed: Tensor,
    xattns: Vec<XAttention>,
    h: Vec<GptBlock>,
}

/// The decoder's outputs: the final hidden states and every intermediate feature the attacks
/// read, all batch-first `(B, L, E)`.
#[derive(Debug, Clone)]
pub struct XAttnGptOutput {
    pub hidden: Tensor,
    pub xattn_out: Vec<Tensor>,
    pub sattn_out: Vec<Tensor>,
}

impl XAttnGpt {
    /// `w`: the scope `xattn_gpt`.
    pub fn load(
        w: &Scope,
        e: usize,
        n_layers: usize,
        sattn_heads: usize,
        xattn_heads: usize,
    ) -> Result<Self> {
        let found = w.count_indexed("h", "attn.c_attn.weight");
        if found != n_layers {
            return Err(ModelError::Config(format!(
                "cfg says xf_n_layers = {n_layers}, the checkpoint has {found} `{}` blocks",
                w.key("h.N")
            )));
        }
        let (positions_embed, pd) = w.ranked("positions_embed.weight", 2)?;
        if pd[1] != e {
            return Err(ModelError::WrongShape {
                key: w.key("positions_embed.weight"),
                expected: format!("(n, {e})"),
                found: pd,
            });
        }
        let (xattn_positions_embed, xd) = w.ranked("xattn_positions_embed.weight", 2)?;
        if xd[1] != e {
            return Err(ModelError::WrongShape {
                key: w.key("xattn_positions_embed.weight"),
                expected: format!("(n, {e})"),
                found: xd,
            });
        }
        let (_, fd) = w.ranked("h.0.mlp.c_fc.weight", 2)?;
        let ff = fd[1];
        let (_, xfd) = w.ranked("xattns.0.linear1.weight", 2)?;
        let xff = xfd[0];
        let mut xattns = Vec::new();
        let mut h = Vec::new();
        for i in 0..n_layers {
            let x = w.pp("xattns").pp(i);
            xattns.push(XAttention {
                layernorm: x.pp("layernorm").layer_norm(e, LN_EPS)?,
                query: x.pp("query").linear_no_bias(e, e)?,
                key_value: x.pp("key_value").linear_no_bias(2 * e, e)?,
                attention_out: x.pp("attention_out").linear_no_bias(e, e)?,
                ln: x.pp("ln").layer_norm(e, LN_EPS)?,
                linear1: x.pp("linear1").linear_no_bias(xff, e)?,
                linear2: x.pp("linear2").linear_no_bias(e, xff)?,
                gated_layer: x.pp("gated_layer").linear_no_bias(xff, e)?,
            });
            let b = w.pp("h").pp(i);
            // GPT-2's Conv1D: weight (in, out).
            let conv = |k: &str, i_: usize, o: usize| -> Result<Linear> {
                let c = b.pp(k);
                let (w, bias) = (c.get("weight", &[i_, o])?, c.get("bias", &[o])?);
                Ok(Linear::from_conv1d(w, Some(bias))?)
            };
            h.push(GptBlock {
                c_attn: conv("attn.c_attn", e, 3 * e)?,
                c_proj: conv("attn.c_proj", e, e)?,
                ln_1: b.pp("ln_1").layer_norm(e, LN_EPS)?,
                c_fc: conv("mlp.c_fc", e, ff)?,
                mlp_proj: conv("mlp.c_proj", ff, e)?,
                gated_layer: b.pp("mlp.gated_layer").linear_no_bias(ff, e)?,
                ln_2: b.pp("ln_2").layer_norm(e, LN_EPS)?,
            });
        }
        Ok(Self {
            embed_dim: e,
            n_layers,
            sattn_heads,
            xattn_heads,
            ff_dim: ff,
            positions_embed,
            xattn_positions_embed,
            xattns,
            h,
        })
    }

    pub fn max_positions(&self) -> usize {
        self.positions_embed.dims()[0]
    }

    pub fn max_prompt_positions(&self) -> usize {
        self.xattn_positions_embed.dims()[0]
    }

    /// `tokens`: `(B, L, E)`, `mask`: `(B, L)` 0/1 f32 with `positions` `(B, L)` u32;
    /// `prompt`: `(B, Lp, E)` with `prompt_mask` `(B, Lp)` and `prompt_positions`.
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        tokens: &Tensor,
        mask: &Tensor,
        positions: &Tensor,
        prompt: &Tensor,
        prompt_mask: &Tensor,
        prompt_positions: &Tensor,
    ) -> Result<XAttnGptOutput> {
        let (b, l, e) = tokens.dims3()?;
        let lp = prompt.dims()[1];
        if l > self.max_positions() || lp > self.max_prompt_positions() {
            return Err(ModelError::Input(format!(
                "sequence of {l} tokens and prompt of {lp} tokens; the model takes at most {} and {}",
                self.max_positions(),
                self.max_prompt_positions()
            )));
        }
        let embed = |table: &Tensor, ids: &Tensor| -> Result<Tensor> {
            let (bb, ll) = ids.dims2()?;
            Ok(table
                .index_select(&ids.flatten_all()?, 0)?
                .reshape((bb, ll, e))?)
        };
        let mut x = (tokens + embed(&self.positions_embed, positions)?)?;
        let prompt = (prompt + embed(&self.xattn_positions_embed, prompt_positions)?)?;
        let prompt_add = additive_key_mask(prompt_mask)?;
        let self_add = additive_key_mask(mask)?;
        let causal = causal_tril(l, tokens.device())?.to_dtype(tokens.dtype())?;
        let causal_add = ((causal.neg()? + 1.0)? * CAUSAL_FILL)?;
        let mut xattn_out = Vec::with_capacity(self.n_layers);
        let mut sattn_out = Vec::with_capacity(self.n_layers);
        for (xa, blk) in self.xattns.iter().zip(&self.h) {
            // Cross-attention: queries from the normalised sequence, keys/values from the
            // un-normalised prompt.
            let q = split_heads(
                &xa.query.forward(&xa.layernorm.forward(&x)?)?,
                self.xattn_heads,
            )?;
            let kv = xa.key_value.forward(&prompt)?;
            let k = split_heads(&kv.narrow(2, 0, e)?, self.xattn_heads)?;
            let v = split_heads(&kv.narrow(2, e, e)?, self.xattn_heads)?;
            let hd = (e / self.xattn_heads) as f64;
            let s = (q.matmul(&k.t()?)? / hd.sqrt())?.broadcast_add(&prompt_add)?;
            let a = merge_heads(&softmax_last(&s)?.matmul(&v)?)?;
            let a = (xa.attention_out.forward(&a)? + &x)?;
            let f = xa.linear1.forward(&xa.ln.forward(&a)?)?.gelu_erf()?;
            let f = (f * xa.gated_layer.forward(&a)?)?;
            x = (xa.linear2.forward(&f)? + &a)?;
            xattn_out.push(x.clone());

            // GPT-1 block, post-LN.
            let qkv = blk.c_attn.forward(&x)?;
            let q = split_heads(&qkv.narrow(2, 0, e)?, self.sattn_heads)?;
            let k = split_heads(&qkv.narrow(2, e, e)?, self.sattn_heads)?;
            let v = split_heads(&qkv.narrow(2, 2 * e, e)?, self.sattn_heads)?;
            let hd = (e / self.sattn_heads) as f64;
            let s = (q.matmul(&k.t()?)? / hd.sqrt())?;
            let s = s.broadcast_mul(&causal)?.broadcast_add(&causal_add)?;
            let s = s.broadcast_add(&self_add)?;
            let a = merge_heads(&softmax_last(&s)?.matmul(&v)?)?;
            let a = blk.c_proj.forward(&a)?;
            let n = blk.ln_1.forward(&(&x + a)?)?;
            let m = blk.c_fc.forward(&n)?.gelu_erf()?;
            let m = blk.mlp_proj.forward(&(m * blk.gated_layer.forward(&n)?)?)?;
            x = blk.ln_2.forward(&(&n + m)?)?;
            sattn_out.push(x.clone());
        }
        let _ = b;
        Ok(XAttnGptOutput {
            hidden: x,
            xattn_out,
            sattn_out,
        })
    }
}

/// Lower-triangular ones `(1, 1, L, L)`.
fn causal_tril(l: usize, dev: &Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..l)
        .flat_map(|i| (0..l).map(move |j| if j <= i { 1.0 } else { 0.0 }))
        .collect();
    Ok(Tensor::from_vec(v, (1, 1, l, l), dev)?)
}
