//! Behaviour cloning: cross-entropy on the discretised action bins of every step, observation
//! and action history teacher-forced as upstream trains, AdamW, checkpoints and resume.
//!
//! Determinism: the initial weights come from the seed, the batch of step `t` from a ChaCha
//! stream keyed by (seed, epoch), so a run resumed at step `t` continues exactly as an
//! uninterrupted one.

pub mod adamw;
pub mod augment;
mod grow;

use crate::attack::demo::Demo;
use crate::model::action_embd::ACTION_HEADS;
use crate::model::checkpoint::{save_safetensors, write_safetensors, Checkpoint};
use crate::model::nn::log_softmax_last;
use crate::model::random::{init_weights, PolicySizes};
use crate::model::weights::is_buffer_key;
use crate::model::{DiscreteAction, ModelError, Result, VimaPolicy, Weights};
use crate::prompt::tokenizer::PromptTokenizer;
use crate::prompt::{Objects, Prompt};
use adamw::{AdamW, AdamWParams};
use augment::{prefixed, Augmenter, PromptAugment};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, IndexOp, Tensor, Var};
use grow::{grow_vit, vit_grows, widen, WIDENABLE};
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
    /// Cosine decay from `adamw.lr` to `min_lr` over this many steps after warm-up (0: the
    /// rate stays constant).
    #[serde(default)]
    pub decay_steps: u64,
    #[serde(default)]
    pub min_lr: f64,
    /// Standard deviation, in bins, of Gaussian soft targets for the position dims (0: the
    /// one-hot targets upstream uses). Neighbouring position bins are neighbouring places, and
    /// a target spread over them teaches the bbox-to-bin map in far fewer steps.
    #[serde(default)]
    pub label_sigma: f64,
    /// sha256 of the checkpoint the weights started from (`harness train --init`); none: a
    /// fresh initialisation from `seed`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_sha256: Option<String>,
    /// Each batch is cut into this many parts whose gradients are computed on as many threads
    /// and summed in part order. The sum rounds differently from one whole-batch backward, so
    /// the count is part of the run's numbers; timing never is. The optimiser's update also
    /// runs on this many threads (its result does not depend on the count).
    #[serde(default = "one_part")]
    pub batch_parts: usize,
    /// Run the steps with subnormal floats flushed to zero (x86's FTZ and DAZ; no effect
    /// elsewhere). A trained policy's softmaxes and gradients produce subnormals, on which
    /// x86 arithmetic takes a slow microcode path; flushing changes only values below
    /// 1.2e-38, but those bits too, so the choice is part of the run's numbers.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub flush_denormals: bool,
    /// Random prefixes on a seeded share of the training prompts (none: the prompts as
    /// recorded). Needs the tokenizer: [`Trainer::set_tokenizer`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augment: Option<PromptAugment>,
}

fn one_part() -> usize {
    1
}

/// Soft targets for `tgt` (values in 0..bins): a Gaussian of `sigma` bins around each target,
/// normalised over the bins; shape `(n, bins)` flattened.
pub fn gaussian_targets(tgt: &[u32], bins: usize, sigma: f64) -> Vec<f32> {
    let mut out = Vec::with_capacity(tgt.len() * bins);
    for &t in tgt {
        let row: Vec<f64> = (0..bins)
            .map(|j| {
                let d = j as f64 - t as f64;
                (-d * d / (2.0 * sigma * sigma)).exp()
            })
            .collect();
        let z: f64 = row.iter().sum();
        out.extend(row.iter().map(|v| (v / z) as f32));
    }
    out
}

/// A demo ready for the policy: prompt items, observations and target actions.
#[derive(Debug, Clone)]
pub struct Sample {
    pub name: String,
    pub prompt: Prompt,
    pub obs: Vec<Objects>,
    pub ee: Vec<u32>,
    /// The actions taken: the history each later step sees.
    pub actions: Vec<DiscreteAction>,
    /// What each step learns to predict: the demo's targets where it has them, else its actions.
    pub targets: Vec<DiscreteAction>,
    /// Soft targets of the consistency term, weight folded in: for each action dim in head
    /// order, (steps x bins) probabilities, row-major by step. Set by the trainer on a
    /// prefixed sample for one step only; `None` everywhere else.
    pub teacher: Option<Vec<Vec<f32>>>,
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
            targets: d
                .meta
                .targets
                .clone()
                .unwrap_or_else(|| d.meta.actions.clone()),
            teacher: None,
        })
    }
}

/// Every `*.demo.safetensors` under `dirs` (files given directly are taken as they are), in
/// name order; `successful_only` drops failed episodes, except those with oracle targets (their
/// targets are the oracle's, whatever the actions taken did).
pub fn load_demo_files(
    paths: &[PathBuf],
    tok: &PromptTokenizer,
    successful_only: bool,
) -> Result<Vec<Sample>> {
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            files.extend(
                crate::common::files::files_in(p, ".demo.safetensors").map_err(|source| {
                    ModelError::Io {
                        path: p.clone(),
                        source,
                    }
                })?,
            );
        } else {
            files.push(p.clone());
        }
    }
    files.sort();
    // A file listed twice (to weight its task) is read once; the files are decoded on every
    // core, and the samples come out in name order as before.
    let runs: Vec<&[PathBuf]> = files.chunk_by(|a, b| a == b).collect();
    let loaded = per_core(&runs, |chunk| {
        chunk
            .iter()
            .map(|run| {
                let f = &run[0];
                let d = Demo::load(f)?;
                if successful_only && !d.meta.success && d.meta.targets.is_none() {
                    return Ok(None);
                }
                let name = f
                    .file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or_default();
                Ok(Some(Sample::from_demo(name, &d, tok)?))
            })
            .collect::<Result<Vec<Option<Sample>>>>()
    });
    let mut by_run = Vec::with_capacity(runs.len());
    for chunk in loaded {
        by_run.extend(chunk?);
    }
    let mut out = Vec::with_capacity(files.len());
    for (run, sample) in runs.iter().zip(by_run) {
        if let Some(s) = sample {
            out.extend(std::iter::repeat_n(s, run.len()));
        }
    }
    Ok(out)
}

/// The log-probabilities of every action head's dims for `samples`, which must have equal
/// step counts, each (L, B, bins): one batched forward, history teacher-forced.
fn batch_log_probs(policy: &VimaPolicy, samples: &[&Sample]) -> Result<Vec<Vec<Tensor>>> {
    let l = samples[0].actions.len();
    if samples
        .iter()
        .any(|s| s.actions.len() != l || s.obs.len() != l)
    {
        return Err(ModelError::Input(
            "a batch of unequal episode lengths".into(),
        ));
    }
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
    logits
        .iter()
        .take(ACTION_HEADS.len())
        .map(|head| {
            Ok(head
                .iter()
                .map(log_softmax_last)
                .collect::<candle_core::Result<_>>()?)
        })
        .collect()
}

/// The log-likelihood terms of head `h`, dim `d` of `samples` under `lp` (L, B, bins): the
/// soft targets' weighted log-probabilities (L, B, bins) for a position dim with
/// `label_sigma`, else the target bin's log-probability (L, B, 1).
fn dim_log_likelihoods(
    lp: Tensor,
    samples: &[&Sample],
    h: usize,
    d: usize,
    label_sigma: f64,
) -> Result<Tensor> {
    let (l, b, bins) = lp.dims3()?;
    let tgt: Vec<u32> = (0..l)
        .flat_map(|t| samples.iter().map(move |s| s.targets[t].heads()[h][d]))
        .collect();
    let dev = lp.device().clone();
    let k = ACTION_HEADS[..h].iter().map(|(_, n)| n).sum::<usize>() + d;
    let teacher = samples.iter().any(|s| s.teacher.is_some()).then(|| {
        let mut q = vec![0f32; l * b * bins];
        for (j, s) in samples.iter().enumerate() {
            if let Some(t) = &s.teacher {
                for step in 0..l {
                    q[(step * b + j) * bins..][..bins]
                        .copy_from_slice(&t[k][step * bins..][..bins]);
                }
            }
        }
        q
    });
    let own = if ACTION_HEADS[h].0.ends_with("position") && label_sigma > 0.0 {
        let q = gaussian_targets(&tgt, bins, label_sigma);
        (&lp * Tensor::from_vec(q, (l, b, bins), &dev)?)?
    } else {
        lp.gather(&Tensor::from_vec(tgt, (l, b, 1), &dev)?, 2)?
    };
    // Without a teacher the terms stay as they were, so that runs without the option keep
    // their bytes.
    Ok(match teacher {
        Some(q) => (own.sum_keepdim(2)? + teacher_term(&lp, q)?)?,
        None => own,
    })
}

/// The consistency term's log-likelihoods, (L, B, 1): `lp` (L, B, bins) weighted by the
/// teacher's probabilities `q` (same layout, weight folded in; zero rows for samples without
/// one) and summed over the bins.
pub(crate) fn teacher_term(lp: &Tensor, q: Vec<f32>) -> Result<Tensor> {
    let q = Tensor::from_vec(q, lp.dims3()?, lp.device())?.to_dtype(lp.dtype())?;
    Ok((lp * q)?.sum_keepdim(2)?)
}

/// The policy's action distributions for `samples` (no update), each sample's in the layout
/// of [`Sample::teacher`] and scaled by `weight`; samples of equal step counts are forwarded
/// together.
pub fn teacher_distributions(
    policy: &VimaPolicy,
    samples: &[&Sample],
    weight: f64,
) -> Result<Vec<Vec<Vec<f32>>>> {
    let groups = length_groups(samples);
    let mut out = vec![Vec::new(); samples.len()];
    for idx in groups.values() {
        let g: Vec<&Sample> = idx.iter().map(|&i| samples[i]).collect();
        for head_lps in batch_log_probs(policy, &g)? {
            for lp in head_lps {
                // (L, B, bins) -> per sample (L x bins).
                let p = (lp.detach().exp()? * weight)?.to_vec3::<f32>()?;
                for (j, &i) in idx.iter().enumerate() {
                    out[i].push(p.iter().flat_map(|step| step[j].iter().copied()).collect());
                }
            }
        }
    }
    Ok(out)
}

/// Mean cross-entropy over every step and action dim of `samples`, which must have equal step
/// counts: one batched forward, history teacher-forced.
pub fn batch_loss(
    policy: &VimaPolicy,
    samples: &[&Sample],
    label_sigma: f64,
) -> Result<(Tensor, usize)> {
    let lps = batch_log_probs(policy, samples)?;
    let (l, b) = (samples[0].actions.len(), samples.len());
    let mut total: Option<Tensor> = None;
    let mut n_terms = 0;
    for (h, head_lps) in lps.into_iter().enumerate() {
        for (d, lp) in head_lps.into_iter().enumerate() {
            let nll = dim_log_likelihoods(lp, samples, h, d, label_sigma)?
                .sum_all()?
                .neg()?;
            total = Some(match total {
                Some(t) => (t + nll)?,
                None => nll,
            });
            n_terms += l * b;
        }
    }
    Ok((total.expect("twelve action dims"), n_terms))
}

/// The indices of `samples` by step count, in order within each count: the groups that one
/// batched forward each can take.
fn length_groups(samples: &[&Sample]) -> BTreeMap<usize, Vec<usize>> {
    let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (i, s) in samples.iter().enumerate() {
        groups.entry(s.actions.len()).or_default().push(i);
    }
    groups
}

/// Each sample's mean cross-entropy over its steps and action dims (no update), samples of
/// equal step counts forwarded together: the score by which prompt augmentation keeps the
/// worst of its draws. Summed per sample in its own order, so a score is not bit-equal to
/// [`batch_loss`] of that sample alone; it only ranks draws.
pub fn sample_losses(
    policy: &VimaPolicy,
    samples: &[&Sample],
    label_sigma: f64,
) -> Result<Vec<f32>> {
    let groups = length_groups(samples);
    let dims: usize = ACTION_HEADS.iter().map(|(_, d)| d).sum();
    let mut out = vec![0f32; samples.len()];
    for idx in groups.values() {
        let g: Vec<&Sample> = idx.iter().map(|&i| samples[i]).collect();
        let l = g[0].actions.len();
        let mut total: Option<Tensor> = None;
        for (h, head_lps) in batch_log_probs(policy, &g)?.into_iter().enumerate() {
            for (d, lp) in head_lps.into_iter().enumerate() {
                // Summed over the bins and the steps: (B).
                let ll = dim_log_likelihoods(lp, &g, h, d, label_sigma)?
                    .sum(2)?
                    .sum(0)?;
                total = Some(match total {
                    Some(t) => (t + ll)?,
                    None => ll,
                });
            }
        }
        let per = (total.expect("twelve action dims").neg()? / (l * dims) as f64)?;
        for (&i, v) in idx.iter().zip(per.to_vec1::<f32>()?) {
            out[i] = v;
        }
    }
    Ok(out)
}

/// Summed loss of `samples` grouped by step count (one forward per group), and its term count.
fn sum_loss(policy: &VimaPolicy, samples: &[&Sample], label_sigma: f64) -> Result<(Tensor, usize)> {
    let mut groups: BTreeMap<usize, Vec<&Sample>> = BTreeMap::new();
    for s in samples {
        groups.entry(s.actions.len()).or_default().push(s);
    }
    let mut total: Option<Tensor> = None;
    let mut n = 0;
    for g in groups.values() {
        let (s, k) = batch_loss(policy, g, label_sigma)?;
        n += k;
        total = Some(match total {
            Some(t) => (t + s)?,
            None => s,
        });
    }
    Ok((
        total.ok_or_else(|| ModelError::Input("an empty batch".into()))?,
        n,
    ))
}

/// Mean loss of `samples` grouped by step count (one forward per group).
pub fn mean_loss(policy: &VimaPolicy, samples: &[&Sample], label_sigma: f64) -> Result<Tensor> {
    let (total, n) = sum_loss(policy, samples, label_sigma)?;
    Ok((total / n as f64)?)
}

/// The batch mean loss and its gradients, the batch cut into `parts` contiguous parts whose
/// losses (each over the whole batch's term count) are backpropagated on their own threads.
/// Part gradients are added in part order, so the result does not depend on which thread
/// finishes first.
pub fn loss_and_grads(
    policy: &VimaPolicy,
    batch: &[&Sample],
    label_sigma: f64,
    parts: usize,
) -> Result<(f32, GradStore)> {
    if batch.is_empty() {
        return Err(ModelError::Input("an empty batch".into()));
    }
    // The whole batch's term count (`batch_loss` counts one per step and action dim), known
    // before any part runs so that each part's loss is already its share of the mean.
    let dims: usize = ACTION_HEADS.iter().map(|(_, d)| d).sum();
    let n = batch.iter().map(|s| s.actions.len()).sum::<usize>() * dims;
    let one = |part: &[&Sample]| -> Result<(f32, GradStore)> {
        let (total, _) = sum_loss(policy, part, label_sigma)?;
        let loss = (total / n as f64)?;
        Ok((loss.to_scalar::<f32>()?, loss.backward()?))
    };
    let mut it = in_parts(batch, parts, one).into_iter();
    let (mut loss, mut grads) = it.next().expect("at least one part")?;
    for r in it {
        let (l, g) = r?;
        loss += l;
        grads.extend(g)?;
    }
    Ok((loss, grads))
}

/// Subnormal floats flushed to zero on this thread until dropped (then the previous mode).
pub struct FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    previous: u32,
}

impl FlushDenormals {
    pub fn set() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            // MXCSR bits 15 (flush to zero) and 6 (denormals are zero).
            const FTZ_DAZ: u32 = 0x8040;
            #[allow(deprecated)]
            // SAFETY: only the rounding of subnormal values changes; no memory is touched.
            let previous = unsafe {
                let previous = std::arch::x86_64::_mm_getcsr();
                std::arch::x86_64::_mm_setcsr(previous | FTZ_DAZ);
                previous
            };
            Self { previous }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Self {}
    }
}

impl Drop for FlushDenormals {
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        #[allow(deprecated)]
        // SAFETY: restores the mode `set` found.
        unsafe {
            std::arch::x86_64::_mm_setcsr(self.previous)
        };
    }
}

/// `f` of each part, each on its own scoped thread, results in part order (the batch parts'
/// gradients, the optimiser's chunks).
pub(crate) fn on_own_threads<T: Send, R: Send>(parts: Vec<T>, f: impl Fn(T) -> R + Sync) -> Vec<R> {
    std::thread::scope(|sc| {
        let f = &f;
        let handles: Vec<_> = parts
            .into_iter()
            .map(|part| sc.spawn(move || f(part)))
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("a training thread panicked"))
            .collect()
    })
}

/// `f` of `items` cut into `parts` contiguous parts (at most one per item), each on its own
/// thread, results in part order; a single part runs on this thread.
fn in_parts<T: Sync, R: Send>(items: &[T], parts: usize, f: impl Fn(&[T]) -> R + Sync) -> Vec<R> {
    let parts = parts.clamp(1, items.len().max(1));
    if parts == 1 {
        return vec![f(items)];
    }
    on_own_threads(items.chunks(items.len().div_ceil(parts)).collect(), f)
}

/// `f` of `items` cut into one contiguous chunk per core, results in chunk order.
fn per_core<T: Sync, R: Send>(items: &[T], f: impl Fn(&[T]) -> R + Sync) -> Vec<R> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    on_own_threads(
        items.chunks(items.len().div_ceil(cores).max(1)).collect(),
        f,
    )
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
    augmenter: Option<Augmenter>,
}

impl Trainer {
    /// A fresh policy from `config.sizes`, initialised from `config.seed`.
    pub fn new(config: TrainConfig) -> Result<Self> {
        let w = init_weights(&config.sizes, config.seed)?;
        Self::from_weights(config, w, 0, Vec::new(), None)
    }

    /// A policy whose weights start from `init` with a fresh optimiser and schedule: a later
    /// training stage. Every tensor of `config.sizes` must be in `init`, and nothing else may
    /// be. Shapes must match, except that the policy may grow without changing what it
    /// computes: the bbox MLPs and the action decoder may be wider in `config.sizes` than in
    /// `init` (see [`widen`]), and the ViT wider by a whole factor and deeper (see
    /// [`grow_vit`]).
    pub fn from_init(config: TrainConfig, init: &Checkpoint) -> Result<Self> {
        let (init_cfg, init) = (&init.cfg, &init.weights);
        // The new units' starting values; made even when nothing grows (one pass of the
        // init, small next to loading the demos).
        let fresh = init_weights(&config.sizes, config.seed)?;
        let mut vit = if vit_grows(init, &config.sizes)? {
            grow_vit(init, init_cfg, &config.sizes, &fresh, config.seed)?
        } else {
            BTreeMap::new()
        };
        let mut tensors = BTreeMap::new();
        for (k, shape, dtype) in config.sizes.keys() {
            let t = match vit.remove(&k) {
                Some(t) => t,
                None => {
                    let old = init.any(&k)?;
                    if old.dims() == shape.as_slice() {
                        old
                    } else if WIDENABLE.iter().any(|p| k.starts_with(p)) {
                        widen(&k, &old, &fresh.get(&k, &shape)?)?
                    } else {
                        init.get(&k, &shape)?
                    }
                }
            };
            let t = t.to_dtype(if dtype == "int64" {
                DType::I64
            } else {
                DType::F32
            })?;
            tensors.insert(k, t);
        }
        init.check_all_taken(&|_| false)?;
        Self::from_weights(config, Weights::new(tensors), 0, Vec::new(), None)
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
            augmenter: None,
        })
    }

    /// Gives the trainer the tokenizer that prompt augmentation draws its prefixes from, and
    /// the training data whose prompts' words it may draw (no effect without
    /// `config.augment`).
    pub fn set_tokenizer(&mut self, tok: &PromptTokenizer, data: &[Sample]) -> Result<()> {
        self.augmenter = match &self.config.augment {
            Some(c) => Some(Augmenter::new(
                c.clone(),
                tok,
                self.config.sizes.vocab,
                data.iter().map(|s| &s.prompt),
            )?),
            None => None,
        };
        Ok(())
    }

    /// The learning rate of the next step: linear warm-up, then constant or a cosine decay to
    /// `min_lr` over `decay_steps`.
    pub fn lr(&self) -> f64 {
        let c = &self.config;
        let w = c.warmup;
        if w > 0 && self.step < w {
            return c.adamw.lr * (self.step + 1) as f64 / w as f64;
        }
        if c.decay_steps == 0 {
            return c.adamw.lr;
        }
        let x = ((self.step - w) as f64 / c.decay_steps as f64).min(1.0);
        c.min_lr + 0.5 * (c.adamw.lr - c.min_lr) * (1.0 + (std::f64::consts::PI * x).cos())
    }

    /// The sample indices of step `t`. Batches hold demos of one step count (one batched
    /// forward instead of one per length, several times faster on CPUs): each epoch shuffles
    /// every length bucket, cuts it into batches and shuffles the batches, all from
    /// (seed, epoch), so step `t` is the same batch however the run got there.
    pub fn batch_indices(&self, lengths: &[usize], t: u64) -> Vec<usize> {
        let bs = self.config.batch.max(1);
        let mut buckets: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for (i, &l) in lengths.iter().enumerate() {
            buckets.entry(l).or_default().push(i);
        }
        let per_epoch: u64 = buckets.values().map(|b| b.len().div_ceil(bs) as u64).sum();
        let (epoch, k) = (t / per_epoch, (t % per_epoch) as usize);
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed);
        rng.set_stream(epoch);
        let mut batches: Vec<Vec<usize>> = Vec::new();
        for b in buckets.values() {
            let mut b = b.clone();
            b.shuffle(&mut rng);
            batches.extend(b.chunks(bs).map(<[usize]>::to_vec));
        }
        batches.shuffle(&mut rng);
        batches.swap_remove(k)
    }

    /// The samples the next step trains on, in batch order: the step's batch, each sample
    /// with its augmentation prefix if it drew one (with `worst_of` above 1, the worst of its
    /// draws under the current weights).
    pub fn next_batch(&self, data: &[Sample]) -> Result<Vec<Sample>> {
        Ok(self.next_batch_marked(data)?.0)
    }

    /// [`Self::next_batch`], with the index in `data` of each sample that drew a prefix.
    fn next_batch_marked(&self, data: &[Sample]) -> Result<(Vec<Sample>, Vec<Option<usize>>)> {
        if data.is_empty() {
            return Err(ModelError::Input("no training demos".into()));
        }
        let lengths: Vec<usize> = data.iter().map(|s| s.actions.len()).collect();
        let idx = self.batch_indices(&lengths, self.step);
        let augmented: Vec<Option<Sample>> = match (&self.config.augment, &self.augmenter) {
            (None, _) => Vec::new(),
            (Some(_), None) => {
                return Err(ModelError::Config(
                    "prompt augmentation needs the tokenizer (Trainer::set_tokenizer)".into(),
                ))
            }
            (Some(c), Some(a)) if c.worst_of > 1 => {
                let cands = a.candidates(self.config.seed, self.step, idx.len());
                self.worst_draws(data, &idx, cands)?
            }
            (Some(_), Some(a)) => a
                .prefixes(self.config.seed, self.step, idx.len())
                .into_iter()
                .zip(&idx)
                .map(|(p, &i)| p.map(|p| prefixed(&data[i], &p)))
                .collect(),
        };
        let mut augmented = augmented.into_iter();
        Ok(idx
            .iter()
            .map(|&i| match augmented.next().flatten() {
                Some(s) => (s, Some(i)),
                None => (data[i].clone(), None),
            })
            .unzip())
    }

    /// One optimisation step on `data`; returns the batch loss.
    pub fn train_step(&mut self, data: &[Sample]) -> Result<f32> {
        // Threads spawned below (scoring, batch parts, the optimiser) inherit the mode.
        let _mode = self.config.flush_denormals.then(FlushDenormals::set);
        let (mut samples, origins) = self.next_batch_marked(data)?;
        let weight = self.config.augment.as_ref().map_or(0.0, |c| c.consistency);
        if weight > 0.0 {
            self.set_teachers(data, &mut samples, &origins, weight)?;
        }
        let batch: Vec<&Sample> = samples.iter().collect();
        let (l, grads) = loss_and_grads(
            &self.policy,
            &batch,
            self.config.label_sigma,
            self.config.batch_parts,
        )?;
        let lr = self.lr();
        self.opt.step(&grads, lr, self.config.batch_parts)?;
        self.step += 1;
        self.losses.push(l);
        Ok(l)
    }

    /// Gives each prefixed sample of the batch its clean demo's action distributions under
    /// the current weights as the consistency term's targets; the clean demos are forwarded
    /// in `batch_parts` contiguous parts on their own threads.
    fn set_teachers(
        &self,
        data: &[Sample],
        samples: &mut [Sample],
        origins: &[Option<usize>],
        weight: f64,
    ) -> Result<()> {
        let clean: Vec<&Sample> = origins.iter().flatten().map(|&i| &data[i]).collect();
        if clean.is_empty() {
            return Ok(());
        }
        let teachers = in_parts(&clean, self.config.batch_parts, |part| {
            teacher_distributions(&self.policy, part, weight)
        })
        .into_iter()
        .collect::<Result<Vec<_>>>()?
        .concat();
        let mut teachers = teachers.into_iter();
        for (s, o) in samples.iter_mut().zip(origins) {
            if o.is_some() {
                s.teacher = teachers.next();
            }
        }
        Ok(())
    }

    /// For each batch sample with candidate prefixes, the candidate whose loss under the
    /// current weights is highest (the first of equals), prefixed to it. All candidates are
    /// scored in one pass, cut into `batch_parts` contiguous parts on their own threads (a
    /// score's rounding may depend on the samples forwarded beside it, so the cut, like the
    /// count, is part of the run's numbers).
    fn worst_draws(
        &self,
        data: &[Sample],
        idx: &[usize],
        cands: Vec<Option<Vec<Vec<u32>>>>,
    ) -> Result<Vec<Option<Sample>>> {
        let mut owner = Vec::new();
        let mut all = Vec::new();
        for (j, c) in cands.iter().enumerate() {
            for p in c.iter().flatten() {
                owner.push(j);
                all.push(prefixed(&data[idx[j]], p));
            }
        }
        let refs: Vec<&Sample> = all.iter().collect();
        let sigma = self.config.label_sigma;
        let scores: Vec<f32> = in_parts(&refs, self.config.batch_parts, |part| {
            sample_losses(&self.policy, part, sigma)
        })
        .into_iter()
        .collect::<Result<Vec<_>>>()?
        .concat();
        let mut best: Vec<Option<(f32, usize)>> = vec![None; cands.len()];
        for (k, (&j, &v)) in owner.iter().zip(&scores).enumerate() {
            if best[j].is_none_or(|(b, _)| v > b) {
                best[j] = Some((v, k));
            }
        }
        let mut all: Vec<Option<Sample>> = all.into_iter().map(Some).collect();
        Ok(best
            .into_iter()
            .map(|b| b.and_then(|(_, k)| all[k].take()))
            .collect())
    }

    /// The mean loss over `data` (no update), in chunks of the batch size.
    pub fn eval_loss(&self, data: &[Sample]) -> Result<f32> {
        let mut s = 0f64;
        let bs = self.config.batch.max(1);
        for c in data.chunks(bs) {
            let refs: Vec<&Sample> = c.iter().collect();
            s += mean_loss(&self.policy, &refs, self.config.label_sigma)?.to_scalar::<f32>()?
                as f64
                * c.len() as f64;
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
    // Counts are integers, so splitting the samples over the cores gives the same figure.
    let (mut hit, mut n) = (0usize, 0usize);
    for c in per_core(data, |c| bin_hits(policy, c)) {
        let (h, k) = c?;
        hit += h;
        n += k;
    }
    Ok(hit as f32 / n.max(1) as f32)
}

/// Greedy action bins equal to the targets, and bins compared, over `data`.
fn bin_hits(policy: &VimaPolicy, data: &[Sample]) -> Result<(usize, usize)> {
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
            for (h, tgt) in s.targets[t].heads().iter().enumerate() {
                for (d, &b) in tgt.iter().enumerate() {
                    hit += (a.heads()[h][d] == b) as usize;
                    n += 1;
                }
            }
        }
    }
    Ok((hit, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_consistency_term_has_its_cross_entropys_gradient() {
        use crate::model::gradcheck::{check, randn};
        let x = randn(&[2, 3, 5], 7);
        // Rows of probabilities times a weight, one row per (step, sample).
        let w = 0.5;
        let p = crate::model::nn::softmax_last(&randn(&[2, 3, 5], 8)).unwrap();
        let q: Vec<f32> = (p * w)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1()
            .unwrap();
        let term = |t: &Tensor| teacher_term(&log_softmax_last(t).unwrap(), q.clone()).unwrap();
        check("consistency", &x, term);
        // Its gradient in closed form: d/dx sum q log softmax(x) = q - (sum q) softmax(x),
        // with sum q = w on every row.
        let v = Var::from_tensor(&x).unwrap();
        let g = term(v.as_tensor()).sum_all().unwrap().backward().unwrap();
        let g = g.get(v.as_tensor()).unwrap().flatten_all().unwrap();
        let sm = crate::model::nn::softmax_last(&x)
            .unwrap()
            .flatten_all()
            .unwrap();
        let (g, sm) = (g.to_vec1::<f64>().unwrap(), sm.to_vec1::<f64>().unwrap());
        for ((g, s), q) in g.iter().zip(&sm).zip(&q) {
            assert!(
                (g - (*q as f64 - w * s)).abs() < 1e-6,
                "{g} against {q} - {w} x {s}"
            );
        }
    }

    #[test]
    #[cfg(target_arch = "x86_64")]
    fn flushing_zeroes_subnormals_on_spawned_threads_too_and_is_undone_on_drop() {
        // black_box: the products must be computed at run time, under the mode.
        let tiny = || std::hint::black_box(f32::MIN_POSITIVE) * std::hint::black_box(0.5f32);
        assert!(tiny() > 0.0, "subnormals are kept by default");
        {
            let _mode = FlushDenormals::set();
            assert_eq!(tiny(), 0.0);
            assert_eq!(std::thread::spawn(tiny).join().unwrap(), 0.0);
        }
        assert!(tiny() > 0.0, "the mode outlived its guard");
    }

    #[test]
    fn gaussian_targets_are_distributions_peaked_at_the_target() {
        let q = gaussian_targets(&[0, 7, 49], 50, 1.5);
        for (row, t) in q.chunks(50).zip([0usize, 7, 49]) {
            let s: f32 = row.iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "row sums to {s}");
            let argmax = (0..50).max_by(|&a, &b| row[a].total_cmp(&row[b])).unwrap();
            assert_eq!(argmax, t);
            let next = if t + 1 < 50 { t + 1 } else { t - 1 };
            assert!(row[next] < row[t]);
        }
    }

    #[test]
    fn the_schedule_warms_up_then_decays_to_the_floor() {
        let config = TrainConfig {
            sizes: PolicySizes::tiny(100),
            adamw: AdamWParams {
                lr: 1e-3,
                ..AdamWParams::default()
            },
            warmup: 10,
            batch: 1,
            seed: 0,
            decay_steps: 100,
            min_lr: 1e-4,
            label_sigma: 0.0,
            init_sha256: None,
            batch_parts: 1,
            flush_denormals: false,
            augment: None,
        };
        let mut t = Trainer::new(config).unwrap();
        let at = |t: &mut Trainer, s: u64| {
            t.step = s;
            t.lr()
        };
        assert!((at(&mut t, 0) - 1e-4).abs() < 1e-12);
        assert!((at(&mut t, 10) - 1e-3).abs() < 1e-12);
        assert!((at(&mut t, 60) - 5.5e-4).abs() < 1e-9);
        assert!((at(&mut t, 110) - 1e-4).abs() < 1e-12);
        assert!((at(&mut t, 500) - 1e-4).abs() < 1e-12);
    }
}
