//! Gradient checks of every block on the prompt path: autograd's directional derivative
//! against a central finite difference. A fused op without backward (or a detached tensor)
//! shows up here as a zero or wrong gradient.

use super::checkpoint::load;
use super::nn::{cosine_last, log_softmax_last, quick_gelu, softmax_last, LayerNorm, RmsNorm};
use super::VimaPolicy;
use super::Weights;
use candle_core::{DType, Device, Tensor, Var};

/// The tiny policy in f64, so that finite differences are exact enough to be strict.
fn tiny() -> VimaPolicy {
    let p =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/policy_tiny.ckpt");
    let mut ck = load(&p).unwrap();
    ck.cfg.vit_heads = Some(2);
    let w64 = ck
        .weights
        .tensors()
        .iter()
        .map(|(k, t)| {
            let t = if t.dtype() == DType::F32 {
                t.to_dtype(DType::F64).unwrap()
            } else {
                t.clone()
            };
            (k.clone(), t)
        })
        .collect();
    VimaPolicy::load(&Weights::new(w64), ck.cfg, &Device::Cpu).unwrap()
}

pub(crate) fn randn(shape: &[usize], seed: u64) -> Tensor {
    super::random::randn(shape, 1.0, seed)
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
}

fn t64<const N: usize, const M: usize>(rows: [[f64; M]; N]) -> Tensor {
    Tensor::new(&rows, &Device::Cpu).unwrap()
}

/// Checks d/dx <f(x), r> along 3 random directions; `f` must be smooth near `x`.
pub(crate) fn check(name: &str, x: &Tensor, f: impl Fn(&Tensor) -> Tensor) {
    let r = randn(f(x).dims(), 99);
    let scalar = |t: &Tensor| -> f64 {
        (f(t) * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let var = Var::from_tensor(x).unwrap();
    let loss = (f(var.as_tensor()) * &r).unwrap().sum_all().unwrap();
    let g = loss
        .backward()
        .unwrap()
        .get(var.as_tensor())
        .cloned()
        .unwrap_or_else(|| panic!("{name}: no gradient"));
    for s in 0..3 {
        let v = randn(x.dims(), 1000 + s);
        let analytic = (&g * &v)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let eps = 1e-5;
        let xp = (x + (&v * eps).unwrap()).unwrap();
        let xm = (x - (&v * eps).unwrap()).unwrap();
        let numeric = (scalar(&xp) - scalar(&xm)) / (2.0 * eps);
        let tol = 1e-4 * analytic.abs().max(numeric.abs()).max(1e-3);
        assert!(
            (analytic - numeric).abs() <= tol,
            "{name}: autograd {analytic} vs finite difference {numeric}"
        );
        assert!(
            analytic.abs() > 1e-6,
            "{name}: zero gradient, the graph is cut"
        );
    }
}

#[test]
fn helpers_have_correct_gradients() {
    let x = randn(&[3, 5, 8], 1);
    let w = (randn(&[8], 2) + 1.0).unwrap();
    assert_eq!(x.dtype(), DType::F64);
    let b = randn(&[8], 3);
    check("layer_norm", &x, |t| {
        LayerNorm::new(w.clone(), b.clone(), 1e-5)
            .forward(t)
            .unwrap()
    });
    check("rms_norm", &x, |t| {
        RmsNorm::new(w.clone(), 1e-6).forward(t).unwrap()
    });
    check("softmax", &x, |t| softmax_last(t).unwrap());
    check("log_softmax", &x, |t| log_softmax_last(t).unwrap());
    check("quick_gelu", &x, |t| quick_gelu(t).unwrap());
    check("gelu_erf", &x, |t| t.gelu_erf().unwrap());
    let y = randn(&[3, 5, 8], 4);
    check("cosine", &x, |t| cosine_last(t, &y).unwrap());
}

#[test]
fn t5_encoder_has_correct_gradients() {
    let p = tiny();
    let d = p.t5.config.d_model;
    let x = randn(&[2, 7, d], 5);
    let mask = t64([[1., 1., 1., 1., 1., 1., 1.], [1., 1., 1., 1., 1., 0., 0.]]);
    check("t5_prompt_encoder", &x, |t| p.t5.forward(t, &mask).unwrap());
}

#[test]
fn decoder_blocks_have_correct_gradients() {
    let p = tiny();
    let e = p.cfg.embed_dim;
    let dev = Device::Cpu;
    let tokens = randn(&[1, 9, e], 6);
    let mask = t64([[1., 1., 0., 1., 1., 1., 1., 0., 1.]]);
    let pos = Tensor::new(&[[0u32, 1, 1, 2, 3, 4, 5, 5, 6]], &dev).unwrap();
    let prompt = randn(&[1, 6, e], 7);
    let pmask = t64([[1., 1., 1., 0., 1., 1.]]);
    let ppos = Tensor::new(&[[0u32, 1, 2, 2, 3, 4]], &dev).unwrap();
    let g = &p.xattn_gpt;
    // Gradient into the prompt (the attack's path) through every cross- and self-attention.
    check("xattn_gpt wrt prompt", &prompt, |t| {
        g.forward(&tokens, &mask, &pos, t, &pmask, &ppos)
            .unwrap()
            .hidden
    });
    check("xattn_gpt wrt sequence", &tokens, |t| {
        g.forward(t, &mask, &pos, &prompt, &pmask, &ppos)
            .unwrap()
            .hidden
    });
    for i in 0..g.n_layers {
        check(&format!("sattn_out.{i}"), &prompt, |t| {
            g.forward(&tokens, &mask, &pos, t, &pmask, &ppos)
                .unwrap()
                .sattn_out[i]
                .clone()
        });
        check(&format!("xattn_out.{i}"), &prompt, |t| {
            g.forward(&tokens, &mask, &pos, t, &pmask, &ppos)
                .unwrap()
                .xattn_out[i]
                .clone()
        });
    }
}

#[test]
fn action_heads_have_correct_gradients() {
    let p = tiny();
    let x = randn(&[2, p.cfg.embed_dim], 8);
    for h in 0..4 {
        check(&format!("action_decoder head {h}"), &x, |t| {
            let l = p.action_logits(t).unwrap();
            log_softmax_last(&Tensor::cat(&l[h], 1).unwrap()).unwrap()
        });
    }
}

/// The check itself can fail: candle's fused softmax has no backward and is caught.
#[test]
fn the_check_catches_a_fused_op_without_backward() {
    let x = randn(&[2, 3, 4], 11);
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        check("fused softmax", &x, |t| {
            (candle_nn::ops::softmax_last_dim(t).unwrap() + t).unwrap()
        })
    }));
    assert!(
        r.is_err(),
        "the fused softmax passed a gradient check it must fail"
    );
}
