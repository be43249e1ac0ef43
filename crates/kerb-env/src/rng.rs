//! NumPy-compatible random numbers: `SeedSequence` seeding and the PCG64 bit generator.
//!
//! `reset(seed)` must build the same track as Gymnasium for the same integer seed, and Gymnasium
//! draws its track from `np.random.Generator(PCG64(SeedSequence(seed)))`. This module reproduces
//! that stream bit for bit (spec §2.3). The agent reuses the same generator for its own seeded
//! randomness (weight init, ε-greedy, replay sampling), because its state is two `u128`s that a
//! checkpoint can store exactly.

/// PCG64's 128-bit LCG multiplier (NumPy's `PCG_DEFAULT_MULTIPLIER_128`).
const PCG_MULTIPLIER: u128 = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645;

const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_L: u32 = 0xca01_f9dd;
const MIX_R: u32 = 0x4973_f715;
const POOL_SIZE: usize = 4;

/// The PCG64 (XSL-RR 128/64) generator NumPy uses by default, with NumPy's double and bounded
/// integer conversions.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pcg64 {
    state: u128,
    increment: u128,
}

/// NumPy's `Generator.integers(0, n)` on PCG64, exactly: Lemire's method on 32-bit draws, and
/// NumPy's bit generator keeps the high half of a 64-bit output for its next 32-bit draw,
/// however many doubles are drawn between (a double takes a whole 64-bit output and leaves the
/// kept half alone). [`Pcg64::below`] discards that half, so a second `integers` call on the
/// same stream needs this. Doubles come from [`NumpyIntegers::stream`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NumpyIntegers {
    rng: Pcg64,
    high_half: Option<u32>,
}

impl NumpyIntegers {
    /// Integer draws on `rng`, with no half kept (a freshly seeded bit generator).
    pub fn new(rng: Pcg64) -> Self {
        NumpyIntegers {
            rng,
            high_half: None,
        }
    }

    /// The stream, for doubles.
    pub fn stream(&mut self) -> &mut Pcg64 {
        &mut self.rng
    }

    fn next_u32(&mut self) -> u32 {
        if let Some(half) = self.high_half.take() {
            return half;
        }
        let word = self.rng.next_u64();
        self.high_half = Some((word >> 32) as u32);
        word as u32
    }

    /// `integers(0, n)`, 0 < n ≤ 2^32.
    pub fn integers(&mut self, n: u64) -> u64 {
        assert!(n > 0 && n <= 1 << 32, "integers(0, {n}) is out of range");
        let mut m = self.next_u32() as u64 * n;
        if (m as u32 as u64) < n {
            let threshold = (u32::MAX as u64 - (n - 1)) % n;
            while (m as u32 as u64) < threshold {
                m = self.next_u32() as u64 * n;
            }
        }
        m >> 32
    }
}

/// The complete state of a [`Pcg64`], for checkpoints: restoring it continues the stream exactly.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Pcg64State {
    /// The 128-bit LCG state, as a decimal string would lose nothing but JSON numbers would.
    #[serde(with = "u128_as_string")]
    pub state: u128,
    /// The odd LCG increment.
    #[serde(with = "u128_as_string")]
    pub increment: u128,
}

impl Pcg64 {
    /// The generator `np.random.default_rng(seed)` builds for a non-negative integer seed.
    pub fn from_seed(seed: u64) -> Self {
        let words = seed_sequence_words(seed);
        let initstate = ((words[0] as u128) << 64) | words[1] as u128;
        let initseq = ((words[2] as u128) << 64) | words[3] as u128;
        let mut rng = Pcg64 {
            state: 0,
            increment: (initseq << 1) | 1,
        };
        rng.advance_lcg();
        rng.state = rng.state.wrapping_add(initstate);
        rng.advance_lcg();
        rng
    }

    /// Restores a generator from a saved state.
    pub fn from_state(saved: Pcg64State) -> Self {
        Pcg64 {
            state: saved.state,
            increment: saved.increment | 1,
        }
    }

    /// The state to save; [`Pcg64::from_state`] continues from exactly here.
    pub fn state(&self) -> Pcg64State {
        Pcg64State {
            state: self.state,
            increment: self.increment,
        }
    }

    fn advance_lcg(&mut self) {
        self.state = self
            .state
            .wrapping_mul(PCG_MULTIPLIER)
            .wrapping_add(self.increment);
    }

    /// The next raw 64-bit output.
    pub fn next_u64(&mut self) -> u64 {
        self.advance_lcg();
        let hi = (self.state >> 64) as u64;
        let lo = self.state as u64;
        (hi ^ lo).rotate_right((self.state >> 122) as u32)
    }

    /// A uniform double in [0, 1), as `Generator.random()`.
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / 9_007_199_254_740_992.0)
    }

    /// A uniform double in [low, high), as `Generator.uniform(low, high)`.
    pub fn uniform(&mut self, low: f64, high: f64) -> f64 {
        let span = high - low;
        low + span * self.next_f64()
    }

    /// A uniform integer in [0, n) for n ≤ 2^32, as `Generator.integers(n)`: NumPy's 32-bit
    /// Lemire draw on the low half of one 64-bit output (the high half is discarded, which
    /// matches NumPy for every later double draw).
    pub fn below(&mut self, n: u32) -> u32 {
        assert!(n > 0, "below(0) has no valid output");
        if n == 1 {
            return 0;
        }
        let threshold = n.wrapping_neg() % n;
        loop {
            let x = self.next_u64() as u32;
            let m = x as u64 * n as u64;
            if (m as u32) >= threshold {
                return (m >> 32) as u32;
            }
        }
    }

    /// A fresh generator for a sub-stream, derived from this one's next outputs; used where
    /// independent streams (for example per worker thread) must stay reproducible.
    pub fn split(&mut self) -> Self {
        let state = ((self.next_u64() as u128) << 64) | self.next_u64() as u128;
        let increment = ((self.next_u64() as u128) << 64) | self.next_u64() as u128;
        Pcg64 {
            state,
            increment: increment | 1,
        }
    }
}

/// NumPy `SeedSequence(seed).generate_state(4, uint64)`.
fn seed_sequence_words(seed: u64) -> [u64; 4] {
    let entropy: Vec<u32> = if seed >> 32 == 0 {
        vec![seed as u32]
    } else {
        vec![seed as u32, (seed >> 32) as u32]
    };
    let mut hash_const = INIT_A;
    let mut hashmix = |value: u32| -> u32 {
        let mut v = value ^ hash_const;
        hash_const = hash_const.wrapping_mul(MULT_A);
        v = v.wrapping_mul(hash_const);
        v ^ (v >> 16)
    };
    let mix = |x: u32, y: u32| -> u32 {
        let r = MIX_L.wrapping_mul(x).wrapping_sub(MIX_R.wrapping_mul(y));
        r ^ (r >> 16)
    };
    let mut pool = [0u32; POOL_SIZE];
    for (i, slot) in pool.iter_mut().enumerate() {
        *slot = hashmix(entropy.get(i).copied().unwrap_or(0));
    }
    for src in 0..POOL_SIZE {
        for dst in 0..POOL_SIZE {
            if src != dst {
                let hashed = hashmix(pool[src]);
                pool[dst] = mix(pool[dst], hashed);
            }
        }
    }
    for &word in entropy.iter().skip(POOL_SIZE) {
        for slot in pool.iter_mut() {
            let hashed = hashmix(word);
            *slot = mix(*slot, hashed);
        }
    }
    let mut out_const = INIT_B;
    let mut words32 = [0u32; 8];
    for (k, out) in words32.iter_mut().enumerate() {
        let mut v = pool[k % POOL_SIZE] ^ out_const;
        out_const = out_const.wrapping_mul(MULT_B);
        v = v.wrapping_mul(out_const);
        *out = v ^ (v >> 16);
    }
    let mut words = [0u64; 4];
    for (j, w) in words.iter_mut().enumerate() {
        *w = words32[2 * j] as u64 | ((words32[2 * j + 1] as u64) << 32);
    }
    words
}

mod u128_as_string {
    use serde::{Deserialize, Deserializer, Serializer};

    pub(super) fn serialize<S: Serializer>(value: &u128, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&value.to_string())
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<u128, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_zero_matches_numpy() {
        let mut rng = Pcg64::from_seed(0);
        assert_eq!(rng.next_f64(), 0.6369616873214543);
        assert_eq!(rng.next_f64(), 0.2697867137638703);
    }

    #[test]
    fn seed_42_matches_numpy() {
        let mut rng = Pcg64::from_seed(42);
        assert_eq!(rng.next_f64(), 0.7739560485559633);
    }

    #[test]
    fn track_draws_for_seed_zero_match_gymnasium() {
        let mut rng = Pcg64::from_seed(0);
        let noise_high = 2.0 * std::f64::consts::PI / 12.0;
        assert_eq!(noise_high, 0.5235987755982988);
        assert_eq!(rng.uniform(0.0, noise_high), 0.33351235958453995);
        assert_eq!(rng.uniform(50.0, 150.0), 76.97867137638703);
        assert_eq!(rng.uniform(0.0, noise_high), 0.021453686964939128);
        assert_eq!(rng.uniform(50.0, 150.0), 51.65276355285291);
    }

    #[test]
    fn saved_state_continues_the_stream() {
        let mut rng = Pcg64::from_seed(7);
        rng.next_u64();
        let saved = rng.state();
        let json = serde_json::to_string(&saved).unwrap();
        let mut restored = Pcg64::from_state(serde_json::from_str(&json).unwrap());
        for _ in 0..10 {
            assert_eq!(rng.next_u64(), restored.next_u64());
        }
    }

    #[test]
    fn below_stays_in_range() {
        let mut rng = Pcg64::from_seed(1);
        assert!((0..1000).all(|_| rng.below(3) < 3));
    }
}
