//! Random-weight policies with an upstream key set and shapes, for tests and benchmarks.

use super::checkpoint::KEY_PREFIX;
use super::config::Cfg;
use super::error::{ModelError, Result};
use super::weights::Weights;
use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use std::collections::BTreeMap;

/// `n` samples of N(0, std^2) by Box-Muller from a seeded ChaCha stream (candle's CPU device
/// cannot be seeded).
pub fn randn_vec(n: usize, std: f32, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut v = Vec::with_capacity(n + 1);
    while v.len() < n {
        let u1: f32 = rng.random::<f32>().max(f32::MIN_POSITIVE);
        let u2: f32 = rng.random::<f32>();
        let r = (-2.0 * u1.ln()).sqrt() * std;
        let th = 2.0 * std::f32::consts::PI * u2;
        v.push(r * th.cos());
        v.push(r * th.sin());
    }
    v.truncate(n);
    v
}

/// A seeded N(0, std^2) tensor.
pub fn randn(shape: &[usize], std: f32, seed: u64) -> Result<Tensor> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = shape.iter().product();
    Ok(Tensor::from_vec(
        randn_vec(n, std, &mut rng),
        shape,
        &Device::Cpu,
    )?)
}

/// Upstream key listings (2M and 200M) as shipped in the test fixtures.
pub const UPSTREAM_KEYS_JSON: &str =
    include_str!("../../tests/fixtures/upstream_state_dict_keys.json");

#[derive(Debug, Clone, Deserialize)]
pub struct KeySpec {
    pub cfg: Cfg,
    pub n_params_total: u64,
    /// `(key with policy. prefix, shape, dtype)`.
    pub keys: Vec<(String, Vec<usize>, String)>,
    pub numel_by_module: BTreeMap<String, u64>,
}

/// The upstream spec named `name` (`"2M"` or `"200M"`).
pub fn upstream_spec(name: &str) -> Result<KeySpec> {
    let all: BTreeMap<String, KeySpec> =
        serde_json::from_str(UPSTREAM_KEYS_JSON).map_err(|e| ModelError::Config(e.to_string()))?;
    all.get(name)
        .cloned()
        .ok_or_else(|| ModelError::Config(format!("no upstream key spec `{name}` (have 2M, 200M)")))
}

/// A state dict with every key and shape of `spec`: floats N(0, 0.02) from `seed`, position
/// buffers as upstream fills them, the causal bias as a lower triangle.
pub fn random_weights(spec: &KeySpec, seed: u64) -> Result<Weights> {
    let dev = Device::Cpu;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut tensors = BTreeMap::new();
    for (key, shape, dtype) in &spec.keys {
        let k = key.strip_prefix(KEY_PREFIX).unwrap_or(key).to_string();
        let t = match dtype.as_str() {
            "int64" => {
                let n: usize = shape.iter().product();
                Tensor::arange(0i64, n as i64, &dev)?.reshape(shape.as_slice())?
            }
            _ if k.ends_with(".attn.bias") => {
                let n = shape[shape.len() - 1];
                Tensor::tril2(n, DType::F32, &dev)?.reshape(shape.as_slice())?
            }
            _ => {
                let n = shape.iter().product();
                Tensor::from_vec(randn_vec(n, 0.02, &mut rng), shape.as_slice(), &dev)?
            }
        };
        tensors.insert(k, t);
    }
    Ok(Weights::new(tensors))
}
