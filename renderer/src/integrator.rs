//! The wavefront path tracer's driver. One batch is cut into waves of paths; per wave the loop reads
//! like the algorithm:
//!
//! ```text
//! generate → for each segment: intersect → escaped | shade → shadow → … → accumulate
//! ```
//!
//! Queues live in storage buffers with atomic counters; tiny `prepare_*` kernels turn counts into
//! indirect dispatch sizes, so nothing is read back between bounces. A wave is one submission; only the
//! per-pixel sums come back at the end of a batch.

use std::time::Duration;

use wgpu::util::DeviceExt;

use crate::accel::{RayQueryScene, RqPlan, Traversal};
use crate::layout::*;
use crate::scene::{Materials, Scene};
use crate::upload::{self, SceneArrays};

/// One pixel of the animation volume.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct PixelRef {
    /// Absolute frame number (within the scene's frame range).
    pub frame: u32,
    pub x: u32,
    pub y: u32,
}

/// Pixels from anywhere in the animation, each rendered with `spp` samples from its first sample:
/// `first_samples[k]` for pixel k, or `first_sample` for every pixel when `first_samples` is empty (an
/// adaptive schedule sends pixels that have had different numbers of samples in one batch).
#[derive(Clone, Debug, Default)]
pub struct PixelBatch {
    pub pixels: Vec<PixelRef>,
    pub first_sample: u32,
    pub spp: u32,
    /// Empty, or one first sample index per pixel (then `first_sample` is not used).
    pub first_samples: Vec<u32>,
}

impl PixelBatch {
    /// Pixel `k`'s first sample index.
    pub fn first_of(&self, k: usize) -> u32 {
        self.first_samples
            .get(k)
            .copied()
            .unwrap_or(self.first_sample)
    }
}

/// Work done for a batch, usable by a scheduler as a cost measure.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WorkCounters {
    /// Camera and bounce rays traced (closest hit).
    pub rays: u64,
    /// Shadow rays traced (any hit).
    pub shadow_rays: u64,
    /// Path samples computed.
    pub samples: u64,
    /// Samples dropped because they were NaN or infinite.
    pub nonfinite: u64,
}

impl std::ops::AddAssign for WorkCounters {
    fn add_assign(&mut self, o: WorkCounters) {
        self.rays += o.rays;
        self.shadow_rays += o.shadow_rays;
        self.samples += o.samples;
        self.nonfinite += o.nonfinite;
    }
}

/// Per pixel, in batch order: the sum of its finite samples, how many there were, and the rays its
/// samples traced (closest-hit and shadow, finite samples or not: summed over the batch they are
/// `work.rays + work.shadow_rays`). Like a sample's value, a sample's rays depend only on the
/// sample, never on the batch that carried it.
#[derive(Clone, Debug, Default)]
pub struct BatchResult {
    pub sums: Vec<[f32; 3]>,
    pub counts: Vec<u32>,
    pub rays: Vec<u32>,
    pub work: WorkCounters,
}

/// Bytes of one pixel's accumulator on the device.
const ACCUM_BYTES: u64 = size_of::<GpuPixelAccum>() as u64;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(transparent)]
    Upload(#[from] upload::UploadError),
    #[error(
        "{what} needs {bytes} bytes, more than this adapter's {limit}-byte storage buffer limit"
    )]
    TooLarge {
        what: &'static str,
        bytes: u64,
        limit: u64,
    },
    #[error(
        "pixel {index} of the batch ({pixel:?}) is outside frames {frames:?} or the {width}x{height} image"
    )]
    PixelOutOfRange {
        index: usize,
        pixel: PixelRef,
        frames: std::ops::Range<u32>,
        width: u32,
        height: u32,
    },
    #[error(
        "a batch needs at least one sample per pixel and its sample indices must fit in 32 bits"
    )]
    BadSamples,
    #[error("a batch of {pixels} pixels names first samples for {firsts}")]
    FirstSamples { firsts: usize, pixels: usize },
    #[error("the GPU failed: {0}")]
    Device(String),
    #[error(transparent)]
    Accel(#[from] crate::accel::AccelError),
}

/// Seconds of a renderer's start-up, by step (`gridlight-worker bench` prints them).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Startup {
    /// The software BVH and the flat arrays (`upload::build`; the ray-query path needs its triangle
    /// order too).
    pub arrays_s: f64,
    /// The scene's buffers on the device.
    pub upload_s: f64,
    /// The driver's acceleration structures (ray-query traversal only), built and waited for.
    pub accel_s: f64,
    /// Compiling the kernels' pipelines (the driver's shader cache makes a second start cheaper).
    pub pipelines_s: f64,
}

/// How big the kernels' working set is.
#[derive(Clone, Copy, Debug)]
pub struct RendererOptions {
    /// Paths in flight per wave (queue capacity).
    pub wave_paths: u32,
    /// Pixels per chunk of a batch (the size of the result buffers).
    pub chunk_pixels: u32,
    /// Record per-stage GPU timestamps (when the adapter supports them).
    pub profile: bool,
    /// Count the traversal pushes the kernels drop because a BVH stack is full
    /// ([`Renderer::stack_drops`]; the depth bound of `bvh::build` should keep it 0). Off, the count is
    /// compiled out of the kernels (a pipeline-overridable constant); on by default in debug builds.
    pub count_stack_drops: bool,
    /// How the kernels find hits: the software BVH, or the driver's acceleration structures (the
    /// device must have been created with `Features::EXPERIMENTAL_RAY_QUERY`).
    pub traversal: Traversal,
}

impl Default for RendererOptions {
    fn default() -> Self {
        RendererOptions {
            wave_paths: 1 << 18,
            chunk_pixels: 1 << 20,
            profile: false,
            count_stack_drops: cfg!(debug_assertions),
            traversal: Traversal::Software,
        }
    }
}

impl RendererOptions {
    /// A CPU adapter gains little from huge waves and pays in memory; a GPU wants many paths in flight.
    pub fn for_adapter(info: &wgpu::AdapterInfo) -> Self {
        let wave_paths = if info.device_type == wgpu::DeviceType::Cpu {
            1 << 18
        } else {
            1 << 21
        };
        RendererOptions {
            wave_paths,
            ..RendererOptions::default()
        }
    }
}

/// The wavefront's stages, as the profile reports them (the three prepare kernels count as one).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stage {
    Generate,
    Intersect,
    Escaped,
    Shade,
    Shadow,
    Accumulate,
    Prepare,
}

/// Profile rows: one per [`Stage`], in its order, then their sum.
const STAGE_NAMES: [&str; 8] = [
    "generate",
    "intersect",
    "escaped",
    "shade",
    "shadow",
    "accumulate",
    "prepare",
    "total",
];
const TOTAL: usize = STAGE_NAMES.len() - 1;

/// Byte offset of one stage's dispatch in the indirect-args buffer (laid out as `IndirectArgs`).
macro_rules! indirect_at {
    ($stage:ident) => {
        std::mem::offset_of!(GpuIndirectArgs, $stage) as u64
    };
}

struct Pipelines {
    generate: wgpu::ComputePipeline,
    intersect: wgpu::ComputePipeline,
    escaped: wgpu::ComputePipeline,
    shade: wgpu::ComputePipeline,
    shadow: wgpu::ComputePipeline,
    accumulate: wgpu::ComputePipeline,
    prepare_intersect: wgpu::ComputePipeline,
    prepare_shade: wgpu::ComputePipeline,
    prepare_shadow: wgpu::ComputePipeline,
}

struct Profiler {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    period_ns: f32,
    capacity: u32,
    /// Nanoseconds per stage, accumulated over all waves since the last `take_profile`.
    totals: [f64; STAGE_NAMES.len()],
}

/// A scene on the GPU, ready to render batches of pixels.
pub struct Renderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    params: GpuParams,
    params_buf: wgpu::Buffer,
    pixels_buf: wgpu::Buffer,
    accum_buf: wgpu::Buffer,
    counts_buf: wgpu::Buffer,
    readback: wgpu::Buffer,
    scene_group: wgpu::BindGroup,
    wave_groups: [wgpu::BindGroup; 2],
    indirect_group: wgpu::BindGroup,
    indirect_buf: wgpu::Buffer,
    pipelines: Pipelines,
    options: RendererOptions,
    frames: std::ops::Range<u32>,
    profiler: Option<Profiler>,
    /// Traversal pushes dropped on a full stack, over every batch (counted with `count_stack_drops`).
    stack_drops: u64,
    startup: Startup,
    /// Keeps the scene buffers alive for the bind group.
    _buffers: Vec<wgpu::Buffer>,
    /// The ray-query traversal's acceleration structures (with `Traversal::RayQuery`).
    _accel: Option<RayQueryScene>,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer")
            .field("options", &self.options)
            .field("frames", &self.frames)
            .finish_non_exhaustive()
    }
}

fn storage_entry(binding: u32, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

fn uniform_entry(binding: u32) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Uniform,
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

impl Renderer {
    pub fn new(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        scene: &Scene,
    ) -> Result<Renderer, RenderError> {
        Self::with_options(device, queue, scene, RendererOptions::default())
    }

    pub fn with_options(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        scene: &Scene,
        options: RendererOptions,
    ) -> Result<Renderer, RenderError> {
        let t = std::time::Instant::now();
        let arrays = upload::build(scene)?;
        let arrays_s = t.elapsed().as_secs_f64();
        let mut r = Self::from_arrays(device, queue, scene, &arrays, options)?;
        r.startup.arrays_s = arrays_s;
        Ok(r)
    }

    /// Where this renderer's start-up went (the scene's own loading is the caller's).
    pub fn startup(&self) -> Startup {
        self.startup
    }

    /// A renderer of `scene` from its arrays as [`upload::build`] makes them (tests pass arrays built
    /// otherwise, e.g. with trees deeper than the kernels' stacks).
    pub fn from_arrays(
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        scene: &Scene,
        arrays: &SceneArrays,
        options: RendererOptions,
    ) -> Result<Renderer, RenderError> {
        // Validation problems (limits, shader compilation) become errors instead of wgpu's default panic.
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let options = options.fitted(&device.limits());
        let mut startup = Startup::default();
        let t = std::time::Instant::now();
        let scene_buffers = SceneBuffers::upload(device, arrays, options.traversal)?;
        startup.upload_s = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let accel = match options.traversal {
            Traversal::Software => None,
            Traversal::RayQuery => Some(RayQueryScene::build(
                device,
                queue,
                &RqPlan::new(scene, arrays),
                arrays,
            )?),
        };
        startup.accel_s = t.elapsed().as_secs_f64();
        let queues = WaveBuffers::new(device, &options);
        let layouts = Layouts::new(device, options.traversal);
        let groups = layouts.bind(device, &scene_buffers, accel.as_ref(), &queues);
        let t = std::time::Instant::now();
        let pipelines = Pipelines::new(device, &layouts, &options);
        startup.pipelines_s = t.elapsed().as_secs_f64();
        let params = GpuParams::for_scene(scene, arrays, &options);
        let profiler = (options.profile
            && device.features().contains(wgpu::Features::TIMESTAMP_QUERY))
        .then(|| Profiler::new(device, queue));
        if let Some(e) = pollster::block_on(oom.pop()) {
            let _ = pollster::block_on(scope.pop());
            return Err(RenderError::Device(format!(
                "out of GPU memory while uploading the scene: {e}"
            )));
        }
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Device(e.to_string()));
        }
        let BoundGroups {
            scene_group,
            wave_groups,
            indirect_group,
        } = groups;
        let WaveBuffers {
            params_buf,
            pixels_buf,
            accum_buf,
            counts_buf,
            readback,
            indirect_buf,
            ..
        } = queues;
        Ok(Renderer {
            device: device.clone(),
            queue: queue.clone(),
            params,
            params_buf,
            pixels_buf,
            accum_buf,
            counts_buf,
            readback,
            scene_group,
            wave_groups,
            indirect_group,
            indirect_buf,
            pipelines,
            options,
            frames: scene.frame_range(),
            profiler,
            stack_drops: 0,
            startup,
            _buffers: scene_buffers.buffers.to_vec(),
            _accel: accel,
        })
    }

    pub fn options(&self) -> RendererOptions {
        self.options
    }

    /// Traversal pushes the kernels dropped because a BVH stack was full, over every batch rendered so
    /// far: 0 unless a tree is deeper than its stack (`bvh::build` bounds them). Always 0 without
    /// [`RendererOptions::count_stack_drops`].
    pub fn stack_drops(&self) -> u64 {
        self.stack_drops
    }

    /// Renders every pixel of the batch with its sample range. Larger batches than the adapter can hold
    /// at once are cut into chunks and waves; the result does not depend on the cut.
    pub fn render(&mut self, batch: &PixelBatch) -> Result<BatchResult, RenderError> {
        let overflows = |first: u32| first.checked_add(batch.spp).is_none();
        if batch.spp == 0
            || overflows(batch.first_sample)
            || batch.first_samples.iter().any(|&f| overflows(f))
        {
            return Err(RenderError::BadSamples);
        }
        if !batch.first_samples.is_empty() && batch.first_samples.len() != batch.pixels.len() {
            return Err(RenderError::FirstSamples {
                firsts: batch.first_samples.len(),
                pixels: batch.pixels.len(),
            });
        }
        let (w, h) = (self.params.width, self.params.height);
        for (index, p) in batch.pixels.iter().enumerate() {
            if !self.frames.contains(&p.frame) || p.x >= w || p.y >= h {
                return Err(RenderError::PixelOutOfRange {
                    index,
                    pixel: *p,
                    frames: self.frames.clone(),
                    width: w,
                    height: h,
                });
            }
        }
        let mut result = BatchResult {
            sums: Vec::with_capacity(batch.pixels.len()),
            counts: Vec::with_capacity(batch.pixels.len()),
            rays: Vec::with_capacity(batch.pixels.len()),
            work: WorkCounters::default(),
        };
        // Paths of a chunk are numbered in 32 bits.
        let chunk = (self.options.chunk_pixels as u64)
            .min(u32::MAX as u64 / batch.spp as u64)
            .max(1) as usize;
        for (c, pixels) in batch.pixels.chunks(chunk).enumerate() {
            let first = |k: usize| batch.first_of(c * chunk + k);
            self.render_chunk(pixels, first, batch.spp, &mut result)?;
        }
        Ok(result)
    }

    fn render_chunk(
        &mut self,
        pixels: &[PixelRef],
        first_sample: impl Fn(usize) -> u32,
        spp: u32,
        out: &mut BatchResult,
    ) -> Result<(), RenderError> {
        let gpu_pixels: Vec<GpuPixel> = pixels
            .iter()
            .enumerate()
            .map(|(k, p)| GpuPixel {
                frame: p.frame - self.frames.start,
                x: p.x,
                y: p.y,
                seed: crate::sobol::pixel_seed(self.params.seed, p.frame, p.x, p.y),
                first_sample: first_sample(k),
            })
            .collect();
        self.queue
            .write_buffer(&self.pixels_buf, 0, bytemuck::cast_slice(&gpu_pixels));
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.clear_buffer(&self.accum_buf, 0, Some(pixels.len() as u64 * ACCUM_BYTES));
        enc.clear_buffer(&self.counts_buf, 0, None);
        self.queue.submit([enc.finish()]);

        let total = pixels.len() as u64 * spp as u64;
        let mut base = 0u64;
        while base < total {
            let count = (total - base).min(self.options.wave_paths as u64) as u32;
            self.params.spp = spp;
            self.params.n_pixels = pixels.len() as u32;
            self.params.wave_base = base as u32;
            self.params.wave_count = count;
            self.queue
                .write_buffer(&self.params_buf, 0, bytemuck::bytes_of(&self.params));
            self.record_wave(base, count, spp, pixels.len() as u64)?;
            base += count as u64;
        }

        let accum_bytes = pixels.len() as u64 * ACCUM_BYTES;
        let mut enc = self.device.create_command_encoder(&Default::default());
        enc.copy_buffer_to_buffer(&self.accum_buf, 0, &self.readback, 0, accum_bytes);
        enc.copy_buffer_to_buffer(
            &self.counts_buf,
            0,
            &self.readback,
            accum_bytes,
            (N_COUNTS * 4) as u64,
        );
        self.queue.submit([enc.finish()]);
        let bytes = read_buffer(
            &self.device,
            &self.readback,
            accum_bytes + (N_COUNTS * 4) as u64,
        )?;
        let accum: &[GpuPixelAccum] = bytemuck::cast_slice(&bytes[..accum_bytes as usize]);
        let counts: &[u32] = bytemuck::cast_slice(&bytes[accum_bytes as usize..]);
        out.sums.extend(accum.iter().map(|a| a.sum));
        out.counts.extend(accum.iter().map(|a| a.count));
        out.rays.extend(accum.iter().map(|a| a.rays));
        out.work.rays += counts[Q_RAYS_TRACED] as u64;
        out.work.shadow_rays += counts[Q_SHADOWS_TRACED] as u64;
        out.work.nonfinite += counts[Q_NONFINITE] as u64;
        out.work.samples += total;
        if counts[Q_STACK_DROPS] > 0 {
            self.stack_drops += counts[Q_STACK_DROPS] as u64;
            tracing::warn!(
                dropped = counts[Q_STACK_DROPS],
                "BVH traversal dropped pushes on a full stack: a tree is deeper than the kernels' stack, \
                 and some rays missed what they should have hit"
            );
        }
        Ok(())
    }

    /// Records and submits one wave: generate, `max_depth` bounces, accumulate.
    fn record_wave(
        &mut self,
        base: u64,
        count: u32,
        spp: u32,
        n_pixels: u64,
    ) -> Result<(), RenderError> {
        let groups = |n: u64| n.div_ceil(WORKGROUP as u64) as u32;
        let first_px = base / spp as u64;
        let last_px = ((base + count as u64 - 1) / spp as u64).min(n_pixels - 1);
        let mut enc = self.device.create_command_encoder(&Default::default());
        let mut stages = StageRecorder::new(&mut enc, self.profiler.as_ref());
        let p = &self.pipelines;
        stages.run(
            Stage::Generate,
            &p.generate,
            &self.scene_group,
            &self.wave_groups[0],
            None,
            Dispatch::Direct(groups(count as u64)),
        );
        let indirect = |at: u64| Dispatch::Indirect(&self.indirect_buf, at);
        for bounce in 0..self.params.max_depth as usize {
            let wave = &self.wave_groups[bounce % 2];
            let ind = Some(&self.indirect_group);
            let scene = &self.scene_group;
            let prepare = Dispatch::Direct(1);
            stages.run(
                Stage::Prepare,
                &p.prepare_intersect,
                scene,
                wave,
                ind,
                prepare,
            );
            let intersect = indirect(indirect_at!(intersect));
            stages.run(Stage::Intersect, &p.intersect, scene, wave, None, intersect);
            stages.run(Stage::Prepare, &p.prepare_shade, scene, wave, ind, prepare);
            let escaped = indirect(indirect_at!(escaped));
            stages.run(Stage::Escaped, &p.escaped, scene, wave, None, escaped);
            let shade = indirect(indirect_at!(shade));
            stages.run(Stage::Shade, &p.shade, scene, wave, None, shade);
            stages.run(Stage::Prepare, &p.prepare_shadow, scene, wave, ind, prepare);
            let shadow = indirect(indirect_at!(shadow));
            stages.run(Stage::Shadow, &p.shadow, scene, wave, None, shadow);
        }
        stages.run(
            Stage::Accumulate,
            &p.accumulate,
            &self.scene_group,
            &self.wave_groups[0],
            None,
            Dispatch::Direct(groups(last_px - first_px + 1)),
        );
        let used = stages.finish();
        if let Some(prof) = &self.profiler
            && !used.is_empty()
        {
            enc.resolve_query_set(&prof.queries, 0..used.len() as u32 * 2, &prof.resolve, 0);
            enc.copy_buffer_to_buffer(&prof.resolve, 0, &prof.readback, 0, used.len() as u64 * 16);
        }
        self.queue.submit([enc.finish()]);
        if let Some(prof) = &mut self.profiler
            && !used.is_empty()
        {
            let bytes = read_buffer(&self.device, &prof.readback, used.len() as u64 * 16)?;
            let ts: &[u64] = bytemuck::cast_slice(&bytes);
            for (k, &stage) in used.iter().enumerate() {
                let ns = ts[2 * k + 1].saturating_sub(ts[2 * k]) as f64 * prof.period_ns as f64;
                prof.totals[stage as usize] += ns;
                prof.totals[TOTAL] += ns;
            }
        }
        Ok(())
    }

    /// Seconds spent per stage since the last call (empty without profiling support).
    pub fn take_profile(&mut self) -> Vec<(&'static str, Duration)> {
        match &mut self.profiler {
            None => Vec::new(),
            Some(p) => {
                let out = STAGE_NAMES
                    .iter()
                    .zip(p.totals)
                    .map(|(n, ns)| (*n, Duration::from_nanos(ns as u64)))
                    .collect();
                p.totals = [0.0; STAGE_NAMES.len()];
                out
            }
        }
    }
}

impl RendererOptions {
    /// These options within the device's limits: the ray queue holds two halves of `wave_paths`
    /// entries inside one binding, and every dispatch inside the workgroup-count limit.
    fn fitted(mut self, limits: &wgpu::Limits) -> RendererOptions {
        let max_binding = limits.max_storage_buffer_binding_size;
        let max_wave = (max_binding / (2 * size_of::<GpuRayWork>() as u64))
            .min(limits.max_compute_workgroups_per_dimension as u64 * WORKGROUP as u64)
            as u32;
        self.wave_paths = self.wave_paths.clamp(WORKGROUP, max_wave);
        self.chunk_pixels = self
            .chunk_pixels
            .clamp(
                1,
                (max_binding / (size_of::<GpuPixel>() as u64).max(ACCUM_BYTES)) as u32,
            )
            .min(limits.max_compute_workgroups_per_dimension * WORKGROUP);
        self
    }
}

/// The scene's arrays on the device, in binding order (group 0, bindings 1..=14).
struct SceneBuffers {
    buffers: [wgpu::Buffer; 14],
}

impl SceneBuffers {
    /// The software trees are uploaded for the software traversal only: the ray-query kernels never
    /// read them (their bindings get a placeholder).
    fn upload(
        device: &wgpu::Device,
        a: &SceneArrays,
        traversal: Traversal,
    ) -> Result<SceneBuffers, RenderError> {
        let software = traversal == Traversal::Software;
        let tree = |nodes: &[GpuBvhNode]| -> Vec<u8> {
            if software {
                bytemuck::cast_slice(nodes).to_vec()
            } else {
                Vec::new()
            }
        };
        let max_binding = device.limits().max_storage_buffer_binding_size;
        let storage =
            |what: &'static str, bytes: &[u8], min: usize| -> Result<wgpu::Buffer, RenderError> {
                let mut data = bytes.to_vec();
                if data.len() < min {
                    data.resize(min, 0); // bindings may not be empty
                }
                if data.len() as u64 > max_binding {
                    return Err(RenderError::TooLarge {
                        what,
                        bytes: data.len() as u64,
                        limit: max_binding,
                    });
                }
                Ok(
                    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                        label: Some(what),
                        contents: &data,
                        usage: wgpu::BufferUsages::STORAGE,
                    }),
                )
            };
        Ok(SceneBuffers {
            buffers: [
                storage("cameras", bytemuck::cast_slice(&a.cameras), 64)?,
                storage("instances", bytemuck::cast_slice(&a.instances), 112)?,
                storage("top-level BVH", &tree(&a.tlas), 64)?,
                storage(
                    "bottom-level BVH",
                    &if software {
                        bytemuck::cast_slice(&a.wide).to_vec()
                    } else {
                        Vec::new()
                    },
                    64,
                )?,
                storage("triangles", bytemuck::cast_slice(&a.tris), 48)?,
                storage(
                    "triangle shading data",
                    bytemuck::cast_slice(&a.tri_info),
                    16,
                )?,
                storage("vertices", bytemuck::cast_slice(&a.vertices), 32)?,
                storage("materials", bytemuck::cast_slice(&a.materials), 144)?,
                storage("image table", bytemuck::cast_slice(&a.images), 16)?,
                storage("textures", bytemuck::cast_slice(&a.texels), 4)?,
                storage("lights", bytemuck::cast_slice(&a.lights), 16)?,
                storage("light alias table", bytemuck::cast_slice(&a.alias), 16)?,
                storage("punctual lights", bytemuck::cast_slice(&a.punctual), 32)?,
                storage(
                    "triangle light ranks",
                    bytemuck::cast_slice(&a.tri_light),
                    4,
                )?,
            ],
        })
    }
}

/// The wavefront's queues and the per-batch buffers, sized for `wave_paths` paths.
struct WaveBuffers {
    params_buf: wgpu::Buffer,
    pixels_buf: wgpu::Buffer,
    accum_buf: wgpu::Buffer,
    counts_buf: wgpu::Buffer,
    readback: wgpu::Buffer,
    paths_buf: wgpu::Buffer,
    rays_buf: wgpu::Buffer,
    hits_buf: wgpu::Buffer,
    misses_buf: wgpu::Buffer,
    shadows_buf: wgpu::Buffer,
    indirect_buf: wgpu::Buffer,
    bounce_bufs: [wgpu::Buffer; 2],
}

fn create_buffer(
    device: &wgpu::Device,
    label: &str,
    size: u64,
    usage: wgpu::BufferUsages,
) -> wgpu::Buffer {
    device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size,
        usage,
        mapped_at_creation: false,
    })
}

impl WaveBuffers {
    fn new(device: &wgpu::Device, options: &RendererOptions) -> WaveBuffers {
        let create = |label: &str, size: u64, usage| create_buffer(device, label, size, usage);
        let sto = wgpu::BufferUsages::STORAGE;
        let w = options.wave_paths as u64;
        let pixels_buf = create(
            "pixels",
            options.chunk_pixels as u64 * size_of::<GpuPixel>() as u64,
            sto | wgpu::BufferUsages::COPY_DST,
        );
        let accum_buf = create(
            "accum",
            options.chunk_pixels as u64 * ACCUM_BYTES,
            sto | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        );
        let counts_buf = create(
            "queue counts",
            (N_COUNTS * 4) as u64,
            sto | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        );
        let readback = create(
            "readback",
            options.chunk_pixels as u64 * ACCUM_BYTES + (N_COUNTS * 4) as u64,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        );
        let paths_buf = create("path states", w * 32, sto);
        let rays_buf = create("ray queues", 2 * w * 32, sto);
        let hits_buf = create("hit queue", w * 32, sto);
        let misses_buf = create("escaped queue", w * 4, sto);
        let shadows_buf = create("shadow queue", w * 48, sto);
        let indirect_buf = create(
            "indirect args",
            size_of::<GpuIndirectArgs>() as u64,
            sto | wgpu::BufferUsages::INDIRECT,
        );
        let params_buf = create(
            "params",
            size_of::<GpuParams>() as u64,
            wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
        );
        let bounce_bufs = [0u32, 1].map(|p| {
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("bounce parity"),
                contents: bytemuck::bytes_of(&GpuBounce {
                    parity: p,
                    pad0: 0,
                    pad1: 0,
                    pad2: 0,
                }),
                usage: wgpu::BufferUsages::UNIFORM,
            })
        });

        WaveBuffers {
            params_buf,
            pixels_buf,
            accum_buf,
            counts_buf,
            readback,
            paths_buf,
            rays_buf,
            hits_buf,
            misses_buf,
            shadows_buf,
            indirect_buf,
            bounce_bufs,
        }
    }
}

/// The three bind group layouts: the scene (group 0), one wave's queues (group 1) and the prepare
/// kernels' indirect arguments (group 2).
struct Layouts {
    scene: wgpu::BindGroupLayout,
    wave: wgpu::BindGroupLayout,
    indirect: wgpu::BindGroupLayout,
}

struct BoundGroups {
    scene_group: wgpu::BindGroup,
    /// By bounce parity.
    wave_groups: [wgpu::BindGroup; 2],
    indirect_group: wgpu::BindGroup,
}

impl Layouts {
    fn new(device: &wgpu::Device, traversal: Traversal) -> Layouts {
        let mut scene_entries = vec![uniform_entry(0)];
        scene_entries.extend((1..=15).map(|i| storage_entry(i, true)));
        if traversal == Traversal::RayQuery {
            // traverse_ray_query.wgsl: the TLAS and its two lookup arrays.
            scene_entries.push(wgpu::BindGroupLayoutEntry {
                binding: 16,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::AccelerationStructure {
                    vertex_return: false,
                },
                count: None,
            });
            scene_entries.extend((17..=18).map(|i| storage_entry(i, true)));
        }
        let scene_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("scene"),
            entries: &scene_entries,
        });
        let mut wave_entries = vec![uniform_entry(0)];
        wave_entries.extend((1..=7).map(|i| storage_entry(i, false)));
        let wave_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("wave"),
            entries: &wave_entries,
        });
        let indirect_layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("indirect"),
            entries: &[storage_entry(0, false)],
        });
        Layouts {
            scene: scene_layout,
            wave: wave_layout,
            indirect: indirect_layout,
        }
    }

    fn bind(
        &self,
        device: &wgpu::Device,
        scene: &SceneBuffers,
        accel: Option<&RayQueryScene>,
        q: &WaveBuffers,
    ) -> BoundGroups {
        let mut scene_bind: Vec<wgpu::BindGroupEntry> = vec![wgpu::BindGroupEntry {
            binding: 0,
            resource: q.params_buf.as_entire_binding(),
        }];
        scene_bind.extend(
            scene
                .buffers
                .iter()
                .enumerate()
                .map(|(i, b)| wgpu::BindGroupEntry {
                    binding: i as u32 + 1,
                    resource: b.as_entire_binding(),
                }),
        );
        scene_bind.push(wgpu::BindGroupEntry {
            binding: 15,
            resource: q.pixels_buf.as_entire_binding(),
        });
        if let Some(a) = accel {
            scene_bind.extend([
                wgpu::BindGroupEntry {
                    binding: 16,
                    resource: a.tlas.as_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 17,
                    resource: a.instances.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 18,
                    resource: a.tris.as_entire_binding(),
                },
            ]);
        }
        let scene_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("scene"),
            layout: &self.scene,
            entries: &scene_bind,
        });
        let wave_groups = [0usize, 1].map(|p| {
            let bufs = [
                &q.bounce_bufs[p],
                &q.paths_buf,
                &q.rays_buf,
                &q.hits_buf,
                &q.misses_buf,
                &q.shadows_buf,
                &q.counts_buf,
                &q.accum_buf,
            ];
            let entries: Vec<wgpu::BindGroupEntry> = bufs
                .iter()
                .enumerate()
                .map(|(i, b)| wgpu::BindGroupEntry {
                    binding: i as u32,
                    resource: b.as_entire_binding(),
                })
                .collect();
            device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("wave"),
                layout: &self.wave,
                entries: &entries,
            })
        });
        let indirect_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("indirect"),
            layout: &self.indirect,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: q.indirect_buf.as_entire_binding(),
            }],
        });

        BoundGroups {
            scene_group,
            wave_groups,
            indirect_group,
        }
    }
}

impl Pipelines {
    /// One compute pipeline per kernel (compiling the WGSL, slow on lavapipe).
    fn new(device: &wgpu::Device, layouts: &Layouts, options: &RendererOptions) -> Pipelines {
        let kernel_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("kernels"),
            bind_group_layouts: &[Some(&layouts.scene), Some(&layouts.wave)],
            immediate_size: 0,
        });
        let prepare_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("prepare"),
            bind_group_layouts: &[
                Some(&layouts.scene),
                Some(&layouts.wave),
                Some(&layouts.indirect),
            ],
            immediate_size: 0,
        });
        let module = |file: &str| {
            device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(file),
                source: wgpu::ShaderSource::Wgsl(
                    crate::shaders::module_source_with(file, options.traversal).into(),
                ),
            })
        };
        // Every module declares the override (common.wgsl); off, the count is compiled out.
        let constants = [("COUNT_STACK_DROPS", options.count_stack_drops as u8 as f64)];
        let pipeline = |m: &wgpu::ShaderModule, layout: &wgpu::PipelineLayout, entry: &str| {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: Some(layout),
                module: m,
                entry_point: Some(entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: &constants,
                    ..Default::default()
                },
                cache: None,
            })
        };
        let prep = module("prepare.wgsl");
        Pipelines {
            generate: pipeline(&module("generate.wgsl"), &kernel_layout, "generate"),
            intersect: pipeline(&module("intersect.wgsl"), &kernel_layout, "intersect"),
            escaped: pipeline(&module("escaped.wgsl"), &kernel_layout, "escaped"),
            shade: pipeline(&module("shade.wgsl"), &kernel_layout, "shade"),
            shadow: pipeline(&module("shadow.wgsl"), &kernel_layout, "shadow"),
            accumulate: pipeline(&module("accumulate.wgsl"), &kernel_layout, "accumulate"),
            prepare_intersect: pipeline(&prep, &prepare_layout, "prepare_intersect"),
            prepare_shade: pipeline(&prep, &prepare_layout, "prepare_shade"),
            prepare_shadow: pipeline(&prep, &prepare_layout, "prepare_shadow"),
        }
    }
}

impl GpuParams {
    /// The uniforms that stay fixed for this scene; the per-batch fields start at zero.
    fn for_scene(scene: &Scene, a: &SceneArrays, options: &RendererOptions) -> GpuParams {
        let s = &scene.settings;
        GpuParams {
            width: s.width,
            height: s.height,
            max_depth: s.max_depth,
            spp: 1,
            wave_base: 0,
            wave_count: 0,
            n_pixels: 0,
            seed: s.seed,
            lambert: (s.materials == Materials::Lambert) as u32,
            n_instances: a.n_instances,
            n_punctual: a.n_punctual,
            n_lights: a.lights.len() as u32,
            tlas_nodes_per_frame: a.tlas_nodes_per_frame,
            frame_count: scene.frame_count(),
            queue_capacity: options.wave_paths,
            sampler: match s.sampler {
                crate::Sampler::OwenSobol => 0,
                crate::Sampler::Independent => 1,
            },
            pad0: 0,
            pad1: 0,
            pad2: 0,
            pad3: 0,
            env: [scene.env[0], scene.env[1], scene.env[2], 0.0],
            extent: [a.near, a.diagonal * 4.0, 0.0, 0.0],
            sobol: crate::sobol::shader_table(),
        }
    }
}

impl Profiler {
    fn new(device: &wgpu::Device, queue: &wgpu::Queue) -> Profiler {
        let create = |label: &str, size: u64, usage| create_buffer(device, label, size, usage);
        let capacity = 512;
        Profiler {
            queries: device.create_query_set(&wgpu::QuerySetDescriptor {
                label: Some("stage timestamps"),
                ty: wgpu::QueryType::Timestamp,
                count: capacity,
            }),
            resolve: create(
                "timestamps",
                capacity as u64 * 8,
                wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
            ),
            readback: create(
                "timestamps readback",
                capacity as u64 * 8,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            ),
            period_ns: queue.get_timestamp_period(),
            capacity,
            totals: [0.0; STAGE_NAMES.len()],
        }
    }
}

#[derive(Clone, Copy)]
enum Dispatch<'a> {
    Direct(u32),
    Indirect(&'a wgpu::Buffer, u64),
}

/// Records stage dispatches: all in one compute pass normally, or one timed pass per stage when profiling.
struct StageRecorder<'e> {
    enc: &'e mut wgpu::CommandEncoder,
    pass: Option<wgpu::ComputePass<'static>>,
    profiler: Option<(&'e wgpu::QuerySet, u32)>,
    used: Vec<Stage>,
}

impl<'e> StageRecorder<'e> {
    fn new(enc: &'e mut wgpu::CommandEncoder, profiler: Option<&'e Profiler>) -> Self {
        StageRecorder {
            enc,
            pass: None,
            profiler: profiler.map(|p| (&p.queries, p.capacity)),
            used: Vec::new(),
        }
    }

    fn run(
        &mut self,
        stage: Stage,
        pipeline: &wgpu::ComputePipeline,
        scene: &wgpu::BindGroup,
        wave: &wgpu::BindGroup,
        indirect: Option<&wgpu::BindGroup>,
        dispatch: Dispatch<'_>,
    ) {
        let timed = match self.profiler {
            Some((_, cap)) => ((self.used.len() as u32 + 1) * 2) <= cap,
            None => false,
        };
        if timed {
            self.pass = None;
        }
        let pass = match (&mut self.pass, timed) {
            (Some(p), false) => p,
            _ => {
                let timestamp_writes = if timed {
                    let (qs, _) = self.profiler.unwrap();
                    let i = self.used.len() as u32 * 2;
                    self.used.push(stage);
                    Some(wgpu::ComputePassTimestampWrites {
                        query_set: qs,
                        beginning_of_pass_write_index: Some(i),
                        end_of_pass_write_index: Some(i + 1),
                    })
                } else {
                    None
                };
                let pass = self
                    .enc
                    .begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: None,
                        timestamp_writes,
                    })
                    .forget_lifetime();
                self.pass.insert(pass)
            }
        };
        pass.set_pipeline(pipeline);
        pass.set_bind_group(0, scene, &[]);
        pass.set_bind_group(1, wave, &[]);
        if let Some(ind) = indirect {
            pass.set_bind_group(2, ind, &[]);
        }
        match dispatch {
            Dispatch::Direct(n) => pass.dispatch_workgroups(n.max(1), 1, 1),
            Dispatch::Indirect(buf, offset) => pass.dispatch_workgroups_indirect(buf, offset),
        }
        if timed {
            self.pass = None;
        }
    }

    fn finish(mut self) -> Vec<Stage> {
        self.pass = None;
        self.used
    }
}

/// Maps `buffer`, copies out its first `len` bytes and unmaps it.
fn read_buffer(
    device: &wgpu::Device,
    buffer: &wgpu::Buffer,
    len: u64,
) -> Result<Vec<u8>, RenderError> {
    let slice = buffer.slice(..len);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| RenderError::Device(e.to_string()))?;
    rx.recv()
        .map_err(|e| RenderError::Device(e.to_string()))?
        .map_err(|e| RenderError::Device(e.to_string()))?;
    let out = slice
        .get_mapped_range()
        .map_err(|e| RenderError::Device(e.to_string()))?
        .to_vec();
    buffer.unmap();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The profile's rows are named after the stages, in their order, and the dispatch offsets are
    /// where the prepare kernels write (checked against naga's layout by `host_structs_match_wgsl_layout`).
    #[test]
    fn stages_and_offsets_are_named() {
        use Stage::*;
        for s in [
            Generate, Intersect, Escaped, Shade, Shadow, Accumulate, Prepare,
        ] {
            assert_eq!(STAGE_NAMES[s as usize], format!("{s:?}").to_lowercase());
        }
        assert_eq!(TOTAL, Prepare as usize + 1);
        let at = [
            indirect_at!(intersect),
            indirect_at!(shade),
            indirect_at!(escaped),
            indirect_at!(shadow),
        ];
        assert_eq!(at, [0, 12, 24, 36]);
        assert_eq!(size_of::<GpuIndirectArgs>(), 48);
    }
}
