//! The `gpmpc` CLI's argument handling, without a server. (Being an integration test of this
//! package also makes `cargo test --workspace` build the binary that `tests/tests/cli.rs` runs
//! against a real server.)

use std::process::Command;

#[test]
fn usage_lists_the_subcommands_and_bad_arguments_are_refused() {
    let gpmpc = env!("CARGO_BIN_EXE_gpmpc");
    let out = Command::new(gpmpc).arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for sub in ["sessions", "status", "plan", "load"] {
        assert!(help.contains(sub), "{help}");
    }
    let out = Command::new(gpmpc).args(["load", "--session", "s", "--duration", "ten seconds"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
}
