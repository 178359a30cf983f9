//! A scene file as a worker loads it: a scene with finite bounds or an error, never a panic.
#![no_main]

use gridlight_renderer::scene::READER_FAILED;
use gridlight_renderer::{RenderSettings, Scene, SceneSource, SceneSpec};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let tmp = tempfile::tempdir().unwrap();
    let name = if data.starts_with(b"glTF") { "s.glb" } else { "s.gltf" };
    let p = tmp.path().join(name);
    std::fs::write(&p, data).unwrap();
    let spec = SceneSpec::new(SceneSource::File(p), 0..2, RenderSettings::default());
    match Scene::build(&spec) {
        Ok(s) => {
            let (lo, hi) = s.world_bounds();
            assert!(lo.is_finite() && hi.is_finite());
        }
        // The loader contains a panic in the gltf crate as this error; here it is a finding.
        Err(e) => assert!(!e.to_string().contains(READER_FAILED), "{e}"),
    }
});
