//! The control plane in-process on 127.0.0.1:0 with hand-written clients (no GPU): the token on every
//! RPC, every kind of malformed or misdirected result refused with its status and the store untouched,
//! leases, the deadline, scene download by hash, and a resumed run that never counts a sample twice.

use std::time::Duration;

use gridlight_master::control::coord::Timing;
use gridlight_master::control::serve::{STORE_FILE, ServeConfig, Server};
use gridlight_master::control::spec::RunArgs;
use gridlight_master::sched::JobSizing;
use gridlight_master::store::Store;
use gridlight_proto::PROTOCOL_VERSION;
use gridlight_proto::auth::{Attach, Token};
use gridlight_proto::bundle::{Bundle, sha256_hex};
use gridlight_proto::payload::{pack_counts, pack_sums};
use gridlight_proto::settings::SceneFlags;
use gridlight_proto::v1::{self, monitor_client::MonitorClient, worker_client::WorkerClient};
use tonic::Code;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

type Worker = WorkerClient<InterceptedService<Channel, Attach>>;
type Monitor = MonitorClient<InterceptedService<Channel, Attach>>;

struct Running {
    url: String,
    out: tempfile::TempDir,
    task: tokio::task::JoinHandle<
        Result<gridlight_frames::Summary, gridlight_master::control::serve::ServeError>,
    >,
}

const TOKEN: &str = "test-token-0123456789";

async fn start(
    args: RunArgs,
    timing: Timing,
    out: Option<tempfile::TempDir>,
    resume: bool,
) -> Running {
    let out = out.unwrap_or_else(|| tempfile::tempdir().unwrap());
    let spec = if resume {
        let store = Store::open(&out.path().join(STORE_FILE)).unwrap();
        args.resume(store.keys()).unwrap()
    } else {
        args.resolve().unwrap()
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let cfg = ServeConfig {
        spec,
        resume,
        out: out.path().to_path_buf(),
        token: Token::new(TOKEN, "test").unwrap(),
        tls: None,
        timing,
        sizing: JobSizing {
            min_pixels: 16,
            ..JobSizing::default()
        },
        linger: Duration::from_millis(100),
        grid: Box::new(gridlight_master::control::transport::RealGrid),
    };
    let server = Server::prepare(cfg, listener).unwrap();
    let url = format!("http://{}", server.local_addr().unwrap());
    let task = tokio::spawn(server.run());
    Running { url, out, task }
}

async fn clients(url: &str, token: &str) -> (Worker, Monitor) {
    let ch = Channel::from_shared(url.to_owned())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let t = Token::new(token, "test").unwrap();
    (
        WorkerClient::with_interceptor(ch.clone(), t.client_interceptor())
            .max_decoding_message_size(64 << 20)
            .max_encoding_message_size(64 << 20),
        // A whole frame with its spp and error estimate per pixel passes 4 MiB at 640×480 (as the
        // viewer, which asks for 64 MiB).
        MonitorClient::with_interceptor(ch, t.client_interceptor())
            .max_decoding_message_size(64 << 20),
    )
}

/// The first update of the monitor's progress stream.
async fn first_progress(m: &mut Monitor) -> v1::ProgressUpdate {
    m.progress(v1::ProgressRequest { interval_ms: 50 })
        .await
        .unwrap()
        .into_inner()
        .message()
        .await
        .unwrap()
        .unwrap()
}

async fn register(w: &mut Worker) -> (u64, u64, v1::SceneInfo) {
    let r = w
        .register(v1::RegisterRequest {
            name: "test".into(),
            adapter: "none".into(),
            backend: "none".into(),
            rate_samples_per_s: 0.0,
            protocol: PROTOCOL_VERSION,
            traversal: "ray-query".into(),
        })
        .await
        .unwrap()
        .into_inner();
    (r.session, r.worker_id, r.scene.unwrap())
}

async fn job(w: &mut Worker, session: u64, worker_id: u64) -> v1::Job {
    for _ in 0..100 {
        match w
            .get_job(v1::GetJobRequest { session, worker_id })
            .await
            .unwrap()
            .into_inner()
            .reply
            .unwrap()
        {
            v1::get_job_reply::Reply::Job(j) => return j,
            v1::get_job_reply::Reply::RetryAfterMs(ms) => {
                tokio::time::sleep(Duration::from_millis(ms as u64)).await
            }
            v1::get_job_reply::Reply::Stop(s) => panic!("stopped: {}", s.reason),
        }
    }
    panic!("no job");
}

fn result(session: u64, worker_id: u64, j: &v1::Job, value: f32) -> v1::SubmitResultRequest {
    let n = j.pixels.len() / 4;
    v1::SubmitResultRequest {
        session,
        worker_id,
        job_id: j.job_id,
        sums: pack_sums(&vec![[value * j.spp as f32; 3]; n]).into(),
        counts: Vec::new().into(),
        work: Some(v1::WorkCounters {
            samples: n as u64 * j.spp as u64,
            ..Default::default()
        }),
        render_seconds: 0.01,
    }
}

async fn accepted(m: &mut Monitor) -> u64 {
    m.progress(v1::ProgressRequest { interval_ms: 50 })
        .await
        .unwrap()
        .into_inner()
        .message()
        .await
        .unwrap()
        .unwrap()
        .samples_accepted
}

async fn spp_map(m: &mut Monitor, frame: u32) -> Vec<f32> {
    m.get_frame(v1::FrameRequest {
        frame,
        width: 0,
        height: 0,
        format: v1::FrameFormat::RgbF16 as i32,
        ev: 0.0,
        preview: false,
    })
    .await
    .unwrap()
    .into_inner()
    .spp
}

fn small(deadline: &str) -> RunArgs {
    RunArgs {
        scene: SceneFlags {
            frames: Some("0..4".into()),
            width: Some(16),
            height: Some(8),
            ..SceneFlags::default()
        },
        deadline: Some(deadline.into()),
        ..RunArgs::default()
    }
}

/// The status code of every RPC of both services through `interceptor`.
async fn codes<I>(url: &str, interceptor: I) -> Vec<Code>
where
    I: tonic::service::Interceptor + Clone + Send + Sync + 'static,
{
    let ch = Channel::from_shared(url.to_owned())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut w = WorkerClient::with_interceptor(ch.clone(), interceptor.clone());
    let mut m = MonitorClient::with_interceptor(ch, interceptor);
    fn code<T>(r: Result<T, tonic::Status>) -> Code {
        r.map_or_else(|s| s.code(), |_| Code::Ok)
    }
    vec![
        code(w.register(v1::RegisterRequest::default()).await),
        code(w.get_job(v1::GetJobRequest::default()).await),
        code(w.submit_result(v1::SubmitResultRequest::default()).await),
        code(w.heartbeat(v1::HeartbeatRequest::default()).await),
        code(w.leave(v1::LeaveRequest::default()).await),
        code(w.refuse_job(v1::RefuseJobRequest::default()).await),
        code(w.fetch_scene(v1::FetchSceneRequest::default()).await),
        code(m.progress(v1::ProgressRequest::default()).await),
        code(m.get_frame(v1::FrameRequest::default()).await),
    ]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_rpc_needs_the_token() {
    // `codes` calls every RPC the contract has: a new one must be added there to be checked.
    let proto = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../proto/proto/gridlight.proto"),
    )
    .unwrap();
    let rpcs = proto
        .lines()
        .filter(|l| l.trim_start().starts_with("rpc "))
        .count();
    assert_eq!(rpcs, 9, "the contract has {rpcs} RPCs; `codes` checks 9");
    let run = start(small("3s"), Timing::default(), None, false).await;
    let wrong = Token::new("wrong-token", "test")
        .unwrap()
        .client_interceptor();
    let none = |r: tonic::Request<()>| Ok(r);
    for got in [codes(&run.url, wrong).await, codes(&run.url, none).await] {
        assert!(got.iter().all(|&c| c == Code::Unauthenticated), "{got:?}");
    }
    // The right token gets past the check (and then meets the handlers' own rules).
    let right = codes(
        &run.url,
        Token::new(TOKEN, "test").unwrap().client_interceptor(),
    )
    .await;
    assert!(
        right.iter().all(|&c| c != Code::Unauthenticated),
        "{right:?}"
    );
    let s = run.task.await.unwrap().unwrap();
    assert_eq!(s.accounting.samples_accepted, 0);
}

/// A message over the limit is refused before it is decoded (even with the right token); the master
/// goes on serving and nothing of it is stored.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_messages_are_refused() {
    let run = start(small("4s"), Timing::default(), None, false).await;
    let (w, mut m) = clients(&run.url, TOKEN).await;
    let mut w = w.max_encoding_message_size(usize::MAX);
    let (session, worker_id, _) = register(&mut w).await;
    let j = job(&mut w, session, worker_id).await;
    let mut big = result(session, worker_id, &j, 0.5);
    big.sums = vec![0u8; gridlight_proto::MAX_MESSAGE_BYTES + 1].into();
    let e = w.submit_result(big).await.unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange, "{e}");
    assert!(e.message().contains("too large"), "{e}");
    // Still serving: the same job's proper result is taken.
    let ok = w
        .submit_result(result(session, worker_id, &j, 0.5))
        .await
        .unwrap()
        .into_inner();
    assert!(ok.accepted);
    let n = (j.pixels.len() / 4) as u64 * j.spp as u64;
    assert_eq!(accepted(&mut m).await, n);
    let s = run.task.await.unwrap().unwrap();
    assert_eq!(s.accounting.samples_accepted, n);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_results_are_refused_and_change_nothing() {
    let run = start(small("8s"), Timing::default(), None, false).await;
    let (mut w, mut m) = clients(&run.url, TOKEN).await;
    let (session, me, _) = register(&mut w).await;
    let (_, other, _) = register(&mut w).await;
    let j = job(&mut w, session, me).await;
    assert!(j.spp >= 1 && !j.pixels.is_empty());
    let n = j.pixels.len() / 4;
    let good = result(session, me, &j, 0.5);
    let before = (accepted(&mut m).await, spp_map(&mut m, 0).await);

    let mut cases: Vec<(&str, v1::SubmitResultRequest, Code)> = Vec::new();
    let mut r = good.clone();
    r.session ^= 1;
    cases.push(("another session", r, Code::FailedPrecondition));
    let mut r = good.clone();
    r.worker_id = 999;
    cases.push(("unknown worker", r, Code::FailedPrecondition));
    let mut r = good.clone();
    r.worker_id = other;
    cases.push(("another worker's lease", r, Code::PermissionDenied));
    let mut r = good.clone();
    r.job_id += 1000;
    cases.push(("never issued", r, Code::NotFound));
    let mut r = good.clone();
    r.sums = pack_sums(&vec![[1.0; 3]; n - 1]).into();
    cases.push(("too few sums", r, Code::InvalidArgument));
    let mut r = good.clone();
    r.sums = pack_sums(&vec![[1.0; 3]; n + 1]).into();
    cases.push(("too many sums", r, Code::InvalidArgument));
    let mut r = good.clone();
    r.sums = vec![0u8; n * 12 + 3].into();
    cases.push(("ragged sums", r, Code::InvalidArgument));
    let mut r = good.clone();
    r.counts = vec![0u8; n * 4 - 4].into();
    cases.push(("ragged counts", r, Code::InvalidArgument));
    for (name, bad) in [
        ("NaN", f32::NAN),
        ("infinity", f32::INFINITY),
        ("negative", -1.0),
    ] {
        let mut sums = vec![[0.5; 3]; n];
        sums[n / 2][1] = bad;
        let mut r = good.clone();
        r.sums = pack_sums(&sums).into();
        cases.push((name, r, Code::InvalidArgument));
    }
    let mut counts = vec![j.spp; n];
    counts[0] = j.spp + 1;
    let mut r = good.clone();
    r.counts = pack_counts(&counts, j.spp).into();
    cases.push(("more samples than assigned", r, Code::InvalidArgument));
    let mut counts = vec![j.spp; n];
    counts[0] = j.spp - 1;
    let mut r = good.clone();
    r.counts = pack_counts(&counts, j.spp).into();
    cases.push((
        "fewer samples, none reported dropped",
        r,
        Code::InvalidArgument,
    ));
    let mut counts = vec![j.spp; n];
    counts[0] = 0;
    let mut r = good.clone();
    r.counts = pack_counts(&counts, j.spp).into();
    r.work.as_mut().unwrap().nonfinite = j.spp as u64;
    cases.push(("radiance without samples", r, Code::InvalidArgument));

    for (name, req, code) in cases {
        let e = w.submit_result(req).await.expect_err(name);
        assert_eq!(e.code(), code, "{name}: {}", e.message());
        assert!(!e.message().is_empty());
    }
    assert_eq!(
        (accepted(&mut m).await, spp_map(&mut m, 0).await),
        before,
        "the store changed"
    );

    // The right result is still accepted after all that, exactly once.
    assert!(
        w.submit_result(good.clone())
            .await
            .unwrap()
            .into_inner()
            .accepted
    );
    let e = w.submit_result(good).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{}", e.message());
    assert_eq!(accepted(&mut m).await, before.0 + n as u64 * j.spp as u64);
    // A dropped sample reported as such is fine.
    let j2 = job(&mut w, session, me).await;
    let mut r = result(session, me, &j2, 0.25);
    let mut counts = vec![j2.spp; j2.pixels.len() / 4];
    counts[0] -= 1;
    let mut sums = vec![[0.25 * j2.spp as f32; 3]; j2.pixels.len() / 4];
    sums[0] = [0.25 * counts[0] as f32; 3];
    r.sums = pack_sums(&sums).into();
    r.counts = pack_counts(&counts, j2.spp).into();
    r.work.as_mut().unwrap().nonfinite = 1;
    assert!(w.submit_result(r).await.unwrap().into_inner().accepted);

    // After the deadline nothing more is taken.
    let j3 = job(&mut w, session, me).await;
    let s = run.task.await.unwrap().unwrap();
    let late = w.submit_result(result(session, me, &j3, 0.5)).await;
    assert!(late.is_err(), "a result after the deadline was accepted");
    let expect = (n as u64 + (j2.pixels.len() / 4) as u64) * j.spp as u64 - 1;
    assert_eq!(s.accounting.samples_accepted, expect);
    let store = Store::open(&run.out.path().join(STORE_FILE)).unwrap();
    let total: u64 = store.records().iter().map(|r| r.count as u64).sum();
    assert_eq!(total, expect);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn leases_expire_and_silent_workers_are_dropped() {
    let timing = Timing {
        heartbeat_interval: 0.1,
        heartbeat_timeout: 0.5,
        lease_factor: 1.0,
        lease_min: 0.4,
        retry_min: 0.05,
        retry_max: 1.0,
    };
    let run = start(small("6s"), timing, None, false).await;
    let (mut w, mut m) = clients(&run.url, TOKEN).await;
    let (session, me, _) = register(&mut w).await;
    let j = job(&mut w, session, me).await;
    // Keep heartbeating, but answer after the lease.
    for _ in 0..8 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(
            !w.heartbeat(v1::HeartbeatRequest {
                session,
                worker_id: me
            })
            .await
            .unwrap()
            .into_inner()
            .stop
        );
    }
    let e = w
        .submit_result(result(session, me, &j, 0.5))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{}", e.message());
    // Fall silent: dropped, told to register again.
    let _j = job(&mut w, session, me).await;
    tokio::time::sleep(Duration::from_millis(900)).await;
    let hb = w
        .heartbeat(v1::HeartbeatRequest {
            session,
            worker_id: me,
        })
        .await
        .unwrap()
        .into_inner();
    assert!(hb.reregister);
    let e = w
        .get_job(v1::GetJobRequest {
            session,
            worker_id: me,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    let p = first_progress(&mut m).await;
    assert_eq!(p.samples_accepted, 0);
    assert!(
        p.samples_lost >= ((j.pixels.len() / 4) as u64) * j.spp as u64,
        "lost {}",
        p.samples_lost
    );
    assert!(p.workers.is_empty());
    let s = run.task.await.unwrap().unwrap();
    assert_eq!(
        s.accounting.samples_lost,
        p.samples_lost.max(s.accounting.samples_lost)
    );
    assert!(
        s.overshoot_s < 0.06,
        "outputs {:.3} s after the deadline",
        s.overshoot_s
    );
}

/// What a worker says of itself at Register — its adapter and its traversal — is what viewers see in
/// the workers panel (ProgressUpdate.workers).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_workers_traversal_reaches_the_progress_stream() {
    let run = start(small("2s"), Timing::default(), None, false).await;
    let (mut w, mut m) = clients(&run.url, TOKEN).await;
    let (_, me, _) = register(&mut w).await;
    let p = first_progress(&mut m).await;
    let mine: Vec<&v1::WorkerStatus> = p.workers.iter().filter(|x| x.id == me).collect();
    assert_eq!(mine.len(), 1, "{:?}", p.workers);
    assert_eq!(mine[0].traversal, "ray-query");
    assert_eq!(mine[0].adapter, "none");
    run.task.await.unwrap().unwrap();
}

/// Protocol 1 sent the scene settings as text: such a worker cannot read this master's typed fields
/// and is refused by name, with what to do; the settings it would get arrive typed and whole.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn old_workers_are_refused_and_the_settings_arrive_typed() {
    let mut args = small("2s");
    args.scene.camera_path = Some("0,1,3.5,0,1,0;1,1,3,0,1,0".into());
    args.scene.materials = Some("lambert".into());
    let want = args.resolve().unwrap().settings;
    let run = start(args, Timing::default(), None, false).await;
    let (mut w, _) = clients(&run.url, TOKEN).await;
    let old = w
        .register(v1::RegisterRequest {
            name: "old".into(),
            protocol: 1,
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(old.code(), Code::Unimplemented);
    assert!(
        old.message().contains("protocol 1")
            && old
                .message()
                .contains(&format!("this master {PROTOCOL_VERSION}"))
            && old.message().contains("update the worker"),
        "{}",
        old.message()
    );
    let (_, _, info) = register(&mut w).await;
    assert_eq!(info.camera_keys.len(), 2);
    let got = gridlight_proto::settings::SceneSettings::from_wire(&info).unwrap();
    assert_eq!(
        got,
        gridlight_proto::settings::SceneSettings {
            scene: "builtin:cornell".into(),
            ..want
        }
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scene_served_by_hash_in_chunks() {
    let dir = tempfile::tempdir().unwrap();
    let bin = vec![7u8; 5 << 20]; // larger than one chunk
    std::fs::write(dir.path().join("m.bin"), &bin).unwrap();
    let json = format!(
        r#"{{"asset":{{"version":"2.0"}},"buffers":[{{"uri":"m.bin","byteLength":{}}}]}}"#,
        bin.len()
    );
    std::fs::write(dir.path().join("s.gltf"), &json).unwrap();
    let mut args = small("2s");
    args.scene.scene = Some(dir.path().join("s.gltf").display().to_string());
    let run = start(args, Timing::default(), None, false).await;
    let (mut w, _) = clients(&run.url, TOKEN).await;
    let (_, _, info) = register(&mut w).await;
    assert_eq!(info.entry, "s.gltf");
    let mut bytes = Vec::new();
    while (bytes.len() as u64) < info.bundle_size {
        let c = w
            .fetch_scene(v1::FetchSceneRequest {
                bundle_sha256: info.bundle_sha256.clone(),
                offset: bytes.len() as u64,
                length: gridlight_proto::MAX_CHUNK,
            })
            .await
            .unwrap()
            .into_inner();
        assert!(c.data.len() <= gridlight_proto::MAX_CHUNK as usize);
        bytes.extend_from_slice(&c.data);
    }
    assert_eq!(sha256_hex(&bytes), info.bundle_sha256);
    let b = Bundle::decode(&bytes).unwrap();
    assert_eq!(b.files[1], ("m.bin".to_string(), bin));
    let e = w
        .fetch_scene(v1::FetchSceneRequest {
            bundle_sha256: "00".repeat(32),
            offset: 0,
            length: 10,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    let e = w
        .fetch_scene(v1::FetchSceneRequest {
            bundle_sha256: info.bundle_sha256.clone(),
            offset: 0,
            length: u32::MAX,
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange);
    run.task.await.unwrap().unwrap();
}

/// A master that stops mid-run (its task aborted: no outputs, no clean close) and is resumed: workers of
/// the old session are refused, and no pixel ever holds more samples than the passes handed out allow.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn resumed_run_never_counts_a_sample_twice() {
    let run = start(small("8s"), Timing::default(), None, false).await;
    let (mut w, _) = clients(&run.url, TOKEN).await;
    let (session, me, scene_before) = register(&mut w).await;
    let mut held = None;
    for i in 0..40 {
        let j = job(&mut w, session, me).await;
        if i == 25 {
            held = Some(j); // in flight when the master dies
            break;
        }
        assert!(
            w.submit_result(result(session, me, &j, 1.0))
                .await
                .unwrap()
                .into_inner()
                .accepted
        );
    }
    run.task.abort();
    let _ = run.task.await;
    let out = run.out;
    // No --deadline: the stored absolute deadline holds.
    let resumed = start(RunArgs::default(), Timing::default(), Some(out), true).await;
    let (mut w2, _) = clients(&resumed.url, TOKEN).await;
    // The old session's result is refused by the new master.
    let e = w2
        .submit_result(result(session, me, held.as_ref().unwrap(), 1.0))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    let (s2, me2, scene_after) = register(&mut w2).await;
    assert_ne!(s2, session);
    // Workers of the resumed run render exactly the scene of the first (same frames, seed, settings,
    // bundle): with the renderer's range invariance, every sample after the resume has the value it
    // would have had before.
    assert_eq!(scene_after, scene_before);
    loop {
        let r = w2
            .get_job(v1::GetJobRequest {
                session: s2,
                worker_id: me2,
            })
            .await;
        let Ok(r) = r else { break };
        match r.into_inner().reply.unwrap() {
            v1::get_job_reply::Reply::Job(j) => {
                if w2.submit_result(result(s2, me2, &j, 1.0)).await.is_err() {
                    break;
                }
            }
            v1::get_job_reply::Reply::RetryAfterMs(ms) => {
                tokio::time::sleep(Duration::from_millis(ms as u64)).await
            }
            v1::get_job_reply::Reply::Stop(_) => break,
        }
    }
    let s = resumed.task.await.unwrap().unwrap();
    let store = Store::open(&resumed.out.path().join(STORE_FILE)).unwrap();
    let total: u64 = store.records().iter().map(|r| r.count as u64).sum();
    assert_eq!(total, s.accounting.samples_accepted);
    assert!(s.accounting.samples_accepted > 0);
    let max = store.records().iter().map(|r| r.count).max().unwrap() as u64;
    assert!(
        max <= s.passes * s.spp_per_pass as u64,
        "a pixel has {max} samples after {} passes",
        s.passes
    );
    // Every result carried radiance 1 per sample: sums and counts moved together.
    assert!(
        store
            .records()
            .iter()
            .all(|r| r.count == 0 || (r.sum[0] / r.count as f32 - 1.0).abs() < 1e-5)
    );
}

/// TLS end to end: a worker trusting the master's CA registers; a plaintext client gets nowhere.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_end_to_end() {
    let ck = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (cert, key) = (dir.path().join("cert.pem"), dir.path().join("key.pem"));
    std::fs::write(&cert, ck.cert.pem()).unwrap();
    std::fs::write(&key, ck.signing_key.serialize_pem()).unwrap();
    let out = tempfile::tempdir().unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    let cfg = ServeConfig {
        spec: small("3s").resolve().unwrap(),
        resume: false,
        out: out.path().to_path_buf(),
        token: Token::new(TOKEN, "test").unwrap(),
        tls: Some(gridlight_master::control::serve::TlsFiles { cert, key }),
        timing: Timing::default(),
        sizing: JobSizing::default(),
        linger: Duration::from_millis(100),
        grid: Box::new(gridlight_master::control::transport::RealGrid),
    };
    let task = tokio::spawn(Server::prepare(cfg, listener).unwrap().run());
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(ck.cert.pem()))
        .domain_name("localhost");
    let ch = Channel::from_shared(format!("https://127.0.0.1:{port}"))
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let t = Token::new(TOKEN, "test").unwrap();
    let mut w = WorkerClient::with_interceptor(ch, t.client_interceptor());
    let (session, id, _) = register(&mut w).await;
    assert!(job(&mut w, session, id).await.spp >= 1);
    // Plaintext against the TLS port fails (at connect or at the first call).
    let plain = async {
        let ch = Channel::from_shared(format!("http://127.0.0.1:{port}"))
            .ok()?
            .connect()
            .await
            .ok()?;
        WorkerClient::with_interceptor(ch, t.client_interceptor())
            .register(v1::RegisterRequest {
                protocol: PROTOCOL_VERSION,
                ..Default::default()
            })
            .await
            .ok()
    };
    assert!(
        tokio::time::timeout(Duration::from_secs(5), plain)
            .await
            .ok()
            .flatten()
            .is_none()
    );
    task.await.unwrap().unwrap();
}

/// A virtual grid served to one synthetic "real worker" whose every sample costs `rays_per_sample`
/// rays; returns the summary once the run is over.
async fn virtual_run(
    args: RunArgs,
    grid: gridlight_master::control::virtual_grid::VirtualGridConfig,
    rays_per_sample: u64,
) -> gridlight_frames::Summary {
    let out = tempfile::tempdir().unwrap();
    let deadline = 2.0;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let cfg = ServeConfig {
        spec: args.resolve().unwrap(),
        resume: false,
        out: out.path().to_path_buf(),
        token: Token::new(TOKEN, "test").unwrap(),
        tls: None,
        timing: Timing {
            heartbeat_interval: 1.0,
            heartbeat_timeout: deadline / 10.0,
            lease_factor: 4.0,
            lease_min: deadline / 4.0,
            retry_min: 0.0,
            retry_max: 1.0,
        },
        sizing: JobSizing {
            min_pixels: 16,
            target_seconds: deadline / 40.0,
            initial_rate: 1e5,
            ..JobSizing::default()
        },
        linger: Duration::from_millis(100),
        grid: Box::new(gridlight_master::control::virtual_grid::SimulatedGrid::new(
            grid,
        )),
    };
    let server = Server::prepare(cfg, listener).unwrap();
    let url = format!("http://{}", server.local_addr().unwrap());
    let task = tokio::spawn(server.run());
    let (mut w, _) = clients(&url, TOKEN).await;
    let (session, worker_id, _) = register(&mut w).await;
    loop {
        let reply = w
            .get_job(v1::GetJobRequest { session, worker_id })
            .await
            .unwrap()
            .into_inner()
            .reply
            .unwrap();
        let j = match reply {
            v1::get_job_reply::Reply::Job(j) => j,
            v1::get_job_reply::Reply::Stop(_) => break,
            v1::get_job_reply::Reply::RetryAfterMs(ms) => {
                panic!("a virtual grid never waits ({ms} ms)")
            }
        };
        let mut r = result(session, worker_id, &j, 1.0);
        let samples = r.work.as_ref().unwrap().samples;
        r.work.as_mut().unwrap().rays = samples * rays_per_sample;
        w.submit_result(r).await.unwrap();
    }
    task.await.unwrap().unwrap()
}

fn grid(speeds: Vec<f64>) -> gridlight_master::control::virtual_grid::VirtualGridConfig {
    gridlight_master::control::virtual_grid::VirtualGridConfig {
        speeds,
        rays_per_second: 1e6,
        frame_cost: Vec::new(),
        depart_at: None,
        probe_at: Vec::new(),
        probe: None,
        tape: None,
    }
}

/// Virtual time is work over speed: four speed-1 workers at 10⁶ rays/s and 10 rays per sample do
/// 4 × 10⁵ samples per virtual second, whatever the host's speed; the same run twice is the same run.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_virtual_grid_advances_by_work_over_speed() {
    let args = RunArgs {
        deadline: Some("2s".into()),
        ..small("2s")
    };
    let a = virtual_run(args.clone(), grid(vec![1.0; 4]), 10).await;
    let expected = 4.0 * 1e5 * 2.0;
    let got = a.accounting.samples_accepted as f64;
    assert!(
        (got - expected).abs() <= 0.05 * expected,
        "{got} samples accepted, {expected} expected"
    );
    assert_eq!(a.clock, "virtual");
    assert!(a.overshoot_s <= 1e-9, "{}", a.overshoot_s);
    let b = virtual_run(args.clone(), grid(vec![1.0; 4]), 10).await;
    assert_eq!(a.accounting.samples_accepted, b.accounting.samples_accepted);
    assert_eq!(a.frame_mean_spp, b.frame_mean_spp);
    assert_eq!(a.passes, b.passes);

    // Half the speed on two of the workers: three quarters of the work.
    let slow = virtual_run(args.clone(), grid(vec![1.0, 1.0, 0.5, 0.5]), 10).await;
    let q = slow.accounting.samples_accepted as f64 / got;
    assert!(
        (0.7..=0.8).contains(&q),
        "speeds 1,1,0.5,0.5 did {q} of the work"
    );

    // Every worker gone at half time: about half the work, the rest of their jobs lost.
    let mut g = grid(vec![1.0; 4]);
    g.depart_at = Some(1.0);
    let gone = virtual_run(args.clone(), g, 10).await;
    let q = gone.accounting.samples_accepted as f64 / got;
    assert!(
        (0.4..=0.55).contains(&q),
        "departure at T/2 kept {q} of the work"
    );
    assert!(
        gone.accounting.samples_lost > 0,
        "the jobs in flight at the departure are lost"
    );

    // A frame ten times costlier takes a larger share of the time, so fewer samples in all.
    let mut g = grid(vec![1.0; 4]);
    g.frame_cost = vec![1.0, 10.0, 1.0, 1.0];
    let costly = virtual_run(args, g, 10).await;
    // MQS spreads samples evenly: total work = samples × mean cost (13/4) → ≈ 1/3.25 of the samples.
    let q = costly.accounting.samples_accepted as f64 / got;
    assert!(
        (0.25..=0.36).contains(&q),
        "a 10× frame kept {q} of the samples"
    );
}

/// A run whose store is far larger than memory (frames spread over the whole file): a monitor's
/// preview reads every step-th pixel (about 2^16 of them) beside the ingestion thread and answers at
/// that size; without `preview` the frame comes whole. The preview's pixels are the whole frame's.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn previews_of_a_paper_sized_store_read_a_subset_of_the_pixels() {
    // 640×480 × 24 = 7.4 M pixels, 147 MB of records: over the store's 128 MiB resident budget.
    let args = RunArgs {
        scene: SceneFlags {
            frames: Some("0..24".into()),
            width: Some(640),
            height: Some(480),
            ..SceneFlags::default()
        },
        deadline: Some("8s".into()),
        ..RunArgs::default()
    };
    let run = start(args, Timing::default(), None, false).await;
    let (mut w, mut m) = clients(&run.url, TOKEN).await;
    let (session, me, _) = register(&mut w).await;
    for _ in 0..20 {
        let j = job(&mut w, session, me).await;
        let r = w.submit_result(result(session, me, &j, 0.5)).await.unwrap();
        assert!(r.into_inner().accepted);
    }
    let ask = |preview: bool| v1::FrameRequest {
        frame: 7,
        width: 640,
        height: 480,
        format: v1::FrameFormat::RgbF16 as i32,
        ev: 0.0,
        preview,
    };
    // Results are applied behind a queue: read until two whole frames agree.
    let mut whole = m.get_frame(ask(false)).await.unwrap().into_inner();
    let mut preview;
    loop {
        preview = m.get_frame(ask(true)).await.unwrap().into_inner();
        let again = m.get_frame(ask(false)).await.unwrap().into_inner();
        if again.spp == whole.spp {
            break;
        }
        whole = again;
    }
    assert_eq!((whole.width, whole.height), (640, 480));
    assert!(whole.spp.iter().any(|&s| s > 0.0), "frame 7 has samples");
    // ⌈√(640·480 / 2^16)⌉ = 3: one pixel in the middle of each 3×3 block.
    assert_eq!((preview.width, preview.height), (214, 160));
    for j in 0..160usize {
        for i in 0..214usize {
            let (x, y) = ((3 * i + 1).min(639), (3 * j + 1).min(479));
            assert_eq!(
                preview.spp[j * 214 + i],
                whole.spp[y * 640 + x],
                "preview pixel ({i}, {j})"
            );
        }
    }
    let e = m
        .get_frame(v1::FrameRequest {
            frame: 24,
            ..ask(true)
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::OutOfRange);
    run.task.abort();
}
