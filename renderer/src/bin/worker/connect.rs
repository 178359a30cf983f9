//! `gridlight-worker connect`: a worker of a gridlight master. Registers, downloads the scene by its
//! content hash (cached across runs), builds it once, then loops get → render → submit until the master
//! says stop. A master that goes away is waited for with backoff; a restarted master (new session) is
//! registered with again, reusing the built scene when its hash is unchanged.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::Args;
use gridlight_frames::{RefusedJob, WorkerReport};
use gridlight_proto::auth::Token;
use gridlight_proto::bundle::sha256_hex;
use gridlight_proto::settings::SceneSettings;
use gridlight_proto::v1::{self, worker_client::WorkerClient};
use gridlight_proto::{MAX_CHUNK, MAX_MESSAGE_BYTES, PROTOCOL_VERSION, payload};
use gridlight_renderer::{
    Gpu, PixelBatch, PixelRef, Renderer, Scene, SceneSource, SceneSpec, Traversal,
};
use tonic::Code;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

#[derive(Args)]
pub struct ConnectArgs {
    /// The master's URL, e.g. http://master:7878 (https:// with --tls-ca).
    #[arg(long)]
    master: String,
    /// File holding the shared token (else GRIDLIGHT_TOKEN).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// CA certificate (PEM) that signed the master's TLS certificate.
    #[arg(long)]
    tls_ca: Option<PathBuf>,
    /// Name shown by the master and viewers [default: host name and process id].
    #[arg(long)]
    name: Option<String>,
    /// Scene cache [default: $GRIDLIGHT_CACHE, else ~/.cache/gridlight].
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Give up after the master has been unreachable this many seconds.
    #[arg(long, default_value_t = 600.0)]
    max_wait: f64,
    /// Keep what this worker did (registrations, results, refused jobs) as JSON in this file,
    /// rewritten as it changes (`gridlight_frames::WorkerReport`).
    #[arg(long)]
    report: Option<PathBuf>,
    /// How the kernels find hits.
    #[arg(long, value_enum, default_value = "auto")]
    traversal: crate::TraversalArg,
}

type Client = WorkerClient<InterceptedService<Channel, gridlight_proto::auth::Attach>>;

/// Why a session with the master ended.
enum End {
    /// The run is over: exit 0.
    Stop,
    /// Register again (master restarted, or this worker was dropped).
    Reregister,
    /// The connection broke: reconnect with backoff.
    Disconnected(String),
}

fn cache_dir(explicit: Option<PathBuf>) -> PathBuf {
    explicit
        .or_else(|| std::env::var_os("GRIDLIGHT_CACHE").map(PathBuf::from))
        .or_else(|| std::env::var_os("XDG_CACHE_HOME").map(|d| PathBuf::from(d).join("gridlight")))
        .or_else(|| std::env::var_os("HOME").map(|d| PathBuf::from(d).join(".cache/gridlight")))
        .unwrap_or_else(|| std::env::temp_dir().join("gridlight-cache"))
}

fn default_name() -> String {
    let host = std::fs::read_to_string("/etc/hostname")
        .ok()
        .map(|s| s.trim().to_owned())
        .filter(|s| !s.is_empty())
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_else(|| "worker".into());
    format!("{host}:{}", std::process::id())
}

/// A status the worker cannot get past: the token is wrong.
fn fatal(s: &tonic::Status) -> Option<anyhow::Error> {
    (s.code() == Code::Unauthenticated).then(|| {
        anyhow!(
            "unauthenticated: the master refused the token ({}); check --token-file / GRIDLIGHT_TOKEN",
            s.message()
        )
    })
}

struct Built {
    sha: String,
    renderer: Renderer,
    info: v1::SceneInfo,
}

pub fn connect(args: ConnectArgs) -> Result<()> {
    let token = Token::load(args.token_file.as_deref())?;
    let mut endpoint = Endpoint::from_shared(args.master.clone())
        .with_context(|| format!("--master {}: not a URL", args.master))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(10));
    if let Some(ca) = &args.tls_ca {
        let pem = std::fs::read(ca).with_context(|| format!("cannot read {}", ca.display()))?;
        endpoint = endpoint
            .tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem)))
            .context("TLS configuration")?;
    }
    let name = args.name.clone().unwrap_or_else(default_name);
    let cache = cache_dir(args.cache.clone());
    let gpu = Gpu::new()?;
    gpu.log_start("connect");
    let traversal = crate::choose_traversal(&gpu, args.traversal)?;
    eprintln!(
        "{name}: adapter {} (traversal {})",
        gpu.describe(),
        traversal.name()
    );
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("worker-rpc")
        .build()?;
    rt.block_on(async move {
        let mut built: Option<Built> = None;
        let mut tally = Tally {
            report: WorkerReport {
                name: name.clone(),
                adapter: gpu.describe(),
                ..WorkerReport::default()
            },
            path: args.report.clone(),
            render_errors_in_a_row: 0,
        };
        tally.save();
        let mut backoff = Duration::from_millis(250);
        let mut unreachable_since: Option<Instant> = None;
        loop {
            let channel = match endpoint.connect().await {
                Ok(c) => c,
                Err(e) => {
                    let since = *unreachable_since.get_or_insert_with(Instant::now);
                    if since.elapsed().as_secs_f64() > args.max_wait {
                        bail!(
                            "the master at {} has been unreachable for {:.0} s: {e}",
                            args.master,
                            args.max_wait
                        );
                    }
                    eprintln!("{name}: master unreachable ({e}); retrying in {backoff:?}");
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                    continue;
                }
            };
            let client: Client =
                WorkerClient::with_interceptor(channel, token.client_interceptor())
                    .max_decoding_message_size(MAX_MESSAGE_BYTES)
                    .max_encoding_message_size(MAX_MESSAGE_BYTES);
            match session(client, &gpu, traversal, &name, &cache, &mut built, &mut tally).await {
                Ok(End::Stop) => {
                    let r = &mut tally.report;
                    eprintln!(
                        "{name}: the master says the run is over; results sent: {} accepted, {} rejected by the fault model, {} refused; {} jobs refused by this worker",
                        r.results_accepted,
                        r.results_rejected,
                        r.results_refused,
                        r.jobs_refused.len()
                    );
                    r.finished = true;
                    tally.save();
                    return Ok(());
                }
                Ok(End::Reregister) => {
                    unreachable_since = None;
                    backoff = Duration::from_millis(250);
                }
                Ok(End::Disconnected(why)) => {
                    tally.save();
                    eprintln!("{name}: lost the master ({why}); reconnecting");
                    unreachable_since.get_or_insert_with(Instant::now);
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                }
                Err(e) => return Err(e),
            }
        }
    })
}

/// Maps a status to how the session ends (or a fatal error).
fn ended(s: tonic::Status) -> Result<End> {
    if let Some(e) = fatal(&s) {
        return Err(e);
    }
    Ok(match s.code() {
        Code::FailedPrecondition => End::Reregister,
        _ => End::Disconnected(format!("{}: {}", s.code(), s.message())),
    })
}

/// What became of the results this worker sent, over all its sessions (printed when it leaves, and
/// kept in `--report`).
#[derive(Debug, Default)]
struct Tally {
    report: WorkerReport,
    path: Option<PathBuf>,
    render_errors_in_a_row: u32,
}

impl Tally {
    /// Rewrites `--report`; a report that cannot be written is said once per change, never fatal.
    fn save(&self) {
        if let Some(p) = &self.path
            && let Err(e) = self.report.write(p)
        {
            eprintln!("{}: cannot write the report: {e}", self.report.name);
        }
    }
}

/// A worker whose every job fails to render has a broken adapter, not bad jobs: it leaves.
const MAX_RENDER_ERRORS_IN_A_ROW: u32 = 8;

/// The pixel at linear volume index ((frame − first_frame)·H + y)·W + x (the wire's job naming).
pub(crate) fn volume_pixel(index: u64, width: u32, height: u32, first_frame: u32) -> PixelRef {
    let (w, frame_pixels) = (width as u64, width as u64 * height as u64);
    PixelRef {
        frame: first_frame + (index / frame_pixels) as u32,
        x: (index % w) as u32,
        y: (index % frame_pixels / w) as u32,
    }
}

/// The batch a job asks for, or why this worker cannot render it.
fn job_batch(job: &v1::Job, info: &v1::SceneInfo) -> Result<PixelBatch, String> {
    let (w, h) = (info.width as u64, info.height as u64);
    let volume = w * h * info.frame_count as u64;
    if job.spp == 0 {
        return Err("the job asks for 0 samples per pixel".into());
    }
    if job.first_sample.checked_add(job.spp).is_none() {
        return Err(format!(
            "samples {} + {} overflow the 32-bit sample index",
            job.first_sample, job.spp
        ));
    }
    let pixels = payload::unpack_indices(&job.pixels).ok_or_else(|| {
        format!(
            "the pixel list ({} bytes) is not a whole number of 32-bit indices",
            job.pixels.len()
        )
    })?;
    if let Some(&bad) = pixels.iter().find(|&&p| p >= volume) {
        return Err(format!(
            "pixel {bad} is outside the {w}x{h}x{} volume (indices 0..{volume})",
            info.frame_count
        ));
    }
    let first_samples = payload::unpack_u32s(&job.first_samples).ok_or_else(|| {
        format!(
            "the first-sample list ({} bytes) is not a whole number of 32-bit indices",
            job.first_samples.len()
        )
    })?;
    if !first_samples.is_empty() && first_samples.len() != pixels.len() {
        return Err(format!(
            "the job names first samples for {} of its {} pixels",
            first_samples.len(),
            pixels.len()
        ));
    }
    if let Some((k, &bad)) = first_samples
        .iter()
        .enumerate()
        .find(|(_, f)| f.checked_add(job.spp).is_none())
    {
        return Err(format!(
            "the first sample {bad} of pixel {k} + {} samples overflow the 32-bit sample index",
            job.spp
        ));
    }
    Ok(PixelBatch {
        first_samples,
        pixels: pixels
            .iter()
            .map(|&p| volume_pixel(p, info.width, info.height, info.first_frame))
            .collect(),
        first_sample: job.first_sample,
        spp: job.spp,
    })
}

/// Tells the master this worker cannot render job `job_id`, so its lease ends now instead of at its
/// expiry. A refusal the master does not take (the lease already gone, an older master without the
/// call) changes nothing for the worker: the job is dropped either way.
async fn refuse(
    client: &mut Client,
    session: u64,
    worker_id: u64,
    job_id: u64,
    why: &str,
    name: &str,
    tally: &mut Tally,
) -> Result<()> {
    eprintln!("{name}: job {job_id} refused: {why}");
    tally.report.jobs_refused.push(RefusedJob {
        job: job_id,
        reason: why.to_owned(),
    });
    tally.save();
    let req = v1::RefuseJobRequest {
        session,
        worker_id,
        job_id,
        reason: why.to_owned(),
    };
    match client.refuse_job(req).await {
        Ok(_) => Ok(()),
        Err(s) => match fatal(&s) {
            Some(e) => Err(e),
            None => {
                eprintln!(
                    "{name}: the master did not take the refusal of job {job_id}: {}",
                    s.message()
                );
                Ok(())
            }
        },
    }
}

async fn session(
    mut client: Client,
    gpu: &Gpu,
    traversal: Traversal,
    name: &str,
    cache: &Path,
    built: &mut Option<Built>,
    tally: &mut Tally,
) -> Result<End> {
    let reg = match client
        .register(v1::RegisterRequest {
            name: name.to_owned(),
            adapter: gpu.info.name.clone(),
            backend: format!("{:?}", gpu.info.backend),
            rate_samples_per_s: 0.0,
            protocol: PROTOCOL_VERSION,
            traversal: traversal.name().to_owned(),
        })
        .await
    {
        Ok(r) => r.into_inner(),
        // The master speaks another protocol version: no retry can help. (Masters before protocol 2
        // said so with FAILED_PRECONDITION, which Register answers for nothing else.)
        Err(s) if matches!(s.code(), Code::Unimplemented | Code::FailedPrecondition) => {
            bail!("the master refused this worker: {}", s.message())
        }
        Err(s) => return ended(s),
    };
    let info = reg
        .scene
        .ok_or_else(|| anyhow!("the master sent no scene"))?;
    let (session, worker_id) = (reg.session, reg.worker_id);
    eprintln!("{name}: registered as worker {worker_id}");
    tally.report.registrations.push(worker_id);
    tally.save();

    let stop = Arc::new(AtomicBool::new(false));
    let rereg = Arc::new(AtomicBool::new(false));
    let beat = {
        let mut c = client.clone();
        let (stop, rereg) = (stop.clone(), rereg.clone());
        let every = Duration::from_millis(reg.heartbeat_interval_ms.clamp(100, 60_000) as u64);
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(every).await;
                // A failed beat needs no action here: the job loop notices a broken connection.
                if let Ok(r) = c
                    .heartbeat(v1::HeartbeatRequest { session, worker_id })
                    .await
                {
                    let r = r.into_inner();
                    if r.stop {
                        stop.store(true, Ordering::SeqCst);
                    }
                    if r.reregister {
                        rereg.store(true, Ordering::SeqCst);
                    }
                }
            }
        })
    };
    let _guard = AbortOnDrop(beat);

    if built
        .as_ref()
        .is_none_or(|b| b.sha != info.bundle_sha256 || b.info != info)
    {
        *built = None;
        let dir = match fetch_scene(&mut client, &info, cache).await {
            Ok(d) => d,
            Err(Fetch::Status(s)) => return ended(s),
            Err(Fetch::Other(e)) => return Err(e),
        };
        let t = Instant::now();
        let scene = build_scene(&info, &dir)?;
        for w in &scene.warnings {
            eprintln!("{name}: warning: {w}");
        }
        let mut renderer =
            tokio::task::block_in_place(|| super::renderer_for(&gpu, &scene, traversal))?;
        // Compile every pipeline now, not inside the first lease.
        tokio::task::block_in_place(|| {
            renderer.render(&PixelBatch {
                first_samples: Vec::new(),
                pixels: vec![PixelRef {
                    frame: info.first_frame,
                    x: 0,
                    y: 0,
                }],
                first_sample: 0,
                spp: 1,
            })
        })?;
        eprintln!("{name}: scene ready in {:.1} s", t.elapsed().as_secs_f64());
        *built = Some(Built {
            sha: info.bundle_sha256.clone(),
            renderer,
            info: info.clone(),
        });
    }
    let b = built.as_mut().expect("built above");
    loop {
        if stop.load(Ordering::SeqCst) {
            return Ok(End::Stop);
        }
        if rereg.load(Ordering::SeqCst) {
            return Ok(End::Reregister);
        }
        let reply = match client
            .get_job(v1::GetJobRequest { session, worker_id })
            .await
        {
            Ok(r) => r.into_inner(),
            Err(s) => return ended(s),
        };
        let job = match reply.reply {
            Some(v1::get_job_reply::Reply::Job(j)) => j,
            Some(v1::get_job_reply::Reply::RetryAfterMs(ms)) => {
                tokio::time::sleep(Duration::from_millis(ms.min(10_000) as u64)).await;
                continue;
            }
            Some(v1::get_job_reply::Reply::Stop(_)) => return Ok(End::Stop),
            None => bail!("the master sent an empty reply"),
        };
        let job_id = job.job_id;
        let batch = match job_batch(&job, &info) {
            Ok(batch) => batch,
            Err(why) => {
                refuse(&mut client, session, worker_id, job_id, &why, name, tally).await?;
                continue;
            }
        };
        let t = Instant::now();
        let r = match tokio::task::block_in_place(|| b.renderer.render(&batch)) {
            Ok(r) => {
                tally.render_errors_in_a_row = 0;
                r
            }
            Err(e) => {
                tally.render_errors_in_a_row += 1;
                if tally.render_errors_in_a_row > MAX_RENDER_ERRORS_IN_A_ROW {
                    bail!(
                        "{MAX_RENDER_ERRORS_IN_A_ROW} jobs in a row failed to render (last: {e}); the adapter looks broken"
                    );
                }
                let why = format!("render error: {e}");
                refuse(&mut client, session, worker_id, job_id, &why, name, tally).await?;
                continue;
            }
        };
        let secs = t.elapsed().as_secs_f64();
        if stop.load(Ordering::SeqCst) {
            return Ok(End::Stop);
        }
        let req = v1::SubmitResultRequest {
            session,
            worker_id,
            job_id: job.job_id,
            sums: payload::pack_sums(&r.sums).into(),
            counts: payload::pack_counts(&r.counts, job.spp).into(),
            work: Some(v1::WorkCounters {
                rays: r.work.rays,
                shadow_rays: r.work.shadow_rays,
                samples: r.work.samples,
                nonfinite: r.work.nonfinite,
            }),
            render_seconds: secs,
        };
        match client.submit_result(req).await {
            Ok(r) if r.get_ref().accepted => tally.report.results_accepted += 1,
            Ok(_) => tally.report.results_rejected += 1,
            Err(s) => match s.code() {
                // This job is gone (late, or the run ended); the next one may not be.
                Code::DeadlineExceeded
                | Code::NotFound
                | Code::PermissionDenied
                | Code::InvalidArgument => {
                    tally.report.results_refused += 1;
                    eprintln!(
                        "{name}: result of job {} refused: {}",
                        job.job_id,
                        s.message()
                    );
                }
                _ => return ended(s),
            },
        }
    }
}

struct AbortOnDrop(tokio::task::JoinHandle<()>);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

enum Fetch {
    Status(tonic::Status),
    Other(anyhow::Error),
}

impl From<anyhow::Error> for Fetch {
    fn from(e: anyhow::Error) -> Self {
        Fetch::Other(e)
    }
}

/// The unpacked scene folder for `info`, downloading and checking the bundle unless it is cached.
async fn fetch_scene(
    client: &mut Client,
    info: &v1::SceneInfo,
    cache: &Path,
) -> Result<PathBuf, Fetch> {
    let sha = &info.bundle_sha256;
    // The hash names a folder: accept exactly 64 lowercase hex digits and nothing else.
    if sha.len() != 64
        || !sha
            .bytes()
            .all(|c| c.is_ascii_digit() || (b'a'..=b'f').contains(&c))
    {
        return Err(anyhow!("the master sent a malformed scene hash").into());
    }
    let dir = cache.join("scenes").join(sha);
    if dir.join(".complete").exists() {
        return Ok(dir);
    }
    if info.bundle_size > gridlight_proto::bundle::MAX_BUNDLE_BYTES {
        return Err(anyhow!(
            "the scene bundle ({} bytes) is larger than this worker accepts",
            info.bundle_size
        )
        .into());
    }
    // Grown with what arrives, never reserved from the size the master announced.
    let mut bytes = Vec::new();
    while (bytes.len() as u64) < info.bundle_size {
        let chunk = client
            .fetch_scene(v1::FetchSceneRequest {
                bundle_sha256: sha.clone(),
                offset: bytes.len() as u64,
                length: MAX_CHUNK,
            })
            .await
            .map_err(Fetch::Status)?
            .into_inner();
        if chunk.data.is_empty() {
            return Err(anyhow!("the master sent an empty scene chunk").into());
        }
        if bytes.len() as u64 + chunk.data.len() as u64 > info.bundle_size {
            return Err(anyhow!("the master sent more scene bytes than it announced").into());
        }
        bytes.extend_from_slice(&chunk.data);
    }
    if bytes.len() as u64 != info.bundle_size || sha256_hex(&bytes) != *sha {
        return Err(
            anyhow!("the scene bundle does not match its hash (damaged in transit?)").into(),
        );
    }
    let tmp = cache
        .join("scenes")
        .join(format!("{sha}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
    // Written from the received bytes themselves: no second copy of the bundle.
    gridlight_proto::bundle::unpack_encoded(&bytes, &tmp).map_err(anyhow::Error::from)?;
    std::fs::write(tmp.join(".complete"), b"").context("scene cache")?;
    if std::fs::rename(&tmp, &dir).is_err() {
        // Another worker on this machine unpacked it first.
        let _ = std::fs::remove_dir_all(&tmp);
        if !dir.join(".complete").exists() {
            return Err(anyhow!("cannot place the scene in {}", dir.display()).into());
        }
    }
    Ok(dir)
}

fn build_scene(info: &v1::SceneInfo, dir: &Path) -> Result<Scene> {
    let settings = SceneSettings::from_wire(info)?;
    let source = if info.entry.starts_with("builtin:") {
        SceneSource::parse(&info.entry)?
    } else {
        gridlight_proto::bundle::check_name(&info.entry)?;
        SceneSource::File(dir.join(&info.entry))
    };
    Ok(Scene::build(&SceneSpec::from_settings(
        &settings, source, None,
    ))?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use gridlight_proto::payload::pack_u32s;

    /// A 4×3 image over 2 frames starting at frame 5: volume indices 0..24.
    fn info() -> v1::SceneInfo {
        v1::SceneInfo {
            width: 4,
            height: 3,
            first_frame: 5,
            frame_count: 2,
            ..v1::SceneInfo::default()
        }
    }

    fn job(pixels: &[u32], first_sample: u32, spp: u32, firsts: &[u32]) -> v1::Job {
        v1::Job {
            pixels: pack_u32s(pixels).into(),
            first_sample,
            spp,
            first_samples: pack_u32s(firsts).into(),
            ..v1::Job::default()
        }
    }

    fn refused(j: &v1::Job) -> String {
        match job_batch(j, &info()) {
            Ok(b) => panic!("accepted {b:?}"),
            Err(why) => why,
        }
    }

    #[test]
    fn a_well_formed_job_becomes_its_batch() {
        let b = job_batch(&job(&[0, 23, 13], 7, 2, &[]), &info()).unwrap();
        assert_eq!(
            b.pixels,
            vec![
                PixelRef {
                    frame: 5,
                    x: 0,
                    y: 0
                },
                PixelRef {
                    frame: 6,
                    x: 3,
                    y: 2
                },
                PixelRef {
                    frame: 6,
                    x: 1,
                    y: 0
                },
            ]
        );
        assert_eq!((b.first_sample, b.spp), (7, 2));
        assert!(b.first_samples.is_empty());
        // Per-pixel first samples, the largest that still fits with its spp.
        let b = job_batch(&job(&[1, 2], 0, 3, &[9, u32::MAX - 3]), &info()).unwrap();
        assert_eq!(b.first_samples, vec![9, u32::MAX - 3]);
        assert_eq!(b.first_of(1), u32::MAX - 3);
    }

    #[test]
    fn the_pixel_right_past_the_volume_is_refused() {
        // W·H·F = 24: index 23 is the last pixel of the last frame, 24 is outside.
        assert!(job_batch(&job(&[23], 0, 1, &[]), &info()).is_ok());
        let why = refused(&job(&[3, 24], 0, 1, &[]));
        assert!(
            why.contains("pixel 24 is outside the 4x3x2 volume"),
            "{why}"
        );
        let why = refused(&job(&[u32::MAX], 0, 1, &[]));
        assert!(why.contains("outside the"), "{why}");
    }

    #[test]
    fn damaged_sample_ranges_are_refused_with_their_reason() {
        assert!(refused(&job(&[0], 0, 0, &[])).contains("0 samples"));
        let why = refused(&job(&[0], u32::MAX - 1, 2, &[]));
        assert!(why.contains("overflow the 32-bit sample index"), "{why}");
        let mut ragged = job(&[0, 1], 0, 1, &[0, 0]);
        ragged.first_samples = vec![0u8; 7].into();
        let why = refused(&ragged);
        assert!(why.contains("first-sample list (7 bytes)"), "{why}");
        for firsts in [&[0u32][..], &[0, 0, 0]] {
            let why = refused(&job(&[0, 1], 0, 1, firsts));
            assert!(
                why.contains(&format!(
                    "names first samples for {} of its 2",
                    firsts.len()
                )),
                "{why}"
            );
        }
        // first + spp = 2^32 exactly: one past the last index.
        let why = refused(&job(&[0, 1], 0, 4, &[0, u32::MAX - 3]));
        assert!(
            why.contains("first sample 4294967292 of pixel 1 + 4 samples overflow"),
            "{why}"
        );
    }
}
