//! A hash of every parameter and priority after ten seeded TD-MPC updates, on one thread and
//! on two, at the Pendulum and HalfCheetah shapes: builds that print the same hashes on one
//! machine compute the same bits (a speed change to the update must leave them unchanged).
//! `cargo run --release -p gpmpc-server --example update_bits`
use gpmpc_server::config::AgentConfig;
use gpmpc_server::world::{Batch, WorldModel};
use rand::SeedableRng;

/// Folds one value's bits into the hash.
fn mix(acc: &mut u64, v: f32) {
    *acc = acc.wrapping_mul(1_000_003).wrapping_add(v.to_bits() as u64);
}

fn main() {
    for threads in [1usize, 2] {
        for (ds, da) in [(3usize, 1usize), (17, 6)] {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
            let cfg = AgentConfig::default();
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let mut wm = WorldModel::new(ds, da, &cfg, &mut rng).unwrap();
            let (h, n) = (5usize, 256usize);
            let mut acc = 0u64;
            let mut rng2 = rand_pcg::Pcg64::seed_from_u64(2);
            pool.install(|| {
                for _ in 0..10 {
                    let batch = Batch::uniform(h, n, ds, da, &mut rng);
                    let o = wm.update(&batch, &mut rng2).unwrap();
                    o.priorities.iter().for_each(|p| mix(&mut acc, *p));
                }
            });
            for t in wm.export_state().tensors {
                t.data.iter().for_each(|v| mix(&mut acc, *v));
            }
            println!("threads {threads} obs {ds}: hash {acc:016x}");
        }
    }
}
