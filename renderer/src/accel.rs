//! The ray-query traversal's acceleration structures: the driver (or the hardware) traces, through
//! `VK_KHR_ray_query` as wgpu exposes it (`Features::EXPERIMENTAL_RAY_QUERY`).
//!
//! - [`RqPlan`] (pure, host-side): what goes into the structures. Each mesh becomes one BLAS of up to
//!   two geometries — its opaque triangles (committed by the traversal itself) and its alpha-tested
//!   ones (each candidate confirmed by the shader's opacity test, the software path's own
//!   `alpha_passes`). Each instance becomes TLAS entries, one per run of frames with the same placement.
//! - [`RayQueryScene`]: the plan built on a device — the BLASes, one TLAS and the two lookup arrays the
//!   WGSL reads (`rq_instances`, `rq_tris`).
//!
//! Why one TLAS for the whole frame range rather than one per frame: a wave holds paths from many
//! frames (an MQS job samples the whole volume), and WGSL cannot pick an acceleration structure per
//! lane. So every placement of the range is in one TLAS, tagged with the frames it holds; an instance
//! placed the same in every frame (every instance of a static scene) is one opaque entry, and an
//! entry that holds only some frames is traced through non-opaque geometry whose candidates the shader
//! skips when the ray's frame is not theirs. A moving instance therefore costs overlapping copies
//! along its path: the price of serving every frame in one dispatch.

use crate::layout::{GpuRqInstance, TRI_ALPHA};
use crate::scene::Scene;
use crate::upload::SceneArrays;

/// One geometry of a mesh's BLAS: triangles `start .. start + count` of [`RqPlan::tris`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanGeometry {
    pub start: u32,
    pub count: u32,
    /// Its triangles need the opacity test (the material has alpha).
    pub alpha: bool,
}

/// A TLAS entry: instance `instance` as placed in frames `frames` (indices into the scene's range).
#[derive(Clone, Debug, PartialEq)]
pub struct PlanEntry {
    pub instance: u32,
    pub mesh: u32,
    pub frames: std::ops::RangeInclusive<u32>,
    /// World from object, 3×4 row-major (the layout both wgpu's `TlasInstance` and `Instance` use).
    pub transform: [f32; 12],
}

impl PlanEntry {
    /// Whether the entry serves every frame of a range of `frame_count` (then its opaque geometry is
    /// committed without the shader).
    pub fn all_frames(&self, frame_count: u32) -> bool {
        *self.frames.start() == 0 && *self.frames.end() + 1 == frame_count
    }
}

/// What the acceleration structures of a scene hold, before any device is involved.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RqPlan {
    /// Triangle indices (the software path's leaf order, `SceneArrays::tris`), mesh by mesh, each
    /// mesh's opaque triangles first: the BLAS primitive order. `rq_tris` in the WGSL.
    pub tris: Vec<u32>,
    /// Per mesh: its geometries (none for a mesh without triangles).
    pub geometries: Vec<Vec<PlanGeometry>>,
    pub entries: Vec<PlanEntry>,
    pub frame_count: u32,
}

impl RqPlan {
    pub fn new(scene: &Scene, arrays: &SceneArrays) -> RqPlan {
        let mut plan = RqPlan {
            frame_count: scene.frames.len() as u32,
            ..RqPlan::default()
        };
        for mesh in &scene.meshes {
            let range = mesh.triangles.clone();
            let is_alpha = |k: &u32| arrays.tris[*k as usize].flags & TRI_ALPHA != 0;
            let (alpha, opaque): (Vec<u32>, Vec<u32>) = range.partition(is_alpha);
            let mut geos = Vec::new();
            for (tris, alpha) in [(opaque, false), (alpha, true)] {
                if !tris.is_empty() {
                    geos.push(PlanGeometry {
                        start: plan.tris.len() as u32,
                        count: tris.len() as u32,
                        alpha,
                    });
                    plan.tris.extend(tris);
                }
            }
            plan.geometries.push(geos);
        }
        for (i, inst) in scene.instances.iter().enumerate() {
            if plan.geometries[inst.mesh as usize].is_empty() {
                continue;
            }
            // Runs of frames with one transform and one mesh share an entry (a deformed instance's
            // mesh is each frame's own).
            let mut f = 0usize;
            while f < scene.frames.len() {
                let world = scene.frames[f].instance_world[i];
                let mesh = inst.mesh_at(f);
                let mut end = f;
                while end + 1 < scene.frames.len()
                    && scene.frames[end + 1].instance_world[i] == world
                    && inst.mesh_at(end + 1) == mesh
                {
                    end += 1;
                }
                let t = world.transpose();
                let mut transform = [0.0f32; 12];
                transform[0..4].copy_from_slice(&t.x_axis.to_array());
                transform[4..8].copy_from_slice(&t.y_axis.to_array());
                transform[8..12].copy_from_slice(&t.z_axis.to_array());
                plan.entries.push(PlanEntry {
                    instance: i as u32,
                    mesh,
                    frames: f as u32..=end as u32,
                    transform,
                });
                f = end + 1;
            }
        }
        plan
    }

    /// Per mesh, which BLAS variants its entries need: [opaque where it may be (an entry serving every
    /// frame), every geometry non-opaque (an entry holding some frames only, whose candidates the
    /// shader must see to check their frame)]. One pass over the entries.
    fn variants(&self) -> Vec<[bool; 2]> {
        let mut v = vec![[false; 2]; self.geometries.len()];
        for e in &self.entries {
            v[e.mesh as usize][!e.all_frames(self.frame_count) as usize] = true;
        }
        v
    }

    /// The shader's record of each TLAS entry (`rq_instances`, indexed by the entry's custom index).
    pub fn gpu_instances(&self) -> Vec<GpuRqInstance> {
        self.entries
            .iter()
            .map(|e| {
                let geos = &self.geometries[e.mesh as usize];
                let start = |g: usize| geos.get(g).map_or(0, |x| x.start);
                let alpha_geos = geos
                    .iter()
                    .enumerate()
                    .map(|(g, x)| (x.alpha as u32) << g)
                    .fold(0, |a, b| a | b);
                GpuRqInstance {
                    instance: e.instance,
                    frame_lo: *e.frames.start(),
                    frame_hi: *e.frames.end(),
                    alpha_geos,
                    geo0: start(0),
                    geo1: start(1),
                    pad0: 0,
                    pad1: 0,
                }
            })
            .collect()
    }
}

/// Why the acceleration structures could not be built.
#[derive(Debug, thiserror::Error)]
pub enum AccelError {
    #[error(
        "the device has no ray queries (wgpu's EXPERIMENTAL_RAY_QUERY); use --traversal software"
    )]
    NoRayQuery,
    #[error(
        "the scene needs {need} {what} but the device allows at most {limit}; use --traversal software"
    )]
    Limit {
        what: &'static str,
        need: u64,
        limit: u64,
    },
    #[error("building the acceleration structures failed: {0}")]
    Build(String),
}

/// A scene's acceleration structures on a device, with the lookup arrays the WGSL reads.
pub struct RayQueryScene {
    pub tlas: wgpu::Tlas,
    pub instances: wgpu::Buffer,
    pub tris: wgpu::Buffer,
    /// The BLASes and their vertex buffer, kept alive with the TLAS.
    _blas: Vec<wgpu::Blas>,
    _vertices: wgpu::Buffer,
}

impl std::fmt::Debug for RayQueryScene {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RayQueryScene").finish_non_exhaustive()
    }
}

impl RayQueryScene {
    /// Builds the plan's BLASes and TLAS on the device (one submission, waited for).
    pub fn build(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        plan: &RqPlan,
        arrays: &SceneArrays,
    ) -> Result<RayQueryScene, AccelError> {
        use wgpu::util::DeviceExt;
        if !device
            .features()
            .contains(wgpu::Features::EXPERIMENTAL_RAY_QUERY)
        {
            return Err(AccelError::NoRayQuery);
        }
        let limits = device.limits();
        let check = |what: &'static str, need: u64, limit: u32| {
            if need > limit as u64 {
                Err(AccelError::Limit {
                    what,
                    need,
                    limit: limit as u64,
                })
            } else {
                Ok(())
            }
        };
        check(
            "TLAS instances",
            plan.entries.len() as u64,
            limits.max_tlas_instance_count,
        )?;
        // Custom indices are 24 bits.
        check("TLAS instances", plan.entries.len() as u64, (1 << 24) - 1)?;
        for geos in &plan.geometries {
            let prims: u64 = geos.iter().map(|g| g.count as u64).sum();
            check(
                "triangles in one mesh",
                prims,
                limits.max_blas_primitive_count,
            )?;
            check(
                "geometries in one mesh",
                geos.len() as u64,
                limits.max_blas_geometry_count,
            )?;
        }
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        // Three vertices per triangle in BLAS order, from the scene's own positions (not v0 + e1: the
        // same corners the software path's edges were taken from).
        let mut verts: Vec<[f32; 3]> = Vec::with_capacity(plan.tris.len() * 3);
        for &k in &plan.tris {
            for v in arrays.tri_info[k as usize].v {
                verts.push(arrays.vertices[v as usize].p);
            }
        }
        if verts.is_empty() {
            verts.push([0.0; 3]);
        }
        let vertices = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("ray-query vertices"),
            contents: bytemuck::cast_slice(&verts),
            usage: wgpu::BufferUsages::BLAS_INPUT,
        });
        let sizes_of = |geos: &[PlanGeometry],
                        opaque: bool|
         -> Vec<wgpu::BlasTriangleGeometrySizeDescriptor> {
            geos.iter()
                .map(|g| wgpu::BlasTriangleGeometrySizeDescriptor {
                    vertex_format: wgpu::VertexFormat::Float32x3,
                    vertex_count: 3 * g.count,
                    index_format: None,
                    index_count: None,
                    flags: if opaque && !g.alpha {
                        wgpu::AccelerationStructureGeometryFlags::OPAQUE
                    } else {
                        wgpu::AccelerationStructureGeometryFlags::empty()
                    },
                })
                .collect()
        };
        // Per mesh and variant (opaque where it may be, or all geometry non-opaque): its BLAS.
        let mut blas_of: Vec<[Option<usize>; 2]> = vec![[None, None]; plan.geometries.len()];
        let mut blases: Vec<(
            wgpu::Blas,
            Vec<wgpu::BlasTriangleGeometrySizeDescriptor>,
            usize,
        )> = Vec::new();
        let variants = plan.variants();
        for (m, geos) in plan.geometries.iter().enumerate() {
            if geos.is_empty() {
                continue;
            }
            for (variant, &wanted) in variants[m].iter().enumerate() {
                if !wanted {
                    continue;
                }
                let sizes = sizes_of(geos, variant == 0);
                let blas = device.create_blas(
                    &wgpu::CreateBlasDescriptor {
                        label: Some("mesh BLAS"),
                        flags: wgpu::AccelerationStructureFlags::PREFER_FAST_TRACE,
                        update_mode: wgpu::AccelerationStructureUpdateMode::Build,
                    },
                    wgpu::BlasGeometrySizeDescriptors::Triangles {
                        descriptors: sizes.clone(),
                    },
                );
                blas_of[m][variant] = Some(blases.len());
                blases.push((blas, sizes, m));
            }
        }
        let mut tlas = device.create_tlas(&wgpu::CreateTlasDescriptor {
            label: Some("scene TLAS"),
            max_instances: plan.entries.len().max(1) as u32,
            flags: wgpu::AccelerationStructureFlags::PREFER_FAST_TRACE,
            update_mode: wgpu::AccelerationStructureUpdateMode::Build,
        });
        for (i, e) in plan.entries.iter().enumerate() {
            let variant = if e.all_frames(plan.frame_count) { 0 } else { 1 };
            let b = blas_of[e.mesh as usize][variant].expect("a BLAS for every placed variant");
            tlas[i] = Some(wgpu::TlasInstance::new(
                &blases[b].0,
                e.transform,
                i as u32,
                0xff,
            ));
        }
        let entries: Vec<wgpu::BlasBuildEntry> = blases
            .iter()
            .map(|(blas, sizes, m)| wgpu::BlasBuildEntry {
                blas,
                geometry: wgpu::BlasGeometries::TriangleGeometries(
                    plan.geometries[*m]
                        .iter()
                        .zip(sizes)
                        .map(|(g, size)| wgpu::BlasTriangleGeometry {
                            size,
                            vertex_buffer: &vertices,
                            first_vertex: 3 * g.start,
                            vertex_stride: 12,
                            index_buffer: None,
                            first_index: None,
                            transform_buffer: None,
                            transform_buffer_offset: None,
                        })
                        .collect(),
                ),
            })
            .collect();
        let mut enc = device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
            label: Some("build acceleration structures"),
        });
        enc.build_acceleration_structures(entries.iter(), std::iter::once(&tlas));
        queue.submit([enc.finish()]);
        device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| AccelError::Build(e.to_string()))?;
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(AccelError::Build(e.to_string()));
        }
        let storage = |label: &str, bytes: &[u8]| {
            let mut data = bytes.to_vec();
            if data.len() < 32 {
                data.resize(32, 0); // bindings may not be empty
            }
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(label),
                contents: &data,
                usage: wgpu::BufferUsages::STORAGE,
            })
        };
        let instances = storage(
            "ray-query instances",
            bytemuck::cast_slice(&plan.gpu_instances()),
        );
        let tris = storage("ray-query triangles", bytemuck::cast_slice(&plan.tris));
        drop(entries);
        Ok(RayQueryScene {
            tlas,
            instances,
            tris,
            _blas: blases.into_iter().map(|(b, _, _)| b).collect(),
            _vertices: vertices,
        })
    }
}

/// How the kernels find the closest hit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Traversal {
    /// The software two-level BVH of `bvh.rs`, walked in WGSL (`traverse_bvh.wgsl`).
    Software,
    /// The driver's acceleration structures through ray queries (`traverse_ray_query.wgsl`).
    RayQuery,
}

impl Traversal {
    /// The name the CLI, the bench lines and Register use.
    pub fn name(self) -> &'static str {
        match self {
            Traversal::Software => "software",
            Traversal::RayQuery => "ray-query",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{RenderSettings, SceneSource, SceneSpec};

    /// A static scene: one entry per placed instance, serving every frame; every triangle once in the
    /// BLAS order, in its own mesh's geometries. (Alpha-tested geometry and moving instances:
    /// `renderer/tests/traversal.rs::the_plan_splits_alpha_geometry_and_runs_of_frames`.)
    #[test]
    fn a_static_scene_is_one_entry_per_instance_and_every_triangle_once() {
        let scene = Scene::build(&SceneSpec::new(
            SceneSource::Cornell,
            0..5,
            RenderSettings {
                width: 8,
                height: 8,
                ..RenderSettings::default()
            },
        ))
        .unwrap();
        let arrays = crate::upload::build(&scene).unwrap();
        let plan = RqPlan::new(&scene, &arrays);
        let placed = scene
            .instances
            .iter()
            .filter(|i| !scene.meshes[i.mesh as usize].triangles.is_empty())
            .count();
        assert_eq!(plan.entries.len(), placed);
        assert!(plan.entries.iter().all(|e| e.all_frames(5)));
        let mut seen = plan.tris.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..arrays.tris.len() as u32).collect::<Vec<_>>());
        for (m, geos) in plan.geometries.iter().enumerate() {
            let mesh = &scene.meshes[m].triangles;
            assert_eq!(
                geos.iter().map(|g| g.count).sum::<u32>(),
                mesh.end - mesh.start
            );
            for g in geos {
                for &k in &plan.tris[g.start as usize..(g.start + g.count) as usize] {
                    assert!(mesh.contains(&k), "mesh {m}'s geometry holds triangle {k}");
                    assert_eq!(arrays.tris[k as usize].flags & TRI_ALPHA != 0, g.alpha);
                }
            }
        }
        let gi = plan.gpu_instances();
        for (e, g) in plan.entries.iter().zip(&gi) {
            assert_eq!((g.instance, g.frame_lo, g.frame_hi), (e.instance, 0, 4));
        }
    }
}
