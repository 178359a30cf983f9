//! The control plane: the master's gRPC services (`gridlight.v1.Worker`, `gridlight.v1.Monitor`) over
//! the scheduler and the store.
//!
//! - [`spec`]: a run from flags and job files; the scene bundle it serves.
//! - [`coord::Coordinator`]: leases, workers, validation and faults, behind one lock, without networking.
//! - [`serve::Server`]: the services, the reaper, and the end of the run (outputs by the deadline).
//! - [`local::LocalWorkers`]: worker processes started on this machine.
//! - [`virtual_grid::VirtualGrid`]: a simulated grid in virtual time, for experiments.

pub mod coord;
pub mod frame;
pub mod local;
pub mod serve;
pub mod spec;
pub mod virtual_grid;
