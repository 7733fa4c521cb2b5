//! The Python client end to end: `client/python` installed with pip into the repository's
//! `.venv` (stubs generated from the proto by grpcio-tools while pip builds it), the real
//! `gpmpc-server` on a loopback port, `examples/gym_controller.py` driving real Gymnasium
//! Pendulum-v1, and bad input from Python answered with the documented status codes.
//!
//! Nothing here is skipped: a failing `scripts/setup-venv.sh` or `pip install` fails the test
//! with pip's output.

mod common;

use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::{repo_root, run_bounded, text, venv_python_with, ServerProcess, TempDir};

/// Creating the venv from nothing downloads Gymnasium and MuJoCo (~10 MB): minutes at worst.
const SETUP_TIMEOUT: Duration = Duration::from_secs(600);
/// `pip install ./client/python`: an isolated build env with setuptools and grpcio-tools,
/// then grpcio and protobuf (cached after the first run).
/// Two Pendulum-v1 episodes with a small agent take a few seconds.
const CONTROLLER_TIMEOUT: Duration = Duration::from_secs(180);
const SNIPPET_TIMEOUT: Duration = Duration::from_secs(60);

/// `.venv/bin/python` with gymnasium (scripts/setup-venv.sh) and the gpmpc package
/// (`pip install ./client/python`), installed once per test binary.
fn venv_python() -> &'static PathBuf {
    static PY: OnceLock<PathBuf> = OnceLock::new();
    PY.get_or_init(|| {
        let start = Instant::now();
        let py = venv_python_with(&["./client/python"], SETUP_TIMEOUT);
        // The generated stubs must be importable from outside the source tree.
        let check = run_bounded(
            Command::new(&py)
                .args(["-c", "import gpmpc, gpmpc.v1.planner_pb2_grpc as g; print(gpmpc.__file__); assert g.PlannerStub"])
                .current_dir(std::env::temp_dir()),
            SNIPPET_TIMEOUT,
        );
        assert!(check.status.success(), "the installed gpmpc package does not import:\n{}", text(&check));
        let where_ = String::from_utf8_lossy(&check.stdout);
        assert!(where_.contains("site-packages"), "gpmpc imported from {where_:?}, not the installed package");
        eprintln!("python_client: venv ready with gpmpc installed in {:.1?}", start.elapsed());
        py
    })
}

fn stdout(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The value after `key` on a whitespace-separated line.
fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    let mut it = line.split_whitespace();
    while let Some(w) = it.next() {
        if w == key {
            return it.next();
        }
    }
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gym_controller_runs_two_pendulum_episodes_against_the_server() {
    let py = venv_python();
    let server = ServerProcess::start(&[]);
    let dir = TempDir::new("gym-controller");
    let config = dir.join("agent.toml");
    std::fs::write(&config, common::small_agent_toml("realtime")).expect("writing the agent config");

    let start = Instant::now();
    let out = run_bounded(
        Command::new(py)
            .arg(repo_root().join("examples/gym_controller.py"))
            .args(["--env", "Pendulum-v1", "--episodes", "2", "--seed", "3", "--server", &server.url])
            .arg("--config")
            .arg(&config)
            .current_dir(dir.path()),
        CONTROLLER_TIMEOUT,
    );
    let elapsed = start.elapsed();
    assert!(out.status.success(), "gym_controller.py failed:\n{}", text(&out));
    let printed = stdout(&out);
    eprintln!("gym_controller.py took {elapsed:.1?}:\n{printed}");

    let session_line = printed.lines().find(|l| l.starts_with("session ")).unwrap_or_else(|| panic!("no session line:\n{}", text(&out)));
    let session_id = field(session_line, "session").expect("session id").to_string();
    assert_eq!(field(session_line, "obs_dim"), Some("3"), "{session_line}");
    assert_eq!(field(session_line, "action_dim"), Some("1"), "{session_line}");

    let episodes: Vec<&str> = printed.lines().filter(|l| l.starts_with("episode ")).collect();
    assert_eq!(episodes.len(), 2, "two episode lines expected:\n{printed}");
    for (i, line) in episodes.iter().enumerate() {
        assert_eq!(field(line, "episode"), Some(i.to_string().as_str()), "{line}");
        let ret: f64 = field(line, "return").and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("no return in {line:?}"));
        // Pendulum-v1's reward per step is in [-16.27, 0]: 200 steps.
        assert!(ret.is_finite() && (-3300.0..=0.0).contains(&ret), "episode {i}: return {ret} is not a Pendulum return");
        assert_eq!(field(line, "steps"), Some("200"), "Pendulum-v1 truncates at 200 steps: {line}");
    }
    // 200 seed steps: episode 0 is all uniform actions, episode 1 all planned.
    assert_eq!(field(episodes[0], "random_actions"), Some("200"), "{}", episodes[0]);
    assert_eq!(field(episodes[1], "random_actions"), Some("0"), "{}", episodes[1]);

    let latency = printed.lines().find(|l| l.starts_with("latency ")).unwrap_or_else(|| panic!("no latency line:\n{printed}"));
    assert_eq!(field(latency, "plans"), Some("400"), "{latency}");
    for key in ["p50_ms", "p99_ms", "server_p50_ms", "server_p99_ms"] {
        let v: f64 = field(latency, key).and_then(|v| v.parse().ok()).unwrap_or_else(|| panic!("no {key} in {latency:?}"));
        assert!(v.is_finite() && v >= 0.0, "{key} = {v}");
    }

    // What the server counted, through the Rust client.
    let mut client = server.client().await;
    let status = client.status(&session_id).await.expect("status of the controller's session");
    assert_eq!(status.transitions_stored, 400, "every transition of both episodes stored: {status:?}");
    assert_eq!(status.plans_served, 400, "one plan per step: {status:?}");
    assert_eq!(status.observation_dim, 3);
    assert_eq!(status.action_dim, 1);
    assert!(!status.trainer_state.starts_with("failed"), "trainer: {}", status.trainer_state);
}

/// Bad input from Python: the codes the API table documents, as Python's grpc sees them.
const BAD_INPUT: &str = r#"
import sys, uuid
import grpc, gpmpc

c = gpmpc.Client(sys.argv[1])
s = c.create_session("py-bad-input-" + uuid.uuid4().hex[:8], 3, [-2.0], [2.0], seed=1)

def code(f):
    try:
        f()
    except grpc.RpcError as e:
        return e.code().name + " | " + e.details()
    return "OK"

print("wrong_length", code(lambda: c.plan(s.session_id, [1.0, 0.0])))
print("nan", code(lambda: c.plan(s.session_id, [1.0, float("nan"), 0.0])))
print("unknown_session", code(lambda: c.plan(str(uuid.uuid4()), [1.0, 0.0, 0.0])))
print("unknown_status", code(lambda: c.status(str(uuid.uuid4()))))
print("bad_bounds", code(lambda: c.create_session("py-bad-bounds", 3, [2.0], [2.0])))
print("bad_config", code(lambda: c.create_session("py-bad-config", 3, [-2.0], [2.0], config={"planner": {"horizon": 0}})))
bad = gpmpc.Transition(s.session_id, 0, 0, [1.0, 0.0], [0.0], -1.0, [1.0, 0.0, 0.0])
good = gpmpc.Transition(s.session_id, 0, 1, [1.0, 0.0, 0.0], [0.0], -1.0, [1.0, 0.0, 0.0])
r = c.stream_transitions([bad, good])
print("stream", r.accepted, r.rejected, "|", r.first_rejection)
print("still_serving", code(lambda: c.plan(s.session_id, [1.0, 0.0, 0.0], episode_start=True)))
print("stored", c.status(s.session_id).transitions_stored)
c.delete_session(s.session_id)
print("deleted", code(lambda: c.plan(s.session_id, [1.0, 0.0, 0.0])))
"#;

#[test]
fn bad_input_from_python_gets_the_documented_codes() {
    let py = venv_python();
    let server = ServerProcess::start(&[]);
    let out = run_bounded(Command::new(py).args(["-c", BAD_INPUT, &server.url]).current_dir(std::env::temp_dir()), SNIPPET_TIMEOUT);
    assert!(out.status.success(), "the bad-input snippet failed:\n{}", text(&out));
    let printed = stdout(&out);
    eprintln!("{printed}");
    let line = |key: &str| -> String {
        printed.lines().find(|l| l.split_whitespace().next() == Some(key)).unwrap_or_else(|| panic!("no {key} line in:\n{printed}")).to_string()
    };
    let expect = |key: &str, code: &str, names: &str| {
        let l = line(key);
        assert!(l.starts_with(&format!("{key} {code} | ")), "{key}: expected {code}, got {l:?}");
        assert!(l.contains(names), "{key}: message does not name {names:?}: {l:?}");
    };
    expect("wrong_length", "INVALID_ARGUMENT", "observation");
    expect("nan", "INVALID_ARGUMENT", "observation[1]");
    expect("unknown_session", "NOT_FOUND", "session_id");
    expect("unknown_status", "NOT_FOUND", "session_id");
    expect("bad_bounds", "INVALID_ARGUMENT", "action_low[0]");
    expect("bad_config", "INVALID_ARGUMENT", "config.planner.horizon");
    expect("deleted", "NOT_FOUND", "session_id");
    let stream = line("stream");
    assert!(stream.starts_with("stream 1 1 | "), "one accepted, one rejected: {stream:?}");
    assert!(stream.contains("observation"), "the rejection names the field: {stream:?}");
    assert_eq!(line("still_serving"), "still_serving OK");
    assert_eq!(line("stored"), "stored 1", "only the valid transition was stored");
}

/// The Python client against a server with TLS and bearer tokens: no token and a wrong token
/// are UNAUTHENTICATED, the right one (argument or `GPMPC_TOKEN`) works over TLS with the
/// test CA (`ca_cert` / `GPMPC_CA_CERT`).
const SECURED: &str = r#"
import os, sys
import grpc, gpmpc

url, ca, token = sys.argv[1], sys.argv[2], sys.argv[3]

def code(f):
    try:
        f()
    except grpc.RpcError as e:
        return e.code().name
    return "OK"

print("no_token", code(lambda: gpmpc.Client(url, ca_cert=ca).list_sessions()))
print("wrong_token", code(lambda: gpmpc.Client(url, ca_cert=ca, token="x" * 20).list_sessions()))
c = gpmpc.Client(url, ca_cert=ca, token=token)
s = c.create_session("py-secured", 3, [-2.0], [2.0], seed=1)
print("plan", code(lambda: c.plan(s.session_id, [1.0, 0.0, 0.0], episode_start=True)))
r = c.stream_transitions([gpmpc.Transition(s.session_id, 0, 0, [1.0, 0.0, 0.0], [0.0], -1.0, [1.0, 0.0, 0.0])])
print("stream", r.accepted)
os.environ["GPMPC_TOKEN"], os.environ["GPMPC_CA_CERT"] = token, ca
print("from_env", code(lambda: gpmpc.Client(url).status(s.session_id)))
"#;

#[test]
fn python_client_sends_the_token_over_tls() {
    let py = venv_python();
    let dir = TempDir::new("py-tls");
    let pki = common::make_pki(&dir);
    let token = "python-token-0123456789abcdef";
    let cfg = dir.join("server.toml");
    std::fs::write(&cfg, format!("[tls]\ncert = {:?}\nkey = {:?}\n[auth]\ntokens = [\"{token}\"]\n", pki.cert, pki.key)).unwrap();
    let server = ServerProcess::start(&["--config", cfg.to_str().unwrap()]);
    let url = server.url.replace("http://127.0.0.1", "https://localhost");
    let out = run_bounded(
        Command::new(py).args(["-c", SECURED, &url, pki.ca.to_str().unwrap(), token]).env_remove("GPMPC_TOKEN").current_dir(std::env::temp_dir()),
        SNIPPET_TIMEOUT,
    );
    assert!(out.status.success(), "the secured snippet failed:\n{}", text(&out));
    let printed = stdout(&out);
    for want in ["no_token UNAUTHENTICATED", "wrong_token UNAUTHENTICATED", "plan OK", "stream 1", "from_env OK"] {
        assert!(printed.lines().any(|l| l == want), "no {want:?} line in:\n{printed}");
    }
}

/// Python's own reflection client (grpcio-reflection speaks only v1alpha) lists the services
/// and fetches the Planner's file descriptor.
const REFLECTION: &str = r#"
import sys
import grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase
from google.protobuf.descriptor_pool import DescriptorPool

db = ProtoReflectionDescriptorDatabase(grpc.insecure_channel(sys.argv[1]))
print("services", " ".join(sorted(db.get_services())))
pool = DescriptorPool(db)
planner = pool.FindServiceByName("gpmpc.v1.Planner")
print("file", planner.file.name)
print("methods", " ".join(m.name for m in planner.methods))
"#;

#[test]
fn python_grpcio_reflection_lists_the_services_and_fetches_the_planner() {
    let py = venv_python_with(&["./client/python", "grpcio-reflection"], SETUP_TIMEOUT);
    let server = ServerProcess::start(&[]);
    let addr = server.url.trim_start_matches("http://").to_string();
    let out = run_bounded(Command::new(&py).args(["-c", REFLECTION, &addr]).current_dir(std::env::temp_dir()), SNIPPET_TIMEOUT);
    assert!(out.status.success(), "grpcio-reflection failed:\n{}", text(&out));
    let printed = stdout(&out);
    let services = printed.lines().find(|l| l.starts_with("services ")).unwrap_or_else(|| panic!("{printed}"));
    for s in ["gpmpc.v1.Planner", "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"] {
        assert!(services.split_whitespace().any(|w| w == s), "{s} not listed: {services}");
    }
    let methods = printed.lines().find(|l| l.starts_with("methods ")).unwrap_or_else(|| panic!("{printed}"));
    for m in ["CreateSession", "Plan", "StreamTransitions", "GetStatus", "ListSessions", "DeleteSession"] {
        assert!(methods.split_whitespace().any(|w| w == m), "{m} missing: {methods}");
    }
    assert!(printed.lines().any(|l| l.starts_with("file ") && l.contains("planner.proto")), "{printed}");
}

/// From Python: a trained session exported, imported under another name (frozen, the same
/// plans), a damaged file refused, and best-effort plans answered by their deadline.
const CONTROLLER: &str = r#"
import sys, time
import grpc, gpmpc

url, out = sys.argv[1], sys.argv[2]
c = gpmpc.Client(url)
small = {"mode": "realtime", "planner": {"num_samples": 64, "num_policy_trajectories": 4, "num_elites": 8},
         "model": {"hidden_dim": 32}, "training": {"batch_size": 16, "seed_steps": 20, "initial_updates": 20}}

def transitions(sid, n):
    for s in range(n):
        x = s * 0.1
        yield gpmpc.Transition(sid, 0, s, [1.0, x, 0.1], [0.5], -1.0 - x, [1.0, x + 0.1, 0.1])

s = c.create_session("py-sim", 3, [-2.0], [2.0], seed=4, config=small)
c.stream_transitions(transitions(s.session_id, 30))
t0 = time.time()
while c.status(s.session_id).updates_done < 30 and time.time() - t0 < 60:
    time.sleep(0.05)
c.update_session(s.session_id, {"mode": "frozen"})
data = c.export_model(s.session_id)
open(out, "wb").write(data)
imported = c.import_model("py-robot", data)
print("imported", imported.created, imported.config.mode == gpmpc.planner_pb2.MODE_FROZEN)
a = c.plan(s.session_id, [1.0, 0.0, 0.0], episode_start=True, explore=False)
b = c.plan(imported.session_id, [1.0, 0.0, 0.0], episode_start=True, explore=False)
print("same_plan", a.action == b.action and a.action_sequence == b.action_sequence and len(a.action_sequence) == 5)
try:
    c.import_model("py-broken", data[: len(data) // 2])
    print("broken OK")
except grpc.RpcError as e:
    print("broken", e.code().name, "|", e.details())

heavy = {"mode": "frozen", "training": {"seed_steps": 20, "initial_updates": 20}}
h = c.create_session("py-heavy", 3, [-2.0], [2.0], seed=4, config=heavy)
c.stream_transitions(transitions(h.session_id, 30))
full = c.plan(h.session_id, [1.0, 0.0, 0.0], episode_start=True, explore=False)
for i in range(10):  # unmeasured: the first calls after a full plan arrive late (see controller.rs)
    try:
        c.plan(h.session_id, [1.0, 0.0, 0.0], explore=False, timeout=0.01, best_effort=True)
    except grpc.RpcError:
        pass
ok = short = 0
for i in range(10):
    try:
        p = c.plan(h.session_id, [1.0, 0.0, 0.0], explore=False, timeout=0.01, best_effort=True)
        ok += 1
        short += int(p.cut_short and -2.0 <= p.action[0] <= 2.0)
    except grpc.RpcError as e:
        print("late", e.code().name)
print("best_effort", full.iterations, ok, short)
batch = c.plan_batch(h.session_id, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.5]], explore=False)
print("batch", len(batch), all(len(p.action_sequence) == 5 and -2.0 <= p.action[0] <= 2.0 for p in batch))
"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_exports_imports_and_plans_best_effort_and_gym_controller_serves_the_model() {
    let py = venv_python();
    let server = ServerProcess::start(&[]);
    let dir = TempDir::new("py-controller");
    let model = dir.join("model.safetensors");
    let out = run_bounded(Command::new(py).args(["-c", CONTROLLER, &server.url]).arg(&model).current_dir(dir.path()), SNIPPET_TIMEOUT);
    assert!(out.status.success(), "the controller snippet failed:\n{}", text(&out));
    let printed = stdout(&out);
    eprintln!("{printed}");
    let line =
        |key: &str| printed.lines().find(|l| l.split_whitespace().next() == Some(key)).unwrap_or_else(|| panic!("no {key} line in:\n{printed}")).to_string();
    assert_eq!(line("imported"), "imported True True");
    assert_eq!(line("same_plan"), "same_plan True");
    assert!(line("broken").starts_with("broken INVALID_ARGUMENT | data"), "{}", line("broken"));
    // Ten 10 ms best-effort plans of a ~60 ms planner: answered in time, cut short, in bounds
    // (a loaded 2-core machine may delay the odd one past its deadline).
    let be: Vec<u32> = line("best_effort").split_whitespace().skip(1).map(|v| v.parse().unwrap()).collect();
    assert_eq!(be[0], 6, "the full plan ran every iteration");
    assert!(be[1] >= 8 && be[2] == be[1], "{be:?}");
    assert_eq!(line("batch"), "batch 2 True");

    // The example controller on the imported model: a real Pendulum episode, frozen.
    let out = run_bounded(
        Command::new(py)
            .arg(repo_root().join("examples/gym_controller.py"))
            .args(["--env", "Pendulum-v1", "--episodes", "1", "--max-steps", "50", "--server", &server.url, "--name", "py-gym-robot"])
            .arg("--model")
            .arg(&model)
            .current_dir(dir.path()),
        CONTROLLER_TIMEOUT,
    );
    assert!(out.status.success(), "gym_controller.py --model failed:\n{}", text(&out));
    let printed = stdout(&out);
    let episode = printed.lines().find(|l| l.starts_with("episode ")).unwrap_or_else(|| panic!("no episode line:\n{printed}"));
    assert_eq!((field(episode, "steps"), field(episode, "random_actions")), (Some("50"), Some("0")), "{episode}");
    let session = field(printed.lines().find(|l| l.starts_with("session ")).unwrap(), "session").unwrap().to_string();
    let mut c = server.client().await;
    let s = c.status(&session).await.unwrap();
    assert_eq!((s.mode, s.transitions_stored, s.updates_done), (gpmpc_client::proto::Mode::Frozen as i32, 50, 0), "{s:?}");
}
