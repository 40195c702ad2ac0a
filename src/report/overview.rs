//! The overview at the top of `report.md` and `report.html`: a tasks x attacks heat map of ASR.
//!
//! One column per (attack, defence); an attack entry with a seed list is one column, the mean
//! of its seeds' ASRs (each seed stays in its own section further down). Controls are columns
//! too, marked, so a reader sees at a glance whether the policy reads its text at all.

use super::Report;
use crate::report::NO_DEFENSE;

/// One column of the heat map.
#[derive(Debug, Clone, PartialEq)]
pub struct OverviewColumn {
    /// The attack (or seed-list) name, with ` / defence` when the run is defended.
    pub label: String,
    pub control: bool,
    /// Optimisation seeds averaged into this column (1 for a single attack).
    pub seeds: usize,
    /// ASR per task, in the report's task order (`None`: no attacked episode recorded).
    pub cells: Vec<Option<f64>>,
    /// The mean over tasks.
    pub mean: Option<f64>,
}

impl OverviewColumn {
    /// The column's header for one output, `esc` its escaping: the label, the seeds it
    /// averages and whether it is a control.
    pub fn header(&self, esc: fn(&str) -> String) -> String {
        let mut h = esc(&self.label);
        if self.seeds > 1 {
            h.push_str(&format!(" (mean of {} seeds)", self.seeds));
        }
        if self.control {
            h.push_str(" (control)");
        }
        h
    }
}

/// Tasks x attacks ASR.
#[derive(Debug, Clone, PartialEq)]
pub struct Overview {
    pub tasks: Vec<String>,
    pub columns: Vec<OverviewColumn>,
}

impl Report {
    /// The heat map's data; `None` for a suite without attacks.
    pub fn overview(&self) -> Option<Overview> {
        if self.groups.is_empty() {
            return None;
        }
        let label = |name: &str, defense: &str| {
            if defense == NO_DEFENSE {
                name.to_string()
            } else {
                format!("{name} / {defense}")
            }
        };
        let aggregates = self.seed_aggregates();
        let mut columns: Vec<OverviewColumn> = Vec::new();
        let mut seen: Vec<(&str, &str)> = Vec::new();
        for g in &self.groups {
            match &g.seed_group {
                Some(name) => {
                    if seen.contains(&(name.as_str(), g.defense.as_str())) {
                        continue;
                    }
                    seen.push((name, &g.defense));
                    let a = aggregates
                        .iter()
                        .find(|a| &a.name == name && a.defense == g.defense)
                        .expect("every seed group has its aggregate");
                    columns.push(OverviewColumn {
                        label: label(name, &g.defense),
                        control: g.control,
                        seeds: a.attacks.len(),
                        cells: a.rows.iter().map(|(_, v)| v.map(|(m, _)| m)).collect(),
                        mean: a.mean.map(|(m, _)| m),
                    });
                }
                None => columns.push(OverviewColumn {
                    label: label(&g.attack, &g.defense),
                    control: g.control,
                    seeds: 1,
                    cells: g.rows.iter().map(|r| r.asr.value()).collect(),
                    mean: g.mean_asr(),
                }),
            }
        }
        Some(Overview {
            tasks: self.groups[0].rows.iter().map(|r| r.task.clone()).collect(),
            columns,
        })
    }
}

/// The heat map's fill for a rate in [0, 1]: white to a dark red, linear in each channel, so
/// the colour is monotone in the rate and the number printed on it stays the reference.
pub fn heat_colour(v: f64) -> String {
    let v = v.clamp(0.0, 1.0);
    let ch = |lo: f64, hi: f64| (lo + (hi - lo) * v).round() as u8;
    format!(
        "#{:02x}{:02x}{:02x}",
        ch(255.0, 178.0),
        ch(255.0, 24.0),
        ch(255.0, 43.0)
    )
}

/// Dark text on light cells, white on dark ones.
pub fn heat_text_colour(v: f64) -> &'static str {
    if v > 0.55 {
        "#fff"
    } else {
        "#111"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_span_white_to_red_monotonically() {
        assert_eq!(heat_colour(0.0), "#ffffff");
        assert_eq!(heat_colour(1.0), "#b2182b");
        assert_eq!(heat_colour(-1.0), "#ffffff");
        assert_eq!(heat_colour(f64::INFINITY), "#b2182b");
        let green = |v: f64| u8::from_str_radix(&heat_colour(v)[3..5], 16).unwrap();
        assert!((0..10).all(|i| green(i as f64 / 10.0) > green((i + 1) as f64 / 10.0)));
        assert_eq!(heat_text_colour(0.2), "#111");
        assert_eq!(heat_text_colour(0.9), "#fff");
    }
}
