//! A store file from disk (torn, foreign, truncated): opened or refused, never a panic.
#![no_main]

use gridlight_master::store::Store;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("run.store");
    std::fs::write(&p, data).unwrap();
    if let Ok(s) = Store::open(&p) {
        let k = s.keys();
        assert!(k.width > 0 && k.height > 0 && k.frames > 0);
    }
});
