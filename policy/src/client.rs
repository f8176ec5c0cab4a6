//! A blocking client for Rust robot code (it owns a small tokio runtime).

use proto::policy as pb;
use proto::policy::policy_client::PolicyClient as RawClient;
use replay::grpc::client::ClientTls;
use tonic::transport::{Channel, Endpoint};

use crate::error::{PolicyError, Result};

fn rpc(s: tonic::Status) -> PolicyError {
    PolicyError::Rpc {
        code: s.code(),
        message: s.message().to_string(),
    }
}

/// The wire form of a simulator observation.
pub fn observation_to_proto(o: &sim::Observation) -> proto::replay::Observation {
    replay::grpc::convert::observation_to_proto(&replay::PackedObservation::pack(o))
}

/// A blocking policy client. Not `Sync`; one per thread.
pub struct PolicyClient {
    rt: tokio::runtime::Runtime,
    client: RawClient<Channel>,
    token: Option<String>,
}

impl PolicyClient {
    /// Connects to `addr` (`http://` or, with `tls`, `https://host:port`).
    pub fn connect(addr: &str, token: Option<String>, tls: Option<ClientTls>) -> Result<Self> {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .map_err(|e| PolicyError::Load(format!("tokio runtime: {e}")))?;
        let bad = |m: String| PolicyError::invalid("address", m);
        let mut endpoint = Endpoint::from_shared(addr.to_string())
            .map_err(|e| bad(format!("{addr}: {e}")))?
            .tcp_nodelay(true);
        if let Some(t) = tls {
            let mut c = tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(t.ca_pem));
            if let Some(d) = t.domain {
                c = c.domain_name(d);
            }
            endpoint = endpoint.tls_config(c).map_err(|e| bad(e.to_string()))?;
        }
        let ch = rt
            .block_on(endpoint.connect())
            .map_err(|e| PolicyError::Rpc {
                code: tonic::Code::Unavailable,
                message: format!("cannot connect to {addr}: {e}"),
            })?;
        Ok(Self {
            rt,
            client: RawClient::new(ch).max_decoding_message_size(64 << 20),
            token,
        })
    }

    fn req<T>(&self, msg: T) -> tonic::Request<T> {
        let mut r = tonic::Request::new(msg);
        if let Some(t) = &self.token {
            if let Ok(v) = format!("Bearer {t}").parse() {
                r.metadata_mut().insert("authorization", v);
            }
        }
        r
    }

    /// The policy's choice for `obs` among `valid` actions (all when empty).
    pub fn act(
        &mut self,
        obs: &sim::Observation,
        valid: &[u32],
        q_values: bool,
    ) -> Result<pb::ActResponse> {
        self.act_raw(pb::ActRequest {
            observation: Some(observation_to_proto(obs)),
            valid_actions: valid.to_vec(),
            return_q_values: q_values,
        })
    }

    /// Act with a request built by the caller.
    pub fn act_raw(&mut self, r: pb::ActRequest) -> Result<pb::ActResponse> {
        let req = self.req(r);
        let mut c = self.client.clone();
        Ok(self.rt.block_on(c.act(req)).map_err(rpc)?.into_inner())
    }

    /// A whole trajectory from a scene.
    pub fn plan(&mut self, r: pb::PlanRequest) -> Result<pb::PlanResponse> {
        let req = self.req(r);
        let mut c = self.client.clone();
        Ok(self.rt.block_on(c.plan(req)).map_err(rpc)?.into_inner())
    }

    /// What the server serves.
    pub fn info(&mut self) -> Result<pb::InfoResponse> {
        let req = self.req(pb::InfoRequest {});
        let mut c = self.client.clone();
        Ok(self.rt.block_on(c.info(req)).map_err(rpc)?.into_inner())
    }
}
