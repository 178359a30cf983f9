//! A run's outputs: per frame `frame_NNNN.exr` (R, G, B mean radiance, spp, reconstructed) and a
//! tonemapped `frame_NNNN.png`, and `summary.json`.

use std::path::Path;

use exr::prelude::{
    AnyChannel, AnyChannels, Encoding, FlatSamples, Image, Layer, LayerAttributes, SmallVec,
    WritableImage,
};
use serde::{Deserialize, Serialize};

use crate::recon::Reconstructed;
use crate::store::FrameSnapshot;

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
}

/// Reinhard then sRGB, to 8 bits: the PNG previews and the monitor's RGBA8 frames.
pub(crate) fn tonemap(c: f32) -> u8 {
    // Reinhard, then the sRGB curve.
    let x = (c / (1.0 + c)).clamp(0.0, 1.0);
    let s = if x <= 0.0031308 {
        x * 12.92
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// Writes `frame_NNNN.exr` and `frame_NNNN.png` for absolute frame number `frame`.
pub fn write_frame(
    dir: &Path,
    frame: u32,
    snap: &FrameSnapshot,
    rec: &Reconstructed,
) -> Result<(), OutputError> {
    let (w, h) = (snap.width as usize, snap.height as usize);
    let exr_path = dir.join(format!("frame_{frame:04}.exr"));
    let ch = |c: usize| FlatSamples::F32(rec.rgb.iter().map(|p| p[c]).collect());
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = SmallVec::from_vec(vec![
        AnyChannel::new("R", ch(0)),
        AnyChannel::new("G", ch(1)),
        AnyChannel::new("B", ch(2)),
        AnyChannel::new(
            "spp",
            FlatSamples::F32(
                snap.spp
                    .iter()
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
    let layer = Layer::new(
        (w, h),
        LayerAttributes::named("gridlight"),
        Encoding::SMALL_FAST_LOSSLESS,
        AnyChannels::sort(list),
    );
    atomically(&exr_path, |tmp| {
        Image::from_layer(layer)
            .write()
            .to_file(tmp)
            .map_err(|e| e.to_string())
    })?;
    let png_path = dir.join(format!("frame_{frame:04}.png"));
    let bytes: Vec<u8> = rec.rgb.iter().flat_map(|p| p.map(tonemap)).collect();
    let png = image::RgbImage::from_raw(w as u32, h as u32, bytes).expect("buffer matches size");
    atomically(&png_path, |tmp| {
        png.save_with_format(tmp, image::ImageFormat::Png)
            .map_err(|e| e.to_string())
    })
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
