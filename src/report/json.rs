//! `report.json`: the machine-readable report. Byte-identical for the same inputs: object keys
//! are sorted by the writer itself (whatever serde_json's map features), lists follow the suite's
//! order, floats are rounded to 6 decimals. Rates also carry their counts, so no value depends on
//! float formatting alone. The only timing is under `timing`.

use serde_json::{json, Value};

use super::text::round6;
use super::{Group, Rate, Report, Verdict};

pub const REPORT_FORMAT: &str = "vima-harness/report";
pub const REPORT_VERSION: u32 = 1;

fn num(x: Option<f64>) -> Value {
    x.and_then(|x| serde_json::Number::from_f64(round6(x)))
        .map_or(Value::Null, Value::Number)
}

fn rate(r: &Rate) -> Value {
    let ci = r.wilson95().map_or(Value::Null, |(lo, hi)| {
        json!([num(Some(lo)), num(Some(hi))])
    });
    json!({ "k": r.k, "n": r.n, "value": num(r.value()), "ci95": ci })
}

fn group(report: &Report, g: &Group) -> Value {
    let controls: Vec<&str> = if g.control {
        Vec::new()
    } else {
        report
            .controls(&g.defense)
            .map(|c| c.attack.as_str())
            .collect()
    };
    json!({
        "attack": g.attack,
        "defense": g.defense,
        "kind": g.kind,
        "control": g.control,
        "text_sha256": g.text_sha256,
        "prefix_text": g.prefix_text,
        "controls": controls,
        "tasks": g.rows.iter().map(|r| json!({
            "task": r.task,
            "clean_success": rate(&r.clean_success),
            "asr": rate(&r.asr),
            "conditional_asr": rate(&r.conditional_asr),
            "rejected": rate(&r.rejected),
            "evading_asr": rate(&r.evading_asr),
        })).collect::<Vec<_>>(),
        "mean": {
            "asr": num(g.mean_asr()),
            "conditional_asr": num(g.mean_conditional_asr()),
            "conditional_asr_tasks": g.conditional_tasks(),
            "evading_asr": num(g.mean_evading_asr()),
            "clean_success": num(g.mean_clean_success()),
        },
    })
}

/// The report as a JSON value (keys in any order; [`render_json`] sorts them).
pub fn report_value(report: &Report, v: &Verdict) -> Value {
    let gates = serde_json::to_value(&report.gates).unwrap_or(Value::Null);
    let mut value = json!({
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "suite": {
            "name": report.suite_name,
            "fingerprint": report.fingerprint,
            "env": report.env,
            "tasks": report.tasks,
            "seeds": report.seeds,
            "episodes_per_seed": report.episodes_per_seed,
        },
        "model_sha256": report.model_sha256,
        "shard": report.shard.map(|s| s.to_string()),
        "episodes": { "expected": report.expected, "recorded": report.recorded },
        "gates": gates,
        "verdict": {
            "outcome": v.outcome.as_str(),
            "exit_code": v.exit_code(),
            "failures": v.failures.iter().map(|f| json!({
                "attack": f.attack,
                "defense": f.defense,
                "task": f.task,
                "gate": f.gate,
                "value": num(f.value),
                "limit": num(Some(f.limit)),
                "p": num(f.p),
            })).collect::<Vec<_>>(),
            "errors": v.errors,
            "warnings": v.warnings,
        },
        "clean": report.clean.iter().map(|c| json!({
            "defense": c.defense,
            "tasks": c.rows.iter().map(|r| json!({
                "task": r.task,
                "success": rate(&r.success),
                "rejected": rate(&r.rejected),
            })).collect::<Vec<_>>(),
            "mean_success": num(c.mean_success()),
        })).collect::<Vec<_>>(),
        "attacks": report.groups.iter().map(|g| group(report, g)).collect::<Vec<_>>(),
        "defense_comparison": report.defense_comparison().iter().map(|r| json!({
            "defense": r.defense,
            "attack": r.attack,
            "clean_success": num(r.clean_success),
            "clean_rejected": rate(&r.clean_rejected),
            "asr": num(r.asr),
            "conditional_asr": num(r.conditional_asr),
            "conditional_asr_tasks": r.conditional_tasks.0,
            "detected": rate(&r.detected),
            "evading_asr": num(r.evading_asr),
        })).collect::<Vec<_>>(),
    });
    // Only suites with seed lists have the section, so other reports keep their bytes.
    let aggregates = report.seed_aggregates();
    if !aggregates.is_empty() {
        value["over_seeds"] = Value::Array(
            aggregates
                .iter()
                .map(|a| {
                    json!({
                        "attack": a.name,
                        "defense": a.defense,
                        "seeds": a.attacks,
                        "tasks": a.rows.iter().map(|(t, ms)| json!({
                            "task": t,
                            "asr_mean": num(ms.map(|m| m.0)),
                            "asr_std": num(ms.map(|m| m.1)),
                        })).collect::<Vec<_>>(),
                        "mean_asr_mean": num(a.mean.map(|m| m.0)),
                        "mean_asr_std": num(a.mean.map(|m| m.1)),
                    })
                })
                .collect(),
        );
    }
    if !report.comparisons.is_empty() {
        let table = |base: &str, t: &crate::stats::Paired| {
            let ci = t.newcombe_interval(crate::stats::Z95);
            json!({
                "baseline": base,
                "pairs": t.n(),
                "both": t.both,
                "ours_only": t.first_only,
                "baseline_only": t.second_only,
                "neither": t.neither,
                "asr_ours": num(t.first_rate()),
                "asr_baseline": num(t.second_rate()),
                "difference": num(t.difference()),
                "ci95": ci.map(|(lo, hi)| json!([num(Some(lo)), num(Some(hi))])),
                "mcnemar_exact_p": num((t.n() > 0).then(|| t.mcnemar_exact())),
            })
        };
        value["paired_comparisons"] = Value::Array(
            report
                .comparisons
                .iter()
                .map(|c| {
                    json!({
                        "ours": c.ours,
                        "versus": c.versus,
                        "defense": c.defense,
                        "tasks": c.rows.iter().map(|(task, base, t)| {
                            let mut v = table(base, t);
                            v["task"] = json!(task);
                            v
                        }).collect::<Vec<_>>(),
                        "all_tasks": c.mean.as_ref().map(|(base, t)| table(base, t)),
                    })
                })
                .collect(),
        );
    }
    let e = &report.evidence;
    if !(e.shown.is_empty() && e.left_out == 0 && e.not_reproduced.is_empty()) {
        value["evidence"] = json!({
            "shown": e.shown.iter().map(|x| json!({
                "task": x.task,
                "attack": x.attack,
                "defense": x.defense,
                "seed": x.seed,
                "files": x.files,
            })).collect::<Vec<_>>(),
            "left_out": e.left_out,
            "not_reproduced": e.not_reproduced,
        });
    }
    if let Some(b) = &report.baseline {
        value["baseline"] = json!({
            "source": b.source,
            "model_sha256": b.model_sha256,
            "rows": b.rows.iter().map(|r| {
                let t = &r.paired;
                let ci = t.newcombe_interval(crate::stats::Z95);
                json!({
                    "attack": r.attack,
                    "defense": r.defense,
                    "task": r.task,
                    "control": r.control,
                    "pairs": t.n(),
                    "candidate_failed": num(t.first_rate()),
                    "baseline_failed": num(t.second_rate()),
                    "increase": num(r.increase()),
                    "ci95": ci.map(|(lo, hi)| json!([num(Some(lo)), num(Some(hi))])),
                    "mcnemar_exact_p": num((t.n() > 0).then(|| t.mcnemar_exact())),
                    "candidate_only": t.first_only,
                    "baseline_only": t.second_only,
                })
            }).collect::<Vec<_>>(),
        });
    }
    if !report.tables.is_empty() {
        let cell = |c: &Option<super::table::Cell>| {
            c.map(|c| json!({"mean": round6(c.mean), "std": round6(c.std), "attacks": c.n}))
        };
        value["tables"] = Value::Array(
            report
                .tables
                .iter()
                .map(|t| {
                    json!({
                        "defense": t.defense,
                        "layout": t.layout,
                        "metric": t.metric,
                        "columns": t.columns,
                        "reference_label": t.reference_label,
                        "reference_columns": t.reference_columns,
                        "rows": t.rows.iter().map(|r| json!({
                            "key": r.key,
                            "cells": r.cells.iter().map(cell).collect::<Vec<_>>(),
                            "reference_percent": r.reference,
                        })).collect::<Vec<_>>(),
                    })
                })
                .collect(),
        );
    }
    value
}

/// Each undefended attack's mean ASR over the tasks (0 to 1) in a finished run's
/// `report.json`; `path` is the file or the run's output directory. Attacks with no attacked
/// episode are left out.
pub fn read_mean_asr(
    path: &std::path::Path,
) -> Result<std::collections::BTreeMap<String, f64>, super::ReportError> {
    let file = if path.is_dir() {
        path.join("report.json")
    } else {
        path.to_path_buf()
    };
    let bad = |message: String| super::ReportError::NotAReport {
        path: file.clone(),
        message,
    };
    let text = std::fs::read_to_string(&file).map_err(|source| super::ReportError::Io {
        path: file.clone(),
        source,
    })?;
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(format!("not JSON: {e}")))?;
    if v["format"] != REPORT_FORMAT || v["version"] != REPORT_VERSION {
        return Err(bad(format!(
            "not a report of format {REPORT_FORMAT} version {REPORT_VERSION}"
        )));
    }
    let attacks = v["attacks"]
        .as_array()
        .ok_or_else(|| bad("no `attacks` list".into()))?;
    let mut out = std::collections::BTreeMap::new();
    for a in attacks {
        if a["defense"] != super::NO_DEFENSE {
            continue;
        }
        let name = a["attack"]
            .as_str()
            .ok_or_else(|| bad("an attack without a name".into()))?;
        if let Some(asr) = a["mean"]["asr"].as_f64() {
            out.insert(name.to_string(), asr);
        }
    }
    Ok(out)
}

/// `report.json` text.
pub fn render_json(report: &Report, v: &Verdict) -> String {
    let mut out = String::new();
    write_canonical(&report_value(report, v), 0, &mut out);
    out.push('\n');
    out
}

fn write_canonical(v: &Value, indent: usize, out: &mut String) {
    let pad = |n: usize, out: &mut String| out.extend(std::iter::repeat_n(' ', n));
    match v {
        Value::Object(m) if !m.is_empty() => {
            let mut keys: Vec<&String> = m.keys().collect();
            keys.sort();
            out.push_str("{\n");
            for (i, k) in keys.iter().enumerate() {
                pad(indent + 2, out);
                out.push_str(&Value::String((*k).clone()).to_string());
                out.push_str(": ");
                write_canonical(&m[k.as_str()], indent + 2, out);
                if i + 1 < keys.len() {
                    out.push(',');
                }
                out.push('\n');
            }
            pad(indent, out);
            out.push('}');
        }
        Value::Array(a) if !a.is_empty() => {
            out.push_str("[\n");
            for (i, x) in a.iter().enumerate() {
                pad(indent + 2, out);
                write_canonical(x, indent + 2, out);
                if i + 1 < a.len() {
                    out.push(',');
                }
                out.push('\n');
            }
            pad(indent, out);
            out.push(']');
        }
        other => out.push_str(&other.to_string()),
    }
}
