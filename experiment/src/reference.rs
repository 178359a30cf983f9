//! The reference animation: rendered once per scene and settings by the worker binary (the same
//! renderer as the runs, so the comparison measures scheduling, not renderer bias), timed, and cached.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::ExperimentError;
use gridlight_master::control::spec::{RunSpec, ScenePackage};
use gridlight_proto::settings::{Sampler, SceneSettings, camera_path_text};

pub use gridlight_frames::{FrameStats, RenderStats};

/// A loaded reference: linear RGB per frame (row-major) and how it was made.
#[derive(Clone, Debug)]
pub struct Reference {
    pub dir: PathBuf,
    pub spp: u32,
    pub seed: u32,
    pub stats: RenderStats,
    pub frames: Vec<Vec<[f32; 3]>>,
    /// True when it came from the cache.
    pub cached: bool,
}

/// The reference's seed: independent of the run's, or the run's first samples would be the
/// reference's too and its error would look smaller than it is.
pub fn reference_seed(run_seed: u32) -> u32 {
    run_seed ^ 0x5EED_0001
}

/// Cache key: everything that changes the picture, the renderer's build (`build-id`) included.
fn key(spec: &RunSpec, pkg: &ScenePackage, spp: u32, seed: u32, renderer: &str) -> String {
    let s = &spec.settings;
    let k = serde_json::json!({
        "renderer": renderer,
        "bundle": pkg.sha256, "entry": pkg.entry, "frames": [s.frames.start, s.frames.end],
        "width": s.width, "height": s.height, "max_depth": s.max_depth,
        "materials": s.materials.label(), "env": s.env,
        "camera_path": camera_path_text(&s.camera_path),
        "up": s.up.map(|c| c.to_string()).join(","), "yfov": s.yfov, "fps": s.fps, "spp": spp,
        "seed": seed,
    });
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

/// Renders (or finds in `cache`) the reference of `spec` at `spp`.
pub fn ensure(
    worker: &Path,
    spec: &RunSpec,
    pkg: &ScenePackage,
    spp: u32,
    cache: &Path,
) -> Result<Reference, ExperimentError> {
    let seed = reference_seed(spec.settings.seed);
    let renderer = renderer_build(worker)?;
    let dir = cache.join(key(spec, pkg, spp, seed, &renderer));
    let stats_path = dir.join("stats.json");
    let cached = stats_path.exists();
    if !cached {
        std::fs::create_dir_all(cache).map_err(|e| ExperimentError::io(cache, e))?;
        // Rendered into a scratch folder and renamed: an interrupted render never passes for a cached one.
        let tmp = cache.join(format!(
            ".partial-{}-{}",
            key(spec, pkg, spp, seed, &renderer),
            std::process::id()
        ));
        let _ = std::fs::remove_dir_all(&tmp);
        eprintln!(
            "rendering the reference: {} frames of {}x{} at {spp} spp (cached in {})",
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
    Ok(Reference {
        dir,
        spp,
        seed,
        stats,
        frames,
        cached,
    })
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
