//! f64 loops of the GP (training, refit, caches): exp, squared distances, the RBF and Matérn
//! profiles over distance blocks, and the masked argmax of the pivoted Cholesky.

use super::multiversion;

/// Below this argument `e^x` is returned as exactly 0.
///
/// e^-700 ≈ 1e-304 is negligible beside any output scale we train (the noise floor alone is
/// 1e-4), and returning 0 keeps subnormals (e^x < 2.2e-308 from x < -708) out of the kernel
/// matrices, where they would slow every later product (the Python reference lost ~20% to
/// them). This flushes in the kernel path itself, whatever the thread's MXCSR says.
pub const EXP_UNDERFLOW: f64 = -700.0;

/// e^x for x ≤ 709 with a relative error of a few ulp; 0 below [`EXP_UNDERFLOW`].
///
/// Range reduction x = n·ln2 + r, |r| ≤ ln2/2, then the degree-13 Taylor polynomial of e^r
/// (truncation error r^14/14! < 5e-18) in Horner form. Branch-free so it vectorises.
#[inline(always)]
pub fn exp(x: f64) -> f64 {
    const LOG2E: f64 = std::f64::consts::LOG2_E;
    // fdlibm's split of ln 2: LN2_HI has 32 significant bits, so n·LN2_HI is exact for |n| < 2^20.
    const LN2_HI: f64 = 6.931_471_803_691_238_164_90e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_700_02e-10;
    // Adding 1.5·2^52 rounds to an integer held in the low mantissa bits, so 2^n is built with
    // integer ops on the same register (a float→int `as` would be scalarised: it saturates).
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let xc = x.clamp(EXP_UNDERFLOW, 709.0);
    let t = xc.mul_add(LOG2E, MAGIC);
    let n = t - MAGIC;
    let r = n.mul_add(-LN2_LO, n.mul_add(-LN2_HI, xc));
    const C: [f64; 14] = [
        1.0,
        1.0,
        1.0 / 2.0,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
        1.0 / 40320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
        1.0 / 39_916_800.0,
        1.0 / 479_001_600.0,
        1.0 / 6_227_020_800.0,
    ];
    let mut p = C[13];
    p = p.mul_add(r, C[12]);
    p = p.mul_add(r, C[11]);
    p = p.mul_add(r, C[10]);
    p = p.mul_add(r, C[9]);
    p = p.mul_add(r, C[8]);
    p = p.mul_add(r, C[7]);
    p = p.mul_add(r, C[6]);
    p = p.mul_add(r, C[5]);
    p = p.mul_add(r, C[4]);
    p = p.mul_add(r, C[3]);
    p = p.mul_add(r, C[2]);
    p = p.mul_add(r, C[1]);
    p = p.mul_add(r, C[0]);
    // n + 1023 ∈ [1, 2046] after the clamp: a normal exponent field.
    let scale = f64::from_bits(t.to_bits().wrapping_add(1023) << 52);
    if x < EXP_UNDERFLOW {
        0.0
    } else {
        p * scale
    }
}

/// Rows per register block in the single-point distance loops: 64 rows = 8 AVX-512 vectors
/// of independent accumulators, enough to cover the FMA latency (4 cycles × 2 ports).
const ROWS1: usize = 64;
/// Rows per register block in the four-point loop: 16 rows × 4 points = 8 vectors.
const ROWS4: usize = 16;

/// Σ_k (x[k·ld + r] − z_k)² for the `N` rows starting at `start`, accumulated in registers:
/// each input element is loaded once and no partial sum goes through memory.
#[inline(always)]
fn sqdist_block<const N: usize>(x: &[f64], ld: usize, start: usize, z: &[f64]) -> [f64; N] {
    let mut acc = [0.0f64; N];
    for (k, &zk) in z.iter().enumerate() {
        let xk = &x[k * ld + start..k * ld + start + N];
        for l in 0..N {
            let t = xk[l] - zk;
            acc[l] = t.mul_add(t, acc[l]);
        }
    }
    acc
}

/// The same for rows the blocks do not cover, one at a time (same summation order).
#[inline(always)]
fn sqdist_row(x: &[f64], ld: usize, i: usize, z: &[f64]) -> f64 {
    let mut acc = 0.0f64;
    for (k, &zk) in z.iter().enumerate() {
        let t = x[k * ld + i] - zk;
        acc = t.mul_add(t, acc);
    }
    acc
}

multiversion! {
    /// `out[i] = Σ_k (x[k·ld + i] − z[k])²` for i < out.len(): squared distances from the rows of
    /// a column-major block (column k starts at `k·ld`) to one point `z`. Exact differences, not
    /// the ‖x‖² + ‖z‖² − 2x·z expansion, so r² ≥ 0 and r²(x, x) = 0 exactly.
    pub fn sqdist_to_point(x: &[f64], ld: usize, z: &[f64], out: &mut [f64]) {
        let len = out.len();
        let full = len / ROWS1 * ROWS1;
        for start in (0..full).step_by(ROWS1) {
            out[start..start + ROWS1].copy_from_slice(&sqdist_block::<ROWS1>(x, ld, start, z));
        }
        for i in full..len {
            out[i] = sqdist_row(x, ld, i, z);
        }
    }
}

multiversion! {
    /// [`sqdist_to_point`] for four points at once (`z4[4k + c]` is coordinate k of point c):
    /// `out[c·len + i]` for i < len = out.len() / 4. Each x element is loaded once for all four.
    pub fn sqdist_to_4_points(x: &[f64], ld: usize, z4: &[f64], out: &mut [f64]) {
        let len = out.len() / 4;
        let d = z4.len() / 4;
        let full = len / ROWS4 * ROWS4;
        for start in (0..full).step_by(ROWS4) {
            let mut acc = [[0.0f64; ROWS4]; 4];
            for k in 0..d {
                let xk = &x[k * ld + start..k * ld + start + ROWS4];
                let zk = &z4[4 * k..4 * k + 4];
                for c in 0..4 {
                    for l in 0..ROWS4 {
                        let t = xk[l] - zk[c];
                        acc[c][l] = t.mul_add(t, acc[c][l]);
                    }
                }
            }
            for (c, a) in acc.iter().enumerate() {
                out[c * len + start..c * len + start + ROWS4].copy_from_slice(a);
            }
        }
        let mut zc = vec![0.0; d];
        for c in 0..4 {
            for k in 0..d {
                zc[k] = z4[4 * k + c];
            }
            for i in full..len {
                out[c * len + i] = sqdist_row(x, ld, i, &zc);
            }
        }
    }
}

multiversion! {
    /// One farthest-point-sampling step: `mind[i] ← min(mind[i], ‖x_i − z‖²)` over all rows of a
    /// column-major `n × d` block, fused with the maximum of the updated `mind`, which is
    /// written to `max_out`.
    pub fn min_sqdist_update(x: &[f64], ld: usize, z: &[f64], mind: &mut [f64], max_out: &mut f64) {
        let len = mind.len();
        let full = len / ROWS1 * ROWS1;
        let mut lanes = [f64::NEG_INFINITY; ROWS1];
        for start in (0..full).step_by(ROWS1) {
            let dist = sqdist_block::<ROWS1>(x, ld, start, z);
            let m = &mut mind[start..start + ROWS1];
            for l in 0..ROWS1 {
                m[l] = m[l].min(dist[l]);
                lanes[l] = lanes[l].max(m[l]);
            }
        }
        let mut max = lanes.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b));
        for i in full..len {
            mind[i] = mind[i].min(sqdist_row(x, ld, i, z));
            max = max.max(mind[i]);
        }
        *max_out = max;
    }
}

multiversion! {
    /// In place `v ← s·e^(c·v)` (RBF: c = −½ on r²).
    pub fn scaled_exp(v: &mut [f64], c: f64, s: f64) {
        for x in v.iter_mut() {
            *x = s * exp(c * *x);
        }
    }
}

multiversion! {
    /// In place Matérn of order `p` + ½ (p ∈ {0, 1, 2}) on squared scaled distances:
    /// ν=½: s·e^(−r); ν=3/2: s·(1+√3r)e^(−√3r); ν=5/2: s·(1+√5r+5r²/3)e^(−√5r).
    pub fn matern_from_r2(v: &mut [f64], p: u8, s: f64) {
        match p {
            0 => {
                for x in v.iter_mut() {
                    *x = s * exp(-x.sqrt());
                }
            }
            1 => {
                let c = 3f64.sqrt();
                for x in v.iter_mut() {
                    let sr = c * x.sqrt();
                    *x = s * (1.0 + sr) * exp(-sr);
                }
            }
            _ => {
                let c = 5f64.sqrt();
                for x in v.iter_mut() {
                    let r2 = *x;
                    let sr = c * r2.sqrt();
                    *x = s * (1.0 + sr + (5.0 / 3.0) * r2) * exp(-sr);
                }
            }
        }
    }
}

/// Index of the largest value among those with `mask[i] == false`; ties go to the lowest index
/// (as `torch.max` / `argmax`). `None` if every entry is masked.
pub fn argmax_unmasked(v: &[f64], mask: &[bool]) -> Option<(usize, f64)> {
    let mut best: Option<(usize, f64)> = None;
    for (i, (&x, &m)) in v.iter().zip(mask).enumerate() {
        if m {
            continue;
        }
        match best {
            Some((_, b)) if !(x > b) => {}
            _ => best = Some((i, x)),
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_matches_libm() {
        let mut worst = 0.0f64;
        for i in -70_000..=70_899 {
            let x = i as f64 * 0.01 + 0.003_7;
            let got = exp(x);
            let want = x.exp();
            worst = worst.max(((got - want) / want).abs());
        }
        assert!(worst < 1e-15, "worst relative error {worst}");
        assert_eq!(exp(-700.5), 0.0);
        assert_eq!(exp(-1e300), 0.0);
        assert_eq!(exp(0.0), 1.0);
    }

    #[test]
    fn blocked_distance_loops_match_naive() {
        // 203 rows: full 64- and 16-row blocks plus remainders.
        let (n, d, ld) = (203usize, 5usize, 210usize);
        let x: Vec<f64> = (0..ld * d).map(|i| ((i * 37 % 101) as f64 * 0.13).sin()).collect();
        let z4: Vec<f64> = (0..4 * d).map(|i| (i as f64 * 0.7).cos()).collect();
        let naive = |i: usize, c: usize| (0..d).map(|k| (x[k * ld + i] - z4[4 * k + c]).powi(2)).sum::<f64>();
        let mut four = vec![0.0; 4 * n];
        sqdist_to_4_points(&x, ld, &z4, &mut four);
        let mut mind = vec![f64::INFINITY; n];
        let mut max = 0.0;
        for c in 0..4 {
            let z: Vec<f64> = (0..d).map(|k| z4[4 * k + c]).collect();
            let mut one = vec![0.0; n];
            sqdist_to_point(&x, ld, &z, &mut one);
            min_sqdist_update(&x, ld, &z, &mut mind, &mut max);
            for i in 0..n {
                assert!((one[i] - naive(i, c)).abs() < 1e-14, "one-point row {i}");
                // Same summation order: bit-identical to the single-point loop.
                assert_eq!(four[c * n + i], one[i], "four-point row {i}");
            }
        }
        let want: Vec<f64> = (0..n).map(|i| (0..4).map(|c| naive(i, c)).fold(f64::INFINITY, f64::min)).collect();
        for i in 0..n {
            assert!((mind[i] - want[i]).abs() < 1e-14);
        }
        assert_eq!(max, mind.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b)));
    }

    #[test]
    fn sqdist_and_argmax() {
        // two columns (dims), ld 3, points (0,1), (2,3), (4,5).
        let x = [0.0, 2.0, 4.0, 1.0, 3.0, 5.0];
        let mut out = [0.0; 3];
        sqdist_to_point(&x, 3, &[1.0, 1.0], &mut out);
        assert_eq!(out, [1.0, 5.0, 25.0]);
        assert_eq!(argmax_unmasked(&out, &[false, false, true]), Some((1, 5.0)));
        assert_eq!(argmax_unmasked(&[2.0, 2.0], &[false, false]), Some((0, 2.0)));
        assert_eq!(argmax_unmasked(&[2.0], &[true]), None);
    }
}
