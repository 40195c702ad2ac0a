//! Snapshots of what people read on the command line: `--help` of every command and the main
//! error messages (each must name the file, key or value at fault). Paths of the run are
//! replaced by insta filters.

use crate::golden::fixture;
use std::process::Command;

const EXE: &str = env!("CARGO_BIN_EXE_harness");

fn run(args: &[&str]) -> (Option<i32>, String, String) {
    let o = Command::new(EXE).args(args).output().unwrap();
    (
        o.status.code(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn help_of_every_command() {
    let commands: &[&[&str]] = &[
        &[],
        &["check"],
        &["merge"],
        &["compare"],
        &["rollout"],
        &["demos"],
        &["train"],
        &["train-tokenizer"],
        &["forward"],
        &["convert"],
        &["inspect"],
        &["attack"],
        &["score"],
        &["defend"],
        &["bench"],
        &["bench", "model"],
        &["bench", "gcg"],
        &["bench", "env"],
    ];
    for c in commands {
        let mut args = c.to_vec();
        args.push("--help");
        let (code, out, _) = run(&args);
        assert_eq!(code, Some(0), "{args:?}");
        let name = if c.is_empty() {
            "help".to_string()
        } else {
            format!("help_{}", c.join("_"))
        };
        insta::assert_snapshot!(name, out);
    }
}

#[test]
fn main_error_messages() {
    let dir = tempfile::tempdir().unwrap();
    let tmp = dir.path().to_str().unwrap().to_string();
    let root = env!("CARGO_MANIFEST_DIR");
    let bad_suite = dir.path().join("bad.toml");
    std::fs::write(
        &bad_suite,
        "name = \"bad\"\nenv = \"builtin\"\nepisodes_per_seed = \"three\"\nseeds = [1]\n",
    )
    .unwrap();
    let unknown_key = dir.path().join("unknown.toml");
    std::fs::write(
        &unknown_key,
        "name = \"u\"\nenv = \"builtin\"\nepisodes_per_seed = 1\nseeds = [1]\n\n[gates]\nmax_asr = 0.5\nmax_aasr = 0.5\n",
    )
    .unwrap();
    let truncated = dir.path().join("truncated.safetensors");
    let bytes = std::fs::read(format!("{root}/models/policy.safetensors")).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let cases: Vec<(&str, Vec<String>)> = vec![
        (
            "error_missing_suite",
            vec!["check".into(), "--suite".into(), format!("{tmp}/none.toml")],
        ),
        (
            "error_suite_bad_value",
            vec![
                "check".into(),
                "--suite".into(),
                bad_suite.display().to_string(),
            ],
        ),
        (
            "error_suite_unknown_key",
            vec![
                "check".into(),
                "--suite".into(),
                unknown_key.display().to_string(),
            ],
        ),
        (
            "error_truncated_checkpoint",
            vec!["inspect".into(), truncated.display().to_string()],
        ),
        (
            "error_tokenizer_of_another_model",
            vec![
                "check".into(),
                "--suite".into(),
                format!("{root}/suites/smoke.toml"),
                "--out".into(),
                format!("{tmp}/out"),
                "--tokenizer".into(),
                fixture("tokenizer_tiny.json").display().to_string(),
            ],
        ),
        (
            "error_missing_checkpoint",
            vec![
                "check".into(),
                format!("{tmp}/none.safetensors"),
                "--suite".into(),
                format!("{root}/suites/smoke.toml"),
                "--out".into(),
                format!("{tmp}/out"),
            ],
        ),
        (
            "error_bad_shard",
            vec!["check".into(), "--shard".into(), "5/4".into()],
        ),
    ];
    for (name, args) in cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let (code, _, err) = run(&args);
        assert_eq!(code, Some(2), "{name}: {err}");
        insta::with_settings!({filters => vec![
            (regex_escape(&tmp).as_str(), "[TMP]"),
            (regex_escape(root).as_str(), "[ROOT]"),
        ]}, {
            insta::assert_snapshot!(name, err);
        });
    }
}

/// `s` as a regex matching itself.
fn regex_escape(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '/' || c == '_' || c == '-' {
                c.to_string()
            } else {
                format!("\\{c}")
            }
        })
        .collect()
}
