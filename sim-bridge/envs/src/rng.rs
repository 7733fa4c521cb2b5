//! Gymnasium's environment RNG, `np.random.Generator(PCG64(SeedSequence(seed)))`, reproduced
//! bit for bit so that a seeded `reset` draws the same initial state as Gymnasium does.
//!
//! `SeedSequence` is ported from numpy's `numpy/random/bit_generator.pyx` (class
//! `SeedSequence`: `_hashmix`, `_mix`, `mix_entropy`, `generate_state`), and the floating-point
//! draws from `numpy/random/src/distributions/distributions.c` (`next_double`,
//! `random_uniform`). numpy is BSD-3-Clause licensed, Copyright (c) 2005-2025 NumPy Developers;
//! the SeedSequence algorithm itself is Melissa O'Neill's seed_seq design as adapted by numpy.
//! `standard_normal` follows numpy's 256-layer ziggurat (`random_standard_normal` in the same
//! file), with numpy's own tables, which build.rs reads from the numpy wheel.
//! The PCG64 generator is not ported: `rand_pcg::Pcg64` is the same 128-bit LCG with the XSL-RR
//! output and, given numpy's seeding split, the same stream.

use rand::RngCore;
use rand_pcg::Pcg64;

// numpy's constants (bit_generator.pyx); the pool holds 4 uint32 words.
const POOL_SIZE: usize = 4;
const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 4 * 8 / 2;

/// numpy `SeedSequence(entropy)` without spawn keys, for integer entropy.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SeedSequence {
    pool: [u32; POOL_SIZE],
}

fn hashmix(value: u32, hash_const: &mut u32) -> u32 {
    let mut value = value ^ *hash_const;
    *hash_const = hash_const.wrapping_mul(MULT_A);
    value = value.wrapping_mul(*hash_const);
    value ^ (value >> XSHIFT)
}

fn mix(x: u32, y: u32) -> u32 {
    let r = MIX_MULT_L.wrapping_mul(x).wrapping_sub(MIX_MULT_R.wrapping_mul(y));
    r ^ (r >> XSHIFT)
}

impl SeedSequence {
    /// `SeedSequence(seed)` for a non-negative Python int that fits in 64 bits.
    pub fn new(seed: u64) -> Self {
        // numpy's _int_to_uint32_array: little-endian 32-bit words, at least one word, so
        // seeds below 2^32 contribute one word and larger ones two (this changes the mixing).
        let mut words = vec![seed as u32];
        if seed >> 32 != 0 {
            words.push((seed >> 32) as u32);
        }
        Self::from_entropy_words(&words)
    }

    /// `SeedSequence` from an already assembled uint32 entropy array (numpy's
    /// `get_assembled_entropy()`).
    pub fn from_entropy_words(entropy: &[u32]) -> Self {
        let mut pool = [0u32; POOL_SIZE];
        let mut hash_const = INIT_A;
        for (i, slot) in pool.iter_mut().enumerate() {
            *slot = hashmix(entropy.get(i).copied().unwrap_or(0), &mut hash_const);
        }
        for i_src in 0..POOL_SIZE {
            for i_dst in 0..POOL_SIZE {
                if i_src != i_dst {
                    let h = hashmix(pool[i_src], &mut hash_const);
                    pool[i_dst] = mix(pool[i_dst], h);
                }
            }
        }
        for &word in entropy.iter().skip(POOL_SIZE) {
            for slot in pool.iter_mut() {
                let h = hashmix(word, &mut hash_const);
                *slot = mix(*slot, h);
            }
        }
        SeedSequence { pool }
    }

    /// `generate_state(n_words, np.uint32)`.
    pub fn generate_state_u32(&self, n_words: usize) -> Vec<u32> {
        let mut hash_const = INIT_B;
        (0..n_words)
            .map(|i| {
                let mut v = self.pool[i % POOL_SIZE] ^ hash_const;
                hash_const = hash_const.wrapping_mul(MULT_B);
                v = v.wrapping_mul(hash_const);
                v ^ (v >> XSHIFT)
            })
            .collect()
    }

    /// `generate_state(n_words, np.uint64)`: numpy views the uint32 state as little-endian
    /// uint64, so word 2k is the low half.
    pub fn generate_state_u64(&self, n_words: usize) -> Vec<u64> {
        self.generate_state_u32(2 * n_words).chunks_exact(2).map(|w| u64::from(w[0]) | (u64::from(w[1]) << 32)).collect()
    }
}

/// `np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))`, for the draws the
/// environments use.
#[derive(Clone, Debug)]
pub struct NumpyGenerator {
    pcg: Pcg64,
}

impl NumpyGenerator {
    pub fn new(seed: u64) -> Self {
        let s = SeedSequence::new(seed).generate_state_u64(4);
        let initstate = (u128::from(s[0]) << 64) | u128::from(s[1]);
        let initseq = (u128::from(s[2]) << 64) | u128::from(s[3]);
        // rand_pcg's new() performs numpy's pcg_setseq_128_srandom_r: inc = initseq<<1 | 1,
        // then state = (inc + initstate) stepped once.
        NumpyGenerator { pcg: Pcg64::new(initstate, initseq) }
    }

    /// `bit_generator.random_raw()`.
    pub fn next_u64(&mut self) -> u64 {
        self.pcg.next_u64()
    }

    /// `Generator.random()`: 53 high bits, one u64 per draw.
    pub fn random(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// `Generator.uniform(low, high)` for one element; numpy computes `high - low` first.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        let range = high - low;
        low + range * self.random()
    }
}

mod ziggurat {
    include!(concat!(env!("OUT_DIR"), "/ziggurat_tables.rs"));
    /// The ziggurat's base-strip edge r and 1/r (numpy's `ziggurat_nor_r`, `ziggurat_nor_inv_r`).
    pub(crate) const R: f64 = 3.654_152_885_361_008_8;
    pub(crate) const INV_R: f64 = 0.273_661_237_329_758_27;
}

impl NumpyGenerator {
    /// `Generator.standard_normal()` for one element, consuming the stream as numpy does: one
    /// u64 per draw in the 99% case (layer index from the low 8 bits, then a sign bit, then a
    /// 52-bit magnitude), extra doubles only for the tail and wedge rejections.
    pub fn standard_normal(&mut self) -> f64 {
        use ziggurat::{FI_DOUBLE as FI, INV_R, KI_DOUBLE as KI, R, WI_DOUBLE as WI};
        loop {
            let mut r = self.next_u64();
            let idx = (r & 0xff) as usize;
            r >>= 8;
            let negative = r & 1 == 1;
            let rabs = (r >> 1) & 0x000f_ffff_ffff_ffff;
            let mut x = rabs as f64 * WI[idx];
            if negative {
                x = -x;
            }
            if rabs < KI[idx] {
                return x;
            }
            if idx == 0 {
                // Tail beyond r (Marsaglia's method); 1 - U keeps log away from 0.
                loop {
                    let xx = -INV_R * (-self.random()).ln_1p();
                    let yy = -(-self.random()).ln_1p();
                    if yy + yy > xx * xx {
                        return if (rabs >> 8) & 1 == 1 { -(R + xx) } else { R + xx };
                    }
                }
            } else if (FI[idx - 1] - FI[idx]) * self.random() + FI[idx] < (-0.5 * x * x).exp() {
                return x;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Expected values printed by numpy 2.4.6:
    // [int(x) for x in np.random.SeedSequence(s).generate_state(4, np.uint64)]
    #[test]
    fn seed_sequence_matches_numpy() {
        let cases: [(u64, [u64; 4]); 6] = [
            (0, [15793235383387715774, 12390638538380655177, 2361836109651742017, 3188717715514472916]),
            (1, [7434755675892716031, 10007452063617845036, 5266248848659119178, 15045448681910192573]),
            (42, [11465652750463011511, 15382171918060459190, 9018504550953525431, 3703499796004394495]),
            (12345, [13091511679009522556, 13538552136045918767, 7269824232120749972, 4520223790601600371]),
            // two-word entropy
            (1 << 32, [5836529245451711556, 8811601478698894690, 4323349454413245209, 13668837544996263139]),
            (u64::MAX, [12591116029944179981, 1268942265879420026, 1998214320288580263, 12063755697402456310]),
        ];
        for (seed, want) in cases {
            assert_eq!(SeedSequence::new(seed).generate_state_u64(4), want, "seed {seed}");
        }
    }

    // g = Generator(PCG64(SeedSequence(42))); [int(g.bit_generator.random_raw()) for _ in range(3)]
    #[test]
    fn pcg64_stream_matches_numpy() {
        let mut g = NumpyGenerator::new(42);
        let got: Vec<u64> = (0..3).map(|_| g.next_u64()).collect();
        assert_eq!(got, [14276969152011380360, 8095878257575067585, 15838336090824644132]);
    }

    // np.random.default_rng(s).standard_normal(2000) for s in (0, 7): every value, bit for bit,
    // including the draws that take numpy's rejection branches.
    const NORMAL_CHECKS: [(u64, u64); 2] = [(0, 0x4bc1a6309c23c4c5), (7, 0x859778275ecdd4e7)];

    #[test]
    fn standard_normal_matches_numpy_checksum() {
        let mut g = NumpyGenerator::new(0);
        let first: Vec<f64> = (0..3).map(|_| g.standard_normal()).collect();
        assert_eq!(first, [0.1257302210933933, -0.1321048632913019, 0.6404226504432821]);
        for (seed, want_sum_bits) in NORMAL_CHECKS {
            let mut g = NumpyGenerator::new(seed);
            let mut h: u64 = 0;
            for _ in 0..2000 {
                h = h.rotate_left(5) ^ g.standard_normal().to_bits();
            }
            assert_eq!(h, want_sum_bits, "seed {seed}");
        }
    }

    // g = Generator(PCG64(SeedSequence(42))); g.uniform(-np.pi, np.pi), g.random()
    #[test]
    fn float_draws_match_numpy() {
        let mut g = NumpyGenerator::new(42);
        assert_eq!(g.uniform(-std::f64::consts::PI, std::f64::consts::PI), 1.721316619099806);
        assert_eq!(g.random(), 0.4388784397520523);
    }
}
