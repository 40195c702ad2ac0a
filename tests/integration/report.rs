//! The report layer as the episode driver will use it: the shipped smoke suite, two shards
//! with journals (one interrupted and resumed), merge, verdict and the four files.

use std::path::Path;

use vima_harness::report::{
    merge, merge_journals, verdict, write_outputs, EpisodeKey, EpisodeRecord, Journal,
    JournalHeader, Outcome,
};
use vima_harness::suite::{plan, shard, Shard, Suite};

fn run(key: &EpisodeKey) -> EpisodeRecord {
    // Clean runs succeed on even episode slots, attacked runs on every fourth.
    let slot = key.seed % 64 / 16;
    EpisodeRecord {
        key: key.clone(),
        success: if key.attack == "clean" {
            slot.is_multiple_of(2)
        } else {
            slot == 0
        },
        steps: 3,
        error: None,
        rejected: false,
        elapsed_ms: 5,
    }
}

#[test]
fn smoke_suite_in_two_shards_with_a_resume() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let suite = Suite::load(&root.join("suites/smoke.toml")).unwrap();
    let full = plan(&suite);
    // 3 tasks x 4 episodes, clean and under every frozen prefix of attacks/.
    assert!(suite.attacks.len() >= 3, "the three committed prefixes");
    assert_eq!(full.len(), 3 * 4 * (1 + suite.attacks.len()));
    let dir = tempfile::tempdir().unwrap();

    let mut journals = Vec::new();
    for i in 1..=2 {
        let keys = shard(&full, i, 2).unwrap();
        let sh = Some(Shard::new(i, 2).unwrap());
        let path = dir.path().join(format!("shard-{i}.jsonl"));
        let mut j = Journal::open(&path, JournalHeader::new(&suite, sh, None)).unwrap();
        let stop = if i == 1 { keys.len() / 2 } else { keys.len() };
        for k in &keys[..stop] {
            j.append(run(k)).unwrap();
        }
        drop(j);
        if i == 1 {
            // Killed mid-write, then resumed.
            let mut f = std::fs::OpenOptions::new()
                .append(true)
                .open(&path)
                .unwrap();
            std::io::Write::write_all(&mut f, b"{\"episode\":{\"key\":{\"ta").unwrap();
            let mut j = Journal::open(&path, JournalHeader::new(&suite, sh, None)).unwrap();
            for k in j.pending(&keys) {
                j.append(run(&k)).unwrap();
            }
        }
        journals.push(path);
    }

    let merged = merge_journals(&suite, &journals).unwrap();
    let unsharded = merge(&suite, [full.iter().map(run).collect::<Vec<_>>()]).unwrap();
    assert_eq!(merged, unsharded);
    let v = verdict(&merged, &suite.gates);
    assert_eq!(v.outcome, Outcome::Pass, "{:?}", v);
    let files = write_outputs(&merged, &v, &dir.path().join("out")).unwrap();
    assert_eq!(files.len(), 4);
    let md = std::fs::read_to_string(dir.path().join("out/report.md")).unwrap();
    assert!(md.contains("paper-visual-manipulation"));
}

/// Opens `html` in headless Chromium (Debian's `chromium`, which `.ci/run` installs where it
/// can): the page must load without console errors, its DOM must hold the overview heat map,
/// and a screenshot is kept as `$CARGO_TARGET_TMPDIR/<shot>`. Skipped, saying why, without
/// Chromium.
pub fn renders_in_chromium(html: &Path, shot: &str) {
    let exe = std::env::var_os("CHROMIUM")
        .map(std::path::PathBuf::from)
        .or_else(|| {
            // Debian's package, then the names other distributions and CI images use.
            [
                "/usr/bin/chromium",
                "/usr/bin/chromium-browser",
                "/usr/bin/google-chrome",
            ]
            .iter()
            .map(std::path::PathBuf::from)
            .find(|p| p.is_file())
        });
    let Some(exe) = exe else {
        eprintln!("skipped the browser check: Chromium is not installed (apt-get install chromium, or set CHROMIUM)");
        return;
    };
    let profile = tempfile::tempdir().unwrap();
    let url = format!("file://{}", html.canonicalize().unwrap().display());
    let shot = Path::new(env!("CARGO_TARGET_TMPDIR")).join(shot);
    let _ = std::fs::remove_file(&shot);
    // Output goes to files, not pipes: a page's DOM is larger than a pipe's buffer, and a
    // browser blocked on a full pipe would never exit.
    let logs = tempfile::tempdir().unwrap();
    let run = |extra: &[String]| {
        let (out_path, err_path) = (logs.path().join("out"), logs.path().join("err"));
        let mut child = std::process::Command::new(&exe)
            .args([
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--enable-logging=stderr",
                "--window-size=1280,2000",
            ])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .args(extra)
            .arg(&url)
            .stdout(std::fs::File::create(&out_path).unwrap())
            .stderr(std::fs::File::create(&err_path).unwrap())
            .spawn()
            .expect("start chromium");
        // A wedged browser must not hang the suite.
        let start = std::time::Instant::now();
        let status = loop {
            if let Some(st) = child.try_wait().unwrap() {
                break st;
            }
            if start.elapsed() > std::time::Duration::from_secs(120) {
                let _ = child.kill();
                panic!("chromium did not finish in 120 s");
            }
            std::thread::sleep(std::time::Duration::from_millis(100));
        };
        std::process::Output {
            status,
            stdout: std::fs::read(&out_path).unwrap(),
            stderr: std::fs::read(&err_path).unwrap(),
        }
    };
    let dom = run(&["--dump-dom".to_string()]);
    assert!(
        dom.status.success(),
        "{}",
        String::from_utf8_lossy(&dom.stderr)
    );
    let text = String::from_utf8_lossy(&dom.stdout);
    assert!(text.contains("Overview: ASR per task and attack"), "{text}");
    assert!(
        text.contains("aria-label=\"ASR per task and attack\""),
        "{text}"
    );
    let log = String::from_utf8_lossy(&dom.stderr);
    for line in log.lines() {
        assert!(
            !(line.contains("CONSOLE")
                || line.contains("Uncaught")
                || line.contains("Not allowed to load")),
            "the page logged an error: {line}"
        );
    }
    let o = run(&[format!("--screenshot={}", shot.display())]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let png = std::fs::read(&shot).expect("the screenshot was written");
    assert!(
        png.starts_with(b"\x89PNG\r\n\x1a\n") && png.len() > 10_000,
        "{} bytes",
        png.len()
    );
}
