//! One configuration's run ([`run_one`]): the master's server over a simulated or a real local grid
//! with its workers, store snapshots against the reference while it runs, a progress line, and what
//! the finished outputs measure, once per `--reconstruction`.

use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gridlight_frames::Summary;
use gridlight_frames::tape::Tape;
use gridlight_master::control::coord::Timing;
use gridlight_master::control::local::LocalWorkers;
use gridlight_master::control::serve::{ServeConfig, Server, Shared};
use gridlight_master::control::spec::RunSpec;
use gridlight_master::control::transport::{Grid, RealGrid};
use gridlight_master::control::virtual_grid::{
    Probe, ReplayTally, SimulatedGrid, VirtualGridConfig,
};
use gridlight_master::fault::FaultModel;
use gridlight_master::keys::{LostWork, Method, Reconstruction};
use gridlight_master::sched::JobSizing;
use gridlight_master::store::IngestHandle;
use gridlight_proto::auth::Token;
use gridlight_proto::settings::{Sampler, SceneSettings};

use super::label;
use super::metrics::{self, OutputFrames};
use super::reference::Reference;
use super::{ClockKind, ExperimentError, Plan, RunResult, Scenario, TABLE2};

/// What one run of the experiment is, beside its scenario.
#[derive(Clone, Debug)]
pub struct RunKind {
    pub method: Method,
    pub faults: FaultModel,
    pub sampler: Sampler,
    pub seed: u32,
    pub lost_work: LostWork,
    /// The samples of this seed and sampler, where the run replays them.
    pub tape: Option<Arc<Tape>>,
}

/// Runs one configuration and measures it once per reconstruction of `--reconstruction` (the first
/// is the outputs' own; the others reconstruct the same samples). `progress`: this run's number and
/// the experiment's count of runs.
pub async fn run_one(
    plan: &Plan,
    reference: &Reference,
    run: &RunKind,
    sc: &Scenario,
    root: &Path,
    progress: (usize, usize),
) -> Result<Vec<RunResult>, ExperimentError> {
    let wall = Instant::now();
    let label = run_label(plan, run, sc);
    let dir = fresh_dir(&root.join(&label))?;
    let deadline = run_deadline(plan, reference, sc);
    let virt = plan.args.clock == ClockKind::Virtual;
    let snapshots = Snapshots::new(plan.reconstructions.len());
    let probe = snapshots.probe(reference, &plan.reconstructions);
    let probe_at = probe_times(deadline, plan.args.snapshots);
    let tally = Arc::new(ReplayTally::default());
    let token = Token::random().map_err(|e| ExperimentError::Invalid(e.to_string()))?;
    let cfg = ServeConfig {
        spec: run_spec(plan, run, deadline),
        resume: false,
        out: dir.clone(),
        token: token.clone(),
        tls: None,
        timing: control_timing(virt, deadline),
        sizing: job_sizing(plan, reference, deadline, virt),
        linger: Duration::from_millis(if virt { 200 } else { 1500 }),
        grid: if virt {
            simulated_grid(
                plan,
                reference,
                run,
                sc,
                deadline,
                (&probe_at, &probe),
                &tally,
            )
        } else {
            Box::new(RealGrid)
        },
    };
    let (server, url) = serve_locally(cfg).await?;
    let shared = server.shared();
    let mut workers = start_workers(plan, &url, &token, &dir, virt)?;
    let wall_probe = (!virt).then(|| probe_on_the_wall_clock(shared.ingest(), probe, &probe_at));
    let bar = progress_bar(&label, deadline);
    let follow = tokio::spawn(follow_progress(
        shared,
        bar.clone(),
        label.clone(),
        progress,
        virt,
        wall,
    ));
    let summary = match run_to_the_deadline(server, &mut workers, &label, virt).await {
        Ok(s) => s,
        Err(e) => {
            bar.finish_and_clear();
            return Err(e);
        }
    };
    let _ = follow.await;
    bar.finish_and_clear();
    if let Some(h) = wall_probe {
        let _ = h.join();
    }
    workers.wait(&label).await;
    let results = measure(
        plan,
        reference,
        run,
        sc,
        Finished {
            dir,
            deadline,
            summary,
            snapshots: snapshots.sorted(),
            tally,
            wall,
        },
    )?;
    print_outcome(&label, &results[0]);
    Ok(results)
}

/// One line per run on stderr: its error, spread and lost samples.
fn print_outcome(label: &str, r: &RunResult) {
    eprintln!(
        "{label:>20}: avg RMSE {:.5}, spp min {} / mean {:.1} / max {}, rejected {} / lost {} samples ({:.0} s)",
        r.avg_rmse,
        r.min_spp,
        r.mean_spp,
        r.max_spp,
        r.summary.accounting.samples_rejected,
        r.summary.accounting.samples_lost,
        r.wall_seconds
    );
}

/// The run's folder name: its method and fault model (or scenario and method), and each key that
/// varies between the experiment's runs.
fn run_label(plan: &Plan, run: &RunKind, sc: &Scenario) -> String {
    let mut label = if sc.name == TABLE2 {
        format!("{}-{}", run.method.label(), run.faults.label())
    } else {
        format!("{}-{}", sc.name, run.method.label())
    };
    if plan.samplers.len() > 1 {
        label = format!("{label}-{}", run.sampler.label());
    }
    if plan.lost_works.len() > 1 {
        label = format!("{label}-{}", run.lost_work.label());
    }
    if plan.seeds.len() > 1 {
        label = format!("{label}-s{}", run.seed);
    }
    label
}

/// `dir`, emptied of an earlier run's files.
fn fresh_dir(dir: &Path) -> Result<PathBuf, ExperimentError> {
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).map_err(|e| ExperimentError::io(dir, e))?;
    Ok(dir.to_path_buf())
}

/// The plan's deadline, or for the half-pass scenario half of one pass of the whole grid: W·H·F
/// samples at the grid's total rate.
fn run_deadline(plan: &Plan, reference: &Reference, sc: &Scenario) -> f64 {
    if !sc.half_pass {
        return plan.deadline_s(reference);
    }
    let rate = reference.stats.samples_per_second() * plan.speeds.iter().sum::<f64>();
    0.5 * pass_samples(&plan.base.settings) / rate
}

/// Samples in one pass: one per pixel of every frame.
fn pass_samples(s: &SceneSettings) -> f64 {
    s.width as f64 * s.height as f64 * s.frames.len() as f64
}

/// The run as the master is given it: the plan's base with this run's keys.
fn run_spec(plan: &Plan, run: &RunKind, deadline: f64) -> RunSpec {
    RunSpec {
        method: run.method,
        faults: run.faults,
        deadline,
        lost_work: run.lost_work,
        settings: SceneSettings {
            sampler: run.sampler,
            seed: run.seed,
            ..plan.base.settings.clone()
        },
        ..plan.base.clone()
    }
}

/// The store against the reference at one moment: (t, RMSE, mean spp the store held then).
type Snapshot = (f64, f64, f64);

/// Store snapshots during a run, per reconstruction. Taken by the simulated grid in virtual time, or
/// by a thread on the wall clock.
#[derive(Clone)]
struct Snapshots(Arc<Mutex<Vec<Vec<Snapshot>>>>);

impl Snapshots {
    fn new(reconstructions: usize) -> Snapshots {
        Snapshots(Arc::new(Mutex::new(vec![Vec::new(); reconstructions])))
    }

    /// Takes a snapshot of the store for each reconstruction.
    fn probe(&self, reference: &Reference, hows: &[Reconstruction]) -> Probe {
        let snapshots = self.0.clone();
        let frames = Arc::new(reference.frames.clone());
        let hows = hows.to_vec();
        Arc::new(move |t, ingest| {
            for (i, &how) in hows.iter().enumerate() {
                if let Some((e, spp)) = metrics::store_rmse(ingest, &frames, how) {
                    snapshots.lock().unwrap()[i].push((t, e, spp));
                }
            }
        })
    }

    /// Each reconstruction's snapshots in time order.
    fn sorted(&self) -> Vec<Vec<Snapshot>> {
        let mut all = self.0.lock().unwrap().clone();
        for s in &mut all {
            s.sort_by(|a, b| a.0.total_cmp(&b.0));
        }
        all
    }
}

/// Probe times: geometric from 1/64 of the deadline to the deadline.
fn probe_times(deadline: f64, n: usize) -> Vec<f64> {
    let lo = deadline / 64.0;
    (0..n)
        .map(|i| {
            if i + 1 == n {
                deadline // exactly: the last snapshot is the run's final state
            } else {
                lo * (deadline / lo).powf(i as f64 / (n - 1) as f64)
            }
        })
        .collect()
}

/// The simulated grid of a virtual-clock run: the plan's worker speeds and the reference's measured
/// costs, with what the scenario changes, snapshots at `probe_at`, and the tape the run replays.
fn simulated_grid(
    plan: &Plan,
    reference: &Reference,
    run: &RunKind,
    sc: &Scenario,
    deadline: f64,
    (probe_at, probe): (&[f64], &Probe),
    tally: &Arc<ReplayTally>,
) -> Box<dyn Grid> {
    let mut speeds = plan.speeds.clone();
    if let Some(s) = sc.slow_last {
        *speeds.last_mut().expect("at least one worker") *= s;
    }
    let mut frame_cost = Vec::new();
    if let Some((f, c)) = sc.costly_frame {
        frame_cost = vec![1.0; plan.base.settings.frames.len()];
        frame_cost[f] = c;
    }
    Box::new(SimulatedGrid::new(VirtualGridConfig {
        speeds,
        rays_per_second: reference.stats.rays_per_second(),
        frame_cost,
        depart_at: sc.depart_at.map(|f| f * deadline),
        probe_at: probe_at.to_vec(),
        probe: Some(probe.clone()),
        tape: run.tape.clone().map(|t| (t, tally.clone())),
    }))
}

/// Jobs small against the deadline (the paper's many small jobs). Many jobs per pass, as on the
/// paper's large volumes: a fault then hits a small part of the animation, not a whole pass of every
/// pixel. ETPF also needs jobs well inside a frame's slice, or a slice ends with workers idle or over
/// it.
///
/// On a virtual grid every term is in proportion to the deadline or to a pass's time, both of which
/// scale with the reference's measured speed, so a faster or slower machine (or a busy one) gives
/// the same jobs and the same tables. The real master's capacities (its 2 s job target, ingestion
/// and wire rates in results per wall second) do not apply to a simulated grid and would make its
/// tables depend on the machine: they are lifted there, kept on the wall clock.
fn job_sizing(plan: &Plan, reference: &Reference, deadline: f64, virt: bool) -> JobSizing {
    let frames = plan.base.settings.frames.len() as f64;
    let workers = plan.speeds.len() as f64;
    let pass_seconds = pass_samples(&plan.base.settings) / reference.stats.samples_per_second();
    // A fault model's rate is per result: at least ~240 results (where the volume allows) keep the
    // realised fraction near its nominal one.
    let min_jobs = 240.0;
    let target = (deadline / 40.0)
        .min(deadline / frames / 4.0)
        .min(pass_seconds / 16.0)
        .min(deadline * workers / min_jobs);
    let default = JobSizing::default();
    if virt {
        return JobSizing {
            target_seconds: target,
            initial_rate: reference.stats.samples_per_second(),
            min_pixels: 16,
            max_results_per_second: f64::MAX,
            max_worker_results_per_second: f64::MAX,
            max_pixel_results_per_second: f64::MAX,
            ..default
        };
    }
    // The ingestion balance (results/s the master absorbs) would cap a short deadline at a few
    // dozen jobs: it is raised so that it allows them.
    JobSizing {
        target_seconds: target.min(default.target_seconds),
        initial_rate: reference.stats.samples_per_second(),
        min_pixels: 16,
        max_results_per_second: default
            .max_results_per_second
            .max(2.0 * min_jobs / deadline.max(1e-9)),
        ..default
    }
}

/// The control plane's timeouts: in proportion to the deadline on a virtual grid, whose deadlines can
/// be fractions of a second; a real one's defaults otherwise.
fn control_timing(virt: bool, deadline: f64) -> Timing {
    if !virt {
        return Timing::default();
    }
    Timing {
        heartbeat_interval: 1.0,
        heartbeat_timeout: (deadline / 10.0).max(0.01),
        lease_factor: 4.0,
        lease_min: deadline / 4.0,
        // A waiting worker asks again the moment the scheduler has work (ETPF's next slice).
        retry_min: 0.0,
        // In virtual seconds like the rest: a fixed second would be a different share of the run on
        // a faster or slower machine.
        retry_max: deadline / 64.0,
    }
}

/// The server, listening on a free port of 127.0.0.1, and its URL for the workers.
async fn serve_locally(cfg: ServeConfig) -> Result<(Server, String), ExperimentError> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
        .await
        .map_err(|e| ExperimentError::Invalid(format!("cannot listen on 127.0.0.1: {e}")))?;
    let server = Server::prepare(cfg, listener)?;
    let url = format!(
        "http://{}",
        server
            .local_addr()
            .map_err(|e| ExperimentError::Invalid(e.to_string()))?
    );
    Ok((server, url))
}

/// The worker processes: one renders a simulated grid's samples, a real grid has one per worker.
fn start_workers(
    plan: &Plan,
    url: &str,
    token: &Token,
    dir: &Path,
    virt: bool,
) -> Result<LocalWorkers, ExperimentError> {
    let n = if virt { 1 } else { plan.speeds.len() };
    LocalWorkers::spawn(&plan.worker_exe, url, token, &dir.join("logs"), n, "exp")
        .map_err(|e| ExperimentError::Worker(e.to_string()))
}

/// Wall clock: the store's snapshots at the same fractions of the deadline as a virtual run's (a
/// little early, so that the last precedes the outputs), from a blocking thread.
fn probe_on_the_wall_clock(
    ingest: IngestHandle,
    probe: Probe,
    probe_at: &[f64],
) -> std::thread::JoinHandle<()> {
    let start = Instant::now();
    let times: Vec<f64> = probe_at.iter().map(|t| t * 0.97).collect();
    std::thread::Builder::new()
        .name("experiment-probe".into())
        .spawn(move || {
            for t in times {
                let wait = t - start.elapsed().as_secs_f64();
                if wait > 0.0 {
                    std::thread::sleep(Duration::from_secs_f64(wait));
                }
                probe(start.elapsed().as_secs_f64(), &ingest);
            }
        })
        .expect("spawn a thread")
}

fn progress_bar(label: &str, deadline: f64) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new((deadline * 1000.0) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix:>20} {bar:30} {msg}")
            .expect("valid template"),
    );
    bar.set_prefix(label.to_owned());
    bar
}

/// Updates the bar from the coordinator until the run is over. Without a terminal the bar is
/// hidden: the same line goes to stderr every 10 s.
async fn follow_progress(
    shared: Arc<Shared>,
    bar: indicatif::ProgressBar,
    label: String,
    (k, n): (usize, usize),
    virt: bool,
    wall: Instant,
) {
    use std::io::IsTerminal;
    let log = !std::io::stderr().is_terminal();
    let mut last_log = Instant::now();
    loop {
        let p = shared.progress();
        let mean = p.frame_mean_spp.iter().sum::<f64>() / p.frame_mean_spp.len().max(1) as f64;
        // Wall seconds left for this run, from its pace so far (virtual seconds need not pass at
        // wall speed).
        let w = wall.elapsed().as_secs_f64();
        let eta = if p.elapsed_s > 0.0 {
            format!(
                " · about {:.0} s left",
                w * (p.deadline_s - p.elapsed_s).max(0.0) / p.elapsed_s
            )
        } else {
            String::new()
        };
        let line = format!(
            "run {k} of {n} · {:.2}/{:.2} s{} · mean {mean:.1} spp · rejected {} · lost {}{eta}",
            p.elapsed_s,
            p.deadline_s,
            if virt { " virtual" } else { "" },
            p.samples_rejected,
            p.samples_lost
        );
        if log && (last_log.elapsed().as_secs_f64() >= 10.0 || p.finished) {
            last_log = Instant::now();
            eprintln!("{label}: {line}");
        }
        bar.set_position((p.elapsed_s * 1000.0) as u64);
        bar.set_message(line);
        if p.finished {
            break;
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// Serves the run until its outputs are written. The simulation moves only when the real worker
/// asks for work: if it dies first, that is the error rather than a wait forever.
async fn run_to_the_deadline(
    server: Server,
    workers: &mut LocalWorkers,
    label: &str,
    virt: bool,
) -> Result<Summary, ExperimentError> {
    let run = server.run();
    tokio::pin!(run);
    if !virt {
        return Ok(run.await?);
    }
    tokio::select! {
        s = &mut run => Ok(s?),
        st = workers.child(0).wait() => match st {
            Ok(st) if st.success() => Ok(run.await?),
            st => Err(ExperimentError::Worker(format!(
                "the worker rendering the simulated grid of {label} exited ({st:?}) before the run ended; see {}",
                workers.log(0).display()
            ))),
        }
    }
}

/// What a finished run leaves to measure.
struct Finished {
    dir: PathBuf,
    deadline: f64,
    summary: Summary,
    /// Per reconstruction, in time order.
    snapshots: Vec<Vec<Snapshot>>,
    tally: Arc<ReplayTally>,
    /// When the run began.
    wall: Instant,
}

/// The run's outputs against the reference, once per reconstruction: the outputs hold the first;
/// the others fill the same samples again.
fn measure(
    plan: &Plan,
    reference: &Reference,
    run: &RunKind,
    sc: &Scenario,
    done: Finished,
) -> Result<Vec<RunResult>, ExperimentError> {
    let s = &plan.base.settings;
    let outputs = metrics::read_outputs(&done.dir, s.frames.clone())?;
    let accounting = SampleAccounting::of(&outputs, &done.summary);
    let spp_hist = metrics::spp_histograms(&outputs.spp);
    let all_ref: Vec<[f32; 3]> = reference.frames.iter().flatten().copied().collect();
    let mut results = Vec::new();
    for (i, &how) in plan.reconstructions.iter().enumerate() {
        let rgb = if i == 0 {
            outputs.rgb.clone()
        } else {
            metrics::reconstruct_outputs(&outputs, (s.width, s.height), how)
        };
        let error = Accuracy::of(&rgb, reference, &all_ref);
        let snapshots = &done.snapshots[i];
        let summary = &done.summary;
        results.push(RunResult {
            method: run.method,
            faults: label::as_named(&run.faults),
            sampler: run.sampler,
            scenario: sc.name.clone(),
            seed: run.seed,
            lost_work: run.lost_work,
            reference_share: error.reference_share,
            dir: done.dir.clone(),
            deadline_s: done.deadline,
            avg_rmse: error.avg_rmse,
            rmse_all: error.rmse_all,
            rel_mse: error.rel_mse,
            frame_rmse: error.frame_rmse,
            min_spp: summary.min_spp,
            mean_spp: summary.mean_spp,
            max_spp: summary.max_spp,
            frame_mean_spp: summary.frame_mean_spp.clone(),
            curve: snapshots.iter().map(|s| (s.0, s.1)).collect(),
            curve_spp: snapshots.iter().map(|s| s.2).collect(),
            spp_hist: spp_hist.clone(),
            samples_conserved: accounting.samples_conserved,
            within_passes: accounting.within_passes,
            summary: Summary {
                reconstruction: how.label().into(),
                ..summary.clone()
            },
            wall_seconds: done.wall.elapsed().as_secs_f64(),
            replayed_samples: done.tally.replayed.load(Ordering::Relaxed),
            rendered_samples: done.tally.rendered.load(Ordering::Relaxed),
        });
    }
    Ok(results)
}

/// Whether the outputs hold the samples the summary says were accepted, and no more per pixel than
/// the passes handed out.
struct SampleAccounting {
    samples_conserved: bool,
    within_passes: bool,
}

impl SampleAccounting {
    fn of(outputs: &OutputFrames, summary: &Summary) -> SampleAccounting {
        let spp_sum: u64 = outputs.spp.iter().flatten().map(|&s| s as u64).sum();
        let cap = summary.passes * summary.spp_per_pass as u64;
        let max_pixel = outputs.spp.iter().flatten().copied().max().unwrap_or(0) as u64;
        SampleAccounting {
            samples_conserved: gridlight_frames::check_spp_sum(spp_sum, summary).is_ok(),
            within_passes: max_pixel <= cap,
        }
    }
}

/// One reconstruction's error against the reference.
struct Accuracy {
    frame_rmse: Vec<f64>,
    avg_rmse: f64,
    /// Over every pixel of every frame.
    rmse_all: f64,
    rel_mse: f64,
    /// Mean over frames of the reference's own variance over the frame's MSE.
    reference_share: f64,
}

impl Accuracy {
    /// `all_ref`: the reference's frames, one after another.
    fn of(rgb: &[Vec<[f32; 3]>], reference: &Reference, all_ref: &[[f32; 3]]) -> Accuracy {
        let frame_rmse: Vec<f64> = rgb
            .iter()
            .zip(&reference.frames)
            .map(|(a, b)| metrics::rmse(a, b))
            .collect();
        let all_rgb: Vec<[f32; 3]> = rgb.iter().flatten().copied().collect();
        let frames = frame_rmse.len().max(1) as f64;
        Accuracy {
            avg_rmse: frame_rmse.iter().sum::<f64>() / frames,
            rmse_all: metrics::rmse(&all_rgb, all_ref),
            rel_mse: metrics::relative_mse(&all_rgb, all_ref),
            reference_share: frame_rmse
                .iter()
                .zip(&reference.noise)
                .map(|(e, v)| if *e > 0.0 { v / (e * e) } else { 0.0 })
                .sum::<f64>()
                / frames,
            frame_rmse,
        }
    }
}
