//! The window: a live run (through [`Live`]) or a finished one (through [`Files`]), one frame on
//! screen at a time, refreshed while the run refines it.
//!
//! Each pass of the UI: take what the network and file threads delivered, apply keys and playback,
//! ask for what the screen now needs (the frame shown, at the size shown; with a reference, the
//! RMSE sweep), then lay out toolbar, timeline, panels and image. Nothing here waits on I/O.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant, SystemTime};

use eframe::egui::{
    self, Color32, ColorImage, Key, Pos2, Rect, RichText, Sense, TextureHandle, TextureOptions,
    Vec2, pos2, vec2,
};
use egui_plot::{Bar, BarChart, Line, Plot, PlotPoints, VLine};
use gridlight_proto::v1;

use crate::files::{Files, Job, Loaded};
use crate::frame::{decode, request_size, rmse};
use crate::live::{Connection, Event, Live};
use crate::outputs::{Frame, Outputs, Reference};
use crate::view::{self, SppScale, Timeline, Tonemap};

/// What the image shows.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ViewMode {
    #[default]
    Colour,
    /// Samples per pixel as a heatmap with a legend.
    Spp,
    /// Pixels with no sample of their own (filled from neighbours) in orange.
    Mask,
    /// |render − reference| as a heatmap.
    Error,
}

impl ViewMode {
    pub const ALL: [ViewMode; 4] = [
        ViewMode::Colour,
        ViewMode::Spp,
        ViewMode::Mask,
        ViewMode::Error,
    ];

    pub fn label(self) -> &'static str {
        match self {
            ViewMode::Colour => "colour",
            ViewMode::Spp => "spp",
            ViewMode::Mask => "mask",
            ViewMode::Error => "error",
        }
    }

    pub fn parse(s: &str) -> Option<ViewMode> {
        ViewMode::ALL.into_iter().find(|v| v.label() == s)
    }
}

/// How the window was started.
#[derive(Debug)]
pub enum Start {
    Live {
        live: Live,
        /// Where the run writes its outputs: shown once they are complete.
        then_open: Option<PathBuf>,
    },
    Outputs(Outputs),
}

#[derive(Debug)]
pub struct Options {
    pub frame: Option<u32>,
    pub screenshot: Option<PathBuf>,
    pub reference: Option<Reference>,
    pub view: ViewMode,
    /// Set to non-zero when a `--screenshot` run fails; `main` exits with it.
    pub exit_code: Arc<AtomicI32>,
}

/// One frame as last received, ready for display.
#[derive(Clone, Debug)]
struct Shown {
    frame: u32,
    w: usize,
    h: usize,
    /// Linear radiance, empty pixels filled (live) or reconstructed (outputs).
    rgb: Vec<[f32; 3]>,
    spp: Vec<f32>,
    /// Pixels without a sample of their own.
    empty: Vec<bool>,
    /// At the run's full size (its histogram and RMSE are the run's).
    full: bool,
    /// The size asked for it: a preview of a paper-sized run comes back smaller than asked.
    asked: (u32, u32),
    received: Instant,
    /// Changes whenever a new version arrives, so the texture knows to rebuild.
    version: u64,
}

impl Shown {
    fn from_frame(frame: u32, f: &Frame, version: u64) -> Shown {
        Shown {
            frame,
            w: f.width as usize,
            h: f.height as usize,
            rgb: f.rgb.clone(),
            spp: f.spp.clone(),
            empty: f.reconstructed.clone(),
            full: true,
            asked: (f.width, f.height),
            received: Instant::now(),
            version,
        }
    }

    fn mean_spp(&self) -> f64 {
        self.spp.iter().map(|&s| s as f64).sum::<f64>() / self.spp.len().max(1) as f64
    }
}

/// The run's shape and figures, from the monitor's progress or a finished run's summary.
#[derive(Clone, Debug, Default)]
struct RunInfo {
    method: String,
    faults: String,
    width: u32,
    height: u32,
    first_frame: u32,
    frames: u32,
    fps: f32,
    elapsed_s: f64,
    deadline_s: f64,
    time_left_s: f64,
    passes: u64,
    spp_per_pass: u32,
    accepted: u64,
    rejected: u64,
    lost: u64,
    frame_mean_spp: Vec<f64>,
    workers: Vec<v1::WorkerStatus>,
    finished: bool,
}

impl RunInfo {
    fn from_progress(p: &v1::ProgressUpdate) -> RunInfo {
        RunInfo {
            method: p.method.clone(),
            faults: p.faults.clone(),
            width: p.width,
            height: p.height,
            first_frame: p.first_frame,
            frames: p.frames,
            fps: p.fps,
            elapsed_s: p.elapsed_s,
            deadline_s: p.deadline_s,
            time_left_s: p.time_left_s,
            passes: p.passes,
            spp_per_pass: p.spp_per_pass,
            accepted: p.samples_accepted,
            rejected: p.samples_rejected,
            lost: p.samples_lost,
            frame_mean_spp: p.frame_mean_spp.clone(),
            workers: p.workers.clone(),
            finished: p.finished,
        }
    }

    fn from_outputs(o: &Outputs) -> RunInfo {
        let s = &o.summary;
        RunInfo {
            method: s.method.clone(),
            faults: s.faults.clone(),
            width: s.width,
            height: s.height,
            first_frame: s.first_frame,
            frames: s.frames,
            fps: s.fps,
            elapsed_s: s.deadline_s,
            deadline_s: s.deadline_s,
            time_left_s: 0.0,
            passes: s.passes,
            spp_per_pass: 0,
            accepted: s.samples_accepted,
            rejected: s.samples_rejected,
            lost: s.samples_lost,
            frame_mean_spp: s.frame_mean_spp.clone(),
            workers: Vec::new(),
            finished: true,
        }
    }
}

enum Source {
    Live {
        live: Live,
        conn: Connection,
        then_open: Option<PathBuf>,
        /// The frame request in flight: (frame, for the RMSE sweep, sent at, size asked).
        in_flight: Option<(u32, bool, Instant, (u32, u32))>,
        /// The frame the user asked to see at full resolution (key R or the button): fetched whole,
        /// not as a preview, and not refreshed while it stays on screen.
        full_wanted: Option<(u32, Instant)>,
        /// When the run was first seen finished: frames fetched before it are fetched once more.
        finished_at: Option<Instant>,
        sweep_next: u32,
        last_outputs_check: Instant,
    },
    Outputs {
        outputs: Outputs,
        asked: HashSet<u32>,
    },
}

/// Identity of what the texture holds.
#[derive(Clone, Copy, Debug, PartialEq)]
struct TexKey {
    frame: u32,
    version: u64,
    view: ViewMode,
    ab: bool,
    ev: f32,
    tonemap: Tonemap,
    has_reference: bool,
}

enum Shot {
    Off,
    /// Waiting for frame `frame` to be on screen (`painted` passes so far).
    Waiting {
        path: PathBuf,
        frame: Option<u32>,
        painted: u32,
        since: Instant,
    },
    Taken {
        path: PathBuf,
        rx: mpsc::Receiver<Arc<ColorImage>>,
        meta: serde_json::Value,
    },
    Done,
}

/// How long a `--screenshot` may wait for its frame before giving up with an error.
const SHOT_PATIENCE: Duration = Duration::from_secs(120);
/// How often a live frame on screen is fetched again while the run refines it.
const REFRESH: Duration = Duration::from_millis(400);

pub struct ViewerApp {
    source: Source,
    files: Files,
    reference: Option<Reference>,
    run: Option<RunInfo>,
    timeline: Option<Timeline>,
    start_frame: Option<u32>,
    cache: HashMap<u32, Shown>,
    refs: HashMap<u32, Result<Arc<Frame>, String>>,
    refs_asked: HashSet<u32>,
    rmse: HashMap<u32, f64>,
    versions: u64,
    view: ViewMode,
    ab: bool,
    ev: f32,
    tonemap: Tonemap,
    zoom: f32,
    pan: Vec2,
    /// The image's area last pass (points), for request sizes.
    view_size: Vec2,
    texture: Option<(TextureHandle, TexKey)>,
    /// What the legend says about the texture's pixels.
    note: Option<String>,
    /// The image as drawn last pass (points), for the screenshot's metadata.
    image_rect: Option<Rect>,
    error: Option<String>,
    shot: Shot,
    exit_code: Arc<AtomicI32>,
    started: SystemTime,
}

impl std::fmt::Debug for ViewerApp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ViewerApp").finish_non_exhaustive()
    }
}

impl ViewerApp {
    pub fn new(ctx: &egui::Context, start: Start, opts: Options) -> std::io::Result<ViewerApp> {
        let wake = {
            let ctx = ctx.clone();
            move || ctx.request_repaint()
        };
        let (source, files, run) = match start {
            Start::Live { live, then_open } => (
                Source::Live {
                    live,
                    conn: Connection::Connecting,
                    then_open,
                    in_flight: None,
                    full_wanted: None,
                    finished_at: None,
                    sweep_next: 0,
                    last_outputs_check: Instant::now(),
                },
                Files::spawn(None, opts.reference.clone(), wake)?,
                None,
            ),
            Start::Outputs(o) => {
                let run = RunInfo::from_outputs(&o);
                (
                    Source::Outputs {
                        outputs: o.clone(),
                        asked: HashSet::new(),
                    },
                    Files::spawn(Some(o), opts.reference.clone(), wake)?,
                    Some(run),
                )
            }
        };
        let mut app = ViewerApp {
            source,
            files,
            reference: opts.reference,
            run: None,
            timeline: None,
            start_frame: opts.frame,
            cache: HashMap::new(),
            refs: HashMap::new(),
            refs_asked: HashSet::new(),
            rmse: HashMap::new(),
            versions: 0,
            view: opts.view,
            ab: false,
            ev: 0.0,
            tonemap: Tonemap::Aces,
            zoom: 1.0,
            pan: Vec2::ZERO,
            view_size: vec2(640.0, 480.0),
            texture: None,
            note: None,
            image_rect: None,
            error: None,
            shot: match opts.screenshot {
                Some(path) => Shot::Waiting {
                    path,
                    frame: opts.frame,
                    painted: 0,
                    since: Instant::now(),
                },
                None => Shot::Off,
            },
            exit_code: opts.exit_code,
            started: SystemTime::now(),
        };
        if let Some(r) = run {
            app.set_run(r);
        }
        Ok(app)
    }

    /// Takes the run's shape; the timeline is made (or remade) when the shape is new.
    fn set_run(&mut self, r: RunInfo) {
        let same = self.run.as_ref().is_some_and(|o| {
            (o.first_frame, o.frames, o.width, o.height)
                == (r.first_frame, r.frames, r.width, r.height)
        });
        if !same {
            let mut t = Timeline::new(r.first_frame, r.frames, r.fps);
            t.seek(
                self.timeline
                    .as_ref()
                    .map(|t| t.frame())
                    .or(self.start_frame)
                    .unwrap_or(r.first_frame),
            );
            if let Some(f) = self.start_frame
                && !(r.first_frame..r.first_frame + r.frames).contains(&f)
            {
                self.fail(format!(
                    "--frame {f} is outside the run's frames {}..{}",
                    r.first_frame,
                    r.first_frame + r.frames
                ));
            }
            self.timeline = Some(t);
            self.cache.clear();
        }
        self.run = Some(r);
    }

    /// An error the window shows; a pending screenshot fails with it.
    fn fail(&mut self, e: String) {
        if let Shot::Waiting { .. } = self.shot {
            eprintln!("gridlight-viewer: {e}");
            self.exit_code.store(1, Ordering::SeqCst);
            self.shot = Shot::Done;
        }
        self.error = Some(e);
    }

    fn next_version(&mut self) -> u64 {
        self.versions += 1;
        self.versions
    }

    /// Everything the background threads delivered since the last pass.
    fn take_deliveries(&mut self) {
        let mut events = Vec::new();
        if let Source::Live { live, .. } = &mut self.source {
            while let Some(e) = live.poll() {
                events.push(e);
            }
        }
        for e in events {
            self.on_live(e);
        }
        while let Some(l) = self.files.poll() {
            match l {
                Loaded::Output(f, Ok(frame)) => {
                    let v = self.next_version();
                    self.cache.insert(f, Shown::from_frame(f, &frame, v));
                    if let Some(r) = self.reference_of(f)
                        && let Some(e) = rmse(&frame.rgb, &r.rgb)
                    {
                        self.rmse.insert(f, e);
                    }
                }
                Loaded::Output(f, Err(e)) => self.fail(format!("frame {f}: {e}")),
                Loaded::Reference(f, r) => {
                    if let Err(e) = &r {
                        self.error = Some(format!("reference: {e}"));
                    }
                    self.refs.insert(f, r);
                }
                Loaded::Rmse(f, Some(e)) => {
                    self.rmse.insert(f, e);
                }
                Loaded::Rmse(_, None) => {}
            }
        }
    }

    fn on_live(&mut self, e: Event) {
        match e {
            Event::Connection(c) => {
                if c == Connection::Unauthenticated {
                    self.fail(
                        "the master refused the token (--token-file or GRIDLIGHT_TOKEN)".into(),
                    );
                }
                if let Source::Live {
                    conn, in_flight, ..
                } = &mut self.source
                {
                    *conn = c;
                    *in_flight = None;
                }
            }
            Event::Progress(p) => {
                let r = RunInfo::from_progress(&p);
                if let Source::Live { finished_at, .. } = &mut self.source
                    && r.finished
                    && finished_at.is_none()
                {
                    *finished_at = Some(Instant::now());
                }
                self.set_run(r);
            }
            Event::Frame(f) => {
                let (sweep, asked) = match &mut self.source {
                    Source::Live { in_flight, .. } => match in_flight.take() {
                        Some((n, sweep, _, asked)) if n == f.frame => (sweep, Some(asked)),
                        _ => (false, None),
                    },
                    Source::Outputs { .. } => (false, None),
                };
                let d = match decode(&f) {
                    Ok(d) => d,
                    Err(e) => {
                        self.error = Some(e);
                        return;
                    }
                };
                let crate::frame::Pixels::Linear(mut rgb) = d.pixels else {
                    self.error = Some("the master sent display pixels; linear were asked".into());
                    return;
                };
                let (w, h) = (d.width as usize, d.height as usize);
                let empty: Vec<bool> = d.spp.iter().map(|&s| s <= 0.0).collect();
                let full = self
                    .run
                    .as_ref()
                    .is_some_and(|r| (r.width, r.height) == (d.width, d.height));
                if full && let Some(r) = self.reference_of(d.frame) {
                    // Against the samples alone: filled pixels are the viewer's, not the run's.
                    if let Some(e) = rmse(&rgb, &r.rgb) {
                        self.rmse.insert(d.frame, e);
                    }
                }
                if sweep {
                    return;
                }
                view::fill_empty(w, h, &mut rgb, &empty);
                let version = self.next_version();
                self.cache.insert(
                    d.frame,
                    Shown {
                        frame: d.frame,
                        w,
                        h,
                        rgb,
                        spp: d.spp,
                        empty,
                        full,
                        asked: asked.unwrap_or((w as u32, h as u32)),
                        received: Instant::now(),
                        version,
                    },
                );
            }
        }
    }

    fn reference_of(&mut self, f: u32) -> Option<Arc<Frame>> {
        self.reference.as_ref()?;
        match self.refs.get(&f) {
            Some(Ok(r)) => Some(r.clone()),
            Some(Err(_)) => None,
            None => {
                if !self.refs_asked.contains(&f) && self.files.ask(Job::Reference(f)) {
                    self.refs_asked.insert(f);
                }
                None
            }
        }
    }

    /// Asks for the frame on screen when it is missing, stale or at the wrong size; then for the
    /// next frame of the RMSE sweep.
    fn ask_for_frames(&mut self, ppp: f32) {
        let (Some(run), Some(t)) = (&self.run, &self.timeline) else {
            return;
        };
        let f = t.frame();
        let (run_w, run_h, first, frames) = (run.width, run.height, run.first_frame, run.frames);
        let fitted = fit(self.view_size, run_w as f32 / run_h as f32) * self.zoom * ppp;
        let (rw, rh) = request_size((run_w, run_h), (fitted.x, fitted.y));
        let cached = self.cache.get(&f).map(|c| (c.asked, c.full, c.received));
        let has_reference = self.reference.is_some();
        if has_reference {
            let _ = self.reference_of(f);
        }
        match &mut self.source {
            Source::Outputs { asked, .. } => {
                if cached.is_none() && !asked.contains(&f) && self.files.ask(Job::Output(f)) {
                    asked.insert(f);
                }
            }
            Source::Live {
                live,
                conn,
                in_flight,
                finished_at,
                sweep_next,
                full_wanted,
                ..
            } => {
                if *conn != Connection::Connected {
                    return;
                }
                if full_wanted.is_some_and(|(w, _)| w != f) {
                    *full_wanted = None;
                }
                if let Some((_, _, at, _)) = in_flight {
                    if at.elapsed() < Duration::from_secs(10) {
                        return;
                    }
                    *in_flight = None;
                }
                let whole = full_wanted.map(|(_, asked_at)| asked_at);
                let (rw, rh) = if whole.is_some() {
                    (run_w, run_h)
                } else {
                    (rw, rh)
                };
                let stale = match cached {
                    None => true,
                    Some((asked, full, at)) => {
                        if let (Some(asked_at), true) = (whole, full) {
                            // Asked for whole: kept as it came until asked again.
                            at < asked_at || finished_at.is_some_and(|fin| at < fin)
                        } else {
                            asked != (rw, rh)
                                || match finished_at {
                                    Some(fin) => at < *fin,
                                    None => at.elapsed() > REFRESH,
                                }
                        }
                    }
                };
                let ask = |frame: u32, width: u32, height: u32, preview: bool| v1::FrameRequest {
                    frame,
                    width,
                    height,
                    format: v1::FrameFormat::RgbF16 as i32,
                    ev: 0.0,
                    preview,
                };
                if stale {
                    if live.request(ask(f, rw, rh, whole.is_none())) {
                        *in_flight = Some((f, false, Instant::now(), (rw, rh)));
                    }
                } else if has_reference && finished_at.is_none() {
                    // Full size: the RMSE of a box-filtered frame would hide the noise it measures.
                    let n = first + *sweep_next % frames.max(1);
                    *sweep_next = (*sweep_next + 1) % frames.max(1);
                    if live.request(ask(n, 0, 0, false)) {
                        *in_flight = Some((n, true, Instant::now(), (run_w, run_h)));
                    }
                }
            }
        }
    }

    /// A live run whose outputs folder is known switches to the finished outputs once they are complete.
    fn maybe_open_outputs(&mut self, ctx: &egui::Context) {
        let Source::Live {
            then_open: Some(dir),
            finished_at: Some(_),
            last_outputs_check,
            ..
        } = &mut self.source
        else {
            return;
        };
        if last_outputs_check.elapsed() < Duration::from_millis(300) {
            return;
        }
        *last_outputs_check = Instant::now();
        let fresh = std::fs::metadata(dir.join("summary.json"))
            .and_then(|m| m.modified())
            .is_ok_and(|t| t >= self.started);
        if !fresh {
            return;
        }
        let Ok(o) = Outputs::open(dir) else { return };
        let wake = {
            let ctx = ctx.clone();
            move || ctx.request_repaint()
        };
        match Files::spawn(Some(o.clone()), self.reference.clone(), wake) {
            Ok(files) => {
                self.files = files;
                self.refs_asked.clear();
                self.refs.clear();
                self.source = Source::Outputs {
                    outputs: o.clone(),
                    asked: HashSet::new(),
                };
                // No run yet: set_run remakes the timeline (keeping the frame shown) and clears the cache.
                self.run = None;
                self.set_run(RunInfo::from_outputs(&o));
            }
            Err(e) => self.error = Some(format!("cannot read the outputs: {e}")),
        }
    }

    fn keys(&mut self, ctx: &egui::Context) {
        if ctx.egui_wants_keyboard_input() {
            return;
        }
        if ctx.input(|i| i.key_pressed(Key::R)) {
            self.ask_full_resolution();
        }
        let Some(t) = &mut self.timeline else { return };
        ctx.input(|i| {
            if i.key_pressed(Key::ArrowRight) {
                t.step(1);
            }
            if i.key_pressed(Key::ArrowLeft) {
                t.step(-1);
            }
            if i.key_pressed(Key::Home) {
                t.seek(t.first);
            }
            if i.key_pressed(Key::End) {
                t.seek(t.first + t.frames - 1);
            }
            if i.key_pressed(Key::Space) {
                t.playing = !t.playing;
            }
            if i.key_pressed(Key::B) {
                self.ab = !self.ab;
            }
            if i.key_pressed(Key::F) {
                self.zoom = 1.0;
                self.pan = Vec2::ZERO;
            }
            for (k, v) in [Key::Num1, Key::Num2, Key::Num3, Key::Num4]
                .into_iter()
                .zip(ViewMode::ALL)
            {
                if i.key_pressed(k) {
                    self.view = v;
                }
            }
        });
    }

    /// The shown frame's reference at the shown size, or why there is none.
    fn reference_at(&mut self, s: &Shown) -> Result<Vec<[f32; 3]>, String> {
        if self.reference.is_none() {
            return Err("no --reference given".into());
        }
        let r = match self.refs.get(&s.frame) {
            Some(Ok(r)) => r.clone(),
            Some(Err(e)) => return Err(e.clone()),
            None => {
                let _ = self.reference_of(s.frame);
                return Err("loading the reference…".into());
            }
        };
        let (rw, rh) = (r.width as usize, r.height as usize);
        if (rw, rh) == (s.w, s.h) {
            return Ok(r.rgb.clone());
        }
        let run = self
            .run
            .as_ref()
            .map(|r| (r.width as usize, r.height as usize));
        if Some((rw, rh)) != run {
            return Err(format!(
                "the reference is {rw}x{rh}, the run {}x{}",
                run.map_or(0, |r| r.0),
                run.map_or(0, |r| r.1)
            ));
        }
        Ok(view::box_down(&r.rgb, rw, rh, s.w, s.h))
    }

    /// The shown frame as display pixels for the current view, plus a note for the legend.
    fn pixels(&mut self, s: &Shown) -> (Vec<[u8; 4]>, Option<String>) {
        let tm = |c: [f32; 3], ev: f32, op: Tonemap| {
            let [r, g, b] = view::tonemap(c, ev, op);
            [r, g, b, 255]
        };
        let (ev, op) = (self.ev, self.tonemap);
        let colour = |rgb: &[[f32; 3]]| rgb.iter().map(|&c| tm(c, ev, op)).collect::<Vec<_>>();
        match self.view {
            ViewMode::Colour if self.ab => match self.reference_at(s) {
                Ok(r) => (colour(&r), Some("B: the reference".into())),
                Err(e) => (colour(&s.rgb), Some(e)),
            },
            ViewMode::Colour => (colour(&s.rgb), None),
            ViewMode::Spp => {
                let scale = SppScale::fit(&s.spp);
                (
                    s.spp
                        .iter()
                        .map(|&v| {
                            let [r, g, b] = scale.colour(v);
                            [r, g, b, 255]
                        })
                        .collect(),
                    None,
                )
            }
            ViewMode::Mask => (
                s.rgb
                    .iter()
                    .zip(&s.empty)
                    .map(|(&c, &e)| {
                        if e {
                            [255, 140, 0, 255]
                        } else {
                            let [r, g, b, a] = tm(c, ev, op);
                            [r / 3, g / 3, b / 3, a]
                        }
                    })
                    .collect(),
                Some(format!(
                    "{:.1} % of pixels have no sample of their own",
                    100.0 * s.empty.iter().filter(|&&e| e).count() as f64 / s.empty.len() as f64
                )),
            ),
            ViewMode::Error => match self.reference_at(s) {
                Ok(r) => {
                    let err = crate::frame::abs_error(&s.rgb, &r).unwrap_or_default();
                    let max = percentile(&err, 0.99).max(1e-6);
                    (
                        err.iter()
                            .map(|&e| {
                                let [r, g, b] = view::heat(e / max);
                                [r, g, b, 255]
                            })
                            .collect(),
                        Some(format!(
                            "|error|: black 0 → yellow {max:.3} (99th percentile)"
                        )),
                    )
                }
                Err(e) => (colour(&s.rgb), Some(e)),
            },
        }
    }

    fn toolbar(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            for (i, v) in ViewMode::ALL.into_iter().enumerate() {
                ui.selectable_value(&mut self.view, v, v.label())
                    .on_hover_text(format!("key {}", i + 1));
            }
            ui.separator();
            ui.add_enabled_ui(self.reference.is_some(), |ui| {
                ui.toggle_value(&mut self.ab, "A/B")
                    .on_hover_text("key B: the reference in place of the render")
                    .on_disabled_hover_text("needs --reference");
            });
            ui.separator();
            ui.add(
                egui::Slider::new(&mut self.ev, -10.0..=10.0)
                    .step_by(0.25)
                    .text("EV"),
            );
            egui::ComboBox::from_id_salt("tonemap")
                .selected_text(match self.tonemap {
                    Tonemap::Clamp => "clamp",
                    Tonemap::Aces => "ACES",
                })
                .show_ui(ui, |ui| {
                    ui.selectable_value(&mut self.tonemap, Tonemap::Clamp, "clamp");
                    ui.selectable_value(&mut self.tonemap, Tonemap::Aces, "ACES");
                });
            ui.separator();
            ui.label(format!("zoom {:.0} %", self.zoom * 100.0));
            if ui
                .button("fit")
                .on_hover_text("key F, or double-click")
                .clicked()
            {
                self.zoom = 1.0;
                self.pan = Vec2::ZERO;
            }
            if let Source::Live { full_wanted, .. } = &self.source {
                let shown = self
                    .timeline
                    .as_ref()
                    .and_then(|t| self.cache.get(&t.frame()));
                let label = match (full_wanted, shown) {
                    (Some((_, at)), Some(c)) if c.full && c.received >= *at => "full resolution ✓",
                    (Some(_), _) => "full resolution…",
                    _ => "full resolution",
                };
                if ui
                    .button(label)
                    .on_hover_text(
                        "key R: fetch this frame whole, every pixel (a paper-sized run shows \
                         previews read from a subset of its pixels; this takes seconds there)",
                    )
                    .clicked()
                {
                    self.ask_full_resolution();
                }
            }
        });
    }

    /// The frame on screen, fetched whole once more and kept until the frame changes.
    fn ask_full_resolution(&mut self) {
        let Some(f) = self.timeline.as_ref().map(|t| t.frame()) else {
            return;
        };
        if let Source::Live { full_wanted, .. } = &mut self.source {
            // What is on screen stays there until the whole frame arrives.
            *full_wanted = Some((f, Instant::now()));
        }
    }

    fn timeline_ui(&mut self, ui: &mut egui::Ui) {
        let (Some(t), Some(run)) = (&mut self.timeline, &self.run) else {
            ui.label("waiting for the run's shape…");
            return;
        };
        ui.horizontal(|ui| {
            if ui
                .button(if t.playing { "pause" } else { "play" })
                .on_hover_text("space")
                .clicked()
            {
                t.playing = !t.playing;
            }
            ui.checkbox(&mut t.looping, "loop");
            ui.label(format!(
                "frame {} ({} of {}) · {} fps",
                t.frame(),
                t.current + 1,
                t.frames,
                t.fps
            ));
            if let Some(s) = self.cache.get(&t.frame()) {
                ui.label(format!(
                    "· {:.2} mean spp{}",
                    s.mean_spp(),
                    if s.full { "" } else { " (at display size)" }
                ));
            }
        });
        // The scrubber: one cell per frame coloured by its mean spp, the playhead on top.
        let (rect, resp) =
            ui.allocate_exact_size(vec2(ui.available_width(), 28.0), Sense::click_and_drag());
        let strip = Timeline::density_strip(&run.frame_mean_spp);
        let painter = ui.painter_at(rect);
        let n = t.frames as usize;
        let cell = rect.width() / n as f32;
        for i in 0..n {
            let c = strip.get(i).copied().unwrap_or([40, 40, 40]);
            let r = Rect::from_min_size(
                pos2(rect.left() + i as f32 * cell, rect.top()),
                vec2(cell.max(1.0), rect.height()),
            );
            painter.rect_filled(r, 0.0, Color32::from_rgb(c[0], c[1], c[2]));
        }
        let x = rect.left() + (t.current as f32 + 0.5) * cell;
        painter.line_segment(
            [pos2(x, rect.top()), pos2(x, rect.bottom())],
            egui::Stroke::new(2.0, Color32::WHITE),
        );
        if let Some(p) = resp.interact_pointer_pos()
            && (resp.dragged() || resp.clicked())
        {
            let i = ((p.x - rect.left()) / cell)
                .floor()
                .clamp(0.0, n as f32 - 1.0) as u32;
            t.seek(t.first + i);
        }
        resp.on_hover_text("drag to scrub · ←/→ step · colour: the frame's mean spp");
    }

    fn status_ui(&mut self, ui: &mut egui::Ui) {
        ui.heading("Run");
        match &self.source {
            Source::Live { conn, .. } => {
                let over = self.run.as_ref().is_some_and(|r| r.finished);
                let (text, colour) = match conn {
                    Connection::Lost(_) if over => (
                        "the run is over and its master has gone: frames as last fetched"
                            .to_string(),
                        Color32::LIGHT_BLUE,
                    ),
                    Connection::Connecting => ("connecting…".to_string(), Color32::YELLOW),
                    Connection::Connected => ("connected".to_string(), Color32::LIGHT_GREEN),
                    Connection::Lost(e) => (
                        format!("connection lost: {e} — reconnecting"),
                        Color32::LIGHT_RED,
                    ),
                    Connection::Unauthenticated => (
                        "the master refused the token".to_string(),
                        Color32::LIGHT_RED,
                    ),
                };
                ui.label(RichText::new(text).color(colour));
            }
            Source::Outputs { outputs, .. } => {
                ui.label(format!("finished outputs in {}", outputs.dir.display()));
            }
        }
        let Some(r) = &self.run else { return };
        let total = (r.accepted + r.rejected + r.lost).max(1) as f64;
        let pct = |v: u64| 100.0 * v as f64 / total;
        egui::Grid::new("status").num_columns(2).show(ui, |ui| {
            let mut row = |k: &str, v: String| {
                ui.label(k);
                ui.label(v);
                ui.end_row();
            };
            row("method", format!("{} · faults {}", r.method, r.faults));
            row(
                "volume",
                format!("{}×{} × {} frames", r.width, r.height, r.frames),
            );
            if r.finished {
                row("time", format!("finished ({:.1} s deadline)", r.deadline_s));
            } else {
                row(
                    "time left",
                    format!(
                        "{:.1} s of {:.1} s ({:.1} s elapsed)",
                        r.time_left_s.max(0.0),
                        r.deadline_s,
                        r.elapsed_s
                    ),
                );
            }
            row(
                "passes",
                if r.spp_per_pass > 0 {
                    format!("{} ({} spp each)", r.passes, r.spp_per_pass)
                } else {
                    r.passes.to_string()
                },
            );
            row(
                "accepted",
                format!("{} ({:.1} %)", r.accepted, pct(r.accepted)),
            );
            row(
                "rejected",
                format!("{} ({:.1} %)", r.rejected, pct(r.rejected)),
            );
            row("lost", format!("{} ({:.1} %)", r.lost, pct(r.lost)));
        });
        if let Some(e) = &self.error {
            ui.label(RichText::new(e).color(Color32::LIGHT_RED));
        }
    }

    fn workers_ui(&self, ui: &mut egui::Ui) {
        ui.heading("Workers");
        let Some(r) = &self.run else { return };
        if r.workers.is_empty() {
            ui.label(if matches!(self.source, Source::Live { .. }) {
                "none connected"
            } else {
                "(a finished run has no live workers)"
            });
            return;
        }
        egui::ScrollArea::vertical()
            .id_salt("workers")
            .max_height(140.0)
            .show(ui, |ui| {
                egui::Grid::new("workers").striped(true).show(ui, |ui| {
                    for h in ["name", "adapter", "M samples/s", "last seen", "jobs"] {
                        ui.label(RichText::new(h).strong());
                    }
                    ui.end_row();
                    let mut ws: Vec<&v1::WorkerStatus> = r.workers.iter().collect();
                    ws.sort_by(|a, b| a.name.cmp(&b.name).then(a.id.cmp(&b.id)));
                    for w in ws {
                        ui.label(&w.name);
                        ui.label(&w.adapter);
                        ui.label(format!("{:.2}", w.rate / 1e6));
                        ui.label(format!("{:.1} s ago", w.last_seen_s_ago));
                        ui.label(w.jobs_done.to_string());
                        ui.end_row();
                    }
                });
            });
    }

    fn plots_ui(&self, ui: &mut egui::Ui) {
        let (Some(r), Some(t)) = (&self.run, &self.timeline) else {
            return;
        };
        let current = t.frame() as f64;
        if self.reference.is_some() {
            ui.heading("RMSE per frame");
            let mut pts: Vec<[f64; 2]> = self.rmse.iter().map(|(&f, &e)| [f as f64, e]).collect();
            pts.sort_by(|a, b| a[0].total_cmp(&b[0]));
            let mean = if pts.is_empty() {
                f64::NAN
            } else {
                pts.iter().map(|p| p[1]).sum::<f64>() / pts.len() as f64
            };
            ui.label(format!(
                "{} of {} frames measured · mean {mean:.5}",
                pts.len(),
                r.frames
            ));
            Plot::new("rmse")
                .height(150.0)
                .allow_scroll(false)
                .x_axis_label("frame")
                .y_axis_label("RMSE")
                .include_y(0.0)
                .show(ui, |p| {
                    p.line(Line::new("RMSE", PlotPoints::from(pts)));
                    p.vline(VLine::new("shown", current));
                });
        } else {
            ui.heading("Mean spp per frame");
            ui.label("(RMSE needs --reference)");
            let pts: Vec<[f64; 2]> = r
                .frame_mean_spp
                .iter()
                .enumerate()
                .map(|(i, &s)| [(r.first_frame + i as u32) as f64, s])
                .collect();
            Plot::new("spp")
                .height(150.0)
                .allow_scroll(false)
                .x_axis_label("frame")
                .y_axis_label("mean spp")
                .include_y(0.0)
                .show(ui, |p| {
                    p.line(Line::new("mean spp", PlotPoints::from(pts)));
                    p.vline(VLine::new("shown", current));
                });
        }
        ui.heading("Pixels per spp (this frame)");
        if let Some(s) = self.cache.get(&t.frame()) {
            let h = view::spp_histogram(&s.spp);
            ui.label(if s.full {
                format!("{}×{}", s.w, s.h)
            } else {
                format!("at display size {}×{} (box-filtered spp)", s.w, s.h)
            });
            let bars: Vec<Bar> = h
                .iter()
                .enumerate()
                .map(|(spp, &n)| Bar::new(spp as f64, n as f64).width(0.9))
                .collect();
            Plot::new("histogram")
                .height(150.0)
                .allow_scroll(false)
                .x_axis_label("spp")
                .y_axis_label("pixels")
                .show(ui, |p| p.bar_chart(BarChart::new("pixels", bars)));
        }
    }

    fn image_ui(&mut self, ui: &mut egui::Ui) {
        let area = ui.available_rect_before_wrap();
        self.view_size = area.size();
        let resp = ui.allocate_rect(area, Sense::click_and_drag());
        let Some(f) = self.timeline.as_ref().map(|t| t.frame()) else {
            ui.painter().text(
                area.center(),
                egui::Align2::CENTER_CENTER,
                "waiting for the master…",
                egui::FontId::proportional(18.0),
                Color32::GRAY,
            );
            return;
        };
        let Some(s) = self.cache.get(&f).cloned() else {
            ui.painter().text(
                area.center(),
                egui::Align2::CENTER_CENTER,
                format!("loading frame {f}…"),
                egui::FontId::proportional(18.0),
                Color32::GRAY,
            );
            self.image_rect = None;
            return;
        };
        let key = TexKey {
            frame: f,
            version: s.version,
            view: self.view,
            ab: self.ab,
            ev: self.ev,
            tonemap: self.tonemap,
            has_reference: self.refs.get(&f).is_some_and(|r| r.is_ok()),
        };
        if self.texture.as_ref().is_none_or(|(_, k)| *k != key) {
            let (px, note) = self.pixels(&s);
            self.note = note;
            let bytes: Vec<u8> = px.into_iter().flatten().collect();
            let img = ColorImage::from_rgba_unmultiplied([s.w, s.h], &bytes);
            match &mut self.texture {
                Some((t, k)) => {
                    t.set(img, TextureOptions::NEAREST);
                    *k = key;
                }
                None => {
                    let t = ui.ctx().load_texture("frame", img, TextureOptions::NEAREST);
                    self.texture = Some((t, key));
                }
            }
            if let Shot::Waiting { painted, .. } = &mut self.shot {
                *painted = 0;
            }
        }
        // Zoom about the pointer, pan by dragging, double-click to fit.
        let aspect = s.w as f32 / s.h as f32;
        if resp.hovered() {
            let scroll = ui.input(|i| i.smooth_scroll_delta.y);
            if scroll != 0.0
                && let Some(p) = resp.hover_pos()
            {
                let z = (self.zoom * (scroll * 0.004).exp()).clamp(0.1, 64.0);
                let c = area.center() + self.pan;
                let before = p - c;
                let after = before * (z / self.zoom);
                self.pan += before - after;
                self.zoom = z;
            }
        }
        if resp.dragged() {
            self.pan += resp.drag_delta();
        }
        if resp.double_clicked() {
            self.zoom = 1.0;
            self.pan = Vec2::ZERO;
        }
        let size = fit(area.size(), aspect) * self.zoom;
        let img_rect = Rect::from_center_size(area.center() + self.pan, size);
        let painter = ui.painter_at(area);
        if let Some((t, _)) = &self.texture {
            painter.image(
                t.id(),
                img_rect,
                Rect::from_min_max(Pos2::ZERO, pos2(1.0, 1.0)),
                Color32::WHITE,
            );
        }
        self.image_rect = Some(img_rect.intersect(area));
        // Legend and notes over the image's corner.
        let mut y = area.top() + 6.0;
        let shade = Color32::from_black_alpha(170);
        if self.view == ViewMode::Spp {
            let scale = SppScale::fit(&s.spp);
            let legend = scale.legend(5);
            painter.rect_filled(
                Rect::from_min_size(
                    pos2(area.left() + 4.0, y - 2.0),
                    vec2(110.0, 16.0 * 5.0 + 4.0),
                ),
                3.0,
                shade,
            );
            for (spp, c) in legend.into_iter().rev() {
                let r = Rect::from_min_size(pos2(area.left() + 8.0, y), vec2(14.0, 14.0));
                painter.rect_filled(r, 0.0, Color32::from_rgb(c[0], c[1], c[2]));
                painter.text(
                    pos2(r.right() + 6.0, y),
                    egui::Align2::LEFT_TOP,
                    format!("{spp:.1} spp"),
                    egui::FontId::monospace(13.0),
                    Color32::WHITE,
                );
                y += 16.0;
            }
            y += 4.0;
        }
        let mut line = |text: String| {
            let g = painter.layout_no_wrap(text, egui::FontId::monospace(13.0), Color32::WHITE);
            let at = pos2(area.left() + 8.0, y);
            painter.rect_filled(
                Rect::from_min_size(at - vec2(4.0, 2.0), g.size() + vec2(8.0, 4.0)),
                3.0,
                shade,
            );
            y += g.size().y + 6.0;
            painter.galley(at, g, Color32::WHITE);
        };
        if let Some(n) = self.note.clone() {
            line(n);
        }
        // Pixel peeping: the hovered pixel's radiance and spp.
        if let Some(p) = resp.hover_pos()
            && img_rect.contains(p)
        {
            let uv = (p - img_rect.min) / img_rect.size();
            let (x, y) = (
                ((uv.x * s.w as f32) as usize).min(s.w - 1),
                ((uv.y * s.h as f32) as usize).min(s.h - 1),
            );
            let i = y * s.w + x;
            let c = s.rgb[i];
            let (rx, ry) = self.run.as_ref().map_or((x, y), |r| {
                (x * r.width as usize / s.w, y * r.height as usize / s.h)
            });
            line(format!(
                "pixel ({rx}, {ry})  rgb {:.4} {:.4} {:.4}  spp {:.1}{}",
                c[0],
                c[1],
                c[2],
                s.spp[i],
                if s.empty[i] {
                    "  (no sample: filled)"
                } else {
                    ""
                }
            ));
        }
    }

    /// `--screenshot`: once the asked frame has been on screen for two passes, capture the window,
    /// write the PNG and its `.json` (what was shown, where the image lies), then close.
    fn screenshot(&mut self, ctx: &egui::Context) {
        match &mut self.shot {
            Shot::Off | Shot::Done => {}
            Shot::Waiting {
                path,
                frame,
                painted,
                since,
            } => {
                let want = frame.or(self.timeline.as_ref().map(|t| t.first));
                let on_screen = self
                    .texture
                    .as_ref()
                    .is_some_and(|(_, k)| Some(k.frame) == want)
                    && self.image_rect.is_some();
                if on_screen {
                    *painted += 1;
                }
                if *painted >= 2 {
                    let s = &self.cache[&want.expect("a frame is on screen")];
                    let ppp = ctx.pixels_per_point();
                    let r = self.image_rect.expect("on screen");
                    let meta = serde_json::json!({
                        "frame": s.frame,
                        "view": self.view.label(),
                        "source": match self.source { Source::Live { .. } => "live", Source::Outputs { .. } => "outputs" },
                        "image_size": [s.w, s.h],
                        "mean_spp": s.mean_spp(),
                        "image_rect": [r.left() * ppp, r.top() * ppp, r.right() * ppp, r.bottom() * ppp],
                        "samples_accepted": self.run.as_ref().map_or(0, |r| r.accepted),
                        "finished": self.run.as_ref().is_some_and(|r| r.finished),
                    });
                    let (tx, rx) = mpsc::channel();
                    let c = ctx.clone();
                    ctx.request_screenshot(move |img| {
                        let _ = tx.send(img);
                        c.request_repaint();
                    });
                    self.shot = Shot::Taken {
                        path: path.clone(),
                        rx,
                        meta,
                    };
                } else if since.elapsed() > SHOT_PATIENCE {
                    let e = format!(
                        "frame {} was not on screen within {} s",
                        want.map_or("?".into(), |f| f.to_string()),
                        SHOT_PATIENCE.as_secs()
                    );
                    self.fail(e);
                    ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                }
            }
            Shot::Taken { path, rx, meta } => {
                if let Ok(img) = rx.try_recv() {
                    if let Err(e) = save_png(path, &img, meta) {
                        eprintln!("gridlight-viewer: {e}");
                        self.exit_code.store(1, Ordering::SeqCst);
                    }
                    self.shot = Shot::Done;
                    ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                }
            }
        }
        if matches!(self.shot, Shot::Done) && self.exit_code.load(Ordering::SeqCst) != 0 {
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
    }
}

impl eframe::App for ViewerApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        let ctx = ui.ctx().clone();
        self.take_deliveries();
        self.maybe_open_outputs(&ctx);
        self.keys(&ctx);
        let dt = ctx.input(|i| i.stable_dt);
        let playing = self.timeline.as_mut().is_some_and(|t| {
            t.tick(dt);
            t.playing
        });
        self.ask_for_frames(ctx.pixels_per_point());

        egui::Panel::top("toolbar").show(ui, |ui| self.toolbar(ui));
        egui::Panel::bottom("timeline").show(ui, |ui| self.timeline_ui(ui));
        egui::Panel::right("panels")
            .default_size(360.0)
            .show(ui, |ui| {
                egui::ScrollArea::vertical().show(ui, |ui| {
                    self.status_ui(ui);
                    ui.separator();
                    self.workers_ui(ui);
                    ui.separator();
                    self.plots_ui(ui);
                });
            });
        egui::CentralPanel::default().show(ui, |ui| self.image_ui(ui));
        self.screenshot(&ctx);

        if playing || !matches!(self.shot, Shot::Off | Shot::Done) {
            ctx.request_repaint();
        } else if matches!(self.source, Source::Live { .. }) {
            // Progress arrives four times a second; frames are refreshed on the same beat.
            ctx.request_repaint_after(Duration::from_millis(100));
        }
    }
}

/// The largest size with `aspect` (w/h) inside `area`.
fn fit(area: Vec2, aspect: f32) -> Vec2 {
    let (w, h) = (area.x.max(1.0), area.y.max(1.0));
    if w / h > aspect {
        vec2(h * aspect, h)
    } else {
        vec2(w, w / aspect)
    }
}

fn percentile(v: &[f32], q: f64) -> f32 {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    s.sort_by(f32::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}

fn save_png(path: &Path, img: &ColorImage, meta: &serde_json::Value) -> Result<(), String> {
    let [w, h] = img.size;
    let bytes: Vec<u8> = img.pixels.iter().flat_map(|c| c.to_array()).collect();
    let buf = image::RgbaImage::from_raw(w as u32, h as u32, bytes)
        .ok_or_else(|| "the screenshot has the wrong number of pixels".to_string())?;
    // Through a temporary name: a test or script never reads half a PNG.
    let tmp = path.with_extension("png.partial");
    buf.save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(|e| format!("{}: {e}", tmp.display()))?;
    let side = path.with_extension("json");
    std::fs::write(&side, serde_json::to_vec_pretty(meta).expect("json"))
        .map_err(|e| format!("{}: {e}", side.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_image_fits_its_area_keeping_its_aspect() {
        let a = fit(vec2(800.0, 400.0), 4.0 / 3.0);
        assert!((a - vec2(533.333, 400.0)).length() < 1e-3, "{a:?}");
        assert_eq!(fit(vec2(300.0, 900.0), 4.0 / 3.0), vec2(300.0, 225.0));
        assert_eq!(
            fit(vec2(0.0, 0.0), 2.0),
            vec2(1.0, 0.5),
            "never a zero-sized request"
        );
    }

    #[test]
    fn the_error_scale_ignores_non_finite_values() {
        let v: Vec<f32> = (0..=100)
            .map(|i| i as f32)
            .chain([f32::NAN, f32::INFINITY])
            .collect();
        assert_eq!(percentile(&v, 0.99), 99.0);
        assert_eq!(percentile(&v, 0.0), 0.0);
        assert_eq!(percentile(&[], 0.5), 0.0);
    }

    #[test]
    fn views_parse_by_their_labels() {
        for v in ViewMode::ALL {
            assert_eq!(ViewMode::parse(v.label()), Some(v));
        }
        assert_eq!(ViewMode::parse("Colour"), None);
    }
}
