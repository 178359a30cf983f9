//! Property tests of the glTF loader on damaged scenes (a worker loads whatever scene a master serves):
//! a valid quad whose JSON values are replaced or removed, whose text or buffer bytes are flipped, and
//! arbitrary `.glb` bytes. The loader must return a scene with finite bounds or an error naming the
//! file — never panic, never hang. `fuzz/` holds the open-ended version.

mod common;

use std::path::Path;

use gridlight_renderer::scene::READER_FAILED;
use gridlight_renderer::{RenderSettings, Scene, SceneSource, SceneSpec};
use proptest::prelude::*;
use serde_json::{Value, json};

fn quad() -> Value {
    common::quad().to_json()
}

/// Paths to every value in the tree.
fn paths(v: &Value, at: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    out.push(at.clone());
    match v {
        Value::Object(m) => {
            for (k, c) in m {
                at.push(k.clone());
                paths(c, at, out);
                at.pop();
            }
        }
        Value::Array(a) => {
            for (i, c) in a.iter().enumerate() {
                at.push(i.to_string());
                paths(c, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

fn get_mut<'a>(v: &'a mut Value, path: &[String]) -> Option<&'a mut Value> {
    let mut cur = v;
    for k in path {
        cur = match cur {
            Value::Object(m) => m.get_mut(k)?,
            Value::Array(a) => a.get_mut(k.parse::<usize>().ok()?)?,
            _ => return None,
        };
    }
    Some(cur)
}

fn replacement() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(json!(0)),
        Just(json!(-1)),
        Just(json!(1)),
        Just(json!(7)),
        Just(json!(4294967295u64)),
        Just(json!(1e300)),
        Just(json!(-1e300)),
        Just(json!(0.5)),
        Just(json!(null)),
        Just(json!("")),
        Just(json!("data:application/octet-stream;base64,AAAA")),
        Just(json!("../../../etc/passwd")),
        Just(json!([])),
        Just(json!({})),
        Just(json!([1e300, -1e300, 0])),
        Just(json!(5123)),
        Just(json!("MAT4")),
    ]
}

#[derive(Clone, Debug)]
enum Damage {
    Replace(prop::sample::Index, Value),
    Remove(prop::sample::Index),
    FlipText(prop::sample::Index, u8),
}

fn damage() -> impl Strategy<Value = Damage> {
    prop_oneof![
        4 => (any::<prop::sample::Index>(), replacement()).prop_map(|(i, v)| Damage::Replace(i, v)),
        2 => any::<prop::sample::Index>().prop_map(Damage::Remove),
        1 => (any::<prop::sample::Index>(), any::<u8>()).prop_map(|(i, x)| Damage::FlipText(i, x)),
    ]
}

fn load(path: &Path) -> Result<Scene, gridlight_renderer::SceneError> {
    Scene::build(&SceneSpec::new(
        SceneSource::File(path.to_path_buf()),
        0..2,
        RenderSettings::default(),
    ))
}

fn check(path: &Path) -> Result<(), TestCaseError> {
    match load(path) {
        Ok(s) => {
            let (lo, hi) = s.world_bounds();
            prop_assert!(
                lo.is_finite() && hi.is_finite(),
                "a scene with bounds {lo:?}..{hi:?}"
            );
        }
        Err(e) => {
            let e = e.to_string();
            prop_assert!(
                e.contains(&path.display().to_string()),
                "the error does not name the file: {e}"
            );
            // The loader turns a panic inside the gltf crate into an error; here it is still a bug.
            prop_assert!(!e.contains(READER_FAILED), "the gltf reader panicked: {e}");
        }
    }
    Ok(())
}

fn damaged_loads_or_fails_cleanly(mut v: Value, damages: Vec<Damage>) -> Result<(), TestCaseError> {
    let mut text_flips = Vec::new();
    for d in damages {
        let mut all = Vec::new();
        paths(&v, &mut Vec::new(), &mut all);
        match d {
            Damage::Replace(i, new) => {
                let p = i.get(&all).clone();
                if let Some(slot) = get_mut(&mut v, &p) {
                    *slot = new;
                }
            }
            Damage::Remove(i) => {
                let p = i.get(&all).clone();
                if let Some((last, parent)) = p.split_last()
                    && let Some(Value::Object(m)) = get_mut(&mut v, parent)
                {
                    m.remove(last);
                }
            }
            Damage::FlipText(i, x) => text_flips.push((i, x)),
        }
    }
    let mut text = serde_json::to_vec(&v).unwrap();
    for (i, x) in text_flips {
        let at = i.index(text.len());
        text[at] ^= x | 1;
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("scene.gltf");
    std::fs::write(&p, &text).unwrap();
    check(&p)?;
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1500))]

    #[test]
    fn damaged_gltf_loads_or_fails_cleanly(damages in prop::collection::vec(damage(), 1..4)) {
        damaged_loads_or_fails_cleanly(quad(), damages)?;
    }

    /// The same on a skinned, morphed and animated quad: the skin, joints, weights, morph targets
    /// and their animation damaged.
    #[test]
    fn damaged_skinned_gltf_loads_or_fails_cleanly(damages in prop::collection::vec(damage(), 1..4)) {
        damaged_loads_or_fails_cleanly(common::skinned_quad().to_json(), damages)?;
    }

    #[test]
    fn arbitrary_glb_bytes_fail_cleanly(
        mut bytes in prop::collection::vec(any::<u8>(), 0..512),
        header in any::<bool>(),
        declared in prop_oneof![Just(None), (0u32..600).prop_map(Some)],
    ) {
        if header && bytes.len() >= 12 {
            bytes[..4].copy_from_slice(b"glTF");
            bytes[4..8].copy_from_slice(&2u32.to_le_bytes());
            let n = declared.unwrap_or(bytes.len() as u32);
            bytes[8..12].copy_from_slice(&n.to_le_bytes());
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("scene.glb");
        std::fs::write(&p, &bytes).unwrap();
        check(&p)?;
    }
}

#[test]
fn the_undamaged_quad_loads() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("scene.gltf");
    std::fs::write(&p, serde_json::to_vec(&quad()).unwrap()).unwrap();
    load(&p).expect("the quad the properties damage is itself valid");
    let p = dir.path().join("skinned.gltf");
    std::fs::write(
        &p,
        serde_json::to_vec(&common::skinned_quad().to_json()).unwrap(),
    )
    .unwrap();
    let s = load(&p).expect("the skinned quad the properties damage is itself valid");
    assert!(s.instances.iter().any(|i| i.is_deformed()));
}
