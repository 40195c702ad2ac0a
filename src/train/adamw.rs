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

    /// Each parameter's squared gradient norm (`None` without a gradient), summed in f32 by
    /// candle on `threads` threads; the caller adds them in parameter order.
    fn squared_norms(&mut self, grads: &GradStore, threads: usize) -> Result<Vec<Option<f64>>> {
        let one = |p: &Param| -> Result<Option<f64>> {
            grads
                .get(p.var.as_tensor())
                .map(|g| Ok(g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64))
                .transpose()
        };
        let per_chunk = on_threads(&mut self.params, threads, |ps| {
            ps.iter().map(one).collect::<Vec<_>>()
        });
        per_chunk.into_iter().flatten().collect()
    }

    /// One update at learning rate `lr` on `threads` threads (parameters are independent, so
    /// the result does not depend on the count); returns the gradient norm before clipping.
    pub fn step(&mut self, grads: &GradStore, lr: f64, threads: usize) -> Result<f64> {
        let norm = self
            .squared_norms(grads, threads)?
            .into_iter()
            .flatten()
            .sum::<f64>()
            .sqrt();
        let scale = if self.hp.clip_norm > 0.0 && norm > self.hp.clip_norm {
            self.hp.clip_norm / norm
        } else {
            1.0
        };
        self.t += 1;
        let k = Coefficients {
            scale: scale as f32,
            b1: self.hp.beta1 as f32,
            one_minus_b1: (1.0 - self.hp.beta1) as f32,
            b2: self.hp.beta2 as f32,
            one_minus_b2: (1.0 - self.hp.beta2) as f32,
            inv_c1: (1.0 / (1.0 - self.hp.beta1.powi(self.t as i32))) as f32,
            inv_c2: (1.0 / (1.0 - self.hp.beta2.powi(self.t as i32))) as f32,
            eps: self.hp.eps as f32,
            decay: (1.0 - lr * self.hp.weight_decay) as f32,
            lr: lr as f32,
        };
        let update = |ps: &mut [Param]| -> Result<()> {
            for p in ps {
                if let Some(g) = grads.get(p.var.as_tensor()) {
                    k.apply(p, g)?;
                }
            }
            Ok(())
        };
        on_threads(&mut self.params, threads, update)
            .into_iter()
            .collect::<Result<()>>()?;
        Ok(norm)
    }
}

/// The step's scalars, as f32 like candle's scalar ops (`affine` casts its factors).
struct Coefficients {
    scale: f32,
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    inv_c1: f32,
    inv_c2: f32,
    eps: f32,
    decay: f32,
    lr: f32,
}

impl Coefficients {
    /// One parameter's update in a single pass over its elements. Every operation is the one
    /// (and in the order) that the tensor formulation `m = m*b1 + g*(1-b1)`, `v = v*b2 +
    /// g^2*(1-b2)`, `w = w*decay - (m/c1) / (sqrt(v/c2) + eps) * lr` performs element-wise
    /// (candle's `affine(mul, add)` is `x * mul + add`), so the bits are those of that
    /// formulation, without its thirteen temporary tensors.
    fn apply(&self, p: &mut Param, g: &Tensor) -> Result<()> {
        let shape = p.m.shape().clone();
        let dev = p.m.device().clone();
        let g = g.flatten_all()?.to_vec1::<f32>()?;
        let mut m = p.m.flatten_all()?.to_vec1::<f32>()?;
        let mut v = p.v.flatten_all()?.to_vec1::<f32>()?;
        let mut w = p.var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
        for i in 0..w.len() {
            let g = g[i] * self.scale + 0.0;
            m[i] = (m[i] * self.b1 + 0.0) + (g * self.one_minus_b1 + 0.0);
            v[i] = (v[i] * self.b2 + 0.0) + ((g * g) * self.one_minus_b2 + 0.0);
            let denom = (v[i] * self.inv_c2 + 0.0).sqrt() * 1.0 + self.eps;
            let upd = (m[i] * self.inv_c1 + 0.0) / denom;
            let wd = if p.decay {
                w[i] * self.decay + 0.0
            } else {
                w[i]
            };
            w[i] = wd - (upd * self.lr + 0.0);
        }
        p.m = Tensor::from_vec(m, &shape, &dev)?;
        p.v = Tensor::from_vec(v, &shape, &dev)?;
        p.var.set(&Tensor::from_vec(w, &shape, &dev)?)?;
        Ok(())
    }
}

/// `f` over `threads` contiguous chunks of `items` of about equal element count, results in
/// chunk order.
fn on_threads<R: Send>(
    items: &mut [Param],
    threads: usize,
    f: impl Fn(&mut [Param]) -> R + Sync,
) -> Vec<R> {
    let cuts = balanced_cuts(items, threads);
    if cuts.len() <= 2 {
        return vec![f(items)];
    }
    let mut parts: Vec<&mut [Param]> = Vec::new();
    let mut rest = items;
    for w in cuts.windows(2) {
        let (head, tail) = rest.split_at_mut(w[1] - w[0]);
        parts.push(head);
        rest = tail;
    }
    super::on_own_threads(parts, f)
}

/// Chunk boundaries `[0, .., len]` cutting `items` into at most `threads` non-empty runs of
/// about equal element count.
fn balanced_cuts(items: &[Param], threads: usize) -> Vec<usize> {
    let sizes: Vec<usize> = items.iter().map(|p| p.m.elem_count()).collect();
    let total: usize = sizes.iter().sum();
    let threads = threads.clamp(1, items.len().max(1));
    let mut cuts = vec![0];
    let mut acc = 0;
    for (i, s) in sizes.iter().enumerate() {
        acc += s;
        let k = cuts.len();
        if k < threads && acc * threads >= total * k && i + 1 < items.len() {
            cuts.push(i + 1);
        }
    }
    cuts.push(items.len());
    cuts
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// The tensor formulation the fused pass must match bit for bit (the optimiser before it).
    fn reference_step(params: &mut [Param], grads: &GradStore, hp: &AdamWParams, t: u64, lr: f64) {
        let mut s = 0f64;
        for p in params.iter() {
            let g = grads.get(p.var.as_tensor()).unwrap();
            s += g
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64;
        }
        let norm = s.sqrt();
        let scale = if hp.clip_norm > 0.0 && norm > hp.clip_norm {
            hp.clip_norm / norm
        } else {
            1.0
        };
        let (b1, b2) = (hp.beta1, hp.beta2);
        let (c1, c2) = (1.0 - b1.powi(t as i32), 1.0 - b2.powi(t as i32));
        for p in params.iter_mut() {
            let g = (grads.get(p.var.as_tensor()).unwrap().detach() * scale).unwrap();
            p.m = ((&p.m * b1).unwrap() + (&g * (1.0 - b1)).unwrap()).unwrap();
            p.v = ((&p.v * b2).unwrap() + (g.sqr().unwrap() * (1.0 - b2)).unwrap()).unwrap();
            let den = ((&p.v / c2).unwrap().sqrt().unwrap() + hp.eps).unwrap();
            let upd = ((&p.m / c1).unwrap() / den).unwrap();
            let w = p.var.as_tensor();
            let w = if p.decay {
                (w * (1.0 - lr * hp.weight_decay)).unwrap()
            } else {
                w.clone()
            };
            p.var.set(&(w - (upd * lr).unwrap()).unwrap()).unwrap();
        }
    }

    fn bits(t: &Tensor) -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(f32::to_bits)
            .collect()
    }

    #[test]
    fn the_fused_step_matches_the_tensor_formulation_bit_for_bit_on_any_thread_count() {
        let dev = Device::Cpu;
        let shapes: [&[usize]; 4] = [&[7, 5], &[5], &[3, 4, 2], &[11]];
        let vars = |seed: u64| -> Vec<(String, Var)> {
            shapes
                .iter()
                .enumerate()
                .map(|(i, s)| {
                    let n: usize = s.iter().product();
                    let v: Vec<f32> = (0..n)
                        .map(|k| ((k as f32 + 1.0) * 0.37 + seed as f32 + i as f32).sin())
                        .collect();
                    let t = Tensor::from_vec(v, *s, &dev).unwrap();
                    (format!("p{i}"), Var::from_tensor(&t).unwrap())
                })
                .collect()
        };
        // Clipped (the gradient norm is far above 3) and unclipped.
        for clip_norm in [3.0, 0.0] {
            let hp = AdamWParams {
                clip_norm,
                ..AdamWParams::default()
            };
            check_against_reference(hp, &vars);
        }
    }

    fn check_against_reference(hp: AdamWParams, vars: &dyn Fn(u64) -> Vec<(String, Var)>) {
        let dev = Device::Cpu;
        let mut want = AdamW::new(vars(0), hp).unwrap();
        let mut fused: Vec<AdamW> = [1, 2, 3, 8]
            .iter()
            .map(|_| AdamW::new(vars(0), hp).unwrap())
            .collect();
        for step in 1..=5u64 {
            let lr = 1e-2 / step as f64;
            let loss_of = |o: &AdamW| -> Tensor {
                let mut total = Tensor::new(0f32, &dev).unwrap();
                for (i, p) in o.params.iter().enumerate() {
                    let w = p.var.as_tensor();
                    let term =
                        (w.sqr().unwrap().sum_all().unwrap() * (step as f64 + i as f64)).unwrap();
                    total = (total + term + w.sum_all().unwrap()).unwrap();
                }
                total
            };
            let g = loss_of(&want).backward().unwrap();
            reference_step(&mut want.params, &g, &hp, step, lr);
            for (o, threads) in fused.iter_mut().zip([1, 2, 3, 8]) {
                let g = loss_of(o).backward().unwrap();
                o.step(&g, lr, threads).unwrap();
                for (a, b) in o.params.iter().zip(&want.params) {
                    assert_eq!(
                        bits(a.var.as_tensor()),
                        bits(b.var.as_tensor()),
                        "{} w",
                        a.name
                    );
                    assert_eq!(bits(&a.m), bits(&b.m), "{} m", a.name);
                    assert_eq!(bits(&a.v), bits(&b.v), "{} v", a.name);
                }
            }
        }
    }

    #[test]
    fn chunks_cover_every_parameter_once_in_order() {
        let dev = Device::Cpu;
        let params: Vec<(String, Var)> = [5usize, 1, 9, 2, 2, 30]
            .iter()
            .enumerate()
            .map(|(i, &n)| (format!("p{i}"), Var::zeros(n, DType::F32, &dev).unwrap()))
            .collect();
        let o = AdamW::new(params, AdamWParams::default()).unwrap();
        for threads in 1..=8 {
            let cuts = balanced_cuts(&o.params, threads);
            assert_eq!(cuts.first(), Some(&0));
            assert_eq!(cuts.last(), Some(&o.params.len()));
            assert!(cuts.windows(2).all(|w| w[0] < w[1]), "{cuts:?}");
            assert!(cuts.len() - 1 <= threads, "{threads}: {cuts:?}");
        }
    }
}
