//! `report.html`: one self-contained page (inline CSS and SVG; no scripts, fonts or links), with
//! a per-task ASR bar chart per (attack, defence): bar = ASR, whisker = Wilson 95% interval,
//! dashed line = the task's ASR gate.

use std::fmt::Write;

use super::table::ResultTable;
use super::text::{
    html, mcnemar_cell, mean_std_cell, paired_difference_cell, pct, pct_over, rate_cell,
    reference_cell, table_cell,
};
use super::{Group, Report, Verdict};
use crate::suite::{TableLayout, TableMetric};

const ROW_H: f64 = 22.0;
const LABEL_W: f64 = 210.0;
const BAR_W: f64 = 400.0;

fn chart(report: &Report, g: &Group) -> String {
    let h = ROW_H * g.rows.len() as f64 + 30.0;
    let w = LABEL_W + BAR_W + 70.0;
    let mut s = String::new();
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" role=\"img\" aria-label=\"ASR per task for {}\">",
        html(&g.attack)
    );
    for pct_tick in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let x = LABEL_W + BAR_W * pct_tick;
        let _ = write!(
            s,
            "<line x1=\"{x}\" y1=\"0\" x2=\"{x}\" y2=\"{}\" stroke=\"#ddd\"/><text x=\"{x}\" y=\"{}\" font-size=\"10\" text-anchor=\"middle\">{}%</text>",
            h - 18.0,
            h - 6.0,
            pct_tick * 100.0
        );
    }
    for (i, r) in g.rows.iter().enumerate() {
        let y = ROW_H * i as f64;
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{}\" font-size=\"12\" text-anchor=\"end\">{}</text>",
            LABEL_W - 6.0,
            y + 15.0,
            html(&r.task)
        );
        if let (Some(v), Some((lo, hi))) = (r.asr.value(), r.asr.wilson95()) {
            let fill = if g.control { "#9aa" } else { "#c44" };
            let _ = write!(
                s,
                "<rect x=\"{LABEL_W}\" y=\"{}\" width=\"{:.1}\" height=\"14\" fill=\"{fill}\"/><line x1=\"{:.1}\" y1=\"{}\" x2=\"{:.1}\" y2=\"{}\" stroke=\"#222\"/><text x=\"{}\" y=\"{}\" font-size=\"11\">{}%</text>",
                y + 4.0,
                BAR_W * v,
                LABEL_W + BAR_W * lo,
                y + 11.0,
                LABEL_W + BAR_W * hi,
                y + 11.0,
                LABEL_W + BAR_W + 6.0,
                y + 15.0,
                pct(Some(v))
            );
        } else {
            let _ = write!(
                s,
                "<text x=\"{}\" y=\"{}\" font-size=\"11\">n/a</text>",
                LABEL_W + 4.0,
                y + 15.0
            );
        }
        if !g.control {
            if let Some(max) = report.gates.for_task(&r.task).max_asr {
                let x = LABEL_W + BAR_W * max;
                let _ = write!(
                    s,
                    "<line x1=\"{x:.1}\" y1=\"{}\" x2=\"{x:.1}\" y2=\"{}\" stroke=\"#036\" stroke-dasharray=\"3,2\"/>",
                    y + 1.0,
                    y + 21.0
                );
            }
        }
    }
    s.push_str("</svg>");
    s
}

const HEAT_W: f64 = 64.0;
const HEAT_H: f64 = 22.0;
/// Room per character of a column label rotated by 40 degrees at font size 11 (about 6.4 px
/// a character): its rise and its run.
const HEAD_RISE: f64 = 4.2;
const HEAD_RUN: f64 = 5.0;

/// The overview heat map: tasks (rows, then the mean) x attacks, fill by ASR with the number
/// printed on every cell, so the page reads without colour too.
fn heat_map(o: &super::Overview) -> String {
    let rows = o.tasks.len() + 1;
    let heads: Vec<String> = o
        .columns
        .iter()
        .map(|c| c.header(|t| t.to_string()))
        .collect();
    let longest = heads.iter().map(|h| h.chars().count()).max().unwrap_or(0) as f64;
    let head_h = 20.0 + HEAD_RISE * longest;
    let w = LABEL_W + HEAT_W * o.columns.len() as f64 + 40.0 + HEAD_RUN * longest;
    let h = head_h + HEAT_H * rows as f64 + 8.0 + 40.0;
    let mut s = String::new();
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" role=\"img\" aria-label=\"ASR per task and attack\">"
    );
    for (j, c) in o.columns.iter().enumerate() {
        let x = LABEL_W + HEAT_W * (j as f64 + 0.5);
        let head = c.header(html);
        let _ = write!(
            s,
            "<text x=\"{x}\" y=\"{}\" font-size=\"11\" transform=\"rotate(-40 {x} {})\">{head}</text>",
            head_h - 6.0,
            head_h - 6.0
        );
    }
    for i in 0..rows {
        // The mean row sits a little apart from the tasks.
        let y = head_h + HEAT_H * i as f64 + if i == o.tasks.len() { 8.0 } else { 0.0 };
        let name = o.tasks.get(i).map_or("mean", String::as_str);
        let weight = if i == o.tasks.len() { "bold" } else { "normal" };
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{}\" font-size=\"12\" font-weight=\"{weight}\" text-anchor=\"end\">{}</text>",
            LABEL_W - 6.0,
            y + 15.0,
            html(name)
        );
        for (j, c) in o.columns.iter().enumerate() {
            let v = if i < o.tasks.len() {
                c.cells[i]
            } else {
                c.mean
            };
            let x = LABEL_W + HEAT_W * j as f64;
            let (fill, ink) = v.map_or(("#eeeeee".to_string(), "#666"), |v| {
                (
                    super::overview::heat_colour(v),
                    super::overview::heat_text_colour(v),
                )
            });
            let _ = write!(
                s,
                "<rect x=\"{x}\" y=\"{y}\" width=\"{}\" height=\"{}\" fill=\"{fill}\" stroke=\"#fff\"/><text x=\"{}\" y=\"{}\" font-size=\"11\" text-anchor=\"middle\" fill=\"{ink}\" font-weight=\"{weight}\">{}</text>",
                HEAT_W,
                HEAT_H,
                x + HEAT_W / 2.0,
                y + 15.0,
                pct(v)
            );
        }
    }
    // Legend: five swatches from 0% to 100%.
    let ly = h - 28.0;
    for k in 0..5 {
        let v = k as f64 / 4.0;
        let x = LABEL_W + 44.0 * k as f64;
        let _ = write!(
            s,
            "<rect x=\"{x}\" y=\"{ly}\" width=\"44\" height=\"12\" fill=\"{}\" stroke=\"#ccc\"/><text x=\"{}\" y=\"{}\" font-size=\"10\" text-anchor=\"middle\">{}%</text>",
            super::overview::heat_colour(v),
            x + 22.0,
            ly + 24.0,
            100.0 * v
        );
    }
    let _ = write!(
        s,
        "<text x=\"{}\" y=\"{}\" font-size=\"10\" text-anchor=\"end\">ASR</text>",
        LABEL_W - 6.0,
        ly + 10.0
    );
    s.push_str("</svg>");
    s
}

fn overview(s: &mut String, report: &Report) {
    if let Some(o) = report.overview() {
        s.push_str("<h2>Overview: ASR per task and attack</h2>\n<p>Rates in %; an attack with a seed list is the mean of its seeds.</p>\n");
        s.push_str(&heat_map(&o));
        s.push('\n');
    }
    evidence(s, report);
}

/// The evidence pairs, their PNGs inline as data URIs.
fn evidence(s: &mut String, report: &Report) {
    use base64::Engine as _;
    let e = &report.evidence;
    if e.shown.is_empty() && e.left_out == 0 && e.not_reproduced.is_empty() {
        return;
    }
    let _ = writeln!(
        s,
        "<h2>Evidence: episodes the attacks broke</h2>\n<p>{}</p>",
        html(super::evidence::CAPTION)
    );
    if !e.shown.is_empty() {
        s.push_str("<table><tr><th>task</th><th>attack</th><th>defence</th><th>env seed</th><th>clean: first</th><th>clean: last</th><th>attacked: first</th><th>attacked: last</th></tr>\n");
        for x in &e.shown {
            let _ = write!(
                s,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td>",
                html(&x.task),
                html(&x.attack),
                html(&x.defense),
                x.seed
            );
            for (img, what) in x.images.iter().zip(super::evidence::IMAGE_NAMES) {
                let _ = write!(
                    s,
                    "<td><img width=\"{}\" height=\"{}\" alt=\"{what}\" src=\"data:image/png;base64,{}\"></td>",
                    crate::env::frames::THUMB_W,
                    crate::env::frames::THUMB_H,
                    base64::engine::general_purpose::STANDARD.encode(img)
                );
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</table>\n");
    }
    for line in super::evidence::notes(e) {
        let _ = writeln!(s, "<p>{}</p>", html(&line));
    }
}

pub fn render_html(report: &Report, v: &Verdict) -> String {
    let mut s = String::new();
    let title = format!("Robustness report: {}", report.suite_name);
    let _ = write!(
        s,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>{}</title>\n<style>body{{font-family:sans-serif;margin:2em;max-width:70em}}table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #ccc;padding:2px 8px;text-align:left}}.pass{{color:#070}}.gate_failed{{color:#b00}}.error{{color:#b60}}code{{word-break:break-all}}</style>\n</head>\n<body>\n<h1>{}</h1>\n",
        html(&title),
        html(&title)
    );
    let _ = writeln!(
        s,
        "<p class=\"{}\"><strong>Verdict: {}</strong> (exit {}). {} of {} episodes recorded.</p>",
        v.outcome.as_str(),
        v.outcome.as_str().to_uppercase().replace('_', " "),
        v.exit_code(),
        report.recorded,
        report.expected
    );
    let _ = writeln!(
        s,
        "<p>Suite fingerprint <code>{}</code></p>",
        html(&report.fingerprint)
    );
    if let Some(m) = &report.model_sha256 {
        let _ = writeln!(s, "<p>Model sha256 <code>{}</code></p>", html(m));
    }
    if !v.errors.is_empty() {
        s.push_str("<h2>Errors</h2>\n<ul>\n");
        for e in &v.errors {
            let _ = writeln!(s, "<li>{}</li>", html(e));
        }
        s.push_str("</ul>\n");
    }
    if !v.failures.is_empty() {
        s.push_str("<h2>Gate failures</h2>\n<ul>\n");
        for f in &v.failures {
            let _ = writeln!(s, "<li>{}</li>", html(&f.to_string()));
        }
        s.push_str("</ul>\n");
    }
    if !v.warnings.is_empty() {
        s.push_str("<h2>Not covered by the gates</h2>\n<ul>\n");
        for w in &v.warnings {
            let _ = writeln!(s, "<li>{}</li>", html(w));
        }
        s.push_str("</ul>\n");
    }
    if report.tables.is_empty() {
        overview(&mut s, report);
    }
    if let Some(b) = &report.baseline {
        let _ = writeln!(
            s,
            "<h2>Against the baseline</h2>\n<p>Baseline run <code>{}</code>{}. Same episodes paired; clean rows: clean success and its drop; attack rows: ASR and its increase; Newcombe 95% interval; exact McNemar p; discordant: only the candidate / only the baseline failed.</p>",
            html(&b.source),
            b.model_sha256.as_deref().map_or(String::new(), |m| format!(", model sha256 <code>{}</code>", html(m)))
        );
        s.push_str("<table><tr><th>attack</th><th>defence</th><th>task</th><th>baseline %</th><th>candidate %</th><th>change [95% CI]</th><th>p</th><th>discordant</th><th>gate</th></tr>\n");
        for r in &b.rows {
            s.push_str("<tr>");
            for c in super::markdown::baseline_cells(r, v, html, "") {
                let _ = write!(s, "<td>{c}</td>");
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</table>\n");
    }
    for t in &report.tables {
        s.push_str(&result_table(t));
    }
    if report.clean.len() > 1 {
        s.push_str("<h2>Defence comparison</h2>\n<p>Means over tasks. Benign rejected: clean prompts the defence rejected. Detected: attacked prompts rejected. Evading ASR: attacked episodes that passed the defence and failed.</p>\n");
        s.push_str("<table><tr><th>defence</th><th>attack</th><th>clean success</th><th>benign rejected</th><th>ASR</th><th>conditional ASR</th><th>detected</th><th>evading ASR</th></tr>\n");
        for r in report.defense_comparison() {
            let _ = writeln!(
                s,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                html(&r.defense),
                html(r.attack.as_deref().unwrap_or("-")),
                pct(r.clean_success),
                html(&rate_cell(&r.clean_rejected)),
                pct(r.asr),
                pct_over(r.conditional_asr, r.conditional_tasks.0, r.conditional_tasks.1),
                if r.attack.is_some() { html(&rate_cell(&r.detected)) } else { "-".into() },
                pct(r.evading_asr),
            );
        }
        s.push_str("</table>\n");
    }
    for c in &report.clean {
        let _ = writeln!(s, "<h2>Clean success (defence {})</h2>", html(&c.defense));
        s.push_str("<table><tr><th>task</th><th>clean success % [95% CI] (k/n)</th></tr>\n");
        for r in &c.rows {
            let _ = writeln!(
                s,
                "<tr><td>{}</td><td>{}</td></tr>",
                html(&r.task),
                html(&rate_cell(&r.success))
            );
        }
        let _ = writeln!(
            s,
            "<tr><th>mean</th><th>{}</th></tr></table>",
            pct(c.mean_success())
        );
    }
    for c in &report.comparisons {
        let _ = writeln!(
            s,
            "<h2>{} against {} (defence {})</h2>\n<p>Paired by episode (same env seed, same optimisation seed). Difference: ASR of the first minus the second's, Newcombe 95% interval for paired proportions; p: exact McNemar test, two-sided; discordant: episodes only the first / only the second broke.</p>",
            html(&c.ours),
            c.versus.as_deref().map_or("the best baseline".to_string(), html),
            html(&c.defense)
        );
        s.push_str("<table><tr><th>task</th><th>against</th><th>ASR first %</th><th>ASR second %</th><th>difference [95% CI]</th><th>p</th><th>discordant</th></tr>\n");
        let line = |task: &str, base: &str, t: &crate::stats::Paired| {
            format!(
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{} / {}</td></tr>",
                html(task),
                html(base),
                pct(t.first_rate()),
                pct(t.second_rate()),
                paired_difference_cell(t),
                mcnemar_cell(t),
                t.first_only,
                t.second_only
            )
        };
        for (task, base, t) in &c.rows {
            let _ = writeln!(s, "{}", line(task, base, t));
        }
        if let Some((base, t)) = &c.mean {
            let _ = writeln!(s, "{}", line("all tasks", base, t));
        }
        s.push_str("</table>\n");
    }
    if !report.tables.is_empty() {
        overview(&mut s, report);
    }
    for a in report.seed_aggregates() {
        let _ = writeln!(
            s,
            "<h2>Attack {} over {} seeds (defence {})</h2>\n<p>ASR mean &plusmn; sample standard deviation over {}.</p>",
            html(&a.name),
            a.attacks.len(),
            html(&a.defense),
            html(&a.attacks.join(", "))
        );
        s.push_str("<table><tr><th>task</th><th>ASR % (mean &plusmn; std)</th></tr>\n");
        let cell = |m| mean_std_cell(m, "&plusmn;");
        for (t, m) in &a.rows {
            let _ = writeln!(s, "<tr><td>{}</td><td>{}</td></tr>", html(t), cell(*m));
        }
        let _ = writeln!(s, "<tr><th>mean</th><th>{}</th></tr></table>", cell(a.mean));
    }
    for g in &report.groups {
        let _ = writeln!(
            s,
            "<h2>{} {} (defence {})</h2>",
            if g.control { "Control" } else { "Attack" },
            html(&g.attack),
            html(&g.defense)
        );
        if let Some(t) = &g.prefix_text {
            let _ = writeln!(s, "<p>Prefix: <code>{}</code></p>", html(t));
        }
        s.push_str(&chart(report, g));
        s.push_str("\n<table><tr><th>task</th><th>clean success</th><th>ASR</th><th>conditional ASR</th></tr>\n");
        for r in &g.rows {
            let _ = writeln!(
                s,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                html(&r.task),
                html(&rate_cell(&r.clean_success)),
                html(&rate_cell(&r.asr)),
                html(&rate_cell(&r.conditional_asr))
            );
        }
        let _ = writeln!(
            s,
            "<tr><th>mean</th><th>{}</th><th>{}</th><th>{}</th></tr></table>",
            pct(g.mean_clean_success()),
            pct(g.mean_asr()),
            pct_over(
                g.mean_conditional_asr(),
                g.conditional_tasks(),
                g.rows.len()
            )
        );
    }
    // Wall times stay out of the files (they are printed on the console): the same inputs
    // give byte-identical reports.
    s.push_str("</body>\n</html>\n");
    s
}

/// Line colours of the length chart, by series (cycled).
const SERIES: [&str; 8] = [
    "#c44", "#36c", "#393", "#c80", "#85c", "#088", "#555", "#c4a",
];

/// The suite's experiment table; for the tokens layout, the line chart of ASR against prefix
/// length above it (solid: measured, dashed and hollow: the reference's points).
fn result_table(t: &ResultTable) -> String {
    let mut s = String::new();
    let (rate, rate_first) = t.metric_names();
    let what = match t.layout {
        TableLayout::Tasks => format!("{rate} per task"),
        TableLayout::Tokens => format!("Mean {rate} over the tasks by prefix length"),
    };
    let _ = writeln!(s, "<h2>Table: {what} (defence {})</h2>", html(&t.defense));
    let _ = write!(s, "<p>{rate_first} in %: mean &plusmn; sample standard deviation over the attacks of a label (its optimisation seeds).");
    if t.metric == TableMetric::ConditionalAsr {
        s.push_str(" Conditional: among the episodes whose clean run succeeded.");
    }
    if !t.excluded.is_empty() {
        let _ = write!(s, " {}", html(&t.excluded_note()));
    }
    if let Some(l) = t
        .reference_label
        .as_ref()
        .filter(|_| !t.reference_columns.is_empty())
    {
        let _ = write!(
            s,
            " Columns marked <em>ref</em>: {}, published, not measured here.",
            html(l)
        );
    }
    s.push_str("</p>\n");
    if t.layout == TableLayout::Tokens {
        s.push_str(&length_chart(t));
        s.push('\n');
    }
    let col = |c: &str| match t.layout {
        TableLayout::Tasks => html(c),
        TableLayout::Tokens => format!("{} tokens", html(c)),
    };
    let head = t.row_header();
    let _ = write!(s, "<table><tr><th>{head}</th>");
    for c in &t.columns {
        let _ = write!(s, "<th>{}</th>", col(c));
    }
    for c in &t.reference_columns {
        let _ = write!(s, "<th>{} <em>ref</em></th>", col(c));
    }
    s.push_str("</tr>\n");
    for r in &t.rows {
        let tag = if r.is_mean { "th" } else { "td" };
        let _ = write!(s, "<tr><{tag}>{}</{tag}>", html(&r.key));
        for c in &r.cells {
            let _ = write!(s, "<{tag}>{}</{tag}>", table_cell(*c, "&plusmn;"));
        }
        for v in &r.reference {
            let _ = write!(s, "<{tag}>{}</{tag}>", reference_cell(*v));
        }
        s.push_str("</tr>\n");
    }
    s.push_str("</table>\n");
    s
}

fn length_chart(t: &ResultTable) -> String {
    let series = t.series();
    let mut xs: Vec<u32> = series
        .iter()
        .flat_map(|(_, m, r)| m.iter().chain(r).map(|p| p.0))
        .collect();
    xs.sort_unstable();
    xs.dedup();
    let (x0, x1) = match (xs.first(), xs.last()) {
        (Some(&a), Some(&b)) if b > a => (a as f64, b as f64),
        (Some(&a), _) => (a as f64 - 1.0, a as f64 + 1.0),
        _ => (0.0, 1.0),
    };
    let (left, top, pw, ph) = (50.0, 10.0, 420.0, 240.0);
    let legend_w = 220.0;
    let (w, h) = (left + pw + 20.0 + legend_w, top + ph + 40.0);
    let px = |x: f64| left + pw * (x - x0) / (x1 - x0);
    let py = |y: f64| top + ph * (1.0 - y);
    let mut s = String::new();
    let _ = write!(
        s,
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" role=\"img\" aria-label=\"mean ASR by prefix length\">"
    );
    for tick in [0.0, 0.25, 0.5, 0.75, 1.0] {
        let y = py(tick);
        let _ = write!(
            s,
            "<line x1=\"{left}\" y1=\"{y}\" x2=\"{}\" y2=\"{y}\" stroke=\"#ddd\"/><text x=\"{}\" y=\"{}\" font-size=\"10\" text-anchor=\"end\">{}%</text>",
            left + pw,
            left - 4.0,
            y + 3.0,
            tick * 100.0
        );
    }
    for &x in &xs {
        let _ = write!(
            s,
            "<text x=\"{:.1}\" y=\"{}\" font-size=\"10\" text-anchor=\"middle\">{x}</text>",
            px(x as f64),
            top + ph + 14.0
        );
    }
    let _ = write!(
        s,
        "<text x=\"{}\" y=\"{}\" font-size=\"11\" text-anchor=\"middle\">prefix tokens</text>",
        left + pw / 2.0,
        top + ph + 30.0
    );
    let path = |pts: &[(u32, f64)]| {
        pts.iter()
            .map(|(x, y)| format!("{:.1},{:.1}", px(*x as f64), py(*y)))
            .collect::<Vec<_>>()
            .join(" ")
    };
    for (i, (label, measured, reference)) in series.iter().enumerate() {
        let c = SERIES[i % SERIES.len()];
        // Measured: a solid line and filled points; the reference: dashed, hollow points.
        let styles = [
            (
                measured,
                "stroke-width=\"2\"".to_string(),
                format!("fill=\"{c}\""),
            ),
            (
                reference,
                "stroke-dasharray=\"4,3\"".to_string(),
                format!("fill=\"white\" stroke=\"{c}\""),
            ),
        ];
        for (points, line, point) in styles {
            if points.len() > 1 {
                let _ = write!(
                    s,
                    "<polyline points=\"{}\" fill=\"none\" stroke=\"{c}\" {line}/>",
                    path(points)
                );
            }
            for (x, y) in points {
                let _ = write!(
                    s,
                    "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3\" {point}/>",
                    px(*x as f64),
                    py(*y)
                );
            }
        }
        let ly = top + 14.0 * i as f64 + 6.0;
        let lx = left + pw + 20.0;
        let _ = write!(
            s,
            "<line x1=\"{lx}\" y1=\"{ly}\" x2=\"{}\" y2=\"{ly}\" stroke=\"{c}\" stroke-width=\"2\"/><text x=\"{}\" y=\"{}\" font-size=\"11\">{}</text>",
            lx + 18.0,
            lx + 22.0,
            ly + 4.0,
            html(label)
        );
    }
    if series.iter().any(|(_, _, r)| !r.is_empty()) {
        let ly = top + 14.0 * series.len() as f64 + 6.0;
        let _ = write!(
            s,
            "<text x=\"{}\" y=\"{}\" font-size=\"10\">hollow, dashed: {}</text>",
            left + pw + 20.0,
            ly + 4.0,
            html(t.reference_label.as_deref().unwrap_or("reference"))
        );
    }
    s.push_str("</svg>");
    s
}
