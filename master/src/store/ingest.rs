//! Ingestion: network threads hand results to a bounded queue, one named consumer thread applies
//! them (writing the work ledger's `Done`s first, in group commits).

use super::*;
use crate::estimates::Estimates;

pub(super) enum Command {
    Apply(ResultBatch),
    ApplyPacked(PackedBatch),
    Snapshot(u32, SyncSender<FrameSnapshot>),
    /// Every pixel's error estimate from results of this many samples each.
    Estimates(u32, SyncSender<Estimates>),
    /// Their mean squared error alone ([`Store::mean_error_sq`]).
    MeanErrorSq(u32, SyncSender<Option<f64>>),
    State(
        Box<dyn FnOnce(&mut RunState) + Send>,
        Option<SyncSender<Result<(), String>>>,
    ),
    Flush(SyncSender<Result<(), String>>),
    /// Appended to the work ledger (in order with the results: a job's issue before its result).
    Ledger(crate::ledger::Entry),
    /// Ends the consumer even while other handles exist.
    Stop,
}

/// The store behind a bounded queue and a named consumer thread.
#[derive(Debug)]
pub struct Ingestor {
    tx: SyncSender<Command>,
    gate: Arc<Gate>,
    thread: Option<JoinHandle<Result<Store, StoreError>>>,
}

/// Bytes of result batches that may wait in the ingestion queue. The queue's length alone does not
/// bound its memory: a batch of a 2^20-pixel job is 20 MB, and 64 of them waiting while the store
/// thread waits on write-back would be over a gigabyte. One batch is always let in, however large.
pub const QUEUED_BYTES: u64 = 32 << 20;

/// Admission by bytes to the ingestion queue (see [`QUEUED_BYTES`]).
#[derive(Debug, Default)]
pub(super) struct Gate {
    /// Bytes queued, and whether the consumer has stopped (then nobody waits any more).
    state: Mutex<(u64, bool)>,
    freed: Condvar,
}

impl Gate {
    pub(super) fn lock(&self) -> std::sync::MutexGuard<'_, (u64, bool)> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Waits until `n` more bytes fit (or nothing is queued, or the consumer has stopped).
    pub(super) fn enter(&self, n: u64) {
        let mut st = self.lock();
        while !st.1 && st.0 > 0 && st.0 + n > QUEUED_BYTES {
            st = self.freed.wait(st).unwrap_or_else(|e| e.into_inner());
        }
        st.0 += n;
    }

    pub(super) fn leave(&self, n: u64) {
        let mut st = self.lock();
        st.0 = st.0.saturating_sub(n);
        self.freed.notify_all();
    }

    pub(super) fn close(&self) {
        self.lock().1 = true;
        self.freed.notify_all();
    }
}

/// Closes the gate when the consumer ends, however it ends.
pub(super) struct CloseOnDrop(Arc<Gate>);

impl Drop for CloseOnDrop {
    fn drop(&mut self) {
        self.0.close();
    }
}

impl ResultBatch {
    /// Bytes this batch holds (for the queue's bound).
    pub(super) fn queued_bytes(&self) -> u64 {
        (self.pixels.len() * 8 + self.sums.len() * 12 + self.counts.len() * 4) as u64
    }
}

impl PackedBatch {
    /// Bytes this batch holds (for the queue's bound).
    pub(super) fn queued_bytes(&self) -> u64 {
        let counts = match &self.counts {
            Counts::Each(_) => 0,
            Counts::PerPixel(v) => v.len() * 4,
        };
        (self.pixels.len() * 8 + self.sums.len() + counts) as u64
    }
}

impl std::fmt::Debug for Command {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Command::Apply(_) => "Apply",
            Command::ApplyPacked(_) => "ApplyPacked",
            Command::Snapshot(..) => "Snapshot",
            Command::Estimates(..) => "Estimates",
            Command::MeanErrorSq(..) => "MeanErrorSq",
            Command::State(..) => "State",
            Command::Flush(_) => "Flush",
            Command::Ledger(_) => "Ledger",
            Command::Stop => "Stop",
        })
    }
}

#[derive(Debug, thiserror::Error)]
#[error("the store's ingestion thread has stopped")]
pub struct IngestorGone;

impl Ingestor {
    /// Starts the consumer thread; at most `queue` result batches wait, and the store is flushed at
    /// least every `flush_every`.
    pub fn start(store: Store, queue: usize, flush_every: Duration) -> Ingestor {
        Self::start_with_ledger(store, None, queue, flush_every)
    }

    /// [`Ingestor::start`] keeping the run's work ledger too ([`crate::ledger`]): ledger entries are
    /// appended in order with the results, and a job's result is applied only once its `Done` is
    /// durable.
    pub fn start_with_ledger(
        store: Store,
        ledger: Option<crate::ledger::Ledger>,
        queue: usize,
        flush_every: Duration,
    ) -> Ingestor {
        let (tx, rx) = sync_channel(queue.max(1));
        let gate = Arc::new(Gate::default());
        let consumer_gate = gate.clone();
        let thread = std::thread::Builder::new()
            .name("store-ingest".into())
            .spawn(move || consume(store, ledger, rx, flush_every, consumer_gate))
            .expect("spawn the ingestion thread");
        Ingestor {
            tx,
            gate,
            thread: Some(thread),
        }
    }

    /// A cloneable handle for the threads that feed the store.
    pub fn handle(&self) -> IngestHandle {
        IngestHandle {
            tx: self.tx.clone(),
            gate: self.gate.clone(),
        }
    }

    pub fn submit(&self, batch: ResultBatch) -> Result<(), IngestorGone> {
        self.handle().submit(batch)
    }

    pub fn snapshot(&self, frame: u32) -> Result<FrameSnapshot, IngestorGone> {
        self.handle().snapshot(frame)
    }

    pub fn update_state(
        &self,
        f: impl FnOnce(&mut RunState) + Send + 'static,
    ) -> Result<(), IngestorGone> {
        self.handle().update_state(f)
    }

    pub fn persist_state(
        &self,
        f: impl FnOnce(&mut RunState) + Send + 'static,
    ) -> Result<Result<(), String>, IngestorGone> {
        self.handle().persist_state(f)
    }

    pub fn flush(&self) -> Result<Result<(), String>, IngestorGone> {
        self.handle().flush()
    }

    /// Drains the queue, flushes and returns the store.
    pub fn finish(mut self) -> Result<Store, StoreError> {
        let thread = self.thread.take().expect("finish once");
        // Handles may still exist (network tasks winding down): stop explicitly.
        let _ = self.tx.send(Command::Stop);
        thread.join().expect("the ingestion thread does not panic")
    }
}

/// What network threads hold: results in, snapshots and state changes in order with them.
#[derive(Clone, Debug)]
pub struct IngestHandle {
    tx: SyncSender<Command>,
    gate: Arc<Gate>,
}

impl IngestHandle {
    /// Queues a batch; blocks while the queue is full (backpressure).
    /// Queues a packed batch; blocks while the queue is full (backpressure).
    pub fn submit_packed(&self, batch: PackedBatch) -> Result<(), IngestorGone> {
        self.gate.enter(batch.queued_bytes());
        self.tx
            .send(Command::ApplyPacked(batch))
            .map_err(|_| IngestorGone)
    }

    pub fn submit(&self, batch: ResultBatch) -> Result<(), IngestorGone> {
        self.gate.enter(batch.queued_bytes());
        self.tx
            .send(Command::Apply(batch))
            .map_err(|_| IngestorGone)
    }

    pub fn snapshot(&self, frame: u32) -> Result<FrameSnapshot, IngestorGone> {
        let (tx, rx) = sync_channel(1);
        self.tx
            .send(Command::Snapshot(frame, tx))
            .map_err(|_| IngestorGone)?;
        rx.recv().map_err(|_| IngestorGone)
    }

    /// Every pixel's count and error estimate ([`Store::estimates`]), in order with the results queued
    /// before it.
    pub fn estimates(&self, per_result: u32) -> Result<Estimates, IngestorGone> {
        let (tx, rx) = sync_channel(1);
        self.tx
            .send(Command::Estimates(per_result, tx))
            .map_err(|_| IngestorGone)?;
        rx.recv().map_err(|_| IngestorGone)
    }

    /// The mean over pixels of their estimated squared error ([`Store::mean_error_sq`]), in order with
    /// the results queued before it.
    pub fn mean_error_sq(&self, per_result: u32) -> Result<Option<f64>, IngestorGone> {
        let (tx, rx) = sync_channel(1);
        self.tx
            .send(Command::MeanErrorSq(per_result, tx))
            .map_err(|_| IngestorGone)?;
        rx.recv().map_err(|_| IngestorGone)
    }

    /// Changes the run state in order with the results queued before it.
    pub fn update_state(
        &self,
        f: impl FnOnce(&mut RunState) + Send + 'static,
    ) -> Result<(), IngestorGone> {
        self.tx
            .send(Command::State(Box::new(f), None))
            .map_err(|_| IngestorGone)
    }

    /// Changes the run state and makes the header durable before returning (e.g. a new pass about to
    /// start); records queued before it are applied first but not flushed.
    pub fn persist_state(
        &self,
        f: impl FnOnce(&mut RunState) + Send + 'static,
    ) -> Result<Result<(), String>, IngestorGone> {
        let (tx, rx) = sync_channel(1);
        self.tx
            .send(Command::State(Box::new(f), Some(tx)))
            .map_err(|_| IngestorGone)?;
        rx.recv().map_err(|_| IngestorGone)
    }

    /// Makes records and header durable.
    pub fn flush(&self) -> Result<Result<(), String>, IngestorGone> {
        let (tx, rx) = sync_channel(1);
        self.tx.send(Command::Flush(tx)).map_err(|_| IngestorGone)?;
        rx.recv().map_err(|_| IngestorGone)
    }

    /// Appends to the work ledger, in order with the results queued before it (dropped when the
    /// store keeps no ledger).
    pub fn record(&self, entry: crate::ledger::Entry) -> Result<(), IngestorGone> {
        self.tx
            .send(Command::Ledger(entry))
            .map_err(|_| IngestorGone)
    }
}

impl Drop for Ingestor {
    fn drop(&mut self) {
        // Handles may outlive the ingestor: stop the consumer explicitly once the queue is drained.
        if let Some(t) = self.thread.take() {
            let _ = self.tx.send(Command::Stop);
            let _ = t.join();
        }
    }
}

/// Pages results may dirty before the mapped pages are given back: 32 Ki × 4 KiB = the resident budget.
pub(super) const MAX_PAGES_BETWEEN_RELEASES: usize = (RESIDENT_BUDGET / 4096) as usize;

/// Commands the consumer takes at once: their ledger entries share one sync.
pub const GROUP: usize = 64;

pub(super) fn consume(
    mut store: Store,
    mut ledger: Option<crate::ledger::Ledger>,
    rx: Receiver<Command>,
    flush_every: Duration,
    gate: Arc<Gate>,
) -> Result<Store, StoreError> {
    let _close = CloseOnDrop(gate.clone());
    let ledger_error = |e: crate::ledger::LedgerError| StoreError::Ledger(e.to_string());
    let mut group: std::collections::VecDeque<Command> = std::collections::VecDeque::new();
    let mut entries = Vec::new();
    let mut last_flush = Instant::now();
    let mut dirty = false;
    // Pages dirtied since they were last given back.
    let mut touched = 0usize;
    // A store that fits the resident budget whole never gives pages back for memory's sake.
    let budget_bound = store.budget_bound();
    loop {
        // Nothing dirty: nothing to flush on time, so just wait (a zero timeout would spin).
        let wait = if dirty {
            flush_every.saturating_sub(last_flush.elapsed())
        } else {
            flush_every
        };
        if group.is_empty() {
            match rx.recv_timeout(wait) {
                Ok(c) => group.push_back(c),
                Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {}
                Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
            }
            // Group commit: what else is waiting shares the ledger's one sync.
            while group.len() < GROUP {
                match rx.try_recv() {
                    Ok(c) => group.push_back(c),
                    Err(_) => break,
                }
            }
            if let Some(l) = ledger.as_mut() {
                entries.clear();
                for c in &group {
                    match c {
                        // What follows a stop is never applied: it must not be called done.
                        Command::Stop => break,
                        Command::Ledger(e) => entries.push(*e),
                        Command::ApplyPacked(b) => {
                            if let Some(id) = b.job {
                                entries.push(crate::ledger::Entry::Done(id));
                            }
                        }
                        _ => {}
                    }
                }
                l.append(&entries).map_err(ledger_error)?;
                // Before any of these results reaches the records: a result in the records is done
                // in the ledger, however the process or the machine stops.
                if entries
                    .iter()
                    .any(|e| matches!(e, crate::ledger::Entry::Done(_)))
                {
                    l.sync().map_err(ledger_error)?;
                }
            }
        }
        let cmd = group.pop_front();
        match cmd {
            Some(Command::Ledger(_)) => {}
            Some(Command::Apply(b)) => {
                // An out-of-range batch was validated away upstream; here it is refused whole.
                if let Err(e) = store.apply(&b) {
                    eprintln!("store: batch refused: {e}");
                }
                gate.leave(b.queued_bytes());
                dirty = true;
                touched += store.pages_touched(b.pixels.len());
            }
            Some(Command::ApplyPacked(b)) => {
                if let Err(e) = store.apply_packed(&b) {
                    eprintln!("store: batch refused: {e}");
                }
                gate.leave(b.queued_bytes());
                dirty = true;
                touched += store.pages_touched(b.pixels.len());
            }
            Some(Command::Snapshot(f, reply)) => {
                store.sync_windows()?;
                let _ = reply.send(store.snapshot(f));
            }
            Some(Command::Estimates(per_result, reply)) => {
                store.sync_windows()?;
                let _ = reply.send(store.estimates(per_result));
            }
            Some(Command::MeanErrorSq(per_result, reply)) => {
                store.sync_windows()?;
                let _ = reply.send(store.mean_error_sq(per_result));
            }
            Some(Command::State(f, reply)) => {
                f(store.state_mut());
                dirty = true;
                if let Some(reply) = reply {
                    // Only the header must be durable: records are recounted after an unclean stop.
                    let r = store.write_state().map_err(|e| e.to_string());
                    let _ = reply.send(r);
                }
            }
            Some(Command::Stop) => break,
            Some(Command::Flush(reply)) => {
                let r = match ledger.as_mut().map(|l| l.sync()) {
                    Some(Err(e)) => Err(e.to_string()),
                    _ => store.flush().map_err(|e| e.to_string()),
                };
                last_flush = Instant::now();
                dirty = false;
                touched = 0;
                let _ = reply.send(r);
            }
            None => {}
        }
        if dirty && last_flush.elapsed() >= flush_every {
            if let Some(l) = ledger.as_mut() {
                l.sync().map_err(ledger_error)?;
            }
            store.flush()?;
            last_flush = Instant::now();
            dirty = false;
            touched = 0;
        } else if budget_bound && touched >= MAX_PAGES_BETWEEN_RELEASES {
            // Memory, not durability: the dirty pages stay in the page cache for the kernel to write
            // back (a walk-order store's in file order); only this process's mappings go.
            store.recycle_pages();
            touched = 0;
        }
    }
    if let Some(l) = ledger.as_mut() {
        l.sync().map_err(ledger_error)?;
    }
    store.flush()?;
    Ok(store)
}
