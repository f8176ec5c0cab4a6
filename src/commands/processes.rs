//! The fleet's processes on their own (`safepicking learner`, `actor`,
//! `evaluator`): what `train` starts, for deployments.

use anyhow::Result;
use clap::Args;

use crate::commands::common::*;

/// `safepicking learner`.
#[derive(Args)]
pub(crate) struct LearnerArgs {
    #[command(flatten)]
    pub(crate) experiment: ExperimentArgs,
    /// The replay service (`http://host:port`).
    #[arg(long, env = "SAFEPICKING_REPLAY")]
    pub(crate) replay: String,
    /// Override `params_listen` (the parameter source's address).
    #[arg(long, env = "SAFEPICKING_PARAMS_LISTEN")]
    pub(crate) params_listen: Option<String>,
    /// Override `metrics_listen` ("" turns metrics off).
    #[arg(long, env = "SAFEPICKING_METRICS_LISTEN")]
    pub(crate) metrics_listen: Option<String>,
}

/// `safepicking actor`.
#[derive(Args)]
pub(crate) struct ActorArgs {
    #[command(flatten)]
    pub(crate) experiment: ExperimentArgs,
    /// Actor number (seeds its exploration); `auto` derives one from the
    /// host name, for replicas that share one command line.
    #[arg(long, env = "SAFEPICKING_ACTOR_ID")]
    pub(crate) id: String,
    /// The replay service (`http://host:port`; unused with the shm transport).
    #[arg(long, env = "SAFEPICKING_REPLAY")]
    pub(crate) replay: String,
    /// The learner's parameter source (`http://host:port`).
    #[arg(long, env = "SAFEPICKING_PARAMS")]
    pub(crate) params: String,
    /// Override `actor_metrics_listen` ("" turns metrics off).
    #[arg(long, env = "SAFEPICKING_ACTOR_METRICS_LISTEN")]
    pub(crate) metrics_listen: Option<String>,
    /// Exit when the parent process dies (the launcher sets this).
    #[arg(long, hide = true)]
    pub(crate) die_with_parent: bool,
}

/// `safepicking evaluator`.
#[derive(Args)]
pub(crate) struct EvaluatorArgs {
    #[command(flatten)]
    pub(crate) experiment: ExperimentArgs,
    /// The learner's parameter source (`http://host:port`).
    #[arg(long, env = "SAFEPICKING_PARAMS")]
    pub(crate) params: String,
    /// Prometheus metrics address ("" to turn off).
    #[arg(
        long,
        env = "SAFEPICKING_EVAL_METRICS_LISTEN",
        default_value = "127.0.0.1:9103"
    )]
    pub(crate) metrics_listen: String,
}

pub(crate) fn run_learner(a: LearnerArgs) -> Result<()> {
    let mut cfg = a.experiment.load()?;
    if let Some(l) = a.params_listen {
        cfg.params_listen = l;
    }
    if let Some(l) = a.metrics_listen {
        cfg.metrics_listen = l;
    }
    install_stop_handlers()?;
    let st = fleet::learner_process(&cfg, &a.replay, &STOP)?;
    eprintln!("learner stopped at iteration {}", st.iteration);
    Ok(())
}

pub(crate) fn run_actor(a: ActorArgs) -> Result<()> {
    let mut cfg = a.experiment.load()?;
    if let Some(l) = a.metrics_listen {
        cfg.actor_metrics_listen = l;
    }
    cfg.validate()?;
    let id = actor_id(&a.id)?;
    install_stop_handlers()?;
    if a.die_with_parent {
        // An actor never outlives its launcher (even one killed with SIGKILL).
        die_with_parent_process()?;
    }
    fleet::actor_process(&cfg, id, &a.replay, &a.params, &STOP)?;
    Ok(())
}

pub(crate) fn run_evaluator(a: EvaluatorArgs) -> Result<()> {
    let cfg = a.experiment.load()?;
    cfg.validate()?;
    install_stop_handlers()?;
    fleet::evaluator_process(&cfg, &a.params, &a.metrics_listen, &STOP)?;
    Ok(())
}
