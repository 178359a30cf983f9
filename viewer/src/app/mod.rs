//! The window: a live run (through [`Live`]) or a finished one (through [`Files`]), one frame on
//! screen at a time, refreshed while the run refines it.
//!
//! Each pass of the UI: take what the network and file threads delivered, apply keys and playback,
//! ask for what the screen now needs (the frame shown, at the size shown; with a reference, the
//! RMSE sweep), then lay out toolbar, timeline, panels and image. Nothing here waits on I/O.

mod panels;
mod picture;
mod screenshot;

use picture::fit;
#[cfg(test)]
use picture::percentile;
use screenshot::Shot;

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
    /// The master's estimated error of each pixel (from its samples' spread) as a heatmap: where the
    /// error is without a reference (live runs).
    Estimate,
}

impl ViewMode {
    pub const ALL: [ViewMode; 5] = [
        ViewMode::Colour,
        ViewMode::Spp,
        ViewMode::Estimate,
        ViewMode::Mask,
        ViewMode::Error,
    ];

    pub fn label(self) -> &'static str {
        match self {
            ViewMode::Colour => "colour",
            ViewMode::Spp => "spp",
            ViewMode::Mask => "mask",
            ViewMode::Error => "error",
            ViewMode::Estimate => "estimate",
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
    /// The master's estimated standard error per pixel (empty: not known, e.g. finished outputs).
    estimate: Vec<f32>,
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
            estimate: Vec::new(),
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
    /// The master's estimated sampling error now and predicted at the deadline (0: not known).
    estimated_rmse: f64,
    predicted_rmse: f64,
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
            estimated_rmse: p.estimated_rmse,
            predicted_rmse: p.predicted_rmse,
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
            accepted: s.accounting.samples_accepted,
            rejected: s.accounting.samples_rejected,
            lost: s.accounting.samples_lost,
            frame_mean_spp: s.frame_mean_spp.clone(),
            workers: Vec::new(),
            finished: true,
            estimated_rmse: 0.0,
            predicted_rmse: 0.0,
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
                        estimate: d.estimate,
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
