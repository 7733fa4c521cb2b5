//! Starting the real binaries of this workspace on loopback.

#![allow(dead_code)]

use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use gpmpc_client::proto::{self, AgentConfig, ModelConfig, PlannerConfig, TrainingConfig};
use gpmpc_client::SessionSpec;

/// `target/<profile>/`, where cargo put this workspace's binaries next to the test's `deps/`.
pub fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent().and_then(|d| d.parent()).expect("target/<profile>/deps/<test>").to_path_buf()
}

pub fn bin(name: &str) -> PathBuf {
    let p = bin_dir().join(name);
    assert!(p.exists(), "{} is missing: run the tests with `cargo test --workspace --release`", p.display());
    p
}

pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ is inside the repo").to_path_buf()
}

/// A `gpmpc-server` process on an ephemeral loopback port; killed on drop.
pub struct ServerProcess {
    pub child: Child,
    pub url: String,
}

impl ServerProcess {
    pub fn start(extra_args: &[&str]) -> Self {
        let mut child = Command::new(bin("gpmpc-server"))
            .args(["--listen", "127.0.0.1:0", "--print-addr"])
            .args(extra_args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .env("RUST_LOG", "warn")
            .spawn()
            .expect("starting gpmpc-server");
        let stdout = child.stdout.take().expect("piped stdout");
        let mut line = String::new();
        BufReader::new(stdout).read_line(&mut line).expect("reading the bound address");
        let addr = line.trim().to_string();
        assert!(!addr.is_empty(), "gpmpc-server printed no address");
        Self { child, url: format!("http://{addr}") }
    }

    pub async fn client(&self) -> gpmpc_client::GpmpcClient {
        for _ in 0..50 {
            if let Ok(c) = gpmpc_client::GpmpcClient::connect(self.url.clone()).await {
                return c;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        panic!("could not connect to {}", self.url);
    }

    /// Sends SIGTERM and waits up to `timeout` for a clean exit; returns the exit code.
    pub fn terminate(&mut self, timeout: Duration) -> Option<i32> {
        let pid = self.child.id().to_string();
        Command::new("kill").args(["-TERM", &pid]).status().expect("kill");
        let start = std::time::Instant::now();
        while start.elapsed() < timeout {
            if let Some(status) = self.child.try_wait().expect("waiting") {
                return status.code();
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        None
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A small agent, so a test trains (and plans) in seconds.
pub fn small_config(mode: proto::Mode, seed_steps: u32) -> AgentConfig {
    AgentConfig {
        planner: Some(PlannerConfig { num_samples: Some(64), num_policy_trajectories: Some(4), num_elites: Some(8), ..Default::default() }),
        model: Some(ModelConfig { hidden_dim: Some(32) }),
        training: Some(TrainingConfig { batch_size: Some(16), seed_steps: Some(seed_steps), initial_updates: Some(seed_steps), ..Default::default() }),
        mode: mode as i32,
        gp: None,
    }
}

/// Pendulum-v1's spec: 3 observations, 1 action in [-2, 2].
pub fn pendulum_spec(name: &str, config: AgentConfig) -> SessionSpec {
    SessionSpec { name: name.into(), observation_dim: 3, action_dim: 1, action_low: vec![-2.0], action_high: vec![2.0], seed: 7, config: Some(config) }
}

/// A fresh folder under the system temp dir; removed (with its contents) on drop.
pub struct TempDir(PathBuf);

impl TempDir {
    pub fn new(label: &str) -> Self {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let dir = std::env::temp_dir().join(format!("gpmpc-test-{label}-{}-{n}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("creating the temp dir");
        Self(dir)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }

    pub fn join(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Runs `cmd` to completion with its stdout and stderr captured; kills it and panics (with
/// what it printed so far) if it runs past `timeout`.
pub fn run_bounded(cmd: &mut Command, timeout: Duration) -> Output {
    let what = format!("{cmd:?}");
    let mut child = cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("starting {what}: {e}"));
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            let _ = r.read_to_end(&mut buf);
            buf
        })
    };
    let out = drain(Box::new(child.stdout.take().expect("piped stdout")));
    let err = drain(Box::new(child.stderr.take().expect("piped stderr")));
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("waiting") {
            break Some(status);
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let stdout = out.join().expect("stdout reader");
    let stderr = err.join().expect("stderr reader");
    match status {
        Some(status) => Output { status, stdout, stderr },
        None => {
            panic!("{what} ran past {timeout:?} and was killed\nstdout:\n{}\nstderr:\n{}", String::from_utf8_lossy(&stdout), String::from_utf8_lossy(&stderr))
        }
    }
}

/// stdout and stderr of a finished command, for assertion messages.
pub fn text(o: &Output) -> String {
    format!("exit {:?}\nstdout:\n{}\nstderr:\n{}", o.status.code(), String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

/// `.venv/bin/python` after `scripts/setup-venv.sh` (Gymnasium) and `pip install <packages>`.
/// Fails loudly: a test that needs the venv never skips.
pub fn venv_python_with(packages: &[&str], timeout: Duration) -> PathBuf {
    let root = repo_root();
    let setup = run_bounded(Command::new("bash").arg(root.join("scripts/setup-venv.sh")).current_dir(&root), timeout);
    assert!(setup.status.success(), "scripts/setup-venv.sh failed:\n{}", text(&setup));
    let install =
        run_bounded(Command::new(root.join(".venv/bin/pip")).args(["install", "--disable-pip-version-check"]).args(packages).current_dir(&root), timeout);
    assert!(install.status.success(), "pip install {packages:?} failed:\n{}", text(&install));
    root.join(".venv/bin/python")
}

/// A small Pendulum agent in the `[agent]` format of configs/Pendulum-v1.toml: 200 seed steps
/// (one episode of seeding), then MPPI over a 32-wide model; runs take seconds.
pub fn small_agent_toml(mode: &str) -> String {
    format!(
        "[agent]\nmode = \"{mode}\"\n\n[agent.planner]\nnum_samples = 64\nnum_policy_trajectories = 4\nnum_elites = 8\n\n\
         [agent.model]\nhidden_dim = 32\n\n[agent.training]\nbatch_size = 16\nseed_steps = 200\ninitial_updates = 50\n"
    )
}

/// A CA and a server certificate it signed for `localhost` and 127.0.0.1, as PEM files.
pub struct Pki {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

pub fn make_pki(dir: &TempDir) -> Pki {
    use rcgen::{BasicConstraints, CertificateParams, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose};
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(rcgen::DnType::CommonName, "gpmpc test CA");
    ca_params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::DigitalSignature];
    let ca_key = KeyPair::generate().unwrap();
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca_params, ca_key);

    let mut leaf = CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
    leaf.distinguished_name.push(rcgen::DnType::CommonName, "localhost");
    leaf.use_authority_key_identifier_extension = true;
    leaf.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth];
    let leaf_key = KeyPair::generate().unwrap();
    let leaf_cert = leaf.signed_by(&leaf_key, &issuer).unwrap();

    let pki = Pki { ca: dir.join("ca.pem"), cert: dir.join("server.pem"), key: dir.join("server.key") };
    std::fs::write(&pki.ca, ca_cert.pem()).unwrap();
    std::fs::write(&pki.cert, leaf_cert.pem()).unwrap();
    std::fs::write(&pki.key, leaf_key.serialize_pem()).unwrap();
    pki
}

/// A valid Pendulum-shaped transition (3-d observation, 1-d action) that varies with its position.
pub fn transition(session: &str, episode: u64, step: u64) -> proto::Transition {
    let x = (episode * 1000 + step) as f32 * 0.1;
    proto::Transition {
        session_id: session.into(),
        episode,
        step,
        observation: vec![x.cos(), x.sin(), 0.1],
        action: vec![0.5],
        reward: -1.0 - (x % 3.0) as f64,
        next_observation: vec![(x + 0.1).cos(), (x + 0.1).sin(), 0.1],
        terminated: false,
        truncated: false,
    }
}
