//! Known-answer tests on the real kernels (lavapipe in CI): white furnaces, analytic direct lighting,
//! and the batch invariance that the master's scheduling rests on.

mod common;

use common::*;
use glam::Vec3;
use gridlight_renderer::{
    CameraOverride, LookAt, MaterialMode, PixelBatch, PixelRef, RenderSettings, Renderer,
    RendererOptions, Scene, SceneSource, SceneSpec,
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
            materials: MaterialMode::Lambert,
            seed: 3,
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
            materials: MaterialMode::Pbr,
            seed: 11,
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
            pixels: ok.clone(),
            first_sample: 0,
            spp: 0
        })
        .is_err()
    );
    assert!(
        r.render(&PixelBatch {
            pixels: ok.clone(),
            first_sample: u32::MAX,
            spp: 2
        })
        .is_err()
    );
    assert_eq!(
        r.render(&PixelBatch {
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
