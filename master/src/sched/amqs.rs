//! Adaptive MQS ([`Amqs`]): the paper's fourth dimension — spend the deadline where the error is.
//!
//! The volume is walked in rounds; round r walks pass r's Sobol walk (the one MQS would), so the pixels
//! a round picks stay spread over image and frames, and a job is the picked pixels of one stretch of
//! that walk (nearby records of a walk-order store). A round gives each pixel it picks one visit of
//! `spp_per_pass` samples, going on from where that pixel's own sequence stands (`Job::first_samples`):
//! a pixel's samples are always the prefix 0..n of its sequence.
//!
//! - The floor: until every pixel has had `floor` visits handed out, a round picks only pixels below
//!   it (the first `floor` rounds are MQS passes). No pixel gets more before every pixel has the floor.
//! - Then each round picks by the gain of one more visit of pixel p, g = σ̃²/(N·(N + s)) (the drop in
//!   its mean's variance; N its samples handed out, s a visit's), with σ̃² its per-sample variance from
//!   the store ([`crate::estimates::Estimates`]) shrunk towards the median of the volume's non-zero
//!   variances by two results' weight,
//!   so a pixel whose few results happened to agree is not taken for converged. The variances are read
//!   again when the visits handed out have grown by a quarter (kept as one byte a pixel between reads;
//!   the counts the scheduler knows itself). The round takes the pixels whose gain is in the top K: a
//!   sixteenth of the volume, or more where the grid would render that in under twenty times the
//!   round's costed planning. Gains equal across pixels is the MSE-optimal allocation (n ∝ σ); the
//!   threshold falls as the gains do.
//! - Fireflies: a pixel gets at most one visit a round, however large its estimate, so one bright
//!   outlier buys visits at the rate of the highest pixels, never a share of the budget proportional
//!   to its variance.
//! - Faults: a pixel has visits outstanding in at most one job (a busy pixel is stepped over; a job
//!   that outlasts a round goes on into the next, the pixel then appearing again as a result of its
//!   own), and rejected or lost work is handed out again as it was, ahead of new work
//!   ([`super::Redo`]), as in MQS: a loss costs only its samples, and no pixel's sequence gets a hole
//!   (but for work still out at the deadline).
//! - Resume: each pixel goes on from the samples the store holds (a visit that was outstanding at the
//!   stop is planned again); the work ledger's outstanding pieces are not replayed.
//!
//! Jobs are always one pass deep: the estimate needs the number of results, which is the count over
//! `spp_per_pass` only while every result holds that many samples.

use std::sync::Arc;

use super::{Book, EstimateSource, JobSizing, Scheduler};
use crate::estimates::Estimates;
use crate::job::{Cursor, Job, Origin, Outcome, Replayed, WorkerId};
use crate::keys::SchedulerState;
use crate::volume::{Volume, Walker};

/// Visits (of `spp_per_pass` samples) every pixel gets before any pixel gets more.
pub const DEFAULT_FLOOR: u16 = 4;
/// Rounds one job may run into (a worker that takes more than a round holds).
const MAX_ROUNDS_PER_JOB: usize = 64;
/// A round visits at least the volume over this many pixels.
const ROUND_SHARE: u64 = 16;
/// The share of a round's time (on the grid) its planning may take on the master: rounds grow where
/// the grid would otherwise render them faster than the master plans them. Planning is costed, not
/// timed (a timed bound would make a virtual-clock run depend on the host): a pass over every pixel's
/// visits and variance (a table lookup and a histogram increment) plus the walk that picks, taken as
/// 5 ns a pixel on one core — an estimate, not a measurement.
const PLAN_SHARE: f64 = 0.05;
const PLAN_SECONDS_PER_PIXEL: f64 = 5e-9;
/// The store's estimates are read again once the visits handed out have grown by this factor since
/// the last read (each read is a pass over every record; the variances change slowly, the counts the
/// scheduler knows itself).
const REFRESH_GROWTH: f64 = 1.25;
/// Variances are kept per pixel in quarter octaves around the prior (one byte).
const STEPS_PER_OCTAVE: f64 = 4.0;
const VAR_MID: u8 = 128;
/// The lowest gain a histogram bin stands for (below: counted in the lowest bin).
const GAIN_MIN: i32 = -512;
/// The weight (in results) of the prior variance in each pixel's estimate.
const PRIOR_RESULTS: f64 = 2.0;
/// The prior variance is this quantile of the pixels' non-zero variances: a pixel whose few samples all
/// agreed is taken to be about as noisy as a typical noisy pixel until its samples say otherwise. Of
/// the non-zero ones: in an animation that is half sky (no variance at all) and half dim interior lit
/// by rare bright paths, the median of all is 0, and dim pixels black in their first samples would
/// never be looked at again (measured: frames of the dim corner left at 4–16 spp, 4× MQS's RMSE).
const PRIOR_QUANTILE: f64 = 0.5;
/// Defensive share: in adaptive rounds every pixel below this share of the mean visits is visited
/// whatever its estimate, so one whose estimate is wrong still converges, at worst √8 × slower in
/// RMSE than under MQS.
const DEFENSIVE_SHARE: f64 = 0.125;

/// How the current round picks.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct RoundPlan {
    /// The lowest gain the round visits, in quarter octaves (relative: comparable within a run).
    threshold: i32,
    /// Whether the round picks by gain (false: the floor's rounds, which pick only pixels below it).
    adaptive: bool,
    /// Pixels with fewer visits than this are visited whatever their gain ([`DEFENSIVE_SHARE`]).
    defensive: u16,
}

/// The adaptive Multi-frame Quasi-random Scheduler.
pub struct Amqs {
    volume: Volume,
    spp_per_pass: u32,
    /// Seconds since the start after which no result is accepted.
    accept_until: f64,
    book: Book,
    round: u64,
    walker: Walker,
    /// The first round no job has come from yet.
    next_pass: u64,
    /// Per pixel: visits handed out (accepted, in flight or waiting to be handed out again).
    visits: Vec<u16>,
    /// Per pixel, one bit: a visit is outstanding.
    busy: Vec<u64>,
    /// Pixels with fewer than `floor` visits handed out.
    below_floor: u64,
    /// Per pixel: its shrunk variance estimate in quarter octaves around the prior
    /// ([`STEPS_PER_OCTAVE`], [`VAR_MID`]), from the last read of the store's estimates.
    lvar: Vec<u8>,
    /// Per visit count v: 4·log₂(N·(N + s)) rounded, N = v·s — the gain's denominator in the same steps.
    gain_table: Vec<i32>,
    /// Visits handed out in all (the sum of `visits`), and at the last read of the estimates.
    total_visits: u64,
    read_at_visits: Option<u64>,
    plan: RoundPlan,
    source: Option<EstimateSource>,
    /// Whether `visits` must still be read from the store (a resumed run).
    load: bool,
    order: Option<Arc<crate::walk::WalkOrder>>,
}

impl std::fmt::Debug for Amqs {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Amqs")
            .field("round", &self.round)
            .field("below_floor", &self.below_floor)
            .field("plan", &self.plan)
            .finish_non_exhaustive()
    }
}

impl Amqs {
    pub fn new(
        volume: Volume,
        spp_per_pass: u32,
        accept_until: f64,
        sizing: JobSizing,
        state: Option<&SchedulerState>,
    ) -> Self {
        let (round, next_job_id) = match state {
            Some(s) => (s.next_pass.first().copied().unwrap_or(0), s.next_job_id),
            None => (0, 0),
        };
        let n = volume.len() as usize;
        Amqs {
            walker: volume.walker(round),
            spp_per_pass,
            accept_until,
            book: Book::new(sizing, next_job_id),
            round,
            next_pass: round,
            visits: vec![0; n],
            busy: vec![0; n.div_ceil(64)],
            below_floor: n as u64,
            lvar: vec![VAR_MID; n],
            gain_table: (0..=u16::MAX as u64)
                .map(|v| {
                    let n = (v.max(1) * spp_per_pass.max(1) as u64) as f64;
                    (STEPS_PER_OCTAVE * (n * (n + spp_per_pass.max(1) as f64)).log2()).round()
                        as i32
                })
                .collect(),
            total_visits: 0,
            read_at_visits: None,
            plan: RoundPlan::default(),
            source: None,
            // A run that issued nothing has nothing in its store.
            load: round > 0,
            order: None,
            volume,
        }
    }

    /// A pixel with `v` visits can have no more: its visit count or sample indices would overflow.
    fn capped(&self, v: u16) -> bool {
        v == u16::MAX || (v as u64 + 1) * self.spp_per_pass as u64 > u32::MAX as u64
    }

    fn is_busy(&self, i: usize) -> bool {
        self.busy[i / 64] >> (i % 64) & 1 == 1
    }

    fn set_busy(&mut self, i: usize, on: bool) {
        if on {
            self.busy[i / 64] |= 1 << (i % 64);
        } else {
            self.busy[i / 64] &= !(1 << (i % 64));
        }
    }

    /// A resumed run: each pixel's visits from the samples the store holds.
    fn load_visits(&mut self) {
        self.load = false;
        let Some(e) = self.fetch() else {
            return;
        };
        let s = self.spp_per_pass.max(1);
        self.below_floor = 0;
        for (v, &c) in self.visits.iter_mut().zip(&e.count) {
            *v = c.div_ceil(s).min(u16::MAX as u32) as u16;
            self.below_floor += (*v < DEFAULT_FLOOR) as u64;
            self.total_visits += *v as u64;
        }
        self.read_variances(&e);
    }

    fn fetch(&mut self) -> Option<Estimates> {
        let source = self.source.as_mut()?;
        match source() {
            Ok(e) if e.len() == self.visits.len() => Some(e),
            Ok(e) => {
                eprintln!(
                    "amqs: the store's estimates cover {} pixels, the volume {}: this round is not adaptive",
                    e.len(),
                    self.visits.len()
                );
                None
            }
            Err(e) => {
                eprintln!("amqs: no estimates from the store ({e}): this round is not adaptive");
                None
            }
        }
    }

    /// Starts the next round: its walk, and (past the floor) its threshold.
    fn start_round(&mut self) {
        self.round = self.next_pass.max(self.round + 1);
        self.walker = self.volume.walker(self.round);
        self.plan = RoundPlan::default();
        if self.below_floor > 0 {
            return;
        }
        let stale = self
            .read_at_visits
            .is_none_or(|at| self.total_visits as f64 >= at as f64 * REFRESH_GROWTH);
        if stale && let Some(e) = self.fetch() {
            self.read_variances(&e);
        }
        // Gains in quarter octaves, offset so the histogram's index is never negative.
        let mut hist: Vec<u64> = Vec::new();
        let mut eligible = 0u64;
        let mut lowest = i32::MAX;
        for (i, &v) in self.visits.iter().enumerate() {
            if self.capped(v) {
                continue;
            }
            let g = self.gain(i);
            lowest = lowest.min(g);
            let k = (g - GAIN_MIN).max(0) as usize;
            if k >= hist.len() {
                hist.resize(k + 1, 0);
            }
            hist[k] += 1;
            eligible += 1;
        }
        let rate = self.book.sizer.total_rate();
        let len = self.volume.len();
        let plan_seconds = len as f64 * PLAN_SECONDS_PER_PIXEL;
        let plan_bound = rate * plan_seconds / PLAN_SHARE / self.spp_per_pass.max(1) as f64;
        let target = (plan_bound as u64)
            .max(len.div_ceil(ROUND_SHARE))
            .min(eligible);
        let mut threshold = if lowest == i32::MAX { 0 } else { lowest };
        let mut above = 0u64;
        for k in (0..hist.len()).rev() {
            above += hist[k];
            if above >= target {
                threshold = k as i32 + GAIN_MIN;
                break;
            }
        }
        let mean_visits = self.total_visits as f64 / len.max(1) as f64;
        self.plan = RoundPlan {
            threshold,
            adaptive: true,
            defensive: ((mean_visits * DEFENSIVE_SHARE).ceil() as u16).max(DEFAULT_FLOOR),
        };
    }

    /// Pixel `i`'s gain of one more visit, in quarter octaves: its variance over N·(N + s).
    fn gain(&self, i: usize) -> i32 {
        self.lvar[i] as i32 - VAR_MID as i32 - self.gain_table[self.visits[i] as usize]
    }

    /// Each pixel's shrunk variance from the store's estimates, quantised around the prior.
    fn read_variances(&mut self, e: &Estimates) {
        self.read_at_visits = Some(self.total_visits.max(1));
        let s = self.spp_per_pass.max(1) as f64;
        let mut known: Vec<f32> = e
            .variance
            .iter()
            .copied()
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        let prior = if known.is_empty() {
            0.0
        } else {
            let q = ((known.len() - 1) as f64 * PRIOR_QUANTILE) as usize;
            *known.select_nth_unstable_by(q, f32::total_cmp).1 as f64
        };
        drop(known);
        // A volume where nothing varies (black frames) has no scale: every pixel alike.
        let scale = if prior > 0.0 { prior } else { 1.0 };
        for (l, (&c, &var)) in self.lvar.iter_mut().zip(e.count.iter().zip(&e.variance)) {
            let k = (c as f64 / s).round();
            let shrunk = if var.is_finite() {
                ((k - 1.0) * var as f64 + PRIOR_RESULTS * prior) / (k - 1.0 + PRIOR_RESULTS)
            } else {
                prior
            };
            let q = if shrunk > 0.0 {
                VAR_MID as f64 + (STEPS_PER_OCTAVE * (shrunk / scale).log2()).round()
            } else {
                0.0
            };
            *l = q.clamp(0.0, 255.0) as u8;
        }
    }

    /// Whether the round visits pixel `i` (`ours`: its outstanding visit is in the job being made).
    fn picks(&self, i: usize, ours: bool) -> bool {
        if self.is_busy(i) && !ours {
            return false;
        }
        let v = self.visits[i];
        if self.capped(v) {
            return false;
        }
        if v < DEFAULT_FLOOR {
            return true;
        }
        self.plan.adaptive
            && self.below_floor == 0
            && (v < self.plan.defensive || self.gain(i) >= self.plan.threshold)
    }

    /// Up to `n` pixel visits from where the current round's walk stands: the pixels (in walk order),
    /// the walk position the job's stretch began at, and whether they are consecutive cells of one walk.
    ///
    /// A worker that can take more than what is left of the round goes on into the next rounds in the
    /// same job (at most [`MAX_ROUNDS_PER_JOB`]): a pixel may then appear more than once, each time as
    /// a result of its own with the next samples of its sequence. Its visits stay one job's, accepted or
    /// handed out again together, so none waits on another job.
    fn take_picked(&mut self, n: usize) -> (Vec<u64>, u64, bool) {
        // A job looks at most this many cells: a round that picks few pixels does not make one job
        // walk the whole volume under the coordinator's lock.
        let max_scan = (n as u64 * 64).max(1 << 16);
        let mut pixels = Vec::with_capacity(n.min(self.volume.len() as usize));
        let mut in_job: Option<std::collections::HashSet<u64>> = None;
        let mut start = None;
        let mut scanned = 0u64;
        let mut rounds = 0;
        let mut round_picked = 0usize;
        let mut consecutive = true;
        // Until something is picked the scan goes on (a worker sent away empty would wait for a
        // retry): through the rounds, until one that picks nothing.
        while pixels.len() < n && (scanned < max_scan || pixels.is_empty()) {
            if self.walker.done(&self.volume) {
                let nothing_new = rounds > 0 && round_picked == 0;
                if nothing_new || rounds == MAX_ROUNDS_PER_JOB {
                    break;
                }
                if !pixels.is_empty() {
                    in_job.get_or_insert_with(|| pixels.iter().copied().collect());
                    consecutive = false;
                }
                self.start_round();
                rounds += 1;
                round_picked = 0;
                continue;
            }
            let pos = self.walker.pos;
            let Some(v) = self.walker.next(&self.volume) else {
                continue;
            };
            scanned += 1;
            let i = self.volume.index(v);
            let ours = in_job.as_ref().is_some_and(|s| s.contains(&i));
            if self.picks(i as usize, ours) {
                start.get_or_insert(pos);
                pixels.push(i);
                round_picked += 1;
                if let Some(s) = in_job.as_mut() {
                    s.insert(i);
                }
                // Visits are handed out as they are picked: the next round sees them.
                self.hand_out(i as usize);
            } else if !pixels.is_empty() {
                consecutive = false;
            }
        }
        (pixels, start.unwrap_or(self.walker.pos), consecutive)
    }

    /// One more visit of pixel `i` is out.
    fn hand_out(&mut self, i: usize) {
        self.visits[i] += 1;
        self.total_visits += 1;
        if self.visits[i] == DEFAULT_FLOOR {
            self.below_floor -= 1;
        }
        self.set_busy(i, true);
    }
}

impl Scheduler for Amqs {
    fn next_job(&mut self, worker: WorkerId, now: f64) -> Option<Job> {
        if now >= self.accept_until {
            return None;
        }
        if self.load {
            self.load_visits();
        }
        if let Some(job) = self
            .book
            .redo_job(worker, now, self.accept_until, self.volume.len())
        {
            return Some(job);
        }
        let s = self.spp_per_pass;
        let n = self
            .book
            .sizer
            .pixels_for(worker, s, now, self.accept_until);
        if n == 0 {
            return None;
        }
        let (pixels, start, consecutive) = self.take_picked(n);
        if pixels.is_empty() {
            return None;
        }
        // Each visit's samples: the pixel's visits before it (a pixel appears once per round it got).
        let mut seen: std::collections::HashMap<u64, u16> = std::collections::HashMap::new();
        let mut firsts = Vec::with_capacity(pixels.len());
        for &p in pixels.iter().rev() {
            let later = seen.entry(p).or_insert(0);
            *later += 1;
            let visit = self.visits[p as usize] - *later;
            firsts.push(visit as u32 * s);
        }
        firsts.reverse();
        let origin = Origin {
            frame: None,
            start,
            skip: 0,
            redo_of: None,
            cursor: Some(Cursor {
                pass: self.round,
                pos: self.walker.pos,
                steps: self.walker.steps,
                claim_from: self.walker.steps,
                claim_until: self.round + 1,
            }),
        };
        let first_record = if consecutive {
            self.order.as_ref().and_then(|o| o.run_start(pixels[0]))
        } else {
            None
        };
        let min_first = *firsts.iter().min().expect("a job has pixels");
        let uniform = firsts.iter().all(|&f| f == min_first);
        let mut job = self
            .book
            .issue(worker, pixels, (min_first, s), now, first_record, origin);
        if !uniform {
            job.first_samples = firsts;
        }
        self.next_pass = self.next_pass.max(self.round + 1);
        Some(job)
    }

    fn on_outcome(&mut self, job: &Job, outcome: Outcome) {
        if matches!(outcome, Outcome::Accepted { .. }) {
            for &p in &job.pixels {
                self.set_busy(p as usize, false);
            }
        }
        self.book.finish(job, outcome);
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
            next_job_id: self.book.next_job_id(),
        }
    }

    fn book(&self) -> &Book {
        &self.book
    }

    fn book_mut(&mut self) -> &mut Book {
        &mut self.book
    }

    fn use_walk_order(&mut self, order: Arc<crate::walk::WalkOrder>) {
        self.order = Some(order);
    }

    fn use_estimates(&mut self, source: EstimateSource) {
        self.source = Some(source);
    }

    fn wants_estimates(&self) -> bool {
        true
    }

    fn restore(&mut self, r: &Replayed) -> Result<(), String> {
        if let Some(p) = r.pieces.iter().find(|p| p.frame.is_some()) {
            return Err(format!(
                "job {} came from a frame's walk (ETPF), not AMQS's",
                p.job
            ));
        }
        // Outstanding work is planned again from the store's counts (see the module's doc).
        self.book.ids_after(r.max_id);
        self.load = true;
        Ok(())
    }
}
