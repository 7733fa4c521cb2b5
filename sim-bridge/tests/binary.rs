//! The `sim-bridge` command line, without a server. (Being an integration test of this package
//! also makes `cargo test --workspace` build the binary that `tests/tests/sim_bridge.rs` runs.)

use std::process::Command;

#[test]
fn an_unknown_env_is_refused_listing_the_known_ones() {
    let out = Command::new(env!("CARGO_BIN_EXE_sim-bridge")).args(["run", "--env", "Nope-v0", "--episodes", "1"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("Nope-v0") && err.contains("Pendulum-v1"), "{err}");
}
