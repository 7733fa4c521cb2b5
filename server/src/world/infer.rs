//! The planner's forward pass: immutable copies of the trained weights, evaluated with faer
//! products and the vectorised activations of [`crate::simd`].
//!
//! Activations are column-major `batch × features` matrices, so every feature column is
//! contiguous over the batch: bias, activation and LayerNorm statistics all run as long
//! unit-stride loops.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};

use crate::simd;

/// What follows a layer's affine map.
#[derive(Debug, Clone, PartialEq)]
pub enum Post {
    Identity,
    Elu,
    Tanh,
    /// LayerNorm over the features (eps 1e-5, affine) and then tanh: the Q networks' first layer.
    LayerNormTanh {
        gamma: Vec<f32>,
        beta: Vec<f32>,
    },
}

#[derive(Debug, Clone)]
pub struct DenseLayer {
    /// Transposed weight, `in × out` (PyTorch's `out × in` row-major buffer read column-major).
    pub weight_t: Mat<f32>,
    pub bias: Vec<f32>,
    pub post: Post,
}

impl DenseLayer {
    /// Builds a layer from a row-major `out × in` weight buffer, as PyTorch stores it.
    pub fn from_row_major(weight: &[f32], out_dim: usize, in_dim: usize, bias: Vec<f32>, post: Post) -> Self {
        assert_eq!(weight.len(), out_dim * in_dim);
        assert_eq!(bias.len(), out_dim);
        let weight_t = MatRef::from_column_major_slice(weight, in_dim, out_dim).to_owned();
        Self { weight_t, bias, post }
    }

    pub fn in_dim(&self) -> usize {
        self.weight_t.nrows()
    }

    pub fn out_dim(&self) -> usize {
        self.weight_t.ncols()
    }

    pub fn is_finite(&self) -> bool {
        let post_ok = match &self.post {
            Post::LayerNormTanh { gamma, beta } => gamma.iter().chain(beta).all(|v| v.is_finite()),
            _ => true,
        };
        post_ok && self.bias.iter().all(|v| v.is_finite()) && (0..self.weight_t.ncols()).all(|j| self.weight_t.col_as_slice(j).iter().all(|v| v.is_finite()))
    }

    fn forward_into(&self, x: MatRef<'_, f32>, out: &mut Mat<f32>, norm: &mut NormScratch) {
        let rows = x.nrows();
        if out.nrows() != rows || out.ncols() != self.out_dim() {
            *out = Mat::zeros(rows, self.out_dim());
        }
        if rows == 1 && !matches!(self.post, Post::LayerNormTanh { .. }) {
            return self.forward_row(x, out, norm);
        }
        matmul(out.as_mut(), Accum::Replace, x, self.weight_t.as_ref(), 1.0f32, Par::Seq);
        simd::clear_upper_state();
        match &self.post {
            Post::Identity => (0..out.ncols()).for_each(|j| simd::bias_identity(out.col_as_slice_mut(j), self.bias[j])),
            Post::Elu => (0..out.ncols()).for_each(|j| simd::bias_elu(out.col_as_slice_mut(j), self.bias[j])),
            Post::Tanh => (0..out.ncols()).for_each(|j| simd::bias_tanh(out.col_as_slice_mut(j), self.bias[j])),
            Post::LayerNormTanh { gamma, beta } => layer_norm_tanh(out, &self.bias, gamma, beta, norm),
        }
    }

    /// One row (a policy fallback, the predictions along a plan) as the transposed product
    /// `Wᵀ·xᵀ`, which faer runs as a matrix-vector product, and the activation over the whole
    /// row at once: as a one-row matrix product, faer pads the row to a full register tile
    /// (eight rows of work), and the activation would be one call per one-element column.
    fn forward_row(&self, x: MatRef<'_, f32>, out: &mut Mat<f32>, scratch: &mut NormScratch) {
        let NormScratch { row_in, row_out, .. } = scratch;
        row_in.clear();
        row_in.extend((0..x.ncols()).map(|k| x[(0, k)]));
        row_out.clear();
        row_out.resize(self.out_dim(), 0.0);
        let dst = faer::MatMut::from_column_major_slice_mut(row_out, self.out_dim(), 1);
        let rhs = MatRef::from_column_major_slice(row_in, self.in_dim(), 1);
        matmul(dst, Accum::Replace, self.weight_t.as_ref().transpose(), rhs, 1.0f32, Par::Seq);
        simd::clear_upper_state();
        for (v, b) in row_out.iter_mut().zip(&self.bias) {
            *v += b;
        }
        match &self.post {
            Post::Identity => {}
            Post::Elu => simd::bias_elu(row_out, 0.0),
            Post::Tanh => simd::bias_tanh(row_out, 0.0),
            Post::LayerNormTanh { .. } => unreachable!("a LayerNorm row goes through the matrix product"),
        }
        for (j, v) in row_out.iter().enumerate() {
            out[(0, j)] = *v;
        }
    }
}

/// Per-row statistics of a LayerNorm, and a single row's input and output, kept between calls.
#[derive(Default)]
struct NormScratch {
    mean: Vec<f32>,
    sq: Vec<f32>,
    inv_std: Vec<f32>,
    row_in: Vec<f32>,
    row_out: Vec<f32>,
}

fn layer_norm_tanh(out: &mut Mat<f32>, bias: &[f32], gamma: &[f32], beta: &[f32], norm: &mut NormScratch) {
    let (rows, cols) = (out.nrows(), out.ncols());
    let NormScratch { mean, sq, inv_std, .. } = norm;
    mean.clear();
    mean.resize(rows, 0.0);
    sq.clear();
    sq.resize(rows, 0.0);
    for j in 0..cols {
        let b = bias[j];
        for (i, v) in out.col_as_slice_mut(j).iter_mut().enumerate() {
            *v += b;
            mean[i] += *v;
        }
    }
    let inv_n = 1.0 / cols as f32;
    mean.iter_mut().for_each(|m| *m *= inv_n);
    for j in 0..cols {
        for (i, v) in out.col_as_slice(j).iter().enumerate() {
            let d = *v - mean[i];
            sq[i] += d * d;
        }
    }
    // Biased variance and eps 1e-5, as torch.nn.LayerNorm.
    inv_std.clear();
    inv_std.extend(sq.iter().map(|s| 1.0 / (s * inv_n + 1e-5).sqrt()));
    for j in 0..cols {
        let (g, be) = (gamma[j], beta[j]);
        let col = out.col_as_slice_mut(j);
        for i in 0..rows {
            col[i] = (col[i] - mean[i]) * inv_std[i] * g;
        }
        simd::bias_tanh(col, be);
    }
}

/// `[z, a]`: the state-action input of the dynamics, reward and Q networks, one row per sample.
pub fn state_action(z: MatRef<'_, f32>, actions: MatRef<'_, f32>) -> Mat<f32> {
    let mut x = Mat::zeros(0, 0);
    state_action_into(z, actions, &mut x);
    x
}

/// [`state_action`] into `x`, which keeps its buffer when its shape already fits.
pub fn state_action_into(z: MatRef<'_, f32>, actions: MatRef<'_, f32>, x: &mut Mat<f32>) {
    let (rows, ds, da) = (z.nrows(), z.ncols(), actions.ncols());
    if x.nrows() != rows || x.ncols() != ds + da {
        *x = Mat::zeros(rows, ds + da);
    }
    for j in 0..ds {
        x.as_mut().col_mut(j).copy_from(z.col(j));
    }
    for j in 0..da {
        x.as_mut().col_mut(ds + j).copy_from(actions.col(j));
    }
}

/// A feed-forward network as a list of dense layers.
#[derive(Debug, Clone)]
pub struct InferenceMlp {
    pub layers: Vec<DenseLayer>,
}

impl InferenceMlp {
    pub fn in_dim(&self) -> usize {
        self.layers[0].in_dim()
    }

    pub fn out_dim(&self) -> usize {
        self.layers.last().expect("an MLP has layers").out_dim()
    }

    pub fn is_finite(&self) -> bool {
        self.layers.iter().all(DenseLayer::is_finite)
    }

    /// Evaluates the network on `x` (`batch × in`), reusing `scratch` between calls.
    pub fn forward(&self, x: MatRef<'_, f32>, scratch: &mut MlpScratch) -> Mat<f32> {
        let mut out = Mat::zeros(0, 0);
        self.forward_into(x, scratch, &mut out);
        out
    }

    /// [`Self::forward`] into `out`, which keeps its buffer when its shape already fits: with
    /// a scratch and outputs kept across calls, a forward pass allocates nothing.
    pub fn forward_into(&self, x: MatRef<'_, f32>, scratch: &mut MlpScratch, out: &mut Mat<f32>) {
        debug_assert_eq!(x.ncols(), self.in_dim());
        let n = self.layers.len();
        if scratch.buffers.len() < 2 {
            scratch.buffers.resize_with(2, || Mat::zeros(0, 0));
        }
        for (l, layer) in self.layers.iter().enumerate() {
            let (a, b) = scratch.buffers.split_at_mut(1);
            let (src, dst) = if l % 2 == 0 { (&a[0], &mut b[0]) } else { (&b[0], &mut a[0]) };
            let input = if l == 0 { x } else { src.as_ref() };
            if l + 1 == n {
                layer.forward_into(input, out, &mut scratch.norm);
            } else {
                layer.forward_into(input, dst, &mut scratch.norm);
            }
        }
    }

    /// Multiply-adds of one forward pass per batch row.
    pub fn flops_per_row(&self) -> usize {
        self.layers.iter().map(|l| 2 * l.in_dim() * l.out_dim()).sum()
    }

    /// Performs only the products of one forward pass over `rows` rows, on this thread: the
    /// floor that biases, activations and norms add to.
    pub fn matmul_floor(&self, rows: usize) {
        let mut x = Mat::<f32>::zeros(rows, self.in_dim());
        for layer in &self.layers {
            let mut y = Mat::<f32>::zeros(rows, layer.out_dim());
            matmul(y.as_mut(), Accum::Replace, x.as_ref(), layer.weight_t.as_ref(), 1.0f32, Par::Seq);
            x = y;
        }
        std::hint::black_box(&x);
    }
}

/// Reusable activation buffers for [`InferenceMlp::forward`].
#[derive(Default)]
pub struct MlpScratch {
    buffers: Vec<Mat<f32>>,
    norm: NormScratch,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(layer: &DenseLayer, x: &[Vec<f32>]) -> Vec<Vec<f32>> {
        x.iter()
            .map(|row| {
                let mut y: Vec<f32> =
                    (0..layer.out_dim()).map(|o| layer.bias[o] + (0..layer.in_dim()).map(|i| row[i] * layer.weight_t[(i, o)]).sum::<f32>()).collect();
                match &layer.post {
                    Post::Identity => {}
                    Post::Elu => y.iter_mut().for_each(|v| *v = if *v > 0.0 { *v } else { v.exp_m1() }),
                    Post::Tanh => y.iter_mut().for_each(|v| *v = v.tanh()),
                    Post::LayerNormTanh { gamma, beta } => {
                        let n = y.len() as f32;
                        let m = y.iter().sum::<f32>() / n;
                        let var = y.iter().map(|v| (v - m) * (v - m)).sum::<f32>() / n;
                        for (k, v) in y.iter_mut().enumerate() {
                            *v = ((*v - m) / (var + 1e-5).sqrt() * gamma[k] + beta[k]).tanh();
                        }
                    }
                }
                y
            })
            .collect()
    }

    #[test]
    fn forward_matches_a_naive_evaluation() {
        let (i, h, o, rows) = (5usize, 16usize, 3usize, 37usize);
        let w = |n: usize, s: f32| (0..n).map(|k| ((k as f32 * 0.37 + s).sin()) * 0.4).collect::<Vec<f32>>();
        let l0 = DenseLayer::from_row_major(
            &w(h * i, 0.1),
            h,
            i,
            w(h, 0.2),
            Post::LayerNormTanh { gamma: w(h, 0.3).iter().map(|g| 1.0 + g).collect(), beta: w(h, 0.4) },
        );
        let l1 = DenseLayer::from_row_major(&w(h * h, 0.5), h, h, w(h, 0.6), Post::Elu);
        let l2 = DenseLayer::from_row_major(&w(o * h, 0.7), o, h, w(o, 0.8), Post::Identity);
        let mlp = InferenceMlp { layers: vec![l0.clone(), l1.clone(), l2.clone()] };
        let rows_data: Vec<Vec<f32>> = (0..rows).map(|r| w(i, r as f32)).collect();
        let x = Mat::from_fn(rows, i, |r, c| rows_data[r][c]);
        let got = mlp.forward(x.as_ref(), &mut MlpScratch::default());
        let want = naive(&l2, &naive(&l1, &naive(&l0, &rows_data)));
        for r in 0..rows {
            for c in 0..o {
                assert!((got[(r, c)] - want[r][c]).abs() < 1e-5, "({r},{c}): {} vs {}", got[(r, c)], want[r][c]);
            }
        }
        assert!(mlp.is_finite());

        // One row at a time (the matrix-vector path), and a tanh head, against the same.
        let l3 = DenseLayer::from_row_major(&w(o * h, 0.9), o, h, w(o, 1.0), Post::Tanh);
        let head = InferenceMlp { layers: vec![l1.clone(), l3.clone()] };
        let hidden: Vec<Vec<f32>> = (0..rows).map(|r| w(h, 0.5 * r as f32)).collect();
        let want_head = naive(&l3, &naive(&l1, &hidden));
        let mut scratch = MlpScratch::default();
        for r in 0..rows {
            let one = mlp.forward(x.as_ref().subrows(r, 1), &mut scratch);
            let z = Mat::from_fn(1, h, |_, c| hidden[r][c]);
            let one_head = head.forward(z.as_ref(), &mut scratch);
            for c in 0..o {
                assert!((one[(0, c)] - want[r][c]).abs() < 1e-5, "row {r} alone, {c}: {} vs {}", one[(0, c)], want[r][c]);
                assert!((one_head[(0, c)] - want_head[r][c]).abs() < 1e-5, "tanh head, row {r}, {c}: {} vs {}", one_head[(0, c)], want_head[r][c]);
            }
        }
    }
}
