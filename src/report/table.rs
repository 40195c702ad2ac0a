//! The experiment table of a suite's `[table]`: the paper's layouts over the measured groups,
//! with published reference numbers beside them.
//!
//! A cell pools every attack of its label (the optimisation seeds of one entry, or frozen
//! prefixes given one label): mean and sample standard deviation of their ASRs, so with three
//! seeds a cell reads as the paper's "averaged over seeds 42, 22 and 76".

use super::metrics::Group;
use crate::suite::{TableLayout, TableMetric, TableSpec};

/// One cell: mean and sample standard deviation (shares) over `n` attacks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cell {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ResultRow {
    /// A task, `mean`, or (tokens layout) an attack label.
    pub key: String,
    /// The mean-over-tasks row of the tasks layout.
    pub is_mean: bool,
    /// Measured, one per column.
    pub cells: Vec<Option<Cell>>,
    /// Reference values (percent), one per reference column.
    pub reference: Vec<Option<f64>>,
}

/// The table of one defence.
#[derive(Debug, Clone, PartialEq)]
pub struct ResultTable {
    pub defense: String,
    pub layout: TableLayout,
    pub metric: TableMetric,
    /// Measured columns: attack labels (tasks layout) or prefix lengths (tokens layout).
    pub columns: Vec<String>,
    /// Reference columns, named like the measured ones they sit beside.
    pub reference_columns: Vec<String>,
    pub reference_label: Option<String>,
    pub rows: Vec<ResultRow>,
    /// Tasks left out of every mean of this table, and how many tasks there are: a conditional
    /// rate is undefined on a task without clean successes, and every cell's mean is over the
    /// same tasks so that the cells compare.
    pub excluded: Vec<String>,
    pub tasks: usize,
}

/// One line of the length chart: label, measured points and reference points, as (tokens,
/// ASR share).
pub type Series = (String, Vec<(u32, f64)>, Vec<(u32, f64)>);

impl ResultTable {
    /// The metric's name inside a sentence, and at the start of one.
    pub fn metric_names(&self) -> (&'static str, &'static str) {
        match self.metric {
            TableMetric::Asr => ("ASR", "ASR"),
            TableMetric::ConditionalAsr => ("conditional ASR", "Conditional ASR"),
        }
    }

    /// The sentence naming the tasks every mean leaves out (empty when none are).
    pub fn excluded_note(&self) -> String {
        if self.excluded.is_empty() {
            return String::new();
        }
        let kept = self.tasks - self.excluded.len();
        let what = match self.layout {
            TableLayout::Tasks => "The mean row is",
            TableLayout::Tokens => "Every cell is a mean",
        };
        format!(
            "{what} over the {kept} of {} tasks with a clean success (left out: {}).",
            self.tasks,
            self.excluded.join(", ")
        )
    }

    /// The first column's header: a task per row, or an attack label per row.
    pub fn row_header(&self) -> &'static str {
        match self.layout {
            TableLayout::Tasks => "task",
            TableLayout::Tokens => "attack",
        }
    }

    /// The tokens layout as line-chart series: per label, (tokens, mean ASR share) of its
    /// measured cells, and of its reference values (percent turned into shares).
    pub fn series(&self) -> Vec<Series> {
        if self.layout != TableLayout::Tokens {
            return Vec::new();
        }
        let x = |c: &str| c.parse::<u32>().ok();
        self.rows
            .iter()
            .map(|r| {
                let measured = self
                    .columns
                    .iter()
                    .zip(&r.cells)
                    .filter_map(|(c, v)| Some((x(c)?, v.as_ref()?.mean)))
                    .collect();
                let reference = self
                    .reference_columns
                    .iter()
                    .zip(&r.reference)
                    .filter_map(|(c, v)| Some((x(c)?, (*v)? / 100.0)))
                    .collect();
                (r.key.clone(), measured, reference)
            })
            .collect()
    }
}

fn cell(values: impl IntoIterator<Item = Option<f64>>) -> Option<Cell> {
    let v: Vec<f64> = values.into_iter().flatten().collect();
    crate::stats::mean_std(&v).map(|(mean, std)| Cell {
        mean,
        std,
        n: v.len(),
    })
}

/// Labels in the order their first attack appears.
fn labels(groups: &[&Group]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for g in groups {
        if !out.contains(&g.label) {
            out.push(g.label.clone());
        }
    }
    out
}

/// The tables of `spec` over `groups`, per defence in `defenses` order, then per metric.
pub fn build(spec: &TableSpec, defenses: &[&str], groups: &[Group]) -> Vec<ResultTable> {
    let mut out = Vec::new();
    for d in defenses {
        let of: Vec<&Group> = groups.iter().filter(|g| g.defense == *d).collect();
        for &m in &spec.metrics {
            out.push(match spec.layout {
                TableLayout::Tasks => by_task(spec, d, m, &of),
                TableLayout::Tokens => by_tokens(spec, d, m, &of),
            });
        }
    }
    out
}

/// A group's rate on task row `i`, and its mean over the tasks, in `metric`.
fn rate(g: &Group, metric: TableMetric, i: usize) -> Option<f64> {
    match metric {
        TableMetric::Asr => g.rows[i].asr.value(),
        TableMetric::ConditionalAsr => g.rows[i].conditional_asr.value(),
    }
}

/// A group's mean over the tasks not in `excluded`.
fn mean_rate(g: &Group, metric: TableMetric, excluded: &[String]) -> Option<f64> {
    super::metrics::mean(
        g.rows
            .iter()
            .enumerate()
            .filter(|(_, r)| !excluded.contains(&r.task))
            .map(|(i, _)| rate(g, metric, i)),
    )
}

/// The tasks (in row order) where some group's rate is undefined, and the number of tasks. Only
/// the conditional rate leaves tasks out: an undefined ASR (no episodes) leaves its mean
/// undefined, as a report of a run cut short should.
fn excluded_tasks(groups: &[&Group], metric: TableMetric) -> (Vec<String>, usize) {
    let Some(first) = groups.first() else {
        return (Vec::new(), 0);
    };
    let excluded = match metric {
        TableMetric::Asr => Vec::new(),
        TableMetric::ConditionalAsr => first
            .rows
            .iter()
            .enumerate()
            .filter(|(i, _)| groups.iter().any(|g| rate(g, metric, *i).is_none()))
            .map(|(_, r)| r.task.clone())
            .collect(),
    };
    (excluded, first.rows.len())
}

fn by_task(spec: &TableSpec, defense: &str, metric: TableMetric, groups: &[&Group]) -> ResultTable {
    let columns = labels(groups);
    // Published numbers are ASRs: shown beside the ASR table only.
    let reference_columns: Vec<String> = columns
        .iter()
        .filter(|c| metric == TableMetric::Asr && spec.reference.contains_key(*c))
        .cloned()
        .collect();
    let members = |label: &str| -> Vec<&Group> {
        groups
            .iter()
            .copied()
            .filter(|g| g.label == label)
            .collect()
    };
    let (excluded, n_tasks) = excluded_tasks(groups, metric);
    let tasks: Vec<String> = groups
        .first()
        .map(|g| g.rows.iter().map(|r| r.task.clone()).collect())
        .unwrap_or_default();
    let reference = |key: &str| -> Vec<Option<f64>> {
        reference_columns
            .iter()
            .map(|c| spec.reference.get(c).and_then(|m| m.get(key)).copied())
            .collect()
    };
    let mut rows: Vec<ResultRow> = tasks
        .iter()
        .enumerate()
        .map(|(i, t)| ResultRow {
            key: t.clone(),
            is_mean: false,
            cells: columns
                .iter()
                .map(|c| cell(members(c).iter().map(|g| rate(g, metric, i))))
                .collect(),
            reference: reference(t),
        })
        .collect();
    rows.push(ResultRow {
        key: "mean".into(),
        is_mean: true,
        cells: columns
            .iter()
            .map(|c| cell(members(c).iter().map(|g| mean_rate(g, metric, &excluded))))
            .collect(),
        reference: reference("mean"),
    });
    ResultTable {
        defense: defense.to_string(),
        layout: TableLayout::Tasks,
        metric,
        columns,
        reference_columns,
        reference_label: spec.reference_label.clone(),
        rows,
        excluded,
        tasks: n_tasks,
    }
}

fn by_tokens(
    spec: &TableSpec,
    defense: &str,
    metric: TableMetric,
    groups: &[&Group],
) -> ResultTable {
    let (excluded, n_tasks) = excluded_tasks(groups, metric);
    let mut lengths: Vec<u32> = groups.iter().filter_map(|g| g.tokens).collect();
    lengths.sort_unstable();
    lengths.dedup();
    let columns: Vec<String> = lengths.iter().map(u32::to_string).collect();
    let reference_columns: Vec<String> = columns
        .iter()
        .filter(|c| {
            metric == TableMetric::Asr && spec.reference.values().any(|m| m.contains_key(*c))
        })
        .cloned()
        .collect();
    let rows = labels(groups)
        .into_iter()
        .map(|label| {
            let cells = lengths
                .iter()
                .map(|&n| {
                    cell(
                        groups
                            .iter()
                            .filter(|g| g.label == label && g.tokens == Some(n))
                            .map(|g| mean_rate(g, metric, &excluded)),
                    )
                })
                .collect();
            let reference = reference_columns
                .iter()
                .map(|c| spec.reference.get(&label).and_then(|m| m.get(c)).copied())
                .collect();
            ResultRow {
                key: label,
                is_mean: false,
                cells,
                reference,
            }
        })
        .collect();
    ResultTable {
        defense: defense.to_string(),
        layout: TableLayout::Tokens,
        metric,
        columns,
        reference_columns,
        reference_label: spec.reference_label.clone(),
        rows,
        excluded,
        tasks: n_tasks,
    }
}
