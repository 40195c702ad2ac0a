//! The CLIP-layout ViT of `obj_encoder.cropped_img_encoder.vit`, which encodes each 32x32
//! object crop into one vector.

use super::error::{ModelError, Result};
use super::nn::{merge_heads, quick_gelu, softmax_last, split_heads, LayerNorm, Linear};
use super::weights::Scope;
use candle_core::{DType, Tensor};
use serde::Serialize;

/// Per-channel normalisation upstream applies after `/ 255`.
pub const IMG_MEAN: [f32; 3] = [0.3471, 0.3429, 0.3383];
pub const IMG_STD: [f32; 3] = [0.3011, 0.2961, 0.2956];
const LN_EPS: f64 = 1e-5;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct VitConfig {
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    pub patch_size: usize,
    pub output_dim: usize,
    pub resolution: usize,
}

#[derive(Debug, Clone)]
struct ResidualAttentionBlock {
    ln_1: LayerNorm,
    in_proj: Linear,
    out_proj: Linear,
    ln_2: LayerNorm,
    c_fc: Linear,
    c_proj: Linear,
}

#[derive(Debug, Clone)]
pub struct Vit {
    pub config: VitConfig,
    /// Conv weight viewed as a `(width, 3*p*p)` patch projection.
    patch_proj: Tensor,
    cls_token: Tensor,
    pos_embed: Tensor,
    ln_pre: LayerNorm,
    blocks: Vec<ResidualAttentionBlock>,
    ln_post: LayerNorm,
    projection: Tensor,
    mean: Tensor,
    std: Tensor,
}

impl Vit {
    /// `w`: the ViT's scope (`obj_encoder.cropped_img_encoder.vit`).
    pub fn load(w: &Scope, heads_for: impl Fn(usize) -> Result<usize>) -> Result<Self> {
        let (conv, cd) = w.ranked("conv1.weight", 4)?;
        let (width, patch_size) = (cd[0], cd[2]);
        if cd[1] != 3 || cd[2] != cd[3] {
            return Err(ModelError::WrongShape {
                key: w.key("conv1.weight"),
                expected: "(width, 3, p, p)".into(),
                found: cd,
            });
        }
        let (pos_embed, pd) = w.ranked("pos_embed", 2)?;
        let grid = ((pd[0].saturating_sub(1)) as f64).sqrt() as usize;
        if grid * grid + 1 != pd[0] || pd[1] != width {
            return Err(ModelError::WrongShape {
                key: w.key("pos_embed"),
                expected: format!("(g*g + 1, {width})"),
                found: pd,
            });
        }
        let (projection, prd) = w.ranked("projection", 2)?;
        if prd[0] != width {
            return Err(ModelError::WrongShape {
                key: w.key("projection"),
                expected: format!("({width}, out)"),
                found: prd,
            });
        }
        let layers = w.count_indexed("blocks", "attn.in_proj_weight");
        let heads = heads_for(width)?;
        let ln = |s: &Scope| s.layer_norm(width, LN_EPS);
        let mut blocks = Vec::with_capacity(layers);
        for i in 0..layers {
            let b = w.pp("blocks").pp(i);
            let (_, fd) = b.ranked("mlp.c_fc.weight", 2)?;
            let hidden = fd[0];
            let attn = b.pp("attn");
            blocks.push(ResidualAttentionBlock {
                ln_1: ln(&b.pp("ln_1"))?,
                in_proj: Linear::from_torch(
                    attn.get("in_proj_weight", &[3 * width, width])?,
                    Some(attn.get("in_proj_bias", &[3 * width])?),
                )?,
                out_proj: attn.pp("out_proj").linear(width, width)?,
                ln_2: ln(&b.pp("ln_2"))?,
                c_fc: b.pp("mlp.c_fc").linear(hidden, width)?,
                c_proj: b.pp("mlp.c_proj").linear(width, hidden)?,
            });
        }
        let dev = conv.device().clone();
        Ok(Self {
            config: VitConfig {
                width,
                layers,
                heads,
                patch_size,
                output_dim: prd[1],
                resolution: grid * patch_size,
            },
            patch_proj: conv.reshape((width, 3 * patch_size * patch_size))?,
            cls_token: w.get("cls_token", &[width])?,
            pos_embed,
            ln_pre: ln(&w.pp("ln_pre"))?,
            blocks,
            ln_post: ln(&w.pp("ln_post"))?,
            projection,
            mean: Tensor::from_slice(&IMG_MEAN, (1, 3, 1, 1), &dev)?,
            std: Tensor::from_slice(&IMG_STD, (1, 3, 1, 1), &dev)?,
        })
    }

    /// `imgs`: `(N, 3, R, R)` u8 crops -> `(N, output_dim)`.
    pub fn forward(&self, imgs: &Tensor) -> Result<Tensor> {
        let c = &self.config;
        let (n, ch, hgt, wid) = imgs.dims4()?;
        if ch != 3 || hgt != c.resolution || wid != c.resolution {
            return Err(ModelError::Input(format!(
                "crops of shape (3, {hgt}, {wid}) for a ViT of resolution {}",
                c.resolution
            )));
        }
        let x = (imgs.to_dtype(DType::F32)? / 255.0)?;
        let x = x.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        let (g, p) = (c.resolution / c.patch_size, c.patch_size);
        // Patches in (row, col) order, each flattened as (channel, ky, kx) like the conv weight.
        let patches = x
            .reshape((n, 3, g, p, g, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((n, g * g, 3 * p * p))?;
        let x = patches.broadcast_matmul(&self.patch_proj.t()?)?;
        let cls = self.cls_token.reshape((1, 1, c.width))?.repeat((n, 1, 1))?;
        let x = Tensor::cat(&[cls, x], 1)?.broadcast_add(&self.pos_embed)?;
        let mut x = self.ln_pre.forward(&x)?;
        for b in &self.blocks {
            let h = b.ln_1.forward(&x)?;
            let qkv = b.in_proj.forward(&h)?;
            let q = split_heads(&qkv.narrow(2, 0, c.width)?, c.heads)?;
            let k = split_heads(&qkv.narrow(2, c.width, c.width)?, c.heads)?;
            let v = split_heads(&qkv.narrow(2, 2 * c.width, c.width)?, c.heads)?;
            let scale = 1.0 / ((c.width / c.heads) as f64).sqrt();
            let att = softmax_last(&(q.matmul(&k.t()?)? * scale)?)?;
            let a = merge_heads(&att.matmul(&v)?)?;
            x = (x + b.out_proj.forward(&a)?)?;
            let h = b.ln_2.forward(&x)?;
            x = (&x + b.c_proj.forward(&quick_gelu(&b.c_fc.forward(&h)?)?)?)?;
        }
        let cls = self.ln_post.forward(&x.narrow(1, 0, 1)?.squeeze(1)?)?;
        Ok(cls.matmul(&self.projection)?)
    }
}
