//! Frames read beside ingestion, for monitors: [`FrameReader`].
//!
//! A store snapshot ([`crate::store::IngestHandle::snapshot`]) is taken on the ingestion thread, in
//! order with the results queued before it — what the experiments need. At the paper's size that is
//! the wrong tool for a viewer: even grouped, a frame's records lie among its group's (one in four of a
//! 63 MB range for 1024×768 × 720; in plain walk order one every 14 KB of the whole 11 GB file), so a
//! full frame costs a large read, and the ingestion thread would stop taking results while it runs.
//! A [`FrameReader`] reads
//! the store's file on the caller's thread with `pread`, never through the ingestion thread's mapping:
//! results keep flowing, and nothing it reads counts towards the process's resident memory. It reads
//! either every pixel or a regular subset (one pixel in the middle of each `step`×`step` block), which
//! a reduced-size preview needs; reads of nearby records are merged into one, and the kernel is told
//! ahead which ranges come next so that disk reads overlap.
//!
//! A record the ingestion thread is writing at that moment may be read half old, half new (its sum
//! updated, its count not yet): such a pixel is off in one preview and right in the next. Results a
//! grouped store still holds in its write windows (at most one window per group, written back as its
//! front moves on and at every flush) are not seen until then. The store itself is never written here.

use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::PathBuf;

use crate::store::{DATA_OFFSET, FrameSnapshot, Layout, RECORD_SIZE, Record, Store, StoreError};

/// Reads frames of a store's file without its ingestion thread.
#[derive(Debug)]
pub struct FrameReader {
    file: File,
    path: PathBuf,
    width: u32,
    height: u32,
    frames: u32,
    layout: Layout,
    scattered: bool,
    /// Samples per result (the run's spp per pass), for the error estimate.
    per_result: u32,
}

/// Records closer than this (in bytes) are read in one piece: a gap this small costs less to read
/// than another request.
const MERGE_GAP: u64 = 64 << 10;
/// The longest single read (bytes): the reader's only buffer.
const MAX_READ: u64 = 8 << 20;
/// Ranges announced to the kernel (`POSIX_FADV_WILLNEED`) ahead of the one being read.
const ADVISE_AHEAD: usize = 64;

impl FrameReader {
    /// A reader of `store`'s file (opened again, read-only).
    pub fn new(store: &Store) -> Result<FrameReader, StoreError> {
        let path = store.path().to_path_buf();
        let file = File::open(&path).map_err(|source| StoreError::Io {
            path: path.clone(),
            source,
        })?;
        let k = store.keys();
        Ok(FrameReader {
            file,
            path,
            width: k.width,
            height: k.height,
            frames: k.frames,
            layout: store.record_layout().clone(),
            scattered: matches!(store.record_layout(), Layout::Walk(_)) && store.budget_bound(),
            per_result: k.spp_per_pass,
        })
    }

    /// Whether a full frame's records are spread over a file larger than memory should hold (a walk
    /// store beyond the resident budget): then a monitor should read previews through this reader.
    pub fn frames_are_scattered(&self) -> bool {
        self.scattered
    }

    /// Frame `frame` (0-based within the run) sampled every `step` pixels (`step` ≥ 1; 1 is every
    /// pixel): a snapshot of ⌈W/step⌉ × ⌈H/step⌉ pixels, pixel (i, j) being the store's pixel at the
    /// middle of block (i, j), clamped to the frame.
    pub fn read(&self, frame: u32, step: u32) -> Result<FrameSnapshot, StoreError> {
        assert!(frame < self.frames, "frame {frame} of {}", self.frames);
        let step = step.max(1);
        let (w, h) = (self.width.div_ceil(step), self.height.div_ceil(step));
        let n = w as usize * h as usize;
        let frame_base = frame as u64 * self.width as u64 * self.height as u64;
        // (record, output pixel), in record order: the file is then read front to back.
        let mut order: Vec<(u64, u32)> = Vec::with_capacity(n);
        for j in 0..h {
            let y = (j * step + step / 2).min(self.height - 1);
            for i in 0..w {
                let x = (i * step + step / 2).min(self.width - 1);
                let index = frame_base + y as u64 * self.width as u64 + x as u64;
                let record = match &self.layout {
                    Layout::FrameMajor => index,
                    Layout::Walk(walk) => walk.rank(index),
                };
                order.push((record, j * w + i));
            }
        }
        order.sort_unstable();
        // Byte ranges to read, each covering a run of wanted records.
        let mut ranges: Vec<(u64, u64, usize)> = Vec::new(); // (offset, length, first in `order`)
        for (k, &(record, _)) in order.iter().enumerate() {
            let at = DATA_OFFSET + record * RECORD_SIZE;
            match ranges.last_mut() {
                Some((off, len, _))
                    if at <= *off + *len + MERGE_GAP && at + RECORD_SIZE - *off <= MAX_READ =>
                {
                    *len = at + RECORD_SIZE - *off;
                }
                _ => ranges.push((at, RECORD_SIZE, k)),
            }
        }
        let mut snap = FrameSnapshot {
            width: w,
            height: h,
            mean: vec![[0.0; 3]; n],
            spp: vec![0; n],
            error: vec![crate::store::UNKNOWN_ERROR; n],
        };
        let mut buf = vec![0u8; ranges.iter().map(|r| r.1).max().unwrap_or(0) as usize];
        let mut advised = 0;
        for (r, &(off, len, first)) in ranges.iter().enumerate() {
            while advised < ranges.len() && advised <= r + ADVISE_AHEAD {
                let (o, l, _) = ranges[advised];
                advise(&self.file, o, l, libc::POSIX_FADV_WILLNEED);
                advised += 1;
            }
            let piece = &mut buf[..len as usize];
            self.file
                .read_exact_at(piece, off)
                .map_err(|source| StoreError::Io {
                    path: self.path.clone(),
                    source,
                })?;
            let last = ranges.get(r + 1).map_or(order.len(), |next| next.2);
            for &(record, out) in &order[first..last] {
                let o = (DATA_OFFSET + record * RECORD_SIZE - off) as usize;
                let rec: Record = bytemuck::pod_read_unaligned(&piece[o..o + RECORD_SIZE as usize]);
                if rec.count > 0 {
                    snap.mean[out as usize] = rec.sum.map(|c| c / rec.count as f32);
                }
                snap.spp[out as usize] = rec.count;
                snap.error[out as usize] = rec
                    .std_error(self.per_result)
                    .unwrap_or(crate::store::UNKNOWN_ERROR);
            }
            // A long read has pulled megabytes through the page cache that nobody asked to keep
            // (pages the ingestion thread has mapped or dirty are not dropped by this).
            if len >= 1 << 20 {
                advise(&self.file, off, len, libc::POSIX_FADV_DONTNEED);
            }
        }
        Ok(snap)
    }
}

fn advise(file: &File, off: u64, len: u64, advice: libc::c_int) {
    use std::os::fd::AsRawFd;
    // SAFETY: posix_fadvise only reads its integer arguments; the descriptor is open for `file`'s
    // lifetime. Advice is a hint: its result does not matter.
    unsafe { libc::posix_fadvise(file.as_raw_fd(), off as i64, len as i64, advice) };
}
