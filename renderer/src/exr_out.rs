//! Image files: float32 EXR frames with named channels, reading EXRs back, and tonemapped PNG previews.

use std::path::Path;

use exr::prelude::{
    AnyChannel, AnyChannels, Encoding, FlatSamples, Image, Layer, LayerAttributes, SmallVec,
    WritableImage, read_first_flat_layer_from_file,
};

#[derive(Debug, thiserror::Error)]
pub enum ImageIoError {
    #[error("{path}: {source}")]
    Exr {
        path: String,
        #[source]
        source: exr::error::Error,
    },
    #[error("{path}: {source}")]
    Png {
        path: String,
        #[source]
        source: image::ImageError,
    },
    #[error("{path}: {problem}")]
    Content { path: String, problem: String },
}

/// Writes a float32 EXR whose channels are `(name, row-major values of width × height)`.
pub fn write_exr(
    path: &Path,
    width: u32,
    height: u32,
    channels: Vec<(&str, Vec<f32>)>,
) -> Result<(), ImageIoError> {
    let n = (width * height) as usize;
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = channels
        .into_iter()
        .map(|(name, v)| {
            assert_eq!(
                v.len(),
                n,
                "channel {name} has {} values for {n} pixels",
                v.len()
            );
            AnyChannel::new(name, FlatSamples::F32(v))
        })
        .collect();
    let layer = Layer::new(
        (width as usize, height as usize),
        LayerAttributes::named("gridlight"),
        Encoding::SMALL_FAST_LOSSLESS,
        AnyChannels::sort(list),
    );
    Image::from_layer(layer)
        .write()
        .to_file(path)
        .map_err(|source| ImageIoError::Exr {
            path: path.display().to_string(),
            source,
        })
}

/// An EXR read back: size and channels by name.
#[derive(Debug, Clone)]
pub struct ExrImage {
    pub width: u32,
    pub height: u32,
    pub channels: Vec<(String, Vec<f32>)>,
}

impl ExrImage {
    pub fn channel(&self, name: &str) -> Option<&[f32]> {
        self.channels
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| &v[..])
    }

    /// Interleaved RGB (every pixel) from channels R, G, B.
    pub fn rgb(&self) -> Option<Vec<[f32; 3]>> {
        let (r, g, b) = (self.channel("R")?, self.channel("G")?, self.channel("B")?);
        Some((0..r.len()).map(|i| [r[i], g[i], b[i]]).collect())
    }
}

pub fn read_exr(path: &Path) -> Result<ExrImage, ImageIoError> {
    let err = |source| ImageIoError::Exr {
        path: path.display().to_string(),
        source,
    };
    let image = read_first_flat_layer_from_file(path).map_err(err)?;
    let layer = image.layer_data;
    let size = layer.size;
    let channels = layer
        .channel_data
        .list
        .iter()
        .map(|c| {
            let v = (0..size.area())
                .map(|i| c.sample_data.value_by_flat_index(i).to_f32())
                .collect();
            (c.name.to_string(), v)
        })
        .collect();
    Ok(ExrImage {
        width: size.width() as u32,
        height: size.height() as u32,
        channels,
    })
}

fn linear_to_srgb8(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.0031308 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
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
        .flat_map(|p| p.map(|c| linear_to_srgb8(c * exposure)))
        .collect();
    image::RgbImage::from_raw(width, height, bytes)
        .ok_or_else(|| ImageIoError::Content {
            path: path.display().to_string(),
            problem: "size mismatch".into(),
        })?
        .save(path)
        .map_err(|source| ImageIoError::Png {
            path: path.display().to_string(),
            source,
        })
}
