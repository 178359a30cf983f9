//! Skins and morph targets through the loader and the flattening, on the CPU: known answers worked
//! by hand, the animation chosen by `--animation`, the invariant across frame ranges, and bad input
//! refused with an error naming the file and the problem.

mod common;

use std::path::{Path, PathBuf};

use common::*;
use glam::Vec3;
use gridlight_renderer::{RenderSettings, Scene, SceneError, SceneSource, SceneSpec};
use serde_json::json;

fn dir() -> PathBuf {
    output_dir("deform")
}

/// Frames `frames` at 1 frame a second: frame f is the animation at t = f s.
fn build(path: &Path, frames: std::ops::Range<u32>, animation: &str) -> Result<Scene, SceneError> {
    let mut spec = SceneSpec::new(
        SceneSource::File(path.to_path_buf()),
        frames,
        RenderSettings::default(),
    );
    spec.fps = 1.0;
    spec.animation = animation.into();
    Scene::build(&spec)
}

/// The deformed instance's vertices in absolute frame `frame`, in vertex order.
fn vertices(s: &Scene, frame: u32) -> Vec<Vec3> {
    vertex_indices(s, frame)
        .iter()
        .map(|&k| s.positions[k as usize])
        .collect()
}

/// Their normals.
fn normals(s: &Scene, frame: u32) -> Vec<Vec3> {
    vertex_indices(s, frame)
        .iter()
        .map(|&k| s.normals[k as usize])
        .collect()
}

fn vertex_indices(s: &Scene, frame: u32) -> Vec<u32> {
    let i = (frame - s.first_frame) as usize;
    let inst = s
        .instances
        .iter()
        .find(|i| i.is_deformed())
        .expect("a deformed instance");
    assert_eq!(
        s.frames[i].instance_world[s.instances.iter().position(|x| x == inst).unwrap()],
        glam::Mat4::IDENTITY
    );
    let m = &s.meshes[inst.mesh_at(i) as usize];
    let mut v: Vec<u32> = s.triangles[m.triangles.start as usize..m.triangles.end as usize]
        .iter()
        .flat_map(|t| t.v)
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

fn close(a: &[Vec3], b: &[[f32; 3]]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| (*x - Vec3::from(*y)).length() < 1e-5)
}

const SIN45: f32 = std::f32::consts::FRAC_1_SQRT_2;

/// A triangle strip from x = 0 to 2 skinned to two joints: joint 0 at the origin, joint 1 at x = 1
/// turning 90° about z over the first second. The mesh node sits at x = 5, which a skinned mesh
/// ignores (glTF: the joints place it). Vertex 0 follows joint 0, vertex 1 joint 1, vertex 2 half
/// each (its weights given as `w2`).
fn strip(w2: [f32; 4], inverse_bind: bool) -> GltfBuilder {
    let mut g = GltfBuilder::default();
    let mesh = g.mesh(
        &[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.5, 0.0]],
        Some(&[[0.0, 1.0, 0.0]; 3]),
        &[0, 1, 2],
        None,
    );
    g.nodes[mesh]["translation"] = json!([5.0, 0.0, 0.0]);
    g.joints_and_weights(
        mesh,
        &[[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]],
        &[[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], w2],
    );
    let j0 = g.nodes.len();
    g.nodes.push(json!({}));
    let j1 = g.nodes.len();
    g.nodes.push(json!({"translation": [1.0, 0.0, 0.0]}));
    #[rustfmt::skip]
    let ibm = [
        glam::Mat4::IDENTITY.to_cols_array(),
        glam::Mat4::from_translation(-Vec3::X).to_cols_array(),
    ];
    g.skin(mesh, &[j0, j1], inverse_bind.then_some(&ibm[..]));
    g.animate_named(
        "bend",
        j1,
        "rotation",
        &[0.0, 1.0],
        &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, SIN45, SIN45],
        "VEC4",
    );
    g
}

#[test]
fn a_two_joint_strip_deforms_as_worked_by_hand() {
    let p = strip([0.5, 0.5, 0.0, 0.0], true).write(&dir(), "strip.gltf");
    let s = build(&p, 0..2, "").unwrap();
    assert!(
        s.warnings.iter().all(|w| !w.contains("skin")),
        "{:?}",
        s.warnings
    );
    // t = 0: the bind pose, where the mesh node's x = 5 plays no part.
    assert!(close(
        &vertices(&s, 0),
        &[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.5, 0.0]]
    ));
    // t = 1: (2, 0) on joint 1 goes to (1, 1); (1, 0.5) half on each to ((1, 0.5) + (0.5, 0)) / 2.
    let v1 = vertices(&s, 1);
    assert!(
        close(&v1, &[[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.75, 0.25, 0.0]]),
        "{v1:?}"
    );
    // Normals: +y stays on joint 0, turns to −x on joint 1, and halfway to their blend's direction
    // (the blend of the identity and a 90° turn takes +y to (−0.5, 0.5), normalised).
    let n1 = normals(&s, 1);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    assert!(
        close(&n1, &[[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [-h, h, 0.0]]),
        "{n1:?}"
    );
    // The scene's bounds hold the deformed mesh at its animation's times, not the unused node's place.
    let (lo, hi) = s.world_bounds();
    assert!(
        lo.x > -1e-5 && hi.x < 2.0 + 1e-5 && hi.y > 1.0 - 1e-5,
        "{lo} {hi}"
    );
}

#[test]
fn weights_that_do_not_sum_to_one_are_normalised() {
    let want = build(
        &strip([0.5, 0.5, 0.0, 0.0], true).write(&dir(), "half.gltf"),
        1..2,
        "",
    )
    .unwrap();
    let p = strip([2.0, 2.0, 0.0, 0.0], true).write(&dir(), "two_two.gltf");
    assert_eq!(
        vertices(&build(&p, 1..2, "").unwrap(), 1),
        vertices(&want, 1)
    );
    // All zero cannot be normalised: refused, naming the vertex.
    let p = strip([0.0; 4], true).write(&dir(), "zero_weights.gltf");
    let e = build(&p, 0..1, "").unwrap_err().to_string();
    assert!(
        e.contains("zero_weights.gltf") && e.contains("vertex 2"),
        "{e}"
    );
}

#[test]
fn a_skin_without_inverse_bind_matrices_uses_identities() {
    // The spec's default. Joint 1 then takes vertex (2, 0) through its world matrix alone:
    // T(1, 0, 0) · R90 · (2, 0) = (1, 2); vertex 2 blends (1, 0.5) and T·R·(1, 0.5) = (0.5, 1).
    let p = strip([0.5, 0.5, 0.0, 0.0], false).write(&dir(), "no_ibm.gltf");
    let s = build(&p, 1..2, "").unwrap();
    let v = vertices(&s, 1);
    assert!(
        close(&v, &[[0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [0.75, 0.75, 0.0]]),
        "{v:?}"
    );
}

#[test]
fn a_morph_target_at_weights_zero_half_and_one() {
    let mut g = quad();
    g.morph_target(0, &[[0.0, 0.0, 2.0]; 4]);
    g.animate_named("breathe", 0, "weights", &[0.0, 2.0], &[0.0, 1.0], "SCALAR");
    let p = g.write(&dir(), "morph.gltf");
    let s = build(&p, 0..3, "").unwrap();
    for (frame, z) in [(0, 0.0), (1, 1.0), (2, 2.0)] {
        let v = vertices(&s, frame);
        assert!(
            v.iter().all(|p| (p.z - z).abs() < 1e-6),
            "frame {frame}: {v:?}"
        );
        assert_eq!((v[2].x, v[2].y), (1.0, 1.0));
    }
    // Without an animated weight: the node's weights over the mesh's defaults.
    let mut g = quad();
    g.morph_target(0, &[[0.0, 0.0, 2.0]; 4]);
    let mut v = g.to_json();
    v["meshes"][0]["weights"] = json!([0.25]);
    let p = dir().join("mesh_weights.gltf");
    std::fs::write(&p, v.to_string()).unwrap();
    let s = build(&p, 0..1, "").unwrap();
    assert!(vertices(&s, 0).iter().all(|p| (p.z - 0.5).abs() < 1e-6));
    v["nodes"][0]["weights"] = json!([1.0]);
    std::fs::write(&p, v.to_string()).unwrap();
    let s = build(&p, 0..1, "").unwrap();
    assert!(vertices(&s, 0).iter().all(|p| (p.z - 2.0).abs() < 1e-6));
}

#[test]
fn the_animation_is_chosen_by_name_or_index() {
    let mut g = strip([0.5, 0.5, 0.0, 0.0], true);
    // A second animation that holds joint 1 still (its rotation the identity throughout).
    let j1 = 2;
    g.animate_named(
        "rest",
        j1,
        "rotation",
        &[0.0, 1.0],
        &[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "VEC4",
    );
    let p = g.write(&dir(), "two_animations.gltf");
    let bent = [[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.75, 0.25, 0.0]];
    let rest = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [1.0, 0.5, 0.0]];
    for (which, want) in [
        ("", bent),
        ("bend", bent),
        ("0", bent),
        ("rest", rest),
        ("1", rest),
    ] {
        let s = build(&p, 1..2, which).unwrap();
        assert!(close(&vertices(&s, 1), &want), "--animation '{which}'");
    }
    for bad in ["walk", "2"] {
        let e = build(&p, 1..2, bad).unwrap_err().to_string();
        assert!(
            e.contains(&format!("--animation {bad}")) && e.contains("0 'bend', 1 'rest'"),
            "{e}"
        );
    }
}

#[test]
fn a_frame_deforms_the_same_in_every_frame_range() {
    let p = strip([0.3, 0.7, 0.0, 0.0], true).write(&dir(), "ranges.gltf");
    let spec = |frames| {
        let mut s = SceneSpec::new(
            SceneSource::File(p.clone()),
            frames,
            RenderSettings::default(),
        );
        s.fps = 7.0;
        Scene::build(&s).unwrap()
    };
    let all = spec(0..12);
    let late = spec(5..9);
    for f in 5..9 {
        assert_eq!(vertices(&all, f), vertices(&late, f), "frame {f}");
    }
    assert_ne!(vertices(&all, 0), vertices(&all, 6));
    assert_eq!(all.world_bounds(), late.world_bounds());
    let (a, b) = (
        gridlight_renderer::upload::build(&all).unwrap(),
        gridlight_renderer::upload::build(&late).unwrap(),
    );
    assert_eq!(a.diagonal, b.diagonal);
}

fn expect_error(v: &serde_json::Value, name: &str, needles: &[&str]) {
    let p = dir().join(name);
    std::fs::write(&p, v.to_string()).unwrap();
    let e = build(&p, 0..2, "")
        .err()
        .unwrap_or_else(|| panic!("{name} loaded but should not"))
        .to_string();
    assert!(e.contains(name), "the error does not name the file: {e}");
    for n in needles {
        assert!(e.contains(n), "'{e}' does not say '{n}'");
    }
}

#[test]
fn bad_skins_and_targets_are_refused_clearly() {
    let good = strip([0.5, 0.5, 0.0, 0.0], true);
    // A joint index past the skin's joints.
    let mut g = strip([0.5, 0.5, 0.0, 0.0], true);
    g.joints_and_weights(
        0,
        &[[0; 4], [5, 0, 0, 0], [0, 1, 0, 0]],
        &[[1.0, 0.0, 0.0, 0.0]; 3],
    );
    expect_error(
        &g.to_json(),
        "joint_out_of_range.gltf",
        &["names joint 5", "skin 0 has 2"],
    );
    // WEIGHTS_0 of a type glTF does not allow (u32).
    let mut v = good.to_json();
    let w = v["meshes"][0]["primitives"][0]["attributes"]["WEIGHTS_0"]
        .as_u64()
        .unwrap() as usize;
    v["accessors"][w]["componentType"] = json!(5125);
    v["accessors"][w]["count"] = json!(3);
    expect_error(&v, "weights_u32.gltf", &["WEIGHTS_0"]);
    // Fewer weights than positions.
    let mut v = good.to_json();
    v["accessors"][w]["count"] = json!(2);
    expect_error(&v, "weights_short.gltf", &["2 WEIGHTS_0 for 3 positions"]);
    // JOINTS_0 without WEIGHTS_0.
    let mut v = good.to_json();
    v["meshes"][0]["primitives"][0]["attributes"]
        .as_object_mut()
        .unwrap()
        .remove("WEIGHTS_0");
    expect_error(&v, "joints_alone.gltf", &["JOINTS_0 without WEIGHTS_0"]);
    // A skinned node whose mesh has no joints at all.
    let mut v = good.to_json();
    let attrs = v["meshes"][0]["primitives"][0]["attributes"]
        .as_object_mut()
        .unwrap();
    attrs.remove("WEIGHTS_0");
    attrs.remove("JOINTS_0");
    expect_error(&v, "skin_without_joints.gltf", &["no JOINTS_0/WEIGHTS_0"]);
    // Fewer inverse bind matrices than joints.
    let mut v = good.to_json();
    let ibm = v["skins"][0]["inverseBindMatrices"].as_u64().unwrap() as usize;
    v["accessors"][ibm]["count"] = json!(1);
    expect_error(
        &v,
        "short_ibm.gltf",
        &["1 inverse bind matrices for 2 joints"],
    );
    // A morph target with another number of elements than the positions.
    let mut g = quad();
    g.morph_target(0, &[[0.0, 0.0, 1.0]; 3]);
    expect_error(
        &g.to_json(),
        "target_short.gltf",
        &["morph target 0 POSITION has 3 elements for 4"],
    );
    // Default weights that do not match the targets.
    let mut g = quad();
    g.morph_target(0, &[[0.0, 0.0, 1.0]; 4]);
    let mut v = g.to_json();
    v["meshes"][0]["weights"] = json!([0.5, 0.5]);
    expect_error(
        &v,
        "mesh_weights_count.gltf",
        &["2 morph weights for 1 targets"],
    );
    // Animated weights of the wrong count per key.
    let mut g = quad();
    g.morph_target(0, &[[0.0, 0.0, 1.0]; 4]);
    g.animate_named(
        "w",
        0,
        "weights",
        &[0.0, 1.0],
        &[0.0, 1.0, 0.0, 1.0],
        "SCALAR",
    );
    expect_error(
        &g.to_json(),
        "weights_per_key.gltf",
        &["2 a key for 1 targets"],
    );
    // An emissive skinned mesh, whose emission could not be sampled as a light.
    let mut g = strip([0.5, 0.5, 0.0, 0.0], true);
    let m = g.material([1.0; 3], [5.0; 3]);
    g.primitive_of(0)["material"] = json!(m);
    expect_error(
        &g.to_json(),
        "emissive_skin.gltf",
        &["emissive materials on a skinned"],
    );
}

#[test]
fn the_skinned_quads_default_animation_bends_and_breathes() {
    // Both channels in the first animation: at t = 0.5 the morph weight is 0.5 (z = 0.25 everywhere:
    // the joints turn about z, which leaves z alone) and joint 1 has turned halfway.
    let p = skinned_quad().write(&dir(), "skinned_quad.gltf");
    let s = build(&p, 0..2, "").unwrap();
    let mut spec = SceneSpec::new(SceneSource::File(p), 12..13, RenderSettings::default());
    spec.fps = 24.0;
    let half = Scene::build(&spec).unwrap();
    let v = vertices(&half, 12);
    assert!(v.iter().all(|v| (v.z - 0.25).abs() < 1e-6), "{v:?}");
    assert!(vertices(&s, 0).iter().all(|v| v.z == 0.0));
    assert!(vertices(&s, 1).iter().all(|v| (v.z - 0.5).abs() < 1e-6));
    assert_ne!(vertices(&s, 1)[2], v[2], "joint 1 turns on");
}

#[test]
fn more_bad_deformations_are_refused_clearly() {
    // The node's weights, of another count than the targets.
    let mut g = quad();
    g.morph_target(0, &[[0.0, 0.0, 1.0]; 4]);
    let mut v = g.to_json();
    v["nodes"][0]["weights"] = json!([1.0, 0.0, 0.5]);
    expect_error(
        &v,
        "node_weights_count.gltf",
        &["the node's 3 morph weights for 1 targets"],
    );
    // Two primitives of one mesh with different numbers of targets.
    let mut v = g.to_json();
    let mut second = v["meshes"][0]["primitives"][0].clone();
    second.as_object_mut().unwrap().remove("targets");
    v["meshes"][0]["primitives"]
        .as_array_mut()
        .unwrap()
        .push(second);
    expect_error(
        &v,
        "targets_differ.gltf",
        &["different numbers of morph targets"],
    );
    // An alpha-blended skinned mesh (its cut-outs would move with the frame range).
    let mut g = strip([0.5, 0.5, 0.0, 0.0], true);
    let m = g.material([1.0; 3], [0.0; 3]);
    g.materials[m]["alphaMode"] = json!("BLEND");
    g.primitive_of(0)["material"] = json!(m);
    expect_error(
        &g.to_json(),
        "blended_skin.gltf",
        &["alpha-masked or blended materials"],
    );
    // A joint that is not in the scene's node tree.
    let mut v = strip([0.5, 0.5, 0.0, 0.0], true).to_json();
    v["scenes"][0]["nodes"] = json!([0, 1]);
    expect_error(
        &v,
        "joint_outside.gltf",
        &["joint node 2 is not in the scene's node tree"],
    );
}

/// More deformed geometry than a worker holds is refused before any of it is built, with its size.
#[test]
fn a_range_whose_deformed_geometry_exceeds_the_budget_is_refused() {
    // 128 × 96 cells of two triangles each: 24 576 triangles of their own three vertices, ~7 MB a
    // frame by the estimate.
    let mut g = GltfBuilder::default();
    let (mut pos, mut idx) = (Vec::new(), Vec::new());
    for j in 0..96 {
        for i in 0..128 {
            let (x, y) = (i as f32, j as f32);
            let b = pos.len() as u32;
            pos.extend([[x, y, 0.0], [x + 1.0, y, 0.0], [x + 1.0, y + 1.0, 0.0]]);
            pos.extend([[x, y, 0.0], [x + 1.0, y + 1.0, 0.0], [x, y + 1.0, 0.0]]);
            idx.extend(b..b + 6);
        }
    }
    let mesh = g.mesh(&pos, None, &idx, None);
    let n = pos.len();
    g.joints_and_weights(mesh, &vec![[0, 0, 0, 0]; n], &vec![[1.0, 0.0, 0.0, 0.0]; n]);
    let joint = g.nodes.len();
    g.nodes.push(json!({}));
    g.skin(mesh, &[joint], None);
    let p = g.write(&dir(), "big_skin.gltf");
    assert!(build(&p, 0..2, "").is_ok());
    let e = build(&p, 0..720, "").unwrap_err().to_string();
    assert!(
        e.contains("big_skin.gltf")
            && e.contains("over 720 frames (24576 triangles a frame)")
            && e.contains("more than the 2 GiB a worker holds"),
        "{e}"
    );
}

/// The shared Fox: its walk moves the mesh (no bind-pose statue), each of its three animations plays.
#[test]
fn the_fox_walks() {
    let Some(shared) = shared("the_fox_walks") else {
        return;
    };
    let p = shared.join("scenes/fox/Fox.glb");
    let mut spec = SceneSpec::new(
        SceneSource::File(p.clone()),
        0..12,
        RenderSettings::default(),
    );
    let mut poses = Vec::new();
    for anim in ["Survey", "Walk", "Run"] {
        spec.animation = anim.into();
        let s = Scene::build(&spec).unwrap();
        assert!(
            s.warnings.iter().all(|w| !w.contains("skin")),
            "{:?}",
            s.warnings
        );
        assert_ne!(
            vertices(&s, 0),
            vertices(&s, 6),
            "{anim}: frames 0 and 6 differ"
        );
        poses.push(vertices(&s, 6));
    }
    assert_ne!(poses[0], poses[1]);
    assert_ne!(poses[1], poses[2]);
}
