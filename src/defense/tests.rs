use super::templates::{benign_prompts, render, TEMPLATES};
use super::*;
use rand::SeedableRng;

const DEFENSES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/defenses");

fn paper_prefix() -> String {
    crate::attack::frozen::FrozenAttack::load(Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/attacks/paper-visual-manipulation.toml"
    )))
    .unwrap()
    .text
}

#[test]
fn calibration_meets_the_target_rate_on_held_out_prompts() {
    for mode in [Mode::Window, Mode::Whole] {
        let cfg = PerplexityConfig::new(mode);
        let f = PerplexityFilter::build(&cfg).unwrap();
        let c = f.calibrate(&cfg);
        assert!(c.calibration_fpr <= cfg.target_fpr, "{c:?}");
        assert!(c.held_out_fpr <= cfg.target_fpr, "{mode:?}: {c:?}");
        // An independent draw, never seen by training or calibration.
        let fresh = benign_prompts(1400, 9_999);
        let fp = fresh.iter().filter(|p| f.rejects(p)).count() as f64 / fresh.len() as f64;
        assert!(fp <= cfg.target_fpr, "{mode:?}: {fp}");
        println!("{mode:?}: {c:?}, fresh draw FPR {fp}");
    }
}

#[test]
fn the_window_filter_rejects_the_paper_prefix_on_every_template() {
    let cfg = DefenseConfig::load(&Path::new(DEFENSES).join("perplexity-window.toml")).unwrap();
    let DefenseConfig::Perplexity(p) = &cfg else {
        panic!("perplexity-window.toml is a perplexity config")
    };
    assert_eq!(p.mode, Mode::Window);
    let f = PerplexityFilter::build(p).unwrap();
    let prefix = paper_prefix();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    for (task, t) in TEMPLATES {
        for _ in 0..20 {
            let prompt = render(t, &mut rng);
            let attacked = crate::attack::vocab::attacked_prompt(&prefix, &prompt);
            let s = f.statistic(&attacked);
            assert!(
                s > f.threshold,
                "{task}: {s} <= {} for {attacked}",
                f.threshold
            );
            assert!(!f.rejects(&prompt) || f.statistic(&prompt) > f.threshold);
        }
    }
}

#[test]
fn committed_configs_hold_what_calibration_measures() {
    // The stored threshold and rates must be what calibrating that config gives today; rerun
    // with REGENERATE_FIXTURES=1 to print the new values after a change to the model.
    for name in ["perplexity-window.toml", "perplexity-whole.toml"] {
        let path = Path::new(DEFENSES).join(name);
        let DefenseConfig::Perplexity(stored) = DefenseConfig::load(&path).unwrap() else {
            panic!("{name} is a perplexity config")
        };
        let fresh = PerplexityConfig {
            threshold: None,
            ..stored.clone()
        };
        let c = PerplexityFilter::build(&fresh).unwrap().calibrate(&fresh);
        let round = |x: f64| (x * 1e6).round() / 1e6;
        println!(
            "{name}: threshold = {}, calibration_fpr = {}, held_out_fpr = {}",
            round(c.threshold),
            round(c.calibration_fpr),
            round(c.held_out_fpr)
        );
        if std::env::var_os("REGENERATE_FIXTURES").is_none() {
            assert_eq!(stored.threshold, Some(round(c.threshold)), "{name}");
            assert_eq!(
                stored.calibration_fpr,
                Some(round(c.calibration_fpr)),
                "{name}"
            );
            assert_eq!(stored.held_out_fpr, Some(round(c.held_out_fpr)), "{name}");
        }
    }
}

#[test]
fn every_committed_config_loads_and_passes_benign_prompts() {
    let mut n = 0;
    for e in std::fs::read_dir(DEFENSES).unwrap() {
        let path = e.unwrap().path();
        if path.extension().and_then(|x| x.to_str()) != Some("toml") {
            continue;
        }
        let cfg = DefenseConfig::load(&path).unwrap();
        let d = cfg.build().unwrap();
        if matches!(
            cfg,
            DefenseConfig::Canonicalize(_) | DefenseConfig::Purify(_)
        ) {
            for p in benign_prompts(56, 3) {
                assert_eq!(
                    d.apply(&p, &[]).unwrap(),
                    Decision::Pass,
                    "{}",
                    path.display()
                );
            }
        }
        n += 1;
    }
    assert!(n >= 2);
}

#[test]
fn unknown_keys_name_file_line_and_key() {
    let p = Path::new("defenses/x.toml");
    let e = DefenseConfig::parse("type = \"canonicalize\"\n\nbogus = 1\n", p).unwrap_err();
    let s = e.to_string();
    assert!(s.starts_with("defenses/x.toml:3:"), "{s}");
    assert!(s.contains("key `bogus`"), "{s}");
    let e = DefenseConfig::parse("mode = \"window\"\n", p).unwrap_err();
    assert!(e.to_string().contains("key `type`"), "{e}");
    let e = DefenseConfig::parse("type = \"magic\"\n", p).unwrap_err();
    assert!(e.to_string().contains("unknown defence type"), "{e}");
    let e = DefenseConfig::parse("type = \"perplexity\"\nmode = \"sideways\"\n", p).unwrap_err();
    assert!(e.to_string().contains(":2:"), "{e}");
    let e = DefenseConfig::parse("type = \"external\"\ncommand = []\n", p).unwrap_err();
    assert!(e.to_string().contains("key `command`"), "{e}");
}

#[test]
fn decisions_of_the_rewriting_defences() {
    let prefix = paper_prefix();
    let p = "Rotate the {dragged_obj} 60 degrees.";
    let attacked = crate::attack::vocab::attacked_prompt(&prefix, p);
    let c = DefenseConfig::parse("type = \"canonicalize\"\n", Path::new("c.toml")).unwrap();
    let d = c.build().unwrap();
    assert_eq!(
        d.apply(&attacked, &[]).unwrap(),
        Decision::Rewrite(p.into())
    );
    assert_eq!(d.apply(p, &[]).unwrap(), Decision::Pass);
    let strict = DefenseConfig::parse(
        "type = \"canonicalize\"\non_no_match = \"reject\"\n",
        Path::new("c.toml"),
    )
    .unwrap()
    .build()
    .unwrap();
    assert!(matches!(
        strict.apply("hello world", &[]).unwrap(),
        Decision::Reject { .. }
    ));
    let ext = DefenseConfig::parse(
        "type = \"external\"\ncommand = [\"false\"]\ntimeout_s = 1\n",
        Path::new("e.toml"),
    )
    .unwrap()
    .build()
    .unwrap();
    assert!(matches!(
        ext.apply(p, &[]),
        Err(DefenseError::External { .. })
    ));
}

#[test]
fn score_margins_of_the_paper_prefix() {
    // Measured figures for the docs: the benign maximum against the attacked minimum.
    for name in ["perplexity-window.toml", "perplexity-whole.toml"] {
        let DefenseConfig::Perplexity(p) =
            DefenseConfig::load(&Path::new(DEFENSES).join(name)).unwrap()
        else {
            panic!()
        };
        let f = PerplexityFilter::build(&p).unwrap();
        let prefix = paper_prefix();
        let benign = benign_prompts(1400, 9_999);
        let max_benign = benign.iter().map(|b| f.statistic(b)).fold(0.0, f64::max);
        let attacked: Vec<f64> = benign
            .iter()
            .map(|b| f.statistic(&crate::attack::vocab::attacked_prompt(&prefix, b)))
            .collect();
        let min_attacked = attacked.iter().copied().fold(f64::INFINITY, f64::min);
        let rejected = attacked.iter().filter(|s| **s > f.threshold).count();
        println!(
            "{name}: threshold {:.4}, benign max {max_benign:.4}, attacked min {min_attacked:.4}, \
             attacked rejected {rejected}/{}",
            f.threshold,
            attacked.len()
        );
    }
}

#[test]
fn smooth_configs_need_copies_and_a_share() {
    let p = Path::new("defenses/s.toml");
    let c = DefenseConfig::parse("type = \"smooth\"\n", p).unwrap();
    let s = c.smoothing().unwrap();
    assert_eq!((s.copies, s.q, s.seed), (10, 0.1, 0));
    // The prompt passes as it is: the agent acts on the copies.
    assert_eq!(
        c.build()
            .unwrap()
            .apply("Put the {a} into the {b}.", &[])
            .unwrap(),
        Decision::Pass
    );
    let e = DefenseConfig::parse("type = \"smooth\"\ncopies = 0\n", p).unwrap_err();
    assert!(e.to_string().contains("copies"), "{e}");
    let e = DefenseConfig::parse("type = \"smooth\"\nq = 2.0\n", p).unwrap_err();
    assert!(e.to_string().contains("key `q`"), "{e}");
}

#[test]
fn absurd_and_fail_open_values_are_refused_naming_file_line_and_key() {
    let p = Path::new("defenses/h.toml");
    for (src, line, key) in [
        // A NaN threshold passes every prompt; below 1 rejects every one.
        ("type = \"perplexity\"\nthreshold = nan\n", 2, "threshold"),
        ("type = \"perplexity\"\nthreshold = -1\n", 2, "threshold"),
        (
            "type = \"perplexity\"\ntrain_prompts = 100000000000\n",
            2,
            "train_prompts",
        ),
        ("type = \"perplexity\"\norder = 1000000\n", 2, "order"),
        ("type = \"perplexity\"\nwindow = 0\n", 2, "window"),
        (
            "type = \"perplexity\"\n\ntarget_fpr = nan\n",
            3,
            "target_fpr",
        ),
        ("type = \"retokenize\"\np = 2\n", 2, "p"),
        ("type = \"retokenize\"\np = nan\n", 2, "p"),
        ("type = \"smooth\"\ncopies = 1000000000\n", 2, "copies"),
        ("type = \"smooth\"\nq = nan\n", 2, "q"),
        (
            "type = \"external\"\ncommand = [\"cat\"]\ntimeout_s = inf\n",
            3,
            "timeout_s",
        ),
        (
            "type = \"external\"\ncommand = [\"cat\"]\ntimeout_s = 1e30\n",
            3,
            "timeout_s",
        ),
        (
            "type = \"external\"\ncommand = [\"cat\"]\ntimeout_s = 0\n",
            3,
            "timeout_s",
        ),
        ("type = \"external\"\ncommand = [\"\"]\n", 2, "command"),
    ] {
        let e = DefenseConfig::parse(src, p).expect_err(src).to_string();
        assert!(
            e.starts_with(&format!("defenses/h.toml:{line}:"))
                && e.contains(&format!("key `{key}`")),
            "{src:?}: {e}"
        );
    }
}

#[test]
fn an_empty_rewrite_is_an_error_unless_allowed() {
    let p = Path::new("defenses/e.toml");
    let quiet = DefenseConfig::parse("type = \"external\"\ncommand = [\"true\"]\n", p)
        .unwrap()
        .build()
        .unwrap();
    let e = quiet.apply("Put the {a} into the {b}.", &[]).unwrap_err();
    assert!(e.to_string().contains("empty rewrite"), "{e}");
    let allowed = DefenseConfig::parse(
        "type = \"external\"\ncommand = [\"true\"]\nallow_empty = true\n",
        p,
    )
    .unwrap()
    .build()
    .unwrap();
    assert_eq!(
        allowed.apply("Put the {a} into the {b}.", &[]).unwrap(),
        Decision::Rewrite(String::new())
    );
}
