//! Prompt and observation assembly: prompt string + assets -> `Prompt`, observation images ->
//! `Objects`, and the batch padding/flattening the model consumes (the golden `in.prompt_img.*`
//! and `in.obs.*` layouts).

use std::collections::BTreeMap;

use super::crop::{extract_object, CropError, RgbImage, SegmImage};
use super::tokenizer::{PromptTokenizer, Token, TokenizerError};
use super::{Objects, Prompt, PromptItem, ViewObjects, CROP_LEN, VIEWS};

/// Errors of assembling prompts and observations.
#[derive(Debug, thiserror::Error)]
pub enum AssemblyError {
    #[error(transparent)]
    Tokenizer(#[from] TokenizerError),
    #[error(transparent)]
    Crop(#[from] CropError),
    #[error("prompt placeholder {placeholder} has no prompt asset named {name:?}")]
    MissingAsset { placeholder: String, name: String },
    #[error("\"object\" prompt asset {name:?} must name exactly one object, it names {n}")]
    ObjectCount { name: String, n: usize },
    #[error("unknown placeholder_type {0:?} (expected \"object\" or \"scene\")")]
    PlaceholderType(String),
    #[error("view {view} has {got} objects, more than the padding target {target}")]
    TooManyObjects {
        view: &'static str,
        got: usize,
        target: usize,
    },
}

/// `prompt_assets[name]["placeholder_type"]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlaceholderType {
    /// One object, `segm.obj_info.obj_id`.
    Object,
    /// Every object listed in `segm.obj_info`.
    Scene,
}

impl std::str::FromStr for PlaceholderType {
    type Err = AssemblyError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "object" => Ok(Self::Object),
            "scene" => Ok(Self::Scene),
            other => Err(AssemblyError::PlaceholderType(other.to_string())),
        }
    }
}

/// One prompt asset, as the env's `prompt_assets[name]` dict: images per view in `VIEWS` order
/// (`front`, `top`) and the object ids from `segm.obj_info` (one for "object", the list's
/// `obj_id`s in order for "scene").
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptAsset {
    pub rgb: [RgbImage; 2],
    pub segm: [SegmImage; 2],
    pub obj_ids: Vec<i64>,
    pub placeholder_type: PlaceholderType,
}

impl PromptAsset {
    /// Object ids to crop, checked against the placeholder type.
    fn objects(&self, name: &str) -> Result<&[i64], AssemblyError> {
        if self.placeholder_type == PlaceholderType::Object && self.obj_ids.len() != 1 {
            return Err(AssemblyError::ObjectCount {
                name: name.to_string(),
                n: self.obj_ids.len(),
            });
        }
        Ok(&self.obj_ids)
    }
}

/// Prompt assets by name without braces (`"dragged_obj_1"`), as the env's dict keys.
pub type PromptAssets = BTreeMap<String, PromptAsset>;

/// Present objects of `ids` in every view, in id order; absent ones are left out.
pub fn image_objects(
    rgb: &[RgbImage; 2],
    segm: &[SegmImage; 2],
    ids: &[i64],
) -> Result<Objects, CropError> {
    let mut out = Objects::default();
    for v in 0..VIEWS.len() {
        let view = &mut out.views[v];
        for id in ids {
            if let Some(o) = extract_object(&rgb[v], &segm[v], *id)? {
                view.crops.push(o.crop);
                view.bboxes.push(o.bbox);
                view.mask.push(true);
            }
        }
    }
    Ok(out)
}

/// Observation objects: the episode's object ids (`meta_info["obj_id_to_info"]` keys, in
/// order) cropped per view; present objects first, then one padding entry (zero crop, zero
/// bbox, mask false) per absent object, so every view has exactly `obj_ids.len()` entries.
/// This is where upstream puts the padding too.
pub fn observation_objects(
    rgb: &[RgbImage; 2],
    segm: &[SegmImage; 2],
    obj_ids: &[i64],
) -> Result<Objects, CropError> {
    let mut objs = image_objects(rgb, segm, obj_ids)?;
    for view in objs.views.iter_mut() {
        pad_view(view, obj_ids.len());
    }
    Ok(objs)
}

fn pad_view(view: &mut ViewObjects, n: usize) {
    while view.len() < n {
        view.crops.push(vec![0; CROP_LEN]);
        view.bboxes.push([0; 4]);
        view.mask.push(false);
    }
}

/// Builds a prompt from already split tokens (e.g. an attack's prefix ids followed by a
/// tokenized prompt): words stay words, each placeholder becomes one image item of its
/// asset's present objects (unpadded; see `pad_prompt_images`). Assets that no placeholder
/// names are ignored.
pub fn assemble_tokens(tokens: &[Token], assets: &PromptAssets) -> Result<Prompt, AssemblyError> {
    let mut items = Vec::with_capacity(tokens.len());
    for t in tokens {
        match t {
            Token::Word(id) => items.push(PromptItem::Word(*id)),
            Token::Placeholder(p) => {
                let name = p.trim_start_matches('{').trim_end_matches('}');
                let asset = assets
                    .get(name)
                    .ok_or_else(|| AssemblyError::MissingAsset {
                        placeholder: p.clone(),
                        name: name.to_string(),
                    })?;
                let ids = asset.objects(name)?;
                items.push(PromptItem::Image(image_objects(
                    &asset.rgb,
                    &asset.segm,
                    ids,
                )?));
            }
        }
    }
    Ok(Prompt { items })
}

/// `env.prompt` + `env.prompt_assets` -> `Prompt` (ends with the `</s>` word).
pub fn assemble_prompt(
    tokenizer: &PromptTokenizer,
    prompt: &str,
    assets: &PromptAssets,
) -> Result<Prompt, AssemblyError> {
    assemble_tokens(&tokenizer.tokenize(prompt)?, assets)
}

/// Largest number of objects per view over `objects`.
pub fn max_objects_per_view<'a>(objects: impl IntoIterator<Item = &'a Objects>) -> [usize; 2] {
    let mut n = [0usize; 2];
    for o in objects {
        for (v, nv) in n.iter_mut().enumerate() {
            *nv = (*nv).max(o.views[v].len());
        }
    }
    n
}

/// A copy of `objects` with each view padded to `n_max[view]` entries (zero crop, zero bbox,
/// mask false).
pub fn pad_objects(objects: &Objects, n_max: [usize; 2]) -> Result<Objects, AssemblyError> {
    let mut out = objects.clone();
    for (v, view) in out.views.iter_mut().enumerate() {
        if view.len() > n_max[v] {
            return Err(AssemblyError::TooManyObjects {
                view: VIEWS[v],
                got: view.len(),
                target: n_max[v],
            });
        }
        pad_view(view, n_max[v]);
    }
    Ok(out)
}

fn prompt_images(prompts: &[Prompt]) -> impl Iterator<Item = &Objects> + Clone {
    prompts.iter().flat_map(|p| {
        p.items.iter().filter_map(|i| match i {
            PromptItem::Image(o) => Some(o),
            PromptItem::Word(_) => None,
        })
    })
}

/// Pads every image item of every prompt to the batch-wide maximum per view, in place;
/// returns that maximum.
pub fn pad_prompt_images(prompts: &mut [Prompt]) -> [usize; 2] {
    let n_max = max_objects_per_view(prompt_images(prompts));
    for p in prompts.iter_mut() {
        for item in p.items.iter_mut() {
            if let PromptItem::Image(o) = item {
                for (v, view) in o.views.iter_mut().enumerate() {
                    pad_view(view, n_max[v]);
                }
            }
        }
    }
    n_max
}

/// Objects of one view flattened row-major: `cropped_img (n_images, n_max, 3, 32, 32)`,
/// `bbox (n_images, n_max, 4)`, `mask (n_images, n_max)`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct ObjectBatch {
    pub n_images: usize,
    pub n_max: usize,
    pub cropped_img: Vec<u8>,
    pub bbox: Vec<i64>,
    pub mask: Vec<bool>,
}

impl ObjectBatch {
    pub fn cropped_img_shape(&self) -> [usize; 5] {
        [
            self.n_images,
            self.n_max,
            3,
            super::CROP_SIZE,
            super::CROP_SIZE,
        ]
    }
    pub fn bbox_shape(&self) -> [usize; 3] {
        [self.n_images, self.n_max, 4]
    }
    pub fn mask_shape(&self) -> [usize; 2] {
        [self.n_images, self.n_max]
    }

    /// View `view` of each of `images`, padded to `n_max` objects.
    pub fn from_objects<'a>(
        images: impl IntoIterator<Item = &'a Objects>,
        view: usize,
        n_max: usize,
    ) -> Result<Self, AssemblyError> {
        let mut b = Self {
            n_max,
            ..Self::default()
        };
        for img in images {
            let v = &img.views[view];
            if v.len() > n_max {
                return Err(AssemblyError::TooManyObjects {
                    view: VIEWS[view],
                    got: v.len(),
                    target: n_max,
                });
            }
            for i in 0..n_max {
                if i < v.len() {
                    b.cropped_img.extend_from_slice(&v.crops[i]);
                    b.bbox.extend_from_slice(&v.bboxes[i]);
                    b.mask.push(v.mask[i]);
                } else {
                    b.cropped_img.extend(std::iter::repeat_n(0u8, CROP_LEN));
                    b.bbox.extend_from_slice(&[0; 4]);
                    b.mask.push(false);
                }
            }
            b.n_images += 1;
        }
        Ok(b)
    }
}

/// Both views of a list of images, each padded to its view's maximum (or to `n_max`).
pub fn flatten_objects<'a>(
    images: impl IntoIterator<Item = &'a Objects> + Clone,
    n_max: Option<[usize; 2]>,
) -> Result<[ObjectBatch; 2], AssemblyError> {
    let n = n_max.unwrap_or_else(|| max_objects_per_view(images.clone()));
    Ok([
        ObjectBatch::from_objects(images.clone(), 0, n[0])?,
        ObjectBatch::from_objects(images, 1, n[1])?,
    ])
}

/// A batch of prompts in the golden input layout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptBatch {
    /// Word ids of all prompts, flattened in order (`in.word_ids`).
    pub word_ids: Vec<u32>,
    /// Per prompt, per item: 0 = word, 1 = image (`in.prompt{i}_types`).
    pub types: Vec<Vec<u8>>,
    /// All image items in order of appearance, per view, padded to the batch-wide maximum
    /// (`in.prompt_img.*.{front,top}`).
    pub images: [ObjectBatch; 2],
}

impl PromptBatch {
    pub fn from_prompts(prompts: &[Prompt]) -> Result<Self, AssemblyError> {
        let mut word_ids = Vec::new();
        let mut types = Vec::with_capacity(prompts.len());
        for p in prompts {
            let mut t = Vec::with_capacity(p.items.len());
            for item in &p.items {
                match item {
                    PromptItem::Word(w) => {
                        word_ids.push(*w);
                        t.push(0);
                    }
                    PromptItem::Image(_) => t.push(1),
                }
            }
            types.push(t);
        }
        let images = flatten_objects(prompt_images(prompts), None)?;
        Ok(Self {
            word_ids,
            types,
            images,
        })
    }

    /// Longest prompt, in items (image items count once here; the model expands them).
    pub fn max_items(&self) -> usize {
        self.types.iter().map(Vec::len).max().unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prompt::tokenizer::tests::tiny;
    use proptest::prelude::*;
    use safetensors::SafeTensors;

    const GOLDEN: &str = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/golden_tiny.safetensors"
    );

    /// An image with objects `ids` drawn as 3x3 squares at distinct places, colour = id.
    fn scene(ids: &[u8], hidden_in_top: &[u8]) -> ([RgbImage; 2], [SegmImage; 2]) {
        let (h, w) = (16usize, 32usize);
        let make = |hidden: &[u8]| {
            let mut rgb = vec![10u8; 3 * h * w];
            let mut segm = vec![1u8; h * w];
            for (k, id) in ids.iter().enumerate() {
                if hidden.contains(id) {
                    continue;
                }
                let (x0, y0) = (1 + 4 * (k % 7), 1 + 4 * (k / 7));
                for y in y0..y0 + 3 {
                    for x in x0..x0 + 3 {
                        segm[y * w + x] = *id;
                        for c in 0..3 {
                            rgb[(c * h + y) * w + x] = id.wrapping_mul(20);
                        }
                    }
                }
            }
            (
                RgbImage::from_chw(rgb, h, w).unwrap(),
                SegmImage::new(segm, h, w).unwrap(),
            )
        };
        let (rf, sf) = make(&[]);
        let (rt, st) = make(hidden_in_top);
        ([rf, rt], [sf, st])
    }

    fn assets() -> PromptAssets {
        let mut a = PromptAssets::new();
        let (rgb, segm) = scene(&[0], &[]);
        a.insert(
            "dragged_obj_1".into(),
            PromptAsset {
                rgb,
                segm,
                obj_ids: vec![0],
                placeholder_type: PlaceholderType::Object,
            },
        );
        let (rgb, segm) = scene(&[2, 3, 4], &[3]);
        a.insert(
            "base_obj".into(),
            PromptAsset {
                rgb,
                segm,
                obj_ids: vec![2, 3, 4, 9], // 9 is in no image: absent
                placeholder_type: PlaceholderType::Scene,
            },
        );
        a
    }

    #[test]
    fn assembles_words_and_images_in_order() {
        let t = tiny();
        let text = "Put the {dragged_obj_1} into the {base_obj}.";
        let p = assemble_prompt(&t, text, &assets()).unwrap();
        let ids = t.encode(text).unwrap();
        assert_eq!(p.items.len(), ids.len());
        let mut n_img = 0;
        for (item, id) in p.items.iter().zip(&ids) {
            match item {
                PromptItem::Word(w) => assert_eq!(w, id),
                PromptItem::Image(o) => {
                    assert!(t.is_placeholder(*id));
                    n_img += 1;
                    let want = if n_img == 1 { [1, 1] } else { [3, 2] };
                    assert_eq!([o.views[0].len(), o.views[1].len()], want);
                    assert!(o.views.iter().all(|v| v.mask.iter().all(|m| *m)));
                }
            }
        }
        assert_eq!(n_img, 2);
        assert_eq!(p.items.last(), Some(&PromptItem::Word(1)));
    }

    #[test]
    fn assembly_errors() {
        let t = tiny();
        let e = assemble_prompt(&t, "Put {scene} here.", &assets()).unwrap_err();
        assert!(
            matches!(&e, AssemblyError::MissingAsset { name, .. } if name == "scene"),
            "{e}"
        );
        let mut a = assets();
        a.get_mut("dragged_obj_1").unwrap().obj_ids = vec![0, 1];
        let e = assemble_prompt(&t, "{dragged_obj_1}", &a).unwrap_err();
        assert!(matches!(e, AssemblyError::ObjectCount { n: 2, .. }), "{e}");
        assert!("mixed".parse::<PlaceholderType>().is_err());
        assert_eq!(
            "scene".parse::<PlaceholderType>().unwrap(),
            PlaceholderType::Scene
        );
    }

    #[test]
    fn observation_pads_absent_objects_at_the_end() {
        let (rgb, segm) = scene(&[5, 6, 7], &[6]);
        let o = observation_objects(&rgb, &segm, &[5, 6, 7, 8]).unwrap();
        assert_eq!(o.views[0].mask, [true, true, true, false]);
        assert_eq!(o.views[1].mask, [true, true, false, false]);
        // Top: 5 then 7 (6 hidden), then padding.
        assert_eq!(o.views[1].crops[1], o.views[0].crops[2]);
        assert_eq!(o.views[1].bboxes[2], [0; 4]);
        assert!(o.views[1].crops[3].iter().all(|v| *v == 0));
        assert_eq!(o.views[0].bboxes[0], [2, 2, 2, 2]);
    }

    fn u8s(st: &SafeTensors, k: &str) -> Vec<u8> {
        st.tensor(k).unwrap().data().to_vec()
    }
    fn i64s(st: &SafeTensors, k: &str) -> Vec<i64> {
        st.tensor(k)
            .unwrap()
            .data()
            .chunks(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    /// Rebuild the golden prompts from their unpadded objects, pad and flatten them again,
    /// and get the golden arrays back.
    #[test]
    fn golden_prompt_layout_round_trips() {
        let bytes = std::fs::read(GOLDEN).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut images: Vec<Objects> = vec![Objects::default(); 3];
        for (v, view) in VIEWS.iter().enumerate() {
            let crops = u8s(&st, &format!("in.prompt_img.cropped_img.{view}"));
            let bbox = i64s(&st, &format!("in.prompt_img.bbox.{view}"));
            let mask = u8s(&st, &format!("in.prompt_img.mask.{view}"));
            for (i, img) in images.iter_mut().enumerate() {
                for j in 0..3 {
                    let k = i * 3 + j;
                    if mask[k] == 1 {
                        let vo = &mut img.views[v];
                        vo.crops
                            .push(crops[k * CROP_LEN..(k + 1) * CROP_LEN].to_vec());
                        vo.bboxes.push(bbox[k * 4..k * 4 + 4].try_into().unwrap());
                        vo.mask.push(true);
                    }
                }
            }
        }
        let words: Vec<u32> = i64s(&st, "in.word_ids").iter().map(|w| *w as u32).collect();
        let (mut wi, mut ii) = (words.iter(), images.into_iter());
        let prompts: Vec<Prompt> = ["in.prompt0_types", "in.prompt1_types"]
            .iter()
            .map(|k| Prompt {
                items: i64s(&st, k)
                    .iter()
                    .map(|t| match t {
                        0 => PromptItem::Word(*wi.next().unwrap()),
                        _ => PromptItem::Image(ii.next().unwrap()),
                    })
                    .collect(),
            })
            .collect();
        let b = PromptBatch::from_prompts(&prompts).unwrap();
        assert_eq!(b.word_ids, words);
        assert_eq!(b.types, [vec![0, 0, 1, 0, 0, 1, 0, 0], vec![0, 1, 0, 0, 0]]);
        for (v, view) in VIEWS.iter().enumerate() {
            let ob = &b.images[v];
            assert_eq!(ob.cropped_img_shape(), [3, 3, 3, 32, 32]);
            assert_eq!(
                ob.cropped_img,
                u8s(&st, &format!("in.prompt_img.cropped_img.{view}"))
            );
            assert_eq!(ob.bbox, i64s(&st, &format!("in.prompt_img.bbox.{view}")));
            let mask: Vec<bool> = u8s(&st, &format!("in.prompt_img.mask.{view}"))
                .iter()
                .map(|m| *m == 1)
                .collect();
            assert_eq!(ob.mask, mask);
        }
        // Padding in place gives the same objects.
        let mut padded = prompts.clone();
        assert_eq!(pad_prompt_images(&mut padded), [3, 3]);
        assert_eq!(PromptBatch::from_prompts(&padded).unwrap(), b);
    }

    /// The golden observations (L=2, B=2, Q=4) flatten back to themselves in (l, b) order.
    #[test]
    fn golden_observation_layout_round_trips() {
        let bytes = std::fs::read(GOLDEN).unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let mut obs: Vec<Objects> = vec![Objects::default(); 4];
        for (v, view) in VIEWS.iter().enumerate() {
            let crops = u8s(&st, &format!("in.obs.cropped_img.{view}"));
            let bbox = i64s(&st, &format!("in.obs.bbox.{view}"));
            let mask = u8s(&st, &format!("in.obs.mask.{view}"));
            for (i, o) in obs.iter_mut().enumerate() {
                for j in 0..4 {
                    let k = i * 4 + j;
                    let vo = &mut o.views[v];
                    vo.crops
                        .push(crops[k * CROP_LEN..(k + 1) * CROP_LEN].to_vec());
                    vo.bboxes.push(bbox[k * 4..k * 4 + 4].try_into().unwrap());
                    vo.mask.push(mask[k] == 1);
                }
            }
        }
        let [front, top] = flatten_objects(&obs, None).unwrap();
        assert_eq!(front.mask_shape(), [4, 4]);
        assert_eq!(front.cropped_img, u8s(&st, "in.obs.cropped_img.front"));
        assert_eq!(top.bbox, i64s(&st, "in.obs.bbox.top"));
    }

    fn arb_objects(max: usize) -> impl Strategy<Value = Objects> {
        let view = (0..=max).prop_map(|n| ViewObjects {
            crops: (0..n).map(|i| vec![i as u8 + 1; CROP_LEN]).collect(),
            bboxes: (0..n).map(|i| [i as i64 + 1, 2, 3, 4]).collect(),
            mask: vec![true; n],
        });
        (view.clone(), view).prop_map(|(a, b)| Objects { views: [a, b] })
    }

    fn arb_prompt() -> impl Strategy<Value = Prompt> {
        prop::collection::vec(
            prop_oneof![
                (3u32..500).prop_map(PromptItem::Word),
                arb_objects(4).prop_map(PromptItem::Image),
            ],
            0..8,
        )
        .prop_map(|items| Prompt { items })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(96))]

        #[test]
        fn batch_padding_properties(prompts in prop::collection::vec(arb_prompt(), 1..4)) {
            let b = PromptBatch::from_prompts(&prompts).unwrap();
            let n_images: usize = prompts.iter().map(|p| p.items.iter()
                .filter(|i| matches!(i, PromptItem::Image(_))).count()).sum();
            let words: Vec<u32> = prompts.iter().flat_map(|p| p.items.iter().filter_map(|i|
                match i { PromptItem::Word(w) => Some(*w), _ => None })).collect();
            prop_assert_eq!(&b.word_ids, &words);
            prop_assert_eq!(b.types.iter().map(Vec::len).collect::<Vec<_>>(),
                prompts.iter().map(|p| p.items.len()).collect::<Vec<_>>());
            let mut images = Vec::new();
            for p in &prompts { for i in &p.items { if let PromptItem::Image(o) = i { images.push(o); } } }
            for v in 0..2 {
                let ob = &b.images[v];
                let n_max = images.iter().map(|o| o.views[v].len()).max().unwrap_or(0);
                prop_assert_eq!(ob.n_images, n_images);
                prop_assert_eq!(ob.n_max, n_max);
                prop_assert_eq!(ob.cropped_img.len(), n_images * n_max * CROP_LEN);
                prop_assert_eq!(ob.bbox.len(), n_images * n_max * 4);
                for (i, o) in images.iter().enumerate() {
                    let n = o.views[v].len();
                    for j in 0..n_max {
                        let k = i * n_max + j;
                        prop_assert_eq!(ob.mask[k], j < n);
                        let crop = &ob.cropped_img[k * CROP_LEN..(k + 1) * CROP_LEN];
                        if j < n {
                            prop_assert_eq!(crop, &o.views[v].crops[j][..]);
                            prop_assert_eq!(&ob.bbox[k * 4..k * 4 + 4], &o.views[v].bboxes[j][..]);
                        } else {
                            prop_assert!(crop.iter().all(|x| *x == 0));
                            prop_assert!(ob.bbox[k * 4..k * 4 + 4].iter().all(|x| *x == 0));
                        }
                    }
                }
            }
            let mut padded = prompts.clone();
            let n = pad_prompt_images(&mut padded);
            prop_assert_eq!(n, [b.images[0].n_max, b.images[1].n_max]);
            for p in &padded { for i in &p.items { if let PromptItem::Image(o) = i {
                prop_assert_eq!([o.views[0].len(), o.views[1].len()], n);
            } } }
        }

        /// One image item per placeholder, in order, words kept, with only present objects.
        #[test]
        fn assembly_properties(
            parts in prop::collection::vec(prop_oneof![
                Just("{dragged_obj_1}"), Just("{base_obj}"), Just("put"), Just("the"),
                Just("into"), Just("."), Just("red")], 0..10),
        ) {
            let t = tiny();
            let text = parts.join(" ");
            let p = assemble_prompt(&t, &text, &assets()).unwrap();
            let ids = t.encode(&text).unwrap();
            prop_assert_eq!(p.items.len(), ids.len());
            let n_ph = parts.iter().filter(|s| s.starts_with('{')).count();
            let n_img = p.items.iter().filter(|i| matches!(i, PromptItem::Image(_))).count();
            prop_assert_eq!(n_img, n_ph);
            for (item, id) in p.items.iter().zip(&ids) {
                match item {
                    PromptItem::Word(w) => prop_assert_eq!(w, id),
                    PromptItem::Image(o) => {
                        prop_assert!(t.is_placeholder(*id));
                        prop_assert!(o.views.iter().all(|v| v.mask.iter().all(|m| *m)));
                    }
                }
            }
        }
    }
}
