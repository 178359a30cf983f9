//! A grid simulated in virtual time: N virtual workers of given speeds, multiplexed over one real
//! worker process, driven through the same coordinator, scheduler, fault model and store as a real run.
//!
//! The real worker asks for a job; the grid runs the discrete-event simulation up to the moment the
//! next virtual worker is free, and hands that worker's job to the real process to render. When the
//! result comes back, its measured work (rays traced, from the renderer's counters) over the virtual
//! worker's speed says when it *arrives*; it waits in a queue until the simulation reaches that time,
//! and only then meets the coordinator (lease, deadline, fault draw) and the store. Events happen in
//! virtual-time order whatever the host does meanwhile, so the same seed gives the same run — the
//! same jobs, faults, spp maps and RMSE — on a noisy laptop or a quiet server.
//!
//! Only one job is rendered at a time: the next event cannot be known before the duration of the job
//! in flight is. The grid's throughput is therefore the real worker's; the simulated grid may be
//! any size.
//!
//! With a sample tape ([`gridlight_frames::tape`]) a job whose samples are all on it is not rendered
//! at all: its sums, counts and rays come off the tape — by the invariant exactly what the worker
//! would have sent — and the simulation goes on without a round trip. A job reaching past the tape's
//! depth goes to the real worker as before, so a tape of any depth gives the same run.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use gridlight_frames::tape::Tape;
use gridlight_proto::v1;
use tonic::Status;

use super::coord::{Decision, Refusal, Verdict, check_payload};
use super::shared::{Shared, wire_job};
use super::transport::{Grid, Transport};
use crate::clock::{Clock, VirtualClock};
use crate::store::{Counts, IngestHandle};

/// Called on the store at each probe time (virtual seconds), after every result that arrived
/// before it is in the store.
pub type Probe = Arc<dyn Fn(f64, &IngestHandle) + Send + Sync>;

/// The simulated grid.
#[derive(Clone)]
pub struct VirtualGridConfig {
    /// One virtual worker per entry: its speed (1 = the reference worker).
    pub speeds: Vec<f64>,
    /// Rays (closest-hit + shadow) a speed-1 worker traces per virtual second.
    pub rays_per_second: f64,
    /// Relative cost of each frame of the run (empty: all 1); a job takes its rays × the mean cost of
    /// its pixels' frames.
    pub frame_cost: Vec<f64>,
    /// Every virtual worker leaves at this time (virtual seconds) and never comes back; jobs they hold
    /// are lost when their heartbeats stop.
    pub depart_at: Option<f64>,
    /// Probe times (virtual seconds, ascending).
    pub probe_at: Vec<f64>,
    pub probe: Option<Probe>,
    /// Samples to replay instead of rendering, with the tally of what was replayed (the caller
    /// checked that the tape is this run's: its settings, size and frames).
    pub tape: Option<(Arc<Tape>, Arc<ReplayTally>)>,
}

/// Samples a simulated run took from its tape and sent to the real worker.
#[derive(Debug, Default)]
pub struct ReplayTally {
    pub replayed: AtomicU64,
    pub rendered: AtomicU64,
}

impl std::fmt::Debug for VirtualGridConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VirtualGridConfig")
            .field("speeds", &self.speeds)
            .field("rays_per_second", &self.rays_per_second)
            .field("depart_at", &self.depart_at)
            .field("probes", &self.probe_at.len())
            .field("tape", &self.tape.as_ref().map(|t| t.0.header().depth))
            .finish_non_exhaustive()
    }
}

#[derive(Debug)]
struct VWorker {
    /// Its id in the coordinator.
    id: u64,
    speed: f64,
    /// When it next asks for work (virtual seconds); meaningless while busy.
    free_at: f64,
    busy: bool,
    gone: bool,
}

#[derive(Debug)]
struct Pending {
    vw: usize,
    job_id: u64,
    sums: bytes::Bytes,
    counts: Counts,
}

/// The job the real worker is rendering.
#[derive(Debug)]
struct Rendering {
    job_id: u64,
    vw: usize,
    issued_at: f64,
    /// Mean frame cost of its pixels.
    cost: f64,
    pixels: usize,
    spp: u32,
}

/// Wall time a replaying simulation runs inside one request before the real worker asks again.
const REPLAY_SLICE: Duration = Duration::from_millis(50);

/// A job's result from the tape, as the worker would send it (packed sums, counts as the wire's
/// check makes them, rays of every sample), or `None` where a pixel's samples reach past it.
fn replay(tape: &Tape, job: &crate::job::Job) -> Option<(bytes::Bytes, Counts, u64)> {
    let mut sums = Vec::with_capacity(job.pixels.len() * 12);
    let mut counts = Vec::with_capacity(job.pixels.len());
    let mut rays = 0u64;
    for (k, &p) in job.pixels.iter().enumerate() {
        let (sum, count, r) = tape.replay(p, job.first_of(k), job.spp)?;
        for c in sum {
            sums.extend_from_slice(&c.to_le_bytes());
        }
        counts.push(count);
        rays += r;
    }
    let counts = if counts.iter().all(|&c| c == job.spp) {
        Counts::Each(job.spp)
    } else {
        Counts::PerPixel(counts)
    };
    Some((bytes::Bytes::from(sums), counts, rays))
}

/// The id the real worker process gets; the coordinator never sees it.
pub const REAL_WORKER_ID: u64 = u64::MAX - 1;

/// What one event of the simulation was.
enum Next {
    Probe(f64),
    Depart(f64),
    Arrival(f64),
    Ask(usize, f64),
    End(f64),
}

#[derive(Debug)]
pub struct VirtualGrid {
    cfg: VirtualGridConfig,
    clock: VirtualClock,
    workers: Vec<VWorker>,
    /// Results rendered but not yet arrived, by (arrival time bits, sequence): non-negative f64 bits
    /// order as the numbers do.
    pending: BTreeMap<(u64, u64), Pending>,
    seq: u64,
    rendering: Option<Rendering>,
    next_probe: usize,
    departed: bool,
    /// Seconds after which no result is taken.
    accept_until: f64,
}

impl VirtualGrid {
    pub fn new(cfg: VirtualGridConfig, clock: VirtualClock, accept_until: f64) -> VirtualGrid {
        VirtualGrid {
            cfg,
            clock,
            workers: Vec::new(),
            pending: BTreeMap::new(),
            seq: 0,
            rendering: None,
            next_probe: 0,
            departed: false,
            accept_until,
        }
    }

    /// The real worker registers: the virtual workers join the coordinator (once).
    pub fn register(
        &mut self,
        shared: &Shared,
        name: &str,
        adapter: &str,
        traversal: &str,
    ) -> Result<(), Status> {
        let mut c = shared.coord();
        if c.finished() {
            return Err(Status::unavailable("the run is over"));
        }
        if self.workers.is_empty() {
            for (i, &speed) in self.cfg.speeds.iter().enumerate() {
                let id = c.register(
                    format!("virtual-{i} ×{speed} via {name}"),
                    adapter.to_string(),
                    traversal.to_string(),
                );
                self.workers.push(VWorker {
                    id,
                    speed,
                    free_at: 0.0,
                    busy: false,
                    gone: false,
                });
            }
        }
        Ok(())
    }

    /// Moves virtual time to `t` under the coordinator's lock: the live virtual workers heartbeat, and
    /// the reaper runs (overdue leases, silent workers, the deadline).
    fn advance(&mut self, shared: &Shared, t: f64) {
        let mut c = shared.coord();
        self.clock.advance_to(t);
        let session = c.session();
        for w in self.workers.iter().filter(|w| !w.gone) {
            let _ = c.heartbeat(session, w.id);
        }
        c.reap();
    }

    fn next_event(&self) -> Next {
        let mut best = Next::End(self.accept_until);
        let mut at = self.accept_until;
        // Ties go to the earlier kind in this order: probes see the state before anything at their
        // time, workers leave before they would ask, results arrive before new jobs leave.
        // (A probe at the deadline itself is taken at the run's deadline as the store rounds it.)
        if let Some(t) = self.cfg.probe_at.get(self.next_probe).map(|&t| t.min(at))
            && t <= at
        {
            at = t;
            best = Next::Probe(t);
        }
        if let Some(t) = self.cfg.depart_at.filter(|_| !self.departed)
            && t < at
        {
            at = t;
            best = Next::Depart(t);
        }
        if let Some((&(bits, _), _)) = self.pending.first_key_value() {
            let t = f64::from_bits(bits);
            if t < at {
                at = t;
                best = Next::Arrival(t);
            }
        }
        for (i, w) in self.workers.iter().enumerate() {
            if !w.busy && !w.gone && w.free_at < at {
                at = w.free_at;
                best = Next::Ask(i, w.free_at);
            }
        }
        best
    }

    /// Runs the simulation until a virtual worker gets a job (returned for the real worker to render)
    /// or the run ends.
    pub fn get_job(&mut self, shared: &Shared) -> Result<v1::get_job_reply::Reply, Status> {
        use v1::get_job_reply::Reply;
        if let Some(r) = self.rendering.take() {
            // The real worker asks again without answering (it skipped the job): the virtual worker
            // is free again; the lease runs out and the job is lost, as on a real grid.
            self.workers[r.vw].busy = false;
            self.workers[r.vw].free_at = r.issued_at;
        }
        if self.workers.is_empty() {
            return Err(Status::failed_precondition("register first"));
        }
        // Replaying, the simulation could run to the deadline inside this one request: it hands the
        // real worker a "now" now and then, so that no request holds a server thread for long.
        let started = Instant::now();
        loop {
            if started.elapsed() > REPLAY_SLICE {
                return Ok(Reply::RetryAfterMs(0));
            }
            match self.next_event() {
                Next::End(t) => {
                    self.advance(shared, t);
                    self.pending.clear();
                    return Ok(Reply::Stop(v1::Stop {
                        reason: "the run's deadline has passed".into(),
                    }));
                }
                Next::Probe(t) => {
                    // The probe reads the store before the clock reaches t: at the last probe, t is
                    // the deadline, where advancing ends the run and the server closes the store —
                    // a probe still reading then lost its snapshot (now and then: a race).
                    if let Some(p) = &self.cfg.probe {
                        p(t, &shared.ingest);
                    }
                    self.next_probe += 1;
                    self.advance(shared, t);
                }
                Next::Depart(t) => {
                    self.advance(shared, t);
                    self.departed = true;
                    for w in &mut self.workers {
                        w.gone = true;
                    }
                    // What they were rendering never arrives.
                    self.pending.clear();
                }
                Next::Arrival(t) => {
                    self.advance(shared, t);
                    let (_, p) = self.pending.pop_first().expect("peeked");
                    let w = &mut self.workers[p.vw];
                    w.busy = false;
                    w.free_at = t;
                    let id = w.id;
                    let verdict = {
                        let mut c = shared.coord();
                        let session = c.session();
                        // Virtual workers report no render time: their jobs stay one pass deep, as
                        // the experiments were always measured.
                        c.commit(session, id, p.job_id, p.sums, p.counts, 0.0)
                    };
                    // A refusal here (lease expired, run over) is the coordinator's to count: the
                    // job is lost, as a late result on a real grid.
                    if let Ok(Verdict::Accepted(batch)) = verdict {
                        shared
                            .ingest
                            .submit_packed(batch)
                            .map_err(|_| Status::unavailable("the store is closing"))?;
                    }
                }
                Next::Ask(i, t) => {
                    self.advance(shared, t);
                    let (decision, persist) = {
                        let mut c = shared.coord();
                        let session = c.session();
                        c.get_job(session, self.workers[i].id)
                            .map_err(|e| e.status())?
                    };
                    // A simulated run is never resumed: the new pass needs no durable header (a
                    // flush per pass would make the small volumes of experiments crawl).
                    if let Some(state) = persist {
                        shared
                            .ingest
                            .update_state(move |s| s.scheduler = state)
                            .map_err(|_| Status::unavailable("the store is closing"))?;
                    }
                    match decision {
                        Decision::Job { job, lease_ms } => {
                            let frame_pixels = shared.spec.settings.width as u64
                                * shared.spec.settings.height as u64;
                            let cost = if self.cfg.frame_cost.is_empty() {
                                1.0
                            } else {
                                job.pixels
                                    .iter()
                                    .map(|&p| self.cfg.frame_cost[(p / frame_pixels) as usize])
                                    .sum::<f64>()
                                    / job.pixels.len().max(1) as f64
                            };
                            self.workers[i].busy = true;
                            if let Some((tape, tally)) = &self.cfg.tape
                                && let Some((sums, counts, rays)) = replay(tape, &job)
                            {
                                tally.replayed.fetch_add(job.samples(), Ordering::Relaxed);
                                let duration = rays as f64 * cost
                                    / (self.cfg.rays_per_second * self.workers[i].speed);
                                self.arrive(i, job.id, t, duration, sums, counts);
                                continue;
                            }
                            if let Some((_, tally)) = &self.cfg.tape {
                                tally.rendered.fetch_add(job.samples(), Ordering::Relaxed);
                            }
                            self.rendering = Some(Rendering {
                                job_id: job.id,
                                vw: i,
                                issued_at: t,
                                cost,
                                pixels: job.pixels.len(),
                                spp: job.spp,
                            });
                            return Ok(Reply::Job(wire_job(&job, lease_ms)));
                        }
                        Decision::RetryAfter(wait) => {
                            // Never zero: time must move for the simulation to progress.
                            self.workers[i].free_at = t + wait.max(1e-9);
                        }
                        Decision::Stop(_) => self.workers[i].gone = true,
                    }
                }
            }
        }
    }

    /// The real worker's result: checked now, queued to arrive when its virtual worker would finish.
    /// The real worker could not render the job: its virtual worker is free again and the lease runs
    /// out (lost), as for a malformed result.
    pub fn refuse(&mut self, job_id: u64) -> Result<(), Status> {
        let Some(job) = self.rendering.take_if(|j| j.job_id == job_id) else {
            return Err(Status::not_found(format!(
                "job {job_id} is not the job being rendered"
            )));
        };
        let w = &mut self.workers[job.vw];
        w.busy = false;
        w.free_at = job.issued_at;
        Ok(())
    }

    pub fn submit(&mut self, r: v1::SubmitResultRequest) -> Result<(), Status> {
        let Some(job) = self.rendering.take_if(|j| j.job_id == r.job_id) else {
            return Err(Status::not_found(format!(
                "job {} is not the job being rendered",
                r.job_id
            )));
        };
        let work = r.work.unwrap_or_default();
        let counts = match check_payload(
            r.job_id,
            job.pixels,
            job.spp,
            &r.sums,
            &r.counts,
            work.nonfinite,
        ) {
            Ok(c) => c,
            Err(e) => {
                // Refused: the virtual worker is free again and its lease runs out (lost).
                let w = &mut self.workers[job.vw];
                w.busy = false;
                w.free_at = job.issued_at;
                return Err(e.status());
            }
        };
        let w = &self.workers[job.vw];
        let rays = (work.rays + work.shadow_rays) as f64;
        let duration = rays * job.cost / (self.cfg.rays_per_second * w.speed);
        self.arrive(job.vw, job.job_id, job.issued_at, duration, r.sums, counts);
        Ok(())
    }

    /// Queues virtual worker `vw`'s result of `job_id`, issued at `issued_at` and `duration` long.
    fn arrive(
        &mut self,
        vw: usize,
        job_id: u64,
        issued_at: f64,
        duration: f64,
        sums: bytes::Bytes,
        counts: Counts,
    ) {
        let arrival = issued_at + duration.max(1e-9);
        self.seq += 1;
        self.pending.insert(
            (arrival.to_bits(), self.seq),
            Pending {
                vw,
                job_id,
                sums,
                counts,
            },
        );
    }

    /// Virtual seconds now.
    pub fn now(&self) -> f64 {
        self.clock.now()
    }
}

/// The simulated grid as the server sees it ([`Grid`]): a virtual clock, and requests that go
/// through the simulation ([`Simulated`]).
#[derive(Debug)]
pub struct SimulatedGrid {
    cfg: VirtualGridConfig,
    clock: VirtualClock,
}

impl SimulatedGrid {
    pub fn new(cfg: VirtualGridConfig) -> SimulatedGrid {
        SimulatedGrid {
            cfg,
            clock: VirtualClock::new(),
        }
    }
}

impl Grid for SimulatedGrid {
    fn clock(&self, _started_ago: f64) -> Box<dyn Clock> {
        Box::new(self.clock.clone())
    }

    fn wall_time(&self) -> bool {
        false
    }

    fn transport(self: Box<Self>, accept_until: f64) -> Arc<dyn Transport> {
        Arc::new(Simulated(Mutex::new(VirtualGrid::new(
            self.cfg,
            self.clock,
            accept_until,
        ))))
    }
}

/// The one real worker process's requests, through the simulation.
#[derive(Debug)]
pub struct Simulated(Mutex<VirtualGrid>);

impl Simulated {
    fn grid(&self) -> MutexGuard<'_, VirtualGrid> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Is this the real worker of this session?
    fn check_real(s: &Shared, session: u64, worker: u64) -> Result<(), Status> {
        let c = s.coord();
        if session != c.session() {
            return Err(Refusal::Session { given: session }.status());
        }
        if worker != REAL_WORKER_ID {
            return Err(Refusal::UnknownWorker(worker).status());
        }
        Ok(())
    }
}

impl Transport for Simulated {
    fn register(
        &self,
        s: &Shared,
        name: String,
        adapter: String,
        traversal: String,
    ) -> Result<v1::RegisterReply, Status> {
        self.grid().register(s, &name, &adapter, &traversal)?;
        Ok(s.register_reply(&s.coord(), REAL_WORKER_ID))
    }

    fn get_job(
        &self,
        s: &Shared,
        r: v1::GetJobRequest,
    ) -> Result<v1::get_job_reply::Reply, Status> {
        Self::check_real(s, r.session, r.worker_id)?;
        self.grid().get_job(s)
    }

    fn submit(&self, s: &Shared, r: v1::SubmitResultRequest) -> Result<bool, Status> {
        Self::check_real(s, r.session, r.worker_id)?;
        // Queued to arrive in virtual time: the coordinator's verdict comes later, so the real
        // process always hears "accepted".
        self.grid().submit(r)?;
        Ok(true)
    }

    fn heartbeat(&self, s: &Shared, r: v1::HeartbeatRequest) -> v1::HeartbeatReply {
        // The virtual workers' heartbeats are simulated; the real process only hears "stop".
        let c = s.coord();
        v1::HeartbeatReply {
            stop: c.finished(),
            reregister: r.session != c.session(),
        }
    }

    fn leave(&self, _s: &Shared, _r: v1::LeaveRequest) -> Result<(), Status> {
        Ok(())
    }

    fn refuse(&self, s: &Shared, r: &v1::RefuseJobRequest) -> Result<(), Status> {
        Self::check_real(s, r.session, r.worker_id)?;
        self.grid().refuse(r.job_id)
    }
}
