//! Times the correction's fused kernel sums alone, one output over a planner block's 537 rows,
//! at HalfCheetah's 23 inputs and DKL's 3 features, m = 256 and 1,024, beside the product
//! that is their floor, the (537 × d)·(d × m) cross term (medians over rounds that
//! interleave the two). Random points: only the time is read, and the sums' work does not
//! depend on the values. `cargo run --release -p gpmpc-server --example kernel_sum`
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use gpmpc_server::simd::{kernel_sum, CentredPoints, Profile};
use rand::{Rng, SeedableRng};
use std::time::Instant;
fn main() {
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    for (d, m) in [(23usize, 256usize), (23, 1024), (3, 256), (3, 1024)] {
        let n = 537;
        let x: Vec<f32> = (0..n * d).map(|_| rng.random_range(-1.0..1.0)).collect();
        let z: Vec<f32> = (0..m * d).map(|_| rng.random_range(-1.0..1.0)).collect();
        let w: Vec<f32> = (0..m).map(|_| rng.random_range(-1.0..1.0)).collect();
        let pts = CentredPoints::new(&z, d);
        let xs: Vec<f32> = (0..n).map(|i| (0..d).map(|k| x[k * n + i] * x[k * n + i]).sum()).collect();
        let xm = Mat::<f32>::zeros(n, d);
        let zm = Mat::<f32>::zeros(d, m);
        let mut cross = Mat::<f32>::zeros(n, m);
        let mut padded = Vec::new();
        for p in [Profile::Rbf, Profile::Matern32, Profile::Matern12] {
            let (mut a, mut f) = (Vec::new(), Vec::new());
            for _ in 0..15 {
                let mut acc = vec![0.0f32; n];
                let t = Instant::now();
                for _ in 0..20 {
                    kernel_sum(p, &x, &xs, n, &pts.with_weights(&w), &mut acc, &mut padded);
                }
                a.push(t.elapsed().as_secs_f64() * 1e6 / 20.0);
                std::hint::black_box(&acc);
                let t = Instant::now();
                for _ in 0..20 {
                    matmul(cross.as_mut(), Accum::Replace, xm.as_ref(), zm.as_ref(), 1.0f32, Par::Seq);
                }
                f.push(t.elapsed().as_secs_f64() * 1e6 / 20.0);
            }
            a.sort_by(f64::total_cmp);
            f.sort_by(f64::total_cmp);
            println!("d {d} m {m} {p:?}: kernel_sum {:.0} us, cross-term GEMM {:.0} us, x{:.2}", a[7], f[7], a[7] / f[7]);
        }
    }
}
