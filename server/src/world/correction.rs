//! The GP correction as the planner evaluates it (report eq. 3.2.3): for every output b (the
//! next-state dimensions, then the reward) the mean μ_b + k_b(x, Z_b) a_b of a conditioned
//! [`MultiOutputCache`], added to the MLP's prediction in every rollout step.
//!
//! The caches are built in f64 (`crate::gp`); this is their f32 copy laid out for the fused
//! kernel sums of [`crate::simd::kernel_sum`]: inducing points pre-divided by each output's
//! lengthscales and centred ([`crate::simd::CentredPoints`]), and the output scale folded into
//! the weights. The spectral mixture has no fused path and is evaluated through the f64 caches
//! (the reference dropped it for its cost).
//!
//! With deep kernel learning the kernels take features rather than the state-action row: one
//! forward pass of the extractor for the whole population (the planner's faer products and
//! vectorised ELU), then each output's kernel sums over its own L-dimensional slice.

use faer::{Mat, MatRef};

use super::infer::{DenseLayer, InferenceMlp, MlpScratch, Post};
use super::NamedTensor;
use crate::gp::{FeatureExtractor, KernelKind, MultiOutputCache};
use crate::simd::{self, CentredPoints, Profile};

#[derive(Debug, Clone)]
struct StationaryOutput {
    mean: f32,
    inv_lengthscales: Vec<f32>,
    /// `m × d` row-major, divided by the lengthscales.
    z_scaled: Vec<f32>,
    /// σ² a.
    weights: Vec<f32>,
    /// `z_scaled` centred, as the kernel sums take it.
    points: CentredPoints,
}

impl StationaryOutput {
    fn new(mean: f32, inv_lengthscales: Vec<f32>, z_scaled: Vec<f32>, weights: Vec<f32>) -> Self {
        let points = CentredPoints::new(&z_scaled, inv_lengthscales.len());
        Self { mean, inv_lengthscales, z_scaled, weights, points }
    }
}

#[derive(Debug, Clone)]
enum Evaluator {
    Stationary { profile: Profile, outputs: Vec<StationaryOutput> },
    Exact(MultiOutputCache),
}

/// An immutable correction, published inside a [`super::Snapshot`] with the MLP weights whose
/// residuals it was fitted to.
#[derive(Debug, Clone)]
pub struct Correction {
    kind: KernelKind,
    /// Inputs of each output's kernel: the state-action row's, or the feature slice's L.
    kernel_dim: usize,
    num_inducing: Vec<usize>,
    eval: Evaluator,
    /// The deep kernel's extractor (state-action row → B·L features); `None`: raw inputs.
    features: Option<InferenceMlp>,
}

/// Reusable buffers for [`Correction::apply`].
pub struct CorrectionScratch {
    /// The rows of one output's kernel, scaled and centred as its inducing points, and their
    /// squared norms.
    x_scaled: Vec<f32>,
    x_sq: Vec<f32>,
    sum: Vec<f32>,
    /// The kernel sums' zero-padded last block of rows.
    padded: Vec<f32>,
    mlp: MlpScratch,
    features: Mat<f32>,
}

impl Default for CorrectionScratch {
    fn default() -> Self {
        Self { x_scaled: Vec::new(), x_sq: Vec::new(), sum: Vec::new(), padded: Vec::new(), mlp: MlpScratch::default(), features: Mat::zeros(0, 0) }
    }
}

const FEATURE_TENSORS: [&str; 4] = ["gp.features.w1", "gp.features.b1", "gp.features.w2", "gp.features.b2"];

impl Correction {
    /// The planner's copy of `cache`. `None` if it has no outputs.
    pub fn from_cache(cache: &MultiOutputCache) -> Option<Self> {
        let first = cache.caches.first()?;
        let kind = first.kernel().kind();
        let in_dim = first.kernel().dim();
        let profile = match kind {
            KernelKind::Rbf => Some(Profile::Rbf),
            KernelKind::Matern12 => Some(Profile::Matern12),
            KernelKind::Matern32 => Some(Profile::Matern32),
            KernelKind::Matern52 => Some(Profile::Matern52),
            KernelKind::SpectralMixture { .. } => None,
        };
        let num_inducing = cache.caches.iter().map(|c| c.num_inducing()).collect();
        let eval = match profile {
            Some(profile) => Evaluator::Stationary {
                profile,
                outputs: cache
                    .caches
                    .iter()
                    .map(|c| {
                        let ls = c.kernel().lengthscales().expect("stationary kernels have lengthscales");
                        let z = c.inducing_points();
                        let ls = &ls;
                        let z_scaled = (0..z.nrows()).flat_map(|j| (0..in_dim).map(move |k| (z[(j, k)] / ls[k]) as f32)).collect();
                        let s2 = c.kernel().outputscale();
                        StationaryOutput::new(
                            c.mean_constant() as f32,
                            ls.iter().map(|l| (1.0 / l) as f32).collect(),
                            z_scaled,
                            c.a().iter().map(|a| (s2 * a) as f32).collect(),
                        )
                    })
                    .collect(),
            },
            None => Evaluator::Exact(cache.clone()),
        };
        Some(Self { kind, kernel_dim: in_dim, num_inducing, eval, features: None })
    }

    /// This correction on the features of `extractor` (whose output slices the caches were
    /// conditioned on), in the planner's f32.
    pub fn with_features(mut self, extractor: &FeatureExtractor) -> Self {
        assert_eq!(extractor.out_dim(), self.outputs() * self.kernel_dim, "one feature slice per output");
        let to32 = |m: &Mat<f64>| Mat::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)] as f32);
        let bias = |b: &[f64]| b.iter().map(|v| *v as f32).collect();
        self.features = Some(InferenceMlp {
            layers: vec![
                DenseLayer { weight_t: to32(&extractor.w1), bias: bias(&extractor.b1), post: Post::Elu },
                DenseLayer { weight_t: to32(&extractor.w2), bias: bias(&extractor.b2), post: Post::Identity },
            ],
        });
        self
    }

    /// Inputs of the rows it corrects: the state-action row's width.
    pub fn in_dim(&self) -> usize {
        self.features.as_ref().map_or(self.kernel_dim, |f| f.in_dim())
    }

    /// Feature dimensions per output with deep kernel learning (`None`: raw inputs).
    pub fn latent_dim(&self) -> Option<usize> {
        self.features.as_ref().map(|_| self.kernel_dim)
    }

    pub fn kernel(&self) -> KernelKind {
        self.kind
    }

    /// The planner's copy as named tensors (`gp.<b>.mean`, `.inv_lengthscales`,
    /// `.z_scaled` m × d, `.weights`; with deep kernel learning also the extractor's
    /// `gp.features.w1` in × H, `.b1`, `.w2` H × B·L, `.b2`), what a model file carries; `None`
    /// for the spectral mixture, whose correction is evaluated through its f64 caches.
    pub fn to_tensors(&self) -> Option<Vec<NamedTensor>> {
        let Evaluator::Stationary { outputs, .. } = &self.eval else { return None };
        let d = self.kernel_dim;
        let t = |name: String, shape: Vec<usize>, data: Vec<f32>| NamedTensor { name, shape, data };
        let mut tensors: Vec<NamedTensor> = outputs
            .iter()
            .enumerate()
            .flat_map(|(b, o)| {
                [
                    t(format!("gp.{b}.mean"), vec![1], vec![o.mean]),
                    t(format!("gp.{b}.inv_lengthscales"), vec![d], o.inv_lengthscales.clone()),
                    t(format!("gp.{b}.z_scaled"), vec![o.weights.len(), d], o.z_scaled.clone()),
                    t(format!("gp.{b}.weights"), vec![o.weights.len()], o.weights.clone()),
                ]
            })
            .collect();
        if let Some(f) = &self.features {
            for (l, layer) in f.layers.iter().enumerate() {
                let w = &layer.weight_t;
                let data = (0..w.ncols()).flat_map(|j| w.col_as_slice(j).iter().copied()).collect();
                tensors.push(t(FEATURE_TENSORS[2 * l].into(), vec![w.nrows(), w.ncols()], data));
                tensors.push(t(FEATURE_TENSORS[2 * l + 1].into(), vec![layer.bias.len()], layer.bias.clone()));
            }
        }
        Some(tensors)
    }

    /// The correction [`Self::to_tensors`] wrote, for `outputs` outputs over `in_dim` inputs,
    /// shaped as `gp` admits it: at most `num_inducing_points` per output, and with deep
    /// kernel learning an extractor of `dkl_hidden_dim` units to `dkl_latent_dim` features
    /// per output. The error names the tensor that is missing or has the wrong shape.
    pub fn from_tensors(
        kind: KernelKind,
        in_dim: usize,
        outputs: usize,
        gp: &crate::config::GpConfig,
        by_name: &std::collections::HashMap<String, NamedTensor>,
    ) -> Result<Self, String> {
        let (latent, hidden, m_max) = (gp.dkl_latent_dim as usize, gp.dkl_hidden_dim as usize, gp.num_inducing_points as usize);
        let profile = match kind {
            KernelKind::Rbf => Profile::Rbf,
            KernelKind::Matern12 => Profile::Matern12,
            KernelKind::Matern32 => Profile::Matern32,
            KernelKind::Matern52 => Profile::Matern52,
            KernelKind::SpectralMixture { .. } => return Err("a spectral-mixture correction cannot be carried in a model file".into()),
        };
        let get = |name: String, want: &dyn Fn(&[usize]) -> bool| -> Result<Vec<f32>, String> {
            let t = by_name.get(&name).ok_or_else(|| format!("tensor {name} is missing"))?;
            if !want(&t.shape) || t.data.len() != t.shape.iter().product::<usize>() {
                return Err(format!("tensor {name} has shape {:?}", t.shape));
            }
            Ok(t.data.clone())
        };
        let features = if latent > 0 {
            let w1 = get(FEATURE_TENSORS[0].into(), &|s| s == [in_dim, hidden])?;
            let b1 = get(FEATURE_TENSORS[1].into(), &|s| s == [hidden])?;
            let w2 = get(FEATURE_TENSORS[2].into(), &|s| s == [hidden, outputs * latent])?;
            let b2 = get(FEATURE_TENSORS[3].into(), &|s| s == [outputs * latent])?;
            let layer = |w: &[f32], rows, cols, bias, post| DenseLayer { weight_t: MatRef::from_column_major_slice(w, rows, cols).to_owned(), bias, post };
            Some(InferenceMlp { layers: vec![layer(&w1, in_dim, hidden, b1, Post::Elu), layer(&w2, hidden, outputs * latent, b2, Post::Identity)] })
        } else {
            if let Some(name) = FEATURE_TENSORS.iter().find(|n| by_name.contains_key(**n)) {
                return Err(format!("tensor {name} belongs to a deep-kernel correction, and this session has none"));
            }
            None
        };
        let kernel_dim = if latent > 0 { latent } else { in_dim };
        let mut outs = Vec::with_capacity(outputs);
        for b in 0..outputs {
            let weights = get(format!("gp.{b}.weights"), &|s| s.len() == 1 && (1..=m_max).contains(&s[0]))?;
            let m = weights.len();
            outs.push(StationaryOutput::new(
                get(format!("gp.{b}.mean"), &|s| s == [1])?[0],
                get(format!("gp.{b}.inv_lengthscales"), &|s| s == [kernel_dim])?,
                get(format!("gp.{b}.z_scaled"), &|s| s == [m, kernel_dim])?,
                weights,
            ));
        }
        let num_inducing = outs.iter().map(|o| o.weights.len()).collect();
        let c = Self { kind, kernel_dim, num_inducing, eval: Evaluator::Stationary { profile, outputs: outs }, features };
        if !c.is_finite() {
            return Err("the correction has non-finite or non-positive values".into());
        }
        Ok(c)
    }

    pub fn outputs(&self) -> usize {
        self.num_inducing.len()
    }

    /// Inducing points per output.
    pub fn num_inducing(&self) -> &[usize] {
        &self.num_inducing
    }

    /// Floating-point operations per row of [`Self::apply`] counted as products: the
    /// extractor's layers, then per output the cross term of the distances, (1 × d)·(d × m),
    /// and the weighted sum, (1 × m)·(m × 1). The profiles (an exponential, and for Matérn a
    /// square root, per pair) are not products and are not counted.
    pub fn flops_per_row(&self) -> usize {
        let features = self.features.as_ref().map_or(0, InferenceMlp::flops_per_row);
        features + self.num_inducing.iter().map(|m| 2 * (self.kernel_dim + 1) * m).sum::<usize>()
    }

    /// Performs only those products for `rows` rows on this thread, as one planner block
    /// calls [`Self::apply`]: per output the (rows × d)·(d × m) cross term and the
    /// (rows × m)·(m × 1) weighted sum. The floor of a corrected rollout step beside the
    /// MLPs'; the fused kernel sums compute the same distances without writing the rows × m
    /// matrix.
    pub fn matmul_floor(&self, rows: usize) {
        use faer::linalg::matmul::matmul;
        use faer::{Accum, Par};
        if let Some(f) = &self.features {
            f.matmul_floor(rows);
        }
        let x = Mat::<f32>::zeros(rows, self.kernel_dim);
        for &m in &self.num_inducing {
            let z = Mat::<f32>::zeros(self.kernel_dim, m);
            let w = Mat::<f32>::zeros(m, 1);
            let mut cross = Mat::<f32>::zeros(rows, m);
            let mut sum = Mat::<f32>::zeros(rows, 1);
            matmul(cross.as_mut(), Accum::Replace, x.as_ref(), z.as_ref(), 1.0f32, Par::Seq);
            matmul(sum.as_mut(), Accum::Replace, cross.as_ref(), w.as_ref(), 1.0f32, Par::Seq);
            std::hint::black_box(&sum);
        }
    }

    /// Whether every value the planner would read is finite (a correction that is not is
    /// never published).
    pub fn is_finite(&self) -> bool {
        self.features.as_ref().is_none_or(|f| f.is_finite())
            && match &self.eval {
                Evaluator::Stationary { outputs, .. } => outputs.iter().all(|o| {
                    o.mean.is_finite()
                        && o.inv_lengthscales.iter().all(|v| v.is_finite() && *v > 0.0)
                        && o.z_scaled.iter().chain(&o.weights).all(|v| v.is_finite())
                }),
                Evaluator::Exact(c) => c.caches.iter().all(|c| c.a().iter().all(|v| v.is_finite()) && c.mean_constant().is_finite()),
            }
    }

    /// The correction of output `b` at the rows of `x` (`n × kernel_dim`), added into `out`.
    fn add_output(&self, b: usize, x: MatRef<'_, f32>, out: &mut [f32], scratch: &mut CorrectionScratch) {
        let n = x.nrows();
        match &self.eval {
            Evaluator::Stationary { profile, outputs } => {
                let o = &outputs[b];
                let d = self.kernel_dim;
                scratch.x_scaled.resize(n * d, 0.0);
                scratch.x_sq.clear();
                scratch.x_sq.resize(n, 0.0);
                for k in 0..d {
                    let (s, c) = (o.inv_lengthscales[k], o.points.centre[k]);
                    // Plain products, not `mul_add`: outside the `multiversion!` loops the
                    // baseline target has no FMA, and `mul_add` there is a libm call per element.
                    for ((dst, src), sq) in scratch.x_scaled[k * n..(k + 1) * n].iter_mut().zip(x.col(k).iter()).zip(&mut scratch.x_sq) {
                        *dst = src * s - c;
                        *sq += *dst * *dst;
                    }
                }
                scratch.sum.clear();
                scratch.sum.resize(n, o.mean);
                simd::kernel_sum(*profile, &scratch.x_scaled, &scratch.x_sq, n, &o.points.with_weights(&o.weights), &mut scratch.sum, &mut scratch.padded);
                for (v, c) in out.iter_mut().zip(&scratch.sum) {
                    *v += c;
                }
            }
            Evaluator::Exact(cache) => {
                let x64 = Mat::from_fn(n, self.kernel_dim, |i, k| x[(i, k)] as f64);
                for (v, c) in out.iter_mut().zip(cache.caches[b].predict_mean(x64.as_ref())) {
                    *v += c as f32;
                }
            }
        }
    }

    /// Adds the corrections to the MLP's predictions for the state-action rows `x`: output b
    /// < obs_dim to column b of `next_state`, the last output to `reward`'s only column.
    pub fn apply(&self, x: MatRef<'_, f32>, next_state: &mut Mat<f32>, reward: &mut Mat<f32>, scratch: &mut CorrectionScratch) {
        self.add_outputs(x, next_state, Some(reward), scratch);
    }

    /// Adds the state outputs' corrections only, where no reward is predicted (the policy
    /// prior's rollout).
    pub fn apply_to_state(&self, x: MatRef<'_, f32>, next_state: &mut Mat<f32>, scratch: &mut CorrectionScratch) {
        self.add_outputs(x, next_state, None, scratch);
    }

    fn add_outputs(&self, x: MatRef<'_, f32>, next_state: &mut Mat<f32>, reward: Option<&mut Mat<f32>>, scratch: &mut CorrectionScratch) {
        let ds = next_state.ncols();
        debug_assert_eq!(x.ncols(), self.in_dim());
        debug_assert_eq!(self.outputs(), ds + 1);
        let Some(net) = &self.features else {
            for b in 0..ds {
                self.add_output(b, x, next_state.col_as_slice_mut(b), scratch);
            }
            if let Some(reward) = reward {
                self.add_output(ds, x, reward.col_as_slice_mut(0), scratch);
            }
            return;
        };
        let mut features = std::mem::replace(&mut scratch.features, Mat::zeros(0, 0));
        net.forward_into(x, &mut scratch.mlp, &mut features);
        let l = self.kernel_dim;
        for b in 0..ds {
            self.add_output(b, features.as_ref().subcols(b * l, l), next_state.col_as_slice_mut(b), scratch);
        }
        if let Some(reward) = reward {
            self.add_output(ds, features.as_ref().subcols(ds * l, l), reward.col_as_slice_mut(0), scratch);
        }
        scratch.features = features;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::{feature_slice, refit, refit_per_output, DeepKernel, InducingMode, Kernel, MultiOutputGp, RefitConfig};
    use rand::{Rng, SeedableRng};

    /// The f32 planner path against the f64 cache it was copied from, on a refit of smooth
    /// residual-like data, for every kernel, at 3 inputs and at 17 off the origin (where the
    /// kernel sums' expanded distances need their centring).
    #[test]
    fn planner_correction_matches_the_f64_cache() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for (d, offset) in [(3, 0.0), (17, 5.0)] {
            let b = 3;
            let n = 400;
            let x = Mat::from_fn(n, d, |_, _| offset + rng.random_range(-2.0..2.0));
            let y = Mat::from_fn(n, b, |i, o| ((x[(i, 0)] - offset) * (o as f64 + 1.0)).sin() * 0.3 + 0.1 * x[(i, 2)]);
            let xq = Mat::from_fn(97, d, |_, _| offset + rng.random_range(-2.5f64..2.5));
            let xq32 = Mat::from_fn(97, d, |i, k| xq[(i, k)] as f32);
            for kind in [KernelKind::Rbf, KernelKind::Matern12, KernelKind::Matern32, KernelKind::Matern52, KernelKind::SpectralMixture { q: 2 }] {
                let mut model = MultiOutputGp::new(Kernel::new(kind, d), b, 0.05);
                let cfg = RefitConfig { adam_steps: 20, m_max: 64, ..Default::default() };
                let (cache, _) = refit(&mut model, x.as_ref(), y.as_ref(), &cfg, &mut rng).unwrap();
                let want = cache.predict_mean(xq.as_ref());
                let corr = Correction::from_cache(&cache).unwrap();
                assert!(corr.is_finite());
                assert_eq!(corr.num_inducing(), &[64, 64, 64]);
                // Per row and output: the cross term (d multiply-adds per inducing point) and the sum.
                assert_eq!(corr.flops_per_row(), b * 2 * (d + 1) * 64);
                let mut next = Mat::<f32>::zeros(97, b - 1);
                let mut rew = Mat::<f32>::from_fn(97, 1, |_, _| 1.0);
                corr.apply(xq32.as_ref(), &mut next, &mut rew, &mut CorrectionScratch::default());
                let scale: f64 = (0..b).flat_map(|o| (0..97).map(move |i| (o, i))).map(|(o, i)| want[(i, o)].abs()).fold(0.0, f64::max);
                for i in 0..97 {
                    for o in 0..b - 1 {
                        assert!(
                            (next[(i, o)] as f64 - want[(i, o)]).abs() < 1e-4 * (1.0 + scale),
                            "{kind:?} d {d} ({i},{o}): {} vs {}",
                            next[(i, o)],
                            want[(i, o)]
                        );
                    }
                    assert!((rew[(i, 0)] as f64 - 1.0 - want[(i, b - 1)]).abs() < 1e-4 * (1.0 + scale), "{kind:?} reward row {i}");
                }
            }
        }
    }

    /// With deep kernel learning: the f32 extractor and kernel sums against the f64 caches
    /// conditioned on the f64 features, for every kernel; and the model-file tensors carry it.
    #[test]
    fn planner_correction_on_features_matches_the_f64_cache() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(4);
        let (n, d, b, latent) = (300, 3, 3, 2);
        let x = Mat::from_fn(n, d, |_, _| rng.random_range(-2.0..2.0));
        let y = Mat::from_fn(n, b, |i, o| (x[(i, 0)] * (o as f64 + 1.0)).sin() * 0.3 + 0.1 * x[(i, 2)]);
        let xq = Mat::from_fn(61, d, |_, _| rng.random_range(-2.5f64..2.5));
        let xq32 = Mat::from_fn(61, d, |i, k| xq[(i, k)] as f32);
        for kind in [KernelKind::Rbf, KernelKind::Matern12, KernelKind::Matern32, KernelKind::Matern52, KernelKind::SpectralMixture { q: 2 }] {
            let dk = DeepKernel::new(d, 16, latent, b, 1e-3, 0.0, &mut rng);
            let f = dk.features(x.as_ref());
            let mut model = MultiOutputGp::new(Kernel::new(kind, latent), b, 0.05);
            let cfg = RefitConfig { m_max: 40, inducing: InducingMode::PerOutput, ..Default::default() };
            let (cache, _) = refit_per_output(&mut model, &dk.slices(&f), y.as_ref(), &cfg, &mut rng).unwrap();
            let fq = dk.features(xq.as_ref());
            let want: Vec<Vec<f64>> = (0..b).map(|o| cache.caches[o].predict_mean(feature_slice(fq.as_ref(), o, latent))).collect();
            let corr = Correction::from_cache(&cache).unwrap().with_features(&dk.extractor);
            assert!(corr.is_finite());
            assert_eq!((corr.in_dim(), corr.latent_dim()), (d, Some(latent)));
            let pairs: usize = corr.num_inducing().iter().sum();
            assert_eq!(corr.flops_per_row(), 2 * (d * 16 + 16 * b * latent) + 2 * (latent + 1) * pairs);
            let mut copies = vec![corr.clone()];
            if let Some(tensors) = corr.to_tensors() {
                let by_name = tensors.into_iter().map(|t| (t.name.clone(), t)).collect();
                let gp = crate::config::GpConfig { dkl_latent_dim: latent as u32, dkl_hidden_dim: 16, num_inducing_points: 40, ..Default::default() };
                copies.push(Correction::from_tensors(kind, d, b, &gp, &by_name).unwrap());
                // Anything but the shapes the session was admitted for is refused by name.
                for (other, name) in [
                    (crate::config::GpConfig { dkl_latent_dim: 0, ..gp.clone() }, "gp.features"),
                    (crate::config::GpConfig { dkl_hidden_dim: 32, ..gp.clone() }, "gp.features.w1"),
                    (crate::config::GpConfig { num_inducing_points: 8, ..gp.clone() }, "gp.0.weights"),
                ] {
                    let err = Correction::from_tensors(kind, d, b, &other, &by_name).unwrap_err();
                    assert!(err.contains(name), "{err}");
                }
            }
            let scale: f64 = want.iter().flatten().fold(0.0, |a, v| a.max(v.abs()));
            for c in copies {
                let mut next = Mat::<f32>::zeros(61, b - 1);
                let mut rew = Mat::<f32>::zeros(61, 1);
                c.apply(xq32.as_ref(), &mut next, &mut rew, &mut CorrectionScratch::default());
                for i in 0..61 {
                    for o in 0..b {
                        let got = if o < b - 1 { next[(i, o)] } else { rew[(i, 0)] } as f64;
                        assert!((got - want[o][i]).abs() < 2e-4 * (1.0 + scale), "{kind:?} ({i},{o}): {got} vs {}", want[o][i]);
                    }
                }
            }
        }
    }
}
