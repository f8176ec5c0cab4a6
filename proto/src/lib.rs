//! Generated gRPC code for the SafePicking services (`proto/*.proto`).

/// `safepicking.replay.v1`: the replay service.
pub mod replay {
    tonic::include_proto!("safepicking.replay.v1");
}

/// Encoded file descriptors, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("descriptor");
