//! `action_encoder`: continuous action embedding of the past actions (action history tokens).

use super::error::Result;
use super::nn::{Linear, Mlp};
use super::obj_encoder::load_mlp;
use super::weights::Scope;
use candle_core::Tensor;

/// Action heads in sorted order, with their number of dims.
pub const ACTION_HEADS: [(&str, usize); 4] = [
    ("pose0_position", 2),
    ("pose0_rotation", 4),
    ("pose1_position", 2),
    ("pose1_rotation", 4),
];

#[derive(Debug, Clone)]
pub struct ActionEmbedding {
    embed: Vec<Mlp>,
    post_layer: Option<Linear>,
    pub embed_dim: usize,
}

impl ActionEmbedding {
    /// `w`: the scope `action_encoder`.
    pub fn load(w: &Scope, embed_dim: usize) -> Result<Self> {
        let mut embed = Vec::new();
        let mut cat = 0;
        for (head, dims) in ACTION_HEADS {
            let mlp = load_mlp(&w.pp("_embed_dict").pp(head).pp("_layer"), dims)?;
            cat += mlp.layers.last().map(|l| l.out_dim()).unwrap_or(0);
            embed.push(mlp);
        }
        let post = w.pp("_post_layer");
        let post_layer = if post.contains("weight") {
            Some(post.linear(embed_dim, cat)?)
        } else if cat == embed_dim {
            None
        } else {
            return Err(super::error::ModelError::MissingKey(post.key("weight")));
        };
        Ok(Self {
            embed,
            post_layer,
            embed_dim,
        })
    }

    /// `actions`: per head in [`ACTION_HEADS`] order, `(..., dims)` f32 values in `[0, 1]`.
    pub fn forward(&self, actions: &[Tensor; 4]) -> Result<Tensor> {
        let parts = self
            .embed
            .iter()
            .zip(actions.iter())
            .map(|(m, a)| m.forward(a))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let last = parts[0].rank() - 1;
        let x = Tensor::cat(&parts, last)?;
        Ok(match &self.post_layer {
            Some(p) => p.forward(&x)?,
            None => x,
        })
    }
}
