//! The VIMA policy, one file per upstream component, names mirroring the state dict.

pub mod action_decoder;
pub mod action_embd;
pub mod checkpoint;
pub mod config;
pub mod error;
#[cfg(test)]
pub(crate) mod gradcheck;
pub mod nn;
pub mod obj_encoder;
pub mod pickle;
pub mod random;
pub mod t5_prompt_encoder;
pub mod vima_policy;
pub mod vit;
pub mod weights;
pub mod xattn_gpt;

pub use config::Cfg;
pub use error::{ModelError, Result};
pub use vima_policy::{
    DiscreteAction, EncodedObs, EncodedPrompt, PolicyOutput, PromptEmbedding, VimaPolicy,
};
pub use weights::Weights;
