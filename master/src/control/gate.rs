//! The admission gate: a global bound on the result uploads the master holds at once.
//!
//! A `SubmitResult` body is read off the connection and decoded only once its request holds one of
//! [`Gate`]'s permits, and keeps it until the result has passed the store's ingestion queue. The
//! others wait *unread*: their bytes stay in the HTTP/2 flow-control windows — on the worker's side
//! beyond the window, which [`STREAM_WINDOW`]/[`CONNECTION_WINDOW`] keep small. So the master's memory
//! for results is bounded by design — `permits` decoded requests, plus one connection window per
//! worker of raw bytes — however many workers send at once, instead of by how fast the ingestion
//! thread keeps up (256 workers × a 0.8 MB result each was 200 MB in the air before this gate).

use std::convert::Infallible;
use std::sync::Arc;
use std::task::{Context, Poll};

use tokio::sync::Semaphore;
use tonic::codegen::{BoxFuture, Service, http};
use tonic::server::NamedService;

/// Results decoded or waiting at the ingestion gate at once, over every worker.
pub const RESULT_PERMITS: usize = 16;
/// HTTP/2 window of one stream: what a worker may send ahead before the master reads it.
pub const STREAM_WINDOW: u32 = 64 * 1024;
/// HTTP/2 window of one connection (every stream of one worker together).
pub const CONNECTION_WINDOW: u32 = 128 * 1024;
/// The gRPC method the gate holds back.
const GATED_PATH: &str = "/gridlight.v1.Worker/SubmitResult";

/// A service wrapper that lets a `SubmitResult` call reach `S` only with a permit in hand.
#[derive(Debug, Clone)]
pub struct Gate<S> {
    inner: S,
    permits: Arc<Semaphore>,
}

impl<S> Gate<S> {
    pub fn new(inner: S, permits: Arc<Semaphore>) -> Gate<S> {
        Gate { inner, permits }
    }
}

impl<S: NamedService> NamedService for Gate<S> {
    const NAME: &'static str = S::NAME;
}

impl<S, B> Service<http::Request<B>> for Gate<S>
where
    S: Service<http::Request<B>, Error = Infallible> + Clone + Send + 'static,
    S::Future: Send + 'static,
    B: Send + 'static,
{
    type Response = S::Response;
    type Error = Infallible;
    type Future = BoxFuture<S::Response, Infallible>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<B>) -> Self::Future {
        // The clone that was made ready serves this call; the fresh one waits for the next ready.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        if req.uri().path() != GATED_PATH {
            return Box::pin(inner.call(req));
        }
        let permits = self.permits.clone();
        Box::pin(async move {
            // The semaphore is never closed, so a permit always comes.
            let _permit = permits.acquire_owned().await.ok();
            inner.call(req).await
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// A service that counts the calls inside it at once and stays in each for a while.
    #[derive(Clone)]
    struct Slow {
        now: Arc<AtomicUsize>,
        most: Arc<AtomicUsize>,
    }

    impl Service<http::Request<()>> for Slow {
        type Response = ();
        type Error = Infallible;
        type Future = BoxFuture<(), Infallible>;
        fn poll_ready(&mut self, _: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
            Poll::Ready(Ok(()))
        }
        fn call(&mut self, _: http::Request<()>) -> Self::Future {
            let (now, most) = (self.now.clone(), self.most.clone());
            Box::pin(async move {
                let n = now.fetch_add(1, Ordering::SeqCst) + 1;
                most.fetch_max(n, Ordering::SeqCst);
                tokio::time::sleep(std::time::Duration::from_millis(20)).await;
                now.fetch_sub(1, Ordering::SeqCst);
                Ok(())
            })
        }
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn results_pass_the_gate_a_few_at_a_time_and_other_calls_freely() {
        let slow = Slow {
            now: Arc::default(),
            most: Arc::default(),
        };
        let gate = Gate::new(slow.clone(), Arc::new(Semaphore::new(3)));
        let call = |path: &'static str| {
            let mut g = gate.clone();
            tokio::spawn(async move {
                let req = http::Request::builder().uri(path).body(()).unwrap();
                g.call(req).await.unwrap()
            })
        };
        let results: Vec<_> = (0..40).map(|_| call(GATED_PATH)).collect();
        for r in results {
            r.await.unwrap();
        }
        assert_eq!(
            slow.most.load(Ordering::SeqCst),
            3,
            "the gate lets 3 results in at once"
        );
        slow.most.store(0, Ordering::SeqCst);
        let others: Vec<_> = (0..40)
            .map(|_| call("/gridlight.v1.Worker/Heartbeat"))
            .collect();
        for r in others {
            r.await.unwrap();
        }
        assert!(
            slow.most.load(Ordering::SeqCst) > 3,
            "heartbeats are not held back: at most {} at once",
            slow.most.load(Ordering::SeqCst)
        );
    }
}
