//! Schedulers: which pixels, which samples, for whom, and how many.
//!
//! - [`Mqs`] (the paper's method): jobs are consecutive runs of the current pass's Sobol walk over the
//!   whole volume; pass k renders samples `k·spp .. (k+1)·spp` of every pixel it reaches. A lost job
//!   costs a few samples everywhere, and only those: its exact work is handed out again ahead of new
//!   work ([`Redo`]), so no pixel's sample indices get holes (no waiting, no redundancy).
//! - [`Etpf`]: the deadline is cut into F equal slices; during slice f only frame f is rendered, split
//!   quasi-randomly by a 2-D Sobol walk, with passes repeated until the slice ends.
//!
//! Both re-issue rejected and lost work first, and size jobs per worker from its measured rate ([`JobSizer`]) and never hand out a job that the rate
//! estimate says cannot return before the deadline (or, for ETPF, the slice's end).
//!
//! A fast worker (a GPU at 100 M samples/s) would swamp its connection and the master with one result
//! per sample, so MQS gives it *deep* jobs ([`JobSizer::depth`]): a run of pass p's walk with the samples
//! of passes p .. p + d. The run's walk steps are then [`Claims`] in the later passes, whose walks step
//! over them, so no pixel gets a pass twice and the plane stays flat to within d passes (d is capped so
//! that the time left still holds several sweeps of the volume).

use std::collections::{BTreeMap, HashMap};
use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::volume::{Volume, Voxel, Walker};

mod amqs;
pub use amqs::{Amqs, DEFAULT_FLOOR, EstimateSource};

pub type WorkerId = u64;

/// A unit of work: pixels (volume indices) and the sample range each of them gets.
#[derive(Clone, Debug, PartialEq)]
pub struct Job {
    pub id: u64,
    pub worker: WorkerId,
    /// Linear volume indices (see [`Volume::index`]).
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

pub trait Scheduler: Send {
    /// The next job for `worker` at time `now`, or `None` when nothing can finish before the deadline.
    fn next_job(&mut self, worker: WorkerId, now: f64) -> Option<Job>;
    /// Tells the scheduler what happened to a job it issued.
    fn on_outcome(&mut self, job: &Job, outcome: Outcome);
    /// When a worker refused a job at `now` should ask again, or `None` when the run has no more work.
    fn retry_at(&self, now: f64) -> Option<f64>;
    /// Passes started so far (MQS: of the whole volume; ETPF: summed over frames).
    fn passes(&self) -> u64;
    /// State to persist so that a resumed run never reuses a sample index.
    fn state(&self) -> SchedulerState;
    /// The measured rate of `worker` (samples/s).
    fn worker_rate(&self, worker: WorkerId) -> f64;
    /// `worker` has left: its rate no longer counts towards the ingestion balance.
    fn forget(&mut self, worker: WorkerId);
    /// The walk index of the run's walk-order store: a scheduler whose jobs are walk runs names their
    /// records ([`Job::first_record`]).
    fn use_walk_order(&mut self, _order: std::sync::Arc<crate::walk::WalkOrder>) {}
    /// Where the store's per-pixel error estimates come from (only an adaptive scheduler asks).
    fn use_estimates(&mut self, _source: EstimateSource) {}
    /// Whether this scheduler reads the store's estimates ([`Scheduler::use_estimates`]).
    fn wants_estimates(&self) -> bool {
        false
    }
    /// `worker` reports that `samples` took it `seconds` to render (its own clock, without the round
    /// trip): the rate that decides how deep its jobs may be.
    fn observe_render(&mut self, _worker: WorkerId, _samples: u64, _seconds: f64) {}
    /// Takes up what the work ledger says a stopped run left: its outstanding work goes first (in
    /// the order it was issued), each walk continues where it stood, later passes keep the steps deep
    /// jobs claimed, and job ids go on after the highest issued. Called once, before the first job
    /// (and after [`Scheduler::use_walk_order`]). An error: the ledger does not fit this run.
    fn restore(&mut self, replayed: &crate::ledger::Replayed) -> Result<(), String>;
    /// What becomes of rejected and lost work ([`LostWork`]); called before the first job and before
    /// [`Scheduler::restore`].
    fn use_lost_work(&mut self, policy: LostWork);
}

/// What a scheduler does with work whose result was rejected or never came back.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LostWork {
    /// Hand the same pixels and sample indices out again before new work ([`Redo`]): no pixel's
    /// sample indices get holes.
    #[default]
    Reissue,
    /// The paper's MQS: forget it; later passes cover its pixels, whose sample indices keep the hole.
    Discard,
}

impl LostWork {
    pub fn label(&self) -> &'static str {
        match self {
            LostWork::Reissue => "reissue",
            LostWork::Discard => "discard",
        }
    }

    pub fn parse(s: &str) -> Result<LostWork, String> {
        match s {
            "reissue" => Ok(LostWork::Reissue),
            "discard" => Ok(LostWork::Discard),
            x => Err(format!(
                "unknown lost-work policy '{x}' (reissue or discard)"
            )),
        }
    }
}

/// Persisted scheduler progress. On resume every walk restarts at a pass that was never begun, so the
/// samples of an interrupted pass are simply missing for some pixels — never counted twice.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SchedulerState {
    /// The next pass that no job has been issued from (per frame for ETPF; one entry for MQS).
    pub next_pass: Vec<u64>,
    pub next_job_id: u64,
}

/// Job sizing from measured rates.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct JobSizing {
    /// Seconds a job should take on the worker that gets it.
    pub target_seconds: f64,
    pub min_pixels: usize,
    pub max_pixels: usize,
    /// Results per second the master's ingestion can absorb; jobs grow so that all workers together
    /// stay below it (the producer–consumer balance).
    pub max_results_per_second: f64,
    /// Rate (samples/s) assumed for a worker before its first result.
    pub initial_rate: f64,
    /// Jobs must be expected back this many times their estimated duration before the deadline.
    pub safety: f64,
    /// Pixels all workers' jobs may hold together: each job is at most this over the number of
    /// measured workers. A job's pixels live in its lease, its message and its result (~28 bytes a
    /// pixel across them), so the master's memory stays bounded however many workers come: 256
    /// workers with 64 k-pixel jobs held ~470 MB in flight at worst; 2^23 pixels (256 workers: 32 k each)
    /// keeps that near 230 MB while jobs stay large enough that their count does not load the master.
    pub max_outstanding_pixels: usize,
    /// Pixel results per second one worker's connection should carry: a worker that renders faster
    /// (by its own report) gets jobs of several passes per pixel instead of more pixels per second.
    pub max_worker_results_per_second: f64,
    /// Pixel results per second the master's store should be asked to take from all workers together
    /// (bench store measures ~20 M/s on one core): jobs deepen when the workers' summed render rate
    /// would exceed it.
    pub max_pixel_results_per_second: f64,
    /// A deep job never holds more passes than the time left over this many sweeps of the volume,
    /// so the last sweeps stay fine-grained and the plane flat.
    pub min_sweeps: f64,
    /// The most passes one job may hold.
    pub max_depth: u32,
}

impl Default for JobSizing {
    fn default() -> Self {
        JobSizing {
            target_seconds: 2.0,
            min_pixels: 64,
            max_pixels: 1 << 20,
            max_results_per_second: 200.0,
            initial_rate: 50_000.0,
            safety: 1.25,
            max_outstanding_pixels: 1 << 23,
            max_worker_results_per_second: 4e6,
            max_pixel_results_per_second: 16e6,
            min_sweeps: 4.0,
            max_depth: 64,
        }
    }
}

/// Per-worker rate estimates (samples per second, exponentially weighted) and the job sizes they imply.
#[derive(Clone, Debug)]
pub struct JobSizer {
    pub sizing: JobSizing,
    /// Round-trip rates: what the master actually gets back from each worker (sizes and deadlines).
    rates: HashMap<WorkerId, f64>,
    /// Render rates the workers report (their own clock): how fast they could go (depth).
    render_rates: HashMap<WorkerId, f64>,
}

impl JobSizer {
    pub fn new(sizing: JobSizing) -> Self {
        JobSizer {
            sizing,
            rates: HashMap::new(),
            render_rates: HashMap::new(),
        }
    }

    pub fn rate(&self, worker: WorkerId) -> f64 {
        *self.rates.get(&worker).unwrap_or(&self.sizing.initial_rate)
    }

    /// Samples per second the measured workers deliver together (0 before any result).
    pub fn total_rate(&self) -> f64 {
        self.rates.values().sum()
    }

    /// Records that `samples` took `seconds` on `worker`.
    pub fn observe(&mut self, worker: WorkerId, samples: u64, seconds: f64) {
        if seconds <= 0.0 || samples == 0 {
            return;
        }
        let r = samples as f64 / seconds;
        let e = self.rates.entry(worker).or_insert(r);
        *e = 0.7 * *e + 0.3 * r;
    }

    /// Records that `worker` says it rendered `samples` in `seconds`.
    pub fn observe_render(&mut self, worker: WorkerId, samples: u64, seconds: f64) {
        if !seconds.is_finite() || seconds <= 0.0 || samples == 0 {
            return;
        }
        let r = samples as f64 / seconds;
        let e = self.render_rates.entry(worker).or_insert(r);
        *e = 0.7 * *e + 0.3 * r;
    }

    pub fn forget(&mut self, worker: WorkerId) {
        self.rates.remove(&worker);
        self.render_rates.remove(&worker);
    }

    /// Passes per job for `worker` at `now` (1 = today's one pass per job) on a volume of `len`
    /// pixels whose passes give `spp_per_pass` each. Only a render rate the worker reported counts:
    /// a round-trip rate measures the master as much as the worker, and deeper jobs would make a
    /// worker waiting on the master look faster still.
    pub fn depth(
        &self,
        worker: WorkerId,
        spp_per_pass: u32,
        now: f64,
        limit: f64,
        len: u64,
    ) -> u32 {
        let s = &self.sizing;
        let Some(&render) = self.render_rates.get(&worker) else {
            return 1;
        };
        let wire = render / s.max_worker_results_per_second;
        let ingest = self.render_rates.values().sum::<f64>() / s.max_pixel_results_per_second;
        // What the grid delivers (round trips), over what one more sweep of the volume costs.
        let delivered: f64 = self.rates.values().sum::<f64>().max(self.rate(worker));
        let sweeps_left =
            delivered * (limit - now).max(0.0) / (len.max(1) as f64 * spp_per_pass as f64);
        let plane = (sweeps_left / s.min_sweeps).floor();
        wire.max(ingest)
            .ceil()
            .min(plane)
            .min(s.max_depth as f64)
            .max(1.0) as u32
    }

    /// Pixels for a job of `spp` samples per pixel on `worker` that must be back by `limit` (seconds,
    /// absolute), or 0 when even the smallest job would be late.
    pub fn pixels_for(&self, worker: WorkerId, spp: u32, now: f64, limit: f64) -> usize {
        let s = &self.sizing;
        let rate = self.rate(worker);
        let probe = !self.rates.contains_key(&worker);
        let total_rate: f64 = self.rates.values().sum::<f64>().max(rate);
        let per_sample = 1.0 / rate;
        let wanted = (s.target_seconds * rate / spp as f64) as usize;
        // Ingestion balance: results/s = total_rate / (pixels · spp) ≤ max_results_per_second.
        let balance = (total_rate / (s.max_results_per_second * spp as f64)).ceil() as usize;
        // A worker not measured yet gets a small probe job, so a slow machine cannot overshoot the
        // deadline with a job sized for the assumed rate.
        let mut n = if probe {
            s.min_pixels
        } else {
            let share = s.max_outstanding_pixels / self.rates.len().max(1);
            wanted
                .max(balance)
                .min(share)
                .clamp(s.min_pixels, s.max_pixels)
        };
        let time_left = limit - now;
        let fit = (time_left / (s.safety * per_sample * spp as f64)).floor();
        if fit < n as f64 {
            n = fit.max(0.0) as usize;
        }
        n
    }

    pub fn expected_seconds(&self, worker: WorkerId, samples: u64) -> f64 {
        samples as f64 / self.rate(worker)
    }

    /// A job with the next id, expected back when `worker`'s rate says (new work and re-issued alike).
    fn issue(
        &self,
        next_id: &mut u64,
        worker: WorkerId,
        pixels: Vec<u64>,
        (first_sample, spp): (u32, u32),
        now: f64,
        first_record: Option<u64>,
        origin: Origin,
    ) -> Job {
        let id = *next_id;
        *next_id += 1;
        let expected = self.expected_seconds(worker, pixels.len() as u64 * spp as u64);
        Job {
            id,
            worker,
            pixels,
            first_sample,
            spp,
            first_samples: Vec::new(),
            issued_at: now,
            expected_at: now + expected,
            first_record,
            origin,
        }
    }
}

fn finish_job(sizer: &mut JobSizer, redo: &mut Redo, job: &Job, outcome: Outcome) {
    match outcome {
        Outcome::Accepted { at } | Outcome::Rejected { at } => {
            sizer.observe(job.worker, job.samples(), at - job.issued_at)
        }
        Outcome::Lost => {}
    }
    if !matches!(outcome, Outcome::Accepted { .. }) {
        redo.push(job);
    }
}

/// Work whose result was rejected or lost, handed out again — the same pixels with the same sample
/// indices — before any new work. Each pixel's accepted samples then stay the prefix 0..n of its
/// sequence, apart from work in flight or waiting here: an Owen-scrambled Sobol sequence with holes
/// punched at random loses its stratification, so a lost job would otherwise cost far more than its
/// samples. Nothing is waited for and nothing is rendered twice: a re-issued job is one more job (it
/// may be lost or rejected again, and then comes back here).
///
/// Under [`LostWork::Discard`] it keeps nothing: the work is gone, as in the paper.
#[derive(Debug, Default)]
pub struct Redo {
    queue: std::collections::VecDeque<Job>,
    policy: LostWork,
}

impl Redo {
    fn set_policy(&mut self, policy: LostWork) {
        self.policy = policy;
        if policy == LostWork::Discard {
            self.queue.clear();
        }
    }

    fn push(&mut self, job: &Job) {
        if self.policy == LostWork::Reissue && !job.pixels.is_empty() {
            self.queue.push_back(job.clone());
        }
    }

    /// Jobs waiting to be handed out again, and their samples.
    pub fn pending(&self) -> (usize, u64) {
        (self.queue.len(), self.queue.iter().map(Job::samples).sum())
    }

    /// The oldest waiting work as a new job for `worker`: as many of its pixels as `fit(spp)` says
    /// the worker can render at that many samples each, from the front (the rest stays in front). A
    /// deep job's work that no longer fits a slower worker at full depth is cut by samples as well
    /// (halving the depth until some pixels fit; the later samples of those pixels wait in front), so
    /// lost work never waits while new work goes out. `records` is the volume's length: a piece of a
    /// walk run names its records from where it starts.
    fn take(
        &mut self,
        fit: impl Fn(u32) -> usize,
        records: u64,
        sizer: &JobSizer,
        next_id: &mut u64,
        worker: WorkerId,
        now: f64,
    ) -> Option<Job> {
        let front = self.queue.front_mut()?;
        let mut spp = front.spp;
        let mut n = fit(spp);
        while n == 0 && spp > 1 {
            spp = spp.div_ceil(2);
            n = fit(spp);
        }
        if n == 0 {
            return None;
        }
        let (pixels, firsts) = if n >= front.pixels.len() {
            (
                std::mem::take(&mut front.pixels),
                std::mem::take(&mut front.first_samples),
            )
        } else {
            let rest = front.pixels.split_off(n);
            let rest_firsts = if front.first_samples.is_empty() {
                Vec::new()
            } else {
                front.first_samples.split_off(n)
            };
            (
                std::mem::replace(&mut front.pixels, rest),
                std::mem::replace(&mut front.first_samples, rest_firsts),
            )
        };
        let first_record = front.first_record;
        front.first_record = first_record.map(|r| (r + pixels.len() as u64) % records);
        let first_sample = front.first_sample;
        let skip = front.origin.skip;
        front.origin.skip += pixels.len() as u64;
        let later = (spp < front.spp).then(|| Job {
            pixels: pixels.clone(),
            first_sample: first_sample + spp,
            spp: front.spp - spp,
            first_samples: firsts.iter().map(|f| f + spp).collect(),
            first_record,
            origin: Origin {
                skip,
                ..front.origin
            },
            ..front.clone()
        });
        let origin = Origin {
            skip,
            redo_of: Some(front.id),
            cursor: None,
            ..front.origin
        };
        if front.pixels.is_empty() {
            self.queue.pop_front();
        }
        if let Some(later) = later {
            self.queue.push_front(later);
        }
        let mut job = sizer.issue(
            next_id,
            worker,
            pixels,
            (first_sample, spp),
            now,
            first_record,
            origin,
        );
        job.first_samples = firsts;
        Some(job)
    }

    /// Work a stopped run left outstanding ([`crate::ledger::Replayed::pieces`]), queued in order with
    /// its pixels rebuilt from the walks; `records` names a piece's first record where jobs do.
    fn restore(
        &mut self,
        pieces: &[crate::ledger::Piece],
        walk: impl Fn(&crate::ledger::Piece) -> Result<Vec<u64>, String>,
        records: impl Fn(u64) -> Option<u64>,
    ) -> Result<(), String> {
        // Discarded: what a stop cut off is lost work like any other.
        if self.policy == LostWork::Discard {
            return Ok(());
        }
        for p in pieces {
            let pixels = walk(p)?;
            let first_record = pixels.first().and_then(|&q| records(q));
            self.queue.push_back(Job {
                id: p.job,
                worker: 0,
                pixels,
                first_sample: p.first_sample,
                spp: p.spp,
                first_samples: Vec::new(),
                issued_at: 0.0,
                expected_at: 0.0,
                first_record,
                origin: Origin {
                    frame: p.frame,
                    start: p.start,
                    skip: p.skip,
                    redo_of: None,
                    cursor: None,
                },
            });
        }
        Ok(())
    }
}

/// The `count` pixels (mapped by `index`) after the first `skip` cells of `volume`'s walk from padded
/// position `start`, or an error when the walk has fewer (the ledger does not describe this volume).
fn walk_cells(
    volume: &Volume,
    start: u64,
    skip: u64,
    count: u64,
    index: impl Fn(Voxel) -> u64,
) -> Result<Vec<u64>, String> {
    if start >= volume.padded_len() {
        return Err(format!(
            "walk position {start} is outside this volume's walk"
        ));
    }
    let mut w = Walker::at(volume, start, 0);
    let mut out = Vec::with_capacity(count as usize);
    let mut seen = 0u64;
    while (out.len() as u64) < count {
        let Some(v) = w.next(volume) else {
            return Err(format!(
                "a run of {count} cells after {skip} from walk position {start} leaves this volume's walk"
            ));
        };
        if seen >= skip {
            out.push(index(v));
        }
        seen += 1;
    }
    Ok(out)
}

/// Up to `n` pixel-samples' worth of pixels (mapped by `index`) from the walk of pass `*pass`, and the
/// passes they cover. A job stays inside one pass, so its pixels share a sample range; when the pass is
/// spent — possibly with only padding cells left — the walk moves on to the next pass. When a fresh pass
/// starts and `n` is at least two whole passes, the job takes the whole pass `k = n / len` times over
/// (passes `p .. p + k`, samples `p·spp .. (p + k)·spp`): on a volume smaller than a worker's appetite
/// that keeps jobs large instead of one round trip per pass, and no pixel gets a pass twice.
///
/// The run never enters walk steps that `claims` holds for its pass (deep jobs took them already) and
/// stops where the next claim begins; it also returns the walk steps it covered and the padded
/// position it started at.
fn take_run(
    volume: &Volume,
    walker: &mut Walker,
    pass: &mut u64,
    n: usize,
    claims: &mut Claims,
    start: impl Fn(u64) -> Walker,
    index: impl Fn(Voxel) -> u64,
) -> (Vec<u64>, u64, u64, Range<u64>, u64) {
    let mut pixels = Vec::with_capacity(n.min(volume.len() as usize));
    let mut first = *pass;
    let mut passes = 1;
    let mut steps = 0..0;
    let mut start_pos = walker.pos;
    while pixels.is_empty() {
        claims.skip(volume, *pass, walker);
        if walker.done(volume) {
            *pass += 1;
            *walker = start(*pass);
            claims.drop_before(*pass);
            continue;
        }
        first = *pass;
        let len = volume.len() as usize;
        passes = if walker.steps == 0 && n >= 2 * len {
            let k = (n / len) as u64;
            if claims.any_in(first..first + k) {
                1
            } else {
                k
            }
        } else {
            1
        };
        let take = if passes > 1 { len } else { n };
        let end = claims.next_start(volume, first, walker.steps);
        steps.start = walker.steps;
        start_pos = walker.pos;
        while pixels.len() < take {
            match walker.next_before(volume, end) {
                Some(v) => pixels.push(index(v)),
                None => break,
            }
        }
        steps.end = walker.steps;
    }
    *pass = first + passes - 1;
    (pixels, first, passes, steps, start_pos)
}

/// Walk steps of later passes that deep jobs already took, per pass: start step → end step (steps of
/// that pass's own walk, which starts at its own offset). A pass's claims never overlap: a deep job's
/// run comes from the current pass, whose walk already stepped over every earlier claim.
#[derive(Debug, Default)]
pub struct Claims {
    by_pass: BTreeMap<u64, BTreeMap<u64, u64>>,
}

impl Claims {
    /// Steps `steps` of pass `from`'s walk are taken for `passes` as well.
    fn claim(&mut self, volume: &Volume, from: u64, steps: Range<u64>, passes: Range<u64>) {
        let p = volume.padded_len();
        let len = steps.end - steps.start;
        if len == 0 {
            return;
        }
        let pos = (volume.pass_offset(from) + steps.start) % p;
        for q in passes {
            let s = (pos + p - volume.pass_offset(q)) % p;
            let m = self.by_pass.entry(q).or_default();
            if s + len <= p {
                m.insert(s, s + len);
            } else {
                m.insert(s, p);
                m.insert(0, s + len - p);
            }
        }
    }

    /// Moves `walker` (in `pass`) past the claims it stands at.
    fn skip(&self, volume: &Volume, pass: u64, walker: &mut Walker) {
        let Some(m) = self.by_pass.get(&pass) else {
            return;
        };
        while let Some(&end) = m.get(&walker.steps) {
            let pos = (volume.pass_offset(pass) + end) % volume.padded_len();
            *walker = Walker::at(volume, pos, end);
        }
    }

    /// Where the first claim of `pass` at or after step `steps` begins (the walk's end if none).
    fn next_start(&self, volume: &Volume, pass: u64, steps: u64) -> u64 {
        self.by_pass
            .get(&pass)
            .and_then(|m| m.range(steps..).next().map(|(&s, _)| s))
            .unwrap_or(volume.padded_len())
    }

    fn drop_before(&mut self, pass: u64) {
        self.by_pass = self.by_pass.split_off(&pass);
    }

    fn any_in(&self, passes: Range<u64>) -> bool {
        self.by_pass.range(passes).next().is_some()
    }
}

/// The job for `pixels` of passes `pass .. pass + passes`, or `None` when its sample indices would not
/// fit in 32 bits.
fn make_job(
    sizer: &JobSizer,
    next_id: &mut u64,
    worker: WorkerId,
    (pixels, pass, passes): (Vec<u64>, u64, u64),
    spp_per_pass: u32,
    now: f64,
    origin: Origin,
) -> Option<Job> {
    let first_sample = u32::try_from(pass * spp_per_pass as u64).ok()?;
    let spp = u32::try_from(passes * spp_per_pass as u64).ok()?;
    first_sample.checked_add(spp)?;
    Some(sizer.issue(
        next_id,
        worker,
        pixels,
        (first_sample, spp),
        now,
        None,
        origin,
    ))
}

/// The paper's Multi-frame Quasi-random Scheduler.
#[derive(Debug)]
pub struct Mqs {
    volume: Volume,
    spp_per_pass: u32,
    deadline: f64,
    sizer: JobSizer,
    pass: u64,
    walker: Walker,
    next_job_id: u64,
    /// The first pass no job has come from yet (persisted before a pass's first job is issued).
    next_pass: u64,
    /// Set when the store keeps walk order: jobs then name their records.
    order: Option<std::sync::Arc<crate::walk::WalkOrder>>,
    /// Walk steps of later passes that deep jobs took.
    claims: Claims,
    redo: Redo,
}

impl Mqs {
    pub fn new(
        volume: Volume,
        spp_per_pass: u32,
        deadline: f64,
        sizing: JobSizing,
        state: Option<&SchedulerState>,
    ) -> Self {
        let (pass, next_job_id) = match state {
            Some(s) => (s.next_pass.first().copied().unwrap_or(0), s.next_job_id),
            None => (0, 0),
        };
        let walker = volume.walker(pass);
        Mqs {
            volume,
            spp_per_pass,
            deadline,
            sizer: JobSizer::new(sizing),
            pass,
            walker,
            next_job_id,
            next_pass: pass,
            order: None,
            claims: Claims::default(),
            redo: Redo::default(),
        }
    }

    pub fn sizer(&self) -> &JobSizer {
        &self.sizer
    }

    /// The pass jobs currently come from.
    pub fn current_pass(&self) -> u64 {
        self.pass
    }

    /// Rejected or lost work waiting to be handed out again: (jobs, samples).
    pub fn redo_pending(&self) -> (usize, u64) {
        self.redo.pending()
    }
}

impl Scheduler for Mqs {
    fn next_job(&mut self, worker: WorkerId, now: f64) -> Option<Job> {
        let depth = self.sizer.depth(
            worker,
            self.spp_per_pass,
            now,
            self.deadline,
            self.volume.len(),
        );
        if now >= self.deadline {
            return None;
        }
        let (sizer, deadline) = (&self.sizer, self.deadline);
        if let Some(job) = self.redo.take(
            |spp| sizer.pixels_for(worker, spp, now, deadline),
            self.volume.len(),
            &self.sizer,
            &mut self.next_job_id,
            worker,
            now,
        ) {
            return Some(job);
        }
        let n = self
            .sizer
            .pixels_for(worker, depth * self.spp_per_pass, now, self.deadline);
        if n == 0 {
            return None;
        }
        let volume = &self.volume;
        let (pixels, pass, mut passes, steps, start) = take_run(
            volume,
            &mut self.walker,
            &mut self.pass,
            n,
            &mut self.claims,
            |p| volume.walker(p),
            |v| volume.index(v),
        );
        let mut claim_until = pass + 1;
        if passes == 1 && depth > 1 {
            passes = depth as u64;
            claim_until = pass + passes;
            self.claims
                .claim(volume, pass, steps.clone(), pass + 1..claim_until);
        }
        let origin = Origin {
            frame: None,
            start,
            skip: 0,
            redo_of: None,
            cursor: Some(Cursor {
                pass: self.pass,
                pos: self.walker.pos,
                steps: self.walker.steps,
                claim_from: steps.start,
                claim_until,
            }),
        };
        let mut job = make_job(
            &self.sizer,
            &mut self.next_job_id,
            worker,
            (pixels, pass, passes),
            self.spp_per_pass,
            now,
            origin,
        )?;
        // take_run's pixels are consecutive cells of one pass's walk: consecutive records, wrapping
        // from the last to the first once at most, where records follow the walk. One rank names them
        // all (grouped records are one run per group: the store finds those itself).
        job.first_record = self.order.as_ref().and_then(|o| o.run_start(job.pixels[0]));
        self.next_pass = self.next_pass.max(pass + passes);
        Some(job)
    }

    fn on_outcome(&mut self, job: &Job, outcome: Outcome) {
        finish_job(&mut self.sizer, &mut self.redo, job, outcome);
    }

    fn retry_at(&self, _now: f64) -> Option<f64> {
        None
    }

    fn passes(&self) -> u64 {
        self.next_pass
    }

    fn state(&self) -> SchedulerState {
        SchedulerState {
            next_pass: vec![self.next_pass],
            next_job_id: self.next_job_id,
        }
    }

    fn worker_rate(&self, worker: WorkerId) -> f64 {
        self.sizer.rate(worker)
    }

    fn forget(&mut self, worker: WorkerId) {
        self.sizer.forget(worker);
    }

    fn use_walk_order(&mut self, order: std::sync::Arc<crate::walk::WalkOrder>) {
        self.order = Some(order);
    }

    fn observe_render(&mut self, worker: WorkerId, samples: u64, seconds: f64) {
        self.sizer.observe_render(worker, samples, seconds);
    }

    fn use_lost_work(&mut self, policy: LostWork) {
        self.redo.set_policy(policy);
    }

    fn restore(&mut self, r: &crate::ledger::Replayed) -> Result<(), String> {
        let volume = &self.volume;
        if let Some(p) = r.pieces.iter().find(|p| p.frame.is_some()) {
            return Err(format!(
                "job {} came from a frame's walk (ETPF), not MQS's",
                p.job
            ));
        }
        let order = self.order.clone();
        self.redo.restore(
            &r.pieces,
            |p| walk_cells(volume, p.start, p.skip, p.count, |v| volume.index(v)),
            |q| order.as_ref().and_then(|o| o.run_start(q)),
        )?;
        if let Some(c) = r.cursors.get(&None) {
            if c.pos >= volume.padded_len() || c.steps > volume.padded_len() {
                return Err(format!(
                    "walk position {} is outside this volume's walk",
                    c.pos
                ));
            }
            self.pass = c.pass;
            self.walker = Walker::at(volume, c.pos, c.steps);
        }
        for (pass, steps, passes) in &r.claims {
            if passes.end > self.pass {
                self.claims
                    .claim(volume, *pass, steps.clone(), passes.clone());
            }
        }
        self.claims.drop_before(self.pass);
        if r.cursors.contains_key(&None) {
            // Jobs came from the cursor's pass (a pass-deep job's later passes are in the header).
            self.next_pass = self.next_pass.max(self.pass + 1);
        }
        if let Some(m) = r.max_id {
            self.next_job_id = self.next_job_id.max(m + 1);
        }
        Ok(())
    }
}

/// The start of pass `pass` of frame `frame`'s 2-D walk: each frame's walk starts at its own offset,
/// so frames cut short by their slice have holes in different places and the spatio-temporal
/// reconstruction can borrow from a neighbouring frame (with one offset for all, every frame of a pass
/// had the same hole pattern).
fn frame_walker(frame_volume: &Volume, frame: u32, pass: u64) -> Walker {
    let p = frame_volume.padded_len();
    let shift = (frame as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03) >> 17;
    Walker::at(
        frame_volume,
        (frame_volume.pass_offset(pass) + shift) % p,
        0,
    )
}

/// Equal Time Per Frame: the deadline in F equal slices, each frame rendered only in its own.
#[derive(Debug)]
pub struct Etpf {
    volume: Volume,
    /// The 2-D walk of one frame (W×H×1).
    frame_volume: Volume,
    spp_per_pass: u32,
    deadline: f64,
    sizer: JobSizer,
    pass: Vec<u64>,
    next_pass: Vec<u64>,
    /// Each frame's walk where it stands: a frame whose slice comes again (a resumed run with a later
    /// deadline) continues its pass instead of leaving the rest of it unrendered.
    walkers: Vec<Walker>,
    next_job_id: u64,
    redo: Redo,
}

impl Etpf {
    pub fn new(
        volume: Volume,
        spp_per_pass: u32,
        deadline: f64,
        sizing: JobSizing,
        state: Option<&SchedulerState>,
    ) -> Self {
        let frame_volume = Volume::new(volume.width, volume.height, 1)
            .expect("a frame of a valid volume is valid");
        let f = volume.frames as usize;
        let (next_pass, next_job_id) = match state {
            Some(s) if s.next_pass.len() == f => (s.next_pass.clone(), s.next_job_id),
            _ => (vec![0; f], state.map_or(0, |s| s.next_job_id)),
        };
        let walkers = (0..f)
            .map(|i| frame_walker(&frame_volume, i as u32, next_pass[i]))
            .collect();
        Etpf {
            volume,
            frame_volume,
            spp_per_pass,
            deadline,
            sizer: JobSizer::new(sizing),
            pass: next_pass.clone(),
            next_pass,
            walkers,
            next_job_id,
            redo: Redo::default(),
        }
    }

    /// Rejected or lost work waiting to be handed out again: (jobs, samples).
    pub fn redo_pending(&self) -> (usize, u64) {
        self.redo.pending()
    }

    fn slice_of(&self, now: f64) -> u32 {
        let slice = self.deadline / self.volume.frames as f64;
        ((now / slice).floor().max(0.0) as u32).min(self.volume.frames - 1)
    }
}

impl Scheduler for Etpf {
    fn next_job(&mut self, worker: WorkerId, now: f64) -> Option<Job> {
        if now >= self.deadline {
            return None;
        }
        let f = self.slice_of(now);
        let slice_end = (f + 1) as f64 * self.deadline / self.volume.frames as f64;
        // Another frame's lost work too: its pixels' sample indices stay contiguous, and it costs
        // the current slice only what the loss cost that frame's.
        let (sizer, limit) = (&self.sizer, slice_end.min(self.deadline));
        if let Some(job) = self.redo.take(
            |spp| sizer.pixels_for(worker, spp, now, limit),
            self.volume.len(),
            &self.sizer,
            &mut self.next_job_id,
            worker,
            now,
        ) {
            return Some(job);
        }
        let n = self
            .sizer
            .pixels_for(worker, self.spp_per_pass, now, slice_end.min(self.deadline));
        if n == 0 {
            return None;
        }
        let fi = f as usize;
        let volume = &self.volume;
        // ETPF's jobs stay one pass deep: its slices are short, and a frame's walk is small.
        let (pixels, pass, passes, _, start) = take_run(
            &self.frame_volume,
            &mut self.walkers[fi],
            &mut self.pass[fi],
            n,
            &mut Claims::default(),
            |p| frame_walker(&self.frame_volume, f, p),
            |v| volume.index(Voxel { frame: f, ..v }),
        );
        let w = self.walkers[fi];
        let origin = Origin {
            frame: Some(f),
            start,
            skip: 0,
            redo_of: None,
            cursor: Some(Cursor {
                pass: self.pass[fi],
                pos: w.pos,
                steps: w.steps,
                claim_from: w.steps,
                claim_until: self.pass[fi] + 1,
            }),
        };
        let job = make_job(
            &self.sizer,
            &mut self.next_job_id,
            worker,
            (pixels, pass, passes),
            self.spp_per_pass,
            now,
            origin,
        )?;
        self.next_pass[fi] = self.next_pass[fi].max(self.pass[fi] + 1);
        Some(job)
    }

    fn on_outcome(&mut self, job: &Job, outcome: Outcome) {
        finish_job(&mut self.sizer, &mut self.redo, job, outcome);
    }

    fn retry_at(&self, now: f64) -> Option<f64> {
        // The next slice may have room when this one has not.
        let slice = self.deadline / self.volume.frames as f64;
        let next = ((now / slice).floor() + 1.0) * slice;
        (next < self.deadline).then_some(next)
    }

    fn passes(&self) -> u64 {
        self.next_pass.iter().sum()
    }

    fn state(&self) -> SchedulerState {
        SchedulerState {
            next_pass: self.next_pass.clone(),
            next_job_id: self.next_job_id,
        }
    }

    fn worker_rate(&self, worker: WorkerId) -> f64 {
        self.sizer.rate(worker)
    }

    fn forget(&mut self, worker: WorkerId) {
        self.sizer.forget(worker);
    }

    fn use_lost_work(&mut self, policy: LostWork) {
        self.redo.set_policy(policy);
    }

    fn restore(&mut self, r: &crate::ledger::Replayed) -> Result<(), String> {
        let (fv, volume) = (&self.frame_volume, &self.volume);
        let frames = volume.frames;
        let frame_of = |f: Option<u32>, what: &str| match f {
            Some(f) if f < frames => Ok(f),
            Some(f) => Err(format!("{what} names frame {f} of a run of {frames}")),
            None => Err(format!(
                "{what} came from the volume's walk (MQS), not a frame's"
            )),
        };
        for p in &r.pieces {
            frame_of(p.frame, &format!("job {}", p.job))?;
        }
        self.redo.restore(
            &r.pieces,
            |p| {
                let f = p.frame.expect("checked above");
                walk_cells(fv, p.start, p.skip, p.count, |v| {
                    volume.index(Voxel { frame: f, ..v })
                })
            },
            |_| None,
        )?;
        for (&f, c) in &r.cursors {
            let f = frame_of(f, "a walk position")? as usize;
            if c.pos >= fv.padded_len() || c.steps > fv.padded_len() {
                return Err(format!("walk position {} is outside a frame's walk", c.pos));
            }
            self.pass[f] = c.pass;
            self.walkers[f] = Walker::at(fv, c.pos, c.steps);
            self.next_pass[f] = self.next_pass[f].max(c.pass + 1);
        }
        if let Some(m) = r.max_id {
            self.next_job_id = self.next_job_id.max(m + 1);
        }
        Ok(())
    }
}

/// Which scheduler a run uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum Method {
    Mqs,
    Etpf,
    /// Adaptive MQS: the same walks, each pass only where the estimated error is.
    Amqs,
}

impl Method {
    pub fn label(&self) -> &'static str {
        match self {
            Method::Mqs => "mqs",
            Method::Etpf => "etpf",
            Method::Amqs => "amqs",
        }
    }

    pub fn parse(s: &str) -> Result<Method, String> {
        match s {
            "mqs" => Ok(Method::Mqs),
            "etpf" => Ok(Method::Etpf),
            "amqs" => Ok(Method::Amqs),
            m => Err(format!("unknown method '{m}' (mqs, amqs or etpf)")),
        }
    }

    pub fn scheduler(
        &self,
        volume: Volume,
        spp_per_pass: u32,
        deadline: f64,
        sizing: JobSizing,
        state: Option<&SchedulerState>,
    ) -> Box<dyn Scheduler> {
        match self {
            Method::Mqs => Box::new(Mqs::new(volume, spp_per_pass, deadline, sizing, state)),
            Method::Etpf => Box::new(Etpf::new(volume, spp_per_pass, deadline, sizing, state)),
            Method::Amqs => Box::new(Amqs::new(volume, spp_per_pass, deadline, sizing, state)),
        }
    }
}
