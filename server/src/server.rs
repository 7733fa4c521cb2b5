//! Assembling and running the gRPC server: configuration, limits, the compute pool, health
//! and reflection services, and graceful shutdown. Used by the `gpmpc-server` binary and by
//! the sim-bridge's embedded server alike.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use gpmpc_proto::v1::planner_server::PlannerServer;
use serde::Deserialize;
use tokio::net::TcpListener;
use tokio_stream::wrappers::TcpListenerStream;

use crate::rpc::PlannerService;
use crate::session::durable::Durability;
use crate::session::Registry;
use crate::store::{DurabilityConfig, Store};

/// Limits on what clients may ask for.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    pub max_sessions: usize,
    pub max_observation_dim: usize,
    pub max_action_dim: usize,
    pub max_replay_capacity: usize,
    /// Largest gRPC message accepted, in bytes.
    pub max_message_bytes: usize,
    /// How long a lockstep plan without a deadline may wait for the trainer.
    #[serde(with = "secs")]
    pub lockstep_wait_limit: Duration,
}

mod secs {
    use serde::{Deserialize, Deserializer};
    use std::time::Duration;
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Duration, D::Error> {
        let s = f64::deserialize(d)?;
        if !(s.is_finite() && s > 0.0) {
            return Err(serde::de::Error::custom("must be a positive number of seconds"));
        }
        Ok(Duration::from_secs_f64(s))
    }
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 64,
            max_observation_dim: 1024,
            max_action_dim: 256,
            max_replay_capacity: 2_000_000,
            max_message_bytes: 1 << 20,
            lockstep_wait_limit: Duration::from_secs(600),
        }
    }
}

/// The server's configuration file (TOML); command-line flags override it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    pub listen: SocketAddr,
    /// Threads of the planning pool (plans also split each rollout step over two of them).
    pub plan_threads: usize,
    pub limits: Limits,
    /// Where sessions are kept (transition logs, checkpoints) and restored from at start.
    /// Unset: in memory only, a restart loses every session.
    pub data_dir: Option<PathBuf>,
    pub durability: DurabilityConfig,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            listen: ([127, 0, 0, 1], 50051).into(),
            plan_threads: 2,
            limits: Limits::default(),
            data_dir: None,
            durability: DurabilityConfig::default(),
        }
    }
}

impl ServerConfig {
    pub fn from_toml(text: &str) -> anyhow::Result<Self> {
        let cfg: ServerConfig = toml::from_str(text)?;
        anyhow::ensure!(cfg.plan_threads >= 1 && cfg.plan_threads <= 256, "plan_threads: must be in 1..=256");
        anyhow::ensure!(cfg.limits.max_message_bytes >= 1024, "limits.max_message_bytes: must be at least 1024");
        anyhow::ensure!(cfg.durability.checkpoint_every_updates >= 1, "durability.checkpoint_every_updates: must be at least 1");
        anyhow::ensure!(cfg.durability.keep_checkpoints >= 1, "durability.keep_checkpoints: must be at least 1");
        Ok(cfg)
    }
}

/// A running server: its address and the means to stop it.
pub struct RunningServer {
    pub addr: SocketAddr,
    pub registry: Arc<Registry>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
}

impl RunningServer {
    /// Stops accepting, lets in-flight calls finish, and stops every trainer.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        self.task.await??;
        let registry = self.registry.clone();
        tokio::task::spawn_blocking(move || registry.shutdown_all()).await?;
        Ok(())
    }

    /// Serves until `signal` completes, then shuts down gracefully.
    pub async fn serve_until(self, signal: impl std::future::Future<Output = ()>) -> anyhow::Result<()> {
        signal.await;
        self.shutdown().await
    }
}

/// Restores the sessions of `config.data_dir` (if set), binds `config.listen` (port 0 picks a
/// free one) and starts serving in the background.
pub async fn start(config: ServerConfig) -> anyhow::Result<RunningServer> {
    let durability = match &config.data_dir {
        Some(dir) => Some(Durability { store: Store::open(dir)?, config: config.durability.clone() }),
        None => None,
    };
    let registry = Arc::new(Registry::with_durability(config.limits.max_sessions, durability));
    // Before listening: the first call already sees every restored session.
    let restoring = registry.clone();
    let restored = tokio::task::spawn_blocking(move || restoring.restore_all()).await??;
    if let Some(dir) = &config.data_dir {
        tracing::info!(data_dir = %dir.display(), sessions = restored, fsync = ?config.durability.fsync, "sessions restored");
    }
    let listener = TcpListener::bind(config.listen).await?;
    let addr = listener.local_addr()?;
    let pool = Arc::new(
        rayon::ThreadPoolBuilder::new()
            .num_threads(config.plan_threads)
            .thread_name(|i| format!("plan-{i}"))
            .start_handler(|_| crate::simd::flush_denormals())
            .build()?,
    );
    let service = PlannerService::new(registry.clone(), pool, config.limits.clone());
    let max = config.limits.max_message_bytes;
    let planner = PlannerServer::new(service).max_decoding_message_size(max).max_encoding_message_size(max);

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<PlannerServer<PlannerService>>().await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(gpmpc_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;

    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let incoming = TcpListenerStream::new(listener);
    let task = tokio::spawn(async move {
        tonic::transport::Server::builder()
            .tcp_nodelay(true)
            .add_service(health_service)
            .add_service(reflection)
            .add_service(planner)
            .serve_with_incoming_shutdown(incoming, async {
                let _ = rx.await;
            })
            .await
    });
    tracing::info!(%addr, plan_threads = config.plan_threads, "gpmpc server listening");
    Ok(RunningServer { addr, registry, shutdown: Some(tx), task })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_config_file_states_the_defaults() {
        let cfg = ServerConfig::from_toml(include_str!("../../deploy/server.toml")).unwrap();
        assert_eq!(cfg, ServerConfig::default());
    }

    #[test]
    fn malformed_server_configs_are_refused_with_the_key() {
        let err = ServerConfig::from_toml("plan_threads = 0").unwrap_err().to_string();
        assert!(err.contains("plan_threads"), "{err}");
        let err = ServerConfig::from_toml("[limits]\nmax_sesions = 3").unwrap_err().to_string();
        assert!(err.contains("max_sesions"), "{err}");
        let err = ServerConfig::from_toml("listen = \"nowhere\"").unwrap_err().to_string();
        assert!(err.contains("listen"), "{err}");
        let err = ServerConfig::from_toml("[durability]\nfsync = \"sometimes\"").unwrap_err().to_string();
        assert!(err.contains("fsync") || err.contains("sometimes"), "{err}");
        let err = ServerConfig::from_toml("[durability]\ncheckpoint_every_updates = 0").unwrap_err().to_string();
        assert!(err.contains("checkpoint_every_updates"), "{err}");
        let cfg = ServerConfig::from_toml("data_dir = \"/var/lib/gpmpc\"\n[durability]\nfsync = \"never\"").unwrap();
        assert_eq!((cfg.data_dir.unwrap().to_str(), cfg.durability.fsync), (Some("/var/lib/gpmpc"), crate::store::FsyncPolicy::Never));
    }
}
