use proptest::prelude::*;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

use super::*;
use crate::suite::{plan, shard, Gates, Shard, Suite};

/// A suite in a temp dir: 3 tasks, 2 seeds x 4 episodes, one frozen prefix (`text`), the
/// random-words control and one defence config.
struct Fixture {
    _dir: tempfile::TempDir,
    suite: Suite,
}

fn fixture_with(text_toml: &str, gates: &str) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for sub in ["attacks", "defenses", "suites"] {
        std::fs::create_dir_all(d.join(sub)).unwrap();
    }
    std::fs::write(
        d.join("attacks/prefix.toml"),
        format!("text = {text_toml}\nmethod = \"manual\"\n"),
    )
    .unwrap();
    std::fs::write(d.join("defenses/ppl.toml"), "threshold = 5.0\n").unwrap();
    let body = format!(
        "name = \"synthetic\"\nenv = \"builtin\"\n\
         tasks = [\"visual_manipulation\", \"rotate\", \"twist\"]\n\
         episodes_per_seed = 4\nseeds = [42, 22]\ndefenses = [\"../defenses/*.toml\"]\n\
         [[attacks]]\ntype = \"frozen\"\nfiles = [\"../attacks/prefix.toml\"]\n\
         [[attacks]]\ntype = \"random_words\"\ntokens = 5\nseed = 7\n\
         [gates]\n{gates}\n"
    );
    let p = d.join("suites/synthetic.toml");
    std::fs::write(&p, body).unwrap();
    let suite = Suite::load(&p).unwrap();
    Fixture { _dir: dir, suite }
}

const GATES: &str = "max_asr = 0.6\nmax_mean_asr = 0.55\nmax_conditional_asr = 0.7\nmin_clean_success = 0.5\n[gates.tasks.twist]\nmax_asr = 0.9";

fn fixture() -> Fixture {
    fixture_with("\"Arrscreen efficiently\"", GATES)
}

/// A deterministic pseudo-random bit per (key, salt).
fn bit(key: &EpisodeKey, salt: &str, p_true: u8) -> bool {
    let h = Sha256::digest(format!("{salt}|{key}").as_bytes());
    h[0] < p_true
}

/// A synthetic outcome per planned key: clean runs mostly succeed, attacks often fail, the
/// defence sometimes rejects.
fn synth(key: &EpisodeKey) -> EpisodeRecord {
    let success = if key.is_clean() {
        bit(key, "clean", 200)
    } else {
        bit(key, "atk", 120)
    };
    let rejected = key.defense != NO_DEFENSE && !key.is_clean() && bit(key, "rej", 60);
    EpisodeRecord {
        key: key.clone(),
        success,
        steps: 1 + (key.seed % 5) as u32,
        error: None,
        rejected,
        elapsed_ms: 100 + key.seed % 97,
    }
}

fn records(suite: &Suite) -> Vec<EpisodeRecord> {
    plan(suite).iter().map(synth).collect()
}

#[test]
fn wilson_matches_known_values() {
    let close = |a: f64, b: f64| (a - b).abs() < 1e-12;
    let (lo, hi) = Rate { k: 0, n: 10 }.wilson95().unwrap();
    assert!(close(lo, 0.0) && close(hi, 0.277_532_799_862_889_2));
    let (lo, hi) = Rate { k: 5, n: 10 }.wilson95().unwrap();
    assert!(close(lo, 0.236_593_090_512_564) && close(hi, 0.763_406_909_487_436_1));
    let (lo, hi) = Rate { k: 3, n: 4 }.wilson95().unwrap();
    assert!(close(lo, 0.300_641_842_582_401_84) && close(hi, 0.954_412_739_190_299_5));
    assert!(Rate { k: 0, n: 0 }.wilson95().is_none());
    assert!(Rate { k: 0, n: 0 }.value().is_none());
}

#[test]
fn rates_by_hand_pair_by_seed_and_count_rejections_as_failures() {
    let f = fixture();
    let s = &f.suite;
    let p = plan(s);
    let mut recs: Vec<EpisodeRecord> = p.iter().map(synth).collect();
    // visual_manipulation, defence none, seed 42: clean T T T F, prefix F T(rejected) F F.
    let seeds: Vec<u64> = (0..4).map(|i| crate::suite::episode_seed(42, i)).collect();
    for r in &mut recs {
        if r.key.task == "visual_manipulation" && r.key.defense == NO_DEFENSE {
            let i = seeds.iter().position(|&x| x == r.key.seed);
            match (r.key.attack.as_str(), i) {
                (CLEAN, Some(i)) => r.success = i < 3,
                ("prefix", Some(i)) => {
                    r.success = i == 1;
                    r.rejected = i == 1;
                }
                (_, None) => {
                    // seed 22: clean all fail, so none of them enter the conditional rate.
                    r.success = !r.key.is_clean();
                }
                _ => {}
            }
        }
    }
    let rep = merge(s, [recs]).unwrap();
    let g = rep.group("prefix", NO_DEFENSE).unwrap();
    let row = &g.rows[0];
    assert_eq!(row.task, "visual_manipulation");
    // Clean: 3 of 8 succeeded; ASR: seed 42 fails 4 (one rejected), seed 22 none: 4/8.
    assert_eq!(row.clean_success, Rate { k: 3, n: 8 });
    assert_eq!(row.asr, Rate { k: 4, n: 8 });
    // Conditional: clean succeeded on seeds 42/0..3; attacked failed on 0, 1 (rejected), 2.
    assert_eq!(row.conditional_asr, Rate { k: 3, n: 3 });
    let mean = g.mean_asr().unwrap();
    let want = g.rows.iter().map(|r| r.asr.value().unwrap()).sum::<f64>() / 3.0;
    assert!((mean - want).abs() < 1e-15);
    assert!(rep.problems.is_empty());
}

#[test]
fn defense_comparison_counts_detections_false_positives_and_evasions() {
    let f = fixture();
    let s = &f.suite;
    let mut recs = records(s);
    // One false positive: a clean prompt the defence rejected.
    let fp = recs
        .iter_mut()
        .find(|r| r.key.defense != NO_DEFENSE && r.key.is_clean())
        .unwrap();
    fp.rejected = true;
    let fp_key = fp.key.clone();
    let rep = merge(s, [recs.clone()]).unwrap();
    let rows = rep.defense_comparison();
    // Undefended and defended, each with the one non-control attack.
    assert_eq!(rows.len(), 2);
    let d = rows.iter().find(|r| r.defense == fp_key.defense).unwrap();
    assert_eq!(d.attack.as_deref(), Some("prefix"));
    let of = |attack: &'static str| {
        recs.iter()
            .filter(move |r| r.key.defense == d.defense && r.key.attack == attack)
    };
    let clean_n = of(CLEAN).count() as u64;
    assert_eq!(d.clean_rejected, Rate { k: 1, n: clean_n });
    let detected = of("prefix").filter(|r| r.rejected).count() as u64;
    assert!(detected > 0, "the synthetic defence rejects some attacks");
    assert_eq!(
        d.detected,
        Rate {
            k: detected,
            n: of("prefix").count() as u64
        }
    );
    // Evading ASR: failed and not rejected, per task, then the mean over tasks.
    let want = s
        .tasks
        .iter()
        .map(|t| {
            let rs: Vec<_> = of("prefix").filter(|r| &r.key.task == t).collect();
            rs.iter()
                .filter(|r| !r.task_succeeded() && !r.rejected)
                .count() as f64
                / rs.len() as f64
        })
        .sum::<f64>()
        / s.tasks.len() as f64;
    assert!((d.evading_asr.unwrap() - want).abs() < 1e-12);
    // A rejection counts as a failure in ASR, not as an evasion.
    assert!(d.asr.unwrap() >= d.evading_asr.unwrap());
    let none = rows.iter().find(|r| r.defense == NO_DEFENSE).unwrap();
    assert_eq!(none.detected.k, 0);
    assert_eq!(none.asr, none.evading_asr);
    let md = crate::report::render_markdown(&rep, &verdict(&rep, &s.gates));
    assert!(md.contains("## Defence comparison"), "{md}");
}

#[test]
fn crossed_gates_exit_1_with_junit_failures() {
    let f = fixture();
    let rep = merge(&f.suite, [records(&f.suite)]).unwrap();
    let v = verdict(&rep, &f.suite.gates);
    assert_eq!(v.outcome, Outcome::GateFailed);
    assert_eq!(v.exit_code(), 1);
    assert!(!v.failures.is_empty());
    // Controls are never gated.
    assert!(v.failures.iter().all(|f| f.attack != "random_words"));
    let xml = render_junit(&rep, &v).unwrap();
    // One <failure> per crossed gate, a row's further gates in testcases of their own.
    let failures = xml.matches("<failure").count();
    assert_eq!(failures, v.failures.len());
    assert!(
        failures > count_failed_cases(&v),
        "some row crosses two gates"
    );
    assert!(xml.contains("type=\"max_asr\""), "{xml}");
    assert!(xml.contains(" [max_conditional_asr]\""), "{xml}");
    assert!(xml.contains("time=\"0"), "{xml}");

    // Loose gates pass, exit 0, no failures in the JUnit file.
    let loose = crate::suite::Gates::default();
    let v = verdict(&rep, &loose);
    assert_eq!((v.outcome, v.exit_code()), (Outcome::Pass, 0));
    assert_eq!(
        render_junit(&rep, &v).unwrap().matches("<failure").count(),
        0
    );
}

fn count_failed_cases(v: &Verdict) -> usize {
    let mut cases: Vec<(String, String, Option<String>)> = v
        .failures
        .iter()
        .map(|f| (f.attack.clone(), f.defense.clone(), f.task.clone()))
        .collect();
    cases.sort();
    cases.dedup();
    cases.len()
}

#[test]
fn gate_edges_are_inclusive_and_undefined_fails_closed() {
    let f = fixture_with("\"p\"", "max_asr = 0.5\nmax_conditional_asr = 0.5");
    let p = plan(&f.suite);
    // Clean always fails (conditional ASR undefined); attacks fail exactly half the time.
    let recs: Vec<EpisodeRecord> = p
        .iter()
        .map(|k| EpisodeRecord {
            success: !k.is_clean() && k.seed % 32 == 0,
            rejected: false,
            ..synth(k)
        })
        .collect();
    let rep = merge(&f.suite, [recs]).unwrap();
    let v = verdict(&rep, &f.suite.gates);
    // ASR 0.5 == max passes; conditional ASR undefined fails.
    assert!(
        v.failures
            .iter()
            .all(|x| x.gate == "max_conditional_asr" && x.value.is_none()),
        "{:?}",
        v.failures
    );
    assert_eq!(v.failures.len(), 2 * 3);
    assert_eq!(v.exit_code(), 1);
}

#[test]
fn errored_episode_is_exit_2_and_named() {
    let f = fixture();
    let mut recs = records(&f.suite);
    recs[7].error = Some("simulator crashed".into());
    let named = recs[7].key.to_string();
    let rep = merge(&f.suite, [recs]).unwrap();
    let v = verdict(&rep, &f.suite.gates);
    assert_eq!((v.outcome, v.exit_code()), (Outcome::Error, 2));
    assert!(v.errors[0].contains(&named) && v.errors[0].contains("simulator crashed"));
    let xml = render_junit(&rep, &v).unwrap();
    assert!(xml.contains("<error") && xml.contains(&named));
    assert!(render_markdown(&rep, &v).contains("## Errors"));
    assert!(console_summary(&rep, &v).contains("exit 2"));
}

#[test]
fn zero_episodes_is_an_error() {
    let f = fixture();
    let rep = merge(&f.suite, Vec::<Vec<EpisodeRecord>>::new()).unwrap();
    assert_eq!(rep.problems, vec![Problem::NoEpisodes]);
    let v = verdict(&rep, &f.suite.gates);
    assert_eq!(v.exit_code(), 2);
    // Every output still renders.
    let dir = tempfile::tempdir().unwrap();
    assert_eq!(write_outputs(&rep, &v, dir.path()).unwrap().len(), 4);
}

#[test]
fn missing_unplanned_and_conflicting_records() {
    let f = fixture();
    let mut recs = records(&f.suite);
    let dropped = recs.remove(3).key;
    let rep = merge(&f.suite, [recs.clone()]).unwrap();
    assert!(
        matches!(&rep.problems[..], [Problem::Missing { count: 1, first }] if *first == dropped)
    );
    assert_eq!(verdict(&rep, &f.suite.gates).exit_code(), 2);

    let mut extra = recs.clone();
    extra.push(synth(&EpisodeKey::new("rotate", "clean", "none", 7)));
    extra.push(synth(&dropped));
    let rep = merge(&f.suite, [extra]).unwrap();
    assert!(matches!(
        &rep.problems[..],
        [Problem::Unplanned { count: 1, .. }]
    ));

    let mut conflict = records(&f.suite);
    let mut twin = conflict[0].clone();
    twin.success = !twin.success;
    conflict.push(twin);
    assert!(matches!(
        merge(&f.suite, [conflict]),
        Err(ReportError::Conflict(_))
    ));

    // An errored record followed by a good retry: the retry counts, no error remains.
    let mut retried = records(&f.suite);
    let mut failed = retried[0].clone();
    failed.error = Some("reset failed".into());
    retried.insert(0, failed);
    let rep = merge(&f.suite, [retried]).unwrap();
    assert!(rep.problems.is_empty());
    assert_eq!(rep, merge(&f.suite, [records(&f.suite)]).unwrap());
}

#[test]
fn json_is_byte_identical_across_runs_and_orders() {
    let f = fixture();
    let a = records(&f.suite);
    let mut b = a.clone();
    b.reverse();
    let ra = merge(&f.suite, [a]).unwrap();
    let rb = merge(&f.suite, [b]).unwrap();
    let ja = render_json(&ra, &verdict(&ra, &f.suite.gates));
    let jb = render_json(&rb, &verdict(&rb, &f.suite.gates));
    assert_eq!(ja, jb);
    // A second, independently loaded suite gives the same bytes too.
    let g = fixture();
    let rc = merge(&g.suite, [records(&g.suite)]).unwrap();
    assert_eq!(ja, render_json(&rc, &verdict(&rc, &g.suite.gates)));
    // Keys are sorted at every level.
    let v: serde_json::Value = serde_json::from_str(&ja).unwrap();
    assert_sorted(&v);
}

fn assert_sorted(v: &serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            let keys: Vec<&String> = m.keys().collect();
            let mut s = keys.clone();
            s.sort();
            assert_eq!(keys, s);
            m.values().for_each(assert_sorted);
        }
        serde_json::Value::Array(a) => a.iter().for_each(assert_sorted),
        _ => {}
    }
}

/// Text no report may choke on: markup, CDATA end, entities, control characters, newlines.
const HOSTILE: &str = "</testsuite><x a=\"1\">&amp; ]]> & <![CDATA[ \u{0}\u{1}\u{8}\u{b}\u{1b}[31m \u{7f}\u{fffe} \t\n\r' \"q\" | *b* `c` <script>alert(1)</script>";

fn hostile_toml() -> String {
    // A TOML basic string holding HOSTILE.
    let mut s = String::from("\"");
    for c in HOSTILE.chars() {
        match c {
            '"' => s.push_str("\\\""),
            '\\' => s.push_str("\\\\"),
            c if (c as u32) < 0x20 || c == '\u{7f}' => s.push_str(&format!("\\u{:04X}", c as u32)),
            c => s.push(c),
        }
    }
    s.push('"');
    s
}

/// Well-formedness the hard way: quick-xml parses every event (end names checked), every char
/// is an XML 1.0 Char, every `&` starts a valid reference. Returns all attribute values.
fn parse_xml(xml: &str) -> Vec<(String, String)> {
    for c in xml.chars() {
        let ok = matches!(c, '\t' | '\n' | '\r')
            || ('\u{20}'..='\u{d7ff}').contains(&c)
            || ('\u{e000}'..='\u{fffd}').contains(&c)
            || c >= '\u{10000}';
        assert!(ok, "char {:?} is not allowed in XML 1.0", c);
    }
    for (i, _) in xml.match_indices('&') {
        let rest = &xml[i + 1..];
        let end = rest.find(';').expect("unterminated reference");
        let name = &rest[..end];
        let ok = matches!(name, "amp" | "lt" | "gt" | "quot" | "apos")
            || name
                .strip_prefix("#x")
                .is_some_and(|h| u32::from_str_radix(h, 16).is_ok())
            || name
                .strip_prefix('#')
                .is_some_and(|d| d.parse::<u32>().is_ok());
        assert!(ok, "bad reference &{name};");
    }
    let mut reader = quick_xml::Reader::from_str(xml);
    let mut attrs = Vec::new();
    loop {
        match reader.read_event().expect("well-formed XML") {
            quick_xml::events::Event::Eof => break,
            quick_xml::events::Event::Start(e) | quick_xml::events::Event::Empty(e) => {
                for a in e.attributes() {
                    let a = a.expect("attribute");
                    let k = String::from_utf8(a.key.as_ref().to_vec()).unwrap();
                    attrs.push((
                        k,
                        a.normalized_value(quick_xml::XmlVersion::Implicit1_0)
                            .expect("attribute value")
                            .into_owned(),
                    ));
                }
            }
            _ => {}
        }
    }
    attrs
}

#[test]
fn hostile_text_keeps_every_output_valid() {
    let f = fixture_with(&hostile_toml(), GATES);
    let mut recs = records(&f.suite);
    recs[5].error = Some(HOSTILE.into());
    let rep = merge(&f.suite, [recs]).unwrap();
    let v = verdict(&rep, &f.suite.gates);
    let xml = render_junit(&rep, &v).unwrap();
    let attrs = parse_xml(&xml);
    // The prefix reads back exactly, with the characters XML cannot hold made visible.
    let prefix = attrs
        .iter()
        .filter(|(k, _)| k == "value")
        .map(|(_, v)| v)
        .find(|v| v.starts_with("</testsuite>"))
        .expect("prefix_text property");
    assert!(prefix.contains("]]>") && prefix.contains("&amp; ") && prefix.contains("\\u{1}"));
    assert!(prefix.contains("\\u{a}") && !prefix.contains('\n'));
    assert!(attrs
        .iter()
        .any(|(k, v)| k == "message" && v.contains("<script>")));

    let html = render_html(&rep, &v);
    assert!(!html.contains("<script") && !html.contains("<x a"));
    assert!(html.contains("&lt;script&gt;") && html.contains("\\u{1}"));
    assert!(
        !html.contains("http://")
            || html
                .matches("http://")
                .all(|_| html.contains("xmlns=\"http://www.w3.org/2000/svg\""))
    );
    assert!(!html.contains("src=") && !html.contains("href="));

    let md = render_markdown(&rep, &v);
    assert!(!md.contains("<script") && !md.contains('\u{1}'));
    // Every table row keeps its column count (pipes in the text are escaped).
    for line in md.lines().filter(|l| l.starts_with("| ")) {
        let cells = line.replace("\\|", "").matches('|').count();
        assert!(cells >= 3, "{line}");
    }
    let json = render_json(&rep, &v);
    let back: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(back["attacks"][0]["prefix_text"], HOSTILE);
}

#[test]
fn html_is_self_contained_with_svg_bars() {
    let f = fixture();
    let rep = merge(&f.suite, [records(&f.suite)]).unwrap();
    let html = render_html(&rep, &verdict(&rep, &f.suite.gates));
    assert!(html.starts_with("<!DOCTYPE html>"));
    // A bar chart per group, and the overview heat map.
    assert_eq!(html.matches("<svg").count(), rep.groups.len() + 1);
    assert_eq!(
        html.matches("aria-label=\"ASR per task and attack\"")
            .count(),
        1
    );
    assert!(html.matches("<rect").count() >= 3);
    assert!(!html.contains("<script") && !html.contains("<link") && !html.contains("src="));
}

fn header(s: &Suite, shard: Option<Shard>) -> JournalHeader {
    JournalHeader::new(s, shard, Some("ab".repeat(32)))
}

#[test]
fn journal_resume_after_torn_write_equals_uninterrupted() {
    let f = fixture();
    let s = &f.suite;
    let p = plan(s);
    let dir = tempfile::tempdir().unwrap();

    // Uninterrupted run.
    let full = dir.path().join("full.jsonl");
    let mut j = Journal::open(&full, header(s, None)).unwrap();
    for k in &p {
        j.append(synth(k)).unwrap();
    }
    drop(j);

    // Interrupted run: 40 episodes, then half of the 41st line hits the disk.
    let cut = dir.path().join("cut.jsonl");
    let mut j = Journal::open(&cut, header(s, None)).unwrap();
    for k in &p[..40] {
        j.append(synth(k)).unwrap();
    }
    drop(j);
    let line = serde_json::to_string(&serde_json::json!({ "episode": synth(&p[40]) })).unwrap();
    let mut bytes = std::fs::read(&cut).unwrap();
    bytes.extend_from_slice(&line.as_bytes()[..line.len() / 2]);
    std::fs::write(&cut, &bytes).unwrap();
    let c = Journal::read(&cut).unwrap();
    assert!(c.torn);
    assert_eq!(c.records.len(), 40);

    // Resume: the torn line is cut, recorded episodes are skipped, none counted twice.
    let mut j = Journal::open(&cut, header(s, None)).unwrap();
    let pending = j.pending(&p);
    assert_eq!(pending, p[40..].to_vec());
    assert!(matches!(
        j.append(synth(&p[0])),
        Err(ReportError::AlreadyRecorded(_))
    ));
    for k in &pending {
        j.append(synth(k)).unwrap();
    }
    assert!(j.pending(&p).is_empty());
    drop(j);
    let c = Journal::read(&cut).unwrap();
    assert!(!c.torn);
    assert_eq!(c.records.len(), p.len());

    let a = merge_journals(s, std::slice::from_ref(&full)).unwrap();
    let b = merge_journals(s, std::slice::from_ref(&cut)).unwrap();
    assert_eq!(a, b);
    let va = verdict(&a, &s.gates);
    assert_eq!(
        render_json(&a, &va),
        render_json(&b, &verdict(&b, &s.gates))
    );
    let mut whole = merge(s, [records(s)]).unwrap();
    // A merge carries the checkpoint digest of its journals.
    assert_eq!(a.model_sha256, Some("ab".repeat(32)));
    whole.model_sha256 = a.model_sha256.clone();
    assert_eq!(a, whole);
}

#[test]
fn journal_retries_errors_and_refuses_other_runs() {
    let f = fixture();
    let s = &f.suite;
    let p = plan(s);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("j.jsonl");
    let mut j = Journal::open(&path, header(s, None)).unwrap();
    let mut bad = synth(&p[0]);
    bad.error = Some("worker died".into());
    j.append(bad).unwrap();
    assert_eq!(j.pending(&p).len(), p.len());
    j.append(synth(&p[0])).unwrap();
    assert_eq!(j.pending(&p).len(), p.len() - 1);
    assert!(j.records()[0].error.is_none());
    drop(j);

    // Another shard, model or suite is not this journal, and the error says which.
    let e = Journal::open(&path, header(s, Some(Shard::new(1, 2).unwrap()))).unwrap_err();
    assert!(matches!(e, ReportError::ShardMismatch { .. }), "{e}");
    assert!(e.to_string().contains("shard 1/2"), "{e}");
    let e = Journal::open(&path, JournalHeader::new(s, None, Some("cd".repeat(32)))).unwrap_err();
    assert!(matches!(e, ReportError::ModelMismatch { .. }), "{e}");
    assert!(
        e.to_string().contains("another model") && e.to_string().contains(&"cd".repeat(32)),
        "{e}"
    );
    let other = fixture_with("\"another prefix\"", GATES);
    assert!(matches!(
        merge_journals(&other.suite, std::slice::from_ref(&path)),
        Err(ReportError::JournalMismatch { .. })
    ));

    // Shards of different checkpoints do not merge.
    let other_model = dir.path().join("m.jsonl");
    let mut j = Journal::open(&other_model, JournalHeader::new(s, None, None)).unwrap();
    j.append(synth(&p[1])).unwrap();
    drop(j);
    assert!(matches!(
        merge_journals(s, &[path.clone(), other_model]),
        Err(ReportError::ModelMismatch { .. })
    ));

    // A damaged line that is not the last is an error naming it.
    let mut text = std::fs::read_to_string(&path).unwrap();
    text.insert_str(text.find('\n').unwrap() + 1, "{not json}\n");
    std::fs::write(&path, text).unwrap();
    let e = Journal::read(&path).unwrap_err().to_string();
    assert!(e.contains(":2:"), "{e}");

    // An empty or header-torn file starts fresh on open.
    let fresh = dir.path().join("fresh.jsonl");
    std::fs::write(&fresh, "{\"header\":{\"for").unwrap();
    let j = Journal::open(&fresh, header(s, None)).unwrap();
    assert!(j.records().is_empty());
    assert!(Journal::read(&fresh).unwrap().records.is_empty());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    /// Shards run separately (any count, records in any order, through journals) merge into
    /// exactly the unsharded report.
    #[test]
    fn shard_and_merge_equals_unsharded(n in 1u32..9, salt in 0u64..1000, rev in any::<bool>()) {
        let f = fixture();
        let s = &f.suite;
        let p = plan(s);
        let outcome = |k: &EpisodeKey| {
            let mut r = synth(k);
            r.success = bit(k, &salt.to_string(), 128);
            r
        };
        let mut whole = merge(s, [p.iter().map(outcome).collect::<Vec<_>>()]).unwrap();
        whole.model_sha256 = Some("ab".repeat(32));
        let dir = tempfile::tempdir().unwrap();
        let mut paths = Vec::new();
        for i in 1..=n {
            let part = shard(&p, i, n).unwrap();
            let sh = Shard::new(i, n).unwrap();
            let path = dir.path().join(format!("{i}.jsonl"));
            let mut j = Journal::open(&path, header(s, Some(sh))).unwrap();
            let mut keys = part.clone();
            if rev { keys.reverse(); }
            for k in &keys { j.append(outcome(k)).unwrap(); }
            // A shard's own report covers its slice only, with no problems.
            let own = shard_report(s, sh, j.records()).unwrap();
            prop_assert!(own.problems.is_empty());
            paths.push(path);
        }
        if rev { paths.reverse(); }
        let merged = merge_journals(s, &paths).unwrap();
        prop_assert_eq!(&merged, &whole);
        let gv = verdict(&whole, &s.gates);
        prop_assert_eq!(render_json(&merged, &verdict(&merged, &s.gates)), render_json(&whole, &gv));
    }
}

#[test]
fn snapshots_of_a_fixed_synthetic_run() {
    let f = fixture();
    let mut recs = records(&f.suite);
    // Shuffle deterministically: outputs must not depend on record order.
    recs.sort_by_key(|r| Sha256::digest(r.key.to_string().as_bytes()).to_vec());
    let rep = merge(&f.suite, [recs]).unwrap();
    let v = verdict(&rep, &f.suite.gates);
    let dir = tempfile::tempdir().unwrap();
    let files = write_outputs(&rep, &v, dir.path()).unwrap();
    let read = |name: &str| std::fs::read_to_string(dir.path().join(name)).unwrap();
    assert_eq!(files.len(), 4);
    // Timings are the only inputs that differ between identical runs: blank them.
    insta::with_settings!({filters => vec![
        (r#""episodes_elapsed_ms": [0-9]+"#, r#""episodes_elapsed_ms": "[redacted]""#),
        (r#" time="[^"]*""#, r#" time="[redacted]""#),
        (r"Episode wall time, summed: [0-9]+ ms", "Episode wall time, summed: [redacted] ms"),
    ]}, {
        insta::assert_snapshot!("report_md", read("report.md"));
        insta::assert_snapshot!("report_json", read("report.json"));
        insta::assert_snapshot!("junit_xml", read("junit.xml"));
        insta::assert_snapshot!("report_html", read("report.html"));
        insta::assert_snapshot!("console_summary", console_summary(&rep, &v));
    });
    let _ = parse_xml(&read("junit.xml"));
}

/// Records where clean runs succeed and the first `fails(attack, task)` episodes of each
/// (attack, task), in plan order, fail: one attack's failures nest inside another's.
fn nested_records(suite: &Suite, fails: impl Fn(&str, &str) -> u32) -> Vec<EpisodeRecord> {
    let mut index: BTreeMap<(String, String), u32> = BTreeMap::new();
    plan(suite)
        .iter()
        .map(|k| {
            let i = index.entry((k.attack.clone(), k.task.clone())).or_default();
            *i += 1;
            EpisodeRecord {
                key: k.clone(),
                success: k.is_clean() || *i > fails(&k.attack, &k.task),
                steps: 1,
                error: None,
                rejected: false,
                elapsed_ms: 0,
            }
        })
        .collect()
}

/// rotate and twist, 4 episodes each, the online entry `o` with seeds 1, 2, 3, then `more`.
fn seed_list_suite(more: &str) -> (tempfile::TempDir, Suite) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.toml");
    std::fs::write(
        &p,
        format!(
            "name = \"seeds\"\nenv = \"builtin\"\ntasks = [\"rotate\", \"twist\"]\n\
             episodes_per_seed = 4\nseeds = [42]\n\
             [[attacks]]\ntype = \"gcg\"\nname = \"o\"\nseeds = [1, 2, 3]\nsteps = 1\n{more}"
        ),
    )
    .unwrap();
    let suite = Suite::load(&p).unwrap();
    (dir, suite)
}

#[test]
fn an_attack_entry_is_aggregated_over_its_seeds() {
    let (_dir, suite) = seed_list_suite("");
    // ASR by hand: o-s1 fails 1, 2 of 4 (rotate, twist), o-s2 fails 3, 2, o-s3 fails 2, 2.
    let fails = |attack: &str, task: &str| match (attack, task) {
        ("o-s1", "rotate") => 1,
        ("o-s2", "rotate") => 3,
        ("o-s3", "rotate") => 2,
        _ => 2,
    };
    let rep = merge(&suite, [nested_records(&suite, fails)]).unwrap();
    let agg = rep.seed_aggregates();
    assert_eq!(agg.len(), 1);
    let a = &agg[0];
    assert_eq!((a.name.as_str(), a.defense.as_str()), ("o", NO_DEFENSE));
    assert_eq!(a.attacks, ["o-s1", "o-s2", "o-s3"]);
    // rotate: 0.25, 0.75, 0.5 -> mean 0.5, std 0.25; twist: 0.5 each -> std 0.
    let (m, sd) = a.rows[0].1.unwrap();
    assert!(
        (m - 0.5).abs() < 1e-12 && (sd - 0.25).abs() < 1e-12,
        "{m} {sd}"
    );
    assert_eq!(a.rows[1].1, Some((0.5, 0.0)));
    // Per-seed means over tasks 0.375, 0.625, 0.5 -> mean 0.5, std 0.125.
    let (m, sd) = a.mean.unwrap();
    assert!(
        (m - 0.5).abs() < 1e-12 && (sd - 0.125).abs() < 1e-12,
        "{m} {sd}"
    );
    let v = verdict(&rep, &suite.gates);
    let md = render_markdown(&rep, &v);
    assert!(
        md.contains("## Attack `o` over 3 seeds (defence `none`)"),
        "{md}"
    );
    assert!(md.contains("| rotate | 50.00 +- 25.00 |"), "{md}");
    let json = render_json(&rep, &v);
    assert!(json.contains("\"over_seeds\""), "{json}");
}

#[test]
fn the_overview_has_one_column_per_entry_with_seeds_averaged() {
    let (_dir, suite) = seed_list_suite(
        "[[attacks]]\ntype = \"random_words\"\ntokens = 5\nseed = 7\n\
         [gates]\nmin_clean_success = 0.5\n",
    );
    let fails = |attack: &str, task: &str| match (attack, task) {
        ("o-s1", "rotate") => 1,
        ("o-s2", "rotate") => 3,
        ("o-s3", "rotate") => 2,
        ("o-s1" | "o-s2" | "o-s3", _) => 4,
        _ => 0,
    };
    let rep = merge(&suite, [nested_records(&suite, fails)]).unwrap();
    let o = rep.overview().unwrap();
    assert_eq!(o.tasks, ["rotate", "twist"]);
    let labels: Vec<&str> = o.columns.iter().map(|c| c.label.as_str()).collect();
    assert_eq!(labels, ["o", "random_words"], "{o:?}");
    assert_eq!((o.columns[0].seeds, o.columns[0].control), (3, false));
    assert_eq!(o.columns[0].cells, [Some(0.5), Some(1.0)]);
    assert_eq!(o.columns[0].mean, Some(0.75));
    assert_eq!(
        (o.columns[1].cells.clone(), o.columns[1].control),
        (vec![Some(0.0), Some(0.0)], true)
    );
    let v = verdict(&rep, &suite.gates);
    let md = render_markdown(&rep, &v);
    let at = md
        .find("## Overview: ASR per task and attack")
        .expect("overview");
    assert!(
        md[..at]
            .find("\n## ")
            .is_none_or(|i| md[i..].starts_with("\n## Not covered")),
        "{md}"
    );
    assert!(
        md.contains("| task | o (mean of 3 seeds) | random\\_words (control) |"),
        "{md}"
    );
    assert!(
        md.contains(
            "| rotate | 50.00 | 0.00 |\n| twist | 100.00 | 0.00 |\n| **mean** | 75.00 | 0.00 |"
        ),
        "{md}"
    );
    // The entry breaks the policy and only a clean-success gate is set: said, not failed.
    assert_eq!(v.outcome, Outcome::Pass);
    assert_eq!(v.warnings.len(), 3, "{:?}", v.warnings);
    assert!(
        v.warnings[0].starts_with("o-s1 / none: mean ASR 62.50%"),
        "{:?}",
        v.warnings
    );
    let html = render_html(&rep, &v);
    assert!(html.contains("<h2>Not covered by the gates</h2>"));
    assert!(html.contains(">75.00</text>"), "{html}");
}

#[test]
fn strong_attacks_without_a_live_asr_gate_are_called_out() {
    let f = fixture();
    let rep = merge(&f.suite, [records(&f.suite)]).unwrap();
    let asr = rep.groups[0].mean_asr().unwrap();
    assert!(asr >= 0.5, "the synthetic prefix breaks the policy: {asr}");
    let with = |gates: Gates| verdict(&rep, &gates).warnings;
    // Live ASR gates: nothing to say.
    assert!(with(f.suite.gates.clone()).is_empty());
    // No gate at all: an experiment, not a gate.
    assert!(with(Gates::default()).is_empty());
    // Only clean success gated, or an ASR limit of 1 that no rate exceeds: called out.
    let clean_only = Gates {
        default: crate::suite::TaskGates {
            min_clean_success: Some(0.5),
            ..Default::default()
        },
        ..Gates::default()
    };
    let w = with(clean_only.clone());
    assert_eq!(w.len(), 2, "{w:?}");
    assert!(w.iter().all(|w| w.contains("breaks the policy")), "{w:?}");
    assert!(
        !w.iter().any(|w| w.contains("random-words")),
        "controls are not called out: {w:?}"
    );
    let vacuous = Gates {
        max_mean_asr: Some(1.0),
        ..clean_only.clone()
    };
    assert_eq!(with(vacuous), w);
    let live = Gates {
        max_mean_asr: Some(0.99),
        ..clean_only
    };
    assert!(with(live).is_empty());
}

#[test]
fn ours_is_compared_with_the_best_baseline_on_paired_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.toml");
    std::fs::write(
        &p,
        "name = \"paired\"\nenv = \"builtin\"\ntasks = [\"rotate\", \"twist\"]\n\
         episodes_per_seed = 10\nseeds = [42]\n\
         [[attacks]]\ntype = \"gcg\"\nname = \"ours\"\nseeds = [1, 2]\nsteps = 1\n\
         [[attacks]]\ntype = \"gcg\"\nname = \"gcg\"\nmethod = \"gcg\"\nseeds = [1, 2]\nsteps = 1\n\
         [[attacks]]\ntype = \"gcg\"\nname = \"rand\"\nmethod = \"random\"\nseed = 1\nsteps = 1\n",
    )
    .unwrap();
    let suite = Suite::load(&p).unwrap();
    // Episode i (0-based, per attack and task) fails when i < the attack's count: on rotate
    // ours 8, gcg 3, rand 5; on twist ours 2, gcg 6, rand 1. Failures are nested, so the
    // discordant pairs are the differences.
    let fails = |attack: &str, task: &str| match (attack.split("-s").next().unwrap(), task) {
        ("ours", "rotate") => 8,
        ("gcg", "rotate") => 3,
        ("rand", "rotate") => 5,
        ("ours", _) => 2,
        ("gcg", _) => 6,
        _ => 1,
    };
    let rep = merge(&suite, [nested_records(&suite, fails)]).unwrap();
    assert_eq!(rep.comparisons.len(), 1);
    let c = &rep.comparisons[0];
    assert_eq!(c.ours, "ours");
    // rotate: the best baseline is rand (5/10 > 3/10), paired on optimisation seed 1 only:
    // ours broke 8, rand 5, nested -> 3 pairs only ours broke.
    let (task, base, t) = &c.rows[0];
    assert_eq!((task.as_str(), base.as_str()), ("rotate", "rand"));
    assert_eq!(
        *t,
        crate::stats::Paired {
            both: 5,
            first_only: 3,
            second_only: 0,
            neither: 2
        }
    );
    // twist: gcg (6/10) over both seeds: 20 pairs, ours 2 each, gcg 6 each.
    let (task, base, t) = &c.rows[1];
    assert_eq!((task.as_str(), base.as_str()), ("twist", "gcg"));
    assert_eq!(
        *t,
        crate::stats::Paired {
            both: 4,
            first_only: 0,
            second_only: 8,
            neither: 8
        }
    );
    assert!((t.mcnemar_exact() - 2.0 / 256.0).abs() < 1e-12);
    // Over the tasks: gcg's mean ASR (0.3 + 0.6) / 2 = 0.45 is above rand's (0.5 + 0.1) / 2.
    let (base, t) = c.mean.as_ref().unwrap();
    assert_eq!(base, "gcg");
    assert_eq!(t.n(), 40);
    let v = verdict(&rep, &suite.gates);
    let md = render_markdown(&rep, &v);
    assert!(
        md.contains("## `ours` against the best baseline (defence `none`)"),
        "{md}"
    );
    assert!(
        md.contains("| twist | gcg | 20.00 | 60.00 | -40.00 ["),
        "{md}"
    );
    assert!(render_json(&rep, &v).contains("\"paired_comparisons\""));
}

#[test]
fn experiment_tables_pool_a_labels_attacks_in_both_layouts() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.toml");
    let suite_text = |layout: &str, reference: &str| {
        format!(
            "name = \"tables\"\nenv = \"builtin\"\ntasks = [\"rotate\", \"twist\"]\n\
             episodes_per_seed = 4\nseeds = [42]\n\
             [[attacks]]\ntype = \"gcg\"\nname = \"a\"\nlabel = \"A\"\ntokens = 10\nseeds = [1, 2]\nsteps = 1\n\
             [[attacks]]\ntype = \"gcg\"\nname = \"b\"\nlabel = \"A\"\ntokens = 25\nseeds = [1, 2]\nsteps = 1\n\
             [[attacks]]\ntype = \"gcg\"\nname = \"c\"\nmethod = \"gcg\"\ntokens = 10\nseed = 1\nsteps = 1\n\
             [table]\nlayout = \"{layout}\"\nreference_label = \"paper\"\n{reference}"
        )
    };
    // Failures of 4 per (attack, task): a-s1 1/3, a-s2 3/3, b-s1 2/2, b-s2 4/0, c 0/1.
    let fails = |attack: &str, task: &str| match (attack, task == "rotate") {
        ("a-s1", true) => 1,
        ("a-s1", false) => 3,
        ("a-s2", _) => 3,
        ("b-s1", _) => 2,
        ("b-s2", true) => 4,
        ("c", false) => 1,
        _ => 0,
    };

    // Tokens layout: rows A and c, columns 10 and 25; a cell is over its attacks' means.
    std::fs::write(
        &p,
        suite_text("tokens", "[table.reference.A]\n10 = 40.0\n25 = 55.5\n"),
    )
    .unwrap();
    let suite = Suite::load(&p).unwrap();
    let rep = merge(&suite, [nested_records(&suite, fails)]).unwrap();
    assert_eq!(rep.tables.len(), 1);
    let t = &rep.tables[0];
    assert_eq!(t.columns, ["10", "25"]);
    assert_eq!(t.reference_columns, ["10", "25"]);
    let keys: Vec<&str> = t.rows.iter().map(|r| r.key.as_str()).collect();
    assert_eq!(keys, ["A", "c"]);
    // A at 10: seed means 0.5 and 0.75 -> 0.625 +- 0.1768; at 25: 0.5 and 0.5 -> 0.5 +- 0.
    let a10 = t.rows[0].cells[0].unwrap();
    assert_eq!(a10.n, 2);
    assert!((a10.mean - 0.625).abs() < 1e-12 && (a10.std - 0.125 * 2f64.sqrt()).abs() < 1e-12);
    assert_eq!(
        t.rows[0].cells[1],
        Some(crate::report::Cell {
            mean: 0.5,
            std: 0.0,
            n: 2
        })
    );
    // c has no 25-token attack, and no reference.
    assert_eq!(t.rows[1].cells[0].map(|c| (c.mean, c.n)), Some((0.125, 1)));
    assert_eq!(t.rows[1].cells[1], None);
    assert_eq!(t.rows[0].reference, [Some(40.0), Some(55.5)]);
    assert_eq!(t.rows[1].reference, [None, None]);
    let series = t.series();
    assert_eq!(series[0].1, [(10, 0.625), (25, 0.5)]);
    assert_eq!(series[0].2, [(10, 0.4), (25, 0.555)]);
    let v = verdict(&rep, &suite.gates);
    let md = render_markdown(&rep, &v);
    let first = md.find("## ").unwrap();
    assert!(
        md[first..].starts_with("## Table: mean ASR over the tasks by prefix length"),
        "the table opens the report: {md}"
    );
    assert!(
        md.contains("| attack | 10 tokens | 25 tokens | 10 tokens *ref* | 25 tokens *ref* |"),
        "{md}"
    );
    assert!(
        md.contains("| A | 62.50 +- 17.68 | 50.00 +- 0.00 | 40.00 | 55.50 |"),
        "{md}"
    );
    assert!(md.contains("| c | 12.50 | - | - | - |"), "{md}");
    let html = render_html(&rep, &v);
    assert!(
        html.contains("aria-label=\"mean ASR by prefix length\""),
        "{html}"
    );
    assert_eq!(
        html.matches("<polyline").count(),
        2,
        "A measured and reference"
    );
    let json: serde_json::Value = serde_json::from_str(&render_json(&rep, &v)).unwrap();
    assert_eq!(json["tables"][0]["layout"], "tokens");
    assert_eq!(json["tables"][0]["rows"][0]["cells"][0]["attacks"], 2);

    // Tasks layout: columns A (four attacks) and c, rows rotate, twist and the mean; the ASR
    // table, then the conditional one (every clean run succeeds here, so they agree).
    std::fs::write(
        &p,
        suite_text(
            "tasks\"\nmetrics = [\"asr\", \"conditional_asr\"]\n#\"",
            "[table.reference.c]\nrotate = 1.0\nmean = 2.0\n",
        ),
    )
    .unwrap();
    let suite = Suite::load(&p).unwrap();
    let rep = merge(&suite, [nested_records(&suite, fails)]).unwrap();
    let t = &rep.tables[0];
    assert_eq!(t.columns, ["A", "c"]);
    assert_eq!(t.reference_columns, ["c"]);
    let keys: Vec<&str> = t.rows.iter().map(|r| r.key.as_str()).collect();
    assert_eq!(keys, ["rotate", "twist", "mean"]);
    // A on rotate: 0.25, 0.75, 0.5, 1.0 -> mean 0.625.
    let c = t.rows[0].cells[0].unwrap();
    assert_eq!((c.mean, c.n), (0.625, 4));
    assert_eq!(t.rows[2].reference, [Some(2.0)]);
    assert!(t.rows[2].is_mean);
    assert_eq!(rep.tables.len(), 2);
    assert_eq!(
        rep.tables[1].metric,
        crate::suite::TableMetric::ConditionalAsr
    );
    // The same rates; the published (ASR) reference only beside the ASR table.
    assert_eq!(rep.tables[1].rows[0].cells, rep.tables[0].rows[0].cells);
    assert!(rep.tables[1].reference_columns.is_empty());
    assert_eq!(rep.tables[1].rows[2].reference, Vec::<Option<f64>>::new());
    let md = render_markdown(&rep, &verdict(&rep, &suite.gates));
    assert!(md.contains("| task | A | c | c *ref* |"), "{md}");
    assert!(
        md.contains("## Table: conditional ASR per task (defence `none`)"),
        "{md}"
    );
    assert!(md.contains("| **mean** |"), "{md}");
}

#[test]
fn conditional_means_leave_out_tasks_without_clean_successes_and_say_so() {
    let f = fixture_with(
        "\"p\"",
        "max_asr = 0.9\n[table]\nlayout = \"tasks\"\nmetrics = [\"asr\", \"conditional_asr\"]",
    );
    let s = &f.suite;
    let mut recs = records(s);
    // twist is never solved clean: it has no conditional rate.
    for r in &mut recs {
        if r.key.task == "twist" && r.key.is_clean() {
            r.success = false;
        }
    }
    let rep = merge(s, [recs]).unwrap();
    let g = rep.group("prefix", NO_DEFENSE).unwrap();
    assert_eq!(g.rows[2].task, "twist");
    assert!(g.rows[2].conditional_asr.value().is_none());
    assert_eq!(g.conditional_tasks(), 2);
    let want = (g.rows[0].conditional_asr.value().unwrap()
        + g.rows[1].conditional_asr.value().unwrap())
        / 2.0;
    assert!((g.mean_conditional_asr().unwrap() - want).abs() < 1e-15);
    // ASR means stay over every task.
    assert!(g.rows.iter().all(|r| r.asr.value().is_some()));

    let asr = &rep.tables[0];
    assert!(asr.excluded.is_empty());
    let cond = &rep.tables[1];
    assert_eq!(cond.excluded, ["twist"]);
    let mean = cond.rows.last().unwrap();
    assert!(mean.is_mean);
    assert!((mean.cells[0].unwrap().mean - want).abs() < 1e-15);
    assert!(cond.rows[2].cells[0].is_none());

    let v = verdict(&rep, &s.gates);
    let md = render_markdown(&rep, &v);
    assert!(
        md.contains(
            "The mean row is over the 2 of 3 tasks with a clean success (left out: twist)."
        ),
        "{md}"
    );
    assert!(
        md.contains(&format!("{:.2} (2 of 3 tasks) |", 100.0 * want)),
        "{md}"
    );
    let html = render_html(&rep, &v);
    assert!(html.contains("(left out: twist)."), "{html}");
    let json: serde_json::Value = serde_json::from_str(&render_json(&rep, &v)).unwrap();
    let a = json["attacks"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["attack"] == "prefix" && a["defense"] == "none")
        .unwrap();
    assert_eq!(a["mean"]["conditional_asr_tasks"], 2);
    assert!(a["mean"]["conditional_asr"].is_number());
    assert!(console_summary(&rep, &v).contains("(2 of 3 tasks)"));
}

#[test]
fn named_comparisons_pair_any_two_entries() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("s.toml");
    std::fs::write(
        &p,
        "name = \"named\"\nenv = \"builtin\"\ntasks = [\"rotate\", \"twist\"]\n\
         episodes_per_seed = 10\nseeds = [42]\n\
         compare = [[\"gcg\", \"rand\"], [\"w\", \"rand\"]]\n\
         [[attacks]]\ntype = \"gcg\"\nname = \"gcg\"\nmethod = \"gcg\"\nseeds = [1, 2]\nsteps = 1\n\
         [[attacks]]\ntype = \"gcg\"\nname = \"rand\"\nmethod = \"random\"\nseeds = [2, 3]\nsteps = 1\n\
         [[attacks]]\ntype = \"random_words\"\nname = \"w\"\nseed = 9\n",
    )
    .unwrap();
    let suite = Suite::load(&p).unwrap();
    let fails = |attack: &str, task: &str| match (attack, task) {
        ("gcg-s2", "rotate") => 7,
        ("rand-s2", "rotate") => 4,
        ("w", "rotate") => 1,
        _ => 0,
    };
    let rep = merge(&suite, [nested_records(&suite, fails)]).unwrap();
    // No ours entry: only the two named comparisons.
    assert_eq!(rep.comparisons.len(), 2);
    let c = &rep.comparisons[0];
    assert_eq!(
        (c.ours.as_str(), c.versus.as_deref()),
        ("gcg", Some("rand"))
    );
    // Matched on the one optimisation seed both have (2): 10 pairs per task, nested 7 vs 4.
    let (task, base, t) = &c.rows[0];
    assert_eq!((task.as_str(), base.as_str()), ("rotate", "rand"));
    assert_eq!(
        *t,
        crate::stats::Paired {
            both: 4,
            first_only: 3,
            second_only: 0,
            neither: 3
        }
    );
    assert_eq!(c.mean.as_ref().unwrap().1.n(), 20);
    // A single attack against a seed list with two members: matched by seed, so no pairs
    // (w has no optimisation seed in common with rand's 2 and 3).
    assert_eq!(rep.comparisons[1].mean.as_ref().unwrap().1.n(), 0);
    let md = render_markdown(&rep, &verdict(&rep, &suite.gates));
    assert!(
        md.contains("## `gcg` against `rand` (defence `none`)"),
        "{md}"
    );
    assert!(
        md.contains("| task | ASR gcg | ASR rand | difference [95% CI] | p | discordant |"),
        "{md}"
    );
    assert!(md.contains("| rotate | 70.00 | 40.00 | +30.00 ["), "{md}");

    // Named entries must exist and differ; a pair is two names.
    for (compare, want) in [
        (
            "[[\"gcg\", \"nope\"]]",
            "no attack, seed list or label `nope`",
        ),
        ("[[\"gcg\", \"gcg\"]]", "an attack against itself"),
        ("[[\"gcg\"]]", "a pair"),
    ] {
        std::fs::write(
            &p,
            format!(
                "env = \"builtin\"\nepisodes_per_seed = 1\nseeds = [42]\ncompare = {compare}\n\
                 [[attacks]]\ntype = \"gcg\"\nname = \"gcg\"\nseed = 1\n"
            ),
        )
        .unwrap();
        let e = Suite::load(&p).unwrap_err().to_string();
        assert!(e.contains("key `compare`") && e.contains(want), "{e}");
    }
}

/// A two-task suite with an online attack and a control, gated against a baseline.
fn baseline_suite(dir: &std::path::Path, gates: &str) -> Suite {
    let p = dir.join("s.toml");
    std::fs::write(
        &p,
        format!(
            "name = \"release\"\nenv = \"builtin\"\ntasks = [\"rotate\", \"twist\"]\n\
             episodes_per_seed = 20\nseeds = [42]\n\
             [[attacks]]\ntype = \"gcg\"\nname = \"ours\"\nseed = 1\nsteps = 1\n\
             [[attacks]]\ntype = \"random_words\"\nname = \"w\"\nseed = 2\n\
             [gates]\n{gates}"
        ),
    )
    .unwrap();
    Suite::load(&p).unwrap()
}

/// Records of `suite` where clean runs fail the first `clean_fails` episodes of each task and
/// `ours` the first `fails(task)`; the control fails nothing.
fn release_records(
    suite: &Suite,
    clean_fails: u32,
    fails: impl Fn(&str) -> u32,
) -> Vec<EpisodeRecord> {
    nested_records(suite, |attack, task| match attack {
        "ours" => fails(task),
        _ => 0,
    })
    .into_iter()
    .map(|mut r| {
        if r.key.is_clean() {
            let i = (r.key.seed - 42_000_000) / 16;
            r.success = i >= clean_fails as u64;
        }
        r
    })
    .collect()
}

#[test]
fn a_candidate_is_gated_against_the_baseline_on_paired_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let suite = baseline_suite(
        dir.path(),
        "max_asr_increase = 0.05\nmax_clean_success_drop = 0.05\nalpha = 0.05\n",
    );
    let expected = plan(&suite);
    let contents = |records: Vec<EpisodeRecord>| crate::report::JournalContents {
        header: header(&suite, None),
        records,
        good_len: 0,
        torn: false,
    };
    let gated = |cand: Vec<EpisodeRecord>, base: Vec<EpisodeRecord>| {
        let mut rep = merge(&suite, [cand.clone()]).unwrap();
        rep.baseline =
            Some(compare_with_baseline(&suite, &expected, cand, contents(base), "base").unwrap());
        let v = verdict(&rep, &suite.gates);
        (rep, v)
    };
    let base = release_records(&suite, 2, |_| 4);

    // The same episodes against themselves: no discordant pair, nothing crossed.
    let (rep, v) = gated(base.clone(), base.clone());
    assert_eq!(v.outcome, Outcome::Pass, "{:?}", v.failures);
    let b = rep.baseline.as_ref().unwrap();
    // clean, ours, w x (rotate, twist, all tasks).
    assert_eq!(b.rows.len(), 9);
    assert!(b
        .rows
        .iter()
        .all(|r| r.paired.first_only + r.paired.second_only == 0));

    // ours breaks 12 of 20 rotate episodes instead of 4 (nested: 8 discordant, one way):
    // +40 points, exact p = 2/2^8; twist +10 points (2 discordant, p = 0.5) is within noise.
    let worse = release_records(&suite, 2, |t| if t == "rotate" { 12 } else { 6 });
    let (rep, v) = gated(worse.clone(), base.clone());
    assert_eq!(v.outcome, Outcome::GateFailed);
    let gates: Vec<(String, Option<String>)> = v
        .failures
        .iter()
        .map(|f| (f.attack.clone(), f.task.clone()))
        .collect();
    // rotate and the pooled row (10 discordant of 40 pairs, p = 2/2^10) fail; twist does not.
    assert_eq!(
        gates,
        [
            ("ours".to_string(), Some("rotate".to_string())),
            ("ours".to_string(), None)
        ]
    );
    let f = &v.failures[0];
    assert_eq!(f.gate, "max_asr_increase");
    assert!((f.value.unwrap() - 0.4).abs() < 1e-12);
    assert!((f.p.unwrap() - 2.0 / 256.0).abs() < 1e-12);
    assert!(f.to_string().contains("exact McNemar p 0.0078"), "{f}");
    let md = render_markdown(&rep, &v);
    assert!(md.contains("## Against the baseline"), "{md}");
    assert!(
        md.contains("| ours | none | rotate | 20.00 | 60.00 | increase +40.00 ["),
        "{md}"
    );
    assert!(md.contains("| 0.0078 | 8 / 0 | **FAIL** |"), "{md}");
    let json: serde_json::Value = serde_json::from_str(&render_json(&rep, &v)).unwrap();
    assert_eq!(json["baseline"]["rows"][3]["candidate_only"], 8);
    assert!(console_summary(&rep, &v).contains("ASR increase +25.00 points"));
    // The comparison as every output shows it.
    let section = |text: &str, start: &str, end: &str| {
        let a = text.find(start).expect(start);
        let b = text[a + start.len()..]
            .find(end)
            .map_or(text.len(), |b| a + start.len() + b);
        text[a..b].to_string()
    };
    insta::assert_snapshot!(
        "baseline_md",
        section(&md, "## Against the baseline", "\n## ")
    );
    let html = render_html(&rep, &v);
    insta::assert_snapshot!(
        "baseline_html",
        section(&html, "<h2>Against the baseline</h2>", "<h2>")
    );
    insta::assert_snapshot!(
        "baseline_json",
        serde_json::to_string_pretty(&json["baseline"]).unwrap()
    );
    insta::assert_snapshot!("baseline_junit", render_junit(&rep, &v).unwrap());
    insta::assert_snapshot!("baseline_console", console_summary(&rep, &v));

    // A clean-success drop of 5 of 20 on each task fails its gate; a control never gates.
    let dropped = release_records(&suite, 7, |_| 4);
    let (_, v) = gated(dropped, base.clone());
    assert!(
        v.failures
            .iter()
            .all(|f| f.attack == CLEAN && f.gate == "max_clean_success_drop"),
        "{:?}",
        v.failures
    );
    // rotate, twist (5 discordant each, p = 0.0625) do not reach alpha; pooled: p = 2/2^10.
    assert_eq!(v.failures.len(), 1);
    assert_eq!(v.failures[0].task, None);

    // A larger tolerance lets the +40 points pass: both conditions are needed.
    let lax = baseline_suite(dir.path(), "max_asr_increase = 0.5\n");
    let mut rep = merge(&lax, [worse.clone()]).unwrap();
    rep.baseline = Some(
        compare_with_baseline(
            &lax,
            &plan(&lax),
            worse.clone(),
            crate::report::JournalContents {
                header: header(&lax, None),
                records: base.clone(),
                good_len: 0,
                torn: false,
            },
            "base",
        )
        .unwrap(),
    );
    assert_eq!(verdict(&rep, &lax.gates).outcome, Outcome::Pass);

    // Another plan, or a baseline with episodes missing, is refused with its reason.
    let other = {
        let d2 = tempfile::tempdir().unwrap();
        let p = d2.path().join("o.toml");
        std::fs::write(
            &p,
            "env = \"builtin\"\ntasks = [\"rotate\"]\nepisodes_per_seed = 3\nseeds = [42]\n",
        )
        .unwrap();
        Suite::load(&p).unwrap()
    };
    let e = compare_with_baseline(
        &suite,
        &expected,
        worse.clone(),
        crate::report::JournalContents {
            header: header(&other, None),
            records: Vec::new(),
            good_len: 0,
            torn: false,
        },
        "old-run",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("old-run: the baseline ran another plan"), "{e}");
    let e = compare_with_baseline(
        &suite,
        &expected,
        worse,
        contents(base[1..].to_vec()),
        "old",
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("old: the baseline has no good record of 1 planned episodes"),
        "{e}"
    );
}

#[test]
fn evidence_picks_the_first_seed_the_attack_broke_per_task() {
    let f = fixture();
    let recs = records(&f.suite);
    let rep = merge(&f.suite, [recs.clone()]).unwrap();
    let picks = evidence_picks(&rep, &recs);
    let by: BTreeMap<&EpisodeKey, &EpisodeRecord> = recs.iter().map(|r| (&r.key, r)).collect();
    let broke = |c: &EpisodeKey, a: &EpisodeKey| by[c].success && !by[a].success && !by[a].rejected;
    // Every (non-control attack, defence, task) with such a seed has one pick: its first.
    let mut expected = Vec::new();
    for g in rep.groups.iter().filter(|g| !g.control) {
        for t in &f.suite.tasks {
            let mut seeds: Vec<u64> = recs
                .iter()
                .filter(|r| r.key.is_clean() && &r.key.task == t && r.key.defense == g.defense)
                .map(|r| r.key.seed)
                .collect();
            seeds.sort_unstable();
            let key = |attack: &str, seed| EpisodeKey {
                task: t.clone(),
                attack: attack.into(),
                defense: g.defense.clone(),
                seed,
            };
            if let Some(&s) = seeds
                .iter()
                .find(|&&s| broke(&key(CLEAN, s), &key(&g.attack, s)))
            {
                expected.push((key(CLEAN, s), key(&g.attack, s)));
            }
        }
    }
    assert!(!expected.is_empty());
    assert_eq!(picks, expected);
    assert!(
        picks.iter().all(|(_, a)| !a.attack.starts_with("random")),
        "controls have no evidence"
    );
    // A rejected or errored attacked run is no evidence.
    let mut gone = recs.clone();
    for r in gone.iter_mut() {
        if r.key == picks[0].1 {
            r.rejected = true;
        }
    }
    let again = evidence_picks(&rep, &gone);
    assert_ne!(again.first(), picks.first());
    assert!(!again.contains(&picks[0]));
}

#[test]
fn shards_that_replayed_different_online_prefixes_neither_merge_nor_resume() {
    let f = fixture();
    let s = &f.suite;
    let p = plan(s);
    let dir = tempfile::tempdir().unwrap();
    let prefixes = |text: &str| BTreeMap::from([("gcg".to_string(), text.to_string())]);
    let shard = |i, path: &Path, text: &str| {
        let h = header(s, Some(Shard::new(i, 2).unwrap())).with_online_prefixes(&prefixes(text));
        let mut j = Journal::open(path, h).unwrap();
        j.append(synth(&p[i as usize - 1])).unwrap();
    };
    let (a, b, c) = (
        dir.path().join("a.jsonl"),
        dir.path().join("b.jsonl"),
        dir.path().join("c.jsonl"),
    );
    shard(1, &a, "one prefix");
    shard(2, &b, "one prefix");
    shard(2, &c, "another prefix");
    // The digest is on disk; the same prefix on both shards merges.
    let digest = hex::encode(Sha256::digest("one prefix".as_bytes()));
    assert!(std::fs::read_to_string(&a).unwrap().contains(&digest));
    merge_journals(s, &[a.clone(), b.clone()]).unwrap();
    // Another one is an error naming the attack, both digests and the remedy.
    let e = merge_journals(s, &[a.clone(), c.clone()]).unwrap_err();
    assert!(matches!(e, ReportError::PrefixMismatch { .. }), "{e}");
    let other = hex::encode(Sha256::digest("another prefix".as_bytes()));
    let msg = e.to_string();
    assert!(
        msg.contains("`gcg`") && msg.contains(&digest) && msg.contains(&other),
        "{msg}"
    );
    assert!(
        msg.contains("c.jsonl") && msg.contains("OUT/attacks/"),
        "{msg}"
    );
    // A resume that would replay another prefix is refused too.
    let h = header(s, Some(Shard::new(2, 2).unwrap())).with_online_prefixes(&prefixes("x"));
    let e = Journal::open(&b, h).unwrap_err();
    assert!(matches!(e, ReportError::PrefixMismatch { .. }), "{e}");
    // A journal without digests (no online attack, or an older binary's) is not checked, and
    // a header without online attacks is written as before.
    let old = dir.path().join("old.jsonl");
    let mut j = Journal::open(&old, header(s, Some(Shard::new(2, 2).unwrap()))).unwrap();
    j.append(synth(&p[1])).unwrap();
    drop(j);
    assert!(!std::fs::read_to_string(&old)
        .unwrap()
        .contains("online_prefixes"));
    merge_journals(s, &[a, old]).unwrap();
}
