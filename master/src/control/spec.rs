//! What a run is, from flags and a TOML job file (`--job job.toml`, flags override), and the scene the
//! master serves for it.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use gridlight_proto::bundle::{Bundle, sha256_hex};
use gridlight_proto::settings::{SceneFlags, SceneSettings, SettingsError};
use serde::Deserialize;

use crate::fault::FaultModel;
use crate::keys::{LostWork, Method, Reconstruction};
use crate::store::RunKeys;

pub use gridlight_proto::settings::BUILTIN_SCENES;

/// The keys of `serve`/`run`, as flags or as a job file (same names, kebab-case): the scene settings
/// (defined once, in `gridlight_proto::settings`) and how the run spends its deadline. Every field is
/// optional here; [`RunArgs::resolve`] applies the defaults.
#[derive(Clone, Debug, Default, clap::Args, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub struct RunArgs {
    #[command(flatten)]
    #[serde(flatten)]
    pub scene: SceneFlags,
    /// Samples per pixel per pass [default: 1].
    #[arg(long)]
    pub spp_per_pass: Option<u32>,
    /// 60s, 2m, 1h30m, 90 (seconds) [default: 60s]. With --resume: the run ends this long from now.
    #[arg(long)]
    pub deadline: Option<String>,
    /// mqs, amqs (adaptive: samples where the estimated error is) or etpf [default: mqs].
    #[arg(long)]
    pub method: Option<String>,
    /// nf, rf25, rf50, tf50 [default: nf].
    #[arg(long)]
    pub faults: Option<String>,
    /// How the outputs fill pixels that got no sample: nearest (the paper's: the nearest sampled pixel
    /// of the frame) or spatio-temporal (the same pixel in a neighbouring frame first)
    /// [default: spatio-temporal]. On --resume it may be given again to change the outputs.
    #[arg(long)]
    pub reconstruction: Option<String>,
    /// What becomes of a rejected or lost job's work: reissue (the same pixels and sample indices
    /// again, ahead of new work) or discard (the paper's MQS: later passes cover its pixels)
    /// [default: reissue].
    #[arg(long)]
    pub lost_work: Option<String>,
    /// Job-file keys that are none of the above: refused (serde cannot deny unknown fields beside a
    /// flattened struct, so they are collected here).
    #[arg(skip)]
    #[serde(flatten)]
    pub unknown: BTreeMap<String, serde::de::IgnoredAny>,
}

/// A run, resolved and checked.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSpec {
    /// What a pixel sample depends on: the scene and how it is rendered.
    pub settings: SceneSettings,
    pub spp_per_pass: u32,
    /// Seconds.
    pub deadline: f64,
    pub method: Method,
    pub faults: FaultModel,
    pub reconstruction: Reconstruction,
    pub lost_work: LostWork,
}

#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("{0}")]
    Invalid(String),
    #[error("job file {path}: {message}")]
    JobFile { path: PathBuf, message: String },
    #[error(transparent)]
    Settings(#[from] SettingsError),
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
        let RunArgs {
            scene,
            spp_per_pass,
            deadline,
            method,
            faults,
            reconstruction,
            lost_work,
            unknown,
        } = self;
        RunArgs {
            scene: scene.over(file.scene),
            spp_per_pass: spp_per_pass.or(file.spp_per_pass),
            deadline: deadline.or(file.deadline),
            method: method.or(file.method),
            faults: faults.or(file.faults),
            reconstruction: reconstruction.or(file.reconstruction),
            lost_work: lost_work.or(file.lost_work),
            unknown: unknown.into_iter().chain(file.unknown).collect(),
        }
    }

    fn check_keys(&self) -> Result<(), SpecError> {
        match self.unknown.keys().next() {
            Some(k) => Err(invalid(format!(
                "unknown key '{k}' (the keys are the flags of `serve`, without the dashes)"
            ))),
            None => Ok(()),
        }
    }

    /// A new run: defaults applied, everything checked.
    pub fn resolve(&self) -> Result<RunSpec, SpecError> {
        self.check_keys()?;
        let spec = RunSpec {
            settings: self.scene.resolve(&SceneSettings::default())?,
            spp_per_pass: self.spp_per_pass.unwrap_or(1),
            deadline: parse_duration(self.deadline.as_deref().unwrap_or("60s"))?,
            method: match self.method.as_deref() {
                Some(m) => Method::parse(m).map_err(invalid)?,
                None => Method::Mqs,
            },
            faults: FaultModel::parse(self.faults.as_deref().unwrap_or("nf")).map_err(invalid)?,
            reconstruction: match &self.reconstruction {
                Some(r) => Reconstruction::parse(r).map_err(invalid)?,
                None => Reconstruction::default(),
            },
            lost_work: match &self.lost_work {
                Some(l) => LostWork::parse(l).map_err(invalid)?,
                None => LostWork::default(),
            },
        };
        spec.check()?;
        Ok(spec)
    }

    /// The run stored in a store, with every key given again checked against it.
    pub fn resume(&self, keys: &RunKeys) -> Result<RunSpec, SpecError> {
        self.check_keys()?;
        let stored = keys.settings();
        let given = self.scene.resolve(&stored)?;
        let mut mismatches = given.differences(&stored);
        let mut cmp = |name: &str, a: String, b: String| {
            if a != b {
                mismatches.push(format!("--{name} {a} (the run has {b})"));
            }
        };
        if let Some(n) = self.spp_per_pass {
            cmp("spp-per-pass", n.to_string(), keys.spp_per_pass.to_string());
        }
        if let Some(m) = &self.method {
            let m = Method::parse(m).map_err(invalid)?;
            cmp("method", m.label().into(), keys.method.label().into());
        }
        if let Some(f) = &self.faults {
            let f = FaultModel::parse(f).map_err(invalid)?;
            cmp("faults", f.label(), keys.faults.label());
        }
        if let Some(l) = &self.lost_work {
            let l = LostWork::parse(l).map_err(invalid)?;
            cmp("lost-work", l.label().into(), keys.lost_work.label().into());
        }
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
        let reconstruction = match &self.reconstruction {
            Some(r) => Reconstruction::parse(r).map_err(invalid)?,
            None => keys.reconstruction,
        };
        Ok(RunSpec {
            settings: stored,
            spp_per_pass: keys.spp_per_pass,
            deadline,
            method: keys.method,
            faults: keys.faults,
            reconstruction,
            lost_work: keys.lost_work,
        })
    }
}

impl RunSpec {
    fn check(&self) -> Result<(), SpecError> {
        if self.spp_per_pass == 0 || self.spp_per_pass > 1 << 16 {
            return Err(invalid("--spp-per-pass must be between 1 and 65536"));
        }
        let s = &self.settings;
        crate::volume::Volume::new(s.width, s.height, s.frames.len() as u32)
            .map_err(|e| invalid(e.to_string()))?;
        Ok(())
    }

    /// Reads the scene files and packs them for serving.
    pub fn package(&self) -> Result<ScenePackage, SpecError> {
        let scene = &self.settings.scene;
        let (bundle, entry) = if scene.starts_with("builtin:") {
            (Bundle::default(), scene.clone())
        } else {
            Bundle::from_gltf(Path::new(scene))?
        };
        let bytes = bundle.encode();
        Ok(ScenePackage {
            sha256: sha256_hex(&bytes),
            bytes: Arc::new(bytes),
            entry,
        })
    }

    /// The store's keys for this run.
    pub fn run_keys(&self, pkg: &ScenePackage) -> RunKeys {
        RunKeys {
            lost_work: self.lost_work,
            ..RunKeys::new(
                &self.settings,
                &pkg.sha256,
                self.method,
                self.faults,
                self.spp_per_pass,
                self.reconstruction,
            )
        }
    }

    /// What workers are told to render.
    pub fn scene_info(&self, pkg: &ScenePackage) -> gridlight_proto::v1::SceneInfo {
        self.settings
            .to_wire(&pkg.sha256, pkg.bytes.len() as u64, &pkg.entry)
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
    use gridlight_proto::settings::Sampler;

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

    fn flags(f: SceneFlags) -> RunArgs {
        RunArgs {
            scene: f,
            ..RunArgs::default()
        }
    }

    #[test]
    fn defaults_file_and_flags() {
        let d = RunArgs::default().resolve().unwrap();
        let s = &d.settings;
        assert_eq!(
            (s.scene.as_str(), s.frames.clone(), s.width, s.height),
            ("builtin:cornell", 0..48, 320, 240)
        );
        assert_eq!((d.method, d.deadline), (Method::Mqs, 60.0));
        let file: RunArgs = toml::from_str(
            "frames = \"2..14\"\nwidth = 64\nmethod = \"etpf\"\nfaults = \"rf50\"\nsampler = \"independent\"",
        )
        .unwrap();
        let cli = flags(SceneFlags {
            width: Some(32),
            ..SceneFlags::default()
        });
        let s = cli.over(file).resolve().unwrap();
        assert_eq!(
            (s.settings.frames, s.settings.width, s.method),
            (2..14, 32, Method::Etpf)
        );
        assert_eq!(s.settings.sampler, Sampler::Independent);
        assert_eq!(s.faults, FaultModel::Random { p: 0.5 });
        // An unknown key is refused by name, beside the flattened settings.
        let bogus: RunArgs = toml::from_str("bogus = 1\nwidth = 8").unwrap();
        let e = bogus.resolve().unwrap_err().to_string();
        assert!(e.contains("unknown key 'bogus'"), "{e}");
        assert!(toml::from_str::<RunArgs>("width = \"wide\"").is_err());
        for bad in [
            flags(SceneFlags {
                width: Some(0),
                ..Default::default()
            }),
            flags(SceneFlags {
                frames: Some("5..5".into()),
                ..Default::default()
            }),
            RunArgs {
                method: Some("fifo".into()),
                ..Default::default()
            },
            RunArgs {
                spp_per_pass: Some(0),
                ..Default::default()
            },
            flags(SceneFlags {
                env: Some("1,-1,1".into()),
                ..Default::default()
            }),
            flags(SceneFlags {
                camera_path: Some("1,2,3".into()),
                ..Default::default()
            }),
            flags(SceneFlags {
                scene: Some("builtin:teapot".into()),
                ..Default::default()
            }),
        ] {
            assert!(bad.resolve().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn resume_checks_keys() {
        let spec = flags(SceneFlags {
            frames: Some("0..12".into()),
            camera_path: Some("0,1,3.5,0,1,0;1,1,3,0,1,0".into()),
            ..Default::default()
        })
        .resolve()
        .unwrap();
        let keys = spec.run_keys(&spec.package().unwrap());
        let back = RunArgs::default().resume(&keys).unwrap();
        assert_eq!(back.settings, spec.settings);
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
        // The same values given again are no mismatch, however they are written.
        let same = flags(SceneFlags {
            frames: Some("12".into()),
            camera_path: Some("0,1,3.50,0,1,0 ; 1,1,3,0,1,0".into()),
            ..Default::default()
        });
        assert_eq!(same.resume(&keys).unwrap().settings, spec.settings);
        let e = RunArgs {
            method: Some("etpf".into()),
            ..flags(SceneFlags {
                width: Some(64),
                ..Default::default()
            })
        }
        .resume(&keys)
        .unwrap_err()
        .to_string();
        assert!(e.contains("--width 64 (the run has 320)"), "{e}");
        assert!(e.contains("--method etpf (the run has mqs)"), "{e}");
    }

    #[test]
    fn the_store_header_keeps_the_settings_in_its_old_format() {
        let spec = flags(SceneFlags {
            camera_path: Some("0,1,3.5,0,1,0".into()),
            materials: Some("lambert".into()),
            ..Default::default()
        })
        .resolve()
        .unwrap();
        let keys = spec.run_keys(&spec.package().unwrap());
        let json = serde_json::to_value(&keys).unwrap();
        assert_eq!(json["scene"]["camera_path"], "0,1,3.5,0,1,0");
        assert_eq!(json["scene"]["up"], "0,1,0");
        assert_eq!(json["scene"]["materials"], "lambert");
        assert_eq!(json["scene"]["sampler"], "owen-sobol");
        // A store from before the sampler key drew Owen-Sobol samples; an empty path is no path.
        let mut old = json.clone();
        old["scene"].as_object_mut().unwrap().remove("sampler");
        old["scene"]["camera_path"] = "".into();
        let old: RunKeys = serde_json::from_value(old).unwrap();
        assert_eq!(old.settings().sampler, Sampler::OwenSobol);
        assert!(old.settings().camera_path.is_empty());
        let mut bad = json;
        bad["scene"]["up"] = "0,1".into();
        assert!(serde_json::from_value::<RunKeys>(bad).is_err());
    }

    /// `--lost-work`: reissue by default, discard on request; kept in the store's keys (a reissuing
    /// run's header as before, without the key), checked on resume; a bad value named.
    #[test]
    fn lost_work_resolves_is_stored_and_checked_on_resume() {
        let d = RunArgs::default().resolve().unwrap();
        assert_eq!(d.lost_work, LostWork::Reissue);
        let pkg = d.package().unwrap();
        let json = serde_json::to_value(d.run_keys(&pkg)).unwrap();
        assert!(json.get("lost_work").is_none(), "{json}");
        let spec = RunArgs {
            lost_work: Some("discard".into()),
            ..Default::default()
        }
        .resolve()
        .unwrap();
        assert_eq!(spec.lost_work, LostWork::Discard);
        let keys = spec.run_keys(&pkg);
        assert_eq!(serde_json::to_value(&keys).unwrap()["lost_work"], "discard");
        let back: RunKeys = serde_json::from_value(serde_json::to_value(&keys).unwrap()).unwrap();
        assert_eq!(back.lost_work, LostWork::Discard);
        assert_eq!(
            RunArgs::default().resume(&keys).unwrap().lost_work,
            LostWork::Discard
        );
        let e = RunArgs {
            lost_work: Some("reissue".into()),
            ..Default::default()
        }
        .resume(&keys)
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("--lost-work reissue (the run has discard)"),
            "{e}"
        );
        let e = RunArgs {
            lost_work: Some("retry".into()),
            ..Default::default()
        }
        .resolve()
        .unwrap_err();
        assert!(
            e.to_string().contains("unknown lost-work policy 'retry'"),
            "{e}"
        );
        // A job file takes the key too.
        let file: RunArgs = toml::from_str("lost-work = \"discard\"").unwrap();
        assert_eq!(file.resolve().unwrap().lost_work, LostWork::Discard);
    }

    #[test]
    fn sampler_and_reconstruction_resolve_check_and_resume() {
        let d = RunArgs::default().resolve().unwrap();
        assert_eq!(d.settings.sampler, Sampler::OwenSobol);
        assert_eq!(d.reconstruction, Reconstruction::SpatioTemporal);
        let spec = RunArgs {
            reconstruction: Some("nearest".into()),
            ..flags(SceneFlags {
                sampler: Some("independent".into()),
                ..Default::default()
            })
        }
        .resolve()
        .unwrap();
        assert_eq!(spec.settings.sampler, Sampler::Independent);
        assert_eq!(spec.reconstruction, Reconstruction::Nearest);
        let pkg = spec.package().unwrap();
        assert_eq!(
            spec.scene_info(&pkg).sample_sequence,
            gridlight_proto::v1::SampleSequence::Independent as i32
        );
        for (bad, says) in [
            (
                flags(SceneFlags {
                    sampler: Some("sobol".into()),
                    ..Default::default()
                }),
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
        assert_eq!(back.settings.sampler, Sampler::Independent);
        assert_eq!(back.reconstruction, Reconstruction::Nearest);
        // The sampler is what the samples are: a resumed run cannot change it...
        let e = flags(SceneFlags {
            sampler: Some("owen-sobol".into()),
            ..Default::default()
        })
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
    }
}
