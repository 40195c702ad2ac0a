//! A state dict with key-naming errors: every tensor a module takes is checked for shape, and
//! after loading, keys nobody took are reported.

use super::error::{ModelError, Result};
use candle_core::Tensor;
use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet};

/// Buffers upstream keeps in the state dict that carry no learned values.
pub fn is_buffer_key(key: &str) -> bool {
    key.ends_with("position_ids")
        || (key.starts_with("xattn_gpt.h.") && key.ends_with(".attn.bias"))
}

/// Tensors by state-dict key (without the `policy.` prefix).
pub struct Weights {
    tensors: BTreeMap<String, Tensor>,
    taken: RefCell<BTreeSet<String>>,
}

impl Weights {
    pub fn new(tensors: BTreeMap<String, Tensor>) -> Self {
        Self {
            tensors,
            taken: RefCell::new(BTreeSet::new()),
        }
    }

    pub fn tensors(&self) -> &BTreeMap<String, Tensor> {
        &self.tensors
    }

    pub fn contains(&self, key: &str) -> bool {
        self.tensors.contains_key(key)
    }

    /// The tensor at `key`, any shape. Every learned tensor is a float one (the loaders turn
    /// f16 and bf16 into f32; gradient checks use f64); integers here are a mislabelled file.
    pub fn any(&self, key: &str) -> Result<Tensor> {
        let t = self
            .tensors
            .get(key)
            .ok_or_else(|| ModelError::MissingKey(key.to_string()))?;
        if !t.dtype().is_float() && !is_buffer_key(key) {
            return Err(ModelError::UnsupportedDtype {
                key: key.to_string(),
                dtype: format!("{:?} (a learned weight is stored as floats)", t.dtype()),
            });
        }
        self.taken.borrow_mut().insert(key.to_string());
        Ok(t.clone())
    }

    /// The tensor at `key`, which must have `shape`.
    pub fn get(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        let t = self.any(key)?;
        if t.dims() != shape {
            return Err(ModelError::WrongShape {
                key: key.to_string(),
                expected: format!("{shape:?}"),
                found: t.dims().to_vec(),
            });
        }
        Ok(t)
    }

    /// The tensor at `key`, which must have `rank` dims; returns it with its dims.
    pub fn ranked(&self, key: &str, rank: usize) -> Result<(Tensor, Vec<usize>)> {
        let t = self.any(key)?;
        if t.rank() != rank {
            return Err(ModelError::WrongShape {
                key: key.to_string(),
                expected: format!("{rank} dims"),
                found: t.dims().to_vec(),
            });
        }
        let d = t.dims().to_vec();
        Ok((t, d))
    }

    /// The dims of `key` without taking it.
    pub fn dims(&self, key: &str) -> Result<Vec<usize>> {
        self.tensors
            .get(key)
            .map(|t| t.dims().to_vec())
            .ok_or_else(|| ModelError::MissingKey(key.to_string()))
    }

    /// Count of `prefix{i}{suffix}` keys for i = 0, 1, ... (stops at the first gap).
    pub fn count_indexed(&self, prefix: &str, suffix: &str) -> usize {
        (0..)
            .take_while(|i| self.tensors.contains_key(&format!("{prefix}{i}{suffix}")))
            .count()
    }

    /// Error on keys that no module took (buffers and tied copies excepted), and on position
    /// buffers that are not integers (upstream stores them as int64).
    pub fn check_all_taken(&self, ignore: &dyn Fn(&str) -> bool) -> Result<()> {
        for (k, t) in &self.tensors {
            if k.ends_with("position_ids") && t.dtype().is_float() {
                return Err(ModelError::UnsupportedDtype {
                    key: k.clone(),
                    dtype: format!("{:?} (position ids are stored as integers)", t.dtype()),
                });
            }
        }
        let taken = self.taken.borrow();
        let left: Vec<String> = self
            .tensors
            .keys()
            .filter(|k| !taken.contains(*k) && !ignore(k))
            .cloned()
            .collect();
        if left.is_empty() {
            Ok(())
        } else {
            Err(ModelError::UnexpectedKeys(left))
        }
    }
}

/// The keys under one module of the state dict (`w.pp("blocks.3")`), as candle's
/// `VarBuilder::pp` scopes them: a `load` function names its tensors as the module's own
/// `state_dict()` does, and errors and the "keys nobody took" report keep the full key.
pub struct Scope<'a> {
    weights: &'a Weights,
    prefix: String,
}

impl Weights {
    /// The keys under `prefix` (no trailing dot; empty for the top level).
    pub fn pp(&self, prefix: impl std::fmt::Display) -> Scope<'_> {
        Scope {
            weights: self,
            prefix: prefix.to_string(),
        }
    }
}

impl<'a> Scope<'a> {
    /// The full key of `name` in this scope.
    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    /// A sub-scope: `w.pp("a").pp("b")` is `w.pp("a.b")`.
    pub fn pp(&self, name: impl std::fmt::Display) -> Scope<'a> {
        Scope {
            weights: self.weights,
            prefix: self.key(&name.to_string()),
        }
    }

    pub fn contains(&self, name: &str) -> bool {
        self.weights.contains(&self.key(name))
    }

    /// The tensor `name`, which must have `shape`.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.weights.get(&self.key(name), shape)
    }

    /// The tensor `name`, which must have `rank` dims, with its dims.
    pub fn ranked(&self, name: &str, rank: usize) -> Result<(Tensor, Vec<usize>)> {
        self.weights.ranked(&self.key(name), rank)
    }

    /// A torch `nn.Linear(inp, out)` here: `weight` (out, inp) and `bias` (out).
    pub fn linear(&self, out: usize, inp: usize) -> Result<super::nn::Linear> {
        let (w, b) = (self.get("weight", &[out, inp])?, self.get("bias", &[out])?);
        Ok(super::nn::Linear::from_torch(w, Some(b))?)
    }

    /// A torch `nn.Linear(inp, out, bias=False)` here.
    pub fn linear_no_bias(&self, out: usize, inp: usize) -> Result<super::nn::Linear> {
        Ok(super::nn::Linear::from_torch(
            self.get("weight", &[out, inp])?,
            None,
        )?)
    }

    /// A torch `nn.LayerNorm(dim)` here: `weight` and `bias` (dim).
    pub fn layer_norm(&self, dim: usize, eps: f64) -> Result<super::nn::LayerNorm> {
        Ok(super::nn::LayerNorm::new(
            self.get("weight", &[dim])?,
            self.get("bias", &[dim])?,
            eps,
        ))
    }

    /// How many sub-modules `{name}.0`, `{name}.1`, ... have the tensor `leaf`.
    pub fn count_indexed(&self, name: &str, leaf: &str) -> usize {
        self.weights
            .count_indexed(&format!("{}.", self.key(name)), &format!(".{leaf}"))
    }
}
