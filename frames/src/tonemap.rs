//! Tonemapping for the 8-bit previews: Reinhard then sRGB ([`tonemap`]), and the plain sRGB curve
//! ([`srgb8`]) for renders shown at an exposure.

/// Reinhard then sRGB, to 8 bits: the PNG previews and the monitor's RGBA8 frames.
///
/// A table instead of a `powf` per channel (a third of writing a frame): radiances from 2^-14 to
/// 2^8 fall into buckets of 2^15 consecutive floats (8 mantissa bits), narrower than any step of the
/// curve, so each bucket holds one byte value or two with the radiance where it steps up. Below and
/// above the range the curve is flat (0 and 255). Byte for byte the curve's own result.
pub fn tonemap(c: f32) -> u8 {
    if c.is_sign_negative() || !c.is_finite() {
        return tonemap_exact(c);
    }
    let t = table();
    let Some(i) = c.to_bits().checked_sub(t.start) else {
        return t.below;
    };
    let i = (i >> BUCKET_BITS) as usize;
    match (t.low.get(i), t.step.get(i)) {
        (Some(&low), Some(&step)) => low + (c >= step) as u8,
        _ => t.above,
    }
}

const BUCKET_BITS: u32 = 15;

struct Table {
    /// Bits of the first float in the table's range.
    start: u32,
    below: u8,
    above: u8,
    /// Per bucket: its lower byte value, and where it steps up by one (infinity: it does not).
    low: Vec<u8>,
    step: Vec<f32>,
}

fn table() -> &'static Table {
    static TABLE: std::sync::OnceLock<Table> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let start = 2f32.powi(-14).to_bits();
        let end = 2f32.powi(8).to_bits();
        let buckets = ((end - start) >> BUCKET_BITS) as usize;
        let (mut low, mut step) = (Vec::with_capacity(buckets), Vec::with_capacity(buckets));
        for b in 0..buckets as u32 {
            let first = start + (b << BUCKET_BITS);
            let last = first + (1 << BUCKET_BITS) - 1;
            let (lo, hi) = (
                tonemap_exact(f32::from_bits(first)),
                tonemap_exact(f32::from_bits(last)),
            );
            assert!(hi - lo <= 1, "the tonemap steps twice within bucket {b}");
            let mut at = f32::INFINITY;
            if hi > lo {
                let (mut l, mut h) = (first, last);
                while l < h {
                    let mid = l + (h - l) / 2;
                    if tonemap_exact(f32::from_bits(mid)) >= hi {
                        h = mid;
                    } else {
                        l = mid + 1;
                    }
                }
                at = f32::from_bits(l);
            }
            low.push(lo);
            step.push(at);
        }
        Table {
            start,
            below: tonemap_exact(f32::from_bits(start - 1)),
            above: tonemap_exact(f32::from_bits(end)),
            low,
            step,
        }
    })
}

fn tonemap_exact(c: f32) -> u8 {
    // Reinhard, then the sRGB curve.
    let x = (c / (1.0 + c)).clamp(0.0, 1.0);
    let s = if x <= 0.0031308 {
        x * 12.92
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// Linear to sRGB, clamped to [0, 1], to 8 bits (no tonemap curve).
pub fn srgb8(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.0031308 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stepped tonemap is the curve itself, byte for byte, over radiances from 0 to far above
    /// white (every 97th float: ~11 M values) and the odd ones.
    #[test]
    fn tonemap_steps_equal_the_curve() {
        let end = 1e4f32.to_bits();
        let mut bits = 0u32;
        while bits <= end {
            let c = f32::from_bits(bits);
            assert_eq!(tonemap(c), tonemap_exact(c), "radiance {c:e}");
            bits += 97;
        }
        for c in [
            0.0,
            -0.0,
            -0.5,
            -2.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN_POSITIVE,
        ] {
            assert_eq!(tonemap(c), tonemap_exact(c), "radiance {c:e}");
        }
        let t = table();
        assert_eq!((t.below, t.above), (0, 255), "flat outside the table");
        for &at in t.step.iter().filter(|s| s.is_finite()) {
            assert_eq!(tonemap(at), tonemap_exact(at));
            let below = f32::from_bits(at.to_bits() - 1);
            assert_eq!(tonemap(below), tonemap_exact(below), "just below {at:e}");
        }
        assert_eq!(
            t.step.iter().filter(|s| s.is_finite()).count(),
            255,
            "every step found"
        );
    }
}
