//! The two traversals against each other: ray queries (the driver's acceleration structures) must give
//! the software BVH's picture. Both trace the same rays with the same samples and the same opacity
//! test, so they differ only where the driver's triangle test rounds differently from the WGSL one
//! (a hit at an edge, a t in the last bits) and a path then goes elsewhere. The bound: the RMSE between
//! the two images at most a hundredth of the image's own noise (RMSE between two seeds of the software
//! traversal), and channel means within 0.5 %. Measured: 10⁻⁶ of the noise on both scenes; a traversal
//! that ignores the frames of the TLAS entries (tried by breaking the shader's frame test) reads 18 ×
//! the noise, so the hundredth leaves four orders of magnitude on each side. Failures leave
//! actual/expected/diff PNGs.

mod common;

use common::*;
use glam::Vec3;
use gridlight_renderer::{
    CameraOverride, LookAt, Materials, PixelRef, RenderError, RenderSettings, Renderer,
    RendererOptions, Scene, SceneSource, SceneSpec, Traversal,
};
use serde_json::json;

/// Compares the two traversals on `pixels` of `spec`'s scene (rendered as one batch, as a job is).
fn compare(name: &str, mut spec: SceneSpec, pixels: &[PixelRef], spp: u32, w: u32, h: u32) {
    let gpu = gpu();
    if !traversals(&gpu, name).contains(&Traversal::RayQuery) {
        return;
    }
    let scene = Scene::build(&spec).unwrap();
    let software = render_pixels(&gpu, &scene, pixels, spp, Traversal::Software);
    let ray_query = render_pixels(&gpu, &scene, pixels, spp, Traversal::RayQuery);
    spec.settings.seed += 1;
    let other_seed = render_pixels(
        &gpu,
        &Scene::build(&spec).unwrap(),
        pixels,
        spp,
        Traversal::Software,
    );
    // In (frame, y, x) order, so the failure images show the frames one under the other.
    let mut order: Vec<usize> = (0..pixels.len()).collect();
    order.sort_by_key(|&i| (pixels[i].frame, pixels[i].y, pixels[i].x));
    let sorted = |v: Vec<[f32; 3]>| -> Vec<[f32; 3]> { order.iter().map(|&i| v[i]).collect() };
    let (software, ray_query, other_seed) =
        (sorted(software), sorted(ray_query), sorted(other_seed));
    let noise = rmse(&software, &other_seed);
    let apart = rmse(&ray_query, &software);
    let identical = software
        .iter()
        .zip(&ray_query)
        .filter(|(a, b)| a.map(f32::to_bits) == b.map(f32::to_bits))
        .count();
    let (ms, mr) = (channel_means(&software), channel_means(&ray_query));
    eprintln!(
        "{name}: RMSE(ray query, software) {apart:.3e}, seed-to-seed noise {noise:.3e} \
         (ratio {:.4}); {identical} of {} pixels bit-identical; means {ms:?} vs {mr:?}",
        apart / noise,
        software.len()
    );
    let means_ok = (0..3).all(|c| (mr[c] - ms[c]).abs() <= 0.005 * ms[c].max(1e-6));
    if apart > 0.01 * noise || !means_ok {
        let d = write_failure_images(name, w, h, &ray_query, &software, 1.0);
        panic!(
            "{name}: ray-query image {apart:.3e} from the software one (noise {noise:.3e}), means \
             {mr:?} vs {ms:?} (images in {}: actual = ray query, expected = software)",
            d.display()
        );
    }
    assert!(
        noise > 0.0 && ms.iter().any(|&m| m > 0.0),
        "{name}: the scene rendered something"
    );
}

fn whole_frame(frame: u32, w: u32, h: u32) -> Vec<PixelRef> {
    (0..h)
        .flat_map(|y| (0..w).map(move |x| PixelRef { frame, x, y }))
        .collect()
}

/// The Sponza stand-in: alpha-masked textures (plants, chains) through candidate confirmation, a
/// quarter-million triangles through the driver's BLAS.
#[test]
fn ray_queries_render_sponza_as_the_software_bvh() {
    let Some(shared) = shared("ray_queries_render_sponza_as_the_software_bvh") else {
        return;
    };
    let (w, h) = (80, 60);
    let mut spec = SceneSpec::new(
        SceneSource::File(shared.join("scenes/sponza_dabrovic/sponza.gltf")),
        0..1,
        RenderSettings {
            width: w,
            height: h,
            max_depth: 8,
            materials: Materials::Pbr,
            seed: 4,
            sampler: Default::default(),
        },
    );
    spec.env = [1.0; 3];
    spec.camera = CameraOverride::LookAt(LookAt {
        eye: Vec3::new(-10.0, 2.0, 0.5),
        target: Vec3::new(0.0, 3.0, 0.0),
        up: Vec3::Y,
        yfov: 60.0,
    });
    compare("traversal_sponza", spec, &whole_frame(0, w, h), 16, w, h);
}

/// A floor, a masked and a blended panel (static: baked into mesh 0 with the floor) and two moving
/// objects (instances), 12 frames of 32×24: (spec, width, height, frames).
fn moving_alpha_scene() -> (SceneSpec, u32, u32, u32) {
    let mut g = GltfBuilder::default();
    let grey = g.material([0.6; 3], [0.0; 3]);
    let glow = g.material([0.2; 3], [4.0, 3.0, 2.0]);
    let masked = g.material([0.9, 0.3, 0.2], [0.0; 3]);
    g.materials[masked]["alphaMode"] = json!("MASK");
    g.materials[masked]["alphaCutoff"] = json!(0.5);
    g.materials[masked]["pbrMetallicRoughness"]["baseColorFactor"] = json!([0.9, 0.3, 0.2, 0.3]);
    let blended = g.material([0.2, 0.5, 0.9], [0.0; 3]);
    g.materials[blended]["alphaMode"] = json!("BLEND");
    g.materials[blended]["pbrMetallicRoughness"]["baseColorFactor"] = json!([0.2, 0.5, 0.9, 0.5]);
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
    let panel = |x: f32| [[x, 0.0, -1.0], [x, 0.0, 1.0], [x, 1.5, 1.0], [x, 1.5, -1.0]];
    g.mesh(&panel(-0.8), None, &[0, 1, 2, 0, 2, 3], Some(masked));
    g.mesh(&panel(0.8), None, &[0, 1, 2, 0, 2, 3], Some(blended));
    let (p, i) = sphere(0.3, 8, 16, false);
    let ball = g.mesh(&p, None, &i, Some(glow));
    g.animate(
        ball,
        "translation",
        &[0.0, 0.25, 0.5],
        &[[-1.0, 0.5, 0.0], [0.0, 1.5, 0.5], [1.2, 0.4, -0.5]],
    );
    let (p, i) = sphere(0.4, 8, 16, false);
    let rock = g.mesh(&p, None, &i, Some(blended));
    g.animate(
        rock,
        "translation",
        &[0.0, 0.5],
        &[[0.5, 0.4, 0.8], [-0.5, 1.2, -0.8]],
    );
    g.lights
        .push(json!({"type": "point", "color": [1.0, 0.9, 0.8], "intensity": 6.0}));
    g.nodes.push(json!({"translation": [0.0, 2.5, 1.0], "extensions": {"KHR_lights_punctual": {"light": 0}}}));
    let file = g.write(&output_dir("traversal_moving"), "moving.gltf");
    let (w, h, frames) = (32u32, 24u32, 12u32);
    let mut spec = SceneSpec::new(
        SceneSource::File(file),
        0..frames,
        RenderSettings {
            width: w,
            height: h,
            max_depth: 6,
            materials: Materials::Pbr,
            seed: 9,
            sampler: Default::default(),
        },
    );
    spec.env = [0.1, 0.1, 0.15];
    spec.camera = CameraOverride::LookAt(LookAt {
        eye: Vec3::new(0.0, 2.0, 4.0),
        target: Vec3::new(0.0, 0.6, 0.0),
        up: Vec3::Y,
        yfov: 50.0,
    });
    (spec, w, h, frames)
}

/// The plan of that scene, on the CPU (no device needed): each instance's entries are runs of frames
/// that cover the range once, each with the frame's own placement; the static instance is one entry;
/// mesh 0 has an opaque geometry (the floor) and an alpha-tested one (the panels), opaque first; the
/// shader's records name the geometries' starts, their alpha bits and the frames.
#[test]
fn the_plan_splits_alpha_geometry_and_runs_of_frames() {
    use gridlight_renderer::accel::RqPlan;
    use gridlight_renderer::layout::TRI_ALPHA;
    let (spec, _, _, frames) = moving_alpha_scene();
    let scene = Scene::build(&spec).unwrap();
    let arrays = gridlight_renderer::upload::build(&scene).unwrap();
    let plan = RqPlan::new(&scene, &arrays);
    let records = plan.gpu_instances();
    let mut moving = 0;
    for (i, inst) in scene.instances.iter().enumerate() {
        let mine: Vec<(usize, &gridlight_renderer::accel::PlanEntry)> = plan
            .entries
            .iter()
            .enumerate()
            .filter(|(_, e)| e.instance == i as u32)
            .collect();
        if scene.meshes[inst.mesh as usize].triangles.is_empty() {
            assert!(mine.is_empty());
            continue;
        }
        let mut next = 0u32;
        for (at, e) in &mine {
            assert_eq!(
                *e.frames.start(),
                next,
                "instance {i}: runs cover the frames in order"
            );
            next = e.frames.end() + 1;
            for f in e.frames.clone() {
                let t = scene.frames[f as usize].instance_world[i].transpose();
                let want: Vec<f32> = [t.x_axis, t.y_axis, t.z_axis]
                    .iter()
                    .flat_map(|r| r.to_array())
                    .collect();
                assert_eq!(e.transform.to_vec(), want, "instance {i} frame {f}");
            }
            let r = &records[*at];
            assert_eq!(
                (r.instance, r.frame_lo, r.frame_hi),
                (i as u32, *e.frames.start(), *e.frames.end())
            );
        }
        assert_eq!(next, frames, "instance {i}: every frame placed");
        if mine.len() > 1 {
            moving += 1;
        } else {
            assert!(mine[0].1.all_frames(frames));
        }
    }
    assert_eq!(moving, 2, "the ball and the rock move");
    let mut alpha_geometries = 0;
    for (m, geos) in plan.geometries.iter().enumerate() {
        for (g, geo) in geos.iter().enumerate() {
            for &k in &plan.tris[geo.start as usize..(geo.start + geo.count) as usize] {
                assert_eq!(
                    arrays.tris[k as usize].flags & TRI_ALPHA != 0,
                    geo.alpha,
                    "mesh {m} geometry {g}"
                );
            }
            alpha_geometries += geo.alpha as usize;
        }
        assert!(
            geos.windows(2).all(|w| !w[0].alpha && w[1].alpha),
            "mesh {m}: opaque first"
        );
    }
    assert_eq!(
        plan.geometries[0].len(),
        2,
        "mesh 0: the floor and the panels"
    );
    assert!(alpha_geometries >= 2, "the panels and the blended rock");
    for (e, r) in plan.entries.iter().zip(&records) {
        let geos = &plan.geometries[e.mesh as usize];
        let bits: u32 = geos
            .iter()
            .enumerate()
            .map(|(g, x)| (x.alpha as u32) << g)
            .sum();
        assert_eq!(r.alpha_geos, bits);
        assert_eq!(r.geo0, geos[0].start);
        if let Some(g1) = geos.get(1) {
            assert_eq!(r.geo1, g1.start);
        }
    }
}

/// The same scene, every pixel of its 12 frames in one shuffled batch as MQS sends it: each frame's
/// own placement must be hit (a TLAS entry per run of frames, skipped by candidates of other frames).
#[test]
fn ray_queries_render_moving_and_alpha_geometry_as_the_software_bvh() {
    let (spec, w, h, frames) = moving_alpha_scene();
    let mut pixels: Vec<PixelRef> = (0..frames).flat_map(|f| whole_frame(f, w, h)).collect();
    let mut x = 77u32;
    for i in (1..pixels.len()).rev() {
        x = x.wrapping_mul(1664525).wrapping_add(1013904223);
        pixels.swap(i, (x as usize) % (i + 1));
    }
    compare("traversal_moving", spec, &pixels, 16, w, h * frames);
}

/// On a device without ray queries the ray-query traversal is refused with what to do instead, not a
/// panic and not a silent fallback.
#[test]
fn a_device_without_ray_queries_refuses_the_ray_query_traversal() {
    let instance =
        wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
    let adapter =
        pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions::default()))
            .expect("an adapter");
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("no ray queries"),
        required_limits: adapter.limits(),
        ..Default::default()
    }))
    .unwrap();
    assert!(
        !device
            .features()
            .contains(wgpu::Features::EXPERIMENTAL_RAY_QUERY)
    );
    let scene = Scene::build(&SceneSpec::new(
        SceneSource::Cornell,
        0..1,
        RenderSettings {
            width: 8,
            height: 8,
            ..RenderSettings::default()
        },
    ))
    .unwrap();
    let e = Renderer::with_options(
        &device,
        &queue,
        &scene,
        RendererOptions {
            traversal: Traversal::RayQuery,
            ..RendererOptions::default()
        },
    )
    .unwrap_err();
    assert!(
        matches!(e, RenderError::Accel(_)),
        "{e:?} is not the acceleration-structure error"
    );
    let msg = e.to_string();
    assert!(
        msg.contains("no ray queries") && msg.contains("--traversal software"),
        "{msg}"
    );
}

/// `gridlight-worker render --traversal ray-query` where the device has none (GRIDLIGHT_RAY_QUERY=off
/// keeps the feature off) fails at start naming the adapter.
#[test]
fn the_worker_names_the_adapter_when_ray_queries_are_asked_for_and_absent() {
    let out = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_gridlight-worker"))
        .args([
            "render", "--frames", "1", "--width", "8", "--height", "8", "--spp", "1",
        ])
        .args(["--traversal", "ray-query", "--out"])
        .arg(out.path())
        .env("GRIDLIGHT_RAY_QUERY", "off")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "it rendered: {err}");
    assert!(
        err.contains("--traversal ray-query: the adapter")
            && err.contains("has no ray queries")
            && err.contains("--traversal software"),
        "{err}"
    );
    assert!(
        std::fs::read_dir(out.path()).unwrap().next().is_none(),
        "no frame was written"
    );
}

/// `gridlight-worker bench` prints one line per traversal the adapter has, each naming it and its
/// start-up by step.
#[test]
fn bench_prints_each_traversal_side_by_side() {
    let gpu = gpu();
    let want = traversals(&gpu, "bench_prints_each_traversal_side_by_side");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_gridlight-worker"))
        .args([
            "bench", "--only", "cornell", "--width", "8", "--height", "8", "--spp", "1",
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let got: Vec<&str> = lines
        .iter()
        .map(|l| l["traversal"].as_str().unwrap())
        .collect();
    let want: Vec<&str> = want.iter().map(|t| t.name()).collect();
    assert_eq!(got, want);
    for l in &lines {
        assert!(l["samples_per_s"].as_f64().unwrap() > 0.0, "{l}");
        for k in [
            "scene_load",
            "arrays",
            "acceleration_structures",
            "upload",
            "pipelines",
            "first_dispatch",
        ] {
            assert!(l["startup_s"][k].as_f64().is_some(), "startup_s.{k} in {l}");
        }
    }
}
