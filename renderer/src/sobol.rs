//! Sobol generator matrices (Joe & Kuo's `new-joe-kuo-6.21201` direction numbers) for the first four
//! dimensions, which the kernels use as the base of their Owen-scrambled per-pixel sequences.
//!
//! The table is `gridlight-sobol`'s, shared with the master's 3-D volume walk (the two crates never
//! depend on each other), and checked against scipy's vectors there.

/// `matrices()[d][k]`: the 32-bit column XORed in when bit k of the index is set, for dimension d.
pub fn matrices() -> [[u32; 32]; 4] {
    gridlight_sobol::matrices::<4>()
}

/// The matrices transposed into the layout of the shader's `Params.sobol` (bit k → 4 dimensions).
pub fn shader_table() -> [[u32; 4]; 32] {
    let m = matrices();
    std::array::from_fn(|k| [m[0][k], m[1][k], m[2][k], m[3][k]])
}

/// Unscrambled Sobol point `index` in dimension `d` (0..4), as 32-bit fixed point.
pub fn sample(index: u32, d: usize) -> u32 {
    let m = matrices();
    (0..32)
        .filter(|k| index >> k & 1 == 1)
        .fold(0, |acc, k| acc ^ m[d][k])
}

/// The shaders' integer hash (`hash_u32` in `shaders/common.wgsl`).
pub fn hash_u32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// The shaders' `hash_combine`.
pub fn hash_combine(seed: u32, v: u32) -> u32 {
    seed ^ (hash_u32(v)
        .wrapping_add(0x9e37_79b9)
        .wrapping_add(seed << 6)
        .wrapping_add(seed >> 2))
}

/// Seed of pixel (x, y) of *absolute* frame `frame`'s sample sequence. It is computed here, once per
/// pixel, and handed to the kernels in `Pixel.seed`, so no kernel can key a sequence by the frame's
/// position inside whatever range a worker happened to build.
pub fn pixel_seed(seed: u32, frame: u32, x: u32, y: u32) -> u32 {
    hash_combine(hash_combine(hash_combine(hash_u32(seed), frame), x), y)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every aligned run of 2^k points has one point in each of the 2^k elementary intervals of each
    /// dimension, and dims (0, 1) form a (0, m, 2)-net.
    #[test]
    fn stratified() {
        for d in 0..4 {
            let mut seen = vec![false; 256];
            for i in 0..256 {
                seen[(sample(i, d) >> 24) as usize] = true;
            }
            assert!(seen.iter().all(|&s| s), "dimension {d}");
        }
        let mut cells = vec![0; 256];
        for i in 0..256u32 {
            cells[((sample(i, 0) >> 28) * 16 + (sample(i, 1) >> 28)) as usize] += 1;
        }
        assert!(cells.iter().all(|&c| c == 1));
    }
}
