//! The policy config: the four fields released checkpoints carry, plus what the shapes say.

use super::error::{ModelError, Result};
use serde::{Deserialize, Serialize};

/// The `cfg` of a checkpoint. Released files carry only the first four fields; `vit_heads` is
/// hard-coded upstream (24 for the 768-wide ViT) and cannot be read off tensor shapes, so a
/// shrunk variant must state it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Cfg {
    pub embed_dim: usize,
    pub xf_n_layers: usize,
    pub sattn_n_heads: usize,
    pub xattn_n_heads: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vit_heads: Option<usize>,
}

/// Upstream's hard-coded ViT head count.
pub const UPSTREAM_VIT_HEADS: usize = 24;

impl Cfg {
    /// The ViT head count for a ViT of `width`: the cfg's, else upstream's 24 when it divides.
    pub fn vit_heads_for(&self, width: usize) -> Result<usize> {
        let h = match self.vit_heads {
            Some(h) => h,
            None if width.is_multiple_of(UPSTREAM_VIT_HEADS) => UPSTREAM_VIT_HEADS,
            None => {
                return Err(ModelError::Config(format!(
                    "the ViT is {width} wide, which upstream's 24 heads do not divide; \
                     give `vit_heads` in the cfg (harness convert --vit-heads N)"
                )))
            }
        };
        if h == 0 || !width.is_multiple_of(h) {
            return Err(ModelError::Config(format!(
                "vit_heads = {h} does not divide the ViT width {width}"
            )));
        }
        Ok(h)
    }

    pub fn validate(&self) -> Result<()> {
        let e = self.embed_dim;
        for (name, h) in [
            ("sattn_n_heads", self.sattn_n_heads),
            ("xattn_n_heads", self.xattn_n_heads),
        ] {
            if h == 0 || !e.is_multiple_of(h) {
                return Err(ModelError::Config(format!(
                    "{name} = {h} does not divide embed_dim = {e}"
                )));
            }
        }
        if self.xf_n_layers == 0 {
            return Err(ModelError::Config("xf_n_layers = 0".into()));
        }
        Ok(())
    }
}
