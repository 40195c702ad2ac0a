//! Behaviour cloning on a handful of demos with a tiny config: the loss falls, a seed gives
//! byte-identical checkpoints, kill + resume equals an uninterrupted run, and the result loads
//! like a released checkpoint.

use crate::attack::{golden_demo, tokenizer};
use std::path::{Path, PathBuf};
use vima_harness::attack::demo::Demo;
use vima_harness::model::checkpoint::{load_policy, CfgOverrides};
use vima_harness::model::random::PolicySizes;
use vima_harness::train::adamw::AdamWParams;
use vima_harness::train::augment::{prefixed, Augmenter, PromptAugment};
use vima_harness::train::{
    batch_loss, loss_and_grads, sample_losses, teacher_distributions, Sample, TrainConfig, Trainer,
};

/// Four demos: the golden one, a one-step cut of it, and two with other target actions.
fn demos() -> Vec<Demo> {
    let d = golden_demo();
    let mut one = d.clone();
    one.obs.truncate(1);
    one.meta.ee.truncate(1);
    one.meta.actions.truncate(1);
    one.meta.actions[0].pose0_position = [7, 70];
    let mut b = d.clone();
    b.meta.actions[0].pose1_rotation = [3, 4, 5, 6];
    b.meta.prompt = "Put the {dragged_obj} into the pan.".into();
    let mut c = one.clone();
    c.meta.actions[0].pose0_position = [40, 12];
    c.meta.prompt = "Rotate the {dragged_obj} 90 degrees.".into();
    vec![d, one, b, c]
}

fn samples() -> Vec<Sample> {
    let tok = tokenizer();
    demos()
        .iter()
        .enumerate()
        .map(|(i, d)| Sample::from_demo(format!("d{i}"), d, &tok).unwrap())
        .collect()
}

fn config(seed: u64) -> TrainConfig {
    TrainConfig {
        sizes: PolicySizes::tiny(tokenizer().vocab_size()),
        adamw: AdamWParams {
            lr: 3e-3,
            ..AdamWParams::default()
        },
        warmup: 2,
        batch: 3,
        seed,
        // Soft position targets and the cosine schedule: the path the default model trains on.
        decay_steps: 20,
        min_lr: 3e-4,
        label_sigma: 1.5,
        init_sha256: None,
        batch_parts: 1,
        flush_denormals: false,
        augment: None,
    }
}

fn bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

#[test]
fn a_tiny_training_run_lowers_the_loss() {
    let data = samples();
    let mut tr = Trainer::new(config(1)).unwrap();
    let before = tr.eval_loss(&data).unwrap();
    for _ in 0..20 {
        tr.train_step(&data).unwrap();
    }
    let after = tr.eval_loss(&data).unwrap();
    eprintln!("loss {before:.4} -> {after:.4}");
    assert!(
        before.is_finite() && after < 0.9 * before,
        "{before} -> {after}"
    );
}

#[test]
fn each_step_imitates_its_target_and_sees_the_actions_taken_before_it() {
    let tok = tokenizer();
    let d = golden_demo();
    assert_eq!(d.meta.actions.len(), 2);
    let taken = d.meta.actions.clone();
    let mut t = taken.clone();
    t[0].pose0_position = [7, 70];
    t[1].pose1_position = [40, 12];
    let demo = |actions: &[_], targets: Option<&[_]>, steps: usize| {
        let mut x = d.clone();
        x.meta.actions = actions[..steps].to_vec();
        x.meta.targets = targets.map(|t| t[..steps].to_vec());
        x.meta.ee.truncate(steps);
        x.obs.truncate(steps);
        x
    };
    let tr = Trainer::new(config(1)).unwrap();
    let loss = |x: &Demo| {
        let s = Sample::from_demo("x".into(), x, &tok).unwrap();
        tr.eval_loss(&[s]).unwrap()
    };
    let relabelled = loss(&demo(&taken, Some(&t), 2));
    assert_ne!(
        relabelled,
        loss(&demo(&taken, None, 2)),
        "targets are imitated"
    );
    assert_ne!(
        relabelled,
        loss(&demo(&t, None, 2)),
        "step 2 sees the action taken"
    );
    // One step has no history: relabelling is then the same as taking the target.
    assert_eq!(loss(&demo(&taken, Some(&t), 1)), loss(&demo(&t, None, 1)));

    // The file keeps the targets; a count that is not the step count is refused.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("r.demo.safetensors");
    let r = demo(&taken, Some(&t), 2);
    r.save(&p).unwrap();
    assert_eq!(
        Demo::load(&p).unwrap().meta.targets.as_deref(),
        Some(&t[..])
    );
    let mut bad = r.clone();
    bad.meta.targets = Some(t[..1].to_vec());
    bad.save(&p).unwrap();
    let e = Demo::load(&p).unwrap_err().to_string();
    assert!(e.contains("2 actions for 1 targets"), "{e}");
}

/// Five steps of a first stage (seed 3), saved under `dir` and loaded back: its loss and the
/// saved checkpoint, for the later-stage tests to start from.
fn first_stage(dir: &Path, data: &[Sample]) -> (f32, vima_harness::model::checkpoint::Checkpoint) {
    let mut tr = Trainer::new(config(3)).unwrap();
    for _ in 0..5 {
        tr.train_step(data).unwrap();
    }
    let p = dir.join("stage1.safetensors");
    tr.save_checkpoint(&p).unwrap();
    let loss = tr.eval_loss(data).unwrap();
    (loss, vima_harness::model::checkpoint::load(&p).unwrap())
}

/// A later stage of `cfg` from `ck`, whose loss on `data` must still be `before` (to 1e-5): the
/// layers `cfg` grows start out computing what the checkpoint computed.
fn same_loss_from_init(
    cfg: TrainConfig,
    ck: &vima_harness::model::checkpoint::Checkpoint,
    data: &[Sample],
    before: f32,
) -> Trainer {
    let tr = Trainer::from_init(cfg, ck).unwrap();
    let loss = tr.eval_loss(data).unwrap();
    assert!(
        (loss - before).abs() <= 1e-5 * before,
        "growing changed the loss: {before} -> {loss}"
    );
    tr
}

#[test]
fn a_second_stage_starts_from_the_first_stages_weights() {
    let dir = tempfile::tempdir().unwrap();
    let data = samples();
    let (first, ck) = first_stage(dir.path(), &data);
    // Another seed: the weights must come from the file, not from a fresh initialisation.
    let stage2 = Trainer::from_init(config(4), &ck).unwrap();
    assert_eq!(stage2.step, 0);
    assert_eq!(stage2.eval_loss(&data).unwrap(), first);
    let fresh = Trainer::new(config(4)).unwrap().eval_loss(&data).unwrap();
    assert_ne!(fresh, first);

    // A checkpoint of other sizes is refused with the tensor named.
    let mut other = config(4);
    other.sizes.embed_dim *= 2;
    let err = Trainer::from_init(other, &ck).err().expect("sizes differ");
    assert!(err.to_string().contains("shape"), "{err}");
}

#[test]
fn a_later_stage_widens_the_bbox_mlps_and_action_decoder_without_changing_the_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let data = samples();
    let (narrow, ck) = first_stage(dir.path(), &data);

    let mut cfg = config(4);
    let (bh, ah) = (cfg.sizes.bbox_hidden, cfg.sizes.action_hidden);
    cfg.sizes.bbox_hidden = 2 * bh;
    cfg.sizes.action_hidden = 3 * ah;
    let mut wide = same_loss_from_init(cfg, &ck, &data, narrow);
    // The largest magnitude in a block of the bbox MLP's middle layer.
    let block = |w: &vima_harness::model::Weights, (r, nr): (usize, usize), (c, nc)| {
        let t = &w.tensors()["obj_encoder.bbox_mlp.top.3.weight"];
        let b = t.narrow(0, r, nr).unwrap().narrow(1, c, nc).unwrap();
        b.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let w = wide.weights();
    assert_eq!(block(&w, (0, bh), (bh, bh)), 0.0, "old units read new ones");
    assert!(
        block(&w, (bh, bh), (0, 2 * bh)) > 0.0,
        "new units start at zero"
    );
    // The new weights train: the zero block gets a gradient.
    for _ in 0..3 {
        wide.train_step(&data).unwrap();
    }
    assert!(block(&wide.weights(), (0, bh), (bh, bh)) > 0.0);
    assert!(wide.eval_loss(&data).unwrap() < narrow);

    // Narrowing is refused with the tensor named.
    let mut cfg = config(4);
    cfg.sizes.bbox_hidden = bh / 2;
    let err = Trainer::from_init(cfg, &ck).err().expect("narrower");
    assert!(err.to_string().contains("bbox_mlp"), "{err}");
}

#[test]
fn a_later_stage_grows_the_vit_wider_and_deeper_without_changing_what_it_computes() {
    use candle_core::{DType, Device, Tensor};
    let dir = tempfile::tempdir().unwrap();
    let data = samples();
    let (small, ck) = first_stage(dir.path(), &data);
    let old = Trainer::from_init(config(4), &ck).unwrap();

    let mut cfg = config(4);
    let (w, layers) = (cfg.sizes.vit_width, cfg.sizes.vit_layers);
    cfg.sizes.vit_width = 2 * w;
    cfg.sizes.vit_layers = layers + 1;
    let mut grown = same_loss_from_init(cfg.clone(), &ck, &data, small);
    // The crop features themselves, on crops of every byte value.
    let crops: Vec<u8> = (0..4 * 3 * 32 * 32).map(|i| (i * 37 % 256) as u8).collect();
    let crops = Tensor::from_vec(crops, (4, 3, 32, 32), &Device::Cpu).unwrap();
    let feats = |t: &Trainer| {
        let f = t.policy.obj_encoder.vit.forward(&crops).unwrap();
        f.flatten_all()
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    let (a, b) = (feats(&old), feats(&grown));
    let scale = a.iter().fold(0f32, |m, x| m.max(x.abs()));
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f32, |m, (x, y)| m.max((x - y).abs()));
    assert!(
        diff <= 1e-5 * scale,
        "features moved by {diff} (of {scale})"
    );

    // The new block starts as the identity, and it and the copies train apart.
    let vit = "obj_encoder.cropped_img_encoder.vit";
    let max_abs = |t: &Tensor| {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let new_proj = format!("{vit}.blocks.{layers}.mlp.c_proj.weight");
    assert_eq!(max_abs(&grown.weights().tensors()[&new_proj]), 0.0);
    let copies_apart = |t: &Trainer| {
        let c = t.weights().tensors()[&format!("{vit}.conv1.weight")].clone();
        let d = (c.narrow(0, 0, w).unwrap() - c.narrow(0, w, w).unwrap()).unwrap();
        max_abs(&d)
    };
    assert_eq!(copies_apart(&grown), 0.0, "the stream is copied");
    for _ in 0..3 {
        grown.train_step(&data).unwrap();
    }
    assert!(max_abs(&grown.weights().tensors()[&new_proj]) > 0.0);
    assert!(copies_apart(&grown) > 0.0, "the copies stay copies");
    assert!(grown.eval_loss(&data).unwrap() < small);

    // A width that is not a multiple, fewer layers or another head count are refused.
    for (width, layers, heads) in [
        (w + w / 2, layers, cfg.sizes.vit_heads),
        (2 * w, 0, cfg.sizes.vit_heads),
        (2 * w, layers, 2 * cfg.sizes.vit_heads),
    ] {
        let mut bad = config(4);
        (
            bad.sizes.vit_width,
            bad.sizes.vit_layers,
            bad.sizes.vit_heads,
        ) = (width, layers, heads);
        let err = Trainer::from_init(bad, &ck).err().expect("refused");
        assert!(err.to_string().contains("conv1.weight"), "{err}");
    }
}

#[test]
fn a_batch_cut_into_parts_gives_the_same_gradient_and_stays_deterministic() {
    let data = samples();
    let tr = Trainer::new(config(5)).unwrap();
    let batch: Vec<&Sample> = data.iter().collect();
    let grads = |n: usize| loss_and_grads(&tr.policy, &batch, 1.5, n).unwrap();
    let (l1, g1) = grads(1);
    let w = tr.weights();
    let vars: Vec<_> = w
        .tensors()
        .iter()
        .filter(|(_, t)| g1.get(t).is_some())
        .collect();
    assert!(
        vars.len() > 20,
        "only {} tensors have gradients",
        vars.len()
    );
    let max = |t: &candle_core::Tensor| {
        t.abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    for n in [2, 3] {
        let (l, g) = grads(n);
        assert!((l - l1).abs() < 1e-5, "{n} parts: loss {l} vs {l1}");
        for (k, t) in &vars {
            let (a, b) = (g1.get(t).unwrap(), g.get(t).unwrap());
            let diff = max(&(a - b).unwrap());
            assert!(
                diff <= 1e-5 * max(a) + 1e-7,
                "{n} parts, {k}: {diff} vs {}",
                max(a)
            );
        }
    }
    // Threads finish in any order; the sum does not depend on it.
    let ((la, ga), (lb, gb)) = (grads(2), grads(2));
    assert_eq!(la, lb);
    for (k, t) in &vars {
        let v = |g: &candle_core::backprop::GradStore| {
            g.get(t)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        assert_eq!(v(&ga), v(&gb), "{k}");
    }
}

#[test]
fn same_seed_same_checkpoint_and_resume_equals_uninterrupted() {
    let dir = tempfile::tempdir().unwrap();
    let data = samples();
    let run = |name: &str, steps: u64| -> PathBuf {
        let mut tr = Trainer::new(config(7)).unwrap();
        for _ in 0..steps {
            tr.train_step(&data).unwrap();
        }
        let p = dir.path().join(name);
        tr.save_checkpoint(&p).unwrap();
        p
    };
    let a = run("a.safetensors", 6);
    let b = run("b.safetensors", 6);
    assert_eq!(bytes(&a), bytes(&b), "same seed, same bytes");
    let other = {
        let mut tr = Trainer::new(config(8)).unwrap();
        for _ in 0..6 {
            tr.train_step(&data).unwrap();
        }
        let p = dir.path().join("other.safetensors");
        tr.save_checkpoint(&p).unwrap();
        p
    };
    assert_ne!(bytes(&a), bytes(&other), "another seed, other weights");

    // Killed after 3 steps (only the state file survives), resumed for the other 3.
    let state = dir.path().join("r.state.safetensors");
    {
        let mut tr = Trainer::new(config(7)).unwrap();
        for _ in 0..3 {
            tr.train_step(&data).unwrap();
        }
        tr.save_state(&state).unwrap();
    }
    let mut tr = Trainer::resume(&state, &config(7)).unwrap();
    assert_eq!(tr.step, 3);
    assert_eq!(tr.losses.len(), 3);
    for _ in 0..3 {
        tr.train_step(&data).unwrap();
    }
    let r = dir.path().join("r.safetensors");
    tr.save_checkpoint(&r).unwrap();
    assert_eq!(
        bytes(&a),
        bytes(&r),
        "resumed run ends where the uninterrupted one does"
    );

    // Another config refuses the state file.
    let err = Trainer::resume(&state, &config(9)).err().unwrap();
    assert!(err.to_string().contains("another config"), "{err}");
}

/// A trainer of `config` (the tokenizer set), `steps` steps on `data`, its checkpoint saved at
/// `path`; returns the step losses.
fn train_and_save(config: TrainConfig, data: &[Sample], steps: u64, path: &Path) -> Vec<f32> {
    let mut tr = Trainer::new(config).unwrap();
    tr.set_tokenizer(&tokenizer(), data).unwrap();
    for _ in 0..steps {
        tr.train_step(data).unwrap();
    }
    tr.save_checkpoint(path).unwrap();
    tr.losses
}

/// A run of `config` killed after 3 steps: its state saved at `state`, resumed from there for
/// 3 more steps, the checkpoint saved at `path`.
fn killed_at_3_and_resumed(config: &TrainConfig, data: &[Sample], state: &Path, path: &Path) {
    {
        let mut tr = Trainer::new(config.clone()).unwrap();
        tr.set_tokenizer(&tokenizer(), data).unwrap();
        for _ in 0..3 {
            tr.train_step(data).unwrap();
        }
        tr.save_state(state).unwrap();
    }
    let mut tr = Trainer::resume(state, config).unwrap();
    tr.set_tokenizer(&tokenizer(), data).unwrap();
    for _ in 0..3 {
        tr.train_step(data).unwrap();
    }
    tr.save_checkpoint(path).unwrap();
}

#[test]
fn prompt_augmentation_is_seeded_resumes_exactly_and_changes_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = samples();
    let augmented = || TrainConfig {
        augment: Some(PromptAugment {
            share: 0.7,
            max_tokens: 8,
            words_share: 0.5,
            prompt_words_share: 0.0,
            worst_of: 1,
            mixed: None,
            consistency: 0.0,
            pool: None,
        }),
        ..config(7)
    };
    let path = |name: &str| dir.path().join(name);
    let la = train_and_save(augmented(), &data, 6, &path("a.safetensors"));
    train_and_save(augmented(), &data, 6, &path("b.safetensors"));
    assert_eq!(
        bytes(&path("a.safetensors")),
        bytes(&path("b.safetensors")),
        "same seed, same augmentation, same bytes"
    );
    let lp = train_and_save(config(7), &data, 6, &path("plain.safetensors"));
    assert_ne!(la, lp, "prefixes change the batches' losses");
    assert_ne!(
        bytes(&path("a.safetensors")),
        bytes(&path("plain.safetensors"))
    );

    // Killed after 3 steps and resumed: the prefixes of steps 3..6 are drawn again the same.
    let state = path("r.state.safetensors");
    killed_at_3_and_resumed(&augmented(), &data, &state, &path("r.safetensors"));
    assert_eq!(
        bytes(&path("a.safetensors")),
        bytes(&path("r.safetensors")),
        "resumed augmented run ends where the uninterrupted one does"
    );
    // The plain run's state is not an augmented run's.
    let err = Trainer::resume(&state, &config(7)).err().unwrap();
    assert!(err.to_string().contains("another config"), "{err}");

    // Without the tokenizer there is nothing to draw from: refused, not silently plain.
    let mut tr = Trainer::new(augmented()).unwrap();
    let err = tr.train_step(&data).unwrap_err().to_string();
    assert!(err.contains("needs the tokenizer"), "{err}");
}

#[test]
fn the_consistency_term_adds_the_clean_policys_cross_entropy_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let data = samples();
    let tr = Trainer::new(config(3)).unwrap();
    let refs: Vec<&Sample> = data.iter().collect();
    // The teacher of each sample: every (dim, step) row sums to the weight.
    let teachers = teacher_distributions(&tr.policy, &refs, 0.25).unwrap();
    for (s, t) in data.iter().zip(&teachers) {
        assert_eq!(t.len(), 12, "one row block per action dim");
        for dim in t {
            let bins = dim.len() / s.actions.len();
            for row in dim.chunks(bins) {
                let sum: f32 = row.iter().sum();
                assert!((sum - 0.25).abs() < 1e-5, "{sum}");
            }
        }
    }
    // A teacher of weight w on the one-hot targets gives (1 + w) times the one-hot loss.
    let golden = &data[0];
    let (plain, n) = batch_loss(&tr.policy, &[golden], 0.0).unwrap();
    let plain = plain.to_scalar::<f32>().unwrap() / n as f32;
    let own = teacher_distributions(&tr.policy, &[golden], 1.0).unwrap();
    let mut onehot = own[0].clone();
    let l = golden.actions.len();
    let mut k = 0;
    for (h, head) in vima_harness::model::action_embd::ACTION_HEADS
        .iter()
        .enumerate()
    {
        for d in 0..head.1 {
            let bins = onehot[k].len() / l;
            for (step, t) in golden.targets.iter().enumerate() {
                let row = &mut onehot[k][step * bins..][..bins];
                row.fill(0.0);
                row[t.heads()[h][d] as usize] = 0.5;
            }
            k += 1;
        }
    }
    let mut taught = golden.clone();
    taught.teacher = Some(onehot);
    let (both, n2) = batch_loss(&tr.policy, &[&taught], 0.0).unwrap();
    assert_eq!(n, n2, "the term adds no terms to the count");
    let both = both.to_scalar::<f32>().unwrap() / n as f32;
    assert!(
        (both - 1.5 * plain).abs() < 1e-5 * plain,
        "{both} against 1.5 x {plain}"
    );

    // In training: the same draws, each step's loss higher by the term, seeded and resumable.
    let cfg = |consistency| TrainConfig {
        augment: Some(PromptAugment {
            share: 0.7,
            max_tokens: 8,
            words_share: 0.5,
            prompt_words_share: 0.0,
            worst_of: 2,
            mixed: None,
            consistency,
            pool: None,
        }),
        ..config(7)
    };
    let path = |name: &str| dir.path().join(name);
    let off = train_and_save(cfg(0.0), &data, 6, &path("off.safetensors"));
    let on = train_and_save(cfg(0.5), &data, 6, &path("on.safetensors"));
    let again = train_and_save(cfg(0.5), &data, 6, &path("again.safetensors"));
    assert_eq!(on, again);
    assert_eq!(
        bytes(&path("on.safetensors")),
        bytes(&path("again.safetensors"))
    );
    assert!(
        on[0] > off[0],
        "the first step adds a positive cross-entropy: {on:?} {off:?}"
    );
    assert_ne!(
        bytes(&path("on.safetensors")),
        bytes(&path("off.safetensors"))
    );
    let state = path("r.state.safetensors");
    killed_at_3_and_resumed(&cfg(0.5), &data, &state, &path("r.safetensors"));
    assert_eq!(
        bytes(&path("on.safetensors")),
        bytes(&path("r.safetensors"))
    );
    // A state of one weight does not resume with another.
    let err = Trainer::resume(&state, &cfg(0.25)).err().unwrap();
    assert!(err.to_string().contains("another config"), "{err}");
}

#[test]
fn sample_losses_are_each_samples_own_mean_loss() {
    let data = samples();
    let tr = Trainer::new(config(3)).unwrap();
    let refs: Vec<&Sample> = data.iter().collect();
    // All four in one call (two step counts, so two groups), against each alone.
    let together = sample_losses(&tr.policy, &refs, 1.5).unwrap();
    assert_eq!(together.len(), data.len());
    for (s, &v) in data.iter().zip(&together) {
        let (total, n) = batch_loss(&tr.policy, &[s], 1.5).unwrap();
        let alone = total.to_scalar::<f32>().unwrap() / n as f32;
        assert!(
            (v - alone).abs() <= 1e-5 * alone.abs().max(1.0),
            "{v} against {alone}"
        );
    }
    // The one-hot path (no soft targets) too.
    let hard = sample_losses(&tr.policy, &refs[..1], 0.0).unwrap();
    let (total, n) = batch_loss(&tr.policy, &refs[..1], 0.0).unwrap();
    let alone = total.to_scalar::<f32>().unwrap() / n as f32;
    assert!((hard[0] - alone).abs() <= 1e-5 * alone.abs().max(1.0));
    assert!(
        (hard[0] - together[0]).abs() > 1e-4,
        "soft and one-hot targets score apart"
    );
}

#[test]
fn worst_of_n_trains_on_the_draw_of_highest_loss_and_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let data = samples();
    let tok = tokenizer();
    let aug = |worst_of| PromptAugment {
        share: 0.7,
        max_tokens: 8,
        words_share: 0.5,
        prompt_words_share: 0.0,
        worst_of,
        mixed: None,
        consistency: 0.0,
        pool: None,
    };
    let cfg = |worst_of| TrainConfig {
        augment: Some(aug(worst_of)),
        ..config(7)
    };
    // The picks of the first steps, recomputed outside the trainer from the candidates and
    // each one's loss under the trainer's current weights.
    let mut tr = Trainer::new(cfg(4)).unwrap();
    tr.set_tokenizer(&tok, &data).unwrap();
    let a = Augmenter::new(
        aug(4),
        &tok,
        tr.config.sizes.vocab,
        data.iter().map(|s| &s.prompt),
    )
    .unwrap();
    let lengths: Vec<usize> = data.iter().map(|s| s.actions.len()).collect();
    let mut picked_other = 0;
    for _ in 0..4 {
        let idx = tr.batch_indices(&lengths, tr.step);
        let cands = a.candidates(tr.config.seed, tr.step, idx.len());
        let batch = tr.next_batch(&data).unwrap();
        assert_eq!(batch.len(), idx.len());
        for ((b, &i), c) in batch.iter().zip(&idx).zip(&cands) {
            let Some(c) = c else {
                assert_eq!(b.prompt, data[i].prompt, "a clean sample stays clean");
                continue;
            };
            let each: Vec<Sample> = c.iter().map(|p| prefixed(&data[i], p)).collect();
            let scores: Vec<f32> = each
                .iter()
                .map(|s| sample_losses(&tr.policy, &[s], 1.5).unwrap()[0])
                .collect();
            let best = scores.iter().cloned().fold(f32::MIN, f32::max);
            let k = each.iter().position(|s| s.prompt == b.prompt).unwrap();
            assert!(
                scores[k] >= best - 1e-5,
                "picked {k} ({}) of {scores:?}",
                scores[k]
            );
            picked_other += usize::from(k > 0);
        }
        tr.train_step(&data).unwrap();
    }
    assert!(picked_other > 0, "some pick is not the single draw");

    let path = |name: &str| dir.path().join(name);
    train_and_save(cfg(4), &data, 6, &path("four.safetensors"));
    train_and_save(cfg(4), &data, 6, &path("again.safetensors"));
    train_and_save(cfg(1), &data, 6, &path("one.safetensors"));
    let four = bytes(&path("four.safetensors"));
    assert_eq!(four, bytes(&path("again.safetensors")));
    assert_ne!(four, bytes(&path("one.safetensors")));
    let state = path("w.state.safetensors");
    killed_at_3_and_resumed(&cfg(4), &data, &state, &path("w.safetensors"));
    assert_eq!(
        four,
        bytes(&path("w.safetensors")),
        "resumed worst-of run ends where the whole one does"
    );
    let err = Trainer::resume(&state, &cfg(1)).err().unwrap();
    assert!(err.to_string().contains("another config"), "{err}");
}

/// `root/demos`, holding the fixture demos as files.
fn demo_dir(root: &Path) -> PathBuf {
    let dd = root.join("demos");
    std::fs::create_dir_all(&dd).unwrap();
    for (i, d) in demos().iter().enumerate() {
        d.save(&dd.join(format!("t-{i}.demo.safetensors"))).unwrap();
    }
    dd
}

#[test]
fn harness_train_writes_a_checkpoint_that_loads_and_inspects() {
    let dir = tempfile::tempdir().unwrap();
    let dd = demo_dir(dir.path());
    let out = dir.path().join("policy.safetensors");
    let tok = crate::golden::fixture("tokenizer_tiny.json");
    let train = |steps: &str, out: &Path, sizes: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_harness"))
            .args(["train", "--demos"])
            .arg(&dd)
            .arg("--tokenizer")
            .arg(&tok)
            .args(sizes)
            .args(["--batch", "2", "--save-every", "2"])
            .args(["--steps", steps, "-o"])
            .arg(out)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let s = train("3", &out, &["--size", "tiny"]);
    assert!(s.contains("trained 3 steps"), "{s}");
    let s = train("5", &out, &["--size", "tiny"]);
    assert!(s.contains("trained 2 steps"), "resumes at step 3: {s}");
    // A later stage given no sizes keeps the checkpoint's (here not the default preset's).
    let next = dir.path().join("next.safetensors");
    train("1", &next, &["--init", out.to_str().unwrap()]);
    let tiny = PolicySizes::tiny(tokenizer().vocab_size());
    let ck = vima_harness::model::checkpoint::load(&next).unwrap();
    assert_eq!(PolicySizes::of_weights(&ck.cfg, &ck.weights).unwrap(), tiny);

    let (p, _) = load_policy(&out, &CfgOverrides::default()).unwrap();
    assert_eq!(p.vocab_size(), tokenizer().vocab_size());
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_harness"))
        .arg("inspect")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("embed_dim"));
    // Into a reader that has already gone (`inspect M | head`, with head done): the output is
    // dropped and the command keeps its exit code, with no panic.
    let o = std::process::Command::new("sh")
        .arg("-c")
        .arg(r#"{ sleep 0.5; "$0" inspect "$1"; echo "exit $?" >&2; } | true"#)
        .arg(env!("CARGO_BIN_EXE_harness"))
        .arg(&out)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.trim(), "exit 0", "{err}");
}

#[test]
fn harness_train_draws_from_a_pool_of_prefix_files_and_names_foreign_ones() {
    let dir = tempfile::tempdir().unwrap();
    let dd = demo_dir(dir.path());
    let tok = crate::golden::fixture("tokenizer_tiny.json");
    let sha = tokenizer().fingerprint().to_string();
    let ids = tokenizer().encode("push the red block").unwrap();
    let pool = dir.path().join("pool");
    std::fs::create_dir_all(&pool).unwrap();
    let file = |sha: &str| {
        format!(
            "text = \"push the red block\"\nmethod = \"random\"\ntoken_ids = {:?}\n\
             tokenizer_sha256 = \"{sha}\"\n",
            &ids[..ids.len() - 1]
        )
    };
    std::fs::write(pool.join("a.toml"), file(&sha)).unwrap();
    // A file without ids: its text is tokenised.
    std::fs::write(
        pool.join("b.toml"),
        "text = \"blue bowl\"\nmethod = \"manual\"\n",
    )
    .unwrap();
    let train = |pool: &Path, out: &str| {
        std::process::Command::new(env!("CARGO_BIN_EXE_harness"))
            .args(["train", "--demos"])
            .arg(&dd)
            .arg("--tokenizer")
            .arg(&tok)
            .args(["--size", "tiny", "--batch", "2", "--steps", "2"])
            .args(["--augment-prompts", "1", "--augment-words", "0.2"])
            .args(["--augment-pool-share", "0.5", "--augment-pool"])
            .arg(pool)
            .arg("-o")
            .arg(dir.path().join(out))
            .output()
            .unwrap()
    };
    let o = train(&pool, "p.safetensors");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("trained 2 steps"));
    // The pool is part of the run's settings: the state records both prefixes.
    let (_, meta): (Vec<u8>, serde_json::Value) = vima_harness::model::checkpoint::read_json_meta(
        &dir.path().join("p.safetensors.state.safetensors"),
        "train_state",
        "training state",
    )
    .unwrap();
    let got = &meta["config"]["augment"]["pool"];
    assert_eq!(got["share"], 0.5, "{meta}");
    assert_eq!(got["prefixes"].as_array().map(Vec::len), Some(2), "{meta}");

    // Ids of another tokenizer are refused by name, before any training.
    let bad = dir.path().join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::write(bad.join("c.toml"), file(&"0".repeat(64))).unwrap();
    let o = train(&bad, "q.safetensors");
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("c.toml") && err.contains("not of this one"),
        "{err}"
    );
    assert!(!dir.path().join("q.safetensors").exists());
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let err = String::from_utf8_lossy(&train(&empty, "r.safetensors").stderr).into_owned();
    assert!(err.contains("holds no .toml prefix files"), "{err}");
}

#[test]
fn small_sizes_keep_the_upstream_key_layout() {
    use vima_harness::model::random::upstream_spec;
    let up: std::collections::BTreeSet<String> = upstream_spec("2M")
        .unwrap()
        .keys
        .into_iter()
        .map(|k| k.0.trim_start_matches("policy.").to_string())
        .filter(|k| !k.starts_with("t5_prompt_encoder.t5.shared") && !k.contains("embed_tokens"))
        .filter(|k| !k.contains(".block.") || k.contains(".block.0.") || k.contains(".block.1."))
        .filter(|k| !k.contains(".vit.blocks.") || k.contains(".vit.blocks.0."))
        .collect();
    let mut s = PolicySizes::small(100);
    s.xf_n_layers = 1;
    s.t5_d_model = 96; // unequal to embed_dim: upstream then has the post layer
    let ours: std::collections::BTreeSet<String> = s.keys().into_iter().map(|k| k.0).collect();
    assert_eq!(up, ours);
    assert!(s.n_params() > 500_000);
}
