//! Times one TD-MPC gradient update (world model + policy + targets) at the default size.
//! `cargo run --release -p gpmpc-server --example update`
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use gpmpc_server::config::AgentConfig;
use gpmpc_server::world::{Batch, WorldModel};
use rand::{Rng, SeedableRng};

fn main() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    let cfg = AgentConfig::default();
    for (ds, da) in [(3usize, 1usize), (17, 6)] {
        let mut wm = WorldModel::new(ds, da, &cfg, &mut rng).unwrap();
        let (h, n) = (5usize, 256usize);
        let mut r = |len: usize| (0..len).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<f32>>();
        let batch = Batch {
            horizon: h,
            batch: n,
            obs: r((h + 1) * n * ds),
            actions: r(h * n * da),
            rewards: r(h * n),
            continues: vec![1.0; h * n],
            weights: vec![1.0; n],
        };
        let mut rng2 = rand_pcg::Pcg64::seed_from_u64(2);
        for _ in 0..3 {
            wm.update(&batch, &mut rng2).unwrap();
        }
        let reps = 20;
        let t = Instant::now();
        for _ in 0..reps {
            wm.update(&batch, &mut rng2).unwrap();
        }
        println!("obs {ds} act {da}: {:.1} ms per update", t.elapsed().as_secs_f64() * 1e3 / reps as f64);
    }
}
