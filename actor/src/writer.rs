//! Where an actor's steps go: the replay service over gRPC (any host) or
//! iceoryx2 shared memory (same host).

use replay::grpc::client::{BlockingClient, ClientConfig};
use replay::shm::{ShmConfig, ShmWriter};
use replay::table::InsertStep;

/// The replay writer role (Acme's Adder): stores steps, in order.
pub trait ReplayWriter {
    /// Sends `steps`; returns how many the service refused (bad or out of
    /// order; they are logged by the service). An error means none can be
    /// known stored and the caller should retry later.
    fn insert(&mut self, steps: &[InsertStep]) -> Result<usize, replay::ReplayError>;
}

/// Over gRPC, with the client's reconnect and backoff.
pub struct GrpcWriter {
    addr: String,
    cfg: ClientConfig,
    client: Option<BlockingClient>,
}

impl GrpcWriter {
    /// Connects lazily, at the first insert.
    pub fn new(addr: String, cfg: ClientConfig) -> Self {
        Self {
            addr,
            cfg,
            client: None,
        }
    }
}

impl ReplayWriter for GrpcWriter {
    fn insert(&mut self, steps: &[InsertStep]) -> Result<usize, replay::ReplayError> {
        if self.client.is_none() {
            self.client = Some(BlockingClient::connect(&self.addr, self.cfg.clone())?);
        }
        let c = self.client.as_mut().expect("connected");
        match c.insert(steps) {
            Ok(out) => {
                let refused: Vec<&String> = out.iter().filter_map(|r| r.as_ref().err()).collect();
                if let Some(first) = refused.first() {
                    tracing::warn!(n = refused.len(), first = %first, "replay refused steps");
                }
                Ok(refused.len())
            }
            Err(e) => {
                self.client = None;
                Err(e)
            }
        }
    }
}

/// Over iceoryx2 shared memory (the service must run on this host).
pub struct ShmReplayWriter {
    w: ShmWriter,
}

impl ShmReplayWriter {
    pub fn connect(cfg: &ShmConfig) -> Result<Self, replay::ReplayError> {
        Ok(Self {
            w: ShmWriter::connect(cfg)?,
        })
    }
}

impl ReplayWriter for ShmReplayWriter {
    fn insert(&mut self, steps: &[InsertStep]) -> Result<usize, replay::ReplayError> {
        for s in steps {
            self.w.insert(s)?;
        }
        // Refusals on this path are counted by the service.
        Ok(0)
    }
}
