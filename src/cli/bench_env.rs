//! `harness bench env`: oracle episodes per second per task, with 1 and with 2 workers.

use std::time::Instant;

use super::pool_config;
use super::EnvModuleArgs;
use crate::env::pool::{make_jobs, Pool};
use crate::env::{parse_tasks, EnvError, PolicyKind};

#[derive(Debug, Clone, clap::Args)]
pub struct BenchEnvArgs {
    /// Episodes per task and worker count.
    #[arg(long, default_value_t = 20)]
    pub episodes: u64,
    #[arg(long, default_value = "all")]
    pub tasks: String,
    /// Comma-separated worker counts to measure.
    #[arg(long, default_value = "1,2")]
    pub workers: String,
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    #[command(flatten)]
    pub env: EnvModuleArgs,
}

/// One measured row.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchRow {
    pub task: String,
    pub workers: usize,
    pub episodes: usize,
    pub episodes_per_s: f64,
    /// Mean wall time of one reset and of one step, inside the workers.
    pub reset_s: f64,
    pub step_s: f64,
    pub success_rate: f64,
}

pub fn measure(args: &BenchEnvArgs) -> Result<Vec<BenchRow>, EnvError> {
    let tasks = parse_tasks(&args.tasks)?;
    let mut pools = Vec::new();
    for w in args
        .workers
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
    {
        let w: usize = w
            .parse()
            .map_err(|_| EnvError::Policy(format!("bad worker count {w:?}")))?;
        let mut pool = Pool::new(pool_config(w, 120, &args.env)?)?;
        // Warm-up: start every worker (interpreter, imports) outside the timed runs.
        let warm = make_jobs(
            &tasks[..1],
            w as u64,
            args.seed + 100_000,
            PolicyKind::Oracle,
        );
        pool.run(warm, |_| {})?;
        pools.push((w, pool));
    }
    // Worker counts alternate within each task, so that both see the same machine load.
    let mut rows = Vec::new();
    for t in &tasks {
        for (w, pool) in &mut pools {
            let jobs = make_jobs(
                std::slice::from_ref(t),
                args.episodes,
                args.seed,
                PolicyKind::Oracle,
            );
            let t0 = Instant::now();
            let report = pool.run(jobs, |_| {})?;
            let wall = t0.elapsed().as_secs_f64();
            let outs: Vec<_> = report
                .records
                .iter()
                .filter_map(|r| r.outcome.as_ref())
                .collect();
            let n = outs.len().max(1) as f64;
            let steps: u32 = outs.iter().map(|o| o.steps).sum();
            rows.push(BenchRow {
                task: t.clone(),
                workers: *w,
                episodes: report.records.len(),
                episodes_per_s: report.records.len() as f64 / wall,
                reset_s: outs.iter().map(|o| o.reset_s).sum::<f64>() / n,
                step_s: outs.iter().map(|o| o.step_s).sum::<f64>() / f64::from(steps.max(1)),
                success_rate: outs.iter().filter(|o| o.success).count() as f64 / n,
            });
        }
    }
    Ok(rows)
}

/// The table; under the built-in simulator's rows, upstream's documented figures for scale
/// (not under upstream's own measurements, which they would only confuse).
pub fn format_rows(rows: &[BenchRow], builtin: bool) -> String {
    let mut s = format!(
        "{:<28} {:>7} {:>8} {:>8} {:>9} {:>9} {:>8}\n",
        "task", "workers", "episodes", "ep/s", "reset ms", "step ms", "success"
    );
    for r in rows {
        s += &format!(
            "{:<28} {:>7} {:>8} {:>8.2} {:>9.1} {:>9.1} {:>7.0}%\n",
            r.task,
            r.workers,
            r.episodes,
            r.episodes_per_s,
            1e3 * r.reset_s,
            1e3 * r.step_s,
            100.0 * r.success_rate
        );
    }
    if builtin {
        s += "upstream VIMA-Bench on a 2-core machine (its documented figures): reset 310-920 ms, \
              step 350-580 ms\n";
    }
    s
}

pub fn run(args: &BenchEnvArgs) -> Result<(), EnvError> {
    let rows = measure(args)?;
    let builtin = args.env.env_module == crate::env::python::BUILTIN_MODULE;
    out!("{}", format_rows(&rows, builtin));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn upstreams_figures_appear_only_under_the_built_in_simulator() {
        let rows = [BenchRow {
            task: "rotate".into(),
            workers: 1,
            episodes: 2,
            episodes_per_s: 1.0,
            reset_s: 0.1,
            step_s: 0.05,
            success_rate: 1.0,
        }];
        assert!(format_rows(&rows, true).contains("documented figures"));
        assert!(!format_rows(&rows, false).contains("documented figures"));
    }
}
