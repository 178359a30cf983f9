//! Frame files read off the UI thread: a finished run's frames, reference frames, and — when both are
//! there — every frame's RMSE against its reference, swept in the background so the per-frame plot
//! fills in without the window waiting on disk.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::time::Duration;

use crate::frame::rmse;
use crate::outputs::{Frame, Outputs, Reference};

/// What the UI asks for (absolute frame numbers).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Job {
    Output(u32),
    Reference(u32),
}

/// What comes back. Errors are messages for the window.
#[derive(Clone, Debug)]
pub enum Loaded {
    Output(u32, Result<Arc<Frame>, String>),
    Reference(u32, Result<Arc<Frame>, String>),
    /// A finished frame's RMSE against its reference (`None`: they differ in size or one is missing).
    Rmse(u32, Option<f64>),
}

/// The named file thread and its bounded channels.
#[derive(Debug)]
pub struct Files {
    jobs: SyncSender<Job>,
    loaded: Receiver<Loaded>,
    _thread: std::thread::JoinHandle<()>,
}

impl Files {
    /// `wake` is called after each result so the window repaints to show it.
    pub fn spawn(
        outputs: Option<Outputs>,
        reference: Option<Reference>,
        wake: impl Fn() + Send + 'static,
    ) -> std::io::Result<Files> {
        let (jobs, job_rx) = sync_channel(16);
        let (tx, loaded) = sync_channel(16);
        let thread = std::thread::Builder::new()
            .name("viewer-files".into())
            .spawn(move || serve(outputs, reference, job_rx, tx, wake))?;
        Ok(Files {
            jobs,
            loaded,
            _thread: thread,
        })
    }

    /// Queues `job`; false when the queue is full (ask again on a later frame).
    pub fn ask(&self, job: Job) -> bool {
        !matches!(self.jobs.try_send(job), Err(TrySendError::Full(_)))
    }

    pub fn poll(&self) -> Option<Loaded> {
        self.loaded.try_recv().ok()
    }
}

fn serve(
    outputs: Option<Outputs>,
    reference: Option<Reference>,
    jobs: Receiver<Job>,
    tx: SyncSender<Loaded>,
    wake: impl Fn(),
) {
    // The RMSE sweep runs only when there is nothing asked for: the frame on screen comes first.
    let mut sweep: Vec<u32> = match (&outputs, &reference) {
        (Some(o), Some(_)) => (o.summary.first_frame..o.summary.first_frame + o.summary.frames)
            .rev()
            .collect(),
        _ => Vec::new(),
    };
    let send = |l: Loaded| {
        let ok = tx.send(l).is_ok();
        wake();
        ok
    };
    loop {
        let job = if sweep.is_empty() {
            match jobs.recv() {
                Ok(j) => Some(j),
                Err(_) => return,
            }
        } else {
            match jobs.recv_timeout(Duration::ZERO) {
                Ok(j) => Some(j),
                Err(RecvTimeoutError::Timeout) => None,
                Err(RecvTimeoutError::Disconnected) => return,
            }
        };
        let msg = match job {
            Some(Job::Output(f)) => Loaded::Output(
                f,
                match &outputs {
                    Some(o) => o.frame(f).map(Arc::new).map_err(|e| e.to_string()),
                    None => Err("no outputs are open".into()),
                },
            ),
            Some(Job::Reference(f)) => Loaded::Reference(
                f,
                match &reference {
                    Some(r) => r.frame(f).map_err(|e| e.to_string()),
                    None => Err("no reference was given".into()),
                },
            ),
            None => {
                let f = sweep.pop().expect("sweep is not empty");
                let (Some(o), Some(r)) = (&outputs, &reference) else {
                    unreachable!("a sweep needs outputs and a reference")
                };
                let v = match (o.frame(f), r.frame(f)) {
                    (Ok(a), Ok(b)) => rmse(&a.rgb, &b.rgb),
                    _ => None,
                };
                Loaded::Rmse(f, v)
            }
        };
        if !send(msg) {
            return;
        }
    }
}
