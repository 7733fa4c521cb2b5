//! Deep kernel learning with parameter sharing (report §3.3; reference `DKLOVC` with
//! `use_DKL`): one feature extractor φ = Linear(d, H)–ELU–Linear(H, B·L) maps a state-action
//! row to B·L features, and GP b works on its own slice φ_b = features [b·L, (b+1)·L). The
//! hidden layer is shared by all outputs; each GP keeps its own ARD kernel over its L dims.
//!
//! The extractor is trained only through the exact MLL, in the same Adam step as the
//! kernels' hyperparameters: the loss is −(1/B) Σ_b MLL_b (GPyTorch's batch MLL averaged
//! over the batch), its gradient with respect to each φ_b comes from
//! [`ExactGp::mll_grad_inputs`] and is back-propagated through the two layers by hand (as
//! `world/mlp.rs` does for the TD-MPC networks: no autodiff crate beats two products here).
//! Each GP's own hyperparameters step on its own MLL, as the plain GP's do.
//!
//! f64 throughout, as the rest of [`crate::gp`]; the planner's f32 copy lives in
//! `world::correction`.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rand::Rng;
use rayon::prelude::*;

use super::exact::{Adam, ExactGp, MultiOutputGp};
use super::linalg::{orthogonal, GpError};
use crate::simd::clear_upper_state;

/// Rows per forward pass when computing the features of many rows.
pub const FEATURE_BLOCK: usize = 4096;

/// Linear(d, H)–ELU–Linear(H, B·L). Weights are stored `in × out` (torch's `out × in`
/// transposed), so a forward pass is `X W + b` on column-major `n × in` rows.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureExtractor {
    pub w1: Mat<f64>,
    pub b1: Vec<f64>,
    pub w2: Mat<f64>,
    pub b2: Vec<f64>,
}

/// What a forward pass keeps for its backward pass.
pub struct Activations {
    /// X W1 + b1, `n × H`.
    pre: Mat<f64>,
    /// ELU(pre).
    hidden: Mat<f64>,
    /// φ(X), `n × B·L`.
    pub features: Mat<f64>,
}

fn elu(v: f64) -> f64 {
    if v > 0.0 {
        v
    } else {
        v.exp_m1()
    }
}

fn elu_grad(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else {
        v.exp()
    }
}

fn affine(x: MatRef<'_, f64>, w: &Mat<f64>, b: &[f64]) -> Mat<f64> {
    let mut out = Mat::from_fn(x.nrows(), w.ncols(), |_, j| b[j]);
    matmul(out.as_mut(), Accum::Add, x, w.as_ref(), 1.0, Par::Seq);
    clear_upper_state();
    out
}

fn col_sums(m: &Mat<f64>) -> Vec<f64> {
    (0..m.ncols()).map(|j| m.col_as_slice(j).iter().sum()).collect()
}

impl FeatureExtractor {
    /// torch's `orthogonal_` weights and zero biases (the reference's `orthogonal_init`).
    pub fn orthogonal(in_dim: usize, hidden: usize, out_dim: usize, rng: &mut impl Rng) -> Self {
        let layer = |i: usize, o: usize, rng: &mut _| MatRef::from_column_major_slice(&orthogonal(o, i, rng), i, o).to_owned();
        let w1 = layer(in_dim, hidden, rng);
        let w2 = layer(hidden, out_dim, rng);
        Self { w1, b1: vec![0.0; hidden], w2, b2: vec![0.0; out_dim] }
    }

    pub fn in_dim(&self) -> usize {
        self.w1.nrows()
    }

    pub fn hidden_dim(&self) -> usize {
        self.w1.ncols()
    }

    pub fn out_dim(&self) -> usize {
        self.w2.ncols()
    }

    pub fn num_params(&self) -> usize {
        self.w1.nrows() * self.w1.ncols() + self.b1.len() + self.w2.nrows() * self.w2.ncols() + self.b2.len()
    }

    /// W1 (column-major), b1, W2 (column-major), b2.
    pub fn params(&self) -> Vec<f64> {
        let mut p = Vec::with_capacity(self.num_params());
        for j in 0..self.w1.ncols() {
            p.extend_from_slice(self.w1.col_as_slice(j));
        }
        p.extend_from_slice(&self.b1);
        for j in 0..self.w2.ncols() {
            p.extend_from_slice(self.w2.col_as_slice(j));
        }
        p.extend_from_slice(&self.b2);
        p
    }

    /// The inverse of [`Self::params`]; `p` must have [`Self::num_params`] entries.
    pub fn set_params(&mut self, p: &[f64]) {
        assert_eq!(p.len(), self.num_params(), "extractor parameter count");
        let (d, h, o) = (self.in_dim(), self.hidden_dim(), self.out_dim());
        let mut at = 0;
        let mut take = |len: usize| {
            let s = &p[at..at + len];
            at += len;
            s
        };
        self.w1 = MatRef::from_column_major_slice(take(d * h), d, h).to_owned();
        self.b1 = take(h).to_vec();
        self.w2 = MatRef::from_column_major_slice(take(h * o), h, o).to_owned();
        self.b2 = take(o).to_vec();
    }

    pub fn forward(&self, x: MatRef<'_, f64>) -> Activations {
        assert_eq!(x.ncols(), self.in_dim(), "extractor input dimension");
        let pre = affine(x, &self.w1, &self.b1);
        let hidden = Mat::from_fn(pre.nrows(), pre.ncols(), |i, j| elu(pre[(i, j)]));
        let features = affine(hidden.as_ref(), &self.w2, &self.b2);
        Activations { pre, hidden, features }
    }

    /// φ(X), `n × B·L`, in blocks of [`FEATURE_BLOCK`] rows, so that a refit over every stored
    /// transition holds one block's hidden activations, not all of them.
    pub fn features(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        let n = x.nrows();
        if n <= FEATURE_BLOCK {
            return self.forward(x).features;
        }
        let mut out = Mat::<f64>::zeros(n, self.out_dim());
        for start in (0..n).step_by(FEATURE_BLOCK) {
            let rows = FEATURE_BLOCK.min(n - start);
            let block = self.forward(x.subrows(start, rows)).features;
            out.as_mut().subrows_mut(start, rows).copy_from(block.as_ref());
        }
        out
    }

    /// The gradient, laid out as [`Self::params`], of a loss whose gradient with respect to
    /// the features of `act` (the forward pass of `x`) is `d_features`.
    pub fn backward(&self, x: MatRef<'_, f64>, act: &Activations, d_features: MatRef<'_, f64>) -> Vec<f64> {
        let (n, h) = (x.nrows(), self.hidden_dim());
        assert_eq!((d_features.nrows(), d_features.ncols()), (n, self.out_dim()), "feature gradient shape");
        let mut dw2 = Mat::<f64>::zeros(h, self.out_dim());
        matmul(dw2.as_mut(), Accum::Replace, act.hidden.transpose(), d_features, 1.0, Par::Seq);
        let db2: Vec<f64> = (0..d_features.ncols()).map(|j| d_features.col(j).iter().sum()).collect();
        let mut dpre = Mat::<f64>::zeros(n, h);
        matmul(dpre.as_mut(), Accum::Replace, d_features, self.w2.transpose(), 1.0, Par::Seq);
        for j in 0..h {
            for (g, &p) in dpre.col_as_slice_mut(j).iter_mut().zip(act.pre.col_as_slice(j)) {
                *g *= elu_grad(p);
            }
        }
        let mut dw1 = Mat::<f64>::zeros(self.in_dim(), h);
        matmul(dw1.as_mut(), Accum::Replace, x.transpose(), dpre.as_ref(), 1.0, Par::Seq);
        clear_upper_state();
        let db1 = col_sums(&dpre);
        let grads = FeatureExtractor { w1: dw1, b1: db1, w2: dw2, b2: db2 };
        grads.params()
    }
}

/// The extractor, its Adam state and settings: what deep kernel learning adds to B GPs
/// whose kernels take `latent` inputs each.
#[derive(Debug, Clone)]
pub struct DeepKernel {
    pub extractor: FeatureExtractor,
    pub adam: Adam,
    pub latent: usize,
    /// L2 penalty added to the extractor's gradient (torch Adam's `weight_decay`).
    pub weight_decay: f64,
}

/// Output b's features: columns [b·L, (b+1)·L) of `features`.
pub fn feature_slice(features: MatRef<'_, f64>, b: usize, latent: usize) -> MatRef<'_, f64> {
    features.subcols(b * latent, latent)
}

impl DeepKernel {
    pub fn new(in_dim: usize, hidden: usize, latent: usize, outputs: usize, lr: f64, weight_decay: f64, rng: &mut impl Rng) -> Self {
        let extractor = FeatureExtractor::orthogonal(in_dim, hidden, outputs * latent, rng);
        let adam = Adam::new(extractor.num_params(), lr);
        Self { extractor, adam, latent, weight_decay }
    }

    pub fn outputs(&self) -> usize {
        self.extractor.out_dim() / self.latent
    }

    /// The features of `x`, all outputs' side by side (`n × B·L`).
    pub fn features(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        self.extractor.features(x)
    }

    /// Each output's slice of `features`, as [`super::refit_per_output`] takes them.
    pub fn slices<'a>(&self, features: &'a Mat<f64>) -> Vec<MatRef<'a, f64>> {
        (0..self.outputs()).map(|b| feature_slice(features.as_ref(), b, self.latent)).collect()
    }

    /// Per-output (MLL, hyperparameter gradient) and the gradient of the loss −(1/B) Σ_b MLL_b
    /// with respect to the extractor's parameters (weight decay not included). Outputs that
    /// fail contribute nothing to the extractor's gradient; their entry is the error.
    #[allow(clippy::type_complexity)]
    pub fn loss_grads(&self, gps: &[ExactGp], x: MatRef<'_, f64>, y: MatRef<'_, f64>, parallel: bool) -> (Vec<Result<(f64, Vec<f64>), GpError>>, Vec<f64>) {
        let b_count = gps.len();
        assert_eq!(b_count, self.outputs(), "one GP per feature slice");
        assert_eq!(y.ncols(), b_count, "one target column per output");
        let act = self.extractor.forward(x);
        let per_output = |b: usize| {
            let yb: Vec<f64> = (0..y.nrows()).map(|i| y[(i, b)]).collect();
            gps[b].mll_grad_inputs(feature_slice(act.features.as_ref(), b, self.latent), &yb)
        };
        let results: Vec<_> = if parallel { (0..b_count).into_par_iter().map(per_output).collect() } else { (0..b_count).map(per_output).collect() };
        let mut d_features = Mat::<f64>::zeros(x.nrows(), self.extractor.out_dim());
        let scale = -1.0 / b_count as f64;
        let mut out = Vec::with_capacity(b_count);
        for (b, r) in results.into_iter().enumerate() {
            out.push(r.map(|(mll, g, gx)| {
                for k in 0..self.latent {
                    for (d, v) in d_features.col_as_slice_mut(b * self.latent + k).iter_mut().zip(gx.col_as_slice(k)) {
                        *d = scale * v;
                    }
                }
                (mll, g)
            }));
        }
        let grad = self.extractor.backward(x, &act, d_features.as_ref());
        (out, grad)
    }

    /// One Adam step of every GP's hyperparameters (on its own MLL) and of the extractor (on
    /// −(1/B) Σ_b MLL_b, plus the weight decay). A GP whose step fails keeps its parameters,
    /// and then the extractor keeps its own too (the reference skips the whole step on any
    /// exception); returns each output's MLL before the step, or its error.
    pub fn adam_step(&mut self, model: &mut MultiOutputGp, x: MatRef<'_, f64>, y: MatRef<'_, f64>, parallel: bool) -> Vec<Result<f64, GpError>> {
        let (results, mut grad) = self.loss_grads(&model.gps, x, y, parallel);
        let all_ok = results.iter().all(|r| r.is_ok());
        let mut out = Vec::with_capacity(results.len());
        let space = model.space;
        for ((gp, adam), r) in model.gps.iter_mut().zip(model.adams.iter_mut()).zip(results) {
            out.push(r.map(|(mll, g)| {
                gp.ascend(adam, space, &g);
                mll
            }));
        }
        if all_ok && grad.iter().all(|g| g.is_finite()) {
            let mut p = self.extractor.params();
            if self.weight_decay > 0.0 {
                for (g, v) in grad.iter_mut().zip(&p) {
                    *g += self.weight_decay * v;
                }
            }
            self.adam.step(&mut p, &grad);
            self.extractor.set_params(&p);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::kernel::{Kernel, KernelKind};
    use crate::gp::{refit, refit_per_output, InducingMode, RefitConfig};
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    const KINDS: [KernelKind; 5] = [KernelKind::Rbf, KernelKind::Matern12, KernelKind::Matern32, KernelKind::Matern52, KernelKind::SpectralMixture { q: 2 }];

    fn data(n: usize, d: usize, b: usize, rng: &mut Pcg64Mcg) -> (Mat<f64>, Mat<f64>) {
        let x = Mat::from_fn(n, d, |_, _| rng.random_range(-1.0f64..1.0));
        let y = Mat::from_fn(n, b, |i, o| (1.5 * x[(i, o % d)] + 0.5 * x[(i, (o + 1) % d)]).sin() + 0.05 * o as f64);
        (x, y)
    }

    fn perturbed(kind: KernelKind, dim: usize, outputs: usize, rng: &mut Pcg64Mcg) -> MultiOutputGp {
        let mut m = MultiOutputGp::new(Kernel::new(kind, dim), outputs, 1e-3);
        for gp in &mut m.gps {
            let p: Vec<f64> = gp.params().iter().map(|v| v + rng.random_range(-0.3..0.3)).collect();
            gp.set_params(&p);
        }
        m
    }

    fn loss(dk: &DeepKernel, gps: &[ExactGp], x: MatRef<'_, f64>, y: MatRef<'_, f64>) -> f64 {
        let f = dk.features(x);
        -(0..gps.len())
            .map(|b| {
                let yb: Vec<f64> = (0..y.nrows()).map(|i| y[(i, b)]).collect();
                gps[b].mll(feature_slice(f.as_ref(), b, dk.latent), &yb).unwrap()
            })
            .sum::<f64>()
            / gps.len() as f64
    }

    /// The extractor's back-propagation on its own: a loss Σ c ∘ φ(X) for fixed c.
    #[test]
    fn extractor_gradient_matches_finite_differences() {
        let mut rng = Pcg64Mcg::seed_from_u64(5);
        let mut ex = FeatureExtractor::orthogonal(3, 7, 4, &mut rng);
        let mut p = ex.params();
        p.iter_mut().for_each(|v| *v += rng.random_range(-0.3..0.3));
        ex.set_params(&p);
        let x = Mat::from_fn(9, 3, |_, _| rng.random_range(-1.5..1.5));
        let c = Mat::from_fn(9, 4, |_, _| rng.random_range(-1.0..1.0));
        let value = |e: &FeatureExtractor| {
            let f = e.features(x.as_ref());
            (0..9).flat_map(|i| (0..4).map(move |j| (i, j))).map(|(i, j)| c[(i, j)] * f[(i, j)]).sum::<f64>()
        };
        let act = ex.forward(x.as_ref());
        let g = ex.backward(x.as_ref(), &act, c.as_ref());
        let many = Mat::from_fn(FEATURE_BLOCK + 77, 3, |i, k| ((i * 3 + k) as f64 * 0.37).sin());
        assert!(ex.features(many.as_ref()) == ex.forward(many.as_ref()).features, "features in blocks are the features");
        let h = 1e-6;
        for j in 0..p.len() {
            let mut e = ex.clone();
            let mut q = p.clone();
            q[j] += h;
            e.set_params(&q);
            let up = value(&e);
            q[j] -= 2.0 * h;
            e.set_params(&q);
            let fd = (up - value(&e)) / (2.0 * h);
            assert!((fd - g[j]).abs() < 1e-6 * (1.0 + fd.abs()), "param {j}: analytic {} vs fd {fd}", g[j]);
        }
    }

    /// The MLL's gradient through the extractor, for every kernel: loss −(1/B) Σ MLL_b.
    #[test]
    fn mll_gradient_through_the_extractor_matches_finite_differences() {
        let mut rng = Pcg64Mcg::seed_from_u64(6);
        let (x, y) = data(24, 3, 2, &mut rng);
        for kind in KINDS {
            let latent = 2;
            let mut dk = DeepKernel::new(3, 6, latent, 2, 1e-3, 0.0, &mut rng);
            let mut p = dk.extractor.params();
            p.iter_mut().for_each(|v| *v += rng.random_range(-0.2..0.2));
            dk.extractor.set_params(&p);
            let model = perturbed(kind, latent, 2, &mut rng);
            let (results, g) = dk.loss_grads(&model.gps, x.as_ref(), y.as_ref(), false);
            assert!(results.iter().all(|r| r.is_ok()), "{kind:?}");
            let h = 1e-5;
            for j in 0..p.len() {
                let mut e = dk.clone();
                let mut q = p.clone();
                q[j] += h;
                e.extractor.set_params(&q);
                let up = loss(&e, &model.gps, x.as_ref(), y.as_ref());
                q[j] -= 2.0 * h;
                e.extractor.set_params(&q);
                let fd = (up - loss(&e, &model.gps, x.as_ref(), y.as_ref())) / (2.0 * h);
                assert!((fd - g[j]).abs() < 1e-5 * (1.0 + fd.abs()), "{kind:?} param {j}: analytic {} vs fd {fd}", g[j]);
            }
        }
    }

    /// An extractor fixed to a linear projection (ELU kept on its identity branch by a bias
    /// offset) gives the plain kernel on the projected inputs: the same MLL and the same refit.
    #[test]
    fn a_linear_extractor_is_the_plain_kernel_on_projected_inputs() {
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let (n, d, b, latent) = (120, 3, 2, 2);
        let (x, y) = data(n, d, b, &mut rng);
        let proj = Mat::from_fn(d, b * latent, |_, _| rng.random_range(-1.0..1.0));
        let offset = 10.0;
        let mut dk = DeepKernel::new(d, b * latent, latent, b, 1e-3, 0.0, &mut rng);
        dk.extractor = FeatureExtractor {
            w1: proj.clone(),
            b1: vec![offset; b * latent],
            w2: Mat::from_fn(b * latent, b * latent, |i, j| if i == j { 1.0 } else { 0.0 }),
            b2: vec![-offset; b * latent],
        };
        let projected = &x * &proj;
        let feats = dk.features(x.as_ref());
        for kind in [KernelKind::Rbf, KernelKind::Matern32] {
            let mut deep = perturbed(kind, latent, b, &mut Pcg64Mcg::seed_from_u64(8));
            let plain = deep.clone();
            for o in 0..b {
                let yb: Vec<f64> = (0..n).map(|i| y[(i, o)]).collect();
                let want = plain.gps[o].mll(feature_slice(projected.as_ref(), o, latent), &yb).unwrap();
                let got = deep.gps[o].mll(feature_slice(feats.as_ref(), o, latent), &yb).unwrap();
                assert!((want - got).abs() < 1e-9, "{kind:?} output {o}: {got} vs {want}");
            }
            let cfg = RefitConfig { m_max: 30, inducing: InducingMode::PerOutput, ..Default::default() };
            let deep_x: Vec<_> = (0..b).map(|o| feature_slice(feats.as_ref(), o, latent)).collect();
            let (dc, _) = refit_per_output(&mut deep, &deep_x, y.as_ref(), &cfg, &mut Pcg64Mcg::seed_from_u64(9)).unwrap();
            for o in 0..b {
                let mut single = MultiOutputGp { gps: vec![plain.gps[o].clone()], adams: vec![plain.adams[o].clone()], space: plain.space };
                let yo = Mat::from_fn(n, 1, |i, _| y[(i, o)]);
                let (pc, _) = refit(&mut single, feature_slice(projected.as_ref(), o, latent), yo.as_ref(), &cfg, &mut Pcg64Mcg::seed_from_u64(9)).unwrap();
                let q = Mat::from_fn(15, latent, |_, _| rng.random_range(-1.0..1.0));
                let (a, c) = (dc.caches[o].predict_mean(q.as_ref()), pc.caches[0].predict_mean(q.as_ref()));
                for (u, v) in a.iter().zip(&c) {
                    assert!((u - v).abs() < 1e-6 * (1.0 + v.abs()), "{kind:?} output {o}: {u} vs {v}");
                }
            }
        }
    }

    /// A few steps of the joint Adam move the extractor and raise the MLL on fixed data.
    #[test]
    fn joint_steps_train_the_extractor_and_raise_the_mll() {
        let mut rng = Pcg64Mcg::seed_from_u64(10);
        let (x, y) = data(64, 3, 2, &mut rng);
        let mut dk = DeepKernel::new(3, 16, 2, 2, 1e-2, 1e-4, &mut rng);
        let mut model = MultiOutputGp::new(Kernel::new(KernelKind::Rbf, 2), 2, 1e-2);
        let before = loss(&dk, &model.gps, x.as_ref(), y.as_ref());
        let p0 = dk.extractor.params();
        for _ in 0..60 {
            assert!(dk.adam_step(&mut model, x.as_ref(), y.as_ref(), true).iter().all(|r| r.is_ok()));
        }
        let after = loss(&dk, &model.gps, x.as_ref(), y.as_ref());
        assert!(after < before - 0.1, "loss {before} -> {after}");
        assert_ne!(dk.extractor.params(), p0);
        assert_eq!(dk.adam.steps(), 60);
    }
}
