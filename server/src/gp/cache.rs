//! Variational conditioning (report eq. 3.2.4–3.2.5) into an O(m) mean cache.
//!
//! Given inducing points Z (m), data X (n), residual targets y and one GP's hyperparameters:
//!   c = σ⁻² K_ZX (y − μ),  C = σ⁻² K_ZX K_XZ,
//!   m_u = K_ZZ (K_ZZ + C)⁻¹ c,  S_u = K_ZZ (K_ZZ + C)⁻¹ K_ZZ,
//!   a = K_ZZ⁻¹ m_u = (K_ZZ + C)⁻¹ c,
//! and predictions mean(x*) = μ + k(x*, Z) a (eq. 3.2.3), latent variance
//!   k** − k*ᵀ K_ZZ⁻¹ k* + k*ᵀ K_ZZ⁻¹ S_u K_ZZ⁻¹ k* = k** − k*ᵀ K_ZZ⁻¹ k* + k*ᵀ (K_ZZ + C)⁻¹ k*.
//!
//! Solves are exact (Cholesky with the jitter ladder; never CG — the reference's CG with
//! tolerance 1 above m = 800 is what this replaces). K_ZZ + C itself is not factored: its
//! condition number is roughly cond(K_ZZ)·(1 + λ_max(C)/λ_max(K_ZZ)), hopeless when the
//! noise is near its 1e-4 floor. With K_ZZ = L Lᵀ we factor instead
//!   B = I + L⁻¹ C L⁻ᵀ  (B ⪰ I, so it always factors),  K_ZZ + C = L B Lᵀ,
//! the usual stable form of the DTC/Titsias posterior; a = L⁻ᵀ B⁻¹ L⁻¹ c is the same vector.
//!
//! B is accumulated over blocks of rows of X (B += σ⁻² A Aᵀ with A = L⁻¹ K_Zb, lower triangle
//! only), so K_ZX is never materialised: n = 15,000, m = 1,024 needs one 1,024-row block (8 MB)
//! at a time, and B stays a Gram matrix plus I however ill-conditioned K_ZZ is.

use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{matmul as tri_matmul, BlockStructure};
use faer::{Accum, Mat, MatMut, MatRef, Par};

use super::kernel::{Kernel, Prepared};
use super::linalg::{psd_safe_cholesky, Cholesky, GpError, JitterLadder};
use crate::simd::clear_upper_state;

/// How to build a [`VariationalCache`].
#[derive(Debug, Clone, Copy)]
pub struct CacheOptions {
    /// Rows of X per K_bZ block when accumulating C.
    pub block_rows: usize,
    /// Jitter ladder for K_ZZ and B.
    pub jitter: JitterLadder,
    /// Parallelism of the faer products and factorisations.
    pub par: Par,
    /// Keep the two m × m Cholesky factors that the predictive variance, m_u and S_u need
    /// (16 MB per output at m = 1,024); without them the cache is Z, a and the hyperparameters.
    pub keep_variance: bool,
}

impl Default for CacheOptions {
    fn default() -> Self {
        Self { block_rows: 1024, jitter: JitterLadder::default(), par: Par::Seq, keep_variance: true }
    }
}

/// One GP's conditioned correction: everything prediction needs, nothing of X.
#[derive(Debug, Clone)]
pub struct VariationalCache {
    kernel: Kernel,
    mean: f64,
    noise: f64,
    z: Mat<f64>,
    zp: Prepared,
    /// (K_ZZ + C)⁻¹ c.
    a: Vec<f64>,
    jitter: f64,
    /// K_ZZ (+ jitter) = L Lᵀ and B = I + L⁻¹ C L⁻ᵀ = L_B L_Bᵀ, if kept.
    factors: Option<(Cholesky, Cholesky)>,
}

fn all_finite(m: MatRef<'_, f64>) -> bool {
    (0..m.ncols()).all(|j| (0..m.nrows()).all(|i| m[(i, j)].is_finite()))
}

impl VariationalCache {
    /// Conditions on (X, y) through the inducing points Z (rows of `z`).
    ///
    /// `mean` and `noise` (σ_n², not its log) are the GP's; `y` are the raw residual targets
    /// (the mean is subtracted here). Any non-finite input or result is an error: a cache that
    /// would predict NaN is never returned.
    pub fn build(kernel: &Kernel, mean: f64, noise: f64, z: MatRef<'_, f64>, x: MatRef<'_, f64>, y: &[f64], opts: &CacheOptions) -> Result<Self, GpError> {
        let (m, n) = (z.nrows(), x.nrows());
        assert_eq!(y.len(), n, "one target per data row");
        assert_eq!(z.ncols(), kernel.dim());
        assert_eq!(x.ncols(), kernel.dim());
        if m == 0 || n == 0 {
            return Err(GpError::Invalid(format!("variational cache needs data and inducing points (n = {n}, m = {m})")));
        }
        if !all_finite(z) || !all_finite(x) || y.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("variational cache inputs"));
        }
        if !(noise.is_finite() && noise > 0.0 && mean.is_finite()) || kernel.params().iter().any(|p| !p.is_finite()) {
            return Err(GpError::NonFinite("variational cache hyperparameters"));
        }
        let par = opts.par;
        let zp = kernel.prepare(z);
        let xp = kernel.prepare(x);

        let mut kzz = Mat::zeros(m, m);
        kernel.cross_prepared(&zp, 0..m, &zp, &mut kzz);
        let l_zz = psd_safe_cholesky(kzz.as_ref(), &opts.jitter, par, "K_ZZ")?;
        drop(kzz);

        // B = I + L⁻¹ C L⁻ᵀ and L⁻¹ c, accumulated block by block as σ⁻² A Aᵀ and σ⁻² A r with
        // A = L⁻¹ K_Zb: B is then a Gram matrix plus I by construction, so rounding cannot make
        // it indefinite (forming C first and solving on both sides did, at m = 256 on Pendulum
        // data with K_ZZ near its jitter floor).
        let inv_noise = 1.0 / noise;
        let mut bmat = Mat::<f64>::zeros(m, m);
        let mut cvec = Mat::<f64>::zeros(m, 1);
        let block = opts.block_rows.max(1);
        let mut kb = Mat::<f64>::zeros(block.min(n), m);
        let mut at = Mat::<f64>::zeros(m, block.min(n));
        let mut rb = vec![0.0; block.min(n)];
        let mut start = 0;
        while start < n {
            let end = (start + block).min(n);
            let b = end - start;
            if kb.nrows() != b {
                kb = Mat::zeros(b, m);
                at = Mat::zeros(m, b);
            }
            kernel.cross_prepared(&xp, start..end, &zp, &mut kb);
            at.copy_from(kb.transpose());
            l_zz.solve_l_in_place(at.as_mut(), par);
            rb.truncate(0);
            rb.extend(y[start..end].iter().map(|v| v - mean));
            tri_matmul(
                bmat.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Add,
                at.as_ref(),
                BlockStructure::Rectangular,
                at.as_ref().transpose(),
                BlockStructure::Rectangular,
                inv_noise,
                par,
            );
            matmul(cvec.as_mut(), Accum::Add, at.as_ref(), MatRef::from_column_major_slice(&rb, b, 1), inv_noise, par);
            clear_upper_state();
            start = end;
        }
        drop((kb, at));
        for i in 0..m {
            bmat[(i, i)] += 1.0;
        }
        let l_b = psd_safe_cholesky(bmat.as_ref(), &opts.jitter, par, "I + L⁻¹CL⁻ᵀ")?;
        drop(bmat);

        // a = L⁻ᵀ B⁻¹ (L⁻¹ c).
        l_b.solve_in_place(cvec.as_mut(), par);
        l_zz.solve_lt_in_place(cvec.as_mut(), par);
        let a: Vec<f64> = cvec.col_as_slice(0).to_vec();
        if a.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("variational cache vector a"));
        }
        let jitter = l_zz.jitter;
        let factors = opts.keep_variance.then_some((l_zz, l_b));
        Ok(Self { kernel: kernel.clone(), mean, noise, z: z.to_owned(), zp, a, jitter, factors })
    }

    pub fn num_inducing(&self) -> usize {
        self.z.nrows()
    }

    pub fn kernel(&self) -> &Kernel {
        &self.kernel
    }

    pub fn mean_constant(&self) -> f64 {
        self.mean
    }

    pub fn noise(&self) -> f64 {
        self.noise
    }

    /// The inducing points, `m × d`.
    pub fn inducing_points(&self) -> MatRef<'_, f64> {
        self.z.as_ref()
    }

    /// The cached vector a = K_ZZ⁻¹ m_u.
    pub fn a(&self) -> &[f64] {
        &self.a
    }

    /// Jitter added to K_ZZ (0 if it factored as is).
    pub fn jitter(&self) -> f64 {
        self.jitter
    }

    /// Whether [`VariationalCache::predict_var`], `m_u` and `s_u` are available.
    pub fn has_variance(&self) -> bool {
        self.factors.is_some()
    }

    /// Drops the variance factors (see [`CacheOptions::keep_variance`]).
    pub fn drop_variance(&mut self) {
        self.factors = None;
    }

    /// μ + K(x*, Z) a for every row of `xs`: O(m d) per point.
    pub fn predict_mean(&self, xs: MatRef<'_, f64>) -> Vec<f64> {
        let t = xs.nrows();
        let m = self.num_inducing();
        let xsp = self.kernel.prepare(xs);
        let mut kxz = Mat::zeros(t, m);
        self.kernel.cross_prepared(&xsp, 0..t, &self.zp, &mut kxz);
        let mut out = vec![self.mean; t];
        matmul(MatMut::from_column_major_slice_mut(&mut out, t, 1), Accum::Add, kxz.as_ref(), MatRef::from_column_major_slice(&self.a, m, 1), 1.0, Par::Seq);
        clear_upper_state();
        out
    }

    /// Latent predictive variance k** − k*ᵀ K_ZZ⁻¹ k* + k*ᵀ K_ZZ⁻¹ S_u K_ZZ⁻¹ k*: O(m²) per
    /// point (two triangular solves). Add σ_n² for the variance of an observation. `None` if
    /// the factors were not kept.
    pub fn predict_var(&self, xs: MatRef<'_, f64>) -> Option<Vec<f64>> {
        let (l_zz, l_b) = self.factors.as_ref()?;
        let t = xs.nrows();
        let m = self.num_inducing();
        let xsp = self.kernel.prepare(xs);
        let mut v = Mat::zeros(m, t);
        self.kernel.cross_prepared(&self.zp, 0..m, &xsp, &mut v);
        // v = L⁻¹ k*: ‖v‖² = k*ᵀ K_ZZ⁻¹ k*. w = L_B⁻¹ v: ‖w‖² = k*ᵀ L⁻ᵀ B⁻¹ L⁻¹ k* = k*ᵀ (K_ZZ + C)⁻¹ k*.
        l_zz.solve_l_in_place(v.as_mut(), Par::Seq);
        let mut w = v.clone();
        l_b.solve_l_in_place(w.as_mut(), Par::Seq);
        let kss = self.kernel.diag_value();
        Some(
            (0..t)
                .map(|j| {
                    let vv: f64 = v.col_as_slice(j).iter().map(|x| x * x).sum();
                    let ww: f64 = w.col_as_slice(j).iter().map(|x| x * x).sum();
                    // ≥ 0 mathematically (S_u ⪯ K_ZZ); clamp the rounding.
                    (kss - vv + ww).max(0.0)
                })
                .collect(),
        )
    }

    /// m_u = K_ZZ a (with K_ZZ as factored, jitter included). `None` without the factors.
    pub fn m_u(&self) -> Option<Vec<f64>> {
        let (l_zz, _) = self.factors.as_ref()?;
        let m = self.num_inducing();
        let l = l_zz.l.as_ref();
        let mut t = Mat::<f64>::zeros(m, 1);
        matmul(t.as_mut(), Accum::Replace, l.transpose(), MatRef::from_column_major_slice(&self.a, m, 1), 1.0, Par::Seq);
        let mut out = Mat::<f64>::zeros(m, 1);
        matmul(out.as_mut(), Accum::Replace, l, t.as_ref(), 1.0, Par::Seq);
        clear_upper_state();
        Some(out.col_as_slice(0).to_vec())
    }

    /// S_u = K_ZZ (K_ZZ + C)⁻¹ K_ZZ = L B⁻¹ Lᵀ = GᵀG with G = L_B⁻¹ Lᵀ. O(m³). `None` without
    /// the factors.
    pub fn s_u(&self) -> Option<Mat<f64>> {
        let (l_zz, l_b) = self.factors.as_ref()?;
        let mut g = l_zz.l.transpose().to_owned();
        l_b.solve_l_in_place(g.as_mut(), Par::Seq);
        let m = self.num_inducing();
        let mut s = Mat::<f64>::zeros(m, m);
        matmul(s.as_mut(), Accum::Replace, g.as_ref().transpose(), g.as_ref(), 1.0, Par::Seq);
        clear_upper_state();
        Some(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::exact::tests::{dense_solve, rows, toy_data};
    use crate::gp::exact::ExactGp;
    use crate::gp::kernel::KernelKind;

    fn gp(kind: KernelKind, d: usize) -> ExactGp {
        let mut g = ExactGp::new(Kernel::new(kind, d));
        let mut p = g.kernel.params().to_vec();
        p[0] = 0.3;
        for v in p[1..].iter_mut() {
            *v += 0.2;
        }
        g.kernel.set_params(&p);
        g.mean = -0.15;
        g.set_noise(0.02);
        g
    }

    const KINDS: [KernelKind; 5] = [KernelKind::Rbf, KernelKind::Matern12, KernelKind::Matern32, KernelKind::Matern52, KernelKind::SpectralMixture { q: 2 }];

    #[test]
    fn z_equal_x_reproduces_the_exact_gp() {
        for kind in KINDS {
            let (x, y) = toy_data(40, 3, 31);
            let g = gp(kind, 3);
            let cache =
                VariationalCache::build(&g.kernel, g.mean, g.noise(), x.as_ref(), x.as_ref(), &y, &CacheOptions { block_rows: 13, ..Default::default() })
                    .unwrap();
            assert_eq!(cache.jitter(), 0.0, "{kind:?}: K_ZZ needed jitter; the comparison would not be exact");
            let exact = g.posterior(x.as_ref(), &y).unwrap();
            let (xs, _) = toy_data(25, 3, 32);
            let (em, ev) = exact.predict(xs.as_ref());
            let vm = cache.predict_mean(xs.as_ref());
            let vv = cache.predict_var(xs.as_ref()).unwrap();
            for t in 0..25 {
                assert!((em[t] - vm[t]).abs() < 1e-8, "{kind:?}: mean exact {} vs variational {}", em[t], vm[t]);
                assert!((ev[t] - vv[t]).abs() < 1e-7, "{kind:?}: var exact {} vs variational {}", ev[t], vv[t]);
            }
            // And at the training inputs themselves.
            let (em, _) = exact.predict(x.as_ref());
            let vm = cache.predict_mean(x.as_ref());
            for t in 0..40 {
                assert!((em[t] - vm[t]).abs() < 1e-8, "{kind:?}: train mean {} vs {}", em[t], vm[t]);
            }
        }
    }

    #[test]
    fn subset_of_inducing_points_matches_dense_formulas() {
        for kind in [KernelKind::Rbf, KernelKind::Matern32, KernelKind::SpectralMixture { q: 1 }] {
            let (x, y) = toy_data(50, 2, 33);
            let g = gp(kind, 2);
            let zi = [3usize, 8, 13, 21, 34, 40, 47];
            let z = Mat::from_fn(zi.len(), 2, |i, k| x[(zi[i], k)] + 0.01);
            let cache =
                VariationalCache::build(&g.kernel, g.mean, g.noise(), z.as_ref(), x.as_ref(), &y, &CacheOptions { block_rows: 9, ..Default::default() })
                    .unwrap();
            // Dense: c, C, m_u, S_u, a straight from the definitions.
            let (xr, zr) = (rows(x.as_ref()), rows(z.as_ref()));
            let m = zr.len();
            let k = |a: &[f64], b: &[f64]| g.kernel.eval(a, b);
            let kzz: Vec<Vec<f64>> = (0..m).map(|i| (0..m).map(|j| k(&zr[i], &zr[j])).collect()).collect();
            let kzx: Vec<Vec<f64>> = (0..m).map(|i| (0..50).map(|j| k(&zr[i], &xr[j])).collect()).collect();
            let s2 = g.noise();
            let c: Vec<f64> = (0..m).map(|i| (0..50).map(|j| kzx[i][j] * (y[j] - g.mean)).sum::<f64>() / s2).collect();
            let cc: Vec<Vec<f64>> = (0..m).map(|i| (0..m).map(|j| (0..50).map(|t| kzx[i][t] * kzx[j][t]).sum::<f64>() / s2).collect()).collect();
            let a_mat: Vec<Vec<f64>> = (0..m).map(|i| (0..m).map(|j| kzz[i][j] + cc[i][j]).collect()).collect();
            let (a_dense, _) = dense_solve(&a_mat, &c.iter().map(|v| vec![*v]).collect::<Vec<_>>());
            let (inv_kzz, _) = dense_solve(&a_mat, &kzz);
            let mu_dense: Vec<f64> = (0..m).map(|i| (0..m).map(|j| kzz[i][j] * a_dense[j][0]).sum()).collect();
            let su_dense: Vec<Vec<f64>> = (0..m).map(|i| (0..m).map(|j| (0..m).map(|t| kzz[i][t] * inv_kzz[t][j]).sum()).collect()).collect();
            for i in 0..m {
                assert!((cache.a()[i] - a_dense[i][0]).abs() < 1e-8 * (1.0 + a_dense[i][0].abs()), "{kind:?}: a[{i}] {} vs {}", cache.a()[i], a_dense[i][0]);
            }
            let mu = cache.m_u().unwrap();
            let su = cache.s_u().unwrap();
            for i in 0..m {
                assert!((mu[i] - mu_dense[i]).abs() < 1e-9, "{kind:?}: m_u[{i}] {} vs {} (jitter {})", mu[i], mu_dense[i], cache.jitter());
                for j in 0..m {
                    assert!((su[(i, j)] - su_dense[i][j]).abs() < 1e-9, "{kind:?}: S_u[{i},{j}] {} vs {}", su[(i, j)], su_dense[i][j]);
                }
            }
            // Predictions against the formulas with explicit inverses.
            let xs = Mat::from_fn(4, 2, |i, kk| 0.5 * i as f64 - 0.8 + 0.3 * kk as f64);
            let xsr = rows(xs.as_ref());
            let (kzz_inv, _) = dense_solve(&kzz, &(0..m).map(|i| (0..m).map(|j| if i == j { 1.0 } else { 0.0 }).collect()).collect::<Vec<_>>());
            let means = cache.predict_mean(xs.as_ref());
            let vars = cache.predict_var(xs.as_ref()).unwrap();
            for t in 0..4 {
                let ks: Vec<f64> = (0..m).map(|i| k(&zr[i], &xsr[t])).collect();
                let kinv_k: Vec<f64> = (0..m).map(|i| (0..m).map(|j| kzz_inv[i][j] * ks[j]).sum()).collect();
                let mean = g.mean + (0..m).map(|i| kinv_k[i] * mu_dense[i]).sum::<f64>();
                let su_term: f64 = (0..m).map(|i| (0..m).map(|j| kinv_k[i] * su_dense[i][j] * kinv_k[j]).sum::<f64>()).sum();
                let var = k(&xsr[t], &xsr[t]) - (0..m).map(|i| ks[i] * kinv_k[i]).sum::<f64>() + su_term;
                assert!((means[t] - mean).abs() < 1e-8, "{kind:?}: mean {} vs {mean}", means[t]);
                assert!((vars[t] - var).abs() < 1e-8, "{kind:?}: var {} vs {var}", vars[t]);
            }
            // Block size does not matter; dropping the factors leaves the mean alone.
            let other = VariationalCache::build(
                &g.kernel,
                g.mean,
                g.noise(),
                z.as_ref(),
                x.as_ref(),
                &y,
                &CacheOptions { block_rows: 1000, keep_variance: false, ..Default::default() },
            )
            .unwrap();
            for i in 0..m {
                assert!((other.a()[i] - cache.a()[i]).abs() < 1e-10 * (1.0 + cache.a()[i].abs()));
            }
            assert!(!other.has_variance() && other.predict_var(xs.as_ref()).is_none() && other.s_u().is_none());
            let om = other.predict_mean(xs.as_ref());
            for t in 0..4 {
                assert!((om[t] - means[t]).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn bad_inputs_are_errors() {
        let (x, mut y) = toy_data(20, 2, 34);
        let g = gp(KernelKind::Rbf, 2);
        let z = x.as_ref().subrows(0, 5).to_owned();
        let opts = CacheOptions::default();
        y[2] = f64::NAN;
        assert_eq!(
            VariationalCache::build(&g.kernel, g.mean, g.noise(), z.as_ref(), x.as_ref(), &y, &opts).unwrap_err(),
            GpError::NonFinite("variational cache inputs")
        );
        y[2] = 0.0;
        assert!(VariationalCache::build(&g.kernel, g.mean, f64::NAN, z.as_ref(), x.as_ref(), &y, &opts).is_err());
        assert!(VariationalCache::build(&g.kernel, g.mean, g.noise(), z.as_ref().subrows(0, 0), x.as_ref(), &y, &opts).is_err());
        // Output scale overflowing to ∞: K_ZZ is not finite → error, not a NaN cache.
        let mut k = g.kernel.clone();
        let mut p = k.params().to_vec();
        p[0] = 750.0;
        k.set_params(&p);
        assert!(VariationalCache::build(&k, g.mean, g.noise(), z.as_ref(), x.as_ref(), &y, &opts).is_err());
        // Duplicate inducing points: K_ZZ singular (the ladder rescues it if the plain factorisation
        // trips on the zero pivot); the cache is still finite.
        let zd = Mat::from_fn(6, 2, |i, kk| x[(i % 3, kk)]);
        let c = VariationalCache::build(&g.kernel, g.mean, g.noise(), zd.as_ref(), x.as_ref(), &y, &opts).unwrap();
        assert!(c.predict_mean(x.as_ref()).iter().all(|v| v.is_finite()));
    }
}
