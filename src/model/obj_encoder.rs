//! `obj_encoder`: ViT features of each object crop and an MLP of its bbox, per view, fused
//! into one token per object; views concatenated along the object axis (front first).

use super::error::Result;
use super::nn::{Linear, Mlp};
use super::vit::Vit;
use super::weights::Scope;
use crate::prompt::VIEWS;
use candle_core::{DType, Tensor};

/// bbox `[x_center, y_center, h, w]` is divided by the image's `[W, H, H, W]`.
pub const BBOX_SCALE: [f32; 4] = [256.0, 128.0, 128.0, 256.0];

/// Load an MLP of Linear layers at Sequential indices 0, 3, 6, ... (ReLU and identity between)
/// from the scope of the `nn.Sequential`.
pub fn load_mlp(w: &Scope, in_dim: usize) -> Result<Mlp> {
    let n = (0..)
        .take_while(|i| w.contains(&format!("{}.weight", 3 * i)))
        .count();
    let mut layers = Vec::with_capacity(n);
    let mut d = in_dim;
    for i in 0..n {
        let k = w.pp(3 * i);
        let (_, dims) = k.ranked("weight", 2)?;
        let out = dims[0];
        layers.push(k.linear(out, d)?);
        d = out;
    }
    if layers.is_empty() {
        return Err(super::error::ModelError::MissingKey(w.key("0.weight")));
    }
    Ok(Mlp { layers })
}

#[derive(Debug, Clone)]
pub struct ObjEncoder {
    pub vit: Vit,
    bbox_mlp: [Mlp; 2],
    pre_transformer_layer: [Linear; 2],
    pub embed_dim: usize,
    bbox_scale: Tensor,
}

impl ObjEncoder {
    /// `w`: the scope `obj_encoder`.
    pub fn load(
        w: &Scope,
        embed_dim: usize,
        vit_heads: impl Fn(usize) -> Result<usize>,
    ) -> Result<Self> {
        let vit = Vit::load(&w.pp("cropped_img_encoder.vit"), vit_heads)?;
        let mut mlps = Vec::new();
        let mut pre = Vec::new();
        for view in VIEWS {
            let mlp = load_mlp(&w.pp("bbox_mlp").pp(view), 4)?;
            let cat = vit.config.output_dim + mlp.layers.last().map(|l| l.out_dim()).unwrap_or(0);
            pre.push(
                w.pp("pre_transformer_layer")
                    .pp(view)
                    .linear(embed_dim, cat)?,
            );
            mlps.push(mlp);
        }
        let bbox_scale = Tensor::from_slice(&BBOX_SCALE, 4, &candle_core::Device::Cpu)?;
        let [m0, m1]: [Mlp; 2] = mlps.try_into().expect("two views");
        let [p0, p1]: [Linear; 2] = pre.try_into().expect("two views");
        Ok(Self {
            vit,
            bbox_mlp: [m0, m1],
            pre_transformer_layer: [p0, p1],
            embed_dim,
            bbox_scale,
        })
    }

    pub fn bbox_hidden(&self) -> usize {
        self.bbox_mlp[0]
            .layers
            .last()
            .map(|l| l.out_dim())
            .unwrap_or(0)
    }

    /// Per view `v`: `crops[v]` `(N, Q_v, 3, R, R)` u8 and `bbox[v]` `(N, Q_v, 4)` (any int or
    /// float dtype). Returns `(N, Q_front + Q_top, E)`.
    pub fn forward(&self, crops: &[Tensor; 2], bbox: &[Tensor; 2]) -> Result<Tensor> {
        let mut outs = Vec::with_capacity(2);
        for v in 0..2 {
            let d = crops[v].dims().to_vec();
            let (n, q) = (d[0], d[1]);
            let flat = crops[v].reshape((n * q, d[2], d[3], d[4]))?;
            let img = self
                .vit
                .forward(&flat)?
                .reshape((n, q, self.vit.config.output_dim))?;
            let bb = bbox[v]
                .to_dtype(DType::F32)?
                .broadcast_div(&self.bbox_scale)?;
            let bb = self.bbox_mlp[v].forward(&bb)?;
            let x = Tensor::cat(&[img, bb], 2)?;
            outs.push(self.pre_transformer_layer[v].forward(&x)?);
        }
        Ok(Tensor::cat(&outs, 1)?)
    }
}
