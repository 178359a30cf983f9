//! The gRPC contract (package `gridlight.v1`) shared by the master, the workers and the viewer.
//!
//! This is the only crate the others have in common. It will hold the `.proto` files and the tonic/prost
//! code generated from them (worker service: register, jobs, results, heartbeats, scene download; monitor
//! service: progress stream and frame fetches). The control-plane issue fills it; until then it is empty
//! on purpose, so that nothing depends on a contract that does not exist yet.
