//! The `gpmpc-server` binary: configuration file plus flags, tracing logs, graceful shutdown
//! on SIGINT and SIGTERM.

use std::net::SocketAddr;
use std::path::PathBuf;

use clap::Parser;
use gpmpc_server::server::{self, ServerConfig};

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

#[derive(Parser, Debug)]
#[command(name = "gpmpc-server", version, about = "GP-TD-MPC planning service over gRPC")]
struct Args {
    /// TOML configuration file (see deploy/server.toml).
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Address to listen on (overrides the file); default 127.0.0.1:50051.
    #[arg(long)]
    listen: Option<SocketAddr>,
    /// Threads of the planning pool (overrides the file).
    #[arg(long)]
    plan_threads: Option<usize>,
    /// Data directory: sessions are kept there and restored at start (overrides the file).
    #[arg(long)]
    data_dir: Option<PathBuf>,
    /// Address of the Prometheus /metrics endpoint (overrides the file's `metrics_listen`).
    #[arg(long)]
    metrics_listen: Option<SocketAddr>,
    /// Print the address actually bound (useful with port 0) as the first stdout line, and
    /// the metrics endpoint's as a second line `metrics <addr>` when it is served.
    #[arg(long)]
    print_addr: bool,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let mut config = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            ServerConfig::from_toml(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?
        }
        None => ServerConfig::default(),
    };
    if let Some(l) = args.listen {
        config.listen = l;
    }
    if let Some(d) = args.data_dir {
        config.data_dir = Some(d);
    }
    if let Some(m) = args.metrics_listen {
        config.metrics_listen = Some(m);
    }
    if let Some(n) = args.plan_threads {
        anyhow::ensure!(n >= 1, "--plan-threads must be at least 1");
        config.plan_threads = n;
    }
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let served = runtime.block_on(async move {
        // The handlers go in before the server answers anything: a signal that arrives between
        // the first answer and the first poll of a lazily installed handler would kill the
        // process with its default action instead of shutting it down.
        let shutdown = shutdown_signal()?;
        let running = server::start(config).await?;
        if args.print_addr {
            println!("{}", running.addr);
            if let Some(m) = running.metrics_addr {
                println!("metrics {m}");
            }
        }
        running.serve_until(shutdown).await?;
        tracing::info!("gpmpc server stopped");
        Ok(())
    });
    // A session still being created runs on a blocking thread the runtime would wait for;
    // its work is abandoned (nothing of it was acknowledged).
    runtime.shutdown_timeout(std::time::Duration::from_millis(100));
    served
}

/// SIGINT or SIGTERM, whichever comes first; both handlers are installed when this returns.
fn shutdown_signal() -> std::io::Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{signal, SignalKind};
    let (mut int, mut term) = (signal(SignalKind::interrupt())?, signal(SignalKind::terminate())?);
    Ok(async move {
        tokio::select! {
            _ = int.recv() => tracing::info!("SIGINT: shutting down"),
            _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
        }
    })
}
