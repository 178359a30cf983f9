//! A worker's result payload into the master's check: accepted only when every value is good.
#![no_main]

use gridlight_master::control::coord::check_payload;
use gridlight_master::store::Counts;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < 3 {
        return;
    }
    let n = data[0] as usize % 64;
    let spp = data[1] as u32 % 8;
    let split = (data[2] as usize * data.len() / 256).min(data.len());
    let (sums, counts) = data[3..].split_at(split.saturating_sub(3).min(data.len() - 3));
    if let Ok(c) = check_payload(1, n, spp, sums, counts, 0) {
        assert_eq!(sums.len(), n * 12);
        for v in sums.chunks_exact(4) {
            let f = f32::from_le_bytes(v.try_into().unwrap());
            assert!(f.is_finite() && f >= 0.0, "accepted {f}");
        }
        if let Counts::PerPixel(v) = c {
            assert!(v.iter().all(|&k| k <= spp));
        }
    }
});
