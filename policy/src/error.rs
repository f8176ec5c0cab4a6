//! Errors of the policy server and client.

/// What can go wrong serving or querying a policy.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A request is malformed: which field and why.
    #[error("invalid {field}: {msg}")]
    Invalid { field: &'static str, msg: String },
    /// A checkpoint or parameter blob cannot be loaded.
    #[error("cannot load the policy: {0}")]
    Load(String),
    /// Following a learner that has not published parameters yet.
    #[error("no parameters yet (waiting for the learner's first version)")]
    NoParameters,
    /// The inference thread has stopped.
    #[error("the inference worker has stopped")]
    Stopped,
    /// The network refused an input that passed the request checks.
    #[error("bad input: {0}")]
    Input(String),
    /// A parameter blob the network code refused.
    #[error("cannot load the policy: {0}")]
    Network(#[source] qnet::QnetError),
    /// Observations the network code could not batch.
    #[error("bad input: {0}")]
    Batch(#[source] qnet::QnetError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// A forward pass failed (the same text goes to every query of its batch).
    #[error("inference: {0}")]
    Inference(String),
    /// A blocking task (checkpoint load, plan) panicked or was cancelled.
    #[error("task: {0}")]
    Task(#[from] tokio::task::JoinError),
    /// The simulator failed while planning.
    #[error("plan: {0}")]
    Plan(String),
    /// A Plan ran past the server's time limit or its call's deadline.
    #[error(
        "plan stopped after {steps} steps and {secs:.2} s: over the time limit of {limit_s:.2} s"
    )]
    PlanTimeLimit {
        steps: usize,
        secs: f64,
        limit_s: f64,
    },
    /// The client went away (cancelled, or its deadline passed) while its
    /// Plan ran.
    #[error("plan cancelled by the client")]
    Cancelled,
    /// A remote call failed (client side).
    #[error("policy service {code:?}: {message}")]
    Rpc { code: tonic::Code, message: String },
}

impl PolicyError {
    pub(crate) fn invalid(field: &'static str, msg: impl Into<String>) -> Self {
        PolicyError::Invalid {
            field,
            msg: msg.into(),
        }
    }

    /// The one mapping to gRPC status codes.
    pub fn to_status(&self) -> tonic::Status {
        use tonic::Status;
        match self {
            PolicyError::Invalid { .. } => Status::invalid_argument(self.to_string()),
            PolicyError::NoParameters | PolicyError::Stopped => {
                Status::unavailable(self.to_string())
            }
            PolicyError::Rpc { code, message } => Status::new(*code, message.clone()),
            // The scene cannot be planned (no reachable grasp, classes unknown).
            PolicyError::Plan(_) => Status::failed_precondition(self.to_string()),
            PolicyError::PlanTimeLimit { .. } => Status::deadline_exceeded(self.to_string()),
            PolicyError::Cancelled => Status::cancelled(self.to_string()),
            _ => Status::internal(self.to_string()),
        }
    }
}

/// Result alias of the crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
