//! Filling pixels that received no sample: nearest neighbour within the frame (the paper), or a
//! spatio-temporal variant that first borrows the same pixel from the neighbouring frames.

use std::sync::Arc;

use crate::keys::Reconstruction;
use crate::store::FrameSnapshot;

/// A frame's final colours and which of them were reconstructed.
#[derive(Clone, Debug, PartialEq)]
pub struct Reconstructed {
    pub rgb: Vec<[f32; 3]>,
    pub filled: Vec<bool>,
}

/// A frame with its neighbours, as [`each_window`] hands them out: shared, so a frame can be
/// reconstructed on another thread while the next ones are read.
#[derive(Clone, Debug)]
pub struct FrameWindow {
    pub prev: Option<Arc<FrameSnapshot>>,
    pub cur: Arc<FrameSnapshot>,
    pub next: Option<Arc<FrameSnapshot>>,
}

impl FrameWindow {
    pub fn reconstruct(&self, how: Reconstruction) -> Reconstructed {
        reconstruct(&self.cur, self.prev.as_deref(), self.next.as_deref(), how)
    }
}

/// Reads frames `0..frames` in order, each once: `snapshot(f)` supplies frame `f`, `each(f, window)`
/// receives it with its neighbours. Stops at the first error of either.
pub fn each_window<E>(
    frames: u32,
    mut snapshot: impl FnMut(u32) -> Result<FrameSnapshot, E>,
    mut each: impl FnMut(u32, FrameWindow) -> Result<(), E>,
) -> Result<(), E> {
    if frames == 0 {
        return Ok(());
    }
    let mut prev: Option<Arc<FrameSnapshot>> = None;
    let mut cur = Arc::new(snapshot(0)?);
    for f in 0..frames {
        let next = if f + 1 < frames {
            Some(Arc::new(snapshot(f + 1)?))
        } else {
            None
        };
        each(
            f,
            FrameWindow {
                prev: prev.take(),
                cur: cur.clone(),
                next: next.clone(),
            },
        )?;
        prev = Some(cur);
        match next {
            Some(n) => cur = n,
            None => break,
        }
    }
    Ok(())
}

/// Reconstructs frames `0..frames` in order, each with its neighbours, holding three snapshots at a
/// time: `snapshot(f)` supplies frame `f`, `each(f, snapshot, reconstruction)` receives it. Stops at the
/// first error of either.
pub fn each_frame<E>(
    frames: u32,
    how: Reconstruction,
    snapshot: impl FnMut(u32) -> Result<FrameSnapshot, E>,
    mut each: impl FnMut(u32, &FrameSnapshot, &Reconstructed) -> Result<(), E>,
) -> Result<(), E> {
    each_window(frames, snapshot, |f, w| {
        let rec = w.reconstruct(how);
        each(f, &w.cur, &rec)
    })
}

/// Reconstructs `cur`; `prev`/`next` are the neighbouring frames when they exist.
pub fn reconstruct(
    cur: &FrameSnapshot,
    prev: Option<&FrameSnapshot>,
    next: Option<&FrameSnapshot>,
    how: Reconstruction,
) -> Reconstructed {
    let (w, h) = (cur.width as usize, cur.height as usize);
    let mut rgb = cur.mean.clone();
    let mut filled = vec![false; w * h];
    let mut known: Vec<bool> = cur.spp.iter().map(|&s| s > 0).collect();
    if how == Reconstruction::SpatioTemporal {
        for i in 0..w * h {
            if known[i] {
                continue;
            }
            let mut acc = [0f32; 3];
            let mut n = 0.0;
            for f in [prev, next].into_iter().flatten() {
                if f.spp[i] > 0 {
                    for c in 0..3 {
                        acc[c] += f.mean[i][c];
                    }
                    n += 1.0;
                }
            }
            if n > 0.0 {
                rgb[i] = acc.map(|v| v / n);
                filled[i] = true;
                known[i] = true;
            }
        }
    }
    // Multi-source breadth-first search: each unknown pixel takes the value of the first known pixel
    // whose wave reaches it. Only known pixels beside an unknown one can start a wave; the others
    // would leave the queue having reached nobody, so leaving them out changes no result (the seeds
    // keep their order) — and a frame sampled everywhere, the usual case at scale, needs no search.
    // The search runs on a copy of `known` padded by one known pixel all round: a neighbour needs no
    // bounds check and no division (a sparse paper-sized frame is 786 k pixels to visit, 720 times
    // over in the outputs).
    if known.iter().all(|&k| k) {
        return Reconstructed { rgb, filled };
    }
    let pw = w + 2;
    let mut kp = vec![true; pw * (h + 2)];
    for y in 0..h {
        kp[(y + 1) * pw + 1..(y + 1) * pw + 1 + w].copy_from_slice(&known[y * w..(y + 1) * w]);
    }
    // Neighbour offsets in the order the search visits them (row above, own row, row below; left to
    // right), in the padded and in the frame's own layout.
    let (pwi, wi) = (pw as isize, w as isize);
    let off_p: [isize; 8] = [-pwi - 1, -pwi, -pwi + 1, -1, 1, pwi - 1, pwi, pwi + 1];
    let off_u: [isize; 8] = [-wi - 1, -wi, -wi + 1, -1, 1, wi - 1, wi, wi + 1];
    let mut queue: Vec<(u32, u32)> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            let p = (y + 1) * pw + x + 1;
            if kp[p] && off_p.iter().any(|&o| !kp[(p as isize + o) as usize]) {
                queue.push((p as u32, (y * w + x) as u32));
            }
        }
    }
    let mut head = 0;
    while head < queue.len() {
        let (p, u) = queue[head];
        head += 1;
        for k in 0..8 {
            let q = (p as isize + off_p[k]) as usize;
            if !kp[q] {
                kp[q] = true;
                let v = (u as isize + off_u[k]) as usize;
                filled[v] = true;
                rgb[v] = rgb[u as usize];
                queue.push((q as u32, v as u32));
            }
        }
    }
    // A frame with no sample at all stays black, marked reconstructed.
    for y in 0..h {
        for x in 0..w {
            if !kp[(y + 1) * pw + x + 1] {
                filled[y * w + x] = true;
            }
        }
    }
    Reconstructed { rgb, filled }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(w: u32, h: u32, samples: &[(usize, [f32; 3])]) -> FrameSnapshot {
        let mut f = FrameSnapshot {
            width: w,
            height: h,
            mean: vec![[0.0; 3]; (w * h) as usize],
            spp: vec![0; (w * h) as usize],
            error: Vec::new(),
        };
        for &(i, c) in samples {
            f.mean[i] = c;
            f.spp[i] = 4;
        }
        f
    }

    #[test]
    fn nearest_neighbour_fills_from_the_closest_sample() {
        let f = frame(5, 1, &[(0, [1.0; 3]), (4, [3.0; 3])]);
        let r = reconstruct(&f, None, None, Reconstruction::Nearest);
        assert_eq!(
            r.rgb.iter().map(|c| c[0]).collect::<Vec<_>>(),
            vec![1.0, 1.0, 1.0, 3.0, 3.0]
        );
        assert_eq!(r.filled, vec![false, true, true, true, false]);
    }

    #[test]
    fn spatio_temporal_prefers_the_same_pixel_in_neighbouring_frames() {
        let cur = frame(3, 1, &[(0, [1.0; 3])]);
        let prev = frame(3, 1, &[(2, [5.0; 3])]);
        let next = frame(3, 1, &[(2, [7.0; 3])]);
        let r = reconstruct(
            &cur,
            Some(&prev),
            Some(&next),
            Reconstruction::SpatioTemporal,
        );
        assert_eq!(r.rgb[2], [6.0; 3]);
        assert_eq!(
            r.rgb[1], [1.0; 3],
            "ties go to the in-frame neighbour found first"
        );
    }
}
