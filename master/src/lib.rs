//! The master: it decides which pixels of the animation volume each job refines and keeps every result.
//!
//! Core types:
//! - [`volume::Volume`]: the W×H×F volume and its quasi-random passes (a 3-D Sobol permutation, shifted
//!   circularly between passes), walked by [`volume::Walker`].
//! - [`sched::Scheduler`] with [`sched::Mqs`] (jobs drawn from the whole volume) and [`sched::Etpf`]
//!   (equal time per frame); jobs sized per worker by [`sched::JobSizer`] and never past the deadline.
//! - [`clock::Clock`]: wall or virtual time.
//! - [`fault::FaultInjector`]: the paper's RF/TF rejection models, MT19937-seeded.
//! - [`store::Store`]: the memory-mapped per-pixel sums and counts with a torn-write-safe header, fed by
//!   [`store::Ingestor`] (a bounded queue and a named consumer thread); [`peek::FrameReader`] reads
//!   frames for monitors beside it.
//! - [`ledger::Ledger`]: the work ledger beside the store — every job issued and every result applied —
//!   from which a resumed run hands out again exactly the work a stop cut off ([`ledger::Replayed`]).
//! - [`recon`] and [`output`]: filling unsampled pixels and writing EXR/PNG frames and `summary.json`.
//!
//! - [`control`]: the gRPC control plane — run specs, the coordinator (leases, validation, faults) and
//!   the server that drives a run to its deadline.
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
