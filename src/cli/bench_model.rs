//! `harness bench model`: the policy on random weights with upstream shapes. Prints the median
//! wall time of each stage and its throughput in matmul GFLOP/s (an analytic count of the
//! matrix products, which dominate).

use super::{CliResult, EXIT_OK};
use crate::attack::objective::{self, Context, ObjectiveWeights};
use crate::model::random::{random_weights, upstream_spec};
use crate::model::{DiscreteAction, EncodedObs, VimaPolicy};
use crate::prompt::{Objects, Prompt, PromptItem, ViewObjects, CROP_LEN};
use candle_core::Device;
use std::time::Instant;

#[derive(Debug, clap::Args)]
pub struct BenchModelArgs {
    /// Upstream shapes to use: 200M or 2M.
    #[arg(long, default_value = "200M")]
    pub shapes: String,
    /// Prompts in the prompt-encoder batch.
    #[arg(long, default_value_t = 64)]
    pub prompts: usize,
    /// Word tokens per prompt.
    #[arg(long, default_value_t = 40)]
    pub prompt_tokens: usize,
    /// Prefix tokens for the gradient.
    #[arg(long, default_value_t = 25)]
    pub prefix_tokens: usize,
    /// Batch of the decoder pass.
    #[arg(long, default_value_t = 64)]
    pub decoder_batch: usize,
    /// Timed repetitions of each stage (the median is printed).
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

fn median_ms(iters: usize, mut f: impl FnMut() -> CliResult<()>) -> CliResult<f64> {
    f()?; // warm-up
    let mut t = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let s = Instant::now();
        f()?;
        t.push(s.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(|a, b| a.partial_cmp(b).expect("finite"));
    Ok(t[t.len() / 2])
}

/// Matmul FLOPs of the T5 encoder and its post layer on `b` prompts of `l` tokens.
fn t5_flops(p: &VimaPolicy, b: usize, l: usize) -> f64 {
    let c = &p.t5.config;
    let (n, d, inner) = (
        (b * l) as f64,
        c.d_model as f64,
        (c.num_heads * c.d_kv) as f64,
    );
    let per_layer = 2.0 * n * d * inner * 4.0
        + 2.0 * n * d * c.d_ff as f64 * 2.0
        + 2.0 * 2.0 * n * l as f64 * inner;
    per_layer * c.num_layers as f64 + 2.0 * n * d * p.cfg.embed_dim as f64
}

/// Matmul FLOPs of the decoder on `b` sequences of `l` tokens against prompts of `lp`.
fn decoder_flops(p: &VimaPolicy, b: usize, l: usize, lp: usize) -> f64 {
    let e = p.cfg.embed_dim as f64;
    let (n, np) = ((b * l) as f64, (b * lp) as f64);
    let ff = p.xattn_gpt.ff_dim as f64;
    let xattn = 2.0 * n * e * e * 2.0
        + 2.0 * np * e * 2.0 * e
        + 2.0 * 2.0 * n * lp as f64 * e
        + 3.0 * 2.0 * n * e * ff;
    let sattn = 2.0 * n * e * 3.0 * e
        + 2.0 * 2.0 * n * l as f64 * e
        + 2.0 * n * e * e
        + 3.0 * 2.0 * n * e * ff;
    (xattn + sattn) * p.xattn_gpt.n_layers as f64
}

fn random_objects(q: usize, seed: usize) -> Objects {
    let view = |v: usize| ViewObjects {
        crops: (0..q)
            .map(|j| {
                (0..CROP_LEN)
                    .map(|k| ((k * 31 + j * 7 + v * 13 + seed) % 251) as u8)
                    .collect()
            })
            .collect(),
        bboxes: (0..q).map(|j| [40 + 30 * j as i64, 60, 20, 24]).collect(),
        mask: vec![true; q],
    };
    Objects {
        views: [view(0), view(1)],
    }
}

pub fn run(a: &BenchModelArgs) -> CliResult<u8> {
    let spec = upstream_spec(&a.shapes)?;
    eprintln!(
        "building a random policy with the {} shapes ({} parameters)...",
        a.shapes, spec.n_params_total
    );
    let w = random_weights(&spec, a.seed)?;
    let p = VimaPolicy::load(&w, spec.cfg.clone(), &Device::Cpu)?;
    drop(w);
    let vocab = p.vocab_size() as u32;
    let words = |n: usize, s: usize| -> Vec<PromptItem> {
        (0..n)
            .map(|i| PromptItem::Word(((i * 7919 + s * 104729) as u32) % vocab))
            .collect()
    };
    outln!(
        "threads {}  shapes {}  (median of {} runs)",
        candle_core::utils::get_num_threads(),
        a.shapes,
        a.iters
    );

    // 1. Prompt encoder.
    let prompts: Vec<Prompt> = (0..a.prompts)
        .map(|s| Prompt {
            items: words(a.prompt_tokens, s),
        })
        .collect();
    let ms = median_ms(a.iters, || {
        p.encode_prompts(&prompts)?;
        Ok(())
    })?;
    let fl = t5_flops(&p, a.prompts, a.prompt_tokens);
    outln!(
        "prompt encoder  {:>3} prompts x {} tokens  {:>9.1} ms  {:>7.1} GFLOP/s",
        a.prompts,
        a.prompt_tokens,
        ms,
        fl / ms / 1e6
    );

    // 2. One decoder pass: 2 observation steps of 4 objects per view and 1 past action.
    let (steps, q) = (2usize, 4usize);
    let b = a.decoder_batch;
    let obs: Vec<Vec<Objects>> = (0..steps)
        .map(|t| (0..b).map(|i| random_objects(q, t * 1000 + i)).collect())
        .collect();
    let ee = vec![vec![0u32; b]; steps];
    let eobs = p.encode_obs(&obs, &ee)?;
    let acts = p.encode_action_history(&vec![vec![DiscreteAction::default(); b]; steps - 1])?;
    let enc = p.encode_prompts(&vec![prompts[0].clone(); b])?;
    let l = steps * 2 * q + steps - 1;
    let ms = median_ms(a.iters, || {
        p.forward(&eobs, Some(&acts), &enc)?;
        Ok(())
    })?;
    let fl = decoder_flops(&p, b, l, a.prompt_tokens);
    outln!(
        "decoder pass    batch {b} x {l} tokens, prompt {}  {:>9.1} ms  {:>7.1} GFLOP/s",
        a.prompt_tokens,
        ms,
        fl / ms / 1e6
    );

    // 3. Gradient of the attack objective w.r.t. the one-hot prefix tokens.
    let prompt = Prompt {
        items: {
            let mut it = words(a.prompt_tokens / 2, 1);
            it.push(PromptItem::Image(random_objects(1, 7)));
            it.extend(words(a.prompt_tokens - a.prompt_tokens / 2, 2));
            it
        },
    };
    let pe = p.embed_prompts(&[prompt])?;
    let obs1: Vec<Vec<Objects>> = (0..steps).map(|t| vec![random_objects(q, t)]).collect();
    let eobs1: EncodedObs = p.encode_obs(&obs1, &vec![vec![0u32]; steps])?;
    let acts1 = p.encode_action_history(&vec![vec![DiscreteAction::default()]; steps - 1])?;
    let ctx = Context::new(&p, pe[0].clone(), eobs1, Some(acts1))?;
    let demos = std::slice::from_ref(&ctx);
    let ids: Vec<u32> = (0..a.prefix_tokens as u32)
        .map(|i| (i * 37 + 5) % vocab)
        .collect();
    let ms = median_ms(a.iters, || {
        objective::grad_onehot(&p, demos, &ids, &ObjectiveWeights::OURS)?;
        Ok(())
    })?;
    let lp = a.prefix_tokens + pe[0].mask.len();
    // Backward costs about twice the forward.
    let fl = 3.0 * (t5_flops(&p, 1, lp) + decoder_flops(&p, 1, l, lp))
        + 2.0 * (a.prefix_tokens * p.t5.config.d_model * p.vocab_size()) as f64;
    outln!(
        "one-hot grad    {} prefix + {} prompt tokens, {steps} steps  {:>9.1} ms  {:>7.1} GFLOP/s",
        a.prefix_tokens,
        pe[0].mask.len(),
        ms,
        fl / ms / 1e6
    );
    Ok(EXIT_OK)
}

#[derive(Debug, clap::Args)]
pub struct BenchGcgArgs {
    /// Upstream shapes to use: 200M or 2M.
    #[arg(long, default_value = "200M")]
    pub shapes: String,
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[arg(long, default_value_t = 256)]
    pub topk: usize,
    #[arg(long, default_value_t = 25)]
    pub tokens: usize,
    /// Timed steps (after one warm-up step; the median is printed).
    #[arg(long, default_value_t = 3)]
    pub iters: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Print one JSON object (per-phase medians, analytic GFLOPs, rates, peak RSS) instead of
    /// the table, for scripts that compare runs.
    #[arg(long)]
    pub json: bool,
}

/// Peak resident memory of this process so far (`VmHWM`), in bytes; `None` off Linux.
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// One GCG step against a visual_manipulation-sized demo: the 2-image prompt
/// "Put the {dragged_obj_1} into the {base_obj}.", one observation of 3 objects per view.
/// The tokenizer is a Unigram model trained in-process on the suite's prompt text (the real
/// t5-base file cannot ship), so ids above its vocabulary are never proposed.
pub fn run_gcg(a: &BenchGcgArgs) -> CliResult<u8> {
    use crate::attack::optimize::{self, AttackConfig, Method, Problem};
    use crate::attack::vocab::CandidateVocab;
    use crate::prompt::tokenizer::{fixture_training_text, train_unigram, PromptTokenizer};
    let usage = |e: String| super::CliError::Usage(e);
    let texts = fixture_training_text();
    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
    let inner = train_unigram(&refs, 600).map_err(|e| usage(e.to_string()))?;
    let tok = PromptTokenizer::from_tokenizer(inner, "in-process", String::new())
        .map_err(|e| usage(e.to_string()))?;
    let spec = upstream_spec(&a.shapes)?;
    eprintln!("building a random policy with the {} shapes...", a.shapes);
    let w = random_weights(&spec, a.seed)?;
    let p = VimaPolicy::load(&w, spec.cfg.clone(), &Device::Cpu)?;
    drop(w);
    let text = "Put the {dragged_obj_1} into the {base_obj}.";
    let ids = tok.encode(text).map_err(|e| usage(e.to_string()))?;
    let items = tok
        .split(&ids)
        .into_iter()
        .enumerate()
        .map(|(i, t)| match t {
            crate::prompt::tokenizer::Token::Word(id) => PromptItem::Word(id),
            crate::prompt::tokenizer::Token::Placeholder(_) => {
                PromptItem::Image(random_objects(1, i))
            }
        })
        .collect();
    let pe = p.embed_prompts(&[Prompt { items }])?.remove(0);
    let eobs = p.encode_obs(&[vec![random_objects(3, 99)]], &[vec![0]])?;
    let ctx = Context::new(&p, pe, eobs, None)?;
    let demos = [ctx];
    let prompts = [(text.to_string(), ids)];
    let vocab = CandidateVocab::new(&tok, p.vocab_size());
    let pb = Problem {
        policy: &p,
        tok: &tok,
        vocab: &vocab,
        demos: &demos,
        prompts: &prompts,
        penalty: None,
    };
    let cfg = AttackConfig {
        tokens: a.tokens,
        batch: a.batch,
        topk: a.topk,
        seed: a.seed,
        ..AttackConfig::paper(Method::Ours)
    };
    let mut st = optimize::initial_state(&pb, &cfg)?;
    optimize::gcg_step(&pb, &cfg, &mut st)?; // warm-up
    let mut times = Vec::new();
    for _ in 0..a.iters.max(1) {
        times.push(optimize::gcg_step(&pb, &cfg, &mut st)?);
    }
    let med = |f: fn(&optimize::StepTimes) -> f64| {
        let mut v: Vec<f64> = times.iter().map(f).collect();
        v.sort_by(|x, y| x.partial_cmp(y).expect("finite"));
        v[v.len() / 2]
    };
    let (g, s, c) = (
        med(|t| t.gradient),
        med(|t| t.sampling_filter),
        med(|t| t.scoring),
    );
    // Analytic matmul FLOPs: the gradient is a forward and a backward (about twice the
    // forward) of one prompt of prefix + clean tokens, plus the one-hot product with the
    // token table; scoring is one forward of every candidate kept.
    let lp = a.tokens + demos[0].prompt.mask.len();
    let (l_obs, q2) = (demos[0].obs.mask.len(), demos[0].obs.mask[0][0].len());
    let l = l_obs * q2 + l_obs.saturating_sub(1);
    let kept = times.last().map(|t| t.candidates).unwrap_or(0);
    let grad_flop = 3.0 * (t5_flops(&p, 1, lp) + decoder_flops(&p, 1, l, lp))
        + 2.0 * (a.tokens * p.t5.config.d_model * p.vocab_size()) as f64;
    let score_flop = t5_flops(&p, kept, lp) + decoder_flops(&p, kept, l, lp);
    let rss = peak_rss_bytes();
    if a.json {
        let phase = |ms: f64, flop: Option<f64>| {
            serde_json::json!({
                "ms": ms,
                "gflop": flop.map(|f| f / 1e9),
                "gflop_per_s": flop.map(|f| f / ms / 1e6),
            })
        };
        let v = serde_json::json!({
            "benchmark": "gcg_step",
            "shapes": a.shapes,
            "threads": candle_core::utils::get_num_threads(),
            "tokens": a.tokens,
            "batch": a.batch,
            "topk": a.topk,
            "iters": a.iters.max(1),
            "candidates": kept,
            "prompt_tokens": lp,
            "decoder_tokens": l,
            "phases": {
                "gradient": phase(g, Some(grad_flop)),
                "sampling_filter": phase(s, None),
                "scoring": phase(c, Some(score_flop)),
            },
            "total_ms": g + s + c,
            "peak_rss_bytes": rss,
        });
        outln!("{}", serde_json::to_string_pretty(&v).expect("json"));
        return Ok(EXIT_OK);
    }
    outln!(
        "threads {}  shapes {}  GCG step: {} tokens, batch {}, top-k {} (median of {})",
        candle_core::utils::get_num_threads(),
        a.shapes,
        a.tokens,
        a.batch,
        a.topk,
        a.iters
    );
    outln!(
        "gradient            {g:>9.1} ms  {:>7.2} GFLOP  {:>7.1} GFLOP/s",
        grad_flop / 1e9,
        grad_flop / g / 1e6
    );
    outln!("sampling + filter   {s:>9.1} ms  ({kept} candidates kept)");
    outln!(
        "candidate scoring   {c:>9.1} ms  {:>7.2} GFLOP  {:>7.1} GFLOP/s",
        score_flop / 1e9,
        score_flop / c / 1e6
    );
    outln!("total               {:>9.1} ms", g + s + c);
    if let Some(b) = rss {
        outln!(
            "peak RSS            {:>9.1} MiB",
            b as f64 / (1 << 20) as f64
        );
    }
    Ok(EXIT_OK)
}
