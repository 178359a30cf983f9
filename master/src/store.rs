//! The out-of-core sample store: one memory-mapped file per run.
//!
//! ```text
//! 0       header slot A (16 KiB)   magic "GRIDLSTR", version, JSON length, JSON, …, FNV-1a checksum
//! 16 KiB  header slot B (16 KiB)   the same; the valid slot with the higher generation wins
//! 32 KiB  records                  per pixel, frame-major: RGB sum (f32 × 3), sample count (u32),
//!                                  luminance sum of squares (f32) — 20 bytes
//! ```
//!
//! A header update goes to the slot the current one is not in, so a write torn by a crash leaves the
//! previous header intact. Data is flushed before the header that describes it. The header's scheduler
//! state names the first pass that no job has been issued from and is persisted *before* such a job goes
//! out, so a resumed run starts at a fresh pass and never reuses a sample index. Counters are recounted
//! from the records when a run was not closed cleanly, so they always equal what the records hold.
//!
//! Ingestion ([`Ingestor`]): network threads hand results to a bounded channel; one named consumer
//! thread applies them (the paper's producer–consumer split), so a burst blocks producers instead of
//! growing memory. Resident memory stays bounded: mapped pages are released after every flush.

use std::fs::{File, OpenOptions};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use memmap2::MmapMut;
use serde::{Deserialize, Serialize};

use crate::fault::FaultModel;
use crate::sched::{Method, SchedulerState};

pub const MAGIC: &[u8; 8] = b"GRIDLSTR";
pub const VERSION: u32 = 1;
const SLOT: usize = 16 * 1024;
pub const DATA_OFFSET: u64 = 2 * SLOT as u64;

/// Results land all over the file: without this hint every fault maps (and keeps resident) its
/// neighbouring pages too, and readahead reads pages nobody asked for.
fn random_access(map: &MmapMut) {
    let _ = map.advise(memmap2::Advice::Random);
}

/// One pixel's accumulated samples.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Record {
    pub sum: [f32; 3],
    pub count: u32,
    /// Σ over results of count · (mean luminance of that result)² — a per-result second moment for
    /// adaptive sampling.
    pub lum_sq: f32,
}

pub const RECORD_SIZE: u64 = size_of::<Record>() as u64;

/// What a run is: fixed when the store is created, checked when it is reopened.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunKeys {
    pub width: u32,
    pub height: u32,
    pub frames: u32,
    pub first_frame: u32,
    /// Record order; only "frame-major" exists today.
    pub layout: String,
    /// Identifies the scene and render settings (the master hashes them).
    pub scene_hash: u64,
    pub method: Method,
    pub faults: FaultModel,
    pub seed: u64,
    pub spp_per_pass: u32,
    /// What workers render: enough to serve the run again on resume.
    #[serde(default)]
    pub scene: SceneKeys,
}

/// The scene and render settings of a run, as the master serves them to workers.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SceneKeys {
    /// As given: `builtin:cornell` or a path (re-read on resume, and checked against the hash).
    pub scene: String,
    /// SHA-256 of the scene bundle (see `gridlight_proto::bundle`).
    pub bundle_sha256: String,
    pub fps: f32,
    pub max_depth: u32,
    /// `pbr` or `lambert`.
    pub materials: String,
    pub env: [f32; 3],
    pub camera_path: String,
    pub up: String,
    pub yfov: f32,
}

/// What changes during a run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunState {
    /// Absolute deadline, milliseconds since the Unix epoch.
    pub deadline_unix_ms: u64,
    pub started_unix_ms: u64,
    pub samples_accepted: u64,
    pub samples_rejected: u64,
    pub samples_lost: u64,
    pub scheduler: SchedulerState,
    /// True once the run was closed after its last change; false while results may be unflushed.
    pub clean: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct Header {
    generation: u64,
    keys: RunKeys,
    state: RunState,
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

pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

fn encode_slot(h: &Header) -> Vec<u8> {
    let json = serde_json::to_vec(h).expect("headers serialise");
    let mut s = vec![0u8; SLOT];
    s[..8].copy_from_slice(MAGIC);
    s[8..12].copy_from_slice(&VERSION.to_le_bytes());
    s[12..16].copy_from_slice(&(json.len() as u32).to_le_bytes());
    assert!(
        json.len() <= SLOT - 24,
        "header JSON of {} bytes does not fit its slot",
        json.len()
    );
    s[16..16 + json.len()].copy_from_slice(&json);
    let sum = fnv1a(&s[..SLOT - 8]);
    s[SLOT - 8..].copy_from_slice(&sum.to_le_bytes());
    s
}

enum SlotRead {
    Ok(Header),
    Foreign,
    Version(u32),
    Damaged,
}

fn decode_slot(s: &[u8]) -> SlotRead {
    if &s[..8] != MAGIC {
        return SlotRead::Foreign;
    }
    let version = u32::from_le_bytes(s[8..12].try_into().unwrap());
    let sum = u64::from_le_bytes(s[SLOT - 8..].try_into().unwrap());
    if fnv1a(&s[..SLOT - 8]) != sum {
        return SlotRead::Damaged;
    }
    if version != VERSION {
        return SlotRead::Version(version);
    }
    let len = u32::from_le_bytes(s[12..16].try_into().unwrap()) as usize;
    if len > SLOT - 24 {
        return SlotRead::Damaged;
    }
    match serde_json::from_slice(&s[16..16 + len]) {
        Ok(h) => SlotRead::Ok(h),
        Err(_) => SlotRead::Damaged,
    }
}

/// Mean radiance and sample count of every pixel of one frame (row-major).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameSnapshot {
    pub width: u32,
    pub height: u32,
    pub mean: Vec<[f32; 3]>,
    pub spp: Vec<u32>,
}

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
        };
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
        random_access(&map);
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
        // A store from before allocation, or copied sparse: claim its blocks before the run goes on.
        allocate(&file, path, len)?;
        let mut store = Store {
            path: path.into(),
            file,
            map,
            header,
            slot,
            pixels,
        };
        if !store.header.state.clean {
            // Records may be ahead of the last header: count what they hold.
            store.header.state.samples_accepted =
                store.records().iter().map(|r| r.count as u64).sum();
        }
        Ok(store)
    }

    pub fn path(&self) -> &Path {
        &self.path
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

    pub fn records(&self) -> &[Record] {
        bytemuck::cast_slice(&self.map[DATA_OFFSET as usize..])
    }

    fn records_mut(&mut self) -> &mut [Record] {
        bytemuck::cast_slice_mut(&mut self.map[DATA_OFFSET as usize..])
    }

    /// Adds a batch of results. Every index is checked first, so a bad batch changes nothing.
    pub fn apply(&mut self, b: &ResultBatch) -> Result<(), StoreError> {
        assert_eq!(b.pixels.len(), b.sums.len());
        assert_eq!(b.pixels.len(), b.counts.len());
        self.add(&b.pixels, |k| b.sums[k], |k| b.counts[k])?;
        self.header.state.samples_accepted += b.samples();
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
        match &b.counts {
            Counts::Each(c) => self.add(&b.pixels, sum, |_| *c)?,
            Counts::PerPixel(v) => self.add(&b.pixels, sum, |k| v[k])?,
        }
        self.header.state.samples_accepted += b.samples();
        Ok(())
    }

    fn add(
        &mut self,
        pixels: &[u64],
        sum: impl Fn(usize) -> [f32; 3],
        count: impl Fn(usize) -> u32,
    ) -> Result<(), StoreError> {
        if let Some(&index) = pixels.iter().find(|&&i| i >= self.pixels) {
            return Err(StoreError::OutOfRange {
                index,
                len: self.pixels,
            });
        }
        let recs = self.records_mut();
        // Results are scattered over the volume: one cache miss per pixel. Prefetching a few pixels
        // ahead keeps several misses in flight instead of one.
        const AHEAD: usize = 24;
        for k in 0..pixels.len() {
            if let Some(&ahead) = pixels.get(k + AHEAD) {
                // A 20-byte record straddles two cache lines a third of the time: fetch both ends.
                let r = &recs[ahead as usize];
                prefetch(r);
                prefetch(&r.lum_sq);
            }
            let r = &mut recs[pixels[k] as usize];
            let s = sum(k);
            let c = count(k);
            r.sum[0] += s[0];
            r.sum[1] += s[1];
            r.sum[2] += s[2];
            r.count += c;
            if c > 0 {
                let lum = (0.2126 * s[0] + 0.7152 * s[1] + 0.0722 * s[2]) / c as f32;
                r.lum_sq += c as f32 * lum * lum;
            }
        }
        self.header.state.clean = false;
        Ok(())
    }

    /// Writes the records to disk, then the header (to the other slot), then releases mapped pages.
    pub fn flush(&mut self) -> Result<(), StoreError> {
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
    pub fn snapshot(&self, frame: u32) -> FrameSnapshot {
        let k = &self.header.keys;
        let n = (k.width * k.height) as usize;
        let start = frame as usize * n;
        let recs = &self.records()[start..start + n];
        FrameSnapshot {
            width: k.width,
            height: k.height,
            mean: recs
                .iter()
                .map(|r| {
                    if r.count > 0 {
                        r.sum.map(|c| c / r.count as f32)
                    } else {
                        [0.0; 3]
                    }
                })
                .collect(),
            spp: recs.iter().map(|r| r.count).collect(),
        }
    }
}

enum Command {
    Apply(ResultBatch),
    ApplyPacked(PackedBatch),
    Snapshot(u32, SyncSender<FrameSnapshot>),
    State(
        Box<dyn FnOnce(&mut RunState) + Send>,
        Option<SyncSender<Result<(), String>>>,
    ),
    Flush(SyncSender<Result<(), String>>),
    /// Ends the consumer even while other handles exist.
    Stop,
}

/// The store behind a bounded queue and a named consumer thread.
#[derive(Debug)]
pub struct Ingestor {
    tx: SyncSender<Command>,
    thread: Option<JoinHandle<Result<Store, StoreError>>>,
}

impl std::fmt::Debug for Command {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Command::Apply(_) => "Apply",
            Command::ApplyPacked(_) => "ApplyPacked",
            Command::Snapshot(..) => "Snapshot",
            Command::State(..) => "State",
            Command::Flush(_) => "Flush",
            Command::Stop => "Stop",
        })
    }
}

#[derive(Debug, thiserror::Error)]
#[error("the store's ingestion thread has stopped")]
pub struct IngestorGone;

impl Ingestor {
    /// Starts the consumer thread; at most `queue` result batches wait, and the store is flushed at
    /// least every `flush_every`.
    pub fn start(store: Store, queue: usize, flush_every: Duration) -> Ingestor {
        let (tx, rx) = sync_channel(queue.max(1));
        let thread = std::thread::Builder::new()
            .name("store-ingest".into())
            .spawn(move || consume(store, rx, flush_every))
            .expect("spawn the ingestion thread");
        Ingestor {
            tx,
            thread: Some(thread),
        }
    }

    /// A cloneable handle for the threads that feed the store.
    pub fn handle(&self) -> IngestHandle {
        IngestHandle {
            tx: self.tx.clone(),
        }
    }

    pub fn submit(&self, batch: ResultBatch) -> Result<(), IngestorGone> {
        self.handle().submit(batch)
    }

    pub fn snapshot(&self, frame: u32) -> Result<FrameSnapshot, IngestorGone> {
        self.handle().snapshot(frame)
    }

    pub fn update_state(
        &self,
        f: impl FnOnce(&mut RunState) + Send + 'static,
    ) -> Result<(), IngestorGone> {
        self.handle().update_state(f)
    }

    pub fn persist_state(
        &self,
        f: impl FnOnce(&mut RunState) + Send + 'static,
    ) -> Result<Result<(), String>, IngestorGone> {
        self.handle().persist_state(f)
    }

    pub fn flush(&self) -> Result<Result<(), String>, IngestorGone> {
        self.handle().flush()
    }

    /// Drains the queue, flushes and returns the store.
    pub fn finish(mut self) -> Result<Store, StoreError> {
        let thread = self.thread.take().expect("finish once");
        // Handles may still exist (network tasks winding down): stop explicitly.
        let _ = self.tx.send(Command::Stop);
        thread.join().expect("the ingestion thread does not panic")
    }
}

/// What network threads hold: results in, snapshots and state changes in order with them.
#[derive(Clone, Debug)]
pub struct IngestHandle {
    tx: SyncSender<Command>,
}

impl IngestHandle {
    /// Queues a batch; blocks while the queue is full (backpressure).
    /// Queues a packed batch; blocks while the queue is full (backpressure).
    pub fn submit_packed(&self, batch: PackedBatch) -> Result<(), IngestorGone> {
        self.tx
            .send(Command::ApplyPacked(batch))
            .map_err(|_| IngestorGone)
    }

    pub fn submit(&self, batch: ResultBatch) -> Result<(), IngestorGone> {
        self.tx
            .send(Command::Apply(batch))
            .map_err(|_| IngestorGone)
    }

    pub fn snapshot(&self, frame: u32) -> Result<FrameSnapshot, IngestorGone> {
        let (tx, rx) = sync_channel(1);
        self.tx
            .send(Command::Snapshot(frame, tx))
            .map_err(|_| IngestorGone)?;
        rx.recv().map_err(|_| IngestorGone)
    }

    /// Changes the run state in order with the results queued before it.
    pub fn update_state(
        &self,
        f: impl FnOnce(&mut RunState) + Send + 'static,
    ) -> Result<(), IngestorGone> {
        self.tx
            .send(Command::State(Box::new(f), None))
            .map_err(|_| IngestorGone)
    }

    /// Changes the run state and makes the header durable before returning (e.g. a new pass about to
    /// start); records queued before it are applied first but not flushed.
    pub fn persist_state(
        &self,
        f: impl FnOnce(&mut RunState) + Send + 'static,
    ) -> Result<Result<(), String>, IngestorGone> {
        let (tx, rx) = sync_channel(1);
        self.tx
            .send(Command::State(Box::new(f), Some(tx)))
            .map_err(|_| IngestorGone)?;
        rx.recv().map_err(|_| IngestorGone)
    }

    /// Makes records and header durable.
    pub fn flush(&self) -> Result<Result<(), String>, IngestorGone> {
        let (tx, rx) = sync_channel(1);
        self.tx.send(Command::Flush(tx)).map_err(|_| IngestorGone)?;
        rx.recv().map_err(|_| IngestorGone)
    }
}

impl Drop for Ingestor {
    fn drop(&mut self) {
        // Handles may outlive the ingestor: stop the consumer explicitly once the queue is drained.
        if let Some(t) = self.thread.take() {
            let _ = self.tx.send(Command::Stop);
            let _ = t.join();
        }
    }
}

/// Pixel updates between flushes, at most: each may dirty its own page, so this bounds the mapped pages
/// (and resident memory) to about 32 Ki × 4 KiB = 128 MiB.
const MAX_UPDATES_BETWEEN_FLUSHES: usize = 32 * 1024;

fn consume(
    mut store: Store,
    rx: Receiver<Command>,
    flush_every: Duration,
) -> Result<Store, StoreError> {
    let mut last_flush = Instant::now();
    let mut dirty = false;
    let mut updates = 0usize;
    // A store that fits the resident budget whole never needs flushing for memory's sake.
    let budget_bound = store.pixels() * RECORD_SIZE > (MAX_UPDATES_BETWEEN_FLUSHES as u64) * 4096;
    loop {
        // Nothing dirty: nothing to flush on time, so just wait (a zero timeout would spin).
        let wait = if dirty {
            flush_every.saturating_sub(last_flush.elapsed())
        } else {
            flush_every
        };
        let cmd = match rx.recv_timeout(wait) {
            Ok(c) => Some(c),
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => None,
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        };
        match cmd {
            Some(Command::Apply(b)) => {
                // An out-of-range batch was validated away upstream; here it is refused whole.
                if let Err(e) = store.apply(&b) {
                    eprintln!("store: batch refused: {e}");
                }
                dirty = true;
                updates += b.pixels.len();
            }
            Some(Command::ApplyPacked(b)) => {
                if let Err(e) = store.apply_packed(&b) {
                    eprintln!("store: batch refused: {e}");
                }
                dirty = true;
                updates += b.pixels.len();
            }
            Some(Command::Snapshot(f, reply)) => {
                let _ = reply.send(store.snapshot(f));
            }
            Some(Command::State(f, reply)) => {
                f(store.state_mut());
                dirty = true;
                if let Some(reply) = reply {
                    // Only the header must be durable: records are recounted after an unclean stop.
                    let r = store.write_state().map_err(|e| e.to_string());
                    let _ = reply.send(r);
                }
            }
            Some(Command::Stop) => break,
            Some(Command::Flush(reply)) => {
                let r = store.flush().map_err(|e| e.to_string());
                last_flush = Instant::now();
                dirty = false;
                let _ = reply.send(r);
            }
            None => {}
        }
        if dirty
            && (last_flush.elapsed() >= flush_every
                || (budget_bound && updates >= MAX_UPDATES_BETWEEN_FLUSHES))
        {
            store.flush()?;
            last_flush = Instant::now();
            dirty = false;
            updates = 0;
        }
    }
    store.flush()?;
    Ok(store)
}
