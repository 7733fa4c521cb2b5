//! Measures faer's f32 product throughput at the planner's shapes on this machine, one thread.
//! `cargo run --release -p gpmpc-server --example gemm`
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, Par};
use std::time::Instant;

fn main() {
    for (m, k, n) in [(512usize, 256usize, 256usize), (537, 256, 256), (256, 256, 537), (537, 4, 256), (256, 4, 537), (537, 256, 3), (3, 256, 537)] {
        let a = Mat::<f32>::from_fn(m, k, |i, j| ((i * 7 + j) % 13) as f32 * 0.01);
        let b = Mat::<f32>::from_fn(k, n, |i, j| ((i + 3 * j) % 11) as f32 * 0.01);
        let mut c = Mat::<f32>::zeros(m, n);
        for _ in 0..50 {
            matmul(c.as_mut(), Accum::Replace, a.as_ref(), b.as_ref(), 1.0f32, Par::Seq);
        }
        let reps = 400;
        let t = Instant::now();
        for _ in 0..reps {
            matmul(c.as_mut(), Accum::Replace, a.as_ref(), b.as_ref(), 1.0f32, Par::Seq);
        }
        let s = t.elapsed().as_secs_f64() / reps as f64;
        println!("{m}x{k} @ {k}x{n}: {:.3} ms, {:.1} GFLOP/s", s * 1e3, 2.0 * (m * k * n) as f64 / s / 1e9);
    }
}
