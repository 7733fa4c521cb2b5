//! Times a full GP refit (hyperparameter Adam steps + inducing points + variational caches) on
//! synthetic data at the two sizes.
//! `cargo run --release -p gpmpc-server --example gp_refit [label filter]`
//!
//! Every refit: 50 Adam steps (lr 1e-3) on fresh 256-row subsamples, pivoted Cholesky with
//! tolerance 1e-6, one variational cache per output on all n rows, RBF unless noted.
//! - Pendulum-like: n = 3,200, d = 4 (obs 3 + action 1), m ≤ 256, B = 4 outputs (3 next-state
//!   residuals + reward), all rows as pivoted-Cholesky candidates (the reference's `fps: False`).
//! - Swimmer-like: n = 15,000, d = 10, m ≤ 1,024, B = 9, 4,096 FPS candidates (swimmer.yaml).
//! - HalfCheetah-like: n = 15,000, d = 23 (obs 17 + action 6), m ≤ 1,024, B = 18, 4,096 FPS
//!   candidates.
//! "1 thread" runs everything in sequence with faer `Par::Seq`; "2 threads" runs the outputs
//! on the rayon pool. Wall and process CPU seconds are printed: on a machine shared with
//! other work the wall time includes time spent waiting for a core.
use std::time::Instant;

use faer::Mat;
use gpmpc_server::gp::{refit, InducingMode, Kernel, KernelKind, MultiOutputGp, RefitConfig};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

// As the server and the sim-bridge: the refit allocates fresh n × n and m × m matrices, which
// glibc would map and unmap (page faults) every time.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn synthetic(n: usize, d: usize, b: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let x = Mat::from_fn(n, d, |_, _| rng.random_range(-1.0..1.0));
    let w = Mat::from_fn(d, b, |_, _| rng.random_range(-1.0..1.0));
    let y = Mat::from_fn(n, b, |i, o| {
        let s: f64 = (0..d).map(|k| x[(i, k)] * w[(k, o)]).sum();
        (2.0 * s).sin() + 0.05 * ((i * 7 + o * 3) % 11) as f64 / 11.0
    });
    (x, y)
}

/// User + system CPU seconds of the whole process (all threads), from /proc/self/stat.
fn process_cpu_s() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else { return f64::NAN };
    // Fields after the parenthesised command name; utime and stime are fields 14 and 15.
    let rest = &stat[stat.rfind(')').map_or(0, |i| i + 2)..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN) + f.get(12).and_then(|v| v.parse().ok()).unwrap_or(f64::NAN);
    ticks / 100.0 // USER_HZ is 100 on Linux
}

struct Case {
    label: &'static str,
    kind: KernelKind,
    n: usize,
    d: usize,
    b: usize,
    m: usize,
    fps: usize,
    mode: InducingMode,
    parallel: bool,
}

fn run(c: &Case) {
    let (x, y) = synthetic(c.n, c.d, c.b, 7);
    let mut model = MultiOutputGp::new(Kernel::new(c.kind, c.d), c.b, 1e-3);
    let cfg = RefitConfig { subsample: 256, adam_steps: 50, m_max: c.m, tol: 1e-6, fps_candidates: c.fps, inducing: c.mode, parallel_outputs: c.parallel, ..Default::default() };
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    let cpu0 = process_cpu_s();
    let t = Instant::now();
    let (cache, rep) = refit(&mut model, x.as_ref(), y.as_ref(), &cfg, &mut rng).expect("refit failed");
    let wall = t.elapsed().as_secs_f64();
    let cpu = process_cpu_s() - cpu0;
    let probe = cache.predict_mean(x.as_ref().subrows(0, 64));
    let finite = (0..probe.ncols()).all(|j| probe.col_as_slice(j).iter().all(|v| v.is_finite()));
    let mll: f64 = rep.mll.iter().map(|v| v.unwrap_or(f64::NAN)).sum::<f64>() / c.b as f64;
    println!(
        "{:<52} wall {wall:7.2} s  cpu {cpu:7.2} s | hyper {:6.2}  fps {:5.2}  pivots {:5.2}  cache {:6.2} | cand {:5} m {:4} rel.err {:.1e} mll {:+.3} finite {finite}",
        c.label, rep.hyper_s, rep.fps_s, rep.pivots_s, rep.cache_s, rep.candidates, rep.num_inducing[0], rep.relative_error[0], mll
    );
}

fn main() {
    gpmpc_server::simd::flush_denormals();
    // An optional argument runs only the cases whose label contains it.
    let filter = std::env::args().nth(1).unwrap_or_default();
    use InducingMode::{PerOutput, Shared};
    use KernelKind::{Matern32, Rbf};
    #[rustfmt::skip]
    let cases = [
        Case { label: "Pendulum  n=3200  d=4  m=256  B=1  1 thread", kind: Rbf, n: 3_200, d: 4, b: 1, m: 256, fps: 0, mode: Shared, parallel: false },
        Case { label: "Pendulum  n=3200  d=4  m=256  B=4  shared Z 1 thread", kind: Rbf, n: 3_200, d: 4, b: 4, m: 256, fps: 0, mode: Shared, parallel: false },
        Case { label: "Pendulum  n=3200  d=4  m=256  B=4  per-out Z 1 thread", kind: Rbf, n: 3_200, d: 4, b: 4, m: 256, fps: 0, mode: PerOutput, parallel: false },
        Case { label: "Pendulum  n=3200  d=4  m=256  B=4  Matern32 1 thread", kind: Matern32, n: 3_200, d: 4, b: 4, m: 256, fps: 0, mode: Shared, parallel: false },
        Case { label: "Swimmer   n=15000 d=10 m=1024 B=9  shared Z 1 thread", kind: Rbf, n: 15_000, d: 10, b: 9, m: 1024, fps: 4096, mode: Shared, parallel: false },
        Case { label: "Swimmer   n=15000 d=10 m=1024 B=9  shared Z 2 threads", kind: Rbf, n: 15_000, d: 10, b: 9, m: 1024, fps: 4096, mode: Shared, parallel: true },
        Case { label: "HalfCh.   n=15000 d=23 m=1024 B=1  1 thread", kind: Rbf, n: 15_000, d: 23, b: 1, m: 1024, fps: 4096, mode: Shared, parallel: false },
        Case { label: "HalfCh.   n=15000 d=23 m=1024 B=18 shared Z 1 thread", kind: Rbf, n: 15_000, d: 23, b: 18, m: 1024, fps: 4096, mode: Shared, parallel: false },
        Case { label: "HalfCh.   n=15000 d=23 m=1024 B=18 shared Z 2 threads", kind: Rbf, n: 15_000, d: 23, b: 18, m: 1024, fps: 4096, mode: Shared, parallel: true },
        Case { label: "HalfCh.   n=15000 d=23 m=1024 B=18 per-out Z 1 thread", kind: Rbf, n: 15_000, d: 23, b: 18, m: 1024, fps: 4096, mode: PerOutput, parallel: false },
    ];
    println!("rayon threads: {}; part times (hyper/fps/pivots/cache) are wall seconds", rayon::current_num_threads());
    for c in cases.iter().filter(|c| c.label.contains(filter.as_str())) {
        run(c);
    }
}
