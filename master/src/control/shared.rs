//! What the services, the transports, the reaper and the progress reporters share: the coordinator
//! behind its lock, the store's ingestion handle, the scene being served.

use std::sync::atomic::AtomicUsize;
use std::sync::{Mutex, MutexGuard};

use gridlight_proto::v1;
use tonic::Status;

use super::coord::Coordinator;
use super::spec::{RunSpec, ScenePackage};
use super::transport::Transport;
use crate::sched::SchedulerState;
use crate::store::IngestHandle;

/// Shared by the services, the reaper and the progress reporters.
pub struct Shared {
    pub(crate) coord: Mutex<Coordinator>,
    pub(crate) ingest: IngestHandle,
    pub(crate) scene: ScenePackage,
    pub(crate) info: v1::SceneInfo,
    pub(crate) spec: RunSpec,
    /// Results accepted by the coordinator but not yet queued to the store.
    pub(crate) in_flight: AtomicUsize,
    /// How worker requests reach the coordinator: straight (real workers) or through a simulation.
    pub(crate) transport: Box<dyn Transport>,
    /// Monitors' frames of a store too large to snapshot on the ingestion thread (see
    /// [`crate::peek`]); `None` where snapshots are cheap.
    pub(crate) reader: Option<crate::peek::FrameReader>,
}

impl std::fmt::Debug for Shared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Shared").finish_non_exhaustive()
    }
}

impl Shared {
    pub(crate) fn coord(&self) -> MutexGuard<'_, Coordinator> {
        // A panic while holding the lock is a bug; keep serving what state there is.
        self.coord.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// What a registering worker is told: the session, its id, the heartbeat interval and the scene.
    pub(crate) fn register_reply(&self, c: &Coordinator, worker_id: u64) -> v1::RegisterReply {
        v1::RegisterReply {
            session: c.session(),
            worker_id,
            heartbeat_interval_ms: (c.timing().heartbeat_interval * 1000.0) as u32,
            scene: Some(self.info.clone()),
        }
    }

    /// The store's ingestion handle (snapshots for experiments and monitors).
    pub fn ingest(&self) -> IngestHandle {
        self.ingest.clone()
    }

    /// The run being served.
    pub fn spec(&self) -> &RunSpec {
        &self.spec
    }

    /// A progress report, as the monitor service streams it.
    pub fn progress(&self) -> v1::ProgressUpdate {
        let c = self.coord();
        let counters = c.counters();
        let elapsed = c.now();
        v1::ProgressUpdate {
            method: self.spec.method.label().into(),
            faults: self.spec.faults.label(),
            width: self.spec.settings.width,
            height: self.spec.settings.height,
            first_frame: self.spec.settings.frames.start,
            frames: self.spec.settings.frames.len() as u32,
            fps: self.spec.settings.fps,
            elapsed_s: elapsed,
            deadline_s: self.spec.deadline,
            time_left_s: c.time_left(),
            passes: c.passes(),
            spp_per_pass: self.spec.spp_per_pass,
            samples_accepted: counters.samples_accepted,
            samples_rejected: counters.samples_rejected,
            samples_lost: counters.samples_lost,
            frame_mean_spp: c.frame_mean_spp(),
            workers: c.workers_status(),
            finished: c.finished(),
        }
    }
}

/// A job as it goes on the wire.
pub(crate) fn wire_job(job: &crate::sched::Job, lease_ms: u32) -> v1::Job {
    v1::Job {
        job_id: job.id,
        lease_ms,
        pixels: gridlight_proto::payload::pack_indices(&job.pixels)
            .expect("volumes have at most 2^32 cells")
            .into(),
        first_sample: job.first_sample,
        spp: job.spp,
    }
}

pub(crate) fn persist_scheduler(
    ingest: &IngestHandle,
    state: SchedulerState,
) -> Result<(), Status> {
    let r = tokio::task::block_in_place(|| ingest.persist_state(move |s| s.scheduler = state));
    match r {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(Status::internal(format!(
            "cannot persist the run state: {e}"
        ))),
        Err(_) => Err(Status::unavailable("the store is closing")),
    }
}
