//! Trainable three-layer networks with hand-written backpropagation over faer products.
//!
//! Hand-written because a general CPU autograd (candle's) takes 390–430 ms per TD-MPC update
//! at the reference size (scalar `expm1f`/`tanhf` activations, an allocation and a page fault
//! per op, rayon spin-waits), four times the Python reference. These networks are small and fixed in shape, so the backward pass is a few
//! products per layer, written out below and checked against finite differences in the tests.

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par};
use rand::Rng;
use rand_distr::StandardNormal;

use super::infer::{DenseLayer, InferenceMlp, Post};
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

/// A row-orthonormal (or column-orthonormal) `rows × cols` matrix, as torch's `orthogonal_`.
///
/// Modified Gram–Schmidt on Gaussian vectors: the layers are at most a few hundred wide, so a
/// dense QR from a linear-algebra crate would buy nothing here.
fn orthogonal(rows: usize, cols: usize, rng: &mut impl Rng) -> Vec<f32> {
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
    let mut out = vec![0.0f32; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            out[r * cols + c] = if rows >= cols { q[c][r] } else { q[r][c] } as f32;
        }
    }
    out
}

/// Activations kept by a forward pass for its backward pass.
pub struct Tape {
    x: Mat<f32>,
    /// Q only: normalised pre-activations and per-row inverse std of layer 0.
    xhat: Mat<f32>,
    rstd: Vec<f32>,
    h1: Mat<f32>,
    h2: Mat<f32>,
    /// Network output (after the final tanh for a policy).
    pub y: Mat<f32>,
}

#[derive(Clone, Debug)]
pub struct Net {
    pub kind: Kind,
    pub p: Params,
}

fn product(a: MatRef<'_, f32>, b: MatRef<'_, f32>) -> Mat<f32> {
    let mut c = Mat::zeros(a.nrows(), b.ncols());
    matmul(c.as_mut(), Accum::Replace, a, b, 1.0f32, Par::Seq);
    simd::clear_upper_state();
    c
}

fn accumulate(c: &mut Mat<f32>, a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    matmul(c.as_mut(), Accum::Add, a, b, 1.0f32, Par::Seq);
    simd::clear_upper_state();
}

fn add_col_sums(acc: &mut [f32], m: &Mat<f32>) {
    for (j, a) in acc.iter_mut().enumerate() {
        *a += m.col_as_slice(j).iter().sum::<f32>();
    }
}

/// In place: `g ← g · elu'(u)`, with elu'(u) computed from the ELU output h = elu(u).
fn elu_backward(g: &mut Mat<f32>, h: &Mat<f32>) {
    for j in 0..g.ncols() {
        for (gv, hv) in g.col_as_slice_mut(j).iter_mut().zip(h.col_as_slice(j)) {
            *gv *= if *hv > 0.0 { 1.0 } else { hv + 1.0 };
        }
    }
}

/// In place: `g ← g · (1 − y²)` for y = tanh(u).
fn tanh_backward(g: &mut Mat<f32>, y: &Mat<f32>) {
    for j in 0..g.ncols() {
        for (gv, yv) in g.col_as_slice_mut(j).iter_mut().zip(y.col_as_slice(j)) {
            *gv *= 1.0 - yv * yv;
        }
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
                let rm = orthogonal(o, i, rng);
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

    fn affine(&self, l: usize, x: MatRef<'_, f32>) -> Mat<f32> {
        product(x, self.p.w[l].as_ref())
    }

    /// Forward pass keeping what the backward pass needs.
    pub fn forward(&self, x: Mat<f32>) -> Tape {
        let mut u0 = self.affine(0, x.as_ref());
        let rows = x.nrows();
        let (mut xhat, mut rstd) = (Mat::zeros(0, 0), Vec::new());
        let h1 = match self.kind {
            Kind::Q => {
                let hidden = u0.ncols();
                let mut mean = vec![0.0f32; rows];
                for j in 0..hidden {
                    let b = self.p.b[0][j];
                    for (m, v) in mean.iter_mut().zip(u0.col_as_slice_mut(j)) {
                        *v += b;
                        *m += *v;
                    }
                }
                mean.iter_mut().for_each(|m| *m /= hidden as f32);
                let mut var = vec![0.0f32; rows];
                for j in 0..hidden {
                    for ((s, v), m) in var.iter_mut().zip(u0.col_as_slice(j)).zip(&mean) {
                        *s += (v - m) * (v - m);
                    }
                }
                // Biased variance and eps 1e-5, as torch.nn.LayerNorm.
                rstd = var.iter().map(|s| 1.0 / (s / hidden as f32 + 1e-5).sqrt()).collect();
                for j in 0..hidden {
                    for ((v, m), r) in u0.col_as_slice_mut(j).iter_mut().zip(&mean).zip(&rstd) {
                        *v = (*v - m) * r;
                    }
                }
                xhat = u0.clone();
                for j in 0..hidden {
                    let g = self.p.gamma[j];
                    let col = u0.col_as_slice_mut(j);
                    col.iter_mut().for_each(|v| *v *= g);
                    simd::bias_tanh(col, self.p.beta[j]);
                }
                u0
            }
            _ => {
                for j in 0..u0.ncols() {
                    simd::bias_elu(u0.col_as_slice_mut(j), self.p.b[0][j]);
                }
                u0
            }
        };
        let mut h2 = self.affine(1, h1.as_ref());
        for j in 0..h2.ncols() {
            simd::bias_elu(h2.col_as_slice_mut(j), self.p.b[1][j]);
        }
        let mut y = self.affine(2, h2.as_ref());
        for j in 0..y.ncols() {
            if self.kind == Kind::Policy {
                simd::bias_tanh(y.col_as_slice_mut(j), self.p.b[2][j]);
            } else {
                simd::bias_identity(y.col_as_slice_mut(j), self.p.b[2][j]);
            }
        }
        Tape { x, xhat, rstd, h1, h2, y }
    }

    /// Backward pass from `dy` (gradient of the loss with respect to the output). Adds the
    /// parameter gradients to `grads` when given, and returns the gradient with respect to the
    /// input when `want_input` is set.
    pub fn backward(&self, tape: &Tape, mut dy: Mat<f32>, grads: Option<&mut Params>, want_input: bool) -> Option<Mat<f32>> {
        if self.kind == Kind::Policy {
            tanh_backward(&mut dy, &tape.y);
        }
        let mut grads = grads;
        if let Some(g) = grads.as_deref_mut() {
            accumulate(&mut g.w[2], tape.h2.as_ref().transpose(), dy.as_ref());
            add_col_sums(&mut g.b[2], &dy);
        }
        let mut dh2 = product(dy.as_ref(), self.p.w[2].as_ref().transpose());
        elu_backward(&mut dh2, &tape.h2);
        if let Some(g) = grads.as_deref_mut() {
            accumulate(&mut g.w[1], tape.h1.as_ref().transpose(), dh2.as_ref());
            add_col_sums(&mut g.b[1], &dh2);
        }
        let mut dh1 = product(dh2.as_ref(), self.p.w[1].as_ref().transpose());
        let du0 = match self.kind {
            Kind::Q => {
                tanh_backward(&mut dh1, &tape.h1);
                let (rows, hidden) = (dh1.nrows(), dh1.ncols());
                if let Some(g) = grads.as_deref_mut() {
                    for j in 0..hidden {
                        let (dv, xh) = (dh1.col_as_slice(j), tape.xhat.col_as_slice(j));
                        g.gamma[j] += dv.iter().zip(xh).map(|(a, b)| a * b).sum::<f32>();
                        g.beta[j] += dv.iter().sum::<f32>();
                    }
                }
                // dxhat = dv·γ; du = rstd·(dxhat − mean(dxhat) − xhat·mean(dxhat·xhat)).
                let mut m1 = vec![0.0f32; rows];
                let mut m2 = vec![0.0f32; rows];
                for j in 0..hidden {
                    let g = self.p.gamma[j];
                    let xh = tape.xhat.col_as_slice(j);
                    for (i, v) in dh1.col_as_slice_mut(j).iter_mut().enumerate() {
                        *v *= g;
                        m1[i] += *v;
                        m2[i] += *v * xh[i];
                    }
                }
                let inv = 1.0 / hidden as f32;
                for j in 0..hidden {
                    let xh = tape.xhat.col_as_slice(j);
                    for (i, v) in dh1.col_as_slice_mut(j).iter_mut().enumerate() {
                        *v = tape.rstd[i] * (*v - m1[i] * inv - xh[i] * m2[i] * inv);
                    }
                }
                dh1
            }
            _ => {
                elu_backward(&mut dh1, &tape.h1);
                dh1
            }
        };
        if let Some(g) = grads {
            accumulate(&mut g.w[0], tape.x.as_ref().transpose(), du0.as_ref());
            add_col_sums(&mut g.b[0], &du0);
        }
        want_input.then(|| product(du0.as_ref(), self.p.w[0].as_ref().transpose()))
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
            for i in 0..p.len() {
                m[i] = B1 * m[i] + (1.0 - B1) * g[i];
                v[i] = B2 * v[i] + (1.0 - B2) * g[i] * g[i];
                p[i] -= lr * (m[i] * c1) / ((v[i] * c2).sqrt() + 1e-8);
            }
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

    /// Loss = Σ c_ij · y_ij for fixed c: its gradient wrt y is c.
    fn loss(net: &Net, x: &Mat<f32>, c: &Mat<f32>) -> f64 {
        let y = net.forward(x.clone()).y;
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
            let tape = net.forward(x.clone());
            let mut grads = net.zero_grads();
            let dx = net.backward(&tape, c.clone(), Some(&mut grads), true).unwrap();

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
            let want = net.forward(x.clone()).y;
            let got = net.to_inference().forward(x.as_ref(), &mut Default::default());
            for i in 0..7 {
                for j in 0..2 {
                    assert!((want[(i, j)] - got[(i, j)]).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn orthogonal_init_is_orthonormal() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
        let (r, c) = (6, 4);
        let w = orthogonal(r, c, &mut rng);
        for i in 0..c {
            for j in 0..c {
                let dot: f32 = (0..r).map(|k| w[k * c + i] * w[k * c + j]).sum();
                assert!((dot - if i == j { 1.0 } else { 0.0 }).abs() < 1e-5);
            }
        }
    }
}
