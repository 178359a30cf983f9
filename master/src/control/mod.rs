//! The control plane: the master's gRPC services (`gridlight.v1.Worker`, `gridlight.v1.Monitor`) over
//! the scheduler and the store.
//!
//! - [`spec`]: a run from flags and job files; the scene bundle it serves.
//! - [`coord::Coordinator`]: leases, workers, validation and faults, behind one lock, without networking.
//! - [`serve::Server`]: the services, the reaper, and the end of the run (outputs by the deadline):
//!   handed the grid it serves ([`transport::Grid`]), it knows neither kind.
//! - [`transport`]: the seam between the services and the coordinator — how requests reach it
//!   ([`transport::Transport`]) and the grid's kind ([`transport::Grid`]: clock, wall or virtual time).
//! - [`gate::Gate`]: at most a few result uploads read and decoded at once; the rest wait in HTTP/2
//!   flow control.
//! - [`shared::Shared`]: what services, transports and reporters share.
//! - [`frame`]: a monitor's frame image (EXR or tonemapped PNG, scaled) from a store snapshot.
//! - [`local::LocalWorkers`]: worker processes started on this machine.
//! - [`virtual_grid::VirtualGrid`]: a simulated grid in virtual time, for experiments (the other
//!   side of the seam: [`virtual_grid::SimulatedGrid`]).

pub mod coord;
pub mod frame;
pub mod gate;
pub mod local;
pub mod serve;
pub mod shared;
pub mod spec;
pub mod transport;
pub mod virtual_grid;
