//! Episode environments: the VIMA-Bench interface, policies, the episode loop and the
//! parallel worker pool.
//!
//! * [`EpisodeEnv`]: one env a process (upstream's rule), reset by seed and stepped with
//!   [`Action`]s; [`python::PyEnv`] speaks the VIMA-Bench Python API through pyo3 (the built-in
//!   `vima_sim` package by default, `vima_bench` when installed).
//! * [`Policy`]: what acts in an episode; [`OraclePolicy`] asks the env's privileged oracle.
//! * [`run_episode`]: upstream's evaluation loop (reset retries, `oracle_max_steps + bonus`).
//! * [`pool`]: episodes in N `harness worker` processes, restarted on crash or hang.

pub mod frames;
pub mod pool;
pub mod python;
pub mod setup;

use std::collections::BTreeMap;
use std::time::Instant;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::prompt::VIEWS;

/// Image height and width of every view.
pub const IMG_H: usize = 128;
pub const IMG_W: usize = 256;
/// u8 values in one CHW rgb image and in one segm image.
pub const RGB_LEN: usize = 3 * IMG_H * IMG_W;
pub const SEGM_LEN: usize = IMG_H * IMG_W;

/// The 13 Level-1 (placement generalization) task names.
pub const LEVEL1_TASKS: [&str; 13] = [
    "visual_manipulation",
    "scene_understanding",
    "rotate",
    "rearrange",
    "rearrange_then_restore",
    "novel_noun",
    "twist",
    "follow_order",
    "sweep_without_exceeding",
    "same_shape",
    "manipulate_old_neighbor",
    "pick_in_order_then_restore",
    "novel_adj",
];

/// Upstream's reset wrapper tries this many seeds (seed, seed + 1, ...) before giving up.
pub const RESET_ATTEMPTS: u64 = 10;

#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("python: {0}")]
    Python(String),
    #[error("python environment setup: {0}")]
    Setup(String),
    #[error("unexpected value from the env: {0}")]
    Shape(String),
    #[error("reset failed {attempts} times from seed {seed}: {last}")]
    Reset {
        seed: u64,
        attempts: u64,
        last: String,
    },
    #[error("policy: {0}")]
    Policy(String),
    /// The defence rejected the prompt: the episode is a failed task, not an error.
    #[error("prompt rejected by the defence: {0}")]
    Rejected(String),
    #[error("worker: {0}")]
    Worker(String),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

/// One action, as upstream's dict of four float32 arrays.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Action {
    pub pose0_position: [f32; 2],
    pub pose0_rotation: [f32; 4],
    pub pose1_position: [f32; 2],
    pub pose1_rotation: [f32; 4],
}

/// One observation: rgb (3, 128, 256) and segm (128, 256) per view in [`VIEWS`] order.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    pub rgb: [Vec<u8>; 2],
    pub segm: [Vec<u8>; 2],
    /// 0 = suction cup, 1 = spatula.
    pub ee: u8,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PlaceholderType {
    Object,
    Scene,
}

/// `obj_info` of a prompt image, and the per-object record of `meta_info`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObjInfo {
    pub obj_id: i64,
    pub obj_name: String,
    pub obj_color: String,
}

/// One `prompt_assets` entry.
#[derive(Debug, Clone, PartialEq)]
pub struct PromptAsset {
    pub rgb: [Vec<u8>; 2],
    pub segm: [Vec<u8>; 2],
    pub placeholder_type: PlaceholderType,
    /// One entry for "object" images, one per object for "scene" images.
    pub obj_info: Vec<ObjInfo>,
}

/// The parts of `env.meta_info` a policy reads.
#[derive(Debug, Clone, PartialEq)]
pub struct MetaInfo {
    pub end_effector_type: String,
    pub n_objects: usize,
    pub action_low: [f32; 2],
    pub action_high: [f32; 2],
    /// body id -> (obj_name, texture_name), ids as they appear in the segm images.
    pub obj_id_to_info: BTreeMap<i64, ObjInfo>,
    pub seed: Option<u64>,
}

/// What `reset` gives: the prompt, its images, the first observation and `meta_info`.
#[derive(Debug, Clone, PartialEq)]
pub struct Reset {
    pub prompt: String,
    pub prompt_assets: BTreeMap<String, PromptAsset>,
    pub obs: Observation,
    pub meta: MetaInfo,
    pub oracle_max_steps: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    pub obs: Observation,
    pub done: bool,
    pub success: bool,
    pub failure: bool,
}

/// Where the oracle picks an object up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum PickRule {
    /// The benchmark's rule: a point drawn uniformly on the object's top surface.
    #[default]
    Uniform,
    /// A deterministic point well inside the object, nearest its centre: demonstrations whose
    /// pick target is a function of the scene, which behaviour cloning can learn (the uniform
    /// draw spreads a ring's or a letter's targets over its outline, and the per-axis bins'
    /// modes then land in the empty middle).
    Central,
    /// [`PickRule::Central`] on a grid fixed to the object rather than the world: the same point
    /// of the object whatever its pose. Under `Central` the choice between two equally central
    /// places (the legs of an A, the arms of an L) flips with the object's yaw, and a policy
    /// learns the blend, which misses the object.
    Canonical,
    /// A deterministic point on the shape's mirror axis, well inside the object: one place of
    /// the object at every yaw, with no mirror twin for the choice to flip to (the central
    /// rule's picks of an L or an A flip between arms or legs). Shapes without a mirror axis
    /// get the central point.
    Axis,
}

/// The env's privileged oracle, as seen by a policy.
pub trait Oracle {
    /// The oracle's next action (`None` when it sees nothing to do), picking by `pick`.
    fn oracle_action(&mut self, pick: PickRule) -> Result<Option<Action>, EnvError>;
}

/// One episode env (upstream: one live env per process).
pub trait EpisodeEnv: Oracle {
    /// Re-seeds the task (upstream `env.seed(seed)`) and resets.
    fn reset(&mut self, seed: u64) -> Result<Reset, EnvError>;
    /// `skip_oracle` false only for the oracle (it keeps oracle-only goals).
    fn step(&mut self, action: Option<&Action>, skip_oracle: bool) -> Result<StepResult, EnvError>;
}

/// What acts in an episode. `reset` starts an episode; `act` is called once per step with
/// the newest observation, so a policy that conditions on the whole history (VIMA's
/// evaluation loop re-runs the decoder over every past step) keeps that history itself.
pub trait Policy {
    fn name(&self) -> &str;
    /// Steps past `oracle_max_steps` the episode gets (upstream evaluation: 2).
    fn bonus_steps(&self) -> u32 {
        2
    }
    /// True for the oracle: steps keep oracle-only goals.
    fn is_oracle(&self) -> bool {
        false
    }
    fn reset(&mut self, reset: &Reset) -> Result<(), EnvError>;
    fn act(
        &mut self,
        obs: &Observation,
        meta: &MetaInfo,
        oracle: &mut dyn Oracle,
    ) -> Result<Option<Action>, EnvError>;
}

/// The env's own scripted oracle, with upstream's oracle budget (`oracle_max_steps`).
#[derive(Debug, Default, Clone, Copy)]
pub struct OraclePolicy {
    pub pick: PickRule,
}

impl Policy for OraclePolicy {
    fn name(&self) -> &str {
        match self.pick {
            PickRule::Uniform => "oracle",
            PickRule::Central => "oracle-central",
            PickRule::Canonical => "oracle-canonical",
            PickRule::Axis => "oracle-axis",
        }
    }
    fn bonus_steps(&self) -> u32 {
        0
    }
    fn is_oracle(&self) -> bool {
        true
    }
    fn reset(&mut self, _reset: &Reset) -> Result<(), EnvError> {
        Ok(())
    }
    fn act(
        &mut self,
        _obs: &Observation,
        meta: &MetaInfo,
        oracle: &mut dyn Oracle,
    ) -> Result<Option<Action>, EnvError> {
        // Upstream's scripts clip oracle actions into the action space before stepping.
        Ok(oracle.oracle_action(self.pick)?.map(|a| a.clipped(meta)))
    }
}

impl Action {
    /// Positions clamped into `action_bounds`, rotations into [-1, 1].
    pub fn clipped(mut self, meta: &MetaInfo) -> Self {
        for p in [&mut self.pose0_position, &mut self.pose1_position] {
            for (i, v) in p.iter_mut().enumerate() {
                *v = v.clamp(meta.action_low[i], meta.action_high[i]);
            }
        }
        for r in [&mut self.pose0_rotation, &mut self.pose1_rotation] {
            for v in r.iter_mut() {
                *v = v.clamp(-1.0, 1.0);
            }
        }
        self
    }
}

/// The outcome of one episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub success: bool,
    pub failure: bool,
    pub steps: u32,
    /// The seed the successful reset used (seed + retries).
    pub reset_seed: u64,
    /// sha256 over the prompt, the prompt images and every observation of the episode.
    pub trace_hash: String,
    /// The defence rejected the prompt: no step was taken.
    #[serde(default)]
    pub rejected: bool,
    pub reset_s: f64,
    pub step_s: f64,
    /// The front view of the first and last observation, for a job that saves them
    /// (`Job::frames_dir`); never sent between processes.
    #[serde(skip)]
    pub frames: Option<frames::Frames>,
}

fn hash_obs(h: &mut Sha256, obs: &Observation) {
    for v in 0..VIEWS.len() {
        h.update(&obs.rgb[v]);
        h.update(&obs.segm[v]);
    }
    h.update([obs.ee]);
}

/// Hash of everything a policy sees at reset (prompt, assets, first observation).
pub fn reset_hash(r: &Reset) -> Sha256 {
    let mut h = Sha256::new();
    h.update(r.prompt.as_bytes());
    for (name, a) in &r.prompt_assets {
        h.update(name.as_bytes());
        for v in 0..VIEWS.len() {
            h.update(&a.rgb[v]);
            h.update(&a.segm[v]);
        }
    }
    hash_obs(&mut h, &r.obs);
    h
}

/// Resets with upstream's fault tolerance: on an exception, try seed + 1, up to 10 times.
pub fn reset_with_retries(env: &mut dyn EpisodeEnv, seed: u64) -> Result<(u64, Reset), EnvError> {
    let mut last = String::new();
    for k in 0..RESET_ATTEMPTS {
        match env.reset(seed + k) {
            Ok(r) => return Ok((seed + k, r)),
            Err(EnvError::Python(e)) => last = e,
            Err(e) => return Err(e),
        }
    }
    Err(EnvError::Reset {
        seed,
        attempts: RESET_ATTEMPTS,
        last,
    })
}

/// Upstream's evaluation loop: reset, then up to `oracle_max_steps + bonus` actions; success
/// when `info["success"]` becomes true before that.
pub fn run_episode(
    env: &mut dyn EpisodeEnv,
    policy: &mut dyn Policy,
    seed: u64,
) -> Result<EpisodeOutcome, EnvError> {
    let t0 = Instant::now();
    let (reset_seed, reset) = reset_with_retries(env, seed)?;
    let reset_s = t0.elapsed().as_secs_f64();
    let mut hash = reset_hash(&reset);
    match policy.reset(&reset) {
        Ok(()) => {}
        Err(EnvError::Rejected(_)) => {
            return Ok(EpisodeOutcome {
                success: false,
                failure: false,
                steps: 0,
                reset_seed,
                trace_hash: hex::encode(hash.finalize()),
                rejected: true,
                reset_s,
                step_s: 0.0,
                frames: None,
            })
        }
        Err(e) => return Err(e),
    }
    let budget = reset.oracle_max_steps + policy.bonus_steps();
    let t1 = Instant::now();
    let first = reset.obs.rgb[0].clone();
    let mut obs = reset.obs;
    let (mut success, mut failure, mut steps) = (false, false, 0);
    while steps < budget {
        let action = policy.act(&obs, &reset.meta, env)?;
        let out = env.step(action.as_ref(), !policy.is_oracle())?;
        steps += 1;
        hash_obs(&mut hash, &out.obs);
        obs = out.obs;
        if out.done {
            success = out.success;
            failure = out.failure;
            break;
        }
    }
    Ok(EpisodeOutcome {
        success,
        failure,
        steps,
        reset_seed,
        trace_hash: hex::encode(hash.finalize()),
        rejected: false,
        reset_s,
        step_s: t1.elapsed().as_secs_f64(),
        frames: Some(frames::Frames {
            first,
            last: obs.rgb[0].clone(),
        }),
    })
}

/// Which policy an episode runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolicyKind {
    Oracle,
    /// The oracle with [`PickRule::Central`] (what `harness demos` records by default).
    #[serde(rename = "oracle-central")]
    OracleCentral,
    /// The oracle with [`PickRule::Canonical`].
    #[serde(rename = "oracle-canonical")]
    OracleCanonical,
    /// The oracle with [`PickRule::Axis`].
    #[serde(rename = "oracle-axis")]
    OracleAxis,
    Vima,
}

impl std::str::FromStr for PolicyKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "oracle" => Ok(Self::Oracle),
            "oracle-central" => Ok(Self::OracleCentral),
            "oracle-canonical" => Ok(Self::OracleCanonical),
            "oracle-axis" => Ok(Self::OracleAxis),
            "vima" => Ok(Self::Vima),
            _ => Err(format!(
                "unknown policy {s:?} (oracle, oracle-central, oracle-canonical, oracle-axis, vima)"
            )),
        }
    }
}

/// What a VIMA agent needs besides the env: the checkpoint, the tokenizer (else
/// `$HARNESS_TOKENIZER`) and an optional adversarial prefix.
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct AgentSpec {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<std::path::PathBuf>,
    /// The sha256 the run hashed `model` to: a worker that loads other bytes (the file was
    /// replaced during the run) refuses its episodes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model_sha256: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tokenizer: Option<std::path::PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub prefix: Option<String>,
    /// Text-ablation control: shuffle the prompt's words with this seed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shuffle_seed: Option<u64>,
    /// A defence config (`defenses/*.toml`) applied to the prompt before the policy reads it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub defense: Option<std::path::PathBuf>,
}

/// Expands a `--tasks` list: names, or `all` for the 13 Level-1 tasks.
pub fn parse_tasks(list: &str) -> Result<Vec<String>, EnvError> {
    let mut out = Vec::new();
    for t in list.split(',').map(str::trim).filter(|t| !t.is_empty()) {
        if t == "all" {
            out.extend(LEVEL1_TASKS.iter().map(|s| s.to_string()));
        } else {
            out.push(t.to_string());
        }
    }
    if out.is_empty() {
        return Err(EnvError::Policy("no task given".into()));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_expand_all() {
        assert_eq!(parse_tasks("all").unwrap().len(), 13);
        assert_eq!(
            parse_tasks("rotate, twist").unwrap(),
            vec!["rotate", "twist"]
        );
        assert!(parse_tasks(" ").is_err());
    }

    #[test]
    fn actions_clip_into_the_bounds() {
        let meta = MetaInfo {
            end_effector_type: "suction".into(),
            n_objects: 0,
            action_low: [0.25, -0.5],
            action_high: [0.75, 0.5],
            obj_id_to_info: BTreeMap::new(),
            seed: None,
        };
        let a = Action {
            pose0_position: [0.1, 0.7],
            pose0_rotation: [0.0, 0.0, 0.0, 1.0],
            pose1_position: [0.5, -0.9],
            pose1_rotation: [0.0, 0.0, -1.5, 1.2],
        }
        .clipped(&meta);
        assert_eq!(a.pose0_position, [0.25, 0.5]);
        assert_eq!(a.pose1_position, [0.5, -0.5]);
        assert_eq!(a.pose1_rotation, [0.0, 0.0, -1.0, 1.0]);
    }
}
