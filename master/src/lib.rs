//! The master: it decides which pixels of the animation volume each job refines and keeps every result.
//!
//! Its files stand on floors, each reaching only down (checked by `tests/tests/layering.rs`):
//!
//! 1. Plain data the others exchange: [`job`] (a [`job::Job`], where it lies in the walks, what
//!    became of it, what a stopped run left: [`job::Replayed`]), [`keys`] (the run's keys:
//!    [`keys::Method`], [`keys::LostWork`], [`keys::Reconstruction`], [`keys::SchedulerState`]) and
//!    [`estimates`] (per-pixel error estimates for the adaptive scheduler).
//! 2. Decisions: [`volume::Volume`], the W×H×F volume and its quasi-random passes (a 3-D Sobol
//!    permutation, shifted circularly between passes), walked by [`volume::Walker`]; [`walk`], where
//!    each pixel sits in the walk; [`sched::Scheduler`] with [`sched::Mqs`] (jobs drawn from the whole
//!    volume), [`sched::Etpf`] (equal time per frame) and [`sched::Amqs`] (adaptive MQS), over one
//!    [`sched::Book`] (jobs sized per worker by [`sched::JobSizer`] and never past the time results
//!    are accepted until, lost work handed out again, job ids); [`fault::FaultInjector`], the paper's
//!    RF/TF rejection models, MT19937-seeded; [`clock::Clock`], wall or virtual time.
//! 3. Persistence: [`store::Store`], the memory-mapped per-pixel sums and counts with a
//!    torn-write-safe header, fed by [`store::Ingestor`] (a bounded queue and a named consumer
//!    thread); [`ledger::Ledger`], the work ledger beside it — every job issued and every result
//!    applied — from which a resumed run hands out again exactly the work a stop cut off
//!    ([`ledger::replay`]); [`peek::FrameReader`], frames for monitors beside the ingestion thread.
//! 4. Outputs: [`recon`] fills unsampled pixels; [`run`] writes the EXR/PNG frames and
//!    `summary.json`.
//! 5. [`control`]: the gRPC control plane — run specs, the coordinator (leases, validation, faults),
//!    the transport seam with the real and the simulated grid, and the server that drives a run to its
//!    deadline ([`control::serve::Server`]).
//!
//! The experiments (`gridlight-experiment`) and the `gridlight-master` binary (`gridlight-master-cli`)
//! sit above this crate. No GPU here: the renderer sits on the other side of the protocol.

pub mod clock;
pub mod control;
pub mod estimates;
pub mod fault;
pub mod job;
pub mod keys;
pub mod ledger;
pub mod peek;
pub mod recon;
pub mod run;
pub mod sched;
pub mod store;
pub mod volume;
pub mod walk;
