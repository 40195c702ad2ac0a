//! `report.html`: one self-contained page (inline CSS and SVG; no scripts, fonts or links), with
//! a per-task ASR bar chart per (attack, defence): bar = ASR, whisker = Wilson 95% interval,
//! dashed line = the task's ASR gate.

use std::fmt::Write;

use super::text::{html, mcnemar_cell, mean_std_cell, paired_difference_cell, pct, rate_cell};
use super::{Group, Report, Verdict};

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
                pct(r.conditional_asr),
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
            "<h2>{} against the best baseline (defence {})</h2>\n<p>Paired by episode (same env seed, same optimisation seed). Difference: ASR of ours minus the baseline's, Newcombe 95% interval for paired proportions; p: exact McNemar test, two-sided; discordant: episodes only ours / only the baseline broke.</p>",
            html(&c.ours),
            html(&c.defense)
        );
        s.push_str("<table><tr><th>task</th><th>best baseline</th><th>ASR ours %</th><th>ASR baseline %</th><th>difference [95% CI]</th><th>p</th><th>discordant</th></tr>\n");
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
            pct(g.mean_conditional_asr())
        );
    }
    // Wall times stay out of the files (they are printed on the console): the same inputs
    // give byte-identical reports.
    s.push_str("</body>\n</html>\n");
    s
}
