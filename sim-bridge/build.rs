//! The sim-bridge binaries load libmujoco from `<repo>/.deps/mujoco` (gpmpc-envs' build script
//! installs it there; the search path comes from that crate, but an rpath must be set by each
//! package that links binaries).
fn main() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let lib_dir = root.canonicalize().unwrap().join(".deps/mujoco");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
}
