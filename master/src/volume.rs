//! The animation as a W×H×F volume of pixels, and its quasi-random passes.
//!
//! A pass visits every pixel exactly once in the order of a 3-D base-2 Sobol sequence (Joe–Kuo
//! direction numbers, Gray-code order as in scipy): Sobol point i, scaled to the power-of-two grid that
//! contains the volume, names a cell; cells outside W×H×F are skipped. On the padded grid the map is a
//! linear bijection over GF(2) — the top bits of each coordinate are rows of the generator matrices. For
//! some grid shapes those rows are linearly dependent (3-D Sobol is a (t, m, 3)-net with t > 0), so a
//! dependent row gets one extra input bit, the highest one that restores full rank: the map stays a
//! permutation for every W, H, F and equals plain Sobol wherever plain Sobol already is one.
//!
//! Pass k starts at a circular offset (the golden-ratio sequence), so job boundaries group different
//! pixels in every pass.

/// Column k (bit k of the index) of the generator matrix of dimensions 0..3, as 32-bit fractions
/// (Joe–Kuo, from `gridlight-sobol`, the renderer's table too).
pub fn sobol_matrices() -> [[u32; 32]; 3] {
    gridlight_sobol::matrices::<3>()
}

/// Unscrambled 3-D Sobol point `i` in scipy's (Gray-code) order, as fractions of 2^32.
pub fn sobol_point(i: u32) -> [u32; 3] {
    let m = sobol_matrices();
    let g = i ^ (i >> 1);
    let mut p = [0u32; 3];
    for k in 0..32 {
        if g >> k & 1 == 1 {
            for d in 0..3 {
                p[d] ^= m[d][k];
            }
        }
    }
    p
}

#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    #[error("volume {0}x{1}x{2} has an empty side")]
    Empty(u32, u32, u32),
    #[error("volume {0}x{1}x{2} is larger than 2^32 cells once padded to powers of two")]
    TooLarge(u32, u32, u32),
}

/// A pixel of the volume.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Voxel {
    pub x: u32,
    pub y: u32,
    pub frame: u32,
}

/// The W×H×F volume and its Sobol permutation.
#[derive(Clone, Debug)]
pub struct Volume {
    pub width: u32,
    pub height: u32,
    pub frames: u32,
    /// log2 of the padded side per axis.
    bits: [u32; 3],
    /// Total bits of a padded index.
    m: u32,
    /// Per index bit k (of the Gray code): the cell coordinates it toggles.
    columns: Vec<[u32; 3]>,
}

fn ceil_log2(n: u32) -> u32 {
    32 - (n - 1).leading_zeros()
}

/// Whether `row` is independent of the reduced `basis` (pivot = highest set bit); adds it if so.
fn insert(basis: &mut Vec<u64>, mut row: u64) -> bool {
    for &b in basis.iter() {
        let pivot = 63 - b.leading_zeros();
        if row >> pivot & 1 == 1 {
            row ^= b;
        }
    }
    if row == 0 {
        return false;
    }
    let pivot = 63 - row.leading_zeros();
    for b in basis.iter_mut() {
        if *b >> pivot & 1 == 1 {
            *b ^= row;
        }
    }
    basis.push(row);
    true
}

impl Volume {
    pub fn new(width: u32, height: u32, frames: u32) -> Result<Volume, VolumeError> {
        if width == 0 || height == 0 || frames == 0 {
            return Err(VolumeError::Empty(width, height, frames));
        }
        let bits = [ceil_log2(width), ceil_log2(height), ceil_log2(frames)];
        let m = bits.iter().sum::<u32>();
        if m > 32 {
            return Err(VolumeError::TooLarge(width, height, frames));
        }
        let sob = sobol_matrices();
        // Output rows (axis, bit from the top) in order of significance, each a mask over index bits.
        let mut rows: Vec<(usize, u32, u64)> = Vec::new();
        for j in 0..*bits.iter().max().unwrap() {
            for d in 0..3 {
                if j < bits[d] {
                    let mask = (0..m)
                        .filter(|&k| sob[d][k as usize] >> (31 - j) & 1 == 1)
                        .fold(0u64, |acc, k| acc | 1 << k);
                    rows.push((d, j, mask));
                }
            }
        }
        let mut basis = Vec::new();
        for row in rows.iter_mut() {
            if !insert(&mut basis, row.2) {
                let fix = (0..m)
                    .rev()
                    .map(|k| row.2 ^ (1u64 << k))
                    .find(|&c| insert(&mut basis, c));
                row.2 = fix.expect(
                    "a rank-deficient set of rows always has a unit vector outside its span",
                );
            }
        }
        let columns = (0..m)
            .map(|k| {
                let mut c = [0u32; 3];
                for &(d, j, mask) in &rows {
                    if mask >> k & 1 == 1 {
                        c[d] |= 1 << (bits[d] - 1 - j);
                    }
                }
                c
            })
            .collect();
        Ok(Volume {
            width,
            height,
            frames,
            bits,
            m,
            columns,
        })
    }

    /// Pixels in the volume.
    pub fn len(&self) -> u64 {
        self.width as u64 * self.height as u64 * self.frames as u64
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Cells of the padded power-of-two grid (the length of one pass's walk).
    pub fn padded_len(&self) -> u64 {
        1u64 << self.m
    }

    /// The padded cell at walk position `p` (`p < padded_len()`); it may lie outside the volume.
    pub fn cell(&self, p: u64) -> [u32; 3] {
        let g = p ^ (p >> 1);
        let mut c = [0u32; 3];
        for (k, col) in self.columns.iter().enumerate() {
            if g >> k & 1 == 1 {
                for d in 0..3 {
                    c[d] ^= col[d];
                }
            }
        }
        c
    }

    pub fn contains(&self, c: [u32; 3]) -> bool {
        c[0] < self.width && c[1] < self.height && c[2] < self.frames
    }

    /// Linear index of a pixel: frame-major, then row, then column.
    pub fn index(&self, v: Voxel) -> u64 {
        (v.frame as u64 * self.height as u64 + v.y as u64) * self.width as u64 + v.x as u64
    }

    pub fn voxel(&self, index: u64) -> Voxel {
        let wh = self.width as u64 * self.height as u64;
        let frame = (index / wh) as u32;
        let r = index % wh;
        Voxel {
            x: (r % self.width as u64) as u32,
            y: (r / self.width as u64) as u32,
            frame,
        }
    }

    /// Where pass `pass` starts its walk: a golden-ratio sequence of circular offsets.
    pub fn pass_offset(&self, pass: u64) -> u64 {
        if self.m == 0 {
            return 0;
        }
        pass.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> (64 - self.m)
    }

    /// A walker positioned at the start of pass `pass`.
    pub fn walker(&self, pass: u64) -> Walker {
        let start = self.pass_offset(pass);
        Walker {
            pos: start,
            steps: 0,
            cell: self.cell(start),
        }
    }

    /// The number of index bits per axis (log2 of the padded sides).
    pub fn padded_bits(&self) -> [u32; 3] {
        self.bits
    }

    /// Per Gray-code bit k: the cell coordinates it toggles.
    pub(crate) fn columns(&self) -> &[[u32; 3]] {
        &self.columns
    }
}

/// A position in one pass's walk. Stepping costs O(1): consecutive Gray codes differ in one bit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Walker {
    /// Current padded position.
    pub pos: u64,
    /// Padded positions already visited in this pass.
    pub steps: u64,
    cell: [u32; 3],
}

impl Walker {
    /// Rebuilds a walker from a saved (pos, steps).
    pub fn at(volume: &Volume, pos: u64, steps: u64) -> Walker {
        Walker {
            pos,
            steps,
            cell: volume.cell(pos),
        }
    }

    /// Whether the pass has visited every cell.
    pub fn done(&self, volume: &Volume) -> bool {
        self.steps >= volume.padded_len()
    }

    /// The next pixel of this pass, or `None` when the pass is complete.
    pub fn next(&mut self, volume: &Volume) -> Option<Voxel> {
        self.next_before(volume, volume.padded_len())
    }

    /// The next pixel before step `end` of this pass (`end ≤ padded_len()`), or `None` when the walk
    /// has reached it.
    pub fn next_before(&mut self, volume: &Volume, end: u64) -> Option<Voxel> {
        while self.steps < end {
            let c = self.cell;
            self.steps += 1;
            self.pos += 1;
            if self.pos == volume.padded_len() {
                self.pos = 0;
                self.cell = [0; 3];
            } else {
                let col = &volume.columns[self.pos.trailing_zeros() as usize];
                for d in 0..3 {
                    self.cell[d] ^= col[d];
                }
            }
            if volume.contains(c) {
                return Some(Voxel {
                    x: c[0],
                    y: c[1],
                    frame: c[2],
                });
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Where plain Sobol is already a bijection of the padded grid, the walk is exactly scipy's sequence.
    #[test]
    fn walk_is_plain_sobol_when_that_is_a_bijection() {
        let v = Volume::new(8, 8, 8).unwrap();
        for i in 0..512u32 {
            let p = sobol_point(i);
            let expect = [p[0] >> 29, p[1] >> 29, p[2] >> 29];
            assert_eq!(v.cell(i as u64), expect, "point {i}");
        }
    }

    fn check_bijection(w: u32, h: u32, f: u32) {
        let v = Volume::new(w, h, f).unwrap();
        for pass in [0u64, 1, 7] {
            let mut seen = vec![false; v.len() as usize];
            let mut walker = v.walker(pass);
            let mut n = 0;
            while let Some(p) = walker.next(&v) {
                let i = v.index(p) as usize;
                assert!(!seen[i], "{w}x{h}x{f} pass {pass}: {p:?} twice");
                seen[i] = true;
                n += 1;
            }
            assert_eq!(n, v.len(), "{w}x{h}x{f} pass {pass}");
        }
    }

    #[test]
    fn every_pass_is_a_permutation() {
        for (w, h, f) in [
            (1, 1, 1),
            (1, 1, 2),
            (2, 1, 1),
            (3, 5, 7),
            (17, 13, 11),
            (1, 2, 8),
            (1, 16, 2),
            (64, 48, 12),
            (31, 37, 41),
            (128, 1, 3),
            (4, 4, 256),
            (320, 240, 2),
        ] {
            check_bijection(w, h, f);
        }
        // Every grid shape up to 2^6 per axis, including those where plain Sobol is rank-deficient.
        for a in 0..=6 {
            for b in 0..=6 {
                for c in 0..=6 {
                    let v = Volume::new(1 << a, 1 << b, 1 << c).unwrap();
                    let mut seen = std::collections::HashSet::new();
                    for p in 0..v.padded_len() {
                        assert!(seen.insert(v.cell(p)), "{a},{b},{c}");
                    }
                }
            }
        }
    }

    /// The full-size volume of the paper's setting, checked sparsely: stepping agrees with direct
    /// evaluation, and sampled cells are distinct (the map is linear, so full rank = bijection).
    #[test]
    fn large_volume_sparse_check() {
        let v = Volume::new(1024, 768, 720).unwrap();
        assert_eq!(v.padded_len(), 1 << 30);
        let mut w = v.walker(3);
        let mut cells = std::collections::HashSet::new();
        for _ in 0..200_000 {
            let before = w.pos;
            let cell = v.cell(before);
            w.next(&v);
            cells.insert(cell);
            assert_eq!(
                w.cell,
                v.cell(w.pos),
                "incremental stepping agrees with direct evaluation"
            );
        }
        assert_eq!(cells.len(), 200_000);
        // Rank: each index bit toggles a distinct, independent combination of coordinate bits.
        let mut basis = Vec::new();
        for c in &v.columns {
            let packed = c[0] as u64 | (c[1] as u64) << 10 | (c[2] as u64) << 20;
            assert!(insert(&mut basis, packed));
        }
    }

    /// Runs of consecutive pixels are spread over image and time.
    #[test]
    fn consecutive_runs_are_stratified() {
        let v = Volume::new(64, 48, 24).unwrap();
        let mut w = v.walker(0);
        // A run of 1/64 of the volume touches every frame and every 8x8 block row/column.
        let n = (v.len() / 64) as usize;
        let run: Vec<Voxel> = (0..n).map(|_| w.next(&v).unwrap()).collect();
        let frames: std::collections::HashSet<u32> = run.iter().map(|p| p.frame).collect();
        assert_eq!(frames.len(), 24, "frames touched by one job of {n} pixels");
        let mut blocks = [0u32; 64];
        for p in &run {
            blocks[(p.y / 6 * 8 + p.x / 8) as usize] += 1;
        }
        let (lo, hi) = (blocks.iter().min().unwrap(), blocks.iter().max().unwrap());
        assert!(
            *lo > 0 && *hi <= 3 * lo,
            "spatial spread over 8x8 blocks: {lo}..{hi}"
        );
    }

    #[test]
    fn passes_start_elsewhere() {
        let v = Volume::new(320, 240, 48).unwrap();
        let starts: std::collections::HashSet<u64> = (0..16).map(|k| v.pass_offset(k)).collect();
        assert_eq!(starts.len(), 16);
    }

    /// Coverage of one job (a run of consecutive pixels) for the main job's volume, printed for
    /// docs/ARCHITECTURE.md: frames touched and the spread of pixels over 16×16 image blocks.
    #[test]
    fn job_coverage_report() {
        let v = Volume::new(320, 240, 48).unwrap();
        for n in [1_000usize, 4_096, 16_384, 65_536] {
            let mut w = v.walker(0);
            let mut frames = vec![0u32; 48];
            let mut blocks = vec![0u32; 20 * 15];
            for _ in 0..n {
                let p = w.next(&v).unwrap();
                frames[p.frame as usize] += 1;
                blocks[(p.y / 16 * 20 + p.x / 16) as usize] += 1;
            }
            let touched = frames.iter().filter(|&&c| c > 0).count();
            let mean = n as f64 / blocks.len() as f64;
            let var = blocks
                .iter()
                .map(|&b| (b as f64 - mean).powi(2))
                .sum::<f64>()
                / blocks.len() as f64;
            let cv = var.sqrt() / mean;
            eprintln!(
                "job of {n:>6} px: {touched}/48 frames, per-frame {}..{} px, 16x16-block CV {cv:.3}",
                frames.iter().min().unwrap(),
                frames.iter().max().unwrap()
            );
            if n >= 4_096 {
                assert_eq!(touched, 48, "a job of {n} pixels touches every frame");
            }
            // Far more even than independent random sampling, whose CV is 1/sqrt(mean).
            assert!(
                cv < 1.0 / mean.sqrt(),
                "block CV {cv} vs random {}",
                1.0 / mean.sqrt()
            );
        }
    }
}
