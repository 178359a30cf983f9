//! The glTF loader on real scenes and on bad input: every problem is an error naming the file.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use gridlight_renderer::{RenderSettings, Scene, SceneError, SceneSource, SceneSpec};
use serde_json::json;

fn load(path: &Path) -> Result<Scene, SceneError> {
    Scene::build(&SceneSpec::new(
        SceneSource::File(path.to_path_buf()),
        0..2,
        RenderSettings::default(),
    ))
}

fn expect_error(path: &Path, needle: &str) {
    let e = load(path)
        .err()
        .unwrap_or_else(|| panic!("{} loaded but should not", path.display()));
    let msg = e.to_string();
    assert!(
        msg.contains(&path.display().to_string()),
        "error does not name the file: {msg}"
    );
    assert!(
        msg.to_lowercase().contains(needle),
        "error '{msg}' does not mention '{needle}'"
    );
}

fn dir() -> PathBuf {
    output_dir("loader")
}

#[test]
fn missing_file() {
    expect_error(&dir().join("does_not_exist.gltf"), "cannot open");
}

#[test]
fn missing_buffer() {
    let mut v = quad().to_json();
    v["buffers"][0]["uri"] = json!("missing.bin");
    let p = dir().join("missing_buffer.gltf");
    std::fs::write(&p, v.to_string()).unwrap();
    expect_error(&p, "missing.bin");
}

/// A `%` escape cut by a multi-byte character once split a str inside the URI decoder (a panic).
#[test]
fn percent_escape_before_a_multibyte_character() {
    let mut v = quad().to_json();
    v["buffers"][0]["uri"] = json!("%aé.bin");
    let p = dir().join("percent_multibyte.gltf");
    std::fs::write(&p, v.to_string()).unwrap();
    expect_error(&p, "é.bin");
}

#[test]
fn not_gltf_at_all() {
    let p = dir().join("garbage.gltf");
    std::fs::write(&p, b"this is not json").unwrap();
    expect_error(&p, "");
    let p = dir().join("truncated.glb");
    std::fs::write(&p, b"glTF\x02\x00\x00\x00\xff\xff\xff\x7f").unwrap();
    expect_error(&p, "");
}

#[test]
fn required_draco_is_refused() {
    let mut v = quad().to_json();
    v["extensionsUsed"] = json!(["KHR_draco_mesh_compression"]);
    v["extensionsRequired"] = json!(["KHR_draco_mesh_compression"]);
    let p = dir().join("draco.gltf");
    std::fs::write(&p, v.to_string()).unwrap();
    expect_error(&p, "khr_draco_mesh_compression");
}

#[test]
fn no_triangles() {
    let mut v = quad().to_json();
    v["meshes"][0]["primitives"][0]["mode"] = json!(0); // points
    let p = dir().join("points.gltf");
    std::fs::write(&p, v.to_string()).unwrap();
    expect_error(&p, "no (non-degenerate) triangles");
}

#[test]
fn only_degenerate_triangles() {
    let mut g = GltfBuilder::default();
    g.mesh(
        &[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]],
        None,
        &[0, 1, 2],
        None,
    );
    expect_error(
        &g.write(&dir(), "degenerate.gltf"),
        "no (non-degenerate) triangles",
    );
}

#[test]
fn nan_positions() {
    let mut g = GltfBuilder::default();
    g.mesh(
        &[[0.0; 3], [f32::NAN, 0.0, 0.0], [0.0, 1.0, 0.0]],
        None,
        &[0, 1, 2],
        None,
    );
    expect_error(&g.write(&dir(), "nan.gltf"), "non-finite");
}

/// gltf-json 1.4.1 panics validating this (found by the property tests); the loader checks first.
#[test]
fn position_accessor_that_does_not_exist() {
    let mut g = quad();
    g.extra.insert("accessors".into(), json!([]));
    expect_error(
        &g.write(&dir(), "no_position_accessor.gltf"),
        "position names accessor 0",
    );
}

#[test]
fn index_out_of_range() {
    let mut g = GltfBuilder::default();
    g.mesh(
        &[[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        None,
        &[0, 1, 7],
        None,
    );
    expect_error(&g.write(&dir(), "bad_index.gltf"), "out of range");
}

#[test]
fn absurd_sizes() {
    // An accessor claiming far more vertices than its buffer holds.
    let mut v = quad().to_json();
    v["accessors"][0]["count"] = json!(1u64 << 40);
    let p = dir().join("huge_accessor.gltf");
    std::fs::write(&p, v.to_string()).unwrap();
    expect_error(&p, "");
    // Absurd render settings are refused before anything is loaded.
    let e = Scene::build(&SceneSpec::new(
        SceneSource::Cornell,
        0..1,
        RenderSettings {
            width: 1 << 20,
            height: 4,
            ..Default::default()
        },
    ))
    .unwrap_err();
    assert!(e.to_string().contains("image size"), "{e}");
}

#[test]
fn unknown_builtin() {
    assert!(
        SceneSource::parse("builtin:teapot")
            .unwrap_err()
            .to_string()
            .contains("teapot")
    );
}

#[test]
fn builtin_cornell_is_the_published_box_with_a_dolly() {
    let s = Scene::build(&SceneSpec::new(
        SceneSource::Cornell,
        0..48,
        RenderSettings::default(),
    ))
    .unwrap();
    assert_eq!(s.frame_count(), 48);
    assert_eq!(s.triangles.len(), 2 * (2 + 4 + 1 + 1 + 5 + 5 + 1));
    let eye = |f: usize| s.frames[f].camera.world.w_axis.truncate();
    assert!((eye(0) - glam::Vec3::new(0.278, 0.273, -0.8)).length() < 1e-6);
    assert!(eye(47).z > eye(0).z + 0.25, "the camera dollies in");
    assert!(
        s.materials.iter().any(|m| m.emissive[0] > 18.0),
        "the light has its published radiance"
    );
}

/// All shared scenes load, with warnings for what is ignored (the time each took is printed).
#[test]
fn shared_scenes_load() {
    let Some(shared) = shared("shared_scenes_load") else {
        return;
    };
    let scenes = [
        "sponza_dabrovic/sponza.gltf",
        "cornell_box/CornellBox.glb",
        "cornell_box_nvpro/cornellBox.gltf",
        "damaged_helmet/DamagedHelmet.gltf",
        "flight_helmet/FlightHelmet.gltf",
        "fox/Fox.glb",
        "box_animated/BoxAnimated.gltf",
        "cameras/Cameras.gltf",
        "city_diorama/city_diorama.glb",
    ];
    for name in scenes {
        let t = std::time::Instant::now();
        let s = load(&shared.join("scenes").join(name)).unwrap_or_else(|e| panic!("{e}"));
        let arrays = gridlight_renderer::upload::build(&s).unwrap();
        let secs = t.elapsed().as_secs_f64();
        // No tree is deeper than the kernels' stack (box_animated: instanced meshes under a top
        // level per frame; the city: 10⁵ triangles).
        use gridlight_renderer::bvh::{TLAS_STACK, depth_of};
        use gridlight_renderer::wide;
        let mut roots: Vec<u32> = arrays.instances.iter().map(|i| i.blas_root).collect();
        roots.sort_unstable();
        roots.dedup();
        for r in roots
            .into_iter()
            .filter(|&r| (r as usize) < arrays.wide.len())
        {
            let d = wide::depth_of(&arrays.wide[r as usize..]);
            assert!(d <= wide::MAX_DEPTH, "{name}: a bottom-level tree {d} deep");
        }
        for frame in arrays.tlas.chunks(arrays.tlas_nodes_per_frame as usize) {
            let d = depth_of(frame);
            assert!(d <= TLAS_STACK, "{name}: a top-level tree {d} deep");
        }
        eprintln!(
            "{name}: {} triangles, {} instances, {} lights, loaded + BVH in {secs:.2} s; warnings {:?}",
            s.triangles.len(),
            s.instances.len(),
            arrays.lights.len(),
            s.warnings
        );
    }
    let fox = load(&shared.join("scenes/fox/Fox.glb")).unwrap();
    assert!(
        fox.instances.iter().any(|i| i.is_deformed()),
        "the Fox's skinned mesh deforms per frame (tests/deform.rs: the_fox_walks)"
    );
    let boxes = load(&shared.join("scenes/box_animated/BoxAnimated.gltf")).unwrap();
    assert!(boxes.instances.len() > 1, "animated nodes become instances");
    assert_ne!(
        boxes.frames[0].instance_world[1], boxes.frames[1].instance_world[1],
        "and move between frames"
    );
}
