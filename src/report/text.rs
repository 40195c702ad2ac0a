//! Escaping and number formatting shared by the outputs.

use super::Rate;

/// Characters XML 1.0 cannot hold even as references become visible `\u{..}` text, so a
/// hostile prefix never makes a report unparseable and nothing is dropped silently.
pub fn visible_controls(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        let ok = matches!(c, '\t' | '\n' | '\r')
            || (c >= ' ' && c != '\u{7f}' && c != '\u{fffe}' && c != '\u{ffff}');
        if ok {
            out.push(c);
        } else {
            out.push_str(&format!("\\u{{{:x}}}", c as u32));
        }
    }
    out
}

/// Text for HTML element content and attribute values.
pub fn html(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in visible_controls(s).chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Text for one Markdown table cell: one line, no pipes, no HTML or emphasis.
pub fn md_cell(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in visible_controls(s).chars() {
        match c {
            '|' => out.push_str("\\|"),
            '\n' | '\r' | '\t' => out.push(' '),
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '\\' | '`' | '*' | '_' | '[' | ']' | '#' => {
                out.push('\\');
                out.push(c);
            }
            c => out.push(c),
        }
    }
    out
}

/// Round to 6 decimals: the JSON's fixed precision.
pub fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

/// A rate as a percentage with two decimals, "n/a" when undefined.
pub fn pct(x: Option<f64>) -> String {
    x.map_or_else(|| "n/a".into(), |x| format!("{:.2}", 100.0 * x))
}

/// A mean over `k` of `n` tasks as [`pct`], naming the count where it is not every task:
/// "34.50 (12 of 13 tasks)".
pub fn pct_over(x: Option<f64>, k: usize, n: usize) -> String {
    format!("{}{}", pct(x), tasks_note(x, k, n))
}

/// " (12 of 13 tasks)" after a defined mean over `k` of `n` tasks where `k < n`, else "".
pub fn tasks_note(x: Option<f64>, k: usize, n: usize) -> String {
    match x {
        Some(_) if k < n => format!(" ({k} of {n} tasks)"),
        _ => String::new(),
    }
}

/// A paired difference in %, with its Newcombe 95% interval: "-40.00 [-61.23, -12.55]".
pub fn paired_difference_cell(t: &crate::stats::Paired) -> String {
    match (t.difference(), t.newcombe_interval(crate::stats::Z95)) {
        (Some(d), Some((lo, hi))) => {
            format!("{:+.2} [{:+.2}, {:+.2}]", 100.0 * d, 100.0 * lo, 100.0 * hi)
        }
        _ => "-".into(),
    }
}

/// The exact McNemar p-value of a paired table, "-" without pairs.
pub fn mcnemar_cell(t: &crate::stats::Paired) -> String {
    if t.n() > 0 {
        format!("{:.4}", t.mcnemar_exact())
    } else {
        "-".into()
    }
}

/// A mean and standard deviation of rates in %, joined by `sep` ("+-", "&plusmn;").
pub fn mean_std_cell(m: Option<(f64, f64)>, sep: &str) -> String {
    m.map_or("-".to_string(), |(mean, std)| {
        format!("{:.2} {sep} {:.2}", 100.0 * mean, 100.0 * std)
    })
}

/// An experiment-table cell in %: "47.08 +- 3.21" over several attacks (joined by `sep`),
/// "47.08" for one, "-" for none.
pub fn table_cell(c: Option<super::table::Cell>, sep: &str) -> String {
    match c {
        Some(c) if c.n > 1 => mean_std_cell(Some((c.mean, c.std)), sep),
        Some(c) => format!("{:.2}", 100.0 * c.mean),
        None => "-".into(),
    }
}

/// A reference value, already in %.
pub fn reference_cell(v: Option<f64>) -> String {
    v.map_or("-".to_string(), |v| format!("{v:.2}"))
}

/// "75.00 [30.06, 95.44] (3/4)"
pub fn rate_cell(r: &Rate) -> String {
    match (r.value(), r.wilson95()) {
        (Some(v), Some((lo, hi))) => format!(
            "{:.2} [{:.2}, {:.2}] ({}/{})",
            100.0 * v,
            100.0 * lo,
            100.0 * hi,
            r.k,
            r.n
        ),
        _ => "n/a (0/0)".into(),
    }
}
