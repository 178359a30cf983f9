//! Walk order: where each pixel of the volume sits in the Sobol walk that every MQS pass follows, and
//! where its record sits in a walk-order store.
//!
//! A pass is a circular shift of one walk over the padded power-of-two grid, and an MQS job is a run of
//! consecutive walk positions. A store whose records follow the walk receives a job as a few contiguous
//! byte ranges instead of one page per pixel (a paper-sized store is 11 GB: one random page per pixel
//! is random I/O). Two record orders are built from the walk:
//!
//! - **plain** — record r is the r-th in-volume cell met walking from position 0. A job is one or two
//!   runs of records. Reading frames back means transposing the whole store.
//! - **grouped** — the frames are cut into groups of 2^s consecutive frames (the top bits of the padded
//!   frame coordinate), records are stored group after group, and inside a group in walk order. A job
//!   is then one run of records per group (a few hundred bytes each at the paper's size), and a group's
//!   frames are one sequential read of its records: no transpose, no temporary files.
//!
//! Both orders, and the walk itself, are *linear* maps over GF(2) from an order position to a packed
//! cell (the walk is the volume's Gray-code columns; the grouped order is the walk restricted to the
//! coset of positions whose cells lie in one group, enumerated in walk order — see
//! [`LinearOrder::grouped`]), so one piece of machinery ([`LinearOrder`]) indexes each of them both ways:
//!
//! - [`WalkOrder::ranks`]: a batch of pixels to their records. A job of consecutive walk pixels is
//!   checked with two walk ranks and comes out as one or two runs (plain), or one run per group with
//!   one rank per group (grouped); any other pixel costs one rank.
//! - [`WalkOrder::rank`]: one pixel's record, from a table of in-volume counts per block of
//!   2^[`BLOCK_BITS`] positions plus a scan inside its block.
//! - [`WalkOrder::for_each`] / [`WalkOrder::for_each_in_group`]: pixels in record order, for the
//!   sequential reads that turn records back into frames.
//!
//! The walk is the volume's own (the same Gray-code columns as [`crate::volume::Volume`]), so the two
//! can never disagree; tests check both orders against [`crate::volume::Walker`] on many shapes.

use crate::volume::{Volume, Voxel};

/// log2 of the positions per block of the rank tables: 4 MB of table for a 2^30-cell walk, and a rank
/// scans at most 1024 positions.
pub const BLOCK_BITS: u32 = 10;

/// The padded grid's shape: how a cell is packed, and which cells lie in the volume.
#[derive(Clone, Copy, Debug)]
struct Grid {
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
}

impl Grid {
    #[inline(always)]
    fn inside(&self, c: u64) -> bool {
        ((c & self.x_mask) < self.width)
            & ((c >> self.y_shift & self.y_mask) < self.height)
            & ((c >> self.f_shift) < self.frames)
    }

    #[inline(always)]
    fn voxel(&self, c: u64) -> Voxel {
        Voxel {
            x: (c & self.x_mask) as u32,
            y: (c >> self.y_shift & self.y_mask) as u32,
            frame: (c >> self.f_shift) as u32,
        }
    }
}

/// An order of the padded grid's cells that is linear over GF(2): the cell at position u is the XOR
/// of `cols[j]` over the set bits j of u. Indexed both ways, with the in-volume cells ranked.
#[derive(Debug)]
struct LinearOrder {
    grid: Grid,
    /// Packed cell of position 2^j.
    cols: Vec<u64>,
    /// Packed cell of position l for l < 2^r: cell(base + l) = cell(base) ^ low[l] for an aligned
    /// base. 32 bits (a padded walk has at most 2^32 cells) so the count below vectorises on any x86-64.
    low: Vec<u32>,
    /// Per byte of a packed cell (at most 32 bits): its contribution to the position (the inverse of
    /// `cols`); tables past the cell's bits are zero.
    inv: Box<[[u32; 256]; 4]>,
    /// In-volume cells before block b.
    before: Vec<u32>,
}

impl LinearOrder {
    fn new(grid: Grid, cols: Vec<u64>) -> LinearOrder {
        let m = grid.m;
        assert_eq!(cols.len(), m as usize);
        // Invert the column matrix (cell = A·u over GF(2)) by Gauss–Jordan on (cell, u) pairs.
        let mut pairs: Vec<(u64, u64)> =
            cols.iter().enumerate().map(|(k, &c)| (c, 1 << k)).collect();
        let mut unit = vec![0u64; m as usize];
        for i in 0..pairs.len() {
            let pivot = (i..pairs.len())
                .max_by_key(|&j| 64 - pairs[j].0.leading_zeros())
                .expect("a column is left");
            pairs.swap(i, pivot);
            let (pc, pg) = pairs[i];
            assert!(pc != 0, "the order's columns are independent");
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
        let mut o = LinearOrder {
            grid,
            cols,
            low: Vec::new(),
            inv,
            before: Vec::new(),
        };
        o.low = (0..1u64 << grid.r).map(|l| o.cell_at(l) as u32).collect();
        o.before = o.block_table();
        o
    }

    /// The record order that stores frames in groups of 2^(bf − k) (k = `group_bits`, bf the padded
    /// frame bits), each group in the order of `walk` (whose positions must be walk positions).
    ///
    /// The group of the cell at walk position p is G(p) = top k bits of cell(p), linear in p. Its
    /// rows are reduced so that each has a pivot — its lowest set bit — that no other row has. The
    /// positions of group g are then the solutions of G(p) = g: the non-pivot ("free") bits of p range
    /// freely and fix the pivot bits. Between two solutions the highest differing bit is always free
    /// (a pivot bit depends only on the free bits above it), so walk order within a group is the order
    /// of the free bits read as a number t. Position u = g·2^(m−k) + t of the grouped order is then
    /// p(u) = D(t) ^ q(g) with D and q linear, and its cell is linear in u as well.
    fn grouped(walk: &LinearOrder, group_bits: u32) -> LinearOrder {
        let grid = walk.grid;
        let (m, k) = (grid.m, group_bits);
        assert!(
            k >= 1 && k <= m - grid.f_shift,
            "group bits within the frame bits"
        );
        let gid = |c: u64| c >> (m - k);
        // Row i: which walk-position bits toggle bit i of the group; `combo` says which of the
        // original rows a reduced row sums.
        let mut rows: Vec<(u64, u64, u32)> = Vec::new(); // (mask over p, combo over g, pivot)
        for i in 0..k {
            let mut mask = 0u64;
            for (j, &c) in walk.cols.iter().enumerate() {
                mask |= (gid(c) >> i & 1) << j;
            }
            let mut combo = 1u64 << i;
            for &(rm, rc, rp) in &rows {
                if mask >> rp & 1 == 1 {
                    mask ^= rm;
                    combo ^= rc;
                }
            }
            assert!(mask != 0, "the walk reaches every group");
            let pivot = mask.trailing_zeros();
            for row in rows.iter_mut() {
                if row.0 >> pivot & 1 == 1 {
                    row.0 ^= mask;
                    row.1 ^= combo;
                }
            }
            rows.push((mask, combo, pivot));
        }
        let pivots: u64 = rows.iter().map(|r| 1u64 << r.2).fold(0, |a, b| a | b);
        let free: Vec<u32> = (0..m).filter(|&j| pivots >> j & 1 == 0).collect();
        let mut cols = Vec::with_capacity(m as usize);
        // D(2^i): free bit i set, pivot bits that keep the group at 0.
        for &j in &free {
            let mut p = 1u64 << j;
            for &(rm, _, rp) in &rows {
                p |= (((rm & p).count_ones() & 1) as u64) << rp;
            }
            cols.push(walk.cell_at(p));
        }
        // q(2^i): only pivot bits, set so that the group is 2^i.
        for i in 0..k {
            let mut p = 0u64;
            for &(_, rc, rp) in &rows {
                p |= (rc >> i & 1) << rp;
            }
            cols.push(walk.cell_at(p));
        }
        LinearOrder::new(grid, cols)
    }

    fn block_table(&self) -> Vec<u32> {
        let blocks = 1usize << (self.grid.m - self.grid.r);
        let mut counts = vec![0u32; blocks];
        let threads = std::thread::available_parallelism()
            .map_or(1, |n| n.get())
            .min(8);
        let chunk = blocks.div_ceil(threads).max(1);
        std::thread::scope(|s| {
            for (i, part) in counts.chunks_mut(chunk).enumerate() {
                s.spawn(move || {
                    for (j, c) in part.iter_mut().enumerate() {
                        let base = self.cell_at((((i * chunk) + j) as u64) << self.grid.r);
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

    /// Packed cell at position `u`.
    fn cell_at(&self, u: u64) -> u64 {
        let mut c = 0u64;
        let mut bits = u;
        while bits != 0 {
            c ^= self.cols[bits.trailing_zeros() as usize];
            bits &= bits - 1;
        }
        c
    }

    /// Position of a packed cell.
    #[inline(always)]
    fn position_of(&self, c: u64) -> u64 {
        let c = c as u32;
        let t = &*self.inv;
        (t[0][(c & 0xff) as usize]
            ^ t[1][(c >> 8 & 0xff) as usize]
            ^ t[2][(c >> 16 & 0xff) as usize]
            ^ t[3][(c >> 24) as usize]) as u64
    }

    /// In-volume cells before position `u`.
    fn rank_of_position(&self, u: u64) -> u64 {
        let r = self.grid.r;
        let b = u >> r;
        let base = self.cell_at(b << r);
        let within = (u & ((1 << r) - 1)) as usize;
        self.before[b as usize] as u64 + self.count_in(base, within) as u64
    }

    /// In-volume cells among the first `n` positions of the block whose first cell is `base`. Branch
    /// free, so it vectorises: building the table for 2^30 positions is this loop.
    fn count_in(&self, base: u64, n: usize) -> u32 {
        // Every field is below 2^31, so signed 32-bit compares (SSE2 has them) are exact.
        let g = &self.grid;
        let (xm, ym) = (g.x_mask as i32, g.y_mask as i32);
        let (w, h, f) = (g.width as i32, g.height as i32, g.frames as i32);
        let (ys, fs) = (g.y_shift, g.f_shift);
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

    /// The in-volume cells of blocks `blocks`, in order: `each(rank, cell)`, ranks counting on from
    /// the first block's.
    fn for_each_in(&self, blocks: std::ops::Range<u64>, mut each: impl FnMut(u64, u64)) {
        self.blocks_in(blocks, |rank, cells| {
            for (j, &c) in cells.iter().enumerate() {
                each(rank + j as u64, c);
            }
        });
    }

    /// As [`LinearOrder::for_each_in`], a block at a time: `each(first rank, cells)`.
    fn blocks_in(&self, blocks: std::ops::Range<u64>, mut each: impl FnMut(u64, &[u64])) {
        let g = self.grid;
        let Some(&first) = self.before.get(blocks.start as usize) else {
            return;
        };
        let mut rank = first as u64;
        // A block's in-volume cells are gathered without a branch, then visited in order: a branch
        // per position on the padding would mispredict half the time over 2^30 positions.
        let mut cells = vec![0u64; self.low.len()];
        for b in blocks {
            let base = self.cell_at(b << g.r);
            let mut n = 0;
            for &l in &self.low {
                let c = base ^ l as u64;
                cells[n] = c;
                n += g.inside(c) as usize;
            }
            each(rank, &cells[..n]);
            rank += n as u64;
        }
    }
}

/// Working buffers of [`WalkOrder::ranks_in_groups`].
#[derive(Default)]
struct Scratch {
    cells: Vec<u64>,
    positions: Vec<u64>,
    first_of: Vec<u64>,
    count: Vec<u32>,
    at: Vec<u32>,
    groups: Vec<u32>,
    order: Vec<u32>,
}

/// The walk of one volume, and the record order of a walk-order store, indexed both ways.
#[derive(Debug)]
pub struct WalkOrder {
    grid: Grid,
    walk: LinearOrder,
    /// The grouped record order; `None` when records follow the walk itself.
    grouped: Option<LinearOrder>,
    /// log2 of frames per group (the padded frame bits when there is one group).
    group_shift: u32,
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
    /// The walk, with records in walk order (one group of frames). The rank table takes one pass over
    /// the padded walk (0.3–1.4 s for the paper's 1024×768×720 on one core of a 2-core machine:
    /// `bench store`'s `open_s`).
    pub fn new(volume: &Volume) -> WalkOrder {
        Self::with_groups(volume, 0)
    }

    /// The walk, with records in groups of `frames_per_group` frames (a power of two; as many as the
    /// padded frames, or more, is one group: records in walk order).
    pub fn grouped(volume: &Volume, frames_per_group: u32) -> WalkOrder {
        assert!(frames_per_group.is_power_of_two(), "{frames_per_group}");
        let bf = volume.padded_bits()[2];
        Self::with_groups(volume, bf.saturating_sub(frames_per_group.trailing_zeros()))
    }

    fn with_groups(volume: &Volume, group_bits: u32) -> WalkOrder {
        let [bx, by, bf] = volume.padded_bits();
        let m = bx + by + bf;
        let grid = Grid {
            width: volume.width as u64,
            height: volume.height as u64,
            frames: volume.frames as u64,
            y_shift: bx,
            f_shift: bx + by,
            x_mask: (1 << bx) - 1,
            y_mask: (1 << by) - 1,
            m,
            // Blocks never straddle two groups.
            r: BLOCK_BITS.min(m - group_bits),
        };
        let pack = |c: &[u32; 3]| c[0] as u64 | (c[1] as u64) << bx | (c[2] as u64) << (bx + by);
        // The volume's columns are per Gray-code bit; walk position 2^j has Gray code 2^j ^ 2^(j−1).
        let gray: Vec<u64> = volume.columns().iter().map(pack).collect();
        let cols = (0..m as usize)
            .map(|j| gray[j] ^ if j > 0 { gray[j - 1] } else { 0 })
            .collect();
        let walk = LinearOrder::new(grid, cols);
        let grouped = (group_bits > 0).then(|| LinearOrder::grouped(&walk, group_bits));
        WalkOrder {
            grid,
            walk,
            grouped,
            group_shift: bf - group_bits,
            by_width: Divisor::new(volume.width as u64),
            by_frame: Divisor::new(volume.width as u64 * volume.height as u64),
        }
    }

    /// The record order.
    fn records(&self) -> &LinearOrder {
        self.grouped.as_ref().unwrap_or(&self.walk)
    }

    /// Frames per group of records (a power of two; at least the volume's frames when records follow
    /// the walk in one group).
    pub fn frames_per_group(&self) -> u32 {
        1 << self.group_shift
    }

    /// Whether records are kept in groups of frames (rather than in walk order throughout).
    pub fn is_grouped(&self) -> bool {
        self.grouped.is_some()
    }

    /// Pixels of the volume (records of a walk-order store).
    pub fn len(&self) -> u64 {
        self.grid.width * self.grid.height * self.grid.frames
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn pack_index(&self, index: u64) -> u64 {
        let g = &self.grid;
        let row = self.by_width.div(index);
        let f = self.by_frame.div(index);
        let x = index - row * g.width;
        let y = row - f * g.height;
        x | y << g.y_shift | f << g.f_shift
    }

    /// The record of the pixel with frame-major volume index `index` (`index < len()`).
    pub fn rank(&self, index: u64) -> u64 {
        debug_assert!(index < self.len());
        let o = self.records();
        o.rank_of_position(o.position_of(self.pack_index(index)))
    }

    /// The record of a job's first pixel when the job's records are one run from it (records in walk
    /// order: a job of consecutive walk pixels is consecutive records, wrapping once at most); `None`
    /// when records are grouped (a job is then one run per group).
    pub fn run_start(&self, first_pixel: u64) -> Option<u64> {
        (!self.is_grouped()).then(|| self.rank(first_pixel))
    }

    /// The records of a batch of pixels (frame-major volume indices, each `< len()`), as runs:
    /// `run(k, rank, n)` says pixels `k .. k + n` have records `rank .. rank + n`. An MQS job — a run of
    /// consecutive walk positions, wrapping at most once — is mapped for a few nanoseconds a pixel: in
    /// walk order as one or two runs; grouped, a pixel at a time from one rank per group it meets. Any
    /// other batch still maps exactly, a pixel at a time.
    ///
    /// A stretch of pixels whose walk positions strictly increase is consecutive exactly when the
    /// volume holds no other cell between its ends, i.e. when its end ranks differ by its length − 1:
    /// two ranks check a whole stretch, with no branch per pixel on the padding between them.
    pub fn ranks(&self, pixels: &[u64], run: impl FnMut(usize, u64, usize)) {
        let run = std::cell::RefCell::new(run);
        self.ranks_in_groups(
            pixels,
            |k, rank, n| (run.borrow_mut())(k, rank, n),
            |_, rank, ks| {
                let mut run = run.borrow_mut();
                for (j, &k) in ks.iter().enumerate() {
                    run(k as usize, rank + j as u64, 1);
                }
            },
        )
    }

    /// As [`WalkOrder::ranks`], but grouped records come a group at a time: `group_run(group, first,
    /// pixels)` says the batch's pixels `pixels` (positions in the batch, increasing) have the group's
    /// records `first ..`, in order. A stretch of consecutive walk pixels gives one call per group it
    /// meets (its pixels gathered by group: the records are then written front to back, one group
    /// after another, instead of ~180 write fronts at once); any other pixel a call of its own.
    /// Records in walk order come as `run(k, rank, n)`, as from [`WalkOrder::ranks`].
    pub fn ranks_in_groups(
        &self,
        pixels: &[u64],
        mut run: impl FnMut(usize, u64, usize),
        mut group_run: impl FnMut(u32, u64, &[u32]),
    ) {
        // Buffers reused from batch to batch: allocated afresh, a batch's megabytes would be fresh
        // pages to fault in every time (measured: a tenth of the store thread).
        thread_local! {
            static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::default();
        }
        let mut scratch = SCRATCH.with(|s| s.take());
        let Scratch {
            cells,
            positions,
            first_of,
            count,
            at,
            groups,
            order,
        } = &mut scratch;
        cells.clear();
        cells.extend(pixels.iter().map(|&i| self.pack_index(i)));
        positions.clear();
        positions.extend(cells.iter().map(|&c| self.walk.position_of(c)));
        let grouped = self.grouped.as_ref();
        // A grouped position is (group, walk order inside it): the group is its top bits.
        let tbits = self.grid.f_shift + self.group_shift;
        let ngroups = self.groups() as usize;
        let mut start = 0;
        while start < positions.len() {
            let mut end = start + 1;
            while end < positions.len() && positions[end] > positions[end - 1] {
                end += 1;
            }
            let first = self.walk.rank_of_position(positions[start]);
            let n = end - start;
            let consecutive =
                n == 1 || self.walk.rank_of_position(positions[end - 1]) - first == n as u64 - 1;
            match grouped {
                None if consecutive => run(start, first, n),
                // Consecutive walk cells: within each group, the group's consecutive records. A
                // counting sort gathers each group's pixels.
                Some(g) if consecutive => {
                    first_of.clear();
                    first_of.resize(ngroups, u64::MAX);
                    count.clear();
                    count.resize(ngroups + 1, 0u32);
                    groups.clear();
                    for &c in &cells[start..end] {
                        let u = g.position_of(c);
                        let group = (u >> tbits) as usize;
                        groups.push(group as u32);
                        if first_of[group] == u64::MAX {
                            first_of[group] = g.rank_of_position(u);
                        }
                        count[group + 1] += 1;
                    }
                    for i in 0..ngroups {
                        count[i + 1] += count[i];
                    }
                    order.clear();
                    order.resize(n, 0u32);
                    at.clear();
                    at.extend_from_slice(count);
                    for (k, &group) in (start..end).zip(groups.iter()) {
                        order[at[group as usize] as usize] = k as u32;
                        at[group as usize] += 1;
                    }
                    for group in 0..ngroups {
                        let (a, b) = (count[group] as usize, count[group + 1] as usize);
                        if b > a {
                            group_run(group as u32, first_of[group], &order[a..b]);
                        }
                    }
                }
                _ => {
                    let o = self.records();
                    for (k, &c) in cells.iter().enumerate().take(end).skip(start) {
                        let u = o.position_of(c);
                        let rank = o.rank_of_position(u);
                        match grouped {
                            None => run(k, rank, 1),
                            Some(_) => group_run((u >> tbits) as u32, rank, &[k as u32]),
                        }
                    }
                }
            }
            start = end;
        }
        SCRATCH.with(|s| s.replace(scratch));
    }

    /// Every pixel in record order: `each(rank, voxel)` for rank 0, 1, …, len() − 1.
    pub fn for_each(&self, mut each: impl FnMut(u64, Voxel)) {
        let o = self.records();
        let g = self.grid;
        o.for_each_in(0..1u64 << (g.m - g.r), |rank, c| each(rank, g.voxel(c)));
    }

    /// The pixels of the frames `group · frames_per_group() ..` (those of them in the volume) in record
    /// order, which is also their order in the walk: `each(rank, voxel)` with consecutive ranks.
    pub fn for_each_in_group(&self, group: u32, mut each: impl FnMut(u64, Voxel)) {
        let g = self.grid;
        self.records()
            .for_each_in(self.group_blocks(group), |rank, c| each(rank, g.voxel(c)));
    }

    /// Groups of frames the padded grid holds (those past the volume's frames hold no record).
    pub fn groups(&self) -> u32 {
        1 << (self.grid.m - self.grid.f_shift - self.group_shift)
    }

    /// The rank-table blocks of group `group` (blocks never straddle two groups).
    fn group_blocks(&self, group: u32) -> std::ops::Range<u64> {
        let g = self.grid;
        let per = 1u64 << (g.f_shift + self.group_shift - g.r);
        let from = group as u64 * per;
        from.min(1 << (g.m - g.r))..(from + per).min(1 << (g.m - g.r))
    }

    /// As [`WalkOrder::for_each_in_group`], up to 2^[`BLOCK_BITS`] pixels at a time:
    /// `each(first rank, pixels)` with the pixels' frame-major volume indices (a consumer that scatters
    /// them can fetch ahead).
    pub fn blocks_in_group(&self, group: u32, mut each: impl FnMut(u64, &[u64])) {
        let g = self.grid;
        let o = self.records();
        let mut index = Vec::with_capacity(o.low.len());
        o.blocks_in(self.group_blocks(group), |rank, cells| {
            index.clear();
            index.extend(cells.iter().map(|&c| {
                let v = g.voxel(c);
                (v.frame as u64 * g.height + v.y as u64) * g.width + v.x as u64
            }));
            each(rank, &index);
        });
    }

    /// Records of group `group`: `first .. end`.
    pub fn group_records(&self, group: u32) -> std::ops::Range<u64> {
        let o = self.records();
        let at = |b: u64| o.before.get(b as usize).map_or(self.len(), |&r| r as u64);
        let blocks = self.group_blocks(group);
        at(blocks.start)..at(blocks.end)
    }

    /// Appends to `out` the volume indices of the pixels met walking on from position `*pos`, until
    /// `out` holds `n` or the walk ends (then `*pos` is the padded length). Several times faster than
    /// stepping a [`crate::volume::Walker`] (no branch on padding): for synthetic producers that must
    /// outrun the store they feed.
    pub fn fill(&self, pos: &mut u64, n: usize, out: &mut Vec<u64>) {
        let o = &self.walk;
        let g = self.grid;
        let padded = 1u64 << g.m;
        let mask = (1u64 << g.r) - 1;
        let mut len = out.len();
        out.resize(n + o.low.len(), 0);
        while len < n && *pos < padded {
            let block = *pos & !mask;
            let base = o.cell_at(block);
            let from = (*pos & mask) as usize;
            let mut l = from;
            while l < o.low.len() && len < n {
                let c = base ^ o.low[l] as u64;
                let v = g.voxel(c);
                out[len] = (v.frame as u64 * g.height + v.y as u64) * g.width + v.x as u64;
                len += g.inside(c) as usize;
                l += 1;
            }
            *pos = block + l as u64;
        }
        out.truncate(len);
    }

    /// Bytes of memory the index holds.
    pub fn heap_bytes(&self) -> usize {
        let one =
            |o: &LinearOrder| o.before.len() * 4 + o.low.len() * 4 + 4 * 256 * 4 + o.cols.len() * 8;
        one(&self.walk) + self.grouped.as_ref().map_or(0, one)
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

    /// Ranks agree with the volume's own walk: walking from position 0, the r-th pixel has rank r
    /// (records in walk order), or records are the walk stably sorted by frame group (grouped); every
    /// pass (a circular shift) maps its pixels through [`WalkOrder::ranks`] to the same ranks in one or
    /// two runs (walk order) or one run per group (grouped).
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
            let walk = walk_from_zero(&v);
            let padded_frames = 1u32 << v.padded_bits()[2];
            let mut sizes = vec![0u32];
            sizes.extend((0..v.padded_bits()[2]).map(|s| 1u32 << s));
            for group in sizes {
                let order = if group == 0 {
                    WalkOrder::new(&v)
                } else {
                    WalkOrder::grouped(&v, group)
                };
                let per = order.frames_per_group();
                assert_eq!(order.is_grouped(), group != 0, "{w}x{h}x{f}/{group}");
                assert!(group == 0 || per == group);
                assert!(group != 0 || per == padded_frames);
                let mut expected = walk.clone();
                expected.sort_by_key(|&i| v.voxel(i).frame / per);
                let what = format!("{w}x{h}x{f} in groups of {per}");
                let mut seen = Vec::new();
                order.for_each(|r, vox| {
                    assert_eq!(r, seen.len() as u64);
                    seen.push(v.index(vox));
                });
                assert_eq!(seen, expected, "{what}: for_each is the record order");
                for (r, &i) in expected.iter().enumerate() {
                    assert_eq!(order.rank(i), r as u64, "{what}: rank of {i}");
                }
                // Groups one by one: the same records, consecutive ranks, the documented range.
                let mut again = Vec::new();
                for g in 0..padded_frames / per {
                    let range = order.group_records(g);
                    let mut next = range.start;
                    order.for_each_in_group(g, |r, vox| {
                        assert_eq!(r, next, "{what}: group {g}");
                        assert_eq!(vox.frame / per, g, "{what}: group {g}");
                        next += 1;
                        again.push(v.index(vox));
                    });
                    assert_eq!(next, range.end, "{what}: group {g} ends its range");
                }
                assert_eq!(again, expected, "{what}: groups in order are the records");
                // A pass from another offset: the same ranks as pixel by pixel, in few runs.
                for pass in [1u64, 5] {
                    let mut walker = v.walker(pass);
                    let mut pixels = Vec::new();
                    while let Some(p) = walker.next(&v) {
                        pixels.push(v.index(p));
                    }
                    let mut runs = 0;
                    let got = ranks_of(&order, &pixels, &mut runs);
                    let direct: Vec<u64> = pixels.iter().map(|&i| order.rank(i)).collect();
                    assert_eq!(got, direct, "{what} pass {pass}");
                    if group == 0 {
                        assert!(runs <= 2, "{what} pass {pass}: {runs} runs");
                    }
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
                    assert_eq!(got[k], order.rank(i), "{what}: shuffled");
                }
                // A job with a pixel missing in the middle maps right, not as one wrong run.
                if walk.len() > 8 {
                    let mut holed = walk.clone();
                    holed.remove(walk.len() / 2);
                    let got = ranks_of(&order, &holed, &mut 0);
                    for (k, &i) in holed.iter().enumerate() {
                        assert_eq!(got[k], order.rank(i), "{what}: holed batch");
                    }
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

    /// The paper's size, checked sparsely: ranks of a long run of a pass agree with direct ranks (in
    /// one or two runs for records in walk order), in both orders; the tables are the documented size.
    #[test]
    fn paper_sized_walk() {
        let v = Volume::new(1024, 768, 720).unwrap();
        for group in [0u32, 4] {
            let t = std::time::Instant::now();
            let order = if group == 0 {
                WalkOrder::new(&v)
            } else {
                WalkOrder::grouped(&v, group)
            };
            eprintln!(
                "walk index for 1024x768x720 in groups of {}: {:.2} s, {} KiB",
                order.frames_per_group(),
                t.elapsed().as_secs_f64(),
                order.heap_bytes() / 1024
            );
            assert!(order.heap_bytes() < if group == 0 { 5 << 20 } else { 10 << 20 });
            let mut walker = v.walker(3);
            let pixels: Vec<u64> = (0..200_000)
                .map(|_| v.index(walker.next(&v).unwrap()))
                .collect();
            let mut runs = 0;
            let got = ranks_of(&order, &pixels, &mut runs);
            for k in (0..pixels.len()).step_by(997) {
                assert_eq!(got[k], order.rank(pixels[k]));
            }
            assert!(group != 0 || runs <= 2);
            assert!(got.iter().all(|&r| r < v.len()));
            if group != 0 {
                // Frames 0..4 are the first records; the last group holds the last frames.
                assert_eq!(order.group_records(0), 0..4 * 1024 * 768);
                assert_eq!(order.group_records(179).end, v.len());
                assert_eq!(order.group_records(180), v.len()..v.len());
            }
        }
    }
}
