//! What writing one frame of the outputs costs, by part, with the PNG encoder the outputs used before
//! as the peer (one JSON line):
//!
//!     cargo run --release -p gridlight-master --example outputs -- [WIDTH HEIGHT]
//!
//! The frame is synthetic noise over a gradient, fully sampled (the usual case at scale): a noisy
//! frame is what a deadline leaves, and noise is what makes encoders slow. Reconstruction is also
//! timed on a sparse frame (a quarter of the pixels sampled: a paper-sized run on a small grid), with
//! the search as it was written before (a queue of indices, a division and bounds checks per
//! neighbour) as the peer.

use std::time::Instant;

use gridlight_frames::tonemap;
#[path = "../tests/common/queue_search.rs"]
mod queue_search;

use gridlight_frames::write_png;
use gridlight_master::keys::Reconstruction;
use gridlight_master::recon::reconstruct;
use gridlight_master::run::write_frame;
use gridlight_master::store::FrameSnapshot;
use image::ImageEncoder;
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use queue_search::{Seeds, nearest_by_queue};

/// Milliseconds per call, best of `n` (the least disturbed run).
fn best_ms(n: usize, mut f: impl FnMut()) -> f64 {
    (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let args: Vec<u32> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("WIDTH HEIGHT as numbers"))
        .collect();
    let (w, h) = match args[..] {
        [w, h] => (w, h),
        [] => (1024, 768),
        _ => panic!("usage: outputs [WIDTH HEIGHT]"),
    };
    let n = (w * h) as usize;
    let mut s = 0x9E37_79B9_7F4A_7C15u64;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let frame = |rnd: &mut dyn FnMut() -> f32| FrameSnapshot {
        width: w,
        height: h,
        mean: (0..n)
            .map(|i| {
                let g = (i as u32 % w) as f32 / w as f32;
                [g + 0.3 * rnd(), 0.5 * g + 0.3 * rnd(), 0.2 + 0.3 * rnd()]
            })
            .collect(),
        spp: vec![4; n],
        error: Vec::new(),
    };
    let (prev, cur, next) = (frame(&mut rnd), frame(&mut rnd), frame(&mut rnd));
    let reps = 5;
    let mut rec = None;
    let recon_ms = best_ms(reps, || {
        rec = Some(reconstruct(
            &cur,
            Some(&prev),
            Some(&next),
            Reconstruction::SpatioTemporal,
        ))
    });
    let rec = rec.unwrap();
    let mut sparse = frame(&mut rnd);
    for c in sparse.spp.iter_mut() {
        if rnd() >= 0.25 {
            *c = 0;
        }
    }
    for (m, &c) in sparse.mean.iter_mut().zip(&sparse.spp) {
        if c == 0 {
            *m = [0.0; 3];
        }
    }
    let mut got = None;
    let sparse_ms = best_ms(reps, || {
        got = Some(reconstruct(&sparse, None, None, Reconstruction::Nearest))
    });
    let mut before = Vec::new();
    let sparse_before_ms = best_ms(reps, || {
        before = nearest_by_queue(&sparse, Seeds::BesideHoles)
    });
    assert_eq!(
        got.unwrap().rgb,
        before,
        "the same reconstruction as before"
    );
    let mut rgb8 = Vec::new();
    let tonemap_ms = best_ms(reps, || {
        rgb8 = rec.rgb.iter().flat_map(|p| p.map(tonemap)).collect();
    });
    let png = |c: CompressionType| {
        let mut out = Vec::new();
        let ms = best_ms(reps, || {
            out.clear();
            PngEncoder::new_with_quality(&mut out, c, FilterType::Adaptive)
                .write_image(&rgb8, w, h, image::ExtendedColorType::Rgb8)
                .unwrap();
        });
        (ms, out.len())
    };
    let (png_default_ms, png_default_bytes) = png(CompressionType::Default);
    let (png_fast_ms, png_fast_bytes) = png(CompressionType::Fast);
    let dir = tempfile::tempdir().unwrap();
    let png_file_ms = best_ms(reps, || {
        write_png(&dir.path().join("f.png"), (w, h), &rgb8).unwrap();
    });
    let write_frame_ms = best_ms(reps, || {
        write_frame(dir.path(), 0, (w, h), &cur.spp, &rec).unwrap();
    });
    println!(
        "{}",
        serde_json::json!({
            "width": w, "height": h,
            "reconstruct_ms": recon_ms,
            "reconstruct_sparse_ms": sparse_ms,
            "reconstruct_sparse_before_ms": sparse_before_ms,
            "reconstruct_sparse_speedup": sparse_before_ms / sparse_ms,
            "tonemap_ms": tonemap_ms,
            "png_default_ms": png_default_ms, "png_default_bytes": png_default_bytes,
            "png_fast_ms": png_fast_ms, "png_fast_bytes": png_fast_bytes,
            "png_speedup": png_default_ms / png_fast_ms,
            "png_file_ms": png_file_ms,
            "write_frame_ms": write_frame_ms,
            "exr_ms_about": write_frame_ms - png_file_ms - tonemap_ms,
            "output_writers": gridlight_master::run::output_writers(),
        })
    );
}
