//! The out-of-core sample store: one memory-mapped file per run.
//!
//! ```text
//! 0       header slot A (16 KiB)   magic "GRIDLSTR", version, JSON length, JSON, …, FNV-1a checksum
//! 16 KiB  header slot B (16 KiB)   the same; the valid slot with the higher generation wins
//! 32 KiB  records                  per pixel, in the header's `layout` order: RGB sum (f32 × 3),
//!                                  sample count (u32), luminance sum of squares (f32) — 20 bytes
//! ```
//!
//! Layouts ([`Layout`]): `walk` (MQS, a volume whose decoded frames fit one group) keeps record r for
//! the r-th pixel of the volume's Sobol walk ([`crate::walk::WalkOrder`]), so an MQS job — a run of
//! consecutive walk positions — lands on one or two contiguous byte ranges and ingestion is sequential
//! however large the store. `walk-grouped-N` (MQS, a larger volume) cuts the frames into groups of N,
//! stored one after another, each in walk order: a job lands on one contiguous range per group (a few
//! hundred bytes each at the paper's size) and frames come back out one group at a time, by one
//! front-to-back read of the group's records ([`Store::frames`]). `frame-major` (ETPF, whose jobs stay
//! inside one frame, and stores of earlier versions) keeps frame, row, column order.
//!
//! A header update goes to the slot the current one is not in, so a write torn by a crash leaves the
//! previous header intact. Data is flushed before the header that describes it. The header's scheduler
//! state names the first pass that no job has been issued from and is persisted *before* such a job goes
//! out, so a run resumed without its work ledger ([`crate::ledger`], which lets it continue exactly
//! where it stood) starts at a fresh pass and never reuses a sample index. Counters are recounted
//! from the records when a run was not closed cleanly, so they always equal what the records hold.
//!
//! Ingestion ([`Ingestor`]): network threads hand results to a bounded channel; one named consumer
//! thread applies them (the paper's producer–consumer split), so a burst blocks producers instead of
//! growing memory. Resident memory stays bounded: mapped pages are released after every flush.

mod estimate;
mod format;
mod frames;
mod ingest;

pub use format::*;
pub use frames::Frames;
use frames::*;
pub use ingest::{IngestHandle, Ingestor, IngestorGone};

/// Results the ingestion thread commits at once (their `Done`s share one ledger sync before their
/// records are written): what one SIGKILL of the master can cost at most (docs/reliability.md).
pub use ingest::GROUP as INGEST_GROUP;
/// The bytes of results queued for the ingestion thread at most (a submit waits while it is full).
pub use ingest::QUEUED_BYTES as INGEST_QUEUED_BYTES;

use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use gridlight_proto::settings::{CameraKey, Materials, Sampler, SceneSettings};
use memmap2::MmapMut;
use serde::{Deserialize, Serialize};

use crate::estimates::luminance;
use crate::fault::FaultModel;
use crate::keys::{Method, SchedulerState};

/// Frame-major results land all over the file: without this hint every fault maps (and keeps
/// resident) its neighbouring pages too, and readahead reads pages nobody asked for. A walk-order store
/// is written front to back, where readahead is what we want.
fn advise(map: &MmapMut, layout: &Layout) {
    let _ = map.advise(match layout {
        Layout::FrameMajor => memmap2::Advice::Random,
        Layout::Walk(w) if w.is_grouped() => memmap2::Advice::Random,
        Layout::Walk(_) => memmap2::Advice::Normal,
    });
}

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a gridlight store (bad magic)")]
    Foreign { path: PathBuf },
    #[error("{path}: store version {found} is not supported (this build reads version {VERSION})")]
    Version { path: PathBuf, found: u32 },
    #[error("{path}: both header copies are damaged (torn write or corruption)")]
    Torn { path: PathBuf },
    #[error("the work ledger: {0}")]
    Ledger(String),
    #[error("{path}: {problem}")]
    Invalid { path: PathBuf, problem: String },
    #[error("{path}: already exists; resume the run or choose another output folder")]
    Exists { path: PathBuf },
    #[error("result for pixel {index} is outside the {len}-pixel volume")]
    OutOfRange { index: u64, len: u64 },
    #[error(
        "{path}: the store needs {} MB on disk and cannot have them ({source}): free space or choose another output folder",
        needed.div_ceil(1 << 20)
    )]
    NoSpace {
        path: PathBuf,
        needed: u64,
        #[source]
        source: std::io::Error,
    },
}

/// Reserves the file's blocks now. A sparse memory-mapped file whose disk fills up later kills the
/// process with SIGBUS on the first write to an unallocated page — results lost, no error to show.
/// Allocated up front, a full disk is an error at the start (or at resume), and the run's pages are
/// always there to write.
fn allocate(file: &File, path: &Path, len: u64) -> Result<(), StoreError> {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        // SAFETY: posix_fallocate only changes the file's allocation; the fd is open for writing.
        let rc = unsafe { libc::posix_fallocate(file.as_raw_fd(), 0, len as libc::off_t) };
        match rc {
            0 => Ok(()),
            // Filesystems that cannot preallocate stay sparse, as on other systems.
            libc::EOPNOTSUPP | libc::EINVAL => Ok(()),
            e => Err(StoreError::NoSpace {
                path: path.into(),
                needed: len,
                source: std::io::Error::from_raw_os_error(e),
            }),
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = (file, path, len);
        Ok(())
    }
}

#[inline(always)]
fn prefetch<T>(r: &T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch is a hint: it never faults and reads nothing into the program.
    unsafe {
        std::arch::x86_64::_mm_prefetch(r as *const T as *const i8, std::arch::x86_64::_MM_HINT_T0);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = r;
}

/// Mean radiance and sample count of every pixel of one frame (row-major).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameSnapshot {
    pub width: u32,
    pub height: u32,
    pub mean: Vec<[f32; 3]>,
    pub spp: Vec<u32>,
    /// Per pixel, the estimated standard error of its mean luminance ([`Record::std_error`];
    /// [`UNKNOWN_ERROR`] with fewer than two results), or empty where the reader does not keep it (the
    /// outputs' decoding).
    pub error: Vec<f32>,
}

/// A snapshot's error of a pixel without an estimate (negative, so snapshots still compare equal).
pub const UNKNOWN_ERROR: f32 = -1.0;

/// Results to add: per pixel (volume index), the sum of its new samples and their number.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ResultBatch {
    pub pixels: Vec<u64>,
    pub sums: Vec<[f32; 3]>,
    pub counts: Vec<u32>,
}

impl ResultBatch {
    pub fn samples(&self) -> u64 {
        self.counts.iter().map(|&c| c as u64).sum()
    }
}

/// Sample counts of a packed batch.
#[derive(Clone, Debug, PartialEq)]
pub enum Counts {
    /// Every pixel got this many samples (the common case: nothing sent on the wire).
    Each(u32),
    PerPixel(Vec<u32>),
}

/// Results as they come off the wire: RGB sums still packed as little-endian `f32 × 3`, so accepting a
/// result costs no copy or allocation before the store.
#[derive(Clone, Debug, PartialEq)]
pub struct PackedBatch {
    pub pixels: Vec<u64>,
    pub sums: bytes::Bytes,
    pub counts: Counts,
    /// The scheduler's word that pixel k has record (first_record + k) mod len (see
    /// [`crate::job::Job::first_record`]); the store checks both ends and maps the batch itself
    /// when they do not match.
    pub first_record: Option<u64>,
    /// The job it answers: written to the work ledger as done, and synced, before it is applied.
    pub job: Option<u64>,
}

impl Counts {
    /// Samples over `n` pixels.
    pub fn total(&self, n: usize) -> u64 {
        match self {
            Counts::Each(c) => n as u64 * *c as u64,
            Counts::PerPixel(v) => v.iter().map(|&c| c as u64).sum(),
        }
    }

    /// The count of pixel `k`.
    #[inline]
    pub fn at(&self, k: usize) -> u32 {
        match self {
            Counts::Each(c) => *c,
            Counts::PerPixel(v) => v[k],
        }
    }
}

impl PackedBatch {
    pub fn samples(&self) -> u64 {
        self.counts.total(self.pixels.len())
    }
}

/// An open store.
#[derive(Debug)]
pub struct Store {
    path: PathBuf,
    file: File,
    map: MmapMut,
    header: Header,
    /// Which slot holds the current header.
    slot: usize,
    pixels: u64,
    layout: Layout,
    /// Records written since pages were last given back, and those of the time before (walk order):
    /// see [`Store::recycle_pages`].
    written: Option<(u64, u64)>,
    written_before: Option<(u64, u64)>,
    /// A grouped walk-order store's write windows (see [`Windows`]).
    windows: Option<Windows>,
}

impl Drop for Store {
    /// Results still in write windows reach the file (an unwinding master keeps them; a killed one
    /// loses at most one window per group since its last write-back, and the counters are recounted
    /// from the records on reopening).
    fn drop(&mut self) {
        if let Err(e) = self.sync_windows() {
            eprintln!("store: {e}");
        }
    }
}

/// Records a window holds: 160 KB, a whole number of pages (windows start on multiples of
/// [`WINDOW_ALIGN`] records, 20 KB = 5 pages, so no two windows share a page).
const WINDOW: usize = 8192;
const WINDOW_ALIGN: u64 = 1024;
/// How far behind its group's window a job's run may start and still be a straggler of the same
/// front (records): more than a few hundred workers' runs in flight, less than a pass's jump.
const STRAGGLER_SPAN: u64 = 1 << 17;

/// The write windows of a grouped walk-order store: one per group of frames, over the records its
/// job fronts are writing, read and written back with `pread`/`pwrite`.
///
/// Each MQS job writes one short run of records in every group (a few hundred bytes at the paper's
/// size), so ~180 write fronts advance through the file at once. Through the mapping every page a
/// front enters costs two faults and the kernel's per-page work: measured, 8–10 M results/s against
/// 50 M for the one front of records in walk order (whose readahead brings large folios). A window is
/// read once and written back once, whatever number of jobs pass through it.
#[derive(Debug)]
struct Windows {
    /// First record of each group's window (`u64::MAX`: none).
    first: Vec<u64>,
    /// Records in each group's window (the store's last window may be short).
    len: Vec<u32>,
    dirty: Vec<bool>,
    /// Whether any window is dirty (reads of the records must see them: [`Store::sync_windows`]).
    any_dirty: bool,
    /// The bytes each group wrote back since the last recycle, and in the interval before (the same
    /// cycle as [`Store::recycle_pages`]).
    written: Vec<Option<(u64, u64)>>,
    written_before: Vec<Option<(u64, u64)>>,
    /// Per group: no record from here on was ever written (a fresh store's group start, moved on by
    /// each write; `u64::MAX` for a store that was opened, whose records are all read). A window there
    /// starts as zeros instead of being read: on a fresh store's first pass, reading the file's
    /// unwritten blocks only has the kernel zero pages.
    untouched: Vec<u64>,
    /// Each group's records: a window never reaches past them (two windows must never hold the same
    /// record: the older copy would be written back over the newer).
    bounds: Vec<(u64, u64)>,
    /// groups × [`WINDOW`] records.
    buf: Vec<Record>,
    /// Records read and written in place ([`Windows::in_place`]), reused.
    side: Vec<Record>,
    /// The store's file opened again for the windows' reads and writes, marked random-access so that a
    /// window's read does not trigger readahead (~180 interleaved fronts defeat it: measured, it zeroed
    /// more than the windows read).
    file: File,
}

impl Windows {
    /// Windows of `path`'s groups, group g holding records `bounds[g].0 .. bounds[g].1`; `fresh` for a
    /// store just created (all zeros).
    fn new(path: &Path, bounds: Vec<(u64, u64)>, fresh: bool) -> Result<Windows, StoreError> {
        let groups = bounds.len();
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .map_err(|e| Self::io(path, e))?;
        #[cfg(target_os = "linux")]
        {
            use std::os::fd::AsRawFd;
            // SAFETY: advice on our own open file.
            unsafe { libc::posix_fadvise(file.as_raw_fd(), 0, 0, libc::POSIX_FADV_RANDOM) };
        }
        Ok(Windows {
            first: vec![u64::MAX; groups],
            len: vec![0; groups],
            dirty: vec![false; groups],
            any_dirty: false,
            written: vec![None; groups],
            written_before: vec![None; groups],
            untouched: if fresh {
                bounds.iter().map(|b| b.0).collect()
            } else {
                vec![u64::MAX; groups]
            },
            bounds,
            buf: vec![Record::default(); groups * WINDOW],
            side: Vec::new(),
            file,
        })
    }

    fn io(path: &Path, e: std::io::Error) -> StoreError {
        StoreError::Io {
            path: path.into(),
            source: e,
        }
    }

    /// Writes group `g`'s window back if dirty.
    fn write_back(&mut self, path: &Path, g: usize) -> Result<(), StoreError> {
        use std::os::unix::fs::FileExt;
        if !self.dirty[g] {
            return Ok(());
        }
        let (first, len) = (self.first[g], self.len[g] as u64);
        let recs = &self.buf[g * WINDOW..g * WINDOW + len as usize];
        let off = DATA_OFFSET + first * RECORD_SIZE;
        self.file
            .write_all_at(bytemuck::cast_slice(recs), off)
            .map_err(|e| Self::io(path, e))?;
        self.dirty[g] = false;
        self.touch(g, first + len);
        let end = off + len * RECORD_SIZE;
        self.written[g] = Some(match self.written[g] {
            Some((a, b)) => (a.min(off), b.max(end)),
            None => (off, end),
        });
        Ok(())
    }

    /// Records of group `g` before `end` may have been written.
    #[inline]
    fn touch(&mut self, g: usize, end: u64) {
        if self.untouched[g] != u64::MAX {
            self.untouched[g] = self.untouched[g].max(end);
        }
    }

    /// Makes group `g`'s window cover records `a .. b` (`b − a` ≤ what a window holds from `a`'s
    /// aligned start), writing the old one back. What the old window shares with the new one is
    /// copied over, what no write ever reached is zeros, only the rest is read.
    fn cover(&mut self, path: &Path, g: usize, a: u64, b: u64) -> Result<(), StoreError> {
        use std::os::unix::fs::FileExt;
        let (of, ol) = (self.first[g], self.len[g] as u64);
        if of != u64::MAX && a >= of && b <= of + ol {
            return Ok(());
        }
        // A window only moves on: a job that finished after later ones (a straggler: with 64 workers
        // half the jobs are) is added to behind it, in place (`in_place`). Moving back for it and on again
        // would read and write two windows per straggler and group (measured: as many moves back as
        // on, 13 GB read in 40 s). A far jump back is a new pass's front: the window follows it.
        if of != u64::MAX && a < of && of - a <= STRAGGLER_SPAN {
            return Ok(());
        }
        self.write_back(path, g)?;
        let (lo, hi) = self.bounds[g];
        debug_assert!(lo <= a && b <= hi, "a front inside its group");
        let first = (a / WINDOW_ALIGN * WINDOW_ALIGN).max(lo);
        let len = (hi - first).min(WINDOW as u64);
        debug_assert!(b <= first + len);
        let slot = g * WINDOW;
        // Records first .. kept are the old window's tail (a front moving on).
        let kept = if of != u64::MAX && of <= first && first < of + ol {
            let n = (of + ol).min(first + len) - first;
            let from = slot + (first - of) as usize;
            self.buf.copy_within(from..from + n as usize, slot);
            first + n
        } else {
            first
        };
        let read_end = (first + len).min(self.untouched[g]).max(kept);
        let buf = &mut self.buf[slot..slot + len as usize];
        if read_end > kept {
            let part = &mut buf[(kept - first) as usize..(read_end - first) as usize];
            self.file
                .read_exact_at(
                    bytemuck::cast_slice_mut(part),
                    DATA_OFFSET + kept * RECORD_SIZE,
                )
                .map_err(|e| Self::io(path, e))?;
        }
        buf[(read_end - first) as usize..].fill(Record::default());
        self.first[g] = first;
        self.len[g] = len as u32;
        // The front will want the next window soon: have the kernel read it now, so that its read is
        // a copy from the page cache rather than a wait on the disk (no readahead does it here).
        let (next, next_end) = (
            first + len,
            (first + len + WINDOW as u64).min(hi).min(self.untouched[g]),
        );
        #[cfg(target_os = "linux")]
        if next_end > next {
            use std::os::fd::AsRawFd;
            // SAFETY: advice on our own open file's range; it waits for nothing.
            unsafe {
                libc::posix_fadvise(
                    self.file.as_raw_fd(),
                    (DATA_OFFSET + next * RECORD_SIZE) as libc::off_t,
                    ((next_end - next) * RECORD_SIZE) as libc::off_t,
                    libc::POSIX_FADV_WILLNEED,
                )
            };
        }
        Ok(())
    }

    /// After a budget's worth of writes (as [`Store::recycle_pages`]): starts writing back what the
    /// windows wrote since the last call, and drops from the page cache what they wrote before that
    /// (on disk by now).
    fn recycle(&mut self) {
        #[cfg(target_os = "linux")]
        {
            use std::os::fd::AsRawFd;
            let fd = self.file.as_raw_fd();
            for g in 0..self.first.len() {
                // Stragglers still write up to STRAGGLER_SPAN behind the window, in place: their
                // pages stay cached (dropped, each would be a wait on the disk).
                let floor = match self.first[g] {
                    u64::MAX => u64::MAX,
                    f => DATA_OFFSET + f.saturating_sub(STRAGGLER_SPAN) * RECORD_SIZE,
                };
                let mut keep = None;
                // SAFETY: advice and write-back start on our own open file's ranges; neither waits,
                // and dirty pages are never dropped.
                unsafe {
                    if let Some((a, b)) = self.written_before[g].take()
                        && b - a <= RESIDENT_BUDGET
                    {
                        let end = b.min(floor);
                        if end > a {
                            libc::posix_fadvise(
                                fd,
                                a as libc::off_t,
                                (end - a) as libc::off_t,
                                libc::POSIX_FADV_DONTNEED,
                            );
                        }
                        if b > end {
                            keep = Some((end.max(a), b));
                        }
                    }
                    if let Some((a, b)) = self.written[g].take() {
                        libc::sync_file_range(
                            fd,
                            a as libc::off_t,
                            (b - a) as libc::off_t,
                            libc::SYNC_FILE_RANGE_WRITE,
                        );
                        keep = Some(match keep {
                            Some((c, d)) => (a.min(c), b.max(d)),
                            None => (a, b),
                        });
                    }
                }
                self.written_before[g] = keep;
            }
        }
    }

    /// Records `first .. first + ks.len()`, outside any window: read, `add(record, ks[j])` to each,
    /// written back.
    fn in_place(
        &mut self,
        path: &Path,
        first: u64,
        ks: &[u32],
        mut add: impl FnMut(&mut Record, usize),
    ) -> Result<(), StoreError> {
        use std::os::unix::fs::FileExt;
        let off = DATA_OFFSET + first * RECORD_SIZE;
        self.side.clear();
        self.side.resize(ks.len(), Record::default());
        self.file
            .read_exact_at(bytemuck::cast_slice_mut(&mut self.side), off)
            .map_err(|e| Self::io(path, e))?;
        for (r, &k) in self.side.iter_mut().zip(ks) {
            add(r, k as usize);
        }
        self.file
            .write_all_at(bytemuck::cast_slice(&self.side), off)
            .map_err(|e| Self::io(path, e))
    }

    /// Writes every dirty window back (they stay loaded).
    fn sync(&mut self, path: &Path) -> Result<(), StoreError> {
        if self.any_dirty {
            for g in 0..self.first.len() {
                self.write_back(path, g)?;
            }
            self.any_dirty = false;
        }
        Ok(())
    }
}

impl Store {
    fn io(path: &Path) -> impl Fn(std::io::Error) -> StoreError + '_ {
        move |source| StoreError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// Creates a new store (refusing to overwrite one) sized for the volume, its blocks allocated; a
    /// disk without room is an error and leaves no file behind.
    pub fn create(path: &Path, keys: RunKeys, state: RunState) -> Result<Store, StoreError> {
        Self::create_with(path, keys, state, true)
    }

    /// As [`Store::create`] but sparse: for benchmarks of volumes larger than the disk.
    pub fn create_sparse(path: &Path, keys: RunKeys, state: RunState) -> Result<Store, StoreError> {
        Self::create_with(path, keys, state, false)
    }

    fn create_with(
        path: &Path,
        keys: RunKeys,
        state: RunState,
        allocated: bool,
    ) -> Result<Store, StoreError> {
        let pixels = keys.width as u64 * keys.height as u64 * keys.frames as u64;
        if pixels == 0 {
            return Err(StoreError::Invalid {
                path: path.into(),
                problem: "empty volume".into(),
            });
        }
        let layout = Layout::of(&keys, path)?;
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .open(path)
            .map_err(|e| {
                if e.kind() == std::io::ErrorKind::AlreadyExists {
                    StoreError::Exists { path: path.into() }
                } else {
                    StoreError::Io {
                        path: path.into(),
                        source: e,
                    }
                }
            })?;
        let len = DATA_OFFSET + pixels * RECORD_SIZE;
        let sized = file.set_len(len).map_err(Self::io(path)).and_then(|()| {
            if allocated {
                allocate(&file, path, len)
            } else {
                Ok(())
            }
        });
        if let Err(e) = sized {
            // Ours since create_new: nothing else can be lost by removing it.
            let _ = std::fs::remove_file(path);
            return Err(match e {
                StoreError::Io { path, source }
                    if source.raw_os_error() == Some(libc::EFBIG)
                        || source.kind() == std::io::ErrorKind::StorageFull =>
                {
                    StoreError::NoSpace {
                        path,
                        needed: len,
                        source,
                    }
                }
                e => e,
            });
        }
        // SAFETY: the file is ours (created just now with create_new) and is only resized by us; the
        // mapping lives as long as the Store that owns the file.
        let map = unsafe { MmapMut::map_mut(&file) }.map_err(Self::io(path))?;
        advise(&map, &layout);
        let mut store = Store {
            path: path.into(),
            file,
            map,
            header: Header {
                generation: 0,
                keys,
                state,
            },
            slot: 1,
            pixels,
            layout,
            written: None,
            written_before: None,
            windows: None,
        };
        store.windows = store.new_windows(true)?;
        store.write_header()?;
        Ok(store)
    }

    /// Opens an existing store; a foreign, torn or truncated file is refused with the reason.
    pub fn open(path: &Path) -> Result<Store, StoreError> {
        let file = OpenOptions::new()
            .read(true)
            .write(true)
            .open(path)
            .map_err(Self::io(path))?;
        let len = file.metadata().map_err(Self::io(path))?.len();
        if len < DATA_OFFSET {
            return Err(StoreError::Invalid {
                path: path.into(),
                problem: format!("{len} bytes is too short for a store"),
            });
        }
        // SAFETY: as in `create`; a file changed underneath by another process is outside the contract
        // (the master holds the run's folder).
        let map = unsafe { MmapMut::map_mut(&file) }.map_err(Self::io(path))?;
        let reads = [decode_slot(&map[..SLOT]), decode_slot(&map[SLOT..2 * SLOT])];
        let mut best: Option<(usize, Header)> = None;
        for (i, r) in reads.iter().enumerate() {
            if let SlotRead::Ok(h) = r
                && best
                    .as_ref()
                    .is_none_or(|(_, b)| h.generation > b.generation)
            {
                best = Some((i, h.clone()));
            }
        }
        let Some((slot, header)) = best else {
            return Err(match (&reads[0], &reads[1]) {
                (SlotRead::Foreign, SlotRead::Foreign) => StoreError::Foreign { path: path.into() },
                (SlotRead::Version(v), _) | (_, SlotRead::Version(v)) => StoreError::Version {
                    path: path.into(),
                    found: *v,
                },
                _ => StoreError::Torn { path: path.into() },
            });
        };
        let k = &header.keys;
        let pixels = k.width as u64 * k.height as u64 * k.frames as u64;
        if len != DATA_OFFSET + pixels * RECORD_SIZE {
            return Err(StoreError::Invalid {
                path: path.into(),
                problem: format!(
                    "file is {len} bytes but a {}x{}x{} store needs {} (truncated or extended)",
                    k.width,
                    k.height,
                    k.frames,
                    DATA_OFFSET + pixels * RECORD_SIZE
                ),
            });
        }
        let layout = Layout::of(k, path)?;
        advise(&map, &layout);
        // A store from before allocation, or copied sparse: claim its blocks before the run goes on.
        allocate(&file, path, len)?;
        let mut store = Store {
            path: path.into(),
            file,
            map,
            header,
            slot,
            pixels,
            layout,
            written: None,
            written_before: None,
            windows: None,
        };
        store.windows = store.new_windows(false)?;
        if !store.header.state.clean {
            // Records may be ahead of the last header: count what they hold.
            let mut total = 0u64;
            store.scan(|_, r| total += r.count as u64)?;
            store.header.state.accounting.samples_accepted = total;
        }
        Ok(store)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The order the records are kept in.
    pub fn record_layout(&self) -> &Layout {
        &self.layout
    }

    pub fn keys(&self) -> &RunKeys {
        &self.header.keys
    }

    pub fn state(&self) -> &RunState {
        &self.header.state
    }

    pub fn state_mut(&mut self) -> &mut RunState {
        &mut self.header.state
    }

    pub fn generation(&self) -> u64 {
        self.header.generation
    }

    pub fn pixels(&self) -> u64 {
        self.pixels
    }

    /// Reads of the records must come after the windows' write-back: a read before it would miss
    /// results silently, so it is a bug that stops here instead.
    fn assert_synced(&self) {
        assert!(
            self.windows.as_ref().is_none_or(|w| !w.any_dirty),
            "records of {} read with results still in its write windows (sync_windows first)",
            self.path.display()
        );
    }

    fn new_windows(&self, fresh: bool) -> Result<Option<Windows>, StoreError> {
        match &self.layout {
            Layout::Walk(w) if w.is_grouped() => {
                let bounds = (0..w.groups())
                    .map(|g| {
                        let r = w.group_records(g);
                        (r.start, r.end)
                    })
                    .collect();
                Windows::new(&self.path, bounds, fresh).map(Some)
            }
            _ => Ok(None),
        }
    }

    /// Writes a grouped store's write windows back into the file, so that reads of the records see
    /// every result applied (flushes do this; so must any read of the records between flushes).
    pub fn sync_windows(&mut self) -> Result<(), StoreError> {
        match &mut self.windows {
            Some(w) => w.sync(&self.path),
            None => Ok(()),
        }
    }

    /// The records in the store's layout order (see [`Store::record_of`]). A grouped store's windows
    /// must have been written back ([`Store::sync_windows`], or any flush).
    pub fn records(&self) -> &[Record] {
        self.assert_synced();
        bytemuck::cast_slice(&self.map[DATA_OFFSET as usize..])
    }

    /// The record index of the pixel with frame-major volume index `index`.
    pub fn record_of(&self, index: u64) -> u64 {
        match &self.layout {
            Layout::FrameMajor => index,
            Layout::Walk(w) => w.rank(index),
        }
    }

    /// The walk index of a walk-order store (for the scheduler to name its jobs' records).
    pub fn walk_order(&self) -> Option<std::sync::Arc<crate::walk::WalkOrder>> {
        match &self.layout {
            Layout::Walk(w) => Some(w.clone()),
            Layout::FrameMajor => None,
        }
    }

    /// The layout's name, as in the header.
    pub fn layout(&self) -> &str {
        &self.header.keys.layout
    }

    /// Reads every record once, front to back, with large reads beside the mapping, so a scan of a
    /// store larger than memory keeps the process small: `each(record index, record)`.
    fn scan(&self, mut each: impl FnMut(u64, &Record)) -> Result<(), StoreError> {
        let mut reader = RecordReader::new(self);
        for i in 0..self.pixels {
            each(i, reader.get(i)?);
        }
        Ok(())
    }

    /// Whether the records are larger than the resident budget (so pages must be given back).
    pub(crate) fn budget_bound(&self) -> bool {
        self.pixels * RECORD_SIZE > RESIDENT_BUDGET
    }

    /// Drops this process's mappings of records `first .. first + n` (see [`Store::release_pages`]).
    fn release_records(&self, first: usize, n: usize) {
        let page = 4096usize;
        let start = (DATA_OFFSET as usize + first * RECORD_SIZE as usize) / page * page;
        let end = (DATA_OFFSET as usize + (first + n) * RECORD_SIZE as usize).min(self.map.len());
        // Only whole pages before `end`: the page holding `end` may still be in use.
        let end = end / page * page;
        if end > start {
            // SAFETY: as in `release_pages`: a shared file mapping only loses its mapping of these
            // pages; their data stays in the page cache and on disk.
            let _ = unsafe {
                self.map.unchecked_advise_range(
                    memmap2::UncheckedAdvice::DontNeed,
                    start,
                    end - start,
                )
            };
        }
    }

    /// Samples per frame, read sequentially whatever the layout.
    pub fn frame_samples(&self) -> Result<Vec<u64>, StoreError> {
        self.assert_synced();
        let k = &self.header.keys;
        let mut out = vec![0u64; k.frames as usize];
        match &self.layout {
            Layout::Walk(w) if w.is_grouped() => {
                let mut reader = RecordReader::new(self);
                for g in 0..k.frames.div_ceil(w.frames_per_group()) {
                    reader.group(w, g, |_, v, r| out[v.frame as usize] += r.count as u64)?;
                }
            }
            Layout::FrameMajor => {
                let n = k.width as u64 * k.height as u64;
                self.scan(|i, r| out[(i / n) as usize] += r.count as u64)?;
            }
            Layout::Walk(w) => {
                let recs = self.records();
                let mut behind = ReleaseBehind::new(self);
                w.for_each(|rank, v| {
                    behind.at(rank);
                    out[v.frame as usize] += recs[rank as usize].count as u64;
                });
            }
        }
        Ok(out)
    }

    /// Adds a batch of results. Every index is checked first, so a bad batch changes nothing.
    pub fn apply(&mut self, b: &ResultBatch) -> Result<(), StoreError> {
        assert_eq!(b.pixels.len(), b.sums.len());
        assert_eq!(b.pixels.len(), b.counts.len());
        self.add(&b.pixels, None, |k| b.sums[k], |k| b.counts[k])?;
        self.header.state.accounting.samples_accepted += b.samples();
        Ok(())
    }

    /// Adds a packed batch (see [`PackedBatch`]); lengths and indices are checked first.
    pub fn apply_packed(&mut self, b: &PackedBatch) -> Result<(), StoreError> {
        let n = b.pixels.len();
        let bad = |problem: String| StoreError::Invalid {
            path: self.path.clone(),
            problem,
        };
        if b.sums.len() != n * 12 {
            return Err(bad(format!(
                "{} bytes of sums for {n} pixels",
                b.sums.len()
            )));
        }
        if let Counts::PerPixel(v) = &b.counts
            && v.len() != n
        {
            return Err(bad(format!("{} counts for {n} pixels", v.len())));
        }
        let sums: &[u8] = &b.sums;
        let sum = |k: usize| gridlight_proto::payload::sum_at(sums, k);
        let first = b.first_record.filter(|&r| self.is_run(&b.pixels, r));
        match &b.counts {
            Counts::Each(c) => self.add(&b.pixels, first, sum, |_| *c)?,
            Counts::PerPixel(v) => self.add(&b.pixels, first, sum, |k| v[k])?,
        }
        self.header.state.accounting.samples_accepted += b.samples();
        Ok(())
    }

    /// Whether a walk-order store agrees that `pixels` start at record `first` and run on from it: both
    /// ends are checked (a wrong claim falls back to mapping every pixel).
    fn is_run(&self, pixels: &[u64], first: u64) -> bool {
        let Layout::Walk(w) = &self.layout else {
            return false;
        };
        if w.is_grouped() {
            return false;
        }
        let (Some(&a), Some(&z)) = (pixels.first(), pixels.last()) else {
            return false;
        };
        a < self.pixels
            && z < self.pixels
            && w.rank(a) == first
            && w.rank(z) == (first + pixels.len() as u64 - 1) % self.pixels
    }

    fn add(
        &mut self,
        pixels: &[u64],
        first_record: Option<u64>,
        sum: impl Fn(usize) -> [f32; 3],
        count: impl Fn(usize) -> u32,
    ) -> Result<(), StoreError> {
        if let Some(&index) = pixels.iter().find(|&&i| i >= self.pixels) {
            return Err(StoreError::OutOfRange {
                index,
                len: self.pixels,
            });
        }
        fn accumulate(r: &mut Record, s: [f32; 3], c: u32) {
            r.sum[0] += s[0];
            r.sum[1] += s[1];
            r.sum[2] += s[2];
            r.count += c;
            if c > 0 {
                let lum = luminance(s) / c as f32;
                r.lum_sq += c as f32 * lum * lum;
            }
        }
        let walk = self.walk_order();
        let mut written = self.written;
        let recs: &mut [Record] = bytemuck::cast_slice_mut(&mut self.map[DATA_OFFSET as usize..]);
        match (walk, first_record) {
            (None, _) => {
                // Results are scattered over the volume: one cache miss per pixel. Prefetching a few
                // pixels ahead keeps several misses in flight instead of one.
                const AHEAD: usize = 24;
                for k in 0..pixels.len() {
                    if let Some(&ahead) = pixels.get(k + AHEAD) {
                        // A 20-byte record straddles two cache lines a third of the time: fetch both ends.
                        let r = &recs[ahead as usize];
                        prefetch(r);
                        prefetch(&r.lum_sq);
                    }
                    accumulate(&mut recs[pixels[k] as usize], sum(k), count(k));
                }
            }
            // The scheduler named the records: one or two runs, front to back.
            (Some(_), Some(first)) => {
                let first = first as usize;
                let n = pixels.len();
                let head = n.min(recs.len() - first);
                let (lo, hi) = if head < n {
                    (0, recs.len() as u64)
                } else {
                    (first as u64, (first + n) as u64)
                };
                written = Some(match written {
                    Some((a, b)) => (a.min(lo), b.max(hi)),
                    None => (lo, hi),
                });
                for (j, r) in recs[first..first + head].iter_mut().enumerate() {
                    accumulate(r, sum(j), count(j));
                }
                for (j, r) in recs[..n - head].iter_mut().enumerate() {
                    accumulate(r, sum(head + j), count(head + j));
                }
            }
            // Grouped records: a job is one run per group, written into that group's window (see
            // [`Windows`]), one group after another. A record no window holds (a straggler's, a run
            // longer than a window, a batch that is not a job) is added to in place, in the file.
            (Some(w), None) if w.is_grouped() => {
                let win = self.windows.as_mut().expect("a grouped store has windows");
                let path = &self.path;
                let mut failed = None;
                w.ranks_in_groups(
                    pixels,
                    |_, _, _| unreachable!("grouped records come by group"),
                    |g, r0, ks| {
                        if failed.is_some() {
                            return;
                        }
                        let (g, n) = (g as usize, ks.len() as u64);
                        if n <= WINDOW as u64 - WINDOW_ALIGN
                            && let Err(e) = win.cover(path, g, r0, r0 + n)
                        {
                            failed = Some(e);
                            return;
                        }
                        // The part of the run the window holds, if any: ks[lo..hi].
                        let (f, l) = (win.first[g], win.len[g] as u64);
                        let (lo, hi) = if f == u64::MAX {
                            (0, 0)
                        } else {
                            let lo = f.clamp(r0, r0 + n) - r0;
                            (lo, (f + l).clamp(r0, r0 + n) - r0)
                        };
                        for (j, &k) in ks.iter().enumerate().take(hi as usize).skip(lo as usize) {
                            let i = g * WINDOW + (r0 + j as u64 - f) as usize;
                            accumulate(&mut win.buf[i], sum(k as usize), count(k as usize));
                        }
                        if hi > lo {
                            win.dirty[g] = true;
                            win.any_dirty = true;
                        }
                        // The rest (a straggler's run behind the window, a run too long for it)
                        // is read, added to and written back in place: through the mapping, each
                        // of its pages would cost two faults and stay resident.
                        for (a, b) in [(0, lo), (hi, n)] {
                            if b > a
                                && let Err(e) = win.in_place(
                                    path,
                                    r0 + a,
                                    &ks[a as usize..b as usize],
                                    |r, k| accumulate(r, sum(k), count(k)),
                                )
                            {
                                failed = Some(e);
                                return;
                            }
                        }
                        if lo > 0 || hi < n {
                            win.touch(g, r0 + n);
                        }
                    },
                );
                if let Some(e) = failed {
                    return Err(e);
                }
            }
            // A job's pixels are consecutive in the walk: consecutive records, written front to back.
            (Some(w), None) => w.ranks(pixels, |k, rank, n| {
                let run = &mut recs[rank as usize..rank as usize + n];
                for (j, r) in run.iter_mut().enumerate() {
                    accumulate(r, sum(k + j), count(k + j));
                }
            }),
        }
        self.written = written;
        self.header.state.clean = false;
        Ok(())
    }

    /// Pages a batch of `n` results may dirty: one per result when results are scattered, their
    /// bytes' worth plus the ends of each run when they are runs of records (two runs in walk order,
    /// one per group of frames grouped).
    pub fn pages_touched(&self, n: usize) -> usize {
        match &self.layout {
            Layout::FrameMajor => n,
            Layout::Walk(w) => {
                let groups = self.header.keys.frames.div_ceil(w.frames_per_group()) as usize;
                let runs = if w.is_grouped() { groups } else { 1 };
                ((n * RECORD_SIZE as usize).div_ceil(4096) + 2 * runs).min(n)
            }
        }
    }

    /// Writes the records to disk, then the header (to the other slot), then releases mapped pages.
    pub fn flush(&mut self) -> Result<(), StoreError> {
        self.sync_windows()?;
        self.map.flush().map_err(Self::io(&self.path))?;
        self.write_header()?;
        self.release_pages();
        Ok(())
    }

    /// Makes the run state durable without flushing records (the header stays marked unclean, so a
    /// reopen recounts the records instead of trusting its counters).
    pub fn write_state(&mut self) -> Result<(), StoreError> {
        self.header.state.clean = false;
        self.write_header()
    }

    /// Flushes and marks the run as cleanly closed.
    pub fn close(mut self) -> Result<(), StoreError> {
        self.header.state.clean = true;
        self.flush()?;
        self.file.sync_all().map_err(Self::io(&self.path))
    }

    fn write_header(&mut self) -> Result<(), StoreError> {
        self.header.generation += 1;
        let slot = 1 - self.slot;
        let bytes = encode_slot(&self.header);
        self.map[slot * SLOT..(slot + 1) * SLOT].copy_from_slice(&bytes);
        self.map
            .flush_range(slot * SLOT, SLOT)
            .map_err(Self::io(&self.path))?;
        self.slot = slot;
        Ok(())
    }

    /// Gives memory back after a budget's worth of writes: this process's mappings always; for a
    /// walk-order store also the page cache behind the write front. The records written since the
    /// last call start writing back now, and those written before that (written back by now) leave
    /// the page cache, so a store far larger than memory cycles through the same few hundred MB of
    /// pages instead of filling memory with cache (on a virtual machine every never-used page costs
    /// the host a fault: measured, that halved ingestion). Dirty pages are never dropped, and a page
    /// dropped too early is read back from disk: no data can be lost, only time.
    pub fn recycle_pages(&mut self) {
        self.release_pages();
        if let Some(w) = &mut self.windows {
            w.recycle();
        }
        #[cfg(target_os = "linux")]
        {
            use std::os::fd::AsRawFd;
            let fd = self.file.as_raw_fd();
            let bytes = |(lo, hi): (u64, u64)| {
                (
                    (DATA_OFFSET + lo * RECORD_SIZE) as libc::off_t,
                    ((hi - lo) * RECORD_SIZE) as libc::off_t,
                )
            };
            // A front that spans more than a few budgets (a wrap, scattered batches) is left to the
            // kernel: dropping it could evict what is about to be written again.
            let small = |w: &(u64, u64)| (w.1 - w.0) * RECORD_SIZE <= 4 * RESIDENT_BUDGET;
            if let Some(w) = self.written_before.take().filter(small) {
                let (off, len) = bytes(w);
                // SAFETY: advice on our own open file; it only drops clean cached pages.
                unsafe { libc::posix_fadvise(fd, off, len, libc::POSIX_FADV_DONTNEED) };
            }
            if let Some(w) = self.written.take().filter(small) {
                let (off, len) = bytes(w);
                // SAFETY: starts write-back of our own file's range; waits for nothing.
                unsafe { libc::sync_file_range(fd, off, len, libc::SYNC_FILE_RANGE_WRITE) };
                self.written_before = Some(w);
            }
        }
    }

    /// Drops this process's mappings of the file's pages; the data stays in the page cache and on disk.
    fn release_pages(&self) {
        // SAFETY: MADV_DONTNEED on a shared file mapping only unmaps pages: later reads fault them back
        // from the page cache or the file, so no data is lost (unlike on private mappings).
        let _ = unsafe {
            self.map
                .unchecked_advise(memmap2::UncheckedAdvice::DontNeed)
        };
    }

    /// The current state of frame `frame` (0-based within the run).
    ///
    /// In walk order a frame's records are spread over the whole file (about one in every `frames`):
    /// they are read in record order and released behind, so the process stays small however large the
    /// store; for every frame at once use [`Store::frames`].
    pub fn snapshot(&self, frame: u32) -> FrameSnapshot {
        self.assert_synced();
        let k = &self.header.keys;
        let n = (k.width * k.height) as usize;
        let start = frame as usize * n;
        let recs = self.records();
        let mut snap = FrameSnapshot {
            width: k.width,
            height: k.height,
            mean: vec![[0.0; 3]; n],
            spp: vec![0; n],
            error: vec![UNKNOWN_ERROR; n],
        };
        let per_result = k.spp_per_pass;
        let mut put = |i: usize, r: &Record| {
            if r.count > 0 {
                snap.mean[i] = r.sum.map(|c| c / r.count as f32);
            }
            snap.spp[i] = r.count;
            snap.error[i] = r.std_error(per_result).unwrap_or(UNKNOWN_ERROR);
        };
        match &self.layout {
            Layout::FrameMajor => {
                for (i, r) in recs[start..start + n].iter().enumerate() {
                    put(i, r);
                }
            }
            Layout::Walk(w) if w.is_grouped() => {
                // The frame's group is one range of records: read it front to back (through the
                // mapping only if the file cannot be read, where a bad page faults either way).
                let g = frame / w.frames_per_group();
                let read = RecordReader::new(self).group(w, g, |_, v, r| {
                    if v.frame == frame {
                        put((v.y * k.width + v.x) as usize, r);
                    }
                });
                if let Err(e) = read {
                    eprintln!("store: {e}; reading frame {frame} through the mapping");
                    w.for_each_in_group(g, |rank, v| {
                        if v.frame == frame {
                            put((v.y * k.width + v.x) as usize, &recs[rank as usize]);
                        }
                    });
                    if self.budget_bound() {
                        self.release_pages();
                    }
                }
            }
            Layout::Walk(w) => {
                let mut order: Vec<(u64, u32)> = (0..n)
                    .map(|i| (w.rank((start + i) as u64), i as u32))
                    .collect();
                order.sort_unstable();
                let mut behind = ReleaseBehind::new(self);
                for &(rank, i) in &order {
                    behind.at(rank);
                    put(i as usize, &recs[rank as usize]);
                }
                if self.budget_bound() {
                    self.release_pages();
                }
            }
        }
        snap
    }

    /// About how long [`Store::frames`] takes to read every frame back, from figures measured on a
    /// 2-core machine (`bench store --read-frames`): frame-major 14 ns a pixel, walk order transposed
    /// in memory 85 ns, bucketed through files 104 ns (59 s for 1024×768×720, 40 of them bucketing),
    /// grouped 50 ns (28 s for 1024×768×720 written all over, from disk); with a margin.
    pub fn read_back_seconds(&self) -> f64 {
        let per_pixel = match &self.layout {
            Layout::FrameMajor => 20e-9,
            Layout::Walk(w) if w.is_grouped() => GROUPED_READ_S,
            Layout::Walk(_) if self.pixels * 16 <= FRAME_GROUP_BUDGET => 120e-9,
            Layout::Walk(_) => 160e-9,
        };
        self.pixels as f64 * per_pixel
    }

    /// Every frame in order, for writing the outputs: see [`Frames`].
    pub fn frames(&self) -> Result<Frames<'_>, StoreError> {
        Frames::new(self, FRAME_GROUP_BUDGET)
    }

    #[doc(hidden)]
    /// As [`Store::frames`] with frame groups of at most `budget` bytes (tests force the transpose).
    pub fn frames_with_budget(&self, budget: u64) -> Result<Frames<'_>, StoreError> {
        Frames::new(self, budget)
    }
}

#[cfg(test)]
mod tests {
    use super::ingest::{Gate, QUEUED_BYTES};
    use super::*;

    /// The queue's byte bound: one batch always enters, however large; a second waits until the
    /// first has been applied; a stopped consumer lets every waiter through.
    #[test]
    fn the_ingest_gate_bounds_queued_bytes() {
        let gate = Arc::new(Gate::default());
        gate.enter(3 * QUEUED_BYTES); // alone: admitted
        let entered = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let waiter = {
            let (gate, entered) = (gate.clone(), entered.clone());
            std::thread::spawn(move || {
                gate.enter(1);
                entered.store(true, std::sync::atomic::Ordering::SeqCst);
            })
        };
        std::thread::sleep(Duration::from_millis(100));
        assert!(
            !entered.load(std::sync::atomic::Ordering::SeqCst),
            "over the bound: waits"
        );
        gate.leave(3 * QUEUED_BYTES);
        waiter.join().unwrap();
        assert!(entered.load(std::sync::atomic::Ordering::SeqCst));
        gate.leave(1);
        // Full again; closing releases a waiter.
        gate.enter(QUEUED_BYTES);
        let waiter = {
            let gate = gate.clone();
            std::thread::spawn(move || gate.enter(QUEUED_BYTES))
        };
        std::thread::sleep(Duration::from_millis(50));
        gate.close();
        waiter.join().unwrap();
    }
}
