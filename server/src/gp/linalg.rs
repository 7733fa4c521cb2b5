//! The one Cholesky every GP solve goes through, with GPyTorch's jitter ladder, the error type,
//! and the orthogonal weight initialisation of every network (world model and deep kernel).
//!
//! `psd_safe_cholesky` follows gpytorch.utils.cholesky.psd_safe_cholesky: try the plain
//! factorisation; on failure add a diagonal jitter and retry, ×10 per try, a few tries; NaN
//! input is an error at once. One difference: the jitter is relative to the mean diagonal
//! (1e-6 × mean diag to start) rather than GPyTorch's absolute 1e-6 (f32) / 1e-8 (f64), so it
//! means the same thing for an output scale of 1e-3 and of 1e3. Failures are reported as
//! [`GpError`], never as NaN, and a factor with a non-finite entry is rejected too.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch, LltRegularization};
use faer::linalg::cholesky::llt::inverse::{inverse as llt_inverse, inverse_scratch as llt_inverse_scratch};
use faer::linalg::triangular_solve::{solve_lower_triangular_in_place, solve_upper_triangular_in_place};
use faer::reborrow::ReborrowMut;
use faer::{Mat, MatMut, MatRef, Par};
use rand::Rng;
use rand_distr::StandardNormal;

use crate::simd::clear_upper_state;

/// Why a GP computation produced no result.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GpError {
    /// An input or a result held NaN or ±∞.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// The matrix stayed indefinite through the whole jitter ladder.
    #[error("{what}: not positive definite after {tries} jittered retries (last jitter {jitter:e})")]
    NotPositiveDefinite { what: &'static str, tries: usize, jitter: f64 },
    /// Inputs inconsistent with each other (e.g. no data).
    #[error("invalid input: {0}")]
    Invalid(String),
    /// One output of a multi-output model failed.
    #[error("output {index}: {source}")]
    Output { index: usize, source: Box<GpError> },
    /// Stopped by [`RefitConfig::cancel`](super::RefitConfig) (the session is being deleted or
    /// the server is stopping).
    #[error("cancelled")]
    Cancelled,
}

/// Jitter schedule for [`psd_safe_cholesky`]: try `i` (0-based) adds
/// `start_rel · mean(diag) · factor^i` to the diagonal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JitterLadder {
    pub start_rel: f64,
    pub factor: f64,
    /// Retries after the unjittered attempt (GPyTorch's `max_tries`, default 3).
    pub max_tries: usize,
}

impl Default for JitterLadder {
    fn default() -> Self {
        Self { start_rel: 1e-6, factor: 10.0, max_tries: 3 }
    }
}

/// A lower Cholesky factor `L` of `A + jitter·I`.
#[derive(Debug, Clone)]
pub struct Cholesky {
    pub l: Mat<f64>,
    /// The absolute jitter that was added (0 when the plain factorisation succeeded).
    pub jitter: f64,
}

/// Factors the symmetric matrix `a` (only its lower triangle is read).
pub fn psd_safe_cholesky(a: MatRef<'_, f64>, ladder: &JitterLadder, par: Par, what: &'static str) -> Result<Cholesky, GpError> {
    let n = a.nrows();
    assert_eq!(n, a.ncols(), "cholesky of a non-square matrix");
    // Working copy of the lower triangle, by column slices (an indexed double loop costs as
    // much as faer's factorisation at n = 256).
    let mut base = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        let dst = &mut base.col_as_slice_mut(j)[j..];
        match a.col(j).try_as_col_major() {
            Some(c) => dst.copy_from_slice(&c.as_slice()[j..]),
            None => {
                for (i, v) in dst.iter_mut().enumerate() {
                    *v = a[(j + i, j)];
                }
            }
        }
        if dst.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite(what));
        }
    }
    let mean_diag = if n == 0 { 0.0 } else { (0..n).map(|i| base[(i, i)].abs()).sum::<f64>() / n as f64 };
    let mut mem = MemBuffer::new(cholesky_in_place_scratch::<f64>(n, par, Default::default()));
    let mut l = Mat::<f64>::zeros(n, n);
    let mut jitter = 0.0;
    for attempt in 0..=ladder.max_tries {
        if attempt > 0 {
            jitter = ladder.start_rel * mean_diag * ladder.factor.powi(attempt as i32 - 1);
            // An all-zero matrix has no scale to be relative to; give it the relative start itself.
            if jitter == 0.0 {
                jitter = ladder.start_rel * ladder.factor.powi(attempt as i32 - 1);
            }
        }
        for j in 0..n {
            l.col_as_slice_mut(j).copy_from_slice(base.col_as_slice(j));
            l[(j, j)] += jitter;
        }
        let ok = cholesky_in_place(l.as_mut(), LltRegularization::default(), par, MemStack::new(&mut mem), Default::default()).is_ok();
        clear_upper_state();
        if ok {
            // faer may use the strict upper triangle as workspace: clear it so `l` is L itself.
            let mut finite = true;
            for j in 0..n {
                let c = l.col_as_slice_mut(j);
                c[..j].fill(0.0);
                finite &= c[j..].iter().all(|v| v.is_finite());
            }
            if !finite {
                return Err(GpError::NonFinite(what));
            }
            return Ok(Cholesky { l, jitter });
        }
    }
    Err(GpError::NotPositiveDefinite { what, tries: ladder.max_tries, jitter })
}

impl Cholesky {
    pub fn dim(&self) -> usize {
        self.l.nrows()
    }

    /// log det(A + jitter·I) = 2 Σ log L_ii.
    pub fn log_det(&self) -> f64 {
        2.0 * (0..self.dim()).map(|i| self.l[(i, i)].ln()).sum::<f64>()
    }

    /// `rhs ← L⁻¹ rhs`.
    pub fn solve_l_in_place(&self, rhs: MatMut<'_, f64>, par: Par) {
        solve_lower_triangular_in_place(self.l.as_ref(), rhs, par);
        clear_upper_state();
    }

    /// `rhs ← L⁻ᵀ rhs`.
    pub fn solve_lt_in_place(&self, rhs: MatMut<'_, f64>, par: Par) {
        solve_upper_triangular_in_place(self.l.as_ref().transpose(), rhs, par);
        clear_upper_state();
    }

    /// `rhs ← (L Lᵀ)⁻¹ rhs`.
    pub fn solve_in_place(&self, mut rhs: MatMut<'_, f64>, par: Par) {
        self.solve_l_in_place(rhs.rb_mut(), par);
        self.solve_lt_in_place(rhs, par);
    }

    /// `(L Lᵀ)⁻¹ v` for one vector.
    pub fn solve_vec(&self, v: &[f64]) -> Vec<f64> {
        let mut out = v.to_vec();
        self.solve_in_place(MatMut::from_column_major_slice_mut(&mut out, v.len(), 1), Par::Seq);
        out
    }

    /// `(L Lᵀ)⁻¹` as a dense matrix (symmetric): L⁻¹ then L⁻ᵀ L⁻¹, ⅔ n³ flops (two
    /// triangular solves against the identity would be 2 n³).
    pub fn inverse(&self, par: Par) -> Mat<f64> {
        let n = self.dim();
        let mut inv = Mat::<f64>::zeros(n, n);
        let mut mem = MemBuffer::new(llt_inverse_scratch::<f64>(n, par));
        llt_inverse(inv.as_mut(), self.l.as_ref(), par, MemStack::new(&mut mem));
        clear_upper_state();
        // faer writes the lower triangle.
        for j in 0..n {
            for i in j + 1..n {
                inv[(j, i)] = inv[(i, j)];
            }
        }
        inv
    }
}

/// A row-orthonormal (or column-orthonormal) `rows × cols` matrix, row-major, as torch's
/// `orthogonal_` initialises a weight (the world model's networks and the deep kernel's).
///
/// Modified Gram–Schmidt on Gaussian vectors: the layers are at most a few hundred wide, so a
/// dense QR from a linear-algebra crate would buy nothing here.
pub fn orthogonal(rows: usize, cols: usize, rng: &mut impl Rng) -> Vec<f64> {
    let (tall, short) = (rows.max(cols), rows.min(cols));
    let mut q: Vec<Vec<f64>> = (0..short).map(|_| (0..tall).map(|_| rng.sample::<f64, _>(StandardNormal)).collect()).collect();
    for j in 0..short {
        for k in 0..j {
            let dot: f64 = (0..tall).map(|i| q[j][i] * q[k][i]).sum();
            for i in 0..tall {
                q[j][i] -= dot * q[k][i];
            }
        }
        let norm = q[j].iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-12);
        q[j].iter_mut().for_each(|v| *v /= norm);
    }
    let mut out = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            out[r * cols + c] = if rows >= cols { q[c][r] } else { q[r][c] };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn factors_spd_without_jitter_and_solves() {
        let a = Mat::<f64>::from_fn(3, 3, |i, j| [[4.0, 2.0, 0.4], [2.0, 5.0, 1.0], [0.4, 1.0, 3.0]][i][j]);
        let c = psd_safe_cholesky(a.as_ref(), &JitterLadder::default(), Par::Seq, "test").unwrap();
        assert_eq!(c.jitter, 0.0);
        // `l` is L itself: zero above the diagonal, L Lᵀ = A.
        for i in 0..3 {
            for j in 0..3 {
                if j > i {
                    assert_eq!(c.l[(i, j)], 0.0);
                }
                let llt: f64 = (0..3).map(|k| c.l[(i, k)] * c.l[(j, k)]).sum();
                assert!((llt - a[(i, j)]).abs() < 1e-14);
            }
        }
        // A larger one, where faer's blocked path runs.
        let n = 300;
        let big = Mat::<f64>::from_fn(n, n, |i, j| (-(((i as f64) - (j as f64)) / 40.0).powi(2)).exp() + if i == j { 0.1 } else { 0.0 });
        let cb = psd_safe_cholesky(big.as_ref(), &JitterLadder::default(), Par::Seq, "big").unwrap();
        for j in 0..n {
            for i in 0..n {
                if i < j {
                    assert_eq!(cb.l[(i, j)], 0.0);
                }
            }
        }
        for (i, j) in [(0, 0), (5, 3), (299, 250), (150, 151)] {
            let llt: f64 = (0..n).map(|k| cb.l[(i, k)] * cb.l[(j, k)]).sum();
            assert!((llt - big[(i, j)]).abs() < 1e-12);
        }
        let x = c.solve_vec(&[1.0, 2.0, 3.0]);
        for i in 0..3 {
            let ax: f64 = (0..3).map(|j| a[(i, j)] * x[j]).sum();
            assert!((ax - [1.0, 2.0, 3.0][i]).abs() < 1e-12);
        }
        // det = 4(15-1) - 2(6-0.4) + 0.4(2-2) = 56 - 11.2 = 44.8
        assert!((c.log_det() - 44.8f64.ln()).abs() < 1e-12);
    }

    #[test]
    fn singular_psd_matrix_is_rescued_by_jitter() {
        // Rank one: x xᵀ. Needs a jitter.
        let v = [1.0, 2.0, 3.0];
        let a = Mat::<f64>::from_fn(3, 3, |i, j| v[i] * v[j]);
        let c = psd_safe_cholesky(a.as_ref(), &JitterLadder::default(), Par::Seq, "test").unwrap();
        assert!(c.jitter > 0.0 && c.jitter < 1e-3, "jitter {}", c.jitter);
        assert!((0..3).all(|j| (0..3).all(|i| c.l[(i, j)].is_finite())));
    }

    #[test]
    fn indefinite_beyond_the_ladder_and_nan_are_errors() {
        let a = Mat::<f64>::from_fn(2, 2, |i, j| [[1.0, 0.0], [0.0, -1.0]][i][j]);
        match psd_safe_cholesky(a.as_ref(), &JitterLadder::default(), Par::Seq, "indef") {
            Err(GpError::NotPositiveDefinite { what: "indef", tries: 3, .. }) => {}
            other => panic!("expected NotPositiveDefinite, got {other:?}"),
        }
        let mut b = Mat::<f64>::identity(3, 3);
        b[(2, 1)] = f64::NAN;
        assert_eq!(psd_safe_cholesky(b.as_ref(), &JitterLadder::default(), Par::Seq, "nan").unwrap_err(), GpError::NonFinite("nan"));
        b[(2, 1)] = f64::INFINITY;
        assert_eq!(psd_safe_cholesky(b.as_ref(), &JitterLadder::default(), Par::Seq, "inf").unwrap_err(), GpError::NonFinite("inf"));
    }

    #[test]
    fn orthogonal_init_is_orthonormal() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let (r, c) = (6, 4);
        let w = orthogonal(r, c, &mut rng);
        for i in 0..c {
            for j in 0..c {
                let dot: f64 = (0..r).map(|k| w[k * c + i] * w[k * c + j]).sum();
                assert!((dot - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
            }
        }
    }
}
