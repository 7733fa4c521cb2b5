//! Generated gRPC types and stubs for the `gpmpc.v1` API (`gpmpc/v1/planner.proto`).

pub mod v1 {
    tonic::include_proto!("gpmpc.v1");

    /// Encoded descriptor set, for gRPC server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("gpmpc_descriptor");
}
