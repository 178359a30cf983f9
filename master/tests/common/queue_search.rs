//! The in-frame hole search as it was first written — a queue of indices, a division and bounds
//! checks per neighbour — kept once, for two uses: the oracle that `recon::reconstruct`'s nearest
//! neighbour must equal (`tests/recon.rs`, every sample a seed), and the peer the outputs benchmark
//! times it against (`examples/outputs.rs`, seeds only beside holes, as the search ran before it moved
//! onto a padded copy).

use std::collections::VecDeque;

use gridlight_master::store::FrameSnapshot;

/// Which known pixels start the search.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[allow(dead_code)] // each includer uses one of them
pub enum Seeds {
    /// Every sampled pixel (the first version).
    EverySample,
    /// Only sampled pixels beside a hole (the same result, far fewer seeds in a dense frame).
    BesideHoles,
}

/// Each unsampled pixel of `cur` filled from the nearest sampled one (8-connected breadth-first
/// order, ties to the seed found first).
pub fn nearest_by_queue(cur: &FrameSnapshot, seeds: Seeds) -> Vec<[f32; 3]> {
    let (w, h) = (cur.width as usize, cur.height as usize);
    let mut rgb = cur.mean.clone();
    let mut known: Vec<bool> = cur.spp.iter().map(|&s| s > 0).collect();
    let seed: Vec<bool> = match seeds {
        Seeds::EverySample => known.clone(),
        Seeds::BesideHoles => {
            let mut seed = vec![false; w * h];
            for i in (0..w * h).filter(|&i| !known[i]) {
                let (x, y) = (i % w, i / w);
                for ny in y.saturating_sub(1)..(y + 2).min(h) {
                    for nx in x.saturating_sub(1)..(x + 2).min(w) {
                        let j = ny * w + nx;
                        seed[j] |= known[j];
                    }
                }
            }
            seed
        }
    };
    let mut queue: VecDeque<usize> = (0..w * h).filter(|&i| seed[i]).collect();
    while let Some(i) = queue.pop_front() {
        let (x, y) = ((i % w) as i64, (i / w) as i64);
        for dy in -1..=1i64 {
            for dx in -1..=1i64 {
                let (nx, ny) = (x + dx, y + dy);
                if (dx, dy) == (0, 0) || nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                let j = ny as usize * w + nx as usize;
                if !known[j] {
                    known[j] = true;
                    rgb[j] = rgb[i];
                    queue.push_back(j);
                }
            }
        }
    }
    rgb
}
