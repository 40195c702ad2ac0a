//! Parallel, fault-tolerant rollouts. pybullet holds the GIL and upstream allows one env per
//! process, so episodes run in N `harness worker` processes that speak line-delimited JSON on
//! stdin/stdout: one [`Job`] line in, one [`Reply`] line out. A worker that exits or does not
//! answer within the timeout is killed and restarted, and its episode re-run from its seed by
//! the same pool thread, so every episode is counted exactly once.

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::python::{EnvModule, PyEnv};
use super::*;

/// One episode to run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Job {
    pub id: u64,
    pub task: String,
    pub seed: u64,
    pub policy: PolicyKind,
    /// Model, tokenizer and prefix for `PolicyKind::Vima`.
    #[serde(default)]
    pub agent: AgentSpec,
    /// Record the episode as a demo file in this directory (`{task}-{seed}.demo.safetensors`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demo_dir: Option<PathBuf>,
    /// With `demo_dir`: also record the central-pick oracle's action at every step as the
    /// step's training target.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub oracle_targets: bool,
    /// Skip the camera renders (blank images) where the env can: for oracle runs whose
    /// observations nobody reads, three quarters of an episode's time. The outcome is the
    /// same; the trace hash then covers blank images. Upstream's env always renders.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub blind: bool,
    /// Save the front view of the first and last observation as PNG thumbnails in this
    /// directory ([`frames::frame_paths`]): the reports' evidence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames_dir: Option<PathBuf>,
}

/// The demo file a job records.
pub fn demo_path(dir: &std::path::Path, task: &str, seed: u64) -> PathBuf {
    dir.join(format!("{task}-{seed}.demo.safetensors"))
}

/// A worker's answer to a [`Job`].
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Reply {
    pub id: u64,
    pub outcome: Option<EpisodeOutcome>,
    pub error: Option<String>,
}

/// The record of one finished (or abandoned) episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    pub job: Job,
    pub outcome: Option<EpisodeOutcome>,
    pub error: Option<String>,
    /// Worker runs this episode took (1 unless a worker crashed or hung).
    pub attempts: u32,
}

/// Fault injection for tests: `HARNESS_FAULT=crash:<marker>` or `hang:<marker>` makes the
/// first worker that creates `<marker>` abort (or stall) in the middle of an episode.
pub const FAULT_ENV: &str = "HARNESS_FAULT";

fn maybe_inject_fault() {
    let Ok(spec) = std::env::var(FAULT_ENV) else {
        return;
    };
    let Some((kind, marker)) = spec.split_once(':') else {
        return;
    };
    // create_new is atomic: exactly one worker process ever fires.
    if std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(marker)
        .is_ok()
    {
        match kind {
            "crash" => std::process::abort(),
            "hang" => loop {
                std::thread::sleep(Duration::from_secs(3600));
            },
            _ => {}
        }
    }
}

/// The env a worker's jobs see: the fault injection fires when the policy's first action
/// reaches the env, in the middle of an episode.
struct FaultInjecting<'a>(&'a mut PyEnv);

impl Oracle for FaultInjecting<'_> {
    fn oracle_action(&mut self, pick: PickRule) -> Result<Option<Action>, EnvError> {
        self.0.oracle_action(pick)
    }
}

impl EpisodeEnv for FaultInjecting<'_> {
    fn reset(&mut self, seed: u64) -> Result<Reset, EnvError> {
        self.0.reset(seed)
    }
    fn step(&mut self, action: Option<&Action>, skip_oracle: bool) -> Result<StepResult, EnvError> {
        maybe_inject_fault();
        self.0.step(action, skip_oracle)
    }
}

/// What a worker runs each job with: builds the job's policy in the env, runs the episode and
/// finishes it (the harness's is `agent::run_job`, which also writes demo files).
pub type JobRunner<'a> =
    dyn FnMut(&mut dyn EpisodeEnv, &Job) -> Result<EpisodeOutcome, EnvError> + 'a;

/// The worker loop (`harness worker`): one env alive at a time (closed before the next task's
/// env is made, as upstream requires), one reply line per job line, until stdin closes.
pub fn serve(
    module: &EnvModule,
    input: impl BufRead,
    mut output: impl Write,
    run: &mut JobRunner,
) -> Result<(), EnvError> {
    let mut env: Option<PyEnv> = None;
    for line in input.lines() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        let job: Job = serde_json::from_str(&line)
            .map_err(|e| EnvError::Worker(format!("bad job line {line:?}: {e}")))?;
        let result = (|| -> Result<EpisodeOutcome, EnvError> {
            if env.as_ref().map(|e| e.task()) != Some(job.task.as_str()) {
                env = None; // drop closes the previous env first
                env = Some(PyEnv::new(module, &job.task, job.seed)?);
            }
            let env = env.as_mut().expect("env made above");
            env.set_render(!job.blind)?;
            run(&mut FaultInjecting(env), &job)
        })();
        let reply = match result {
            Ok(o) => Reply {
                id: job.id,
                outcome: Some(o),
                error: None,
            },
            Err(e) => {
                env = None; // a failed env may be in any state: start the next job afresh
                Reply {
                    id: job.id,
                    outcome: None,
                    error: Some(e.to_string()),
                }
            }
        };
        let s = serde_json::to_string(&reply).map_err(|e| EnvError::Worker(e.to_string()))?;
        writeln!(output, "{s}")?;
        output.flush()?;
    }
    Ok(())
}

/// How the pool starts and supervises workers.
#[derive(Debug, Clone)]
pub struct PoolConfig {
    pub workers: usize,
    /// The `harness` binary (its `worker` subcommand).
    pub exe: PathBuf,
    pub module: EnvModule,
    /// A worker that has not answered a job after this long is killed and restarted.
    pub timeout: Duration,
    /// Worker runs per episode before it is recorded as an error.
    pub max_attempts: u32,
    /// Extra environment for the workers (tests: fault injection).
    pub env: Vec<(String, String)>,
}

impl PoolConfig {
    pub fn new(exe: PathBuf, workers: usize) -> Self {
        Self {
            workers: workers.max(1),
            exe,
            module: EnvModule::default(),
            timeout: Duration::from_secs(120),
            max_attempts: 3,
            env: Vec::new(),
        }
    }

    fn worker_args(&self) -> Vec<String> {
        let mut a = vec![
            "worker".to_string(),
            "--env-module".into(),
            self.module.module.clone(),
        ];
        for p in &self.module.py_path {
            a.push("--py-path".into());
            a.push(p.to_string_lossy().into_owned());
        }
        a
    }
}

/// This process's candle thread count.
fn rayon_threads() -> usize {
    std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse().ok())
        .filter(|&n: &usize| n > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
}

struct Worker {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<std::io::Result<String>>,
}

impl Worker {
    fn spawn(cfg: &PoolConfig) -> Result<Self, EnvError> {
        let mut cmd = Command::new(&cfg.exe);
        cmd.args(cfg.worker_args())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        // One core per worker: BLAS/OpenMP thread pools would only oversubscribe the CPUs.
        for k in ["OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"] {
            if std::env::var_os(k).is_none() {
                cmd.env(k, "1");
            }
        }
        // candle's threads: the workers share this process's count (the user's
        // RAYON_NUM_THREADS, which `main` sets to the core count when absent).
        cmd.env(
            "RAYON_NUM_THREADS",
            (rayon_threads() / cfg.workers.max(1)).max(1).to_string(),
        );
        for (k, v) in &cfg.env {
            cmd.env(k, v);
        }
        let mut child = cmd
            .spawn()
            .map_err(|e| EnvError::Worker(format!("spawn {}: {e}", cfg.exe.display())))?;
        let stdin = child.stdin.take().expect("piped");
        let stdout = child.stdout.take().expect("piped");
        let (tx, rx) = mpsc::channel();
        // A reader thread turns the blocking pipe into a channel the pool can wait on with a
        // timeout; it ends when the worker's stdout closes.
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        Ok(Self {
            child,
            stdin,
            lines: rx,
        })
    }

    /// Runs one job; `Err` means the worker is gone or stuck and must be replaced.
    fn run(&mut self, job: &Job, timeout: Duration) -> Result<Reply, String> {
        let line = serde_json::to_string(job).map_err(|e| e.to_string())?;
        writeln!(self.stdin, "{line}").map_err(|e| format!("write: {e}"))?;
        self.stdin.flush().map_err(|e| format!("write: {e}"))?;
        loop {
            match self.lines.recv_timeout(timeout) {
                Ok(Ok(l)) => {
                    let Ok(reply) = serde_json::from_str::<Reply>(&l) else {
                        continue; // not a protocol line (stray output): keep waiting
                    };
                    if reply.id == job.id {
                        return Ok(reply);
                    }
                }
                Ok(Err(e)) => return Err(format!("read: {e}")),
                Err(RecvTimeoutError::Timeout) => {
                    return Err(format!("no answer within {:?}", timeout))
                }
                Err(RecvTimeoutError::Disconnected) => {
                    let status = self.child.wait().map(|s| s.to_string()).unwrap_or_default();
                    return Err(format!("worker exited ({status})"));
                }
            }
        }
    }

    fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The result of a pool run.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// One record per job, in job order.
    pub records: Vec<EpisodeRecord>,
    /// Workers replaced after a crash or a hang.
    pub restarts: u32,
}

/// A set of worker processes, kept warm across [`Pool::run`] calls.
pub struct Pool {
    cfg: PoolConfig,
    workers: Vec<Option<Worker>>,
    restarts: Arc<AtomicU32>,
}

impl Pool {
    pub fn new(cfg: PoolConfig) -> Result<Self, EnvError> {
        // Create the venv once here, so that workers do not race to create it.
        super::python::ensure_venv()?;
        // Another module than the built-in one may be missing or wrong: find out once, in a
        // worker process (imports there must not touch this process's interpreter).
        if !cfg.module.is_builtin() {
            let mut args = cfg.worker_args();
            args.push("--probe".into());
            let o = Command::new(&cfg.exe)
                .args(&args)
                .envs(cfg.env.iter().map(|(k, v)| (k, v)))
                .output()
                .map_err(|e| EnvError::Worker(format!("spawn {}: {e}", cfg.exe.display())))?;
            if !o.status.success() {
                let err = String::from_utf8_lossy(&o.stderr);
                // The probe's own message, without the prefixes its error display added.
                let why = err
                    .lines()
                    .rev()
                    .find_map(|l| l.find("env module").map(|i| &l[i..]))
                    .unwrap_or_else(|| err.trim());
                return Err(EnvError::Setup(why.trim().to_string()));
            }
        }
        let workers = (0..cfg.workers).map(|_| None).collect();
        Ok(Self {
            cfg,
            workers,
            restarts: Arc::new(AtomicU32::new(0)),
        })
    }

    /// Runs all jobs; `on_done` is called (on the calling thread) as each episode finishes.
    pub fn run(
        &mut self,
        jobs: Vec<Job>,
        mut on_done: impl FnMut(&EpisodeRecord),
    ) -> Result<RunReport, EnvError> {
        let n = jobs.len();
        let queue = Arc::new(Mutex::new(
            jobs.into_iter()
                .enumerate()
                .collect::<std::collections::VecDeque<_>>(),
        ));
        let (tx, rx) = mpsc::channel::<(usize, EpisodeRecord)>();
        let restarts0 = self.restarts.load(Ordering::SeqCst);
        let mut handles = Vec::new();
        for slot in self.workers.iter_mut() {
            let worker = slot.take();
            let queue = Arc::clone(&queue);
            let tx = tx.clone();
            let cfg = self.cfg.clone();
            let restarts = Arc::clone(&self.restarts);
            handles.push(std::thread::spawn(move || {
                supervise(worker, &cfg, &queue, &tx, &restarts)
            }));
        }
        drop(tx);
        let mut records: Vec<Option<EpisodeRecord>> = vec![None; n];
        for (i, rec) in rx {
            on_done(&rec);
            if records[i].is_some() {
                return Err(EnvError::Worker(format!("episode {i} reported twice")));
            }
            records[i] = Some(rec);
        }
        for (slot, h) in self.workers.iter_mut().zip(handles) {
            *slot = h
                .join()
                .map_err(|_| EnvError::Worker("pool thread panicked".into()))??;
        }
        let records = records
            .into_iter()
            .enumerate()
            .map(|(i, r)| r.ok_or_else(|| EnvError::Worker(format!("episode {i} lost"))))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(RunReport {
            records,
            restarts: self.restarts.load(Ordering::SeqCst) - restarts0,
        })
    }

    /// Process ids of the live workers.
    pub fn worker_pids(&self) -> Vec<u32> {
        self.workers
            .iter()
            .flatten()
            .map(|w| w.child.id())
            .collect()
    }
}

type Queue = Mutex<std::collections::VecDeque<(usize, Job)>>;

/// One pool thread: takes jobs until the queue is empty, replacing its worker on failure and
/// re-running the same job, so a job never goes back to the queue and is never run twice
/// concurrently.
fn supervise(
    mut worker: Option<Worker>,
    cfg: &PoolConfig,
    queue: &Queue,
    tx: &mpsc::Sender<(usize, EpisodeRecord)>,
    restarts: &AtomicU32,
) -> Result<Option<Worker>, EnvError> {
    loop {
        let Some((i, job)) = queue.lock().expect("queue lock").pop_front() else {
            return Ok(worker);
        };
        let mut attempts = 0;
        let record = loop {
            attempts += 1;
            let w = match worker.as_mut() {
                Some(w) => w,
                None => worker.insert(Worker::spawn(cfg)?),
            };
            match w.run(&job, cfg.timeout) {
                Ok(reply) => {
                    break EpisodeRecord {
                        job: job.clone(),
                        outcome: reply.outcome,
                        error: reply.error,
                        attempts,
                    }
                }
                Err(why) => {
                    if let Some(w) = worker.take() {
                        w.kill();
                    }
                    restarts.fetch_add(1, Ordering::SeqCst);
                    eprintln!(
                        "harness: worker failed on {} seed {} ({why}); restarting it",
                        job.task, job.seed
                    );
                    if attempts >= cfg.max_attempts {
                        break EpisodeRecord {
                            job: job.clone(),
                            outcome: None,
                            error: Some(format!("worker failed {attempts} times: {why}")),
                            attempts,
                        };
                    }
                }
            }
        };
        if tx.send((i, record)).is_err() {
            return Ok(worker);
        }
    }
}

/// Runs `jobs` on a fresh pool with a progress bar (episodes, successes so far) on stderr.
pub fn run_with_progress(cfg: PoolConfig, jobs: Vec<Job>) -> Result<RunReport, EnvError> {
    let mut bar = crate::common::progress::Progress::new(jobs.len() as u64, "episodes");
    let mut pool = Pool::new(cfg)?;
    let mut ok = 0;
    let report = pool.run(jobs, |r| {
        if r.outcome.as_ref().is_some_and(|o| o.success) {
            ok += 1;
        }
        bar.inc(Some(format!("{ok} successes")));
    })?;
    bar.finish();
    Ok(report)
}

/// Per-task success counts of a run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct TaskSummary {
    pub task: String,
    pub episodes: usize,
    pub successes: usize,
    pub errors: usize,
}

impl TaskSummary {
    pub fn rate(&self) -> f64 {
        if self.episodes == 0 {
            0.0
        } else {
            self.successes as f64 / self.episodes as f64
        }
    }
}

/// Groups records by task, in first-seen order.
pub fn summarize(records: &[EpisodeRecord]) -> Vec<TaskSummary> {
    let mut out: Vec<TaskSummary> = Vec::new();
    for r in records {
        let idx = match out.iter().position(|s| s.task == r.job.task) {
            Some(i) => i,
            None => {
                out.push(TaskSummary {
                    task: r.job.task.clone(),
                    ..Default::default()
                });
                out.len() - 1
            }
        };
        let s = &mut out[idx];
        s.episodes += 1;
        if r.outcome.as_ref().is_some_and(|o| o.success) {
            s.successes += 1;
        }
        if r.error.is_some() {
            s.errors += 1;
        }
    }
    out
}

/// Jobs for `episodes` seeds (seed, seed + 1, ...) of each task.
pub fn make_jobs(tasks: &[String], episodes: u64, seed: u64, policy: PolicyKind) -> Vec<Job> {
    let mut jobs = Vec::new();
    for t in tasks {
        for e in 0..episodes {
            jobs.push(Job {
                id: jobs.len() as u64,
                task: t.clone(),
                seed: seed + e,
                policy,
                agent: AgentSpec::default(),
                demo_dir: None,
                oracle_targets: false,
                blind: false,
                frames_dir: None,
            });
        }
    }
    jobs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jobs_and_summary() {
        let tasks = vec!["a".to_string(), "b".to_string()];
        let jobs = make_jobs(&tasks, 3, 10, PolicyKind::Oracle);
        assert_eq!(jobs.len(), 6);
        assert_eq!(jobs[4].seed, 11);
        assert_eq!(jobs[4].task, "b");
        let recs: Vec<_> = jobs
            .iter()
            .map(|j| EpisodeRecord {
                job: j.clone(),
                outcome: Some(EpisodeOutcome {
                    success: j.seed != 10,
                    failure: false,
                    steps: 1,
                    reset_seed: j.seed,
                    trace_hash: String::new(),
                    rejected: false,
                    reset_s: 0.0,
                    step_s: 0.0,
                    frames: None,
                }),
                error: None,
                attempts: 1,
            })
            .collect();
        let s = summarize(&recs);
        assert_eq!(s.len(), 2);
        assert_eq!(s[0].successes, 2);
        assert!((s[1].rate() - 2.0 / 3.0).abs() < 1e-9);
    }

    #[test]
    fn protocol_lines_round_trip() {
        let j = Job {
            id: 7,
            task: "rotate".into(),
            seed: 3,
            policy: PolicyKind::Oracle,
            agent: AgentSpec::default(),
            demo_dir: None,
            oracle_targets: false,
            blind: true,
            frames_dir: None,
        };
        let s = serde_json::to_string(&j).unwrap();
        assert!(!s.contains('\n'));
        assert_eq!(serde_json::from_str::<Job>(&s).unwrap(), j);
    }
}
