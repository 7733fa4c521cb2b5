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
    /// LayerNorm forward over one column: `v ← (v − mean)·rstd` per row.
    pub fn normalise(v: &mut [f32], mean: &[f32], rstd: &[f32]) {
        for ((x, m), r) in v.iter_mut().zip(mean).zip(rstd) {
            *x = (*x - m) * r;
        }
    }
}

multiversion! {
    /// LayerNorm backward over one column, first pass: `v ← v·γ`, then `m1 += v`,
    /// `m2 += v·xhat` per row.
    pub fn scale_and_sum_with(v: &mut [f32], xhat: &[f32], gamma: f32, m1: &mut [f32], m2: &mut [f32]) {
        for ((x, xh), (a, b)) in v.iter_mut().zip(xhat).zip(m1.iter_mut().zip(m2.iter_mut())) {
            *x *= gamma;
            *a += *x;
            *b += *x * xh;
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

/// Rows per register block: four AVX-512 vectors of accumulators and distances.
const KSUM_ROWS: usize = 64;

#[inline(always)]
fn profile_value(p: Profile, r2: f32) -> f32 {
    match p {
        Profile::Rbf => exp_approx(-0.5 * r2),
        Profile::Matern12 => exp_approx(-r2.sqrt()),
        Profile::Matern32 => {
            let r = 3f32.sqrt() * r2.sqrt();
            (1.0 + r) * exp_approx(-r)
        }
        Profile::Matern52 => {
            let r = 5f32.sqrt() * r2.sqrt();
            (1.0 + r + (5.0 / 3.0) * r2) * exp_approx(-r)
        }
    }
}

/// One full block of `B` rows starting at `i0`: fixed-length arrays, so LLVM keeps `r2` and
/// `out` in vector registers and needs no bounds checks in the inner loops.
#[inline(always)]
fn ksum_block<const B: usize>(p: Profile, x: &[f32], n: usize, i0: usize, z: &[f32], d: usize, w: &[f32], acc: &mut [f32; B]) {
    for (zj, &wj) in z.chunks_exact(d).zip(w) {
        let mut r2 = [0.0f32; B];
        for (k, &zk) in zj.iter().enumerate() {
            let col: &[f32; B] = x[k * n + i0..k * n + i0 + B].try_into().expect("block inside the column");
            for l in 0..B {
                let t = col[l] - zk;
                r2[l] = t.mul_add(t, r2[l]);
            }
        }
        for l in 0..B {
            acc[l] = wj.mul_add(profile_value(p, r2[l]), acc[l]);
        }
    }
}

#[inline(always)]
fn kernel_sum_body(p: Profile, x: &[f32], n: usize, z: &[f32], d: usize, w: &[f32], acc: &mut [f32]) {
    let mut i0 = 0;
    while i0 + KSUM_ROWS <= n {
        let block: &mut [f32; KSUM_ROWS] = (&mut acc[i0..i0 + KSUM_ROWS]).try_into().expect("full block");
        ksum_block::<KSUM_ROWS>(p, x, n, i0, z, d, w, block);
        i0 += KSUM_ROWS;
    }
    if i0 < n {
        // The tail, zero-padded to a full block (the padding rows' sums are discarded).
        let rows = n - i0;
        let mut padded = vec![0.0f32; d * KSUM_ROWS];
        for k in 0..d {
            padded[k * KSUM_ROWS..k * KSUM_ROWS + rows].copy_from_slice(&x[k * n + i0..k * n + n]);
        }
        let mut block = [0.0f32; KSUM_ROWS];
        block[..rows].copy_from_slice(&acc[i0..n]);
        ksum_block::<KSUM_ROWS>(p, &padded, KSUM_ROWS, 0, z, d, w, &mut block);
        acc[i0..n].copy_from_slice(&block[..rows]);
    }
}

multiversion! {
    /// `acc[i] += Σ_j w[j] · profile(‖x_i − z_j‖²)` for the `n` points whose `d` coordinates are
    /// the columns of `x` (column-major, `x[k * n + i]`) and the `m = w.len()` points of `z`
    /// (row-major, `z[j * d + k]`); both already divided by the lengthscales.
    ///
    /// Fused (distance, profile, weighted sum) so no `n × m` kernel matrix is written: at the
    /// planner's 537 rows and m ≤ 1,024 the whole working set stays in L1/L2.
    pub fn kernel_sum(p: Profile, x: &[f32], n: usize, z: &[f32], d: usize, w: &[f32], acc: &mut [f32]) {
        assert!(x.len() >= n * d && z.len() == w.len() * d && acc.len() >= n, "kernel_sum: shapes");
        // One monomorphised loop per profile, so the profile's branch is outside the hot loop.
        match p {
            Profile::Rbf => kernel_sum_body(Profile::Rbf, x, n, z, d, w, acc),
            Profile::Matern12 => kernel_sum_body(Profile::Matern12, x, n, z, d, w, acc),
            Profile::Matern32 => kernel_sum_body(Profile::Matern32, x, n, z, d, w, acc),
            Profile::Matern52 => kernel_sum_body(Profile::Matern52, x, n, z, d, w, acc),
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
        // 150 rows: two full blocks and a tail; d = 3, m = 37.
        let (n, d, m) = (150, 3, 37);
        let x: Vec<f32> = (0..n * d).map(|_| rng.random_range(-2.0..2.0)).collect();
        let z: Vec<f32> = (0..m * d).map(|_| rng.random_range(-2.0..2.0)).collect();
        let w: Vec<f32> = (0..m).map(|_| rng.random_range(-1.0..1.0)).collect();
        let closed = |p: Profile, r2: f64| -> f64 {
            let r = r2.sqrt();
            match p {
                Profile::Rbf => (-0.5 * r2).exp(),
                Profile::Matern12 => (-r).exp(),
                Profile::Matern32 => (1.0 + 3f64.sqrt() * r) * (-(3f64.sqrt()) * r).exp(),
                Profile::Matern52 => (1.0 + 5f64.sqrt() * r + 5.0 / 3.0 * r2) * (-(5f64.sqrt()) * r).exp(),
            }
        };
        for p in [Profile::Rbf, Profile::Matern12, Profile::Matern32, Profile::Matern52] {
            let mut acc = vec![1.0f32; n];
            kernel_sum(p, &x, n, &z, d, &w, &mut acc);
            for i in 0..n {
                let want: f64 = 1.0
                    + (0..m)
                        .map(|j| {
                            let r2: f64 = (0..d).map(|k| (x[k * n + i] as f64 - z[j * d + k] as f64).powi(2)).sum();
                            w[j] as f64 * closed(p, r2)
                        })
                        .sum::<f64>();
                assert!((acc[i] as f64 - want).abs() < 2e-5, "{p:?} row {i}: {} vs {want}", acc[i]);
            }
        }
    }
}
