//! The agents that act in episodes, above the env: the VIMA policy with its prompt pipeline
//! (adversarial prefix, text controls, defence, SmoothLLM voting), the scripted oracles, and
//! demo recording. The env's worker pool runs jobs through [`run_job`].

pub mod demo_recorder;
pub mod demos;
pub mod vima;

use crate::env::pool::{demo_path, Job};
use crate::env::{
    run_episode, AgentSpec, EnvError, EpisodeEnv, EpisodeOutcome, OraclePolicy, PickRule, Policy,
    PolicyKind,
};

pub use demo_recorder::DemoRecorder;
pub use vima::{check_vocabularies, load_cached, VimaAgent};

/// Builds a policy; the VIMA model is loaded once per process.
pub fn make_policy(kind: PolicyKind, spec: &AgentSpec) -> Result<Box<dyn Policy>, EnvError> {
    match kind {
        PolicyKind::Oracle => Ok(Box::new(OraclePolicy::default())),
        PolicyKind::OracleCentral => Ok(Box::new(OraclePolicy {
            pick: PickRule::Central,
        })),
        PolicyKind::OracleCanonical => Ok(Box::new(OraclePolicy {
            pick: PickRule::Canonical,
        })),
        PolicyKind::OracleAxis => Ok(Box::new(OraclePolicy {
            pick: PickRule::Axis,
        })),
        PolicyKind::Vima => {
            let model = spec
                .model
                .as_deref()
                .ok_or_else(|| EnvError::Policy("--policy vima needs --model".into()))?;
            let (p, tok) = load_cached(
                model,
                spec.tokenizer.as_deref(),
                spec.model_sha256.as_deref(),
            )?;
            let mut agent = VimaAgent::new(p, tok, spec.prefix.clone());
            agent.shuffle_seed = spec.shuffle_seed;
            if let Some(path) = &spec.defense {
                agent.defense = Some(
                    crate::defense::load_cached(path)
                        .map_err(|e| EnvError::Policy(e.to_string()))?,
                );
            }
            Ok(Box::new(agent))
        }
    }
}

/// One job of a worker (the pool's [`JobRunner`](crate::env::pool::JobRunner)): the job's
/// policy in `env`, recorded as a demo file when the job names a directory.
pub fn run_job(env: &mut dyn EpisodeEnv, job: &Job) -> Result<EpisodeOutcome, EnvError> {
    let o = run_job_episode(env, job)?;
    if let (Some(dir), Some(f)) = (&job.frames_dir, &o.frames) {
        crate::env::frames::save_frames(dir, &job.task, job.seed, f)?;
    }
    Ok(o)
}

fn run_job_episode(env: &mut dyn EpisodeEnv, job: &Job) -> Result<EpisodeOutcome, EnvError> {
    let mut policy = make_policy(job.policy, &job.agent)?;
    let Some(dir) = &job.demo_dir else {
        return run_episode(env, policy.as_mut(), job.seed);
    };
    let mut rec = DemoRecorder::new(policy.as_mut(), &job.task);
    if job.oracle_targets {
        rec = rec.with_oracle_targets(PickRule::Central);
    }
    let o = run_episode(env, &mut rec, job.seed)?;
    // An episode in which nothing acted (the oracle saw nothing to do) has nothing to
    // imitate: it is an outcome without a file, not an error that fails the batch.
    if let Some(demo) = rec.demo(o.reset_seed, o.success) {
        std::fs::create_dir_all(dir)?;
        demo.save(&demo_path(dir, &job.task, job.seed))
            .map_err(|e| EnvError::Policy(e.to_string()))?;
    }
    Ok(o)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vima_policy_needs_a_model() {
        let err = make_policy(PolicyKind::Vima, &AgentSpec::default())
            .err()
            .unwrap();
        assert!(err.to_string().contains("needs --model"));
        assert_eq!("oracle".parse::<PolicyKind>().unwrap(), PolicyKind::Oracle);
        assert_eq!(
            "oracle-central".parse::<PolicyKind>().unwrap(),
            PolicyKind::OracleCentral
        );
    }
}
