//! `gridlight-worker`: renders pixels of an animation on this machine's GPU (or lavapipe).
//!
//! - `render`: whole frames to `DIR/frame_NNNN.exr` (channels R, G, B = mean radiance, spp).
//! - `bench`: samples/s and rays/s on `builtin:cornell` and the Sponza stand-in, as JSON lines.
//! - `connect`: work for a `gridlight-master` until its run is over.
//! - `tape`: every sample of every pixel up to a depth into a sample tape (`gridlight_frames::tape`),
//!   which the experiments replay.
//! - `build-id`: the version and shader hash that key caches of rendered pictures.
//! - `preview`: an EXR frame as an sRGB PNG at an exposure.

mod connect;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use glam::Vec3;
use gridlight_proto::settings::{Materials, SceneFlags, SceneSettings, parse_floats};
use gridlight_renderer::{
    Gpu, LookAt, PixelBatch, PixelRef, Renderer, RendererOptions, Scene, SceneSource, SceneSpec,
    Traversal,
};

/// `--traversal`: how the kernels find hits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum TraversalArg {
    /// Ray queries where the adapter has them, except lavapipe, where they measured slower (see
    /// `choose_traversal`); else the software BVH.
    Auto,
    /// The software BVH, walked in WGSL: every adapter.
    Software,
    /// The driver's acceleration structures (wgpu's EXPERIMENTAL_RAY_QUERY): an error where the
    /// adapter has none.
    RayQuery,
}

/// The traversal `arg` asks for on this adapter, or why it cannot have it.
///
/// `auto` takes ray queries on every adapter that has them — on a GPU, its ray-tracing hardware (not
/// yet measured: no GPU was lent) — except lavapipe, where the driver's traversal runs on the same CPU
/// cores as the WGSL one and measured slower (docs/perf.md).
pub fn choose_traversal(gpu: &Gpu, arg: TraversalArg) -> Result<Traversal> {
    match arg {
        TraversalArg::Software => Ok(Traversal::Software),
        TraversalArg::RayQuery if gpu.has_ray_query() => Ok(Traversal::RayQuery),
        TraversalArg::RayQuery => bail!(
            "--traversal ray-query: the adapter {} has no ray queries (wgpu's \
             EXPERIMENTAL_RAY_QUERY; Vulkan's VK_KHR_ray_query); use --traversal software or auto",
            gpu.describe()
        ),
        TraversalArg::Auto => Ok(gridlight_renderer::gpu::auto_traversal(
            &gpu.info,
            gpu.has_ray_query(),
        )),
    }
}

#[derive(Parser)]
#[command(
    name = "gridlight-worker",
    version,
    about = "gridlight's GPU worker: renders pixels of an animation"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Work for a gridlight master: get jobs, render them, submit the results, until told to stop.
    Connect(connect::ConnectArgs),
    /// Render whole frames to DIR/frame_NNNN.exr.
    Render(RenderArgs),
    /// Render every sample of every pixel up to a depth into a sample tape (the experiments replay
    /// it instead of rendering the same samples again; `gridlight_frames::tape`).
    Tape(TapeArgs),
    /// Print samples/s and rays/s (JSON lines) on builtin:cornell and the Sponza stand-in.
    Bench(BenchArgs),
    /// Print the renderer's build id (version + shader hash) that keys caches of rendered pictures.
    BuildId,
    /// Convert an EXR frame to an sRGB PNG preview.
    Preview {
        input: PathBuf,
        output: PathBuf,
        /// Exposure in stops.
        #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
        ev: f32,
    },
}

/// Scene and camera options: the run settings' own flags (the master's names and defaults) and a
/// look-at for pictures outside any run.
#[derive(Args, Clone)]
struct SceneArgs {
    #[command(flatten)]
    settings: SceneFlags,
    /// Camera eye and target: ox,oy,oz,tx,ty,tz (write --lookat=-1,… for a negative first value),
    /// with --up and --yfov; not with --camera-path.
    #[arg(long, allow_hyphen_values = true)]
    lookat: Option<String>,
}

#[derive(Args)]
struct RenderArgs {
    #[command(flatten)]
    scene: SceneArgs,
    #[arg(long)]
    spp: u32,
    #[arg(long)]
    out: PathBuf,
    /// Also write the work done (seconds, samples, rays; in total and per frame) as JSON to this file.
    #[arg(long)]
    stats: Option<PathBuf>,
    /// How the kernels find hits.
    #[arg(long, value_enum, default_value = "auto")]
    traversal: TraversalArg,
}

#[derive(Args)]
struct TapeArgs {
    #[command(flatten)]
    settings: SceneFlags,
    /// Samples per pixel: indices 0..DEPTH.
    #[arg(long)]
    depth: u32,
    #[arg(long)]
    out: PathBuf,
    /// How the kernels find hits.
    #[arg(long, value_enum, default_value = "auto")]
    traversal: TraversalArg,
}

#[derive(Args)]
struct BenchArgs {
    /// The Sponza stand-in (default: ../shared/scenes/sponza_dabrovic/sponza.gltf if present).
    #[arg(long)]
    sponza: Option<PathBuf>,
    #[arg(long, default_value_t = 160)]
    width: u32,
    #[arg(long, default_value_t = 120)]
    height: u32,
    #[arg(long, default_value_t = 256)]
    spp: u32,
    #[arg(long, default_value_t = 8)]
    max_depth: u32,
    /// Only this scene: cornell or sponza.
    #[arg(long)]
    only: Option<String>,
    /// Paths per wave (default: chosen for the adapter).
    #[arg(long)]
    wave: Option<u32>,
    /// Only this traversal (`auto`: the one `render` and `connect` would take) [default: each the
    /// adapter has, side by side].
    #[arg(long, value_enum)]
    traversal: Option<TraversalArg>,
}

impl SceneArgs {
    /// The settings given, their defaults for the rest, and the look-at that replaces the camera.
    fn resolve(&self) -> Result<(SceneSettings, Option<LookAt>)> {
        let settings = self.settings.resolve(&SceneSettings::default())?;
        let look_at = match &self.lookat {
            None => None,
            Some(_) if !settings.camera_path.is_empty() => {
                bail!("give --lookat or --camera-path, not both")
            }
            Some(l) => {
                let v = parse_floats::<6>(l).context("--lookat")?;
                Some(LookAt {
                    eye: Vec3::new(v[0], v[1], v[2]),
                    target: Vec3::new(v[3], v[4], v[5]),
                    up: Vec3::from(settings.up),
                    yfov: settings.yfov,
                })
            }
        };
        Ok((settings, look_at))
    }
}

fn build_scene(settings: &SceneSettings, look_at: Option<LookAt>) -> Result<Scene> {
    let spec = SceneSpec::from_settings(settings, SceneSource::parse(&settings.scene)?, look_at);
    let t = Instant::now();
    let scene = Scene::build(&spec)?;
    for w in &scene.warnings {
        eprintln!("warning: {}: {w}", scene.label);
    }
    tracing::info!(
        triangles = scene.triangles.len(),
        seconds = t.elapsed().as_secs_f64(),
        "scene loaded"
    );
    Ok(scene)
}

fn render(args: RenderArgs) -> Result<()> {
    if args.spp == 0 {
        bail!("--spp must be at least 1");
    }
    let (settings, look_at) = args.scene.resolve()?;
    let scene = build_scene(&settings, look_at)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let gpu = Gpu::new()?;
    gpu.log_start("render");
    let traversal = choose_traversal(&gpu, args.traversal)?;
    eprintln!(
        "adapter: {} (traversal {})",
        gpu.describe(),
        traversal.name()
    );
    let t_build = Instant::now();
    let mut renderer = renderer_for(&gpu, &scene, traversal)?;
    tracing::info!(seconds = t_build.elapsed().as_secs_f64(), "renderer ready");
    let (w, h) = (settings.width, settings.height);
    let frames: Vec<u32> = settings.frames.clone().collect();
    let bar =
        indicatif::ProgressBar::new(frames.len() as u64 * w as u64 * h as u64 * args.spp as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {percent}% frame {msg} ({eta} left)",
        )
        .expect("valid template"),
    );
    let start = Instant::now();
    // Without a terminal (a batch system, the experiment's log) the bar is hidden: a line every 10 s.
    let log = !std::io::stderr().is_terminal();
    let mut last_log = Instant::now();
    let total = frames.len() as u64 * w as u64 * h as u64 * args.spp as u64;
    let mut done = 0u64;
    let mut work = gridlight_renderer::WorkCounters::default();
    let mut per_frame = Vec::with_capacity(frames.len());
    // Samples per batch: enough to keep the device busy, small enough for a responsive progress bar.
    let spp_step = ((4u64 << 20) / (w as u64 * h as u64)).clamp(1, args.spp as u64) as u32;
    for &frame in &frames {
        bar.set_message(frame.to_string());
        let mut batch = PixelBatch {
            first_samples: Vec::new(),
            pixels: (0..h)
                .flat_map(|y| (0..w).map(move |x| PixelRef { frame, x, y }))
                .collect(),
            first_sample: 0,
            spp: 0,
        };
        let n = batch.pixels.len();
        let frame_start = Instant::now();
        let mut frame_work = gridlight_renderer::WorkCounters::default();
        let mut sums = vec![[0f32; 3]; n];
        let mut counts = vec![0u32; n];
        while batch.first_sample < args.spp {
            batch.spp = spp_step.min(args.spp - batch.first_sample);
            let r = renderer.render(&batch)?;
            for i in 0..n {
                for (s, x) in sums[i].iter_mut().zip(r.sums[i]) {
                    *s += x;
                }
                counts[i] += r.counts[i];
            }
            frame_work += r.work;
            batch.first_sample += batch.spp;
            bar.inc(n as u64 * batch.spp as u64);
            done += n as u64 * batch.spp as u64;
            if log && last_log.elapsed().as_secs_f64() >= 10.0 {
                last_log = Instant::now();
                let t = start.elapsed().as_secs_f64();
                eprintln!(
                    "render: {:.1} % of {total} samples, frame {frame} ({} of {}), {t:.0} s elapsed, about {:.0} s left",
                    100.0 * done as f64 / total as f64,
                    frame - frames[0] + 1,
                    frames.len(),
                    t * (total - done) as f64 / done.max(1) as f64
                );
            }
        }
        work += frame_work;
        per_frame.push(gridlight_frames::FrameStats {
            frame,
            seconds: frame_start.elapsed().as_secs_f64(),
            samples: frame_work.samples,
            rays: frame_work.rays,
            shadow_rays: frame_work.shadow_rays,
        });
        let mean = |c: usize| -> Vec<f32> {
            sums.iter()
                .zip(&counts)
                .map(|(s, &n)| if n > 0 { s[c] / n as f32 } else { 0.0 })
                .collect()
        };
        let path = gridlight_frames::frame_path(&args.out, frame, "exr");
        gridlight_frames::write_exr(
            &path,
            (w, h),
            vec![
                ("R", mean(0)),
                ("G", mean(1)),
                ("B", mean(2)),
                ("spp", counts.iter().map(|&n| n as f32).collect()),
            ],
            gridlight_frames::Compression::Fast,
        )?;
    }
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    if work.nonfinite > 0 {
        eprintln!(
            "warning: {} non-finite samples were dropped",
            work.nonfinite
        );
    }
    if let Some(path) = &args.stats {
        gridlight_frames::RenderStats {
            seconds: secs,
            samples: work.samples,
            rays: work.rays,
            shadow_rays: work.shadow_rays,
            nonfinite: work.nonfinite,
            adapter: gpu.describe(),
            frames: per_frame,
        }
        .write(path)?;
    }
    println!(
        "rendered {} frames of {w}x{h} at {} spp to {} in {secs:.2} s: {:.3} M samples/s, {:.3} M rays/s",
        frames.len(),
        args.spp,
        args.out.display(),
        work.samples as f64 / secs / 1e6,
        (work.rays + work.shadow_rays) as f64 / secs / 1e6
    );
    Ok(())
}

/// The tape's key: the settings as the worker's flags, which the reader rebuilds from its own.
pub fn tape_key(settings: &SceneSettings) -> String {
    settings.flags().join(" ")
}

fn tape(args: TapeArgs) -> Result<()> {
    use gridlight_frames::tape::{TapeHeader, TapeSample, TapeWriter};
    if args.depth == 0 {
        bail!("--depth must be at least 1");
    }
    let settings = args.settings.resolve(&SceneSettings::default())?;
    let scene = build_scene(&settings, None)?;
    let gpu = Gpu::new()?;
    gpu.log_start("tape");
    let traversal = choose_traversal(&gpu, args.traversal)?;
    let mut renderer = renderer_for(&gpu, &scene, traversal)?;
    let (w, h) = (settings.width, settings.height);
    let header = TapeHeader {
        width: w,
        height: h,
        frames: [settings.frames.start, settings.frames.end],
        depth: args.depth,
        key: tape_key(&settings),
    };
    let total = header.samples();
    let mut out = TapeWriter::create(&args.out, header)?;
    let start = Instant::now();
    let mut last_log = Instant::now();
    let frame_px = w as u64 * h as u64;
    let pixels = frame_px * settings.frames.len() as u64;
    // One sample per entry, each pixel's samples side by side: the batch's results are the tape's
    // records in order.
    let per_batch = ((1u64 << 18) / args.depth as u64).max(1);
    let mut p = 0u64;
    while p < pixels {
        let end = (p + per_batch).min(pixels);
        let mut batch = PixelBatch {
            pixels: Vec::with_capacity(((end - p) * args.depth as u64) as usize),
            first_samples: Vec::with_capacity(((end - p) * args.depth as u64) as usize),
            first_sample: 0,
            spp: 1,
        };
        for q in p..end {
            let r = q % frame_px;
            let px = PixelRef {
                frame: settings.frames.start + (q / frame_px) as u32,
                x: (r % w as u64) as u32,
                y: (r / w as u64) as u32,
            };
            for i in 0..args.depth {
                batch.pixels.push(px);
                batch.first_samples.push(i);
            }
        }
        let r = renderer.render(&batch)?;
        for k in 0..batch.pixels.len() {
            out.push(TapeSample {
                rgb: r.sums[k],
                finite: r.counts[k] == 1,
                rays: r.rays[k],
            })?;
        }
        p = end;
        if last_log.elapsed().as_secs_f64() >= 10.0 {
            last_log = Instant::now();
            let t = start.elapsed().as_secs_f64();
            let done = out.written();
            eprintln!(
                "tape: {:.1} % of {total} samples, {t:.0} s elapsed, about {:.0} s left",
                100.0 * done as f64 / total as f64,
                t * (total - done) as f64 / done.max(1) as f64
            );
        }
    }
    let path = out.finish()?;
    let secs = start.elapsed().as_secs_f64();
    println!(
        "taped {total} samples ({} pixels × {}) to {} in {secs:.1} s: {:.3} M samples/s",
        pixels,
        args.depth,
        path.display(),
        total as f64 / secs / 1e6
    );
    Ok(())
}

fn find_sponza(explicit: Option<PathBuf>) -> Option<PathBuf> {
    explicit.or_else(|| {
        [
            PathBuf::from("../shared/scenes/sponza_dabrovic/sponza.gltf"),
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../shared/scenes/sponza_dabrovic/sponza.gltf"),
        ]
        .into_iter()
        .find(|p| p.exists())
    })
}

fn bench(args: BenchArgs) -> Result<()> {
    let gpu = Gpu::new()?;
    gpu.log_start("bench");
    let traversals: Vec<Traversal> = match args.traversal {
        Some(t) => vec![choose_traversal(&gpu, t)?],
        None if gpu.has_ray_query() => vec![Traversal::Software, Traversal::RayQuery],
        None => {
            eprintln!(
                "the adapter {} has no ray queries: the ray-query traversal is not measured",
                gpu.describe()
            );
            vec![Traversal::Software]
        }
    };
    let mut cases: Vec<(String, SceneSettings, Option<LookAt>)> = Vec::new();
    // Frames 0..48, as the main job: the coherent tile renders frame 0, the MQS-shaped job samples
    // the whole volume.
    let base = SceneSettings {
        frames: 0..MQS_FRAMES,
        width: args.width,
        height: args.height,
        max_depth: args.max_depth,
        materials: Materials::Lambert,
        ..SceneSettings::default()
    };
    if args.only.as_deref().is_none_or(|o| o == "cornell") {
        cases.push(("builtin:cornell".into(), base.clone(), None));
    }
    if args.only.as_deref().is_none_or(|o| o == "sponza") {
        match find_sponza(args.sponza.clone()) {
            Some(p) => cases.push((
                "sponza".into(),
                SceneSettings {
                    scene: p.display().to_string(),
                    env: [1.0; 3],
                    ..base.clone()
                },
                Some(LookAt {
                    eye: Vec3::new(-10.0, 2.0, 0.5),
                    target: Vec3::new(0.0, 3.0, 0.0),
                    up: Vec3::Y,
                    yfov: 60.0,
                }),
            )),
            None => eprintln!("Sponza stand-in not found (pass --sponza PATH): skipped"),
        }
    }
    for (name, settings, look_at) in cases {
        let t = Instant::now();
        let scene = build_scene(&settings, look_at)?;
        let load_s = t.elapsed().as_secs_f64();
        for &traversal in &traversals {
            bench_one(&gpu, &args, &name, &scene, load_s, traversal)?;
        }
    }
    Ok(())
}

/// One bench line: `scene` with `traversal`.
fn bench_one(
    gpu: &Gpu,
    args: &BenchArgs,
    name: &str,
    scene: &Scene,
    load_s: f64,
    traversal: Traversal,
) -> Result<()> {
    let mut options = RendererOptions::for_adapter(&gpu.info);
    options.profile = true;
    options.traversal = traversal;
    if let Some(w) = args.wave {
        options.wave_paths = w;
    }
    let t = Instant::now();
    let mut r = Renderer::with_options(&gpu.device, &gpu.queue, scene, options)?;
    let setup = t.elapsed().as_secs_f64();
    let startup = r.startup();
    let pixels: Vec<PixelRef> = (0..args.height)
        .flat_map(|y| (0..args.width).map(move |x| PixelRef { frame: 0, x, y }))
        .collect();
    let t = Instant::now();
    r.render(&PixelBatch {
        first_samples: Vec::new(),
        pixels: pixels.clone(),
        first_sample: 0,
        spp: 1,
    })?; // warm-up
    let first_dispatch_s = t.elapsed().as_secs_f64();
    r.take_profile();
    let t = Instant::now();
    let res = r.render(&PixelBatch {
        first_samples: Vec::new(),
        pixels,
        first_sample: 0,
        spp: args.spp,
    })?;
    let secs = t.elapsed().as_secs_f64();
    let profile = r.take_profile();
    let rays = res.work.rays + res.work.shadow_rays;
    let (mqs_secs, mqs_samples) = mqs_shaped(&mut r, args.width, args.height, res.work.samples)?;
    r.take_profile();
    let kernels: serde_json::Map<String, serde_json::Value> = profile
        .iter()
        .map(|(n, d)| (n.to_string(), serde_json::json!(d.as_secs_f64())))
        .collect();
    println!(
        "{}",
        serde_json::json!({
            "scene": name,
            "traversal": traversal.name(),
            "adapter": gpu.describe(),
            "driver": gpu.info.driver,
            "driver_info": gpu.info.driver_info,
            "driver_version": gpu.driver_version(),
            "width": args.width, "height": args.height, "spp": args.spp, "max_depth": args.max_depth,
            "materials": "lambert",
            "wave_paths": r.options().wave_paths,
            "setup_s": setup,
            "startup_s": {
                "scene_load": load_s,
                "arrays": startup.arrays_s,
                "acceleration_structures": startup.accel_s,
                "upload": startup.upload_s,
                "pipelines": startup.pipelines_s,
                "first_dispatch": first_dispatch_s,
            },
            "render_s": secs,
            "samples_per_s": res.work.samples as f64 / secs,
            "rays_per_s": rays as f64 / secs,
            "rays": res.work.rays, "shadow_rays": res.work.shadow_rays,
            "kernel_s": kernels,
            "mqs_samples_per_s": mqs_samples as f64 / mqs_secs,
            "mqs_over_tile": (mqs_samples as f64 / mqs_secs) / (res.work.samples as f64 / secs),
        })
    );
    Ok(())
}

/// Frames of the volume the MQS-shaped bench job is drawn from.
const MQS_FRAMES: u32 = 48;

/// Production-shaped work, as the master sends it: passes over a W×H×48 volume, each one job of every
/// pixel in a scattered order at 1 spp (sample index = pass), until `samples` samples are done.
/// Returns (seconds, samples).
fn mqs_shaped(r: &mut Renderer, w: u32, h: u32, samples: u64) -> Result<(f64, u64)> {
    let volume = w as u64 * h as u64 * MQS_FRAMES as u64;
    // A fixed scatter of the volume (Fisher–Yates on an LCG): the pixel order of a job of MQS's walk.
    let mut order: Vec<u32> = (0..volume as u32).collect();
    let mut x = 0x2545_f491u64;
    for i in (1..order.len()).rev() {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        order.swap(i, ((x >> 33) % (i as u64 + 1)) as usize);
    }
    let t = Instant::now();
    let (mut done, mut pass) = (0u64, 0u32);
    while done < samples {
        let n = (samples - done).min(volume) as usize;
        let res = r.render(&PixelBatch {
            first_samples: Vec::new(),
            pixels: order[..n]
                .iter()
                .map(|&v| connect::volume_pixel(v as u64, w, h, 0))
                .collect(),
            first_sample: pass,
            spp: 1,
        })?;
        done += res.work.samples;
        pass += 1;
    }
    Ok((t.elapsed().as_secs_f64(), done))
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("GRIDLIGHT_LOG")
                .unwrap_or_else(|_| "warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().command {
        Command::Connect(a) => connect::connect(a),
        Command::Render(a) => render(a),
        Command::Tape(a) => tape(a),
        Command::Bench(a) => bench(a),
        Command::BuildId => {
            println!("{}", gridlight_renderer::shaders::build_id());
            Ok(())
        }
        Command::Preview { input, output, ev } => {
            let img = gridlight_frames::read_exr(&input)?;
            let rgb = img
                .rgb()
                .with_context(|| format!("{} has no R, G, B channels", input.display()))?;
            // The plain sRGB curve (clamped) at an exposure, not the output frames' Reinhard tonemap:
            // the PNG shows the render's values as they are.
            gridlight_frames::write_exposed_png(&output, (img.width, img.height), &rgb, ev.exp2())?;
            Ok(())
        }
    }
}

/// The renderer for `scene` on `gpu` with the adapter's options and the chosen traversal (`render`,
/// `tape` and `connect` alike).
fn renderer_for(gpu: &Gpu, scene: &Scene, traversal: Traversal) -> Result<Renderer> {
    Ok(Renderer::with_options(
        &gpu.device,
        &gpu.queue,
        scene,
        RendererOptions {
            traversal,
            ..RendererOptions::for_adapter(&gpu.info)
        },
    )?)
}
