//! The frame-file contract: what a gridlight run leaves in its output folder, written and read by
//! one piece of code for every crate that touches it (master, worker, viewer, tests).
//!
//! ```text
//! frame_NNNN.exr   float32 channels R, G, B (mean radiance), spp (samples the pixel holds; 0 where
//!                  it was reconstructed), reconstructed (1 where filled from neighbours); absolute
//!                  frame number NNNN. Renders of `gridlight-worker render` carry R, G, B (and spp).
//! frame_NNNN.png   the same frame tonemapped (Reinhard, then sRGB), 8-bit RGB
//! summary.json     the run's figures ([`Summary`])
//! ```
//!
//! [`tape`] is the other file between renderer and master: a volume's samples by index, rendered once
//! by `gridlight-worker tape` and replayed by the experiments' simulated grid.
//!
//! Core items: [`Exr`] with [`read_exr`]/[`write_exr`] (any channels), [`Frame`] with
//! [`read_frame`]/[`write_frame`] (the output frame's channels), [`Summary`] with
//! [`read_summary`]/[`write_summary`], [`RenderStats`] (what `gridlight-worker render --stats`
//! writes and the experiments read), [`rmse`], [`tonemap`] and [`srgb8`]. Files are written
//! through a temporary name and renamed ([`atomically`]), so a full disk or a crash never leaves a torn
//! file under the final name. No GPU and no UI here.

use std::path::{Path, PathBuf};

use exr::prelude::{
    AnyChannel, AnyChannels, Encoding, FlatSamples, Image, Layer, LayerAttributes, SmallVec,
    WritableImage,
};
use serde::{Deserialize, Serialize};

pub mod tape;
mod tonemap;
pub use tonemap::{srgb8, tonemap};

#[derive(Debug, thiserror::Error)]
pub enum FramesError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path}: {message}")]
    Exr { path: String, message: String },
    #[error("{path}: {message}")]
    Content { path: String, message: String },
    #[error("{path}: not a gridlight summary: {message}")]
    Summary { path: String, message: String },
}

fn io_error(path: &Path) -> impl Fn(String) -> FramesError + '_ {
    |message| FramesError::Io {
        path: path.display().to_string(),
        message,
    }
}

/// The file name of absolute frame `frame` with extension `ext` (`frame_0007.exr`).
pub fn frame_file(frame: u32, ext: &str) -> String {
    format!("frame_{frame:04}.{ext}")
}

/// The path of absolute frame `frame`'s `ext` file in `dir`.
pub fn frame_path(dir: &Path, frame: u32, ext: &str) -> PathBuf {
    dir.join(frame_file(frame, ext))
}

/// An EXR's first layer: its size and its channels by name (as f32, row-major).
#[derive(Clone, Debug, PartialEq)]
pub struct Exr {
    pub width: u32,
    pub height: u32,
    pub channels: Vec<(String, Vec<f32>)>,
}

impl Exr {
    pub fn channel(&self, name: &str) -> Option<&[f32]> {
        self.channels
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, v)| &v[..])
    }

    /// Interleaved RGB from channels R, G, B, or `None` when one is missing.
    pub fn rgb(&self) -> Option<Vec<[f32; 3]>> {
        let (r, g, b) = (self.channel("R")?, self.channel("G")?, self.channel("B")?);
        Some((0..r.len()).map(|i| [r[i], g[i], b[i]]).collect())
    }
}

/// Reads the first layer of an EXR (any compression, any sample type).
pub fn read_exr(path: &Path) -> Result<Exr, FramesError> {
    let image =
        exr::prelude::read_first_flat_layer_from_file(path).map_err(|e| FramesError::Exr {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    let layer = image.layer_data;
    let n = layer.size.area();
    let channels = layer
        .channel_data
        .list
        .iter()
        .map(|c| {
            let v = (0..n)
                .map(|i| c.sample_data.value_by_flat_index(i).to_f32())
                .collect();
            (c.name.to_string(), v)
        })
        .collect();
    Ok(Exr {
        width: layer.size.width() as u32,
        height: layer.size.height() as u32,
        channels,
    })
}

/// How an EXR is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    /// Uncompressed, on the calling thread: the outputs are written in the time the deadline keeps
    /// free for them, and PIZ took 5–7× as long for a noisy float frame (0.2–0.28 s against 0.04 s at
    /// 1024×768 on one core) to save a third of the bytes.
    None,
    /// Fast lossless compression on the exr crate's threads (renders written once, kept long).
    Fast,
}

/// Writes a float32 EXR whose channels are `(name, row-major values of width × height)`, through a
/// temporary name.
pub fn write_exr(
    path: &Path,
    (width, height): (u32, u32),
    channels: Vec<(&str, Vec<f32>)>,
    compression: Compression,
) -> Result<(), FramesError> {
    let n = width as usize * height as usize;
    if let Some((name, v)) = channels.iter().find(|(_, v)| v.len() != n) {
        return Err(FramesError::Content {
            path: path.display().to_string(),
            message: format!("channel {name} has {} values for {n} pixels", v.len()),
        });
    }
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = channels
        .into_iter()
        .map(|(name, v)| AnyChannel::new(name, FlatSamples::F32(v)))
        .collect();
    let encoding = match compression {
        Compression::None => Encoding::UNCOMPRESSED,
        Compression::Fast => Encoding::SMALL_FAST_LOSSLESS,
    };
    let layer = Layer::new(
        (width as usize, height as usize),
        LayerAttributes::named("gridlight"),
        encoding,
        AnyChannels::sort(list),
    );
    atomically(path, |tmp| {
        let image = Image::from_layer(layer);
        let w = image.write();
        match compression {
            Compression::None => w.non_parallel().to_file(tmp),
            Compression::Fast => w.to_file(tmp),
        }
        .map_err(|e| e.to_string())
    })
}

/// One output frame: linear RGB, samples per pixel and which pixels were reconstructed (row-major).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<[f32; 3]>,
    pub spp: Vec<f32>,
    pub reconstructed: Vec<bool>,
}

/// Reads a frame: R, G, B are required; `spp` and `reconstructed` read as 0 and none where absent
/// (a render, or a still reference).
pub fn read_frame(path: &Path) -> Result<Frame, FramesError> {
    let e = read_exr(path)?;
    let n = e.width as usize * e.height as usize;
    let rgb = e.rgb().ok_or_else(|| FramesError::Content {
        path: path.display().to_string(),
        message: "no R, G and B channels".into(),
    })?;
    Ok(Frame {
        width: e.width,
        height: e.height,
        rgb,
        spp: e
            .channel("spp")
            .map_or_else(|| vec![0.0; n], <[f32]>::to_vec),
        reconstructed: e
            .channel("reconstructed")
            .map_or_else(|| vec![false; n], |v| v.iter().map(|&x| x > 0.5).collect()),
    })
}

/// Writes `frame_NNNN.exr` (R, G, B, spp, reconstructed; uncompressed) and `frame_NNNN.png`
/// (tonemapped) for absolute frame `frame`: `spp` is what each pixel holds, `reconstructed` where
/// it was filled (its spp is written as 0 there).
pub fn write_frame(
    dir: &Path,
    frame: u32,
    (width, height): (u32, u32),
    rgb: &[[f32; 3]],
    spp: &[u32],
    reconstructed: &[bool],
) -> Result<(), FramesError> {
    let ch = |c: usize| rgb.iter().map(|p| p[c]).collect::<Vec<f32>>();
    let spp_channel = spp
        .iter()
        .zip(reconstructed)
        .map(|(&s, &f)| if f { 0.0 } else { s as f32 })
        .collect();
    let filled = reconstructed.iter().map(|&f| f as u8 as f32).collect();
    write_exr(
        &frame_path(dir, frame, "exr"),
        (width, height),
        vec![
            ("R", ch(0)),
            ("G", ch(1)),
            ("B", ch(2)),
            ("spp", spp_channel),
            ("reconstructed", filled),
        ],
        Compression::None,
    )?;
    let bytes: Vec<u8> = rgb.iter().flat_map(|p| p.map(tonemap)).collect();
    let png = frame_path(dir, frame, "png");
    atomically(&png, |tmp| write_png(tmp, (width, height), &bytes))
}

/// An sRGB PNG of 8-bit RGB with fdeflate's fast mode: 5–6 ms for a noisy 1024×768 frame against
/// 83 ms for the image crate's default (`Balanced`), for files about 14 % larger. 720 frames of the
/// paper's size spend under 5 s on it instead of a minute.
pub fn write_png(path: &Path, (width, height): (u32, u32), rgb8: &[u8]) -> Result<(), String> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    if rgb8.len() != width as usize * height as usize * 3 {
        return Err(format!(
            "{} bytes for a {width}x{height} RGB image",
            rgb8.len()
        ));
    }
    let file = std::fs::File::create(path).map_err(|e| e.to_string())?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Adaptive)
        .write_image(rgb8, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    std::io::Write::flush(&mut out).map_err(|e| e.to_string())
}

/// Linear RGB as an sRGB PNG after multiplying by `exposure` (the plain sRGB curve, clamped: no
/// tonemap), written atomically — how the worker shows a render's values as they are (previews,
/// a failed test's actual and diff images).
pub fn write_exposed_png(
    path: &Path,
    size: (u32, u32),
    rgb: &[[f32; 3]],
    exposure: f32,
) -> Result<(), FramesError> {
    let bytes: Vec<u8> = rgb
        .iter()
        .flat_map(|p| p.map(|c| srgb8(c * exposure)))
        .collect();
    atomically(path, |tmp| write_png(tmp, size, &bytes))
}

/// Writes `path` through a temporary name beside it and renames it into place, so a full disk or a
/// crash leaves the previous file (or none), never a torn one under the final name.
pub fn atomically(
    path: &Path,
    write: impl FnOnce(&Path) -> Result<(), String>,
) -> Result<(), FramesError> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    if let Err(e) = write(&tmp) {
        let _ = std::fs::remove_file(&tmp);
        return Err(io_error(path)(e));
    }
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io_error(path)(e.to_string())
    })
}

/// Where a run's work went: samples and results (jobs) accepted, rejected by the fault model, and lost
/// (leases that ran out, workers that left), and what the fault model leads one to expect. One
/// definition for the coordinator's counters, the store header's state and `summary.json`; keys absent
/// from older files read as 0.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Accounting {
    pub samples_accepted: u64,
    pub samples_rejected: u64,
    pub samples_lost: u64,
    pub jobs_accepted: u64,
    pub jobs_rejected: u64,
    pub jobs_lost: u64,
    /// Σ of the fault model's rejection rate at each returned result (the expected rejected count;
    /// a time-varying model's rate depends on when each result came back) and Σ p(1 − p), its
    /// variance.
    pub rejections_expected: f64,
    pub rejections_variance: f64,
}

/// The run's figures, as written to `summary.json`. Keys added after the first version default when
/// absent, so older outputs still read.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub method: String,
    pub faults: String,
    #[serde(default)]
    pub deadline_s: f64,
    #[serde(default)]
    pub elapsed_s: f64,
    pub frames: u32,
    pub first_frame: u32,
    pub width: u32,
    pub height: u32,
    /// Samples and results accepted, rejected and lost (flattened: the same keys as ever).
    #[serde(flatten)]
    pub accounting: Accounting,
    #[serde(default)]
    pub passes: u64,
    #[serde(default)]
    pub spp_per_pass: u32,
    #[serde(default)]
    pub min_spp: u32,
    #[serde(default)]
    pub mean_spp: f64,
    #[serde(default)]
    pub max_spp: u32,
    #[serde(default)]
    pub reconstructed_pixels: u64,
    /// Mean spp per frame, in frame order.
    #[serde(default)]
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
    /// The animation's frame rate (absent in older outputs: 0, shown at 24 fps).
    #[serde(default)]
    pub fps: f32,
    /// How pixels without samples were filled: `nearest` or `spatio-temporal`.
    #[serde(default)]
    pub reconstruction: String,
    /// How samples were drawn: `owen-sobol` or `independent`.
    #[serde(default)]
    pub sampler: String,
    /// What became of rejected and lost work: `reissue` or `discard` (older outputs: empty, which
    /// was reissue).
    #[serde(default)]
    pub lost_work: String,
    /// Worker registrations this master took (a worker that registers again counts again; a resumed
    /// run counts those since its resume; older outputs: 0).
    #[serde(default)]
    pub workers_seen: u64,
}

pub const SUMMARY_FILE: &str = "summary.json";

/// Pretty JSON, written atomically: readers never see half a file.
fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), FramesError> {
    let bytes = serde_json::to_vec_pretty(value).expect("frame-file contract types serialise");
    atomically(path, |tmp| {
        std::fs::write(tmp, &bytes).map_err(|e| e.to_string())
    })
}

/// One of the contract's JSON files; `what` names it in the error ("a render's stats").
fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> Result<T, FramesError> {
    let bytes = std::fs::read(path).map_err(|e| io_error(path)(e.to_string()))?;
    serde_json::from_slice(&bytes).map_err(|e| FramesError::Content {
        path: path.display().to_string(),
        message: format!("not {what}: {e}"),
    })
}

pub fn write_summary(dir: &Path, s: &Summary) -> Result<(), FramesError> {
    write_json(&dir.join(SUMMARY_FILE), s)
}

/// Reads `dir/summary.json`; a summary without frames or size is refused.
pub fn read_summary(dir: &Path) -> Result<Summary, FramesError> {
    let path = dir.join(SUMMARY_FILE);
    let bytes = std::fs::read(&path).map_err(|e| io_error(&path)(e.to_string()))?;
    let s: Summary = serde_json::from_slice(&bytes).map_err(|e| FramesError::Summary {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    if s.frames == 0 || s.width == 0 || s.height == 0 {
        return Err(FramesError::Summary {
            path: path.display().to_string(),
            message: "no frames or an empty image size".into(),
        });
    }
    Ok(s)
}

/// Every accepted sample is counted in exactly one output pixel, so the spp of every pixel of every
/// frame (`spp_sum`) must equal the summary's `samples_accepted`: the one check `gridlight-master
/// check` and the experiments both make of a finished run.
pub fn check_spp_sum(spp_sum: u64, summary: &Summary) -> Result<(), String> {
    let accepted = summary.accounting.samples_accepted;
    if spp_sum == accepted {
        Ok(())
    } else {
        Err(format!(
            "the frames' spp sum to {spp_sum}, the summary's samples_accepted is {accepted}"
        ))
    }
}

/// What `gridlight-worker render --stats FILE` writes: the declared contract between the worker and
/// the experiments that drive it (the reference's timing and per-frame cost come from it).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RenderStats {
    /// Seconds of the whole render (scene built, pipelines compiled, every frame rendered and written).
    pub seconds: f64,
    pub samples: u64,
    pub rays: u64,
    pub shadow_rays: u64,
    /// Samples dropped as non-finite.
    #[serde(default)]
    pub nonfinite: u64,
    #[serde(default)]
    pub adapter: String,
    pub frames: Vec<FrameStats>,
}

/// One frame of a [`RenderStats`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameStats {
    /// Absolute frame number.
    pub frame: u32,
    pub seconds: f64,
    pub samples: u64,
    pub rays: u64,
    pub shadow_rays: u64,
}

impl RenderStats {
    /// Rays (closest-hit + shadow) per second of the render.
    pub fn rays_per_second(&self) -> f64 {
        (self.rays + self.shadow_rays) as f64 / self.seconds.max(1e-9)
    }

    pub fn samples_per_second(&self) -> f64 {
        self.samples as f64 / self.seconds.max(1e-9)
    }

    /// Rays per frame relative to the mean frame: the per-frame cost.
    pub fn frame_cost(&self) -> Vec<f64> {
        let rays: Vec<f64> = self
            .frames
            .iter()
            .map(|f| (f.rays + f.shadow_rays) as f64)
            .collect();
        let mean = rays.iter().sum::<f64>() / rays.len().max(1) as f64;
        rays.iter().map(|r| r / mean.max(1.0)).collect()
    }

    pub fn write(&self, path: &Path) -> Result<(), FramesError> {
        write_json(path, self)
    }

    pub fn read(path: &Path) -> Result<RenderStats, FramesError> {
        read_json(path, "a render's stats")
    }
}

/// What `gridlight-worker connect --report FILE` writes (again after each registration, each refused
/// job and at the end, atomically, so a worker stopped at any moment leaves its latest state): the
/// declared contract for scripts and tests that ask what a worker did, instead of reading its log.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct WorkerReport {
    pub name: String,
    pub adapter: String,
    /// The worker id of every registration, in order (a master restart or a dropped worker makes
    /// another).
    pub registrations: Vec<u64>,
    /// Results the master took and stored, took and rejected by its fault model, and refused (late,
    /// lease lost, run over).
    pub results_accepted: u64,
    pub results_rejected: u64,
    pub results_refused: u64,
    /// Jobs this worker could not render and told the master so.
    pub jobs_refused: Vec<RefusedJob>,
    /// The master said the run is over (false while working, or when the worker gave up).
    pub finished: bool,
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RefusedJob {
    pub job: u64,
    pub reason: String,
}

impl WorkerReport {
    pub fn write(&self, path: &Path) -> Result<(), FramesError> {
        write_json(path, self)
    }

    pub fn read(path: &Path) -> Result<WorkerReport, FramesError> {
        read_json(path, "a worker's report")
    }
}

/// Σ over pixels and the three channels of the squared difference.
pub fn squared_error(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    assert_eq!(a.len(), b.len(), "images of different sizes");
    a.iter()
        .zip(b)
        .map(|(x, y)| (0..3).map(|c| ((x[c] - y[c]) as f64).powi(2)).sum::<f64>())
        .sum()
}

/// RMSE over pixels and the three channels: the error every table, chart and test of gridlight
/// reports (0 for empty images).
pub fn rmse(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    (squared_error(a, b) / (a.len() * 3).max(1) as f64).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The accounting is one struct in the code and the same flat keys in `summary.json` as ever; a
    /// summary from before the job counts reads them as 0.
    #[test]
    fn the_accounting_keeps_its_flat_keys() {
        let s = Summary {
            frames: 2,
            width: 4,
            height: 3,
            accounting: Accounting {
                samples_accepted: 7,
                jobs_lost: 2,
                rejections_expected: 0.5,
                ..Accounting::default()
            },
            ..Summary::default()
        };
        let v = serde_json::to_value(&s).unwrap();
        assert_eq!(v["samples_accepted"], 7);
        assert_eq!(v["jobs_lost"], 2);
        assert_eq!(v["rejections_expected"], 0.5);
        assert!(v.get("accounting").is_none(), "{v}");
        let old = r#"{"method":"mqs","faults":"nf","frames":2,"first_frame":0,"width":4,"height":3,
            "samples_accepted":9,"samples_rejected":1,"samples_lost":2}"#;
        let back: Summary = serde_json::from_str(old).unwrap();
        assert_eq!(
            back.accounting,
            Accounting {
                samples_accepted: 9,
                samples_rejected: 1,
                samples_lost: 2,
                ..Accounting::default()
            }
        );
    }

    #[test]
    fn a_frame_round_trips_through_its_files() {
        let dir = tempfile::tempdir().unwrap();
        let rgb: Vec<[f32; 3]> = (0..6).map(|i| [i as f32, 0.5, 2.0 * i as f32]).collect();
        let spp = [4, 0, 7, 1, 0, 9];
        let filled = [false, true, false, false, true, false];
        write_frame(dir.path(), 12, (3, 2), &rgb, &spp, &filled).unwrap();
        let f = read_frame(&frame_path(dir.path(), 12, "exr")).unwrap();
        assert_eq!((f.width, f.height), (3, 2));
        assert_eq!(f.rgb, rgb);
        assert_eq!(f.spp, vec![4.0, 0.0, 7.0, 1.0, 0.0, 9.0]);
        assert_eq!(f.reconstructed, filled);
        let png = image::open(frame_path(dir.path(), 12, "png"))
            .unwrap()
            .to_rgb8();
        assert_eq!(png.dimensions(), (3, 2));
        assert_eq!(
            png.get_pixel(1, 0).0,
            [tonemap(1.0), tonemap(0.5), tonemap(2.0)]
        );
        // Nothing left under temporary names.
        let names: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".partial")), "{names:?}");
    }

    #[test]
    fn bad_channels_and_files_get_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.exr");
        let e = write_exr(&p, (2, 2), vec![("R", vec![0.0; 3])], Compression::Fast).unwrap_err();
        assert!(
            e.to_string()
                .contains("channel R has 3 values for 4 pixels"),
            "{e}"
        );
        assert!(!p.exists(), "nothing written");
        write_exr(&p, (2, 1), vec![("Y", vec![1.0, 2.0])], Compression::Fast).unwrap();
        assert_eq!(read_exr(&p).unwrap().channel("Y"), Some(&[1.0, 2.0][..]));
        let e = read_frame(&p).unwrap_err();
        assert!(e.to_string().contains("no R, G and B"), "{e}");
        std::fs::write(&p, b"not an exr").unwrap();
        assert!(matches!(read_exr(&p), Err(FramesError::Exr { .. })));
    }

    #[test]
    fn summaries_round_trip_and_old_ones_read() {
        let dir = tempfile::tempdir().unwrap();
        let s = Summary {
            method: "mqs".into(),
            faults: "rf50".into(),
            frames: 3,
            width: 4,
            height: 2,
            frame_mean_spp: vec![1.0, 2.0, 3.0],
            sampler: "owen-sobol".into(),
            ..Summary::default()
        };
        write_summary(dir.path(), &s).unwrap();
        assert_eq!(read_summary(dir.path()).unwrap(), s);
        // The first version's keys only.
        std::fs::write(
            dir.path().join(SUMMARY_FILE),
            r#"{"method":"etpf","faults":"nf","frames":2,"first_frame":5,"width":8,"height":6}"#,
        )
        .unwrap();
        let old = read_summary(dir.path()).unwrap();
        assert_eq!(
            (old.first_frame, old.fps, old.sampler.as_str()),
            (5, 0.0, "")
        );
        std::fs::write(
            dir.path().join(SUMMARY_FILE),
            r#"{"method":"etpf","faults":"nf","frames":0,"first_frame":0,"width":8,"height":6}"#,
        )
        .unwrap();
        assert!(read_summary(dir.path()).is_err());
    }

    #[test]
    fn the_spp_sum_must_be_the_samples_accepted() {
        let s = Summary {
            accounting: Accounting {
                samples_accepted: 12,
                samples_rejected: 5,
                ..Accounting::default()
            },
            ..Summary::default()
        };
        assert_eq!(check_spp_sum(12, &s), Ok(()));
        // Rejected samples are in no pixel: counting them is as wrong as losing accepted ones.
        for wrong in [11, 17] {
            let e = check_spp_sum(wrong, &s).unwrap_err();
            assert_eq!(
                e,
                format!("the frames' spp sum to {wrong}, the summary's samples_accepted is 12")
            );
        }
    }

    #[test]
    fn render_stats_round_trip_and_give_the_frame_cost() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("stats.json");
        let frame = |frame, rays| FrameStats {
            frame,
            seconds: 1.0,
            samples: 10,
            rays,
            shadow_rays: 0,
        };
        let s = RenderStats {
            seconds: 2.0,
            samples: 20,
            rays: 300,
            shadow_rays: 100,
            frames: vec![frame(3, 100), frame(4, 300)],
            ..RenderStats::default()
        };
        s.write(&p).unwrap();
        assert_eq!(RenderStats::read(&p).unwrap(), s);
        assert_eq!(s.frame_cost(), vec![0.5, 1.5]);
        assert_eq!(s.rays_per_second(), 200.0);
        std::fs::write(&p, b"{}").unwrap();
        let e = RenderStats::read(&p).unwrap_err().to_string();
        assert!(e.contains("not a render's stats"), "{e}");
    }

    #[test]
    fn rmse_of_a_known_difference() {
        let a = vec![[0.0, 0.0, 0.0]; 4];
        let mut b = a.clone();
        b[0] = [3.0, 0.0, 0.0];
        // One of 12 channel values differs by 3: sqrt(9 / 12).
        assert!((rmse(&a, &b) - (9.0f64 / 12.0).sqrt()).abs() < 1e-12);
        assert_eq!(rmse(&[], &[]), 0.0);
    }
}
