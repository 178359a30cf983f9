//! gridlight's experiments (`gridlight-master experiment`): the paper's comparisons as one command, above
//! the master (which they drive as a library) and the worker (which they start through its declared
//! contract: flags from `gridlight_proto::settings`, `--stats` as `gridlight_frames::RenderStats`).
//!
//! A reference animation is rendered once by the worker binary at `--reference-spp` and timed
//! ([`reference`]); then every method × fault combination runs through the real scheduler, store and
//! renderer — on real local workers (`--clock wall`) or on a simulated grid in virtual time
//! (`--clock virtual`, [`gridlight_master::control::virtual_grid`]) — and is measured against it ([`metrics`]):
//! per-frame RMSE, spp spread, and RMSE against time from store snapshots during the run. [`report`]
//! writes the tables and `report.md`, [`plots`] the charts. `--stress` adds the stability table.
//!
//! Core types: [`ExperimentArgs`] (the command line), [`Plan`] (resolved), [`RunResult`] (one
//! combination's measurements).

pub mod metrics;
pub mod plots;
pub mod reference;
pub mod renderers;
pub mod report;

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gridlight_proto::auth::Token;
use serde::Serialize;

use gridlight_frames::Summary;
use gridlight_frames::tape::Tape;
use gridlight_master::control::coord::Timing;
use gridlight_master::control::local::LocalWorkers;
use gridlight_master::control::serve::{ServeConfig, Server};
use gridlight_master::control::spec::{RunArgs, RunSpec};
use gridlight_master::control::transport::RealGrid;
use gridlight_master::control::virtual_grid::{
    Probe, ReplayTally, SimulatedGrid, VirtualGridConfig,
};
use gridlight_master::fault::FaultModel;
use gridlight_master::keys::Reconstruction;
use gridlight_master::keys::{LostWork, Method};
use gridlight_master::sched::JobSizing;
use gridlight_proto::settings::{Sampler, SceneFlags, SceneSettings};
use reference::Reference;

#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error("{0}")]
    Invalid(String),
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("worker: {0}")]
    Worker(String),
    #[error(transparent)]
    Spec(#[from] gridlight_master::control::spec::SpecError),
    #[error(transparent)]
    Serve(#[from] gridlight_master::control::serve::ServeError),
    #[error("plot: {0}")]
    Plot(String),
}

impl ExperimentError {
    pub fn io(path: &Path, e: std::io::Error) -> ExperimentError {
        ExperimentError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockKind {
    /// Simulated workers in virtual time: deterministic.
    Virtual,
    /// Real local worker processes in wall-clock time.
    Wall,
}

/// The command line of `gridlight-master experiment`.
#[derive(Clone, Debug, clap::Args)]
pub struct ExperimentArgs {
    /// A .gltf/.glb file or builtin:cornell.
    #[arg(long, default_value = "builtin:cornell")]
    pub scene: String,
    /// A..B (half-open) or N (0..N).
    #[arg(long, default_value = "0..24")]
    pub frames: String,
    #[arg(long, default_value_t = 64)]
    pub width: u32,
    #[arg(long, default_value_t = 48)]
    pub height: u32,
    /// Camera path "ox,oy,oz,tx,ty,tz;ox,…" over the frames.
    #[arg(long, allow_hyphen_values = true)]
    pub camera_path: Option<String>,
    /// Uniform environment radiance R,G,B (a sky).
    #[arg(long)]
    pub env: Option<String>,
    /// pbr or lambert.
    #[arg(long)]
    pub materials: Option<String>,
    /// Up vector for --camera-path [default: 0,1,0].
    #[arg(long, allow_hyphen_values = true)]
    pub up: Option<String>,
    /// Vertical field of view (degrees) for --camera-path.
    #[arg(long)]
    pub yfov: Option<f32>,
    /// Maximum path segments [default: 8].
    #[arg(long)]
    pub max_depth: Option<u32>,
    /// Comma-separated: mqs, etpf.
    #[arg(long, default_value = "mqs,etpf")]
    pub methods: String,
    /// Comma-separated fault models: nf, rf25, rf50, tf50 (or rfNN, tfAA-BB).
    #[arg(long, default_value = "nf,rf25,rf50,tf50")]
    pub faults: String,
    #[arg(long, value_enum, default_value_t = ClockKind::Virtual)]
    pub clock: ClockKind,
    /// Workers of the grid (virtual workers, or local processes with --clock wall).
    #[arg(long, default_value_t = 4)]
    pub workers: usize,
    /// Speeds of the virtual workers, comma-separated (1 = the reference worker) [default: all 1].
    #[arg(long)]
    pub worker_speeds: Option<String>,
    /// 10% (of the reference's render time, the paper's choice) or a duration (120s, 2m).
    #[arg(long, default_value = "10%")]
    pub deadline: String,
    #[arg(long, default_value_t = 1024)]
    pub reference_spp: u32,
    /// Seed of the runs' samples and faults (the reference uses independent ones).
    #[arg(long, default_value_t = 0, conflicts_with = "seeds")]
    pub seed: u32,
    /// Seeds: every configuration runs once per seed (sample seed and fault draws both change), and
    /// Table 2 and the findings give means with 95 % confidence intervals over them. A list (1,2,7) or
    /// an inclusive range (1..5 = 1, 2, 3, 4, 5) [default: --seed].
    #[arg(long)]
    pub seeds: Option<String>,
    /// Comma-separated: reissue (a lost job's work handed out again), discard (the paper's MQS). With
    /// both, every Table 2 run is made with each.
    #[arg(long, default_value = "reissue")]
    pub lost_work: String,
    /// Comma-separated samplers: owen-sobol, independent (the paper's). With both, every Table 2 run
    /// is made with each and they are charted side by side; the stress scenarios use the first.
    #[arg(long, default_value = "owen-sobol")]
    pub sampler: String,
    /// How the outputs fill pixels without samples, comma-separated: nearest (the paper's),
    /// spatio-temporal. The first shapes each run's outputs; the others are measured from the same
    /// run (a reconstruction changes no sample), each as its own Table 2 rows.
    #[arg(long, default_value = "spatio-temporal")]
    pub reconstruction: String,
    /// Also run the stability scenarios (stress.json/.md).
    #[arg(long)]
    pub stress: bool,
    /// Render every run's samples (with --clock virtual the runs otherwise replay them from a sample
    /// tape per seed and sampler, rendered once: the same tables, without rendering a sample twice).
    #[arg(long)]
    pub no_tape: bool,
    /// Samples per pixel on each tape [default: from the deadline: what the runs are expected to
    /// reach, with ETPF's cheapest frame's share]; jobs reaching past it are rendered.
    #[arg(long)]
    pub tape_depth: Option<u32>,
    /// Where references are cached [default: ~/.cache/gridlight/references].
    #[arg(long)]
    pub reference_cache: Option<PathBuf>,
    /// Store snapshots per run for the RMSE-against-time chart.
    #[arg(long, default_value_t = 16)]
    pub snapshots: usize,
    /// Also chart the renderer alone against Mitsuba 3 (RMSE against render time on the Cornell box and
    /// the Sponza stand-in): the Python of a venv made by ../shared/reference/tool/setup.sh.
    #[arg(long)]
    pub versus_mitsuba: Option<PathBuf>,
    /// The shared scenes and references (for --versus-mitsuba).
    #[arg(long, default_value = "../shared")]
    pub shared: PathBuf,
    /// Sample counts of the renderer comparison.
    #[arg(long, default_value = "1,4,16,64,256")]
    pub versus_spp: String,
    /// Rewrite the tables, charts and report from --out's results.json without running anything.
    #[arg(long)]
    pub replot: bool,
    #[arg(long)]
    pub out: PathBuf,
}

/// What varies between the stability scenarios.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Scenario {
    pub name: String,
    pub what: String,
    #[serde(skip)]
    pub faults: Option<FaultModel>,
    /// Every worker leaves at this fraction of the deadline.
    pub depart_at: Option<f64>,
    /// This frame (index into the run) costs this many times its measured work.
    pub costly_frame: Option<(usize, f64)>,
    /// The last worker's speed is multiplied by this.
    pub slow_last: Option<f64>,
    /// The deadline is half of what one pass of the whole grid takes.
    pub half_pass: bool,
}

/// The resolved experiment.
#[derive(Clone, Debug)]
pub struct Plan {
    pub args: ExperimentArgs,
    pub command: String,
    pub base: RunSpec,
    pub methods: Vec<Method>,
    pub faults: Vec<FaultModel>,
    /// `owen-sobol` / `independent`, in the order given.
    pub samplers: Vec<String>,
    /// The run seeds, in the order given.
    pub seeds: Vec<u32>,
    pub lost_works: Vec<LostWork>,
    /// The first shapes the outputs.
    pub reconstructions: Vec<Reconstruction>,
    pub speeds: Vec<f64>,
    pub worker_exe: PathBuf,
    pub cache: PathBuf,
}

/// One run's measurements.
#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct RunResult {
    pub method: String,
    pub faults: String,
    /// `owen-sobol` or `independent` (results from before the key: Owen-Sobol).
    #[serde(default = "default_sampler")]
    pub sampler: String,
    pub scenario: String,
    /// The run's seed (samples and fault draws).
    #[serde(default)]
    pub seed: u32,
    /// `reissue` or `discard` (results from before the key: reissue).
    #[serde(default = "default_lost_work")]
    pub lost_work: String,
    /// Mean over frames of the reference's own variance over the run's MSE against it: the share of
    /// the measured error that is the reference's, not the run's.
    #[serde(default)]
    pub reference_share: f64,
    pub dir: PathBuf,
    pub deadline_s: f64,
    pub avg_rmse: f64,
    /// RMSE over every pixel of every frame.
    pub rmse_all: f64,
    pub frame_rmse: Vec<f64>,
    /// Relative MSE over every pixel of every frame ([`metrics::relative_mse`]; results from before the
    /// key: 0).
    #[serde(default)]
    pub rel_mse: f64,
    pub min_spp: u32,
    pub mean_spp: f64,
    pub max_spp: u32,
    pub frame_mean_spp: Vec<f64>,
    /// (seconds since the start, whole-animation RMSE) from store snapshots during the run.
    pub curve: Vec<(f64, f64)>,
    /// The mean spp the store held at each snapshot of `curve` (results from before the key: empty).
    #[serde(default)]
    pub curve_spp: Vec<f64>,
    /// Per frame, pixels per spp (index = spp).
    pub spp_hist: Vec<Vec<u64>>,
    pub summary: Summary,
    /// The spp of every pixel summed equals samples_accepted.
    pub samples_conserved: bool,
    /// No pixel holds more samples than the passes handed out.
    pub within_passes: bool,
    pub wall_seconds: f64,
    /// Samples its jobs took from the sample tape, and samples rendered for it (virtual clock).
    #[serde(default)]
    pub replayed_samples: u64,
    #[serde(default)]
    pub rendered_samples: u64,
}

fn default_sampler() -> String {
    Sampler::default().label().into()
}

fn default_lost_work() -> String {
    LostWork::default().label().into()
}

/// `1..5` (inclusive) or `1,2,7`.
pub fn parse_seeds(s: &str) -> Result<Vec<u32>, ExperimentError> {
    let bad = |m: String| ExperimentError::Invalid(format!("--seeds '{s}': {m}"));
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let num = |x: &str| {
            x.trim()
                .parse::<u32>()
                .map_err(|_| bad(format!("'{x}' is not a seed (0 to 4294967295)")))
        };
        match part.split_once("..") {
            Some((a, b)) => {
                let (a, b) = (num(a)?, num(b.strip_prefix('=').unwrap_or(b))?);
                if a > b {
                    return Err(bad(format!("the range {a}..{b} is empty")));
                }
                if b - a >= 1000 {
                    return Err(bad("more than 1000 seeds".into()));
                }
                out.extend(a..=b);
            }
            None => out.push(num(part)?),
        }
    }
    if out.is_empty() {
        return Err(bad("no seed given".into()));
    }
    let mut seen = std::collections::HashSet::new();
    if let Some(d) = out.iter().find(|x| !seen.insert(**x)) {
        return Err(bad(format!("seed {d} is given twice")));
    }
    Ok(out)
}

fn parse_list<T>(
    s: &str,
    what: &str,
    f: impl Fn(&str) -> Result<T, String>,
) -> Result<Vec<T>, ExperimentError> {
    let v: Vec<T> = s
        .split(',')
        .map(str::trim)
        .filter(|p| !p.is_empty())
        .map(|p| f(p).map_err(|e| ExperimentError::Invalid(format!("{what}: {e}"))))
        .collect::<Result<_, _>>()?;
    if v.is_empty() {
        return Err(ExperimentError::Invalid(format!(
            "{what}: the list is empty"
        )));
    }
    Ok(v)
}

/// `10%` → a fraction of the reference time; otherwise a duration in seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Deadline {
    OfReference(f64),
    Seconds(f64),
}

pub fn parse_deadline(s: &str) -> Result<Deadline, ExperimentError> {
    if let Some(p) = s.trim().strip_suffix('%') {
        let v: f64 = p
            .trim()
            .parse()
            .map_err(|_| ExperimentError::Invalid(format!("--deadline '{s}': not a percentage")))?;
        if !(v > 0.0 && v <= 1000.0) {
            return Err(ExperimentError::Invalid(format!(
                "--deadline '{s}': the percentage must be in (0, 1000]"
            )));
        }
        return Ok(Deadline::OfReference(v / 100.0));
    }
    Ok(Deadline::Seconds(
        gridlight_master::control::spec::parse_duration(s)?,
    ))
}

impl Plan {
    pub fn new(
        args: ExperimentArgs,
        worker_exe: PathBuf,
        command: String,
    ) -> Result<Plan, ExperimentError> {
        let mut samplers: Vec<String> = Vec::new();
        for s in parse_list(&args.sampler, "--sampler", |s| match s {
            "owen-sobol" | "independent" => Ok(s.to_string()),
            _ => Err(format!("unknown sampler '{s}' (owen-sobol, independent)")),
        })? {
            if !samplers.contains(&s) {
                samplers.push(s);
            }
        }
        let methods = parse_list(&args.methods, "--methods", Method::parse)?;
        let seeds = match &args.seeds {
            Some(s) => parse_seeds(s)?,
            None => vec![args.seed],
        };
        reference::check_run_seeds(&seeds)?;
        let mut lost_works = Vec::new();
        for l in parse_list(&args.lost_work, "--lost-work", LostWork::parse)? {
            if !lost_works.contains(&l) {
                lost_works.push(l);
            }
        }
        let mut reconstructions = Vec::new();
        for r in parse_list(
            &args.reconstruction,
            "--reconstruction",
            Reconstruction::parse,
        )? {
            if !reconstructions.contains(&r) {
                reconstructions.push(r);
            }
        }
        let faults = parse_list(&args.faults, "--faults", FaultModel::parse)?;
        if args.workers == 0 || args.workers > 4096 {
            return Err(ExperimentError::Invalid(
                "--workers must be between 1 and 4096".into(),
            ));
        }
        let speeds = match &args.worker_speeds {
            None => vec![1.0; args.workers],
            Some(s) => {
                if args.clock == ClockKind::Wall {
                    return Err(ExperimentError::Invalid(
                        "--worker-speeds needs --clock virtual (real workers run at their own speed)".into(),
                    ));
                }
                let v = parse_list(s, "--worker-speeds", |x| {
                    x.parse::<f64>()
                        .ok()
                        .filter(|v| v.is_finite() && *v > 0.0)
                        .ok_or_else(|| format!("'{x}' is not a positive speed"))
                })?;
                if v.len() != args.workers {
                    return Err(ExperimentError::Invalid(format!(
                        "--worker-speeds gives {} speeds for {} workers",
                        v.len(),
                        args.workers
                    )));
                }
                v
            }
        };
        if args.stress && args.clock == ClockKind::Wall {
            return Err(ExperimentError::Invalid(
                "--stress runs on the simulated grid (--clock virtual): a frame ten times costlier and a worker \
                 100× slower are properties of the simulated machines"
                    .into(),
            ));
        }
        if args.reference_spp < 2 {
            return Err(ExperimentError::Invalid(
                "--reference-spp must be at least 2 (the reference is two independent halves)"
                    .into(),
            ));
        }
        match (args.tape_depth, args.no_tape, args.clock) {
            (Some(0), ..) => {
                return Err(ExperimentError::Invalid(
                    "--tape-depth must be at least 1".into(),
                ));
            }
            (Some(_), true, _) | (Some(_), _, ClockKind::Wall) => {
                return Err(ExperimentError::Invalid(
                    "--tape-depth sizes the sample tape of --clock virtual runs; with --no-tape or --clock wall nothing is replayed".into(),
                ));
            }
            _ => {}
        }
        if args.snapshots < 2 {
            return Err(ExperimentError::Invalid(
                "--snapshots must be at least 2".into(),
            ));
        }
        parse_deadline(&args.deadline)?;
        let base = RunArgs {
            scene: SceneFlags {
                scene: Some(args.scene.clone()),
                frames: Some(args.frames.clone()),
                width: Some(args.width),
                height: Some(args.height),
                materials: args.materials.clone(),
                env: args.env.clone(),
                camera_path: args.camera_path.clone(),
                up: args.up.clone(),
                yfov: args.yfov,
                max_depth: args.max_depth,
                seed: Some(seeds[0]),
                ..SceneFlags::default()
            },
            reconstruction: Some(reconstructions[0].label().into()),
            ..RunArgs::default()
        }
        .resolve()?;
        if !worker_exe.exists() {
            return Err(ExperimentError::Worker(format!(
                "{} not found beside the master: build it with `cargo build --release --bins`",
                worker_exe.display()
            )));
        }
        let cache = args.reference_cache.clone().unwrap_or_else(|| {
            std::env::var_os("XDG_CACHE_HOME")
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
                .unwrap_or_else(std::env::temp_dir)
                .join("gridlight/references")
        });
        Ok(Plan {
            args,
            command,
            base,
            methods,
            faults,
            samplers,
            seeds,
            lost_works,
            reconstructions,
            speeds,
            worker_exe,
            cache,
        })
    }

    /// The grid's speed in reference workers: the sum of the virtual workers' speeds, or 1 for local
    /// workers (they share this machine, whose one worker rendered the reference).
    pub fn grid_speed(&self) -> f64 {
        match self.args.clock {
            ClockKind::Virtual => self.speeds.iter().sum(),
            ClockKind::Wall => 1.0,
        }
    }

    /// The deadline in seconds of a run on the reference worker's clock. `P%` is the paper's rule: P %
    /// of the time the reference would take on this grid (its time over the grid's speed), so a run
    /// reaches about P % of the reference's spp whatever the grid's size.
    pub fn deadline_s(&self, r: &Reference) -> f64 {
        match parse_deadline(&self.args.deadline).expect("checked in new") {
            Deadline::OfReference(f) => f * r.stats.seconds / self.grid_speed(),
            Deadline::Seconds(s) => s,
        }
    }

    /// The mean spp the runs are expected to reach: the deadline's share of the grid's samples.
    pub fn expected_spp(&self, r: &Reference) -> f64 {
        let s = &self.base.settings;
        let pixels = s.width as f64 * s.height as f64 * s.frames.len() as f64;
        self.deadline_s(r) * r.stats.samples_per_second() * self.grid_speed() / pixels
    }

    /// Samples per pixel a tape holds: `--tape-depth`, or what the runs are expected to reach with a
    /// margin — ETPF's cheapest frame gets the mean cost over its own times the mean spp.
    pub fn tape_depth(&self, r: &Reference) -> u32 {
        if let Some(d) = self.args.tape_depth {
            return d;
        }
        let cost = r.stats.frame_cost();
        let cheapest = cost.iter().copied().fold(f64::MAX, f64::min).max(1e-3);
        let etpf = if self.methods.contains(&Method::Etpf) {
            (1.0 / cheapest).max(1.0)
        } else {
            1.0
        };
        (1.15 * self.expected_spp(r) * etpf).ceil() as u32 + 1
    }

    /// The tape of `seed` and `sampler` where runs replay (virtual clock, no --no-tape): the one in
    /// `current` if it is theirs, else made (or found in the cache) and kept there.
    fn tape_for(
        &self,
        r: &Reference,
        seed: u32,
        sampler: &str,
        current: &mut Option<((u32, String), Arc<Tape>)>,
    ) -> Result<Option<Arc<Tape>>, ExperimentError> {
        if self.args.clock != ClockKind::Virtual || self.args.no_tape {
            return Ok(None);
        }
        if let Some((k, t)) = current.as_ref()
            && k.0 == seed
            && k.1 == sampler
        {
            return Ok(Some(t.clone()));
        }
        // One tape at a time: the last one is unmapped before the next is made.
        *current = None;
        let settings = SceneSettings {
            seed,
            sampler: Sampler::parse(sampler)
                .map_err(|e| ExperimentError::Invalid(e.to_string()))?,
            ..self.base.settings.clone()
        };
        let t = Arc::new(reference::tape(
            &self.worker_exe,
            &settings,
            &self.base.package()?,
            self.tape_depth(r),
            &self.cache,
        )?);
        *current = Some(((seed, sampler.to_string()), t.clone()));
        Ok(Some(t))
    }

    /// Table 2's runs, in order: (seed, sampler, lost work, method, faults).
    pub fn table2_runs(&self) -> Vec<(u32, String, LostWork, Method, FaultModel)> {
        let mut v = Vec::new();
        for &seed in &self.seeds {
            for sampler in &self.samplers {
                for &l in &self.lost_works {
                    for &m in &self.methods {
                        for &f in &self.faults {
                            v.push((seed, sampler.clone(), l, m, f));
                        }
                    }
                }
            }
        }
        v
    }

    /// The stability scenarios of `--stress`.
    pub fn stress_scenarios(&self) -> Vec<Scenario> {
        let frames = self.base.settings.frames.len();
        vec![
            Scenario {
                name: "rf75".into(),
                what: "75 % of results rejected".into(),
                faults: Some(FaultModel::Random { p: 0.75 }),
                ..Scenario::default()
            },
            Scenario {
                name: "rf90".into(),
                what: "90 % of results rejected".into(),
                faults: Some(FaultModel::Random { p: 0.9 }),
                ..Scenario::default()
            },
            Scenario {
                name: "gone".into(),
                what: "every worker gone for the second half (TF to 100 %)".into(),
                depart_at: Some(0.5),
                ..Scenario::default()
            },
            Scenario {
                name: "costly-frame".into(),
                what: format!("frame {} ten times costlier than the rest", frames / 2),
                costly_frame: Some((frames / 2, 10.0)),
                ..Scenario::default()
            },
            Scenario {
                name: "slow-worker".into(),
                what: "one worker 100× slower than the others".into(),
                slow_last: Some(0.01),
                ..Scenario::default()
            },
            Scenario {
                name: "short-deadline".into(),
                what: "a deadline of half a pass (most pixels unsampled: reconstruction carries the frames)".into(),
                half_pass: true,
                ..Scenario::default()
            },
        ]
    }
}

/// Runs the whole experiment and writes its outputs; returns the Table 2 rows.
pub fn run(plan: &Plan) -> Result<Vec<RunResult>, ExperimentError> {
    let out = &plan.args.out;
    std::fs::create_dir_all(out).map_err(|e| ExperimentError::io(out, e))?;
    let pkg = plan.base.package()?;
    let reference = reference::ensure(
        &plan.worker_exe,
        &plan.base,
        &pkg,
        plan.args.reference_spp,
        &plan.cache,
    )?;
    eprintln!(
        "reference: {} spp in {:.1} s ({}), {:.2} M rays/s{}",
        reference.spp,
        reference.stats.seconds,
        reference.dir.display(),
        reference.stats.rays_per_second() / 1e6,
        if reference.cached { ", cached" } else { "" }
    );
    if plan.args.replot {
        let path = out.join("results.json");
        #[derive(serde::Deserialize)]
        struct Saved {
            table2: Vec<RunResult>,
            stress: Vec<RunResult>,
        }
        let saved: Saved = serde_json::from_slice(
            &std::fs::read(&path).map_err(|e| ExperimentError::io(&path, e))?,
        )
        .map_err(|e| ExperimentError::Invalid(format!("{}: {e}", path.display())))?;
        let rpath = out.join("renderers.json");
        let versus: Vec<renderers::Comparison> = match std::fs::read(&rpath) {
            Ok(b) => serde_json::from_slice(&b)
                .map_err(|e| ExperimentError::Invalid(format!("{}: {e}", rpath.display())))?,
            Err(_) => Vec::new(),
        };
        report::write_all(plan, &reference, &saved.table2, &saved.stress, &versus)?;
        plots::write_all(plan, &reference, &saved.table2, &saved.stress)?;
        return Ok(saved.table2);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| ExperimentError::Invalid(format!("tokio: {e}")))?;
    let mut results = Vec::new();
    let table2_runs = plan.table2_runs();
    // Runs in all, for the progress lines' "run k of n".
    let n_runs = table2_runs.len()
        + if plan.args.stress {
            plan.stress_scenarios().len() * plan.methods.len()
        } else {
            0
        };
    let mut k = 0;
    let table2 = Scenario {
        name: "table2".into(),
        ..Scenario::default()
    };
    let mut tape: Option<((u32, String), Arc<Tape>)> = None;
    for (seed, sampler, lost_work, m, f) in &table2_runs {
        k += 1;
        let tape_here = plan.tape_for(&reference, *seed, sampler, &mut tape)?;
        let run = RunKind {
            method: *m,
            faults: *f,
            sampler,
            seed: *seed,
            lost_work: *lost_work,
            tape: tape_here,
        };
        results.extend(rt.block_on(run_one(
            plan,
            &reference,
            &run,
            &table2,
            &out.join("runs"),
            &(k, n_runs),
        ))?);
    }
    let mut stress = Vec::new();
    if plan.args.stress {
        for sc in plan.stress_scenarios() {
            for &m in &plan.methods {
                k += 1;
                let run = RunKind {
                    method: m,
                    faults: sc.faults.unwrap_or(FaultModel::None),
                    sampler: &plan.samplers[0],
                    seed: plan.seeds[0],
                    lost_work: plan.lost_works[0],
                    tape: plan.tape_for(&reference, plan.seeds[0], &plan.samplers[0], &mut tape)?,
                };
                // The stability table is made with the first reconstruction.
                stress.push(
                    rt.block_on(run_one(
                        plan,
                        &reference,
                        &run,
                        &sc,
                        &out.join("stress"),
                        &(k, n_runs),
                    ))?
                    .swap_remove(0),
                );
            }
        }
    }
    let versus = match &plan.args.versus_mitsuba {
        Some(python) => {
            let ladder = parse_list(&plan.args.versus_spp, "--versus-spp", |x| {
                x.parse::<u32>()
                    .ok()
                    .filter(|&v| v > 0)
                    .ok_or_else(|| format!("'{x}' is not a sample count"))
            })?;
            renderers::compare(&plan.worker_exe, python, &plan.args.shared, &ladder, out)?
        }
        None => Vec::new(),
    };
    report::write_all(plan, &reference, &results, &stress, &versus)?;
    plots::write_all(plan, &reference, &results, &stress)?;
    Ok(results)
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

/// What one run of the experiment is, beside its scenario.
#[derive(Clone, Debug)]
pub struct RunKind<'a> {
    pub method: Method,
    pub faults: FaultModel,
    pub sampler: &'a str,
    pub seed: u32,
    pub lost_work: LostWork,
    /// The samples of this seed and sampler, where the run replays them.
    pub tape: Option<Arc<Tape>>,
}

/// Runs one configuration and measures it once per reconstruction of `--reconstruction` (the first
/// is the outputs' own; the others reconstruct the same samples).
async fn run_one(
    plan: &Plan,
    reference: &Reference,
    run: &RunKind<'_>,
    sc: &Scenario,
    root: &Path,
    progress: &(usize, usize),
) -> Result<Vec<RunResult>, ExperimentError> {
    let RunKind {
        method,
        faults,
        sampler,
        seed,
        lost_work,
        ref tape,
    } = *run;
    let tally = Arc::new(ReplayTally::default());
    let wall = Instant::now();
    let mut label = if sc.name == "table2" {
        format!("{}-{}", method.label(), faults.label())
    } else {
        format!("{}-{}", sc.name, method.label())
    };
    if plan.samplers.len() > 1 {
        label = format!("{label}-{sampler}");
    }
    if plan.lost_works.len() > 1 {
        label = format!("{label}-{}", lost_work.label());
    }
    if plan.seeds.len() > 1 {
        label = format!("{label}-s{seed}");
    }
    let dir = root.join(&label);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).map_err(|e| ExperimentError::io(&dir, e))?;
    let virt = plan.args.clock == ClockKind::Virtual;
    let workers = plan.speeds.len();
    let mut deadline = plan.deadline_s(reference);
    if sc.half_pass {
        // Half of one pass of the whole grid: W·H·F samples at the grid's total rate.
        let pass = plan.base.settings.width as f64
            * plan.base.settings.height as f64
            * plan.base.settings.frames.len() as f64;
        let rate = reference.stats.samples_per_second() * plan.speeds.iter().sum::<f64>();
        deadline = 0.5 * pass / rate;
    }
    let spec = RunSpec {
        method,
        faults,
        deadline,
        lost_work,
        settings: SceneSettings {
            sampler: Sampler::parse(sampler)
                .map_err(|e| ExperimentError::Invalid(e.to_string()))?,
            seed,
            ..plan.base.settings.clone()
        },
        ..plan.base.clone()
    };
    // Per reconstruction: (t, RMSE, mean spp the store held then).
    let curve: Arc<Mutex<Vec<Vec<(f64, f64, f64)>>>> =
        Arc::new(Mutex::new(vec![Vec::new(); plan.reconstructions.len()]));
    let frames = Arc::new(reference.frames.clone());
    let probe: Probe = {
        let curve = curve.clone();
        let frames = frames.clone();
        let hows = plan.reconstructions.clone();
        Arc::new(move |t, ingest| {
            for (i, &how) in hows.iter().enumerate() {
                if let Some((e, spp)) = metrics::store_rmse(ingest, &frames, how) {
                    curve.lock().unwrap()[i].push((t, e, spp));
                }
            }
        })
    };
    let probe_at = probe_times(deadline, plan.args.snapshots);
    let grid = virt.then(|| {
        let mut speeds = plan.speeds.clone();
        if let Some(s) = sc.slow_last {
            *speeds.last_mut().expect("at least one worker") *= s;
        }
        let mut frame_cost = Vec::new();
        if let Some((f, c)) = sc.costly_frame {
            frame_cost = vec![1.0; plan.base.settings.frames.len()];
            frame_cost[f] = c;
        }
        VirtualGridConfig {
            speeds,
            rays_per_second: reference.stats.rays_per_second(),
            frame_cost,
            depart_at: sc.depart_at.map(|f| f * deadline),
            probe_at: probe_at.clone(),
            probe: Some(probe.clone()),
            tape: tape.clone().map(|t| (t, tally.clone())),
        }
    });
    // Jobs small against the deadline (the paper's many small jobs), and the control plane's timeouts
    // in proportion to it on a virtual grid.
    // Many jobs per pass, as on the paper's large volumes: a fault then hits a small part of the
    // animation, not a whole pass of every pixel. ETPF also needs jobs well inside a frame's slice, or
    // a slice ends with workers idle or over it.
    let frames = plan.base.settings.frames.len() as f64;
    let pass_seconds = plan.base.settings.width as f64 * plan.base.settings.height as f64 * frames
        / reference.stats.samples_per_second();
    // A fault model's rate is per result: at least ~240 results (where the volume allows) keep the
    // realised fraction near its nominal one. The ingestion balance (results/s the master absorbs)
    // would cap a short deadline at a few dozen jobs: it is raised so that it allows them.
    let min_jobs = 240.0;
    let sizing = JobSizing {
        target_seconds: (deadline / 40.0)
            .min(deadline / frames / 4.0)
            .min(pass_seconds / 16.0)
            .min(deadline * workers as f64 / min_jobs)
            .min(2.0),
        initial_rate: reference.stats.samples_per_second(),
        min_pixels: 16,
        max_results_per_second: JobSizing::default()
            .max_results_per_second
            .max(2.0 * min_jobs / deadline.max(1e-9)),
        ..JobSizing::default()
    };
    let timing = if virt {
        Timing {
            heartbeat_interval: 1.0,
            heartbeat_timeout: (deadline / 10.0).max(0.01),
            lease_factor: 4.0,
            lease_min: deadline / 4.0,
            // A waiting worker asks again the moment the scheduler has work (ETPF's next slice).
            retry_min: 0.0,
        }
    } else {
        Timing::default()
    };
    let token = Token::random().map_err(|e| ExperimentError::Invalid(e.to_string()))?;
    let cfg = ServeConfig {
        spec,
        resume: false,
        out: dir.clone(),
        token: token.clone(),
        tls: None,
        timing,
        sizing,
        linger: Duration::from_millis(if virt { 200 } else { 1500 }),
        grid: match grid {
            Some(g) => Box::new(SimulatedGrid::new(g)),
            None => Box::new(RealGrid),
        },
    };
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
    let shared = server.shared();
    let logs = dir.join("logs");
    let real_workers = if virt { 1 } else { workers };
    let mut children =
        LocalWorkers::spawn(&plan.worker_exe, &url, &token, &logs, real_workers, "exp")
            .map_err(|e| ExperimentError::Worker(e.to_string()))?;
    // Wall clock: snapshots at the same fractions of the deadline, from a blocking thread.
    let wall_probe = (!virt).then(|| {
        let ingest = shared.ingest();
        let probe = probe.clone();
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
    });
    let bar = indicatif::ProgressBar::new((deadline * 1000.0) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix:>20} {bar:30} {msg}")
            .expect("valid template"),
    );
    bar.set_prefix(label.clone());
    let follow = {
        let shared = shared.clone();
        let bar = bar.clone();
        let label = label.clone();
        let (k, n) = *progress;
        tokio::spawn(async move {
            use std::io::IsTerminal;
            // Without a terminal the bar is hidden: the same line every 10 s.
            let log = !std::io::stderr().is_terminal();
            let mut last_log = Instant::now();
            loop {
                let p = shared.progress();
                let mean =
                    p.frame_mean_spp.iter().sum::<f64>() / p.frame_mean_spp.len().max(1) as f64;
                // Wall seconds left for this run, from its pace so far (virtual seconds need not pass
                // at wall speed).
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
        })
    };
    let run = server.run();
    tokio::pin!(run);
    let summary = if virt {
        // The simulation moves only when the real worker asks for work: if it dies, say so rather
        // than wait forever.
        tokio::select! {
            s = &mut run => s?,
            st = children.child(0).wait() => match st {
                Ok(st) if st.success() => run.await?,
                st => {
                    bar.finish_and_clear();
                    return Err(ExperimentError::Worker(format!(
                        "the worker rendering the simulated grid of {label} exited ({st:?}) before the run ended; see {}",
                        children.log(0).display()
                    )));
                }
            }
        }
    } else {
        run.await?
    };
    let _ = follow.await;
    bar.finish_and_clear();
    if let Some(h) = wall_probe {
        let _ = h.join();
    }
    children.wait(&label).await;
    let outputs = metrics::read_outputs(&dir, plan.base.settings.frames.clone())?;
    let spp_sum: u64 = outputs.spp.iter().flatten().map(|&s| s as u64).sum();
    let cap = summary.passes * summary.spp_per_pass as u64;
    let max_pixel = outputs.spp.iter().flatten().copied().max().unwrap_or(0) as u64;
    let spp_hist = metrics::spp_histograms(&outputs.spp);
    let all_ref: Vec<[f32; 3]> = reference.frames.iter().flatten().copied().collect();
    let curves = curve.lock().unwrap().clone();
    let mut results = Vec::new();
    for (i, &how) in plan.reconstructions.iter().enumerate() {
        // The outputs hold the first reconstruction; the others fill the same samples again.
        let rgb = if i == 0 {
            outputs.rgb.clone()
        } else {
            metrics::reconstruct_outputs(
                &outputs,
                (plan.base.settings.width, plan.base.settings.height),
                how,
            )
        };
        let frame_rmse: Vec<f64> = rgb
            .iter()
            .zip(&reference.frames)
            .map(|(a, b)| metrics::rmse(a, b))
            .collect();
        let all_rgb: Vec<[f32; 3]> = rgb.iter().flatten().copied().collect();
        let mut snapshots = curves[i].clone();
        snapshots.sort_by(|a, b| a.0.total_cmp(&b.0));
        let reference_share = frame_rmse
            .iter()
            .zip(&reference.noise)
            .map(|(e, v)| if *e > 0.0 { v / (e * e) } else { 0.0 })
            .sum::<f64>()
            / frame_rmse.len().max(1) as f64;
        results.push(RunResult {
            method: method.label().into(),
            faults: faults.label(),
            sampler: sampler.into(),
            scenario: sc.name.clone(),
            seed,
            lost_work: lost_work.label().into(),
            reference_share,
            dir: dir.clone(),
            deadline_s: deadline,
            avg_rmse: frame_rmse.iter().sum::<f64>() / frame_rmse.len().max(1) as f64,
            rmse_all: metrics::rmse(&all_rgb, &all_ref),
            rel_mse: metrics::relative_mse(&all_rgb, &all_ref),
            frame_rmse,
            min_spp: summary.min_spp,
            mean_spp: summary.mean_spp,
            max_spp: summary.max_spp,
            frame_mean_spp: summary.frame_mean_spp.clone(),
            curve: snapshots.iter().map(|s| (s.0, s.1)).collect(),
            curve_spp: snapshots.iter().map(|s| s.2).collect(),
            spp_hist: spp_hist.clone(),
            samples_conserved: spp_sum == summary.accounting.samples_accepted,
            within_passes: max_pixel <= cap,
            summary: Summary {
                reconstruction: how.label().into(),
                ..summary.clone()
            },
            wall_seconds: wall.elapsed().as_secs_f64(),
            replayed_samples: tally.replayed.load(std::sync::atomic::Ordering::Relaxed),
            rendered_samples: tally.rendered.load(std::sync::atomic::Ordering::Relaxed),
        });
    }
    let r = &results[0];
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
    Ok(results)
}
