//! Finished outputs (`gridlight-viewer --open DIR`): `summary.json` and `frame_NNNN.exr` as the master
//! writes them (channels `R`, `G`, `B`, `spp`, `reconstructed`), read without the master's code — the
//! files are the contract.

use std::path::{Path, PathBuf};

use serde::Deserialize;

#[derive(Debug, thiserror::Error)]
pub enum OutputsError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("{path}: not a gridlight summary: {message}")]
    Summary { path: String, message: String },
    #[error("{path}: {message}")]
    Frame { path: String, message: String },
}

/// The part of `summary.json` the viewer shows.
#[derive(Clone, Debug, Default, Deserialize, PartialEq)]
pub struct Summary {
    pub method: String,
    pub faults: String,
    pub width: u32,
    pub height: u32,
    pub first_frame: u32,
    pub frames: u32,
    #[serde(default)]
    pub deadline_s: f64,
    #[serde(default)]
    pub passes: u64,
    #[serde(default)]
    pub samples_accepted: u64,
    #[serde(default)]
    pub samples_rejected: u64,
    #[serde(default)]
    pub samples_lost: u64,
    #[serde(default)]
    pub frame_mean_spp: Vec<f64>,
    /// Absent in older outputs (the timeline then plays at 24 fps).
    #[serde(default)]
    pub fps: f32,
}

/// One frame: linear RGB, samples per pixel, and which pixels were reconstructed (row-major).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<[f32; 3]>,
    pub spp: Vec<f32>,
    pub reconstructed: Vec<bool>,
}

/// A folder of finished outputs.
#[derive(Clone, Debug)]
pub struct Outputs {
    pub dir: PathBuf,
    pub summary: Summary,
}

impl Outputs {
    pub fn open(dir: &Path) -> Result<Outputs, OutputsError> {
        let path = dir.join("summary.json");
        let bytes = std::fs::read(&path).map_err(|e| OutputsError::Read {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        let summary: Summary =
            serde_json::from_slice(&bytes).map_err(|e| OutputsError::Summary {
                path: path.display().to_string(),
                message: e.to_string(),
            })?;
        if summary.frames == 0 || summary.width == 0 || summary.height == 0 {
            return Err(OutputsError::Summary {
                path: path.display().to_string(),
                message: "no frames or an empty image size".into(),
            });
        }
        Ok(Outputs {
            dir: dir.to_path_buf(),
            summary,
        })
    }

    pub fn frame_path(&self, frame: u32) -> PathBuf {
        self.dir.join(format!("frame_{frame:04}.exr"))
    }

    /// Reads absolute frame `frame`; its size must be the summary's.
    pub fn frame(&self, frame: u32) -> Result<Frame, OutputsError> {
        let s = &self.summary;
        let path = self.frame_path(frame);
        let err = |message: String| OutputsError::Frame {
            path: path.display().to_string(),
            message,
        };
        if !(s.first_frame..s.first_frame + s.frames).contains(&frame) {
            return Err(err(format!(
                "frame {frame} is outside the run's frames {}..{}",
                s.first_frame,
                s.first_frame + s.frames
            )));
        }
        let f = read_exr(&path)?;
        if (f.width, f.height) != (s.width, s.height) {
            return Err(err(format!(
                "{}x{}, the run is {}x{}",
                f.width, f.height, s.width, s.height
            )));
        }
        Ok(f)
    }
}

/// Reads an EXR's R, G, B and, where present, `spp` and `reconstructed` channels (absent: 0 and none).
pub fn read_exr(path: &Path) -> Result<Frame, OutputsError> {
    let err = |message: String| OutputsError::Frame {
        path: path.display().to_string(),
        message,
    };
    let image =
        exr::prelude::read_first_flat_layer_from_file(path).map_err(|e| err(e.to_string()))?;
    let layer = image.layer_data;
    let (w, h) = (layer.size.width() as u32, layer.size.height() as u32);
    let n = layer.size.area();
    let channel = |name: &str| -> Option<Vec<f32>> {
        let c = layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.to_string() == name)?;
        Some(
            (0..n)
                .map(|i| c.sample_data.value_by_flat_index(i).to_f32())
                .collect(),
        )
    };
    let need = |name: &str| channel(name).ok_or_else(|| err(format!("no channel {name}")));
    let (r, g, b) = (need("R")?, need("G")?, need("B")?);
    Ok(Frame {
        width: w,
        height: h,
        rgb: (0..n).map(|i| [r[i], g[i], b[i]]).collect(),
        spp: channel("spp").unwrap_or_else(|| vec![0.0; n]),
        reconstructed: channel("reconstructed")
            .map(|v| v.iter().map(|&x| x > 0.5).collect())
            .unwrap_or_else(|| vec![false; n]),
    })
}

/// What `--reference` names: a folder of `frame_NNNN.exr` (a high-spp render of every frame, as the
/// experiments' reference cache or `gridlight-worker render` write it) or one EXR used for every frame
/// (a still, such as the shared Mitsuba references).
#[derive(Clone, Debug)]
pub enum Reference {
    Frames(PathBuf),
    Still(std::sync::Arc<Frame>),
}

impl Reference {
    pub fn open(path: &Path) -> Result<Reference, OutputsError> {
        if path.is_dir() {
            Ok(Reference::Frames(path.to_path_buf()))
        } else if path.is_file() {
            Ok(Reference::Still(std::sync::Arc::new(read_exr(path)?)))
        } else {
            Err(OutputsError::Read {
                path: path.display().to_string(),
                message: "no such folder or EXR file".into(),
            })
        }
    }

    /// The reference of absolute frame `frame`.
    pub fn frame(&self, frame: u32) -> Result<std::sync::Arc<Frame>, OutputsError> {
        match self {
            Reference::Frames(dir) => {
                read_exr(&dir.join(format!("frame_{frame:04}.exr"))).map(std::sync::Arc::new)
            }
            Reference::Still(f) => Ok(f.clone()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use exr::prelude::*;

    fn write_frame(path: &Path, w: usize, h: usize, with_spp: bool) {
        let ch = |v: f32| FlatSamples::F32(vec![v; w * h]);
        let mut list = vec![
            AnyChannel::new("R", ch(0.25)),
            AnyChannel::new("G", ch(0.5)),
            AnyChannel::new("B", ch(1.0)),
        ];
        if with_spp {
            list.push(AnyChannel::new("spp", ch(7.0)));
            list.push(AnyChannel::new("reconstructed", ch(1.0)));
        }
        let layer = Layer::new(
            (w, h),
            LayerAttributes::named("test"),
            Encoding::SMALL_FAST_LOSSLESS,
            AnyChannels::sort(SmallVec::from_vec(list)),
        );
        Image::from_layer(layer).write().to_file(path).unwrap();
    }

    fn summary(dir: &Path, frames: u32) {
        std::fs::write(
            dir.join("summary.json"),
            format!(
                r#"{{"method":"mqs","faults":"nf","width":4,"height":3,"first_frame":10,"frames":{frames},"frame_mean_spp":[7.0,7.0],"extra":1}}"#
            ),
        )
        .unwrap();
    }

    #[test]
    fn a_finished_run_opens_with_its_frames() {
        let d = tempfile::tempdir().unwrap();
        summary(d.path(), 2);
        write_frame(&d.path().join("frame_0010.exr"), 4, 3, true);
        write_frame(&d.path().join("frame_0011.exr"), 4, 3, false);
        let o = Outputs::open(d.path()).unwrap();
        assert_eq!(o.summary.method, "mqs");
        assert_eq!(o.summary.frames, 2);
        let f = o.frame(10).unwrap();
        assert_eq!((f.width, f.height, f.rgb.len()), (4, 3, 12));
        assert_eq!(f.rgb[5], [0.25, 0.5, 1.0]);
        assert!(f.spp.iter().all(|&s| s == 7.0));
        assert!(f.reconstructed.iter().all(|&r| r));
        // A frame without spp/reconstructed channels still shows.
        let g = o.frame(11).unwrap();
        assert!(g.spp.iter().all(|&s| s == 0.0) && g.reconstructed.iter().all(|&r| !r));
    }

    #[test]
    fn bad_folders_and_frames_get_clear_errors() {
        let d = tempfile::tempdir().unwrap();
        let e = Outputs::open(d.path()).unwrap_err().to_string();
        assert!(e.contains("summary.json"), "{e}");
        std::fs::write(d.path().join("summary.json"), "{not json").unwrap();
        let e = Outputs::open(d.path()).unwrap_err().to_string();
        assert!(e.contains("not a gridlight summary"), "{e}");
        summary(d.path(), 2);
        let o = Outputs::open(d.path()).unwrap();
        let e = o.frame(12).unwrap_err().to_string();
        assert!(e.contains("outside the run's frames 10..12"), "{e}");
        let e = o.frame(10).unwrap_err().to_string();
        assert!(e.contains("frame_0010.exr"), "{e}");
        write_frame(&d.path().join("frame_0010.exr"), 5, 3, true);
        let e = o.frame(10).unwrap_err().to_string();
        assert!(e.contains("5x3, the run is 4x3"), "{e}");
    }
}
