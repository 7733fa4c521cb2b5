//! f32 loops of the planner: exp, ELU and tanh over slices, and the GP correction's fused
//! kernel sums (Σ_j w_j k(x_i, z_j) for a stationary kernel).

use super::multiversion;

/// e^x with a relative error below 2e-7 on [-87, 88]; saturates outside.
#[inline(always)]
fn exp_approx(x: f32) -> f32 {
    // Cephes expf: range reduction x = n ln2 + r, |r| <= ln2/2, degree-6 polynomial in r.
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Rounding by the 1.5·2^23 magic constant keeps n in the float's low mantissa bits, so
    // 2^n is built with integer ops on the same register: no float→int conversion, which
    // LLVM would scalarise (Rust's `as` saturates).
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, x));
    let mut p = 1.987_569_1e-4_f32;
    p = p.mul_add(r, 1.398_199_9e-3);
    p = p.mul_add(r, 8.333_452e-3);
    p = p.mul_add(r, 4.166_579_6e-2);
    p = p.mul_add(r, 1.666_666_5e-1);
    p = p.mul_add(r, 5.000_000_1e-1);
    let p = (p * r).mul_add(r, r + 1.0);
    // n + 127 is in [1, 254] after the clamp; the shift drops the magic constant's bits.
    let scale = f32::from_bits(t.to_bits().wrapping_add(127) << 23);
    p * scale
}

#[inline(always)]
fn elu_one(x: f32) -> f32 {
    if x > 0.0 {
        x
    } else {
        exp_approx(x) - 1.0
    }
}

#[inline(always)]
fn tanh_one(x: f32) -> f32 {
    // tanh x = 1 - 2 / (e^{2x} + 1): saturates cleanly to ±1 through the clamp in exp.
    1.0 - 2.0 / (exp_approx(2.0 * x) + 1.0)
}

multiversion! {
    /// Adds `bias` to every element, then applies ELU in place.
    pub fn bias_elu(xs: &mut [f32], bias: f32) {
        for x in xs.iter_mut() {
            *x = elu_one(*x + bias);
        }
    }
}

multiversion! {
    /// Adds `bias` to every element, then applies tanh in place.
    pub fn bias_tanh(xs: &mut [f32], bias: f32) {
        for x in xs.iter_mut() {
            *x = tanh_one(*x + bias);
        }
    }
}

multiversion! {
    /// Adds `bias` to every element.
    pub fn bias_identity(xs: &mut [f32], bias: f32) {
        for x in xs.iter_mut() {
            *x += bias;
        }
    }
}

multiversion! {
    /// `g ← g · elu'(u)`, from the ELU's output h = elu(u): 1 where h > 0, else h + 1.
    pub fn elu_grad(g: &mut [f32], h: &[f32]) {
        for (gv, hv) in g.iter_mut().zip(h) {
            *gv *= if *hv > 0.0 { 1.0 } else { hv + 1.0 };
        }
    }
}

multiversion! {
    /// `g ← g · (1 − y²)` for y = tanh(u).
    pub fn tanh_grad(g: &mut [f32], y: &[f32]) {
        for (gv, yv) in g.iter_mut().zip(y) {
            *gv *= 1.0 - yv * yv;
        }
    }
}

multiversion! {
    /// LayerNorm forward over one column: adds `bias`, and the result to the row sums `sum`.
    pub fn add_bias_and_sum(v: &mut [f32], bias: f32, sum: &mut [f32]) {
        for (x, s) in v.iter_mut().zip(sum.iter_mut()) {
            *x += bias;
            *s += *x;
        }
    }
}

multiversion! {
    /// LayerNorm forward over one column: `ss += (v − mean)²` per row.
    pub fn add_squared_deviations(v: &[f32], mean: &[f32], ss: &mut [f32]) {
        for ((x, m), s) in v.iter().zip(mean).zip(ss.iter_mut()) {
            *s += (x - m) * (x - m);
        }
    }
}

multiversion! {
    /// LayerNorm backward over one column, second pass: `v ← rstd·(v − m1·inv − xhat·m2·inv)`.
    pub fn layer_norm_grad(v: &mut [f32], xhat: &[f32], rstd: &[f32], m1: &[f32], m2: &[f32], inv: f32) {
        for ((x, xh), (r, (a, b))) in v.iter_mut().zip(xhat).zip(rstd.iter().zip(m1.iter().zip(m2))) {
            *x = r * (*x - a * inv - xh * b * inv);
        }
    }
}

multiversion! {
    /// LayerNorm and tanh forward over one column, from the pre-activation with its bias
    /// added: `xhat ← (v − mean)·rstd`, then `v ← tanh(xhat·γ + β)`.
    pub fn normalise_affine_tanh(v: &mut [f32], xhat: &mut [f32], mean: &[f32], rstd: &[f32], gamma: f32, beta: f32) {
        for ((x, xh), (m, r)) in v.iter_mut().zip(xhat.iter_mut()).zip(mean.iter().zip(rstd)) {
            *xh = (*x - m) * r;
            *x = tanh_one(*xh * gamma + beta);
        }
    }
}

multiversion! {
    /// Tanh and LayerNorm backward over one column, first pass, from dL/d(tanh output) in `v`
    /// and the tanh output `y`: `dv ← v·(1 − y²)` (dL/d(affine output), kept for γ and β),
    /// then `v ← dv·γ`, `m1 += v`, `m2 += v·xhat` per row.
    pub fn tanh_scale_and_sum_with(v: &mut [f32], dv: &mut [f32], y: &[f32], xhat: &[f32], gamma: f32, m1: &mut [f32], m2: &mut [f32]) {
        for ((x, d), ((yv, xh), (a, b))) in v.iter_mut().zip(dv.iter_mut()).zip(y.iter().zip(xhat).zip(m1.iter_mut().zip(m2.iter_mut()))) {
            *d = *x * (1.0 - yv * yv);
            *x = *d * gamma;
            *a += *x;
            *b += *x * xh;
        }
    }
}

/// Radial profile of a stationary kernel with unit output scale, as a function of the squared
/// lengthscale-scaled distance r².
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    /// e^(−r²/2)
    Rbf,
    /// e^(−r)
    Matern12,
    /// (1 + √3 r) e^(−√3 r)
    Matern32,
    /// (1 + √5 r + 5r²/3) e^(−√5 r)
    Matern52,
}

/// Register tiles of the kernel sums, rows by inducing points. At many coordinates the
/// distances bound a pair: 16 rows (two AVX2 vectors, one AVX-512) by 6 points is 12 AVX2
/// accumulators of r², each coordinate's step loading two row vectors and six broadcasts for
/// twelve multiply-adds, so the tile is bound by the multiply-adds rather than by loads (one
/// point at a time loads a row vector per multiply-add). At few coordinates the profile bounds
/// a pair, and 64 rows by one point keeps more independent profiles in flight (measured at 3
/// coordinates: 8% faster than the wide tile), as it does for Matérn 1/2's direct distances,
/// whose two operations per coordinate the wide tile does not speed up.
const WIDE_TILE: (usize, usize) = (16, 6);
const FEW_COORDINATES_TILE: (usize, usize) = (64, 1);
/// From this many coordinates on, the expanded kernel sums use [`WIDE_TILE`].
const WIDE_TILE_MIN_DIM: usize = 8;

/// 2^y for y ≤ 0, to a relative error below 3e-7 on [−126, 0] (2^−126 below it): the
/// profiles' exponential. Base 2 with the profile's constant folded into y needs no
/// Cody–Waite reduction (y − round(y) is exact), and a degree-5 minimax polynomial of 2^f on
/// [−½, ½] is as precise in f32 as the degree-6 one of e^r that [`exp_approx`] evaluates: 13
/// operations per pair where e^x takes 20, which is most of a kernel sum's cost at the few
/// coordinates of Pendulum and of a deep kernel's features.
#[inline(always)]
// The linear coefficient is the minimax one, near ln 2 but not it.
#[allow(clippy::approx_constant)]
fn exp2_nonpositive(y: f32) -> f32 {
    const MAGIC: f32 = 12_582_912.0;
    let y = y.max(-126.0);
    let t = y + MAGIC;
    let f = y - (t - MAGIC);
    // Minimax in the relative error with p(0) = 1, so a point on an inducing point gets 1.
    let mut p = 1.326_472_7e-3_f32;
    p = p.mul_add(f, 9.671_513e-3);
    p = p.mul_add(f, 5.550_733_6e-2);
    p = p.mul_add(f, 2.402_224_2e-1);
    p = p.mul_add(f, 6.931_470_0e-1);
    p = p.mul_add(f, 1.0);
    // round(y) + 127 is in [1, 127]; the shift drops the magic constant's bits.
    p * f32::from_bits(t.to_bits().wrapping_add(127) << 23)
}

/// The profile at the squared distance `r2`, which the expanded form may round to slightly
/// below 0: harmless in the RBF's exponent, clamped before the Matérn profiles' square roots.
#[inline(always)]
fn profile_value(p: Profile, r2: f32) -> f32 {
    use std::f32::consts::LOG2_E;
    match p {
        Profile::Rbf => exp2_nonpositive(r2 * (-0.5 * LOG2_E)),
        Profile::Matern12 => exp2_nonpositive(-LOG2_E * r2.max(0.0).sqrt()),
        Profile::Matern32 => {
            let r = (3.0 * r2.max(0.0)).sqrt();
            (1.0 + r) * exp2_nonpositive(-LOG2_E * r)
        }
        Profile::Matern52 => {
            let r2 = r2.max(0.0);
            let r = (5.0 * r2).sqrt();
            (1.0 + r + (5.0 / 3.0) * r2) * exp2_nonpositive(-LOG2_E * r)
        }
    }
}

/// The inducing points of one kernel sum, divided by the lengthscales and centred on a point
/// `c` that the rows are centred on too: `minus_two_z` holds −2(z_j − c) coordinate-major
/// (`minus_two_z[k * m + j]`), `sq` ‖z_j − c‖², `w` the weights. Centring keeps the expanded
/// distance ‖x‖² + ‖z‖² − 2 xᵀz as precise as the direct one where the points sit far from
/// the origin.
pub struct KernelPoints<'a> {
    pub minus_two_z: &'a [f32],
    pub sq: &'a [f32],
    pub w: &'a [f32],
    pub d: usize,
}

/// The inducing-point side of [`KernelPoints`], computed once per correction from the
/// lengthscale-scaled points `z` (row-major, `m × d`): their centre (the coordinates' mean),
/// −2(z_j − c) and ‖z_j − c‖².
#[derive(Debug, Clone)]
pub struct CentredPoints {
    pub centre: Vec<f32>,
    minus_two_z: Vec<f32>,
    sq: Vec<f32>,
    d: usize,
}

impl CentredPoints {
    pub fn new(z: &[f32], d: usize) -> Self {
        let m = z.len() / d.max(1);
        let mut centre = vec![0.0f64; d];
        for zj in z.chunks_exact(d) {
            centre.iter_mut().zip(zj).for_each(|(c, v)| *c += *v as f64);
        }
        let centre: Vec<f32> = centre.iter().map(|c| (c / m.max(1) as f64) as f32).collect();
        let shifted: Vec<f32> = z.chunks_exact(d).flat_map(|zj| zj.iter().zip(&centre).map(|(v, c)| v - c)).collect();
        let sq = shifted.chunks_exact(d).map(|zj| zj.iter().map(|v| v * v).sum()).collect();
        // Coordinate-major, so a tile's points are adjacent in each coordinate.
        let minus_two_z = (0..d).flat_map(|k| (0..m).map(|j| -2.0 * shifted[j * d + k]).collect::<Vec<_>>()).collect();
        Self { centre, minus_two_z, sq, d }
    }

    /// The points with their weights, as [`kernel_sum`] takes them.
    pub fn with_weights<'a>(&'a self, w: &'a [f32]) -> KernelPoints<'a> {
        KernelPoints { minus_two_z: &self.minus_two_z, sq: &self.sq, w, d: self.d }
    }
}

/// One full block of `B` rows starting at `i0`: fixed-length arrays, so LLVM keeps `r2` and
/// `out` in vector registers and needs no bounds checks in the inner loops.
///
/// The distance is the expanded form, one multiply-add per coordinate (the direct form's
/// subtraction and multiply-add are two), so at the planner's 23 inputs the distances cost
/// what a product of the same shape does. Its rounding error (~1e-7 of ‖x‖² + ‖z‖², and a
/// tiny negative r², clamped to 0) moves a smooth profile by as little, but Matérn 1/2's
/// e^(−r) has its steepest slope in r at r = 0, where the error's square root would show: it
/// keeps the direct form, x − z being −½ · (−2z) + x exactly.
#[inline(always)]
fn ksum_block<const B: usize, const J: usize>(p: Profile, x: &[f32], x_sq: &[f32], n: usize, i0: usize, z: &KernelPoints<'_>, acc: &mut [f32; B]) {
    let m = z.w.len();
    let full = m - m % J;
    let mut j0 = 0;
    while j0 < full {
        ksum_tile::<B, J>(p, x, x_sq, n, i0, z, j0, acc);
        j0 += J;
    }
    while j0 < m {
        ksum_tile::<B, 1>(p, x, x_sq, n, i0, z, j0, acc);
        j0 += 1;
    }
}

/// Points `j0..j0 + J` against the block's `B` rows: `acc[l] += Σ_j w_j profile(r²_jl)`, the
/// points added in order.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn ksum_tile<const B: usize, const J: usize>(p: Profile, x: &[f32], x_sq: &[f32], n: usize, i0: usize, z: &KernelPoints<'_>, j0: usize, acc: &mut [f32; B]) {
    let d = z.d;
    let x_sq: &[f32; B] = x_sq[i0..i0 + B].try_into().expect("block inside the rows");
    let m = z.w.len();
    let expanded = p != Profile::Matern12;
    let mut r2 = [[0.0f32; B]; J];
    if expanded {
        for j in 0..J {
            for l in 0..B {
                r2[j][l] = x_sq[l] + z.sq[j0 + j];
            }
        }
    }
    for k in 0..d {
        let col: &[f32; B] = x[k * n + i0..k * n + i0 + B].try_into().expect("block inside the column");
        let zk: &[f32; J] = z.minus_two_z[k * m + j0..k * m + j0 + J].try_into().expect("tile inside the points");
        for (j, &zk) in zk.iter().enumerate() {
            if expanded {
                for l in 0..B {
                    r2[j][l] = col[l].mul_add(zk, r2[j][l]);
                }
            } else {
                for l in 0..B {
                    let t = zk.mul_add(0.5, col[l]);
                    r2[j][l] = t.mul_add(t, r2[j][l]);
                }
            }
        }
    }
    for j in 0..J {
        let wj = z.w[j0 + j];
        for l in 0..B {
            acc[l] = wj.mul_add(profile_value(p, r2[j][l]), acc[l]);
        }
    }
}

#[inline(always)]
fn kernel_sum_body<const B: usize, const J: usize>(
    p: Profile,
    x: &[f32],
    x_sq: &[f32],
    n: usize,
    z: &KernelPoints<'_>,
    acc: &mut [f32],
    padded: &mut Vec<f32>,
) {
    let d = z.d;
    let mut i0 = 0;
    while i0 + B <= n {
        let block: &mut [f32; B] = (&mut acc[i0..i0 + B]).try_into().expect("full block");
        ksum_block::<B, J>(p, x, x_sq, n, i0, z, block);
        i0 += B;
    }
    if i0 < n {
        // The tail, zero-padded to a full block (the padding rows' sums are discarded).
        let rows = n - i0;
        padded.clear();
        padded.resize(d * B, 0.0);
        for k in 0..d {
            padded[k * B..k * B + rows].copy_from_slice(&x[k * n + i0..k * n + n]);
        }
        let mut padded_sq = [0.0f32; B];
        padded_sq[..rows].copy_from_slice(&x_sq[i0..n]);
        let mut block = [0.0f32; B];
        block[..rows].copy_from_slice(&acc[i0..n]);
        ksum_block::<B, J>(p, padded, &padded_sq, B, 0, z, &mut block);
        acc[i0..n].copy_from_slice(&block[..rows]);
    }
}

/// One monomorphised loop per profile, so the profile's branch is outside the hot loop.
#[inline(always)]
fn kernel_sum_per_profile<const B: usize, const J: usize>(
    p: Profile,
    x: &[f32],
    x_sq: &[f32],
    n: usize,
    z: &KernelPoints<'_>,
    acc: &mut [f32],
    padded: &mut Vec<f32>,
) {
    match p {
        Profile::Rbf => kernel_sum_body::<B, J>(Profile::Rbf, x, x_sq, n, z, acc, padded),
        Profile::Matern12 => kernel_sum_body::<B, J>(Profile::Matern12, x, x_sq, n, z, acc, padded),
        Profile::Matern32 => kernel_sum_body::<B, J>(Profile::Matern32, x, x_sq, n, z, acc, padded),
        Profile::Matern52 => kernel_sum_body::<B, J>(Profile::Matern52, x, x_sq, n, z, acc, padded),
    }
}

multiversion! {
    /// `acc[i] += Σ_j w[j] · profile(‖x_i − z_j‖²)` for the `n` points whose `d` coordinates are
    /// the columns of `x` (column-major, `x[k * n + i]`), with `x_sq[i]` = ‖x_i‖², and the
    /// points of `z`; both already divided by the lengthscales and centred on the same point.
    ///
    /// Fused (distance, profile, weighted sum) so no `n × m` kernel matrix is written: at the
    /// planner's 537 rows and m ≤ 1,024 the whole working set stays in L1/L2. `padded` is the
    /// caller's buffer for the last rows, zero-padded to a full block (kept across calls, so a
    /// call allocates nothing once it has grown).
    pub fn kernel_sum(p: Profile, x: &[f32], x_sq: &[f32], n: usize, z: &KernelPoints<'_>, acc: &mut [f32], padded: &mut Vec<f32>) {
        let m = z.w.len();
        assert!(x.len() >= n * z.d && x_sq.len() >= n && z.minus_two_z.len() == m * z.d && z.sq.len() == m && acc.len() >= n, "kernel_sum: shapes");
        if z.d >= WIDE_TILE_MIN_DIM && p != Profile::Matern12 {
            kernel_sum_per_profile::<{ WIDE_TILE.0 }, { WIDE_TILE.1 }>(p, x, x_sq, n, z, acc, padded);
        } else {
            kernel_sum_per_profile::<{ FEW_COORDINATES_TILE.0 }, { FEW_COORDINATES_TILE.1 }>(p, x, x_sq, n, z, acc, padded);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_libm_to_float_precision() {
        let mut worst = 0.0f64;
        for x in (-8000..=8000).map(|i| i as f32 * 0.01) {
            let want = (x as f64).exp();
            worst = worst.max((exp_approx(x) as f64 - want).abs() / want);
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
    }

    #[test]
    fn exp2_matches_libm_to_float_precision() {
        let mut worst = 0.0f64;
        for y in (-126_000..=0).map(|i| (i as f32 * 0.001).max(-126.0)) {
            let want = (y as f64).exp2();
            worst = worst.max((exp2_nonpositive(y) as f64 - want).abs() / want);
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp2_nonpositive(0.0), 1.0);
        assert_eq!(exp2_nonpositive(-1e9), (-126f32).exp2());
    }

    #[test]
    fn elu_and_tanh_match_closed_forms() {
        let xs: Vec<f32> = (-3000..=3000).map(|i| i as f32 * 0.005).collect();
        let mut elu = xs.clone();
        bias_elu(&mut elu, 0.25);
        let mut th = xs.clone();
        bias_tanh(&mut th, -0.5);
        for ((x, e), t) in xs.iter().zip(&elu).zip(&th) {
            let xe = (*x + 0.25) as f64;
            let want_e = if xe > 0.0 { xe } else { xe.exp_m1() };
            assert!((*e as f64 - want_e).abs() < 1e-6, "elu({xe}) = {e}, want {want_e}");
            let want_t = ((*x - 0.5) as f64).tanh();
            assert!((*t as f64 - want_t).abs() < 1e-6, "tanh = {t}, want {want_t}");
        }
        let mut big = vec![100.0f32, -100.0];
        bias_tanh(&mut big, 0.0);
        assert_eq!(big, vec![1.0, -1.0]);
    }

    #[test]
    fn kernel_sums_match_a_direct_f64_evaluation() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        // 150 rows: two full blocks and a tail; m = 37; 3 and 23 inputs, about the origin and
        // 40 lengthscales away from it (where an uncentred expanded distance loses its digits).
        let (n, m) = (150, 37);
        let closed = |p: Profile, r2: f64| -> f64 {
            let r = r2.sqrt();
            match p {
                Profile::Rbf => (-0.5 * r2).exp(),
                Profile::Matern12 => (-r).exp(),
                Profile::Matern32 => (1.0 + 3f64.sqrt() * r) * (-(3f64.sqrt()) * r).exp(),
                Profile::Matern52 => (1.0 + 5f64.sqrt() * r + 5.0 / 3.0 * r2) * (-(5f64.sqrt()) * r).exp(),
            }
        };
        for (d, offset, spread) in [(3, 0.0f32, 2.0f32), (3, 40.0, 2.0), (23, 40.0, 0.4)] {
            let x: Vec<f32> = (0..n * d).map(|_| offset + rng.random_range(-spread..spread)).collect();
            let mut z: Vec<f32> = (0..m * d).map(|_| offset + rng.random_range(-spread..spread)).collect();
            // One inducing point on a row: the distance 0, where Matérn's square root is steepest.
            z[..d].copy_from_slice(&(0..d).map(|k| x[k * n]).collect::<Vec<_>>());
            let w: Vec<f32> = (0..m).map(|_| rng.random_range(-1.0..1.0)).collect();
            let points = CentredPoints::new(&z, d);
            let mut xc = x.clone();
            let mut x_sq = vec![0.0f32; n];
            for k in 0..d {
                for i in 0..n {
                    xc[k * n + i] -= points.centre[k];
                    x_sq[i] += xc[k * n + i] * xc[k * n + i];
                }
            }
            for p in [Profile::Rbf, Profile::Matern12, Profile::Matern32, Profile::Matern52] {
                let mut acc = vec![1.0f32; n];
                kernel_sum(p, &xc, &x_sq, n, &points.with_weights(&w), &mut acc, &mut Vec::new());
                for i in 0..n {
                    let want: f64 = 1.0
                        + (0..m)
                            .map(|j| {
                                let r2: f64 = (0..d).map(|k| (x[k * n + i] as f64 - z[j * d + k] as f64).powi(2)).sum();
                                w[j] as f64 * closed(p, r2)
                            })
                            .sum::<f64>();
                    assert!((acc[i] as f64 - want).abs() < 2e-5 * (1.0 + want.abs()), "{p:?} d {d} offset {offset} row {i}: {} vs {want}", acc[i]);
                }
            }
        }
    }
}
