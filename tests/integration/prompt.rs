//! The prompt side through the public API: tokenizer file -> assembled prompt -> golden layout.

use std::path::Path;

use vima_harness::prompt::{
    assemble_prompt, observation_objects, PlaceholderType, PromptAsset, PromptAssets, PromptBatch,
    PromptItem, PromptTokenizer, RgbImage, SegmImage, TokenizerError, CROP_LEN,
};

const TINY: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/fixtures/tokenizer_tiny.json"
);

/// A 128x256 view: white background (segm 255) and one 20x10 object of id 0, like an
/// "object" prompt image.
fn object_view(x0: usize) -> (RgbImage, SegmImage) {
    let (h, w) = (128, 256);
    let mut rgb = vec![255u8; 3 * h * w];
    let mut segm = vec![255u8; h * w];
    for y in 50..60 {
        for x in x0..x0 + 20 {
            segm[y * w + x] = 0;
            for c in 0..3 {
                rgb[(c * h + y) * w + x] = 40 * (c as u8 + 1);
            }
        }
    }
    (
        RgbImage::from_chw(rgb, h, w).unwrap(),
        SegmImage::new(segm, h, w).unwrap(),
    )
}

fn object_asset(x0: usize) -> PromptAsset {
    let (rf, sf) = object_view(x0);
    let (rt, st) = object_view(x0 + 30);
    PromptAsset {
        rgb: [rf, rt],
        segm: [sf, st],
        obj_ids: vec![0],
        placeholder_type: PlaceholderType::Object,
    }
}

#[test]
fn tokenizer_flag_loads_and_reports_missing_files() {
    let t = PromptTokenizer::from_flag_or_env(Some(Path::new(TINY))).unwrap();
    assert_eq!(t.vocab_size(), 642);
    let missing = PromptTokenizer::from_file(Path::new(TINY).with_extension("missing"));
    assert!(matches!(missing, Err(TokenizerError::NotFound { .. })));
}

#[test]
fn visual_manipulation_prompt_end_to_end() {
    let t = PromptTokenizer::from_file(TINY).unwrap();
    let mut assets = PromptAssets::new();
    assets.insert("dragged_obj_1".into(), object_asset(10));
    assets.insert("base_obj".into(), object_asset(100));
    let prompts = [
        assemble_prompt(&t, "Put the {dragged_obj_1} into the {base_obj}.", &assets).unwrap(),
        assemble_prompt(&t, "Rotate the {dragged_obj_1} 90 degrees.", &assets).unwrap(),
    ];
    let b = PromptBatch::from_prompts(&prompts).unwrap();
    assert_eq!(b.types.len(), 2);
    assert_eq!(b.types[0].iter().filter(|t| **t == 1).count(), 2);
    assert_eq!(b.types[1].iter().filter(|t| **t == 1).count(), 1);
    for v in &b.images {
        assert_eq!(v.cropped_img_shape(), [3, 1, 3, 32, 32]);
        assert_eq!(v.mask, [true, true, true]);
        // x centre, y centre, h, w of a 20-wide, 10-tall object.
        assert_eq!(v.bbox[1..4], [54, 9, 19]);
    }
    // A 20x10 object padded to 20x20: rows 0..5 of the 20 are zero padding, so the top of the
    // 32x32 crop is black and its middle has the object's colour.
    let crop = &b.images[0].cropped_img[..CROP_LEN];
    assert_eq!(crop[0], 0);
    assert_eq!(crop[16 * 32 + 16], 40);
    assert!(matches!(prompts[0].items.last(), Some(PromptItem::Word(1))));
}

#[test]
fn observation_has_one_entry_per_episode_object() {
    let (rf, sf) = object_view(10);
    let (rt, st) = object_view(40);
    let o = observation_objects(&[rf, rt], &[sf, st], &[0, 5, 6]).unwrap();
    for v in &o.views {
        assert_eq!(v.mask, [true, false, false]);
        assert_eq!(v.bboxes[1], [0; 4]);
    }
}
