//! Result payloads: per pixel RGB sums as little-endian `f32 × 3` and sample counts as little-endian
//! `u32`, both in job order. Raw bytes instead of `repeated float` because a master ingests tens of
//! millions of them per second and a copy is all a decode should cost.

/// Packs a job's volume indices as little-endian u32 (`None` if one does not fit).
pub fn pack_indices(pixels: &[u64]) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(pixels.len() * 4);
    for &p in pixels {
        out.extend_from_slice(&u32::try_from(p).ok()?.to_le_bytes());
    }
    Some(out)
}

/// Unpacks volume indices, or `None` when the length is not a multiple of 4.
pub fn unpack_indices(bytes: &[u8]) -> Option<Vec<u64>> {
    Some(unpack_u32s(bytes)?.into_iter().map(u64::from).collect())
}

/// Packs per-pixel first sample indices (little-endian u32).
pub fn pack_u32s(values: &[u32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Unpacks little-endian u32s, or `None` when the length is not a multiple of 4.
pub fn unpack_u32s(bytes: &[u8]) -> Option<Vec<u32>> {
    if !bytes.len().is_multiple_of(4) {
        return None;
    }
    Some(
        bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect(),
    )
}

/// Packs RGB sums.
pub fn pack_sums(sums: &[[f32; 3]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(sums.len() * 12);
    for s in sums {
        for c in s {
            out.extend_from_slice(&c.to_le_bytes());
        }
    }
    out
}

/// Packs counts; all equal to `spp` packs to nothing (the wire's "spp each").
pub fn pack_counts(counts: &[u32], spp: u32) -> Vec<u8> {
    if counts.iter().all(|&c| c == spp) {
        return Vec::new();
    }
    counts.iter().flat_map(|c| c.to_le_bytes()).collect()
}

/// The RGB sum of pixel `i` in packed sums (the caller checked the length is `12·n`).
#[inline]
pub fn sum_at(sums: &[u8], i: usize) -> [f32; 3] {
    let c = &sums[i * 12..i * 12 + 12];
    let f = |k: usize| f32::from_le_bytes(c[k..k + 4].try_into().unwrap());
    [f(0), f(4), f(8)]
}

/// Unpacks `n` counts (empty bytes: `spp` each), or `None` when the length is neither 0 nor `4·n`.
pub fn unpack_counts(bytes: &[u8], n: usize, spp: u32) -> Option<Vec<u32>> {
    if bytes.is_empty() {
        return Some(vec![spp; n]);
    }
    if bytes.len() != n.checked_mul(4)? {
        return None;
    }
    Some(
        bytes
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_lengths() {
        let sums = vec![[1.0, -2.5, f32::NAN], [0.0, 3.0, 1e30]];
        let b = pack_sums(&sums);
        assert_eq!(b.len(), 24);
        let back = [sum_at(&b, 0), sum_at(&b, 1)];
        assert_eq!(back[0][..2], sums[0][..2]);
        assert!(back[0][2].is_nan());
        assert_eq!(back[1], sums[1]);
        assert_eq!(pack_counts(&[4, 4, 4], 4), Vec::<u8>::new());
        assert_eq!(unpack_counts(&[], 3, 4).unwrap(), vec![4, 4, 4]);
        let c = pack_counts(&[4, 3], 4);
        assert_eq!(unpack_counts(&c, 2, 4).unwrap(), vec![4, 3]);
        assert!(unpack_counts(&c, 3, 4).is_none());
        let idx = pack_indices(&[0, 7, u32::MAX as u64]).unwrap();
        assert_eq!(unpack_indices(&idx).unwrap(), vec![0, 7, u32::MAX as u64]);
        assert!(pack_indices(&[1 << 32]).is_none());
        assert!(unpack_indices(&idx[..5]).is_none());
    }
}
