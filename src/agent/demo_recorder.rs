//! Recording episodes as demo files: the prompt, its images, every observation the policy
//! acted on and its actions as bins (what `harness demos` writes and GCG optimises against).

use super::vima::{discretize, observation_objects, perr, prompt_assets};
use crate::attack::demo::{Demo, DemoMeta};
use crate::env::{
    Action, EnvError, MetaInfo, Observation, Oracle, OraclePolicy, PickRule, Policy, Reset,
};
use crate::model::DiscreteAction;
use crate::prompt::assembly::{self, PlaceholderType};
use crate::prompt::Objects;

/// Upstream's bin counts (x 50, y 100, rotations 50), for discretising oracle demos.
pub fn upstream_bins() -> Vec<Vec<usize>> {
    vec![vec![50, 100], vec![50; 4], vec![50, 100], vec![50; 4]]
}

/// Wraps a policy and records the episode as a [`Demo`]: the prompt, its images, every
/// observation it acted on and the actions (as bins).
pub struct DemoRecorder<'a> {
    pub inner: &'a mut dyn Policy,
    task: String,
    source: String,
    reset: Option<(String, std::collections::BTreeMap<String, Objects>)>,
    obs: Vec<Objects>,
    ee: Vec<u32>,
    actions: Vec<DiscreteAction>,
    /// Also record this oracle's action at every step as the target.
    oracle_targets: Option<OraclePolicy>,
    targets: Vec<DiscreteAction>,
}

impl<'a> DemoRecorder<'a> {
    pub fn new(inner: &'a mut dyn Policy, task: &str) -> Self {
        let source = inner.name().to_string();
        Self {
            inner,
            task: task.to_string(),
            source,
            reset: None,
            obs: Vec::new(),
            ee: Vec::new(),
            actions: Vec::new(),
            oracle_targets: None,
            targets: Vec::new(),
        }
    }

    /// Records the oracle's action (picking by `rule`) at every step as the step's target.
    pub fn with_oracle_targets(mut self, rule: PickRule) -> Self {
        self.oracle_targets = Some(OraclePolicy { pick: rule });
        self
    }

    /// The demo of the episode just run (`None` before a reset or without actions).
    pub fn demo(&self, seed: u64, success: bool) -> Option<Demo> {
        let (prompt, images) = self.reset.clone()?;
        if self.actions.is_empty() {
            return None;
        }
        Some(Demo {
            meta: DemoMeta {
                task: self.task.clone(),
                seed,
                prompt,
                ee: self.ee.clone(),
                actions: self.actions.clone(),
                targets: self.oracle_targets.map(|_| self.targets.clone()),
                success,
                source: self.source.clone(),
            },
            prompt_images: images,
            obs: self.obs.clone(),
        })
    }
}

impl Policy for DemoRecorder<'_> {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn bonus_steps(&self) -> u32 {
        self.inner.bonus_steps()
    }
    fn is_oracle(&self) -> bool {
        self.inner.is_oracle()
    }
    fn reset(&mut self, r: &Reset) -> Result<(), EnvError> {
        let assets = prompt_assets(&r.prompt_assets)?;
        let mut images = std::collections::BTreeMap::new();
        for (name, a) in &assets {
            let ids: Vec<i64> = match a.placeholder_type {
                PlaceholderType::Object => a.obj_ids.iter().take(1).copied().collect(),
                PlaceholderType::Scene => a.obj_ids.clone(),
            };
            images.insert(
                format!("{{{name}}}"),
                assembly::image_objects(&a.rgb, &a.segm, &ids).map_err(perr)?,
            );
        }
        self.reset = Some((r.prompt.clone(), images));
        self.obs.clear();
        self.ee.clear();
        self.actions.clear();
        self.targets.clear();
        self.inner.reset(r)
    }
    fn act(
        &mut self,
        obs: &Observation,
        meta: &MetaInfo,
        oracle: &mut dyn Oracle,
    ) -> Result<Option<Action>, EnvError> {
        // Asked before the policy acts, of the state the policy sees; the deterministic rules
        // draw nothing from the env's random stream, so the episode runs as it would unrecorded.
        let target = match &mut self.oracle_targets {
            Some(o) => o.act(obs, meta, oracle)?,
            None => None,
        };
        let a = self.inner.act(obs, meta, oracle)?;
        if let Some(act) = &a {
            self.obs.push(observation_objects(obs, meta)?);
            self.ee.push(obs.ee as u32);
            let bins = upstream_bins();
            let taken = discretize(act, meta, &bins);
            self.actions.push(taken);
            // Where the oracle sees nothing left to do, the step's own action is its target.
            self.targets
                .push(target.map_or(taken, |t| discretize(&t, meta, &bins)));
        }
        Ok(a)
    }
}
