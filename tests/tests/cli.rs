//! The `gpmpc` command-line tool and the client library's load generator against the real
//! `gpmpc-server` binary on a loopback port. Sessions are created through the client library
//! with a small agent, so every plan is cheap.

mod common;

use std::process::{Command, Output};
use std::time::Duration;

use common::{pendulum_spec, run_bounded, small_config, text, ServerProcess};
use gpmpc_client::load::{self, LoadConfig};
use gpmpc_client::proto::{self, AgentConfig, TrainingConfig};
use gpmpc_client::{ClientError, GpmpcClient};
use tonic::Code;

/// Bound of one CLI invocation (a `load` runs for its --duration plus start-up).
const CLI_TIMEOUT: Duration = Duration::from_secs(30);

/// Runs `gpmpc --server <url> ARGS...` off the async workers.
async fn gpmpc(url: &str, args: &[&str]) -> Output {
    let mut cmd = Command::new(common::bin("gpmpc"));
    cmd.arg("--server").arg(url).args(args).env_remove("GPMPC_SERVER");
    tokio::task::spawn_blocking(move || run_bounded(&mut cmd, CLI_TIMEOUT)).await.expect("gpmpc task")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn json(o: &Output) -> serde_json::Value {
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("stdout is not JSON ({e}): {}", text(o)))
}

/// The failure of a command: non-zero exit and stderr naming every one of `needles`.
fn assert_fails_with(o: &Output, needles: &[&str]) {
    assert!(!o.status.success(), "expected a failure: {}", text(o));
    let err = stderr(o);
    for n in needles {
        assert!(err.contains(n), "stderr does not name {n:?}: {}", text(o));
    }
}

/// The action of `gpmpc plan`'s text output (`action:         [0.123456]`).
fn printed_action(out: &str) -> Vec<f32> {
    let line = out.lines().find(|l| l.starts_with("action:")).unwrap_or_else(|| panic!("no action line in {out:?}"));
    let inner = &line[line.find('[').expect("[") + 1..line.find(']').expect("]")];
    inner.split(',').map(|x| x.trim().parse::<f32>().unwrap_or_else(|e| panic!("{x:?} in {line:?}: {e}"))).collect()
}

fn in_bounds(action: &[f32]) -> bool {
    action.len() == 1 && (-2.0..=2.0).contains(&action[0])
}

async fn plans_served(c: &mut GpmpcClient, id: &str) -> u64 {
    c.status(id).await.expect("status").plans_served
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cli_sessions_status_plan_and_errors() {
    let server = ServerProcess::start(&[]);
    let url = server.url.as_str();
    let mut c = server.client().await;

    let o = gpmpc(url, &["sessions"]).await;
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(stdout(&o), "no sessions\n");

    // Seeding lasts 1000 steps: no training starts, plans stay cheap.
    let id = c.create_session(pendulum_spec("cli", small_config(proto::Mode::Realtime, 1000))).await.unwrap().session_id;

    let o = gpmpc(url, &["sessions"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let out = stdout(&o);
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 2, "{out}");
    assert!(lines[0].starts_with("ID") && lines[0].contains("NAME") && lines[0].contains("TRANSITIONS"), "{out}");
    let row: Vec<&str> = lines[1].split_whitespace().collect();
    assert_eq!(row, [id.as_str(), "cli", "3", "x", "1", "0", "0"], "{out}");

    // The server URL can also come from the environment.
    let mut cmd = Command::new(common::bin("gpmpc"));
    cmd.arg("sessions").env("GPMPC_SERVER", url);
    let o = tokio::task::spawn_blocking(move || run_bounded(&mut cmd, CLI_TIMEOUT)).await.unwrap();
    assert!(o.status.success() && stdout(&o).contains(&id), "{}", text(&o));

    let o = gpmpc(url, &["status", "--session", &id, "--json"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let v = json(&o);
    assert_eq!(v["session_id"], id.as_str(), "{v}");
    assert_eq!(v["name"], "cli", "{v}");
    assert_eq!(v["mode"], "MODE_REALTIME", "{v}");
    assert_eq!((v["observation_dim"].as_u64(), v["action_dim"].as_u64()), (Some(3), Some(1)), "{v}");
    assert_eq!((v["transitions_stored"].as_u64(), v["plans_served"].as_u64()), (Some(0), Some(0)), "{v}");
    assert_eq!((v["model_version"].as_u64(), v["updates_done"].as_u64(), v["updates_due"].as_u64()), (Some(0), Some(0), Some(0)), "{v}");
    assert_eq!(v["trainer_state"], "seeding", "{v}");

    let o = gpmpc(url, &["status", "--session", &id]).await;
    assert!(o.status.success(), "{}", text(&o));
    let out = stdout(&o);
    assert!(out.contains("trainer state:") && out.contains("seeding") && out.contains(&id) && out.contains("MODE_REALTIME"), "{out}");

    // A planned (not seeding) action of the untrained model, inside the bounds.
    let o = gpmpc(url, &["plan", "--session", &id, "--obs", "-1.5,0.2,3", "--timeout-ms", "5000"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let out = stdout(&o);
    assert!(in_bounds(&printed_action(&out)), "{out}");
    assert!(out.contains("model version:  0") && out.contains("planning time:") && !out.contains("random"), "{out}");

    // While seeding, an exploring plan is a uniform random action, and says so.
    let o = gpmpc(url, &["plan", "--session", &id, "--obs", "[1, 0, 0]", "--explore", "--episode-start"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let out = stdout(&o);
    assert!(in_bounds(&printed_action(&out)) && out.contains("(random: seeding)"), "{out}");

    let o = gpmpc(url, &["plan", "--session", &id, "--obs", "0.5,-0.5,0.1", "--json"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let v = json(&o);
    let action: Vec<f32> = v["action"].as_array().expect("action array").iter().map(|x| x.as_f64().unwrap() as f32).collect();
    assert!(in_bounds(&action), "{v}");
    assert_eq!(v["random"], false, "{v}");
    assert!(v["planning_time_us"].as_u64().unwrap() > 0 && v["value_estimate"].as_f64().unwrap().is_finite(), "{v}");

    // Errors: non-zero exit, the gRPC code and the offending field on stderr.
    let o = gpmpc(url, &["plan", "--session", "no-such-session", "--obs", "1,0,0"]).await;
    assert_fails_with(&o, &["NOT_FOUND", "session_id"]);
    let o = gpmpc(url, &["status", "--session", "no-such-session"]).await;
    assert_fails_with(&o, &["NOT_FOUND", "session_id"]);
    let o = gpmpc(url, &["status", "--session", "no-such-session", "--json"]).await;
    assert_fails_with(&o, &["NOT_FOUND"]);
    assert!(o.stdout.is_empty(), "{}", text(&o));
    let o = gpmpc(url, &["plan", "--session", &id, "--obs", "1,0"]).await;
    assert_fails_with(&o, &["INVALID_ARGUMENT", "observation"]);
    let o = gpmpc(url, &["plan", "--session", &id, "--obs", "1,0,0,0"]).await;
    assert_fails_with(&o, &["INVALID_ARGUMENT", "observation"]);
    // Refused by the CLI before any call.
    let o = gpmpc(url, &["plan", "--session", &id, "--obs", "1,x,0"]).await;
    assert_fails_with(&o, &["not a number"]);
    // Nothing listens on port 1: a clear error, non-zero exit.
    let o = gpmpc("http://127.0.0.1:1", &["sessions"]).await;
    assert_fails_with(&o, &["cannot connect"]);

    // The server counted exactly the three plans that succeeded, and is still serving.
    let o = gpmpc(url, &["status", "--session", &id, "--json"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let v = json(&o);
    assert_eq!((v["plans_served"].as_u64(), v["transitions_stored"].as_u64()), (Some(3), Some(0)), "{v}");
    assert!(v["plan_latency_p99_us"].as_u64().unwrap() >= v["plan_latency_p50_us"].as_u64().unwrap(), "{v}");
    assert_eq!(c.list_sessions().await.unwrap().len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cli_creates_and_deletes_sessions() {
    let server = ServerProcess::start(&[]);
    let create = ["create", "--name", "cli-made", "--obs-dim", "3", "--low", "-2", "--high", "2", "--seed", "4", "--mode", "lockstep"];
    let o = gpmpc(&server.url, &create).await;
    assert!(o.status.success(), "{}", text(&o));
    let line = stdout(&o);
    let id = line.split_whitespace().nth(1).unwrap_or_else(|| panic!("no id in {line:?}")).to_string();
    assert!(line.trim_end().ends_with("created"), "{line}");
    let again = gpmpc(&server.url, &create).await;
    assert!(stdout(&again).contains(&id) && stdout(&again).trim_end().ends_with("exists"), "{}", text(&again));
    let mut c = server.client().await;
    let st = c.status(&id).await.unwrap();
    assert_eq!((st.observation_dim, st.action_dim, st.mode), (3, 1, proto::Mode::Lockstep as i32));
    let bad = gpmpc(&server.url, &["create", "--name", "bad", "--obs-dim", "3", "--low", "2", "--high", "2"]).await;
    assert_fails_with(&bad, &["INVALID_ARGUMENT", "action_low[0]"]);
    let bad = gpmpc(&server.url, &["create", "--name", "bad", "--obs-dim", "3", "--low", "-1", "--high", "1", "--kernel", "sm99"]).await;
    assert_fails_with(&bad, &["INVALID_ARGUMENT", "config.gp.kernel"]);
    // Runtime settings, then the model out to a file and into a new session, frozen.
    let o = gpmpc(&server.url, &["update", "--session", &id, "--mode", "frozen", "--iterations", "3"]).await;
    assert!(o.status.success() && stdout(&o).contains("mode MODE_FROZEN, iterations 3"), "{}", text(&o));
    assert_fails_with(&gpmpc(&server.url, &["update", "--session", &id, "--num-samples", "0"]).await, &["INVALID_ARGUMENT", "config.planner.num_samples"]);
    let dir = common::TempDir::new("cli-export");
    let file = dir.join("model.safetensors");
    let o = gpmpc(&server.url, &["export", "--session", &id, "--out", file.to_str().unwrap()]).await;
    assert!(o.status.success(), "{}", text(&o));
    let o = gpmpc(&server.url, &["import", "--in", file.to_str().unwrap(), "--name", "cli-imported"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let imported = stdout(&o).trim().to_string();
    let st = c.status(&imported).await.unwrap();
    assert_eq!((st.name.as_str(), st.mode), ("cli-imported", proto::Mode::Frozen as i32));
    std::fs::write(&file, b"not a model").unwrap();
    assert_fails_with(&gpmpc(&server.url, &["import", "--in", file.to_str().unwrap(), "--name", "cli-bad"]).await, &["INVALID_ARGUMENT", "data"]);
    let o = gpmpc(&server.url, &["delete", "--session", &id]).await;
    assert!(o.status.success(), "{}", text(&o));
    assert_eq!(c.status(&id).await.unwrap_err().code(), Code::NotFound);
    assert_fails_with(&gpmpc(&server.url, &["delete", "--session", &id]).await, &["NOT_FOUND"]);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cli_load_reports_latency_and_throughput() {
    let server = ServerProcess::start(&[]);
    let url = server.url.as_str();
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("cli-load", small_config(proto::Mode::Realtime, 1000))).await.unwrap().session_id;

    let o = gpmpc(url, &["load", "--session", &id, "--concurrency", "2", "--duration", "2s", "--json"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let v = json(&o);
    let n = |k: &str| v[k].as_u64().unwrap_or_else(|| panic!("{k} missing in {v}"));
    let calls = n("calls");
    assert!(calls > 0, "{v}");
    assert_eq!(n("ok"), calls, "{v}");
    assert_eq!(v["errors_by_code"], serde_json::json!({}), "{v}");
    assert!(n("p50_us") > 0 && n("p50_us") <= n("p90_us") && n("p90_us") <= n("p99_us") && n("p99_us") <= n("max_us"), "{v}");
    let duration_s = v["duration_s"].as_f64().unwrap();
    assert!((2.0..10.0).contains(&duration_s), "{v}");
    assert!(v["throughput_per_s"].as_f64().unwrap() > 0.0 && v["mean_us"].as_f64().unwrap() > 0.0, "{v}");
    // Calls abandoned when the window closed may still have been served (one per caller).
    let served = plans_served(&mut c, &id).await;
    assert!((calls..=calls + 2).contains(&served), "server served {served}, the CLI counted {v}");

    let o = gpmpc(url, &["load", "--session", &id, "--duration", "500ms"]).await;
    assert!(o.status.success(), "{}", text(&o));
    let out = stdout(&o);
    assert!(out.contains("calls:") && out.contains("p99") && out.contains("errors:     none"), "{}", text(&o));

    let o = gpmpc(url, &["load", "--session", "no-such-session", "--duration", "500ms", "--json"]).await;
    assert_fails_with(&o, &["NOT_FOUND", "session_id"]);
    let o = gpmpc(url, &["load", "--session", &id, "--concurrency", "0", "--duration", "500ms"]).await;
    assert_fails_with(&o, &["concurrency"]);
}

fn load_config(session_id: &str, concurrency: usize, duration: Duration, timeout: Option<Duration>) -> LoadConfig {
    LoadConfig { session_ids: vec![session_id.into()], concurrency, duration, timeout, seed: 3, backoff: Duration::ZERO }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn library_load_at_concurrency_1_and_4() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("lib-load", small_config(proto::Mode::Realtime, 1000))).await.unwrap().session_id;

    for concurrency in [1usize, 4] {
        let before = plans_served(&mut c, &id).await;
        let cfg = load_config(&id, concurrency, Duration::from_secs(1), Some(Duration::from_secs(10)));
        let r = load::run(&c, &cfg).await.unwrap();
        assert!(r.calls > 0 && r.ok == r.calls, "concurrency {concurrency}: {r:?}");
        assert!(r.errors_by_code.is_empty(), "concurrency {concurrency}: {r:?}");
        assert!(r.p50_us > 0 && r.p50_us <= r.p90_us && r.p90_us <= r.p99_us && r.p99_us <= r.max_us, "{r:?}");
        assert!(r.mean_us > 0.0 && r.throughput_per_s > 0.0, "{r:?}");
        assert!(r.duration_s >= 1.0 && r.duration_s < 5.0, "concurrency {concurrency}: {r:?}");
        let served = plans_served(&mut c, &id).await - before;
        assert!(served >= r.calls && served <= r.calls + concurrency as u64, "served {served}, {r:?}");
    }

    // Unknown session: GetStatus fails before any load.
    match load::run(&c, &load_config("no-such-session", 2, Duration::from_millis(200), None)).await {
        Err(ClientError::Rpc(s)) => assert_eq!(s.code(), Code::NotFound, "{s:?}"),
        other => panic!("{other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn library_load_counts_missed_deadlines_by_code() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    // Full-size planner, no seeding: every plan runs the whole MPPI (tens of ms; see e2e's
    // deadlines test), far over a 3 ms deadline.
    let cfg = AgentConfig { training: Some(TrainingConfig { seed_steps: Some(0), ..Default::default() }), ..Default::default() };
    let id = c.create_session(pendulum_spec("lib-deadline", cfg)).await.unwrap().session_id;

    let r = load::run(&c, &load_config(&id, 2, Duration::from_millis(500), Some(Duration::from_millis(3)))).await.unwrap();
    let missed = r.errors_by_code.get("DEADLINE_EXCEEDED").copied().unwrap_or(0);
    // Plans abandoned at their deadline keep their place in the bounded queue until the pool
    // drops them, so callers retrying at once may also meet the overload answer.
    let refused = r.errors_by_code.get("RESOURCE_EXHAUSTED").copied().unwrap_or(0);
    assert!(missed >= 2, "{r:?}");
    assert_eq!(r.errors_by_code.len(), if refused > 0 { 2 } else { 1 }, "only deadlines and the overload answer: {r:?}");
    assert_eq!(r.calls, r.ok + missed + refused, "{r:?}");
    assert!(r.duration_s < 2.0, "the run ends on time: {r:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_library_round_trip() {
    let server = ServerProcess::start(&[]);
    // Without a scheme, http:// is assumed.
    let mut c = GpmpcClient::connect(server.url.trim_start_matches("http://")).await.unwrap();
    let s = c.create_session(pendulum_spec("lib", small_config(proto::Mode::Realtime, 1000))).await.unwrap();
    assert!(s.created);
    assert_eq!(s.config.unwrap().horizon, 5);
    assert!(!c.create_session(pendulum_spec("lib", small_config(proto::Mode::Realtime, 1000))).await.unwrap().created);
    let id = s.session_id;

    let transition = |step: u64, obs_len: usize| proto::Transition {
        session_id: id.clone(),
        episode: 0,
        step,
        observation: vec![0.1; obs_len],
        action: vec![0.0],
        reward: -1.0,
        next_observation: vec![0.1; obs_len],
        terminated: false,
        truncated: false,
    };
    let r = c.stream_transitions((0..10).map(|i| transition(i, if i == 4 { 1 } else { 3 }))).await.unwrap();
    assert_eq!((r.accepted, r.rejected), (9, 1));
    assert!(r.first_rejection.contains("observation"), "{:?}", r.first_rejection);

    // A long-lived stream through a small buffer.
    let tx = c.open_transition_stream_with_buffer(4);
    for i in 0..100 {
        tx.send(transition(10 + i, 3)).await.unwrap();
    }
    let r = tx.finish().await.unwrap();
    assert_eq!((r.accepted, r.rejected), (100, 0));
    // An empty stream is a valid call.
    let r = c.open_transition_stream().finish().await.unwrap();
    assert_eq!((r.accepted, r.rejected), (0, 0));

    let p = c.plan(&id, &[0.1, 0.2, 0.3], true, false).await.unwrap();
    assert!(in_bounds(&p.action) && !p.random, "{p:?}");
    assert_eq!(c.plan(&id, &[0.1], false, false).await.unwrap_err().code(), Code::InvalidArgument);
    let st = c.status(&id).await.unwrap();
    assert_eq!((st.observation_dim, st.plans_served, st.transitions_stored), (3, 1, 109));
    assert_eq!(c.list_sessions().await.unwrap().len(), 1);

    c.delete_session(&id).await.unwrap();
    assert_eq!(c.delete_session(&id).await.unwrap_err().code(), Code::NotFound);
    assert!(c.list_sessions().await.unwrap().is_empty());
}
