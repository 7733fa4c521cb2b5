//! Covariance functions with ARD and an output scale; hyperparameters are held as logs.
//!
//! Parameter vector layout (`Kernel::params`, all natural logs):
//! - RBF / Matérn: `[log σ², log ℓ_0, …, log ℓ_{d−1}]`, k = σ² f(r), r² = Σ_k ((x_k − x'_k)/ℓ_k)².
//!   σ² is GPyTorch's ScaleKernel `outputscale` (a variance), ℓ its ARD `lengthscale`.
//! - Spectral mixture, Q components: `[log σ², log w_0..w_{Q−1}, log μ_{q,k} (Q·d, q-major),
//!   log s_{q,k} (Q·d, q-major)]` with, as GPyTorch's `SpectralMixtureKernel` (wrapped in a
//!   ScaleKernel, as the reference does),
//!   k(x, x') = σ² ∏_k Σ_q w_q exp(−2π² τ_k² s_{q,k}²) cos(2π τ_k μ_{q,k}),  τ = x − x'.
//!   `s` is GPyTorch's `mixture_scales`: the spectral standard deviation, variance v = s².
//!   (GPyTorch takes the product over dimensions of 1-D mixtures, not the sum over components
//!   of d-dimensional products of Wilson & Adams; we match GPyTorch.)
//!
//! Logs rather than GPyTorch's softplus: positivity without clamps, and the gradient with
//! respect to log θ is θ ∂/∂θ, which keeps Adam's step scale-free across hyperparameters.
//!
//! Inputs are the rows of column-major `n × d` matrices. The fast paths first divide each
//! input column by its lengthscale ([`Kernel::prepare`]) so that every kernel column is a
//! unit-stride loop over points (see `crate::simd::double`).

use std::f64::consts::PI;
use std::ops::Range;

use faer::{Mat, MatRef};

use crate::simd::double::{matern_from_r2, scaled_exp, sqdist_to_4_points, sqdist_to_point};
use crate::simd::multiversion;

/// Which covariance function.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KernelKind {
    Rbf,
    /// Matérn ν = 1/2 (exponential).
    Matern12,
    /// Matérn ν = 3/2 (the reference's "Matern").
    Matern32,
    Matern52,
    /// Spectral mixture with `q` components.
    SpectralMixture {
        q: usize,
    },
}

impl KernelKind {
    fn is_stationary_ard(self) -> bool {
        !matches!(self, KernelKind::SpectralMixture { .. })
    }

    /// Parses "rbf", "matern12" / "matern-1/2", "matern32" / "matern", "matern52", "sm" / "sm4".
    /// `None` for an unknown name or a spectral mixture of more than [`MAX_SM_COMPONENTS`].
    pub fn parse(s: &str) -> Option<Self> {
        let s = s.to_ascii_lowercase().replace(['-', '_', '/', '.'], "");
        Some(match s.as_str() {
            "rbf" | "se" => KernelKind::Rbf,
            "matern12" | "matern05" => KernelKind::Matern12,
            "matern" | "matern32" | "matern15" => KernelKind::Matern32,
            "matern52" | "matern25" => KernelKind::Matern52,
            "sm" => KernelKind::SpectralMixture { q: 4 },
            other => {
                let q = other.strip_prefix("sm")?.parse().ok()?;
                if !(1..=MAX_SM_COMPONENTS).contains(&q) {
                    return None;
                }
                KernelKind::SpectralMixture { q }
            }
        })
    }
}

/// Most components of a spectral-mixture kernel (`sm<Q>`): each adds 2d + 1 parameters per
/// output and a term to every kernel entry, so Q is bounded like every other size.
pub const MAX_SM_COMPONENTS: usize = 16;

/// A kernel and its log-hyperparameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Kernel {
    kind: KernelKind,
    dim: usize,
    params: Vec<f64>,
}

/// Inputs pre-scaled for one kernel's fast paths: column-major `n × d`, no padding.
///
/// Stationary kernels store x_k / ℓ_k, so it is only valid for the lengthscales it was
/// prepared with; the spectral mixture stores x unchanged.
#[derive(Debug, Clone)]
pub struct Prepared {
    pub n: usize,
    pub d: usize,
    pub data: Vec<f64>,
}

impl Prepared {
    fn point_into(&self, i: usize, out: &mut [f64]) {
        for (k, o) in out.iter_mut().enumerate() {
            *o = self.data[k * self.n + i];
        }
    }
}

/// softplus(0) = ln 2: GPyTorch's initial lengthscale and outputscale.
const GPYTORCH_INIT: f64 = std::f64::consts::LN_2;

impl Kernel {
    /// GPyTorch's defaults for RBF/Matérn: lengthscale = outputscale = softplus(0) ≈ 0.693.
    ///
    /// For the spectral mixture, GPyTorch's default sets every component identical
    /// (raw parameters all zero), and identical components receive identical gradients, so
    /// they never separate. We break the symmetry deterministically instead: w_q = 1/Q (so
    /// k(x, x) = σ²), means μ_{q,k} = 0.1 (q+1), scales s_{q,k} = 1/(2π·0.693) (each
    /// component's envelope then has the stationary kernels' initial lengthscale).
    pub fn new(kind: KernelKind, dim: usize) -> Self {
        assert!(dim > 0, "kernel input dimension must be positive");
        let log_init = GPYTORCH_INIT.ln();
        let params = match kind {
            KernelKind::SpectralMixture { q } => {
                assert!(q > 0, "spectral mixture needs at least one component");
                let mut p = vec![log_init];
                p.extend(std::iter::repeat_n(-(q as f64).ln(), q));
                for qi in 0..q {
                    p.extend(std::iter::repeat_n((0.1 * (qi + 1) as f64).ln(), dim));
                }
                let s0 = 1.0 / (2.0 * PI * GPYTORCH_INIT);
                p.extend(std::iter::repeat_n(s0.ln(), q * dim));
                p
            }
            _ => vec![log_init; dim + 1],
        };
        Self { kind, dim, params }
    }

    /// A kernel with the given log-parameters (layout in the module docs).
    pub fn with_params(kind: KernelKind, dim: usize, params: Vec<f64>) -> Self {
        let mut k = Self::new(kind, dim);
        k.set_params(&params);
        k
    }

    pub fn kind(&self) -> KernelKind {
        self.kind
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn num_params(&self) -> usize {
        self.params.len()
    }

    /// The log-parameters.
    pub fn params(&self) -> &[f64] {
        &self.params
    }

    pub fn set_params(&mut self, params: &[f64]) {
        assert_eq!(params.len(), self.params.len(), "kernel parameter count");
        self.params.copy_from_slice(params);
    }

    /// Human-readable names, in parameter order (for logs and status).
    pub fn param_names(&self) -> Vec<String> {
        let mut names = vec!["log_outputscale".to_string()];
        match self.kind {
            KernelKind::SpectralMixture { q } => {
                names.extend((0..q).map(|i| format!("log_weight[{i}]")));
                for what in ["log_mean", "log_scale"] {
                    for qi in 0..q {
                        names.extend((0..self.dim).map(|k| format!("{what}[{qi},{k}]")));
                    }
                }
            }
            _ => names.extend((0..self.dim).map(|k| format!("log_lengthscale[{k}]"))),
        }
        names
    }

    /// σ².
    pub fn outputscale(&self) -> f64 {
        self.params[0].exp()
    }

    /// ARD lengthscales (RBF/Matérn); `None` for the spectral mixture.
    pub fn lengthscales(&self) -> Option<Vec<f64>> {
        self.kind.is_stationary_ard().then(|| self.params[1..].iter().map(|v| v.exp()).collect())
    }

    fn sm_q(&self) -> usize {
        match self.kind {
            KernelKind::SpectralMixture { q } => q,
            _ => 0,
        }
    }

    fn sm_weight(&self, q: usize) -> f64 {
        self.params[1 + q].exp()
    }

    fn sm_mean(&self, q: usize, k: usize) -> f64 {
        self.params[1 + self.sm_q() + q * self.dim + k].exp()
    }

    fn sm_scale(&self, q: usize, k: usize) -> f64 {
        let nq = self.sm_q();
        self.params[1 + nq + nq * self.dim + q * self.dim + k].exp()
    }

    /// Per-dimension distances that count as "one lengthscale", for farthest-point sampling on
    /// scaled inputs: ℓ_k for RBF/Matérn; for the spectral mixture the envelope's lengthscale
    /// 1/(2π s̄_k) with s̄_k² the weight-averaged s_{q,k}².
    pub fn input_scales(&self) -> Vec<f64> {
        match self.kind {
            KernelKind::SpectralMixture { q } => {
                let wsum: f64 = (0..q).map(|i| self.sm_weight(i)).sum();
                (0..self.dim)
                    .map(|k| {
                        let s2: f64 = (0..q).map(|i| self.sm_weight(i) * self.sm_scale(i, k).powi(2)).sum::<f64>() / wsum;
                        1.0 / (2.0 * PI * s2.sqrt())
                    })
                    .collect()
            }
            _ => self.lengthscales().unwrap(),
        }
    }

    /// k(x, x), the same for every x (all these kernels are stationary): σ² for RBF/Matérn,
    /// σ² (Σ_q w_q)^d for the spectral mixture.
    pub fn diag_value(&self) -> f64 {
        match self.kind {
            KernelKind::SpectralMixture { q } => {
                let w: f64 = (0..q).map(|i| self.sm_weight(i)).sum();
                self.outputscale() * w.powi(self.dim as i32)
            }
            _ => self.outputscale(),
        }
    }

    /// The diagonal of K(X, X).
    pub fn diag(&self, x: MatRef<'_, f64>) -> Vec<f64> {
        assert_eq!(x.ncols(), self.dim);
        vec![self.diag_value(); x.nrows()]
    }

    /// k(a, b) for two points.
    pub fn eval(&self, a: &[f64], b: &[f64]) -> f64 {
        let mut g = vec![0.0; self.num_params()];
        self.eval_grad(a, b, &mut g)
    }

    /// k(a, b), and `grad[j] = ∂k(a, b)/∂ log θ_j`.
    pub fn eval_grad(&self, a: &[f64], b: &[f64], grad: &mut [f64]) -> f64 {
        assert_eq!(a.len(), self.dim);
        assert_eq!(b.len(), self.dim);
        assert_eq!(grad.len(), self.num_params());
        let s2 = self.outputscale();
        match self.kind {
            KernelKind::SpectralMixture { q } => self.sm_eval_grad(q, a, b, grad, None),
            kind => {
                // u_k = τ_k / ℓ_k; ∂r²/∂log ℓ_k = −2 u_k².
                let mut r2 = 0.0;
                for k in 0..self.dim {
                    let u = (a[k] - b[k]) / self.params[1 + k].exp();
                    grad[1 + k] = u * u;
                    r2 += u * u;
                }
                let (value, h) = stationary_value_and_h(kind, s2, r2);
                grad[0] = value;
                for g in grad[1..].iter_mut() {
                    *g *= h;
                }
                value
            }
        }
    }

    /// The spectral mixture's value and log-parameter gradient; with `dtau`, also
    /// `dtau[k] = ∂k(a, b)/∂τ_k` (τ = a − b).
    fn sm_eval_grad(&self, q: usize, a: &[f64], b: &[f64], grad: &mut [f64], dtau: Option<&mut [f64]>) -> f64 {
        let d = self.dim;
        let s2 = self.outputscale();
        grad.fill(0.0);
        // Per dimension k: F_k = Σ_q w_q E_qk C_qk; t_qk = w_q E_qk C_qk.
        let mut f = vec![0.0; d];
        let mut t = vec![0.0; q * d];
        let mut ws = vec![0.0; q * d]; // w_q E_qk (−sin) for the mean gradient
        for k in 0..d {
            let tau = a[k] - b[k];
            let mut fk = 0.0;
            for qi in 0..q {
                let e = (-2.0 * PI * PI * tau * tau * self.sm_scale(qi, k).powi(2)).exp();
                let (s, c) = (2.0 * PI * tau * self.sm_mean(qi, k)).sin_cos();
                let w = self.sm_weight(qi);
                t[qi * d + k] = w * e * c;
                ws[qi * d + k] = -w * e * s;
                fk += w * e * c;
            }
            f[k] = fk;
        }
        // P_k = ∏_{k'≠k} F_k' from prefix and suffix products: dividing the full product by
        // F_k would be 0/0 wherever a cosine makes some F_k vanish.
        let mut prefix = vec![1.0; d + 1];
        for k in 0..d {
            prefix[k + 1] = prefix[k] * f[k];
        }
        let mut suffix = 1.0;
        let mut p = vec![0.0; d];
        for k in (0..d).rev() {
            p[k] = prefix[k] * suffix;
            suffix *= f[k];
        }
        let value = s2 * prefix[d];
        grad[0] = value;
        let mean_off = 1 + q;
        let scale_off = 1 + q + q * d;
        for k in 0..d {
            let tau = a[k] - b[k];
            let pk = s2 * p[k];
            for qi in 0..q {
                let tq = t[qi * d + k];
                grad[1 + qi] += pk * tq;
                // ∂/∂log μ: ∂cos(2πτμ)/∂μ · μ = −sin(2πτμ) 2πτμ.
                grad[mean_off + qi * d + k] = pk * ws[qi * d + k] * 2.0 * PI * tau * self.sm_mean(qi, k);
                // ∂/∂log s: ∂exp(−2π²τ²s²)/∂s · s = −4π²τ²s² exp(..).
                grad[scale_off + qi * d + k] = pk * tq * (-4.0 * PI * PI * tau * tau * self.sm_scale(qi, k).powi(2));
            }
        }
        if let Some(dtau) = dtau {
            // ∂F_k/∂τ_k = Σ_q w_q E_qk (−4π²τ s²_qk C_qk − 2πμ_qk sin(2πτμ_qk)).
            for (k, dt) in dtau.iter_mut().enumerate() {
                let tau = a[k] - b[k];
                let df: f64 = (0..q)
                    .map(|qi| t[qi * d + k] * (-4.0 * PI * PI * tau * self.sm_scale(qi, k).powi(2)) + ws[qi * d + k] * 2.0 * PI * self.sm_mean(qi, k))
                    .sum();
                *dt = s2 * p[k] * df;
            }
        }
        value
    }

    /// Inputs prepared for [`Kernel::cross_prepared`] / [`Kernel::column_prepared`].
    pub fn prepare(&self, x: MatRef<'_, f64>) -> Prepared {
        assert_eq!(x.ncols(), self.dim, "input dimension");
        let n = x.nrows();
        let mut data = vec![0.0; n * self.dim];
        let inv: Vec<f64> = match self.kind {
            KernelKind::SpectralMixture { .. } => vec![1.0; self.dim],
            _ => self.params[1..].iter().map(|l| (-l).exp()).collect(),
        };
        for k in 0..self.dim {
            for i in 0..n {
                data[k * n + i] = x[(i, k)] * inv[k];
            }
        }
        Prepared { n, d: self.dim, data }
    }

    /// K(X, Z), `n × m`.
    pub fn cross(&self, x: MatRef<'_, f64>, z: MatRef<'_, f64>) -> Mat<f64> {
        let xp = self.prepare(x);
        let zp = self.prepare(z);
        let mut out = Mat::zeros(x.nrows(), z.nrows());
        self.cross_prepared(&xp, 0..xp.n, &zp, &mut out);
        out
    }

    /// K(X, X), `n × n`, exactly symmetric with exact diagonal.
    pub fn gram(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        let xp = self.prepare(x);
        let mut out = Mat::zeros(x.nrows(), x.nrows());
        self.cross_prepared(&xp, 0..xp.n, &xp, &mut out);
        out
    }

    /// `out = K(X[rows], Z)`; `out` must be `rows.len() × Z.n`.
    pub fn cross_prepared(&self, x: &Prepared, rows: Range<usize>, z: &Prepared, out: &mut Mat<f64>) {
        self.cross_prepared_impl(x, rows, z, out, true)
    }

    /// `transform == false` (RBF/Matérn only) stops at the scaled squared distances.
    fn cross_prepared_impl(&self, x: &Prepared, rows: Range<usize>, z: &Prepared, out: &mut Mat<f64>, transform: bool) {
        assert!(transform || self.kind.is_stationary_ard());
        assert!(rows.end <= x.n && x.d == self.dim && z.d == self.dim);
        assert_eq!((out.nrows(), out.ncols()), (rows.len(), z.n), "cross-covariance block shape");
        let mut zj = vec![0.0; self.dim];
        let mut j = 0;
        if self.kind.is_stationary_ard() {
            // Four columns at a time (see `sqdist_to_4_points`).
            let len = rows.len();
            let mut z4 = vec![0.0; 4 * self.dim];
            let mut buf = vec![0.0; 4 * len];
            while j + 4 <= z.n {
                for c in 0..4 {
                    for k in 0..self.dim {
                        z4[4 * k + c] = z.data[k * z.n + j + c];
                    }
                }
                sqdist_to_4_points(&x.data[rows.start..], x.n, &z4, &mut buf);
                if transform {
                    self.stationary_from_r2(&mut buf);
                }
                for c in 0..4 {
                    out.col_as_slice_mut(j + c).copy_from_slice(&buf[c * len..(c + 1) * len]);
                }
                j += 4;
            }
        }
        while j < z.n {
            z.point_into(j, &mut zj);
            if transform {
                self.column_of(x, rows.clone(), &zj, out.col_as_slice_mut(j));
            } else {
                sqdist_to_point(&x.data[rows.start..], x.n, &zj, out.col_as_slice_mut(j));
            }
            j += 1;
        }
    }

    /// In place r² → k(r²) for RBF/Matérn.
    fn stationary_from_r2(&self, v: &mut [f64]) {
        let s2 = self.outputscale();
        match self.kind {
            KernelKind::Rbf => scaled_exp(v, -0.5, s2),
            KernelKind::Matern12 => matern_from_r2(v, 0, s2),
            KernelKind::Matern32 => matern_from_r2(v, 1, s2),
            KernelKind::Matern52 => matern_from_r2(v, 2, s2),
            KernelKind::SpectralMixture { .. } => unreachable!("not a function of r²"),
        }
    }

    /// `out[i] = k(x_i, z_j)` for all rows of `x`: one kernel column, computed on demand
    /// (pivoted Cholesky). `x` and `z` must be prepared by this kernel.
    pub fn column_prepared(&self, x: &Prepared, z: &Prepared, j: usize, out: &mut [f64]) {
        assert_eq!(out.len(), x.n);
        let mut zj = vec![0.0; self.dim];
        z.point_into(j, &mut zj);
        self.column_of(x, 0..x.n, &zj, out);
    }

    /// Kernel values between the prepared rows `rows` of `x` and one prepared point `zj`.
    fn column_of(&self, x: &Prepared, rows: Range<usize>, zj: &[f64], out: &mut [f64]) {
        match self.kind {
            KernelKind::SpectralMixture { q } => {
                // Hyperparameters unpacked once per column, not per pair.
                let w: Vec<f64> = (0..q).map(|i| self.sm_weight(i)).collect();
                let mu: Vec<f64> = (0..q * self.dim).map(|i| 2.0 * PI * self.sm_mean(i / self.dim, i % self.dim)).collect();
                let sc: Vec<f64> = (0..q * self.dim).map(|i| -2.0 * PI * PI * self.sm_scale(i / self.dim, i % self.dim).powi(2)).collect();
                let s2 = self.outputscale();
                for (o, i) in out.iter_mut().zip(rows) {
                    let mut prod = s2;
                    for (k, &zk) in zj.iter().enumerate() {
                        let tau = x.data[k * x.n + i] - zk;
                        let mut f = 0.0;
                        for qi in 0..q {
                            let j = qi * self.dim + k;
                            f += w[qi] * (sc[j] * tau * tau).exp() * (mu[j] * tau).cos();
                        }
                        prod *= f;
                    }
                    *o = prod;
                }
            }
            _ => {
                sqdist_to_point(&x.data[rows.start..], x.n, zj, out);
                self.stationary_from_r2(out);
            }
        }
    }

    /// ∂K(X, X)/∂ log θ_j for every parameter j, each `n × n` (for tests and small problems;
    /// the MLL uses [`Kernel::gram_grad_dot`], which never materialises them).
    pub fn gram_grads(&self, x: MatRef<'_, f64>) -> Vec<Mat<f64>> {
        let n = x.nrows();
        let p = self.num_params();
        let rows = rows_of(x);
        let mut out: Vec<Mat<f64>> = (0..p).map(|_| Mat::zeros(n, n)).collect();
        let mut g = vec![0.0; p];
        for b in 0..n {
            for a in b..n {
                self.eval_grad(&rows[a], &rows[b], &mut g);
                for (m, &gv) in out.iter_mut().zip(&g) {
                    m[(a, b)] = gv;
                    m[(b, a)] = gv;
                }
            }
        }
        out
    }

    /// `g_j = Σ_{a,b} W_ab ∂K(X, X)_ab / ∂ log θ_j` for any `W` (n × n).
    ///
    /// With W = ααᵀ − K̂⁻¹ this is twice the MLL gradient of eq. 2.3.6. No n × n × P tensor is
    /// formed. See [`Kernel::gram_grad_dot_with`] to reuse a K(X, X) already computed.
    pub fn gram_grad_dot(&self, x: MatRef<'_, f64>, w: MatRef<'_, f64>) -> Vec<f64> {
        let (k, r2) = self.gram_with_r2(x);
        self.gram_grad_dot_with(x, &k, r2.as_ref(), w)
    }

    /// K(X, X) and, for RBF/Matérn, the scaled squared distances r² it was computed from
    /// (what [`Kernel::gram_grad_dot_with`] needs besides K).
    pub fn gram_with_r2(&self, x: MatRef<'_, f64>) -> (Mat<f64>, Option<Mat<f64>>) {
        if !self.kind.is_stationary_ard() {
            return (self.gram(x), None);
        }
        let xp = self.prepare(x);
        let n = xp.n;
        let mut r2 = Mat::zeros(n, n);
        self.cross_prepared_impl(&xp, 0..n, &xp, &mut r2, false);
        let mut k = r2.clone();
        for j in 0..n {
            self.stationary_from_r2(k.col_as_slice_mut(j));
        }
        (k, Some(r2))
    }

    /// [`Kernel::gram_grad_dot`] given `k = K(X, X)` and `r2` from [`Kernel::gram_with_r2`].
    ///
    /// RBF/Matérn, O(n² d): ∂K_ab/∂log σ² = K_ab and ∂K_ab/∂log ℓ_k = h_ab u²_abk with
    /// u_abk = (x_ak − x_bk)/ℓ_k and h from K and r alone (no second exp, see
    /// `stationary_value_and_h`). With M = W∘H, row/column sums s_r, s_c and lengthscale-scaled,
    /// per-dimension centred inputs x̃:
    ///   Σ_ab M_ab (x̃_ak − x̃_bk)² = Σ_a x̃_ak² (s_r + s_c)_a − 2 Σ_a x̃_ak (M x̃)_ak,
    /// one n × n by n × d product instead of n² d scalar terms. Centring (which leaves the
    /// differences unchanged) keeps the expansion's cancellation at the size of the spread of
    /// the inputs rather than of their offset. Spectral mixture: pairwise, O(n² d Q).
    pub fn gram_grad_dot_with(&self, x: MatRef<'_, f64>, k: &Mat<f64>, r2: Option<&Mat<f64>>, w: MatRef<'_, f64>) -> Vec<f64> {
        self.grad_dots(x, k, r2, w, false).0
    }

    /// [`Kernel::gram_grad_dot_with`] and, for a symmetric `W`, `G_ck = Σ_{a,b} W_ab ∂K_ab/∂x_ck`
    /// (`n × d`): what deep kernel learning back-propagates into the inputs.
    ///
    /// RBF/Matérn: ∂K_ab/∂x_ak = −H_ab (x_ak − x_bk)/ℓ_k² with the same H as the lengthscale
    /// gradient, so G_ck = −(1/ℓ_k)(x̃_ck S_c − 2 (M x̃)_ck) from the same M, S and M x̃.
    pub fn gram_grad_dot_inputs(&self, x: MatRef<'_, f64>, k: &Mat<f64>, r2: Option<&Mat<f64>>, w: MatRef<'_, f64>) -> (Vec<f64>, Mat<f64>) {
        let (g, gx) = self.grad_dots(x, k, r2, w, true);
        (g, gx.expect("input gradient requested"))
    }

    fn grad_dots(&self, x: MatRef<'_, f64>, k: &Mat<f64>, r2: Option<&Mat<f64>>, w: MatRef<'_, f64>, inputs: bool) -> (Vec<f64>, Option<Mat<f64>>) {
        let n = x.nrows();
        assert_eq!((w.nrows(), w.ncols()), (n, n), "W must be n × n");
        assert_eq!((k.nrows(), k.ncols()), (n, n), "K must be n × n");
        let p = self.num_params();
        let mut g = vec![0.0; p];
        let Some(r2) = r2.filter(|_| self.kind.is_stationary_ard()) else {
            assert!(!self.kind.is_stationary_ard(), "RBF/Matérn need r²");
            let rows = rows_of(x);
            let mut gab = vec![0.0; p];
            let mut dtau = vec![0.0; self.dim];
            let mut gx = inputs.then(|| Mat::<f64>::zeros(n, self.dim));
            let q = self.sm_q();
            for b in 0..n {
                for a in b..n {
                    // Off-diagonal pairs stand for (a, b) and (b, a).
                    let wab = if a == b { w[(a, b)] } else { w[(a, b)] + w[(b, a)] };
                    match gx.as_mut() {
                        Some(gx) if a != b => {
                            self.sm_eval_grad(q, &rows[a], &rows[b], &mut gab, Some(&mut dtau));
                            for (kk, &dt) in dtau.iter().enumerate() {
                                gx[(a, kk)] += wab * dt;
                                gx[(b, kk)] -= wab * dt;
                            }
                        }
                        _ => {
                            self.eval_grad(&rows[a], &rows[b], &mut gab);
                        }
                    }
                    for (gj, v) in g.iter_mut().zip(&gab) {
                        *gj += wab * v;
                    }
                }
            }
            return (g, gx);
        };
        let code = match self.kind {
            KernelKind::Rbf => 3,
            KernelKind::Matern12 => 0,
            KernelKind::Matern32 => 1,
            _ => 2,
        };
        let mut m = Mat::<f64>::zeros(n, n);
        let mut wcol = vec![0.0; n];
        let mut g0 = 0.0;
        for b in 0..n {
            for (a, v) in wcol.iter_mut().enumerate() {
                *v = w[(a, b)];
            }
            stationary_grad_column(code, k.col_as_slice(b), r2.col_as_slice(b), &wcol, m.col_as_slice_mut(b), &mut g0);
        }
        g[0] = g0;
        // x̃: scaled and centred per dimension.
        let mut xc = Mat::<f64>::zeros(n, self.dim);
        for kk in 0..self.dim {
            let inv = (-self.params[1 + kk]).exp();
            let mean = (0..n).map(|i| x[(i, kk)]).sum::<f64>() / n as f64;
            for i in 0..n {
                xc[(i, kk)] = (x[(i, kk)] - mean) * inv;
            }
        }
        let mut mx = Mat::<f64>::zeros(n, self.dim);
        faer::linalg::matmul::matmul(mx.as_mut(), faer::Accum::Replace, m.as_ref(), xc.as_ref(), 1.0, faer::Par::Seq);
        crate::simd::clear_upper_state();
        let mut sums = vec![0.0; n];
        for b in 0..n {
            let col = m.col_as_slice(b);
            sums[b] += col.iter().sum::<f64>();
            for (s, &v) in sums.iter_mut().zip(col) {
                *s += v;
            }
        }
        for kk in 0..self.dim {
            let xk = xc.col_as_slice(kk);
            let mk = mx.col_as_slice(kk);
            g[1 + kk] = (0..n).map(|a| xk[a] * (xk[a] * sums[a] - 2.0 * mk[a])).sum();
        }
        let gx = inputs.then(|| {
            Mat::from_fn(n, self.dim, |c, kk| {
                let inv = (-self.params[1 + kk]).exp();
                -inv * (xc[(c, kk)] * sums[c] - 2.0 * mx[(c, kk)])
            })
        });
        (g, gx)
    }
}

fn rows_of(x: MatRef<'_, f64>) -> Vec<Vec<f64>> {
    (0..x.nrows()).map(|i| (0..x.ncols()).map(|k| x[(i, k)]).collect()).collect()
}

/// (k, h) at scaled squared distance r², where ∂k/∂log ℓ_k = h·u_k².
///
/// RBF: h = k. Matérn: k = σ² f(r), ∂r/∂log ℓ_k = −u_k²/r, so h = −σ² f'(r)/r:
/// ν=3/2: h = 3σ² e^{−√3 r}; ν=5/2: h = (5/3)σ²(1+√5 r)e^{−√5 r}; both finite at r = 0.
/// ν=1/2: h = σ² e^{−r}/r, singular at r = 0, where the kernel has a kink; but u_k² ≤ r², so
/// h·u_k² ≤ σ² r → 0 and we define h(0) = 0 (every u_k is 0 there anyway).
#[inline(always)]
fn stationary_value_and_h(kind: KernelKind, s2: f64, r2: f64) -> (f64, f64) {
    match kind {
        KernelKind::Rbf => {
            let k = s2 * (-0.5 * r2).exp();
            (k, k)
        }
        KernelKind::Matern12 => {
            let r = r2.sqrt();
            let e = s2 * (-r).exp();
            (e, if r > 0.0 { e / r } else { 0.0 })
        }
        KernelKind::Matern32 => {
            let sr = 3f64.sqrt() * r2.sqrt();
            let e = s2 * (-sr).exp();
            ((1.0 + sr) * e, 3.0 * e)
        }
        KernelKind::Matern52 => {
            let sr = 5f64.sqrt() * r2.sqrt();
            let e = s2 * (-sr).exp();
            ((1.0 + sr + (5.0 / 3.0) * r2) * e, (5.0 / 3.0) * (1.0 + sr) * e)
        }
        KernelKind::SpectralMixture { .. } => unreachable!(),
    }
}

multiversion! {
    /// Column b of M = W∘H from K and r² (see `stationary_value_and_h`), and g0 += Σ_a W_ab K_ab.
    /// `code`: 0/1/2 Matérn ν = 1/2, 3/2, 5/2; 3 RBF. H without a second exp:
    /// RBF H = K; ν=½ H = K/r; ν=3/2 H = 3K/(1+√3r); ν=5/2 H = (5/3)K(1+√5r)/(1+√5r+5r²/3).
    ///
    /// The sum runs in 8 lanes: one scalar accumulator is a serial chain that LLVM may not
    /// reorder (no fast-math) and that kept such loops scalar.
    fn stationary_grad_column(code: u8, k: &[f64], r2: &[f64], w: &[f64], m: &mut [f64], g0: &mut f64) {
        let n = k.len();
        let (k, r2, w, m) = (&k[..n], &r2[..n], &w[..n], &mut m[..n]);
        match code {
            3 => {
                for i in 0..n {
                    m[i] = w[i] * k[i];
                }
            }
            0 => {
                for i in 0..n {
                    let r = r2[i].sqrt();
                    // r = 0 only for coincident points, where every u_k² is 0 as well; the
                    // select drops the 0/0.
                    let h = k[i] / r;
                    m[i] = if r > 0.0 { w[i] * h } else { 0.0 };
                }
            }
            1 => {
                for i in 0..n {
                    let sr = 1.732_050_807_568_877_2 * r2[i].sqrt();
                    m[i] = w[i] * 3.0 * k[i] / (1.0 + sr);
                }
            }
            _ => {
                for i in 0..n {
                    let sr = 2.236_067_977_499_79 * r2[i].sqrt();
                    m[i] = w[i] * (5.0 / 3.0) * k[i] * (1.0 + sr) / (1.0 + sr + (5.0 / 3.0) * r2[i]);
                }
            }
        }
        let mut acc = [0.0f64; 8];
        let mut wc = w.chunks_exact(8);
        let mut kc = k.chunks_exact(8);
        for (w8, k8) in (&mut wc).zip(&mut kc) {
            for l in 0..8 {
                acc[l] += w8[l] * k8[l];
            }
        }
        for (&a, &b) in wc.remainder().iter().zip(kc.remainder()) {
            acc[0] += a * b;
        }
        *g0 += acc.iter().sum::<f64>();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_pcg::Pcg64Mcg;

    const ALL: [KernelKind; 6] = [
        KernelKind::Rbf,
        KernelKind::Matern12,
        KernelKind::Matern32,
        KernelKind::Matern52,
        KernelKind::SpectralMixture { q: 1 },
        KernelKind::SpectralMixture { q: 3 },
    ];

    fn random_kernel(kind: KernelKind, d: usize, rng: &mut Pcg64Mcg) -> Kernel {
        let mut k = Kernel::new(kind, d);
        let p: Vec<f64> = k.params().iter().map(|v| v + rng.random_range(-0.5..0.5)).collect();
        k.set_params(&p);
        k
    }

    fn random_x(n: usize, d: usize, rng: &mut Pcg64Mcg) -> Mat<f64> {
        Mat::from_fn(n, d, |_, _| rng.random_range(-1.5..1.5))
    }

    /// Closed forms written independently of the implementation (no shared helpers).
    fn closed_form(kind: KernelKind, d: usize, p: &[f64], a: &[f64], b: &[f64]) -> f64 {
        let s2 = p[0].exp();
        match kind {
            KernelKind::SpectralMixture { q } => {
                let mut prod = 1.0;
                for k in 0..d {
                    let tau = a[k] - b[k];
                    let mut sum = 0.0;
                    for qi in 0..q {
                        let w = p[1 + qi].exp();
                        let mu = p[1 + q + qi * d + k].exp();
                        let v = p[1 + q + q * d + qi * d + k].exp().powi(2);
                        sum += w * (-2.0 * PI * PI * tau * tau * v).exp() * (2.0 * PI * tau * mu).cos();
                    }
                    prod *= sum;
                }
                s2 * prod
            }
            _ => {
                let r = (0..d).map(|k| ((a[k] - b[k]) / p[1 + k].exp()).powi(2)).sum::<f64>().sqrt();
                s2 * match kind {
                    KernelKind::Rbf => (-0.5 * r * r).exp(),
                    KernelKind::Matern12 => (-r).exp(),
                    KernelKind::Matern32 => (1.0 + 3f64.sqrt() * r) * (-(3f64.sqrt()) * r).exp(),
                    KernelKind::Matern52 => (1.0 + 5f64.sqrt() * r + 5.0 * r * r / 3.0) * (-(5f64.sqrt()) * r).exp(),
                    _ => unreachable!(),
                }
            }
        }
    }

    #[test]
    fn values_match_closed_forms() {
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        for kind in ALL {
            for d in [1, 3, 7] {
                let k = random_kernel(kind, d, &mut rng);
                let x = random_x(9, d, &mut rng);
                let z = random_x(5, d, &mut rng);
                let kxz = k.cross(x.as_ref(), z.as_ref());
                let rows = rows_of(x.as_ref());
                let zr = rows_of(z.as_ref());
                for i in 0..9 {
                    for j in 0..5 {
                        let want = closed_form(kind, d, k.params(), &rows[i], &zr[j]);
                        let got_pair = k.eval(&rows[i], &zr[j]);
                        assert!((got_pair - want).abs() <= 1e-13 * (1.0 + want.abs()), "{kind:?} eval {got_pair} vs {want}");
                        assert!((kxz[(i, j)] - want).abs() <= 1e-13 * (1.0 + want.abs()), "{kind:?} cross {} vs {want}", kxz[(i, j)]);
                    }
                }
                let g = k.gram(x.as_ref());
                let diag = k.diag(x.as_ref());
                for i in 0..9 {
                    assert!((g[(i, i)] - diag[i]).abs() <= 1e-14 * diag[i], "{kind:?} diag");
                    assert!((k.diag_value() - closed_form(kind, d, k.params(), &rows[i], &rows[i])).abs() <= 1e-13 * diag[i]);
                    for j in 0..9 {
                        assert_eq!(g[(i, j)], g[(j, i)], "{kind:?} gram symmetric");
                    }
                }
            }
        }
    }

    #[test]
    fn special_values() {
        // RBF at one lengthscale: σ² e^{-1/2}. Matérn-3/2 at r = 1: σ²(1+√3)e^{−√3}.
        let mut k = Kernel::with_params(KernelKind::Rbf, 2, vec![2f64.ln(), 0.5f64.ln(), 3f64.ln()]);
        assert!((k.eval(&[0.0, 0.0], &[0.5, 0.0]) - 2.0 * (-0.5f64).exp()).abs() < 1e-15);
        k = Kernel::with_params(KernelKind::Matern32, 2, vec![0.0, 0.5f64.ln(), 3f64.ln()]);
        assert!((k.eval(&[0.0, 0.0], &[0.0, 3.0]) - (1.0 + 3f64.sqrt()) * (-(3f64.sqrt())).exp()).abs() < 1e-15);
        // SM with one component, zero mean frequency limit ~ RBF with ℓ = 1/(2π s).
        let s = 0.3f64;
        let k = Kernel::with_params(KernelKind::SpectralMixture { q: 1 }, 1, vec![0.0, 0.0, (1e-12f64).ln(), s.ln()]);
        let l = 1.0 / (2.0 * PI * s);
        assert!((k.eval(&[0.2], &[0.9]) - (-0.5 * (0.7 / l).powi(2)).exp()).abs() < 1e-12);
        // Far apart: exactly 0, no subnormal (RBF r² = 2000 → e^{-1000}).
        let k = Kernel::new(KernelKind::Rbf, 1);
        let far = k.cross(Mat::from_fn(1, 1, |_, _| 0.0).as_ref(), Mat::from_fn(1, 1, |_, _| 31.0).as_ref());
        assert_eq!(far[(0, 0)], 0.0);
        assert_eq!(KernelKind::parse("Matern-3/2"), Some(KernelKind::Matern32));
        assert_eq!(KernelKind::parse("sm6"), Some(KernelKind::SpectralMixture { q: 6 }));
        assert_eq!(KernelKind::parse("poly"), None);
        assert_eq!(KernelKind::parse("sm16"), Some(KernelKind::SpectralMixture { q: 16 }));
        assert_eq!(KernelKind::parse("sm17"), None);
        assert_eq!(KernelKind::parse("sm1000000000000"), None);
    }

    #[test]
    fn pair_gradients_match_central_differences() {
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        for kind in ALL {
            let d = 3;
            let k = random_kernel(kind, d, &mut rng);
            let p = k.num_params();
            for _ in 0..5 {
                let a: Vec<f64> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
                let b: Vec<f64> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
                let mut g = vec![0.0; p];
                k.eval_grad(&a, &b, &mut g);
                for j in 0..p {
                    let h = 1e-5;
                    let mut kp = k.clone();
                    let mut pp = k.params().to_vec();
                    pp[j] += h;
                    kp.set_params(&pp);
                    let fp = kp.eval(&a, &b);
                    pp[j] -= 2.0 * h;
                    kp.set_params(&pp);
                    let fm = kp.eval(&a, &b);
                    let fd = (fp - fm) / (2.0 * h);
                    assert!((g[j] - fd).abs() < 1e-8 * (1.0 + fd.abs()), "{kind:?} param {j} ({}): analytic {} fd {fd}", k.param_names()[j], g[j]);
                }
            }
        }
    }

    #[test]
    fn gram_gradients_and_contraction_match_central_differences() {
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        for kind in ALL {
            let d = 4;
            let n = 12;
            let k = random_kernel(kind, d, &mut rng);
            let mut x = random_x(n, d, &mut rng);
            // A duplicated point: Matérn-1/2's r = 0 case off the diagonal.
            for c in 0..d {
                x[(5, c)] = x[(2, c)];
            }
            // Not symmetric: the contraction must hold for any W.
            let w = Mat::<f64>::from_fn(n, n, |_, _| rng.random_range(-1.0..1.0));
            let objective = |kk: &Kernel| {
                let g = kk.gram(x.as_ref());
                (0..n).map(|i| (0..n).map(|j| w[(i, j)] * g[(i, j)]).sum::<f64>()).sum::<f64>()
            };
            let grads = k.gram_grads(x.as_ref());
            let dot = k.gram_grad_dot(x.as_ref(), w.as_ref());
            for j in 0..k.num_params() {
                let h = 1e-5;
                let mut kp = k.clone();
                let mut pp = k.params().to_vec();
                pp[j] += h;
                kp.set_params(&pp);
                let gp = kp.gram(x.as_ref());
                let fp = objective(&kp);
                pp[j] -= 2.0 * h;
                kp.set_params(&pp);
                let gm = kp.gram(x.as_ref());
                let fm = objective(&kp);
                for a in 0..n {
                    for b in 0..n {
                        let fd = (gp[(a, b)] - gm[(a, b)]) / (2.0 * h);
                        assert!((grads[j][(a, b)] - fd).abs() < 1e-8 * (1.0 + fd.abs()), "{kind:?} dK/dθ{j}[{a},{b}]: {} vs {fd}", grads[j][(a, b)]);
                    }
                }
                let fd = (fp - fm) / (2.0 * h);
                assert!((dot[j] - fd).abs() < 1e-7 * (1.0 + fd.abs()), "{kind:?} contraction {j}: {} vs {fd}", dot[j]);
            }
        }
    }

    #[test]
    fn column_on_demand_matches_cross() {
        let mut rng = Pcg64Mcg::seed_from_u64(4);
        for kind in ALL {
            let k = random_kernel(kind, 3, &mut rng);
            let x = random_x(20, 3, &mut rng);
            let xp = k.prepare(x.as_ref());
            let full = k.gram(x.as_ref());
            let mut col = vec![0.0; 20];
            k.column_prepared(&xp, &xp, 7, &mut col);
            for i in 0..20 {
                assert_eq!(col[i], full[(i, 7)]);
            }
            // A block of rows.
            let mut blk = Mat::zeros(6, 20);
            k.cross_prepared(&xp, 10..16, &xp, &mut blk);
            for i in 0..6 {
                for j in 0..20 {
                    assert_eq!(blk[(i, j)], full[(10 + i, j)]);
                }
            }
        }
    }
}
