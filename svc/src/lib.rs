//! Service plumbing shared by the project's processes.
//!
//! - [`telemetry`]: the process's `metrics` recorder (Prometheus text through
//!   `metrics-exporter-prometheus`), its HTTP admin endpoint (`/metrics`,
//!   `/live`, `/ready`, served by hyper on a listener the caller binds) and
//!   an HTTP GET for probes and tests.
//! - [`grpc`]: the gRPC server builder (health, reflection, TLS, bearer
//!   token, graceful shutdown with a grace period).
//! - [`retry`]: the clients' retry policy (exponential backoff).
//!
//! Libraries record with `metrics::counter!` / `gauge!` / `histogram!`
//! where things happen; a process calls [`telemetry::install`] once, before
//! anything is recorded, and serves [`telemetry::serve`].

pub mod grpc;
pub mod retry;
pub mod telemetry;
