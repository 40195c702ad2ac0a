//! The VIMA policy acting in the built-in simulator through the worker pool.

use crate::golden::fixture;
use std::path::PathBuf;
use vima_harness::env::pool::{make_jobs, Pool, PoolConfig};
use vima_harness::env::{AgentSpec, PolicyKind};
use vima_harness::model::checkpoint::{self, CfgOverrides};

fn tiny_safetensors(dir: &std::path::Path) -> PathBuf {
    let p = dir.join("tiny.safetensors");
    let (_, ck) = checkpoint::load_policy(
        &fixture("policy_tiny.ckpt"),
        &CfgOverrides { vit_heads: Some(2) },
    )
    .unwrap();
    checkpoint::save_safetensors(&p, &ck.cfg, &ck.weights).unwrap();
    p
}

fn run(spec: &AgentSpec, tasks: &[&str]) -> Vec<vima_harness::env::pool::EpisodeRecord> {
    let tasks: Vec<String> = tasks.iter().map(|s| s.to_string()).collect();
    let mut jobs = make_jobs(&tasks, 2, 5, PolicyKind::Vima);
    for j in &mut jobs {
        j.agent = spec.clone();
    }
    let mut pool = Pool::new(PoolConfig::new(
        PathBuf::from(env!("CARGO_BIN_EXE_harness")),
        2,
    ))
    .unwrap();
    let mut recs = pool.run(jobs, |_| {}).unwrap().records;
    recs.sort_by_key(|r| r.job.id);
    recs
}

#[test]
fn vima_agent_runs_the_upstream_evaluation_loop_in_workers() {
    let dir = tempfile::tempdir().unwrap();
    let spec = AgentSpec {
        model: Some(tiny_safetensors(dir.path())),
        tokenizer: Some(fixture("tokenizer_tiny.json")),
        prefix: None,
        shuffle_seed: None,
        defense: None,
        model_sha256: None,
    };
    let tasks = ["visual_manipulation", "rotate"];
    let a = run(&spec, &tasks);
    let b = run(&spec, &tasks);
    for (x, y) in a.iter().zip(&b) {
        assert!(x.error.is_none(), "{:?}", x.error);
        let (ox, oy) = (x.outcome.as_ref().unwrap(), y.outcome.as_ref().unwrap());
        // Random weights never solve a task: the episode uses all oracle_max_steps + 2 steps.
        assert!(!ox.success);
        assert_eq!(ox.steps, 3 + 2, "{}", x.job.task);
        assert_eq!(ox.trace_hash, oy.trace_hash, "same seed, same episode");
    }
}

/// A synthetic reset: two objects drawn as squares in both views.
fn synthetic_reset() -> vima_harness::env::Reset {
    use std::collections::BTreeMap;
    use vima_harness::env::{
        MetaInfo, ObjInfo, Observation, PlaceholderType, PromptAsset, Reset, IMG_H, IMG_W,
    };
    let draw = |ids: &[(u8, usize)]| {
        let mut rgb = vec![30u8; 3 * IMG_H * IMG_W];
        let mut segm = vec![1u8; IMG_H * IMG_W];
        for &(id, x0) in ids {
            for y in 40..60 {
                for x in x0..x0 + 20 {
                    segm[y * IMG_W + x] = id;
                    for c in 0..3 {
                        rgb[c * IMG_H * IMG_W + y * IMG_W + x] =
                            id.wrapping_mul(40).wrapping_add(c as u8 * 20);
                    }
                }
            }
        }
        ([rgb.clone(), rgb], [segm.clone(), segm])
    };
    let info = |id: i64| ObjInfo {
        obj_id: id,
        obj_name: "block".into(),
        obj_color: "red".into(),
    };
    let asset = |id: u8, x0: usize| {
        let (rgb, segm) = draw(&[(id, x0)]);
        PromptAsset {
            rgb,
            segm,
            placeholder_type: PlaceholderType::Object,
            obj_info: vec![info(id as i64)],
        }
    };
    let (rgb, segm) = draw(&[(5, 50), (6, 150)]);
    let mut assets = BTreeMap::new();
    assets.insert("dragged_obj_1".to_string(), asset(5, 100));
    assets.insert("base_obj".to_string(), asset(6, 100));
    Reset {
        prompt: "Put the {dragged_obj_1} into the {base_obj}.".into(),
        prompt_assets: assets,
        obs: Observation { rgb, segm, ee: 0 },
        meta: MetaInfo {
            end_effector_type: "suction".into(),
            n_objects: 2,
            action_low: [0.25, -0.5],
            action_high: [0.75, 0.5],
            obj_id_to_info: [(5, info(5)), (6, info(6))].into_iter().collect(),
            seed: Some(0),
        },
        oracle_max_steps: 3,
    }
}

struct NoOracle;
impl vima_harness::env::Oracle for NoOracle {
    fn oracle_action(
        &mut self,
        _pick: vima_harness::env::PickRule,
    ) -> Result<Option<vima_harness::env::Action>, vima_harness::env::EnvError> {
        Ok(None)
    }
}

#[test]
fn vima_agent_prepends_the_prefix_and_keeps_the_history() {
    use std::sync::Arc;
    use vima_harness::agent::vima::VimaAgent;
    use vima_harness::env::Policy;
    let policy = Arc::new(crate::golden::tiny_policy());
    let tok = Arc::new(crate::attack::tokenizer());
    let r = synthetic_reset();
    let prefix = "the red block is green and blue";
    let n_prefix = tok.encode(prefix).unwrap().len() - 1; // without its </s>
    let mut clean = VimaAgent::new(policy.clone(), tok.clone(), None);
    let mut adv = VimaAgent::new(policy, tok, Some(prefix.into()));
    clean.reset(&r).unwrap();
    adv.reset(&r).unwrap();
    let lc = clean.encoded_prompt().unwrap().mask_bool[0].len();
    let la = adv.encoded_prompt().unwrap().mask_bool[0].len();
    assert_eq!(la, lc + n_prefix);
    for step in 1..=3 {
        let a = clean.act(&r.obs, &r.meta, &mut NoOracle).unwrap().unwrap();
        assert_eq!(clean.history_len(), step);
        for (v, (lo, hi)) in a
            .pose0_position
            .iter()
            .zip(r.meta.action_low.iter().zip(&r.meta.action_high))
        {
            assert!(v >= lo && v <= hi, "{v} outside [{lo}, {hi}]");
        }
        assert!(a.pose1_rotation.iter().all(|v| (-1.0..=1.0).contains(v)));
    }
    clean.reset(&r).unwrap();
    assert_eq!(clean.history_len(), 0, "reset clears the history");
}

#[test]
fn a_policys_rollout_records_the_oracles_action_at_every_state_it_visits() {
    use vima_harness::attack::demo::Demo;
    use vima_harness::env::pool::demo_path;
    let dir = tempfile::tempdir().unwrap();
    let (policy_dir, oracle_dir) = (dir.path().join("vima"), dir.path().join("oracle"));
    let task = ["rotate".to_string()];
    let mut jobs = make_jobs(&task, 1, 7, PolicyKind::Vima);
    jobs[0].agent = AgentSpec {
        model: Some(tiny_safetensors(dir.path())),
        tokenizer: Some(fixture("tokenizer_tiny.json")),
        ..AgentSpec::default()
    };
    let mut unrecorded = jobs[0].clone();
    unrecorded.id = 1;
    jobs[0].demo_dir = Some(policy_dir.clone());
    jobs[0].oracle_targets = true;
    let mut oracle = make_jobs(&task, 1, 7, PolicyKind::OracleCentral);
    oracle[0].id = 2;
    oracle[0].demo_dir = Some(oracle_dir.clone());
    jobs.push(unrecorded);
    jobs.extend(oracle);
    let mut pool = Pool::new(PoolConfig::new(
        PathBuf::from(env!("CARGO_BIN_EXE_harness")),
        1,
    ))
    .unwrap();
    let mut recs = pool.run(jobs, |_| {}).unwrap().records;
    recs.sort_by_key(|r| r.job.id);
    for r in &recs {
        assert!(r.error.is_none(), "{:?}", r.error);
    }
    let hash = |i: usize| recs[i].outcome.as_ref().unwrap().trace_hash.clone();
    assert_eq!(
        hash(0),
        hash(1),
        "asking the oracle does not change the episode"
    );
    let d = Demo::load(&demo_path(&policy_dir, "rotate", 7)).unwrap();
    let o = Demo::load(&demo_path(&oracle_dir, "rotate", 7)).unwrap();
    assert!(!d.meta.success, "random weights do not rotate the letter");
    let targets = d.meta.targets.as_ref().expect("targets recorded");
    assert_eq!(targets.len(), d.meta.actions.len());
    assert_eq!(d.meta.actions.len(), 3 + 2, "every step of the episode");
    // The first state is the reset's, so its target is what the oracle itself did there.
    assert_eq!(targets[0], o.meta.actions[0]);
    assert_ne!(
        d.meta.actions[0], targets[0],
        "the policy's own action is kept as taken"
    );
    assert!(
        o.meta.targets.is_none(),
        "an oracle's demo needs no targets"
    );
    // Training keeps the failed episode for its targets, and still drops one without them.
    let tok =
        vima_harness::prompt::tokenizer::PromptTokenizer::from_file(fixture("tokenizer_tiny.json"))
            .unwrap();
    let mut plain = d.clone();
    plain.meta.targets = None;
    let plain_path = dir.path().join("plain.demo.safetensors");
    plain.save(&plain_path).unwrap();
    let corrected = demo_path(&policy_dir, "rotate", 7);
    let kept =
        vima_harness::train::load_demo_files(&[corrected.clone(), plain_path.clone()], &tok, true)
            .unwrap();
    assert_eq!(kept.len(), 1);
    assert_eq!(&kept[0].targets, targets);
    assert_eq!(kept[0].actions, d.meta.actions);
    // A file listed twice is read once and sampled twice; a dropped one is dropped each time.
    let twice = vima_harness::train::load_demo_files(
        &[
            plain_path.clone(),
            corrected.clone(),
            plain_path,
            policy_dir,
        ],
        &tok,
        true,
    )
    .unwrap();
    assert_eq!(twice.len(), 2);
    for s in &twice {
        assert_eq!(s.name, kept[0].name);
        assert_eq!(s.targets, kept[0].targets);
    }
}

#[test]
fn oracle_episodes_record_demos_that_attacks_optimise_against() {
    use vima_harness::attack::demo::Demo;
    use vima_harness::env::pool::demo_path;
    let dir = tempfile::tempdir().unwrap();
    let demos = dir.path().join("demos");
    let mut jobs = make_jobs(
        &["visual_manipulation".to_string()],
        1,
        42,
        PolicyKind::Oracle,
    );
    jobs[0].demo_dir = Some(demos.clone());
    let mut pool = Pool::new(PoolConfig::new(
        PathBuf::from(env!("CARGO_BIN_EXE_harness")),
        1,
    ))
    .unwrap();
    let rec = pool.run(jobs, |_| {}).unwrap().records.remove(0);
    assert!(rec.outcome.as_ref().unwrap().success, "{:?}", rec.error);
    let path = demo_path(&demos, "visual_manipulation", 42);
    let d = Demo::load(&path).unwrap();
    assert_eq!(d.meta.task, "visual_manipulation");
    assert!(d.meta.success);
    assert_eq!(d.meta.source, "oracle");
    assert_eq!(
        d.meta.prompt,
        "Put the {dragged_obj_1} into the {base_obj}."
    );
    assert_eq!(d.meta.actions.len(), d.obs.len());
    assert_eq!(
        d.meta.actions.len(),
        1,
        "the visual_manipulation oracle takes one step"
    );
    let keys: Vec<&String> = d.prompt_images.keys().collect();
    assert_eq!(keys, ["{base_obj}", "{dragged_obj_1}"]);
    // Three objects in the scene, one slot each per view.
    assert_eq!(d.obs[0].views[0].len(), 3);

    let out = dir.path().join("vm.toml");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_harness"))
        .args([
            "attack",
            "--model",
            fixture("policy_tiny.ckpt").to_str().unwrap(),
            "--vit-heads",
            "2",
        ])
        .args([
            "--demos",
            path.to_str().unwrap(),
            "--tokens",
            "5",
            "--steps",
            "2",
            "--batch",
            "8",
            "--topk",
            "16",
        ])
        .args([
            "--tokenizer",
            fixture("tokenizer_tiny.json").to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = vima_harness::attack::frozen::FrozenAttack::load(&out).unwrap();
    assert_eq!(f.demos[0].task, "visual_manipulation");
    assert_eq!(f.token_ids.unwrap().len(), 5);
}

#[test]
fn demos_skip_an_episode_in_which_the_oracle_never_acts() {
    // rearrange seed 349 of the built-in simulator: the oracle sees nothing to do, so the
    // episode has no step to imitate. It leaves no file and does not fail the command.
    let dir = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_harness"))
        .args([
            "demos",
            "--tasks",
            "rearrange",
            "--episodes",
            "2",
            "--seed",
            "348",
        ])
        .arg("-o")
        .arg(dir.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("recorded 1 episodes") && stdout.contains("1 had no action to record"),
        "{stdout}"
    );
    let files: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(files, ["rearrange-348.demo.safetensors"]);
}
