//! The SafePicking policy server: robot code asks a trained policy what to
//! do over gRPC (`proto/policy.proto`). The server loads a learner
//! checkpoint or follows a learner's parameter stream ([`params`]), batches
//! concurrent Act queries into one forward pass on an inference thread, and
//! swaps parameter versions between batches.
//!
//! ```no_run
//! # async fn demo(listener: tokio::net::TcpListener, cfg: policy::server::PolicyConfig) -> anyhow_free::Result {
//! let (net, version) = policy::model::load_checkpoint("run/ckpt".as_ref(), tch::Device::Cpu)?;
//! let worker = policy::model::Worker::start(Some(net), version, "run/ckpt".into(), 32, tch::Device::Cpu);
//! let service = policy::server::PolicyService::new(worker, cfg);
//! policy::server::serve(service, listener, std::future::pending()).await?;
//! # Ok(()) }
//! # mod anyhow_free { pub type Result = std::result::Result<(), Box<dyn std::error::Error>>; }
//! ```

pub mod client;
pub mod error;
pub mod model;
pub mod run;
pub mod server;
pub mod telemetry;

pub use error::{PolicyError, Result};
