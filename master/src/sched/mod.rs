//! Schedulers: which pixels, which samples, for whom, and how many.
//!
//! - [`Mqs`] (the paper's method, `mqs.rs`): jobs are consecutive runs of the current pass's Sobol
//!   walk over the whole volume; pass k renders samples `k·spp .. (k+1)·spp` of every pixel it
//!   reaches. A lost job costs a few samples everywhere, and only those: its exact work is handed out
//!   again ahead of new work ([`Redo`]), so no pixel's sample indices get holes (no waiting, no
//!   redundancy).
//! - [`Etpf`] (`etpf.rs`): the time results are accepted for is cut into F equal slices; during slice
//!   f only frame f is rendered, split quasi-randomly by a 2-D Sobol walk, with passes repeated until
//!   the slice ends.
//! - [`Amqs`] (`amqs.rs`): MQS's walks, each pass only where the store's estimates say the error is.
//!
//! All three keep the same [`Book`] (`book.rs`): per-worker rates and job sizes ([`JobSizer`]), the
//! rejected and lost work waiting to go out again ([`Redo`]) and the job ids. They re-issue that work
//! first and never hand out a job that the rate estimate says cannot return before results stop
//! being accepted (`accept_until`: the deadline less the time the outputs take; for ETPF, the slice's
//! end).
//!
//! A fast worker (a GPU at 100 M samples/s) would swamp its connection and the master with one result
//! per sample, so MQS gives it *deep* jobs ([`JobSizer::depth`]): a run of pass p's walk with the samples
//! of passes p .. p + d. The run's walk steps are then claims in the later passes (`runs.rs`), whose
//! walks step over them, so no pixel gets a pass twice and the plane stays flat to within d passes (d
//! is capped so that the time left still holds several sweeps of the volume).

use crate::estimates::Estimates;
use crate::job::{Job, Outcome, Replayed, WorkerId};
use crate::keys::{LostWork, Method, SchedulerState};
use crate::volume::Volume;

mod amqs;
mod book;
mod etpf;
mod mqs;
mod runs;

pub use amqs::{Amqs, DEFAULT_FLOOR};
pub use book::{Book, JobSizer, JobSizing, Redo};
pub use etpf::Etpf;
pub use mqs::Mqs;

/// Where an adaptive scheduler reads the store's per-pixel error estimates from.
pub type EstimateSource = Box<dyn FnMut() -> Result<Estimates, String> + Send>;

/// What the coordinator asks of a scheduler. Times are seconds since the run's start on the run's
/// clock (wall or virtual).
pub trait Scheduler: Send {
    /// The next job for `worker` at time `now`, or `None` when nothing it could render would be back
    /// before results stop being accepted.
    fn next_job(&mut self, worker: WorkerId, now: f64) -> Option<Job>;
    /// When a worker refused a job at `now` should ask again, or `None` when the run has no more work.
    fn retry_at(&self, now: f64) -> Option<f64>;
    /// Passes started so far (MQS: of the whole volume; ETPF: summed over frames).
    fn passes(&self) -> u64;
    /// State to persist so that a resumed run never reuses a sample index.
    fn state(&self) -> SchedulerState;
    /// Takes up what the work ledger says a stopped run left: its outstanding work goes first (in
    /// the order it was issued), each walk continues where it stood, later passes keep the steps deep
    /// jobs claimed, and job ids go on after the highest issued. Called once, before the first job
    /// (and after [`Scheduler::use_walk_order`] and [`Scheduler::use_lost_work`]). An error: the
    /// ledger does not fit this run.
    fn restore(&mut self, replayed: &Replayed) -> Result<(), String>;
    /// The walk index of the run's walk-order store: a scheduler whose jobs are walk runs names their
    /// records ([`Job::first_record`]).
    fn use_walk_order(&mut self, _order: std::sync::Arc<crate::walk::WalkOrder>) {}
    /// Where the store's per-pixel error estimates come from (only an adaptive scheduler asks).
    fn use_estimates(&mut self, _source: EstimateSource) {}
    /// Whether this scheduler reads the store's estimates ([`Scheduler::use_estimates`]).
    fn wants_estimates(&self) -> bool {
        false
    }

    /// The bookkeeping every scheduler keeps alike (the methods below work on it).
    fn book(&self) -> &Book;
    fn book_mut(&mut self) -> &mut Book;

    /// Tells the scheduler what happened to a job it issued: the worker's rate learns from a result
    /// that came back, and work that was not accepted waits to go out again ([`Redo`]).
    fn on_outcome(&mut self, job: &Job, outcome: Outcome) {
        self.book_mut().finish(job, outcome);
    }
    /// The measured rate of `worker` (samples/s).
    fn worker_rate(&self, worker: WorkerId) -> f64 {
        self.book().sizer.rate(worker)
    }
    /// `worker` has left: its rate no longer counts towards the ingestion balance.
    fn forget(&mut self, worker: WorkerId) {
        self.book_mut().sizer.forget(worker);
    }
    /// `worker` reports that `samples` took it `seconds` to render (its own clock, without the round
    /// trip): the rate that decides how deep its jobs may be.
    fn observe_render(&mut self, worker: WorkerId, samples: u64, seconds: f64) {
        self.book_mut()
            .sizer
            .observe_render(worker, samples, seconds);
    }
    /// What becomes of rejected and lost work ([`LostWork`]); called before the first job and before
    /// [`Scheduler::restore`].
    fn use_lost_work(&mut self, policy: LostWork) {
        self.book_mut().set_lost_work(policy);
    }
}

/// The scheduler of `method` for `volume`, whose passes give `spp_per_pass` samples each: results are
/// accepted until `accept_until` (seconds since the start), so no job goes out that the rates say
/// would come back later; `state` is a resumed run's persisted progress.
pub fn scheduler(
    method: Method,
    volume: Volume,
    spp_per_pass: u32,
    accept_until: f64,
    sizing: JobSizing,
    state: Option<&SchedulerState>,
) -> Box<dyn Scheduler> {
    match method {
        Method::Mqs => Box::new(Mqs::new(volume, spp_per_pass, accept_until, sizing, state)),
        Method::Etpf => Box::new(Etpf::new(volume, spp_per_pass, accept_until, sizing, state)),
        Method::Amqs => Box::new(Amqs::new(volume, spp_per_pass, accept_until, sizing, state)),
    }
}
