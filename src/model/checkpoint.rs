//! Checkpoint files: the released Lightning `.ckpt` (a zip with a pickle, read without running
//! any code) and our `.safetensors` (cfg in the metadata, memory-mapped).

use super::config::Cfg;
use super::error::{ModelError, Result};
use super::pickle::Pickle;
use super::vima_policy::is_unused_key;
use super::weights::Weights;
use candle_core::{DType, Device, Tensor};
use std::collections::{BTreeMap, HashMap};
use std::io::Read;
use std::path::{Path, PathBuf};

/// Prefix of every key in released checkpoints.
pub const KEY_PREFIX: &str = "policy.";
/// Metadata key holding the cfg as JSON in our safetensors files.
pub const META_CFG: &str = "vima_cfg";
/// Metadata key of the digest of every tensor (name, dtype, shape, bytes, in name order) that
/// the writer records and the loader checks: a flipped data bit is then an error, not a
/// silently different model. Files without it (older ones, other tools') load unchecked.
pub const META_DATA_SHA256: &str = "data_sha256";

/// One tensor's part of the digest [`META_DATA_SHA256`] holds (tensors taken in name order).
fn digest_tensor(
    h: &mut sha2::Sha256,
    name: &str,
    dtype: safetensors::Dtype,
    shape: &[usize],
    data: &[u8],
) {
    use sha2::Digest;
    h.update((name.len() as u64).to_le_bytes());
    h.update(name.as_bytes());
    h.update(format!("{dtype:?}").as_bytes());
    h.update((shape.len() as u64).to_le_bytes());
    for d in shape {
        h.update((*d as u64).to_le_bytes());
    }
    h.update((data.len() as u64).to_le_bytes());
    h.update(data);
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    LightningCkpt,
    Safetensors,
}

/// A loaded checkpoint: its cfg, its tensors (keys without `policy.`), where it came from.
pub struct Checkpoint {
    pub cfg: Cfg,
    pub weights: Weights,
    pub format: Format,
    pub path: PathBuf,
    /// How many tensors of each dtype the file stores (before conversion to f32).
    pub stored_dtypes: BTreeMap<String, usize>,
    /// sha256 (hex) of the bytes the tensors were read from, hashed through the same open
    /// file, so a file replaced after loading cannot pass for the one loaded.
    pub sha256: String,
}

/// sha256 (hex) of an open file from its start.
fn sha256_of(f: &mut std::fs::File, path: &Path) -> Result<String> {
    use sha2::Digest;
    use std::io::Seek;
    f.seek(std::io::SeekFrom::Start(0)).map_err(io_err(path))?;
    let mut h = sha2::Sha256::new();
    std::io::copy(f, &mut h).map_err(io_err(path))?;
    Ok(hex::encode(h.finalize()))
}

/// Overrides for what a file's cfg may lack (`vit_heads` of shrunk variants).
#[derive(Debug, Clone, Default)]
pub struct CfgOverrides {
    pub vit_heads: Option<usize>,
}

impl CfgOverrides {
    pub fn apply(&self, cfg: &mut Cfg) {
        if let Some(h) = self.vit_heads {
            cfg.vit_heads = Some(h);
        }
    }
}

/// The project's default checkpoint, relative to the repository root.
pub const DEFAULT_MODEL: &str = "models/policy.safetensors";

/// The checkpoint to use: `flag`, else the project's default one.
pub fn model_or_default(flag: Option<&Path>) -> Result<PathBuf> {
    match flag {
        Some(p) => Ok(p.to_path_buf()),
        None => crate::common::files::project_file(DEFAULT_MODEL).ok_or_else(|| {
            ModelError::Input(format!(
                "no model given and the default checkpoint {DEFAULT_MODEL} is missing (neither in \
                 the working directory nor in {})",
                env!("CARGO_MANIFEST_DIR")
            ))
        }),
    }
}

/// Load a checkpoint of either format and build the policy on the CPU.
pub fn load_policy(path: &Path, ov: &CfgOverrides) -> Result<(super::VimaPolicy, Checkpoint)> {
    let mut ck = load(path)?;
    ov.apply(&mut ck.cfg);
    let p = super::VimaPolicy::load(&ck.weights, ck.cfg.clone(), &Device::Cpu)
        .map_err(|e| e.in_file(path))?;
    Ok((p, ck))
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Tell the format from the first bytes (not the extension).
pub fn detect_format(path: &Path) -> Result<Format> {
    let mut f = std::fs::File::open(path).map_err(io_err(path))?;
    let mut head = [0u8; 9];
    let n = f.read(&mut head).map_err(io_err(path))?;
    if n >= 4 && head[..4] == *b"PK\x03\x04" {
        return Ok(Format::LightningCkpt);
    }
    if n == 9 && head[8] == b'{' {
        return Ok(Format::Safetensors);
    }
    let reason = if n == 0 {
        "the file is empty".to_string()
    } else if n >= 2 && head[0] == 0x80 {
        "a legacy (non-zip) torch pickle; re-save it with a torch >= 1.6".to_string()
    } else {
        "neither a zip-format torch checkpoint nor a safetensors file".to_string()
    };
    Err(ModelError::NotACheckpoint {
        path: path.to_path_buf(),
        reason,
    })
}

pub fn load(path: &Path) -> Result<Checkpoint> {
    match detect_format(path)? {
        Format::LightningCkpt => load_ckpt(path),
        Format::Safetensors => load_safetensors(path),
    }
    .map_err(|e| e.in_file(path))
}

fn strip_prefix(k: &str) -> String {
    k.strip_prefix(KEY_PREFIX).unwrap_or(k).to_string()
}

/// Float tensors become f32; integer buffers stay as they are; anything else is an error.
fn normalise(key: &str, t: Tensor) -> Result<Tensor> {
    let t = match t.dtype() {
        DType::F32 => t,
        DType::F16 | DType::BF16 | DType::F64 => t.to_dtype(DType::F32)?,
        DType::I64 | DType::U32 | DType::U8 => return Ok(t),
        other => {
            return Err(ModelError::UnsupportedDtype {
                key: key.to_string(),
                dtype: format!("{other:?}"),
            })
        }
    };
    let v = t.flatten_all()?.to_vec1::<f32>()?;
    let count = v.iter().filter(|x| !x.is_finite()).count();
    if count > 0 {
        return Err(ModelError::NonFinite {
            key: key.to_string(),
            count,
        });
    }
    Ok(t)
}

/// Read a zip checkpoint's `data.pkl` as data (no code runs; see [`super::pickle`]): the parsed
/// pickle and the archive's folder prefix (`NAME/` of `NAME/data.pkl`).
fn read_top_pickle(
    path: &Path,
    zip: &mut zip::ZipArchive<std::io::BufReader<std::fs::File>>,
) -> Result<(Pickle, String)> {
    let damaged = |reason: String| ModelError::Damaged {
        path: path.to_path_buf(),
        reason,
    };
    let mut data_pkl = None;
    for n in zip.file_names() {
        let n = n.map_err(|e| damaged(format!("zip entry name unreadable ({e})")))?;
        if n.ends_with("data.pkl") {
            data_pkl = Some(n.into_owned());
            break;
        }
    }
    let name = data_pkl.ok_or_else(|| ModelError::NotACheckpoint {
        path: path.to_path_buf(),
        reason: "the zip holds no data.pkl".into(),
    })?;
    let bytes = read_entry(path, zip, &name, super::pickle::MAX_PICKLE_BYTES)?;
    let pk = Pickle::parse(&bytes).map_err(|e| damaged(format!("{name}: {e}")))?;
    let prefix = name.strip_suffix("data.pkl").unwrap_or("").to_string();
    Ok((pk, prefix))
}

/// The bytes of one zip entry, refusing entries longer than `max` (declared or actual: a
/// compressed entry may lie about its size).
fn read_entry(
    path: &Path,
    zip: &mut zip::ZipArchive<std::io::BufReader<std::fs::File>>,
    name: &str,
    max: usize,
) -> Result<Vec<u8>> {
    let damaged = |reason: String| ModelError::Damaged {
        path: path.to_path_buf(),
        reason,
    };
    let entry = zip
        .by_name(name)
        .map_err(|e| damaged(format!("{name}: {e}")))?;
    let declared = entry.size();
    if declared > max as u64 {
        return Err(damaged(format!(
            "{name}: {declared} bytes, more than the {max} expected"
        )));
    }
    let mut bytes = Vec::with_capacity(declared as usize);
    entry
        .take(max as u64 + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| damaged(format!("{name}: {e}")))?;
    if bytes.len() > max {
        return Err(damaged(format!(
            "{name}: more than the {max} bytes expected"
        )));
    }
    Ok(bytes)
}

fn parse_cfg(pk: &Pickle, path: &Path) -> Result<Cfg> {
    let bad = |reason: String| ModelError::NotACheckpoint {
        path: path.to_path_buf(),
        reason,
    };
    if pk.dict_items(pk.root).is_none() {
        return Err(bad("the pickle is not a dict".into()));
    }
    let cfg = pk
        .dict_get(pk.root, "cfg")
        .ok_or_else(|| bad("no `cfg` entry".into()))?;
    let items = pk
        .dict_items(cfg)
        .ok_or_else(|| bad("`cfg` is not a dict".into()))?;
    let mut map = serde_json::Map::new();
    for &(k, v) in items {
        if let (Some(k), Some(i)) = (pk.str(k), pk.int(v)) {
            map.insert(k.to_string(), serde_json::Value::from(i));
        }
    }
    cfg_from_json(serde_json::Value::Object(map), path)
}

fn cfg_from_json(v: serde_json::Value, path: &Path) -> Result<Cfg> {
    // Released cfgs may carry extra fields; keep the ones we know.
    let mut v = v;
    if let serde_json::Value::Object(m) = &mut v {
        m.retain(|k, _| {
            matches!(
                k.as_str(),
                "embed_dim" | "xf_n_layers" | "sattn_n_heads" | "xattn_n_heads" | "vit_heads"
            )
        });
    }
    serde_json::from_value(v).map_err(|e| ModelError::NotACheckpoint {
        path: path.to_path_buf(),
        reason: format!("bad cfg: {e}"),
    })
}

/// A tensor as the pickle describes it: `torch._utils._rebuild_tensor_v2(storage, offset,
/// size, stride, ...)` on a persistent `('storage', torch.XStorage, key, location, numel)`.
struct TensorRef {
    storage_key: String,
    /// torch's storage class name (`FloatStorage`).
    storage: String,
    numel: usize,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

fn tensor_ref(pk: &Pickle, mut id: super::pickle::Id) -> std::result::Result<TensorRef, String> {
    // `_rebuild_parameter(tensor, requires_grad, hooks)` wraps a tensor once.
    if let Some((f, args)) = pk.call(id) {
        if f == "torch._utils._rebuild_parameter" {
            id = *args.first().ok_or("an empty _rebuild_parameter call")?;
        }
    }
    let (f, args) = pk.call(id).ok_or("not a tensor")?;
    if f != "torch._utils._rebuild_tensor_v2" && f != "torch._utils._rebuild_tensor" {
        return Err(format!("built by {f}, not by torch's tensor rebuild"));
    }
    let [storage, offset, size, stride, ..] = args else {
        return Err(format!(
            "{f} with {} arguments, expected at least 4",
            args.len()
        ));
    };
    let super::pickle::Value::PersId(pid) = pk.get(*storage) else {
        return Err("its storage is not a persistent reference".into());
    };
    let parts = pk
        .tuple(*pid)
        .ok_or("its storage reference is not a tuple")?;
    let [tag, class, key, _location, numel, ..] = parts else {
        return Err(format!(
            "a storage reference of {} fields, expected 5",
            parts.len()
        ));
    };
    if pk.str(*tag) != Some("storage") {
        return Err("a persistent reference that is not a storage".into());
    }
    let (module, storage) = pk
        .global(*class)
        .ok_or("a storage type that is not a class")?;
    if module != "torch" {
        return Err(format!("storage type {module}.{storage}"));
    }
    let nonneg = |id, what: &str| -> std::result::Result<usize, String> {
        pk.int(id)
            .and_then(|i| usize::try_from(i).ok())
            .ok_or_else(|| format!("{what} is not a non-negative integer"))
    };
    let dims = |id, what: &str| -> std::result::Result<Vec<usize>, String> {
        pk.int_tuple(id)
            .ok_or_else(|| format!("{what} is not a tuple of integers"))?
            .into_iter()
            .map(|i| usize::try_from(i).map_err(|_| format!("{what} has a negative entry")))
            .collect()
    };
    let r = TensorRef {
        storage_key: pk
            .str(*key)
            .ok_or("a storage key that is not a string")?
            .to_string(),
        storage: storage.to_string(),
        numel: nonneg(*numel, "the storage size")?,
        offset: nonneg(*offset, "the storage offset")?,
        size: dims(*size, "the size")?,
        stride: dims(*stride, "the stride")?,
    };
    if r.size.len() != r.stride.len() {
        return Err(format!(
            "size {:?} and stride {:?} of different ranks",
            r.size, r.stride
        ));
    }
    Ok(r)
}

/// The element type of a torch storage class: candle's dtype, the stored element's bytes.
fn storage_dtype(class: &str) -> Option<(DType, usize)> {
    Some(match class {
        "FloatStorage" => (DType::F32, 4),
        "HalfStorage" => (DType::F16, 2),
        "BFloat16Storage" => (DType::BF16, 2),
        "DoubleStorage" => (DType::F64, 8),
        "LongStorage" => (DType::I64, 8),
        "ByteStorage" | "BoolStorage" => (DType::U8, 1),
        _ => return None,
    })
}

/// Build the tensor `r` describes from its storage's bytes, gathering strided views.
fn tensor_from_storage(r: &TensorRef, bytes: &[u8]) -> std::result::Result<Tensor, String> {
    let (dtype, el) = storage_dtype(&r.storage).ok_or("unsupported storage type")?;
    let have = bytes.len() / el;
    if !bytes.len().is_multiple_of(el) || have < r.numel {
        return Err(format!(
            "its storage has {} bytes, fewer than {} {}-byte elements",
            bytes.len(),
            r.numel,
            el
        ));
    }
    let count = r
        .size
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("a size whose product overflows")?;
    let mut out = Vec::with_capacity(count.saturating_mul(el).min(bytes.len()));
    if count > 0 {
        // The largest element index the view touches must lie inside the storage.
        let last = r
            .size
            .iter()
            .zip(&r.stride)
            .try_fold(r.offset, |a, (&d, &s)| {
                (d - 1).checked_mul(s).and_then(|x| a.checked_add(x))
            })
            .ok_or("a view whose extent overflows")?;
        if last >= r.numel {
            return Err(format!(
                "a view reaching element {last} of a storage of {}",
                r.numel
            ));
        }
        let contiguous = {
            let mut want = 1usize;
            let mut ok = true;
            for (&d, &s) in r.size.iter().zip(&r.stride).rev() {
                if d != 1 && s != want {
                    ok = false;
                }
                want = want.saturating_mul(d);
            }
            ok
        };
        if contiguous {
            out.extend_from_slice(&bytes[r.offset * el..(r.offset + count) * el]);
        } else {
            let mut idx = vec![0usize; r.size.len()];
            for _ in 0..count {
                let at = r.offset + idx.iter().zip(&r.stride).map(|(i, s)| i * s).sum::<usize>();
                out.extend_from_slice(&bytes[at * el..(at + 1) * el]);
                for d in (0..idx.len()).rev() {
                    idx[d] += 1;
                    if idx[d] < r.size[d] {
                        break;
                    }
                    idx[d] = 0;
                }
            }
        }
    }
    Tensor::from_raw_buffer(&out, dtype, &r.size, &Device::Cpu).map_err(|e| e.to_string())
}

fn load_ckpt(path: &Path) -> Result<Checkpoint> {
    let damaged = |reason: String| ModelError::Damaged {
        path: path.to_path_buf(),
        reason,
    };
    let file = std::fs::File::open(path).map_err(io_err(path))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| damaged(format!("zip archive unreadable ({e})")))?;
    let (pk, prefix) = read_top_pickle(path, &mut zip)?;
    let cfg = parse_cfg(&pk, path)?;
    if let Ok(order) = read_entry(path, &mut zip, &format!("{prefix}byteorder"), 16) {
        if order.trim_ascii() != b"little" {
            return Err(ModelError::NotACheckpoint {
                path: path.to_path_buf(),
                reason: format!(
                    "stored {} endian; only little-endian checkpoints are read",
                    String::from_utf8_lossy(&order)
                ),
            });
        }
    }
    let sd = pk
        .dict_get(pk.root, "state_dict")
        .ok_or_else(|| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: "no `state_dict` entry".into(),
        })?;
    let items = pk
        .dict_items(sd)
        .ok_or_else(|| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: "`state_dict` is not a dict".into(),
        })?;
    let mut refs = BTreeMap::new();
    for &(k, v) in items {
        let name = pk.str(k).ok_or_else(|| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: "`state_dict` has a key that is not a string".into(),
        })?;
        let r = tensor_ref(&pk, v).map_err(|e| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: format!("`state_dict` entry `{name}`: {e}"),
        })?;
        refs.insert(name.to_string(), r);
    }
    if refs.is_empty() {
        return Err(ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: "`state_dict` holds no tensors".into(),
        });
    }
    let mut tensors = BTreeMap::new();
    let mut stored_dtypes = BTreeMap::new();
    for (name, r) in &refs {
        let key = strip_prefix(name);
        if is_unused_key(&key) {
            continue; // the tied T5 token table is never read; skip 2 x 98 MB for t5-base
        }
        let Some((dtype, el)) = storage_dtype(&r.storage) else {
            return Err(ModelError::UnsupportedDtype {
                key: key.clone(),
                dtype: format!("torch.{}", r.storage),
            });
        };
        *stored_dtypes.entry(format!("{dtype:?}")).or_insert(0) += 1;
        let entry = format!("{prefix}data/{}", r.storage_key);
        let max = r
            .numel
            .checked_mul(el)
            .ok_or_else(|| damaged(format!("tensor `{name}`: a storage size that overflows")))?;
        let bytes = read_entry(path, &mut zip, &entry, max)?;
        let t =
            tensor_from_storage(r, &bytes).map_err(|e| damaged(format!("tensor `{name}`: {e}")))?;
        tensors.insert(key.clone(), normalise(&key, t)?);
    }
    let sha256 = sha256_of(zip.into_inner().get_mut(), path)?;
    Ok(Checkpoint {
        cfg,
        weights: Weights::new(tensors),
        format: Format::LightningCkpt,
        path: path.to_path_buf(),
        stored_dtypes,
        sha256,
    })
}

fn st_dtype(d: safetensors::Dtype) -> Option<DType> {
    use safetensors::Dtype as S;
    Some(match d {
        S::F32 => DType::F32,
        S::F16 => DType::F16,
        S::BF16 => DType::BF16,
        S::F64 => DType::F64,
        S::I64 => DType::I64,
        S::U32 => DType::U32,
        S::U8 => DType::U8,
        _ => return None,
    })
}

fn load_safetensors(path: &Path) -> Result<Checkpoint> {
    use std::os::unix::fs::FileExt;
    let mut file = std::fs::File::open(path).map_err(io_err(path))?;
    // The map serves the header and its validation only: tensor data is read with pread into
    // one transient buffer per tensor, so the file's pages never count in our resident memory
    // beside the weights (the map touched every page: 2x the weights at 200M).
    // SAFETY: the map is read-only, only the header is read from it, and it is dropped before
    // this function returns.
    let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(io_err(path))?;
    let damaged = |reason: String| ModelError::Damaged {
        path: path.to_path_buf(),
        reason,
    };
    let (n, meta) =
        safetensors::SafeTensors::read_metadata(&mmap).map_err(|e| damaged(format!("{e:?}")))?;
    drop(mmap);
    let cfg_json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_CFG))
        .ok_or_else(|| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: format!(
                "no `{META_CFG}` in the safetensors metadata (convert it with `harness convert`)"
            ),
        })?;
    let cfg_v: serde_json::Value =
        serde_json::from_str(cfg_json).map_err(|e| ModelError::NotACheckpoint {
            path: path.to_path_buf(),
            reason: format!("`{META_CFG}` is not JSON: {e}"),
        })?;
    let cfg = cfg_from_json(cfg_v, path)?;
    let want = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_DATA_SHA256))
        .cloned();
    let mut digest = want.as_ref().map(|_| {
        use sha2::Digest;
        sha2::Sha256::new()
    });
    let base = (8 + n) as u64;
    let infos = meta.tensors();
    let mut names: Vec<&String> = infos.keys().collect();
    names.sort();
    let mut tensors = BTreeMap::new();
    let mut stored_dtypes = BTreeMap::new();
    for name in names {
        let info = infos[name];
        let key = strip_prefix(name);
        let unused = is_unused_key(&key);
        if unused && digest.is_none() {
            continue;
        }
        // `read_metadata` checked the offsets against the file and the shapes and dtypes.
        let (a, b) = info.data_offsets;
        let mut buf = vec![0u8; b - a];
        file.read_exact_at(&mut buf, base + a as u64)
            .map_err(io_err(path))?;
        if let Some(h) = digest.as_mut() {
            digest_tensor(h, name, info.dtype, &info.shape, &buf);
        }
        if unused {
            continue;
        }
        let dtype = st_dtype(info.dtype).ok_or_else(|| ModelError::UnsupportedDtype {
            key: key.clone(),
            dtype: format!("{:?}", info.dtype),
        })?;
        *stored_dtypes.entry(format!("{dtype:?}")).or_insert(0) += 1;
        let t = Tensor::from_raw_buffer(&buf, dtype, &info.shape, &Device::Cpu)?;
        drop(buf);
        tensors.insert(key.clone(), normalise(&key, t)?);
    }
    if let (Some(want), Some(h)) = (want, digest) {
        use sha2::Digest;
        let found = hex::encode(h.finalize());
        if found != want {
            return Err(damaged(format!(
                "its tensors no longer match the digest recorded when it was written \
                 ({META_DATA_SHA256} {want}, the data hashes to {found}): a changed byte"
            )));
        }
    }
    // The file's digest through the same open file (read, not mapped).
    let sha256 = sha256_of(&mut file, path)?;
    Ok(Checkpoint {
        cfg,
        weights: Weights::new(tensors),
        format: Format::Safetensors,
        path: path.to_path_buf(),
        stored_dtypes,
        sha256,
    })
}

/// Read a safetensors file whose metadata key `key` holds JSON of type `T` (demos, training
/// states): the file's bytes and the parsed value. `what` names the kind of file in errors.
pub fn read_json_meta<T: serde::de::DeserializeOwned>(
    path: &Path,
    key: &str,
    what: &str,
) -> Result<(Vec<u8>, T)> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let bad = |reason: String| ModelError::NotA {
        path: path.to_path_buf(),
        what: what.to_string(),
        reason,
    };
    let (_, m) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| bad(format!("not a safetensors file ({e:?})")))?;
    let json = m
        .metadata()
        .as_ref()
        .and_then(|m| m.get(key))
        .ok_or_else(|| bad(format!("no `{key}` metadata")))?;
    let v = serde_json::from_str(json).map_err(|e| bad(format!("bad `{key}` metadata: {e}")))?;
    Ok((bytes, v))
}

/// A tensor as raw little-endian bytes for the safetensors writer.
struct RawView {
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl safetensors::View for RawView {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

fn raw_view(t: &Tensor) -> Result<RawView> {
    let t = t.flatten_all()?;
    let (dtype, data) = match t.dtype() {
        DType::F32 => (
            safetensors::Dtype::F32,
            t.to_vec1::<f32>()?
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect(),
        ),
        DType::I64 => (
            safetensors::Dtype::I64,
            t.to_vec1::<i64>()?
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect(),
        ),
        DType::U32 => (
            safetensors::Dtype::U32,
            t.to_vec1::<u32>()?
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect(),
        ),
        DType::U8 => (safetensors::Dtype::U8, t.to_vec1::<u8>()?),
        other => {
            return Err(ModelError::Input(format!("cannot write dtype {other:?}")));
        }
    };
    Ok(RawView {
        dtype,
        shape: Vec::new(),
        data,
    })
}

/// Sort the keys of a serialised safetensors header in place: the writer emits the metadata
/// map in hash order, which would make equal files differ in bytes. Same content, same length.
fn canonical_header(bytes: &mut [u8]) -> std::result::Result<(), String> {
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
    let text = std::str::from_utf8(&bytes[8..8 + n]).map_err(|e| e.to_string())?;
    let v: serde_json::Value = serde_json::from_str(text.trim_end()).map_err(|e| e.to_string())?;
    let mut canon = serde_json::to_string(&v).expect("json serialises");
    if canon.len() > n {
        return Err("header grew when sorted".into());
    }
    while canon.len() < n {
        canon.push(' ');
    }
    bytes[8..8 + n].copy_from_slice(canon.as_bytes());
    Ok(())
}

/// A tensor whose bytes are made when the writer asks for them, so a file is written one
/// tensor at a time (`convert` at 200M held three copies of the weights otherwise).
struct LazyView<'a> {
    t: &'a Tensor,
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
    len: usize,
}

impl<'a> LazyView<'a> {
    fn new(t: &'a Tensor) -> Result<Self> {
        let (dtype, size) = match t.dtype() {
            DType::F32 => (safetensors::Dtype::F32, 4),
            DType::I64 => (safetensors::Dtype::I64, 8),
            DType::U32 => (safetensors::Dtype::U32, 4),
            DType::U8 => (safetensors::Dtype::U8, 1),
            other => return Err(ModelError::Input(format!("cannot write dtype {other:?}"))),
        };
        Ok(Self {
            t,
            dtype,
            shape: t.dims().to_vec(),
            len: t.elem_count() * size,
        })
    }

    fn bytes(&self) -> Result<Vec<u8>> {
        Ok(raw_view(self.t)?.data)
    }
}

impl safetensors::View for LazyView<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        // The dtype was checked in `new`, and a CPU tensor's values can always be read.
        std::borrow::Cow::Owned(self.bytes().expect("a checked CPU tensor reads back"))
    }
    fn data_len(&self) -> usize {
        self.len
    }
}

/// Write tensors (with their real shapes) and optional metadata to a safetensors file:
/// byte-identical for equal contents, atomic (temp file, synced, renamed), so a kill never
/// leaves half a file, and streamed: one tensor's bytes in memory at a time.
pub fn write_safetensors(
    path: &Path,
    tensors: &BTreeMap<String, Tensor>,
    metadata: Option<HashMap<String, String>>,
) -> Result<()> {
    let other = |e: String| ModelError::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let mut views = Vec::with_capacity(tensors.len());
    for (k, t) in tensors {
        views.push((k.clone(), LazyView::new(t)?));
    }
    // The data digest first, one tensor at a time, in name order.
    let digest = {
        use sha2::Digest;
        let mut h = sha2::Sha256::new();
        for (k, v) in &views {
            digest_tensor(&mut h, k, v.dtype, &v.shape, &v.bytes()?);
        }
        hex::encode(h.finalize())
    };
    let mut metadata = metadata.unwrap_or_default();
    metadata.insert(META_DATA_SHA256.to_string(), digest);
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    let tmp = std::path::PathBuf::from(tmp);
    let written = (|| -> Result<()> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        }
        safetensors::serialize_to_file(views, Some(metadata), &tmp)
            .map_err(|e| other(format!("{e:?}")))?;
        // The writer emits the metadata map in hash order: sort the header in place (same
        // length), so equal contents give equal bytes.
        use std::io::{Seek, Write};
        let mut f = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&tmp)
            .map_err(io_err(&tmp))?;
        let mut len = [0u8; 8];
        f.read_exact(&mut len).map_err(io_err(&tmp))?;
        let n = u64::from_le_bytes(len) as usize;
        let mut head = vec![0u8; 8 + n];
        head[..8].copy_from_slice(&len);
        f.read_exact(&mut head[8..]).map_err(io_err(&tmp))?;
        canonical_header(&mut head).map_err(other)?;
        f.seek(std::io::SeekFrom::Start(0)).map_err(io_err(&tmp))?;
        f.write_all(&head).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
        std::fs::rename(&tmp, path).map_err(io_err(path))?;
        Ok(())
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Save a checkpoint as safetensors in the upstream key layout (`policy.` prefix), cfg in the
/// metadata.
pub fn save_safetensors(path: &Path, cfg: &Cfg, weights: &Weights) -> Result<()> {
    let tensors: BTreeMap<String, Tensor> = weights
        .tensors()
        .iter()
        .map(|(k, t)| (format!("{KEY_PREFIX}{k}"), t.clone()))
        .collect();
    let mut meta = HashMap::new();
    meta.insert(
        META_CFG.to_string(),
        serde_json::to_string(cfg).expect("cfg serialises"),
    );
    meta.insert("format".into(), "vima-harness/1".into());
    write_safetensors(path, &tensors, Some(meta))
}
