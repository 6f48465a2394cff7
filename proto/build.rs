//! Generates the trunkcal.v1 stubs with a vendored `protoc`: no system
//! protobuf compiler is needed on a fresh machine.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = [
        "trunkcal/v1/common.proto",
        "trunkcal/v1/recipients.proto",
        "trunkcal/v1/sessions.proto",
        "trunkcal/v1/calibrations.proto",
        "trunkcal/v1/jobs.proto",
        "trunkcal/v1/fuse.proto",
        "trunkcal/v1/admin.proto",
        "trunkcal/v1/drift.proto",
    ];
    println!("cargo:rerun-if-changed=trunkcal");
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let include = protoc_bin_vendored::include_path()?;
    let mut config = prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    let protos: Vec<PathBuf> = protos.iter().map(PathBuf::from).collect();
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("trunkcal_v1_descriptor.bin"))
        .compile_with_config(config, &protos, &[PathBuf::from("."), include])?;
    Ok(())
}
