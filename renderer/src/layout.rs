//! Host mirrors of the structs in `shaders/common.wgsl` and the traversal files (`traverse_bvh.wgsl`,
//! `traverse_ray_query.wgsl`): the one place their layout is written in Rust.
//!
//! `reflection()` lists every struct's size and field offsets; a test compares them with naga's layout
//! of the WGSL, so a field added on one side only fails the build's tests instead of corrupting data.

macro_rules! gpu_structs {
    ($( $(#[$m:meta])* struct $name:ident => $wgsl:literal { $($field:ident : $ty:ty),* $(,)? } )*) => {
        $(
            $(#[$m])*
            #[repr(C)]
            #[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
            pub struct $name { $(pub $field: $ty),* }
        )*

        /// (WGSL struct name, size in bytes, [(field, offset)]) for every mirrored struct.
        pub fn reflection() -> Vec<(&'static str, usize, Vec<(&'static str, usize)>)> {
            vec![$(
                ($wgsl, std::mem::size_of::<$name>(),
                 vec![$((stringify!($field), std::mem::offset_of!($name, $field))),*])
            ),*]
        }
    };
}

gpu_structs! {
    /// Per-dispatch uniforms; rewritten before each wave.
    struct GpuParams => "Params" {
        width: u32, height: u32, max_depth: u32, spp: u32,
        wave_base: u32, wave_count: u32, n_pixels: u32,
        seed: u32, lambert: u32, n_instances: u32, n_punctual: u32,
        n_lights: u32, tlas_nodes_per_frame: u32, frame_count: u32, queue_capacity: u32,
        sampler: u32, pad0: u32, pad1: u32, pad2: u32, pad3: u32,
        env: [f32; 4],
        extent: [f32; 4],
        sobol: [[u32; 4]; 32],
    }
    struct GpuCamera => "Camera" { origin: [f32; 4], right: [f32; 4], up: [f32; 4], forward: [f32; 4] }
    struct GpuInstance => "Instance" {
        world_from_object: [[f32; 4]; 3],
        object_from_world: [[f32; 4]; 3],
        blas_root: u32, identity: u32, light_base: u32, pad: u32,
    }
    struct GpuBvhNode => "BvhNode" {
        a_lo: [f32; 3], a_child: u32, a_hi: [f32; 3], a_count: u32,
        b_lo: [f32; 3], b_child: u32, b_hi: [f32; 3], b_count: u32,
    }
    /// A wide bottom-level node (`wide.rs` writes it): a: origin.xyz as f32 bits and three biased
    /// exponents; b: lo_x, lo_y, lo_z, hi_x; c: hi_y, hi_z, the children's kinds (16 bits each);
    /// d: the children's indices. One byte per child in each plane word.
    struct GpuWideNode => "WideNode" { a: [u32; 4], b: [u32; 4], c: [u32; 4], d: [u32; 4] }
    struct GpuTri => "Tri" { v0: [f32; 3], flags: u32, e1: [f32; 3], pad0: u32, e2: [f32; 3], pad1: u32 }
    struct GpuTriInfo => "TriInfo" { v: [u32; 3], material: u32 }
    struct GpuVertex => "Vertex" { p: [f32; 3], u: f32, n: [f32; 3], v: f32 }
    struct GpuTexSlot => "TexSlot" { m0: [f32; 3], image: u32, m1: [f32; 3], sampler: u32 }
    struct GpuMaterial => "Material" {
        base_color: [f32; 4],
        emissive: [f32; 3], alpha_cutoff: f32,
        metallic: f32, roughness: f32, flags: u32, pad: u32,
        base_tex: GpuTexSlot, mr_tex: GpuTexSlot, emissive_tex: GpuTexSlot,
    }
    struct GpuImageInfo => "ImageInfo" { offset: u32, width: u32, height: u32, pad: u32 }
    struct GpuLight => "Light" { kind: u32, instance: u32, index: u32, pad: u32 }
    struct GpuAliasEntry => "AliasEntry" { q: f32, alias_index: u32, pmf: f32, pad: u32 }
    struct GpuPunctual => "Punctual" { pos_or_dir: [f32; 4], value: [f32; 4] }
    struct GpuPixel => "Pixel" { frame: u32, x: u32, y: u32, seed: u32, first_sample: u32 }
    struct GpuPathState => "PathState" { radiance: [f32; 3], bsdf_pdf: f32, throughput: [f32; 3], tally: u32 }
    struct GpuRayWork => "RayWork" { origin: [f32; 3], path: u32, dir: [f32; 3], depth: u32 }
    struct GpuHitWork => "HitWork" { ray: u32, tri: u32, instance: u32, t: f32, b1: f32, b2: f32, pad0: u32, pad1: u32 }
    struct GpuShadowWork => "ShadowWork" { origin: [f32; 3], path: u32, dir: [f32; 3], tmax: f32, contribution: [f32; 3], depth: u32 }
    struct GpuPixelAccum => "PixelAccum" { sum: [f32; 3], count: u32, rays: u32, pad0: u32, pad1: u32, pad2: u32 }
    /// A TLAS entry's record for the ray-query traversal (`traverse_ray_query.wgsl`).
    struct GpuRqInstance => "RqInstance" {
        instance: u32, frame_lo: u32, frame_hi: u32, alpha_geos: u32, geo0: u32, geo1: u32, pad0: u32, pad1: u32,
    }
    struct GpuBounce => "Bounce" { parity: u32, pad0: u32, pad1: u32, pad2: u32 }
    struct GpuDispatchArgs => "DispatchArgs" { x: u32, y: u32, z: u32 }
    /// Where each stage's indirect dispatch lies in the indirect-args buffer.
    struct GpuIndirectArgs => "IndirectArgs" {
        intersect: GpuDispatchArgs, shade: GpuDispatchArgs, escaped: GpuDispatchArgs, shadow: GpuDispatchArgs,
    }
}

/// Triangle flag: the material needs the stochastic alpha test during traversal.
pub const TRI_ALPHA: u32 = 1;
/// Material flags.
pub const MAT_MASK: u32 = 1;
pub const MAT_BLEND: u32 = 2;
/// Light kinds.
pub const LIGHT_TRIANGLE: u32 = 0;
pub const LIGHT_POINT: u32 = 1;
pub const LIGHT_DIRECTIONAL: u32 = 2;
/// Number of queue counters (`counts` in the WGSL) and the ones read back.
pub const N_COUNTS: usize = 9;
pub const Q_RAYS_TRACED: usize = 5;
pub const Q_SHADOWS_TRACED: usize = 6;
pub const Q_NONFINITE: usize = 7;
/// Traversal pushes dropped on a full stack (counted only with `RendererOptions::count_stack_drops`).
pub const Q_STACK_DROPS: usize = 8;
/// No texture / no light.
pub const NONE: u32 = u32::MAX;
/// Threads per workgroup of every wavefront kernel.
pub const WORKGROUP: u32 = 64;
