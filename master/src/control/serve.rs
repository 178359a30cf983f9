//! `gridlight-master serve`: the gRPC services over the coordinator, the store behind its ingestion
//! thread, and the run's life: start or resume, hand out work until the deadline, write the outputs.

use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use gridlight_proto::auth::Token;
use gridlight_proto::v1::{self, monitor_server, worker_server};
use gridlight_proto::{MAX_CHUNK, MAX_JOB_PIXELS, MAX_MESSAGE_BYTES, PROTOCOL_VERSION};
use tokio::net::TcpListener;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use super::coord::{Coordinator, Counters, Timing, counted_into};
use super::frame::frame_image;
pub use super::shared::Shared;
use super::spec::{RunSpec, ScenePackage};
use super::transport::{Grid, Transport};
use crate::fault::FaultInjector;
use crate::keys::Reconstruction;
use crate::ledger::Ledger;
use crate::run::{RunFacts, write_outputs};
use crate::sched::{JobSizing, Scheduler};
use crate::store::{Ingestor, RunState, Store};
use crate::volume::Volume;
use gridlight_frames::Summary;

/// The store's file name inside the output folder.
pub const STORE_FILE: &str = "run.store";
/// The work ledger beside the store ([`crate::ledger`]).
pub const LEDGER_FILE: &str = "run.ledger";

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Spec(#[from] super::spec::SpecError),
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    #[error(transparent)]
    Output(#[from] crate::run::OutputError),
    /// The outputs could not be written; the results are safe in the closed store.
    #[error(
        "{source}\nthe results are kept in {}: once the problem is fixed, `gridlight-master serve --resume --out {}` writes the outputs from them",
        out.display(),
        out.display()
    )]
    OutputsFailed {
        source: crate::run::OutputError,
        out: PathBuf,
    },
    #[error("{0}")]
    Other(String),
}

/// TLS material (PEM).
#[derive(Clone, Debug)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// How to serve a run.
#[derive(Debug)]
pub struct ServeConfig {
    /// For a new run; on resume only the deadline (extension) is used from it.
    pub spec: RunSpec,
    pub resume: bool,
    pub out: PathBuf,
    pub token: Token,
    pub tls: Option<TlsFiles>,
    pub timing: Timing,
    pub sizing: JobSizing,
    /// How long after the outputs are written the master keeps telling workers to stop.
    pub linger: Duration,
    /// The grid the run is served to: real workers in wall-clock time
    /// ([`super::transport::RealGrid`]), or the experiments' simulated grid in virtual time, served
    /// to one real worker process (built by the caller: this file knows only [`Grid`]).
    pub grid: Box<dyn Grid>,
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

/// The worker service: each request, after the protocol checks, goes through the run's transport.
#[derive(Clone)]
struct WorkerSvc {
    shared: Arc<Shared>,
    transport: Arc<dyn Transport>,
}

type Res<T> = Result<Response<T>, Status>;

#[tonic::async_trait]
impl worker_server::Worker for WorkerSvc {
    async fn register(&self, req: Request<v1::RegisterRequest>) -> Res<v1::RegisterReply> {
        let r = req.into_inner();
        // UNIMPLEMENTED, not FAILED_PRECONDITION: workers re-register at once on the latter, so an old
        // worker would hammer the master; on this code an old one backs off and a current one exits.
        if r.protocol != PROTOCOL_VERSION {
            return Err(Status::unimplemented(format!(
                "worker speaks protocol {}, this master {PROTOCOL_VERSION}: update the worker",
                r.protocol
            )));
        }
        let clip = |s: String| s.chars().take(200).collect::<String>();
        let reply = tokio::task::block_in_place(|| {
            self.transport.register(
                &self.shared,
                clip(r.name),
                clip(r.adapter),
                clip(r.traversal),
            )
        })?;
        Ok(Response::new(reply))
    }

    async fn fetch_scene(&self, req: Request<v1::FetchSceneRequest>) -> Res<v1::SceneChunk> {
        let r = req.into_inner();
        let pkg = &self.shared.scene;
        if r.bundle_sha256 != pkg.sha256 {
            return Err(Status::not_found(format!(
                "this master serves scene {}, not {}",
                pkg.sha256, r.bundle_sha256
            )));
        }
        let len = pkg.bytes.len() as u64;
        if r.offset > len || r.length > MAX_CHUNK {
            return Err(Status::out_of_range(format!(
                "chunk {}+{} outside the {len}-byte bundle (chunks of at most {MAX_CHUNK})",
                r.offset, r.length
            )));
        }
        let end = (r.offset + r.length as u64).min(len) as usize;
        Ok(Response::new(v1::SceneChunk {
            data: bytes::Bytes::copy_from_slice(&pkg.bytes[r.offset as usize..end]),
        }))
    }

    async fn get_job(&self, req: Request<v1::GetJobRequest>) -> Res<v1::GetJobReply> {
        let r = req.into_inner();
        let reply = tokio::task::block_in_place(|| self.transport.get_job(&self.shared, r))?;
        Ok(Response::new(v1::GetJobReply { reply: Some(reply) }))
    }

    async fn submit_result(
        &self,
        req: Request<v1::SubmitResultRequest>,
    ) -> Res<v1::SubmitResultReply> {
        let r = req.into_inner();
        let accepted = tokio::task::block_in_place(|| self.transport.submit(&self.shared, r))?;
        Ok(Response::new(v1::SubmitResultReply { accepted }))
    }

    async fn heartbeat(&self, req: Request<v1::HeartbeatRequest>) -> Res<v1::HeartbeatReply> {
        let r = req.into_inner();
        Ok(Response::new(self.transport.heartbeat(&self.shared, r)))
    }

    async fn leave(&self, req: Request<v1::LeaveRequest>) -> Res<v1::LeaveReply> {
        let r = req.into_inner();
        self.transport.leave(&self.shared, r)?;
        Ok(Response::new(v1::LeaveReply {}))
    }

    async fn refuse_job(&self, req: Request<v1::RefuseJobRequest>) -> Res<v1::RefuseJobReply> {
        let r = req.into_inner();
        // The reason is the worker's words: kept short and on one line in the log.
        let reason: String = r
            .reason
            .chars()
            .take(1024)
            .map(|c| if c.is_control() { ' ' } else { c })
            .collect();
        self.transport.refuse(&self.shared, &r)?;
        eprintln!(
            "worker {} could not render job {} (its samples are lost): {reason}",
            r.worker_id, r.job_id
        );
        Ok(Response::new(v1::RefuseJobReply {}))
    }
}

/// The run's work ledger: a new one for a new run; on resume the old one, whose outstanding work,
/// walk positions and claims the scheduler takes up. A store from before ledgers resumes as it
/// did (at a fresh pass) with a new ledger; a damaged one is refused — resuming past it could count
/// work twice.
fn open_ledger(
    out: &Path,
    resume: bool,
    sched: &mut dyn crate::sched::Scheduler,
) -> Result<Ledger, ServeError> {
    let path = out.join(LEDGER_FILE);
    let refuse = |e: String| {
        ServeError::Other(format!(
            "{e}
move {} aside to resume without it: work that was in flight when the run stopped is then not handed out again (a hole in those pixels' sample sequences, nothing counted twice)",
            path.display()
        ))
    };
    if !resume {
        return Ledger::create(&path).map_err(|e| ServeError::Other(e.to_string()));
    }
    match Ledger::resume(&path) {
        Ok(Some((ledger, replayed))) => {
            sched
                .restore(&replayed)
                .map_err(|e| refuse(format!("{}: does not fit this run: {e}", path.display())))?;
            if !replayed.pieces.is_empty() && sched.wants_estimates() {
                eprintln!(
                    "resume: {} samples of work the run left outstanding ({} pieces): AMQS plans those pixels again from the samples the store holds",
                    replayed.samples(),
                    replayed.pieces.len()
                );
            } else if !replayed.pieces.is_empty() {
                eprintln!(
                    "resume: {} samples of work the run left outstanding ({} pieces) go out first",
                    replayed.samples(),
                    replayed.pieces.len()
                );
            }
            Ok(ledger)
        }
        Ok(None) => {
            eprintln!(
                "resume: {} has no work ledger (a run of an earlier version): it goes on at a fresh pass",
                out.display()
            );
            Ledger::create(&path).map_err(|e| ServeError::Other(e.to_string()))
        }
        Err(e @ crate::ledger::LedgerError::Io { .. }) => Err(ServeError::Other(e.to_string())),
        Err(e) => Err(refuse(e.to_string())),
    }
}

#[derive(Clone, Debug)]
struct MonitorSvc(Arc<Shared>);

#[tonic::async_trait]
impl monitor_server::Monitor for MonitorSvc {
    type ProgressStream = Pin<Box<dyn Stream<Item = Result<v1::ProgressUpdate, Status>> + Send>>;

    async fn progress(&self, req: Request<v1::ProgressRequest>) -> Res<Self::ProgressStream> {
        let every = Duration::from_millis(req.into_inner().interval_ms.clamp(50, 10_000) as u64);
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        let shared = self.0.clone();
        tokio::spawn(async move {
            loop {
                let p = shared.progress();
                let last = p.finished;
                if tx.send(Ok(p)).await.is_err() || last {
                    break;
                }
                tokio::time::sleep(every).await;
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }

    async fn get_frame(&self, req: Request<v1::FrameRequest>) -> Res<v1::FrameImage> {
        let r = req.into_inner();
        let spec = &self.0.spec;
        if !spec.settings.frames.contains(&r.frame) {
            return Err(Status::out_of_range(format!(
                "frame {} is outside the run's frames {}..{}",
                r.frame, spec.settings.frames.start, spec.settings.frames.end
            )));
        }
        let format = v1::FrameFormat::try_from(r.format)
            .map_err(|_| Status::invalid_argument(format!("unknown frame format {}", r.format)))?;
        if !r.ev.is_finite() || r.ev.abs() > 64.0 {
            return Err(Status::invalid_argument("ev must be finite, within ±64"));
        }
        let rel = r.frame - spec.settings.frames.start;
        let snap = if self.0.reader.is_some() {
            // A paper-sized store: read beside the ingestion thread; a preview reads only every
            // step-th pixel, at most about PREVIEW_PIXELS (the box filter below then averages what
            // was read down to the size asked, where that is smaller still).
            let (sw, sh) = (spec.settings.width, spec.settings.height);
            let (w, h) = (
                if r.width == 0 { sw } else { r.width.min(sw) },
                if r.height == 0 { sh } else { r.height.min(sh) },
            );
            let step = if r.preview {
                let budget = ((sw as f64 * sh as f64 / PREVIEW_PIXELS as f64)
                    .sqrt()
                    .ceil()) as u32;
                (sw / w).min(sh / h).max(budget).max(1)
            } else {
                1
            };
            let shared = self.0.clone();
            tokio::task::spawn_blocking(move || {
                shared
                    .reader
                    .as_ref()
                    .expect("checked above")
                    .read(rel, step)
            })
            .await
            .map_err(|e| Status::internal(e.to_string()))?
            .map_err(|e| Status::internal(format!("reading frame {}: {e}", r.frame)))?
        } else {
            let ingest = self.0.ingest.clone();
            tokio::task::spawn_blocking(move || ingest.snapshot(rel))
                .await
                .map_err(|e| Status::internal(e.to_string()))?
                .map_err(|_| Status::unavailable("the run's store is closed"))?
        };
        Ok(Response::new(frame_image(
            r.frame, &snap, r.width, r.height, format, r.ev,
        )))
    }
}

/// Pixels a preview of a paper-sized run reads (`FrameRequest.preview`): 0.7 s for a 1024×768 frame
/// of a 1024×768 × 720 store on this project's 2-core machine (`bench store --peek`), against 6–8 s
/// for every pixel.
const PREVIEW_PIXELS: u64 = 1 << 16;

/// A run being served; [`Server::run`] drives it to its end.
pub struct Server {
    shared: Arc<Shared>,
    transport: Arc<dyn Transport>,
    ingestor: Ingestor,
    listener: TcpListener,
    serving: Serving,
    when: RunTimes,
}

/// What [`Server::run`] needs of the configuration once the run is prepared.
struct Serving {
    out: PathBuf,
    token: Token,
    tls: Option<TlsFiles>,
    linger: Duration,
}

/// The run's times.
#[derive(Clone, Copy, Debug)]
struct RunTimes {
    /// The run's start (Unix ms), for the summary.
    start_unix_ms: u64,
    /// Seconds since the start at which the deadline falls: the promise, by which the outputs are
    /// written.
    deadline_s: f64,
    /// Seconds since the start after which no result is accepted: the deadline less the time the
    /// outputs take ([`finish_reserve`]; the deadline itself in virtual time, where they take none).
    /// What the schedulers plan for and ETPF divides into slices.
    accept_until: f64,
    /// Whether the grid's time is the wall's (a simulation's is virtual: see [`Grid::wall_time`]).
    wall_time: bool,
}

impl std::fmt::Debug for Server {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Server").finish_non_exhaustive()
    }
}

/// The most of the deadline the outputs may take: a run that would spend more of it writing than
/// rendering is refused at its start, with the deadline that would work.
const MAX_RESERVE_SHARE: f64 = 0.5;

/// Time the outputs take to write, kept free before the deadline so they are done by it: the larger
/// of a fixed estimate (reconstruction, EXR and PNG of 320×240×48 took about 0.5 s on one busy core)
/// and this machine's measured speed ([`probe_frame_seconds`]: one round of frames reconstructed and
/// encoded on every writer thread at once, as the outputs are, so cores that share caches and memory
/// bandwidth are measured sharing them) with a margin of 1.5 for a master that still answers its
/// workers while it writes, plus the store's own estimate of reading the frames back
/// ([`crate::store::Store::read_back_seconds`]). `Err` with the deadline that would work when that
/// is more than [`MAX_RESERVE_SHARE`] of the `deadline`: the deadline is the promise, so a run that
/// could not keep it does not start (a paper-sized animation on two cores needs minutes to write).
fn finish_reserve(
    pixels: u64,
    frames: u32,
    round_s: f64,
    read_back: f64,
    deadline: f64,
) -> Result<f64, ServeError> {
    let fixed = 0.3 + pixels as f64 * 300e-9;
    let writers = crate::run::output_writers() as u32;
    let rounds = frames.div_ceil(writers) as f64;
    let measured = 0.3 + 1.5 * rounds * round_s;
    let wanted = fixed.max(measured) + read_back;
    if wanted > deadline * MAX_RESERVE_SHARE {
        let works = (wanted / MAX_RESERVE_SHARE).ceil();
        let secs = |t: f64| {
            if t < 10.0 {
                format!("{t:.1} s")
            } else {
                format!("{t:.0} s")
            }
        };
        let reading = if read_back >= 0.05 {
            format!(", {} of it reading the store back", secs(read_back))
        } else {
            String::new()
        };
        return Err(ServeError::Other(format!(
            "writing the outputs ({frames} frames on {writers} threads{reading}) takes about {} on \
             this machine: more than half the {} deadline, which could not hold — give \
             --deadline {works:.0}s or more",
            secs(wanted),
            secs(deadline)
        )));
    }
    Ok(wanted)
}

/// Seconds this machine takes for one round of the outputs: [`crate::run::output_writers`] W×H
/// frames reconstructed and written (EXR and PNG) at once, one a thread, on synthetic frames in a
/// scratch folder under `out` (removed again); 0 if it cannot be measured (the fixed estimate then
/// stands). The frame is the costly case a short run at a large size ends with: a quarter of its
/// pixels sampled, scattered, its neighbours sampled elsewhere, so most holes are searched for in the
/// frame (a half-sampled frame reconstructs 4 × faster).
fn probe_frame_seconds(out: &std::path::Path, width: u32, height: u32) -> f64 {
    use crate::store::FrameSnapshot;
    let n = width as usize * height as usize;
    let snap = |phase: u64| FrameSnapshot {
        width,
        height,
        mean: (0..n)
            .map(|i| [(i % 7) as f32 * 0.1, 0.5, (i % 3) as f32])
            .collect(),
        spp: (0..n as u64)
            .map(|i| {
                let h = (i ^ phase << 40).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 62;
                if h == 0 { 1 } else { 0 }
            })
            .collect(),
        error: Vec::new(),
    };
    let (prev, cur, next) = (snap(1), snap(0), snap(2));
    let dir = out.join(format!(".reserve-probe-{}", std::process::id()));
    if std::fs::create_dir_all(&dir).is_err() {
        return 0.0;
    }
    let writers = crate::run::output_writers() as u32;
    let t = std::time::Instant::now();
    let ok = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..writers)
            .map(|i| {
                let (prev, cur, next, dir) = (&prev, &cur, &next, &dir);
                std::thread::Builder::new()
                    .name(format!("reserve-probe-{i}"))
                    .spawn_scoped(scope, move || {
                        let rec = crate::recon::reconstruct(
                            cur,
                            Some(prev),
                            Some(next),
                            Reconstruction::SpatioTemporal,
                        );
                        crate::run::write_frame(dir, i, (width, height), &cur.spp, &rec).is_ok()
                    })
            })
            .collect();
        handles
            .into_iter()
            .all(|h| h.is_ok_and(|h| h.join().unwrap_or(false)))
    });
    let round_s = t.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    if ok { round_s } else { 0.0 }
}

impl Server {
    /// Opens (or creates) the run's store and prepares the services; binds nothing new.
    pub fn prepare(cfg: ServeConfig, listener: TcpListener) -> Result<Server, ServeError> {
        let ServeConfig {
            spec,
            resume,
            out,
            token,
            tls,
            timing,
            sizing,
            linger,
            grid,
        } = cfg;
        if resume && !grid.wall_time() {
            return Err(ServeError::Other(
                "a simulated grid (virtual clock) cannot be resumed".into(),
            ));
        }
        let now_ms = unix_ms();
        let (mut store, spec, pkg) = open_store(&out, spec, resume, now_ms)?;
        let when = match run_times(&store, &out, &spec, grid.wall_time(), resume, now_ms) {
            Ok(when) => when,
            Err(e) => {
                let path = store.path().to_path_buf();
                drop(store);
                // Nothing was rendered yet: leave no store behind to trip a later run.
                let _ = std::fs::remove_file(path);
                return Err(e);
            }
        };
        let spec = RunSpec {
            deadline: when.deadline_s,
            ..spec
        };
        let mut sched = build_scheduler(&store, when.accept_until, &sizing)?;
        // A simulated run is never resumed: it keeps no ledger (nor durable pass headers).
        let ledger = if when.wall_time {
            Some(open_ledger(&out, resume, sched.as_mut())?)
        } else {
            None
        };
        let started_ago = now_ms.saturating_sub(when.start_unix_ms) as f64 / 1000.0;
        let coord = build_coordinator(
            &store,
            sched,
            grid.clock(started_ago),
            &when,
            timing,
            resume,
        )?;
        store.write_state()?;
        let reader = crate::peek::FrameReader::new(&store).map_err(ServeError::from)?;
        let reader = reader.frames_are_scattered().then_some(reader);
        let per_result = store.keys().spp_per_pass;
        let ingestor = Ingestor::start_with_ledger(store, ledger, 64, Duration::from_secs(2));
        let mut coord = coord;
        if coord.wants_estimates() {
            let handle = ingestor.handle();
            coord.use_estimates(Box::new(move || {
                super::shared::blocking(|| handle.estimates(per_result)).map_err(|e| e.to_string())
            }));
        }
        let shared = Arc::new(Shared {
            coord: Mutex::new(coord),
            ingest: ingestor.handle(),
            info: spec.scene_info(&pkg),
            scene: pkg,
            spec,
            in_flight: AtomicUsize::new(0),
            reader,
            quality: Mutex::new(None),
        });
        Ok(Server {
            shared,
            transport: grid.transport(when.accept_until),
            ingestor,
            listener,
            serving: Serving {
                out,
                token,
                tls,
                linger,
            },
            when,
        })
    }

    pub fn shared(&self) -> Arc<Shared> {
        self.shared.clone()
    }

    pub fn local_addr(&self) -> std::io::Result<std::net::SocketAddr> {
        self.listener.local_addr()
    }

    /// Serves until the deadline, then writes the outputs and returns the summary.
    pub async fn run(self) -> Result<Summary, ServeError> {
        let Server {
            shared,
            transport,
            ingestor,
            listener,
            serving,
            when,
        } = self;
        let (server, stop) = serve_grpc(&shared, transport, listener, &serving)?;
        reap_until_finished(&shared, &server).await?;
        let stopped_at = unix_ms();
        let ended = settle(&shared, &when).await;
        let summary = tokio::task::spawn_blocking({
            let (shared, out) = (shared.clone(), serving.out.clone());
            move || write_run_outputs(&shared, ingestor, &out, &when, stopped_at, ended)
        })
        .await
        .map_err(|e| ServeError::Other(format!("writing outputs: {e}")))??;
        // Keep answering "stop" for a moment so every live worker hears it and exits cleanly.
        tokio::time::sleep(serving.linger).await;
        let _ = stop.send(());
        let _ = tokio::time::timeout(Duration::from_secs(5), server).await;
        Ok(summary)
    }
}

/// The run's store: a new one for a new run (its deadline from now), or the one in `out` for a
/// resumed run, whose scene files must not have changed and whose deadline a later `--deadline` may
/// extend. Also the spec and the scene package the workers fetch.
fn open_store(
    out: &Path,
    spec: RunSpec,
    resume: bool,
    now_ms: u64,
) -> Result<(Store, RunSpec, ScenePackage), ServeError> {
    std::fs::create_dir_all(out)
        .map_err(|e| ServeError::Other(format!("cannot create {}: {e}", out.display())))?;
    let path = out.join(STORE_FILE);
    if !resume {
        let pkg = spec.package()?;
        let state = RunState {
            deadline_unix_ms: now_ms + (spec.deadline * 1000.0) as u64,
            started_unix_ms: now_ms,
            ..RunState::default()
        };
        let store = Store::create(&path, spec.run_keys(&pkg), state)?;
        return Ok((store, spec, pkg));
    }
    if !path.exists() {
        return Err(ServeError::Other(format!(
            "--resume: no run in {} (no {STORE_FILE})",
            out.display()
        )));
    }
    let mut store = Store::open(&path)?;
    let pkg = spec.package()?;
    if pkg.sha256 != store.keys().scene.bundle_sha256 {
        return Err(ServeError::Other(format!(
            "the scene files of {} changed since the run began (bundle {} ≠ {})",
            spec.settings.scene,
            pkg.sha256,
            store.keys().scene.bundle_sha256
        )));
    }
    if spec.deadline > 0.0 {
        let st = store.state_mut();
        st.deadline_unix_ms = st
            .deadline_unix_ms
            .max(now_ms + (spec.deadline * 1000.0) as u64);
    }
    Ok((store, spec, pkg))
}

/// The deadline and the time results are accepted until. In virtual time the outputs take no time,
/// so results are taken up to the deadline itself; on the wall clock the outputs' reserve
/// ([`finish_reserve`]) comes off the time that is left (on resume too: a resumed run's `--deadline
/// D` lets it end D from now). A new run whose reserve the deadline cannot hold is refused; a resumed
/// one holds results already, so its outputs are written at once, late and said so, rather than not
/// at all.
fn run_times(
    store: &Store,
    out: &Path,
    spec: &RunSpec,
    wall_time: bool,
    resume: bool,
    now_ms: u64,
) -> Result<RunTimes, ServeError> {
    let st = store.state();
    // A simulated run (never resumed) keeps its deadline exact: the store's whole milliseconds would
    // be a different share of a short virtual deadline than of a long one, and its tables would then
    // depend on how fast the machine that measured the reference was.
    let deadline_s = if wall_time {
        (st.deadline_unix_ms as f64 - st.started_unix_ms as f64) / 1000.0
    } else {
        spec.deadline
    };
    let accept_until = if !wall_time {
        deadline_s
    } else {
        let k = store.keys();
        let round_s = probe_frame_seconds(out, k.width, k.height);
        let left = deadline_s - now_ms.saturating_sub(st.started_unix_ms) as f64 / 1000.0;
        let pixels = k.width as u64 * k.height as u64 * k.frames as u64;
        match finish_reserve(pixels, k.frames, round_s, store.read_back_seconds(), left) {
            Ok(r) => deadline_s - r,
            Err(e) if resume => {
                eprintln!(
                    "gridlight-master: {e}; this resumed run writes them at once and ends late"
                );
                deadline_s - left.max(0.0)
            }
            Err(e) => return Err(e),
        }
    };
    Ok(RunTimes {
        start_unix_ms: st.started_unix_ms,
        deadline_s,
        accept_until,
        wall_time,
    })
}

/// The run's scheduler, from the store's keys and the persisted progress, planning for results
/// accepted until `accept_until`.
fn build_scheduler(
    store: &Store,
    accept_until: f64,
    sizing: &JobSizing,
) -> Result<Box<dyn Scheduler>, ServeError> {
    let k = store.keys();
    let volume =
        Volume::new(k.width, k.height, k.frames).map_err(|e| ServeError::Other(e.to_string()))?;
    let sizing = JobSizing {
        max_pixels: sizing.max_pixels.min(MAX_JOB_PIXELS),
        ..sizing.clone()
    };
    let mut sched = crate::sched::scheduler(
        k.method,
        volume,
        k.spp_per_pass,
        accept_until,
        sizing,
        Some(&store.state().scheduler),
    );
    sched.use_lost_work(k.lost_work);
    if let Some(order) = store.walk_order() {
        sched.use_walk_order(order);
    }
    Ok(sched)
}

/// The coordinator: leases, validation and faults around the scheduler, on the grid's clock, with
/// the counters and per-frame samples a resumed run already has.
fn build_coordinator(
    store: &Store,
    sched: Box<dyn Scheduler>,
    clock: Box<dyn crate::clock::Clock>,
    when: &RunTimes,
    timing: Timing,
    resume: bool,
) -> Result<Coordinator, ServeError> {
    let k = store.keys();
    // A new store is empty: scanning it (gigabytes for a long animation) would only find zeros.
    let frame_samples: Vec<u64> = if resume {
        store.frame_samples()?
    } else {
        vec![0; k.frames as usize]
    };
    let mut session_bytes = [0u8; 8];
    getrandom::fill(&mut session_bytes)
        .map_err(|e| ServeError::Other(format!("no randomness for the session id: {e}")))?;
    let session = u64::from_le_bytes(session_bytes);
    // A resumed run draws its faults afresh: the stream is seeded by the session too.
    let fault_seed = k.seed ^ if resume { session } else { 0 };
    Ok(Coordinator::new(
        session,
        sched,
        clock,
        when.accept_until,
        when.deadline_s,
        FaultInjector::new(k.faults, fault_seed),
        timing,
        k.width as u64 * k.height as u64,
        frame_samples,
        store.state().accounting,
    ))
}

/// Starts the gRPC services on `listener`: the worker service behind the admission gate, the
/// monitor service beside it. Returns the server's task and the sender that stops it.
fn serve_grpc(
    shared: &Arc<Shared>,
    transport: Arc<dyn Transport>,
    listener: TcpListener,
    serving: &Serving,
) -> Result<GrpcTask, ServeError> {
    let interceptor = serving.token.server_interceptor();
    let worker = worker_server::WorkerServer::new(WorkerSvc {
        shared: shared.clone(),
        transport,
    })
    .max_decoding_message_size(MAX_MESSAGE_BYTES)
    .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let monitor = monitor_server::MonitorServer::new(MonitorSvc(shared.clone()))
        .max_decoding_message_size(1 << 20)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    let mut builder = tonic::transport::Server::builder()
        .tcp_nodelay(true)
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .initial_stream_window_size(super::gate::STREAM_WINDOW)
        .initial_connection_window_size(super::gate::CONNECTION_WINDOW);
    if let Some(tls) = &serving.tls {
        let read = |p: &PathBuf| {
            std::fs::read(p).map_err(|e| ServeError::Other(format!("{}: {e}", p.display())))
        };
        let identity = tonic::transport::Identity::from_pem(read(&tls.cert)?, read(&tls.key)?);
        builder = builder
            .tls_config(tonic::transport::ServerTlsConfig::new().identity(identity))
            .map_err(|e| ServeError::Other(format!("TLS: {e}")))?;
    }
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let router = builder
        .add_service(super::gate::Gate::new(
            tonic::service::interceptor::InterceptedService::new(worker, interceptor.clone()),
            Arc::new(tokio::sync::Semaphore::new(super::gate::RESULT_PERMITS)),
        ))
        .add_service(tonic::service::interceptor::InterceptedService::new(
            monitor,
            interceptor,
        ));
    // The builder's tcp_nodelay applies only to sockets tonic accepts itself: without it here,
    // Nagle's algorithm holds each small reply until the client's delayed ACK (~40 ms a round trip).
    use tokio_stream::StreamExt as _;
    let incoming = tokio_stream::wrappers::TcpListenerStream::new(listener).map(|s| {
        if let Ok(s) = &s {
            let _ = s.set_nodelay(true);
        }
        s
    });
    let server = tokio::spawn(async move {
        router
            .serve_with_incoming_shutdown(incoming, async {
                let _ = stop_rx.await;
            })
            .await
    });
    Ok((server, stop_tx))
}

/// The gRPC server's task and what stops it.
type GrpcTask = (
    tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
    tokio::sync::oneshot::Sender<()>,
);

/// The reaper, until the run is over: overdue leases and silent workers become lost jobs, the
/// counters go to the store's header as they change, and the deadline (or, on a virtual grid, the
/// simulation reaching it) ends the run.
async fn reap_until_finished(
    shared: &Shared,
    server: &tokio::task::JoinHandle<Result<(), tonic::transport::Error>>,
) -> Result<(), ServeError> {
    let mut last_counters = Counters::default();
    loop {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let (finished, counters) = {
            let mut c = shared.coord();
            c.reap();
            (c.finished(), c.counters())
        };
        if counters != last_counters {
            last_counters = counters;
            let _ = shared
                .ingest
                .update_state(move |s| counted_into(&counters, s));
        }
        if finished {
            return Ok(());
        }
        if server.is_finished() {
            return Err(ServeError::Other(
                "the gRPC server stopped unexpectedly".into(),
            ));
        }
    }
}

/// What the summary says of how the run ended, taken when it settled.
#[derive(Clone, Copy, Debug)]
struct Ended {
    passes: u64,
    workers_seen: u64,
    /// The virtual clock at the end (`None` on the wall clock).
    virtual_time: Option<f64>,
}

/// Once the run is over: results the coordinator accepted just before the end are queued before the
/// store closes, and the final counters and scheduler state go to its header.
async fn settle(shared: &Shared, when: &RunTimes) -> Ended {
    for _ in 0..200 {
        if shared.in_flight.load(Ordering::SeqCst) == 0 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let (counters, passes, scheduler, workers_seen) = {
        let c = shared.coord();
        (
            c.counters(),
            c.passes(),
            c.scheduler_state(),
            c.registrations(),
        )
    };
    let _ = shared.ingest.update_state(move |s| {
        counted_into(&counters, s);
        s.scheduler = scheduler;
    });
    Ended {
        passes,
        workers_seen,
        virtual_time: (!when.wall_time).then(|| shared.coord().now()),
    }
}

/// Closes the store and writes the outputs and `summary.json` (blocking). The store is closed —
/// flushed, marked clean — whether or not the outputs could be written: after a full disk,
/// `--resume` writes them from the same results.
fn write_run_outputs(
    shared: &Shared,
    ingestor: Ingestor,
    out: &Path,
    when: &RunTimes,
    stopped_at: u64,
    ended: Ended,
) -> Result<Summary, ServeError> {
    let Ended {
        passes,
        workers_seen,
        virtual_time,
    } = ended;
    let store = ingestor.finish()?;
    let written = write_outputs(
        &store,
        out,
        shared.spec.reconstruction,
        &RunFacts {
            deadline_s: when.deadline_s,
            elapsed_s: virtual_time
                .unwrap_or((stopped_at.saturating_sub(when.start_unix_ms)) as f64 / 1000.0),
            passes,
            fps: shared.spec.settings.fps,
        },
    );
    let closed = store.close();
    let mut summary = written.map_err(|source| ServeError::OutputsFailed {
        source,
        out: out.to_path_buf(),
    })?;
    closed?;
    let done = unix_ms();
    summary.finish_s = (done.saturating_sub(stopped_at)) as f64 / 1000.0;
    summary.workers_seen = workers_seen;
    // In virtual time no result is taken after the deadline and the outputs take none.
    summary.overshoot_s = match virtual_time {
        Some(t) => t - when.deadline_s,
        None => (done as f64 - when.start_unix_ms as f64) / 1000.0 - when.deadline_s,
    };
    summary.clock = if virtual_time.is_some() {
        "virtual"
    } else {
        "wall"
    }
    .into();
    crate::run::write_summary(out, &summary)?;
    Ok(summary)
}
