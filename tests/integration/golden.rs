//! The Rust policy against the upstream PyTorch golden data (tiny random-weight policy).

use candle_core::{DType, Device, Tensor};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use vima_harness::cli::forward;
use vima_harness::model::{checkpoint, VimaPolicy};

pub fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// The tiny policy's ViT head count, which its `.ckpt` cfg (like the released ones) omits.
pub fn tiny_vit_heads() -> usize {
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("policy_tiny.json")).unwrap())
            .unwrap();
    j["hidden_sizes"]["vit_heads"].as_u64().unwrap() as usize
}

pub fn tiny_policy() -> VimaPolicy {
    let mut ck = checkpoint::load(&fixture("policy_tiny.ckpt")).unwrap();
    ck.cfg.vit_heads = Some(tiny_vit_heads());
    VimaPolicy::load(&ck.weights, ck.cfg, &Device::Cpu).unwrap()
}

pub fn golden() -> BTreeMap<String, Tensor> {
    candle_core::safetensors::load(fixture("golden_tiny.safetensors"), &Device::Cpu)
        .unwrap()
        .into_iter()
        .collect()
}

fn f32s(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// README tolerances: activations within 1e-4 absolute or 1e-4 relative; gradients within
/// 1e-6 + 1e-3 max|grad|; integer tensors (bins, masks) identical.
pub fn assert_matches(name: &str, ours: &Tensor, want: &Tensor) {
    assert_eq!(ours.dims(), want.dims(), "{name}: shape");
    match want.dtype() {
        DType::F32 => {
            let (a, b) = (f32s(ours), f32s(want));
            let is_grad = name.starts_with("attack.grad");
            let gmax = b.iter().fold(0f32, |m, x| m.max(x.abs()));
            let mut worst = 0f32;
            for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                let d = (x - y).abs();
                let ok = if is_grad {
                    d <= 1e-6 + 1e-3 * gmax
                } else {
                    d <= 1e-4 || d <= 1e-4 * y.abs()
                };
                assert!(ok, "{name}[{i}]: ours {x}, upstream {y} (|diff| {d})");
                worst = worst.max(d);
            }
            assert!(
                b.iter().any(|x| *x != 0.0),
                "{name}: golden is all zero, test cannot fail"
            );
            eprintln!("{name}: max |diff| {worst:.2e}");
        }
        _ => {
            let a: Vec<i64> = ours
                .to_dtype(DType::I64)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            let b: Vec<i64> = want
                .to_dtype(DType::I64)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap();
            assert_eq!(a, b, "{name}");
        }
    }
}

#[test]
fn forward_reproduces_every_golden_tensor() {
    let policy = tiny_policy();
    let g = golden();
    let ours = forward::compute(&policy, &g, Some(1)).unwrap();
    let mut checked = 0;
    for (name, want) in &g {
        if name.starts_with("in.") || name == "attack.prefix_ids" {
            continue;
        }
        let got = ours
            .get(name)
            .unwrap_or_else(|| panic!("we produce no `{name}`"));
        assert_matches(name, got, want);
        checked += 1;
    }
    assert_eq!(checked, 24, "every out.* and attack.* tensor is compared");
}
