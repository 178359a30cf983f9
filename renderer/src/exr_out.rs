//! The worker's image files — renders (`frame_NNNN.exr`) and previews — through the frame-file
//! contract ([`gridlight_frames`]), so the worker, the master and the viewer read and write them alike.

use std::path::Path;

pub use gridlight_frames::{Exr as ExrImage, FramesError as ImageIoError, read_exr};

/// Writes a float32 EXR (fast lossless compression) whose channels are `(name, row-major values of
/// width × height)`.
pub fn write_exr(
    path: &Path,
    width: u32,
    height: u32,
    channels: Vec<(&str, Vec<f32>)>,
) -> Result<(), ImageIoError> {
    gridlight_frames::write_exr(
        path,
        (width, height),
        channels,
        gridlight_frames::Compression::Fast,
    )
}

/// Saves linear RGB as an sRGB PNG after multiplying by `exposure` (clamped, no tonemap curve).
pub fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    rgb: &[[f32; 3]],
    exposure: f32,
) -> Result<(), ImageIoError> {
    let bytes: Vec<u8> = rgb
        .iter()
        .flat_map(|p| p.map(|c| gridlight_frames::srgb8(c * exposure)))
        .collect();
    gridlight_frames::atomically(path, |tmp| {
        gridlight_frames::write_png(tmp, (width, height), &bytes)
    })
}
