//! A real `gridlight-worker connect` given bad jobs by the real master (in-process on 127.0.0.1:0): a
//! proxy between them damages the first jobs one way each — 0 spp, a sample range past 2^32, a ragged
//! pixel list, a pixel outside the volume (u32::MAX, and W·H·F, the first index past it), a ragged
//! first-sample list, one with more entries than pixels, and one whose last range ends at 2^32. The
//! worker refuses each with `RefuseJob` (the master ends that lease at once, its samples lost) and
//! renders every job after them; the run's accounting holds.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use gridlight_frames::WorkerReport;
use gridlight_master::control::coord::Timing;
use gridlight_master::control::serve::{ServeConfig, Server};
use gridlight_master::control::spec::RunArgs;
use gridlight_master::sched::JobSizing;
use gridlight_proto::auth::{Attach, Token};
use gridlight_proto::settings::SceneFlags;
use gridlight_proto::v1::{
    self,
    worker_client::WorkerClient,
    worker_server::{Worker, WorkerServer},
};
use gridlight_tests::{bin, check_counts};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::{Request, Response, Status};

const TOKEN: &str = "worker-test-token-0123456789";

/// The run's image size and frame count, and its volume W·H·F.
const W: u32 = 16;
const H: u32 = 12;
const F: u32 = 4;
const VOLUME: u32 = W * H * F;
// Named in the refusal `damage` expects.
const _: () = assert!(VOLUME == 768);

/// How the proxy damages the n-th job it passes on (the first [`DAMAGES`]), and what the worker must
/// say.
fn damage(n: usize, job: &mut v1::Job) -> Option<&'static str> {
    let pixels = job.pixels.len() / 4;
    let firsts = |v: Vec<u32>| -> Vec<u8> { v.iter().flat_map(|f| f.to_le_bytes()).collect() };
    match n {
        0 => {
            job.spp = 0;
            Some("0 samples")
        }
        1 => {
            job.first_sample = u32::MAX;
            Some("overflow")
        }
        2 => {
            // One byte more: not a whole number of u32 indices.
            let mut p = job.pixels.to_vec();
            p.push(7);
            job.pixels = p.into();
            Some("not a whole number")
        }
        3 => {
            let mut p = job.pixels.to_vec();
            p[..4].copy_from_slice(&u32::MAX.to_le_bytes());
            job.pixels = p.into();
            Some("outside the")
        }
        4 => {
            // The first index past the volume (W·H·F), not only the largest u32: an off-by-one in
            // the bound shows here.
            let mut p = job.pixels.to_vec();
            let k = p.len() - 4;
            p[k..].copy_from_slice(&VOLUME.to_le_bytes());
            job.pixels = p.into();
            Some("pixel 768 is outside the 16x12x4 volume")
        }
        5 => {
            // Per-pixel first samples whose bytes are not a whole number of u32s.
            let mut f = firsts(vec![0; pixels]);
            f.extend_from_slice(&[1, 2]);
            job.first_samples = f.into();
            Some("the first-sample list")
        }
        6 => {
            // One first sample more than the job has pixels.
            job.first_samples = firsts(vec![0; pixels + 1]).into();
            Some("the job names first samples for")
        }
        7 => {
            // The last pixel's range ends exactly at 2^32: one past the last sample index.
            let mut f = vec![3; pixels];
            f[pixels - 1] = u32::MAX - job.spp + 1;
            job.first_samples = firsts(f).into();
            Some("the first sample")
        }
        _ => None,
    }
}

/// Jobs the proxy damages, one way each.
const DAMAGES: usize = 8;

#[derive(Default)]
struct Seen {
    jobs: usize,
    /// (job, what the worker must say) for every damaged job.
    damaged: Vec<(u64, &'static str)>,
    /// (job, reason, the master's answer) for every refusal the worker sent.
    refusals: Vec<(u64, String, Result<(), tonic::Code>)>,
    results: usize,
    /// RegisterRequest.traversal of every registration.
    traversals: Vec<String>,
}

struct Proxy {
    master: WorkerClient<InterceptedService<Channel, Attach>>,
    seen: Arc<Mutex<Seen>>,
}

#[tonic::async_trait]
impl Worker for Proxy {
    async fn register(
        &self,
        r: Request<v1::RegisterRequest>,
    ) -> Result<Response<v1::RegisterReply>, Status> {
        let r = r.into_inner();
        self.seen
            .lock()
            .unwrap()
            .traversals
            .push(r.traversal.clone());
        self.master.clone().register(r).await
    }
    async fn fetch_scene(
        &self,
        r: Request<v1::FetchSceneRequest>,
    ) -> Result<Response<v1::SceneChunk>, Status> {
        self.master.clone().fetch_scene(r.into_inner()).await
    }
    async fn get_job(
        &self,
        r: Request<v1::GetJobRequest>,
    ) -> Result<Response<v1::GetJobReply>, Status> {
        let mut reply = self
            .master
            .clone()
            .get_job(r.into_inner())
            .await?
            .into_inner();
        if let Some(v1::get_job_reply::Reply::Job(job)) = &mut reply.reply {
            let mut seen = self.seen.lock().unwrap();
            let n = seen.jobs;
            seen.jobs += 1;
            if let Some(says) = damage(n, job) {
                seen.damaged.push((job.job_id, says));
            }
        }
        Ok(Response::new(reply))
    }
    async fn submit_result(
        &self,
        r: Request<v1::SubmitResultRequest>,
    ) -> Result<Response<v1::SubmitResultReply>, Status> {
        let reply = self.master.clone().submit_result(r.into_inner()).await?;
        self.seen.lock().unwrap().results += 1;
        Ok(reply)
    }
    async fn heartbeat(
        &self,
        r: Request<v1::HeartbeatRequest>,
    ) -> Result<Response<v1::HeartbeatReply>, Status> {
        self.master.clone().heartbeat(r.into_inner()).await
    }
    async fn leave(
        &self,
        r: Request<v1::LeaveRequest>,
    ) -> Result<Response<v1::LeaveReply>, Status> {
        self.master.clone().leave(r.into_inner()).await
    }
    async fn refuse_job(
        &self,
        r: Request<v1::RefuseJobRequest>,
    ) -> Result<Response<v1::RefuseJobReply>, Status> {
        let r = r.into_inner();
        let (job, reason) = (r.job_id, r.reason.clone());
        let answer = self.master.clone().refuse_job(r).await;
        self.seen.lock().unwrap().refusals.push((
            job,
            reason,
            answer.as_ref().map(|_| ()).map_err(|s| s.code()),
        ));
        answer
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_refuses_bad_jobs_and_goes_on_with_the_next() {
    let out = tempfile::tempdir().unwrap();
    let args = RunArgs {
        scene: SceneFlags {
            frames: Some(format!("0..{F}")),
            width: Some(W),
            height: Some(H),
            ..SceneFlags::default()
        },
        deadline: Some("12s".into()),
        ..RunArgs::default()
    };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let server = Server::prepare(
        ServeConfig {
            spec: args.resolve().unwrap(),
            resume: false,
            out: out.path().to_path_buf(),
            token: Token::new(TOKEN, "test").unwrap(),
            tls: None,
            timing: Timing::default(),
            sizing: JobSizing {
                min_pixels: 16,
                ..JobSizing::default()
            },
            linger: Duration::from_millis(500),
            grid: Box::new(gridlight_master::control::transport::RealGrid),
        },
        listener,
    )
    .unwrap();
    let master_url = format!("http://{}", server.local_addr().unwrap());
    let run = tokio::spawn(server.run());

    let ch = Channel::from_shared(master_url)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let token = Token::new(TOKEN, "test").unwrap();
    let seen = Arc::new(Mutex::new(Seen::default()));
    let proxy = Proxy {
        master: WorkerClient::with_interceptor(ch, token.client_interceptor()),
        seen: seen.clone(),
    };
    let proxy_listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let proxy_url = format!("http://{}", proxy_listener.local_addr().unwrap());
    tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(WorkerServer::new(proxy))
            .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(
                proxy_listener,
            )),
    );

    let token_file = out.path().join("token");
    std::fs::write(&token_file, TOKEN).unwrap();
    let worker = tokio::process::Command::new(bin("gridlight-worker"))
        .args(["connect", "--master", &proxy_url, "--token-file"])
        .arg(&token_file)
        .arg("--cache")
        .arg(out.path().join("cache"))
        .arg("--report")
        .arg(out.path().join("report.json"))
        .stderr(std::process::Stdio::piped())
        .kill_on_drop(true)
        .output();
    let worker = tokio::time::timeout(Duration::from_secs(120), worker)
        .await
        .expect("the worker ends with the run")
        .unwrap();
    let log = String::from_utf8_lossy(&worker.stderr).to_string();
    assert!(worker.status.success(), "the worker failed: {log}");
    let summary = run.await.unwrap().unwrap();

    let report = WorkerReport::read(&out.path().join("report.json")).unwrap();
    let seen = seen.lock().unwrap();
    assert_eq!(
        seen.damaged.len(),
        DAMAGES,
        "the proxy damaged {DAMAGES} jobs"
    );
    assert!(
        seen.jobs > DAMAGES && seen.results >= seen.jobs - DAMAGES - 1,
        "after the bad jobs the worker rendered the rest: {} jobs, {} results",
        seen.jobs,
        seen.results
    );
    for (job, says) in &seen.damaged {
        let Some((_, reason, answer)) = seen.refusals.iter().find(|r| r.0 == *job) else {
            panic!(
                "job {job} was not refused; refusals {:?}; log {log}",
                seen.refusals
            );
        };
        assert!(
            reason.contains(says),
            "job {job}: refused for {reason:?}, not {says:?}"
        );
        assert_eq!(*answer, Ok(()), "the master took the refusal of job {job}");
        // The worker's own report names the job and the same reason.
        assert!(
            report
                .jobs_refused
                .iter()
                .any(|r| r.job == *job && r.reason == *reason),
            "job {job} is not in the worker's report: {report:?}"
        );
    }
    assert_eq!(
        seen.refusals.len(),
        DAMAGES,
        "only the damaged jobs were refused: {:?}",
        seen.refusals
    );
    assert_eq!(report.jobs_refused.len(), DAMAGES, "{report:?}");
    // It said at Register which traversal `--traversal auto` took, as its log does.
    assert_eq!(seen.traversals.len(), 1, "{:?}", seen.traversals);
    let t = &seen.traversals[0];
    assert!(
        ["software", "ray-query"].contains(&t.as_str())
            && log.contains(&format!("(traversal {t})")),
        "registered with traversal {t:?}; log {log}"
    );
    assert!(
        report.finished && report.registrations.len() == 1,
        "{report:?}"
    );
    assert_eq!(
        report.results_accepted + report.results_rejected,
        seen.results as u64,
        "every result the master answered is in the report: {report:?}"
    );
    // Their samples were lost at once (not when the lease ran out), and everything else adds up.
    assert!(summary.accounting.samples_lost > 0);
    assert!(summary.accounting.samples_accepted > 0);
    check_counts(out.path());
}

/// A master of another protocol version: it answers every registration as a version mismatch
/// (`code`), and counts them.
struct OtherVersion {
    code: tonic::Code,
    registrations: Arc<Mutex<u32>>,
}

#[tonic::async_trait]
impl Worker for OtherVersion {
    async fn register(
        &self,
        _: Request<v1::RegisterRequest>,
    ) -> Result<Response<v1::RegisterReply>, Status> {
        *self.registrations.lock().unwrap() += 1;
        Err(Status::new(
            self.code,
            "worker speaks protocol 3, this master 4: update the worker",
        ))
    }
    async fn fetch_scene(
        &self,
        _: Request<v1::FetchSceneRequest>,
    ) -> Result<Response<v1::SceneChunk>, Status> {
        Err(Status::unimplemented("not this master"))
    }
    async fn get_job(
        &self,
        _: Request<v1::GetJobRequest>,
    ) -> Result<Response<v1::GetJobReply>, Status> {
        Err(Status::unimplemented("not this master"))
    }
    async fn submit_result(
        &self,
        _: Request<v1::SubmitResultRequest>,
    ) -> Result<Response<v1::SubmitResultReply>, Status> {
        Err(Status::unimplemented("not this master"))
    }
    async fn heartbeat(
        &self,
        _: Request<v1::HeartbeatRequest>,
    ) -> Result<Response<v1::HeartbeatReply>, Status> {
        Err(Status::unimplemented("not this master"))
    }
    async fn leave(
        &self,
        _: Request<v1::LeaveRequest>,
    ) -> Result<Response<v1::LeaveReply>, Status> {
        Err(Status::unimplemented("not this master"))
    }
    async fn refuse_job(
        &self,
        _: Request<v1::RefuseJobRequest>,
    ) -> Result<Response<v1::RefuseJobReply>, Status> {
        Err(Status::unimplemented("not this master"))
    }
}

/// A worker refused for its protocol version exits at once with the master's words — whether the
/// master says it as this one does (UNIMPLEMENTED) or as masters before protocol 2 did
/// (FAILED_PRECONDITION, on which a worker used to re-register in a tight loop) — after one
/// registration, never registered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_of_another_protocol_version_exits_with_the_reason() {
    for code in [tonic::Code::Unimplemented, tonic::Code::FailedPrecondition] {
        let out = tempfile::tempdir().unwrap();
        let registrations = Arc::new(Mutex::new(0));
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let url = format!("http://{}", listener.local_addr().unwrap());
        let master = OtherVersion {
            code,
            registrations: registrations.clone(),
        };
        let server = tokio::spawn(
            tonic::transport::Server::builder()
                .add_service(WorkerServer::new(master))
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)),
        );
        let token_file = out.path().join("token");
        std::fs::write(&token_file, TOKEN).unwrap();
        let worker = tokio::process::Command::new(bin("gridlight-worker"))
            .args(["connect", "--master", &url, "--token-file"])
            .arg(&token_file)
            .arg("--cache")
            .arg(out.path().join("cache"))
            .arg("--report")
            .arg(out.path().join("report.json"))
            .stderr(std::process::Stdio::piped())
            .kill_on_drop(true)
            .output();
        let worker = tokio::time::timeout(Duration::from_secs(60), worker)
            .await
            .expect("the worker gives up at once")
            .unwrap();
        server.abort();
        let log = String::from_utf8_lossy(&worker.stderr).to_string();
        assert!(
            !worker.status.success(),
            "{code:?}: the worker succeeded: {log}"
        );
        assert!(
            log.contains("this master 4: update the worker"),
            "{code:?}: the worker does not say why: {log}"
        );
        assert_eq!(*registrations.lock().unwrap(), 1, "{code:?}: {log}");
        let report = WorkerReport::read(&out.path().join("report.json")).unwrap();
        assert!(
            report.registrations.is_empty() && !report.finished,
            "{code:?}: {report:?}"
        );
    }
}
