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

/// `rollout` replays an action file: one reset line, one line per step with qpos/qvel for a
/// MuJoCo env, truncation at Reacher's 50-step limit followed by an unseeded reset, and the
/// same numbers the library env gives for the same seed and actions.
#[test]
fn rollout_replays_actions_through_the_env() {
    let dir = std::env::temp_dir().join(format!("sim-rollout-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let actions: Vec<[f32; 2]> = (0..55).map(|t| [((t as f32) * 0.37).sin() * 3.0, -0.5]).collect();
    let text: String = actions.iter().map(|a| format!("[{}, {}]\n", a[0], a[1])).collect();
    std::fs::write(dir.join("a.jsonl"), text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sim-bridge"))
        .args(["rollout", "--env", "Reacher-v5", "--seed", "9", "--actions"])
        .arg(dir.join("a.jsonl"))
        .arg("--out")
        .arg(dir.join("o.jsonl"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("o.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 1 + 50 + 1 + 5);
    assert!(lines[0]["reset"].is_array() && lines[0]["qpos"].as_array().unwrap().len() == 4);
    assert_eq!(lines[50]["truncated"], true);
    assert_eq!(lines[49]["truncated"], false);
    assert_eq!(lines[51]["episode"], 1);
    assert!(lines[51]["reset"].is_array());

    let mut env = gpmpc_envs::make("Reacher-v5").unwrap();
    let f = |v: &serde_json::Value| -> Vec<f64> { v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect() };
    // serde_json prints the shortest round-trip decimal, but its parser is not correctly
    // rounded (off by an ulp now and then), so compare to 1e-15 relative here.
    let close = |got: &[f64], want: &[f64], what: &str| {
        assert_eq!(got.len(), want.len(), "{what}");
        for (x, y) in got.iter().zip(want) {
            assert!((x - y).abs() <= 1e-15 * y.abs().max(1.0), "{what}: {x} vs {y}");
        }
    };
    close(&f(&lines[0]["reset"]), &env.reset(Some(9)), "reset");
    for (t, a) in actions.iter().take(50).enumerate() {
        let r = env.step(a);
        close(&f(&lines[1 + t]["obs"]), &r.observation, &format!("obs at t {t}"));
        close(&[lines[1 + t]["reward"].as_f64().unwrap()], &[r.reward], &format!("reward at t {t}"));
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn rollout_refuses_a_bad_action_line_naming_it() {
    let dir = std::env::temp_dir().join(format!("sim-rollout-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("a.jsonl"), "[0.1, 0.2]\n[0.3]\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sim-bridge"))
        .args(["rollout", "--env", "Reacher-v5", "--actions"])
        .arg(dir.join("a.jsonl"))
        .arg("--out")
        .arg(dir.join("o.jsonl"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 2") && err.contains("takes 2"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The table in results/README.md is what `sim-bridge results-table` computes from the
/// committed CSVs: regenerating it into a copy changes nothing.
#[test]
fn the_results_table_in_the_readme_is_generated_from_the_csvs() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let readme = root.join("results/README.md");
    let copy = std::env::temp_dir().join(format!("results-readme-{}.md", std::process::id()));
    std::fs::copy(&readme, &copy).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_sim-bridge"))
        .args(["results-table", "--results"])
        .arg(root.join("results"))
        .arg("--reference-dir")
        .arg(root.join("reference/curves"))
        .arg("--readme")
        .arg(&copy)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let regenerated = std::fs::read_to_string(&copy).unwrap();
    let _ = std::fs::remove_file(&copy);
    assert!(regenerated.contains("| Pendulum-v1 | NA | same-seed | 1, 2, 3, 4, 5 |"), "{regenerated}");
    // The goals' cells are the reference's best per task, as its shipped curves give them.
    for goal in [
        "| Pendulum-v1 | -287.26 (Matern, 5 seeds) |",
        "| Reacher-v5 | -5.94 (RBF, 5 seeds) |",
        "| Pusher-v5 | -44.70 (NA, 5 seeds) |",
        "| Swimmer-v5 | 87.08 (NA, 5 seeds) |",
        "| HalfCheetah-v5 | 2066.22 (NA, 5 seeds) |",
    ] {
        assert!(regenerated.contains(goal), "{goal}: {regenerated}");
    }
    assert_eq!(regenerated, std::fs::read_to_string(&readme).unwrap(), "results/README.md is stale: run `sim-bridge results-table --readme results/README.md`");
}
