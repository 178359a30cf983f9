//! The scene as the kernels see it: flat triangle arrays, materials, packed textures, and per frame only
//! what changes (camera, instance transforms, punctual lights).
//!
//! A glTF asset (or the built-in Cornell box) is flattened once for a frame range by [`Scene::build`].
//! Geometry that never moves is baked into world space as mesh 0; every node under an animated node keeps
//! its object-space mesh and becomes an instance whose transform is sampled per frame. Only that changes
//! per frame, so one upload serves every frame and a batch may mix pixels of many frames.

mod anim;
pub mod camera;
mod cornell;
mod deform;
mod gltf_load;

use std::ops::Range;
use std::path::{Path, PathBuf};

use glam::{Mat4, Vec2, Vec3};

pub use camera::{Camera, CameraOverride, LookAt, Projection};
pub use gltf_load::READER_FAILED;

/// Why a scene could not be built. Every variant names the file (or `builtin:…`) and the problem.
#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    #[error("{path}: {source}")]
    Gltf {
        path: PathBuf,
        #[source]
        source: gltf::Error,
    },
    #[error("{path}: {problem}")]
    Invalid { path: PathBuf, problem: String },
    #[error("unknown built-in scene '{0}' (known: builtin:cornell)")]
    UnknownBuiltin(String),
    #[error("{0}")]
    Settings(String),
}

impl SceneError {
    pub(crate) fn invalid(path: &Path, problem: impl Into<String>) -> Self {
        SceneError::Invalid {
            path: path.to_path_buf(),
            problem: problem.into(),
        }
    }
}

// The material model and the sample sequence are run settings, defined once beside the others.
pub use gridlight_proto::settings::{Materials, Sampler};

/// Film and integrator settings: part of the scene because a sample's value depends on them.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderSettings {
    pub width: u32,
    pub height: u32,
    /// Maximum number of path segments (1 = emitters only, 2 = direct lighting).
    pub max_depth: u32,
    pub materials: Materials,
    /// Global seed of the per-pixel sample sequences.
    pub seed: u32,
    pub sampler: Sampler,
}

impl Default for RenderSettings {
    fn default() -> Self {
        RenderSettings {
            width: 320,
            height: 240,
            max_depth: 8,
            materials: Materials::Pbr,
            seed: 0,
            sampler: Sampler::OwenSobol,
        }
    }
}

/// Where a scene comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum SceneSource {
    /// `builtin:cornell`: the classic Cornell box with a 48-frame camera dolly, generated in code.
    Cornell,
    /// A `.gltf` or `.glb` file.
    File(PathBuf),
}

impl SceneSource {
    /// Parses `builtin:NAME` or a path.
    pub fn parse(s: &str) -> Result<Self, SceneError> {
        match s.strip_prefix("builtin:") {
            Some("cornell") => Ok(SceneSource::Cornell),
            Some(other) => Err(SceneError::UnknownBuiltin(other.to_owned())),
            None => Ok(SceneSource::File(PathBuf::from(s))),
        }
    }

    /// The label used in messages and hashes: `builtin:cornell` or the path.
    pub fn label(&self) -> String {
        match self {
            SceneSource::Cornell => "builtin:cornell".to_owned(),
            SceneSource::File(p) => p.display().to_string(),
        }
    }
}

/// Everything needed to build a [`Scene`].
#[derive(Clone, Debug)]
pub struct SceneSpec {
    pub source: SceneSource,
    /// Half-open range of frame numbers; frame f is evaluated at t = f / fps.
    pub frames: Range<u32>,
    pub fps: f32,
    pub camera: CameraOverride,
    /// Uniform environment radiance seen by every escaping ray.
    pub env: [f32; 3],
    /// The glTF animation played, by name or index; empty: the file's first.
    pub animation: String,
    pub settings: RenderSettings,
}

impl SceneSpec {
    pub fn new(source: SceneSource, frames: Range<u32>, settings: RenderSettings) -> Self {
        SceneSpec {
            source,
            frames,
            fps: 24.0,
            camera: CameraOverride::None,
            env: [0.0; 3],
            animation: String::new(),
            settings,
        }
    }

    /// A run's settings as the renderer takes them: the scene loaded from `source` (the settings'
    /// `scene` resolved where the caller keeps its files), seen through `camera` when it overrides the
    /// settings' camera path (a look-at for benchmarks and tests).
    pub fn from_settings(
        s: &gridlight_proto::settings::SceneSettings,
        source: SceneSource,
        look_at: Option<LookAt>,
    ) -> Self {
        let gridlight_proto::settings::SceneSettings {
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
        } = s;
        let camera = match look_at {
            Some(l) => CameraOverride::LookAt(l),
            None => CameraOverride::path(camera_path, glam::Vec3::from(*up), *yfov),
        };
        SceneSpec {
            source,
            frames: frames.clone(),
            fps: *fps,
            camera,
            env: *env,
            animation: animation.clone(),
            settings: RenderSettings {
                width: *width,
                height: *height,
                max_depth: *max_depth,
                materials: *materials,
                seed: *seed,
                sampler: *sampler,
            },
        }
    }
}

/// How alpha is interpreted (glTF `alphaMode`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum AlphaMode {
    Opaque,
    /// Texel alpha thresholded at the cutoff, then filtered: stochastic pass-through at cut-out edges.
    Mask(f32),
    /// Alpha used as a stochastic opacity, without refraction.
    Blend,
}

/// Texture addressing outside [0, 1].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wrap {
    Repeat = 0,
    Clamp = 1,
    Mirror = 2,
}

/// A texture as one material slot uses it: an image, its sampler and its UV transform.
#[derive(Clone, Debug, PartialEq)]
pub struct TexRef {
    pub image: u32,
    pub wrap_s: Wrap,
    pub wrap_t: Wrap,
    pub nearest: bool,
    /// Row-major 2×3 affine map applied to TEXCOORD_0 (KHR_texture_transform).
    pub uv_transform: [[f32; 3]; 2],
}

/// An RGBA8 image (sRGB-encoded colour, linear alpha), decoded to linear per texel in the kernels.
#[derive(Clone, Debug)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    /// One `u32` per texel, little-endian RGBA, row 0 at the top.
    pub texels: Vec<u32>,
}

/// A glTF metallic-roughness material, reduced to what the kernels read.
#[derive(Clone, Debug)]
pub struct Material {
    pub name: String,
    pub base_color: [f32; 4],
    pub base_color_tex: Option<TexRef>,
    pub metallic: f32,
    pub roughness: f32,
    /// glTF: blue = metallic, green = roughness.
    pub metallic_roughness_tex: Option<TexRef>,
    /// emissiveFactor × KHR_materials_emissive_strength.
    pub emissive: [f32; 3],
    pub emissive_tex: Option<TexRef>,
    pub alpha: AlphaMode,
    pub double_sided: bool,
}

impl Default for Material {
    /// The glTF default material: white, rough, dielectric... except that glTF's default metallic is 1,
    /// which only applies to materials that exist; a primitive without a material is white Lambert.
    fn default() -> Self {
        Material {
            name: "default".to_owned(),
            base_color: [1.0; 4],
            base_color_tex: None,
            metallic: 0.0,
            roughness: 1.0,
            metallic_roughness_tex: None,
            emissive: [0.0; 3],
            emissive_tex: None,
            alpha: AlphaMode::Opaque,
            double_sided: false,
        }
    }
}

impl Material {
    pub fn is_emissive(&self) -> bool {
        self.emissive.iter().any(|&e| e > 0.0)
    }
}

/// One triangle: three vertex indices and a material.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Triangle {
    pub v: [u32; 3],
    pub material: u32,
}

/// A range of triangles that shares one bottom-level BVH and one coordinate frame.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mesh {
    pub name: String,
    pub triangles: Range<u32>,
}

/// A placement of a mesh; its transform is sampled per frame in [`FrameState::instance_world`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Instance {
    pub mesh: u32,
    /// A deformed (skinned or morphed) node's: its own mesh in each frame of the range, already in
    /// world space (its transform is the identity). Empty for a rigid placement, whose mesh is `mesh`
    /// in every frame.
    pub frame_meshes: Vec<u32>,
}

impl Instance {
    pub fn rigid(mesh: u32) -> Instance {
        Instance {
            mesh,
            frame_meshes: Vec::new(),
        }
    }

    /// The mesh placed in the range's frame `i` (0 = its first).
    pub fn mesh_at(&self, i: usize) -> u32 {
        self.frame_meshes.get(i).copied().unwrap_or(self.mesh)
    }

    pub fn is_deformed(&self) -> bool {
        !self.frame_meshes.is_empty()
    }
}

/// KHR_lights_punctual lights, read as radiometric quantities (no 683 lm/W).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PunctualLight {
    /// Radiant intensity `color × intensity` [W/sr] at a world position.
    Point { position: Vec3, intensity: Vec3 },
    /// Irradiance `color × intensity` on a perpendicular surface; `direction` is where the light travels.
    Directional { direction: Vec3, irradiance: Vec3 },
}

/// What changes from frame to frame.
#[derive(Clone, Debug)]
pub struct FrameState {
    pub camera: Camera,
    /// World-from-object matrix of every instance (index = instance).
    pub instance_world: Vec<Mat4>,
    pub lights: Vec<PunctualLight>,
}

/// A scene flattened for one frame range, ready for [`crate::Renderer::new`].
#[derive(Clone, Debug)]
pub struct Scene {
    /// `builtin:cornell` or the file path.
    pub label: String,
    pub positions: Vec<Vec3>,
    /// Per vertex; zero where the primitive had no NORMAL (the kernels then use the geometric normal).
    pub normals: Vec<Vec3>,
    pub uvs: Vec<Vec2>,
    pub triangles: Vec<Triangle>,
    /// Mesh 0 is the static geometry, already in world space.
    pub meshes: Vec<Mesh>,
    pub instances: Vec<Instance>,
    pub materials: Vec<Material>,
    pub images: Vec<Image>,
    pub first_frame: u32,
    /// One entry per frame of the range, starting at `first_frame`.
    pub frames: Vec<FrameState>,
    /// Instance transforms at the animation's own times (t = 0 and its key times, at most
    /// [`MAX_REFERENCE_PLACEMENTS`]), never at the rendered range's: whatever is derived from the scene
    /// as a whole (bounds, light-selection weights, the automatic camera) comes from these, so it is the
    /// same whichever frame range a worker built.
    pub reference_placements: Vec<Vec<Mat4>>,
    /// The deformed meshes' world bounds at the same times (empty boxes where there are none).
    pub reference_deformed: Vec<(Vec3, Vec3)>,
    /// Bytes the range's deformed geometry takes in the scene and its upload (see
    /// [`MAX_DEFORMED_BYTES`]).
    pub deformed_bytes: u64,
    pub env: [f32; 3],
    pub settings: RenderSettings,
    /// Features seen and ignored (skins, morph targets, unsupported extensions…), each once.
    pub warnings: Vec<String>,
}

/// Sizes above which a scene is refused rather than risking the GPU or the host running out of memory.
pub const MAX_TRIANGLES: usize = 1 << 26;
pub const MAX_IMAGE_SIDE: u32 = 16384;
pub const MAX_FRAMES: u32 = 1 << 20;
/// How many of the animation's key times [`Scene::reference_placements`] samples.
pub const MAX_REFERENCE_PLACEMENTS: usize = 64;
/// Deformed geometry is held for every frame of a worker's range (a mesh and its tree per frame):
/// more than this is refused with the size it would take, rather than exhausting the host or GPU.
pub const MAX_DEFORMED_BYTES: u64 = 2 << 30;
/// Bytes a deformed vertex and triangle take per frame, host and device together (positions,
/// normals and UVs on the host, the GPU vertex; the host triangle, the GPU triangle and its info,
/// and its share of the tree's nodes).
const DEFORMED_VERTEX_BYTES: u64 = 32 + 32;
const DEFORMED_TRIANGLE_BYTES: u64 = 16 + 48 + 16 + 24;

impl Scene {
    /// Loads (or generates) the scene and flattens it for `spec.frames`.
    pub fn build(spec: &SceneSpec) -> Result<Scene, SceneError> {
        validate_spec(spec)?;
        let asset = match &spec.source {
            SceneSource::Cornell => cornell::asset(),
            SceneSource::File(path) => gltf_load::load(path)?,
        };
        asset.flatten(spec)
    }

    pub fn frame_count(&self) -> u32 {
        self.frames.len() as u32
    }

    pub fn frame_range(&self) -> Range<u32> {
        self.first_frame..self.first_frame + self.frame_count()
    }

    /// The state of absolute frame number `frame`, if it is in the range.
    pub fn frame(&self, frame: u32) -> Option<&FrameState> {
        frame
            .checked_sub(self.first_frame)
            .and_then(|i| self.frames.get(i as usize))
    }

    /// World-space bounds of the animation at its reference times (used for directional-light power and
    /// ray epsilons): a property of the scene, not of the frame range being rendered.
    pub fn world_bounds(&self) -> (Vec3, Vec3) {
        let rigid = self.bounds_of(self.reference_placements.iter().map(|p| &p[..]));
        self.with_deformed(rigid, &self.reference_deformed)
    }

    /// `rigid` (the bounds of the rigid placements) grown by the `deformed` boxes; only those when
    /// no rigid placement has triangles.
    fn with_deformed(&self, rigid: (Vec3, Vec3), deformed: &[(Vec3, Vec3)]) -> (Vec3, Vec3) {
        let rigid_empty = self
            .instances
            .iter()
            .all(|i| i.is_deformed() || self.meshes[i.mesh as usize].triangles.is_empty());
        let mut acc = (!rigid_empty).then_some(rigid);
        for &(a, b) in deformed.iter().filter(|(a, b)| a.x <= b.x) {
            acc = Some(match acc {
                None => (a, b),
                Some((lo, hi)) => (lo.min(a), hi.max(b)),
            });
        }
        acc.unwrap_or(rigid)
    }

    /// Bounds of the geometry placed by each of the given sets of instance transforms.
    fn bounds_of<'a>(&self, placements: impl Iterator<Item = &'a [Mat4]>) -> (Vec3, Vec3) {
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        let mut mesh_bounds = Vec::with_capacity(self.meshes.len());
        for m in &self.meshes {
            let (mut a, mut b) = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
            for t in &self.triangles[m.triangles.start as usize..m.triangles.end as usize] {
                for &v in &t.v {
                    a = a.min(self.positions[v as usize]);
                    b = b.max(self.positions[v as usize]);
                }
            }
            mesh_bounds.push((a, b));
        }
        for worlds in placements {
            for (inst, world) in self.instances.iter().zip(worlds) {
                if inst.is_deformed() {
                    continue; // its meshes are this range's; `reference_deformed` holds its bounds
                }
                let (a, b) = mesh_bounds[inst.mesh as usize];
                if a.x > b.x {
                    continue;
                }
                for corner in 0..8 {
                    let c = Vec3::new(
                        if corner & 1 == 0 { a.x } else { b.x },
                        if corner & 2 == 0 { a.y } else { b.y },
                        if corner & 4 == 0 { a.z } else { b.z },
                    );
                    let w = world.transform_point3(c);
                    lo = lo.min(w);
                    hi = hi.max(w);
                }
            }
        }
        if lo.x > hi.x {
            (Vec3::ZERO, Vec3::ONE)
        } else {
            (lo, hi)
        }
    }
}

fn validate_spec(spec: &SceneSpec) -> Result<(), SceneError> {
    let s = &spec.settings;
    let bad = |m: String| Err(SceneError::Settings(m));
    if spec.frames.is_empty() {
        return bad(format!(
            "frame range {}..{} is empty",
            spec.frames.start, spec.frames.end
        ));
    }
    if spec.frames.end - spec.frames.start > MAX_FRAMES {
        return bad(format!(
            "{} frames is more than the {MAX_FRAMES} supported",
            spec.frames.len()
        ));
    }
    if !(spec.fps.is_finite() && spec.fps > 0.0) {
        return bad(format!("fps must be a positive number, got {}", spec.fps));
    }
    if s.width == 0 || s.height == 0 || s.width > 1 << 15 || s.height > 1 << 15 {
        return bad(format!(
            "image size {}x{} must be between 1 and 32768 on each side",
            s.width, s.height
        ));
    }
    if s.max_depth == 0 || s.max_depth > 64 {
        return bad(format!(
            "max depth {} must be between 1 and 64",
            s.max_depth
        ));
    }
    if spec.env.iter().any(|c| !c.is_finite() || *c < 0.0) {
        return bad(format!(
            "environment radiance {:?} must be finite and non-negative",
            spec.env
        ));
    }
    Ok(())
}

/// t = 0 and the channels' key times (t ≥ 0), in order, thinned evenly to at most
/// [`MAX_REFERENCE_PLACEMENTS`]; the first is always 0.
fn reference_times(channels: &[anim::Channel], weights: &[anim::WeightChannel]) -> Vec<f32> {
    let mut times: Vec<f32> = channels
        .iter()
        .flat_map(|c| c.times.iter().copied())
        .chain(weights.iter().flat_map(|c| c.times.iter().copied()))
        .filter(|t| t.is_finite() && *t > 0.0)
        .collect();
    times.push(0.0);
    times.sort_by(f32::total_cmp);
    times.dedup();
    if times.len() > MAX_REFERENCE_PLACEMENTS {
        let n = times.len() - 1;
        let k = MAX_REFERENCE_PLACEMENTS - 1;
        times = (0..=k).map(|i| times[i * n / k]).collect();
    }
    times
}

/// Unflattened asset: a node tree with local transforms, animations and primitives in object space.
#[derive(Debug, Default)]
pub(crate) struct Asset {
    pub path: PathBuf,
    pub nodes: Vec<Node>,
    pub roots: Vec<usize>,
    /// Per glTF mesh, its triangle primitives.
    pub meshes: Vec<Vec<Primitive>>,
    pub materials: Vec<Material>,
    pub images: Vec<Image>,
    pub lights: Vec<LightDef>,
    /// Per glTF mesh: its default morph target weights (empty when it gives none).
    pub mesh_weights: Vec<Vec<f32>>,
    pub skins: Vec<deform::Skin>,
    /// Every animation of the file; [`Asset::play`] picks the one rendered.
    pub animations: Vec<anim::Animation>,
    /// The node channels and morph weight channels of the animation played.
    pub channels: Vec<anim::Channel>,
    pub weight_channels: Vec<anim::WeightChannel>,
    pub warnings: Vec<String>,
}

#[derive(Debug, Clone)]
pub(crate) struct Node {
    pub local: anim::Local,
    pub children: Vec<usize>,
    pub mesh: Option<usize>,
    pub camera: Option<Projection>,
    pub light: Option<usize>,
    pub skin: Option<usize>,
    /// Morph target weights of this node's mesh (instead of the mesh's own defaults).
    pub weights: Option<Vec<f32>>,
}

#[derive(Debug, Clone)]
pub(crate) struct Primitive {
    pub positions: Vec<Vec3>,
    pub normals: Option<Vec<Vec3>>,
    pub uvs: Option<Vec<Vec2>>,
    pub indices: Vec<[u32; 3]>,
    pub material: u32,
    pub skin: Option<deform::SkinWeights>,
    pub targets: Vec<deform::MorphTarget>,
}

#[derive(Debug, Clone, Copy)]
pub(crate) enum LightDef {
    Point(Vec3),
    Directional(Vec3),
}

impl Asset {
    pub(crate) fn warn(&mut self, msg: impl Into<String>) {
        let msg = msg.into();
        if !self.warnings.contains(&msg) {
            self.warnings.push(msg);
        }
    }

    /// Nodes in depth-first order from the roots, with their parents (the glTF traversal order).
    fn traversal(&self) -> Vec<(usize, Option<usize>)> {
        let mut out = Vec::new();
        let mut stack: Vec<(usize, Option<usize>)> =
            self.roots.iter().rev().map(|&r| (r, None)).collect();
        let mut seen = vec![false; self.nodes.len()];
        while let Some((n, parent)) = stack.pop() {
            if std::mem::replace(&mut seen[n], true) {
                continue; // a node reachable twice would be a cycle or a DAG; glTF forbids both
            }
            out.push((n, parent));
            for &c in self.nodes[n].children.iter().rev() {
                stack.push((c, Some(n)));
            }
        }
        out
    }

    fn world_matrices(&self, order: &[(usize, Option<usize>)], t: f32) -> Vec<Mat4> {
        let locals = anim::evaluate(&self.nodes, &self.channels, t);
        let mut world = vec![Mat4::IDENTITY; self.nodes.len()];
        for &(n, parent) in order {
            world[n] = parent.map_or(Mat4::IDENTITY, |p| world[p]) * locals[n];
        }
        world
    }

    fn flatten(mut self, spec: &SceneSpec) -> Result<Scene, SceneError> {
        self.play(&spec.animation)?;
        let order = self.traversal();
        let deformed = self.deformed_nodes(&order)?;
        // A node moves if it or an ancestor is animated; its meshes become instances.
        let animated: Vec<bool> = {
            let mut a = vec![false; self.nodes.len()];
            for c in &self.channels {
                a[c.node] = true;
            }
            for &(n, parent) in &order {
                if let Some(p) = parent {
                    a[n] |= a[p];
                }
            }
            a
        };
        // Static nodes never move, so any time places them; t = 0 is the animation's own origin.
        let world0 = self.world_matrices(&order, 0.0);

        let mut scene = Scene {
            label: spec.source.label(),
            positions: Vec::new(),
            normals: Vec::new(),
            uvs: Vec::new(),
            triangles: Vec::new(),
            meshes: vec![Mesh {
                name: "static".into(),
                triangles: 0..0,
            }],
            instances: vec![Instance::rigid(0)],
            materials: std::mem::take(&mut self.materials),
            images: std::mem::take(&mut self.images),
            first_frame: spec.frames.start,
            frames: Vec::new(),
            reference_placements: Vec::new(),
            reference_deformed: Vec::new(),
            deformed_bytes: 0,
            env: spec.env,
            settings: spec.settings.clone(),
            warnings: Vec::new(),
        };
        let default_material = scene.materials.len() as u32;
        scene.materials.push(Material::default());

        // Static geometry first (baked to world space), then one mesh per animated glTF mesh.
        for &(n, _) in &order {
            if let (Some(m), false, false) = (self.nodes[n].mesh, animated[n], deformed[n]) {
                self.append_mesh(&mut scene, m, world0[n], default_material);
            }
        }
        scene.meshes[0].triangles = 0..scene.triangles.len() as u32;
        let mut dynamic_nodes = Vec::new();
        let mut mesh_of_gltf_mesh = std::collections::HashMap::new();
        for &(n, _) in &order {
            if let (Some(m), true, false) = (self.nodes[n].mesh, animated[n], deformed[n]) {
                let mesh = *mesh_of_gltf_mesh.entry(m).or_insert_with(|| {
                    let start = scene.triangles.len() as u32;
                    self.append_mesh(&mut scene, m, Mat4::IDENTITY, default_material);
                    scene.meshes.push(Mesh {
                        name: format!("mesh {m}"),
                        triangles: start..scene.triangles.len() as u32,
                    });
                    scene.meshes.len() as u32 - 1
                });
                scene.instances.push(Instance::rigid(mesh));
                dynamic_nodes.push(n);
            }
        }
        // Deformed nodes: one instance each, placed by the identity, whose mesh is the frame's own.
        let deformed_nodes: Vec<usize> = order
            .iter()
            .map(|&(n, _)| n)
            .filter(|&n| deformed[n])
            .collect();
        let first_deformed = scene.instances.len();
        let per_frame: (u64, u64) = deformed_nodes.iter().fold((0, 0), |(v, t), &n| {
            let prims = &self.meshes[self.nodes[n].mesh.expect("a deformed node has a mesh")];
            (
                v + prims.iter().map(|p| p.positions.len() as u64).sum::<u64>(),
                t + prims.iter().map(|p| p.indices.len() as u64).sum::<u64>(),
            )
        });
        let frames = spec.frames.len() as u64;
        scene.deformed_bytes =
            frames * (per_frame.0 * DEFORMED_VERTEX_BYTES + per_frame.1 * DEFORMED_TRIANGLE_BYTES);
        if scene.deformed_bytes > MAX_DEFORMED_BYTES {
            return Err(SceneError::invalid(
                &self.path,
                format!(
                    "the skinned and morphed meshes take {:.1} GiB over {frames} frames ({} \
                     triangles a frame), more than the {} GiB a worker holds: render fewer \
                     frames per worker (--frames)",
                    scene.deformed_bytes as f64 / (1u64 << 30) as f64,
                    per_frame.1,
                    MAX_DEFORMED_BYTES >> 30
                ),
            ));
        }
        if deformed_nodes.is_empty() && scene.triangles.is_empty() {
            return Err(SceneError::invalid(
                &self.path,
                "the scene has no (non-degenerate) triangles to render",
            ));
        }

        let camera_node = order
            .iter()
            .map(|&(n, _)| n)
            .find(|&n| self.nodes[n].camera.is_some());
        let placement = |world: &[Mat4]| -> Vec<Mat4> {
            std::iter::once(Mat4::IDENTITY)
                .chain(dynamic_nodes.iter().map(|&n| world[n]))
                .chain(deformed_nodes.iter().map(|_| Mat4::IDENTITY))
                .collect()
        };
        for _ in &deformed_nodes {
            // Its meshes come with the frames below.
            scene.instances.push(Instance::rigid(0));
        }
        for t in reference_times(&self.channels, &self.weight_channels) {
            let world = self.world_matrices(&order, t);
            scene.reference_placements.push(placement(&world));
            let mut b = (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY));
            for &n in &deformed_nodes {
                for (p, _, _) in self.deformed_primitives(n, &world, t) {
                    for v in p {
                        if !v.is_finite() {
                            return Err(SceneError::invalid(
                                &self.path,
                                format!(
                                    "node {n}: its pose at {t} s moves vertices to non-finite positions"
                                ),
                            ));
                        }
                        b = (b.0.min(v), b.1.max(v));
                    }
                }
            }
            scene.reference_deformed.push(b);
        }
        let rigid0 = scene.bounds_of(std::iter::once(&scene.reference_placements[0][..]));
        let (lo, hi) = scene.with_deformed(rigid0, &scene.reference_deformed[..1]);
        let auto = camera::auto_camera(lo, hi);
        if camera_node.is_none() && matches!(spec.camera, CameraOverride::None) {
            self.warn(format!(
                "no camera in the scene: automatic camera at {:?} looking along -Z (use --lookat to choose)",
                auto.world.w_axis.truncate()
            ));
        }
        let count = spec.frames.len() as u32;
        for (i, frame) in spec.frames.clone().enumerate() {
            let world = if self.channels.is_empty() {
                world0.clone()
            } else {
                self.world_matrices(&order, frame as f32 / spec.fps)
            };
            let file_camera = camera_node.map(|n| Camera {
                world: camera::rigid_part(world[n]),
                projection: self.nodes[n].camera.unwrap(),
            });
            let camera = spec
                .camera
                .camera_at(i as u32, count)
                .map_err(SceneError::Settings)?
                .or(file_camera)
                .unwrap_or(auto);
            let mut instance_world = vec![Mat4::IDENTITY];
            instance_world.extend(dynamic_nodes.iter().map(|&n| world[n]));
            for (k, &n) in deformed_nodes.iter().enumerate() {
                let t = frame as f32 / spec.fps;
                let mesh = self.append_deformed(&mut scene, n, &world, t, default_material)?;
                scene.instances[first_deformed + k].frame_meshes.push(mesh);
                instance_world.push(Mat4::IDENTITY);
            }
            let lights = order
                .iter()
                .filter_map(|&(n, _)| {
                    let def = self.lights[self.nodes[n].light?];
                    let frame = camera::rigid_part(world[n]);
                    Some(match def {
                        LightDef::Point(i) => PunctualLight::Point {
                            position: frame.w_axis.truncate(),
                            intensity: i,
                        },
                        LightDef::Directional(e) => PunctualLight::Directional {
                            direction: -frame.z_axis.truncate(),
                            irradiance: e,
                        },
                    })
                })
                .collect();
            scene.frames.push(FrameState {
                camera,
                instance_world,
                lights,
            });
        }
        for inst in &mut scene.instances[first_deformed..] {
            inst.mesh = inst.frame_meshes[0];
        }
        if scene.triangles.is_empty() {
            return Err(SceneError::invalid(
                &self.path,
                "the scene has no (non-degenerate) triangles to render",
            ));
        }
        if scene.triangles.len() > MAX_TRIANGLES {
            return Err(SceneError::invalid(
                &self.path,
                format!(
                    "{} triangles is more than the {MAX_TRIANGLES} supported",
                    scene.triangles.len()
                ),
            ));
        }
        scene.warnings = self.warnings;
        Ok(scene)
    }

    /// Keeps the channels of the animation `which` names (by name, else by index; empty: the first)
    /// and drops the others.
    fn play(&mut self, which: &str) -> Result<(), SceneError> {
        let names = || {
            let n: Vec<String> = self
                .animations
                .iter()
                .enumerate()
                .map(|(i, a)| match &a.name {
                    Some(name) => format!("{i} '{name}'"),
                    None => i.to_string(),
                })
                .collect();
            if n.is_empty() {
                "none".to_owned()
            } else {
                n.join(", ")
            }
        };
        let pick = if which.is_empty() {
            (!self.animations.is_empty()).then_some(0)
        } else if let Some(i) = self
            .animations
            .iter()
            .position(|a| a.name.as_deref() == Some(which))
        {
            Some(i)
        } else {
            match which.parse::<usize>() {
                Ok(i) if i < self.animations.len() => Some(i),
                _ => {
                    return Err(SceneError::Settings(format!(
                        "--animation {which}: {} has no such animation (it has: {})",
                        self.path.display(),
                        names()
                    )));
                }
            }
        };
        if let Some(i) = pick {
            let a = std::mem::take(&mut self.animations[i]);
            self.channels = a.channels;
            self.weight_channels = a.weights;
        }
        Ok(())
    }

    /// Which nodes draw a deformed mesh (skinned, or with morph targets), checked against their skin
    /// and weights: every problem an error naming the node, never a silent wrong shape.
    fn deformed_nodes(
        &mut self,
        order: &[(usize, Option<usize>)],
    ) -> Result<Vec<bool>, SceneError> {
        let mut out = vec![false; self.nodes.len()];
        let bad =
            |n: usize, what: String| SceneError::invalid(&self.path, format!("node {n}: {what}"));
        let mut unskinned_joints = false;
        for &(n, _) in order {
            let node = &self.nodes[n];
            let Some(m) = node.mesh else { continue };
            let prims = &self.meshes[m];
            let targets = prims.first().map_or(0, |p| p.targets.len());
            if prims.iter().any(|p| p.targets.len() != targets) {
                return Err(bad(
                    n,
                    format!("the primitives of mesh {m} have different numbers of morph targets"),
                ));
            }
            let counts = [
                (
                    "the mesh's",
                    self.mesh_weights.get(m).filter(|w| !w.is_empty()),
                ),
                ("the node's", node.weights.as_ref()),
            ];
            for (whose, w) in counts {
                if let Some(w) = w
                    && w.len() != targets
                {
                    return Err(bad(
                        n,
                        format!("{whose} {} morph weights for {targets} targets", w.len()),
                    ));
                }
            }
            if let Some(c) = self
                .weight_channels
                .iter()
                .find(|c| c.node == n && c.targets != targets)
            {
                return Err(bad(
                    n,
                    format!(
                        "its animated weights have {} a key for {targets} targets",
                        c.targets
                    ),
                ));
            }
            match node.skin {
                Some(s) => {
                    let Some(skin) = self.skins.get(s) else {
                        return Err(bad(n, format!("skin {s} does not exist")));
                    };
                    for (pi, p) in prims.iter().enumerate() {
                        let Some(sw) = &p.skin else {
                            return Err(bad(
                                n,
                                format!(
                                    "skinned, but mesh {m} primitive {pi} has no JOINTS_0/WEIGHTS_0"
                                ),
                            ));
                        };
                        if let Some(j) = sw
                            .joints
                            .iter()
                            .flatten()
                            .find(|&&j| j as usize >= skin.joints.len())
                        {
                            return Err(bad(
                                n,
                                format!(
                                    "mesh {m} primitive {pi} names joint {j}; skin {s} has {}",
                                    skin.joints.len()
                                ),
                            ));
                        }
                    }
                    if skin.joints.iter().any(|&j| j >= self.nodes.len()) {
                        return Err(bad(n, format!("skin {s} names a node that does not exist")));
                    }
                }
                None => unskinned_joints |= prims.iter().any(|p| p.skin.is_some()),
            }
            out[n] = node.skin.is_some() || targets > 0;
            let material = |p: &Primitive| self.materials.get(p.material as usize);
            if out[n]
                && prims
                    .iter()
                    .any(|p| material(p).is_some_and(Material::is_emissive))
            {
                return Err(bad(
                    n,
                    "emissive materials on a skinned or morphed mesh are not supported (its \
                     emission could not be sampled as a light)"
                        .into(),
                ));
            }
            // The stochastic alpha test hashes a triangle's index in the scene's arrays, and a
            // deformed frame's triangles sit at an offset that depends on the range built: its
            // cut-outs would move with the range (the invariant).
            if out[n]
                && prims
                    .iter()
                    .any(|p| material(p).is_some_and(|m| m.alpha != AlphaMode::Opaque))
            {
                return Err(bad(
                    n,
                    "alpha-masked or blended materials on a skinned or morphed mesh are not \
                     supported (its cut-outs would depend on the frames a worker renders)"
                        .into(),
                ));
            }
        }
        // Joints are placed by the scene's node tree: one outside it has no world matrix.
        let mut in_scene = vec![false; self.nodes.len()];
        for &(n, _) in order {
            in_scene[n] = true;
        }
        for &(n, _) in order {
            if let Some(s) = self.nodes[n].skin.filter(|_| out[n])
                && let Some(&j) = self.skins[s].joints.iter().find(|&&j| !in_scene[j])
            {
                return Err(bad(
                    n,
                    format!("skin {s}'s joint node {j} is not in the scene's node tree"),
                ));
            }
        }
        if unskinned_joints {
            self.warn(
                "JOINTS_0/WEIGHTS_0 on meshes of nodes without a skin ignored (drawn rigidly)",
            );
        }
        Ok(out)
    }

    /// Morph weights of node `n`'s mesh `m` at `t`: its animated weights, else the node's, else the
    /// mesh's defaults, else none.
    fn morph_weights(&self, n: usize, m: usize, t: f32) -> Vec<f32> {
        if let Some(c) = self.weight_channels.iter().rev().find(|c| c.node == n) {
            return c.sample(t);
        }
        self.nodes[n]
            .weights
            .clone()
            .unwrap_or_else(|| self.mesh_weights.get(m).cloned().unwrap_or_default())
    }

    /// Node `n`'s primitives at `t` in world space, given the nodes' `world` matrices at `t`: per
    /// primitive, positions, normals (where it has them) and whether the winding flips.
    fn deformed_primitives(
        &self,
        n: usize,
        world: &[Mat4],
        t: f32,
    ) -> Vec<(Vec<Vec3>, Option<Vec<Vec3>>, bool)> {
        let node = &self.nodes[n];
        let m = node.mesh.expect("a deformed node has a mesh");
        let weights = self.morph_weights(n, m, t);
        let joints = node
            .skin
            .map(|s| deform::joint_matrices(&self.skins[s], world));
        self.meshes[m]
            .iter()
            .map(|p| {
                let pos = deform::morphed(
                    &p.positions,
                    p.targets.iter().map(|t| t.positions.as_deref()),
                    &weights,
                );
                let nor = p.normals.as_ref().map(|base| {
                    deform::morphed(
                        base,
                        p.targets.iter().map(|t| t.normals.as_deref()),
                        &weights,
                    )
                });
                match (&joints, &p.skin) {
                    (Some(j), Some(sw)) => {
                        let (pos, nor) = deform::skinned(&pos, nor.as_deref(), sw, j);
                        (pos, nor, false)
                    }
                    _ => {
                        let w = world[n];
                        let nm = glam::Mat3::from_mat4(w).inverse().transpose();
                        (
                            pos.iter().map(|&v| w.transform_point3(v)).collect(),
                            nor.map(|ns| ns.iter().map(|&v| nm * v).collect()),
                            w.determinant() < 0.0,
                        )
                    }
                }
            })
            .collect()
    }

    /// Appends node `n`'s mesh as deformed at `t` (world space) as a mesh of its own; its index.
    fn append_deformed(
        &self,
        scene: &mut Scene,
        n: usize,
        world: &[Mat4],
        t: f32,
        default_material: u32,
    ) -> Result<u32, SceneError> {
        let start = scene.triangles.len() as u32;
        let m = self.nodes[n].mesh.expect("a deformed node has a mesh");
        for (p, (pos, nor, mirrored)) in self.meshes[m]
            .iter()
            .zip(self.deformed_primitives(n, world, t))
        {
            if pos.iter().any(|v| !v.is_finite()) {
                return Err(SceneError::invalid(
                    &self.path,
                    format!("node {n}: its pose at {t} s moves vertices to non-finite positions"),
                ));
            }
            let base = scene.positions.len() as u32;
            let count = pos.len();
            scene.positions.extend(pos);
            match nor {
                Some(ns) => scene
                    .normals
                    .extend(ns.into_iter().map(Vec3::normalize_or_zero)),
                None => scene.normals.extend(std::iter::repeat_n(Vec3::ZERO, count)),
            }
            match &p.uvs {
                Some(uv) => scene.uvs.extend_from_slice(uv),
                None => scene.uvs.extend(std::iter::repeat_n(Vec2::ZERO, count)),
            }
            let material = self.material_of(scene, p, default_material);
            for &[a, b, c] in &p.indices {
                let v = if mirrored { [a, c, b] } else { [a, b, c] };
                let [pa, pb, pc] = v.map(|i| scene.positions[(base + i) as usize]);
                if (pb - pa).cross(pc - pa).length_squared() == 0.0 {
                    continue; // closed in this pose (no normal to shade it by); never hit
                }
                scene.triangles.push(Triangle {
                    v: v.map(|i| base + i),
                    material,
                });
            }
        }
        scene.meshes.push(Mesh {
            name: format!("node {n} at {t} s"),
            triangles: start..scene.triangles.len() as u32,
        });
        Ok(scene.meshes.len() as u32 - 1)
    }

    fn material_of(&self, scene: &Scene, p: &Primitive, default_material: u32) -> u32 {
        if (p.material as usize) < scene.materials.len() - 1 {
            p.material
        } else {
            default_material
        }
    }

    /// Appends every primitive of glTF mesh `m`, transformed by `world`, to the scene arrays.
    fn append_mesh(&self, scene: &mut Scene, m: usize, world: Mat4, default_material: u32) {
        let normal_matrix = glam::Mat3::from_mat4(world).inverse().transpose();
        // A mirroring transform flips the winding, and glTF says front faces follow the determinant.
        let mirrored = world.determinant() < 0.0;
        for p in &self.meshes[m] {
            let base = scene.positions.len() as u32;
            scene
                .positions
                .extend(p.positions.iter().map(|&v| world.transform_point3(v)));
            match &p.normals {
                Some(n) => scene
                    .normals
                    .extend(n.iter().map(|&v| (normal_matrix * v).normalize_or_zero())),
                None => scene
                    .normals
                    .extend(std::iter::repeat_n(Vec3::ZERO, p.positions.len())),
            }
            match &p.uvs {
                Some(uv) => scene.uvs.extend_from_slice(uv),
                None => scene
                    .uvs
                    .extend(std::iter::repeat_n(Vec2::ZERO, p.positions.len())),
            }
            let material = self.material_of(scene, p, default_material);
            // A deformable primitive kept its flat triangles at load; drawn rigidly, they stay flat.
            let deformable = p.skin.is_some() || !p.targets.is_empty();
            for &[a, b, c] in &p.indices {
                let v = if mirrored { [a, c, b] } else { [a, b, c] };
                if deformable {
                    let [pa, pb, pc] = v.map(|i| scene.positions[(base + i) as usize]);
                    if (pb - pa).cross(pc - pa).length_squared() == 0.0 {
                        continue;
                    }
                }
                scene.triangles.push(Triangle {
                    v: v.map(|i| base + i),
                    material,
                });
            }
        }
    }
}
