//! The work the schedulers hand out and the ledger writes down — plain data, below the decisions
//! and the files: a [`Job`] (pixels, samples, for whom), where it lies in the walks ([`Origin`],
//! [`Cursor`]), what became of it ([`Outcome`]), and what a stopped run left ([`Replayed`]: its
//! outstanding [`Piece`]s, walk positions and claims), which the ledger reads back and a scheduler
//! takes up.

use std::collections::BTreeMap;

pub type WorkerId = u64;

/// A unit of work: pixels (volume indices) and the sample range each of them gets.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    pub id: u64,
    pub worker: WorkerId,
    /// Linear volume indices (see [`crate::volume::Volume::index`]).
    pub pixels: Vec<u64>,
    pub first_sample: u32,
    pub spp: u32,
    /// Empty (every pixel starts at `first_sample`), or each pixel's own first sample (AMQS: pixels
    /// that have had different numbers of samples share a job; `first_sample` is then the smallest).
    pub first_samples: Vec<u32>,
    pub issued_at: f64,
    /// When the rate estimate expects the result.
    pub expected_at: f64,
    /// In a walk-order store, pixel k of this job has record (first_record + k) mod volume length: an
    /// MQS job is a run of consecutive walk positions, so the scheduler knows where its results go and
    /// the store need not work it out pixel by pixel. `None`: the store maps each pixel itself.
    pub first_record: Option<u64>,
    /// Where its work lies in the walks, in a few numbers: what the work ledger writes down, so that
    /// a resumed run can hand out again exactly the work a stop cut off.
    pub origin: Origin,
}

/// A job's pixels are `pixels.len()` consecutive cells of one walk, after the first `skip` cells of a
/// run that starts at padded position `start`; for new work, where the walk stands after it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Origin {
    /// `None`: the whole volume's walk (MQS); `Some(f)`: frame f's 2-D walk (ETPF).
    pub frame: Option<u32>,
    pub start: u64,
    pub skip: u64,
    /// The rejected or lost job whose work this hands out again (`None`: new work).
    pub redo_of: Option<u64>,
    /// New work: the walk's position after it, and the steps it claimed in later passes.
    pub cursor: Option<Cursor>,
}

/// Where a walk stands (pass, position, steps taken in the pass) after a job of new work, and — for a
/// deep job — the later passes `pass + 1 .. claim_until` whose walks step over its steps
/// `claim_from .. steps` of this pass.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Cursor {
    pub pass: u64,
    pub pos: u64,
    pub steps: u64,
    pub claim_from: u64,
    pub claim_until: u64,
}

impl Job {
    pub fn samples(&self) -> u64 {
        self.pixels.len() as u64 * self.spp as u64
    }

    /// Pixel `k`'s first sample index.
    pub fn first_of(&self, k: usize) -> u32 {
        self.first_samples
            .get(k)
            .copied()
            .unwrap_or(self.first_sample)
    }
}

/// What became of a job.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Outcome {
    /// Applied to the store; arrived at `at`.
    Accepted { at: f64 },
    /// Arrived at `at` and was refused (a fault, or too late).
    Rejected { at: f64 },
    /// Never came back (lease expired, worker gone).
    Lost,
}

/// Outstanding work: cells `skip .. skip + count` of the walk run from `start` (frame `frame`'s walk
/// for ETPF), samples `first_sample .. first_sample + spp`, left by job `job`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Piece {
    pub job: u64,
    pub frame: Option<u32>,
    pub start: u64,
    pub skip: u64,
    pub count: u64,
    pub first_sample: u32,
    pub spp: u32,
}

impl Piece {
    pub fn samples(&self) -> u64 {
        self.count * self.spp as u64
    }
}

/// What a resumed run takes from the ledger.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Replayed {
    /// Work handed out and never applied, in the order its jobs were issued.
    pub pieces: Vec<Piece>,
    /// Each walk's position after the last new work from it (`None`: the volume's walk).
    pub cursors: BTreeMap<Option<u32>, Cursor>,
    /// Deep jobs' claims: (pass, steps of that pass's walk, the later passes they hold).
    pub claims: Vec<(u64, std::ops::Range<u64>, std::ops::Range<u64>)>,
    /// The highest job id the ledger names (`None`: no job yet).
    pub max_id: Option<u64>,
    /// Whole records read (a torn last one is not counted).
    pub records: u64,
}

impl Replayed {
    /// Samples outstanding.
    pub fn samples(&self) -> u64 {
        self.pieces.iter().map(Piece::samples).sum()
    }
}
