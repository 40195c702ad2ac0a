//! The pyo3 adapter: a managed venv, the embedded `vima_sim` package and [`PyEnv`], which
//! speaks the VIMA-Bench Python API (`make`, `seed`, `reset`, `step`, `prompt`,
//! `prompt_assets`, `meta_info`, `task.oracle(env).act(obs)`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use numpy::{PyReadonlyArray2, PyReadonlyArray3, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use sha2::{Digest, Sha256};

use super::*;

/// The built-in module's name.
pub const BUILTIN_MODULE: &str = "vima_sim";
/// Upstream VIMA-Bench's package, when installed in the venv.
pub const UPSTREAM_MODULE: &str = "vima_bench";

// The package sources, embedded so that `harness` is self-contained: `PACKAGE`, listed by
// build.rs from `src/env/python/vima_sim/`.
include!(concat!(env!("OUT_DIR"), "/vima_sim_files.rs"));

/// Packages the venv must provide.
const REQUIREMENTS: [&str; 2] = ["pybullet", "numpy"];

/// Which Python module implements `make`, and extra import paths.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvModule {
    pub module: String,
    pub py_path: Vec<PathBuf>,
}

impl EnvModule {
    /// The built-in simulator, which alone has the oracle's pick rules and targets.
    pub fn is_builtin(&self) -> bool {
        self.module == BUILTIN_MODULE
    }

    /// Refuse, before any episode, the oracle variants and pick rules that only the built-in
    /// simulator has (upstream's oracle takes no pick rule and crashes on one), saying what
    /// works upstream instead.
    pub fn supports(
        &self,
        policy: Option<super::PolicyKind>,
        pick: Option<super::PickRule>,
        oracle_targets: bool,
    ) -> Result<(), EnvError> {
        use super::{PickRule, PolicyKind};
        if self.is_builtin() {
            return Ok(());
        }
        let m = &self.module;
        if let Some(
            p @ (PolicyKind::OracleCentral | PolicyKind::OracleCanonical | PolicyKind::OracleAxis),
        ) = policy
        {
            return Err(EnvError::Policy(format!(
                "--policy {} needs the built-in simulator's pick rules, which `{m}` lacks: use \
                 --policy oracle (the benchmark's own oracle) with --env-module {m}",
                serde_json::to_value(p)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default()
            )));
        }
        if let Some(r) = pick.filter(|r| *r != PickRule::Uniform) {
            return Err(EnvError::Policy(format!(
                "--pick {} needs the built-in simulator; `{m}`'s oracle picks a uniform point: \
                 use --pick uniform with --env-module {m}",
                format!("{r:?}").to_lowercase()
            )));
        }
        if oracle_targets {
            return Err(EnvError::Policy(format!(
                "--oracle-targets asks the built-in simulator's central-pick oracle at every \
                 state, which `{m}` lacks"
            )));
        }
        Ok(())
    }
}

impl Default for EnvModule {
    fn default() -> Self {
        Self {
            module: BUILTIN_MODULE.into(),
            py_path: Vec::new(),
        }
    }
}

fn py_err(e: PyErr) -> EnvError {
    Python::attach(|py| {
        let tb = e
            .traceback(py)
            .and_then(|t| t.format().ok())
            .unwrap_or_default();
        EnvError::Python(format!("{tb}{e}"))
    })
}

/// The venv directory: `$HARNESS_VENV`, else `.venv` in the project root: the nearest
/// ancestor of the working directory with a Cargo.toml, else the source tree this binary was
/// built from when it is still there (a binary run from elsewhere reuses the project's venv
/// instead of building one per directory), else the working directory.
pub fn venv_dir() -> PathBuf {
    if let Some(v) = std::env::var_os("HARNESS_VENV") {
        return PathBuf::from(v);
    }
    let cwd = std::env::current_dir().unwrap_or_else(|_| PathBuf::from("."));
    let built = Path::new(env!("CARGO_MANIFEST_DIR"));
    let root = cwd
        .ancestors()
        .find(|d| d.join("Cargo.toml").is_file())
        .or_else(|| built.join("Cargo.toml").is_file().then_some(built))
        .unwrap_or(&cwd);
    root.join(".venv")
}

/// The interpreter the venv is created with: `$HARNESS_PYTHON`, else the one this binary
/// was built against (its libpython is the one embedded, so the ABI matches).
fn base_python() -> String {
    std::env::var("HARNESS_PYTHON")
        .ok()
        .or_else(|| option_env!("HARNESS_BUILD_PYTHON").map(String::from))
        .unwrap_or_else(|| "python3".into())
}

const READY_MARK: &str = ".harness-ready";

/// Finds the venv, creating it with `python -m venv` and `pip install pybullet numpy` on first
/// use. Returns its site-packages directory.
pub fn ensure_venv() -> Result<PathBuf, EnvError> {
    static LOCAL: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _local = LOCAL.lock().unwrap_or_else(|e| e.into_inner());
    let venv = venv_dir();
    if !venv.join(READY_MARK).is_file() {
        // Processes that start together (parallel tests, CI) must not build the venv twice:
        // mkdir is atomic, the loser waits for the winner's ready mark.
        let lock = venv.with_extension("lock");
        if let Some(parent) = lock.parent() {
            std::fs::create_dir_all(parent)?;
        }
        if std::fs::create_dir(&lock).is_err() {
            let t0 = std::time::Instant::now();
            while !venv.join(READY_MARK).is_file() {
                if !lock.exists() {
                    return ensure_venv_unlocked(&venv);
                }
                if t0.elapsed() > std::time::Duration::from_secs(900) {
                    return Err(EnvError::Setup(format!(
                        "timed out waiting for {} (remove it if stale)",
                        lock.display()
                    )));
                }
                std::thread::sleep(std::time::Duration::from_millis(200));
            }
            return site_packages(&venv);
        }
        let res = ensure_venv_unlocked(&venv);
        let _ = std::fs::remove_dir(&lock);
        res?;
    }
    site_packages(&venv)
}

fn ensure_venv_unlocked(venv: &Path) -> Result<PathBuf, EnvError> {
    if !venv.join(READY_MARK).is_file() {
        // A venv the user made (for upstream, say) is used as it is, with our packages added.
        let verb = if venv.join("bin/python").exists() {
            "using the existing"
        } else {
            "creating the"
        };
        eprintln!(
            "harness: {verb} Python venv {} (pip install {}) ...",
            venv.display(),
            REQUIREMENTS.join(" ")
        );
        let run = |cmd: &mut Command| -> Result<(), EnvError> {
            let status = cmd.status()?;
            if status.success() {
                Ok(())
            } else {
                Err(EnvError::Setup(format!("{cmd:?} failed: {status}")))
            }
        };
        if !venv.join("bin/python").exists() {
            run(Command::new(base_python()).arg("-m").arg("venv").arg(venv))?;
        }
        run(Command::new(venv.join("bin/python"))
            .args(["-m", "pip", "install", "--quiet"])
            .args(REQUIREMENTS)
            .stdout(std::process::Stdio::null()))?;
        std::fs::write(venv.join(READY_MARK), "pybullet numpy\n")?;
        eprintln!("harness: venv ready");
    }
    site_packages(venv)
}

fn site_packages(venv: &Path) -> Result<PathBuf, EnvError> {
    let lib = venv.join("lib");
    for e in std::fs::read_dir(&lib)? {
        let p = e?.path().join("site-packages");
        if p.is_dir() {
            return Ok(p);
        }
    }
    Err(EnvError::Setup(format!(
        "no site-packages under {}",
        lib.display()
    )))
}

/// Writes the embedded package under the venv (once per content hash) and returns the
/// directory to put on sys.path.
fn write_package(venv: &Path) -> Result<PathBuf, EnvError> {
    let mut h = Sha256::new();
    for (name, src) in PACKAGE {
        h.update(name.as_bytes());
        h.update(src.as_bytes());
    }
    let tag = &hex::encode(h.finalize())[..16];
    let root = venv.join("harness-sim").join(tag);
    let pkg = root.join(BUILTIN_MODULE);
    if !pkg.join(READY_MARK).is_file() {
        // Write to a private directory, then rename: concurrent workers never see half a package.
        let tmp = venv
            .join("harness-sim")
            .join(format!("tmp-{tag}-{}", std::process::id()));
        std::fs::create_dir_all(&tmp)?;
        for (name, src) in PACKAGE {
            let file = tmp.join(name);
            if let Some(dir) = file.parent() {
                std::fs::create_dir_all(dir)?;
            }
            std::fs::write(file, src)?;
        }
        std::fs::write(tmp.join(READY_MARK), tag)?;
        std::fs::create_dir_all(&root)?;
        if std::fs::rename(&tmp, &pkg).is_err() {
            let _ = std::fs::remove_dir_all(&tmp); // another process won the race
        }
    }
    Ok(root)
}

static INIT: OnceLock<Result<(), String>> = OnceLock::new();

/// Makes the venv, starts the embedded interpreter and puts the venv's site-packages and the
/// built-in package on sys.path (once per process).
pub fn init_python() -> Result<(), EnvError> {
    INIT.get_or_init(|| {
        let setup = || -> Result<(), EnvError> {
            let site = ensure_venv()?;
            let pkg_root = write_package(&venv_dir())?;
            Python::attach(|py| -> PyResult<()> {
                // `site.addsitedir` reads the venv's `.pth` files, so editable installs
                // (upstream's own instruction, and `setup upstream`'s) import with no flag;
                // what it adds goes in front, ahead of the interpreter's own site-packages.
                let sys = py.import("sys")?;
                let path = sys.getattr("path")?;
                let path = path.cast::<PyList>()?;
                let before: Vec<String> = path.extract()?;
                py.import("site")?
                    .call_method1("addsitedir", (site.to_string_lossy().as_ref(),))?;
                let after: Vec<String> = path.extract()?;
                let added: Vec<String> =
                    after.into_iter().filter(|p| !before.contains(p)).collect();
                for p in &added {
                    path.call_method1("remove", (p.as_str(),))?;
                }
                for p in added.iter().rev() {
                    path.insert(0, p.as_str())?;
                }
                path.insert(0, pkg_root.to_string_lossy().as_ref())?;
                Ok(())
            })
            .map_err(py_err)
        };
        setup().map_err(|e| e.to_string())
    })
    .clone()
    .map_err(EnvError::Setup)
}

/// Puts `module`'s extra directories (`--py-path`, a suite's `upstream_path`) in front of
/// `sys.path`, each once.
fn add_module_path(py: Python<'_>, module: &EnvModule) -> PyResult<()> {
    let path = py.import("sys")?.getattr("path")?;
    let path = path.cast::<PyList>()?;
    for p in &module.py_path {
        let p = p.to_string_lossy();
        if !path.contains(p.as_ref())? {
            path.insert(0, p.as_ref())?;
        }
    }
    Ok(())
}

/// Import `module` the way a worker does and check it has what episodes need (`make`; the
/// oracle is found per env): a wrong `--env-module` or a missing install is then one error
/// before the run, not one per episode.
pub fn probe_module(module: &EnvModule) -> Result<(), EnvError> {
    init_python()?;
    Python::attach(|py| -> PyResult<Result<(), String>> {
        add_module_path(py, module)?;
        let m = match py.import(module.module.as_str()) {
            Ok(m) => m,
            Err(e) => return Ok(Err(format!("cannot import it: {e}"))),
        };
        if !m.hasattr("make")? {
            return Ok(Err("it has no `make` (not a VIMA-Bench API)".into()));
        }
        Ok(Ok(()))
    })
    .map_err(py_err)?
    .map_err(|why| {
        EnvError::Setup(format!(
            "env module `{}` (module path {}): {why}{}",
            module.module,
            if module.py_path.is_empty() {
                "the venv's".to_string()
            } else {
                module
                    .py_path
                    .iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
                    + " and the venv's"
            },
            if module.module == UPSTREAM_MODULE {
                "; install upstream VIMA-Bench into the venv, or point --py-path (or a suite's \
                 upstream_path) at its source"
            } else {
                ""
            }
        ))
    })
}

/// The directory `module` imports from (its package directory), after [`init_python`].
pub fn module_dir(module: &str) -> Result<PathBuf, EnvError> {
    init_python()?;
    Python::attach(|py| -> PyResult<PathBuf> {
        let file: String = py.import(module)?.getattr("__file__")?.extract()?;
        let file = PathBuf::from(file);
        let dir = file.parent().map(Path::to_path_buf).unwrap_or(file);
        Ok(std::fs::canonicalize(&dir).unwrap_or(dir))
    })
    .map_err(py_err)
}

/// One env of a Python module with the VIMA-Bench API.
pub struct PyEnv {
    env: Py<PyAny>,
    /// The observation of the last reset or step (the oracle's argument).
    last_obs: Option<Py<PyAny>>,
    task: String,
}

impl PyEnv {
    /// `module.make(task, task_kwargs=<Level-1 kwargs>, modalities=["rgb", "segm"], seed)`.
    pub fn new(module: &EnvModule, task: &str, seed: u64) -> Result<Self, EnvError> {
        init_python()?;
        Python::attach(|py| -> PyResult<Self> {
            add_module_path(py, module)?;
            let m = py.import(module.module.as_str())?;
            let kwargs = PyDict::new(py);
            // Upstream's Level-1 kwargs: PARTITION_TO_SPECS["test"]["placement_generalization"].
            if let Ok(specs) = m.getattr("PARTITION_TO_SPECS") {
                if let Ok(k) = specs
                    .get_item("test")
                    .and_then(|s| s.get_item("placement_generalization"))
                    .and_then(|s| s.get_item(task))
                {
                    kwargs.set_item("task_kwargs", k)?;
                }
            }
            kwargs.set_item("modalities", vec!["rgb", "segm"])?;
            kwargs.set_item("seed", seed)?;
            let env = m.getattr("make")?.call((task,), Some(&kwargs))?;
            Ok(Self {
                env: env.unbind(),
                last_obs: None,
                task: task.to_string(),
            })
        })
        .map_err(py_err)
    }

    pub fn task(&self) -> &str {
        &self.task
    }

    /// Turns the camera renders on or off where the env supports it (the built-in simulator's
    /// `render_images`); an env without the attribute always renders.
    pub fn set_render(&mut self, on: bool) -> Result<(), EnvError> {
        Python::attach(|py| -> PyResult<()> {
            let env = self.env.bind(py);
            if env.hasattr("render_images")? {
                env.setattr("render_images", on)?;
            }
            Ok(())
        })
        .map_err(py_err)
    }

    pub fn close(&mut self) {
        Python::attach(|py| {
            let _ = self.env.bind(py).call_method0("close");
        });
    }
}

impl Drop for PyEnv {
    fn drop(&mut self) {
        self.close();
    }
}

fn shape_err(what: &str) -> impl Fn(PyErr) -> EnvError + '_ {
    move |e| EnvError::Shape(format!("{what}: {e}"))
}

/// Reads a CHW uint8 rgb image through a slice view (one memcpy, no per-element conversion).
fn read_rgb(a: &Bound<'_, PyAny>, what: &str) -> Result<Vec<u8>, EnvError> {
    let arr: PyReadonlyArray3<u8> = a
        .extract()
        .map_err(|e| EnvError::Shape(format!("{what}: {e}")))?;
    if arr.shape() != [3, IMG_H, IMG_W] {
        return Err(EnvError::Shape(format!("{what}: shape {:?}", arr.shape())));
    }
    match arr.as_slice() {
        Ok(s) => Ok(s.to_vec()),
        Err(_) => Ok(arr.as_array().iter().copied().collect()), // non-contiguous: copy by walk
    }
}

fn read_segm(a: &Bound<'_, PyAny>, what: &str) -> Result<Vec<u8>, EnvError> {
    let arr: PyReadonlyArray2<u8> = a
        .extract()
        .map_err(|e| EnvError::Shape(format!("{what}: {e}")))?;
    if arr.shape() != [IMG_H, IMG_W] {
        return Err(EnvError::Shape(format!("{what}: shape {:?}", arr.shape())));
    }
    match arr.as_slice() {
        Ok(s) => Ok(s.to_vec()),
        Err(_) => Ok(arr.as_array().iter().copied().collect()),
    }
}

fn read_views(d: &Bound<'_, PyAny>, what: &str, rgb: bool) -> Result<[Vec<u8>; 2], EnvError> {
    let mut out: [Vec<u8>; 2] = Default::default();
    for (i, v) in VIEWS.iter().enumerate() {
        let a = d.get_item(*v).map_err(shape_err(what))?;
        out[i] = if rgb {
            read_rgb(&a, &format!("{what}[{v}]"))?
        } else {
            read_segm(&a, &format!("{what}[{v}]"))?
        };
    }
    Ok(out)
}

fn read_obs(o: &Bound<'_, PyAny>) -> Result<Observation, EnvError> {
    let rgb = read_views(&o.get_item("rgb").map_err(shape_err("obs"))?, "rgb", true)?;
    let segm = read_views(
        &o.get_item("segm").map_err(shape_err("obs"))?,
        "segm",
        false,
    )?;
    let ee: i64 = o
        .get_item("ee")
        .and_then(|e| e.extract())
        .map_err(shape_err("obs[ee]"))?;
    Ok(Observation {
        rgb,
        segm,
        ee: ee as u8,
    })
}

fn read_obj_info(d: &Bound<'_, PyAny>) -> PyResult<ObjInfo> {
    Ok(ObjInfo {
        obj_id: d.get_item("obj_id")?.extract()?,
        obj_name: d.get_item("obj_name")?.extract()?,
        obj_color: d.get_item("obj_color")?.extract()?,
    })
}

fn read_assets(a: &Bound<'_, PyAny>) -> Result<BTreeMap<String, PromptAsset>, EnvError> {
    let d = a
        .cast::<PyDict>()
        .map_err(|e| EnvError::Shape(e.to_string()))?;
    let mut out = BTreeMap::new();
    for (k, v) in d.iter() {
        let name: String = k.extract().map_err(shape_err("asset name"))?;
        let rgb = read_views(&v.get_item("rgb").map_err(shape_err(&name))?, &name, true)?;
        let segm_d = v.get_item("segm").map_err(shape_err(&name))?;
        let segm = read_views(&segm_d, &name, false)?;
        let ty: String = v
            .get_item("placeholder_type")
            .and_then(|t| t.extract())
            .map_err(shape_err(&name))?;
        let info = segm_d.get_item("obj_info").map_err(shape_err(&name))?;
        let (placeholder_type, obj_info) = match ty.as_str() {
            "object" => (
                PlaceholderType::Object,
                vec![read_obj_info(&info).map_err(shape_err(&name))?],
            ),
            "scene" => {
                let mut v = Vec::new();
                for i in info.try_iter().map_err(shape_err(&name))? {
                    v.push(read_obj_info(&i.map_err(shape_err(&name))?).map_err(shape_err(&name))?);
                }
                (PlaceholderType::Scene, v)
            }
            t => return Err(EnvError::Shape(format!("{name}: placeholder_type {t:?}"))),
        };
        out.insert(
            name,
            PromptAsset {
                rgb,
                segm,
                placeholder_type,
                obj_info,
            },
        );
    }
    Ok(out)
}

fn read_meta(m: &Bound<'_, PyAny>) -> PyResult<MetaInfo> {
    let bounds = m.get_item("action_bounds")?;
    let low: Vec<f32> = bounds.get_item("low")?.call_method0("tolist")?.extract()?;
    let high: Vec<f32> = bounds.get_item("high")?.call_method0("tolist")?.extract()?;
    let mut obj_id_to_info = BTreeMap::new();
    let infos = m.get_item("obj_id_to_info")?;
    let infos = infos.cast::<PyDict>()?;
    for (k, v) in infos.iter() {
        let id: i64 = k.extract()?;
        obj_id_to_info.insert(
            id,
            ObjInfo {
                obj_id: id,
                obj_name: v.get_item("obj_name")?.extract()?,
                obj_color: v.get_item("texture_name")?.extract()?,
            },
        );
    }
    Ok(MetaInfo {
        end_effector_type: m.get_item("end_effector_type")?.extract()?,
        n_objects: m.get_item("n_objects")?.extract()?,
        action_low: [low[0], low[1]],
        action_high: [high[0], high[1]],
        obj_id_to_info,
        seed: m.get_item("seed")?.extract()?,
    })
}

fn action_to_py<'py>(py: Python<'py>, a: &Action) -> PyResult<Bound<'py, PyDict>> {
    let np = py.import("numpy")?;
    let f32t = np.getattr("float32")?;
    let d = PyDict::new(py);
    let arr = |v: &[f32]| np.getattr("array")?.call1((v.to_vec(), &f32t));
    d.set_item("pose0_position", arr(&a.pose0_position)?)?;
    d.set_item("pose0_rotation", arr(&a.pose0_rotation)?)?;
    d.set_item("pose1_position", arr(&a.pose1_position)?)?;
    d.set_item("pose1_rotation", arr(&a.pose1_rotation)?)?;
    Ok(d)
}

fn action_from_py(d: &Bound<'_, PyAny>) -> PyResult<Action> {
    let get = |k: &str| -> PyResult<Vec<f32>> {
        d.get_item(k)?
            .call_method1("astype", ("float32",))?
            .call_method0("tolist")?
            .extract()
    };
    let (p0, r0, p1, r1) = (
        get("pose0_position")?,
        get("pose0_rotation")?,
        get("pose1_position")?,
        get("pose1_rotation")?,
    );
    let bad = || pyo3::exceptions::PyValueError::new_err("oracle action has wrong lengths");
    Ok(Action {
        pose0_position: p0.try_into().map_err(|_| bad())?,
        pose0_rotation: r0.try_into().map_err(|_| bad())?,
        pose1_position: p1.try_into().map_err(|_| bad())?,
        pose1_rotation: r1.try_into().map_err(|_| bad())?,
    })
}

impl Oracle for PyEnv {
    fn oracle_action(&mut self, pick: crate::env::PickRule) -> Result<Option<Action>, EnvError> {
        Python::attach(|py| -> Result<Option<Action>, EnvError> {
            let env = self.env.bind(py);
            let obs = match &self.last_obs {
                Some(o) => o.bind(py).clone(),
                None => py.None().into_bound(py),
            };
            let a = env
                .getattr("task")
                .and_then(|t| t.call_method1("oracle", (env,)))
                .and_then(|o| {
                    let rule = match pick {
                        // The benchmark's own call, so upstream VIMA-Bench modules work unchanged.
                        crate::env::PickRule::Uniform => return o.call_method1("act", (obs,)),
                        crate::env::PickRule::Central => "central",
                        crate::env::PickRule::Canonical => "canonical",
                        crate::env::PickRule::Axis => "axis",
                    };
                    let kw = pyo3::types::PyDict::new(py);
                    kw.set_item("pick", rule)?;
                    o.call_method("act", (obs,), Some(&kw))
                })
                .map_err(py_err)?;
            if a.is_none() {
                return Ok(None);
            }
            action_from_py(&a).map(Some).map_err(py_err)
        })
    }
}

impl EpisodeEnv for PyEnv {
    fn reset(&mut self, seed: u64) -> Result<Reset, EnvError> {
        Python::attach(|py| -> Result<Reset, EnvError> {
            let env = self.env.bind(py);
            env.call_method1("seed", (seed,)).map_err(py_err)?;
            let obs = env.call_method0("reset").map_err(py_err)?;
            let prompt: String = env
                .getattr("prompt")
                .and_then(|p| p.extract())
                .map_err(py_err)?;
            let assets = read_assets(&env.getattr("prompt_assets").map_err(py_err)?)?;
            let meta = read_meta(&env.getattr("meta_info").map_err(py_err)?).map_err(py_err)?;
            let oracle_max_steps: u32 = env
                .getattr("task")
                .and_then(|t| t.getattr("oracle_max_steps"))
                .and_then(|n| n.extract())
                .map_err(py_err)?;
            let first = read_obs(&obs)?;
            self.last_obs = Some(obs.unbind());
            Ok(Reset {
                prompt,
                prompt_assets: assets,
                obs: first,
                meta,
                oracle_max_steps,
            })
        })
    }

    fn step(&mut self, action: Option<&Action>, skip_oracle: bool) -> Result<StepResult, EnvError> {
        Python::attach(|py| -> Result<StepResult, EnvError> {
            let env = self.env.bind(py);
            let kwargs = PyDict::new(py);
            kwargs
                .set_item("skip_oracle", skip_oracle)
                .map_err(py_err)?;
            let a = match action {
                Some(a) => action_to_py(py, a).map_err(py_err)?.into_any(),
                None => py.None().into_bound(py),
            };
            let out = env
                .call_method("step", (a,), Some(&kwargs))
                .map_err(py_err)?;
            let obs = out.get_item(0).map_err(py_err)?;
            let done: bool = out.get_item(2).and_then(|d| d.extract()).map_err(py_err)?;
            let info = out.get_item(3).map_err(py_err)?;
            let flag = |k: &str| -> Result<bool, EnvError> {
                info.get_item(k).and_then(|v| v.extract()).map_err(py_err)
            };
            let (success, failure) = (flag("success")?, flag("failure")?);
            let o = read_obs(&obs)?;
            self.last_obs = Some(obs.unbind());
            Ok(StepResult {
                obs: o,
                done,
                success,
                failure,
            })
        })
    }
}
