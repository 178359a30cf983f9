//! `gridlight-master`: the master of a gridlight run. Today: `bench store`, which measures how fast pixel
//! results are applied to a memory-mapped store through the real ingestion path.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use gridlight_master::fault::FaultModel;
use gridlight_master::sched::{Method, SchedulerState};
use gridlight_master::store::{Ingestor, ResultBatch, RunKeys, RunState, Store};
use gridlight_master::volume::Volume;

#[derive(Parser)]
#[command(name = "gridlight-master", version, about = "gridlight's master")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

#[derive(Subcommand)]
enum Bench {
    /// Pixel results applied per second to a store, Sobol-scattered over the whole volume (JSON line).
    Store {
        #[arg(long, default_value_t = 1024)]
        width: u32,
        #[arg(long, default_value_t = 768)]
        height: u32,
        #[arg(long, default_value_t = 720)]
        frames: u32,
        /// How long to feed results.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Pixels per result batch (one job's result).
        #[arg(long, default_value_t = 16384)]
        job_pixels: usize,
        /// Folder for the (sparse) store file; default: the system temp folder.
        #[arg(long)]
        dir: Option<PathBuf>,
    },
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .map(|l| l.to_owned())
        })
        .and_then(|l| {
            l.split_whitespace()
                .nth(1)
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn bench_store(
    width: u32,
    height: u32,
    frames: u32,
    seconds: f64,
    job_pixels: usize,
    dir: Option<PathBuf>,
) -> Result<()> {
    let volume = Volume::new(width, height, frames)?;
    let dir = dir.unwrap_or_else(std::env::temp_dir);
    let path = dir.join(format!("gridlight-bench-{}.store", std::process::id()));
    let keys = RunKeys {
        width,
        height,
        frames,
        first_frame: 0,
        layout: "frame-major".into(),
        scene_hash: 0,
        method: Method::Mqs,
        faults: FaultModel::None,
        seed: 0,
        spp_per_pass: 1,
    };
    let store = Store::create(
        &path,
        keys,
        RunState {
            scheduler: SchedulerState::default(),
            ..RunState::default()
        },
    )
    .with_context(|| format!("creating {}", path.display()))?;
    let ingest = Ingestor::start(store, 16, Duration::from_secs(5));
    let start = Instant::now();
    let mut walker = volume.walker(0);
    let mut pass = 0;
    let mut applied = 0u64;
    while start.elapsed().as_secs_f64() < seconds {
        let mut b = ResultBatch {
            pixels: Vec::with_capacity(job_pixels),
            sums: vec![[0.25, 0.5, 0.75]; job_pixels],
            counts: vec![1; job_pixels],
        };
        while b.pixels.len() < job_pixels {
            match walker.next(&volume) {
                Some(v) => b.pixels.push(volume.index(v)),
                None => {
                    pass += 1;
                    walker = volume.walker(pass);
                }
            }
        }
        applied += b.pixels.len() as u64;
        ingest.submit(b)?;
    }
    let store = ingest.finish()?;
    let secs = start.elapsed().as_secs_f64();
    assert_eq!(store.state().samples_accepted, applied);
    drop(store);
    std::fs::remove_file(&path).ok();
    println!(
        "{}",
        serde_json::json!({
            "bench": "store", "width": width, "height": height, "frames": frames,
            "store_bytes": gridlight_master::store::DATA_OFFSET + volume.len() * gridlight_master::store::RECORD_SIZE,
            "job_pixels": job_pixels, "pixel_results": applied, "seconds": secs,
            "px_per_s": applied as f64 / secs, "rss_mb": peak_rss_mb(),
        })
    );
    Ok(())
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Bench {
            what:
                Bench::Store {
                    width,
                    height,
                    frames,
                    seconds,
                    job_pixels,
                    dir,
                },
        } => bench_store(width, height, frames, seconds, job_pixels, dir),
    }
}
