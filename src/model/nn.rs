//! Building blocks shared by the model files.
//!
//! Every op here is a composite of differentiable candle ops: the fused `softmax_last_dim`,
//! `layer_norm` and `rms_norm` kernels have no backward pass and would silently cut the
//! gradients the attacks need.

use candle_core::{Result, Tensor, D};

/// `y = x W^T + b` for torch `nn.Linear` weights `(out, in)`, or `y = x W + b` for the GPT
/// `Conv1D` layout `(in, out)`; any number of leading dims.
///
/// The stored tensor is the checkpoint's own (transposed lazily as a view), so a policy built
/// on trainable variables trains in place and loading copies nothing.
#[derive(Debug, Clone)]
pub struct Linear {
    w: Tensor,
    /// True for the torch `(out, in)` layout.
    transposed: bool,
    b: Option<Tensor>,
}

impl Linear {
    /// From a torch `nn.Linear` weight `(out, in)`.
    pub fn from_torch(w: Tensor, b: Option<Tensor>) -> Result<Self> {
        Ok(Self {
            w,
            transposed: true,
            b,
        })
    }

    /// From a GPT `Conv1D` weight `(in, out)`.
    pub fn from_conv1d(w: Tensor, b: Option<Tensor>) -> Result<Self> {
        Ok(Self {
            w,
            transposed: false,
            b,
        })
    }

    pub fn in_dim(&self) -> usize {
        self.w.dims()[usize::from(self.transposed)]
    }

    pub fn out_dim(&self) -> usize {
        self.w.dims()[usize::from(!self.transposed)]
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let (lead, last) = dims.split_at(dims.len() - 1);
        let n: usize = lead.iter().product();
        let x2 = x.reshape((n, last[0]))?;
        let mut y = if self.transposed {
            x2.matmul(&self.w.t()?)?
        } else {
            x2.matmul(&self.w)?
        };
        if let Some(b) = &self.b {
            y = y.broadcast_add(b)?;
        }
        let mut out_dims = lead.to_vec();
        out_dims.push(self.out_dim());
        y.reshape(out_dims)
    }
}

/// torch `nn.LayerNorm` over the last dim, two-pass mean/variance in f32.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    w: Tensor,
    b: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(w: Tensor, b: Tensor, eps: f64) -> Self {
        Self { w, b, eps }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        xn.broadcast_mul(&self.w)?.broadcast_add(&self.b)
    }
}

/// T5's RMS layer norm: `w * x / sqrt(mean(x^2) + eps)`, no mean subtraction, no bias.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    w: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn new(w: Tensor, eps: f64) -> Self {
        Self { w, eps }
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let var = x.sqr()?.mean_keepdim(D::Minus1)?;
        let xn = x.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        xn.broadcast_mul(&self.w)
    }
}

/// Softmax over the last dim, as max-subtracted exp / sum (differentiable).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?;
    let e = x.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&s)
}

/// Log-softmax over the last dim (differentiable).
pub fn log_softmax_last(x: &Tensor) -> Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?;
    let xs = x.broadcast_sub(&max)?;
    let lse = xs.exp()?.sum_keepdim(D::Minus1)?.log()?;
    xs.broadcast_sub(&lse)
}

/// CLIP's QuickGELU: `x * sigmoid(1.702 x)`, written with exp so it has a backward.
pub fn quick_gelu(x: &Tensor) -> Result<Tensor> {
    let s = ((x * -1.702)?.exp()? + 1.0)?.recip()?;
    x * s
}

/// An MLP of Linear layers with ReLU between them (upstream `build_mlp`: Linear modules at
/// Sequential indices 0, 3, 6, ...).
#[derive(Debug, Clone)]
pub struct Mlp {
    pub layers: Vec<Linear>,
}

impl Mlp {
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        Ok(h)
    }
}

/// Split the last dim `(B, L, H*hd)` into heads `(B, H, L, hd)`.
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, l, e) = x.dims3()?;
    x.reshape((b, l, heads, e / heads))?
        .transpose(1, 2)?
        .contiguous()
}

/// Inverse of [`split_heads`].
pub fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, l, hd) = x.dims4()?;
    x.transpose(1, 2)?.contiguous()?.reshape((b, l, h * hd))
}

/// Additive key mask `(1 - m) * f32::MIN` of shape `(B, 1, 1, L)` from a 0/1 f32 mask `(B, L)`,
/// exactly as upstream builds it (so fully-masked rows behave identically).
pub fn additive_key_mask(mask: &Tensor) -> Result<Tensor> {
    let (b, l) = mask.dims2()?;
    // Keep the mask's float dtype (f32 in use, f64 in the gradient checks).
    let inv = (mask.neg()? + 1.0)?;
    (inv * f32::MIN as f64)?.reshape((b, 1, 1, l))
}

/// Cumulative sum minus one along dim 1 of a 0/1 mask `(B, L)`, clamped at 0, as u32 ids.
///
/// Upstream computes `cumsum(mask) - 1`; a leading masked token would give -1 (an index error
/// in torch), so clamping only changes inputs upstream rejects.
pub fn positions_from_mask(mask: &[Vec<bool>]) -> Vec<Vec<u32>> {
    mask.iter()
        .map(|row| {
            let mut c: i64 = 0;
            row.iter()
                .map(|&m| {
                    c += m as i64;
                    (c - 1).max(0) as u32
                })
                .collect()
        })
        .collect()
}

/// Cosine similarity along the last dim, as torch's `F.cosine_similarity` (eps 1e-8).
pub fn cosine_last(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dot = (a * b)?.sum(D::Minus1)?;
    let na = a.sqr()?.sum(D::Minus1)?;
    let nb = b.sqr()?.sum(D::Minus1)?;
    let denom = (na * nb)?.maximum(1e-16)?.sqrt()?;
    dot / denom
}
