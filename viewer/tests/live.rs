//! The live client against an in-process monitor service on 127.0.0.1: progress arrives, frames come
//! on request, a refused token is reported once, and a master that appears late is reconnected to.

use std::time::{Duration, Instant};

use gridlight_proto::auth::Token;
use gridlight_proto::v1::{self, monitor_server};
use gridlight_viewer::live::{Connection, Event, Live};
use tonic::{Request, Response, Status};

const TOKEN: &str = "viewer-test-token";

#[derive(Clone)]
struct FakeMonitor;

#[tonic::async_trait]
impl monitor_server::Monitor for FakeMonitor {
    type ProgressStream =
        tokio_stream::wrappers::ReceiverStream<Result<v1::ProgressUpdate, Status>>;

    async fn progress(
        &self,
        _: Request<v1::ProgressRequest>,
    ) -> Result<Response<Self::ProgressStream>, Status> {
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            for i in 0.. {
                let p = v1::ProgressUpdate {
                    method: "mqs".into(),
                    frames: 3,
                    passes: i,
                    ..Default::default()
                };
                if tx.send(Ok(p)).await.is_err() {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        });
        Ok(Response::new(tokio_stream::wrappers::ReceiverStream::new(
            rx,
        )))
    }

    async fn get_frame(
        &self,
        r: Request<v1::FrameRequest>,
    ) -> Result<Response<v1::FrameImage>, Status> {
        let r = r.into_inner();
        Ok(Response::new(v1::FrameImage {
            frame: r.frame,
            width: 2,
            height: 1,
            format: r.format,
            data: vec![1, 2, 3, 255, 4, 5, 6, 255].into(),
            spp: vec![3.0, 4.0],
            error: vec![0.25, 0.0],
        }))
    }
}

fn serve(listener: std::net::TcpListener) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async move {
            listener.set_nonblocking(true).unwrap();
            let l = tokio::net::TcpListener::from_std(listener).unwrap();
            let svc = tonic::service::interceptor::InterceptedService::new(
                monitor_server::MonitorServer::new(FakeMonitor),
                Token::new(TOKEN, "test").unwrap().server_interceptor(),
            );
            let _ = tonic::transport::Server::builder()
                .add_service(svc)
                .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(l))
                .await;
        });
    })
}

/// Events until `want` returns true or 10 s pass.
fn wait(live: &mut Live, mut want: impl FnMut(&Event) -> bool) -> Vec<Event> {
    let start = Instant::now();
    let mut seen = Vec::new();
    while start.elapsed() < Duration::from_secs(10) {
        match live.poll() {
            Some(e) => {
                let done = want(&e);
                seen.push(e);
                if done {
                    return seen;
                }
            }
            None => std::thread::sleep(Duration::from_millis(10)),
        }
    }
    panic!("timed out; saw {seen:?}");
}

#[test]
fn progress_flows_and_frames_come_on_request() {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", l.local_addr().unwrap());
    let _server = serve(l);
    let mut live = Live::connect(url, Token::new(TOKEN, "test").unwrap()).unwrap();
    wait(&mut live, |e| {
        matches!(e, Event::Connection(Connection::Connected))
    });
    wait(
        &mut live,
        |e| matches!(e, Event::Progress(p) if p.passes >= 2),
    );
    assert!(live.request(v1::FrameRequest {
        frame: 7,
        width: 2,
        height: 1,
        format: v1::FrameFormat::Rgba8 as i32,
        ev: 0.0,
        preview: false,
    }));
    let seen = wait(&mut live, |e| matches!(e, Event::Frame(_)));
    let Some(Event::Frame(f)) = seen.last() else {
        unreachable!()
    };
    assert_eq!(
        (f.frame, f.width, f.height, f.spp.clone()),
        (7, 2, 1, vec![3.0, 4.0])
    );
}

#[test]
fn a_wrong_token_is_reported_and_not_retried() {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", l.local_addr().unwrap());
    let _server = serve(l);
    let mut live = Live::connect(url, Token::new("not-the-token", "test").unwrap()).unwrap();
    wait(&mut live, |e| {
        matches!(e, Event::Connection(Connection::Unauthenticated))
    });
    std::thread::sleep(Duration::from_millis(600));
    let mut after = Vec::new();
    while let Some(e) = live.poll() {
        after.push(e);
    }
    assert!(
        !after
            .iter()
            .any(|e| matches!(e, Event::Connection(Connection::Connecting))),
        "retried after a refused token: {after:?}"
    );
}

#[test]
fn a_master_that_comes_up_late_is_reconnected_to() {
    let port = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let url = format!("http://127.0.0.1:{port}");
    let mut live = Live::connect(url, Token::new(TOKEN, "test").unwrap()).unwrap();
    wait(&mut live, |e| {
        matches!(e, Event::Connection(Connection::Lost(_)))
    });
    let _server = serve(std::net::TcpListener::bind(("127.0.0.1", port)).unwrap());
    wait(&mut live, |e| {
        matches!(e, Event::Connection(Connection::Connected))
    });
    wait(&mut live, |e| matches!(e, Event::Progress(_)));
}
