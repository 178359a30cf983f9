//! The reference animation: rendered once per scene and settings by the worker binary (the same
//! renderer as the runs, so the comparison measures scheduling, not renderer bias), as two halves
//! under their own seeds that measure its noise, timed, and cached. Also the runs' sample tapes
//! ([`tape`]), rendered once per seed and sampler and cached beside the references.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use super::ExperimentError;
use gridlight_master::control::spec::{RunSpec, ScenePackage};
use gridlight_proto::settings::{Sampler, SceneSettings, camera_path_text};

pub use gridlight_frames::{FrameStats, RenderStats};

/// A loaded reference: linear RGB per frame (row-major) and how it was made.
///
/// It is rendered as two halves under independent seeds and averaged, so that its own noise can be
/// measured: the halves differ only by noise, and for each pixel (A − B)² · n_A·n_B / n² estimates the
/// variance of the average (exactly for equal halves, whatever the sampler's convergence rate, as the
/// halves are independent). `noise` is that estimate's mean over each frame's pixels and channels:
/// what the reference's own error adds to a run's MSE against it.
#[derive(Clone, Debug)]
pub struct Reference {
    pub dir: PathBuf,
    pub spp: u32,
    /// The halves' seeds.
    pub seeds: [u32; 2],
    /// Both halves' renders together (seconds, samples and rays summed).
    pub stats: RenderStats,
    pub frames: Vec<Vec<[f32; 3]>>,
    /// Per frame, the estimated variance of the reference's pixels (mean over pixels and channels).
    pub noise: Vec<f64>,
    /// True when both halves came from the cache.
    pub cached: bool,
}

/// The reference halves' seeds: fixed, so one reference serves every run seed; a run seed equal to
/// one of them is refused ([`check_run_seeds`]), or the run's first samples would be the
/// reference's too and its error would look smaller than it is.
pub const REFERENCE_SEEDS: [u32; 2] = [0x5EED_0001, 0x5EED_0002];

/// Refuses run seeds that are the reference's own.
pub fn check_run_seeds(seeds: &[u32]) -> Result<(), ExperimentError> {
    match seeds.iter().find(|s| REFERENCE_SEEDS.contains(s)) {
        Some(s) => Err(ExperimentError::Invalid(format!(
            "seed {s} is one of the reference's seeds ({:#x}, {:#x}): runs must be independent of it",
            REFERENCE_SEEDS[0], REFERENCE_SEEDS[1]
        ))),
        None => Ok(()),
    }
}

/// Cache key: everything that changes the picture, the renderer's build (`build-id`) included.
fn key(spec: &RunSpec, pkg: &ScenePackage, spp: u32, seed: u32, renderer: &str) -> String {
    let s = &spec.settings;
    let mut k = serde_json::json!({
        "renderer": renderer,
        "bundle": pkg.sha256, "entry": pkg.entry, "frames": [s.frames.start, s.frames.end],
        "width": s.width, "height": s.height, "max_depth": s.max_depth,
        "materials": s.materials.label(), "env": s.env,
        "camera_path": camera_path_text(&s.camera_path),
        "up": s.up.map(|c| c.to_string()).join(","), "yfov": s.yfov, "fps": s.fps, "spp": spp,
        "seed": seed,
    });
    // Only where one is chosen: the keys of references cached before the setting stay as they were.
    if !s.animation.is_empty() {
        k["animation"] = s.animation.clone().into();
    }
    gridlight_proto::bundle::sha256_hex(k.to_string().as_bytes())[..24].to_string()
}

/// The settings the reference of `spec` is rendered with (their `flags()` start the worker): the run's
/// settings with the reference's own seed and the Owen-Sobol sampler (a reference is converged,
/// whichever sampler the runs use).
pub fn reference_settings(spec: &RunSpec, seed: u32) -> SceneSettings {
    SceneSettings {
        seed,
        sampler: Sampler::OwenSobol,
        ..spec.settings.clone()
    }
}

/// The worker's `build-id`: its version and shader hash.
pub fn renderer_build(worker: &Path) -> Result<String, ExperimentError> {
    let o = Command::new(worker)
        .arg("build-id")
        .output()
        .map_err(|e| ExperimentError::Worker(format!("{}: {e}", worker.display())))?;
    let id = String::from_utf8_lossy(&o.stdout).trim().to_owned();
    if !o.status.success() || id.is_empty() {
        return Err(ExperimentError::Worker(format!(
            "{} build-id failed ({}): {}",
            worker.display(),
            o.status,
            String::from_utf8_lossy(&o.stderr).trim()
        )));
    }
    Ok(id)
}

/// One half as rendered (or found in the cache).
struct Half {
    dir: PathBuf,
    stats: RenderStats,
    frames: Vec<Vec<[f32; 3]>>,
    cached: bool,
}

/// Renders (or finds in `cache`) the reference of `spec` at `spp` (at least 2): two halves of
/// ⌈spp/2⌉ and ⌊spp/2⌋ samples under [`REFERENCE_SEEDS`], averaged.
pub fn ensure(
    worker: &Path,
    spec: &RunSpec,
    pkg: &ScenePackage,
    spp: u32,
    cache: &Path,
) -> Result<Reference, ExperimentError> {
    if spp < 2 {
        return Err(ExperimentError::Invalid(
            "--reference-spp must be at least 2 (the reference is two independent halves)".into(),
        ));
    }
    let renderer = renderer_build(worker)?;
    let n = [spp.div_ceil(2), spp / 2];
    let a = half(
        worker,
        spec,
        pkg,
        n[0],
        REFERENCE_SEEDS[0],
        &renderer,
        cache,
    )?;
    let b = half(
        worker,
        spec,
        pkg,
        n[1],
        REFERENCE_SEEDS[1],
        &renderer,
        cache,
    )?;
    let (frames, noise) = average(&a.frames, &b.frames, n);
    Ok(Reference {
        dir: a.dir,
        spp,
        seeds: REFERENCE_SEEDS,
        stats: merged(&a.stats, &b.stats),
        frames,
        noise,
        cached: a.cached && b.cached,
    })
}

/// The halves' weighted average (`n`: their spp) and, per frame, the estimated variance of its
/// pixels: (A − B)² · w_A·w_B per pixel and channel (w = n / Σn), averaged over the frame.
pub fn average(
    a: &[Vec<[f32; 3]>],
    b: &[Vec<[f32; 3]>],
    n: [u32; 2],
) -> (Vec<Vec<[f32; 3]>>, Vec<f64>) {
    let total = (n[0] + n[1]).max(1) as f64;
    let (wa, wb) = (n[0] as f64 / total, n[1] as f64 / total);
    let mut frames = Vec::with_capacity(a.len());
    let mut noise = Vec::with_capacity(a.len());
    for (fa, fb) in a.iter().zip(b) {
        let mut var = 0.0;
        let mut avg = Vec::with_capacity(fa.len());
        for (pa, pb) in fa.iter().zip(fb) {
            let mut px = [0f32; 3];
            for c in 0..3 {
                let (x, y) = (pa[c] as f64, pb[c] as f64);
                px[c] = (wa * x + wb * y) as f32;
                var += (x - y).powi(2) * wa * wb;
            }
            avg.push(px);
        }
        noise.push(var / (3 * fa.len().max(1)) as f64);
        frames.push(avg);
    }
    (frames, noise)
}

/// Two renders of the same frames as one: times, samples and rays summed, frame by frame.
fn merged(a: &RenderStats, b: &RenderStats) -> RenderStats {
    RenderStats {
        seconds: a.seconds + b.seconds,
        samples: a.samples + b.samples,
        rays: a.rays + b.rays,
        shadow_rays: a.shadow_rays + b.shadow_rays,
        nonfinite: a.nonfinite + b.nonfinite,
        adapter: a.adapter.clone(),
        frames: a
            .frames
            .iter()
            .zip(&b.frames)
            .map(|(x, y)| FrameStats {
                frame: x.frame,
                seconds: x.seconds + y.seconds,
                samples: x.samples + y.samples,
                rays: x.rays + y.rays,
                shadow_rays: x.shadow_rays + y.shadow_rays,
            })
            .collect(),
    }
}

#[allow(clippy::too_many_arguments)]
fn half(
    worker: &Path,
    spec: &RunSpec,
    pkg: &ScenePackage,
    spp: u32,
    seed: u32,
    renderer: &str,
    cache: &Path,
) -> Result<Half, ExperimentError> {
    let dir = cache.join(key(spec, pkg, spp, seed, renderer));
    let stats_path = dir.join("stats.json");
    let cached = stats_path.exists();
    if !cached {
        std::fs::create_dir_all(cache).map_err(|e| ExperimentError::io(cache, e))?;
        // Rendered into a scratch folder and renamed: an interrupted render never passes for a cached one.
        let tmp = cache.join(format!(
            ".partial-{}-{}",
            key(spec, pkg, spp, seed, renderer),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&tmp);
        eprintln!(
            "rendering half of the reference: {} frames of {}x{} at {spp} spp, seed {seed:#x} (cached in {})",
            spec.settings.frames.len(),
            spec.settings.width,
            spec.settings.height,
            dir.display()
        );
        let status = Command::new(worker)
            .arg("render")
            .args(reference_settings(spec, seed).flags())
            .args(["--spp", &spp.to_string()])
            .arg("--out")
            .arg(&tmp)
            .arg("--stats")
            .arg(tmp.join("stats.json"))
            .status()
            .map_err(|e| ExperimentError::Worker(format!("{}: {e}", worker.display())))?;
        if !status.success() {
            return Err(ExperimentError::Worker(format!(
                "the reference render failed ({status})"
            )));
        }
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::rename(&tmp, &dir).map_err(|e| ExperimentError::io(&dir, e))?;
    }
    let stats =
        RenderStats::read(&stats_path).map_err(|e| ExperimentError::Invalid(e.to_string()))?;
    let frames = spec
        .settings
        .frames
        .clone()
        .map(|f| {
            let p = gridlight_frames::frame_path(&dir, f, "exr");
            let img = read_rgb(&p)?;
            if img.0 != spec.settings.width || img.1 != spec.settings.height {
                return Err(ExperimentError::Invalid(format!(
                    "{}: {}x{}, the run is {}x{}",
                    p.display(),
                    img.0,
                    img.1,
                    spec.settings.width,
                    spec.settings.height
                )));
            }
            Ok(img.2)
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Half {
        dir,
        stats,
        frames,
        cached,
    })
}

/// The sample tape of `settings` (the runs' own: their seed and sampler) at `depth` samples per
/// pixel: from `cache` when there, else rendered by the worker (`gridlight-worker tape`) and kept
/// there, under a name that hashes the renderer's build, the settings, the depth and the scene's
/// bundle. Checked against the settings and volume it must hold.
pub fn tape(
    worker: &Path,
    settings: &SceneSettings,
    pkg: &ScenePackage,
    depth: u32,
    cache: &Path,
) -> Result<gridlight_frames::tape::Tape, ExperimentError> {
    use gridlight_frames::tape::Tape;
    let flags = settings.flags();
    let want = flags.join(" ");
    let renderer = renderer_build(worker)?;
    let name = gridlight_proto::bundle::sha256_hex(
        // The scene's bytes too: the flags name its file, which may change under the same name.
        serde_json::json!({
            "renderer": renderer, "settings": want, "depth": depth, "bundle": pkg.sha256,
        })
        .to_string()
        .as_bytes(),
    )[..24]
        .to_string();
    let dir = cache.join("tapes");
    std::fs::create_dir_all(&dir).map_err(|e| ExperimentError::io(&dir, e))?;
    let path = dir.join(format!("{name}.tape"));
    if !path.exists() {
        let t = Instant::now();
        eprintln!(
            "rendering the sample tape: {} frames of {}x{}, {depth} samples per pixel, seed {}, {} ({})",
            settings.frames.len(),
            settings.width,
            settings.height,
            settings.seed,
            settings.sampler.label(),
            path.display()
        );
        let status = Command::new(worker)
            .arg("tape")
            .args(&flags)
            .args(["--depth", &depth.to_string()])
            .arg("--out")
            .arg(&path)
            .stdout(std::process::Stdio::null())
            .status()
            .map_err(|e| ExperimentError::Worker(format!("{}: {e}", worker.display())))?;
        if !status.success() {
            return Err(ExperimentError::Worker(format!(
                "the sample tape render failed ({status})"
            )));
        }
        eprintln!("sample tape rendered in {:.1} s", t.elapsed().as_secs_f64());
    }
    let tape = Tape::open(&path).map_err(|e| ExperimentError::Invalid(e.to_string()))?;
    let h = tape.header();
    let volume = (h.width, h.height, h.frames, h.depth);
    let expected = (
        settings.width,
        settings.height,
        [settings.frames.start, settings.frames.end],
        depth,
    );
    if h.key != want || volume != expected {
        return Err(ExperimentError::Invalid(format!(
            "{}: a tape of {volume:?} for `{}`, not of {expected:?} for `{want}`",
            path.display(),
            h.key
        )));
    }
    Ok(tape)
}

/// Width, height and the R, G, B channels of an EXR.
pub fn read_rgb(path: &Path) -> Result<(u32, u32, Vec<[f32; 3]>), ExperimentError> {
    let e =
        gridlight_frames::read_exr(path).map_err(|e| ExperimentError::Invalid(e.to_string()))?;
    let rgb = e.rgb().ok_or_else(|| {
        ExperimentError::Invalid(format!("{}: no R, G and B channels", path.display()))
    })?;
    Ok((e.width, e.height, rgb))
}

#[cfg(test)]
mod tests {
    use super::*;
    use gridlight_master::control::spec::RunArgs;

    /// A renderer change (another build id) is another reference; the same build finds the cached one.
    /// Two halves of the same truth with independent noise: the estimate is the variance of their
    /// average, σ²/n for a per-sample variance σ² (here within 5 % over 30 000 pixel-channels).
    #[test]
    fn the_halves_measure_the_references_own_noise() {
        let mut state = 0x1234_5678_9abc_def0u64;
        let mut uniform = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        // Mean of n samples of U(0, 1) − ½ around a truth of 0.3: variance 1/(12 n).
        let mut half = |n: u32| -> Vec<Vec<[f32; 3]>> {
            vec![
                (0..10_000)
                    .map(|_| {
                        let mut p = [0f32; 3];
                        for c in &mut p {
                            let m = (0..n).map(|_| uniform() - 0.5).sum::<f64>() / n as f64;
                            *c = (0.3 + m) as f32;
                        }
                        p
                    })
                    .collect(),
            ]
        };
        let (a, b) = (half(8), half(8));
        let (avg, noise) = average(&a, &b, [8, 8]);
        let want = 1.0 / (12.0 * 16.0);
        assert!(
            (noise[0] / want - 1.0).abs() < 0.05,
            "{} vs {want}",
            noise[0]
        );
        // The average's actual error against the truth has that variance too.
        let actual = avg[0]
            .iter()
            .flat_map(|p| p.iter().map(|&c| (c as f64 - 0.3).powi(2)))
            .sum::<f64>()
            / 30_000.0;
        assert!((actual / want - 1.0).abs() < 0.05, "{actual} vs {want}");
        // Unequal halves (9 and 8 samples) weigh by their spp.
        let (avg, _) = average(&[vec![[1.0; 3]]], &[vec![[0.0; 3]]], [9, 8]);
        assert!((avg[0][0][0] - 9.0 / 17.0).abs() < 1e-6);
    }

    #[test]
    fn the_cache_key_follows_the_renderer_build() {
        let spec = RunArgs::default().resolve().unwrap();
        let pkg = spec.package().unwrap();
        let a = key(&spec, &pkg, 64, 1, "0.1.0+shaders.0123456789abcdef");
        let b = key(&spec, &pkg, 64, 1, "0.1.0+shaders.fedcba9876543210");
        assert_ne!(a, b);
        assert_eq!(a, key(&spec, &pkg, 64, 1, "0.1.0+shaders.0123456789abcdef"));
    }
}
