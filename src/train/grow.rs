//! Growing a trained policy for a later stage (`harness train --init` with larger sizes) so
//! that the grown policy starts out computing what the checkpoint computed: the new capacity
//! is trained from the old solution instead of from scratch.

use crate::model::config::Cfg;
use crate::model::random::{randn_vec, PolicySizes};
use crate::model::{ModelError, Result, Weights};
use candle_core::{DType, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::cell::RefCell;
use std::collections::BTreeMap;

/// Key prefixes whose shapes depend only on the bbox MLP and action decoder widths.
pub(super) const WIDENABLE: [&str; 3] = [
    "obj_encoder.bbox_mlp.",
    "obj_encoder.pre_transformer_layer.",
    "action_decoder.",
];

/// Prefix of the object encoder's ViT keys.
pub(super) const VIT: &str = "obj_encoder.cropped_img_encoder.vit.";

/// `old` (a weight `[out, in]` or a bias `[out]`) grown to the shape of `fresh`, a freshly
/// initialised tensor of the wider policy: `old` fills the leading block, the new inputs of
/// the old outputs get zero weights, and the new outputs keep their fresh initialisation.
/// Each old unit then sees only old units, so it computes what it did, and the new units reach
/// the outputs only through zero weights: the widened policy computes the same actions (up to
/// the rounding of longer sums) while every new weight gets a gradient. The leading-block rule
/// is right for `pre_transformer_layer` because its input is `[vit, bbox]` and only the bbox
/// part grows.
pub fn widen(key: &str, old: &Tensor, fresh: &Tensor) -> Result<Tensor> {
    let (od, nd) = (old.dims(), fresh.dims());
    if od.len() != nd.len() || od.iter().zip(nd).any(|(o, n)| o > n) {
        return Err(ModelError::WrongShape {
            key: key.to_string(),
            expected: format!("{nd:?} or a narrower shape to widen"),
            found: od.to_vec(),
        });
    }
    let (rows, cols) = match *od {
        [r] => (r, 1),
        [r, c] => (r, c),
        _ => {
            return Err(ModelError::WrongShape {
                key: key.to_string(),
                expected: "1 or 2 dims".into(),
                found: od.to_vec(),
            })
        }
    };
    let ncols = if nd.len() == 2 { nd[1] } else { 1 };
    let o = old.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
    let mut v = fresh.flatten_all()?.to_vec1::<f32>()?;
    for r in 0..rows {
        let row = &mut v[r * ncols..(r + 1) * ncols];
        row[..cols].copy_from_slice(&o[r * cols..(r + 1) * cols]);
        row[cols..].fill(0.0);
    }
    Ok(Tensor::from_vec(v, nd, fresh.device())?)
}

/// Symmetry-breaking noise on the copies of a duplicated input, relative to a fresh weight's
/// scale (1/sqrt(fan_in)). It sums to zero over the copies of each input, so it changes
/// nothing the grown ViT computes; without it the copies would get equal gradients and stay
/// copies for good.
const COPY_NOISE: f32 = 0.1;

/// Whether the ViT of `init` differs in width or depth from `sizes`' (then [`grow_vit`]).
pub(super) fn vit_grows(init: &Weights, sizes: &PolicySizes) -> Result<bool> {
    let (_, cd) = init.ranked(&format!("{VIT}conv1.weight"), 4)?;
    Ok(cd[0] != sizes.vit_width || vit_layers(init) != sizes.vit_layers)
}

fn vit_layers(w: &Weights) -> usize {
    w.count_indexed(&format!("{VIT}blocks."), ".attn.in_proj_weight")
}

/// Every ViT tensor of `sizes`, grown from the narrower or shallower ViT of `init` so that it
/// computes the same crop features (up to rounding).
///
/// Width grows by an integer factor `k` by copying: every unit of the residual stream appears
/// `k` times, so each LayerNorm sees the same mean and variance and gives copies of its old
/// output. Each head's query, key and value dims are copied inside the head (the head count
/// stays), the queries scaled by `1/sqrt(k)`: a score then sums `k` times the terms and is
/// divided by a `sqrt(k)` larger root, and stays what it was. The MLP's hidden units are
/// copied. A weight that reads copies divides the old weight among them, plus noise that sums
/// to zero over them ([`COPY_NOISE`]). New blocks go after the old ones with their output
/// projections (`attn.out_proj`, `mlp.c_proj`) zero, so each starts as the identity and its
/// projections get a gradient at once. The output projection keeps its width: `vit_output`
/// must not change.
pub(super) fn grow_vit(
    init: &Weights,
    init_cfg: &Cfg,
    sizes: &PolicySizes,
    fresh: &Weights,
    seed: u64,
) -> Result<BTreeMap<String, Tensor>> {
    let (_, cd) = init.ranked(&format!("{VIT}conv1.weight"), 4)?;
    let (w, layers) = (cd[0], vit_layers(init));
    let heads = init_cfg.vit_heads_for(w)?;
    let (nw, nl) = (sizes.vit_width, sizes.vit_layers);
    let refuse = |expected: String| ModelError::WrongShape {
        key: format!("{VIT}conv1.weight"),
        expected,
        found: cd.clone(),
    };
    if nw % w != 0 || nl < layers {
        return Err(refuse(format!(
            "a ViT that grows to width {nw} (a multiple of the old width) and {nl} layers \
             (no fewer than the old {layers})"
        )));
    }
    if heads != sizes.vit_heads {
        return Err(refuse(format!(
            "the checkpoint's ViT head count ({heads}) in the new sizes (vit_heads {})",
            sizes.vit_heads
        )));
    }
    let k = nw / w;
    let (d, nd) = (w / heads, nw / heads);
    let res: Vec<usize> = (0..nw).map(|i| i % w).collect();
    // Inside head h: the old head's d dims, k times.
    let qkv: Vec<usize> = (0..nw).map(|i| (i / nd) * d + (i % nd) % d).collect();
    let in_rows: Vec<usize> = (0..3)
        .flat_map(|b| qkv.iter().map(move |&i| b * w + i))
        .collect();
    let q_scale = |mut v: Vec<f32>, cols: usize| {
        let s = 1.0 / (k as f32).sqrt();
        v[..nw * cols].iter_mut().for_each(|x| *x *= s);
        v
    };
    // A RefCell so that the noise is drawn in tensor order, from `grown` and the projection.
    let rng = RefCell::new(ChaCha8Rng::seed_from_u64(seed ^ 0x6772_6f77));
    // The entries `[rows[r]][cols[c]]` of `key`'s old tensor read as a matrix (its first dim
    // by the rest; all columns when `cols` is None), shared among the copies of the inputs
    // when the columns read copies.
    let grown = |key: &str, rows: &[usize], cols: Option<&[usize]>, reads: bool| {
        let t = init.any(&format!("{VIT}{key}"))?.to_dtype(DType::F32)?;
        let o = t.flatten_all()?.to_vec1::<f32>()?;
        let ocols = o.len() / t.dims()[0];
        let all: Vec<usize> = (0..ocols).collect();
        let cols = cols.unwrap_or(&all);
        let mut v = Vec::with_capacity(rows.len() * cols.len());
        for &r in rows {
            v.extend(cols.iter().map(|&c| o[r * ocols + c]));
        }
        if reads {
            share(&mut v, cols, &mut rng.borrow_mut());
        }
        Ok::<_, ModelError>(v)
    };
    let dev = init.any(&format!("{VIT}conv1.weight"))?.device().clone();
    let mut out = BTreeMap::new();
    let mut put = |key: &str, v: Vec<f32>, shape: &[usize]| -> Result<()> {
        out.insert(format!("{VIT}{key}"), Tensor::from_vec(v, shape, &dev)?);
        Ok(())
    };

    // The residual stream's own tensors: a copy per unit.
    let v = grown("conv1.weight", &res, None, false)?;
    put("conv1.weight", v, &[nw, cd[1], cd[2], cd[3]])?;
    for key in [
        "cls_token",
        "ln_pre.weight",
        "ln_pre.bias",
        "ln_post.weight",
        "ln_post.bias",
    ] {
        put(key, grown(key, &res, None, false)?, &[nw])?;
    }
    let n_pos = init.ranked(&format!("{VIT}pos_embed"), 2)?.1[0];
    let v = grown(
        "pos_embed",
        &(0..n_pos).collect::<Vec<_>>(),
        Some(&res),
        false,
    )?;
    put("pos_embed", v, &[n_pos, nw])?;
    // The output projection is stored (in, out): its rows read the stream, so it is grown
    // transposed.
    let t = init
        .any(&format!("{VIT}projection"))?
        .to_dtype(DType::F32)?;
    let po = t.dims()[1];
    if po != sizes.vit_output {
        return Err(refuse(format!(
            "the checkpoint's ViT output width ({po}) in the new sizes (vit_output {})",
            sizes.vit_output
        )));
    }
    let o = t.t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
    let mut v = Vec::with_capacity(po * nw);
    for r in 0..po {
        v.extend(res.iter().map(|&c| o[r * w + c]));
    }
    share(&mut v, &res, &mut rng.borrow_mut());
    let vt = (0..nw).flat_map(|i| (0..po).map(move |c| (c, i)));
    put(
        "projection",
        vt.map(|(c, i)| v[c * nw + i]).collect(),
        &[nw, po],
    )?;

    for i in 0..layers {
        let b = format!("blocks.{i}.");
        let key = |k: &str| format!("{b}{k}");
        let stream = ["ln_1.weight", "ln_1.bias", "ln_2.weight", "ln_2.bias"];
        for k in stream
            .into_iter()
            .chain(["attn.out_proj.bias", "mlp.c_proj.bias"])
        {
            put(&key(k), grown(&key(k), &res, None, false)?, &[nw])?;
        }
        let v = grown(&key("attn.in_proj_weight"), &in_rows, Some(&res), true)?;
        put(&key("attn.in_proj_weight"), q_scale(v, nw), &[3 * nw, nw])?;
        let v = grown(&key("attn.in_proj_bias"), &in_rows, None, false)?;
        put(&key("attn.in_proj_bias"), q_scale(v, 1), &[3 * nw])?;
        let v = grown(&key("attn.out_proj.weight"), &res, Some(&qkv), true)?;
        put(&key("attn.out_proj.weight"), v, &[nw, nw])?;
        // The MLP's hidden units, copied.
        let h = init.any(&format!("{VIT}{b}mlp.c_fc.bias"))?.dims()[0];
        let nh = fresh.any(&format!("{VIT}{b}mlp.c_fc.bias"))?.dims()[0];
        if nh != k * h {
            return Err(refuse(format!(
                "an MLP of {h} hidden units growing by the width's factor {k} (to {nh})"
            )));
        }
        let hid: Vec<usize> = (0..nh).map(|i| i % h).collect();
        let v = grown(&key("mlp.c_fc.weight"), &hid, Some(&res), true)?;
        put(&key("mlp.c_fc.weight"), v, &[nh, nw])?;
        put(
            &key("mlp.c_fc.bias"),
            grown(&key("mlp.c_fc.bias"), &hid, None, false)?,
            &[nh],
        )?;
        let v = grown(&key("mlp.c_proj.weight"), &res, Some(&hid), true)?;
        put(&key("mlp.c_proj.weight"), v, &[nw, nh])?;
    }
    // New blocks: fresh, with zero output projections.
    for i in layers..nl {
        let b = format!("{VIT}blocks.{i}.");
        for (key, t) in fresh
            .tensors()
            .range(b.clone()..)
            .take_while(|(key, _)| key.starts_with(&b))
        {
            let zero = ["attn.out_proj.", "mlp.c_proj."]
                .iter()
                .any(|p| key[b.len()..].starts_with(p));
            out.insert(key.clone(), if zero { t.zeros_like()? } else { t.clone() });
        }
    }
    Ok(out)
}

/// A row-major matrix whose column `c` reads a copy of old input `cols[c]`: each row's weight
/// for an old input is divided among its copies, and noise that sums to zero over the copies
/// is added (so the row's output is unchanged while the copies' gradients differ).
fn share(v: &mut [f32], cols: &[usize], rng: &mut ChaCha8Rng) {
    let n = cols.len();
    let olds = cols.iter().max().map_or(0, |m| m + 1);
    let mut count = vec![0usize; olds];
    cols.iter().for_each(|&j| count[j] += 1);
    let std = COPY_NOISE / (n as f32).sqrt();
    let mut mean = vec![0f32; olds];
    for row in v.chunks_mut(n) {
        let noise = randn_vec(n, std, rng);
        mean.fill(0.0);
        for (c, &j) in cols.iter().enumerate() {
            mean[j] += noise[c] / count[j] as f32;
        }
        for (c, &j) in cols.iter().enumerate() {
            row[c] = row[c] / count[j] as f32 + noise[c] - mean[j];
        }
    }
}
