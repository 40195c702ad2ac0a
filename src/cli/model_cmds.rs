//! `harness convert` and `harness inspect`.

use super::{CliResult, ModelOpts, EXIT_OK};
use crate::model::checkpoint::{self, CfgOverrides, Format};
use crate::model::VimaPolicy;
use candle_core::Device;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct ConvertArgs {
    /// Input checkpoint (.ckpt or .safetensors).
    pub input: PathBuf,
    /// Output .safetensors file.
    #[arg(short, long)]
    pub output: PathBuf,
    #[command(flatten)]
    pub model: ModelOpts,
}

#[derive(Debug, clap::Args)]
pub struct InspectArgs {
    /// Checkpoint file (.ckpt or .safetensors).
    pub file: PathBuf,
    #[command(flatten)]
    pub model: ModelOpts,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn convert(a: &ConvertArgs) -> CliResult<u8> {
    let (_, ck) = checkpoint::load_policy(&a.input, &a.model.overrides())?;
    // Building the policy above proves the file is complete before anything is written.
    checkpoint::save_safetensors(&a.output, &ck.cfg, &ck.weights)?;
    eprintln!(
        "wrote {} ({} tensors, sha256 {})",
        a.output.display(),
        ck.weights.tensors().len(),
        crate::common::files::sha256_file(&a.output)?
    );
    Ok(EXIT_OK)
}

/// What `inspect` reports.
#[derive(Debug, serde::Serialize)]
pub struct Inspection {
    pub path: String,
    pub format: &'static str,
    pub sha256: String,
    pub cfg: crate::model::Cfg,
    pub t5: crate::model::t5_prompt_encoder::T5Config,
    pub vit: crate::model::vit::VitConfig,
    pub hidden_sizes: BTreeMap<&'static str, usize>,
    pub vocab_size: usize,
    pub stored_dtypes: BTreeMap<String, usize>,
    pub params_by_module: BTreeMap<String, usize>,
    pub params_total: usize,
}

pub fn inspection(path: &std::path::Path, ov: &CfgOverrides) -> CliResult<Inspection> {
    let mut ck = checkpoint::load(path)?;
    ov.apply(&mut ck.cfg);
    let p =
        VimaPolicy::load(&ck.weights, ck.cfg.clone(), &Device::Cpu).map_err(|e| e.in_file(path))?;
    let mut by_module = BTreeMap::new();
    for (k, t) in ck.weights.tensors() {
        if crate::model::weights::is_buffer_key(k) {
            continue;
        }
        let m = k.split('.').next().unwrap_or(k).to_string();
        *by_module.entry(m).or_insert(0) += t.elem_count();
    }
    let mut hidden = BTreeMap::new();
    hidden.insert("bbox_mlp_hidden", p.obj_encoder.bbox_hidden());
    hidden.insert("action_decoder_hidden", p.action_decoder.hidden);
    hidden.insert("xattn_gpt_ff", p.xattn_gpt.ff_dim);
    Ok(Inspection {
        path: path.display().to_string(),
        format: match ck.format {
            Format::LightningCkpt => "lightning-ckpt",
            Format::Safetensors => "safetensors",
        },
        sha256: ck.sha256.clone(),
        cfg: ck.cfg.clone(),
        t5: p.t5.config.clone(),
        vit: p.obj_encoder.vit.config.clone(),
        hidden_sizes: hidden,
        vocab_size: p.vocab_size(),
        stored_dtypes: ck.stored_dtypes.clone(),
        params_total: by_module.values().sum(),
        params_by_module: by_module,
    })
}

pub fn inspect(a: &InspectArgs) -> CliResult<u8> {
    let i = inspection(&a.file, &a.model.overrides())?;
    if a.json {
        outln!(
            "{}",
            serde_json::to_string_pretty(&i).expect("serialisable")
        );
        return Ok(EXIT_OK);
    }
    outln!("file       {}", i.path);
    outln!("format     {}", i.format);
    outln!("sha256     {}", i.sha256);
    outln!(
        "cfg        embed_dim {} xf_n_layers {} sattn_n_heads {} xattn_n_heads {}{}",
        i.cfg.embed_dim,
        i.cfg.xf_n_layers,
        i.cfg.sattn_n_heads,
        i.cfg.xattn_n_heads,
        i.cfg
            .vit_heads
            .map(|h| format!(" vit_heads {h}"))
            .unwrap_or_default()
    );
    outln!(
        "t5         d_model {} layers {} heads {} d_kv {} d_ff {} buckets {}",
        i.t5.d_model,
        i.t5.num_layers,
        i.t5.num_heads,
        i.t5.d_kv,
        i.t5.d_ff,
        i.t5.relative_attention_num_buckets
    );
    outln!(
        "vit        width {} layers {} heads {} patch {} output {}",
        i.vit.width,
        i.vit.layers,
        i.vit.heads,
        i.vit.patch_size,
        i.vit.output_dim
    );
    for (k, v) in &i.hidden_sizes {
        outln!("{k:<22} {v}");
    }
    outln!("vocab      {}", i.vocab_size);
    let dt: Vec<String> = i
        .stored_dtypes
        .iter()
        .map(|(k, v)| format!("{k} x{v}"))
        .collect();
    outln!("dtypes     {}", dt.join(", "));
    outln!("parameters {}", i.params_total);
    for (m, n) in &i.params_by_module {
        outln!("  {m:<30} {n:>12}");
    }
    Ok(EXIT_OK)
}
