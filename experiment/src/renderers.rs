//! The renderer alone: RMSE against render time for gridlight and for Mitsuba 3 on the same scene,
//! camera and settings, both measured against the shared high-spp Mitsuba reference
//! (`../shared/reference`). Gridlight renders through the worker binary (`render --stats`: time
//! without scene load and pipeline build), Mitsuba through `reference/tool/render.py` (its printed
//! render time, without scene build; it includes Dr.Jit's kernel compilation, as a user would pay).

use std::path::{Path, PathBuf};
use std::process::Command;

use plotters::style::RGBColor;
use serde::{Deserialize, Serialize};

use gridlight_proto::settings::{Materials, SceneSettings, parse_rgb};

use super::ExperimentError;
use super::metrics::rmse;
use super::plots::{Series, speed_accuracy_chart};
use super::reference::{RenderStats, read_rgb};

/// A scene with a shared reference, in the reference's exact settings.
#[derive(Clone, Debug, Serialize)]
pub struct Case {
    pub name: &'static str,
    /// Relative to the shared folder.
    pub scene: &'static str,
    pub reference: &'static str,
    pub width: u32,
    pub height: u32,
    pub lookat: &'static str,
    pub yfov: f32,
    pub env: Option<&'static str>,
    pub max_depth: u32,
}

/// The Cornell box and the Sponza stand-in, as `reference/README.md` lists them.
pub const CASES: &[Case] = &[
    Case {
        name: "cornell",
        scene: "scenes/cornell_box/CornellBox.glb",
        reference: "reference/cornell_box_128_d8_8192spp.exr",
        width: 128,
        height: 128,
        lookat: "-278,273,800,-278,273,0",
        yfov: 39.3077,
        env: None,
        max_depth: 8,
    },
    Case {
        name: "sponza",
        scene: "scenes/sponza_dabrovic/sponza.gltf",
        reference: "reference/sponza_160x120_env1_d8_4096spp.exr",
        width: 160,
        height: 120,
        lookat: "-10,2,0.5,0,3,0",
        yfov: 60.0,
        env: Some("1,1,1"),
        max_depth: 8,
    },
];

/// One render: spp, seconds, RMSE against the reference.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Point {
    pub spp: u32,
    pub seconds: f64,
    pub rmse: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Comparison {
    pub case: String,
    pub gridlight: Vec<Point>,
    pub mitsuba: Vec<Point>,
    pub gridlight_adapter: String,
}

fn gridlight_point(
    worker: &Path,
    shared: &Path,
    c: &Case,
    spp: u32,
    scratch: &Path,
    reference: &[[f32; 3]],
) -> Result<(Point, String), ExperimentError> {
    let out = scratch.join(format!("gridlight-{}-{spp}", c.name));
    // The run settings' own flags (one definition with the worker's), and the case's look-at.
    let settings = SceneSettings {
        scene: shared.join(c.scene).display().to_string(),
        frames: 0..1,
        width: c.width,
        height: c.height,
        max_depth: c.max_depth,
        materials: Materials::Lambert,
        env: match c.env {
            Some(e) => parse_rgb(e).map_err(|e| ExperimentError::Invalid(e.to_string()))?,
            None => [0.0; 3],
        },
        yfov: c.yfov,
        seed: 7,
        ..SceneSettings::default()
    };
    let mut cmd = Command::new(worker);
    cmd.arg("render")
        .args(settings.flags())
        .arg(format!("--lookat={}", c.lookat))
        .args(["--spp", &spp.to_string()])
        .arg("--out")
        .arg(&out)
        .arg("--stats")
        .arg(out.join("stats.json"));
    let o = cmd
        .output()
        .map_err(|e| ExperimentError::Worker(format!("{}: {e}", worker.display())))?;
    if !o.status.success() {
        return Err(ExperimentError::Worker(format!(
            "gridlight render of {} failed: {}",
            c.name,
            String::from_utf8_lossy(&o.stderr)
        )));
    }
    let stats_path = out.join("stats.json");
    let stats =
        RenderStats::read(&stats_path).map_err(|e| ExperimentError::Invalid(e.to_string()))?;
    let img = read_rgb(&out.join("frame_0000.exr"))?;
    Ok((
        Point {
            spp,
            seconds: stats.seconds,
            rmse: rmse(&img.2, reference),
        },
        stats.adapter,
    ))
}

fn mitsuba_point(
    python: &Path,
    shared: &Path,
    c: &Case,
    spp: u32,
    scratch: &Path,
    reference: &[[f32; 3]],
) -> Result<Point, ExperimentError> {
    let out = scratch.join(format!("mitsuba-{}-{spp}.exr", c.name));
    let mut cmd = Command::new(python);
    cmd.arg(shared.join("reference/tool/render.py"))
        .arg(shared.join(c.scene))
        .arg("--out")
        .arg(&out)
        .args([
            "--width",
            &c.width.to_string(),
            "--height",
            &c.height.to_string(),
        ])
        .args(["--spp", &spp.to_string(), "--seed", "7"])
        .args(["--max-depth", &c.max_depth.to_string()])
        .arg(format!("--lookat={}", c.lookat))
        .args(["--yfov", &c.yfov.to_string()]);
    if let Some(e) = c.env {
        cmd.args(["--env", e]);
    }
    let o = cmd
        .output()
        .map_err(|e| ExperimentError::Worker(format!("{}: {e}", python.display())))?;
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    if !o.status.success() {
        return Err(ExperimentError::Worker(format!(
            "Mitsuba render of {} failed: {text}{}",
            c.name,
            String::from_utf8_lossy(&o.stderr)
        )));
    }
    // "[ref] mitsuba … build 0.12s, render 3.45s"
    let seconds = text
        .split("render ")
        .nth(1)
        .and_then(|t| t.split('s').next())
        .and_then(|t| t.trim().parse::<f64>().ok())
        .ok_or_else(|| {
            ExperimentError::Invalid(format!("no render time in Mitsuba's output: {text}"))
        })?;
    let img = read_rgb(&out)?;
    Ok(Point {
        spp,
        seconds,
        rmse: rmse(&img.2, reference),
    })
}

/// Renders every case at `ladder` spp with both renderers and draws
/// `renderer_speed_accuracy_<case>.svg/.png` into `dir`.
pub fn compare(
    worker: &Path,
    python: &Path,
    shared: &Path,
    ladder: &[u32],
    dir: &Path,
) -> Result<Vec<Comparison>, ExperimentError> {
    let scratch: PathBuf = dir.join("renderers");
    std::fs::create_dir_all(&scratch).map_err(|e| ExperimentError::io(&scratch, e))?;
    let mut all = Vec::new();
    for c in CASES {
        let (w, h, reference) = read_rgb(&shared.join(c.reference))?;
        if (w, h) != (c.width, c.height) {
            return Err(ExperimentError::Invalid(format!(
                "{}: {w}x{h}, expected {}x{}",
                c.reference, c.width, c.height
            )));
        }
        let mut cmp = Comparison {
            case: c.name.into(),
            gridlight: Vec::new(),
            mitsuba: Vec::new(),
            gridlight_adapter: String::new(),
        };
        for &spp in ladder {
            let (p, adapter) = gridlight_point(worker, shared, c, spp, &scratch, &reference)?;
            cmp.gridlight_adapter = adapter;
            let m = mitsuba_point(python, shared, c, spp, &scratch, &reference)?;
            eprintln!(
                "{:>8} {spp:>5} spp: gridlight {:.2} s RMSE {:.4} · Mitsuba {:.2} s RMSE {:.4}",
                c.name, p.seconds, p.rmse, m.seconds, m.rmse
            );
            cmp.gridlight.push(p);
            cmp.mitsuba.push(m);
        }
        let series = [
            Series {
                label: "gridlight (wgpu wavefront)".into(),
                colour: RGBColor(31, 119, 180),
                points: cmp.gridlight.iter().map(|p| (p.seconds, p.rmse)).collect(),
            },
            Series {
                label: "Mitsuba 3 (path, NEE + MIS)".into(),
                colour: RGBColor(214, 39, 40),
                points: cmp.mitsuba.iter().map(|p| (p.seconds, p.rmse)).collect(),
            },
        ];
        speed_accuracy_chart(
            dir,
            &format!("renderer_speed_accuracy_{}", c.name),
            &series,
            &format!(
                "{}: {}×{}, depth {}, RMSE against Mitsuba at {}",
                c.name,
                c.width,
                c.height,
                c.max_depth,
                c.reference
                    .rsplit('_')
                    .next()
                    .unwrap_or("")
                    .trim_end_matches(".exr")
            ),
            "render seconds (this machine)",
        )?;
        all.push(cmp);
    }
    let p = dir.join("renderers.json");
    std::fs::write(
        &p,
        serde_json::to_string_pretty(&all).expect("serialises") + "\n",
    )
    .map_err(|e| ExperimentError::io(&p, e))?;
    Ok(all)
}
