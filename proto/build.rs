use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // protoc comes from crates.io (protoc-bin-vendored) so that a fresh machine needs no apt step;
    // an explicitly set PROTOC still wins.
    if std::env::var_os("PROTOC").is_none() {
        std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    }
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure().file_descriptor_set_path(out_dir.join("gpmpc_descriptor.bin")).compile_protos(&["gpmpc/v1/planner.proto"], &["."])?;
    println!("cargo:rerun-if-changed=gpmpc/v1/planner.proto");
    Ok(())
}
