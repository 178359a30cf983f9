//! A job's packed pixel indices and counts, as a worker unpacks them.
#![no_main]

use gridlight_proto::payload;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Some(v) = payload::unpack_indices(data) {
        assert_eq!(v.len() * 4, data.len());
        assert_eq!(payload::pack_indices(&v).as_deref(), Some(data));
    }
    let n = data.first().copied().unwrap_or(0) as usize;
    if let Some(c) = payload::unpack_counts(data, n, 4) {
        assert_eq!(c.len(), n);
    }
});
