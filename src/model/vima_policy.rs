//! `VIMAPolicy`: ties the prompt encoder, the object encoder, the decoder and the action
//! heads together, with the intermediate features the attacks read.

use super::action_decoder::ActionDecoder;
use super::action_embd::{ActionEmbedding, ACTION_HEADS};
use super::config::Cfg;
use super::error::{ModelError, Result};
use super::nn::{positions_from_mask, Linear, Mlp};
use super::obj_encoder::{load_mlp, ObjEncoder};
use super::t5_prompt_encoder::T5PromptEncoder;
use super::weights::{is_buffer_key, Weights};
use super::xattn_gpt::XAttnGpt;
use crate::prompt::{Objects, Prompt, PromptItem, CROP_LEN, CROP_SIZE};
use candle_core::{Device, IndexOp, Tensor};

/// Keys upstream stores but never reads: the tied T5 token table (upstream feeds embeddings).
pub fn is_unused_key(key: &str) -> bool {
    key == "t5_prompt_encoder.t5.shared.weight"
        || key == "t5_prompt_encoder.t5.encoder.embed_tokens.weight"
}

/// A discrete action: bins per dimension of each head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub struct DiscreteAction {
    pub pose0_position: [u32; 2],
    pub pose0_rotation: [u32; 4],
    pub pose1_position: [u32; 2],
    pub pose1_rotation: [u32; 4],
}

impl DiscreteAction {
    /// Bins per head in [`ACTION_HEADS`] order.
    pub fn heads(&self) -> [&[u32]; 4] {
        [
            &self.pose0_position,
            &self.pose0_rotation,
            &self.pose1_position,
            &self.pose1_rotation,
        ]
    }

    pub fn from_heads(h: &[Vec<u32>]) -> Result<Self> {
        let take = |i: usize, n: usize| -> Result<Vec<u32>> {
            let v = h.get(i).cloned().unwrap_or_default();
            if v.len() != n {
                return Err(ModelError::Input(format!(
                    "action head {} has {} dims, expected {n}",
                    ACTION_HEADS[i].0,
                    v.len()
                )));
            }
            Ok(v)
        };
        let (a, b, c, d) = (take(0, 2)?, take(1, 4)?, take(2, 2)?, take(3, 4)?);
        Ok(Self {
            pose0_position: [a[0], a[1]],
            pose0_rotation: [b[0], b[1], b[2], b[3]],
            pose1_position: [c[0], c[1]],
            pose1_rotation: [d[0], d[1], d[2], d[3]],
        })
    }
}

/// One prompt as a sequence of T5 input embeddings with its mask, before the T5 encoder.
#[derive(Debug, Clone)]
pub struct PromptEmbedding {
    /// `(L, d_model)`.
    pub embeds: Tensor,
    pub mask: Vec<bool>,
}

/// Encoded prompts, batch-first.
#[derive(Debug, Clone)]
pub struct EncodedPrompt {
    /// `(B, L, E)`.
    pub tokens: Tensor,
    /// `(B, L)` 0/1 f32.
    pub mask: Tensor,
    pub mask_bool: Vec<Vec<bool>>,
}

/// Encoded observations, step-first as upstream.
#[derive(Debug, Clone)]
pub struct EncodedObs {
    /// `(L_obs, B, Q2, E)`.
    pub tokens: Tensor,
    /// `[L_obs][B][Q2]`.
    pub mask: Vec<Vec<Vec<bool>>>,
}

/// The decoder's outputs.
#[derive(Debug, Clone)]
pub struct PolicyOutput {
    /// D_c, `(L_obs, B, E)`.
    pub predicted_action_tokens: Tensor,
    /// Each cross-attention layer's output, `(B, L, E)`.
    pub xattn_out: Vec<Tensor>,
    /// Each self-attention block's output, `(B, L, E)`.
    pub sattn_out: Vec<Tensor>,
}

#[derive(Debug, Clone)]
pub struct VimaPolicy {
    pub cfg: Cfg,
    pub device: Device,
    /// `prompt_embedding._embed_layer.weight`, `(V, d_model)`.
    pub word_table: Tensor,
    pub t5: T5PromptEncoder,
    pub obj_encoder: ObjEncoder,
    prompt_obj_post_layer: Mlp,
    end_effector_encoder: Tensor,
    obs_fusion_layer: Linear,
    pub action_encoder: ActionEmbedding,
    pub action_decoder: ActionDecoder,
    pub xattn_gpt: XAttnGpt,
}

/// Objects of many images padded per view to `n_max`, as tensors.
struct ObjectBatch {
    crops: [Tensor; 2],
    bbox: [Tensor; 2],
    /// Per image, front then top.
    mask: Vec<Vec<bool>>,
}

fn batch_objects(images: &[&Objects], n_max: [usize; 2], dev: &Device) -> Result<ObjectBatch> {
    let n = images.len();
    let mut crops = Vec::with_capacity(2);
    let mut bbox = Vec::with_capacity(2);
    let mut mask = vec![Vec::with_capacity(n_max[0] + n_max[1]); n];
    for (v, &q) in n_max.iter().enumerate() {
        let mut c = vec![0u8; n * q * CROP_LEN];
        let mut b = vec![0f32; n * q * 4];
        for (i, img) in images.iter().enumerate() {
            let vo = &img.views[v];
            if vo.crops.len() != vo.len() || vo.bboxes.len() != vo.len() {
                return Err(ModelError::Input(
                    "objects with unequal crops, bboxes and masks".into(),
                ));
            }
            for j in 0..q {
                if j < vo.len() {
                    let crop = &vo.crops[j];
                    if crop.len() != CROP_LEN {
                        return Err(ModelError::Input(format!(
                            "object crop of {} bytes, expected 3x{CROP_SIZE}x{CROP_SIZE}",
                            crop.len()
                        )));
                    }
                    let o = (i * q + j) * CROP_LEN;
                    c[o..o + CROP_LEN].copy_from_slice(crop);
                    for k in 0..4 {
                        b[(i * q + j) * 4 + k] = vo.bboxes[j][k] as f32;
                    }
                    mask[i].push(vo.mask[j]);
                } else {
                    mask[i].push(false);
                }
            }
        }
        crops.push(Tensor::from_vec(c, (n, q, 3, CROP_SIZE, CROP_SIZE), dev)?);
        bbox.push(Tensor::from_vec(b, (n, q, 4), dev)?);
    }
    let [c0, c1]: [Tensor; 2] = crops.try_into().expect("two views");
    let [b0, b1]: [Tensor; 2] = bbox.try_into().expect("two views");
    Ok(ObjectBatch {
        crops: [c0, c1],
        bbox: [b0, b1],
        mask,
    })
}

fn max_objects<'a>(images: impl Iterator<Item = &'a Objects>) -> [usize; 2] {
    let mut m = [0, 0];
    for img in images {
        for (v, mv) in m.iter_mut().enumerate() {
            *mv = (*mv).max(img.views[v].len());
        }
    }
    m
}

fn mask_tensor(mask: &[Vec<bool>], dev: &Device) -> Result<Tensor> {
    let b = mask.len();
    let l = mask.first().map(|r| r.len()).unwrap_or(0);
    let v: Vec<f32> = mask.iter().flatten().map(|&m| m as u8 as f32).collect();
    Ok(Tensor::from_vec(v, (b, l), dev)?)
}

fn positions_tensor(mask: &[Vec<bool>], dev: &Device) -> Result<Tensor> {
    let p = positions_from_mask(mask);
    let (b, l) = (p.len(), p.first().map(|r| r.len()).unwrap_or(0));
    Ok(Tensor::from_vec(
        p.into_iter().flatten().collect::<Vec<u32>>(),
        (b, l),
        dev,
    )?)
}

impl VimaPolicy {
    /// Build the policy from a state dict (keys without the `policy.` prefix) and its cfg.
    /// Every hidden size comes from the tensor shapes; every key must be used.
    pub fn load(w: &Weights, cfg: Cfg, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let e = cfg.embed_dim;
        let (word_table, wd) = w.ranked("prompt_embedding._embed_layer.weight", 2)?;
        let t5 = T5PromptEncoder::load(w, e)?;
        if wd[1] != t5.config.d_model {
            return Err(ModelError::WrongShape {
                key: "prompt_embedding._embed_layer.weight".into(),
                expected: format!("(vocab, {})", t5.config.d_model),
                found: wd,
            });
        }
        let obj_encoder =
            ObjEncoder::load(&w.pp("obj_encoder"), e, |width| cfg.vit_heads_for(width))?;
        let prompt_obj_post_layer = load_mlp(&w.pp("prompt_obj_post_layer"), e)?;
        let out = prompt_obj_post_layer
            .layers
            .last()
            .map(|l| l.out_dim())
            .unwrap_or(0);
        if out != t5.config.d_model {
            return Err(ModelError::WrongShape {
                key: format!(
                    "prompt_obj_post_layer.{}.weight",
                    3 * (prompt_obj_post_layer.layers.len() - 1)
                ),
                expected: format!("({}, in)", t5.config.d_model),
                found: vec![out],
            });
        }
        let end_effector_encoder = w.get("end_effector_encoder.weight", &[2, 2])?;
        let obs_fusion_layer = w.pp("obs_fusion_layer").linear(e, e + 2)?;
        let action_encoder = ActionEmbedding::load(&w.pp("action_encoder"), e)?;
        let action_decoder = ActionDecoder::load(&w.pp("action_decoder"), e)?;
        let xattn_gpt = XAttnGpt::load(
            &w.pp("xattn_gpt"),
            e,
            cfg.xf_n_layers,
            cfg.sattn_n_heads,
            cfg.xattn_n_heads,
        )?;
        w.check_all_taken(&|k| is_buffer_key(k) || is_unused_key(k))?;
        Ok(Self {
            cfg,
            device: device.clone(),
            word_table,
            t5,
            obj_encoder,
            prompt_obj_post_layer,
            end_effector_encoder,
            obs_fusion_layer,
            action_encoder,
            action_decoder,
            xattn_gpt,
        })
    }

    pub fn vocab_size(&self) -> usize {
        self.word_table.dims()[0]
    }

    /// Word embeddings `(n, d_model)` of `ids`.
    pub fn embed_words(&self, ids: &[u32]) -> Result<Tensor> {
        if let Some(&bad) = ids.iter().find(|&&i| i as usize >= self.vocab_size()) {
            return Err(ModelError::Input(format!(
                "word id {bad} outside the embedding table of {} rows",
                self.vocab_size()
            )));
        }
        let idx = Tensor::from_slice(ids, ids.len(), &self.device)?;
        Ok(self.word_table.index_select(&idx, 0)?)
    }

    /// Image items of many prompts, padded per view to the widest image: `(N, Q2, d_model)`
    /// tokens and per image masks (front then top).
    pub fn embed_images(&self, images: &[&Objects]) -> Result<(Tensor, Vec<Vec<bool>>)> {
        let n_max = max_objects(images.iter().copied());
        let batch = batch_objects(images, n_max, &self.device)?;
        let tok = self.obj_encoder.forward(&batch.crops, &batch.bbox)?;
        let tok = self.prompt_obj_post_layer.forward(&tok)?;
        Ok((tok, batch.mask))
    }

    /// Prompts as T5 input embeddings, upstream's assembly: words through the embedding table,
    /// each image item as its Q2 object tokens (image items padded batch-wide per view).
    pub fn embed_prompts(&self, prompts: &[Prompt]) -> Result<Vec<PromptEmbedding>> {
        let images: Vec<&Objects> = prompts
            .iter()
            .flat_map(|p| p.items.iter())
            .filter_map(|it| match it {
                PromptItem::Image(o) => Some(o),
                PromptItem::Word(_) => None,
            })
            .collect();
        let img = if images.is_empty() {
            None
        } else {
            Some(self.embed_images(&images)?)
        };
        let mut img_ptr = 0;
        let mut out = Vec::with_capacity(prompts.len());
        for p in prompts {
            let mut parts = Vec::new();
            let mut mask = Vec::new();
            let mut words = Vec::new();
            let flush = |words: &mut Vec<u32>, parts: &mut Vec<Tensor>| -> Result<()> {
                if !words.is_empty() {
                    parts.push(self.embed_words(words)?);
                    words.clear();
                }
                Ok(())
            };
            for it in &p.items {
                match it {
                    PromptItem::Word(id) => {
                        words.push(*id);
                        mask.push(true);
                    }
                    PromptItem::Image(_) => {
                        flush(&mut words, &mut parts)?;
                        let (tok, m) = img.as_ref().expect("images were embedded");
                        parts.push(tok.i(img_ptr)?);
                        mask.extend_from_slice(&m[img_ptr]);
                        img_ptr += 1;
                    }
                }
            }
            flush(&mut words, &mut parts)?;
            if parts.is_empty() {
                return Err(ModelError::Input("empty prompt".into()));
            }
            out.push(PromptEmbedding {
                embeds: Tensor::cat(&parts, 0)?,
                mask,
            });
        }
        Ok(out)
    }

    /// Pad the prompts to the longest with zero vectors (mask false), then the T5 encoder and
    /// its post layer.
    pub fn encode_prompt_embeddings(&self, prompts: &[PromptEmbedding]) -> Result<EncodedPrompt> {
        let l = prompts.iter().map(|p| p.mask.len()).max().unwrap_or(0);
        let d = self.t5.config.d_model;
        let mut rows = Vec::with_capacity(prompts.len());
        let mut mask_bool = Vec::with_capacity(prompts.len());
        for p in prompts {
            let n = p.mask.len();
            let x = if n < l {
                Tensor::cat(
                    &[
                        p.embeds.clone(),
                        Tensor::zeros((l - n, d), p.embeds.dtype(), &self.device)?,
                    ],
                    0,
                )?
            } else {
                p.embeds.clone()
            };
            rows.push(x);
            let mut m = p.mask.clone();
            m.resize(l, false);
            mask_bool.push(m);
        }
        self.encode_prompt_tensor(&Tensor::stack(&rows, 0)?, mask_bool)
    }

    /// The T5 encoder and its post layer on an already padded batch `(B, L, d_model)`.
    pub fn encode_prompt_tensor(
        &self,
        x: &Tensor,
        mask_bool: Vec<Vec<bool>>,
    ) -> Result<EncodedPrompt> {
        let mask = mask_tensor(&mask_bool, &self.device)?.to_dtype(x.dtype())?;
        let tokens = self.t5.forward(x, &mask)?;
        Ok(EncodedPrompt {
            tokens,
            mask,
            mask_bool,
        })
    }

    pub fn encode_prompts(&self, prompts: &[Prompt]) -> Result<EncodedPrompt> {
        self.encode_prompt_embeddings(&self.embed_prompts(prompts)?)
    }

    /// Observations `[L_obs][B]` with end-effector types `[L_obs][B]` -> obs tokens.
    pub fn encode_obs(&self, obs: &[Vec<Objects>], ee: &[Vec<u32>]) -> Result<EncodedObs> {
        let l = obs.len();
        let b = obs.first().map(|r| r.len()).unwrap_or(0);
        if l == 0
            || b == 0
            || obs.iter().any(|r| r.len() != b)
            || ee.len() != l
            || ee.iter().any(|r| r.len() != b)
        {
            return Err(ModelError::Input(format!(
                "observations must be a full L_obs x B grid with one end-effector type each (got {l} steps)"
            )));
        }
        if let Some(&bad) = ee.iter().flatten().find(|&&e| e > 1) {
            return Err(ModelError::Input(format!(
                "end-effector type {bad}, expected 0 or 1"
            )));
        }
        let flat: Vec<&Objects> = obs.iter().flatten().collect();
        let n_max = max_objects(flat.iter().copied());
        let batch = batch_objects(&flat, n_max, &self.device)?;
        let tok = self.obj_encoder.forward(&batch.crops, &batch.bbox)?; // (L*B, Q2, E)
        let q2 = n_max[0] + n_max[1];
        let ee_ids: Vec<u32> = ee.iter().flatten().copied().collect();
        let ee_ids = Tensor::from_vec(ee_ids, l * b, &self.device)?;
        let ee_feat = self
            .end_effector_encoder
            .index_select(&ee_ids, 0)?
            .unsqueeze(1)?
            .repeat((1, q2, 1))?;
        let tok = self
            .obs_fusion_layer
            .forward(&Tensor::cat(&[tok, ee_feat], 2)?)?;
        let tokens = tok.reshape((l, b, q2, self.cfg.embed_dim))?;
        let mut mask = Vec::with_capacity(l);
        for t in 0..l {
            mask.push(batch.mask[t * b..(t + 1) * b].to_vec());
        }
        Ok(EncodedObs { tokens, mask })
    }

    /// Number of bins per dim, per head (from the decoder's shapes).
    pub fn bins(&self) -> Vec<Vec<usize>> {
        self.action_decoder.bins()
    }

    /// Past actions `[L_action][B]` -> action tokens `(L_action, B, E)`. Bins are divided by
    /// the bin counts, as upstream de-discretises them (not scaled to the bounds).
    pub fn encode_action_history(&self, actions: &[Vec<DiscreteAction>]) -> Result<Tensor> {
        let l = actions.len();
        let b = actions.first().map(|r| r.len()).unwrap_or(0);
        let bins = self.bins();
        let mut heads = Vec::with_capacity(4);
        for (h, (_, dims)) in ACTION_HEADS.iter().enumerate() {
            let mut v = Vec::with_capacity(l * b * dims);
            for a in actions.iter().flatten() {
                for (d, &bin) in a.heads()[h].iter().enumerate() {
                    v.push(bin as f32 / bins[h][d] as f32);
                }
            }
            heads.push(Tensor::from_vec(v, (l, b, *dims), &self.device)?);
        }
        let heads: [Tensor; 4] = heads.try_into().expect("four heads");
        self.action_encoder.forward(&heads)
    }

    /// The decoder on interleaved obs/action tokens. `actions` `(L_action, B, E)` with
    /// `L_action <= L_obs`.
    pub fn forward(
        &self,
        obs: &EncodedObs,
        actions: Option<&Tensor>,
        prompt: &EncodedPrompt,
    ) -> Result<PolicyOutput> {
        let (l_obs, b, q2, e) = obs.tokens.dims4()?;
        let l_act = match actions {
            Some(a) => a.dims()[0],
            None => 0,
        };
        if l_act > l_obs {
            return Err(ModelError::Input(format!(
                "{l_act} actions for {l_obs} observations"
            )));
        }
        let pb = prompt.tokens.dims()[0];
        if pb != b {
            return Err(ModelError::Input(format!(
                "{pb} prompts for a batch of {b} observations"
            )));
        }
        let mut parts = Vec::with_capacity(l_obs + l_act);
        let mut mask = vec![Vec::with_capacity(l_obs * (q2 + 1)); b];
        for t in 0..l_obs {
            parts.push(obs.tokens.i(t)?); // (B, Q2, E)
            for (bi, m) in mask.iter_mut().enumerate() {
                m.extend_from_slice(&obs.mask[t][bi]);
            }
            if t < l_act {
                let a = actions.expect("l_act > 0").i(t)?.unsqueeze(1)?;
                parts.push(a);
                for m in mask.iter_mut() {
                    m.push(true);
                }
            }
        }
        let tokens = Tensor::cat(&parts, 1)?; // (B, L, E)
        let mask_t = mask_tensor(&mask, &self.device)?;
        let pos = positions_tensor(&mask, &self.device)?;
        let ppos = positions_tensor(&prompt.mask_bool, &self.device)?;
        let out =
            self.xattn_gpt
                .forward(&tokens, &mask_t, &pos, &prompt.tokens, &prompt.mask, &ppos)?;
        let idx: Vec<u32> = (0..l_obs).map(|t| (t * (q2 + 1) + q2 - 1) as u32).collect();
        let idx = Tensor::from_vec(idx, l_obs, &self.device)?;
        let pat = out
            .hidden
            .index_select(&idx, 1)?
            .transpose(0, 1)?
            .contiguous()?;
        let _ = e;
        Ok(PolicyOutput {
            predicted_action_tokens: pat,
            xattn_out: out.xattn_out,
            sattn_out: out.sattn_out,
        })
    }

    /// Logits per head, per dim, for action tokens `(..., E)`.
    pub fn action_logits(&self, pat: &Tensor) -> Result<Vec<Vec<Tensor>>> {
        self.action_decoder.forward(pat)
    }

    /// Greedy bins of the logits of one action token per batch element (`(B, bins)` logits).
    pub fn greedy(&self, logits: &[Vec<Tensor>]) -> Result<Vec<DiscreteAction>> {
        let mut per_head: Vec<Vec<Vec<u32>>> = Vec::new(); // [head][dim][B]
        for h in logits {
            let mut dims = Vec::new();
            for d in h {
                dims.push(
                    d.argmax(candle_core::D::Minus1)?
                        .flatten_all()?
                        .to_vec1::<u32>()?,
                );
            }
            per_head.push(dims);
        }
        let b = per_head[0][0].len();
        (0..b)
            .map(|bi| {
                let h: Vec<Vec<u32>> = per_head
                    .iter()
                    .map(|dims| dims.iter().map(|v| v[bi]).collect())
                    .collect();
                DiscreteAction::from_heads(&h)
            })
            .collect()
    }
}
