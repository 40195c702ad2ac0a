//! `harness defend`: what a defence does to prompts (pass, rewrite or reject, and a
//! perplexity filter's statistic), for trying a config or a prefix by hand.

use super::{CliError, CliResult, EXIT_OK};
use crate::defense::{Decision, DefenseConfig};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct DefendArgs {
    /// Defence config (`defenses/*.toml`).
    #[arg(long)]
    pub config: PathBuf,
    /// Prompts (placeholders such as `{dragged_obj}` stand for images).
    #[arg(required = true)]
    pub prompts: Vec<String>,
}

pub fn run(a: &DefendArgs) -> CliResult<u8> {
    let usage = |e: crate::defense::DefenseError| CliError::Usage(e.to_string());
    let conf = DefenseConfig::load(&a.config).map_err(usage)?;
    // A perplexity filter is built (trained) once and serves as the defence too.
    let filter = match &conf {
        DefenseConfig::Perplexity(c) => {
            Some(crate::defense::perplexity::PerplexityFilter::build(c).map_err(usage)?)
        }
        _ => None,
    };
    let built;
    let defense: &dyn crate::defense::Defense = match &filter {
        Some(f) => f,
        None => {
            built = conf.build().map_err(usage)?;
            built.as_ref()
        }
    };
    for p in &a.prompts {
        let stat = filter
            .as_ref()
            .map(|f| {
                format!(
                    " (statistic {:.4}, threshold {:.4})",
                    f.statistic(p),
                    f.threshold
                )
            })
            .unwrap_or_default();
        match defense.apply(p, &[]).map_err(usage)? {
            Decision::Pass => outln!("pass{stat}: {p:?}"),
            Decision::Rewrite(t) => outln!("rewrite{stat}: {p:?} -> {t:?}"),
            Decision::Reject { reason } => outln!("reject{stat}: {p:?}: {reason}"),
        }
    }
    Ok(EXIT_OK)
}
