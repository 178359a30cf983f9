//! The coordinator: the master's decisions behind one lock, free of any networking so that every rule
//! can be tested directly. Workers register, get jobs under a lease, submit results that are checked
//! against that lease before anything touches the store, and heartbeat; the reaper turns overdue leases
//! and silent workers into lost jobs (MQS never retries them).

use std::collections::{HashMap, HashSet};

use gridlight_proto::v1;

use crate::clock::Clock;
use crate::fault::FaultInjector;
use crate::job::{Job, Outcome, WorkerId};
use crate::keys::SchedulerState;
use crate::sched::Scheduler;
use crate::store::{Counts, PackedBatch};

/// Timing rules of the control plane.
#[derive(Clone, Debug)]
pub struct Timing {
    /// How often workers heartbeat.
    pub heartbeat_interval: f64,
    /// A worker silent this long is dropped and its jobs are lost.
    pub heartbeat_timeout: f64,
    /// A lease lasts the job's expected time × `lease_factor`, and at least `lease_min` seconds.
    pub lease_factor: f64,
    pub lease_min: f64,
    /// The shortest wait a worker with nothing to do is told (seconds): polling faster only loads the
    /// master.
    pub retry_min: f64,
    /// The longest: a waiting worker asks again at least this often, so that work handed back (a
    /// lost job's, ETPF's next slice) finds it soon.
    pub retry_max: f64,
}

impl Default for Timing {
    fn default() -> Self {
        Timing {
            heartbeat_interval: 1.0,
            heartbeat_timeout: 6.0,
            lease_factor: 4.0,
            lease_min: 15.0,
            retry_min: 0.05,
            retry_max: 1.0,
        }
    }
}

/// Why a request was refused; each maps to one gRPC status code.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("session {given} is not this master's session (the master restarted): register again")]
    Session { given: u64 },
    #[error("worker {0} is not registered (dropped after missing heartbeats?): register again")]
    UnknownWorker(u64),
    #[error("job {0} is not outstanding (never issued, or already answered)")]
    UnknownJob(u64),
    #[error("job {job} is leased to another worker, not to worker {worker}")]
    NotYours { job: u64, worker: u64 },
    #[error("the lease of job {0} has expired; the job was counted as lost")]
    LeaseExpired(u64),
    #[error("the run's deadline has passed; no more results are taken")]
    RunOver,
    #[error("malformed result for job {job}: {problem}")]
    Malformed { job: u64, problem: String },
}

impl Refusal {
    pub fn status(&self) -> tonic::Status {
        let m = self.to_string();
        match self {
            Refusal::Session { .. } | Refusal::UnknownWorker(_) => {
                tonic::Status::failed_precondition(m)
            }
            Refusal::UnknownJob(_) => tonic::Status::not_found(m),
            Refusal::NotYours { .. } => tonic::Status::permission_denied(m),
            Refusal::LeaseExpired(_) | Refusal::RunOver => tonic::Status::deadline_exceeded(m),
            Refusal::Malformed { .. } => tonic::Status::invalid_argument(m),
        }
    }
}

/// What a worker asking for work gets.
#[derive(Debug, PartialEq)]
pub enum Decision {
    Job {
        job: Job,
        lease_ms: u32,
    },
    /// Ask again after this many seconds (a wire reply rounds it to whole milliseconds).
    RetryAfter(f64),
    Stop(String),
}

/// A result that passed every check: what to add to the store.
#[derive(Debug)]
pub enum Verdict {
    Accepted(PackedBatch),
    /// The fault model rejected it (counted, nothing stored).
    Rejected,
}

#[derive(Debug)]
struct Lease {
    job: Job,
    until: f64,
}

#[derive(Clone, Debug)]
struct WorkerEntry {
    name: String,
    adapter: String,
    traversal: String,
    last_seen: f64,
    jobs_done: u64,
}

/// Counters of the run so far: the one `Accounting` of the store header and `summary.json`.
pub type Counters = gridlight_frames::Accounting;

/// Copies the coordinator's counts into the store's state, all but the accepted samples: those the
/// ingestor counts as it writes them, so the header always says what the records hold.
pub fn counted_into(c: &Counters, s: &mut crate::store::RunState) {
    s.accounting = Counters {
        samples_accepted: s.accounting.samples_accepted,
        ..*c
    };
}

/// What the reaper found.
#[derive(Debug, Default)]
pub struct Reaped {
    pub lost_jobs: usize,
    pub dropped_workers: Vec<u64>,
    /// True on the call that ended the run.
    pub just_finished: bool,
}

pub struct Coordinator {
    session: u64,
    sched: Box<dyn Scheduler>,
    clock: Box<dyn Clock>,
    /// Seconds since the run's start after which no result is taken (the deadline less the time the
    /// outputs take to write).
    accept_until: f64,
    /// The run's deadline (seconds since start): the fault models' time axis.
    deadline: f64,
    faults: FaultInjector,
    timing: Timing,
    workers: HashMap<WorkerId, WorkerEntry>,
    next_worker: u64,
    leases: HashMap<u64, Lease>,
    expired: HashSet<u64>,
    persisted: SchedulerState,
    counters: Counters,
    /// Accepted samples per frame.
    frame_samples: Vec<u64>,
    frame_pixels: u64,
    finished: bool,
}

impl std::fmt::Debug for Coordinator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Coordinator")
            .field("session", &self.session)
            .field("workers", &self.workers.len())
            .field("leases", &self.leases.len())
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl Coordinator {
    /// `frame_samples` and `counters` carry what a resumed store already holds.
    pub fn new(
        session: u64,
        sched: Box<dyn Scheduler>,
        clock: Box<dyn Clock>,
        accept_until: f64,
        deadline: f64,
        faults: FaultInjector,
        timing: Timing,
        frame_pixels: u64,
        frame_samples: Vec<u64>,
        counters: Counters,
    ) -> Coordinator {
        let persisted = sched.state();
        Coordinator {
            session,
            sched,
            clock,
            accept_until,
            deadline,
            faults,
            timing,
            workers: HashMap::new(),
            next_worker: 1,
            leases: HashMap::new(),
            expired: HashSet::new(),
            persisted,
            counters,
            frame_samples,
            frame_pixels,
            finished: false,
        }
    }

    /// Whether the scheduler reads the store's error estimates (AMQS).
    pub fn wants_estimates(&self) -> bool {
        self.sched.wants_estimates()
    }

    /// Where the scheduler reads the store's error estimates from.
    pub fn use_estimates(&mut self, source: crate::sched::EstimateSource) {
        self.sched.use_estimates(source);
    }

    /// Workers that registered with this coordinator (re-registrations included).
    pub fn registrations(&self) -> u64 {
        self.next_worker - 1
    }

    pub fn session(&self) -> u64 {
        self.session
    }

    pub fn now(&self) -> f64 {
        self.clock.now()
    }

    pub fn finished(&self) -> bool {
        self.finished
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    pub fn passes(&self) -> u64 {
        self.sched.passes()
    }

    pub fn timing(&self) -> &Timing {
        &self.timing
    }

    pub fn outstanding(&self) -> usize {
        self.leases.len()
    }

    pub fn register(&mut self, name: String, adapter: String, traversal: String) -> u64 {
        let id = self.next_worker;
        self.next_worker += 1;
        let now = self.now();
        self.workers.insert(
            id,
            WorkerEntry {
                name,
                adapter,
                traversal,
                last_seen: now,
                jobs_done: 0,
            },
        );
        id
    }

    fn check_worker(&mut self, session: u64, worker: u64) -> Result<(), Refusal> {
        if session != self.session {
            return Err(Refusal::Session { given: session });
        }
        let now = self.now();
        match self.workers.get_mut(&worker) {
            Some(w) => {
                w.last_seen = now;
                Ok(())
            }
            None => Err(Refusal::UnknownWorker(worker)),
        }
    }

    /// `Ok(true)`: the run is over, stop.
    pub fn heartbeat(&mut self, session: u64, worker: u64) -> Result<bool, Refusal> {
        self.check_worker(session, worker)?;
        Ok(self.finished)
    }

    pub fn leave(&mut self, session: u64, worker: u64) -> Result<(), Refusal> {
        self.check_worker(session, worker)?;
        self.drop_worker(worker);
        Ok(())
    }

    /// The worker cannot render its job `job_id`: the lease ends now and its samples are lost, exactly
    /// as if it had expired (MQS needs no retry).
    pub fn refuse(&mut self, session: u64, worker: u64, job_id: u64) -> Result<(), Refusal> {
        self.check_worker(session, worker)?;
        self.lease_of(worker, job_id)?;
        self.lose(job_id);
        Ok(())
    }

    fn drop_worker(&mut self, worker: u64) -> usize {
        self.workers.remove(&worker);
        self.sched.forget(worker);
        let ids: Vec<u64> = self
            .leases
            .iter()
            .filter(|(_, l)| l.job.worker == worker)
            .map(|(&id, _)| id)
            .collect();
        for id in &ids {
            self.lose(*id);
        }
        ids.len()
    }

    fn lose(&mut self, id: u64) {
        if let Some(l) = self.leases.remove(&id) {
            self.counters.samples_lost += l.job.samples();
            self.counters.jobs_lost += 1;
            self.sched.on_outcome(&l.job, Outcome::Lost);
            self.expired.insert(id);
        }
    }

    /// The next job for `worker`. When the returned state is `Some`, it names a pass no job had come
    /// from before: it must be made durable before the job leaves (so a resumed run never reuses it).
    pub fn get_job(
        &mut self,
        session: u64,
        worker: u64,
    ) -> Result<(Decision, Option<SchedulerState>), Refusal> {
        self.check_worker(session, worker)?;
        let now = self.now();
        if self.finished || now >= self.accept_until {
            return Ok((Decision::Stop("the run's deadline has passed".into()), None));
        }
        let Some(job) = self.sched.next_job(worker, now) else {
            let until = self
                .sched
                .retry_at(now)
                .unwrap_or(self.accept_until)
                .min(self.accept_until);
            let wait = (until - now).clamp(self.timing.retry_min, self.timing.retry_max);
            return Ok((Decision::RetryAfter(wait), None));
        };
        let expected = job.expected_at - job.issued_at;
        let lease = (expected * self.timing.lease_factor).max(self.timing.lease_min);
        let lease_ms = (lease * 1000.0).min(u32::MAX as f64) as u32;
        let state = self.sched.state();
        let persist = (state.next_pass != self.persisted.next_pass).then(|| {
            self.persisted = state.clone();
            state
        });
        self.leases.insert(
            job.id,
            Lease {
                job: job.clone(),
                until: now + lease,
            },
        );
        Ok((Decision::Job { job, lease_ms }, persist))
    }

    /// First half of a submission (cheap, under the lock): is this result for an outstanding lease of
    /// this worker? Returns the job's pixel count and spp to check the payload against.
    pub fn precheck(
        &mut self,
        session: u64,
        worker: u64,
        job_id: u64,
    ) -> Result<(usize, u32), Refusal> {
        self.check_worker(session, worker)?;
        let l = self.lease_of(worker, job_id)?;
        Ok((l.job.pixels.len(), l.job.spp))
    }

    fn lease_of(&mut self, worker: u64, job_id: u64) -> Result<&Lease, Refusal> {
        let now = self.now();
        if self.finished || now >= self.accept_until {
            return Err(Refusal::RunOver);
        }
        let Some(l) = self.leases.get(&job_id) else {
            return Err(if self.expired.contains(&job_id) {
                Refusal::LeaseExpired(job_id)
            } else {
                Refusal::UnknownJob(job_id)
            });
        };
        if l.job.worker != worker {
            return Err(Refusal::NotYours {
                job: job_id,
                worker,
            });
        }
        if now > l.until {
            self.lose(job_id);
            return Err(Refusal::LeaseExpired(job_id));
        }
        Ok(self.leases.get(&job_id).expect("checked above"))
    }

    /// Second half (under the lock again, after [`check_payload`] passed): the lease is answered. The
    /// pixels come from the lease, never from the request, so a worker writes only its own pixels.
    pub fn commit(
        &mut self,
        session: u64,
        worker: u64,
        job_id: u64,
        sums: bytes::Bytes,
        counts: Counts,
        render_seconds: f64,
    ) -> Result<Verdict, Refusal> {
        self.check_worker(session, worker)?;
        self.lease_of(worker, job_id)?;
        let now = self.now();
        let l = self.leases.remove(&job_id).expect("lease_of checked it");
        if let Some(w) = self.workers.get_mut(&worker) {
            w.jobs_done += 1;
        }
        let samples = counts.total(l.job.pixels.len());
        let p = self.faults.model().rate(now, self.deadline);
        self.counters.rejections_expected += p;
        self.counters.rejections_variance += p * (1.0 - p);
        let rejected = self.faults.reject(now, self.deadline);
        let outcome = if rejected {
            Outcome::Rejected { at: now }
        } else {
            Outcome::Accepted { at: now }
        };
        self.sched.on_outcome(&l.job, outcome);
        // Rendered either way: the worker's own clock says how fast it is.
        self.sched
            .observe_render(worker, l.job.samples(), render_seconds);
        if rejected {
            self.counters.samples_rejected += samples;
            self.counters.jobs_rejected += 1;
            return Ok(Verdict::Rejected);
        }
        let mut l = l;
        let batch = PackedBatch {
            pixels: std::mem::take(&mut l.job.pixels),
            sums,
            counts,
            first_record: l.job.first_record,
            job: Some(job_id),
        };
        self.counters.samples_accepted += samples;
        self.counters.jobs_accepted += 1;
        let divide = FrameOf::new(self.frame_pixels);
        let frame = |p: u64| divide.frame(p);
        // One loop per count kind: the hot case (spp each) has no per-pixel branch.
        match &batch.counts {
            Counts::Each(c) => {
                for &p in &batch.pixels {
                    self.frame_samples[frame(p)] += *c as u64;
                }
            }
            Counts::PerPixel(v) => {
                for (&p, &c) in batch.pixels.iter().zip(v) {
                    self.frame_samples[frame(p)] += c as u64;
                }
            }
        }
        Ok(Verdict::Accepted(batch))
    }

    /// Drops silent workers, loses overdue leases, and ends the run at its deadline.
    pub fn reap(&mut self) -> Reaped {
        let now = self.now();
        let mut r = Reaped::default();
        let silent: Vec<u64> = self
            .workers
            .iter()
            .filter(|(_, w)| now - w.last_seen > self.timing.heartbeat_timeout)
            .map(|(&id, _)| id)
            .collect();
        for id in silent {
            r.lost_jobs += self.drop_worker(id);
            r.dropped_workers.push(id);
        }
        let overdue: Vec<u64> = self
            .leases
            .iter()
            .filter(|(_, l)| now > l.until)
            .map(|(&id, _)| id)
            .collect();
        r.lost_jobs += overdue.len();
        for id in overdue {
            self.lose(id);
        }
        if !self.finished && now >= self.accept_until {
            self.finished = true;
            r.just_finished = true;
            let ids: Vec<u64> = self.leases.keys().copied().collect();
            r.lost_jobs += ids.len();
            for id in ids {
                self.lose(id);
            }
        }
        r
    }

    pub fn scheduler_state(&self) -> SchedulerState {
        self.sched.state()
    }

    /// Seconds until no more results are taken.
    pub fn time_left(&self) -> f64 {
        (self.accept_until - self.now()).max(0.0)
    }

    pub fn workers_status(&self) -> Vec<v1::WorkerStatus> {
        let now = self.now();
        let mut v: Vec<v1::WorkerStatus> = self
            .workers
            .iter()
            .map(|(&id, w)| v1::WorkerStatus {
                id,
                name: w.name.clone(),
                adapter: w.adapter.clone(),
                rate: self.sched.worker_rate(id),
                last_seen_s_ago: now - w.last_seen,
                jobs_done: w.jobs_done,
                traversal: w.traversal.clone(),
            })
            .collect();
        v.sort_by_key(|w| w.id);
        v
    }

    /// Mean spp of every frame.
    pub fn frame_mean_spp(&self) -> Vec<f64> {
        self.frame_samples
            .iter()
            .map(|&s| s as f64 / self.frame_pixels as f64)
            .collect()
    }
}

/// The payload checks (outside the lock): lengths, finite non-negative sums, counts as assigned. A
/// pixel may have fewer samples than `spp` only for samples the renderer dropped as non-finite, and the
/// shortfall must equal the `nonfinite` it reports.
pub fn check_payload(
    job: u64,
    n: usize,
    spp: u32,
    sums: &[u8],
    counts: &[u8],
    nonfinite: u64,
) -> Result<Counts, Refusal> {
    let bad = |problem: String| Refusal::Malformed { job, problem };
    if sums.len() != n * 12 {
        return Err(bad(format!(
            "sums are {} bytes, the job's {n} pixels need {}",
            sums.len(),
            n * 12
        )));
    }
    let counts = if counts.is_empty() {
        Counts::Each(spp)
    } else {
        Counts::PerPixel(
            gridlight_proto::payload::unpack_counts(counts, n, spp).ok_or_else(|| {
                bad(format!(
                    "counts are {} bytes, the job's {n} pixels need 0 or {}",
                    counts.len(),
                    n * 4
                ))
            })?,
        )
    };
    // One branch-free pass over the raw bits (it vectorises): a finite non-negative f32 has bits below
    // +∞'s 0x7f80_0000, or is −0.
    let bad_bits = sums.chunks_exact(4).fold(false, |bad, c| {
        let b = u32::from_le_bytes(c.try_into().unwrap());
        bad | ((b >= 0x7f80_0000) & (b != 0x8000_0000))
    });
    let all_ok = !bad_bits;
    let sum = |i: usize| gridlight_proto::payload::sum_at(sums, i);
    if !all_ok {
        let i = (0..n)
            .find(|&i| !sum(i).iter().all(|v| v.is_finite() && *v >= 0.0))
            .expect("a bad value exists");
        return Err(bad(format!(
            "pixel {i}: sum {:?} is not finite and non-negative",
            sum(i)
        )));
    }
    let shortfall = match &counts {
        Counts::Each(_) => 0,
        Counts::PerPixel(v) => {
            let mut shortfall = 0u64;
            for (i, &c) in v.iter().enumerate() {
                if c > spp {
                    return Err(bad(format!(
                        "pixel {i}: {c} samples, the job assigned {spp}"
                    )));
                }
                if c == 0 && sum(i).iter().any(|v| *v != 0.0) {
                    return Err(bad(format!("pixel {i}: radiance without samples")));
                }
                shortfall += (spp - c) as u64;
            }
            shortfall
        }
    };
    if shortfall != nonfinite {
        return Err(bad(format!(
            "{shortfall} samples missing from the counts but {nonfinite} reported dropped"
        )));
    }
    Ok(counts)
}

/// frame = index / (W·H) by a multiply and a shift instead of a divide, for every pixel of every
/// accepted result (exact for 32-bit indices, which every volume has: see Volume::new).
#[derive(Clone, Copy, Debug)]
struct FrameOf {
    m: u128,
}

impl FrameOf {
    #[inline]
    fn new(frame_pixels: u64) -> FrameOf {
        FrameOf {
            m: (1u128 << 64) / frame_pixels.max(1) as u128 + 1,
        }
    }

    #[inline]
    fn frame(&self, index: u64) -> usize {
        ((self.m * index as u128) >> 64) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::FrameOf;

    /// The multiply-shift frame index equals the division for every 32-bit index edge.
    #[test]
    fn frame_by_multiplication_is_exact() {
        for d in [
            1u64,
            3,
            7,
            320 * 240,
            1024 * 768,
            65_535,
            1 << 20,
            (1 << 32) - 1,
        ] {
            let f = FrameOf::new(d);
            for p in [
                0u64,
                1,
                d - 1,
                d,
                d + 1,
                5 * d - 1,
                (1 << 32) - 1,
                (1 << 32) - d,
            ]
            .into_iter()
            .filter(|&p| p < 1 << 32)
            {
                assert_eq!(f.frame(p) as u64, p / d, "{p} / {d}");
            }
        }
    }
}
