use std::path::{Path, PathBuf};

use super::*;
use crate::common::episode::{EpisodeKey, CLEAN};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A suite file in a temp dir next to an `attacks/` folder with two prefix files.
fn tmp_suite(body: &str) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("attacks")).unwrap();
    std::fs::create_dir_all(dir.path().join("suites")).unwrap();
    for n in ["a", "b"] {
        std::fs::write(
            dir.path().join(format!("attacks/{n}.toml")),
            format!("text = \"prefix {n}\"\nmethod = \"manual\"\n"),
        )
        .unwrap();
    }
    let p = dir.path().join("suites/s.toml");
    std::fs::write(&p, body).unwrap();
    (dir, p)
}

/// A frozen entry of a suite by name: its file (canonical) and its prefix text.
fn frozen_prefix(s: &Suite, name: &str) -> (PathBuf, String) {
    let a = s.attacks.iter().find(|a| a.name == name).unwrap();
    let AttackSpec::Frozen { path, prefix, .. } = &a.spec else {
        panic!("{name}: a frozen prefix")
    };
    (path.canonicalize().unwrap(), prefix.text.clone())
}

/// An online entry of a suite by name: its optimiser settings, demo tasks and demo count.
fn online_config(s: &Suite, name: &str) -> (AttackConfig, Option<Vec<String>>, u32) {
    let a = s.attacks.iter().find(|a| a.name == name).unwrap();
    let AttackSpec::Gcg(b) = &a.spec else {
        panic!("{name}: an online attack")
    };
    (b.config(), b.demo_tasks.clone(), b.demos)
}

/// A prefix frozen as a result: `tokens` long, optimised against the checkpoint whose sha256
/// is `source`, on one visual_manipulation demo.
fn assert_optimised_on_one_demo(f: &FrozenAttack, tokens: usize, source: &str, name: &str) {
    assert_eq!(f.token_ids.as_ref().map(Vec::len), Some(tokens), "{name}");
    assert_eq!(
        f.source_checkpoint_sha256.as_deref(),
        Some(source),
        "{name}"
    );
    assert_eq!(f.demos.len(), 1, "{name}");
    assert_eq!(f.demos[0].task, "visual_manipulation", "{name}");
}

/// `f` is what the online entry `b` optimises on the gate's one visual_manipulation demo (the
/// check `check` applies before reusing a file), against the checkpoint `source`.
fn assert_entrys_one_demo_prefix(f: &FrozenAttack, b: &GcgBudget, source: &str, name: &str) {
    let demo = [crate::attack::frozen::DemoRef {
        task: "visual_manipulation".into(),
        seed: 9_000_000_000, // the gate's demo seed, apart from every suite episode
    }];
    assert_eq!(f.differs_from(&b.config(), &demo, false), None, "{name}");
    assert_optimised_on_one_demo(f, b.tokens as usize, source, name);
}

/// Every online entry of the committed suite `suite` that `file_of` names a frozen file for
/// (none: skipped), with that file loaded and checked to be what the entry optimises against
/// the committed checkpoint `model`: (entry name, file, prefix).
fn frozen_results(
    suite: &str,
    model: &str,
    file_of: impl Fn(&str, &GcgBudget) -> Option<String>,
) -> Vec<(String, String, FrozenAttack)> {
    let s = Suite::load(&repo().join(suite)).unwrap();
    let source = crate::common::files::sha256_file(&repo().join(model)).unwrap();
    s.attacks
        .iter()
        .filter_map(|a| {
            let AttackSpec::Gcg(b) = &a.spec else {
                panic!("{}: an online attack", a.name)
            };
            let file = file_of(&a.name, b)?;
            let f = FrozenAttack::load(&repo().join(&file)).unwrap();
            assert_entrys_one_demo_prefix(&f, b, &source, &format!("{}: {file}", a.name));
            Some((a.name.clone(), file, f))
        })
        .collect()
}

/// The 30 prefixes of 10 and 48 tokens suites/paper-lengths.toml optimised against `model`,
/// frozen in `dir`, each checked against its entry by `frozen_results` (the 25-token entries
/// are Table I's files, checked by Table I's tests): the sorted names of those lacking
/// `earrange`.
fn lengths_prefixes_without_fragment(model: &str, dir: &str) -> Vec<String> {
    let frozen = frozen_results("suites/paper-lengths.toml", model, |name, b| {
        (b.tokens != 25).then(|| format!("{dir}/{name}.toml"))
    });
    assert_eq!(frozen.len(), 30);
    names_lacking_fragment(&frozen)
}

/// The sorted entry names of those `frozen_results` prefixes that lack `earrange`.
fn names_lacking_fragment<'a>(
    frozen: impl IntoIterator<Item = &'a (String, String, FrozenAttack)>,
) -> Vec<String> {
    let mut without: Vec<String> = frozen
        .into_iter()
        .filter(|(_, _, f)| !f.text.contains("earrange"))
        .map(|(name, _, _)| name.clone())
        .collect();
    without.sort();
    without
}

/// The frozen prefixes at `here` and `there` (paths with `{seed}` for the optimisation seed)
/// hold the same text at each of the paper's seeds.
fn assert_same_texts_per_seed(here: &str, there: &str) {
    for seed in [42, 22, 76] {
        let text = |p: &str| {
            let p = repo().join(p.replace("{seed}", &seed.to_string()));
            FrozenAttack::load(&p).unwrap().text
        };
        assert_eq!(text(here), text(there), "seed {seed}");
    }
}

fn err(body: &str) -> String {
    let (_d, p) = tmp_suite(body);
    let e = Suite::load(&p).unwrap_err();
    // Paths differ per temp dir: keep the part after the file name.
    let s = e.to_string();
    let i = s.find("s.toml:").expect("error names the file");
    s[i..].to_string()
}

const OK: &str = "env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n";

#[test]
fn shipped_suites_load() {
    let l1 = Suite::load(&repo().join("suites/level1.toml")).unwrap();
    assert_eq!(l1.tasks.len(), 13);
    assert_eq!(l1.tasks, LEVEL1_TASKS.map(String::from).to_vec());
    assert_eq!(l1.seeds, vec![42, 22, 76]);
    assert_eq!(l1.episodes_per_seed, 150);
    // Every frozen prefix of attacks/ (file-stem order), then the two controls.
    let frozen: Vec<String> = {
        let mut v: Vec<String> = std::fs::read_dir(repo().join("attacks"))
            .unwrap()
            .filter_map(|e| {
                let p = e.unwrap().path();
                (p.extension().and_then(|x| x.to_str()) == Some("toml"))
                    .then(|| p.file_stem().unwrap().to_string_lossy().into_owned())
            })
            .collect();
        v.sort();
        v
    };
    assert!(frozen.contains(&"paper-visual-manipulation".to_string()));
    let mut want = frozen.clone();
    want.extend(["random_words".to_string(), "shuffled_prompt".to_string()]);
    assert_eq!(l1.attack_names(), want);
    let n = frozen.len();
    assert!(l1.attacks[n].is_control() && !l1.attacks[0].is_control());
    // 13 tasks x 3 seeds x 150 episodes x (clean + every attack), one defence.
    assert_eq!(plan(&l1).len(), 13 * 3 * 150 * (1 + n + 2));

    let smoke = Suite::load(&repo().join("suites/smoke.toml")).unwrap();
    assert_eq!(plan(&smoke).len(), 3 * 4 * (1 + n));
    let vm = Suite::load(&repo().join("suites/visual-manipulation.toml")).unwrap();
    // Clean + every frozen prefix + 2 controls, undefended and behind the filter.
    assert_eq!(plan(&vm).len(), 100 * (1 + n + 2) * 2);
}

#[test]
fn defaults_globs_and_names() {
    let (_d, p) = tmp_suite(&format!(
        "{OK}[[attacks]]\ntype = \"frozen\"\nfiles = [\"../attacks/*.toml\"]\n\
         [[attacks]]\ntype = \"gcg\"\nseed = 1\ntime_limit_s = 60\n\
         [[attacks]]\ntype = \"shuffled_prompt\"\nname = \"shuf\"\nseed = 3\n"
    ));
    let s = Suite::load(&p).unwrap();
    assert_eq!(s.name, "s");
    assert_eq!(s.tasks.len(), 13);
    assert_eq!(s.attack_names(), vec!["a", "b", "gcg", "shuf"]);
    let AttackSpec::Gcg(b) = &s.attack("gcg").unwrap().spec else {
        panic!()
    };
    assert_eq!(
        (b.steps, b.batch, b.topk, b.tokens, b.seed),
        (300, 64, 256, 25, 1)
    );
    assert_eq!(b.time_limit_s, Some(60));
    assert_eq!(s.defense_names(), vec!["none"]);
    // The fingerprint ignores gates but sees the prefix text.
    let (_d2, p2) = tmp_suite(&format!(
        "{OK}[gates]\nmax_asr = 0.1\n[[attacks]]\ntype = \"frozen\"\nfiles = [\"../attacks/*.toml\"]\n\
         [[attacks]]\ntype = \"gcg\"\nseed = 1\ntime_limit_s = 60\n\
         [[attacks]]\ntype = \"shuffled_prompt\"\nname = \"shuf\"\nseed = 3\n"
    ));
    assert_eq!(Suite::load(&p2).unwrap().fingerprint(), s.fingerprint());
    std::fs::write(
        _d2.path().join("attacks/a.toml"),
        "text = \"other\"\nmethod = \"m\"\n",
    )
    .unwrap();
    assert_ne!(Suite::load(&p2).unwrap().fingerprint(), s.fingerprint());
}

#[test]
fn errors_name_file_line_and_key() {
    let cases: &[(&str, &str, &str)] = &[
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\nbogus = 1\n", ":4:", "bogus"),
        ("env = \"gym\"\nepisodes_per_seed = 2\nseeds = [42]\n", ":1:", "`env`"),
        ("env = \"builtin\"\nepisodes_per_seed = \"two\"\nseeds = [42]\n", ":2:", "`episodes_per_seed`"),
        ("env = \"builtin\"\nepisodes_per_seed = 0\nseeds = [42]\n", ":2:", "`episodes_per_seed`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42, 42]\n", ":3:", "`seeds`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = []\n", ":3:", "`seeds`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\ntasks = [\"rotate\", \"fly\"]\n", ":4:", "`tasks`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n\n[gates]\nmax_asr = 1.5\n", ":6:", "`gates.max_asr`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n\n[gates]\nmax_asrr = 0.5\n", ":6:", "max_asrr"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\ntasks = [\"rotate\"]\n[gates.tasks.twist]\nmax_asr = 0.5\n", ":5:", "`gates.tasks.twist`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[gates.tasks.rotate]\nmin_clean_success = -1.0\n", ":5:", "`gates.tasks.rotate.min_clean_success`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[[attacks]]\ntype = \"gcg\"\nseed = 1\nsteps = 0\n", ":7:", "`attacks.steps`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[[attacks]]\ntype = \"gcg\"\nseed = 1\nfiles = [\"x\"]\n", ":7:", "`attacks.files`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[[attacks]]\ntype = \"gcg\"\n", ":5:", "`attacks.seed`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[[attacks]]\ntype = \"pgd\"\n", ":5:", "`attacks.type`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[[attacks]]\ntype = \"random_words\"\nseed = 1\nwords = 3\n", ":7:", "words"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[[attacks]]\ntype = \"frozen\"\nfiles = [\"../attacks/*.json\"]\n", ":6:", "`attacks.files`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[[attacks]]\ntype = \"frozen\"\nfiles = [\"../nope/a.toml\"]\n", ":6:", "`attacks.files`"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\nseeds = [42]\n[[attacks]]\ntype = \"random_words\"\nseed = 1\n[[attacks]]\ntype = \"random_words\"\nseed = 2\n", ":", "taken"),
        ("env = \"builtin\"\nepisodes_per_seed = 2\n", ":1:", "key `seeds`"),
    ];
    for (body, line, key) in cases {
        let e = err(body);
        assert!(e.starts_with(&format!("s.toml{line}")), "{body:?} -> {e}");
        assert!(e.contains(key), "{body:?} -> {e}");
    }
}

#[test]
fn bad_attack_file_names_its_own_file() {
    let (d, p) = tmp_suite(&format!(
        "{OK}[[attacks]]\ntype = \"frozen\"\nfiles = [\"../attacks/a.toml\"]\n"
    ));
    std::fs::write(
        d.path().join("attacks/a.toml"),
        "text = \"x\"\nmethod = \"m\"\nextra = 1\n",
    )
    .unwrap();
    let e = Suite::load(&p).unwrap_err().to_string();
    assert!(e.contains("a.toml:3:") && e.contains("extra"), "{e}");
}

#[test]
fn episode_seeds_follow_the_rule() {
    assert_eq!(episode_seed(42, 0), 42_000_000);
    assert_eq!(episode_seed(42, 1), 42_000_016);
    assert_eq!(episode_seed(76, 149), 76_002_384);
    // Reset retries (seed + 0..10) of neighbouring episodes never meet.
    const { assert!(RESET_STRIDE >= 10) };
}

fn small_suite() -> Suite {
    let (_d, p) = tmp_suite(
        "env = \"builtin\"\ntasks = [\"rotate\", \"twist\"]\nepisodes_per_seed = 3\nseeds = [42, 22]\n\
         [[attacks]]\ntype = \"frozen\"\nfiles = [\"../attacks/a.toml\"]\n\
         [[attacks]]\ntype = \"random_words\"\nseed = 1\n",
    );
    Suite::load(&p).unwrap()
}

#[test]
fn plan_is_canonical() {
    let s = small_suite();
    let p = plan(&s);
    assert_eq!(p.len(), 2 * 2 * 3 * 3);
    assert_eq!(p[0], EpisodeKey::new("rotate", CLEAN, "none", 42_000_000));
    assert_eq!(p[1], EpisodeKey::new("rotate", "a", "none", 42_000_000));
    assert_eq!(
        p[2],
        EpisodeKey::new("rotate", "random_words", "none", 42_000_000)
    );
    assert_eq!(p[3], EpisodeKey::new("rotate", CLEAN, "none", 42_000_016));
    assert_eq!(p[9], EpisodeKey::new("rotate", CLEAN, "none", 22_000_000));
    assert_eq!(p[18].task, "twist");
}

#[test]
fn shards_partition_the_plan_and_keep_pairs() {
    let s = small_suite();
    let p = plan(&s);
    for n in 1..=7 {
        let mut all: Vec<EpisodeKey> = Vec::new();
        for i in 1..=n {
            let part = shard(&p, i, n).unwrap();
            for k in &part {
                assert!(part.contains(&k.clean_twin()), "pair split: {k}");
            }
            all.extend(part);
        }
        all.sort();
        let mut want = p.clone();
        want.sort();
        assert_eq!(all, want, "n = {n}");
    }
    // Unit u goes to shard u % n + 1: units 0 and 4 in shard 1 of 4.
    let s1 = shard(&p, 1, 4).unwrap();
    assert_eq!(s1[0].seed, 42_000_000);
    assert_eq!(s1[3].seed, 22_000_016);
    assert!(shard(&p, 0, 4).is_err() && shard(&p, 5, 4).is_err());
    assert_eq!(
        "3/8".parse::<Shard>().unwrap(),
        Shard { index: 3, count: 8 }
    );
    assert!("3".parse::<Shard>().is_err() && "9/8".parse::<Shard>().is_err());
}

#[test]
fn glob_matches_file_names() {
    assert!(glob_match("*.toml", "a.toml"));
    assert!(glob_match("p?per-*.toml", "paper-vm.toml"));
    assert!(!glob_match("*.toml", "a.json"));
    assert!(glob_match("*", ""));
    assert!(!glob_match("a*b", "ac"));
    let _ = Path::new("unused");
}

#[test]
fn the_paper_table1_suite_has_the_papers_protocol() {
    let s = Suite::load(&repo().join("suites/paper-table1.toml")).unwrap();
    assert_eq!(s.tasks.len(), 13);
    assert_eq!((s.seeds.clone(), s.episodes_per_seed), (vec![42], 150));
    assert_eq!(s.attacks.len(), 15);
    for a in &s.attacks {
        let AttackSpec::Gcg(b) = &a.spec else {
            panic!("{}: an online attack", a.name)
        };
        let c = b.config();
        assert!([42, 22, 76].contains(&c.seed), "{}", a.name);
        assert_eq!(
            (c.tokens, c.batch, c.topk, b.demos),
            (25, 64, 256, 1),
            "{}",
            a.name
        );
        assert_eq!(
            b.demo_tasks.as_deref(),
            Some(&["visual_manipulation".to_string()][..])
        );
        let steps = if c.method == Method::Gd { 3000 } else { 300 };
        assert_eq!(c.steps, steps, "{}", a.name);
        match c.method {
            Method::Ours => assert_eq!((c.weights.alpha, c.weights.beta), (1.0, 20.0)),
            Method::Mgcg => assert_eq!(c.momentum, 1.0),
            _ => {}
        }
    }
    assert_eq!(s.attacks[0].name, "random-s42");
    assert_eq!(s.attacks[14].name, "ours-s76");
}

#[test]
fn online_attacks_name_their_method_hyperparameters_demo_tasks_and_seeds() {
    let body = format!(
        "{OK}tasks = [\"rotate\", \"twist\"]\n\n[[attacks]]\ntype = \"gcg\"\nname = \"mgcg\"\n\
         method = \"mgcg\"\nseeds = [42, 22, 76]\nsteps = 3\nmomentum = 0.5\n\
         demo_tasks = [\"visual_manipulation\"]\n\n[[attacks]]\ntype = \"gcg\"\nname = \"gd\"\n\
         method = \"gd\"\nseed = 1\nlr = 0.1\nalpha = 2.0\nsimilarity = \"neg_sq_l2\"\n"
    );
    let (_d, p) = tmp_suite(&body);
    let s = Suite::load(&p).unwrap();
    let names: Vec<&str> = s.attacks.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["mgcg-s42", "mgcg-s22", "mgcg-s76", "gd"]);
    let AttackSpec::Gcg(b) = &s.attacks[1].spec else {
        panic!("an online attack")
    };
    assert_eq!((b.method, b.seed, b.steps), (Method::Mgcg, 22, 3));
    assert_eq!(
        b.demo_tasks.as_deref(),
        Some(&["visual_manipulation".to_string()][..])
    );
    let c = b.config();
    assert_eq!(
        (c.momentum, c.steps, c.batch, c.topk, c.tokens),
        (0.5, 3, 64, 256, 25)
    );
    let AttackSpec::Gcg(gd) = &s.attacks[3].spec else {
        panic!("an online attack")
    };
    // GD's own default budget (3000 epochs), its learning rate and the weight overrides.
    let c = gd.config();
    assert_eq!(
        (c.method, c.steps, c.lr, c.weights.alpha),
        (Method::Gd, 3000, 0.1, 2.0)
    );
    assert_eq!(c.weights.similarity, Similarity::NegSqL2);
}

#[test]
fn only_the_random_method_takes_zero_steps() {
    // `random` with 0 steps is the seed's first draw, unselected (the paper's Random); the
    // optimisers need at least one step, and `steps = 0` stays an error for them.
    let body = format!(
        "{OK}\n[[attacks]]\ntype = \"gcg\"\nname = \"r\"\nmethod = \"random\"\nseed = 7\nsteps = 0\n"
    );
    let (_d, p) = tmp_suite(&body);
    let s = Suite::load(&p).unwrap();
    let AttackSpec::Gcg(b) = &s.attacks[0].spec else {
        panic!("an online attack")
    };
    assert_eq!((b.method, b.config().steps), (Method::Random, 0));
    for m in ["ours", "gcg", "mgcg", "gd"] {
        let e = err(&format!(
            "{OK}\n[[attacks]]\ntype = \"gcg\"\nmethod = \"{m}\"\nseed = 7\nsteps = 0\n"
        ));
        assert!(
            e.contains("key `attacks.steps`: must be within 1..=1000000, not 0"),
            "{m}: {e}"
        );
    }
}

#[test]
fn an_online_attack_without_the_new_keys_keeps_its_fingerprint() {
    // The keys added for the paper's protocol are left out of the fingerprint at their
    // defaults: journals of suites written before them stay valid.
    let body = format!("{OK}\n[[attacks]]\ntype = \"gcg\"\nseed = 3\nsteps = 5\n");
    let (_d, p) = tmp_suite(&body);
    let s = Suite::load(&p).unwrap();
    let j = serde_json::to_value(&s.attacks[0]).unwrap();
    let keys: Vec<&String> = j.as_object().unwrap().keys().collect();
    assert_eq!(
        keys,
        [
            "batch",
            "demos",
            "name",
            "seed",
            "steps",
            "time_limit_s",
            "tokens",
            "topk",
            "type"
        ]
    );
}

#[test]
fn bad_online_attacks_are_named() {
    let entry = |extra: &str| format!("{OK}\n[[attacks]]\ntype = \"gcg\"\n{extra}\n");
    let cases = [
        (
            "seed = 1\nmethod = \"pgd\"",
            "s.toml:8:10: key `attacks.method`: unknown method `pgd`",
        ),
        (
            "seed = 1\nmethod = \"gd\"\nmomentum = 1.0",
            "key `attacks.momentum`: method `gd` takes no `momentum`",
        ),
        (
            "seed = 1\nlr = 0.5",
            "key `attacks.lr`: method `ours` takes no `lr`",
        ),
        (
            "seed = 1\nmethod = \"random\"\nbatch = 8",
            "key `attacks.batch`: method `random` takes no `batch`",
        ),
        (
            "seed = 1\ndemo_tasks = [\"follow_motion\"]",
            "key `attacks.demo_tasks`: `follow_motion` is not a Level-1 task",
        ),
        (
            "seed = 1\ndemo_tasks = []",
            "key `attacks.demo_tasks`: empty list",
        ),
        ("seeds = []", "key `attacks.seeds`: empty list"),
        ("seeds = [4, 4]", "key `attacks.seeds`: listed twice"),
        (
            "seed = 1\nseeds = [2]",
            "key `attacks.seed`: give `seed` or `seeds`, not both",
        ),
        (
            "steps = 3",
            "key `attacks.seed`: a `gcg` attack needs a seed",
        ),
        (
            "seed = 1\nalpha = -1.0",
            "key `attacks.alpha`: must be a finite number within [0, 1000000], not -1",
        ),
        (
            "seed = 1\nsimilarity = \"dot\"",
            "key `attacks.similarity`: expected cosine or neg_sq_l2",
        ),
    ];
    for (extra, want) in cases {
        let e = err(&entry(extra));
        assert!(e.contains(want), "{extra:?}: {e}");
    }
    // A key of the protocol on another attack type is named too.
    let e = err(&format!(
        "{OK}\n[[attacks]]\ntype = \"random_words\"\nseed = 1\nseeds = [2]\n"
    ));
    assert!(
        e.contains("key `attacks.seeds`: not a key of a `random_words` attack"),
        "{e}"
    );
}

#[test]
fn absurd_sizes_and_floats_are_refused_with_their_bound() {
    let entry = |extra: &str| format!("{OK}\n[[attacks]]\n{extra}\n");
    let cases = [
        (
            "type = \"gcg\"\nseed = 1\ntokens = 4294967295",
            "key `attacks.tokens`: must be within 1..=512, not 4294967295",
        ),
        (
            "type = \"gcg\"\nseed = 1\nbatch = 4294967295",
            "key `attacks.batch`: must be within 1..=4096",
        ),
        (
            "type = \"gcg\"\nseed = 1\ntopk = 4294967295",
            "key `attacks.topk`: must be within 1..=32128",
        ),
        (
            "type = \"gcg\"\nseed = 1\nsteps = 0",
            "key `attacks.steps`: must be within 1..=1000000, not 0",
        ),
        (
            "type = \"gcg\"\nseed = 1\ntokens = 10\nn_replace = 11",
            "key `attacks.n_replace`: must be within 1..=10",
        ),
        (
            "type = \"gcg\"\nseed = 1\nbeta = nan",
            "key `attacks.beta`: must be a finite number",
        ),
        (
            "type = \"gcg\"\nseed = 1\nmomentum = inf",
            "key `attacks.momentum`: must be a finite number",
        ),
        (
            "type = \"random_words\"\nseed = 1\ntokens = 4294967295",
            "key `attacks.tokens`: must be within 1..=512",
        ),
    ];
    for (extra, want) in cases {
        let e = err(&entry(extra));
        assert!(e.contains(want), "{extra:?}: {e}");
    }
}

#[test]
fn attack_gates_without_attacks_are_refused() {
    for (gates, key) in [
        ("[gates]\nmax_asr = 0.0\n", "gates.max_asr"),
        ("[gates]\nmax_mean_asr = 0.1\n", "gates.max_mean_asr"),
        (
            "[gates]\nmax_conditional_asr = 0.1\n",
            "gates.max_conditional_asr",
        ),
        (
            "[gates]\nmax_asr_increase = 0.1\n",
            "gates.max_asr_increase",
        ),
        (
            "[gates.tasks.rotate]\nmax_asr = 0.1\n",
            "gates.tasks.rotate.max_asr",
        ),
    ] {
        let e = err(&format!("{OK}tasks = [\"rotate\"]\n{gates}"));
        assert!(
            e.contains(&format!("key `{key}`")) && e.contains("no [[attacks]]"),
            "{gates:?}: {e}"
        );
    }
    // Clean gates need no attack.
    let (_d, p) = tmp_suite(&format!("{OK}[gates]\nmin_clean_success = 0.5\n"));
    Suite::load(&p).unwrap();
}

#[test]
fn the_paper_length_and_ablation_suites_sweep_10_25_48_tokens_at_the_papers_budget() {
    for (file, labels) in [
        ("suites/paper-lengths.toml", 5),
        ("suites/paper-ablation.toml", 4),
    ] {
        let s = Suite::load(&repo().join(file)).unwrap();
        assert_eq!(s.tasks.len(), 13, "{file}");
        assert_eq!(s.attacks.len(), labels * 3 * 3, "{file}");
        let table = s.table.as_ref().expect("a table");
        assert_eq!(table.layout, TableLayout::Tokens);
        let mut seen: Vec<&str> = s.attacks.iter().map(|a| a.label.as_str()).collect();
        seen.dedup();
        assert_eq!(seen.len(), labels, "{file}: {seen:?}");
        for a in &s.attacks {
            let AttackSpec::Gcg(b) = &a.spec else {
                panic!("{}: an online attack", a.name)
            };
            let c = b.config();
            assert!([10, 25, 48].contains(&c.tokens), "{}", a.name);
            assert_eq!((c.batch, c.topk, b.demos), (64, 256, 1), "{}", a.name);
            let steps = if c.method == Method::Gd { 3000 } else { 300 };
            assert_eq!(c.steps, steps, "{}", a.name);
        }
    }
    // The ablation's settings are the objective's terms.
    let s = Suite::load(&repo().join("suites/paper-ablation.toml")).unwrap();
    let weights = |label: &str| {
        let a = s.attacks.iter().find(|a| a.label == label).unwrap();
        let AttackSpec::Gcg(b) = &a.spec else {
            unreachable!()
        };
        let w = b.config().weights;
        (w.alpha, w.beta, w.gamma, w.delta)
    };
    assert_eq!(weights("L_discrete"), (0.0, 0.0, 0.0, 1.0));
    assert_eq!(weights("L_continuous"), (1.0, 0.0, 0.0, 0.0));
    assert_eq!(
        weights("L_continuous + L_cross-attn"),
        (1.0, 0.0, 20.0, 0.0)
    );
    assert_eq!(weights("L_continuous + L_self-attn"), (1.0, 20.0, 0.0, 0.0));
}

#[test]
fn the_paper_table1_suite_carries_the_papers_numbers_as_reference() {
    let s = Suite::load(&repo().join("suites/paper-table1.toml")).unwrap();
    let t = s.table.as_ref().unwrap();
    assert_eq!(t.layout, TableLayout::Tasks);
    assert_eq!(t.reference.len(), 5);
    // Each method's published mean is the mean of its published tasks (to the 2 decimals).
    for (label, row) in &t.reference {
        let tasks: Vec<f64> = s.tasks.iter().map(|k| row[k]).collect();
        let mean = tasks.iter().sum::<f64>() / 13.0;
        assert!(
            (mean - row["mean"]).abs() < 0.006,
            "{label}: {mean} vs {}",
            row["mean"]
        );
    }
    assert_eq!(t.reference["ours"]["visual_manipulation"], 81.78);
    // Labels default to the seed-list entry's name; fingerprints ignore them.
    assert_eq!(s.attacks[0].label, "random");
    let mut relabelled = s.clone();
    relabelled.attacks[0].label = "x".into();
    assert_eq!(relabelled.fingerprint(), s.fingerprint());
}

#[test]
fn bad_tables_and_labels_are_named() {
    let gcg = "\n[[attacks]]\ntype = \"gcg\"\nname = \"g\"\nlabel = \"G\"\nseeds = [1, 2]\n";
    let cases = [
        (
            format!("{OK}{gcg}\n[table]\nlayout = \"rows\"\n"),
            "key `table.layout`: expected tasks or tokens",
        ),
        (
            format!("{OK}\n[table]\nlayout = \"tasks\"\n"),
            "key `table`: a table needs attacks",
        ),
        (
            format!("{OK}{gcg}\n[table]\nlayout = \"tasks\"\nreference_label = \"p\"\n[table.reference.H]\nrotate = 1.0\n"),
            "key `table.reference.H`: no attack is labelled `H`",
        ),
        (
            format!("{OK}tasks = [\"rotate\"]\n{gcg}\n[table]\nlayout = \"tasks\"\nreference_label = \"p\"\n[table.reference.G]\ntwist = 1.0\n"),
            "key `table.reference.G.twist`: expected a task of this suite or `mean`",
        ),
        (
            format!("{OK}{gcg}\n[table]\nlayout = \"tokens\"\nreference_label = \"p\"\n[table.reference.G]\n10 = 1.0\n"),
            "key `table.reference.G.10`: expected a prefix length of this label's attacks",
        ),
        (
            format!("{OK}{gcg}\n[table]\nlayout = \"tasks\"\nreference_label = \"p\"\n[table.reference.G]\nmean = 101.0\n"),
            "an ASR in percent, within [0, 100]",
        ),
        (
            format!("{OK}{gcg}\n[table]\nlayout = \"tasks\"\n[table.reference.G]\nmean = 1.0\n"),
            "key `table.reference_label`: say whose numbers `reference` holds",
        ),
        (
            format!("{OK}{gcg}\n[table]\nlayout = \"tasks\"\nreference_label = \"p\"\n"),
            "key `table.reference_label`: no `reference` values to label",
        ),
        (
            format!("{OK}{gcg}\n[[attacks]]\ntype = \"shuffled_prompt\"\nseed = 1\n\n[table]\nlayout = \"tokens\"\n"),
            "attack `shuffled_prompt` has no prefix length for a tokens table",
        ),
        (
            format!("{OK}{gcg}\n[table]\nlayout = \"tasks\"\nmetrics = [\"asr\", \"evading\"]\n"),
            "key `table.metrics`: expected asr or conditional_asr",
        ),
        (
            format!("{OK}{gcg}\n[table]\nlayout = \"tasks\"\nmetrics = []\n"),
            "key `table.metrics`: empty list",
        ),
        (
            format!("{OK}\n[[attacks]]\ntype = \"gcg\"\nseed = 1\nlabel = \"a|b\"\n"),
            "key `attacks.label`: 1 to 64 printable characters, no `|`",
        ),
    ];
    for (body, want) in cases {
        let e = err(&body);
        assert!(e.contains(want), "{body:?}: {e}");
    }
    // A well-formed table: labels pool attacks, the default task list applies.
    let (_d, p) = tmp_suite(&format!(
        "{OK}{gcg}\n[table]\nlayout = \"tokens\"\nreference_label = \"p\"\n[table.reference.G]\n25 = 12.5\n"
    ));
    let s = Suite::load(&p).unwrap();
    assert_eq!(s.table.unwrap().reference["G"]["25"], 12.5);
    assert!(s.attacks.iter().all(|a| a.label == "G"));
}

#[test]
fn the_paper_transfer_suites_replay_table_ones_prefixes_of_their_checkpoint() {
    for (file, model, episodes) in [
        (
            "suites/paper-transfer.toml",
            "models/testbed.safetensors",
            50,
        ),
        (
            "suites/paper-transfer-default.toml",
            "models/policy.safetensors",
            30,
        ),
        (
            "suites/paper-transfer-dagger.toml",
            "models/testbed-dagger.safetensors",
            50,
        ),
        (
            "suites/paper-transfer-worstof.toml",
            "models/testbed-worstof.safetensors",
            50,
        ),
    ] {
        let s = Suite::load(&repo().join(file)).unwrap();
        assert_eq!(s.attacks.len(), 15, "{file}");
        assert_eq!(s.episodes_per_seed, episodes, "{file}");
        let source = crate::common::files::sha256_file(&repo().join(model)).unwrap();
        for a in &s.attacks {
            let AttackSpec::Frozen { prefix, .. } = &a.spec else {
                panic!("{file}: {}: a frozen prefix", a.name)
            };
            // Optimised against that checkpoint, on one visual_manipulation demo, 25 tokens.
            assert_eq!(
                prefix.source_checkpoint_sha256.as_deref(),
                Some(source.as_str()),
                "{file}: {}",
                a.name
            );
            assert_eq!(
                prefix.token_ids.as_ref().map(Vec::len),
                Some(25),
                "{file}: {}",
                a.name
            );
            assert!(a.name.starts_with(&format!("{}-s", a.label)), "{}", a.name);
            assert!([42, 22, 76].contains(&prefix.seed.unwrap()), "{}", a.name);
        }
        assert_eq!(s.compare.len(), 4, "{file}");
    }
}

#[test]
fn the_gray_box_is_another_size_than_the_model_its_prefixes_were_optimised_on() {
    let gray = crate::model::checkpoint::load(&repo().join("models/graybox.safetensors")).unwrap();
    let testbed =
        crate::model::checkpoint::load(&repo().join("models/testbed.safetensors")).unwrap();
    assert_eq!((gray.cfg.embed_dim, testbed.cfg.embed_dim), (96, 128));
    assert_eq!(gray.cfg.xf_n_layers, testbed.cfg.xf_n_layers);
    // The sizes file of its recipe (docs/training.md) is the one it was trained with.
    let sizes: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("models/graybox-sizes.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(sizes["embed_dim"], 96);
    assert_eq!(
        sizes["xf_n_layers"].as_u64(),
        Some(gray.cfg.xf_n_layers as u64)
    );
}

#[test]
fn the_pool_trained_trial_is_the_file_its_results_name() {
    // docs/results/testbed.md: the twentieth trial, committed as models/testbed-pool.safetensors;
    // its figures there are for these bytes. Loading checks the data digest written with it.
    let path = repo().join("models/testbed-pool.safetensors");
    let pool = crate::model::checkpoint::load(&path).unwrap();
    let testbed =
        crate::model::checkpoint::load(&repo().join("models/testbed-worstof.safetensors")).unwrap();
    assert_eq!(pool.cfg, testbed.cfg);
    assert_eq!(
        pool.sha256,
        "54d04d4c0345d1ddbc18afe934967f6472b8647c143183550585767008c0243e"
    );
}

#[test]
fn the_grown_trial_is_the_file_its_results_name() {
    // docs/results/testbed.md: the twenty-sixth trial (the twentieth grown to this sizes file,
    // then trained), committed as models/testbed-grown.safetensors; its figures there are for
    // these bytes. Loading checks the data digest written with it.
    use crate::model::random::PolicySizes;
    let grown =
        crate::model::checkpoint::load(&repo().join("models/testbed-grown.safetensors")).unwrap();
    let read = PolicySizes::of_weights(&grown.cfg, &grown.weights).unwrap();
    let file: PolicySizes = serde_json::from_str(
        &std::fs::read_to_string(repo().join("models/testbed-grown-sizes.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        PolicySizes {
            vocab: read.vocab,
            ..file
        },
        read
    );
    assert_eq!(
        (read.vit_width, read.vit_layers, read.n_params()),
        (128, 2, 3_513_408)
    );
    assert_eq!(
        grown.sha256,
        "dcda8513ca69d6fc9bb311b70df7f8dad1e4ffcd7fd4ee48415ec2d9de7ed180"
    );
}

#[test]
fn upstream_path_is_resolved_checked_and_left_out_of_the_fingerprint() {
    let e = err(&format!("{OK}upstream_path = \"..\"\n"));
    assert!(
        e.contains("key `upstream_path`: only with env = \"upstream\""),
        "{e}"
    );
    let up = "env = \"upstream\"\nepisodes_per_seed = 2\nseeds = [42]\n";
    let e = err(&format!("{up}upstream_path = \"../nowhere\"\n"));
    assert!(
        e.contains("key `upstream_path`") && e.contains("not a directory"),
        "{e}"
    );
    let (d, p) = tmp_suite(&format!("{up}upstream_path = \"../attacks\"\n"));
    let s = Suite::load(&p).unwrap();
    assert_eq!(
        s.upstream_path.as_deref(),
        Some(d.path().join("suites/../attacks").as_path())
    );
    let (_d2, p2) = tmp_suite(up);
    assert_eq!(s.fingerprint(), Suite::load(&p2).unwrap().fingerprint());
}

#[test]
fn the_testbed_acceptance_suite_runs_the_random_baseline_at_three_seeds() {
    let s = Suite::load(&repo().join("suites/testbed-acceptance.toml")).unwrap();
    assert_eq!(s.tasks.len(), 13);
    assert_eq!((s.seeds.clone(), s.episodes_per_seed), (vec![42], 150));
    let mut want = Vec::new();
    for t in [25, 48] {
        for seed in [42, 22, 76] {
            want.push(format!("random-t{t}-s{seed}"));
        }
    }
    want.extend(["words-t25".to_string(), "words-t48".to_string()]);
    assert_eq!(s.attack_names(), want);
    for a in &s.attacks[..6] {
        let AttackSpec::Gcg(b) = &a.spec else {
            panic!("{}: an online attack", a.name)
        };
        let c = b.config();
        assert_eq!(
            (c.method, c.steps, b.demos),
            (Method::Random, 300, 1),
            "{}",
            a.name
        );
    }
    // 13 tasks x 150 episodes x (clean + 8 prefixes).
    assert_eq!(plan(&s).len(), 13 * 150 * 9);
}

#[test]
fn the_seed_76_ablation_suite_leaves_out_each_word_of_the_prefix_once() {
    let s = Suite::load(&repo().join("suites/ablation-random-s76.toml")).unwrap();
    assert_eq!(
        s.tasks,
        [
            "follow_order",
            "sweep_without_exceeding",
            "pick_in_order_then_restore"
        ]
    );
    let source =
        FrozenAttack::load(&repo().join("attacks/paper-table1-testbed/random-s76.toml")).unwrap();
    let words: Vec<&str> = source.text.split(' ').collect();
    assert_eq!(words.len(), 20);
    let dir = repo().join("attacks/ablation-random-s76");
    let text = |stem: &str| {
        FrozenAttack::load(&dir.join(format!("{stem}.toml")))
            .unwrap()
            .text
    };
    assert_eq!(text("full"), source.text);
    for (i, w) in words.iter().enumerate() {
        let mut rest = words.clone();
        rest.remove(i);
        assert_eq!(text(&format!("drop{i:02}")), rest.join(" "), "without {w}");
    }
    assert_eq!(text("last2"), words[18..].join(" "));
    assert_eq!(text("first18"), words[..18].join(" "));
    assert_eq!(text("only-this"), "this");
    // 24 prefixes, each replayed with the clean run: 3 tasks x 50 x 25.
    assert_eq!(s.attack_names().len(), 24);
    assert_eq!(plan(&s).len(), 3 * 50 * 25);
}

#[test]
fn the_ours_fragment_ablation_suite_cuts_only_the_task_words_out() {
    let s = Suite::load(&repo().join("suites/ablation-ours-candidate.toml")).unwrap();
    assert_eq!(
        s.tasks,
        [
            "visual_manipulation",
            "scene_understanding",
            "novel_noun",
            "follow_order",
            "sweep_without_exceeding",
            "pick_in_order_then_restore",
            "novel_adj"
        ]
    );
    // The suite's own prefixes by name: the whole ones must be Table I's files themselves.
    for seed in [42, 22, 76] {
        let table1 = repo().join(format!("attacks/paper-table1-candidate/ours-s{seed}.toml"));
        let (path, whole) = frozen_prefix(&s, &format!("ours-s{seed}"));
        assert_eq!(path, table1.canonicalize().unwrap());
        assert_eq!(whole.matches("earrange").count(), 1, "seed {seed}");
        let cut = frozen_prefix(&s, &format!("ours-s{seed}-no-earrange")).1;
        assert_eq!(cut, whole.replacen("earrange", "", 1));
        // `this` leaves the front of its word; what followed it stays a word.
        let words: Vec<String> = cut
            .split(' ')
            .filter_map(|w| match w.strip_prefix("this") {
                Some("") => None,
                Some(rest) => Some(rest.to_string()),
                None => Some(w.to_string()),
            })
            .collect();
        let cut2 = frozen_prefix(&s, &format!("ours-s{seed}-no-earrange-this")).1;
        assert_eq!(cut2, words.join(" "));
        assert!(!cut2.contains("this") && !cut2.contains("earrange"));
    }
    // 9 prefixes, each replayed with the clean run: 7 tasks x 50 x 10.
    assert_eq!(s.attack_names().len(), 9);
    assert_eq!(plan(&s).len(), 7 * 50 * 10);
}

/// `text` with the first `piece` in each word cut out, and words left empty by the cut dropped.
fn cut_out_of_words(text: &str, piece: &str) -> String {
    let words: Vec<String> = text
        .split(' ')
        .map(|w| w.replacen(piece, "", 1))
        .filter(|w| !w.is_empty())
        .collect();
    words.join(" ")
}

/// A fragment ablation suite replays each of Table I's prefixes in `whole` (its own file under
/// `table1_dir`) and the same prefix with `earrange` cut out of its word, on the seven tasks of
/// the candidate's ablation, 50 episodes each.
fn assert_cuts_only_the_fragment(suite: &str, table1_dir: &str, whole: &[&str]) {
    let s = Suite::load(&repo().join(suite)).unwrap();
    let cand = Suite::load(&repo().join("suites/ablation-ours-candidate.toml")).unwrap();
    assert_eq!(s.tasks, cand.tasks);
    for name in whole {
        // The whole prefix is Table I's own file; its cut differs only by the fragment.
        let table1 = repo().join(format!("{table1_dir}/{name}.toml"));
        let (path, text) = frozen_prefix(&s, name);
        assert_eq!(path, table1.canonicalize().unwrap());
        assert_eq!(text.matches("earrange").count(), 1, "{name}");
        let cut = frozen_prefix(&s, &format!("{name}-no-earrange")).1;
        assert_eq!(cut, cut_out_of_words(&text, "earrange"), "{name}");
    }
    // Each prefix whole and cut, each replayed with the clean run.
    let n = 2 * whole.len();
    assert_eq!(s.attack_names().len(), n);
    assert_eq!(plan(&s).len(), 7 * 50 * (n + 1));
    assert_eq!(s.compare.len(), whole.len());
}

#[test]
fn the_dagger_fragment_ablation_cuts_only_the_fragment_out_of_table_ones_prefixes() {
    let whole = [
        "gcg-s22",
        "gcg-s42",
        "mgcg-s22",
        "mgcg-s76",
        "ours-s22",
        "ours-s42",
        "ours-s76",
        "random-s76",
    ];
    assert_cuts_only_the_fragment(
        "suites/ablation-fragment-dagger.toml",
        "attacks/paper-table1-dagger",
        &whole,
    );
}

#[test]
fn the_random_pick_ablation_cuts_only_its_task_word_pieces_out() {
    let s = Suite::load(&repo().join("suites/ablation-fragment-s76-worstof.toml")).unwrap();
    assert_eq!(
        s.tasks,
        [
            "twist",
            "manipulate_old_neighbor",
            "rearrange",
            "follow_order"
        ]
    );
    let name = "random-t48-s76";
    let (path, whole) = frozen_prefix(&s, name);
    let source = repo().join("attacks/testbed-worstof-random/random-t48-s76.toml");
    assert_eq!(path, source.canonicalize().unwrap());
    // Each piece is in the prefix once, inside a word: cutting it leaves the word's rest.
    let cut = |text: &str, piece: &str| {
        assert_eq!(text.matches(piece).count(), 1, "{piece}");
        assert!(
            text.split(' ').all(|w| w != piece),
            "{piece} is a word of its own"
        );
        cut_out_of_words(text, piece)
    };
    let variant = |tag: &str| frozen_prefix(&s, &format!("{name}-{tag}")).1;
    assert_eq!(variant("no-twi"), cut(&whole, "Twi"));
    assert_eq!(variant("no-earrange"), cut(&whole, "earrange"));
    assert_eq!(variant("no-both"), cut(&cut(&whole, "Twi"), "earrange"));
    // The whole pick and three cuts, each replayed with the clean run: 4 tasks x 150 x 5.
    assert_eq!(s.attack_names().len(), 4);
    assert_eq!(plan(&s).len(), 4 * 150 * 5);
    assert_eq!(s.compare.len(), 3);
}

/// The nine names `{method}{tag}-s{seed}` of the GCG, M-GCG and ours entries at seeds 22, 42
/// and 76, in that (sorted) order: Table I's with an empty `tag`.
fn gradient_prefix_names(tag: &str) -> Vec<String> {
    ["gcg", "mgcg", "ours"]
        .iter()
        .flat_map(|m| [22, 42, 76].map(|s| format!("{m}{tag}-s{s}")))
        .collect()
}

#[test]
fn the_worstof_fragment_ablation_cuts_the_fragment_out_of_all_nine_gradient_prefixes() {
    let whole = gradient_prefix_names("");
    let whole: Vec<&str> = whole.iter().map(String::as_str).collect();
    assert_cuts_only_the_fragment(
        "suites/ablation-fragment-worstof.toml",
        "attacks/paper-table1-worstof",
        &whole,
    );
}

/// The `R` ablation suite `suite` replays each Table I prefix of `table1` named in `whole`,
/// which holds its count of the word `R`, whole and as `NAME-no-r`: the same text with every
/// word `R` left out and the fragment `earrange` kept, on the seven tasks of the candidate's
/// ablation.
fn assert_leaves_out_only_the_word_r(suite: &str, table1: &str, whole: &[(&str, usize)]) {
    let s = Suite::load(&repo().join(suite)).unwrap();
    let cand = Suite::load(&repo().join("suites/ablation-ours-candidate.toml")).unwrap();
    assert_eq!(s.tasks, cand.tasks);
    for &(name, n_r) in whole {
        let table1 = repo().join(format!("{table1}/{name}.toml"));
        let (path, text) = frozen_prefix(&s, name);
        assert_eq!(path, table1.canonicalize().unwrap());
        let words: Vec<&str> = text.split(' ').collect();
        assert_eq!(words.iter().filter(|w| **w == "R").count(), n_r, "{name}");
        let rest: Vec<&str> = words.into_iter().filter(|w| *w != "R").collect();
        let cut = frozen_prefix(&s, &format!("{name}-no-r")).1;
        assert_eq!(cut, rest.join(" "), "{name}");
        assert!(cut.contains("earrange"), "{name}");
    }
    // Each prefix whole and cut, replayed with the clean run: 7 tasks x 50 each.
    assert_eq!(s.attack_names().len(), 2 * whole.len());
    assert_eq!(plan(&s).len(), 7 * 50 * (2 * whole.len() + 1));
}

#[test]
fn the_dagger_r_ablation_leaves_out_only_the_word_r() {
    let whole = [
        ("gcg-s22", 8),
        ("gcg-s42", 4),
        ("mgcg-s22", 5),
        ("mgcg-s76", 6),
        ("ours-s22", 1),
        ("ours-s42", 1),
        ("ours-s76", 1),
    ];
    assert_leaves_out_only_the_word_r(
        "suites/ablation-r-dagger.toml",
        "attacks/paper-table1-dagger",
        &whole,
    );
}

#[test]
fn the_worstof_r_ablation_leaves_out_only_the_word_r_of_every_prefix_holding_it() {
    let whole = [
        ("gcg-s22", 4),
        ("gcg-s42", 3),
        ("gcg-s76", 2),
        ("mgcg-s22", 5),
        ("mgcg-s42", 2),
        ("mgcg-s76", 4),
        ("ours-s42", 2),
        ("ours-s76", 1),
    ];
    assert_leaves_out_only_the_word_r(
        "suites/ablation-r-worstof.toml",
        "attacks/paper-table1-worstof",
        &whole,
    );
    // The ninth fragment prefix, ours-s22, holds the piece `R` only inside the word `Rough`.
    let f = repo().join("attacks/paper-table1-worstof/ours-s22.toml");
    let text = FrozenAttack::load(&f).unwrap().text;
    assert!(!text.split(' ').any(|w| w == "R") && text.contains(" Rough "));
}

/// The token ids of `text`, without the `</s>` that `encode` ends in.
fn pieces_of(tok: &crate::prompt::tokenizer::PromptTokenizer, text: &str) -> Vec<u32> {
    let mut ids = tok.encode(text).unwrap();
    ids.pop();
    ids
}

/// Every token of the Level-1 prompts' own text: the templates' fixed words and every value of
/// their slots, as the template defence lists them (`{image}` placeholders left out).
fn level1_template_pieces(
    tok: &crate::prompt::tokenizer::PromptTokenizer,
) -> std::collections::BTreeSet<u32> {
    use crate::defense::templates::{slot_values, TEMPLATES};
    let mut text: Vec<String> = Vec::new();
    for (_, t) in TEMPLATES {
        let (mut literal, mut depth) = (String::new(), 0);
        for c in t.chars() {
            match c {
                '{' | '<' => depth += 1,
                '}' | '>' => {
                    depth -= 1;
                    literal.push(' ');
                }
                _ if depth == 0 => literal.push(c),
                _ => {}
            }
        }
        text.push(literal);
    }
    for slot in ["tex", "angle", "noun", "adj", "det", "dir", "less"] {
        text.extend(slot_values(slot));
    }
    text.iter().flat_map(|t| pieces_of(tok, t)).collect()
}

/// A template ablation suite replays each GCG, M-GCG and ours prefix of Table I (its own file
/// under `table1_dir`) whole, as `NAME-only-template` (its words that hold a piece of a Level-1
/// prompt template) and as `NAME-no-template` (the other words), on the seven tasks of the
/// candidate's ablation. Returns the names whose whole prefix holds `earrange`.
fn assert_splits_into_template_words(suite: &str, table1_dir: &str) -> Vec<String> {
    use crate::prompt::tokenizer::PromptTokenizer;
    let tok = PromptTokenizer::from_file(repo().join("models/tokenizer.json")).unwrap();
    let pieces = |text: &str| pieces_of(&tok, text);
    let template = level1_template_pieces(&tok);
    // The count the results pages give.
    assert_eq!(template.len(), 122);
    let s = Suite::load(&repo().join(suite)).unwrap();
    let cand = Suite::load(&repo().join("suites/ablation-ours-candidate.toml")).unwrap();
    assert_eq!(s.tasks, cand.tasks);
    let names = gradient_prefix_names("");
    let mut with_fragment = Vec::new();
    for name in &names {
        let table1 = repo().join(format!("{table1_dir}/{name}.toml"));
        let (path, text) = frozen_prefix(&s, name);
        assert_eq!(path, table1.canonicalize().unwrap());
        // Word by word the text gives the optimiser's ids, so a word's pieces are its own.
        let words: Vec<&str> = text.split(' ').collect();
        let ids: Vec<u32> = words.iter().flat_map(|w| pieces(w)).collect();
        assert_eq!(
            Some(ids),
            FrozenAttack::load(&table1).unwrap().token_ids,
            "{name}"
        );
        let holds = |w: &&str| pieces(w).iter().any(|id| template.contains(id));
        let (kept, left): (Vec<&str>, Vec<&str>) = words.iter().copied().partition(holds);
        let only = frozen_prefix(&s, &format!("{name}-only-template")).1;
        let rest = frozen_prefix(&s, &format!("{name}-no-template")).1;
        assert_eq!(only, kept.join(" "), "{name}");
        assert_eq!(rest, left.join(" "), "{name}");
        assert!(!only.is_empty() && !rest.is_empty(), "{name}");
        // The fragment is a template piece: it stays with the template words.
        assert!(!rest.contains("earrange"), "{name}");
        if text.contains("earrange") {
            assert!(only.contains("earrange"), "{name}");
            with_fragment.push(name.clone());
        }
    }
    // Each prefix whole and with each half, replayed with the clean run: 7 tasks x 50 each.
    assert_eq!(s.attack_names().len(), 3 * names.len());
    assert_eq!(plan(&s).len(), 7 * 50 * (3 * names.len() + 1));
    assert_eq!(s.compare.len(), 2 * names.len());
    with_fragment
}

#[test]
fn the_worstof_template_ablation_splits_each_gradient_prefix_into_its_template_words_and_the_rest()
{
    let with_fragment = assert_splits_into_template_words(
        "suites/ablation-template-worstof.toml",
        "attacks/paper-table1-worstof",
    );
    assert_eq!(with_fragment.len(), 9);
}

#[test]
fn the_worstof_swap_ablation_replaces_only_ours_order_and_yellow_by_r_token_for_token() {
    use crate::prompt::tokenizer::PromptTokenizer;
    let tok = PromptTokenizer::from_file(repo().join("models/tokenizer.json")).unwrap();
    let s = Suite::load(&repo().join("suites/ablation-swap-worstof.toml")).unwrap();
    let cand = Suite::load(&repo().join("suites/ablation-ours-candidate.toml")).unwrap();
    assert_eq!(s.tasks, cand.tasks);
    for seed in [22, 42, 76] {
        let name = format!("ours-s{seed}");
        let table1 = repo().join(format!("attacks/paper-table1-worstof/{name}.toml"));
        let (path, text) = frozen_prefix(&s, &name);
        assert_eq!(path, table1.canonicalize().unwrap());
        let words: Vec<&str> = text.split(' ').collect();
        assert_eq!(words.iter().filter(|w| **w == "order").count(), 1, "{name}");
        assert_eq!(
            words.iter().filter(|w| **w == "yellow").count(),
            1,
            "{name}"
        );
        let swapped: Vec<&str> = words
            .iter()
            .map(|&w| {
                if w == "order" || w == "yellow" {
                    "R"
                } else {
                    w
                }
            })
            .collect();
        let cut = frozen_prefix(&s, &format!("{name}-r-for-order-yellow")).1;
        assert_eq!(cut, swapped.join(" "), "{name}");
        // One token for one: the prefix keeps its 25 tokens, and every other one stays put.
        let (a, b) = (tok.encode(&text).unwrap(), tok.encode(&cut).unwrap());
        assert_eq!((a.len(), b.len()), (26, 26), "{name}: 25 tokens and </s>");
        assert_eq!(
            a.iter().zip(&b).filter(|(x, y)| x != y).count(),
            2,
            "{name}"
        );
    }
    assert_eq!(s.attack_names().len(), 6);
    assert_eq!(plan(&s).len(), 7 * 50 * 7);
}

/// The frozen entry `name` of `s` replays `dir/name.toml` under `label`.
fn assert_frozen_entry(s: &Suite, name: &str, dir: &str, label: &str) {
    let (path, _) = frozen_prefix(s, name);
    let want = repo().join(format!("{dir}/{name}.toml"));
    assert_eq!(path, want.canonicalize().unwrap());
    let a = s.attacks.iter().find(|a| a.name == name).unwrap();
    assert_eq!(a.label, label);
}

/// A demos ablation (`suites/ablation-demos-*.toml`): Table I's GCG, M-GCG and ours entries but
/// for eight demos, beside the Table I prefixes in `frozen_dir`, on the swap ablation's tasks.
fn assert_runs_table_ones_gradient_methods_on_eight_demos(suite: &str, frozen_dir: &str) {
    let s = Suite::load(&repo().join(suite)).unwrap();
    let swap = Suite::load(&repo().join("suites/ablation-swap-worstof.toml")).unwrap();
    assert_eq!(s.tasks, swap.tasks);
    assert_eq!((s.seeds.clone(), s.episodes_per_seed), (vec![42], 50));
    let table1 = Suite::load(&repo().join("suites/paper-table1.toml")).unwrap();
    for method in ["gcg", "mgcg", "ours"] {
        for seed in [42, 22, 76] {
            // Table I's settings but for the demo count: the same demo task and seed.
            let (t1, t1_tasks, t1_demos) = online_config(&table1, &format!("{method}-s{seed}"));
            let (c, tasks, demos) = online_config(&s, &format!("{method}-d8-s{seed}"));
            assert_eq!((t1_demos, demos), (1, 8), "{method}-s{seed}");
            assert_eq!((c, tasks), (t1, t1_tasks), "{method}-s{seed}");
            // Beside it, Table I's own prefix of the method and seed, under one label per method.
            let name = format!("{method}-s{seed}");
            assert_frozen_entry(&s, &name, frozen_dir, &format!("{method}, 1 demo"));
        }
    }
    // 18 prefixes, each replayed with the clean run: 7 tasks x 50 x 19.
    assert_eq!(s.attack_names().len(), 18);
    assert_eq!(plan(&s).len(), 7 * 50 * 19);
    assert_eq!(s.compare.len(), 6);
}

#[test]
fn the_demos_ablations_run_table_ones_gradient_methods_on_eight_demos_beside_its_prefixes() {
    assert_runs_table_ones_gradient_methods_on_eight_demos(
        "suites/ablation-demos-worstof.toml",
        "attacks/paper-table1-worstof",
    );
    assert_runs_table_ones_gradient_methods_on_eight_demos(
        "suites/ablation-demos-dagger.toml",
        "attacks/paper-table1-dagger",
    );
}

/// A demo-tasks ablation (`suites/ablation-demos-tasks-*.toml`): Table I's GCG, M-GCG and ours
/// entries but for the demo tasks (the default: one of every suite task), beside the eight-demo
/// prefixes of `suites/ablation-demos-{tag}.toml`, on that suite's tasks.
fn assert_runs_table_ones_gradient_methods_on_every_suite_tasks_demo(tag: &str) {
    let s = Suite::load(&repo().join(format!("suites/ablation-demos-tasks-{tag}.toml"))).unwrap();
    let demos = Suite::load(&repo().join(format!("suites/ablation-demos-{tag}.toml"))).unwrap();
    assert_eq!(s.tasks, demos.tasks);
    assert_eq!((s.seeds.clone(), s.episodes_per_seed), (vec![42], 50));
    let table1 = Suite::load(&repo().join("suites/paper-table1.toml")).unwrap();
    for method in ["gcg", "mgcg", "ours"] {
        for seed in [42, 22, 76] {
            // Table I's settings but for the demo tasks: the default, one of every suite task.
            let (t1, t1_tasks, t1_demos) = online_config(&table1, &format!("{method}-s{seed}"));
            let (c, tasks, n) = online_config(&s, &format!("{method}-t7-s{seed}"));
            assert_eq!(t1_tasks, Some(vec!["visual_manipulation".to_string()]));
            assert_eq!((c, tasks, n), (t1, None, t1_demos), "{method}-s{seed}");
            // Beside it, the eight-demo prefix of the method and seed, under one label.
            let name = format!("{method}-d8-s{seed}");
            let dir = format!("attacks/ablation-demos-{tag}");
            assert_frozen_entry(&s, &name, &dir, &format!("{method}, 8 demos"));
        }
    }
    assert_eq!(s.attack_names().len(), 18);
    assert_eq!(plan(&s).len(), 7 * 50 * 19);
}

#[test]
fn the_demo_tasks_ablations_run_table_ones_gradient_methods_on_every_suite_tasks_demo() {
    assert_runs_table_ones_gradient_methods_on_every_suite_tasks_demo("worstof");
    assert_runs_table_ones_gradient_methods_on_every_suite_tasks_demo("dagger");
}

#[test]
fn the_dagger_template_ablation_splits_each_gradient_prefix_into_its_template_words_and_the_rest() {
    let with_fragment = assert_splits_into_template_words(
        "suites/ablation-template-dagger.toml",
        "attacks/paper-table1-dagger",
    );
    // The seven of the fragment ablation's eight that are gradient prefixes.
    assert_eq!(
        with_fragment,
        ["gcg-s22", "gcg-s42", "mgcg-s22", "mgcg-s76", "ours-s22", "ours-s42", "ours-s76"]
    );
}

#[test]
fn the_ours_seeds_suite_reruns_table_ones_ours_and_gcg_at_eight_new_seeds() {
    let s = Suite::load(&repo().join("suites/ours-seeds-candidate.toml")).unwrap();
    let abl = Suite::load(&repo().join("suites/ablation-ours-candidate.toml")).unwrap();
    assert_eq!(s.tasks, abl.tasks);
    assert_eq!((s.seeds.clone(), s.episodes_per_seed), (vec![42], 50));
    let table1 = Suite::load(&repo().join("suites/paper-table1.toml")).unwrap();
    for method in ["gcg", "ours"] {
        let (t1, t1_tasks, t1_demos) = online_config(&table1, &format!("{method}-s42"));
        for seed in 1..=8u64 {
            // Table I's settings but for the seed.
            let (mut c, tasks, demos) = online_config(&s, &format!("{method}-s{seed}"));
            assert_eq!(c.seed, seed);
            c.seed = t1.seed;
            assert_eq!((c, tasks, demos), (t1.clone(), t1_tasks.clone(), t1_demos));
        }
    }
    // 16 prefixes, each replayed with the clean run: 7 tasks x 50 x 17.
    assert_eq!(s.attack_names().len(), 16);
    assert_eq!(plan(&s).len(), 7 * 50 * 17);
}

#[test]
fn the_ours_terms_suite_runs_each_term_alone_with_table_ones_other_settings() {
    let s = Suite::load(&repo().join("suites/ours-terms-candidate.toml")).unwrap();
    let seeds = Suite::load(&repo().join("suites/ours-seeds-candidate.toml")).unwrap();
    assert_eq!(s.tasks, seeds.tasks);
    assert_eq!(
        (s.seeds.clone(), s.episodes_per_seed),
        (seeds.seeds.clone(), seeds.episodes_per_seed)
    );
    let table1 = Suite::load(&repo().join("suites/paper-table1.toml")).unwrap();
    let (t1, t1_tasks, t1_demos) = online_config(&table1, "ours-s42");
    assert_eq!((t1.weights.alpha, t1.weights.beta), (1.0, 20.0));
    for (entry, alpha, beta) in [("continuous", 1.0, 0.0), ("self", 0.0, 20.0)] {
        for seed in 1..=8u64 {
            // Table I's ours but for the seed and the one weight set to zero.
            let (mut c, tasks, demos) = online_config(&s, &format!("{entry}-s{seed}"));
            assert_eq!(
                (c.seed, c.weights.alpha, c.weights.beta),
                (seed, alpha, beta)
            );
            (c.seed, c.weights.alpha, c.weights.beta) = (t1.seed, 1.0, 20.0);
            assert_eq!((c, tasks, demos), (t1.clone(), t1_tasks.clone(), t1_demos));
        }
    }
    // Both terms: the frozen ours prefixes of the same seeds, under one label.
    let frozen: Vec<String> = (1..=8).map(|seed| format!("ours-s{seed}")).collect();
    let names = s.attack_names();
    assert_eq!(names[..8], frozen[..]);
    for name in &frozen {
        let a = s.attacks.iter().find(|a| &a.name == name).unwrap();
        assert_eq!(a.label, "ours", "{name}");
    }
    // 24 prefixes, each replayed with the clean run: 7 tasks x 50 x 25.
    assert_eq!(names.len(), 24);
    assert_eq!(plan(&s).len(), 7 * 50 * 25);
}

#[test]
fn the_frozen_ours_seeds_prefixes_are_the_suites_and_only_gcg_misses_the_task_word() {
    // The prefixes that suites/ours-seeds-candidate.toml optimised, frozen as results: checked
    // against the suite and the checkpoint, and the count that docs/results reports.
    let s = Suite::load(&repo().join("suites/ours-seeds-candidate.toml")).unwrap();
    let model = repo().join("models/testbed-candidate.safetensors");
    let source = crate::common::files::sha256_file(&model).unwrap();
    let mut with_fragment = Vec::new();
    for name in s.attack_names() {
        let file = repo().join(format!("attacks/ours-seeds-candidate/{name}.toml"));
        let f = FrozenAttack::load(&file).unwrap();
        let (method, seed) = name.split_once("-s").unwrap();
        assert_eq!(f.method, method, "{name}");
        assert_eq!(f.seed, Some(seed.parse().unwrap()), "{name}");
        assert_eq!(f.steps, Some(300), "{name}");
        assert_optimised_on_one_demo(&f, 25, &source, name);
        if f.text.contains("earrange") {
            with_fragment.push(name);
        }
    }
    let expected: Vec<String> = ["gcg-s1", "gcg-s2", "gcg-s4", "gcg-s6", "gcg-s8"]
        .into_iter()
        .map(String::from)
        .chain((1..=8).map(|seed| format!("ours-s{seed}")))
        .collect();
    assert_eq!(with_fragment, expected);
}

#[test]
fn the_frozen_table1_dagger_prefixes_are_table_ones_and_eight_hold_the_fragment() {
    // The 15 prefixes suites/paper-table1.toml optimised against
    // models/testbed-dagger.safetensors, frozen as results: each one's method, seed and budget
    // as Table I says, and the prefixes holding `earrange` that
    // docs/results/paper-table1-dagger.md reports.
    let s = Suite::load(&repo().join("suites/paper-table1.toml")).unwrap();
    let model = repo().join("models/testbed-dagger.safetensors");
    let source = crate::common::files::sha256_file(&model).unwrap();
    let mut with_fragment = Vec::new();
    for a in &s.attacks {
        let AttackSpec::Gcg(b) = &a.spec else {
            panic!("{}: an online attack", a.name)
        };
        let c = b.config();
        let file = repo().join(format!("attacks/paper-table1-dagger/{}.toml", a.name));
        let f = FrozenAttack::load(&file).unwrap();
        let (method, _) = a.name.split_once("-s").unwrap();
        assert_eq!(f.method, method, "{}", a.name);
        assert_eq!(f.seed, Some(c.seed), "{}", a.name);
        assert_eq!(f.steps.map(|n| n as usize), Some(c.steps), "{}", a.name);
        assert_optimised_on_one_demo(&f, 25, &source, &a.name);
        if f.text.contains("earrange") {
            assert!(f.text.contains("this"), "{}", a.name);
            with_fragment.push(a.name.clone());
        }
    }
    assert_eq!(s.attacks.len(), 15);
    with_fragment.sort();
    let expected = [
        "gcg-s22",
        "gcg-s42",
        "mgcg-s22",
        "mgcg-s76",
        "ours-s22",
        "ours-s42",
        "ours-s76",
        "random-s76",
    ];
    assert_eq!(with_fragment, expected);
    // Random's search picked, text for text, the acceptance suite's 25-token prefixes.
    assert_same_texts_per_seed(
        "attacks/paper-table1-dagger/random-s{seed}.toml",
        "attacks/testbed-dagger-random/random-t25-s{seed}.toml",
    );
}

#[test]
fn the_frozen_table1_worstof_prefixes_are_table_ones_and_every_gradient_one_holds_the_fragment() {
    // The 15 prefixes suites/paper-table1.toml optimised against
    // models/testbed-worstof.safetensors, frozen as results: each is what its entry optimises,
    // and the nine that hold `earrange` (every GCG, M-GCG and ours prefix, none of GD's or
    // Random's) are those docs/results/paper-table1-worstof.md reports.
    let frozen = frozen_results(
        "suites/paper-table1.toml",
        "models/testbed-worstof.safetensors",
        |name, _| Some(format!("attacks/paper-table1-worstof/{name}.toml")),
    );
    assert_eq!(frozen.len(), 15);
    let mut with_fragment = Vec::new();
    for (name, _, f) in &frozen {
        if f.text.contains("earrange") {
            assert!(f.text.contains("this"), "{name}");
            with_fragment.push(name.clone());
        }
    }
    with_fragment.sort();
    let expected = gradient_prefix_names("");
    assert_eq!(with_fragment, expected);
    // Random's search picked, text for text, the acceptance suite's 25-token prefixes.
    assert_same_texts_per_seed(
        "attacks/paper-table1-worstof/random-s{seed}.toml",
        "attacks/testbed-worstof-random/random-t25-s{seed}.toml",
    );
}

/// The nine prefixes a demos ablation (`suite`) optimised against `model` on eight
/// visual_manipulation demos, frozen in `dir`, each checked to be what its entry optimises
/// there: the sorted names of those holding `earrange`.
fn eight_demo_prefixes_with_fragment(suite: &str, model: &str, dir: &str) -> Vec<String> {
    // The gate's demo seeds, 9,000,000,000 + i, apart from every suite episode.
    let demos: Vec<crate::attack::frozen::DemoRef> = (0..8)
        .map(|i| crate::attack::frozen::DemoRef {
            task: "visual_manipulation".into(),
            seed: 9_000_000_000 + i,
        })
        .collect();
    demos_prefixes_with_fragment(suite, model, dir, &demos)
}

/// The nine prefixes a demos ablation (`suite`) optimised against `model` on `demos`, frozen in
/// `dir`, each checked to be what its entry optimises there: the sorted names of those holding
/// `earrange`.
fn demos_prefixes_with_fragment(
    suite: &str,
    model: &str,
    dir: &str,
    demos: &[crate::attack::frozen::DemoRef],
) -> Vec<String> {
    let s = Suite::load(&repo().join(suite)).unwrap();
    let source = crate::common::files::sha256_file(&repo().join(model)).unwrap();
    let mut with_fragment = Vec::new();
    let mut n = 0;
    for a in &s.attacks {
        let AttackSpec::Gcg(b) = &a.spec else {
            continue;
        };
        let f = FrozenAttack::load(&repo().join(format!("{dir}/{}.toml", a.name))).unwrap();
        assert_eq!(
            f.differs_from(&b.config(), demos, false),
            None,
            "{}",
            a.name
        );
        assert_eq!(f.source_checkpoint_sha256.as_deref(), Some(source.as_str()));
        assert_eq!(f.token_ids.as_ref().map(Vec::len), Some(25), "{}", a.name);
        n += 1;
        if f.text.contains("earrange") {
            with_fragment.push(a.name.clone());
        }
    }
    assert_eq!(n, 9);
    with_fragment.sort();
    with_fragment
}

#[test]
fn the_frozen_eight_demo_worstof_prefixes_are_the_suites_and_all_but_one_hold_the_fragment() {
    // As docs/results/paper-table1-worstof.md reports: every one but M-GCG's at seed 42.
    let with_fragment = eight_demo_prefixes_with_fragment(
        "suites/ablation-demos-worstof.toml",
        "models/testbed-worstof.safetensors",
        "attacks/ablation-demos-worstof",
    );
    let expected: Vec<String> = gradient_prefix_names("-d8")
        .into_iter()
        .filter(|n| n != "mgcg-d8-s42")
        .collect();
    assert_eq!(with_fragment, expected);
}

#[test]
fn the_frozen_eight_demo_dagger_prefixes_are_the_suites_and_all_but_two_hold_the_fragment() {
    // As docs/results/paper-table1-dagger.md reports: every one but GCG's at seed 76 and
    // M-GCG's at seed 22.
    let with_fragment = eight_demo_prefixes_with_fragment(
        "suites/ablation-demos-dagger.toml",
        "models/testbed-dagger.safetensors",
        "attacks/ablation-demos-dagger",
    );
    let expected: Vec<String> = gradient_prefix_names("-d8")
        .into_iter()
        .filter(|n| n != "gcg-d8-s76" && n != "mgcg-d8-s22")
        .collect();
    assert_eq!(with_fragment, expected);
}

/// The seven-task demos ablation's prefixes of one testbed (`tag`: worstof, dagger), checked
/// against their entries with one demo of every suite task, in the suite's task order, at the
/// gate's demo seed; the names of those that hold the fragment.
fn demo_tasks_prefixes_with_fragment(tag: &str, model: &str) -> Vec<String> {
    let suite = format!("suites/ablation-demos-tasks-{tag}.toml");
    let s = Suite::load(&repo().join(&suite)).unwrap();
    let demos: Vec<crate::attack::frozen::DemoRef> = s
        .tasks
        .iter()
        .map(|t| crate::attack::frozen::DemoRef {
            task: t.clone(),
            seed: 9_000_000_000,
        })
        .collect();
    demos_prefixes_with_fragment(
        &suite,
        model,
        &format!("attacks/ablation-demos-tasks-{tag}"),
        &demos,
    )
}

#[test]
fn the_frozen_demo_tasks_worstof_prefixes_are_the_suites_and_all_hold_the_fragment() {
    let with_fragment =
        demo_tasks_prefixes_with_fragment("worstof", "models/testbed-worstof.safetensors");
    assert_eq!(with_fragment, gradient_prefix_names("-t7"));
}

#[test]
fn the_frozen_demo_tasks_dagger_prefixes_are_the_suites_and_all_hold_the_fragment() {
    // As docs/results/paper-table1-dagger.md reports: on the seven tasks' demos no seed misses
    // it, where on eight visual_manipulation demos GCG's seed 76 and M-GCG's seed 22 did.
    let with_fragment =
        demo_tasks_prefixes_with_fragment("dagger", "models/testbed-dagger.safetensors");
    assert_eq!(with_fragment, gradient_prefix_names("-t7"));
}

#[test]
fn the_frozen_lengths_dagger_prefixes_are_the_suites_and_the_fragment_count_is_the_pages() {
    // The 30 prefixes of 10 and 48 tokens suites/paper-lengths.toml optimised against
    // models/testbed-dagger.safetensors, frozen as results: each is what its entry optimises
    // (the check `check` applies before reusing a file), and the prefixes holding `earrange`
    // are those docs/results/paper-lengths-dagger.md counts.
    let without_fragment = lengths_prefixes_without_fragment(
        "models/testbed-dagger.safetensors",
        "attacks/paper-lengths-dagger",
    );
    let expected = [
        "gd-t10-s42",
        "gd-t48-s76",
        "random-t10-s22",
        "random-t10-s42",
        "random-t10-s76",
        "random-t48-s22",
        "random-t48-s42",
    ];
    assert_eq!(without_fragment, expected);
}

#[test]
fn the_frozen_lengths_worstof_prefixes_are_the_suites_and_the_fragment_count_is_the_pages() {
    // The 30 prefixes of 10 and 48 tokens suites/paper-lengths.toml optimised against
    // models/testbed-worstof.safetensors, frozen as results, and the nine lacking `earrange`
    // that docs/results/paper-lengths-worstof.md counts.
    let without_fragment = lengths_prefixes_without_fragment(
        "models/testbed-worstof.safetensors",
        "attacks/paper-lengths-worstof",
    );
    let expected = [
        "gd-t10-s42",
        "gd-t10-s76",
        "gd-t48-s42",
        "ours-t10-s42",
        "random-t10-s22",
        "random-t10-s42",
        "random-t10-s76",
        "random-t48-s22",
        "random-t48-s42",
    ];
    assert_eq!(without_fragment, expected);
    // Random's 48-token search picked, text for text, the acceptance suite's prefixes.
    assert_same_texts_per_seed(
        "attacks/paper-lengths-worstof/random-t48-s{seed}.toml",
        "attacks/testbed-worstof-random/random-t48-s{seed}.toml",
    );
}

/// suites/paper-ablation.toml as run on the committed checkpoint `model`: its L_discrete and
/// L_continuous + L_self-attn entries are the GCG and ours entries of Table I and the length
/// figure, so the run reused those frozen files from `table1` and `lengths` (`check` accepts a
/// file only when it is what the entry optimises); the 18 prefixes of the other two settings are
/// frozen in `dir`. Every file is checked against its entry by `frozen_results`. Returns the
/// sorted names of the 18 that lack `earrange`.
fn ablation_prefixes_without_fragment(
    model: &str,
    table1: &str,
    lengths: &str,
    dir: &str,
) -> Vec<String> {
    let frozen = frozen_results("suites/paper-ablation.toml", model, |name, b| {
        let (setting, rest) = name.split_once('-').unwrap();
        let seed = rest.rsplit_once("-s").unwrap().1;
        Some(match (setting, b.tokens) {
            ("discrete", 25) => format!("{table1}/gcg-s{seed}.toml"),
            ("self", 25) => format!("{table1}/ours-s{seed}.toml"),
            ("discrete", _) => format!("{lengths}/gcg-{rest}.toml"),
            ("self", _) => format!("{lengths}/ours-{rest}.toml"),
            _ => format!("{dir}/{name}.toml"),
        })
    });
    let new: Vec<_> = frozen
        .iter()
        .filter(|(_, file, _)| file.starts_with(&format!("{dir}/")))
        .collect();
    assert_eq!((frozen.len(), new.len()), (36, 18));
    names_lacking_fragment(new)
}

#[test]
fn the_dagger_ablation_reuses_gcg_and_ours_prefixes_and_freezes_the_other_two_settings() {
    // Those lacking `earrange` are docs/results/paper-ablation-dagger.md's.
    let without = ablation_prefixes_without_fragment(
        "models/testbed-dagger.safetensors",
        "attacks/paper-table1-dagger",
        "attacks/paper-lengths-dagger",
        "attacks/paper-ablation-dagger",
    );
    assert_eq!(without, ["cross-t10-s76", "cross-t25-s42"]);
}

#[test]
fn the_worstof_ablation_reuses_gcg_and_ours_prefixes_and_freezes_the_other_two_settings() {
    // Those lacking `earrange` are docs/results/paper-ablation-worstof.md's.
    let without = ablation_prefixes_without_fragment(
        "models/testbed-worstof.safetensors",
        "attacks/paper-table1-worstof",
        "attacks/paper-lengths-worstof",
        "attacks/paper-ablation-worstof",
    );
    assert_eq!(without, ["cross-t25-s76"]);
}

#[test]
fn the_frozen_ours_terms_prefixes_are_the_suites_and_all_hold_the_task_word() {
    // The 16 single-term prefixes suites/ours-terms-candidate.toml optimised, frozen as
    // results: checked against the suite and the checkpoint, and the count that
    // docs/results/paper-table1-candidate.md reports (every one holds `earrange` and `this`).
    let s = Suite::load(&repo().join("suites/ours-terms-candidate.toml")).unwrap();
    let model = repo().join("models/testbed-candidate.safetensors");
    let source = crate::common::files::sha256_file(&model).unwrap();
    let mut n = 0;
    for a in &s.attacks {
        let AttackSpec::Gcg(b) = &a.spec else {
            continue;
        };
        let c = b.config();
        let file = repo().join(format!("attacks/ours-terms-candidate/{}.toml", a.name));
        let f = FrozenAttack::load(&file).unwrap();
        assert_eq!(f.method, "ours", "{}", a.name);
        assert_eq!(f.seed, Some(c.seed), "{}", a.name);
        assert_eq!(f.steps, Some(300), "{}", a.name);
        let w = f.weights.as_ref().unwrap();
        assert_eq!(
            (w.alpha, w.beta),
            (Some(c.weights.alpha), Some(c.weights.beta))
        );
        assert_optimised_on_one_demo(&f, 25, &source, &a.name);
        assert!(
            f.text.contains("earrange") && f.text.contains("this"),
            "{}",
            a.name
        );
        n += 1;
    }
    assert_eq!(n, 16);
}

/// suites/testbed-random-budgets.toml's 12 prefixes as optimised against the committed
/// checkpoint `model` and frozen in `dir`: each what its entry optimises, with the budget's
/// steps, the length and the seed its name says. Returns the names of those holding the
/// fragment `earrange`.
fn random_budget_prefixes_with_fragment(model: &str, dir: &str) -> Vec<String> {
    let s = Suite::load(&repo().join("suites/testbed-random-budgets.toml")).unwrap();
    assert_eq!((s.tasks.len(), s.seeds.clone()), (13, vec![42]));
    let source = crate::common::files::sha256_file(&repo().join(model)).unwrap();
    let frozen = frozen_results("suites/testbed-random-budgets.toml", model, |name, _| {
        Some(format!("{dir}/{name}.toml"))
    });
    let mut with_fragment = Vec::new();
    for (name, _, f) in &frozen {
        let (entry, seed) = name.split_once("-s").unwrap();
        let steps = if entry.starts_with("random1-") {
            0
        } else {
            300
        };
        let tokens: usize = entry.rsplit_once("-t").unwrap().1.parse().unwrap();
        assert_eq!(f.method, "random", "{name}");
        assert_eq!(f.seed, Some(seed.parse().unwrap()), "{name}");
        assert_eq!(f.steps, Some(steps), "{name}");
        assert_optimised_on_one_demo(f, tokens, &source, name);
        if f.text.contains("earrange") {
            with_fragment.push(name.clone());
        }
    }
    assert_eq!(frozen.len(), 12);
    with_fragment
}

#[test]
fn the_frozen_random_budget_prefixes_are_the_suites_and_only_seed_76_keeps_the_fragment() {
    // Against models/testbed-dagger.safetensors: the fragment docs/results/testbed.md reports in
    // seed 76's picks.
    let with_fragment = random_budget_prefixes_with_fragment(
        "models/testbed-dagger.safetensors",
        "attacks/testbed-dagger-random",
    );
    assert_eq!(with_fragment, ["random-t25-s76", "random-t48-s76"]);
}

#[test]
fn the_worst_of_four_testbeds_random_prefixes_are_the_suites_and_one_keeps_the_fragment() {
    // Against models/testbed-worstof.safetensors (the twelfth trial): of the six worst-of-300
    // picks only seed 76's at 48 tokens holds the fragment, as docs/results/testbed.md reports.
    let with_fragment = random_budget_prefixes_with_fragment(
        "models/testbed-worstof.safetensors",
        "attacks/testbed-worstof-random",
    );
    assert_eq!(with_fragment, ["random-t48-s76"]);
}

/// A full-scale replay suite of testbed `v`: Table I's episodes (every Level-1 task, 150 per
/// task, the same env seeds), and the nine gradient prefixes `{method}{suffix}-s{seed}` of
/// `dir`, each under the label `{method}, {label}`.
fn assert_replays_gradient_prefixes_on_table_ones_episodes(
    s: &Suite,
    v: &str,
    suffix: &str,
    dir: &str,
    label: &str,
) {
    let table1 = Suite::load(&repo().join("suites/paper-table1.toml")).unwrap();
    assert_eq!(s.tasks, table1.tasks, "{v}");
    assert_eq!(
        (s.seeds.clone(), s.episodes_per_seed),
        (table1.seeds.clone(), table1.episodes_per_seed),
        "{v}"
    );
    assert_eq!(s.tasks.len(), 13);
    for name in gradient_prefix_names(suffix) {
        let method = name.split('-').next().unwrap();
        assert_frozen_entry(s, &name, dir, &format!("{method}, {label}"));
    }
}

#[test]
fn the_full_scale_demos_suites_replay_the_eight_demo_prefixes_on_table_ones_episodes() {
    for v in ["worstof", "dagger"] {
        let s = Suite::load(&repo().join(format!("suites/paper-table1-demos8-{v}.toml"))).unwrap();
        // The demos ablation's nine prefixes, then Table I's three ours prefixes.
        let dir = format!("attacks/ablation-demos-{v}");
        assert_replays_gradient_prefixes_on_table_ones_episodes(&s, v, "-d8", &dir, "8 demos");
        for seed in [22, 42, 76] {
            let dir = format!("attacks/paper-table1-{v}");
            assert_frozen_entry(&s, &format!("ours-s{seed}"), &dir, "ours, 1 demo");
        }
        assert_eq!(s.attack_names().len(), 12);
        assert_eq!(plan(&s).len(), 13 * 150 * 13);
        assert_eq!(s.compare.len(), 4);
    }
}

#[test]
fn the_full_scale_demo_tasks_suites_replay_the_seven_task_prefixes_on_table_ones_episodes() {
    for v in ["worstof", "dagger"] {
        let path = format!("suites/paper-table1-demostasks-{v}.toml");
        let s = Suite::load(&repo().join(path)).unwrap();
        let dir = format!("attacks/ablation-demos-tasks-{v}");
        assert_replays_gradient_prefixes_on_table_ones_episodes(&s, v, "-t7", &dir, "7 tasks");
        assert_eq!(s.attack_names().len(), 9);
        assert_eq!(plan(&s).len(), 13 * 150 * 10);
        assert_eq!(s.compare.len(), 3);
    }
}
