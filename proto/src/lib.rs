//! The contract between gridlight's processes: the gRPC services of `proto/gridlight.proto`
//! (package `gridlight.v1`) and the few rules every side must apply the same way.
//!
//! - [`v1`]: generated messages, `worker_server`/`worker_client` (register, scene download, get job,
//!   submit result, heartbeat, leave) and `monitor_server`/`monitor_client` (progress stream, frames).
//! - [`auth`]: the shared bearer token — read from a file or `GRIDLIGHT_TOKEN`, checked on every RPC.
//! - [`bundle`]: a scene as one content-addressed blob (SHA-256) of relative files, unpacked by workers
//!   into their cache without any path from the network reaching outside it.
//! - [`payload`]: the little-endian packing of per-pixel result sums and counts.
//! - [`settings`]: a run's scene settings, defined once — as flags and job-file keys, on the wire, in
//!   the master's store header and as the worker's flags.
//!
//! The master, the workers and the viewer depend on this crate and on nothing of each other.

pub mod auth;
pub mod bundle;
pub mod payload;
pub mod settings;

/// Generated code for package `gridlight.v1`.
#[allow(missing_debug_implementations, clippy::all)]
pub mod v1 {
    tonic::include_proto!("gridlight.v1");
}

/// Bumped when a change to the protocol would make old workers misbehave. 2: the scene settings in
/// typed fields (`SceneInfo`), no longer as text. 3: a job may give each pixel its own first sample
/// (`Job.first_samples`, adaptive MQS): a worker of protocol 2 would ignore it and render sample
/// indices that pixels already have. 4: the animation played (`SceneInfo.animation`), skins and morph
/// targets: a worker of protocol 3 would render every animation's channels at once, in bind pose,
/// whatever the run's `--animation` — other samples than the grid's.
pub const PROTOCOL_VERSION: u32 = 4;

/// Largest message either side accepts: a job of [`MAX_JOB_PIXELS`] pixels with its results fits.
pub const MAX_MESSAGE_BYTES: usize = 64 << 20;

/// The master never hands out larger jobs (and refuses larger results).
pub const MAX_JOB_PIXELS: usize = 1 << 20;

/// Largest scene chunk served by one `FetchScene`.
pub const MAX_CHUNK: u32 = 4 << 20;
