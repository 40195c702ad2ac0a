//! `harness check` and `harness merge`: arguments resolved into a [`gate::Request`], the gate
//! run, the console summary and the exit code.

use super::check_args::{CheckArgs, CompareArgs, MergeArgs};
use super::CliResult;
use crate::env::pool::PoolConfig;
use crate::gate::{self, Outcome};
use crate::report::console_summary;
use crate::suite::Suite;

fn print(o: &Outcome) -> u8 {
    out!("{}", console_summary(&o.report, &o.verdict));
    // Wall time only here: the files stay byte-identical for the same inputs.
    eprintln!("episode wall time, summed: {} ms", o.report.elapsed_ms);
    for f in &o.files {
        eprintln!("wrote {}", f.display());
    }
    o.verdict.exit_code()
}

pub fn check(a: &CheckArgs) -> CliResult<u8> {
    let suite = Suite::load(&a.suite).map_err(super::usage)?;
    let model = crate::model::checkpoint::model_or_default(a.model.as_deref())?;
    let workers = a.workers.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let mut pool = PoolConfig::new(super::worker_exe()?, workers);
    pool.module = suite.env.python();
    pool.module.py_path = suite
        .upstream_path
        .iter()
        .chain(&a.py_path)
        .cloned()
        .collect();
    pool.timeout = std::time::Duration::from_secs(a.timeout_s);
    let outcome = gate::check(&gate::Request {
        suite: &suite,
        model: &model,
        tokenizer: a.tokenizer.tokenizer.as_deref(),
        out: &a.out,
        resume: a.resume,
        shard: a.shard,
        pool,
        baseline: a.baseline.as_deref(),
        evidence: !a.no_evidence,
    })?;
    Ok(print(&outcome))
}

pub fn compare(a: &CompareArgs) -> CliResult<u8> {
    let suite = Suite::load(&a.suite).map_err(super::usage)?;
    let out = a.out.as_deref().unwrap_or(&a.candidate);
    Ok(print(&gate::compare(
        &suite,
        &a.baseline,
        &a.candidate,
        out,
    )?))
}

pub fn merge(a: &MergeArgs) -> CliResult<u8> {
    let suite = Suite::load(&a.suite).map_err(super::usage)?;
    Ok(print(&gate::merge(&suite, &a.journal_paths(), &a.out)?))
}
