//! The nearest-neighbour reconstruction against the search as it was first written
//! (`common/queue_search.rs`): the same colours, and exactly the holes filled.

#[path = "common/queue_search.rs"]
mod queue_search;

use gridlight_master::keys::Reconstruction;
use gridlight_master::recon::reconstruct;
use gridlight_master::store::FrameSnapshot;
use queue_search::{Seeds, nearest_by_queue};

fn frame(w: u32, h: u32) -> FrameSnapshot {
    FrameSnapshot {
        width: w,
        height: h,
        mean: vec![[0.0; 3]; (w * h) as usize],
        spp: vec![0; (w * h) as usize],
        error: Vec::new(),
    }
}

#[test]
fn seeding_only_beside_holes_changes_nothing() {
    // Frames from nearly empty to nearly full, each pixel's value its own index (ties visible),
    // on shapes with edges everywhere.
    let mut state = 0x2545_f491_u32;
    for (w, h, density) in [37u32, 1, 64]
        .into_iter()
        .zip([23u32, 50, 1])
        .flat_map(|(w, h)| [0u32, 1, 5, 30, 70, 97, 100].map(|d| (w, h, d)))
    {
        let mut f = frame(w, h);
        for i in 0..(w * h) as usize {
            state ^= state << 13;
            state ^= state >> 17;
            state ^= state << 5;
            if state % 100 < density {
                f.mean[i] = [i as f32, 0.0, 1.0];
                f.spp[i] = 1;
            }
        }
        let r = reconstruct(&f, None, None, Reconstruction::Nearest);
        assert_eq!(
            r.rgb,
            nearest_by_queue(&f, Seeds::EverySample),
            "{w}x{h}, {density} % sampled"
        );
        let holes: Vec<bool> = f.spp.iter().map(|&s| s == 0).collect();
        assert_eq!(
            r.filled, holes,
            "{w}x{h}, {density} %: exactly the holes are filled"
        );
    }
}
