//! Generated gRPC code for the SafePicking services (`proto/*.proto`).

/// The generated packages, nested as their names are (policy messages refer
/// to replay ones by relative path).
pub mod safepicking {
    pub mod replay {
        /// `safepicking.replay.v1`: the replay service.
        pub mod v1 {
            tonic::include_proto!("safepicking.replay.v1");
        }
    }
    pub mod policy {
        /// `safepicking.policy.v1`: the policy and parameter services.
        pub mod v1 {
            tonic::include_proto!("safepicking.policy.v1");
        }
    }
}

/// `safepicking.replay.v1`: the replay service.
pub use safepicking::replay::v1 as replay;

/// `safepicking.policy.v1`: the policy and parameter services.
pub use safepicking::policy::v1 as policy;

/// Encoded file descriptors, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("descriptor");
