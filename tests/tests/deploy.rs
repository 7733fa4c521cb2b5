//! deploy/ as an operator uses it:
//! - the Kubernetes manifests pass `kubernetes-validate` (PyPI, schemas shipped in the
//!   package) in strict mode for the stated Kubernetes versions, and a broken copy fails it;
//! - the manifests agree with each other and with the server (probe port = container port =
//!   the ConfigMap's listen port; the config is mounted where the args read it), and the
//!   ConfigMap's server.toml starts the real `gpmpc-server`, whose grpc.health.v1 answers
//!   SERVING for exactly the services the probes ask about;
//! - the systemd unit passes `systemd-analyze verify` (and scores OK in `systemd-analyze
//!   security`); only where `systemd-analyze` is missing is that part skipped, saying so;
//! - the Dockerfile, which nothing here can build (no container engine), is checked for its
//!   structure only.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::{repo_root, run_bounded, text, venv_python_with, ServerProcess, TempDir};

/// kubernetes-validate ships the JSON schemas of every Kubernetes release up to its own
/// version; 1.37.0 validates offline once installed.
const KUBERNETES_VALIDATE: &str = "kubernetes-validate==1.37.0";
/// The Kubernetes versions the manifests are validated against: the oldest supported (native
/// gRPC probes are GA since 1.27, the StatefulSet PVC retention policy on by default since
/// 1.27) and the newest the validator knows.
const KUBERNETES_VERSIONS: [&str; 2] = ["1.30.0", "1.37.0"];
const MANIFESTS: [&str; 3] = ["deploy/k8s/configmap.yaml", "deploy/k8s/service.yaml", "deploy/k8s/statefulset.yaml"];

const SETUP_TIMEOUT: Duration = Duration::from_secs(600);
const TOOL_TIMEOUT: Duration = Duration::from_secs(120);

/// `.venv/bin/python` (scripts/setup-venv.sh) with kubernetes-validate installed (a no-op
/// when it is already there), once per test binary.
fn venv_python() -> &'static PathBuf {
    static PY: OnceLock<PathBuf> = OnceLock::new();
    PY.get_or_init(|| venv_python_with(&[KUBERNETES_VALIDATE], SETUP_TIMEOUT))
}

fn kubernetes_validate(version: &str, files: &[PathBuf]) -> std::process::Output {
    let root = repo_root();
    run_bounded(Command::new(root.join(".venv/bin/kubernetes-validate")).args(["--strict", "-k", version]).args(files).current_dir(&root), TOOL_TIMEOUT)
}

#[test]
fn kubernetes_manifests_pass_the_schema_validator() {
    venv_python();
    let root = repo_root();
    let files: Vec<PathBuf> = MANIFESTS.iter().map(|m| root.join(m)).collect();
    for version in KUBERNETES_VERSIONS {
        let start = Instant::now();
        let out = kubernetes_validate(version, &files);
        assert!(out.status.success(), "kubernetes-validate -k {version} failed:\n{}", text(&out));
        // One "passed" line per resource: ConfigMap, two Services, StatefulSet.
        let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        let passed = said.lines().filter(|l| l.contains("passed")).count();
        assert_eq!(passed, 4, "expected 4 resources to pass against {version}:\n{said}");
        for kind in ["configmap/gpmpc-config", "service/gpmpc-headless", "service/gpmpc ", "statefulset/gpmpc "] {
            assert!(said.contains(kind), "{kind} not validated against {version}:\n{said}");
        }
        eprintln!("kubernetes-validate --strict -k {version}: 4 resources passed in {:.1?}", start.elapsed());
    }

    // The validator does reject: an unknown field and a probe without a port.
    let dir = TempDir::new("k8s-broken");
    let sts = std::fs::read_to_string(root.join("deploy/k8s/statefulset.yaml")).unwrap();
    for (label, from, to) in [
        ("unknown field", "  replicas: 2\n", "  replicas: 2\n  replicaz: 2\n"),
        ("probe without port", "          readinessProbe:\n            grpc:\n              port: 50051\n", "          readinessProbe:\n            grpc:\n"),
    ] {
        assert!(sts.contains(from), "statefulset.yaml no longer contains {from:?}: update this negative control");
        let broken = dir.join("statefulset.yaml");
        std::fs::write(&broken, sts.replacen(from, to, 1)).unwrap();
        let out = kubernetes_validate(KUBERNETES_VERSIONS[1], &[broken]);
        assert!(!out.status.success(), "kubernetes-validate accepted a StatefulSet with a {label}:\n{}", text(&out));
    }
}

/// What the manifests say, read with PyYAML (installed with kubernetes-validate).
const READ_MANIFESTS: &str = r#"
import json, sys, tomllib, yaml
root = sys.argv[1]
docs = []
for f in ("configmap.yaml", "service.yaml", "statefulset.yaml"):
    with open(f"{root}/deploy/k8s/{f}") as fh:
        docs += [d for d in yaml.safe_load_all(fh) if d]
by = {(d["kind"], d["metadata"]["name"]): d for d in docs}
cm = by[("ConfigMap", "gpmpc-config")]
sts = by[("StatefulSet", "gpmpc")]
pod = sts["spec"]["template"]["spec"]
c = pod["containers"][0]
mounts = {m["name"]: m["mountPath"] for m in c["volumeMounts"]}
vols = {v["name"]: v for v in pod["volumes"]}
toml_text = cm["data"]["server.toml"]
print(json.dumps({
    "server_toml": toml_text,
    "listen": tomllib.loads(toml_text).get("listen"),
    "args": c["args"],
    "container_port": c["ports"][0]["containerPort"],
    "probes": {k: c[k]["grpc"] for k in ("startupProbe", "livenessProbe", "readinessProbe")},
    "config_mount": mounts["config"],
    "config_volume_configmap": vols["config"]["configMap"]["name"],
    "data_mount": mounts["data"],
    "claim_templates": [t["metadata"]["name"] for t in sts["spec"]["volumeClaimTemplates"]],
    "service_name": sts["spec"]["serviceName"],
    "headless_cluster_ip": by[("Service", "gpmpc-headless")]["spec"]["clusterIP"],
    "cluster_ip_type": by[("Service", "gpmpc")]["spec"]["type"],
    "resources": c["resources"],
    "run_as_non_root": pod["securityContext"]["runAsNonRoot"],
}))
"#;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn configmap_server_toml_starts_the_server_and_the_probes_match_it() {
    let py = venv_python();
    let root = repo_root();
    let out = run_bounded(Command::new(py).args(["-c", READ_MANIFESTS]).arg(&root), TOOL_TIMEOUT);
    assert!(out.status.success(), "reading the manifests failed:\n{}", text(&out));
    let m: serde_json::Value = serde_json::from_slice(&out.stdout).expect("the manifest summary is JSON");

    // The manifests agree with each other.
    assert_eq!(m["listen"], "0.0.0.0:50051", "the pod must listen on every address, on the probed port");
    assert_eq!(m["container_port"], 50051);
    for (probe, grpc) in m["probes"].as_object().unwrap() {
        assert_eq!(grpc["port"], 50051, "{probe} probes another port");
    }
    assert_eq!(m["args"], serde_json::json!(["--config", "/etc/gpmpc/server.toml"]));
    assert_eq!(m["config_mount"], "/etc/gpmpc");
    assert_eq!(m["config_volume_configmap"], "gpmpc-config");
    assert_eq!(m["data_mount"], "/var/lib/gpmpc");
    assert_eq!(m["claim_templates"], serde_json::json!(["data"]));
    assert_eq!(m["service_name"], "gpmpc-headless");
    assert_eq!(m["headless_cluster_ip"], "None");
    assert_eq!(m["cluster_ip_type"], "ClusterIP");
    assert!(m["resources"]["requests"]["cpu"].is_string() && m["resources"]["requests"]["memory"].is_string(), "{}", m["resources"]);
    assert!(m["resources"]["limits"]["memory"].is_string(), "{}", m["resources"]);
    assert_eq!(m["run_as_non_root"], true);

    // The ConfigMap's server.toml is a valid gpmpc ServerConfig: the real binary starts with it.
    let dir = TempDir::new("configmap");
    let config = dir.join("server.toml");
    std::fs::write(&config, m["server_toml"].as_str().unwrap()).unwrap();
    let start = Instant::now();
    // Its data_dir is the replica's volume; here a temporary one stands in (the flag overrides).
    assert!(m["server_toml"].as_str().unwrap().contains(&format!("data_dir = \"{}\"", m["data_mount"].as_str().unwrap())), "{}", m["server_toml"]);
    let data = dir.join("data");
    let server = ServerProcess::start(&["--config", config.to_str().unwrap(), "--data-dir", data.to_str().unwrap()]);
    eprintln!("gpmpc-server started with the ConfigMap's server.toml at {} in {:.1?}", server.url, start.elapsed());

    // The probes' questions, asked of that server: every probed service is SERVING.
    let mut channel = None;
    for _ in 0..50 {
        if let Ok(c) = tonic::transport::Endpoint::from_shared(server.url.clone()).unwrap().connect().await {
            channel = Some(c);
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.expect("connecting to the server"));
    for (probe, grpc) in m["probes"].as_object().unwrap() {
        // A Kubernetes gRPC probe without `service` asks for "" (the server as a whole).
        let service = grpc.get("service").and_then(|s| s.as_str()).unwrap_or("").to_string();
        let r = health
            .check(tonic_health::pb::HealthCheckRequest { service: service.clone() })
            .await
            .unwrap_or_else(|e| panic!("{probe}: Health/Check({service:?}) failed: {e}"))
            .into_inner();
        assert_eq!(r.status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32, "{probe} asks for {service:?}");
    }

    // A session limit from the ConfigMap is the one in force (max_sessions = 8).
    let mut client = server.client().await;
    let toml_text = m["server_toml"].as_str().unwrap();
    let max: usize = toml_text
        .lines()
        .find_map(|l| l.trim().strip_prefix("max_sessions").map(|r| r.trim_start_matches([' ', '=']).split_whitespace().next().unwrap().parse().unwrap()))
        .expect("max_sessions in the ConfigMap");
    for i in 0..max {
        client
            .create_session(common::pendulum_spec(&format!("cm-{i}"), common::small_config(gpmpc_client::proto::Mode::Realtime, 5)))
            .await
            .expect("within the limit");
    }
    let over = client.create_session(common::pendulum_spec("cm-over", common::small_config(gpmpc_client::proto::Mode::Realtime, 5))).await;
    assert_eq!(over.expect_err("one over the ConfigMap's max_sessions").code(), tonic::Code::ResourceExhausted);
}

fn unit_file() -> PathBuf {
    repo_root().join("deploy/gpmpc-server.service")
}

#[test]
fn systemd_unit_has_restart_data_dir_and_hardening() {
    let unit = std::fs::read_to_string(unit_file()).unwrap();
    let lines: Vec<&str> = unit.lines().map(str::trim).collect();
    for want in [
        "ExecStart=/usr/local/bin/gpmpc-server --config /etc/gpmpc/server.toml --data-dir /var/lib/gpmpc",
        "Restart=on-failure",
        "DynamicUser=yes",
        "StateDirectory=gpmpc",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "ProtectHome=yes",
        "PrivateTmp=yes",
        "KillSignal=SIGTERM",
    ] {
        assert!(lines.contains(&want), "deploy/gpmpc-server.service lacks {want:?}");
    }
}

fn which_systemd_analyze() -> Option<PathBuf> {
    let out = Command::new("sh").args(["-c", "command -v systemd-analyze"]).output().ok()?;
    let p = String::from_utf8_lossy(&out.stdout).trim().to_string();
    (out.status.success() && !p.is_empty()).then(|| PathBuf::from(p))
}

/// Path of `systemd-analyze`, installing Debian's `systemd` package (which ships it) when it
/// is missing: the check runs wherever the suite runs, or the test fails saying why.
fn systemd_analyze() -> PathBuf {
    if let Some(p) = which_systemd_analyze() {
        return p;
    }
    let root = Command::new("id").arg("-u").output().map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0").unwrap_or(false);
    let apt = if root { "apt-get" } else { "sudo -n apt-get" };
    let script = format!("{apt} update -qq && DEBIAN_FRONTEND=noninteractive {apt} install -y -qq --no-install-recommends systemd");
    let out = run_bounded(Command::new("sh").args(["-c", &script]), Duration::from_secs(600));
    assert!(out.status.success(), "systemd-analyze is missing and installing Debian's systemd package failed:\n{}", text(&out));
    which_systemd_analyze().expect("the systemd package installed no systemd-analyze")
}

#[test]
fn systemd_unit_passes_systemd_analyze_verify() {
    let analyze = systemd_analyze();
    // verify checks that ExecStart's binary exists and is executable; /usr/local/bin holds no
    // gpmpc-server on a build machine, so a copy of the unit names the binary just built.
    // Every other line is verified as shipped.
    let unit = std::fs::read_to_string(unit_file()).unwrap();
    let shipped = "ExecStart=/usr/local/bin/gpmpc-server ";
    assert_eq!(unit.matches(shipped).count(), 1, "one ExecStart expected");
    let built = common::bin("gpmpc-server");
    let dir = TempDir::new("systemd");
    let copy = dir.join("gpmpc-server.service");
    std::fs::write(&copy, unit.replacen(shipped, &format!("ExecStart={} ", built.display()), 1)).unwrap();

    let out = run_bounded(Command::new(&analyze).arg("verify").arg(&copy).current_dir(dir.path()), TOOL_TIMEOUT);
    assert!(out.status.success() && out.stderr.is_empty() && out.stdout.is_empty(), "systemd-analyze verify complained:\n{}", text(&out));
    println!("systemd-analyze verify: deploy/gpmpc-server.service OK (ExecStart pointed at {})", built.display());

    // The hardening, scored: systemd rates exposure 0 (locked down) to 10 (unprotected).
    let out = run_bounded(Command::new(&analyze).args(["security", "--offline=yes", "--no-pager"]).arg(&copy).current_dir(dir.path()), TOOL_TIMEOUT);
    let said = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let score: f64 = said
        .lines()
        .find_map(|l| l.split("Overall exposure level for gpmpc-server.service:").nth(1))
        .and_then(|r| r.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no exposure level in systemd-analyze security's output:\n{said}"));
    println!("systemd-analyze security: exposure {score}");
    assert!(score <= 2.0, "exposure {score} > 2.0: hardening lost?\n{said}");
}

#[test]
fn dockerfile_is_multi_stage_non_root_with_mujoco() {
    // Nothing here can build it (no container engine); its structure is what can be checked.
    let path: &Path = &repo_root().join("deploy/Dockerfile");
    let df = std::fs::read_to_string(path).unwrap();
    let instr: Vec<&str> = df.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#')).collect();
    let froms: Vec<&&str> = instr.iter().filter(|l| l.starts_with("FROM ")).collect();
    assert!(froms.len() >= 3, "builder, MuJoCo and runtime stages expected: {froms:?}");
    assert!(froms[0].contains("rust:") && froms[0].contains(" AS builder"), "{}", froms[0]);
    assert!(froms.last().unwrap().contains("-slim"), "a slim runtime: {}", froms.last().unwrap());
    assert!(df.contains("ARG MUJOCO_VERSION=3.17.0") && df.contains("\"mujoco==${MUJOCO_VERSION}\""), "mujoco==3.17.0 from PyPI");
    assert!(df.contains("libmujoco.so.${MUJOCO_VERSION}") && df.contains("COPY --from=mujoco"), "libmujoco copied into the image");
    assert!(df.contains("COPY --from=builder /out/bin/ /usr/local/bin/"), "binaries from the builder");
    let user = instr.iter().rev().find(|l| l.starts_with("USER ")).expect("a USER instruction");
    assert!(!user.contains("root") && !user.ends_with(" 0") && !user.contains(" 0:"), "runs as {user}");
    let last_from = instr.iter().rposition(|l| l.starts_with("FROM ")).unwrap();
    let user_at = instr.iter().rposition(|l| l.starts_with("USER ")).unwrap();
    assert!(user_at > last_from, "USER must be set in the runtime stage");
    assert!(df.contains("0.0.0.0:50051") && df.contains("EXPOSE 50051"));
    println!("deploy/Dockerfile: structure checked; NOT built (no container engine here)");
}
