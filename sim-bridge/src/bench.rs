//! `sim-bridge bench`: the cost of one Plan at the default configuration, in-process and over
//! loopback gRPC, beside the bare matrix products that plan performs; then the GP correction:
//! plans with and without it at m = 256 and 1,024, on the raw state-action row and on deep-kernel
//! features (latent 3), and full refits, raw and deep-kernel, up to n = 15,000, each beside its
//! own products alone.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use crate::bench_envs::process_cpu_seconds;
use crate::output::outln;
use faer::Mat;
use gpmpc_client::{proto, GpmpcClient, SessionSpec};
use gpmpc_server::config::AgentConfig;
use gpmpc_server::gp::{refit, refit_per_output, DeepKernel, InducingMode, Kernel, KernelKind, MultiOutputGp, RefitConfig};
use gpmpc_server::plan::{self, PlanRequest};
use gpmpc_server::server::{self, ServerConfig};
use gpmpc_server::session::{Session, SessionSpec as CoreSpec};
use gpmpc_server::world::correction::Correction;
use gpmpc_server::world::Snapshot;
use rand::{Rng, SeedableRng};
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
    /// The same plan on a one-thread pool (plan_threads = 1).
    in_process_one_thread_median_ms: f64,
    grpc_median_ms: f64,
    grpc_p99_ms: f64,
}

#[derive(Serialize)]
struct CorrectedPlan {
    shape: String,
    kernel: String,
    /// Deep-kernel features per output (0: the raw state-action row).
    dkl_latent: usize,
    /// The pivoted Cholesky's cap, and the rank it stopped at (the largest over the outputs).
    m_max: usize,
    inducing_points: usize,
    uncorrected_median_ms: f64,
    corrected_median_ms: f64,
    corrected_p99_ms: f64,
    ratio: f64,
    /// The corrected plan's products alone (the MLPs', the extractor's, and each output's
    /// cross term and weighted sum as GEMMs), same threads, and the plan against them.
    matmul_gflop_per_plan: f64,
    floor_median_ms: f64,
    ratio_to_floor: f64,
    /// The uncorrected plan's products alone, and the plan against them, in the same sitting.
    uncorrected_floor_median_ms: f64,
    uncorrected_ratio_to_floor: f64,
    uncorrected_cpu_ms: f64,
    corrected_cpu_ms: f64,
    cpu_ratio: f64,
}

#[derive(Serialize)]
struct RefitFigures {
    label: String,
    n: usize,
    d: usize,
    outputs: usize,
    m_max: usize,
    fps_candidates: usize,
    /// Deep-kernel features per output (0: the raw state-action row).
    dkl_latent: usize,
    /// The largest rank over the outputs.
    inducing_points: usize,
    /// The deep kernel's features of all n rows (0 without).
    features_s: f64,
    hyper_step_s: f64,
    fps_s: f64,
    pivots_s: f64,
    cache_s: f64,
    total_s: f64,
    /// The same refit's products and factorisations alone ([`refit_floor`]), and the refit
    /// against them.
    floor_s: f64,
    ratio_to_floor: f64,
    cpu_s: f64,
}

/// Best-effort plans over loopback gRPC under one deadline (the default Pendulum agent).
#[derive(Serialize)]
struct BestEffortFigures {
    deadline_ms: f64,
    calls: usize,
    /// Answered with an action (the rest: DEADLINE_EXCEEDED).
    answered: usize,
    /// Answered later than the deadline, as the caller measured.
    late: usize,
    latency_p50_ms: f64,
    latency_p99_ms: f64,
    latency_max_ms: f64,
    mean_iterations: f64,
}

/// What loopback gRPC adds to a plan (default Pendulum agent): a best-effort plan whose
/// deadline leaves no MPPI iteration, answered by the policy's action and the predictions
/// along it, over gRPC, paired call by call with the same answer computed in-process. The
/// work is ~0.5 ms, so a full plan's drift (tens of ms between minutes) does not swamp the
/// difference; what it adds is the transport, validation, admission and conversion a full
/// plan's round trip has too (the answer has the same size). The pairs alternate which of
/// the two runs first: whichever runs second finds the networks' weights warm in the caches,
/// which on a 2-vCPU Zen 1 moved the median difference by ~0.3 ms (0.33–0.42 ms with gRPC
/// first, 0.64–0.76 ms with in-process first), so each order is reported as well as both.
#[derive(Serialize)]
struct TransportFigures {
    /// Calls paired; `late` more outlasted the deadline and are left out.
    calls: usize,
    late: usize,
    grpc_median_ms: f64,
    in_process_median_ms: f64,
    /// The median and 90th percentile of the paired differences, gRPC − in-process.
    added_median_ms: f64,
    added_p90_ms: f64,
    /// The median difference over the pairs where the gRPC call ran first, and second.
    added_median_grpc_first_ms: f64,
    added_median_in_process_first_ms: f64,
}

/// An exploring plan of `obs` that answers with what it has when its deadline comes.
fn best_effort_request(session_id: &str, obs: &[f32]) -> proto::PlanRequest {
    proto::PlanRequest {
        session_id: session_id.to_owned(),
        observation: obs.to_vec(),
        explore: true,
        on_deadline: proto::OnDeadline::BestEffort as i32,
        ..Default::default()
    }
}

async fn transport_figures(client: &mut GpmpcClient, session_id: &str, session: &Session, obs: &[f32], calls: usize) -> anyhow::Result<TransportFigures> {
    let req = best_effort_request(session_id, obs);
    let deadline = Some(Duration::from_millis(2));
    let (mut grpc, mut local, mut added) = (Vec::with_capacity(calls), Vec::with_capacity(calls), Vec::with_capacity(calls));
    let (mut added_grpc_first, mut added_in_process_first) = (Vec::new(), Vec::new());
    let in_process = || {
        let t = Instant::now();
        std::hint::black_box(session.policy_action(obs));
        t.elapsed()
    };
    let mut late = 0;
    for i in 0..calls + 10 {
        let grpc_first = i % 2 == 0;
        let before = (!grpc_first).then(in_process);
        let t = Instant::now();
        let r = match client.plan_with(req.clone(), deadline).await {
            Ok(r) => r,
            // The 2 ms deadline also bounds the call: a hiccup of this shared host can outlast
            // it, and such a call has no answer to pair.
            Err(s) if s.code() == tonic::Code::DeadlineExceeded => {
                late += 1;
                continue;
            }
            Err(s) => return Err(s.into()),
        };
        let g = t.elapsed();
        anyhow::ensure!(r.iterations == 0, "a 2 ms best-effort plan ran {} MPPI iterations: no fallback to pair with", r.iterations);
        let l = before.unwrap_or_else(in_process);
        // The first calls warm both paths up.
        if i >= 10 {
            let d = g.saturating_sub(l);
            grpc.push(g);
            local.push(l);
            added.push(d);
            let by_order = if grpc_first { &mut added_grpc_first } else { &mut added_in_process_first };
            by_order.push(d);
        }
    }
    for v in [&mut grpc, &mut local, &mut added, &mut added_grpc_first, &mut added_in_process_first] {
        v.sort();
    }
    anyhow::ensure!(late * 10 <= calls, "{late} of {} best-effort calls outlasted their 2 ms deadline: no transport figure", calls + 10);
    Ok(TransportFigures {
        calls: grpc.len(),
        late,
        grpc_median_ms: percentile(&grpc, 0.5),
        in_process_median_ms: percentile(&local, 0.5),
        added_median_ms: percentile(&added, 0.5),
        added_p90_ms: percentile(&added, 0.9),
        added_median_grpc_first_ms: percentile(&added_grpc_first, 0.5),
        added_median_in_process_first_ms: percentile(&added_in_process_first, 0.5),
    })
}

/// PlanBatch in-process: time per observation against single plans (default Pendulum agent).
#[derive(Serialize)]
struct BatchFigures {
    observations: usize,
    single_plan_median_ms: f64,
    batch_median_ms: f64,
    per_observation_ms: f64,
    ratio_to_single: f64,
}

/// One gradient update beside the matrix products it performs, run alone on the same threads;
/// and the GP-TD-MPC update (the same plus one MLL hyperparameter step per output on the
/// 256-row subsample) beside those products plus its dense factorisations alone.
#[derive(Serialize)]
struct UpdateFigures {
    shape: String,
    obs_dim: usize,
    act_dim: usize,
    products: usize,
    matmul_gflop_per_update: f64,
    update_median_ms: f64,
    products_median_ms: f64,
    products_gflops: f64,
    ratio: f64,
    update_one_thread_median_ms: f64,
    products_one_thread_median_ms: f64,
    ratio_one_thread: f64,
    gp_kernel: String,
    gp_outputs: usize,
    gp_subsample: usize,
    gp_update_median_ms: f64,
    /// The products above plus, per output, the Cholesky and inverse of the subsample's
    /// kernel matrix (what the MLL gradient needs), alone.
    gp_floor_median_ms: f64,
    gp_ratio: f64,
}

/// One figure beside the Python reference's same figure, measured in the same sitting.
#[derive(Serialize)]
struct AgainstReference {
    figure: String,
    gpmpc_ms: f64,
    reference_ms: f64,
    ratio: f64,
}

#[derive(Serialize)]
struct AllFigures {
    /// The CPU the figures were taken on ([`crate::results_table::this_machine`]).
    machine: String,
    against_reference: Vec<AgainstReference>,
    updates: Vec<UpdateFigures>,
    plans: Vec<Figures>,
    batches: Vec<BatchFigures>,
    best_effort: Vec<BestEffortFigures>,
    transport: Option<TransportFigures>,
    corrected_plans: Vec<CorrectedPlan>,
    refits: Vec<RefitFigures>,
}

/// `calls` best-effort plans under each deadline: how many are answered, how late, and how
/// many MPPI iterations fit.
async fn best_effort_figures(client: &mut GpmpcClient, session_id: &str, obs: &[f32], calls: usize) -> anyhow::Result<Vec<BestEffortFigures>> {
    let mut out = Vec::new();
    for deadline_ms in [2.0, 5.0, 10.0, 20.0, 40.0] {
        let deadline = Duration::from_secs_f64(deadline_ms / 1e3);
        let req = best_effort_request(session_id, obs);
        let (mut lat, mut iterations, mut answered) = (Vec::with_capacity(calls), 0u64, 0);
        for _ in 0..calls {
            let t = Instant::now();
            let r = client.plan_with(req.clone(), Some(deadline)).await;
            lat.push(t.elapsed());
            if let Ok(p) = r {
                answered += 1;
                iterations += p.iterations as u64;
            }
        }
        lat.sort();
        let f = BestEffortFigures {
            deadline_ms,
            calls,
            answered,
            late: lat.iter().filter(|l| **l > deadline).count(),
            latency_p50_ms: percentile(&lat, 0.5),
            latency_p99_ms: percentile(&lat, 0.99),
            latency_max_ms: lat.last().map_or(0.0, |l| l.as_secs_f64() * 1e3),
            mean_iterations: iterations as f64 / answered.max(1) as f64,
        };
        outln!(
            "best effort, deadline {:>4.0} ms: answered {}/{} ({} late), latency p50 {:.2} ms p99 {:.2} ms max {:.2} ms, MPPI iterations {:.1} of 6",
            f.deadline_ms,
            f.answered,
            f.calls,
            f.late,
            f.latency_p50_ms,
            f.latency_p99_ms,
            f.latency_max_ms,
            f.mean_iterations
        );
        out.push(f);
    }
    Ok(out)
}

/// Smooth residual-like synthetic data: inputs in [-1, 1]^d, one sine target per output.
fn synthetic(n: usize, d: usize, b: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let x = Mat::from_fn(n, d, |_, _| rng.random_range(-1.0..1.0));
    let w = Mat::from_fn(d, b, |_, _| rng.random_range(-1.0..1.0));
    let y = Mat::from_fn(n, b, |i, o| (2.0 * (0..d).map(|k| x[(i, k)] * w[(k, o)]).sum::<f64>()).sin());
    (x, y)
}

/// Joint extractor + hyperparameter steps before a deep-kernel refit: Pendulum's first block of
/// updates under the reference protocol (max(400, seed steps)).
const DKL_STEPS_BEFORE_REFIT: usize = 400;

/// A refit's outcome in the bench: the planner's correction and the refit's report, with the
/// time the deep kernel's features of all rows took (0 without).
struct TimedRefit {
    correction: Correction,
    report: gpmpc_server::gp::RefitReport,
    features_s: f64,
    /// Wall and process CPU seconds of features and refit (not the training before them).
    wall_s: f64,
    cpu_s: f64,
}

/// A refit on synthetic data of the snapshot's shape, as the trainer runs it (one MLL step,
/// pivoted Cholesky capped at `m`, one cache per output on all rows). `latent` > 0: on the
/// features of a deep kernel (hidden width 256, as the reference's) trained for
/// [`DKL_STEPS_BEFORE_REFIT`] steps first, each output with inducing points of its own, as
/// the trainer does.
fn timed_refit(kind: KernelKind, n: usize, d: usize, b: usize, m: usize, fps: usize, latent: usize) -> anyhow::Result<TimedRefit> {
    let (x, y) = synthetic(n, d, b, 7);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
    let kernel_dim = if latent > 0 { latent } else { d };
    let mut model = MultiOutputGp::new(Kernel::new(kind, kernel_dim), b, 1e-3);
    let cfg = RefitConfig {
        subsample: 256,
        adam_steps: 1,
        m_max: m,
        tol: 1e-6,
        fps_candidates: fps,
        inducing: if latent > 0 { InducingMode::PerOutput } else { InducingMode::Shared },
        cache: gpmpc_server::gp::CacheOptions { keep_variance: false, ..Default::default() },
        parallel_outputs: true,
        cancel: None,
    };
    if latent == 0 {
        let (t, cpu0) = (Instant::now(), process_cpu_seconds());
        let (cache, report) = refit(&mut model, x.as_ref(), y.as_ref(), &cfg, &mut rng)?;
        let (wall_s, cpu_s) = (t.elapsed().as_secs_f64(), process_cpu_seconds() - cpu0);
        return Ok(TimedRefit { correction: Correction::from_cache(&cache).expect("outputs"), report, features_s: 0.0, wall_s, cpu_s });
    }
    // The service refits only after seeding's updates have trained the extractor (one joint
    // MLL step each): the bench does the same number of steps as Pendulum's first block.
    let mut dk = DeepKernel::new(d, 256, latent, b, 1e-3, 0.0, &mut rng);
    for _ in 0..DKL_STEPS_BEFORE_REFIT {
        let idx = rand::seq::index::sample(&mut rng, n, 256.min(n)).into_vec();
        let (xs, ys) = (gpmpc_server::gp::gather_rows(x.as_ref(), &idx), gpmpc_server::gp::gather_rows(y.as_ref(), &idx));
        dk.adam_step(&mut model, xs.as_ref(), ys.as_ref(), true);
    }
    let (t, cpu0) = (Instant::now(), process_cpu_seconds());
    let f = dk.features(x.as_ref());
    let features_s = t.elapsed().as_secs_f64();
    let (cache, report) = refit_per_output(&mut model, &dk.slices(&f), y.as_ref(), &cfg, &mut rng)?;
    let (wall_s, cpu_s) = (t.elapsed().as_secs_f64(), process_cpu_seconds() - cpu0);
    Ok(TimedRefit { correction: Correction::from_cache(&cache).expect("outputs").with_features(&dk.extractor), report, features_s, wall_s, cpu_s })
}

/// Performs only the products and factorisations of a refit (one MLL step, pivoted Cholesky
/// on `candidates` rows, one cache per output on all `n` rows), same shapes, on the calling
/// pool with the outputs in parallel as the refit runs them. Per output: the Cholesky factor
/// and inverse of the `sub`-row subsample's kernel matrix; the pivoted Cholesky's projections
/// (c·m² multiply-adds, here one (c × m)·(m × m/2) product; once for all outputs when they
/// share inducing points); the cache's cross terms K_ZZ and K_XZ as (· × d)·(d × m) products,
/// its two m × m factorisations, the triangular solve L⁻¹K_ZX and the Gram matrix A Aᵀ over
/// the rows in the cache's blocks (`CacheOptions::block_rows`). What is not a product (kernel
/// profiles, FPS, the greedy pivot search) is what the refit adds to this. `extractor`: the deep kernel's (input, hidden,
/// output) widths, whose two products over the `n` rows come first.
fn refit_floor(n: usize, d: usize, ms: &[usize], candidates: usize, shared_pivots: bool, sub: usize, extractor: Option<(usize, usize, usize)>) {
    use faer::linalg::matmul::{matmul, triangular};
    use faer::{Accum, Par};
    use gpmpc_server::gp::{psd_safe_cholesky, JitterLadder};
    use rayon::prelude::*;
    let ladder = JitterLadder::default();
    let factor = |k: usize| psd_safe_cholesky(Mat::<f64>::identity(k, k).as_ref(), &ladder, Par::Seq, "floor").expect("identity");
    let product = |rows: usize, inner: usize, cols: usize| {
        let mut out = Mat::<f64>::zeros(rows, cols);
        matmul(out.as_mut(), Accum::Replace, Mat::<f64>::zeros(rows, inner).as_ref(), Mat::<f64>::zeros(inner, cols).as_ref(), 1.0, Par::Seq);
        std::hint::black_box(out);
    };
    let pivots = |m: usize| product(candidates, m, m / 2);
    if let Some((input, hidden, out)) = extractor {
        product(n, input, hidden);
        product(n, hidden, out);
    }
    if shared_pivots {
        pivots(ms.iter().copied().max().unwrap_or(0));
    }
    ms.par_iter().for_each(|&m| {
        std::hint::black_box(factor(sub).inverse(Par::Seq));
        if !shared_pivots {
            pivots(m);
        }
        product(m, d, m);
        let l_zz = factor(m);
        let mut gram = Mat::<f64>::zeros(m, m);
        let block = gpmpc_server::gp::CacheOptions::default().block_rows;
        for start in (0..n).step_by(block) {
            let rows = (n - start).min(block);
            product(rows, d, m);
            let mut a = Mat::<f64>::zeros(m, rows);
            l_zz.solve_l_in_place(a.as_mut(), Par::Seq);
            triangular::matmul(
                gram.as_mut(),
                triangular::BlockStructure::TriangularLower,
                Accum::Add,
                a.as_ref(),
                triangular::BlockStructure::Rectangular,
                a.as_ref().transpose(),
                triangular::BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            );
        }
        std::hint::black_box(factor(m));
    });
    gpmpc_server::simd::clear_upper_state();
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

/// `f` and `g` timed alternately, `n` calls each after 10 unmeasured pairs, sorted: a cost
/// and its floor measured so, pair by pair, see the same drift of this machine's rate (on a
/// shared 2-vCPU host, 50-call medians taken one after the other differ by up to 26%). Also the
/// process CPU seconds per call of `f`.
fn time_interleaved(n: usize, mut f: impl FnMut(), mut g: impl FnMut()) -> (Vec<Duration>, Vec<Duration>, f64) {
    for _ in 0..n.min(10) {
        f();
        g();
    }
    let (mut tf, mut tg, mut cpu) = (Vec::with_capacity(n), Vec::with_capacity(n), 0.0);
    for _ in 0..n {
        let (t, c) = (Instant::now(), process_cpu_seconds());
        f();
        tf.push(t.elapsed());
        cpu += process_cpu_seconds() - c;
        let t = Instant::now();
        g();
        tg.push(t.elapsed());
    }
    tf.sort();
    tg.sort();
    (tf, tg, cpu / n.max(1) as f64)
}

/// Milliseconds per call over `calls` calls, after as many unmeasured ones.
fn ms_per_call(calls: usize, f: &mut dyn FnMut()) -> f64 {
    for _ in 0..calls {
        f();
    }
    let t = Instant::now();
    for _ in 0..calls {
        f();
    }
    t.elapsed().as_secs_f64() * 1e3 / calls as f64
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The update figures of one shape; the update, its products and the GP step interleave
/// round by round, so a change of machine speed during the bench touches all of them alike.
fn update_figures(label: &str, ds: usize, da: usize, iters: usize, pool: &rayon::ThreadPool, pool1: &rayon::ThreadPool) -> anyhow::Result<UpdateFigures> {
    use gpmpc_server::world::{mlp::run_products, Batch, WorldModel};
    let cfg = AgentConfig::default();
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    let mut wm = WorldModel::new(ds, da, &cfg, &mut rng)?;
    let (h, n) = (cfg.planner.horizon as usize, cfg.training.batch_size as usize);
    let batch = Batch::uniform(h, n, ds, da, &mut rng);
    let products = wm.update_products(h, n);
    let flops: f64 = products.iter().map(|p| p.flops()).sum();
    // The hyperparameter step of an RBF correction on the default subsample.
    let (sub, outputs, d) = (cfg.gp.mll_subsample as usize, ds + 1, ds + da);
    let mut grng = rand_pcg::Pcg64::seed_from_u64(2);
    let gx = Mat::<f64>::from_fn(sub, d, |_, _| grng.random_range(-1.0..1.0));
    let gy = Mat::<f64>::from_fn(sub, outputs, |i, b| (gx[(i, b % d)] * 2.0).sin() * 0.1);
    let mut gp = MultiOutputGp::new(Kernel::new(KernelKind::Rbf, d), outputs, 0.05);
    let spd = {
        let b = Mat::<f64>::from_fn(sub, sub, |_, _| grng.random_range(-1.0..1.0));
        let mut a = &b * b.transpose() * (1.0 / sub as f64);
        for i in 0..sub {
            a[(i, i)] += 1.0;
        }
        a
    };
    let ladder = gpmpc_server::gp::JitterLadder::default();
    let factorisations = || {
        use rayon::prelude::*;
        (0..outputs).into_par_iter().for_each(|_| {
            let chol = gpmpc_server::gp::psd_safe_cholesky(spd.as_ref(), &ladder, faer::Par::Seq, "bench").expect("SPD");
            std::hint::black_box(chol.inverse(faer::Par::Seq));
        });
    };
    let mut trng = rand_pcg::Pcg64::seed_from_u64(3);
    let calls = 5;
    let rounds = (iters / calls).clamp(3, 20);
    let (mut u, mut f, mut u1, mut f1, mut g, mut gf) = (vec![], vec![], vec![], vec![], vec![], vec![]);
    for _ in 0..rounds {
        u.push(pool.install(|| ms_per_call(calls, &mut || drop(wm.update(&batch, &mut trng).expect("update")))));
        f.push(pool.install(|| ms_per_call(calls, &mut || run_products(&products))));
        u1.push(pool1.install(|| ms_per_call(calls, &mut || drop(wm.update(&batch, &mut trng).expect("update")))));
        f1.push(pool1.install(|| ms_per_call(calls, &mut || run_products(&products))));
        g.push(pool.install(|| {
            ms_per_call(calls, &mut || {
                wm.update(&batch, &mut trng).expect("update");
                gp.adam_step(gx.as_ref(), gy.as_ref(), true);
            })
        }));
        gf.push(pool.install(|| {
            ms_per_call(calls, &mut || {
                run_products(&products);
                factorisations();
            })
        }));
    }
    let (u, f, u1, f1, g, gf) = (median(u), median(f), median(u1), median(f1), median(g), median(gf));
    Ok(UpdateFigures {
        shape: label.into(),
        obs_dim: ds,
        act_dim: da,
        products: products.len(),
        matmul_gflop_per_update: flops / 1e9,
        update_median_ms: u,
        products_median_ms: f,
        products_gflops: flops / 1e6 / f,
        ratio: u / f,
        update_one_thread_median_ms: u1,
        products_one_thread_median_ms: f1,
        ratio_one_thread: u1 / f1,
        gp_kernel: "Rbf".into(),
        gp_outputs: outputs,
        gp_subsample: sub,
        gp_update_median_ms: g,
        gp_floor_median_ms: gf,
        gp_ratio: g / gf,
    })
}

/// A part of the bench that `--only` selects.
#[derive(Clone, Copy, PartialEq, Eq, Debug, clap::ValueEnum)]
pub enum Part {
    Updates,
    Plans,
    Gp,
}

/// The figures both benches have: (label, ours, the key of `ref_bench.py`'s `summary_ms`).
fn against_reference(path: &std::path::Path, all: &AllFigures) -> anyhow::Result<Vec<AgainstReference>> {
    let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("--reference {}: {e}", path.display()))?;
    let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("--reference {}: {e}", path.display()))?;
    let summary = json.get("summary_ms").ok_or_else(|| anyhow::anyhow!("--reference {}: no summary_ms (not a ref_bench.py report)", path.display()))?;
    let mut ours: Vec<(String, f64, &str)> = Vec::new();
    for (shape, key) in [("Pendulum-v1", "pendulum"), ("HalfCheetah shape", "halfcheetah")] {
        if let Some(p) = all.plans.iter().find(|p| p.shape == shape) {
            ours.push((
                format!("{shape}: TD-MPC plan"),
                p.in_process_median_ms,
                if key == "pendulum" { "pendulum_tdmpc_plan_median" } else { "halfcheetah_tdmpc_plan_median" },
            ));
        }
        if let Some(u) = all.updates.iter().find(|u| u.shape == shape) {
            ours.push((
                format!("{shape}: TD-MPC update"),
                u.update_median_ms,
                if key == "pendulum" { "pendulum_tdmpc_update_median" } else { "halfcheetah_tdmpc_update_median" },
            ));
            ours.push((
                format!("{shape}: RBF update"),
                u.gp_update_median_ms,
                if key == "pendulum" { "pendulum_rbf_update_median" } else { "halfcheetah_rbf_update_median" },
            ));
        }
        if let Some(c) = all.corrected_plans.iter().find(|c| c.shape == shape && c.kernel == "Rbf" && c.m_max == 256) {
            ours.push((
                format!("{shape}: RBF plan, m = 256"),
                c.corrected_median_ms,
                if key == "pendulum" { "pendulum_rbf_plan_median" } else { "halfcheetah_rbf_plan_median" },
            ));
        }
        if let Some(r) = all.refits.iter().find(|r| r.dkl_latent == 0 && r.label.starts_with(if key == "pendulum" { "Pendulum" } else { "HalfCheetah" })) {
            ours.push((
                format!("{shape}: RBF refit (n = 3,200, m = 256)"),
                r.total_s * 1e3,
                if key == "pendulum" { "pendulum_rbf_cache" } else { "halfcheetah_rbf_cache" },
            ));
        }
    }
    Ok(ours
        .into_iter()
        .filter_map(|(figure, gpmpc_ms, key)| {
            let reference_ms = summary.get(key)?.as_f64()?;
            Some(AgainstReference { figure, gpmpc_ms, reference_ms, ratio: gpmpc_ms / reference_ms })
        })
        .collect())
}

pub async fn run(iters: usize, json: Option<PathBuf>, only: Option<Part>, reference: Option<PathBuf>) -> anyhow::Result<()> {
    let runs = |part: Part| only.is_none_or(|o| o == part);
    anyhow::ensure!(iters >= 1, "--iters must be at least 1");
    let machine = crate::results_table::this_machine();
    outln!("{}{machine}", crate::results_table::MACHINE_PREFIX);
    let shapes = [("Pendulum-v1", 3usize, 1usize), ("HalfCheetah shape", 17, 6)];
    let make_pool = |n| rayon::ThreadPoolBuilder::new().num_threads(n).start_handler(|_| gpmpc_server::simd::flush_denormals()).build();
    let pool = make_pool(2)?;
    let pool1 = make_pool(1)?;
    let mut updates = Vec::new();
    for (label, ds, da) in shapes.into_iter().filter(|_| runs(Part::Updates)) {
        let u = update_figures(label, ds, da, iters, &pool, &pool1)?;
        outln!(
            "{:<18} update (batch 256, horizon 5): {} products, {:.2} GFLOP | 2 threads {:.2} ms, products alone {:.2} ms ({:.0} GFLOP/s): {:.2}x | 1 thread {:.2} ms, products {:.2} ms: {:.2}x | with the RBF MLL step ({} outputs, {} rows) {:.2} ms, floor {:.2} ms: {:.2}x",
            u.shape, u.products, u.matmul_gflop_per_update, u.update_median_ms, u.products_median_ms, u.products_gflops, u.ratio,
            u.update_one_thread_median_ms, u.products_one_thread_median_ms, u.ratio_one_thread,
            u.gp_outputs, u.gp_subsample, u.gp_update_median_ms, u.gp_floor_median_ms, u.gp_ratio
        );
        updates.push(u);
    }
    let running = server::start(ServerConfig { listen: ([127, 0, 0, 1], 0).into(), ..Default::default() }).await?;
    let mut client = GpmpcClient::connect(format!("http://{}", running.addr)).await?;
    let mut all = Vec::new();
    let mut best_effort = Vec::new();
    let mut transport = None;
    let mut batches = Vec::new();
    for (label, ds, da) in shapes.into_iter().filter(|_| runs(Part::Plans)) {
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
        let plan_and_floor = || {
            time_interleaved(
                iters,
                || {
                    session.plan(&obs, false, true, Default::default()).expect("no deadline");
                },
                || plan::matmul_floor(&snapshot, &cfg.planner),
            )
        };
        let (inproc, bare, _) = pool.install(plan_and_floor);
        let (inproc1, bare1, _) = pool1.install(plan_and_floor);
        if ds == 3 {
            let single = percentile(&inproc, 0.5);
            for n in [1usize, 8, 32] {
                let many: Vec<Vec<f32>> = (0..n).map(|p| obs.iter().map(|v| v + 0.01 * p as f32).collect()).collect();
                let t = pool.install(|| {
                    time_n((iters / n).max(5), || {
                        session.plan_batch(&many, true, Default::default()).expect("no deadline");
                    })
                });
                let batch = percentile(&t, 0.5);
                let f = BatchFigures {
                    observations: n,
                    single_plan_median_ms: single,
                    batch_median_ms: batch,
                    per_observation_ms: batch / n as f64,
                    ratio_to_single: batch / n as f64 / single,
                };
                outln!(
                    "PlanBatch of {:>2} (in-process): {:.2} ms, {:.2} ms per observation = {:.2}x a single plan ({:.2} ms)",
                    n,
                    f.batch_median_ms,
                    f.per_observation_ms,
                    f.ratio_to_single,
                    single
                );
                batches.push(f);
            }
        }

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
        if ds == 3 {
            best_effort = best_effort_figures(&mut client, &created.session_id, &obs, iters.min(100)).await?;
            let t = transport_figures(&mut client, &created.session_id, &session, &obs, 500).await?;
            outln!(
                "gRPC round trip adds {:.3} ms p50 ({:.3} ms p90; {:.3} ms p50 when the gRPC call runs first, {:.3} ms when second) to a plan: a best-effort plan answered by the policy fallback, {:.3} ms over gRPC against {:.3} ms in-process, paired over {} calls ({} late, left out)",
                t.added_median_ms,
                t.added_p90_ms,
                t.added_median_grpc_first_ms,
                t.added_median_in_process_first_ms,
                t.grpc_median_ms,
                t.in_process_median_ms,
                t.calls,
                t.late
            );
            transport = Some(t);
        }
        session.shutdown();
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
            in_process_one_thread_median_ms: percentile(&inproc1, 0.5),
            grpc_median_ms: percentile(&grpc, 0.5),
            grpc_p99_ms: percentile(&grpc, 0.99),
        };
        outln!(
            "{:<18} obs {:>2} act {}: matmuls {:.2} GFLOP/plan; bare products {:.2} ms on 2 threads ({:.0} GFLOP/s), {:.2} ms on 1 ({:.0} GFLOP/s) | in-process median {:.2} ms ({:.2}x the products) p99 {:.2} ms, on 1 thread {:.2} ms ({:.2}x) | gRPC median {:.2} ms p99 {:.2} ms",
            f.shape, ds, da, f.matmul_gflop_per_plan, f.bare_matmul_median_ms, f.bare_matmul_gflops,
            f.bare_matmul_one_thread_median_ms, f.bare_matmul_one_thread_gflops,
            f.in_process_median_ms, f.in_process_median_ms / f.bare_matmul_median_ms, f.in_process_p99_ms,
            f.in_process_one_thread_median_ms, f.in_process_one_thread_median_ms / f.bare_matmul_one_thread_median_ms, f.grpc_median_ms, f.grpc_p99_ms
        );
        all.push(f);
    }
    running.shutdown().await?;

    // The GP correction: the same in-process plan with and without it.
    let mut corrected_plans = Vec::new();
    for (label, ds, da) in shapes.into_iter().filter(|_| runs(Part::Gp)) {
        let mut cfg = AgentConfig::default();
        cfg.training.seed_steps = 0;
        let spec = CoreSpec {
            name: "bench-gp".into(),
            obs_dim: ds,
            act_dim: da,
            action_low: vec![-1.0; da],
            action_high: vec![1.0; da],
            seed: 1,
            config: cfg.clone(),
        };
        let session = Session::start("bench-gp".into(), spec)?;
        let base: Snapshot = (*session.current_snapshot()).clone();
        session.shutdown();
        let obs: Vec<f32> = (0..ds).map(|i| (i as f32 * 0.37).sin()).collect();
        // Wall times of the plan and of its products alone, interleaved, and CPU milliseconds
        // per plan.
        let time_plan = |snap: &Snapshot| {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
            let req = PlanRequest {
                observation: &obs,
                warm_start: None,
                std_floor: 0.05,
                explore: true,
                deadline: None,
                abandoned: None,
                best_effort_by: None,
                iteration_estimate: None,
            };
            let (t, floor, cpu_s) = pool.install(|| {
                time_interleaved(
                    iters,
                    || {
                        plan::plan(snap, &cfg.planner, &req, &mut rng).expect("no deadline");
                    },
                    || plan::matmul_floor(snap, &cfg.planner),
                )
            });
            (t, percentile(&floor, 0.5), cpu_s * 1e3)
        };
        let (plain_t, plain_floor, plain_cpu) = time_plan(&base);
        let plain = percentile(&plain_t, 0.5);
        outln!(
            "{:<18} plan without correction median {:.2} ms | its products alone {:.2} ms: {:.2}x the floor",
            label,
            plain,
            plain_floor,
            plain / plain_floor
        );
        for (kind, latent) in [(KernelKind::Rbf, 0), (KernelKind::Matern32, 0), (KernelKind::Rbf, 3), (KernelKind::Matern32, 3)] {
            for m in [256usize, 1024] {
                let r = pool.install(|| timed_refit(kind, 4 * m, ds + da, ds + 1, m, 0, latent))?;
                let mut snap = base.clone();
                snap.correction = Some(std::sync::Arc::new(r.correction));
                let (t, floor, cpu) = time_plan(&snap);
                let c = CorrectedPlan {
                    shape: label.into(),
                    kernel: if latent > 0 { format!("{kind:?}+DKL{latent}") } else { format!("{kind:?}") },
                    dkl_latent: latent,
                    m_max: m,
                    // With a deep kernel each output has its own rank: the largest.
                    inducing_points: r.report.num_inducing.iter().copied().max().unwrap_or(0),
                    uncorrected_median_ms: plain,
                    corrected_median_ms: percentile(&t, 0.5),
                    corrected_p99_ms: percentile(&t, 0.99),
                    ratio: percentile(&t, 0.5) / plain,
                    matmul_gflop_per_plan: plan::plan_matmul_flops(&snap, &cfg.planner) / 1e9,
                    floor_median_ms: floor,
                    ratio_to_floor: percentile(&t, 0.5) / floor,
                    uncorrected_floor_median_ms: plain_floor,
                    uncorrected_ratio_to_floor: plain / plain_floor,
                    uncorrected_cpu_ms: plain_cpu,
                    corrected_cpu_ms: cpu,
                    cpu_ratio: cpu / plain_cpu,
                };
                outln!(
                    "{:<18} {:<13} m ≤ {:>4} (rank {:>4}): plan without correction median {:.2} ms | with {:.2} ms (p99 {:.2}) = {:.2}x wall | CPU per plan {:.1} vs {:.1} ms = {:.2}x | its products alone ({:.2} GFLOP) {:.2} ms: {:.2}x the floor",
                    c.shape, c.kernel, c.m_max, c.inducing_points, c.uncorrected_median_ms, c.corrected_median_ms, c.corrected_p99_ms, c.ratio,
                    c.uncorrected_cpu_ms, c.corrected_cpu_ms, c.cpu_ratio, c.matmul_gflop_per_plan, c.floor_median_ms, c.ratio_to_floor
                );
                corrected_plans.push(c);
            }
        }
    }

    // Full refits: one MLL step + inducing points + caches, on the 2-thread pool.
    let mut refits = Vec::new();
    for (label, n, d, b, m, fps, latent) in [
        ("Pendulum n=3,200 m=256", 3200usize, 4usize, 4usize, 256usize, 0usize, 0usize),
        ("HalfCheetah n=3,200 m=256 (4,096 FPS)", 3200, 23, 18, 256, 4096, 0),
        ("Swimmer n=15,000 m=1,024 (4,096 FPS)", 15_000, 10, 9, 1024, 4096, 0),
        ("Swimmer DKL3 n=15,000 m=1,024 (4,096 FPS)", 15_000, 10, 9, 1024, 4096, 3),
        ("HalfCheetah DKL3 n=15,000 m=1,024 (4,096 FPS)", 15_000, 23, 18, 1024, 4096, 3),
    ]
    .into_iter()
    .filter(|_| runs(Part::Gp))
    {
        let r = pool.install(|| timed_refit(KernelKind::Rbf, n, d, b, m, fps, latent))?;
        let (wall_s, cpu_s, rep) = (r.wall_s, r.cpu_s, r.report);
        let floor_s = median(
            (0..3)
                .map(|_| {
                    let t = Instant::now();
                    let (kernel_dim, extractor) = if latent > 0 { (latent, Some((d, 256, b * latent))) } else { (d, None) };
                    pool.install(|| refit_floor(n, kernel_dim, &rep.num_inducing, if fps > 0 { fps } else { n }, latent == 0, 256, extractor));
                    t.elapsed().as_secs_f64()
                })
                .collect(),
        );
        let r = RefitFigures {
            label: label.into(),
            n,
            d,
            outputs: b,
            m_max: m,
            fps_candidates: fps,
            dkl_latent: latent,
            inducing_points: rep.num_inducing.iter().copied().max().unwrap_or(0),
            features_s: r.features_s,
            hyper_step_s: rep.hyper_s,
            fps_s: rep.fps_s,
            pivots_s: rep.pivots_s,
            cache_s: rep.cache_s,
            total_s: wall_s,
            cpu_s,
            floor_s,
            ratio_to_floor: wall_s / floor_s,
        };
        outln!(
            "refit {:<46} B {:>2}: total {:.2} s = features {:.2} + MLL step {:.3} + FPS {:.2} + pivoted Cholesky {:.2} + caches {:.2} (m = {}); CPU {:.2} s | products alone {:.2} s: {:.2}x",
            r.label,
            b,
            r.total_s,
            r.features_s,
            r.hyper_step_s,
            r.fps_s,
            r.pivots_s,
            r.cache_s,
            r.inducing_points,
            r.cpu_s,
            r.floor_s,
            r.ratio_to_floor
        );
        refits.push(r);
    }
    let mut figures = AllFigures { machine, against_reference: Vec::new(), updates, plans: all, batches, best_effort, transport, corrected_plans, refits };
    if let Some(path) = reference {
        figures.against_reference = against_reference(&path, &figures)?;
        for a in &figures.against_reference {
            outln!("{:<48} gpmpc {:>9.2} ms | reference {:>9.2} ms | {:.2}x", a.figure, a.gpmpc_ms, a.reference_ms, a.ratio);
        }
    }
    if let Some(p) = json {
        std::fs::write(&p, serde_json::to_string_pretty(&figures)?)?;
        outln!("figures: {}", p.display());
    }
    Ok(())
}
