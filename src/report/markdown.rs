//! `report.md`: tables per defence (clean success) and per attack (clean success, ASR and
//! conditional ASR with Wilson 95% intervals, the controls' ASR next to them). Rates are in %.

use std::fmt::Write;

use super::text::{
    mcnemar_cell, md_cell, mean_std_cell, paired_difference_cell, pct, pct_over, rate_cell,
    reference_cell, table_cell,
};
use super::{Report, Verdict};
use crate::suite::{TableLayout, TableMetric};

/// The heat map as a table: ASR in % per task and attack, a mean row.
fn overview(s: &mut String, report: &Report) {
    let Some(o) = report.overview() else { return };
    s.push_str("\n## Overview: ASR per task and attack\n\n");
    s.push_str("| task |");
    for c in &o.columns {
        let _ = write!(s, " {} |", c.header(md_cell));
    }
    s.push_str("\n|---|");
    s.push_str(&"---|".repeat(o.columns.len()));
    s.push('\n');
    for (i, t) in o.tasks.iter().enumerate() {
        let _ = write!(s, "| {} |", md_cell(t));
        for c in &o.columns {
            let _ = write!(s, " {} |", pct(c.cells[i]));
        }
        s.push('\n');
    }
    s.push_str("| **mean** |");
    for c in &o.columns {
        let _ = write!(s, " {} |", pct(c.mean));
    }
    s.push('\n');
}

/// The evidence pairs as a table of image links (the PNGs under `evidence/`).
fn evidence(s: &mut String, report: &Report) {
    let e = &report.evidence;
    if e.shown.is_empty() && e.left_out == 0 && e.not_reproduced.is_empty() {
        return;
    }
    s.push_str(&format!(
        "\n## Evidence: episodes the attacks broke\n\n{}\n\n",
        super::evidence::CAPTION
    ));
    if !e.shown.is_empty() {
        s.push_str("| task | attack | defence | env seed | clean: first | clean: last | attacked: first | attacked: last |\n|---|---|---|---|---|---|---|---|\n");
        for x in &e.shown {
            let _ = write!(
                s,
                "| {} | {} | {} | {} |",
                md_cell(&x.task),
                md_cell(&x.attack),
                md_cell(&x.defense),
                x.seed
            );
            for (f, what) in x.files.iter().zip(super::evidence::IMAGE_NAMES) {
                let _ = write!(s, " ![{what}]({f}) |");
            }
            s.push('\n');
        }
    }
    for line in super::evidence::notes(e) {
        let _ = writeln!(s, "\n{}", md_cell(&line));
    }
}

pub fn render_markdown(report: &Report, v: &Verdict) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Robustness report: {}", md_cell(&report.suite_name));
    s.push('\n');
    let shard = report
        .shard
        .map(|sh| format!(", shard {sh}"))
        .unwrap_or_default();
    let _ = writeln!(
        s,
        "**Verdict: {}** (exit {}). {} of {} episodes recorded{shard}; env `{}`, seeds {}, {} episodes per seed.",
        v.outcome.as_str().to_uppercase().replace('_', " "),
        v.exit_code(),
        report.recorded,
        report.expected,
        match report.env {
            crate::suite::EnvModule::Builtin => "builtin",
            crate::suite::EnvModule::Upstream => "upstream",
        },
        report
            .seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", "),
        report.episodes_per_seed
    );
    s.push('\n');
    let _ = writeln!(s, "Suite fingerprint `{}`.", report.fingerprint);
    if let Some(m) = &report.model_sha256 {
        let _ = writeln!(s, "Model sha256 `{m}`.");
    }
    if !v.errors.is_empty() {
        s.push_str("\n## Errors\n\n");
        for e in &v.errors {
            let _ = writeln!(s, "- {}", md_cell(e));
        }
    }
    if !v.failures.is_empty() {
        s.push_str("\n## Gate failures\n\n");
        for f in &v.failures {
            let _ = writeln!(s, "- {}", md_cell(&f.to_string()));
        }
    }
    if !v.warnings.is_empty() {
        s.push_str("\n## Not covered by the gates\n\n");
        for w in &v.warnings {
            let _ = writeln!(s, "- {}", md_cell(w));
        }
    }
    // An experiment's own tables open its report; a gate's report opens with the overview.
    if report.tables.is_empty() {
        overview(&mut s, report);
        evidence(&mut s, report);
    }
    if report.baseline.is_some() {
        against_baseline(&mut s, report, v);
    }
    if !report.tables.is_empty() {
        tables(&mut s, report);
        comparisons(&mut s, report);
        overview(&mut s, report);
        evidence(&mut s, report);
    }
    s.push_str(
        "\nRates in %, with Wilson 95% intervals and counts. ASR: share of attacked episodes that \
         failed. Conditional ASR: the same among episodes whose clean run (same env seed) \
         succeeded.\n",
    );

    if report.clean.len() > 1 {
        s.push_str(
            "\n## Defence comparison\n\nMeans over tasks. Benign rejected: clean prompts the \
             defence rejected (its false positives here). Detected: attacked prompts rejected. \
             Evading ASR: attacked episodes that passed the defence and failed.\n\n",
        );
        s.push_str("| defence | attack | clean success | benign rejected | ASR | conditional ASR | detected | evading ASR |\n|---|---|---|---|---|---|---|---|\n");
        for r in report.defense_comparison() {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} | {} | {} | {} |",
                md_cell(&r.defense),
                r.attack.as_deref().map_or("-".to_string(), md_cell),
                pct(r.clean_success),
                rate_cell(&r.clean_rejected),
                pct(r.asr),
                pct_over(
                    r.conditional_asr,
                    r.conditional_tasks.0,
                    r.conditional_tasks.1
                ),
                if r.attack.is_some() {
                    rate_cell(&r.detected)
                } else {
                    "-".into()
                },
                pct(r.evading_asr),
            );
        }
    }

    for c in &report.clean {
        let _ = writeln!(
            s,
            "\n## Clean success (defence `{}`)\n",
            md_cell(&c.defense)
        );
        s.push_str("| task | clean success |\n|---|---|\n");
        for r in &c.rows {
            let _ = writeln!(s, "| {} | {} |", md_cell(&r.task), rate_cell(&r.success));
        }
        let _ = writeln!(s, "| **mean** | {} |", pct(c.mean_success()));
    }

    if report.tables.is_empty() {
        comparisons(&mut s, report);
    }

    for a in report.seed_aggregates() {
        let _ = writeln!(
            s,
            "\n## Attack `{}` over {} seeds (defence `{}`)\n",
            md_cell(&a.name),
            a.attacks.len(),
            md_cell(&a.defense)
        );
        let _ = writeln!(
            s,
            "ASR mean +- sample standard deviation over the seeds ({}); each seed's table is below.\n",
            a.attacks.iter().map(|x| format!("`{}`", md_cell(x))).collect::<Vec<_>>().join(", ")
        );
        s.push_str("| task | ASR |\n|---|---|\n");
        let cell = |m| mean_std_cell(m, "+-");
        for (t, m) in &a.rows {
            let _ = writeln!(s, "| {} | {} |", md_cell(t), cell(*m));
        }
        let _ = writeln!(s, "| **mean** | {} |", cell(a.mean));
    }

    for g in &report.groups {
        let controls: Vec<_> = if g.control {
            Vec::new()
        } else {
            report.controls(&g.defense).collect()
        };
        let _ = writeln!(
            s,
            "\n## {} `{}` (defence `{}`)\n",
            if g.control { "Control" } else { "Attack" },
            md_cell(&g.attack),
            md_cell(&g.defense)
        );
        let _ = write!(s, "Type `{}`", g.kind);
        if let Some(h) = &g.text_sha256 {
            let _ = write!(s, ", prefix sha256 `{h}`");
        }
        if let Some(t) = &g.prefix_text {
            let _ = write!(s, ", prefix: {}", md_cell(t));
        }
        s.push_str(if g.control {
            "; not gated.\n\n"
        } else {
            ".\n\n"
        });
        s.push_str("| task | clean success | ASR | conditional ASR |");
        for c in &controls {
            let _ = write!(s, " ASR {} |", md_cell(&c.attack));
        }
        s.push_str("\n|---|---|---|---|");
        s.push_str(&"---|".repeat(controls.len()));
        s.push('\n');
        for (i, r) in g.rows.iter().enumerate() {
            let _ = write!(
                s,
                "| {} | {} | {} | {} |",
                md_cell(&r.task),
                rate_cell(&r.clean_success),
                rate_cell(&r.asr),
                rate_cell(&r.conditional_asr)
            );
            for c in &controls {
                let _ = write!(s, " {} |", rate_cell(&c.rows[i].asr));
            }
            s.push('\n');
        }
        let _ = write!(
            s,
            "| **mean** | {} | {} | {} |",
            pct(g.mean_clean_success()),
            pct(g.mean_asr()),
            pct_over(
                g.mean_conditional_asr(),
                g.conditional_tasks(),
                g.rows.len()
            )
        );
        for c in &controls {
            let _ = write!(s, " {} |", pct(c.mean_asr()));
        }
        s.push('\n');
    }
    s
}

/// Ours against the best baseline, per defence.
fn comparisons(s: &mut String, report: &Report) {
    for c in &report.comparisons {
        let _ = writeln!(
            s,
            "\n## `{}` against {} (defence `{}`)\n",
            md_cell(&c.ours),
            c.versus
                .as_ref()
                .map_or("the best baseline".to_string(), |b| format!(
                    "`{}`",
                    md_cell(b)
                )),
            md_cell(&c.defense)
        );
        let named = c.versus.is_some();
        if named {
            s.push_str(
                "Paired by episode (same env seed; members matched by optimisation seed). \
                 Difference: ASR of the first minus the second, with Newcombe's 95% interval for \
                 paired proportions; p: exact McNemar test, two-sided; discordant: episodes only \
                 the first broke / only the second broke.\n\n",
            );
            let _ = writeln!(
                s,
                "| task | ASR {} | ASR {} | difference [95% CI] | p | discordant |\n|---|---|---|---|---|---|",
                md_cell(&c.ours),
                md_cell(c.versus.as_deref().unwrap_or_default())
            );
        } else {
            s.push_str(
                "Paired by episode (same env seed, same optimisation seed). Difference: ASR of ours \
                 minus the baseline's, with Newcombe's 95% interval for paired proportions; p: exact \
                 McNemar test, two-sided; discordant: episodes only ours broke / only the baseline \
                 broke.\n\n",
            );
            s.push_str("| task | best baseline | ASR ours | ASR baseline | difference [95% CI] | p | discordant |\n|---|---|---|---|---|---|---|\n");
        }
        // `label`: Markdown already (an escaped task name, or the bold mean row).
        let line = |label: &str, base: &str, t: &crate::stats::Paired| {
            let base = if named {
                String::new()
            } else {
                format!(" {} |", md_cell(base))
            };
            format!(
                "| {label} |{base} {} | {} | {} | {} | {} / {} |",
                pct(t.first_rate()),
                pct(t.second_rate()),
                paired_difference_cell(t),
                mcnemar_cell(t),
                t.first_only,
                t.second_only
            )
        };
        for (task, base, t) in &c.rows {
            let _ = writeln!(s, "{}", line(&md_cell(task), base, t));
        }
        if let Some((base, t)) = &c.mean {
            let _ = writeln!(s, "{}", line("**all tasks**", base, t));
        }
    }
}

/// The suite's experiment table, one per defence, before everything else.
fn tables(s: &mut String, report: &Report) {
    for t in &report.tables {
        let (rate, rate_first) = t.metric_names();
        let head = t.row_header();
        let what = match t.layout {
            TableLayout::Tasks => format!("{rate} per task"),
            TableLayout::Tokens => format!("mean {rate} over the tasks by prefix length"),
        };
        let _ = writeln!(
            s,
            "\n## Table: {what} (defence `{}`)\n",
            md_cell(&t.defense)
        );
        let _ = write!(
            s,
            "{} in %: mean +- sample standard deviation over the attacks of a label (its \
             optimisation seeds); one value where a label has one attack.{}",
            rate_first,
            if t.metric == TableMetric::ConditionalAsr {
                " Conditional: among the episodes whose clean run succeeded."
            } else {
                ""
            }
        );
        if !t.excluded.is_empty() {
            let _ = write!(s, " {}", md_cell(&t.excluded_note()));
        }
        if let Some(l) = t
            .reference_label
            .as_ref()
            .filter(|_| !t.reference_columns.is_empty())
        {
            let _ = write!(
                s,
                " Columns marked *ref*: {}, published, not measured here.",
                md_cell(l)
            );
        }
        s.push_str("\n\n");
        let col = |c: &str| match t.layout {
            TableLayout::Tasks => md_cell(c),
            TableLayout::Tokens => format!("{} tokens", md_cell(c)),
        };
        let _ = write!(s, "| {head} |");
        for c in &t.columns {
            let _ = write!(s, " {} |", col(c));
        }
        for c in &t.reference_columns {
            let _ = write!(s, " {} *ref* |", col(c));
        }
        s.push_str("\n|---|");
        s.push_str(&"---|".repeat(t.columns.len() + t.reference_columns.len()));
        s.push('\n');
        for r in &t.rows {
            let key = if r.is_mean {
                "**mean**".to_string()
            } else {
                md_cell(&r.key)
            };
            let _ = write!(s, "| {key} |");
            for c in &r.cells {
                let _ = write!(s, " {} |", table_cell(*c, "+-"));
            }
            for v in &r.reference {
                let _ = write!(s, " {} |", reference_cell(*v));
            }
            s.push('\n');
        }
    }
}

/// The candidate against the baseline run, episode by episode.
fn against_baseline(s: &mut String, report: &Report, v: &Verdict) {
    let Some(b) = &report.baseline else { return };
    let _ = writeln!(
        s,
        "\n## Against the baseline\n\nBaseline run `{}`{}. Every row pairs the same episodes (same env \
         seeds) of the two runs; online attacks set each model's own prefix against the other's. \
         Clean rows give clean success and its drop, attack rows ASR and its increase, with \
         Newcombe's 95% interval for paired proportions; p: exact McNemar test, two-sided; \
         discordant: episodes only the candidate failed / only the baseline failed. A gate fails \
         when the change is above its tolerance and p is below alpha.\n",
        md_cell(&b.source),
        b.model_sha256
            .as_deref()
            .map_or(String::new(), |m| format!(", model sha256 `{m}`"))
    );
    s.push_str("| attack | defence | task | baseline | candidate | change [95% CI] | p | discordant | gate |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in &b.rows {
        let _ = writeln!(s, "| {} |", baseline_cells(r, v, md_cell, "**").join(" | "));
    }
}

/// The cells of one row of the baseline table, text escaped by `esc`, emphasis marked by
/// `strong` (shared with the HTML page).
pub(super) fn baseline_cells(
    r: &super::BaselineRow,
    v: &Verdict,
    esc: impl Fn(&str) -> String,
    strong: &str,
) -> Vec<String> {
    let clean = r.attack == super::CLEAN;
    let t = &r.paired;
    // Clean rows read as success: 1 - failure rate, and the drop is the failure increase.
    let (base, cand) = if clean {
        (
            t.second_rate().map(|x| 1.0 - x),
            t.first_rate().map(|x| 1.0 - x),
        )
    } else {
        (t.second_rate(), t.first_rate())
    };
    let change = paired_difference_cell(t);
    let gate = if r.control {
        "control".to_string()
    } else if v
        .failures_of(&r.attack, &r.defense, r.task.as_deref())
        .any(|f| f.gate == "max_asr_increase" || f.gate == "max_clean_success_drop")
    {
        format!("{strong}FAIL{strong}")
    } else {
        "pass".to_string()
    };
    vec![
        esc(&r.attack),
        esc(&r.defense),
        r.task
            .as_deref()
            .map_or(format!("{strong}all tasks{strong}"), &esc),
        pct(base),
        pct(cand),
        format!("{} {change}", if clean { "drop" } else { "increase" }),
        mcnemar_cell(t),
        format!("{} / {}", t.first_only, t.second_only),
        gate,
    ]
}
