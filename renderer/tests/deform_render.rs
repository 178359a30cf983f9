//! The shared Fox walking, as the renderer deforms it, against the same frames baked into static glTF
//! files by an independent implementation of glTF's animation and skinning (`bake_pose.py`: Python,
//! the standard library only, no code shared with the renderer) and rendered as static scenes. Both
//! traversals; the same camera, frame number and samples, so the two pictures differ only where the
//! two implementations' rounding moves an edge.

mod common;

use std::path::Path;
use std::process::Command;

use common::*;
use glam::Vec3;
use gridlight_renderer::{
    CameraOverride, LookAt, Materials, RenderSettings, Scene, SceneSource, SceneSpec,
};

/// Pixels (of 64×48) whose colour differs by more than 1 % of the image's mean, at most: edges
/// where rounding moves a triangle's boundary across a sample.
const MAX_DIFFERENT: f64 = 0.03;
/// Mean absolute difference over the image's mean, at most.
const MAX_MEAN_DIFF: f64 = 0.01;

fn python_ok(test: &str) -> bool {
    let ok = Command::new("python3")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        if std::env::var("CI").is_ok_and(|v| v == "true") {
            panic!("{test}: python3 is absent under CI=true");
        }
        eprintln!("{test}: DID NOT RUN: no python3");
    }
    ok
}

fn bake(fox: &Path, anim: &str, t: f32, out: &Path) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/bake_pose.py");
    let o = Command::new("python3")
        .arg(&script)
        .arg(fox)
        .arg(anim)
        .arg(format!("{t:.9}"))
        .arg(out)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "bake_pose.py failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// (share of pixels that differ by more than 1 % of the mean, mean |difference| over the mean).
fn difference(a: &[[f32; 3]], b: &[[f32; 3]]) -> (f64, f64) {
    let mean = channel_means(a).iter().sum::<f64>() / 3.0;
    let mut different = 0usize;
    let mut sum = 0.0f64;
    for (x, y) in a.iter().zip(b) {
        let d = (0..3)
            .map(|c| (x[c] - y[c]).abs() as f64)
            .fold(0.0, f64::max);
        different += (d > 0.01 * mean) as usize;
        sum += (0..3).map(|c| (x[c] - y[c]).abs() as f64).sum::<f64>() / 3.0;
    }
    (
        different as f64 / a.len() as f64,
        sum / a.len() as f64 / mean,
    )
}

#[test]
fn fox_frames_equal_their_independently_baked_poses() {
    let test = "fox_frames_equal_their_independently_baked_poses";
    let Some(shared) = shared(test) else {
        return;
    };
    if !python_ok(test) {
        return;
    }
    let gpu = gpu();
    let dir = output_dir(test);
    let fox = shared.join("scenes/fox/Fox.glb");
    let settings = RenderSettings {
        width: 64,
        height: 48,
        max_depth: 3,
        materials: Materials::Pbr,
        ..RenderSettings::default()
    };
    let spec = |source: &Path, frame: u32, camera: CameraOverride, anim: &str| {
        let mut s = SceneSpec::new(
            SceneSource::File(source.to_path_buf()),
            frame..frame + 1,
            settings.clone(),
        );
        s.env = [1.0; 3];
        s.camera = camera;
        s.animation = anim.into();
        s
    };
    // One camera for every frame: framing the walk's bounds over its whole animation.
    let whole = Scene::build(&spec(&fox, 0, CameraOverride::None, "Walk")).unwrap();
    let (lo, hi) = whole.world_bounds();
    let (c, d) = ((lo + hi) * 0.5, (hi - lo).length());
    let camera = CameraOverride::LookAt(LookAt {
        eye: c + Vec3::new(0.8, 0.35, 0.6).normalize() * 0.8 * d,
        target: c,
        up: Vec3::Y,
        yfov: 40.0,
    });
    let mut pictures = Vec::new();
    for traversal in traversals(&gpu, test) {
        for frame in [0u32, 5, 9] {
            let t = frame as f32 / 24.0;
            let baked = dir.join(format!("walk_{frame}.gltf"));
            bake(&fox, "Walk", t, &baked);
            let ours = Scene::build(&spec(&fox, frame, camera.clone(), "Walk")).unwrap();
            let theirs = Scene::build(&spec(&baked, frame, camera.clone(), "")).unwrap();
            assert!(theirs.instances.iter().all(|i| !i.is_deformed()));
            let a = render_frame_with(&gpu, &ours, frame, 16, traversal);
            let b = render_frame_with(&gpu, &theirs, frame, 16, traversal);
            let (share, mean) = difference(&a, &b);
            eprintln!(
                "{traversal:?} frame {frame}: {:.2} % of pixels differ, mean difference {:.4} %",
                100.0 * share,
                100.0 * mean
            );
            if share > MAX_DIFFERENT || mean > MAX_MEAN_DIFF {
                let d = write_failure_images(
                    &format!("{test}/{traversal:?}_{frame}"),
                    64,
                    48,
                    &a,
                    &b,
                    1.0,
                );
                panic!(
                    "{traversal:?} frame {frame}: {:.2} % of pixels differ (at most {:.0} %), mean \
                     {:.3} % (at most {:.0} %): images in {}",
                    100.0 * share,
                    100.0 * MAX_DIFFERENT,
                    100.0 * mean,
                    100.0 * MAX_MEAN_DIFF,
                    d.display()
                );
            }
            pictures.push((frame, a, b));
        }
    }
    // The comparison sees a pose: frame 0 as the renderer deforms it against frame 9's pose (mid
    // stride: the walk cycle is 17 frames long) baked
    // and rendered with frame 0's samples is far outside the tolerance (the Fox's legs have moved),
    // so a wrong pose would fail the test.
    let (_, a0, _) = &pictures[0];
    let other = Scene::build(&spec(&dir.join("walk_9.gltf"), 0, camera.clone(), "")).unwrap();
    let b9 = render_frame(&gpu, &other, 0, 16);
    let (share, _) = difference(a0, &b9);
    let d = write_failure_images(&format!("{test}/poses_0_9"), 64, 48, a0, &b9, 1.0);
    eprintln!(
        "poses 0 and 9: {:.1} % of pixels differ ({})",
        100.0 * share,
        d.display()
    );
    assert!(
        share > 4.0 * MAX_DIFFERENT,
        "poses 0 and 9 differ in only {share}"
    );
}
