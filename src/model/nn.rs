//! Building blocks shared by the model files.
//!
//! Every op here is a composite of differentiable candle ops: the fused `softmax_last_dim`,
//! `layer_norm` and `rms_norm` kernels have no backward pass and would silently cut the
//! gradients the attacks need.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, D};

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
        let w = if self.transposed {
            self.w.t()?
        } else {
            self.w.clone()
        };
        // On a gradient path through constant weights (the attacks' one-hot gradient), an op
        // whose backward reaches only `x`: candle's matmul backward would also compute the
        // weight's gradient, half the backward's matmul FLOPs, which nobody reads.
        let mut y = if x2.track_op() && !w.track_op() {
            x2.apply_op1(ConstMatmul { w })?
        } else {
            x2.matmul(&w)?
        };
        if let Some(b) = &self.b {
            y = y.broadcast_add(b)?;
        }
        let mut out_dims = lead.to_vec();
        out_dims.push(self.out_dim());
        y.reshape(out_dims)
    }
}

/// `x (n, in) -> x w` for a weight `w (in, out)` that takes no gradient.
struct ConstMatmul {
    w: Tensor,
}

impl ConstMatmul {
    /// `x` rebuilt as a tensor outside the graph, multiplied by candle's own matmul.
    fn product<T: candle_core::WithDType>(&self, v: &[T], l: &Layout) -> Result<Tensor> {
        let x = match l.contiguous_offsets() {
            Some((a, b)) => Tensor::from_slice(&v[a..b], l.shape(), self.w.device())?,
            None => {
                // Row-major walk of the strided view.
                let (dims, stride) = (l.dims(), l.stride());
                let mut idx = vec![0usize; dims.len()];
                let mut data = Vec::with_capacity(l.shape().elem_count());
                for _ in 0..l.shape().elem_count() {
                    let at: usize = l.start_offset()
                        + idx.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>();
                    data.push(v[at]);
                    for d in (0..dims.len()).rev() {
                        idx[d] += 1;
                        if idx[d] < dims[d] {
                            break;
                        }
                        idx[d] = 0;
                    }
                }
                Tensor::from_vec(data, l.shape(), self.w.device())?
            }
        };
        x.matmul(&self.w.to_dtype(T::DTYPE)?)
    }
}

impl CustomOp1 for ConstMatmul {
    fn name(&self) -> &'static str {
        "const-weight-matmul"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (y, out) = match s {
            CpuStorage::F32(v) => {
                let y = self.product(v, l)?;
                let d = y.flatten_all()?.to_vec1::<f32>()?;
                (y, CpuStorage::F32(d))
            }
            CpuStorage::F64(v) => {
                let y = self.product(v, l)?;
                let d = y.flatten_all()?.to_vec1::<f64>()?;
                (y, CpuStorage::F64(d))
            }
            _ => candle_core::bail!("const-weight matmul takes f32 or f64"),
        };
        Ok((out, y.shape().clone()))
    }

    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad_res: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad_res.matmul(&self.w.to_dtype(arg.dtype())?.t()?)?))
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

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    #[test]
    fn a_linear_on_a_gradient_path_matches_matmul_and_leaves_the_weight_alone() {
        let dev = Device::Cpu;
        let w = Tensor::randn(0f64, 1.0, (5, 3), &dev).unwrap(); // torch layout (out, in)
        let b = Tensor::randn(0f64, 1.0, 5, &dev).unwrap();
        let lin = Linear::from_torch(w.clone(), Some(b.clone())).unwrap();
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 4, 3), &dev).unwrap()).unwrap();
        let y = lin.forward(x.as_tensor()).unwrap();
        let want = x
            .as_tensor()
            .broadcast_matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap();
        let diff = (&y - &want).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f64>().unwrap() < 1e-12);
        // d(sum y^2)/dx = 2 y w.
        let grads = y.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let gx = grads.get(x.as_tensor()).unwrap();
        let want_gx = (y.broadcast_matmul(&w).unwrap() * 2.0).unwrap();
        let diff = (gx - &want_gx).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f64>().unwrap() < 1e-12);
        // No gradient of the weight's shape was computed (candle's matmul backward would
        // leave one of shape (3, 5) for the transposed weight).
        for id in grads.get_ids() {
            let d = grads.get_id(*id).unwrap().dims().to_vec();
            assert!(
                d != [3, 5] && d != [5, 3],
                "a weight gradient {d:?} was computed"
            );
        }
        // With a trainable weight the plain matmul runs and the weight gets its gradient.
        let wv = Var::from_tensor(&w.to_dtype(DType::F64).unwrap()).unwrap();
        let lin = Linear::from_torch(wv.as_tensor().clone(), None).unwrap();
        let g = lin
            .forward(x.as_tensor())
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g.get(wv.as_tensor()).is_some());
    }
}
