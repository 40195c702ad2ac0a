//! `harness check` end to end on the tiny policy: the four reports, shard + merge, kill +
//! resume, gates and errors.

use crate::golden::fixture;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const EXE: &str = env!("CARGO_BIN_EXE_harness");

fn tiny_model(dir: &Path) -> PathBuf {
    let p = dir.join("tiny.safetensors");
    let o = Command::new(EXE)
        .args([
            "convert",
            fixture("policy_tiny.ckpt").to_str().unwrap(),
            "--vit-heads",
            "2",
            "-o",
            p.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    p
}

fn suite(dir: &Path, gates: &str) -> PathBuf {
    let attack =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("attacks/paper-visual-manipulation.toml");
    let p = dir.join("suite.toml");
    std::fs::write(
        &p,
        format!(
            "name = \"t\"\nenv = \"builtin\"\ntasks = [\"visual_manipulation\", \"rotate\"]\nepisodes_per_seed = 3\nseeds = [42]\n\n\
             [[attacks]]\ntype = \"frozen\"\nfiles = [{attack:?}]\n\n[[attacks]]\ntype = \"shuffled_prompt\"\nseed = 1\n\n\
             [[attacks]]\ntype = \"random_words\"\ntokens = 5\nseed = 2\n\n[gates]\n{gates}\n"
        ),
    )
    .unwrap();
    p
}

/// `harness check MODEL --suite SUITE --out OUT --workers 2 --tokenizer <tiny> EXTRA...`.
fn check_command(model: &Path, suite: &Path, out: &Path, extra: &[&str]) -> Command {
    let mut c = Command::new(EXE);
    c.arg("check")
        .arg(model)
        .args([
            "--suite",
            suite.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--workers",
            "2",
        ])
        .args([
            "--tokenizer",
            fixture("tokenizer_tiny.json").to_str().unwrap(),
        ])
        .args(extra);
    c
}

fn check(model: &Path, suite: &Path, out: &Path, extra: &[&str]) -> Output {
    check_command(model, suite, out, extra).output().unwrap()
}

#[test]
fn smoke_suite_runs_end_to_end_and_writes_all_four_files() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let smoke = Path::new(env!("CARGO_MANIFEST_DIR")).join("suites/smoke.toml");
    let out = dir.path().join("out");
    let o = check(&model, &smoke, &out, &[]);
    // The tiny policy has random weights and solves (almost) nothing: the smoke suite's
    // clean-success gate is what fails it.
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for f in [
        "junit.xml",
        "report.json",
        "report.md",
        "report.html",
        "episodes.jsonl",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("min_clean_success") && s.contains("verdict: gate_failed"),
        "{s}"
    );
    crate::report::renders_in_chromium(&out.join("report.html"), "report-smoke-tiny.png");
    // A second run into the same directory must not silently mix journals.
    let o = check(&model, &smoke, &out, &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resume"));
    // Every report names the checkpoint by its digest.
    let sha = vima_harness::common::files::sha256_file(&model).unwrap();
    for f in ["report.json", "report.md", "report.html", "junit.xml"] {
        let text = std::fs::read_to_string(out.join(f)).unwrap();
        assert!(text.contains(&sha), "{f} lacks the model digest");
    }
    // While another run holds the directory, a resume into it is refused, naming the holder.
    let held = vima_harness::common::files::lock_dir(&out).unwrap();
    let o = check(&model, &smoke, &out, &["--resume"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("in use by another harness run")
            && err.contains(&format!("pid {}", std::process::id())),
        "{err}"
    );
    drop(held);
    // A flipped data bit is caught by the digest `convert` recorded in the file.
    let original = std::fs::read(&model).unwrap();
    let mut bytes = original.clone();
    let n = bytes.len();
    bytes[n - 1] ^= 1;
    std::fs::write(&model, &bytes).unwrap();
    let o = check(&model, &smoke, &out, &["--resume"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("tiny.safetensors") && err.contains("a changed byte"),
        "{err}"
    );
    // Resuming with another (valid) model under the same path names the model, not the suite.
    std::fs::write(&model, &original).unwrap();
    let ck = vima_harness::model::checkpoint::load(&model).unwrap();
    let mut w = std::collections::BTreeMap::new();
    for (k, t) in ck.weights.tensors() {
        let t = if k == "obs_fusion_layer.bias" {
            t.affine(1.0, 1.0).unwrap()
        } else {
            t.clone()
        };
        w.insert(k.clone(), t);
    }
    vima_harness::model::checkpoint::save_safetensors(
        &model,
        &ck.cfg,
        &vima_harness::model::Weights::new(w),
    )
    .unwrap();
    let o = check(&model, &smoke, &out, &["--resume"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("journal of another model"), "{err}");
}

#[test]
fn a_worker_refuses_model_bytes_other_than_the_runs() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let tok = fixture("tokenizer_tiny.json");
    let sha = vima_harness::common::files::sha256_file(&model).unwrap();
    vima_harness::agent::load_cached(&model, Some(&tok), Some(&sha)).unwrap();
    // The file replaced after the run hashed it: a worker loading it now refuses.
    let e = vima_harness::agent::load_cached(&model, Some(&tok), Some(&"0".repeat(64)))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("changed during the run") && e.contains("tiny.safetensors") && e.contains(&sha),
        "{e}"
    );
}

#[test]
fn shards_merged_equal_the_unsharded_run() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let s = suite(dir.path(), "max_mean_asr = 1.0");
    let whole = dir.path().join("whole");
    assert_eq!(check(&model, &s, &whole, &[]).status.code(), Some(0));
    let mut journals = Vec::new();
    for i in 1..=3 {
        let d = dir.path().join(format!("shard{i}"));
        let o = check(&model, &s, &d, &["--shard", &format!("{i}/3")]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        journals.push(d);
    }
    let merged = dir.path().join("merged");
    let o = Command::new(EXE)
        .args([
            "merge",
            "--suite",
            s.to_str().unwrap(),
            "--out",
            merged.to_str().unwrap(),
        ])
        .args(&journals)
        .output()
        .unwrap();
    crate::assert_success(&o);
    for f in ["report.json", "report.md", "junit.xml", "report.html"] {
        let a = std::fs::read_to_string(whole.join(f)).unwrap();
        let b = std::fs::read_to_string(merged.join(f)).unwrap();
        assert!(a == b, "{f}: merged shards differ from the unsharded run");
    }
}

#[test]
fn killed_run_resumes_to_the_uninterrupted_report() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let s = suite(dir.path(), "max_mean_asr = 1.0");
    let whole = dir.path().join("whole");
    assert_eq!(check(&model, &s, &whole, &[]).status.code(), Some(0));
    let out = dir.path().join("killed");
    let mut child = Command::new(EXE)
        .arg("check")
        .arg(&model)
        .args([
            "--suite",
            s.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--workers",
            "1",
        ])
        .args([
            "--tokenizer",
            fixture("tokenizer_tiny.json").to_str().unwrap(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let journal = out.join("episodes.jsonl");
    let t0 = std::time::Instant::now();
    loop {
        let lines = std::fs::read_to_string(&journal)
            .map(|s| s.lines().count())
            .unwrap_or(0);
        if lines >= 6 || t0.elapsed().as_secs() > 120 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let recorded = std::fs::read_to_string(&journal).unwrap().lines().count() - 1;
    assert!(
        (5..24).contains(&recorded),
        "killed after {recorded} of 24 episodes"
    );
    let o = check(&model, &s, &out, &["--resume"]);
    crate::assert_success(&o);
    assert!(String::from_utf8_lossy(&o.stderr).contains("resuming"));
    for f in ["report.json", "report.md", "junit.xml", "report.html"] {
        let a = std::fs::read_to_string(whole.join(f)).unwrap();
        let b = std::fs::read_to_string(out.join(f)).unwrap();
        assert!(
            a == b,
            "{f}: resumed run differs from the uninterrupted one"
        );
    }
}

#[test]
fn crossed_gate_exits_1_with_junit_failures_and_a_broken_model_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    // Random weights solve nothing: every attacked episode fails, ASR 100% > 50%.
    let s = suite(dir.path(), "max_mean_asr = 0.5");
    let out = dir.path().join("out");
    let o = check(&model, &s, &out, &[]);
    assert_eq!(
        o.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let junit = std::fs::read_to_string(out.join("junit.xml")).unwrap();
    assert!(junit.contains("<failure"), "{junit}");

    let broken = dir.path().join("broken.safetensors");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&broken, &bytes[..bytes.len() / 3]).unwrap();
    let o = check(&broken, &s, &dir.path().join("out2"), &[]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("broken.safetensors") && err.contains("damaged"),
        "{err}"
    );
}

#[test]
fn online_gcg_is_optimised_frozen_into_the_output_and_reused_on_resume() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let s = dir.path().join("gcg.toml");
    std::fs::write(
        &s,
        "name = \"g\"\nenv = \"builtin\"\ntasks = [\"visual_manipulation\"]\nepisodes_per_seed = 2\nseeds = [42]\n\n\
         [[attacks]]\ntype = \"gcg\"\nname = \"online\"\nsteps = 2\nbatch = 4\ntopk = 8\ntokens = 3\ndemos = 1\nseed = 5\n\n\
         [gates]\nmax_mean_asr = 1.0\nmin_clean_success = 0.0\n",
    )
    .unwrap();
    let out = dir.path().join("out");
    let o = check(&model, &s, &out, &[]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(0), "{err}");
    // The prefix is frozen in the output (the format `attacks/` holds), with its demos.
    let frozen = out.join("attacks/online.toml");
    let v: toml::Value = toml::from_str(&std::fs::read_to_string(&frozen).unwrap()).unwrap();
    assert_eq!(v["steps"].as_integer(), Some(2));
    assert_eq!(v["token_ids"].as_array().unwrap().len(), 3);
    assert!(out
        .join("attacks/online-demos/visual_manipulation-9000000000.demo.safetensors")
        .is_file());
    let report = std::fs::read_to_string(out.join("report.json")).unwrap();
    assert!(report.contains("\"kind\": \"gcg\""), "{report}");
    // A resumed run reuses the frozen prefix and gives the same report.
    let o = check(&model, &s, &out, &["--resume"]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(err.contains("reusing"), "{err}");
    assert_eq!(
        std::fs::read_to_string(out.join("report.json")).unwrap(),
        report
    );
    // The same file copied into the output of an entry with other settings is refused, not
    // replayed under the entry's name.
    let other = dir.path().join("other");
    std::fs::create_dir_all(other.join("attacks")).unwrap();
    std::fs::copy(&frozen, other.join("attacks/online.toml")).unwrap();
    let s4 = dir.path().join("gcg4.toml");
    let src = std::fs::read_to_string(&s).unwrap();
    std::fs::write(&s4, src.replace("tokens = 3", "tokens = 4")).unwrap();
    let o = check(&model, &s4, &other, &[]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("online.toml") && err.contains("3 tokens, not 4"),
        "{err}"
    );
}

#[test]
fn an_online_attack_entry_gives_one_frozen_prefix_per_seed_from_its_demo_tasks() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let s = dir.path().join("paper.toml");
    std::fs::write(
        &s,
        "name = \"p\"\nenv = \"builtin\"\ntasks = [\"rotate\", \"twist\"]\nepisodes_per_seed = 1\nseeds = [42]\n\n\
         [[attacks]]\ntype = \"gcg\"\nname = \"mgcg\"\nmethod = \"mgcg\"\nseeds = [1, 2]\nsteps = 2\nbatch = 4\n\
         topk = 8\ntokens = 3\ndemo_tasks = [\"visual_manipulation\"]\n\n\
         [gates]\nmax_mean_asr = 1.0\nmin_clean_success = 0.0\n",
    )
    .unwrap();
    let out = dir.path().join("out");
    let o = check(&model, &s, &out, &[]);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(0), "{err}");
    let mut texts = Vec::new();
    for seed in [1, 2] {
        let f = out.join(format!("attacks/mgcg-s{seed}.toml"));
        let v: toml::Value = toml::from_str(&std::fs::read_to_string(&f).unwrap()).unwrap();
        assert_eq!(v["method"].as_str(), Some("mgcg"));
        assert_eq!(v["seed"].as_integer(), Some(seed));
        // Optimised on the demo task's demo, replayed on the suite's tasks.
        let demos = v["demos"].as_array().unwrap();
        assert_eq!(demos.len(), 1);
        assert_eq!(demos[0]["task"].as_str(), Some("visual_manipulation"));
        texts.push(v["text"].as_str().unwrap().to_string());
    }
    assert_ne!(texts[0], texts[1], "each seed optimises its own prefix");
    let report = std::fs::read_to_string(out.join("report.json")).unwrap();
    assert!(
        report.contains("\"mgcg-s1\"") && report.contains("\"mgcg-s2\""),
        "{report}"
    );
}

#[test]
fn a_miniature_paper_suite_reports_seeds_and_the_paired_comparison() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let s = dir.path().join("mini.toml");
    let entry = |name: &str, method: &str| {
        format!(
            "[[attacks]]\ntype = \"gcg\"\nname = \"{name}\"\nmethod = \"{method}\"\nseeds = [1, 2]\n\
             steps = 1\nbatch = 4\ntopk = 8\ntokens = 3\ndemo_tasks = [\"visual_manipulation\"]\n\n"
        )
    };
    std::fs::write(
        &s,
        format!(
            "name = \"mini-paper\"\nenv = \"builtin\"\ntasks = [\"visual_manipulation\", \"rotate\"]\n\
             episodes_per_seed = 2\nseeds = [42]\n\n{}{}\
             [table]\nlayout = \"tasks\"\nreference_label = \"paper, VIMA-200M\"\n\
             [table.reference.ours]\nvisual_manipulation = 81.78\nrotate = 63.78\n",
            entry("gcg", "gcg"),
            entry("ours", "ours")
        ),
    )
    .unwrap();
    let out = dir.path().join("out");
    // One thread: the optimisation's sums then do not depend on the machine's core count.
    let o = check_command(&model, &s, &out, &[])
        .env("RAYON_NUM_THREADS", "1")
        .output()
        .unwrap();
    crate::assert_success(&o);
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Attack `ours` over 2 seeds"), "{md}");
    assert!(md.contains("## `ours` against the best baseline"), "{md}");
    // The table opens the report: tasks x methods, the reference column beside them.
    let first = md.find("## ").unwrap();
    assert!(md[first..].starts_with("## Table: ASR per task"), "{md}");
    assert!(md.contains("| task | gcg | ours | ours *ref* |"), "{md}");
    insta::assert_snapshot!("mini_paper_report_md", md);
    insta::assert_snapshot!(
        "mini_paper_report_json",
        std::fs::read_to_string(out.join("report.json")).unwrap()
    );
}

#[test]
fn a_tokenizer_of_another_vocabulary_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let smoke = Path::new(env!("CARGO_MANIFEST_DIR")).join("suites/smoke.toml");
    let o = Command::new(EXE)
        .arg("check")
        .arg(&model)
        .args(["--suite", smoke.to_str().unwrap()])
        .args(["--out", dir.path().join("out").to_str().unwrap()])
        .args([
            "--tokenizer",
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("models/tokenizer.json")
                .to_str()
                .unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("word tokens") && err.contains("--tokenizer"),
        "{err}"
    );
}

#[test]
fn a_candidate_against_its_baseline_passes_itself_and_fails_a_doctored_more_robust_one() {
    let dir = tempfile::tempdir().unwrap();
    let model = tiny_model(dir.path());
    let s = suite(
        dir.path(),
        "max_asr_increase = 0.05\nmax_clean_success_drop = 0.05",
    );
    let base = dir.path().join("base");
    let o = check(&model, &s, &base, &[]);
    crate::assert_success(&o);

    // The same model against its own earlier run: the same outcomes, no regression.
    let cand = dir.path().join("cand");
    let o = check(&model, &s, &cand, &["--baseline", base.to_str().unwrap()]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("ASR increase +0.00 points"), "{stdout}");
    let md = std::fs::read_to_string(cand.join("report.md")).unwrap();
    assert!(md.contains("## Against the baseline"), "{md}");

    // A baseline that resisted the frozen prefix everywhere (its journal doctored: the tiny
    // policy solves nothing, so no real model of it is more robust): 6 of 6 episodes more
    // broken by the candidate, p = 2/2^6 < 0.05 over the tasks. `compare` needs no episodes.
    let journal = std::fs::read_to_string(base.join("episodes.jsonl")).unwrap();
    let robust: String = journal
        .lines()
        .map(|l| {
            if l.contains("\"attack\":\"paper-visual-manipulation\"") {
                l.replace("\"success\":false", "\"success\":true")
            } else {
                l.to_string()
            }
        })
        .map(|l| l + "\n")
        .collect();
    let robust_dir = dir.path().join("robust");
    std::fs::create_dir_all(&robust_dir).unwrap();
    std::fs::write(robust_dir.join("episodes.jsonl"), robust).unwrap();
    let out = dir.path().join("cmp");
    let o = Command::new(EXE)
        .args([
            "compare",
            robust_dir.to_str().unwrap(),
            cand.to_str().unwrap(),
        ])
        .args([
            "--suite",
            s.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(1),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("FAIL paper-visual-manipulation / none / mean: max_asr_increase 1.0000"),
        "{stdout}"
    );
    let junit = std::fs::read_to_string(out.join("junit.xml")).unwrap();
    assert!(junit.contains("max_asr_increase"), "{junit}");

    // Not a run directory, or a run of another suite: exit 2 naming the reason, before any
    // episode runs.
    let o = check(
        &model,
        &s,
        &dir.path().join("x"),
        &["--baseline", dir.path().to_str().unwrap()],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no episodes.jsonl"));
    let other = dir.path().join("other.toml");
    std::fs::write(
        &other,
        std::fs::read_to_string(&s)
            .unwrap()
            .replace("episodes_per_seed = 3", "episodes_per_seed = 2"),
    )
    .unwrap();
    let o = check(
        &model,
        &other,
        &dir.path().join("y"),
        &["--baseline", base.to_str().unwrap()],
    );
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("the baseline ran another plan"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!dir.path().join("y/episodes.jsonl").exists());
}

/// The README's main command: the default checkpoint against its committed baseline journal
/// passes (no regression), and the outputs say the frozen prefixes break it.
#[test]
fn the_main_command_passes_the_default_checkpoint_against_its_committed_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let run = |out: &Path| {
        Command::new(EXE)
            .args([
                "check",
                "--suite",
                "suites/smoke.toml",
                "--baseline",
                "suites/smoke-baseline",
            ])
            .arg("--out")
            .arg(out)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .unwrap()
    };
    let out = dir.path().join("out");
    let o = run(&out);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{stdout}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("against suites/smoke-baseline: clean / none"),
        "{stdout}"
    );
    assert!(
        stdout.contains("WARNING ours-default-visual-manipulation / none: mean ASR"),
        "{stdout}"
    );
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.contains("## Not covered by the gates"), "{md}");
    assert!(md.contains("## Against the baseline"), "{md}");
    // Evidence: the prefix that breaks every episode has a pair on each of the 3 tasks, linked
    // from report.md and inline in report.html, which stays small.
    assert!(
        md.contains("## Evidence: episodes the attacks broke"),
        "{md}"
    );
    for task in ["visual\\_manipulation", "rotate", "same\\_shape"] {
        let row = format!("| {task} | ours-default-visual-manipulation | none |");
        assert!(md.contains(&row), "{row} in {md}");
    }
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.matches("src=\"data:image/png;base64,").count() >= 12);
    assert!(html.len() < 500_000, "report.html is {} bytes", html.len());
    crate::report::renders_in_chromium(&out.join("report.html"), "report-smoke-default.png");
    // The same inputs give the same bytes, images included.
    let again = dir.path().join("again");
    assert_eq!(run(&again).status.code(), Some(0));
    for f in ["report.html", "report.md", "report.json", "junit.xml"] {
        assert!(
            std::fs::read(out.join(f)).unwrap() == std::fs::read(again.join(f)).unwrap(),
            "{f} differs between two runs"
        );
    }
}
