//! gridlight's renderer: a wgpu compute **wavefront** path tracer for glTF 2.0 scenes.
//!
//! A worker renders arbitrary sets of pixels drawn from anywhere in an animation. The core types:
//!
//! - [`Scene`] (built from a [`SceneSpec`]): a glTF file or `builtin:cornell` flattened for a frame range;
//!   only instance transforms, cameras and punctual lights vary per frame.
//! - [`upload::SceneArrays`]: the scene flattened on the CPU ([`upload`]) into the arrays the kernels
//!   read — a two-level SAH BVH ([`bvh`], its bottom level 4-wide with 8-bit boxes, [`wide`]), packed
//!   textures, a light alias table — laid out as the WGSL structs ([`layout`]).
//! - [`Renderer`]: those arrays on the GPU and the wavefront kernels of `shaders/` ([`integrator`]) —
//!   generate → intersect → escaped/shade → shadow → accumulate.
//! - [`Traversal`] (in [`RendererOptions`]): how intersect and shadow find hits — the software BVH
//!   (`traverse_bvh.wgsl`) or the driver's acceleration structures through ray queries ([`accel`],
//!   `traverse_ray_query.wgsl`), the same picture either way.
//! - [`PixelBatch`] → [`BatchResult`]: (frame, x, y) triples with a sample range in, per-pixel RGB sums,
//!   sample counts and work counters out.
//! - [`Gpu`]: getting a device, kept apart from using one, so tests and tools pass their own.
//!
//! The invariant everything rests on: sample j of pixel (x, y) of frame f is a pure function of
//! (scene, f, x, y, j, seed). The sampler ([`Sampler`]: Owen-scrambled Sobol by default, [`sobol`]) is
//! keyed by exactly those, each path is computed by one thread whatever its queue position, and each
//! pixel sums its samples in sample order — so a pixel rendered alone, in a batch of ten or in a batch
//! of 100 000 from 48 frames gives bit-identical values.

pub mod accel;
pub mod bvh;
pub mod gpu;
pub mod integrator;
pub mod layout;
pub mod scene;
pub mod shaders;
pub mod sobol;
pub mod upload;
pub mod wide;

pub use accel::Traversal;
pub use gpu::{Gpu, GpuError};
pub use integrator::{
    BatchResult, PixelBatch, PixelRef, RenderError, Renderer, RendererOptions, Startup,
    WorkCounters,
};
pub use scene::{
    CameraOverride, LookAt, Materials, RenderSettings, Sampler, Scene, SceneError, SceneSource,
    SceneSpec,
};
