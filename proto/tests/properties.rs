//! Property tests over what crosses the wire: scene bundles (a worker unpacks what a master — or
//! anyone with the token — sends) and the packed payloads. Bounded cases in CI; `fuzz/` has the same
//! properties as cargo-fuzz targets.

use std::path::Path;

use gridlight_proto::bundle::{Bundle, check_name};
use gridlight_proto::payload;
use proptest::prelude::*;

/// Names from an alphabet rich in the characters that make paths dangerous.
fn name() -> impl Strategy<Value = String> {
    prop::collection::vec(
        prop_oneof![
            4 => Just("a"),
            2 => Just("/"),
            2 => Just("."),
            1 => Just(".."),
            1 => Just("\\"),
            1 => Just("\0"),
            1 => Just("\n"),
            1 => Just("é"),
            1 => Just("C:"),
            1 => Just("~"),
        ],
        0..10,
    )
    .prop_map(|v| v.concat())
}

/// Plain relative names, nested or not (which may still collide: "a" as a file and as a folder).
fn safe_name() -> impl Strategy<Value = String> {
    prop::collection::vec(prop_oneof![Just("a"), Just("b"), Just("tex.png")], 1..4)
        .prop_map(|v| v.join("/"))
}

/// Every file under `root`, recursively, without following links.
fn walk(root: &Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(root).unwrap() {
        let e = e.unwrap();
        let t = e.file_type().unwrap();
        assert!(
            !t.is_symlink(),
            "a link was created: {}",
            e.path().display()
        );
        if t.is_dir() {
            walk(&e.path(), out);
        }
        out.push(e.path());
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(500))]

    /// A name passes the check only if it stays inside the folder it is joined to.
    #[test]
    fn checked_names_never_leave_their_folder(n in name()) {
        if check_name(&n).is_ok() {
            let base = Path::new("/cache/scene");
            let p = base.join(&n);
            prop_assert!(p.starts_with(base));
            prop_assert!(p.components().count() > base.components().count());
            prop_assert!(!n.split('/').any(|c| c == ".." || c == "." || c.is_empty()));
            prop_assert!(!n.contains('\\') && !n.contains('\0'));
        }
    }

    /// Damaged bundles decode to an error or to files that unpack strictly under the folder given.
    #[test]
    fn damaged_bundles_unpack_only_inside_their_folder(
        files in prop::collection::vec((prop_oneof![3 => safe_name(), 1 => name()], prop::collection::vec(any::<u8>(), 0..32)), 0..5),
        flips in prop_oneof![Just(Vec::new()), prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..4)],
        cut in prop::option::weighted(0.2, any::<prop::sample::Index>()),
    ) {
        let mut bytes = Bundle { files }.encode();
        for (at, x) in &flips {
            let i = at.index(bytes.len());
            bytes[i] ^= x | 1;
        }
        if let Some(c) = cut {
            bytes.truncate(c.index(bytes.len() + 1));
        }
        if let Ok(b) = Bundle::decode(&bytes) {
            for (n, _) in &b.files {
                prop_assert!(check_name(n).is_ok(), "decoded an unsafe name {n:?}");
            }
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path().join("scene");
            let _ = b.unpack_into(&dir);
            let mut all = Vec::new();
            walk(tmp.path(), &mut all);
            for p in all {
                prop_assert!(p.starts_with(&dir), "{} written outside {}", p.display(), dir.display());
            }
        }
    }

    /// Arbitrary bytes: an error or a bundle, never a panic, and a decoded bundle encodes back to them.
    #[test]
    fn arbitrary_bytes_decode_or_fail_cleanly(mut bytes in prop::collection::vec(any::<u8>(), 0..256), magic in any::<bool>()) {
        if magic && bytes.len() >= 12 {
            bytes[..8].copy_from_slice(b"GLBUNDL1");
            let count = bytes[8] as u32 % 4;
            bytes[8..12].copy_from_slice(&count.to_le_bytes());
        }
        if let Ok(b) = Bundle::decode(&bytes) {
            prop_assert_eq!(b.encode(), bytes);
        }
    }

    /// Packed payloads: lengths are checked, and what packs unpacks to itself.
    #[test]
    fn payloads_round_trip_and_bad_lengths_are_refused(
        idx in prop::collection::vec(any::<u32>(), 0..64),
        counts in prop::collection::vec(0u32..9, 0..64),
        spp in 0u32..9,
        junk in prop::collection::vec(any::<u8>(), 0..64),
        n in 0usize..64,
    ) {
        let wide: Vec<u64> = idx.iter().map(|&i| i as u64).collect();
        let packed = payload::pack_indices(&wide).unwrap();
        prop_assert_eq!(payload::unpack_indices(&packed), Some(wide));
        prop_assert!(payload::pack_indices(&[1u64 << 32]).is_none());
        prop_assert_eq!(payload::unpack_indices(&junk).is_some(), junk.len() % 4 == 0);
        let c = payload::pack_counts(&counts, spp);
        let back = payload::unpack_counts(&c, counts.len(), spp);
        prop_assert_eq!(back, Some(counts.clone()));
        let ok = payload::unpack_counts(&junk, n, spp);
        prop_assert_eq!(ok.is_some(), junk.is_empty() || junk.len() == n * 4);
    }
}
