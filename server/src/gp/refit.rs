//! One full refit of B independent GPs over shared inputs: hyperparameter Adam steps on random
//! subsamples, inducing points (FPS candidates when the data is large, then pivoted
//! Cholesky), and one variational cache per output.
//!
//! This is the unit of work the background trainer runs on its refit cadence (per episode by
//! default); it does not know about the trainer. Everything it returns is either complete and finite or
//! an error: a failed refit leaves nothing half-built to publish.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use faer::{Mat, MatRef};
use rand::seq::index::sample;
use rand::Rng;
use rayon::prelude::*;

use super::cache::{CacheOptions, VariationalCache};
use super::exact::MultiOutputGp;
use super::inducing::{farthest_point_sampling, pivoted_cholesky_kernel, pivoted_cholesky_shared, PivotedCholesky};
use super::linalg::GpError;

/// Where the outputs' inducing points come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InducingMode {
    /// One set for all outputs (the outputs share inputs, so they share inducing points):
    /// pivoted Cholesky of the mean of the outputs' kernels normalised to unit output scale;
    /// FPS on inputs scaled by the per-dimension geometric mean of their lengthscales.
    Shared,
    /// Each output its own set under its own kernel (the reference: `Z_b` per GP).
    PerOutput,
}

/// Refit settings (defaults: the reference's, `default.yaml` / `swimmer.yaml`).
#[derive(Debug, Clone)]
pub struct RefitConfig {
    /// Rows per hyperparameter step (uniform without replacement; `gp_simul_subsample_size`).
    pub subsample: usize,
    /// Adam steps on the MLL in this refit (the reference takes one per TD-MPC update, so a
    /// trainer may prefer to step separately and pass 0 here).
    pub adam_steps: usize,
    /// Inducing-point cap m.
    pub m_max: usize,
    /// Pivoted-Cholesky relative residual-trace tolerance (`error_tol`).
    pub tol: f64,
    /// FPS preselects this many candidates when the data has more rows; 0 disables FPS
    /// (`subsample_size` with `fps: True`).
    pub fps_candidates: usize,
    pub inducing: InducingMode,
    pub cache: CacheOptions,
    /// Run the outputs' work on the rayon pool.
    pub parallel_outputs: bool,
    /// Raised to stop the refit: checked before every hyperparameter step, inducing-point
    /// selection and output's conditioning, so a refit stops within one of them.
    pub cancel: Option<Arc<AtomicBool>>,
}

impl RefitConfig {
    fn check_cancel(&self) -> Result<(), GpError> {
        match &self.cancel {
            Some(c) if c.load(Ordering::Relaxed) => Err(GpError::Cancelled),
            _ => Ok(()),
        }
    }
}

impl Default for RefitConfig {
    fn default() -> Self {
        Self {
            subsample: 256,
            adam_steps: 0,
            m_max: 256,
            tol: 1e-6,
            fps_candidates: 0,
            inducing: InducingMode::Shared,
            cache: CacheOptions::default(),
            parallel_outputs: false,
            cancel: None,
        }
    }
}

/// What a refit did and how long each part took.
#[derive(Debug, Clone, Default)]
pub struct RefitReport {
    /// Per output: the MLL of the last successful hyperparameter step (None if none ran).
    pub mll: Vec<Option<f64>>,
    /// Hyperparameter steps that failed and were skipped (parameters kept), over all outputs.
    pub failed_steps: usize,
    /// Per output: inducing points used.
    pub num_inducing: Vec<usize>,
    /// Per output (one value repeated when shared): final pivoted-Cholesky relative error.
    pub relative_error: Vec<f64>,
    pub candidates: usize,
    pub hyper_s: f64,
    pub fps_s: f64,
    pub pivots_s: f64,
    pub cache_s: f64,
    pub total_s: f64,
}

/// The B conditioned corrections.
#[derive(Debug, Clone)]
pub struct MultiOutputCache {
    pub caches: Vec<VariationalCache>,
}

impl MultiOutputCache {
    pub fn outputs(&self) -> usize {
        self.caches.len()
    }

    /// `t × B` predictive means.
    pub fn predict_mean(&self, xs: MatRef<'_, f64>) -> Mat<f64> {
        let cols: Vec<Vec<f64>> = self.caches.iter().map(|c| c.predict_mean(xs)).collect();
        Mat::from_fn(xs.nrows(), self.outputs(), |i, b| cols[b][i])
    }

    /// `t × B` latent predictive variances (`None` if a cache dropped its factors).
    pub fn predict_var(&self, xs: MatRef<'_, f64>) -> Option<Mat<f64>> {
        let cols: Vec<Vec<f64>> = self.caches.iter().map(|c| c.predict_var(xs)).collect::<Option<_>>()?;
        Some(Mat::from_fn(xs.nrows(), self.outputs(), |i, b| cols[b][i]))
    }
}

/// Rows `idx` of `x`.
pub fn gather_rows(x: MatRef<'_, f64>, idx: &[usize]) -> Mat<f64> {
    Mat::from_fn(idx.len(), x.ncols(), |i, k| x[(idx[i], k)])
}

fn map_outputs<T: Send, F: Fn(usize) -> T + Sync + Send>(b: usize, parallel: bool, f: F) -> Vec<T> {
    if parallel {
        (0..b).into_par_iter().map(f).collect()
    } else {
        (0..b).map(f).collect()
    }
}

fn tag(index: usize) -> impl Fn(GpError) -> GpError {
    move |e| GpError::Output { index, source: Box::new(e) }
}

/// Refits `model` on all data (X: `n × d`, Y: `n × B` residual targets).
pub fn refit<R: Rng + ?Sized>(
    model: &mut MultiOutputGp,
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    cfg: &RefitConfig,
    rng: &mut R,
) -> Result<(MultiOutputCache, RefitReport), GpError> {
    refit_inputs(model, &[x], y, cfg, rng)
}

/// [`refit`] with each output on inputs of its own (`xs[b]`, all `n` rows, the rows of one
/// transition in the same place): deep kernel learning's per-output features. Each output's
/// inducing points are chosen in its own input space, so `cfg.inducing` must be `PerOutput`.
pub fn refit_per_output<R: Rng + ?Sized>(
    model: &mut MultiOutputGp,
    xs: &[MatRef<'_, f64>],
    y: MatRef<'_, f64>,
    cfg: &RefitConfig,
    rng: &mut R,
) -> Result<(MultiOutputCache, RefitReport), GpError> {
    if xs.len() != model.outputs() {
        return Err(GpError::Invalid(format!("{} input matrices for {} outputs", xs.len(), model.outputs())));
    }
    if cfg.inducing != InducingMode::PerOutput {
        return Err(GpError::Invalid("outputs on inputs of their own need inducing points of their own".into()));
    }
    refit_inputs(model, xs, y, cfg, rng)
}

/// `xs`: one matrix shared by every output, or one per output.
fn refit_inputs<R: Rng + ?Sized>(
    model: &mut MultiOutputGp,
    xs: &[MatRef<'_, f64>],
    y: MatRef<'_, f64>,
    cfg: &RefitConfig,
    rng: &mut R,
) -> Result<(MultiOutputCache, RefitReport), GpError> {
    let t_all = Instant::now();
    if xs.is_empty() || model.outputs() == 0 {
        return Err(GpError::Invalid(format!("refit needs inputs and outputs ({} input matrices, B = {})", xs.len(), model.outputs())));
    }
    let (n, b) = (xs[0].nrows(), model.outputs());
    // Output o's index into `xs`: one matrix shared by every output, or one each.
    let slot = |o: usize| if xs.len() == 1 { 0 } else { o };
    let input = |o: usize| xs[slot(o)];
    assert!(xs.iter().all(|x| x.nrows() == n), "every output's inputs have one row per transition");
    assert_eq!(y.nrows(), n, "one target row per input row");
    assert_eq!(y.ncols(), b, "one target column per output");
    if n == 0 || b == 0 {
        return Err(GpError::Invalid(format!("refit needs data and outputs (n = {n}, B = {b})")));
    }
    let mut report = RefitReport { mll: vec![None; b], ..Default::default() };

    // 1. Hyperparameters: Adam on the exact MLL of fresh uniform subsamples.
    let t = Instant::now();
    for _ in 0..cfg.adam_steps {
        cfg.check_cancel()?;
        let idx = sample(rng, n, cfg.subsample.min(n)).into_vec();
        let ys = gather_rows(y, &idx);
        let per: Vec<Mat<f64>> = xs.iter().map(|x| gather_rows(*x, &idx)).collect();
        let inputs: Vec<MatRef<'_, f64>> = (0..b).map(|o| per[slot(o)].as_ref()).collect();
        let results = model.adam_step_per_output(&inputs, ys.as_ref(), cfg.parallel_outputs);
        for (o, r) in results.into_iter().enumerate() {
            match r {
                Ok(m) => report.mll[o] = Some(m),
                Err(_) => report.failed_steps += 1,
            }
        }
    }
    report.hyper_s = t.elapsed().as_secs_f64();

    // 2.–3. Candidates and inducing points.
    cfg.check_cancel()?;
    let use_fps = cfg.fps_candidates > 0 && n > cfg.fps_candidates;
    let kernels: Vec<_> = model.gps.iter().map(|g| &g.kernel).collect();
    let zs: Vec<Mat<f64>> = match cfg.inducing {
        InducingMode::Shared => {
            let x = xs[0];
            let t = Instant::now();
            let cand = if use_fps {
                let d = x.ncols();
                let mut scales = vec![0.0; d];
                for k in &kernels {
                    for (s, v) in scales.iter_mut().zip(k.input_scales()) {
                        *s += v.ln() / b as f64;
                    }
                }
                let scales: Vec<f64> = scales.into_iter().map(f64::exp).collect();
                Some(gather_rows(x, &farthest_point_sampling(x, &scales, cfg.fps_candidates, rng)))
            } else {
                None
            };
            report.fps_s = t.elapsed().as_secs_f64();
            let cx = cand.as_ref().map_or(x, |c| c.as_ref());
            report.candidates = cx.nrows();
            let t = Instant::now();
            let pc = pivoted_cholesky_shared(&kernels, cx, cfg.m_max, cfg.tol)?;
            report.pivots_s = t.elapsed().as_secs_f64();
            report.relative_error = vec![pc.relative_error; b];
            let z = gather_rows(cx, &pc.pivots);
            vec![z; b]
        }
        InducingMode::PerOutput => {
            // FPS seeds drawn up front so the result does not depend on `parallel_outputs`.
            let seeds: Vec<u64> = (0..b).map(|_| rng.random()).collect();
            let t = Instant::now();
            let per: Vec<Result<(Mat<f64>, PivotedCholesky, f64, f64), GpError>> = map_outputs(b, cfg.parallel_outputs, |o| {
                cfg.check_cancel()?;
                let x = input(o);
                let t0 = Instant::now();
                let cand = if use_fps {
                    let mut r = <rand_pcg::Pcg64Mcg as rand::SeedableRng>::seed_from_u64(seeds[o]);
                    Some(gather_rows(x, &farthest_point_sampling(x, &kernels[o].input_scales(), cfg.fps_candidates, &mut r)))
                } else {
                    None
                };
                let fps_s = t0.elapsed().as_secs_f64();
                let cx = cand.as_ref().map_or(x, |c| c.as_ref());
                let t1 = Instant::now();
                let pc = pivoted_cholesky_kernel(kernels[o], cx, cfg.m_max, cfg.tol).map_err(tag(o))?;
                Ok((gather_rows(cx, &pc.pivots), pc, fps_s, t1.elapsed().as_secs_f64()))
            });
            let wall = t.elapsed().as_secs_f64();
            let mut zs = Vec::with_capacity(b);
            let (mut fps_sum, mut piv_sum) = (0.0, 0.0);
            for r in per {
                let (z, pc, f, p) = r?;
                report.relative_error.push(pc.relative_error);
                fps_sum += f;
                piv_sum += p;
                zs.push(z);
            }
            // Split the wall time of the (possibly parallel) loop in proportion.
            let tot = (fps_sum + piv_sum).max(1e-12);
            report.fps_s = wall * fps_sum / tot;
            report.pivots_s = wall * piv_sum / tot;
            report.candidates = if use_fps { cfg.fps_candidates.min(n) } else { n };
            zs
        }
    };
    report.num_inducing = zs.iter().map(|z| z.nrows()).collect();

    // 4. Variational conditioning per output on all n points.
    let t = Instant::now();
    let gps = &model.gps;
    let caches: Vec<Result<VariationalCache, GpError>> = map_outputs(b, cfg.parallel_outputs, |o| {
        cfg.check_cancel()?;
        let yb: Vec<f64> = (0..n).map(|i| y[(i, o)]).collect();
        let g = &gps[o];
        VariationalCache::build(&g.kernel, g.mean, g.noise(), zs[o].as_ref(), input(o), &yb, &cfg.cache).map_err(tag(o))
    });
    let caches = caches.into_iter().collect::<Result<Vec<_>, _>>()?;
    report.cache_s = t.elapsed().as_secs_f64();
    report.total_s = t_all.elapsed().as_secs_f64();
    Ok((MultiOutputCache { caches }, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::kernel::{Kernel, KernelKind};
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    fn data(n: usize, d: usize, b: usize, seed: u64) -> (Mat<f64>, Mat<f64>) {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let x = Mat::from_fn(n, d, |_, _| rng.random_range(-1.0..1.0));
        let y = Mat::from_fn(n, b, |i, o| (2.0 * x[(i, o % d)] + o as f64).sin() + 0.01 * (i % 7) as f64);
        (x, y)
    }

    #[test]
    fn refit_fits_and_predicts_both_modes() {
        let (x, y) = data(300, 2, 3, 41);
        for mode in [InducingMode::Shared, InducingMode::PerOutput] {
            let mut model = MultiOutputGp::new(Kernel::new(KernelKind::Rbf, 2), 3, 0.05);
            let cfg = RefitConfig { subsample: 64, adam_steps: 30, m_max: 40, fps_candidates: 150, inducing: mode, ..Default::default() };
            let mut rng = Pcg64Mcg::seed_from_u64(1);
            let (cache, rep) = refit(&mut model, x.as_ref(), y.as_ref(), &cfg, &mut rng).unwrap();
            assert_eq!(rep.failed_steps, 0);
            assert!(rep.mll.iter().all(|m| m.is_some()));
            assert_eq!(rep.candidates, 150);
            assert!(rep.num_inducing.iter().all(|&m| m > 0 && m <= 40));
            let pred = cache.predict_mean(x.as_ref());
            let mut sse = 0.0;
            let mut sst = 0.0;
            for o in 0..3 {
                let mean: f64 = (0..300).map(|i| y[(i, o)]).sum::<f64>() / 300.0;
                for i in 0..300 {
                    sse += (pred[(i, o)] - y[(i, o)]).powi(2);
                    sst += (y[(i, o)] - mean).powi(2);
                }
            }
            assert!(sse < 0.01 * sst, "{mode:?}: R² too low ({sse} / {sst})");
        }
    }

    #[test]
    fn a_raised_cancel_flag_stops_the_refit() {
        let (x, y) = data(200, 2, 2, 43);
        let mut model = MultiOutputGp::new(Kernel::new(KernelKind::Rbf, 2), 2, 0.01);
        let flag = Arc::new(AtomicBool::new(true));
        let cfg = RefitConfig { subsample: 50, adam_steps: 3, m_max: 20, cancel: Some(flag.clone()), ..Default::default() };
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        assert!(matches!(refit(&mut model, x.as_ref(), y.as_ref(), &cfg, &mut rng), Err(GpError::Cancelled)));
        flag.store(false, Ordering::Relaxed);
        assert!(refit(&mut model, x.as_ref(), y.as_ref(), &cfg, &mut rng).is_ok());
    }

    #[test]
    fn refit_with_bad_targets_is_an_error() {
        let (x, mut y) = data(50, 2, 2, 42);
        y[(7, 1)] = f64::NAN;
        let mut model = MultiOutputGp::new(Kernel::new(KernelKind::Matern32, 2), 2, 0.01);
        let cfg = RefitConfig { subsample: 50, adam_steps: 2, m_max: 10, ..Default::default() };
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        match refit(&mut model, x.as_ref(), y.as_ref(), &cfg, &mut rng) {
            Err(GpError::Output { index: 1, .. }) => {}
            other => panic!("expected an output-1 error, got {:?}", other.map(|(_, r)| r)),
        }
    }
}
