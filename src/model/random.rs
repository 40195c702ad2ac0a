//! Random-weight policies with an upstream key set and shapes, for tests and benchmarks.

use super::checkpoint::KEY_PREFIX;
use super::config::Cfg;
use super::error::{ModelError, Result};
use super::weights::Weights;
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use std::collections::BTreeMap;

/// `n` samples of N(0, std^2) by Box-Muller from a seeded ChaCha stream (candle's CPU device
/// cannot be seeded).
pub fn randn_vec(n: usize, std: f32, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut v = Vec::with_capacity(n + 1);
    while v.len() < n {
        let u1: f32 = rng.random::<f32>().max(f32::MIN_POSITIVE);
        let u2: f32 = rng.random::<f32>();
        let r = (-2.0 * u1.ln()).sqrt() * std;
        let th = 2.0 * std::f32::consts::PI * u2;
        v.push(r * th.cos());
        v.push(r * th.sin());
    }
    v.truncate(n);
    v
}

/// A seeded N(0, std^2) tensor.
pub fn randn(shape: &[usize], std: f32, seed: u64) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = shape.iter().product();
    Ok(Tensor::from_vec(
        randn_vec(n, std, &mut rng),
        shape,
        &Device::Cpu,
    )?)
}

/// Upstream's state-dict key listings (names, shapes, dtypes of the 2M and 200M checkpoints):
/// the shapes `harness bench` builds random weights with, and the key sets the loader tests
/// check.
pub const UPSTREAM_KEYS_JSON: &str = include_str!("upstream_state_dict_keys.json");

#[derive(Debug, Clone, Deserialize)]
pub struct KeySpec {
    pub cfg: Cfg,
    pub n_params_total: u64,
    /// `(key with policy. prefix, shape, dtype)`.
    pub keys: Vec<(String, Vec<usize>, String)>,
    pub numel_by_module: BTreeMap<String, u64>,
}

/// The upstream spec named `name` (`"2M"` or `"200M"`).
pub fn upstream_spec(name: &str) -> Result<KeySpec> {
    let all: BTreeMap<String, KeySpec> =
        serde_json::from_str(UPSTREAM_KEYS_JSON).map_err(|e| ModelError::Config(e.to_string()))?;
    all.get(name)
        .cloned()
        .ok_or_else(|| ModelError::Config(format!("no upstream key spec `{name}` (have 2M, 200M)")))
}

/// A state dict with every key and shape of `spec`: floats N(0, 0.02) from `seed`, position
/// buffers as upstream fills them, the causal bias as a lower triangle.
pub fn random_weights(spec: &KeySpec, seed: u64) -> Result<Weights> {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut tensors = BTreeMap::new();
    for (key, shape, dtype) in &spec.keys {
        let k = key.strip_prefix(KEY_PREFIX).unwrap_or(key).to_string();
        let t = match dtype.as_str() {
            "int64" => {
                let n: usize = shape.iter().product();
                Tensor::arange(0i64, n as i64, &dev)?.reshape(shape.as_slice())?
            }
            _ if k.ends_with(".attn.bias") => {
                let n = shape[shape.len() - 1];
                Tensor::tril2(n, DType::F32, &dev)?.reshape(shape.as_slice())?
            }
            _ => {
                let n = shape.iter().product();
                Tensor::from_vec(randn_vec(n, 0.02, &mut rng), shape.as_slice(), &dev)?
            }
        };
        tensors.insert(k, t);
    }
    Ok(Weights::new(tensors))
}

/// Every hidden size of a policy with the upstream key layout, for random-init training.
/// Upstream hard-codes all but the first four; a small policy chooses them all.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicySizes {
    pub embed_dim: usize,
    pub xf_n_layers: usize,
    pub sattn_n_heads: usize,
    pub xattn_n_heads: usize,
    /// Feed-forward width of the self- and cross-attention blocks (upstream 4 E).
    pub xf_ff: usize,
    pub vit_width: usize,
    pub vit_layers: usize,
    pub vit_heads: usize,
    pub vit_output: usize,
    /// Hidden and output width of the bbox MLPs (upstream 768).
    pub bbox_hidden: usize,
    pub t5_d_model: usize,
    pub t5_layers: usize,
    pub t5_heads: usize,
    pub t5_d_kv: usize,
    pub t5_d_ff: usize,
    /// Word table rows: the tokenizer's size.
    pub vocab: usize,
    /// Per-head action embedding width (upstream 256).
    pub action_embed: usize,
    /// Action decoder hidden width (upstream 512).
    pub action_hidden: usize,
}

/// Rows of the position tables and the causal mask, as upstream.
const POSITIONS: usize = 512;
const XATTN_POSITIONS: usize = 256;
const T5_BUCKETS: usize = 32;
/// Bins per dim of each action head, upstream's discretisation.
const HEAD_BINS: [(&str, &[usize]); 4] = [
    ("pose0_position", &[50, 100]),
    ("pose0_rotation", &[50, 50, 50, 50]),
    ("pose1_position", &[50, 100]),
    ("pose1_rotation", &[50, 50, 50, 50]),
];

impl PolicySizes {
    /// About 2M parameters with a 2000-piece vocabulary: the default for training on CPUs.
    pub fn small(vocab: usize) -> Self {
        Self {
            embed_dim: 128,
            xf_n_layers: 2,
            sattn_n_heads: 4,
            xattn_n_heads: 4,
            xf_ff: 256,
            vit_width: 64,
            vit_layers: 1,
            vit_heads: 4,
            vit_output: 64,
            bbox_hidden: 64,
            t5_d_model: 128,
            t5_layers: 2,
            t5_heads: 4,
            t5_d_kv: 32,
            t5_d_ff: 256,
            vocab,
            action_embed: 64,
            action_hidden: 128,
        }
    }

    /// A few thousand parameters per block, for tests.
    pub fn tiny(vocab: usize) -> Self {
        Self {
            embed_dim: 16,
            xf_n_layers: 1,
            sattn_n_heads: 2,
            xattn_n_heads: 2,
            xf_ff: 32,
            vit_width: 16,
            vit_layers: 1,
            vit_heads: 2,
            vit_output: 16,
            bbox_hidden: 16,
            t5_d_model: 16,
            t5_layers: 1,
            t5_heads: 2,
            t5_d_kv: 8,
            t5_d_ff: 32,
            vocab,
            action_embed: 8,
            action_hidden: 16,
        }
    }

    pub fn cfg(&self) -> Cfg {
        Cfg {
            embed_dim: self.embed_dim,
            xf_n_layers: self.xf_n_layers,
            sattn_n_heads: self.sattn_n_heads,
            xattn_n_heads: self.xattn_n_heads,
            vit_heads: Some(self.vit_heads),
        }
    }

    /// Every key (without the `policy.` prefix), shape and dtype of a policy of these sizes,
    /// in upstream's layout.
    pub fn keys(&self) -> Vec<(String, Vec<usize>, String)> {
        let mut k: Vec<(String, Vec<usize>, String)> = Vec::new();
        let mut f =
            |name: String, shape: &[usize]| k.push((name, shape.to_vec(), "float32".into()));
        let e = self.embed_dim;
        let (ff, w, d) = (self.xf_ff, self.vit_width, self.t5_d_model);
        // Decoder.
        let g = "xattn_gpt";
        f(format!("{g}.positions_embed.weight"), &[POSITIONS, e]);
        f(
            format!("{g}.xattn_positions_embed.weight"),
            &[XATTN_POSITIONS, e],
        );
        for i in 0..self.xf_n_layers {
            let h = format!("{g}.h.{i}");
            f(format!("{h}.attn.bias"), &[1, 1, POSITIONS, POSITIONS]);
            f(format!("{h}.attn.c_attn.weight"), &[e, 3 * e]);
            f(format!("{h}.attn.c_attn.bias"), &[3 * e]);
            f(format!("{h}.attn.c_proj.weight"), &[e, e]);
            f(format!("{h}.attn.c_proj.bias"), &[e]);
            for ln in ["ln_1", "ln_2"] {
                f(format!("{h}.{ln}.weight"), &[e]);
                f(format!("{h}.{ln}.bias"), &[e]);
            }
            f(format!("{h}.mlp.c_fc.weight"), &[e, ff]);
            f(format!("{h}.mlp.c_fc.bias"), &[ff]);
            f(format!("{h}.mlp.c_proj.weight"), &[ff, e]);
            f(format!("{h}.mlp.c_proj.bias"), &[e]);
            f(format!("{h}.mlp.gated_layer.weight"), &[ff, e]);
            let x = format!("{g}.xattns.{i}");
            for ln in ["layernorm", "ln"] {
                f(format!("{x}.{ln}.weight"), &[e]);
                f(format!("{x}.{ln}.bias"), &[e]);
            }
            f(format!("{x}.query.weight"), &[e, e]);
            f(format!("{x}.key_value.weight"), &[2 * e, e]);
            f(format!("{x}.attention_out.weight"), &[e, e]);
            f(format!("{x}.linear1.weight"), &[ff, e]);
            f(format!("{x}.linear2.weight"), &[e, ff]);
            f(format!("{x}.gated_layer.weight"), &[ff, e]);
        }
        // Object encoder.
        let v = "obj_encoder.cropped_img_encoder.vit";
        f(format!("{v}.cls_token"), &[w]);
        f(format!("{v}.pos_embed"), &[5, w]);
        f(format!("{v}.projection"), &[w, self.vit_output]);
        f(format!("{v}.conv1.weight"), &[w, 3, 16, 16]);
        for ln in ["ln_pre", "ln_post"] {
            f(format!("{v}.{ln}.weight"), &[w]);
            f(format!("{v}.{ln}.bias"), &[w]);
        }
        for i in 0..self.vit_layers {
            let b = format!("{v}.blocks.{i}");
            f(format!("{b}.attn.in_proj_weight"), &[3 * w, w]);
            f(format!("{b}.attn.in_proj_bias"), &[3 * w]);
            f(format!("{b}.attn.out_proj.weight"), &[w, w]);
            f(format!("{b}.attn.out_proj.bias"), &[w]);
            for ln in ["ln_1", "ln_2"] {
                f(format!("{b}.{ln}.weight"), &[w]);
                f(format!("{b}.{ln}.bias"), &[w]);
            }
            f(format!("{b}.mlp.c_fc.weight"), &[4 * w, w]);
            f(format!("{b}.mlp.c_fc.bias"), &[4 * w]);
            f(format!("{b}.mlp.c_proj.weight"), &[w, 4 * w]);
            f(format!("{b}.mlp.c_proj.bias"), &[w]);
        }
        let bh = self.bbox_hidden;
        for view in crate::prompt::VIEWS {
            let m = format!("obj_encoder.bbox_mlp.{view}");
            for (j, din) in [(0, 4), (3, bh), (6, bh)] {
                f(format!("{m}.{j}.weight"), &[bh, din]);
                f(format!("{m}.{j}.bias"), &[bh]);
            }
            let p = format!("obj_encoder.pre_transformer_layer.{view}");
            f(format!("{p}.weight"), &[e, self.vit_output + bh]);
            f(format!("{p}.bias"), &[e]);
        }
        f("end_effector_encoder.weight".into(), &[2, 2]);
        f("obs_fusion_layer.weight".into(), &[e, e + 2]);
        f("obs_fusion_layer.bias".into(), &[e]);
        // Actions.
        let a = self.action_embed;
        for (head, bins) in HEAD_BINS {
            let p = format!("action_encoder._embed_dict.{head}._layer");
            f(format!("{p}.0.weight"), &[a, bins.len()]);
            f(format!("{p}.0.bias"), &[a]);
            f(format!("{p}.3.weight"), &[a, a]);
            f(format!("{p}.3.bias"), &[a]);
        }
        f("action_encoder._post_layer.weight".into(), &[e, 4 * a]);
        f("action_encoder._post_layer.bias".into(), &[e]);
        let ah = self.action_hidden;
        for (head, bins) in HEAD_BINS {
            for (dim, &n) in bins.iter().enumerate() {
                let p = format!("action_decoder._decoders.{head}.mlps.{dim}");
                for (j, din, dout) in [(0, e, ah), (3, ah, ah), (6, ah, n)] {
                    f(format!("{p}.{j}.weight"), &[dout, din]);
                    f(format!("{p}.{j}.bias"), &[dout]);
                }
            }
        }
        // Prompt.
        f(
            "prompt_embedding._embed_layer.weight".into(),
            &[self.vocab, d],
        );
        let t = "t5_prompt_encoder.t5.encoder";
        let inner = self.t5_heads * self.t5_d_kv;
        for i in 0..self.t5_layers {
            let b = format!("{t}.block.{i}.layer");
            for q in ["q", "k", "v"] {
                f(format!("{b}.0.SelfAttention.{q}.weight"), &[inner, d]);
            }
            f(format!("{b}.0.SelfAttention.o.weight"), &[d, inner]);
            if i == 0 {
                f(
                    format!("{b}.0.SelfAttention.relative_attention_bias.weight"),
                    &[T5_BUCKETS, self.t5_heads],
                );
            }
            f(format!("{b}.0.layer_norm.weight"), &[d]);
            f(
                format!("{b}.1.DenseReluDense.wi.weight"),
                &[self.t5_d_ff, d],
            );
            f(
                format!("{b}.1.DenseReluDense.wo.weight"),
                &[d, self.t5_d_ff],
            );
            f(format!("{b}.1.layer_norm.weight"), &[d]);
        }
        f(format!("{t}.final_layer_norm.weight"), &[d]);
        if d != e {
            f("t5_prompt_encoder_post_layer.weight".into(), &[e, d]);
        }
        for (j, din, dout) in [(0, e, d), (3, d, d), (6, d, d)] {
            f(format!("prompt_obj_post_layer.{j}.weight"), &[dout, din]);
            f(format!("prompt_obj_post_layer.{j}.bias"), &[dout]);
        }
        for (name, n) in [
            (format!("{g}.position_ids"), POSITIONS),
            (format!("{g}.xattn_position_ids"), XATTN_POSITIONS),
        ] {
            k.push((name, vec![n], "int64".into()));
        }
        for i in 0..self.xf_n_layers {
            k.push((
                format!("{g}.xattns.{i}.kv_position_ids"),
                vec![XATTN_POSITIONS],
                "int64".into(),
            ));
        }
        k
    }

    /// The sizes of a policy's weights (as [`PolicySizes::keys`] lays them out): what a later
    /// training stage starts from when it is given no sizes of its own.
    pub fn of_weights(cfg: &Cfg, w: &Weights) -> Result<Self> {
        let v = "obj_encoder.cropped_img_encoder.vit";
        let t = "t5_prompt_encoder.t5.encoder.block";
        let dim = |key: &str, i: usize| -> Result<usize> {
            let d = w.dims(key)?;
            d.get(i).copied().ok_or_else(|| ModelError::WrongShape {
                key: key.to_string(),
                expected: format!("at least {} dims", i + 1),
                found: d,
            })
        };
        let vit_width = dim(&format!("{v}.conv1.weight"), 0)?;
        let t5_heads = dim(
            &format!("{t}.0.layer.0.SelfAttention.relative_attention_bias.weight"),
            1,
        )?;
        Ok(Self {
            embed_dim: cfg.embed_dim,
            xf_n_layers: cfg.xf_n_layers,
            sattn_n_heads: cfg.sattn_n_heads,
            xattn_n_heads: cfg.xattn_n_heads,
            xf_ff: dim("xattn_gpt.h.0.mlp.c_fc.weight", 1)?,
            vit_width,
            vit_layers: w.count_indexed(&format!("{v}.blocks."), ".attn.in_proj_weight"),
            vit_heads: cfg.vit_heads_for(vit_width)?,
            vit_output: dim(&format!("{v}.projection"), 1)?,
            bbox_hidden: dim("obj_encoder.bbox_mlp.front.0.weight", 0)?,
            t5_d_model: dim("prompt_embedding._embed_layer.weight", 1)?,
            t5_layers: w.count_indexed(&format!("{t}."), ".layer.0.SelfAttention.q.weight"),
            t5_heads,
            t5_d_kv: dim(&format!("{t}.0.layer.0.SelfAttention.q.weight"), 0)? / t5_heads.max(1),
            t5_d_ff: dim(&format!("{t}.0.layer.1.DenseReluDense.wi.weight"), 0)?,
            vocab: dim("prompt_embedding._embed_layer.weight", 0)?,
            action_embed: dim(
                "action_encoder._embed_dict.pose0_position._layer.0.weight",
                0,
            )?,
            action_hidden: dim("action_decoder._decoders.pose0_position.mlps.0.0.weight", 0)?,
        })
    }

    /// Learned parameters (buffers excluded).
    pub fn n_params(&self) -> usize {
        self.keys()
            .iter()
            .filter(|(k, _, d)| d == "float32" && !k.ends_with(".attn.bias"))
            .map(|(_, s, _)| s.iter().product::<usize>())
            .sum()
    }
}

/// Whether a float key is a norm scale (initialised to one).
fn is_norm_weight(key: &str) -> bool {
    key.ends_with("layer_norm.weight")
        || [
            ".ln_1.",
            ".ln_2.",
            ".ln.",
            ".layernorm.",
            "ln_pre.",
            "ln_post.",
        ]
        .iter()
        .any(|p| key.contains(p) && key.ends_with(".weight"))
}

/// A fresh policy of `sizes` for training: weights N(0, 0.02), biases zero, norm scales one,
/// position buffers and the causal mask as upstream. Keys without the `policy.` prefix.
/// The fan-in of a projection weight, `None` for embedding tables (which keep N(0, 0.02)).
/// Projections get N(0, 1/fan_in): with 0.02 everywhere the bbox path (MLP, pre-transformer
/// layer, fusion layer) shrinks positions by ~1e-4 before they reach the decoder, and
/// behaviour cloning sits at the marginal action distribution for thousands of steps.
fn fan_in(key: &str, shape: &[usize]) -> Option<usize> {
    const TABLES: [&str; 8] = [
        "positions_embed",
        "cls_token",
        "pos_embed",
        "end_effector_encoder",
        "prompt_embedding",
        "shared",
        "embed_tokens",
        "relative_attention_bias",
    ];
    if TABLES.iter().any(|t| key.contains(t)) || shape.len() < 2 {
        return None;
    }
    // GPT Conv1D weights and the ViT output projection are (in, out); the rest is torch's
    // (out, in[, kh, kw]).
    let conv1d = key.contains("xattn_gpt.h.") || key.ends_with("vit.projection");
    Some(if conv1d {
        shape[0]
    } else {
        shape[1..].iter().product()
    })
}

pub fn init_weights(sizes: &PolicySizes, seed: u64) -> Result<Weights> {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut tensors = BTreeMap::new();
    for (k, shape, dtype) in sizes.keys() {
        let n: usize = shape.iter().product();
        let t = if dtype == "int64" {
            Tensor::arange(0i64, n as i64, &dev)?.reshape(shape.as_slice())?
        } else if k.ends_with(".attn.bias") {
            let m = shape[shape.len() - 1];
            Tensor::tril2(m, DType::F32, &dev)?.reshape(shape.as_slice())?
        } else if is_norm_weight(&k) {
            Tensor::ones(shape.as_slice(), DType::F32, &dev)?
        } else if k.ends_with(".bias") || k.ends_with("_bias") && !k.contains("relative") {
            Tensor::zeros(shape.as_slice(), DType::F32, &dev)?
        } else {
            let std = match fan_in(&k, &shape) {
                Some(f) => 1.0 / (f as f32).sqrt(),
                None => 0.02,
            };
            Tensor::from_vec(randn_vec(n, std, &mut rng), shape.as_slice(), &dev)?
        };
        tensors.insert(k, t);
    }
    Ok(Weights::new(tensors))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_read_back_from_weights() {
        // Every field unlike the others, so a size read from the wrong tensor shows.
        let odd = PolicySizes {
            xf_ff: 24,
            vit_width: 32,
            vit_layers: 3,
            vit_output: 20,
            bbox_hidden: 12,
            t5_d_model: 28,
            t5_layers: 2,
            t5_heads: 4,
            t5_d_kv: 6,
            t5_d_ff: 40,
            action_embed: 10,
            action_hidden: 18,
            ..PolicySizes::tiny(37)
        };
        for sizes in [PolicySizes::small(3042), PolicySizes::tiny(37), odd] {
            let w = init_weights(&sizes, 0).unwrap();
            assert_eq!(PolicySizes::of_weights(&sizes.cfg(), &w).unwrap(), sizes);
        }
    }
}
