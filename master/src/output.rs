//! A run's outputs: per frame `frame_NNNN.exr` (R, G, B mean radiance, spp, reconstructed) and a
//! tonemapped `frame_NNNN.png`, and `summary.json`.

use std::path::Path;

use exr::prelude::{
    AnyChannel, AnyChannels, Encoding, FlatSamples, Image, Layer, LayerAttributes, SmallVec,
    WritableImage,
};
use serde::{Deserialize, Serialize};

use crate::recon::Reconstructed;

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: {message}")]
    Write { path: String, message: String },
    #[error("reading the frames back from the store: {0}")]
    Store(#[from] crate::store::StoreError),
}

/// The run's figures, as written to `summary.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub method: String,
    pub faults: String,
    pub deadline_s: f64,
    pub elapsed_s: f64,
    pub frames: u32,
    pub first_frame: u32,
    pub width: u32,
    pub height: u32,
    pub samples_accepted: u64,
    pub samples_rejected: u64,
    pub samples_lost: u64,
    /// Results accepted, rejected and lost.
    #[serde(default)]
    pub jobs_accepted: u64,
    #[serde(default)]
    pub jobs_rejected: u64,
    #[serde(default)]
    pub jobs_lost: u64,
    /// The rejected results the fault model leads one to expect (Σ of its rate at each returned
    /// result) and the variance of that count (Σ p(1 − p)).
    #[serde(default)]
    pub rejections_expected: f64,
    #[serde(default)]
    pub rejections_variance: f64,
    pub passes: u64,
    pub spp_per_pass: u32,
    pub min_spp: u32,
    pub mean_spp: f64,
    pub max_spp: u32,
    pub reconstructed_pixels: u64,
    /// Mean spp per frame, in frame order.
    pub frame_mean_spp: Vec<f64>,
    /// When the outputs were complete, relative to the deadline (negative: before it).
    #[serde(default)]
    pub overshoot_s: f64,
    /// Seconds from the last accepted result to complete outputs.
    #[serde(default)]
    pub finish_s: f64,
    /// `wall`, or `virtual` for a simulated grid (times in virtual seconds, outputs take none).
    #[serde(default)]
    pub clock: String,
    /// The animation's frame rate.
    #[serde(default)]
    pub fps: f32,
    /// How pixels without samples were filled: `nearest` or `spatio-temporal`.
    #[serde(default)]
    pub reconstruction: String,
    /// How samples were drawn: `owen-sobol` or `independent`.
    #[serde(default)]
    pub sampler: String,
}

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

/// Writes `frame_NNNN.exr` and `frame_NNNN.png` for absolute frame number `frame`: `spp` is the
/// frame's sample counts as the store holds them, `rec` its reconstruction.
pub fn write_frame(
    dir: &Path,
    frame: u32,
    (width, height): (u32, u32),
    spp: &[u32],
    rec: &Reconstructed,
) -> Result<(), OutputError> {
    let (w, h) = (width as usize, height as usize);
    assert_eq!(spp.len(), w * h, "one count per pixel");
    let exr_path = dir.join(format!("frame_{frame:04}.exr"));
    let ch = |c: usize| FlatSamples::F32(rec.rgb.iter().map(|p| p[c]).collect());
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = SmallVec::from_vec(vec![
        AnyChannel::new("R", ch(0)),
        AnyChannel::new("G", ch(1)),
        AnyChannel::new("B", ch(2)),
        AnyChannel::new(
            "spp",
            FlatSamples::F32(
                spp.iter()
                    .zip(&rec.filled)
                    .map(|(&s, &f)| if f { 0.0 } else { s as f32 })
                    .collect(),
            ),
        ),
        AnyChannel::new(
            "reconstructed",
            FlatSamples::F32(rec.filled.iter().map(|&f| f as u8 as f32).collect()),
        ),
    ]);
    // Uncompressed: the outputs are written in time the deadline keeps free for them, and PIZ took
    // 5–7 × as long for a noisy float frame (0.2–0.28 s against 0.04 s at 1024×768 on one core) to
    // save a third of its bytes. Readers take any compression; squeeze the files afterwards if disk
    // matters more than the deadline.
    let layer = Layer::new(
        (w, h),
        LayerAttributes::named("gridlight"),
        Encoding::UNCOMPRESSED,
        AnyChannels::sort(list),
    );
    atomically(&exr_path, |tmp| {
        Image::from_layer(layer)
            .write()
            .non_parallel()
            .to_file(tmp)
            .map_err(|e| e.to_string())
    })?;
    let png_path = dir.join(format!("frame_{frame:04}.png"));
    let bytes: Vec<u8> = rec.rgb.iter().flat_map(|p| p.map(tonemap)).collect();
    atomically(&png_path, |tmp| write_png(tmp, w as u32, h as u32, &bytes))
}

/// An sRGB PNG with fdeflate's fast mode: 5–6 ms for a noisy 1024×768 frame against 83 ms for the
/// image crate's default (`Balanced`), for files about 14 % larger (`examples/outputs.rs`
/// measures both). 720 frames of the paper's size spend under 5 s on it instead of a minute.
pub fn write_png(path: &Path, width: u32, height: u32, rgb8: &[u8]) -> Result<(), String> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let file = std::fs::File::create(path).map_err(|e| e.to_string())?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(rgb8, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    std::io::Write::flush(&mut out).map_err(|e| e.to_string())
}

/// Writes `path` through a temporary name beside it and renames it into place, so a full disk or a
/// crash leaves the previous file (or none), never a torn one under the final name.
fn atomically(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), String>,
) -> Result<(), OutputError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = std::path::PathBuf::from(tmp);
    let fail = |message: String| OutputError::Write {
        path: path.display().to_string(),
        message,
    };
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(fail(e));
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        fail(e.to_string())
    })
}

pub fn write_summary(dir: &Path, s: &Summary) -> Result<(), OutputError> {
    let bytes = serde_json::to_vec_pretty(s).expect("serialises");
    atomically(&dir.join("summary.json"), |tmp| {
        std::fs::write(tmp, &bytes).map_err(|e| e.to_string())
    })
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
