//! The random draws of the official evaluation, reproduced exactly: NumPy's legacy `RandomState`
//! (MT19937, `seed(int)`, `randint(n, size)`) and CPython's `random` (MT19937 seeded by `init_by_array`,
//! `random.sample` of a population). With `--seed 10` these give the official coverage subsets and intra
//! windows bit for bit (checked against `reference/eval/rng_draws.json`).

const N: usize = 624;
const M: usize = 397;

/// The Mersenne Twister MT19937.
#[derive(Clone)]
pub struct Mt19937 {
    mt: [u32; N],
    idx: usize,
}

impl Mt19937 {
    /// `init_genrand(s)`.
    pub fn new(seed: u32) -> Self {
        let mut mt = [0u32; N];
        mt[0] = seed;
        for i in 1..N {
            mt[i] = 1812433253u32.wrapping_mul(mt[i - 1] ^ (mt[i - 1] >> 30)).wrapping_add(i as u32);
        }
        Mt19937 { mt, idx: N }
    }

    /// `init_by_array(key)`.
    pub fn from_key(key: &[u32]) -> Self {
        let mut s = Self::new(19650218);
        let mt = &mut s.mt;
        let (mut i, mut j) = (1usize, 0usize);
        let klen = key.len().max(1);
        for _ in 0..N.max(klen) {
            mt[i] = (mt[i] ^ (mt[i - 1] ^ (mt[i - 1] >> 30)).wrapping_mul(1664525)).wrapping_add(key.get(j).copied().unwrap_or(0)).wrapping_add(j as u32);
            i += 1;
            j += 1;
            if i >= N {
                mt[0] = mt[N - 1];
                i = 1;
            }
            if j >= klen {
                j = 0;
            }
        }
        for _ in 0..N - 1 {
            mt[i] = (mt[i] ^ (mt[i - 1] ^ (mt[i - 1] >> 30)).wrapping_mul(1566083941)).wrapping_sub(i as u32);
            i += 1;
            if i >= N {
                mt[0] = mt[N - 1];
                i = 1;
            }
        }
        mt[0] = 0x8000_0000;
        s.idx = N;
        s
    }

    pub fn next_u32(&mut self) -> u32 {
        if self.idx >= N {
            for k in 0..N {
                let y = (self.mt[k] & 0x8000_0000) | (self.mt[(k + 1) % N] & 0x7fff_ffff);
                let mut v = self.mt[(k + M) % N] ^ (y >> 1);
                if y & 1 != 0 {
                    v ^= 0x9908_b0df;
                }
                self.mt[k] = v;
            }
            self.idx = 0;
        }
        let mut y = self.mt[self.idx];
        self.idx += 1;
        y ^= y >> 11;
        y ^= (y << 7) & 0x9d2c_5680;
        y ^= (y << 15) & 0xefc6_0000;
        y ^ (y >> 18)
    }
}

/// NumPy's legacy `np.random.seed(s)` + `np.random.randint(n)`: masked rejection sampling on 32-bit draws.
pub struct NumpyLegacy(Mt19937);

impl NumpyLegacy {
    pub fn seed(s: u32) -> Self {
        NumpyLegacy(Mt19937::new(s))
    }
    /// One `randint(0, n)` value.
    pub fn randint(&mut self, n: u64) -> u64 {
        let rng = n - 1;
        if rng == 0 {
            return 0;
        }
        let mut mask = rng;
        for s in [1, 2, 4, 8, 16, 32] {
            mask |= mask >> s;
        }
        if rng <= 0xffff_ffff {
            loop {
                let v = (self.0.next_u32() as u64) & mask;
                if v <= rng {
                    return v;
                }
            }
        }
        loop {
            let hi = self.0.next_u32() as u64;
            let lo = self.0.next_u32() as u64;
            let v = ((hi << 32) | lo) & mask;
            if v <= rng {
                return v;
            }
        }
    }
}

/// CPython's `random.seed(int)` + `random.sample(range(n), k)`.
pub struct PyRandom(Mt19937);

impl PyRandom {
    pub fn seed(s: u64) -> Self {
        let key: Vec<u32> = if s == 0 {
            vec![0]
        } else {
            vec![(s & 0xffff_ffff) as u32, (s >> 32) as u32].into_iter().rev().skip_while(|&w| w == 0).collect::<Vec<_>>().into_iter().rev().collect()
        };
        PyRandom(Mt19937::from_key(&key))
    }
    fn getrandbits(&mut self, k: u32) -> u64 {
        (self.0.next_u32() >> (32 - k)) as u64
    }
    fn randbelow(&mut self, n: u64) -> u64 {
        let k = 64 - n.leading_zeros();
        loop {
            let r = self.getrandbits(k);
            if r < n {
                return r;
            }
        }
    }
    /// `random.sample(population, k)` as indices into a population of size `n` (k <= n, small n: the pool method).
    pub fn sample(&mut self, n: usize, k: usize) -> Vec<usize> {
        let mut setsize = 21usize;
        if k > 5 {
            setsize += 4usize.pow(((3 * k) as f64).log(4.0).ceil() as u32);
        }
        let mut result = Vec::with_capacity(k);
        if n <= setsize {
            let mut pool: Vec<usize> = (0..n).collect();
            for i in 0..k {
                let j = self.randbelow((n - i) as u64) as usize;
                result.push(pool[j]);
                pool[j] = pool[n - i - 1];
            }
        } else {
            let mut selected = std::collections::HashSet::new();
            for _ in 0..k {
                let mut j = self.randbelow(n as u64) as usize;
                while selected.contains(&j) {
                    j = self.randbelow(n as u64) as usize;
                }
                selected.insert(j);
                result.push(j);
            }
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mt19937_reference_values() {
        // first outputs of init_genrand(5489), the reference implementation's default seed
        let mut m = Mt19937::new(5489);
        assert_eq!(m.next_u32(), 3499211612);
        assert_eq!(m.next_u32(), 581869302);
    }
}
