//! `gridlight-master bench store` and `bench grid`: the master's ingestion figures as JSON lines — a
//! store fed Sobol-scattered results in process, and a `serve` child fed over loopback by synthetic
//! workers (the client side of the protocol, answering at once or at a given render rate).

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use gridlight_frames::Summary;
use gridlight_master::fault::FaultModel;
use gridlight_master::keys::{Method, SchedulerState};
use gridlight_master::store::{Ingestor, RunKeys, RunState, Store};
use gridlight_master::volume::Volume;
use gridlight_proto::auth::{TOKEN_ENV, Token};

use crate::runtime;

#[derive(Subcommand)]
pub(crate) enum Bench {
    /// Pixel results applied per second to a store, Sobol-scattered over the whole volume (JSON line).
    Store(StoreBench),
    /// Pixel results/s a `serve` child pinned to one core accepts over loopback from synthetic
    /// workers that answer every job at once, or at a given render rate (JSON line).
    Grid(GridBench),
}

#[derive(Args)]
pub(crate) struct GridBench {
    #[arg(long, default_value_t = 64)]
    workers: u32,
    /// The run's deadline (seconds).
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    #[arg(long, default_value_t = 320)]
    width: u32,
    #[arg(long, default_value_t = 240)]
    height: u32,
    #[arg(long, default_value_t = 48)]
    frames: u32,
    /// Largest job, in pixels.
    #[arg(long, default_value_t = 65536)]
    job_pixels: usize,
    /// Each synthetic worker renders at this many samples/s (it waits a job's samples / rate, then
    /// reports that render time as a real worker does, e.g. 100e6 for a GPU); 0: it answers at once
    /// and reports no render time.
    #[arg(long, default_value_t = 0.0)]
    worker_rate: f64,
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(|l| l.to_owned())
        })
        .and_then(|l| {
            l.split_whitespace()
                .nth(1)
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Pins the calling thread (and the threads it starts from now on) to core `cpu`.
fn pin_thread(cpu: usize) -> bool {
    // SAFETY: plain libc calls on this thread's own affinity with a zeroed, then filled, cpu_set_t.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(cpu, &mut set);
        libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set) == 0
    }
}

#[derive(Args)]
pub(crate) struct StoreBench {
    #[arg(long, default_value_t = 1024)]
    width: u32,
    #[arg(long, default_value_t = 768)]
    height: u32,
    #[arg(long, default_value_t = 720)]
    frames: u32,
    /// How long to feed results (long enough, at the paper's size, that the store outgrows the
    /// page cache's share of memory).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Pixels per result batch (one job's result).
    #[arg(long, default_value_t = 16384)]
    job_pixels: usize,
    /// Folder for the (sparse) store file; default: the system temp folder.
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Record order: `mqs` (what an MQS run of this size uses: `walk`, or `walk-grouped-N` when the
    /// volume's frames do not fit one group), or a layout by name: `walk`, `walk-grouped-N` (N frames
    /// a group, a power of two), `frame-major` (ETPF's, and the old one).
    #[arg(long, default_value = "mqs")]
    layout: String,
    /// Afterwards, read every frame back as the outputs do and time it (`frames_read_s`).
    #[arg(long)]
    read_frames: bool,
    /// Afterwards, time what a viewer asks of a live run: the middle frame as the ingestion thread
    /// snapshots it (`snapshot_s`, the peer), and through the monitor's reader, whole (`peek_full_s`)
    /// and as a 256-pixel-wide preview (`peek_preview_s`, `peek_preview_step`).
    #[arg(long)]
    peek: bool,
}

pub(crate) fn bench_store(b: StoreBench) -> Result<()> {
    let StoreBench {
        width,
        height,
        frames,
        seconds,
        job_pixels,
        dir,
        layout,
        read_frames,
        peek,
    } = b;
    let volume = Volume::new(width, height, frames)?;
    let layout = if layout == "mqs" {
        gridlight_master::store::Layout::for_method(Method::Mqs, width, height, frames)
    } else {
        layout
    };
    // The store gets one core of its own: the last. The synthetic producer (what network threads do
    // in a master) runs on the others where there are others.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let store_core = cores - 1;
    let pinned = pin_thread(store_core);
    let opened = Instant::now();
    let dir = dir.unwrap_or_else(std::env::temp_dir);
    let path = dir.join(format!("gridlight-bench-{}.store", std::process::id()));
    let keys = RunKeys {
        width,
        height,
        frames,
        first_frame: 0,
        layout,
        scene_hash: 0,
        method: Method::Mqs,
        faults: FaultModel::None,
        seed: 0,
        spp_per_pass: 1,
        scene: Default::default(),
        reconstruction: Default::default(),
        lost_work: Default::default(),
    };
    let state = RunState {
        scheduler: SchedulerState::default(),
        ..RunState::default()
    };
    // Allocated as a run's store is (pages of a sparse file's holes cost the kernel 5x more to fault
    // in); sparse only where the disk cannot hold it.
    let (store, allocated) = match Store::create(&path, keys.clone(), state.clone()) {
        Ok(s) => (s, true),
        Err(gridlight_master::store::StoreError::NoSpace { .. }) => (
            Store::create_sparse(&path, keys, state)
                .with_context(|| format!("creating {}", path.display()))?,
            false,
        ),
        Err(e) => return Err(e).with_context(|| format!("creating {}", path.display())),
    };
    let open_s = opened.elapsed().as_secs_f64();
    let layout = store.layout().to_owned();
    // As the master's scheduler does: a walk-order store's jobs name their first record.
    let order = store.walk_order();
    let ingest = Ingestor::start(store, 16, Duration::from_secs(5));
    if cores > 1 {
        // SAFETY: as in pin_thread, for every core but the store's.
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            for c in 0..store_core {
                libc::CPU_SET(c, &mut set);
            }
            libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set);
        }
    }
    // The producer walks with the store's index (or its own, for a frame-major store).
    let walk = order
        .clone()
        .unwrap_or_else(|| std::sync::Arc::new(gridlight_master::walk::WalkOrder::new(&volume)));
    let start = Instant::now();
    // Where the next job starts: a walk position, and (walk order) the record there.
    let mut pos = 0u64;
    let mut record = 0u64;
    let mut applied = 0u64;
    // Results as they come off the wire: packed sums (shared, as received bytes are), one count each.
    let sums = bytes::Bytes::from(
        [0.25f32, 0.5, 0.75]
            .iter()
            .cycle()
            .take(3 * job_pixels)
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
    );
    let handle = ingest.handle();
    while start.elapsed().as_secs_f64() < seconds {
        // A job is a run of the walk inside one pass, as the scheduler's are.
        let mut pixels = Vec::with_capacity(job_pixels + 1024);
        walk.fill(&mut pos, job_pixels, &mut pixels);
        if pos == volume.padded_len() {
            pos = 0;
        }
        if pixels.is_empty() {
            continue;
        }
        let first_record = order.as_ref().filter(|o| !o.is_grouped()).map(|_| record);
        record = (record + pixels.len() as u64) % volume.len();
        applied += pixels.len() as u64;
        let n = pixels.len();
        handle.submit_packed(gridlight_master::store::PackedBatch {
            pixels,
            sums: sums.slice(..12 * n),
            counts: gridlight_master::store::Counts::Each(1),
            first_record,
            job: None,
        })?;
    }
    drop(handle);
    let store = ingest.finish()?;
    let secs = start.elapsed().as_secs_f64();
    assert_eq!(store.state().accounting.samples_accepted, applied);
    let mut peek_figures = serde_json::Map::new();
    if peek {
        let f = store.keys().frames / 2;
        let reader = gridlight_master::peek::FrameReader::new(&store)?;
        let step = (width / 256).max(1);
        let time = |read: &mut dyn FnMut() -> Result<u64>| -> Result<f64> {
            let t = Instant::now();
            std::hint::black_box(read()?);
            Ok(t.elapsed().as_secs_f64())
        };
        let sum = |s: &gridlight_master::store::FrameSnapshot| {
            s.spp.iter().map(|&c| c as u64).sum::<u64>()
        };
        let preview = time(&mut || Ok(sum(&reader.read(f, step)?)))?;
        let full = time(&mut || Ok(sum(&reader.read(f, 1)?)))?;
        let snapshot = time(&mut || Ok(sum(&store.snapshot(f))))?;
        for (k, v) in [
            ("peek_preview_s", serde_json::json!(preview)),
            ("peek_preview_step", serde_json::json!(step)),
            ("peek_full_s", serde_json::json!(full)),
            ("snapshot_s", serde_json::json!(snapshot)),
        ] {
            peek_figures.insert(k.into(), v);
        }
    }
    let mut frames_open_s = None;
    let frames_read_s = if read_frames {
        let t = Instant::now();
        let mut frames = store.frames()?;
        frames_open_s = Some(t.elapsed().as_secs_f64());
        let mut total = 0u64;
        for f in 0..store.keys().frames {
            total += frames.take(f)?.spp.iter().map(|&c| c as u64).sum::<u64>();
        }
        assert_eq!(total, applied, "every sample read back");
        Some(t.elapsed().as_secs_f64())
    } else {
        None
    };
    drop(store);
    std::fs::remove_file(&path).ok();
    let mut line = serde_json::json!({
        "bench": "store", "width": width, "height": height, "frames": frames,
        "store_bytes": gridlight_master::store::DATA_OFFSET + volume.len() * gridlight_master::store::RECORD_SIZE,
        "job_pixels": job_pixels, "pixel_results": applied, "seconds": secs,
        "px_per_s": applied as f64 / secs, "rss_mb": peak_rss_mb(), "layout": layout,
        "open_s": open_s, "frames_read_s": frames_read_s, "frames_open_s": frames_open_s, "store_core": pinned.then_some(store_core), "cores": cores,
        "allocated": allocated,
    });
    line.as_object_mut()
        .expect("an object")
        .extend(peek_figures);
    println!("{line}");
    Ok(())
}

/// A process's resident set sampled on a named thread: (seconds since start, MB).
struct RssSampler {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: std::thread::JoinHandle<Vec<(f64, f64, f64)>>,
}

/// (seconds, resident MB, anonymous resident MB).
struct RssSamples {
    samples: Vec<(f64, f64, f64)>,
}

/// Resident MB of a process: all of it, and its anonymous part (heap and stacks, without the store's
/// file pages, which every flush gives back and the next pass faults in again).
fn rss_mb(pid: u32) -> Option<(f64, f64)> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> Option<f64> {
        let line = s.lines().find(|l| l.starts_with(name))?;
        let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kb / 1024.0)
    };
    Some((field("VmRSS:")?, field("RssAnon:")?))
}

fn rss_sampler(pid: u32, every: Duration) -> RssSampler {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s = stop.clone();
    let thread = std::thread::Builder::new()
        .name("rss-sampler".into())
        .spawn(move || {
            let t = Instant::now();
            let mut v = Vec::new();
            while !s.load(std::sync::atomic::Ordering::SeqCst) {
                if let Some((mb, anon)) = rss_mb(pid) {
                    v.push((t.elapsed().as_secs_f64(), mb, anon));
                }
                std::thread::sleep(every);
            }
            v
        })
        .expect("a thread");
    RssSampler { stop, thread }
}

impl RssSampler {
    fn finish(self) -> RssSamples {
        self.stop.store(true, std::sync::atomic::Ordering::SeqCst);
        RssSamples {
            samples: self.thread.join().unwrap_or_default(),
        }
    }
}

impl RssSamples {
    /// The last sample at or before `t` seconds (the first one if none).
    fn at(&self, t: f64) -> f64 {
        self.samples
            .iter()
            .take_while(|s| s.0 <= t)
            .last()
            .or(self.samples.first())
            .map_or(f64::NAN, |s| s.1)
    }

    fn max(&self) -> f64 {
        self.samples.iter().map(|s| s.1).fold(f64::NAN, f64::max)
    }

    fn max_after(&self, t: f64) -> f64 {
        self.samples
            .iter()
            .filter(|s| s.0 >= t)
            .map(|s| s.1)
            .fold(f64::NAN, f64::max)
    }
}

/// CPU seconds (user + system) a process has used so far.
fn cpu_seconds(pid: u32) -> Option<f64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // Fields after the parenthesised command name; utime and stime are the 14th and 15th overall.
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0) // USER_HZ is 100 on Linux
}

pub(crate) fn bench_grid(b: GridBench) -> Result<()> {
    use gridlight_proto::v1::{self, worker_client::WorkerClient};
    let GridBench {
        workers,
        seconds,
        width,
        height,
        frames,
        job_pixels,
        worker_rate,
    } = b;
    if !(worker_rate.is_finite() && worker_rate >= 0.0) {
        bail!("--worker-rate must be a rate ≥ 0 (samples/s), not {worker_rate}");
    }
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let taskset = std::path::Path::new("/usr/bin/taskset").exists() && cores >= 2;
    let dir = tempfile_dir()?;
    let token = Token::random()?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let exe = std::env::current_exe()?;
    let mut cmd = if taskset {
        let mut c = std::process::Command::new("/usr/bin/taskset");
        c.args(["-c", "0"]).arg(&exe);
        c
    } else {
        std::process::Command::new(&exe)
    };
    cmd.args([
        "serve",
        "--frames",
        &frames.to_string(),
        "--width",
        &width.to_string(),
    ])
    .args([
        "--height",
        &height.to_string(),
        "--deadline",
        &format!("{seconds}s"),
    ])
    .args([
        "--listen",
        &format!("127.0.0.1:{port}"),
        "--max-job-pixels",
        &job_pixels.to_string(),
    ])
    .arg("--out")
    .arg(&dir)
    .env(TOKEN_ENV, token.secret())
    .stdout(std::process::Stdio::null())
    .stderr(std::fs::File::create(dir.join("master.log"))?);
    let mut master = cmd.spawn().context("starting the master")?;
    if taskset {
        // The synthetic workers stay off the master's core.
        let _ = std::process::Command::new("/usr/bin/taskset")
            .args([
                "-a",
                "-p",
                "-c",
                &format!("1-{}", cores - 1),
                &std::process::id().to_string(),
            ])
            .stdout(std::process::Stdio::null())
            .status();
    }
    let url = format!("http://127.0.0.1:{port}");
    // The master's resident memory through the run: it must stay flat however many workers there are.
    let rss = rss_sampler(master.id(), Duration::from_millis(250));
    let rt = runtime()?;
    let ((pixels, accepted), elapsed, registered, errors, wire, submit_s_max) =
        rt.block_on(async {
            // Each synthetic worker has its own connection, as real ones do.
            let mut channels = Vec::new();
            for _ in 0..workers {
                channels.push(loop {
                    match tonic::transport::Endpoint::from_shared(url.clone())?
                        .tcp_nodelay(true)
                        .connect()
                        .await
                    {
                        Ok(c) => break c,
                        Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
                    }
                });
            }
            // One payload, sliced per job: the workers cost the master what real ones would.
            let sums = bytes::Bytes::from(vec![
                0u8;
                job_pixels.max(gridlight_proto::MAX_JOB_PIXELS) * 12
            ]);
            let t = Instant::now();
            let mut tasks = Vec::new();
            for i in 0..workers {
                let token = token.clone();
                let mut c = WorkerClient::with_interceptor(
                    channels.pop().expect("one per worker"),
                    token.client_interceptor(),
                )
                .max_decoding_message_size(gridlight_proto::MAX_MESSAGE_BYTES)
                .max_encoding_message_size(gridlight_proto::MAX_MESSAGE_BYTES);
                let sums = sums.clone();
                tasks.push(tokio::spawn(async move {
                    let r = c
                        .register(v1::RegisterRequest {
                            name: format!("synthetic-{i}"),
                            protocol: gridlight_proto::PROTOCOL_VERSION,
                            ..Default::default()
                        })
                        .await?
                        .into_inner();
                    // Heartbeats on their own task, as a real worker sends them (`worker connect`): a
                    // worker waiting on a slow SubmitResult is still alive.
                    let beat = {
                        let mut c = c.clone();
                        let (session, worker_id) = (r.session, r.worker_id);
                        let every = Duration::from_millis(
                            r.heartbeat_interval_ms.clamp(100, 60_000) as u64,
                        );
                        tokio::spawn(async move {
                            loop {
                                tokio::time::sleep(every).await;
                                let _ = c
                                    .heartbeat(v1::HeartbeatRequest { session, worker_id })
                                    .await;
                            }
                        })
                    };
                    // Pixel results the master answered, and those it accepted.
                    let (mut pixels, mut accepted) = (0u64, 0u64);
                    // Protobuf bytes of job replies (master → worker) and results (worker → master).
                    let mut wire = (0u64, 0u64);
                    // An RPC failing before the deadline is an error; after it, the master is leaving.
                    let error = |e: tonic::Status| {
                        // DeadlineExceeded is the master saying the run is over (it stops taking results
                        // a little before the deadline, to write the outputs by it).
                        (e.code() != tonic::Code::DeadlineExceeded
                            && t.elapsed().as_secs_f64() < seconds - 0.5)
                            .then(|| format!("{:?}: {}", e.code(), e.message()))
                    };
                    let mut failed = None;
                    // The longest a result waited for its answer (the ingest queue's back-pressure).
                    let mut slowest = 0f64;
                    loop {
                        let reply = match c
                            .get_job(v1::GetJobRequest {
                                session: r.session,
                                worker_id: r.worker_id,
                            })
                            .await
                        {
                            Ok(r) => {
                                let r = r.into_inner();
                                wire.0 += prost::Message::encoded_len(&r) as u64;
                                r.reply
                            }
                            Err(e) => {
                                failed = error(e);
                                break;
                            }
                        };
                        let job = match reply {
                            Some(v1::get_job_reply::Reply::Job(j)) => j,
                            Some(v1::get_job_reply::Reply::RetryAfterMs(ms)) => {
                                tokio::time::sleep(Duration::from_millis(ms as u64)).await;
                                continue;
                            }
                            _ => break,
                        };
                        let n = job.pixels.len() / 4;
                        let samples = n as u64 * job.spp as u64;
                        let render_seconds = if worker_rate > 0.0 {
                            let s = samples as f64 / worker_rate;
                            tokio::time::sleep(Duration::from_secs_f64(s)).await;
                            s
                        } else {
                            0.0
                        };
                        let req = v1::SubmitResultRequest {
                            session: r.session,
                            worker_id: r.worker_id,
                            job_id: job.job_id,
                            sums: sums.slice(..n * 12),
                            counts: bytes::Bytes::new(),
                            work: Some(v1::WorkCounters {
                                samples,
                                ..Default::default()
                            }),
                            render_seconds,
                        };
                        let len = prost::Message::encoded_len(&req) as u64;
                        let sent = Instant::now();
                        let res = c.submit_result(req).await;
                        slowest = slowest.max(sent.elapsed().as_secs_f64());
                        match res {
                            Ok(r) => {
                                pixels += n as u64;
                                if r.into_inner().accepted {
                                    accepted += n as u64;
                                }
                                wire.1 += len;
                            }
                            Err(e) => {
                                failed = error(e);
                                break;
                            }
                        }
                    }
                    beat.abort();
                    anyhow::Ok(((pixels, accepted), failed, wire, slowest))
                }));
            }
            let (mut total, mut registered, mut errors, mut wire) = ((0, 0), 0, Vec::new(), (0, 0));
            let mut slowest = 0f64;
            for t in tasks {
                match t.await? {
                    Ok((p, failed, w, slow)) => {
                        slowest = slowest.max(slow);
                        total.0 += p.0;
                        total.1 += p.1;
                        registered += 1;
                        errors.extend(failed);
                        wire.0 += w.0;
                        wire.1 += w.1;
                    }
                    Err(e) => errors.push(format!("register: {e}")),
                }
            }
            anyhow::Ok((
                total,
                t.elapsed().as_secs_f64(),
                registered,
                errors,
                wire,
                slowest,
            ))
        })?;
    let cpu = cpu_seconds(master.id());
    let rss = rss.finish();
    let st = master.wait()?;
    if !st.success() {
        let log = std::fs::read_to_string(dir.join("master.log")).unwrap_or_default();
        std::fs::remove_dir_all(&dir).ok();
        bail!("the master exited with {st}: {}", log.trim());
    }
    let s: Summary = serde_json::from_slice(&std::fs::read(dir.join("summary.json"))?)?;
    let cpu = cpu.unwrap_or(f64::NAN);
    std::fs::remove_dir_all(&dir).ok();
    println!(
        "{}",
        serde_json::json!({
            "bench": "grid", "workers": workers, "width": width, "height": height, "frames": frames,
            "job_pixels": job_pixels, "deadline_s": seconds, "master_pinned_to_one_core": taskset,
            "worker_rate": worker_rate,
            "pixel_results_accepted": accepted, "pixel_results_sent": pixels,
            "samples_accepted": s.accounting.samples_accepted,
            "accepting_s": s.elapsed_s,
            "px_per_s": accepted as f64 / s.elapsed_s,
            // A result of k spp counts k samples: deep jobs make this larger than px_per_s.
            "samples_per_s": s.accounting.samples_accepted as f64 / s.elapsed_s,
            "samples_per_result": s.accounting.samples_accepted as f64 / accepted.max(1) as f64,
            "output_s": s.finish_s,
            // The longest any result waited for its answer: how long the store held the queue.
            "submit_s_max": submit_s_max,
            "wire_bytes_per_sample": {
                "to_workers": wire.0 as f64 / s.accounting.samples_accepted.max(1) as f64,
                "to_master": wire.1 as f64 / s.accounting.samples_accepted.max(1) as f64,
            },
            "master_cpu_s": cpu, "master_cores_used": cpu / (s.elapsed_s + s.overshoot_s.max(0.0) + 0.01),
            "overshoot_s": s.overshoot_s, "finish_s": s.finish_s, "overshoot_pct_of_deadline": 100.0 * s.overshoot_s / seconds,
            "client_wall_s": elapsed,
            "workers_registered": registered, "errors": errors.len(), "first_error": errors.first(),
            // After the first quarter every store page has been touched: growth past it is a leak.
            "rss_mb_at_quarter": rss.at(seconds * 0.25), "rss_mb_max": rss.max(),
            "rss_mb_end": rss.at(seconds), "rss_growth_mb": rss.max_after(seconds * 0.25) - rss.at(seconds * 0.25),
            "rss_mb": rss.samples.iter().map(|s| (s.1 * 10.0).round() / 10.0).collect::<Vec<_>>(),
            "rss_anon_mb": rss.samples.iter().map(|s| (s.2 * 10.0).round() / 10.0).collect::<Vec<_>>(),
        })
    );
    Ok(())
}

fn tempfile_dir() -> Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("gridlight-bench-grid-{}", std::process::id()));
    std::fs::create_dir_all(&d)?;
    Ok(d)
}
