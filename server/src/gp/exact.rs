//! One exact GP (constant mean, Gaussian noise), its marginal likelihood and gradient, the
//! posterior, Adam, and B independent GPs over shared inputs.
//!
//! The objective is GPyTorch's `ExactMarginalLogLikelihood`: the per-point normalised
//! (1/n) log N(y | μ1, K + σ_n² I). Its gradient (report eq. 2.3.6) is
//! ∂/∂θ = (1/2n) tr((ααᵀ − K̂⁻¹) ∂K̂/∂θ), α = K̂⁻¹(y − μ), contracted against the kernel's
//! analytic derivatives without forming them ([`Kernel::gram_grad_dot`]); the mean and noise
//! terms are (1/n) Σα and (1/2n) tr(ααᵀ − K̂⁻¹) ∂σ_n²/∂log-param.
//!
//! Noise: σ_n² = 1e-4 + exp(log_noise), the analogue of GPyTorch's `GreaterThan(1e-4)` with
//! exp for softplus: the floor keeps K̂ factorable whatever the optimiser does, and the
//! parameter stays unconstrained (no clamp, so no dead gradient at the bound).

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rayon::prelude::*;

use super::kernel::{Kernel, Prepared};
use super::linalg::{psd_safe_cholesky, Cholesky, GpError, JitterLadder};
use crate::simd::clear_upper_state;

/// Lower bound of the noise variance (GPyTorch `GaussianLikelihood` default constraint).
pub const NOISE_FLOOR: f64 = 1e-4;

/// An exact GP's hyperparameters.
#[derive(Debug, Clone, PartialEq)]
pub struct ExactGp {
    pub kernel: Kernel,
    /// The constant mean μ.
    pub mean: f64,
    /// log(σ_n² − NOISE_FLOOR).
    pub log_noise: f64,
    pub jitter: JitterLadder,
}

fn check_finite(m: MatRef<'_, f64>, what: &'static str) -> Result<(), GpError> {
    for j in 0..m.ncols() {
        for i in 0..m.nrows() {
            if !m[(i, j)].is_finite() {
                return Err(GpError::NonFinite(what));
            }
        }
    }
    Ok(())
}

impl ExactGp {
    /// GPyTorch's initial values: the kernel's defaults, mean 0, σ_n² = 1e-4 + softplus(0).
    pub fn new(kernel: Kernel) -> Self {
        Self { kernel, mean: 0.0, log_noise: std::f64::consts::LN_2.ln(), jitter: JitterLadder::default() }
    }

    /// σ_n².
    pub fn noise(&self) -> f64 {
        NOISE_FLOOR + self.log_noise.exp()
    }

    /// Sets σ_n² (clamped just above the floor).
    pub fn set_noise(&mut self, noise: f64) {
        self.log_noise = (noise - NOISE_FLOOR).max(1e-12).ln();
    }

    /// Kernel parameters, then the mean, then log_noise.
    pub fn num_params(&self) -> usize {
        self.kernel.num_params() + 2
    }

    pub fn params(&self) -> Vec<f64> {
        let mut p = self.kernel.params().to_vec();
        p.push(self.mean);
        p.push(self.log_noise);
        p
    }

    pub fn set_params(&mut self, p: &[f64]) {
        let nk = self.kernel.num_params();
        assert_eq!(p.len(), nk + 2, "GP parameter count");
        self.kernel.set_params(&p[..nk]);
        self.mean = p[nk];
        self.log_noise = p[nk + 1];
    }

    pub fn param_names(&self) -> Vec<String> {
        let mut names = self.kernel.param_names();
        names.push("mean".into());
        names.push("log_noise".into());
        names
    }

    fn check_inputs(&self, x: MatRef<'_, f64>, y: &[f64]) -> Result<(), GpError> {
        if x.nrows() == 0 {
            return Err(GpError::Invalid("no training points".into()));
        }
        assert_eq!(x.nrows(), y.len(), "one target per input row");
        assert_eq!(x.ncols(), self.kernel.dim(), "input dimension");
        check_finite(x, "GP inputs")?;
        if y.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("GP targets"));
        }
        if !self.params().iter().all(|v| v.is_finite()) {
            return Err(GpError::NonFinite("GP hyperparameters"));
        }
        Ok(())
    }

    /// Cholesky of K̂ = K(X, X) + σ_n² I (jitter ladder on top if needed).
    fn factor(&self, x: MatRef<'_, f64>) -> Result<Cholesky, GpError> {
        self.factor_gram(&self.kernel.gram(x))
    }

    fn factor_gram(&self, k: &Mat<f64>) -> Result<Cholesky, GpError> {
        let mut khat = k.clone();
        let s2 = self.noise();
        for i in 0..k.nrows() {
            khat[(i, i)] += s2;
        }
        psd_safe_cholesky(khat.as_ref(), &self.jitter, Par::Seq, "K(X,X) + noise")
    }

    /// (1/n) log N(y | μ, K̂).
    pub fn mll(&self, x: MatRef<'_, f64>, y: &[f64]) -> Result<f64, GpError> {
        self.check_inputs(x, y)?;
        let chol = self.factor(x)?;
        let r: Vec<f64> = y.iter().map(|v| v - self.mean).collect();
        let alpha = chol.solve_vec(&r);
        let mll = normalised_log_likelihood(&r, &alpha, &chol);
        if mll.is_finite() {
            Ok(mll)
        } else {
            Err(GpError::NonFinite("marginal log-likelihood"))
        }
    }

    /// The MLL and its gradient with respect to [`ExactGp::params`] (eq. 2.3.6).
    pub fn mll_grad(&self, x: MatRef<'_, f64>, y: &[f64]) -> Result<(f64, Vec<f64>), GpError> {
        self.mll_grads(x, y, false).map(|(mll, g, _)| (mll, g))
    }

    /// [`Self::mll_grad`] and the MLL's gradient with respect to the inputs `x` (`n × d`):
    /// ∂/∂x_ck = (1/2n) Σ_ab W_ab ∂K_ab/∂x_ck, what deep kernel learning back-propagates.
    pub fn mll_grad_inputs(&self, x: MatRef<'_, f64>, y: &[f64]) -> Result<(f64, Vec<f64>, Mat<f64>), GpError> {
        self.mll_grads(x, y, true).map(|(mll, g, gx)| (mll, g, gx.expect("input gradient requested")))
    }

    fn mll_grads(&self, x: MatRef<'_, f64>, y: &[f64], inputs: bool) -> Result<(f64, Vec<f64>, Option<Mat<f64>>), GpError> {
        self.check_inputs(x, y)?;
        let n = x.nrows();
        let (k, r2) = self.kernel.gram_with_r2(x);
        let chol = self.factor_gram(&k)?;
        let r: Vec<f64> = y.iter().map(|v| v - self.mean).collect();
        let alpha = chol.solve_vec(&r);
        let mll = normalised_log_likelihood(&r, &alpha, &chol);
        // W = ααᵀ − K̂⁻¹.
        let mut w = chol.inverse(Par::Seq);
        for j in 0..n {
            let aj = alpha[j];
            for (wv, &ai) in w.col_as_slice_mut(j).iter_mut().zip(&alpha) {
                *wv = ai * aj - *wv;
            }
        }
        let scale = 0.5 / n as f64;
        let (kernel_grad, mut grad_x) = if inputs {
            let (g, gx) = self.kernel.gram_grad_dot_inputs(x, &k, r2.as_ref(), w.as_ref());
            (g, Some(gx))
        } else {
            (self.kernel.gram_grad_dot_with(x, &k, r2.as_ref(), w.as_ref()), None)
        };
        let mut grad: Vec<f64> = kernel_grad.into_iter().map(|g| g * scale).collect();
        grad.push(alpha.iter().sum::<f64>() / n as f64);
        let trace_w: f64 = (0..n).map(|i| w[(i, i)]).sum();
        grad.push(scale * trace_w * self.log_noise.exp());
        if let Some(gx) = grad_x.as_mut() {
            for j in 0..gx.ncols() {
                gx.col_as_slice_mut(j).iter_mut().for_each(|v| *v *= scale);
            }
            check_finite(gx.as_ref(), "marginal log-likelihood input gradient")?;
        }
        if !mll.is_finite() || grad.iter().any(|g| !g.is_finite()) {
            return Err(GpError::NonFinite("marginal log-likelihood gradient"));
        }
        Ok((mll, grad, grad_x))
    }

    /// One Adam step maximising the MLL (minimising −MLL, as torch does) in `space`; returns
    /// the MLL at the parameters before the step. On error the parameters are left unchanged.
    pub fn adam_step(&mut self, adam: &mut Adam, space: HyperSpace, x: MatRef<'_, f64>, y: &[f64]) -> Result<f64, GpError> {
        let (mll, grad) = self.mll_grad(x, y)?;
        self.ascend(adam, space, &grad);
        Ok(mll)
    }

    /// One Adam step up `grad`, the MLL's gradient with respect to [`ExactGp::params`], taken
    /// in `space`'s coordinates (Adam's moments live there).
    pub fn ascend(&mut self, adam: &mut Adam, space: HyperSpace, grad: &[f64]) {
        let mean = self.kernel.num_params();
        let mut p = self.params();
        let mut neg: Vec<f64> = grad.iter().map(|g| -g).collect();
        if space == HyperSpace::Log {
            adam.step(&mut p, &neg);
            self.set_params(&p);
            return;
        }
        // Every parameter but the mean is the log of a positive θ; GPyTorch holds
        // raw = softplus⁻¹(θ), so ∂/∂raw = ∂/∂log θ · sigmoid(raw) / θ, sigmoid(raw) = 1 − e^−θ.
        for (i, (v, g)) in p.iter_mut().zip(neg.iter_mut()).enumerate() {
            if i != mean {
                let theta = v.exp();
                *g *= -(-theta).exp_m1() / theta;
                *v = inverse_softplus(theta);
            }
        }
        adam.step(&mut p, &neg);
        for (i, v) in p.iter_mut().enumerate() {
            if i != mean {
                // The floor keeps a parameter Adam drove to softplus's underflow finite.
                *v = softplus(*v).max(f64::MIN_POSITIVE).ln();
            }
        }
        self.set_params(&p);
    }

    /// Conditions on (X, y) for exact posterior predictions.
    pub fn posterior(&self, x: MatRef<'_, f64>, y: &[f64]) -> Result<ExactPosterior, GpError> {
        self.check_inputs(x, y)?;
        let chol = self.factor(x)?;
        let r: Vec<f64> = y.iter().map(|v| v - self.mean).collect();
        let alpha = chol.solve_vec(&r);
        if alpha.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("exact posterior weights"));
        }
        Ok(ExactPosterior { kernel: self.kernel.clone(), mean: self.mean, x: self.kernel.prepare(x), chol, alpha })
    }
}

/// The coordinates Adam steps an exact GP's positive hyperparameters in (the mean is always
/// stepped as it is).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum HyperSpace {
    /// Their logs: a step moves θ by a factor, the same for every scale.
    #[default]
    Log,
    /// GPyTorch's raw parameters, θ = softplus(raw) (the noise: 1e-4 + softplus(raw)), as the
    /// reference steps them: a step moves a θ above ~1 by about the learning rate, so a
    /// lengthscale that must grow grows linearly, not geometrically.
    Softplus,
}

/// ln(1 + eˣ) without overflow.
fn softplus(x: f64) -> f64 {
    if x > 0.0 {
        x + (-x).exp().ln_1p()
    } else {
        x.exp().ln_1p()
    }
}

/// softplus⁻¹(θ) = ln(e^θ − 1) for θ > 0, without overflow.
fn inverse_softplus(theta: f64) -> f64 {
    theta + (-(-theta).exp_m1()).ln()
}

/// (1/n)(−½ rᵀα − ½ log|K̂| − n/2 log 2π).
fn normalised_log_likelihood(r: &[f64], alpha: &[f64], chol: &Cholesky) -> f64 {
    let n = r.len() as f64;
    let quad: f64 = r.iter().zip(alpha).map(|(a, b)| a * b).sum();
    (-0.5 * quad - 0.5 * chol.log_det() - 0.5 * n * (2.0 * std::f64::consts::PI).ln()) / n
}

/// An exact GP conditioned on its training data.
#[derive(Debug, Clone)]
pub struct ExactPosterior {
    kernel: Kernel,
    mean: f64,
    x: Prepared,
    chol: Cholesky,
    alpha: Vec<f64>,
}

impl ExactPosterior {
    /// Posterior mean μ + k*ᵀ α and latent variance k** − k*ᵀ K̂⁻¹ k* (add σ_n² for y*).
    pub fn predict(&self, xs: MatRef<'_, f64>) -> (Vec<f64>, Vec<f64>) {
        let t = xs.nrows();
        let n = self.x.n;
        let xsp = self.kernel.prepare(xs);
        // K(X, X*), n × t.
        let mut kxs = Mat::zeros(n, t);
        self.kernel.cross_prepared(&self.x, 0..n, &xsp, &mut kxs);
        let mut mean = Mat::<f64>::zeros(t, 1);
        matmul(mean.as_mut(), Accum::Replace, kxs.as_ref().transpose(), MatRef::from_column_major_slice(&self.alpha, n, 1), 1.0, Par::Seq);
        clear_upper_state();
        self.chol.solve_l_in_place(kxs.as_mut(), Par::Seq);
        let kss = self.kernel.diag_value();
        let means = (0..t).map(|i| self.mean + mean[(i, 0)]).collect();
        // Rounding can take k** − ‖L⁻¹k*‖² a hair below 0 where the data pin f down.
        let vars = (0..t).map(|j| (kss - kxs.col_as_slice(j).iter().map(|v| v * v).sum::<f64>()).max(0.0)).collect();
        (means, vars)
    }
}

/// torch.optim.Adam (no weight decay, no amsgrad), minimising.
#[derive(Debug, Clone, PartialEq)]
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    m: Vec<f64>,
    v: Vec<f64>,
    t: u64,
}

impl Adam {
    /// torch's defaults besides `lr`: β = (0.9, 0.999), ε = 1e-8.
    pub fn new(num_params: usize, lr: f64) -> Self {
        Self { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, m: vec![0.0; num_params], v: vec![0.0; num_params], t: 0 }
    }

    pub fn steps(&self) -> u64 {
        self.t
    }

    /// First and second moments and the step count (what a checkpoint keeps).
    pub fn moments(&self) -> (&[f64], &[f64], u64) {
        (&self.m, &self.v, self.t)
    }

    /// Continues from saved moments; they must have one entry per parameter.
    pub fn set_moments(&mut self, m: &[f64], v: &[f64], t: u64) -> Result<(), String> {
        if m.len() != self.m.len() || v.len() != self.v.len() {
            return Err(format!("Adam moments have {}/{} entries, the parameters {}", m.len(), v.len(), self.m.len()));
        }
        self.m.copy_from_slice(m);
        self.v.copy_from_slice(v);
        self.t = t;
        Ok(())
    }

    /// θ ← θ − lr · m̂ / (√v̂ + ε) for the gradient `grad` of the loss.
    pub fn step(&mut self, params: &mut [f64], grad: &[f64]) {
        assert_eq!(params.len(), self.m.len());
        assert_eq!(grad.len(), self.m.len());
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        for i in 0..params.len() {
            self.m[i] = self.beta1 * self.m[i] + (1.0 - self.beta1) * grad[i];
            self.v[i] = self.beta2 * self.v[i] + (1.0 - self.beta2) * grad[i] * grad[i];
            let mhat = self.m[i] / bc1;
            let vhat = self.v[i] / bc2;
            params[i] -= self.lr * mhat / (vhat.sqrt() + self.eps);
        }
    }
}

/// B independent GPs over the same inputs: one per output column, each with its own
/// hyperparameters and Adam state (the reference's batch of GPs, `batch_shape [B]`).
#[derive(Debug, Clone)]
pub struct MultiOutputGp {
    pub gps: Vec<ExactGp>,
    pub adams: Vec<Adam>,
    /// Where Adam steps every GP's hyperparameters.
    pub space: HyperSpace,
}

impl MultiOutputGp {
    /// `outputs` copies of `ExactGp::new(kernel)`, each with Adam at `lr`.
    pub fn new(kernel: Kernel, outputs: usize, lr: f64) -> Self {
        let gp = ExactGp::new(kernel);
        let adams = (0..outputs).map(|_| Adam::new(gp.num_params(), lr)).collect();
        Self { gps: vec![gp; outputs], adams, space: HyperSpace::Log }
    }

    pub fn outputs(&self) -> usize {
        self.gps.len()
    }

    pub fn dim(&self) -> usize {
        self.gps.first().map_or(0, |g| g.kernel.dim())
    }

    /// One Adam step for every GP on (X, Y[:, b]); `y` is `n × B`. A GP whose step fails keeps
    /// its parameters (the reference skips the GP step on any exception); its entry is the error.
    /// `parallel` runs the GPs on the rayon pool.
    pub fn adam_step(&mut self, x: MatRef<'_, f64>, y: MatRef<'_, f64>, parallel: bool) -> Vec<Result<f64, GpError>> {
        self.adam_step_per_output(&vec![x; self.outputs()], y, parallel)
    }

    /// [`Self::adam_step`] with GP b on inputs `xs[b]` of its own.
    pub fn adam_step_per_output(&mut self, xs: &[MatRef<'_, f64>], y: MatRef<'_, f64>, parallel: bool) -> Vec<Result<f64, GpError>> {
        assert_eq!(y.ncols(), self.outputs(), "one target column per output");
        assert_eq!(xs.len(), self.outputs(), "one input matrix per output");
        let space = self.space;
        let step = |((gp, adam), b): ((&mut ExactGp, &mut Adam), usize)| {
            let yb: Vec<f64> = (0..y.nrows()).map(|i| y[(i, b)]).collect();
            gp.adam_step(adam, space, xs[b], &yb)
        };
        if parallel {
            self.gps.par_iter_mut().zip(self.adams.par_iter_mut()).zip(0..xs.len()).map(step).collect()
        } else {
            self.gps.iter_mut().zip(self.adams.iter_mut()).zip(0..xs.len()).map(step).collect()
        }
    }

    /// Per-output MLLs.
    pub fn mll(&self, x: MatRef<'_, f64>, y: MatRef<'_, f64>) -> Vec<Result<f64, GpError>> {
        assert_eq!(y.ncols(), self.outputs());
        (0..self.outputs())
            .map(|b| {
                let yb: Vec<f64> = (0..y.nrows()).map(|i| y[(i, b)]).collect();
                self.gps[b].mll(x, &yb)
            })
            .collect()
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::gp::kernel::KernelKind;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64Mcg;

    /// Gaussian elimination with partial pivoting: solves A X = B, returns (X, log|det A|).
    pub(crate) fn dense_solve(a: &[Vec<f64>], b: &[Vec<f64>]) -> (Vec<Vec<f64>>, f64) {
        let n = a.len();
        let k = b[0].len();
        let mut m: Vec<Vec<f64>> = (0..n).map(|i| a[i].iter().chain(&b[i]).copied().collect()).collect();
        let mut logdet = 0.0;
        for c in 0..n {
            let p = (c..n).max_by(|&i, &j| m[i][c].abs().partial_cmp(&m[j][c].abs()).unwrap()).unwrap();
            m.swap(c, p);
            let piv = m[c][c];
            logdet += piv.abs().ln();
            for r in c + 1..n {
                let f = m[r][c] / piv;
                for j in c..n + k {
                    m[r][j] -= f * m[c][j];
                }
            }
        }
        let mut x = vec![vec![0.0; k]; n];
        for r in (0..n).rev() {
            for j in 0..k {
                let s: f64 = (r + 1..n).map(|c| m[r][c] * x[c][j]).sum();
                x[r][j] = (m[r][n + j] - s) / m[r][r];
            }
        }
        (x, logdet)
    }

    pub(crate) fn rows(x: MatRef<'_, f64>) -> Vec<Vec<f64>> {
        (0..x.nrows()).map(|i| (0..x.ncols()).map(|k| x[(i, k)]).collect()).collect()
    }

    pub(crate) fn toy_data(n: usize, d: usize, seed: u64) -> (Mat<f64>, Vec<f64>) {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let x: Mat<f64> = Mat::from_fn(n, d, |_, _| rng.random_range(-2.0..2.0));
        let y = (0..n).map(|i| (1.3 * x[(i, 0)]).sin() + 0.3 * (0..d).map(|k| x[(i, k)]).sum::<f64>() + 0.05 * rng.random_range(-1.0..1.0) + 0.4).collect();
        (x, y)
    }

    fn gp_with(kind: KernelKind, d: usize, seed: u64) -> ExactGp {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let k = Kernel::new(kind, d);
        let p: Vec<f64> = k.params().iter().map(|v| v + rng.random_range(-0.3..0.3)).collect();
        let mut gp = ExactGp::new(Kernel::with_params(kind, d, p));
        gp.mean = 0.2;
        gp.set_noise(0.05);
        gp
    }

    const KINDS: [KernelKind; 5] = [KernelKind::Rbf, KernelKind::Matern12, KernelKind::Matern32, KernelKind::Matern52, KernelKind::SpectralMixture { q: 2 }];

    #[test]
    fn mll_and_posterior_match_dense_reference() {
        for kind in KINDS {
            let (x, y) = toy_data(17, 3, 11);
            let gp = gp_with(kind, 3, 5);
            let xr = rows(x.as_ref());
            let n = xr.len();
            // K̂ from pairwise kernel values (validated against closed forms in kernel.rs).
            let khat: Vec<Vec<f64>> =
                (0..n).map(|i| (0..n).map(|j| gp.kernel.eval(&xr[i], &xr[j]) + if i == j { gp.noise() } else { 0.0 }).collect()).collect();
            let r: Vec<Vec<f64>> = y.iter().map(|v| vec![v - gp.mean]).collect();
            let (alpha, logdet) = dense_solve(&khat, &r);
            let quad: f64 = (0..n).map(|i| r[i][0] * alpha[i][0]).sum();
            let want = (-0.5 * quad - 0.5 * logdet - 0.5 * n as f64 * (2.0 * std::f64::consts::PI).ln()) / n as f64;
            let got = gp.mll(x.as_ref(), &y).unwrap();
            assert!((got - want).abs() < 1e-11 * (1.0 + want.abs()), "{kind:?}: mll {got} vs dense {want}");

            let xs = Mat::from_fn(6, 3, |i, k| 0.37 * i as f64 - 1.0 + 0.21 * k as f64);
            let xsr = rows(xs.as_ref());
            let post = gp.posterior(x.as_ref(), &y).unwrap();
            let (mean, var) = post.predict(xs.as_ref());
            for t in 0..6 {
                let kstar: Vec<f64> = (0..n).map(|i| gp.kernel.eval(&xr[i], &xsr[t])).collect();
                let m = gp.mean + (0..n).map(|i| kstar[i] * alpha[i][0]).sum::<f64>();
                let (v, _) = dense_solve(&khat, &kstar.iter().map(|v| vec![*v]).collect::<Vec<_>>());
                let s2 = gp.kernel.eval(&xsr[t], &xsr[t]) - (0..n).map(|i| kstar[i] * v[i][0]).sum::<f64>();
                assert!((mean[t] - m).abs() < 1e-10, "{kind:?}: mean {} vs {m}", mean[t]);
                assert!((var[t] - s2).abs() < 1e-10, "{kind:?}: var {} vs {s2}", var[t]);
            }
        }
    }

    #[test]
    fn mll_gradient_matches_finite_differences() {
        for kind in KINDS {
            let (x, y) = toy_data(20, 3, 12);
            let gp = gp_with(kind, 3, 6);
            let (_, grad) = gp.mll_grad(x.as_ref(), &y).unwrap();
            let p0 = gp.params();
            for j in 0..p0.len() {
                let h = 1e-5;
                let mut g2 = gp.clone();
                let mut p = p0.clone();
                p[j] += h;
                g2.set_params(&p);
                let fp = g2.mll(x.as_ref(), &y).unwrap();
                p[j] -= 2.0 * h;
                g2.set_params(&p);
                let fm = g2.mll(x.as_ref(), &y).unwrap();
                let fd = (fp - fm) / (2.0 * h);
                assert!((grad[j] - fd).abs() < 1e-7 * (1.0 + fd.abs()), "{kind:?} {}: analytic {} fd {fd}", gp.param_names()[j], grad[j]);
            }
        }
    }

    #[test]
    fn adam_matches_torch_update_rule() {
        // Two steps by hand: g1 = (0.5, -2), g2 = (0.1, 1), lr 0.01.
        let mut adam = Adam::new(2, 0.01);
        let mut p = vec![1.0, -1.0];
        adam.step(&mut p, &[0.5, -2.0]);
        // Step 1: m̂ = g, v̂ = g² → Δ = −lr·g/(|g| + ε).
        assert!((p[0] - (1.0 - 0.01 * 0.5 / (0.5 + 1e-8))).abs() < 1e-15);
        assert!((p[1] - (-1.0 + 0.01 * 2.0 / (2.0 + 1e-8))).abs() < 1e-15);
        let before = p.clone();
        adam.step(&mut p, &[0.1, 1.0]);
        for (i, (g1, g2)) in [(0.5f64, 0.1f64), (-2.0f64, 1.0f64)].into_iter().enumerate() {
            let m = (0.9 * 0.1 * g1 + 0.1 * g2) / (1.0 - 0.81);
            let v = (0.999 * 0.001 * g1 * g1 + 0.001 * g2 * g2) / (1.0 - 0.999f64 * 0.999);
            let want = before[i] - 0.01 * m / (v.sqrt() + 1e-8);
            assert!((p[i] - want).abs() < 1e-14, "param {i}: {} vs {want}", p[i]);
        }
        assert_eq!(adam.steps(), 2);
    }

    #[test]
    fn adam_steps_raise_the_mll() {
        let (x, y) = toy_data(64, 2, 13);
        let mut gp = ExactGp::new(Kernel::new(KernelKind::Rbf, 2));
        let mut adam = Adam::new(gp.num_params(), 0.05);
        let first = gp.mll(x.as_ref(), &y).unwrap();
        for _ in 0..150 {
            gp.adam_step(&mut adam, HyperSpace::Log, x.as_ref(), &y).unwrap();
        }
        let last = gp.mll(x.as_ref(), &y).unwrap();
        assert!(last > first + 0.3, "mll {first} -> {last}");
        assert!(gp.noise() < 0.1, "noise should fall toward the data's 0.05/√3 level, got {}", gp.noise());
    }

    #[test]
    fn softplus_steps_are_torchs_adam_on_gpytorchs_raw_parameters() {
        // GPyTorch's parameters of the same GP: raw = softplus⁻¹(θ) for the output scale,
        // lengthscales and noise − 1e-4, the mean as it is; torch's Adam steps them on the
        // gradient of −MLL with respect to raw (by the chain rule through θ = softplus(raw)).
        let (x, y) = toy_data(24, 2, 21);
        let mut gp = gp_with(KernelKind::Matern32, 2, 8);
        let mean = gp.kernel.num_params();
        let sp = |r: f64| (1.0 + r.exp()).ln();
        let mut raw: Vec<f64> = gp.params().iter().enumerate().map(|(i, &v)| if i == mean { v } else { v.exp().exp_m1().ln() }).collect();
        let mut adam = Adam::new(gp.num_params(), 0.05);
        let mut torch = Adam::new(gp.num_params(), 0.05);
        for _ in 0..3 {
            let (_, grad) = gp.mll_grad(x.as_ref(), &y).unwrap();
            // ∂MLL/∂raw = ∂MLL/∂log θ · (dθ/draw) / θ with dθ/draw = e^raw / (1 + e^raw).
            let neg: Vec<f64> =
                grad.iter().zip(&raw).enumerate().map(|(i, (g, &r))| if i == mean { -g } else { -g * (r.exp() / (1.0 + r.exp())) / sp(r) }).collect();
            torch.step(&mut raw, &neg);
            gp.adam_step(&mut adam, HyperSpace::Softplus, x.as_ref(), &y).unwrap();
            for (i, (&p, &r)) in gp.params().iter().zip(&raw).enumerate() {
                let want = if i == mean { r } else { sp(r).ln() };
                assert!((p - want).abs() < 1e-12, "{}: {p} vs {want}", gp.param_names()[i]);
            }
        }
        // The two coordinates give different steps from the same start (not a relabelling).
        let mut logs = gp_with(KernelKind::Matern32, 2, 8);
        logs.adam_step(&mut Adam::new(logs.num_params(), 0.05), HyperSpace::Log, x.as_ref(), &y).unwrap();
        let mut soft = gp_with(KernelKind::Matern32, 2, 8);
        soft.adam_step(&mut Adam::new(soft.num_params(), 0.05), HyperSpace::Softplus, x.as_ref(), &y).unwrap();
        assert!((logs.params()[1] - soft.params()[1]).abs() > 1e-3, "{:?} vs {:?}", logs.params(), soft.params());
        // Far out on either side the transforms stay finite and invert each other.
        for theta in [1e-30, 1e-8, 0.693, 5.0, 800.0] {
            assert!((softplus(inverse_softplus(theta)) / theta - 1.0).abs() < 1e-12, "θ = {theta}");
        }
    }

    #[test]
    fn non_finite_inputs_are_errors_not_nan() {
        let (mut x, mut y) = toy_data(10, 2, 14);
        let gp = ExactGp::new(Kernel::new(KernelKind::Matern32, 2));
        y[3] = f64::NAN;
        assert_eq!(gp.mll(x.as_ref(), &y).unwrap_err(), GpError::NonFinite("GP targets"));
        y[3] = 0.0;
        x[(4, 1)] = f64::INFINITY;
        assert_eq!(gp.mll_grad(x.as_ref(), &y).unwrap_err(), GpError::NonFinite("GP inputs"));
        x[(4, 1)] = 0.0;
        let mut bad = gp.clone();
        bad.mean = f64::NAN;
        assert!(bad.posterior(x.as_ref(), &y).is_err());
        // An output scale that overflows the kernel: K has +∞ entries → error, parameters kept.
        let mut huge = gp.clone();
        let mut p = huge.params();
        p[0] = 800.0;
        huge.set_params(&p);
        let mut adam = Adam::new(huge.num_params(), 0.1);
        let before = huge.params();
        assert!(huge.adam_step(&mut adam, HyperSpace::Log, x.as_ref(), &y).is_err());
        assert_eq!(huge.params(), before);
        assert!(gp.mll(x.as_ref().subrows(0, 0), &[]).is_err());
    }

    #[test]
    fn multi_output_steps_each_gp_independently() {
        let (x, y0) = toy_data(30, 2, 15);
        let y = Mat::from_fn(30, 3, |i, b| y0[i] * (b as f64 + 1.0) - b as f64);
        let mut multi = MultiOutputGp::new(Kernel::new(KernelKind::Rbf, 2), 3, 0.01);
        let mut singles: Vec<(ExactGp, Adam)> = (0..3).map(|_| (ExactGp::new(Kernel::new(KernelKind::Rbf, 2)), Adam::new(5, 0.01))).collect();
        for step in 0..5 {
            let res = multi.adam_step(x.as_ref(), y.as_ref(), step % 2 == 1);
            for (b, (gp, adam)) in singles.iter_mut().enumerate() {
                let yb: Vec<f64> = (0..30).map(|i| y[(i, b)]).collect();
                let m = gp.adam_step(adam, HyperSpace::Log, x.as_ref(), &yb).unwrap();
                assert_eq!(res[b].as_ref().unwrap(), &m);
                assert_eq!(gp.params(), multi.gps[b].params());
            }
        }
        // The outputs got different hyperparameters.
        assert_ne!(multi.gps[0].params(), multi.gps[2].params());
    }
}
