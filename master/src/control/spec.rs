//! What a run is, from flags and a TOML job file (`--job job.toml`, flags override), and the scene the
//! master serves for it.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use gridlight_proto::bundle::{Bundle, sha256_hex};
use serde::Deserialize;

use crate::fault::FaultModel;
use crate::recon::Reconstruction;
use crate::sched::Method;
use crate::store::{RunKeys, SceneKeys, fnv1a};

/// Scenes the workers build in code.
pub const BUILTIN_SCENES: &[&str] = &["builtin:cornell"];

/// The keys of `serve`/`run`, as flags or as a job file (same names, kebab-case). Every field is
/// optional here; [`RunArgs::resolve`] applies the defaults.
#[derive(Clone, Debug, Default, clap::Args, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct RunArgs {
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
    /// Samples per pixel per pass [default: 1].
    #[arg(long)]
    pub spp_per_pass: Option<u32>,
    /// Maximum path segments [default: 8].
    #[arg(long)]
    pub max_depth: Option<u32>,
    /// pbr or lambert [default: pbr].
    #[arg(long)]
    pub materials: Option<String>,
    /// Uniform environment radiance R,G,B [default: 0,0,0].
    #[arg(long)]
    pub env: Option<String>,
    /// Camera path "ox,oy,oz,tx,ty,tz;ox,…" over the frames.
    #[arg(long, allow_hyphen_values = true)]
    pub camera_path: Option<String>,
    /// Up vector for --camera-path [default: 0,1,0].
    #[arg(long, allow_hyphen_values = true)]
    pub up: Option<String>,
    /// Vertical field of view (degrees) for --camera-path [default: 39.3077, the built-in camera's].
    #[arg(long)]
    pub yfov: Option<f32>,
    /// Frames per second of the animation [default: 24].
    #[arg(long)]
    pub fps: Option<f32>,
    /// 60s, 2m, 1h30m, 90 (seconds) [default: 60s]. With --resume: the run ends this long from now.
    #[arg(long)]
    pub deadline: Option<String>,
    /// mqs or etpf [default: mqs].
    #[arg(long)]
    pub method: Option<String>,
    /// nf, rf25, rf50, tf50 [default: nf].
    #[arg(long)]
    pub faults: Option<String>,
    /// Seed of the sample sequences and of the fault model [default: 0].
    #[arg(long)]
    pub seed: Option<u32>,
    /// owen-sobol (low discrepancy) or independent (a hash per sample: the paper's independent
    /// samples) [default: owen-sobol].
    #[arg(long)]
    pub sampler: Option<String>,
    /// How the outputs fill pixels that got no sample: nearest (the paper's: the nearest sampled pixel
    /// of the frame) or spatio-temporal (the same pixel in a neighbouring frame first)
    /// [default: spatio-temporal]. On --resume it may be given again to change the outputs.
    #[arg(long)]
    pub reconstruction: Option<String>,
}

/// What `--sampler` is when not given.
pub const DEFAULT_SAMPLER: &str = "owen-sobol";

/// A run, resolved and checked.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSpec {
    pub scene: String,
    pub frames: Range<u32>,
    pub width: u32,
    pub height: u32,
    pub spp_per_pass: u32,
    pub max_depth: u32,
    pub materials: String,
    pub env: [f32; 3],
    pub camera_path: String,
    pub up: String,
    pub yfov: f32,
    pub fps: f32,
    /// Seconds.
    pub deadline: f64,
    pub method: Method,
    pub faults: FaultModel,
    pub seed: u32,
    /// `owen-sobol` or `independent`.
    pub sampler: String,
    pub reconstruction: Reconstruction,
}

#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("{0}")]
    Invalid(String),
    #[error("job file {path}: {message}")]
    JobFile { path: PathBuf, message: String },
    #[error(transparent)]
    Bundle(#[from] gridlight_proto::bundle::BundleError),
}

fn invalid(m: impl Into<String>) -> SpecError {
    SpecError::Invalid(m.into())
}

/// `60s`, `2m`, `1h30m`, `500ms`, `90` (seconds).
pub fn parse_duration(s: &str) -> Result<f64, SpecError> {
    let bad = || {
        invalid(format!(
            "deadline '{s}' is not a duration like 60s, 2m or 1h30m"
        ))
    };
    let t = s.trim();
    if let Ok(v) = t.parse::<f64>() {
        return (v.is_finite() && v > 0.0).then_some(v).ok_or_else(bad);
    }
    let mut total = 0.0;
    let mut num = String::new();
    let mut chars = t.chars().peekable();
    while let Some(c) = chars.next() {
        if c.is_ascii_digit() || c == '.' {
            num.push(c);
            continue;
        }
        let unit = if c == 'm' && chars.peek() == Some(&'s') {
            chars.next();
            0.001
        } else {
            match c {
                'h' => 3600.0,
                'm' => 60.0,
                's' => 1.0,
                _ => return Err(bad()),
            }
        };
        let v: f64 = num.parse().map_err(|_| bad())?;
        total += v * unit;
        num.clear();
    }
    if !(num.is_empty() && total.is_finite() && total > 0.0) {
        return Err(bad());
    }
    Ok(total)
}

pub fn parse_frames(s: &str) -> Result<Range<u32>, SpecError> {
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

fn parse_floats(s: &str, n: usize, what: &str) -> Result<Vec<f32>, SpecError> {
    let v: Vec<f32> = s
        .split(',')
        .map(|p| p.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|_| invalid(format!("{what} '{s}' needs {n} comma-separated numbers")))?;
    if v.len() != n || v.iter().any(|x| !x.is_finite()) {
        return Err(invalid(format!(
            "{what} '{s}' needs {n} finite comma-separated numbers"
        )));
    }
    Ok(v)
}

fn check_camera_path(s: &str) -> Result<(), SpecError> {
    let keys: Vec<&str> = s.split(';').filter(|k| !k.trim().is_empty()).collect();
    if keys.is_empty() {
        return Err(invalid(format!("camera path '{s}' has no points")));
    }
    for k in keys {
        parse_floats(k, 6, "camera path point")?;
    }
    if s.len() > 8192 {
        return Err(invalid("camera path longer than 8 KiB"));
    }
    Ok(())
}

impl RunArgs {
    /// Reads a TOML job file with the same keys as the flags.
    pub fn from_job_file(path: &Path) -> Result<RunArgs, SpecError> {
        let err = |message: String| SpecError::JobFile {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        toml::from_str(&text).map_err(|e| err(e.to_string()))
    }

    /// Flags win over the job file.
    pub fn over(self, file: RunArgs) -> RunArgs {
        RunArgs {
            scene: self.scene.or(file.scene),
            frames: self.frames.or(file.frames),
            width: self.width.or(file.width),
            height: self.height.or(file.height),
            spp_per_pass: self.spp_per_pass.or(file.spp_per_pass),
            max_depth: self.max_depth.or(file.max_depth),
            materials: self.materials.or(file.materials),
            env: self.env.or(file.env),
            camera_path: self.camera_path.or(file.camera_path),
            up: self.up.or(file.up),
            yfov: self.yfov.or(file.yfov),
            fps: self.fps.or(file.fps),
            deadline: self.deadline.or(file.deadline),
            method: self.method.or(file.method),
            faults: self.faults.or(file.faults),
            seed: self.seed.or(file.seed),
            sampler: self.sampler.or(file.sampler),
            reconstruction: self.reconstruction.or(file.reconstruction),
        }
    }

    /// A new run: defaults applied, everything checked.
    pub fn resolve(&self) -> Result<RunSpec, SpecError> {
        let spec = RunSpec {
            scene: self
                .scene
                .clone()
                .unwrap_or_else(|| "builtin:cornell".into()),
            frames: parse_frames(self.frames.as_deref().unwrap_or("0..48"))?,
            width: self.width.unwrap_or(320),
            height: self.height.unwrap_or(240),
            spp_per_pass: self.spp_per_pass.unwrap_or(1),
            max_depth: self.max_depth.unwrap_or(8),
            materials: self.materials.clone().unwrap_or_else(|| "pbr".into()),
            env: match &self.env {
                Some(e) => {
                    let v = parse_floats(e, 3, "--env")?;
                    if v.iter().any(|c| *c < 0.0) {
                        return Err(invalid(format!(
                            "--env '{e}': radiance must be non-negative"
                        )));
                    }
                    [v[0], v[1], v[2]]
                }
                None => [0.0; 3],
            },
            camera_path: self.camera_path.clone().unwrap_or_default(),
            up: self.up.clone().unwrap_or_else(|| "0,1,0".into()),
            yfov: self.yfov.unwrap_or(39.3077),
            fps: self.fps.unwrap_or(24.0),
            deadline: parse_duration(self.deadline.as_deref().unwrap_or("60s"))?,
            method: match self.method.as_deref().unwrap_or("mqs") {
                "mqs" => Method::Mqs,
                "etpf" => Method::Etpf,
                m => return Err(invalid(format!("unknown method '{m}' (mqs or etpf)"))),
            },
            faults: FaultModel::parse(self.faults.as_deref().unwrap_or("nf")).map_err(invalid)?,
            seed: self.seed.unwrap_or(0),
            sampler: self
                .sampler
                .clone()
                .unwrap_or_else(|| DEFAULT_SAMPLER.into()),
            reconstruction: match &self.reconstruction {
                Some(r) => Reconstruction::parse(r).map_err(invalid)?,
                None => Reconstruction::default(),
            },
        };
        spec.check()?;
        Ok(spec)
    }

    /// The run stored in a store, with every key given again checked against it.
    pub fn resume(&self, keys: &RunKeys) -> Result<RunSpec, SpecError> {
        let s = &keys.scene;
        let stored = RunSpec {
            scene: s.scene.clone(),
            frames: keys.first_frame..keys.first_frame + keys.frames,
            width: keys.width,
            height: keys.height,
            spp_per_pass: keys.spp_per_pass,
            max_depth: s.max_depth,
            materials: s.materials.clone(),
            env: s.env,
            camera_path: s.camera_path.clone(),
            up: s.up.clone(),
            yfov: s.yfov,
            fps: s.fps,
            deadline: 0.0,
            method: keys.method,
            faults: keys.faults,
            seed: keys.seed as u32,
            // Stores from before the key drew Owen-scrambled Sobol samples.
            sampler: if s.sampler.is_empty() {
                DEFAULT_SAMPLER.into()
            } else {
                s.sampler.clone()
            },
            reconstruction: keys.reconstruction,
        };
        // Resolve what was given on top of the stored run and compare key by key.
        let given = RunArgs {
            scene: self.scene.clone().or(Some(stored.scene.clone())),
            frames: self.frames.clone().or(Some(format!(
                "{}..{}",
                stored.frames.start, stored.frames.end
            ))),
            width: self.width.or(Some(stored.width)),
            height: self.height.or(Some(stored.height)),
            spp_per_pass: self.spp_per_pass.or(Some(stored.spp_per_pass)),
            max_depth: self.max_depth.or(Some(stored.max_depth)),
            materials: self.materials.clone().or(Some(stored.materials.clone())),
            env: self
                .env
                .clone()
                .or(Some(stored.env.map(|c| c.to_string()).join(","))),
            camera_path: self
                .camera_path
                .clone()
                .or(Some(stored.camera_path.clone())),
            up: self.up.clone().or(Some(stored.up.clone())),
            yfov: self.yfov.or(Some(stored.yfov)),
            fps: self.fps.or(Some(stored.fps)),
            deadline: Some("1".into()),
            method: self.method.clone().or(Some(stored.method.label().into())),
            faults: self.faults.clone().or(Some(stored.faults.label())),
            seed: self.seed.or(Some(stored.seed)),
            sampler: self.sampler.clone().or(Some(stored.sampler.clone())),
            reconstruction: self
                .reconstruction
                .clone()
                .or(Some(stored.reconstruction.label().into())),
        }
        .resolve()?;
        let mut mismatches = Vec::new();
        let mut cmp = |name: &str, a: String, b: String| {
            if a != b {
                mismatches.push(format!("--{name} {a} (the run has {b})"));
            }
        };
        cmp("scene", given.scene.clone(), stored.scene.clone());
        cmp(
            "frames",
            format!("{:?}", given.frames),
            format!("{:?}", stored.frames),
        );
        cmp("width", given.width.to_string(), stored.width.to_string());
        cmp(
            "height",
            given.height.to_string(),
            stored.height.to_string(),
        );
        cmp(
            "spp-per-pass",
            given.spp_per_pass.to_string(),
            stored.spp_per_pass.to_string(),
        );
        cmp(
            "max-depth",
            given.max_depth.to_string(),
            stored.max_depth.to_string(),
        );
        cmp(
            "materials",
            given.materials.clone(),
            stored.materials.clone(),
        );
        cmp("sampler", given.sampler.clone(), stored.sampler.clone());
        cmp(
            "env",
            format!("{:?}", given.env),
            format!("{:?}", stored.env),
        );
        cmp(
            "camera-path",
            given.camera_path.clone(),
            stored.camera_path.clone(),
        );
        cmp("up", given.up.clone(), stored.up.clone());
        cmp("yfov", given.yfov.to_string(), stored.yfov.to_string());
        cmp("fps", given.fps.to_string(), stored.fps.to_string());
        cmp(
            "method",
            given.method.label().into(),
            stored.method.label().into(),
        );
        cmp("faults", given.faults.label(), stored.faults.label());
        cmp("seed", given.seed.to_string(), stored.seed.to_string());
        if !mismatches.is_empty() {
            return Err(invalid(format!(
                "the keys given do not match the run being resumed: {}",
                mismatches.join(", ")
            )));
        }
        let deadline = match &self.deadline {
            Some(d) => parse_duration(d)?,
            None => 0.0,
        };
        // The reconstruction only shapes the outputs: given again, it changes them.
        Ok(RunSpec {
            deadline,
            reconstruction: given.reconstruction,
            ..stored
        })
    }
}

impl RunSpec {
    fn check(&self) -> Result<(), SpecError> {
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return Err(invalid(format!(
                "image size {}x{} must be between 1x1 and 16384x16384",
                self.width, self.height
            )));
        }
        if self.spp_per_pass == 0 || self.spp_per_pass > 1 << 16 {
            return Err(invalid("--spp-per-pass must be between 1 and 65536"));
        }
        if self.max_depth == 0 || self.max_depth > 64 {
            return Err(invalid("--max-depth must be between 1 and 64"));
        }
        if !matches!(self.sampler.as_str(), "owen-sobol" | "independent") {
            return Err(invalid(format!(
                "unknown sampler '{}' (owen-sobol or independent)",
                self.sampler
            )));
        }
        if !matches!(self.materials.as_str(), "pbr" | "lambert") {
            return Err(invalid(format!(
                "unknown materials '{}' (pbr or lambert)",
                self.materials
            )));
        }
        if !self.camera_path.is_empty() {
            check_camera_path(&self.camera_path)?;
        }
        parse_floats(&self.up, 3, "--up")?;
        if !(self.yfov > 0.0 && self.yfov < 180.0) {
            return Err(invalid("--yfov must be between 0 and 180 degrees"));
        }
        if !(self.fps > 0.0 && self.fps.is_finite()) {
            return Err(invalid("--fps must be positive"));
        }
        if self.scene.starts_with("builtin:") && !BUILTIN_SCENES.contains(&self.scene.as_str()) {
            return Err(invalid(format!(
                "unknown built-in scene '{}' (known: {})",
                self.scene,
                BUILTIN_SCENES.join(", ")
            )));
        }
        crate::volume::Volume::new(self.width, self.height, self.frames.len() as u32)
            .map_err(|e| invalid(e.to_string()))?;
        Ok(())
    }

    /// Reads the scene files and packs them for serving.
    pub fn package(&self) -> Result<ScenePackage, SpecError> {
        let (bundle, entry) = if self.scene.starts_with("builtin:") {
            (Bundle::default(), self.scene.clone())
        } else {
            Bundle::from_gltf(Path::new(&self.scene))?
        };
        let bytes = bundle.encode();
        Ok(ScenePackage {
            sha256: sha256_hex(&bytes),
            bytes: Arc::new(bytes),
            entry,
        })
    }

    pub fn scene_keys(&self, pkg: &ScenePackage) -> SceneKeys {
        SceneKeys {
            scene: self.scene.clone(),
            bundle_sha256: pkg.sha256.clone(),
            fps: self.fps,
            max_depth: self.max_depth,
            materials: self.materials.clone(),
            env: self.env,
            camera_path: self.camera_path.clone(),
            up: self.up.clone(),
            yfov: self.yfov,
            sampler: self.sampler.clone(),
        }
    }

    /// The store's keys for this run.
    pub fn run_keys(&self, pkg: &ScenePackage) -> RunKeys {
        let scene = self.scene_keys(pkg);
        let hashed = serde_json::json!({
            "scene": scene, "width": self.width, "height": self.height, "seed": self.seed,
        });
        RunKeys {
            width: self.width,
            height: self.height,
            frames: self.frames.len() as u32,
            first_frame: self.frames.start,
            layout: crate::store::Layout::for_method(
                self.method,
                self.width,
                self.height,
                self.frames.len() as u32,
            ),
            scene_hash: fnv1a(hashed.to_string().as_bytes()),
            method: self.method,
            faults: self.faults,
            seed: self.seed as u64,
            spp_per_pass: self.spp_per_pass,
            scene,
            reconstruction: self.reconstruction,
        }
    }

    /// What workers are told to render.
    pub fn scene_info(&self, pkg: &ScenePackage) -> gridlight_proto::v1::SceneInfo {
        gridlight_proto::v1::SceneInfo {
            bundle_sha256: pkg.sha256.clone(),
            bundle_size: pkg.bytes.len() as u64,
            entry: pkg.entry.clone(),
            first_frame: self.frames.start,
            frame_count: self.frames.len() as u32,
            fps: self.fps,
            width: self.width,
            height: self.height,
            max_depth: self.max_depth,
            materials: self.materials.clone(),
            env: self.env.to_vec(),
            camera_path: self.camera_path.clone(),
            up: self.up.clone(),
            yfov: self.yfov,
            seed: self.seed,
            sampler: self.sampler.clone(),
        }
    }
}

/// The scene as served: the bundle bytes, their hash, and the file to load from it.
#[derive(Clone, Debug)]
pub struct ScenePackage {
    pub bytes: Arc<Vec<u8>>,
    pub sha256: String,
    pub entry: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations() {
        assert_eq!(parse_duration("60s").unwrap(), 60.0);
        assert_eq!(parse_duration("90").unwrap(), 90.0);
        assert_eq!(parse_duration("1h30m").unwrap(), 5400.0);
        assert_eq!(parse_duration("2m").unwrap(), 120.0);
        assert_eq!(parse_duration("250ms").unwrap(), 0.25);
        for bad in ["", "s", "-5", "10x", "0", "1h30"] {
            assert!(parse_duration(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn defaults_file_and_flags() {
        let d = RunArgs::default().resolve().unwrap();
        assert_eq!(
            (d.scene.as_str(), d.frames.clone(), d.width, d.height),
            ("builtin:cornell", 0..48, 320, 240)
        );
        assert_eq!((d.method, d.deadline), (Method::Mqs, 60.0));
        let file: RunArgs =
            toml::from_str("frames = \"2..14\"\nwidth = 64\nmethod = \"etpf\"\nfaults = \"rf50\"")
                .unwrap();
        let flags = RunArgs {
            width: Some(32),
            ..RunArgs::default()
        };
        let s = flags.over(file).resolve().unwrap();
        assert_eq!((s.frames, s.width, s.method), (2..14, 32, Method::Etpf));
        assert_eq!(s.faults, FaultModel::Random { p: 0.5 });
        assert!(toml::from_str::<RunArgs>("bogus = 1").is_err());
        for bad in [
            RunArgs {
                width: Some(0),
                ..Default::default()
            },
            RunArgs {
                frames: Some("5..5".into()),
                ..Default::default()
            },
            RunArgs {
                method: Some("fifo".into()),
                ..Default::default()
            },
            RunArgs {
                env: Some("1,-1,1".into()),
                ..Default::default()
            },
            RunArgs {
                camera_path: Some("1,2,3".into()),
                ..Default::default()
            },
            RunArgs {
                scene: Some("builtin:teapot".into()),
                ..Default::default()
            },
        ] {
            assert!(bad.resolve().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn resume_checks_keys() {
        let spec = RunArgs {
            frames: Some("0..12".into()),
            ..Default::default()
        }
        .resolve()
        .unwrap();
        let keys = spec.run_keys(&spec.package().unwrap());
        let back = RunArgs::default().resume(&keys).unwrap();
        assert_eq!(back.frames, 0..12);
        assert_eq!(back.deadline, 0.0);
        assert_eq!(
            RunArgs {
                deadline: Some("30s".into()),
                ..Default::default()
            }
            .resume(&keys)
            .unwrap()
            .deadline,
            30.0
        );
        let e = RunArgs {
            width: Some(64),
            ..Default::default()
        }
        .resume(&keys)
        .unwrap_err();
        assert!(
            e.to_string().contains("--width 64 (the run has 320)"),
            "{e}"
        );
    }

    #[test]
    fn sampler_and_reconstruction_resolve_check_and_resume() {
        let d = RunArgs::default().resolve().unwrap();
        assert_eq!(d.sampler, "owen-sobol");
        assert_eq!(d.reconstruction, Reconstruction::SpatioTemporal);
        let spec = RunArgs {
            sampler: Some("independent".into()),
            reconstruction: Some("nearest".into()),
            ..Default::default()
        }
        .resolve()
        .unwrap();
        assert_eq!(spec.sampler, "independent");
        assert_eq!(spec.reconstruction, Reconstruction::Nearest);
        let pkg = spec.package().unwrap();
        assert_eq!(spec.scene_info(&pkg).sampler, "independent");
        for (bad, says) in [
            (
                RunArgs {
                    sampler: Some("sobol".into()),
                    ..Default::default()
                },
                "unknown sampler 'sobol'",
            ),
            (
                RunArgs {
                    reconstruction: Some("bilinear".into()),
                    ..Default::default()
                },
                "unknown reconstruction 'bilinear'",
            ),
        ] {
            let e = bad.resolve().unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        }
        let keys = spec.run_keys(&pkg);
        let back = RunArgs::default().resume(&keys).unwrap();
        assert_eq!(back.sampler, "independent");
        assert_eq!(back.reconstruction, Reconstruction::Nearest);
        // The sampler is what the samples are: a resumed run cannot change it...
        let e = RunArgs {
            sampler: Some("owen-sobol".into()),
            ..Default::default()
        }
        .resume(&keys)
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("--sampler owen-sobol (the run has independent)"),
            "{e}"
        );
        // ...while the reconstruction only shapes the outputs: given again, it changes them.
        let again = RunArgs {
            reconstruction: Some("spatio-temporal".into()),
            ..Default::default()
        }
        .resume(&keys)
        .unwrap();
        assert_eq!(again.reconstruction, Reconstruction::SpatioTemporal);
        // A store from before the sampler key drew Owen-Sobol samples.
        let mut old = keys.clone();
        old.scene.sampler.clear();
        assert_eq!(
            RunArgs::default().resume(&old).unwrap().sampler,
            "owen-sobol"
        );
    }
}
