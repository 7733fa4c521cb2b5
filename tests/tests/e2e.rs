//! End-to-end: the real `gpmpc-server` binary on a loopback port, driven by the client
//! library. Every bad-input case asserts its status code and that the server kept serving
//! and stored nothing it rejected.

mod common;

use std::time::{Duration, Instant};

use common::{pendulum_spec, small_config, transition, ServerProcess};
use gpmpc_client::proto::{self, AgentConfig, TrainingConfig};
use gpmpc_client::{GpmpcClient, SessionSpec, CLIENT_TIMER_MESSAGE};
use tonic::Code;

fn assert_code<T: std::fmt::Debug>(r: Result<T, tonic::Status>, code: Code, field: &str) {
    match r {
        Ok(v) => panic!("expected {code:?} naming {field:?}, got Ok({v:?})"),
        Err(s) => {
            assert_eq!(s.code(), code, "{s:?}");
            assert!(s.message().contains(field), "message {:?} does not name {field:?}", s.message());
        }
    }
}

async fn stored(client: &mut GpmpcClient, id: &str) -> u64 {
    client.status(id).await.expect("status").transitions_stored
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_lifecycle_plan_stream_status_delete() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;

    let created = c.create_session(pendulum_spec("pend", small_config(proto::Mode::Realtime, 20))).await.unwrap();
    assert!(created.created);
    let eff = created.config.expect("effective config");
    assert_eq!((eff.num_samples, eff.hidden_dim, eff.seed_steps, eff.horizon), (64, 32, 20, 5));
    // Idempotent by name and spec.
    let again = c.create_session(pendulum_spec("pend", small_config(proto::Mode::Realtime, 20))).await.unwrap();
    assert_eq!((again.session_id.as_str(), again.created), (created.session_id.as_str(), false));
    let id = created.session_id;

    // Seeding: uniform random actions inside the bounds.
    for _ in 0..20 {
        let p = c.plan(&id, &[1.0, 0.0, 0.0], false, true).await.unwrap();
        assert!(p.random);
        assert!((-2.0..=2.0).contains(&p.action[0]), "{:?}", p.action);
    }

    let ack = c.stream_transitions((0..30).map(|s| transition(&id, 0, s))).await.unwrap();
    assert_eq!((ack.accepted, ack.rejected, ack.first_rejection.as_str()), (30, 0, ""));

    // Past seeding the trainer catches up on its own (real-time mode) and publishes.
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        let s = c.status(&id).await.unwrap();
        if s.updates_done >= s.updates_due && s.model_version > 0 {
            break s;
        }
        assert!(Instant::now() < deadline, "trainer did not catch up: {s:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(status.transitions_stored, 30);
    assert_eq!(status.updates_due, 30, "20 initial + 1 per step after seeding");
    assert_eq!(status.mode, proto::Mode::Realtime as i32);
    let losses = status.latest_losses.unwrap();
    assert!(losses.reward.is_finite() && losses.value.is_finite() && losses.dynamics.is_finite() && losses.policy.is_finite());

    let p = c.plan(&id, &[1.0, 0.0, 0.0], true, false).await.unwrap();
    assert!(!p.random);
    assert!((-2.0..=2.0).contains(&p.action[0]));
    assert!(p.model_version >= 1 && p.value_estimate.is_finite() && p.planning_time_us > 0);
    let s = c.status(&id).await.unwrap();
    assert_eq!(s.plans_served, 21);
    // 20 seeding answers take ~0 us; the planned one dominates the tail.
    assert!(s.plan_latency_p99_us > 0 && s.plan_latency_p99_us >= s.plan_latency_p50_us);

    let list = c.list_sessions().await.unwrap();
    assert_eq!(list.len(), 1);
    assert_eq!((list[0].name.as_str(), list[0].transitions_stored), ("pend", 30));

    c.delete_session(&id).await.unwrap();
    assert_code(c.status(&id).await, Code::NotFound, "session_id");
    assert!(c.list_sessions().await.unwrap().is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_clear_codes_and_stores_nothing() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let cfg = || small_config(proto::Mode::Realtime, 1000);
    let id = c.create_session(pendulum_spec("good", cfg())).await.unwrap().session_id;

    // CreateSession.
    let mut other = pendulum_spec("good", cfg());
    other.seed = 8;
    assert_code(c.create_session(other).await, Code::AlreadyExists, "name");
    let bad = |f: &dyn Fn(&mut SessionSpec)| {
        let mut s = pendulum_spec("bad", cfg());
        f(&mut s);
        s
    };
    assert_code(c.create_session(bad(&|s| s.name = String::new())).await, Code::InvalidArgument, "name");
    assert_code(c.create_session(bad(&|s| s.name = "has space".into())).await, Code::InvalidArgument, "name");
    assert_code(c.create_session(bad(&|s| s.observation_dim = 0)).await, Code::InvalidArgument, "observation_dim");
    assert_code(c.create_session(bad(&|s| s.action_dim = 100_000)).await, Code::InvalidArgument, "action_dim");
    assert_code(c.create_session(bad(&|s| s.action_low = vec![2.0])).await, Code::InvalidArgument, "action_low[0]");
    assert_code(c.create_session(bad(&|s| s.action_high = vec![2.0, 3.0])).await, Code::InvalidArgument, "action_high");
    assert_code(c.create_session(bad(&|s| s.action_low = vec![f32::NEG_INFINITY])).await, Code::InvalidArgument, "action_low[0]");
    let with_cfg = |f: &dyn Fn(&mut AgentConfig)| {
        let mut a = cfg();
        f(&mut a);
        pendulum_spec("bad", a)
    };
    assert_code(c.create_session(with_cfg(&|a| a.planner.as_mut().unwrap().horizon = Some(0))).await, Code::InvalidArgument, "config.planner.horizon");
    assert_code(
        c.create_session(with_cfg(&|a| a.planner.as_mut().unwrap().temperature = Some(f32::NAN))).await,
        Code::InvalidArgument,
        "config.planner.temperature",
    );
    assert_code(
        c.create_session(with_cfg(&|a| a.planner.as_mut().unwrap().num_elites = Some(10_000))).await,
        Code::InvalidArgument,
        "config.planner.num_elites",
    );
    assert_code(
        c.create_session(with_cfg(&|a| a.training.as_mut().unwrap().learning_rate = Some(-1.0))).await,
        Code::InvalidArgument,
        "config.training.learning_rate",
    );
    assert_code(c.create_session(with_cfg(&|a| a.mode = 9)).await, Code::InvalidArgument, "config.mode");

    // Plan.
    assert_code(c.plan(&id, &[1.0, 0.0], false, true).await, Code::InvalidArgument, "observation");
    assert_code(c.plan(&id, &[], false, true).await, Code::InvalidArgument, "observation");
    assert_code(c.plan(&id, &[1.0, f32::NAN, 0.0], false, true).await, Code::InvalidArgument, "observation[1]");
    assert_code(c.plan(&id, &[1.0, 0.0, f32::INFINITY], false, true).await, Code::InvalidArgument, "observation[2]");
    assert_code(c.plan("no-such-session", &[1.0, 0.0, 0.0], false, true).await, Code::NotFound, "session_id");
    assert_code(c.plan("", &[1.0, 0.0, 0.0], false, true).await, Code::InvalidArgument, "session_id");
    let wait = proto::PlanRequest { session_id: id.clone(), observation: vec![1.0, 0.0, 0.0], wait_for_transitions: Some(5), ..Default::default() };
    assert_code(c.plan_with(wait, None).await, Code::FailedPrecondition, "wait_for_transitions");
    // Oversized: 2M floats is far over the 1 MiB default message limit.
    let huge = vec![0.5f32; 2_000_000];
    let r = c.plan(&id, &huge, false, true).await;
    assert_eq!(r.unwrap_err().code(), Code::OutOfRange, "tonic's code for a message over the limit");

    // StreamTransitions: the bad ones are counted with a reason, the good ones stored.
    let mut nan_reward = transition(&id, 0, 1);
    nan_reward.reward = f64::NAN;
    let mut short_obs = transition(&id, 0, 2);
    short_obs.observation.pop();
    let mut inf_next = transition(&id, 0, 3);
    inf_next.next_observation[0] = f32::INFINITY;
    let mut wide_action = transition(&id, 0, 4);
    wide_action.action.push(0.0);
    let unknown = transition("no-such-session", 0, 5);
    let batch = vec![transition(&id, 0, 0), nan_reward, short_obs, inf_next, wide_action, unknown];
    let ack = c.stream_transitions(batch).await.unwrap();
    assert_eq!((ack.accepted, ack.rejected), (1, 5));
    assert!(ack.first_rejection.contains("reward"), "{}", ack.first_rejection);
    for (t, field) in [
        (
            {
                let mut t = transition(&id, 1, 0);
                t.observation.pop();
                t
            },
            "observation",
        ),
        (
            {
                let mut t = transition(&id, 1, 0);
                t.next_observation[2] = f32::NAN;
                t
            },
            "next_observation[2]",
        ),
        (
            {
                let mut t = transition(&id, 1, 0);
                t.action = vec![];
                t
            },
            "action",
        ),
        (transition("nope", 1, 0), "session_id"),
    ] {
        let ack = c.stream_transitions([t]).await.unwrap();
        assert_eq!((ack.accepted, ack.rejected), (0, 1));
        assert!(ack.first_rejection.contains(field), "{:?} does not name {field}", ack.first_rejection);
    }
    assert_eq!(stored(&mut c, &id).await, 1, "only the valid transition entered the replay");
    let empty = c.stream_transitions(Vec::new()).await.unwrap();
    assert_eq!((empty.accepted, empty.rejected), (0, 0));

    // GetStatus / DeleteSession.
    assert_code(c.status("nope").await, Code::NotFound, "session_id");
    assert_code(c.status("").await, Code::InvalidArgument, "session_id");
    assert_code(c.delete_session("nope").await, Code::NotFound, "session_id");

    // Still serving, and the good session is intact.
    let p = c.plan(&id, &[1.0, 0.0, 0.0], false, true).await.unwrap();
    assert!((-2.0..=2.0).contains(&p.action[0]));
    assert_eq!(c.list_sessions().await.unwrap().len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadlines_are_answered_in_time() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    // Full-size planner, no seeding: every plan runs the whole MPPI (tens of ms).
    let cfg = AgentConfig { training: Some(TrainingConfig { seed_steps: Some(0), ..Default::default() }), ..Default::default() };
    let id = c.create_session(pendulum_spec("deadline", cfg)).await.unwrap().session_id;
    c.plan(&id, &[1.0, 0.0, 0.0], true, true).await.unwrap();
    // 10 ms cannot fit a full plan. The server answers 2 ms before the deadline, so its
    // DEADLINE_EXCEEDED arrives before the client's own timer (set from the same header) cancels
    // the call, unless the machine delays the answer by more than that: other tests' servers
    // share these cores. Each try must be answered in time either way, and the server's own
    // refusal must arrive on one of them.
    let mut refused_by_server = 0;
    for _ in 0..5 {
        let req = proto::PlanRequest { session_id: id.clone(), observation: vec![1.0, 0.0, 0.0], explore: true, ..Default::default() };
        let started = Instant::now();
        let r = c.plan_with(req, Some(Duration::from_millis(10))).await;
        let took = started.elapsed();
        let status = r.expect_err("a 10 ms deadline cannot fit a full plan");
        assert!(took < Duration::from_millis(50), "answered after {took:?}");
        assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
        if status.message() != CLIENT_TIMER_MESSAGE {
            refused_by_server += 1;
        }
    }
    assert!(refused_by_server > 0, "the server's DEADLINE_EXCEEDED never beat the client's timer in 5 tries");
    // A generous deadline is met.
    let ok = c
        .plan_with(proto::PlanRequest { session_id: id, observation: vec![1.0, 0.0, 0.0], ..Default::default() }, Some(Duration::from_secs(10)))
        .await
        .unwrap();
    assert_eq!(ok.action.len(), 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lockstep_plans_wait_for_the_trainer() {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("lock", small_config(proto::Mode::Lockstep, 12))).await.unwrap().session_id;
    let stream = c.open_transition_stream();
    for s in 0..25 {
        stream.send(transition(&id, 0, s)).await.unwrap();
    }
    // The plan names how many transitions it has sent, so it cannot overtake the stream.
    let req =
        proto::PlanRequest { session_id: id.clone(), observation: vec![1.0, 0.0, 0.0], explore: true, wait_for_transitions: Some(25), ..Default::default() };
    let p = c.plan_with(req, None).await.unwrap();
    let s = c.status(&id).await.unwrap();
    assert_eq!(s.transitions_stored, 25);
    assert_eq!(s.updates_due, 25);
    assert_eq!(s.updates_done, 25, "the plan was answered only after every due update");
    assert!(p.model_version >= 1 && !p.random);
    assert_eq!(stream.finish().await.unwrap().accepted, 25);
}

/// A GP-corrected lockstep session: a refit follows every episode end and the plan that opens
/// the next episode waits for it; status reports it and the hyperparameters it used; plans
/// stay finite and inside the bounds. Its hyperparameters step in softplus coordinates.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gp_corrected_lockstep_session_refits_after_each_episode() {
    let gp = proto::GpConfig {
        kernel: Some("matern32".into()),
        num_inducing_points: Some(24),
        mll_subsample: Some(32),
        softplus_hyperparameters: Some(true),
        ..Default::default()
    };
    refits_after_each_episode(gp, "gp-lock").await;
}

/// The same with deep kernel learning (2 features per output from a 16-wide extractor): the
/// effective config says so, and a deep kernel without inducing points of its own per output,
/// or with more features than the bound, is refused by name.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deep_kernel_lockstep_session_refits_after_each_episode() {
    let gp = proto::GpConfig {
        kernel: Some("rbf".into()),
        num_inducing_points: Some(24),
        mll_subsample: Some(32),
        per_output_inducing: Some(true),
        dkl_latent_dim: Some(2),
        dkl_hidden_dim: Some(16),
        ..Default::default()
    };
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    for (changes, field) in [
        (proto::GpConfig { per_output_inducing: Some(false), ..gp.clone() }, "config.gp.per_output_inducing"),
        (proto::GpConfig { dkl_latent_dim: Some(33), ..gp.clone() }, "config.gp.dkl_latent_dim"),
        (proto::GpConfig { dkl_weight_decay: Some(f64::NAN), ..gp.clone() }, "config.gp.dkl_weight_decay"),
    ] {
        let mut cfg = small_config(proto::Mode::Lockstep, 20);
        cfg.gp = Some(changes);
        assert_code(c.create_session(pendulum_spec("dkl-bad", cfg)).await, Code::InvalidArgument, field);
    }
    assert!(c.list_sessions().await.unwrap().is_empty(), "a refused spec creates nothing");
    drop(server);
    refits_after_each_episode(gp, "dkl-lock").await;
}

async fn refits_after_each_episode(gp: proto::GpConfig, name: &str) {
    let server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    let mut cfg = small_config(proto::Mode::Lockstep, 20);
    cfg.gp = Some(gp.clone());
    let created = c.create_session(pendulum_spec(name, cfg)).await.unwrap();
    let eff = created.config.as_ref().unwrap();
    assert_eq!(
        (eff.gp_kernel.as_str(), eff.gp_dkl_latent_dim, eff.gp_dkl_hidden_dim, eff.gp_softplus_hyperparameters),
        (gp.kernel.as_deref().unwrap(), gp.dkl_latent_dim.unwrap_or(0), gp.dkl_hidden_dim.unwrap_or(256), gp.softplus_hyperparameters.unwrap_or(false))
    );
    // Each output's kernel sees the state-action row (3 + 1), or its deep-kernel features.
    let inputs = gp.dkl_latent_dim.unwrap_or(4);
    let mut previous: Option<proto::GpStatus> = None;
    let id = created.session_id;
    let status = c.status(&id).await.unwrap();
    let gp = status.gp.expect("a GP session reports its correction");
    assert!(!gp.active && gp.refits_done == 0, "{gp:?}");

    let stream = c.open_transition_stream();
    let mut sent = 0u64;
    for episode in 0..3u64 {
        for step in 0..20u64 {
            let mut t = transition(&id, episode, step);
            t.truncated = step == 19;
            stream.send(t).await.unwrap();
            sent += 1;
        }
        let req = proto::PlanRequest {
            session_id: id.clone(),
            observation: vec![1.0, 0.0, 0.0],
            explore: true,
            episode_start: true,
            wait_for_transitions: Some(sent),
            ..Default::default()
        };
        let p = c.plan_with(req, None).await.unwrap();
        assert!(p.action.iter().all(|a| a.is_finite() && (-2.0..=2.0).contains(a)), "{p:?}");
        let s = c.status(&id).await.unwrap();
        let gp = s.gp.unwrap();
        // Seeding ends with the first episode (20 steps): one refit per episode end from then on.
        assert_eq!(gp.refits_done, episode + 1, "{gp:?}");
        assert!(gp.active && gp.last_error.is_empty(), "{gp:?}");
        assert_eq!(gp.refit_transitions, sent, "the refit conditioned on every stored transition");
        assert_eq!(gp.num_inducing_points.len(), 4, "3 next-state outputs + reward");
        assert!(gp.num_inducing_points.iter().all(|&m| (1..=24).contains(&m)), "{gp:?}");
        assert!(gp.last_refit_seconds > 0.0 && gp.last_mll.is_finite(), "{gp:?}");
        assert_eq!((gp.noise.len(), gp.outputscale.len(), gp.lengthscale_inputs, gp.lengthscales.len()), (4, 4, inputs, 4 * inputs as usize), "{gp:?}");
        assert!(gp.noise.iter().all(|&v| v.is_finite() && v > 1e-4), "the noise stays above its floor: {gp:?}");
        assert!(gp.outputscale.iter().chain(&gp.lengthscales).all(|&v| v.is_finite() && v > 0.0), "{gp:?}");
        if let Some(before) = &previous {
            // An episode's updates each took a hyperparameter step before this refit.
            assert!(gp.noise != before.noise && gp.lengthscales != before.lengthscales, "{gp:?} vs {before:?}");
        }
        previous = Some(gp);
        assert_eq!(s.updates_done, s.updates_due);
        assert_eq!(p.model_version, s.model_version, "the plan used the refit's snapshot");
    }
    assert_eq!(stream.finish().await.unwrap().accepted, sent);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_and_reflection_answer() {
    let server = ServerProcess::start(&[]);
    let channel = tonic::transport::Endpoint::from_shared(server.url.clone()).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let r = health.check(tonic_health::pb::HealthCheckRequest { service: "gpmpc.v1.Planner".into() }).await.unwrap().into_inner();
    assert_eq!(r.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);

    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        ServerReflectionRequest,
    };
    let mut refl = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
    let mut resp = refl.server_reflection_info(tokio_stream::iter([req])).await.unwrap().into_inner();
    let first = resp.message().await.unwrap().expect("one answer");
    let Some(MessageResponse::ListServicesResponse(list)) = first.message_response else { panic!("unexpected answer") };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(names.contains(&"gpmpc.v1.Planner".to_string()), "{names:?}");
    assert!(names.contains(&"grpc.health.v1.Health".to_string()), "{names:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_shuts_down_gracefully() {
    let mut server = ServerProcess::start(&[]);
    let mut c = server.client().await;
    c.create_session(pendulum_spec("term", small_config(proto::Mode::Realtime, 5))).await.unwrap();
    assert_eq!(server.terminate(Duration::from_secs(10)), Some(0));
}
