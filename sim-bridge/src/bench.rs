//! `sim-bridge bench`: the cost of one Plan at the default configuration, in-process and over
//! loopback gRPC, beside the bare matrix products that plan performs.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use gpmpc_client::{proto, GpmpcClient, SessionSpec};
use gpmpc_server::config::AgentConfig;
use gpmpc_server::plan;
use gpmpc_server::server::{self, ServerConfig};
use gpmpc_server::session::{Session, SessionSpec as CoreSpec};
use serde::Serialize;

#[derive(Serialize)]
struct Figures {
    shape: String,
    obs_dim: usize,
    act_dim: usize,
    matmul_gflop_per_plan: f64,
    bare_matmul_median_ms: f64,
    bare_matmul_gflops: f64,
    bare_matmul_one_thread_median_ms: f64,
    bare_matmul_one_thread_gflops: f64,
    in_process_median_ms: f64,
    in_process_p99_ms: f64,
    grpc_median_ms: f64,
    grpc_p99_ms: f64,
}

fn percentile(sorted: &[Duration], q: f64) -> f64 {
    let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[rank - 1].as_secs_f64() * 1e3
}

fn time_n(n: usize, mut f: impl FnMut()) -> Vec<Duration> {
    for _ in 0..n.min(10) {
        f();
    }
    let mut v: Vec<Duration> = (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed()
        })
        .collect();
    v.sort();
    v
}

pub async fn run(iters: usize, json: Option<PathBuf>) -> anyhow::Result<()> {
    anyhow::ensure!(iters >= 1, "--iters must be at least 1");
    let shapes = [("Pendulum-v1", 3usize, 1usize), ("HalfCheetah shape", 17, 6)];
    let make_pool = |n| rayon::ThreadPoolBuilder::new().num_threads(n).start_handler(|_| gpmpc_server::simd::flush_denormals()).build();
    let pool = make_pool(2)?;
    let pool1 = make_pool(1)?;
    let running = server::start(ServerConfig { listen: ([127, 0, 0, 1], 0).into(), ..Default::default() }).await?;
    let mut client = GpmpcClient::connect(format!("http://{}", running.addr)).await?;
    let mut all = Vec::new();
    for (label, ds, da) in shapes {
        let mut cfg = AgentConfig::default();
        // No seeding phase: every timed call runs the full MPPI.
        cfg.training.seed_steps = 0;
        let spec = CoreSpec {
            name: format!("bench-{ds}x{da}"),
            obs_dim: ds,
            act_dim: da,
            action_low: vec![-1.0; da],
            action_high: vec![1.0; da],
            seed: 1,
            config: cfg.clone(),
        };
        let session = Session::start("bench".into(), spec)?;
        let obs: Vec<f32> = (0..ds).map(|i| (i as f32 * 0.37).sin()).collect();
        let snapshot = session.current_snapshot();
        let flops = plan::plan_matmul_flops(&snapshot, &cfg.planner);
        let bare = pool.install(|| time_n(iters, || plan::matmul_floor(&snapshot, &cfg.planner)));
        let bare1 = pool1.install(|| time_n(iters, || plan::matmul_floor(&snapshot, &cfg.planner)));
        let inproc = pool.install(|| {
            time_n(iters, || {
                session.plan(&obs, false, true, None).expect("no deadline");
            })
        });
        session.shutdown();

        let created = client
            .create_session(SessionSpec {
                name: format!("bench-grpc-{ds}x{da}"),
                observation_dim: ds as u32,
                action_dim: da as u32,
                action_low: vec![-1.0; da],
                action_high: vec![1.0; da],
                seed: 1,
                config: Some(cfg.to_proto()),
            })
            .await?;
        let req = proto::PlanRequest { session_id: created.session_id.clone(), observation: obs.clone(), explore: true, ..Default::default() };
        for _ in 0..iters.min(10) {
            client.plan_with(req.clone(), None).await?;
        }
        let mut grpc = Vec::with_capacity(iters);
        for _ in 0..iters {
            let t = Instant::now();
            client.plan_with(req.clone(), None).await?;
            grpc.push(t.elapsed());
        }
        grpc.sort();
        client.delete_session(&created.session_id).await?;

        let bare_median = percentile(&bare, 0.5);
        let f = Figures {
            shape: label.to_string(),
            obs_dim: ds,
            act_dim: da,
            matmul_gflop_per_plan: flops / 1e9,
            bare_matmul_median_ms: bare_median,
            bare_matmul_gflops: flops / 1e9 / (bare_median / 1e3),
            bare_matmul_one_thread_median_ms: percentile(&bare1, 0.5),
            bare_matmul_one_thread_gflops: flops / 1e9 / (percentile(&bare1, 0.5) / 1e3),
            in_process_median_ms: percentile(&inproc, 0.5),
            in_process_p99_ms: percentile(&inproc, 0.99),
            grpc_median_ms: percentile(&grpc, 0.5),
            grpc_p99_ms: percentile(&grpc, 0.99),
        };
        println!(
            "{:<18} obs {:>2} act {}: matmuls {:.2} GFLOP/plan; bare products {:.2} ms on 2 threads ({:.0} GFLOP/s), {:.2} ms on 1 ({:.0} GFLOP/s) | in-process median {:.2} ms p99 {:.2} ms | gRPC median {:.2} ms p99 {:.2} ms",
            f.shape, ds, da, f.matmul_gflop_per_plan, f.bare_matmul_median_ms, f.bare_matmul_gflops,
            f.bare_matmul_one_thread_median_ms, f.bare_matmul_one_thread_gflops,
            f.in_process_median_ms, f.in_process_p99_ms, f.grpc_median_ms, f.grpc_p99_ms
        );
        all.push(f);
    }
    running.shutdown().await?;
    if let Some(p) = json {
        std::fs::write(&p, serde_json::to_string_pretty(&all)?)?;
        println!("figures: {}", p.display());
    }
    Ok(())
}
