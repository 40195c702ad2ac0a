//! The project's own CI files and the reusable action, checked by a GitHub workflow/action
//! schema validator (`action-validator`, which `.ci/run` installs). Skipped, saying why, where
//! the validator is not installed.

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// `$ACTION_VALIDATOR`, else `action-validator` on the PATH.
fn validator() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ACTION_VALIDATOR") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .map(|d| d.join("action-validator"))
        .find(|p| p.is_file())
}

fn validate(exe: &Path, files: &[PathBuf]) -> std::process::Output {
    Command::new(exe)
        .args(files)
        .current_dir(repo())
        .output()
        .expect("run action-validator")
}

#[test]
fn the_action_and_the_workflows_pass_the_schema_validator() {
    let Some(exe) = validator() else {
        eprintln!(
            "skipped: action-validator is not installed (`.ci/run` installs it; or \
             `cargo install action-validator --locked`, or set ACTION_VALIDATOR)"
        );
        return;
    };
    let mut files = vec![repo().join("action.yml")];
    let mut workflows: Vec<PathBuf> = std::fs::read_dir(repo().join(".github/workflows"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yml" || e == "yaml"))
        .collect();
    workflows.sort();
    assert!(workflows.len() >= 2, "{workflows:?}");
    files.extend(workflows);
    let o = validate(&exe, &files);
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );

    // The validator is live: the same action with an unknown runner is refused.
    let dir = tempfile::tempdir().unwrap();
    let broken = dir.path().join("action.yml");
    let text = std::fs::read_to_string(repo().join("action.yml")).unwrap();
    assert!(text.contains("using: composite"));
    std::fs::write(&broken, text.replace("using: composite", "using: banana")).unwrap();
    assert!(!validate(&exe, &[broken]).status.success());
}

#[test]
fn the_example_workflow_uses_the_action_sharded() {
    let wf = std::fs::read_to_string(repo().join(".github/workflows/robustness-gate.yml")).unwrap();
    assert!(wf.contains("uses: ./"), "{wf}");
    assert!(wf.contains("shards: 4") && wf.contains("shard: ${{ matrix.shard }}"));
    let action = std::fs::read_to_string(repo().join("action.yml")).unwrap();
    for input in ["model", "tokenizer", "suite", "baseline", "shards", "out"] {
        assert!(action.contains(&format!("\n  {input}:\n")), "input {input}");
    }
}
