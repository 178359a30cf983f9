//! Every Mitsuba 3 reference in `../shared/reference`, rendered in lambert mode at 256 spp (two
//! independent 128-spp renders, averaged). The RMSE against the reference must stay within 1.3 × what
//! noise alone explains: gridlight's own noise, measured seed to seed (σ of the mean = RMSE(a, b) / 2),
//! and the reference's residual noise (its
//! spp, scaled from the independent-sampler figures in `noise.md`). That bound sits near what gridlight
//! reaches — about a fifth of Mitsuba's independent-sampler noise on the Cornell box — so an error that
//! doubles fails, where the old bound (1.1 × independent noise) let a 5 × error pass. Per-channel means
//! within 0.5 %. Failures leave actual/expected/diff PNGs in the test's output folder. Under `CI=true`
//! a missing `../shared` fails the test.

mod common;

use common::*;
use glam::Vec3;
use gridlight_renderer::{
    CameraOverride, LookAt, Materials, RenderSettings, Scene, SceneSource, SceneSpec,
};

struct Reference {
    file: &'static str,
    scene: &'static str,
    size: (u32, u32),
    max_depth: u32,
    lookat: Option<([f32; 3], [f32; 3], f32)>,
    env: f32,
}

const REFERENCES: &[Reference] = &[
    Reference {
        file: "cornell_box_128_d8_8192spp.exr",
        scene: "cornell_box/CornellBox.glb",
        size: (128, 128),
        max_depth: 8,
        lookat: Some(([-278.0, 273.0, 800.0], [-278.0, 273.0, 0.0], 39.3077)),
        env: 0.0,
    },
    Reference {
        file: "cornell_box_128_d2_4096spp.exr",
        scene: "cornell_box/CornellBox.glb",
        size: (128, 128),
        max_depth: 2,
        lookat: Some(([-278.0, 273.0, 800.0], [-278.0, 273.0, 0.0], 39.3077)),
        env: 0.0,
    },
    Reference {
        file: "cornell_box_nvpro_128_d8_4096spp.exr",
        scene: "cornell_box_nvpro/cornellBox.gltf",
        size: (128, 128),
        max_depth: 8,
        lookat: None,
        env: 0.0,
    },
    Reference {
        file: "sponza_160x120_env1_d8_4096spp.exr",
        scene: "sponza_dabrovic/sponza.gltf",
        size: (160, 120),
        max_depth: 8,
        lookat: Some(([-10.0, 2.0, 0.5], [0.0, 3.0, 0.0], 60.0)),
        env: 1.0,
    },
    Reference {
        file: "damaged_helmet_128_env1_d8_2048spp.exr",
        scene: "damaged_helmet/DamagedHelmet.gltf",
        size: (128, 128),
        max_depth: 8,
        lookat: Some(([0.0, 0.0, 3.0], [0.0, 0.0, 0.0], 45.0)),
        env: 1.0,
    },
];

/// The reference's spp, from its file name (`…_8192spp.exr`).
fn reference_spp(file: &str) -> f64 {
    let stem = file.trim_end_matches("spp.exr");
    stem[stem.rfind('_').unwrap() + 1..].parse().unwrap()
}

/// The 256-spp RMSE of an independent Mitsuba render, from `noise.md`'s table.
fn noise_256(noise_md: &str, file: &str) -> f64 {
    noise_md
        .lines()
        .filter(|l| l.contains(file))
        .find_map(|l| {
            let cols: Vec<&str> = l.split('|').map(str::trim).collect();
            (cols.get(2) == Some(&"256")).then(|| cols[3].parse().unwrap())
        })
        .unwrap_or_else(|| panic!("noise.md has no 256-spp row for {file}"))
}

#[test]
fn matches_mitsuba_references() {
    let Some(shared) = shared("matches_mitsuba_references") else {
        return;
    };
    let gpu = gpu();
    let noise_md = std::fs::read_to_string(shared.join("reference/noise.md")).unwrap();
    let mut failures = Vec::new();
    for r in REFERENCES {
        let reference = gridlight_frames::read_exr(&shared.join("reference").join(r.file)).unwrap();
        let expected = reference.rgb().unwrap();
        assert_eq!((reference.width, reference.height), r.size, "{}", r.file);
        let mut spec = SceneSpec::new(
            SceneSource::File(shared.join("scenes").join(r.scene)),
            0..1,
            RenderSettings {
                width: r.size.0,
                height: r.size.1,
                max_depth: r.max_depth,
                materials: Materials::Lambert,
                seed: 0,
                sampler: Default::default(),
            },
        );
        spec.env = [r.env; 3];
        if let Some((eye, target, yfov)) = r.lookat {
            spec.camera = CameraOverride::LookAt(LookAt {
                eye: eye.into(),
                target: target.into(),
                up: Vec3::Y,
                yfov,
            });
        }
        let scene = Scene::build(&spec).unwrap();
        // 256 spp as two independent 128-spp renders (seeds 0 and 1): their mean is the image under
        // test, and their difference measures its noise exactly — σ(mean) = RMSE(a, b) / 2 — at no
        // extra cost.
        let t = std::time::Instant::now();
        let a = render_frame(&gpu, &scene, 0, 128);
        spec.settings.seed = 1;
        let b = render_frame(&gpu, &Scene::build(&spec).unwrap(), 0, 128);
        let secs = t.elapsed().as_secs_f64();
        let own = rmse(&a, &b) / 2.0;
        let actual: Vec<[f32; 3]> = a
            .iter()
            .zip(&b)
            .map(|(x, y)| std::array::from_fn(|c| 0.5 * (x[c] + y[c])))
            .collect();
        let e = rmse(&actual, &expected);
        // noise.md's 256-spp figure holds Mitsuba's independent noise plus the reference's own; the
        // reference, rendered the same way at N spp, keeps the 256/N share of it.
        let ref_spp = reference_spp(r.file);
        let independent = noise_256(&noise_md, r.file);
        let share = 256.0 / ref_spp;
        let ref_noise = independent * (share / (1.0 + share)).sqrt();
        let bound = 1.3 * (own * own + ref_noise * ref_noise).sqrt();
        let (ma, mb) = (channel_means(&actual), channel_means(&expected));
        let rel: Vec<f64> = (0..3).map(|c| (ma[c] - mb[c]) / mb[c]).collect();
        eprintln!(
            "{}: RMSE {e:.5} (bound {bound:.5}: own noise {own:.5}, reference noise {ref_noise:.5}; Mitsuba independent {independent:.5}), means {ma:.4?} vs {mb:.4?} (relative {rel:+.4?}), {secs:.1} s",
            r.file
        );
        if e > bound || rel.iter().any(|d| d.abs() > 0.005) {
            let d = write_failure_images(r.file, r.size.0, r.size.1, &actual, &expected, 1.0);
            failures.push(format!(
                "{}: RMSE {e:.5} > {bound:.5} or means off by {rel:+.4?} (images in {})",
                r.file,
                d.display()
            ));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
