//! The trunkcal public API, package `trunkcal.v1`, generated from
//! `proto/trunkcal/v1/*.proto`.

#[allow(
    missing_debug_implementations,
    unreachable_pub,
    clippy::all,
    clippy::pedantic,
    rust_2018_idioms
)]
pub mod v1 {
    tonic::include_proto!("trunkcal.v1");
}

/// The encoded file descriptor set, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    tonic::include_file_descriptor_set!("trunkcal_v1_descriptor");

pub mod wire;
