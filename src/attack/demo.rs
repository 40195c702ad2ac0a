//! Demonstrations: one episode's prompt, prompt images, observations and actions, saved to a
//! file so an attack can optimise against it, teacher-forcing the clean history.
//!
//! File format: safetensors. The metadata key `demo` holds JSON ([`DemoMeta`]); object crops,
//! bboxes and masks are tensors named `prompt.{placeholder}.{view}.{crops|bbox|mask}` and
//! `obs.{step}.{view}.{crops|bbox|mask}`.

use super::objective::Context;
use crate::model::checkpoint::write_safetensors;
use crate::model::{DiscreteAction, ModelError, Result, VimaPolicy};
use crate::prompt::tokenizer::{PromptTokenizer, Token};
use crate::prompt::{Objects, Prompt, PromptItem, ViewObjects, CROP_LEN, CROP_SIZE, VIEWS};
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoMeta {
    pub task: String,
    pub seed: u64,
    /// The prompt string with its `{placeholder}`s.
    pub prompt: String,
    /// End-effector type per step.
    pub ee: Vec<u32>,
    /// The action taken at each step.
    pub actions: Vec<DiscreteAction>,
    /// What to imitate at each step, where it is not the action taken: the oracle's action at
    /// each state a policy's rollout visited (`rollout --oracle-targets`), so that training
    /// can learn to recover from the policy's own mistakes (DAgger's relabelling).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub targets: Option<Vec<DiscreteAction>>,
    /// Whether the episode succeeded.
    pub success: bool,
    /// Who acted: `oracle` or a checkpoint's sha256.
    pub source: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    pub meta: DemoMeta,
    /// Objects of each prompt image, by placeholder name with braces (`{dragged_obj_1}`).
    pub prompt_images: BTreeMap<String, Objects>,
    /// Objects of each observation.
    pub obs: Vec<Objects>,
}

fn put_objects(out: &mut BTreeMap<String, Tensor>, prefix: &str, o: &Objects) -> Result<()> {
    for (v, view) in VIEWS.iter().enumerate() {
        let vo = &o.views[v];
        let n = vo.len();
        let crops: Vec<u8> = vo.crops.iter().flatten().copied().collect();
        let bbox: Vec<i64> = vo.bboxes.iter().flatten().copied().collect();
        let mask: Vec<u8> = vo.mask.iter().map(|&m| m as u8).collect();
        let dev = Device::Cpu;
        out.insert(
            format!("{prefix}.{view}.crops"),
            Tensor::from_vec(crops, (n, 3, CROP_SIZE, CROP_SIZE), &dev)?,
        );
        out.insert(
            format!("{prefix}.{view}.bbox"),
            Tensor::from_vec(bbox, (n, 4), &dev)?,
        );
        out.insert(
            format!("{prefix}.{view}.mask"),
            Tensor::from_vec(mask, n, &dev)?,
        );
    }
    Ok(())
}

fn get_objects(t: &HashMap<String, Tensor>, prefix: &str, path: &Path) -> Result<Objects> {
    let mut views: Vec<ViewObjects> = Vec::new();
    let missing = |k: &str| ModelError::Input(format!("{}: demo lacks `{k}`", path.display()));
    for view in VIEWS {
        let kc = format!("{prefix}.{view}.crops");
        let kb = format!("{prefix}.{view}.bbox");
        let km = format!("{prefix}.{view}.mask");
        let crops = t
            .get(&kc)
            .ok_or_else(|| missing(&kc))?
            .to_dtype(DType::U8)?
            .flatten_all()?
            .to_vec1::<u8>()?;
        let bbox = t
            .get(&kb)
            .ok_or_else(|| missing(&kb))?
            .to_dtype(DType::I64)?
            .flatten_all()?
            .to_vec1::<i64>()?;
        let mask = t
            .get(&km)
            .ok_or_else(|| missing(&km))?
            .to_dtype(DType::U8)?
            .to_vec1::<u8>()?;
        let n = mask.len();
        if crops.len() != n * CROP_LEN || bbox.len() != n * 4 {
            return Err(ModelError::Input(format!(
                "{}: `{prefix}.{view}` shapes disagree",
                path.display()
            )));
        }
        views.push(ViewObjects {
            crops: crops.chunks(CROP_LEN).map(|c| c.to_vec()).collect(),
            bboxes: bbox.chunks(4).map(|b| [b[0], b[1], b[2], b[3]]).collect(),
            mask: mask.iter().map(|&m| m != 0).collect(),
        });
    }
    let top = views.pop().expect("two views");
    let front = views.pop().expect("two views");
    Ok(Objects {
        views: [front, top],
    })
}

impl Demo {
    pub fn save(&self, path: &Path) -> Result<()> {
        let mut t = BTreeMap::new();
        for (name, o) in &self.prompt_images {
            put_objects(&mut t, &format!("prompt.{name}"), o)?;
        }
        for (i, o) in self.obs.iter().enumerate() {
            put_objects(&mut t, &format!("obs.{i}"), o)?;
        }
        let mut meta = HashMap::new();
        meta.insert(
            "demo".to_string(),
            serde_json::to_string(&self.meta).expect("serialisable"),
        );
        write_safetensors(path, &t, Some(meta))
    }

    pub fn load(path: &Path) -> Result<Self> {
        let (bytes, meta): (Vec<u8>, DemoMeta) =
            crate::model::checkpoint::read_json_meta(path, "demo", "demo file")?;
        let bad = |reason: String| ModelError::NotA {
            path: path.to_path_buf(),
            what: "demo file".into(),
            reason,
        };
        let t: HashMap<String, Tensor> =
            candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
                .map_err(|e| bad(e.to_string()))?;
        let mut prompt_images = BTreeMap::new();
        for k in t.keys() {
            if let Some(rest) = k.strip_prefix("prompt.") {
                if let Some(name) = rest.strip_suffix(".front.mask") {
                    prompt_images.insert(
                        name.to_string(),
                        get_objects(&t, &format!("prompt.{name}"), path)?,
                    );
                }
            }
        }
        // Every placeholder of the prompt needs its image, or the demo cannot be assembled.
        for word in meta.prompt.split_whitespace() {
            let name = word.trim_matches(|c: char| !(c.is_alphanumeric() || "{}_".contains(c)));
            if crate::prompt::tokenizer::PLACEHOLDERS.contains(&name)
                && !prompt_images.contains_key(name)
            {
                return Err(bad(format!(
                    "its prompt names {name} but it holds no image for it"
                )));
            }
        }
        let steps = meta.actions.len();
        if meta.ee.len() != steps || steps == 0 {
            return Err(bad(format!(
                "{steps} actions for {} end-effector entries",
                meta.ee.len()
            )));
        }
        if let Some(t) = meta.targets.as_ref().filter(|t| t.len() != steps) {
            return Err(bad(format!("{steps} actions for {} targets", t.len())));
        }
        let obs = (0..steps)
            .map(|i| get_objects(&t, &format!("obs.{i}"), path))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            meta,
            prompt_images,
            obs,
        })
    }

    /// The prompt's tokens with image items, as the policy takes it.
    pub fn assemble(&self, tok: &PromptTokenizer) -> Result<(Prompt, Vec<u32>)> {
        let ids = tok
            .encode(&self.meta.prompt)
            .map_err(|e| ModelError::Input(format!("demo prompt: {e}")))?;
        let mut items = Vec::with_capacity(ids.len());
        for t in tok.split(&ids) {
            items.push(match t {
                Token::Word(id) => PromptItem::Word(id),
                Token::Placeholder(name) => {
                    PromptItem::Image(self.prompt_images.get(&name).cloned().ok_or_else(|| {
                        ModelError::Input(format!("the demo holds no image for {name}"))
                    })?)
                }
            });
        }
        Ok((Prompt { items }, ids))
    }

    /// The objective's view of this demo: every step's observation, the actions of all but
    /// the last step as teacher-forced history.
    pub fn context(&self, policy: &VimaPolicy, tok: &PromptTokenizer) -> Result<Context> {
        let (prompt, _) = self.assemble(tok)?;
        let pe = policy.embed_prompts(&[prompt])?.remove(0);
        let obs: Vec<Vec<Objects>> = self.obs.iter().map(|o| vec![o.clone()]).collect();
        let ee: Vec<Vec<u32>> = self.meta.ee.iter().map(|&e| vec![e]).collect();
        let eobs = policy.encode_obs(&obs, &ee)?;
        let steps = self.meta.actions.len();
        let actions = if steps > 1 {
            let hist: Vec<Vec<DiscreteAction>> = self.meta.actions[..steps - 1]
                .iter()
                .map(|a| vec![*a])
                .collect();
            Some(policy.encode_action_history(&hist)?)
        } else {
            None
        };
        Context::new(policy, pe, eobs, actions)
    }
}
