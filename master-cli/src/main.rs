//! `gridlight-master`: the master of a gridlight run.
//!
//! - `serve`: serves a run to remote `gridlight-worker connect` processes until its deadline.
//! - `run`: `serve` on 127.0.0.1 plus N local workers — the one-command main job.
//! - `experiment`: the paper's comparisons (`gridlight-experiment`).
//! - `check DIR`: whether a finished run's outputs hold what its summary says (one JSON line,
//!   [`check`](mod@check)).
//! - `bench store` / `bench grid`: ingestion figures (JSON lines, [`bench`](mod@bench)).
//!
//! This crate sits above the master and the experiments: the one binary needs both.

mod bench;
mod check;

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use bench::Bench;
use clap::{Args, Parser, Subcommand};
use gridlight_frames::Summary;
use gridlight_master::control::coord::Timing;
use gridlight_master::control::local::{self, LocalWorkers};
use gridlight_master::control::serve::{STORE_FILE, ServeConfig, Server, Shared, TlsFiles};
use gridlight_master::control::spec::RunArgs;
use gridlight_master::sched::JobSizing;
use gridlight_proto::auth::Token;

#[derive(Parser)]
#[command(name = "gridlight-master", version, about = "gridlight's master")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve a run to workers until its deadline, then write the frames and summary.json to --out.
    Serve(ServeArgs),
    /// Serve on 127.0.0.1 and start N local workers (gridlight-worker beside this executable).
    Run(LocalRunArgs),
    /// Reproduce the paper's comparisons: every method × fault model against a reference, with tables,
    /// charts and report.md in --out.
    Experiment(gridlight_experiment::ExperimentArgs),
    /// Check a finished run's outputs against its summary (frames, channels, spp sum = samples
    /// accepted, no pixel above the passes handed out); prints one JSON line, fails when a check does.
    Check(check::CheckArgs),
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: Bench,
    },
}

#[derive(Args)]
struct ServeArgs {
    #[command(flatten)]
    run: RunArgs,
    /// A TOML job file with the same keys as the flags (flags override it).
    #[arg(long)]
    job: Option<PathBuf>,
    /// Address to listen on, e.g. 0.0.0.0:7878.
    #[arg(long)]
    listen: String,
    /// File holding the shared token (else GRIDLIGHT_TOKEN).
    #[arg(long)]
    token_file: Option<PathBuf>,
    /// Output folder: run.store, frame_NNNN.exr/.png, summary.json.
    #[arg(long)]
    out: PathBuf,
    /// Continue the run found in --out (keys given again must match it).
    #[arg(long)]
    resume: bool,
    /// TLS certificate (PEM); needs --tls-key.
    #[arg(long, requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    #[arg(long, requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Largest job handed out, in pixels (benchmarks and memory-tight masters).
    #[arg(long, hide = true)]
    max_job_pixels: Option<usize>,
}

#[derive(Args)]
struct LocalRunArgs {
    #[command(flatten)]
    run: RunArgs,
    #[arg(long)]
    job: Option<PathBuf>,
    /// Local worker processes.
    #[arg(long, default_value_t = 2)]
    workers: u32,
    #[arg(long, default_value = "out")]
    out: PathBuf,
    #[arg(long)]
    resume: bool,
    /// Open gridlight-viewer on the live run (it shows the outputs once they are written).
    #[arg(long)]
    view: bool,
}

pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("master-rpc")
        .build()?)
}

/// The run's spec: a new one from flags over the job file, or the stored one on resume.
fn resolve(
    run: RunArgs,
    job: Option<&PathBuf>,
    out: &std::path::Path,
    resume: bool,
) -> Result<gridlight_master::control::spec::RunSpec> {
    let args = match job {
        Some(j) => run.over(RunArgs::from_job_file(j)?),
        None => run,
    };
    if resume {
        let store = gridlight_master::store::Store::open(&out.join(STORE_FILE))
            .with_context(|| format!("--resume: cannot open the run in {}", out.display()))?;
        Ok(args.resume(store.keys())?)
    } else {
        if out.join(STORE_FILE).exists() {
            bail!(
                "{} already holds a run: pass --resume to continue it, or choose another --out",
                out.display()
            );
        }
        Ok(args.resolve()?)
    }
}

fn progress_bar(deadline_s: f64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new((deadline_s * 1000.0) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {msg}").expect("valid template"),
    );
    bar
}

/// Updates the bar from the coordinator until the run is over.
/// Updates the bar from the coordinator until the run is over. Without a terminal (a service, a batch
/// system) the bar is hidden, so the same line goes to stderr every 10 s instead.
async fn follow(shared: std::sync::Arc<Shared>, bar: indicatif::ProgressBar) {
    use std::io::IsTerminal;
    let log = !std::io::stderr().is_terminal();
    let mut last_log = std::time::Instant::now();
    loop {
        let p = shared.progress();
        let mean = if p.frame_mean_spp.is_empty() {
            0.0
        } else {
            p.frame_mean_spp.iter().sum::<f64>() / p.frame_mean_spp.len() as f64
        };
        let line = format!(
            "{:.0} s left · mean {mean:.2} spp · pass {} · {} workers · samples accepted {} / rejected {} / lost {}{}",
            p.time_left_s,
            p.passes,
            p.workers.len(),
            p.samples_accepted,
            p.samples_rejected,
            p.samples_lost,
            if p.finished {
                " · writing outputs"
            } else {
                ""
            }
        );
        if log && (last_log.elapsed() >= Duration::from_secs(10) || p.finished) {
            eprintln!("{line}");
            last_log = std::time::Instant::now();
        }
        bar.set_position((p.elapsed_s * 1000.0) as u64);
        bar.set_message(line);
        if p.finished {
            break;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

fn report(s: &Summary, out: &std::path::Path) {
    println!(
        "{} frames of {}x{} in {}: mean {:.2} spp (min {}, max {}), {} passes, samples accepted {} / rejected {} / lost {}, outputs ready {:+.2} s from the deadline",
        s.frames,
        s.width,
        s.height,
        out.display(),
        s.mean_spp,
        s.min_spp,
        s.max_spp,
        s.passes,
        s.accounting.samples_accepted,
        s.accounting.samples_rejected,
        s.accounting.samples_lost,
        s.overshoot_s
    );
}

fn config(
    spec: gridlight_master::control::spec::RunSpec,
    resume: bool,
    out: &std::path::Path,
    token: Token,
    tls: Option<TlsFiles>,
    max_job_pixels: Option<usize>,
) -> ServeConfig {
    ServeConfig {
        spec,
        resume,
        out: out.to_path_buf(),
        token,
        tls,
        timing: Timing::default(),
        sizing: JobSizing {
            max_pixels: max_job_pixels.unwrap_or(gridlight_proto::MAX_JOB_PIXELS),
            ..JobSizing::default()
        },
        linger: Duration::from_secs(3),
        grid: Box::new(gridlight_master::control::transport::RealGrid),
    }
}

/// Runs the served run to its end with a progress bar, and reports.
async fn drive(server: Server, out: &std::path::Path) -> Result<Summary> {
    let shared = server.shared();
    let bar = progress_bar(shared.progress().deadline_s);
    let follower = tokio::spawn(follow(shared, bar.clone()));
    let summary = server.run().await?;
    let _ = follower.await;
    bar.finish_and_clear();
    report(&summary, out);
    Ok(summary)
}

async fn serve(a: ServeArgs) -> Result<()> {
    let spec = resolve(a.run, a.job.as_ref(), &a.out, a.resume)?;
    let token = Token::load(a.token_file.as_deref())?;
    let listener = tokio::net::TcpListener::bind(&a.listen)
        .await
        .with_context(|| format!("cannot listen on {}", a.listen))?;
    let tls = a
        .tls_cert
        .zip(a.tls_key)
        .map(|(cert, key)| TlsFiles { cert, key });
    let cfg = config(spec, a.resume, &a.out, token, tls, a.max_job_pixels);
    let server = Server::prepare(cfg, listener)?;
    eprintln!("serving on {}", server.local_addr()?);
    drive(server, &a.out).await?;
    Ok(())
}

async fn local_run(a: LocalRunArgs) -> Result<()> {
    if a.workers == 0 {
        bail!("--workers must be at least 1");
    }
    let worker_exe = local::worker_beside_master().map_err(anyhow::Error::msg)?;
    let viewer_exe = a
        .view
        .then(local::viewer_beside_master)
        .transpose()
        .map_err(anyhow::Error::msg)?;
    let spec = resolve(a.run, a.job.as_ref(), &a.out, a.resume)?;
    let token = Token::random()?;
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let cfg = config(spec, a.resume, &a.out, token.clone(), None, None);
    let server = Server::prepare(cfg, listener)?;
    let url = format!("http://{}", server.local_addr()?);
    let logs = a.out.join("logs");
    let workers = LocalWorkers::spawn(
        &worker_exe,
        &url,
        &token,
        &logs,
        a.workers as usize,
        "local",
    )?;
    eprintln!(
        "rendering with {} local workers (logs in {})",
        a.workers,
        logs.display()
    );
    if let Some(v) = &viewer_exe {
        local::open_viewer(v, &url, &token, &a.out, &logs.join("viewer.log"))
            .map_err(anyhow::Error::msg)?;
        eprintln!("viewer opened on {url}");
    }
    drive(server, &a.out).await?;
    workers.wait("the run").await;
    Ok(())
}

fn experiment(a: gridlight_experiment::ExperimentArgs) -> Result<()> {
    use gridlight_experiment as experiment;
    let worker = local::worker_beside_master().map_err(anyhow::Error::msg)?;
    // The command as given, for report.md ("regenerate with"), with the output folder as DIR: the
    // command regenerates the run wherever it is given.
    let mut after_out = false;
    let command = std::iter::once("gridlight-master".to_string())
        // --replot redraws what this same command measured: the report names the command itself.
        .chain(std::env::args().skip(1).filter(|a| a != "--replot"))
        .map(|a| {
            let was = std::mem::replace(&mut after_out, a == "--out");
            if was {
                "DIR".to_string()
            } else if a.starts_with("--out=") {
                "--out=DIR".to_string()
            } else {
                a
            }
        })
        .map(|a| {
            if a.contains([' ', ';', '"', '\'']) {
                format!("'{a}'")
            } else {
                a
            }
        })
        .collect::<Vec<_>>()
        .join(" ");
    let plan = experiment::Plan::new(a, worker, command)?;
    let rows = experiment::run(&plan)?;
    println!(
        "{}",
        std::fs::read_to_string(plan.args.out.join("table2.md")).unwrap_or_default()
    );
    eprintln!(
        "{} runs; tables, charts and report.md in {}",
        rows.len(),
        plan.args.out.display()
    );
    Ok(())
}

/// glibc gives each thread that allocates its own arena (up to 8 per core). The master's threads pass
/// job-sized buffers (0.5–0.8 MB) between them, and per-thread arenas keep the freed ones apart: resident
/// memory crept up ~1 MB/s under 256 workers with no leak behind it (`MALLOC_ARENA_MAX=1` held it flat
/// at the same ingest rate). Two arenas keep it flat; an environment setting still wins.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn bound_malloc_arenas() {
    if std::env::var_os("MALLOC_ARENA_MAX").is_none() {
        // SAFETY: mallopt only sets an allocator parameter; called before any other thread exists.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, 2);
        }
    }
    // Result bodies and their decoded vectors (up to ~1 MB each) are mapped and unmapped on their
    // own, so freeing one gives its memory back at once: with glibc's sliding threshold they come
    // from the arenas instead and the arenas only grow, which kept the master's memory creeping while
    // the admission gate (`control::gate`) already bounded what is live.
    if std::env::var_os("MALLOC_MMAP_THRESHOLD_").is_none() {
        // SAFETY: as above.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, 128 << 10);
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn bound_malloc_arenas() {}

fn main() -> Result<()> {
    bound_malloc_arenas();
    match Cli::parse().command {
        Command::Serve(a) => runtime()?.block_on(serve(a)),
        Command::Run(a) => runtime()?.block_on(local_run(a)),
        Command::Experiment(a) => experiment(a),
        Command::Check(a) => check::check(a),
        Command::Bench {
            what: Bench::Store(b),
        } => bench::bench_store(b),
        Command::Bench {
            what: Bench::Grid(b),
        } => bench::bench_grid(b),
    }
}
