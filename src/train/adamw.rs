//! AdamW over candle `Var`s with its moments as plain tensors, so a training state file can hold
//! them and a resumed run continues exactly (candle_nn's optimizer state is not serialisable).

use crate::model::Result;
use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AdamWParams {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Clip the global gradient norm to this (0: no clipping).
    pub clip_norm: f64,
}

impl Default for AdamWParams {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
            clip_norm: 1.0,
        }
    }
}

/// One parameter: its var, its moments, whether weight decay applies (matrices only).
pub struct Param {
    pub name: String,
    pub var: Var,
    pub m: Tensor,
    pub v: Tensor,
    pub decay: bool,
}

pub struct AdamW {
    pub params: Vec<Param>,
    pub hp: AdamWParams,
    /// Updates applied so far (the bias-correction exponent).
    pub t: u64,
}

impl AdamW {
    pub fn new(vars: Vec<(String, Var)>, hp: AdamWParams) -> Result<Self> {
        let params = vars
            .into_iter()
            .map(|(name, var)| {
                let z = var.as_tensor().zeros_like()?;
                let decay = var.as_tensor().rank() >= 2;
                Ok(Param {
                    name,
                    var,
                    m: z.clone(),
                    v: z,
                    decay,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { params, hp, t: 0 })
    }

    /// The global gradient norm.
    pub fn grad_norm(&self, grads: &GradStore) -> Result<f64> {
        let mut s = 0f64;
        for p in &self.params {
            if let Some(g) = grads.get(p.var.as_tensor()) {
                s += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            }
        }
        Ok(s.sqrt())
    }

    /// One update at learning rate `lr`; returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64) -> Result<f64> {
        let norm = self.grad_norm(grads)?;
        let scale = if self.hp.clip_norm > 0.0 && norm > self.hp.clip_norm {
            self.hp.clip_norm / norm
        } else {
            1.0
        };
        self.t += 1;
        let (b1, b2) = (self.hp.beta1, self.hp.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        for p in &mut self.params {
            let Some(g) = grads.get(p.var.as_tensor()) else {
                continue;
            };
            // candle leaves a variable's gradient attached to the forward graph (it detaches
            // every other node's): the moments would then chain every step's graph and leak it.
            let g = (g.detach() * scale)?;
            p.m = ((&p.m * b1)? + (&g * (1.0 - b1))?)?;
            p.v = ((&p.v * b2)? + (g.sqr()? * (1.0 - b2))?)?;
            let upd = ((&p.m / c1)? / ((&p.v / c2)?.sqrt()? + self.hp.eps)?)?;
            let w = p.var.as_tensor();
            let w = if p.decay {
                (w * (1.0 - lr * self.hp.weight_decay))?
            } else {
                w.clone()
            };
            p.var.set(&(w - (upd * lr)?)?)?;
        }
        Ok(norm)
    }
}
