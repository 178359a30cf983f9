//! A run's outputs: per frame `frame_NNNN.exr` (R, G, B mean radiance, spp, reconstructed) and a
//! tonemapped `frame_NNNN.png`, and `summary.json` — the files of the frame-file contract
//! ([`gridlight_frames`]), written from what the store and the reconstruction hold.

use std::path::Path;

pub use gridlight_frames::{Summary, tonemap};

use crate::recon::Reconstructed;

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: {message}")]
    Write { path: String, message: String },
    #[error(transparent)]
    File(#[from] gridlight_frames::FramesError),
    #[error("reading the frames back from the store: {0}")]
    Store(#[from] crate::store::StoreError),
}

/// Writes `frame_NNNN.exr` and `frame_NNNN.png` for absolute frame number `frame`: `spp` is the
/// frame's sample counts as the store holds them, `rec` its reconstruction.
pub fn write_frame(
    dir: &Path,
    frame: u32,
    size: (u32, u32),
    spp: &[u32],
    rec: &Reconstructed,
) -> Result<(), OutputError> {
    assert_eq!(
        spp.len(),
        size.0 as usize * size.1 as usize,
        "one count per pixel"
    );
    Ok(gridlight_frames::write_frame(
        dir,
        frame,
        size,
        &rec.rgb,
        spp,
        &rec.filled,
    )?)
}

pub fn write_summary(dir: &Path, s: &Summary) -> Result<(), OutputError> {
    Ok(gridlight_frames::write_summary(dir, s)?)
}
