//! The `gpmpc-server` binary's command line. (Being an integration test of this package also
//! makes `cargo test --workspace` build the binary that the end-to-end tests in `tests/` start.)

use std::process::Command;

fn server() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gpmpc-server"))
}

#[test]
fn a_malformed_config_file_is_refused_naming_the_key() {
    let dir = std::env::temp_dir().join(format!("gpmpc-server-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("bad.toml");
    std::fs::write(&path, "plan_threads = 2\n[limits]\nmax_sesions = 3\n").unwrap();
    let out = server().arg("--config").arg(&path).output().unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("max_sesions") && err.contains("bad.toml"), "{err}");
}

#[test]
fn a_missing_config_file_and_bad_flags_are_refused() {
    let out = server().args(["--config", "/nonexistent/gpmpc.toml"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/gpmpc.toml"));
    let out = server().args(["--listen", "not-an-address"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "clap's usage error");
    let out = server().args(["--plan-threads", "0", "--listen", "127.0.0.1:0"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--plan-threads"));
}
