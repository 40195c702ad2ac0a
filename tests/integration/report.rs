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
            slot % 2 == 0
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
