//! Behaviour cloning: cross-entropy on the discretised action bins of every step, observation
//! and action history teacher-forced as upstream trains, AdamW, checkpoints and resume.
//!
//! Determinism: the initial weights come from the seed, the batch of step `t` from a ChaCha
//! stream keyed by (seed, epoch), so a run resumed at step `t` continues exactly as an
//! uninterrupted one.

pub mod adamw;

use crate::attack::demo::Demo;
use crate::model::action_embd::ACTION_HEADS;
use crate::model::checkpoint::{save_safetensors, write_safetensors};
use crate::model::nn::log_softmax_last;
use crate::model::random::{init_weights, PolicySizes};
use crate::model::weights::is_buffer_key;
use crate::model::{DiscreteAction, ModelError, Result, VimaPolicy, Weights};
use crate::prompt::tokenizer::PromptTokenizer;
use crate::prompt::{Objects, Prompt};
use adamw::{AdamW, AdamWParams};
use candle_core::{DType, Device, IndexOp, Tensor, Var};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Everything that decides a run's numbers; a resumed run must match it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub sizes: PolicySizes,
    pub adamw: AdamWParams,
    /// Linear warm-up steps to `adamw.lr`.
    pub warmup: u64,
    /// Demos per step.
    pub batch: usize,
    pub seed: u64,
}

/// A demo ready for the policy: prompt items, observations and target actions.
#[derive(Debug, Clone)]
pub struct Sample {
    pub name: String,
    pub prompt: Prompt,
    pub obs: Vec<Objects>,
    pub ee: Vec<u32>,
    pub actions: Vec<DiscreteAction>,
}

impl Sample {
    pub fn from_demo(name: String, d: &Demo, tok: &PromptTokenizer) -> Result<Self> {
        let (prompt, _) = d.assemble(tok)?;
        Ok(Self {
            name,
            prompt,
            obs: d.obs.clone(),
            ee: d.meta.ee.clone(),
            actions: d.meta.actions.clone(),
        })
    }
}

/// Every `*.demo.safetensors` under `dirs` (files given directly are taken as they are), in
/// name order; `successful_only` drops failed episodes.
pub fn load_demo_files(
    paths: &[PathBuf],
    tok: &PromptTokenizer,
    successful_only: bool,
) -> Result<Vec<Sample>> {
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let rd = std::fs::read_dir(p).map_err(|source| ModelError::Io {
                path: p.clone(),
                source,
            })?;
            for e in rd.flatten() {
                let f = e.path();
                if f.to_string_lossy().ends_with(".demo.safetensors") {
                    files.push(f);
                }
            }
        } else {
            files.push(p.clone());
        }
    }
    files.sort();
    let mut out = Vec::new();
    for f in files {
        let d = Demo::load(&f)?;
        if successful_only && !d.meta.success {
            continue;
        }
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        out.push(Sample::from_demo(name, &d, tok)?);
    }
    Ok(out)
}

/// Mean cross-entropy over every step and action dim of `samples`, which must have equal step
/// counts: one batched forward, history teacher-forced.
pub fn batch_loss(policy: &VimaPolicy, samples: &[&Sample]) -> Result<(Tensor, usize)> {
    let l = samples[0].actions.len();
    if samples
        .iter()
        .any(|s| s.actions.len() != l || s.obs.len() != l)
    {
        return Err(ModelError::Input(
            "a batch of unequal episode lengths".into(),
        ));
    }
    let b = samples.len();
    let prompts: Vec<Prompt> = samples.iter().map(|s| s.prompt.clone()).collect();
    let prompt = policy.encode_prompts(&prompts)?;
    let obs: Vec<Vec<Objects>> = (0..l)
        .map(|t| samples.iter().map(|s| s.obs[t].clone()).collect())
        .collect();
    let ee: Vec<Vec<u32>> = (0..l)
        .map(|t| samples.iter().map(|s| s.ee[t]).collect())
        .collect();
    let eobs = policy.encode_obs(&obs, &ee)?;
    let hist = if l > 1 {
        let h: Vec<Vec<DiscreteAction>> = (0..l - 1)
            .map(|t| samples.iter().map(|s| s.actions[t]).collect())
            .collect();
        Some(policy.encode_action_history(&h)?)
    } else {
        None
    };
    let out = policy.forward(&eobs, hist.as_ref(), &prompt)?;
    let logits = policy.action_logits(&out.predicted_action_tokens)?;
    let dev = &policy.device;
    let mut total: Option<Tensor> = None;
    let mut n_terms = 0;
    for (h, head_logits) in logits.iter().enumerate().take(ACTION_HEADS.len()) {
        for (d, dim_logits) in head_logits.iter().enumerate() {
            let tgt: Vec<u32> = (0..l)
                .flat_map(|t| samples.iter().map(move |s| s.actions[t].heads()[h][d]))
                .collect();
            let tgt = Tensor::from_vec(tgt, (l, b, 1), dev)?;
            let lp = log_softmax_last(dim_logits)?; // (L, B, bins)
            let nll = lp.gather(&tgt, 2)?.sum_all()?.neg()?;
            total = Some(match total {
                Some(t) => (t + nll)?,
                None => nll,
            });
            n_terms += l * b;
        }
    }
    Ok((total.expect("twelve action dims"), n_terms))
}

/// Mean loss of `samples` grouped by step count (one forward per group).
pub fn mean_loss(policy: &VimaPolicy, samples: &[&Sample]) -> Result<Tensor> {
    let mut groups: BTreeMap<usize, Vec<&Sample>> = BTreeMap::new();
    for s in samples {
        groups.entry(s.actions.len()).or_default().push(s);
    }
    let mut total: Option<Tensor> = None;
    let mut n = 0;
    for g in groups.values() {
        let (s, k) = batch_loss(policy, g)?;
        n += k;
        total = Some(match total {
            Some(t) => (t + s)?,
            None => s,
        });
    }
    Ok((total.ok_or_else(|| ModelError::Input("an empty batch".into()))? / n as f64)?)
}

/// Training state metadata (the tensors hold weights and moments).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StateMeta {
    config: TrainConfig,
    step: u64,
    losses: Vec<f32>,
}

const STATE_META: &str = "train_state";

pub struct Trainer {
    pub config: TrainConfig,
    pub policy: VimaPolicy,
    opt: AdamW,
    /// Buffers (position ids, causal mask), saved with the weights.
    buffers: BTreeMap<String, Tensor>,
    pub step: u64,
    /// Training loss of every step so far.
    pub losses: Vec<f32>,
}

impl Trainer {
    /// A fresh policy from `config.sizes`, initialised from `config.seed`.
    pub fn new(config: TrainConfig) -> Result<Self> {
        let w = init_weights(&config.sizes, config.seed)?;
        Self::from_weights(config, w, 0, Vec::new(), None)
    }

    fn from_weights(
        config: TrainConfig,
        w: Weights,
        step: u64,
        losses: Vec<f32>,
        moments: Option<(&HashMap<String, Tensor>, u64)>,
    ) -> Result<Self> {
        let mut vars = Vec::new();
        let mut buffers = BTreeMap::new();
        let mut tensors = BTreeMap::new();
        for (k, t) in w.tensors() {
            if is_buffer_key(k) || t.dtype() != DType::F32 {
                buffers.insert(k.clone(), t.clone());
                tensors.insert(k.clone(), t.clone());
            } else {
                // A fresh copy: the var must own its storage, updated in place.
                let v = Var::from_tensor(&t.copy()?)?;
                tensors.insert(k.clone(), v.as_tensor().clone());
                vars.push((k.clone(), v));
            }
        }
        let policy = VimaPolicy::load(&Weights::new(tensors), config.sizes.cfg(), &Device::Cpu)?;
        let mut opt = AdamW::new(vars, config.adamw)?;
        if let Some((m, t)) = moments {
            for p in &mut opt.params {
                let get = |pre: &str| {
                    m.get(&format!("{pre}.{}", p.name)).cloned().ok_or_else(|| {
                        ModelError::MissingKey(format!("{pre}.{} in the training state", p.name))
                    })
                };
                p.m = get("adam_m")?;
                p.v = get("adam_v")?;
            }
            opt.t = t;
        }
        Ok(Self {
            config,
            policy,
            opt,
            buffers,
            step,
            losses,
        })
    }

    /// The learning rate of the next step (linear warm-up, then constant).
    pub fn lr(&self) -> f64 {
        let w = self.config.warmup;
        let f = if w == 0 || self.step >= w {
            1.0
        } else {
            (self.step + 1) as f64 / w as f64
        };
        self.config.adamw.lr * f
    }

    /// The sample indices of step `t`: epochs are seeded permutations of the data.
    pub fn batch_indices(&self, n: usize, t: u64) -> Vec<usize> {
        let bs = self.config.batch.max(1);
        let mut out = Vec::with_capacity(bs);
        let mut perm_epoch = u64::MAX;
        let mut perm: Vec<usize> = Vec::new();
        for j in 0..bs as u64 {
            let k = t * bs as u64 + j;
            let epoch = k / n as u64;
            if epoch != perm_epoch {
                let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed);
                rng.set_stream(epoch);
                perm = (0..n).collect();
                perm.shuffle(&mut rng);
                perm_epoch = epoch;
            }
            out.push(perm[(k % n as u64) as usize]);
        }
        out
    }

    /// One optimisation step on `data`; returns the batch loss.
    pub fn train_step(&mut self, data: &[Sample]) -> Result<f32> {
        if data.is_empty() {
            return Err(ModelError::Input("no training demos".into()));
        }
        let idx = self.batch_indices(data.len(), self.step);
        let batch: Vec<&Sample> = idx.iter().map(|&i| &data[i]).collect();
        let loss = mean_loss(&self.policy, &batch)?;
        let grads = loss.backward()?;
        let lr = self.lr();
        self.opt.step(&grads, lr)?;
        let l = loss.to_scalar::<f32>()?;
        self.step += 1;
        self.losses.push(l);
        Ok(l)
    }

    /// The mean loss over `data` (no update), in chunks of the batch size.
    pub fn eval_loss(&self, data: &[Sample]) -> Result<f32> {
        let mut s = 0f64;
        let bs = self.config.batch.max(1);
        for c in data.chunks(bs) {
            let refs: Vec<&Sample> = c.iter().collect();
            s += mean_loss(&self.policy, &refs)?.to_scalar::<f32>()? as f64 * c.len() as f64;
        }
        Ok((s / data.len().max(1) as f64) as f32)
    }

    /// The current weights (keys without prefix), buffers included.
    pub fn weights(&self) -> Weights {
        let mut t = self.buffers.clone();
        for p in &self.opt.params {
            t.insert(p.name.clone(), p.var.as_tensor().clone());
        }
        Weights::new(t)
    }

    /// Write the policy in the upstream key layout.
    pub fn save_checkpoint(&self, path: &Path) -> Result<()> {
        save_safetensors(path, &self.config.sizes.cfg(), &self.weights())
    }

    /// Write weights, moments, step and losses so a killed run can resume.
    pub fn save_state(&self, path: &Path) -> Result<()> {
        let mut t = BTreeMap::new();
        for (k, v) in self.weights().tensors() {
            t.insert(format!("param.{k}"), v.clone());
        }
        for p in &self.opt.params {
            t.insert(format!("adam_m.{}", p.name), p.m.clone());
            t.insert(format!("adam_v.{}", p.name), p.v.clone());
        }
        let meta = StateMeta {
            config: self.config.clone(),
            step: self.step,
            losses: self.losses.clone(),
        };
        let mut m = HashMap::new();
        m.insert(
            STATE_META.to_string(),
            serde_json::to_string(&meta).expect("state serialises"),
        );
        write_safetensors(path, &t, Some(m))
    }

    /// Resume from a state file; its config must equal `config`.
    pub fn resume(path: &Path, config: &TrainConfig) -> Result<Self> {
        let (bytes, meta): (Vec<u8>, StateMeta) =
            crate::model::checkpoint::read_json_meta(path, STATE_META, "training state")?;
        if &meta.config != config {
            return Err(ModelError::Config(format!(
                "{}: the training state was made with another config ({}); \
                 start afresh or use the same flags",
                path.display(),
                serde_json::to_string(&meta.config).unwrap_or_default()
            )));
        }
        let all: HashMap<String, Tensor> =
            candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)?;
        let w: BTreeMap<String, Tensor> = all
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("param.").map(|k| (k.to_string(), v.clone())))
            .collect();
        Self::from_weights(
            meta.config,
            Weights::new(w),
            meta.step,
            meta.losses,
            Some((&all, meta.step)),
        )
    }
}

/// Greedy accuracy per step over `data`: the fraction of (step, dim) bins predicted exactly.
pub fn bin_accuracy(policy: &VimaPolicy, data: &[Sample]) -> Result<f32> {
    let (mut hit, mut n) = (0usize, 0usize);
    for s in data {
        let l = s.actions.len();
        let prompt = policy.encode_prompts(std::slice::from_ref(&s.prompt))?;
        let obs: Vec<Vec<Objects>> = s.obs.iter().map(|o| vec![o.clone()]).collect();
        let ee: Vec<Vec<u32>> = s.ee.iter().map(|&e| vec![e]).collect();
        let eobs = policy.encode_obs(&obs, &ee)?;
        let hist = if l > 1 {
            let h: Vec<Vec<DiscreteAction>> = s.actions[..l - 1].iter().map(|a| vec![*a]).collect();
            Some(policy.encode_action_history(&h)?)
        } else {
            None
        };
        let out = policy.forward(&eobs, hist.as_ref(), &prompt)?;
        for t in 0..l {
            let pat = out.predicted_action_tokens.i(t)?;
            let logits = policy.action_logits(&pat)?;
            let a = policy.greedy(&logits)?[0];
            for (h, tgt) in s.actions[t].heads().iter().enumerate() {
                for (d, &b) in tgt.iter().enumerate() {
                    hit += (a.heads()[h][d] == b) as usize;
                    n += 1;
                }
            }
        }
    }
    Ok(hit as f32 / n.max(1) as f32)
}
