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

    /// The tensor at `key`, any shape.
    pub fn any(&self, key: &str) -> Result<Tensor> {
        let t = self
            .tensors
            .get(key)
            .ok_or_else(|| ModelError::MissingKey(key.to_string()))?;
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

    /// Error on keys that no module took (buffers and tied copies excepted).
    pub fn check_all_taken(&self, ignore: &dyn Fn(&str) -> bool) -> Result<()> {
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
