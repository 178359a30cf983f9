//! The seam between the gRPC services and the coordinator: how a worker's request reaches it
//! ([`Transport`]) and what kind of grid the run is served to ([`Grid`]: its clock, whether time on
//! it is the wall's). [`Direct`] / [`RealGrid`] are real workers on the wall clock; the simulated grid
//! of the experiments ([`super::virtual_grid`]) is the other pair. The services in
//! [`super::serve`] know neither.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use gridlight_proto::v1;
use tonic::Status;

use super::coord::{Decision, Verdict, check_payload};
use super::shared::{Shared, persist_scheduler, wire_job};
use crate::clock::{Clock, WallClock};

/// A worker's requests, after the protocol and authentication checks. Calls may block (the store's
/// backpressure, a durable header): the services run them where blocking is allowed.
pub trait Transport: Send + Sync {
    fn register(
        &self,
        s: &Shared,
        name: String,
        adapter: String,
        traversal: String,
    ) -> Result<v1::RegisterReply, Status>;
    fn get_job(&self, s: &Shared, r: v1::GetJobRequest)
    -> Result<v1::get_job_reply::Reply, Status>;
    /// `Ok(false)`: the fault model rejected it.
    fn submit(&self, s: &Shared, r: v1::SubmitResultRequest) -> Result<bool, Status>;
    fn heartbeat(&self, s: &Shared, r: v1::HeartbeatRequest) -> v1::HeartbeatReply;
    fn leave(&self, s: &Shared, r: v1::LeaveRequest) -> Result<(), Status>;
    fn refuse(&self, s: &Shared, r: &v1::RefuseJobRequest) -> Result<(), Status>;
}

/// The grid a run is served to.
pub trait Grid: Send + std::fmt::Debug {
    /// The coordinator's clock; `started_ago` is how long ago the run began (a resumed one).
    fn clock(&self, started_ago: f64) -> Box<dyn Clock>;
    /// Whether this grid's time is the wall's: the outputs then take time before the deadline, and
    /// a stopped run can be resumed (its ledger and pass headers are kept durable). A simulation's
    /// outputs take no virtual time, and it is never resumed.
    fn wall_time(&self) -> bool;
    /// How requests reach the coordinator; results are taken until `accept_until`.
    fn transport(self: Box<Self>, accept_until: f64) -> Arc<dyn Transport>;
}

/// Real workers, each its own process, on the wall clock.
#[derive(Debug)]
pub struct RealGrid;

impl Grid for RealGrid {
    fn clock(&self, started_ago: f64) -> Box<dyn Clock> {
        Box::new(WallClock::started_ago(started_ago))
    }

    fn wall_time(&self) -> bool {
        true
    }

    fn transport(self: Box<Self>, _accept_until: f64) -> Arc<dyn Transport> {
        Arc::new(Direct)
    }
}

/// Each request goes to the coordinator as it is.
#[derive(Debug)]
pub struct Direct;

impl Transport for Direct {
    fn register(
        &self,
        s: &Shared,
        name: String,
        adapter: String,
        traversal: String,
    ) -> Result<v1::RegisterReply, Status> {
        let mut c = s.coord();
        if c.finished() {
            return Err(Status::unavailable("the run is over"));
        }
        let id = c.register(name, adapter, traversal);
        Ok(s.register_reply(&c, id))
    }

    fn get_job(
        &self,
        s: &Shared,
        r: v1::GetJobRequest,
    ) -> Result<v1::get_job_reply::Reply, Status> {
        use v1::get_job_reply::Reply;
        let mut c = s.coord();
        let (decision, persist) = c.get_job(r.session, r.worker_id).map_err(|e| e.status())?;
        if let Some(state) = persist {
            // Durable before the job leaves; the lock is held so no other job of the pass overtakes.
            persist_scheduler(&s.ingest, state)?;
        }
        drop(c);
        if let Decision::Job { job, .. } = &decision {
            // In the ledger before the job leaves, so before its result can be applied; outside the
            // coordinator's lock, since a full ingestion queue blocks the send (a job re-issuing this
            // one can only follow its loss, which follows this reply).
            s.ingest
                .record(crate::ledger::Entry::issue(job))
                .map_err(|_| Status::unavailable("the store is closing"))?;
        }
        Ok(match decision {
            Decision::Job { job, lease_ms } => Reply::Job(wire_job(&job, lease_ms)),
            Decision::RetryAfter(t) => Reply::RetryAfterMs((t * 1000.0).ceil() as u32),
            Decision::Stop(reason) => Reply::Stop(v1::Stop { reason }),
        })
    }

    fn submit(&self, s: &Shared, r: v1::SubmitResultRequest) -> Result<bool, Status> {
        let (n, spp) = s
            .coord()
            .precheck(r.session, r.worker_id, r.job_id)
            .map_err(|e| e.status())?;
        let nonfinite = r.work.as_ref().map_or(0, |w| w.nonfinite);
        let counts = check_payload(r.job_id, n, spp, &r.sums, &r.counts, nonfinite)
            .map_err(|e| e.status())?;
        let verdict = {
            let mut c = s.coord();
            let v = c
                .commit(
                    r.session,
                    r.worker_id,
                    r.job_id,
                    r.sums,
                    counts,
                    r.render_seconds,
                )
                .map_err(|e| e.status())?;
            if matches!(v, Verdict::Accepted(_)) {
                s.in_flight.fetch_add(1, Ordering::SeqCst);
            }
            v
        };
        match verdict {
            Verdict::Accepted(batch) => {
                // Blocks while the ingestion queue is full: backpressure on this worker only.
                let res = s.ingest.submit_packed(batch);
                s.in_flight.fetch_sub(1, Ordering::SeqCst);
                res.map_err(|_| Status::unavailable("the store is closing"))?;
                Ok(true)
            }
            Verdict::Rejected => Ok(false),
        }
    }

    fn heartbeat(&self, s: &Shared, r: v1::HeartbeatRequest) -> v1::HeartbeatReply {
        let mut c = s.coord();
        match c.heartbeat(r.session, r.worker_id) {
            Ok(stop) => v1::HeartbeatReply {
                stop,
                reregister: false,
            },
            Err(_) if c.finished() => v1::HeartbeatReply {
                stop: true,
                reregister: false,
            },
            Err(_) => v1::HeartbeatReply {
                stop: false,
                reregister: true,
            },
        }
    }

    fn leave(&self, s: &Shared, r: v1::LeaveRequest) -> Result<(), Status> {
        s.coord()
            .leave(r.session, r.worker_id)
            .map_err(|e| e.status())
    }

    fn refuse(&self, s: &Shared, r: &v1::RefuseJobRequest) -> Result<(), Status> {
        s.coord()
            .refuse(r.session, r.worker_id, r.job_id)
            .map_err(|e| e.status())
    }
}
