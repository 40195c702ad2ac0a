//! Checkpoint loading: conversion round trip, upstream key sets, and one error per damage.

use crate::golden::{fixture, golden, tiny_vit_heads};
use candle_core::{DType, Device, Tensor};
use std::collections::BTreeMap;
use vima_harness::cli::forward;
use vima_harness::model::checkpoint::{self, CfgOverrides};
use vima_harness::model::random::{random_weights, upstream_spec};
use vima_harness::model::{ModelError, VimaPolicy, Weights};

fn tiny_overrides() -> CfgOverrides {
    CfgOverrides {
        vit_heads: Some(tiny_vit_heads()),
    }
}

fn bits(t: &Tensor) -> Vec<u32> {
    match t.dtype() {
        DType::F32 => t
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect(),
        _ => t
            .to_dtype(DType::I64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<i64>()
            .unwrap()
            .iter()
            .map(|&x| x as u32)
            .collect(),
    }
}

#[test]
fn ckpt_converts_to_safetensors_with_identical_outputs() {
    let dir = tempfile::tempdir().unwrap();
    let st = dir.path().join("tiny.safetensors");
    let (p_ckpt, ck) =
        checkpoint::load_policy(&fixture("policy_tiny.ckpt"), &tiny_overrides()).unwrap();
    checkpoint::save_safetensors(&st, &ck.cfg, &ck.weights).unwrap();
    // The converted file carries vit_heads itself: no override needed.
    let (p_st, ck2) = checkpoint::load_policy(&st, &CfgOverrides::default()).unwrap();
    assert_eq!(ck2.format, checkpoint::Format::Safetensors);
    assert_eq!(ck2.cfg, ck.cfg);
    let g = golden();
    let a = forward::compute(&p_ckpt, &g, Some(1)).unwrap();
    let b = forward::compute(&p_st, &g, Some(1)).unwrap();
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (k, t) in &a {
        assert_eq!(
            bits(t),
            bits(&b[k]),
            "{k} differs between .ckpt and .safetensors"
        );
    }
}

fn check_upstream(name: &str) {
    let spec = upstream_spec(name).unwrap();
    let w = random_weights(&spec, 7).unwrap();
    let p = VimaPolicy::load(&w, spec.cfg.clone(), &Device::Cpu).unwrap();
    // Upstream's hard-coded sizes, inferred back from the shapes.
    assert_eq!(p.obj_encoder.vit.config.width, 768);
    assert_eq!(p.obj_encoder.vit.config.layers, 4);
    assert_eq!(p.obj_encoder.vit.config.heads, 24);
    assert_eq!(p.obj_encoder.vit.config.output_dim, 768);
    assert_eq!(p.obj_encoder.bbox_hidden(), 768);
    assert_eq!(p.action_decoder.hidden, 512);
    let t5 = &p.t5.config;
    assert_eq!(
        (t5.d_model, t5.num_layers, t5.num_heads, t5.d_kv, t5.d_ff),
        (768, 12, 12, 64, 3072)
    );
    assert_eq!(p.vocab_size(), 32128);
    assert_eq!(
        p.bins(),
        vec![vec![50, 100], vec![50; 4], vec![50, 100], vec![50; 4]]
    );
    let mut by_module: BTreeMap<String, u64> = BTreeMap::new();
    for (k, t) in w.tensors() {
        *by_module
            .entry(k.split('.').next().unwrap().to_string())
            .or_default() += t.elem_count() as u64;
    }
    assert_eq!(
        by_module, spec.numel_by_module,
        "{name}: parameters per module"
    );
}

#[test]
fn loader_accepts_upstream_2m_key_set() {
    check_upstream("2M");
}

#[test]
fn loader_accepts_upstream_200m_key_set() {
    check_upstream("200M");
}

/// One random 2M state dict for all damage tests (tensors are shared, clones are cheap).
fn weights_2m() -> &'static BTreeMap<String, Tensor> {
    static W: std::sync::OnceLock<BTreeMap<String, Tensor>> = std::sync::OnceLock::new();
    W.get_or_init(|| {
        random_weights(&upstream_spec("2M").unwrap(), 1)
            .unwrap()
            .tensors()
            .clone()
    })
}

fn damaged(f: impl FnOnce(&mut BTreeMap<String, Tensor>)) -> ModelError {
    let spec = upstream_spec("2M").unwrap();
    let mut t = weights_2m().clone();
    f(&mut t);
    VimaPolicy::load(&Weights::new(t), spec.cfg, &Device::Cpu).unwrap_err()
}

#[test]
fn each_state_dict_damage_names_the_key() {
    let k = "xattn_gpt.xattns.0.query.weight";
    let e = damaged(|t| {
        t.remove(k);
    });
    assert!(
        matches!(e.inner(), ModelError::MissingKey(m) if m == k),
        "{e}"
    );
    assert!(e.to_string().contains(k));

    let e = damaged(|t| {
        t.insert(
            "xattn_gpt.extra.weight".into(),
            Tensor::zeros(3, DType::F32, &Device::Cpu).unwrap(),
        );
    });
    assert!(
        matches!(&e, ModelError::UnexpectedKeys(v) if v == &["xattn_gpt.extra.weight".to_string()]),
        "{e}"
    );

    let k = "obs_fusion_layer.weight";
    let e = damaged(|t| {
        t.insert(
            k.into(),
            Tensor::zeros((256, 257), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    assert!(
        matches!(e.inner(), ModelError::WrongShape { key, found, .. } if key == k && found == &[256, 257]),
        "{e}"
    );

    // A layer count that disagrees with the cfg.
    let e = damaged(|t| {
        t.retain(|k, _| !k.starts_with("xattn_gpt.h.0.attn.c_attn"));
    });
    assert!(e.to_string().contains("xf_n_layers"), "{e}");
}

#[test]
fn bad_cfg_is_an_error() {
    let spec = upstream_spec("2M").unwrap();
    let w = Weights::new(weights_2m().clone());
    let mut cfg = spec.cfg.clone();
    cfg.sattn_n_heads = 7;
    let e = VimaPolicy::load(&w, cfg, &Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("sattn_n_heads = 7"), "{e}");
}

fn tiny_file(dir: &std::path::Path) -> std::path::PathBuf {
    let st = dir.join("tiny.safetensors");
    let (_, ck) = checkpoint::load_policy(&fixture("policy_tiny.ckpt"), &tiny_overrides()).unwrap();
    checkpoint::save_safetensors(&st, &ck.cfg, &ck.weights).unwrap();
    st
}

#[test]
fn damaged_files_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let st = tiny_file(dir.path());
    let ov = CfgOverrides::default();

    // Truncated safetensors and truncated ckpt.
    let bytes = std::fs::read(&st).unwrap();
    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = checkpoint::load_policy(&cut, &ov).err().unwrap();
    assert!(matches!(e, ModelError::Damaged { .. }), "{e}");
    let ckpt = std::fs::read(fixture("policy_tiny.ckpt")).unwrap();
    let cutc = dir.path().join("cut.ckpt");
    std::fs::write(&cutc, &ckpt[..ckpt.len() / 2]).unwrap();
    let e = checkpoint::load_policy(&cutc, &ov).err().unwrap();
    assert!(matches!(e, ModelError::Damaged { .. }), "{e}");
    assert!(e.to_string().contains("cut.ckpt"), "{e}");

    // Not a checkpoint at all, and an empty file.
    let txt = dir.path().join("notes.ckpt");
    std::fs::write(&txt, "hello, this is text").unwrap();
    let e = checkpoint::load_policy(&txt, &ov).err().unwrap();
    assert!(matches!(e, ModelError::NotACheckpoint { .. }), "{e}");
    let empty = dir.path().join("empty.safetensors");
    std::fs::write(&empty, b"").unwrap();
    let e = checkpoint::load_policy(&empty, &ov).err().unwrap();
    assert!(e.to_string().contains("empty"), "{e}");

    // A missing file.
    let e = checkpoint::load_policy(&dir.path().join("nope.safetensors"), &ov)
        .err()
        .unwrap();
    assert!(matches!(e, ModelError::Io { .. }), "{e}");
}

fn rewrite(
    src: &std::path::Path,
    dst: &std::path::Path,
    f: impl FnOnce(&mut BTreeMap<String, Tensor>),
) {
    let ck = checkpoint::load(src).unwrap();
    let mut t: BTreeMap<String, Tensor> = ck
        .weights
        .tensors()
        .iter()
        .map(|(k, v)| (format!("policy.{k}"), v.clone()))
        .collect();
    f(&mut t);
    let mut meta = std::collections::HashMap::new();
    meta.insert(
        checkpoint::META_CFG.to_string(),
        serde_json::to_string(&ck.cfg).unwrap(),
    );
    checkpoint::write_safetensors(dst, &t, Some(meta)).unwrap();
}

#[test]
fn non_finite_values_and_missing_cfg_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let st = tiny_file(dir.path());
    let nan = dir.path().join("nan.safetensors");
    let k = "xattn_gpt.h.1.ln_2.weight";
    rewrite(&st, &nan, |t| {
        let w = &t[&format!("policy.{k}")];
        let mut v: Vec<f32> = w.to_vec1().unwrap();
        v[3] = f32::NAN;
        v[5] = f32::INFINITY;
        t.insert(format!("policy.{k}"), Tensor::new(v, &Device::Cpu).unwrap());
    });
    let e = checkpoint::load(&nan).err().unwrap();
    assert!(
        matches!(e.inner(), ModelError::NonFinite { key, count: 2 } if key == k),
        "{e}"
    );

    // A plain safetensors file without our cfg metadata.
    let plain = dir.path().join("plain.safetensors");
    let ck = checkpoint::load(&st).unwrap();
    checkpoint::write_safetensors(&plain, ck.weights.tensors(), None).unwrap();
    let e = checkpoint::load(&plain).err().unwrap();
    assert!(e.to_string().contains("vima_cfg"), "{e}");
}

/// A view of raw bytes with any dtype, to write dtypes our writer refuses.
struct Raw(safetensors::Dtype, Vec<usize>, Vec<u8>);
impl safetensors::View for Raw {
    fn dtype(&self) -> safetensors::Dtype {
        self.0
    }
    fn shape(&self) -> &[usize] {
        &self.1
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.2)
    }
    fn data_len(&self) -> usize {
        self.2.len()
    }
}

#[test]
fn unsupported_dtype_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("i16.safetensors");
    let mut meta = std::collections::HashMap::new();
    meta.insert(
        checkpoint::META_CFG.to_string(),
        r#"{"embed_dim":32,"xf_n_layers":2,"sattn_n_heads":4,"xattn_n_heads":2}"#.to_string(),
    );
    let views = vec![(
        "policy.end_effector_encoder.weight".to_string(),
        Raw(safetensors::Dtype::I16, vec![2, 2], vec![0; 8]),
    )];
    safetensors::serialize_to_file(views, Some(meta), &p).unwrap();
    let e = checkpoint::load(&p).err().unwrap();
    assert!(
        matches!(e.inner(), ModelError::UnsupportedDtype { key, .. } if key == "end_effector_encoder.weight"),
        "{e}"
    );
}

#[test]
fn integers_where_floats_belong_and_floats_for_positions_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let st = tiny_file(dir.path());
    let ov = tiny_overrides();
    // A learned weight stored as int64.
    let k = "obs_fusion_layer.weight";
    let ints = dir.path().join("ints.safetensors");
    rewrite(&st, &ints, |t| {
        let w = t[&format!("policy.{k}")].to_dtype(DType::I64).unwrap();
        t.insert(format!("policy.{k}"), w);
    });
    let e = checkpoint::load_policy(&ints, &ov).err().unwrap();
    assert!(
        matches!(e.inner(), ModelError::UnsupportedDtype { key, .. } if key == k),
        "{e}"
    );
    assert!(e.to_string().contains("ints.safetensors"), "{e}");
    // Position ids relabelled as floats.
    let k = "xattn_gpt.position_ids";
    let floats = dir.path().join("floats.safetensors");
    rewrite(&st, &floats, |t| {
        let w = t[&format!("policy.{k}")].to_dtype(DType::F32).unwrap();
        t.insert(format!("policy.{k}"), w);
    });
    let e = checkpoint::load_policy(&floats, &ov).err().unwrap();
    assert!(
        matches!(e.inner(), ModelError::UnsupportedDtype { key, .. } if key == k),
        "{e}"
    );
    assert!(e.to_string().contains("floats.safetensors"), "{e}");
}
