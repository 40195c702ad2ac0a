//! Prompt and observation inputs of the policy: tokenizer, object crops, prompt assembly.
//!
//! The types here are plain data (no tensors) so that the env side, the attacks and the
//! model agree on one representation; `crate::model` turns batches of them into tensors.

/// Camera views, in the sorted order upstream iterates them.
pub const VIEWS: [&str; 2] = ["front", "top"];
/// Side of a square object crop.
pub const CROP_SIZE: usize = 32;
/// u8 values in one CHW crop.
pub const CROP_LEN: usize = 3 * CROP_SIZE * CROP_SIZE;

/// The objects of one image in one view: crops (CHW u8), bboxes `[x_center, y_center, h, w]`
/// and masks, all the same length.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ViewObjects {
    pub crops: Vec<Vec<u8>>,
    pub bboxes: Vec<[i64; 4]>,
    pub mask: Vec<bool>,
}

impl ViewObjects {
    pub fn len(&self) -> usize {
        self.mask.len()
    }
    pub fn is_empty(&self) -> bool {
        self.mask.is_empty()
    }
}

/// The objects of one image (a prompt image or an observation), per view in `VIEWS` order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Objects {
    pub views: [ViewObjects; 2],
}

/// One item of an assembled prompt.
#[derive(Debug, Clone, PartialEq)]
pub enum PromptItem {
    /// A word token id (T5 vocabulary, placeholders excluded).
    Word(u32),
    /// An image placeholder, replaced by its objects.
    Image(Objects),
}

/// An assembled multimodal prompt.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Prompt {
    pub items: Vec<PromptItem>,
}

pub mod assembly;
pub mod crop;
pub mod tokenizer;

pub use assembly::{
    assemble_prompt, assemble_tokens, flatten_objects, observation_objects, pad_prompt_images,
    AssemblyError, ObjectBatch, PlaceholderType, PromptAsset, PromptAssets, PromptBatch,
};
pub use crop::{extract_object, CropError, ObjectCrop, RgbImage, SegmImage};
pub use tokenizer::{
    train_unigram, PromptTokenizer, Token, TokenizerError, PLACEHOLDERS, TOKENIZER_ENV,
};
