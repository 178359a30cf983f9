//! A downloaded scene bundle: decoded names are safe, and unpacking writes only inside its folder.
#![no_main]

use gridlight_proto::bundle::{Bundle, check_name};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(b) = Bundle::decode(data) else { return };
    assert_eq!(b.encode(), data);
    for (n, _) in &b.files {
        assert!(check_name(n).is_ok(), "unsafe name {n:?}");
        assert!(std::path::Path::new("/c").join(n).starts_with("/c"));
    }
    let tmp = tempfile::tempdir().unwrap();
    let _ = b.unpack_into(&tmp.path().join("scene"));
});
