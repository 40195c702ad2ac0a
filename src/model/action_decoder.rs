//! `action_decoder`: one MLP per action dimension, logits over its discrete bins.

use super::action_embd::ACTION_HEADS;
use super::error::Result;
use super::nn::Mlp;
use super::obj_encoder::load_mlp;
use super::weights::Scope;
use candle_core::Tensor;

#[derive(Debug, Clone)]
pub struct ActionDecoder {
    /// Per head in [`ACTION_HEADS`] order, per dim.
    mlps: Vec<Vec<Mlp>>,
    pub hidden: usize,
}

impl ActionDecoder {
    /// `w`: the scope `action_decoder`.
    pub fn load(w: &Scope, embed_dim: usize) -> Result<Self> {
        let mut mlps = Vec::new();
        for (head, dims) in ACTION_HEADS {
            let head = w.pp("_decoders").pp(head).pp("mlps");
            let mut per = Vec::new();
            for d in 0..dims {
                per.push(load_mlp(&head.pp(d), embed_dim)?);
            }
            mlps.push(per);
        }
        let hidden = mlps[0][0].layers[0].out_dim();
        Ok(Self { mlps, hidden })
    }

    /// Bins per dim, per head.
    pub fn bins(&self) -> Vec<Vec<usize>> {
        self.mlps
            .iter()
            .map(|per| {
                per.iter()
                    .map(|m| m.layers.last().map(|l| l.out_dim()).unwrap_or(0))
                    .collect()
            })
            .collect()
    }

    /// `x`: `(..., E)` -> per head, per dim, logits `(..., bins)`.
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Vec<Tensor>>> {
        let mut out = Vec::with_capacity(self.mlps.len());
        for per in &self.mlps {
            out.push(
                per.iter()
                    .map(|m| m.forward(x))
                    .collect::<candle_core::Result<Vec<_>>>()?,
            );
        }
        Ok(out)
    }
}
