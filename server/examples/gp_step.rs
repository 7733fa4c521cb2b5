use faer::Mat;
use gpmpc_server::gp::{Kernel, KernelKind, MultiOutputGp};
use rand::{Rng, SeedableRng};
fn main() {
    gpmpc_server::simd::flush_denormals();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
    for (d, b) in [(4usize, 4usize), (23, 18)] {
        let x = Mat::from_fn(256, d, |_, _| rng.random_range(-1.0..1.0));
        let y = Mat::from_fn(256, b, |i, o| (x[(i, 0)] * (o + 1) as f64).sin());
        for kind in [KernelKind::Rbf, KernelKind::Matern32] {
            let mut m = MultiOutputGp::new(Kernel::new(kind, d), b, 1e-3);
            for par in [false, true] {
                let t = std::time::Instant::now();
                for _ in 0..20 { m.adam_step(x.as_ref(), y.as_ref(), par); }
                println!("d {d} B {b} {kind:?} parallel {par}: {:.2} ms/step", t.elapsed().as_secs_f64() * 1e3 / 20.0);
            }
        }
    }
}
