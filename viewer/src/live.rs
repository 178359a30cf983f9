//! Following a live run (`gridlight-viewer --master URL`): a named background thread with its own tokio
//! runtime streams the monitor's progress and fetches the frames the UI asks for, over bounded channels
//! so neither side ever blocks the other. A lost connection is reported and retried with backoff.

use std::time::Duration;

use gridlight_proto::auth::Token;
use gridlight_proto::v1::{self, monitor_client::MonitorClient};
use tokio::sync::mpsc;
use tonic::transport::Channel;

/// What the UI hears.
#[derive(Clone, Debug)]
pub enum Event {
    Connection(Connection),
    Progress(Box<v1::ProgressUpdate>),
    Frame(Box<v1::FrameImage>),
}

#[derive(Clone, Debug, PartialEq)]
pub enum Connection {
    Connecting,
    Connected,
    /// Lost or refused, with the reason; retrying.
    Lost(String),
    /// The token was refused: retrying would not help.
    Unauthenticated,
}

/// The UI's side: ask for frames, read events without waiting.
#[derive(Debug)]
pub struct Live {
    requests: mpsc::Sender<v1::FrameRequest>,
    events: mpsc::Receiver<Event>,
    _thread: std::thread::JoinHandle<()>,
}

impl Live {
    /// Starts following `url`.
    pub fn connect(url: String, token: Token) -> std::io::Result<Live> {
        let (req_tx, req_rx) = mpsc::channel(4);
        let (ev_tx, ev_rx) = mpsc::channel(64);
        let thread = std::thread::Builder::new()
            .name("viewer-network".into())
            .spawn(move || {
                let rt = match tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                {
                    Ok(rt) => rt,
                    Err(e) => {
                        let _ = ev_tx.blocking_send(Event::Connection(Connection::Lost(format!(
                            "no runtime: {e}"
                        ))));
                        return;
                    }
                };
                rt.block_on(follow(url, token, req_rx, ev_tx));
            })?;
        Ok(Live {
            requests: req_tx,
            events: ev_rx,
            _thread: thread,
        })
    }

    /// Asks for a frame; `false` when a request is already queued (ask again next frame).
    pub fn request(&self, r: v1::FrameRequest) -> bool {
        self.requests.try_send(r).is_ok()
    }

    /// The next event, if one is waiting.
    pub fn poll(&mut self) -> Option<Event> {
        self.events.try_recv().ok()
    }
}

async fn follow(
    url: String,
    token: Token,
    mut requests: mpsc::Receiver<v1::FrameRequest>,
    events: mpsc::Sender<Event>,
) {
    let mut backoff = Duration::from_millis(200);
    loop {
        if events.is_closed() {
            return;
        }
        let _ = events.try_send(Event::Connection(Connection::Connecting));
        match session(&url, &token, &mut requests, &events).await {
            Ok(()) => return, // the UI is gone
            Err(status) if status.code() == tonic::Code::Unauthenticated => {
                let _ = events
                    .send(Event::Connection(Connection::Unauthenticated))
                    .await;
                return;
            }
            Err(status) => {
                let _ = events
                    .send(Event::Connection(Connection::Lost(
                        status.message().to_string(),
                    )))
                    .await;
            }
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}

/// One connection: progress stream and frame requests until either fails. `Ok` when the UI has gone.
async fn session(
    url: &str,
    token: &Token,
    requests: &mut mpsc::Receiver<v1::FrameRequest>,
    events: &mpsc::Sender<Event>,
) -> Result<(), tonic::Status> {
    let channel = Channel::from_shared(url.to_string())
        .map_err(|e| tonic::Status::invalid_argument(format!("{url}: {e}")))?
        .connect_timeout(Duration::from_secs(5))
        .connect()
        .await
        .map_err(|e| tonic::Status::unavailable(format!("{url}: {e}")))?;
    let mut client = MonitorClient::with_interceptor(channel, token.client_interceptor())
        .max_decoding_message_size(gridlight_proto::MAX_MESSAGE_BYTES);
    let mut stream = client
        .progress(v1::ProgressRequest { interval_ms: 250 })
        .await?
        .into_inner();
    if events
        .send(Event::Connection(Connection::Connected))
        .await
        .is_err()
    {
        return Ok(());
    }
    loop {
        tokio::select! {
            m = stream.message() => match m? {
                Some(p) => {
                    // A full queue drops a progress report (a newer one follows), never blocks.
                    if let Err(mpsc::error::TrySendError::Closed(_)) =
                        events.try_send(Event::Progress(Box::new(p)))
                    {
                        return Ok(());
                    }
                }
                None => return Err(tonic::Status::unavailable("the master ended the progress stream")),
            },
            r = requests.recv() => match r {
                Some(r) => {
                    let f = client.get_frame(r).await?.into_inner();
                    if events.send(Event::Frame(Box::new(f))).await.is_err() {
                        return Ok(());
                    }
                }
                None => return Ok(()),
            },
        }
    }
}
