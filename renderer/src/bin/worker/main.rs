//! `gridlight-worker`: renders pixels of an animation on this machine's GPU (or lavapipe).
//!
//! - `render`: whole frames to `DIR/frame_NNNN.exr` (channels R, G, B = mean radiance, spp).
//! - `bench`: samples/s and rays/s on `builtin:cornell` and the Sponza stand-in, as JSON lines.
//! - `connect`: work for a `gridlight-master` until its run is over.

mod connect;

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use glam::Vec3;
use gridlight_renderer::scene::camera::{DEFAULT_YFOV_DEG, parse_floats};
use gridlight_renderer::{
    CameraOverride, Gpu, LookAt, MaterialMode, PixelBatch, PixelRef, RenderSettings, Renderer,
    RendererOptions, SamplerKind, Scene, SceneSource, SceneSpec,
};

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

/// Scene and camera options shared by the commands.
#[derive(Args, Clone)]
struct SceneArgs {
    /// A .gltf/.glb file or builtin:cornell.
    #[arg(long, default_value = "builtin:cornell")]
    scene: String,
    #[arg(long, default_value_t = 24.0)]
    fps: f32,
    /// Maximum path segments (1 = emitters only, 2 = direct light).
    #[arg(long, default_value_t = 8)]
    max_depth: u32,
    #[arg(long, value_enum, default_value_t = MaterialMode::Pbr)]
    materials: MaterialMode,
    /// Uniform environment radiance R,G,B.
    #[arg(long, value_parser = parse_rgb)]
    env: Option<[f32; 3]>,
    /// Camera eye and target: ox,oy,oz,tx,ty,tz (write --lookat=-1,… for a negative first value).
    #[arg(long, allow_hyphen_values = true)]
    lookat: Option<String>,
    /// Up vector for --lookat / --camera-path.
    #[arg(long, allow_hyphen_values = true, default_value = "0,1,0")]
    up: String,
    /// Vertical field of view in degrees for --lookat / --camera-path.
    #[arg(long, default_value_t = DEFAULT_YFOV_DEG)]
    yfov: f32,
    /// Camera path "ox,oy,oz,tx,ty,tz;ox,…" interpolated over the frames.
    #[arg(long, allow_hyphen_values = true)]
    camera_path: Option<String>,
    #[arg(long, default_value_t = 0)]
    seed: u32,
    /// owen-sobol (low discrepancy) or independent (the paper's independent samples).
    #[arg(long, value_enum, default_value_t = SamplerKind::OwenSobol)]
    sampler: SamplerKind,
}

#[derive(Args)]
struct RenderArgs {
    #[command(flatten)]
    scene: SceneArgs,
    /// N (frames 0..N) or A..B (half-open).
    #[arg(long, value_parser = parse_frames)]
    frames: std::ops::Range<u32>,
    #[arg(long)]
    width: u32,
    #[arg(long)]
    height: u32,
    #[arg(long)]
    spp: u32,
    #[arg(long)]
    out: PathBuf,
    /// Also write the work done (seconds, samples, rays; in total and per frame) as JSON to this file.
    #[arg(long)]
    stats: Option<PathBuf>,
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
}

fn parse_rgb(s: &str) -> Result<[f32; 3], String> {
    let v = parse_floats::<3>(s)?;
    if v.iter().any(|c| *c < 0.0) {
        return Err(format!("'{s}': radiance must be non-negative"));
    }
    Ok(v)
}

fn parse_frames(s: &str) -> Result<std::ops::Range<u32>, String> {
    let bad = || format!("'{s}' is not N or A..B");
    let r = match s.split_once("..") {
        Some((a, b)) => {
            a.trim().parse().map_err(|_| bad())?..b.trim().parse().map_err(|_| bad())?
        }
        None => 0..s.trim().parse().map_err(|_| bad())?,
    };
    if r.is_empty() {
        return Err(format!("frame range '{s}' is empty"));
    }
    Ok(r)
}

fn camera_override(a: &SceneArgs) -> Result<CameraOverride> {
    let up = Vec3::from(parse_floats::<3>(&a.up).map_err(anyhow::Error::msg)?);
    match (&a.lookat, &a.camera_path) {
        (Some(_), Some(_)) => bail!("give --lookat or --camera-path, not both"),
        (Some(l), None) => {
            let v = parse_floats::<6>(l)
                .map_err(anyhow::Error::msg)
                .context("--lookat")?;
            Ok(CameraOverride::LookAt(LookAt {
                eye: Vec3::new(v[0], v[1], v[2]),
                target: Vec3::new(v[3], v[4], v[5]),
                up,
                yfov: a.yfov,
            }))
        }
        (None, Some(p)) => CameraOverride::parse_path(p, up, a.yfov)
            .map_err(anyhow::Error::msg)
            .context("--camera-path"),
        (None, None) => Ok(CameraOverride::None),
    }
}

fn build_scene(
    a: &SceneArgs,
    frames: std::ops::Range<u32>,
    width: u32,
    height: u32,
) -> Result<Scene> {
    let spec = SceneSpec {
        source: SceneSource::parse(&a.scene)?,
        frames,
        fps: a.fps,
        camera: camera_override(a)?,
        env: a.env.unwrap_or([0.0; 3]),
        settings: RenderSettings {
            width,
            height,
            max_depth: a.max_depth,
            materials: a.materials,
            seed: a.seed,
            sampler: a.sampler,
        },
    };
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
    let scene = build_scene(&args.scene, args.frames.clone(), args.width, args.height)?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let gpu = Gpu::new()?;
    eprintln!("adapter: {}", gpu.describe());
    let t_build = Instant::now();
    let mut renderer = Renderer::with_options(
        &gpu.device,
        &gpu.queue,
        &scene,
        RendererOptions::for_adapter(&gpu.info),
    )?;
    tracing::info!(seconds = t_build.elapsed().as_secs_f64(), "renderer ready");
    let (w, h) = (args.width, args.height);
    let frames: Vec<u32> = args.frames.clone().collect();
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
                for c in 0..3 {
                    sums[i][c] += r.sums[i][c];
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
        gridlight_renderer::exr_out::write_exr(
            &path,
            w,
            h,
            vec![
                ("R", mean(0)),
                ("G", mean(1)),
                ("B", mean(2)),
                ("spp", counts.iter().map(|&n| n as f32).collect()),
            ],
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
    let mut cases: Vec<(String, SceneArgs)> = Vec::new();
    let base = SceneArgs {
        scene: "builtin:cornell".into(),
        fps: 24.0,
        max_depth: args.max_depth,
        materials: MaterialMode::Lambert,
        env: None,
        lookat: None,
        up: "0,1,0".into(),
        yfov: DEFAULT_YFOV_DEG,
        camera_path: None,
        seed: 0,
        sampler: SamplerKind::OwenSobol,
    };
    if args.only.as_deref().is_none_or(|o| o == "cornell") {
        cases.push(("builtin:cornell".into(), base.clone()));
    }
    if args.only.as_deref().is_none_or(|o| o == "sponza") {
        match find_sponza(args.sponza.clone()) {
            Some(p) => cases.push((
                "sponza".into(),
                SceneArgs {
                    scene: p.display().to_string(),
                    env: Some([1.0; 3]),
                    lookat: Some("-10,2,0.5,0,3,0".into()),
                    yfov: 60.0,
                    ..base.clone()
                },
            )),
            None => eprintln!("Sponza stand-in not found (pass --sponza PATH): skipped"),
        }
    }
    for (name, sa) in cases {
        // Frames 0..48, as the main job: the coherent tile renders frame 0, the MQS-shaped job samples
        // the whole volume.
        let scene = build_scene(&sa, 0..MQS_FRAMES, args.width, args.height)?;
        let mut options = RendererOptions::for_adapter(&gpu.info);
        options.profile = true;
        if let Some(w) = args.wave {
            options.wave_paths = w;
        }
        let t = Instant::now();
        let mut r = Renderer::with_options(&gpu.device, &gpu.queue, &scene, options)?;
        let setup = t.elapsed().as_secs_f64();
        let pixels: Vec<PixelRef> = (0..args.height)
            .flat_map(|y| (0..args.width).map(move |x| PixelRef { frame: 0, x, y }))
            .collect();
        r.render(&PixelBatch {
            pixels: pixels.clone(),
            first_sample: 0,
            spp: 1,
        })?; // warm-up
        r.take_profile();
        let t = Instant::now();
        let res = r.render(&PixelBatch {
            pixels,
            first_sample: 0,
            spp: args.spp,
        })?;
        let secs = t.elapsed().as_secs_f64();
        let profile = r.take_profile();
        let rays = res.work.rays + res.work.shadow_rays;
        let (mqs_secs, mqs_samples) =
            mqs_shaped(&mut r, args.width, args.height, res.work.samples)?;
        r.take_profile();
        let kernels: serde_json::Map<String, serde_json::Value> = profile
            .iter()
            .map(|(n, d)| (n.to_string(), serde_json::json!(d.as_secs_f64())))
            .collect();
        println!(
            "{}",
            serde_json::json!({
                "scene": name,
                "adapter": gpu.describe(),
                "width": args.width, "height": args.height, "spp": args.spp, "max_depth": args.max_depth,
                "materials": "lambert",
                "wave_paths": r.options().wave_paths,
                "setup_s": setup,
                "render_s": secs,
                "samples_per_s": res.work.samples as f64 / secs,
                "rays_per_s": rays as f64 / secs,
                "rays": res.work.rays, "shadow_rays": res.work.shadow_rays,
                "kernel_s": kernels,
                "mqs_samples_per_s": mqs_samples as f64 / mqs_secs,
                "mqs_over_tile": (mqs_samples as f64 / mqs_secs) / (res.work.samples as f64 / secs),
            })
        );
    }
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
        Command::Bench(a) => bench(a),
        Command::BuildId => {
            println!("{}", gridlight_renderer::shaders::build_id());
            Ok(())
        }
        Command::Preview { input, output, ev } => {
            let img = gridlight_renderer::exr_out::read_exr(&input)?;
            let rgb = img
                .rgb()
                .with_context(|| format!("{} has no R, G, B channels", input.display()))?;
            gridlight_renderer::exr_out::write_png(
                &output,
                img.width,
                img.height,
                &rgb,
                ev.exp2(),
            )?;
            Ok(())
        }
    }
}
