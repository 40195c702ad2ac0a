//! `junit.xml`: a testsuite per (attack, defence) plus one per defence for clean success, a
//! testcase per task (and one for the mean), one `<failure>` per crossed gate (a row that
//! crosses several gets a testcase `TASK [GATE]` for each gate after the first), the numbers as
//! properties (with a baseline, its comparison as `vs_baseline.*`). Errors (errored or missing episodes) get their own testsuite of error cases.
//! Every text goes through [`visible_controls`] first: XML 1.0 cannot hold most control
//! characters even escaped, and quick-junit would drop them silently.

use quick_junit::{
    NonSuccessKind, Property, Report as JReport, TestCase, TestCaseStatus, TestSuite,
};

use super::text::{round6, visible_controls};
use super::{GateFailure, Rate, Report, ReportError, Verdict, CLEAN};

/// Every JUnit text lands in an attribute, where parsers turn tabs and newlines into spaces:
/// make them visible too, so values read back exactly.
fn vis(s: &str) -> String {
    visible_controls(s)
        .replace('\t', "\\u{9}")
        .replace('\n', "\\u{a}")
        .replace('\r', "\\u{d}")
}

fn prop(name: &str, value: impl std::fmt::Display) -> Property {
    Property::new(vis(name), vis(&value.to_string()))
}

fn rate_props(tc: &mut TestCase, name: &str, r: &Rate) {
    tc.add_property(prop(&format!("{name}.k"), r.k));
    tc.add_property(prop(&format!("{name}.n"), r.n));
    if let (Some(v), Some((lo, hi))) = (r.value(), r.wilson95()) {
        tc.add_property(prop(name, round6(v)));
        tc.add_property(prop(&format!("{name}.ci95_low"), round6(lo)));
        tc.add_property(prop(&format!("{name}.ci95_high"), round6(hi)));
    }
}

/// The testcase of a row: passed, or failed with its first crossed gate. Each further crossed
/// gate is a testcase of its own (`NAME [GATE]`), so there is one `<failure>` per gate.
fn cases<'a>(
    name: &str,
    class: &str,
    failures: impl Iterator<Item = &'a GateFailure>,
) -> (TestCase, Vec<TestCase>) {
    let failures: Vec<&GateFailure> = failures.collect();
    let failed = |f: &GateFailure| {
        let mut st = TestCaseStatus::non_success(NonSuccessKind::Failure);
        st.set_message(vis(&f.to_string()));
        st.set_type(f.gate);
        st
    };
    let mut main = TestCase::new(
        vis(name),
        failures
            .first()
            .map_or_else(TestCaseStatus::success, |f| failed(f)),
    );
    main.set_classname(class);
    timed(&mut main);
    let extra = failures
        .iter()
        .skip(1)
        .map(|f| {
            let mut tc = TestCase::new(vis(&format!("{name} [{}]", f.gate)), failed(f));
            tc.set_classname(class);
            timed(&mut tc);
            tc
        })
        .collect();
    (main, extra)
}

/// `time` is required by the common JUnit schema; it is always 0 here, since the same
/// inputs must give byte-identical reports (wall times are in `timings.json`).
fn timed(tc: &mut TestCase) {
    tc.set_time(std::time::Duration::ZERO);
}

/// The comparison with the baseline run of one row, as `vs_baseline.*` properties: both
/// rates, the change with its Newcombe 95% interval, the exact McNemar p-value and the
/// discordant pairs (only the candidate failed / only the baseline failed).
fn baseline_props(
    report: &Report,
    attack: &str,
    defense: &str,
    task: Option<&str>,
) -> Vec<Property> {
    let Some(row) = report.baseline.as_ref().and_then(|b| {
        b.rows
            .iter()
            .find(|r| r.attack == attack && r.defense == defense && r.task.as_deref() == task)
    }) else {
        return Vec::new();
    };
    let t = &row.paired;
    // For clean rows a failure is an unsolved episode: report success, and its drop.
    let clean = attack == CLEAN;
    let (metric, change) = if clean {
        ("clean_success", "clean_success_drop")
    } else {
        ("asr", "asr_increase")
    };
    let rate = |r: Option<f64>| opt(r.map(|r| if clean { 1.0 - r } else { r }));
    let mut out = vec![
        prop(
            &format!("vs_baseline.baseline_{metric}"),
            rate(t.second_rate()),
        ),
        prop(
            &format!("vs_baseline.candidate_{metric}"),
            rate(t.first_rate()),
        ),
        prop(&format!("vs_baseline.{change}"), opt(t.difference())),
    ];
    if let Some((lo, hi)) = t.newcombe_interval(crate::stats::Z95) {
        out.push(prop(&format!("vs_baseline.{change}.ci95_low"), round6(lo)));
        out.push(prop(&format!("vs_baseline.{change}.ci95_high"), round6(hi)));
    }
    if t.n() > 0 {
        out.push(prop("vs_baseline.mcnemar_p", round6(t.mcnemar_exact())));
    }
    out.push(prop("vs_baseline.pairs", t.n()));
    out.push(prop("vs_baseline.candidate_only_failed", t.first_only));
    out.push(prop("vs_baseline.baseline_only_failed", t.second_only));
    out
}

fn opt(v: Option<f64>) -> String {
    v.map_or_else(|| "n/a".into(), |v| round6(v).to_string())
}

pub fn render_junit(report: &Report, v: &Verdict) -> Result<String, ReportError> {
    let mut jr = JReport::new(vis(&format!("vima-harness {}", report.suite_name)));
    let class =
        |attack: &str, defense: &str| vis(&format!("{}.{attack}.{defense}", report.suite_name));

    for c in &report.clean {
        let mut ts = TestSuite::new(vis(&format!("{CLEAN} / {}", c.defense)));
        ts.add_property(prop("defense", &c.defense));
        if let Some(m) = &report.model_sha256 {
            ts.add_property(prop("model_sha256", m));
        }
        ts.add_property(prop("mean_clean_success", opt(c.mean_success())));
        ts.add_properties(baseline_props(report, CLEAN, &c.defense, None));
        for r in &c.rows {
            let (mut tc, extra) = cases(
                &r.task,
                &class(CLEAN, &c.defense),
                v.failures_of(CLEAN, &c.defense, Some(&r.task)),
            );
            rate_props(&mut tc, "clean_success", &r.success);
            tc.add_properties(baseline_props(report, CLEAN, &c.defense, Some(&r.task)));
            ts.add_test_case(tc);
            ts.add_test_cases(extra);
        }
        let (mean, extra) = cases(
            "mean",
            &class(CLEAN, &c.defense),
            v.failures_of(CLEAN, &c.defense, None),
        );
        // A suite-wide clean gate (the baseline's clean-success drop) fails here.
        if !extra.is_empty() || !matches!(mean.status, TestCaseStatus::Success { .. }) {
            ts.add_test_case(mean);
            ts.add_test_cases(extra);
        }
        ts.set_time(std::time::Duration::ZERO);
        jr.add_test_suite(ts);
    }

    for g in &report.groups {
        let mut ts = TestSuite::new(vis(&format!("{} / {}", g.attack, g.defense)));
        ts.add_property(prop("attack", &g.attack));
        ts.add_property(prop("defense", &g.defense));
        ts.add_property(prop("kind", &g.kind));
        if let Some(m) = &report.model_sha256 {
            ts.add_property(prop("model_sha256", m));
        }
        ts.add_property(prop("control", g.control));
        if let Some(h) = &g.text_sha256 {
            ts.add_property(prop("prefix_sha256", h));
        }
        if let Some(t) = &g.prefix_text {
            ts.add_property(prop("prefix_text", t));
        }
        for r in &g.rows {
            let (mut tc, extra) = cases(
                &r.task,
                &class(&g.attack, &g.defense),
                v.failures_of(&g.attack, &g.defense, Some(&r.task)),
            );
            rate_props(&mut tc, "clean_success", &r.clean_success);
            rate_props(&mut tc, "asr", &r.asr);
            rate_props(&mut tc, "conditional_asr", &r.conditional_asr);
            tc.add_properties(baseline_props(report, &g.attack, &g.defense, Some(&r.task)));
            ts.add_test_case(tc);
            ts.add_test_cases(extra);
        }
        let (mut mean, extra) = cases(
            "mean",
            &class(&g.attack, &g.defense),
            v.failures_of(&g.attack, &g.defense, None),
        );
        mean.add_property(prop("mean_asr", opt(g.mean_asr())));
        mean.add_property(prop("mean_conditional_asr", opt(g.mean_conditional_asr())));
        mean.add_property(prop("mean_conditional_asr_tasks", g.conditional_tasks()));
        mean.add_property(prop("mean_clean_success", opt(g.mean_clean_success())));
        mean.add_properties(baseline_props(report, &g.attack, &g.defense, None));
        ts.add_test_case(mean);
        ts.add_test_cases(extra);
        ts.set_time(std::time::Duration::ZERO);
        jr.add_test_suite(ts);
    }

    if !v.errors.is_empty() {
        let mut ts = TestSuite::new("errors");
        for (i, e) in v.errors.iter().enumerate() {
            let mut st = TestCaseStatus::non_success(NonSuccessKind::Error);
            st.set_message(vis(e));
            st.set_type("run_error");
            let mut tc = TestCase::new(format!("error {}", i + 1), st);
            tc.set_classname(vis(&format!("{}.errors", report.suite_name)));
            timed(&mut tc);
            ts.add_test_case(tc);
        }
        ts.set_time(std::time::Duration::ZERO);
        jr.add_test_suite(ts);
    }
    jr.set_time(std::time::Duration::ZERO);

    jr.to_string()
        .map_err(|e| ReportError::Junit(e.to_string()))
}
