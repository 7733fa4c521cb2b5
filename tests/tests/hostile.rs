//! What a hostile or careless client tries, against a real `gpmpc-server` process over real
//! sockets: every request is bounded by its cost, abandoned work stops, nothing aborts the
//! process, and idle connections and streams are closed. Each test checks the answer's code
//! and the field it names, the server's memory (from /proc), and that it still serves.

mod common;

use std::io::Read;
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::{pendulum_spec, small_config, transition, ServerProcess, TempDir};
use gpmpc_client::proto::{self, AgentConfig, GpConfig, ModelConfig, PlannerConfig, TrainingConfig};
use gpmpc_client::{GpmpcClient, SessionSpec};
use tonic::Code;

/// Resident and peak resident memory of a process, in bytes (VmRSS, VmHWM).
fn memory_of(pid: u32) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).expect("reading /proc/<pid>/status");
    let field = |name: &str| {
        status
            .lines()
            .find(|l| l.starts_with(name))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|kb| kb.parse::<u64>().ok())
            .map(|kb| kb * 1024)
            .unwrap_or_else(|| panic!("{name} missing in /proc/{pid}/status"))
    };
    (field("VmRSS:"), field("VmHWM:"))
}

fn server_with(config: &str, dir: &TempDir, extra: &[&str]) -> ServerProcess {
    let path = dir.join("server.toml");
    std::fs::write(&path, config).unwrap();
    let mut args = vec!["--config", path.to_str().unwrap()];
    args.extend_from_slice(extra);
    ServerProcess::start(&args)
}

fn assert_refused<T: std::fmt::Debug>(r: Result<T, tonic::Status>, code: Code, needles: &[&str]) {
    let s = r.expect_err("the request was accepted");
    assert_eq!(s.code(), code, "{s:?}");
    for n in needles {
        assert!(s.message().contains(n), "{n:?} not in {:?}", s.message());
    }
}

fn spec(name: &str, obs: u32, act: u32, config: AgentConfig) -> SessionSpec {
    SessionSpec {
        name: name.into(),
        observation_dim: obs,
        action_dim: act,
        action_low: vec![-1.0; act as usize],
        action_high: vec![1.0; act as usize],
        seed: 1,
        config: Some(config),
    }
}

/// The server still creates, plans for and streams into a small session.
async fn still_serves(c: &mut GpmpcClient, name: &str) {
    let s = c.create_session(pendulum_spec(name, small_config(proto::Mode::Realtime, 10))).await.expect("a small session");
    let r = c.stream_transitions((0..3).map(|i| transition(&s.session_id, 0, i))).await.expect("streaming");
    assert_eq!(r.accepted, 3);
    let p = c.plan(&s.session_id, &[1.0, 0.0, 0.0], false, false).await.expect("a plan");
    assert!(p.action[0].is_finite());
}

/// The folder of the stored session whose spec.json names `name`.
fn stored_session(data: &Path, name: &str) -> PathBuf {
    for entry in walk(data) {
        if entry.file_name().is_some_and(|f| f == "spec.json") && std::fs::read_to_string(&entry).unwrap().contains(&format!("\"{name}\"")) {
            return entry.parent().unwrap().to_path_buf();
        }
    }
    panic!("no stored session named {name} under {}", data.display());
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_huge_spectral_mixture_is_refused_and_a_poisoned_data_dir_still_starts() {
    let dir = TempDir::new("hostile-sm");
    let data = dir.join("data");
    let mut server = ServerProcess::start(&["--data-dir", data.to_str().unwrap()]);
    let mut c = server.client().await;
    for kernel in ["sm1000000000000", "sm1000", "sm17"] {
        let mut cfg = small_config(proto::Mode::Realtime, 10);
        cfg.gp = Some(GpConfig { kernel: Some(kernel.into()), ..Default::default() });
        assert_refused(c.create_session(pendulum_spec("p", cfg)).await, Code::InvalidArgument, &["config.gp.kernel", "1..=16"]);
    }
    let mut sm = small_config(proto::Mode::Realtime, 10);
    sm.gp = Some(GpConfig { kernel: Some("sm16".into()), num_inducing_points: Some(16), mll_subsample: Some(16), ..Default::default() });
    c.create_session(pendulum_spec("sm-ok", sm)).await.expect("sm16 is within bounds");
    still_serves(&mut c, "good").await;
    assert!(memory_of(server.child.id()).0 < 512 << 20, "RSS {:?}", memory_of(server.child.id()));
    let started = Instant::now();
    assert_eq!(server.terminate(Duration::from_secs(2)), Some(0), "SIGTERM did not stop the server within 2 s");
    assert!(started.elapsed() < Duration::from_secs(2));

    // A spec.json that this server would refuse (written by an older build, or by hand) is
    // skipped at restore, and the server starts with the other sessions.
    let poisoned = stored_session(&data, "sm-ok").join("spec.json");
    let text = std::fs::read_to_string(&poisoned).unwrap().replace("\"sm16\"", "\"sm1000000000000\"");
    std::fs::write(&poisoned, text).unwrap();
    for _ in 0..2 {
        let server = ServerProcess::start(&["--data-dir", data.to_str().unwrap()]);
        let mut c = server.client().await;
        let names: Vec<String> = c.list_sessions().await.unwrap().into_iter().map(|s| s.name).collect();
        assert_eq!(names, vec!["good".to_string()], "the poisoned session must be skipped, the good one restored");
        let id = c.list_sessions().await.unwrap()[0].session_id.clone();
        c.plan(&id, &[1.0, 0.0, 0.0], false, false).await.expect("the restored session plans");
        assert!(poisoned.exists(), "a skipped session's files are left as they are");
    }
}

/// A planner that the default limits refuse and a server config that admits it, for the
/// cancellation tests: ~7·10¹² flops, minutes of work.
fn heavy_planner() -> AgentConfig {
    AgentConfig {
        planner: Some(PlannerConfig {
            num_samples: Some(32_768),
            num_policy_trajectories: Some(32_768),
            num_elites: Some(64),
            horizon: Some(64),
            iterations: Some(6),
            ..Default::default()
        }),
        training: Some(TrainingConfig { seed_steps: Some(1), initial_updates: Some(0), updates_per_step: Some(0.0), ..Default::default() }),
        ..Default::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_plan_bigger_than_the_budget_is_refused_and_an_abandoned_plan_stops() {
    let dir = TempDir::new("hostile-plan");
    // Defaults: the 65,536 × 64 × act 256 plan is refused before anything is allocated.
    {
        let mut server = ServerProcess::start(&[]);
        let mut c = server.client().await;
        let huge = AgentConfig { planner: Some(PlannerConfig { num_samples: Some(65_536), horizon: Some(64), ..Default::default() }), ..Default::default() };
        assert_refused(c.create_session(spec("huge", 3, 256, huge)).await, Code::InvalidArgument, &["config.planner", "limits.max_plan_flops"]);
        assert_refused(c.create_session(spec("heavy", 3, 1, heavy_planner())).await, Code::InvalidArgument, &["config.planner", "limits.max_plan_flops"]);
        still_serves(&mut c, "good").await;
        assert!(memory_of(server.child.id()).1 < 512 << 20, "peak RSS {:?}", memory_of(server.child.id()));
        assert_eq!(server.terminate(Duration::from_secs(2)), Some(0));
    }

    // One planning thread and a budget that admits minutes of planning: a plan whose caller
    // gave up frees the thread within a rollout step, so the next caller is served at once.
    let server = server_with("plan_threads = 1\n[limits]\nmax_plan_flops = 1e14\n", &dir, &[]);
    let mut c = server.client().await;
    let heavy = c.create_session(spec("heavy", 3, 1, heavy_planner())).await.expect("admitted under this budget").session_id;
    c.stream_transitions([transition(&heavy, 0, 0)]).await.unwrap();
    let light = c.create_session(pendulum_spec("light", small_config(proto::Mode::Realtime, 1))).await.unwrap().session_id;
    c.stream_transitions([transition(&light, 0, 0)]).await.unwrap();
    let req = |id: &str| proto::PlanRequest { session_id: id.into(), observation: vec![1.0, 0.0, 0.0], ..Default::default() };

    // (a) its deadline passes.
    let t = Instant::now();
    let r = c.plan_with(req(&heavy), Some(Duration::from_millis(300))).await;
    assert_eq!(r.unwrap_err().code(), Code::DeadlineExceeded);
    assert!(t.elapsed() < Duration::from_millis(800), "{:?}", t.elapsed());
    let t = Instant::now();
    c.plan(&light, &[1.0, 0.0, 0.0], false, false).await.expect("the next plan");
    assert!(t.elapsed() < Duration::from_secs(3), "the abandoned plan kept the only planning thread for {:?}", t.elapsed());

    // (b) its caller cancels (drops the call) without a deadline.
    let mut gone = c.clone();
    let heavy_id = heavy.clone();
    let call = tokio::spawn(async move { gone.plan(&heavy_id, &[1.0, 0.0, 0.0], false, false).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    call.abort();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let t = Instant::now();
    c.plan(&light, &[1.0, 0.0, 0.0], false, false).await.expect("the next plan");
    assert!(t.elapsed() < Duration::from_secs(3), "the cancelled plan kept the only planning thread for {:?}", t.elapsed());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replay_and_sessions_are_bounded_by_bytes() {
    let dir = TempDir::new("hostile-bytes");
    let mut server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let big = AgentConfig { training: Some(TrainingConfig { replay_capacity: Some(2_000_000), ..Default::default() }), ..Default::default() };
    assert_refused(
        c.create_session(spec("wide", 1024, 256, big)).await,
        Code::InvalidArgument,
        &["config.training.replay_capacity", "limits.max_session_bytes"],
    );
    still_serves(&mut c, "good").await;
    assert!(memory_of(server.child.id()).1 < 512 << 20);
    assert_eq!(server.terminate(Duration::from_secs(2)), Some(0));

    // A total of 96 MiB: one ~54 MiB session fits, a second one does not until the first goes.
    let server = server_with("[limits]\nmax_session_bytes = 67108864\nmax_total_bytes = 100663296\n", &dir, &[]);
    let mut c = server.client().await;
    let sized = || {
        let mut cfg = small_config(proto::Mode::Realtime, 10);
        cfg.training.as_mut().unwrap().replay_capacity = Some(300_000);
        cfg
    };
    let first = c.create_session(spec("first", 16, 2, sized())).await.expect("the first fits").session_id;
    assert_refused(c.create_session(spec("second", 16, 2, sized())).await, Code::ResourceExhausted, &["limits.max_total_bytes"]);
    c.delete_session(&first).await.unwrap();
    c.create_session(spec("second", 16, 2, sized())).await.expect("room again after the delete");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wide_networks_are_refused_and_creation_never_blocks_the_others() {
    let mut server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let wide = |h: u32| AgentConfig { model: Some(ModelConfig { hidden_dim: Some(h) }), ..Default::default() };
    assert_refused(c.create_session(pendulum_spec("wide", wide(4096))).await, Code::InvalidArgument, &["config.model.hidden_dim", "limits.max_init_flops"]);
    // hidden 1,024 is admitted and takes seconds to initialise: meanwhile other sessions are
    // created, and SIGTERM stops the server without waiting for it.
    let mut other = c.clone();
    let creating = tokio::spawn(async move { other.create_session(pendulum_spec("wide", wide(1024))).await });
    tokio::time::sleep(Duration::from_millis(200)).await;
    let t = Instant::now();
    still_serves(&mut c, "small").await;
    assert!(t.elapsed() < Duration::from_secs(2), "a small session waited {:?} behind a wide one", t.elapsed());
    assert!(!creating.is_finished(), "the wide session was expected to take longer than the small one");
    let t = Instant::now();
    assert_eq!(server.terminate(Duration::from_secs(2)), Some(0), "SIGTERM did not stop the server within 2 s");
    assert!(t.elapsed() < Duration::from_secs(2));
    let _ = creating.await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_overflowing_grpc_timeout_is_no_deadline_and_no_panic() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("p", small_config(proto::Mode::Realtime, 1))).await.unwrap().session_id;
    c.stream_transitions([transition(&id, 0, 0)]).await.unwrap();
    for header in ["18446744073709551615S", "99999999H", "99999999M", "123456789m", "5X", "S"] {
        let mut req = tonic::Request::new(proto::PlanRequest { session_id: id.clone(), observation: vec![1.0, 0.0, 0.0], ..Default::default() });
        req.metadata_mut().insert("grpc-timeout", header.parse().unwrap());
        let r = c.inner().plan(req).await;
        assert!(r.is_ok(), "{header}: {r:?}");
    }
    // A deadline of zero has passed on arrival (raw HTTP/2: a tonic client would answer its
    // own timer's CANCELLED before the server's answer arrives).
    let addr = server.url.trim_start_matches("http://").to_string();
    let req = proto::PlanRequest { session_id: id.clone(), observation: vec![1.0, 0.0, 0.0], ..Default::default() };
    assert_eq!(raw_plan(&addr, &req, "0n").await.0, "4");
    still_serves(&mut c, "good").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_streams_and_connections_are_closed_and_connections_are_capped() {
    let dir = TempDir::new("hostile-idle");
    let server = server_with("[limits]\nstream_idle_timeout = 1\nlockstep_wait_limit = 1\nhandshake_timeout = 1\nmax_connections_per_ip = 4\n", &dir, &[]);
    let addr = server.url.trim_start_matches("http://").to_string();
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("p", small_config(proto::Mode::Realtime, 10))).await.unwrap().session_id;

    // A stream that goes quiet is ended, and what it sent is kept.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut raw = c.inner().clone();
    let call = tokio::spawn(async move { raw.stream_transitions(tokio_stream::wrappers::ReceiverStream::new(rx)).await });
    tx.send(transition(&id, 0, 0)).await.unwrap();
    tx.send(transition(&id, 0, 1)).await.unwrap();
    let t = Instant::now();
    let answer = tokio::time::timeout(Duration::from_secs(5), call).await.expect("the server ends an idle stream").unwrap();
    let s = answer.expect_err("an idle stream is ended with an error");
    assert_eq!(s.code(), Code::DeadlineExceeded, "{s:?}");
    assert!(s.message().contains("limits.stream_idle_timeout"), "{s:?}");
    assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    drop(tx);
    assert_eq!(c.status(&id).await.unwrap().transitions_stored, 2, "what the idle stream sent is stored");

    // A connection that never sends its preface is closed after the handshake timeout.
    let mut silent = TcpStream::connect(&addr).unwrap();
    silent.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let t = Instant::now();
    let mut buf = [0u8; 1];
    assert_eq!(silent.read(&mut buf).map_err(|e| e.kind()), Ok(0), "the server should close a silent connection");
    assert!(t.elapsed() > Duration::from_millis(800) && t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());

    // At most four connections from this address: the client's own and three silent ones;
    // a fifth is closed at once.
    let held: Vec<TcpStream> = (0..3).map(|_| TcpStream::connect(&addr).unwrap()).collect();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let mut fifth = TcpStream::connect(&addr).unwrap();
    fifth.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let t = Instant::now();
    assert_eq!(fifth.read(&mut buf).map_err(|e| e.kind()), Ok(0));
    assert!(t.elapsed() < Duration::from_millis(500), "the fifth connection was not closed at accept: {:?}", t.elapsed());
    drop(held);
    tokio::time::sleep(Duration::from_millis(200)).await;
    c.plan(&id, &[1.0, 0.0, 0.0], false, false).await.expect("the first connection still serves");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_oversized_frame_ends_the_stream_with_an_error_and_keeps_what_came_before() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("p", small_config(proto::Mode::Realtime, 10))).await.unwrap().session_id;
    let mut huge = transition(&id, 0, 1);
    huge.observation = vec![0.5; 300_000];
    let r = c.stream_transitions([transition(&id, 0, 0), huge, transition(&id, 0, 2)]).await;
    let s = r.expect_err("a stream cut short by an unreadable frame must not answer OK");
    assert!(s.message().contains("transition 1") && s.message().contains("the 1 transitions before it were stored"), "{s:?}");
    assert_eq!(c.status(&id).await.unwrap().transitions_stored, 1);

    // The unknown-mode error names the field once.
    let mut cfg = small_config(proto::Mode::Realtime, 10);
    cfg.mode = 99;
    let s = c.create_session(pendulum_spec("m", cfg)).await.unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s.message().starts_with("config.mode:"), "{s:?}");

    // An expired deadline is DEADLINE_EXCEEDED, never tonic's CANCELLED. A tonic or grpcio
    // client runs its own timer and reports its own code, so the call is made over raw
    // HTTP/2, where only the server's answer arrives.
    let heavy = AgentConfig {
        planner: Some(PlannerConfig { num_samples: Some(4096), horizon: Some(16), ..Default::default() }),
        training: Some(TrainingConfig { seed_steps: Some(1), initial_updates: Some(0), updates_per_step: Some(0.0), ..Default::default() }),
        ..Default::default()
    };
    let hid = c.create_session(pendulum_spec("h", heavy)).await.unwrap().session_id;
    c.stream_transitions([transition(&hid, 0, 0)]).await.unwrap();
    let addr = server.url.trim_start_matches("http://").to_string();
    let req = proto::PlanRequest { session_id: hid.clone(), observation: vec![1.0, 0.0, 0.0], ..Default::default() };
    for ms in [1u64, 2, 3, 5, 8, 13, 21, 34] {
        for _ in 0..3 {
            let (status, message) = raw_plan(&addr, &req, &format!("{ms}m")).await;
            assert!(status == "4" || status == "0", "{ms} ms: grpc-status {status} ({message}); 4 is DEADLINE_EXCEEDED, 1 CANCELLED");
        }
    }
}

/// One unary Plan over raw HTTP/2 with a `grpc-timeout` header and no client-side timer; the
/// server's `grpc-status` and `grpc-message`.
async fn raw_plan(addr: &str, req: &proto::PlanRequest, timeout: &str) -> (String, String) {
    use prost::Message;
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (mut h2, conn) = h2::client::handshake(tcp).await.unwrap();
    tokio::spawn(conn);
    let request = http::Request::builder()
        .method("POST")
        .uri(format!("http://{addr}/gpmpc.v1.Planner/Plan"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .header("grpc-timeout", timeout)
        .body(())
        .unwrap();
    let (response, mut body) = h2.send_request(request, false).unwrap();
    let msg = req.encode_to_vec();
    let mut frame = vec![0u8];
    frame.extend_from_slice(&(msg.len() as u32).to_be_bytes());
    frame.extend_from_slice(&msg);
    body.send_data(bytes::Bytes::from(frame), true).unwrap();
    let response = response.await.unwrap();
    let headers = response.headers().clone();
    let mut recv = response.into_body();
    while let Some(chunk) = recv.data().await {
        let chunk = chunk.unwrap();
        let _ = recv.flow_control().release_capacity(chunk.len());
    }
    let trailers = recv.trailers().await.unwrap().unwrap_or_default();
    // A trailers-only answer carries the status in the headers.
    let get = |k: &str| trailers.get(k).or_else(|| headers.get(k)).map(|v| v.to_str().unwrap().to_string()).unwrap_or_default();
    (get("grpc-status"), get("grpc-message"))
}

/// Arbitrary configurations, as a careless client might send them: every one is either
/// refused with a code and a named field, or accepted and then planned for within its
/// deadline (+ 50 ms), and the server's peak memory stays under its configured total.
#[test]
fn arbitrary_accepted_configs_plan_by_their_deadline_within_the_memory_total() {
    use proptest::prelude::*;
    use proptest::test_runner::{Config, TestRunner};
    const TOTAL: u64 = 1 << 30;
    let dir = TempDir::new("hostile-prop");
    let server = server_with(&format!("[limits]\nmax_session_bytes = {}\nmax_total_bytes = {TOTAL}\n", TOTAL / 2), &dir, &[]);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let client = rt.block_on(server.client());
    let kernels = prop_oneof![Just("none"), Just("rbf"), Just("matern32"), Just("sm4")];
    let strategy = (
        // Mostly sizes a server admits, and now and then one it must refuse.
        (
            1u32..=64,
            1u32..=8,
            prop_oneof![4 => 8u32..=256, 1 => 256u32..=2048],
            prop_oneof![4 => 1u32..=2048, 1 => 2048u32..=65_536],
            0u32..=256,
            1u32..=16,
            1u32..=8,
        ),
        (1u32..=512, prop_oneof![4 => 16u32..=200_000, 1 => 200_000u32..=10_000_000], kernels, 1u32..=512, prop_oneof![Just(0u32), 512u32..=4096], 2u32..=512),
    );
    let mut runner = TestRunner::new(Config { cases: 48, failure_persistence: None, ..Config::default() });
    let (accepted, refused) = (std::cell::Cell::new(0), std::cell::Cell::new(0));
    runner
        .run(&strategy, |((ds, da, hidden, samples, pi, horizon, iterations), (batch, capacity, kernel, m, fps, subsample))| {
            let config = AgentConfig {
                planner: Some(PlannerConfig {
                    num_samples: Some(samples),
                    num_policy_trajectories: Some(pi),
                    num_elites: Some(samples.min(64)),
                    horizon: Some(horizon),
                    iterations: Some(iterations),
                    ..Default::default()
                }),
                model: Some(ModelConfig { hidden_dim: Some(hidden) }),
                training: Some(TrainingConfig {
                    batch_size: Some(batch),
                    seed_steps: Some(1),
                    initial_updates: Some(1),
                    updates_per_step: Some(0.0),
                    replay_capacity: Some(capacity.max(horizon + 1)),
                    ..Default::default()
                }),
                mode: proto::Mode::Realtime as i32,
                gp: Some(GpConfig {
                    kernel: Some(kernel.into()),
                    num_inducing_points: Some(m),
                    fps_candidates: Some(if fps == 0 { 0 } else { fps.max(m) }),
                    mll_subsample: Some(subsample),
                    ..Default::default()
                }),
            };
            let mut c = client.clone();
            rt.block_on(async {
                let name = format!("p{}", accepted.get() + refused.get());
                let created = match c.create_session(spec(&name, ds, da, config)).await {
                    Ok(s) => s,
                    Err(s) => {
                        refused.set(refused.get() + 1);
                        prop_assert!(matches!(s.code(), Code::InvalidArgument | Code::ResourceExhausted), "{s:?}");
                        prop_assert!(s.message().starts_with("config."), "the refusal names no field: {s:?}");
                        return Ok(());
                    }
                };
                accepted.set(accepted.get() + 1);
                let id = created.session_id;
                let t = proto::Transition {
                    session_id: id.clone(),
                    episode: 0,
                    step: 0,
                    observation: vec![0.1; ds as usize],
                    action: vec![0.0; da as usize],
                    reward: 0.0,
                    next_observation: vec![0.2; ds as usize],
                    terminated: false,
                    truncated: false,
                };
                c.stream_transitions([t]).await.unwrap();
                let deadline = Duration::from_millis(300);
                let started = Instant::now();
                let r =
                    c.plan_with(proto::PlanRequest { session_id: id.clone(), observation: vec![0.1; ds as usize], ..Default::default() }, Some(deadline)).await;
                let took = started.elapsed();
                prop_assert!(took < deadline + Duration::from_millis(50), "answered after {took:?}");
                if let Err(s) = &r {
                    prop_assert_eq!(s.code(), Code::DeadlineExceeded, "{:?}", s);
                }
                let (_, peak) = memory_of(server.child.id());
                prop_assert!(peak < TOTAL, "peak RSS {peak} over the configured total {TOTAL}");
                c.delete_session(&id).await.unwrap();
                Ok(())
            })
        })
        .unwrap();
    let (accepted, refused) = (accepted.get(), refused.get());
    eprintln!("{accepted} accepted, {refused} refused");
    assert!(accepted >= 10 && refused >= 1, "the strategy should exercise both sides: {accepted} accepted, {refused} refused");
}
