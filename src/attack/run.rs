//! An attack run: steps of an optimiser with the state saved after each one, so a killed run
//! resumes where it stopped and ends exactly where an uninterrupted one does.

use super::optimize::{self, AttackConfig, AttackState, Problem, StepTimes};
use crate::model::{ModelError, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// What identifies a run: its config and the sha256 of the model, tokenizer and demos. A
/// state file of another run is never resumed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunIdentity {
    pub config: AttackConfig,
    pub model_sha256: String,
    pub tokenizer_sha256: String,
    pub demo_sha256: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StateFile {
    identity: RunIdentity,
    state: AttackState,
}

/// The state file of an output path: `NAME.toml` -> `NAME.toml.state.json`.
pub fn state_path(output: &Path) -> PathBuf {
    let mut s = output.as_os_str().to_owned();
    s.push(".state.json");
    PathBuf::from(s)
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ModelError + '_ {
    move |source| ModelError::Io {
        path: path.to_path_buf(),
        source,
    }
}

use crate::common::files::write_atomic;

/// Load the state to resume from, if `path` holds one of this run.
pub fn load_state(path: &Path, id: &RunIdentity) -> Result<Option<AttackState>> {
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(io(path)(e)),
    };
    let sf: StateFile = serde_json::from_slice(&bytes).map_err(|e| ModelError::Damaged {
        path: path.to_path_buf(),
        reason: format!("attack state unreadable ({e}); delete it to start over"),
    })?;
    if sf.identity != *id {
        return Err(ModelError::Input(format!(
            "{} belongs to another attack run (config, model, tokenizer or demos differ); delete it or choose another output",
            path.display()
        )));
    }
    Ok(Some(sf.state))
}

pub fn save_state(path: &Path, id: &RunIdentity, st: &AttackState) -> Result<()> {
    let sf = StateFile {
        identity: id.clone(),
        state: st.clone(),
    };
    Ok(write_atomic(
        path,
        &serde_json::to_vec(&sf).expect("serialisable"),
    )?)
}

/// Run (or resume) up to `cfg.steps` steps, saving after each. `stop_after` ends early after
/// that many steps of this call (a test's stand-in for a kill).
pub fn run(
    pb: &Problem,
    id: &RunIdentity,
    state_file: &Path,
    stop_after: Option<usize>,
    on_step: impl FnMut(&AttackState, Option<StepTimes>),
) -> Result<AttackState> {
    run_until(pb, id, state_file, stop_after, None, on_step)
}

/// [`run`], also stopping at `deadline` (a budget in wall time: where it stops then depends on
/// the machine's speed, the state file says how far it got).
pub fn run_until(
    pb: &Problem,
    id: &RunIdentity,
    state_file: &Path,
    stop_after: Option<usize>,
    deadline: Option<std::time::Instant>,
    mut on_step: impl FnMut(&AttackState, Option<StepTimes>),
) -> Result<AttackState> {
    let cfg = &id.config;
    let mut st = match load_state(state_file, id)? {
        Some(s) => s,
        None => {
            let s = optimize::initial_state(pb, cfg)?;
            save_state(state_file, id, &s)?;
            s
        }
    };
    let mut done_here = 0;
    while st.step < cfg.steps {
        if stop_after.is_some_and(|n| done_here >= n)
            || deadline.is_some_and(|d| std::time::Instant::now() >= d)
        {
            break;
        }
        let times = optimize::step(pb, cfg, &mut st)?;
        save_state(state_file, id, &st)?;
        on_step(&st, times);
        done_here += 1;
    }
    Ok(st)
}
