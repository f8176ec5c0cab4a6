fn main() -> Result<(), Box<dyn std::error::Error>> {
    // protoc comes from a crates.io package: nothing to install by hand.
    std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        // Byte fields as `bytes::Bytes`: received heightmaps are slices of
        // the receive buffer, not copies.
        .bytes(".")
        .file_descriptor_set_path(out.join("descriptor.bin"))
        .compile_protos(&["replay.proto", "policy.proto"], &["."])?;
    println!("cargo:rerun-if-changed=replay.proto");
    println!("cargo:rerun-if-changed=policy.proto");
    Ok(())
}
