//! `harness setup upstream`: installs a VIMA-Bench checkout the user has into the harness's
//! venv, with the pins its `gym==0.21.0` needs, and proves it with one episode step.
//!
//! The harness never downloads VIMA-Bench. The checkout is installed editable (upstream's own
//! instruction): a plain install copies only a few asset files, because upstream's
//! `find_packages` call matches no package; an editable install leaves the package and its
//! assets where they are and records the path in a `.pth` file, which [`super::python`]
//! reads (`site.addsitedir`), so no `--py-path` is needed afterwards.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::python::{self, EnvModule, PyEnv, UPSTREAM_MODULE};
use super::{EnvError, EpisodeEnv, Oracle, PickRule};

/// The PyTorch index with CPU-only wheels: upstream imports torch, but the benchmark needs no
/// GPU, and the default index's torch brings several GB of CUDA packages.
pub const CPU_TORCH_INDEX: &str = "https://download.pytorch.org/whl/cpu";

/// What the venv records once set up: the checkout, and the steps' version, so a later run of
/// `setup` with the same checkout skips the installs.
const MARK: &str = ".harness-upstream.json";
const STEPS_VERSION: u32 = 2;

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
struct Mark {
    source: PathBuf,
    steps_version: u32,
}

/// Options of [`setup_upstream`].
#[derive(Debug, Clone)]
pub struct UpstreamSetup {
    /// A checkout of VIMA-Bench (holds `setup.py` and `vima_bench/`).
    pub source: PathBuf,
    /// Run every install step even when the venv records this checkout as set up.
    pub force: bool,
    /// Where torch comes from first ([`CPU_TORCH_INDEX`]); the default index is the fallback.
    pub torch_index: String,
}

/// What [`setup_upstream`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SetupOutcome {
    pub venv: PathBuf,
    pub source: PathBuf,
    /// The install steps run (empty when the venv already had this checkout).
    pub steps_run: Vec<String>,
    /// Where `vima_bench` was imported from in the self-test.
    pub imported_from: PathBuf,
}

/// The pip command: `$HARNESS_PIP` (one program; tests and unusual set-ups), else the venv's
/// `python -m pip`.
fn pip_command(venv: &Path) -> Command {
    match std::env::var_os("HARNESS_PIP") {
        Some(p) => Command::new(p),
        None => {
            let mut c = Command::new(venv.join("bin/python"));
            c.args(["-m", "pip"]);
            c
        }
    }
}

/// The last `n` lines of `s`, for an error message.
fn tail(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

/// Runs one pip invocation, its output (stdout and stderr together) appended to `log`.
fn pip(venv: &Path, args: &[String], log: &Path) -> Result<(), String> {
    use std::io::Write;
    let mut cmd = pip_command(venv);
    cmd.args(args)
        .env("PIP_DISABLE_PIP_VERSION_CHECK", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let shown = format!("pip {}", args.join(" "));
    let mut child = cmd
        .spawn()
        .map_err(|e| format!("`{shown}` did not start: {e}"))?;
    // Both pipes drained at once (a full stderr pipe must not stall pip).
    let mut err = child.stderr.take().expect("piped");
    let errs = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let mut out = String::new();
    let _ = child.stdout.take().expect("piped").read_to_string(&mut out);
    let status = child.wait().map_err(|e| format!("`{shown}`: {e}"))?;
    out.push_str(&errs.join().unwrap_or_default());
    if let Ok(mut f) = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(log)
    {
        let _ = writeln!(f, "$ {shown}\n{out}");
    }
    if status.success() {
        Ok(())
    } else {
        Err(format!(
            "`{shown}` failed ({status}); the last lines of its output (all of it in {}):\n{}",
            log.display(),
            tail(&out, 12)
        ))
    }
}

/// One install step: what it is for, and its pip arguments.
struct Step {
    what: String,
    args: Vec<String>,
    /// Tried when `args` fail, with why, before the step counts as failed.
    fallback: Option<(String, Vec<String>)>,
}

fn strings(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

fn steps(source: &Path, torch_index: &str) -> Vec<Step> {
    let src = source.to_string_lossy().into_owned();
    let req = source
        .join("requirements.txt")
        .to_string_lossy()
        .into_owned();
    vec![
        Step {
            what: "pin pip, setuptools and wheel (gym 0.21.0 builds with no newer ones)".into(),
            args: strings(&[
                "install",
                "pip==23.2.1",
                "setuptools==65.5.0",
                "wheel==0.38.4",
            ]),
            fallback: None,
        },
        Step {
            what: "gym 0.21.0, built against the pinned tools".into(),
            args: strings(&["install", "--no-build-isolation", "gym==0.21.0"]),
            fallback: None,
        },
        Step {
            what: format!("CPU-only torch and torchvision from {torch_index}"),
            args: strings(&[
                "install",
                "--timeout",
                "30",
                "--retries",
                "1",
                "--index-url",
                torch_index,
                "torch",
                "torchvision",
            ]),
            fallback: Some((
                "that index is unreachable or has no wheel here: torch from the default index \
                 instead (with its CUDA packages, several GB)"
                    .into(),
                strings(&["install", "torch", "torchvision"]),
            )),
        },
        Step {
            // numpy < 2: gym 0.21.0 and upstream use names numpy 2 removed. The requirements
            // go in before the package: resolving them with the package would let pip bump
            // setuptools (torch asks for a newer one) before upstream's setup.py runs.
            what: "VIMA-Bench's requirements (requirements.txt)".into(),
            args: vec!["install".into(), "-r".into(), req, "numpy<2".into()],
            fallback: None,
        },
        Step {
            what: "re-pin setuptools 65.5.0 (torch brings a newer one without pkg_resources, \
                   which upstream's setup.py and its code import)"
                .into(),
            args: strings(&["install", "setuptools==65.5.0"]),
            fallback: None,
        },
        Step {
            what: "VIMA-Bench itself, editable, with no further dependencies".into(),
            args: vec![
                "install".into(),
                "--no-build-isolation".into(),
                "--no-deps".into(),
                "-e".into(),
                src,
            ],
            fallback: None,
        },
    ]
}

/// Installs the checkout and runs the self-test; `say` gets one line per thing done.
pub fn setup_upstream(
    opts: &UpstreamSetup,
    say: &mut dyn FnMut(&str),
) -> Result<SetupOutcome, EnvError> {
    let fail = |step: &str, why: String| EnvError::Setup(format!("setup upstream: {step}: {why}"));
    let source = std::fs::canonicalize(&opts.source)
        .map_err(|e| fail("the checkout", format!("{}: {e}", opts.source.display())))?;
    for needed in ["setup.py", "requirements.txt", "vima_bench/__init__.py"] {
        if !source.join(needed).is_file() {
            return Err(fail(
                "the checkout",
                format!(
                    "{} is not a VIMA-Bench checkout (no {needed}); clone \
                     https://github.com/vimalabs/VIMABench and pass its directory",
                    source.display()
                ),
            ));
        }
    }
    // The venv the harness uses (made with pybullet and numpy when missing).
    python::ensure_venv()?;
    let venv = python::venv_dir();
    say(&format!("venv: {}", venv.display()));
    say(&format!("checkout: {}", source.display()));
    let mark_path = venv.join(MARK);
    let want = Mark {
        source: source.clone(),
        steps_version: STEPS_VERSION,
    };
    let have: Option<Mark> = std::fs::read(&mark_path)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    let mut steps_run = Vec::new();
    if have.as_ref() == Some(&want) && !opts.force {
        say("already installed from this checkout (--force reinstalls); self-test only");
    } else {
        let _ = std::fs::remove_file(&mark_path);
        let log = venv.join("harness-upstream-setup.log");
        let _ = std::fs::remove_file(&log);
        let all = steps(&source, &opts.torch_index);
        let n = all.len();
        for (i, s) in all.into_iter().enumerate() {
            let name = format!("step {}/{n} ({})", i + 1, s.what);
            say(&format!("[{}/{n}] {} ...", i + 1, s.what));
            let t0 = Instant::now();
            match pip(&venv, &s.args, &log) {
                Ok(()) => {}
                Err(first) => match &s.fallback {
                    Some((why, args)) => {
                        say(&format!("      {why}"));
                        pip(&venv, args, &log)
                            .map_err(|e| fail(&name, format!("{e}\n(the first try: {first})")))?;
                    }
                    None => return Err(fail(&name, first)),
                },
            }
            say(&format!(
                "      done in {:.1} s",
                t0.elapsed().as_secs_f64()
            ));
            steps_run.push(s.what);
        }
        let json = serde_json::to_vec_pretty(&want).expect("a mark serialises");
        crate::common::files::write_atomic(&mark_path, &json)
            .map_err(|e| fail("recording the checkout", e.to_string()))?;
    }
    let imported_from = self_test(&source, say)?;
    Ok(SetupOutcome {
        venv,
        source,
        steps_run,
        imported_from,
    })
}

/// Imports `vima_bench` with no extra path, checks it is the checkout's, then one `make`,
/// `reset` and oracle step on visual_manipulation. Returns the package's directory.
fn self_test(source: &Path, say: &mut dyn FnMut(&str)) -> Result<PathBuf, EnvError> {
    let fail = |why: String| EnvError::Setup(format!("setup upstream: the self-test: {why}"));
    let module = EnvModule {
        module: UPSTREAM_MODULE.into(),
        py_path: Vec::new(),
    };
    python::probe_module(&module).map_err(|e| fail(e.to_string()))?;
    let from = python::module_dir(UPSTREAM_MODULE).map_err(|e| fail(e.to_string()))?;
    if !from.starts_with(source) {
        return Err(fail(format!(
            "`{UPSTREAM_MODULE}` imports from {}, not from the checkout {}: another install \
             shadows it (pip uninstall it from the venv, or run with --force)",
            from.display(),
            source.display()
        )));
    }
    let t0 = Instant::now();
    let task = "visual_manipulation";
    let mut env = PyEnv::new(&module, task, 0).map_err(|e| fail(format!("make({task}): {e}")))?;
    env.reset(0).map_err(|e| fail(format!("reset: {e}")))?;
    let action = env
        .oracle_action(PickRule::Uniform)
        .map_err(|e| fail(format!("the oracle: {e}")))?
        .ok_or_else(|| fail("the oracle gave no action after reset".into()))?;
    env.step(Some(&action), true)
        .map_err(|e| fail(format!("step: {e}")))?;
    env.close();
    say(&format!(
        "self-test: `{UPSTREAM_MODULE}` from {}; make + reset + oracle step on {task}: ok \
         ({:.1} s)",
        from.display(),
        t0.elapsed().as_secs_f64()
    ));
    Ok(from)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn torch_falls_back_to_the_default_index_and_the_package_goes_in_after_the_re_pin() {
        let s = steps(Path::new("/src/VIMABench"), CPU_TORCH_INDEX);
        assert_eq!(s.len(), 6);
        assert!(s[2].args.iter().any(|a| a == CPU_TORCH_INDEX));
        let (_, fb) = s[2].fallback.as_ref().unwrap();
        assert!(!fb.iter().any(|a| a.contains("index")));
        assert_eq!(
            s[3].args,
            [
                "install",
                "-r",
                "/src/VIMABench/requirements.txt",
                "numpy<2"
            ]
        );
        assert_eq!(s[4].args, ["install", "setuptools==65.5.0"]);
        // The package goes in last, so nothing can bump setuptools after the re-pin.
        assert_eq!(
            s[5].args,
            [
                "install",
                "--no-build-isolation",
                "--no-deps",
                "-e",
                "/src/VIMABench"
            ]
        );
    }

    #[test]
    fn tail_keeps_the_last_lines() {
        assert_eq!(tail("a\nb\nc\n", 2), "b\nc");
        assert_eq!(tail("a", 5), "a");
        assert_eq!(tail("", 5), "");
    }
}
