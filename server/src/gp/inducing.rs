//! Inducing-point selection (report §3.2): greedy pivoted Cholesky of the prior kernel matrix,
//! and farthest-point sampling to preselect candidates when the data is large.
//!
//! The pivoted Cholesky is linear_operator's `pivoted_cholesky` as the reference uses it:
//! at each step take the candidate with the largest residual (Schur-complement) diagonal,
//! compute its kernel column on demand, and stop at rank `m_max` or when the residual trace
//! of the not-yet-chosen candidates, relative to the largest original diagonal, is ≤ `tol`.
//! Only O(n·m) memory: the n × n kernel matrix is never formed.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rand::Rng;

use super::kernel::Kernel;
use super::linalg::GpError;
use crate::simd::double::{argmax_unmasked, min_sqdist_update};
use crate::simd::{clear_upper_state, multiversion};

/// A partial pivoted Cholesky factorisation K ≈ L Lᵀ.
#[derive(Debug, Clone)]
pub struct PivotedCholesky {
    /// Chosen rows/columns, in the order they were chosen (the inducing points).
    pub pivots: Vec<usize>,
    /// `n × rank`: column k is the k-th Cholesky column over all n candidates
    /// (rows of earlier pivots are exactly 0 in later columns).
    pub l: Mat<f64>,
    /// Σ of the residual diagonal over the candidates not chosen.
    pub residual_trace: f64,
    /// `residual_trace / max(original diagonal)`, the quantity compared with `tol`.
    pub relative_error: f64,
}

impl PivotedCholesky {
    pub fn rank(&self) -> usize {
        self.pivots.len()
    }
}

/// Greedy pivoted Cholesky of a PSD matrix given by its diagonal and a column oracle
/// (`column(p, out)` writes K[:, p] for all n rows).
///
/// Stops after `m_max` pivots, when `relative_error ≤ tol` (checked after each pivot, so at
/// least one pivot is taken, as linear_operator), or when no candidate has a positive
/// residual left: the matrix is numerically exhausted, and the next pivot's square root
/// would be of 0 or of rounding noise (linear_operator would return NaN there).
pub fn pivoted_cholesky<F>(diag: &[f64], m_max: usize, tol: f64, mut column: F) -> Result<PivotedCholesky, GpError>
where
    F: FnMut(usize, &mut [f64]),
{
    let n = diag.len();
    if diag.iter().any(|d| !d.is_finite()) {
        return Err(GpError::NonFinite("pivoted Cholesky diagonal"));
    }
    let m_max = m_max.min(n);
    let max_diag = diag.iter().fold(0.0f64, |a, &b| a.max(b));
    let mut res = diag.to_vec();
    let mut chosen = vec![false; n];
    let mut pivots = Vec::with_capacity(m_max);
    let mut l = Mat::<f64>::zeros(n, m_max);
    let mut col = vec![0.0; n];
    let mut relative_error = if max_diag > 0.0 { res.iter().map(|v| v.abs()).sum::<f64>() / max_diag } else { 0.0 };
    let mut spec = Speculation::new(n);
    while pivots.len() < m_max && (pivots.is_empty() || relative_error > tol) {
        let Some((p, dp)) = argmax_unmasked(&res, &chosen) else { break };
        if !(dp > 0.0) {
            break;
        }
        let k = pivots.len();
        column(p, &mut col);
        if col.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("pivoted Cholesky kernel column"));
        }
        // col −= L[:, :k] L[p, :k]ᵀ.
        if k > 0 {
            spec.subtract_projection(&l, k, p, &res, &chosen, &mut col);
        }
        let sq = dp.sqrt();
        chosen[p] = true;
        pivots.push(p);
        let lk = l.col_as_slice_mut(k);
        finish_column(&col, sq, &chosen, lk, &mut res);
        lk[p] = sq;
        relative_error = if max_diag > 0.0 { residual_sum(&res, &chosen) / max_diag } else { 0.0 };
    }
    let rank = pivots.len();
    let l = l.subcols(0, rank).to_owned();
    let residual_trace = residual_sum(&res, &chosen);
    Ok(PivotedCholesky { pivots, l, residual_trace, relative_error })
}

/// Candidates whose projections L[:, :k₀] L[s, :k₀]ᵀ are computed together.
const SPECULATE: usize = 16;

/// Batched projections for the pivoted Cholesky's column update.
///
/// The update col −= L[:, :k] L[p, :k]ᵀ is a matrix-vector product that streams all of L
/// (n × k) from memory for a handful of flops per element: with n = 4,096 candidates and
/// m = 1,024 that is 17 GB over the factorisation, memory-bound. Instead, when a batch is
/// (re)started at rank k₀ we compute Y = L[:, :k₀] L[S, :k₀]ᵀ for the SPECULATE candidates S
/// with the largest residual diagonal: one pass over L serves them all. While the greedy
/// pivot p is in S, its projection is Y[:, p] + L[:, k₀:k] L[p, k₀:k]ᵀ (a short product over
/// the columns added since). The pivot choice itself is unchanged (always the exact argmax);
/// only the summation order of the projection differs.
struct Speculation {
    base: usize,
    members: Vec<usize>,
    y: Mat<f64>,
}

impl Speculation {
    fn new(n: usize) -> Self {
        Self { base: 0, members: Vec::new(), y: Mat::zeros(n, SPECULATE) }
    }

    fn subtract_projection(&mut self, l: &Mat<f64>, k: usize, p: usize, res: &[f64], chosen: &[bool], col: &mut [f64]) {
        let n = col.len();
        let slot = match self.members.iter().position(|&s| s == p) {
            Some(j) if k - self.base < 4 * SPECULATE => j,
            _ => {
                // Restart: p and the next largest residuals.
                let mut cand: Vec<usize> = (0..n).filter(|&i| !chosen[i] && i != p).collect();
                let take = (SPECULATE - 1).min(cand.len());
                if take > 0 && take < cand.len() {
                    cand.select_nth_unstable_by(take - 1, |&a, &b| res[b].partial_cmp(&res[a]).unwrap_or(std::cmp::Ordering::Equal));
                }
                self.members.clear();
                self.members.push(p);
                self.members.extend_from_slice(&cand[..take]);
                let s = self.members.len();
                let g = Mat::<f64>::from_fn(k, s, |j, c| l[(self.members[c], j)]);
                matmul(self.y.as_mut().subcols_mut(0, s), Accum::Replace, l.as_ref().subcols(0, k), g.as_ref(), 1.0, Par::Seq);
                clear_upper_state();
                self.base = k;
                0
            }
        };
        let y = self.y.col_as_slice(slot);
        for (c, v) in col.iter_mut().zip(y) {
            *c -= v;
        }
        if k > self.base {
            let lp: Vec<f64> = (self.base..k).map(|j| l[(p, j)]).collect();
            let c = MatMut::from_column_major_slice_mut(col, n, 1);
            matmul(c, Accum::Add, l.as_ref().subcols(self.base, k - self.base), MatRef::from_column_major_slice(&lp, k - self.base, 1), -1.0, Par::Seq);
            clear_upper_state();
        }
        // p is chosen now: free its slot so a stale entry is never matched again.
        self.members[slot] = usize::MAX;
    }
}

multiversion! {
    /// l_k = col / √d_p on unchosen rows (0 on chosen ones: their residual is exactly 0), and
    /// the residual diagonal update d_i −= l_ik².
    fn finish_column(col: &[f64], sq: f64, chosen: &[bool], lk: &mut [f64], res: &mut [f64]) {
        let inv = 1.0 / sq;
        for i in 0..col.len() {
            let v = if chosen[i] { 0.0 } else { col[i] * inv };
            lk[i] = v;
            res[i] -= v * v;
        }
    }
}

/// Σ |residual| over unchosen candidates (linear_operator's L1 norm: rounding can leave tiny
/// negative residuals, which count by magnitude).
fn residual_sum(res: &[f64], chosen: &[bool]) -> f64 {
    res.iter().zip(chosen).filter(|(_, &c)| !c).map(|(v, _)| v.abs()).sum()
}

/// Pivoted Cholesky of K(X, X) for one kernel; the pivots index rows of `x`.
pub fn pivoted_cholesky_kernel(kernel: &Kernel, x: MatRef<'_, f64>, m_max: usize, tol: f64) -> Result<PivotedCholesky, GpError> {
    let xp = kernel.prepare(x);
    let diag = kernel.diag(x);
    pivoted_cholesky(&diag, m_max, tol, |p, out| kernel.column_prepared(&xp, &xp, p, out))
}

/// Pivoted Cholesky of the average of the kernels normalised to unit output scale,
/// (1/B) Σ_b K_b(X, X) / σ_b²: one inducing set for B outputs that share inputs, chosen where
/// the outputs' priors are, on average, least explained.
pub fn pivoted_cholesky_shared(kernels: &[&Kernel], x: MatRef<'_, f64>, m_max: usize, tol: f64) -> Result<PivotedCholesky, GpError> {
    assert!(!kernels.is_empty());
    let n = x.nrows();
    let prepared: Vec<_> = kernels.iter().map(|k| k.prepare(x)).collect();
    let weights: Vec<f64> = kernels.iter().map(|k| 1.0 / (k.outputscale() * kernels.len() as f64)).collect();
    let diag_value: f64 = kernels.iter().zip(&weights).map(|(k, w)| k.diag_value() * w).sum();
    let diag = vec![diag_value; n];
    let mut tmp = vec![0.0; n];
    pivoted_cholesky(&diag, m_max, tol, |p, out| {
        out.fill(0.0);
        for ((k, xp), &w) in kernels.iter().zip(&prepared).zip(&weights) {
            k.column_prepared(xp, xp, p, &mut tmp);
            for (o, t) in out.iter_mut().zip(&tmp) {
                *o += w * t;
            }
        }
    })
}

/// Farthest-point sampling of `s` rows of `x` on inputs divided by `scales` (per dimension,
/// e.g. the kernel's lengthscales): the first point uniformly from `rng`, then repeatedly the
/// point farthest (Euclidean) from all chosen so far. O(n·s·d) time, O(n) extra memory.
///
/// Stops early if every remaining point coincides with a chosen one (all distances 0): further
/// picks would only repeat points. Returns indices in selection order.
pub fn farthest_point_sampling<R: Rng + ?Sized>(x: MatRef<'_, f64>, scales: &[f64], s: usize, rng: &mut R) -> Vec<usize> {
    let n = x.nrows();
    let d = x.ncols();
    assert_eq!(scales.len(), d, "one scale per input dimension");
    if n == 0 || s == 0 {
        return Vec::new();
    }
    let s = s.min(n);
    let mut data = vec![0.0; n * d];
    for k in 0..d {
        let inv = 1.0 / scales[k];
        for i in 0..n {
            data[k * n + i] = x[(i, k)] * inv;
        }
    }
    let mut mind = vec![f64::INFINITY; n];
    let mut point = vec![0.0; d];
    let mut order = Vec::with_capacity(s);
    let mut next = rng.random_range(0..n);
    loop {
        order.push(next);
        if order.len() == s {
            break;
        }
        for (k, p) in point.iter_mut().enumerate() {
            *p = data[k * n + next];
        }
        let mut max = 0.0;
        min_sqdist_update(&data, n, &point, &mut mind, &mut max);
        // A chosen point's distance to itself is exactly 0, so the maximum is never a chosen
        // point unless everything left coincides with one (max = 0): then stop.
        if !(max > 0.0) {
            break;
        }
        next = mind.iter().position(|&v| v == max).expect("the maximum is an element");
    }
    order
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::kernel::KernelKind;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    /// Dense greedy reference: the full matrix, explicit Schur-complement updates
    /// A ← A − a_p a_pᵀ / a_pp, largest remaining diagonal first (lowest index on ties).
    fn dense_greedy(a: &[Vec<f64>], m_max: usize, tol: f64) -> (Vec<usize>, f64) {
        let n = a.len();
        let mut s = a.to_vec();
        let max_diag = (0..n).map(|i| a[i][i]).fold(0.0f64, f64::max);
        let mut chosen = vec![false; n];
        let mut piv = vec![];
        loop {
            let err: f64 = (0..n).filter(|&i| !chosen[i]).map(|i| s[i][i].abs()).sum::<f64>() / max_diag;
            if piv.len() >= m_max || (!piv.is_empty() && err <= tol) {
                return (piv, err * max_diag);
            }
            let mut p = usize::MAX;
            for i in 0..n {
                if !chosen[i] && (p == usize::MAX || s[i][i] > s[p][p]) {
                    p = i;
                }
            }
            let app = s[p][p];
            let colp: Vec<f64> = (0..n).map(|i| s[i][p]).collect();
            for i in 0..n {
                for j in 0..n {
                    s[i][j] -= colp[i] * colp[j] / app;
                }
            }
            chosen[p] = true;
            piv.push(p);
        }
    }

    fn data(n: usize, d: usize, seed: u64) -> Mat<f64> {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        Mat::from_fn(n, d, |_, _| rng.random_range(-2.0..2.0))
    }

    #[test]
    fn pivots_and_residual_trace_match_dense_greedy() {
        for kind in [KernelKind::Rbf, KernelKind::Matern32, KernelKind::Matern12, KernelKind::SpectralMixture { q: 2 }] {
            let x = data(60, 2, 21);
            let kernel = Kernel::new(kind, 2);
            let full = kernel.gram(x.as_ref());
            let dense: Vec<Vec<f64>> = (0..60).map(|i| (0..60).map(|j| full[(i, j)]).collect()).collect();
            for (m_max, tol) in [(12usize, 0.0f64), (60, 1e-3), (25, 1e-6)] {
                let pc = pivoted_cholesky_kernel(&kernel, x.as_ref(), m_max, tol).unwrap();
                let (want_piv, want_trace) = dense_greedy(&dense, m_max, tol);
                assert_eq!(pc.pivots, want_piv, "{kind:?} m_max {m_max} tol {tol}");
                assert!((pc.residual_trace - want_trace).abs() < 1e-9 * (1.0 + want_trace), "{kind:?}: trace {} vs {want_trace}", pc.residual_trace);
                // L Lᵀ reproduces K exactly on the pivot rows/columns.
                let r = pc.rank();
                for &a in &pc.pivots {
                    for &b in &pc.pivots {
                        let v: f64 = (0..r).map(|k| pc.l[(a, k)] * pc.l[(b, k)]).sum();
                        assert!((v - full[(a, b)]).abs() < 1e-10, "{kind:?}: (LLᵀ)[{a},{b}] {v} vs {}", full[(a, b)]);
                    }
                }
                // Residual diagonal = K_ii − Σ_k L_ik², summed over unchosen rows.
                let trace: f64 =
                    (0..60).filter(|i| !pc.pivots.contains(i)).map(|i| (full[(i, i)] - (0..r).map(|k| pc.l[(i, k)].powi(2)).sum::<f64>()).abs()).sum();
                assert!((trace - pc.residual_trace).abs() < 1e-10 * (1.0 + trace));
            }
        }
    }

    #[test]
    fn batched_projections_match_dense_greedy_on_larger_problems() {
        // Enough pivots for many speculation batches, hits and misses (d = 6: nearly
        // independent points, the batch mostly hits; d = 2: strongly correlated, it misses).
        for (d, ls) in [(6usize, 0.4f64), (2, 1.0)] {
            let x = data(400, d, 25);
            let mut kernel = Kernel::new(KernelKind::Rbf, d);
            let mut p = kernel.params().to_vec();
            for v in p[1..].iter_mut() {
                *v = ls.ln();
            }
            kernel.set_params(&p);
            let full = kernel.gram(x.as_ref());
            let dense: Vec<Vec<f64>> = (0..400).map(|i| (0..400).map(|j| full[(i, j)]).collect()).collect();
            let pc = pivoted_cholesky_kernel(&kernel, x.as_ref(), 150, 1e-9).unwrap();
            let (want_piv, want_trace) = dense_greedy(&dense, 150, 1e-9);
            assert_eq!(pc.pivots, want_piv, "d = {d}");
            assert!((pc.residual_trace - want_trace).abs() < 1e-8 * (1.0 + want_trace), "d = {d}: {} vs {want_trace}", pc.residual_trace);
        }
    }

    #[test]
    fn tolerance_stops_early_and_duplicates_exhaust() {
        // 5 distinct points, each repeated 4 times: rank 5 exactly.
        let base = data(5, 3, 22);
        let x = Mat::from_fn(20, 3, |i, k| base[(i % 5, k)]);
        let kernel = Kernel::new(KernelKind::Rbf, 3);
        let pc = pivoted_cholesky_kernel(&kernel, x.as_ref(), 20, 1e-6).unwrap();
        assert_eq!(pc.rank(), 5, "pivots {:?}", pc.pivots);
        assert!(pc.relative_error <= 1e-6);
        let mut seen: Vec<usize> = pc.pivots.iter().map(|p| p % 5).collect();
        seen.sort();
        assert_eq!(seen, vec![0, 1, 2, 3, 4]);
        // Tolerance huge: exactly one pivot.
        assert_eq!(pivoted_cholesky_kernel(&kernel, x.as_ref(), 20, 1e9).unwrap().rank(), 1);
        // A NaN diagonal is an error.
        assert!(pivoted_cholesky(&[1.0, f64::NAN], 2, 0.0, |_, _| {}).is_err());
    }

    #[test]
    fn shared_pivots_of_one_kernel_equal_its_own() {
        let x = data(40, 2, 23);
        let mut k = Kernel::new(KernelKind::Matern52, 2);
        let mut p = k.params().to_vec();
        p[0] = 1.7; // output scale is normalised away
        k.set_params(&p);
        let own = pivoted_cholesky_kernel(&k, x.as_ref(), 15, 0.0).unwrap();
        let shared = pivoted_cholesky_shared(&[&k, &k], x.as_ref(), 15, 0.0).unwrap();
        assert_eq!(own.pivots, shared.pivots);
    }

    #[test]
    fn fps_matches_brute_force() {
        let x = data(200, 3, 24);
        let scales = [0.5, 1.0, 2.0];
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let got = farthest_point_sampling(x.as_ref(), &scales, 30, &mut rng);
        let mut rng2 = Pcg64Mcg::seed_from_u64(7);
        let first = rng2.random_range(0..200usize);
        assert_eq!(got[0], first, "first point from the seeded rng");
        // Brute force: recompute min distances from scratch at each step.
        let dist = |a: usize, b: usize| (0..3).map(|k| ((x[(a, k)] - x[(b, k)]) / scales[k]).powi(2)).sum::<f64>();
        let mut want = vec![first];
        while want.len() < 30 {
            let mut best = (0, -1.0);
            for i in 0..200 {
                let m = want.iter().map(|&c| dist(i, c)).fold(f64::INFINITY, f64::min);
                if m > best.1 {
                    best = (i, m);
                }
            }
            want.push(best.0);
        }
        assert_eq!(got, want);
        // Duplicates: only the distinct points come back.
        let dup = Mat::from_fn(12, 1, |i, _| (i % 3) as f64);
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let picks = farthest_point_sampling(dup.as_ref(), &[1.0], 10, &mut rng);
        assert_eq!(picks.len(), 3);
    }
}
