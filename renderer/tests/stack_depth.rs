//! The kernels' traversal stacks on the device: scenes whose SAH trees, left alone, are far deeper than
//! the depth bounds (`wide::MAX_DEPTH` for the wide bottom level, whose stack `wide::STACK` holds three
//! pushes a level; `TLAS_STACK`) render with no push dropped, counted by the kernels
//! themselves (`RendererOptions::count_stack_drops`, the `COUNT_STACK_DROPS` override). The same scenes
//! with unbounded trees do drop pushes: the count sees an overflow when there is one.

mod common;

use common::*;
use glam::Vec3;
use gridlight_renderer::bvh::{self, TLAS_STACK};
use gridlight_renderer::{
    CameraOverride, Gpu, LookAt, Materials, PixelBatch, PixelRef, RenderSettings, Renderer,
    RendererOptions, Scene, SceneSource, SceneSpec, upload,
};
use serde_json::json;

/// One triangle in the plane x = 0, `half` wide in y and z (facing ±x).
fn plate(x: f32, half: f32) -> [[f32; 3]; 3] {
    [[x, -half, -half], [x, half, -half], [x, 0.0, half]]
}

/// The scene: `add` puts the plates in, and the camera looks down −x at them from x = `eye`, a 2°
/// view: each ray crosses every plate, and descends the deep chain SAH builds, pushing at every level.
/// The eye must lie farther from the plates than the near plane (10⁻⁶ of the scene's diagonal), and
/// near enough that f32 still tells the plates apart along the ray.
fn plate_scene(name: &str, eye: f32, add: impl FnOnce(&mut GltfBuilder, usize)) -> Scene {
    let mut g = GltfBuilder::default();
    let m = g.material([0.5; 3], [0.0; 3]);
    add(&mut g, m);
    let path = g.write(&output_dir(name), "plates.gltf");
    let mut spec = SceneSpec::new(
        SceneSource::File(path),
        0..1,
        RenderSettings {
            width: 16,
            height: 16,
            max_depth: 2,
            materials: Materials::Lambert,
            seed: 1,
            sampler: Default::default(),
        },
    );
    spec.env = [1.0; 3];
    spec.camera = CameraOverride::LookAt(LookAt {
        eye: Vec3::new(eye, 0.0, 0.0),
        target: Vec3::ZERO,
        up: Vec3::Z,
        yfov: 2.0,
    });
    Scene::build(&spec).unwrap()
}

/// Pushes dropped while rendering every pixel of `scene` at 2 spp from `arrays`.
fn drops(gpu: &Gpu, scene: &Scene, arrays: &upload::SceneArrays) -> u64 {
    let options = RendererOptions {
        count_stack_drops: true,
        ..RendererOptions::default()
    };
    let mut r = Renderer::from_arrays(&gpu.device, &gpu.queue, scene, arrays, options).unwrap();
    let pixels: Vec<PixelRef> = (0..16)
        .flat_map(|y| (0..16).map(move |x| PixelRef { frame: 0, x, y }))
        .collect();
    let res = r
        .render(&PixelBatch {
            first_samples: Vec::new(),
            pixels,
            first_sample: 0,
            spp: 2,
        })
        .unwrap();
    assert_eq!(res.work.samples, 512);
    r.stack_drops()
}

/// Depth of every bottom-level tree (each starts at its instance's `blas_root`) and of the frame's
/// top-level tree.
fn depths(a: &upload::SceneArrays) -> (usize, usize) {
    let blas = a
        .instances
        .iter()
        .map(|i| gridlight_renderer::wide::depth_of(&a.wide[i.blas_root as usize..]))
        .max()
        .unwrap();
    (
        blas,
        bvh::depth_of(&a.tlas[..a.tlas_nodes_per_frame as usize]),
    )
}

/// One mesh of 40 000 plates (a bottom-level tree SAH alone builds 90 levels deep), and 1000
/// instances of one plate (a top-level tree 67 levels deep): within the stacks, no push is dropped;
/// built without the bound, the kernels count drops on the stack the tree overflows.
#[test]
fn no_traversal_push_is_dropped_on_degenerate_scenes() {
    let gpu = gpu();
    let n = 40_000;
    // Near plane 2.8·10⁶ (diagonal 2.8·10¹²).
    let blas_scene = plate_scene("stack_blas", 4e6, |g, m| {
        let p: Vec<[f32; 3]> = (0..n).flat_map(|i| plate(i as f32, 1e12)).collect();
        let idx: Vec<u32> = (0..3 * n as u32).collect();
        g.mesh(&p, None, &idx, Some(m));
    });
    let k = 1000;
    // Near plane 2.8·10⁵.
    let tlas_scene = plate_scene("stack_tlas", 1e6, |g, m| {
        // Static geometry is baked into one mesh: animated nodes (standing still) stay instances.
        let node = g.mesh(&plate(0.0, 1e11), None, &[0, 1, 2], Some(m));
        let mesh = g.nodes[node]["mesh"].clone();
        for i in 0..k {
            let at = if i == 0 {
                node
            } else {
                g.nodes.push(json!({"mesh": mesh}));
                g.nodes.len() - 1
            };
            let x = [i as f32, 0.0, 0.0];
            g.animate(at, "translation", &[0.0, 1.0], &[x, x]);
        }
    });
    for (name, scene, which, stack) in [
        // The wide bottom-level trees: at most MAX_DEPTH levels, three pushes each (wide::STACK). A
        // tree deeper than the bound may or may not overflow the stack; the plates make it: every ray
        // crosses every plate, so each level pushes its siblings (measured: 1024 drops at depth 45).
        (
            "bottom level",
            &blas_scene,
            0,
            gridlight_renderer::wide::MAX_DEPTH,
        ),
        ("top level", &tlas_scene, 1, TLAS_STACK),
    ] {
        let bounded = upload::build(scene).unwrap();
        let free = upload::build_with_depths(scene, 100_000, 100_000).unwrap();
        let (d_bounded, d_free) = (
            [depths(&bounded).0, depths(&bounded).1][which],
            [depths(&free).0, depths(&free).1][which],
        );
        assert!(
            d_free > stack && d_bounded <= stack,
            "{name}: depth {d_free} unbounded, {d_bounded} bounded, stack {stack}"
        );
        let t = std::time::Instant::now();
        let within = drops(&gpu, scene, &bounded);
        let without = drops(&gpu, scene, &free);
        eprintln!(
            "{name}: depth {d_bounded} (bound {stack}): {within} pushes dropped; unbounded depth \
             {d_free}: {without} dropped ({:.1} s)",
            t.elapsed().as_secs_f64()
        );
        assert_eq!(within, 0, "{name}: pushes dropped within the stack budget");
        assert!(
            without > 0,
            "{name}: a tree {d_free} deep (bound {stack}) overflows its stack, yet no drop was counted"
        );
    }
}
