//! Flattening a [`Scene`] into the arrays the kernels read: bottom-level trees per mesh with triangles
//! permuted into leaf order, per-frame instances and top-level trees, materials, packed texels, lights
//! with their alias table. Pure CPU work, so it is tested without a device.

use glam::{Mat4, Vec3};

use crate::bvh::{self, Aabb};
use crate::layout::*;
use crate::scene::{AlphaMode, Image, Projection, PunctualLight, Scene, TexRef};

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
    let mut a = SceneArrays::default();

    // Bottom level: one tree per mesh; triangles are permuted into leaf order, mesh by mesh.
    let mut new_order: Vec<u32> = Vec::with_capacity(scene.triangles.len());
    let mut blas_root = Vec::with_capacity(scene.meshes.len());
    let mut mesh_bounds = Vec::with_capacity(scene.meshes.len());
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
        mesh_bounds.push(bounds);
        blas_root.push(a.wide.len() as u32);
        if boxes.is_empty() {
            continue;
        }
        let tree = bvh::build(&boxes, 4, blas_depth);
        let offset = range.start as u32;
        // Leaves index the triangle array (mesh by mesh); inner children stay tree-local.
        for mut n in crate::wide::collapse(&tree.nodes) {
            for k in 0..4 {
                let kind = crate::wide::kind(&n, k);
                if kind != crate::wide::EMPTY && kind != crate::wide::INNER {
                    n.d[k] += offset;
                }
            }
            a.wide.push(n);
        }
        new_order.extend(tree.order.iter().map(|&k| offset + k));
    }

    // Triangles in leaf order; emissive ones are ranked within their mesh for light lookups.
    let mut tri_emissive_rank = vec![NONE; scene.triangles.len()];
    let mut mesh_emissive: Vec<Vec<u32>> = vec![Vec::new(); scene.meshes.len()];
    for (mi, mesh) in scene.meshes.iter().enumerate() {
        for k in mesh.triangles.clone() {
            let t = scene.triangles[new_order[k as usize] as usize];
            if scene.materials[t.material as usize].is_emissive() {
                tri_emissive_rank[k as usize] = mesh_emissive[mi].len() as u32;
                mesh_emissive[mi].push(k);
            }
        }
    }
    for &old in &new_order {
        let t = scene.triangles[old as usize];
        let [p0, p1, p2] = t.v.map(|v| scene.positions[v as usize]);
        let alpha = !matches!(
            scene.materials[t.material as usize].alpha,
            AlphaMode::Opaque
        );
        a.tris.push(GpuTri {
            v0: p0.into(),
            flags: if alpha { TRI_ALPHA } else { 0 },
            e1: (p1 - p0).into(),
            pad0: 0,
            e2: (p2 - p0).into(),
            pad1: 0,
        });
        a.tri_info.push(GpuTriInfo {
            v: t.v,
            material: t.material,
        });
    }
    a.tri_light = tri_emissive_rank;
    a.vertices = (0..scene.positions.len())
        .map(|i| GpuVertex {
            p: scene.positions[i].into(),
            u: scene.uvs[i].x,
            n: scene.normals[i].into(),
            v: scene.uvs[i].y,
        })
        .collect();

    // Materials and textures.
    for m in &scene.materials {
        let (flags, cutoff) = match m.alpha {
            AlphaMode::Opaque => (0, 0.0),
            AlphaMode::Mask(c) => (MAT_MASK, c),
            AlphaMode::Blend => (MAT_BLEND, 0.0),
        };
        a.materials.push(GpuMaterial {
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
        });
    }
    for img in &scene.images {
        a.images.push(GpuImageInfo {
            offset: a.texels.len() as u32,
            width: img.width,
            height: img.height,
            pad: 0,
        });
        a.texels.extend_from_slice(&img.texels);
        if a.texels.len() > u32::MAX as usize {
            return Err(err("more than 2^32 texels in all".into()));
        }
    }

    // Per frame: cameras, instances, punctual lights; a top-level tree over the instances with geometry.
    let (lo, hi) = scene.world_bounds();
    a.diagonal = (hi - lo).length().max(1e-6);
    a.near = 1e-6 * a.diagonal;
    let aspect = scene.settings.width as f32 / scene.settings.height as f32;
    a.n_instances = scene.instances.len() as u32;
    a.n_punctual = scene.frames.first().map_or(0, |f| f.lights.len() as u32);
    let live: Vec<u32> = (0..scene.instances.len() as u32)
        .filter(|&i| {
            !scene.meshes[scene.instances[i as usize].mesh as usize]
                .triangles
                .is_empty()
        })
        .collect();
    let mut instance_light_base = Vec::new();
    let mut n_tri_lights = 0u32;
    for inst in &scene.instances {
        instance_light_base.push(n_tri_lights);
        n_tri_lights += mesh_emissive[inst.mesh as usize].len() as u32;
    }
    for f in &scene.frames {
        let c = &f.camera;
        let (x, y, z, o) = (
            c.world.x_axis.truncate(),
            c.world.y_axis.truncate(),
            c.world.z_axis.truncate(),
            c.world.w_axis.truncate(),
        );
        a.cameras.push(match c.projection {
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
        });
        for (i, (inst, &world)) in scene.instances.iter().zip(&f.instance_world).enumerate() {
            let inverse = world.inverse();
            if !inverse.is_finite() {
                return Err(err(format!("instance {i} has a singular transform")));
            }
            a.instances.push(GpuInstance {
                world_from_object: rows(world),
                object_from_world: rows(inverse),
                blas_root: blas_root[inst.mesh as usize],
                identity: (world == Mat4::IDENTITY) as u32,
                light_base: instance_light_base[i],
                pad: 0,
            });
        }
        for l in &f.lights {
            a.punctual.push(match *l {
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
            });
        }
        let boxes: Vec<Aabb> = live
            .iter()
            .map(|&i| {
                let b = mesh_bounds[scene.instances[i as usize].mesh as usize];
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
        let tree = bvh::build(&boxes, 1, tlas_depth);
        let nodes: Vec<GpuBvhNode> = tree
            .nodes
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
            .collect();
        if a.tlas_nodes_per_frame == 0 {
            a.tlas_nodes_per_frame = nodes.len() as u32;
        }
        if nodes.len() as u32 != a.tlas_nodes_per_frame {
            return Err(err("top-level tree shape changed between frames".into()));
        }
        a.tlas.extend(nodes);
    }

    // Lights: every emissive triangle of every instance, then the punctual lights, sampled by power.
    // The weights come from the scene's reference placements, never from the range's frames, so one
    // table serves every frame and a light's pick probability is the same whichever range was built.
    // An emitter's area is its largest over those placements: one that is tiny at t = 0 and grows
    // later is still sampled. (Any positive weights keep NEE unbiased; these only steer its variance.)
    let mut weights = Vec::new();
    let f0 = &scene.frames[0];
    for (i, inst) in scene.instances.iter().enumerate() {
        let mut worlds: Vec<glam::Mat4> = Vec::new();
        for p in &scene.reference_placements {
            if !worlds.contains(&p[i]) {
                worlds.push(p[i]);
            }
        }
        for &k in &mesh_emissive[inst.mesh as usize] {
            let t = &a.tris[k as usize];
            let area = worlds
                .iter()
                .map(|w| {
                    let e1 = w.transform_vector3(t.e1.into());
                    let e2 = w.transform_vector3(t.e2.into());
                    0.5 * e1.cross(e2).length()
                })
                .fold(0.0f32, f32::max);
            let info = &a.tri_info[k as usize];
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
            a.lights.push(GpuLight {
                kind: LIGHT_TRIANGLE,
                instance: i as u32,
                index: k,
                pad: 0,
            });
            weights.push(luminance(e) * area * std::f32::consts::PI);
        }
    }
    let radius = a.diagonal * 0.5;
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
        a.lights.push(GpuLight {
            kind,
            instance: 0,
            index: k as u32,
            pad: 0,
        });
        weights.push(w.max(0.0));
    }
    if weights.iter().any(|&w| w > 0.0) {
        a.alias = alias_table(&weights);
    } else {
        a.lights.clear();
    }
    Ok(a)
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
