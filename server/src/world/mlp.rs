//! Trainable three-layer networks with hand-written backpropagation over faer products.
//!
//! Hand-written because a general CPU autograd (candle's) takes 390–430 ms per TD-MPC update
//! at the reference size (scalar `expm1f`/`tanhf` activations, an allocation and a page fault
//! per op, rayon spin-waits), four times the Python reference. These networks are small and fixed in shape, so the backward pass is a few
//! products per layer, written out below and checked against finite differences in the tests.

use faer::linalg::matmul::matmul;
use faer::prelude::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rand::Rng;

use super::infer::{DenseLayer, InferenceMlp, Post};
use crate::gp::linalg::orthogonal;
use crate::simd;

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Kind {
    /// Linear-ELU-Linear-ELU-Linear.
    Mlp,
    /// Linear-LayerNorm-Tanh-Linear-ELU-Linear, last layer zero-initialised (the twin Qs).
    Q,
    /// Linear-ELU-Linear-ELU-Linear-Tanh: actions in [-1, 1].
    Policy,
}

/// Weights and biases of the three layers (weights stored transposed, `in × out`), plus the
/// LayerNorm affine parameters of a Q network. Gradients and Adam moments use the same type.
#[derive(Clone, Debug)]
pub struct Params {
    pub w: [Mat<f32>; 3],
    pub b: [Vec<f32>; 3],
    pub gamma: Vec<f32>,
    pub beta: Vec<f32>,
}

impl Params {
    fn zeros_like(p: &Params) -> Params {
        Params {
            w: [0, 1, 2].map(|i| Mat::zeros(p.w[i].nrows(), p.w[i].ncols())),
            b: [0, 1, 2].map(|i| vec![0.0; p.b[i].len()]),
            gamma: vec![0.0; p.gamma.len()],
            beta: vec![0.0; p.beta.len()],
        }
    }

    /// Sets every gradient to zero, keeping the buffers.
    pub fn fill_zero(&mut self) {
        for sl in self.slices_mut() {
            sl.fill(0.0);
        }
    }

    /// Every scalar, in a fixed order, for elementwise updates.
    fn slices_mut(&mut self) -> Vec<&mut [f32]> {
        let mut v: Vec<&mut [f32]> = Vec::new();
        for w in self.w.iter_mut() {
            // Owned faer matrices are column-major with padded columns: one slice per column.
            let (rows, cols, stride) = (w.nrows(), w.ncols(), w.col_stride() as usize);
            let base = w.as_ptr_mut();
            for j in 0..cols {
                // SAFETY: column j occupies [j·stride, j·stride + rows) of the allocation, the
                // columns are disjoint since stride ≥ rows, and `w` stays borrowed mutably for
                // the slices' lifetime.
                v.push(unsafe { std::slice::from_raw_parts_mut(base.add(j * stride), rows) });
            }
        }
        for b in self.b.iter_mut() {
            v.push(b.as_mut_slice());
        }
        v.push(self.gamma.as_mut_slice());
        v.push(self.beta.as_mut_slice());
        v
    }

    fn slices(&self) -> Vec<&[f32]> {
        let mut v: Vec<&[f32]> = Vec::new();
        for w in self.w.iter() {
            for j in 0..w.ncols() {
                v.push(w.col_as_slice(j));
            }
        }
        for b in self.b.iter() {
            v.push(b.as_slice());
        }
        v.push(self.gamma.as_slice());
        v.push(self.beta.as_slice());
        v
    }

    pub fn sq_norm(&self) -> f64 {
        self.slices().iter().flat_map(|s| s.iter()).map(|&x| (x as f64) * (x as f64)).sum()
    }

    pub fn scale(&mut self, s: f32) {
        for sl in self.slices_mut() {
            sl.iter_mut().for_each(|x| *x *= s);
        }
    }

    pub fn is_finite(&self) -> bool {
        self.slices().iter().all(|s| s.iter().all(|x| x.is_finite()))
    }

    /// `self ← (1 − tau)·self + tau·other`.
    pub fn polyak_from(&mut self, other: &Params, tau: f32) {
        let src = other.slices();
        for (d, s) in self.slices_mut().into_iter().zip(src) {
            d.iter_mut().zip(s).for_each(|(d, s)| *d = (1.0 - tau) * *d + tau * s);
        }
    }
}

/// One tensor of a saved model, in PyTorch's layout (row-major; a weight is `out × in`).
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

impl Params {
    /// The tensors of these parameters under `prefix`, named as `torch.nn.Sequential` would
    /// name them (`0.weight`, `0.bias`, ..., `ln.weight`/`ln.bias` for a Q's LayerNorm), so a
    /// checkpoint reads naturally from Python.
    pub fn named(&self, prefix: &str) -> Vec<NamedTensor> {
        let mut out = Vec::new();
        for l in 0..3 {
            let w = &self.w[l];
            // Stored transposed (`in × out`, column-major): its columns are the rows of `out × in`.
            let data = (0..w.ncols()).flat_map(|j| w.col_as_slice(j).iter().copied()).collect();
            out.push(NamedTensor { name: format!("{prefix}{l}.weight"), shape: vec![w.ncols(), w.nrows()], data });
            out.push(NamedTensor { name: format!("{prefix}{l}.bias"), shape: vec![self.b[l].len()], data: self.b[l].clone() });
        }
        if !self.gamma.is_empty() {
            out.push(NamedTensor { name: format!("{prefix}ln.weight"), shape: vec![self.gamma.len()], data: self.gamma.clone() });
            out.push(NamedTensor { name: format!("{prefix}ln.bias"), shape: vec![self.beta.len()], data: self.beta.clone() });
        }
        out
    }

    /// Parameters of the same shapes as `self`, read from `tensors` (names as [`Self::named`]).
    pub fn from_named(&self, prefix: &str, tensors: &std::collections::HashMap<String, NamedTensor>) -> Result<Params, String> {
        let mut out = self.clone();
        for want in self.named(prefix) {
            let got = tensors.get(&want.name).ok_or_else(|| format!("tensor {} is missing", want.name))?;
            if got.shape != want.shape || got.data.len() != want.data.len() {
                return Err(format!("tensor {}: shape {:?}, this session needs {:?}", want.name, got.shape, want.shape));
            }
            let rest = &want.name[prefix.len()..];
            match rest {
                "ln.weight" => out.gamma.copy_from_slice(&got.data),
                "ln.bias" => out.beta.copy_from_slice(&got.data),
                _ => {
                    let l: usize = rest[..1].parse().map_err(|_| format!("tensor {}: unknown name", want.name))?;
                    if rest.ends_with("weight") {
                        let (o, i) = (want.shape[0], want.shape[1]);
                        out.w[l] = Mat::from_fn(i, o, |r, c| got.data[c * i + r]);
                    } else {
                        out.b[l].copy_from_slice(&got.data);
                    }
                }
            }
        }
        Ok(out)
    }
}

/// Activations a forward pass keeps for its backward pass, and the backward pass's buffers.
/// The caller owns it and reuses it from one update to the next: once the shapes are known a
/// training step allocates nothing (faer's rule: workspaces passed in, none on hot paths).
pub struct Tape {
    /// The input rows; callers write them with [`Tape::input`].
    x: Mat<f32>,
    /// Q only (else no columns): normalised pre-activations and per-row inverse std of layer 0.
    xhat: Mat<f32>,
    rstd: Vec<f32>,
    h1: Mat<f32>,
    h2: Mat<f32>,
    /// Network output (after the final tanh for a policy).
    pub y: Mat<f32>,
    /// dL/dy, which the caller writes ([`Tape::output_grad`]) before the backward pass; a
    /// policy's becomes dL/d(pre-tanh) in it.
    dy: Mat<f32>,
    /// Q only: dL/d(LayerNorm output), kept for the γ and β gradients.
    dv: Mat<f32>,
    dh2: Mat<f32>,
    dh1: Mat<f32>,
    /// Per-row scratch (the LayerNorm's means).
    m1: Vec<f32>,
    m2: Vec<f32>,
}

impl Default for Tape {
    fn default() -> Self {
        let e = || Mat::zeros(0, 0);
        Self { x: e(), xhat: e(), rstd: Vec::new(), h1: e(), h2: e(), y: e(), dy: e(), dv: e(), dh2: e(), dh1: e(), m1: Vec::new(), m2: Vec::new() }
    }
}

impl Tape {
    /// The input buffer, shaped `rows × cols`, for the caller to fill before [`Net::forward`].
    pub fn input(&mut self, rows: usize, cols: usize) -> &mut Mat<f32> {
        shape(&mut self.x, rows, cols);
        &mut self.x
    }

    /// Copies `x` in as the input.
    pub fn set_input(&mut self, x: MatRef<'_, f32>) {
        self.input(x.nrows(), x.ncols()).copy_from(x);
    }

    pub fn x(&self) -> &Mat<f32> {
        &self.x
    }

    /// dL/dy for [`Net::backward`], shaped as the output of the last forward pass.
    pub fn output_grad(&mut self) -> &mut Mat<f32> {
        &mut self.dy
    }

    /// The output of the last forward pass, and its gradient to fill.
    pub fn output_and_grad(&mut self) -> (&Mat<f32>, &mut Mat<f32>) {
        (&self.y, &mut self.dy)
    }

    /// Views of every per-row buffer.
    fn rows(&mut self) -> Rows<'_> {
        Rows {
            x: self.x.as_ref(),
            xhat: self.xhat.as_mut(),
            rstd: &mut self.rstd,
            h1: self.h1.as_mut(),
            h2: self.h2.as_mut(),
            y: self.y.as_mut(),
            dy: self.dy.as_mut(),
            dv: self.dv.as_mut(),
            dh2: self.dh2.as_mut(),
            dh1: self.dh1.as_mut(),
            m1: &mut self.m1,
            m2: &mut self.m2,
        }
    }
}

/// One block of a tape's rows: each row of a pass depends on its own input row only (the
/// LayerNorm normalises within a row), so blocks run on separate threads with nothing shared.
struct Rows<'a> {
    x: MatRef<'a, f32>,
    xhat: MatMut<'a, f32>,
    rstd: &'a mut [f32],
    h1: MatMut<'a, f32>,
    h2: MatMut<'a, f32>,
    y: MatMut<'a, f32>,
    dy: MatMut<'a, f32>,
    dv: MatMut<'a, f32>,
    dh2: MatMut<'a, f32>,
    dh1: MatMut<'a, f32>,
    m1: &'a mut [f32],
    m2: &'a mut [f32],
}

impl<'a> Rows<'a> {
    fn len(&self) -> usize {
        self.x.nrows()
    }

    fn split(self, mid: usize) -> (Rows<'a>, Rows<'a>) {
        let (x0, x1) = self.x.split_at_row(mid);
        let (xhat0, xhat1) = self.xhat.split_at_row_mut(mid);
        let (rstd0, rstd1) = self.rstd.split_at_mut(mid);
        let (h10, h11) = self.h1.split_at_row_mut(mid);
        let (h20, h21) = self.h2.split_at_row_mut(mid);
        let (y0, y1) = self.y.split_at_row_mut(mid);
        let (dy0, dy1) = self.dy.split_at_row_mut(mid);
        let (dv0, dv1) = self.dv.split_at_row_mut(mid);
        let (dh20, dh21) = self.dh2.split_at_row_mut(mid);
        let (dh10, dh11) = self.dh1.split_at_row_mut(mid);
        let (m10, m11) = self.m1.split_at_mut(mid);
        let (m20, m21) = self.m2.split_at_mut(mid);
        (
            Rows { x: x0, xhat: xhat0, rstd: rstd0, h1: h10, h2: h20, y: y0, dy: dy0, dv: dv0, dh2: dh20, dh1: dh10, m1: m10, m2: m20 },
            Rows { x: x1, xhat: xhat1, rstd: rstd1, h1: h11, h2: h21, y: y1, dy: dy1, dv: dv1, dh2: dh21, dh1: dh11, m1: m11, m2: m21 },
        )
    }
}

/// Fewer rows than this per thread are not worth a hand-off.
const MIN_BLOCK_ROWS: usize = 64;

/// Runs `f` on one block of `rows` (and of `dx`, when given) per thread of the current rayon
/// pool, blocks of whole 16-row SIMD groups. A block's products are sequential faer products
/// over its rows; cutting rows never changes the order of any entry's sum, so the bits do not
/// depend on the thread count (the tests check it). faer's own parallel product does change
/// them, and at these shapes gains ~1.3× on two threads, against ~1.9× for independent blocks
/// that hand off once per pass instead of once per product.
fn in_row_blocks(rows: Rows<'_>, dx: Option<MatMut<'_, f32>>, threads: usize, f: &(dyn Fn(Rows<'_>, Option<MatMut<'_, f32>>) + Sync)) {
    let n = rows.len();
    if threads < 2 || n < 2 * MIN_BLOCK_ROWS {
        f(rows, dx);
        return;
    }
    let left = threads / 2;
    let mid = (n * left / threads).next_multiple_of(16).min(n);
    let (r0, r1) = rows.split(mid);
    let (d0, d1) = match dx {
        Some(d) => {
            let (a, b) = d.split_at_row_mut(mid);
            (Some(a), Some(b))
        }
        None => (None, None),
    };
    rayon::join(|| in_row_blocks(r0, d0, left, f), || in_row_blocks(r1, d1, threads - left, f));
}

#[derive(Clone, Debug)]
pub struct Net {
    pub kind: Kind,
    pub p: Params,
}

/// Gives `m` the shape `rows × cols`, keeping its buffer when the shape is already right
/// (its contents are then whatever the last use left: every caller overwrites them).
pub fn shape(m: &mut Mat<f32>, rows: usize, cols: usize) {
    if m.nrows() != rows || m.ncols() != cols {
        *m = Mat::zeros(rows, cols);
    }
}

/// `c ← c + a·b` (`accum` Add) or `c ← a·b` (Replace) on every thread of the current rayon
/// pool: the output cut into one block of rows (or of columns, when it is wide and short) per
/// thread, each a sequential faer product; as [`in_row_blocks`], the bits do not depend on the
/// thread count. For the weight gradients, whose inner dimension is the batch.
fn matmul_blocks(c: MatMut<'_, f32>, accum: Accum, a: MatRef<'_, f32>, b: MatRef<'_, f32>, threads: usize) {
    /// Below this many multiply-adds a product is not worth a hand-off between threads.
    const MIN_SPLIT: usize = 1 << 21;
    let (m, k, n) = (c.nrows(), a.ncols(), c.ncols());
    if threads < 2 || m * k * n < MIN_SPLIT {
        matmul(c, accum, a, b, 1.0f32, Par::Seq);
        return;
    }
    let left = threads / 2;
    if m >= n {
        let mid = (m * left / threads).next_multiple_of(16).min(m);
        let (c0, c1) = c.split_at_row_mut(mid);
        let (a0, a1) = a.split_at_row(mid);
        rayon::join(|| matmul_blocks(c0, accum, a0, b, left), || matmul_blocks(c1, accum, a1, b, threads - left));
    } else {
        let mid = n * left / threads;
        let (c0, c1) = c.split_at_col_mut(mid);
        let (b0, b1) = b.split_at_col(mid);
        rayon::join(|| matmul_blocks(c0, accum, a, b0, left), || matmul_blocks(c1, accum, a, b1, threads - left));
    }
    simd::clear_upper_state();
}

/// `c ← a·b` within one block of rows.
fn product(c: MatMut<'_, f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    matmul(c, Accum::Replace, a, b, 1.0f32, Par::Seq);
    simd::clear_upper_state();
}

/// `c ← c + a·b` over the whole batch.
fn accumulate(c: &mut Mat<f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    matmul_blocks(c.as_mut(), Accum::Add, a, b, rayon::current_num_threads());
    simd::clear_upper_state();
}

/// Column `j` of a column-major view, as a slice.
fn col_mut<'a>(m: &'a mut MatMut<'_, f32>, j: usize) -> &'a mut [f32] {
    m.rb_mut().col_mut(j).try_as_col_major_mut().expect("column-major").as_slice_mut()
}

fn col<'a>(m: &'a MatMut<'_, f32>, j: usize) -> &'a [f32] {
    m.rb().col(j).try_as_col_major().expect("column-major").as_slice()
}

/// Columns reduced together by [`add_col_sums`] and [`add_col_dots`].
const COLS_AT_ONCE: usize = 8;

/// `acc[j] += Σ_i a[i, j]` (or `Σ_i a[i, j]·b[i, j]` with `DOT`). Each column is summed in row
/// order from −0.0, exactly as `Iterator::sum` does (so the bits are those of the plain loop),
/// but eight columns at a time: eight independent chains of additions instead of one, which
/// the plain loop is bound by (float addition cannot be reordered, so it cannot be vectorised
/// within a column).
fn add_col_reductions<const DOT: bool>(acc: &mut [f32], a: &Mat<f32>, b: &Mat<f32>) {
    for (c, acc) in acc.chunks_mut(COLS_AT_ONCE).enumerate() {
        let j0 = c * COLS_AT_ONCE;
        let cols: Vec<(&[f32], &[f32])> = (0..acc.len()).map(|k| (a.col_as_slice(j0 + k), if DOT { b.col_as_slice(j0 + k) } else { &[] })).collect();
        let mut s = [-0.0f32; COLS_AT_ONCE];
        for i in 0..a.nrows() {
            for (s, (x, y)) in s.iter_mut().zip(&cols) {
                *s += if DOT { x[i] * y[i] } else { x[i] };
            }
        }
        acc.iter_mut().zip(s).for_each(|(a, s)| *a += s);
    }
}

fn add_col_sums(acc: &mut [f32], m: &Mat<f32>) {
    add_col_reductions::<false>(acc, m, m);
}

fn add_col_dots(acc: &mut [f32], a: &Mat<f32>, b: &Mat<f32>) {
    add_col_reductions::<true>(acc, a, b);
}

/// In place: `g ← g · elu'(u)`, with elu'(u) computed from the ELU output h = elu(u).
fn elu_backward(g: &mut MatMut<'_, f32>, h: &MatMut<'_, f32>) {
    for j in 0..g.ncols() {
        simd::elu_grad(col_mut(g, j), col(h, j));
    }
}

/// In place: `g ← g · (1 − y²)` for y = tanh(u).
fn tanh_backward(g: &mut MatMut<'_, f32>, y: &MatMut<'_, f32>) {
    for j in 0..g.ncols() {
        simd::tanh_grad(col_mut(g, j), col(y, j));
    }
}

impl Net {
    pub fn new(kind: Kind, in_dim: usize, hidden: usize, out_dim: usize, rng: &mut impl Rng) -> Self {
        let dims = [(in_dim, hidden), (hidden, hidden), (hidden, out_dim)];
        let w = [0, 1, 2].map(|l| {
            let (i, o) = dims[l];
            if l == 2 && kind == Kind::Q {
                Mat::zeros(i, o)
            } else {
                // torch's orthogonal_ on the (out × in) weight; stored transposed.
                let rm: Vec<f32> = orthogonal(o, i, rng).into_iter().map(|v| v as f32).collect();
                MatRef::from_column_major_slice(&rm, i, o).to_owned()
            }
        });
        let b = [0, 1, 2].map(|l| vec![0.0; dims[l].1]);
        let (gamma, beta) = if kind == Kind::Q { (vec![1.0; hidden], vec![0.0; hidden]) } else { (Vec::new(), Vec::new()) };
        Self { kind, p: Params { w, b, gamma, beta } }
    }

    pub fn in_dim(&self) -> usize {
        self.p.w[0].nrows()
    }

    /// Shapes every buffer of `tape` for its input's rows.
    fn prepare(&self, tape: &mut Tape) {
        let (rows, hidden, out) = (tape.x.nrows(), self.p.w[0].ncols(), self.p.w[2].ncols());
        let q_cols = if self.kind == Kind::Q { hidden } else { 0 };
        for (m, cols) in
            [(&mut tape.h1, hidden), (&mut tape.h2, hidden), (&mut tape.dh1, hidden), (&mut tape.dh2, hidden), (&mut tape.xhat, q_cols), (&mut tape.dv, q_cols)]
        {
            shape(m, rows, cols);
        }
        shape(&mut tape.y, rows, out);
        shape(&mut tape.dy, rows, out);
        for v in [&mut tape.rstd, &mut tape.m1, &mut tape.m2] {
            v.resize(rows, 0.0);
        }
    }

    /// Forward pass over the tape's input, keeping what the backward pass needs; blocks of
    /// rows on every thread of the current pool.
    pub fn forward(&self, tape: &mut Tape) {
        self.prepare(tape);
        in_row_blocks(tape.rows(), None, rayon::current_num_threads(), &|r, _| self.forward_rows(r));
    }

    fn forward_rows(&self, r: Rows<'_>) {
        let Rows { x, mut xhat, rstd, mut h1, mut h2, mut y, m1: mean, m2: var, .. } = r;
        product(h1.rb_mut(), x, self.p.w[0].as_ref());
        let hidden = h1.ncols();
        match self.kind {
            Kind::Q => {
                mean.fill(0.0);
                for j in 0..hidden {
                    simd::add_bias_and_sum(col_mut(&mut h1, j), self.p.b[0][j], mean);
                }
                mean.iter_mut().for_each(|m| *m /= hidden as f32);
                var.fill(0.0);
                for j in 0..hidden {
                    simd::add_squared_deviations(col(&h1, j), mean, var);
                }
                // Biased variance and eps 1e-5, as torch.nn.LayerNorm.
                for (r, s) in rstd.iter_mut().zip(var.iter()) {
                    *r = 1.0 / (s / hidden as f32 + 1e-5).sqrt();
                }
                for j in 0..hidden {
                    simd::normalise_affine_tanh(col_mut(&mut h1, j), col_mut(&mut xhat, j), mean, rstd, self.p.gamma[j], self.p.beta[j]);
                }
            }
            _ => {
                for j in 0..hidden {
                    simd::bias_elu(col_mut(&mut h1, j), self.p.b[0][j]);
                }
            }
        }
        product(h2.rb_mut(), h1.rb(), self.p.w[1].as_ref());
        for j in 0..h2.ncols() {
            simd::bias_elu(col_mut(&mut h2, j), self.p.b[1][j]);
        }
        product(y.rb_mut(), h2.rb(), self.p.w[2].as_ref());
        for j in 0..y.ncols() {
            if self.kind == Kind::Policy {
                simd::bias_tanh(col_mut(&mut y, j), self.p.b[2][j]);
            } else {
                simd::bias_identity(col_mut(&mut y, j), self.p.b[2][j]);
            }
        }
    }

    /// Backward pass from the tape's [`Tape::output_grad`]: adds the parameter gradients to
    /// `grads` when given, and writes the gradient with respect to the input into `dx` when
    /// given. [`Self::backward_inputs`] then [`Self::add_weight_grads`].
    pub fn backward(&self, tape: &mut Tape, grads: Option<&mut Params>, dx: Option<&mut Mat<f32>>) {
        self.backward_inputs(tape, dx);
        if let Some(g) = grads {
            self.add_weight_grads(tape, g);
        }
    }

    /// The per-row part of the backward pass, in blocks of rows on every thread: the
    /// gradients with respect to each layer's output, and the input gradient into `dx`.
    pub fn backward_inputs(&self, tape: &mut Tape, dx: Option<&mut Mat<f32>>) {
        let dx = dx.map(|dx| {
            shape(dx, tape.x.nrows(), tape.x.ncols());
            dx.as_mut()
        });
        in_row_blocks(tape.rows(), dx, rayon::current_num_threads(), &|r, dx| self.backward_rows(r, dx));
    }

    fn backward_rows(&self, r: Rows<'_>, dx: Option<MatMut<'_, f32>>) {
        let Rows { xhat, rstd, h1, h2, y, mut dy, mut dv, mut dh2, mut dh1, m1, m2, .. } = r;
        if self.kind == Kind::Policy {
            tanh_backward(&mut dy, &y);
        }
        product(dh2.rb_mut(), dy.rb(), self.p.w[2].as_ref().transpose());
        elu_backward(&mut dh2, &h2);
        product(dh1.rb_mut(), dh2.rb(), self.p.w[1].as_ref().transpose());
        match self.kind {
            Kind::Q => {
                // dxhat = dv·γ; du = rstd·(dxhat − mean(dxhat) − xhat·mean(dxhat·xhat)).
                let hidden = dh1.ncols();
                m1.fill(0.0);
                m2.fill(0.0);
                for j in 0..hidden {
                    simd::tanh_scale_and_sum_with(col_mut(&mut dh1, j), col_mut(&mut dv, j), col(&h1, j), col(&xhat, j), self.p.gamma[j], m1, m2);
                }
                let inv = 1.0 / hidden as f32;
                for j in 0..hidden {
                    simd::layer_norm_grad(col_mut(&mut dh1, j), col(&xhat, j), rstd, m1, m2, inv);
                }
            }
            _ => elu_backward(&mut dh1, &h1),
        }
        if let Some(dx) = dx {
            product(dx, dh1.rb(), self.p.w[0].as_ref().transpose());
        }
    }

    /// Adds the weight, bias (and LayerNorm) gradients of the last [`Self::backward_inputs`]
    /// to `g`: sums over the whole batch, so per output block rather than per row block.
    pub fn add_weight_grads(&self, tape: &Tape, g: &mut Params) {
        // Each gradient buffer is written by one task in the same order as a serial pass, so
        // the bits do not depend on how the tasks are scheduled.
        let Params { w: [w0, w1, w2], b: [b0, b1, b2], gamma, beta } = g;
        let q = self.kind == Kind::Q;
        rayon::join(
            || accumulate(w1, tape.h1.as_ref().transpose(), tape.dh2.as_ref()),
            || {
                rayon::join(
                    || {
                        accumulate(w2, tape.h2.as_ref().transpose(), tape.dy.as_ref());
                        add_col_sums(b2, &tape.dy);
                        add_col_sums(b1, &tape.dh2);
                    },
                    || {
                        accumulate(w0, tape.x.as_ref().transpose(), tape.dh1.as_ref());
                        add_col_sums(b0, &tape.dh1);
                        if q {
                            add_col_dots(gamma, &tape.dv, &tape.xhat);
                            add_col_sums(beta, &tape.dv);
                        }
                    },
                )
            },
        );
    }

    pub fn zero_grads(&self) -> Params {
        Params::zeros_like(&self.p)
    }

    pub fn to_inference(&self) -> InferenceMlp {
        let post0 = match self.kind {
            Kind::Q => Post::LayerNormTanh { gamma: self.p.gamma.clone(), beta: self.p.beta.clone() },
            _ => Post::Elu,
        };
        let post2 = if self.kind == Kind::Policy { Post::Tanh } else { Post::Identity };
        let layer = |l: usize, post: Post| DenseLayer { weight_t: self.p.w[l].clone(), bias: self.p.b[l].clone(), post };
        InferenceMlp { layers: vec![layer(0, post0), layer(1, Post::Elu), layer(2, post2)] }
    }
}

/// One matrix product of a training step: `c (m × n) ← / += a (m × k) · b (k × n)`, with the
/// operands laid out as the step has them (a transposed view reads a column-major matrix by
/// rows).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Product {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub a_transposed: bool,
    pub b_transposed: bool,
    pub accumulate: bool,
}

impl Product {
    pub fn flops(&self) -> f64 {
        2.0 * (self.m * self.k * self.n) as f64
    }
}

impl Net {
    /// The products of a forward pass over `rows` rows, then (when `backward`) of the backward
    /// pass, with the weight gradients when `grads` and the input gradient when `input_grad`,
    /// in the order [`Net::forward`] and [`Net::backward`] run them.
    pub fn products(&self, rows: usize, backward: bool, grads: bool, input_grad: bool) -> Vec<Product> {
        let dims: [(usize, usize); 3] = [0, 1, 2].map(|l| (self.p.w[l].nrows(), self.p.w[l].ncols()));
        let p = |m, k, n, a_transposed, b_transposed, accumulate| Product { m, k, n, a_transposed, b_transposed, accumulate };
        let mut v: Vec<Product> = dims.iter().map(|&(i, o)| p(rows, i, o, false, false, false)).collect();
        if backward {
            for l in (0..3).rev() {
                let (i, o) = dims[l];
                if grads {
                    v.push(p(i, rows, o, true, false, true));
                }
                if l > 0 || input_grad {
                    v.push(p(rows, o, i, false, true, false));
                }
            }
        }
        v
    }
}

/// Runs only `products` on buffers allocated once, on every thread of the current pool with a
/// single hand-off: each thread computes its block of every product in turn (rows of the
/// output, or columns of a wide, short one). The floor under a training step: the same
/// products at the rate this machine reaches when nothing else is done between them.
pub fn run_products(products: &[Product]) {
    let side = |f: fn(&Product) -> usize| products.iter().map(f).max().unwrap_or(0);
    let (a, b) = {
        let (rows, cols) = (side(|p| p.m.max(p.k)).max(1), side(|p| p.k.max(p.n)).max(1));
        (Mat::<f32>::zeros(rows, cols), Mat::<f32>::zeros(rows, cols))
    };
    let threads = rayon::current_num_threads();
    let block = |t: usize| {
        let mut c = Mat::<f32>::zeros(side(|p| p.m).max(1), side(|p| p.n).max(1));
        for p in products {
            // This thread's block of the output: rows, or columns of a wide, short output.
            let cut = |len: usize| {
                let per = len.div_ceil(threads).next_multiple_of(16);
                ((t * per).min(len), ((t + 1) * per).min(len))
            };
            let (rows, cols) = if p.m >= p.n { (cut(p.m), (0, p.n)) } else { ((0, p.m), cut(p.n)) };
            let (m, n) = (rows.1 - rows.0, cols.1 - cols.0);
            if m == 0 || n == 0 {
                continue;
            }
            let a = if p.a_transposed { a.as_ref().submatrix(0, rows.0, p.k, m).transpose() } else { a.as_ref().submatrix(rows.0, 0, m, p.k) };
            let b = if p.b_transposed { b.as_ref().submatrix(cols.0, 0, n, p.k).transpose() } else { b.as_ref().submatrix(0, cols.0, p.k, n) };
            let accum = if p.accumulate { Accum::Add } else { Accum::Replace };
            matmul(c.as_mut().submatrix_mut(0, 0, m, n), accum, a, b, 1.0f32, Par::Seq);
        }
        simd::clear_upper_state();
        std::hint::black_box(&c);
    };
    use rayon::prelude::*;
    (0..threads).into_par_iter().for_each(block);
}

/// Adam (torch defaults: β = (0.9, 0.999), ε = 1e-8, no weight decay).
pub struct Adam {
    lr: f32,
    t: i32,
    m: Params,
    v: Params,
}

impl Adam {
    pub fn new(net: &Net, lr: f32) -> Self {
        Self { lr, t: 0, m: Params::zeros_like(&net.p), v: Params::zeros_like(&net.p) }
    }

    /// Steps taken, first and second moments (torch's `step`, `exp_avg`, `exp_avg_sq`).
    pub fn state(&self) -> (i32, &Params, &Params) {
        (self.t, &self.m, &self.v)
    }

    pub fn set_state(&mut self, t: i32, m: Params, v: Params) {
        (self.t, self.m, self.v) = (t, m, v);
    }

    pub fn step(&mut self, net: &mut Net, grads: &Params) {
        const B1: f32 = 0.9;
        const B2: f32 = 0.999;
        self.t += 1;
        let c1 = 1.0 / (1.0 - B1.powi(self.t));
        let c2 = 1.0 / (1.0 - B2.powi(self.t));
        let lr = self.lr;
        let gs = grads.slices();
        let ms = self.m.slices_mut();
        let vs = self.v.slices_mut();
        for (((p, g), m), v) in net.p.slices_mut().into_iter().zip(gs).zip(ms).zip(vs) {
            adam_tensor(p, g, m, v, [B1, B2, lr, c1, c2]);
        }
    }
}

crate::simd::multiversion! {
    /// One tensor's Adam step, `k = [β1, β2, lr, 1/(1 − β1^t), 1/(1 − β2^t)]`: element-wise
    /// and exactly rounded (no fused operations), so its bits are the same at every vector width.
    fn adam_tensor(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: [f32; 5]) {
        let [b1, b2, lr, c1, c2] = k;
        for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= lr * (*m * c1) / ((*v * c2).sqrt() + 1e-8);
        }
    }
}

/// Scales `grads` so that their L2 norm is at most `max_norm` (torch's `clip_grad_norm_`).
pub fn clip_grad_norm(grads: &mut Params, max_norm: f32) {
    let norm = grads.sq_norm().sqrt();
    if norm > max_norm as f64 {
        grads.scale((max_norm as f64 / (norm + 1e-6)) as f32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::StandardNormal;

    /// Loss = Σ c_ij · y_ij for fixed c: its gradient wrt y is c.
    fn loss(net: &Net, x: &Mat<f32>, c: &Mat<f32>) -> f64 {
        let mut tape = Tape::default();
        tape.set_input(x.as_ref());
        net.forward(&mut tape);
        let y = tape.y;
        (0..y.nrows()).flat_map(|i| (0..y.ncols()).map(move |j| (i, j))).map(|(i, j)| (y[(i, j)] * c[(i, j)]) as f64).sum()
    }

    #[test]
    fn backward_matches_finite_differences_for_every_kind() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for kind in [Kind::Mlp, Kind::Q, Kind::Policy] {
            let (i, h, o, rows) = (4, 8, 3, 5);
            let mut net = Net::new(kind, i, h, o, &mut rng);
            // Non-zero last layer and biases so that every path carries gradient.
            for l in 0..3 {
                for j in 0..net.p.w[l].ncols() {
                    for v in net.p.w[l].col_as_slice_mut(j) {
                        *v += 0.3 * rng.sample::<f32, _>(StandardNormal);
                    }
                }
                net.p.b[l].iter_mut().for_each(|b| *b = 0.2 * rng.sample::<f32, _>(StandardNormal));
            }
            if kind == Kind::Q {
                net.p.gamma.iter_mut().for_each(|g| *g = 1.0 + 0.3 * rng.sample::<f32, _>(StandardNormal));
                net.p.beta.iter_mut().for_each(|b| *b = 0.3 * rng.sample::<f32, _>(StandardNormal));
            }
            let x = Mat::from_fn(rows, i, |_, _| rng.sample::<f32, _>(StandardNormal));
            let c = Mat::from_fn(rows, o, |_, _| rng.sample::<f32, _>(StandardNormal));
            let mut tape = Tape::default();
            tape.set_input(x.as_ref());
            net.forward(&mut tape);
            let mut grads = net.zero_grads();
            let mut dx = Mat::zeros(0, 0);
            tape.output_grad().copy_from(&c);
            net.backward(&mut tape, Some(&mut grads), Some(&mut dx));

            let eps = 1e-2f32;
            let mut worst = 0.0f64;
            let mut check = |analytic: f32, plus: f64, minus: f64| {
                let numeric = (plus - minus) / (2.0 * eps as f64);
                let err = (analytic as f64 - numeric).abs() / (1.0 + numeric.abs());
                worst = worst.max(err);
            };
            for l in 0..3 {
                for (r, col) in [(0usize, 0usize), (1, 1), (net.p.w[l].nrows() - 1, net.p.w[l].ncols() - 1)] {
                    let mut p = net.clone();
                    p.p.w[l][(r, col)] += eps;
                    let mut m = net.clone();
                    m.p.w[l][(r, col)] -= eps;
                    check(grads.w[l][(r, col)], loss(&p, &x, &c), loss(&m, &x, &c));
                }
                let mut p = net.clone();
                p.p.b[l][0] += eps;
                let mut m = net.clone();
                m.p.b[l][0] -= eps;
                check(grads.b[l][0], loss(&p, &x, &c), loss(&m, &x, &c));
            }
            if kind == Kind::Q {
                for k in [0, 5] {
                    let (mut p, mut m) = (net.clone(), net.clone());
                    p.p.gamma[k] += eps;
                    m.p.gamma[k] -= eps;
                    check(grads.gamma[k], loss(&p, &x, &c), loss(&m, &x, &c));
                    let (mut p, mut m) = (net.clone(), net.clone());
                    p.p.beta[k] += eps;
                    m.p.beta[k] -= eps;
                    check(grads.beta[k], loss(&p, &x, &c), loss(&m, &x, &c));
                }
            }
            for (r, col) in [(0, 0), (2, 3), (4, 1)] {
                let (mut xp, mut xm) = (x.clone(), x.clone());
                xp[(r, col)] += eps;
                xm[(r, col)] -= eps;
                check(dx[(r, col)], loss(&net, &xp, &c), loss(&net, &xm, &c));
            }
            assert!(worst < 2e-2, "{kind:?}: worst relative gradient error {worst}");
        }
    }

    #[test]
    fn inference_copy_equals_the_training_forward() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(9);
        for kind in [Kind::Mlp, Kind::Q, Kind::Policy] {
            let mut net = Net::new(kind, 5, 16, 2, &mut rng);
            net.p.w[2].col_as_slice_mut(0).iter_mut().for_each(|v| *v = 0.1);
            let x = Mat::from_fn(7, 5, |i, j| ((i * 5 + j) as f32 * 0.21).sin());
            let mut tape = Tape::default();
            tape.set_input(x.as_ref());
            net.forward(&mut tape);
            let want = tape.y;
            let got = net.to_inference().forward(x.as_ref(), &mut Default::default());
            for i in 0..7 {
                for j in 0..2 {
                    assert!((want[(i, j)] - got[(i, j)]).abs() < 1e-6);
                }
            }
        }
    }
}
