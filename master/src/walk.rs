//! Walk order: where each pixel of the volume sits in the Sobol walk that every MQS pass follows.
//!
//! A pass is a circular shift of one walk over the padded power-of-two grid, and an MQS job is a run of
//! consecutive walk positions. A store whose records are kept in walk order — record r is the r-th
//! in-volume cell met walking from position 0 — receives a job as one or two contiguous byte ranges
//! instead of one page per pixel (a paper-sized store is 11 GB: one random page per pixel is random
//! I/O). [`WalkOrder`] maps both ways:
//!
//! - [`WalkOrder::ranks`]: a batch of pixels to runs of records. A job of consecutive walk pixels is
//!   checked with two ranks and comes out as one or two runs; any other pixel costs one rank.
//! - [`WalkOrder::rank`]: one pixel's record, from a table of in-volume counts per block of
//!   2^[`BLOCK_BITS`] positions plus a scan inside its block.
//! - [`WalkOrder::for_each`]: every pixel in record order, for the sequential reads that turn the walk
//!   back into frames.
//!
//! The map is the walk of [`crate::volume::Volume`] itself (the same Gray-code columns), so the two can
//! never disagree; a test checks it against [`crate::volume::Walker`] on many shapes.

use crate::volume::{Volume, Voxel};

/// log2 of the positions per block of the rank table: 4 MB of table for a 2^30-cell walk, and a rank
/// scans at most 1024 positions.
pub const BLOCK_BITS: u32 = 10;

/// The walk of one volume, indexed both ways.
#[derive(Debug)]
pub struct WalkOrder {
    width: u64,
    height: u64,
    frames: u64,
    /// Bit offsets of y and frame in a packed cell (x sits at 0).
    y_shift: u32,
    f_shift: u32,
    x_mask: u64,
    y_mask: u64,
    /// Index bits of the padded walk.
    m: u32,
    /// log2 of positions per block (BLOCK_BITS, or fewer for a small walk).
    r: u32,
    /// Packed cell toggled by Gray-code bit k.
    cols: Vec<u64>,
    /// Packed cell of Gray code G(l) for l < 2^r: cell(base + l) = cell(base) ^ low[l] for an aligned
    /// base. 32 bits (a padded walk has at most 2^32 cells) so the count below vectorises on any x86-64.
    low: Vec<u32>,
    /// Per byte of a packed cell (at most 32 bits): its contribution to the Gray code (the inverse of
    /// `cols`); tables past the cell's bits are zero.
    inv: Box<[[u32; 256]; 4]>,
    /// In-volume cells before block b.
    before: Vec<u32>,
    /// Division by the width and by a frame's pixels without a divide instruction (an MQS batch maps
    /// every pixel's volume index back to its cell: a 64-bit divide each would cost more than the rest).
    by_width: Divisor,
    by_frame: Divisor,
}

/// Exact division of any 32-bit numerator by a fixed divisor: the high half of one multiply (the
/// round-up method: with M = ⌊2^64 / d⌋ + 1, M·d − 2^64 < d ≤ 2^32, so ⌊n·M / 2^64⌋ = ⌊n / d⌋ for every
/// n < 2^32). M needs 65 bits for d = 1 only, which divides by doing nothing.
#[derive(Clone, Copy, Debug)]
struct Divisor {
    /// 0 for d = 1.
    magic: u64,
}

impl Divisor {
    fn new(d: u64) -> Divisor {
        assert!(d > 0 && d <= 1 << 32);
        Divisor {
            magic: if d == 1 {
                0
            } else {
                ((1u128 << 64) / d as u128 + 1) as u64
            },
        }
    }

    #[inline(always)]
    fn div(&self, n: u64) -> u64 {
        debug_assert!(n < 1 << 32);
        if self.magic == 0 {
            n
        } else {
            ((n as u128 * self.magic as u128) >> 64) as u64
        }
    }
}

impl WalkOrder {
    /// Builds the index; the rank table takes one pass over the padded walk (0.7–1.4 s for the
    /// paper's 1024×768×720 on one core of a 2-core machine: `bench store`'s `open_s`).
    pub fn new(volume: &Volume) -> WalkOrder {
        let [bx, by, bf] = volume.padded_bits();
        let m = bx + by + bf;
        let pack = |c: &[u32; 3]| c[0] as u64 | (c[1] as u64) << bx | (c[2] as u64) << (bx + by);
        let cols: Vec<u64> = volume.columns().iter().map(pack).collect();
        let r = BLOCK_BITS.min(m);
        // Invert the column matrix (cell = A·g over GF(2)) by Gauss–Jordan on (cell, g) pairs.
        let mut pairs: Vec<(u64, u64)> =
            cols.iter().enumerate().map(|(k, &c)| (c, 1 << k)).collect();
        let mut unit = vec![0u64; m as usize];
        for i in 0..pairs.len() {
            let pivot = (i..pairs.len())
                .max_by_key(|&j| 64 - pairs[j].0.leading_zeros())
                .expect("a column is left");
            pairs.swap(i, pivot);
            let (pc, pg) = pairs[i];
            assert!(
                pc != 0,
                "the walk's columns are independent (Volume checks full rank)"
            );
            let bit = 63 - pc.leading_zeros();
            for (j, p) in pairs.iter_mut().enumerate() {
                if j != i && p.0 >> bit & 1 == 1 {
                    p.0 ^= pc;
                    p.1 ^= pg;
                }
            }
        }
        for &(c, g) in &pairs {
            assert_eq!(c.count_ones(), 1, "reduced to unit vectors");
            unit[c.trailing_zeros() as usize] = g;
        }
        let mut inv = Box::new([[0u32; 256]; 4]);
        for (byte, t) in inv.iter_mut().enumerate() {
            for (v, e) in t.iter_mut().enumerate() {
                for b in 0..8 {
                    let bit = byte as u32 * 8 + b;
                    if v >> b & 1 == 1 && bit < m {
                        *e ^= unit[bit as usize] as u32;
                    }
                }
            }
        }
        let mut w = WalkOrder {
            width: volume.width as u64,
            height: volume.height as u64,
            frames: volume.frames as u64,
            y_shift: bx,
            f_shift: bx + by,
            x_mask: (1 << bx) - 1,
            y_mask: (1 << by) - 1,
            m,
            r,
            cols,
            low: Vec::new(),
            inv,
            before: Vec::new(),
            by_width: Divisor::new(volume.width as u64),
            by_frame: Divisor::new(volume.width as u64 * volume.height as u64),
        };
        w.low = (0..1u64 << r).map(|l| w.cell_at(l) as u32).collect();
        w.before = w.block_table();
        w
    }

    fn block_table(&self) -> Vec<u32> {
        let blocks = 1usize << (self.m - self.r);
        let mut counts = vec![0u32; blocks];
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(8);
        let chunk = blocks.div_ceil(threads).max(1);
        std::thread::scope(|s| {
            for (i, part) in counts.chunks_mut(chunk).enumerate() {
                s.spawn(move || {
                    for (j, c) in part.iter_mut().enumerate() {
                        let base = self.cell_at((((i * chunk) + j) as u64) << self.r);
                        *c = self.count_in(base, self.low.len());
                    }
                });
            }
        });
        let mut acc = 0u32;
        for c in counts.iter_mut() {
            let n = *c;
            *c = acc;
            acc += n;
        }
        counts
    }

    /// Pixels of the volume (records of a walk-order store).
    pub fn len(&self) -> u64 {
        self.width * self.height * self.frames
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn pack_index(&self, index: u64) -> u64 {
        let row = self.by_width.div(index);
        let f = self.by_frame.div(index);
        let x = index - row * self.width;
        let y = row - f * self.height;
        x | y << self.y_shift | f << self.f_shift
    }

    /// Packed cell at walk position `p`.
    fn cell_at(&self, p: u64) -> u64 {
        let g = p ^ (p >> 1);
        let mut c = 0u64;
        let mut bits = g;
        while bits != 0 {
            c ^= self.cols[bits.trailing_zeros() as usize];
            bits &= bits - 1;
        }
        c
    }

    /// Walk position of a packed cell.
    #[inline(always)]
    fn position_of(&self, c: u64) -> u64 {
        let c = c as u32;
        let t = &*self.inv;
        let g = t[0][(c & 0xff) as usize]
            ^ t[1][(c >> 8 & 0xff) as usize]
            ^ t[2][(c >> 16 & 0xff) as usize]
            ^ t[3][(c >> 24) as usize];
        // Inverse Gray code: each bit is the XOR of the bits above it.
        let mut p = g;
        p ^= p >> 1;
        p ^= p >> 2;
        p ^= p >> 4;
        p ^= p >> 8;
        p ^= p >> 16;
        p as u64
    }

    /// In-volume cells before walk position `p`.
    fn rank_of_position(&self, p: u64) -> u64 {
        let b = p >> self.r;
        let base = self.cell_at(b << self.r);
        let within = (p & ((1 << self.r) - 1)) as usize;
        self.before[b as usize] as u64 + self.count_in(base, within) as u64
    }

    /// In-volume cells among the first `n` positions of the block whose first cell is `base`. Branch
    /// free, so it vectorises: building the table for 2^30 positions is this loop.
    fn count_in(&self, base: u64, n: usize) -> u32 {
        // Every field is below 2^31, so signed 32-bit compares (SSE2 has them) are exact.
        let (xm, ym) = (self.x_mask as i32, self.y_mask as i32);
        let (w, h, f) = (self.width as i32, self.height as i32, self.frames as i32);
        let (ys, fs) = (self.y_shift, self.f_shift);
        let base = base as u32;
        self.low[..n]
            .iter()
            .map(|&l| {
                let c = base ^ l;
                let (x, y, fr) = ((c as i32) & xm, ((c >> ys) as i32) & ym, (c >> fs) as i32);
                ((x < w) & (y < h) & (fr < f)) as u32
            })
            .sum()
    }

    /// The record of the pixel with frame-major volume index `index` (`index < len()`).
    pub fn rank(&self, index: u64) -> u64 {
        debug_assert!(index < self.len());
        self.rank_of_position(self.position_of(self.pack_index(index)))
    }

    /// The records of a batch of pixels (frame-major volume indices, each `< len()`), as runs:
    /// `run(k, rank, n)` says pixels `k .. k + n` have records `rank .. rank + n`. An MQS job — a run of
    /// consecutive walk positions, wrapping at most once — comes out as one or two runs for a few
    /// nanoseconds a pixel; any other batch still maps exactly, a pixel at a time.
    ///
    /// A stretch of pixels whose walk positions strictly increase is consecutive exactly when the
    /// volume holds no other cell between its ends, i.e. when its end ranks differ by its length − 1:
    /// two ranks check a whole stretch, with no branch per pixel on the padding between them.
    pub fn ranks(&self, pixels: &[u64], mut run: impl FnMut(usize, u64, usize)) {
        let positions: Vec<u64> = pixels
            .iter()
            .map(|&i| self.position_of(self.pack_index(i)))
            .collect();
        let mut start = 0;
        while start < positions.len() {
            let mut end = start + 1;
            while end < positions.len() && positions[end] > positions[end - 1] {
                end += 1;
            }
            let first = self.rank_of_position(positions[start]);
            let n = end - start;
            if n == 1 || self.rank_of_position(positions[end - 1]) - first == n as u64 - 1 {
                run(start, first, n);
            } else {
                for (k, &p) in positions.iter().enumerate().take(end).skip(start) {
                    run(k, self.rank_of_position(p), 1);
                }
            }
            start = end;
        }
    }

    /// Every pixel in record order: `each(rank, voxel)` for rank 0, 1, …, len() − 1.
    pub fn for_each(&self, mut each: impl FnMut(u64, Voxel)) {
        let mut rank = 0u64;
        let (w, h, f) = (self.width, self.height, self.frames);
        let (xm, ym, ys, fs) = (self.x_mask, self.y_mask, self.y_shift, self.f_shift);
        // A block's in-volume cells are gathered without a branch, then visited in order: a branch
        // per position on the padding would mispredict half the time over 2^30 positions.
        let mut cells = vec![0u64; self.low.len()];
        for b in 0..1u64 << (self.m - self.r) {
            let base = self.cell_at(b << self.r);
            let mut n = 0;
            for &l in &self.low {
                let c = base ^ l as u64;
                cells[n] = c;
                n += (((c & xm) < w) & ((c >> ys & ym) < h) & ((c >> fs) < f)) as usize;
            }
            for &c in &cells[..n] {
                each(
                    rank,
                    Voxel {
                        x: (c & xm) as u32,
                        y: (c >> ys & ym) as u32,
                        frame: (c >> fs) as u32,
                    },
                );
                rank += 1;
            }
        }
    }

    /// Appends to `out` the volume indices of the pixels met walking on from position `*pos`, until
    /// `out` holds `n` or the walk ends (then `*pos` is the padded length). Several times faster than
    /// stepping a [`crate::volume::Walker`] (no branch on padding): for synthetic producers that must
    /// outrun the store they feed.
    pub fn fill(&self, pos: &mut u64, n: usize, out: &mut Vec<u64>) {
        let padded = 1u64 << self.m;
        let mask = (1u64 << self.r) - 1;
        let mut len = out.len();
        out.resize(n + self.low.len(), 0);
        let (w, h, f) = (self.width, self.height, self.frames);
        let (xm, ym, ys, fs) = (self.x_mask, self.y_mask, self.y_shift, self.f_shift);
        while len < n && *pos < padded {
            let block = *pos & !mask;
            let base = self.cell_at(block);
            let from = (*pos & mask) as usize;
            let mut l = from;
            while l < self.low.len() && len < n {
                let c = base ^ self.low[l] as u64;
                let (x, y, fr) = (c & xm, c >> ys & ym, c >> fs);
                out[len] = (fr * h + y) * w + x;
                len += ((x < w) & (y < h) & (fr < f)) as usize;
                l += 1;
            }
            *pos = block + l as u64;
        }
        out.truncate(len);
    }

    /// Bytes of memory the index holds.
    pub fn heap_bytes(&self) -> usize {
        self.before.len() * 4 + self.low.len() * 4 + 4 * 256 * 4 + self.cols.len() * 8
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn divisors_are_exact() {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for d in [
            1u64,
            2,
            3,
            7,
            48,
            320,
            768,
            1024,
            1080,
            1920 * 1080,
            786_432,
            (1 << 32) - 1,
            1 << 32,
        ] {
            let div = Divisor::new(d);
            for n in [0u64, 1, d - 1, d, d + 1, (1 << 32) - 1, (1 << 32) - 2] {
                if n < 1 << 32 {
                    assert_eq!(div.div(n), n / d, "{n} / {d}");
                }
            }
            for _ in 0..10_000 {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let n = state >> 32;
                assert_eq!(div.div(n), n / d, "{n} / {d}");
            }
        }
    }

    /// The volume's own walk from position 0 (pass 0's offset is 0): the records, in order.
    fn walk_from_zero(v: &Volume) -> Vec<u64> {
        let mut walker = crate::volume::Walker::at(v, 0, 0);
        let mut out = Vec::new();
        while let Some(p) = walker.next(v) {
            out.push(v.index(p));
        }
        out
    }

    fn ranks_of(order: &WalkOrder, pixels: &[u64], runs: &mut usize) -> Vec<u64> {
        let mut got = vec![u64::MAX; pixels.len()];
        order.ranks(pixels, |k, r, n| {
            *runs += 1;
            for j in 0..n {
                assert_eq!(got[k + j], u64::MAX, "pixel {} mapped twice", k + j);
                got[k + j] = r + j as u64;
            }
        });
        assert!(got.iter().all(|&r| r != u64::MAX), "every pixel mapped");
        got
    }

    /// Ranks agree with the volume's own walk: walking from position 0, the r-th pixel has rank r, and
    /// every pass (a circular shift) maps its pixels to consecutive ranks through [`WalkOrder::ranks`].
    #[test]
    fn ranks_follow_the_volumes_walk() {
        for (w, h, f) in [
            (1, 1, 1),
            (3, 5, 7),
            (17, 13, 11),
            (64, 48, 12),
            (31, 37, 41),
            (128, 1, 3),
            (4, 4, 256),
            (320, 240, 2),
            (48, 36, 24),
        ] {
            let v = Volume::new(w, h, f).unwrap();
            let order = WalkOrder::new(&v);
            let expected = walk_from_zero(&v);
            let mut seen = Vec::new();
            order.for_each(|r, vox| {
                assert_eq!(r, seen.len() as u64);
                seen.push(v.index(vox));
            });
            assert_eq!(seen, expected, "{w}x{h}x{f}: for_each is the walk");
            for (r, &i) in expected.iter().enumerate() {
                assert_eq!(order.rank(i), r as u64, "{w}x{h}x{f}: rank of {i}");
            }
            // A pass from another offset: consecutive ranks that wrap once.
            for pass in [1u64, 5] {
                let mut walker = v.walker(pass);
                let mut pixels = Vec::new();
                while let Some(p) = walker.next(&v) {
                    pixels.push(v.index(p));
                }
                let mut runs = 0;
                let got = ranks_of(&order, &pixels, &mut runs);
                let direct: Vec<u64> = pixels.iter().map(|&i| order.rank(i)).collect();
                assert_eq!(got, direct, "{w}x{h}x{f} pass {pass}");
                assert!(runs <= 2, "{w}x{h}x{f} pass {pass}: {runs} runs");
            }
            // Any order at all (a shuffled batch) still maps every pixel exactly.
            let mut shuffled = expected.clone();
            let mut state = 0x2545_f491_4f6c_dd1du64;
            for i in (1..shuffled.len()).rev() {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                shuffled.swap(i, (state % (i as u64 + 1)) as usize);
            }
            let got = ranks_of(&order, &shuffled, &mut 0);
            for (k, &i) in shuffled.iter().enumerate() {
                assert_eq!(got[k], order.rank(i));
            }
            // A job with a pixel missing in the middle is two runs, not one wrong one.
            if expected.len() > 8 {
                let mut holed = expected.clone();
                holed.remove(expected.len() / 2);
                let got = ranks_of(&order, &holed, &mut 0);
                for (k, &i) in holed.iter().enumerate() {
                    assert_eq!(got[k], order.rank(i), "{w}x{h}x{f}: holed batch");
                }
            }
        }
    }

    #[test]
    fn fill_is_the_walk() {
        for (w, h, f) in [(3, 5, 7), (64, 48, 12), (320, 240, 2)] {
            let v = Volume::new(w, h, f).unwrap();
            let order = WalkOrder::new(&v);
            let expected = walk_from_zero(&v);
            let (mut pos, mut got) = (0u64, Vec::new());
            while pos < v.padded_len() {
                let mut chunk = Vec::new();
                order.fill(&mut pos, 37, &mut chunk);
                assert!(chunk.len() == 37 || pos == v.padded_len());
                got.extend(chunk);
            }
            assert_eq!(got, expected, "{w}x{h}x{f}");
        }
    }

    /// The paper's size, checked sparsely: ranks of a long run of a pass are consecutive and agree with
    /// direct ranks; the table is the documented size.
    #[test]
    fn paper_sized_walk() {
        let v = Volume::new(1024, 768, 720).unwrap();
        let t = std::time::Instant::now();
        let order = WalkOrder::new(&v);
        eprintln!(
            "walk index for 1024x768x720: {:.2} s, {} KiB",
            t.elapsed().as_secs_f64(),
            order.heap_bytes() / 1024
        );
        assert!(order.heap_bytes() < 5 << 20);
        let mut walker = v.walker(3);
        let pixels: Vec<u64> = (0..200_000)
            .map(|_| v.index(walker.next(&v).unwrap()))
            .collect();
        let mut runs = 0;
        let got = ranks_of(&order, &pixels, &mut runs);
        for k in (0..pixels.len()).step_by(997) {
            assert_eq!(got[k], order.rank(pixels[k]));
        }
        assert!(runs <= 2);
        assert!(got.iter().all(|&r| r < v.len()));
    }
}
