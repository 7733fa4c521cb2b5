//! The client and the `gpmpc` CLI against an in-process mock of the Planner service.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gpmpc_client::load::{self, LoadConfig};
use gpmpc_client::proto::planner_server::{Planner, PlannerServer};
use gpmpc_client::proto::*;
use gpmpc_client::{ClientError, GpmpcClient, SessionSpec};
use tonic::{Code, Request, Response, Status, Streaming};

const OBS_DIM: u32 = 3;

struct Svc(Arc<Mock>);

impl std::ops::Deref for Svc {
    type Target = Mock;
    fn deref(&self) -> &Mock {
        &self.0
    }
}

#[derive(Default)]
struct Mock {
    sessions: Mutex<BTreeMap<String, String>>, // id -> name
    plans: AtomicU64,
    stored: AtomicU64,
}

#[tonic::async_trait]
impl Planner for Svc {
    async fn create_session(
        &self,
        req: Request<CreateSessionRequest>,
    ) -> Result<Response<CreateSessionResponse>, Status> {
        let r = req.into_inner();
        if r.action_low.len() != r.action_dim as usize {
            return Err(Status::invalid_argument("action_low"));
        }
        let id = format!("id-{}", r.name);
        let created = self.sessions.lock().unwrap().insert(id.clone(), r.name).is_none();
        Ok(Response::new(CreateSessionResponse {
            session_id: id,
            created,
            config: Some(EffectiveConfig { horizon: 5, ..Default::default() }),
        }))
    }

    async fn plan(&self, req: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        let r = req.into_inner();
        if r.session_id == "slow" {
            tokio::time::sleep(Duration::from_millis(500)).await;
        } else if !self.sessions.lock().unwrap().contains_key(&r.session_id) {
            return Err(Status::not_found(format!("no session {}", r.session_id)));
        }
        if r.observation.len() != OBS_DIM as usize {
            return Err(Status::invalid_argument("observation has the wrong length"));
        }
        if r.observation.iter().any(|x| !(-1.0..=1.0).contains(x)) && r.session_id != "id-cli" {
            return Err(Status::invalid_argument("load observations must lie in [-1, 1]"));
        }
        self.plans.fetch_add(1, Ordering::Relaxed);
        Ok(Response::new(PlanResponse {
            action: vec![0.25],
            model_version: 7,
            planning_time_us: 1234,
            value_estimate: -3.5,
            random: false,
        }))
    }

    async fn stream_transitions(
        &self,
        req: Request<Streaming<Transition>>,
    ) -> Result<Response<StreamTransitionsResponse>, Status> {
        let mut stream = req.into_inner();
        let mut out = StreamTransitionsResponse::default();
        while let Some(t) = stream.message().await? {
            if t.observation.len() == OBS_DIM as usize {
                out.accepted += 1;
                self.stored.fetch_add(1, Ordering::Relaxed);
            } else {
                out.rejected += 1;
                if out.first_rejection.is_empty() {
                    out.first_rejection = format!("step {}: bad observation", t.step);
                }
            }
        }
        Ok(Response::new(out))
    }

    async fn get_status(
        &self,
        req: Request<GetStatusRequest>,
    ) -> Result<Response<SessionStatus>, Status> {
        let id = req.into_inner().session_id;
        let name = match self.sessions.lock().unwrap().get(&id) {
            Some(n) => n.clone(),
            None if id == "slow" => "slow".into(),
            None => return Err(Status::not_found(format!("no session {id}"))),
        };
        Ok(Response::new(SessionStatus {
            session_id: id,
            name,
            model_version: 7,
            transitions_stored: self.stored.load(Ordering::Relaxed),
            plans_served: self.plans.load(Ordering::Relaxed),
            mode: Mode::Lockstep as i32,
            observation_dim: OBS_DIM,
            action_dim: 1,
            trainer_state: "seeding".into(),
            latest_losses: Some(Losses { reward: 0.5, value: 0.25, dynamics: 1.0, policy: -2.0 }),
            ..Default::default()
        }))
    }

    async fn list_sessions(
        &self,
        _req: Request<ListSessionsRequest>,
    ) -> Result<Response<ListSessionsResponse>, Status> {
        let sessions = self
            .sessions
            .lock()
            .unwrap()
            .iter()
            .map(|(id, name)| SessionSummary {
                session_id: id.clone(),
                name: name.clone(),
                observation_dim: OBS_DIM,
                action_dim: 1,
                model_version: 7,
                transitions_stored: 0,
            })
            .collect();
        Ok(Response::new(ListSessionsResponse { sessions }))
    }

    async fn delete_session(
        &self,
        req: Request<DeleteSessionRequest>,
    ) -> Result<Response<DeleteSessionResponse>, Status> {
        let id = req.into_inner().session_id;
        match self.sessions.lock().unwrap().remove(&id) {
            Some(_) => Ok(Response::new(DeleteSessionResponse {})),
            None => Err(Status::not_found(format!("no session {id}"))),
        }
    }
}

async fn start_mock() -> (SocketAddr, Arc<Mock>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let mock = Arc::new(Mock::default());
    let svc = PlannerServer::new(Svc(mock.clone()));
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(svc)
            .serve_with_incoming(tonic::transport::server::TcpIncoming::from(listener)),
    );
    (addr, mock)
}

fn spec(name: &str) -> SessionSpec {
    SessionSpec {
        name: name.into(),
        observation_dim: OBS_DIM,
        action_dim: 1,
        action_low: vec![-2.0],
        action_high: vec![2.0],
        seed: 1,
        config: None,
    }
}

fn transition(step: u64, obs_len: usize) -> Transition {
    Transition {
        session_id: "id-a".into(),
        episode: 0,
        step,
        observation: vec![0.0; obs_len],
        action: vec![0.0],
        reward: -1.0,
        next_observation: vec![0.0; obs_len],
        terminated: false,
        truncated: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unary_calls_round_trip() {
    let (addr, _mock) = start_mock().await;
    let mut c = GpmpcClient::connect(format!("http://{addr}")).await.unwrap();
    let s = c.create_session(spec("a")).await.unwrap();
    assert_eq!((s.session_id.as_str(), s.created), ("id-a", true));
    assert_eq!(s.config.unwrap().horizon, 5);
    assert!(!c.create_session(spec("a")).await.unwrap().created);

    let p = c.plan("id-a", &[0.1, 0.2, 0.3], true, false).await.unwrap();
    assert_eq!((p.action, p.model_version), (vec![0.25], 7));
    let e = c.plan("id-a", &[0.1], false, false).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);

    let st = c.status("id-a").await.unwrap();
    assert_eq!((st.observation_dim, st.plans_served), (OBS_DIM, 1));
    assert_eq!(c.list_sessions().await.unwrap().len(), 1);
    c.delete_session("id-a").await.unwrap();
    assert_eq!(c.delete_session("id-a").await.unwrap_err().code(), Code::NotFound);
    assert!(c.list_sessions().await.unwrap().is_empty());

    // Without a scheme, http:// is assumed.
    let mut c2 = GpmpcClient::connect(addr.to_string()).await.unwrap();
    assert!(c2.list_sessions().await.unwrap().is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deadline_is_deadline_exceeded() {
    let (addr, _mock) = start_mock().await;
    let mut c = GpmpcClient::connect(format!("http://{addr}")).await.unwrap();
    let req = PlanRequest {
        session_id: "slow".into(),
        observation: vec![0.0; 3],
        ..Default::default()
    };
    let t0 = Instant::now();
    let e = c.plan_with(req, Some(Duration::from_millis(30))).await.unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");
    assert!(t0.elapsed() < Duration::from_millis(400));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn transition_streams() {
    let (addr, mock) = start_mock().await;
    let mut c = GpmpcClient::connect(format!("http://{addr}")).await.unwrap();

    let r = c
        .stream_transitions((0..10).map(|i| transition(i, if i == 4 { 1 } else { 3 })))
        .await
        .unwrap();
    assert_eq!((r.accepted, r.rejected), (9, 1));
    assert_eq!(r.first_rejection, "step 4: bad observation");

    let tx = c.open_transition_stream_with_buffer(4);
    for i in 0..100 {
        tx.send(transition(i, 3)).await.unwrap();
    }
    let r = tx.finish().await.unwrap();
    assert_eq!((r.accepted, r.rejected), (100, 0));
    assert_eq!(mock.stored.load(Ordering::Relaxed), 109);

    // An empty stream is a valid call.
    let r = c.open_transition_stream().finish().await.unwrap();
    assert_eq!((r.accepted, r.rejected), (0, 0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn load_runs_for_its_duration() {
    let (addr, mock) = start_mock().await;
    let mut c = GpmpcClient::connect(format!("http://{addr}")).await.unwrap();
    c.create_session(spec("l")).await.unwrap();

    let cfg = LoadConfig {
        session_id: "id-l".into(),
        concurrency: 4,
        duration: Duration::from_millis(300),
        timeout: Some(Duration::from_secs(1)),
        seed: 3,
    };
    let r = load::run(&c, &cfg).await.unwrap();
    assert!(r.calls > 0 && r.calls == r.ok, "{r:?}");
    assert!(r.errors_by_code.is_empty(), "{r:?}");
    // Calls abandoned when the window closed may still have been served (one per caller).
    let served = mock.plans.load(Ordering::Relaxed);
    assert!(served >= r.calls && served <= r.calls + 4, "{served} {r:?}");
    assert!(r.p50_us <= r.p90_us && r.p90_us <= r.p99_us && r.p99_us <= r.max_us);
    assert!(r.duration_s >= 0.3 && r.duration_s < 1.0, "{r:?}");
    assert!(r.throughput_per_s > 0.0);

    // Every call past its deadline: counted by code, and the run still ends on time.
    let cfg = LoadConfig {
        session_id: "slow".into(),
        concurrency: 3,
        duration: Duration::from_millis(250),
        timeout: Some(Duration::from_millis(20)),
        seed: 0,
    };
    let r = load::run(&c, &cfg).await.unwrap();
    assert_eq!(r.ok, 0);
    assert!(r.errors_by_code.get("DEADLINE_EXCEEDED").copied().unwrap_or(0) >= 3, "{r:?}");
    assert_eq!(r.errors_by_code.len(), 1, "{r:?}");
    assert!(r.duration_s < 0.5, "{r:?}");

    // No deadline: a call in flight when the window closes is abandoned, not awaited.
    let cfg = LoadConfig { timeout: None, ..cfg };
    let r = load::run(&c, &cfg).await.unwrap();
    assert_eq!(r.calls, 0);
    assert!(r.duration_s < 0.45, "{r:?}");

    // Unknown session: GetStatus fails before any load.
    let cfg = LoadConfig { session_id: "nope".into(), ..cfg };
    match load::run(&c, &cfg).await {
        Err(ClientError::Rpc(s)) => assert_eq!(s.code(), Code::NotFound),
        other => panic!("{other:?}"),
    }
}

fn gpmpc(addr: SocketAddr, args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_gpmpc"))
        .env("GPMPC_SERVER", format!("http://{addr}"))
        .args(args)
        .output()
        .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cli_against_mock() {
    let (addr, _mock) = start_mock().await;
    let mut c = GpmpcClient::connect(format!("http://{addr}")).await.unwrap();
    c.create_session(spec("cli")).await.unwrap();

    let run = |args: &'static [&'static str]| {
        tokio::task::spawn_blocking(move || gpmpc(addr, args))
    };
    let text = |o: &std::process::Output| {
        format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
    };

    let o = run(&["sessions"]).await.unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("id-cli"), "{}", text(&o));

    let o = run(&["status", "--session", "id-cli", "--json"]).await.unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["mode"], "MODE_LOCKSTEP");
    assert_eq!(v["latest_losses"]["policy"], -2.0);

    let o = run(&["status", "--session", "id-cli"]).await.unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("trainer state:"), "{}", text(&o));

    let o = run(&["plan", "--session", "id-cli", "--obs", "-1.5,0.2,3", "--timeout-ms", "500"])
        .await
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("0.250000") && out.contains("1.23 ms"), "{out}");

    let o = run(&["plan", "--session", "nope", "--obs", "1,2,3"]).await.unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("NOT_FOUND"), "{}", text(&o));

    let o = run(&["plan", "--session", "id-cli", "--obs", "1,x"]).await.unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a number"), "{}", text(&o));

    let o = run(&["load", "--session", "id-cli", "--concurrency", "2", "--duration", "200ms", "--json"])
        .await
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["calls"].as_u64().unwrap() > 0, "{v}");

    let o = run(&["load", "--session", "id-cli", "--duration", "100ms"]).await.unwrap();
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("p99"), "{}", text(&o));

    // Nothing listens on port 1: a clear error, non-zero exit.
    let o = tokio::task::spawn_blocking(|| {
        std::process::Command::new(env!("CARGO_BIN_EXE_gpmpc"))
            .args(["--server", "http://127.0.0.1:1", "sessions"])
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("cannot connect"), "{}", text(&o));
}
