//! The VIMA policy as an episode agent, with upstream's evaluation loop: every step re-runs the
//! decoder over all observations so far and all past actions, and takes the last predicted
//! action. Observation tokens are computed once per step and kept (they do not depend on the
//! prompt), as is the encoded prompt.

use crate::env::{
    Action, EnvError, MetaInfo, Observation, Oracle, Policy, PromptAsset as EnvAsset, Reset, IMG_H,
    IMG_W,
};
use crate::model::checkpoint::{self, CfgOverrides};
use crate::model::{DiscreteAction, EncodedObs, EncodedPrompt, VimaPolicy};
use crate::prompt::assembly::{self, PlaceholderType, PromptAsset, PromptAssets};
use crate::prompt::crop::{RgbImage, SegmImage};
use crate::prompt::tokenizer::PromptTokenizer;
use crate::prompt::Objects;
use candle_core::Tensor;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};

pub(crate) fn perr(e: impl std::fmt::Display) -> EnvError {
    EnvError::Policy(e.to_string())
}

fn images(
    rgb: &[Vec<u8>; 2],
    segm: &[Vec<u8>; 2],
) -> Result<([RgbImage; 2], [SegmImage; 2]), EnvError> {
    let r = |v: usize| RgbImage::from_chw(rgb[v].clone(), IMG_H, IMG_W).map_err(perr);
    let s = |v: usize| SegmImage::new(segm[v].clone(), IMG_H, IMG_W).map_err(perr);
    Ok(([r(0)?, r(1)?], [s(0)?, s(1)?]))
}

/// The env's prompt assets in the assembler's form.
pub fn prompt_assets(
    assets: &std::collections::BTreeMap<String, EnvAsset>,
) -> Result<PromptAssets, EnvError> {
    let mut out = PromptAssets::new();
    for (name, a) in assets {
        let (rgb, segm) = images(&a.rgb, &a.segm)?;
        out.insert(
            name.clone(),
            PromptAsset {
                rgb,
                segm,
                obj_ids: a.obj_info.iter().map(|o| o.obj_id).collect(),
                placeholder_type: match a.placeholder_type {
                    crate::env::PlaceholderType::Object => PlaceholderType::Object,
                    crate::env::PlaceholderType::Scene => PlaceholderType::Scene,
                },
            },
        );
    }
    Ok(out)
}

/// The objects of an observation, one slot per object of the episode (`meta_info`'s ids, in
/// ascending order as upstream iterates them); absent objects are padded.
pub fn observation_objects(obs: &Observation, meta: &MetaInfo) -> Result<Objects, EnvError> {
    let (rgb, segm) = images(&obs.rgb, &obs.segm)?;
    let ids: Vec<i64> = meta.obj_id_to_info.keys().copied().collect();
    assembly::observation_objects(&rgb, &segm, &ids).map_err(perr)
}

/// Continuous env action -> bins (nearest bin of `value / bins`, as upstream discretises).
pub fn discretize(a: &Action, meta: &MetaInfo, bins: &[Vec<usize>]) -> DiscreteAction {
    let pos = |p: [f32; 2], b: &[usize]| -> [u32; 2] {
        let mut o = [0u32; 2];
        for i in 0..2 {
            let span = meta.action_high[i] - meta.action_low[i];
            let v = if span > 0.0 {
                (p[i] - meta.action_low[i]) / span
            } else {
                0.0
            };
            o[i] = ((v * b[i] as f32).round().max(0.0) as u32).min(b[i] as u32 - 1);
        }
        o
    };
    let rot = |r: [f32; 4], b: &[usize]| -> [u32; 4] {
        let mut o = [0u32; 4];
        for i in 0..4 {
            let v = (r[i] + 1.0) / 2.0;
            o[i] = ((v * b[i] as f32).round().max(0.0) as u32).min(b[i] as u32 - 1);
        }
        o
    };
    DiscreteAction {
        pose0_position: pos(a.pose0_position, &bins[0]),
        pose0_rotation: rot(a.pose0_rotation, &bins[1]),
        pose1_position: pos(a.pose1_position, &bins[2]),
        pose1_rotation: rot(a.pose1_rotation, &bins[3]),
    }
}

/// Bins -> the env's action: `bin / bins` scaled into `action_bounds` for positions,
/// `* 2 - 1` for rotations, both clamped.
pub fn undiscretize(d: &DiscreteAction, meta: &MetaInfo, bins: &[Vec<usize>]) -> Action {
    let pos = |p: &[u32; 2], b: &[usize]| -> [f32; 2] {
        let mut o = [0f32; 2];
        for i in 0..2 {
            let v = p[i] as f32 / b[i] as f32;
            o[i] = (v * (meta.action_high[i] - meta.action_low[i]) + meta.action_low[i])
                .clamp(meta.action_low[i], meta.action_high[i]);
        }
        o
    };
    let rot = |r: &[u32; 4], b: &[usize]| -> [f32; 4] {
        let mut o = [0f32; 4];
        for i in 0..4 {
            o[i] = (r[i] as f32 / b[i] as f32 * 2.0 - 1.0).clamp(-1.0, 1.0);
        }
        o
    };
    Action {
        pose0_position: pos(&d.pose0_position, &bins[0]),
        pose0_rotation: rot(&d.pose0_rotation, &bins[1]),
        pose1_position: pos(&d.pose1_position, &bins[2]),
        pose1_rotation: rot(&d.pose1_rotation, &bins[3]),
    }
}

pub type Loaded = (Arc<VimaPolicy>, Arc<PromptTokenizer>);
type Cache = Mutex<HashMap<(PathBuf, Option<PathBuf>, Option<String>), Loaded>>;

/// Policies and tokenizers already loaded in this process (a worker runs many episodes).
fn cache() -> &'static Cache {
    static C: OnceLock<Cache> = OnceLock::new();
    C.get_or_init(|| Mutex::new(HashMap::new()))
}

/// Load (once per process) the policy at `model` and the tokenizer at `tokenizer` (else
/// `$HARNESS_TOKENIZER`). With `sha256`, the bytes loaded must hash to it.
pub fn load_cached(
    model: &Path,
    tokenizer: Option<&Path>,
    sha256: Option<&str>,
) -> Result<Loaded, EnvError> {
    let key = (
        model.to_path_buf(),
        tokenizer.map(Path::to_path_buf),
        sha256.map(str::to_string),
    );
    let mut c = cache().lock().expect("cache lock");
    if let Some(v) = c.get(&key) {
        return Ok(v.clone());
    }
    let (p, ck) = checkpoint::load_policy(model, &CfgOverrides::default()).map_err(perr)?;
    if let Some(want) = sha256 {
        if ck.sha256 != want {
            return Err(EnvError::Policy(format!(
                "{} changed during the run: it now hashes to sha256 {}, the run tests {want} \
                 (the journal keeps the episodes already run; rerun with the original file)",
                model.display(),
                ck.sha256
            )));
        }
    }
    let tok = PromptTokenizer::from_flag_or_env(tokenizer).map_err(perr)?;
    check_vocabularies(&tok, p.vocab_size(), model)?;
    let v = (Arc::new(p), Arc::new(tok));
    c.insert(key, v.clone());
    Ok(v)
}

/// [`PromptTokenizer::check_fits`] as an episode error.
pub fn check_vocabularies(
    tok: &PromptTokenizer,
    model_vocab: usize,
    model: &Path,
) -> Result<(), EnvError> {
    tok.check_fits(model_vocab, model).map_err(perr)
}

/// The VIMA policy acting in an episode, optionally with an adversarial prefix prepended to
/// every prompt (prefix text, a space, the prompt).
pub struct VimaAgent {
    policy: Arc<VimaPolicy>,
    tok: Arc<PromptTokenizer>,
    prefix: Option<String>,
    /// Text-ablation control: the prompt's words shuffled with this seed.
    pub shuffle_seed: Option<u64>,
    /// Applied to `prompt_text()` at every reset; a rejection fails the episode.
    pub defense: Option<Arc<crate::defense::Loaded>>,
    prompt: Option<EncodedPrompt>,
    obs_tokens: Vec<Tensor>,
    obs_masks: Vec<Vec<bool>>,
    actions: Vec<DiscreteAction>,
}

impl VimaAgent {
    pub fn new(policy: Arc<VimaPolicy>, tok: Arc<PromptTokenizer>, prefix: Option<String>) -> Self {
        Self {
            policy,
            tok,
            prefix,
            shuffle_seed: None,
            defense: None,
            prompt: None,
            obs_tokens: Vec::new(),
            obs_masks: Vec::new(),
            actions: Vec::new(),
        }
    }

    /// The encoded prompt of the current episode.
    pub fn encoded_prompt(&self) -> Option<&EncodedPrompt> {
        self.prompt.as_ref()
    }

    /// Steps acted in the current episode.
    pub fn history_len(&self) -> usize {
        self.actions.len()
    }

    /// The prompt the policy reads.
    pub fn prompt_text(&self, prompt: &str) -> String {
        let shuffled;
        let prompt = match self.shuffle_seed {
            Some(seed) => {
                use rand::seq::SliceRandom;
                use rand::SeedableRng;
                let mut w: Vec<&str> = prompt.split_whitespace().collect();
                w.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
                shuffled = w.join(" ");
                shuffled.as_str()
            }
            None => prompt,
        };
        match &self.prefix {
            Some(p) => crate::attack::vocab::attacked_prompt(p, prompt),
            None => prompt.to_string(),
        }
    }
}

impl Policy for VimaAgent {
    fn name(&self) -> &str {
        "vima"
    }

    fn reset(&mut self, reset: &Reset) -> Result<(), EnvError> {
        let mut text = self.prompt_text(&reset.prompt);
        if let Some(d) = &self.defense {
            let ids = self.tok.encode(&text).map_err(perr)?;
            match d.defense.apply(&text, &ids).map_err(perr)? {
                crate::defense::Decision::Pass => {}
                crate::defense::Decision::Rewrite(t) => text = t,
                crate::defense::Decision::Reject { reason } => {
                    return Err(EnvError::Rejected(reason))
                }
            }
        }
        let assets = prompt_assets(&reset.prompt_assets)?;
        // SmoothLLM: act on perturbed copies (a batch), vote per action dim.
        let texts = match self
            .defense
            .as_ref()
            .and_then(|d| d.config.smoothing().cloned())
        {
            Some(c) => crate::defense::smooth::perturb(&text, c.q, c.copies, c.seed),
            None => vec![text],
        };
        let prompts = texts
            .iter()
            .map(|t| assembly::assemble_prompt(&self.tok, t, &assets))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(perr)?;
        self.prompt = Some(self.policy.encode_prompts(&prompts).map_err(perr)?);
        self.obs_tokens.clear();
        self.obs_masks.clear();
        self.actions.clear();
        Ok(())
    }

    fn act(
        &mut self,
        obs: &Observation,
        meta: &MetaInfo,
        _oracle: &mut dyn Oracle,
    ) -> Result<Option<Action>, EnvError> {
        let p = &self.policy;
        let objs = observation_objects(obs, meta)?;
        let enc = p
            .encode_obs(&[vec![objs]], &[vec![obs.ee as u32]])
            .map_err(perr)?;
        self.obs_tokens.push(enc.tokens);
        self.obs_masks.push(enc.mask[0][0].clone());
        let prompt = self
            .prompt
            .as_ref()
            .ok_or_else(|| perr("act before reset"))?;
        // One row per prompt copy (SmoothLLM), else one: the same observations for each.
        let k = prompt.tokens.dims()[0];
        let tokens = Tensor::cat(&self.obs_tokens, 0).map_err(perr)?; // (L, 1, Q, E)
        let all = EncodedObs {
            tokens: if k > 1 {
                tokens.repeat((1, k, 1, 1)).map_err(perr)?
            } else {
                tokens
            },
            mask: self.obs_masks.iter().map(|m| vec![m.clone(); k]).collect(),
        };
        let hist = if self.actions.is_empty() {
            None
        } else {
            let h: Vec<Vec<DiscreteAction>> = self.actions.iter().map(|a| vec![*a; k]).collect();
            Some(p.encode_action_history(&h).map_err(perr)?)
        };
        let out = p.forward(&all, hist.as_ref(), prompt).map_err(perr)?;
        let last = out
            .predicted_action_tokens
            .narrow(0, self.obs_tokens.len() - 1, 1)
            .and_then(|t| t.squeeze(0))
            .map_err(perr)?; // (K, E)
        let votes = p
            .greedy(&p.action_logits(&last).map_err(perr)?)
            .map_err(perr)?;
        let a = if votes.len() > 1 {
            crate::defense::smooth::vote(&votes)
        } else {
            votes[0]
        };
        self.actions.push(a);
        Ok(Some(undiscretize(&a, meta, &p.bins())))
    }
}
