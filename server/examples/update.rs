//! Times one TD-MPC gradient update (world model + policy + targets) at the default size,
//! beside its matrix products alone on the same two threads and on one: medians over rounds
//! that interleave the three, so a change of machine speed mid-run touches all alike.
//! `cargo run --release -p gpmpc-server --example update`
use std::time::Instant;

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use gpmpc_server::config::AgentConfig;
use gpmpc_server::world::mlp::run_products;
use gpmpc_server::world::{Batch, WorldModel};
use rand::SeedableRng;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    let cfg = AgentConfig::default();
    let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    for (ds, da) in [(3usize, 1usize), (17, 6)] {
        let mut wm = WorldModel::new(ds, da, &cfg, &mut rng).unwrap();
        let (h, n) = (5usize, 256usize);
        let batch = Batch::uniform(h, n, ds, da, &mut rng);
        let products = wm.update_products(h, n);
        let flops: f64 = products.iter().map(|p| p.flops()).sum();
        let mut rng2 = rand_pcg::Pcg64::seed_from_u64(2);
        let time = |pool: &rayon::ThreadPool, f: &mut (dyn FnMut() + Send)| {
            pool.install(|| {
                let t = Instant::now();
                for _ in 0..5 {
                    f();
                }
                t.elapsed().as_secs_f64() * 1e3 / 5.0
            })
        };
        let (mut upd, mut upd1, mut floor, mut floor1) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for round in 0..13 {
            let u = time(&two, &mut || {
                wm.update(&batch, &mut rng2).unwrap();
            });
            let u1 = time(&one, &mut || {
                wm.update(&batch, &mut rng2).unwrap();
            });
            let f = time(&two, &mut || run_products(&products));
            let f1 = time(&one, &mut || run_products(&products));
            if round > 0 {
                upd.push(u);
                upd1.push(u1);
                floor.push(f);
                floor1.push(f1);
            }
        }
        let (u, u1, f, f1) = (median(upd), median(upd1), median(floor), median(floor1));
        println!(
            "obs {ds} act {da}: {} products, {:.2} GFLOP | 2 threads: update {u:.1} ms, products alone {f:.1} ms ({:.0} GFLOP/s): {:.2}x | 1 thread: {u1:.1} ms, products {f1:.1} ms ({:.0} GFLOP/s): {:.2}x",
            products.len(),
            flops / 1e9,
            flops / 1e6 / f,
            u / f,
            flops / 1e6 / f1,
            u1 / f1
        );
    }
}
