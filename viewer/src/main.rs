//! `gridlight-viewer`: follow a live run (`--master URL`) or open finished outputs (`--open DIR`).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicI32, Ordering};

use anyhow::{Context, Result, bail};
use clap::Parser;
use eframe::{egui, egui_wgpu, wgpu};
use gridlight_proto::auth::Token;
use gridlight_viewer::app::{Options, Start, ViewMode, ViewerApp};
use gridlight_viewer::live::Live;
use gridlight_viewer::outputs::{Outputs, Reference};

#[derive(Parser)]
#[command(
    name = "gridlight-viewer",
    about = "Watch a gridlight animation refine: a live run through the master's monitor, or finished outputs",
    group(clap::ArgGroup::new("source").required(true).args(["master", "open"]))
)]
struct Args {
    /// The master to follow, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    master: Option<String>,
    /// The master's token (default: the GRIDLIGHT_TOKEN environment variable).
    #[arg(long, requires = "master")]
    token_file: Option<PathBuf>,
    /// With --master: the run's output folder; once the run has written it, the viewer shows it.
    #[arg(long, requires = "master")]
    outputs: Option<PathBuf>,
    /// A finished run's output folder (frame_NNNN.exr, summary.json).
    #[arg(long)]
    open: Option<PathBuf>,
    /// The frame to start on (absolute frame number).
    #[arg(long)]
    frame: Option<u32>,
    /// Save a PNG of the whole window once the frame is displayed, then exit. Also writes FILE's
    /// name with .json: the frame, view, mean spp and where the image lies in the PNG.
    #[arg(long)]
    screenshot: Option<PathBuf>,
    /// High-spp reference: a folder of frame_NNNN.exr, or one EXR for every frame.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// The view to start in: colour, spp, mask or error.
    #[arg(long, default_value = "colour")]
    view: String,
    /// Window size in logical pixels, WxH.
    #[arg(long, default_value = "1280x800")]
    size: String,
}

fn main() -> Result<()> {
    let a = Args::parse();
    let view = ViewMode::parse(&a.view)
        .with_context(|| format!("--view {}: one of colour, spp, mask, error", a.view))?;
    let size = parse_size(&a.size)?;
    let reference = a
        .reference
        .as_deref()
        .map(Reference::open)
        .transpose()
        .context("--reference")?;
    if view == ViewMode::Error && reference.is_none() {
        bail!("--view error needs --reference");
    }
    if let Some(p) = &a.screenshot
        && let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty())
        && !dir.is_dir()
    {
        bail!("--screenshot {}: no folder {}", p.display(), dir.display());
    }
    // Everything that can fail is checked before a window opens.
    let start = match (&a.master, &a.open) {
        (Some(url), None) => {
            if !(url.starts_with("http://") || url.starts_with("https://")) {
                bail!("--master {url}: expected http://HOST:PORT or https://HOST:PORT");
            }
            let token = Token::load(a.token_file.as_deref())?;
            Start::Live {
                live: Live::connect(url.clone(), token)?,
                then_open: a.outputs.clone(),
            }
        }
        (None, Some(dir)) => Start::Outputs(Outputs::open(dir)?),
        _ => unreachable!("clap requires exactly one of --master and --open"),
    };
    let exit_code = Arc::new(AtomicI32::new(0));
    let opts = Options {
        frame: a.frame,
        screenshot: a.screenshot.clone(),
        reference,
        view,
        exit_code: exit_code.clone(),
    };
    let title = match (&a.master, &a.open) {
        (Some(u), _) => format!("gridlight — {u}"),
        (_, Some(d)) => format!("gridlight — {}", d.display()),
        _ => "gridlight".into(),
    };
    let native = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title(title)
            .with_inner_size(size),
        renderer: eframe::Renderer::Wgpu,
        wgpu_options: wgpu_options(),
        ..Default::default()
    };
    eframe::run_native(
        "gridlight-viewer",
        native,
        Box::new(move |cc| Ok(Box::new(ViewerApp::new(&cc.egui_ctx, start, opts)?))),
    )
    .map_err(|e| anyhow::anyhow!("the window: {e}"))?;
    match exit_code.load(Ordering::SeqCst) {
        0 => Ok(()),
        c => std::process::exit(c),
    }
}

/// eframe's own device asks for WebGL2-level limits on GL and the defaults elsewhere, which lavapipe
/// and some GL drivers refuse or cap needlessly; ask for what the adapter has.
fn wgpu_options() -> egui_wgpu::WgpuConfiguration {
    let mut setup = egui_wgpu::WgpuSetupCreateNew::without_display_handle();
    setup.device_descriptor = Arc::new(|adapter: &wgpu::Adapter| wgpu::DeviceDescriptor {
        label: Some("gridlight-viewer"),
        required_limits: adapter.limits(),
        ..Default::default()
    });
    egui_wgpu::WgpuConfiguration {
        wgpu_setup: egui_wgpu::WgpuSetup::CreateNew(setup),
        ..Default::default()
    }
}

fn parse_size(s: &str) -> Result<[f32; 2]> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("--size {s}: expected WxH"))?;
    let p = |v: &str| -> Result<f32> {
        let n: u32 = v
            .parse()
            .with_context(|| format!("--size {s}: {v} is not a whole number"))?;
        if !(200..=8192).contains(&n) {
            bail!("--size {s}: each side from 200 to 8192");
        }
        Ok(n as f32)
    };
    Ok([p(w)?, p(h)?])
}
