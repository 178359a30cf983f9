//! A run's scene settings, defined once: what a pixel sample depends on besides (frame, pixel, sample
//! index). [`SceneSettings`] holds them with their defaults and checks; [`SceneFlags`] is how they are
//! given (the master's `serve`/`run` flags and job-file keys, the worker's `render` flags, with the
//! same names); [`SceneSettings::to_wire`]/[`SceneSettings::from_wire`] carry them to workers in typed
//! fields; [`SceneSettings::flags`] writes the flags that give them again (how the experiments start
//! `gridlight-worker render`); the master's store header keeps them through the same type.
//!
//! Every conversion destructures the struct without `..`, so a setting added here does not compile
//! until each of them — flags, file, wire, store header — carries it.

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::v1;

/// Scenes the workers build in code.
pub const BUILTIN_SCENES: &[&str] = &["builtin:cornell"];
/// The built-in Cornell box camera's vertical field of view, and `--yfov`'s default.
pub const DEFAULT_YFOV_DEG: f32 = 39.3077;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct SettingsError(pub String);

fn invalid(m: impl Into<String>) -> SettingsError {
    SettingsError(m.into())
}

/// Which BSDF the kernels evaluate.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Materials {
    /// glTF metallic-roughness: Lambert diffuse plus a GGX specular lobe (F0 = 0.04 for dielectrics).
    #[default]
    Pbr,
    /// Everything two-sided Lambertian with the base colour as albedo (the reference renders' model).
    Lambert,
}

impl Materials {
    pub fn label(self) -> &'static str {
        match self {
            Materials::Pbr => "pbr",
            Materials::Lambert => "lambert",
        }
    }

    pub fn parse(s: &str) -> Result<Materials, SettingsError> {
        match s {
            "pbr" => Ok(Materials::Pbr),
            "lambert" => Ok(Materials::Lambert),
            _ => Err(invalid(format!("unknown materials '{s}' (pbr or lambert)"))),
        }
    }
}

/// How a pixel's samples are drawn. Either way a sample is a pure function of (seed, frame, pixel,
/// sample index, dimension).
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, Hash, Default, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Sampler {
    /// Owen-scrambled Sobol per pixel (low discrepancy: error falls faster than 1/√n while each
    /// pixel's samples are a prefix of its sequence).
    #[default]
    OwenSobol,
    /// Every sample from a hash of (seed, frame, x, y, sample index, dimension): the independent
    /// samples of the paper's renderer, whose error falls as 1/√n whichever indices a pixel holds.
    Independent,
}

impl Sampler {
    /// The name `--sampler` takes and the store header keeps.
    pub fn label(self) -> &'static str {
        match self {
            Sampler::OwenSobol => "owen-sobol",
            Sampler::Independent => "independent",
        }
    }

    pub fn parse(s: &str) -> Result<Sampler, SettingsError> {
        match s {
            "owen-sobol" => Ok(Sampler::OwenSobol),
            "independent" => Ok(Sampler::Independent),
            _ => Err(invalid(format!(
                "unknown sampler '{s}' (owen-sobol or independent)"
            ))),
        }
    }
}

/// One point of a camera path: the camera at `eye` looks at `target`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraKey {
    pub eye: [f32; 3],
    pub target: [f32; 3],
}

/// `N` comma-separated finite numbers.
pub fn parse_floats<const N: usize>(s: &str) -> Result<[f32; N], SettingsError> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if parts.len() != N {
        return Err(invalid(format!(
            "'{s}' needs {N} comma-separated numbers, found {}",
            parts.len()
        )));
    }
    let mut out = [0.0; N];
    for (o, p) in out.iter_mut().zip(parts) {
        *o = p
            .parse::<f32>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| invalid(format!("'{p}' in '{s}' is not a finite number")))?;
    }
    Ok(out)
}

/// `A..B` (half-open) or `N` (`0..N`), never empty.
pub fn parse_frames(s: &str) -> Result<Range<u32>, SettingsError> {
    let bad = || invalid(format!("frames '{s}' is not N or A..B"));
    let r = match s.split_once("..") {
        Some((a, b)) => {
            a.trim().parse().map_err(|_| bad())?..b.trim().parse().map_err(|_| bad())?
        }
        None => 0..s.trim().parse().map_err(|_| bad())?,
    };
    if r.is_empty() {
        return Err(invalid(format!("frame range '{s}' is empty")));
    }
    Ok(r)
}

/// A non-negative radiance `R,G,B`.
pub fn parse_rgb(s: &str) -> Result<[f32; 3], SettingsError> {
    let v = parse_floats::<3>(s)?;
    if v.iter().any(|c| *c < 0.0) {
        return Err(invalid(format!("'{s}': radiance must be non-negative")));
    }
    Ok(v)
}

/// `"ox,oy,oz,tx,ty,tz;ox,…"`: at least one point, at most 8 KiB of text.
pub fn parse_camera_path(s: &str) -> Result<Vec<CameraKey>, SettingsError> {
    if s.len() > 8192 {
        return Err(invalid("camera path longer than 8 KiB"));
    }
    let keys = s
        .split(';')
        .filter(|k| !k.trim().is_empty())
        .map(|k| {
            let v = parse_floats::<6>(k).map_err(|e| invalid(format!("camera path point: {e}")))?;
            Ok(CameraKey {
                eye: [v[0], v[1], v[2]],
                target: [v[3], v[4], v[5]],
            })
        })
        .collect::<Result<Vec<_>, SettingsError>>()?;
    if keys.is_empty() {
        return Err(invalid(format!("camera path '{s}' has no points")));
    }
    Ok(keys)
}

fn join(v: &[f32]) -> String {
    v.iter().map(f32::to_string).collect::<Vec<_>>().join(",")
}

/// The text `--camera-path` takes for these keys (`f32` printed shortest-exact, so it parses back to
/// the same values).
pub fn camera_path_text(keys: &[CameraKey]) -> String {
    keys.iter()
        .map(|k| format!("{},{}", join(&k.eye), join(&k.target)))
        .collect::<Vec<_>>()
        .join(";")
}

/// What a pixel sample depends on besides (frame, pixel, sample index): the scene and how it is
/// rendered. [`Default`] is every setting's default.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneSettings {
    /// `builtin:cornell` or a .gltf/.glb path (on the wire: the bundle entry to load).
    pub scene: String,
    /// Absolute frame numbers, half-open; frame f is evaluated at t = f / fps.
    pub frames: Range<u32>,
    pub fps: f32,
    pub width: u32,
    pub height: u32,
    /// Maximum path segments (1 = emitters only, 2 = direct light).
    pub max_depth: u32,
    pub materials: Materials,
    /// Uniform environment radiance seen by every escaping ray.
    pub env: [f32; 3],
    /// Empty: the scene's own camera.
    pub camera_path: Vec<CameraKey>,
    /// Up vector and vertical field of view (degrees) of a camera path or look-at.
    pub up: [f32; 3],
    pub yfov: f32,
    /// Seed of the per-pixel sample sequences.
    pub seed: u32,
    pub sampler: Sampler,
    /// The glTF animation played, by name or index; empty: the file's first.
    pub animation: String,
}

impl Default for SceneSettings {
    fn default() -> Self {
        SceneSettings {
            scene: "builtin:cornell".into(),
            frames: 0..48,
            fps: 24.0,
            width: 320,
            height: 240,
            max_depth: 8,
            materials: Materials::Pbr,
            env: [0.0; 3],
            camera_path: Vec::new(),
            up: [0.0, 1.0, 0.0],
            yfov: DEFAULT_YFOV_DEG,
            seed: 0,
            sampler: Sampler::OwenSobol,
            animation: String::new(),
        }
    }
}

impl SceneSettings {
    /// Everything a renderer could not render, refused with the flag to fix.
    pub fn check(&self) -> Result<(), SettingsError> {
        let SceneSettings {
            scene,
            frames,
            fps,
            width,
            height,
            max_depth,
            materials: _,
            env,
            camera_path,
            up,
            yfov,
            seed: _,
            sampler: _,
            animation,
        } = self;
        if *width == 0 || *height == 0 || *width > 16384 || *height > 16384 {
            return Err(invalid(format!(
                "image size {width}x{height} must be between 1x1 and 16384x16384"
            )));
        }
        if frames.is_empty() {
            return Err(invalid(format!("frame range {frames:?} is empty")));
        }
        if !(*fps > 0.0 && fps.is_finite()) {
            return Err(invalid("--fps must be positive"));
        }
        if *max_depth == 0 || *max_depth > 64 {
            return Err(invalid("--max-depth must be between 1 and 64"));
        }
        if env.iter().any(|c| !(c.is_finite() && *c >= 0.0)) {
            return Err(invalid(format!(
                "--env {env:?}: radiance must be non-negative"
            )));
        }
        let finite = |v: &[f32; 3]| v.iter().all(|c| c.is_finite());
        if !camera_path
            .iter()
            .all(|k| finite(&k.eye) && finite(&k.target))
            || camera_path_text(camera_path).len() > 8192
        {
            return Err(invalid(
                "--camera-path needs finite points, at most 8 KiB of them",
            ));
        }
        if !finite(up) || up.iter().all(|c| *c == 0.0) {
            return Err(invalid(format!("--up {up:?} must be a non-zero vector")));
        }
        if !(*yfov > 0.0 && *yfov < 180.0) {
            return Err(invalid("--yfov must be between 0 and 180 degrees"));
        }
        if animation.len() > 256 || animation.chars().any(char::is_control) {
            return Err(invalid(
                "--animation must be a name or index of at most 256 printable characters",
            ));
        }
        if scene.starts_with("builtin:") && !BUILTIN_SCENES.contains(&scene.as_str()) {
            return Err(invalid(format!(
                "unknown built-in scene '{scene}' (known: {})",
                BUILTIN_SCENES.join(", ")
            )));
        }
        Ok(())
    }

    /// The flags (`serve`, `run` and the worker's `render` take the same) that give these settings.
    pub fn flags(&self) -> Vec<String> {
        let SceneSettings {
            scene,
            frames,
            fps,
            width,
            height,
            max_depth,
            materials,
            env,
            camera_path,
            up,
            yfov,
            seed,
            sampler,
            animation,
        } = self;
        // `--flag=value`, so that values starting with '-' are never read as flags.
        let mut a = vec![
            format!("--scene={scene}"),
            format!("--frames={}..{}", frames.start, frames.end),
            format!("--fps={fps}"),
            format!("--width={width}"),
            format!("--height={height}"),
            format!("--max-depth={max_depth}"),
            format!("--materials={}", materials.label()),
            format!("--env={}", join(env)),
            format!("--up={}", join(up)),
            format!("--yfov={yfov}"),
            format!("--seed={seed}"),
            format!("--sampler={}", sampler.label()),
        ];
        if !camera_path.is_empty() {
            a.push(format!("--camera-path={}", camera_path_text(camera_path)));
        }
        if !animation.is_empty() {
            a.push(format!("--animation={animation}"));
        }
        a
    }

    /// Differences from `other`, as `--flag VALUE (the run has OTHER)`.
    pub fn differences(&self, other: &SceneSettings) -> Vec<String> {
        let (mine, theirs) = (self.flags(), other.flags());
        let value = |f: &str| f.split_once('=').map(|(k, v)| (k.to_owned(), v.to_owned()));
        let mut out = Vec::new();
        let theirs: Vec<_> = theirs.iter().filter_map(|f| value(f)).collect();
        let mine: Vec<_> = mine.iter().filter_map(|f| value(f)).collect();
        for (k, v) in &mine {
            let t = theirs
                .iter()
                .find(|(tk, _)| tk == k)
                .map(|(_, tv)| tv.as_str());
            if t != Some(v.as_str()) {
                out.push(format!("{k} {v} (the run has {})", t.unwrap_or("none")));
            }
        }
        for (k, v) in &theirs {
            if !mine.iter().any(|(mk, _)| mk == k) {
                out.push(format!("{k} none (the run has {v})"));
            }
        }
        out
    }

    /// What workers are told to render: these settings, the scene as a content-addressed bundle and
    /// the entry to load from it (`builtin:…` for built-in scenes).
    pub fn to_wire(&self, bundle_sha256: &str, bundle_size: u64, entry: &str) -> v1::SceneInfo {
        let SceneSettings {
            scene: _,
            frames,
            fps,
            width,
            height,
            max_depth,
            materials,
            env,
            camera_path,
            up,
            yfov,
            seed,
            sampler,
            animation,
        } = self;
        let vec3 = |v: &[f32; 3]| v1::Vec3 {
            x: v[0],
            y: v[1],
            z: v[2],
        };
        v1::SceneInfo {
            bundle_sha256: bundle_sha256.into(),
            bundle_size,
            entry: entry.into(),
            first_frame: frames.start,
            frame_count: frames.len() as u32,
            fps: *fps,
            width: *width,
            height: *height,
            max_depth: *max_depth,
            env: Some(vec3(env)),
            yfov: *yfov,
            seed: *seed,
            material_model: match materials {
                Materials::Pbr => v1::MaterialModel::Pbr,
                Materials::Lambert => v1::MaterialModel::Lambert,
            } as i32,
            sample_sequence: match sampler {
                Sampler::OwenSobol => v1::SampleSequence::OwenSobol,
                Sampler::Independent => v1::SampleSequence::Independent,
            } as i32,
            camera_keys: camera_path
                .iter()
                .map(|k| v1::CameraKey {
                    eye: Some(vec3(&k.eye)),
                    target: Some(vec3(&k.target)),
                })
                .collect(),
            up_vector: Some(vec3(up)),
            animation: animation.clone(),
        }
    }

    /// The settings a master sent, checked; `scene` is the bundle entry to load.
    pub fn from_wire(info: &v1::SceneInfo) -> Result<SceneSettings, SettingsError> {
        let v1::SceneInfo {
            bundle_sha256: _,
            bundle_size: _,
            entry,
            first_frame,
            frame_count,
            fps,
            width,
            height,
            max_depth,
            env,
            yfov,
            seed,
            material_model,
            sample_sequence,
            camera_keys,
            up_vector,
            animation,
        } = info;
        let vec3 = |v: &Option<v1::Vec3>, what: &str| {
            v.as_ref()
                .map(|v| [v.x, v.y, v.z])
                .ok_or_else(|| invalid(format!("the master sent no {what}")))
        };
        let frames = *first_frame
            ..first_frame
                .checked_add(*frame_count)
                .ok_or_else(|| invalid("the master sent frames past 2^32"))?;
        let s = SceneSettings {
            scene: entry.clone(),
            frames,
            fps: *fps,
            width: *width,
            height: *height,
            max_depth: *max_depth,
            materials: match v1::MaterialModel::try_from(*material_model) {
                Ok(v1::MaterialModel::Pbr) => Materials::Pbr,
                Ok(v1::MaterialModel::Lambert) => Materials::Lambert,
                Err(_) => {
                    return Err(invalid(format!(
                        "the master sent material model {material_model}, unknown to this worker"
                    )));
                }
            },
            env: vec3(env, "environment")?,
            camera_path: camera_keys
                .iter()
                .map(|k| {
                    Ok(CameraKey {
                        eye: vec3(&k.eye, "camera eye")?,
                        target: vec3(&k.target, "camera target")?,
                    })
                })
                .collect::<Result<_, SettingsError>>()?,
            up: vec3(up_vector, "up vector")?,
            yfov: *yfov,
            seed: *seed,
            animation: animation.clone(),
            sampler: match v1::SampleSequence::try_from(*sample_sequence) {
                Ok(v1::SampleSequence::OwenSobol) => Sampler::OwenSobol,
                Ok(v1::SampleSequence::Independent) => Sampler::Independent,
                Err(_) => {
                    return Err(invalid(format!(
                        "the master sent sample sequence {sample_sequence}, unknown to this worker"
                    )));
                }
            },
        };
        // An entry is a built-in name (checked here) or a bundle path (checked where it is opened).
        s.check()?;
        Ok(s)
    }
}

/// The settings as flags (the master's `serve`/`run`, the worker's `render`) and job-file keys: every
/// field optional, [`SceneFlags::resolve`] fills the rest from a base (the defaults for a new run, the
/// stored run on resume).
#[derive(Clone, Debug, Default, PartialEq, clap::Args, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub struct SceneFlags {
    /// A .gltf/.glb file or builtin:cornell [default: builtin:cornell].
    #[arg(long)]
    pub scene: Option<String>,
    /// A..B (half-open) or N (0..N) [default: 0..48].
    #[arg(long)]
    pub frames: Option<String>,
    /// [default: 320]
    #[arg(long)]
    pub width: Option<u32>,
    /// [default: 240]
    #[arg(long)]
    pub height: Option<u32>,
    /// Maximum path segments (1 = emitters only, 2 = direct light) [default: 8].
    #[arg(long)]
    pub max_depth: Option<u32>,
    /// pbr or lambert [default: pbr].
    #[arg(long)]
    pub materials: Option<String>,
    /// Uniform environment radiance R,G,B [default: 0,0,0].
    #[arg(long)]
    pub env: Option<String>,
    /// Camera path "ox,oy,oz,tx,ty,tz;ox,…" over the frames (write --camera-path=-1,… for a negative
    /// first value) [default: the scene's own camera].
    #[arg(long, allow_hyphen_values = true)]
    pub camera_path: Option<String>,
    /// Up vector for the camera path [default: 0,1,0].
    #[arg(long, allow_hyphen_values = true)]
    pub up: Option<String>,
    /// Vertical field of view (degrees) for the camera path [default: 39.3077, the built-in
    /// camera's].
    #[arg(long)]
    pub yfov: Option<f32>,
    /// Frames per second of the animation [default: 24].
    #[arg(long)]
    pub fps: Option<f32>,
    /// Seed of the sample sequences (and of a run's fault model) [default: 0].
    #[arg(long)]
    pub seed: Option<u32>,
    /// owen-sobol (low discrepancy) or independent (a hash per sample: the paper's independent
    /// samples) [default: owen-sobol].
    #[arg(long)]
    pub sampler: Option<String>,
    /// The glTF animation to play (skins, morph targets, node transforms): its name or index
    /// [default: the file's first].
    #[arg(long)]
    pub animation: Option<String>,
}

impl SceneFlags {
    /// Flags win over the job file.
    pub fn over(self, file: SceneFlags) -> SceneFlags {
        let SceneFlags {
            scene,
            frames,
            width,
            height,
            max_depth,
            materials,
            env,
            camera_path,
            up,
            yfov,
            fps,
            seed,
            sampler,
            animation,
        } = self;
        SceneFlags {
            scene: scene.or(file.scene),
            frames: frames.or(file.frames),
            width: width.or(file.width),
            height: height.or(file.height),
            max_depth: max_depth.or(file.max_depth),
            materials: materials.or(file.materials),
            env: env.or(file.env),
            camera_path: camera_path.or(file.camera_path),
            up: up.or(file.up),
            yfov: yfov.or(file.yfov),
            fps: fps.or(file.fps),
            seed: seed.or(file.seed),
            sampler: sampler.or(file.sampler),
            animation: animation.or(file.animation),
        }
    }

    /// `base` with what is given here on top, checked.
    pub fn resolve(&self, base: &SceneSettings) -> Result<SceneSettings, SettingsError> {
        let SceneFlags {
            scene,
            frames,
            width,
            height,
            max_depth,
            materials,
            env,
            camera_path,
            up,
            yfov,
            fps,
            seed,
            sampler,
            animation,
        } = self;
        let ctx = |flag: &'static str| move |e: SettingsError| invalid(format!("--{flag}: {e}"));
        let s = SceneSettings {
            scene: scene.clone().unwrap_or_else(|| base.scene.clone()),
            frames: match frames {
                Some(f) => parse_frames(f)?,
                None => base.frames.clone(),
            },
            fps: fps.unwrap_or(base.fps),
            width: width.unwrap_or(base.width),
            height: height.unwrap_or(base.height),
            max_depth: max_depth.unwrap_or(base.max_depth),
            materials: match materials {
                Some(m) => Materials::parse(m)?,
                None => base.materials,
            },
            env: match env {
                Some(e) => parse_rgb(e).map_err(ctx("env"))?,
                None => base.env,
            },
            camera_path: match camera_path {
                Some(p) if p.trim().is_empty() => Vec::new(),
                Some(p) => parse_camera_path(p).map_err(ctx("camera-path"))?,
                None => base.camera_path.clone(),
            },
            up: match up {
                Some(u) => parse_floats::<3>(u).map_err(ctx("up"))?,
                None => base.up,
            },
            yfov: yfov.unwrap_or(base.yfov),
            seed: seed.unwrap_or(base.seed),
            sampler: match sampler {
                Some(s) => Sampler::parse(s)?,
                None => base.sampler,
            },
            animation: animation
                .as_deref()
                .map_or_else(|| base.animation.clone(), |a| a.trim().to_owned()),
        };
        s.check()?;
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        flags: SceneFlags,
    }

    fn odd() -> SceneSettings {
        SceneSettings {
            scene: "scenes/a b.gltf".into(),
            frames: 7..19,
            fps: 29.97,
            width: 33,
            height: 17,
            max_depth: 3,
            materials: Materials::Lambert,
            env: [0.1, 0.25, 3.0],
            camera_path: vec![
                CameraKey {
                    eye: [-1.5, 2.0, 1e-3],
                    target: [0.0, -0.333_333_34, 7.0],
                },
                CameraKey {
                    eye: [4.0, 5.0, 6.0],
                    target: [-7.0, 8.0, -9.0],
                },
            ],
            up: [0.0, 0.0, 1.0],
            yfov: 61.5,
            seed: 4_000_000_000,
            sampler: Sampler::Independent,
            animation: "Walk cycle 2".into(),
        }
    }

    #[test]
    fn flags_give_the_same_settings_back() {
        for s in [SceneSettings::default(), odd()] {
            let argv = std::iter::once("x".to_string()).chain(s.flags());
            let back = Cli::parse_from(argv)
                .flags
                .resolve(&SceneSettings::default())
                .unwrap();
            assert_eq!(back, s);
            assert!(back.differences(&s).is_empty());
        }
    }

    #[test]
    fn the_wire_carries_every_setting() {
        let s = odd();
        let wire = s.to_wire("ab", 12, "scene.gltf");
        let back = SceneSettings::from_wire(&wire).unwrap();
        assert_eq!(
            back,
            SceneSettings {
                scene: "scene.gltf".into(),
                ..s
            }
        );
        let mut bad = wire.clone();
        bad.material_model = 9;
        assert!(
            SceneSettings::from_wire(&bad)
                .unwrap_err()
                .0
                .contains("material model 9")
        );
        let mut bad = wire.clone();
        bad.up_vector = None;
        assert!(
            SceneSettings::from_wire(&bad)
                .unwrap_err()
                .0
                .contains("up vector")
        );
        let mut bad = wire.clone();
        bad.width = 0;
        assert!(SceneSettings::from_wire(&bad).is_err());
        // A built-in this worker does not know is refused by name.
        let mut bad = wire;
        bad.entry = "builtin:teapot".into();
        assert!(
            SceneSettings::from_wire(&bad)
                .unwrap_err()
                .0
                .contains("unknown built-in scene 'builtin:teapot'")
        );
    }

    #[test]
    fn flags_over_a_base_and_their_errors() {
        let base = odd();
        let f = SceneFlags {
            width: Some(64),
            camera_path: Some(String::new()),
            ..SceneFlags::default()
        };
        let s = f.resolve(&base).unwrap();
        assert_eq!((s.width, s.height), (64, 17));
        assert!(s.camera_path.is_empty());
        assert_eq!(
            s.differences(&base),
            vec![
                "--width 64 (the run has 33)".to_string(),
                format!(
                    "--camera-path none (the run has {})",
                    camera_path_text(&base.camera_path)
                )
            ]
        );
        for (bad, says) in [
            (
                SceneFlags {
                    width: Some(0),
                    ..Default::default()
                },
                "image size 0x240",
            ),
            (
                SceneFlags {
                    frames: Some("5..5".into()),
                    ..Default::default()
                },
                "frame range '5..5' is empty",
            ),
            (
                SceneFlags {
                    env: Some("1,-1,1".into()),
                    ..Default::default()
                },
                "--env: '1,-1,1': radiance must be non-negative",
            ),
            (
                SceneFlags {
                    camera_path: Some("1,2,3".into()),
                    ..Default::default()
                },
                "--camera-path: camera path point: '1,2,3' needs 6",
            ),
            (
                SceneFlags {
                    scene: Some("builtin:teapot".into()),
                    ..Default::default()
                },
                "unknown built-in scene 'builtin:teapot'",
            ),
            (
                SceneFlags {
                    sampler: Some("sobol".into()),
                    ..Default::default()
                },
                "unknown sampler 'sobol'",
            ),
            (
                SceneFlags {
                    up: Some("0,0,0".into()),
                    ..Default::default()
                },
                "must be a non-zero vector",
            ),
        ] {
            let e = bad.resolve(&SceneSettings::default()).unwrap_err().0;
            assert!(e.contains(says), "{e} lacks {says}");
        }
    }
}
