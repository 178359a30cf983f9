//! Finished outputs (`gridlight-viewer --open DIR`): `summary.json` and `frame_NNNN.exr` as the master
//! writes them (channels `R`, `G`, `B`, `spp`, `reconstructed`), read without the master's code — the
//! files are the contract.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum OutputsError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error("{path}: not a gridlight summary: {message}")]
    Summary { path: String, message: String },
    #[error("{path}: {message}")]
    Frame { path: String, message: String },
}

pub use gridlight_frames::{Frame, Summary};

/// A folder of finished outputs.
#[derive(Clone, Debug)]
pub struct Outputs {
    pub dir: PathBuf,
    pub summary: Summary,
}

impl Outputs {
    pub fn open(dir: &Path) -> Result<Outputs, OutputsError> {
        let summary = gridlight_frames::read_summary(dir).map_err(|e| match e {
            gridlight_frames::FramesError::Summary { path, message } => {
                OutputsError::Summary { path, message }
            }
            e => OutputsError::Read {
                path: dir
                    .join(gridlight_frames::SUMMARY_FILE)
                    .display()
                    .to_string(),
                message: e.to_string(),
            },
        })?;
        Ok(Outputs {
            dir: dir.to_path_buf(),
            summary,
        })
    }

    pub fn frame_path(&self, frame: u32) -> PathBuf {
        gridlight_frames::frame_path(&self.dir, frame, "exr")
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
    gridlight_frames::read_frame(path).map_err(|e| OutputsError::Frame {
        path: path.display().to_string(),
        message: match e {
            gridlight_frames::FramesError::Exr { message, .. }
            | gridlight_frames::FramesError::Content { message, .. } => message,
            e => e.to_string(),
        },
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
                read_exr(&gridlight_frames::frame_path(dir, frame, "exr")).map(std::sync::Arc::new)
            }
            Reference::Still(f) => Ok(f.clone()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write_frame(path: &Path, w: usize, h: usize, with_spp: bool) {
        let ch = |v: f32| vec![v; w * h];
        let mut list = vec![("R", ch(0.25)), ("G", ch(0.5)), ("B", ch(1.0))];
        if with_spp {
            list.push(("spp", ch(7.0)));
            list.push(("reconstructed", ch(1.0)));
        }
        gridlight_frames::write_exr(
            path,
            (w as u32, h as u32),
            list,
            gridlight_frames::Compression::Fast,
        )
        .unwrap();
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
