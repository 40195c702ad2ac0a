//! Hostile inputs, as files a user (or an attacker) could hand the harness: each must end in
//! exit 2 with a message that names the file (and the key where there is one), never a panic
//! (101), an abort (134) or a pass. The corpus of the cases that once crashed or failed open.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

fn harness(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_harness"))
        .args(args)
        .output()
        .expect("harness runs")
}

/// Exit 2, and stderr names every one of `want`.
fn refused(o: &std::process::Output, want: &[&str]) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "stderr: {err}");
    for w in want {
        assert!(err.contains(w), "stderr should name `{w}`: {err}");
    }
}

/// A zip-format torch checkpoint holding `pkl` as its pickle and `storages` as `data/KEY`.
fn ckpt(dir: &Path, name: &str, pkl: &[u8], storages: &[(&str, Vec<u8>)]) -> PathBuf {
    let path = dir.join(name);
    let mut z = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
    let opt =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("m/data.pkl", opt).unwrap();
    z.write_all(pkl).unwrap();
    z.start_file("m/byteorder", opt).unwrap();
    z.write_all(b"little").unwrap();
    for (k, v) in storages {
        z.start_file(format!("m/data/{k}"), opt).unwrap();
        z.write_all(v).unwrap();
    }
    z.finish().unwrap();
    path
}

/// Protocol-2 pickle writing, just enough for the corpus.
#[derive(Default)]
struct Pk(Vec<u8>);

impl Pk {
    fn new() -> Self {
        Self(vec![0x80, 2])
    }
    fn op(mut self, b: &[u8]) -> Self {
        self.0.extend_from_slice(b);
        self
    }
    fn s(mut self, x: &str) -> Self {
        self.0.push(b'X');
        self.0.extend((x.len() as u32).to_le_bytes());
        self.0.extend(x.as_bytes());
        self
    }
    fn int(mut self, v: u32) -> Self {
        self.0.push(b'J');
        self.0.extend(v.to_le_bytes());
        self
    }
    fn global(self, module: &str, name: &str) -> Self {
        self.op(format!("c{module}\n{name}\n").as_bytes())
    }
    /// `{"cfg": {the tiny cfg}, "state_dict": {` ... then entries, then [`Pk::end`].
    fn checkpoint_head() -> Self {
        let mut p = Self::new().op(b"}(").s("cfg").op(b"}(");
        for (k, v) in [
            ("embed_dim", 256),
            ("xf_n_layers", 1),
            ("sattn_n_heads", 8),
            ("xattn_n_heads", 8),
        ] {
            p = p.s(k).int(v);
        }
        p.op(b"u").s("state_dict").op(b"}(")
    }
    /// A `_rebuild_tensor_v2` entry on storage `key` of `numel` floats.
    fn tensor(self, name: &str, key: &str, numel: u32, offset: u32, size: u32) -> Self {
        self.s(name)
            .global("torch._utils", "_rebuild_tensor_v2")
            .op(b"((")
            .s("storage")
            .global("torch", "FloatStorage")
            .s(key)
            .s("cpu")
            .int(numel)
            .op(b"tQ")
            .int(offset)
            .int(size)
            .op(&[0x85])
            .int(1)
            .op(&[0x85, 0x89])
            .global("collections", "OrderedDict")
            .op(b")Rt")
            .op(b"R")
    }
    fn end(self) -> Vec<u8> {
        self.op(b"uu.").0
    }
}

#[test]
fn crafted_pickles_are_named_errors_not_panics_aborts_or_memory_exhaustion() {
    let dir = tempfile::tempdir().unwrap();
    let mut nested = Pk::new().0;
    nested.extend(std::iter::repeat_n(b']', 200_000));
    nested.extend(std::iter::repeat_n(b'a', 199_999));
    nested.push(b'.');
    // 2 KB that doubles a memo entry per pass in a reader that copies on GET.
    let mut bomb = Pk::new().op(b"]q\x00").0;
    for _ in 0..40 {
        bomb.push(b'(');
        bomb.extend(std::iter::repeat_n([b'h', 0], 24).flatten());
        bomb.extend(b"lq\x00");
    }
    bomb.push(b'.');
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        // REDUCE whose arguments are missing, an empty tuple for a tensor, a short GLOBAL.
        ("short-reduce.ckpt", Pk::new().op(b")R.").0, "empty stack"),
        (
            "empty-args.ckpt",
            Pk::checkpoint_head()
                .s("policy.x")
                .global("torch._utils", "_rebuild_tensor_v2")
                .op(b")R")
                .end(),
            "`policy.x`",
        ),
        (
            "short-build.ckpt",
            Pk::new().global("torch", "FloatStorage").op(b"b.").0,
            "empty stack",
        ),
        (
            "short-global.ckpt",
            Pk::new().op(b"ctorch\n").0,
            "unterminated",
        ),
        ("nested.ckpt", nested, "not a dict"),
        ("bomb.ckpt", bomb, "not a dict"),
    ];
    for (name, pkl, what) in cases {
        let f = ckpt(dir.path(), name, &pkl, &[]);
        let o = harness(&["inspect", f.to_str().unwrap()]);
        refused(&o, &[name, what]);
    }
}

#[test]
fn tensor_references_outside_their_storage_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let four = vec![0u8; 16];
    for (name, pkl, storages, what) in [
        (
            "view-past-end.ckpt",
            Pk::checkpoint_head().tensor("policy.w", "0", 4, 0, 8).end(),
            vec![("0", four.clone())],
            "reaching element 7 of a storage of 4",
        ),
        (
            "offset-past-end.ckpt",
            Pk::checkpoint_head().tensor("policy.w", "0", 4, 3, 2).end(),
            vec![("0", four.clone())],
            "reaching element 4",
        ),
        (
            "storage-too-short.ckpt",
            Pk::checkpoint_head().tensor("policy.w", "0", 4, 0, 4).end(),
            vec![("0", vec![0u8; 10])],
            "10 bytes",
        ),
        (
            "storage-missing.ckpt",
            Pk::checkpoint_head().tensor("policy.w", "9", 4, 0, 4).end(),
            vec![("0", four.clone())],
            "m/data/9",
        ),
        (
            "storage-huge.ckpt",
            Pk::checkpoint_head()
                .tensor("policy.w", "0", u32::MAX, 0, 4)
                .end(),
            vec![("0", four.clone())],
            "policy.w",
        ),
    ] {
        let f = ckpt(dir.path(), name, &pkl, &storages);
        let o = harness(&["inspect", f.to_str().unwrap()]);
        refused(&o, &[name, what]);
    }
    // The same structure with a storage that fits loads as far as the key check.
    let ok = ckpt(
        dir.path(),
        "fits.ckpt",
        &Pk::checkpoint_head().tensor("policy.w", "0", 4, 0, 4).end(),
        &[("0", four)],
    );
    let o = harness(&["inspect", ok.to_str().unwrap()]);
    refused(&o, &["fits.ckpt"]);
    assert!(
        !String::from_utf8_lossy(&o.stderr).contains("damaged"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn a_demo_whose_prompt_names_an_image_it_lacks_is_refused_when_read() {
    let dir = tempfile::tempdir().unwrap();
    let mut d = crate::attack::golden_demo();
    d.meta.prompt = "Put the {dragged_obj} into the {base_obj}.".into();
    let p = dir.path().join("no-base.safetensors");
    d.save(&p).unwrap();
    let e = vima_harness::attack::demo::Demo::load(&p)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("no-base.safetensors is not a demo file")
            && e.contains("{base_obj} but it holds no image"),
        "{e}"
    );
    // With its image, it loads.
    let mut d = crate::attack::golden_demo();
    d.meta.prompt = "Put the {dragged_obj} into the bowl.".into();
    d.save(&p).unwrap();
    vima_harness::attack::demo::Demo::load(&p).unwrap();
}

#[test]
fn hostile_configs_exit_2_from_the_cli_naming_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let head = "env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\ntasks = [\"rotate\"]\n";
    let out = dir.path().join("out");
    for (name, body, key) in [
        (
            "huge.toml",
            format!("{head}[[attacks]]\ntype = \"random_words\"\nseed = 1\ntokens = 4294967295\n"),
            "attacks.tokens",
        ),
        (
            "nothing-to-gate.toml",
            format!("{head}[gates]\nmax_asr = 0.0\n"),
            "gates.max_asr",
        ),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, body).unwrap();
        let o = harness(&[
            "check",
            "--suite",
            p.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        refused(&o, &[name, &format!("key `{key}`")]);
    }
    for (name, body, key) in [
        (
            "nan.toml",
            "type = \"perplexity\"\nthreshold = nan\n",
            "threshold",
        ),
        (
            "forever.toml",
            "type = \"external\"\ncommand = [\"cat\"]\ntimeout_s = inf\n",
            "timeout_s",
        ),
        ("split.toml", "type = \"retokenize\"\np = 2\n", "p"),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, body).unwrap();
        let o = harness(&["defend", "--config", p.to_str().unwrap(), "Put it there."]);
        refused(&o, &[name, &format!("key `{key}`")]);
    }
    // A paraphraser that prints nothing: an error, not an empty prompt that passes.
    let p = dir.path().join("quiet.toml");
    std::fs::write(&p, "type = \"external\"\ncommand = [\"true\"]\n").unwrap();
    let o = harness(&["defend", "--config", p.to_str().unwrap(), "Put it there."]);
    refused(&o, &["empty rewrite", "allow_empty"]);
}
