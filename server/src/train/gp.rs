//! The trainer's side of the GP correction: hyperparameter steps between world-model updates
//! and the refit (inducing points + variational caches) on the cadence, both on the residuals
//! y − f_θ(x) of the current dynamics and reward networks (report eq. 3.1.4).
//!
//! Schedule as the reference: one exact-MLL Adam step per world-model update on a uniform
//! (not prioritised) subsample of all data, with targets from the MLP as it is at that step;
//! the refit conditions on every stored transition with the MLP weights it is published with.
//! With deep kernel learning the same step also trains the feature extractor, and the refit
//! conditions each output on its own features, published with the extractor it used.

use std::time::Instant;

use faer::Mat;
use rand::seq::index::sample;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use serde::{Deserialize, Serialize};

use super::replay::ReplayBuffer;
use crate::config::GpConfig;
use crate::gp::{
    psd_safe_cholesky, refit, refit_per_output, CacheOptions, DeepKernel, GpError, HyperSpace, InducingMode, Kernel, KernelKind, MultiOutputGp, RefitConfig,
    RefitReport,
};
use crate::world::correction::Correction;
use crate::world::infer::MlpScratch;
use crate::world::{Snapshot, WorldModel};

/// What the session reports about its correction.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GpStatus {
    pub kernel: String,
    pub active: bool,
    pub refits_done: u64,
    pub refits_failed: u64,
    pub num_inducing: Vec<u32>,
    pub last_refit_s: f64,
    /// Mean per-point MLL over the outputs of the latest hyperparameter step (NaN before the
    /// first; not saved, as JSON has no NaN: a restore takes it from the fitter).
    #[serde(skip)]
    pub last_mll: f64,
    pub refit_transitions: u64,
    pub last_error: String,
    pub hyper_steps_failed: u64,
    /// Per output, the hyperparameters of the latest refit's GPs: the noise variance σ_n², the
    /// output scale σ² and the ARD lengthscales (empty for the spectral mixture).
    #[serde(default)]
    pub noise: Vec<f64>,
    #[serde(default)]
    pub outputscale: Vec<f64>,
    #[serde(default)]
    pub lengthscales: Vec<Vec<f64>>,
}

/// The fitter's trainable state, as a checkpoint keeps it: per output the GP's parameters
/// (kernel, then mean, then log-noise) and its Adam moments, and the fitter's random stream.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FitterState {
    pub params: Vec<Vec<f64>>,
    pub adam_m: Vec<Vec<f64>>,
    pub adam_v: Vec<Vec<f64>>,
    pub adam_t: Vec<u64>,
    pub rng: Pcg64,
    pub failed_steps: u64,
    pub last_mll: Option<f64>,
    /// The deep kernel's extractor and its Adam moments (`None` without deep kernel learning).
    #[serde(default)]
    pub extractor: Option<ExtractorState>,
}

/// A deep kernel's extractor parameters ([`crate::gp::FeatureExtractor::params`]) and Adam state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExtractorState {
    pub params: Vec<f64>,
    pub adam_m: Vec<f64>,
    pub adam_v: Vec<f64>,
    pub adam_t: u64,
}

/// What a checkpoint of a session with a live correction keeps, so that a restore rebuilds
/// the very correction that was served: the fitter as it was when the refit began (the
/// refit is a function of it, of the snapshot's weights and of the rows it read), how many
/// transitions had been stored then, and the refit count and status at publication.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GpCheckpoint {
    pub fitter_before_refit: FitterState,
    pub refit_stored: u64,
    pub refits_done: u64,
    pub status: GpStatus,
}

pub struct GpFitter {
    model: MultiOutputGp,
    /// The shared feature extractor with deep kernel learning: the GPs' inputs are its slices.
    dkl: Option<DeepKernel>,
    refit_cfg: RefitConfig,
    subsample: usize,
    steps_per_update: usize,
    rng: Pcg64,
    obs_dim: usize,
    lengthscales_from_data: bool,
    /// Mean MLL of the latest step whose outputs all succeeded.
    pub last_mll: Option<f64>,
    /// Per-output hyperparameter steps that failed, reported in [`GpStatus::hyper_steps_failed`].
    pub failed_steps: u64,
}

fn to_f64(m: &Mat<f32>) -> Mat<f64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, k| m[(i, k)] as f64)
}

impl GpFitter {
    pub fn new(kind: KernelKind, obs_dim: usize, act_dim: usize, cfg: &GpConfig, seed: u64) -> Self {
        let outputs = obs_dim + 1;
        let refit_cfg = RefitConfig {
            subsample: cfg.mll_subsample as usize,
            adam_steps: 0,
            m_max: cfg.num_inducing_points as usize,
            tol: cfg.error_tolerance,
            fps_candidates: cfg.fps_candidates as usize,
            inducing: if cfg.per_output_inducing { InducingMode::PerOutput } else { InducingMode::Shared },
            // The planner needs the mean only; the variance factors are 8m² bytes per output.
            cache: CacheOptions { keep_variance: false, ..CacheOptions::default() },
            parallel_outputs: true,
            cancel: None,
        };
        let in_dim = obs_dim + act_dim;
        let latent = cfg.dkl_latent_dim as usize;
        let dkl = (latent > 0).then(|| {
            let mut init = Pcg64::seed_from_u64(seed ^ 0x0064_6b6c_696e_6974);
            DeepKernel::new(in_dim, cfg.dkl_hidden_dim as usize, latent, outputs, cfg.learning_rate, cfg.dkl_weight_decay, &mut init)
        });
        let kernel_dim = if latent > 0 { latent } else { in_dim };
        let mut model = MultiOutputGp::new(Kernel::new(kind, kernel_dim), outputs, cfg.learning_rate);
        model.space = if cfg.softplus_hyperparameters { HyperSpace::Softplus } else { HyperSpace::Log };
        Self {
            model,
            dkl,
            refit_cfg,
            subsample: cfg.mll_subsample as usize,
            steps_per_update: cfg.hyper_steps_per_update as usize,
            rng: Pcg64::seed_from_u64(seed ^ 0x6770_6669_7474),
            obs_dim,
            lengthscales_from_data: cfg.lengthscales_from_data,
            last_mll: None,
            failed_steps: 0,
        }
    }

    pub fn state(&self) -> FitterState {
        let (mut adam_m, mut adam_v, mut adam_t) = (Vec::new(), Vec::new(), Vec::new());
        for adam in &self.model.adams {
            let (m, v, t) = adam.moments();
            adam_m.push(m.to_vec());
            adam_v.push(v.to_vec());
            adam_t.push(t);
        }
        FitterState {
            params: self.model.gps.iter().map(|g| g.params()).collect(),
            adam_m,
            adam_v,
            adam_t,
            rng: self.rng.clone(),
            failed_steps: self.failed_steps,
            last_mll: self.last_mll,
            extractor: self.dkl.as_ref().map(|d| {
                let (m, v, t) = d.adam.moments();
                ExtractorState { params: d.extractor.params(), adam_m: m.to_vec(), adam_v: v.to_vec(), adam_t: t }
            }),
        }
    }

    /// Continues from `state` (of a fitter of the same kernel and shapes; anything else is an
    /// error and changes nothing).
    pub fn restore(&mut self, state: &FitterState) -> Result<(), String> {
        let outputs = self.model.outputs();
        if [state.params.len(), state.adam_m.len(), state.adam_v.len(), state.adam_t.len()] != [outputs; 4] {
            return Err(format!("saved GP state has {} outputs, this session {outputs}", state.params.len()));
        }
        let mut model = self.model.clone();
        for (b, (gp, adam)) in model.gps.iter_mut().zip(model.adams.iter_mut()).enumerate() {
            if state.params[b].len() != gp.num_params() {
                return Err(format!("saved GP output {b} has {} parameters, this kernel {}", state.params[b].len(), gp.num_params()));
            }
            if !state.params[b].iter().all(|p| p.is_finite()) {
                return Err(format!("saved GP output {b} has non-finite parameters"));
            }
            gp.set_params(&state.params[b]);
            adam.set_moments(&state.adam_m[b], &state.adam_v[b], state.adam_t[b]).map_err(|e| format!("saved GP output {b}: {e}"))?;
        }
        let dkl = match (&self.dkl, &state.extractor) {
            (None, None) => None,
            (Some(d), Some(e)) => {
                let mut d = d.clone();
                if e.params.len() != d.extractor.num_params() {
                    return Err(format!("saved GP feature extractor has {} parameters, this session's {}", e.params.len(), d.extractor.num_params()));
                }
                if !e.params.iter().all(|p| p.is_finite()) {
                    return Err("saved GP feature extractor has non-finite parameters".into());
                }
                d.extractor.set_params(&e.params);
                d.adam.set_moments(&e.adam_m, &e.adam_v, e.adam_t).map_err(|err| format!("saved GP feature extractor: {err}"))?;
                Some(d)
            }
            (Some(_), None) => return Err("saved GP state has no feature extractor, and this session learns one (gp.dkl_latent_dim > 0)".into()),
            (None, Some(_)) => return Err("saved GP state has a feature extractor, and this session has none (gp.dkl_latent_dim = 0)".into()),
        };
        self.model = model;
        self.dkl = dkl;
        self.rng = state.rng.clone();
        self.failed_steps = state.failed_steps;
        self.last_mll = state.last_mll;
        Ok(())
    }

    /// Residual targets `y − [f(x), R(x)]` in f64, with the predictions given.
    fn residuals(&self, y: &Mat<f32>, next: &Mat<f32>, reward: &Mat<f32>) -> Mat<f64> {
        let ds = self.obs_dim;
        Mat::from_fn(y.nrows(), ds + 1, |i, b| if b < ds { (y[(i, b)] - next[(i, b)]) as f64 } else { (y[(i, b)] - reward[(i, 0)]) as f64 })
    }

    /// The hyperparameter steps owed after one world-model update. A failed output step keeps
    /// that output's parameters (counted in `failed_steps`), as the reference skips it.
    pub fn hyper_steps(&mut self, replay: &parking_lot::Mutex<ReplayBuffer>, model: &WorldModel) {
        for _ in 0..self.steps_per_update {
            let (x32, y32) = {
                let replay = replay.lock();
                let held = replay.len();
                if held < 2 {
                    return;
                }
                let idx = sample(&mut self.rng, held, self.subsample.min(held)).into_vec();
                replay.gp_rows(&idx)
            };
            let (next, reward) = model.predict(&x32);
            let y = self.residuals(&y32, &next, &reward);
            let x = to_f64(&x32);
            if self.lengthscales_from_data && self.model.adams[0].moments().2 == 0 {
                match &self.dkl {
                    Some(d) => {
                        let f = d.features(x.as_ref());
                        self.set_lengthscales_from(&d.slices(&f));
                    }
                    None => self.set_lengthscales_from(&[x.as_ref()]),
                }
            }
            let results = match &mut self.dkl {
                Some(d) => d.adam_step(&mut self.model, x.as_ref(), y.as_ref(), true),
                None => self.model.adam_step(x.as_ref(), y.as_ref(), true),
            };
            let ok: Vec<f64> = results.iter().filter_map(|r| r.as_ref().ok().copied()).collect();
            self.failed_steps += (results.len() - ok.len()) as u64;
            if ok.len() == results.len() {
                self.last_mll = Some(ok.iter().sum::<f64>() / ok.len() as f64);
            }
        }
    }

    /// Per output: σ_n², σ² and the ARD lengthscales (empty for the spectral mixture).
    pub fn hyperparameters(&self) -> (Vec<f64>, Vec<f64>, Vec<Vec<f64>>) {
        let gps = &self.model.gps;
        (
            gps.iter().map(|g| g.noise()).collect(),
            gps.iter().map(|g| g.kernel.outputscale()).collect(),
            gps.iter().map(|g| g.kernel.lengthscales().unwrap_or_default()).collect(),
        )
    }

    /// Before the first step: every output's ARD lengthscales to the standard deviations of
    /// its inputs (`inputs[b]`, or `inputs[0]` for all; a constant input keeps the default).
    fn set_lengthscales_from(&mut self, inputs: &[faer::MatRef<'_, f64>]) {
        let log_std = |x: faer::MatRef<'_, f64>| -> Vec<Option<f64>> {
            let n = x.nrows() as f64;
            (0..x.ncols())
                .map(|k| {
                    let col: Vec<f64> = (0..x.nrows()).map(|i| x[(i, k)]).collect();
                    let mean = col.iter().sum::<f64>() / n;
                    let sd = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
                    (sd.is_finite() && sd > 1e-6).then(|| sd.ln())
                })
                .collect()
        };
        let per: Vec<Vec<Option<f64>>> = inputs.iter().map(|x| log_std(*x)).collect();
        for (b, gp) in self.model.gps.iter_mut().enumerate() {
            let log_std = &per[if per.len() == 1 { 0 } else { b }];
            if gp.kernel.lengthscales().is_none() {
                continue;
            }
            let mut p = gp.kernel.params().to_vec();
            for (k, l) in log_std.iter().enumerate() {
                if let Some(l) = l {
                    p[1 + k] = *l;
                }
            }
            gp.kernel.set_params(&p);
        }
    }

    /// Makes every refit stop at its next stage once `flag` is raised.
    pub fn cancel_on(&mut self, flag: std::sync::Arc<std::sync::atomic::AtomicBool>) {
        self.refit_cfg.cancel = Some(flag);
    }

    /// Refits on every held transition against `snapshot`'s dynamics and reward and returns
    /// the correction for exactly that snapshot. Nothing non-finite comes back.
    /// `inject_failing_cholesky` (fault injection) makes the factorisation of an indefinite
    /// matrix stand in for K_ZZ's, so the refit fails with the error a real one would.
    pub fn refit(
        &mut self,
        replay: &parking_lot::Mutex<ReplayBuffer>,
        snapshot: &Snapshot,
        inject_failing_cholesky: bool,
    ) -> Result<(Correction, RefitReport, u64), GpError> {
        self.refit_as_of(replay, None, snapshot, inject_failing_cholesky)
    }

    /// [`Self::refit`] on the rows the replay held when it had stored `as_of` transitions
    /// (all held rows for `None`): what a restore uses to rebuild a saved refit.
    pub fn refit_as_of(
        &mut self,
        replay: &parking_lot::Mutex<ReplayBuffer>,
        as_of: Option<u64>,
        snapshot: &Snapshot,
        inject_failing_cholesky: bool,
    ) -> Result<(Correction, RefitReport, u64), GpError> {
        let started = Instant::now();
        if inject_failing_cholesky {
            let indefinite = Mat::<f64>::from_fn(4, 4, |i, j| if i == j { -1.0 } else { 0.0 });
            psd_safe_cholesky(indefinite.as_ref(), &self.refit_cfg.cache.jitter, faer::Par::Seq, "K(Z,Z)")?;
        }
        let ((x32, y32), stored) = {
            let replay = replay.lock();
            let stored = as_of.unwrap_or_else(|| replay.stored());
            let slots = replay
                .slots_as_of(stored)
                .ok_or_else(|| GpError::Invalid(format!("the rows held at {stored} stored transitions have since been overwritten")))?;
            (replay.gp_rows(&slots), stored)
        };
        if x32.nrows() == 0 {
            return Err(GpError::Invalid("no transitions to condition on".into()));
        }
        let mut scratch = MlpScratch::default();
        let next = snapshot.dynamics.forward(x32.as_ref(), &mut scratch);
        let reward = snapshot.reward.forward(x32.as_ref(), &mut scratch);
        let y = self.residuals(&y32, &next, &reward);
        let x = to_f64(&x32);
        let (cache, mut report) = match &self.dkl {
            Some(d) => {
                let f = d.features(x.as_ref());
                refit_per_output(&mut self.model, &d.slices(&f), y.as_ref(), &self.refit_cfg, &mut self.rng)?
            }
            None => refit(&mut self.model, x.as_ref(), y.as_ref(), &self.refit_cfg, &mut self.rng)?,
        };
        let mut correction = Correction::from_cache(&cache).ok_or_else(|| GpError::Invalid("the refit produced no outputs".into()))?;
        if let Some(d) = &self.dkl {
            correction = correction.with_features(&d.extractor);
        }
        if !correction.is_finite() {
            return Err(GpError::NonFinite("planner copy of the cache"));
        }
        report.total_s = started.elapsed().as_secs_f64();
        Ok((correction, report, stored))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::GpConfig;

    /// Inputs of scales 0.1 and 10: the lengthscales start there, for every output; a
    /// constant input keeps GPyTorch's default.
    #[test]
    fn lengthscales_from_data_start_at_each_inputs_spread() {
        let cfg = GpConfig { kernel: "matern32".into(), lengthscales_from_data: true, ..GpConfig::default() };
        let mut f = GpFitter::new(KernelKind::Matern32, 2, 1, &cfg, 1);
        let x = faer::Mat::from_fn(400, 3, |i, k| match k {
            0 => 0.1 * if i % 2 == 0 { 1.0 } else { -1.0 },
            1 => 10.0 * if i % 4 < 2 { 1.0 } else { -1.0 },
            _ => 3.0,
        });
        f.set_lengthscales_from(&[x.as_ref()]);
        for gp in &f.model.gps {
            let l = gp.kernel.lengthscales().unwrap();
            assert!((l[0] - 0.1).abs() < 1e-12 && (l[1] - 10.0).abs() < 1e-9 && (l[2] - std::f64::consts::LN_2).abs() < 1e-12, "{l:?}");
        }
    }
}
