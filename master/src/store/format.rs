//! The store file's format: its header (magic, version, the run's keys and state as checksummed JSON
//! in two slots), the record layouts, and one pixel's record.

use super::*;

pub const MAGIC: &[u8; 8] = b"GRIDLSTR";
pub const VERSION: u32 = 1;
pub(super) const SLOT: usize = 16 * 1024;
pub const DATA_OFFSET: u64 = 2 * SLOT as u64;

/// Record order of a store.
#[derive(Clone, Debug)]
pub enum Layout {
    /// Frame, then row, then column: the volume index is the record.
    FrameMajor,
    /// The order of the volume's Sobol walk from position 0 (`walk`), or that order within groups of
    /// frames stored one after another (`walk-grouped-N`, N frames a group: a power of two).
    Walk(std::sync::Arc<crate::walk::WalkOrder>),
}

impl Layout {
    pub const FRAME_MAJOR: &'static str = "frame-major";
    pub const WALK: &'static str = "walk";
    /// Prefix of the grouped walk layouts' names; the frames per group follow it.
    pub const WALK_GROUPED: &'static str = "walk-grouped-";

    /// The layout named in a store's keys.
    pub(super) fn of(keys: &RunKeys, path: &Path) -> Result<Layout, StoreError> {
        let invalid = |problem: String| StoreError::Invalid {
            path: path.into(),
            problem,
        };
        let volume = || {
            crate::volume::Volume::new(keys.width, keys.height, keys.frames)
                .map_err(|e| invalid(e.to_string()))
        };
        let name = keys.layout.as_str();
        match name {
            Self::FRAME_MAJOR => Ok(Layout::FrameMajor),
            Self::WALK => Ok(Layout::Walk(std::sync::Arc::new(
                crate::walk::WalkOrder::new(&volume()?),
            ))),
            _ if name.starts_with(Self::WALK_GROUPED) => {
                let v = volume()?;
                let per: u32 = name[Self::WALK_GROUPED.len()..]
                    .parse()
                    .ok()
                    .filter(|n: &u32| n.is_power_of_two() && *n < 1 << v.padded_bits()[2])
                    .ok_or_else(|| {
                        invalid(format!(
                            "record layout {name:?}: the frames per group must be a power of two \
                             below the padded frame count {}",
                            1u32 << v.padded_bits()[2]
                        ))
                    })?;
                Ok(Layout::Walk(std::sync::Arc::new(
                    crate::walk::WalkOrder::grouped(&v, per),
                )))
            }
            other => Err(invalid(format!(
                "unknown record layout {other:?} (this build knows \"{}\", \"{}\" and \"{}N\")",
                Self::FRAME_MAJOR,
                Self::WALK,
                Self::WALK_GROUPED
            ))),
        }
    }

    /// The layout a run of `method` keeps a `width`×`height`×`frames` volume's records in: ETPF
    /// frame-major; MQS in walk order, grouped by frames when the whole volume's decoded frames would
    /// not fit the outputs' 64 MiB group budget (each group as many frames as do, a power of two: the outputs
    /// then read the store one group at a time, front to back).
    pub fn for_method(method: Method, width: u32, height: u32, frames: u32) -> String {
        let frame_bytes = width as u64 * height as u64 * 16;
        match method {
            Method::Etpf => Self::FRAME_MAJOR.into(),
            Method::Mqs | Method::Amqs if frame_bytes * frames as u64 <= FRAME_GROUP_BUDGET => {
                Self::WALK.into()
            }
            Method::Mqs | Method::Amqs => {
                let fit = (FRAME_GROUP_BUDGET / frame_bytes.max(1)).max(1);
                let per = 1u64 << (63 - fit.leading_zeros());
                if per >= frames as u64 {
                    Self::WALK.into()
                } else {
                    format!("{}{per}", Self::WALK_GROUPED)
                }
            }
        }
    }
}

/// One pixel's accumulated samples.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Record {
    pub sum: [f32; 3],
    pub count: u32,
    /// Σ over results of count · (mean luminance of that result)² — a per-result second moment for
    /// adaptive sampling.
    pub lum_sq: f32,
}

pub const RECORD_SIZE: u64 = size_of::<Record>() as u64;

/// What a run is: fixed when the store is created, checked when it is reopened.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunKeys {
    pub width: u32,
    pub height: u32,
    pub frames: u32,
    pub first_frame: u32,
    /// Record order: "walk", "walk-grouped-N" or "frame-major" (see [`Layout`]).
    pub layout: String,
    /// Identifies the scene and render settings (the master hashes them).
    pub scene_hash: u64,
    pub method: Method,
    pub faults: FaultModel,
    pub seed: u64,
    pub spp_per_pass: u32,
    /// What workers render: enough to serve the run again on resume.
    #[serde(default)]
    pub scene: SceneKeys,
    /// How the outputs fill pixels without samples (stores from before the key: the default).
    #[serde(default)]
    pub reconstruction: crate::keys::Reconstruction,
    /// What the schedulers did with lost work (stores from before the key, and every reissuing run,
    /// whose header it leaves as it was: reissue).
    #[serde(default, skip_serializing_if = "is_reissue")]
    pub lost_work: crate::keys::LostWork,
}

fn is_reissue(l: &crate::keys::LostWork) -> bool {
    *l == crate::keys::LostWork::Reissue
}

/// The scene settings in the store header: [`SceneSettings`] less what [`RunKeys`] holds itself
/// (size, frames, seed), in the header's format since the first stores (materials, sampler, camera path
/// and up as text).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SceneKeys {
    /// As given: `builtin:cornell` or a path (re-read on resume, and checked against the hash).
    pub scene: String,
    /// SHA-256 of the scene bundle (see `gridlight_proto::bundle`).
    pub bundle_sha256: String,
    pub fps: f32,
    pub max_depth: u32,
    pub materials: Materials,
    pub env: [f32; 3],
    #[serde(with = "camera_path_text")]
    pub camera_path: Vec<CameraKey>,
    #[serde(with = "vec3_text")]
    pub up: [f32; 3],
    pub yfov: f32,
    /// Empty in stores from before the key, which drew Owen-Sobol samples.
    #[serde(default, with = "sampler_text")]
    pub sampler: Sampler,
    /// The glTF animation played; absent in stores from before the key (and whenever it is the
    /// file's first), so their headers and scene hashes stay as they were.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub animation: String,
}

mod camera_path_text {
    use gridlight_proto::settings::{CameraKey, camera_path_text, parse_camera_path};
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(k: &[CameraKey], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&camera_path_text(k))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<CameraKey>, D::Error> {
        let t = String::deserialize(d)?;
        if t.trim().is_empty() {
            return Ok(Vec::new());
        }
        parse_camera_path(&t).map_err(serde::de::Error::custom)
    }
}

mod vec3_text {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &[f32; 3], s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&v.map(|c| c.to_string()).join(","))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f32; 3], D::Error> {
        gridlight_proto::settings::parse_floats::<3>(&String::deserialize(d)?)
            .map_err(serde::de::Error::custom)
    }
}

mod sampler_text {
    use gridlight_proto::settings::Sampler;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &Sampler, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(v.label())
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Sampler, D::Error> {
        match String::deserialize(d)?.as_str() {
            "" => Ok(Sampler::OwenSobol),
            t => Sampler::parse(t).map_err(serde::de::Error::custom),
        }
    }
}

impl RunKeys {
    /// A new run's keys.
    pub fn new(
        settings: &SceneSettings,
        bundle_sha256: &str,
        method: Method,
        faults: FaultModel,
        spp_per_pass: u32,
        reconstruction: crate::keys::Reconstruction,
    ) -> RunKeys {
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
        } = settings.clone();
        let scene = SceneKeys {
            scene,
            bundle_sha256: bundle_sha256.into(),
            fps,
            max_depth,
            materials,
            env,
            camera_path,
            up,
            yfov,
            sampler,
            animation,
        };
        let hashed = serde_json::json!({
            "scene": scene, "width": width, "height": height, "seed": seed,
        });
        RunKeys {
            width,
            height,
            frames: frames.len() as u32,
            first_frame: frames.start,
            layout: Layout::for_method(method, width, height, frames.len() as u32),
            scene_hash: fnv1a(hashed.to_string().as_bytes()),
            method,
            faults,
            seed: seed as u64,
            spp_per_pass,
            scene,
            reconstruction,
            lost_work: crate::keys::LostWork::default(),
        }
    }

    /// The run's scene settings.
    pub fn settings(&self) -> SceneSettings {
        let SceneKeys {
            scene,
            bundle_sha256: _,
            fps,
            max_depth,
            materials,
            env,
            camera_path,
            up,
            yfov,
            sampler,
            animation,
        } = self.scene.clone();
        SceneSettings {
            scene,
            frames: self.first_frame..self.first_frame + self.frames,
            fps,
            width: self.width,
            height: self.height,
            max_depth,
            materials,
            env,
            camera_path,
            up,
            yfov,
            seed: self.seed as u32,
            sampler,
            animation,
        }
    }
}

/// What changes during a run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Absolute deadline, milliseconds since the Unix epoch.
    pub deadline_unix_ms: u64,
    pub started_unix_ms: u64,
    /// Samples and results accepted, rejected and lost (flattened: the header's keys as ever; stores
    /// from before the job counts read 0 for them).
    #[serde(flatten)]
    pub accounting: gridlight_frames::Accounting,
    pub scheduler: SchedulerState,
    /// True once the run was closed after its last change; false while results may be unflushed.
    pub clean: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Header {
    pub(super) generation: u64,
    pub(super) keys: RunKeys,
    pub(super) state: RunState,
}

pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

pub(super) fn encode_slot(h: &Header) -> Vec<u8> {
    let json = serde_json::to_vec(h).expect("headers serialise");
    let mut s = vec![0u8; SLOT];
    s[..8].copy_from_slice(MAGIC);
    s[8..12].copy_from_slice(&VERSION.to_le_bytes());
    s[12..16].copy_from_slice(&(json.len() as u32).to_le_bytes());
    assert!(
        json.len() <= SLOT - 24,
        "header JSON of {} bytes does not fit its slot",
        json.len()
    );
    s[16..16 + json.len()].copy_from_slice(&json);
    let sum = fnv1a(&s[..SLOT - 8]);
    s[SLOT - 8..].copy_from_slice(&sum.to_le_bytes());
    s
}

pub(super) enum SlotRead {
    Ok(Header),
    Foreign,
    Version(u32),
    Damaged,
}

pub(super) fn decode_slot(s: &[u8]) -> SlotRead {
    if &s[..8] != MAGIC {
        return SlotRead::Foreign;
    }
    let version = u32::from_le_bytes(s[8..12].try_into().unwrap());
    let sum = u64::from_le_bytes(s[SLOT - 8..].try_into().unwrap());
    if fnv1a(&s[..SLOT - 8]) != sum {
        return SlotRead::Damaged;
    }
    if version != VERSION {
        return SlotRead::Version(version);
    }
    let len = u32::from_le_bytes(s[12..16].try_into().unwrap()) as usize;
    if len > SLOT - 24 {
        return SlotRead::Damaged;
    }
    match serde_json::from_slice(&s[16..16 + len]) {
        Ok(h) => SlotRead::Ok(h),
        Err(_) => SlotRead::Damaged,
    }
}

/// Bytes of decoded frames [`Frames`] holds at once (mean RGB and spp, 16 bytes a pixel).
pub(super) const FRAME_GROUP_BUDGET: u64 = 64 << 20;
