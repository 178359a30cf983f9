//! gridlight's experiments (`gridlight-master experiment`): the paper's comparisons as one command, above
//! the master (which they drive as a library) and the worker (which they start through its declared
//! contract: flags from `gridlight_proto::settings`, `--stats` as `gridlight_frames::RenderStats`).
//!
//! A reference animation is rendered once by the worker binary at `--reference-spp` and timed
//! ([`reference`](mod@reference)); then every seed × sampler × lost-work policy × method (MQS, AMQS,
//! ETPF) × fault model runs through the real scheduler, store and renderer ([`runner`]) — on real
//! local workers (`--clock wall`) or on a simulated grid in virtual time (`--clock virtual`,
//! [`gridlight_master::control::virtual_grid`]), replaying its samples from a sample tape unless
//! `--no-tape` — and is measured against it ([`metrics`]), once per `--reconstruction`: per-frame
//! RMSE, spp spread, and RMSE against time from store snapshots during the run. [`report`] writes
//! the tables, `findings.json` and `report.md`, [`plots`] the charts; `--stress` adds the stability
//! table, `--versus-mitsuba` the renderer alone against Mitsuba 3 ([`renderers`]), and `--replot`
//! redraws everything from `results.json`.
//!
//! Core types: [`ExperimentArgs`] (the command line), [`Plan`] (resolved), [`RunResult`] (one
//! configuration's measurements, keyed by the typed method, fault model, sampler and lost-work
//! policy, written as their flags' words: [`label`]).

pub mod label;
pub mod metrics;
pub mod plots;
pub mod reference;
pub mod renderers;
pub mod report;
pub mod runner;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Serialize;

use gridlight_frames::Summary;
use gridlight_frames::tape::Tape;
use gridlight_master::control::spec::{RunArgs, RunSpec};
use gridlight_master::fault::FaultModel;
use gridlight_master::keys::Reconstruction;
use gridlight_master::keys::{LostWork, Method};
use gridlight_proto::settings::{Sampler, SceneFlags, SceneSettings};
use reference::Reference;
use runner::RunKind;

#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error("{0}")]
    Invalid(String),
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("worker: {0}")]
    Worker(String),
    #[error(transparent)]
    Settings(#[from] gridlight_proto::settings::SettingsError),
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
#[command(mut_args(experiment_flag))]
pub struct ExperimentArgs {
    /// The scene settings, by the flags `serve` and `run` take, over the experiment's own defaults
    /// ([`Plan::scene_base`]). Two of them mean more here: `sampler` is a comma-separated list of
    /// samplers, `seed` is the one seed of a run without `--seeds`; `fps` is refused.
    #[command(flatten)]
    pub scene: SceneFlags,
    /// Comma-separated: mqs, etpf, amqs (adaptive MQS: samples where the estimated error is).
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
    /// Seeds: every configuration runs once per seed (sample seed and fault draws both change), and
    /// Table 2 and the findings give means with 95 % confidence intervals over them. A list (1,2,7) or
    /// an inclusive range (1..5 = 1, 2, 3, 4, 5) [default: --seed].
    #[arg(long)]
    pub seeds: Option<String>,
    /// Comma-separated: reissue (a lost job's work handed out again), discard (the paper's MQS). With
    /// both, every Table 2 run is made with each.
    #[arg(long, default_value = "reissue")]
    pub lost_work: String,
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

/// The order of `--help`: the scene flags sit where the experiment has always shown them, not in
/// [`SceneFlags`]' own order, and `--seed` and `--sampler` beside the lists they go with.
const HELP_ORDER: &[&str] = &[
    "scene",
    "frames",
    "width",
    "height",
    "camera_path",
    "env",
    "materials",
    "up",
    "yfov",
    "max_depth",
    "animation",
    "methods",
    "faults",
    "clock",
    "workers",
    "worker_speeds",
    "deadline",
    "reference_spp",
    "seed",
    "seeds",
    "lost_work",
    "sampler",
    "reconstruction",
    "stress",
    "no_tape",
    "tape_depth",
    "reference_cache",
    "snapshots",
    "versus_mitsuba",
    "shared",
    "versus_spp",
    "replot",
    "out",
];

/// How the experiment shows the scene flags it shares with `serve` and `run`. Their own help states a
/// run's defaults (320×240, frames 0..48); here each states the experiment's, taken from
/// [`Plan::scene_base`], in the words and the place in `--help` the experiment has always used.
/// `--sampler` takes a list and `--seed` gives way to `--seeds`. `--fps`, which the experiment never
/// took, stays out of `--help`, and [`Plan::new`] refuses it rather than take it unannounced.
fn experiment_flag(a: clap::Arg) -> clap::Arg {
    let base = Plan::scene_base();
    let id = a.get_id().as_str().to_owned();
    let a = match id.as_str() {
        "scene" => help(a, "A .gltf/.glb file or builtin:cornell", Some(&base.scene)),
        "frames" => help(
            a,
            "A..B (half-open) or N (0..N)",
            Some(&format!("{}..{}", base.frames.start, base.frames.end)),
        ),
        "width" => help(a, "", Some(&base.width.to_string())),
        "height" => help(a, "", Some(&base.height.to_string())),
        "camera_path" => help(
            a,
            "Camera path \"ox,oy,oz,tx,ty,tz;ox,…\" over the frames",
            None,
        ),
        "env" => help(a, "Uniform environment radiance R,G,B (a sky)", None),
        "materials" => help(a, "pbr or lambert", None),
        "up" => help(
            a,
            &format!(
                "Up vector for --camera-path [default: {},{},{}]",
                base.up[0], base.up[1], base.up[2]
            ),
            None,
        ),
        "yfov" => help(
            a,
            "Vertical field of view (degrees) for --camera-path",
            None,
        ),
        "max_depth" => help(
            a,
            &format!("Maximum path segments [default: {}]", base.max_depth),
            None,
        ),
        "seed" => help(
            a.conflicts_with("seeds"),
            "Seed of the runs' samples and faults (the reference uses independent ones)",
            Some(&base.seed.to_string()),
        ),
        "sampler" => help(
            a,
            "Comma-separated samplers: owen-sobol, independent (the paper's). With both, every Table 2 run \
             is made with each and they are charted side by side; the stress scenarios use the first",
            Some(base.sampler.label()),
        ),
        "fps" => a.hide(true),
        _ => a,
    };
    match HELP_ORDER.iter().position(|&n| n == id) {
        Some(i) => a.display_order(i),
        None => a,
    }
}

/// `text`, with the default written as clap writes its own (beside the text in `-h`, a paragraph of
/// its own in `--help`): the default is the experiment's base, which clap does not know.
fn help(a: clap::Arg, text: &str, default: Option<&str>) -> clap::Arg {
    match default {
        None => a.help(text.to_owned()).long_help(None::<&'static str>),
        Some(d) if text.is_empty() => a
            .help(format!("[default: {d}]"))
            .long_help(None::<&'static str>),
        Some(d) => a
            .help(format!("{text} [default: {d}]"))
            .long_help(format!("{text}\n\n[default: {d}]")),
    }
}

/// The scenario name of Table 2's runs (the stability scenarios have their own).
pub const TABLE2: &str = "table2";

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
    /// In the order given.
    pub samplers: Vec<Sampler>,
    /// The run seeds, in the order given.
    pub seeds: Vec<u32>,
    pub lost_works: Vec<LostWork>,
    /// The first shapes the outputs.
    pub reconstructions: Vec<Reconstruction>,
    pub speeds: Vec<f64>,
    pub worker_exe: PathBuf,
    pub cache: PathBuf,
}

/// One run's measurements. The keys are typed; `results.json` holds them as their flags' words
/// ([`label::as_label`]), as it always has.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct RunResult {
    #[serde(with = "label::as_label")]
    pub method: Method,
    #[serde(with = "label::as_label")]
    pub faults: FaultModel,
    /// Results from before the key: Owen-Sobol.
    #[serde(default, with = "label::as_label")]
    pub sampler: Sampler,
    pub scenario: String,
    /// The run's seed (samples and fault draws).
    #[serde(default)]
    pub seed: u32,
    /// Results from before the key: reissue.
    #[serde(default, with = "label::as_label")]
    pub lost_work: LostWork,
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
    /// As measured: its `reconstruction` is the one this row measures.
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

/// MQS without faults, a run's defaults, with nothing measured yet.
impl Default for RunResult {
    fn default() -> Self {
        RunResult {
            method: Method::Mqs,
            faults: FaultModel::None,
            sampler: Sampler::default(),
            scenario: String::new(),
            seed: 0,
            lost_work: LostWork::default(),
            reference_share: 0.0,
            dir: PathBuf::new(),
            deadline_s: 0.0,
            avg_rmse: 0.0,
            rmse_all: 0.0,
            frame_rmse: Vec::new(),
            rel_mse: 0.0,
            min_spp: 0,
            mean_spp: 0.0,
            max_spp: 0,
            frame_mean_spp: Vec::new(),
            curve: Vec::new(),
            curve_spp: Vec::new(),
            spp_hist: Vec::new(),
            summary: Summary::default(),
            samples_conserved: false,
            within_passes: false,
            wall_seconds: 0.0,
            replayed_samples: 0,
            rendered_samples: 0,
        }
    }
}

impl RunResult {
    /// The reconstruction this row measures (its summary's; none where an older summary names none).
    pub fn reconstruction(&self) -> Option<Reconstruction> {
        Reconstruction::parse(&self.summary.reconstruction).ok()
    }
}

/// The paper's fault models (NF, RF25, RF50, TF50), which its findings name.
pub mod paper_faults {
    use gridlight_master::fault::FaultModel;

    pub const NF: FaultModel = FaultModel::None;
    pub const RF25: FaultModel = FaultModel::Random { p: 0.25 };
    pub const RF50: FaultModel = FaultModel::Random { p: 0.5 };
    pub const TF50: FaultModel = FaultModel::TimeVarying {
        first: 0.25,
        second: 0.75,
    };
    pub const ALL: [FaultModel; 4] = [NF, RF25, RF50, TF50];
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

/// `v` without repeats, in the order first given.
fn unique<T: PartialEq>(v: Vec<T>) -> Vec<T> {
    let mut out = Vec::with_capacity(v.len());
    for x in v {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

impl Plan {
    /// The scene the experiment runs without scene flags: a run's defaults on a smaller, shorter
    /// animation (64×48, frames 0..24 against 320×240, 0..48), as the default comparison makes dozens
    /// of runs and a 1024-spp reference of it.
    pub fn scene_base() -> SceneSettings {
        SceneSettings {
            frames: 0..24,
            width: 64,
            height: 48,
            ..SceneSettings::default()
        }
    }

    pub fn new(
        args: ExperimentArgs,
        worker_exe: PathBuf,
        command: String,
    ) -> Result<Plan, ExperimentError> {
        let scene_base = Plan::scene_base();
        if args.scene.fps.is_some() {
            return Err(ExperimentError::Invalid(format!(
                "--fps is a flag of serve and run, not of the experiment (its animations are at {} fps)",
                scene_base.fps
            )));
        }
        let samplers = unique(match &args.scene.sampler {
            Some(list) => parse_list(list, "--sampler", |s| {
                Sampler::parse(s)
                    .map_err(|_| format!("unknown sampler '{s}' (owen-sobol, independent)"))
            })?,
            None => vec![scene_base.sampler],
        });
        let methods = parse_list(&args.methods, "--methods", Method::parse)?;
        let seeds = match &args.seeds {
            Some(s) => parse_seeds(s)?,
            None => vec![args.scene.seed.unwrap_or(scene_base.seed)],
        };
        reference::check_run_seeds(&seeds)?;
        let lost_works = unique(parse_list(&args.lost_work, "--lost-work", LostWork::parse)?);
        let reconstructions = unique(parse_list(
            &args.reconstruction,
            "--reconstruction",
            Reconstruction::parse,
        )?);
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
        let base = Plan::base_spec(&args.scene, &scene_base, seeds[0], reconstructions[0])?;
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

    /// What every run starts from: the scene flags over `scene_base` (the sampler and the seed are
    /// each run's own; the first seed stands for them here), checked as the master checks a run's
    /// volume, with a run's defaults for the keys each run sets itself.
    fn base_spec(
        flags: &SceneFlags,
        scene_base: &SceneSettings,
        first_seed: u32,
        reconstruction: Reconstruction,
    ) -> Result<RunSpec, ExperimentError> {
        let settings = SceneFlags {
            seed: Some(first_seed),
            sampler: None,
            ..flags.clone()
        }
        .resolve(scene_base)?;
        gridlight_master::volume::Volume::new(
            settings.width,
            settings.height,
            settings.frames.len() as u32,
        )
        .map_err(|e| ExperimentError::Invalid(e.to_string()))?;
        Ok(RunSpec {
            settings,
            reconstruction,
            ..RunArgs::default().resolve()?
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
        sampler: Sampler,
        current: &mut Option<((u32, Sampler), Arc<Tape>)>,
    ) -> Result<Option<Arc<Tape>>, ExperimentError> {
        if self.args.clock != ClockKind::Virtual || self.args.no_tape {
            return Ok(None);
        }
        if let Some((k, t)) = current.as_ref()
            && *k == (seed, sampler)
        {
            return Ok(Some(t.clone()));
        }
        // One tape at a time: the last one is unmapped before the next is made.
        *current = None;
        let settings = SceneSettings {
            seed,
            sampler,
            ..self.base.settings.clone()
        };
        let t = Arc::new(reference::tape(
            &self.worker_exe,
            &settings,
            &self.base.package()?,
            self.tape_depth(r),
            &self.cache,
        )?);
        *current = Some(((seed, sampler), t.clone()));
        Ok(Some(t))
    }

    /// Table 2's runs, in order: every seed × sampler × lost work × method × fault model.
    pub fn table2_runs(&self) -> Vec<RunKind> {
        let mut v = Vec::new();
        for &seed in &self.seeds {
            for &sampler in &self.samplers {
                for &lost_work in &self.lost_works {
                    for &method in &self.methods {
                        for &faults in &self.faults {
                            v.push(RunKind {
                                method,
                                faults,
                                sampler,
                                seed,
                                lost_work,
                                tape: None,
                            });
                        }
                    }
                }
            }
        }
        v
    }

    /// The stability scenarios' run of `method`: the first seed, sampler and lost-work policy.
    fn stress_run(&self, sc: &Scenario, method: Method) -> RunKind {
        RunKind {
            method,
            faults: sc.faults.unwrap_or(FaultModel::None),
            sampler: self.samplers[0],
            seed: self.seeds[0],
            lost_work: self.lost_works[0],
            tape: None,
        }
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
    let reference = reference_of(plan)?;
    if plan.args.replot {
        return replot(plan, &reference);
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| ExperimentError::Invalid(format!("tokio: {e}")))?;
    let table2_runs = plan.table2_runs();
    // Runs in all, for the progress lines' "run k of n".
    let n_runs = table2_runs.len()
        + if plan.args.stress {
            plan.stress_scenarios().len() * plan.methods.len()
        } else {
            0
        };
    let mut k = 0;
    let mut tape = None;
    let mut run =
        |kind: RunKind, sc: &Scenario, root: &Path| -> Result<Vec<RunResult>, ExperimentError> {
            k += 1;
            let kind = RunKind {
                tape: plan.tape_for(&reference, kind.seed, kind.sampler, &mut tape)?,
                ..kind
            };
            rt.block_on(runner::run_one(
                plan,
                &reference,
                &kind,
                sc,
                root,
                (k, n_runs),
            ))
        };
    let table2 = Scenario {
        name: TABLE2.into(),
        ..Scenario::default()
    };
    let mut results = Vec::new();
    for kind in table2_runs {
        results.extend(run(kind, &table2, &out.join("runs"))?);
    }
    let mut stress = Vec::new();
    if plan.args.stress {
        for sc in plan.stress_scenarios() {
            for &m in &plan.methods {
                // The stability table is made with the first reconstruction.
                stress.push(run(plan.stress_run(&sc, m), &sc, &out.join("stress"))?.swap_remove(0));
            }
        }
    }
    let versus = compare_renderers(plan)?;
    report::write_all(plan, &reference, &results, &stress, &versus)?;
    plots::write_all(plan, &reference, &results, &stress)?;
    Ok(results)
}

/// The reference of the plan's scene, rendered or found in the cache.
fn reference_of(plan: &Plan) -> Result<Reference, ExperimentError> {
    let reference = reference::ensure(
        &plan.worker_exe,
        &plan.base,
        &plan.base.package()?,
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
    Ok(reference)
}

/// `--replot`: the tables, charts and report again from `results.json` (and `renderers.json`, where
/// the renderer comparison was made), without running anything.
fn replot(plan: &Plan, reference: &Reference) -> Result<Vec<RunResult>, ExperimentError> {
    #[derive(serde::Deserialize)]
    struct Saved {
        table2: Vec<RunResult>,
        stress: Vec<RunResult>,
    }
    let out = &plan.args.out;
    let path = out.join("results.json");
    let saved: Saved =
        serde_json::from_slice(&std::fs::read(&path).map_err(|e| ExperimentError::io(&path, e))?)
            .map_err(|e| ExperimentError::Invalid(format!("{}: {e}", path.display())))?;
    let rpath = out.join("renderers.json");
    let versus: Vec<renderers::Comparison> = match std::fs::read(&rpath) {
        Ok(b) => serde_json::from_slice(&b)
            .map_err(|e| ExperimentError::Invalid(format!("{}: {e}", rpath.display())))?,
        Err(_) => Vec::new(),
    };
    report::write_all(plan, reference, &saved.table2, &saved.stress, &versus)?;
    plots::write_all(plan, reference, &saved.table2, &saved.stress)?;
    Ok(saved.table2)
}

/// `--versus-mitsuba`: the renderer alone against Mitsuba 3 at each of `--versus-spp`.
fn compare_renderers(plan: &Plan) -> Result<Vec<renderers::Comparison>, ExperimentError> {
    let Some(python) = &plan.args.versus_mitsuba else {
        return Ok(Vec::new());
    };
    let ladder = parse_list(&plan.args.versus_spp, "--versus-spp", |x| {
        x.parse::<u32>()
            .ok()
            .filter(|&v| v > 0)
            .ok_or_else(|| format!("'{x}' is not a sample count"))
    })?;
    renderers::compare(
        &plan.worker_exe,
        python,
        &plan.args.shared,
        &ladder,
        &plan.args.out,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{CommandFactory, Parser};

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: ExperimentArgs,
    }

    fn plan(flags: &[&str]) -> Result<Plan, ExperimentError> {
        let argv = ["experiment", "--out", "o"].iter().chain(flags);
        let args =
            Cli::try_parse_from(argv).map_err(|e| ExperimentError::Invalid(e.to_string()))?;
        // Any file stands in for the worker: nothing is started.
        let worker = std::env::current_exe().unwrap();
        Plan::new(args.args, worker, "experiment".into())
    }

    #[test]
    fn without_scene_flags_the_scene_is_the_experiments_base() {
        let p = plan(&[]).unwrap();
        assert_eq!(p.base.settings, Plan::scene_base());
        assert_eq!((p.base.settings.width, p.base.settings.height), (64, 48));
        assert_eq!(p.base.settings.frames, 0..24);
        assert_eq!((p.samplers, p.seeds), (vec![Sampler::OwenSobol], vec![0]));
        assert_eq!(p.base.reconstruction, Reconstruction::SpatioTemporal);
    }

    #[test]
    fn the_scene_flags_are_serves_with_the_experiments_meanings() {
        let p = plan(&[
            "--width=32",
            "--frames=3..7",
            "--camera-path=-1,0,3,0,0,0",
            "--seed=9",
            "--sampler=independent,owen-sobol,independent",
        ])
        .unwrap();
        let s = &p.base.settings;
        assert_eq!((s.width, s.height, s.frames.clone()), (32, 48, 3..7));
        assert_eq!(s.camera_path.len(), 1);
        // The first seed stands for the runs'; the sampler is each run's own.
        assert_eq!((s.seed, s.sampler), (9, Sampler::OwenSobol));
        assert_eq!(p.seeds, vec![9]);
        assert_eq!(p.samplers, vec![Sampler::Independent, Sampler::OwenSobol]);
        assert_eq!(plan(&["--seeds=4..6"]).unwrap().seeds, vec![4, 5, 6]);
        for (flags, says) in [
            (&["--seed=1", "--seeds=2"][..], "cannot be used with"),
            (
                &["--sampler=owen-sobol,sobol"],
                "unknown sampler 'sobol' (owen-sobol, independent)",
            ),
            (&["--fps=12"], "--fps is a flag of serve and run"),
            (&["--width=0"], "image size 0x48"),
            (&["--env=1,1"], "--env: "),
        ] {
            let e = plan(flags).unwrap_err().to_string();
            assert!(e.contains(says), "{flags:?}: {e}");
        }
    }

    /// The help states the experiment's defaults, not a run's, and lists every flag in its place.
    #[test]
    fn the_help_shows_the_experiments_flags_in_order() {
        let mut cmd = Cli::command();
        cmd.build();
        let visible: Vec<&str> = cmd
            .get_arguments()
            .filter(|a| !a.is_hide_set() && a.get_id() != "help")
            .map(|a| a.get_id().as_str())
            .collect();
        let mut sorted = visible.clone();
        sorted.sort_by_key(|id| HELP_ORDER.iter().position(|o| o == id));
        assert_eq!(sorted, HELP_ORDER, "a flag is missing from HELP_ORDER");
        let help = cmd.render_long_help().to_string();
        for default in [
            "[default: builtin:cornell]",
            "[default: 0..24]",
            "[default: 64]",
            "[default: 48]",
            "Maximum path segments [default: 8]",
            "[default: owen-sobol]",
        ] {
            assert!(help.contains(default), "{default} is not in\n{help}");
        }
        assert!(!help.contains("--fps") && !help.contains("320"), "{help}");
        let at = |flag: &str| help.find(&format!("--{flag} <")).unwrap();
        assert!(at("height") < at("camera-path") && at("yfov") < at("max-depth"));
        assert!(at("reference-spp") < at("seed") && at("seed") < at("seeds"));
        assert!(at("lost-work") < at("sampler") && at("sampler") < at("reconstruction"));
    }
}
