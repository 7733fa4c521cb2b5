//! Assembling and running the gRPC server from a [`ServerConfig`]: the registry and its
//! budget, the compute pool, the listener, health and reflection services, and graceful
//! shutdown. Used by the `gpmpc-server` binary and by the sim-bridge's embedded server alike.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use gpmpc_proto::v1::planner_server::PlannerServer;
use tokio::net::TcpListener;

use tonic::service::interceptor::InterceptedService;

use crate::rpc::auth::BearerAuth;
use crate::rpc::PlannerService;
use crate::session::durable::Durability;
use crate::session::Registry;

pub use crate::config::ServerConfig;
use crate::store::Store;

/// How long a shutdown lets calls in flight finish (a plan, a stream's last messages) before
/// it closes their connections; with the trainers' grace it keeps a stop under two seconds.
pub const CALLS_GRACE: Duration = Duration::from_millis(900);

/// A running server: its address and the means to stop it.
pub struct RunningServer {
    pub addr: SocketAddr,
    /// Where `/metrics` is served, when `metrics_listen` is set.
    pub metrics_addr: Option<SocketAddr>,
    pub registry: Arc<Registry>,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    accept_task: tokio::task::JoinHandle<()>,
    metrics_task: Option<tokio::task::JoinHandle<()>>,
}

impl RunningServer {
    /// Stops accepting, lets in-flight calls finish for up to [`CALLS_GRACE`] (then closes
    /// their connections), and stops every trainer.
    pub async fn shutdown(mut self) -> anyhow::Result<()> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.metrics_task.take() {
            t.abort();
        }
        self.accept_task.abort();
        match tokio::time::timeout(CALLS_GRACE, &mut self.task).await {
            Ok(served) => served??,
            Err(_) => {
                tracing::warn!("calls still in flight after the shutdown grace; closing their connections");
                self.task.abort();
            }
        }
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
    config.validate()?;
    let tokens = config.auth.resolve()?;
    let tls = match &config.tls {
        Some(t) => {
            let read = |p: &PathBuf, key: &str| std::fs::read(p).map_err(|e| anyhow::anyhow!("tls.{key}: {}: {e}", p.display()));
            let identity = tonic::transport::Identity::from_pem(read(&t.cert, "cert")?, read(&t.key, "key")?);
            Some(tonic::transport::ServerTlsConfig::new().identity(identity))
        }
        None => None,
    };
    crate::sched::record_base_nice();
    crate::sched::set_trainer_nice(config.trainer_nice);
    let plan_nice = config.plan_nice;
    let durability = match &config.data_dir {
        Some(dir) => Some(Durability { store: Store::open(dir)?, config: config.durability.clone() }),
        None => None,
    };
    // A session's planner workspace is counted for the plans of it that may run at once.
    let concurrent_plans = config.limits.max_plans_per_session.min(config.plan_threads);
    let registry = Arc::new(Registry::with_durability(config.limits.max_sessions, durability).with_budget(config.limits.budget(), concurrent_plans));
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
            .start_handler(move |_| {
                crate::simd::flush_denormals();
                crate::sched::set_current_thread_nice(plan_nice);
            })
            // Plans catch their own panics; this is the backstop that keeps rayon from
            // aborting the process for one that escapes.
            .panic_handler(|p| {
                crate::metrics::metrics().panics_caught.inc();
                tracing::error!(panic = %crate::panic_message(&*p), "a planning job panicked");
            })
            .build()?,
    );
    let service = PlannerService::new(registry.clone(), pool, config.limits.clone());
    let max = config.limits.max_message_bytes;
    let planner = PlannerServer::new(service).max_decoding_message_size(max).max_encoding_message_size(max);
    let auth = BearerAuth::new(tokens.iter().map(|t| t.0.as_bytes().to_vec()).collect());

    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<PlannerServer<PlannerService>>().await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(gpmpc_proto::v1::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    // v1alpha beside v1: Python's grpcio-reflection, grpcui, Postman and older grpcurl speak
    // only v1alpha.
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;

    let (metrics_addr, metrics_task) = match config.metrics_listen {
        Some(at) => {
            let (bound, task) = crate::metrics_http::serve(at, registry.clone()).await?;
            (Some(bound), Some(task))
        }
        None => (None, None),
    };

    let mut builder = tonic::transport::Server::builder()
        .layer(crate::rpc::deadline::DeadlineLayer)
        .max_concurrent_streams(config.limits.max_concurrent_streams)
        .http2_keepalive_interval(Some(config.limits.http2_keepalive_interval))
        .http2_keepalive_timeout(Some(config.limits.http2_keepalive_timeout));
    if let Some(tls) = tls {
        builder = builder.tls_config(tls)?;
    }
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let (incoming, accept_task) = crate::listener::accept(
        listener,
        crate::listener::ConnectionLimits {
            max_connections: config.limits.max_connections,
            max_per_ip: config.limits.max_connections_per_ip,
            handshake_timeout: config.limits.handshake_timeout,
        },
    );
    let router = builder
        // Health stays open: load balancers and kubelet probes carry no token.
        .add_service(health_service)
        .add_service(InterceptedService::new(reflection_v1, auth.clone()))
        .add_service(InterceptedService::new(reflection_v1alpha, auth.clone()))
        .add_service(InterceptedService::new(planner, auth.clone()));
    let task = tokio::spawn(async move {
        router
            .serve_with_incoming_shutdown(incoming, async {
                let _ = rx.await;
            })
            .await
    });
    tracing::info!(
        %addr,
        plan_threads = config.plan_threads,
        tls = config.tls.is_some(),
        auth = if auth.enabled() { "bearer tokens" } else { "off" },
        metrics = ?metrics_addr,
        "gpmpc server listening"
    );
    if !addr.ip().is_loopback() && !auth.enabled() {
        tracing::warn!(%addr, "listening beyond loopback without authentication");
    }
    Ok(RunningServer { addr, metrics_addr, registry, shutdown: Some(tx), task, accept_task, metrics_task })
}
