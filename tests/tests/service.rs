//! The service's protection and visibility against the real `gpmpc-server` binary on loopback:
//! TLS with a certificate made here and bearer tokens; overload answered with
//! RESOURCE_EXHAUSTED within 10 ms; one session's flood not starving another; a deleted
//! session releasing its lockstep waiters; the Prometheus `/metrics` endpoint scraped over a
//! real socket; and training threads running below planning where plans do not wait for them.

mod common;

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{bin, make_pki, pendulum_spec, small_config, TempDir};
use gpmpc_client::proto::{self, AgentConfig, TrainingConfig};
use gpmpc_client::{ConnectOptions, GpmpcClient};
use tonic::Code;

/// Two of these tests time answers to the millisecond on two cores: the tests of this file
/// run one at a time, so that no other test's server competes with them for the cores.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

const TOKEN: &str = "test-token-0123456789abcdef";
const ENV_TOKEN: &str = "env-token-fedcba9876543210";

/// A `gpmpc-server` started from a config file, its stderr kept in a file; killed on drop.
struct Server {
    child: Child,
    addr: String,
    metrics: Option<String>,
    log: PathBuf,
    _dir: TempDir,
}

impl Server {
    fn start(config: &str, dir: TempDir, env: &[(&str, &str)]) -> Self {
        let cfg = dir.join("server.toml");
        std::fs::write(&cfg, config).unwrap();
        let log = dir.join("stderr.log");
        let mut child = Command::new(bin("gpmpc-server"))
            .args(["--config", cfg.to_str().unwrap(), "--listen", "127.0.0.1:0", "--print-addr"])
            .envs(env.iter().copied())
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .expect("starting gpmpc-server");
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        out.read_line(&mut line).unwrap();
        let addr = line.trim().to_string();
        assert!(!addr.is_empty(), "no address printed; stderr: {}", std::fs::read_to_string(&log).unwrap_or_default());
        let metrics = if config.contains("metrics_listen") {
            let mut m = String::new();
            out.read_line(&mut m).unwrap();
            Some(m.trim().strip_prefix("metrics ").expect("a `metrics <addr>` line").to_string())
        } else {
            None
        };
        Server { child, addr, metrics, log, _dir: dir }
    }

    fn stderr(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    async fn client(&self) -> GpmpcClient {
        GpmpcClient::connect(format!("http://{}", self.addr)).await.expect("connect")
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

async fn tls_client(addr: &str, ca: &PathBuf, token: Option<&str>) -> Result<GpmpcClient, gpmpc_client::ClientError> {
    let options = ConnectOptions { token: token.map(str::to_owned), ca_cert_pem: Some(std::fs::read(ca).unwrap()), ..Default::default() };
    let port = addr.rsplit(':').next().unwrap();
    GpmpcClient::connect_with(format!("https://localhost:{port}"), options).await
}

fn code_of<T: std::fmt::Debug>(r: Result<T, tonic::Status>) -> Code {
    match r {
        Ok(_) => Code::Ok,
        Err(s) => s.code(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_bearer_tokens() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let dir = TempDir::new("tls");
    let pki = make_pki(&dir);
    let config = format!("[tls]\ncert = {:?}\nkey = {:?}\n\n[auth]\ntokens = [\"{TOKEN}\"]\n", pki.cert.to_str().unwrap(), pki.key.to_str().unwrap());
    let server = Server::start(&config, dir, &[("GPMPC_TOKENS", ENV_TOKEN)]);
    let addr = server.addr.clone();

    // Valid tokens (from the file and from the environment) over TLS: every RPC works.
    let mut good = tls_client(&addr, &pki.ca, Some(TOKEN)).await.expect("TLS connection with the test CA");
    let id = good.create_session(pendulum_spec("secure", small_config(proto::Mode::Realtime, 10))).await.unwrap().session_id;
    let p = good.plan(&id, &[1.0, 0.0, 0.0], true, true).await.unwrap();
    assert!((-2.0..=2.0).contains(&p.action[0]));
    assert_eq!(good.list_sessions().await.unwrap().len(), 1);
    let t = proto::Transition {
        session_id: id.clone(),
        observation: vec![1.0, 0.0, 0.0],
        action: vec![0.5],
        reward: -1.0,
        next_observation: vec![1.0, 0.1, 0.0],
        ..Default::default()
    };
    assert_eq!(good.stream_transitions([t.clone()]).await.unwrap().accepted, 1);
    let mut from_env = tls_client(&addr, &pki.ca, Some(ENV_TOKEN)).await.unwrap();
    assert_eq!(from_env.status(&id).await.unwrap().transitions_stored, 1);

    // No token and a wrong token: UNAUTHENTICATED on every RPC, and nothing stored.
    for token in [None, Some("wrong-token-0123456789abcdef"), Some(&TOKEN[..TOKEN.len() - 1])] {
        let mut c = tls_client(&addr, &pki.ca, token).await.unwrap();
        let what = format!("token {token:?}");
        assert_eq!(code_of(c.list_sessions().await), Code::Unauthenticated, "{what}");
        assert_eq!(code_of(c.status(&id).await), Code::Unauthenticated, "{what}");
        assert_eq!(code_of(c.plan(&id, &[1.0, 0.0, 0.0], false, true).await), Code::Unauthenticated, "{what}");
        assert_eq!(code_of(c.stream_transitions([t.clone()]).await), Code::Unauthenticated, "{what}");
        assert_eq!(code_of(c.delete_session(&id).await), Code::Unauthenticated, "{what}");
        let e = c.create_session(pendulum_spec("intruder", small_config(proto::Mode::Realtime, 10))).await.unwrap_err();
        assert_eq!(e.code(), Code::Unauthenticated, "{what}");
        assert!(e.message().contains("authorization"), "{:?}", e.message());
        assert!(!e.message().contains(TOKEN), "the answer quotes the token");
    }
    assert_eq!(good.status(&id).await.unwrap().transitions_stored, 1, "unauthenticated transitions were stored");
    assert_eq!(good.list_sessions().await.unwrap().len(), 1, "an unauthenticated CreateSession created a session");

    // Reflection is behind the token too; health is open (probes carry no token).
    let channel = tonic::transport::Endpoint::from_shared(format!("https://localhost:{}", addr.rsplit(':').next().unwrap()))
        .unwrap()
        .tls_config(tonic::transport::ClientTlsConfig::new().ca_certificate(tonic::transport::Certificate::from_pem(std::fs::read(&pki.ca).unwrap())))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let h = health.check(tonic_health::pb::HealthCheckRequest { service: "gpmpc.v1.Planner".into() }).await.unwrap().into_inner();
    assert_eq!(h.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    use tonic_reflection::pb::v1::{server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest, ServerReflectionRequest};
    let mut refl = ServerReflectionClient::new(channel);
    let req = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
    let r = refl.server_reflection_info(tokio_stream::iter([req])).await;
    assert_eq!(r.err().map(|s| s.code()), Some(Code::Unauthenticated));

    // A plain-text client cannot talk to the TLS port; a client that does not trust the CA
    // cannot connect.
    let plain = GpmpcClient::connect_with_timeout(format!("http://{addr}"), Duration::from_secs(2)).await;
    if let Ok(mut c) = plain {
        assert_ne!(code_of(c.list_sessions().await), Code::Ok, "plain text was answered on the TLS port");
    }
    let other = TempDir::new("tls-other");
    let stranger = make_pki(&other);
    assert!(tls_client(&addr, &stranger.ca, Some(TOKEN)).await.is_err(), "a certificate from another CA was accepted");

    // The CLI, given the CA and the token through its environment, works; without the token
    // it reports UNAUTHENTICATED.
    let url = format!("https://localhost:{}", addr.rsplit(':').next().unwrap());
    let run = |token: Option<&str>| {
        let mut cmd = Command::new(bin("gpmpc"));
        cmd.args(["--server", &url, "sessions"]).env("GPMPC_CA_CERT", &pki.ca).env_remove("GPMPC_TOKEN");
        if let Some(t) = token {
            cmd.env("GPMPC_TOKEN", t);
        }
        cmd.output().unwrap()
    };
    let ok = run(Some(TOKEN));
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stderr));
    assert!(String::from_utf8_lossy(&ok.stdout).contains("secure"));
    let denied = run(None);
    assert!(!denied.status.success());
    assert!(String::from_utf8_lossy(&denied.stderr).contains("UNAUTHENTICATED"), "{}", String::from_utf8_lossy(&denied.stderr));

    // The tokens never reach the log.
    let log = server.stderr();
    assert!(log.contains("gpmpc server listening"), "{log}");
    assert!(!log.contains(TOKEN) && !log.contains(ENV_TOKEN), "a token was logged:\n{log}");
}

#[test]
fn a_bad_token_or_missing_certificate_stops_the_server_with_the_key() {
    let _alone = ONE_AT_A_TIME.blocking_lock();
    let dir = TempDir::new("badauth");
    let cfg = dir.join("server.toml");
    std::fs::write(&cfg, "[auth]\ntokens = [\"short\"]\n").unwrap();
    let o = Command::new(bin("gpmpc-server")).args(["--config", cfg.to_str().unwrap(), "--listen", "127.0.0.1:0"]).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("auth.tokens[0]") && !err.contains("\"short\""), "{err}");
    std::fs::write(&cfg, "[tls]\ncert = \"/nonexistent/cert.pem\"\nkey = \"/nonexistent/key.pem\"\n").unwrap();
    let o = Command::new(bin("gpmpc-server")).args(["--config", cfg.to_str().unwrap(), "--listen", "127.0.0.1:0"]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("tls.cert"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// A full-size planner (tens of ms per plan), no seeding: every plan runs the whole MPPI.
fn full_planner() -> AgentConfig {
    AgentConfig { training: Some(TrainingConfig { seed_steps: Some(0), ..Default::default() }), ..Default::default() }
}

struct Tally {
    ok: u64,
    by_code: BTreeMap<String, u64>,
    refusal_us: Vec<u64>,
}

/// `callers` tasks plan back to back on `session` for `window`; each answer is timed.
async fn flood(client: &GpmpcClient, session: &str, callers: usize, window: Duration, timeout: Option<Duration>) -> Tally {
    let until = Instant::now() + window;
    let mut tasks = tokio::task::JoinSet::new();
    for _ in 0..callers {
        let mut c = client.clone();
        let session = session.to_string();
        tasks.spawn(async move {
            let mut t = Tally { ok: 0, by_code: BTreeMap::new(), refusal_us: Vec::new() };
            while Instant::now() < until {
                let req = proto::PlanRequest { session_id: session.clone(), observation: vec![1.0, 0.0, 0.0], ..Default::default() };
                let started = Instant::now();
                match c.plan_with(req, timeout).await {
                    Ok(_) => t.ok += 1,
                    Err(s) => {
                        *t.by_code.entry(gpmpc_client::code_name(s.code()).to_string()).or_default() += 1;
                        if s.code() == Code::ResourceExhausted {
                            t.refusal_us.push(started.elapsed().as_micros() as u64);
                            // A polite client backs off; a refusal costs the server little.
                            tokio::time::sleep(Duration::from_millis(2)).await;
                        }
                    }
                }
            }
            t
        });
    }
    let mut all = Tally { ok: 0, by_code: BTreeMap::new(), refusal_us: Vec::new() };
    while let Some(t) = tasks.join_next().await {
        let t = t.unwrap();
        all.ok += t.ok;
        all.refusal_us.extend(t.refusal_us);
        for (k, v) in t.by_code {
            *all.by_code.entry(k).or_default() += v;
        }
    }
    all.refusal_us.sort_unstable();
    all
}

fn pct(sorted: &[u64], p: f64) -> u64 {
    sorted[((p * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_saturated_pool_refuses_within_10_ms() {
    let _alone = ONE_AT_A_TIME.lock().await;
    // One saturated planning thread leaves the other core to the RPC threads and the callers,
    // so this measures the refusal path rather than the scheduler's share of two busy cores.
    let config = "plan_threads = 1\nmetrics_listen = \"127.0.0.1:0\"\n[limits]\nmax_queued_plans = 2\nmax_plans_per_session = 64\n";
    let server = Server::start(config, TempDir::new("overload"), &[]);
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("flood", full_planner())).await.unwrap().session_id;
    c.plan(&id, &[1.0, 0.0, 0.0], true, false).await.unwrap();

    let t = flood(&c, &id, 16, Duration::from_secs(3), None).await;
    let refused = t.by_code.get("RESOURCE_EXHAUSTED").copied().unwrap_or(0);
    assert_eq!(t.by_code.keys().collect::<Vec<_>>(), vec!["RESOURCE_EXHAUSTED"], "only the overload answer: {:?}", t.by_code);
    // Plans did run (the pool was busy, not idle), however slow the machine is.
    assert!(t.ok >= 2 && refused > 100, "ok {} refused {refused}", t.ok);
    let (p50, p99, max) = (pct(&t.refusal_us, 0.5), pct(&t.refusal_us, 0.99), *t.refusal_us.last().unwrap());
    eprintln!("overload: {} planned, {refused} refused; refusal latency p50 {p50} us, p99 {p99} us, max {max} us", t.ok);
    // The server's own account: every refusal counted, and the time it spent deciding.
    let (_, body) = http_get(server.metrics.as_ref().unwrap(), "/metrics").await;
    assert_eq!(sample(&body, "gpmpc_rpc_requests_total{method=\"Plan\",code=\"RESOURCE_EXHAUSTED\"}"), Some(refused as f64));
    assert_eq!(sample(&body, "gpmpc_plan_refusal_seconds_count"), Some(refused as f64));
    let buckets: Vec<(f64, f64)> = body
        .lines()
        .filter_map(|l| l.strip_prefix("gpmpc_plan_refusal_seconds_bucket{le=\""))
        .filter_map(|l| l.split_once("\"} "))
        .filter_map(|(le, n)| Some((le.parse().ok()?, n.trim().parse().ok()?)))
        .collect();
    let server_p99 = buckets.iter().find(|(_, n)| *n >= 0.99 * refused as f64).map(|(le, _)| *le).expect("a bucket holds 99% of the refusals");
    eprintln!(
        "overload: server-side refusal time mean {:.1} us, p99 <= {server_p99} s (histogram bucket); client-side p99 {p99} us",
        1e6 * sample(&body, "gpmpc_plan_refusal_seconds_sum").unwrap() / refused as f64,
    );
    // The promise is about the server's decision, which the server's own histogram measures
    // (from receipt to answer); the client-side figure also holds the scheduler's share of
    // two cores busy with the callers, and is printed above for the record.
    assert!(server_p99 <= 0.010, "server-side RESOURCE_EXHAUSTED p99 above {server_p99} s (client p50 {p50} us, p99 {p99} us, max {max} us)");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_sessions_flood_does_not_starve_another() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let config = "[limits]\nmax_queued_plans = 8\nmax_plans_per_session = 3\n";
    let server = Server::start(config, TempDir::new("fair"), &[]);
    let mut c = server.client().await;
    // Small plans (a few ms), so the figures do not hang on how busy the shared cores are.
    let noisy = c.create_session(pendulum_spec("noisy", small_config(proto::Mode::Realtime, 0))).await.unwrap().session_id;
    let quiet = c.create_session(pendulum_spec("quiet", small_config(proto::Mode::Realtime, 0))).await.unwrap().session_id;

    let flood_client = c.clone();
    let noisy_id = noisy.clone();
    let flood_task = tokio::spawn(async move { flood(&flood_client, &noisy_id, 24, Duration::from_secs(4), None).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    // The quiet session's controller: one plan at a time, with a 2 s deadline.
    let mut quiet_lat = Vec::new();
    let until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < until {
        let req = proto::PlanRequest { session_id: quiet.clone(), observation: vec![1.0, 0.0, 0.0], ..Default::default() };
        let started = Instant::now();
        let r = c.plan_with(req, Some(Duration::from_secs(2))).await;
        assert!(r.is_ok(), "the quiet session was refused while another flooded: {r:?}");
        quiet_lat.push(started.elapsed().as_micros() as u64);
    }
    let noisy_t = flood_task.await.unwrap();
    assert!(noisy_t.by_code.contains_key("RESOURCE_EXHAUSTED"), "the flood was never capped: {:?}", noisy_t.by_code);
    assert_eq!(noisy_t.by_code.len(), 1, "{:?}", noisy_t.by_code);
    quiet_lat.sort_unstable();
    eprintln!(
        "fairness: quiet session {} plans, p50 {} us, max {} us; flood {} ok, {:?}",
        quiet_lat.len(),
        pct(&quiet_lat, 0.5),
        quiet_lat.last().unwrap(),
        noisy_t.ok,
        noisy_t.by_code
    );
    assert!(quiet_lat.len() >= 5, "{} plans in 3 s", quiet_lat.len());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deleting_a_session_answers_its_lockstep_waiters_at_once() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let server = Server::start("", TempDir::new("delete"), &[]);
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("doomed", small_config(proto::Mode::Lockstep, 10))).await.unwrap().session_id;
    // Waits for 100 transitions that never come, with no deadline.
    let mut waiter = c.clone();
    let wid = id.clone();
    let wait = tokio::spawn(async move {
        let req = proto::PlanRequest { session_id: wid, observation: vec![1.0, 0.0, 0.0], wait_for_transitions: Some(100), ..Default::default() };
        waiter.plan_with(req, None).await
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(!wait.is_finished());
    let deleted_at = Instant::now();
    c.delete_session(&id).await.unwrap();
    let r = tokio::time::timeout(Duration::from_secs(2), wait).await.expect("the waiter was not answered within 2 s").unwrap();
    let took = deleted_at.elapsed();
    let s = r.unwrap_err();
    assert_eq!(s.code(), Code::NotFound, "{s:?}");
    assert!(s.message().contains("deleted"), "{:?}", s.message());
    assert!(took < Duration::from_millis(500), "answered {took:?} after the delete");
}

/// One plain HTTP/1.1 GET over a real socket; the status line and the body.
async fn http_get(addr: &str, path: &str) -> (String, String) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n").as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).await.unwrap();
    let text = String::from_utf8(raw).unwrap();
    let (head, body) = text.split_once("\r\n\r\n").unwrap();
    (head.lines().next().unwrap().to_string(), body.to_string())
}

/// The value of the sample `series` (name plus labels exactly as exposed).
fn sample(body: &str, series: &str) -> Option<f64> {
    body.lines().find_map(|l| l.strip_prefix(series).and_then(|rest| rest.strip_prefix(' ')).map(|v| v.trim().parse().unwrap()))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_endpoint_reports_real_figures() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let server = Server::start("metrics_listen = \"127.0.0.1:0\"\n", TempDir::new("metrics"), &[]);
    let maddr = server.metrics.clone().unwrap();
    let mut c = server.client().await;
    let id = c.create_session(pendulum_spec("watched", small_config(proto::Mode::Realtime, 20))).await.unwrap().session_id;
    let transitions: Vec<proto::Transition> = (0..30)
        .map(|s| {
            let x = s as f32 * 0.1;
            proto::Transition {
                session_id: id.clone(),
                step: s,
                observation: vec![x.cos(), x.sin(), 0.1],
                action: vec![0.5],
                reward: -1.0,
                next_observation: vec![(x + 0.1).cos(), (x + 0.1).sin(), 0.1],
                ..Default::default()
            }
        })
        .collect();
    let mut bad = transitions[0].clone();
    bad.reward = f64::NAN;
    let ack = c.stream_transitions(transitions.into_iter().chain([bad])).await.unwrap();
    assert_eq!((ack.accepted, ack.rejected), (30, 1));
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let s = c.status(&id).await.unwrap();
        if s.updates_done >= s.updates_due && s.model_version > 0 {
            break;
        }
        assert!(Instant::now() < deadline, "trainer did not catch up: {s:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for _ in 0..5 {
        c.plan(&id, &[1.0, 0.0, 0.0], false, false).await.unwrap();
    }
    assert_eq!(c.plan(&id, &[1.0, 0.0], false, false).await.unwrap_err().code(), Code::InvalidArgument);
    assert_eq!(c.plan("nope", &[1.0, 0.0, 0.0], false, false).await.unwrap_err().code(), Code::NotFound);
    let version = c.status(&id).await.unwrap().model_version;

    let (status, body) = http_get(&maddr, "/metrics").await;
    assert!(status.contains("200"), "{status}");
    let labels = format!("{{session=\"{id}\",name=\"watched\"}}");
    assert_eq!(sample(&body, "gpmpc_rpc_requests_total{method=\"Plan\",code=\"OK\"}"), Some(5.0), "{body}");
    assert_eq!(sample(&body, "gpmpc_rpc_requests_total{method=\"Plan\",code=\"INVALID_ARGUMENT\"}"), Some(1.0));
    assert_eq!(sample(&body, "gpmpc_rpc_requests_total{method=\"Plan\",code=\"NOT_FOUND\"}"), Some(1.0));
    assert_eq!(sample(&body, "gpmpc_rpc_requests_total{method=\"CreateSession\",code=\"OK\"}"), Some(1.0));
    assert_eq!(sample(&body, "gpmpc_plan_duration_seconds_count"), Some(5.0));
    assert!(sample(&body, "gpmpc_plan_duration_seconds_sum").unwrap() > 0.0);
    assert_eq!(sample(&body, "gpmpc_plan_duration_seconds_bucket{le=\"+Inf\"}"), Some(5.0));
    assert_eq!(sample(&body, "gpmpc_transitions_accepted_total"), Some(30.0));
    assert_eq!(sample(&body, "gpmpc_transitions_rejected_total"), Some(1.0));
    assert_eq!(sample(&body, &format!("gpmpc_session_transitions_stored{labels}")), Some(30.0));
    assert_eq!(sample(&body, &format!("gpmpc_session_updates_done{labels}")), Some(30.0));
    assert_eq!(sample(&body, &format!("gpmpc_session_model_version{labels}")), Some(version as f64));
    assert_eq!(sample(&body, "gpmpc_sessions"), Some(1.0));
    assert_eq!(sample(&body, "gpmpc_plan_queue_capacity"), Some(8.0));
    assert_eq!(sample(&body, "gpmpc_plans_admitted"), Some(0.0), "{body}");
    assert_eq!(sample(&body, "gpmpc_gp_refit_duration_seconds_count"), Some(0.0), "exposed before any GP session has refitted");
    assert_eq!(sample(&body, "gpmpc_plans_cut_short_total"), Some(0.0));
    // Best-effort plans answered early are counted (a 1 ms deadline leaves MPPI little time;
    // an answer the caller's timer beat is counted too).
    let mut cut_short = 0;
    for _ in 0..3 {
        if let Ok(p) = c.plan_best_effort(&id, &[1.0, 0.0, 0.0], false, false, Duration::from_millis(1)).await {
            cut_short += u32::from(p.cut_short);
        }
    }
    let (_, body) = http_get(&maddr, "/metrics").await;
    let counted = sample(&body, "gpmpc_plans_cut_short_total").expect("exposed");
    assert!(counted >= cut_short as f64 && counted <= 3.0, "{counted} counted, {cut_short} seen cut short");

    // A deleted session's series vanish; other paths are 404.
    c.delete_session(&id).await.unwrap();
    let (_, body) = http_get(&maddr, "/metrics").await;
    assert_eq!(sample(&body, &format!("gpmpc_session_model_version{labels}")), None);
    assert_eq!(sample(&body, "gpmpc_sessions"), Some(0.0));
    let (status, _) = http_get(&maddr, "/other").await;
    assert!(status.contains("404"), "{status}");
}

/// Arbitrary transitions streamed to the real server: exactly the valid ones are stored.
#[test]
fn streamed_arbitrary_transitions_reach_the_replay_only_when_valid() {
    let _alone = ONE_AT_A_TIME.blocking_lock();
    use proptest::prelude::*;
    use proptest::test_runner::{Config, TestRunner};
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let server = Server::start("", TempDir::new("prop-stream"), &[]);
    let mut c = rt.block_on(server.client());
    // Seeding far away: the trainer stays idle, the replay only grows.
    let id = rt.block_on(c.create_session(pendulum_spec("prop", small_config(proto::Mode::Realtime, 1_000_000)))).unwrap().session_id;

    let value = prop_oneof![4 => -5.0f32..5.0, 1 => Just(f32::NAN), 1 => Just(f32::INFINITY), 1 => Just(f32::MAX), 1 => any::<f32>()];
    let vector = move |n: usize| prop_oneof![4 => proptest::collection::vec(value.clone(), n), 1 => proptest::collection::vec(value.clone(), 0..6)];
    let reward = prop_oneof![4 => -20.0f64..0.0, 1 => Just(f64::NAN), 1 => Just(1e300), 1 => any::<f64>()];
    let one = (vector(3), vector(1), vector(3), reward, prop_oneof![9 => Just(true), 1 => Just(false)]);
    let batch = proptest::collection::vec(one, 1..24);

    let mut runner = TestRunner::new(Config { cases: 64, ..Config::default() });
    let expected_stored = std::cell::Cell::new(0u64);
    runner
        .run(&batch, |items| {
            let mut valid = 0u64;
            let ts: Vec<proto::Transition> = items
                .into_iter()
                .map(|(o, a, n, r, known)| {
                    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
                    let norm_ok = a.iter().all(|x| (2.0 * (x + 2.0) / 4.0 - 1.0f32).is_finite());
                    if known
                        && o.len() == 3
                        && a.len() == 1
                        && n.len() == 3
                        && finite(&o)
                        && finite(&a)
                        && finite(&n)
                        && norm_ok
                        && r.is_finite()
                        && r.abs() <= f32::MAX as f64
                    {
                        valid += 1;
                    }
                    proto::Transition {
                        session_id: if known { id.clone() } else { "no-such-session".into() },
                        observation: o,
                        action: a,
                        reward: r,
                        next_observation: n,
                        ..Default::default()
                    }
                })
                .collect();
            let total = ts.len() as u64;
            let ack = rt.block_on(c.clone().stream_transitions(ts)).unwrap();
            prop_assert_eq!((ack.accepted, ack.rejected), (valid, total - valid), "{}", ack.first_rejection);
            expected_stored.set(expected_stored.get() + valid);
            let stored = rt.block_on(c.clone().status(&id)).unwrap().transitions_stored;
            prop_assert_eq!(stored, expected_stored.get());
            Ok(())
        })
        .unwrap();
}

/// The nice value of every thread of process `pid` whose name starts with `prefix`.
fn thread_nices(pid: u32, prefix: &str) -> Vec<i64> {
    let mut nices = Vec::new();
    for task in std::fs::read_dir(format!("/proc/{pid}/task")).expect("the server's threads") {
        // A thread may end between the listing and the reads (the runtime's blocking threads
        // come and go); an unreadable entry is a thread that is gone.
        let Ok(task) = task else { continue };
        let dir = task.path();
        let Ok(name) = std::fs::read_to_string(dir.join("comm")) else { continue };
        if !name.trim().starts_with(prefix) {
            continue;
        }
        let Ok(stat) = std::fs::read_to_string(dir.join("stat")) else { continue };
        // Fields after the parenthesised name start at field 3 (state); nice is field 19.
        let after = stat.rsplit(')').next().expect("stat fields");
        nices.push(after.split_whitespace().nth(16).expect("nice field").parse().expect("a number"));
    }
    nices
}

/// A real-time session's training (its updates' row blocks and GP work on its own pool) runs
/// below the planning pool, so it never slows plans; a lockstep session's does not, since its
/// plans wait for it. The default increments (5 and 15) count from the nice value the server
/// started at, the test's own (it may run under `nice`).
#[cfg(target_os = "linux")]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_threads_run_below_planning_unless_plans_wait_for_them() {
    let _one = ONE_AT_A_TIME.lock().await;
    let base = thread_nices(std::process::id(), "")[0];
    let below = |increment: i64| (base + increment).min(19);
    for (mode, want) in [(proto::Mode::Realtime, below(15)), (proto::Mode::Lockstep, base)] {
        let server = common::ServerProcess::start(&[]);
        let mut c = server.client().await;
        c.create_session(pendulum_spec("nice", small_config(mode, 100))).await.unwrap();
        let pid = server.child.id();
        let mut pool = Vec::new();
        for _ in 0..50 {
            pool = thread_nices(pid, "train-pool-");
            if pool.len() >= 2 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        assert!(pool.len() >= 2, "{mode:?}: the session's training pool has threads: {pool:?}");
        assert!(pool.iter().all(|&n| n == want), "{mode:?}: training threads at nice {pool:?}, want {want}");
        let planning = thread_nices(pid, "plan-");
        assert!(!planning.is_empty() && planning.iter().all(|&n| n == below(5)), "planning threads at nice {planning:?}, want {}", below(5));
    }
}
