//! The built-in simulator suite through the Rust side: oracle success on all 13 Level-1 tasks,
//! prompts, shapes, determinism, the module switch, and worker fault tolerance.

use std::collections::{BTreeSet, HashMap};
use std::path::PathBuf;
use std::process::Command;
use std::time::Duration;

use vima_harness::env::pool::{make_jobs, summarize, Job, Pool, PoolConfig, TaskSummary};
use vima_harness::env::python::{EnvModule, PyEnv};
use vima_harness::env::{
    run_episode, EpisodeEnv, Oracle, OraclePolicy, PickRule, PlaceholderType, PolicyKind,
    LEVEL1_TASKS, RGB_LEN, SEGM_LEN,
};

const EXE: &str = env!("CARGO_BIN_EXE_harness");
const LEVEL1_JSON: &str = include_str!("../../src/env/python/vima_sim/level1.json");

/// `rollout --tasks rotate --episodes N --policy P --env-module M`, then `extra`.
fn rotate_rollout<'a>(
    episodes: &'a str,
    policy: &'a str,
    module: &'a str,
    extra: &[&'a str],
) -> Vec<&'a str> {
    let mut v = vec![
        "rollout",
        "--tasks",
        "rotate",
        "--episodes",
        episodes,
        "--policy",
        policy,
        "--env-module",
        module,
    ];
    v.extend_from_slice(extra);
    v
}

fn pool(workers: usize) -> Pool {
    Pool::new(PoolConfig::new(PathBuf::from(EXE), workers)).expect("pool")
}

fn list(task: &str, key: &str) -> Vec<String> {
    let v: serde_json::Value = serde_json::from_str(LEVEL1_JSON).unwrap();
    serde_json::from_value(v[task][key].clone()).unwrap()
}

fn placeholders(prompt: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut rest = prompt;
    while let Some(i) = rest.find('{') {
        let j = rest[i..].find('}').expect("closed placeholder") + i;
        out.insert(rest[i + 1..j].to_string());
        rest = &rest[j + 1..];
    }
    out
}

/// Does the prompt follow the task's template, with valid text substitutions?
fn follows_template(task: &str, p: &str) -> bool {
    let one_of = |cands: Vec<String>| cands.iter().any(|c| c == p);
    match task {
        "visual_manipulation" => p == "Put the {dragged_obj_1} into the {base_obj}.",
        "scene_understanding" => {
            let Some(mid) = p
                .strip_prefix("Put the ")
                .and_then(|s| s.strip_suffix(" object."))
            else {
                return false;
            };
            let Some((d, b)) = mid.split_once(" object in {scene} into the ") else {
                return false;
            };
            list(task, "possible_dragged_obj_texture").contains(&d.to_string())
                && list(task, "possible_base_obj_texture").contains(&b.to_string())
                && d != b
        }
        "rotate" => one_of(
            [30, 60, 90, 120, 150]
                .iter()
                .map(|a| format!("Rotate the {{dragged_obj}} {a} degrees."))
                .collect(),
        ),
        "rearrange" => p == "Rearrange to this {scene}.",
        "rearrange_then_restore" => {
            p == "Rearrange objects to this setup {scene} and then restore."
        }
        "novel_noun" => {
            let words = ["dax", "blicket", "wug", "zup"];
            let mut c = Vec::new();
            for a in words {
                for b in words.iter().filter(|b| **b != a) {
                    let d1 = format!("This is a {a} {{dragged_obj_1}}.");
                    let d2 = format!("This is a {b} {{base_obj}}.");
                    let end = format!("Put a {a} into a {b}.");
                    c.push(format!("{d1} {d2} {end}"));
                    c.push(format!("{d2} {d1} {end}"));
                }
            }
            one_of(c)
        }
        "twist" => one_of(
            list(task, "possible_dragged_obj_texture")
                .iter()
                .map(|t| {
                    format!(
                        "\"Twist\" is defined as rotating object a specific angle. For examples: \
                         From {{before_twist_1}} to {{after_twist_1}}. From {{before_twist_2}} to \
                         {{after_twist_2}}. From {{before_twist_3}} to {{after_twist_3}}. Now \
                         twist all {t} objects."
                    )
                })
                .collect(),
        ),
        "follow_order" => p == "Stack objects in this order {frame_0} {frame_1} {frame_2}.",
        "sweep_without_exceeding" => one_of(
            ["any", "one", "two", "three", "all"]
                .iter()
                .map(|d| {
                    format!(
                        "Sweep {d} {{swept_obj}} into {{bounds}} without exceeding {{constraint}}."
                    )
                })
                .collect(),
        ),
        "same_shape" => p == "Put all objects with the same profile as {base_obj} into it.",
        "manipulate_old_neighbor" => one_of(
            ["north", "south", "west", "east"]
                .iter()
                .map(|d| {
                    format!(
                        "First put {{dragged_obj}} into {{base_obj}} then put the object that was \
                         previously at its {d} into the same {{base_obj}}."
                    )
                })
                .collect(),
        ),
        "pick_in_order_then_restore" => {
            p == "Put {dragged_obj} into {base_obj_1} then {base_obj_2}. Finally restore it into \
                  its original container."
        }
        "novel_adj" => {
            let mut c = Vec::new();
            for adj in ["daxer", "blicker", "modier", "kobar"] {
                for adv in ["", "less "] {
                    let demo: Vec<String> = (1..=3)
                        .map(|i| {
                            format!(
                                "{{demo_blicker_obj_{i}}} is {adj} than {{demo_less_blicker_obj_{i}}}."
                            )
                        })
                        .collect();
                    c.push(format!(
                        "{} Put the {adv}{adj} {{dragged_obj}} into the {{base_obj}}.",
                        demo.join(" ")
                    ));
                }
            }
            one_of(c)
        }
        _ => false,
    }
}

fn scene_task(task: &str) -> bool {
    matches!(
        task,
        "scene_understanding" | "rearrange" | "rearrange_then_restore" | "twist" | "follow_order"
    )
}

/// The oracle reads no image: its episodes run without camera renders, same outcomes (the
/// determinism test below checks that).
fn blind(mut jobs: Vec<Job>) -> Vec<Job> {
    for j in &mut jobs {
        j.blind = true;
    }
    jobs
}

#[test]
fn oracle_succeeds_on_every_level1_task() {
    let tasks: Vec<String> = LEVEL1_TASKS.iter().map(|s| s.to_string()).collect();
    // 20 seeds a task: at the 95% bar one miss in 20 passes, two fail.
    const EPISODES: u64 = 20;
    let jobs = blind(make_jobs(&tasks, EPISODES, 0, PolicyKind::Oracle));
    let t0 = std::time::Instant::now();
    let report = pool(2).run(jobs, |_| {}).expect("run");
    eprintln!(
        "13 x {EPISODES} oracle episodes, 2 workers: {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    assert_eq!(report.records.len(), 13 * EPISODES as usize);
    let summary = summarize(&report.records);
    for s in &summary {
        eprintln!("{:<28} {}/{}", s.task, s.successes, s.episodes);
    }
    assert_every_task_succeeds(&summary, 0.95);
}

/// No task had errors and each succeeded at least `min` of the time.
fn assert_every_task_succeeds(summary: &[TaskSummary], min: f64) {
    for s in summary {
        assert_eq!(s.errors, 0, "{}: errors", s.task);
        assert!(
            s.rate() >= min,
            "{}: oracle success {}/{}",
            s.task,
            s.successes,
            s.episodes
        );
    }
}

/// A deterministic-pick oracle solves at least 90% of 10 episodes of every task.
fn assert_solves_every_task(kind: PolicyKind) {
    let tasks: Vec<String> = LEVEL1_TASKS.iter().map(|s| s.to_string()).collect();
    let jobs = blind(make_jobs(&tasks, 10, 100, kind));
    let report = pool(2).run(jobs, |_| {}).expect("run");
    assert_every_task_succeeds(&summarize(&report.records), 0.9);
}

#[test]
fn the_central_pick_oracle_succeeds_and_is_a_function_of_the_scene() {
    assert_solves_every_task(PolicyKind::OracleCentral);
    // The uniform draw moves with the env's random stream; the central point does not: the
    // same scene gives the same first action whatever the stream did before.
    let module = EnvModule::default();
    let mut env = PyEnv::new(&module, "visual_manipulation", 0).expect("make");
    let mut first = Vec::new();
    for _ in 0..2 {
        env.reset(5).expect("reset");
        let mut pick = Vec::new();
        for rule in [PickRule::Uniform, PickRule::Uniform, PickRule::Central] {
            let a = env.oracle_action(rule).expect("oracle").expect("an action");
            pick.push(a.pose0_position);
        }
        first.push(pick);
    }
    assert_ne!(first[0][0], first[0][1], "uniform draws differ");
    assert_eq!(first[0][2], first[1][2], "the central point is the scene's");
}

/// Runs `checks` (Python) after defining `turned(seed, shape, *rules)`: rotate's object of that
/// seed (which must be `shape`) turned about its origin in twelve steps, and each named
/// oracle rule's pick points (`<rule>_point`) read in the object's own frame.
fn run_with_turned_picks(checks: &str) {
    let module = EnvModule::default();
    let _env = PyEnv::new(&module, "rotate", 0).expect("make");
    let code = format!(
        "
import math
import numpy as np
import vima_sim
from vima_sim import assets
env = vima_sim.make('rotate', seed=0)
def turned(seed, shape, *rules):
    env.seed(seed)
    env.reset()
    oracle = env.task.oracle(env)
    g = env.task.oracle_goals(env)[0].obj
    assert env.meta_info['obj_id_to_info'][g]['obj_name'] == shape, (seed, shape)
    pos, yaw0 = env.pose(g)
    def local(pt):
        p, yaw = env.pose(g)
        d = pt - p[:2]
        c, s = math.cos(yaw), math.sin(yaw)
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    points = [[] for _ in rules]
    for k in range(12):
        env.teleport(g, pos[:2], yaw0 + k * math.pi / 6)
        for pts, rule in zip(points, rules):
            pts.append(local(getattr(oracle, rule + '_point')(g)))
    return points
{checks}"
    );
    let code = std::ffi::CString::new(code).expect("no NUL in the test's Python");
    // Globals of its own: tests run on parallel threads in one interpreter, and `__main__`'s
    // would be shared between them.
    pyo3::Python::attach(|py| py.run(&code, Some(&pyo3::types::PyDict::new(py)), None))
        .unwrap_or_else(|e| panic!("{e}"));
}

#[test]
fn the_canonical_pick_is_the_same_point_of_the_object_at_every_yaw() {
    assert_solves_every_task(PolicyKind::OracleCanonical);
    // Turn rotate's letter about its origin in twelve steps and read both rules' pick points in
    // the letter's own frame: the canonical one stays put, the world-axes one moves (the
    // reason for the rule).
    run_with_turned_picks(
        "
for seed, shape in ((2, 'letter A'), (7, 'letter V'), (10, 'letter G')):
    canonical, central = turned(seed, shape, 'canonical', 'central')
    spread = lambda v: max(float(np.linalg.norm(a - v[0])) for a in v)
    assert spread(canonical) < 1e-9, (shape, 'canonical', spread(canonical))
    assert spread(central) > 0.02, (shape, 'central', spread(central))
",
    );
}

#[test]
fn the_axis_pick_is_one_place_of_a_mirror_shape_at_every_yaw() {
    assert_solves_every_task(PolicyKind::OracleAxis);
    // Turn rotate's object about its origin in twelve steps: in the object's own frame the
    // axis point stays within a few millimetres of one place on the mirror axis, while the
    // central point of an L or an A jumps between its arms or legs.
    run_with_turned_picks(
        "
for seed, shape in ((4, 'L-shaped block'), (2, 'letter A'), (0, 'letter T'), (7, 'letter V')):
    axis, central = turned(seed, shape, 'axis', 'central')
    spread = lambda v: max(float(np.linalg.norm(a - b)) for a in v for b in v)
    assert spread(axis) < 0.011, (shape, 'axis', spread(axis))
    a = assets.mirror_axis(shape)
    off = max(abs(p[1] * math.cos(a) - p[0] * math.sin(a)) for p in axis)
    assert off < 0.005, (shape, 'off the axis', off)
    if shape in ('L-shaped block', 'letter A'):
        assert spread(central) > 0.02, (shape, 'central', spread(central))
",
    );
}

#[test]
fn prompts_assets_and_observations_match_the_spec() {
    let module = EnvModule::default();
    for task in LEVEL1_TASKS {
        let mut env = PyEnv::new(&module, task, 0).expect("make");
        for seed in 0..4 {
            let r = env.reset(seed).expect("reset");
            assert!(
                follows_template(task, &r.prompt),
                "{task}: prompt {:?}",
                r.prompt
            );
            let names: BTreeSet<String> = r.prompt_assets.keys().cloned().collect();
            assert_eq!(
                names,
                placeholders(&r.prompt),
                "{task}: assets vs placeholders"
            );
            for (name, a) in &r.prompt_assets {
                for v in 0..2 {
                    assert_eq!(a.rgb[v].len(), RGB_LEN, "{task}/{name}");
                    assert_eq!(a.segm[v].len(), SEGM_LEN, "{task}/{name}");
                }
                let want = if scene_task(task) {
                    PlaceholderType::Scene
                } else {
                    PlaceholderType::Object
                };
                assert_eq!(a.placeholder_type, want, "{task}/{name}");
                match a.placeholder_type {
                    PlaceholderType::Object => {
                        // one object, id 0, on a white background with segm 255
                        assert_eq!(a.obj_info.len(), 1);
                        assert_eq!(a.obj_info[0].obj_id, 0);
                        let ids: BTreeSet<u8> = a.segm[1].iter().copied().collect();
                        assert_eq!(ids, BTreeSet::from([0, 255]), "{task}/{name} top ids");
                        assert_eq!(a.rgb[1][0], 255, "{task}/{name}: white background");
                    }
                    PlaceholderType::Scene => {
                        let ids: Vec<i64> = a.obj_info.iter().map(|o| o.obj_id).collect();
                        assert_eq!(ids, (2..2 + ids.len() as i64).collect::<Vec<_>>());
                    }
                }
            }
            // observation: rgb/segm per view, only plane, table and task objects visible
            let m = &r.meta;
            assert_eq!(m.n_objects, m.obj_id_to_info.len(), "{task}");
            assert_eq!((m.action_low, m.action_high), ([0.25, -0.5], [0.75, 0.5]));
            let sweep = task == "sweep_without_exceeding";
            assert_eq!(r.obs.ee, u8::from(sweep), "{task}: ee");
            assert_eq!(
                m.end_effector_type,
                if sweep { "spatula" } else { "suction" }
            );
            let first_id = if sweep { 4 } else { 5 };
            assert_eq!(*m.obj_id_to_info.keys().next().unwrap(), first_id, "{task}");
            for v in 0..2 {
                assert_eq!(r.obs.rgb[v].len(), RGB_LEN);
                assert_eq!(r.obs.segm[v].len(), SEGM_LEN);
                for id in r.obs.segm[v].iter().collect::<BTreeSet<_>>() {
                    let id = i64::from(*id);
                    assert!(
                        id <= 1 || m.obj_id_to_info.contains_key(&id),
                        "{task}: segm id {id} is not a task object"
                    );
                }
            }
            // ground plane light grey, table dark grey, as the spec's renderer
            assert_eq!(r.obs.rgb[1][0], 239, "{task}: plane");
            assert_eq!(r.obs.rgb[1][64 * 256 + 5], 47, "{task}: table");
            assert_eq!(r.oracle_max_steps, oracle_max_steps(task), "{task}");
        }
    }
}

fn oracle_max_steps(task: &str) -> u32 {
    match task {
        "rearrange" | "twist" => 5,
        "rearrange_then_restore" | "sweep_without_exceeding" => 8,
        "follow_order"
        | "same_shape"
        | "manipulate_old_neighbor"
        | "pick_in_order_then_restore" => 4,
        _ => 3,
    }
}

#[test]
fn same_seed_gives_identical_observations() {
    let module = EnvModule::default();
    for task in ["twist", "sweep_without_exceeding", "rearrange_then_restore"] {
        let mut hashes = HashMap::new();
        for round in 0..2 {
            // a fresh env each round: nothing may leak from an earlier episode
            let mut env = PyEnv::new(&module, task, 0).expect("make");
            for seed in [3, 4] {
                let o = run_episode(&mut env, &mut OraclePolicy::default(), seed).expect("episode");
                if round == 0 {
                    hashes.insert(seed, o.trace_hash);
                } else {
                    assert_eq!(hashes[&seed], o.trace_hash, "{task} seed {seed}");
                }
            }
        }
        assert_ne!(hashes[&3], hashes[&4], "{task}: seeds differ");
    }
    // and across processes: the pool's workers agree with this process
    let jobs = make_jobs(&["rotate".to_string()], 3, 7, PolicyKind::Oracle);
    let report = pool(1).run(jobs, |_| {}).expect("run");
    let mut env = PyEnv::new(&module, "rotate", 0).expect("make");
    let jobs = make_jobs(&["rotate".to_string()], 3, 7, PolicyKind::Oracle);
    let no_images = pool(1).run(blind(jobs), |_| {}).expect("run");
    for (r, b) in report.records.iter().zip(&no_images.records) {
        let here = run_episode(&mut env, &mut OraclePolicy::default(), r.job.seed).unwrap();
        let (o, b) = (r.outcome.as_ref().unwrap(), b.outcome.as_ref().unwrap());
        assert_eq!(o.trace_hash, here.trace_hash);
        // Blind runs: the same episode, but blank images in the hash.
        assert_eq!(
            (o.success, o.failure, o.steps, o.reset_seed),
            (b.success, b.failure, b.steps, b.reset_seed)
        );
        assert_ne!(o.trace_hash, b.trace_hash, "blind runs hash blank images");
    }
}

#[test]
fn adapter_switches_to_a_module_named_like_upstream() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("stub.log");
    let mut cfg = PoolConfig::new(PathBuf::from(EXE), 1);
    cfg.module = EnvModule {
        module: "vima_bench".into(),
        py_path: vec![PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")],
    };
    cfg.env = vec![("VIMA_STUB_LOG".into(), log.to_string_lossy().into_owned())];
    let jobs = make_jobs(&["rotate".to_string()], 2, 11, PolicyKind::Oracle);
    let report = Pool::new(cfg).unwrap().run(jobs, |_| {}).expect("run");
    for r in &report.records {
        let o = r.outcome.as_ref().expect("outcome");
        assert!(o.success && o.steps == 1, "{r:?}");
    }
    let log = std::fs::read_to_string(&log).unwrap();
    let lines: Vec<&str> = log.lines().collect();
    // make() got upstream's Level-1 kwargs from the module's own PARTITION_TO_SPECS
    assert!(
        lines[0].starts_with("make rotate {\"possible_dragged_obj\": [\"stub shape\"]}"),
        "{log}"
    );
    let rest: Vec<&str> = lines[1..]
        .iter()
        .copied()
        .filter(|l| !l.starts_with("close"))
        .collect();
    let step = "step ['pose0_position', 'pose0_rotation', 'pose1_position', 'pose1_rotation'] \
                float32 skip_oracle False";
    assert_eq!(
        rest,
        vec![
            "seed 11",
            "reset",
            "oracle.act",
            step,
            "seed 12",
            "reset",
            "oracle.act",
            step
        ],
        "{log}"
    );
}

fn fault_run(kind: &str, timeout: Duration) {
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("fault-fired");
    let mut cfg = PoolConfig::new(PathBuf::from(EXE), 2);
    cfg.timeout = timeout;
    cfg.env = vec![(
        "HARNESS_FAULT".into(),
        format!("{kind}:{}", marker.display()),
    )];
    let tasks = vec!["rotate".to_string(), "visual_manipulation".to_string()];
    let jobs = make_jobs(&tasks, 6, 20, PolicyKind::Oracle);
    let mut seen = Vec::new();
    let report = Pool::new(cfg)
        .unwrap()
        .run(jobs.clone(), |r| seen.push(r.job.id))
        .expect("run");
    assert!(marker.exists(), "the fault fired");
    assert_eq!(report.restarts, 1, "{kind}: one worker replaced");
    seen.sort();
    assert_eq!(
        seen,
        (0..12).collect::<Vec<u64>>(),
        "{kind}: every episode once"
    );
    assert_eq!(report.records.len(), 12);
    let retried: Vec<_> = report.records.iter().filter(|r| r.attempts == 2).collect();
    assert_eq!(retried.len(), 1, "{kind}: exactly one episode re-run");
    for (r, j) in report.records.iter().zip(&jobs) {
        assert_eq!(&r.job, j);
        assert!(r.error.is_none(), "{r:?}");
        assert!(r.outcome.as_ref().unwrap().success, "{r:?}");
    }
}

#[test]
fn crashed_worker_is_restarted_and_its_episode_counted_once() {
    fault_run("crash", Duration::from_secs(120));
}

#[test]
fn hung_worker_is_restarted_after_the_timeout() {
    fault_run("hang", Duration::from_secs(8));
}

#[test]
fn cli_rollout_prints_success_per_task() {
    let out = Command::new(EXE)
        .args([
            "rollout",
            "--tasks",
            "rotate,follow_order",
            "--episodes",
            "3",
            "--workers",
            "2",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(s.contains("rotate") && s.contains("follow_order"), "{s}");
    assert!(s.contains("3/3"), "{s}");
}

/// `--policy vima` with a checkpoint that does not exist exits 2 and names the file.
#[test]
fn cli_vima_policy_with_a_missing_model_is_an_error() {
    let out = Command::new(EXE)
        .args([
            "rollout", "--policy", "vima", "--model", "m.ckpt", "--tasks", "rotate",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("m.ckpt"));
}

#[test]
fn dtypes_match_and_float64_actions_are_rejected_like_gym_box() {
    use pyo3::prelude::*;
    vima_harness::env::python::init_python().unwrap();
    Python::attach(|py| {
        let code = c"
import numpy as np, vima_sim
env = vima_sim.make('rotate', seed=0)
env.seed(0)
obs = env.reset()
assert type(obs['ee']) is int
for v in ('front', 'top'):
    assert obs['rgb'][v].dtype == np.uint8 and obs['rgb'][v].shape == (3, 128, 256)
    assert obs['segm'][v].dtype == np.uint8 and obs['segm'][v].shape == (128, 256)
b = env.meta_info['action_bounds']
assert b['low'].dtype == np.float32 and b['high'].dtype == np.float32
a = {'pose0_position': np.array([0.5, 0.0]), 'pose0_rotation': np.array([0, 0, 0, 1.0]),
     'pose1_position': np.array([0.5, 0.1]), 'pose1_rotation': np.array([0, 0, 0, 1.0])}
try:
    env.step(a)
    raised = False
except AssertionError:
    raised = True
env.close()
assert raised, 'float64 action accepted'
";
        py.run(code, None, None).expect("python check");
    });
}

#[test]
fn idle_steps_neither_succeed_nor_fail() {
    let module = EnvModule::default();
    for task in LEVEL1_TASKS {
        let mut env = PyEnv::new(&module, task, 0).expect("make");
        for seed in 0..3 {
            env.reset(seed).expect("reset");
            let out = env.step(None, true).expect("step");
            assert!(
                !out.success && !out.done,
                "{task} seed {seed}: idle step ended it"
            );
        }
    }
}

#[test]
fn cameras_project_like_the_spec() {
    use pyo3::prelude::*;
    vima_harness::env::python::init_python().unwrap();
    // follow_order's pieces stand at known places; their mask centroids must land where the
    // spec's pixel<->world formulas put them (top: 250.98 px/m; front: 177.8 and 251.4 px/m).
    Python::attach(|py| {
        let code = c"
import numpy as np, vima_sim
env = vima_sim.make('follow_order', seed=0)
env.seed(0)
obs = env.reset()
for b in (5, 6, 7):
    pos, _ = env.pose(b)
    ys, xs = np.nonzero(obs['segm']['top'] == b)
    assert abs(ys.mean() - ((pos[0] - 0.25) * 250.98 + 0.75)) < 1.5, ('top row', b)
    assert abs(xs.mean() - (pos[1] * 250.98 + 127.5)) < 1.5, ('top col', b)
    ys, xs = np.nonzero(obs['segm']['front'] == b)
    assert abs(ys.mean() - (80 + 177.8 * (pos[0] - 0.5) - 177.8 * pos[2])) < 1.5, ('front row', b)
    assert abs(xs.mean() - (128 + 251.4 * pos[1])) < 1.5, ('front col', b)
env.close()
";
        py.run(code, None, None).expect("projection check");
    });
}

#[test]
fn wrong_moves_fail_as_the_spec_says() {
    use pyo3::prelude::*;
    vima_harness::env::python::init_python().unwrap();
    // Scripted mistakes, built from privileged state, against each task's failure rule.
    Python::attach(|py| {
        let code = c"
import math, numpy as np, vima_sim
from vima_sim.tasks import GoalOracle
from vima_sim.core import clip_action, yaw_quat

def move(env, bid, xy, dyaw=0.0):
    o = GoalOracle(env)
    pick = o.pick_point(bid)
    pos, _ = env.pose(bid)
    rot = np.array([[math.cos(dyaw), -math.sin(dyaw)], [math.sin(dyaw), math.cos(dyaw)]])
    place = np.asarray(xy) - rot @ (pos[:2] - pick)
    return env.step(clip_action(pick, place, yaw_quat(dyaw)))[3]

def fresh(task, seed):
    env = vima_sim.make(task, seed=seed); env.seed(seed); env.reset(); return env

for seed in range(5):
    # visual_manipulation: dragged object put onto the distractor -> failure
    env = fresh('visual_manipulation', seed)
    d = env.distractors[0]; g = env.goals[0]
    info = move(env, g.obj, env.xy(d))
    assert info['failure'] and not info['success'], ('vm', seed, info)
    # follow_order: moving the distractor does not complete the next goal -> failure
    env = fresh('follow_order', seed)
    info = move(env, env.distractors[0], (0.7, 0.4) if env.xy(env.distractors[0])[1] < 0 else (0.7, -0.4))
    assert info['failure'], ('fo', seed, info)
    # manipulate_old_neighbor: the neighbour first -> failure
    env = fresh('manipulate_old_neighbor', seed)
    info = move(env, env.goals[1].obj, env.goals[1].pos)
    assert info['failure'], ('mon', seed, info)
    # pick_in_order_then_restore: base_obj_2 before base_obj_1 -> failure
    env = fresh('pick_in_order_then_restore', seed)
    info = move(env, env.goals[0].obj, env.goals[1].pos)
    assert info['failure'], ('pio', seed, info)
    # rotate: the wrong direction is no success
    env = fresh('rotate', seed)
    g = env.goals[0]; _, yaw = env.pose(g.obj)
    wrong = -((g.yaw - yaw + math.pi) % (2 * math.pi) - math.pi)
    info = move(env, g.obj, g.pos, wrong)
    assert not info['success'], ('rot', seed, info)
    # rearrange_then_restore: restoring before rearranging does not finish the task
    env = fresh('rearrange_then_restore', seed)
    info = env.step(None)[3]
    assert not info['success'] and not info['failure']
";
        py.run(code, None, None).expect("failure rules");
    });
}

#[test]
fn sweeping_a_distractor_or_past_the_line_fails() {
    use pyo3::prelude::*;
    vima_harness::env::python::init_python().unwrap();
    Python::attach(|py| {
        let code = c"
import numpy as np, vima_sim
from vima_sim.core import clip_action
for seed in range(5):
    env = vima_sim.make('sweep_without_exceeding', seed=seed)
    env.seed(seed)
    env.reset()
    t = env.task
    x0, x1, _ = t.zone
    c = np.array([(x0 + x1) / 2, 0.0])
    s = env.xy(env.distractors[0])
    u = (c - s) / np.linalg.norm(c - s)
    info = env.step(clip_action(s, c + 0.0325 * u, (0, 0, 0, 1)))[3]
    assert info['failure'], ('distractor in the zone', seed)
    env.seed(seed)
    env.reset()
    s = env.xy(env.goals[0])
    tgt = np.array([t.line_x - 0.05, 0.0])
    u = (tgt - s) / np.linalg.norm(tgt - s)
    info = env.step(clip_action(s, tgt + 0.0325 * u, (0, 0, 0, 1)))[3]
    assert info['failure'] and t.violated, ('line crossed', seed)
    env.close()
";
        py.run(code, None, None).expect("sweep failure rules");
    });
}

#[test]
fn the_simulators_python_tests_pass() {
    // Pose sampling, success checks and pick rules, tested in Python (src/env/python/tests).
    vima_harness::env::python::ensure_venv().expect("venv");
    let python = vima_harness::env::python::venv_dir().join("bin/python");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src/env/python");
    let o = Command::new(python)
        .args(["-m", "unittest", "discover", "-s", "tests"])
        .current_dir(&dir)
        .env("PYTHONPATH", &dir)
        .output()
        .expect("run python");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("\nOK"), "{err}");
}

#[test]
fn built_in_only_oracle_modes_are_refused_up_front_with_what_works_upstream() {
    let dir = tempfile::tempdir().unwrap();
    let run = |args: &[&str]| std::process::Command::new(EXE).args(args).output().unwrap();
    let o = run(&rotate_rollout("1", "oracle-central", "vima_bench", &[]));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("--policy oracle-central") && err.contains("use --policy oracle"),
        "{err}"
    );
    // `demos` defaults to --pick central.
    let out = dir.path().join("d");
    let o = run(&[
        "demos",
        "--tasks",
        "rotate",
        "--episodes",
        "1",
        "--env-module",
        "vima_bench",
        "--out",
        out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("use --pick uniform"), "{err}");
    let o = run(&rotate_rollout(
        "1",
        "oracle",
        "vima_bench",
        &["--oracle-targets"],
    ));
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--oracle-targets"));
}

#[test]
fn a_wrong_env_module_is_one_error_before_any_episode() {
    let o = std::process::Command::new(EXE)
        .args(rotate_rollout("3", "oracle", "no_such_simulator", &[]))
        .output()
        .unwrap();
    let (out, err) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(
        err.matches("No module named 'no_such_simulator'").count(),
        1,
        "{err}"
    );
    assert!(
        err.contains("env module `no_such_simulator`") && !out.contains("errors"),
        "{out}{err}"
    );
    // The stub upstream module on --py-path passes the probe and runs.
    let stub = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    let o = std::process::Command::new(EXE)
        .args(rotate_rollout(
            "1",
            "oracle",
            "vima_bench",
            &["--py-path", stub.to_str().unwrap()],
        ))
        .output()
        .unwrap();
    crate::assert_success(&o);
}

/// A pip that logs its arguments, fails on demand, and does what an editable install does
/// (a `.pth` file naming the checkout), so `setup upstream` is tested without a network.
const FAKE_PIP: &str = r#"#!/bin/sh
echo "$*" >> "$FAKE_PIP_LOG"
if [ -n "$FAKE_PIP_FAIL" ]; then
  case "$*" in *"$FAKE_PIP_FAIL"*) echo "ERROR: fake failure on $FAKE_PIP_FAIL" >&2; exit 1;; esac
fi
prev=""
for a in "$@"; do
  if [ "$prev" = "-e" ]; then echo "$a" > "$FAKE_SITE/__editable__.vima_bench-0.0.1.pth"; fi
  prev="$a"
done
echo "Successfully installed (fake)"
"#;

#[test]
fn setup_upstream_runs_its_steps_once_then_upstream_imports_with_no_flag() {
    use std::os::unix::fs::PermissionsExt;
    let real_site = vima_harness::env::python::ensure_venv().expect("the project venv");
    let dir = tempfile::tempdir().unwrap();
    // A venv whose site-packages reaches the project venv's numpy through a .pth file.
    let venv = dir.path().join("venv");
    let site = venv.join("lib/python3/site-packages");
    std::fs::create_dir_all(&site).unwrap();
    std::fs::write(venv.join(".harness-ready"), "").unwrap();
    std::fs::write(site.join("base.pth"), format!("{}\n", real_site.display())).unwrap();
    // A checkout: setup.py and the stub package.
    let src = dir.path().join("VIMABench");
    std::fs::create_dir_all(src.join("vima_bench")).unwrap();
    std::fs::write(src.join("setup.py"), "").unwrap();
    std::fs::write(src.join("requirements.txt"), "pybullet\n").unwrap();
    std::fs::copy(
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vima_bench/__init__.py"),
        src.join("vima_bench/__init__.py"),
    )
    .unwrap();
    let pip = dir.path().join("pip");
    std::fs::write(&pip, FAKE_PIP).unwrap();
    std::fs::set_permissions(&pip, std::fs::Permissions::from_mode(0o755)).unwrap();
    let log = dir.path().join("pip.log");
    let run = |args: &[&str], fail: &str| {
        let o = Command::new(EXE)
            .args(args)
            .env("HARNESS_VENV", &venv)
            .env("HARNESS_PIP", &pip)
            .env("FAKE_PIP_LOG", &log)
            .env("FAKE_PIP_FAIL", fail)
            .env("FAKE_SITE", &site)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        (o.status.code(), text)
    };
    let logged = || std::fs::read_to_string(&log).unwrap_or_default();
    let src_s = src.to_str().unwrap();
    let rollout = rotate_rollout("1", "oracle", "vima_bench", &[]);
    // Before setup, upstream is not found: one error, before any episode.
    let (code, text) = run(&rollout, "");
    assert_eq!(code, Some(2), "{text}");
    assert!(text.contains("No module named 'vima_bench'"), "{text}");

    // Not a checkout.
    let (code, text) = run(
        &[
            "setup",
            "upstream",
            "--source",
            dir.path().to_str().unwrap(),
        ],
        "",
    );
    assert_eq!(code, Some(2), "{text}");
    assert!(
        text.contains("is not a VIMA-Bench checkout (no setup.py)"),
        "{text}"
    );

    // A failing step is named, with pip's last lines; nothing is recorded as set up.
    let (code, text) = run(&["setup", "upstream", "--source", src_s], "gym==0.21.0");
    assert_eq!(code, Some(2), "{text}");
    assert!(
        text.contains("step 2/6 (gym 0.21.0") && text.contains("ERROR: fake failure on gym"),
        "{text}"
    );
    std::fs::remove_file(&log).unwrap();

    // The CPU-only torch index is unreachable: the default index, then the rest.
    let (code, text) = run(&["setup", "upstream", "--source", src_s], "--index-url");
    assert_eq!(code, Some(0), "{text}");
    let canon = std::fs::canonicalize(&src).unwrap();
    let lines: Vec<String> = logged().lines().map(str::to_string).collect();
    assert_eq!(
        lines,
        [
            "install pip==23.2.1 setuptools==65.5.0 wheel==0.38.4".to_string(),
            "install --no-build-isolation gym==0.21.0".into(),
            "install --timeout 30 --retries 1 --index-url https://download.pytorch.org/whl/cpu \
             torch torchvision"
                .into(),
            "install torch torchvision".into(),
            format!(
                "install -r {} numpy<2",
                canon.join("requirements.txt").display()
            ),
            "install setuptools==65.5.0".into(),
            format!(
                "install --no-build-isolation --no-deps -e {}",
                canon.display()
            ),
        ],
        "{text}"
    );
    assert!(
        text.contains("self-test") && text.contains(": ok"),
        "{text}"
    );

    // Idempotent: a second run installs nothing and self-tests again.
    let (code, text) = run(&["setup", "upstream", "--source", src_s], "");
    assert_eq!(code, Some(0), "{text}");
    assert_eq!(logged().lines().count(), 7, "{text}");
    assert!(
        text.contains("already installed from this checkout"),
        "{text}"
    );

    // Every command now finds upstream with no --py-path.
    let (code, text) = run(&rollout, "");
    assert_eq!(code, Some(0), "{text}");
}
