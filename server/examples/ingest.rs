//! What durability costs ingestion: transitions/s and stream acknowledgement latency through
//! real gRPC on loopback (an embedded server), in memory, with a data directory and
//! `fsync = "never"`, and with the default `fsync = "before_ack"`; then the time of one
//! checkpoint at the default model size.
//!
//! `cargo run --release -p gpmpc-server --example ingest -- [TRANSITIONS] [DIR]`
//! (default 20000 transitions; DIR is where the data directories go, default the system temp
//! folder: its file system decides what an fsync costs).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use gpmpc_proto::v1 as pb;
use gpmpc_proto::v1::planner_client::PlannerClient;
use gpmpc_server::config::AgentConfig;
use gpmpc_server::server::{self, ServerConfig};
use gpmpc_server::store::{checkpoint, Checkpoint, CheckpointDir, CheckpointMeta, FsyncPolicy};
use gpmpc_server::world::WorldModel;
use rand::SeedableRng;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn transition(session: &str, i: u64) -> pb::Transition {
    let x = i as f32 * 0.01;
    pb::Transition {
        session_id: session.into(),
        episode: i / 200,
        step: i % 200,
        observation: vec![x.cos(), x.sin(), 0.1],
        action: vec![0.5],
        reward: -1.0,
        next_observation: vec![(x + 0.01).cos(), (x + 0.01).sin(), 0.1],
        terminated: false,
        truncated: false,
    }
}

fn pct(sorted: &[Duration], q: f64) -> f64 {
    sorted[((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1].as_secs_f64() * 1e3
}

async fn run(label: &str, data_dir: Option<PathBuf>, fsync: FsyncPolicy, total: u64, per_stream: u64) -> anyhow::Result<()> {
    let mut config = ServerConfig { listen: ([127, 0, 0, 1], 0).into(), data_dir, ..ServerConfig::default() };
    config.durability.fsync = fsync;
    let running = server::start(config).await?;
    let mut client = PlannerClient::connect(format!("http://{}", running.addr)).await?;
    // Seeding never ends here, so no trainer competes for the cores: storage alone is measured.
    let mut agent = AgentConfig::default();
    agent.training.seed_steps = u32::MAX;
    let id = client
        .create_session(pb::CreateSessionRequest {
            name: format!("ingest-{per_stream}"),
            observation_dim: 3,
            action_dim: 1,
            action_low: vec![-2.0],
            action_high: vec![2.0],
            seed: 1,
            config: Some(agent.to_proto()),
        })
        .await?
        .into_inner()
        .session_id;
    let streams = total / per_stream;
    let mut acks = Vec::with_capacity(streams as usize);
    let started = Instant::now();
    for s in 0..streams {
        let batch: Vec<pb::Transition> = (0..per_stream).map(|k| transition(&id, s * per_stream + k)).collect();
        let t0 = Instant::now();
        let ack = client.stream_transitions(tokio_stream::iter(batch)).await?.into_inner();
        acks.push(t0.elapsed());
        anyhow::ensure!(ack.accepted == per_stream, "{ack:?}");
    }
    let elapsed = started.elapsed();
    acks.sort();
    println!("| {label} | {per_stream} | {:.0} | {:.2} | {:.2} |", (streams * per_stream) as f64 / elapsed.as_secs_f64(), pct(&acks, 0.5), pct(&acks, 0.99));
    running.shutdown().await
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let total: u64 = args.next().map(|a| a.parse()).transpose()?.unwrap_or(20_000);
    let base = args.next().map(PathBuf::from).unwrap_or_else(std::env::temp_dir).join(format!("gpmpc-ingest-{}", std::process::id()));
    std::fs::create_dir_all(&base)?;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    println!("{total} Pendulum transitions per row, data directories under {}\n", base.display());
    println!("| storage | transitions per stream | transitions/s | ack p50 (ms) | ack p99 (ms) |");
    println!("|---|---|---|---|---|");
    // Two rounds in alternating order: on a shared machine the spread between rounds is the
    // noise to read the differences against.
    for round in 0..2 {
        for per_stream in [200u64, 1] {
            let n = if per_stream == 1 { total / 10 } else { total };
            let mut runs: Vec<(&str, Option<PathBuf>, FsyncPolicy)> = vec![
                ("memory only", None, FsyncPolicy::BeforeAck),
                ("data_dir, fsync never", Some(base.join(format!("never-{per_stream}-{round}"))), FsyncPolicy::Never),
                ("data_dir, fsync before_ack", Some(base.join(format!("ack-{per_stream}-{round}"))), FsyncPolicy::BeforeAck),
            ];
            if round == 1 {
                runs.reverse();
            }
            for (label, dir, fsync) in runs {
                rt.block_on(run(label, dir, fsync, n, per_stream))?;
            }
        }
    }

    // Restoring what the last 200-per-stream run stored: start() reads every log before it listens.
    let dir = base.join("ack-200-1");
    let t0 = Instant::now();
    let restored = rt.block_on(server::start(ServerConfig { listen: ([127, 0, 0, 1], 0).into(), data_dir: Some(dir), ..ServerConfig::default() }))?;
    let took = t0.elapsed();
    let stored = restored.registry.list().iter().map(|s| s.status().transitions_stored).sum::<u64>();
    rt.block_on(restored.shutdown())?;
    println!("\nrestart: {stored} transitions restored from the log and serving after {:.1} ms", took.as_secs_f64() * 1e3);

    // One checkpoint at the default size (hidden 256, Pendulum dims).
    let model = WorldModel::new(3, 1, &AgentConfig::default(), &mut rand_pcg::Pcg64::seed_from_u64(1))?;
    let dir = base.join("checkpoints");
    std::fs::create_dir_all(&dir)?;
    let cd = CheckpointDir::new(dir, 2);
    let mut times = Vec::new();
    let mut bytes = 0;
    for i in 0..10 {
        let t0 = Instant::now();
        let state = model.export_state();
        let meta = CheckpointMeta {
            format: checkpoint::FORMAT,
            model_version: i,
            updates_done: i,
            transitions_stored: 0,
            losses: [0.0; 4],
            adam_steps: state.adam_steps.into_iter().collect(),
            trainer_rng: Some(rand_pcg::Pcg64::seed_from_u64(i)),
            extra: Default::default(),
        };
        let path = cd.save(&Checkpoint { meta, tensors: state.tensors })?;
        times.push(t0.elapsed());
        bytes = std::fs::metadata(path)?.len();
    }
    times.sort();
    println!(
        "checkpoint at hidden 256: {:.1} MB, export + encode + write + fsync + rename median {:.1} ms, max {:.1} ms",
        bytes as f64 / 1e6,
        pct(&times, 0.5),
        pct(&times, 1.0)
    );
    let _ = std::fs::remove_dir_all(&base);
    Ok(())
}
