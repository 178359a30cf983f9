//! The sample tape: every sample of every pixel of a run's volume, by sample index up to a depth —
//! its RGB, whether it is finite (counts), and the rays its path traced — rendered once by
//! `gridlight-worker tape` and replayed by the experiments' simulated grid.
//!
//! By the invariant a sample's value depends only on (scene, frame, pixel, sample index, seed), never
//! on the job that carried it, and so do its rays. A simulated run that takes a job's samples from
//! the tape therefore gets the very sums, counts and rays a worker would have sent: the same store,
//! the same virtual clock, the same tables — without rendering what other runs already rendered.
//!
//! ```text
//! 0    "GRIDTAPE", version u32, header length u32 (n)
//! 16   header JSON (TapeHeader), n bytes, zero-padded to a multiple of 16
//! H    records of 16 bytes, pixel-major: record (pixel · depth + sample index), each R, G, B as
//!      little-endian f32 and a u32 whose bit 31 says the sample is finite (it counts) and whose low
//!      31 bits are the rays (closest-hit and shadow) its path traced
//! ```
//!
//! A pixel is a run's linear volume index, `(frame · height + y) · width + x` with `frame` counted
//! from the run's first frame. Written under a temporary name and renamed when complete: a tape that
//! exists is whole.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

const MAGIC: &[u8; 8] = b"GRIDTAPE";
const VERSION: u32 = 1;
/// Bytes per sample.
pub const RECORD: usize = 16;
const FINITE: u32 = 1 << 31;

/// What a tape holds: the volume, its depth and what it was rendered from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TapeHeader {
    pub width: u32,
    pub height: u32,
    /// Absolute frames, half-open.
    pub frames: [u32; 2],
    /// Samples per pixel: indices 0..depth.
    pub depth: u32,
    /// Identifies the settings the samples were rendered with (the worker's flags, as the master
    /// would start it); a reader compares it with its own.
    pub key: String,
}

impl TapeHeader {
    pub fn pixels(&self) -> u64 {
        self.width as u64
            * self.height as u64
            * self.frames[1].saturating_sub(self.frames[0]) as u64
    }

    pub fn samples(&self) -> u64 {
        self.pixels() * self.depth as u64
    }
}

/// One sample as the tape holds it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TapeSample {
    pub rgb: [f32; 3],
    /// Counted in its pixel (the renderer drops non-finite samples; their RGB is zero here).
    pub finite: bool,
    /// Closest-hit and shadow rays its path traced.
    pub rays: u32,
}

#[derive(Debug, thiserror::Error)]
pub enum TapeError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("{path} is not a sample tape: {why}")]
    Format { path: String, why: String },
    #[error("{0}")]
    Invalid(String),
}

fn io(path: &Path, e: std::io::Error) -> TapeError {
    TapeError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

fn header_bytes(h: &TapeHeader) -> Vec<u8> {
    let json = serde_json::to_vec(h).expect("a header serialises");
    let mut out = Vec::with_capacity(16 + json.len() + 16);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&(json.len() as u32).to_le_bytes());
    out.extend_from_slice(&json);
    out.resize(out.len().next_multiple_of(16), 0);
    out
}

/// Writes a tape sample by sample, in record order.
#[derive(Debug)]
pub struct TapeWriter {
    out: BufWriter<File>,
    header: TapeHeader,
    path: PathBuf,
    tmp: PathBuf,
    written: u64,
}

impl TapeWriter {
    pub fn create(path: &Path, header: TapeHeader) -> Result<TapeWriter, TapeError> {
        if header.depth == 0 || header.pixels() == 0 {
            return Err(TapeError::Invalid(format!(
                "a tape needs pixels and at least one sample each (got {} pixels, depth {})",
                header.pixels(),
                header.depth
            )));
        }
        if header.depth > FINITE - 1 {
            return Err(TapeError::Invalid(format!(
                "depth {} is too deep",
                header.depth
            )));
        }
        let tmp = path.with_extension(format!("partial-{}", std::process::id()));
        let file = File::create(&tmp).map_err(|e| io(&tmp, e))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        out.write_all(&header_bytes(&header))
            .map_err(|e| io(&tmp, e))?;
        Ok(TapeWriter {
            out,
            header,
            path: path.to_path_buf(),
            tmp,
            written: 0,
        })
    }

    pub fn header(&self) -> &TapeHeader {
        &self.header
    }

    /// Samples written so far (the next record's index).
    pub fn written(&self) -> u64 {
        self.written
    }

    pub fn push(&mut self, s: TapeSample) -> Result<(), TapeError> {
        if self.written >= self.header.samples() {
            return Err(TapeError::Invalid(format!(
                "the tape holds {} samples: one more is one too many",
                self.header.samples()
            )));
        }
        if s.rays >= FINITE {
            return Err(TapeError::Invalid(format!("{} rays in one sample", s.rays)));
        }
        let mut rec = [0u8; RECORD];
        for c in 0..3 {
            rec[4 * c..4 * c + 4].copy_from_slice(&s.rgb[c].to_le_bytes());
        }
        let word = s.rays | if s.finite { FINITE } else { 0 };
        rec[12..].copy_from_slice(&word.to_le_bytes());
        self.out.write_all(&rec).map_err(|e| io(&self.tmp, e))?;
        self.written += 1;
        Ok(())
    }

    /// Completes the tape under its name; an incomplete one is refused and its temporary file
    /// removed, so no tape of that name appears.
    pub fn finish(mut self) -> Result<PathBuf, TapeError> {
        if self.written != self.header.samples() {
            let _ = std::fs::remove_file(&self.tmp);
            return Err(TapeError::Invalid(format!(
                "{} of the tape's {} samples written",
                self.written,
                self.header.samples()
            )));
        }
        self.out.flush().map_err(|e| io(&self.tmp, e))?;
        let file = self
            .out
            .into_inner()
            .map_err(|e| io(&self.tmp, e.into_error()))?;
        file.sync_all().map_err(|e| io(&self.tmp, e))?;
        std::fs::rename(&self.tmp, &self.path).map_err(|e| io(&self.path, e))?;
        Ok(self.path)
    }
}

/// A tape, memory-mapped for reading.
#[derive(Debug)]
pub struct Tape {
    map: memmap2::Mmap,
    header: TapeHeader,
    data: usize,
}

impl Tape {
    pub fn open(path: &Path) -> Result<Tape, TapeError> {
        let bad = |why: String| TapeError::Format {
            path: path.display().to_string(),
            why,
        };
        let file = File::open(path).map_err(|e| io(path, e))?;
        // Safety: the tape is complete before it has its name (renamed from a temporary) and nobody
        // writes a tape that exists; a file truncated underneath would fault, not mislead.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| io(path, e))?;
        if map.len() < 16 || &map[..8] != MAGIC {
            return Err(bad("no GRIDTAPE magic".into()));
        }
        let word = |at: usize| u32::from_le_bytes(map[at..at + 4].try_into().unwrap());
        if word(8) != VERSION {
            return Err(bad(format!(
                "version {} (this build reads {VERSION})",
                word(8)
            )));
        }
        let n = word(12) as usize;
        if 16 + n > map.len() {
            return Err(bad("the header runs past the end".into()));
        }
        let header: TapeHeader =
            serde_json::from_slice(&map[16..16 + n]).map_err(|e| bad(format!("header: {e}")))?;
        let data = (16 + n).next_multiple_of(16);
        let want = data as u64 + header.samples() * RECORD as u64;
        if map.len() as u64 != want {
            return Err(bad(format!("{} bytes, its header says {want}", map.len())));
        }
        Ok(Tape { map, header, data })
    }

    pub fn header(&self) -> &TapeHeader {
        &self.header
    }

    /// Sample `index` of `pixel`, or `None` beyond the tape's depth or volume.
    #[inline]
    pub fn sample(&self, pixel: u64, index: u32) -> Option<TapeSample> {
        if index >= self.header.depth || pixel >= self.header.pixels() {
            return None;
        }
        let at = self.data + (pixel * self.header.depth as u64 + index as u64) as usize * RECORD;
        let r = &self.map[at..at + RECORD];
        let f = |k: usize| f32::from_le_bytes(r[k..k + 4].try_into().unwrap());
        let word = u32::from_le_bytes(r[12..16].try_into().unwrap());
        Some(TapeSample {
            rgb: [f(0), f(4), f(8)],
            finite: word & FINITE != 0,
            rays: word & !FINITE,
        })
    }

    /// Samples `first .. first + spp` of `pixel` as a renderer returns them: the f32 sum of the
    /// finite ones in index order, their count, and the rays of all of them; `None` where the tape is
    /// not deep enough.
    pub fn replay(&self, pixel: u64, first: u32, spp: u32) -> Option<([f32; 3], u32, u64)> {
        let end = first.checked_add(spp)?;
        if end > self.header.depth {
            return None;
        }
        let (mut sum, mut count, mut rays) = ([0f32; 3], 0u32, 0u64);
        for i in first..end {
            let s = self.sample(pixel, i)?;
            rays += s.rays as u64;
            if s.finite {
                for (acc, v) in sum.iter_mut().zip(s.rgb) {
                    *acc += v;
                }
                count += 1;
            }
        }
        Some((sum, count, rays))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(depth: u32) -> TapeHeader {
        TapeHeader {
            width: 3,
            height: 2,
            frames: [4, 6],
            depth,
            key: "k".into(),
        }
    }

    fn sample(p: u64, i: u32) -> TapeSample {
        TapeSample {
            rgb: [p as f32 + 0.25, i as f32, 0.1 * (p * 7 + i as u64) as f32],
            finite: (p + i as u64) % 5 != 0,
            rays: (p as u32 * 3 + i) % 17,
        }
    }

    #[test]
    fn a_tape_gives_back_every_sample_and_sums_as_the_renderer_does() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tape");
        let mut w = TapeWriter::create(&path, header(4)).unwrap();
        for p in 0..12 {
            for i in 0..4 {
                w.push(sample(p, i)).unwrap();
            }
        }
        assert!(
            w.push(sample(0, 0)).is_err(),
            "one more than the header says"
        );
        w.finish().unwrap();
        let t = Tape::open(&path).unwrap();
        assert_eq!(t.header(), &header(4));
        for p in 0..12 {
            for i in 0..4 {
                assert_eq!(t.sample(p, i), Some(sample(p, i)));
            }
        }
        assert_eq!(t.sample(0, 4), None);
        assert_eq!(t.sample(12, 0), None);
        // Samples 1..4 of pixel 7: the finite ones summed in index order, all of their rays.
        let (sum, count, rays) = t.replay(7, 1, 3).unwrap();
        let mut want = [0f32; 3];
        let mut n = 0;
        for i in 1..4 {
            let s = sample(7, i);
            if s.finite {
                for c in 0..3 {
                    want[c] += s.rgb[c];
                }
                n += 1;
            }
        }
        assert_eq!((sum, count), (want, n));
        assert_eq!(rays, (1..4).map(|i| sample(7, i).rays as u64).sum::<u64>());
        assert_eq!(t.replay(7, 2, 3), None, "past the depth");
    }

    #[test]
    fn incomplete_or_damaged_tapes_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tape");
        let mut w = TapeWriter::create(&path, header(2)).unwrap();
        w.push(sample(0, 0)).unwrap();
        assert!(
            w.finish()
                .unwrap_err()
                .to_string()
                .contains("1 of the tape's 24")
        );
        assert!(!path.exists(), "an incomplete tape never has its name");
        let mut w = TapeWriter::create(&path, header(1)).unwrap();
        for p in 0..12 {
            w.push(sample(p, 0)).unwrap();
        }
        w.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 1]).unwrap();
        assert!(
            Tape::open(&path)
                .unwrap_err()
                .to_string()
                .contains("its header says")
        );
        std::fs::write(&path, b"GRIDSTORE and more").unwrap();
        assert!(
            Tape::open(&path)
                .unwrap_err()
                .to_string()
                .contains("no GRIDTAPE magic")
        );
        assert!(TapeWriter::create(&path, header(0)).is_err());
    }
}
