//! Flattening a [`Scene`] into the arrays the kernels read: bottom-level trees per mesh with triangles
//! permuted into leaf order, materials, packed texels, per-frame cameras, instances, punctual lights
//! and top-level trees, lights with their alias table. Pure CPU work, so it is tested without a device.

use glam::{Mat4, Vec3};

use crate::bvh::{self, Aabb};
use crate::layout::*;
use crate::scene::{
    AlphaMode, Camera, FrameState, Image, Projection, PunctualLight, Scene, TexRef,
};

/// Everything uploaded once per scene.
#[derive(Debug, Default)]
pub struct SceneArrays {
    pub cameras: Vec<GpuCamera>,
    pub instances: Vec<GpuInstance>,
    pub tlas: Vec<GpuBvhNode>,
    pub tlas_nodes_per_frame: u32,
    /// The bottom-level trees, one per mesh (`Instance.blas_root` is its root): the binary SAH trees
    /// of `bvh.rs` collapsed to four children with 8-bit boxes (`wide.rs`).
    pub wide: Vec<crate::wide::GpuWideNode>,
    pub tris: Vec<GpuTri>,
    pub tri_info: Vec<GpuTriInfo>,
    pub vertices: Vec<GpuVertex>,
    pub materials: Vec<GpuMaterial>,
    pub images: Vec<GpuImageInfo>,
    pub texels: Vec<u32>,
    pub lights: Vec<GpuLight>,
    pub alias: Vec<GpuAliasEntry>,
    pub punctual: Vec<GpuPunctual>,
    pub tri_light: Vec<u32>,
    pub n_instances: u32,
    pub n_punctual: u32,
    /// Camera near distance: 1e-6 × the scene diagonal, as the references clip.
    pub near: f32,
    pub diagonal: f32,
}

#[derive(Debug, thiserror::Error)]
#[error("{scene}: {problem}")]
pub struct UploadError {
    pub scene: String,
    pub problem: String,
}

fn rows(m: Mat4) -> [[f32; 4]; 3] {
    let t = m.transpose();
    [
        t.x_axis.to_array(),
        t.y_axis.to_array(),
        t.z_axis.to_array(),
    ]
}

fn tex_slot(t: &Option<TexRef>) -> GpuTexSlot {
    match t {
        None => GpuTexSlot {
            m0: [1.0, 0.0, 0.0],
            image: NONE,
            m1: [0.0, 1.0, 0.0],
            sampler: 0,
        },
        Some(t) => GpuTexSlot {
            m0: t.uv_transform[0],
            image: t.image,
            m1: t.uv_transform[1],
            sampler: t.wrap_s as u32 | (t.wrap_t as u32) << 2 | (t.nearest as u32) << 4,
        },
    }
}

fn srgb_to_linear(c: f32) -> f32 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// Linear colour of a texture at `uv` (nearest texel), for light power estimates.
fn texel_linear(img: &Image, t: &TexRef, uv: glam::Vec2) -> Vec3 {
    let m = t.uv_transform;
    let u = m[0][0] * uv.x + m[0][1] * uv.y + m[0][2];
    let v = m[1][0] * uv.x + m[1][1] * uv.y + m[1][2];
    let wrap = |c: f32, n: u32, mode: crate::scene::Wrap| -> u32 {
        let i = (c * n as f32).floor() as i64;
        let n = n as i64;
        (match mode {
            crate::scene::Wrap::Clamp => i.clamp(0, n - 1),
            crate::scene::Wrap::Repeat => i.rem_euclid(n),
            crate::scene::Wrap::Mirror => {
                let m = i.rem_euclid(2 * n);
                if m >= n { 2 * n - 1 - m } else { m }
            }
        }) as u32
    };
    let (x, y) = (wrap(u, img.width, t.wrap_s), wrap(v, img.height, t.wrap_t));
    let px = img.texels[(y * img.width + x) as usize];
    Vec3::new(
        srgb_to_linear((px & 255) as f32 / 255.0),
        srgb_to_linear((px >> 8 & 255) as f32 / 255.0),
        srgb_to_linear((px >> 16 & 255) as f32 / 255.0),
    )
}

fn luminance(c: Vec3) -> f32 {
    c.dot(Vec3::new(0.2126, 0.7152, 0.0722))
}

/// Vose's alias method over `weights` (not all zero).
pub fn alias_table(weights: &[f32]) -> Vec<GpuAliasEntry> {
    let n = weights.len();
    let total: f64 = weights.iter().map(|&w| w as f64).sum();
    let mut out: Vec<GpuAliasEntry> = weights
        .iter()
        .enumerate()
        .map(|(i, &w)| GpuAliasEntry {
            q: 1.0,
            alias_index: i as u32,
            pmf: (w as f64 / total) as f32,
            pad: 0,
        })
        .collect();
    let mut scaled: Vec<f64> = weights
        .iter()
        .map(|&w| w as f64 / total * n as f64)
        .collect();
    let (mut small, mut large): (Vec<usize>, Vec<usize>) = (0..n).partition(|&i| scaled[i] < 1.0);
    while let (Some(s), Some(&l)) = (small.pop(), large.last()) {
        out[s].q = scaled[s] as f32;
        out[s].alias_index = l as u32;
        scaled[l] -= 1.0 - scaled[s];
        if scaled[l] < 1.0 {
            large.pop();
            small.push(l);
        }
    }
    out
}

pub fn build(scene: &Scene) -> Result<SceneArrays, UploadError> {
    build_with_depths(scene, bvh::BLAS_STACK, bvh::TLAS_STACK)
}

/// [`build`] with trees at most `blas_depth` (bottom level) and `tlas_depth` (top level) inner nodes
/// deep. Anything but the kernels' stack sizes is for tests: a tree deeper than its stack makes the
/// kernels drop pushes (`Renderer::stack_drops` counts them).
pub fn build_with_depths(
    scene: &Scene,
    blas_depth: usize,
    tlas_depth: usize,
) -> Result<SceneArrays, UploadError> {
    let err = |problem: String| UploadError {
        scene: scene.label.clone(),
        problem,
    };
    let blas = bottom_level(scene, blas_depth);
    let emissive = rank_emissive(scene, &blas.order);
    let (tris, tri_info) = triangles(scene, &blas.order);
    let materials = materials(scene);
    let (images, texels) = textures(scene).map_err(err)?;
    let (lo, hi) = scene.world_bounds();
    let diagonal = (hi - lo).length().max(1e-6);
    let mut a = SceneArrays {
        wide: blas.wide,
        tris,
        tri_info,
        tri_light: emissive.rank,
        vertices: vertices(scene),
        materials,
        images,
        texels,
        n_instances: scene.instances.len() as u32,
        n_punctual: scene.frames.first().map_or(0, |f| f.lights.len() as u32),
        near: 1e-6 * diagonal,
        diagonal,
        ..SceneArrays::default()
    };

    // Only cameras, placements and punctual lights vary per frame. Every frame's top-level tree has
    // one shape, so the kernels find frame f's at f × `tlas_nodes_per_frame`.
    let aspect = scene.settings.width as f32 / scene.settings.height as f32;
    let live = live_instances(scene);
    let light_base = instance_light_base(scene, &emissive.by_mesh);
    for (i, f) in scene.frames.iter().enumerate() {
        a.cameras.push(camera(&f.camera, aspect));
        push_instances(scene, (i, f), &blas.roots, &light_base, &mut a.instances).map_err(err)?;
        a.punctual.extend(f.lights.iter().map(punctual));
        let nodes = top_level(scene, (i, f), &live, &blas.bounds, tlas_depth);
        if a.tlas_nodes_per_frame == 0 {
            a.tlas_nodes_per_frame = nodes.len() as u32;
        }
        if nodes.len() as u32 != a.tlas_nodes_per_frame {
            return Err(err("top-level tree shape changed between frames".into()));
        }
        a.tlas.extend(nodes);
    }

    (a.lights, a.alias) = lights(scene, &a.tris, &a.tri_info, &emissive.by_mesh, a.diagonal);
    Ok(a)
}

/// The bottom level of [`bottom_level`]: the trees of every mesh in one array.
struct BottomLevel {
    wide: Vec<crate::wide::GpuWideNode>,
    /// Per mesh: its tree's root in `wide`.
    roots: Vec<u32>,
    /// Per mesh: its object-space bounds (empty for a mesh without triangles).
    bounds: Vec<Aabb>,
    /// The scene's triangle indices in leaf order, mesh by mesh.
    order: Vec<u32>,
}

/// One tree per mesh; triangles are permuted into leaf order, mesh by mesh.
fn bottom_level(scene: &Scene, max_depth: usize) -> BottomLevel {
    let mut out = BottomLevel {
        wide: Vec::new(),
        roots: Vec::with_capacity(scene.meshes.len()),
        bounds: Vec::with_capacity(scene.meshes.len()),
        order: Vec::with_capacity(scene.triangles.len()),
    };
    for mesh in &scene.meshes {
        let range = mesh.triangles.start as usize..mesh.triangles.end as usize;
        let boxes: Vec<Aabb> = scene.triangles[range.clone()]
            .iter()
            .map(|t| {
                let mut b = Aabb::EMPTY;
                for &v in &t.v {
                    b.grow_point(scene.positions[v as usize]);
                }
                b
            })
            .collect();
        let mut bounds = Aabb::EMPTY;
        boxes.iter().for_each(|b| bounds.grow(b));
        out.bounds.push(bounds);
        out.roots.push(out.wide.len() as u32);
        if boxes.is_empty() {
            continue;
        }
        let tree = bvh::build(&boxes, 4, max_depth);
        let offset = range.start as u32;
        // Leaves index the triangle array (mesh by mesh); inner children stay tree-local.
        for mut n in crate::wide::collapse(&tree.nodes) {
            for k in 0..4 {
                let kind = crate::wide::kind(&n, k);
                if kind != crate::wide::EMPTY && kind != crate::wide::INNER {
                    n.d[k] += offset;
                }
            }
            out.wide.push(n);
        }
        out.order.extend(tree.order.iter().map(|&k| offset + k));
    }
    out
}

/// The emissive triangles of [`rank_emissive`], by leaf-order index.
struct EmissiveRanks {
    /// Per triangle: its rank among its mesh's emissive triangles, or `NONE`.
    rank: Vec<u32>,
    /// Per mesh: its emissive triangles in rank order.
    by_mesh: Vec<Vec<u32>>,
}

/// Ranks the emissive triangles within their mesh, in leaf order, for light lookups.
fn rank_emissive(scene: &Scene, order: &[u32]) -> EmissiveRanks {
    let mut rank = vec![NONE; scene.triangles.len()];
    let mut by_mesh: Vec<Vec<u32>> = vec![Vec::new(); scene.meshes.len()];
    for (mi, mesh) in scene.meshes.iter().enumerate() {
        for k in mesh.triangles.clone() {
            let t = scene.triangles[order[k as usize] as usize];
            if scene.materials[t.material as usize].is_emissive() {
                rank[k as usize] = by_mesh[mi].len() as u32;
                by_mesh[mi].push(k);
            }
        }
    }
    EmissiveRanks { rank, by_mesh }
}

/// The triangles in leaf order: positions as a vertex and two edges for intersection, and vertex
/// indices with the material for shading.
fn triangles(scene: &Scene, order: &[u32]) -> (Vec<GpuTri>, Vec<GpuTriInfo>) {
    order
        .iter()
        .map(|&old| {
            let t = scene.triangles[old as usize];
            let [p0, p1, p2] = t.v.map(|v| scene.positions[v as usize]);
            let alpha = !matches!(
                scene.materials[t.material as usize].alpha,
                AlphaMode::Opaque
            );
            let tri = GpuTri {
                v0: p0.into(),
                flags: if alpha { TRI_ALPHA } else { 0 },
                e1: (p1 - p0).into(),
                pad0: 0,
                e2: (p2 - p0).into(),
                pad1: 0,
            };
            let info = GpuTriInfo {
                v: t.v,
                material: t.material,
            };
            (tri, info)
        })
        .unzip()
}

fn vertices(scene: &Scene) -> Vec<GpuVertex> {
    (0..scene.positions.len())
        .map(|i| GpuVertex {
            p: scene.positions[i].into(),
            u: scene.uvs[i].x,
            n: scene.normals[i].into(),
            v: scene.uvs[i].y,
        })
        .collect()
}

fn materials(scene: &Scene) -> Vec<GpuMaterial> {
    scene
        .materials
        .iter()
        .map(|m| {
            let (flags, cutoff) = match m.alpha {
                AlphaMode::Opaque => (0, 0.0),
                AlphaMode::Mask(c) => (MAT_MASK, c),
                AlphaMode::Blend => (MAT_BLEND, 0.0),
            };
            GpuMaterial {
                base_color: m.base_color,
                emissive: m.emissive,
                alpha_cutoff: cutoff,
                metallic: m.metallic,
                roughness: m.roughness,
                flags,
                pad: 0,
                base_tex: tex_slot(&m.base_color_tex),
                mr_tex: tex_slot(&m.metallic_roughness_tex),
                emissive_tex: tex_slot(&m.emissive_tex),
            }
        })
        .collect()
}

/// Every image's texels packed into one array, and where each image starts in it; the kernels index
/// it with `u32`s.
fn textures(scene: &Scene) -> Result<(Vec<GpuImageInfo>, Vec<u32>), String> {
    let mut images = Vec::with_capacity(scene.images.len());
    let mut texels = Vec::new();
    for img in &scene.images {
        images.push(GpuImageInfo {
            offset: texels.len() as u32,
            width: img.width,
            height: img.height,
            pad: 0,
        });
        texels.extend_from_slice(&img.texels);
        if texels.len() > u32::MAX as usize {
            return Err("more than 2^32 texels in all".into());
        }
    }
    Ok((images, texels))
}

/// The instances whose mesh has triangles: the only ones the top-level trees hold.
fn live_instances(scene: &Scene) -> Vec<u32> {
    (0..scene.instances.len() as u32)
        .filter(|&i| {
            !scene.meshes[scene.instances[i as usize].mesh as usize]
                .triangles
                .is_empty()
        })
        .collect()
}

/// Per instance: the index of its first emissive triangle in the light list, which holds every
/// instance's emissive triangles instance by instance.
fn instance_light_base(scene: &Scene, emissive_by_mesh: &[Vec<u32>]) -> Vec<u32> {
    let mut base = Vec::with_capacity(scene.instances.len());
    let mut n_tri_lights = 0u32;
    for inst in &scene.instances {
        base.push(n_tri_lights);
        n_tri_lights += emissive_by_mesh[inst.mesh as usize].len() as u32;
    }
    base
}

fn camera(c: &Camera, aspect: f32) -> GpuCamera {
    let (x, y, z, o) = (
        c.world.x_axis.truncate(),
        c.world.y_axis.truncate(),
        c.world.z_axis.truncate(),
        c.world.w_axis.truncate(),
    );
    match c.projection {
        Projection::Perspective { yfov } => {
            let t = (yfov * 0.5).tan();
            GpuCamera {
                origin: o.extend(0.0).into(),
                right: (x * t * aspect).extend(0.0).into(),
                up: (y * t).extend(0.0).into(),
                forward: (-z).extend(0.0).into(),
            }
        }
        Projection::Orthographic { ymag } => GpuCamera {
            origin: o.extend(1.0).into(),
            right: (x * ymag * aspect).extend(0.0).into(),
            up: (y * ymag).extend(0.0).into(),
            forward: (-z).extend(0.0).into(),
        },
    }
}

/// Appends frame `f`'s instances (every instance, in scene order) to `out`; `fi` is its index in the
/// range (a deformed instance's mesh is the frame's own).
fn push_instances(
    scene: &Scene,
    (fi, f): (usize, &FrameState),
    blas_roots: &[u32],
    light_base: &[u32],
    out: &mut Vec<GpuInstance>,
) -> Result<(), String> {
    for (i, (inst, &world)) in scene.instances.iter().zip(&f.instance_world).enumerate() {
        let inverse = world.inverse();
        if !inverse.is_finite() {
            return Err(format!("instance {i} has a singular transform"));
        }
        out.push(GpuInstance {
            world_from_object: rows(world),
            object_from_world: rows(inverse),
            blas_root: blas_roots[inst.mesh_at(fi) as usize],
            identity: (world == Mat4::IDENTITY) as u32,
            light_base: light_base[i],
            pad: 0,
        });
    }
    Ok(())
}

fn punctual(l: &PunctualLight) -> GpuPunctual {
    match *l {
        PunctualLight::Point {
            position,
            intensity,
        } => GpuPunctual {
            pos_or_dir: position.extend(0.0).into(),
            value: intensity.extend(0.0).into(),
        },
        PunctualLight::Directional {
            direction,
            irradiance,
        } => GpuPunctual {
            pos_or_dir: direction.normalize().extend(0.0).into(),
            value: irradiance.extend(0.0).into(),
        },
    }
}

/// Frame `f`'s top-level tree over the `live` instances' world boxes; its leaves name instances.
fn top_level(
    scene: &Scene,
    (fi, f): (usize, &FrameState),
    live: &[u32],
    mesh_bounds: &[Aabb],
    max_depth: usize,
) -> Vec<GpuBvhNode> {
    let boxes: Vec<Aabb> = live
        .iter()
        .map(|&i| {
            let b = mesh_bounds[scene.instances[i as usize].mesh_at(fi) as usize];
            let mut w = Aabb::EMPTY;
            for corner in 0..8 {
                let p = Vec3::new(
                    if corner & 1 == 0 { b.lo.x } else { b.hi.x },
                    if corner & 2 == 0 { b.lo.y } else { b.hi.y },
                    if corner & 4 == 0 { b.lo.z } else { b.hi.z },
                );
                w.grow_point(f.instance_world[i as usize].transform_point3(p));
            }
            w
        })
        .collect();
    let tree = bvh::build(&boxes, 1, max_depth);
    tree.nodes
        .iter()
        .map(|n| {
            let mut n = *n;
            if n.a_count > 0 {
                n.a_child = live[tree.order[n.a_child as usize] as usize];
            }
            if n.b_count > 0 {
                n.b_child = live[tree.order[n.b_child as usize] as usize];
            }
            n
        })
        .collect()
}

/// Lights: every emissive triangle of every instance, then the punctual lights, sampled by power
/// through an alias table (no lights at all when every weight is 0).
///
/// The weights come from the scene's reference placements, never from the range's frames, so one
/// table serves every frame and a light's pick probability is the same whichever range was built.
/// An emitter's area is its largest over those placements: one that is tiny at t = 0 and grows
/// later is still sampled. (Any positive weights keep NEE unbiased; these only steer its variance.)
fn lights(
    scene: &Scene,
    tris: &[GpuTri],
    tri_info: &[GpuTriInfo],
    emissive_by_mesh: &[Vec<u32>],
    diagonal: f32,
) -> (Vec<GpuLight>, Vec<GpuAliasEntry>) {
    let mut lights = Vec::new();
    let mut weights = Vec::new();
    let f0 = &scene.frames[0];
    for (i, inst) in scene.instances.iter().enumerate() {
        let mut worlds: Vec<glam::Mat4> = Vec::new();
        for p in &scene.reference_placements {
            if !worlds.contains(&p[i]) {
                worlds.push(p[i]);
            }
        }
        for &k in &emissive_by_mesh[inst.mesh as usize] {
            let t = &tris[k as usize];
            let area = worlds
                .iter()
                .map(|w| {
                    let e1 = w.transform_vector3(t.e1.into());
                    let e2 = w.transform_vector3(t.e2.into());
                    0.5 * e1.cross(e2).length()
                })
                .fold(0.0f32, f32::max);
            let info = &tri_info[k as usize];
            let m = &scene.materials[info.material as usize];
            let mut e = Vec3::from(m.emissive);
            if let Some(tex) = &m.emissive_tex {
                // Textured emitters are weighted by the texture at their corners and centre. A weight of 0
                // for a triangle that does emit somewhere stays unbiased: BSDF sampling then finds it with
                // MIS weight 1.
                let uv = info.v.map(|v| scene.uvs[v as usize]);
                let img = &scene.images[tex.image as usize];
                let centre = (uv[0] + uv[1] + uv[2]) / 3.0;
                e *= (uv.iter().map(|&p| texel_linear(img, tex, p)).sum::<Vec3>()
                    + texel_linear(img, tex, centre))
                    / 4.0;
            }
            lights.push(GpuLight {
                kind: LIGHT_TRIANGLE,
                instance: i as u32,
                index: k,
                pad: 0,
            });
            weights.push(luminance(e) * area * std::f32::consts::PI);
        }
    }
    let radius = diagonal * 0.5;
    // Punctual lights keep their kind and intensity in every frame (only their placement moves).
    for (k, l) in f0.lights.iter().enumerate() {
        let (kind, w) = match *l {
            PunctualLight::Point { intensity, .. } => (
                LIGHT_POINT,
                4.0 * std::f32::consts::PI * luminance(intensity),
            ),
            PunctualLight::Directional { irradiance, .. } => (
                LIGHT_DIRECTIONAL,
                std::f32::consts::PI * radius * radius * luminance(irradiance),
            ),
        };
        lights.push(GpuLight {
            kind,
            instance: 0,
            index: k as u32,
            pad: 0,
        });
        weights.push(w.max(0.0));
    }
    if weights.iter().any(|&w| w > 0.0) {
        (lights, alias_table(&weights))
    } else {
        (Vec::new(), Vec::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alias_table_reproduces_the_weights() {
        let w = [1.0f32, 0.0, 3.0, 0.5, 2.5];
        let t = alias_table(&w);
        let w = w.map(f64::from);
        let n = w.len() as f64;
        let mut p = [0.0f64; 5];
        for (i, e) in t.iter().enumerate() {
            p[i] += e.q as f64 / n;
            p[e.alias_index as usize] += (1.0 - e.q as f64) / n;
        }
        let total: f64 = w.iter().sum();
        for i in 0..5 {
            assert!(
                (p[i] - w[i] / total).abs() < 1e-6,
                "bin {i}: {} vs {}",
                p[i],
                w[i] / total
            );
            assert!((t[i].pmf as f64 - w[i] / total).abs() < 1e-7);
        }
    }
}
