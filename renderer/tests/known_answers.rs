//! Known-answer tests on the real kernels (lavapipe in CI): white furnaces, analytic direct lighting,
//! and the batch invariance that the master's scheduling rests on.

mod common;

use common::*;
use glam::Vec3;
use gridlight_renderer::{
    CameraOverride, LookAt, Materials, PixelBatch, PixelRef, RenderSettings, Renderer,
    RendererOptions, Sampler, Scene, SceneSource, SceneSpec,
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
    let img = render_frame(&gpu, &scene, 0, 16);
    let worst = img
        .iter()
        .flatten()
        .map(|&v| ((v - 0.5) / 0.5).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst <= 1e-3,
        "worst relative deviation from the environment: {worst}"
    );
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
    let img = render_frame(&gpu, &scene, 0, 64);
    let expected = le * (1.0 - a.powi(depth as i32)) / (1.0 - a);
    let mean = channel_means(&img);
    for c in mean {
        let rel = (c as f32 - expected).abs() / expected;
        assert!(
            rel < 0.01,
            "mean {c} vs analytic {expected} (relative {rel})"
        );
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
        let img = render_frame(&gpu, &scene, 0, 16);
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
        let worst = img
            .iter()
            .zip(&expected)
            .map(|(a, b)| ((a[0] - b[0]) / b[0]).abs())
            .fold(0.0f32, f32::max);
        if worst > 2e-3 {
            let d = write_failure_images("direct", w, hpx, &img, &expected, 2.0);
            panic!(
                "point light {point_light}: worst relative error {worst} (images in {})",
                d.display()
            );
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
    let (first_sample, spp) = (5, 7);
    let mut big = Renderer::new(&gpu.device, &gpu.queue, &scene).unwrap();
    let in_order = big
        .render(&PixelBatch {
            first_samples: Vec::new(),
            pixels: pixels.clone(),
            first_sample,
            spp,
        })
        .unwrap();

    let mut shuffled: Vec<usize> = (0..pixels.len()).collect();
    for i in (1..shuffled.len()).rev() {
        h = h.wrapping_mul(1664525).wrapping_add(1013904223);
        shuffled.swap(i, (h as usize) % (i + 1));
    }
    let mut small = Renderer::with_options(
        &gpu.device,
        &gpu.queue,
        &scene,
        RendererOptions {
            wave_paths: 64 * 5,
            chunk_pixels: 97,
            profile: false,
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
            "pixel {:?}",
            pixels[i]
        );
        assert_eq!(mixed.counts[k], in_order.counts[i]);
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
            "pixel {:?} alone",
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
    let img = render_frame(&gpu, &scene, 0, 64);
    channel_means(&img)[0]
}

/// NEE over 2^18 emissive triangles whose areas span a factor 10⁴, the smallest right above the lit
/// point: the alias table's bin and coin must reproduce the stored pmf, so the estimate matches the exact
/// form factor of the whole rectangle within 0.5 %. (The old pick took its coin from the fraction of a
/// 24-bit u·n — with 2^18 lights only 64 coin values, each bin's own share up to 1/64 high. Measured
/// here, that bias stays within the noise, +0.04 %: with a diffuse receiver MIS gives light sampling a
/// small share of this integral. The pick is now exact by construction: `mul_hi` and its own coin.)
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

/// A blended emitter lights by its opacity, a masked one by its cut-out (none below the cutoff, all
/// above): BSDF rays pass through transparent points, so light sampling must weight them the same way.
#[test]
fn blended_and_masked_emitters_light_by_their_opacity() {
    let (rho, le, h) = (0.5f32, 3.0f32, 0.5f32);
    let (x, z) = ((-0.8f32, 0.6f32), (-0.5f32, 0.9f32));
    let f = rect_form_factor(x.0 as f64, x.1 as f64, z.0 as f64, z.1 as f64, h as f64);
    let opaque = rho as f64 * le as f64 * f;
    for (mode, alpha, opacity) in [
        ("BLEND", 0.4f32, 0.4f64),
        ("MASK", 0.3, 0.0),
        ("MASK", 0.7, 1.0),
    ] {
        let got = floor_point_radiance("alpha_emitters", rho, Vec3::new(0.05, 0.3, 0.02), |g| {
            let m = g.material([0.8; 3], [le; 3]);
            g.materials[m]["alphaMode"] = json!(mode);
            g.materials[m]["alphaCutoff"] = json!(0.5);
            g.materials[m]["pbrMetallicRoughness"]["baseColorFactor"] =
                json!([0.8, 0.8, 0.8, alpha]);
            let (p, i) = emitter_grid(x, z, h, 8, 8, 9.0);
            g.mesh(&p, None, &i, Some(m));
        });
        let want = opaque * opacity;
        eprintln!("{mode} alpha {alpha}: {got:.6} vs {want:.6}");
        assert!(
            (got - want).abs() <= 0.005 * opaque,
            "{mode} with alpha {alpha}: {got} vs {want} (fully opaque: {opaque})"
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
    let settings = RenderSettings {
        width: 24,
        height: 18,
        max_depth: 5,
        materials: Materials::Pbr,
        seed: 7,
        sampler: Default::default(),
    };
    let frame_of = |source: SceneSource, range: std::ops::Range<u32>, f: u32| {
        let mut s = SceneSpec::new(source, range, settings.clone());
        s.env = [0.05, 0.05, 0.1];
        let scene = Scene::build(&s).unwrap();
        let mut r = Renderer::new(&gpu.device, &gpu.queue, &scene).unwrap();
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
    ] {
        let first = frame_of(source.clone(), ranges[0].clone(), f);
        assert!(
            first.iter().any(|s| s[0] != 0),
            "frame {f} rendered something"
        );
        for r in &ranges[1..] {
            let other = frame_of(source.clone(), r.clone(), f);
            let differ = first.iter().zip(&other).filter(|(a, b)| a != b).count();
            assert_eq!(
                differ, 0,
                "{source:?}: frame {f} built for {:?} and for {r:?} differs in {differ} pixels",
                ranges[0]
            );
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
