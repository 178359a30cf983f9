//! Helpers shared by the renderer's GPU tests: a device per test, small glTF files written on the fly,
//! whole-image renders, and image comparisons that leave actual/diff PNGs behind on failure.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use gridlight_renderer::{Gpu, PixelBatch, PixelRef, Renderer, RendererOptions, Scene, Traversal};
use serde_json::{Value, json};

/// A device for one test; fails (never skips) with instructions when there is no adapter.
pub fn gpu() -> Gpu {
    match Gpu::new() {
        Ok(g) => {
            eprintln!("adapter: {}", g.describe());
            g
        }
        Err(e) => panic!("{e}"),
    }
}

/// Where tests leave their images.
pub fn output_dir(test: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("renders")
        .join(test);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The shared data folder beside the checkout, for `test`. Under `CI=true` a missing `../shared` fails
/// the test (CI always has it, so its absence is a broken setup, not a reason to pass); elsewhere the
/// test says loudly that it did not run, and the caller returns.
pub fn shared(test: &str) -> Option<PathBuf> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared");
    if p.is_dir() {
        return Some(p.canonicalize().unwrap());
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "{test}: ../shared is absent under CI=true ({} does not exist)",
            p.display()
        );
    }
    eprintln!("{test}: DID NOT RUN: ../shared is absent ({})", p.display());
    None
}

/// The traversals `test` runs under on this device: the software BVH, and ray queries where the device
/// has them. Under `CI=true` it must (CI's lavapipe, Mesa 25, has them): a device without fails the
/// test; elsewhere the test says the ray-query half did not run.
pub fn traversals(gpu: &Gpu, test: &str) -> Vec<Traversal> {
    if gpu.has_ray_query() {
        return vec![Traversal::Software, Traversal::RayQuery];
    }
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!(
            "{test}: the adapter {} has no ray queries under CI=true (lavapipe from Mesa 25 has \
             them: run scripts/setup.sh)",
            gpu.describe()
        );
    }
    eprintln!(
        "{test}: the ray-query traversal DID NOT RUN: the adapter {} has none",
        gpu.describe()
    );
    vec![Traversal::Software]
}

/// A renderer of `scene` with `traversal` and otherwise default options.
pub fn renderer(gpu: &Gpu, scene: &Scene, traversal: Traversal) -> Renderer {
    Renderer::with_options(
        &gpu.device,
        &gpu.queue,
        scene,
        RendererOptions {
            traversal,
            ..RendererOptions::default()
        },
    )
    .expect("renderer")
}

/// Mean radiance of every pixel of frame `frame` (row-major), rendered with `spp` samples.
pub fn render_frame(gpu: &Gpu, scene: &Scene, frame: u32, spp: u32) -> Vec<[f32; 3]> {
    render_frame_with(gpu, scene, frame, spp, Traversal::Software)
}

/// [`render_frame`] with `traversal`.
pub fn render_frame_with(
    gpu: &Gpu,
    scene: &Scene,
    frame: u32,
    spp: u32,
    traversal: Traversal,
) -> Vec<[f32; 3]> {
    let (w, h) = (scene.settings.width, scene.settings.height);
    let pixels: Vec<PixelRef> = (0..h)
        .flat_map(|y| (0..w).map(move |x| PixelRef { frame, x, y }))
        .collect();
    render_pixels(gpu, scene, &pixels, spp, traversal)
}

/// Mean radiance of each of `pixels` (any frames, any order), rendered in one batch as a job is, with
/// `spp` samples and `traversal`; no sample may be dropped as non-finite.
pub fn render_pixels(
    gpu: &Gpu,
    scene: &Scene,
    pixels: &[PixelRef],
    spp: u32,
    traversal: Traversal,
) -> Vec<[f32; 3]> {
    let mut r = renderer(gpu, scene, traversal);
    let res = r
        .render(&PixelBatch {
            first_samples: Vec::new(),
            pixels: pixels.to_vec(),
            first_sample: 0,
            spp,
        })
        .expect("render");
    assert_eq!(res.work.nonfinite, 0, "{traversal:?}: non-finite samples");
    res.sums
        .iter()
        .zip(&res.counts)
        .map(|(s, &n)| s.map(|c| c / n.max(1) as f32))
        .collect()
}

#[allow(unused_imports)]
pub use gridlight_frames::rmse;

pub fn channel_means(a: &[[f32; 3]]) -> [f64; 3] {
    let mut m = [0.0; 3];
    for p in a {
        for c in 0..3 {
            m[c] += p[c] as f64;
        }
    }
    m.map(|v| v / a.len() as f64)
}

/// Writes actual, expected and |difference| PNGs for a failed comparison and returns the folder.
pub fn write_failure_images(
    test: &str,
    w: u32,
    h: u32,
    actual: &[[f32; 3]],
    expected: &[[f32; 3]],
    exposure: f32,
) -> PathBuf {
    let d = output_dir(test);
    let diff: Vec<[f32; 3]> = actual
        .iter()
        .zip(expected)
        .map(|(a, e)| [0, 1, 2].map(|c| (a[c] - e[c]).abs() * 4.0))
        .collect();
    let out = |name: &str, rgb: &[[f32; 3]]| {
        gridlight_frames::write_exposed_png(&d.join(name), (w, h), rgb, exposure).unwrap();
    };
    out("actual.png", actual);
    out("expected.png", expected);
    out("diff_x4.png", &diff);
    d
}

/// A tiny glTF writer for test scenes: meshes with an embedded base64 buffer.
#[derive(Default)]
pub struct GltfBuilder {
    buffer: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
    meshes: Vec<Value>,
    pub materials: Vec<Value>,
    pub nodes: Vec<Value>,
    pub cameras: Vec<Value>,
    pub lights: Vec<Value>,
    pub animations: Vec<Value>,
    pub skins: Vec<Value>,
    pub extra: serde_json::Map<String, Value>,
}

impl GltfBuilder {
    fn view(&mut self, bytes: &[u8]) -> usize {
        while !self.buffer.len().is_multiple_of(4) {
            self.buffer.push(0);
        }
        self.views
            .push(json!({"buffer": 0, "byteOffset": self.buffer.len(), "byteLength": bytes.len()}));
        self.buffer.extend_from_slice(bytes);
        self.views.len() - 1
    }

    fn accessor(
        &mut self,
        bytes: &[u8],
        component: u32,
        count: usize,
        ty: &str,
        minmax: Option<(Value, Value)>,
    ) -> usize {
        let v = self.view(bytes);
        let mut a =
            json!({"bufferView": v, "componentType": component, "count": count, "type": ty});
        if let Some((lo, hi)) = minmax {
            a["min"] = lo;
            a["max"] = hi;
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }

    /// Adds a mesh (one primitive) and a node showing it; returns the node index.
    pub fn mesh(
        &mut self,
        positions: &[[f32; 3]],
        normals: Option<&[[f32; 3]]>,
        indices: &[u32],
        material: Option<usize>,
    ) -> usize {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in positions {
            for c in 0..3 {
                lo[c] = lo[c].min(p[c]);
                hi[c] = hi[c].max(p[c]);
            }
        }
        let pos = self.accessor(
            bytemuck::cast_slice(positions),
            5126,
            positions.len(),
            "VEC3",
            Some((json!(lo), json!(hi))),
        );
        let mut attrs = json!({"POSITION": pos});
        if let Some(n) = normals {
            attrs["NORMAL"] =
                json!(self.accessor(bytemuck::cast_slice(n), 5126, n.len(), "VEC3", None));
        }
        let idx = self.accessor(
            bytemuck::cast_slice(indices),
            5125,
            indices.len(),
            "SCALAR",
            None,
        );
        let mut prim = json!({"attributes": attrs, "indices": idx});
        if let Some(m) = material {
            prim["material"] = json!(m);
        }
        self.meshes.push(json!({"primitives": [prim]}));
        self.nodes.push(json!({"mesh": self.meshes.len() - 1}));
        self.nodes.len() - 1
    }

    /// An accessor over `bytes` (a component type of glTF's: 5121 u8, 5123 u16, 5125 u32, 5126 f32).
    pub fn raw_accessor(&mut self, bytes: &[u8], component: u32, count: usize, ty: &str) -> usize {
        self.accessor(bytes, component, count, ty, None)
    }

    /// The primitive of `node`'s mesh.
    pub fn primitive_of(&mut self, node: usize) -> &mut Value {
        let m = self.nodes[node]["mesh"].as_u64().unwrap() as usize;
        &mut self.meshes[m]["primitives"][0]
    }

    /// JOINTS_0 (u16) and WEIGHTS_0 (f32) on `node`'s mesh.
    pub fn joints_and_weights(&mut self, node: usize, joints: &[[u16; 4]], weights: &[[f32; 4]]) {
        let j = self.raw_accessor(bytemuck::cast_slice(joints), 5123, joints.len(), "VEC4");
        let w = self.raw_accessor(bytemuck::cast_slice(weights), 5126, weights.len(), "VEC4");
        let p = self.primitive_of(node);
        p["attributes"]["JOINTS_0"] = json!(j);
        p["attributes"]["WEIGHTS_0"] = json!(w);
    }

    /// A skin over `joints` (node indices), with inverse bind matrices (column-major) or without;
    /// `node` uses it.
    pub fn skin(
        &mut self,
        node: usize,
        joints: &[usize],
        inverse_bind: Option<&[[f32; 16]]>,
    ) -> usize {
        let mut s = json!({"joints": joints});
        if let Some(m) = inverse_bind {
            s["inverseBindMatrices"] =
                json!(self.raw_accessor(bytemuck::cast_slice(m), 5126, m.len(), "MAT4"));
        }
        self.skins.push(s);
        self.nodes[node]["skin"] = json!(self.skins.len() - 1);
        self.skins.len() - 1
    }

    /// A morph target with POSITION displacements on `node`'s mesh.
    pub fn morph_target(&mut self, node: usize, positions: &[[f32; 3]]) {
        let a = self.raw_accessor(
            bytemuck::cast_slice(positions),
            5126,
            positions.len(),
            "VEC3",
        );
        let p = self.primitive_of(node);
        if p.get("targets").is_none() {
            p["targets"] = json!([]);
        }
        p["targets"]
            .as_array_mut()
            .unwrap()
            .push(json!({"POSITION": a}));
    }

    /// A LINEAR channel in the animation named `name` (made if new): `path` of `node`, `values` flat
    /// (`ty`: "VEC3" for translation and scale, "VEC4" for rotation, "SCALAR" for weights).
    pub fn animate_named(
        &mut self,
        name: &str,
        node: usize,
        path: &str,
        times: &[f32],
        values: &[f32],
        ty: &str,
    ) {
        let lo = times.iter().cloned().fold(f32::INFINITY, f32::min);
        let hi = times.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let input = self.accessor(
            bytemuck::cast_slice(times),
            5126,
            times.len(),
            "SCALAR",
            Some((json!([lo]), json!([hi]))),
        );
        let per = match ty {
            "VEC3" => 3,
            "VEC4" => 4,
            _ => 1,
        };
        let output = self.raw_accessor(bytemuck::cast_slice(values), 5126, values.len() / per, ty);
        // A name given before adds this channel to that animation.
        let a = match self.animations.iter().position(|a| a["name"] == name) {
            Some(i) => &mut self.animations[i],
            None => {
                self.animations
                    .push(json!({"name": name, "channels": [], "samplers": []}));
                self.animations.last_mut().unwrap()
            }
        };
        let sampler = a["samplers"].as_array().unwrap().len();
        a["channels"]
            .as_array_mut()
            .unwrap()
            .push(json!({"sampler": sampler, "target": {"node": node, "path": path}}));
        a["samplers"]
            .as_array_mut()
            .unwrap()
            .push(json!({"input": input, "output": output, "interpolation": "LINEAR"}));
    }

    /// Animates `path` ("translation" or "scale", VEC3 values) of `node` with one LINEAR sampler, in
    /// one animation for every call (named "animation"), the file's first where it is called first.
    pub fn animate(&mut self, node: usize, path: &str, times: &[f32], values: &[[f32; 3]]) {
        let flat: Vec<f32> = values.iter().flatten().copied().collect();
        self.animate_named("animation", node, path, times, &flat, "VEC3");
    }

    pub fn material(&mut self, base: [f32; 3], emissive: [f32; 3]) -> usize {
        let em_max = emissive.iter().cloned().fold(0.0f32, f32::max);
        let mut m = json!({
            "pbrMetallicRoughness": {"baseColorFactor": [base[0], base[1], base[2], 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0},
        });
        if em_max > 0.0 {
            m["emissiveFactor"] = json!(emissive.map(|e| e / em_max));
            m["extensions"] =
                json!({"KHR_materials_emissive_strength": {"emissiveStrength": em_max}});
        }
        self.materials.push(m);
        self.materials.len() - 1
    }

    pub fn to_json(&self) -> Value {
        use base64_engine::encode;
        let mut root = json!({
            "asset": {"version": "2.0"},
            "extensionsUsed": ["KHR_materials_emissive_strength", "KHR_lights_punctual"],
            "scene": 0,
            "scenes": [{"nodes": (0..self.nodes.len()).collect::<Vec<_>>()}],
            "nodes": self.nodes,
            "meshes": self.meshes,
            "materials": self.materials,
            "accessors": self.accessors,
            "bufferViews": self.views,
            "buffers": [{"byteLength": self.buffer.len(), "uri": format!("data:application/octet-stream;base64,{}", encode(&self.buffer))}],
        });
        if !self.cameras.is_empty() {
            root["cameras"] = json!(self.cameras);
        }
        if !self.animations.is_empty() {
            root["animations"] = json!(self.animations);
        }
        if !self.skins.is_empty() {
            root["skins"] = json!(self.skins);
        }
        if !self.lights.is_empty() {
            root["extensions"] = json!({"KHR_lights_punctual": {"lights": self.lights}});
        }
        for (k, v) in &self.extra {
            root[k] = v.clone();
        }
        root
    }

    pub fn write(&self, dir: &Path, name: &str) -> PathBuf {
        std::fs::create_dir_all(dir).unwrap();
        let p = dir.join(name);
        std::fs::write(&p, serde_json::to_vec_pretty(&self.to_json()).unwrap()).unwrap();
        p
    }
}

/// Flat-shaded UV sphere (no shared vertices), counter-clockwise seen from outside (or inside).
pub fn sphere(radius: f32, rings: u32, segments: u32, inward: bool) -> (Vec<[f32; 3]>, Vec<u32>) {
    let point = |r: u32, s: u32| {
        let th = std::f32::consts::PI * r as f32 / rings as f32;
        let ph = 2.0 * std::f32::consts::PI * s as f32 / segments as f32;
        [
            radius * th.sin() * ph.cos(),
            radius * th.cos(),
            radius * th.sin() * ph.sin(),
        ]
    };
    let mut pos = Vec::new();
    let mut idx = Vec::new();
    for r in 0..rings {
        for s in 0..segments {
            let (a, b, c, d) = (
                point(r, s),
                point(r + 1, s),
                point(r + 1, s + 1),
                point(r, s + 1),
            );
            for tri in [[a, c, b], [a, d, c]] {
                let area = {
                    let e1 = [
                        tri[1][0] - tri[0][0],
                        tri[1][1] - tri[0][1],
                        tri[1][2] - tri[0][2],
                    ];
                    let e2 = [
                        tri[2][0] - tri[0][0],
                        tri[2][1] - tri[0][1],
                        tri[2][2] - tri[0][2],
                    ];
                    let cx = e1[1] * e2[2] - e1[2] * e2[1];
                    let cy = e1[2] * e2[0] - e1[0] * e2[2];
                    let cz = e1[0] * e2[1] - e1[1] * e2[0];
                    cx * cx + cy * cy + cz * cz
                };
                if area < 1e-12 {
                    continue; // the poles' degenerate triangles
                }
                let base = pos.len() as u32;
                let t = if inward {
                    [tri[0], tri[2], tri[1]]
                } else {
                    tri
                };
                pos.extend_from_slice(&t);
                idx.extend_from_slice(&[base, base + 1, base + 2]);
            }
        }
    }
    (pos, idx)
}

mod base64_engine {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";

    pub fn encode(data: &[u8]) -> String {
        let mut out = String::with_capacity(data.len().div_ceil(3) * 4);
        for chunk in data.chunks(3) {
            let b = [
                chunk[0],
                *chunk.get(1).unwrap_or(&0),
                *chunk.get(2).unwrap_or(&0),
            ];
            let n = (b[0] as u32) << 16 | (b[1] as u32) << 8 | b[2] as u32;
            for i in 0..4 {
                if i <= chunk.len() {
                    out.push(ALPHABET[(n >> (18 - 6 * i) & 63) as usize] as char);
                } else {
                    out.push('=');
                }
            }
        }
        out
    }
}

/// The quad skinned to two joints (one of them turned by an animation) with a morph target whose
/// weight is animated: every part of the deformation the loader reads, for the property tests to
/// damage.
pub fn skinned_quad() -> GltfBuilder {
    let mut g = quad();
    g.joints_and_weights(
        0,
        &[[0, 1, 0, 0], [0, 1, 0, 0], [1, 0, 0, 0], [1, 0, 0, 0]],
        &[
            [0.5, 0.5, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.2, 0.8, 0.0, 0.0],
        ],
    );
    g.morph_target(0, &[[0.0, 0.0, 0.5]; 4]);
    let j0 = g.nodes.len();
    g.nodes.push(json!({}));
    let j1 = g.nodes.len();
    g.nodes.push(json!({"translation": [0.0, 1.0, 0.0]}));
    let ibm = [
        [
            1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ],
        [
            1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -1.0, 0.0, 1.0,
        ],
    ];
    g.skin(0, &[j0, j1], Some(&ibm[..]));
    g.animate_named(
        "bend",
        j1,
        "rotation",
        &[0.0, 1.0],
        &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.38268343, 0.9238795],
        "VEC4",
    );
    // In the same animation, the one played by default.
    g.animate_named("bend", 0, "weights", &[0.0, 1.0], &[0.0, 1.0], "SCALAR");
    g
}

/// A unit quad of two triangles with one grey material: the smallest valid scene, for the loader's
/// error cases and the property tests to damage.
pub fn quad() -> GltfBuilder {
    let mut g = GltfBuilder::default();
    let m = g.material([0.5; 3], [0.0; 3]);
    g.mesh(
        &[
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ],
        None,
        &[0, 1, 2, 0, 2, 3],
        Some(m),
    );
    g
}
