//! `sim-bridge run` end to end: the real binary stepping Pendulum-v1 with an embedded server
//! or against a separately started `gpmpc-server`, with a small agent from a config file in
//! the format of configs/Pendulum-v1.toml.

mod common;

use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use common::{run_bounded, text, ServerProcess, TempDir};
use gpmpc_client::proto;

/// Bound of one sim-bridge run (2 episodes of a small agent take seconds).
const RUN_TIMEOUT: Duration = Duration::from_secs(50);

/// A small Pendulum-v1 run: 2 episodes, one of seeding and one of planning, lockstep.
fn small_run() -> String {
    format!("[run]\nepisodes = 2\naction_repeat = 1\n\n{}", common::small_agent_toml("lockstep"))
}

const HEADER: &str = "episode,step,env_step,total_time,episode_reward,num_inducing_points,protocol,mlp_state_mse_1,mlp_reward_mse_1,mlp_state_mse_h,mlp_reward_mse_h,corrected_state_mse_1,corrected_reward_mse_1,corrected_state_mse_h,corrected_reward_mse_h";

/// Runs `sim-bridge run --env Pendulum-v1 --episodes 2 --seed 3` with the config `config`,
/// writing `run.csv` and `run.png` into `dir`, plus `extra` arguments.
fn sim_bridge(dir: &Path, config: &str, extra: &[&str]) -> Output {
    sim_bridge_seed(dir, config, 3, extra)
}

fn sim_bridge_seed(dir: &Path, config: &str, seed: u64, extra: &[&str]) -> Output {
    let config_path = dir.join("agent.toml");
    std::fs::write(&config_path, config).expect("writing the config");
    let mut cmd = Command::new(common::bin("sim-bridge"));
    cmd.current_dir(dir)
        .args(["run", "--env", "Pendulum-v1", "--episodes", "2", "--quiet"])
        .arg("--seed")
        .arg(seed.to_string())
        .arg("--config")
        .arg(&config_path)
        .arg("--csv")
        .arg(dir.join("run.csv"))
        .arg("--plot")
        .arg(dir.join("run.png"))
        // The reference curves shipped in the repository.
        .arg("--reference-dir")
        .arg(common::repo_root().join("reference/curves"))
        .args(extra)
        .env("RUST_LOG", "warn");
    run_bounded(&mut cmd, RUN_TIMEOUT)
}

#[derive(Debug)]
struct Row {
    episode: u64,
    step: u64,
    env_step: u64,
    total_time: f64,
    episode_reward: f64,
    num_inducing_points: u64,
    protocol: String,
}

/// Reads the metrics CSV, checking its header (the reference's six columns, then ours) and
/// that every line has the reference's six fields parsable, the protocol, and the held-out
/// errors empty or finite.
fn read_csv(path: &Path) -> Vec<Row> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(HEADER), "{text}");
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 15, "{l:?}");
            assert!(["gpmpc", "reference", "reference-unclipped", "reference-faithful"].contains(&f[6]), "{l:?}");
            assert!(f[7..].iter().all(|v| v.is_empty() || v.parse::<f64>().is_ok_and(f64::is_finite)), "{l:?}");
            let p = |i: usize| f[i].parse::<u64>().unwrap_or_else(|e| panic!("{l:?} field {i}: {e}"));
            let x = |i: usize| f[i].parse::<f64>().unwrap_or_else(|e| panic!("{l:?} field {i}: {e}"));
            Row { episode: p(0), step: p(1), env_step: p(2), total_time: x(3), episode_reward: x(4), num_inducing_points: p(5), protocol: f[6].to_string() }
        })
        .collect()
}

/// The CSV of a 2-episode Pendulum run: episodes 1, 2 at steps 0, 200, finite non-positive
/// rewards, increasing time.
fn check_run_csv(path: &Path) -> Vec<Row> {
    let rows = read_csv(path);
    assert_eq!(rows.len(), 2, "{rows:?}");
    assert_eq!(rows.iter().map(|r| r.episode).collect::<Vec<_>>(), [1, 2], "{rows:?}");
    assert_eq!(rows.iter().map(|r| r.step).collect::<Vec<_>>(), [0, 200], "{rows:?}");
    assert_eq!(rows.iter().map(|r| r.env_step).collect::<Vec<_>>(), [0, 200], "{rows:?}");
    assert!(rows.iter().all(|r| r.num_inducing_points == 0), "{rows:?}");
    for r in &rows {
        assert!(r.episode_reward.is_finite() && (-2000.0..=0.0).contains(&r.episode_reward), "Pendulum rewards are never positive: {rows:?}");
    }
    assert!(rows[0].total_time > 0.0 && rows[1].total_time > rows[0].total_time, "{rows:?}");
    rows
}

fn check_png(path: &Path) {
    let png = std::fs::read(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    assert!(png.len() > 8 && png.starts_with(b"\x89PNG\r\n\x1a\n"), "{} is not a PNG ({} bytes)", path.display(), png.len());
}

#[test]
fn embedded_run_writes_csv_and_png() {
    let dir = TempDir::new("sim-embedded");
    let started = Instant::now();
    let o = sim_bridge(dir.path(), &small_run(), &[]);
    assert!(o.status.success(), "{}", text(&o));
    eprintln!("embedded run took {:.1} s", started.elapsed().as_secs_f64());
    check_run_csv(&dir.join("run.csv"));
    check_png(&dir.join("run.png"));
    // It wrote nothing else into its working directory.
    let mut names: Vec<String> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["agent.toml", "run.csv", "run.png"]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("Pendulum-v1 seed 3: 2 episodes, 400 steps"), "{}", text(&o));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn run_against_a_separate_server() {
    let server = ServerProcess::start(&[]);
    let dir = TempDir::new("sim-server");
    let url = server.url.clone();
    let path = dir.path().to_path_buf();
    let o = tokio::task::spawn_blocking(move || sim_bridge(&path, &small_run(), &["--server", &url])).await.unwrap();
    assert!(o.status.success(), "{}", text(&o));
    check_run_csv(&dir.join("run.csv"));
    check_png(&dir.join("run.png"));

    let mut c = server.client().await;
    let sessions = c.list_sessions().await.unwrap();
    assert_eq!(sessions.len(), 1, "{sessions:?}");
    let summary = sessions.iter().find(|s| s.name == "Pendulum-v1-seed3-same-seed").unwrap_or_else(|| panic!("{sessions:?}"));
    assert_eq!((summary.observation_dim, summary.action_dim, summary.transitions_stored), (3, 1, 400));
    let id = summary.session_id.clone();

    // The trainer owes the last transition's update after the last plan; give it a moment.
    let first = c.status(&id).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut s = first.clone();
    while s.updates_done < s.updates_due {
        assert!(Instant::now() < deadline, "the trainer did not catch up: {s:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
        s = c.status(&id).await.unwrap();
    }
    eprintln!("right after the run: updates_done {} of {} due", first.updates_done, first.updates_due);
    assert_eq!(s.transitions_stored, 400);
    assert_eq!(s.updates_due, 250, "50 initial + 1 per step after 200 seed steps");
    assert_eq!(s.updates_done, s.updates_due, "{s:?}");
    assert!(first.updates_done + 1 >= first.updates_due, "every plan waited for its updates: {first:?}");
    assert_eq!(s.mode, proto::Mode::Lockstep as i32);
    assert_eq!(s.plans_served, 400);
    assert!(s.model_version >= 1, "{s:?}");
    assert!(!s.trainer_state.starts_with("failed"), "{s:?}");
}

#[test]
fn lockstep_runs_are_reproducible_for_a_seed() {
    let (a, b) = (TempDir::new("sim-repro-a"), TempDir::new("sim-repro-b"));
    let pa = a.path().to_path_buf();
    // Both at once: reproducibility must not depend on timing.
    let ta = std::thread::spawn(move || sim_bridge(&pa, &small_run(), &[]));
    let ob = sim_bridge(b.path(), &small_run(), &[]);
    let oa = ta.join().unwrap();
    assert!(oa.status.success(), "{}", text(&oa));
    assert!(ob.status.success(), "{}", text(&ob));
    let ra: Vec<f64> = check_run_csv(&a.join("run.csv")).iter().map(|r| r.episode_reward).collect();
    let rb: Vec<f64> = check_run_csv(&b.join("run.csv")).iter().map(|r| r.episode_reward).collect();
    assert_eq!(ra, rb, "two lockstep runs with seed 3 and the same config differ");

    // Not a constant: another seed gives another run.
    let c = TempDir::new("sim-repro-c");
    let oc = sim_bridge_seed(c.path(), &small_run(), 4, &[]);
    assert!(oc.status.success(), "{}", text(&oc));
    let rc: Vec<f64> = check_run_csv(&c.join("run.csv")).iter().map(|r| r.episode_reward).collect();
    assert_ne!(ra, rc, "seeds 3 and 4 gave the same rewards");
}

/// The small run under `--protocol protocol` in `dir`: its log, checked to have succeeded, and
/// its episode rewards, every row labelled with the protocol.
fn protocol_run(dir: &Path, protocol: &str, extra: &[&str]) -> (String, Vec<f64>) {
    let out = sim_bridge(dir, &small_run(), &[&["--protocol", protocol], extra].concat());
    assert!(out.status.success(), "{}", text(&out));
    let rows = check_run_csv(&dir.join("run.csv"));
    assert!(rows.iter().all(|r| r.protocol == protocol), "{rows:?}");
    (String::from_utf8_lossy(&out.stderr).into_owned(), rows.iter().map(|r| r.episode_reward).collect())
}

#[test]
fn the_unclipped_reference_protocol_applies_the_noisy_action_as_given() {
    // Pendulum clips its torque at ±2 and the reference protocol's bounds are ±1: the same
    // seed's seeding episode (uniform actions in ±1) is the same under both, and its planned
    // episode differs once an exploring action past ±1 reaches the env unclipped.
    let (a, b) = (TempDir::new("sim-ref-clipped"), TempDir::new("sim-ref-unclipped"));
    let (_, ra) = protocol_run(a.path(), "reference", &[]);
    let (log, rb) = protocol_run(b.path(), "reference-unclipped", &[]);
    assert!(log.contains("protocol reference-unclipped"), "{log}");
    assert_eq!(ra[0], rb[0], "the seeding episodes differ");
    assert_ne!(ra[1], rb[1], "the planned episode applied the same actions clipped and unclipped");
}

#[test]
fn the_faithful_reference_protocol_explores_its_first_planned_episode_at_the_schedules_start() {
    // Seeding ends after one 200-step episode: the second, planned, episode clamps its std at
    // 0.455 → 0.41 as stored transitions advance the schedule, and at the start's 0.5 held
    // through the episode under the faithful protocol; the seeding episode is the same.
    let (a, b) = (TempDir::new("sim-ref-unheld"), TempDir::new("sim-ref-held"));
    let (_, ra) = protocol_run(a.path(), "reference-unclipped", &[]);
    let (log, rb) = protocol_run(b.path(), "reference-faithful", &[]);
    assert!(log.contains("protocol reference-faithful") && log.contains("exploring actions unclipped, exploration floor held per episode"), "{log}");
    assert_eq!(ra[0], rb[0], "the seeding episodes differ");
    assert_ne!(ra[1], rb[1], "the planned episode explored the same under a held and an unheld floor");
}

#[test]
fn an_agent_seed_draws_another_learner_and_defaults_to_the_env_seed() {
    // The run's seed (3) seeds the env and, by default, the session: naming it as the agent
    // seed changes nothing; another agent seed draws other seeding actions from the same
    // resets, so the seeding episode scores differently.
    let (a, b, c) = (TempDir::new("sim-agent-default"), TempDir::new("sim-agent-same"), TempDir::new("sim-agent-other"));
    let (_, ra) = protocol_run(a.path(), "reference", &[]);
    let (_, rb) = protocol_run(b.path(), "reference", &["--agent-seed", "3"]);
    let (log, rc) = protocol_run(c.path(), "reference", &["--agent-seed", "4"]);
    assert_eq!(ra, rb, "the agent seed defaults to the run's");
    assert!(log.contains("seed 3 (agent seed 4)"), "{log}");
    assert_ne!(ra[0], rc[0], "another agent seed drew the same seeding actions");
}

#[test]
fn malformed_config_is_rejected_naming_the_field() {
    let dir = TempDir::new("sim-bad");
    let o = sim_bridge(dir.path(), "[run]\nepisodes = 2\n\n[agent.planner]\nhorizon = 0\n", &[]);
    assert!(!o.status.success(), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("planner.horizon"), "{}", text(&o));
    assert!(!dir.join("run.csv").exists(), "nothing ran");

    // The brief form without a [run] table is refused too, naming what is missing.
    let o = sim_bridge(dir.path(), "[agent.planner]\nhorizon = 0\n", &[]);
    assert!(!o.status.success(), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("missing field `run`"), "{}", text(&o));

    // An unknown key is refused by name, not ignored.
    let o = sim_bridge(dir.path(), "[run]\nepisodes = 2\n\n[agent.planner]\nhorizn = 5\n", &[]);
    assert!(!o.status.success(), "{}", text(&o));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("horizn"), "{}", text(&o));
}

/// A MuJoCo env with action repeat 2: an episode is 500 decisions of 2 simulator steps, the
/// CSV counts decisions in `step` and simulator steps in `env_step`.
#[test]
fn swimmer_run_repeats_actions() {
    let dir = TempDir::new("sim-swimmer");
    let config = format!("[run]\nepisodes = 2\naction_repeat = 2\n\n{}", common::small_agent_toml("lockstep"));
    let config_path = dir.join("agent.toml");
    std::fs::write(&config_path, config).unwrap();
    let mut cmd = Command::new(common::bin("sim-bridge"));
    cmd.current_dir(dir.path())
        .args(["run", "--env", "Swimmer-v5", "--episodes", "2", "--quiet", "--seed", "1"])
        .arg("--config")
        .arg(&config_path)
        .arg("--csv")
        .arg(dir.join("run.csv"))
        .env("RUST_LOG", "warn");
    let o = run_bounded(&mut cmd, RUN_TIMEOUT);
    assert!(o.status.success(), "{}", text(&o));
    let rows = read_csv(&dir.join("run.csv"));
    assert_eq!(rows.len(), 2);
    assert_eq!((rows[1].step, rows[1].env_step), (500, 1000), "{rows:?}");
    assert!(text(&o).contains("1000 steps"), "{}", text(&o));
    assert!(!dir.join("MUJOCO_LOG.TXT").exists(), "MuJoCo wrote its log file into the cwd");
}

/// `--realtime` steps at the control rate (Reacher: dt 0.02 s) whether or not plans keep up,
/// and reports missed deadlines.
#[test]
fn realtime_pacing_holds_the_control_rate() {
    let dir = TempDir::new("sim-realtime");
    let config = format!("[run]\nepisodes = 1\naction_repeat = 1\n\n{}", common::small_agent_toml("realtime"));
    let config_path = dir.join("agent.toml");
    std::fs::write(&config_path, config).unwrap();
    let mut cmd = Command::new(common::bin("sim-bridge"));
    cmd.current_dir(dir.path())
        .args(["run", "--env", "Reacher-v5", "--episodes", "1", "--quiet", "--realtime"])
        .arg("--config")
        .arg(&config_path)
        .arg("--csv")
        .arg(dir.join("run.csv"))
        .env("RUST_LOG", "warn");
    let o = run_bounded(&mut cmd, RUN_TIMEOUT);
    assert!(o.status.success(), "{}", text(&o));
    let out = text(&o);
    assert!(out.contains("20.0 ms per decision") && out.contains("of 50 deadlines missed"), "{out}");
    // 50 decisions at 20 ms each cannot finish sooner than 1 s.
    let rows = read_csv(&dir.join("run.csv"));
    assert!(rows[0].total_time >= 0.99, "{rows:?}");

    // Lockstep plans wait for training, which pacing cannot: refused.
    let o =
        Command::new(common::bin("sim-bridge")).args(["run", "--env", "Reacher-v5", "--episodes", "1", "--realtime", "--mode", "lockstep"]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--realtime"), "{}", text(&o));
}

/// Trained by the sim-bridge (a GP session, lockstep), exported at the end of the run, imported
/// into a separate server: it serves frozen, with the correction, and plans in the bounds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_exports_its_model_and_another_server_serves_it() {
    let dir = TempDir::new("sim-export");
    let model = dir.join("model.safetensors");
    let config = small_run().replace("[agent.training]", "[agent.gp]\nkernel = \"rbf\"\nnum_inducing_points = 32\nmll_subsample = 32\n\n[agent.training]");
    let path = dir.path().to_path_buf();
    let export = model.to_str().unwrap().to_string();
    let o = tokio::task::spawn_blocking(move || sim_bridge(&path, &config, &["--export", &export])).await.unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("model: "), "{}", text(&o));
    let bytes = std::fs::read(&model).expect("the exported model");

    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let imported = c.import_model("robot", &bytes).await.unwrap();
    let s = c.status(&imported.session_id).await.unwrap();
    assert_eq!(s.mode, proto::Mode::Frozen as i32);
    assert!(s.model_version >= 1 && s.gp.as_ref().is_some_and(|g| g.active && g.num_inducing_points.iter().all(|&m| m > 0)), "{s:?}");
    let p = c.plan(&imported.session_id, &[1.0, 0.0, 0.0], true, true).await.unwrap();
    assert!(!p.random && (-2.0..=2.0).contains(&p.action[0]) && p.predicted_states.len() == 15, "{p:?}");
}
