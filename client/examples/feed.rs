//! Gives a server training work for a load test: creates `--sessions` Pendulum-shaped
//! sessions (3 observations, 1 action in [-2, 2], the default agent, real-time mode) and
//! streams `--transitions` random transitions into each, so that every trainer owes
//! `transitions` gradient updates (800 when seeding ends, then one per step) and trains while
//! the load runs. Prints the session ids, one per line.
//!
//! `cargo run --release -p gpmpc-client --example feed -- --server http://127.0.0.1:50051`

use clap::Parser;
use gpmpc_client::{proto, ConnectOptions, GpmpcClient, SessionSpec};
use rand::{Rng, SeedableRng};

#[derive(Parser)]
struct Args {
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    server: String,
    #[arg(long, default_value_t = 2)]
    sessions: usize,
    #[arg(long, default_value_t = 3000)]
    transitions: u64,
    #[arg(long, default_value = "feed")]
    prefix: String,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let mut client = GpmpcClient::connect_with(args.server.clone(), ConnectOptions::from_env()?).await?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    for i in 0..args.sessions {
        let spec = SessionSpec {
            name: format!("{}-{i}", args.prefix),
            observation_dim: 3,
            action_dim: 1,
            action_low: vec![-2.0],
            action_high: vec![2.0],
            seed: i as u64,
            config: None,
        };
        let id = client.create_session(spec).await?.session_id;
        let batch: Vec<proto::Transition> = (0..args.transitions)
            .map(|n| {
                let th: f32 = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
                let w: f32 = rng.random_range(-8.0..8.0);
                proto::Transition {
                    session_id: id.clone(),
                    episode: n / 200,
                    step: n % 200,
                    observation: vec![th.cos(), th.sin(), w],
                    action: vec![rng.random_range(-2.0..2.0)],
                    reward: -(th * th + 0.1 * w * w) as f64,
                    next_observation: vec![(th + 0.05).cos(), (th + 0.05).sin(), w],
                    terminated: false,
                    truncated: n % 200 == 199,
                }
            })
            .collect();
        let ack = client.stream_transitions(batch).await?;
        anyhow::ensure!(ack.rejected == 0, "rejected: {}", ack.first_rejection);
        println!("{id}");
    }
    Ok(())
}
