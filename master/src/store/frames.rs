//! Reading a store back frame by frame: sequential `pread`s of the records (nothing mapped), a
//! grouped store transposed one frame group at a time through bucket files.

use super::*;

/// Bytes of records the process may keep mapped; beyond it, pages are given back as they are used.
pub(super) const RESIDENT_BUDGET: u64 = 128 << 20;

/// Records read front to back with large `pread`s into one reused buffer rather than through the
/// mapping: nothing of the store gets mapped, and the kernel's readahead follows the one sequential
/// reader (a grouped store's mapping is marked random-access for its write fronts' sake).
pub(super) struct RecordReader<'a> {
    store: &'a Store,
    buf: Vec<Record>,
    /// Records `start .. start + buf.len()` are in `buf`.
    start: u64,
    /// Records from here to `zero_end` were never written (a fresh store's group beyond its fronts):
    /// they are zeros, not read.
    zero_from: u64,
    zero_end: u64,
}

pub(super) static ZERO_RECORD: Record = Record {
    sum: [0.0; 3],
    count: 0,
    lum_sq: 0.0,
};

impl<'a> RecordReader<'a> {
    /// Records per read: 5 MB.
    const PIECE: u64 = 1 << 18;

    pub(super) fn new(store: &'a Store) -> Self {
        RecordReader {
            store,
            buf: Vec::new(),
            start: 0,
            zero_from: u64::MAX,
            zero_end: u64::MAX,
        }
    }

    /// Record `rank` (reads are fastest in increasing order).
    #[inline]
    pub(super) fn get(&mut self, rank: u64) -> Result<&Record, StoreError> {
        if rank < self.start || rank >= self.start + self.buf.len() as u64 {
            use std::os::unix::fs::FileExt;
            if rank >= self.zero_from && rank < self.zero_end {
                return Ok(&ZERO_RECORD);
            }
            let n = Self::PIECE
                .min(self.store.pixels - rank)
                .min(if rank < self.zero_from {
                    self.zero_from - rank
                } else {
                    u64::MAX
                }) as usize;
            self.buf.resize(n, Record::default());
            self.store
                .file
                .read_exact_at(
                    bytemuck::cast_slice_mut(&mut self.buf),
                    DATA_OFFSET + rank * RECORD_SIZE,
                )
                .map_err(Store::io(&self.store.path))?;
            self.start = rank;
        }
        Ok(&self.buf[(rank - self.start) as usize])
    }

    /// Each record of group `g` of a grouped store in order: `each(rank, voxel, record)`.
    pub(super) fn group(
        &mut self,
        w: &crate::walk::WalkOrder,
        g: u32,
        mut each: impl FnMut(u64, crate::volume::Voxel, &Record),
    ) -> Result<(), StoreError> {
        self.zeros_of(w, g);
        let mut failed = None;
        w.for_each_in_group(g, |rank, v| {
            if failed.is_none() {
                match self.get(rank) {
                    Ok(r) => each(rank, v, r),
                    Err(e) => failed = Some(e),
                }
            }
        });
        failed.map_or(Ok(()), Err)
    }

    /// Where group `g`'s never-written records start (see [`Windows::untouched`]).
    pub(super) fn zeros_of(&mut self, w: &crate::walk::WalkOrder, g: u32) {
        let end = w.group_records(g).end;
        match self
            .store
            .windows
            .as_ref()
            .map(|win| win.untouched[g as usize])
        {
            Some(from) if from < end => (self.zero_from, self.zero_end) = (from, end),
            _ => (self.zero_from, self.zero_end) = (u64::MAX, u64::MAX),
        }
    }
}

/// Gives back the mapped pages of records a front-to-back read has passed, a chunk at a time, when the
/// store is larger than the resident budget (reads of a smaller one keep their pages).
pub(super) struct ReleaseBehind<'a> {
    store: &'a Store,
    released: u64,
}

impl<'a> ReleaseBehind<'a> {
    /// Records per release: 80 MB.
    const CHUNK: u64 = 1 << 22;

    pub(super) fn new(store: &'a Store) -> Self {
        ReleaseBehind { store, released: 0 }
    }

    /// The read has reached record `rank` (ranks never decrease).
    #[inline]
    pub(super) fn at(&mut self, rank: u64) {
        if rank >= self.released + Self::CHUNK && self.store.budget_bound() {
            let upto = rank / Self::CHUNK * Self::CHUNK;
            self.store
                .release_records(self.released as usize, (upto - self.released) as usize);
            self.released = upto;
        }
    }
}

/// Seconds a pixel to read a grouped walk-order store back (see [`Store::read_back_seconds`]).
pub(super) const GROUPED_READ_S: f64 = 60e-9;

/// Bytes a pixel takes in a transpose bucket: its index in the group (u32), RGB sum, count.
pub(super) const BUCKET_ENTRY: usize = 20;

/// Frames of a store in order 0, 1, …: [`Frames::take`].
///
/// Frame-major stores are read frame by frame. A grouped walk-order store (what MQS runs too large
/// for one group keep) is read a group of frames at a time, each group one front-to-back read of its
/// own range of records. A walk-order store in one group is transposed: when all frames fit the group
/// budget, one sequential walk fills them in memory; otherwise (a store of an older build, or a budget
/// a test forces) one sequential read of the records buckets them by frame group into temporary files
/// beside the store (a store's size of disk, released as each group is read back), and each group is
/// then read back whole. Without the disk for that, frames are read one by one
/// ([`Store::snapshot`]): slower, never wrong.
#[derive(Debug)]
pub struct Frames<'a> {
    store: &'a Store,
    /// Frames per group (walk order only).
    group: u32,
    /// The groups are the store's own (a grouped walk layout): each is read from its range of records.
    own_groups: bool,
    /// The group currently decoded in `px`: its first frame and its number of frames.
    current: Option<(u32, u32)>,
    buckets: Option<Buckets>,
    /// The decoded group and the bucket read, reused: a fresh allocation per group costs a page fault
    /// every 4 KiB.
    px: Vec<[u32; 4]>,
    bytes: Vec<u8>,
    /// The reader's buffer of records (grouped stores), reused.
    records: Vec<Record>,
}

#[derive(Debug)]
pub(super) struct Buckets {
    dir: PathBuf,
}

impl Drop for Buckets {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

pub(super) fn free_bytes(dir: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs is plain data, valid all-zero; `c` is a valid NUL-terminated path and `st` a
    // writable statvfs.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (rc == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}

impl<'a> Frames<'a> {
    pub(super) fn new(store: &'a Store, budget: u64) -> Result<Frames<'a>, StoreError> {
        store.assert_synced();
        let k = &store.header.keys;
        let frame_bytes = k.width as u64 * k.height as u64 * 16;
        let group = (budget / frame_bytes).clamp(1, k.frames as u64) as u32;
        let own = match &store.layout {
            Layout::Walk(w)
                if w.is_grouped() && w.frames_per_group() as u64 * frame_bytes <= budget =>
            {
                Some(w.frames_per_group())
            }
            _ => None,
        };
        let mut frames = Frames {
            store,
            group: own.unwrap_or(group),
            own_groups: own.is_some(),
            current: None,
            buckets: None,
            px: Vec::new(),
            bytes: Vec::new(),
            records: Vec::new(),
        };
        if let Layout::Walk(_) = store.layout
            && own.is_none()
            && group < k.frames
        {
            let dir = store
                .path
                .with_extension(format!("transpose-{}", std::process::id()));
            let needed = store.pixels * BUCKET_ENTRY as u64 + (64 << 20);
            let parent = dir.parent().unwrap_or(Path::new("."));
            if free_bytes(parent).is_some_and(|f| f >= needed) {
                std::fs::create_dir_all(&dir).map_err(Store::io(&dir))?;
                let buckets = Buckets { dir };
                frames.bucket(&buckets)?;
                frames.buckets = Some(buckets);
            } else {
                frames.group = 0;
            }
        }
        Ok(frames)
    }

    pub(super) fn bucket_path(dir: &Path, g: u32) -> PathBuf {
        dir.join(format!("group_{g:05}"))
    }

    /// One sequential read of the records into one bucket file per frame group.
    pub(super) fn bucket(&self, b: &Buckets) -> Result<(), StoreError> {
        use std::io::Write;
        let store = self.store;
        let Layout::Walk(w) = &store.layout else {
            unreachable!("only walk-order stores are transposed")
        };
        let k = &store.header.keys;
        let groups = k.frames.div_ceil(self.group);
        let mut files = (0..groups)
            .map(|g| {
                let p = Self::bucket_path(&b.dir, g);
                // A whole number of entries and of pages: each write then fills whole pages, so
                // the file system never zero-fills a page a later write completes.
                File::create(&p)
                    .map(|f| std::io::BufWriter::with_capacity(BUCKET_ENTRY << 12, f))
                    .map_err(Store::io(&p))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let recs = store.records();
        let frame_pixels = k.width * k.height;
        // Per frame: its group and where its pixels start in the group (no divisions per pixel).
        let place: Vec<(u32, u32)> = (0..k.frames)
            .map(|f| (f / self.group, (f % self.group) * frame_pixels))
            .collect();
        let mut failed: Option<(u32, std::io::Error)> = None;
        let mut behind = ReleaseBehind::new(store);
        w.for_each(|rank, v| {
            if failed.is_some() {
                return;
            }
            behind.at(rank);
            let r = &recs[rank as usize];
            let (g, at) = place[v.frame as usize];
            let i = at + v.y * k.width + v.x;
            let mut e = [0u8; BUCKET_ENTRY];
            e[..4].copy_from_slice(&i.to_le_bytes());
            e[4..16].copy_from_slice(bytemuck::bytes_of(&r.sum));
            e[16..].copy_from_slice(&r.count.to_le_bytes());
            if let Err(err) = files[g as usize].write_all(&e) {
                failed = Some((g, err));
            }
        });
        store.release_pages();
        if let Some((g, e)) = failed {
            return Err(Store::io(&Self::bucket_path(&b.dir, g))(e));
        }
        for (g, f) in files.iter_mut().enumerate() {
            f.flush()
                .map_err(Store::io(&Self::bucket_path(&b.dir, g as u32)))?;
        }
        Ok(())
    }

    /// Frame `f` (0-based); frames must be taken in increasing order.
    pub fn take(&mut self, f: u32) -> Result<FrameSnapshot, StoreError> {
        let store = self.store;
        let k = &store.header.keys;
        if matches!(store.layout, Layout::FrameMajor) || self.group == 0 {
            return Ok(store.snapshot(f));
        }
        let first = f / self.group * self.group;
        if self.current.as_ref().is_none_or(|(g, _)| *g != first) {
            let n = self.group.min(k.frames - first);
            let frame_pixels = (k.width * k.height) as usize;
            // The group's frames back to back, a pixel's mean and count in one 16-byte cell (one cache
            // line touched per entry: entries arrive in walk order, i.e. scattered over the group).
            let mut px = std::mem::take(&mut self.px);
            px.clear();
            px.resize(n as usize * frame_pixels, [0; 4]);
            let cell = |sum: [f32; 3], count: u32| {
                let mean = if count > 0 {
                    sum.map(|c| c / count as f32)
                } else {
                    [0.0; 3]
                };
                [
                    mean[0].to_bits(),
                    mean[1].to_bits(),
                    mean[2].to_bits(),
                    count,
                ]
            };
            match &self.buckets {
                None if self.own_groups => {
                    // The group's records, front to back.
                    let Layout::Walk(w) = &store.layout else {
                        unreachable!()
                    };
                    let g = first / self.group;
                    let mut reader = RecordReader::new(store);
                    std::mem::swap(&mut reader.buf, &mut self.records);
                    reader.zeros_of(w, g);
                    let base = first as u64 * frame_pixels as u64;
                    let mut failed = None;
                    // Each pixel lands somewhere in the group's frames (tens of MB): fetch ahead.
                    w.blocks_in_group(g, |rank, pixels| {
                        if failed.is_some() {
                            return;
                        }
                        const AHEAD: usize = 16;
                        for (j, &i) in pixels.iter().enumerate() {
                            if let Some(&a) = pixels.get(j + AHEAD) {
                                prefetch(&px[(a - base) as usize]);
                            }
                            match reader.get(rank + j as u64) {
                                Ok(r) => px[(i - base) as usize] = cell(r.sum, r.count),
                                Err(e) => {
                                    failed = Some(e);
                                    return;
                                }
                            }
                        }
                    });
                    self.records = reader.buf;
                    if let Some(e) = failed {
                        return Err(e);
                    }
                }
                None => {
                    // Everything fits: one walk over the records.
                    let Layout::Walk(w) = &store.layout else {
                        unreachable!()
                    };
                    let recs = store.records();
                    w.for_each(|rank, v| {
                        let r = &recs[rank as usize];
                        px[(v.frame as usize) * frame_pixels + (v.y * k.width + v.x) as usize] =
                            cell(r.sum, r.count);
                    });
                }
                Some(b) => {
                    let path = Self::bucket_path(&b.dir, first / self.group);
                    let group_pixels = n as usize * frame_pixels;
                    // Read in pieces into one reused buffer: the whole bucket at once would hold as
                    // many bytes again as the decoded group.
                    let mut bytes = std::mem::take(&mut self.bytes);
                    bytes.resize(BUCKET_READ, 0);
                    let mut file = File::open(&path).map_err(Store::io(&path))?;
                    let invalid = |problem: String| StoreError::Invalid {
                        path: path.clone(),
                        problem,
                    };
                    let mut seen = 0usize;
                    loop {
                        let got = read_full(&mut file, &mut bytes).map_err(Store::io(&path))?;
                        if got % BUCKET_ENTRY != 0 {
                            return Err(invalid(format!(
                                "transpose bucket ends inside an entry after {} bytes",
                                seen * BUCKET_ENTRY + got
                            )));
                        }
                        let piece = &bytes[..got];
                        seen += got / BUCKET_ENTRY;
                        if seen > group_pixels {
                            return Err(invalid(format!(
                                "transpose bucket holds more than its group's {group_pixels} pixels"
                            )));
                        }
                        let at = |e: &[u8]| u32::from_le_bytes(e[..4].try_into().unwrap()) as usize;
                        if piece
                            .chunks_exact(BUCKET_ENTRY)
                            .any(|e| at(e) >= group_pixels)
                        {
                            return Err(invalid(
                                "transpose bucket names a pixel outside its group".into(),
                            ));
                        }
                        // Each entry is a cache miss: fetch a few ahead so several are in flight.
                        const AHEAD: usize = 16;
                        for (k, e) in piece.chunks_exact(BUCKET_ENTRY).enumerate() {
                            if let Some(a) = piece
                                .get((k + AHEAD) * BUCKET_ENTRY..(k + AHEAD + 1) * BUCKET_ENTRY)
                            {
                                prefetch(&px[at(a)]);
                            }
                            let sum: [f32; 3] = bytemuck::pod_read_unaligned(&e[4..16]);
                            let count = u32::from_le_bytes(e[16..].try_into().unwrap());
                            px[at(e)] = cell(sum, count);
                        }
                        if got < bytes.len() {
                            break;
                        }
                    }
                    if seen != group_pixels {
                        return Err(invalid(format!(
                            "transpose bucket of {} bytes, not {}",
                            seen * BUCKET_ENTRY,
                            group_pixels * BUCKET_ENTRY
                        )));
                    }
                    // Read back once: give the disk back now.
                    drop(file);
                    let _ = std::fs::remove_file(&path);
                    self.bytes = bytes;
                }
            }
            self.px = px;
            self.current = Some((first, n));
        }
        // Frames leave the decoded group one at a time, as they are asked for.
        let frame_pixels = (k.width * k.height) as usize;
        let at = (f - first) as usize * frame_pixels;
        let cells = &self.px[at..at + frame_pixels];
        Ok(FrameSnapshot {
            width: k.width,
            height: k.height,
            mean: cells
                .iter()
                .map(|c| [c[0], c[1], c[2]].map(f32::from_bits))
                .collect(),
            spp: cells.iter().map(|c| c[3]).collect(),
            error: Vec::new(),
        })
    }
}

/// Bytes of a transpose bucket read at once (a whole number of entries).
pub(super) const BUCKET_READ: usize = BUCKET_ENTRY << 18;

/// Reads until `buf` is full or the file ends; the bytes read.
pub(super) fn read_full(file: &mut File, buf: &mut [u8]) -> std::io::Result<usize> {
    use std::io::Read;
    let mut got = 0;
    while got < buf.len() {
        match file.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(k) => got += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}
