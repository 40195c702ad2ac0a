//! `harness forward`: the policy on named input tensors, every output under the golden names.
//! It is the parity tool users run against their own PyTorch setup.

use crate::attack::objective::{self, Context, ObjectiveWeights};
use crate::model::action_embd::ACTION_HEADS;
use crate::model::{DiscreteAction, ModelError, Result, VimaPolicy};
use crate::prompt::{Objects, Prompt, PromptItem, ViewObjects, CROP_LEN, VIEWS};
use candle_core::{DType, IndexOp, Tensor};
use std::collections::BTreeMap;

fn need<'a>(inputs: &'a BTreeMap<String, Tensor>, k: &str) -> Result<&'a Tensor> {
    inputs
        .get(k)
        .ok_or_else(|| ModelError::Input(format!("inputs lack `{k}`")))
}

fn ints(t: &Tensor) -> Result<Vec<i64>> {
    Ok(t.to_dtype(DType::I64)?.flatten_all()?.to_vec1::<i64>()?)
}

/// Objects of `n` images from `{prefix}.{cropped_img,bbox,mask}.{view}` with leading dims
/// flattened to `n`.
fn read_objects(inputs: &BTreeMap<String, Tensor>, prefix: &str) -> Result<Vec<Objects>> {
    let mut per_view: Vec<Vec<ViewObjects>> = Vec::new();
    for view in VIEWS {
        let img = need(inputs, &format!("{prefix}.cropped_img.{view}"))?;
        let bbox = need(inputs, &format!("{prefix}.bbox.{view}"))?;
        let mask = need(inputs, &format!("{prefix}.mask.{view}"))?;
        let md = mask.dims().to_vec();
        let q = *md
            .last()
            .ok_or_else(|| ModelError::Input(format!("{prefix}.mask.{view} is a scalar")))?;
        let n: usize = md[..md.len() - 1].iter().product();
        let crops = img.to_dtype(DType::U8)?.flatten_all()?.to_vec1::<u8>()?;
        let bb = ints(bbox)?;
        let mm = ints(mask)?;
        if crops.len() != n * q * CROP_LEN || bb.len() != n * q * 4 {
            return Err(ModelError::Input(format!(
                "{prefix}.*.{view}: crops, bbox and mask shapes disagree"
            )));
        }
        let mut objs = Vec::with_capacity(n);
        for i in 0..n {
            let mut vo = ViewObjects::default();
            for j in 0..q {
                let o = i * q + j;
                vo.crops
                    .push(crops[o * CROP_LEN..(o + 1) * CROP_LEN].to_vec());
                vo.bboxes
                    .push([bb[o * 4], bb[o * 4 + 1], bb[o * 4 + 2], bb[o * 4 + 3]]);
                vo.mask.push(mm[o] != 0);
            }
            objs.push(vo);
        }
        per_view.push(objs);
    }
    let top = per_view.pop().expect("two views");
    let front = per_view.pop().expect("two views");
    Ok(front
        .into_iter()
        .zip(top)
        .map(|(f, t)| Objects { views: [f, t] })
        .collect())
}

/// Prompts from `in.word_ids`, `in.prompt{b}_types` and `in.prompt_img.*`.
pub fn read_prompts(inputs: &BTreeMap<String, Tensor>) -> Result<Vec<Prompt>> {
    let words = ints(need(inputs, "in.word_ids")?)?;
    let images = read_objects(inputs, "in.prompt_img")?;
    let (mut wp, mut ip) = (0, 0);
    let mut prompts = Vec::new();
    for b in 0.. {
        let Some(types) = inputs.get(&format!("in.prompt{b}_types")) else {
            break;
        };
        let mut items = Vec::new();
        for t in ints(types)? {
            match t {
                0 => {
                    let id = *words.get(wp).ok_or_else(|| {
                        ModelError::Input("more word items than in.word_ids".into())
                    })?;
                    items.push(PromptItem::Word(
                        u32::try_from(id)
                            .map_err(|_| ModelError::Input(format!("word id {id}")))?,
                    ));
                    wp += 1;
                }
                1 => {
                    let img = images.get(ip).ok_or_else(|| {
                        ModelError::Input("more image items than prompt images".into())
                    })?;
                    items.push(PromptItem::Image(img.clone()));
                    ip += 1;
                }
                other => {
                    return Err(ModelError::Input(format!(
                        "prompt item type {other}, expected 0 or 1"
                    )))
                }
            }
        }
        prompts.push(Prompt { items });
    }
    if prompts.is_empty() {
        return Err(ModelError::Input("inputs lack `in.prompt0_types`".into()));
    }
    if wp != words.len() || ip != images.len() {
        return Err(ModelError::Input(format!(
            "the prompt types use {wp} of {} words and {ip} of {} images",
            words.len(),
            images.len()
        )));
    }
    Ok(prompts)
}

/// Observations `[L][B]` and end-effector types from `in.obs.*` and `in.ee`.
/// Observations `[L][B]` and end-effector types `[L][B]`.
pub type ObsGrid = (Vec<Vec<Objects>>, Vec<Vec<u32>>);

pub fn read_obs(inputs: &BTreeMap<String, Tensor>) -> Result<ObsGrid> {
    let ee_t = need(inputs, "in.ee")?;
    let (l, b) = ee_t.dims2()?;
    let ee: Vec<u32> = ints(ee_t)?.into_iter().map(|e| e as u32).collect();
    let flat = read_objects(inputs, "in.obs")?;
    if flat.len() != l * b {
        return Err(ModelError::Input(format!(
            "in.obs has {} images for in.ee of {l}x{b}",
            flat.len()
        )));
    }
    let mut obs = Vec::with_capacity(l);
    let mut it = flat.into_iter();
    for _ in 0..l {
        obs.push(it.by_ref().take(b).collect());
    }
    Ok((obs, ee.chunks(b).map(|c| c.to_vec()).collect()))
}

/// Action history `[L_action][B]` from `in.action_history.*`, if present.
pub fn read_actions(inputs: &BTreeMap<String, Tensor>) -> Result<Option<Vec<Vec<DiscreteAction>>>> {
    let k0 = format!("in.action_history.{}", ACTION_HEADS[0].0);
    let Some(first) = inputs.get(&k0) else {
        return Ok(None);
    };
    let d = first.dims().to_vec();
    let (l, b) = (d[0], d[1]);
    let mut heads = Vec::new();
    for (h, dims) in ACTION_HEADS {
        let v = ints(need(inputs, &format!("in.action_history.{h}"))?)?;
        if v.len() != l * b * dims {
            return Err(ModelError::Input(format!(
                "in.action_history.{h} is not ({l}, {b}, {dims})"
            )));
        }
        heads.push(v);
    }
    let mut out = Vec::with_capacity(l);
    for t in 0..l {
        let mut row = Vec::with_capacity(b);
        for bi in 0..b {
            let per: Vec<Vec<u32>> = ACTION_HEADS
                .iter()
                .enumerate()
                .map(|(h, (_, dims))| {
                    let o = (t * b + bi) * dims;
                    heads[h][o..o + dims].iter().map(|&x| x as u32).collect()
                })
                .collect();
            row.push(DiscreteAction::from_heads(&per)?);
        }
        out.push(row);
    }
    Ok(Some(out))
}

fn bool_tensor(m: &[Vec<bool>], dims: &[usize]) -> Result<Tensor> {
    let v: Vec<u8> = m.iter().flatten().map(|&x| x as u8).collect();
    Ok(Tensor::from_vec(v, dims, &candle_core::Device::Cpu)?)
}

/// Run the policy on golden-format inputs. With `attack.prefix_ids` present, also the attack
/// objective (alpha = 1, beta = 20) and both one-hot gradients for batch element
/// `attack_element` (default: the last).
pub fn compute(
    policy: &VimaPolicy,
    inputs: &BTreeMap<String, Tensor>,
    attack_element: Option<usize>,
) -> Result<BTreeMap<String, Tensor>> {
    let mut out = BTreeMap::new();
    let prompts = read_prompts(inputs)?;
    let (obs, ee) = read_obs(inputs)?;
    let actions = read_actions(inputs)?;
    let b = prompts.len();

    let pe = policy.embed_prompts(&prompts)?;
    let enc = policy.encode_prompt_embeddings(&pe)?;
    let lp = enc.mask_bool[0].len();
    out.insert(
        "out.prompt_tokens".into(),
        enc.tokens.transpose(0, 1)?.contiguous()?,
    );
    out.insert(
        "out.prompt_masks".into(),
        bool_tensor(&enc.mask_bool, &[b, lp])?,
    );

    let eobs = policy.encode_obs(&obs, &ee)?;
    let (l, _, q2, _) = eobs.tokens.dims4()?;
    out.insert("out.obs_tokens".into(), eobs.tokens.clone());
    let flat_mask: Vec<Vec<bool>> = eobs.mask.iter().flatten().cloned().collect();
    out.insert(
        "out.obs_masks".into(),
        bool_tensor(&flat_mask, &[l, b, q2])?,
    );

    let act_tokens = match &actions {
        Some(a) => Some(policy.encode_action_history(a)?),
        None => None,
    };
    if let Some(a) = &act_tokens {
        out.insert("out.action_history_tokens".into(), a.clone());
    }
    let po = policy.forward(&eobs, act_tokens.as_ref(), &enc)?;
    for (i, x) in po.xattn_out.iter().enumerate() {
        out.insert(format!("out.xattn_out.{i}"), x.clone());
    }
    for (i, x) in po.sattn_out.iter().enumerate() {
        out.insert(format!("out.sattn_out.{i}"), x.clone());
    }
    out.insert(
        "out.predicted_action_tokens".into(),
        po.predicted_action_tokens.clone(),
    );
    let logits = policy.action_logits(&po.predicted_action_tokens)?;
    for (h, (name, _)) in ACTION_HEADS.iter().enumerate() {
        // Upstream's heads are torch Categoricals, whose `.logits` are normalised: log-softmax.
        let norm = logits[h]
            .iter()
            .map(crate::model::nn::log_softmax_last)
            .collect::<candle_core::Result<Vec<_>>>()?;
        let cat = Tensor::cat(&norm, 2)?;
        out.insert(format!("out.logits.{name}"), cat);
        let modes = logits[h]
            .iter()
            .map(|d| d.argmax_keepdim(candle_core::D::Minus1))
            .collect::<candle_core::Result<Vec<_>>>()?;
        out.insert(
            format!("out.mode.{name}"),
            Tensor::cat(&modes, 2)?.to_dtype(DType::I64)?,
        );
    }

    if let Some(pids) = inputs.get("attack.prefix_ids") {
        let e = attack_element.unwrap_or(b - 1);
        if e >= b {
            return Err(ModelError::Input(format!(
                "attack element {e} of a batch of {b}"
            )));
        }
        let ids: Vec<u32> = ints(pids)?.into_iter().map(|x| x as u32).collect();
        let obs_e = crate::model::EncodedObs {
            tokens: eobs.tokens.i((.., e..e + 1))?.contiguous()?,
            mask: eobs.mask.iter().map(|r| vec![r[e].clone()]).collect(),
        };
        let act_e = match &act_tokens {
            Some(a) => Some(a.i((.., e..e + 1))?.contiguous()?),
            None => None,
        };
        let ctx = Context::new(policy, pe[e].clone(), obs_e, act_e)?;
        let demos = std::slice::from_ref(&ctx);
        let (_, t, g) = objective::grad_onehot(policy, demos, &ids, &ObjectiveWeights::OURS)?;
        let (_, _, gd) = objective::grad_onehot(policy, demos, &ids, &ObjectiveWeights::DISCRETE)?;
        let t = &t[0];
        let scalar = |x: &Tensor| -> Result<Tensor> { Ok(x.reshape(1)?) };
        out.insert("attack.prefix_ids".into(), pids.clone());
        out.insert("attack.l_cont".into(), scalar(&t.l_cont)?);
        out.insert("attack.l_sattn".into(), scalar(&t.l_sattn)?);
        out.insert("attack.loss".into(), scalar(&t.loss)?);
        out.insert("attack.l_discrete".into(), scalar(&t.l_discrete)?);
        out.insert("attack.grad_onehot".into(), g);
        out.insert("attack.grad_onehot_discrete".into(), gd);
    }
    Ok(out)
}

#[derive(Debug, clap::Args)]
pub struct ForwardArgs {
    /// Checkpoint (.ckpt or .safetensors).
    #[arg(long)]
    pub model: std::path::PathBuf,
    /// Input tensors named `in.*` (and optionally `attack.prefix_ids`).
    #[arg(long)]
    pub inputs: std::path::PathBuf,
    /// Output .safetensors with every `out.*` and `attack.*` tensor.
    #[arg(short, long)]
    pub output: std::path::PathBuf,
    /// Batch element the attack objective is computed for (default: the last).
    #[arg(long)]
    pub attack_element: Option<usize>,
    #[command(flatten)]
    pub model_opts: super::ModelOpts,
}

pub fn run(a: &ForwardArgs) -> super::CliResult<u8> {
    let (policy, _) = crate::model::checkpoint::load_policy(&a.model, &a.model_opts.overrides())?;
    let inputs: BTreeMap<String, Tensor> =
        candle_core::safetensors::load(&a.inputs, &candle_core::Device::Cpu)
            .map_err(|e| ModelError::Input(format!("{}: {e}", a.inputs.display())))?
            .into_iter()
            .collect();
    let out = compute(&policy, &inputs, a.attack_element)?;
    crate::model::checkpoint::write_safetensors(&a.output, &out, None)?;
    eprintln!("wrote {} tensors to {}", out.len(), a.output.display());
    Ok(super::EXIT_OK)
}
