//! The bookkeeping every scheduler keeps alike ([`Book`]): measured rates and the job sizes they
//! imply ([`JobSizer`], configured by [`JobSizing`]), the rejected and lost work waiting to go out
//! again ([`Redo`]), and the job ids.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::job::{Job, Origin, Outcome, Piece, WorkerId};
use crate::keys::LostWork;

/// What every scheduler keeps the same way. A scheduler decides *which* pixels and samples; the book
/// says how many a worker gets, what goes out again first, and under which id.
#[derive(Debug)]
pub struct Book {
    pub sizer: JobSizer,
    redo: Redo,
    next_job_id: u64,
}

impl Book {
    /// A book whose first job gets id `next_job_id` (a resumed run's go on after its last).
    pub fn new(sizing: JobSizing, next_job_id: u64) -> Book {
        Book {
            sizer: JobSizer::new(sizing),
            redo: Redo::default(),
            next_job_id,
        }
    }

    /// The id the next job gets.
    pub fn next_job_id(&self) -> u64 {
        self.next_job_id
    }

    /// Rejected or lost work waiting to be handed out again: (jobs, samples).
    pub fn redo_pending(&self) -> (usize, u64) {
        self.redo.pending()
    }

    /// The oldest waiting work, as much of it as `worker` can render and return by `limit` ([`Redo`]);
    /// `records` is the volume's length.
    pub fn redo_job(
        &mut self,
        worker: WorkerId,
        now: f64,
        limit: f64,
        records: u64,
    ) -> Option<Job> {
        let Book {
            sizer,
            redo,
            next_job_id,
        } = self;
        redo.take(
            |spp| sizer.pixels_for(worker, spp, now, limit),
            records,
            sizer,
            next_job_id,
            worker,
            now,
        )
    }

    /// A job with the next id, expected back when `worker`'s rate says.
    pub fn issue(
        &mut self,
        worker: WorkerId,
        pixels: Vec<u64>,
        samples: (u32, u32),
        now: f64,
        first_record: Option<u64>,
        origin: Origin,
    ) -> Job {
        self.sizer.issue(
            &mut self.next_job_id,
            worker,
            pixels,
            samples,
            now,
            first_record,
            origin,
        )
    }

    /// The job for `pixels` of passes `pass .. pass + passes`, or `None` when its sample indices would
    /// not fit in 32 bits.
    pub fn walk_job(
        &mut self,
        worker: WorkerId,
        (pixels, pass, passes): (Vec<u64>, u64, u64),
        spp_per_pass: u32,
        now: f64,
        origin: Origin,
    ) -> Option<Job> {
        let first_sample = u32::try_from(pass * spp_per_pass as u64).ok()?;
        let spp = u32::try_from(passes * spp_per_pass as u64).ok()?;
        first_sample.checked_add(spp)?;
        Some(self.issue(worker, pixels, (first_sample, spp), now, None, origin))
    }

    /// What became of a job: a result that came back (accepted or not) measures its worker; work that
    /// was not accepted waits to go out again.
    pub fn finish(&mut self, job: &Job, outcome: Outcome) {
        match outcome {
            Outcome::Accepted { at } | Outcome::Rejected { at } => {
                self.sizer
                    .observe(job.worker, job.samples(), at - job.issued_at)
            }
            Outcome::Lost => {}
        }
        if !matches!(outcome, Outcome::Accepted { .. }) {
            self.redo.push(job);
        }
    }

    pub fn set_lost_work(&mut self, policy: LostWork) {
        self.redo.set_policy(policy);
    }

    /// Queues the work a stopped run left ([`Redo::restore`]).
    pub fn restore_redo(
        &mut self,
        pieces: &[Piece],
        walk: impl Fn(&Piece) -> Result<Vec<u64>, String>,
        records: impl Fn(u64) -> Option<u64>,
    ) -> Result<(), String> {
        self.redo.restore(pieces, walk, records)
    }

    /// Job ids go on after `max_id`, the highest a stopped run's ledger names.
    pub fn ids_after(&mut self, max_id: Option<u64>) {
        if let Some(m) = max_id {
            self.next_job_id = self.next_job_id.max(m + 1);
        }
    }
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
    pub(super) fn issue(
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
    pub(super) fn set_policy(&mut self, policy: LostWork) {
        self.policy = policy;
        if policy == LostWork::Discard {
            self.queue.clear();
        }
    }

    pub(super) fn push(&mut self, job: &Job) {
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
    pub(super) fn take(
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

    /// Work a stopped run left outstanding ([`crate::job::Replayed::pieces`]), queued in order with
    /// its pixels rebuilt from the walks; `records` names a piece's first record where jobs do.
    pub(super) fn restore(
        &mut self,
        pieces: &[Piece],
        walk: impl Fn(&Piece) -> Result<Vec<u64>, String>,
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
