//! The replay service over gRPC (tonic): the server and a client library.
//! Message order on the streams is documented in `proto/replay.proto`.

pub mod client;
pub mod convert;
pub mod runner;
pub mod server;

use tonic::Status;

use crate::error::ReplayError;

/// The one mapping from replay errors to gRPC status codes.
pub fn to_status(e: &ReplayError) -> Status {
    match e {
        ReplayError::Invalid { .. } => Status::invalid_argument(e.to_string()),
        ReplayError::Timeout { .. } => Status::deadline_exceeded(e.to_string()),
        ReplayError::Closed => Status::unavailable(e.to_string()),
        ReplayError::Cancelled => Status::cancelled(e.to_string()),
        ReplayError::Config(_) => Status::failed_precondition(e.to_string()),
        ReplayError::Checkpoint { .. }
        | ReplayError::Io { .. }
        | ReplayError::Shm(_)
        | ReplayError::Task(_) => Status::internal(e.to_string()),
        ReplayError::ShmUndelivered(_) => Status::unavailable(e.to_string()),
        ReplayError::Rpc { code, message } => Status::new(*code, message.clone()),
    }
}
