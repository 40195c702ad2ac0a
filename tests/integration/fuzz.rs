//! Fuzz targets for every reader of untrusted bytes: the pickle reader, the checkpoint loaders
//! (a torch zip and a safetensors file), the suite, frozen-prefix and defence TOML parsers and
//! the journal reader. Each runs seeded mutations of a small corpus (bit flips, byte sets,
//! insertions, deletions, duplicated spans, splices between corpus entries) for a bounded
//! time, `HARNESS_FUZZ_SECS` seconds (default 2), and must return `Ok` or `Err` on every
//! input: a panic fails the test and leaves the input in `target/fuzz-crashes/`. The seed is
//! `HARNESS_FUZZ_SEED` (default 0), so a failure reproduces.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

fn budget() -> Duration {
    let s = std::env::var("HARNESS_FUZZ_SECS")
        .ok()
        .and_then(|s| s.parse::<f64>().ok())
        .filter(|s| s.is_finite() && *s >= 0.0)
        .unwrap_or(2.0);
    Duration::from_secs_f64(s)
}

fn seed() -> u64 {
    std::env::var("HARNESS_FUZZ_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0)
}

/// Bytes that matter to the formats: pickle opcodes and lengths, TOML and JSON syntax.
const INTERESTING: &[u8] = b"\x00\x01\x7f\x80\xff()[]{}.=\"'\n,:#tRbQhqjJKMXue]}0123456789-+naif";

fn mutate(rng: &mut ChaCha8Rng, corpus: &[Vec<u8>]) -> Vec<u8> {
    let mut v = corpus[rng.random_range(0..corpus.len())].clone();
    for _ in 0..rng.random_range(1..=8) {
        let n = v.len();
        match rng.random_range(0..7) {
            0 if n > 0 => {
                let i = rng.random_range(0..n);
                v[i] ^= 1 << rng.random_range(0..8);
            }
            1 if n > 0 => {
                let i = rng.random_range(0..n);
                v[i] = INTERESTING[rng.random_range(0..INTERESTING.len())];
            }
            2 => {
                let i = rng.random_range(0..=n);
                let k = rng.random_range(1..=8);
                let ins: Vec<u8> = (0..k)
                    .map(|_| INTERESTING[rng.random_range(0..INTERESTING.len())])
                    .collect();
                v.splice(i..i, ins);
            }
            3 if n > 0 => {
                let i = rng.random_range(0..n);
                let j = (i + rng.random_range(1..=16)).min(n);
                v.drain(i..j);
            }
            4 if n > 0 => {
                // Repeat a span: nesting and memo patterns.
                let i = rng.random_range(0..n);
                let j = (i + rng.random_range(1..=32)).min(n);
                let span = v[i..j].to_vec();
                for _ in 0..rng.random_range(1..=64) {
                    v.splice(i..i, span.iter().copied());
                }
            }
            5 => {
                let other = &corpus[rng.random_range(0..corpus.len())];
                if !other.is_empty() && n > 0 {
                    let i = rng.random_range(0..n);
                    let j = rng.random_range(0..other.len());
                    v.truncate(i);
                    v.extend_from_slice(&other[j..]);
                }
            }
            _ if n > 0 => {
                v.truncate(rng.random_range(0..n));
            }
            _ => {}
        }
    }
    v
}

/// Run `target` on mutations of `corpus` for the budget; returns the executions.
fn fuzz(name: &str, corpus: &[Vec<u8>], target: impl Fn(&[u8])) -> u64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed());
    let deadline = Instant::now() + budget();
    // The corpus itself first, then mutations; at least a few inputs even with budget 0.
    let mut execs = 0u64;
    loop {
        let input = if (execs as usize) < corpus.len() {
            corpus[execs as usize].clone()
        } else {
            mutate(&mut rng, corpus)
        };
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| target(&input)));
        if r.is_err() {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/fuzz-crashes");
            std::fs::create_dir_all(&dir).unwrap();
            let f = dir.join(format!("{name}-{execs}"));
            std::fs::write(&f, &input).unwrap();
            panic!("fuzz target `{name}` panicked on {}", f.display());
        }
        execs += 1;
        if execs >= 16 && Instant::now() >= deadline {
            break;
        }
    }
    println!("fuzz target `{name}`: {execs} executions");
    execs
}

fn repo(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn read(rel: &str) -> Vec<u8> {
    std::fs::read(repo(rel)).unwrap()
}

fn zip_entry(path: &Path, suffix: &str) -> Vec<u8> {
    let mut z = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    let name = z
        .file_names()
        .map(|n| n.unwrap().into_owned())
        .find(|n| n.ends_with(suffix))
        .unwrap();
    let mut v = Vec::new();
    std::io::Read::read_to_end(&mut z.by_name(&name).unwrap(), &mut v).unwrap();
    v
}

#[test]
fn fuzz_the_pickle_reader() {
    let corpus = vec![
        zip_entry(&repo("tests/fixtures/policy_tiny.ckpt"), "data.pkl"),
        vec![
            0x80, 2, b'}', b'(', b'X', 1, 0, 0, 0, b'a', b']', b'u', b'.',
        ],
    ];
    fuzz("pickle", &corpus, |b| {
        if let Ok(p) = vima_harness::model::pickle::Pickle::parse(b) {
            let _ = p.dict_get(p.root, "state_dict");
        }
    });
}

/// A small zip checkpoint around `pkl`, with one 16-byte storage `0`.
fn small_ckpt(path: &Path, pkl: &[u8]) {
    let mut z = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opt =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("m/data.pkl", opt).unwrap();
    z.write_all(pkl).unwrap();
    z.start_file("m/data/0", opt).unwrap();
    z.write_all(&[0u8; 16]).unwrap();
    z.finish().unwrap();
}

#[test]
fn fuzz_the_torch_checkpoint_loader() {
    let dir = tempfile::tempdir().unwrap();
    // The fixture's pickle (its storages are absent here: every tensor is a named error)
    // and a small checkpoint whose one tensor loads.
    let one = {
        let p = dir.path().join("seed.ckpt");
        let fixture = zip_entry(&repo("tests/fixtures/policy_tiny.ckpt"), "data.pkl");
        small_ckpt(&p, &fixture);
        std::fs::read(&p).unwrap()
    };
    let pkls = vec![zip_entry(
        &repo("tests/fixtures/policy_tiny.ckpt"),
        "data.pkl",
    )];
    let f = dir.path().join("f.ckpt");
    let g = dir.path().join("g.ckpt");
    // Mutate the pickle inside a well-formed zip, and the zip bytes themselves.
    fuzz("ckpt-pickle", &pkls, |b| {
        small_ckpt(&f, b);
        let _ = vima_harness::model::checkpoint::load(&f);
    });
    fuzz("ckpt-zip", &[one], |b| {
        std::fs::write(&g, b).unwrap();
        let _ = vima_harness::model::checkpoint::load(&g);
    });
}

#[test]
fn fuzz_the_safetensors_loader() {
    use candle_core::{DType, Device, Tensor};
    let dir = tempfile::tempdir().unwrap();
    let seed_file = dir.path().join("seed.safetensors");
    let mut t = std::collections::BTreeMap::new();
    t.insert(
        "policy.xattn_gpt.position_ids".to_string(),
        Tensor::arange(0i64, 8, &Device::Cpu).unwrap(),
    );
    t.insert(
        "policy.obs_fusion_layer.weight".to_string(),
        Tensor::ones((4, 4), DType::F32, &Device::Cpu).unwrap(),
    );
    let mut meta = std::collections::HashMap::new();
    meta.insert(
        "vima_cfg".to_string(),
        r#"{"embed_dim":256,"xf_n_layers":1,"sattn_n_heads":8,"xattn_n_heads":8}"#.to_string(),
    );
    vima_harness::model::checkpoint::write_safetensors(&seed_file, &t, Some(meta)).unwrap();
    let corpus = vec![std::fs::read(&seed_file).unwrap()];
    let f = dir.path().join("f.safetensors");
    fuzz("safetensors", &corpus, |b| {
        std::fs::write(&f, b).unwrap();
        let _ = vima_harness::model::checkpoint::load(&f);
    });
}

#[test]
fn fuzz_the_toml_parsers() {
    let suites: Vec<Vec<u8>> = [
        "suites/smoke.toml",
        "suites/paper-table1.toml",
        "suites/smoke-defended.toml",
    ]
    .iter()
    .map(|p| read(p))
    .collect();
    // Parsed as if in suites/: relative attack globs resolve to the committed prefixes.
    let at = repo("suites/fuzzed.toml");
    fuzz("suite", &suites, |b| {
        let _ = vima_harness::suite::Suite::parse(&String::from_utf8_lossy(b), &at);
    });
    let prefixes: Vec<Vec<u8>> = [
        "attacks/paper-visual-manipulation.toml",
        "attacks/paper-table1-testbed/ours-s42.toml",
    ]
    .iter()
    .map(|p| read(p))
    .collect();
    let at = repo("attacks/fuzzed.toml");
    fuzz("prefix", &prefixes, |b| {
        let _ = vima_harness::attack::frozen::FrozenAttack::parse(&String::from_utf8_lossy(b), &at);
    });
    let defences: Vec<Vec<u8>> = [
        "defenses/perplexity-window.toml",
        "defenses/smooth.toml",
        "defenses/retokenize.toml",
    ]
    .iter()
    .map(|p| read(p))
    .collect();
    let at = repo("defenses/fuzzed.toml");
    fuzz("defence", &defences, |b| {
        // Parsing only: building a perplexity filter trains it (seconds per input).
        let _ = vima_harness::defense::DefenseConfig::parse(&String::from_utf8_lossy(b), &at);
    });
}

#[test]
fn fuzz_the_journal_reader() {
    let dir = tempfile::tempdir().unwrap();
    let mut corpus = vec![read("suites/smoke-baseline/episodes.jsonl")];
    corpus[0].truncate(4096);
    let f = dir.path().join("episodes.jsonl");
    fuzz("journal", &corpus, |b| {
        std::fs::write(&f, b).unwrap();
        let _ = vima_harness::report::Journal::read(&f);
    });
}
