//! What the services, the transports, the reaper and the progress reporters share: the coordinator
//! behind its lock, the store's ingestion handle, the scene being served.

use std::sync::atomic::AtomicUsize;
use std::sync::{Mutex, MutexGuard};

use gridlight_proto::v1;
use tonic::Status;

use super::coord::Coordinator;
use super::spec::{RunSpec, ScenePackage};
use crate::job::Job;
use crate::keys::SchedulerState;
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
    /// Monitors' frames of a store too large to snapshot on the ingestion thread (see
    /// [`crate::peek`]); `None` where snapshots are cheap.
    pub(crate) reader: Option<crate::peek::FrameReader>,
    /// The last sampling-error estimate for progress reports: when, and (estimated, predicted) RMSE.
    pub(crate) quality: Mutex<Option<(std::time::Instant, (f64, f64))>>,
}

/// Progress reports estimate the sampling error at most this often (each estimate reads every record).
const QUALITY_EVERY: std::time::Duration = std::time::Duration::from_secs(2);
/// Nor for volumes larger than this (pixels): a scan of every record per report would cost too much.
const QUALITY_MAX_PIXELS: u64 = 1 << 24;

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

    /// The animation's estimated sampling error (RMSE of the pixel means' luminance) now and at the
    /// deadline if samples keep coming at the rate they have, from the store's estimates (refreshed at
    /// most every [`QUALITY_EVERY`]); zeros where not known.
    fn quality(&self, elapsed: f64, time_left: f64, accepted: u64) -> (f64, f64) {
        let s = &self.spec.settings;
        let pixels = s.width as u64 * s.height as u64 * s.frames.len() as u64;
        if pixels > QUALITY_MAX_PIXELS {
            return (0.0, 0.0);
        }
        let mut q = self.quality.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((at, v)) = *q
            && at.elapsed() < QUALITY_EVERY
        {
            return v;
        }
        let per_result = self.spec.spp_per_pass;
        let v = match blocking(|| self.ingest.mean_error_sq(per_result)) {
            Ok(e) => match e {
                Some(mse) if accepted > 0 && elapsed > 0.0 => {
                    let rate = accepted as f64 / elapsed;
                    let later = accepted as f64 + rate * time_left.max(0.0);
                    (mse.sqrt(), (mse * accepted as f64 / later).sqrt())
                }
                Some(mse) => (mse.sqrt(), 0.0),
                None => (0.0, 0.0),
            },
            Err(_) => (0.0, 0.0),
        };
        *q = Some((std::time::Instant::now(), v));
        v
    }

    /// A progress report, as the monitor service streams it.
    pub fn progress(&self) -> v1::ProgressUpdate {
        let (counters, elapsed, time_left) = {
            let c = self.coord();
            (c.counters(), c.now(), c.time_left())
        };
        let (estimated_rmse, predicted_rmse) =
            self.quality(elapsed, time_left, counters.samples_accepted);
        let c = self.coord();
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
            estimated_rmse,
            predicted_rmse,
        }
    }
}

/// Runs `f`, which waits on another thread, without stalling the async runtime's other tasks where
/// it runs on one (a multi-threaded runtime lends this thread's tasks to the others meanwhile).
pub(crate) fn blocking<T>(f: impl FnOnce() -> T) -> T {
    match tokio::runtime::Handle::try_current() {
        Ok(h) if h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread => {
            tokio::task::block_in_place(f)
        }
        _ => f(),
    }
}

/// A job as it goes on the wire.
pub(crate) fn wire_job(job: &Job, lease_ms: u32) -> v1::Job {
    v1::Job {
        job_id: job.id,
        lease_ms,
        pixels: gridlight_proto::payload::pack_indices(&job.pixels)
            .expect("volumes have at most 2^32 cells")
            .into(),
        first_sample: job.first_sample,
        spp: job.spp,
        first_samples: gridlight_proto::payload::pack_u32s(&job.first_samples).into(),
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
