//! Sobol generator matrices from Joe & Kuo's `new-joe-kuo-6.21201` direction numbers, for the first
//! four dimensions: the one copy of the table behind the master's 3-D volume walk
//! (`gridlight_master::volume`) and the renderer's per-pixel sample sequences (`gridlight_renderer::sobol`),
//! checked here against scipy's vectors. No dependencies: it sits below both.

#![no_std]

/// (s, a, m) of Joe–Kuo dimensions 2..=4; dimension 1 is the van der Corput sequence.
const JOE_KUO: [(u32, u32, &[u32]); 3] = [(1, 0, &[1]), (2, 1, &[1, 3]), (3, 1, &[1, 3, 1])];

/// Most dimensions [`matrices`] knows.
pub const MAX_DIMENSIONS: usize = JOE_KUO.len() + 1;

/// `matrices::<D>()[d][k]`: the 32-bit column XORed in when bit k of the index is set, for dimension
/// `d` of the first `D` (at most [`MAX_DIMENSIONS`]).
pub fn matrices<const D: usize>() -> [[u32; 32]; D] {
    const { assert!(D <= MAX_DIMENSIONS, "Joe-Kuo table holds four dimensions") };
    let mut out = [[0u32; 32]; D];
    if D == 0 {
        return out;
    }
    for (k, v) in out[0].iter_mut().enumerate() {
        *v = 1u32 << (31 - k);
    }
    for (d, &(s, a, m)) in JOE_KUO.iter().take(D.saturating_sub(1)).enumerate() {
        let v = &mut out[d + 1];
        let s = s as usize;
        for k in 0..32 {
            v[k] = if k < s {
                m[k] << (31 - k)
            } else {
                let mut x = v[k - s] ^ (v[k - s] >> s);
                for j in 1..s {
                    if (a >> (s - 1 - j)) & 1 == 1 {
                        x ^= v[k - j];
                    }
                }
                x
            };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fewer dimensions are a prefix of more; the first columns are Joe–Kuo's m values.
    #[test]
    fn fewer_dimensions_are_a_prefix_and_the_columns_start_as_published() {
        let four = matrices::<4>();
        assert_eq!(matrices::<3>()[..], four[..3]);
        assert_eq!(four[0][0], 1 << 31);
        assert_eq!(four[1][0], 1 << 31);
        // Dimension 3 (s = 2, m = 1, 3): columns 1·2^31, 3·2^30.
        assert_eq!((four[2][0], four[2][1]), (1 << 31, 3 << 30));
        // Dimension 4 (s = 3, m = 1, 3, 1): 1·2^31, 3·2^30, 1·2^29.
        assert_eq!(
            (four[3][0], four[3][1], four[3][2]),
            (1 << 31, 3 << 30, 1 << 29)
        );
        // Every column of a Sobol matrix has its diagonal bit set (the matrix is invertible).
        for m in four {
            for (k, c) in m.iter().enumerate() {
                assert_eq!(c >> (31 - k) & 1, 1);
            }
        }
    }

    /// The first 1024 points of scipy's unscrambled 3-D Sobol sequence, from the repository's copy of
    /// `../shared/vectors` (`fixtures/PROVENANCE.md`), so all of them are checked with or without
    /// `../shared`. scipy enumerates points in Gray-code order: its point i is our point gray(i).
    #[test]
    fn first_points_match_scipy() {
        let m = matrices::<3>();
        let text = include_str!("../../fixtures/sobol3d_unscrambled_first1024.csv");
        let mut n = 0;
        for line in text
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        {
            let mut v = line.split(',').map(|x| x.trim().parse::<f64>().unwrap());
            let i = v.next().unwrap() as u32;
            let g = i ^ (i >> 1);
            let mut dims = 0;
            for (d, want) in v.enumerate() {
                let got = (0..32)
                    .filter(|k| g >> k & 1 == 1)
                    .fold(0, |acc, k| acc ^ m[d][k]);
                // The fixture's values are exact dyadic fractions, so equality is exact.
                assert_eq!(f64::from(got) / 4_294_967_296.0, want, "point {i} dim {d}");
                dims += 1;
            }
            assert_eq!(dims, 3, "point {i}");
            n += 1;
        }
        assert_eq!(n, 1024);
    }
}
