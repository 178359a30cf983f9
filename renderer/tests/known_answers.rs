//! Known-answer tests on the real kernels (lavapipe in CI): white furnaces, analytic direct lighting,
//! and the batch invariance that the master's scheduling rests on. The white furnaces, analytic direct
//! lighting, the alpha-tested emitters and both invariance tests run under both traversals (the
//! software BVH and ray queries) where the device has them; the rest test the sampler and light
//! selection, which no traversal touches.

mod common;

use common::*;
use glam::Vec3;
use gridlight_renderer::layout::{GpuAliasEntry, GpuParams};
use gridlight_renderer::{
    CameraOverride, LookAt, Materials, PixelBatch, PixelRef, RenderSettings, Renderer,
    RendererOptions, Sampler, Scene, SceneSource, SceneSpec, Traversal,
};
use serde_json::json;

fn spec(path: std::path::PathBuf, w: u32, h: u32, max_depth: u32) -> SceneSpec {
    SceneSpec::new(
        SceneSource::File(path),
        0..1,
        RenderSettings {
            width: w,
            height: h,
            max_depth,
            materials: Materials::Lambert,
            seed: 3,
            sampler: Default::default(),
        },
    )
}

/// An albedo-1 convex Lambert sphere in a uniform environment reflects exactly the environment: every
/// path hits it at most once and escapes, so every sample equals the environment radiance.
#[test]
fn white_furnace_convex_sphere() {
    let gpu = gpu();
    let mut g = GltfBuilder::default();
    let m = g.material([1.0; 3], [0.0; 3]);
    let (p, i) = sphere(1.0, 24, 48, false);
    g.mesh(&p, None, &i, Some(m));
    let path = g.write(&output_dir("furnace"), "sphere.gltf");
    let mut s = spec(path, 48, 48, 8);
    s.env = [0.5, 0.5, 0.5];
    s.camera = CameraOverride::LookAt(LookAt {
        eye: Vec3::new(0.0, 0.0, 3.0),
        target: Vec3::ZERO,
        up: Vec3::Y,
        yfov: 45.0,
    });
    let scene = Scene::build(&s).unwrap();
    for t in traversals(&gpu, "white_furnace_convex_sphere") {
        let img = render_frame_with(&gpu, &scene, 0, 16, t);
        let worst = img
            .iter()
            .flatten()
            .map(|&v| ((v - 0.5) / 0.5).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst <= 1e-3,
            "{t:?}: worst relative deviation from the environment: {worst}"
        );
    }
}

/// Inside a closed sphere whose albedo-a surface emits Le everywhere, radiance after D segments is
/// Le · (1 − a^D) / (1 − a). Every triangle is a light, so this checks emission, light sampling,
/// MIS and Russian roulette together.
#[test]
fn white_furnace_emissive_closed_sphere() {
    let gpu = gpu();
    let (a, le, depth) = (0.5f32, 1.0f32, 8u32);
    let mut g = GltfBuilder::default();
    let m = g.material([a; 3], [le; 3]);
    let (p, i) = sphere(1.0, 16, 32, true);
    g.mesh(&p, None, &i, Some(m));
    let path = g.write(&output_dir("furnace_closed"), "closed.gltf");
    let mut s = spec(path, 32, 32, depth);
    s.camera = CameraOverride::LookAt(LookAt {
        eye: Vec3::ZERO,
        target: Vec3::new(0.0, 0.1, -1.0),
        up: Vec3::Y,
        yfov: 60.0,
    });
    let scene = Scene::build(&s).unwrap();
    let expected = le * (1.0 - a.powi(depth as i32)) / (1.0 - a);
    for t in traversals(&gpu, "white_furnace_emissive_closed_sphere") {
        let img = render_frame_with(&gpu, &scene, 0, 64, t);
        let mean = channel_means(&img);
        for c in mean {
            let rel = (c as f32 - expected).abs() / expected;
            assert!(
                rel < 0.01,
                "{t:?}: mean {c} vs analytic {expected} (relative {rel})"
            );
        }
    }
}

/// A Lambert plane under a point light or a directional light, seen by an orthographic camera from
/// above: L = ρ/π · I cosθ / r² and L = ρ/π · E cosθ_E at every point. With one light and D = 2 there is
/// no noise at all, so the tolerance only covers the pixel footprint.
#[test]
fn analytic_direct_lighting() {
    let gpu = gpu();
    let rho = 0.6f32;
    let (h, intensity) = (1.0f32, 2.0f32);
    let e = 0.7f32;
    let sun = Vec3::new(1.0, -2.0, 0.5).normalize(); // direction the light travels
    for point_light in [true, false] {
        let mut g = GltfBuilder::default();
        let m = g.material([rho; 3], [0.0; 3]);
        let s = 2.0;
        g.mesh(
            &[[-s, 0.0, -s], [-s, 0.0, s], [s, 0.0, s], [s, 0.0, -s]],
            None,
            &[0, 1, 2, 0, 2, 3],
            Some(m),
        );
        if point_light {
            g.lights
                .push(json!({"type": "point", "color": [1.0, 1.0, 1.0], "intensity": intensity}));
            g.nodes.push(json!({"translation": [0.0, h, 0.0], "extensions": {"KHR_lights_punctual": {"light": 0}}}));
        } else {
            // A directional light shines along its node's −Z.
            let q = glam::Quat::from_rotation_arc(-Vec3::Z, sun);
            g.lights
                .push(json!({"type": "directional", "color": [1.0, 1.0, 1.0], "intensity": e}));
            g.nodes.push(json!({"rotation": q.to_array(), "extensions": {"KHR_lights_punctual": {"light": 0}}}));
        }
        // Orthographic camera looking straight down: −Z of the node points along −Y, up along −Z.
        g.cameras.push(json!({"type": "orthographic", "orthographic": {"xmag": 1.5, "ymag": 1.5, "znear": 0.01, "zfar": 100.0}}));
        let down = glam::Quat::from_rotation_x(-std::f32::consts::FRAC_PI_2);
        g.nodes.push(
            json!({"camera": 0, "translation": [0.0, 5.0, 0.0], "rotation": down.to_array()}),
        );
        let path = g.write(&output_dir("direct"), "plane.gltf");
        let (w, hpx) = (64u32, 64u32);
        let scene = Scene::build(&spec(path, w, hpx, 2)).unwrap();
        let mut expected = Vec::new();
        for j in 0..hpx {
            for i in 0..w {
                let x = ((i as f32 + 0.5) / w as f32 * 2.0 - 1.0) * 1.5;
                let z = -((1.0 - (j as f32 + 0.5) / hpx as f32 * 2.0) * 1.5);
                let r2 = x * x + z * z + h * h;
                let irradiance = if point_light {
                    intensity * (h / r2.sqrt()) / r2
                } else {
                    e * (-sun.y)
                };
                expected.push([rho / std::f32::consts::PI * irradiance; 3]);
            }
        }
        for t in traversals(&gpu, "analytic_direct_lighting") {
            let img = render_frame_with(&gpu, &scene, 0, 16, t);
            let worst = img
                .iter()
                .zip(&expected)
                .map(|(a, b)| ((a[0] - b[0]) / b[0]).abs())
                .fold(0.0f32, f32::max);
            if worst > 2e-3 {
                let d = write_failure_images("direct", w, hpx, &img, &expected, 2.0);
                panic!(
                    "{t:?}, point light {point_light}: worst relative error {worst} (images in {})",
                    d.display()
                );
            }
        }
    }
}

/// A pixel's samples do not depend on the batch that carried them: alone, in a batch in order, and
/// shuffled among pixels of many frames with waves so small that pixels straddle them.
#[test]
fn batch_invariance_is_bit_exact() {
    let gpu = gpu();
    let mut s = SceneSpec::new(
        SceneSource::Cornell,
        0..48,
        RenderSettings {
            width: 40,
            height: 30,
            max_depth: 6,
            materials: Materials::Pbr,
            seed: 11,
            sampler: Default::default(),
        },
    );
    s.env = [0.1, 0.2, 0.3];
    let scene = Scene::build(&s).unwrap();
    let mut pixels = Vec::new();
    let mut h = 12345u32;
    for _ in 0..600 {
        h = h.wrapping_mul(1664525).wrapping_add(1013904223);
        pixels.push(PixelRef {
            frame: (h >> 8) % 48,
            x: (h >> 13) % 40,
            y: (h >> 20) % 30,
        });
    }
    pixels.sort_by_key(|p| (p.frame, p.y, p.x));
    pixels.dedup();
    let mut shuffled: Vec<usize> = (0..pixels.len()).collect();
    for i in (1..shuffled.len()).rev() {
        h = h.wrapping_mul(1664525).wrapping_add(1013904223);
        shuffled.swap(i, (h as usize) % (i + 1));
    }
    for traversal in traversals(&gpu, "batch_invariance_is_bit_exact") {
        let (first_sample, spp) = (5, 7);
        let mut big = renderer(&gpu, &scene, traversal);
        let in_order = big
            .render(&PixelBatch {
                first_samples: Vec::new(),
                pixels: pixels.clone(),
                first_sample,
                spp,
            })
            .unwrap();

        let mut small = Renderer::with_options(
            &gpu.device,
            &gpu.queue,
            &scene,
            RendererOptions {
                wave_paths: 64 * 5,
                chunk_pixels: 97,
                profile: false,
                traversal,
                ..RendererOptions::default()
            },
        )
        .unwrap();
        let batch: Vec<PixelRef> = shuffled.iter().map(|&i| pixels[i]).collect();
        let mixed = small
            .render(&PixelBatch {
                first_samples: Vec::new(),
                pixels: batch,
                first_sample,
                spp,
            })
            .unwrap();
        for (k, &i) in shuffled.iter().enumerate() {
            assert_eq!(
                mixed.sums[k].map(f32::to_bits),
                in_order.sums[i].map(f32::to_bits),
                "{traversal:?}: pixel {:?}",
                pixels[i]
            );
            assert_eq!(mixed.counts[k], in_order.counts[i]);
            assert_eq!(
                mixed.rays[k], in_order.rays[i],
                "{traversal:?}: rays of {:?}",
                pixels[i]
            );
        }
        // A pixel's rays are its samples' rays: summed over the batch, the renderer's counters.
        assert_eq!(
            in_order.rays.iter().map(|&r| r as u64).sum::<u64>(),
            in_order.work.rays + in_order.work.shadow_rays
        );
        // One sample per entry, as a sample tape is rendered: summed in index order in f32, each
        // pixel's samples are bit for bit what the batch of all of them gave it, and so are its rays
        // (the experiments' replay rests on this).
        let some: Vec<usize> = shuffled.iter().copied().take(40).collect();
        let singles = big
            .render(&PixelBatch {
                pixels: some
                    .iter()
                    .flat_map(|&i| std::iter::repeat_n(pixels[i], spp as usize))
                    .collect(),
                first_samples: some
                    .iter()
                    .flat_map(|_| first_sample..first_sample + spp)
                    .collect(),
                first_sample: 0,
                spp: 1,
            })
            .unwrap();
        for (j, &i) in some.iter().enumerate() {
            let (mut sum, mut count, mut rays) = ([0f32; 3], 0u32, 0u32);
            for k in j * spp as usize..(j + 1) * spp as usize {
                assert!(singles.counts[k] <= 1);
                for (s, x) in sum.iter_mut().zip(singles.sums[k]) {
                    *s += x;
                }
                count += singles.counts[k];
                rays += singles.rays[k];
            }
            assert_eq!(
                sum.map(f32::to_bits),
                in_order.sums[i].map(f32::to_bits),
                "{traversal:?}"
            );
            assert_eq!(
                (count, rays),
                (in_order.counts[i], in_order.rays[i]),
                "{traversal:?}"
            );
        }
        for &i in shuffled.iter().take(12) {
            let alone = big
                .render(&PixelBatch {
                    first_samples: Vec::new(),
                    pixels: vec![pixels[i]],
                    first_sample,
                    spp,
                })
                .unwrap();
            assert_eq!(
                alone.sums[0].map(f32::to_bits),
                in_order.sums[i].map(f32::to_bits),
                "{traversal:?}: pixel {:?} alone",
                pixels[i]
            );
        }
        assert!(
            in_order.sums.iter().any(|s| s[0] > 0.0),
            "the batch rendered something"
        );
        assert_eq!(in_order.work.samples, pixels.len() as u64 * spp as u64);
        assert_eq!(
            in_order.work, mixed.work,
            "work counters do not depend on the batching"
        );
    }
}

/// Per-pixel first samples (an adaptive job) give each pixel exactly what a batch of its own first
/// sample gives it, bit for bit — also for a pixel that appears twice with consecutive ranges, whose
/// two results add up to one render of both ranges; a list of the wrong length is refused.
#[test]
fn per_pixel_first_samples_are_the_pixels_own_sequences() {
    let gpu = gpu();
    let scene = Scene::build(&SceneSpec::new(
        SceneSource::Cornell,
        0..4,
        RenderSettings {
            width: 16,
            height: 12,
            max_depth: 5,
            ..Default::default()
        },
    ))
    .unwrap();
    let mut r = Renderer::with_options(
        &gpu.device,
        &gpu.queue,
        &scene,
        RendererOptions {
            wave_paths: 64 * 3,
            chunk_pixels: 5,
            profile: false,
            ..RendererOptions::default()
        },
    )
    .unwrap();
    let spp = 3;
    let px = |i: u32| PixelRef {
        frame: i % 4,
        x: (i * 7) % 16,
        y: (i * 5) % 12,
    };
    let mut pixels: Vec<PixelRef> = (0..23).map(px).collect();
    let mut firsts: Vec<u32> = (0..23).map(|i| (i * 11) % 40).collect();
    // Pixel 0 again, with the samples right after its first range.
    pixels.push(px(0));
    firsts.push(firsts[0] + spp);
    let adaptive = r
        .render(&PixelBatch {
            pixels: pixels.clone(),
            first_sample: 0,
            spp,
            first_samples: firsts.clone(),
        })
        .unwrap();
    for (k, (&p, &f)) in pixels.iter().zip(&firsts).enumerate() {
        let alone = r
            .render(&PixelBatch {
                pixels: vec![p],
                first_sample: f,
                spp,
                first_samples: Vec::new(),
            })
            .unwrap();
        assert_eq!(
            adaptive.sums[k].map(f32::to_bits),
            alone.sums[0].map(f32::to_bits),
            "pixel {p:?} from sample {f}"
        );
        assert_eq!(adaptive.counts[k], alone.counts[0]);
    }
    let both = r
        .render(&PixelBatch {
            pixels: vec![px(0)],
            first_sample: firsts[0],
            spp: 2 * spp,
            first_samples: Vec::new(),
        })
        .unwrap();
    let last = pixels.len() - 1;
    for c in 0..3 {
        let two = adaptive.sums[0][c] + adaptive.sums[last][c];
        assert!(
            (two - both.sums[0][c]).abs() <= 1e-5 * both.sums[0][c].abs().max(1.0),
            "two consecutive ranges {two} vs one {}",
            both.sums[0][c]
        );
    }
    assert!(
        adaptive.sums.iter().any(|s| s[0] > 0.0),
        "something rendered"
    );
    let wrong = r.render(&PixelBatch {
        pixels: pixels.clone(),
        first_sample: 0,
        spp,
        first_samples: vec![0; 3],
    });
    assert!(
        matches!(
            wrong,
            Err(gridlight_renderer::RenderError::FirstSamples {
                firsts: 3,
                pixels: 24
            })
        ),
        "{wrong:?}"
    );
}

/// Pixels outside the image or the frame range and empty sample ranges are refused, not rendered.
#[test]
fn bad_batches_are_refused() {
    let gpu = gpu();
    let scene = Scene::build(&SceneSpec::new(
        SceneSource::Cornell,
        3..5,
        RenderSettings {
            width: 8,
            height: 8,
            ..Default::default()
        },
    ))
    .unwrap();
    let mut r = Renderer::new(&gpu.device, &gpu.queue, &scene).unwrap();
    for p in [
        PixelRef {
            frame: 5,
            x: 0,
            y: 0,
        },
        PixelRef {
            frame: 2,
            x: 0,
            y: 0,
        },
        PixelRef {
            frame: 3,
            x: 8,
            y: 0,
        },
    ] {
        let e = r
            .render(&PixelBatch {
                first_samples: Vec::new(),
                pixels: vec![p],
                first_sample: 0,
                spp: 1,
            })
            .unwrap_err();
        assert!(e.to_string().contains("outside"), "{e}");
    }
    let ok = vec![PixelRef {
        frame: 4,
        x: 7,
        y: 7,
    }];
    assert!(
        r.render(&PixelBatch {
            first_samples: Vec::new(),
            pixels: ok.clone(),
            first_sample: 0,
            spp: 0
        })
        .is_err()
    );
    assert!(
        r.render(&PixelBatch {
            first_samples: Vec::new(),
            pixels: ok.clone(),
            first_sample: u32::MAX,
            spp: 2
        })
        .is_err()
    );
    assert_eq!(
        r.render(&PixelBatch {
            first_samples: Vec::new(),
            pixels: vec![],
            first_sample: 0,
            spp: 4
        })
        .unwrap()
        .sums
        .len(),
        0
    );
}

/// Irradiance form factor of the rectangle [x0, x1] × [z0, z1] in the plane y = h, facing down, seen
/// from the origin of the plane y = 0 facing up (both parallel): the exact corner formula, added up by
/// superposition (it is odd in each coordinate). A Lambert floor of albedo ρ under such an emitter of
/// radiance L reflects ρ · L · F.
fn rect_form_factor(x0: f64, x1: f64, z0: f64, z1: f64, h: f64) -> f64 {
    let f = |a: f64, b: f64| {
        let (a, b) = (a / h, b / h);
        let (sa, sb) = ((1.0 + a * a).sqrt(), (1.0 + b * b).sqrt());
        (a / sa * (b / sa).atan() + b / sb * (a / sb).atan()) / (2.0 * std::f64::consts::PI)
    };
    f(x1, z1) - f(x0, z1) - f(x1, z0) + f(x0, z0)
}

/// A rectangle at height `h` cut into `cols` × `rows` cells whose widths and depths grow across it by up
/// to 1 + `spread` each (so the triangles' areas, and their light-selection weights, span up to
/// (1 + spread)²), two triangles a cell, facing down.
fn emitter_grid(
    x: (f32, f32),
    z: (f32, f32),
    h: f32,
    cols: usize,
    rows: usize,
    spread: f64,
) -> (Vec<[f32; 3]>, Vec<u32>) {
    let edges = |lo: f32, hi: f32, n: usize| -> Vec<f32> {
        // Cell k has width ∝ 1 + spread·(k/n)²: small cells at one end, large at the other.
        let w: Vec<f64> = (0..n)
            .map(|k| 1.0 + spread * (k as f64 / n as f64).powi(2))
            .collect();
        let total: f64 = w.iter().sum();
        let mut acc = 0.0;
        let mut e = vec![lo];
        for wk in &w[..n - 1] {
            acc += wk;
            e.push(lo + (hi - lo) * (acc / total) as f32);
        }
        e.push(hi);
        e
    };
    let (xs, zs) = (edges(x.0, x.1, cols), edges(z.0, z.1, rows));
    let mut p = Vec::new();
    for &zj in &zs {
        for &xi in &xs {
            p.push([xi, h, zj]);
        }
    }
    let at = |i: usize, j: usize| (j * (cols + 1) + i) as u32;
    let mut idx = Vec::new();
    for j in 0..rows {
        for i in 0..cols {
            let (v00, v10, v01, v11) = (at(i, j), at(i + 1, j), at(i, j + 1), at(i + 1, j + 1));
            // Both wound so that e1 × e2 points down (−Y): the emitting side faces the floor.
            idx.extend_from_slice(&[v00, v10, v01, v10, v11, v01]);
        }
    }
    (p, idx)
}

/// A floor (albedo ρ, y = 0) and what `add` puts above it, seen from `eye` through a 0.01° lens aimed at
/// the floor's origin, so every pixel sees that one point: the mean over all pixels at depth 2 (direct
/// light only), with no sample dropped.
fn floor_point_radiance(
    name: &str,
    rho: f32,
    eye: Vec3,
    add: impl FnOnce(&mut GltfBuilder),
) -> f64 {
    floor_point_radiance_with(name, rho, eye, add, Traversal::Software)
}

/// [`floor_point_radiance`] with `traversal`.
fn floor_point_radiance_with(
    name: &str,
    rho: f32,
    eye: Vec3,
    add: impl FnOnce(&mut GltfBuilder),
    traversal: Traversal,
) -> f64 {
    let gpu = gpu();
    let mut g = GltfBuilder::default();
    let floor = g.material([rho; 3], [0.0; 3]);
    let s = 4.0;
    g.mesh(
        &[[-s, 0.0, -s], [-s, 0.0, s], [s, 0.0, s], [s, 0.0, -s]],
        None,
        &[0, 1, 2, 0, 2, 3],
        Some(floor),
    );
    add(&mut g);
    let path = g.write(&output_dir(name), "scene.gltf");
    let mut sp = spec(path, 64, 64, 2);
    sp.camera = CameraOverride::LookAt(LookAt {
        eye,
        target: Vec3::ZERO,
        up: Vec3::Z,
        yfov: 0.01,
    });
    let scene = Scene::build(&sp).unwrap();
    let img = render_frame_with(&gpu, &scene, 0, 64, traversal);
    channel_means(&img)[0]
}

/// NEE over 2^18 emissive triangles whose areas span a factor 10⁴, the smallest right above the lit
/// point: the alias table's bin and coin must reproduce the stored pmf, so the estimate matches the exact
/// form factor of the whole rectangle within 0.5 %. (The old pick took its coin from the fraction of a
/// 24-bit u·n — with 2^18 lights only 64 coin values, each bin's own share up to 1/64 high. Measured
/// here, that bias stays within the noise, +0.04 %: with a diffuse receiver MIS gives light sampling a
/// small share of this integral. The pick itself is tested by `the_alias_pick_draws_the_stored_pmf`,
/// which rejects the old coin.)
#[test]
fn a_quarter_million_small_emitters_light_a_point_exactly() {
    let (rho, le, h) = (0.5f32, 2.0f32, 0.3f32);
    let (x, z) = ((-0.3f32, 3.0f32), (-0.3f32, 3.0f32));
    let (cols, rows) = (512, 256);
    let got = floor_point_radiance("many_emitters", rho, Vec3::new(0.05, 0.2, 0.02), |g| {
        let m = g.material([0.0; 3], [le; 3]);
        let (p, i) = emitter_grid(x, z, h, cols, rows, 99.0);
        assert_eq!(i.len() / 3, 1 << 18);
        g.mesh(&p, None, &i, Some(m));
    });
    let f = rect_form_factor(x.0 as f64, x.1 as f64, z.0 as f64, z.1 as f64, h as f64);
    let want = rho as f64 * le as f64 * f;
    let rel = (got - want).abs() / want;
    eprintln!(
        "{} triangles: {got:.6} vs exact {want:.6} (relative {rel:.5})",
        2 * cols * rows
    );
    assert!(
        rel < 0.005,
        "mean {got} vs exact {want}: relative error {rel}"
    );
}

/// The test kernel appended to the shade module, so `pick_light` is the renderer's own function in the
/// module the renderer compiles: thread t draws `per_thread` picks, pick j from PCG4D(j, seed) — the bin
/// from all 32 bits of one word and the coin from another, as `sample_light` passes them — and counts
/// the light it chose. Bindings 30 and 31 of group 0 are unused by the kernels.
const PICK_KERNEL: &str = r#"
// ---- alias pick test ----
struct PickTest {
    per_thread: u32,
    seed: u32,
    pad0: u32,
    pad1: u32,
}
@group(0) @binding(30) var<uniform> pick_test: PickTest;
@group(0) @binding(31) var<storage, read_write> pick_counts: array<atomic<u32>>;

@compute @workgroup_size(64)
fn pick_histogram(@builtin(global_invocation_id) gid: vec3<u32>) {
    for (var k = 0u; k < pick_test.per_thread; k++) {
        let j = gid.x * pick_test.per_thread + k;
        let h = pcg4d(vec4<u32>(j, pick_test.seed, 0x2545f491u, 0x9e3779b9u));
        let pick = pick_light(h.x, to_unit(h).w);
        atomicAdd(&pick_counts[bitcast<u32>(pick.x)], 1u);
    }
}
"#;

/// Runs the renderer's `pick_light` over `table` for `threads · per_thread` picks: how often it chose
/// each entry.
fn gpu_pick_counts(
    gpu: &gridlight_renderer::Gpu,
    table: &[GpuAliasEntry],
    threads: u32,
    per_thread: u32,
    seed: u32,
) -> Vec<u64> {
    use wgpu::util::DeviceExt;
    let device = &gpu.device;
    let src = format!(
        "{}\n{PICK_KERNEL}",
        gridlight_renderer::shaders::module_source("shade.wgsl")
    );
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("pick test"),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some("pick test"),
        layout: None,
        module: &module,
        entry_point: Some("pick_histogram"),
        compilation_options: Default::default(),
        cache: None,
    });
    let mut params: GpuParams = bytemuck::Zeroable::zeroed();
    params.n_lights = table.len() as u32;
    let uniform = |contents: &[u8]| {
        device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: None,
            contents,
            usage: wgpu::BufferUsages::UNIFORM,
        })
    };
    let params_buf = uniform(bytemuck::bytes_of(&params));
    let test_buf = uniform(bytemuck::cast_slice(&[per_thread, seed, 0, 0]));
    let table_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("alias table"),
        contents: bytemuck::cast_slice(table),
        usage: wgpu::BufferUsages::STORAGE,
    });
    let bytes = table.len() as u64 * 4;
    let counts_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("pick counts"),
        contents: &vec![0u8; bytes as usize],
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
    });
    let readback = device.create_buffer(&wgpu::BufferDescriptor {
        label: None,
        size: bytes,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: None,
        layout: &pipeline.get_bind_group_layout(0),
        entries: &[
            wgpu::BindGroupEntry {
                binding: 0,
                resource: params_buf.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 12,
                resource: table_buf.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 30,
                resource: test_buf.as_entire_binding(),
            },
            wgpu::BindGroupEntry {
                binding: 31,
                resource: counts_buf.as_entire_binding(),
            },
        ],
    });
    let mut enc = device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &group, &[]);
        pass.dispatch_workgroups(threads / 64, 1, 1);
    }
    enc.copy_buffer_to_buffer(&counts_buf, 0, &readback, 0, bytes);
    gpu.queue.submit([enc.finish()]);
    if let Some(e) = pollster::block_on(scope.pop()) {
        panic!("the pick kernel: {e}");
    }
    let slice = readback.slice(..);
    slice.map_async(wgpu::MapMode::Read, |r| r.expect("map"));
    device.poll(wgpu::PollType::wait_indefinitely()).unwrap();
    let counts: Vec<u64> = bytemuck::cast_slice::<u8, u32>(&slice.get_mapped_range().unwrap())
        .iter()
        .map(|&c| c as u64)
        .collect();
    counts
}

/// The distribution an alias table encodes, from its q and alias columns alone (as the upload's own
/// test reads it): entry i is drawn with (q_i + Σ_{j: alias_j = i} (1 − q_j)) / n.
fn alias_pmf(table: &[GpuAliasEntry]) -> Vec<f64> {
    let n = table.len() as f64;
    let mut p = vec![0.0f64; table.len()];
    for (i, e) in table.iter().enumerate() {
        p[i] += e.q as f64 / n;
        p[e.alias_index as usize] += (1.0 - e.q as f64) / n;
    }
    p
}

/// Pearson's χ² of `counts` against `pmf`, with cells pooled (in pmf order, so that a bias shared by
/// the light entries stays in their pooled cell) until each expects at least `min_expected`; returns
/// (χ², degrees of freedom, z) where z is the Wilson–Hilferty normal deviate of χ² — p < 10⁻⁶ is
/// z > 4.753. A count in a cell of pmf 0 is an infinite χ².
fn chi_square(counts: &[u64], pmf: &[f64], min_expected: f64) -> (f64, usize, f64) {
    let n = counts.iter().sum::<u64>() as f64;
    let mut order: Vec<usize> = (0..pmf.len()).collect();
    order.sort_by(|&a, &b| pmf[a].total_cmp(&pmf[b]));
    // (observed, expected) per pooled cell; a short last cell joins the one before it.
    let mut cells: Vec<(f64, f64)> = Vec::new();
    let mut open = (0.0f64, 0.0f64);
    for &i in &order {
        if pmf[i] == 0.0 {
            if counts[i] > 0 {
                return (f64::INFINITY, 0, f64::INFINITY);
            }
            continue;
        }
        open.0 += counts[i] as f64;
        open.1 += pmf[i] * n;
        if open.1 >= min_expected {
            cells.push(open);
            open = (0.0, 0.0);
        }
    }
    match cells.last_mut() {
        Some(last) => {
            last.0 += open.0;
            last.1 += open.1;
        }
        None => cells.push(open),
    }
    let chi2: f64 = cells.iter().map(|&(o, e)| (o - e) * (o - e) / e).sum();
    let d = (cells.len() - 1) as f64;
    let z = ((chi2 / d).cbrt() - (1.0 - 2.0 / (9.0 * d))) / (2.0 / (9.0 * d)).sqrt();
    (chi2, cells.len() - 1, z)
}

/// The pick before the fix (`pick_light(u)` up to 6f9acd1): bin and coin from one 24-bit u, the coin
/// being the fraction of u·n in f32.
fn old_pick(table: &[GpuAliasEntry], u: f32) -> usize {
    let n = table.len() as u32;
    let x = u * n as f32;
    let i = (x as u32).min(n - 1);
    let e = table[i as usize];
    if x - (i as f32) < e.q {
        i as usize
    } else {
        e.alias_index as usize
    }
}

/// The deliberately uneven weights: log-uniform over [10⁻³, 1] from a fixed LCG.
fn uneven_weights(n: usize, seed: u64) -> Vec<f32> {
    let mut x = seed;
    (0..n)
        .map(|_| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (x >> 11) as f64 / (1u64 << 53) as f64;
            10f64.powf(-3.0 * u) as f32
        })
        .collect()
}

/// The light pick itself, run on the device as the renderer compiles it: over alias tables of uneven
/// weights (log-uniform over 10⁻³..1), 2^24 picks from hashed inputs (fixed seeds, so deterministic)
/// must follow the distribution the table stores, by a χ² test that fails at p < 10⁻⁶ (z > 4.753).
/// The stored pmf column must be that same distribution (NEE divides by it). The test has power: the
/// old pick (coin from the fraction of a 24-bit u·n), drawn as often on the host from uniform 24-bit
/// u, is rejected by the same test on the 2^18-entry table — where its coin has 6 bits, as in
/// `a_quarter_million_small_emitters_light_a_point_exactly`. Measured on lavapipe: the pick gives
/// z = −0.01, 0.40, 0.88 on the 300-, 2^16- and 2^18-entry tables; the old pick z = 0.29, 7.45, 46.9
/// (on 300 entries its 16-bit coin hides the bias from any affordable count; only the 2^18 row is
/// asserted, with the widest margin). A pick whose coin compares against 0.99·q fails at z = 11.3 on
/// the 300 entries.
#[test]
fn the_alias_pick_draws_the_stored_pmf() {
    const Z_FAIL: f64 = 4.753; // p = 10⁻⁶, one-sided
    let gpu = gpu();
    let (threads, per_thread) = (1u32 << 16, 1u32 << 8);
    for (n, seed, old_rejected) in [
        (300usize, 11u32, false),
        (1 << 16, 12, false),
        (1 << 18, 13, true),
    ] {
        let weights = uneven_weights(n, seed as u64);
        let table = gridlight_renderer::upload::alias_table(&weights);
        let pmf = alias_pmf(&table);
        let total: f64 = weights.iter().map(|&w| w as f64).sum();
        for (i, e) in table.iter().enumerate() {
            let want = weights[i] as f64 / total;
            assert!(
                (pmf[i] - want).abs() <= 1e-6 * want && (e.pmf as f64 - want).abs() <= 1e-6 * want,
                "{n} entries, entry {i}: q/alias give {}, the pmf column {}, the weights {want}",
                pmf[i],
                e.pmf
            );
        }
        let t = std::time::Instant::now();
        let counts = gpu_pick_counts(&gpu, &table, threads, per_thread, seed);
        let secs = t.elapsed().as_secs_f64();
        assert_eq!(
            counts.iter().sum::<u64>(),
            threads as u64 * per_thread as u64
        );
        let (chi2, df, z) = chi_square(&counts, &pmf, 20.0);
        eprintln!(
            "{n} entries, {} picks on the device ({secs:.2} s): χ² = {chi2:.1} on {df} degrees of freedom, z = {z:.2}",
            counts.iter().sum::<u64>()
        );
        assert!(
            z < Z_FAIL,
            "{n} entries: the pick does not follow the stored pmf: χ² = {chi2:.1} on {df} df (z = {z:.2})"
        );
        // The old pick, drawn as often from uniform 24-bit u (SplitMix64 on the host): what this test
        // would have measured of it on the device.
        let mut old = vec![0u64; n];
        let mut x = 0x9e37_79b9_7f4a_7c15u64 ^ seed as u64;
        for _ in 0..threads as u64 * per_thread as u64 {
            x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
            let mut z = x;
            z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
            z ^= z >> 31;
            old[old_pick(&table, (z >> 40) as f32 / 16_777_216.0)] += 1;
        }
        let (chi2, df, z) = chi_square(&old, &pmf, 20.0);
        // Its bias alone: χ² of its exact distribution (every 24-bit u once) — the non-centrality
        // that sampling noise (≈ df) adds to.
        let mut exact = vec![0u64; n];
        for m in 0..1u32 << 24 {
            exact[old_pick(&table, m as f32 / 16_777_216.0)] += 1;
        }
        let (bias, _, _) = chi_square(&exact, &pmf, 20.0);
        eprintln!(
            "{n} entries, the old pick drawn as often: χ² = {chi2:.1} on {df} degrees of freedom, z = {z:.2} (its bias alone: {bias:.1})"
        );
        if old_rejected {
            assert!(
                z > Z_FAIL,
                "{n} entries: the test cannot tell the old pick from the stored pmf: χ² = {chi2:.1} on {df} df (z = {z:.2})"
            );
        }
    }
}

/// A blended emitter lights by its opacity, a masked one by its cut-out (none below the cutoff, all
/// above): BSDF rays pass through transparent points, so light sampling must weight them the same way.
/// Under ray queries the emitters are alpha-tested geometry whose candidates the shader confirms.
#[test]
fn blended_and_masked_emitters_light_by_their_opacity() {
    for t in traversals(&gpu(), "blended_and_masked_emitters_light_by_their_opacity") {
        blended_and_masked_emitters_with(t);
    }
}

fn blended_and_masked_emitters_with(traversal: Traversal) {
    let (rho, le, h) = (0.5f32, 3.0f32, 0.5f32);
    let (x, z) = ((-0.8f32, 0.6f32), (-0.5f32, 0.9f32));
    let f = rect_form_factor(x.0 as f64, x.1 as f64, z.0 as f64, z.1 as f64, h as f64);
    let opaque = rho as f64 * le as f64 * f;
    for (mode, alpha, opacity) in [
        ("BLEND", 0.4f32, 0.4f64),
        ("MASK", 0.3, 0.0),
        ("MASK", 0.7, 1.0),
    ] {
        let got = floor_point_radiance_with(
            "alpha_emitters",
            rho,
            Vec3::new(0.05, 0.3, 0.02),
            |g| {
                let m = g.material([0.8; 3], [le; 3]);
                g.materials[m]["alphaMode"] = json!(mode);
                g.materials[m]["alphaCutoff"] = json!(0.5);
                g.materials[m]["pbrMetallicRoughness"]["baseColorFactor"] =
                    json!([0.8, 0.8, 0.8, alpha]);
                let (p, i) = emitter_grid(x, z, h, 8, 8, 9.0);
                g.mesh(&p, None, &i, Some(m));
            },
            traversal,
        );
        let want = opaque * opacity;
        eprintln!("{traversal:?}: {mode} alpha {alpha}: {got:.6} vs {want:.6}");
        assert!(
            (got - want).abs() <= 0.005 * opaque,
            "{traversal:?}: {mode} with alpha {alpha}: {got} vs {want} (fully opaque: {opaque})"
        );
    }
}

/// A tiny, very bright emitter: its light pdf (~10²⁰) squared overflows f32, and the power heuristic
/// computed from squares gave NaN, so every light sample of it was lost (and BSDF rays never find it).
/// Its light must arrive as the point-source answer L·A·cos·cos / r².
#[test]
fn a_tiny_bright_emitter_is_not_lost_to_the_power_heuristic() {
    let (rho, a) = (0.5f32, 2e-10f32);
    let (le, h) = (1e20f32, 1.0f32);
    let got = floor_point_radiance("tiny_emitter", rho, Vec3::new(0.3, 0.4, 0.0), |g| {
        let m = g.material([0.0; 3], [le; 3]);
        // e1 × e2 points down: emits toward the floor.
        g.mesh(
            &[[0.0, h, 0.0], [a, h, 0.0], [0.0, h, a]],
            None,
            &[0, 1, 2],
            Some(m),
        );
    });
    let area = 0.5 * (a as f64) * (a as f64);
    let want = rho as f64 / std::f64::consts::PI * le as f64 * area / (h as f64 * h as f64);
    let rel = (got - want).abs() / want;
    eprintln!("tiny emitter: {got:.6e} vs {want:.6e} (relative {rel:.5})");
    assert!(rel < 0.005, "{got} vs {want}");
}

/// A sample is a pure function of (scene, absolute frame, pixel, sample index, seed): the same frame
/// rendered from scenes built for different frame ranges is bit-identical. The scene has what a range
/// could leak into: an animated emitter (light-selection weights), a moving point light, moving
/// geometry (bounds, hence ray epsilons and the directional light's power) and no camera (the
/// automatic camera is framed from the bounds).
#[test]
fn a_sample_does_not_depend_on_the_frame_range() {
    let gpu = gpu();
    let mut g = GltfBuilder::default();
    let grey = g.material([0.6; 3], [0.0; 3]);
    let glow = g.material([0.2; 3], [4.0, 3.0, 2.0]);
    g.mesh(
        &[
            [-2.0, 0.0, -2.0],
            [-2.0, 0.0, 2.0],
            [2.0, 0.0, 2.0],
            [2.0, 0.0, -2.0],
        ],
        None,
        &[0, 1, 2, 0, 2, 3],
        Some(grey),
    );
    let (p, i) = sphere(0.3, 8, 16, false);
    let ball = g.mesh(&p, None, &i, Some(glow));
    g.animate(
        ball,
        "translation",
        &[0.0, 0.25, 0.5],
        &[[-1.0, 0.5, 0.0], [0.0, 1.5, 0.5], [1.2, 0.4, -0.5]],
    );
    g.animate(ball, "scale", &[0.0, 0.5], &[[0.5; 3], [2.0; 3]]);
    let (p, i) = sphere(0.2, 6, 12, false);
    let rock = g.mesh(&p, None, &i, Some(grey));
    g.animate(
        rock,
        "translation",
        &[0.1, 0.4],
        &[[0.5, 0.2, 0.5], [-0.5, 2.5, -1.0]],
    );
    g.lights
        .push(json!({"type": "point", "color": [1.0, 0.9, 0.8], "intensity": 3.0}));
    g.nodes.push(json!({"translation": [0.0, 2.0, 1.0], "extensions": {"KHR_lights_punctual": {"light": 0}}}));
    let lamp = g.nodes.len() - 1;
    g.animate(
        lamp,
        "translation",
        &[0.0, 0.5],
        &[[0.0, 2.0, 1.0], [1.0, 1.0, -1.0]],
    );
    g.lights
        .push(json!({"type": "directional", "color": [0.3, 0.3, 0.4], "intensity": 1.0}));
    g.nodes.push(json!({"rotation": glam::Quat::from_rotation_x(-1.0).to_array(), "extensions": {"KHR_lights_punctual": {"light": 1}}}));
    let file = g.write(&output_dir("range_invariance"), "animated.gltf");
    // A skinned, morphed quad: each frame's pose is that frame's own mesh and tree, and the range's
    // other frames must not change it.
    let skinned = skinned_quad().write(&output_dir("range_invariance"), "skinned.gltf");
    let settings = RenderSettings {
        width: 24,
        height: 18,
        max_depth: 5,
        materials: Materials::Pbr,
        seed: 7,
        sampler: Default::default(),
    };
    let frame_of = |source: SceneSource, range: std::ops::Range<u32>, f: u32, t: Traversal| {
        let mut s = SceneSpec::new(source, range, settings.clone());
        s.env = [0.05, 0.05, 0.1];
        let scene = Scene::build(&s).unwrap();
        let mut r = renderer(&gpu, &scene, t);
        let pixels: Vec<PixelRef> = (0..settings.height)
            .flat_map(|y| (0..settings.width).map(move |x| PixelRef { frame: f, x, y }))
            .collect();
        let res = r
            .render(&PixelBatch {
                first_samples: Vec::new(),
                pixels,
                first_sample: 3,
                spp: 4,
            })
            .unwrap();
        res.sums
            .iter()
            .map(|s| s.map(f32::to_bits))
            .collect::<Vec<_>>()
    };
    for (source, f, ranges) in [
        (
            SceneSource::File(file.clone()),
            5,
            vec![0..12, 5..6, 3..9, 4..40],
        ),
        (
            SceneSource::File(file.clone()),
            9,
            vec![9..10, 0..12, 8..11],
        ),
        // The issue's own case: builtin:cornell, frame 1 of 0..3 and of 1..2.
        (SceneSource::Cornell, 1, vec![0..3, 1..2]),
        (
            SceneSource::File(skinned.clone()),
            10,
            vec![0..24, 10..11, 6..13],
        ),
    ] {
        // Under ray queries the TLAS itself differs between ranges (the animated instances' runs of
        // frames), and the sample must not.
        for t in traversals(&gpu, "a_sample_does_not_depend_on_the_frame_range") {
            let first = frame_of(source.clone(), ranges[0].clone(), f, t);
            assert!(
                first.iter().any(|s| s[0] != 0),
                "frame {f} rendered something"
            );
            for r in &ranges[1..] {
                let other = frame_of(source.clone(), r.clone(), f, t);
                let differ = first.iter().zip(&other).filter(|(a, b)| a != b).count();
                assert_eq!(
                    differ, 0,
                    "{t:?}, {source:?}: frame {f} built for {:?} and for {r:?} differs in {differ} pixels",
                    ranges[0]
                );
            }
        }
    }
}

/// Per-pixel estimates of one point under a square emitter: every pixel (a 0.01° lens) sees the same
/// floor point, so the spread of the pixels' means is the estimator's variance at `spp` samples.
fn point_estimates(sampler: Sampler, spps: &[u32]) -> (f64, Vec<(f64, f64)>) {
    let gpu = gpu();
    let (rho, le, h) = (0.5f32, 2.0f32, 0.5f32);
    let (x, z) = ((-0.4f32, 0.9f32), (-0.6f32, 0.7f32));
    let mut g = GltfBuilder::default();
    let floor = g.material([rho; 3], [0.0; 3]);
    let s = 4.0;
    g.mesh(
        &[[-s, 0.0, -s], [-s, 0.0, s], [s, 0.0, s], [s, 0.0, -s]],
        None,
        &[0, 1, 2, 0, 2, 3],
        Some(floor),
    );
    let m = g.material([0.0; 3], [le; 3]);
    let (p, i) = emitter_grid(x, z, h, 1, 1, 0.0);
    g.mesh(&p, None, &i, Some(m));
    let path = g.write(&output_dir("sampler_convergence"), "scene.gltf");
    let mut sp = spec(path, 64, 64, 2);
    sp.settings.sampler = sampler;
    sp.camera = CameraOverride::LookAt(LookAt {
        eye: Vec3::new(0.05, 0.2, 0.02),
        target: Vec3::ZERO,
        up: Vec3::Z,
        yfov: 0.01,
    });
    let scene = Scene::build(&sp).unwrap();
    let mut r = Renderer::new(&gpu.device, &gpu.queue, &scene).unwrap();
    let pixels: Vec<PixelRef> = (0..64)
        .flat_map(|y| (0..64).map(move |x| PixelRef { frame: 0, x, y }))
        .collect();
    let stats = spps
        .iter()
        .map(|&spp| {
            let res = r
                .render(&PixelBatch {
                    first_samples: Vec::new(),
                    pixels: pixels.clone(),
                    first_sample: 0,
                    spp,
                })
                .unwrap();
            let v: Vec<f64> = res.sums.iter().map(|s| s[0] as f64 / spp as f64).collect();
            let mean = v.iter().sum::<f64>() / v.len() as f64;
            let var = v.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (v.len() - 1) as f64;
            (mean, var)
        })
        .collect();
    let f = rect_form_factor(x.0 as f64, x.1 as f64, z.0 as f64, z.1 as f64, h as f64);
    (rho as f64 * le as f64 * f, stats)
}

/// `independent` draws every sample from a hash: unbiased, and its variance falls as 1/n exactly
/// (whichever indices a pixel holds); Owen-scrambled Sobol is as noisy at one sample and far less at
/// 64. Over 4096 pixels the variance estimates carry a few % of noise; the bands are ±25–33 %.
#[test]
fn independent_samples_converge_as_one_over_n_and_owen_sobol_faster() {
    let spps = [1u32, 4, 64];
    let (want, ind) = point_estimates(Sampler::Independent, &spps);
    let (_, sob) = point_estimates(Sampler::OwenSobol, &spps);
    eprintln!("exact {want:.5}; independent (mean, var) {ind:?}; owen-sobol {sob:?}");
    for (k, &spp) in spps.iter().enumerate() {
        for (name, st) in [("independent", ind[k]), ("owen-sobol", sob[k])] {
            let se = (st.1 / 4096.0).sqrt();
            assert!(
                (st.0 - want).abs() < 5.0 * se + 1e-4 * want,
                "{name} at {spp} spp: mean {} vs exact {want} (standard error {se})",
                st.0
            );
        }
    }
    let ratio = |a: (f64, f64), b: (f64, f64)| a.1 / b.1;
    let r4 = ratio(ind[0], ind[1]);
    let r64 = ratio(ind[0], ind[2]);
    assert!(
        (3.0..5.3).contains(&r4),
        "independent variance 1 → 4 spp fell ×{r4} (want ×4)"
    );
    assert!(
        (48.0..85.0).contains(&r64),
        "independent variance 1 → 64 spp fell ×{r64} (want ×64)"
    );
    let one = ratio(ind[0], sob[0]);
    assert!(
        (0.75..1.33).contains(&one),
        "at 1 spp the samplers' variances differ ×{one}"
    );
    let at64 = ratio(ind[2], sob[2]);
    assert!(
        at64 > 4.0,
        "at 64 spp Owen-Sobol's variance is only ×{at64} below independent's"
    );
}
